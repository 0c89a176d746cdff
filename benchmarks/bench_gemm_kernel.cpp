// The FMA GEMM kernel (infer/kernels.hpp, gemm_rows) on one thread with its operands resident in L1 or in
// L2, against the machine's register-only multiply-add rate (machine_probes.hpp): how far the kernel
// itself is from the compute bound, and what fetching the weight rows and columns from L2 costs it. The
// batched plans' FMA GEMMs (batch 8: 32 to 128 columns of depth up to 10240) run from L2 like the "l2"
// cases. Shape: 12 weight rows (the f32 and bf16 compact blocks divide it) against 6 columns, the compact
// shape's width. Counters: GFLOPs, fma_peak_ratio (GFLOPs / the one-thread FMA probe), KiB (operand bytes).
#include <benchmark/benchmark.h>

#include <chrono>
#include <cstdio>
#include <string>
#include <utility>
#include <vector>

#include "forediff/infer/kernels.hpp"
#include "machine_probes.hpp"

namespace {

using forediff::infer::GemmTask;
using forediff::infer::PackedWeights;
using forediff::infer::WeightType;

constexpr int64_t kRows = 12, kCols = 6;
double g_fma_peak_1 = 0;  // FLOP / s, one thread

void run(benchmark::State& state, WeightType type, int64_t depth) {
  PackedWeights w;
  w.pack(kRows, depth, type,
         [](int64_t r, int64_t j) { return 1e-3f * static_cast<float>((r * 7 + j) % 13); });
  std::vector<float> in(static_cast<size_t>(kCols * depth), 0.5f), out(static_cast<size_t>(kCols * kRows));
  GemmTask t;
  t.w = &w;
  for (int64_t c = 0; c < kCols; ++c) {
    t.in.push_back(in.data() + c * depth);
    t.out.push_back(out.data() + c * kRows);
  }
  forediff::infer::gemm_rows(t, 0, kRows);  // warm the caches
  double seconds = 0;
  int64_t iters = 0;
  for (auto _ : state) {
    const auto t0 = std::chrono::steady_clock::now();
    forediff::infer::gemm_rows(t, 0, kRows);
    benchmark::ClobberMemory();
    seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    ++iters;
  }
  const double flops = 2.0 * kRows * kCols * static_cast<double>(depth) * static_cast<double>(iters);
  state.counters["GFLOPs"] = flops / seconds * 1e-9;
  state.counters["fma_peak_ratio"] = flops / seconds / g_fma_peak_1;
  state.counters["KiB"] = static_cast<double>(w.bytes() + in.size() * sizeof(float)) / 1024.0;
}

}  // namespace

int main(int argc, char** argv) {
  benchmark::Initialize(&argc, argv);
  g_fma_peak_1 = forediff_bench::probe_fma_peak(1);
  std::printf("FMA probe (register-only %s multiply-adds, best pass): %.0f GFLOP/s with 1 thread\n",
              forediff::infer::kernel_isa(), g_fma_peak_1 * 1e-9);
  // depth 512: 36 KiB of f32 operands (L1 is 32-48 KiB on current x86 cores); 8192: 576 KiB (L2).
  for (WeightType type : {WeightType::kFloat32, WeightType::kBFloat16})
    for (const auto& [level, depth] : {std::pair<const char*, int64_t>{"l1", 512}, {"l2", 8192}}) {
      const std::string name =
          std::string("gemm_rows/") + forediff::infer::weight_type_name(type) + "/" + level;
      benchmark::RegisterBenchmark(name.c_str(), [=](benchmark::State& s) { run(s, type, depth); })
          ->UseRealTime()
          ->MinTime(0.5);
    }
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
