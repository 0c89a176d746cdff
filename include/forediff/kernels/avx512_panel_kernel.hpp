// The AVX-512 panel micro-kernel, chosen at run time (kernels/cpu_features.hpp says where it may run): NP
// panels of 16 output values per 64-byte line, one line per depth (float32; 2 or 4 depths per line for
// bfloat16 and int8), times NC broadcast columns whose values at a chunk's depths are contiguous. Each
// line is loaded once for all the columns of a call and multiplied by each column's broadcast value
// (float32: one FMA per line and column), so a sum needs no horizontal reduction and each (row, column)
// sum runs over the depth in order: the same bits for any blocking or split over threads.
//
// The inference plan (infer/avx512_panels.hpp) runs it on prepacked weights and staged columns; the
// training GEMM (ops/panel_gemm.hpp) on panels it packs per call.
#pragma once

#include <cstdint>
#include <cstring>

#include "forediff/kernels/cpu_features.hpp"
#include "forediff/kernels/prefetch.hpp"

#if defined(FOREDIFF_AVX512_PANELS_COMPILED)
#include <immintrin.h>
#endif

namespace forediff {
namespace kernels {

// One tile of a panel: 16 lines of 64 bytes (a depth chunk of 16 rows).
constexpr int64_t kPanelTileBytes = 1024;

#if defined(FOREDIFF_AVX512_PANELS_COMPILED)
// GCC 12's AVX-512 intrinsic headers build some intrinsics on an `_mm512_undefined_*()` operand that the
// compiler then reports as (maybe) uninitialised once inlined (GCC bug 105593, fixed in GCC 13), also
// under a target attribute: silenced for the kernels below.
#if defined(__GNUC__) && !defined(__clang__) && __GNUC__ < 13
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#define FOREDIFF_PANELS_GCC12_DIAGNOSTICS 1
#endif
// Every function holding ZMM values carries the union of the kernels' instructions, so all of them share
// one blocking template; each kernel's own instructions appear only in its struct below, and the
// compiler emits no bf16 or VNNI instruction the source does not name.
#define FOREDIFF_PANEL_TARGET __attribute__((target("avx512f,avx512bw,avx512vnni,avx512bf16")))

// A kernel: Line = a weight line as loaded (kLineRegs vectors), Column = a column's values at the line's
// depths, broadcast (kColumnBytes of staged column per line), dot = acc + line x column, store = the 16
// sums as the caller reads them.
struct Float32Kernel {
  static constexpr int kLineRegs = 1, kColumnBytes = 4;
  using Acc = __m512;
  using Line = __m512;
  using Column = __m512;
  FOREDIFF_PANEL_TARGET static Acc zero() { return _mm512_setzero_ps(); }
  FOREDIFF_PANEL_TARGET static Line line(const unsigned char* p) { return _mm512_load_ps(p); }
  FOREDIFF_PANEL_TARGET static Column column(const unsigned char* p) {
    float x;
    std::memcpy(&x, p, sizeof x);
    return _mm512_set1_ps(x);
  }
  FOREDIFF_PANEL_TARGET static Acc dot(Acc acc, Line w, Column x) { return _mm512_fmadd_ps(w, x, acc); }
  FOREDIFF_PANEL_TARGET static void store(float* dst, Acc acc, int32_t) { _mm512_store_ps(dst, acc); }
};

// bfloat16 weights (a line: 16 rows x 2 depths, the pair layout) times float columns: the line widened
// to two float vectors (depth 2i in the low halves, 2i + 1 in the high halves), two FMAs in depth order.
struct BFloat16WeightsKernel {
  static constexpr int kLineRegs = 2, kColumnBytes = 8;
  using Acc = __m512;
  struct Line {
    __m512 even, odd;
  };
  struct Column {
    __m512 even, odd;
  };
  FOREDIFF_PANEL_TARGET static Acc zero() { return _mm512_setzero_ps(); }
  FOREDIFF_PANEL_TARGET static Line line(const unsigned char* p) {
    const __m512i v = _mm512_load_si512(p);
    return {_mm512_castsi512_ps(_mm512_slli_epi32(v, 16)),
            _mm512_castsi512_ps(_mm512_and_si512(v, _mm512_set1_epi32(-65536)))};
  }
  FOREDIFF_PANEL_TARGET static Column column(const unsigned char* p) {
    float x[2];
    std::memcpy(x, p, sizeof x);
    return {_mm512_set1_ps(x[0]), _mm512_set1_ps(x[1])};
  }
  FOREDIFF_PANEL_TARGET static Acc dot(Acc acc, const Line& w, const Column& x) {
    return _mm512_fmadd_ps(w.odd, x.odd, _mm512_fmadd_ps(w.even, x.even, acc));
  }
  FOREDIFF_PANEL_TARGET static void store(float* dst, Acc acc, int32_t) { _mm512_store_ps(dst, acc); }
};

// The dot-product kernels' operands: a weight line as 16 lanes of 32 bits (2 bf16 or 4 int8 values each)
// and the column's 4 bytes at the line's depths, broadcast to all 16 lanes.
struct DotOperands {
  static constexpr int kLineRegs = 1, kColumnBytes = 4;
  using Line = __m512i;
  using Column = __m512i;
  FOREDIFF_PANEL_TARGET static Column column(const unsigned char* p) {
    int32_t x;
    std::memcpy(&x, p, sizeof x);
    return _mm512_set1_epi32(x);
  }
};

// bf16-avx512: bfloat16 pairs times the column's bfloat16 pair, summed in float (vdpbf16ps).
struct BFloat16DotKernel : DotOperands {
  using Acc = __m512;
  FOREDIFF_PANEL_TARGET static Acc zero() { return _mm512_setzero_ps(); }
  FOREDIFF_PANEL_TARGET static Line line(const unsigned char* p) { return _mm512_load_si512(p); }
  FOREDIFF_PANEL_TARGET static Acc dot(Acc acc, Line w, Column x) {
    return _mm512_dpbf16_ps(acc, (__m512bh)w, (__m512bh)x);
  }
  FOREDIFF_PANEL_TARGET static void store(float* dst, Acc acc, int32_t) { _mm512_store_ps(dst, acc); }
};

// int8-vnni: int8 fours times the column's int8 four (vpdpbusd multiplies unsigned bytes by signed ones:
// the weights are flipped to unsigned, w + 128, in register, and store subtracts 128 times the column's
// sum of int8 values), so the int32 sums are exact.
struct Int8DotKernel : DotOperands {
  using Acc = __m512i;
  FOREDIFF_PANEL_TARGET static Acc zero() { return _mm512_setzero_si512(); }
  FOREDIFF_PANEL_TARGET static Line line(const unsigned char* p) {
    return _mm512_xor_si512(_mm512_load_si512(p), _mm512_set1_epi8(static_cast<char>(-128)));
  }
  FOREDIFF_PANEL_TARGET static Acc dot(Acc acc, Line w, Column x) { return _mm512_dpbusd_epi32(acc, w, x); }
  // The exact sums, less 128 times the column's sum (`offset`).
  FOREDIFF_PANEL_TARGET static void store(float* dst, Acc acc, int32_t offset) {
    _mm512_store_si512(dst, _mm512_sub_epi32(acc, _mm512_set1_epi32(offset)));
  }
};

// Each panel's weight stream is prefetched this far ahead (two tiles).
constexpr uintptr_t kPanelPrefetchBytes = 2048;

// Most columns per pass for NP panels: NP x NC accumulators, NP weight lines and one broadcast column
// fit the 32 vector registers.
template <class K>
constexpr int max_columns(int np) {
  if (np == 1) return 16;
  return K::kLineRegs == 1 ? 24 / np : np == 2 ? 10 : np == 3 ? 7 : 5;
}

// NP panels (16 rows each, `panel_bytes` apart) against NC staged columns (`col_stride` bytes apart),
// over all `chunks` depth chunks: each line of each panel's tile times each column's values at the
// line's depths. Writes the result tiles to out: panel p's at out + 16 NC p, column c's 16 rows at
// + 16 c; for int8, the sums less 128 x sums[c].
template <class K, int NP, int NC>
FOREDIFF_PANEL_TARGET void block(const unsigned char* w, int64_t panel_bytes, int64_t chunks,
                                 const unsigned char* cols, int64_t col_stride, const int32_t* sums,
                                 float* out) {
  static_assert(NP >= 1 && NC >= 1 && NC <= max_columns<K>(NP), "block: too many accumulators");
  constexpr int64_t kChunkBytes = 16 * K::kColumnBytes;
  typename K::Acc acc[NP][NC];
  for (int p = 0; p < NP; ++p)
    for (int c = 0; c < NC; ++c) acc[p][c] = K::zero();
  for (int64_t k = 0; k < chunks; ++k) {
    const unsigned char* wk = w + k * kPanelTileBytes;
    const unsigned char* ck = cols + k * kChunkBytes;
    for (int i = 0; i < 16; ++i) {
      typename K::Line lines[NP];
      for (int p = 0; p < NP; ++p) {
        const unsigned char* l = wk + p * panel_bytes + 64 * i;
        prefetch<3>(l, kPanelPrefetchBytes);
        lines[p] = K::line(l);
      }
      for (int c = 0; c < NC; ++c) {
        const typename K::Column x = K::column(ck + c * col_stride + K::kColumnBytes * i);
        for (int p = 0; p < NP; ++p) acc[p][c] = K::dot(acc[p][c], lines[p], x);
      }
    }
  }
  for (int p = 0; p < NP; ++p)
    for (int c = 0; c < NC; ++c) K::store(out + 16 * (NC * p + c), acc[p][c], sums ? 128 * sums[c] : 0);
}

// block<K, NP, nc> for a run-time nc in [NC, max_columns<K>(NP)].
template <class K, int NP, int NC = 1>
void block_columns(int nc, const unsigned char* w, int64_t panel_bytes, int64_t chunks,
                   const unsigned char* cols, int64_t col_stride, const int32_t* sums, float* out) {
  if constexpr (NC < max_columns<K>(NP)) {
    if (nc > NC) return block_columns<K, NP, NC + 1>(nc, w, panel_bytes, chunks, cols, col_stride, sums, out);
  }
  block<K, NP, NC>(w, panel_bytes, chunks, cols, col_stride, sums, out);
}

#undef FOREDIFF_PANEL_TARGET

#if defined(FOREDIFF_PANELS_GCC12_DIAGNOSTICS)
#pragma GCC diagnostic pop
#undef FOREDIFF_PANELS_GCC12_DIAGNOSTICS
#endif
#endif

}  // namespace kernels
}  // namespace forediff
