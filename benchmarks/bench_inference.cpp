// Latency of the planned inference path (infer/plan.hpp): one U-Net evaluation and one full
// predict_action (encoder + 10 DDIM steps), full DP3 MetaWorld size and a small size, batch 1 and 8,
// 1 and 2 threads; and at the one-step lineage's horizon 4 (full size, batch 1), 10-step DP3
// ("full_h4") beside one-step FlowPolicy ("flow_h4"), so one run gives the one-step policy's cost
// against one U-Net evaluation and against its 10-step counterpart in every weight type this machine
// runs: float32 and bfloat16 weights, and bfloat16 weights and columns (bf16-amx on AMX tiles,
// bf16-avx512 on AVX512-BF16) and int8 weights and columns (int8-amx, int8-vnni). Before the timings two probes
// (machine_probes.hpp) measure the machine's limits: a bandwidth probe streams a 1 GiB buffer, an FMA probe
// runs register-only multiply-adds; every timing reports its ratio to the bandwidth floor of its weight
// bytes and, on the FMA kernels, the fraction of the FMA peak it reaches. Counters: ms, weight_GBps (weight
// bytes / time), GFLOPs, floor_ratio (time / (bytes / probe bandwidth)), fma_peak_ratio (GFLOPs / the
// probe's peak for the same thread count; f32 and bf16 only). Also: --zoo
// adds the ordinary Variable-path predict_action for comparison (slow at full size);
// --checkpoint=FILE times the "full" benchmarks on a policy checkpoint's weights instead of random ones
// (benchmarks/compare_pytorch_inference.py passes the checkpoint it times PyTorch on);
// --profile[=R] then times every U-Net phase of the full size at batch 1, 2 threads, each weight type
// alternated over R rounds (default 20), and prints the time by the GEMMs' column count (the horizon).
#include <benchmark/benchmark.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <map>
#include <memory>
#include <string>
#include <tuple>
#include <vector>

#include "forediff/forediff.hpp"
#include "forediff/infer/plan.hpp"
#include "machine_probes.hpp"

