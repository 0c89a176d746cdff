// Which steps of an evaluation episode make it a success (envs/rollout.hpp's evaluate_policy); a
// registered task may name the rule its benchmark's runner uses (EnvEntry::evaluation_success_counting).
#pragma once

#include "forediff/core/enum_names.hpp"

namespace forediff {

enum class SuccessCounting {
  // DP3's runner: MultiStepWrapper hands back the info of the last n_obs_steps steps of each executed
  // chunk only, so a success counts when it holds in one of those (steps 7-8 of an 8-step chunk; the
  // last steps before the episode ended, where it ended inside a chunk).
  kLastObservedSteps,
  // Any step of the episode.
  kAnyStep,
  // DP3's Adroit runner: the episode runs until the environment says done, and scores the mean of the
  // success flags of its last n_obs_steps steps (0, 1/2 or 1 for two observation steps).
  kFinalSteps,
};
inline constexpr detail::EnumNames<SuccessCounting, 3> kSuccessCountingNames{
    {{SuccessCounting::kLastObservedSteps, "last_observed_steps"},
     {SuccessCounting::kAnyStep, "any_step"},
     {SuccessCounting::kFinalSteps, "final_steps"}}};

}  // namespace forediff
