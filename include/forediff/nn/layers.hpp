// The standard layers with PyTorch's parameter names and layouts: Linear [out, in], Conv1d
// [out, in/groups, k], ConvTranspose1d [in, out/groups, k], GroupNorm / LayerNorm (weight, bias), and
// the parameter-free activations. Each keeps its options so clone() can rebuild it.
#pragma once

#include <memory>
#include <string>

#include "forediff/autograd/functions.hpp"
#include "forediff/autograd/nn_functions.hpp"
#include "forediff/nn/init.hpp"
#include "forediff/nn/module.hpp"

namespace forediff {

namespace detail {
// clone() for a module whose constructor takes (options, generator): rebuild, then copy the values.
template <class M, class T>
std::shared_ptr<Module<T>> clone_by_options(const M& m) {
  Generator unused(0);
  auto copy = std::make_shared<M>(m.options(), unused);
  copy->copy_state_from(m);
  copy->train(m.is_training());
  return copy;
}
}  // namespace detail

struct LinearOptions {
  int64_t in_features = 0, out_features = 0;
  bool bias = true;
};

template <class T>
class Linear : public UnaryModule<T> {
 public:
  Linear(const LinearOptions& o, Generator& gen) : options_(o) {
    FOREDIFF_CHECK(o.in_features > 0 && o.out_features > 0, "Linear: features must be positive, got in ",
                   o.in_features, ", out ", o.out_features);
    weight = this->register_parameter("weight", init::default_weight<T>({o.out_features, o.in_features}, gen));
    if (o.bias) bias = this->register_parameter("bias", init::default_bias<T>(o.out_features, o.in_features, gen));
  }
  Linear(int64_t in, int64_t out, Generator& gen, bool with_bias = true) : Linear(LinearOptions{in, out, with_bias}, gen) {}
  std::string type_name() const override { return "Linear"; }
  Variable<T> forward(const Variable<T>& x) override {
    FOREDIFF_CHECK(x.dim() >= 1 && x.size(-1) == options_.in_features, "Linear: input shape ", to_string(x.shape()),
                   " must end in in_features = ", options_.in_features);
    return linear(x, weight, bias);
  }
  std::shared_ptr<Module<T>> clone() const override { return detail::clone_by_options<Linear, T>(*this); }
  const LinearOptions& options() const { return options_; }

  Variable<T> weight, bias;  // bias has an undefined value when disabled

 private:
  LinearOptions options_;
};

struct Conv1dLayerOptions {
  int64_t in_channels = 0, out_channels = 0, kernel_size = 1;
  int64_t stride = 1, padding = 0, dilation = 1, groups = 1;
  bool bias = true;
};

template <class T>
class Conv1d : public UnaryModule<T> {
 public:
  Conv1d(const Conv1dLayerOptions& o, Generator& gen) : options_(o) {
    FOREDIFF_CHECK(o.in_channels > 0 && o.out_channels > 0 && o.kernel_size > 0 && o.groups > 0 &&
                       o.in_channels % o.groups == 0 && o.out_channels % o.groups == 0,
                   "Conv1d: invalid options in ", o.in_channels, ", out ", o.out_channels, ", kernel ",
                   o.kernel_size, ", groups ", o.groups);
    const Shape ws{o.out_channels, o.in_channels / o.groups, o.kernel_size};
    weight = this->register_parameter("weight", init::default_weight<T>(ws, gen));
    if (o.bias) bias = this->register_parameter("bias", init::default_bias<T>(o.out_channels, init::fan_in(ws), gen));
  }
  std::string type_name() const override { return "Conv1d"; }
  Variable<T> forward(const Variable<T>& x) override {
    return conv1d(x, weight, bias, options_.stride, options_.padding, options_.dilation, options_.groups);
  }
  std::shared_ptr<Module<T>> clone() const override { return detail::clone_by_options<Conv1d, T>(*this); }
  const Conv1dLayerOptions& options() const { return options_; }

  Variable<T> weight, bias;

 private:
  Conv1dLayerOptions options_;
};

struct ConvTranspose1dLayerOptions {
  int64_t in_channels = 0, out_channels = 0, kernel_size = 1;
  int64_t stride = 1, padding = 0, output_padding = 0, groups = 1, dilation = 1;
  bool bias = true;
};

template <class T>
class ConvTranspose1d : public UnaryModule<T> {
 public:
  ConvTranspose1d(const ConvTranspose1dLayerOptions& o, Generator& gen) : options_(o) {
    FOREDIFF_CHECK(o.in_channels > 0 && o.out_channels > 0 && o.kernel_size > 0 && o.groups > 0 &&
                       o.in_channels % o.groups == 0 && o.out_channels % o.groups == 0,
                   "ConvTranspose1d: invalid options in ", o.in_channels, ", out ", o.out_channels, ", kernel ",
                   o.kernel_size, ", groups ", o.groups);
    const Shape ws{o.in_channels, o.out_channels / o.groups, o.kernel_size};
    weight = this->register_parameter("weight", init::default_weight<T>(ws, gen));
    if (o.bias) bias = this->register_parameter("bias", init::default_bias<T>(o.out_channels, init::fan_in(ws), gen));
  }
  std::string type_name() const override { return "ConvTranspose1d"; }
  Variable<T> forward(const Variable<T>& x) override {
    return conv_transpose1d(x, weight, bias, options_.stride, options_.padding, options_.output_padding,
                            options_.groups, options_.dilation);
  }
  std::shared_ptr<Module<T>> clone() const override { return detail::clone_by_options<ConvTranspose1d, T>(*this); }
  const ConvTranspose1dLayerOptions& options() const { return options_; }

