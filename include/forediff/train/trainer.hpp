// The trainer behind forediff-train: DP3's training loop (seeded shuffled mini-batches, compute_loss,
// backward, optional gradient clipping, AdamW, LR schedule and EMA every batch) for DiffusionPolicy<float>
// on a DP3 zarr dataset, with validation loss, atomic checkpoints and bit-identical resume. A policy with
// the consistency generator (manicm) is distilled from the teacher checkpoint training.distill.teacher
// names (models/consistency_distillation.hpp): the optimiser then trains its U-Net only, and the target
// network follows after every step and is saved with the resume state. A policy with the score-distilled
// generator (sdm) is distilled from its teacher by score_train_step (models/score_distillation.hpp): a
// second optimiser trains the fake score, and the resume state holds it, its optimiser and the gradients
// the generator carries between its steps. With a communicator of several ranks (train/communicator.hpp)
// it trains data-parallel: rank 0's state goes to every rank at the start, each rank computes its
// reduction groups of every batch (train/gradient_reduction.hpp), the reduced gradient is applied on
// every rank alike, and rank 0 alone writes the run folder. Its pieces live beside it: the dataset and
// batches in data/policy_dataset.hpp, the resume file in resume_state.hpp, the JSONL log in
// train_log.hpp and the progress display in progress.hpp.
#pragma once

#include <algorithm>
#include <chrono>
#include <cmath>
#include <csignal>
#include <filesystem>
#include <functional>
#include <iostream>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/data/policy_dataset.hpp"
#include "forediff/io/directory_lock.hpp"
#include "forediff/io/json.hpp"
#include "forediff/io/safetensors.hpp"
#include "forediff/models/checkpoint.hpp"
#include "forediff/models/consistency_distillation.hpp"
#include "forediff/models/diffusion_policy.hpp"
#include "forediff/models/score_distillation.hpp"
#include "forediff/optim/ema.hpp"
#include "forediff/optim/lr_schedule.hpp"
#include "forediff/optim/optimizer.hpp"
#include "forediff/train/communicator.hpp"
#include "forediff/train/gradient_reduction.hpp"
#include "forediff/train/overlapped_reduction.hpp"
#include "forediff/train/progress.hpp"
#include "forediff/train/resume_state.hpp"
#include "forediff/train/train_config.hpp"
#include "forediff/train/train_log.hpp"

namespace forediff {

struct TrainerOptions {
  std::ostream* out = &std::cout;  // progress output
  ProgressMode progress = ProgressMode::kPlain;
  // When set and nonzero (a program's SIGINT handler sets it), the loop stops between steps and saves a
  // resumable state. The library installs no handler: signals belong to the program.
  const volatile std::sig_atomic_t* interrupt_flag = nullptr;
  // Called before each optimiser step with its 0-based index (monitoring and fault-injection tests).
  std::function<void(int64_t step, DiffusionPolicy<float>& policy)> before_step;
  // Called once the step's gradients are computed, before they are clipped, checked and applied (to
  // inspect or log them; fault-injection tests). Score distillation calls it before the generator's
  // steps only.
  std::function<void(int64_t step, DiffusionPolicy<float>& policy)> after_backward;
  // The ranks to train across (data-parallel, training.reduction_groups); null: this process alone. Only
  // rank 0 writes the run folder and the progress; the others need no access to it.
  Communicator* communicator = nullptr;
  // With a communicator: sum each rank's last reduction group over the ranks while its backward pass
  // runs (train/overlapped_reduction.hpp) rather than after it; the same bits either way.
  bool overlap_allreduce = true;
};

struct TrainResult {
  int64_t steps = 0;   // optimiser steps done in total (including those before a resume)
  int64_t epochs = 0;  // completed epochs
  bool interrupted = false;
  double last_loss = std::nan("");
  std::optional<double> val_loss;
};

// A dataset batch as the policy's loss takes it.
inline PolicyBatch<float> policy_batch(WindowBatch b) {
  PolicyBatch<float> out;
  out.obs.point_cloud = std::move(b.point_cloud);
  out.obs.agent_pos = std::move(b.agent_pos);
  out.obs.images = std::move(b.images);
  out.action = std::move(b.action);
  return out;
}

class Trainer {
 public:
  Trainer(TrainConfig config, std::string data_dir, std::string run_dir, TrainerOptions opt = {})
      : cfg_(std::move(config)),
        data_dir_(std::move(data_dir)),
        run_dir_(std::move(run_dir)),
        opt_(std::move(opt)),
        progress_(opt_.out, is_root() ? opt_.progress : ProgressMode::kNone, cfg_.training.log_every_steps) {}

