// The worked example of docs/tensor_autograd.md: a layer built from existing ops, a hand-written
// backward with Variable::from_op, and both checked by gradcheck. Exits non-zero if they disagree.
#include <cstdio>

#include "forediff/autograd/functions.hpp"
#include "forediff/autograd/gradcheck.hpp"

using namespace forediff;

// y = x * sigmoid(alpha * x), a learnable-slope SiLU; its gradient comes from the ops it uses.
template <class T>
Variable<T> swish(const Variable<T>& x, const Variable<T>& alpha) {
  return mul(x, sigmoid(mul(alpha, x)));
}

// x^3 with its backward written by hand.
template <class T>
Variable<T> cube(const Variable<T>& x) {
  const Tensor<T> xv = x.value();
  return Variable<T>::from_op(mul(mul(xv, xv), xv), {x}, [xv](const Tensor<T>& g, GradientSink<T>& s) {
    if (s.needs(0)) s.add(0, mul(g, mul_scalar(mul(xv, xv), T(3))));
  }, "cube");
}

int main() {
  Generator gen(0);
  Variable<double> x(Tensor<double>::randn({4, 3}, gen), true);
  Variable<double> a(Tensor<double>::randn({1, 3}, gen), true);  // broadcast over rows
  auto r = gradcheck([](const std::vector<Variable<double>>& in) { return swish(cube(in[0]), in[1]); }, {x, a});
  std::printf("%s (max error %g)\n", r.ok ? "gradients match" : r.report.c_str(), r.max_abs_error);
  return r.ok ? 0 : 1;
}
