# forediff's libFuzzer targets, a CMake project of their own: they must be compiled by clang
# (-fsanitize=fuzzer), whatever compiler builds the rest of forediff. The top-level build configures and
# builds this project with clang as an ExternalProject step (cmake/fuzzers.cmake) and CTest runs each
# target for a short budget; docs/reliability.md shows how to configure it directly for long runs:
#   cmake -S tests/fuzz -B build-fuzz -DCMAKE_CXX_COMPILER=clang++-14 && cmake --build build-fuzz
#
# Each fuzz_<name> binary also writes its own seed corpus with forediff's writers
# (`fuzz_<name> --write-seeds DIR`); the build does so into seeds/<name>/ every time it links one.
cmake_minimum_required(VERSION 3.20)
project(forediff_fuzz LANGUAGES CXX)

if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "forediff's fuzz targets need clang with libFuzzer; configure with -DCMAKE_CXX_COMPILER=clang++")
endif()

# forediff itself, as a subproject: its tools, tests, examples and benchmarks default OFF there. The
# targets are single-threaded, so OpenMP stays out of the instrumented binaries; MetaWorld is not read.
set(FOREDIFF_USE_OPENMP OFF)
set(FOREDIFF_WITH_METAWORLD OFF)
add_subdirectory(${CMAKE_CURRENT_SOURCE_DIR}/../.. forediff EXCLUDE_FROM_ALL)

# Coverage-guided fuzzing with AddressSanitizer and UndefinedBehaviorSanitizer; any sanitizer report
# aborts the run (no recovery), so libFuzzer keeps the input. -O1 with line tables keeps compile time
# down and the stack traces readable.
set(FOREDIFF_FUZZ_FLAGS -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer
    -O1 -gline-tables-only)

include(${CMAKE_CURRENT_SOURCE_DIR}/targets.cmake)
foreach(name ${FOREDIFF_FUZZ_TARGETS})
  add_executable(fuzz_${name} fuzz_${name}.cpp)
  target_link_libraries(fuzz_${name} PRIVATE forediff::forediff forediff_build_flags)
  target_compile_options(fuzz_${name} PRIVATE ${FOREDIFF_FUZZ_FLAGS})
  target_link_options(fuzz_${name} PRIVATE ${FOREDIFF_FUZZ_FLAGS})
  set(seeds ${CMAKE_CURRENT_BINARY_DIR}/seeds/${name})
  add_custom_command(TARGET fuzz_${name} POST_BUILD
    COMMAND ${CMAKE_COMMAND} -E rm -rf ${seeds}
    COMMAND fuzz_${name} --write-seeds ${seeds}
    COMMENT "Writing the seed corpus of fuzz_${name}"
    VERBATIM)
endforeach()
