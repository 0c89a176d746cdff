// Kernels of the inference plan: bfloat16 row packing (the conversion itself is core/float16.hpp), a GEMM
// over prepacked weight rows against a list of input columns (the shape of conv1d / conv_transpose1d /
// linear at batch 1..8: few columns, many weight bytes), the fused GroupNorm + Mish (+ FiLM, + residual)
// pass, row LayerNorm, and a plain reference twin of every fast kernel. AVX-512F and AVX2+FMA paths are
// chosen at compile time; the fallback is portable.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <new>
#include <string>
#include <type_traits>
#include <vector>

#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif

#include "forediff/core/aligned_buffer.hpp"
#include "forediff/core/error.hpp"
#include "forediff/core/float16.hpp"
#include "forediff/kernels/prefetch.hpp"

namespace forediff {
namespace infer {

// GCC 12's AVX-512 intrinsic headers build many intrinsics on an `_mm512_undefined_*()` operand that the
// compiler then reports as (maybe) uninitialised once inlined (GCC bug 105593, fixed in GCC 13): silenced
// from here to the end of the kernels (int8_scale and detail::vsum use such intrinsics).
#if defined(__AVX512F__) && defined(__GNUC__) && !defined(__clang__) && __GNUC__ < 13
#define FOREDIFF_GCC12_AVX512_DIAGNOSTICS 1
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif

// Numeric mode of a GEMM's packed weights. Accumulation is float32 in all of them.
// kFloat32, kBFloat16: float32 / bfloat16 weights times float32 activations, on the FMA kernels below.
// kBFloat16Amx: bfloat16 weights times activations rounded to bfloat16, on AMX tiles (infer/amx.hpp;
// needs AMX-BF16 at run time, see amx_available()).
// kInt8Amx: int8 weights (one scale per output channel) times int8 activations (one scale per column,
// i.e. per position and batch element, from the column's largest magnitude), exact int32 sums, on AMX
// tiles (needs AMX-INT8).
// kBFloat16Avx512, kInt8Vnni: the numeric modes of kBFloat16Amx and kInt8Amx, in the same packed layout,
// on AVX-512 dot-product instructions instead of tiles (infer/avx512_panels.hpp; need AVX512-BF16 /
// AVX512-VNNI at run time, see avx512_dot_supports()): for CPUs without AMX. int8-vnni gives the
// results of int8-amx bit for bit (both sums are exact); bf16-avx512 sums in another order than the
// tiles, so it agrees with bf16-amx to float rounding.
enum class WeightType { kFloat32, kBFloat16, kBFloat16Amx, kInt8Amx, kBFloat16Avx512, kInt8Vnni };
constexpr WeightType kAllWeightTypes[] = {WeightType::kFloat32,        WeightType::kBFloat16,
                                          WeightType::kBFloat16Amx,    WeightType::kInt8Amx,
                                          WeightType::kBFloat16Avx512, WeightType::kInt8Vnni};

inline const char* weight_type_name(WeightType t) {
  switch (t) {
    case WeightType::kFloat32:
      return "f32";
    case WeightType::kBFloat16:
      return "bf16";
    case WeightType::kBFloat16Amx:
      return "bf16-amx";
    case WeightType::kInt8Amx:
      return "int8-amx";
    case WeightType::kBFloat16Avx512:
      return "bf16-avx512";
    default:
      return "int8-vnni";
  }
}
// Whether a weight type runs on the AMX tiles (infer/amx.hpp).
inline bool runs_on_amx(WeightType t) { return t == WeightType::kBFloat16Amx || t == WeightType::kInt8Amx; }
// Whether a weight type multiplies int8 columns (kInt8Amx, kInt8Vnni) or bfloat16 columns
// (kBFloat16Amx, kBFloat16Avx512); both kinds use the tile layout of amx_storage_index /
// amx_int8_storage_index and stage their columns once per GEMM (infer/panels.hpp), not the FMA kernels.
inline bool int8_columns(WeightType t) { return t == WeightType::kInt8Amx || t == WeightType::kInt8Vnni; }
inline bool bf16_columns(WeightType t) {
  return t == WeightType::kBFloat16Amx || t == WeightType::kBFloat16Avx512;
}
inline bool stages_columns(WeightType t) { return int8_columns(t) || bf16_columns(t); }
// The WeightType of a name weight_type_name gives; anything else is an error naming the choices,
// prefixed by `what` (where the name came from, e.g. a command-line option).
inline WeightType parse_weight_type(const std::string& name, const std::string& what = "weight type") {
  for (WeightType t : kAllWeightTypes)
    if (name == weight_type_name(t)) return t;
  FOREDIFF_CHECK(false, what, ": expected f32, bf16, bf16-amx, int8-amx, bf16-avx512 or int8-vnni, got '", name,
                 "'");
  return WeightType::kFloat32;
}

// Name of the instruction path the kernels were compiled for.
inline const char* kernel_isa() {
#if defined(__AVX512F__)
  return "avx512f";
#elif defined(__AVX2__) && defined(__FMA__)
  return "avx2+fma";
#else
  return "portable";
#endif
}

// float <-> bfloat16 bits: the library's one definition (core/float16.hpp).
using forediff::bf16_to_float;
using forediff::float_to_bf16;

// Symmetric int8 quantisation: scale = largest |value| / 127 (0 for an all-zero vector), q = x / scale
// rounded to nearest even, within [-127, 127]; NaN values are skipped by the scale (as std::max skips
// its second operand) and quantise to -127, never undefined behaviour. quantize_int8 is the definition;
// int8_scale and quantize_int8_n run the AVX-512 / AVX2 instructions where compiled (GCC does not
// vectorise the max loop, whose NaN rule it must keep, and the quantising loop only in some contexts;
// in scalar code the staging weighed visibly against the short int8 weight stream of a batch-1 GEMM)
// and give the same results bit for bit: max is exact and independent of order, the
// vector max and min return their second operand for NaN as the scalar comparisons below do, and the
// rounding is the same two float adds.
constexpr float kInt8Round = 12582912.0f;  // 1.5 * 2^23: adding and subtracting it rounds to nearest even
inline int8_t quantize_int8(float x, float inv_scale) {
  float v = x * inv_scale;
  v = v >= -127.0f ? (v <= 127.0f ? v : 127.0f) : -127.0f;
  return static_cast<int8_t>(static_cast<int32_t>((v + kInt8Round) - kInt8Round));
}
inline float int8_scale(const float* x, int64_t n) {
  float m = 0.0f;
  int64_t i = 0;
#if defined(__AVX512F__)
  __m512 mv = _mm512_setzero_ps();
  for (; i + 16 <= n; i += 16) mv = _mm512_max_ps(_mm512_abs_ps(_mm512_loadu_ps(x + i)), mv);
  m = _mm512_reduce_max_ps(mv);
#elif defined(__AVX2__)
  const __m256 magnitude = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  __m256 mv = _mm256_setzero_ps();
  for (; i + 8 <= n; i += 8) mv = _mm256_max_ps(_mm256_and_ps(_mm256_loadu_ps(x + i), magnitude), mv);
  alignas(32) float lanes[8];
  _mm256_store_ps(lanes, mv);
  for (const float v : lanes) m = std::max(m, v);
#endif
  for (; i < n; ++i) m = std::max(m, std::fabs(x[i]));
  return m / 127.0f;
}
// q[j] = quantize_int8(x[j], inv_scale) for j < n.
inline void quantize_int8_n(const float* x, int64_t n, float inv_scale, int8_t* q) {
  int64_t j = 0;
#if defined(__AVX512F__)
  const __m512 inv = _mm512_set1_ps(inv_scale), lo = _mm512_set1_ps(-127.0f), hi = _mm512_set1_ps(127.0f);
  const __m512 round = _mm512_set1_ps(kInt8Round);
  for (; j + 16 <= n; j += 16) {
    const __m512 v = _mm512_min_ps(_mm512_max_ps(_mm512_mul_ps(_mm512_loadu_ps(x + j), inv), lo), hi);
    const __m512i r = _mm512_cvttps_epi32(_mm512_sub_ps(_mm512_add_ps(v, round), round));
    _mm_storeu_si128(reinterpret_cast<__m128i*>(q + j), _mm512_cvtepi32_epi8(r));
  }
#elif defined(__AVX2__)
  const __m256 inv = _mm256_set1_ps(inv_scale), lo = _mm256_set1_ps(-127.0f), hi = _mm256_set1_ps(127.0f);
  const __m256 round = _mm256_set1_ps(kInt8Round);
  for (; j + 8 <= n; j += 8) {
    const __m256 v = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(_mm256_loadu_ps(x + j), inv), lo), hi);
    const __m256i r = _mm256_cvttps_epi32(_mm256_sub_ps(_mm256_add_ps(v, round), round));
    const __m128i words = _mm_packs_epi32(_mm256_castsi256_si128(r), _mm256_extracti128_si256(r, 1));
    _mm_storel_epi64(reinterpret_cast<__m128i*>(q + j), _mm_packs_epi16(words, words));
  }
#endif
  for (; j < n; ++j) q[j] = quantize_int8(x[j], inv_scale);
}
// The sum of quantize_int8(x[j], inv_scale) over j < n, exact (|sum| <= 127 n).
inline int32_t int8_sum(const float* x, int64_t n, float inv_scale) {
  int8_t block[256];
  int32_t sum = 0;
  for (int64_t j = 0; j < n; j += 256) {
    const int64_t m = std::min<int64_t>(256, n - j);
    quantize_int8_n(x + j, m, inv_scale, block);
    for (int64_t i = 0; i < m; ++i) sum += block[i];
  }
  return sum;
}
inline float int8_inverse_scale(float scale) { return scale > 0.0f ? 1.0f / scale : 0.0f; }

