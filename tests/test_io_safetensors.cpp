// safetensors: reading numpy-written golden files of every dtype (F16 and BF16 included, misaligned
// data included), IEEE half / bfloat16 conversion against numpy and torch, C++ write -> read round
// trips, a table of malformed files that must be refused, and atomic writes that fail cleanly.
#include <dirent.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <string>
#include <vector>

#include "conversion_policy_cases.hpp"
#include "forediff/io/json.hpp"
#include "forediff/io/npy.hpp"
#include "forediff/io/safetensors.hpp"

using namespace forediff;

namespace {

std::string golden(const std::string& name) { return std::string(FOREDIFF_GOLDEN_DIR) + "/" + name; }

std::string temp_path(const std::string& name) {
  return ::testing::TempDir() + "/forediff_io_st_" + std::to_string(::getpid()) + "_" + name;
}

const nlohmann::json& expected() {
  static const nlohmann::json j = read_json_file(golden("io_expected.json"));
  return j;
}

template <class T>
void expect_matches(const Tensor<T>& t, const std::string& key) {
  const nlohmann::json& e = expected().at(key);
  EXPECT_EQ(t.shape(), e.at("shape").get<Shape>()) << key;
  const std::vector<T> got = t.to_vector();
  ASSERT_EQ(got.size(), e.at("values").size()) << key;
  for (size_t i = 0; i < got.size(); ++i) {
    if constexpr (std::is_integral_v<T>)
      EXPECT_EQ(static_cast<int64_t>(got[i]), e.at("values")[i].get<int64_t>()) << key << " element " << i;
    else
      EXPECT_EQ(static_cast<double>(got[i]), e.at("values")[i].get<double>()) << key << " element " << i;
  }
}

template <class F>
void expect_error(F&& f, const std::string& fragment) {
  try {
    f();
    ADD_FAILURE() << "no forediff::Error thrown (expected one mentioning '" << fragment << "')";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find(fragment), std::string::npos) << "message: " << e.what();
  }
}

// A safetensors file from a header text (unpadded) and `data_bytes` bytes of data.
std::vector<uint8_t> make_file(const std::string& header, size_t data_bytes, uint64_t declared = UINT64_MAX) {
  const uint64_t n = declared == UINT64_MAX ? header.size() : declared;
  std::string s(8, '\0');
  std::memcpy(&s[0], &n, 8);
  s += header;
  for (size_t i = 0; i < data_bytes; ++i) s += static_cast<char>(i);
  return std::vector<uint8_t>(s.begin(), s.end());
}

std::vector<std::string> files_in(const std::string& dir) {
  std::vector<std::string> out;
  if (DIR* d = ::opendir(dir.c_str())) {
    while (dirent* e = ::readdir(d))
      if (std::strcmp(e->d_name, ".") && std::strcmp(e->d_name, "..")) out.push_back(e->d_name);
    ::closedir(d);
  }
  return out;
}

}  // namespace

TEST(Safetensors, ReadsGoldenFileOfEveryDtype) {
  const SafetensorsFile f = SafetensorsFile::read(golden("io_golden.safetensors"));
  EXPECT_EQ(f.names(), (std::vector<std::string>{"bool", "empty", "f16", "f32", "f64", "i16", "i32", "i64",
                                                 "i8", "u8"}));
  EXPECT_EQ(f.metadata().at("format"), "pt");
  EXPECT_EQ(f.metadata().at("note"), "golden io");
  EXPECT_EQ(f.dtype("f16"), DType::F16);
  EXPECT_EQ(f.dtype("bool"), DType::BOOL);
  EXPECT_EQ(std::string(dtype_name(f.dtype("i64"))), "I64");
  EXPECT_EQ(f.shape("f64"), (Shape{2, 3, 2}));
  EXPECT_TRUE(f.contains("u8"));
  EXPECT_FALSE(f.contains("nope"));
  expect_error([&] { f.get<float>("nope"); }, "no tensor named 'nope'");
  expect_matches(f.get<float>("f32"), "f32");
  expect_matches(f.get<double>("f64"), "f64");
  expect_matches(f.get<float>("f16"), "f16");
  expect_matches(f.get<double>("f16"), "f16");
  expect_matches(f.get<int64_t>("i64"), "i64");
  expect_matches(f.get<int32_t>("i32"), "i32");
  expect_matches(f.get<int64_t>("i16"), "i16");
  expect_matches(f.get<int64_t>("i8"), "i8");
  expect_matches(f.get<uint8_t>("u8"), "u8");
  expect_matches(f.get<uint8_t>("bool"), "bool");
  expect_matches(f.get<float>("empty"), "empty");
  // Conversions: integers to floats, and checked float/int narrowing.
  expect_matches(f.get<double>("i32"), "i32");
  expect_matches(f.get<float>("u8"), "u8");
  expect_error([&] { f.get<int64_t>("f32"); }, "is not an integer");
  expect_error([&] { f.get<int16_t>("i32"); }, "does not fit");
  expect_error([&] { f.get<int16_t>("i32"); }, "io_golden.safetensors");
  const auto all = load_safetensors<double>(golden("io_golden.safetensors"));
  EXPECT_EQ(all.size(), 10u);
}

