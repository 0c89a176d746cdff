// The trainer behind forediff-train: DP3's training loop (seeded shuffled mini-batches, compute_loss,
// backward, optional gradient clipping, AdamW, LR schedule and EMA every batch) for DiffusionPolicy<float>
// on a DP3 zarr dataset, with a JSONL log, validation loss, atomic checkpoints and bit-identical resume.
#pragma once

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <csignal>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iomanip>
#include <iostream>
#include <memory>
#include <optional>
#include <sstream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/core/threading.hpp"
#include "forediff/data/point_cloud.hpp"
#include "forediff/data/replay_buffer.hpp"
#include "forediff/data/sequence_sampler.hpp"
#include "forediff/io/atomic_file.hpp"
#include "forediff/io/safetensors.hpp"
#include "forediff/models/checkpoint.hpp"
#include "forediff/models/diffusion_policy.hpp"
#include "forediff/optim/ema.hpp"
#include "forediff/optim/lr_schedule.hpp"
#include "forediff/optim/optimizer.hpp"
#include "forediff/train/train_config.hpp"

namespace forediff {

inline constexpr const char* kResumeFormat = "forediff-train-resume/1";

// Set by the SIGINT handler; the training loop checks it between steps and saves a resumable state.
inline volatile std::sig_atomic_t g_train_interrupted = 0;
inline void train_sigint_handler(int) { g_train_interrupted = 1; }
inline void install_train_sigint_handler() { std::signal(SIGINT, train_sigint_handler); }

enum class ProgressMode { kAuto, kBar, kPlain, kNone };

struct TrainerOptions {
  std::ostream* out = &std::cout;  // progress output
  ProgressMode progress = ProgressMode::kAuto;  // auto: a bar when stdout is a terminal, else plain lines
  const volatile std::sig_atomic_t* interrupt_flag = &g_train_interrupted;
  // Called before each optimiser step with its 0-based index (monitoring and fault-injection tests).
  std::function<void(int64_t step, DiffusionPolicy<float>& policy)> before_step;
  // Called once the step's gradients are computed, before they are clipped, checked and applied (to
  // inspect or log them; fault-injection tests).
  std::function<void(int64_t step, DiffusionPolicy<float>& policy)> after_backward;
};

struct TrainResult {
  int64_t steps = 0;   // optimiser steps done in total (including those before a resume)
  int64_t epochs = 0;  // completed epochs
  bool interrupted = false;
  double last_loss = std::nan("");
  std::optional<double> val_loss;
};

// A dataset prepared for a policy: arrays renamed point_cloud / agent_pos / action, clouds reduced to
// num_points, and the train / validation windows.
struct PreparedDataset {
  ReplayBuffer<float> buffer;
  std::vector<SequenceWindow> train_windows, val_windows;
  int64_t n_train_episodes = 0, n_val_episodes = 0;
};

inline PreparedDataset prepare_dataset(const std::string& store, TrainConfig& cfg) {
  const bool pc = cfg.policy.uses_point_cloud();
  std::vector<std::string> keys{cfg.data.state_key, cfg.data.action_key};
  if (pc) keys.push_back(cfg.data.point_cloud_key);
  ReplayBuffer<float> raw = ReplayBuffer<float>::load(store, keys);
  FOREDIFF_CHECK(raw.n_episodes() > 0 && raw.n_frames() > 0, "train: dataset '", store, "' has no frames");
  std::map<std::string, Tensor<float>> arrays;
  auto flat2 = [&](const std::string& key, const char* role) {
    const Tensor<float>& t = raw[key];
    FOREDIFF_CHECK(t.dim() == 2, "train: data/", key, " (", role, ") must be [T, D], has shape ", to_string(t.shape()));
    return t;
  };
  arrays["agent_pos"] = flat2(cfg.data.state_key, "state");
  arrays["action"] = flat2(cfg.data.action_key, "action");
  const int64_t ds = arrays["agent_pos"].size(1), da = arrays["action"].size(1);
  if (!cfg.state_dim_given) cfg.policy.state_dim = ds;
  if (!cfg.action_dim_given) cfg.policy.action_dim = da;
  FOREDIFF_CHECK(cfg.policy.state_dim == ds, "train: policy.state_dim is ", cfg.policy.state_dim, " but data/",
                 cfg.data.state_key, " has shape ", to_string(arrays["agent_pos"].shape()));
  FOREDIFF_CHECK(cfg.policy.action_dim == da, "train: policy.action_dim is ", cfg.policy.action_dim, " but data/",
                 cfg.data.action_key, " has shape ", to_string(arrays["action"].shape()));
  if (pc) {
    const Tensor<float>& cloud = raw[cfg.data.point_cloud_key];
    const int64_t need = cfg.policy.use_pc_color ? 6 : 3;
    FOREDIFF_CHECK(cloud.dim() == 3 && cloud.size(2) >= need, "train: data/", cfg.data.point_cloud_key,
                   " must be [T, N, C] with C >= ", need, ", has shape ", to_string(cloud.shape()));
    const int64_t t = cloud.size(0), n = cloud.size(1), c = cloud.size(2);
    const int64_t k = cfg.data.num_points ? std::min(*cfg.data.num_points, n) : n;
    if (k == n) {
      arrays["point_cloud"] = cloud;
    } else {
      Tensor<float> reduced({t, k, c});
      parallel_for_chunks(t, 8, [&](int64_t b, int64_t e) {
        for (int64_t f = b; f < e; ++f) {
          const Tensor<float> r = farthest_point_sample(cloud.select(0, f), k);
          std::copy(r.data(), r.data() + k * c, reduced.data() + f * k * c);
        }
      });
      arrays["point_cloud"] = reduced;
    }
  }
  PreparedDataset d;
  d.buffer = ReplayBuffer<float>::from_tensors(std::move(arrays), raw.episode_ends(), store);
  const TrainingOptions& tr = cfg.training;
  const EpisodeSplit split = split_episodes(d.buffer.n_episodes(), tr.val_ratio, tr.seed, tr.max_train_episodes);
  for (bool b : split.train_mask) d.n_train_episodes += b;
  for (bool b : split.val_mask) d.n_val_episodes += b;
  // DP3 holds out the val-mask episodes only; episodes dropped by max_train_episodes are unused.
  const std::vector<bool> val_only = get_val_mask(d.buffer.n_episodes(), tr.val_ratio, tr.seed);
  d.n_val_episodes = 0;
  for (bool b : val_only) d.n_val_episodes += b;
  const int64_t h = cfg.policy.horizon;
  d.train_windows = create_sequence_indices(d.buffer.episode_ends(), h, split.train_mask,
                                            cfg.policy.n_obs_steps - 1, cfg.policy.n_action_steps - 1);
  d.val_windows = create_sequence_indices(d.buffer.episode_ends(), h, val_only, cfg.policy.n_obs_steps - 1,
                                          cfg.policy.n_action_steps - 1);
  FOREDIFF_CHECK(!d.train_windows.empty(), "train: no training windows (", d.n_train_episodes,
                 " training episodes, horizon ", h, ")");
  return d;
}

// Gathers windows into a batch: observations for the frames the policy reads (n_obs_steps, plus the
// foresight target for ForeDiffusion) and the whole horizon of actions, with DP3's edge padding.
inline PolicyBatch<float> gather_batch(const PreparedDataset& d, const PolicyConfig& pc,
                                       const std::vector<SequenceWindow>& windows, const int64_t* idx, int64_t n) {
  const int64_t frames = pc.observation_frames_for_training(), h = pc.horizon;
  auto frame_of = [](const SequenceWindow& w, int64_t r) {
    return r < w.sample_start ? w.buffer_start
           : r >= w.sample_end ? w.buffer_end - 1
                               : w.buffer_start + (r - w.sample_start);
  };
  auto gather = [&](const std::string& key, int64_t rows) {
    const Tensor<float>& src = d.buffer[key];
    const int64_t row = src.numel() / src.size(0);
    Shape shape = src.shape();
    shape[0] = rows;
    shape.insert(shape.begin(), n);
    Tensor<float> out(shape);
    for (int64_t b = 0; b < n; ++b) {
      const SequenceWindow& w = windows[static_cast<size_t>(idx[b])];
      for (int64_t r = 0; r < rows; ++r) {
        const int64_t f = frame_of(w, r);
        std::copy(src.data() + f * row, src.data() + (f + 1) * row, out.data() + (b * rows + r) * row);
      }
    }
    return out;
  };
  PolicyBatch<float> batch;
  batch.obs.agent_pos = gather("agent_pos", frames);
  if (pc.uses_point_cloud()) batch.obs.point_cloud = gather("point_cloud", frames);
  batch.action = gather("action", h);
  return batch;
}

class Trainer {
 public:
  Trainer(TrainConfig config, std::string data_dir, std::string run_dir, TrainerOptions opt = {})
      : cfg_(std::move(config)), data_dir_(std::move(data_dir)), run_dir_(std::move(run_dir)), opt_(std::move(opt)) {}