// The plan's arena and packed weights: zero-filled, 64-byte aligned, large ones on huge pages
// (core/aligned_buffer.hpp).
using forediff::AlignedBuffer;

// Reduction lengths are padded to this many floats so the vector loops need no tail.
constexpr int64_t kDepthAlign = 16;
inline int64_t round_up(int64_t v, int64_t m) { return (v + m - 1) / m * m; }

namespace detail {
// Floats per vector register of the compiled path.
#if defined(__AVX512F__)
constexpr int kVL = 16;
#else
constexpr int kVL = 8;
#endif
}  // namespace detail

// bfloat16 rows are stored in chunks of 2 * kVL values: 32-bit lane k of a chunk holds value k in its
// low half and value kVL + k in its high half, so one full-width load yields both float vectors with one
// shift and one mask (not two half-width loads and two widenings). A last, shorter chunk (depth % (2 kVL)
// == kVL, possible on AVX-512 only) is stored in order. Returns the storage index of value j of a row.
constexpr int64_t kBf16Chunk = 2 * detail::kVL;
inline int64_t bf16_storage_index(int64_t depth, int64_t j) {
  const int64_t base = j / kBf16Chunk * kBf16Chunk, k = j - base;
  if (base + kBf16Chunk > depth) return j;  // the in-order tail
  return base + (k < detail::kVL ? 2 * k : 2 * (k - detail::kVL) + 1);
}

