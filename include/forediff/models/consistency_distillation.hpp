// ManiCM's consistency distillation (ManiCM-fast/ManiCM at f45a619, train_cm.py) of a diffusion teacher
// into a student with the consistency generator: a manicm student of a dp3 teacher, or a foresight student
// of a foresight teacher (the one-step ForeDiffusion, which keeps the foresight head and L_cons).
//
// The teacher is frozen, and so is the encoder: the student takes the teacher's (its copy is never
// trained). The student's U-Net and a target copy start from the teacher's U-Net; the optimiser trains
// the student's U-Net (with its foresight head), and after every step the target follows it,
// target = d target + (1 - d) student (d = consistency.target_ema_decay). Per sample, with k ~ U{0..K-1}
// (the DDIM solver's K = consistency.solver_steps steps over T training steps):
//   n = (k + 1) T / K - 1,  m = max(n - T / K, 0),  x_n = sqrt(abar_n) a + sqrt(1 - abar_n) eps,
//   f_S = c_skip(n) x_n + c_out(n) x0_S(x_n, n)                         (student, with gradients)
//   x_m = sqrt(abar_m) x0_T + sqrt(1 - abar_m) eps_T                   (teacher's DDIM step, no gradients)
//   f_T = c_skip(m) x_m + c_out(m) x0_target(x_m, m)                    (target, no gradients)
//   L   = mean (f_S - f_T)^2  (+ beta L_cons with a foresight head)
// where x0_* is each network's x0 by its prediction type (no clamp in training) and eps_T is the teacher's
// raw output as released (consistency.solver_noise "model_output") or its noise estimate ("epsilon").
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "forediff/io/json.hpp"
#include "forediff/models/diffusion_policy.hpp"
#include "forediff/optim/ema.hpp"

namespace forediff {

template <class T>
struct DistillationLossOptions {
  const Tensor<T>* noise = nullptr;                      // [B, horizon, Da]
  const std::vector<int64_t>* solver_indices = nullptr;  // [B], each in [0, solver_steps)
  Generator* generator = nullptr;                        // used for what is not given: noise, then indices
  double epoch = 0;                                      // for a dynamic beta schedule
};

namespace detail {
// The first architecture key in which a student's config differs from its teacher's ("" if none): they
// must share the encoder, the conditioning and the U-Net, so that the teacher's weights fit the student.
inline std::string first_architecture_difference(const PolicyConfig& teacher, const PolicyConfig& student) {
  const PolicyParts t = teacher.parts(), s = student.parts();
  if (t.observation != s.observation) return "the observation encoder";
  if (t.conditioning.foresight_head != s.conditioning.foresight_head) return "the foresight head";
  if (t.conditioning.injection != s.conditioning.injection) return "foresight.injection";
  const nlohmann::json a = teacher.to_json(), b = student.to_json();
  for (const char* key : {"horizon", "n_obs_steps", "action_dim", "state_dim", "use_pc_color", "encoder_output_dim",
                          "state_mlp_size", "down_dims", "kernel_size", "n_groups", "diffusion_step_embed_dim",
                          "cond_predict_scale"})
    if (a.at(key) != b.at(key))
      return std::string(key) + " (teacher " + json_excerpt(a.at(key)) + ", student " + json_excerpt(b.at(key)) + ")";
  const SchedulerConfig &ts = teacher.noise_scheduler, &ss = student.noise_scheduler;
  if (ts.num_train_timesteps != ss.num_train_timesteps || ts.beta_schedule != ss.beta_schedule ||
      ts.beta_start != ss.beta_start || ts.beta_end != ss.beta_end)
    return "noise_scheduler's training schedule (num_train_timesteps, beta_schedule, beta_start, beta_end)";
  return "";
}

// What both distillations do first: check that the student can learn from a diffusion teacher of the
// same network, then give it the teacher's encoder, U-Net (with its foresight head) and normaliser.
template <class T>
void adopt_teacher(const DiffusionPolicy<T>& teacher, DiffusionPolicy<T>& student, const char* op) {
  const PolicyConfig& tc = teacher.config();
  FOREDIFF_CHECK(tc.generator == GeneratorKind::kDiffusion, op, ": the teacher must be a diffusion policy (dp3 or "
                 "foresight), got ", policy_kind_name(tc.policy), " with the ", generator_kind_name(tc.generator),
                 " generator");
  const std::string diff = first_architecture_difference(tc, student.config());
  FOREDIFF_CHECK(diff.empty(), op, ": the student's config differs from the teacher's in ", diff);
  if (student.obs_encoder) student.obs_encoder->copy_state_from(*teacher.obs_encoder);
  student.model->copy_state_from(*teacher.model);
  student.normalizer() = teacher.normalizer();
}
}  // namespace detail

template <class T>
class ConsistencyDistillation {
 public:
  // Checks that the student can learn from the teacher, then gives the student the teacher's encoder,
  // U-Net (with its foresight head) and normaliser, and makes the target a copy of that U-Net.
  ConsistencyDistillation(std::shared_ptr<const DiffusionPolicy<T>> teacher, DiffusionPolicy<T>& student)
      : teacher_(std::move(teacher)) {
    FOREDIFF_CHECK(teacher_ != nullptr, "consistency distillation: no teacher");
    const PolicyConfig& sc = student.config();
    FOREDIFF_CHECK(sc.parts().objective == TrainingObjective::kConsistencyDistillation,
                   "consistency distillation: the student (", policy_kind_name(sc.policy), ", generator ",
                   generator_kind_name(sc.generator), ") is not distilled; use the consistency generator (manicm)");
    detail::adopt_teacher(*teacher_, student, "consistency distillation");
    target_ = std::dynamic_pointer_cast<ConditionalUnet1D<T>>(student.model->clone());
    FOREDIFF_CHECK(target_ != nullptr, "consistency distillation: the student's U-Net did not clone");
    target_->train(false);
  }