// The one conversion policy (io/dtype.hpp) on a numpy-written file, and on the writer's narrowing.
struct SafetensorsPolicyFile {
  SafetensorsFile file = SafetensorsFile::read(golden("io_policy.safetensors"));
  template <class T>
  Tensor<T> read(const std::string& name) const {
    return file.get<T>(name);
  }
  std::string source(const std::string& name) const { return "io_policy.safetensors' tensor '" + name + "'"; }
};

TEST(Safetensors, ConversionPolicyOnEveryEdgeCase) {
  conversion_policy::check_every_case(SafetensorsPolicyFile{}, "safetensors");
}

TEST(Safetensors, WriterRefusesValuesTheDtypeCannotHold) {
  SafetensorsWriter w;
  const auto big = Tensor<double>::from_vector({2}, {1.0, 9223372036854775808.0});
  expect_error([&] { w.add("big", big, DType::I64); },
               "tensor 'big': element 1 (9223372036854775808) does not fit int64");
  expect_error([&] { w.add("neg", Tensor<int64_t>::from_vector({1}, {-1}), DType::U8); },
               "does not fit uint8");
  expect_error([&] { w.add("two", Tensor<int64_t>::from_vector({1}, {2}), DType::BOOL); },
               "does not fit bool");
  expect_error([&] { w.add("huge", Tensor<double>::from_vector({1}, {1e300}), DType::F32); },
               "does not fit float32");
  // float16 and bfloat16: a finite value that would round to infinity is refused; infinity itself is not.
  expect_error(
      [&] {
        w.add_f16("h", Tensor<float>::from_vector({2}, {65504.f, 65520.f}));
      },
      "element 1 (65520) does not fit float16 (largest finite 65504)");
  expect_error([&] { w.add_bf16("b", Tensor<float>::from_vector({1}, {std::numeric_limits<float>::max()})); },
               "does not fit bfloat16");
  EXPECT_NO_THROW(w.add_f16("inf", Tensor<float>::from_vector({2}, {65519.f, INFINITY})));
  EXPECT_NO_THROW(w.add("edge", Tensor<double>::from_vector({1}, {9223372036854774784.0}), DType::I64));
  EXPECT_EQ(w.size(), 2u);
}

TEST(Safetensors, ReadsBf16AndMisalignedData) {
  const SafetensorsFile f = SafetensorsFile::read(golden("io_bf16.safetensors"));
  EXPECT_EQ(f.dtype("bf16"), DType::BF16);
  EXPECT_NE(reinterpret_cast<uintptr_t>(f.raw_data("bf16")) % 2, 0u);  // the golden file makes it odd
  expect_matches(f.get<float>("bf16"), "bf16");
  expect_matches(f.get<double>("bf16"), "bf16");
  expect_matches(f.get<float>("odd_f32"), "odd_f32");
  expect_matches(f.get<double>("scalar"), "scalar");
  EXPECT_EQ(f.shape("scalar"), Shape{});
  EXPECT_TRUE(f.metadata().empty());
}

