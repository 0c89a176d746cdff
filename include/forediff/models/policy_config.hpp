// PolicyConfig: the `config` JSON object of a policy checkpoint (docs/checkpoint_format.md), shared by
// every member of the policy family (policy_family.hpp). Reading is strict: unknown keys, wrong JSON
// types and sizes that do not fit give forediff::Error naming the key. Absent keys take the member's
// defaults (PolicyConfig::defaults_for): DP3's MetaWorld settings, for flowpolicy, manicm and sdm
// their lineage's horizon 4 (and one step for flowpolicy and manicm), and for image diffusion_policy's
// hybrid image policy (DDPM, 100 steps, epsilon).
#pragma once

#include <algorithm>
#include <cmath>
#include <initializer_list>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/core/checked_arithmetic.hpp"
#include "forediff/core/error.hpp"
#include "forediff/io/json.hpp"
#include "forediff/diffusion/consistency.hpp"
#include "forediff/diffusion/flow_matching.hpp"
#include "forediff/diffusion/score_distilled.hpp"
#include "forediff/diffusion/scheduler_config.hpp"
#include "forediff/models/policy_family.hpp"

namespace forediff {

// ForeDiffusion's foresight options (policy_family.hpp gives the meaning of each injection and schedule).
struct ForesightConfig {
  ForesightInjection injection = ForesightInjection::kEarly;
  double beta = 0.1;
  ForesightBetaSchedule beta_schedule = ForesightBetaSchedule::kFixed;
  double beta_start = 0.01;
  double ramp_epochs = 1000.0;
  bool detach_target = false;  // the released code does not detach the future feature

  // beta at a (fractional) epoch; the dynamic ramp is beta_start * (beta / beta_start)^(epoch /
  // ramp_epochs), capped at beta.
  double beta_at(double epoch) const {
    switch (beta_schedule) {
      case ForesightBetaSchedule::kNone: return 0.0;
      case ForesightBetaSchedule::kFixed: return beta;
      case ForesightBetaSchedule::kDynamic:
      default: {
        const double w = beta_start * std::pow(beta / beta_start, std::max(0.0, epoch) / ramp_epochs);
        return std::min(w, beta);
      }
    }
  }
};

// The image policy's encoders (models/image_encoder.hpp): robomimic's, with the spatial softmax (the
// hybrid image policy every diffusion_policy paper result uses), or diffusion_policy's MultiImageObsEncoder
// with ResNet-18's global average pooling.
enum class ImageEncoderType { kRobomimic, kMultiImage };
inline constexpr detail::EnumNames<ImageEncoderType, 2> kImageEncoderTypeNames{
    {{ImageEncoderType::kRobomimic, "robomimic"}, {ImageEncoderType::kMultiImage, "multi_image"}}};
inline const char* image_encoder_type_name(ImageEncoderType t) {
  return detail::name_of(kImageEncoderTypeNames, t);
}
inline std::ostream& operator<<(std::ostream& os, ImageEncoderType t) {
  return os << image_encoder_type_name(t);
}

// The image policy's `image` object: its cameras, the image size it takes and its encoder. Images reach
// the policy as [C, H, W] = shape (a dataset or renderer of another size is resized to it by area
// averaging, once: vision/image_resize.hpp); the encoder crops them to crop_shape, at random in training
// and at the centre in evaluation.
struct ImageConfig {
  std::vector<std::string> keys{"image"};   // the cameras: obs_encoder.obs_nets.<key> (robomimic)
  std::vector<int64_t> shape{3, 84, 84};    // [C, H, W], robomimic's image size
  std::vector<int64_t> crop_shape{76, 76};  // [H, W]
  ImageEncoderType encoder = ImageEncoderType::kRobomimic;
  int64_t num_kp = 32;        // robomimic's SpatialSoftmax keypoints
  int64_t feature_dim = 64;   // robomimic's Linear(2 num_kp, feature_dim)
  bool imagenet_norm = true;  // multi_image: ImageNet's mean and std after the crop, as upstream

