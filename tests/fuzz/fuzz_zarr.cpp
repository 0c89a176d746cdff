// Fuzz target: the zarr v2 array reader. An input is one array's .zarray text, a NUL byte, then the
// bytes of its first chunk (all-zero chunk index; no NUL means the chunk is absent). Each input is
// written into a per-process scratch directory and read through ZarrArray::open, one frame with
// read_rows and the whole array with read, as float and as int64.
#include <algorithm>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <string>

#include "forediff/io/zarr.hpp"
#include "fuzz_target.hpp"

namespace {

namespace fs = std::filesystem;
using forediff_fuzz::Bytes;

// The key of chunk (0, ..., 0): "0" for a 0-dimensional array, else one "0" per axis.
std::string first_chunk_key(int64_t dims, char separator) {
  std::string key = "0";
  for (int64_t d = 1; d < dims; ++d) key += std::string(1, separator) + "0";
  return key;
}

Bytes file_bytes(const fs::path& p) {
  std::ifstream in(p, std::ios::binary);
  return Bytes(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
}

void write_file(const fs::path& p, const uint8_t* data, size_t size) {
  std::ofstream out(p, std::ios::binary | std::ios::trunc);
  out.write(reinterpret_cast<const char*>(data), static_cast<std::streamsize>(size));
}

// The input for an array written by write_zarr_array: its .zarray, NUL, its first chunk file.
template <class T>
Bytes encode_array(const forediff::Tensor<T>& t, const forediff::ZarrWriteOptions& opt) {
  const fs::path dir = forediff_fuzz::scratch_dir() / "seed";
  fs::remove_all(dir);
  const forediff::ZarrArray a = forediff::write_zarr_array(dir.string(), t, opt);
  Bytes out = file_bytes(dir / ".zarray");
  out.push_back(0);
  const Bytes chunk = file_bytes(dir / first_chunk_key(a.dim(), a.dimension_separator()));
  out.insert(out.end(), chunk.begin(), chunk.end());
  fs::remove_all(dir);
  return out;
}

void write_seeds(const std::string& dir) {
  using namespace forediff;
  using forediff_fuzz::write_seed;
  Generator gen(4);
  ZarrWriteOptions raw;
  raw.compressor = ZarrCompressor::none();
  raw.chunk_rows = 0;  // one chunk holds the whole array
  ZarrWriteOptions blosc;
  blosc.chunk_rows = 0;
  write_seed(dir, "f4_2d_raw", encode_array(Tensor<float>::randn({3, 4}, gen), raw));
  write_seed(dir, "i8_1d_raw", encode_array(Tensor<int64_t>::from_vector({4}, {0, 1, -1, 1 << 20}), raw));
  write_seed(dir, "f8_scalar_raw", encode_array(Tensor<double>::scalar(2.5), raw));
  ZarrWriteOptions as_f2 = raw;
  as_f2.dtype = DType::F16;
  write_seed(dir, "f2_raw", encode_array(Tensor<float>::randn({2, 2}, gen), as_f2));
  write_seed(dir, "b1_raw", encode_array(Tensor<bool>::full({3}, true), raw));
  if (blosc_available()) {
    write_seed(dir, "f4_3d_blosc", encode_array(Tensor<float>::randn({2, 3, 2}, gen), blosc));
    write_seed(dir, "u1_blosc", encode_array(Tensor<uint8_t>::from_vector({2, 2}, {0, 1, 2, 255}), blosc));
    ZarrWriteOptions lz4 = blosc;
    lz4.compressor = ZarrCompressor::blosc("lz4", 5, 2);
    write_seed(dir, "i4_blosc_lz4", encode_array(Tensor<int32_t>::from_vector({3}, {-5, 0, 5}), lz4));
  }
  // Several chunks along axis 0, of which the input holds the first: the others are missing.
  ZarrWriteOptions split = raw;
  split.chunk_rows = 2;
  write_seed(dir, "f4_split_raw", encode_array(Tensor<float>::randn({5, 2}, gen), split));
}

// Reads a file is allowed to ask for: the reader's own limits (kZarrMaxChunkBytes, kZarrMaxReadBytes) admit
// chunks and reads far above the fuzzer's memory cap, which a few bytes of metadata can legitimately ask
// for (a large array of fill values, a small Blosc frame of zeros). Those are skipped here; the limits
// themselves are unit-tested (test_zarr).
constexpr uint64_t kLegitimateBytes = uint64_t{64} << 20;

// Reads the array as `T`: one frame (the chunk grid at its origin), then everything; with missing chunks
// refused (the default) and read as fill_value.
template <class T>
void read_as(const forediff::ZarrArray& a) {
  const uint64_t item = std::max(sizeof(T), forediff::dtype_size(a.dtype()));
  const uint64_t chunk_bytes = static_cast<uint64_t>(forediff::shape_numel(a.chunks())) * item;
  const uint64_t frame_rows = a.dim() > 0 ? static_cast<uint64_t>(std::min<int64_t>(a.shape()[0], 1)) : 1;
  const uint64_t row_elems = a.dim() > 0 && a.shape()[0] > 0 ? static_cast<uint64_t>(a.numel() / a.shape()[0]) : 1;
  if (chunk_bytes > kLegitimateBytes) return;
  for (const forediff::ZarrMissingChunks missing :
       {forediff::ZarrMissingChunks::kError, forediff::ZarrMissingChunks::kFillValue}) {
    try {
      if (a.dim() > 0 && frame_rows * row_elems <= kLegitimateBytes / item)
        a.read_rows<T>(0, static_cast<int64_t>(frame_rows), missing);
      if (static_cast<uint64_t>(a.numel()) <= kLegitimateBytes / item) a.read<T>(missing);
    } catch (const forediff::Error&) {
    }
  }
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int* argc, char*** argv) {
  forediff_fuzz::seed_mode(argc, argv, write_seeds);
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const fs::path dir = forediff_fuzz::scratch_dir() / "array";
  std::error_code ec;
  fs::remove_all(dir, ec);
  fs::create_directories(dir, ec);
  const uint8_t* nul = size ? static_cast<const uint8_t*>(std::memchr(data, 0, size)) : nullptr;
  const size_t meta_size = nul ? static_cast<size_t>(nul - data) : size;
  write_file(dir / ".zarray", data, meta_size);
  return forediff_fuzz::run_input([&] {
    const forediff::ZarrArray a = forediff::ZarrArray::open(dir.string());
    if (nul) {
      // A chunk path the file system cannot hold (thousands of axes with separator "/") stays absent.
      const fs::path chunk = dir / first_chunk_key(a.dim(), a.dimension_separator());
      fs::create_directories(chunk.parent_path(), ec);
      if (!ec) write_file(chunk, nul + 1, size - meta_size - 1);
    }
    read_as<float>(a);
    read_as<int64_t>(a);
  });
}