TEST(Safetensors, HalfDecodingMatchesNumpyForEveryBitPattern) {
  const Tensor<float> ref = load_npy<float>(golden("io_half_decoded.npy"));
  ASSERT_EQ(ref.numel(), 65536);
  int mismatches = 0;
  for (uint32_t b = 0; b < 65536; ++b) {
    const float got = half_to_float(static_cast<uint16_t>(b)), want = ref.data()[b];
    const bool same =
        std::isnan(want) ? std::isnan(got) : (got == want && std::signbit(got) == std::signbit(want));
    if (!same && ++mismatches < 5)
      ADD_FAILURE() << "half bits " << b << ": got " << got << ", numpy " << want;
  }
  EXPECT_EQ(mismatches, 0);
}

TEST(Safetensors, HalfAndBf16RoundingMatchNumpyAndTorch) {
  const Tensor<float> in = load_npy<float>(golden("io_round_in.npy"));
  const Tensor<int64_t> f16 = load_npy<int64_t>(golden("io_round_f16_bits.npy"));
  const Tensor<int64_t> bf16 = load_npy<int64_t>(golden("io_round_bf16_bits.npy"));
  ASSERT_EQ(in.numel(), f16.numel());
  ASSERT_EQ(in.numel(), bf16.numel());
  int bad = 0;
  for (int64_t i = 0; i < in.numel(); ++i) {
    const float x = in.data()[i];
    const uint16_t h = float_to_half(x), b = float_to_bf16(x);
    if (std::isnan(x)) {
      EXPECT_TRUE(std::isnan(half_to_float(h)));
      EXPECT_TRUE(std::isnan(bf16_to_float(b)));
      continue;
    }
    if (h != f16.data()[i] && ++bad < 10)
      ADD_FAILURE() << "f16 of " << x << ": " << h << " vs " << f16.data()[i];
    if (b != bf16.data()[i] && ++bad < 10)
      ADD_FAILURE() << "bf16 of " << x << ": " << b << " vs " << bf16.data()[i];
  }
  EXPECT_EQ(bad, 0);
}

