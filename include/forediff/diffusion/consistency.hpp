// Consistency models on a diffusion schedule, as ManiCM distils and samples them (ManiCM-fast/ManiCM at
// f45a619: train_cm.py for the distillation, policy/dp3.py with diffusers 0.24.0's LCMScheduler for
// sampling).
//
// The student f(x, t) = c_skip(t) x + c_out(t) F(x, t) is a consistency function: c_skip(0) = 1,
// c_out(0) = 0, with c_skip(t) = sd^2 / ((s t)^2 + sd^2), c_out(t) = s t / sqrt((s t)^2 + sd^2) (sd =
// sigma_data, s = timestep_scaling). Distillation (models/consistency_distillation.hpp) draws one of the
// DDIM solver's start timesteps n = (k + 1) T / K - 1, k ~ U{0..K-1}, noises the data to x_n, lets the
// teacher take one DDIM step to m = max(n - T / K, 0) and pulls f_student(x_n, n) towards the target
// network's f_target(x_m, m). Sampling (LCM) runs the student from pure noise at the timesteps picked
// from LCM's origin grid (T / original_inference_steps apart), re-noising between steps.
#pragma once

#include <cmath>
#include <cstdint>
#include <ostream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/core/enum_names.hpp"
#include "forediff/core/error.hpp"
#include "forediff/diffusion/reverse_step.hpp"
#include "forediff/diffusion/schedule.hpp"
#include "forediff/diffusion/scheduler_config.hpp"
#include "forediff/io/json.hpp"

namespace forediff {

// What the DDIM solver step of the distillation takes as its noise estimate. ManiCM's ddim_step is given
// the teacher's raw output, which for prediction type "sample" is its x0 (so x_m is a rescaled, noise-free
// x0); "epsilon" derives the noise from the teacher's prediction as a DDIM step would.
enum class SolverNoise { kModelOutput, kEpsilon };
inline constexpr detail::EnumNames<SolverNoise, 2> kSolverNoiseNames{
    {{SolverNoise::kModelOutput, "model_output"}, {SolverNoise::kEpsilon, "epsilon"}}};
inline std::ostream& operator<<(std::ostream& os, SolverNoise n) { return os << detail::name_of(kSolverNoiseNames, n); }

// The DDIM solver's timesteps (k + 1) T / K - 1 for k = 0..K-1 (ManiCM's and SDM Policy's Solver class:
// [9, 19, ..., 99] for T = 100, K = 10).
inline std::vector<int64_t> ddim_solver_timesteps(int64_t num_train_timesteps, int64_t solver_steps) {
  std::vector<int64_t> out;
  const int64_t stride = num_train_timesteps / solver_steps;
  for (int64_t k = 1; k <= solver_steps; ++k) out.push_back(k * stride - 1);
  return out;
}

// The `consistency` object of a policy config (ManiCM's defaults).
struct ConsistencyConfig {
  int64_t solver_steps = 10;               // K: the DDIM solver's timesteps, T / K apart
  int64_t original_inference_steps = 50;   // LCM's origin grid
  double timestep_scaling = 10.0;          // s in c_skip / c_out
  double sigma_data = 0.5;
  double target_ema_decay = 0.95;          // the target network's EMA, every step
  SolverNoise solver_noise = SolverNoise::kModelOutput;  // as released

  void validate(int64_t num_train_timesteps) const {
    FOREDIFF_CHECK(solver_steps >= 1 && solver_steps <= num_train_timesteps && num_train_timesteps % solver_steps == 0,
                   "config.consistency.solver_steps: must divide noise_scheduler.num_train_timesteps = ",
                   num_train_timesteps, ", got ", solver_steps);
    FOREDIFF_CHECK(original_inference_steps >= 1 && original_inference_steps <= num_train_timesteps,
                   "config.consistency.original_inference_steps: must lie in [1, num_train_timesteps = ",
                   num_train_timesteps, "], got ", original_inference_steps);
    FOREDIFF_CHECK(std::isfinite(timestep_scaling) && timestep_scaling > 0,
                   "config.consistency.timestep_scaling: must be positive, got ", timestep_scaling);
    FOREDIFF_CHECK(std::isfinite(sigma_data) && sigma_data > 0, "config.consistency.sigma_data: must be positive, got ",
                   sigma_data);
    FOREDIFF_CHECK(std::isfinite(target_ema_decay) && target_ema_decay >= 0 && target_ema_decay <= 1,
                   "config.consistency.target_ema_decay: must lie in [0, 1], got ", target_ema_decay);
  }

  nlohmann::json to_json() const {
    return {{"solver_steps", solver_steps},
            {"original_inference_steps", original_inference_steps},
            {"timestep_scaling", timestep_scaling},
            {"sigma_data", sigma_data},
            {"target_ema_decay", target_ema_decay},
            {"solver_noise", detail::name_of(kSolverNoiseNames, solver_noise)}};
  }

