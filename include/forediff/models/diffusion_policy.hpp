// DiffusionPolicy: the members of the policy family (policy_family.hpp) behind one interface, assembled
// from the config's parts: the observation encoder (none for low-dim, DP3's for point clouds, robomimic's or
// diffusion_policy's for images), the
// conditioning (the U-Net's condition widths, the foresight head), the generator (a diffusion sampler
// from diffusion/sampling.hpp or the flow sampler of diffusion/flow_matching.hpp, as one sampling loop) and
// the training objective.
// Parameter names are those of the PyTorch policies: obs_encoder.*, model.* (model.feature_predictor.*
// for ForeDiffusion; obs_encoder.obs_nets.<camera>.* for the image policy, as diffusion_policy's hybrid
// image policy names them); the normaliser is saved beside them under normalizer.params_dict.*.
#pragma once

#include <map>
#include <memory>
#include <string>
#include <vector>

#include "forediff/autograd/nn_functions.hpp"
#include "forediff/diffusion/consistency.hpp"
#include "forediff/diffusion/flow_matching.hpp"
#include "forediff/diffusion/noising.hpp"
#include "forediff/diffusion/sampling.hpp"
#include "forediff/diffusion/score_distilled.hpp"
#include "forediff/models/dp3_encoder.hpp"
#include "forediff/models/foresight.hpp"
#include "forediff/models/image_encoder.hpp"
#include "forediff/models/normalizer.hpp"
#include "forediff/models/policy_config.hpp"

