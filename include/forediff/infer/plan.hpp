// InferencePlan: DiffusionPolicy<float>::predict_action compiled once per (policy, batch size, point
// count). Its pieces, each in its own header:
//   - lowering.hpp walks the policy's modules into a Program of phases (weights prepacked for the GEMM
//     kernels, in the U-Net's numeric mode as PlanOptions::weights names, float32 for the encoder (DP3's,
//     or the image policy's per camera through image_lowering.hpp), the foresight head and the FiLM
//     projections; rows for the FMA kernels of kernels.hpp or panels for the AVX-512 and AMX kernels of
//     avx512_panels.hpp and amx.hpp);
//   - arena.hpp holds every activation, so predict allocates nothing after construction;
//   - executor.hpp runs the phases on one thread team per call, with a barrier between phases and an
//     optional per-phase profile;
//   - the sampler's part is the policy's SamplingSchedule: its step-embedding times (lowered into FiLM)
//     and its update, applied here through reverse_step_value, the same function the schedulers use.
// Inputs are normalised and outputs unnormalised through the policy's normaliser fields; the image
// policy's cameras are cropped and mapped to [-1, 1] here as its module path does in evaluation.
#pragma once

#include <memory>
#include <vector>

#include "forediff/core/threading.hpp"
#include "forediff/diffusion/reverse_step.hpp"
#include "forediff/infer/amx.hpp"
#include "forediff/infer/arena.hpp"
#include "forediff/infer/avx512_panels.hpp"
#include "forediff/infer/executor.hpp"
#include "forediff/infer/kernels.hpp"
#include "forediff/infer/lowering.hpp"
#include "forediff/models/diffusion_policy.hpp"

namespace forediff {
namespace infer {

struct PlanOptions {
  int64_t batch = 1;
  int64_t num_points = 0;  // N of the point clouds the plan takes (required for point-cloud policies)
  WeightType weights = WeightType::kFloat32;  // needs weight_type_supported(weights) (or reference)
  FmaKernels fma_kernels = FmaKernels::kAuto;  // the kernels of every float32 and bfloat16 GEMM
  int threads = 0;         // 0: forediff::get_num_threads() at construction
  bool reference = false;  // run the plain reference twin of every kernel, single-threaded
  bool profile = false;    // time every U-Net phase (see InferencePlan::profile)
};

class InferencePlan {
 public:
  InferencePlan(const DiffusionPolicy<float>& policy, const PlanOptions& options)
      : InferencePlan(policy, options, policy.sampling_schedule()) {}
  // A plan that samples with `schedule` instead of the policy's own sampler (any sampler: the lowering
  // takes only its model times, the update only its factors).
  InferencePlan(const DiffusionPolicy<float>& policy, const PlanOptions& options, SamplingSchedule schedule)
      : cfg_(policy.config()),
        opt_(options),
        schedule_(std::move(schedule)),
        executor_(options.threads > 0 ? options.threads : get_num_threads(), options.reference,
                  options.profile) {
    FOREDIFF_CHECK(opt_.batch > 0, "InferencePlan: batch must be positive, got ", opt_.batch);
    FOREDIFF_CHECK(schedule_.size() > 0 && schedule_.factors.size() == schedule_.size(),
                   "InferencePlan: the sampling schedule has ", schedule_.times.size(), " times and ",
                   schedule_.factors.size(), " steps' factors; it needs at least one step and one of each per step");
    if (cfg_.uses_point_cloud())
      FOREDIFF_CHECK(opt_.num_points > 0, "InferencePlan: num_points must be positive for policy '", cfg_.policy,
                     "', got ", opt_.num_points);
    if (!opt_.reference) require_weight_type_supported(opt_.weights, "InferencePlan");
    action_field_ = policy.action_normalizer();
    state_field_ = policy.state_normalizer();
    if (cfg_.uses_point_cloud()) point_field_ = policy.point_cloud_normalizer();

    // The reference twin reads any layout, so it takes the panels on any machine when asked.
    const bool in_panels =
        opt_.reference ? opt_.fma_kernels == FmaKernels::kPanels : fma_weights_in_panels(opt_.fma_kernels);
    const LoweringOptions lowering{opt_.batch, opt_.num_points, opt_.weights, in_panels};
    Lowering lowered(policy, schedule_, lowering, arena_, weights_);
    program_ = std::move(lowered.program);
    buffers_ = lowered.buffers;
    cost_ = lowered.cost;
    Phase update;
    update.loops.push_back(RowLoop{1, [this](int64_t, int64_t, int step) { sampler_update(step); }});
    program_.update.push_back(std::move(update));
    point_staged_columns(program_, arena_);
    executor_.attach_profile(program_);

    const int64_t B = opt_.batch;
    out_.action_pred = Tensor<float>({B, cfg_.horizon, cfg_.action_dim});
    out_.action = Tensor<float>({B, cfg_.n_action_steps, cfg_.action_dim});
  }
  // The update phase refers to the plan itself.
  InferencePlan(const InferencePlan&) = delete;
  InferencePlan& operator=(const InferencePlan&) = delete;

