// PyTorch's default parameter initialisation, drawn from forediff's seedable Generator:
// weights kaiming_uniform(a = sqrt(5)), i.e. U(-1/sqrt(fan_in), 1/sqrt(fan_in)); biases the same bound;
// and torchvision's ResNet convolution init.
// fan_in follows torch.nn.init._calculate_fan_in_and_fan_out: size(1) times the receptive field, for
// every weight layout (so for ConvTranspose1d's [in, out/groups, k] it is out/groups * k).
#pragma once

#include <cmath>

#include "forediff/core/tensor.hpp"

namespace forediff::init {

inline int64_t fan_in(const Shape& weight_shape) {
  FOREDIFF_CHECK(weight_shape.size() >= 2, "fan_in: weight shape ", to_string(weight_shape), " needs 2+ dims");
  int64_t receptive = 1;
  for (size_t d = 2; d < weight_shape.size(); ++d) receptive *= weight_shape[d];
  return weight_shape[1] * receptive;
}

template <class T>
Tensor<T> uniform(const Shape& shape, double bound, Generator& gen) {
  return Tensor<T>::rand(shape, gen, static_cast<T>(-bound), static_cast<T>(bound));
}

// kaiming_uniform_(a = sqrt(5)): gain sqrt(2 / (1 + a^2)) * sqrt(3 / fan_in) = 1 / sqrt(fan_in).
template <class T>
Tensor<T> default_weight(const Shape& shape, Generator& gen) {
  const int64_t f = fan_in(shape);
  return uniform<T>(shape, f > 0 ? 1.0 / std::sqrt(static_cast<double>(f)) : 0.0, gen);
}

template <class T>
Tensor<T> default_bias(int64_t size, int64_t weight_fan_in, Generator& gen) {
  return uniform<T>({size}, weight_fan_in > 0 ? 1.0 / std::sqrt(static_cast<double>(weight_fan_in)) : 0.0, gen);
}

// kaiming_normal_(mode = "fan_out", nonlinearity = "relu"), torchvision's ResNet convolutions:
// N(0, 2 / fan_out) with fan_out = size(0) times the receptive field.
template <class T>
Tensor<T> kaiming_normal_fan_out(const Shape& shape, Generator& gen) {
  FOREDIFF_CHECK(shape.size() >= 2, "kaiming_normal_fan_out: weight shape ", to_string(shape),
                 " needs 2+ dims");
  int64_t fan_out = shape[0];
  for (size_t d = 2; d < shape.size(); ++d) fan_out *= shape[d];
  return Tensor<T>::randn(shape, gen, T(0), static_cast<T>(std::sqrt(2.0 / static_cast<double>(fan_out))));
}

}  // namespace forediff::init