  std::string key_list() const {
    std::string out;
    for (const std::string& k : keys) out += (out.empty() ? "" : ", ") + k;
    return out;
  }
  int64_t channels() const { return shape[0]; }
  int64_t height() const { return shape[1]; }
  int64_t width() const { return shape[2]; }
  // One camera's feature: robomimic's feature_dim, or ResNet-18's 512 average-pooled channels.
  int64_t camera_feature_dim() const { return encoder == ImageEncoderType::kRobomimic ? feature_dim : 512; }
  // The side of ResNet-18's feature map for a crop side L: its five stride-2 stages each halve a side,
  // rounding up, so ceil(L / 32) (models/resnet.hpp's resnet18_feature_size; tests hold the two equal).
  static int64_t feature_map_side(int64_t L) { return (L + 31) / 32; }
  // robomimic's spatial softmax places a side of n cells at linspace(-1, 1, n): a side of 1 is the single
  // position -1, so every keypoint's coordinate along it is that constant whatever the image shows. Both
  // sides need at least 2 cells (a crop of at least 33 x 33).
  static constexpr int64_t kMinKeypointMapSide = 2;

  void validate() const {
    FOREDIFF_CHECK(!keys.empty(), "config.image.keys: at least one camera is needed");
    for (size_t i = 0; i < keys.size(); ++i) {
      FOREDIFF_CHECK(!keys[i].empty() && keys[i].find('.') == std::string::npos && keys[i] != "agent_pos",
                     "config.image.keys: invalid camera key '", keys[i],
                     "' (non-empty, no '.', not agent_pos)");
      for (size_t j = 0; j < i; ++j)
        FOREDIFF_CHECK(keys[i] != keys[j], "config.image.keys: camera '", keys[i], "' given twice");
    }
    FOREDIFF_CHECK(shape.size() == 3, "config.image.shape: expected [C, H, W], got ", shape.size(),
                   " values");
    FOREDIFF_CHECK(crop_shape.size() == 2, "config.image.crop_shape: expected [H, W], got ",
                   crop_shape.size(), " values");
    for (int64_t d : shape) check_config_size(d, "config.image.shape");
    for (int64_t d : crop_shape) check_config_size(d, "config.image.crop_shape");
    check_config_size(num_kp, "config.image.num_kp");
    check_config_size(feature_dim, "config.image.feature_dim");
    FOREDIFF_CHECK(shape[0] > 0 && shape[1] > 0 && shape[2] > 0,
                   "config.image.shape: must be positive, got [", shape[0], ", ", shape[1], ", ", shape[2],
                   "]");
    FOREDIFF_CHECK(
        crop_shape[0] > 0 && crop_shape[1] > 0 && crop_shape[0] <= shape[1] && crop_shape[1] <= shape[2],
        "config.image.crop_shape: [", crop_shape[0], ", ", crop_shape[1],
        "] must be positive and fit the image ", shape[1], " x ", shape[2]);
    const int64_t map_h = feature_map_side(crop_shape[0]), map_w = feature_map_side(crop_shape[1]);
    const int64_t min_crop = 32 * (kMinKeypointMapSide - 1) + 1;
    FOREDIFF_CHECK(encoder != ImageEncoderType::kRobomimic ||
                       (map_h >= kMinKeypointMapSide && map_w >= kMinKeypointMapSide),
                   "config.image.crop_shape: [", crop_shape[0], ", ", crop_shape[1],
                   "] gives the spatial softmax a ", map_h, " x ", map_w,
                   " feature map, whose keypoints ignore the image along a side of 1; it needs at least ",
                   kMinKeypointMapSide, " x ", kMinKeypointMapSide, ", a crop of at least ", min_crop, " x ",
                   min_crop);
    FOREDIFF_CHECK(num_kp > 0 && feature_dim > 0,
                   "config.image.num_kp and feature_dim: must be positive, got ", num_kp, " and ",
                   feature_dim);
    FOREDIFF_CHECK(encoder != ImageEncoderType::kMultiImage || !imagenet_norm || shape[0] == 3,
                   "config.image.imagenet_norm: ImageNet normalisation needs 3 channels, the images have ",
                   shape[0]);
  }