  std::string checkpoint_path() const { return run_dir_ + "/checkpoint.safetensors"; }
  std::string resume_path() const { return run_dir_ + "/resume.safetensors"; }
  std::string log_path() const { return run_dir_ + "/log.jsonl"; }

  // The model being optimised and the EMA copy (the model itself when EMA is off); valid after run().
  DiffusionPolicy<float>& policy() { return *policy_; }
  DiffusionPolicy<float>& ema_policy() { return ema_ ? ema_->averaged() : *policy_; }
  const PreparedDataset& dataset() const { return data_; }
  const TrainConfig& config() const { return cfg_; }

  // Trains in run_dir, which one trainer at a time may use: a second one is refused, naming the first
  // (io/directory_lock.hpp). Across ranks, rank 0 reads the resume state and sends its state to the others.
  TrainResult run(bool resume = false) {
    std::optional<DirectoryLock> lock;
    if (is_root()) {
      std::filesystem::create_directories(run_dir_);
      lock.emplace(run_dir_, "train");
    }
    setup();
    if (resume && is_root()) load_resume();
    if (distributed()) share_root_state();
    if (is_root()) log_.open(log_path(), resume ? std::optional<int64_t>(step_) : std::nullopt);
    return loop();
  }

  // Mean loss over the validation windows with a fixed generator (independent of training's stream).
  std::optional<double> validation_loss() {
    if (data_.val_windows.empty()) return std::nullopt;
    NoGradGuard no_grad;
    Generator gen(cfg_.training.seed + 0x5eed);
    const int64_t n = static_cast<int64_t>(data_.val_windows.size()), bs = cfg_.training.batch_size;
    std::vector<int64_t> idx(static_cast<size_t>(n));
    for (int64_t i = 0; i < n; ++i) idx[static_cast<size_t>(i)] = i;
    double total = 0;
    for (int64_t s = 0; s < n; s += bs) {
      const int64_t m = std::min(bs, n - s);
      const PolicyBatch<float> b = policy_batch(gather_batch(data_, data_.val_windows, idx.data() + s, m));
      total += static_cast<double>(loss_of(b, gen).loss.value().item()) * static_cast<double>(m);
    }
    return total / static_cast<double>(n);
  }

 private:
  void setup() {
    data_ = prepare_dataset(data_dir_, cfg_.dataset_spec());
    // prepare_dataset checked the widths the configuration names; the others come from the data.
    cfg_.policy.state_dim = data_.state_dim();
    cfg_.policy.action_dim = data_.action_dim();
    cfg_.policy.validate();
    Generator init(cfg_.training.seed);
    policy_ = std::make_shared<DiffusionPolicy<float>>(cfg_.policy, init);
    const TrainingOptions& t = cfg_.training;
    const TrainingObjective objective = cfg_.policy.parts().objective;
    const bool score_distilled = objective == TrainingObjective::kScoreDistillation;
    const bool distilled = objective == TrainingObjective::kConsistencyDistillation || score_distilled;
    FOREDIFF_CHECK(!distilled || t.distill_teacher, "train: ", policy_kind_name(cfg_.policy.policy), " with the ",
                   generator_kind_name(cfg_.policy.generator), " generator is distilled from a teacher: set "
                   "training.distill.teacher to a dp3 or foresight checkpoint");
    FOREDIFF_CHECK(distilled || !t.distill_teacher, "train: training.distill.teacher is read only when distilling "
                   "(the consistency or score_distilled generator, e.g. policy manicm or sdm); ",
                   policy_kind_name(cfg_.policy.policy), " trains from scratch");
    FOREDIFF_CHECK(score_distilled || !t.distill_fake_score_lr, "train: training.distill.fake_score_lr is read "
                   "only by score distillation (policy sdm); ", policy_kind_name(cfg_.policy.policy),
                   " has no fake score");
    if (distilled) {
      std::shared_ptr<DiffusionPolicy<float>> teacher;
      try {
        teacher = load_policy_checkpoint<float>(*t.distill_teacher).policy;
      } catch (const Error& e) {
        fail("train: training.distill.teacher: ", e.what());
      }
      // The student takes the teacher's weights and normaliser (the teacher was trained on them).
      if (score_distilled)
        score_ = std::make_unique<ScoreDistillation<float>>(teacher, *policy_);
      else
        distill_ = std::make_unique<ConsistencyDistillation<float>>(teacher, *policy_);
    } else {
      policy_->normalizer().fit("action", data_.buffer["action"]);
      policy_->normalizer().fit("agent_pos", data_.buffer["agent_pos"]);
      if (cfg_.policy.uses_point_cloud()) policy_->normalizer().fit("point_cloud", data_.buffer["point_cloud"]);
    }
    policy_->train();
    optim_ = std::make_unique<AdamW<float>>(
        distill_  ? ConsistencyDistillation<float>::trainable_parameters(*policy_)
        : score_ ? ScoreDistillation<float>::generator_parameters(*policy_)
                 : policy_->named_parameters(),
        AdamWOptions{t.lr, t.beta1, t.beta2, t.eps, t.weight_decay});
    if (score_)
      fake_optim_ = std::make_unique<AdamW<float>>(
          score_->fake_score_parameters(),
          AdamWOptions{fake_score_lr(), t.beta1, t.beta2, t.eps, t.weight_decay});
    if (t.ema_enabled) ema_ = std::make_unique<EmaModel<float, DiffusionPolicy<float>>>(*policy_, t.ema);
    setup_reduction();
    const int64_t n = static_cast<int64_t>(data_.train_windows.size());
    steps_per_epoch_ = (n + t.batch_size - 1) / t.batch_size;  // DP3's loader keeps the last partial batch
    total_steps_ = steps_per_epoch_ * t.num_epochs;
    if (t.max_steps) total_steps_ = std::min(total_steps_, *t.max_steps);
    schedule_ = LrSchedule{parse_lr_schedule(t.lr_scheduler), t.lr_warmup_steps, total_steps_};
    train_gen_ = Generator(t.seed + 1);
    step_ = epoch_ = batch_in_epoch_ = 0;
    last_saved_step_ = -1;
  }

