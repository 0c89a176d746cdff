// Element types of the file formats (safetensors names: F32, BF16, I64, ...) and the checked conversion
// of a little-endian byte buffer to Tensor<T> and back (IEEE half and bfloat16 bits: core/float16.hpp).
// Shared by safetensors.hpp and npy.hpp; every conversion that could lose an integer value throws.
#pragma once

#include <cmath>
#include <cstdint>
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

// The safetensors spelling ("F32", "BF16", "BOOL", ...).
inline const char* dtype_name(DType d) {
  switch (d) {
    case DType::F64:
      return "F64";
    case DType::F32:
      return "F32";
    case DType::F16:
      return "F16";
    case DType::BF16:
      return "BF16";
    case DType::I64:
      return "I64";
    case DType::I32:
      return "I32";
    case DType::I16:
      return "I16";
    case DType::I8:
      return "I8";
    case DType::U8:
      return "U8";
    case DType::BOOL:
      return "BOOL";
  }
  return "?";
}

// Parses a safetensors dtype name; false for names this library does not know.
inline bool parse_dtype_name(const std::string& s, DType* out) {
  static const DType all[] = {DType::F64, DType::F32, DType::F16, DType::BF16, DType::I64,
                              DType::I32, DType::I16, DType::I8,  DType::U8,   DType::BOOL};
  for (DType d : all) {
    if (s == dtype_name(d)) {
      *out = d;
      return true;
    }
  }
  return false;
}

inline size_t dtype_size(DType d) {
  switch (d) {
    case DType::F64:
    case DType::I64:
      return 8;
    case DType::F32:
    case DType::I32:
      return 4;
    case DType::F16:
    case DType::BF16:
    case DType::I16:
      return 2;
    case DType::I8:
    case DType::U8:
    case DType::BOOL:
      return 1;
  }
  return 0;
}

