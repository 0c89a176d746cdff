// safetensors files (https://github.com/huggingface/safetensors): an 8-byte little-endian header length
// N, N bytes of JSON {name: {dtype, shape, data_offsets}, "__metadata__": {str: str}}, then the data
// buffer. SafetensorsFile reads and validates every byte; SafetensorsWriter writes mixed dtypes atomically.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/io/atomic_file.hpp"
#include "forediff/io/checksum.hpp"
#include "forediff/io/dtype.hpp"
#include "forediff/io/json.hpp"

namespace forediff {

// Headers longer than this are rejected before any allocation (the reference implementation's limit).
inline constexpr uint64_t kSafetensorsMaxHeaderBytes = 100000000;

// The __metadata__ key of the integrity record every file SafetensorsWriter writes: the CRC-32 (io/checksum.hpp)
// of the whole data buffer as 8 lowercase hex digits. SafetensorsFile verifies it wherever it is present;
// other safetensors readers ignore it (metadata is free-form text).
inline constexpr const char* kSafetensorsChecksumKey = "forediff.data_crc32";

namespace detail {
inline std::string crc32_hex(uint32_t crc) {
  char text[9];
  std::snprintf(text, sizeof text, "%08x", crc);
  return text;
}
}  // namespace detail

// One tensor's record: dtype and shape as stored, and where its bytes lie in the data buffer.
struct SafetensorsEntry {
  std::string name;
  DType dtype = DType::F32;
  Shape shape;
  uint64_t begin = 0;  // data_offsets, relative to the start of the data buffer
  uint64_t end = 0;
  int64_t numel() const { return shape_numel(shape); }
  uint64_t nbytes() const { return end - begin; }
};

class SafetensorsFile {
 public:
  SafetensorsFile() = default;

  static SafetensorsFile read(const std::string& path) {
    return parse(read_file_bytes(path, "read_safetensors"), path);
  }

  // Parses an in-memory file; `source` names it in error messages.
  static SafetensorsFile parse(std::vector<uint8_t> bytes, const std::string& source) {
    SafetensorsFile f;
    f.source_ = source;
    f.bytes_ = std::make_shared<const std::vector<uint8_t>>(std::move(bytes));
    f.parse_header();
    return f;
  }

  const std::string& source() const { return source_; }
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  const std::map<std::string, SafetensorsEntry>& entries() const { return entries_; }
  size_t size() const { return entries_.size(); }
  bool contains(const std::string& name) const { return entries_.count(name) != 0; }

  // Tensor names in header (sorted) order.
  std::vector<std::string> names() const {
    std::vector<std::string> out;
    out.reserve(entries_.size());
    for (const auto& kv : entries_) out.push_back(kv.first);
    return out;
  }

  const SafetensorsEntry& entry(const std::string& name) const {
    auto it = entries_.find(name);
    if (it == entries_.end()) fail("SafetensorsFile: '", source_, "' has no tensor named '", name, "'");
    return it->second;
  }
  const Shape& shape(const std::string& name) const { return entry(name).shape; }
  DType dtype(const std::string& name) const { return entry(name).dtype; }

  // The stored bytes of one tensor (little-endian, possibly misaligned: copy out with memcpy).
  const uint8_t* raw_data(const std::string& name) const {
    return bytes_->data() + data_start_ + entry(name).begin;
  }

  // The tensor converted to T: any float dtype (F16 and BF16 decoded exactly) or integer dtype to a
  // float T; integer dtypes (and integral float values) to an integer T when every value fits.
  template <class T>
  Tensor<T> get(const std::string& name) const {
    const SafetensorsEntry& e = entry(name);
    return decode_tensor<T>(e.dtype, e.shape, raw_data(name), static_cast<size_t>(e.nbytes()),
                            "SafetensorsFile: '" + source_ + "' tensor '" + name + "'");
  }

 private:
  [[noreturn]] void bad(const std::string& reason) const {
    fail("read_safetensors: '", source_, "': ", reason);
  }

