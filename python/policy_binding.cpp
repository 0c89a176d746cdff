// forediff.Policy: PolicySession (policy_session.hpp) for Python. This file only converts: the obs dict's
// arrays into ArrayRefs (no copy for float32 C-contiguous arrays), the outputs into new NumPy arrays, and
// the GIL is released for loading and predicting.
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <utility>

#include <pybind11/stl.h>

#include "bindings.hpp"
#include "policy_session.hpp"

namespace py = pybind11;

namespace forediff::python {
namespace {

ArrayRef ref_of(const FloatArray& a) { return {a.data(), Shape(a.shape(), a.shape() + a.ndim())}; }

uint64_t seed_value(int64_t seed) {
  FOREDIFF_CHECK(seed >= 0, "seed must be non-negative, got ", seed);
  return static_cast<uint64_t>(seed);
}

py::dict predict(PolicySession& session, const py::dict& obs, const py::object& noise,
                 std::optional<int64_t> seed) {
  // The arrays stay referenced here while the GIL is released, so their buffers stay valid.
  FOREDIFF_CHECK(obs.contains("agent_pos"), "obs has no 'agent_pos' (an array [B, n_obs_steps, state_dim])");
  const FloatArray agent_pos = float_array(obs["agent_pos"], "obs['agent_pos']");
  PredictInputs in;
  in.agent_pos = ref_of(agent_pos);
  FloatArray point_cloud, initial_noise;
  // A point cloud missing where the policy needs one is for check_shapes to name.
  if (session.config().uses_point_cloud() && obs.contains("point_cloud")) {
    point_cloud = float_array(obs["point_cloud"], "obs['point_cloud']");
    in.point_cloud = ref_of(point_cloud);
  }
  if (!noise.is_none()) {
    initial_noise = float_array(noise, "noise");
    in.noise = ref_of(initial_noise);
  }
  // A seed draws from a generator of its own (as forediff-infer --seed); none: the policy's generator.
  const auto call_generator = seed ? std::make_unique<Generator>(seed_value(*seed)) : nullptr;
  session.check_shapes(in);

  const PolicyConfig& cfg = session.config();
  const py::ssize_t batch = in.agent_pos.shape[0];
  FloatArray action(
      {batch, static_cast<py::ssize_t>(cfg.n_action_steps), static_cast<py::ssize_t>(cfg.action_dim)});
  FloatArray action_pred(
      {batch, static_cast<py::ssize_t>(cfg.horizon), static_cast<py::ssize_t>(cfg.action_dim)});
  float* action_data = action.mutable_data();
  float* pred_data = action_pred.mutable_data();
  {
    py::gil_scoped_release nogil;
    session.predict(in, call_generator.get(), action_data, pred_data);
  }
  py::dict out;
  out["action"] = std::move(action);
  out["action_pred"] = std::move(action_pred);
  return out;
}

}  // namespace

void bind_policy(py::module_& m) {
  py::class_<PolicySession> policy(m, "Policy", R"(A forediff policy checkpoint, ready for predict.

Policy(checkpoint, weights="f32", threads=0, seed=0)

checkpoint: path of a forediff policy checkpoint (.safetensors).
weights: the numeric mode: "zoo" (the policy's module forward) or a weight type of the planned path
         ("f32", "bf16", "bf16-amx", "int8-amx", "bf16-avx512", "int8-vnni"; see supported_weight_types()).
threads: worker threads (0: OMP_NUM_THREADS, else every core). Results do not depend on it.
seed: seed of the policy's own generator, which draws the initial sample of calls without noise or seed.)");
  bind_config_properties(policy);
  policy
      .def(py::init([](const py::object& checkpoint, const std::string& weights, int threads, int64_t seed) {
             const std::string path = py::str(py::module_::import("os").attr("fspath")(checkpoint));
             const uint64_t s = seed_value(seed);
             py::gil_scoped_release nogil;
             return std::make_unique<PolicySession>(path, weights, threads, s);
           }),
           py::arg("checkpoint"), py::arg("weights") = "f32", py::arg("threads") = 0, py::arg("seed") = 0)
      .def("predict", &predict, py::arg("obs"), py::arg("noise") = py::none(), py::arg("seed") = py::none(),
           R"(predict_action on NumPy arrays.

obs: dict with 'agent_pos' [B, n_obs_steps, state_dim] and, for point-cloud policies, 'point_cloud'
     [B, n_obs_steps, N, C] (other keys are ignored). Floating-point arrays: float32 C-contiguous ones
     are copied once into forediff's staging tensors, others converted to float32 first.
noise: optional initial sample [B, horizon, action_dim].
seed: without noise, draw the initial sample from a generator seeded with it (as forediff-infer --seed);
      None: from the policy's own generator, which advances with every call.
Returns {'action': [B, n_action_steps, action_dim], 'action_pred': [B, horizon, action_dim]}, new float32
arrays. Bad shapes, dtypes or non-finite values raise forediff.Error (a ValueError).)")
      .def_property(
          "threads", &PolicySession::threads,
          [](PolicySession& s, int threads) {
            py::gil_scoped_release nogil;  // waits for a predict running in another thread
            s.set_threads(threads);
          },
          "Worker threads of every predict (setting 0 restores forediff's default).")
      .def_property_readonly("weights", &PolicySession::weights, "The numeric mode, as given.")
      .def_property_readonly(
          "kernels",
          [](const PolicySession& s) {
            const auto& planned = s.planned_weight_type();
            return planned ? infer::plan_kernels_name(*planned) : std::string("module forward");
          },
          "Which kernels run it (as forediff-infer --benchmark reports).")
      .def_property_readonly("checkpoint", &PolicySession::checkpoint)
      .def_property_readonly(
          "point_cloud_channels",
          [](const PolicySession& s) -> std::optional<int64_t> {
            if (!s.config().uses_point_cloud()) return std::nullopt;
            return s.policy().point_cloud_channels();
          },
          "C of the point clouds the policy takes (3 or 6); None for policies without point clouds.")
      .def_property_readonly(
          "num_points",
          [](const PolicySession& s) -> std::optional<int64_t> {
            if (s.train_num_points() <= 0) return std::nullopt;
            return s.train_num_points();
          },
          "The cloud size N the policy was trained on, where the checkpoint records it; else None. "
          "Any N runs.")
      .def_property_readonly(
          "config",
          [](const PolicySession& s) {
            return py::module_::import("json").attr("loads")(s.config().to_json().dump());
          },
          "The checkpoint's whole policy configuration, as a dict.")
      .def_property_readonly(
          "unused_tensors", &PolicySession::unused_tensors,
          "Tensors of the checkpoint no module uses (the release's unused modules), ignored.")
      .def_property_readonly(
          "cached_plans",
          [](PolicySession& s) {
            py::gil_scoped_release nogil;
            return s.cached_shapes();
          },
          "The (batch, N) pairs predict has prepared for (N is 0 without point clouds).")
      .def("clear_plans", &PolicySession::clear_plans, py::call_guard<py::gil_scoped_release>(),
           "Frees the plans and staging arrays of every (batch, N); each plan holds its own packed weights.")
      .def("__repr__", [](const PolicySession& s) {
        return "forediff.Policy('" + s.checkpoint() + "', policy_kind='" +
               policy_kind_name(s.config().policy) + "', weights='" + s.weights() +
               "', threads=" + std::to_string(s.threads()) + ")";
      });
}

}  // namespace forediff::python
