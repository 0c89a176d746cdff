// Zarr v2 reader and writer: stores written by python zarr (tests/reference/gen_zarr.py) read back
// exactly; stores written here read back in python zarr (check_zarr_roundtrip.py); damaged stores fail
// with errors naming the file and the reason.
#include <gtest/gtest.h>

#include <cstdlib>
#include <filesystem>
#include <string>

#include "conversion_policy_cases.hpp"
#include "forediff/data/replay_buffer.hpp"
#include "forediff/io/zarr.hpp"
#include "zarr_test_util.hpp"

using namespace forediff;
using zarr_test::copy_golden;
using zarr_test::golden_dir;
using zarr_test::load_golden;
using zarr_test::ScratchDir;
using zarr_test::tensors_equal;

namespace {

std::string g(const std::string& rel) { return golden_dir() + "/" + rel; }

// Runs f, expecting a forediff::Error whose message contains every one of `parts`.
template <class F>
void expect_error(F&& f, std::initializer_list<std::string> parts) {
  try {
    f();
    ADD_FAILURE() << "expected forediff::Error";
  } catch (const Error& e) {
    const std::string msg = e.what();
    for (const auto& p : parts)
      EXPECT_NE(msg.find(p), std::string::npos) << "message '" << msg << "' lacks '" << p << "'";
  }
}

void skip_without_blosc() {
  if (!blosc_available()) GTEST_SKIP() << "built without libblosc";
}

}  // namespace

TEST(ZarrRead, Dp3StoreBloscMatchesPython) {
  if (!blosc_available()) GTEST_SKIP() << "built without libblosc";
  const ZarrGroup root = ZarrGroup::open(g("dp3_blosc.zarr"));
  EXPECT_EQ(root.groups(), (std::vector<std::string>{"data", "meta"}));
  EXPECT_EQ(root.group("data").arrays(),
            (std::vector<std::string>{"action", "depth", "img", "point_cloud", "state"}));
  EXPECT_EQ(root.attrs().at("task"), "golden");
  const ZarrArray pc = root.array("data/point_cloud");
  EXPECT_EQ(pc.shape(), (Shape{250, 64, 6}));
  EXPECT_EQ(pc.chunks(), (Shape{100, 64, 6}));
  EXPECT_EQ(pc.dtype(), DType::F32);
  EXPECT_EQ(pc.compressor().id, "blosc");
  EXPECT_EQ(pc.compressor().cname, "zstd");
  EXPECT_EQ(pc.compressor().clevel, 3);
  EXPECT_EQ(pc.compressor().shuffle, 1);
  EXPECT_TRUE(tensors_equal(pc.read<float>(), load_golden<float>("dp3/point_cloud")));
  EXPECT_TRUE(tensors_equal(root.array("data/state").read<float>(), load_golden<float>("dp3/state")));
  EXPECT_TRUE(tensors_equal(root.array("data/action").read<float>(), load_golden<float>("dp3/action")));
  EXPECT_TRUE(tensors_equal(root.array("data/depth").read<float>(), load_golden<float>("dp3/depth")));
  EXPECT_TRUE(tensors_equal(root.array("data/img").read<uint8_t>(), load_golden<uint8_t>("dp3/img")));
  EXPECT_TRUE(tensors_equal(root.array("meta/episode_ends").read<int64_t>(),
                            load_golden<int64_t>("dp3/episode_ends")));
  // Converting on read: uint8 image to float.
  EXPECT_TRUE(tensors_equal(root.array("data/img").read<float>(), load_golden<float>("dp3/img")));
}

TEST(ZarrRead, Dp3StoreUncompressedMatchesPython) {
  const ZarrArray pc = ZarrArray::open(g("dp3_raw.zarr/data/point_cloud"));
  EXPECT_TRUE(pc.compressor().is_none());
  EXPECT_TRUE(tensors_equal(pc.read<float>(), load_golden<float>("dp3/point_cloud")));
  EXPECT_TRUE(tensors_equal(ZarrArray::open(g("dp3_raw.zarr/meta/episode_ends")).read<int64_t>(),
                            load_golden<int64_t>("dp3/episode_ends")));
}

TEST(ZarrRead, RowRangesAcrossChunkBoundaries) {
  const Tensor<float> full = load_golden<float>("dp3/state");
  for (const char* store : {"dp3_raw.zarr", "dp3_blosc.zarr"}) {
    if (std::string(store) == "dp3_blosc.zarr" && !blosc_available()) continue;
    const ZarrArray a = ZarrArray::open(g(std::string(store) + "/data/state"));
    for (auto [b, e] : std::vector<std::pair<int64_t, int64_t>>{
             {0, 1}, {0, 100}, {99, 101}, {37, 237}, {200, 250}, {249, 250}, {120, 120}, {0, 250}}) {
      const Tensor<float> part = a.read_rows<float>(b, e);
      EXPECT_TRUE(tensors_equal(part, full.narrow(0, b, e - b).contiguous()))
          << store << " rows " << b << ".." << e;
    }
    expect_error([&] { a.read_rows<float>(10, 251); }, {"read_rows", "251"});
    expect_error([&] { a.read_rows<float>(20, 10); }, {"read_rows"});
  }
}

