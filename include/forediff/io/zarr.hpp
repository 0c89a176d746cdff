// Zarr v2 directory stores, the format of DP3's datasets: ZarrArray reads one array (all of it, or a
// range of frames along axis 0 touching only the chunks it needs), ZarrGroup lists and creates members,
// write_zarr_array writes an array (uncompressed or Blosc) that python zarr and DP3's loader read.
// Built on the io/ primitives: element types and value conversion from io/dtype.hpp (so a stored value
// that the requested type cannot hold is an error, as for npy and safetensors), files read and written
// through io/atomic_file.hpp, metadata through io/json.hpp.
#pragma once

#include <algorithm>
#include <cstdint>
#include <filesystem>
#include <limits>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <system_error>
#include <vector>

#include "forediff/core/checked_arithmetic.hpp"
#include "forediff/core/enum_names.hpp"
#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/io/atomic_file.hpp"
#include "forediff/io/blosc_codec.hpp"
#include "forediff/io/dtype.hpp"
#include "forediff/io/json.hpp"

namespace forediff {

// The chunk codec. An empty id means uncompressed (JSON null). Blosc fields follow numcodecs.Blosc:
// shuffle 0 none, 1 byte, 2 bit; blocksize 0 lets Blosc choose.
struct ZarrCompressor {
  std::string id;
  std::string cname = "zstd";
  int clevel = 3;
  int shuffle = 1;
  int blocksize = 0;

