// A two-layer MLP fitted to y = sin(3x) by reverse-mode autograd and plain gradient descent: the
// smallest complete use of forediff's tensor, nn and autograd layers. Prints the loss as it falls.
#include <cstdio>

#include "forediff/forediff.hpp"
#include "forediff/nn/containers.hpp"
#include "forediff/nn/layers.hpp"

int main() {
  using namespace forediff;
  Generator gen(0);
  const Tensor<float> x = Tensor<float>::rand({256, 1}, gen, -1.0f, 1.0f);
  const Tensor<float> y = sin(mul_scalar(x, 3.0f));

  Sequential<float> net;
  net.push_back(std::make_shared<Linear<float>>(1, 64, gen));
  net.push_back(std::make_shared<Mish<float>>());
  net.push_back(std::make_shared<Linear<float>>(64, 1, gen));

  const float lr = 0.1f;
  for (int step = 0; step <= 1500; ++step) {
    net.zero_grad();
    Variable<float> loss = mse_loss(net.forward(Variable<float>(x)), Variable<float>(y));
    loss.backward();
    {
      NoGradGuard no_grad;
      for (auto& p : net.parameters()) p.value() = sub(p.value(), mul_scalar(p.grad(), lr));
    }
    if (step % 250 == 0) std::printf("step %4d  loss %.6f\n", step, loss.value().item());
  }
  return 0;
}
