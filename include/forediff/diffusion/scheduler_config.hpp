// SchedulerConfig: the `noise_scheduler` object of a policy checkpoint (docs/checkpoint_format.md),
// shared by the DDIM and DDPM schedulers, with strict JSON reading (unknown keys, unknown names and wrong
// types are errors naming the key) and writing (every key, so a file states which update rule it was
// made with).
#pragma once

#include <cmath>
#include <cstdint>
#include <string>

#include <nlohmann/json.hpp>

#include "forediff/core/checked_arithmetic.hpp"
#include "forediff/core/error.hpp"
#include "forediff/io/json.hpp"
#include "forediff/diffusion/schedule.hpp"

namespace forediff {

enum class SchedulerType { DDIM, DDPM };
// What the network predicts: the noise eps, the clean sample x0, or v = sqrt(abar) eps - sqrt(1-abar) x0.
enum class PredictionType { Epsilon, Sample, VPrediction };
// DDPM's posterior noise: fixed_small sigma^2 = (1-abar_prev)/(1-abar_t) beta_t (clamped at 1e-20),
// fixed_small_log the same through exp(0.5 log), fixed_large sigma^2 = beta_t.
enum class VarianceType { FixedSmall, FixedSmallLog, FixedLarge };

inline const char* scheduler_type_name(SchedulerType t) { return t == SchedulerType::DDIM ? "ddim" : "ddpm"; }
inline const char* prediction_type_name(PredictionType p) {
  switch (p) {
    case PredictionType::Epsilon:
      return "epsilon";
    case PredictionType::Sample:
      return "sample";
    case PredictionType::VPrediction:
      return "v_prediction";
  }
  return "?";
}
inline const char* variance_type_name(VarianceType v) {
  switch (v) {
    case VarianceType::FixedSmall:
      return "fixed_small";
    case VarianceType::FixedSmallLog:
      return "fixed_small_log";
    case VarianceType::FixedLarge:
      return "fixed_large";
  }
  return "?";
}

inline SchedulerType parse_scheduler_type(const std::string& s) {
  if (s == "ddim") return SchedulerType::DDIM;
  if (s == "ddpm") return SchedulerType::DDPM;
  fail("noise_scheduler.type: unknown scheduler \"", s, "\" (expected ddim or ddpm)");
}
inline PredictionType parse_prediction_type(const std::string& s) {
  if (s == "epsilon") return PredictionType::Epsilon;
  if (s == "sample") return PredictionType::Sample;
  if (s == "v_prediction") return PredictionType::VPrediction;
  fail("noise_scheduler.prediction_type: unknown prediction type \"", s,
       "\" (expected epsilon, sample or v_prediction)");
}
inline VarianceType parse_variance_type(const std::string& s) {
  if (s == "fixed_small") return VarianceType::FixedSmall;
  if (s == "fixed_small_log") return VarianceType::FixedSmallLog;
  if (s == "fixed_large") return VarianceType::FixedLarge;
  fail("noise_scheduler.variance_type: unknown variance type \"", s,
       "\" (expected fixed_small, fixed_small_log or fixed_large)");
}

// Defaults are DP3's / ForeDiffusion's settings (config/dp3.yaml) except legacy_sample_direction,
// which defaults to the corrected DDIM update for new training; SchedulerConfig::dp3_published()
// reproduces the published checkpoints. Keys a scheduler type does not use (eta and
// legacy_sample_direction for ddpm, variance_type for ddim) are kept and written but have no effect.
struct SchedulerConfig {
  SchedulerType type = SchedulerType::DDIM;
  int64_t num_train_timesteps = 100;
  BetaSchedule beta_schedule = BetaSchedule::SquaredCosCapV2;
  double beta_start = 0.0001;
  double beta_end = 0.02;
  bool clip_sample = true;       // clamp the predicted x0 to [-1, 1]
  bool set_alpha_to_one = true;  // DDIM: abar_prev = 1 past the last step (else abar_0)
  int64_t steps_offset = 0;      // DDIM: added to every inference timestep
  PredictionType prediction_type = PredictionType::Sample;
  // DDIM: true = diffusers 0.11.1's direction term sqrt(1-abar_prev-sigma^2) * model_output, which for
  // prediction_type sample is the raw network output (x0) where eps belongs; false = the corrected
  // eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t) from the unclipped x0. Only `sample` differs.
  bool legacy_sample_direction = false;
  double eta = 0.0;                                       // DDIM: 0 deterministic, 1 DDPM-like
  VarianceType variance_type = VarianceType::FixedSmall;  // DDPM only

  // The configuration the published DP3 and ForeDiffusion results were sampled with.
  static SchedulerConfig dp3_published() {
    SchedulerConfig c;
    c.legacy_sample_direction = true;
    return c;
  }