  // The permutation of training windows for an epoch: a function of (seed, epoch) only.
  std::vector<int64_t> epoch_order(int64_t epoch) const {
    const int64_t n = static_cast<int64_t>(data_.train_windows.size());
    std::vector<int64_t> order(static_cast<size_t>(n));
    for (int64_t i = 0; i < n; ++i) order[static_cast<size_t>(i)] = i;
    Generator g(cfg_.training.seed * 0x9E3779B97F4A7C15ULL + static_cast<uint64_t>(epoch) + 2);
    for (int64_t i = n - 1; i > 0; --i) std::swap(order[static_cast<size_t>(i)], order[static_cast<size_t>(g.randint(0, i + 1))]);
    return order;
  }

  bool interrupt_requested() const { return opt_.interrupt_flag && *opt_.interrupt_flag; }
  // Whether to stop before the next step; across ranks, when any rank was interrupted, so all stop at
  // the same step.
  bool stop_requested() {
    const bool here = interrupt_requested();
    return distributed() ? opt_.communicator->any(here) : here;
  }

  bool is_root() const { return !opt_.communicator || opt_.communicator->is_root(); }
  bool distributed() const { return opt_.communicator && opt_.communicator->size() > 1; }

  // The grouped reduction's checks and buffers (training.reduction_groups).
  void setup_reduction() {
    const TrainingOptions& t = cfg_.training;
    const int ranks = opt_.communicator ? opt_.communicator->size() : 1;
    FOREDIFF_CHECK(ranks == 1 || t.reduction_groups, "train: ", ranks,
                   " processes need training.reduction_groups "
                   "(a power of two, at least the process count): the batch's gradient is reduced over those "
                   "groups in a fixed order, so the result does not depend on the process count");
    if (!t.reduction_groups) return;
    FOREDIFF_CHECK(!score_,
                   "train: training.reduction_groups: score distillation (policy sdm) carries gradients "
                   "between its steps and trains in one process, without reduction groups");
    FOREDIFF_CHECK(ranks <= *t.reduction_groups, "train: ", ranks,
                   " processes for training.reduction_groups ", *t.reduction_groups,
                   ": each process needs at least one group");
    layout_ = FlatGradientLayout(optim_->parameters(), kReducedLossTerms);
    tree_ = PairwiseTreeSum(layout_.length());
    // Buckets of an eighth of the gradient, so the one the pass finishes last (whose sum cannot overlap
    // it) is small; at least 32 KB, below which a message's latency outweighs its transfer, and at most
    // the communicator's bucket (in doubles).
    const size_t bucket = std::clamp<size_t>(layout_.gradient_length() / 8, size_t(1) << 12, size_t(1) << 23);
    overlap_ = OverlappedReduction(layout_, bucket);
  }

