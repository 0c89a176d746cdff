// A downstream program: includes the umbrella header and checks a small computation.
#include <forediff/forediff.hpp>

#include <cstdio>

int main() {
  using namespace forediff;
  Variable<double> x(Tensor<double>::from_vector({3}, {1.0, 2.0, 3.0}), /*requires_grad=*/true);
  Variable<double> y = sum(mul(x, x));
  y.backward();
  const auto g = x.grad().to_vector();
  const bool ok = y.value().item() == 14.0 && g[0] == 2.0 && g[1] == 4.0 && g[2] == 6.0;
  std::printf("forediff downstream: sum(x*x) = %g, grad ok: %s\n", y.value().item(), ok ? "yes" : "no");
  return ok ? 0 : 1;
}
