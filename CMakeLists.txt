cmake_minimum_required(VERSION 3.20)
project(forediff VERSION 0.1.0 LANGUAGES CXX)

# Options default ON only when forediff is the top-level project (OFF under add_subdirectory).
set(FOREDIFF_IS_TOP_LEVEL OFF)
if(CMAKE_SOURCE_DIR STREQUAL PROJECT_SOURCE_DIR)
  set(FOREDIFF_IS_TOP_LEVEL ON)
endif()
option(FOREDIFF_BUILD_TESTS "Build forediff's tests" ${FOREDIFF_IS_TOP_LEVEL})
option(FOREDIFF_BUILD_TOOLS "Build forediff's command-line tools (apps/)" ${FOREDIFF_IS_TOP_LEVEL})
option(FOREDIFF_BUILD_EXAMPLES "Build forediff's example programs (examples/)" ${FOREDIFF_IS_TOP_LEVEL})
option(FOREDIFF_BUILD_BENCHMARKS "Build forediff's benchmarks" ${FOREDIFF_IS_TOP_LEVEL})
# Compiles the benchmarks without optimisation: a check that they build, in under half the time (the test
# command uses it); their timings are then meaningless.
option(FOREDIFF_BENCHMARKS_COMPILE_CHECK "Build the benchmarks at -O0, as a compile check only" OFF)
# The libFuzzer targets (tests/fuzz/) are built with their own clang when one links -fsanitize=fuzzer,
# and skipped with a message otherwise (cmake/fuzzers.cmake); they need FOREDIFF_BUILD_TESTS.
option(FOREDIFF_BUILD_FUZZERS "Build the libFuzzer targets and run each briefly in CTest" ${FOREDIFF_IS_TOP_LEVEL})
# The Python package (python/): skipped with a message where pybind11 or Python's development files are
# missing.
option(FOREDIFF_BUILD_PYTHON "Build forediff's Python bindings (pybind11)" ${FOREDIFF_IS_TOP_LEVEL})
option(FOREDIFF_NATIVE "Compile tools, examples, tests and benchmarks with -march=native" OFF)
option(FOREDIFF_USE_OPENMP "Use OpenMP when found" ON)

if(FOREDIFF_IS_TOP_LEVEL AND NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

find_package(Eigen3 3.3 REQUIRED NO_MODULE)
if(FOREDIFF_USE_OPENMP)
  find_package(OpenMP COMPONENTS CXX)
endif()
find_package(nlohmann_json 3.2 REQUIRED)
find_package(ZLIB QUIET)
find_path(BLOSC_INCLUDE_DIR blosc.h)
find_library(BLOSC_LIBRARY blosc)

include(GNUInstallDirs)

# ---- the header-only library ----
add_library(forediff INTERFACE)
add_library(forediff::forediff ALIAS forediff)
target_compile_features(forediff INTERFACE cxx_std_17)
target_include_directories(forediff INTERFACE
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>
  $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_link_libraries(forediff INTERFACE Eigen3::Eigen)
target_compile_definitions(forediff INTERFACE EIGEN_DONT_PARALLELIZE)
if(OpenMP_CXX_FOUND)
  target_link_libraries(forediff INTERFACE OpenMP::OpenMP_CXX)
endif()
target_link_libraries(forediff INTERFACE nlohmann_json::nlohmann_json)
if(ZLIB_FOUND)
  target_link_libraries(forediff INTERFACE ZLIB::ZLIB)
  target_compile_definitions(forediff INTERFACE FOREDIFF_HAVE_ZLIB=1)
endif()
if(BLOSC_INCLUDE_DIR AND BLOSC_LIBRARY)
  # Debian's system library, by absolute path (libblosc ships no CMake package).
  target_include_directories(forediff SYSTEM INTERFACE ${BLOSC_INCLUDE_DIR})
  target_link_libraries(forediff INTERFACE ${BLOSC_LIBRARY})
  target_compile_definitions(forediff INTERFACE FOREDIFF_HAVE_BLOSC=1)
  set(FOREDIFF_HAVE_BLOSC ON)
endif()

# Warning and optimisation flags for forediff's own programs (not imposed on downstream users).
add_library(forediff_build_flags INTERFACE)
target_compile_options(forediff_build_flags INTERFACE -Wall -Wextra -Wpedantic)
if(FOREDIFF_NATIVE)
  target_compile_options(forediff_build_flags INTERFACE -march=native)
  # GCC 12's own AVX-512 intrinsic headers trip -Wmaybe-uninitialized (the _mm512_undefined_* idiom,
  # GCC bug 105593, fixed in GCC 13) inside Eigen's GEMM; forediff's kernels silence it themselves.
  if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU" AND CMAKE_CXX_COMPILER_VERSION VERSION_LESS 13)
    target_compile_options(forediff_build_flags INTERFACE -Wno-maybe-uninitialized)
  endif()
endif()

# Optional MetaWorld and Adroit components (forediff::metaworld, forediff::adroit) when MuJoCo and EGL
# are found.
include(cmake/mujoco.cmake)
# Optional MPI component (forediff::mpi) when MPI is found.
include(cmake/mpi.cmake)

# ---- install and package config ----
install(DIRECTORY include/ DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(TARGETS forediff EXPORT forediffTargets)
if(FOREDIFF_HAVE_MPI)
  install(TARGETS forediff_mpi EXPORT forediffTargets)
endif()
install(EXPORT forediffTargets NAMESPACE forediff:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/forediff)
include(CMakePackageConfigHelpers)
configure_package_config_file(cmake/forediffConfig.cmake.in
  ${CMAKE_CURRENT_BINARY_DIR}/forediffConfig.cmake
  INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/forediff)
write_basic_package_version_file(${CMAKE_CURRENT_BINARY_DIR}/forediffConfigVersion.cmake
  COMPATIBILITY SameMajorVersion ARCH_INDEPENDENT)
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/forediffConfig.cmake ${CMAKE_CURRENT_BINARY_DIR}/forediffConfigVersion.cmake
  DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/forediff)

# Python with Debian's torch/numpy/zarr: always /usr/bin/python3, not whatever python3 is on PATH.
set(FOREDIFF_PYTHON /usr/bin/python3 CACHE FILEPATH "Python interpreter that has torch, numpy and zarr")

if(FOREDIFF_BUILD_TOOLS)
  add_subdirectory(apps)
endif()
if(FOREDIFF_BUILD_EXAMPLES)
  add_subdirectory(examples)
endif()
if(FOREDIFF_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(FOREDIFF_BUILD_BENCHMARKS)
  add_subdirectory(benchmarks)
endif()
# After tests/: its tests use the tools and need enable_testing().
if(FOREDIFF_BUILD_PYTHON)
  add_subdirectory(python)
endif()
