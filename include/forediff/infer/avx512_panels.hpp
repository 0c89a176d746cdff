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
//
// The micro-kernel itself and the CPU's features are the kernel layer's (kernels/avx512_panel_kernel.hpp,
// kernels/cpu_features.hpp, shared with the training GEMM); here it runs on the plan's tasks.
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
#include "forediff/kernels/avx512_panel_kernel.hpp"
#include "forediff/kernels/cpu_features.hpp"

namespace forediff {
namespace infer {

// The AVX-512 features, as the kernel layer asks them (kernels/cpu_features.hpp).
using kernels::avx512_features;
using kernels::Avx512Features;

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
namespace panel_detail {

// The micro-kernel and its kernels (float32, bfloat16 weights, bf16 and int8 dot products) live in the
// kernel layer (kernels/avx512_panel_kernel.hpp), which the training GEMM shares.
using kernels::BFloat16DotKernel;
using kernels::BFloat16WeightsKernel;
using kernels::block_columns;
using kernels::Float32Kernel;
using kernels::Int8DotKernel;
using kernels::max_columns;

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

}  // namespace panel_detail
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