  static bool as_u64(const nlohmann::json& j, uint64_t* out) {
    if (!j.is_number_integer()) return false;
    if (j.is_number_unsigned()) {
      *out = j.get<uint64_t>();
      return true;
    }
    const int64_t v = j.get<int64_t>();
    if (v < 0) return false;
    *out = static_cast<uint64_t>(v);
    return true;
  }

  void parse_header() {
    const std::vector<uint8_t>& b = *bytes_;
    if (b.size() < 8)
      bad("file is " + std::to_string(b.size()) + " bytes, shorter than the 8-byte header length");
    uint64_t n;
    std::memcpy(&n, b.data(), 8);
    if (n > kSafetensorsMaxHeaderBytes)
      bad("header length " + std::to_string(n) + " is larger than the limit of " +
          std::to_string(kSafetensorsMaxHeaderBytes) + " bytes");
    if (n > b.size() - 8)
      bad("header length " + std::to_string(n) + " exceeds the " + std::to_string(b.size() - 8) +
          " bytes after the length field (truncated header)");
    if (n == 0 || b[8] != '{') bad("header must be a JSON object starting with '{'");
    data_start_ = 8 + static_cast<size_t>(n);
    const uint64_t buffer_size = b.size() - data_start_;

    nlohmann::json header;
    try {
      header = parse_json_text(b.begin() + 8, b.begin() + 8 + static_cast<std::ptrdiff_t>(n), "header");
    } catch (const Error& e) {
      bad(e.what());
    }
    if (!header.is_object()) bad(std::string("header must be a JSON object, got ") + header.type_name());

    std::vector<const SafetensorsEntry*> order;
    for (auto it = header.begin(); it != header.end(); ++it) {
      const std::string& name = it.key();
      const nlohmann::json& v = it.value();
      if (name == "__metadata__") {
        if (v.is_null()) continue;
        if (!v.is_object())
          bad(std::string("__metadata__ must be an object of strings, got ") + v.type_name());
        for (auto m = v.begin(); m != v.end(); ++m) {
          if (!m.value().is_string())
            bad("__metadata__ value for key '" + m.key() + "' must be a string, got " +
                m.value().type_name());
          metadata_[m.key()] = m.value().get<std::string>();
        }
        continue;
      }
      const std::string where = "tensor '" + name + "': ";
      if (!v.is_object()) bad(where + "entry must be an object, got " + v.type_name());
      for (auto f = v.begin(); f != v.end(); ++f)
        if (f.key() != "dtype" && f.key() != "shape" && f.key() != "data_offsets")
          bad(where + "unknown field '" + f.key() + "'");
      if (!v.contains("dtype") || !v.contains("shape") || !v.contains("data_offsets"))
        bad(where + "entry needs the fields dtype, shape and data_offsets");
      SafetensorsEntry e;
      e.name = name;
      const nlohmann::json& dt = v["dtype"];
      if (!dt.is_string()) bad(where + "dtype must be a string");
      if (!parse_dtype_name(dt.get<std::string>(), &e.dtype))
        bad(where + "unknown dtype '" + dt.get<std::string>() +
            "' (supported: F64 F32 F16 BF16 I64 I32 I16 I8 U8 BOOL)");
      const nlohmann::json& sh = v["shape"];
      if (!sh.is_array()) bad(where + "shape must be an array of non-negative integers");
      for (const auto& d : sh) {
        uint64_t dim;
        if (!as_u64(d, &dim)) bad(where + "shape entries must be non-negative integers, got " + json_excerpt(d));
        if (dim > static_cast<uint64_t>(std::numeric_limits<int64_t>::max()))
          bad(where + "shape entry " + json_excerpt(d) + " overflows int64");
        e.shape.push_back(static_cast<int64_t>(dim));
      }
      // The shape's rule is the tensors' own (core/shape.hpp): countable and indexable in int64.
      uint64_t numel = 0;
      try {
        numel = static_cast<uint64_t>(shape_numel(e.shape));
      } catch (const Error&) {
        bad(where + "shape " + json_excerpt(sh) + " overflows: it cannot be indexed in int64");
      }
      if (numel > std::numeric_limits<uint64_t>::max() / dtype_size(e.dtype))
        bad(where + "shape " + json_excerpt(sh) + " overflows: its byte size does not fit in uint64");
      const nlohmann::json& off = v["data_offsets"];
      if (!off.is_array() || off.size() != 2 || !as_u64(off[0], &e.begin) || !as_u64(off[1], &e.end))
        bad(where + "data_offsets must be an array of two non-negative integers");
      if (e.end < e.begin)
        bad(where + "data_offsets [" + std::to_string(e.begin) + ", " + std::to_string(e.end) +
            "] end before they begin");
      if (e.end > buffer_size)
        bad(where + "data_offsets [" + std::to_string(e.begin) + ", " + std::to_string(e.end) +
            "] run past the end of the " + std::to_string(buffer_size) +
            "-byte data buffer (truncated file?)");
      const uint64_t need = numel * dtype_size(e.dtype);
      if (e.end - e.begin != need)
        bad(where + "data_offsets span " + std::to_string(e.end - e.begin) + " bytes but dtype " +
            dtype_name(e.dtype) + " with shape " + to_string(e.shape) + " needs " + std::to_string(need) +
            " bytes (byte size mismatch)");
      auto ins = entries_.emplace(name, std::move(e));
      order.push_back(&ins.first->second);
    }

    // The tensors must tile the data buffer exactly: sorted by begin, no gaps, no overlaps, from 0 to the
    // end.
    std::sort(order.begin(), order.end(), [](const SafetensorsEntry* a, const SafetensorsEntry* x) {
      return a->begin != x->begin ? a->begin < x->begin : a->end < x->end;
    });
    uint64_t expected = 0;
    for (const SafetensorsEntry* e : order) {
      const std::string range = "[" + std::to_string(e->begin) + ", " + std::to_string(e->end) + "]";
      if (e->begin > expected) {
        if (expected == 0)
          bad("tensor '" + e->name + "' data_offsets " + range +
              ": the data buffer does not start at offset 0");
        bad("tensor '" + e->name + "' data_offsets " + range + " leave a gap after offset " +
            std::to_string(expected));
      }
      if (e->begin < expected)
        bad("tensor '" + e->name + "' data_offsets " + range + " overlap the previous tensor (ends at " +
            std::to_string(expected) + ")");
      expected = e->end;
    }
    if (expected != buffer_size)
      bad("the tensors cover " + std::to_string(expected) + " bytes but the data buffer holds " +
          std::to_string(buffer_size) + " (gap or trailing bytes at the end)");
    verify_checksum(buffer_size);
  }

