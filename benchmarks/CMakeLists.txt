# Every benchmarks/bench_<name>.cpp is a Google Benchmark program bench_<name>.
find_package(benchmark REQUIRED)
file(GLOB FOREDIFF_BENCH_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/bench_*.cpp)
foreach(src ${FOREDIFF_BENCH_SOURCES})
  get_filename_component(name ${src} NAME_WE)
  add_executable(${name} ${src})
  target_link_libraries(${name} PRIVATE forediff::forediff forediff_build_flags benchmark::benchmark)
  target_include_directories(${name} PRIVATE ${CMAKE_CURRENT_SOURCE_DIR})
endforeach()