  Variable<T> weight, bias;

 private:
  ConvTranspose1dLayerOptions options_;
};

struct GroupNormOptions {
  int64_t num_groups = 1, num_channels = 0;
  double eps = 1e-5;
  bool affine = true;
};

template <class T>
class GroupNorm : public UnaryModule<T> {
 public:
  GroupNorm(const GroupNormOptions& o, Generator& = default_generator()) : options_(o) {
    FOREDIFF_CHECK(o.num_groups > 0 && o.num_channels > 0 && o.num_channels % o.num_groups == 0,
                   "GroupNorm: ", o.num_channels, " channels do not split into ", o.num_groups, " groups");
    if (o.affine) {
      weight = this->register_parameter("weight", Tensor<T>::ones({o.num_channels}));
      bias = this->register_parameter("bias", Tensor<T>::zeros({o.num_channels}));
    }
  }
  GroupNorm(int64_t groups, int64_t channels) : GroupNorm(GroupNormOptions{groups, channels}) {}
  std::string type_name() const override { return "GroupNorm"; }
  Variable<T> forward(const Variable<T>& x) override {
    return group_norm(x, options_.num_groups, weight, bias, static_cast<T>(options_.eps));
  }
  std::shared_ptr<Module<T>> clone() const override { return detail::clone_by_options<GroupNorm, T>(*this); }
  const GroupNormOptions& options() const { return options_; }

  Variable<T> weight, bias;

 private:
  static Generator& default_generator() {
    thread_local Generator g(0);
    return g;
  }
  GroupNormOptions options_;
};

struct LayerNormOptions {
  Shape normalized_shape;
  double eps = 1e-5;
  bool elementwise_affine = true;
};

template <class T>
class LayerNorm : public UnaryModule<T> {
 public:
  LayerNorm(const LayerNormOptions& o, Generator& = default_generator()) : options_(o) {
    FOREDIFF_CHECK(!o.normalized_shape.empty() && shape_numel(o.normalized_shape) > 0,
                   "LayerNorm: normalized_shape ", to_string(o.normalized_shape), " must be non-empty");
    if (o.elementwise_affine) {
      weight = this->register_parameter("weight", Tensor<T>::ones(o.normalized_shape));
      bias = this->register_parameter("bias", Tensor<T>::zeros(o.normalized_shape));
    }
  }
  explicit LayerNorm(int64_t features) : LayerNorm(LayerNormOptions{{features}}) {}
  std::string type_name() const override { return "LayerNorm"; }
  Variable<T> forward(const Variable<T>& x) override {
    return layer_norm(x, options_.normalized_shape, weight, bias, static_cast<T>(options_.eps));
  }
  std::shared_ptr<Module<T>> clone() const override { return detail::clone_by_options<LayerNorm, T>(*this); }
  const LayerNormOptions& options() const { return options_; }

  Variable<T> weight, bias;

 private:
  static Generator& default_generator() {
    thread_local Generator g(0);
    return g;
  }
  LayerNormOptions options_;
};

// Parameter-free layers: they still occupy an index in a Sequential, as in PyTorch.
#define FOREDIFF_ACTIVATION_MODULE(Name, fn)                                          \
  template <class T>                                                                  \
  class Name : public UnaryModule<T> {                                                \
   public:                                                                            \
    std::string type_name() const override { return #Name; }                          \
    Variable<T> forward(const Variable<T>& x) override { return fn(x); }              \
    std::shared_ptr<Module<T>> clone() const override {                              \
      auto copy = std::make_shared<Name>();                                           \
      copy->train(this->is_training());                                               \
      return copy;                                                                    \
    }                                                                                 \
  };
FOREDIFF_ACTIVATION_MODULE(Mish, mish)
FOREDIFF_ACTIVATION_MODULE(ReLU, relu)
FOREDIFF_ACTIVATION_MODULE(SiLU, silu)
#undef FOREDIFF_ACTIVATION_MODULE

template <class T>
class Identity : public UnaryModule<T> {
 public:
  std::string type_name() const override { return "Identity"; }
  Variable<T> forward(const Variable<T>& x) override { return x; }
  std::shared_ptr<Module<T>> clone() const override {
    auto copy = std::make_shared<Identity>();
    copy->train(this->is_training());
    return copy;
  }
};

}  // namespace forediff
