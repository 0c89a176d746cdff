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

// Untrusted documents are parsed with a nesting limit, checked while parsing: a value nested 100000
// deep (a few hundred KB) is refused before it exists, so no recursive walk of it can overflow the stack.
TEST(Json, NestingDeeperThanTheLimitIsRefusedWhileParsing) {
  auto nested = [](int depth, const std::string& open, const std::string& close) {
    std::string s;
    for (int i = 0; i < depth; ++i) s += open;
    s += "1";
    for (int i = 0; i < depth; ++i) s += close;
    return s;
  };
  EXPECT_NO_THROW(parse_json_text(nested(kJsonMaxDepth, "[", "]"), "doc"));
  expect_error([&] { parse_json_text(nested(kJsonMaxDepth + 1, "[", "]"), "doc"); },
               "doc: JSON nested deeper than 64 levels is refused");
  expect_error([&] { parse_json_text(nested(100000, "[", "]"), "doc"); }, "nested deeper");
  expect_error([&] { parse_json_text(nested(100000, "{\"k\":", "}"), "doc"); }, "nested deeper");
  const std::string path = ::testing::TempDir() + "/forediff_io_json_deep_" + std::to_string(::getpid()) + ".json";
  std::ofstream(path) << "{\"lr\": " << nested(100000, "[", "]") << "}";
  expect_error([&] { read_json_file(path); }, path);
  std::remove(path.c_str());
}

TEST(Json, DuplicateKeysAreRefused) {
  expect_error([] { parse_json_text(R"({"lr": 1, "lr": 2})", "train.json"); }, "train.json: duplicate key 'lr'");
  expect_error([] { parse_json_text(R"({"a": {"b": 1, "b": 1}})", "doc"); }, "duplicate key 'b'");
  EXPECT_NO_THROW(parse_json_text(R"({"a": {"b": 1}, "c": {"b": 1}})", "doc"));
}

// Error messages quote values through json_excerpt, which is bounded in length and never recurses.
TEST(Json, ExcerptsAreShortAndSafeForAnyValue) {
  EXPECT_EQ(json_excerpt(nlohmann::json(2.5)), "2.5");
  EXPECT_EQ(json_excerpt(nlohmann::json::parse("[1,2,3]")), "[1,2,3]");
  EXPECT_EQ(json_excerpt(nlohmann::json::parse(R"([{"id":"delta"}])")), R"([{"id":"delta"}])");
  EXPECT_EQ(json_excerpt(nlohmann::json(std::vector<int>(1000, 1))), "an array of 1000 elements");
  EXPECT_EQ(json_excerpt(nlohmann::json::parse("[[[[[[[[[[1]]]]]]]]]]")), "an array of 1 elements");
  EXPECT_LE(json_excerpt(nlohmann::json(std::string(100000, 'x'))).size(), 70u);
  nlohmann::json deep = nlohmann::json::array();
  nlohmann::json* inner = &deep;
  for (int i = 0; i < 100000; ++i) {
    inner->push_back(nlohmann::json::array());
    inner = &inner->back();
  }
  EXPECT_EQ(json_excerpt(deep), "an array of 1 elements");
  expect_error([] { json_get<double>(nlohmann::json{{"k", "x"}}, "k", 0.0, "cfg"); }, "got string \"x\"");
}