TEST(ZarrRead, RowRangeReadsOnlyTheChunksItNeeds) {
  ScratchDir tmp("zarr_rows");
  const std::string arr = copy_golden("dp3_raw.zarr/data/action", tmp);
  // Break chunk 0: any read touching it must fail, reads of rows >= 100 must not.
  zarr_test::write_bytes(arr + "/0.0", {1, 2, 3});
  const ZarrArray a = ZarrArray::open(arr);
  const Tensor<float> full = load_golden<float>("dp3/action");
  EXPECT_TRUE(tensors_equal(a.read_rows<float>(100, 250), full.narrow(0, 100, 150).contiguous()));
  expect_error([&] { a.read_rows<float>(99, 101); }, {"0.0", "3 bytes", "must be 1600 bytes"});
}

TEST(ZarrRead, EveryDtypeWithPartialEdgeChunks) {
  for (const char* store : {"dtypes_raw.zarr", "dtypes_blosc.zarr"}) {
    if (std::string(store) == "dtypes_blosc.zarr" && !blosc_available()) continue;
    const ZarrGroup root = ZarrGroup::open(g(store));
    EXPECT_EQ(root.arrays(),
              (std::vector<std::string>{"b1", "f2", "f4", "f8", "i1", "i2", "i4", "i8", "u1"}));
    EXPECT_EQ(root.array("f4").chunks(), (Shape{10, 2}));
    EXPECT_TRUE(tensors_equal(root.array("f4").read<float>(), load_golden<float>("dtypes/f4")));
    EXPECT_TRUE(tensors_equal(root.array("f8").read<double>(), load_golden<double>("dtypes/f8")));
    EXPECT_TRUE(tensors_equal(root.array("i8").read<int64_t>(), load_golden<int64_t>("dtypes/i8")));
    EXPECT_TRUE(tensors_equal(root.array("i4").read<int64_t>(), load_golden<int64_t>("dtypes/i4")));
    EXPECT_TRUE(tensors_equal(root.array("u1").read<uint8_t>(), load_golden<uint8_t>("dtypes/u1")));
    EXPECT_TRUE(tensors_equal(root.array("b1").read<uint8_t>(), load_golden<uint8_t>("dtypes/b1")));
    EXPECT_TRUE(tensors_equal(root.array("f2").read<float>(), load_golden<float>("dtypes/f2")));
    EXPECT_TRUE(tensors_equal(root.array("i2").read<int16_t>(), load_golden<int16_t>("dtypes/i2")));
    EXPECT_TRUE(tensors_equal(root.array("i1").read<int8_t>(), load_golden<int8_t>("dtypes/i1")));
    EXPECT_EQ(root.array("f2").dtype(), DType::F16);
    EXPECT_EQ(root.array("i1").dtype_string(), "|i1");
    EXPECT_EQ(root.array("b1").dtype(), DType::BOOL);
    EXPECT_TRUE(tensors_equal(root.array("i8").read_rows<int64_t>(7, 21),
                              load_golden<int64_t>("dtypes/i8").narrow(0, 7, 14).contiguous()));
    // A value that does not fit the requested type is an error, not a silent wrap.
    expect_error([&] { root.array("i8").read<uint8_t>(); }, {"does not fit"});
  }
}

// The one conversion policy (io/dtype.hpp) on arrays python zarr wrote: the same refusals as npy,
// npz and safetensors, with errors naming the array and the element.
struct ZarrPolicyStore {
  ZarrGroup root = ZarrGroup::open(g("policy.zarr"));
  template <class T>
  Tensor<T> read(const std::string& name) const {
    return root.array(name).read<T>();
  }
  std::string source(const std::string& name) const { return "policy.zarr/" + name + "' (chunk 0)"; }
};

TEST(ZarrRead, ConversionPolicyOnEveryEdgeCase) {
  conversion_policy::check_every_case(ZarrPolicyStore{}, "zarr");
}

TEST(ZarrRead, ConversionErrorsNameTheElementOfTheWholeArray) {
  // dtypes/f8 holds non-integral values from element 0; a range read names the array's own index.
  const ZarrArray f8 = ZarrArray::open(g("dtypes_raw.zarr/f8"));
  expect_error([&] { f8.read_rows<int64_t>(12, 14); },
               {"dtypes_raw.zarr/f8", "chunk 1.0", "element 60 (", "is not an integer, as int64 requires"});
}

