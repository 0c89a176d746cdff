// SDM Policy's score and distribution matching distillation (BofangJia/SDM-Policy at f03ec47,
// SDM/train_sdm.py) of a diffusion teacher into an sdm student, whose generator G is its U-Net queried at
// score_distillation.generator_timestep (diffusion/score_distilled.hpp).
//
// Three U-Nets start from the teacher's: the generator G (the student's, trained), the fake score D
// (trained by its own optimiser) and the real score R (the teacher's, frozen); the encoder is the
// teacher's, frozen, and so is the normaliser. Per batch, with z, eps' ~ N(0, I) and
// t = (k + 1) T / K - 1, k ~ U{0..K-1} per sample (K = score_distillation.solver_steps):
//   x_g = G(z, generator_timestep),   x_t = sqrt(abar_t) x_g + sqrt(1 - abar_t) eps'   (x_t depends on G)
//   s_N = -(x_t - alpha_t N(x_t, t)) / sigma_t^2 for N = R (no gradients) and D     (alpha = sqrt(abar),
//   g   = nan_to_num((s_D - s_R) / mean|s_R|)      (one normaliser over the whole batch)  sigma = sqrt(1 - abar))
//   L_G = 0.5 mean (x_g - sg(x_g - g))^2            (its gradient g / N reaches G only)
//   L_D = mean (D(x_t, t) - x_g)^2
// G steps on L_G in the epochs e with e % generator_every_epochs == 0; D steps on L_D every batch. No
// data action enters either loss.
//
// The released code has two gradient defects, kept by default and switched off one by one:
//   - detach_fake_score_target: x_g is not detached in L_D, so L_D's gradient reaches G through x_g (and,
//     either way, through x_t);
//   - isolate_generator_gradients: G's gradients are zeroed right after its step, before L_D's backward,
//     so what L_D leaves in them stays there until G's next step: each G step carries the L_D gradients
//     of every batch since the last one (after a pause of generator_every_epochs - 1 epochs, all of
//     them). Isolated, G's step takes L_G's gradient alone and nothing of L_D reaches G.
// As released, L_D's backward runs after G's step, on a graph PyTorch built with the weights before it;
// here it is taken at the forward's weights (as if before the step) and set aside while G steps.
#pragma once

#include <cmath>
#include <functional>
#include <limits>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "forediff/models/consistency_distillation.hpp"
#include "forediff/models/diffusion_policy.hpp"

namespace forediff {

template <class T>
struct ScoreDistillationLossOptions {
  const Tensor<T>* generator_noise = nullptr;          // z [B, horizon, Da]
  const std::vector<int64_t>* score_indices = nullptr; // [B], each in [0, solver_steps): t = the k-th solver timestep
  const Tensor<T>* score_noise = nullptr;              // eps' [B, horizon, Da]
  Generator* generator = nullptr;  // used for what is not given, in the released order: z, the indices, eps'
  int64_t epoch = 0;               // picks whether G is updated
};

template <class T>
struct ScoreDistillationTerms {
  Variable<T> generator_loss;   // L_G
  Variable<T> fake_score_loss;  // L_D
  bool updates_generator = false;  // a generator epoch: G steps on L_G
};

template <class T>
class ScoreDistillation {
 public:
  // Checks that the student can learn from the teacher, then gives the student the teacher's encoder,
  // U-Net and normaliser, and makes the fake score a copy of that U-Net.
  ScoreDistillation(std::shared_ptr<const DiffusionPolicy<T>> teacher, DiffusionPolicy<T>& student)
      : teacher_(std::move(teacher)) {
    FOREDIFF_CHECK(teacher_ != nullptr, "score distillation: no teacher");
    const PolicyConfig& tc = teacher_->config();
    const PolicyConfig& sc = student.config();
    FOREDIFF_CHECK(sc.parts().objective == TrainingObjective::kScoreDistillation, "score distillation: the student (",
                   policy_kind_name(sc.policy), ", generator ", generator_kind_name(sc.generator),
                   ") is not score-distilled; use the score_distilled generator (sdm)");
    FOREDIFF_CHECK(tc.noise_scheduler.prediction_type == PredictionType::Sample,
                   "score distillation: the teacher's noise_scheduler.prediction_type must be \"sample\" (its output is "
                   "read as x0 by the score function)");
    detail::adopt_teacher(*teacher_, student, "score distillation");
    fake_ = std::dynamic_pointer_cast<ConditionalUnet1D<T>>(teacher_->model->clone());
    FOREDIFF_CHECK(fake_ != nullptr, "score distillation: the teacher's U-Net did not clone");
  }

