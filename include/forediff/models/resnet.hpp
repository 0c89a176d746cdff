// torchvision's ResNet-18 with every BatchNorm2d(C) replaced by GroupNorm(C / 16, C), as diffusion_policy
// builds its image encoders (replace_submodules with use_group_norm / obs_encoder_group_norm), in the two
// module trees its checkpoints name:
//   - ResNet18Conv: robomimic's base_nets.ResNet18Conv, the trunk without avgpool and fc, held as
//     `nets` = Sequential(conv1, bn1, relu, maxpool, layer1, ..., layer4), so `nets.0.weight`,
//     `nets.4.0.conv1.weight`, `nets.5.0.downsample.1.weight`, ... -> [B, 512, ceil(H / 32), ceil(W / 32)];
//   - ResNet18: torchvision's own names (conv1, bn1, layer1.0.conv1, ..., fc an Identity), global average
//     pooling kept, as diffusion_policy's get_resnet('resnet18') -> [B, 512].
// The norm layers keep BatchNorm's names (bn1, bn2, downsample.1). Convolutions start from torchvision's
// kaiming_normal(fan_out, relu), the norms at weight 1, bias 0.
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "forediff/nn/containers.hpp"
#include "forediff/nn/image_layers.hpp"
#include "forediff/nn/layers.hpp"

namespace forediff {

struct ResNet18Options {
  int64_t input_channels = 3;
  int64_t channels_per_group = 16;  // GroupNorm(C / channels_per_group, C) in place of BatchNorm2d(C)
};

// The trunk's output size along an axis of length L: conv1 (7, stride 2, pad 3), maxpool (3, 2, 1), then
// the stride-2 first blocks of layer2..4.
inline int64_t resnet18_feature_size(int64_t L) {
  int64_t s = conv2d_output_size(L, 7, 2, 3);
  s = max_pool2d_output_size(s, 3, 2, 1);
  for (int i = 0; i < 3; ++i) s = conv2d_output_size(s, 3, 2, 1);
  return s;
}

namespace detail {
template <class T>
std::shared_ptr<Conv2d<T>> resnet_conv(int64_t in, int64_t out, int64_t k, int64_t stride, int64_t pad,
                                       Generator& gen) {
  auto c = std::make_shared<Conv2d<T>>(Conv2dLayerOptions{in, out, k, stride, pad, /*bias=*/false}, gen);
  c->weight.value() = init::kaiming_normal_fan_out<T>(c->weight.shape(), gen);
  return c;
}
template <class T>
std::shared_ptr<GroupNorm<T>> resnet_norm(int64_t channels, const ResNet18Options& o) {
  FOREDIFF_CHECK(o.channels_per_group > 0 && channels % o.channels_per_group == 0, "ResNet18: ", channels,
                 " channels do not split into groups of ", o.channels_per_group);
  return std::make_shared<GroupNorm<T>>(channels / o.channels_per_group, channels);
}
}  // namespace detail

// torchvision's BasicBlock: relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x)), the shortcut a 1x1
// stride-s conv and norm (`downsample.0`, `downsample.1`) where the shape changes.
template <class T>
class BasicBlock : public UnaryModule<T> {
 public:
  BasicBlock(int64_t in, int64_t out, int64_t stride, const ResNet18Options& o, Generator& gen)
      : in_(in), out_(out), stride_(stride), options_(o) {
    conv1 = this->register_module("conv1", detail::resnet_conv<T>(in, out, 3, stride, 1, gen));
    bn1 = this->register_module("bn1", detail::resnet_norm<T>(out, o));
    conv2 = this->register_module("conv2", detail::resnet_conv<T>(out, out, 3, 1, 1, gen));
    bn2 = this->register_module("bn2", detail::resnet_norm<T>(out, o));
    if (stride != 1 || in != out) {
      downsample = this->register_module("downsample", std::make_shared<Sequential<T>>());
      downsample->push_back(detail::resnet_conv<T>(in, out, 1, stride, 0, gen));
      downsample->push_back(detail::resnet_norm<T>(out, o));
    }
  }
  std::string type_name() const override { return "BasicBlock"; }
  Variable<T> forward(const Variable<T>& x) override {
    Variable<T> h = relu(bn1->forward(conv1->forward(x)));
    h = bn2->forward(conv2->forward(h));
    return relu(h + (downsample ? downsample->forward(x) : x));
  }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<BasicBlock>(in_, out_, stride_, options_, unused);
    c->copy_state_from(*this);
    return c;
  }

  std::shared_ptr<Conv2d<T>> conv1, conv2;
  std::shared_ptr<GroupNorm<T>> bn1, bn2;
  std::shared_ptr<Sequential<T>> downsample;  // null when the shortcut is the identity