// The panel layout (infer/panels.hpp): rows in panels of kAmxRows, depth in chunks (both zero-padded);
// panel p's chunks are contiguous 1 KiB tiles of 16 lines of 64 bytes, and line i of a tile holds its
// 16 rows' values at one, two or four consecutive depths, row after row. bfloat16 (kBFloat16Amx,
// kBFloat16Avx512, and kBFloat16 weights in panels): chunks of kAmxDepth values held in pairs, value
// (n, 2i + q) of a tile at 32 i + 2 n + q (the "VNNI" pair layout the tile product reads as its second
// operand). int8 (kInt8Amx, kInt8Vnni): chunks of kAmxInt8Depth values held in fours, value (n, 4i + q)
// at 64 i + 4 n + q. float32 (kFloat32 weights in panels): chunks of kPanelF32Depth, value (n, i) at
// 16 i + n. Each returns the storage index of value (r, j).
constexpr int64_t kAmxRows = 16, kAmxDepth = 32, kAmxInt8Depth = 64, kPanelF32Depth = 16;
inline int64_t amx_storage_index(int64_t depth, int64_t r, int64_t j) {
  const int64_t chunks = round_up(depth, kAmxDepth) / kAmxDepth;
  const int64_t p = r / kAmxRows, n = r % kAmxRows, k = j / kAmxDepth, i = j % kAmxDepth / 2, q = j % 2;
  return ((p * chunks + k) * 16 + i) * 32 + 2 * n + q;
}
inline int64_t amx_int8_storage_index(int64_t depth, int64_t r, int64_t j) {
  const int64_t chunks = round_up(depth, kAmxInt8Depth) / kAmxInt8Depth;
  const int64_t p = r / kAmxRows, n = r % kAmxRows, k = j / kAmxInt8Depth, i = j % kAmxInt8Depth / 4,
                q = j % 4;
  return ((p * chunks + k) * 16 + i) * 64 + 4 * n + q;
}
inline int64_t panel_f32_storage_index(int64_t depth, int64_t r, int64_t j) {
  const int64_t chunks = round_up(depth, kPanelF32Depth) / kPanelF32Depth;
  const int64_t p = r / kAmxRows, n = r % kAmxRows, k = j / kPanelF32Depth, i = j % kPanelF32Depth;
  return ((p * chunks + k) * 16 + i) * 16 + n;
}

// Weight rows of one GEMM: rows x depth (depth a multiple of kDepthAlign, zero-padded), in float32,
// bfloat16 or int8, plus a float bias per row. float32 and bfloat16 weights are rows for the FMA kernels
// below, or panels for the AVX-512 panel kernels (infer/avx512_panels.hpp); the other types are always
// panels.
struct PackedWeights {
  int64_t rows = 0, depth = 0;
  WeightType type = WeightType::kFloat32;
  bool panels = false;  // float32 / bfloat16 weights in the panel layout
  AlignedBuffer<float> f32;
  AlignedBuffer<uint16_t> b16;
  AlignedBuffer<int8_t> i8;
  std::vector<float> row_scale;  // int8_columns(type): value = i8 * row_scale[row]
  std::vector<float> bias;