  const DiffusionPolicy<T>& teacher() const { return *teacher_; }
  ConditionalUnet1D<T>& target() { return *target_; }
  const ConditionalUnet1D<T>& target() const { return *target_; }

  // What the optimiser trains, under the student's own names: its U-Net (model.*, with the foresight
  // head); the encoder stays the teacher's.
  static std::vector<std::pair<std::string, Variable<T>>> trainable_parameters(const DiffusionPolicy<T>& student) {
    return student.model->named_parameters("model.");
  }

  // target = d target + (1 - d) student, after each optimiser step.
  void update_target(const DiffusionPolicy<T>& student) {
    ema_update<T>(*target_, *student.model, student.config().consistency.target_ema_decay,
                  "consistency distillation: target update");
  }

  LossTerms<T> loss(const DiffusionPolicy<T>& student, const PolicyBatch<T>& batch,
                    const DistillationLossOptions<T>& opt = {}) const {
    const PolicyConfig& cfg = student.config();
    const ConsistencyConfig& cc = cfg.consistency;
    const Tensor<T>& act = batch.action;
    FOREDIFF_CHECK(act.defined() && act.dim() == 3 && act.size(1) == cfg.horizon && act.size(2) == cfg.action_dim,
                   "distillation loss: action ", act.defined() ? to_string(act.shape()) : "undefined", " must be [B, ",
                   cfg.horizon, ", ", cfg.action_dim, "]");
    const int64_t b = act.size(0);
    const bool foresight = cfg.uses_foresight();
    // The encoder is frozen: G and the future feature are constants, G_hat the student head's (trained).
    typename DiffusionPolicy<T>::Condition cond;
    {
      NoGradGuard no_grad;
      cond = student.encode(batch.obs, /*with_future=*/foresight);
    }
    FOREDIFF_CHECK(cond.global_cond.size(0) == b, "distillation loss: observations have batch ",
                   cond.global_cond.size(0), ", actions ", b);
    const Tensor<T> a = student.normalizer().normalize(kActionField, act.contiguous());
    const Tensor<T> noise = detail::given_or_drawn_noise(opt.noise, a.shape(), opt.generator, "distillation loss");
    const std::vector<int64_t> index = detail::given_or_drawn_indices(opt.solver_indices, b, cc.solver_steps,
                                                                      opt.generator, "distillation loss", "solver_indices");
    const int64_t train_steps = cfg.noise_scheduler.num_train_timesteps, stride = train_steps / cc.solver_steps;
    const std::vector<int64_t> solver = cc.solver_timesteps(train_steps);
    std::vector<int64_t> start(static_cast<size_t>(b)), end(static_cast<size_t>(b));
    for (int64_t i = 0; i < b; ++i) {
      start[i] = solver[static_cast<size_t>(index[i])];
      end[i] = std::max<int64_t>(start[i] - stride, 0);
    }
    const NoiseSchedule schedule = cfg.noise_scheduler.make_schedule();
    const Tensor<T> x_n = add_noise(schedule, a, noise, start);
    const Tensor<T> t_n = as_times(start), t_m = as_times(end);

    // Teacher: one DDIM step from n to m, without gradients.
    Tensor<T> x_m, target_value;
    {
      NoGradGuard no_grad;
      typename DiffusionPolicy<T>::Condition tcond = cond;
      if (foresight) tcond.foresight = teacher_->feature_predictor()->forward(cond.global_cond);
      const Tensor<T> out_t = teacher_->denoise(Variable<T>(x_n), t_n, tcond).value();
      x_m = solver_step(teacher_->config(), cc.solver_noise, schedule, x_n, out_t, start, end);
      const Variable<T> g_hat_target =
          foresight ? target_foresight()->forward(cond.global_cond) : Variable<T>();
      const bool inject = target_->options().extra_cond_dim > 0;
      const Tensor<T> out_target =
          target_->forward(Variable<T>(x_m), t_m, cond.global_cond, inject ? g_hat_target : Variable<T>()).value();
      target_value = boundary_combination(cfg, cc, schedule, x_m, Variable<T>(out_target), end).value();
    }
    // Student, with gradients.
    typename DiffusionPolicy<T>::Condition scond = cond;
    if (foresight) scond.foresight = student.feature_predictor()->forward(cond.global_cond);
    const Variable<T> out_s = student.denoise(Variable<T>(x_n), t_n, scond);
    const Variable<T> f_s = boundary_combination(cfg, cc, schedule, x_n, out_s, start);
    LossTerms<T> terms;
    const Variable<T> l_cd = mse_loss(f_s, Variable<T>(target_value));
    terms.diffusion_loss = l_cd.value().item();
    terms.loss = l_cd;
    if (foresight) {
      const Variable<T> l_cons = mse_loss(scond.foresight, cond.future_feature);
      terms.consistency_loss = l_cons.value().item();
      terms.beta = cfg.foresight.beta_at(opt.epoch);
      if (terms.beta != 0) terms.loss = add(l_cd, mul_scalar(l_cons, static_cast<T>(terms.beta)));
    }
    return terms;
  }

