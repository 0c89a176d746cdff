// Image layers with PyTorch's parameter names and layouts: Conv2d [out, in, k, k] (square kernel,
// dilation 1, groups 1), MaxPool2d, AdaptiveAvgPool2d, Flatten, and robomimic's SpatialSoftmax (its
// keypoint convolution `nets`, its `temperature` buffer or learnable parameter, its `pos_x` / `pos_y`
// buffers). Each keeps its options so clone() can rebuild it.
#pragma once

#include <memory>
#include <string>

#include "forediff/autograd/functions.hpp"
#include "forediff/autograd/image_functions.hpp"
#include "forediff/nn/init.hpp"
#include "forediff/nn/layers.hpp"
#include "forediff/nn/module.hpp"

namespace forediff {

struct Conv2dLayerOptions {
  int64_t in_channels = 0, out_channels = 0, kernel_size = 1;
  int64_t stride = 1, padding = 0;
  bool bias = true;
};

template <class T>
class Conv2d : public UnaryModule<T> {
 public:
  Conv2d(const Conv2dLayerOptions& o, Generator& gen) : options_(o) {
    FOREDIFF_CHECK(
        o.in_channels > 0 && o.out_channels > 0 && o.kernel_size > 0 && o.stride > 0 && o.padding >= 0,
        "Conv2d: invalid options in ", o.in_channels, ", out ", o.out_channels, ", kernel ", o.kernel_size,
        ", stride ", o.stride, ", padding ", o.padding);
    const Shape ws{o.out_channels, o.in_channels, o.kernel_size, o.kernel_size};
    weight = this->register_parameter("weight", init::default_weight<T>(ws, gen));
    if (o.bias)
      bias = this->register_parameter("bias", init::default_bias<T>(o.out_channels, init::fan_in(ws), gen));
  }
  std::string type_name() const override { return "Conv2d"; }
  Variable<T> forward(const Variable<T>& x) override {
    return conv2d(x, weight, bias, Conv2dOptions::square(options_.stride, options_.padding));
  }
  std::shared_ptr<Module<T>> clone() const override { return detail::clone_by_options<Conv2d, T>(*this); }
  const Conv2dLayerOptions& options() const { return options_; }

  Variable<T> weight, bias;  // bias has an undefined value when disabled

 private:
  Conv2dLayerOptions options_;
};

template <class T>
class MaxPool2d : public UnaryModule<T> {
 public:
  MaxPool2d(int64_t kernel_size, int64_t stride, int64_t padding)
      : options_(MaxPool2dOptions::square(kernel_size, stride, padding)) {}
  std::string type_name() const override { return "MaxPool2d"; }
  Variable<T> forward(const Variable<T>& x) override { return max_pool2d(x, options_); }
  const MaxPool2dOptions& options() const { return options_; }
  std::shared_ptr<Module<T>> clone() const override {
    auto copy = std::make_shared<MaxPool2d>(options_.kernel_h, options_.stride_h, options_.padding_h);
    copy->train(this->is_training());
    return copy;
  }

 private:
  MaxPool2dOptions options_;
};

template <class T>
class AdaptiveAvgPool2d : public UnaryModule<T> {
 public:
  AdaptiveAvgPool2d(int64_t out_h, int64_t out_w) : out_h_(out_h), out_w_(out_w) {
    FOREDIFF_CHECK(out_h > 0 && out_w > 0, "AdaptiveAvgPool2d: output size must be positive, got ", out_h,
                   " x ", out_w);
  }
  std::string type_name() const override { return "AdaptiveAvgPool2d"; }
  Variable<T> forward(const Variable<T>& x) override { return adaptive_avg_pool2d(x, out_h_, out_w_); }
  int64_t output_h() const { return out_h_; }
  int64_t output_w() const { return out_w_; }
  std::shared_ptr<Module<T>> clone() const override {
    auto copy = std::make_shared<AdaptiveAvgPool2d>(out_h_, out_w_);
    copy->train(this->is_training());
    return copy;
  }

 private:
  int64_t out_h_, out_w_;
};

// torch.nn.Flatten(start_dim = 1): [B, ...] -> [B, prod(...)].
template <class T>
class Flatten : public UnaryModule<T> {
 public:
  std::string type_name() const override { return "Flatten"; }
  Variable<T> forward(const Variable<T>& x) override {
    FOREDIFF_CHECK(x.dim() >= 1, "Flatten: input must have a batch dim, got ", to_string(x.shape()));
    return reshape(x, {x.size(0), x.size(0) > 0 ? x.numel() / x.size(0) : 0});
  }
  std::shared_ptr<Module<T>> clone() const override {
    auto copy = std::make_shared<Flatten>();
    copy->train(this->is_training());
    return copy;
  }
};

struct SpatialSoftmaxOptions {
  int64_t in_channels = 0, height = 0, width = 0;  // the feature map it reads, fixed at construction
  int64_t num_kp = 32;                             // keypoint convolution to num_kp channels; 0: none
  double temperature = 1.0;
  bool learnable_temperature = false;
  int64_t keypoints() const { return num_kp > 0 ? num_kp : in_channels; }
};

// robomimic's SpatialSoftmax (noise_std 0, no variance output): [B, C, H, W] -> [B, K, 2] keypoints (x, y)
// in [-1, 1]. The temperature is a buffer unless learnable (then a parameter), as in robomimic.
template <class T>
class SpatialSoftmax : public UnaryModule<T> {
 public:
  SpatialSoftmax(const SpatialSoftmaxOptions& o, Generator& gen) : options_(o) {
    FOREDIFF_CHECK(o.in_channels > 0 && o.height > 0 && o.width > 0 && o.num_kp >= 0 && o.temperature > 0,
                   "SpatialSoftmax: invalid options: input ", o.in_channels, " x ", o.height, " x ", o.width,
                   ", num_kp ", o.num_kp, ", temperature ", o.temperature);
    if (o.num_kp > 0)
      nets = this->register_module(
          "nets", std::make_shared<Conv2d<T>>(Conv2dLayerOptions{o.in_channels, o.num_kp, 1}, gen));
    const Tensor<T> t = Tensor<T>::full({1}, static_cast<T>(o.temperature));
    if (o.learnable_temperature)
      temperature = this->register_parameter("temperature", t);
    else
      temperature = Variable<T>(this->register_buffer("temperature", t));
    Tensor<T> px, py;
    spatial_softmax_grids(o.height, o.width, &px, &py);
    pos_x = this->register_buffer("pos_x", px);
    pos_y = this->register_buffer("pos_y", py);
  }
  std::string type_name() const override { return "SpatialSoftmax"; }
  Variable<T> forward(const Variable<T>& x) override {
    FOREDIFF_CHECK(x.dim() == 4 && x.size(1) == options_.in_channels && x.size(2) == options_.height &&
                       x.size(3) == options_.width,
                   "SpatialSoftmax: input ", to_string(x.shape()), " must be [B, ", options_.in_channels,
                   ", ", options_.height, ", ", options_.width, "]");
    const Variable<T> features = nets ? nets->forward(x) : x;
    return spatial_softmax(features, temperature, pos_x, pos_y);
  }
  std::shared_ptr<Module<T>> clone() const override {
    return detail::clone_by_options<SpatialSoftmax, T>(*this);
  }
  const SpatialSoftmaxOptions& options() const { return options_; }

  std::shared_ptr<Conv2d<T>> nets;  // null when num_kp is 0
  Variable<T> temperature;          // shares the buffer's storage when not learnable
  Tensor<T> pos_x, pos_y;           // [1, H * W]

 private:
  SpatialSoftmaxOptions options_;
};

}  // namespace forediff