  static ZarrCompressor none() { return ZarrCompressor{}; }
  static ZarrCompressor blosc(std::string cname = "zstd", int clevel = 3, int shuffle = 1) {
    ZarrCompressor c;
    c.id = "blosc";
    c.cname = std::move(cname);
    c.clevel = clevel;
    c.shuffle = shuffle;
    return c;
  }
  bool is_none() const { return id.empty(); }
};

// What a read does where a chunk file the region needs does not exist. zarr itself reads such a chunk as
// fill_value, and zarr-python (2.11 and later, write_empty_chunks=False) leaves out chunks that hold only
// fill_value; but a chunk deleted or never copied reads the same way, so forediff asks: kError (the
// default) refuses the read naming the first missing chunk, kFillValue reads it as fill_value.
enum class ZarrMissingChunks { kError, kFillValue };
inline constexpr detail::EnumNames<ZarrMissingChunks, 2> kZarrMissingChunksNames{
    {{ZarrMissingChunks::kError, "error"}, {ZarrMissingChunks::kFillValue, "fill_value"}}};

// The most bytes (as elements of the read's type) one read allocates, and the most decoded bytes one
// chunk may have: limits of what a store's metadata can make a reader ask for. A larger array is read in
// parts (ZarrArray::read_rows).
inline constexpr uint64_t kZarrMaxReadBytes = uint64_t{16} << 30;
inline constexpr uint64_t kZarrMaxChunkBytes = uint64_t{1} << 30;

namespace detail {

// A Blosc frame is at most its payload plus a 16-byte header (BLOSC_MAX_OVERHEAD); bounds the read.
inline constexpr size_t kZarrBloscMaxOverhead = 16;
// Metadata files larger than this are refused rather than parsed.
inline constexpr uint64_t kZarrMaxMetadataBytes = uint64_t{64} << 20;

inline nlohmann::json zarr_read_json(const std::filesystem::path& p) {
  return read_json_file(p.string(), kZarrMaxMetadataBytes);
}

// The user attributes of an array or group (.zattrs), or an empty object when the file is absent.
inline nlohmann::json zarr_read_attrs(const std::string& dir) {
  const std::filesystem::path p = std::filesystem::path(dir) / ".zattrs";
  if (!std::filesystem::exists(p)) return nlohmann::json::object();
  nlohmann::json j = zarr_read_json(p);
  FOREDIFF_CHECK(j.is_object(), "zarr: '", p.string(), "' must hold a JSON object");
  return j;
}

inline void zarr_write_json(const std::filesystem::path& p, const nlohmann::json& j) {
  write_json_file(p.string(), j, 4);
}

// A member name inside a group: relative, '/'-separated, no empty, '.' or '..' components.
inline void zarr_check_member_name(const std::string& name, const char* op) {
  FOREDIFF_CHECK(!name.empty() && name.front() != '/' && name.back() != '/', op, ": invalid member name '",
                 name, "'");
  size_t start = 0;
  while (start <= name.size()) {
    const size_t end = std::min(name.find('/', start), name.size());
    const std::string part = name.substr(start, end - start);
    FOREDIFF_CHECK(!part.empty() && part != "." && part != "..", op, ": invalid member name '", name, "'");
    start = end + 1;
  }
}

// The dtype of a .zarray: a numpy typestr.
inline DType zarr_parse_dtype(const nlohmann::json& j, const std::string& what) {
  FOREDIFF_CHECK(j.is_string(), "zarr: ", what, ": dtype ", json_excerpt(j),
                 " is not supported (structured dtypes are not; supported: ", supported_numpy_typestrs(),
                 ")");
  const std::string s = j.get<std::string>();
  DType d;
  if (!parse_numpy_typestr(s, &d))
    fail("zarr: ", what, ": dtype '", s, "' is not supported (supported: ", supported_numpy_typestrs(),
         numpy_typestr_is_big_endian(s) ? "; big-endian data must be converted to little-endian first" : "",
         ")");
  return d;
}

// zarr v2's fill_value encoded as one element of the stored dtype (what a missing chunk holds): null (read
// as 0 here; zarr leaves such values undefined), a number, "NaN" / "Infinity" / "-Infinity" for floats,
// true / false (or 0 / 1) for bools. A value the dtype cannot hold is an error, as for stored values.
inline std::vector<uint8_t> zarr_fill_bytes(const nlohmann::json& f, DType dtype, const std::string& what) {
  std::vector<uint8_t> bytes(dtype_size(dtype), 0);
  if (f.is_null()) return bytes;
  const std::string subject = "zarr: " + what + ": fill_value";
  auto store = [&](auto v) { encode_elements(dtype, &v, 1, bytes.data(), subject, kNoElementIndex); };
  if (f.is_boolean()) {
    FOREDIFF_CHECK(dtype == DType::BOOL, subject, " ", json_excerpt(f), " is not a number for dtype ",
                   numpy_typestr(dtype));
    store(f.get<bool>());
  } else if (f.is_string()) {
    const std::string s = f.get<std::string>();
    FOREDIFF_CHECK(s == "NaN" || s == "Infinity" || s == "-Infinity", subject, " \"", s,
                   "\" is not a number, \"NaN\", \"Infinity\" or \"-Infinity\"");
    store(s == "NaN" ? std::numeric_limits<double>::quiet_NaN()
                     : (s == "Infinity" ? 1.0 : -1.0) * std::numeric_limits<double>::infinity());
  } else if (f.is_number_unsigned()) {
    store(f.get<uint64_t>());
  } else if (f.is_number_integer()) {
    store(f.get<int64_t>());
  } else if (f.is_number_float()) {
    store(f.get<double>());
  } else {
    fail(subject, " ", json_excerpt(f), " is not a number");
  }
  return bytes;
}

// The fill_value write_zarr_array records: zero in the dtype's own JSON spelling.
inline nlohmann::json zarr_zero_fill(DType dtype) {
  if (dtype == DType::BOOL) return false;
  if (dtype_is_floating(dtype)) return 0.0;
  return 0;
}

}  // namespace detail

// One zarr v2 array (a directory holding .zarray, optional .zattrs and chunk files). Opening parses and
// validates the metadata only; chunks are read on demand. Reads convert the stored dtype to T.
class ZarrArray {
 public:
  static ZarrArray open(const std::string& dir) {
    ZarrArray a;
    a.dir_ = dir;
    const std::filesystem::path meta_path = std::filesystem::path(dir) / ".zarray";
    const std::string what = meta_path.string();
    FOREDIFF_CHECK(std::filesystem::is_regular_file(meta_path), "ZarrArray::open: '", dir,
                   "' is not a zarr array (no .zarray file)");
    const nlohmann::json j = detail::zarr_read_json(meta_path);
    a.parse_metadata(j, what);
    return a;
  }

  const std::string& path() const { return dir_; }
  const Shape& shape() const { return shape_; }
  const Shape& chunks() const { return chunks_; }
  int64_t dim() const { return static_cast<int64_t>(shape_.size()); }
  int64_t numel() const { return shape_numel(shape_); }
  DType dtype() const { return dtype_; }
  // The numpy typestr of the .zarray ("<f4", "|u1", ...).
  std::string dtype_string() const { return numpy_typestr(dtype_); }
  const ZarrCompressor& compressor() const { return compressor_; }
  char dimension_separator() const { return separator_; }
  // The user attributes (.zattrs), or an empty object when the file is absent.
  nlohmann::json attrs() const { return detail::zarr_read_attrs(dir_); }