TEST(ZarrRead, OtherBloscCodecsNestedKeysScalarsAndEmptyArrays) {
  skip_without_blosc();
  const Tensor<float> arr3 = load_golden<float>("misc/arr3");
  const ZarrGroup misc = ZarrGroup::open(g("misc.zarr"));
  EXPECT_TRUE(tensors_equal(misc.array("lz4").read<float>(), arr3));
  EXPECT_TRUE(tensors_equal(misc.array("zlib_inner").read<float>(), arr3));
  EXPECT_TRUE(tensors_equal(misc.array("default_chunks").read<float>(), arr3));
  const ZarrArray nested = ZarrArray::open(g("nested.zarr"));
  EXPECT_EQ(nested.dimension_separator(), '/');
  EXPECT_TRUE(tensors_equal(nested.read<float>(), arr3));
  EXPECT_TRUE(tensors_equal(nested.read_rows<float>(3, 7), arr3.narrow(0, 3, 4).contiguous()));
  const Tensor<double> scalar = misc.array("scalar").read<double>();
  EXPECT_EQ(scalar.dim(), 0);
  EXPECT_EQ(scalar.item(), 2.5);
  const Tensor<float> empty = misc.array("empty").read<float>();
  EXPECT_EQ(empty.shape(), (Shape{0, 4}));
}

// Asked for, missing chunks read as fill_value exactly as python zarr reads them.
TEST(ZarrRead, MissingChunksReadAsFillValueWhenAskedFor) {
  skip_without_blosc();
  const ZarrGroup fills = ZarrGroup::open(g("fills.zarr"));
  const ZarrMissingChunks fill = ZarrMissingChunks::kFillValue;
  EXPECT_TRUE(tensors_equal(fills.array("neg").read<float>(fill), load_golden<float>("fills/neg")));
  EXPECT_TRUE(tensors_equal(fills.array("nan").read<float>(fill), load_golden<float>("fills/nan")));
  EXPECT_TRUE(tensors_equal(fills.array("inf").read<double>(fill), load_golden<double>("fills/inf")));
  EXPECT_TRUE(tensors_equal(fills.array("int").read<int64_t>(fill), load_golden<int64_t>("fills/int")));
  EXPECT_TRUE(tensors_equal(fills.array("none").read<float>(fill), load_golden<float>("fills/none")));
  EXPECT_TRUE(tensors_equal(fills.array("bool").read<uint8_t>(fill), load_golden<uint8_t>("fills/bool")));
  // A NaN fill cannot become an integer, but only matters when a missing chunk (rows 10..19) is read.
  expect_error([&] { fills.array("nan").read_rows<int64_t>(10, 20, fill); }, {"fill_value", "nan", "int64"});
  EXPECT_NO_THROW(fills.array("nan").read_rows<float>(0, 10, fill));
}

// By default a missing chunk is an error naming it: a deleted chunk must not become zeros that a
// trainer learns from.
TEST(ZarrRead, MissingChunksAreAnErrorByDefault) {
  skip_without_blosc();
  const ZarrGroup fills = ZarrGroup::open(g("fills.zarr"));
  expect_error([&] { fills.array("neg").read<float>(); }, {"fills.zarr/neg", "is missing", "kFillValue"});
  expect_error([&] { fills.array("nan").read_rows<float>(10, 20); }, {"chunk 1", "is missing"});
  EXPECT_NO_THROW(fills.array("nan").read_rows<float>(0, 10));  // only the chunk that exists

  ScratchDir tmp("zarr_missing");
  const std::string store = tmp / "store.zarr";
  ZarrGroup root = ZarrGroup::create(store);
  ZarrWriteOptions o;
  o.chunk_rows = 4;
  root.create_group("data").create_array("action", Tensor<float>::ones({12, 2}), o);
  root.create_group("meta").create_array("episode_ends", Tensor<int64_t>::from_vector({1}, {12}));
  std::filesystem::remove(store + "/data/action/1.0");
  expect_error([&] { ReplayBuffer<float>::load(store, {"action"}); }, {"data/action", "chunk 1.0 is missing"});
  const auto rb = ReplayBuffer<float>::load(store, {"action"}, "meta/episode_ends", ZarrMissingChunks::kFillValue);
  EXPECT_EQ(rb["action"].at({5, 1}), 0.f);
  EXPECT_EQ(rb["action"].at({9, 1}), 1.f);
}