  const PlanOptions& options() const { return opt_; }
  int threads() const { return executor_.threads(); }
  // Results do not depend on the thread count, so a plan may change it between calls.
  void set_threads(int n) { executor_.set_threads(n); }
  // Weight bytes streamed by one U-Net evaluation, and its multiply-add FLOPs (2 per MAC).
  double unet_weight_bytes() const { return cost_.unet_bytes; }
  double unet_flops() const { return cost_.unet_flops; }
  // Weight bytes / FLOPs of a whole predict: the once-per-action part plus every U-Net evaluation.
  double action_weight_bytes() const { return cost_.action_bytes + cost_.unet_bytes * steps(); }
  double action_flops() const { return cost_.action_flops + cost_.unet_flops * steps(); }
  size_t arena_bytes() const { return arena_.bytes_used(); }

  // With PlanOptions::profile: wall time of every U-Net phase, measured by thread 0 from the phase's start
  // to the barrier after it (so a phase's time includes waiting for the slowest thread), and the number
  // of U-Net evaluations it covers. Empty without the option.
  const std::vector<PhaseTime>& profile() const { return executor_.profile(); }
  int64_t profiled_evaluations() const { return executor_.profiled_evaluations(); }
  void reset_profile() { executor_.reset_profile(); }

  // The planned predict_action: same inputs and options as DiffusionPolicy::predict_action. Returns the
  // plan's own output tensors (overwritten by the next call).
  const PolicyOutput<float>& predict(const Observation<float>& obs, const SampleOptions<float>& so = {}) {
    stage_inputs(obs, so);
    generator_ = so.generator;
    executor_.run(program_, static_cast<int>(steps()));
    finish();
    return out_;
  }

  // One U-Net evaluation at sampling step `step` (0 = the first) on the current trajectory and
  // conditions (those of the last predict call); for benchmarks.
  void denoise_once(int step) {
    FOREDIFF_CHECK(step >= 0 && step < static_cast<int>(steps()), "InferencePlan::denoise_once: step ", step,
                   " outside [0, ", steps(), ")");
    executor_.run_denoiser(program_, step);
  }

 private:
  int64_t steps() const { return static_cast<int64_t>(schedule_.size()); }