  // The whole array, shape shape().
  template <class T>
  Tensor<T> read(ZarrMissingChunks missing = ZarrMissingChunks::kError) const {
    if (shape_.empty()) {
      check_chunks_present(0, 1, missing);
      Tensor<T> out = Tensor<T>::uninitialized(Shape{});
      read_region<T>(0, 1, out.data(), missing);
      return out;
    }
    return read_rows<T>(0, shape_[0], missing);
  }

  // Frames [begin, end) along axis 0, shape [end-begin, shape()[1:]...]; reads only the chunks that
  // overlap the range. Before anything is allocated, the read is checked against kZarrMaxReadBytes and
  // (under kError) every chunk it needs is checked to exist.
  template <class T>
  Tensor<T> read_rows(int64_t begin, int64_t end, ZarrMissingChunks missing = ZarrMissingChunks::kError) const {
    FOREDIFF_CHECK(!shape_.empty(), "ZarrArray::read_rows: '", dir_, "' is 0-dimensional; use read()");
    FOREDIFF_CHECK(0 <= begin && begin <= end && end <= shape_[0], "ZarrArray::read_rows: rows [", begin,
                   ", ", end, ") are outside [0, ", shape_[0], "] of '", dir_, "' (shape ", to_string(shape_),
                   ")");
    Shape out_shape = shape_;
    out_shape[0] = end - begin;
    const int64_t bytes = checked_mul(shape_numel(out_shape), static_cast<int64_t>(sizeof(T)), "zarr: " + dir_);
    FOREDIFF_CHECK(static_cast<uint64_t>(bytes) <= kZarrMaxReadBytes, "zarr: '", dir_, "': reading rows [", begin,
                   ", ", end, ") of shape ", to_string(shape_), " needs ", bytes, " bytes, more than the limit of ",
                   kZarrMaxReadBytes, " bytes per read (kZarrMaxReadBytes); read fewer rows at a time");
    check_chunks_present(begin, end, missing);
    Tensor<T> out = Tensor<T>::uninitialized(out_shape);  // read_region writes every element
    read_region<T>(begin, end, out.data(), missing);
    return out;
  }

