// The training configuration (docs/training.md, "Configuration reference"): one JSON object with
// `policy` (the policy configuration), `training` and `data`. Every absent key takes DP3's default;
// an unknown key or a value of the wrong type is a forediff::Error naming the key.
#pragma once

#include <cmath>
#include <optional>
#include <string>

#include <nlohmann/json.hpp>

#include "forediff/core/error.hpp"
#include "forediff/io/json.hpp"
#include "forediff/data/policy_dataset.hpp"
#include "forediff/models/policy_config.hpp"
#include "forediff/optim/ema.hpp"
#include "forediff/optim/lr_schedule.hpp"
#include "forediff/train/communicator.hpp"

namespace forediff {

struct TrainingOptions {
  uint64_t seed = 0;
  int64_t batch_size = 128;
  int64_t num_epochs = 3000;
  std::optional<int64_t> max_steps;  // caps the optimiser steps (and the schedule's length)
  double lr = 1e-4;
  double beta1 = 0.95, beta2 = 0.999;
  double eps = 1e-8;
  double weight_decay = 1e-6;
  std::string lr_scheduler = "cosine";
  int64_t lr_warmup_steps = 500;
  std::optional<double> grad_clip_norm;
  bool ema_enabled = true;
  EmaOptions ema;
  double val_ratio = 0.02;
  std::optional<int64_t> max_train_episodes;
  int64_t checkpoint_every_epochs = 200;
  // Also keep every periodic checkpoint as checkpoint_epoch_<E>.safetensors (for the periodic
  // evaluation of DP3's protocol, docs/experiments.md).
  bool keep_epoch_checkpoints = false;
  // The teacher checkpoint a distilled policy (the consistency generator: manicm) learns from
  // ("distill": {"teacher": PATH}); a relative path is taken from the working directory.
  std::optional<std::string> distill_teacher;
  // Score distillation (sdm) trains a fake-score U-Net beside the generator, with its own AdamW (betas,
  // eps and weight decay as above) and its own LR schedule of the same shape: this is its base LR
  // ("distill": {"fake_score_lr": LR}; absent: lr, as SDM's config sets both).
  std::optional<double> distill_fake_score_lr;
  // Data-parallel training (docs/training.md, "Training on several processes"): each batch's gradient
  // is the sum of this many groups' (a power of two, at most batch_size), reduced in a fixed order so
  // that any power-of-two process count up to it gives the same bits. Absent: one backward pass per
  // batch in one process.
  std::optional<int64_t> reduction_groups;
  // Extensions beyond DP3's yaml names:
  int64_t val_every_epochs = 1;    // DP3's training.val_every
  int64_t log_every_steps = 100;   // plain progress lines when stdout is not a terminal
};

// What the run records for the policy's evaluation (the `evaluation` object).
struct EvaluationOptions {
  // The cloud size closed-loop evaluation gives the policy, recorded in the checkpoint as
  // eval_num_points. Absent: the task decides (DP3's 512 on MetaWorld), else the training size.
  std::optional<int64_t> num_points;
};

struct TrainConfig {
  PolicyConfig policy;
  bool action_dim_given = false, state_dim_given = false;  // otherwise taken from the dataset
  TrainingOptions training;
  DataOptions data;  // data/policy_dataset.hpp
  EvaluationOptions evaluation;

  // What the trainer reads from the dataset: the `data` keys, the episode split, what the policy
  // observes, its windows, and the widths the `policy` object names (the others come from the data).
  DatasetSpec dataset_spec() const {
    DatasetSpec spec;
    spec.data = data;
    spec.val_ratio = training.val_ratio;
    spec.seed = training.seed;
    spec.max_train_episodes = training.max_train_episodes;
    spec.point_clouds = policy.uses_point_cloud();
    spec.cloud_channels = policy.use_pc_color ? 6 : 3;
    if (policy.uses_images()) {
      spec.cameras = policy.image.keys;
      spec.image_channels = policy.image.channels();
      spec.image_height = policy.image.height();
      spec.image_width = policy.image.width();
    }
    if (state_dim_given) spec.state_dim = policy.state_dim;
    if (action_dim_given) spec.action_dim = policy.action_dim;
    spec.horizon = policy.horizon;
    spec.n_obs_steps = policy.n_obs_steps;
    spec.n_action_steps = policy.n_action_steps;
    spec.observation_frames = policy.observation_frames_for_training();
    return spec;
  }