  double fake_score_lr() const { return cfg_.training.distill_fake_score_lr.value_or(cfg_.training.lr); }

  // The training objective on a batch: the policy's own loss, or the distillation's (for score
  // distillation, the generator's loss L_G).
  LossTerms<float> loss_of(const PolicyBatch<float>& batch, Generator& gen) const {
    if (score_) {
      ScoreDistillationLossOptions<float> o;
      o.generator = &gen;
      o.epoch = epoch_;
      LossTerms<float> terms;
      terms.loss = score_->loss(*policy_, batch, o).generator_loss;
      terms.diffusion_loss = terms.loss.value().item();
      return terms;
    }
    if (distill_) {
      DistillationLossOptions<float> o;
      o.generator = &gen;
      o.epoch = static_cast<double>(epoch_);
      return distill_->loss(*policy_, batch, o);
    }
    LossOptions<float> o;
    o.generator = &gen;
    o.epoch = static_cast<double>(epoch_);
    return policy_->compute_loss(batch, o);
  }

  TrainResult loop() {
    TrainResult res;
    const TrainingOptions& t = cfg_.training;
    progress_.start(step_, total_steps_);
    bool interrupted = false;
    while (epoch_ < t.num_epochs && step_ < total_steps_) {
      if (batch_in_epoch_ == 0) order_ = epoch_order(epoch_);
      const int64_t n = static_cast<int64_t>(order_.size());
      while (batch_in_epoch_ < steps_per_epoch_ && step_ < total_steps_) {
        if (stop_requested()) {
          interrupted = true;
          break;
        }
        const int64_t s = batch_in_epoch_ * t.batch_size, m = std::min(t.batch_size, n - s);
        res.last_loss = train_step(order_.data() + s, m);
        ++batch_in_epoch_;
      }
      if (interrupted) break;
      if (batch_in_epoch_ < steps_per_epoch_) break;  // max_steps reached inside the epoch
      batch_in_epoch_ = 0;
      ++epoch_;
      if (epoch_ % t.val_every_epochs == 0) validate();
      if (epoch_ % t.checkpoint_every_epochs == 0 && epoch_ < t.num_epochs) save();
    }
    if (interrupted) {
      save(/*periodic=*/false);
      progress_.message("interrupted at step " + std::to_string(step_) + "; resumable state saved to " +
                        resume_path());
      res.interrupted = true;
    } else {
      if (!last_val_ || last_val_step_ != step_) validate();
      save();
      progress_.message("finished: " + std::to_string(step_) + " steps, " + std::to_string(epoch_) +
                        " epochs; checkpoint " + checkpoint_path());
    }
    res.steps = step_;
    res.epochs = epoch_;
    res.val_loss = last_val_;
    return res;
  }

  // The validation loss at the current step, logged (by rank 0, which alone writes the log).
  void validate() {
    if (!is_root()) return;
    last_val_ = validation_loss();
    last_val_step_ = step_;
    if (last_val_) log_.write({{"epoch", epoch_}, {"step", step_}, {"val_loss", *last_val_}});
  }

  double train_step(const int64_t* idx, int64_t m) {
    if (score_) return score_train_step(idx, m);
    if (cfg_.training.reduction_groups) return grouped_train_step(idx, m);
    const TrainingOptions& t = cfg_.training;
    if (opt_.before_step) opt_.before_step(step_, *policy_);
    const PolicyBatch<float> batch = policy_batch(gather_batch(data_, data_.train_windows, idx, m));
    const double lr = schedule_.lr(t.lr, step_);
    optim_->set_lr(lr);
    policy_->zero_grad();
    LossTerms<float> terms = loss_of(batch, train_gen_);
    const double loss = terms.loss.value().item();
    if (!std::isfinite(loss) || !std::isfinite(terms.diffusion_loss) ||
        !std::isfinite(terms.consistency_loss))
      stop_non_finite(detail::concat_message("the loss is ", loss));
    terms.loss.backward();
    if (opt_.after_backward) opt_.after_backward(step_, *policy_);
    apply_step(
        loss,
        {{"loss", loss},
         {"diffusion_loss", terms.diffusion_loss},
         {"consistency_loss", terms.consistency_loss},
         {"beta", terms.beta},
         {"lr", lr}},
        {0, 0, static_cast<double>(terms.loss.value().item()), static_cast<double>(terms.diffusion_loss),
         static_cast<double>(terms.consistency_loss), terms.beta, lr});
    return loss;
  }