namespace {

using forediff::DiffusionPolicy;
using forediff::Generator;
using forediff::PolicyConfig;
using forediff::Tensor;
using forediff::infer::InferencePlan;
using forediff::infer::PlanOptions;
using forediff::infer::FmaKernels;
using forediff::infer::WeightType;

constexpr int64_t kPoints = 512;
double g_bandwidth = 0;      // bytes / s, from the probe
std::map<int, double> g_fma_peak;  // FLOP / s of the FMA probe, by thread count
std::string g_checkpoint;    // --checkpoint: the "full" model's weights (else random at DP3 MetaWorld size)

// The benchmarked models: "small" and "full" (DP3 MetaWorld: down_dims 512/1024/2048, horizon 16, 10
// DDIM steps), and at horizon 4 "full_h4" (DP3, 10 DDIM steps) and "flow_h4" (FlowPolicy, one Euler step).
enum class ModelKind { kSmall, kFull, kFullH4, kFlowH4 };
const char* model_name(ModelKind k) {
  switch (k) {
    case ModelKind::kSmall: return "small";
    case ModelKind::kFull: return "full";
    case ModelKind::kFullH4: return "full_h4";
    case ModelKind::kFlowH4: return "flow_h4";
  }
  return "?";
}

PolicyConfig config_for(ModelKind k) {
  PolicyConfig c = PolicyConfig::defaults_for(k == ModelKind::kFlowH4 ? forediff::PolicyKind::kFlowPolicy
                                                                       : forediff::PolicyKind::kDp3);
  if (k == ModelKind::kSmall) c.down_dims = {64, 128, 256};
  if (k == ModelKind::kFullH4) c.horizon = 4, c.n_action_steps = 3;
  return c;
}

struct Model {
  std::shared_ptr<DiffusionPolicy<float>> policy;
  std::map<std::pair<int64_t, std::string>, std::unique_ptr<InferencePlan>> plans;  // (batch, mode name)
  std::map<int64_t, forediff::Observation<float>> obs;
  std::map<int64_t, Tensor<float>> noise;
};

Model& model(ModelKind kind) {
  static std::map<ModelKind, Model> models;
  Model& m = models[kind];
  if (!m.policy && kind == ModelKind::kFull && !g_checkpoint.empty()) {
    m.policy = forediff::load_policy_checkpoint<float>(g_checkpoint).policy;
  } else if (!m.policy) {
    const PolicyConfig cfg = config_for(kind);
    Generator gen(1);
    m.policy = std::make_shared<DiffusionPolicy<float>>(cfg, gen);  // random weights, no files
    m.policy->normalizer().fit("action", Tensor<float>::randn({64, cfg.action_dim}, gen));
    m.policy->normalizer().fit("agent_pos", Tensor<float>::randn({64, cfg.state_dim}, gen));
    m.policy->normalizer().fit("point_cloud", Tensor<float>::rand({1024, 3}, gen, -1.0f, 1.0f));
  }
  return m;
}

// The observations and initial noise of a batch size (made once, the same for every plan of the model).
void make_inputs(Model& m, int64_t batch) {
  if (m.noise.count(batch)) return;
  const PolicyConfig& cfg = m.policy->config();
  Generator gen(2 + static_cast<uint64_t>(batch));
  m.obs[batch].agent_pos = Tensor<float>::randn({batch, cfg.n_obs_steps, cfg.state_dim}, gen);
  m.obs[batch].point_cloud =
      Tensor<float>::rand({batch, cfg.n_obs_steps, kPoints, m.policy->point_cloud_channels()}, gen, -1.0f, 1.0f);
  m.noise[batch] = Tensor<float>::randn({batch, cfg.horizon, cfg.action_dim}, gen);
}

// A timed mode: a weight type on the kernels a plan picks for it (kAuto), or f32 / bf16 on the row
// kernels where the CPU's AVX-512 makes kAuto take the panel kernels ("f32-rows", "bf16-rows"), so one
// run times both kernel families.
struct Mode {
  WeightType weights = WeightType::kFloat32;
  FmaKernels kernels = FmaKernels::kAuto;
  std::string name;
};
std::vector<Mode> modes() {
  std::vector<Mode> all;
  for (WeightType t : forediff::infer::kAllWeightTypes)
    if (forediff::infer::weight_type_supported(t))
      all.push_back({t, FmaKernels::kAuto, forediff::infer::weight_type_name(t)});
  if (forediff::infer::avx512_features().foundation)
    for (WeightType t : {WeightType::kFloat32, WeightType::kBFloat16})
      all.push_back({t, FmaKernels::kRows, std::string(forediff::infer::weight_type_name(t)) + "-rows"});
  return all;
}

InferencePlan& plan(Model& m, int64_t batch, const Mode& mode) {
  auto& p = m.plans[{batch, mode.name}];
  if (!p) {
    PlanOptions o;
    o.batch = batch, o.num_points = kPoints, o.weights = mode.weights, o.fma_kernels = mode.kernels;
    p = std::make_unique<InferencePlan>(*m.policy, o);
    make_inputs(m, batch);
  }
  return *p;
}

// Times are wall-clock; the counters are derived from the elapsed time in the fixture below.
void run(benchmark::State& state, ModelKind kind, bool whole_action, int64_t batch, int threads, const Mode& mode) {
  Model& m = model(kind);
  InferencePlan& p = plan(m, batch, mode);
  p.set_threads(threads);
  forediff::SampleOptions<float> so;
  so.initial_noise = &m.noise[batch];
  p.predict(m.obs[batch], so);  // warm-up; sets the conditions denoise_once uses
  double seconds = 0;
  int64_t iters = 0;
  for (auto _ : state) {
    const auto t0 = std::chrono::steady_clock::now();
    if (whole_action) p.predict(m.obs[batch], so);
    else p.denoise_once(0);
    seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    ++iters;
  }
  const double bytes = whole_action ? p.action_weight_bytes() : p.unet_weight_bytes();
  const double flops = whole_action ? p.action_flops() : p.unet_flops();
  const double t = seconds / static_cast<double>(std::max<int64_t>(iters, 1));
  state.counters["ms"] = 1e3 * t;
  state.counters["weight_GBps"] = bytes / t * 1e-9;
  state.counters["GFLOPs"] = flops / t * 1e-9;
  state.counters["weight_MB"] = bytes * 1e-6;
  state.counters["floor_ms"] = 1e3 * bytes / g_bandwidth;
  state.counters["floor_ratio"] = t / (bytes / g_bandwidth);
  state.counters["bw_probe_GBps"] = g_bandwidth * 1e-9;
  // The FMA kernels' compute bound (f32 and bf16 on either kernel family); the tiles and the dot
  // products are not bound by it.
  if (!forediff::infer::stages_columns(mode.weights))
    state.counters["fma_peak_ratio"] = flops / t / g_fma_peak.at(threads);
}

void run_zoo(benchmark::State& state, ModelKind kind, int64_t batch, int threads) {
  Model& m = model(kind);
  make_inputs(m, batch);
  forediff::ThreadCountGuard guard(threads);
  forediff::SampleOptions<float> so;
  so.initial_noise = &m.noise[batch];
  double seconds = 0;
  int64_t iters = 0;
  for (auto _ : state) {
    const auto t0 = std::chrono::steady_clock::now();
    benchmark::DoNotOptimize(m.policy->predict_action(m.obs[batch], so));
    seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    ++iters;
  }
  state.counters["ms"] = 1e3 * seconds / static_cast<double>(std::max<int64_t>(iters, 1));
}

// --profile: where a full-size U-Net evaluation's time goes, by the column count of each phase's GEMMs
// (at batch 1 the horizon of the level: 4, 8 or 16; 0 for norm and update phases), per weight type, with
// each type's speed-up over f32.
void print_profile(int rounds) {
  Model& m = model(ModelKind::kFull);
  const std::vector<Mode> types = modes();
  const size_t nt = types.size();
  std::vector<std::unique_ptr<InferencePlan>> plans;
  make_inputs(m, 1);
  forediff::SampleOptions<float> so;
  so.initial_noise = &m.noise[1];
  for (const Mode& mode : types) {
    PlanOptions o;
    o.batch = 1, o.num_points = kPoints, o.weights = mode.weights, o.fma_kernels = mode.kernels, o.threads = 2;
    o.profile = true;
    plans.push_back(std::make_unique<InferencePlan>(*m.policy, o));
    plans.back()->predict(m.obs[1], so);  // warm-up and conditions
    plans.back()->reset_profile();
  }
  for (int r = 0; r < rounds; ++r)  // alternated, so drifting bandwidth hits every type alike
    for (auto& p : plans) p->denoise_once(0);
  struct Row {
    std::vector<double> seconds, bytes;
  };
  std::map<int64_t, Row> by_columns;
  for (size_t k = 0; k < nt; ++k)
    for (const auto& ph : plans[k]->profile()) {
      Row& row = by_columns[ph.columns];
      row.seconds.resize(nt), row.bytes.resize(nt);
      row.seconds[k] += ph.seconds / static_cast<double>(plans[k]->profiled_evaluations());
      row.bytes[k] += ph.weight_bytes;
    }
  std::printf(
      "\nprofile: full size, batch 1, 2 threads, %d U-Net evaluations each, weight types alternated\n",
      rounds);
  std::printf("%8s %10s", "columns", "f32 MB");
  for (const Mode& mode : types) std::printf(" %9s ms %8s GB/s", mode.name.c_str(), "");
  for (size_t k = 1; k < nt; ++k) std::printf(" %8s", types[k].name.c_str());
  std::printf("\n");
  std::vector<double> total(nt, 0.0);
  auto print_row = [&](const char* label, const std::vector<double>& sec, const std::vector<double>* bytes) {
    std::printf("%8s %10s", label,
                bytes ? std::to_string(static_cast<long long>((*bytes)[0] * 1e-6)).c_str() : "");
    for (size_t k = 0; k < nt; ++k)
      std::printf(" %12.2f %13.1f", 1e3 * sec[k], bytes && sec[k] > 0 ? (*bytes)[k] / sec[k] * 1e-9 : 0.0);
    for (size_t k = 1; k < nt; ++k) std::printf(" %7.2fx", sec[k] > 0 ? sec[0] / sec[k] : 0.0);
    std::printf("\n");
  };
  for (const auto& [cols, row] : by_columns) {
    for (size_t k = 0; k < nt; ++k) total[k] += row.seconds[k];
    print_row(std::to_string(static_cast<long long>(cols)).c_str(), row.seconds, cols ? &row.bytes : nullptr);
  }
  print_row("all", total, nullptr);
}

}  // namespace