  // Packs from a row-major float matrix: value(r, j) for j < used_depth, zeros beyond; float32 and
  // bfloat16 weights in panels when `in_panels` (the other types always are).
  template <class F>
  void pack(int64_t r, int64_t d, WeightType t, F value, bool in_panels = false) {
    pack_rows(
        r, d, t,
        [&value, d](int64_t i, float* row) {
          for (int64_t j = 0; j < d; ++j) row[j] = value(i, j);
        },
        in_panels);
  }
  // Packs row by row: fill_row(i, row) writes row i's d values into `row` (zeroed before each call), and
  // each row goes into its layout in one pass without an index computation per value (a full-size
  // U-Net or ResNet holds tens of millions of weights).
  template <class FillRow>
  void pack_rows(int64_t r, int64_t d, WeightType t, FillRow fill_row, bool in_panels = false) {
    FOREDIFF_CHECK(d % kDepthAlign == 0 && r > 0, "PackedWeights::pack: depth ", d, " must be a multiple of ",
                   kDepthAlign, " and rows ", r, " positive");
    rows = r, depth = d, type = t;
    panels = in_panels || stages_columns(t);
    bias.assign(static_cast<size_t>(r), 0.0f);
    std::vector<float> row(static_cast<size_t>(d));
    const bool f32_rows = t == WeightType::kFloat32 && !panels,
               f32_panels = t == WeightType::kFloat32 && panels;
    const bool b16_rows = t == WeightType::kBFloat16 && !panels;
    const bool b16_panels = !f32_rows && !f32_panels && !b16_rows && !int8_columns(t);
    if (f32_rows) f32 = AlignedBuffer<float>(static_cast<size_t>(r * d));
    if (f32_panels)
      f32 = AlignedBuffer<float>(static_cast<size_t>(round_up(r, kAmxRows) * round_up(d, kPanelF32Depth)));
    if (b16_rows) b16 = AlignedBuffer<uint16_t>(static_cast<size_t>(r * d));
    if (b16_panels)
      b16 = AlignedBuffer<uint16_t>(static_cast<size_t>(round_up(r, kAmxRows) * round_up(d, kAmxDepth)));
    if (int8_columns(t)) {
      i8 = AlignedBuffer<int8_t>(static_cast<size_t>(round_up(r, kAmxRows) * round_up(d, kAmxInt8Depth)));
      row_scale.assign(static_cast<size_t>(r), 0.0f);
    }
    for (int64_t i = 0; i < r; ++i) {
      std::fill(row.begin(), row.end(), 0.0f);
      fill_row(i, row.data());
      const float* v = row.data();
      // Panel p = i / kAmxRows holds row i at lane n = i % kAmxRows of each of its tiles (kernels.hpp's
      // storage indices, walked in order).
      const int64_t p = i / kAmxRows, n = i % kAmxRows;
      if (f32_rows) {
        std::memcpy(f32.data() + i * d, v, static_cast<size_t>(d) * sizeof(float));
      } else if (f32_panels) {
        const int64_t chunks = round_up(d, kPanelF32Depth) / kPanelF32Depth;
        float* dst = f32.data() + p * chunks * 256 + n;
        for (int64_t k = 0; k < chunks; ++k)
          for (int64_t q = 0; q < kPanelF32Depth && k * kPanelF32Depth + q < d; ++q)
            dst[k * 256 + q * 16] = v[k * kPanelF32Depth + q];
      } else if (b16_rows) {
        uint16_t* dst = b16.data() + i * d;
        int64_t j = 0;
        for (; j + kBf16Chunk <= d; j += kBf16Chunk)
          for (int64_t k = 0; k < detail::kVL; ++k) {
            dst[j + 2 * k] = float_to_bf16(v[j + k]);
            dst[j + 2 * k + 1] = float_to_bf16(v[j + detail::kVL + k]);
          }
        for (; j < d; ++j) dst[j] = float_to_bf16(v[j]);  // the in-order tail
      } else if (b16_panels) {
        const int64_t chunks = round_up(d, kAmxDepth) / kAmxDepth;
        uint16_t* dst = b16.data() + p * chunks * 512 + 2 * n;
        for (int64_t k = 0; k < chunks; ++k)
          for (int64_t q = 0; q < kAmxDepth && k * kAmxDepth + q < d; ++q)
            dst[k * 512 + q / 2 * 32 + q % 2] = float_to_bf16(v[k * kAmxDepth + q]);
      } else {
        const float scale = int8_scale(v, d), inv = int8_inverse_scale(scale);
        row_scale[static_cast<size_t>(i)] = scale;
        const int64_t chunks = round_up(d, kAmxInt8Depth) / kAmxInt8Depth;
        int8_t* dst = i8.data() + p * chunks * 1024 + 4 * n;
        for (int64_t k = 0; k < chunks; ++k)
          for (int64_t q = 0; q < kAmxInt8Depth && k * kAmxInt8Depth + q < d; ++q)
            dst[k * 1024 + q / 4 * 64 + q % 4] = quantize_int8(v[k * kAmxInt8Depth + q], inv);
      }
    }
  }
  float at(int64_t r, int64_t j) const {
    switch (type) {
      case WeightType::kFloat32:
        return f32.data()[panels ? panel_f32_storage_index(depth, r, j) : r * depth + j];
      case WeightType::kBFloat16:
        return bf16_to_float(b16.data()[panels ? amx_storage_index(depth, r, j)
                                               : r * depth + bf16_storage_index(depth, j)]);
      case WeightType::kBFloat16Amx:
      case WeightType::kBFloat16Avx512:
        return bf16_to_float(b16.data()[amx_storage_index(depth, r, j)]);
      default:
        return static_cast<float>(i8.data()[amx_int8_storage_index(depth, r, j)]) *
               row_scale[static_cast<size_t>(r)];
    }
  }
  // Bytes streamed per GEMM (the AMX layouts' padding included).
  size_t bytes() const {
    return type == WeightType::kFloat32   ? f32.size() * 4
           : int8_columns(type)           ? i8.size()
                                          : b16.size() * 2;
  }
};

// One GEMM of the plan: out[c][r] = bias[r] + sum_j W[r][j] * in[c][j] for every column c; in[c] points
// at depth contiguous floats, out[c] at the row vector of column c. col_tile bounds how many columns are
// swept per row block (keeps many-column activations cache-resident; 0 = all).
struct GemmTask {
  const PackedWeights* w = nullptr;
  std::vector<const float*> in;
  std::vector<float*> out;
  int64_t col_tile = 0;
  bool relu = false;  // apply max(0, .) on store
  // Weights in panels only: where the columns are staged, copied, rounded to bfloat16 or quantised to
  // int8 with their scales (stage_columns; staging_bytes bytes, 64-byte aligned, infer/panels.hpp). The
  // plan points it into its arena.
  unsigned char* staged = nullptr;
  // The columns already lie at `staged` in its layout (an im2col phase gathered them there, and in[c]
  // points at column c of it), so the executor stages nothing for this task.
  bool columns_staged = false;
};

