// The AVX-512 kernels on weights in panels (the layout of kernels.hpp, the staged columns of panels.hpp),
// chosen at run time, so a build for any x86-64 CPU runs them where the CPU has AVX-512:
//   - float32 and bfloat16 weights times float columns (WeightType::kFloat32, kBFloat16, packed in
//     panels when the plan's FmaKernels says so): one FMA per weight line and column;
//   - bf16-avx512 (kBFloat16Avx512): bfloat16 weights times bfloat16 columns on AVX512-BF16's vdpbf16ps;
//   - int8-vnni (kInt8Vnni): int8 weights times int8 columns on AVX512-VNNI's vpdpbusd.
// The last two are the numeric modes of bf16-amx and int8-amx for CPUs without AMX tiles (AMD Zen 4 and
// 5; Intel Cooper Lake, Ice Lake), on the same packed weights and staged columns as the tiles.
//
// One 64-byte line of a weight tile holds 16 rows' values at 1 (float32), 2 (bfloat16) or 4 (int8)
// consecutive depths: the line times the column's values at those depths, broadcast to all 16 lanes,
// adds them to 16 rows' sums at once, so a row's sum needs no horizontal reduction, each weight line is
// loaded once for all the columns of a call and each panel is one sequential memory stream.
//
// int8: vpdpbusd multiplies unsigned bytes by signed ones. The weights' sign bits are flipped in register
// (w + 128, unsigned) and 128 times the column's sum of int8 values (staged beside the column) is
// subtracted from each sum: the int32 sums are exact, and the results are int8-amx's bit for bit. The
// float sums run over the depth in order, one lane per row, so the sum of one (row, column) depends on
// that row and column only and any split of the panels over threads gives bitwise the same results.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <string>
#include <type_traits>
#include <vector>

#include "forediff/infer/amx.hpp"
#include "forediff/infer/kernels.hpp"
#include "forediff/infer/panels.hpp"

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define FOREDIFF_AVX512_PANELS_COMPILED 1
#include <cpuid.h>
#include <immintrin.h>
#endif

