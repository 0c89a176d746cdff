// PolicySession: what forediff.Policy does, in plain C++ (no Python types, so the binding glue in
// policy_binding.cpp stays thin): a loaded checkpoint, its numeric mode, and predict_action on float32
// arrays owned by the caller.
//
// forediff's Tensor always owns its storage (core/storage.hpp) and cannot wrap the caller's memory, so
// each (batch, N) keeps persistent staging tensors that the inputs are copied into once per call; the plan
// then normalises them into its own arena, as it does for any caller. Each (batch, N) also keeps its
// InferencePlan (built on first use: prepacked weights, an arena). The results are copied into
// caller-owned outputs, since a plan overwrites its own on the next call.
//
// Thread safety: predict, set_threads and clear_plans lock one mutex per session; the Python binding
// calls them with the GIL released, so they never wait for the GIL while holding that mutex.
//
// The checkpoint loading, `weights` parsing and `threads` resolution here are also those of
// forediff.PolicyRunner (runner_binding.cpp).
#pragma once

#include <atomic>
#include <cstdint>
#include <cstring>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "forediff/infer/plan.hpp"
#include "forediff/infer/weights_mode.hpp"
#include "forediff/models/checkpoint.hpp"
#include "forediff/models/predict_checks.hpp"
#include "thread_setting.hpp"

namespace forediff::python {

// A float32, C-contiguous array the caller owns: its first element and its shape.
struct ArrayRef {
  const float* data = nullptr;
  Shape shape;
};

// One predict call's inputs; point_cloud and noise are optional (absent: nullopt).
struct PredictInputs {
  ArrayRef agent_pos;
  std::optional<ArrayRef> point_cloud;
  std::optional<ArrayRef> noise;
};

// A `weights` argument (infer/weights_mode.hpp): the planned path's weight type, checked to run on this
// machine (an error names `who`), or nullopt for "zoo", the module forward.
inline std::optional<infer::WeightType> weights_mode(const std::string& weights, const char* who) {
  const std::optional<infer::WeightType> planned = infer::planned_weight_type(weights);
  if (planned) infer::require_weight_type_supported(*planned, who);
  return planned;
}

// A policy checkpoint as the bindings load it.
struct CheckpointPolicy {
  std::shared_ptr<DiffusionPolicy<float>> policy;
  std::vector<std::string> unused_tensors;  // tensors no module uses (ignored)
  int64_t train_num_points = 0;             // the cloud size it was trained on; 0 where it does not say
};

inline CheckpointPolicy load_checkpoint_policy(const std::string& checkpoint) {
  const SafetensorsFile file = SafetensorsFile::read(checkpoint);
  LoadedPolicy<float> loaded = load_policy_checkpoint<float>(file);
  return {std::move(loaded.policy), std::move(loaded.report.ignored), checkpoint_train_points(file)};
}

class PolicySession {
 public:
  // threads 0: forediff's default (OMP_NUM_THREADS, else every core), resolved here once.
  PolicySession(const std::string& checkpoint, const std::string& weights, int threads, uint64_t seed)
      : checkpoint_(checkpoint),
        weights_(weights),
        planned_(weights_mode(weights, "Policy")),
        generator_(seed) {
    threads_ = resolve_threads(threads);
    CheckpointPolicy loaded = load_checkpoint_policy(checkpoint);
    policy_ = std::move(loaded.policy);
    unused_tensors_ = std::move(loaded.unused_tensors);
    train_num_points_ = loaded.train_num_points;
  }

  const DiffusionPolicy<float>& policy() const { return *policy_; }
  // The loaded policy itself, for other parts of the module that run it (forediff.PolicyRunner).
  std::shared_ptr<const DiffusionPolicy<float>> shared_policy() const { return policy_; }
  const PolicyConfig& config() const { return policy_->config(); }
  const std::string& checkpoint() const { return checkpoint_; }
  const std::string& weights() const { return weights_; }
  // The planned path's weight type; nullopt in the module-forward mode ("zoo").
  const std::optional<infer::WeightType>& planned_weight_type() const { return planned_; }
  // The cloud size the checkpoint says the policy was trained on; 0 where it does not say.
  int64_t train_num_points() const { return train_num_points_; }
  const std::vector<std::string>& unused_tensors() const { return unused_tensors_; }

  int threads() const { return threads_; }
  // Results do not depend on the thread count (core/threading.hpp), so cached plans just switch.
  void set_threads(int threads) {
    const int n = resolve_threads(threads);
    std::lock_guard<std::mutex> lock(mutex_);
    threads_ = n;
    for (auto& entry : cache_)
      if (entry.second.plan) entry.second.plan->set_threads(n);
  }

