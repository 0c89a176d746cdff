// Kernels of the inference plan: bfloat16 conversion, a GEMM over prepacked weight rows against a list of
// input columns (the shape of conv1d / conv_transpose1d / linear at batch 1..8: few columns, many weight
// bytes), the fused GroupNorm + Mish (+ FiLM, + residual) pass, row LayerNorm, and a plain reference twin
// of every fast kernel. AVX-512F and AVX2+FMA paths are chosen at compile time; the fallback is portable.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <new>
#include <vector>

#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif

#include "forediff/core/error.hpp"

namespace forediff {
namespace infer {

// Storage type of packed weights. Accumulation is float32 for both.
enum class WeightType { kFloat32, kBFloat16 };

inline const char* weight_type_name(WeightType t) { return t == WeightType::kFloat32 ? "f32" : "bf16"; }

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

// Round-to-nearest-even float -> bfloat16 bits (NaN stays NaN).
inline uint16_t float_to_bf16(float f) {
  uint32_t u;
  std::memcpy(&u, &f, 4);
  if ((u & 0x7fffffffu) > 0x7f800000u) return static_cast<uint16_t>((u >> 16) | 0x40u);
  u += 0x7fffu + ((u >> 16) & 1u);
  return static_cast<uint16_t>(u >> 16);
}
inline float bf16_to_float(uint16_t h) {
  const uint32_t u = static_cast<uint32_t>(h) << 16;
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}

// A 64-byte aligned, zero-filled, fixed-size buffer (the plan's arena and packed weights).
template <class T>
class AlignedBuffer {
 public:
  AlignedBuffer() = default;
  explicit AlignedBuffer(size_t n) : n_(n) {
    if (n == 0) return;
    p_ = static_cast<T*>(::operator new(n * sizeof(T), std::align_val_t(64)));
    std::memset(static_cast<void*>(p_), 0, n * sizeof(T));
  }
  ~AlignedBuffer() { release(); }
  AlignedBuffer(const AlignedBuffer&) = delete;
  AlignedBuffer& operator=(const AlignedBuffer&) = delete;
  AlignedBuffer(AlignedBuffer&& o) noexcept : p_(o.p_), n_(o.n_) { o.p_ = nullptr, o.n_ = 0; }
  AlignedBuffer& operator=(AlignedBuffer&& o) noexcept {
    if (this != &o) {
      release();
      p_ = o.p_, n_ = o.n_;
      o.p_ = nullptr, o.n_ = 0;
    }
    return *this;
  }
  T* data() { return p_; }
  const T* data() const { return p_; }
  size_t size() const { return n_; }

 private:
  void release() {
    if (p_) ::operator delete(static_cast<void*>(p_), std::align_val_t(64));
    p_ = nullptr;
  }
  T* p_ = nullptr;
  size_t n_ = 0;
};

// Reduction lengths are padded to this many floats so the vector loops need no tail.
constexpr int64_t kDepthAlign = 16;
inline int64_t round_up(int64_t v, int64_t m) { return (v + m - 1) / m * m; }

// Weight rows of one GEMM: rows x depth (depth a multiple of kDepthAlign, zero-padded), in float32 or
// bfloat16, plus a float bias per row.
struct PackedWeights {
  int64_t rows = 0, depth = 0;
  WeightType type = WeightType::kFloat32;
  AlignedBuffer<float> f32;
  AlignedBuffer<uint16_t> b16;
  std::vector<float> bias;