  nlohmann::json to_json() const {
    nlohmann::json j{{"keys", keys},
                     {"shape", shape},
                     {"crop_shape", crop_shape},
                     {"encoder", image_encoder_type_name(encoder)}};
    if (encoder == ImageEncoderType::kRobomimic)
      j["num_kp"] = num_kp, j["feature_dim"] = feature_dim;
    else
      j["imagenet_norm"] = imagenet_norm;
    return j;
  }
};

// The conditioning part of a policy: what the U-Net's residual blocks receive besides the step embedding.
struct ConditioningSpec {
  int64_t global_cond_dim = 0;  // G
  bool foresight_head = false;  // G_hat is predicted from G (and trained by L_cons)
  int64_t foresight_dim = 0;    // the size of G_hat (one frame feature); 0 without the head
  ForesightInjection injection = ForesightInjection::kNone;  // where G_hat enters the U-Net
  bool injects() const { return foresight_head && injection != ForesightInjection::kNone; }
};

// The generator part: diffusion or flow, the diffusion sampler (meaningful for diffusion only) and the
// number of steps.
struct GeneratorSpec {
  GeneratorKind kind = GeneratorKind::kDiffusion;
  SchedulerType sampler = SchedulerType::DDIM;
  int64_t steps = 10;
};

struct PolicyParts {
  ObservationKind observation = ObservationKind::kPointCloud;
  ConditioningSpec conditioning;
  GeneratorSpec generator;
  TrainingObjective objective = TrainingObjective::kDenoising;
};

struct PolicyConfig {
  PolicyKind policy = PolicyKind::kDp3;
  int64_t horizon = 16, n_obs_steps = 2, n_action_steps = 8;
  int64_t action_dim = 4, state_dim = 9;
  bool use_pc_color = false;
  int64_t encoder_output_dim = 64;
  std::vector<int64_t> state_mlp_size{64, 64};
  std::vector<int64_t> down_dims{512, 1024, 2048};
  int64_t kernel_size = 5, n_groups = 8, diffusion_step_embed_dim = 128;
  bool cond_predict_scale = true;  // FiLM with scale and bias (false: additive bias only)
  int64_t num_inference_steps = 10;
  GeneratorKind generator = GeneratorKind::kDiffusion;
  SchedulerConfig noise_scheduler = SchedulerConfig::dp3_published();  // the diffusion generator's
  FlowMatchingConfig flow;                                              // the flow generator's
  ConsistencyConfig consistency;                                        // the consistency generator's
  ScoreDistillationConfig score_distillation;                           // the score-distilled generator's
  ForesightConfig foresight;
  ImageConfig image;  // the image member's

  // A member's config before any key is read. flowpolicy, manicm and sdm take their lineage's settings
  // (flowpolicy.yaml, dp3_cm.yaml, dp3_sdm.yaml): horizon 4 and n_obs_steps 2, one step for flowpolicy
  // (Euler), manicm (LCM) and sdm (one generator call; its shipped 10-step DDIM rollouts are
  // score_distillation.sampler "ddim"), and for flowpolicy the var_est head. Their n_action_steps 4 executes the 3
  // steps a horizon of 4 holds after the observed ones (action_pred[:, 1:5]), so 3 is what is set here.
  static PolicyConfig defaults_for(PolicyKind kind) {
    PolicyConfig c;
    c.policy = kind;
    c.generator = policy_kind_info(kind).generator;
    if (kind == PolicyKind::kImage) {
      // train_diffusion_unet_hybrid_workspace.yaml: DDPM, 100 steps, squaredcos_cap_v2, fixed_small,
      // clip_sample, epsilon, sampled in all 100 steps.
      c.noise_scheduler = SchedulerConfig();
      c.noise_scheduler.type = SchedulerType::DDPM;
      c.noise_scheduler.prediction_type = PredictionType::Epsilon;
    }
    c.num_inference_steps = c.default_inference_steps();
    if (kind == PolicyKind::kFlowPolicy || kind == PolicyKind::kManiCM || kind == PolicyKind::kSdm) {
      c.horizon = 4;
      c.n_action_steps = 3;
    }
    if (kind == PolicyKind::kFlowPolicy) c.flow.var_est_hidden_dim = 512;
    return c;
  }