namespace forediff {

// The normaliser fields of a policy's data (DP3's names: normalizer.params_dict.<field>.*).
inline constexpr const char* kActionField = "action";
inline constexpr const char* kAgentPosField = "agent_pos";
inline constexpr const char* kPointCloudField = "point_cloud";

// Raw (unnormalised) observations: point_cloud [B, frames, N, C] (C = 3 or 6; point-cloud policies),
// agent_pos [B, frames, state_dim], and for the image policy per camera key of config.image.keys its
// images [B, frames, C, H, W] (config.image.shape) of pixel values in [0, 255] (images_from_hwc_uint8's
// input; vision/image_resize.hpp brings other sizes to the policy's). predict_action reads frames
// [0, n_obs_steps).
template <class T>
struct Observation {
  Tensor<T> point_cloud;
  Tensor<T> agent_pos;
  std::map<std::string, Tensor<T>> images = {};
};

// A training window: observations over the window (at least n_obs_steps frames, n_obs_steps + 1 for
// ForeDiffusion, whose target is frame n_obs_steps) and actions [B, horizon, action_dim], raw.
template <class T>
struct PolicyBatch {
  Observation<T> obs;
  Tensor<T> action;
};

template <class T>
struct PolicyOutput {
  Tensor<T> action;       // [B, n_action_steps, action_dim], unnormalised, the steps to execute
  Tensor<T> action_pred;  // [B, horizon, action_dim], the whole unnormalised trajectory
};

template <class T>
struct LossTerms {
  Variable<T> loss;           // L_diff + beta * L_cons, the value to back-propagate
  T diffusion_loss = 0;       // L_diff: the generator's loss (denoising MSE or consistency flow matching)
  T consistency_loss = 0;     // L_cons (0 without a foresight head)
  double beta = 0;            // the weight applied to L_cons
};

// Optional overrides that make predict_action / compute_loss deterministic functions of their inputs.
template <class T>
struct SampleOptions {
  const Tensor<T>* initial_noise = nullptr;       // [B, horizon, action_dim]
  Generator* generator = nullptr;                 // used when noise is not given
};
template <class T>
struct LossOptions {
  const Tensor<T>* noise = nullptr;                // [B, horizon, action_dim]
  const std::vector<int64_t>* timesteps = nullptr; // [B], diffusion generators
  const std::vector<double>* flow_times = nullptr; // [B] in [0, 1], the flow generator's t
  Generator* generator = nullptr;                  // used for what is not given
  double epoch = 0;                                // for the dynamic beta schedule
};

namespace detail {
// Training noise: `given` when set (checked against `shape`), else one standard normal draw per element
// from `gen`. `what` names it in errors.
template <class T>
Tensor<T> given_or_drawn_noise(const Tensor<T>* given, const Shape& shape, Generator* gen, const char* op,
                               const char* what = "noise") {
  if (given) {
    FOREDIFF_CHECK(given->shape() == shape, op, ": ", what, " ", to_string(given->shape()), " must be ",
                   to_string(shape));
    return given->contiguous();
  }
  FOREDIFF_CHECK(gen, op, ": give ", what, " or a generator");
  return Tensor<T>::randn(shape, *gen);
}

// One index in [0, count) per sample: `given` when set (checked), else drawn from `gen`.
inline std::vector<int64_t> given_or_drawn_indices(const std::vector<int64_t>* given, int64_t batch, int64_t count,
                                                   Generator* gen, const char* op, const char* what) {
  if (given) {
    FOREDIFF_CHECK(static_cast<int64_t>(given->size()) == batch, op, ": ", given->size(), " ", what,
                   " for a batch of ", batch);
    for (int64_t k : *given)
      FOREDIFF_CHECK(k >= 0 && k < count, op, ": ", what, " ", k, " outside [0, ", count, ")");
    return *given;
  }
  FOREDIFF_CHECK(gen, op, ": give ", what, " or a generator");
  std::vector<int64_t> out;
  for (int64_t i = 0; i < batch; ++i) out.push_back(gen->randint(0, count));
  return out;
}
}  // namespace detail

template <class T>
class DiffusionPolicy : public Module<T> {
 public:
  DiffusionPolicy(const PolicyConfig& config, Generator& gen) : config_(config) {
    config_.validate();
    const PolicyParts parts = config_.parts();
    switch (parts.observation) {
      case ObservationKind::kPointCloud: {
        Dp3EncoderOptions eo;
        eo.state_dim = config_.state_dim;
        eo.use_pc_color = config_.use_pc_color;
        eo.encoder_output_dim = config_.encoder_output_dim;
        eo.state_mlp_size = config_.state_mlp_size;
        obs_encoder = this->register_module("obs_encoder", std::make_shared<Dp3Encoder<T>>(eo, gen));
        break;
      }
      case ObservationKind::kImage:
        image_encoder = std::static_pointer_cast<ImageObsEncoder<T>>(
            this->register_module("obs_encoder", make_image_encoder(config_, gen)));
        break;
      case ObservationKind::kLowDim: break;  // G is the normalised state itself
    }
    const ConditioningSpec& cond = parts.conditioning;
    UnetOptions uo;
    uo.input_dim = config_.action_dim;
    uo.global_cond_dim = cond.global_cond_dim;
    uo.diffusion_step_embed_dim = config_.diffusion_step_embed_dim;
    uo.down_dims = config_.down_dims;
    uo.kernel_size = config_.kernel_size;
    uo.n_groups = config_.n_groups;
    uo.cond_predict_scale = config_.cond_predict_scale;
    if (parts.generator.kind == GeneratorKind::kFlow) uo.variance_head_hidden_dim = config_.flow.var_est_hidden_dim;
    if (cond.injects()) {
      uo.extra_cond_dim = cond.foresight_dim;
      uo.extra_cond_blocks =
          cond.injection == ForesightInjection::kEarly ? ExtraConditionBlocks::kAll : ExtraConditionBlocks::kMidAndUp;
    }
    if (cond.foresight_head) {
      auto unet = std::make_shared<ForesightUnet1D<T>>(uo, cond.foresight_dim, gen);
      predictor_ = unet->feature_predictor;
      model = this->register_module("model", std::static_pointer_cast<ConditionalUnet1D<T>>(unet));
    } else {
      model = this->register_module("model", std::make_shared<ConditionalUnet1D<T>>(uo, gen));
    }
  }

  std::string type_name() const override {
    return std::string("DiffusionPolicy(") + policy_kind_name(config_.policy) + ")";
  }
  const PolicyConfig& config() const { return config_; }
  LinearNormalizer<T>& normalizer() { return normalizer_; }
  const LinearNormalizer<T>& normalizer() const { return normalizer_; }
  const std::shared_ptr<FeaturePredictor<T>>& feature_predictor() const { return predictor_; }
  const NormalizerField<T>& action_normalizer() const { return normalizer_.field(kActionField); }
  const NormalizerField<T>& state_normalizer() const { return normalizer_.field(kAgentPosField); }
  const NormalizerField<T>& point_cloud_normalizer() const { return normalizer_.field(kPointCloudField); }

  // Channels of the point clouds the policy takes (3 or 6): those its normaliser was fitted on (DP3
  // fits it on xyz + rgb even when only xyz feed the encoder), else the encoder's own.
  int64_t point_cloud_channels() const {
    if (normalizer_.has(kPointCloudField)) return point_cloud_normalizer().channels();
    return config_.use_pc_color ? 6 : 3;
  }