TEST(Safetensors, RoundTripsEveryDtype) {
  Generator gen(3);
  const auto f32 = Tensor<float>::randn({4, 3}, gen);
  const auto f64 = Tensor<double>::randn({2, 5}, gen);
  const auto i64 = Tensor<int64_t>::from_vector({3}, {INT64_MIN, 0, INT64_MAX});
  const auto i32 = Tensor<int32_t>::from_vector({2}, {INT32_MIN, INT32_MAX});
  const auto i16 = Tensor<int16_t>::from_vector({2}, {-32768, 32767});
  const auto i8 = Tensor<int8_t>::from_vector({2}, {-128, 127});
  const auto u8 = Tensor<uint8_t>::from_vector({2, 2}, {0, 1, 128, 255});
  const auto mask = Tensor<uint8_t>::from_vector({4}, {0, 1, 1, 0});
  const auto exact = Tensor<float>::from_vector({5}, {1.f, -2.5f, 0.f, 65504.f, 0.00006103515625f});
  const auto empty = Tensor<float>({0, 4});
  const std::string path = temp_path("rt.safetensors");
  SafetensorsWriter w;
  w.add("f32", f32)
      .add("f64", f64)
      .add("i64", i64)
      .add("i32", i32)
      .add("i16", i16)
      .add("i8", i8)
      .add("u8", u8);
  w.add("mask", mask, DType::BOOL).add_f16("f16", exact).add_bf16("bf16", f32).add("empty", empty);
  w.add("f64_as_f32", f64, DType::F32).add("scalar", Tensor<double>::scalar(-4.0));
  w.add("transposed", f32.transpose(0, 1));
  expect_error([&] { w.add("f32", f32); }, "duplicate tensor name 'f32'");
  expect_error([&] { w.add("__metadata__", f32); }, "reserved");
  expect_error([&] { SafetensorsWriter().add("x", Tensor<double>::full({1}, 0.5), DType::I32); },
               "not an integer");
  w.write(path, {{"format", "pt"}, {"epoch", "3"}});

  const SafetensorsFile r = SafetensorsFile::read(path);
  EXPECT_EQ(r.metadata().at("epoch"), "3");
  EXPECT_EQ(r.size(), 14u);
  EXPECT_EQ(r.get<float>("f32").to_vector(), f32.to_vector());
  EXPECT_EQ(r.get<double>("f64").to_vector(), f64.to_vector());
  EXPECT_EQ(r.get<int64_t>("i64").to_vector(), i64.to_vector());
  EXPECT_EQ(r.get<int32_t>("i32").to_vector(), i32.to_vector());
  EXPECT_EQ(r.get<int16_t>("i16").to_vector(), i16.to_vector());
  EXPECT_EQ(r.get<int8_t>("i8").to_vector(), i8.to_vector());
  EXPECT_EQ(r.get<uint8_t>("u8").to_vector(), u8.to_vector());
  EXPECT_EQ(r.dtype("mask"), DType::BOOL);
  EXPECT_EQ(r.get<uint8_t>("mask").to_vector(), mask.to_vector());
  EXPECT_EQ(r.dtype("f16"), DType::F16);
  EXPECT_EQ(r.get<float>("f16").to_vector(), exact.to_vector());
  EXPECT_EQ(r.dtype("bf16"), DType::BF16);
  const auto bf = r.get<float>("bf16").to_vector();
  for (size_t i = 0; i < bf.size(); ++i) EXPECT_EQ(bf[i], bf16_to_float(float_to_bf16(f32.data()[i])));
  EXPECT_EQ(r.shape("empty"), (Shape{0, 4}));
  EXPECT_EQ(r.get<float>("f64_as_f32").to_vector(), f64.to<float>().to_vector());
  EXPECT_EQ(r.get<double>("scalar").shape(), Shape{});
  EXPECT_EQ(r.get<float>("transposed").to_vector(), f32.transpose(0, 1).contiguous().to_vector());
  EXPECT_EQ(r.shape("transposed"), (Shape{3, 4}));

  // Layout: padded header, sorted names, data in name order, 8-byte aligned data start.
  const std::vector<uint8_t> bytes = read_file_bytes(path);
  uint64_t n;
  std::memcpy(&n, bytes.data(), 8);
  EXPECT_EQ(n % 8, 0u);
  const auto header = nlohmann::json::parse(bytes.begin() + 8, bytes.begin() + 8 + static_cast<long>(n));
  EXPECT_EQ(header.at("bf16").at("data_offsets")[0], 0);
  EXPECT_EQ(bytes, w.serialize({{"format", "pt"}, {"epoch", "3"}}));
  std::remove(path.c_str());
}

TEST(Safetensors, SaveSafetensorsMapAndPythonReadsIt) {
  Generator gen(11);
  std::map<std::string, Tensor<float>> m = {{"b.weight", Tensor<float>::randn({3, 2}, gen)},
                                            {"a.bias", Tensor<float>::from_vector({2}, {0.5f, -1.f})}};
  const std::string path = temp_path("map.safetensors");
  save_safetensors(path, m, {{"k", "v"}});
  const auto back = load_safetensors<float>(path);
  EXPECT_EQ(back.at("b.weight").to_vector(), m.at("b.weight").to_vector());
  // The pure-numpy reader in tests/reference/golden.py reads our file.
  const std::string script = temp_path("check.py");
  std::ofstream(script) << "import sys\nsys.path.insert(0, sys.argv[2])\nimport golden\n"
                           "t, meta = golden.load_safetensors(sys.argv[1])\n"
                           "assert meta.pop('forediff.data_crc32'), meta\n"
                           "assert meta == {'k': 'v'}, meta\n"
                           "assert t['a.bias'].tolist() == [0.5, -1.0], t['a.bias']\n"
                           "assert t['b.weight'].shape == (3, 2)\n";
  const std::string cmd = std::string(FOREDIFF_PYTHON) + " " + script + " " + path + " " +
                          FOREDIFF_SOURCE_DIR + "/tests/reference";
  EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
  std::remove(path.c_str());
  std::remove(script.c_str());
}

struct MalformedCase {
  const char* name;
  std::vector<uint8_t> bytes;
  const char* reason;
};