namespace detail {

#if defined(__AVX512F__)
using vec = __m512;
inline vec vzero() { return _mm512_setzero_ps(); }
inline vec vload(const float* p) { return _mm512_loadu_ps(p); }
inline vec vload(const uint16_t* p) {
  return _mm512_castsi512_ps(
      _mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p))), 16));
}
// Half h (0: values 0..15, 1: values 16..31) of a bf16 chunk (see bf16_storage_index).
inline vec vload_bf16_half(const uint16_t* chunk, int h) {
  const __m512i v = _mm512_loadu_si512(chunk);
  return _mm512_castsi512_ps(h == 0 ? _mm512_slli_epi32(v, 16)
                                    : _mm512_and_si512(v, _mm512_set1_epi32(-65536)));
}
inline vec vfma(vec a, vec b, vec c) { return _mm512_fmadd_ps(a, b, c); }
inline float vsum(vec v) {  // fixed order
  const __m256 h = _mm256_add_ps(_mm512_castps512_ps256(v),
                                 _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(v), 1)));
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(h), _mm256_extractf128_ps(h, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
  return _mm_cvtss_f32(s);
}
#elif defined(__AVX2__) && defined(__FMA__)
using vec = __m256;
inline vec vzero() { return _mm256_setzero_ps(); }
inline vec vload(const float* p) { return _mm256_loadu_ps(p); }
inline vec vload(const uint16_t* p) {
  return _mm256_castsi256_ps(
      _mm256_slli_epi32(_mm256_cvtepu16_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p))), 16));
}
inline vec vload_bf16_half(const uint16_t* chunk, int h) {
  const __m256i v = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(chunk));
  return _mm256_castsi256_ps(h == 0 ? _mm256_slli_epi32(v, 16)
                                    : _mm256_and_si256(v, _mm256_set1_epi32(-65536)));
}
inline vec vfma(vec a, vec b, vec c) { return _mm256_fmadd_ps(a, b, c); }
inline float vsum(vec v) {
  const __m128 lo = _mm256_castps256_ps128(v), hi = _mm256_extractf128_ps(v, 1);
  __m128 s = _mm_add_ps(lo, hi);
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
  return _mm_cvtss_f32(s);
}
#else
// Portable: 8 independent float lanes held in an array (the compiler may vectorise it).
struct vec {
  float v[8];
};
inline vec vzero() { return vec{{0, 0, 0, 0, 0, 0, 0, 0}}; }
inline vec vload(const float* p) {
  vec r;
  for (int i = 0; i < 8; ++i) r.v[i] = p[i];
  return r;
}
inline vec vload(const uint16_t* p) {
  vec r;
  for (int i = 0; i < 8; ++i) r.v[i] = bf16_to_float(p[i]);
  return r;
}
inline vec vload_bf16_half(const uint16_t* chunk, int h) {
  vec r;
  for (int i = 0; i < 8; ++i) r.v[i] = bf16_to_float(chunk[2 * i + h]);
  return r;
}
inline vec vfma(vec a, vec b, vec c) {
  for (int i = 0; i < 8; ++i) c.v[i] = a.v[i] * b.v[i] + c.v[i];
  return c;
}
inline float vsum(vec v) {
  float s = 0;
  for (int i = 0; i < 8; ++i) s += v.v[i];
  return s;
}
#endif

// Micro-kernel shapes: MR weight rows against NR columns per call. At batch 1 a GEMM is bound by
// streaming its weights, so a tile of columns is swept in as few passes over the rows as possible (a
// second pass re-reads the rows from L2 with no memory stream in flight): the compact shape (most FMAs
// per load) covers up to its NR columns, and for many columns (batched plans, bound by the FMAs); the
// mid and wide shapes sweep 8 / 16 columns (horizons 8 and 16) in one pass. bfloat16's compact shape
// takes more rows on AVX-512: more weight streams in flight per thread, as each row is half the bytes.
enum class Sweep { kCompact, kMid, kWide };
template <class WT, Sweep S>
struct Shape {
#if defined(__AVX512F__)
  static constexpr int kMR = S == Sweep::kCompact ? (std::is_same_v<WT, float> ? 4 : 6)
                             : S == Sweep::kMid   ? 3
                                                  : 1;
  static constexpr int kNR = S == Sweep::kCompact ? (std::is_same_v<WT, float> ? 6 : 4)
                             : S == Sweep::kMid   ? 8
                                                  : 16;
#elif defined(__AVX2__) && defined(__FMA__)
  static constexpr int kMR = S == Sweep::kCompact ? 3 : S == Sweep::kMid ? 2 : 1;
  static constexpr int kNR = S == Sweep::kCompact ? 4 : S == Sweep::kMid ? 6 : 12;
#else
  static constexpr int kMR = S == Sweep::kCompact ? 2 : 1;
  static constexpr int kNR = S == Sweep::kCompact ? 4 : S == Sweep::kMid ? 8 : 16;
#endif
};
// The shape for a tile of n columns, and its row count.
template <class WT>
inline Sweep sweep_for(int64_t n) {
  if (n <= Shape<WT, Sweep::kCompact>::kNR) return Sweep::kCompact;
  if (n <= Shape<WT, Sweep::kMid>::kNR) return Sweep::kMid;
  if (n <= Shape<WT, Sweep::kWide>::kNR) return Sweep::kWide;
  return Sweep::kCompact;
}
template <class WT>
inline int64_t sweep_rows(int64_t n) {
  switch (sweep_for<WT>(n)) {
    case Sweep::kCompact: return Shape<WT, Sweep::kCompact>::kMR;
    case Sweep::kMid: return Shape<WT, Sweep::kMid>::kMR;
    default: return Shape<WT, Sweep::kWide>::kMR;
  }
}