  // Every tensor a checkpoint holds: parameters, buffers and the normaliser.
  StateDict<T> full_state_dict() const {
    StateDict<T> sd = this->state_dict();
    for (auto& [k, v] : normalizer_.state_dict("normalizer.")) sd.emplace(k, v);
    return sd;
  }

  // ---- conditioning ----
  struct Condition {
    Variable<T> global_cond;   // G [B, global_cond_dim]
    Variable<T> foresight;     // G_hat [B, frame feature] (ForeDiffusion only)
    Variable<T> future_feature;  // encoder feature of frame n_obs_steps (training, ForeDiffusion only)
  };

  // Normalises and encodes observations. With with_future, frame n_obs_steps is encoded too (the
  // foresight target).
  Condition encode(const Observation<T>& obs, bool with_future) const {
    const int64_t to = config_.n_obs_steps;
    const int64_t frames = with_future ? to + 1 : to;
    const Tensor<T>& ap = obs.agent_pos;
    FOREDIFF_CHECK(ap.defined() && ap.dim() == 3 && ap.size(1) >= frames && ap.size(2) == config_.state_dim,
                   "DiffusionPolicy: agent_pos ", ap.defined() ? to_string(ap.shape()) : "undefined", " must be [B, >= ",
                   frames, ", ", config_.state_dim, "]");
    const int64_t batch = ap.size(0);
    const Tensor<T> state = normalizer_.normalize(kAgentPosField, ap.narrow(1, 0, frames).contiguous());
    Condition c;
    if (config_.parts().observation == ObservationKind::kLowDim) {
      c.global_cond = Variable<T>(state.narrow(1, 0, to).reshape({batch, to * config_.state_dim}));
      return c;
    }
    if (config_.parts().observation == ObservationKind::kImage) {
      c.global_cond = encode_images(obs, state, batch, frames);
      return c;
    }
    const Tensor<T>& pc = obs.point_cloud;
    const int64_t channels = config_.use_pc_color ? 6 : 3;
    FOREDIFF_CHECK(pc.defined() && pc.dim() == 4 && pc.size(0) == batch && pc.size(1) >= frames &&
                       pc.size(2) > 0 && pc.size(3) >= channels,
                   "DiffusionPolicy: point_cloud ", pc.defined() ? to_string(pc.shape()) : "undefined", " must be [",
                   batch, ", >= ", frames, ", N, >= ", channels, "]");
    const int64_t n = pc.size(2);
    const Tensor<T> points = normalizer_.normalize(kPointCloudField, pc.narrow(1, 0, frames).contiguous());
    Variable<T> feats = obs_encoder->forward(Variable<T>(points.reshape({batch * frames, n, pc.size(3)})),
                                             Variable<T>(state.reshape({batch * frames, config_.state_dim})));
    const int64_t f = config_.frame_feature_dim();
    feats = reshape(feats, {batch, frames, f});
    c.global_cond = reshape(contiguous(narrow(feats, 1, 0, to)), {batch, to * f});
    if (with_future) c.future_feature = reshape(contiguous(narrow(feats, 1, to, 1)), {batch, f});
    if (predictor_) c.foresight = predictor_->forward(c.global_cond);
    return c;
  }

  // The denoiser on a normalised trajectory [B, horizon, Da] at timesteps [B].
  Variable<T> denoise(const Variable<T>& trajectory, const Tensor<T>& timesteps, const Condition& c) const {
    const bool inject = model->options().extra_cond_dim > 0;
    return model->forward(trajectory, timesteps, c.global_cond, inject ? c.foresight : Variable<T>());
  }

  // ---- inference ----
  // Normalise, encode n_obs_steps frames, run the reverse process from the initial noise, unnormalise.
  PolicyOutput<T> predict_action(const Observation<T>& obs, const SampleOptions<T>& opt = {}) const {
    NoGradGuard no_grad;
    const Condition cond = encode(obs, /*with_future=*/false);
    const int64_t batch = cond.global_cond.size(0);
    const Shape traj_shape{batch, config_.horizon, config_.action_dim};
    Tensor<T> x;
    if (opt.initial_noise) {
      FOREDIFF_CHECK(opt.initial_noise->shape() == traj_shape, "predict_action: initial noise ",
                     to_string(opt.initial_noise->shape()), " must be ", to_string(traj_shape));
      x = opt.initial_noise->contiguous().clone();
    } else {
      FOREDIFF_CHECK(opt.generator, "predict_action: give either initial noise or a generator");
      x = Tensor<T>::randn(traj_shape, *opt.generator);
    }
    x = run_reverse_process(x, cond, opt.generator);
    return finish(x);
  }

