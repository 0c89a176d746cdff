# The fuzz targets: tests/fuzz/fuzz_<name>.cpp for each name. Read by tests/fuzz/CMakeLists.txt, which
# builds them, and by cmake/fuzzers.cmake, which runs them in CTest.
set(FOREDIFF_FUZZ_TARGETS safetensors npy npz zarr json_config checkpoint)
# The targets whose inputs hold JSON, fuzzed with the dictionary tests/fuzz/json.dict.
set(FOREDIFF_FUZZ_JSON_TARGETS safetensors zarr json_config checkpoint)
