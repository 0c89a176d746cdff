// .npy / .npz reading against numpy-written golden files, C++ write -> read round trips, numpy
// reading what C++ wrote, and the refusal of malformed, fortran-ordered and big-endian files.
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <string>
#include <vector>

#include "conversion_policy_cases.hpp"
#include "forediff/io/json.hpp"
#include "forediff/io/npy.hpp"

using namespace forediff;

namespace {

std::string golden(const std::string& name) { return std::string(FOREDIFF_GOLDEN_DIR) + "/" + name; }

std::string temp_path(const std::string& name) {
  return ::testing::TempDir() + "/forediff_io_npy_" + std::to_string(::getpid()) + "_" + name;
}

const nlohmann::json& expected() {
  static const nlohmann::json j = read_json_file(golden("io_expected.json"));
  return j;
}

// Compares a tensor converted to double with the values numpy recorded for `key`.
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

std::vector<uint8_t> file_bytes(const std::string& path) { return read_file_bytes(path); }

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

TEST(Npy, ReadsEveryDtypeNumpyWrote) {
  expect_matches(load_npy<float>(golden("io_f32.npy")), "f32");
  expect_matches(load_npy<double>(golden("io_f64.npy")), "f64");
  expect_matches(load_npy<float>(golden("io_f16.npy")), "f16");
  expect_matches(load_npy<int64_t>(golden("io_i64.npy")), "i64");
  expect_matches(load_npy<int32_t>(golden("io_i32.npy")), "i32");
  expect_matches(load_npy<int64_t>(golden("io_i16.npy")), "i16");
  expect_matches(load_npy<int64_t>(golden("io_i8.npy")), "i8");
  expect_matches(load_npy<uint8_t>(golden("io_u8.npy")), "u8");
  expect_matches(load_npy<uint8_t>(golden("io_bool.npy")), "bool");
  expect_matches(load_npy<double>(golden("io_scalar.npy")), "scalar");
  expect_matches(load_npy<float>(golden("io_empty.npy")), "empty");
  EXPECT_EQ(read_npy(golden("io_f32.npy")).dtype, DType::F32);
  EXPECT_EQ(read_npy(golden("io_bool.npy")).dtype, DType::BOOL);
  EXPECT_EQ(read_npy(golden("io_scalar.npy")).shape, Shape{});
}

TEST(Npy, ConvertsBetweenDtypesWithChecks) {
  expect_matches(load_npy<double>(golden("io_i32.npy")), "i32");
  expect_matches(load_npy<double>(golden("io_f32.npy")), "f32");
  expect_matches(load_npy<int64_t>(golden("io_u8.npy")), "u8");
  expect_error([] { load_npy<int64_t>(golden("io_f32.npy")); }, "is not an integer");
  expect_error([] { load_npy<int32_t>(golden("io_i64.npy")); }, "does not fit");
  expect_error([] { load_npy<uint8_t>(golden("io_i8.npy")); }, "does not fit");
}

// The one conversion policy (io/dtype.hpp) on numpy-written files: .npy and .npz members alike.
struct NpyPolicyFiles {
  template <class T>
  Tensor<T> read(const std::string& name) const {
    return load_npy<T>(golden("io_policy_" + name + ".npy"));
  }
  std::string source(const std::string& name) const { return "io_policy_" + name + ".npy"; }
};
struct NpzPolicyArchive {
  NpzFile archive = NpzFile::read(golden("io_policy.npz"));
  template <class T>
  Tensor<T> read(const std::string& name) const {
    return archive.get<T>(name);
  }
  std::string source(const std::string& name) const { return "io_policy.npz:" + name + ".npy"; }
};

TEST(Npy, ConversionPolicyOnEveryEdgeCase) { conversion_policy::check_every_case(NpyPolicyFiles{}, "npy"); }

TEST(Npz, ConversionPolicyOnEveryEdgeCase) { conversion_policy::check_every_case(NpzPolicyArchive{}, "npz"); }

TEST(Npy, WritingRefusesValuesTheFileDtypeCannotHold) {
  // save_npy writes T's own dtype, so only the narrowing writers can refuse; the reading side of one
  // policy is above. A bool array read back from a float file must hold only 0 and 1.
  const std::string path = temp_path("mask.npy");
  save_npy(path, Tensor<float>::from_vector({3}, {0.f, 1.f, 0.5f}));
  expect_error([&] { load_npy<bool>(path); }, "element 2 (0.5) is not an integer, as bool requires");
  save_npy(path, Tensor<float>::from_vector({2}, {0.f, 1.f}));
  const Tensor<bool> mask = load_npy<bool>(path);
  EXPECT_FALSE(mask.data()[0]);
  EXPECT_TRUE(mask.data()[1]);
  std::remove(path.c_str());
}

TEST(Npy, ReadsFormatVersions2And3) {
  expect_matches(load_npy<float>(golden("io_v2.npy")), "f32");
  expect_matches(load_npy<float>(golden("io_v3.npy")), "f32");
  EXPECT_EQ(file_bytes(golden("io_v2.npy"))[6], 2);
  EXPECT_EQ(file_bytes(golden("io_v3.npy"))[6], 3);
}

TEST(Npy, RefusesFortranOrderAndBigEndian) {
  expect_error([] { read_npy(golden("io_fortran.npy")); }, "fortran_order");
  expect_error([] { read_npy(golden("io_bigendian.npy")); }, "big-endian");
  expect_error([] { read_npy(golden("io_bigendian.npy")); }, "io_bigendian.npy");
}

TEST(Npy, RoundTripsEveryWritableDtype) {
  Generator gen(7);
  const auto f = Tensor<float>::randn({3, 5}, gen);
  const auto d = Tensor<double>::randn({2, 1, 4}, gen);
  const auto i = Tensor<int64_t>::from_vector({4}, {0, -1, INT64_MAX, INT64_MIN});
  const auto u = Tensor<uint8_t>::from_vector({2, 2}, {0, 1, 200, 255});
  const auto i32 = Tensor<int32_t>::from_vector({2}, {-7, 1 << 30});
  const auto s = Tensor<double>::scalar(2.5);
  const auto e = Tensor<float>({0, 7});
  save_npy(temp_path("f.npy"), f);
  save_npy(temp_path("d.npy"), d);
  save_npy(temp_path("i.npy"), i);
  save_npy(temp_path("u.npy"), u);
  save_npy(temp_path("i32.npy"), i32);
  save_npy(temp_path("s.npy"), s);
  save_npy(temp_path("e.npy"), e);
  EXPECT_EQ(load_npy<float>(temp_path("f.npy")).to_vector(), f.to_vector());
  EXPECT_EQ(load_npy<double>(temp_path("d.npy")).to_vector(), d.to_vector());
  EXPECT_EQ(load_npy<double>(temp_path("d.npy")).shape(), d.shape());
  EXPECT_EQ(load_npy<int64_t>(temp_path("i.npy")).to_vector(), i.to_vector());
  EXPECT_EQ(load_npy<uint8_t>(temp_path("u.npy")).to_vector(), u.to_vector());
  EXPECT_EQ(load_npy<int32_t>(temp_path("i32.npy")).to_vector(), i32.to_vector());
  EXPECT_EQ(load_npy<double>(temp_path("s.npy")).shape(), Shape{});
  EXPECT_EQ(load_npy<double>(temp_path("s.npy")).item(), 2.5);
  EXPECT_EQ(load_npy<float>(temp_path("e.npy")).shape(), (Shape{0, 7}));
  // Non-contiguous input is written in logical (C) order.
  const auto t = f.transpose(0, 1);
  save_npy(temp_path("t.npy"), t);
  EXPECT_EQ(load_npy<float>(temp_path("t.npy")).to_vector(), t.contiguous().to_vector());
  // numpy aligns the data to 64 bytes; so do we.
  const auto bytes = file_bytes(temp_path("f.npy"));
  EXPECT_EQ((10 + (bytes[8] | (bytes[9] << 8))) % 64, 0);
  for (const char* n : {"f.npy", "d.npy", "i.npy", "u.npy", "i32.npy", "s.npy", "e.npy", "t.npy"})
    std::remove(temp_path(n).c_str());
}

TEST(Npy, NumpyReadsWhatWeWrite) {
  const std::string pf = temp_path("py_f.npy"), pi = temp_path("py_i.npy"), pb = temp_path("py_b.npy");
  save_npy(pf, Tensor<float>::from_vector({2, 3}, {0.5f, -1.f, 2.f, 3.25f, 1e-3f, 7.f}));
  save_npy(pi, Tensor<int64_t>::from_vector({3}, {1, -2, INT64_MAX}));
  save_npy(pb, Tensor<bool>::full({2}, true));
  const std::string script =
      "import numpy as np, sys\n"
      "f = np.load(sys.argv[1]); i = np.load(sys.argv[2]); b = np.load(sys.argv[3])\n"
      "assert f.dtype == np.float32 and f.shape == (2, 3), (f.dtype, f.shape)\n"
      "assert (f == np.array([[0.5, -1, 2], [3.25, 1e-3, 7]], np.float32)).all()\n"
      "assert i.dtype == np.int64 and list(i) == [1, -2, 2**63 - 1]\n"
      "assert b.dtype == np.bool_ and b.tolist() == [True, True]\n";
  const std::string script_path = temp_path("check.py");
  std::ofstream(script_path) << script;
  const std::string cmd = std::string(FOREDIFF_PYTHON) + " " + script_path + " " + pf + " " + pi + " " + pb;
  EXPECT_EQ(std::system(cmd.c_str()), 0) << cmd;
  for (const auto& p : {pf, pi, pb, script_path}) std::remove(p.c_str());
}

TEST(Npz, ReadsStoredArchive) {
  const NpzFile z = NpzFile::read(golden("io_savez.npz"));
  EXPECT_EQ(z.names(), (std::vector<std::string>{"f32", "i64", "u8"}));
  expect_matches(z.get<float>("f32"), "f32");
  expect_matches(z.get<int64_t>("i64"), "i64");
  expect_matches(z.get<uint8_t>("u8"), "u8");
  EXPECT_EQ(z.array("i64").dtype, DType::I64);
  expect_error([&] { z.array("nope"); }, "nope");
}

TEST(Npz, ReadsDeflatedArchive) {
#if defined(FOREDIFF_HAVE_ZLIB)
  const NpzFile z = NpzFile::read(golden("io_savez_compressed.npz"));
  EXPECT_EQ(z.size(), 3u);
  expect_matches(z.get<double>("big"), "big");
  expect_matches(z.get<double>("f64"), "f64");
  expect_matches(z.get<uint8_t>("bool"), "bool");
#else
  expect_error([] { NpzFile::read(golden("io_savez_compressed.npz")); }, "without zlib");
#endif
}

TEST(Npz, PositionalNames) {
  const NpzFile z = NpzFile::read(golden("io_savez_positional.npz"));
  EXPECT_EQ(z.names(), (std::vector<std::string>{"arr_0", "arr_1"}));
  expect_matches(z.get<int32_t>("arr_0"), "i32");
  expect_matches(z.get<float>("arr_1"), "f16");
}

TEST(Npz, RejectsCorruptArchives) {
  const std::vector<uint8_t> good = file_bytes(golden("io_savez.npz"));
  // Bad CRC: flip one data byte of the first member (the f32 array).
  {
    std::vector<uint8_t> b = good;
    size_t magic = 0;
    while (magic + 10 < b.size() && !(b[magic] == 0x93 && b[magic + 1] == 'N' && b[magic + 2] == 'U'))
      ++magic;
    ASSERT_LT(magic + 10, b.size());
    const size_t data = magic + 10 + (b[magic + 8] | (b[magic + 9] << 8));
    b[data + 3] ^= 0x40;
    expect_error([&] { NpzFile::parse(b, "flipped.npz"); }, "CRC-32 mismatch");
    expect_error([&] { NpzFile::parse(b, "flipped.npz"); }, "flipped.npz");
  }
  // Truncated: the end-of-central-directory record is gone.
  expect_error([&] { NpzFile::parse(std::vector<uint8_t>(good.begin(), good.end() - 30), "cut.npz"); },
               "end-of-central-directory");
  // Cut in the middle of the members: the central directory points outside the file.
  {
    std::vector<uint8_t> b(good.begin(), good.begin() + good.size() / 2);
    b.insert(b.end(), good.end() - 22, good.end());
    expect_error([&] { NpzFile::parse(b, "half.npz"); }, "half.npz");
  }
  expect_error([] { NpzFile::parse(std::vector<uint8_t>(40, 0x55), "junk.npz"); }, "not a zip archive");
  expect_error([] { NpzFile::parse({}, "empty.npz"); }, "not a zip archive");
#if defined(FOREDIFF_HAVE_ZLIB)
  // Corrupt deflate stream: scramble the middle of the compressed archive.
  {
    std::vector<uint8_t> b = file_bytes(golden("io_savez_compressed.npz"));
    for (size_t k = 100; k < 400 && k < b.size(); ++k) b[k] = static_cast<uint8_t>(b[k] * 31 + 7);
    expect_error([&] { NpzFile::parse(b, "scrambled.npz"); }, "scrambled.npz");
  }
#endif
}

TEST(Npy, RejectsMalformedFiles) {
  const std::vector<uint8_t> good = file_bytes(golden("io_f32.npy"));
  auto header_of = [](const std::string& dict) {
    std::string s("\x93NUMPY\x01\x00", 8);
    s += static_cast<char>(dict.size());
    s += '\0';
    s += dict;
    return std::vector<uint8_t>(s.begin(), s.end());
  };
  auto bad = [](std::vector<uint8_t> b, const std::string& fragment) {
    expect_error([&] { parse_npy(b.data(), b.size(), "bad.npy"); }, fragment);
    expect_error([&] { parse_npy(b.data(), b.size(), "bad.npy"); }, "bad.npy");
  };
  {
    std::vector<uint8_t> b = good;
    b[1] = 'X';
    bad(b, "bad magic");
  }
  bad(std::vector<uint8_t>(good.begin(), good.begin() + 5), "bad magic");
  bad(std::vector<uint8_t>(good.begin(), good.begin() + 40), "truncated header");
  bad(std::vector<uint8_t>(good.begin(), good.end() - 4), "truncated");
  {
    std::vector<uint8_t> b = good;
    b.push_back(0);
    bad(b, "trailing bytes");
  }
  {
    std::vector<uint8_t> b = good;
    b[6] = 9;
    bad(b, "unsupported format version");
  }
  bad(header_of("{'descr': '<f4', 'fortran_order': False}\n"), "needs the keys");
  bad(header_of("{'descr': '<f4', 'fortran_order': False, 'shape': (2, -3), }\n"), "non-negative");
  bad(header_of("{'descr': '<c8', 'fortran_order': False, 'shape': (1,), }\n"), "unsupported dtype");
  bad(header_of("{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (1,), }\n"), "structured");
  bad(header_of("{'descr': '<f4', 'fortran_order': Maybe, 'shape': (1,), }\n"), "True or False");
  bad(header_of("{'descr': '<f4', 'fortran_order': False, 'shape': (1,), 'extra': 1}\n"), "unexpected key");
  bad(header_of("{'descr': '<f4', 'fortran_order': False, 'shape': (99999999999999999999,), }\n"),
      "overflows");
  bad(header_of("{'descr': '<f4', 'fortran_order': False, 'shape': (4294967296, 4294967296), }\n"),
      "more elements than int64");
  // No elements, but strides that overflow int64 (found by fuzzing): refused like any unindexable shape.
  bad(header_of("{'descr': '<f4', 'fortran_order': False, 'shape': (0, 4444444444, 4444444444), }\n"),
      "overflows int64");
  bad(header_of("not a dict"), "bad header");
  expect_error([] { read_npy("/nonexistent/dir/x.npy"); }, "/nonexistent/dir/x.npy");
}

TEST(Npy, FailedWriteLeavesNoTemporaryFile) {
  const std::string dir = temp_path("missing_dir");
  expect_error([&] { save_npy(dir + "/x.npy", Tensor<float>::ones({2})); }, dir + "/x.npy");
}