// Allocation follows what the store can supply, not what its metadata claims: the limits are checked and
// every chunk is found before the output exists.
TEST(ZarrRead, MetadataCannotMakeAReadAllocateWithoutBound) {
  ScratchDir tmp("zarr_alloc");
  auto array_with = [&](const std::string& name, const nlohmann::json& shape, const nlohmann::json& chunks,
                        const std::string& dtype) {
    const std::string dir = tmp / name;
    std::filesystem::create_directories(dir);
    zarr_test::write_text(dir + "/.zarray", nlohmann::json{{"zarr_format", 2},
                                                           {"shape", shape},
                                                           {"chunks", chunks},
                                                           {"dtype", dtype},
                                                           {"compressor", nullptr},
                                                           {"fill_value", 0},
                                                           {"order", "C"},
                                                           {"filters", nullptr}}
                                                .dump());
    return dir;
  };
  // 2^36 float32 elements (256 GiB) and no chunk at all.
  const std::string huge = array_with("huge", {int64_t{1} << 36}, {int64_t{1} << 20}, "<f4");
  expect_error([&] { ZarrArray::open(huge).read<float>(); }, {"needs 274877906944 bytes", "kZarrMaxReadBytes"});
  expect_error([&] { ZarrArray::open(huge).read_rows<float>(0, 1 << 22); }, {"chunk 0 is missing"});
  expect_error([&] { ZarrArray::open(huge).read<float>(ZarrMissingChunks::kFillValue); }, {"kZarrMaxReadBytes"});
  // A chunk of 2 GiB is above the per-chunk limit, whatever its file (a tiny Blosc frame claiming it).
  expect_error([&] { ZarrArray::open(array_with("big_chunk", {int64_t{1} << 29}, {int64_t{1} << 29}, "<f4")); },
               {"larger than the limit", "kZarrMaxChunkBytes"});
  // The chunk grid of a shape near INT64_MAX is formed without overflow.
  const std::string edge =
      array_with("edge", {std::numeric_limits<int64_t>::max()}, {int64_t{1} << 20}, "|u1");
  expect_error([&] { ZarrArray::open(edge).read_rows<uint8_t>(0, 1); }, {"chunk 0 is missing"});
  zarr_test::write_text(edge + "/0", std::string(size_t{1} << 20, '\x07'));
  EXPECT_EQ(ZarrArray::open(edge).read_rows<uint8_t>(0, 1).to_vector(), std::vector<uint8_t>{7});
  const int64_t last = std::numeric_limits<int64_t>::max();
  expect_error([&] { ZarrArray::open(edge).read_rows<uint8_t>(last - 1, last); }, {"is missing"});
  expect_error([&] { ZarrArray::open(array_with("wide", {std::numeric_limits<int64_t>::max()}, {int64_t{1} << 20}, "<f8")); },
               {"overflows int64"});
}

TEST(ZarrRead, DeeplyNestedMetadataIsRefused) {
  ScratchDir tmp("zarr_deep");
  const std::string arr = copy_golden("dtypes_raw.zarr/f4", tmp);
  zarr_test::write_text(arr + "/.zarray", "{\"zarr_format\": 2, \"shape\": " + std::string(100000, '[') +
                                              std::string(100000, ']') + "}");
  expect_error([&] { ZarrArray::open(arr); }, {".zarray", "nested deeper than"});
}

// ---- damaged metadata ----

class ZarrBadMetadata : public ::testing::Test {
 protected:
  void SetUp() override {
    arr_ = copy_golden("dtypes_raw.zarr/f4", tmp_);
    meta_ = nlohmann::json::parse(zarr_test::read_text(arr_ + "/.zarray"));
  }
  void rewrite(const nlohmann::json& j) { zarr_test::write_text(arr_ + "/.zarray", j.dump()); }
  ScratchDir tmp_{"zarr_meta"};
  std::string arr_;
  nlohmann::json meta_;
};

TEST_F(ZarrBadMetadata, MalformedJson) {
  zarr_test::write_text(arr_ + "/.zarray", "{\"zarr_format\": 2, \"shape\": [23, 5");
  expect_error([&] { ZarrArray::open(arr_); }, {".zarray", "invalid JSON"});
  zarr_test::write_text(arr_ + "/.zarray", "[1, 2]");
  expect_error([&] { ZarrArray::open(arr_); }, {".zarray", "JSON object"});
}

TEST_F(ZarrBadMetadata, MissingFieldsAndWrongFormat) {
  auto j = meta_;
  j.erase("chunks");
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {".zarray", "'chunks'"});
  j = meta_;
  j["zarr_format"] = 3;
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"zarr_format"});
  expect_error([&] { ZarrArray::open(tmp_.str()); }, {"not a zarr array"});
}