  // The steps a generator samples in unless num_inference_steps says otherwise: 10 for a diffusion
  // sampler (and the score-distilled generator's released DDIM rollouts), 1 for the rest; the image
  // member as diffusion_policy's workspaces: every DDPM step, or 8 DDIM steps.
  int64_t default_inference_steps() const {
    const GeneratorKind g = generator;
    if (policy == PolicyKind::kImage && g == GeneratorKind::kDiffusion)
      return noise_scheduler.type == SchedulerType::DDPM ? noise_scheduler.num_train_timesteps : 8;
    if (g == GeneratorKind::kDiffusion) return 10;
    if (g == GeneratorKind::kScoreDistilled && score_distillation.sampler == ScoreDistilledSampler::kDdim)
      return 10;
    return 1;
  }

  const PolicyKindInfo& kind_info() const { return policy_kind_info(policy); }
  bool uses_point_cloud() const { return kind_info().observation == ObservationKind::kPointCloud; }
  bool uses_images() const { return kind_info().observation == ObservationKind::kImage; }
  // ForeDiffusion always has the future-view predictor (and L_cons); injection "none" only keeps G_hat
  // out of the U-Net, which is the paper's "no injection" ablation.
  bool uses_foresight() const { return kind_info().foresight_head; }
  // One frame's encoder feature: DP3's point and state features, or per camera its feature and then the
  // state (the image encoders append agent_pos raw, after the normaliser).
  int64_t frame_feature_dim() const {
    if (uses_images())
      return checked_add(checked_mul(static_cast<int64_t>(image.keys.size()), image.camera_feature_dim(),
                                     "config.image: the cameras' features"),
                         state_dim, "config.image: the frame feature");
    return checked_add(encoder_output_dim, state_mlp_size.back(), "config: encoder_output_dim + state_mlp_size[-1]");
  }
  int64_t global_cond_dim() const {
    return uses_point_cloud() || uses_images()
               ? checked_mul(n_obs_steps, frame_feature_dim(), "config: the global condition's width")
               : checked_mul(n_obs_steps, state_dim, "config: the global condition's width");
  }
  // Frames an observation window needs at training time (the foresight objective also reads frame
  // n_obs_steps, the target of G_hat).
  int64_t observation_frames_for_training() const {
    return uses_foresight() ? checked_add(n_obs_steps, 1, "config.n_obs_steps") : n_obs_steps;
  }

  // The member's four parts with this config's sizes.
  PolicyParts parts() const {
    const PolicyKindInfo& k = kind_info();
    PolicyParts p;
    p.observation = k.observation;
    p.conditioning.global_cond_dim = global_cond_dim();
    p.conditioning.foresight_head = k.foresight_head;
    p.conditioning.foresight_dim = k.foresight_head ? frame_feature_dim() : 0;
    p.conditioning.injection = k.foresight_head ? foresight.injection : ForesightInjection::kNone;
    p.generator.kind = generator;
    p.generator.sampler = noise_scheduler.type;
    p.generator.steps = num_inference_steps;
    p.objective = objective_of(generator);
    return p;
  }