namespace forediff {
namespace infer {

// The AVX-512 features the panel kernels use, as this CPU and OS offer them (CPUID leaf 7; XCR0: the OS
// saves the ZMM and mask registers). Asked once.
struct Avx512Features {
  bool foundation = false;  // AVX512F and AVX512BW: the float32 and bfloat16-weight kernels
  bool vnni = false;        // and AVX512-VNNI: int8-vnni
  bool bf16 = false;        // and AVX512-BF16: bf16-avx512
};
inline const Avx512Features& avx512_features() {
  static const Avx512Features features = [] {
    Avx512Features f;
#if defined(FOREDIFF_AVX512_PANELS_COMPILED)
    unsigned a = 0, b = 0, c = 0, d = 0;
    if (!__get_cpuid(1, &a, &b, &c, &d) || !(c & (1u << 27))) return f;  // OSXSAVE: xgetbv works
    uint32_t xcr0_lo = 0, xcr0_hi = 0;
    __asm__ volatile("xgetbv" : "=a"(xcr0_lo), "=d"(xcr0_hi) : "c"(0));
    if ((xcr0_lo & 0xE6u) != 0xE6u) return f;  // SSE, AVX, opmask, ZMM_Hi256, Hi16_ZMM state
    if (!__get_cpuid_count(7, 0, &a, &b, &c, &d)) return f;
    if (!(b & (1u << 16)) || !(b & (1u << 30))) return f;  // AVX512F, AVX512BW
    f.foundation = true;
    f.vnni = c & (1u << 11);                                              // AVX512_VNNI
    if (__get_cpuid_count(7, 1, &a, &b, &c, &d)) f.bf16 = a & (1u << 5);  // AVX512_BF16
#endif
    return f;
  }();
  return features;
}

// Whether this CPU runs a type's dot products: kInt8Vnni (AVX512-VNNI), kBFloat16Avx512 (AVX512-BF16);
// false for every other type.
inline bool avx512_dot_supports(WeightType type) {
  const Avx512Features& f = avx512_features();
  return type == WeightType::kBFloat16Avx512 ? f.bf16 : type == WeightType::kInt8Vnni && f.vnni;
}

// Whether this machine runs a weight type: the FMA types everywhere, the AMX and the AVX-512 dot types
// where the CPU (and, for AMX, the OS) offers their instructions.
inline bool weight_type_supported(WeightType type) {
  return !stages_columns(type) || amx_supports(type) || avx512_dot_supports(type);
}

// What a weight type needs of the machine, in words (for error messages).
inline const char* weight_type_requirement(WeightType type) {
  switch (type) {
    case WeightType::kBFloat16Amx:
      return "AMX-BF16 tiles (Intel Xeon Sapphire Rapids or later, Linux 5.16 or later)";
    case WeightType::kInt8Amx:
      return "AMX-INT8 tiles (Intel Xeon Sapphire Rapids or later, Linux 5.16 or later)";
    case WeightType::kBFloat16Avx512:
      return "AVX512-BF16 (AMD Zen 4 or later, Intel Cooper Lake, Sapphire Rapids or later)";
    case WeightType::kInt8Vnni:
      return "AVX512-VNNI (AMD Zen 4 or later, Intel Cascade Lake or later)";
    default:
      return "an x86-64 or other CPU";
  }
}

// The weight types this machine runs, in kAllWeightTypes order.
inline std::vector<WeightType> supported_weight_type_list() {
  std::vector<WeightType> types;
  for (WeightType t : kAllWeightTypes)
    if (weight_type_supported(t)) types.push_back(t);
  return types;
}

// The names of the weight types this machine runs, comma-separated.
inline std::string supported_weight_types() {
  std::string names;
  for (WeightType t : supported_weight_type_list())
    names += std::string(names.empty() ? "" : ", ") + weight_type_name(t);
  return names;
}

// Throws "<who>: <type> weights need <requirement>, which this machine does not offer; it runs ..." where
// this machine does not run `type`.
inline void require_weight_type_supported(WeightType type, const std::string& who) {
  FOREDIFF_CHECK(weight_type_supported(type), who, ": ", weight_type_name(type), " weights need ",
                 weight_type_requirement(type), ", which this machine does not offer; it runs ",
                 supported_weight_types());
}

// Which kernels run a plan's float32 and bfloat16 GEMMs: the row kernels of kernels.hpp (compiled for the
// build's instruction set) or the AVX-512 panel kernels here (AVX512F and AVX512BW at run time, any
// build). kAuto takes the panels where the CPU has AVX-512.
enum class FmaKernels { kAuto, kRows, kPanels };
inline const char* fma_kernels_name(FmaKernels k) {
  return k == FmaKernels::kRows ? "rows" : k == FmaKernels::kPanels ? "panels" : "auto";
}
// Whether float32 / bfloat16 weights go into panels under `kernels`; kPanels without AVX-512 is an error.
inline bool fma_weights_in_panels(FmaKernels kernels) {
  if (kernels == FmaKernels::kRows) return false;
  FOREDIFF_CHECK(
      kernels == FmaKernels::kAuto || avx512_features().foundation,
      "the panel kernels for f32 and bf16 weights need AVX512F and AVX512BW, which this CPU does not "
      "offer; use the row kernels");
  return avx512_features().foundation;
}

// The kernels a plan runs its U-Net GEMMs on for a weight type and FmaKernels choice, in words (for
// tools' reports): "amx tiles", "avx512 dot products", "avx512 panels" or "rows (<the compiled ISA>)".
inline std::string plan_kernels_name(WeightType type, FmaKernels kernels = FmaKernels::kAuto) {
  if (runs_on_amx(type)) return "amx tiles";
  if (stages_columns(type)) return "avx512 dot products";
  return fma_weights_in_panels(kernels) ? "avx512 panels" : std::string("rows (") + kernel_isa() + ")";
}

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
namespace panel_detail {

// Every function holding ZMM values carries the union of the kernels' instructions, so all of them share
// one blocking template; each kernel's own instructions appear only in its struct below, and the
// compiler emits no bf16 or VNNI instruction the source does not name.
#define FOREDIFF_PANEL_TARGET __attribute__((target("avx512f,avx512bw,avx512vnni,avx512bf16")))

// A kernel: Line = a weight line as loaded (kLineRegs vectors), Column = a column's values at the line's
// depths, broadcast (kColumnBytes of staged column per line), dot = acc + line x column, store = the 16
// sums as emit_tile reads them.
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

// int8-vnni: int8 fours times the column's int8 four, exact int32 sums (vpdpbusd, weights flipped to
// unsigned as the header says).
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
// + 16 c (emit_tile's layout); for int8, the sums less 128 x sums[c].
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
    const unsigned char* wk = w + k * kTileBytes;
    const unsigned char* ck = cols + k * kChunkBytes;
    for (int i = 0; i < 16; ++i) {
      typename K::Line lines[NP];
      for (int p = 0; p < NP; ++p) {
        const unsigned char* l = wk + p * panel_bytes + 64 * i;
        detail::prefetch<3>(l, kPanelPrefetchBytes);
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

// Rows [r0, r1) (panel-aligned r0) of a task whose columns are staged. Up to 16 columns (batch 1, every
// horizon) run in one pass, as many panels at a time as the registers allow, so each weight line is read
// from memory once; more columns (batched plans) sweep 2 panels once per block of columns, from cache
// after the first.
template <class K>
void gemm_panels(const GemmTask& t, const unsigned char* w, int64_t r0, int64_t r1) {
  const int64_t ncols = static_cast<int64_t>(t.in.size());
  const int64_t chunks = panel_depth_chunks(*t.w), col_stride = staged_column_stride_bytes(*t.w);
  const int64_t panel_bytes = chunks * kTileBytes;
  const int32_t* sums = std::is_same_v<K, Int8DotKernel> ? staged_column_sums(t) : nullptr;
  int np_max = 1;
  for (int np : {4, 3, 2})
    if (ncols <= max_columns<K>(np)) {
      np_max = np;
      break;
    }
  if (ncols > max_columns<K>(1)) np_max = 2;
  const int64_t col_block = std::min<int64_t>(ncols, max_columns<K>(np_max));
  alignas(64) float result[16 * 24];
  for (int64_t p = r0 / kAmxRows, p1 = (r1 + kAmxRows - 1) / kAmxRows; p < p1; p += np_max) {
    const int np = static_cast<int>(std::min<int64_t>(np_max, p1 - p));
    for (int64_t c0 = 0; c0 < ncols; c0 += col_block) {
      const int nc = static_cast<int>(std::min(col_block, ncols - c0));
      const unsigned char* wp = w + p * panel_bytes;
      const unsigned char* cols = t.staged + c0 * col_stride;
      const int32_t* s = sums ? sums + c0 : nullptr;
      switch (np) {
        case 4:
          block_columns<K, 4>(nc, wp, panel_bytes, chunks, cols, col_stride, s, result);
          break;
        case 3:
          block_columns<K, 3>(nc, wp, panel_bytes, chunks, cols, col_stride, s, result);
          break;
        case 2:
          block_columns<K, 2>(nc, wp, panel_bytes, chunks, cols, col_stride, s, result);
          break;
        default:
          block_columns<K, 1>(nc, wp, panel_bytes, chunks, cols, col_stride, s, result);
          break;
      }
      for (int i = 0; i < np; ++i)
        emit_tile<std::is_same_v<K, Int8DotKernel>>(t, result + 16 * nc * i, c0, nc, (p + i) * kAmxRows);
    }
  }
}

#undef FOREDIFF_PANEL_TARGET

}  // namespace panel_detail
#if defined(FOREDIFF_PANELS_GCC12_DIAGNOSTICS)
#pragma GCC diagnostic pop
#undef FOREDIFF_PANELS_GCC12_DIAGNOSTICS
#endif
#endif

// Rows [r0, r1) of a task on weights in panels that runs on AVX-512 (f32 or bf16 weights in panels,
// bf16-avx512, int8-vnni; r0 a multiple of kAmxRows, as split_rows gives), its columns staged. Without
// the instructions it needs it is an error (they would be an illegal-instruction signal).
inline void avx512_panel_gemm_rows(const GemmTask& t, int64_t r0, int64_t r1) {
  if (r0 >= r1) return;
  const WeightType type = t.w->type;
  FOREDIFF_CHECK(t.w->panels && !runs_on_amx(type) && t.staged && r0 % kAmxRows == 0,
                 "avx512_panel_gemm_rows: needs weights in panels (not AMX types), staged columns and a "
                 "panel-aligned first row");
  const Avx512Features& f = avx512_features();
  const bool ok = type == WeightType::kInt8Vnni         ? f.vnni
                  : type == WeightType::kBFloat16Avx512 ? f.bf16
                                                        : f.foundation;
  FOREDIFF_CHECK(ok, "avx512_panel_gemm_rows: this CPU lacks the AVX-512 instructions of ",
                 weight_type_name(type), " weights in panels");
#if defined(FOREDIFF_AVX512_PANELS_COMPILED)
  using namespace panel_detail;
  const auto* i8 = reinterpret_cast<const unsigned char*>(t.w->i8.data());
  const auto* b16 = reinterpret_cast<const unsigned char*>(t.w->b16.data());
  const auto* f32 = reinterpret_cast<const unsigned char*>(t.w->f32.data());
  switch (type) {
    case WeightType::kInt8Vnni:
      gemm_panels<Int8DotKernel>(t, i8, r0, r1);
      break;
    case WeightType::kBFloat16Avx512:
      gemm_panels<BFloat16DotKernel>(t, b16, r0, r1);
      break;
    case WeightType::kBFloat16:
      gemm_panels<BFloat16WeightsKernel>(t, b16, r0, r1);
      break;
    default:
      gemm_panels<Float32Kernel>(t, f32, r0, r1);
      break;
  }
#endif
}

// Rows [r0, r1) of any task on weights in panels, its columns staged: on the AMX tiles or the AVX-512
// kernels, as its weight type says.
inline void staged_gemm_rows(const GemmTask& t, int64_t r0, int64_t r1) {
  if (runs_on_amx(t.w->type))
    amx_gemm_rows(t, r0, r1);
  else
    avx512_panel_gemm_rows(t, r0, r1);
}

}  // namespace infer
}  // namespace forediff