TEST_F(ZarrBadMetadata, ShapeAndChunks) {
  auto j = meta_;
  j["chunks"] = {10};
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"'shape' [23,5]", "'chunks' [10]", "differ in length"});
  j["chunks"] = {10, 0};
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"must be positive"});
  j["chunks"] = {10, 2};
  j["shape"] = {-1, 5};
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"negative"});
  j["shape"] = {"23", 5};
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"'shape[0]' must be an integer"});
  j["shape"] = {int64_t{1} << 62, int64_t{1} << 10};
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"overflow"});
}

TEST_F(ZarrBadMetadata, OrderDtypeFiltersCompressor) {
  auto j = meta_;
  j["order"] = "F";
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"order \"F\"", "not supported"});
  for (const char* dt : {">f4", "<c8", "<U4", "|O", "<u4"}) {
    j = meta_;
    j["dtype"] = dt;
    rewrite(j);
    expect_error([&] { ZarrArray::open(arr_); }, {std::string("dtype '") + dt + "'", "not supported"});
  }
  j = meta_;
  j["dtype"] = nlohmann::json::array({nlohmann::json::array({"a", "<f4"})});
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"structured"});
  j = meta_;
  j["filters"] = nlohmann::json::array({{{"id", "delta"}, {"dtype", "<f4"}}});
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"filters", "delta", "not supported"});
  j = meta_;
  j["compressor"] = {{"id", "zlib"}, {"level", 1}};
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"compressor 'zlib'", "not supported"});
  j = meta_;
  j["fill_value"] = "banana";
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"fill_value", "banana"});
  j = meta_;
  j["dimension_separator"] = "_";
  rewrite(j);
  expect_error([&] { ZarrArray::open(arr_); }, {"dimension_separator"});
}

// fill_value is one element of the stored dtype, under the same conversion policy as stored values.
TEST(ZarrFillValue, FollowsTheConversionPolicy) {
  ScratchDir tmp("zarr_fill");
  auto with_fill = [&](const std::string& array, const nlohmann::json& fill) {
    const std::string dir = tmp / array;
    if (!std::filesystem::exists(dir)) copy_golden("dtypes_raw.zarr/" + array, tmp);
    auto meta = nlohmann::json::parse(zarr_test::read_text(dir + "/.zarray"));
    meta["fill_value"] = fill;
    zarr_test::write_text(dir + "/.zarray", meta.dump());
    return dir;
  };
  const auto open = [](const std::string& dir) { return ZarrArray::open(dir); };
  std::string i8 = with_fill("i8", 2.5);
  expect_error([&] { open(i8); }, {"i8/.zarray", "fill_value (2.5) is not an integer, as int64 requires"});
  with_fill("i8", nlohmann::json(uint64_t{1} << 63));
  expect_error([&] { open(i8); }, {"fill_value (9223372036854775808) does not fit int64"});
  with_fill("i8", 9223372036854775808.0);
  expect_error([&] { open(i8); }, {"fill_value (9223372036854775808) does not fit int64"});
  with_fill("i8", "NaN");
  expect_error([&] { open(i8); }, {"fill_value (nan) is not an integer"});
  with_fill("i8", 9223372036854774784.0);  // the largest double below 2^63 is exact in int64
  std::filesystem::remove(i8 + "/0.0");
  const ZarrMissingChunks fill = ZarrMissingChunks::kFillValue;
  EXPECT_EQ(open(i8).read_rows<int64_t>(0, 1, fill).to_vector()[0], INT64_C(9223372036854774784));
  with_fill("i8", -3.0);
  EXPECT_EQ(open(i8).read_rows<double>(0, 1, fill).to_vector()[0], -3.0);

  const std::string u1 = with_fill("u1", -1);
  expect_error([&] { open(u1); }, {"fill_value (-1) does not fit uint8 (0 to 255)"});
  with_fill("u1", 256);
  expect_error([&] { open(u1); }, {"fill_value (256) does not fit uint8"});
  const std::string f4 = with_fill("f4", 1e300);
  expect_error([&] { open(f4); }, {"fill_value (1e+300) does not fit float32"});
  with_fill("f4", true);
  expect_error([&] { open(f4); }, {"fill_value true is not a number"});
  const std::string b1 = with_fill("b1", 2);
  expect_error([&] { open(b1); }, {"fill_value (2) does not fit bool"});
  with_fill("b1", 1);
  EXPECT_NO_THROW(open(b1));
}

TEST(ZarrBadChunks, UncompressedChunkOfWrongSize) {
  ScratchDir tmp("zarr_chunk");
  const std::string arr = copy_golden("dtypes_raw.zarr/f8", tmp);
  auto bytes = zarr_test::read_bytes(arr + "/1.1");
  ASSERT_EQ(bytes.size(), 10u * 2u * 8u);
  bytes.pop_back();
  zarr_test::write_bytes(arr + "/1.1", bytes);
  expect_error([&] { ZarrArray::open(arr).read<double>(); }, {"1.1", "159 bytes", "160 bytes"});
}