  static TrainConfig from_json(const nlohmann::json& j) {
    FOREDIFF_CHECK(j.is_object(), "training config: expected a JSON object, got ", j.type_name());
    TrainConfig c;
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string& k = it.key();
      const nlohmann::json& v = it.value();
      if (k == "policy") {
        FOREDIFF_CHECK(v.is_object(), "training config: policy: expected a JSON object, got ", v.type_name());
        c.action_dim_given = v.contains("action_dim");
        c.state_dim_given = v.contains("state_dim");
        try {
          c.policy = PolicyConfig::from_json(v);
        } catch (const Error& e) {
          fail("training config: policy: ", e.what());
        }
      } else if (k == "training") {
        parse_training(v, c.training);
      } else if (k == "data") {
        parse_data(v, c.data);
      } else if (k == "evaluation") {
        parse_evaluation(v, c.evaluation);
      } else {
        fail("training config: ", k, ": unknown key (known: policy, training, data, evaluation)");
      }
    }
    return c;
  }

  nlohmann::json to_json() const {
    const TrainingOptions& t = training;
    nlohmann::json tj{{"seed", t.seed},
                      {"batch_size", t.batch_size},
                      {"num_epochs", t.num_epochs},
                      {"max_steps", t.max_steps ? nlohmann::json(*t.max_steps) : nlohmann::json()},
                      {"lr", t.lr},
                      {"betas", {t.beta1, t.beta2}},
                      {"eps", t.eps},
                      {"weight_decay", t.weight_decay},
                      {"lr_scheduler", t.lr_scheduler},
                      {"lr_warmup_steps", t.lr_warmup_steps},
                      {"grad_clip_norm", t.grad_clip_norm ? nlohmann::json(*t.grad_clip_norm) : nlohmann::json()},
                      {"ema",
                       {{"enabled", t.ema_enabled},
                        {"power", t.ema.power},
                        {"inv_gamma", t.ema.inv_gamma},
                        {"min_value", t.ema.min_value},
                        {"max_value", t.ema.max_value},
                        {"update_after_step", t.ema.update_after_step}}},
                      {"val_ratio", t.val_ratio},
                      {"max_train_episodes",
                       t.max_train_episodes ? nlohmann::json(*t.max_train_episodes) : nlohmann::json()},
                      {"reduction_groups",
                       t.reduction_groups ? nlohmann::json(*t.reduction_groups) : nlohmann::json()},
                      {"checkpoint_every_epochs", t.checkpoint_every_epochs},
                      {"keep_epoch_checkpoints", t.keep_epoch_checkpoints},
                      {"val_every_epochs", t.val_every_epochs},
                      {"log_every_steps", t.log_every_steps}};
    if (t.distill_teacher) tj["distill"] = {{"teacher", *t.distill_teacher}};
    if (t.distill_fake_score_lr) tj["distill"]["fake_score_lr"] = *t.distill_fake_score_lr;
    nlohmann::json dj{{"num_points", data.num_points ? nlohmann::json(*data.num_points) : nlohmann::json()},
                      {"point_cloud_key", data.point_cloud_key},
                      {"state_key", data.state_key},
                      {"action_key", data.action_key},
                      {"image_keys", data.image_keys},
                      {"missing_chunks", detail::name_of(kZarrMissingChunksNames, data.missing_chunks)}};
    const nlohmann::json ej{
        {"num_points", evaluation.num_points ? nlohmann::json(*evaluation.num_points) : nlohmann::json()}};
    return {{"policy", policy.to_json()}, {"training", tj}, {"data", dj}, {"evaluation", ej}};
  }

