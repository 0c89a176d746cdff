// The conversion policy of include/forediff/io/dtype.hpp, checked the same way for every reader: the
// arrays of golden.conversion_policy_arrays() (tests/reference/golden.py), written by numpy as .npy,
// .npz and safetensors (gen_io.py) and by python zarr (gen_zarr.py), must be refused or accepted element
// for element alike, with errors that name the file and the value.
#pragma once

#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <limits>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"

namespace conversion_policy {

// Reader: `template <class T> forediff::Tensor<T> read(const std::string& name) const` reads the array
// `name` converted to T, and `std::string source(const std::string& name) const` is the text the errors
// must name it by (the file, archive member, tensor or array).
template <class Reader>
void check_every_case(const Reader& r, const std::string& reader) {
  using forediff::Tensor;
  auto refused = [&](auto read, const std::string& name, std::initializer_list<std::string> parts) {
    std::vector<std::string> all(parts);
    all.push_back(r.source(name));
    try {
      read();
      ADD_FAILURE() << reader << ": reading '" << name << "' should fail";
    } catch (const forediff::Error& e) {
      const std::string msg = e.what();
      for (const auto& p : all)
        EXPECT_NE(msg.find(p), std::string::npos)
            << reader << ": message '" << msg << "' lacks '" << p << "'";
    }
  };

  // Non-integral floats into integers, for every integer width and bool.
  refused([&] { r.template read<int64_t>("non_integral_f64"); }, "non_integral_f64",
          {"element 1", "(2.5)", "is not an integer", "int64"});
  refused([&] { r.template read<int32_t>("non_integral_f64"); }, "non_integral_f64", {"(2.5)", "int32"});
  refused([&] { r.template read<int8_t>("non_integral_f64"); }, "non_integral_f64", {"(2.5)", "int8"});
  refused([&] { r.template read<uint8_t>("non_integral_f64"); }, "non_integral_f64", {"(2.5)", "uint8"});
  refused([&] { r.template read<bool>("non_integral_f64"); }, "non_integral_f64", {"(2.5)", "bool"});
  EXPECT_EQ(r.template read<double>("non_integral_f64").to_vector(), (std::vector<double>{1.0, 2.5}));

  // 2^63 is one past INT64_MAX, from float64 and float32 alike; the largest double below it is exact.
  refused([&] { r.template read<int64_t>("two_pow_63_f64"); }, "two_pow_63_f64",
          {"element 0", "(9223372036854775808)", "does not fit int64"});
  refused([&] { r.template read<int64_t>("two_pow_63_f32"); }, "two_pow_63_f32",
          {"(9223372036854775808)", "does not fit int64"});
  EXPECT_EQ(r.template read<int64_t>("below_two_pow_63_f64").to_vector(),
            (std::vector<int64_t>{INT64_C(9223372036854774784), std::numeric_limits<int64_t>::min()}))
      << reader;
  EXPECT_EQ(r.template read<double>("two_pow_63_f64").to_vector(),
            (std::vector<double>{9223372036854775808.0}));

  // NaN and infinity are no integers, but stay themselves in a float.
  refused([&] { r.template read<int32_t>("nan_f32"); }, "nan_f32",
          {"element 1", "(nan)", "is not an integer"});
  refused([&] { r.template read<int64_t>("inf_f64"); }, "inf_f64", {"(-inf)", "is not an integer"});
  EXPECT_TRUE(std::isnan(r.template read<double>("nan_f32").to_vector()[1])) << reader;
  EXPECT_EQ(r.template read<float>("inf_f64").to_vector()[0], -std::numeric_limits<float>::infinity())
      << reader;

  // Integers outside the target's range: negative into unsigned, anything but 0 and 1 into bool.
  refused([&] { r.template read<uint8_t>("negative_i64"); }, "negative_i64",
          {"element 1", "(-1)", "does not fit uint8", "0 to 255"});
  refused([&] { r.template read<bool>("negative_i64"); }, "negative_i64",
          {"element 0", "(3)", "does not fit bool"});
  EXPECT_EQ(r.template read<int8_t>("negative_i64").to_vector(), (std::vector<int8_t>{3, -1})) << reader;
  EXPECT_EQ(r.template read<int64_t>("int64_extremes_i64").to_vector(),
            (std::vector<int64_t>{std::numeric_limits<int64_t>::max(), std::numeric_limits<int64_t>::min()}))
      << reader;
  refused([&] { r.template read<int32_t>("int64_extremes_i64"); }, "int64_extremes_i64",
          {"(9223372036854775807)", "does not fit int32"});

  // A finite value past float32's largest one is refused, not turned into infinity.
  refused([&] { r.template read<float>("huge_f64"); }, "huge_f64",
          {"does not fit float32", "largest finite"});
  EXPECT_EQ(r.template read<double>("huge_f64").to_vector(), (std::vector<double>{1e300})) << reader;

  // Integral float16 values convert exactly.
  EXPECT_EQ(r.template read<int16_t>("integral_f16").to_vector(), (std::vector<int16_t>{3, -2048})) << reader;
}

}  // namespace conversion_policy
