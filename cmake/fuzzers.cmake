# forediff's libFuzzer targets (tests/fuzz/), included from tests/CMakeLists.txt. They need clang's
# -fsanitize=fuzzer while the rest of the build may use any compiler (g++ by default), and CMake allows
# one C++ compiler per project. So tests/fuzz/ is a project of its own, configured with clang and built
# by ExternalProject as one step of this build (BUILD_ALWAYS: its own build decides what is out of date,
# so edited headers rebuild the targets). Each fuzz target becomes a CTest test that fuzzes for
# FOREDIFF_FUZZ_SECONDS from its seed corpus and fails on a crash, a sanitizer report, an uncaught
# exception, an allocation over the malloc limit or an input slower than the timeout.
set(FOREDIFF_FUZZ_SECONDS 10 CACHE STRING "Seconds CTest fuzzes each target for")
if(NOT FOREDIFF_BUILD_FUZZERS)
  return()
endif()

find_program(FOREDIFF_FUZZ_CXX_COMPILER NAMES clang++-14 clang++ DOC "clang with libFuzzer, for tests/fuzz/")
# Can it link a fuzz target? (Debian's clang needs libclang-rt-<version>-dev for -fsanitize=fuzzer.)
if(FOREDIFF_FUZZ_CXX_COMPILER AND NOT DEFINED FOREDIFF_FUZZ_COMPILER_WORKS)
  set(probe_dir ${CMAKE_CURRENT_BINARY_DIR}/fuzz_compiler_probe)
  file(WRITE ${probe_dir}/probe.cpp
       "#include <cstddef>\n#include <cstdint>\nextern \"C\" int LLVMFuzzerTestOneInput(const uint8_t*, size_t) { return 0; }\n")
  execute_process(COMMAND ${FOREDIFF_FUZZ_CXX_COMPILER} -fsanitize=fuzzer,address,undefined probe.cpp -o probe
                  WORKING_DIRECTORY ${probe_dir} RESULT_VARIABLE probe_rc OUTPUT_QUIET ERROR_QUIET)
  if(probe_rc EQUAL 0)
    set(works ON)
  else()
    set(works OFF)
  endif()
  set(FOREDIFF_FUZZ_COMPILER_WORKS ${works} CACHE INTERNAL "FOREDIFF_FUZZ_CXX_COMPILER links libFuzzer targets")
endif()
if(NOT FOREDIFF_FUZZ_COMPILER_WORKS)
  message(STATUS "forediff: fuzz targets skipped (no clang++ that links -fsanitize=fuzzer; on Debian install clang-14 and libclang-rt-14-dev)")
  return()
endif()
message(STATUS "forediff: fuzz targets built with ${FOREDIFF_FUZZ_CXX_COMPILER}")

include(ExternalProject)
set(fuzz_build ${CMAKE_CURRENT_BINARY_DIR}/fuzz)
ExternalProject_Add(forediff_fuzzers
  SOURCE_DIR ${CMAKE_CURRENT_SOURCE_DIR}/fuzz
  BINARY_DIR ${fuzz_build}
  CMAKE_ARGS -DCMAKE_CXX_COMPILER=${FOREDIFF_FUZZ_CXX_COMPILER}
             -DCMAKE_CXX_COMPILER_LAUNCHER=${CMAKE_CXX_COMPILER_LAUNCHER}
             -DCMAKE_PREFIX_PATH=${CMAKE_PREFIX_PATH}
  BUILD_ALWAYS ON
  INSTALL_COMMAND "")

# The limits that make resource exhaustion a finding: one allocation over malloc_limit_mb or a process
# over rss_limit_mb (with the sanitizers' own overhead), or one input running longer than timeout seconds.
set(FOREDIFF_FUZZ_OPTIONS -rss_limit_mb=2048 -malloc_limit_mb=256 -timeout=10)
include(${CMAKE_CURRENT_SOURCE_DIR}/fuzz/targets.cmake)
foreach(name ${FOREDIFF_FUZZ_TARGETS})
  # New inputs go into corpus/<name> (kept between runs), the seeds are only read; a crashing input is
  # written to crashes/<name>-crash-<sha1>.
  file(MAKE_DIRECTORY ${fuzz_build}/corpus/${name} ${fuzz_build}/crashes)
  set(dict "")
  if(name IN_LIST FOREDIFF_FUZZ_JSON_TARGETS)
    set(dict -dict=${CMAKE_CURRENT_SOURCE_DIR}/fuzz/json.dict)
  endif()
  add_test(NAME fuzz_${name}
    COMMAND ${fuzz_build}/fuzz_${name} -max_total_time=${FOREDIFF_FUZZ_SECONDS} ${FOREDIFF_FUZZ_OPTIONS} ${dict}
            -print_final_stats=1 -artifact_prefix=${fuzz_build}/crashes/${name}-
            ${fuzz_build}/corpus/${name} ${fuzz_build}/seeds/${name})
  set_tests_properties(fuzz_${name} PROPERTIES LABELS fuzz TIMEOUT 300)
endforeach()
