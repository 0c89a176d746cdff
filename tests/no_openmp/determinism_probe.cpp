// Writes the raw bytes of a fixed set of kernel results (forward and backward) to a file. Built twice,
// with and without OpenMP; CTest compares the two files byte for byte, proving that the library gives
// identical results without OpenMP.
#include <cstdio>
#include <fstream>
#include <vector>

#include "forediff/autograd/functions.hpp"
#include "forediff/autograd/nn_functions.hpp"

using namespace forediff;

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: determinism_probe OUT.bin\n");
    return 2;
  }
  set_num_threads(2);
  Generator gen(42);
  std::vector<Tensor<float>> results;
  Variable<float> x(Tensor<float>::randn({8, 64, 16}, gen), true);
  Variable<float> w(Tensor<float>::randn({128, 64, 5}, gen), true);
  Variable<float> b(Tensor<float>::randn({128}, gen), true);
  Variable<float> y = conv1d(x, w, b, 1, 2);
  Variable<float> gw(Tensor<float>::ones({128}), true), gb(Tensor<float>::zeros({128}), true);
  y = mish(group_norm(y, 8, gw, gb));
  Variable<float> wt(Tensor<float>::randn({128, 32, 4}, gen), true);
  y = conv_transpose1d(y, wt, Variable<float>(), 2, 1);
  Variable<float> m(Tensor<float>::randn({32, 300}, gen), true);
  Variable<float> z = matmul(reshape(y, {8 * 32, 32}), narrow(m, 1, 0, 300));
  Variable<float> loss = add(mean(z), var(reshape(z, {-1})));
  loss.backward();
  for (const auto& t : {y.value(), z.value(), loss.value(), x.grad(), w.grad(), b.grad(), wt.grad(), m.grad(), gw.grad()})
    results.push_back(t.contiguous());
  results.push_back(sum(Tensor<float>::randn({300000}, gen)));
  std::ofstream out(argv[1], std::ios::binary);
  for (const auto& t : results)
    out.write(reinterpret_cast<const char*>(t.data()), static_cast<std::streamsize>(t.numel() * sizeof(float)));
  return out ? 0 : 1;
}
