find_package(GTest REQUIRED)
include(GoogleTest)

# Golden files from PyTorch/NumPy are written into this folder when the tests run (fixture below).
set(FOREDIFF_GOLDEN_DIR ${CMAKE_CURRENT_BINARY_DIR}/golden)
set(FOREDIFF_SHARED_DIR ${PROJECT_SOURCE_DIR}/../shared CACHE PATH "The shared/ folder with reference files")

# One executable per layer; each test becomes its own CTest entry.
function(forediff_add_test name)
  add_executable(${name} ${ARGN})
  target_link_libraries(${name} PRIVATE forediff::forediff forediff_build_flags GTest::gtest GTest::gtest_main)
  target_compile_definitions(${name} PRIVATE
    FOREDIFF_GOLDEN_DIR="${FOREDIFF_GOLDEN_DIR}"
    FOREDIFF_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
    FOREDIFF_SHARED_DIR="${FOREDIFF_SHARED_DIR}"
    FOREDIFF_PYTHON="${FOREDIFF_PYTHON}"
    FOREDIFF_TOOLS_DIR="${PROJECT_BINARY_DIR}/examples")
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  gtest_discover_tests(${name} DISCOVERY_MODE PRE_TEST PROPERTIES FIXTURES_REQUIRED golden LABELS ${name})
endfunction()

# Writes every golden file before any test needs one.
add_test(NAME generate_golden_files
  COMMAND ${FOREDIFF_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/reference/generate_all.py ${FOREDIFF_GOLDEN_DIR})
set_tests_properties(generate_golden_files PROPERTIES FIXTURES_SETUP golden)

file(GLOB FOREDIFF_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.cpp)
foreach(src ${FOREDIFF_TEST_SOURCES})
  get_filename_component(name ${src} NAME_WE)
  # Tests of the command-line tools (test_cli_*, test_envs) run the built tools from FOREDIFF_TOOLS_DIR.
  if(name MATCHES "^test_(cli_.*|envs)$" AND NOT FOREDIFF_BUILD_EXAMPLES)
    message(STATUS "forediff: ${name} skipped (it needs FOREDIFF_BUILD_EXAMPLES=ON)")
    continue()
  endif()
  forediff_add_test(${name} ${src})
  if(name MATCHES "^test_(cli_.*|envs)$")
    file(GLOB tool_sources ${PROJECT_SOURCE_DIR}/examples/forediff_*.cpp)
    foreach(tool_src ${tool_sources})
      get_filename_component(stem ${tool_src} NAME_WE)
      string(REPLACE "_" "-" tool ${stem})
      add_dependencies(${name} ${tool})
    endforeach()
  endif()
endforeach()

add_subdirectory(downstream)
add_subdirectory(no_openmp)