  void validate() const {
    (void)kind_info();  // a PolicyKind outside the family (only by a cast) is an error
    // Every size within kMaxConfigSize first, so that the arithmetic below and the model's own cannot
    // overflow.
    for (const auto& [key, value] : std::initializer_list<std::pair<const char*, int64_t>>{
             {"config.horizon", horizon},
             {"config.n_obs_steps", n_obs_steps},
             {"config.n_action_steps", n_action_steps},
             {"config.action_dim", action_dim},
             {"config.state_dim", state_dim},
             {"config.encoder_output_dim", encoder_output_dim},
             {"config.kernel_size", kernel_size},
             {"config.n_groups", n_groups},
             {"config.diffusion_step_embed_dim", diffusion_step_embed_dim},
             {"config.num_inference_steps", num_inference_steps}})
      check_config_size(value, key);
    for (int64_t s : state_mlp_size) check_config_size(s, "config.state_mlp_size");
    for (int64_t d : down_dims) check_config_size(d, "config.down_dims");
    if (uses_images()) image.validate();
    FOREDIFF_CHECK(horizon > 0 && n_obs_steps > 0 && n_action_steps > 0, "config.horizon/n_obs_steps/n_action_steps: ",
                   "must be positive, got ", horizon, ", ", n_obs_steps, ", ", n_action_steps);
    FOREDIFF_CHECK(n_obs_steps - 1 + n_action_steps <= horizon, "config.n_action_steps: executing steps ",
                   n_obs_steps - 1, "..", n_obs_steps - 2 + n_action_steps, " needs horizon >= ",
                   n_obs_steps - 1 + n_action_steps, ", got ", horizon);
    FOREDIFF_CHECK(observation_frames_for_training() <= horizon, "config.n_obs_steps: ", n_obs_steps,
                   " observed frames (plus the foresight target) do not fit the horizon ", horizon);
    FOREDIFF_CHECK(action_dim > 0 && state_dim > 0, "config.action_dim/state_dim: must be positive, got ", action_dim,
                   " and ", state_dim);
    FOREDIFF_CHECK(encoder_output_dim > 0, "config.encoder_output_dim: must be positive, got ", encoder_output_dim);
    FOREDIFF_CHECK(!state_mlp_size.empty(), "config.state_mlp_size: must not be empty");
    for (int64_t s : state_mlp_size) FOREDIFF_CHECK(s > 0, "config.state_mlp_size: entries must be positive, got ", s);
    FOREDIFF_CHECK(!down_dims.empty(), "config.down_dims: must not be empty");
    FOREDIFF_CHECK(n_groups > 0, "config.n_groups: must be positive, got ", n_groups);
    for (int64_t d : down_dims)
      FOREDIFF_CHECK(d > 0 && d % n_groups == 0, "config.down_dims: entry ", d, " must be a positive multiple of n_groups = ",
                     n_groups);
    FOREDIFF_CHECK(kernel_size > 0 && kernel_size % 2 == 1, "config.kernel_size: must be odd and positive, got ",
                   kernel_size);
    FOREDIFF_CHECK(diffusion_step_embed_dim >= 4 && diffusion_step_embed_dim % 2 == 0,
                   "config.diffusion_step_embed_dim: must be even and >= 4, got ", diffusion_step_embed_dim);
    const int64_t multiple = checked_pow2(static_cast<int64_t>(down_dims.size()) - 1, "config.down_dims: its length");
    FOREDIFF_CHECK(horizon % multiple == 0, "config.horizon: ", horizon, " must be divisible by ", multiple,
                   " (the U-Net halves it ", down_dims.size() - 1, " times)");
    // One spelling per member: DP3 with another generator is flowpolicy or manicm, and they with DP3's
    // diffusion are dp3.
    for (const PolicyKindInfo& k : policy_kinds()) {
      const bool dp3_like = k.observation == ObservationKind::kPointCloud && !k.foresight_head;
      if (!dp3_like || k.kind == policy || generator != k.generator) continue;
      if (policy == PolicyKind::kDp3 || policy_kind_info(policy).generator != GeneratorKind::kDiffusion)
        fail("config.generator: ", policy_kind_name(policy), " with the ", generator_kind_name(generator),
             " generator is the member \"", k.name, "\"");
    }
    const bool runs_diffusion_sampler =
        generator == GeneratorKind::kDiffusion ||
        (generator == GeneratorKind::kScoreDistilled && score_distillation.sampler == ScoreDistilledSampler::kDdim);
    if (runs_diffusion_sampler)
      FOREDIFF_CHECK(num_inference_steps > 0 && num_inference_steps <= noise_scheduler.num_train_timesteps,
                     "config.num_inference_steps: must lie in [1, num_train_timesteps = ",
                     noise_scheduler.num_train_timesteps, "], got ", num_inference_steps);
    else
      FOREDIFF_CHECK(num_inference_steps > 0, "config.num_inference_steps: must be positive, got ", num_inference_steps);
    if (generator == GeneratorKind::kFlow) flow.validate();
    if (generator == GeneratorKind::kConsistency) consistency.validate(noise_scheduler.num_train_timesteps);
    if (generator == GeneratorKind::kConsistency)
      FOREDIFF_CHECK(num_inference_steps <= consistency.original_inference_steps, "config.num_inference_steps: ",
                     num_inference_steps, " LCM steps do not fit consistency.original_inference_steps = ",
                     consistency.original_inference_steps);
    if (generator == GeneratorKind::kScoreDistilled) {
      FOREDIFF_CHECK(policy == PolicyKind::kSdm, "config.generator: the score_distilled generator is the member "
                     "\"sdm\" (DP3's encoder and U-Net); ", policy_kind_name(policy), " does not take it");
      score_distillation.validate(noise_scheduler.num_train_timesteps);
      FOREDIFF_CHECK(score_distillation.sampler != ScoreDistilledSampler::kOneStep || num_inference_steps == 1,
                     "config.num_inference_steps: the one_step sampler (score_distillation.sampler) takes 1, got ",
                     num_inference_steps);
      // SDM's score function and its generator read every U-Net output as x0.
      FOREDIFF_CHECK(noise_scheduler.prediction_type == PredictionType::Sample,
                     "config.noise_scheduler.prediction_type: the score_distilled generator reads the U-Net's output "
                     "as the clean sample; it needs \"sample\"");
    }
    const auto& f = foresight;
    FOREDIFF_CHECK(std::isfinite(f.beta) && f.beta >= 0 && std::isfinite(f.beta_start) && f.beta_start > 0 &&
                       f.ramp_epochs > 0,
                   "config.foresight: beta must be >= 0, beta_start and ramp_epochs > 0");
    noise_scheduler.validate();
  }