TEST(ZarrBadChunks, CorruptBloscChunks) {
  skip_without_blosc();
  ScratchDir tmp("zarr_blosc");
  const std::string arr = copy_golden("dp3_blosc.zarr/data/state", tmp);
  const auto good = zarr_test::read_bytes(arr + "/1.0");
  ASSERT_GT(good.size(), 32u);

  // Truncated frame: the header's compressed size no longer matches the file.
  zarr_test::write_bytes(arr + "/1.0", std::vector<unsigned char>(good.begin(), good.end() - 5));
  expect_error([&] { ZarrArray::open(arr).read<float>(); }, {"1.0", "not a valid Blosc frame"});

  // Header claims another uncompressed size.
  auto wrong = good;
  wrong[4] ^= 0x40;
  zarr_test::write_bytes(arr + "/1.0", wrong);
  expect_error([&] { ZarrArray::open(arr).read<float>(); }, {"1.0", "decompresses to", "3600 bytes"});

  // Garbage payload behind a valid header.
  auto garbage = good;
  for (size_t i = 16; i < garbage.size(); ++i) garbage[i] = static_cast<unsigned char>(0xA5 ^ (i * 31));
  zarr_test::write_bytes(arr + "/1.0", garbage);
  expect_error([&] { ZarrArray::open(arr).read<float>(); }, {"1.0", "corrupt Blosc data"});

  // Too short for a header.
  zarr_test::write_bytes(arr + "/1.0", {1, 2, 3});
  expect_error([&] { ZarrArray::open(arr).read<float>(); }, {"1.0", "shorter than a Blosc header"});

  // A valid frame of the wrong size (taken from another array).
  std::filesystem::copy_file(g("dp3_blosc.zarr/data/action/0.0"), arr + "/1.0",
                             std::filesystem::copy_options::overwrite_existing);
  expect_error([&] { ZarrArray::open(arr).read<float>(); },
               {"1.0", "decompresses to 1600 bytes", "3600 bytes"});
}

// ---- writing ----

namespace {

template <class T>
nlohmann::json spec_of(const Tensor<T>& t, const std::string& dtype, Shape chunks, bool blosc,
                       nlohmann::json attrs = nullptr) {
  nlohmann::json s;
  s["dtype"] = dtype;
  s["shape"] = t.shape();
  s["chunks"] = chunks;
  s["compressor"] =
      blosc ? nlohmann::json{{"cname", "zstd"}, {"clevel", 3}, {"shuffle", 1}} : nlohmann::json();
  nlohmann::json values = nlohmann::json::array();
  for (const T v : t.to_vector()) values.push_back(v);
  s["values"] = values;
  if (!attrs.is_null()) s["attrs"] = attrs;
  return s;
}

}  // namespace

TEST(ZarrWrite, Dp3LayoutReadsBackInPythonZarr) {
  ScratchDir tmp("zarr_write");
  const bool blosc = blosc_available();
  ZarrWriteOptions opt;
  opt.compressor = blosc ? ZarrCompressor::blosc("zstd", 3, 1) : ZarrCompressor::none();
  Generator gen(7);
  const Tensor<float> pc = Tensor<float>::randn({230, 16, 6}, gen);
  const Tensor<float> state = Tensor<float>::randn({230, 9}, gen);
  const Tensor<float> action = Tensor<float>::rand({230, 4}, gen, -1.f, 1.f);
  const Tensor<int64_t> ends = Tensor<int64_t>::from_vector({3}, {100, 180, 230});
  const Tensor<uint8_t> img = Tensor<uint8_t>::randint(0, 256, {230, 4, 4, 3}, gen);

  const std::string store = tmp / "demo.zarr";
  const ZarrGroup root = ZarrGroup::create(store);
  root.set_attrs({{"source", "forediff"}});
  const ZarrGroup data = root.create_group("data");
  const ZarrGroup meta = root.create_group("meta");
  data.create_array("point_cloud", pc, opt);
  data.create_array("state", state, opt);
  ZarrWriteOptions act_opt = opt;
  act_opt.attrs = {{"units", "normalised"}};
  data.create_array("action", action, act_opt);
  data.create_array("img", img, opt);
  meta.create_array("episode_ends", ends, opt);

  nlohmann::json expect;
  expect["groups"] = {"data", "meta"};
  expect["root_attrs"] = {{"source", "forediff"}};
  expect["arrays"]["data/point_cloud"] = spec_of(pc, "<f4", {100, 16, 6}, blosc);
  expect["arrays"]["data/state"] = spec_of(state, "<f4", {100, 9}, blosc);
  expect["arrays"]["data/action"] = spec_of(action, "<f4", {100, 4}, blosc, {{"units", "normalised"}});
  expect["arrays"]["data/img"] = spec_of(img, "|u1", {100, 4, 4, 3}, blosc);
  expect["arrays"]["meta/episode_ends"] = spec_of(ends, "<i8", {100}, blosc);
  zarr_test::write_text(tmp / "expected.json", expect.dump());

  const std::string cmd = std::string(FOREDIFF_PYTHON) + " " + FOREDIFF_SOURCE_DIR +
                          "/tests/reference/check_zarr_roundtrip.py " + store + " " + (tmp / "expected.json");
  EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;

  // And forediff reads its own store back exactly.
  EXPECT_TRUE(tensors_equal(ZarrArray::open(store + "/data/point_cloud").read<float>(), pc));
  EXPECT_TRUE(tensors_equal(root.array("meta/episode_ends").read<int64_t>(), ends));
  EXPECT_TRUE(tensors_equal(root.array("data/img").read<uint8_t>(), img));
  EXPECT_EQ(root.array("data/action").attrs().at("units"), "normalised");
}