 private:
  void parse_metadata(const nlohmann::json& j, const std::string& what) {
    FOREDIFF_CHECK(j.is_object(), "zarr: ", what, ": metadata must be a JSON object");
    FOREDIFF_CHECK(j.contains("zarr_format") && j["zarr_format"].is_number_integer() &&
                       j["zarr_format"].get<int64_t>() == 2,
                   "zarr: ", what, ": 'zarr_format' must be 2 (only zarr v2 stores are supported)");
    for (const char* key : {"shape", "chunks", "dtype", "compressor", "fill_value", "order", "filters"}) {
      FOREDIFF_CHECK(j.contains(key), "zarr: ", what, ": missing required field '", key, "'");
    }
    const auto& js = j["shape"];
    const auto& jc = j["chunks"];
    FOREDIFF_CHECK(js.is_array() && jc.is_array(), "zarr: ", what, ": 'shape' and 'chunks' must be arrays");
    FOREDIFF_CHECK(js.size() == jc.size(), "zarr: ", what, ": 'shape' ", json_excerpt(js), " and 'chunks' ",
                   json_excerpt(jc), " differ in length");
    const std::string context = "zarr: " + what;
    for (size_t i = 0; i < js.size(); ++i) {
      const std::string index = "[" + std::to_string(i) + "]";
      const int64_t s = detail::json_convert<int64_t>(js[i], "shape" + index, context);
      const int64_t c = detail::json_convert<int64_t>(jc[i], "chunks" + index, context);
      FOREDIFF_CHECK(s >= 0, "zarr: ", what, ": negative size in 'shape' ", json_excerpt(js));
      FOREDIFF_CHECK(c >= 1, "zarr: ", what, ": 'chunks' ", json_excerpt(jc), " must be positive");
      shape_.push_back(s);
      chunks_.push_back(c);
    }
    dtype_ = detail::zarr_parse_dtype(j["dtype"], what);
    // Sizes, strides and the chunk grid of an accepted array all fit int64: shape_numel bounds the strides
    // of the shape and of a chunk, and ceil_div forms grid sizes without overflow.
    const int64_t itemsize = static_cast<int64_t>(dtype_size(dtype_));
    try {
      checked_mul(shape_numel(shape_), itemsize, "the array's size in bytes");
      chunk_bytes_ = checked_mul(shape_numel(chunks_), itemsize, "a chunk's size in bytes");
    } catch (const Error& e) {
      fail(context, ": ", e.what());
    }
    FOREDIFF_CHECK(static_cast<uint64_t>(chunk_bytes_) <= kZarrMaxChunkBytes, "zarr: ", what, ": chunks ",
                   to_string(chunks_), " of ", chunk_bytes_, " bytes are larger than the limit of ", kZarrMaxChunkBytes,
                   " bytes per chunk (kZarrMaxChunkBytes)");

    FOREDIFF_CHECK(j["order"].is_string(), "zarr: ", what, ": 'order' must be \"C\" or \"F\"");
    const std::string order = j["order"].get<std::string>();
    FOREDIFF_CHECK(
        order != "F", "zarr: ", what,
        ": order \"F\" (Fortran-ordered chunks) is not supported; rewrite the array with order=\"C\"");
    FOREDIFF_CHECK(order == "C", "zarr: ", what, ": unknown order \"", order, "\"");

    const auto& jf = j["filters"];
    FOREDIFF_CHECK(jf.is_null() || (jf.is_array() && jf.empty()), "zarr: ", what, ": filters ", json_excerpt(jf),
                   " are not supported (only null); rewrite the array without filters");

    if (j.contains("dimension_separator") && !j["dimension_separator"].is_null()) {
      const auto& jd = j["dimension_separator"];
      FOREDIFF_CHECK(jd.is_string() && (jd.get<std::string>() == "." || jd.get<std::string>() == "/"),
                     "zarr: ", what, ": dimension_separator ", json_excerpt(jd), " must be \".\" or \"/\"");
      separator_ = jd.get<std::string>()[0];
    }

    const auto& jz = j["compressor"];
    if (!jz.is_null()) {
      FOREDIFF_CHECK(jz.is_object() && jz.contains("id") && jz["id"].is_string(), "zarr: ", what,
                     ": 'compressor' must be null or an object with a string 'id', got ", json_excerpt(jz));
      const std::string id = jz["id"].get<std::string>();
      FOREDIFF_CHECK(id == "blosc", "zarr: ", what, ": compressor '", id,
                     "' is not supported (supported: null, blosc)");
      compressor_.id = id;
      const std::string compressor_context = context + ": compressor";
      compressor_.cname = json_get<std::string>(jz, "cname", compressor_.cname, compressor_context);
      compressor_.clevel = json_get<int>(jz, "clevel", compressor_.clevel, compressor_context);
      compressor_.shuffle = json_get<int>(jz, "shuffle", compressor_.shuffle, compressor_context);
      compressor_.blocksize = json_get<int>(jz, "blocksize", compressor_.blocksize, compressor_context);
    }
    fill_bytes_ = detail::zarr_fill_bytes(j["fill_value"], dtype_, what);
  }

  std::string chunk_key(const std::vector<int64_t>& cidx) const {
    if (cidx.empty()) return "0";
    std::string key;
    for (size_t i = 0; i < cidx.size(); ++i) {
      if (i > 0) key += separator_;
      key += std::to_string(cidx[i]);
    }
    return key;
  }

  // The decoded bytes of one chunk (chunk_bytes_ of them), or nullopt when its file does not exist.
  std::optional<std::vector<uint8_t>> load_chunk(const std::string& key) const {
    const std::filesystem::path p = std::filesystem::path(dir_) / key;
    const std::string what = p.string();
    std::error_code ec;
    if (!std::filesystem::exists(p, ec)) return std::nullopt;
    FOREDIFF_CHECK(std::filesystem::is_regular_file(p, ec), "zarr: chunk ", what, " is not a regular file");
    const size_t expected = static_cast<size_t>(chunk_bytes_);
    if (compressor_.is_none()) {
      // The size is checked before the read (for the message) and after it (the file may change).
      auto check_size = [&](uintmax_t size) {
        FOREDIFF_CHECK(size == expected, "zarr: chunk ", what, " is ", size,
                       " bytes but an uncompressed chunk of ", to_string(chunks_), " ", numpy_typestr(dtype_),
                       " must be ", expected, " bytes");
      };
      const uintmax_t size = std::filesystem::file_size(p, ec);
      FOREDIFF_CHECK(!ec, "zarr: cannot read chunk ", what);
      check_size(size);
      std::vector<uint8_t> bytes = read_file_bytes(what, "zarr: chunk", expected);
      check_size(bytes.size());
      return bytes;
    }
    const std::vector<uint8_t> frame =
        read_file_bytes(what, "zarr: Blosc chunk", expected + detail::kZarrBloscMaxOverhead);
    return blosc_decompress_chunk(frame, expected, what);
  }