 private:
  static Tensor<T> as_times(const std::vector<int64_t>& ts) {
    Tensor<T> out({static_cast<int64_t>(ts.size())});
    for (size_t i = 0; i < ts.size(); ++i) out.data()[i] = static_cast<T>(ts[i]);
    return out;
  }

  std::shared_ptr<FeaturePredictor<T>> target_foresight() const {
    auto f = std::dynamic_pointer_cast<ForesightUnet1D<T>>(target_);
    FOREDIFF_CHECK(f != nullptr, "consistency distillation: the target U-Net has no foresight head");
    return f->feature_predictor;
  }

  // c_skip(t) x + c_out(t) x0(output) per sample, x0 by the student's prediction type, unclamped.
  static Variable<T> boundary_combination(const PolicyConfig& cfg, const ConsistencyConfig& cc,
                                          const NoiseSchedule& schedule, const Tensor<T>& x, const Variable<T>& output,
                                          const std::vector<int64_t>& ts) {
    const int64_t b = x.size(0), per = x.numel() / b;
    Tensor<T> skip_x(x.shape()), out_scale(x.shape()), out_shift(x.shape());
    const Tensor<T> xc = x.contiguous();
    for (int64_t i = 0; i < b; ++i) {
      // The scalings in float32, as ManiCM computes them from its integer timesteps.
      const float t = static_cast<float>(ts[static_cast<size_t>(i)]);
      const T skip = static_cast<T>(cc.c_skip(t)), out = static_cast<T>(cc.c_out(t));
      const T sa = static_cast<T>(std::sqrt(schedule.alphas_cumprod[static_cast<size_t>(ts[i])]));
      const T sb = static_cast<T>(std::sqrt(1.0f - schedule.alphas_cumprod[static_cast<size_t>(ts[i])]));
      // x0 is linear in the output: x0 = scale * output + shift (sample: 1, 0; epsilon: -sb/sa, x/sa; v: -sb, sa x).
      for (int64_t k = i * per; k < (i + 1) * per; ++k) {
        const T xv = xc.data()[k];
        T scale = 1, shift = 0;
        switch (cfg.noise_scheduler.prediction_type) {
          case PredictionType::Sample: break;
          case PredictionType::Epsilon: scale = -sb / sa, shift = xv / sa; break;
          case PredictionType::VPrediction: scale = -sb, shift = sa * xv; break;
        }
        skip_x.data()[k] = skip * xv + out * shift;
        out_scale.data()[k] = out * scale;
      }
    }
    return add(Variable<T>(skip_x), mul(Variable<T>(out_scale), output));
  }

