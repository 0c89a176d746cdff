// The parts of the _forediff extension module. module.cpp creates the module, registers forediff.Error
// and calls one bind_* function per part, each defined in its own .cpp file. A new part is a declaration
// here, a call in module.cpp and its source in python/CMakeLists.txt.
#pragma once

#include <string>

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

namespace forediff::python {

// forediff.Policy (policy_binding.cpp).
void bind_policy(pybind11::module_& m);

// A float32, C-contiguous NumPy array: where `value` already is one, the array itself (no copy).
using FloatArray = pybind11::array_t<float, pybind11::array::c_style | pybind11::array::forcecast>;

// `value` as a FloatArray: NumPy arrays of any floating dtype, and anything NumPy turns into one (lists,
// objects with __array__), converted where they are not float32 C-contiguous. Anything else, integer and
// boolean arrays included, is a forediff::Error naming `what` (e.g. "obs['agent_pos']") and the dtype.
FloatArray float_array(const pybind11::handle& value, const std::string& what);

}  // namespace forediff::python
