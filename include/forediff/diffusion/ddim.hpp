// DDIMScheduler: diffusers 0.11.1's DDIM sampler (set_timesteps, step, add_noise, get_velocity) on
// forediff tensors, with the 0.11.1 direction term (legacy_sample_direction, the update the published
// DP3 / ForeDiffusion results used) or the corrected one. Tables float32, elementwise math in T.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "forediff/core/rng.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/diffusion/noising.hpp"
#include "forediff/diffusion/schedule.hpp"
#include "forediff/diffusion/scheduler_config.hpp"

namespace forediff {

template <class T>
struct SchedulerStepOutput {
  Tensor<T> prev_sample;           // x_{t_prev}, the next input of the denoising loop
  Tensor<T> pred_original_sample;  // the (clipped, when clip_sample) predicted x0
};

class DDIMScheduler {
 public:
  explicit DDIMScheduler(const SchedulerConfig& config = SchedulerConfig{})
      : config_(config), schedule_((config.validate(), config.make_schedule())) {
    final_alpha_cumprod_ = config_.set_alpha_to_one ? 1.0f : schedule_.alphas_cumprod[0];
    // Before set_timesteps, the timesteps are every training step in decreasing order (as diffusers).
    for (int64_t t = config_.num_train_timesteps - 1; t >= 0; --t) timesteps_.push_back(t);
  }

  const SchedulerConfig& config() const { return config_; }
  const NoiseSchedule& schedule() const { return schedule_; }
  const std::vector<int64_t>& timesteps() const { return timesteps_; }
  int64_t num_inference_steps() const { return num_inference_steps_; }
  // Training steps between two inference timesteps: num_train_timesteps // num_inference_steps.
  int64_t step_ratio() const {
    FOREDIFF_CHECK(num_inference_steps_ > 0, "DDIMScheduler: call set_timesteps before stepping");
    return config_.num_train_timesteps / num_inference_steps_;
  }

  // diffusers 0.11.1: step_ratio = N // n; timesteps = round(arange(n) * step_ratio) reversed, +
  // steps_offset.
  void set_timesteps(int64_t n) {
    const int64_t N = config_.num_train_timesteps;
    FOREDIFF_CHECK(n >= 1 && n <= N, "DDIMScheduler::set_timesteps: num_inference_steps must lie in [1, ", N,
                   "], got ", n);
    const int64_t ratio = N / n;
    FOREDIFF_CHECK((n - 1) * ratio + config_.steps_offset < N,
                   "DDIMScheduler::set_timesteps: the first timestep ",
                   (n - 1) * ratio + config_.steps_offset, " (with steps_offset ", config_.steps_offset,
                   ") is outside [0, ", N, ")");
    num_inference_steps_ = n;
    timesteps_.clear();
    for (int64_t i = n - 1; i >= 0; --i) timesteps_.push_back(i * ratio + config_.steps_offset);
  }

  // abar at a previous timestep: alphas_cumprod[prev], or final_alpha_cumprod past the end.
  float alpha_prod_prev(int64_t prev_timestep) const {
    return prev_timestep >= 0 ? schedule_.alphas_cumprod[static_cast<size_t>(prev_timestep)]
                              : final_alpha_cumprod_;
  }

  // sigma_t^2 / eta^2 of DDIM eq. 16: (1 - abar_prev) / (1 - abar_t) * (1 - abar_t / abar_prev), in float.
  float variance(int64_t timestep, int64_t prev_timestep) const {
    detail::check_timestep(schedule_, timestep, "DDIMScheduler::variance");
    FOREDIFF_CHECK(prev_timestep < config_.num_train_timesteps, "DDIMScheduler::variance: prev_timestep ",
                   prev_timestep, " is not below num_train_timesteps ", config_.num_train_timesteps);
    const float a_t = schedule_.alphas_cumprod[static_cast<size_t>(timestep)];
    const float a_prev = alpha_prod_prev(prev_timestep);
    const float b_t = 1.0f - a_t;
    const float b_prev = 1.0f - a_prev;
    return (b_prev / b_t) * (1.0f - a_t / a_prev);
  }