  const DiffusionPolicy<T>& teacher() const { return *teacher_; }
  const ConditionalUnet1D<T>& real_score() const { return *teacher_->model; }
  ConditionalUnet1D<T>& fake_score() { return *fake_; }
  const ConditionalUnet1D<T>& fake_score() const { return *fake_; }

  // What the generator's optimiser trains, under the student's own names (model.*); the encoder stays
  // the teacher's.
  static NamedParameters<T> generator_parameters(const DiffusionPolicy<T>& student) {
    return student.model->named_parameters("model.");
  }
  // What the fake score's optimiser trains, under the U-Net's names.
  NamedParameters<T> fake_score_parameters() const { return fake_->named_parameters(); }

  ScoreDistillationTerms<T> loss(const DiffusionPolicy<T>& student, const PolicyBatch<T>& batch,
                                 const ScoreDistillationLossOptions<T>& opt = {}) const {
    const PolicyConfig& cfg = student.config();
    const ScoreDistillationConfig& sd = cfg.score_distillation;
    typename DiffusionPolicy<T>::Condition cond;
    {
      NoGradGuard no_grad;  // the encoder is frozen: G is a constant
      cond = student.encode(batch.obs, /*with_future=*/false);
    }
    const int64_t b = cond.global_cond.size(0);
    const Shape shape{b, cfg.horizon, cfg.action_dim};
    const char* op = "score distillation loss";
    const Tensor<T> z = detail::given_or_drawn_noise(opt.generator_noise, shape, opt.generator, op, "generator_noise");
    const std::vector<int64_t> index =
        detail::given_or_drawn_indices(opt.score_indices, b, sd.solver_steps, opt.generator, op, "score_indices");
    const Tensor<T> eps = detail::given_or_drawn_noise(opt.score_noise, shape, opt.generator, op, "score_noise");
    const std::vector<int64_t> solver = sd.score_timesteps(cfg.noise_scheduler.num_train_timesteps);
    std::vector<int64_t> ts(static_cast<size_t>(b));
    for (int64_t i = 0; i < b; ++i) ts[static_cast<size_t>(i)] = solver[static_cast<size_t>(index[i])];
    const NoiseSchedule schedule = cfg.noise_scheduler.make_schedule();

    // The generator's sample, with gradients, and its noised copy (add_noise's coefficients, taken in T).
    const Variable<T> x_g =
        student.denoise(Variable<T>(z), Tensor<T>::full({b}, static_cast<T>(sd.generator_timestep)), cond);
    const int64_t per = z.numel() / b;
    Tensor<T> noise_scale(shape), noise_part(shape);
    const Tensor<T> eps_c = eps.contiguous();
    for (int64_t i = 0; i < b; ++i) {
      const T abar = static_cast<T>(schedule.alphas_cumprod[static_cast<size_t>(ts[i])]);
      const T sa = std::sqrt(abar), sb = std::sqrt(T(1) - abar);
      for (int64_t k = i * per; k < (i + 1) * per; ++k) {
        noise_scale.data()[k] = sa;
        noise_part.data()[k] = sb * eps_c.data()[k];
      }
    }
    const Variable<T> x_t = add(mul(Variable<T>(noise_scale), x_g), Variable<T>(noise_part));
    Tensor<T> t_score({b});
    for (int64_t i = 0; i < b; ++i) t_score.data()[i] = static_cast<T>(ts[i]);

    // Isolated, nothing of L_D reaches G: D's input and target need no path back to it.
    const bool isolated = sd.isolate_generator_gradients;
    const Variable<T> fake_input = isolated ? x_t.detach() : x_t;
    const Variable<T> fake_out = fake_->forward(fake_input, t_score, cond.global_cond, Variable<T>());
    Tensor<T> real_out;
    {
      NoGradGuard no_grad;
      real_out = teacher_->model->forward(x_t.detach(), t_score, cond.global_cond, Variable<T>()).value();
    }
    const Tensor<T> g = normalised_score_difference(schedule, ts, x_t.value(), fake_out.value(), real_out);
    ScoreDistillationTerms<T> terms;
    terms.updates_generator = sd.updates_generator(opt.epoch);
    const Tensor<T> pulled = sub(x_g.value(), g);  // sg(x_g - g)
    terms.generator_loss = mul_scalar(mse_loss(x_g, Variable<T>(pulled)), T(0.5));
    const bool detached = sd.detach_fake_score_target || isolated;
    terms.fake_score_loss = mse_loss(fake_out, detached ? x_g.detach() : x_g);
    return terms;
  }

