// NumPy .npy files (format versions 1.0, 2.0, 3.0; little-endian, C order) read into a type-erased
// NpyArray and written from Tensor<T>; .npz archives (zip, stored or deflated members, CRC-32 checked)
// read into named NpyArrays. Every byte of a file is treated as untrusted.
#pragma once

#include <algorithm>
#include <array>
#include <cstdint>
#include <cstring>
#include <limits>
#include <map>
#include <string>
#include <utility>
#include <vector>

#if defined(FOREDIFF_HAVE_ZLIB)
#include <zlib.h>
#endif

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/io/atomic_file.hpp"
#include "forediff/io/dtype.hpp"

namespace forediff {

// An array as stored: dtype, C-order shape and its little-endian bytes.
struct NpyArray {
  DType dtype = DType::F32;
  Shape shape;
  std::vector<uint8_t> bytes;
  std::string source;  // names the file (and archive member) in conversion errors

  int64_t numel() const { return shape_numel(shape); }
  // Converted with the same rules as SafetensorsFile::get (integers must fit an integer T).
  template <class T>
  Tensor<T> to_tensor() const {
    return decode_tensor<T>(dtype, shape, bytes.data(), bytes.size(), source);
  }
};

namespace detail {

// A reader of the header's Python dict literal: {'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }
class NpyHeaderParser {
 public:
  NpyHeaderParser(const std::string& text, const std::string& source) : s_(text), source_(source) {}

  void parse(std::string* descr, bool* fortran, Shape* shape) {
    bool have_descr = false, have_fortran = false, have_shape = false;
    expect('{');
    while (true) {
      skip_ws();
      if (peek() == '}') {
        ++i_;
        break;
      }
      const std::string key = string_literal();
      expect(':');
      skip_ws();
      if (key == "descr") {
        if (peek() != '\'' && peek() != '"')
          bad("descr is not a simple type string (structured dtypes are not supported)");
        *descr = string_literal();
        have_descr = true;
      } else if (key == "fortran_order") {
        *fortran = boolean();
        have_fortran = true;
      } else if (key == "shape") {
        *shape = tuple();
        have_shape = true;
      } else {
        bad("unexpected key '" + key + "'");
      }
      skip_ws();
      if (peek() == ',') {
        ++i_;
        continue;
      }
      expect('}');
      break;
    }
    skip_ws();
    if (i_ != s_.size()) bad("unexpected characters after the dict");
    if (!have_descr || !have_fortran || !have_shape)
      bad("the dict needs the keys descr, fortran_order and shape");
  }

 private:
  [[noreturn]] void bad(const std::string& why) const {
    fail("read_npy: '", source_, "': bad header: ", why);
  }
  char peek() const { return i_ < s_.size() ? s_[i_] : '\0'; }
  void skip_ws() {
    while (i_ < s_.size() && (s_[i_] == ' ' || s_[i_] == '\t' || s_[i_] == '\n' || s_[i_] == '\r')) ++i_;
  }
  void expect(char c) {
    skip_ws();
    if (peek() != c) bad(std::string("expected '") + c + "' at character " + std::to_string(i_));
    ++i_;
  }
  std::string string_literal() {
    skip_ws();
    const char q = peek();
    if (q != '\'' && q != '"') bad("expected a quoted string at character " + std::to_string(i_));
    ++i_;
    const size_t start = i_;
    while (i_ < s_.size() && s_[i_] != q) {
      if (s_[i_] == '\\') bad("escapes in header strings are not supported");
      ++i_;
    }
    if (i_ >= s_.size()) bad("unterminated string");
    return s_.substr(start, i_++ - start);
  }
  bool boolean() {
    if (s_.compare(i_, 4, "True") == 0) {
      i_ += 4;
      return true;
    }
    if (s_.compare(i_, 5, "False") == 0) {
      i_ += 5;
      return false;
    }
    bad("fortran_order must be True or False");
  }
  Shape tuple() {
    expect('(');
    Shape shape;
    while (true) {
      skip_ws();
      if (peek() == ')') {
        ++i_;
        return shape;
      }
      int64_t v = 0;
      size_t digits = 0;
      while (i_ < s_.size() && s_[i_] >= '0' && s_[i_] <= '9') {
        const int64_t d = s_[i_] - '0';
        if (v > (std::numeric_limits<int64_t>::max() - d) / 10) bad("shape entry overflows int64");
        v = v * 10 + d;
        ++i_;
        ++digits;
      }
      if (digits == 0) bad("shape must be a tuple of non-negative integers");
      if (peek() == 'L') ++i_;  // Python 2 long literal
      shape.push_back(v);
      skip_ws();
      if (peek() == ',') {
        ++i_;
      } else if (peek() != ')') {
        bad("shape must be a tuple of non-negative integers");
      }
    }
  }