  // One reverse step from `timestep` to timestep - step_ratio. With eta > 0 the added noise is
  // `variance_noise` when given (same shape as sample), else drawn from `generator` (one randn per
  // element, in T); giving both, or neither, is an error.
  template <class T>
  SchedulerStepOutput<T> step(const Tensor<T>& model_output, int64_t timestep, const Tensor<T>& sample,
                              Generator* generator = nullptr,
                              const Tensor<T>* variance_noise = nullptr) const {
    static_assert(std::is_floating_point_v<T>, "DDIMScheduler::step needs a floating-point tensor");
    const char* op = "DDIMScheduler::step";
    FOREDIFF_CHECK(num_inference_steps_ > 0, op, ": call set_timesteps before stepping");
    detail::check_same_shape(model_output, "model_output", sample, "sample", op);
    detail::check_timestep(schedule_, timestep, op);
    const int64_t prev_timestep = timestep - step_ratio();

    // Scalar coefficients in float, as diffusers computes them on 0-d float32 tensors.
    const float a_t = schedule_.alphas_cumprod[static_cast<size_t>(timestep)];
    const float a_prev = alpha_prod_prev(prev_timestep);
    const float b_t = 1.0f - a_t;
    const float var = variance(timestep, prev_timestep);
    const float std_dev = static_cast<float>(config_.eta) * std::sqrt(var);
    const float dir_coeff = std::sqrt(1.0f - a_prev - std_dev * std_dev);
    const T sqrt_a = static_cast<T>(std::sqrt(a_t));
    const T sqrt_b = static_cast<T>(std::sqrt(b_t));
    const T sqrt_a_prev = static_cast<T>(std::sqrt(a_prev));
    const T c_dir = static_cast<T>(dir_coeff);
    const T c_noise = static_cast<T>(std_dev);

    Tensor<T> noise;
    const bool add_noise_term = config_.eta > 0;
    if (add_noise_term) {
      FOREDIFF_CHECK(!(generator && variance_noise), op,
                     ": give either a generator or variance_noise, not both");
      FOREDIFF_CHECK(generator || variance_noise, op, ": eta = ", config_.eta,
                     " > 0 needs a generator or variance_noise");
      if (variance_noise) {
        detail::check_same_shape(*variance_noise, "variance_noise", sample, "sample", op);
        noise = variance_noise->contiguous();
      } else {
        noise = Tensor<T>::randn(sample.shape(), *generator);
      }
    }

    const Tensor<T> m = model_output.contiguous(), x = sample.contiguous();
    SchedulerStepOutput<T> out{Tensor<T>(sample.shape()), Tensor<T>(sample.shape())};
    const T* pm = m.data();
    const T* px = x.data();
    const T* pn = add_noise_term ? noise.data() : nullptr;
    T* prev = out.prev_sample.data();
    T* x0_out = out.pred_original_sample.data();
    const PredictionType pt = config_.prediction_type;
    const bool legacy = config_.legacy_sample_direction;
    const bool clip = config_.clip_sample;
    for (int64_t i = 0; i < x.numel(); ++i) {
      T x0, eps;
      switch (pt) {
        case PredictionType::Epsilon:
          x0 = (px[i] - sqrt_b * pm[i]) / sqrt_a;
          eps = pm[i];
          break;
        case PredictionType::Sample:
          x0 = pm[i];
          // 0.11.1 fed the raw model output (here x0) into the direction term.
          eps = legacy ? pm[i] : (px[i] - sqrt_a * x0) / sqrt_b;
          break;
        case PredictionType::VPrediction:
        default:
          x0 = sqrt_a * px[i] - sqrt_b * pm[i];
          eps = sqrt_a * pm[i] + sqrt_b * px[i];
          break;
      }
      if (clip) x0 = std::clamp(x0, T(-1), T(1));
      T p = sqrt_a_prev * x0 + c_dir * eps;
      if (add_noise_term) p = p + c_noise * pn[i];
      prev[i] = p;
      x0_out[i] = x0;
    }
    return out;
  }

  template <class T, class Timesteps>
  Tensor<T> add_noise(const Tensor<T>& original, const Tensor<T>& noise, const Timesteps& timesteps) const {
    return forediff::add_noise(schedule_, original, noise, timesteps);
  }
  template <class T, class Timesteps>
  Tensor<T> get_velocity(const Tensor<T>& sample, const Tensor<T>& noise, const Timesteps& timesteps) const {
    return forediff::get_velocity(schedule_, sample, noise, timesteps);
  }

 private:
  SchedulerConfig config_;
  NoiseSchedule schedule_;
  float final_alpha_cumprod_ = 1.0f;
  int64_t num_inference_steps_ = 0;
  std::vector<int64_t> timesteps_;
};

}  // namespace forediff