  // The (batch, N) pairs that have staging tensors (and, in a planned mode, a plan); N is 0 for
  // policies without point clouds.
  std::vector<std::pair<int64_t, int64_t>> cached_shapes() {
    std::lock_guard<std::mutex> lock(mutex_);
    std::vector<std::pair<int64_t, int64_t>> keys;
    for (const auto& entry : cache_) keys.push_back(entry.first);
    return keys;
  }
  // Frees every plan and staging tensor (each plan holds its own copy of the packed weights).
  void clear_plans() {
    std::lock_guard<std::mutex> lock(mutex_);
    cache_.clear();
  }

  // Shapes only (check_observation_shapes with source "obs"); cheap, so callers may check before they
  // allocate the outputs.
  void check_shapes(const PredictInputs& in) const {
    check_observation_shapes(*policy_, in.agent_pos.shape, in.point_cloud ? &in.point_cloud->shape : nullptr,
                             in.noise ? &in.noise->shape : nullptr, "obs");
  }

  // predict_action on `in`: the initial sample is `in.noise` when given, else drawn from `generator`, or
  // where that is null from the session's own generator (seeded at construction, advancing with every
  // call). Writes action [B, n_action_steps, action_dim] and action_pred [B, horizon, action_dim].
  void predict(const PredictInputs& in, Generator* generator, float* action, float* action_pred) {
    std::lock_guard<std::mutex> lock(mutex_);
    check_shapes(in);
    const int64_t batch = in.agent_pos.shape[0];
    const bool cloud = config().uses_point_cloud();
    const int64_t points = cloud ? in.point_cloud->shape[2] : 0;
    Staging& st = staging(batch, points, in);
    copy_into(in.agent_pos, st.agent_pos);
    if (cloud) copy_into(*in.point_cloud, st.point_cloud);
    if (in.noise) copy_into(*in.noise, st.noise);
    Observation<float> obs;
    obs.point_cloud = cloud ? st.point_cloud : Tensor<float>();
    obs.agent_pos = st.agent_pos;
    check_observation(*policy_, obs, in.noise ? &st.noise : nullptr, "obs");

    SampleOptions<float> so;
    if (in.noise) so.initial_noise = &st.noise;
    so.generator = generator ? generator : &generator_;  // a sampler may draw noise even with initial noise
    const PolicyOutput<float> out = st.plan ? st.plan->predict(obs, so) : module_forward(obs, so);
    check_policy_output(out, checkpoint_);
    std::memcpy(action, out.action.data(), sizeof(float) * static_cast<size_t>(out.action.numel()));
    std::memcpy(action_pred, out.action_pred.data(),
                sizeof(float) * static_cast<size_t>(out.action_pred.numel()));
  }

 private:
  struct Staging {
    std::unique_ptr<infer::InferencePlan> plan;  // null in the module-forward mode
    Tensor<float> agent_pos, point_cloud, noise;
  };

  // The staging tensors (and plan) of (batch, points), made on first use; `in` gives the shapes.
  Staging& staging(int64_t batch, int64_t points, const PredictInputs& in) {
    Staging& st = cache_[{batch, points}];
    if (!st.agent_pos.defined()) {
      if (planned_) {
        infer::PlanOptions po;
        po.batch = batch;
        po.num_points = points;
        po.weights = *planned_;
        po.threads = threads_;
        st.plan = std::make_unique<infer::InferencePlan>(*policy_, po);
      }
      st.agent_pos = Tensor<float>::uninitialized(in.agent_pos.shape);
      if (in.point_cloud) st.point_cloud = Tensor<float>::uninitialized(in.point_cloud->shape);
    }
    if (in.noise && !st.noise.defined()) st.noise = Tensor<float>::uninitialized(in.noise->shape);
    return st;
  }

  static void copy_into(const ArrayRef& from, Tensor<float>& to) {
    std::memcpy(to.data(), from.data, sizeof(float) * static_cast<size_t>(to.numel()));
  }

  // The module forward reads the process-wide thread count: set it for the call, one session at a time.
  PolicyOutput<float> module_forward(const Observation<float>& obs, const SampleOptions<float>& so) {
    return with_thread_count(threads_, [&] { return policy_->predict_action(obs, so); });
  }

  std::string checkpoint_, weights_;
  std::optional<infer::WeightType> planned_;
  std::shared_ptr<DiffusionPolicy<float>> policy_;
  std::vector<std::string> unused_tensors_;
  int64_t train_num_points_ = 0;
  std::atomic<int> threads_{1};  // read by threads() without the lock
  Generator generator_;
  std::map<std::pair<int64_t, int64_t>, Staging> cache_;
  std::mutex mutex_;
};

}  // namespace forediff::python