  // Range checks on the values; from_json calls it, and so does every scheduler constructor.
  void validate() const {
    FOREDIFF_CHECK(num_train_timesteps >= 1, "noise_scheduler.num_train_timesteps: must be >= 1, got ",
                   num_train_timesteps);
    check_config_size(num_train_timesteps, "noise_scheduler.num_train_timesteps");
    FOREDIFF_CHECK(std::isfinite(beta_start) && std::isfinite(beta_end) && beta_start > 0 && beta_end > 0 &&
                       beta_start < 1 && beta_end < 1,
                   "noise_scheduler.beta_start/beta_end: must lie in (0, 1), got ", beta_start, " and ",
                   beta_end);
    FOREDIFF_CHECK(steps_offset >= 0 && steps_offset < num_train_timesteps,
                   "noise_scheduler.steps_offset: must lie in [0, num_train_timesteps = ",
                   num_train_timesteps, "), got ", steps_offset);
    FOREDIFF_CHECK(std::isfinite(eta) && eta >= 0, "noise_scheduler.eta: must be a finite number >= 0, got ",
                   eta);
  }

  nlohmann::json to_json() const {
    return nlohmann::json{{"type", scheduler_type_name(type)},
                          {"num_train_timesteps", num_train_timesteps},
                          {"beta_schedule", beta_schedule_name(beta_schedule)},
                          {"beta_start", beta_start},
                          {"beta_end", beta_end},
                          {"clip_sample", clip_sample},
                          {"set_alpha_to_one", set_alpha_to_one},
                          {"steps_offset", steps_offset},
                          {"prediction_type", prediction_type_name(prediction_type)},
                          {"legacy_sample_direction", legacy_sample_direction},
                          {"eta", eta},
                          {"variance_type", variance_type_name(variance_type)}};
  }

  // Absent keys keep their values in `c` (by default the defaults above). Throws forediff::Error naming
  // the key for an unknown key, a value of the wrong JSON type, an unknown name or a value out of range.
  static SchedulerConfig from_json(const nlohmann::json& j) { return from_json(j, SchedulerConfig()); }
  static SchedulerConfig from_json(const nlohmann::json& j, SchedulerConfig c) {
    FOREDIFF_CHECK(j.is_object(), "noise_scheduler: expected a JSON object, got ", j.type_name());
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string& key = it.key();
      const nlohmann::json& v = it.value();
      auto want_string = [&]() -> std::string {
        FOREDIFF_CHECK(v.is_string(), "noise_scheduler.", key, ": expected a string, got ", v.type_name(),
                       " ", json_excerpt(v));
        return v.get<std::string>();
      };
      auto want_bool = [&]() {
        FOREDIFF_CHECK(v.is_boolean(), "noise_scheduler.", key, ": expected true or false, got ",
                       v.type_name(), " ", json_excerpt(v));
        return v.get<bool>();
      };
      auto want_int = [&]() {
        FOREDIFF_CHECK(v.is_number_integer(), "noise_scheduler.", key, ": expected an integer, got ",
                       v.type_name(), " ", json_excerpt(v));
        return v.get<int64_t>();
      };
      auto want_number = [&]() {
        FOREDIFF_CHECK(v.is_number(), "noise_scheduler.", key, ": expected a number, got ", v.type_name(),
                       " ", json_excerpt(v));
        return v.get<double>();
      };
      if (key == "type") {
        c.type = parse_scheduler_type(want_string());
      } else if (key == "num_train_timesteps") {
        c.num_train_timesteps = want_int();
      } else if (key == "beta_schedule") {
        const std::string name = want_string();
        FOREDIFF_CHECK(name == "linear" || name == "scaled_linear" || name == "squaredcos_cap_v2",
                       "noise_scheduler.beta_schedule: unknown schedule \"", name,
                       "\" (expected linear, scaled_linear or squaredcos_cap_v2)");
        c.beta_schedule = parse_beta_schedule(name);
      } else if (key == "beta_start") {
        c.beta_start = want_number();
      } else if (key == "beta_end") {
        c.beta_end = want_number();
      } else if (key == "clip_sample") {
        c.clip_sample = want_bool();
      } else if (key == "set_alpha_to_one") {
        c.set_alpha_to_one = want_bool();
      } else if (key == "steps_offset") {
        c.steps_offset = want_int();
      } else if (key == "prediction_type") {
        c.prediction_type = parse_prediction_type(want_string());
      } else if (key == "legacy_sample_direction") {
        c.legacy_sample_direction = want_bool();
      } else if (key == "eta") {
        c.eta = want_number();
      } else if (key == "variance_type") {
        c.variance_type = parse_variance_type(want_string());
      } else {
        fail("noise_scheduler: unknown key \"", key,
             "\" (known: type, num_train_timesteps, beta_schedule, beta_start, beta_end, clip_sample, "
             "set_alpha_to_one, steps_offset, prediction_type, legacy_sample_direction, eta, variance_type)");
      }
    }
    c.validate();
    return c;
  }

  NoiseSchedule make_schedule() const {
    return make_noise_schedule(beta_schedule, num_train_timesteps, beta_start, beta_end);
  }
};

}  // namespace forediff
