# The same probe built with and without OpenMP must write byte-identical results.
add_executable(determinism_probe_openmp determinism_probe.cpp)
target_link_libraries(determinism_probe_openmp PRIVATE forediff::forediff forediff_build_flags)

# forediff's interface without OpenMP: include path, C++17, Eigen, JSON.
add_executable(determinism_probe_serial determinism_probe.cpp)
target_include_directories(determinism_probe_serial PRIVATE ${PROJECT_SOURCE_DIR}/include)
target_compile_features(determinism_probe_serial PRIVATE cxx_std_17)
target_compile_definitions(determinism_probe_serial PRIVATE EIGEN_DONT_PARALLELIZE)
target_link_libraries(determinism_probe_serial PRIVATE Eigen3::Eigen nlohmann_json::nlohmann_json forediff_build_flags)

if(NOT OpenMP_CXX_FOUND)
  message(STATUS "forediff: OpenMP not found; the with/without OpenMP comparison compares two serial builds")
endif()
add_test(NAME determinism_without_openmp
  COMMAND ${CMAKE_COMMAND}
    -DOPENMP_PROBE=$<TARGET_FILE:determinism_probe_openmp>
    -DSERIAL_PROBE=$<TARGET_FILE:determinism_probe_serial>
    -DOUT=${CMAKE_CURRENT_BINARY_DIR}
    -P ${CMAKE_CURRENT_SOURCE_DIR}/compare_probes.cmake)
set_tests_properties(determinism_without_openmp PROPERTIES LABELS determinism)