  // The reverse diffusion loop on a normalised trajectory, with the policy's own sampler or any other
  // sampling schedule; public so that alternative inference paths can reuse the encoding and compare.
  Tensor<T> run_reverse_process(Tensor<T> x, const Condition& cond, Generator* gen) const {
    return run_reverse_process(std::move(x), cond, gen, sampling_schedule());
  }
  Tensor<T> run_reverse_process(Tensor<T> x, const Condition& cond, Generator* gen,
                                const SamplingSchedule& schedule) const {
    const int64_t batch = x.size(0);
    FOREDIFF_CHECK(gen || !schedule.draws_noise(), "predict_action: the sampling steps draw noise and need a generator");
    for (size_t i = 0; i < schedule.size(); ++i) {
      const Tensor<T> ts = Tensor<T>::full({batch}, static_cast<T>(schedule.times[i]));
      const Tensor<T> out = denoise(Variable<T>(x), ts, cond).value();
      const Tensor<T>* no_given_noise = nullptr;
      x = apply_reverse_step(schedule.rule, schedule.factors[i], out, x, gen, no_given_noise, "predict_action").prev_sample;
    }
    return x;
  }

  // The generator part: the sampler and step count the config names, as a sampling loop.
  SamplingSchedule sampling_schedule() const {
    switch (config_.generator) {
      case GeneratorKind::kFlow: return flow_euler_schedule(config_.flow, config_.num_inference_steps);
      case GeneratorKind::kConsistency:
        return lcm_schedule(config_.noise_scheduler, config_.consistency, config_.num_inference_steps);
      case GeneratorKind::kScoreDistilled:
        if (config_.score_distillation.sampler == ScoreDistilledSampler::kOneStep)
          return one_step_generator_schedule(config_.noise_scheduler, config_.score_distillation);
        return make_sampling_schedule(config_.noise_scheduler, config_.num_inference_steps);
      case GeneratorKind::kDiffusion:
      default: return make_sampling_schedule(config_.noise_scheduler, config_.num_inference_steps);
    }
  }

  // Unnormalise a normalised trajectory and cut the executed steps n_obs_steps-1 .. +n_action_steps.
  PolicyOutput<T> finish(const Tensor<T>& normalised_trajectory) const {
    PolicyOutput<T> out;
    out.action_pred = normalizer_.unnormalize(kActionField, normalised_trajectory);
    out.action = out.action_pred.narrow(1, config_.n_obs_steps - 1, config_.n_action_steps).contiguous();
    return out;
  }

