// Training-step throughput: one step = compute_loss + backward + AdamW on a fixed batch.
// - BM_TrainStep: a small ForeDiffusion policy (DiffusionPolicy<float>, policy "foresight", down_dims
//   64/128/256, horizon 16, n_obs_steps 2, 512 xyz points, state 9, action 4, default encoder; the encoder
//   on 3 frames, foresight predictor, U-Net, both losses), batch 128.
// - BM_ImageTrainStep: the full-size image Diffusion Policy (robomimic's encoder on 2 frames of 84 x 84
//   cropped to 76, U-Net 512/1024/2048, epsilon loss; tests/reference/gen_image_policy.py's full_config),
//   batch 64, the issue's training comparison.
// Arguments: threads (1, 2). Counter samples_per_s (items per wall-clock second); the PyTorch twins are
// benchmarks/bench_train_step_torch.py (--model foresight | image), the side-by-side driver
// benchmarks/compare_training_step.py. Run with --benchmark_repetitions=N for medians.
#include <benchmark/benchmark.h>

#include <memory>
#include <nlohmann/json.hpp>

#include "forediff/forediff.hpp"
#include "forediff/optim/optimizer.hpp"

namespace {

using forediff::AdamW;
using forediff::DiffusionPolicy;
using forediff::Generator;
using forediff::PolicyBatch;
using forediff::PolicyConfig;
using forediff::Tensor;

constexpr int64_t kBatch = 128, kPoints = 512, kImageBatch = 64;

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

// Times train_step on `s` (batch `batch`) with the benchmark's thread count, after one untimed step.
void time_train_steps(benchmark::State& state, Setup& s, int64_t batch) {
  forediff::ThreadCountGuard threads(static_cast<int>(state.range(0)));
  train_step(s);  // warm-up: first-touch allocations
  for (auto _ : state) benchmark::DoNotOptimize(train_step(s));
  state.SetItemsProcessed(state.iterations() * batch);
  state.counters["samples_per_s"] =
      benchmark::Counter(static_cast<double>(batch), benchmark::Counter::kIsIterationInvariantRate);
  state.counters["threads"] = static_cast<double>(state.range(0));
}

void BM_TrainStep(benchmark::State& state) { time_train_steps(state, setup(), kBatch); }

BENCHMARK(BM_TrainStep)->ArgName("threads")->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond)->UseRealTime();

// The PyTorch twin's full_config (gen_image_policy.py), so both sides train the same network.
PolicyConfig full_image_policy_config() {
  return PolicyConfig::from_json(nlohmann::json::parse(R"({
    "policy": "image", "horizon": 16, "n_obs_steps": 2, "n_action_steps": 8, "action_dim": 4, "state_dim": 9,
    "down_dims": [512, 1024, 2048], "kernel_size": 5, "n_groups": 8, "diffusion_step_embed_dim": 128,
    "num_inference_steps": 8,
    "noise_scheduler": {"type": "ddim", "num_train_timesteps": 100, "prediction_type": "epsilon",
                        "clip_sample": true, "set_alpha_to_one": true},
    "image": {"keys": ["image"], "shape": [3, 84, 84], "crop_shape": [76, 76], "encoder": "robomimic",
              "num_kp": 32, "feature_dim": 64}})"));
}

Setup& image_setup() {
  static Setup s = [] {
    Setup m;
    const PolicyConfig cfg = full_image_policy_config();
    Generator gen(1);
    m.policy = std::make_unique<DiffusionPolicy<float>>(cfg, gen);
    m.policy->normalizer().fit("action", Tensor<float>::rand({1024, cfg.action_dim}, gen, -1.0f, 1.0f));
    m.policy->normalizer().fit("agent_pos", Tensor<float>::randn({1024, cfg.state_dim}, gen));
    m.policy->train();
    m.optim = std::make_unique<AdamW<float>>(m.policy->named_parameters());
    const int64_t frames = cfg.observation_frames_for_training();
    Tensor<float> image({kImageBatch, frames, 3, 84, 84});
    for (int64_t i = 0; i < image.numel(); ++i) image.data()[i] = static_cast<float>(gen.randint(0, 256));
    m.batch.obs.images["image"] = image;
    m.batch.obs.agent_pos = Tensor<float>::randn({kImageBatch, frames, cfg.state_dim}, gen);
    m.batch.action = Tensor<float>::rand({kImageBatch, cfg.horizon, cfg.action_dim}, gen, -1.0f, 1.0f);
    return m;
  }();
  return s;
}

void BM_ImageTrainStep(benchmark::State& state) { time_train_steps(state, image_setup(), kImageBatch); }

BENCHMARK(BM_ImageTrainStep)
    ->ArgName("threads")
    ->Arg(1)
    ->Arg(2)
    ->Iterations(2)
    ->Unit(benchmark::kMillisecond)
    ->UseRealTime();

}  // namespace

BENCHMARK_MAIN();