  const std::string& s_;
  const std::string& source_;
  size_t i_ = 0;
};

inline DType npy_dtype_from_descr(const std::string& descr, const std::string& source) {
  DType d;
  if (parse_numpy_typestr(descr, &d)) return d;
  if (numpy_typestr_is_big_endian(descr))
    fail("read_npy: '", source, "': big-endian data (descr '", descr,
         "') is not supported; convert with arr.astype(arr.dtype.newbyteorder('<'))");
  fail("read_npy: '", source, "': unsupported dtype '", descr, "' (supported: ", supported_numpy_typestrs(),
       ")");
}

}  // namespace detail

// Parses a whole .npy file held in memory; `source` names it in error messages.
inline NpyArray parse_npy(const uint8_t* data, size_t size, const std::string& source) {
  static const uint8_t magic[6] = {0x93, 'N', 'U', 'M', 'P', 'Y'};
  if (size < 10 || std::memcmp(data, magic, 6) != 0)
    fail("read_npy: '", source, "': not a .npy file (bad magic or shorter than 10 bytes)");
  const int major = data[6], minor = data[7];
  if (!((major == 1 || major == 2 || major == 3) && minor == 0))
    fail("read_npy: '", source, "': unsupported format version ", major, ".", minor);
  size_t header_len, prefix;
  if (major == 1) {
    header_len = static_cast<size_t>(data[8]) | (static_cast<size_t>(data[9]) << 8);
    prefix = 10;
  } else {
    if (size < 12) fail("read_npy: '", source, "': truncated header");
    uint32_t n;
    std::memcpy(&n, data + 8, 4);
    header_len = n;
    prefix = 12;
  }
  if (header_len > size - prefix)
    fail("read_npy: '", source, "': truncated header (", header_len, " header bytes announced, ",
         size - prefix, " present)");
  // Versions 1 and 2 store latin-1, version 3 UTF-8; the keys and values we accept are ASCII either way.
  const std::string header(reinterpret_cast<const char*>(data + prefix), header_len);
  std::string descr;
  bool fortran = false;
  NpyArray a;
  detail::NpyHeaderParser(header, source).parse(&descr, &fortran, &a.shape);
  if (fortran)
    fail("read_npy: '", source,
         "': fortran_order True is not supported; save np.ascontiguousarray(arr) instead");
  a.dtype = detail::npy_dtype_from_descr(descr, source);
  a.source = source;
  int64_t numel;
  try {
    numel = a.numel();
  } catch (const Error& e) {
    fail("read_npy: '", source, "': bad header: ", e.what());
  }
  const size_t body = size - prefix - header_len;
  const uint64_t need = static_cast<uint64_t>(numel);
  if (need > std::numeric_limits<uint64_t>::max() / dtype_size(a.dtype) || need * dtype_size(a.dtype) != body)
    fail("read_npy: '", source, "': shape ", to_string(a.shape), " of ", descr, " needs ",
         need * dtype_size(a.dtype), " data bytes but the file holds ", body,
         body < need * dtype_size(a.dtype) ? " (truncated)" : " (trailing bytes)");
  a.bytes.assign(data + prefix + header_len, data + size);
  return a;
}

inline NpyArray read_npy(const std::string& path) {
  const std::vector<uint8_t> bytes = read_file_bytes(path, "read_npy");
  return parse_npy(bytes.data(), bytes.size(), path);
}

template <class T>
Tensor<T> load_npy(const std::string& path) {
  return read_npy(path).to_tensor<T>();
}

// The bytes of a .npy file holding `t` (version 1.0, or 2.0 when the header needs it; header padded
// so the data starts 64-byte aligned, as numpy writes it).
template <class T>
std::vector<uint8_t> npy_bytes(const Tensor<T>& t) {
  FOREDIFF_CHECK(t.defined(), "save_npy: tensor is undefined");
  const DType dtype = dtype_of<T>();
  std::string dict = "{'descr': '" + numpy_typestr(dtype) + "', 'fortran_order': False, 'shape': (";
  for (size_t i = 0; i < t.shape().size(); ++i) {
    if (i) dict += ", ";
    dict += std::to_string(t.shape()[i]);
  }
  if (t.shape().size() == 1) dict += ",";  // Python's one-element tuple
  dict += "), }";
  size_t prefix = 10;
  size_t total = prefix + dict.size() + 1;
  if ((total + 63) / 64 * 64 - prefix > 65535) prefix = 12;
  total = prefix + dict.size() + 1;
  dict.append((64 - total % 64) % 64, ' ');
  dict += '\n';
  std::vector<uint8_t> out = {0x93, 'N', 'U', 'M', 'P', 'Y', static_cast<uint8_t>(prefix == 10 ? 1 : 2), 0};
  const uint32_t n = static_cast<uint32_t>(dict.size());
  out.push_back(static_cast<uint8_t>(n & 0xFF));
  out.push_back(static_cast<uint8_t>((n >> 8) & 0xFF));
  if (prefix == 12) {
    out.push_back(static_cast<uint8_t>((n >> 16) & 0xFF));
    out.push_back(static_cast<uint8_t>((n >> 24) & 0xFF));
  }
  out.insert(out.end(), dict.begin(), dict.end());
  encode_tensor(t, dtype, out, "save_npy");
  return out;
}

// Writes `t` as .npy atomically. T: float, double, int64_t, int32_t, int16_t, int8_t, uint8_t, bool.
template <class T>
void save_npy(const std::string& path, const Tensor<T>& t) {
  write_file_atomic(path, npy_bytes(t));
}

// ---- .npz ----

namespace detail {

inline uint32_t crc32_bytes(const uint8_t* p, size_t n) {
#if defined(FOREDIFF_HAVE_ZLIB)
  uLong crc = ::crc32(0L, Z_NULL, 0);
  while (n > 0) {
    const uInt chunk = static_cast<uInt>(std::min<size_t>(n, 1u << 30));
    crc = ::crc32(crc, p, chunk);
    p += chunk;
    n -= chunk;
  }
  return static_cast<uint32_t>(crc);
#else
  static const auto table = [] {
    std::array<uint32_t, 256> t{};
    for (uint32_t i = 0; i < 256; ++i) {
      uint32_t c = i;
      for (int k = 0; k < 8; ++k) c = (c & 1u) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
      t[i] = c;
    }
    return t;
  }();
  uint32_t c = 0xFFFFFFFFu;
  for (size_t i = 0; i < n; ++i) c = table[(c ^ p[i]) & 0xFFu] ^ (c >> 8);
  return c ^ 0xFFFFFFFFu;
#endif
}

// Bounds-checked little-endian reads from an untrusted buffer.
class ZipReader {
 public:
  ZipReader(const std::vector<uint8_t>& b, const std::string& source) : b_(b), source_(source) {}
  [[noreturn]] void bad(const std::string& why) const { fail("read_npz: '", source_, "': ", why); }
  void need(uint64_t pos, uint64_t len, const char* what) const {
    if (pos > b_.size() || len > b_.size() - pos)
      bad(std::string(what) + " lies outside the file (corrupt archive)");
  }
  template <class U>
  U get(uint64_t pos) const {
    need(pos, sizeof(U), "a zip record");
    U v;
    std::memcpy(&v, b_.data() + pos, sizeof(U));
    return v;
  }

