// The inference plan against the zoo policy's ordinary forward: float32 equal up to rounding, bfloat16
// within a stated tolerance, bitwise identical for 1 and 2 threads, no heap allocation inside predict
// after construction, kernels against their reference twins, and error paths.
#include <gtest/gtest.h>

#include <atomic>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <map>
#include <new>
#include <tuple>
#include <vector>

#include "forediff/forediff.hpp"
#include "forediff/infer/avx512_panels.hpp"
#include "forediff/infer/plan.hpp"

#include "counting_allocator.hpp"

namespace forediff {
namespace {

using infer::InferencePlan;
using infer::PlanOptions;
using infer::WeightType;
using infer::FmaKernels;

PolicyConfig small_config(const std::string& policy, const std::string& injection = "early") {
  PolicyConfig c = PolicyConfig::defaults_for(parse_policy_kind(policy));
  c.down_dims = {32, 64, 128};
  c.diffusion_step_embed_dim = 16;
  c.encoder_output_dim = 24;
  c.state_mlp_size = {16, 20};
  c.state_dim = 5;
  c.action_dim = 3;
  c.foresight.injection = parse_foresight_injection(injection);
  return c;
}

struct Fixture {
  std::unique_ptr<DiffusionPolicy<float>> policy;
  Observation<float> obs;
  Tensor<float> noise;
};

Fixture make(const PolicyConfig& cfg, int64_t batch, int64_t points, uint64_t seed = 7) {
  Fixture f;
  Generator gen(seed);
  f.policy = std::make_unique<DiffusionPolicy<float>>(cfg, gen);
  const int64_t ch = cfg.use_pc_color ? 6 : 3;
  f.policy->normalizer().fit("action", Tensor<float>::randn({50, cfg.action_dim}, gen, 0.2f, 2.0f));
  f.policy->normalizer().fit("agent_pos", Tensor<float>::randn({50, cfg.state_dim}, gen, -0.5f, 1.5f));
  f.policy->normalizer().fit("point_cloud", Tensor<float>::rand({200, ch}, gen, -1.0f, 1.0f));
  f.obs.agent_pos = Tensor<float>::randn({batch, cfg.n_obs_steps, cfg.state_dim}, gen);
  if (cfg.uses_point_cloud()) f.obs.point_cloud = Tensor<float>::rand({batch, cfg.n_obs_steps, points, ch}, gen, -1.0f, 1.0f);
  f.noise = Tensor<float>::randn({batch, cfg.horizon, cfg.action_dim}, gen);
  return f;
}

double max_abs_diff(const Tensor<float>& a, const Tensor<float>& b) {
  EXPECT_EQ(a.shape(), b.shape());
  double m = 0;
  for (int64_t i = 0; i < a.numel(); ++i) m = std::max(m, std::fabs(double(a.data()[i]) - b.data()[i]));
  return m;
}
double max_abs(const Tensor<float>& a) {
  double m = 0;
  for (int64_t i = 0; i < a.numel(); ++i) m = std::max(m, std::fabs(double(a.data()[i])));
  return m;
}

PolicyOutput<float> zoo(const Fixture& f) {
  SampleOptions<float> so;
  so.initial_noise = &f.noise;
  return f.policy->predict_action(f.obs, so);
}
PolicyOutput<float> planned(const Fixture& f, PlanOptions o) {
  InferencePlan plan(*f.policy, o);
  SampleOptions<float> so;
  so.initial_noise = &f.noise;
  const auto& out = plan.predict(f.obs, so);
  return PolicyOutput<float>{out.action.clone(), out.action_pred.clone()};
}

// float32: rounding only (the planned path sums in another order and splits the FiLM Linear).
constexpr double kF32Tol = 1e-4;
// bfloat16 weights (8 significant bits): per-weight relative error 2^-9, a few 1e-3 on actions in [-2, 2].
constexpr double kBf16Tol = 5e-2;
// int8 weights and activations (per output channel / per column scales): a quantisation step of 1/254
// of each vector's range, on both operands.
constexpr double kInt8Tol = 1e-1;

void check_policy(const PolicyConfig& cfg, int64_t batch) {
  const int64_t N = 24;
  const Fixture f = make(cfg, batch, N);
  const PolicyOutput<float> ref = zoo(f);
  PlanOptions o;
  o.batch = batch, o.num_points = N, o.threads = 1;
  const PolicyOutput<float> p1 = planned(f, o);
  const double scale = std::max(1.0, max_abs(ref.action_pred));
  EXPECT_LE(max_abs_diff(p1.action_pred, ref.action_pred) / scale, kF32Tol);
  EXPECT_LE(max_abs_diff(p1.action, ref.action) / scale, kF32Tol);
  // Thread counts that do and do not divide the rows, panels and norm jobs evenly.
  for (const int threads : {2, 3, 4}) {
    o.threads = threads;
    const PolicyOutput<float> pn = planned(f, o);
    EXPECT_EQ(p1.action_pred.to_vector(), pn.action_pred.to_vector())
        << "1 and " << threads << " threads differ";
  }
  o.threads = 2;
  o.reference = true;
  const PolicyOutput<float> pr = planned(f, o);
  EXPECT_LE(max_abs_diff(pr.action_pred, ref.action_pred) / scale, kF32Tol);
  o.reference = false;
  o.weights = WeightType::kBFloat16;
  const PolicyOutput<float> pb = planned(f, o);
  const double bf = max_abs_diff(pb.action_pred, ref.action_pred) / scale;
  std::cout << "  " << cfg.policy << " batch " << batch << ": f32 err "
            << max_abs_diff(p1.action_pred, ref.action_pred) << ", bf16 err " << bf << " (scale " << scale << ")\n";
  EXPECT_LE(bf, kBf16Tol);
  EXPECT_GT(bf, 0.0) << "bf16 weights should change the result";
  o.threads = 1;
  const PolicyOutput<float> pb1 = planned(f, o);
  EXPECT_EQ(pb1.action_pred.to_vector(), pb.action_pred.to_vector()) << "bf16: 1 and 2 threads differ";
  // float32 and bfloat16 weights on both kernel families where this machine has them (the default above
  // is kAuto): the row kernels everywhere, the AVX-512 panel kernels where the CPU has AVX-512, each
  // within its tolerance and the same for 1 and 2 threads.
  for (FmaKernels kernels : {FmaKernels::kRows, FmaKernels::kPanels}) {
    if (kernels == FmaKernels::kPanels && !infer::avx512_features().foundation) {
      o.fma_kernels = kernels;
      EXPECT_THROW(planned(f, o), Error);
      continue;
    }
    for (WeightType wt : {WeightType::kFloat32, WeightType::kBFloat16}) {
      SCOPED_TRACE(std::string(infer::weight_type_name(wt)) + " on " + infer::fma_kernels_name(kernels));
      o.fma_kernels = kernels, o.weights = wt, o.threads = 1;
      const PolicyOutput<float> k1 = planned(f, o);
      o.threads = 2;
      const PolicyOutput<float> k2 = planned(f, o);
      EXPECT_LE(max_abs_diff(k1.action_pred, ref.action_pred) / scale,
                wt == WeightType::kFloat32 ? kF32Tol : kBf16Tol);
      EXPECT_EQ(k1.action_pred.to_vector(), k2.action_pred.to_vector()) << "1 and 2 threads differ";
    }
  }
  o.fma_kernels = FmaKernels::kAuto;
  // The tile layouts, bf16 columns (bf16-amx, bf16-avx512) and int8 columns (int8-amx, int8-vnni): the
  // reference twin (any machine) within the mode's tolerance of the zoo policy; each engine, where this
  // machine has it, close to its twin and the same for 1 and 2 threads, and where it has not, a clear
  // error, not a silent fallback. The two int8 engines give the same actions bit for bit.
  std::map<WeightType, std::vector<float>> staged;
  for (WeightType wt : {WeightType::kBFloat16Amx, WeightType::kBFloat16Avx512, WeightType::kInt8Amx,
                        WeightType::kInt8Vnni}) {
    SCOPED_TRACE(infer::weight_type_name(wt));
    const double tol = infer::int8_columns(wt) ? kInt8Tol : kBf16Tol;
    o.weights = wt;
    o.reference = true;
    o.threads = 1;
    const PolicyOutput<float> twin = planned(f, o);
    const double twin_err = max_abs_diff(twin.action_pred, ref.action_pred) / scale;
    EXPECT_LE(twin_err, tol);
    o.reference = false;
    if (!infer::weight_type_supported(wt)) {
      EXPECT_THROW(planned(f, o), Error);
      continue;
    }
    const PolicyOutput<float> p1 = planned(f, o);
    o.threads = 2;
    const PolicyOutput<float> p2 = planned(f, o);
    const double err = max_abs_diff(p1.action_pred, ref.action_pred) / scale;
    std::cout << "  " << infer::weight_type_name(wt) << " err " << err << " (its twin " << twin_err << ")\n";
    EXPECT_LE(err, tol);
    // Not closer than the mode's tolerance: the twin sums in another order, and a last-bit difference in a
    // column moves its bf16 rounding (or int8 step) by a whole step, layer after layer (the GEMM test
    // compares each kernel to 1e-4).
    EXPECT_LE(max_abs_diff(p1.action_pred, twin.action_pred) / scale, tol);
    EXPECT_EQ(p1.action_pred.to_vector(), p2.action_pred.to_vector()) << "1 and 2 threads differ";
    staged[wt] = p1.action_pred.to_vector();
  }
  if (staged.count(WeightType::kInt8Amx) && staged.count(WeightType::kInt8Vnni)) {
    EXPECT_EQ(staged[WeightType::kInt8Amx], staged[WeightType::kInt8Vnni]) << "int8-amx and int8-vnni differ";
  }
  o.threads = 1;
  o.weights = WeightType::kBFloat16;
}

TEST(InferPlan, Dp3MatchesZooPolicy) { check_policy(small_config("dp3"), 1); }
TEST(InferPlan, Dp3BatchedMatchesZooPolicy) { check_policy(small_config("dp3"), 3); }
TEST(InferPlan, ForesightEarlyMatchesZooPolicy) { check_policy(small_config("foresight", "early"), 2); }
TEST(InferPlan, ForesightMidMatchesZooPolicy) { check_policy(small_config("foresight", "mid"), 1); }
TEST(InferPlan, ForesightNoInjectionMatchesZooPolicy) { check_policy(small_config("foresight", "none"), 1); }
TEST(InferPlan, LowdimMatchesZooPolicy) { check_policy(small_config("lowdim"), 2); }
// The flow generator plans through its sampling schedule alone: FlowPolicy's one Euler step at horizon 4
// (with its unused var_est head), and ForeDiffusion's head on two Euler steps.
TEST(InferPlan, FlowPolicyMatchesZooPolicy) { check_policy(small_config("flowpolicy"), 2); }
// The consistency generator: ManiCM's one LCM step, and four steps whose re-noising draws come from the
// generator in the policy's order.
TEST(InferPlan, ManiCMMatchesZooPolicy) { check_policy(small_config("manicm"), 2); }
TEST(InferPlan, ManiCMFourStepsMatchZooPolicy) {
  PolicyConfig c = small_config("manicm");
  c.num_inference_steps = 4;
  const Fixture f = make(c, 2, 16);
  Generator g1(5), g2(5);
  SampleOptions<float> so;
  so.initial_noise = &f.noise;
  so.generator = &g1;
  const PolicyOutput<float> ref = f.policy->predict_action(f.obs, so);
  PlanOptions o;
  o.batch = 2, o.num_points = 16, o.threads = 2;
  InferencePlan plan(*f.policy, o);
  so.generator = &g2;
  const auto& out = plan.predict(f.obs, so);
  EXPECT_LE(max_abs_diff(out.action_pred, ref.action_pred) / std::max(1.0, max_abs(ref.action_pred)), kF32Tol);
}
// The score-distilled generator: SDM's one call at the generator timestep (one past the training range,
// clamped, the default), and its shipped 10-step DDIM rollout.
TEST(InferPlan, SdmOneStepMatchesZooPolicy) { check_policy(small_config("sdm"), 2); }
TEST(InferPlan, SdmReleasedDdimMatchesZooPolicy) {
  PolicyConfig c = small_config("sdm");
  c.score_distillation.sampler = ScoreDistilledSampler::kDdim;
  c.num_inference_steps = 10;
  check_policy(c, 1);
}
TEST(InferPlan, ForesightOnFlowMatchesZooPolicy) {
  PolicyConfig c = small_config("foresight", "mid");
  c.generator = GeneratorKind::kFlow;
  c.num_inference_steps = 2;
  check_policy(c, 1);
}

TEST(InferPlan, VariantsMatchZooPolicy) {
  PolicyConfig c = small_config("dp3");
  c.use_pc_color = true;
  c.cond_predict_scale = false;
  c.down_dims = {24, 48};
  c.kernel_size = 3;
  c.horizon = 8;
  c.n_action_steps = 4;
  c.noise_scheduler.prediction_type = PredictionType::Epsilon;
  c.noise_scheduler.eta = 0.5;
  const Fixture f = make(c, 2, 40);
  Generator g1(99), g2(99);
  SampleOptions<float> so;
  so.generator = &g1;  // initial noise and the eta noise both from the generator
  const PolicyOutput<float> ref = f.policy->predict_action(f.obs, so);
  PlanOptions o;
  o.batch = 2, o.num_points = 40, o.threads = 2;
  InferencePlan plan(*f.policy, o);
  so.generator = &g2;
  const auto& out = plan.predict(f.obs, so);
  EXPECT_LE(max_abs_diff(out.action_pred, ref.action_pred) / std::max(1.0, max_abs(ref.action_pred)), kF32Tol);
}

TEST(InferPlan, OneBlockUnet) {
  PolicyConfig c = small_config("dp3");
  c.down_dims = {40};
  const Fixture f = make(c, 1, 16);
  const PolicyOutput<float> ref = zoo(f);
  PlanOptions o;
  o.num_points = 16;
  EXPECT_LE(max_abs_diff(planned(f, o).action_pred, ref.action_pred) / std::max(1.0, max_abs(ref.action_pred)), kF32Tol);
}

// The plan is lowered from the module tree, so U-Nets with other numbers of stages than DP3's three plan
// the same way (with the mid-and-up foresight injection, whose blocks differ in condition width).
TEST(InferPlan, UnetsOfOtherDepthsMatchZooPolicy) {
  for (const std::vector<int64_t>& dims : {std::vector<int64_t>{24, 48}, std::vector<int64_t>{16, 24, 32, 48}}) {
    PolicyConfig c = small_config("foresight", "mid");
    c.down_dims = dims;
    const Fixture f = make(c, 2, 16);
    const PolicyOutput<float> ref = zoo(f);
    PlanOptions o;
    o.batch = 2, o.num_points = 16, o.threads = 1;
    const PolicyOutput<float> p1 = planned(f, o);
    EXPECT_LE(max_abs_diff(p1.action_pred, ref.action_pred) / std::max(1.0, max_abs(ref.action_pred)), kF32Tol)
        << dims.size() << " stages";
    o.threads = 3;
    EXPECT_EQ(planned(f, o).action_pred.to_vector(), p1.action_pred.to_vector()) << dims.size() << " stages";
  }
}

// A sampler other than the policy's own plans without touching the lowering: here four Euler steps
// x <- x + dt * v on continuous model times (a flow-matching update), against the zoo policy's loop run
// with the same schedule.
TEST(InferPlan, AnySamplingSchedulePlans) {
  const Fixture f = make(small_config("dp3"), 2, 16);
  SamplingSchedule euler;
  euler.rule.prediction = PredictionType::Sample;  // the model output is used as it is (here a velocity)
  euler.rule.clip_sample = false;
  for (int i = 0; i < 4; ++i) {
    euler.times.push_back(99.0 * (1.0 - i / 4.0));
    ReverseStepFactors step;
    step.coeff_x0 = 0.25f;  // dt
    step.coeff_x = 1.0f;
    euler.factors.push_back(step);
  }
  NoGradGuard no_grad;
  const auto cond = f.policy->encode(f.obs, false);
  const PolicyOutput<float> ref = f.policy->finish(f.policy->run_reverse_process(f.noise.clone(), cond, nullptr, euler));
  PlanOptions o;
  o.batch = 2, o.num_points = 16, o.threads = 2;
  InferencePlan plan(*f.policy, o, euler);
  SampleOptions<float> so;
  so.initial_noise = &f.noise;
  const auto& out = plan.predict(f.obs, so);
  EXPECT_LE(max_abs_diff(out.action_pred, ref.action_pred) / std::max(1.0, max_abs(ref.action_pred)), kF32Tol);
  EXPECT_GT(max_abs_diff(out.action_pred, zoo(f).action_pred), 1e-3) << "the schedule must change the result";
  EXPECT_THROW(InferencePlan(*f.policy, o, SamplingSchedule{}), Error);  // no steps
}

TEST(InferPlan, NoHeapAllocationInsidePredict) {
  const Fixture f = make(small_config("foresight"), 2, 32);
  PlanOptions o;
  o.batch = 2, o.num_points = 32, o.threads = 2;
  InferencePlan plan(*f.policy, o);
  SampleOptions<float> so;
  so.initial_noise = &f.noise;
  plan.predict(f.obs, so);  // warm-up (starts the thread team)
  const long long before = g_allocations.load();
  for (int i = 0; i < 3; ++i) plan.predict(f.obs, so);
  plan.denoise_once(3);
  EXPECT_EQ(g_allocations.load() - before, 0);
  // Nor do the tile layouts (their staging lives in the arena), on the engines this machine has.
  for (WeightType wt : {WeightType::kBFloat16Amx, WeightType::kInt8Amx, WeightType::kBFloat16Avx512,
                        WeightType::kInt8Vnni}) {
    if (!infer::weight_type_supported(wt)) continue;
    o.weights = wt;
    InferencePlan staged(*f.policy, o);
    staged.predict(f.obs, so);
    const long long b1 = g_allocations.load();
    staged.predict(f.obs, so);
    EXPECT_EQ(g_allocations.load() - b1, 0) << infer::weight_type_name(wt);
  }
  // The counter works: the ordinary path allocates.
  const long long b2 = g_allocations.load();
  (void)zoo(f);
  EXPECT_GT(g_allocations.load() - b2, 0);
}

TEST(InferPlan, ProfileTimesEveryPhaseWithoutChangingResults) {
  const Fixture f = make(small_config("foresight"), 2, 32);
  PlanOptions o;
  o.batch = 2, o.num_points = 32, o.threads = 2;
  InferencePlan plain(*f.policy, o);
  EXPECT_TRUE(plain.profile().empty());
  o.profile = true;
  InferencePlan timed(*f.policy, o);
  SampleOptions<float> so;
  so.initial_noise = &f.noise;
  const auto expected = plain.predict(f.obs, so).action_pred.to_vector();
  EXPECT_EQ(timed.predict(f.obs, so).action_pred.to_vector(), expected);
  EXPECT_EQ(timed.profiled_evaluations(), f.policy->config().num_inference_steps);
  double bytes = 0;
  int64_t gemm_phases = 0;
  for (const auto& ph : timed.profile()) {
    EXPECT_GE(ph.seconds, 0.0);
    bytes += ph.weight_bytes;
    if (ph.columns > 0) {
      ++gemm_phases;
      EXPECT_EQ(ph.columns % o.batch, 0) << "columns are positions x batch";
    } else {
      EXPECT_EQ(ph.weight_bytes, 0.0);
    }
  }
  EXPECT_GT(gemm_phases, 0);
  EXPECT_DOUBLE_EQ(bytes, timed.unet_weight_bytes());
  const long long before = g_allocations.load();  // timing allocates nothing either
  timed.denoise_once(2);
  EXPECT_EQ(g_allocations.load() - before, 0);
  EXPECT_EQ(timed.profiled_evaluations(), f.policy->config().num_inference_steps + 1);
  timed.reset_profile();
  EXPECT_EQ(timed.profiled_evaluations(), 0);
  for (const auto& ph : timed.profile()) EXPECT_EQ(ph.seconds, 0.0);
}

TEST(InferPlan, PredictIsRepeatable) {
  const Fixture f = make(small_config("dp3"), 1, 32);
  PlanOptions o;
  o.num_points = 32;
  InferencePlan plan(*f.policy, o);
  SampleOptions<float> so;
  so.initial_noise = &f.noise;
  const auto a = plan.predict(f.obs, so).action_pred.to_vector();
  plan.denoise_once(0);  // disturbs the trajectory; predict must restart from the noise
  EXPECT_EQ(plan.predict(f.obs, so).action_pred.to_vector(), a);
}

TEST(InferPlan, ReportsSizes) {
  const Fixture f = make(small_config("dp3"), 1, 32);
  PlanOptions o;
  o.num_points = 32;
  o.fma_kernels = FmaKernels::kRows;  // unpadded rows: bf16 is exactly half of f32
  InferencePlan p32(*f.policy, o);
  o.weights = WeightType::kBFloat16;
  InferencePlan p16(*f.policy, o);
  EXPECT_GT(p32.unet_weight_bytes(), 0);
  EXPECT_DOUBLE_EQ(p32.unet_weight_bytes(), 2 * p16.unet_weight_bytes());
  EXPECT_DOUBLE_EQ(p32.unet_flops(), p16.unet_flops());
  EXPECT_GT(p32.action_flops(), 10 * p32.unet_flops());
  o.weights = WeightType::kBFloat16Amx;
  o.reference = true;  // builds on any machine
  InferencePlan pa(*f.policy, o);
  EXPECT_GE(pa.unet_weight_bytes(), p16.unet_weight_bytes());  // panels of 16 rows, chunks of 32: padded
  EXPECT_LE(pa.unet_weight_bytes(), 1.5 * p16.unet_weight_bytes());
  EXPECT_DOUBLE_EQ(pa.unet_flops(), p16.unet_flops());
}

TEST(InferKernels, WeightTypeNames) {
  for (WeightType t : infer::kAllWeightTypes) EXPECT_EQ(infer::parse_weight_type(infer::weight_type_name(t)), t);
  EXPECT_THROW(infer::parse_weight_type("int8"), Error);
}

TEST(InferPlan, Errors) {
  const Fixture f = make(small_config("dp3"), 2, 32);
  PlanOptions o;
  o.batch = 2;
  EXPECT_THROW(InferencePlan(*f.policy, o), Error);  // num_points missing
  o.num_points = 31;
  InferencePlan plan(*f.policy, o);
  SampleOptions<float> so;
  so.initial_noise = &f.noise;
  EXPECT_THROW(plan.predict(f.obs, so), Error);  // 32 points, plan for 31
  o.num_points = 32;
  o.batch = 1;
  InferencePlan p1(*f.policy, o);
  EXPECT_THROW(p1.predict(f.obs, so), Error);  // batch 2 for a batch-1 plan
  o.batch = 2;
  InferencePlan p2(*f.policy, o);
  EXPECT_THROW(p2.predict(f.obs, SampleOptions<float>{}), Error);  // neither noise nor generator
  EXPECT_THROW(p2.denoise_once(10), Error);
  PolicyConfig c = small_config("dp3");
  c.noise_scheduler.type = SchedulerType::DDPM;
  const Fixture g = make(c, 1, 8);
  o.batch = 1, o.num_points = 8;
  InferencePlan ddpm(*g.policy, o);
  SampleOptions<float> noise_only;
  noise_only.initial_noise = &g.noise;
  EXPECT_THROW(ddpm.predict(g.obs, noise_only), Error);  // DDPM steps draw noise: a generator is needed
}

// DDPM (the original Diffusion Policy's sampler): every step draws noise from the generator, in the
// scheduler's order, so with equal generators the plan follows the zoo policy's trajectory; fixed_small
// over all 100 training steps, and fixed_large / epsilon / clipping over 20 (jumps of 5 steps).
TEST(InferPlan, DdpmMatchesZooPolicy) {
  for (int variant = 0; variant < 2; ++variant) {
    PolicyConfig c = small_config("dp3");
    c.noise_scheduler.type = SchedulerType::DDPM;
    c.noise_scheduler.num_train_timesteps = 100;
    if (variant == 0) {
      c.num_inference_steps = 100;
      c.noise_scheduler.variance_type = VarianceType::FixedSmall;
    } else {
      c.num_inference_steps = 20;
      c.noise_scheduler.variance_type = VarianceType::FixedLarge;
      c.noise_scheduler.prediction_type = PredictionType::Epsilon;
      c.noise_scheduler.clip_sample = true;
    }
    const Fixture f = make(c, 2, 24);
    Generator g_zoo(11);
    SampleOptions<float> so;
    so.generator = &g_zoo;
    const PolicyOutput<float> ref = f.policy->predict_action(f.obs, so);
    const double scale = std::max(1.0, max_abs(ref.action_pred));
    PlanOptions o;
    o.batch = 2, o.num_points = 24;
    std::vector<float> first;
    for (int threads : {1, 2}) {
      o.threads = threads;
      InferencePlan plan(*f.policy, o);
      Generator g(11);
      so.generator = &g;
      const auto& out = plan.predict(f.obs, so);
      EXPECT_LE(max_abs_diff(out.action_pred, ref.action_pred) / scale, kF32Tol) << "variant " << variant;
      if (first.empty())
        first = out.action_pred.to_vector();
      else
        EXPECT_EQ(out.action_pred.to_vector(), first) << "1 and 2 threads differ";
    }
    o.weights = WeightType::kBFloat16;
    InferencePlan bf(*f.policy, o);
    Generator g(11);
    so.generator = &g;
    EXPECT_LE(max_abs_diff(bf.predict(f.obs, so).action_pred, ref.action_pred) / scale, kBf16Tol);
  }
}

// ---- kernels against their twins ----
// The per-ISA builds (tests/CMakeLists.txt) name the path they mean to test.
TEST(InferKernels, CompiledPath) {
#ifdef FOREDIFF_EXPECT_KERNEL_ISA
  EXPECT_STREQ(forediff::infer::kernel_isa(), FOREDIFF_EXPECT_KERNEL_ISA);
#else
  GTEST_SKIP() << "kernels: " << forediff::infer::kernel_isa();
#endif
}

// A GEMM task on packed weights and its reference twin, over the same ncols columns of x (depth
// values each), writing out / ref (column-major: column c at c * rows).
struct GemmPair {
  infer::GemmTask task, twin;
  std::vector<float> out, ref;
};
GemmPair gemm_pair(const infer::PackedWeights& pw, const Tensor<float>& x, int64_t ncols) {
  GemmPair g;
  const int64_t rows = pw.rows, depth = pw.depth;
  g.out.assign(static_cast<size_t>(ncols * rows), 0.0f);
  g.ref.assign(g.out.size(), 0.0f);
  g.task.w = g.twin.w = &pw;
  for (int64_t c = 0; c < ncols; ++c) {
    g.task.in.push_back(x.data() + c * depth);
    g.twin.in.push_back(x.data() + c * depth);
    g.task.out.push_back(g.out.data() + c * rows);
    g.twin.out.push_back(g.ref.data() + c * rows);
  }
  return g;
}
// Running `rows_kernel` over the rows split_rows gives 2 and 3 "threads" rewrites `out` bitwise the same.
template <class RowsKernel>
void expect_split_invariant(const infer::GemmTask& t, std::vector<float>& out, RowsKernel rows_kernel) {
  const std::vector<float> whole = out;
  std::fill(out.begin(), out.end(), 0.0f);
  for (int n : {2, 3})
    for (int tid = 0; tid < n; ++tid) {
      int64_t r0, r1;
      infer::split_rows(t, tid, n, &r0, &r1);
      rows_kernel(t, r0, r1);
    }
  EXPECT_EQ(out, whole);
}

TEST(InferKernels, GemmMatchesReference) {
  Generator gen(3);
  for (auto wt : {WeightType::kFloat32, WeightType::kBFloat16})
    for (int64_t rows : {1, 5, 13, 40, 70})  // partial and whole row blocks, several per thread
      for (int64_t ncols : {1, 4, 7, 8, 13, 16, 25})  // each sweep shape, narrower and wider
        for (int64_t depth : {16, 48, 96}) {  // bf16: a lone in-order tail, whole chunks + tail, whole chunks
          const Tensor<float> w = Tensor<float>::randn({rows, depth}, gen);
          const Tensor<float> x = Tensor<float>::randn({ncols, depth}, gen);
          infer::PackedWeights pw;
          pw.pack(rows, depth, wt, [&](int64_t r, int64_t j) { return w.data()[r * depth + j]; });
          for (int64_t r = 0; r < rows; ++r) pw.bias[static_cast<size_t>(r)] = 0.1f * static_cast<float>(r);
          // The packed layout reads back every value (rounded to bf16 where stored so).
          for (int64_t r = 0; r < rows; ++r)
            for (int64_t j = 0; j < depth; ++j) {
              const float v = w.data()[r * depth + j];
              ASSERT_EQ(pw.at(r, j),
                        wt == WeightType::kFloat32 ? v : infer::bf16_to_float(infer::float_to_bf16(v)))
                  << r << ", " << j << " of depth " << depth;
            }
          GemmPair g = gemm_pair(pw, x, ncols);
          g.task.col_tile = depth == 48 ? 5 : 0;  // tiles of 5 columns, or all columns at once
          infer::gemm_rows(g.task, 0, rows);
          infer::gemm_reference(g.twin);
          for (size_t i = 0; i < g.out.size(); ++i) EXPECT_NEAR(g.out[i], g.ref[i], 1e-4) << i;
          expect_split_invariant(g.task, g.out, infer::gemm_rows);  // split over "threads": bitwise the same
        }
}

// The kernels on weights in panels (AMX tiles; AVX-512 f32, bf16-weight and dot-product kernels) against
// the reference twin on the columns as they see them (float, bf16-rounded, or int8-quantised): the AMX
// one-tile (up to 16 columns) and two-tile kernels and the AVX-512 kernels' 1-4 panel blocks of every
// width, partial panels and column blocks, depth padding, staging split over "threads". Where both int8
// engines run, their outputs are the same bit for bit.
TEST(InferKernels, StagedGemmMatchesReference) {
  int tested = 0;
  std::map<std::tuple<int64_t, int64_t, int64_t>, std::vector<float>> int8_outputs;
  for (WeightType wt : {WeightType::kFloat32, WeightType::kBFloat16, WeightType::kBFloat16Amx, WeightType::kInt8Amx,
                        WeightType::kBFloat16Avx512, WeightType::kInt8Vnni}) {
    const bool fma = !infer::stages_columns(wt);  // f32 / bf16 weights in panels: the AVX-512 panel kernels
    if (fma ? !infer::avx512_features().foundation : !infer::weight_type_supported(wt)) continue;
    ++tested;
    Generator gen(4);
    for (int64_t rows : {1, 13, 16, 40, 70, 130})  // partial and whole panels, 1-4 panels per call, tails
      for (int64_t ncols : {1, 4, 6, 7, 8, 12, 13, 16, 17, 33, 40})  // each block width, one and two tiles
        for (int64_t depth : {16, 48, 96, 144}) {      // within one chunk, across chunks, padded
          const Tensor<float> w = Tensor<float>::randn({rows, depth}, gen);
          const Tensor<float> x = Tensor<float>::randn({ncols, depth}, gen);
          infer::PackedWeights pw;
          pw.pack(rows, depth, wt, [&](int64_t r, int64_t j) { return w.data()[r * depth + j]; }, /*in_panels=*/true);
          ASSERT_TRUE(pw.panels);
          for (int64_t r = 0; r < rows; ++r)
            pw.bias[static_cast<size_t>(r)] = 0.1f * static_cast<float>(r) - 2.0f;
          for (int64_t r = 0; r < rows; ++r) {
            const float* row = w.data() + r * depth;
            const float scale = infer::int8_scale(row, depth);
            for (int64_t j = 0; j < depth; ++j) {
              const float want = wt == WeightType::kFloat32 ? row[j]
                                 : !infer::int8_columns(wt)
                                     ? infer::bf16_to_float(infer::float_to_bf16(row[j]))
                                     : infer::quantize_int8(row[j], infer::int8_inverse_scale(scale)) * scale;
              ASSERT_EQ(pw.at(r, j), want) << r << ", " << j;
              if (infer::int8_columns(wt)) {
                ASSERT_NEAR(pw.at(r, j), row[j], 0.5f * scale + 1e-7f);
              }
            }
          }
          GemmPair g = gemm_pair(pw, x, ncols);
          infer::GemmTask& t = g.task;
          t.relu = g.twin.relu = rows == 40;
          // Staging over 3 "threads" (shares of whole chunks), into a buffer that holds garbage before.
          infer::AlignedBuffer<unsigned char> staged(static_cast<size_t>(infer::staging_bytes(t)));
          std::memset(staged.data(), 0x7f, staged.size());
          t.staged = staged.data();
          for (int tid = 0; tid < 3; ++tid) infer::stage_columns(t, tid, 3);
          infer::staged_gemm_rows(t, 0, rows);
          infer::gemm_reference(g.twin);
          for (size_t i = 0; i < g.out.size(); ++i)
            ASSERT_NEAR(g.out[i], g.ref[i], 1e-4) << infer::weight_type_name(wt) << " rows " << rows << " cols "
                                                  << ncols << " depth " << depth << " at " << i;
          expect_split_invariant(t, g.out, infer::staged_gemm_rows);
          if (infer::int8_columns(wt)) {
            const auto key = std::make_tuple(rows, ncols, depth);
            if (int8_outputs.count(key)) {
              EXPECT_EQ(g.out, int8_outputs[key]) << "int8 engines differ: rows " << rows << " cols " << ncols;
            } else {
              int8_outputs[key] = g.out;
            }
          }
        }
  }
  if (tested == 0) GTEST_SKIP() << "this machine runs neither AMX tiles nor AVX-512";
}

TEST(InferKernels, Int8Quantisation) {
  const float x[5] = {0.5f, -1.27f, 0.0f, 1.0f, -0.005f};
  const float scale = infer::int8_scale(x, 5), inv = infer::int8_inverse_scale(scale);
  EXPECT_FLOAT_EQ(scale, 0.01f);
  EXPECT_EQ(infer::quantize_int8(x[0], inv), 50);
  EXPECT_EQ(infer::quantize_int8(x[1], inv), -127);
  EXPECT_EQ(infer::quantize_int8(x[4], inv), 0);              // -0.5 rounds to even
  EXPECT_EQ(infer::quantize_int8(1e30f, inv), 127);           // clamped
  EXPECT_EQ(infer::quantize_int8(std::nanf(""), inv), -127);  // defined, not undefined behaviour
  EXPECT_EQ(infer::int8_inverse_scale(0.0f), 0.0f);           // an all-zero column quantises to zeros
  // The vector paths of int8_scale and quantize_int8_n give the plain loops' results bit for bit, NaN,
  // infinities, clamped values and ties included, at lengths with and without a tail.
  Generator gen(9);
  for (const int64_t n : {1, 8, 15, 16, 37, 100}) {
    const Tensor<float> r = Tensor<float>::randn({n}, gen, 0.0f, 3.0f);
    std::vector<float> v(r.data(), r.data() + n);
    const float special[] = {std::nanf(""), 1e30f, -1e30f, INFINITY, -INFINITY, 2.5f, -0.5f, 0.0f};
    for (int64_t i = 0; i < n; i += 3) v[static_cast<size_t>(i)] = special[(i / 3) % 8];
    for (const float inv : {1.0f, 0.37f, 0.0f}) {
      std::vector<int8_t> q(static_cast<size_t>(n));
      infer::quantize_int8_n(v.data(), n, inv, q.data());
      for (int64_t i = 0; i < n; ++i)
        EXPECT_EQ(q[static_cast<size_t>(i)], infer::quantize_int8(v[static_cast<size_t>(i)], inv))
            << n << " " << i;
    }
    auto plain_scale = [n](const std::vector<float>& x) {
      float m = 0.0f;
      for (int64_t i = 0; i < n; ++i) m = std::max(m, std::fabs(x[static_cast<size_t>(i)]));
      return m / 127.0f;
    };
    EXPECT_EQ(infer::int8_scale(v.data(), n), plain_scale(v)) << n;
    // The largest magnitude first (in vector lane 0, NaN later in the same lane) or last (in the tail).
    for (const int64_t peak : {int64_t(0), n - 1}) {
      std::vector<float> w(r.data(), r.data() + n);
      for (int64_t i = 8; i < n - 1; i += 8) w[static_cast<size_t>(i)] = std::nanf("");
      w[static_cast<size_t>(peak)] = -50.0f;
      EXPECT_EQ(infer::int8_scale(w.data(), n), plain_scale(w)) << n << " " << peak;
    }
  }
}

TEST(InferKernels, Bf16RoundingAndMish) {
  EXPECT_EQ(infer::float_to_bf16(1.0f), 0x3f80);
  EXPECT_EQ(infer::bf16_to_float(infer::float_to_bf16(1.00390625f)), 1.0f);   // tie to even
  EXPECT_EQ(infer::bf16_to_float(infer::float_to_bf16(1.01171875f)), 1.015625f);  // tie to even (up)
  EXPECT_TRUE(std::isnan(infer::bf16_to_float(infer::float_to_bf16(std::nanf("")))));
  for (float x = -30.0f; x < 30.0f; x += 0.37f)
    EXPECT_NEAR(infer::mish(x), infer::mish_reference(x), 1e-6 * std::max(1.0f, std::fabs(x))) << x;
  for (float x : {-1e30f, -200.0f, 21.0f, 50.0f, 1e30f})  // the clamped ranges
    EXPECT_NEAR(infer::mish(x), infer::mish_reference(x), 1e-6 * std::fabs(x)) << x;
  EXPECT_TRUE(std::isnan(infer::mish(std::nanf(""))));
  for (float x = -87.0f; x <= 20.0f; x += 0.0137f)
    EXPECT_NEAR(infer::exp_clamped(x), std::exp(static_cast<double>(x)), 4e-7 * std::exp(static_cast<double>(x))) << x;
}

// Group widths below, at and past the fast path's 16 summing lanes (a tail of 5), rows at a stride
// wider than the channels.
TEST(InferKernels, GroupNormFusedMatchesReference) {
  Generator gen(5);
  for (const int64_t cg : {4, 16, 37, 256}) {
    const int64_t L = 6, C = 4 * cg, ld = C + 3;
    const Tensor<float> src = Tensor<float>::randn({L, ld}, gen, 0.5f, 2.0f);
    const Tensor<float> res = Tensor<float>::randn({L, ld}, gen);
    const Tensor<float> film = Tensor<float>::randn({2 * C}, gen);
    const Tensor<float> gb = Tensor<float>::randn({2 * C}, gen);
    std::vector<float> a(L * ld), b(L * ld);
    for (int64_t g = 0; g < 4; ++g) {
      infer::GroupNormJob j{};
      j.src = src.data(), j.src_ld = ld, j.L = L, j.c0 = g * cg, j.cg = cg;
      j.gamma = gb.data(), j.beta = gb.data() + C, j.eps = 1e-5;
      j.film_scale = film.data(), j.film_bias = film.data() + C, j.res = res.data(), j.res_ld = ld;
      j.dst = a.data(), j.dst_ld = ld, j.dst2 = b.data(), j.dst2_ld = ld;
      infer::group_norm_mish(j);
      std::vector<float> r(L * ld);
      j.dst = r.data(), j.dst2 = nullptr;
      infer::group_norm_mish<true>(j);
      // Plain formula.
      double m = 0, v = 0;
      for (int64_t l = 0; l < L; ++l)
        for (int64_t c = g * cg; c < (g + 1) * cg; ++c) m += src.data()[l * ld + c];
      m /= static_cast<double>(L * cg);
      for (int64_t l = 0; l < L; ++l)
        for (int64_t c = g * cg; c < (g + 1) * cg; ++c) v += std::pow(src.data()[l * ld + c] - m, 2);
      v /= static_cast<double>(L * cg);
      for (int64_t l = 0; l < L; ++l)
        for (int64_t c = g * cg; c < (g + 1) * cg; ++c) {
          EXPECT_NEAR(a[l * ld + c], r[l * ld + c], 1e-5) << cg;
          EXPECT_EQ(a[l * ld + c], b[l * ld + c]);
          const double n =
              (src.data()[l * ld + c] - m) / std::sqrt(v + 1e-5) * gb.data()[c] + gb.data()[C + c];
          const double want =
              film.data()[c] * infer::mish_reference(float(n)) + film.data()[C + c] + res.data()[l * ld + c];
          EXPECT_NEAR(a[l * ld + c], want, 1e-4) << cg;
        }
    }
  }
}

}  // namespace
}  // namespace forediff
