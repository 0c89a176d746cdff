# Every examples/example_<name>.cpp becomes a small program example_<name>. They parse their options
# with the command-line tools' option table (apps/cli/).
file(GLOB FOREDIFF_EXAMPLE_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/example_*.cpp)
foreach(src ${FOREDIFF_EXAMPLE_SOURCES})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE forediff::forediff forediff_build_flags)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/apps)
endforeach()