TEST(Safetensors, RejectsMalformedFiles) {
  const std::string ok_header = R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})";
  std::vector<uint8_t> truncated_data = make_file(ok_header, 8);
  truncated_data.resize(truncated_data.size() - 3);
  const std::vector<MalformedCase> cases = {
      {"empty_file", {}, "8-byte header length"},
      {"truncated_length", {16, 0, 0}, "8-byte header length"},
      {"truncated_header", make_file(ok_header, 0, ok_header.size() + 50), "truncated header"},
      {"huge_header_length", make_file(ok_header, 8, uint64_t(1) << 40), "limit"},
      {"header_length_max", make_file(ok_header, 8, UINT64_MAX - 1), "limit"},
      {"zero_header_length", make_file("", 8, 0), "JSON object"},
      {"bad_json", make_file(R"({"a":{"dtype":"F32",)", 0), "invalid JSON"},
      {"bad_json_trailing", make_file(ok_header + "}", 8), "invalid JSON"},
      {"invalid_utf8", make_file("{\"\xff\":{}}", 0), "invalid JSON"},
      {"non_object_json", make_file("[1,2,3]", 0), "JSON object"},
      {"entry_not_object", make_file(R"({"a":[1]})", 0), "entry must be an object"},
      {"missing_field", make_file(R"({"a":{"dtype":"F32","shape":[2]}})", 8), "needs the fields"},
      {"unknown_field", make_file(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8],"x":1}})", 8),
       "unknown field 'x'"},
      {"truncated_data", truncated_data, "past the end"},
      {"offsets_past_end", make_file(R"({"a":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}})", 8),
       "past the end"},
      {"overlapping",
       make_file(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
                 R"("b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}})",
                 12),
       "overlap"},
      {"same_offsets",
       make_file(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
                 R"("b":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}})",
                 8),
       "overlap"},
      {"gapped",
       make_file(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
                 R"("b":{"dtype":"F32","shape":[2],"data_offsets":[12,20]}})",
                 20),
       "gap"},
      {"not_starting_at_zero", make_file(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}})", 12),
       "offset 0"},
      {"trailing_data", make_file(ok_header, 12), "trailing bytes"},
      {"end_before_begin", make_file(R"({"a":{"dtype":"F32","shape":[0],"data_offsets":[8,4]}})", 8),
       "end before"},
      {"byte_size_mismatch", make_file(R"({"a":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}})", 8),
       "byte size mismatch"},
      {"byte_size_mismatch_f16", make_file(R"({"a":{"dtype":"F16","shape":[2],"data_offsets":[0,8]}})", 8),
       "byte size mismatch"},
      {"unknown_dtype", make_file(R"({"a":{"dtype":"F8_E4M3","shape":[2],"data_offsets":[0,2]}})", 2),
       "unknown dtype 'F8_E4M3'"},
      {"dtype_not_string", make_file(R"({"a":{"dtype":4,"shape":[2],"data_offsets":[0,8]}})", 8),
       "dtype must be a string"},
      {"negative_shape", make_file(R"({"a":{"dtype":"F32","shape":[-2],"data_offsets":[0,8]}})", 8),
       "non-negative"},
      {"fractional_shape", make_file(R"({"a":{"dtype":"F32","shape":[2.0],"data_offsets":[0,8]}})", 8),
       "non-negative"},
      {"shape_not_array", make_file(R"({"a":{"dtype":"F32","shape":2,"data_offsets":[0,8]}})", 8),
       "shape must be an array"},
      {"shape_overflow",
       make_file(R"({"a":{"dtype":"F32","shape":[4294967296,4294967296],"data_offsets":[0,8]}})", 8),
       "overflows"},
      {"shape_overflow_bytes",
       make_file(R"({"a":{"dtype":"F64","shape":[2305843009213693952,4],"data_offsets":[0,8]}})", 8),
       "overflows"},
      {"shape_entry_overflow",
       make_file(R"({"a":{"dtype":"U8","shape":[18446744073709551615,0],"data_offsets":[0,0]}})", 0),
       "overflows"},
      {"negative_offsets", make_file(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[-8,0]}})", 8),
       "data_offsets must"},
      {"three_offsets", make_file(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8,8]}})", 8),
       "data_offsets must"},
      {"duplicate_names",
       make_file(R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},)"
                 R"("a":{"dtype":"F32","shape":[2],"data_offsets":[8,16]}})",
                 16),
       "duplicate key 'a'"},
      {"duplicate_metadata_key", make_file(R"({"__metadata__":{"k":"1","k":"2"}})", 0), "duplicate key 'k'"},
      {"metadata_non_string", make_file(R"({"__metadata__":{"epoch":3}})", 0), "must be a string"},
      {"metadata_not_object", make_file(R"({"__metadata__":"x"})", 0), "__metadata__ must be an object"},
      {"bool_byte_not_0_1", make_file(R"({"a":{"dtype":"BOOL","shape":[8],"data_offsets":[0,8]}})", 8),
       "BOOL"},
      // A shape nested 100000 deep: refused while parsing (its error message once dumped it recursively).
      {"deeply_nested_shape",
       make_file(R"({"a":{"dtype":"F32","shape":)" + std::string(100000, '[') + std::string(100000, ']') +
                     R"(,"data_offsets":[0,0]}})",
                 0),
       "nested deeper than"},
      // Zero elements, but strides that overflow int64.
      {"zero_size_shape_with_overflowing_strides",
       make_file(R"({"a":{"dtype":"F32","shape":[0,4444444444,4444444444],"data_offsets":[0,0]}})", 0),
       "overflows"},
      {"checksum_malformed", make_file(R"({"__metadata__":{"forediff.data_crc32":"xyz"}})", 0),
       "must be 8 lowercase hex digits"},
  };
  for (const MalformedCase& c : cases) {
    SCOPED_TRACE(c.name);
    const std::string source = std::string("bad_") + c.name + ".safetensors";
    // BOOL bytes are validated when the tensor is converted, the rest when the file is opened.
    expect_error(
        [&] {
          const SafetensorsFile f = SafetensorsFile::parse(c.bytes, source);
          for (const auto& name : f.names()) f.get<float>(name);
        },
        c.reason);
    expect_error(
        [&] {
          const SafetensorsFile f = SafetensorsFile::parse(c.bytes, source);
          for (const auto& name : f.names()) f.get<float>(name);
        },
        source);
  }
  // The same checks apply to files on disk, and the message names the path.
  const std::string path = temp_path("bad.safetensors");
  write_file_atomic(path, cases[5].bytes);
  expect_error([&] { SafetensorsFile::read(path); }, path);
  std::remove(path.c_str());
  expect_error([] { SafetensorsFile::read("/nonexistent/x.safetensors"); }, "/nonexistent/x.safetensors");
}