// MR weight rows against NR columns; each weight vector is loaded once and used for all NR columns.
// The sum of one (row, column) depends only on that row and column, never on the blocking, so any split
// of rows or columns over threads gives bitwise the same results.
//
// Each weight row is read once per GEMM, straight from memory, so its stream is prefetched
// kPrefetchBytes ahead: more requests in flight than the hardware prefetcher keeps, which the weight
// stream of a batch-1 GEMM needs to reach the memory bandwidth. A prefetch is a hint and never faults.
constexpr uintptr_t kPrefetchBytes = 1024;
// The prefetch hint of the kernel layer (kernels/prefetch.hpp).
using kernels::prefetch;

// The bf16 shapes with fewer rows than the compact one (mid, wide) keep few weight streams in flight, so
// they also fetch the same position of the next row block into L2: twice the streams, and the next call
// finds its rows in L2 (the bf16 horizon-8 levels gain in the profile; f32 and the compact shapes do
// not).
template <class WT, int MR>
constexpr bool kPrefetchNextBlock = std::is_same_v<WT, uint16_t> && MR < Shape<WT, Sweep::kCompact>::kMR;

template <class WT, int MR, int NR>
inline void micro(const WT* w, int64_t depth, const float* const* in, float* const* out, int64_t row,
                  const float* bias, bool relu) {
  vec acc[MR][NR];
  for (int r = 0; r < MR; ++r)
    for (int c = 0; c < NR; ++c) acc[r][c] = vzero();
  int64_t j = 0;
  if constexpr (std::is_same_v<WT, uint16_t>) {
    // Whole bf16 chunks: one load per row and chunk, each lane summing in the same order as below.
    for (const int64_t whole = depth / kBf16Chunk * kBf16Chunk; j < whole; j += kBf16Chunk) {
      for (int r = 0; r < MR; ++r) prefetch<3>(w + r * depth + j, kPrefetchBytes);
      if constexpr (kPrefetchNextBlock<WT, MR>)
        for (int r = 0; r < MR; ++r) prefetch<2>(w + (MR + r) * depth + j, 0);
      for (int h = 0; h < 2; ++h) {
        vec wv[MR];
        for (int r = 0; r < MR; ++r) wv[r] = vload_bf16_half(w + r * depth + j, h);
        for (int c = 0; c < NR; ++c) {
          const vec xv = vload(in[c] + j + h * kVL);
          for (int r = 0; r < MR; ++r) acc[r][c] = vfma(wv[r], xv, acc[r][c]);
        }
      }
    }
  }
  for (; j < depth; j += kVL) {  // float32 rows, and the in-order bf16 tail
    vec wv[MR];
    for (int r = 0; r < MR; ++r) prefetch<3>(w + r * depth + j, kPrefetchBytes);
    for (int r = 0; r < MR; ++r) wv[r] = vload(w + r * depth + j);
    for (int c = 0; c < NR; ++c) {
      const vec xv = vload(in[c] + j);
      for (int r = 0; r < MR; ++r) acc[r][c] = vfma(wv[r], xv, acc[r][c]);
    }
  }
  for (int c = 0; c < NR; ++c)
    for (int r = 0; r < MR; ++r) {
      float v = vsum(acc[r][c]) + bias[row + r];
      if (relu) v = std::max(v, 0.0f);
      out[c][row + r] = v;
    }
}

// micro<WT, MR, nr> for 1 <= nr <= NR (the last call of a column range may be narrower).
template <class WT, int MR, int NR>
inline void micro_cols(int nr, const WT* w, int64_t depth, const float* const* in, float* const* out,
                       int64_t row, const float* bias, bool relu) {
  if constexpr (NR > 1)
    if (nr < NR) return micro_cols<WT, MR, NR - 1>(nr, w, depth, in, out, row, bias, relu);
  micro<WT, MR, NR>(w, depth, in, out, row, bias, relu);
}

// Rows [r0, r1) against columns [c0, c0 + n): rows in blocks of MR (the last few one by one), the columns
// in the fewest calls of at most NR, of near-equal width (8 columns as 4 + 4, not 6 + 2).
template <class WT, int MR, int NR>
inline void sweep(const GemmTask& t, const WT* w, int64_t r0, int64_t r1, int64_t c0, int64_t n) {
  const int64_t calls = (n + NR - 1) / NR, depth = t.w->depth;
  for (int64_t r = r0; r < r1;) {
    const bool block = r + MR <= r1;
    for (int64_t k = 0; k < calls; ++k) {
      const int64_t c = c0 + n * k / calls;
      const int nr = static_cast<int>(c0 + n * (k + 1) / calls - c);
      if (block)
        micro_cols<WT, MR, NR>(nr, w + r * depth, depth, t.in.data() + c, t.out.data() + c, r,
                               t.w->bias.data(), t.relu);
      else
        micro_cols<WT, 1, NR>(nr, w + r * depth, depth, t.in.data() + c, t.out.data() + c, r,
                              t.w->bias.data(), t.relu);
    }
    r += block ? MR : 1;
  }
}