  // Packs from a row-major float matrix: value(r, j) for j < used_depth, zeros beyond.
  template <class F>
  void pack(int64_t r, int64_t d, WeightType t, F value) {
    FOREDIFF_CHECK(d % kDepthAlign == 0 && r > 0, "PackedWeights::pack: depth ", d, " must be a multiple of ",
                   kDepthAlign, " and rows ", r, " positive");
    rows = r, depth = d, type = t;
    bias.assign(static_cast<size_t>(r), 0.0f);
    if (t == WeightType::kFloat32) {
      f32 = AlignedBuffer<float>(static_cast<size_t>(r * d));
      for (int64_t i = 0; i < r; ++i)
        for (int64_t j = 0; j < d; ++j) f32.data()[i * d + j] = value(i, j);
    } else {
      b16 = AlignedBuffer<uint16_t>(static_cast<size_t>(r * d));
      for (int64_t i = 0; i < r; ++i)
        for (int64_t j = 0; j < d; ++j) b16.data()[i * d + j] = float_to_bf16(value(i, j));
    }
  }
  float at(int64_t r, int64_t j) const {
    return type == WeightType::kFloat32 ? f32.data()[r * depth + j] : bf16_to_float(b16.data()[r * depth + j]);
  }
  size_t bytes() const {
    return static_cast<size_t>(rows * depth) * (type == WeightType::kFloat32 ? 4 : 2);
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
};

namespace detail {

// GCC 12's AVX-512 intrinsic headers build many intrinsics on an `_mm512_undefined_*()` operand that the
// compiler then reports as (maybe) uninitialised once inlined (GCC bug 105593, fixed in GCC 13).
#if defined(__AVX512F__) && defined(__GNUC__) && !defined(__clang__) && __GNUC__ < 13
#define FOREDIFF_GCC12_AVX512_DIAGNOSTICS 1
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif

#if defined(__AVX512F__)
constexpr int kMR = 4, kNR = 6;
using vec = __m512;
inline vec vzero() { return _mm512_setzero_ps(); }
inline vec vload(const float* p) { return _mm512_loadu_ps(p); }
inline vec vload(const uint16_t* p) {
  return _mm512_castsi512_ps(
      _mm512_slli_epi32(_mm512_cvtepu16_epi32(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p))), 16));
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
constexpr int kVL = 16;
#elif defined(__AVX2__) && defined(__FMA__)
constexpr int kMR = 3, kNR = 4;
using vec = __m256;
inline vec vzero() { return _mm256_setzero_ps(); }
inline vec vload(const float* p) { return _mm256_loadu_ps(p); }
inline vec vload(const uint16_t* p) {
  return _mm256_castsi256_ps(
      _mm256_slli_epi32(_mm256_cvtepu16_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p))), 16));
}
inline vec vfma(vec a, vec b, vec c) { return _mm256_fmadd_ps(a, b, c); }
inline float vsum(vec v) {
  const __m128 lo = _mm256_castps256_ps128(v), hi = _mm256_extractf128_ps(v, 1);
  __m128 s = _mm_add_ps(lo, hi);
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
  return _mm_cvtss_f32(s);
}
constexpr int kVL = 8;
#else
// Portable: 8 independent float lanes held in an array (the compiler may vectorise it).
constexpr int kMR = 2, kNR = 4;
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
inline vec vfma(vec a, vec b, vec c) {
  for (int i = 0; i < 8; ++i) c.v[i] = a.v[i] * b.v[i] + c.v[i];
  return c;
}
inline float vsum(vec v) {
  float s = 0;
  for (int i = 0; i < 8; ++i) s += v.v[i];
  return s;
}
constexpr int kVL = 8;
#endif

// MR weight rows against NR columns; each weight vector is loaded once and used for all NR columns.
// The sum of one (row, column) depends only on that row and column, never on the blocking, so any split
// of rows or columns over threads gives bitwise the same results.
//
// Each weight row is read once per GEMM, straight from memory, so its stream is prefetched
// kPrefetchSteps vectors ahead: more requests in flight than the hardware prefetcher keeps (about 10 %
// faster at full size, docs/performance.md). A prefetch is a hint and never faults.
constexpr int64_t kPrefetchSteps = 16;
template <class WT>
inline void prefetch_ahead(const WT* p) {
#if defined(__GNUC__) || defined(__clang__)
  // Address arithmetic on integers: the target may lie past the end of the buffer.
  const uintptr_t ahead = reinterpret_cast<uintptr_t>(p) + sizeof(WT) * kPrefetchSteps * kVL;
  __builtin_prefetch(reinterpret_cast<const void*>(ahead), 0, 3);
#else
  (void)p;
#endif
}

