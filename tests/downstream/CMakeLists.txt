# Proves that the installed package serves a downstream project: install forediff into a scratch
# prefix, then configure, build and run a small consumer that uses find_package(forediff CONFIG).
set(prefix ${CMAKE_CURRENT_BINARY_DIR}/install)
set(consumer ${CMAKE_CURRENT_BINARY_DIR}/consumer)
add_test(NAME downstream_find_package
  COMMAND ${CMAKE_COMMAND}
    -DFOREDIFF_BINARY_DIR=${PROJECT_BINARY_DIR}
    -DPREFIX=${prefix}
    -DCONSUMER_SOURCE=${CMAKE_CURRENT_SOURCE_DIR}/project
    -DCONSUMER_BINARY=${consumer}
    -P ${CMAKE_CURRENT_SOURCE_DIR}/run_downstream.cmake)
set_tests_properties(downstream_find_package PROPERTIES LABELS downstream)

# The same consumer with forediff pulled in by add_subdirectory().
add_test(NAME downstream_add_subdirectory
  COMMAND ${CMAKE_COMMAND}
    -DFOREDIFF_SOURCE_DIR=${PROJECT_SOURCE_DIR}
    -DCONSUMER_SOURCE=${CMAKE_CURRENT_SOURCE_DIR}/subdirectory_project
    -DCONSUMER_BINARY=${CMAKE_CURRENT_BINARY_DIR}/subdirectory_consumer
    -P ${CMAKE_CURRENT_SOURCE_DIR}/run_subdirectory.cmake)
set_tests_properties(downstream_add_subdirectory PROPERTIES LABELS downstream)
