// _forediff: the extension module behind the forediff Python package (docs/python.md). The module-wide
// pieces live here (forediff::Error as forediff.Error, the weight types, the array conversion every part
// shares); each part of the API binds itself in its own file (bindings.hpp).
#include <string>
#include <vector>

#include <pybind11/stl.h>

#include "bindings.hpp"
#include "forediff/core/error.hpp"
#include "forediff/infer/avx512_panels.hpp"

namespace py = pybind11;

namespace forediff::python {

FloatArray float_array(const py::handle& value, const std::string& what) {
  const py::array any = py::array::ensure(value);  // null (and the Python error cleared) when not convertible
  if (!any)
    fail(what, " is not an array (got ", std::string(py::str(py::type::of(value).attr("__name__"))), ")");
  if (any.dtype().kind() != 'f')
    fail(what, " has dtype ", std::string(py::str(any.dtype())),
         ", expected a floating-point array (float32)");
  return FloatArray::ensure(any);
}

std::string shape_text(const py::array& a) {
  std::string s = "(";
  for (py::ssize_t d = 0; d < a.ndim(); ++d) s += (d ? ", " : "") + std::to_string(a.shape(d));
  return s + (a.ndim() == 1 ? ",)" : ")");
}

}  // namespace forediff::python

PYBIND11_MODULE(_forediff, m) {
  m.doc() = "forediff's C++ inference (DP3, ForeDiffusion and their family) for Python; see docs/python.md";
  m.attr("__version__") = FOREDIFF_VERSION;
  // Every forediff::Error (bad shapes, dtypes, non-finite values, unreadable files, unknown modes) raises
  // forediff.Error, a ValueError carrying forediff's message.
  py::register_exception<forediff::Error>(m, "Error", PyExc_ValueError);

  m.def(
      "supported_weight_types",
      [] {
        std::vector<std::string> names;
        for (forediff::infer::WeightType t : forediff::infer::supported_weight_type_list())
          names.push_back(forediff::infer::weight_type_name(t));
        return names;
      },
      "The weight types (numeric modes of the planned path) this machine runs, e.g. ['f32', 'bf16']; "
      "weights='zoo' (the module forward) runs everywhere too.");

  forediff::python::bind_policy(m);
  forediff::python::bind_vision(m);
  forediff::python::bind_runner(m);
}
