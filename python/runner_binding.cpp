// forediff.PolicyRunner: deploy::PolicyRunner for Python, a control loop's frames + state to the next
// n_action_steps actions on the planned path. The checkpoint is loaded, and `weights` and `threads`
// parsed, by the functions behind forediff.Policy (policy_session.hpp); a Policy given instead of a path
// lends its loaded policy. observe, observe_cloud and act release the GIL; one call at a time per runner.
#include <cstdint>
#include <cstring>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include <pybind11/stl.h>

#include "bindings.hpp"
#include "forediff/deploy/policy_runner.hpp"
#include "policy_session.hpp"
#include "thread_setting.hpp"

namespace py = pybind11;

namespace forediff::python {
namespace {

// deploy::PolicyRunner with a lock and what the binding reports about it.
class Runner {
 public:
  Runner(std::shared_ptr<const DiffusionPolicy<float>> policy, std::string checkpoint, std::string weights,
         infer::WeightType type, int threads, uint64_t seed, const vision::CloudPipelineOptions& cloud)
      : checkpoint_(std::move(checkpoint)),
        weights_(std::move(weights)),
        type_(type),
        threads_(threads),
        seed_(seed),
        runner_(std::move(policy), options(type, threads, seed, cloud)) {}

  const PolicyConfig& config() const { return runner_.policy().config(); }
  const deploy::PolicyRunner& runner() const { return runner_; }  // fixed parts only (options, policy)
  const std::string& checkpoint() const { return checkpoint_; }
  const std::string& weights() const { return weights_; }
  infer::WeightType weight_type() const { return type_; }
  int threads() const { return threads_; }
  uint64_t seed() const { return seed_; }
  int64_t channels() const {
    return config().uses_point_cloud() ? runner_.policy().point_cloud_channels() : 0;
  }

  // The cloud pipeline reads forediff's process-wide thread count: it runs with the runner's.
  void observe(const std::vector<vision::CameraFrame>& cameras, const float* state, size_t n) {
    std::lock_guard<std::mutex> lock(mutex_);
    state_.assign(state, state + n);
    with_thread_count(threads_, [&] { runner_.observe(cameras, state_); });
  }
  void observe_cloud(const float* cloud, const Shape& shape, const float* state, size_t n) {
    std::lock_guard<std::mutex> lock(mutex_);
    state_.assign(state, state + n);
    Tensor<float> c = Tensor<float>::uninitialized(shape);
    std::memcpy(c.data(), cloud, sizeof(float) * size_t(c.numel()));
    runner_.observe_cloud(c, state_);
  }
  void act(float* out) {
    std::lock_guard<std::mutex> lock(mutex_);
    const Tensor<float>& a = runner_.act();
    std::memcpy(out, a.data(), sizeof(float) * size_t(a.numel()));
  }
  void reset() {
    std::lock_guard<std::mutex> lock(mutex_);
    runner_.reset();
  }
  template <class F>
  auto locked(F&& f) {
    std::lock_guard<std::mutex> lock(mutex_);
    return f(runner_);
  }

 private:
  static deploy::RunnerOptions options(infer::WeightType type, int threads, uint64_t seed,
                                       const vision::CloudPipelineOptions& cloud) {
    deploy::RunnerOptions o;
    o.cloud = cloud;
    o.plan.weights = type;
    o.plan.threads = threads;
    o.seed = seed;
    return o;
  }