TEST(ZarrWrite, EveryDtypeUncompressedAndCompressedReadsBackInPython) {
  ScratchDir tmp("zarr_dtypes");
  const std::string store = tmp / "dtypes.zarr";
  const ZarrGroup root = ZarrGroup::create(store);
  Generator gen(3);
  nlohmann::json expect;
  for (bool blosc : {false, true}) {
    if (blosc && !blosc_available()) continue;
    ZarrWriteOptions opt;
    opt.chunk_rows = 4;  // 11 rows: chunks of 4, 4, 3 (a partial edge chunk)
    opt.compressor = blosc ? ZarrCompressor::blosc("zstd", 3, 1) : ZarrCompressor::none();
    const std::string sfx = blosc ? "_blosc" : "_raw";
    Tensor<double> f8 = Tensor<double>::randn({11, 3}, gen);
    f8.data()[5] = std::numeric_limits<double>::quiet_NaN();
    const Tensor<float> f4 = Tensor<float>::randn({11, 3}, gen);
    const Tensor<int64_t> i8 = Tensor<int64_t>::randint(-(int64_t{1} << 60), int64_t{1} << 60, {11, 3}, gen);
    const Tensor<int32_t> i4 = Tensor<int32_t>::randint(-100000, 100000, {11, 3}, gen);
    const Tensor<uint8_t> u1 = Tensor<uint8_t>::randint(0, 256, {11, 3}, gen);
    const Tensor<uint8_t> b1 = Tensor<uint8_t>::randint(0, 2, {11, 3}, gen);
    root.create_array("f8" + sfx, f8, opt);
    root.create_array("f4" + sfx, f4, opt);
    root.create_array("i8" + sfx, i8, opt);
    root.create_array("i4" + sfx, i4, opt);
    root.create_array("u1" + sfx, u1, opt);
    ZarrWriteOptions bool_opt = opt;
    bool_opt.dtype = DType::BOOL;
    root.create_array("b1" + sfx, b1, bool_opt);
    // Stored as float32 from doubles (the value set written is what float32 holds).
    ZarrWriteOptions narrow_opt = opt;
    narrow_opt.dtype = DType::F32;
    root.create_array("f8_as_f4" + sfx, f4.to<double>(), narrow_opt);

    expect["arrays"]["f8" + sfx] = spec_of(f8, "<f8", {4, 3}, blosc);
    expect["arrays"]["f4" + sfx] = spec_of(f4, "<f4", {4, 3}, blosc);
    expect["arrays"]["i8" + sfx] = spec_of(i8, "<i8", {4, 3}, blosc);
    expect["arrays"]["i4" + sfx] = spec_of(i4, "<i4", {4, 3}, blosc);
    expect["arrays"]["u1" + sfx] = spec_of(u1, "|u1", {4, 3}, blosc);
    expect["arrays"]["b1" + sfx] = spec_of(b1, "|b1", {4, 3}, blosc);
    expect["arrays"]["f8_as_f4" + sfx] = spec_of(f4, "<f4", {4, 3}, blosc);

    EXPECT_TRUE(tensors_equal(root.array("f8" + sfx).read<double>(), f8));
    EXPECT_TRUE(tensors_equal(root.array("i8" + sfx).read<int64_t>(), i8));
    EXPECT_TRUE(tensors_equal(root.array("b1" + sfx).read<uint8_t>(), b1));
  }
  zarr_test::write_text(tmp / "expected.json", expect.dump());
  const std::string cmd = std::string(FOREDIFF_PYTHON) + " " + FOREDIFF_SOURCE_DIR +
                          "/tests/reference/check_zarr_roundtrip.py " + store + " " + (tmp / "expected.json");
  EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
}