 private:
  static int64_t get_int(const nlohmann::json& v, const std::string& key, int64_t min_value) {
    FOREDIFF_CHECK(v.is_number_integer(), "training config: ", key, ": expected an integer, got ", v.type_name(), " ",
                   json_excerpt(v));
    const int64_t x = v.get<int64_t>();
    FOREDIFF_CHECK(x >= min_value, "training config: ", key, ": must be >= ", min_value, ", got ", x);
    return x;
  }
  static double get_number(const nlohmann::json& v, const std::string& key) {
    FOREDIFF_CHECK(v.is_number(), "training config: ", key, ": expected a number, got ", v.type_name(), " ", json_excerpt(v));
    const double x = v.get<double>();
    FOREDIFF_CHECK(std::isfinite(x), "training config: ", key, ": must be finite, got ", json_excerpt(v));
    return x;
  }
  static double get_nonneg(const nlohmann::json& v, const std::string& key) {
    const double x = get_number(v, key);
    FOREDIFF_CHECK(x >= 0, "training config: ", key, ": must be >= 0, got ", x);
    return x;
  }
  static bool get_bool(const nlohmann::json& v, const std::string& key) {
    FOREDIFF_CHECK(v.is_boolean(), "training config: ", key, ": expected true or false, got ", v.type_name(), " ",
                   json_excerpt(v));
    return v.get<bool>();
  }
  static std::string get_string(const nlohmann::json& v, const std::string& key) {
    FOREDIFF_CHECK(v.is_string(), "training config: ", key, ": expected a string, got ", v.type_name(), " ",
                   json_excerpt(v));
    return v.get<std::string>();
  }
  static void check_object(const nlohmann::json& v, const std::string& key) {
    FOREDIFF_CHECK(v.is_object(), "training config: ", key, ": expected a JSON object, got ", v.type_name());
  }