  void stage_inputs(const Observation<float>& obs, const SampleOptions<float>& so) {
    const int64_t B = opt_.batch, To = cfg_.n_obs_steps, H = cfg_.horizon, Da = cfg_.action_dim, Ds = cfg_.state_dim;
    const Tensor<float>& ap = obs.agent_pos;
    FOREDIFF_CHECK(ap.defined() && ap.dim() == 3 && ap.size(0) == B && ap.size(1) >= To && ap.size(2) == Ds,
                   "InferencePlan::predict: agent_pos ", ap.defined() ? to_string(ap.shape()) : "undefined",
                   " must be [", B, ", >= ", To, ", ", Ds, "]");
    FOREDIFF_CHECK(ap.is_contiguous(), "InferencePlan::predict: agent_pos must be contiguous");
    for (int64_t b = 0; b < B; ++b)
      for (int64_t t = 0; t < To; ++t)
        state_field_.normalize_row(ap.data() + (b * ap.size(1) + t) * Ds,
                                   buffers_.state + b * buffers_.state_batch_ld + t * buffers_.state_ld, Ds);
    for (const CameraInput& camera : buffers_.cameras) stage_camera(camera, obs);
    if (cfg_.uses_point_cloud()) {
      const Tensor<float>& pc = obs.point_cloud;
      const int64_t ch = cfg_.use_pc_color ? 6 : 3, N = opt_.num_points;
      FOREDIFF_CHECK(pc.defined() && pc.dim() == 4 && pc.size(0) == B && pc.size(1) >= To && pc.size(2) == N &&
                         pc.size(3) >= ch,
                     "InferencePlan::predict: point_cloud ", pc.defined() ? to_string(pc.shape()) : "undefined",
                     " must be [", B, ", >= ", To, ", ", N, ", >= ", ch, "] (the plan's batch and num_points)");
      FOREDIFF_CHECK(pc.is_contiguous(), "InferencePlan::predict: point_cloud must be contiguous");
      const int64_t C = pc.size(3);
      FOREDIFF_CHECK(point_field_.channels() == C, "InferencePlan::predict: the point_cloud normaliser has ",
                     point_field_.channels(), " channels, the point cloud ", C);
      for (int64_t b = 0; b < B; ++b)
        for (int64_t t = 0; t < To; ++t)
          for (int64_t p = 0; p < N; ++p)
            point_field_.normalize_row(pc.data() + ((b * pc.size(1) + t) * N + p) * C,
                                       buffers_.points + ((b * To + t) * N + p) * buffers_.points_ld, ch);
    }
    const Activation& x = buffers_.trajectory;
    if (so.initial_noise) {
      const Tensor<float>& nzt = *so.initial_noise;  // compared without building a Shape (no allocation)
      FOREDIFF_CHECK(nzt.dim() == 3 && nzt.size(0) == B && nzt.size(1) == H && nzt.size(2) == Da && nzt.is_contiguous(),
                     "InferencePlan::predict: initial noise ", to_string(nzt.shape()), " must be a contiguous [", B,
                     ", ", H, ", ", Da, "]");
      for (int64_t b = 0; b < B; ++b)
        for (int64_t l = 0; l < H; ++l)
          for (int64_t a = 0; a < Da; ++a) x.row(b, l)[a] = nzt.data()[(b * H + l) * Da + a];
    } else {
      FOREDIFF_CHECK(so.generator, "InferencePlan::predict: give either initial noise or a generator");
      for (int64_t b = 0; b < B; ++b)
        for (int64_t l = 0; l < H; ++l)
          for (int64_t a = 0; a < Da; ++a) x.row(b, l)[a] = static_cast<float>(so.generator->normal());
    }
    FOREDIFF_CHECK(so.generator || !schedule_.draws_noise(),
                   "InferencePlan::predict: the sampling steps draw noise and need a generator");
  }