  // ---- training ----
  // The generator's objective (denoising or consistency flow matching) plus, with a foresight head,
  // beta * L_cons. Noise, timesteps (diffusion) or times (flow) not given in `opt` are drawn from its
  // generator: the noise first, then one timestep or time per sample (the image policy first draws one
  // seed per random crop).
  LossTerms<T> compute_loss(const PolicyBatch<T>& batch, const LossOptions<T>& opt = {}) const {
    FOREDIFF_CHECK(config_.parts().objective != TrainingObjective::kConsistencyDistillation, "compute_loss: ",
                   policy_kind_name(config_.policy), " with the consistency generator is trained by distillation "
                   "from a teacher (ConsistencyDistillation, models/consistency_distillation.hpp)");
    FOREDIFF_CHECK(config_.parts().objective != TrainingObjective::kScoreDistillation, "compute_loss: ",
                   policy_kind_name(config_.policy), " with the score_distilled generator is trained by score "
                   "distillation from a teacher (ScoreDistillation, models/score_distillation.hpp)");
    const Tensor<T>& act = batch.action;
    FOREDIFF_CHECK(act.defined() && act.dim() == 3 && act.size(1) == config_.horizon && act.size(2) == config_.action_dim,
                   "compute_loss: action ", act.defined() ? to_string(act.shape()) : "undefined", " must be [B, ",
                   config_.horizon, ", ", config_.action_dim, "]");
    const int64_t b = act.size(0);
    const PolicyParts parts = config_.parts();
    const bool foresight = parts.conditioning.foresight_head;
    // The image policy's random crops draw from the loss's generator (one seed per crop, before anything
    // else), so that a training run, resumed or not, is a function of its seed.
    if (image_encoder && opt.generator)
      for (CropRandomizer<T>* crop : image_encoder->crops())
        crop->generator() = Generator(opt.generator->next_u64());
    const Condition cond = encode(batch.obs, /*with_future=*/foresight);
    FOREDIFF_CHECK(cond.global_cond.size(0) == b, "compute_loss: observations have batch ", cond.global_cond.size(0),
                   ", actions ", b);
    const Tensor<T> trajectory = normalizer_.normalize(kActionField, act.contiguous());
    const Tensor<T> noise = detail::given_or_drawn_noise(opt.noise, trajectory.shape(), opt.generator, "compute_loss");
    LossTerms<T> terms;
    Variable<T> l_gen;
    switch (parts.objective) {
      case TrainingObjective::kConsistencyFlow: l_gen = flow_loss(trajectory, noise, cond, opt); break;
      case TrainingObjective::kConsistencyDistillation:  // refused above
      case TrainingObjective::kScoreDistillation:        // refused above
      case TrainingObjective::kDenoising:
      default: l_gen = denoising_loss(trajectory, noise, cond, opt); break;
    }
    terms.diffusion_loss = l_gen.value().item();
    terms.loss = l_gen;
    if (foresight) {
      Variable<T> future = config_.foresight.detach_target ? cond.future_feature.detach() : cond.future_feature;
      Variable<T> l_cons = mse_loss(cond.foresight, future);
      terms.consistency_loss = l_cons.value().item();
      terms.beta = config_.foresight.beta_at(opt.epoch);
      if (terms.beta != 0) terms.loss = add(l_gen, mul_scalar(l_cons, static_cast<T>(terms.beta)));
    }
    return terms;
  }

  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<DiffusionPolicy>(config_, unused);
    c->copy_state_from(*this);
    c->normalizer_ = normalizer_;
    return c;
  }

  // The image policy's camera key for agent_pos in the encoder's observation dict.
  static constexpr const char* kImageStateKey = kAgentPosField;

  // The names under obs_encoder. that a PyTorch checkpoint holds twice (robomimic's VisualCore aliases):
  // a checkpoint load ignores them.
  std::vector<std::string> checkpoint_alias_prefixes() const {
    return image_encoder ? image_encoder->checkpoint_alias_prefixes("obs_encoder.")
                         : std::vector<std::string>{};
  }

  std::shared_ptr<Dp3Encoder<T>> obs_encoder;         // point-cloud policies only
  std::shared_ptr<ImageObsEncoder<T>> image_encoder;  // the image policy only (registered as obs_encoder)
  std::shared_ptr<ConditionalUnet1D<T>> model;

 private:
  // MSE between the U-Net output at the noised trajectory and the prediction type's target.
  Variable<T> denoising_loss(const Tensor<T>& trajectory, const Tensor<T>& noise, const Condition& cond,
                             const LossOptions<T>& opt) const {
    const int64_t b = trajectory.size(0);
    std::vector<int64_t> timesteps;
    if (opt.timesteps) {
      FOREDIFF_CHECK(static_cast<int64_t>(opt.timesteps->size()) == b, "compute_loss: ", opt.timesteps->size(),
                     " timesteps for a batch of ", b);
      timesteps = *opt.timesteps;
    } else {
      FOREDIFF_CHECK(opt.generator, "compute_loss: give timesteps or a generator");
      for (int64_t i = 0; i < b; ++i) timesteps.push_back(opt.generator->randint(0, config_.noise_scheduler.num_train_timesteps));
    }
    const NoiseSchedule schedule = config_.noise_scheduler.make_schedule();
    const Tensor<T> noisy = add_noise(schedule, trajectory, noise, timesteps);
    Tensor<T> ts({b});
    for (int64_t i = 0; i < b; ++i) ts.data()[i] = static_cast<T>(timesteps[i]);
    Variable<T> pred = denoise(Variable<T>(noisy), ts, cond);
    Tensor<T> target;
    switch (config_.noise_scheduler.prediction_type) {
      case PredictionType::Epsilon: target = noise; break;
      case PredictionType::Sample: target = trajectory; break;
      case PredictionType::VPrediction: target = get_velocity(schedule, trajectory, noise, timesteps); break;
    }
    return mse_loss(pred, Variable<T>(target));
  }