  // The step's end, whichever way its gradients were formed: clipping, checks and AdamW, the distillation
  // target and the EMA, the log line (`line` plus the counters, the gradient norm and the EMA decay) and
  // the progress (`report` with the counters filled in). With `started`, the line adds the seconds since.
  void apply_step(double loss, nlohmann::json line, StepReport report,
                  const std::chrono::steady_clock::time_point* started = nullptr) {
    const std::optional<double> grad_norm = clip_check_and_step(*optim_, loss, "");
    if (distill_) distill_->update_target(*policy_);
    if (ema_) ema_->step(*policy_);
    line["step"] = step_;
    line["epoch"] = epoch_;
    if (grad_norm) line["grad_norm"] = *grad_norm;
    if (ema_) line["ema_decay"] = ema_->decay();
    if (started)
      line["step_seconds"] =
          std::chrono::duration<double>(std::chrono::steady_clock::now() - *started).count();
    if (is_root()) log_.write(line);
    ++step_;
    report.step = step_;
    report.epoch = epoch_;
    progress_.step(report);
  }

  // The loss terms the reduction sums beside the gradient: the loss, L_diff and L_cons.
  static constexpr size_t kReducedLossTerms = 3;

  // A step with training.reduction_groups (train/gradient_reduction.hpp): this rank's groups of the batch
  // `idx`, each a forward and backward pass on its samples, summed with the other ranks' in the fixed
  // tree. Every group draws its noise from its own generator, seeded by one draw of the training
  // generator per step, so a group draws the same on whichever rank computes it. The log line adds the
  // seconds the step and its allreduce took.
  double grouped_train_step(const int64_t* idx, int64_t m) {
    using Clock = std::chrono::steady_clock;
    const auto start = Clock::now();
    const TrainingOptions& t = cfg_.training;
    if (opt_.before_step) opt_.before_step(step_, *policy_);
    const double lr = schedule_.lr(t.lr, step_);
    optim_->set_lr(lr);
    NamedParameters<float> params = optim_->parameters();
    const int64_t groups = *t.reduction_groups;
    const auto [first, last] =
        rank_reduction_groups(opt_.communicator ? opt_.communicator->rank() : 0,
                              opt_.communicator ? opt_.communicator->size() : 1, groups);
    const uint64_t step_seed = train_gen_.next_u64();
    const bool overlap = opt_.communicator && opt_.overlap_allreduce;
    double beta = 0, allreduce_seconds = 0;
    tree_.reset();
    for (int64_t g = first; g < last; ++g) {
      std::vector<double>& leaf = tree_.next_leaf();
      const int64_t begin = reduction_group_begin(g, m, groups),
                    end = reduction_group_begin(g + 1, m, groups);
      const double weight = static_cast<double>(end - begin) / static_cast<double>(m);
      // The last group's hooks sum its buckets over the ranks as its backward pass finishes them.
      std::optional<OverlappedReduction::Pass> pass;
      if (overlap && g + 1 == last) pass.emplace(overlap_, params, weight, tree_, *opt_.communicator);
      if (end > begin) {
        policy_->zero_grad();
        Generator gen(step_seed + 0x9E3779B97F4A7C15ULL * static_cast<uint64_t>(g + 1));
        const PolicyBatch<float> batch =
            policy_batch(gather_batch(data_, data_.train_windows, idx + begin, end - begin));
        LossTerms<float> terms = loss_of(batch, gen);
        // A non-finite loss is found in the reduced sum, by every rank alike.
        terms.loss.backward();
        if (!pass) layout_.write_leaf(params, weight, leaf);
        double* extras = leaf.data() + layout_.extras_offset();
        extras[0] = weight * static_cast<double>(terms.loss.value().item());
        extras[1] = weight * static_cast<double>(terms.diffusion_loss);
        extras[2] = weight * static_cast<double>(terms.consistency_loss);
        beta = terms.beta;
      }
      if (!pass) {
        tree_.push();
        continue;
      }
      // allreduce_seconds: what the step waits for the sum after the pass.
      const auto reduce_start = Clock::now();
      pass->end_backward();
      pass->wait();
      allreduce_seconds = std::chrono::duration<double>(Clock::now() - reduce_start).count();
    }
    std::vector<double>& sum = tree_.sum();
    if (opt_.communicator && !overlap) {
      const auto reduce_start = Clock::now();
      opt_.communicator->allreduce_sum(sum.data(), sum.size());
      allreduce_seconds = std::chrono::duration<double>(Clock::now() - reduce_start).count();
    }
    const double* extras = sum.data() + layout_.extras_offset();
    const double loss = extras[0], diffusion_loss = extras[1], consistency_loss = extras[2];
    if (!std::isfinite(loss) || !std::isfinite(diffusion_loss) || !std::isfinite(consistency_loss))
      stop_non_finite(detail::concat_message("the loss is ", loss));
    layout_.read_gradients(sum, params);
    if (opt_.after_backward) opt_.after_backward(step_, *policy_);
    // Rank 0 computes group 0, which is never empty: its beta is the step's.
    apply_step(loss,
               {{"loss", loss},
                {"diffusion_loss", diffusion_loss},
                {"consistency_loss", consistency_loss},
                {"beta", beta},
                {"lr", lr},
                {"allreduce_seconds", allreduce_seconds}},
               {0, 0, loss, diffusion_loss, consistency_loss, beta, lr}, &start);
    return loss;
  }