  // A camera's frames [0, n_obs_steps) into its encoder's input (CameraInput says how).
  void stage_camera(const CameraInput& c, const Observation<float>& obs) {
    const int64_t B = opt_.batch, To = cfg_.n_obs_steps, C = c.channels, H = c.height, W = c.width;
    const auto it = obs.images.find(c.key);
    FOREDIFF_CHECK(it != obs.images.end() && it->second.defined(),
                   "InferencePlan::predict: the observation has no images '", c.key,
                   "' (the policy's cameras: ", cfg_.image.key_list(), ")");
    const Tensor<float>& im = it->second;
    FOREDIFF_CHECK(im.dim() == 5 && im.size(0) == B && im.size(1) >= To && im.size(2) == C &&
                       im.size(3) == H && im.size(4) == W,
                   "InferencePlan::predict: images '", c.key, "' ", to_string(im.shape()), " must be [", B,
                   ", >= ", To, ", ", C, ", ", H, ", ", W, "] (the plan's batch and config.image.shape)");
    FOREDIFF_CHECK(im.is_contiguous(), "InferencePlan::predict: images '", c.key, "' must be contiguous");
    for (int64_t b = 0; b < B; ++b)
      for (int64_t t = 0; t < To; ++t)
        for (int64_t ch = 0; ch < C; ++ch) {
          const float mean = static_cast<float>(kImageNetMean[c.imagenet ? ch : 0]);
          const float stdv = static_cast<float>(kImageNetStd[c.imagenet ? ch : 0]);
          for (int64_t y = 0; y < c.crop_h; ++y) {
            const float* src = im.data() + (((b * im.size(1) + t) * C + ch) * H + c.top + y) * W + c.left;
            float* dst = c.images + (((b * To + t) * C + ch) * c.crop_h + y) * c.crop_w;
            if (c.imagenet)
              for (int64_t x = 0; x < c.crop_w; ++x) dst[x] = (image_range_value(src[x]) - mean) / stdv;
            else
              for (int64_t x = 0; x < c.crop_w; ++x) dst[x] = image_range_value(src[x]);
          }
        }
  }

  // The sampler's update of the trajectory after step `step`'s U-Net output, element by element in
  // the order the schedulers' step() takes (and draws noise in).
  void sampler_update(int step) {
    const ReverseStepFactors& f = schedule_.factors[static_cast<size_t>(step)];
    const int64_t B = opt_.batch, H = cfg_.horizon, Da = cfg_.action_dim;
    const float* m = buffers_.model_output;
    for (int64_t b = 0; b < B; ++b)
      for (int64_t l = 0; l < H; ++l) {
        float* x = buffers_.trajectory.row(b, l);
        for (int64_t a = 0; a < Da; ++a) {
          const float z = f.draws_noise ? static_cast<float>(generator_->normal()) : 0.0f;
          x[a] = reverse_step_value(schedule_.rule, f, x[a], m[(b * H + l) * Da + a], z);
        }
      }
  }

  // Unnormalises the trajectory into action_pred and cuts the executed steps into action.
  void finish() {
    const int64_t B = opt_.batch, H = cfg_.horizon, Da = cfg_.action_dim;
    for (int64_t b = 0; b < B; ++b)
      for (int64_t l = 0; l < H; ++l) {
        float* pred = out_.action_pred.data() + (b * H + l) * Da;
        action_field_.unnormalize_row(buffers_.trajectory.row(b, l), pred, Da);
        const int64_t e = l - (cfg_.n_obs_steps - 1);
        if (e >= 0 && e < cfg_.n_action_steps)
          std::copy(pred, pred + Da, out_.action.data() + (b * cfg_.n_action_steps + e) * Da);
      }
  }

  PolicyConfig cfg_;
  PlanOptions opt_;
  SamplingSchedule schedule_;
  Executor executor_;
  NormalizerField<float> action_field_, state_field_, point_field_;
  PlanArena arena_;
  std::vector<std::unique_ptr<PackedWeights>> weights_;
  Program program_;
  PlanBuffers buffers_;
  PlanCost cost_;
  Generator* generator_ = nullptr;
  PolicyOutput<float> out_;
};

// Builds a plan for a policy (copies what it needs: packed weights, normaliser, schedule).
inline std::unique_ptr<InferencePlan> make_plan(const DiffusionPolicy<float>& policy, const PlanOptions& options) {
  return std::make_unique<InferencePlan>(policy, options);
}

}  // namespace infer
}  // namespace forediff
