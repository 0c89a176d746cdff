# Every benchmarks/bench_<name>.cpp is a Google Benchmark program bench_<name>.
find_package(benchmark REQUIRED)
file(GLOB FOREDIFF_BENCH_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/bench_*.cpp)
foreach(src ${FOREDIFF_BENCH_SOURCES})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE forediff::forediff forediff_build_flags benchmark::benchmark)
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
endforeach()

# bench_onednn_convs: forediff's GEMMs against oneDNN's convolution primitives on the full-size U-Net's
# convolutions, built only where oneDNN's CMake package is found (Debian: libdnnl-dev).
find_package(dnnl CONFIG QUIET)
if(dnnl_FOUND)
  add_executable(bench_onednn_convs onednn_convs.cpp)
  target_link_libraries(bench_onednn_convs PRIVATE forediff::forediff forediff_build_flags DNNL::dnnl)
  target_include_directories(bench_onednn_convs PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
  message(STATUS "forediff: oneDNN ${dnnl_VERSION} found; building bench_onednn_convs")
endif()