  static void parse_training(const nlohmann::json& j, TrainingOptions& t) {
    check_object(j, "training");
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string k = "training." + it.key();
      const nlohmann::json& v = it.value();
      const std::string& n = it.key();
      if (n == "seed") t.seed = static_cast<uint64_t>(get_int(v, k, 0));
      else if (n == "batch_size") t.batch_size = get_int(v, k, 1);
      else if (n == "num_epochs") t.num_epochs = get_int(v, k, 0);
      else if (n == "max_steps") t.max_steps = v.is_null() ? std::nullopt : std::optional<int64_t>(get_int(v, k, 0));
      else if (n == "lr") t.lr = get_nonneg(v, k);
      else if (n == "betas") {
        FOREDIFF_CHECK(v.is_array() && v.size() == 2, "training config: ", k, ": expected [beta1, beta2], got ",
                       json_excerpt(v));
        t.beta1 = get_number(v[0], k + "[0]");
        t.beta2 = get_number(v[1], k + "[1]");
        FOREDIFF_CHECK(t.beta1 >= 0 && t.beta1 < 1 && t.beta2 >= 0 && t.beta2 < 1, "training config: ", k,
                       ": each beta must be in [0, 1), got ", json_excerpt(v));
      } else if (n == "eps") t.eps = get_nonneg(v, k);
      else if (n == "weight_decay") t.weight_decay = get_nonneg(v, k);
      else if (n == "lr_scheduler") {
        t.lr_scheduler = get_string(v, k);
        try {
          parse_lr_schedule(t.lr_scheduler);
        } catch (const Error&) {
          fail("training config: ", k, ": unknown schedule \"", t.lr_scheduler,
               "\" (expected \"constant\", \"linear\" or \"cosine\")");
        }
      } else if (n == "lr_warmup_steps") t.lr_warmup_steps = get_int(v, k, 0);
      else if (n == "grad_clip_norm") {
        if (v.is_null()) t.grad_clip_norm.reset();
        else {
          t.grad_clip_norm = get_number(v, k);
          FOREDIFF_CHECK(*t.grad_clip_norm > 0, "training config: ", k, ": must be > 0, got ", *t.grad_clip_norm);
        }
      } else if (n == "ema") parse_ema(v, t);
      else if (n == "val_ratio") {
        t.val_ratio = get_nonneg(v, k);
        FOREDIFF_CHECK(t.val_ratio < 1, "training config: ", k, ": must be in [0, 1), got ", t.val_ratio);
      } else if (n == "max_train_episodes")
        t.max_train_episodes = v.is_null() ? std::nullopt : std::optional<int64_t>(get_int(v, k, 1));
      else if (n == "reduction_groups") {
        t.reduction_groups = v.is_null() ? std::nullopt : std::optional<int64_t>(get_int(v, k, 1));
        FOREDIFF_CHECK(!t.reduction_groups || is_power_of_two(*t.reduction_groups), "training config: ", k,
                       ": must be a power of two (1, 2, 4, ...), got ", *t.reduction_groups);
      } else if (n == "checkpoint_every_epochs") t.checkpoint_every_epochs = get_int(v, k, 1);
      else if (n == "keep_epoch_checkpoints") t.keep_epoch_checkpoints = get_bool(v, k);
      else if (n == "val_every_epochs") t.val_every_epochs = get_int(v, k, 1);
      else if (n == "log_every_steps") t.log_every_steps = get_int(v, k, 1);
      else if (n == "distill") parse_distill(v, t);
      else
        fail("training config: ", k,
             ": unknown key (known: seed, batch_size, num_epochs, max_steps, lr, betas, eps, weight_decay, "
             "lr_scheduler, lr_warmup_steps, grad_clip_norm, ema, val_ratio, max_train_episodes, reduction_groups, "
             "checkpoint_every_epochs, keep_epoch_checkpoints, val_every_epochs, log_every_steps, distill)");
    }
    FOREDIFF_CHECK(!t.reduction_groups || *t.reduction_groups <= t.batch_size, "training config: "
                   "training.reduction_groups: ", t.reduction_groups.value_or(0), " groups need a batch_size of at "
                   "least as many, got ", t.batch_size);
  }

  static void parse_ema(const nlohmann::json& j, TrainingOptions& t) {
    check_object(j, "training.ema");
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string k = "training.ema." + it.key();
      const std::string& n = it.key();
      const nlohmann::json& v = it.value();
      if (n == "enabled") t.ema_enabled = get_bool(v, k);
      else if (n == "power") t.ema.power = get_nonneg(v, k);
      else if (n == "inv_gamma") {
        t.ema.inv_gamma = get_number(v, k);
        FOREDIFF_CHECK(t.ema.inv_gamma > 0, "training config: ", k, ": must be > 0, got ", t.ema.inv_gamma);
      } else if (n == "min_value") t.ema.min_value = get_number(v, k);
      else if (n == "max_value") t.ema.max_value = get_number(v, k);
      else if (n == "update_after_step") t.ema.update_after_step = get_int(v, k, 0);
      else
        fail("training config: ", k,
             ": unknown key (known: enabled, power, inv_gamma, min_value, max_value, update_after_step)");
    }
    FOREDIFF_CHECK(t.ema.min_value >= 0 && t.ema.min_value <= t.ema.max_value && t.ema.max_value <= 1,
                   "training config: training.ema: need 0 <= min_value <= max_value <= 1, got ", t.ema.min_value,
                   " and ", t.ema.max_value);
  }

  static void parse_distill(const nlohmann::json& j, TrainingOptions& t) {
    if (j.is_null()) {
      t.distill_teacher.reset();
      t.distill_fake_score_lr.reset();
      return;
    }
    check_object(j, "training.distill");
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string k = "training.distill." + it.key();
      if (it.key() == "teacher") {
        t.distill_teacher = get_string(it.value(), k);
        FOREDIFF_CHECK(!t.distill_teacher->empty(), "training config: ", k, ": must name a checkpoint file");
      } else if (it.key() == "fake_score_lr") {
        t.distill_fake_score_lr = get_number(it.value(), k);
        FOREDIFF_CHECK(*t.distill_fake_score_lr > 0, "training config: ", k, ": must be > 0, got ",
                       *t.distill_fake_score_lr);
      } else {
        fail("training config: ", k, ": unknown key (known: teacher, fake_score_lr)");
      }
    }
  }

  static void parse_evaluation(const nlohmann::json& j, EvaluationOptions& e) {
    check_object(j, "evaluation");
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string k = "evaluation." + it.key();
      if (it.key() == "num_points")
        e.num_points = it.value().is_null() ? std::nullopt : std::optional<int64_t>(get_int(it.value(), k, 1));
      else fail("training config: ", k, ": unknown key (known: num_points)");
    }
  }

  static void parse_data(const nlohmann::json& j, DataOptions& d) {
    check_object(j, "data");
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string k = "data." + it.key();
      const std::string& n = it.key();
      const nlohmann::json& v = it.value();
      if (n == "num_points") d.num_points = v.is_null() ? std::nullopt : std::optional<int64_t>(get_int(v, k, 1));
      else if (n == "point_cloud_key") d.point_cloud_key = get_string(v, k);
      else if (n == "state_key") d.state_key = get_string(v, k);
      else if (n == "action_key") d.action_key = get_string(v, k);
      else if (n == "image_keys") {
        check_object(v, k);
        d.image_keys.clear();
        for (auto e = v.begin(); e != v.end(); ++e)
          d.image_keys[e.key()] = get_string(e.value(), k + "." + e.key());
      } else if (n == "missing_chunks")
        d.missing_chunks =
            detail::parse_name(kZarrMissingChunksNames, get_string(v, k), "training config: " + k);
      else
        fail("training config: ", k,
             ": unknown key (known: num_points, point_cloud_key, state_key, action_key, image_keys, "
             "missing_chunks)");
    }
  }
};

}  // namespace forediff
