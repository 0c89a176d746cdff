// Training-step throughput of a small ForeDiffusion policy (DiffusionPolicy<float>, policy "foresight",
// down_dims 64/128/256, horizon 16, n_obs_steps 2, 512 xyz points, state 9, action 4, default encoder):
// one step = compute_loss (encoder of 3 frames, foresight predictor, U-Net, both losses) + backward +
// AdamW, on a fixed batch of 128 windows. Arguments: threads (1, 2). Counter samples_per_s (items per
// wall-clock second); the PyTorch twin is benchmarks/bench_train_step_torch.py, the side-by-side driver
// benchmarks/compare_training_step.py. Run with --benchmark_repetitions=N for medians.
#include <benchmark/benchmark.h>

#include <memory>

#include "forediff/forediff.hpp"
#include "forediff/optim/optimizer.hpp"

namespace {

using forediff::AdamW;
using forediff::DiffusionPolicy;
using forediff::Generator;
using forediff::PolicyBatch;
using forediff::PolicyConfig;
using forediff::Tensor;

constexpr int64_t kBatch = 128, kPoints = 512;

struct Setup {
  std::unique_ptr<DiffusionPolicy<float>> policy;
  std::unique_ptr<AdamW<float>> optim;
  PolicyBatch<float> batch;
  Generator gen{7};
};

Setup& setup() {
  static Setup s = [] {
    Setup m;
    PolicyConfig cfg;
    cfg.policy = forediff::PolicyKind::kForeDiffusion;
    cfg.down_dims = {64, 128, 256};
    cfg.validate();
    Generator gen(1);
    m.policy = std::make_unique<DiffusionPolicy<float>>(cfg, gen);
    m.policy->normalizer().fit("action", Tensor<float>::rand({1024, cfg.action_dim}, gen, -1.0f, 1.0f));
    m.policy->normalizer().fit("agent_pos", Tensor<float>::randn({1024, cfg.state_dim}, gen));
    m.policy->normalizer().fit("point_cloud", Tensor<float>::rand({4096, 3}, gen, -0.5f, 0.5f));
    m.policy->train();
    m.optim = std::make_unique<AdamW<float>>(m.policy->named_parameters());
    const int64_t frames = cfg.observation_frames_for_training();
    m.batch.obs.point_cloud = Tensor<float>::rand({kBatch, frames, kPoints, 3}, gen, -0.5f, 0.5f);
    m.batch.obs.agent_pos = Tensor<float>::randn({kBatch, frames, cfg.state_dim}, gen);
    m.batch.action = Tensor<float>::rand({kBatch, cfg.horizon, cfg.action_dim}, gen, -1.0f, 1.0f);
    return m;
  }();
  return s;
}

float train_step(Setup& s) {
  s.optim->zero_grad();
  forediff::LossOptions<float> lo;
  lo.generator = &s.gen;
  auto terms = s.policy->compute_loss(s.batch, lo);
  terms.loss.backward();
  s.optim->step();
  return terms.diffusion_loss;
}

void BM_TrainStep(benchmark::State& state) {
  forediff::ThreadCountGuard threads(static_cast<int>(state.range(0)));
  Setup& s = setup();
  train_step(s);  // warm-up: first-touch allocations
  for (auto _ : state) benchmark::DoNotOptimize(train_step(s));
  state.SetItemsProcessed(state.iterations() * kBatch);
  state.counters["samples_per_s"] =
      benchmark::Counter(static_cast<double>(kBatch), benchmark::Counter::kIsIterationInvariantRate);
  state.counters["threads"] = static_cast<double>(state.range(0));
}

BENCHMARK(BM_TrainStep)->ArgName("threads")->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond)->UseRealTime();

}  // namespace

BENCHMARK_MAIN();