template <class WT, int MR, int NR>
inline void micro(const WT* w, int64_t depth, const float* const* in, float* const* out, int64_t row,
                  const float* bias, bool relu) {
  vec acc[MR][NR];
  for (int r = 0; r < MR; ++r)
    for (int c = 0; c < NR; ++c) acc[r][c] = vzero();
  for (int64_t j = 0; j < depth; j += kVL) {
    vec wv[MR];
    for (int r = 0; r < MR; ++r) prefetch_ahead(w + r * depth + j);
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

template <class WT, int MR>
inline void micro_nr(int nr, const WT* w, int64_t depth, const float* const* in, float* const* out, int64_t row,
                     const float* bias, bool relu) {
  switch (nr) {
    case 1: micro<WT, MR, 1>(w, depth, in, out, row, bias, relu); break;
    case 2: micro<WT, MR, 2>(w, depth, in, out, row, bias, relu); break;
    case 3: micro<WT, MR, 3>(w, depth, in, out, row, bias, relu); break;
    case 4: micro<WT, MR, 4>(w, depth, in, out, row, bias, relu); break;
    case 5: if constexpr (kNR >= 5) micro<WT, MR, 5>(w, depth, in, out, row, bias, relu); break;
    default: if constexpr (kNR >= 6) micro<WT, MR, 6>(w, depth, in, out, row, bias, relu); break;
  }
}

template <class WT>
inline void micro_dispatch(int mr, int nr, const WT* w, int64_t depth, const float* const* in, float* const* out,
                           int64_t row, const float* bias, bool relu) {
  switch (mr) {
    case 1: micro_nr<WT, 1>(nr, w, depth, in, out, row, bias, relu); break;
    case 2: micro_nr<WT, 2>(nr, w, depth, in, out, row, bias, relu); break;
    case 3: if constexpr (kMR >= 3) micro_nr<WT, 3>(nr, w, depth, in, out, row, bias, relu); break;
    default: if constexpr (kMR >= 4) micro_nr<WT, 4>(nr, w, depth, in, out, row, bias, relu); break;
  }
}

template <class WT>
inline void gemm_rows_impl(const GemmTask& t, const WT* w, int64_t r0, int64_t r1) {
  const int64_t ncols = static_cast<int64_t>(t.in.size());
  const int64_t tile = t.col_tile > 0 ? t.col_tile : ncols;
  const int64_t depth = t.w->depth;
  for (int64_t c0 = 0; c0 < ncols; c0 += tile) {
    const int64_t c1 = std::min(ncols, c0 + tile);
    for (int64_t r = r0; r < r1; r += kMR) {
      const int mr = static_cast<int>(std::min<int64_t>(kMR, r1 - r));
      for (int64_t c = c0; c < c1; c += kNR) {
        const int nr = static_cast<int>(std::min<int64_t>(kNR, c1 - c));
        micro_dispatch<WT>(mr, nr, w + r * depth, depth, t.in.data() + c, t.out.data() + c, r, t.w->bias.data(),
                           t.relu);
      }
    }
  }
}

#if defined(FOREDIFF_GCC12_AVX512_DIAGNOSTICS)
#pragma GCC diagnostic pop
#undef FOREDIFF_GCC12_AVX512_DIAGNOSTICS
#endif

}  // namespace detail

// Rows [r0, r1) of a GEMM task (the part one thread streams).
inline void gemm_rows(const GemmTask& t, int64_t r0, int64_t r1) {
  if (r0 >= r1) return;
  if (t.w->type == WeightType::kFloat32)
    detail::gemm_rows_impl<float>(t, t.w->f32.data(), r0, r1);
  else
    detail::gemm_rows_impl<uint16_t>(t, t.w->b16.data(), r0, r1);
}

// Thread tid's share of `rows` rows, in multiples of the micro-kernel height.
inline void split_rows(int64_t rows, int tid, int nthreads, int64_t* r0, int64_t* r1) {
  const int64_t blocks = (rows + detail::kMR - 1) / detail::kMR;
  const int64_t b0 = blocks * tid / nthreads, b1 = blocks * (tid + 1) / nthreads;
  *r0 = std::min(rows, b0 * detail::kMR);
  *r1 = std::min(rows, b1 * detail::kMR);
}

// Reference twin: the same GEMM with a plain double-accumulated loop.
inline void gemm_reference(const GemmTask& t) {
  for (size_t c = 0; c < t.in.size(); ++c)
    for (int64_t r = 0; r < t.w->rows; ++r) {
      double s = t.w->bias[static_cast<size_t>(r)];
      for (int64_t j = 0; j < t.w->depth; ++j) s += static_cast<double>(t.w->at(r, j)) * t.in[c][j];
      float v = static_cast<float>(s);
      if (t.relu) v = std::max(v, 0.0f);
      t.out[c][r] = v;
    }
}

// Mish with one exp: x * tanh(softplus(x)) = x * n / (n + 2), n = e^x (e^x + 2); PyTorch's softplus
// threshold (x > 20 gives x).
inline float mish(float x) {
  if (x > 20.0f) return x;
  const float e = std::exp(x);
  const float n = e * (e + 2.0f);
  return x * n / (n + 2.0f);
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

template <bool kReference = false>
inline void group_norm_mish(const GroupNormJob& j) {
  double s = 0;
  for (int64_t l = 0; l < j.L; ++l)
    for (int64_t c = j.c0; c < j.c0 + j.cg; ++c) s += j.src[l * j.src_ld + c];
  const double n = static_cast<double>(j.L * j.cg);
  const double mean = s / n;
  double v = 0;
  for (int64_t l = 0; l < j.L; ++l)
    for (int64_t c = j.c0; c < j.c0 + j.cg; ++c) {
      const double d = j.src[l * j.src_ld + c] - mean;
      v += d * d;
    }
  const double rstd = 1.0 / std::sqrt(v / n + j.eps);
  for (int64_t l = 0; l < j.L; ++l)
    for (int64_t c = j.c0; c < j.c0 + j.cg; ++c) {
      const float g = static_cast<float>((j.src[l * j.src_ld + c] - mean) * rstd * j.gamma[c] + j.beta[c]);
      float y = kReference ? mish_reference(g) : mish(g);
      if (j.film_scale) y = j.film_scale[c] * y;
      if (j.film_bias) y = y + j.film_bias[c];
      if (j.res) y = y + j.res[l * j.res_ld + c];
      j.dst[l * j.dst_ld + c] = y;
      if (j.dst2) j.dst2[l * j.dst2_ld + c] = y;
    }
}

// LayerNorm over n values in place, optionally followed by ReLU (PointNet blocks).
inline void layer_norm_row(float* x, int64_t n, const float* gamma, const float* beta, double eps, bool relu) {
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