  // Reads rows [r0, r1) of every axis-0 chunk overlapping them into `out` (C order, full other axes).
  template <class T>
  // A chunk missing at read time (deleted after check_chunks_present) is refused too under kError.
  void read_region(int64_t r0, int64_t r1, T* out, ZarrMissingChunks missing) const {
    const size_t nd = shape_.size();
    const size_t itemsize = dtype_size(dtype_);
    // Converted only when a chunk is missing, so a NaN fill never stops an integer read of a full store.
    auto fill_value = [&]() -> T {
      T fill;
      decode_elements<T>(dtype_, fill_bytes_.data(), 1, &fill, "zarr: '" + dir_ + "': fill_value",
                         kNoElementIndex);
      return fill;
    };
    // Errors name the array, the chunk and the element's index in the whole array (C order).
    auto chunk_what = [&](const std::string& key) {
      return "zarr: array '" + dir_ + "' (chunk " + key + ")";
    };
    if (nd == 0) {
      const auto bytes = load_chunk("0");
      if (!bytes && missing == ZarrMissingChunks::kError) fail_missing_chunk("0");
      if (bytes)
        decode_elements<T>(dtype_, bytes->data(), 1, out, chunk_what("0"));
      else
        out[0] = fill_value();
      return;
    }
    if (r1 <= r0) return;
    for (size_t d = 0; d < nd; ++d) {
      if (shape_[d] == 0) return;
    }
    // Region shape and strides (in elements) of the output and of one chunk.
    Shape region = shape_;
    region[0] = r1 - r0;
    const Shape out_strides = contiguous_strides(region);
    const Shape array_strides = contiguous_strides(shape_);
    const Shape chunk_strides = contiguous_strides(chunks_);
    const ChunkGrid grid = chunk_grid(r0, r1);
    std::vector<int64_t> cidx = grid.lo;
    std::vector<int64_t> lo(nd), hi(nd), pos(nd);
    while (true) {
      // The part of this chunk inside the region, in array coordinates.
      for (size_t d = 0; d < nd; ++d) {
        lo[d] = cidx[d] * chunks_[d];
        hi[d] = chunk_end(d, lo[d]);
      }
      lo[0] = std::max(lo[0], r0);
      hi[0] = std::min(hi[0], r1);
      const std::string key = chunk_key(cidx);
      const auto bytes = load_chunk(key);
      if (!bytes && missing == ZarrMissingChunks::kError) fail_missing_chunk(key);
      const std::string what = chunk_what(key);
      const T fill = bytes ? T(0) : fill_value();
      const int64_t run = hi[nd - 1] - lo[nd - 1];
      pos = lo;
      while (true) {
        int64_t out_off = 0, chunk_off = 0, array_index = 0;
        for (size_t d = 0; d < nd; ++d) {
          out_off += (pos[d] - (d == 0 ? r0 : 0)) * out_strides[d];
          chunk_off += (pos[d] - cidx[d] * chunks_[d]) * chunk_strides[d];
          array_index += pos[d] * array_strides[d];
        }
        if (bytes) {
          decode_elements<T>(dtype_, bytes->data() + static_cast<size_t>(chunk_off) * itemsize, run,
                             out + out_off, what, array_index);
        } else {
          std::fill(out + out_off, out + out_off + run, fill);
        }
        // Next run: advance every axis but the last, odometer style.
        int64_t d = static_cast<int64_t>(nd) - 2;
        for (; d >= 0; --d) {
          if (++pos[d] < hi[d]) break;
          pos[d] = lo[d];
        }
        if (d < 0) break;
      }
      if (!next_chunk(grid, cidx)) break;
    }
  }

  // The chunk indices [lo, hi) per axis that rows [r0, r1) of the whole array touch (r0 < r1).
  struct ChunkGrid {
    std::vector<int64_t> lo, hi;
  };
  ChunkGrid chunk_grid(int64_t r0, int64_t r1) const {
    const size_t nd = shape_.size();
    ChunkGrid g{std::vector<int64_t>(nd, 0), std::vector<int64_t>(nd)};
    for (size_t d = 0; d < nd; ++d) g.hi[d] = ceil_div(shape_[d], chunks_[d], "zarr: " + dir_ + ": chunk grid");
    g.lo[0] = r0 / chunks_[0];
    g.hi[0] = ceil_div(r1, chunks_[0], "zarr: " + dir_ + ": chunk grid");
    return g;
  }
  // Advances `cidx` through the grid odometer style; false after the last chunk.
  static bool next_chunk(const ChunkGrid& g, std::vector<int64_t>& cidx) {
    for (int64_t d = static_cast<int64_t>(cidx.size()) - 1; d >= 0; --d) {
      if (++cidx[d] < g.hi[d]) return true;
      cidx[d] = g.lo[d];
    }
    return false;
  }
  // One past the last index along axis d of the chunk that starts at `start` (< shape_[d]).
  int64_t chunk_end(size_t d, int64_t start) const {
    return shape_[d] - start <= chunks_[d] ? shape_[d] : start + chunks_[d];
  }