  void verify_checksum(uint64_t buffer_size) const {
    const auto it = metadata_.find(kSafetensorsChecksumKey);
    if (it == metadata_.end()) return;
    const std::string& recorded = it->second;
    const bool well_formed = recorded.size() == 8 && recorded.find_first_not_of("0123456789abcdef") == std::string::npos;
    if (!well_formed)
      bad(std::string("__metadata__ '") + kSafetensorsChecksumKey + "' must be 8 lowercase hex digits, got '" +
          recorded.substr(0, 64) + "'");
    const std::string actual =
        detail::crc32_hex(crc32(bytes_->data() + data_start_, static_cast<size_t>(buffer_size)));
    if (actual != recorded)
      bad("the data's CRC-32 is " + actual + " but the header records " + recorded +
          ": the tensor data is corrupt (changed after it was written)");
  }

  std::string source_;
  std::shared_ptr<const std::vector<uint8_t>> bytes_;
  size_t data_start_ = 0;
  std::map<std::string, std::string> metadata_;
  std::map<std::string, SafetensorsEntry> entries_;
};

// Collects named tensors of any dtype, then writes one safetensors file: names sorted, data in that
// order, header padded with spaces to a multiple of 8 so the data buffer starts 8-byte aligned.
class SafetensorsWriter {
 public:
  // Stores `t` with its natural dtype (float -> F32, double -> F64, int64_t -> I64, uint8_t -> U8, ...).
  template <class T>
  SafetensorsWriter& add(const std::string& name, const Tensor<T>& t) {
    return add(name, t, dtype_of<T>());
  }
  // Stores `t` converted to `dtype` (float values to F16/BF16 round to nearest even; integer dtypes
  // require every value to fit).
  template <class T>
  SafetensorsWriter& add(const std::string& name, const Tensor<T>& t, DType dtype) {
    FOREDIFF_CHECK(name != "__metadata__", "SafetensorsWriter::add: the name '__metadata__' is reserved");
    FOREDIFF_CHECK(t.defined(), "SafetensorsWriter::add: tensor '", name, "' is undefined");
    FOREDIFF_CHECK(entries_.count(name) == 0, "SafetensorsWriter::add: duplicate tensor name '", name, "'");
    Pending p;
    p.dtype = dtype;
    p.shape = t.shape();
    encode_tensor(t, dtype, p.bytes, "SafetensorsWriter::add: tensor '" + name + "'");
    entries_.emplace(name, std::move(p));
    return *this;
  }
  SafetensorsWriter& add_bf16(const std::string& name, const Tensor<float>& t) {
    return add(name, t, DType::BF16);
  }
  SafetensorsWriter& add_f16(const std::string& name, const Tensor<float>& t) {
    return add(name, t, DType::F16);
  }

