find_package(GTest REQUIRED)
include(GoogleTest)

# Golden files from PyTorch/NumPy are written into this folder when the tests run (fixture below). A
# second build may read another build's folder instead (scripts/run_sanitized_tests.sh does).
set(FOREDIFF_GOLDEN_DIR ${CMAKE_CURRENT_BINARY_DIR}/golden CACHE PATH "Folder of the golden files the tests compare against")
# Reference data the tests compare against lives in tests/data/ (its README names each file's source).
# Scene files are not shipped: the MetaWorld tests read MetaWorld's metaworld/envs/assets_v2 folder from
# $FOREDIFF_METAWORLD_ASSETS when they run, else from FOREDIFF_METAWORLD_ASSETS as configured
# (cmake/mujoco.cmake), and skip with the reason when neither names one (tests/scene_files.hpp); the
# Adroit tests likewise read $FOREDIFF_ADROIT_ASSETS.

# One executable per layer; each test becomes its own CTest entry.
# forediff_add_test(name source... [TEST_PREFIX p]): TEST_PREFIX names the tests p<Suite>.<Test>, for
# several builds of one source (the per-ISA builds of test_infer below).
function(forediff_add_test name)
  cmake_parse_arguments(arg "" "TEST_PREFIX" "" ${ARGN})
  add_executable(${name} ${arg_UNPARSED_ARGUMENTS})
  target_link_libraries(${name} PRIVATE forediff::forediff forediff_build_flags GTest::gtest GTest::gtest_main)
  # FOREDIFF_POISON_UNINITIALIZED: Tensor::uninitialized buffers start as NaN (core/storage.hpp), so an
  # op that leaves part of such an output unwritten fails its comparison against the reference.
  target_compile_definitions(${name} PRIVATE
    FOREDIFF_POISON_UNINITIALIZED
    FOREDIFF_GOLDEN_DIR="${FOREDIFF_GOLDEN_DIR}"
    FOREDIFF_SOURCE_DIR="${PROJECT_SOURCE_DIR}"
    FOREDIFF_CONFIGURED_METAWORLD_ASSETS="${FOREDIFF_METAWORLD_ASSETS}"
    FOREDIFF_CONFIGURED_ADROIT_ASSETS="${FOREDIFF_ADROIT_ASSETS}"
    FOREDIFF_PYTHON="${FOREDIFF_PYTHON}"
    FOREDIFF_TOOLS_DIR="${FOREDIFF_TOOLS_DIR}")
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  gtest_discover_tests(${name} DISCOVERY_MODE PRE_TEST TEST_PREFIX "${arg_TEST_PREFIX}"
                       PROPERTIES FIXTURES_REQUIRED golden LABELS ${name})
endfunction()

# Writes every golden file before any test needs one.
add_test(NAME generate_golden_files
  COMMAND ${FOREDIFF_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/reference/generate_all.py ${FOREDIFF_GOLDEN_DIR})
set_tests_properties(generate_golden_files PROPERTIES FIXTURES_SETUP golden)

file(GLOB FOREDIFF_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test_*.cpp)
foreach(src ${FOREDIFF_TEST_SOURCES})
  get_filename_component(name ${src} NAME_WE)
  # Tests of the command-line tools (test_cli_*, test_envs) run the built tools from FOREDIFF_TOOLS_DIR
  # and include the tools' own headers (apps/cli/).
  if(name MATCHES "^test_(cli_.*|envs)$" AND NOT FOREDIFF_BUILD_TOOLS)
    message(STATUS "forediff: ${name} skipped (it needs FOREDIFF_BUILD_TOOLS=ON)")
    continue()
  endif()
  forediff_add_test(${name} ${src})
  if(name MATCHES "^test_(cli_.*|envs)$")
    # Each depends on the tools its source names ("forediff-<tool>"), and on forediff-demos, -train and
    # -eval where it runs them through tool_runner.hpp's ToolPipeline, so a build of some tests builds
    # only the tools they run.
    file(READ ${src} test_source)
    string(FIND "${test_source}" "ToolPipeline" uses_pipeline)
    foreach(tool ${FOREDIFF_TOOL_TARGETS})
      string(FIND "${test_source}" "\"${tool}\"" named)
      if(named GREATER_EQUAL 0 OR
         (uses_pipeline GREATER_EQUAL 0 AND tool MATCHES "^forediff-(demos|train|eval)$"))
        add_dependencies(${name} ${tool})
      endif()
    endforeach()
    target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/apps)
  endif()
