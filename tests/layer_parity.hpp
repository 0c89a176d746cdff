// Layer parity against a golden file written by tests/reference/gen_nn.py or gen_image.py: the module
// loads state.* by name (strict), runs `input`, and its output, input gradient and every parameter's
// gradient (for `cotangent`) are compared with the file's, relative to the reference's scale.
#pragma once

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <set>
#include <string>
#include <type_traits>
#include <vector>

#include "forediff/io/safetensors.hpp"
#include "forediff/nn/module.hpp"
#include "forediff/nn/safetensors_source.hpp"
#include "forediff/nn/state_dict.hpp"

#ifndef FOREDIFF_GOLDEN_DIR
#error "layer_parity.hpp needs FOREDIFF_GOLDEN_DIR (tests/CMakeLists.txt defines it)"
#endif

namespace forediff::test_support {

template <class T>
double max_abs(const Tensor<T>& t) {
  double m = 0;
  for (T v : t.contiguous().to_vector()) m = std::max(m, std::abs(double(v)));
  return m;
}

// max |a - b| / max(max |b|, floor): the error relative to the reference's scale, or to `floor` where the
// reference is smaller (a gradient that is zero in exact arithmetic).
template <class T>
double relative_error(const Tensor<T>& a, const Tensor<T>& b, double floor = 1e-300) {
  EXPECT_EQ(a.shape(), b.shape());
  if (a.shape() != b.shape()) return 1e300;
  const std::vector<T> va = a.contiguous().to_vector(), vb = b.contiguous().to_vector();
  double diff = 0, scale = 0;
  for (size_t i = 0; i < va.size(); ++i) {
    diff = std::max(diff, std::abs(double(va[i]) - double(vb[i])));
    scale = std::max(scale, std::abs(double(vb[i])));
  }
  return diff / std::max(scale, floor);
}

// Returns the worst relative error. With floor_at_input_gradient, parameter gradients are measured
// against at least the input gradient's scale (for parameters whose exact gradient is zero, such as a
// bias before a softmax, which is invariant to a shift).
template <class T>
double expect_layer_parity(UnaryModule<T>& module, const SafetensorsFile& file, double tol,
                           bool floor_at_input_gradient = false) {
  LoadOptions opt;
  opt.prefix = "state.";  // input, output and grad.* are other components of the file
  load_state_dict(module, safetensors_source<T>(file), opt);  // strict

  Variable<T> x(file.get<T>("input"), /*requires_grad=*/true);
  Variable<T> y = module.forward(x);
  const double e_out = relative_error(y.value(), file.get<T>("output"));
  y.backward(file.get<T>("cotangent"));
  const double e_in = relative_error(x.grad(), file.get<T>("grad.input"));
  EXPECT_LE(e_out, tol) << "output";
  EXPECT_LE(e_in, tol) << "grad.input";
  double worst = std::max(e_out, e_in);
  const double floor = floor_at_input_gradient ? max_abs(file.get<T>("grad.input")) : 1e-300;
  std::set<std::string> grads_in_file, params;
  for (const auto& n : file.names())
    if (n.rfind("grad.", 0) == 0 && n != "grad.input") grads_in_file.insert(n.substr(5));
  for (auto& [n, p] : module.named_parameters()) {
    params.insert(n);
    EXPECT_TRUE(p.grad().defined()) << n;
    if (!p.grad().defined()) continue;
    const double e = relative_error(p.grad(), file.get<T>("grad." + n), floor);
    EXPECT_LE(e, tol) << "grad." << n;
    worst = std::max(worst, e);
  }
  EXPECT_EQ(params, grads_in_file);
  return worst;
}

// expect_layer_parity on each case of a golden set: the file <prefix><case>_f32 (or _f64 for double)
// .safetensors in the golden folder against the module build(case), after check(module, file) has run
// (`check` may test what the module holds before the load). Prints the set's worst relative error under
// `what` and returns it.
template <class T, class Build, class Check>
double expect_cases_parity(const std::vector<std::string>& cases, const std::string& prefix, Build build,
                           Check check, double tol, bool floor_at_input_gradient, const std::string& what) {
  const bool is_float = std::is_same<T, float>::value;
  double worst = 0;
  for (const std::string& name : cases) {
    SCOPED_TRACE(name);
    const SafetensorsFile file = SafetensorsFile::read(std::string(FOREDIFF_GOLDEN_DIR) + "/" + prefix +
                                                       name + (is_float ? "_f32" : "_f64") + ".safetensors");
    auto module = build(name);
    check(*module, file);
    worst = std::max(worst, expect_layer_parity(*module, file, tol, floor_at_input_gradient));
  }
  std::printf("[ parity ] %s, %s: worst relative error %.3g\n", what.c_str(), is_float ? "float" : "double",
              worst);
  return worst;
}

}  // namespace forediff::test_support