  static ConsistencyConfig from_json(const nlohmann::json& j, ConsistencyConfig base) {
    const std::string ctx = "config.consistency";
    FOREDIFF_CHECK(j.is_object(), ctx, ": expected a JSON object, got ", j.type_name());
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string& k = it.key();
      const nlohmann::json& v = it.value();
      if (k == "solver_steps") base.solver_steps = detail::json_convert<int64_t>(v, k, ctx);
      else if (k == "original_inference_steps") base.original_inference_steps = detail::json_convert<int64_t>(v, k, ctx);
      else if (k == "timestep_scaling") base.timestep_scaling = detail::json_convert<double>(v, k, ctx);
      else if (k == "sigma_data") base.sigma_data = detail::json_convert<double>(v, k, ctx);
      else if (k == "target_ema_decay") base.target_ema_decay = detail::json_convert<double>(v, k, ctx);
      else if (k == "solver_noise")
        base.solver_noise = detail::parse_name(kSolverNoiseNames, detail::json_convert<std::string>(v, k, ctx),
                                               ctx + ".solver_noise");
      else
        fail("config.consistency.", k, ": unknown key (known: solver_steps, original_inference_steps, "
             "timestep_scaling, sigma_data, target_ema_decay, solver_noise)");
    }
    return base;
  }

  // The boundary scalings at timestep t (the distillation and LCM take them in float32, as ManiCM and
  // diffusers compute them from integer timesteps).
  template <class T>
  T c_skip(T t) const {
    const T st = t * static_cast<T>(timestep_scaling), sd = static_cast<T>(sigma_data);
    return sd * sd / (st * st + sd * sd);
  }
  template <class T>
  T c_out(T t) const {
    const T st = t * static_cast<T>(timestep_scaling), sd = static_cast<T>(sigma_data);
    return st / std::sqrt(st * st + sd * sd);
  }

  // The solver's start timesteps (k + 1) T / K - 1 for k = 0..K-1.
  std::vector<int64_t> solver_timesteps(int64_t num_train_timesteps) const {
    return ddim_solver_timesteps(num_train_timesteps, solver_steps);
  }

  // LCM's sampling timesteps: origin grid (i + 1) T / original - 1 reversed, `steps` evenly spaced picks
  // (floor of linspace(0, original, steps, endpoint=False)), e.g. [99] for one step and [99, 75, 49, 25]
  // for four at T = 100, original 50.
  std::vector<int64_t> lcm_timesteps(int64_t num_train_timesteps, int64_t steps) const {
    FOREDIFF_CHECK(steps >= 1 && steps <= original_inference_steps, "consistency sampler: ", steps,
                   " steps do not fit the origin grid of ", original_inference_steps, " (original_inference_steps)");
    const int64_t k = num_train_timesteps / original_inference_steps;
    std::vector<int64_t> out;
    for (int64_t i = 0; i < steps; ++i) {
      const int64_t idx = static_cast<int64_t>(std::floor(static_cast<double>(i) * static_cast<double>(original_inference_steps) /
                                                          static_cast<double>(steps)));
      out.push_back((original_inference_steps - idx) * k - 1);
    }
    return out;
  }
};

// LCM sampling as a sampling schedule: at timestep t the model output gives x0 (by the prediction type,
// clipped with clip_sample), the consistency output is d = c_out(t) x0 + c_skip(t) x, and every step but
// the last re-noises it to the next timestep t': x' = sqrt(abar_t') d + sqrt(1 - abar_t') z.
inline SamplingSchedule lcm_schedule(const SchedulerConfig& sc, const ConsistencyConfig& cc, int64_t steps) {
  const NoiseSchedule ns = sc.make_schedule();
  const std::vector<int64_t> ts = cc.lcm_timesteps(sc.num_train_timesteps, steps);
  SamplingSchedule s;
  s.rule = ReverseStepRule{sc.prediction_type, false, sc.clip_sample};
  for (size_t i = 0; i < ts.size(); ++i) {
    const int64_t t = ts[i];
    const float abar = ns.alphas_cumprod[static_cast<size_t>(t)];
    ReverseStepFactors f;
    f.sqrt_a = std::sqrt(abar);
    f.sqrt_b = std::sqrt(1.0f - abar);
    const float skip = cc.c_skip(static_cast<float>(t)), out = cc.c_out(static_cast<float>(t));
    if (i + 1 == ts.size()) {
      f.coeff_x0 = out;
      f.coeff_x = skip;
    } else {
      const float abar_next = ns.alphas_cumprod[static_cast<size_t>(ts[i + 1])];
      f.coeff_x0 = std::sqrt(abar_next) * out;
      f.coeff_x = std::sqrt(abar_next) * skip;
      f.noise_std = std::sqrt(1.0f - abar_next);
      f.draws_noise = true;
    }
    s.times.push_back(static_cast<double>(t));
    s.factors.push_back(f);
  }
  return s;
}

}  // namespace forediff