  nlohmann::json to_json() const {
    nlohmann::json j{{"policy", policy},
                     {"horizon", horizon},
                     {"n_obs_steps", n_obs_steps},
                     {"n_action_steps", n_action_steps},
                     {"action_dim", action_dim},
                     {"state_dim", state_dim},
                     {"use_pc_color", use_pc_color},
                     {"encoder_output_dim", encoder_output_dim},
                     {"state_mlp_size", state_mlp_size},
                     {"down_dims", down_dims},
                     {"kernel_size", kernel_size},
                     {"n_groups", n_groups},
                     {"diffusion_step_embed_dim", diffusion_step_embed_dim},
                     {"cond_predict_scale", cond_predict_scale},
                     {"num_inference_steps", num_inference_steps},
                     {"noise_scheduler", noise_scheduler.to_json()}};
    if (generator != GeneratorKind::kDiffusion) j["generator"] = generator;
    if (generator == GeneratorKind::kFlow) j["flow"] = flow.to_json();
    if (generator == GeneratorKind::kConsistency) j["consistency"] = consistency.to_json();
    if (generator == GeneratorKind::kScoreDistilled) j["score_distillation"] = score_distillation.to_json();
    if (uses_images()) j["image"] = image.to_json();
    if (uses_foresight())
      j["foresight"] = {{"injection", foresight.injection},     {"beta", foresight.beta},
                        {"beta_schedule", foresight.beta_schedule}, {"beta_start", foresight.beta_start},
                        {"ramp_epochs", foresight.ramp_epochs}, {"detach_target", foresight.detach_target}};
    return j;
  }