  // Clips (training.grad_clip_norm), checks and applies an optimiser's gradients; returns their norm
  // before clipping when clipping. `network` prefixes the parameter's name in errors.
  std::optional<double> clip_check_and_step(AdamW<float>& optim, double loss, const std::string& network) {
    // A finite loss can still have a non-finite gradient (an overflow in backward); applied, it would turn
    // the weights, the EMA and the next checkpoint into NaN. Clipping computes the norm anyway, which is
    // NaN or infinite then; without clipping one pass over the gradients checks them.
    auto params = optim.parameters();
    std::optional<double> grad_norm;
    if (cfg_.training.grad_clip_norm) grad_norm = clip_grad_norm_(params, *cfg_.training.grad_clip_norm);
    const bool norm_ok = grad_norm && std::isfinite(*grad_norm);
    const std::string bad = norm_ok ? std::string() : first_nonfinite_gradient(params);
    if (!bad.empty())
      stop_non_finite(
          detail::concat_message("the gradient of ", network, bad, " is not finite (the loss is ", loss, ")"));
    if (grad_norm && !norm_ok)  // the norm overflowed with every gradient finite
      stop_non_finite(detail::concat_message("the gradient norm", network.empty() ? "" : " of ", network, " is ",
                                             *grad_norm, " (the loss is ", loss, ")"));
    optim.step();
    return grad_norm;
  }

  // SDM's step (models/score_distillation.hpp): both losses from one forward; in generator epochs the
  // generator's step (with what, as released, the fake-score loss left in its gradients since its last
  // step); the fake score's step every batch. Both LR schedules advance every batch, as released,
  // whether or not the generator steps. The generator's gradients are not zeroed here: they carry over.
  double score_train_step(const int64_t* idx, int64_t m) {
    const TrainingOptions& t = cfg_.training;
    if (opt_.before_step) opt_.before_step(step_, *policy_);
    const PolicyBatch<float> batch = policy_batch(gather_batch(data_, data_.train_windows, idx, m));
    const double lr = schedule_.lr(t.lr, step_), fake_lr = schedule_.lr(fake_score_lr(), step_);
    optim_->set_lr(lr);
    fake_optim_->set_lr(fake_lr);
    score_->fake_score().zero_grad();
    ScoreDistillationLossOptions<float> o;
    o.generator = &train_gen_;
    o.epoch = epoch_;
    const ScoreDistillationTerms<float> terms = score_->loss(*policy_, batch, o);
    const double generator_loss = terms.generator_loss.value().item();
    const double fake_loss = terms.fake_score_loss.value().item();
    if (!std::isfinite(generator_loss) || !std::isfinite(fake_loss))
      stop_non_finite(detail::concat_message("the generator loss is ", generator_loss, " and the fake-score loss ",
                                             fake_loss));
    std::optional<double> grad_norm;
    score_->backward(terms, *policy_, [&] {
      if (opt_.after_backward) opt_.after_backward(step_, *policy_);
      grad_norm = clip_check_and_step(*optim_, generator_loss, "");
    });
    const std::optional<double> fake_norm = clip_check_and_step(*fake_optim_, fake_loss, "the fake score's ");
    if (ema_) ema_->step(*policy_);
    nlohmann::json line{{"step", step_},
                        {"epoch", epoch_},
                        {"loss", generator_loss},
                        {"generator_loss", generator_loss},
                        {"fake_score_loss", fake_loss},
                        {"generator_update", terms.updates_generator},
                        {"lr", lr},
                        {"fake_score_lr", fake_lr}};
    if (grad_norm) line["grad_norm"] = *grad_norm;
    if (fake_norm) line["fake_score_grad_norm"] = *fake_norm;
    if (ema_) line["ema_decay"] = ema_->decay();
    log_.write(line);
    ++step_;
    // The progress line's "diff" is the fake score's (diffusion) loss.
    progress_.step({step_, epoch_, generator_loss, fake_loss, 0.0, 0.0, lr});
    return generator_loss;
  }

