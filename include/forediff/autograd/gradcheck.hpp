// gradcheck: compares the gradients that backward() computes with central finite differences, in
// double precision, for any function of Variables. It uses a random cotangent (so every output
// element matters) and pre-fills the inputs' gradients with random values, which proves that backward
// accumulates into existing gradients instead of overwriting them. Users writing their own layers
// should run it on them.
#pragma once

#include <cmath>
#include <functional>
#include <sstream>
#include <string>
#include <vector>

#include "forediff/autograd/variable.hpp"

namespace forediff {

struct GradcheckOptions {
  double eps = 1e-6;       // finite-difference step
  double atol = 1e-5;      // allowed |analytic - numeric| is atol + rtol * |numeric|
  double rtol = 1e-4;
  uint64_t seed = 1234;    // cotangent and gradient pre-fill
  bool check_accumulation = true;
};

struct GradcheckResult {
  bool ok = true;
  double max_abs_error = 0.0;
  std::string report;  // the first mismatches, or empty
  explicit operator bool() const { return ok; }
};

namespace detail {
// Element offsets of every index of t, in row-major index order (works for any strides).
inline std::vector<int64_t> element_offsets(const Tensor<double>& t) {
  std::vector<int64_t> offsets;
  offsets.reserve(static_cast<size_t>(t.numel()));
  for_each_strided<1>(t.shape(), {&t.strides()}, [&](const std::array<int64_t, 1>& o) { offsets.push_back(o[0]); },
                      /*parallel=*/false);
  return offsets;
}
inline double dot(const Tensor<double>& a, const Tensor<double>& b) {
  const Tensor<double> ac = a.contiguous(), bc = b.contiguous();
  double s = 0;
  for (int64_t i = 0; i < ac.numel(); ++i) s += ac.data()[i] * bc.data()[i];
  return s;
}
}  // namespace detail

// f maps the inputs to one output Variable (any shape). Inputs that do not require grad are held fixed.
// Input values may be non-contiguous views; they are perturbed in place (and restored).
inline GradcheckResult gradcheck(const std::function<Variable<double>(const std::vector<Variable<double>>&)>& f,
                                 std::vector<Variable<double>> inputs, const GradcheckOptions& opt = {}) {
  GradcheckResult result;
  Generator gen(opt.seed);
  Variable<double> y = f(inputs);
  FOREDIFF_CHECK(y.requires_grad(), "gradcheck: the output does not require grad");
  const Tensor<double> cotangent = Tensor<double>::randn(y.shape(), gen);

  std::vector<Tensor<double>> prefill(inputs.size());
  for (size_t i = 0; i < inputs.size(); ++i) {
    if (!inputs[i].requires_grad()) continue;
    FOREDIFF_CHECK(inputs[i].is_leaf(), "gradcheck: input ", i, " must be a leaf variable");
    if (opt.check_accumulation) {
      prefill[i] = Tensor<double>::randn(inputs[i].shape(), gen);
      inputs[i].grad() = prefill[i].clone();
    } else {
      inputs[i].zero_grad();
    }
  }
  y.backward(cotangent);

  std::ostringstream report;
  int mismatches = 0;
  for (size_t i = 0; i < inputs.size(); ++i) {
    if (!inputs[i].requires_grad()) continue;
    Tensor<double> analytic = inputs[i].grad().defined() ? inputs[i].grad().contiguous()
                                                         : Tensor<double>::zeros(inputs[i].shape());
    if (prefill[i].defined()) analytic = sub(analytic, prefill[i]);
    Tensor<double>& x = inputs[i].value();
    const std::vector<int64_t> offsets = detail::element_offsets(x);
    double* p = x.data();
    for (size_t k = 0; k < offsets.size(); ++k) {
      const double saved = p[offsets[k]];
      double plus, minus;
      {
        NoGradGuard no_grad;
        p[offsets[k]] = saved + opt.eps;
        plus = detail::dot(f(inputs).value(), cotangent);
        p[offsets[k]] = saved - opt.eps;
        minus = detail::dot(f(inputs).value(), cotangent);
        p[offsets[k]] = saved;
      }
      const double numeric = (plus - minus) / (2 * opt.eps);
      const double a = analytic.data()[k];
      const double err = std::abs(a - numeric);
      result.max_abs_error = std::max(result.max_abs_error, err);
      if (!(err <= opt.atol + opt.rtol * std::abs(numeric))) {
        result.ok = false;
        if (mismatches++ < 8)
          report << "input " << i << " element " << k << ": analytic " << a << ", numeric " << numeric << "\n";
      }
    }
  }
  result.report = report.str();
  return result;
}

}  // namespace forediff
