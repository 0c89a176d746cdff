// DP3's observation encoder (DP3Encoder): a PointNet over the point cloud (xyz, or xyz+rgb) and an
// MLP over the robot state, concatenated into one frame feature. Names follow DP3's state dict:
// extractor.mlp.*, extractor.final_projection.*, state_mlp.* (DP3's model/vision/pointnet_extractor.py).
#pragma once

#include <memory>
#include <string>
#include <vector>

#include "forediff/nn/containers.hpp"
#include "forediff/nn/layers.hpp"

namespace forediff {

struct Dp3EncoderOptions {
  int64_t state_dim = 9;
  bool use_pc_color = false;             // 6 input channels (xyz + rgb) instead of 3
  int64_t encoder_output_dim = 64;       // point feature size
  std::vector<int64_t> state_mlp_size{64, 64};
  int64_t point_channels() const { return use_pc_color ? 6 : 3; }
  int64_t feature_dim() const { return encoder_output_dim + state_mlp_size.back(); }
};

// PointNet: per-point Linear/LayerNorm/ReLU blocks 64, 128, 256 (the coloured variant adds a plain
// Linear(256, 512)), max over points, then Linear + LayerNorm to the output size.
template <class T>
class PointNetEncoder : public UnaryModule<T> {
 public:
  PointNetEncoder(int64_t in_channels, int64_t out_channels, bool colour_variant, Generator& gen)
      : in_(in_channels), out_(out_channels), colour_(colour_variant) {
    mlp = this->register_module("mlp", std::make_shared<Sequential<T>>());
    int64_t width = in_channels;
    for (int64_t w : {64, 128, 256}) {
      mlp->push_back(std::make_shared<Linear<T>>(width, w, gen));
      mlp->push_back(std::make_shared<LayerNorm<T>>(w));
      mlp->push_back(std::make_shared<ReLU<T>>());
      width = w;
    }
    if (colour_variant) {
      mlp->push_back(std::make_shared<Linear<T>>(256, 512, gen));
      width = 512;
    }
    final_projection = this->register_module("final_projection", std::make_shared<Sequential<T>>());
    final_projection->push_back(std::make_shared<Linear<T>>(width, out_channels, gen));
    final_projection->push_back(std::make_shared<LayerNorm<T>>(out_channels));
  }
  std::string type_name() const override { return "PointNetEncoder"; }
  // points [B, N, C] -> [B, out].
  Variable<T> forward(const Variable<T>& points) override {
    FOREDIFF_CHECK(points.dim() == 3 && points.size(2) == in_ && points.size(1) > 0, "PointNetEncoder: points ",
                   to_string(points.shape()), " must be [B, N > 0, ", in_, "]");
    Variable<T> h = mlp->forward(points);
    h = max(h, 1).values;
    return final_projection->forward(h);
  }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<PointNetEncoder>(in_, out_, colour_, unused);
    c->copy_state_from(*this);
    return c;
  }
  std::shared_ptr<Sequential<T>> mlp, final_projection;

 private:
  int64_t in_, out_;
  bool colour_;
};

template <class T>
class Dp3Encoder : public Module<T> {
 public:
  Dp3Encoder(const Dp3EncoderOptions& o, Generator& gen) : options_(o) {
    FOREDIFF_CHECK(o.state_dim > 0 && o.encoder_output_dim > 0 && !o.state_mlp_size.empty(),
                   "Dp3Encoder: state_dim, encoder_output_dim and state_mlp_size must be positive / non-empty");
    extractor = this->register_module(
        "extractor", std::make_shared<PointNetEncoder<T>>(o.point_channels(), o.encoder_output_dim, o.use_pc_color, gen));
    // DP3's create_mlp: Linear/ReLU through state_mlp_size[:-1], then a final Linear (no activation).
    state_mlp = this->register_module("state_mlp", std::make_shared<Sequential<T>>());
    int64_t width = o.state_dim;
    for (size_t i = 0; i + 1 < o.state_mlp_size.size(); ++i) {
      state_mlp->push_back(std::make_shared<Linear<T>>(width, o.state_mlp_size[i], gen));
      state_mlp->push_back(std::make_shared<ReLU<T>>());
      width = o.state_mlp_size[i];
    }
    state_mlp->push_back(std::make_shared<Linear<T>>(width, o.state_mlp_size.back(), gen));
  }
  std::string type_name() const override { return "Dp3Encoder"; }
  const Dp3EncoderOptions& options() const { return options_; }
  int64_t feature_dim() const { return options_.feature_dim(); }

  // points [B, N, C >= point_channels] (normalised; extra channels beyond xyz(rgb) are dropped),
  // state [B, state_dim] -> frame feature [B, encoder_output_dim + state feature].
  Variable<T> forward(const Variable<T>& points, const Variable<T>& state) {
    FOREDIFF_CHECK(points.dim() == 3 && points.size(2) >= options_.point_channels(), "Dp3Encoder: point_cloud ",
                   to_string(points.shape()), " must be [B, N, >= ", options_.point_channels(), "]");
    FOREDIFF_CHECK(state.dim() == 2 && state.size(0) == points.size(0) && state.size(1) == options_.state_dim,
                   "Dp3Encoder: agent_pos ", to_string(state.shape()), " must be [", points.size(0), ", ",
                   options_.state_dim, "]");
    Variable<T> pts = points.size(2) == options_.point_channels() ? points : narrow(points, 2, 0, options_.point_channels());
    Variable<T> pn = extractor->forward(pts);
    Variable<T> st = state_mlp->forward(state);
    return concat(std::vector<Variable<T>>{pn, st}, 1);
  }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<Dp3Encoder>(options_, unused);
    c->copy_state_from(*this);
    return c;
  }

  std::shared_ptr<PointNetEncoder<T>> extractor;
  std::shared_ptr<Sequential<T>> state_mlp;

 private:
  Dp3EncoderOptions options_;
};

}  // namespace forediff