  // Ends a run whose step went non-finite, before anything of that step is applied or written, so the last
  // checkpoint (named in the message) keeps the last good weights.
  [[noreturn]] void stop_non_finite(const std::string& what) {
    progress_.end();
    const std::string kept = last_saved_step_ >= 0
                                 ? checkpoint_path() + " keeps the last good weights (step " +
                                       std::to_string(last_saved_step_) + ")"
                                 : "no checkpoint had been saved yet";
    fail("train: ", what, " at step ", step_, " (epoch ", epoch_, "); training stopped, ", kept);
  }

  // ---- checkpoints ----
  // The resume state and the checkpoint; a periodic or final save (not an interruption's, which falls
  // inside an epoch) also keeps checkpoint_epoch_<E> where the config asks for it.
  void save(bool periodic = true) {
    if (!is_root()) return;
    snapshot().write(resume_path());
    std::map<std::string, std::string> provenance{{"train_step", std::to_string(step_)},
                                                  {"train_epoch", std::to_string(epoch_)}};

    // The cloud sizes the policy was trained on and is to be evaluated on (docs/checkpoint_format.md).
    if (data_.buffer.has("point_cloud")) {
      provenance["train_num_points"] = std::to_string(data_.buffer["point_cloud"].size(1));
      if (cfg_.evaluation.num_points)
        provenance["eval_num_points"] = std::to_string(*cfg_.evaluation.num_points);
    }
    save_policy_checkpoint(checkpoint_path(), ema_policy(), provenance);
    if (periodic && cfg_.training.keep_epoch_checkpoints)
      save_policy_checkpoint(run_dir_ + "/checkpoint_epoch_" + std::to_string(epoch_) + ".safetensors",
                             ema_policy(), provenance);
    last_saved_step_ = step_;
  }

  // Everything the run continues from (resume_state.hpp).
  ResumeState snapshot() const {
    ResumeState state;
    state.model = policy_->full_state_dict();
    state.optimizer = optim_->state();
    if (ema_) state.ema = ema_->state();
    if (distill_) state.distill_target = distill_->target().state_dict();
    if (score_) {
      state.fake_score = score_->fake_score().state_dict();
      state.fake_score_optimizer = fake_optim_->state();
      for (const auto& [n, p] : optim_->parameters())
        if (p.grad().defined()) state.carried_grad.emplace(n, p.grad().contiguous().clone());
    }
    state.train_rng = train_gen_.state();
    state.step = step_;
    state.epoch = epoch_;
    state.batch_in_epoch = batch_in_epoch_;
    state.sampler_order = order_;
    state.policy_config = cfg_.policy.to_json().dump();
    state.train_config = cfg_.to_json().dump();
    return state;
  }

  void load_resume() {
    FOREDIFF_CHECK(std::filesystem::exists(resume_path()), "train: --resume: no resume state '", resume_path(), "'");
    restore(ResumeState::read(SafetensorsFile::read(resume_path())), resume_path());
    last_saved_step_ = step_;
  }

  // Rank 0's state (a fresh start's or the resumed one) on every rank, in the resume file's layout.
  void share_root_state() {
    std::vector<uint8_t> bytes;
    if (is_root()) bytes = snapshot().serialize();
    opt_.communicator->broadcast(bytes, 0);
    if (!is_root()) {
      const std::string source = "rank 0's training state";
      restore(ResumeState::read(SafetensorsFile::parse(std::move(bytes), source)), source);
    }
  }

