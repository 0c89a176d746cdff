// Beta schedules and the tables derived from them (betas, alphas, alphas_cumprod), computed as
// diffusers 0.11.1 computes them, in float32: linear and scaled_linear through torch.linspace's
// per-element rule, squaredcos_cap_v2 in double then rounded, cumulative product sequential in float.
#pragma once

#include <cmath>
#include <cstdint>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"

namespace forediff {

enum class BetaSchedule { Linear, ScaledLinear, SquaredCosCapV2 };

inline const char* beta_schedule_name(BetaSchedule s) {
  switch (s) {
    case BetaSchedule::Linear:
      return "linear";
    case BetaSchedule::ScaledLinear:
      return "scaled_linear";
    case BetaSchedule::SquaredCosCapV2:
      return "squaredcos_cap_v2";
  }
  return "?";
}

inline BetaSchedule parse_beta_schedule(const std::string& name) {
  if (name == "linear") return BetaSchedule::Linear;
  if (name == "scaled_linear") return BetaSchedule::ScaledLinear;
  if (name == "squaredcos_cap_v2") return BetaSchedule::SquaredCosCapV2;
  fail("beta_schedule: unknown schedule \"", name,
       "\" (expected linear, scaled_linear or squaredcos_cap_v2)");
}

// torch.linspace(start, end, steps, dtype=float32) by its per-element rule: the endpoints are rounded
// to float, step = (end - start) / (steps - 1) in float, element i is start + step*i for i < steps/2
// and end - step*(steps-1-i) otherwise. torch's vectorised CPU kernel (FMA, 8-wide chunks) can differ
// from this rule by 1 ulp in some elements; the rule is the portable definition.
inline std::vector<float> linspace_f32(double start, double end, int64_t steps) {
  FOREDIFF_CHECK(steps >= 1, "linspace_f32: steps must be >= 1, got ", steps);
  const float s = static_cast<float>(start), e = static_cast<float>(end);
  std::vector<float> out(static_cast<size_t>(steps));
  if (steps == 1) {
    out[0] = s;
    return out;
  }
  const float step = (e - s) / static_cast<float>(steps - 1);
  const int64_t half = steps / 2;
  for (int64_t i = 0; i < steps; ++i) {
    const float term = i < half ? step * static_cast<float>(i) : step * static_cast<float>(steps - i - 1);
    out[static_cast<size_t>(i)] = i < half ? s + term : e - term;
  }
  return out;
}

// The float32 tables every scheduler indexes by training timestep t in [0, num_train_timesteps).
struct NoiseSchedule {
  BetaSchedule schedule = BetaSchedule::SquaredCosCapV2;
  std::vector<float> betas;           // beta_t
  std::vector<float> alphas;          // 1 - beta_t
  std::vector<float> alphas_cumprod;  // prod_{s <= t} alpha_s (abar_t)

  int64_t size() const { return static_cast<int64_t>(betas.size()); }
};

// betas_for_alpha_bar of diffusers (Glide's cosine schedule): alpha_bar(x) = cos((x+0.008)/1.008*pi/2)^2,
// beta_i = min(1 - alpha_bar((i+1)/N) / alpha_bar(i/N), max_beta), in double, then rounded to float.
inline std::vector<float> betas_squaredcos_cap_v2(int64_t n, double max_beta = 0.999) {
  FOREDIFF_CHECK(n >= 1, "betas_squaredcos_cap_v2: num_train_timesteps must be >= 1, got ", n);
  auto alpha_bar = [](double time_step) {
    const double c = std::cos((time_step + 0.008) / 1.008 * 3.141592653589793 / 2);
    return c * c;
  };
  std::vector<float> betas(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i) {
    const double t1 = static_cast<double>(i) / static_cast<double>(n);
    const double t2 = static_cast<double>(i + 1) / static_cast<double>(n);
    const double beta = 1 - alpha_bar(t2) / alpha_bar(t1);
    betas[static_cast<size_t>(i)] = static_cast<float>(beta < max_beta ? beta : max_beta);
  }
  return betas;
}

// beta_start / beta_end are used by linear and scaled_linear only (squaredcos_cap_v2 ignores them,
// as diffusers does). alphas_cumprod is the sequential float product, as diffusers 0.11.1 computes it
// for DP3's schedule; torch 1.13's CPU cumprod accumulates in double and can differ by an ulp or two.
inline NoiseSchedule make_noise_schedule(BetaSchedule schedule, int64_t num_train_timesteps,
                                         double beta_start, double beta_end) {
  FOREDIFF_CHECK(num_train_timesteps >= 1, "make_noise_schedule: num_train_timesteps must be >= 1, got ",
                 num_train_timesteps);
  NoiseSchedule s;
  s.schedule = schedule;
  switch (schedule) {
    case BetaSchedule::Linear:
      s.betas = linspace_f32(beta_start, beta_end, num_train_timesteps);
      break;
    case BetaSchedule::ScaledLinear:
      FOREDIFF_CHECK(beta_start >= 0 && beta_end >= 0,
                     "make_noise_schedule: scaled_linear needs beta_start (", beta_start, ") and beta_end (",
                     beta_end, ") >= 0");
      s.betas = linspace_f32(std::sqrt(beta_start), std::sqrt(beta_end), num_train_timesteps);
      for (float& b : s.betas) b = b * b;
      break;
    case BetaSchedule::SquaredCosCapV2:
      s.betas = betas_squaredcos_cap_v2(num_train_timesteps);
      break;
  }
  s.alphas.resize(s.betas.size());
  s.alphas_cumprod.resize(s.betas.size());
  float acc = 1.0f;
  for (size_t i = 0; i < s.betas.size(); ++i) {
    FOREDIFF_CHECK(s.betas[i] > 0.0f && s.betas[i] < 1.0f,
                   "make_noise_schedule: ", beta_schedule_name(schedule), " gives beta_", i, " = ",
                   s.betas[i], ", outside (0, 1); check beta_start (", beta_start, ") and beta_end (",
                   beta_end, ")");
    s.alphas[i] = 1.0f - s.betas[i];
    acc = acc * s.alphas[i];
    s.alphas_cumprod[i] = acc;
  }
  return s;
}

}  // namespace forediff