 private:
  const std::vector<uint8_t>& b_;
  const std::string& source_;
};

inline std::vector<uint8_t> zip_inflate(const uint8_t* src, uint64_t src_len, uint64_t out_len,
                                        const std::string& where) {
#if defined(FOREDIFF_HAVE_ZLIB)
  std::vector<uint8_t> out(static_cast<size_t>(out_len));
  z_stream zs;
  std::memset(&zs, 0, sizeof(zs));
  if (inflateInit2(&zs, -MAX_WBITS) != Z_OK) fail(where, ": zlib inflateInit2 failed");
  uint64_t in_done = 0, out_done = 0;
  int rc = Z_OK;
  const uint64_t step = 1u << 30;  // zlib counts in 32-bit uInt
  while (rc != Z_STREAM_END) {
    if (zs.avail_in == 0 && in_done < src_len) {
      zs.next_in = const_cast<Bytef*>(src + in_done);
      zs.avail_in = static_cast<uInt>(std::min(step, src_len - in_done));
      in_done += zs.avail_in;
    }
    if (zs.avail_out == 0 && out_done < out_len) {
      zs.next_out = out.data() + out_done;
      zs.avail_out = static_cast<uInt>(std::min(step, out_len - out_done));
      out_done += zs.avail_out;
    }
    const uInt in_before = zs.avail_in, out_before = zs.avail_out;
    rc = inflate(&zs, Z_NO_FLUSH);
    if (rc == Z_STREAM_END) break;
    if (rc != Z_OK && rc != Z_BUF_ERROR) {
      const std::string msg = zs.msg ? zs.msg : "error";
      inflateEnd(&zs);
      fail(where, ": corrupt deflate data (", msg, ")");
    }
    if (zs.avail_in == in_before && zs.avail_out == out_before) {
      inflateEnd(&zs);
      fail(where, ": deflate data is truncated or larger than the size the archive declares");
    }
  }
  const uint64_t produced = out_done - zs.avail_out;
  inflateEnd(&zs);
  if (produced != out_len)
    fail(where, ": deflate data inflates to ", produced, " bytes but the archive declares ", out_len);
  return out;
#else
  (void)src;
  (void)src_len;
  (void)out_len;
  fail(where,
       ": member is deflate-compressed but forediff was built without zlib (the deflate codec is missing)");
#endif
}

}  // namespace detail

// A .npz archive (np.savez / np.savez_compressed): members "name.npy" become arrays named "name".
// Reading decompresses, CRC-checks and parses every member up front.
class NpzFile {
 public:
  static NpzFile read(const std::string& path) { return parse(read_file_bytes(path, "read_npz"), path); }