  std::string checkpoint_, weights_;
  infer::WeightType type_;
  int threads_;
  uint64_t seed_;
  deploy::PolicyRunner runner_;
  std::vector<float> state_;
  std::mutex mutex_;
};

FloatArray state_array(const py::handle& state, const char* who) {
  const FloatArray s = float_array(state, std::string(who) + ": state");
  if (s.ndim() != 1) fail(who, ": state must be a 1-D array [state_dim], got shape ", shape_text(s));
  return s;
}

std::unique_ptr<Runner> make_runner(const py::object& policy, const py::object& cloud,
                                    const std::string& weights, int threads, int64_t seed,
                                    const py::kwargs& cloud_kwargs) {
  const char* who = "PolicyRunner";
  FOREDIFF_CHECK(seed >= 0, "seed must be non-negative, got ", seed);
  const std::optional<infer::WeightType> type = weights_mode(weights, who);
  FOREDIFF_CHECK(type, who, ": weights '", weights,
                 "' is the module forward, and the runner runs the planned path: choose a weight type "
                 "(forediff.supported_weight_types())");
  const int n = resolve_threads(threads);

  // The cloud options: the checkpoint's training N unless told, then `cloud`, then the keyword arguments.
  vision::CloudPipelineOptions o;
  py::dict given;
  if (const auto from_pipeline = pipeline_options(cloud)) {
    o = *from_pipeline;
  } else if (py::isinstance<py::dict>(cloud)) {
    for (const auto& item : py::reinterpret_borrow<py::dict>(cloud)) given[item.first] = item.second;
  } else if (!cloud.is_none()) {
    fail(who, ": cloud must be a forediff.CloudPipeline or a dict of its options, got ",
         std::string(py::str(py::type::of(cloud).attr("__name__"))));
  }
  for (const auto& item : cloud_kwargs) given[item.first] = item.second;

  std::shared_ptr<const DiffusionPolicy<float>> loaded;
  std::string path;
  int64_t train_points = 0;
  if (py::isinstance<PolicySession>(policy)) {
    const PolicySession& session = policy.cast<const PolicySession&>();
    loaded = session.shared_policy();
    path = session.checkpoint();
    train_points = session.train_num_points();
  } else {
    try {
      path = py::str(py::module_::import("os").attr("fspath")(policy));
    } catch (py::error_already_set&) {
      fail(who, ": policy must be a forediff.Policy or a checkpoint path, got ",
           std::string(py::str(py::type::of(policy).attr("__name__"))));
    }
    py::gil_scoped_release nogil;
    CheckpointPolicy c = load_checkpoint_policy(path);
    loaded = std::move(c.policy);
    train_points = c.train_num_points;
  }
  if (!pipeline_options(cloud) && !given.contains("num_points") && train_points > 0)
    o.num_points = train_points;
  o = cloud_options(given, who, o);
  py::gil_scoped_release nogil;  // the plan packs the weights
  return std::make_unique<Runner>(std::move(loaded), path, weights, *type, n, uint64_t(seed), o);
}

void observe(Runner& r, const py::object& cameras, const py::object& state) {
  const FloatArray s = state_array(state, "PolicyRunner.observe");
  std::vector<py::object> keep;  // destroyed after the GIL is taken back
  const std::vector<vision::CameraFrame> frames = camera_frames(cameras, "PolicyRunner.observe", keep);
  py::gil_scoped_release nogil;
  r.observe(frames, s.data(), size_t(s.size()));
}

void observe_cloud(Runner& r, const py::object& cloud, const py::object& state) {
  const FloatArray s = state_array(state, "PolicyRunner.observe_cloud");
  const FloatArray c = float_array(cloud, "PolicyRunner.observe_cloud: cloud");
  const Shape shape(c.shape(), c.shape() + c.ndim());
  py::gil_scoped_release nogil;
  r.observe_cloud(c.data(), shape, s.data(), size_t(s.size()));
}

py::array_t<float> act(Runner& r) {
  const PolicyConfig& cfg = r.config();
  py::array_t<float> actions(
      std::vector<py::ssize_t>{py::ssize_t(cfg.n_action_steps), py::ssize_t(cfg.action_dim)});
  float* out = actions.mutable_data();
  {
    py::gil_scoped_release nogil;
    r.act(out);
  }
  return actions;
}

const char* kRunnerDoc = R"(A control loop's policy: camera frames + robot state in, the next actions out.

PolicyRunner(policy, cloud=None, weights="f32", threads=0, seed=0, **cloud_options)

policy: a checkpoint path, or a forediff.Policy whose loaded policy it shares (only the policy: the
        runner's weights, threads and seed are its own arguments).
cloud, cloud_options: the cloud pipeline's options, as CloudPipeline takes them: a CloudPipeline (its
        options), a dict, and/or keyword arguments (which override the dict). num_points defaults to the
        cloud size the checkpoint was trained on where it records one, else 512; color always follows the
        policy (whether its encoder reads rgb; a 6-channel policy that does not gets zero rgb).
weights: a weight type of the planned path ("f32", "bf16", ...; see supported_weight_types()). "zoo" is
         not one: the runner always runs the planned path, batch 1.
threads: worker threads of the policy and the cloud pipeline (0: OMP_NUM_THREADS, else every core).
seed: seed of the sampler's noise: one stream over the runner's life (reset() does not restart it).

Each control step: observe(cameras, state); when the last actions are used up, act() gives the next
n_action_steps, from the last n_obs_steps observations (after a reset the first observation fills the
whole window, as DP3's MultiStepWrapper does).)";

}  // namespace

void bind_runner(py::module_& m) {
  py::class_<Runner> runner(m, "PolicyRunner", kRunnerDoc);
  bind_config_properties(runner);
  runner
      .def(py::init(&make_runner), py::arg("policy"), py::arg("cloud") = py::none(),
           py::arg("weights") = "f32", py::arg("threads") = 0, py::arg("seed") = 0)
      .def("observe", &observe, py::arg("cameras"), py::arg("state"),
           R"(One control step's observation: the cameras' frames (a Camera or a list of them, fused in that
order; ignored, and may be None or [], for a policy without point clouds) and the robot's state
(state_dim numbers). Runs the cloud pipeline; releases the GIL.)")
      .def("observe_cloud", &observe_cloud, py::arg("cloud"), py::arg("state"),
           R"(An observation whose cloud is already made: [num_points, point_cloud_channels] floats, as the
policy reads them (the runner's pipeline is not run), and the state.)")
      .def("act", &act,
           R"(The next n_action_steps actions, a new float32 array [n_action_steps, action_dim], from the last
n_obs_steps observations. Releases the GIL.)")
      .def("reset", &Runner::reset, py::call_guard<py::gil_scoped_release>(),
           "Forgets the observations (a new episode); the noise stream goes on.")
      .def_property_readonly(
          "last_observe_ms",
          [](Runner& r) {
            return r.locked([](const deploy::PolicyRunner& x) { return x.last_observe_ms(); });
          },
          "Wall time of the last observe (the cloud pipeline included), in milliseconds.")
      .def_property_readonly(
          "last_act_ms",
          [](Runner& r) { return r.locked([](const deploy::PolicyRunner& x) { return x.last_act_ms(); }); },
          "Wall time of the last act, in milliseconds.")
      .def_property_readonly(
          "observed",
          [](Runner& r) {
            return r.locked([](const deploy::PolicyRunner& x) { return x.history().pushed(); });
          },
          "Observations since the last reset.")
      .def_property_readonly(
          "stats",
          [](Runner& r) -> py::object {
            const std::optional<vision::CloudStats> s = r.locked([](const deploy::PolicyRunner& x) {
              return x.pipeline() ? std::optional<vision::CloudStats>(x.pipeline()->stats()) : std::nullopt;
            });
            return s ? py::object(stats_dict(*s)) : py::object(py::none());
          },
          "The cloud pipeline's counts of the last observe (CloudPipeline.stats); None without point clouds.")
      .def_property_readonly(
          "cloud_options",
          [](const Runner& r) -> py::object {
            if (!r.config().uses_point_cloud()) return py::none();
            return cloud_options_dict(r.runner().options().cloud);
          },
          "The cloud pipeline's options (color as the policy sets it); None without point clouds.")
      .def_property_readonly("checkpoint", &Runner::checkpoint)
      .def_property_readonly("weights", &Runner::weights)
      .def_property_readonly("kernels",
                             [](const Runner& r) { return infer::plan_kernels_name(r.weight_type()); })
      .def_property_readonly("threads", &Runner::threads)
      .def_property_readonly("seed", &Runner::seed)
      .def_property_readonly(
          "point_cloud_channels",
          [](const Runner& r) -> std::optional<int64_t> {
            if (!r.config().uses_point_cloud()) return std::nullopt;
            return r.channels();
          },
          "C of the clouds the policy reads (3 or 6); None for policies without point clouds.")
      .def_property_readonly(
          "num_points",
          [](const Runner& r) -> std::optional<int64_t> {
            if (!r.config().uses_point_cloud()) return std::nullopt;
            return r.runner().options().cloud.num_points;
          },
          "N of the clouds; None for policies without point clouds.")
      .def("__repr__", [](const Runner& r) {
        return "forediff.PolicyRunner('" + r.checkpoint() + "', policy_kind='" +
               policy_kind_name(r.config().policy) + "', weights='" + r.weights() +
               "', threads=" + std::to_string(r.threads()) + ", seed=" + std::to_string(r.seed()) + ")";
      });
}

}  // namespace forediff::python
