// DDPMScheduler: the ancestral DDPM sampler of diffusers 0.11.1 (set_timesteps, step with fixed_small /
// fixed_small_log / fixed_large noise, add_noise, get_velocity) on forediff tensors. Tables float32,
// elementwise math in T. With fewer inference than training steps, the later diffusers rule is used.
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

class DDPMScheduler {
 public:
  explicit DDPMScheduler(const SchedulerConfig& config = SchedulerConfig{})
      : config_(config), schedule_((config.validate(), config.make_schedule())) {
    set_timesteps(config_.num_train_timesteps);
  }

  const SchedulerConfig& config() const { return config_; }
  const NoiseSchedule& schedule() const { return schedule_; }
  const std::vector<int64_t>& timesteps() const { return timesteps_; }
  int64_t num_inference_steps() const { return num_inference_steps_; }
  int64_t step_ratio() const { return config_.num_train_timesteps / num_inference_steps_; }

  // diffusers 0.11.1: n = min(N, n); timesteps = arange(0, N, N // n) reversed. That grid can hold more
  // than n entries when n does not divide N (e.g. N 100, n 30 gives 34); steps_offset is not applied.
  void set_timesteps(int64_t n) {
    const int64_t N = config_.num_train_timesteps;
    FOREDIFF_CHECK(n >= 1, "DDPMScheduler::set_timesteps: num_inference_steps must be >= 1, got ", n);
    n = std::min(N, n);
    num_inference_steps_ = n;
    const int64_t ratio = N / n;
    std::vector<int64_t> ts;
    for (int64_t t = 0; t < N; t += ratio) ts.push_back(t);
    timesteps_.assign(ts.rbegin(), ts.rend());
  }

  // The standard deviation the step multiplies its noise by at `timestep` (0 is never used: t = 0
  // adds no noise), in float.
  float noise_std(int64_t timestep) const {
    detail::check_timestep(schedule_, timestep, "DDPMScheduler::noise_std");
    const Coefficients c = coefficients(timestep);
    const float variance = (1.0f - c.a_prev) / (1.0f - c.a_t) * c.beta_t;
    switch (config_.variance_type) {
      case VarianceType::FixedSmall:
        return std::sqrt(std::max(variance, 1e-20f));
      case VarianceType::FixedSmallLog:
        return std::exp(0.5f * std::log(std::max(variance, 1e-20f)));
      case VarianceType::FixedLarge:
      default:
        return std::sqrt(c.beta_t);
    }
  }

  // The factors of the ancestral step at `timestep`: x_prev = coeff_x0 x0 + coeff_x sample + noise_std z
  // (the posterior mean of DDPM eq. 7), no noise at timestep 0.
  ReverseStepFactors step_factors(int64_t timestep) const {
    detail::check_timestep(schedule_, timestep, "DDPMScheduler::step_factors");
    const Coefficients c = coefficients(timestep);
    const float b_t = 1.0f - c.a_t, b_prev = 1.0f - c.a_prev;
    ReverseStepFactors f;
    f.sqrt_a = std::sqrt(c.a_t);
    f.sqrt_b = std::sqrt(b_t);
    f.coeff_x0 = (std::sqrt(c.a_prev) * c.beta_t) / b_t;
    f.coeff_x = std::sqrt(c.alpha_t) * b_prev / b_t;
    f.draws_noise = timestep > 0;
    f.noise_std = f.draws_noise ? noise_std(timestep) : 0.0f;
    return f;
  }

  // The sampling loop over the current timesteps.
  SamplingSchedule sampling_schedule() const {
    return detail::sampling_schedule_of(*this);
  }

  // One ancestral step from `timestep` to timestep - step_ratio. For timestep > 0 the noise is
  // `variance_noise` when given, else drawn from `generator` (randn in T); one of them is required
  // then, and both together are an error. timestep 0 adds no noise and draws nothing.
  template <class T>
  SchedulerStepOutput<T> step(const Tensor<T>& model_output, int64_t timestep, const Tensor<T>& sample,
                              Generator* generator = nullptr,
                              const Tensor<T>* variance_noise = nullptr) const {
    return detail::scheduler_step(*this, "DDPMScheduler::step", model_output, timestep, sample, generator,
                                  variance_noise);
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
  struct Coefficients {
    float a_t, a_prev, beta_t, alpha_t;
  };
  // With every training step in use (step_ratio 1) these are 0.11.1's betas[t] and alphas[t]; otherwise
  // beta and alpha of the jump t -> t - step_ratio, from the ratio of cumulative products (0.11.1 still
  // stepped to t - 1 there, which does not denoise; later diffusers does this).
  Coefficients coefficients(int64_t t) const {
    const int64_t prev = t - step_ratio();
    Coefficients c;
    c.a_t = schedule_.alphas_cumprod[static_cast<size_t>(t)];
    c.a_prev = prev >= 0 ? schedule_.alphas_cumprod[static_cast<size_t>(prev)] : 1.0f;
    if (prev == t - 1) {
      c.beta_t = schedule_.betas[static_cast<size_t>(t)];
      c.alpha_t = schedule_.alphas[static_cast<size_t>(t)];
    } else {
      c.alpha_t = c.a_t / c.a_prev;
      c.beta_t = 1.0f - c.alpha_t;
    }
    return c;
  }

  SchedulerConfig config_;
  NoiseSchedule schedule_;
  int64_t num_inference_steps_ = 0;
  std::vector<int64_t> timesteps_;
};

}  // namespace forediff
