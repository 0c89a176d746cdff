// The parts of the _forediff extension module. module.cpp creates the module, registers forediff.Error
// and calls one bind_* function per part, each defined in its own .cpp file. A new part is a declaration
// here, a call in module.cpp and its source in python/CMakeLists.txt.
#pragma once

#include <optional>
#include <string>
#include <vector>

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include "forediff/models/policy_config.hpp"
#include "forediff/vision/cloud_pipeline.hpp"

namespace forediff::python {

// forediff.Policy (policy_binding.cpp).
void bind_policy(pybind11::module_& m);
// forediff.Camera and forediff.CloudPipeline (vision_binding.cpp).
void bind_vision(pybind11::module_& m);
// forediff.PolicyRunner (runner_binding.cpp); after bind_policy and bind_vision, whose types it takes.
void bind_runner(pybind11::module_& m);

// A float32, C-contiguous NumPy array: where `value` already is one, the array itself (no copy).
using FloatArray = pybind11::array_t<float, pybind11::array::c_style | pybind11::array::forcecast>;

// `value` as a FloatArray: NumPy arrays of any floating dtype, and anything NumPy turns into one (lists,
// objects with __array__), converted where they are not float32 C-contiguous. Anything else, integer and
// boolean arrays included, is a forediff::Error naming `what` (e.g. "obs['agent_pos']") and the dtype.
FloatArray float_array(const pybind11::handle& value, const std::string& what);

// The shape of an array as Python prints it, e.g. "(2, 3)".
std::string shape_text(const pybind11::array& a);

// The cameras argument of CloudPipeline.run and PolicyRunner.observe: a forediff.Camera, a sequence of
// them, or None (no camera). `keep` receives the Camera objects, so that the arrays the frames view stay
// alive while a call runs without the GIL; it must be destroyed with the GIL held.
std::vector<vision::CameraFrame> camera_frames(const pybind11::handle& cameras, const std::string& who,
                                               std::vector<pybind11::object>& keep);

// Cloud options by CloudPipeline's parameter names (num_points, color, crop_min, ...), applied over
// `base`; an unknown name or a value of the wrong kind is a forediff::Error naming `who`. The C++
// pipeline checks the values themselves.
vision::CloudPipelineOptions cloud_options(const pybind11::dict& options, const std::string& who,
                                           vision::CloudPipelineOptions base = {});
// The same names back: what cloud_options takes to rebuild `options`.
pybind11::dict cloud_options_dict(const vision::CloudPipelineOptions& options);
// The options of `value` where it is a forediff.CloudPipeline, else nullopt.
std::optional<vision::CloudPipelineOptions> pipeline_options(const pybind11::handle& value);
// CloudStats as {"measured": [...], "kept": [...], "sampled_from": n, "padded": n}.
pybind11::dict stats_dict(const vision::CloudStats& stats);

// The read-only properties every class holding a policy shows from its PolicyConfig: policy_kind,
// horizon, n_obs_steps, n_action_steps, action_dim, state_dim, num_inference_steps, uses_point_cloud.
// `Holder` has `const PolicyConfig& config() const`.
template <typename Holder, typename... Options>
void bind_config_properties(pybind11::class_<Holder, Options...>& cls) {
  cls.def_property_readonly("policy_kind", [](const Holder& h) { return policy_kind_name(h.config().policy); })
      .def_property_readonly("horizon", [](const Holder& h) { return h.config().horizon; })
      .def_property_readonly("n_obs_steps", [](const Holder& h) { return h.config().n_obs_steps; })
      .def_property_readonly("n_action_steps", [](const Holder& h) { return h.config().n_action_steps; })
      .def_property_readonly("action_dim", [](const Holder& h) { return h.config().action_dim; })
      .def_property_readonly("state_dim", [](const Holder& h) { return h.config().state_dim; })
      .def_property_readonly("num_inference_steps",
                             [](const Holder& h) { return h.config().num_inference_steps; })
      .def_property_readonly("uses_point_cloud", [](const Holder& h) { return h.config().uses_point_cloud(); });
}

}  // namespace forediff::python