  // One batch's backward passes, in the training step's order. G's gradients hold, on entry, what earlier
  // batches left there (as released; isolated, they are zeroed first). In a generator epoch L_G's
  // gradient joins them and generator_step() is called to clip and apply them, after which they are
  // zeroed. L_D's gradient goes to D and, as released, into G's gradients for G's next step, which is
  // where they stand on return. D's gradients must be zero on entry; the caller steps D after the return.
  void backward(const ScoreDistillationTerms<T>& terms, DiffusionPolicy<T>& student,
                const std::function<void()>& generator_step) const {
    const std::vector<Variable<T>> g_params = student.model->parameters();
    const bool isolated = student.config().score_distillation.isolate_generator_gradients;
    if (isolated)
      for (Variable<T> p : g_params) p.zero_grad();
    if (!terms.updates_generator) {
      terms.fake_score_loss.backward();
      return;
    }
    terms.generator_loss.backward(Tensor<T>(), /*retain_graph=*/!isolated);
    if (isolated) {  // L_D does not reach G: the order does not matter
      generator_step();
      for (Variable<T> p : g_params) p.zero_grad();
      terms.fake_score_loss.backward();
      return;
    }
    // L_D's gradient into G is taken at the forward's weights, so before G's step, and set aside meanwhile.
    std::vector<Tensor<T>> step_grads = take_gradients(g_params);
    terms.fake_score_loss.backward();
    std::vector<Tensor<T>> carried = take_gradients(g_params);
    put_gradients(g_params, std::move(step_grads));
    generator_step();
    put_gradients(g_params, std::move(carried));
  }

 private:
  // g = nan_to_num((s_D - s_R) / mean|s_R|) with s_N = -(x_t - alpha_t out_N) / sigma_t^2; alpha_t and
  // sigma_t are float32 square roots of the schedule, as the released alpha_schedule and sigma_schedule.
  static Tensor<T> normalised_score_difference(const NoiseSchedule& schedule, const std::vector<int64_t>& ts,
                                               const Tensor<T>& x_t, const Tensor<T>& fake_out,
                                               const Tensor<T>& real_out) {
    const int64_t b = x_t.size(0), per = x_t.numel() / b;
    const Tensor<T> x = x_t.contiguous(), fo = fake_out.contiguous(), ro = real_out.contiguous();
    Tensor<T> s_fake(x.shape()), s_real(x.shape());
    double abs_sum = 0;
    for (int64_t i = 0; i < b; ++i) {
      const float abar = schedule.alphas_cumprod[static_cast<size_t>(ts[static_cast<size_t>(i)])];
      const T alpha = static_cast<T>(std::sqrt(abar)), sigma = static_cast<T>(std::sqrt(1.0f - abar));
      const T sigma_sq = sigma * sigma;
      for (int64_t k = i * per; k < (i + 1) * per; ++k) {
        s_fake.data()[k] = -(x.data()[k] - alpha * fo.data()[k]) / sigma_sq;
        s_real.data()[k] = -(x.data()[k] - alpha * ro.data()[k]) / sigma_sq;
        abs_sum += std::abs(static_cast<double>(s_real.data()[k]));
      }
    }
    const T norm = static_cast<T>(abs_sum / static_cast<double>(x.numel()));
    Tensor<T> g(x.shape());
    for (int64_t k = 0; k < g.numel(); ++k) {
      const T v = (s_fake.data()[k] - s_real.data()[k]) / norm;
      // torch.nan_to_num: NaN to 0, infinities to the largest finite values.
      g.data()[k] = std::isnan(v) ? T(0)
                    : std::isinf(v) ? (v > 0 ? std::numeric_limits<T>::max() : std::numeric_limits<T>::lowest())
                                    : v;
    }
    return g;
  }

  static std::vector<Tensor<T>> take_gradients(const std::vector<Variable<T>>& params) {
    std::vector<Tensor<T>> out;
    for (Variable<T> p : params) {
      out.push_back(p.grad());
      p.zero_grad();
    }
    return out;
  }
  static void put_gradients(const std::vector<Variable<T>>& params, std::vector<Tensor<T>> grads) {
    for (size_t i = 0; i < params.size(); ++i) {
      Variable<T> p = params[i];
      p.grad() = std::move(grads[i]);
    }
  }

  std::shared_ptr<const DiffusionPolicy<T>> teacher_;
  std::shared_ptr<ConditionalUnet1D<T>> fake_;
};

}  // namespace forediff