  // Under kError, refuses a read of rows [r0, r1) when a chunk file it needs does not exist.
  void check_chunks_present(int64_t r0, int64_t r1, ZarrMissingChunks missing) const {
    if (missing == ZarrMissingChunks::kFillValue || r1 <= r0) return;
    for (int64_t s : shape_)
      if (s == 0) return;
    std::vector<int64_t> cidx;
    ChunkGrid grid;
    if (!shape_.empty()) {
      grid = chunk_grid(r0, r1);
      cidx = grid.lo;
    }
    while (true) {
      const std::string key = chunk_key(cidx);
      std::error_code ec;
      if (!std::filesystem::exists(std::filesystem::path(dir_) / key, ec)) fail_missing_chunk(key);
      if (shape_.empty() || !next_chunk(grid, cidx)) return;
    }
  }
  [[noreturn]] void fail_missing_chunk(const std::string& key) const {
    fail("zarr: array '", dir_, "': chunk ", key,
         " is missing (a deleted or never copied chunk would read as fill_value; where the store was written "
         "without its fill-only chunks, read it with missing chunks as fill values: "
         "ZarrMissingChunks::kFillValue, the training config's data.missing_chunks)");
  }

  std::string dir_;
  Shape shape_, chunks_;
  DType dtype_ = DType::F32;
  ZarrCompressor compressor_;
  char separator_ = '.';
  int64_t chunk_bytes_ = 0;
  std::vector<uint8_t> fill_bytes_;  // one element of dtype_: what a missing chunk holds
};

// How write_zarr_array lays an array out. chunk_rows: frames per chunk along axis 0 (other axes are
// whole); <= 0 means one chunk for the whole array. dtype: stored type (default: T's own).
struct ZarrWriteOptions {
  int64_t chunk_rows = 100;
  ZarrCompressor compressor = ZarrCompressor::blosc("zstd", 3, 1);
  std::optional<DType> dtype;  // any DType but BF16, which numpy and zarr lack
  nlohmann::json attrs;        // written to .zattrs when not null
};

// Writes `t` as a zarr v2 array at `dir` (C order, fill_value 0, dimension_separator "."). An existing
// zarr array there is replaced; any other non-empty directory is refused. Every file is written
// atomically; the edge chunk is padded with zeros to the full chunk shape as zarr requires.
template <class T>
ZarrArray write_zarr_array(const std::string& dir, const Tensor<T>& t, const ZarrWriteOptions& opt = {}) {
  namespace fs = std::filesystem;
  FOREDIFF_CHECK(t.defined(), "write_zarr_array: tensor for '", dir, "' is undefined");
  FOREDIFF_CHECK(opt.compressor.is_none() || opt.compressor.id == "blosc", "write_zarr_array: compressor '",
                 opt.compressor.id, "' is not supported (supported: none, blosc)");
  const DType dt = opt.dtype ? *opt.dtype : dtype_of<T>();
  FOREDIFF_CHECK(!numpy_typestr(dt).empty(), "write_zarr_array: dtype ", dtype_name(dt), " for '", dir,
                 "' has no numpy typestr; zarr cannot store it");
  const Tensor<T> c = t.contiguous();
  const std::string what = "write_zarr_array: '" + dir + "'";
  if (dt != dtype_of<T>()) {
    // A value the stored dtype cannot hold is refused before anything on disk changes.
    constexpr int64_t kBlock = 4096;
    std::vector<uint8_t> scratch(static_cast<size_t>(kBlock) * dtype_size(dt));
    for (int64_t i = 0; i < c.numel(); i += kBlock)
      encode_elements<T>(dt, c.data() + i, std::min(kBlock, c.numel() - i), scratch.data(), what, i);
  }
  const Shape shape = c.shape();
  Shape chunks = shape;
  for (auto& s : chunks) s = std::max<int64_t>(s, 1);
  if (!shape.empty() && opt.chunk_rows > 0) chunks[0] = opt.chunk_rows;

  std::error_code ec;
  const fs::path root(dir);
  if (fs::exists(root, ec)) {
    FOREDIFF_CHECK(fs::is_directory(root, ec), "write_zarr_array: '", dir, "' exists and is not a directory");
    const bool is_array = fs::exists(root / ".zarray", ec);
    const bool is_empty = fs::is_empty(root, ec);
    FOREDIFF_CHECK(is_array || is_empty, "write_zarr_array: '", dir,
                   "' is a non-empty directory that is not a zarr array; refusing to overwrite it");
    if (is_array) {
      fs::remove_all(root, ec);
      FOREDIFF_CHECK(!ec, "write_zarr_array: cannot remove the old array at '", dir, "': ", ec.message());
    }
  }
  fs::create_directories(root, ec);
  FOREDIFF_CHECK(!ec, "write_zarr_array: cannot create '", dir, "': ", ec.message());

  nlohmann::json meta;
  meta["zarr_format"] = 2;
  meta["shape"] = shape;
  meta["chunks"] = chunks;
  meta["dtype"] = numpy_typestr(dt);
  meta["order"] = "C";
  meta["filters"] = nullptr;
  meta["dimension_separator"] = ".";
  meta["fill_value"] = detail::zarr_zero_fill(dt);
  if (opt.compressor.is_none()) {
    meta["compressor"] = nullptr;
  } else {
    meta["compressor"] = {{"id", "blosc"},
                          {"cname", opt.compressor.cname},
                          {"clevel", opt.compressor.clevel},
                          {"shuffle", opt.compressor.shuffle},
                          {"blocksize", opt.compressor.blocksize}};
  }
  detail::zarr_write_json(root / ".zarray", meta);
  if (!opt.attrs.is_null()) {
    FOREDIFF_CHECK(opt.attrs.is_object(), "write_zarr_array: attrs for '", dir, "' must be a JSON object");
    detail::zarr_write_json(root / ".zattrs", opt.attrs);
  }

  const size_t itemsize = dtype_size(dt);
  const int64_t row_elems = shape.empty() ? 1 : shape_numel(shape) / std::max<int64_t>(shape[0], 1);
  const int64_t rows = shape.empty() ? 1 : shape[0];
  const int64_t rows_per_chunk = shape.empty() ? 1 : chunks[0];
  if (shape_numel(shape) == 0) return ZarrArray::open(dir);
  const int64_t chunk_elems = rows_per_chunk * row_elems;
  std::vector<uint8_t> raw(static_cast<size_t>(chunk_elems) * itemsize);
  std::string suffix;
  for (size_t d = 1; d < shape.size(); ++d) suffix += ".0";
  for (int64_t ci = 0; ci * rows_per_chunk < rows; ++ci) {
    const int64_t r0 = ci * rows_per_chunk;
    const int64_t n_rows = std::min(rows_per_chunk, rows - r0);
    std::fill(raw.begin(), raw.end(), 0);
    encode_elements<T>(dt, c.data() + r0 * row_elems, n_rows * row_elems, raw.data(), what, r0 * row_elems);
    const std::string key = shape.empty() ? "0" : std::to_string(ci) + suffix;
    if (opt.compressor.is_none()) {
      write_file_atomic((root / key).string(), raw.data(), raw.size());
    } else {
      const auto frame = blosc_compress_chunk(raw.data(), raw.size(), itemsize, opt.compressor.cname,
                                              opt.compressor.clevel, opt.compressor.shuffle);
      write_file_atomic((root / key).string(), frame.data(), frame.size());
    }
  }
  return ZarrArray::open(dir);
}

// A zarr v2 group (a directory holding .zgroup); members are sub-directories with .zarray or .zgroup.
class ZarrGroup {
 public:
  static ZarrGroup open(const std::string& dir) {
    const std::filesystem::path p = std::filesystem::path(dir) / ".zgroup";
    FOREDIFF_CHECK(std::filesystem::is_regular_file(p), "ZarrGroup::open: '", dir,
                   "' is not a zarr group (no .zgroup file)");
    const nlohmann::json j = detail::zarr_read_json(p);
    FOREDIFF_CHECK(j.is_object() && j.contains("zarr_format") && j["zarr_format"].is_number_integer() &&
                       j["zarr_format"].get<int64_t>() == 2,
                   "zarr: '", p.string(), "': 'zarr_format' must be 2 (only zarr v2 stores are supported)");
    ZarrGroup g;
    g.dir_ = dir;
    return g;
  }
  // Opens the group at dir, creating the directory and its .zgroup when absent.
  static ZarrGroup create(const std::string& dir) {
    std::error_code ec;
    std::filesystem::create_directories(dir, ec);
    FOREDIFF_CHECK(!ec, "ZarrGroup::create: cannot create '", dir, "': ", ec.message());
    const std::filesystem::path p = std::filesystem::path(dir) / ".zgroup";
    FOREDIFF_CHECK(!std::filesystem::exists(std::filesystem::path(dir) / ".zarray"), "ZarrGroup::create: '",
                   dir, "' is already a zarr array");
    if (!std::filesystem::exists(p)) detail::zarr_write_json(p, nlohmann::json{{"zarr_format", 2}});
    return open(dir);
  }

