// DDIMScheduler: diffusers 0.11.1's DDIM sampler (set_timesteps, step_factors, step, add_noise,
// get_velocity) on forediff tensors, with the 0.11.1 direction term (legacy_sample_direction, the update
// the published DP3 / ForeDiffusion results used) or the corrected one. Tables float32, elementwise math
// in T; the update itself is reverse_step.hpp's.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "forediff/core/rng.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/diffusion/noising.hpp"
#include "forediff/diffusion/reverse_step.hpp"
#include "forediff/diffusion/schedule.hpp"
#include "forediff/diffusion/scheduler_config.hpp"

namespace forediff {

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

  // The factors of the step from `timestep` to timestep - step_ratio (DDIM eq. 12 with sigma_t = eta *
  // sqrt(variance)): x_prev = sqrt(abar_prev) x0 + sqrt(1 - abar_prev - sigma_t^2) eps + sigma_t z.
  ReverseStepFactors step_factors(int64_t timestep) const {
    const char* op = "DDIMScheduler::step_factors";
    FOREDIFF_CHECK(num_inference_steps_ > 0, op, ": call set_timesteps before stepping");
    detail::check_timestep(schedule_, timestep, op);
    const int64_t prev_timestep = timestep - step_ratio();
    // Scalar coefficients in float, as diffusers computes them on 0-d float32 tensors.
    const float a_t = schedule_.alphas_cumprod[static_cast<size_t>(timestep)];
    const float a_prev = alpha_prod_prev(prev_timestep);
    const float std_dev = static_cast<float>(config_.eta) * std::sqrt(variance(timestep, prev_timestep));
    ReverseStepFactors f;
    f.sqrt_a = std::sqrt(a_t);
    f.sqrt_b = std::sqrt(1.0f - a_t);
    f.coeff_x0 = std::sqrt(a_prev);
    f.coeff_eps = std::sqrt(1.0f - a_prev - std_dev * std_dev);
    f.noise_std = std_dev;
    f.draws_noise = config_.eta > 0;
    return f;
  }

  // The sampling loop over the current timesteps (set_timesteps first).
  SamplingSchedule sampling_schedule() const {
    return detail::sampling_schedule_of(*this);
  }

  // One reverse step from `timestep` to timestep - step_ratio. With eta > 0 the added noise is
  // `variance_noise` when given (same shape as sample), else drawn from `generator` (one randn per
  // element, in T); giving both, or neither, is an error.
  template <class T>
  SchedulerStepOutput<T> step(const Tensor<T>& model_output, int64_t timestep, const Tensor<T>& sample,
                              Generator* generator = nullptr,
                              const Tensor<T>* variance_noise = nullptr) const {
    const char* op = "DDIMScheduler::step";
    FOREDIFF_CHECK(num_inference_steps_ > 0, op, ": call set_timesteps before stepping");
    return detail::scheduler_step(*this, op, model_output, timestep, sample, generator, variance_noise);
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