TEST(ZarrWrite, ThePythonCheckCanFail) {
  ScratchDir tmp("zarr_checkfail");
  const std::string store = tmp / "s.zarr";
  const ZarrGroup root = ZarrGroup::create(store);
  ZarrWriteOptions opt;
  opt.compressor = ZarrCompressor::none();
  const Tensor<float> t = Tensor<float>::arange(0.f, 6.f).reshape({3, 2});
  root.create_array("a", t, opt);
  nlohmann::json expect;
  expect["arrays"]["a"] = spec_of(t, "<f4", {100, 2}, false);
  expect["arrays"]["a"]["values"][4] = 99.0;
  zarr_test::write_text(tmp / "expected.json", expect.dump());
  const std::string cmd = std::string(FOREDIFF_PYTHON) + " " + FOREDIFF_SOURCE_DIR +
                          "/tests/reference/check_zarr_roundtrip.py " + store + " " +
                          (tmp / "expected.json") + " > /dev/null";
  EXPECT_NE(std::system(cmd.c_str()), 0);
}

TEST(ZarrWrite, OverwriteReplacesStaleChunksAndRefusesForeignFolders) {
  ScratchDir tmp("zarr_over");
  ZarrWriteOptions opt;
  opt.compressor = ZarrCompressor::none();
  opt.chunk_rows = 2;
  const std::string path = tmp / "a";
  write_zarr_array(path, Tensor<float>::ones({9, 2}), opt);
  EXPECT_TRUE(std::filesystem::exists(path + "/4.0"));
  write_zarr_array(path, Tensor<float>::full({3, 2}, 2.f), opt);
  EXPECT_FALSE(std::filesystem::exists(path + "/4.0"));
  EXPECT_TRUE(tensors_equal(ZarrArray::open(path).read<float>(), Tensor<float>::full({3, 2}, 2.f)));
  // No temporary files left behind.
  for (const auto& e : std::filesystem::directory_iterator(path)) {
    EXPECT_EQ(e.path().filename().string().find(".tmp"), std::string::npos) << e.path();
  }

  std::filesystem::create_directories(tmp / "mine");
  zarr_test::write_text(tmp / "mine/notes.txt", "keep me");
  expect_error([&] { write_zarr_array(tmp / "mine", Tensor<float>::ones({2}), opt); }, {"refusing"});
  EXPECT_TRUE(std::filesystem::exists(tmp / "mine/notes.txt"));

  // Scalars and empty arrays.
  write_zarr_array(tmp / "s", Tensor<double>::scalar(-3.25), opt);
  EXPECT_EQ(ZarrArray::open(tmp / "s").read<double>().item(), -3.25);
  write_zarr_array(tmp / "e", Tensor<float>({0, 5}), opt);
  EXPECT_EQ(ZarrArray::open(tmp / "e").read<float>().shape(), (Shape{0, 5}));
  // Values that do not fit the stored dtype.
  ZarrWriteOptions u8 = opt;
  u8.dtype = DType::U8;
  expect_error([&] { write_zarr_array(tmp / "u", Tensor<float>::full({2}, 300.f), u8); }, {"does not fit"});
  // ... refused before an array already there is replaced.
  write_zarr_array(tmp / "u", Tensor<float>::full({2}, 7.f), u8);
  expect_error(
      [&] {
        write_zarr_array(tmp / "u", Tensor<float>::from_vector({3}, {1.f, 2.f, 2.5f}), u8);
      },
      {"write_zarr_array", "element 2 (2.5) is not an integer, as uint8 requires"});
  EXPECT_TRUE(tensors_equal(ZarrArray::open(tmp / "u").read<float>(), Tensor<float>::full({2}, 7.f)));
}

TEST(ZarrGroupApi, ListsAndValidatesMembers) {
  const ZarrGroup root = ZarrGroup::open(g("dp3_raw.zarr"));
  EXPECT_EQ(root.members(), (std::vector<std::string>{"data", "meta"}));
  EXPECT_TRUE(root.has_array("data/state"));
  EXPECT_FALSE(root.has_array("data"));
  EXPECT_TRUE(root.has_group("data"));
  expect_error([&] { root.array("data/velocity"); }, {"velocity", "action, depth, img, point_cloud, state"});
  expect_error([&] { root.array("../dp3_blosc.zarr/data/state"); }, {"invalid member name"});
  expect_error([&] { ZarrGroup::open(g("dp3_raw.zarr/data/state")); }, {"not a zarr group"});
}
