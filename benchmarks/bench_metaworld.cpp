// MetaWorld throughput: environment steps per second (state only, the scripted expert acting) and
// rendered DP3 point-cloud frames per second (128x128 corner2 depth, crop, FPS to 512), for a batch of
// environments on 1 and 2 threads. Needs forediff::metaworld and MetaWorld's assets folder
// ($FOREDIFF_METAWORLD_ASSETS, else the folder configured as -DFOREDIFF_METAWORLD_ASSETS).
#include <benchmark/benchmark.h>

#include <cstdlib>
#include <string>

#ifdef FOREDIFF_HAVE_METAWORLD
#include "forediff/envs/metaworld/metaworld_env.hpp"

namespace mw = forediff::metaworld;

namespace {
std::string assets() {
  const char* e = std::getenv("FOREDIFF_METAWORLD_ASSETS");
  return e && *e ? e : std::string(FOREDIFF_CONFIGURED_METAWORLD_ASSETS);
}

// range(0): threads; the batch has 2 environments so both thread counts do the same work.
void run(benchmark::State& state, int64_t points) {
  const int threads = static_cast<int>(state.range(0));
  forediff::ThreadCountGuard guard(threads);
  mw::MetaWorldEnvOptions opt;
  opt.assets_dir = assets();
  opt.num_points = points;
  try {
    mw::MetaWorldBatch batch("push", 2, opt);
    std::vector<uint64_t> seeds = {1, 2};
    batch.reset(seeds);
    int64_t t = 0, frames = 0;
    for (auto _ : state) {
      if (t == 200) {
        state.PauseTiming();
        batch.reset(seeds);
        t = 0;
        state.ResumeTiming();
      }
      benchmark::DoNotOptimize(batch.step(batch.expert_actions()));
      ++t;
      frames += batch.size();
    }
    state.counters[points ? "frames/s" : "steps/s"] = benchmark::Counter(static_cast<double>(frames), benchmark::Counter::kIsRate);
  } catch (const std::exception& e) {
    state.SkipWithError(e.what());
  }
}
}  // namespace

static void BM_MetaWorldSteps(benchmark::State& s) { run(s, 0); }
static void BM_MetaWorldCloudFrames(benchmark::State& s) { run(s, 512); }
BENCHMARK(BM_MetaWorldSteps)->Arg(1)->Arg(2)->UseRealTime()->Unit(benchmark::kMillisecond);
BENCHMARK(BM_MetaWorldCloudFrames)->Arg(1)->Arg(2)->UseRealTime()->Unit(benchmark::kMillisecond);

#else
static void BM_MetaWorldUnavailable(benchmark::State& s) {
  for (auto _ : s) {
  }
  s.SkipWithError("forediff was configured without MuJoCo/EGL (forediff::metaworld not built)");
}
BENCHMARK(BM_MetaWorldUnavailable);
#endif

BENCHMARK_MAIN();
