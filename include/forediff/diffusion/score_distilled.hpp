// SDM Policy's generator (BofangJia/SDM-Policy at f03ec47: SDM/train_sdm.py trains it, SDM/policy/dp3.py
// and SDM/config/dp3_sdm.yaml sample it): a U-Net G whose output at one fixed integer timestep (the
// number of training timesteps, one past the range the teacher was trained on) is read as an action
// sample x0. Its training, score distillation from a diffusion teacher, is models/score_distillation.hpp.
//
// Two samplers, a named switch (score_distillation.sampler):
//   "one_step"  (default) the one-step policy the paper describes: a = clamp(G(z, generator_timestep))
//               (the clamp is clip_sample's), one U-Net call;
//   "ddim"      the shipped config's rollouts: dp3_sdm.yaml sets use_consistency_model false, so the
//               rollouts during and after training run the noise_scheduler's DDIM on G for
//               num_inference_steps steps, as for the teacher.
#pragma once

#include <cmath>
#include <cstdint>
#include <ostream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/core/enum_names.hpp"
#include "forediff/core/error.hpp"
#include "forediff/io/json.hpp"
#include "forediff/diffusion/consistency.hpp"
#include "forediff/diffusion/reverse_step.hpp"
#include "forediff/diffusion/scheduler_config.hpp"

namespace forediff {

enum class ScoreDistilledSampler { kDdim, kOneStep };
inline constexpr detail::EnumNames<ScoreDistilledSampler, 2> kScoreDistilledSamplerNames{
    {{ScoreDistilledSampler::kDdim, "ddim"}, {ScoreDistilledSampler::kOneStep, "one_step"}}};
inline std::ostream& operator<<(std::ostream& os, ScoreDistilledSampler s) {
  return os << detail::name_of(kScoreDistilledSamplerNames, s);
}

// The `score_distillation` object of a policy config (SDM Policy's defaults; the two gradient switches
// are false as released, see models/score_distillation.hpp for what they change; the sampler is the
// one-step policy SDM is published as, the shipped 10-step rollout its switch).
struct ScoreDistillationConfig {
  int64_t generator_timestep = 100;     // the timestep G is queried at, in training and by "one_step"
  int64_t solver_steps = 10;            // K: the score timesteps are the DDIM solver's (k + 1) T / K - 1
  int64_t generator_every_epochs = 5;   // G is updated in the epochs e with e % this == 0
  ScoreDistilledSampler sampler = ScoreDistilledSampler::kOneStep;  // "ddim": the shipped rollouts
  bool detach_fake_score_target = false;     // x_g detached in the fake-score loss L_D
  bool isolate_generator_gradients = false;  // G's step takes L_G's gradient alone (L_D never reaches G)

  void validate(int64_t num_train_timesteps) const {
    FOREDIFF_CHECK(generator_timestep >= 0, "config.score_distillation.generator_timestep: must be >= 0, got ",
                   generator_timestep);
    FOREDIFF_CHECK(solver_steps >= 1 && solver_steps <= num_train_timesteps && num_train_timesteps % solver_steps == 0,
                   "config.score_distillation.solver_steps: must divide noise_scheduler.num_train_timesteps = ",
                   num_train_timesteps, ", got ", solver_steps);
    FOREDIFF_CHECK(generator_every_epochs >= 1, "config.score_distillation.generator_every_epochs: must be >= 1, got ",
                   generator_every_epochs);
  }

  bool updates_generator(int64_t epoch) const { return epoch % generator_every_epochs == 0; }

  nlohmann::json to_json() const {
    return {{"generator_timestep", generator_timestep},
            {"solver_steps", solver_steps},
            {"generator_every_epochs", generator_every_epochs},
            {"sampler", detail::name_of(kScoreDistilledSamplerNames, sampler)},
            {"detach_fake_score_target", detach_fake_score_target},
            {"isolate_generator_gradients", isolate_generator_gradients}};
  }

  static ScoreDistillationConfig from_json(const nlohmann::json& j, ScoreDistillationConfig base) {
    const std::string where = "config.score_distillation";
    FOREDIFF_CHECK(j.is_object(), where, ": expected a JSON object, got ", j.type_name());
    auto integer = [&](const nlohmann::json& v, const std::string& k) {
      FOREDIFF_CHECK(v.is_number_integer(), where, ".", k, ": expected an integer, got ", v.type_name(), " ", json_excerpt(v));
      return v.get<int64_t>();
    };
    auto boolean = [&](const nlohmann::json& v, const std::string& k) {
      FOREDIFF_CHECK(v.is_boolean(), where, ".", k, ": expected true or false, got ", v.type_name(), " ", json_excerpt(v));
      return v.get<bool>();
    };
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string& k = it.key();
      const nlohmann::json& v = it.value();
      if (k == "generator_timestep") base.generator_timestep = integer(v, k);
      else if (k == "solver_steps") base.solver_steps = integer(v, k);
      else if (k == "generator_every_epochs") base.generator_every_epochs = integer(v, k);
      else if (k == "sampler") {
        FOREDIFF_CHECK(v.is_string(), where, ".sampler: expected a string, got ", v.type_name());
        base.sampler = detail::parse_name(kScoreDistilledSamplerNames, v.get<std::string>(), where + ".sampler");
      } else if (k == "detach_fake_score_target") base.detach_fake_score_target = boolean(v, k);
      else if (k == "isolate_generator_gradients") base.isolate_generator_gradients = boolean(v, k);
      else
        fail(where, ".", k, ": unknown key (known: generator_timestep, solver_steps, generator_every_epochs, sampler, "
             "detach_fake_score_target, isolate_generator_gradients)");
    }
    return base;
  }

  // The score timesteps the distillation draws from.
  std::vector<int64_t> score_timesteps(int64_t num_train_timesteps) const {
    return ddim_solver_timesteps(num_train_timesteps, solver_steps);
  }
};

// The "one_step" sampler as a sampling schedule: one model call at generator_timestep, its output taken
// as x0 (clamped with clip_sample) and returned as the sample.
inline SamplingSchedule one_step_generator_schedule(const SchedulerConfig& sc, const ScoreDistillationConfig& c) {
  SamplingSchedule s;
  s.rule = ReverseStepRule{PredictionType::Sample, false, sc.clip_sample};
  ReverseStepFactors f;
  f.coeff_x0 = 1;
  s.times.push_back(static_cast<double>(c.generator_timestep));
  s.factors.push_back(f);
  return s;
}

}  // namespace forediff
