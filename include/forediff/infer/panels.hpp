// The panel layout's columns and results, shared by its two engines (the AMX tiles of infer/amx.hpp and
// the AVX-512 kernels of infer/avx512_panels.hpp). Weights in panels (PackedWeights::panels; the layouts
// are in kernels.hpp) are streamed one 1 KiB tile after another; a GEMM's input columns are first
// staged, once per GEMM, into depth chunks that match the tiles: rounded to bfloat16 or quantised to
// int8 for the types that multiply bf16 or int8 columns, plain float copies for float32 and bfloat16
// weights. Each engine's sums then go through one emission (emit_tile), so both scale and round alike.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstring>

#include "forediff/infer/kernels.hpp"
#include "forediff/kernels/avx512_panel_kernel.hpp"

namespace forediff {
namespace infer {

// Depth values per tile row of a panel (the depth of one chunk): float32 16, bfloat16 32, int8 64.
inline int64_t panel_chunk_depth(const PackedWeights& w) {
  return int8_columns(w.type) ? kAmxInt8Depth : w.type == WeightType::kFloat32 ? kPanelF32Depth : kAmxDepth;
}
inline int64_t panel_depth_chunks(const PackedWeights& w) {
  return round_up(w.depth, panel_chunk_depth(w)) / panel_chunk_depth(w);
}

// Staged columns: tiles of 16 columns (an even number of tiles where there are several, for the AMX
// two-tile kernel; the padding columns are never read back), each column's values (int8, bfloat16 or
// float) in depth chunks at a stride of its chunks plus one, so a tile's 16 columns do not all fall
// into one L1 set; for int8, the column scales after the columns, and for int8-vnni each column's sum
// of int8 values after those.
constexpr int64_t kStagedTileColumns = 16;
inline int64_t staged_value_bytes(const PackedWeights& w) {
  return int8_columns(w.type) ? 1 : bf16_columns(w.type) ? 2 : 4;
}
inline int64_t staged_chunk_bytes(const PackedWeights& w) {
  return panel_chunk_depth(w) * staged_value_bytes(w);
}
inline int64_t staged_column_stride_bytes(const PackedWeights& w) {
  return (panel_depth_chunks(w) + 1) * staged_chunk_bytes(w);
}
inline int64_t staged_column_tiles(int64_t ncols) {
  const int64_t tiles = (ncols + kStagedTileColumns - 1) / kStagedTileColumns;
  return tiles > 1 ? round_up(tiles, 2) : tiles;
}
inline int64_t staged_columns_bytes(const GemmTask& t) {
  return staged_column_tiles(static_cast<int64_t>(t.in.size())) * kStagedTileColumns *
         staged_column_stride_bytes(*t.w);
}
inline int64_t staged_scales_bytes(const GemmTask& t) {
  return int8_columns(t.w->type) ? round_up(static_cast<int64_t>(t.in.size()) * 4, 64) : 0;
}
// Bytes of the staging buffer a task on weights in panels needs (GemmTask::staged), a multiple of 64.
inline int64_t staging_bytes(const GemmTask& t) {
  const int64_t sums =
      t.w->type == WeightType::kInt8Vnni ? round_up(static_cast<int64_t>(t.in.size()) * 4, 64) : 0;
  return staged_columns_bytes(t) + staged_scales_bytes(t) + sums;
}
inline float* staged_column_scales(const GemmTask& t) {
  return reinterpret_cast<float*>(t.staged + staged_columns_bytes(t));
}
inline int32_t* staged_column_sums(const GemmTask& t) {
  return reinterpret_cast<int32_t*>(t.staged + staged_columns_bytes(t) + staged_scales_bytes(t));
}

// Thread tid's share of staging: every column's depth chunks [k0, k1), quantised to int8 (each thread
// finds the column's scale itself, thread 0 stores it, and for int8-vnni the sum of the column's int8
// values), rounded to bfloat16 or copied, zeros in the depth padding. Each share is whole 64-byte
// lines, so threads never write the same line. All shares must be staged (a barrier) before any thread
// runs staged_gemm_rows on the task.
inline void stage_columns(const GemmTask& t, int tid, int nthreads) {
  const PackedWeights& w = *t.w;
  const int64_t depth = w.depth, chunks = panel_depth_chunks(w), stride = staged_column_stride_bytes(w);
  const int64_t per_chunk = panel_chunk_depth(w);
  const int64_t j0 = chunks * tid / nthreads * per_chunk, j1 = chunks * (tid + 1) / nthreads * per_chunk;
  const int64_t used = std::min(j1, depth);
  const bool sums = w.type == WeightType::kInt8Vnni && tid == 0;
  for (size_t c = 0; c < t.in.size(); ++c) {
    unsigned char* column = t.staged + static_cast<int64_t>(c) * stride;
    const float* src = t.in[c];
    if (int8_columns(w.type)) {
      const float scale = int8_scale(src, depth), inv = int8_inverse_scale(scale);
      if (tid == 0) staged_column_scales(t)[c] = scale;
      if (sums) staged_column_sums(t)[c] = int8_sum(src, depth, inv);
      int8_t* dst = reinterpret_cast<int8_t*>(column);
      if (used > j0) quantize_int8_n(src + j0, used - j0, inv, dst + j0);
      for (int64_t j = std::max(j0, depth); j < j1; ++j) dst[j] = 0;
    } else if (bf16_columns(w.type)) {
      uint16_t* dst = reinterpret_cast<uint16_t*>(column);
      for (int64_t j = j0; j < used; ++j) dst[j] = float_to_bf16(src[j]);
      for (int64_t j = std::max(j0, depth); j < j1; ++j) dst[j] = 0;
    } else {
      float* dst = reinterpret_cast<float*>(column);
      if (used > j0) std::memcpy(dst + j0, src + j0, static_cast<size_t>(used - j0) * sizeof(float));
      for (int64_t j = std::max(j0, depth); j < j1; ++j) dst[j] = 0.0f;
    }
  }
}

namespace panel_detail {

// Weight tiles are kTileBytes (the micro-kernel's tile), a panel `chunks` of them.
constexpr int64_t kTileBytes = kernels::kPanelTileBytes;

// One result tile of a GEMM on weights in panels (columns [c0, c0 + ncols), ncols <= 16, x rows
// [r0, r0 + 16) clipped to the task's rows; value (column m, row n) at tile[16 m + n], float sums or, for
// int8 columns, int32 sums) into the task's outputs, plus the bias, ReLU'd where the task says; int8
// sums scaled by their column's and row's scales.
template <bool kInt8>
inline void emit_tile(const GemmTask& t, const float* tile, int64_t c0, int64_t ncols, int64_t r0) {
  const int64_t nrows = std::min<int64_t>(kAmxRows, t.w->rows - r0);
  const float* bias = t.w->bias.data() + r0;
  for (int64_t m = 0; m < ncols; ++m) {
    float* o = t.out[static_cast<size_t>(c0 + m)] + r0;
    if constexpr (kInt8) {
      int32_t sums[kAmxRows];
      std::memcpy(sums, tile + m * kAmxRows, sizeof(sums));
      const float col_scale = staged_column_scales(t)[c0 + m];
      const float* row_scale = t.w->row_scale.data() + r0;
      for (int64_t n = 0; n < nrows; ++n) {
        const float v = static_cast<float>(sums[n]) * col_scale * row_scale[n] + bias[n];
        o[n] = t.relu ? std::max(v, 0.0f) : v;
      }
    } else {
      const float* v = tile + m * kAmxRows;
      for (int64_t n = 0; n < nrows; ++n) o[n] = t.relu ? std::max(v[n] + bias[n], 0.0f) : v[n] + bias[n];
    }
  }
}

}  // namespace panel_detail
}  // namespace infer
}  // namespace forediff
