# Every apps/forediff_<name>.cpp becomes the command-line tool forediff-<name>, installed beside the
# headers. apps/cli/ holds what the tools share: the option table, the error contract, task set-up.
file(GLOB FOREDIFF_TOOL_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/forediff_*.cpp)
set(tools "")
foreach(src ${FOREDIFF_TOOL_SOURCES})
  get_filename_component(stem ${src} NAME_WE)
  string(REPLACE "_" "-" tool ${stem})
  add_executable(${tool} ${src})
  target_link_libraries(${tool} PRIVATE forediff::forediff forediff_build_flags)
  target_include_directories(${tool} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  install(TARGETS ${tool} RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
  list(APPEND tools ${tool})
endforeach()
# forediff-train runs as one rank of an MPI job where MPI is found (cmake/mpi.cmake).
if(FOREDIFF_HAVE_MPI)
  target_link_libraries(forediff-train PRIVATE forediff::mpi)
endif()
# For the tests that run the tools (tests/CMakeLists.txt).
set(FOREDIFF_TOOL_TARGETS ${tools} PARENT_SCOPE)
set(FOREDIFF_TOOLS_DIR ${CMAKE_CURRENT_BINARY_DIR} PARENT_SCOPE)