  const std::string& path() const { return dir_; }

  // Direct members, sorted by name.
  std::vector<std::string> members() const { return list(true, true); }
  std::vector<std::string> arrays() const { return list(true, false); }
  std::vector<std::string> groups() const { return list(false, true); }
  // `name` may be a path below this group ("data/action").
  bool has_array(const std::string& name) const {
    detail::zarr_check_member_name(name, "ZarrGroup::has_array");
    return std::filesystem::is_regular_file(std::filesystem::path(dir_) / name / ".zarray");
  }
  bool has_group(const std::string& name) const {
    detail::zarr_check_member_name(name, "ZarrGroup::has_group");
    return std::filesystem::is_regular_file(std::filesystem::path(dir_) / name / ".zgroup");
  }
  ZarrArray array(const std::string& name) const {
    detail::zarr_check_member_name(name, "ZarrGroup::array");
    if (!has_array(name)) {
      // List what the innermost existing parent group does hold, to make the typo obvious.
      const size_t slash = name.rfind('/');
      const std::filesystem::path parent =
          std::filesystem::path(dir_) / name.substr(0, slash == std::string::npos ? 0 : slash);
      ZarrGroup p;
      p.dir_ = parent.string();
      fail("ZarrGroup::array: no array '", name, "' in '", dir_, "' (arrays in '",
           parent.lexically_normal().string(),
           "': ", std::filesystem::is_directory(parent) ? join(p.arrays()) : "none", ")");
    }
    return ZarrArray::open((std::filesystem::path(dir_) / name).string());
  }
  ZarrGroup group(const std::string& name) const {
    detail::zarr_check_member_name(name, "ZarrGroup::group");
    FOREDIFF_CHECK(has_group(name), "ZarrGroup::group: no group '", name, "' in '", dir_,
                   "' (groups: ", join(groups()), ")");
    return open((std::filesystem::path(dir_) / name).string());
  }
  ZarrGroup create_group(const std::string& name) const {
    detail::zarr_check_member_name(name, "ZarrGroup::create_group");
    return create((std::filesystem::path(dir_) / name).string());
  }
  template <class T>
  ZarrArray create_array(const std::string& name, const Tensor<T>& t,
                         const ZarrWriteOptions& opt = {}) const {
    detail::zarr_check_member_name(name, "ZarrGroup::create_array");
    FOREDIFF_CHECK(!has_group(name), "ZarrGroup::create_array: '", name, "' in '", dir_, "' is a group");
    return write_zarr_array<T>((std::filesystem::path(dir_) / name).string(), t, opt);
  }

  nlohmann::json attrs() const { return detail::zarr_read_attrs(dir_); }
  void set_attrs(const nlohmann::json& attrs) const {
    FOREDIFF_CHECK(attrs.is_object(), "ZarrGroup::set_attrs: attributes must be a JSON object");
    detail::zarr_write_json(std::filesystem::path(dir_) / ".zattrs", attrs);
  }

 private:
  static std::string join(const std::vector<std::string>& names) {
    std::string s;
    for (const auto& n : names) s += (s.empty() ? "" : ", ") + n;
    return s.empty() ? "none" : s;
  }
  std::vector<std::string> list(bool want_arrays, bool want_groups) const {
    std::vector<std::string> out;
    std::error_code ec;
    for (const auto& entry : std::filesystem::directory_iterator(dir_, ec)) {
      if (!entry.is_directory()) continue;
      const bool is_array = std::filesystem::is_regular_file(entry.path() / ".zarray");
      const bool is_group = std::filesystem::is_regular_file(entry.path() / ".zgroup");
      if ((want_arrays && is_array) || (want_groups && is_group))
        out.push_back(entry.path().filename().string());
    }
    std::sort(out.begin(), out.end());
    return out;
  }

  std::string dir_;
};

}  // namespace forediff