// Every file the writer writes records the CRC-32 of its data (zlib's, which the Python check below
// recomputes); the reader verifies it, so changed weight bytes are an error rather than other weights.
TEST(Safetensors, ChecksumIsRecordedAndVerified) {
  SafetensorsWriter w;
  w.add("w", Tensor<float>::arange(0, 64, 1).reshape({8, 8}));
  w.add("b", Tensor<double>::ones({3}));
  const std::string path = temp_path("crc.safetensors");
  w.write(path, {{"format", "pt"}});
  const SafetensorsFile f = SafetensorsFile::read(path);
  ASSERT_EQ(f.metadata().count(kSafetensorsChecksumKey), 1u);
  EXPECT_EQ(f.metadata().at("format"), "pt");
  const std::string script = temp_path("crc.py");
  std::ofstream(script) << "import json, struct, sys, zlib\n"
                           "b = open(sys.argv[1], 'rb').read()\n"
                           "n = struct.unpack('<Q', b[:8])[0]\n"
                           "meta = json.loads(b[8:8 + n])['__metadata__']\n"
                           "assert meta['forediff.data_crc32'] == '%08x' % zlib.crc32(b[8 + n:]), meta\n";
  const std::string cmd = std::string(FOREDIFF_PYTHON) + " " + script + " " + path;
  EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
  std::remove(script.c_str());

  std::vector<uint8_t> bytes = read_file_bytes(path);
  bytes[bytes.size() - 5] ^= 0x01;  // one bit of the last tensor
  expect_error([&] { SafetensorsFile::parse(bytes, "flipped.safetensors"); },
               "the data's CRC-32 is");
  expect_error([&] { SafetensorsFile::parse(bytes, "flipped.safetensors"); }, "corrupt");
  // A record copied from another file's metadata is replaced by the writer's own.
  w.write(path, {{kSafetensorsChecksumKey, "00000000"}});
  EXPECT_EQ(SafetensorsFile::read(path).metadata().at(kSafetensorsChecksumKey), f.metadata().at(kSafetensorsChecksumKey));
  // Files without the record (other writers) are read as they are.
  EXPECT_NO_THROW(SafetensorsFile::parse(make_file(R"({"a":{"dtype":"U8","shape":[2],"data_offsets":[0,2]}})", 2),
                                         "foreign.safetensors"));
  std::remove(path.c_str());
}

