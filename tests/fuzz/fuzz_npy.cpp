// Fuzz target: the .npy reader. An input is a whole .npy file: parse_npy validates the magic, version,
// header dict and data size, then the array is converted to a float and an integer type.
#include <cstdint>
#include <string>

#include "forediff/io/npy.hpp"
#include "fuzz_target.hpp"

namespace {

// The same file in format version 2.0 (a 4-byte header length): the writer only uses 2.0 for headers
// longer than 65535 bytes, too large for a seed.
forediff_fuzz::Bytes as_version_2(forediff_fuzz::Bytes v1) {
  v1[6] = 2;
  v1.insert(v1.begin() + 10, {0, 0});
  return v1;
}

void write_seeds(const std::string& dir) {
  using namespace forediff;
  using forediff_fuzz::write_seed;
  Generator gen(2);
  write_seed(dir, "f4_2d.npy", npy_bytes(Tensor<float>::randn({3, 4}, gen)));
  write_seed(dir, "f8_1d.npy", npy_bytes(Tensor<double>::randn({5}, gen)));
  write_seed(dir, "i8_3d.npy", npy_bytes(Tensor<int64_t>::arange(0, 24).reshape({2, 3, 4})));
  write_seed(dir, "i4.npy", npy_bytes(Tensor<int32_t>::from_vector({3}, {-1, 0, 1 << 30})));
  write_seed(dir, "i2.npy", npy_bytes(Tensor<int16_t>::from_vector({2}, {-300, 300})));
  write_seed(dir, "i1.npy", npy_bytes(Tensor<int8_t>::from_vector({2}, {-128, 127})));
  write_seed(dir, "u1.npy", npy_bytes(Tensor<uint8_t>::from_vector({2, 1}, {0, 255})));
  write_seed(dir, "b1.npy", npy_bytes(Tensor<bool>::full({2}, true)));
  write_seed(dir, "scalar.npy", npy_bytes(Tensor<float>::scalar(1.5f)));
  write_seed(dir, "v2.npy", as_version_2(npy_bytes(Tensor<float>::randn({2, 2}, gen))));
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int* argc, char*** argv) {
  forediff_fuzz::seed_mode(argc, argv, write_seeds);
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  return forediff_fuzz::run_input([&] {
    const forediff::NpyArray a = forediff::parse_npy(data, size, "input.npy");
    try {
      a.to_tensor<float>();
    } catch (const forediff::Error&) {
    }
    a.to_tensor<int64_t>();  // refuses non-integral or out-of-range values
  });
}