  // FlowPolicy's consistency flow matching, t ~ U[eps, 1) per sample unless given.
  Variable<T> flow_loss(const Tensor<T>& trajectory, const Tensor<T>& noise, const Condition& cond,
                        const LossOptions<T>& opt) const {
    const int64_t b = trajectory.size(0);
    const FlowMatchingConfig& fc = config_.flow;
    std::vector<double> times;
    if (opt.flow_times) {
      times = *opt.flow_times;
    } else {
      FOREDIFF_CHECK(opt.generator, "compute_loss: give flow_times or a generator");
      for (int64_t i = 0; i < b; ++i) times.push_back(opt.generator->uniform_double() * (1.0 - fc.eps) + fc.eps);
    }
    auto velocity = [&](const Tensor<T>& x, const Tensor<T>& time, bool with_grad) {
      if (with_grad) return denoise(Variable<T>(x), time, cond);
      NoGradGuard no_grad;
      return denoise(Variable<T>(x), time, cond).detach();
    };
    return consistency_flow_loss(fc, trajectory, noise, times, velocity).loss;
  }

  static std::shared_ptr<ImageObsEncoder<T>> make_image_encoder(const PolicyConfig& cfg, Generator& gen) {
    const ImageConfig& im = cfg.image;
    std::vector<RgbKey> rgb;
    for (const std::string& k : im.keys) rgb.push_back(RgbKey{k, im.channels(), im.height(), im.width()});
    const std::vector<LowDimKey> low_dim{LowDimKey{kImageStateKey, cfg.state_dim}};
    if (im.encoder == ImageEncoderType::kMultiImage) {
      MultiImageObsEncoderOptions o;
      o.rgb = rgb;
      o.low_dim = low_dim;
      o.crop_h = im.crop_shape[0], o.crop_w = im.crop_shape[1];
      o.imagenet_norm = im.imagenet_norm;
      return std::make_shared<MultiImageObsEncoder<T>>(o, gen);
    }
    RobomimicObsEncoderOptions o;
    o.rgb = rgb;
    o.low_dim = low_dim;
    o.crop_h = im.crop_shape[0], o.crop_w = im.crop_shape[1];
    o.num_kp = im.num_kp, o.feature_dim = im.feature_dim;
    return std::make_shared<RobomimicObsEncoder<T>>(o, gen);
  }

  // The image policy's G: every camera's frames [0, frames) mapped to [-1, 1] and the normalised states,
  // folded into one batch of B * frames for the encoder (diffusion_policy's reshape), back to [B, To * F].
  Variable<T> encode_images(const Observation<T>& obs, const Tensor<T>& state, int64_t batch,
                            int64_t frames) const {
    const ImageConfig& im = config_.image;
    const int64_t to = config_.n_obs_steps;
    ObservationBatch<T> in;
    for (const std::string& key : im.keys) {
      const auto it = obs.images.find(key);
      FOREDIFF_CHECK(it != obs.images.end() && it->second.defined(),
                     "DiffusionPolicy: the observation has no images '", key,
                     "' (the policy's cameras: ", im.key_list(), ")");
      const Tensor<T>& x = it->second;
      FOREDIFF_CHECK(x.dim() == 5 && x.size(0) == batch && x.size(1) >= frames &&
                         x.size(2) == im.channels() && x.size(3) == im.height() && x.size(4) == im.width(),
                     "DiffusionPolicy: images '", key, "' ", to_string(x.shape()), " must be [", batch,
                     ", >= ", frames, ", ", im.channels(), ", ", im.height(), ", ", im.width(), "]");
      const Tensor<T> window = x.narrow(1, 0, frames).contiguous();
      in[key] = Variable<T>(
          normalize_image_range(window.reshape({batch * frames, im.channels(), im.height(), im.width()})));
    }
    in[kImageStateKey] = Variable<T>(state.reshape({batch * frames, config_.state_dim}));
    Variable<T> feats = image_encoder->forward(in);
    const int64_t f = config_.frame_feature_dim();
    FOREDIFF_CHECK(feats.size(1) == f, "DiffusionPolicy: the image encoder gives ", feats.size(1),
                   " features per frame, the config ", f);
    feats = reshape(feats, {batch, frames, f});
    return reshape(contiguous(narrow(feats, 1, 0, to)), {batch, to * f});
  }

  PolicyConfig config_;
  LinearNormalizer<T> normalizer_;
  std::shared_ptr<FeaturePredictor<T>> predictor_;
};

}  // namespace forediff
