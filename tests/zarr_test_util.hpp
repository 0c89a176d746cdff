// Helpers shared by test_zarr and test_data: the golden arrays gen_zarr.py writes as raw
// little-endian .bin files (dtype and shape in zarr/expected.json), and file helpers.
#pragma once

#include <gtest/gtest.h>
#include <unistd.h>

#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "forediff/core/tensor.hpp"
#include "scratch_dir.hpp"

namespace zarr_test {

using forediff_test::ScratchDir;

inline std::string golden_dir() { return std::string(FOREDIFF_GOLDEN_DIR) + "/zarr"; }

inline const nlohmann::json& expected_json() {
  static const nlohmann::json j = [] {
    std::ifstream in(golden_dir() + "/expected.json");
    if (!in.good()) throw std::runtime_error("missing " + golden_dir() + "/expected.json; run gen_zarr.py");
    return nlohmann::json::parse(in);
  }();
  return j;
}

template <class S, class T>
void decode_raw(const std::vector<char>& bytes, std::vector<T>& out) {
  const size_t n = bytes.size() / sizeof(S);
  out.resize(n);
  for (size_t i = 0; i < n; ++i) {
    S v;
    std::memcpy(&v, bytes.data() + i * sizeof(S), sizeof(S));
    out[i] = static_cast<T>(v);
  }
}

// The golden array `name` converted to T.
template <class T>
forediff::Tensor<T> load_golden(const std::string& name) {
  const auto& spec = expected_json().at("arrays").at(name);
  const std::string dtype = spec.at("dtype");
  forediff::Shape shape = spec.at("shape").get<forediff::Shape>();
  std::ifstream in(golden_dir() + "/" + name + ".bin", std::ios::binary);
  if (!in.good()) throw std::runtime_error("missing golden " + name);
  std::vector<char> bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  std::vector<T> values;
  if (dtype == "<f4")
    decode_raw<float>(bytes, values);
  else if (dtype == "<f8")
    decode_raw<double>(bytes, values);
  else if (dtype == "<i8")
    decode_raw<int64_t>(bytes, values);
  else if (dtype == "<i4")
    decode_raw<int32_t>(bytes, values);
  else if (dtype == "<i2")
    decode_raw<int16_t>(bytes, values);
  else if (dtype == "|i1")
    decode_raw<int8_t>(bytes, values);
  else if (dtype == "|u1" || dtype == "|b1")
    decode_raw<uint8_t>(bytes, values);
  else
    throw std::runtime_error("golden dtype " + dtype);
  return forediff::Tensor<T>::from_vector(shape, values);
}

// Exact comparison; NaN equals NaN.
template <class T>
::testing::AssertionResult tensors_equal(const forediff::Tensor<T>& a, const forediff::Tensor<T>& b) {
  if (a.shape() != b.shape()) {
    return ::testing::AssertionFailure() << "shapes " << forediff::to_string(a.shape()) << " and "
                                         << forediff::to_string(b.shape()) << " differ";
  }
  const auto va = a.to_vector();
  const auto vb = b.to_vector();
  for (size_t i = 0; i < va.size(); ++i) {
    const bool both_nan = va[i] != va[i] && vb[i] != vb[i];
    if (!(va[i] == vb[i]) && !both_nan) {
      return ::testing::AssertionFailure() << "element " << i << ": " << +va[i] << " vs " << +vb[i];
    }
  }
  return ::testing::AssertionSuccess();
}

inline std::vector<unsigned char> read_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::vector<unsigned char>((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}
inline void write_bytes(const std::string& path, const std::vector<unsigned char>& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(reinterpret_cast<const char*>(bytes.data()), static_cast<std::streamsize>(bytes.size()));
}
inline void write_text(const std::string& path, const std::string& text) {
  std::ofstream out(path, std::ios::trunc);
  out << text;
}
inline std::string read_text(const std::string& path) {
  std::ifstream in(path);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

// Copies a golden store (or array) into the scratch folder so a test may damage it.
inline std::string copy_golden(const std::string& rel, const ScratchDir& dir) {
  const std::string dst = dir / std::filesystem::path(rel).filename().string();
  std::filesystem::copy(golden_dir() + "/" + rel, dst, std::filesystem::copy_options::recursive);
  return dst;
}

}  // namespace zarr_test