  static PolicyConfig from_json(const nlohmann::json& j) {
    FOREDIFF_CHECK(j.is_object(), "config: expected a JSON object, got ", j.type_name());
    PolicyKind kind = PolicyKind::kDp3;
    if (j.contains("policy")) {
      const nlohmann::json& v = j.at("policy");
      FOREDIFF_CHECK(v.is_string(), "config.policy: expected a string, got ", v.type_name());
      kind = parse_policy_kind(v.get<std::string>());
    }
    PolicyConfig c = defaults_for(kind);
    bool steps_given = false, flow_given = false, consistency_given = false, score_distillation_given = false;
    bool image_given = false;
    auto get_int = [](const nlohmann::json& v, const std::string& key) {
      FOREDIFF_CHECK(v.is_number_integer(), "config.", key, ": expected an integer, got ", v.type_name(), " ", json_excerpt(v));
      return v.get<int64_t>();
    };
    auto get_bool = [](const nlohmann::json& v, const std::string& key) {
      FOREDIFF_CHECK(v.is_boolean(), "config.", key, ": expected true or false, got ", v.type_name(), " ", json_excerpt(v));
      return v.get<bool>();
    };
    auto get_number = [](const nlohmann::json& v, const std::string& key) {
      FOREDIFF_CHECK(v.is_number(), "config.", key, ": expected a number, got ", v.type_name(), " ", json_excerpt(v));
      return v.get<double>();
    };
    auto get_string = [](const nlohmann::json& v, const std::string& key) {
      FOREDIFF_CHECK(v.is_string(), "config.", key, ": expected a string, got ", v.type_name(), " ", json_excerpt(v));
      return v.get<std::string>();
    };
    auto get_int_list = [&](const nlohmann::json& v, const std::string& key) {
      FOREDIFF_CHECK(v.is_array(), "config.", key, ": expected a list of integers, got ", v.type_name(), " ", json_excerpt(v));
      std::vector<int64_t> out;
      for (const auto& e : v) out.push_back(get_int(e, key));
      return out;
    };
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string& k = it.key();
      const nlohmann::json& v = it.value();
      if (k == "policy") continue;  // read first: it picks the defaults
      else if (k == "horizon") c.horizon = get_int(v, k);
      else if (k == "n_obs_steps") c.n_obs_steps = get_int(v, k);
      else if (k == "n_action_steps") c.n_action_steps = get_int(v, k);
      else if (k == "action_dim") c.action_dim = get_int(v, k);
      else if (k == "state_dim") c.state_dim = get_int(v, k);
      else if (k == "use_pc_color") c.use_pc_color = get_bool(v, k);
      else if (k == "encoder_output_dim") c.encoder_output_dim = get_int(v, k);
      else if (k == "state_mlp_size") c.state_mlp_size = get_int_list(v, k);
      else if (k == "down_dims") c.down_dims = get_int_list(v, k);
      else if (k == "kernel_size") c.kernel_size = get_int(v, k);
      else if (k == "n_groups") c.n_groups = get_int(v, k);
      else if (k == "diffusion_step_embed_dim") c.diffusion_step_embed_dim = get_int(v, k);
      else if (k == "cond_predict_scale") c.cond_predict_scale = get_bool(v, k);
      else if (k == "num_inference_steps") c.num_inference_steps = get_int(v, k), steps_given = true;
      else if (k == "generator") c.generator = parse_generator_kind(get_string(v, k));
      // A partial object keeps the member's defaults for the keys it leaves out (DP3's published DDIM
      // with sample prediction, the image member's DDPM with epsilon), so {} is the key left out.
      else if (k == "noise_scheduler")
        c.noise_scheduler = SchedulerConfig::from_json(v, c.noise_scheduler);
      else if (k == "flow") c.flow = FlowMatchingConfig::from_json(v, c.flow), flow_given = true;
      else if (k == "consistency")
        c.consistency = ConsistencyConfig::from_json(v, c.consistency), consistency_given = true;
      else if (k == "score_distillation")
        c.score_distillation = ScoreDistillationConfig::from_json(v, c.score_distillation),
        score_distillation_given = true;
      else if (k == "image") c.image = image_from_json(v, c.image), image_given = true;
      else if (k == "foresight") {
        FOREDIFF_CHECK(v.is_object(), "config.foresight: expected a JSON object, got ", v.type_name());
        for (auto f = v.begin(); f != v.end(); ++f) {
          const std::string fk = "foresight." + f.key();
          if (f.key() == "injection") c.foresight.injection = parse_foresight_injection(get_string(f.value(), fk));
          else if (f.key() == "beta") c.foresight.beta = get_number(f.value(), fk);
          else if (f.key() == "beta_schedule")
            c.foresight.beta_schedule = parse_foresight_beta_schedule(get_string(f.value(), fk));
          else if (f.key() == "beta_start") c.foresight.beta_start = get_number(f.value(), fk);
          else if (f.key() == "ramp_epochs") c.foresight.ramp_epochs = get_number(f.value(), fk);
          else if (f.key() == "detach_target") c.foresight.detach_target = get_bool(f.value(), fk);
          else fail("config.", fk, ": unknown key (known: injection, beta, beta_schedule, beta_start, ramp_epochs, detach_target)");
        }
      } else {
        fail("config.", k, ": unknown key");
      }
    }
    // Without num_inference_steps, the generator (chosen by key, or its sampler) picks the count: a flow
    // or consistency generator samples in one step, as flowpolicy and manicm do.
    if (!steps_given) c.num_inference_steps = c.default_inference_steps();
    FOREDIFF_CHECK(!image_given || c.uses_images(),
                   "config.image: only the image policy reads it (config.policy is \"", c.policy, "\")");
    FOREDIFF_CHECK(!flow_given || c.generator == GeneratorKind::kFlow,
                   "config.flow: only a flow generator reads it (config.generator is \"", c.generator, "\")");
    FOREDIFF_CHECK(!consistency_given || c.generator == GeneratorKind::kConsistency,
                   "config.consistency: only a consistency generator reads it (config.generator is \"", c.generator,
                   "\")");
    FOREDIFF_CHECK(!score_distillation_given || c.generator == GeneratorKind::kScoreDistilled,
                   "config.score_distillation: only the score_distilled generator reads it (config.generator is \"",
                   c.generator, "\")");
    c.validate();
    return c;
  }

