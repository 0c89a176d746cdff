// The two 16-bit float formats as bit patterns: IEEE binary16 (half) and bfloat16 (the top half of a
// float32). The one definition of each conversion, shared by the file readers and writers (io/dtype.hpp)
// and by the inference kernels' packed bf16 weights and activations (infer/kernels.hpp, infer/amx.hpp).
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

namespace forediff {

namespace detail {
inline uint32_t float_bits(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  return u;
}
inline float float_from_bits(uint32_t u) {
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}
}  // namespace detail

inline float half_to_float(uint16_t h) {
  const uint32_t sign = static_cast<uint32_t>(h & 0x8000u) << 16;
  const uint32_t exp = (h >> 10) & 0x1Fu;
  const uint32_t mant = h & 0x3FFu;
  uint32_t bits;
  if (exp == 0) {
    if (mant == 0) {
      bits = sign;
    } else {  // subnormal: mant * 2^-24, exact in float
      const float v = std::ldexp(static_cast<float>(mant), -24);
      return sign ? -v : v;
    }
  } else if (exp == 31) {
    bits = sign | 0x7F800000u | (mant << 13);
  } else {
    bits = sign | ((exp + 112u) << 23) | (mant << 13);
  }
  return detail::float_from_bits(bits);
}

// Round to nearest, ties to even; overflow gives infinity, NaN stays a (quiet) NaN.
inline uint16_t float_to_half(float f) {
  const uint32_t x = detail::float_bits(f);
  const uint16_t sign = static_cast<uint16_t>((x >> 16) & 0x8000u);
  const uint32_t absx = x & 0x7FFFFFFFu;
  if (absx > 0x7F800000u) return static_cast<uint16_t>(sign | 0x7E00u | ((absx >> 13) & 0x3FFu));
  if (absx >= 0x47800000u) return static_cast<uint16_t>(sign | 0x7C00u);  // >= 2^16 (and inf)
  const uint32_t e = absx >> 23;
  const uint32_t mant = absx & 0x7FFFFFu;
  if (e < 113) {                          // below 2^-14: half subnormal (h * 2^-24) or zero
    if (absx < 0x33000000u) return sign;  // below 2^-25 rounds to zero
    const uint32_t m = mant | 0x800000u;
    const uint32_t shift = 126u - e;  // 14..24
    uint32_t h = m >> shift;
    const uint32_t rem = m & ((1u << shift) - 1u);
    const uint32_t halfway = 1u << (shift - 1u);
    if (rem > halfway || (rem == halfway && (h & 1u))) ++h;
    return static_cast<uint16_t>(sign | h);
  }
  uint32_t h = ((e - 112u) << 10) | (mant >> 13);
  const uint32_t rem = mant & 0x1FFFu;
  if (rem > 0x1000u || (rem == 0x1000u && (h & 1u))) ++h;  // a carry may reach infinity, as it should
  return static_cast<uint16_t>(sign | h);
}

inline float bf16_to_float(uint16_t b) { return detail::float_from_bits(static_cast<uint32_t>(b) << 16); }

// Round to nearest, ties to even, as torch's float -> bfloat16 (a carry out of the largest finite value
// gives infinity); NaN stays NaN, made quiet. Branch-free, so loops over it vectorise (the AMX path
// rounds every activation column with it).
inline uint16_t float_to_bf16(float f) {
  const uint32_t u = detail::float_bits(f);
  const uint32_t rounded = (u + 0x7FFFu + ((u >> 16) & 1u)) >> 16;
  const uint32_t quiet_nan = (u >> 16) | 0x40u;
  return static_cast<uint16_t>((u & 0x7FFFFFFFu) > 0x7F800000u ? quiet_nan : rounded);
}

}  // namespace forediff