  bool contains(const std::string& name) const { return entries_.count(name) != 0; }
  size_t size() const { return entries_.size(); }

  // The header bytes: JSON padded with spaces to a multiple of 8, preceded by its little-endian length.
  // __metadata__ holds `metadata` and the data's checksum (kSafetensorsChecksumKey), which replaces an
  // entry of that name in `metadata` (one copied from a file read earlier).
  std::string header_bytes(const std::map<std::string, std::string>& metadata = {}) const {
    nlohmann::json h = nlohmann::json::object();
    uint64_t offset = 0;
    for (const auto& kv : entries_) {
      const uint64_t end = offset + kv.second.bytes.size();
      h[kv.first] = {{"dtype", dtype_name(kv.second.dtype)},
                     {"shape", kv.second.shape},
                     {"data_offsets", {offset, end}}};
      offset = end;
    }
    std::map<std::string, std::string> with_checksum = metadata;  // a copied record is replaced
    uint32_t crc = 0;
    for (const auto& kv : entries_) crc = crc32(kv.second.bytes.data(), kv.second.bytes.size(), crc);
    with_checksum[kSafetensorsChecksumKey] = detail::crc32_hex(crc);
    h["__metadata__"] = with_checksum;
    std::string text = h.dump();
    text.append((8 - text.size() % 8) % 8, ' ');
    const uint64_t n = text.size();
    std::string out(8, '\0');
    std::memcpy(&out[0], &n, 8);
    return out + text;
  }

  std::vector<uint8_t> serialize(const std::map<std::string, std::string>& metadata = {}) const {
    const std::string head = header_bytes(metadata);
    std::vector<uint8_t> out(head.begin(), head.end());
    for (const auto& kv : entries_) out.insert(out.end(), kv.second.bytes.begin(), kv.second.bytes.end());
    return out;
  }

  // Writes atomically (temporary file, fsync, rename); an existing file is replaced only on success.
  void write(const std::string& path, const std::map<std::string, std::string>& metadata = {}) const {
    AtomicFileWriter w(path);
    w.write(header_bytes(metadata));
    for (const auto& kv : entries_) w.write(kv.second.bytes);
    w.commit();
  }

 private:
  struct Pending {
    DType dtype;
    Shape shape;
    std::vector<uint8_t> bytes;
  };
  std::map<std::string, Pending> entries_;
};

// Writes tensors of one element type, each with its natural dtype.
template <class T>
void save_safetensors(const std::string& path, const std::map<std::string, Tensor<T>>& tensors,
                      const std::map<std::string, std::string>& metadata = {}) {
  SafetensorsWriter w;
  for (const auto& kv : tensors) w.add(kv.first, kv.second);
  w.write(path, metadata);
}

// Reads every tensor converted to T (a convenience for small files; SafetensorsFile avoids the copies).
template <class T>
std::map<std::string, Tensor<T>> load_safetensors(const std::string& path) {
  const SafetensorsFile f = SafetensorsFile::read(path);
  std::map<std::string, Tensor<T>> out;
  for (const auto& kv : f.entries()) out.emplace(kv.first, f.get<T>(kv.first));
  return out;
}

}  // namespace forediff