 private:
  static ImageConfig image_from_json(const nlohmann::json& j, ImageConfig c) {
    FOREDIFF_CHECK(j.is_object(), "config.image: expected a JSON object, got ", j.type_name());
    auto ints = [](const nlohmann::json& v, const std::string& key) {
      FOREDIFF_CHECK(v.is_array(), "config.image.", key, ": expected a list of integers, got ", v.type_name(),
                     " ", json_excerpt(v));
      std::vector<int64_t> out;
      for (const auto& e : v) {
        FOREDIFF_CHECK(e.is_number_integer(), "config.image.", key, ": expected integers, got ",
                       json_excerpt(v));
        out.push_back(e.get<int64_t>());
      }
      return out;
    };
    auto integer = [](const nlohmann::json& v, const std::string& key) {
      FOREDIFF_CHECK(v.is_number_integer(), "config.image.", key, ": expected an integer, got ",
                     v.type_name(), " ", json_excerpt(v));
      return v.get<int64_t>();
    };
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string& k = it.key();
      const nlohmann::json& v = it.value();
      if (k == "keys") {
        FOREDIFF_CHECK(v.is_array(), "config.image.keys: expected a list of camera names, got ",
                       v.type_name());
        c.keys.clear();
        for (const auto& e : v) {
          FOREDIFF_CHECK(e.is_string(), "config.image.keys: expected strings, got ", json_excerpt(v));
          c.keys.push_back(e.get<std::string>());
        }
      } else if (k == "shape") {
        c.shape = ints(v, k);
      } else if (k == "crop_shape") {
        c.crop_shape = ints(v, k);
      } else if (k == "encoder") {
        FOREDIFF_CHECK(v.is_string(), "config.image.encoder: expected a string, got ", v.type_name());
        c.encoder = detail::parse_name(kImageEncoderTypeNames, v.get<std::string>(), "config.image.encoder");
      } else if (k == "num_kp") {
        c.num_kp = integer(v, k);
      } else if (k == "feature_dim") {
        c.feature_dim = integer(v, k);
      } else if (k == "imagenet_norm") {
        FOREDIFF_CHECK(v.is_boolean(), "config.image.imagenet_norm: expected true or false, got ",
                       json_excerpt(v));
        c.imagenet_norm = v.get<bool>();
      } else {
        fail("config.image.", k,
             ": unknown key (known: keys, shape, crop_shape, encoder, num_kp, feature_dim, imagenet_norm)");
      }
    }
    return c;
  }
};

}  // namespace forediff
