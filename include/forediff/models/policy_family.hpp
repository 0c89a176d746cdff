// The zoo's policies as one family. A member is a combination of four parts:
//   - an observation encoder: the robot state alone, DP3's point-cloud encoder (plus the state MLP), or
//     diffusion_policy's image encoder (one ResNet-18 per camera, the state appended);
//   - a conditioning: the global condition G, optionally with ForeDiffusion's foresight head G_hat and
//     the residual blocks it enters;
//   - a generator: a diffusion sampler (the one the scheduler config names), FlowPolicy's flow,
//     ManiCM's consistency model or SDM Policy's score-distilled generator, run for num_inference_steps
//     steps (DiffusionPolicy::sampling_schedule turns it into the sampling loop);
//   - a training objective, the generator's own (denoising, consistency flow matching, consistency
//     distillation or score distillation from a teacher), plus L_cons wherever there is a foresight head.
// A config's "policy" names a member (PolicyKind); the policy, the trainer, the inference plan and the
// tools ask for the member's parts, never for its name. A new member is a row in policy_kinds() and,
// where it brings a new part, a case where that part is built.
#pragma once

#include <array>
#include <ostream>
#include <string>
#include <utility>

#include <nlohmann/json.hpp>

#include "forediff/core/enum_names.hpp"
#include "forediff/core/error.hpp"

