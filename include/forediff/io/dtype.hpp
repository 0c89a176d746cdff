// Element types of the file formats (DType: safetensors names F32, BF16, I64, ...; numpy typestrs
// <f4, |u1, ... for .npy and zarr), and the library's one conversion policy for element values: every
// value read from or written to a file (npy, npz, safetensors, zarr chunks and fill values) and every
// number taken from JSON passes convert_element / conversion_refusal below.
#pragma once

#include <array>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <limits>
#include <string>
#include <type_traits>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/float16.hpp"
#include "forediff/core/tensor.hpp"

#if defined(__BYTE_ORDER__) && defined(__ORDER_LITTLE_ENDIAN__)
static_assert(
    __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__,
    "forediff/io reads and writes little-endian files by memcpy; big-endian hosts are not supported");
#endif

namespace forediff {

enum class DType { F64, F32, F16, BF16, I64, I32, I16, I8, U8, BOOL };

namespace detail {

struct DTypeInfo {
  DType dtype;
  const char* name;          // safetensors
  const char* numpy_kind;    // numpy typestr without its byte-order character; nullptr: numpy has none
  const char* numpy_prefix;  // the byte-order character numpy writes ('<', or '|' for single bytes)
  const char* long_name;     // in messages
  size_t size;
  bool floating;
};

// One row per DType.
inline const std::array<DTypeInfo, 10>& dtype_table() {
  static const std::array<DTypeInfo, 10> table = {{{DType::F64, "F64", "f8", "<", "float64", 8, true},
                                                   {DType::F32, "F32", "f4", "<", "float32", 4, true},
                                                   {DType::F16, "F16", "f2", "<", "float16", 2, true},
                                                   {DType::BF16, "BF16", nullptr, "", "bfloat16", 2, true},
                                                   {DType::I64, "I64", "i8", "<", "int64", 8, false},
                                                   {DType::I32, "I32", "i4", "<", "int32", 4, false},
                                                   {DType::I16, "I16", "i2", "<", "int16", 2, false},
                                                   {DType::I8, "I8", "i1", "|", "int8", 1, false},
                                                   {DType::U8, "U8", "u1", "|", "uint8", 1, false},
                                                   {DType::BOOL, "BOOL", "b1", "|", "bool", 1, false}}};
  return table;
}

inline const DTypeInfo& dtype_info(DType d) {
  for (const DTypeInfo& info : dtype_table())
    if (info.dtype == d) return info;
  fail("dtype: unknown DType value ", static_cast<int>(d));
}

}  // namespace detail

// The safetensors spelling ("F32", "BF16", "BOOL", ...).
inline const char* dtype_name(DType d) { return detail::dtype_info(d).name; }
// The numpy spelling ("float32", "bfloat16", "bool", ...), used in messages.
inline const char* dtype_long_name(DType d) { return detail::dtype_info(d).long_name; }
inline size_t dtype_size(DType d) { return detail::dtype_info(d).size; }
inline bool dtype_is_floating(DType d) { return detail::dtype_info(d).floating; }

// Parses a safetensors dtype name; false for names this library does not know.
inline bool parse_dtype_name(const std::string& s, DType* out) {
  for (const detail::DTypeInfo& info : detail::dtype_table()) {
    if (s == info.name) {
      *out = info.dtype;
      return true;
    }
  }
  return false;
}

// The numpy typestr numpy writes for `d` ("<f4", "|u1", ...), as in .npy headers and zarr's .zarray;
// the empty string for BF16, which numpy lacks.
inline std::string numpy_typestr(DType d) {
  const detail::DTypeInfo& info = detail::dtype_info(d);
  return info.numpy_kind ? std::string(info.numpy_prefix) + info.numpy_kind : std::string();
}

// The typestrs parse_numpy_typestr accepts, for messages.
inline const char* supported_numpy_typestrs() { return "<f8 <f4 <f2 <i8 <i4 <i2 |i1 |u1 |b1"; }

// True for a big-endian typestr of a multi-byte type (">f4"), which this library does not read.
inline bool numpy_typestr_is_big_endian(const std::string& s) {
  return s.size() >= 3 && s[0] == '>' && s.substr(1) != "i1" && s.substr(1) != "u1" && s.substr(1) != "b1";
}

// Parses a numpy typestr: a byte order ('<' little, '=' native, '|' not applicable; '>' only for single
// bytes) and a kind from the table above. False for anything else (big-endian, complex, strings, ...).
inline bool parse_numpy_typestr(const std::string& s, DType* out) {
  if (s.size() < 2 || numpy_typestr_is_big_endian(s)) return false;
  if (s[0] != '<' && s[0] != '=' && s[0] != '|' && s[0] != '>') return false;
  const std::string kind = s.substr(1);
  for (const detail::DTypeInfo& info : detail::dtype_table()) {
    if (info.numpy_kind && kind == info.numpy_kind) {
      *out = info.dtype;
      return true;
    }
  }
  return false;
}

// The natural file dtype of a C++ element type (bool maps to BOOL).
template <class T>
constexpr DType dtype_of() {
  if constexpr (std::is_same_v<T, double>)
    return DType::F64;
  else if constexpr (std::is_same_v<T, float>)
    return DType::F32;
  else if constexpr (std::is_same_v<T, bool>)
    return DType::BOOL;
  else if constexpr (std::is_same_v<T, int64_t>)
    return DType::I64;
  else if constexpr (std::is_same_v<T, int32_t>)
    return DType::I32;
  else if constexpr (std::is_same_v<T, int16_t>)
    return DType::I16;
  else if constexpr (std::is_same_v<T, int8_t>)
    return DType::I8;
  else if constexpr (std::is_same_v<T, uint8_t>)
    return DType::U8;
  else
    static_assert(sizeof(T) == 0, "dtype_of: no file dtype for this element type");
}

// ---- the conversion policy ----
//
// A value converts to a target type when the target holds it:
// - an integer target, and bool (the integer type of range 0..1), takes a finite, integral value inside
//   its range. 2.5, NaN and +-inf into any integer, 2^63 into int64, -1 into uint8 and 2 into bool are
//   refused; the largest double below 2^63 into int64 converts exactly.
// - a floating target takes every integer and every float, rounded to nearest; NaN and +-inf stay what
//   they are, and a finite value that would round past the target's largest finite one (1e300 into
//   float32, 70000 into float16) is refused rather than turned into infinity.
// Refused values are errors that name the file or key, the element and the value.

enum class ConversionRefusal { kNone, kNotAnInteger, kOutOfRange };

// Why `v` cannot become a T under the policy above (kNone when it can). T and S: arithmetic types.
template <class T, class S>
ConversionRefusal conversion_refusal(S v) {
  static_assert(std::is_arithmetic_v<T> && std::is_arithmetic_v<S>, "conversion_refusal: arithmetic types");
  using TL = std::numeric_limits<T>;
  if constexpr (std::is_floating_point_v<T>) {
    if constexpr (std::is_floating_point_v<S> && (std::numeric_limits<S>::max_exponent > TL::max_exponent)) {
      // Values from the midpoint between T's largest finite value and the next power of two round to
      // infinity; both are exact in the wider S.
      const S overflow = static_cast<S>(TL::max()) + std::ldexp(S(1), TL::max_exponent - TL::digits - 1);
      if (std::isfinite(v) && std::fabs(v) >= overflow) return ConversionRefusal::kOutOfRange;
    }
    return ConversionRefusal::kNone;
  } else if constexpr (std::is_floating_point_v<S>) {
    if (!std::isfinite(v) || v != std::trunc(v)) return ConversionRefusal::kNotAnInteger;
    // [lo, hi) with hi = max + 1, a power of two and exact in S (for bool: 2).
    constexpr S hi = S(2) * static_cast<S>(TL::max() / 2 + 1);
    constexpr S lo = std::is_signed_v<T> ? -hi : S(0);
    return v >= lo && v < hi ? ConversionRefusal::kNone : ConversionRefusal::kOutOfRange;
  } else {
    if constexpr (std::is_signed_v<S>) {
      if (v < 0) {
        if constexpr (!std::is_signed_v<T>) return ConversionRefusal::kOutOfRange;
        return static_cast<int64_t>(v) >= static_cast<int64_t>(TL::min()) ? ConversionRefusal::kNone
                                                                          : ConversionRefusal::kOutOfRange;
      }
    }
    return static_cast<uint64_t>(v) <= static_cast<uint64_t>(TL::max()) ? ConversionRefusal::kNone
                                                                        : ConversionRefusal::kOutOfRange;
  }
}

// A number as a message shows it: integers (and integral floats below 2^64) in full, other floats in
// the shortest form that reads back to the same value, "nan", "inf", "-inf".
template <class S>
std::string format_number(S v) {
  if constexpr (std::is_same_v<S, bool>) {
    return v ? "true" : "false";
  } else if constexpr (std::is_integral_v<S>) {
    return std::to_string(+v);
  } else {
    if (std::isnan(v)) return "nan";
    if (std::isinf(v)) return v > 0 ? "inf" : "-inf";
    char buf[64];
    if (v == std::trunc(v) && std::fabs(v) < 18446744073709551616.0) {
      std::snprintf(buf, sizeof(buf), "%.0f", static_cast<double>(v));
      return buf;
    }
    const auto r = std::to_chars(buf, buf + sizeof(buf), v);
    return std::string(buf, r.ptr);
  }
}

// The type's name as messages give it: float32, int64, uint8, bool, ...
template <class T>
std::string arithmetic_type_name() {
  if constexpr (std::is_same_v<T, bool>)
    return "bool";
  else if constexpr (std::is_floating_point_v<T>)
    return sizeof(T) == 4 ? "float32" : sizeof(T) == 8 ? "float64" : "long double";
  else
    return std::string(std::is_signed_v<T> ? "int" : "uint") + std::to_string(8 * sizeof(T));
}

// The values T holds, as messages give them: "-128 to 127", "0 or 1", "largest finite 3.4028235e+38".
template <class T>
std::string value_range_text() {
  if constexpr (std::is_same_v<T, bool>)
    return "0 or 1";
  else if constexpr (std::is_floating_point_v<T>)
    return "largest finite " + format_number(std::numeric_limits<T>::max());
  else
    return format_number(std::numeric_limits<T>::min()) + " to " +
           format_number(std::numeric_limits<T>::max());
}

// `index` of a single value that is no array element (a fill value): messages name no element.
inline constexpr int64_t kNoElementIndex = -1;

namespace detail {

// "<what>: element <index> (<value>) is not an integer, as int64 requires" and the like.
[[noreturn]] inline void fail_conversion(const std::string& what, int64_t index, const std::string& value,
                                         ConversionRefusal why, const std::string& type,
                                         const std::string& range) {
  const std::string subject = index == kNoElementIndex ? what : what + ": element " + std::to_string(index);
  if (why == ConversionRefusal::kNotAnInteger)
    fail(subject, " (", value, ") is not an integer, as ", type, " requires");
  fail(subject, " (", value, ") does not fit ", type, " (", range, ")");
}

}  // namespace detail

// `v` as a T under the conversion policy; a refused value throws an Error naming `what`, the element
// `index` (kNoElementIndex: none) and the value.
template <class T, class S>
T convert_element(S v, const std::string& what, int64_t index) {
  if constexpr (std::is_same_v<T, S>) {
    return v;
  } else {
    const ConversionRefusal why = conversion_refusal<T>(v);
    if (why != ConversionRefusal::kNone)
      detail::fail_conversion(what, index, format_number(v), why, arithmetic_type_name<T>(),
                              value_range_text<T>());
    return static_cast<T>(v);
  }
}

namespace detail {

// float -> F16 / BF16 bits; a finite value that rounds to infinity there is refused, as for any target.
inline uint16_t encode_float16(float f, DType dst, const std::string& what, int64_t index) {
  const bool half = dst == DType::F16;
  const uint16_t bits = half ? float_to_half(f) : float_to_bf16(f);
  const uint16_t inf_bits = half ? 0x7C00u : 0x7F80u;
  if (std::isfinite(f) && (bits & 0x7FFFu) == inf_bits) {
    const float largest = half ? half_to_float(0x7BFFu) : bf16_to_float(0x7F7Fu);
    fail_conversion(what, index, format_number(f), ConversionRefusal::kOutOfRange, dtype_long_name(dst),
                    "largest finite " + format_number(largest));
  }
  return bits;
}

inline int64_t element_index(int64_t first_index, int64_t i) {
  return first_index == kNoElementIndex ? kNoElementIndex : first_index + i;
}

template <class S, class T>
void decode_as(const uint8_t* src, int64_t n, T* out, const std::string& what, int64_t first_index) {
  if constexpr (std::is_same_v<S, T>) {
    // memcpy's pointers must be valid even for 0 bytes; an empty tensor's may be null.
    if (n > 0) std::memcpy(static_cast<void*>(out), src, static_cast<size_t>(n) * sizeof(T));
  } else {
    for (int64_t i = 0; i < n; ++i) {
      S v;
      std::memcpy(&v, src + i * static_cast<int64_t>(sizeof(S)), sizeof(S));
      out[i] = convert_element<T>(v, what, element_index(first_index, i));
    }
  }
}

template <class S, class T>
void encode_as(const T* src, int64_t n, uint8_t* out, const std::string& what, int64_t first_index) {
  if constexpr (std::is_same_v<S, T>) {
    if (n > 0) std::memcpy(out, static_cast<const void*>(src), static_cast<size_t>(n) * sizeof(T));
  } else {
    for (int64_t i = 0; i < n; ++i) {
      const S v = convert_element<S>(src[i], what, element_index(first_index, i));
      std::memcpy(out + i * static_cast<int64_t>(sizeof(S)), &v, sizeof(S));
    }
  }
}

inline uint16_t load_u16(const uint8_t* p) {
  uint16_t v;
  std::memcpy(&v, p, 2);
  return v;
}

// Calls f(S{}) with S the C++ type a stored element of `d` is, for the dtypes stored as a plain C++
// number (all but F16, BF16 and BOOL); false for those three.
template <class F>
bool visit_plain_dtype(DType d, F&& f) {
  switch (d) {
    case DType::F64:
      return f(double{}), true;
    case DType::F32:
      return f(float{}), true;
    case DType::I64:
      return f(int64_t{}), true;
    case DType::I32:
      return f(int32_t{}), true;
    case DType::I16:
      return f(int16_t{}), true;
    case DType::I8:
      return f(int8_t{}), true;
    case DType::U8:
      return f(uint8_t{}), true;
    case DType::F16:
    case DType::BF16:
    case DType::BOOL:
      return false;
  }
  return false;
}

}  // namespace detail

// Converts `n` little-endian elements of dtype `src` (possibly misaligned) into `out`. `what` names the
// file and array in errors; `first_index` is the index of the first element in the whole array (or
// kNoElementIndex for a lone value).
template <class T>
void decode_elements(DType src, const uint8_t* bytes, int64_t n, T* out, const std::string& what,
                     int64_t first_index = 0) {
  auto plain = [&](auto stored) { detail::decode_as<decltype(stored)>(bytes, n, out, what, first_index); };
  if (detail::visit_plain_dtype(src, plain)) return;
  for (int64_t i = 0; i < n; ++i) {
    const int64_t index = detail::element_index(first_index, i);
    if (src == DType::BOOL) {
      if (bytes[i] > 1)
        fail(what, ": BOOL element ", index, " has byte value ", int(bytes[i]), " (must be 0 or 1)");
      out[i] = convert_element<T>(bytes[i] == 1, what, index);
    } else {
      const uint16_t b = detail::load_u16(bytes + 2 * i);
      out[i] = convert_element<T>(src == DType::F16 ? half_to_float(b) : bf16_to_float(b), what, index);
    }
  }
}

// Converts `n` elements of `src` into little-endian elements of dtype `dst` at `out` (n *
// dtype_size(dst) bytes). F16 and BF16 round to nearest even (double inputs are first rounded to float).
template <class T>
void encode_elements(DType dst, const T* src, int64_t n, uint8_t* out, const std::string& what,
                     int64_t first_index = 0) {
  auto plain = [&](auto stored) { detail::encode_as<decltype(stored)>(src, n, out, what, first_index); };
  if (detail::visit_plain_dtype(dst, plain)) return;
  if (dst == DType::BOOL) return detail::encode_as<bool>(src, n, out, what, first_index);
  for (int64_t i = 0; i < n; ++i) {
    const int64_t index = detail::element_index(first_index, i);
    const uint16_t b = detail::encode_float16(convert_element<float>(src[i], what, index), dst, what, index);
    std::memcpy(out + 2 * i, &b, 2);
  }
}

// A contiguous Tensor<T> from a byte buffer holding shape_numel(shape) elements of dtype `src`.
template <class T>
Tensor<T> decode_tensor(DType src, const Shape& shape, const uint8_t* bytes, size_t nbytes,
                        const std::string& what) {
  const int64_t n = shape_numel(shape);
  FOREDIFF_CHECK(static_cast<uint64_t>(n) * dtype_size(src) == nbytes, what, ": ", nbytes,
                 " bytes do not hold ", dtype_name(src), " data of shape ", to_string(shape));
  Tensor<T> t = Tensor<T>::uninitialized(shape);
  if (n > 0) decode_elements<T>(src, bytes, n, t.data(), what);
  return t;
}

// Appends the elements of `t` (any layout) converted to dtype `dst` as little-endian bytes.
template <class T>
void encode_tensor(const Tensor<T>& t, DType dst, std::vector<uint8_t>& out, const std::string& what) {
  const Tensor<T> c = t.contiguous();
  const int64_t n = c.numel();
  const size_t start = out.size();
  out.resize(start + static_cast<size_t>(n) * dtype_size(dst));
  if (n > 0) encode_elements<T>(dst, c.data(), n, out.data() + start, what);
}

}  // namespace forediff