template <class WT>
inline void gemm_rows_impl(const GemmTask& t, const WT* w, int64_t r0, int64_t r1) {
  const int64_t ncols = static_cast<int64_t>(t.in.size());
  const int64_t tile = t.col_tile > 0 ? t.col_tile : ncols;
  for (int64_t c0 = 0; c0 < ncols; c0 += tile) {
    const int64_t n = std::min(ncols, c0 + tile) - c0;
    switch (sweep_for<WT>(n)) {
      case Sweep::kCompact:
        sweep<WT, Shape<WT, Sweep::kCompact>::kMR, Shape<WT, Sweep::kCompact>::kNR>(t, w, r0, r1, c0, n);
        break;
      case Sweep::kMid:
        sweep<WT, Shape<WT, Sweep::kMid>::kMR, Shape<WT, Sweep::kMid>::kNR>(t, w, r0, r1, c0, n);
        break;
      case Sweep::kWide:
        sweep<WT, Shape<WT, Sweep::kWide>::kMR, Shape<WT, Sweep::kWide>::kNR>(t, w, r0, r1, c0, n);
        break;
    }
  }
}

#if defined(FOREDIFF_GCC12_AVX512_DIAGNOSTICS)
#pragma GCC diagnostic pop
#undef FOREDIFF_GCC12_AVX512_DIAGNOSTICS
#endif

}  // namespace detail

// Rows [r0, r1) of a GEMM task (the part one thread streams).
// Tasks on weights in panels run on staged_gemm_rows (infer/avx512_panels.hpp) instead.
inline void gemm_rows(const GemmTask& t, int64_t r0, int64_t r1) {
  FOREDIFF_CHECK(!t.w->panels, "gemm_rows: ", weight_type_name(t.w->type),
                 " weights in panels run on staged_gemm_rows (infer/avx512_panels.hpp)");
  if (r0 >= r1) return;
  if (t.w->type == WeightType::kFloat32)
    detail::gemm_rows_impl<float>(t, t.w->f32.data(), r0, r1);
  else
    detail::gemm_rows_impl<uint16_t>(t, t.w->b16.data(), r0, r1);
}

// Thread tid's share of a GEMM's rows, in multiples of the height of the micro-kernel that sweeps them.
inline void split_rows(const GemmTask& t, int tid, int nthreads, int64_t* r0, int64_t* r1) {
  const int64_t ncols = static_cast<int64_t>(t.in.size());
  const int64_t n = t.col_tile > 0 ? std::min(ncols, t.col_tile) : ncols;
  const int64_t mr = t.w->panels                           ? kAmxRows  // whole panels
                     : t.w->type == WeightType::kFloat32 ? detail::sweep_rows<float>(n)
                                                         : detail::sweep_rows<uint16_t>(n);
  const int64_t rows = t.w->rows;
  const int64_t blocks = (rows + mr - 1) / mr;
  const int64_t b0 = blocks * tid / nthreads, b1 = blocks * (tid + 1) / nthreads;
  *r0 = std::min(rows, b0 * mr);
  *r1 = std::min(rows, b1 * mr);
}

// Reference twin: the same GEMM with a plain double-accumulated loop (tile layouts: on the columns as the
// tiles and dot products see them, rounded to bfloat16 or quantised to int8 and scaled back).
inline void gemm_reference(const GemmTask& t) {
  const WeightType type = t.w->type;
  for (size_t c = 0; c < t.in.size(); ++c) {
    const float scale = int8_columns(type) ? int8_scale(t.in[c], t.w->depth) : 0.0f;
    const float inv = int8_inverse_scale(scale);
    for (int64_t r = 0; r < t.w->rows; ++r) {
      double s = t.w->bias[static_cast<size_t>(r)];
      for (int64_t j = 0; j < t.w->depth; ++j) {
        const float v = t.in[c][j];
        const float x = bf16_columns(type)   ? bf16_to_float(float_to_bf16(v))
                        : int8_columns(type) ? static_cast<float>(quantize_int8(v, inv)) * scale
                                             : v;
        s += static_cast<double>(t.w->at(r, j)) * x;
      }
      float v = static_cast<float>(s);
      if (t.relu) v = std::max(v, 0.0f);
      t.out[c][r] = v;
    }
  }
}

// e^x for x in [-87, 20] (arguments are clamped to it), relative error about 2e-7: Cody-Waite range
// reduction to 2^n e^f, |f| <= ln2 / 2, and the Cephes polynomial. Branch-free and without library calls
// (std::exp is one per element), so loops over it vectorise.
inline float exp_clamped(float x) {
  x = std::max(-87.0f, std::min(x, 20.0f));  // in this order NaN becomes -87: no NaN reaches the int cast
  // n = round(x / ln2) by the 1.5 * 2^23 trick: plain float adds, where std::floor would keep GCC from
  // vectorising the loop (it may raise FP exceptions).
  constexpr float kRound = 12582912.0f;
  const float n = (x * 1.44269504088896341f + kRound) - kRound;
  const float f = (x - n * 0.693359375f) - n * -2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * f + 1.3981999507e-3f;
  p = p * f + 8.3334519073e-3f;
  p = p * f + 4.1665795894e-2f;
  p = p * f + 1.6666665459e-1f;
  p = p * f + 5.0000001201e-1f;
  p = p * f * f + f + 1.0f;
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;  // 2^n, n in [-126, 29]
  float scale;
  std::memcpy(&scale, &bits, 4);
  return p * scale;
}

// Mish with one exp: x * tanh(softplus(x)) = x * m / (m + 2), m = e^x (e^x + 2). Beyond x = 20 (PyTorch's
// softplus threshold) m / (m + 2) rounds to exactly 1 in float, so the clamp inside exp_clamped gives x.
inline float mish(float x) {
  const float e = exp_clamped(x);
  const float m = e * (e + 2.0f);
  return x * (m / (m + 2.0f));  // not (x * m) / ..., which overflows for large x
}
inline float mish_reference(float x) { return x * std::tanh(x > 20.0f ? x : std::log1p(std::exp(x))); }