  static NpzFile parse(const std::vector<uint8_t>& b, const std::string& source) {
    using detail::ZipReader;
    ZipReader z(b, source);
    NpzFile f;
    f.source_ = source;
    // End of central directory: 22 bytes plus a comment of up to 65535 bytes, found from the back.
    if (b.size() < 22) z.bad("not a zip archive (too short for an end-of-central-directory record)");
    uint64_t eocd = 0;
    bool found = false;
    const uint64_t lowest = b.size() > 22 + 65535 ? b.size() - 22 - 65535 : 0;
    for (uint64_t p = b.size() - 22 + 1; p-- > lowest;) {
      if (z.get<uint32_t>(p) == 0x06054b50u && p + 22 + z.get<uint16_t>(p + 20) == b.size()) {
        eocd = p;
        found = true;
        break;
      }
    }
    if (!found) z.bad("not a zip archive (no end-of-central-directory record)");
    uint64_t count = z.get<uint16_t>(eocd + 10);
    uint64_t cd_size = z.get<uint32_t>(eocd + 12);
    uint64_t cd_offset = z.get<uint32_t>(eocd + 16);
    if (z.get<uint16_t>(eocd + 4) != 0 || z.get<uint16_t>(eocd + 6) != 0)
      z.bad("multi-disk archives are not supported");
    if (count == 0xFFFF || cd_size == 0xFFFFFFFFu || cd_offset == 0xFFFFFFFFu) {
      // zip64: the locator sits just before the classic record and points at the zip64 record.
      if (eocd < 20 || z.get<uint32_t>(eocd - 20) != 0x07064b50u)
        z.bad("zip64 end-of-central-directory locator missing");
      const uint64_t rec = z.get<uint64_t>(eocd - 20 + 8);
      if (z.get<uint32_t>(rec) != 0x06064b50u) z.bad("zip64 end-of-central-directory record missing");
      count = z.get<uint64_t>(rec + 32);
      cd_size = z.get<uint64_t>(rec + 40);
      cd_offset = z.get<uint64_t>(rec + 48);
    }
    z.need(cd_offset, cd_size, "the central directory");
    uint64_t p = cd_offset;
    for (uint64_t k = 0; k < count; ++k) {
      if (z.get<uint32_t>(p) != 0x02014b50u) z.bad("bad central directory entry signature");
      const uint16_t flags = z.get<uint16_t>(p + 8);
      const uint16_t method = z.get<uint16_t>(p + 10);
      const uint32_t crc = z.get<uint32_t>(p + 16);
      uint64_t csize = z.get<uint32_t>(p + 20);
      uint64_t usize = z.get<uint32_t>(p + 24);
      const uint16_t name_len = z.get<uint16_t>(p + 28);
      const uint16_t extra_len = z.get<uint16_t>(p + 30);
      const uint16_t comment_len = z.get<uint16_t>(p + 32);
      uint64_t local = z.get<uint32_t>(p + 42);
      z.need(p + 46, uint64_t(name_len) + extra_len + comment_len, "a central directory entry");
      const std::string member(reinterpret_cast<const char*>(b.data() + p + 46), name_len);
      // zip64 extra field (id 1): the 64-bit values, in this order, of the fields that read 0xFFFFFFFF.
      for (uint64_t e = p + 46 + name_len; e + 4 <= p + 46 + name_len + extra_len;) {
        const uint16_t id = z.get<uint16_t>(e), len = z.get<uint16_t>(e + 2);
        if (e + 4 + len > p + 46 + name_len + extra_len) z.bad("member '" + member + "': bad extra field");
        if (id == 1) {
          uint64_t q = e + 4;
          auto take = [&](uint64_t* v) {
            if (*v != 0xFFFFFFFFu) return;
            if (q + 8 > e + 4 + len) z.bad("member '" + member + "': short zip64 extra field");
            *v = z.get<uint64_t>(q);
            q += 8;
          };
          take(&usize);
          take(&csize);
          take(&local);
        }
        e += 4 + len;
      }
      p += 46 + uint64_t(name_len) + extra_len + comment_len;
      if (p > cd_offset + cd_size) z.bad("central directory entries run past its declared size");
      const std::string where = "read_npz: '" + source + "' member '" + member + "'";
      if (flags & 1u) fail(where, ": encrypted members are not supported");
      // Local header: its own name and extra lengths decide where the data starts.
      if (z.get<uint32_t>(local) != 0x04034b50u) fail(where, ": bad local header signature");
      const uint16_t lname = z.get<uint16_t>(local + 26), lextra = z.get<uint16_t>(local + 28);
      z.need(local + 30, lname, "a local header name");
      if (std::string(reinterpret_cast<const char*>(b.data() + local + 30), lname) != member)
        fail(where, ": local header name does not match the central directory");
      const uint64_t start = local + 30 + lname + lextra;
      z.need(start, csize, "member data");
      std::vector<uint8_t> data;
      if (method == 0) {
        if (csize != usize) fail(where, ": stored member has compressed size ", csize, " != size ", usize);
        data.assign(b.data() + start, b.data() + start + csize);
      } else if (method == 8) {
        // deflate expands at most ~1032:1; a larger claim is a corrupt (or hostile) header.
        if (usize > csize * 1032 + 1024)
          fail(where, ": declared size ", usize, " is impossible for ", csize, " compressed bytes");
        data = detail::zip_inflate(b.data() + start, csize, usize, where);
      } else {
        fail(where, ": unsupported compression method ", method, " (only stored and deflate)");
      }
      const uint32_t actual = detail::crc32_bytes(data.data(), data.size());
      if (actual != crc) fail(where, ": CRC-32 mismatch (archive says ", crc, ", data gives ", actual, ")");
      std::string key = member;
      if (key.size() > 4 && key.compare(key.size() - 4, 4, ".npy") == 0) key.resize(key.size() - 4);
      if (f.arrays_.count(key)) fail(where, ": duplicate array name '", key, "'");
      f.arrays_.emplace(key, parse_npy(data.data(), data.size(), source + ":" + member));
    }
    return f;
  }

  const std::string& source() const { return source_; }
  bool contains(const std::string& name) const { return arrays_.count(name) != 0; }
  size_t size() const { return arrays_.size(); }
  std::vector<std::string> names() const {
    std::vector<std::string> out;
    for (const auto& kv : arrays_) out.push_back(kv.first);
    return out;
  }
  const NpyArray& array(const std::string& name) const {
    auto it = arrays_.find(name);
    if (it == arrays_.end()) fail("NpzFile: '", source_, "' has no array named '", name, "'");
    return it->second;
  }
  template <class T>
  Tensor<T> get(const std::string& name) const {
    return array(name).to_tensor<T>();
  }

 private:
  std::string source_;
  std::map<std::string, NpyArray> arrays_;
};

}  // namespace forediff