inline bool dtype_is_floating(DType d) {
  return d == DType::F64 || d == DType::F32 || d == DType::F16 || d == DType::BF16;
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

// ---- checked element conversion ----

namespace detail {

// Converts one value to T. Float -> integer requires a finite, integral value inside T's range;
// integer -> narrower integer requires the value to fit. `what` names the file and tensor.
template <class T, class S>
T convert_element(S v, const std::string& what, int64_t index) {
  if constexpr (std::is_same_v<T, bool>) {
    return v != S(0);
  } else if constexpr (std::is_floating_point_v<T>) {
    return static_cast<T>(v);
  } else if constexpr (std::is_floating_point_v<S>) {
    const double d = static_cast<double>(v);
    const double lo = static_cast<double>(std::numeric_limits<T>::min());
    const double hi = std::ldexp(1.0, std::numeric_limits<T>::digits);  // max + 1, exact
    if (!(std::isfinite(d) && d == std::trunc(d) && d >= lo && d < hi))
      fail(what, ": element ", index, " (", d, ") is not an integer that fits the requested integer type");
    return static_cast<T>(d);
  } else {
    using Wide = std::conditional_t<std::is_signed_v<S>, int64_t, uint64_t>;
    const Wide w = static_cast<Wide>(v);
    bool ok;
    if constexpr (std::is_signed_v<S>) {
      ok =
          w >= static_cast<int64_t>(std::numeric_limits<T>::min()) &&
          (sizeof(T) == 8 && !std::is_signed_v<T> ? true
                                                  : w <= static_cast<int64_t>(std::numeric_limits<T>::max()));
    } else {
      ok = w <= static_cast<uint64_t>(std::numeric_limits<T>::max());
    }
    if (!ok) fail(what, ": element ", index, " (", +v, ") does not fit the requested integer type");
    return static_cast<T>(v);
  }
}

template <class S, class T>
void decode_as(const uint8_t* src, int64_t n, T* out, const std::string& what) {
  if constexpr (std::is_same_v<S, T>) {
    std::memcpy(static_cast<void*>(out), src, static_cast<size_t>(n) * sizeof(T));
  } else {
    for (int64_t i = 0; i < n; ++i) {
      S v;
      std::memcpy(&v, src + i * static_cast<int64_t>(sizeof(S)), sizeof(S));
      out[i] = convert_element<T>(v, what, i);
    }
  }
}

inline uint16_t load_u16(const uint8_t* p) {
  uint16_t v;
  std::memcpy(&v, p, 2);
  return v;
}

}  // namespace detail

// Converts `n` little-endian elements of dtype `src` (possibly misaligned) into `out`.
template <class T>
void decode_elements(DType src, const uint8_t* bytes, int64_t n, T* out, const std::string& what) {
  switch (src) {
    case DType::F64:
      return detail::decode_as<double>(bytes, n, out, what);
    case DType::F32:
      return detail::decode_as<float>(bytes, n, out, what);
    case DType::I64:
      return detail::decode_as<int64_t>(bytes, n, out, what);
    case DType::I32:
      return detail::decode_as<int32_t>(bytes, n, out, what);
    case DType::I16:
      return detail::decode_as<int16_t>(bytes, n, out, what);
    case DType::I8:
      return detail::decode_as<int8_t>(bytes, n, out, what);
    case DType::U8:
      return detail::decode_as<uint8_t>(bytes, n, out, what);
    case DType::F16:
      for (int64_t i = 0; i < n; ++i)
        out[i] = detail::convert_element<T>(half_to_float(detail::load_u16(bytes + 2 * i)), what, i);
      return;
    case DType::BF16:
      for (int64_t i = 0; i < n; ++i)
        out[i] = detail::convert_element<T>(bf16_to_float(detail::load_u16(bytes + 2 * i)), what, i);
      return;
    case DType::BOOL:
      for (int64_t i = 0; i < n; ++i) {
        if (bytes[i] > 1)
          fail(what, ": BOOL element ", i, " has byte value ", int(bytes[i]), " (must be 0 or 1)");
        out[i] = static_cast<T>(bytes[i]);
      }
      return;
  }
  fail(what, ": unknown dtype");
}

// A contiguous Tensor<T> from a byte buffer holding shape_numel(shape) elements of dtype `src`.
template <class T>
Tensor<T> decode_tensor(DType src, const Shape& shape, const uint8_t* bytes, size_t nbytes,
                        const std::string& what) {
  const int64_t n = shape_numel(shape);
  FOREDIFF_CHECK(static_cast<uint64_t>(n) * dtype_size(src) == nbytes, what, ": ", nbytes,
                 " bytes do not hold ", dtype_name(src), " data of shape ", to_string(shape));
  Tensor<T> t(shape);
  if (n > 0) decode_elements<T>(src, bytes, n, t.data(), what);
  return t;
}

// Appends the elements of `t` (any layout) converted to dtype `dst` as little-endian bytes.
// F16 and BF16 round to nearest even (double inputs are first rounded to float).
template <class T>
void encode_tensor(const Tensor<T>& t, DType dst, std::vector<uint8_t>& out, const std::string& what) {
  const Tensor<T> c = t.contiguous();
  const int64_t n = c.numel();
  const T* src = c.data();
  const size_t start = out.size();
  out.resize(start + static_cast<size_t>(n) * dtype_size(dst));
  uint8_t* p = out.data() + start;
  auto put = [&](auto tag) {
    using S = decltype(tag);
    if constexpr (std::is_same_v<S, T>) {
      std::memcpy(p, static_cast<const void*>(src), static_cast<size_t>(n) * sizeof(T));
    } else {
      for (int64_t i = 0; i < n; ++i) {
        const S v = detail::convert_element<S>(src[i], what, i);
        std::memcpy(p + i * static_cast<int64_t>(sizeof(S)), &v, sizeof(S));
      }
    }
  };
  switch (dst) {
    case DType::F64:
      put(double{});
      return;
    case DType::F32:
      put(float{});
      return;
    case DType::I64:
      put(int64_t{});
      return;
    case DType::I32:
      put(int32_t{});
      return;
    case DType::I16:
      put(int16_t{});
      return;
    case DType::I8:
      put(int8_t{});
      return;
    case DType::U8:
      put(uint8_t{});
      return;
    case DType::BOOL:
      for (int64_t i = 0; i < n; ++i) p[i] = src[i] != T(0) ? 1 : 0;
      return;
    case DType::F16:
    case DType::BF16:
      for (int64_t i = 0; i < n; ++i) {
        const float f = static_cast<float>(src[i]);
        const uint16_t b = dst == DType::F16 ? float_to_half(f) : float_to_bf16(f);
        std::memcpy(p + 2 * i, &b, 2);
      }
      return;
  }
  fail(what, ": unknown dtype");
}

}  // namespace forediff