  // Continues from `state`; `source` names where it came from in errors.
  void restore(const ResumeState& state, const std::string& source) {
    FOREDIFF_CHECK(parse_json_text(state.policy_config, "train: " + source + ": the policy configuration") ==
                       cfg_.policy.to_json(),
                   "train: ", source, ": the policy configuration differs from this run's (",
                   cfg_.policy.to_json().dump(), "): ", state.policy_config);
    try {
      // full_state_dict's layout: the modules' tensors, and the normaliser's under "normalizer.".
      StateDict<float> modules, normalizer;
      for (const auto& [name, t] : state.model)
        (name.rfind("normalizer.", 0) == 0 ? normalizer : modules).emplace(name, t);
      load_state_dict(*policy_, modules, LoadOptions{});
      policy_->normalizer().load_state_dict(normalizer, "normalizer.");
      optim_->load_state(state.optimizer);
      if (ema_) ema_->load_state(state.ema ? *state.ema : OptimizerState<float>{});
      if (distill_) load_state_dict(distill_->target(), state.distill_target, LoadOptions{});
      if (score_) {
        load_state_dict(score_->fake_score(), state.fake_score, LoadOptions{});
        fake_optim_->load_state(state.fake_score_optimizer ? *state.fake_score_optimizer : OptimizerState<float>{});
        load_carried_gradients(state.carried_grad);
      }
    } catch (const Error& e) {
      fail(source, ": ", e.what());
    }
    train_gen_.set_state(state.train_rng);
    step_ = state.step;
    epoch_ = state.epoch;
    batch_in_epoch_ = state.batch_in_epoch;
    FOREDIFF_CHECK(step_ >= 0 && epoch_ >= 0 && batch_in_epoch_ >= 0 && batch_in_epoch_ <= steps_per_epoch_,
                   source, ": invalid counters (step ", step_, ", epoch ", epoch_, ", batch ",
                   batch_in_epoch_, ")");
    if (batch_in_epoch_ > 0) {
      const size_t windows = data_.train_windows.size();
      FOREDIFF_CHECK(state.sampler_order.size() == windows, source,
                     ": the sampler order does not match the dataset's ", windows, " training windows");
      for (int64_t i : state.sampler_order)
        FOREDIFF_CHECK(i >= 0 && i < static_cast<int64_t>(windows), source,
                       ": sampler order holds an index out of range");
      order_ = state.sampler_order;
    }
  }

  // The generator's gradients as saved (those without an entry had none).
  void load_carried_gradients(const std::map<std::string, Tensor<float>>& saved) {
    size_t used = 0;
    for (const auto& [n, p] : optim_->parameters()) {
      Variable<float> param = p;
      param.zero_grad();
      const auto it = saved.find(n);
      if (it == saved.end()) continue;
      FOREDIFF_CHECK(it->second.shape() == param.value().shape(), "carried_grad.", n, " has shape ",
                     to_string(it->second.shape()), ", the parameter ", to_string(param.value().shape()));
      param.grad() = it->second.contiguous().clone();
      ++used;
    }
    FOREDIFF_CHECK(used == saved.size(), "carried_grad holds gradients of parameters the generator does not have");
  }

  TrainConfig cfg_;
  std::string data_dir_, run_dir_;
  TrainerOptions opt_;
  TrainProgress progress_;
  TrainLog log_;
  PreparedDataset data_;
  std::shared_ptr<DiffusionPolicy<float>> policy_;
  std::unique_ptr<AdamW<float>> optim_;
  std::unique_ptr<EmaModel<float, DiffusionPolicy<float>>> ema_;
  std::unique_ptr<ConsistencyDistillation<float>> distill_;  // set when distilling (manicm)
  std::unique_ptr<ScoreDistillation<float>> score_;          // set when score-distilling (sdm)
  std::unique_ptr<AdamW<float>> fake_optim_;                 // the fake score's, with score_
  LrSchedule schedule_;
  Generator train_gen_;
  std::vector<int64_t> order_;
  int64_t steps_per_epoch_ = 0, total_steps_ = 0;
  int64_t step_ = 0, epoch_ = 0, batch_in_epoch_ = 0, last_saved_step_ = -1;
  int64_t last_val_step_ = -1;
  std::optional<double> last_val_;
  FlatGradientLayout layout_;  // with training.reduction_groups
  PairwiseTreeSum tree_;
  OverlappedReduction overlap_;
};

}  // namespace forediff
