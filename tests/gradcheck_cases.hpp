// Helpers for the finite-difference gradchecks of the kernel tests (double): seeded random leaves, a leaf
// whose value is a non-contiguous view, and an expectation that names the case and reports mismatches.
#pragma once

#include <gtest/gtest.h>

#include <functional>
#include <string>
#include <vector>

#include "forediff/autograd/gradcheck.hpp"

namespace forediff::test_support {

using VarD = Variable<double>;
using Inputs = std::vector<VarD>;

inline Tensor<double> randn(const Shape& s, uint64_t seed) {
  Generator g(seed);
  return Tensor<double>::randn(s, g);
}
inline VarD leaf(const Shape& s, uint64_t seed) { return VarD(randn(s, seed), true); }
// A leaf whose value is a non-contiguous view: stored [d0, d2, d1], seen as [d0, d1, d2].
inline VarD transposed_leaf(const Shape& s, uint64_t seed) {
  const Tensor<double> base = randn({s[0], s[2], s[1]}, seed);
  const Tensor<double> view = base.transpose(1, 2);
  EXPECT_FALSE(view.is_contiguous());
  return VarD(view, true);
}

inline void expect_gradcheck(const std::function<VarD(const Inputs&)>& f, const Inputs& inputs,
                             const std::string& what) {
  const GradcheckResult r = gradcheck(f, inputs);
  EXPECT_TRUE(r.ok) << what << ": max abs error " << r.max_abs_error << "\n" << r.report;
}

}  // namespace forediff::test_support