 private:
  int64_t in_, out_, stride_;
  ResNet18Options options_;
};

namespace detail {
// conv1, bn1, relu, maxpool, layer1..layer4, in torchvision's order.
template <class T>
std::vector<std::pair<std::string, std::shared_ptr<UnaryModule<T>>>> resnet18_trunk(const ResNet18Options& o,
                                                                                    Generator& gen) {
  FOREDIFF_CHECK(o.input_channels > 0, "ResNet18: input channels must be positive, got ", o.input_channels);
  std::vector<std::pair<std::string, std::shared_ptr<UnaryModule<T>>>> parts;
  parts.emplace_back("conv1", resnet_conv<T>(o.input_channels, 64, 7, 2, 3, gen));
  parts.emplace_back("bn1", resnet_norm<T>(64, o));
  parts.emplace_back("relu", std::make_shared<ReLU<T>>());
  parts.emplace_back("maxpool", std::make_shared<MaxPool2d<T>>(3, 2, 1));
  int64_t in = 64;
  const int64_t widths[] = {64, 128, 256, 512};
  for (int i = 0; i < 4; ++i) {
    auto layer = std::make_shared<Sequential<T>>();
    layer->push_back(std::make_shared<BasicBlock<T>>(in, widths[i], i == 0 ? 1 : 2, o, gen));
    layer->push_back(std::make_shared<BasicBlock<T>>(widths[i], widths[i], 1, o, gen));
    parts.emplace_back("layer" + std::to_string(i + 1), layer);
    in = widths[i];
  }
  return parts;
}

template <class T>
void check_image_input(const Variable<T>& x, int64_t channels, const char* who) {
  FOREDIFF_CHECK(x.dim() == 4 && x.size(1) == channels && x.size(2) > 0 && x.size(3) > 0, who, ": images ",
                 to_string(x.shape()), " must be [B, ", channels, ", H, W]");
}
}  // namespace detail

// robomimic's ResNet18Conv (GroupNorm variant): images [B, C, H, W] -> features [B, 512, h, w].
template <class T>
class ResNet18Conv : public UnaryModule<T> {
 public:
  ResNet18Conv(const ResNet18Options& o, Generator& gen) : options_(o) {
    nets = this->register_module("nets", std::make_shared<Sequential<T>>());
    for (auto& [name, m] : detail::resnet18_trunk<T>(o, gen)) nets->push_back(m);
  }
  std::string type_name() const override { return "ResNet18Conv"; }
  Variable<T> forward(const Variable<T>& x) override {
    detail::check_image_input(x, options_.input_channels, "ResNet18Conv");
    return nets->forward(x);
  }
  std::shared_ptr<Module<T>> clone() const override {
    return detail::clone_by_options<ResNet18Conv, T>(*this);
  }
  const ResNet18Options& options() const { return options_; }
  static constexpr int64_t kOutputChannels = 512;

  std::shared_ptr<Sequential<T>> nets;

 private:
  ResNet18Options options_;
};

// torchvision's resnet18 with fc = Identity (GroupNorm variant): images [B, C, H, W] -> [B, 512].
template <class T>
class ResNet18 : public UnaryModule<T> {
 public:
  ResNet18(const ResNet18Options& o, Generator& gen) : options_(o) {
    for (auto& [name, m] : detail::resnet18_trunk<T>(o, gen))
      trunk_.push_back(this->register_module(name, m));
    avgpool = this->register_module("avgpool", std::make_shared<AdaptiveAvgPool2d<T>>(1, 1));
    fc = this->register_module("fc", std::make_shared<Identity<T>>());
  }
  std::string type_name() const override { return "ResNet18"; }
  Variable<T> forward(const Variable<T>& x) override {
    detail::check_image_input(x, options_.input_channels, "ResNet18");
    Variable<T> h = x;
    for (auto& m : trunk_) h = m->forward(h);
    h = avgpool->forward(h);
    return fc->forward(reshape(h, {h.size(0), h.size(1)}));
  }
  std::shared_ptr<Module<T>> clone() const override { return detail::clone_by_options<ResNet18, T>(*this); }
  const ResNet18Options& options() const { return options_; }
  // conv1, bn1, relu, maxpool, layer1..layer4 (what runs before the pool), in order.
  const std::vector<std::shared_ptr<UnaryModule<T>>>& trunk() const { return trunk_; }
  static constexpr int64_t kOutputChannels = 512;

  std::shared_ptr<AdaptiveAvgPool2d<T>> avgpool;
  std::shared_ptr<Identity<T>> fc;

 private:
  std::vector<std::shared_ptr<UnaryModule<T>>> trunk_;
  ResNet18Options options_;
};

}  // namespace forediff
