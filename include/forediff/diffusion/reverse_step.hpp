// One reverse (denoising) step, the part every sampler shares. The model output m at sample x is turned
// into the predicted clean sample x0 and noise eps by the prediction type (x0 clamped to [-1, 1] with
// clip_sample), and the step is the linear combination
//   x_prev = coeff_x0 * x0 + coeff_eps * eps + coeff_x * x + noise_std * z.
// A sampler (DDIM, DDPM, ...) only supplies these factors per step (its step_factors); DDIMScheduler::step,
// DDPMScheduler::step, DiffusionPolicy's sampling loop and the inference plan all apply them through
// reverse_step_value, so the update has one definition.
#pragma once

#include <algorithm>
#include <cstdint>
#include <string>
#include <vector>

#include "forediff/core/rng.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/diffusion/noising.hpp"
#include "forediff/diffusion/scheduler_config.hpp"

namespace forediff {

// What stays fixed over a whole sampling loop.
struct ReverseStepRule {
  PredictionType prediction = PredictionType::Epsilon;
  // diffusers 0.11.1 fed the raw model output (x0 for prediction "sample") into DDIM's direction term.
  bool legacy_sample_direction = false;
  bool clip_sample = false;

  static ReverseStepRule of(const SchedulerConfig& c) {
    return ReverseStepRule{c.prediction_type, c.legacy_sample_direction, c.clip_sample};
  }
};

// What changes from step to step, in float as diffusers computes its scalar coefficients.
struct ReverseStepFactors {
  float sqrt_a = 1, sqrt_b = 0;  // sqrt(abar_t), sqrt(1 - abar_t): the prediction -> (x0, eps) conversion
  float coeff_x0 = 0, coeff_eps = 0, coeff_x = 0;
  float noise_std = 0;
  bool draws_noise = false;  // whether the step consumes one standard normal draw per element
};

template <class T>
struct CleanAndNoise {
  T x0, eps;
};

// x0 and eps from the model output m at sample x (eps only where `need_eps`: DDPM does not use it).
template <class T>
inline CleanAndNoise<T> clean_and_noise(const ReverseStepRule& rule, T sqrt_a, T sqrt_b, T x, T m, bool need_eps) {
  CleanAndNoise<T> r{T(0), T(0)};
  switch (rule.prediction) {
    case PredictionType::Epsilon:
      r.x0 = (x - sqrt_b * m) / sqrt_a;
      r.eps = m;
      break;
    case PredictionType::Sample:
      r.x0 = m;
      if (need_eps) r.eps = rule.legacy_sample_direction ? m : (x - sqrt_a * r.x0) / sqrt_b;
      break;
    case PredictionType::VPrediction:
    default:
      r.x0 = sqrt_a * x - sqrt_b * m;
      r.eps = sqrt_a * m + sqrt_b * x;
      break;
  }
  if (rule.clip_sample) r.x0 = std::clamp(r.x0, T(-1), T(1));
  return r;
}

// x_prev for one element; z is the element's standard normal draw (ignored unless f.draws_noise), and
// *x0_out, when given, receives the (clipped) x0.
template <class T>
inline T reverse_step_value(const ReverseStepRule& rule, const ReverseStepFactors& f, T x, T m, T z,
                            T* x0_out = nullptr) {
  const bool need_eps = f.coeff_eps != 0.0f;
  const CleanAndNoise<T> p = clean_and_noise(rule, static_cast<T>(f.sqrt_a), static_cast<T>(f.sqrt_b), x, m, need_eps);
  T next = static_cast<T>(f.coeff_x0) * p.x0;
  if (need_eps) next = next + static_cast<T>(f.coeff_eps) * p.eps;
  if (f.coeff_x != 0.0f) next = next + static_cast<T>(f.coeff_x) * x;
  if (f.draws_noise) next = next + static_cast<T>(f.noise_std) * z;
  if (x0_out) *x0_out = p.x0;
  return next;
}

template <class T>
struct SchedulerStepOutput {
  Tensor<T> prev_sample;           // x_{t_prev}, the next input of the denoising loop
  Tensor<T> pred_original_sample;  // the (clipped, when clip_sample) predicted x0
};

// One step on whole tensors. When the step draws noise, it is `variance_noise` when given (same shape as
// sample), else one randn per element (in T, in element order) from `generator`; giving both, or
// neither, is an error. A step that draws no noise touches neither.
template <class T>
SchedulerStepOutput<T> apply_reverse_step(const ReverseStepRule& rule, const ReverseStepFactors& f,
                                          const Tensor<T>& model_output, const Tensor<T>& sample,
                                          Generator* generator, const Tensor<T>* variance_noise, const char* op) {
  static_assert(std::is_floating_point_v<T>, "a reverse step needs a floating-point tensor");
  detail::check_same_shape(model_output, "model_output", sample, "sample", op);
  Tensor<T> noise;
  if (f.draws_noise) {
    FOREDIFF_CHECK(!(generator && variance_noise), op, ": give either a generator or variance_noise, not both");
    FOREDIFF_CHECK(generator || variance_noise, op, ": this step adds noise (std ", f.noise_std,
                   ") and needs a generator or variance_noise");
    if (variance_noise) {
      detail::check_same_shape(*variance_noise, "variance_noise", sample, "sample", op);
      noise = variance_noise->contiguous();
    } else {
      noise = Tensor<T>::randn(sample.shape(), *generator);
    }
  }
  const Tensor<T> m = model_output.contiguous(), x = sample.contiguous();
  SchedulerStepOutput<T> out{Tensor<T>::uninitialized(sample.shape()), Tensor<T>::uninitialized(sample.shape())};
  const T* pm = m.data();
  const T* px = x.data();
  const T* pn = f.draws_noise ? noise.data() : nullptr;
  T* prev = out.prev_sample.data();
  T* x0 = out.pred_original_sample.data();
  for (int64_t i = 0; i < x.numel(); ++i) prev[i] = reverse_step_value(rule, f, px[i], pm[i], pn ? pn[i] : T(0), &x0[i]);
  return out;
}

// A whole sampling loop, as the policy and the inference plan run it: for each step, the model's time
// input (the value its step embedding encodes: the integer timestep for DDPM and DDIM, any real value for
// a continuous-time sampler) and the step's factors.
struct SamplingSchedule {
  ReverseStepRule rule;
  std::vector<double> times;
  std::vector<ReverseStepFactors> factors;
  size_t size() const { return times.size(); }
  bool draws_noise() const {
    for (const ReverseStepFactors& f : factors)
      if (f.draws_noise) return true;
    return false;
  }
};

namespace detail {
// What DDIMScheduler and DDPMScheduler share around their own step_factors: step() (the checks, then the
// factors applied) and the sampling loop over their current timesteps.
template <class Scheduler, class T>
SchedulerStepOutput<T> scheduler_step(const Scheduler& s, const char* op, const Tensor<T>& model_output,
                                      int64_t timestep, const Tensor<T>& sample, Generator* generator,
                                      const Tensor<T>* variance_noise) {
  check_same_shape(model_output, "model_output", sample, "sample", op);
  check_timestep(s.schedule(), timestep, op);
  return apply_reverse_step(ReverseStepRule::of(s.config()), s.step_factors(timestep), model_output, sample,
                            generator, variance_noise, op);
}
template <class Scheduler>
SamplingSchedule sampling_schedule_of(const Scheduler& s) {
  SamplingSchedule out;
  out.rule = ReverseStepRule::of(s.config());
  for (int64_t t : s.timesteps()) {
    out.times.push_back(static_cast<double>(t));
    out.factors.push_back(s.step_factors(t));
  }
  return out;
}
}  // namespace detail

}  // namespace forediff
