// The AMX paths of the plan's GEMM (WeightType::kBFloat16Amx, kInt8Amx). Intel's tile unit (Sapphire
// Rapids and later) multiplies a 16 x 64-byte tile by a 64-byte x 16 one into a 16 x 16 tile of 32-bit
// sums in one instruction (tdpbf16ps: bfloat16 pairs into float; tdpbssd: int8 fours into int32), so at
// batch 1 a GEMM costs only the stream of its weights at every horizon, where the FMA kernels spend 8 or
// 16 FMAs on each bf16 weight at horizons 8 and 16 and fall behind the memory (docs/performance.md). The
// tile product takes the same type on both sides: the activation columns are rounded to bfloat16, or
// quantised to int8 with one scale per column, once per GEMM (stage_columns); that makes each a
// numeric mode of its own. bf16 products are exact and summed in float; int8 sums are exact int32.
//
// Operands: C[m][n] += sum_k A[m][k] B[k][n], A = the staged columns (row m of A = GEMM column m, 64
// bytes of depth values), B = a weight tile in the layout of amx_storage_index / amx_int8_storage_index;
// row m of C is then 16 consecutive outputs of column m. Both layouts make a tile 1 KiB and a depth chunk
// 64 bytes, so one kernel serves both. The sum of one (row, column) depends on that row and column only,
// so any split of the panels over threads gives bitwise the same results.
//
// Compiled on x86-64 Linux with GCC or Clang: the tile instructions are written as inline assembly, so no
// -mamx flags are needed and builds for other x86 CPUs carry the path too; it runs only where
// amx_available() says so.
#pragma once

#include <cstdint>

#include "forediff/infer/kernels.hpp"
#include "forediff/infer/panels.hpp"

#if defined(__x86_64__) && defined(__linux__) && (defined(__GNUC__) || defined(__clang__))
#define FOREDIFF_AMX_COMPILED 1
#include <cpuid.h>
#include <sys/syscall.h>
#include <unistd.h>
#endif

