// JSON config helpers: typed look-ups with errors naming context and key, and atomic file round trips.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cstdio>
#include <fstream>
#include <limits>
#include <string>
#include <vector>

#include "forediff/io/json.hpp"

using namespace forediff;

namespace {
template <class F>
void expect_error(F&& f, const std::string& fragment) {
  try {
    f();
    ADD_FAILURE() << "no forediff::Error thrown (expected one mentioning '" << fragment << "')";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find(fragment), std::string::npos) << "message: " << e.what();
  }
}
}  // namespace

TEST(Json, GetConvertsAndDefaults) {
  const auto cfg = nlohmann::json::parse(
      R"({"horizon": 16, "lr": 1e-4, "name": "dp3", "ema": true, "dims": [256, 512], "none": null, "neg": -3})");
  EXPECT_EQ(json_get<int>(cfg, "horizon", 4, "cfg"), 16);
  EXPECT_EQ(json_get<int64_t>(cfg, "missing", 4, "cfg"), 4);
  EXPECT_EQ(json_get<int>(cfg, "none", 9, "cfg"), 9);
  EXPECT_DOUBLE_EQ(json_get<double>(cfg, "lr", 0.0, "cfg"), 1e-4);
  EXPECT_DOUBLE_EQ(json_get<double>(cfg, "horizon", 0.0, "cfg"), 16.0);  // integers are numbers
  EXPECT_EQ(json_get<std::string>(cfg, "name", "", "cfg"), "dp3");
  EXPECT_TRUE(json_get<bool>(cfg, "ema", false, "cfg"));
  EXPECT_EQ(json_get<std::vector<int>>(cfg, "dims", {}, "cfg"), (std::vector<int>{256, 512}));
  EXPECT_EQ(json_require<std::string>(cfg, "name", "cfg"), "dp3");
}

TEST(Json, ErrorsNameContextKeyAndType) {
  const auto cfg =
      nlohmann::json::parse(R"({"lr": "fast", "n": 2.5, "neg": -3, "dims": [1, "x"], "big": 300})");
  expect_error([&] { json_get<double>(cfg, "lr", 0.0, "train.json"); },
               "train.json: key 'lr' must be a number, got string");
  expect_error([&] { json_get<int>(cfg, "n", 0, "cfg"); }, "key 'n' must be an integer, got number");
  expect_error([&] { json_get<uint32_t>(cfg, "neg", 0u, "cfg"); }, "key 'neg' must be an integer in range");
  expect_error([&] { json_get<uint8_t>(cfg, "big", uint8_t(0), "cfg"); }, "in range");
  expect_error([&] { json_get<bool>(cfg, "n", false, "cfg"); }, "must be a boolean");
  expect_error([&] { json_get<std::vector<int>>(cfg, "dims", {}, "cfg"); },
               "key 'dims[1]' must be an integer");
  expect_error([&] { json_require<int>(cfg, "absent", "model"); }, "model: missing required key 'absent'");
  expect_error([&] { json_get<int>(nlohmann::json::array(), "k", 0, "ctx"); }, "ctx: expected a JSON object");
}

// JSON numbers convert under the one policy of io/dtype.hpp, as file elements do: an integral float is
// an integer, a non-integral one or a value outside the target's range is refused.
TEST(Json, NumbersFollowTheConversionPolicy) {
  const auto cfg = nlohmann::json::parse(
      R"({"two": 2.0, "big": 9223372036854775808, "big_float": 9223372036854775808.0,
          "edge": 9223372036854774784.0, "huge": 1e300, "neg": -1, "max": 9223372036854775807})");
  EXPECT_EQ(json_get<int>(cfg, "two", 0, "cfg"), 2);
  EXPECT_EQ(json_get<int64_t>(cfg, "edge", 0, "cfg"), INT64_C(9223372036854774784));
  EXPECT_EQ(json_get<int64_t>(cfg, "max", 0, "cfg"), std::numeric_limits<int64_t>::max());
  EXPECT_EQ(json_get<uint64_t>(cfg, "big", 0, "cfg"), uint64_t{1} << 63);
  EXPECT_EQ(json_get<double>(cfg, "huge", 0.0, "cfg"), 1e300);
  expect_error(
      [&] { json_get<int64_t>(cfg, "big", 0, "cfg"); },
      "key 'big' must be an integer in range of int64 (-9223372036854775808 to 9223372036854775807)");
  expect_error([&] { json_get<int64_t>(cfg, "big_float", 0, "cfg"); },
               "key 'big_float' must be an integer in range");
  expect_error([&] { json_get<float>(cfg, "huge", 0.f, "cfg"); },
               "key 'huge' must be a number in range of float32");
  expect_error([&] { json_get<size_t>(cfg, "neg", 0, "cfg"); },
               "key 'neg' must be an integer in range of uint64");
  expect_error([&] { json_get<int>(cfg, "max", 0, "cfg"); }, "in range of int32");
}

TEST(Json, FileRoundTripAndParseErrors) {
  const std::string path = ::testing::TempDir() + "/forediff_io_json_" + std::to_string(::getpid()) + ".json";
  const nlohmann::json j = {{"a", 1}, {"b", {1.5, 2.5}}, {"c", "text"}};
  write_json_file(path, j);
  EXPECT_EQ(read_json_file(path), j);
  std::ofstream(path) << "{\"a\": ";
  expect_error([&] { read_json_file(path); }, path);
  expect_error([&] { read_json_file(path); }, "invalid JSON");
  std::remove(path.c_str());
  expect_error([] { read_json_file("/nonexistent/config.json"); }, "/nonexistent/config.json");
}