  // The teacher's DDIM step from n to m: sqrt(abar_m) x0_T + sqrt(1 - abar_m) eps_T.
  static Tensor<T> solver_step(const PolicyConfig& teacher_cfg, SolverNoise noise_kind, const NoiseSchedule& schedule,
                               const Tensor<T>& x, const Tensor<T>& output, const std::vector<int64_t>& from,
                               const std::vector<int64_t>& to) {
    ReverseStepRule rule = ReverseStepRule::of(teacher_cfg.noise_scheduler);
    rule.clip_sample = false;
    rule.legacy_sample_direction = false;
    const int64_t b = x.size(0), per = x.numel() / b;
    const Tensor<T> xc = x.contiguous(), oc = output.contiguous();
    Tensor<T> out(x.shape());
    for (int64_t i = 0; i < b; ++i) {
      const float abar_n = schedule.alphas_cumprod[static_cast<size_t>(from[i])];
      const float abar_m = schedule.alphas_cumprod[static_cast<size_t>(to[i])];
      const T sa = static_cast<T>(std::sqrt(abar_n)), sb = static_cast<T>(std::sqrt(1.0f - abar_n));
      const T pa = static_cast<T>(std::sqrt(abar_m)), pb = static_cast<T>(std::sqrt(1.0f - abar_m));
      for (int64_t k = i * per; k < (i + 1) * per; ++k) {
        const CleanAndNoise<T> p = clean_and_noise(rule, sa, sb, xc.data()[k], oc.data()[k], true);
        const T eps = noise_kind == SolverNoise::kModelOutput ? oc.data()[k] : p.eps;
        out.data()[k] = pa * p.x0 + pb * eps;
      }
    }
    return out;
  }

  std::shared_ptr<const DiffusionPolicy<T>> teacher_;
  std::shared_ptr<ConditionalUnet1D<T>> target_;
};

}  // namespace forediff