TEST(Safetensors, AcceptsEdgeCasesTheFormatAllows) {
  // Zero-size tensors sharing an offset, padding spaces, null metadata, header not a multiple of 8.
  const auto f = SafetensorsFile::parse(
      make_file(
          R"({"__metadata__":null,"e":{"dtype":"F32","shape":[0,3],"data_offsets":[0,0]},)"
          R"("a":{"dtype":"U8","shape":[3],"data_offsets":[0,3]},"z":{"dtype":"I64","shape":[0],"data_offsets":[3,3]}}   )",
          3),
      "edge.safetensors");
  EXPECT_EQ(f.names(), (std::vector<std::string>{"a", "e", "z"}));
  EXPECT_EQ(f.get<int64_t>("a").to_vector(), (std::vector<int64_t>{0, 1, 2}));
  EXPECT_EQ(f.get<float>("e").shape(), (Shape{0, 3}));
  const auto none = SafetensorsFile::parse(make_file("{}", 0), "empty.safetensors");
  EXPECT_EQ(none.size(), 0u);
}

TEST(AtomicFile, FailedWriteLeavesExistingFileAndNoTemporary) {
  const std::string dir = temp_path("atomic_dir");
  ASSERT_EQ(::mkdir(dir.c_str(), 0755), 0);
  const std::string target = dir + "/model.safetensors";
  SafetensorsWriter w;
  w.add("x", Tensor<float>::ones({4}));
  w.write(target);
  const std::vector<uint8_t> before = read_file_bytes(target);

  // A writer abandoned mid-way (as when an exception unwinds) leaves the old file and no temporary.
  {
    AtomicFileWriter a(target);
    a.write("partial", 7);
  }
  EXPECT_EQ(read_file_bytes(target), before);
  EXPECT_EQ(files_in(dir), std::vector<std::string>{"model.safetensors"});

  // A rename that fails (the target is a directory) throws naming it, and removes the temporary.
  const std::string sub = dir + "/sub";
  ASSERT_EQ(::mkdir(sub.c_str(), 0755), 0);
  const std::string inner = sub + "/keep";
  std::ofstream(inner) << "x";
  expect_error([&] { w.write(sub); }, sub);
  EXPECT_EQ(files_in(dir).size(), 2u);

  // A directory that does not exist: the error names the path and nothing is created.
  expect_error([&] { w.write(dir + "/missing/model.safetensors"); }, dir + "/missing/model.safetensors");
  expect_error([&] { write_json_file(dir + "/missing/c.json", nlohmann::json::object()); }, "missing/c.json");
  EXPECT_EQ(files_in(dir).size(), 2u);
  EXPECT_EQ(read_file_bytes(target), before);

  // A successful write replaces the file.
  SafetensorsWriter w2;
  w2.add("y", Tensor<double>::ones({2}));
  w2.write(target);
  EXPECT_TRUE(SafetensorsFile::read(target).contains("y"));
  EXPECT_EQ(files_in(dir).size(), 2u);
  std::remove(inner.c_str());
  ::rmdir(sub.c_str());
  std::remove(target.c_str());
  ::rmdir(dir.c_str());
}