// One (batch element, group) of the fused GroupNorm -> Mish -> [FiLM] -> [+ residual] pass.
// src: L rows of channels at stride src_ld (raw conv output); the group's channels are [c0, c0 + cg).
// film_scale / film_bias: per-channel FiLM (scale may be null: additive bias only; both null: none).
// res: residual rows at stride res_ld (null: none). dst / dst2: destination rows at stride dst_ld /
// dst2_ld (dst2 may be null), channel offsets included in the pointers.
struct GroupNormJob {
  const float* src;
  int64_t src_ld;
  int64_t L, c0, cg;
  const float* gamma;
  const float* beta;
  double eps;
  const float* film_scale;
  const float* film_bias;
  const float* res;
  int64_t res_ld;
  float* dst;
  int64_t dst_ld;
  float* dst2;
  int64_t dst2_ld;
};

namespace detail {
// Sum of term(x) over a group's values in double. The fast path keeps kSumLanes partial sums (channel c
// of a row into lane c % kSumLanes, then the lanes in a fixed order; it vectorises), where one serial
// chain of double adds costs the add's latency per value, which left the norm passes bound by latency
// rather than by memory. The reference twin sums in one chain.
constexpr int64_t kSumLanes = 16;
template <bool kReference, class F>
inline double group_sum(const GroupNormJob& j, F term) {
  if constexpr (kReference) {
    double s = 0;
    for (int64_t l = 0; l < j.L; ++l)
      for (int64_t c = j.c0; c < j.c0 + j.cg; ++c) s += term(j.src[l * j.src_ld + c]);
    return s;
  } else {
    double lane[kSumLanes] = {};
    const int64_t whole = j.cg / kSumLanes * kSumLanes;
    for (int64_t l = 0; l < j.L; ++l) {
      const float* row = j.src + l * j.src_ld + j.c0;
      for (int64_t c = 0; c < whole; c += kSumLanes)
        for (int64_t k = 0; k < kSumLanes; ++k) lane[k] += term(row[c + k]);
      for (int64_t c = whole; c < j.cg; ++c) lane[c - whole] += term(row[c]);
    }
    for (int64_t width = kSumLanes / 2; width > 0; width /= 2)
      for (int64_t k = 0; k < width; ++k) lane[k] += lane[k + width];
    return lane[0];
  }
}
}  // namespace detail

template <bool kReference = false>
inline void group_norm_mish(const GroupNormJob& j) {
  const double n = static_cast<double>(j.L * j.cg);
  const double mean = detail::group_sum<kReference>(j, [](float x) { return static_cast<double>(x); }) / n;
  const double v = detail::group_sum<kReference>(j, [mean](float x) {
    const double d = x - mean;
    return d * d;
  });
  const double rstd = 1.0 / std::sqrt(v / n + j.eps);
  // Channels in blocks: the normalise + Mish loop has no branches (it vectorises), the optional FiLM,
  // residual and second destination are separate loops over the block.
  constexpr int64_t kBlock = 64;
  float y[kBlock];
  const float meanf = static_cast<float>(mean), rstdf = static_cast<float>(rstd);
  for (int64_t l = 0; l < j.L; ++l)
    for (int64_t c0 = j.c0; c0 < j.c0 + j.cg; c0 += kBlock) {
      const int64_t nb = std::min(kBlock, j.c0 + j.cg - c0);
      const float* src = j.src + l * j.src_ld + c0;
      for (int64_t i = 0; i < nb; ++i) {
        const float g = (src[i] - meanf) * rstdf * j.gamma[c0 + i] + j.beta[c0 + i];
        y[i] = kReference ? mish_reference(g) : mish(g);
      }
      if (j.film_scale)
        for (int64_t i = 0; i < nb; ++i) y[i] = j.film_scale[c0 + i] * y[i];
      if (j.film_bias)
        for (int64_t i = 0; i < nb; ++i) y[i] = y[i] + j.film_bias[c0 + i];
      if (j.res)
        for (int64_t i = 0; i < nb; ++i) y[i] = y[i] + j.res[l * j.res_ld + c0 + i];
      std::memcpy(j.dst + l * j.dst_ld + c0, y, static_cast<size_t>(nb) * sizeof(float));
      if (j.dst2) std::memcpy(j.dst2 + l * j.dst2_ld + c0, y, static_cast<size_t>(nb) * sizeof(float));
    }
}

// LayerNorm over n values in place, optionally followed by ReLU (PointNet blocks).
inline void layer_norm_row(float* x, int64_t n, const float* gamma, const float* beta, double eps,
                           bool relu) {
  double s = 0;
  for (int64_t i = 0; i < n; ++i) s += x[i];
  const double mean = s / static_cast<double>(n);
  double v = 0;
  for (int64_t i = 0; i < n; ++i) v += (x[i] - mean) * (x[i] - mean);
  const double rstd = 1.0 / std::sqrt(v / static_cast<double>(n) + eps);
  for (int64_t i = 0; i < n; ++i) {
    float y = static_cast<float>((x[i] - mean) * rstd * gamma[i] + beta[i]);
    x[i] = relu ? std::max(y, 0.0f) : y;
  }
}

}  // namespace infer
}  // namespace forediff