endforeach()

# The inference kernels have AVX-512, AVX2+FMA and portable paths chosen at compile time. The ordinary
# build tests the one its flags select (portable unless FOREDIFF_NATIVE); each SIMD path this CPU can
# run is also tested through its own build of test_infer.
if(NOT FOREDIFF_NATIVE AND CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  include(CheckCXXSourceRuns)
  foreach(isa avx2 avx512)
    if(isa STREQUAL "avx2")
      set(isa_flags -mavx2 -mfma)
      set(cpu_feature avx2)
      set(isa_name "avx2+fma")
    else()
      set(isa_flags -mavx512f -mavx2 -mfma)  # Eigen requires FMA alongside AVX-512
      set(cpu_feature avx512f)
      set(isa_name "avx512f")
    endif()
    check_cxx_source_runs("int main() { __builtin_cpu_init(); return __builtin_cpu_supports(\"${cpu_feature}\") ? 0 : 1; }"
                          FOREDIFF_CPU_RUNS_${isa})
    if(FOREDIFF_CPU_RUNS_${isa})
      forediff_add_test(test_infer_${isa} ${CMAKE_CURRENT_SOURCE_DIR}/test_infer.cpp TEST_PREFIX "${isa}.")
      target_compile_options(test_infer_${isa} PRIVATE ${isa_flags})
      target_compile_definitions(test_infer_${isa} PRIVATE FOREDIFF_EXPECT_KERNEL_ISA="${isa_name}")
      if(isa STREQUAL "avx512" AND CMAKE_CXX_COMPILER_ID STREQUAL "GNU" AND CMAKE_CXX_COMPILER_VERSION VERSION_LESS 13)
        # Eigen's AVX-512 code under GCC 12 (bug 105593, see the top level)
        target_compile_options(test_infer_${isa} PRIVATE -Wno-maybe-uninitialized -Wno-uninitialized)
      endif()
    else()
      message(STATUS "forediff: test_infer_${isa} skipped (this CPU lacks ${cpu_feature})")
    endif()
  endforeach()
endif()

# The study tools (tools/run_experiments.py, tools/plot_results.py; standard library only) on a tiny budget.
if(FOREDIFF_BUILD_TOOLS)
  add_test(NAME study_tools_end_to_end
    COMMAND ${FOREDIFF_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/tools/check_run_experiments.py ${PROJECT_SOURCE_DIR}
            ${FOREDIFF_TOOLS_DIR} ${CMAKE_CURRENT_BINARY_DIR}/study_tools_scratch)
  set_tests_properties(study_tools_end_to_end PROPERTIES LABELS study_tools)
endif()

# The deployment example on recorded MetaWorld frames (skipped, exit 77, without the scene files).
if(FOREDIFF_BUILD_TOOLS AND FOREDIFF_BUILD_EXAMPLES AND TARGET example_control_loop)
  add_test(NAME example_control_loop_replays_recorded_frames
    COMMAND ${FOREDIFF_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/tools/check_control_loop.py
            $<TARGET_FILE:forediff-demos> $<TARGET_FILE:forediff-train> $<TARGET_FILE:example_control_loop>
            ${CMAKE_CURRENT_BINARY_DIR}/control_loop_scratch "${FOREDIFF_METAWORLD_ASSETS}")
  set_tests_properties(example_control_loop_replays_recorded_frames PROPERTIES SKIP_RETURN_CODE 77 LABELS deploy)
endif()

add_subdirectory(mpi)
add_subdirectory(downstream)
add_subdirectory(no_openmp)
include(${PROJECT_SOURCE_DIR}/cmake/fuzzers.cmake)