int main(int argc, char** argv) {
  bool zoo = false;
  int profile_rounds = 0;
  std::vector<char*> args;
  for (int i = 0; i < argc; ++i) {
    if (std::strcmp(argv[i], "--zoo") == 0) zoo = true;
    else if (std::strcmp(argv[i], "--profile") == 0) profile_rounds = 20;
    else if (std::strncmp(argv[i], "--profile=", 10) == 0) profile_rounds = std::max(1, std::atoi(argv[i] + 10));
    else if (std::strncmp(argv[i], "--checkpoint=", 13) == 0) g_checkpoint = argv[i] + 13;
    else args.push_back(argv[i]);
  }
  int n = static_cast<int>(args.size());
  benchmark::Initialize(&n, args.data());
  using forediff_bench::probe_bandwidth;
  g_bandwidth = probe_bandwidth(2);
  const double bw1 = probe_bandwidth(1, size_t(1) << 30, 5);
  for (int threads : {1, 2}) g_fma_peak[threads] = forediff_bench::probe_fma_peak(threads);
  std::printf(
      "bandwidth probe (1 GiB streaming read, best pass): %.1f GB/s with 2 threads, %.1f GB/s with 1; "
      "row kernels compiled for %s, f32 and bf16 on the %s kernels; weight types this machine runs: %s\n",
      g_bandwidth * 1e-9, bw1 * 1e-9, forediff::infer::kernel_isa(),
      forediff::infer::fma_weights_in_panels(FmaKernels::kAuto) ? "AVX-512 panel" : "row",
      forediff::infer::supported_weight_types().c_str());
  std::printf(
      "FMA probe (register-only %s multiply-adds, best pass): %.0f GFLOP/s with 2 threads, %.0f with 1\n",
      forediff::infer::kernel_isa(), g_fma_peak[2] * 1e-9, g_fma_peak[1] * 1e-9);
  for (ModelKind kind : {ModelKind::kSmall, ModelKind::kFull, ModelKind::kFullH4, ModelKind::kFlowH4})
    for (bool whole : {false, true})
      for (int64_t batch : {1, 8})
        for (int threads : {1, 2})
          for (const Mode& mode : modes()) {
            const bool horizon4 = kind == ModelKind::kFullH4 || kind == ModelKind::kFlowH4;
            if (horizon4 && batch != 1) continue;
            const std::string name = std::string(model_name(kind)) + "/" + (whole ? "predict_action" : "unet") +
                                     "/b" + std::to_string(batch) + "/t" + std::to_string(threads) + "/" +
                                     mode.name;
            benchmark::RegisterBenchmark(name.c_str(),
                                         [=](benchmark::State& s) { run(s, kind, whole, batch, threads, mode); })
                ->Unit(benchmark::kMillisecond)
                ->UseRealTime()
                ->MinTime(kind == ModelKind::kSmall ? 0.3 : 1.0);
          }
  if (zoo)
    for (ModelKind kind : {ModelKind::kSmall, ModelKind::kFull})
      benchmark::RegisterBenchmark((std::string(model_name(kind)) + "/zoo_predict_action/b1/t2").c_str(),
                                   [=](benchmark::State& s) { run_zoo(s, kind, 1, 2); })
          ->Unit(benchmark::kMillisecond)
          ->UseRealTime()
          ->Iterations(kind == ModelKind::kFull ? 1 : 3);
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  if (profile_rounds > 0) print_profile(profile_rounds);
  // A shared machine's bandwidth drifts: the probe again, to show how far it moved during the run.
  std::printf("bandwidth probe after the run: %.1f GB/s with 2 threads (floors above use %.1f)\n",
              probe_bandwidth(2) * 1e-9, g_bandwidth * 1e-9);
  return 0;
}