  std::string checkpoint_path() const { return run_dir_ + "/checkpoint.safetensors"; }
  std::string resume_path() const { return run_dir_ + "/resume.safetensors"; }
  std::string log_path() const { return run_dir_ + "/log.jsonl"; }

  // The model being optimised and the EMA copy (the model itself when EMA is off); valid after run().
  DiffusionPolicy<float>& policy() { return *policy_; }
  DiffusionPolicy<float>& ema_policy() { return ema_ ? ema_->averaged() : *policy_; }
  const PreparedDataset& dataset() const { return data_; }
  const TrainConfig& config() const { return cfg_; }

  TrainResult run(bool resume = false) {
    setup();
    if (resume) load_resume();
    open_log(resume);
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
      const PolicyBatch<float> b = gather_batch(data_, cfg_.policy, data_.val_windows, idx.data() + s, m);
      LossOptions<float> lo;
      lo.generator = &gen;
      lo.epoch = static_cast<double>(epoch_);
      total += static_cast<double>(policy_->compute_loss(b, lo).loss.value().item()) * static_cast<double>(m);
    }
    return total / static_cast<double>(n);
  }

 private:
  void setup() {
    std::filesystem::create_directories(run_dir_);
    data_ = prepare_dataset(data_dir_, cfg_);
    cfg_.policy.validate();
    Generator init(cfg_.training.seed);
    policy_ = std::make_shared<DiffusionPolicy<float>>(cfg_.policy, init);
    policy_->normalizer().fit("action", data_.buffer["action"]);
    policy_->normalizer().fit("agent_pos", data_.buffer["agent_pos"]);
    if (cfg_.policy.uses_point_cloud()) policy_->normalizer().fit("point_cloud", data_.buffer["point_cloud"]);
    policy_->train();
    const TrainingOptions& t = cfg_.training;
    optim_ = std::make_unique<AdamW<float>>(policy_->named_parameters(),
                                            AdamWOptions{t.lr, t.beta1, t.beta2, t.eps, t.weight_decay});
    if (t.ema_enabled) ema_ = std::make_unique<EmaModel<float, DiffusionPolicy<float>>>(*policy_, t.ema);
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

  TrainResult loop() {
    TrainResult res;
    const TrainingOptions& t = cfg_.training;
    start_time_ = std::chrono::steady_clock::now();
    start_step_ = step_;
    bool stop_interrupt = false;
    while (epoch_ < t.num_epochs && step_ < total_steps_) {
      if (batch_in_epoch_ == 0) order_ = epoch_order(epoch_);
      const int64_t n = static_cast<int64_t>(order_.size());
      while (batch_in_epoch_ < steps_per_epoch_ && step_ < total_steps_) {
        if (opt_.interrupt_flag && *opt_.interrupt_flag) {
          stop_interrupt = true;
          break;
        }
        const int64_t s = batch_in_epoch_ * t.batch_size, m = std::min(t.batch_size, n - s);
        res.last_loss = train_step(order_.data() + s, m);
        ++batch_in_epoch_;
      }
      if (stop_interrupt) break;
      if (batch_in_epoch_ < steps_per_epoch_) break;  // max_steps reached inside the epoch
      batch_in_epoch_ = 0;
      ++epoch_;
      if (epoch_ % t.val_every_epochs == 0) {
        last_val_ = validation_loss();
        last_val_step_ = step_;
        if (last_val_) log({{"epoch", epoch_}, {"step", step_}, {"val_loss", *last_val_}});
      }
      if (epoch_ % t.checkpoint_every_epochs == 0 && epoch_ < t.num_epochs) save();
    }
    end_progress();
    if (stop_interrupt) {
      save();
      message("interrupted at step " + std::to_string(step_) + "; resumable state saved to " + resume_path());
      res.interrupted = true;
    } else {
      if (!last_val_ || last_val_step_ != step_) {
        last_val_ = validation_loss();
        last_val_step_ = step_;
        if (last_val_) log({{"epoch", epoch_}, {"step", step_}, {"val_loss", *last_val_}});
      }
      save();
      message("finished: " + std::to_string(step_) + " steps, " + std::to_string(epoch_) + " epochs; checkpoint " +
              checkpoint_path());
    }
    res.steps = step_;
    res.epochs = epoch_;
    res.val_loss = last_val_;
    return res;
  }

  double train_step(const int64_t* idx, int64_t m) {
    const TrainingOptions& t = cfg_.training;
    if (opt_.before_step) opt_.before_step(step_, *policy_);
    const PolicyBatch<float> batch = gather_batch(data_, cfg_.policy, data_.train_windows, idx, m);
    const double lr = schedule_.lr(t.lr, step_);
    optim_->set_lr(lr);
    policy_->zero_grad();
    LossOptions<float> lo;
    lo.generator = &train_gen_;
    lo.epoch = static_cast<double>(epoch_);
    LossTerms<float> terms = policy_->compute_loss(batch, lo);
    const double loss = terms.loss.value().item();
    if (!std::isfinite(loss) || !std::isfinite(terms.diffusion_loss) ||
        !std::isfinite(terms.consistency_loss))
      stop_non_finite(detail::concat_message("the loss is ", loss));
    terms.loss.backward();
    if (opt_.after_backward) opt_.after_backward(step_, *policy_);
    // A finite loss can still have a non-finite gradient (an overflow in backward); applied, it would turn
    // the weights, the EMA and the next checkpoint into NaN. Clipping computes the norm anyway, which is
    // NaN or infinite then; without clipping one pass over the gradients checks them.
    auto params = optim_->parameters();
    std::optional<double> grad_norm;
    if (t.grad_clip_norm) grad_norm = clip_grad_norm_(params, *t.grad_clip_norm);
    const bool norm_ok = grad_norm && std::isfinite(*grad_norm);
    const std::string bad = norm_ok ? std::string() : first_nonfinite_gradient(params);
    if (!bad.empty())
      stop_non_finite(
          detail::concat_message("the gradient of ", bad, " is not finite (the loss is ", loss, ")"));
    if (grad_norm && !norm_ok)  // the norm overflowed with every gradient finite
      stop_non_finite(
          detail::concat_message("the gradient norm is ", *grad_norm, " (the loss is ", loss, ")"));
    optim_->step();
    if (ema_) ema_->step(*policy_);
    nlohmann::json line{{"step", step_},
                        {"epoch", epoch_},
                        {"loss", loss},
                        {"diffusion_loss", terms.diffusion_loss},
                        {"consistency_loss", terms.consistency_loss},
                        {"beta", terms.beta},
                        {"lr", lr}};
    if (grad_norm) line["grad_norm"] = *grad_norm;
    if (ema_) line["ema_decay"] = ema_->decay();
    log(line);
    ++step_;
    progress(terms, lr);
    return loss;
  }

  // Ends a run whose step went non-finite, before anything of that step is applied or written, so the last
  // checkpoint (named in the message) keeps the last good weights.
  [[noreturn]] void stop_non_finite(const std::string& what) {
    end_progress();
    const std::string kept = last_saved_step_ >= 0
                                 ? checkpoint_path() + " keeps the last good weights (step " +
                                       std::to_string(last_saved_step_) + ")"
                                 : "no checkpoint had been saved yet";
    fail("train: ", what, " at step ", step_, " (epoch ", epoch_, "); training stopped, ", kept);
  }

  // ---- checkpoints ----
  static Tensor<int64_t> i64(int64_t v) { return Tensor<int64_t>::from_vector({1}, {v}); }

  void save() {
    SafetensorsWriter w;
    for (const auto& [n, v] : policy_->full_state_dict()) w.add("model." + n, v);
    const OptimizerState<float> os = optim_->state();
    for (const auto& [n, v] : os.tensors) w.add("optim." + n, v);
    for (const auto& [n, v] : os.counters) w.add("counter.optim." + n, i64(v));
    if (ema_) {
      const OptimizerState<float> es = ema_->state();
      for (const auto& [n, v] : es.tensors) w.add("ema." + n, v);
      for (const auto& [n, v] : es.counters) w.add("counter.ema." + n, i64(v));
    }
    const Generator::State& g = train_gen_.state();
    std::vector<int64_t> words;
    for (uint64_t x : g.s) words.push_back(static_cast<int64_t>(x));
    w.add("rng.train.s", Tensor<int64_t>::from_vector({4}, words));
    w.add("rng.train.has_spare", i64(g.has_spare_normal ? 1 : 0));
    w.add("rng.train.spare", Tensor<double>::from_vector({1}, {g.spare_normal}));
    w.add("counter.step", i64(step_));
    w.add("counter.epoch", i64(epoch_));
    w.add("counter.batch_in_epoch", i64(batch_in_epoch_));
    if (!order_.empty()) w.add("sampler.order", Tensor<int64_t>::from_vector({static_cast<int64_t>(order_.size())}, order_));
    w.write(resume_path(), {{"format", kResumeFormat},
                            {"policy_config", cfg_.policy.to_json().dump()},
                            {"train_config", cfg_.to_json().dump()}});
    std::map<std::string, std::string> provenance{{"train_step", std::to_string(step_)},
                                                  {"train_epoch", std::to_string(epoch_)}};
    // The cloud size the policy was trained on, so evaluation tools can match it.
    if (data_.buffer.has("point_cloud")) provenance["num_points"] = std::to_string(data_.buffer["point_cloud"].size(1));
    save_policy_checkpoint(checkpoint_path(), ema_policy(), provenance);
    if (cfg_.training.keep_epoch_checkpoints)
      save_policy_checkpoint(run_dir_ + "/checkpoint_epoch_" + std::to_string(epoch_) + ".safetensors", ema_policy(),
                             provenance);
    last_saved_step_ = step_;
  }

  void load_resume() {
    FOREDIFF_CHECK(std::filesystem::exists(resume_path()), "train: --resume: no resume state '", resume_path(), "'");
    const SafetensorsFile f = SafetensorsFile::read(resume_path());
    const auto& meta = f.metadata();
    auto fmt = meta.find("format");
    FOREDIFF_CHECK(fmt != meta.end() && fmt->second == kResumeFormat, resume_path(), ": not a forediff resume file");
    auto pc = meta.find("policy_config");
    FOREDIFF_CHECK(pc != meta.end(), resume_path(), ": no policy_config metadata");
    FOREDIFF_CHECK(nlohmann::json::parse(pc->second) == cfg_.policy.to_json(), "train: --resume: the policy "
                   "configuration differs from the one the run in '", run_dir_, "' was started with: ", pc->second);
    auto has = [&](const std::string& n) { return f.entries().count(n) > 0; };
    auto counter = [&](const std::string& n) {
      FOREDIFF_CHECK(has(n) && f.shape(n) == Shape{1}, resume_path(), ": missing counter '", n, "'");
      return f.get<int64_t>(n).data()[0];
    };
    try {
      StateDict<float> norm;
      TensorSource<float> src;
      for (const auto& n : f.names()) {
        if (n.rfind("model.normalizer.", 0) == 0) norm.emplace(n.substr(6), f.get<float>(n));
        else if (n.rfind("model.", 0) == 0) src.names.push_back(n.substr(6));
      }
      src.shape = [&f](const std::string& n) { return f.shape("model." + n); };
      src.get = [&f](const std::string& n) { return f.get<float>("model." + n); };
      load_state_dict(*policy_, src, LoadOptions{});
      policy_->normalizer().load_state_dict(norm, "normalizer.");
      OptimizerState<float> os, es;
      for (const auto& n : f.names()) {
        if (n.rfind("optim.", 0) == 0) os.tensors[n.substr(6)] = f.get<float>(n);
        else if (n.rfind("counter.optim.", 0) == 0) os.counters[n.substr(14)] = counter(n);
        else if (n.rfind("ema.", 0) == 0) es.tensors[n.substr(4)] = f.get<float>(n);
        else if (n.rfind("counter.ema.", 0) == 0) es.counters[n.substr(12)] = counter(n);
      }
      optim_->load_state(os);
      if (ema_) ema_->load_state(es);
    } catch (const Error& e) {
      fail(resume_path(), ": ", e.what());
    }
    FOREDIFF_CHECK(has("rng.train.s") && f.shape("rng.train.s") == Shape{4} && has("rng.train.spare"),
                   resume_path(), ": missing the RNG state");
    Generator::State g;
    const Tensor<int64_t> s = f.get<int64_t>("rng.train.s");
    for (int i = 0; i < 4; ++i) g.s[static_cast<size_t>(i)] = static_cast<uint64_t>(s.data()[i]);
    g.has_spare_normal = counter("rng.train.has_spare") != 0;
    g.spare_normal = f.get<double>("rng.train.spare").data()[0];
    train_gen_.set_state(g);
    step_ = counter("counter.step");
    epoch_ = counter("counter.epoch");
    batch_in_epoch_ = counter("counter.batch_in_epoch");
    FOREDIFF_CHECK(step_ >= 0 && epoch_ >= 0 && batch_in_epoch_ >= 0 && batch_in_epoch_ <= steps_per_epoch_,
                   resume_path(), ": invalid counters (step ", step_, ", epoch ", epoch_, ", batch ", batch_in_epoch_,
                   ")");
    if (batch_in_epoch_ > 0) {
      FOREDIFF_CHECK(has("sampler.order") && f.shape("sampler.order") ==
                                                 Shape{static_cast<int64_t>(data_.train_windows.size())},
                     resume_path(), ": the sampler order does not match the dataset's ", data_.train_windows.size(),
                     " training windows");
      order_ = f.get<int64_t>("sampler.order").to_vector();
      for (int64_t i : order_)
        FOREDIFF_CHECK(i >= 0 && i < static_cast<int64_t>(data_.train_windows.size()), resume_path(),
                       ": sampler order holds an index out of range");
    }
    last_saved_step_ = step_;
  }

  // ---- log and progress ----
  void open_log(bool resume) {
    std::vector<std::string> keep;
    if (resume && std::filesystem::exists(log_path())) {
      // Drop lines written after the resumed state was saved, so the log reads as one uninterrupted run.
      std::ifstream in(log_path());
      std::string line;
      while (std::getline(in, line)) {
        try {
          const auto j = nlohmann::json::parse(line);
          if (j.contains("step") && j["step"].is_number_integer()) {
            const int64_t s = j["step"].get<int64_t>();
            if (j.contains("val_loss") ? s > step_ : s >= step_) continue;
          }
        } catch (const nlohmann::json::exception&) {
          continue;  // a torn last line
        }
        keep.push_back(line);
      }
    }
    std::string text;
    for (const auto& l : keep) text += l + "\n";
    write_file_atomic(log_path(), text);
    log_.open(log_path(), std::ios::app);
    FOREDIFF_CHECK(log_.good(), "train: cannot open '", log_path(), "' for writing");
  }

  void log(const nlohmann::json& j) {
    log_ << j.dump() << "\n";
    log_.flush();
  }

  bool use_bar() const {
    if (opt_.progress == ProgressMode::kBar) return true;
    if (opt_.progress != ProgressMode::kAuto) return false;
    return opt_.out == &std::cout && isatty(STDOUT_FILENO);
  }

  void message(const std::string& s) {
    if (opt_.out && opt_.progress != ProgressMode::kNone) *opt_.out << s << std::endl;
  }

  static std::string clock(double seconds) {
    const int64_t s = static_cast<int64_t>(std::max(0.0, seconds));
    char buf[32];
    std::snprintf(buf, sizeof buf, "%lld:%02lld:%02lld", static_cast<long long>(s / 3600),
                  static_cast<long long>(s / 60 % 60), static_cast<long long>(s % 60));
    return buf;
  }

  void progress(const LossTerms<float>& terms, double lr) {
    if (!opt_.out || opt_.progress == ProgressMode::kNone) return;
    const auto now = std::chrono::steady_clock::now();
    const double elapsed = std::chrono::duration<double>(now - start_time_).count();
    const double rate = elapsed > 0 ? static_cast<double>(step_ - start_step_) / elapsed : 0;
    const double eta = rate > 0 ? static_cast<double>(total_steps_ - step_) / rate : 0;
    char losses[160];
    std::snprintf(losses, sizeof losses, "loss %.5f diff %.5f cons %.5f beta %.3g lr %.3g",
                  static_cast<double>(terms.loss.value().item()), static_cast<double>(terms.diffusion_loss),
                  static_cast<double>(terms.consistency_loss), terms.beta, lr);
    std::ostringstream os;
    if (use_bar()) {
      if (step_ != total_steps_ && std::chrono::duration<double>(now - last_draw_).count() < 0.2) return;
      last_draw_ = now;
      const int width = 24;
      const int filled = static_cast<int>(width * static_cast<double>(step_) / std::max<int64_t>(1, total_steps_));
      os << "\r\033[K[" << std::string(static_cast<size_t>(filled), '#')
         << std::string(static_cast<size_t>(width - filled), '.') << "] " << step_ << "/" << total_steps_ << " ep "
         << epoch_ << " " << std::fixed << std::setprecision(2) << rate << " it/s ETA " << clock(eta) << " "
         << losses;
      *opt_.out << os.str() << std::flush;
      bar_open_ = true;
    } else if (step_ % cfg_.training.log_every_steps == 0 || step_ == total_steps_) {
      os << "step " << step_ << "/" << total_steps_ << " epoch " << epoch_ << " " << std::fixed
         << std::setprecision(2) << rate << " it/s ETA " << clock(eta) << " " << losses;
      *opt_.out << os.str() << std::endl;
    }
  }

  void end_progress() {
    if (bar_open_ && opt_.out) *opt_.out << std::endl;
    bar_open_ = false;
  }

  TrainConfig cfg_;
  std::string data_dir_, run_dir_;
  TrainerOptions opt_;
  PreparedDataset data_;
  std::shared_ptr<DiffusionPolicy<float>> policy_;
  std::unique_ptr<AdamW<float>> optim_;
  std::unique_ptr<EmaModel<float, DiffusionPolicy<float>>> ema_;
  LrSchedule schedule_;
  Generator train_gen_;
  std::vector<int64_t> order_;
  int64_t steps_per_epoch_ = 0, total_steps_ = 0;
  int64_t step_ = 0, epoch_ = 0, batch_in_epoch_ = 0, last_saved_step_ = -1;
  int64_t start_step_ = 0, last_val_step_ = -1;
  std::optional<double> last_val_;
  std::ofstream log_;
  std::chrono::steady_clock::time_point start_time_, last_draw_;
  bool bar_open_ = false;
};

}  // namespace forediff