namespace forediff {
namespace infer {

// Whether this process can run a type's tiles: the CPU has AMX-TILE and AMX-BF16 (kBFloat16Amx) or
// AMX-INT8 (kInt8Amx) (CPUID leaf 7), the OS saves tile state (XCR0 bits 17-18), and Linux granted the
// process the tile data permission (arch_prctl ARCH_REQ_XCOMP_PERM, Linux 5.16 or later). Asked once;
// the permission is process-wide. False for the FMA types.
inline bool amx_supports(WeightType type) {
#if defined(FOREDIFF_AMX_COMPILED)
  struct Support {
    bool bf16 = false, int8 = false;
  };
  static const Support support = [] {
    Support s;
    unsigned a = 0, b = 0, c = 0, d = 0;
    if (!__get_cpuid(1, &a, &b, &c, &d) || !(c & (1u << 27))) return s;           // OSXSAVE: xgetbv works
    if (!__get_cpuid_count(7, 0, &a, &b, &c, &d) || !(d & (1u << 24))) return s;  // AMX-TILE
    const bool bf16 = d & (1u << 22), int8 = d & (1u << 25);
    uint32_t xcr0_lo = 0, xcr0_hi = 0;
    __asm__ volatile("xgetbv" : "=a"(xcr0_lo), "=d"(xcr0_hi) : "c"(0));
    if ((xcr0_lo & (3u << 17)) != (3u << 17)) return s;  // XTILECFG, XTILEDATA
    constexpr long kArchReqXcompPerm = 0x1023, kXfeatureXtiledata = 18;
    if (syscall(SYS_arch_prctl, kArchReqXcompPerm, kXfeatureXtiledata) != 0) return s;
    s.bf16 = bf16, s.int8 = int8;
    return s;
  }();
  return type == WeightType::kBFloat16Amx ? support.bf16 : type == WeightType::kInt8Amx && support.int8;
#else
  (void)type;
  return false;
#endif
}
// AMX-BF16 tiles (the kBFloat16Amx mode).
inline bool amx_available() { return amx_supports(WeightType::kBFloat16Amx); }

#if defined(FOREDIFF_AMX_COMPILED)
namespace amx_detail {

// Tile registers by number; "memory" on loads and stores orders them against the plain stores and loads
// of the staging and result buffers around them.
#define FOREDIFF_TILE_LOAD(tmm, base, stride_bytes)                                         \
  __asm__ volatile("tileloadd (%0,%1,1), %%tmm" #tmm ::"r"(static_cast<const void*>(base)), \
                   "r"(static_cast<long>(stride_bytes))                                     \
                   : "memory")
#define FOREDIFF_TILE_STORE(tmm, base, stride_bytes)                                      \
  __asm__ volatile("tilestored %%tmm" #tmm ", (%0,%1,1)" ::"r"(static_cast<void*>(base)), \
                   "r"(static_cast<long>(stride_bytes))                                   \
                   : "memory")
#define FOREDIFF_TILE_ZERO(tmm) __asm__ volatile("tilezero %%tmm" #tmm ::)
// C += A B: the instructions take B, A, C in AT&T order.
#define FOREDIFF_TILE_DP_BF16(c, a, b) __asm__ volatile("tdpbf16ps %%tmm" #b ", %%tmm" #a ", %%tmm" #c ::)
#define FOREDIFF_TILE_DP_INT8(c, a, b) __asm__ volatile("tdpbssd %%tmm" #b ", %%tmm" #a ", %%tmm" #c ::)
#define FOREDIFF_TILE_DP(c, a, b)     \
  do {                                \
    if constexpr (kInt8)              \
      FOREDIFF_TILE_DP_INT8(c, a, b); \
    else                              \
      FOREDIFF_TILE_DP_BF16(c, a, b); \
  } while (0)

// Palette 1: tmm0-3 results and tmm4 columns with `rows` rows (the column count of a one-tile GEMM, 16
// otherwise), tmm5-7 16 rows (weights, or the second column tile); every row 64 bytes.
struct alignas(64) TileConfig {
  uint8_t palette = 1, start_row = 0;
  uint8_t reserved[14] = {};
  uint16_t colsb[16] = {};
  uint8_t rows[16] = {};
};
inline void configure_tiles(int rows) {
  TileConfig cfg;
  for (int t = 0; t < 8; ++t) {
    cfg.colsb[t] = 64;
    cfg.rows[t] = static_cast<uint8_t>(t < 5 ? rows : 16);
  }
  __asm__ volatile("ldtilecfg %0" ::"m"(cfg));
}
inline void release_tiles() { __asm__ volatile("tilerelease" ::); }

// Each panel's weights are one sequential stream; every chunk step also prefetches the tile
// kAmxPrefetchBytes ahead in it, all 16 lines (the hardware prefetcher alone keeps too few requests in
// flight for the long horizon-4 weight streams; other distances were no better, docs/perf-log.md).
constexpr uintptr_t kAmxPrefetchBytes = 2048;
inline void prefetch_tile_ahead(const unsigned char* tile) {
  for (uintptr_t line = 0; line < 16; ++line) detail::prefetch<3>(tile, kAmxPrefetchBytes + 64 * line);
}

// Reads one byte of each of a weight tile's 16 lines just before the tile load. With the prefetches
// alone the tile loads streamed the weights more slowly than the f32 kernel, while plain loads of the
// same lines streamed like f32; these plain loads ahead of each tile load bring the tile kernel to the
// f32 kernel's streaming rate (docs/performance.md, "AMX tiles"). A volatile byte load is an
// ordinary load on every x86-64 build, so no vector ISA is needed.
inline void touch_tile(const unsigned char* tile) {
  for (int line = 0; line < 16; ++line)
    (void)*reinterpret_cast<const volatile unsigned char*>(tile + 64 * line);
}

using panel_detail::kTileBytes;
constexpr int64_t kAmxChunkBytes = 64;  // the columns advance one 64-byte tile row per depth chunk

// NP (1-4) weight panels against one column tile: C[p] in tmm p, columns in tmm4, weights rotating
// through tmm5-7. Results to out[p] (16 x 16 32-bit sums each, row = column).
template <bool kInt8, int NP>
inline void panels_one_tile(const unsigned char* w, int64_t chunks, const unsigned char* cols,
                            int64_t col_stride_bytes, float (*out)[kStagedTileColumns * kAmxRows]) {
  static_assert(NP >= 1 && NP <= 4, "one-tile kernel: 1 to 4 panels");
  const int64_t panel = chunks * kTileBytes;
  FOREDIFF_TILE_ZERO(0);
  if constexpr (NP > 1) FOREDIFF_TILE_ZERO(1);
  if constexpr (NP > 2) FOREDIFF_TILE_ZERO(2);
  if constexpr (NP > 3) FOREDIFF_TILE_ZERO(3);
  for (int64_t k = 0; k < chunks; ++k) {
    const unsigned char* wk = w + k * kTileBytes;
    for (int p = 0; p < NP; ++p) prefetch_tile_ahead(wk + p * panel);
    FOREDIFF_TILE_LOAD(4, cols + k * kAmxChunkBytes, col_stride_bytes);
    touch_tile(wk);
    FOREDIFF_TILE_LOAD(5, wk, 64);
    FOREDIFF_TILE_DP(0, 4, 5);
    if constexpr (NP > 1) {
      touch_tile(wk + panel);
      FOREDIFF_TILE_LOAD(6, wk + panel, 64);
      FOREDIFF_TILE_DP(1, 4, 6);
    }
    if constexpr (NP > 2) {
      touch_tile(wk + 2 * panel);
      FOREDIFF_TILE_LOAD(7, wk + 2 * panel, 64);
      FOREDIFF_TILE_DP(2, 4, 7);
    }
    if constexpr (NP > 3) {
      touch_tile(wk + 3 * panel);
      FOREDIFF_TILE_LOAD(5, wk + 3 * panel, 64);
      FOREDIFF_TILE_DP(3, 4, 5);
    }
  }
  FOREDIFF_TILE_STORE(0, out[0], 64);
  if constexpr (NP > 1) FOREDIFF_TILE_STORE(1, out[1], 64);
  if constexpr (NP > 2) FOREDIFF_TILE_STORE(2, out[2], 64);
  if constexpr (NP > 3) FOREDIFF_TILE_STORE(3, out[3], 64);
}

// NP (1-2) weight panels against two column tiles: C[tile][p] in tmm 2 tile + p, columns in tmm4-5,
// weights in tmm6-7. Results to out[2 tile + p].
template <bool kInt8, int NP>
inline void panels_two_tiles(const unsigned char* w, int64_t chunks, const unsigned char* cols,
                             int64_t col_stride_bytes, int64_t tile_stride,
                             float (*out)[kStagedTileColumns * kAmxRows]) {
  static_assert(NP >= 1 && NP <= 2, "two-tile kernel: 1 or 2 panels");
  const int64_t panel = chunks * kTileBytes;
  FOREDIFF_TILE_ZERO(0);
  FOREDIFF_TILE_ZERO(2);
  if constexpr (NP > 1) {
    FOREDIFF_TILE_ZERO(1);
    FOREDIFF_TILE_ZERO(3);
  }
  for (int64_t k = 0; k < chunks; ++k) {
    const unsigned char* wk = w + k * kTileBytes;
    for (int p = 0; p < NP; ++p) prefetch_tile_ahead(wk + p * panel);
    FOREDIFF_TILE_LOAD(4, cols + k * kAmxChunkBytes, col_stride_bytes);
    FOREDIFF_TILE_LOAD(5, cols + tile_stride + k * kAmxChunkBytes, col_stride_bytes);
    touch_tile(wk);
    FOREDIFF_TILE_LOAD(6, wk, 64);
    FOREDIFF_TILE_DP(0, 4, 6);
    FOREDIFF_TILE_DP(2, 5, 6);
    if constexpr (NP > 1) {
      touch_tile(wk + panel);
      FOREDIFF_TILE_LOAD(7, wk + panel, 64);
      FOREDIFF_TILE_DP(1, 4, 7);
      FOREDIFF_TILE_DP(3, 5, 7);
    }
  }
  FOREDIFF_TILE_STORE(0, out[0], 64);
  FOREDIFF_TILE_STORE(2, out[2], 64);
  if constexpr (NP > 1) {
    FOREDIFF_TILE_STORE(1, out[1], 64);
    FOREDIFF_TILE_STORE(3, out[3], 64);
  }
}

#undef FOREDIFF_TILE_LOAD
#undef FOREDIFF_TILE_STORE
#undef FOREDIFF_TILE_ZERO
#undef FOREDIFF_TILE_DP
#undef FOREDIFF_TILE_DP_BF16
#undef FOREDIFF_TILE_DP_INT8

// Rows [r0, r1) (panel-aligned r0) of a task whose columns are staged, on one tile type.
template <bool kInt8>
inline void gemm_panels(const GemmTask& t, const unsigned char* w, int64_t r0, int64_t r1) {
  const int64_t ncols = static_cast<int64_t>(t.in.size()), tiles = staged_column_tiles(ncols);
  const int64_t chunks = panel_depth_chunks(*t.w), col_stride = staged_column_stride_bytes(*t.w);
  const int64_t tile_stride = kStagedTileColumns * col_stride, panel = chunks * kTileBytes;
  const unsigned char* cols = t.staged;
  const int64_t p0 = r0 / kAmxRows, p1 = (r1 + kAmxRows - 1) / kAmxRows;
  alignas(64) float result[4][kStagedTileColumns * kAmxRows];
  configure_tiles(tiles == 1 ? static_cast<int>(ncols) : kStagedTileColumns);
  if (tiles == 1) {
    for (int64_t p = p0; p < p1; p += 4) {
      const unsigned char* wp = w + p * panel;
      const int64_t np = std::min<int64_t>(4, p1 - p);
      switch (np) {
        case 4:
          panels_one_tile<kInt8, 4>(wp, chunks, cols, col_stride, result);
          break;
        case 3:
          panels_one_tile<kInt8, 3>(wp, chunks, cols, col_stride, result);
          break;
        case 2:
          panels_one_tile<kInt8, 2>(wp, chunks, cols, col_stride, result);
          break;
        default:
          panels_one_tile<kInt8, 1>(wp, chunks, cols, col_stride, result);
          break;
      }
      for (int64_t i = 0; i < np; ++i) panel_detail::emit_tile<kInt8>(t, result[i], 0, ncols, (p + i) * kAmxRows);
    }
  } else {
    for (int64_t p = p0; p < p1; p += 2) {
      const unsigned char* wp = w + p * panel;
      const int64_t np = std::min<int64_t>(2, p1 - p);
      for (int64_t ct = 0; ct < tiles; ct += 2) {
        const unsigned char* c = cols + ct * tile_stride;
        if (np == 2)
          panels_two_tiles<kInt8, 2>(wp, chunks, c, col_stride, tile_stride, result);
        else
          panels_two_tiles<kInt8, 1>(wp, chunks, c, col_stride, tile_stride, result);
        for (int64_t tile = 0; tile < 2; ++tile)
          for (int64_t i = 0; i < np; ++i)
            if (const int64_t c0 = (ct + tile) * kStagedTileColumns; c0 < ncols)
              panel_detail::emit_tile<kInt8>(t, result[2 * tile + i], c0,
                                             std::min(kStagedTileColumns, ncols - c0), (p + i) * kAmxRows);
      }
    }
  }
  release_tiles();
}

}  // namespace amx_detail
#endif

// Rows [r0, r1) of an AMX task (runs_on_amx; r0 a multiple of kAmxRows, as split_rows gives), its
// columns staged. Configures the calling thread's tiles and releases them on return. Without
// amx_supports(type) it is an error (a tile instruction there would be an illegal-instruction signal).
inline void amx_gemm_rows(const GemmTask& t, int64_t r0, int64_t r1) {
  if (r0 >= r1) return;
  FOREDIFF_CHECK(
      runs_on_amx(t.w->type) && t.staged && r0 % kAmxRows == 0,
      "amx_gemm_rows: needs bf16-amx or int8-amx weights, staged columns and a panel-aligned first row");
  FOREDIFF_CHECK(amx_supports(t.w->type), "amx_gemm_rows: this machine runs no ", weight_type_name(t.w->type),
                 " tiles");
#if defined(FOREDIFF_AMX_COMPILED)
  if (t.w->type == WeightType::kInt8Amx)
    amx_detail::gemm_panels<true>(t, reinterpret_cast<const unsigned char*>(t.w->i8.data()), r0, r1);
  else
    amx_detail::gemm_panels<false>(t, reinterpret_cast<const unsigned char*>(t.w->b16.data()), r0, r1);
#endif
}

}  // namespace infer
}  // namespace forediff