namespace forediff {

enum class PolicyKind { kLowDim, kDp3, kForeDiffusion, kFlowPolicy, kManiCM, kSdm, kImage };

enum class ObservationKind {
  kLowDim,      // G = the n_obs_steps normalised states
  kPointCloud,  // G = DP3 encoder features (PointNet over the cloud + state MLP) of the n_obs_steps frames
  kImage,       // G = image encoder features (per camera, the normalised state appended) of the frames
};

// How actions are generated from noise: reverse diffusion with the noise_scheduler's sampler, the Euler
// integration of a learned velocity field (diffusion/flow_matching.hpp), a consistency model on the
// noise_scheduler's schedule, sampled by LCM (diffusion/consistency.hpp), or SDM Policy's generator, a
// U-Net whose output at a fixed timestep is an action sample, sampled in one call or by the
// noise_scheduler's sampler (diffusion/score_distilled.hpp).
enum class GeneratorKind { kDiffusion, kFlow, kConsistency, kScoreDistilled };

// The generator's training objective. A policy with a foresight head adds beta * MSE(G_hat, feature of
// frame n_obs_steps) to it (ForeDiffusion's L_cons) whatever its generator.
enum class TrainingObjective {
  kDenoising,                 // MSE between the U-Net output and the prediction type's target
  kConsistencyFlow,           // FlowPolicy's segment-wise consistency flow matching
  kConsistencyDistillation,   // ManiCM's distillation of a diffusion teacher (models/consistency_distillation.hpp)
  kScoreDistillation,         // SDM Policy's score and distribution matching (models/score_distillation.hpp)
};

inline TrainingObjective objective_of(GeneratorKind g) {
  switch (g) {
    case GeneratorKind::kFlow: return TrainingObjective::kConsistencyFlow;
    case GeneratorKind::kConsistency: return TrainingObjective::kConsistencyDistillation;
    case GeneratorKind::kScoreDistilled: return TrainingObjective::kScoreDistillation;
    case GeneratorKind::kDiffusion:
    default: return TrainingObjective::kDenoising;
  }
}

struct PolicyKindInfo {
  PolicyKind kind;
  const char* name;  // the config's "policy" value
  ObservationKind observation;
  bool foresight_head;
  GeneratorKind generator;  // the member's default (a config's "generator" may choose another, see PolicyConfig)
  const char* summary;
};

inline const std::array<PolicyKindInfo, 7>& policy_kinds() {
  static const std::array<PolicyKindInfo, 7> kinds{{
      {PolicyKind::kLowDim, "lowdim", ObservationKind::kLowDim, false, GeneratorKind::kDiffusion,
       "Diffusion Policy on the robot state only"},
      {PolicyKind::kDp3, "dp3", ObservationKind::kPointCloud, false, GeneratorKind::kDiffusion,
       "3D Diffusion Policy (DP3)"},
      {PolicyKind::kForeDiffusion, "foresight", ObservationKind::kPointCloud, true, GeneratorKind::kDiffusion,
       "ForeDiffusion: DP3 with the foresight head and the dual loss"},
      {PolicyKind::kFlowPolicy, "flowpolicy", ObservationKind::kPointCloud, false, GeneratorKind::kFlow,
       "FlowPolicy: DP3's encoder and U-Net trained by consistency flow matching, sampled in one Euler step"},
      {PolicyKind::kManiCM, "manicm", ObservationKind::kPointCloud, false, GeneratorKind::kConsistency,
       "ManiCM: a DP3 teacher distilled into a consistency model, sampled in one LCM step"},
      {PolicyKind::kSdm, "sdm", ObservationKind::kPointCloud, false, GeneratorKind::kScoreDistilled,
       "SDM Policy: a DP3 teacher distilled by score and distribution matching into a one-call generator"},
      {PolicyKind::kImage, "image", ObservationKind::kImage, false, GeneratorKind::kDiffusion,
       "Diffusion Policy on camera images: diffusion_policy's hybrid image policy (robomimic's encoder)"},
  }};
  return kinds;
}

inline const PolicyKindInfo& policy_kind_info(PolicyKind kind) {
  for (const PolicyKindInfo& k : policy_kinds())
    if (k.kind == kind) return k;
  fail("policy kind ", static_cast<int>(kind), " is not a member of the family");
}

inline const char* policy_kind_name(PolicyKind kind) { return policy_kind_info(kind).name; }

// The member a config's "policy" string names; an unknown name is an error listing the known ones.
inline PolicyKind parse_policy_kind(const std::string& name, const std::string& what = "config.policy") {
  std::string known;
  for (const PolicyKindInfo& k : policy_kinds()) {
    if (name == k.name) return k.kind;
    known += std::string(known.empty() ? "" : ", ") + k.name;
  }
  fail(what, ": unknown policy \"", name, "\" (expected one of ", known, ")");
}

inline std::ostream& operator<<(std::ostream& os, PolicyKind kind) { return os << policy_kind_name(kind); }
// Written as its name (reading goes through parse_policy_kind, which rejects unknown names).
inline void to_json(nlohmann::json& j, PolicyKind kind) { j = policy_kind_name(kind); }


// Where ForeDiffusion's G_hat enters the U-Net: "early" (the released code: every residual block sees
// [t | G | G_hat]), "mid" (the paper's text: down blocks [t | G], mid and up blocks [t | G | G_hat]) or
// "none" (G_hat is predicted and trained but not injected: the paper's ablation).
enum class ForesightInjection { kEarly, kMid, kNone };
inline constexpr detail::EnumNames<ForesightInjection, 3> kForesightInjectionNames{
    {{ForesightInjection::kEarly, "early"}, {ForesightInjection::kMid, "mid"}, {ForesightInjection::kNone, "none"}}};

inline const char* foresight_injection_name(ForesightInjection i) { return detail::name_of(kForesightInjectionNames, i); }
inline ForesightInjection parse_foresight_injection(const std::string& s,
                                                    const std::string& what = "config.foresight.injection") {
  return detail::parse_name(kForesightInjectionNames, s, what);
}
inline std::ostream& operator<<(std::ostream& os, ForesightInjection i) { return os << foresight_injection_name(i); }
inline void to_json(nlohmann::json& j, ForesightInjection i) { j = foresight_injection_name(i); }

// How L_cons is weighted over training: "fixed" (beta, as the released code applies it), "dynamic" (the
// paper's exponential ramp from beta_start to beta) or "none" (no L_cons).
enum class ForesightBetaSchedule { kFixed, kDynamic, kNone };
inline constexpr detail::EnumNames<ForesightBetaSchedule, 3> kForesightBetaScheduleNames{
    {{ForesightBetaSchedule::kFixed, "fixed"},
     {ForesightBetaSchedule::kDynamic, "dynamic"},
     {ForesightBetaSchedule::kNone, "none"}}};

inline const char* foresight_beta_schedule_name(ForesightBetaSchedule s) {
  return detail::name_of(kForesightBetaScheduleNames, s);
}
inline ForesightBetaSchedule parse_foresight_beta_schedule(
    const std::string& s, const std::string& what = "config.foresight.beta_schedule") {
  return detail::parse_name(kForesightBetaScheduleNames, s, what);
}
inline std::ostream& operator<<(std::ostream& os, ForesightBetaSchedule s) {
  return os << foresight_beta_schedule_name(s);
}
inline void to_json(nlohmann::json& j, ForesightBetaSchedule s) { j = foresight_beta_schedule_name(s); }

// A config's "generator".
inline constexpr detail::EnumNames<GeneratorKind, 4> kGeneratorKindNames{{{GeneratorKind::kDiffusion, "diffusion"},
                                                                         {GeneratorKind::kFlow, "flow"},
                                                                         {GeneratorKind::kConsistency, "consistency"},
                                                                         {GeneratorKind::kScoreDistilled, "score_distilled"}}};

inline const char* generator_kind_name(GeneratorKind g) { return detail::name_of(kGeneratorKindNames, g); }
inline GeneratorKind parse_generator_kind(const std::string& s, const std::string& what = "config.generator") {
  return detail::parse_name(kGeneratorKindNames, s, what);
}
inline std::ostream& operator<<(std::ostream& os, GeneratorKind g) { return os << generator_kind_name(g); }
inline void to_json(nlohmann::json& j, GeneratorKind g) { j = generator_kind_name(g); }

}  // namespace forediff
