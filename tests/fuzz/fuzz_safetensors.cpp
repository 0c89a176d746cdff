// Fuzz target: the safetensors reader. An input is a whole file: SafetensorsFile::parse validates the
// header and the tiling of the data buffer, then every tensor is converted to a float and an integer type.
#include <cstdint>
#include <string>

#include "forediff/io/safetensors.hpp"
#include "fuzz_target.hpp"

namespace {

void write_seeds(const std::string& dir) {
  using namespace forediff;
  Generator gen(1);
  SafetensorsWriter mixed;
  mixed.add("weight", Tensor<float>::randn({3, 4}, gen));
  mixed.add("bias", Tensor<double>::randn({4}, gen));
  mixed.add("index", Tensor<int64_t>::from_vector({2, 2}, {0, 1, -7, 1 << 20}));
  mixed.add("mask", Tensor<uint8_t>::from_vector({3}, {0, 1, 255}));
  mixed.add("scalar", Tensor<float>::scalar(0.5f));
  forediff_fuzz::write_seed(dir, "mixed.safetensors", mixed.serialize({{"format", "pt"}}));

  SafetensorsWriter half;
  half.add_f16("f16", Tensor<float>::randn({2, 3}, gen));
  half.add_bf16("bf16", Tensor<float>::randn({5}, gen));
  half.add("i32", Tensor<int64_t>::from_vector({3}, {-1, 0, 1}), DType::I32);
  half.add("i16", Tensor<int64_t>::from_vector({2}, {300, -300}), DType::I16);
  half.add("i8", Tensor<int64_t>::from_vector({2}, {-128, 127}), DType::I8);
  half.add("flag", Tensor<uint8_t>::from_vector({2}, {1, 0}), DType::BOOL);
  forediff_fuzz::write_seed(dir, "narrow_dtypes.safetensors", half.serialize());

  forediff_fuzz::write_seed(dir, "empty.safetensors", SafetensorsWriter().serialize());
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int* argc, char*** argv) {
  forediff_fuzz::seed_mode(argc, argv, write_seeds);
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  return forediff_fuzz::run_input([&] {
    const forediff::SafetensorsFile f =
        forediff::SafetensorsFile::parse(std::vector<uint8_t>(data, data + size), "input");
    for (const std::string& name : f.names()) {
      try {
        f.get<float>(name);
      } catch (const forediff::Error&) {
      }
      f.get<int64_t>(name);  // refuses non-integral or out-of-range values
    }
  });
}
