// ForeDiffusion's future-view (foresight) predictor and the U-Net that carries it. The predictor maps
// the global condition G (n_obs_steps frame features) to G_hat, a predicted frame feature of the
// observation right after the last observed one. Sizes generalise the release's hard-coded
// 256 -> 512 -> 256 -> 128 as G -> 2G -> G -> frame feature; keys model.feature_predictor.model.{0,2,4}.
#pragma once

#include <memory>
#include <string>

#include "forediff/models/unet1d.hpp"

namespace forediff {

template <class T>
class FeaturePredictor : public UnaryModule<T> {
 public:
  FeaturePredictor(int64_t global_cond_dim, int64_t frame_feature_dim, Generator& gen)
      : in_(global_cond_dim), out_(frame_feature_dim) {
    model = this->register_module("model", std::make_shared<Sequential<T>>());
    model->push_back(std::make_shared<Linear<T>>(in_, 2 * in_, gen));
    model->push_back(std::make_shared<ReLU<T>>());
    model->push_back(std::make_shared<Linear<T>>(2 * in_, in_, gen));
    model->push_back(std::make_shared<ReLU<T>>());
    model->push_back(std::make_shared<Linear<T>>(in_, out_, gen));
  }
  std::string type_name() const override { return "FeaturePredictor"; }
  // G [B, global_cond_dim] -> G_hat [B, frame_feature_dim].
  Variable<T> forward(const Variable<T>& global_cond) override { return model->forward(global_cond); }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<FeaturePredictor>(in_, out_, unused);
    c->copy_state_from(*this);
    return c;
  }
  std::shared_ptr<Sequential<T>> model;

 private:
  int64_t in_, out_;
};

// The ForeDiffusion U-Net: a ConditionalUnet1D whose blocks may take G_hat as extra condition, with
// the predictor registered as its child `feature_predictor` (as in the released code's state dict).
template <class T>
class ForesightUnet1D : public ConditionalUnet1D<T> {
 public:
  ForesightUnet1D(const UnetOptions& o, int64_t frame_feature_dim, Generator& gen)
      : ConditionalUnet1D<T>(o, gen), frame_feature_dim_(frame_feature_dim) {
    feature_predictor = this->register_module(
        "feature_predictor", std::make_shared<FeaturePredictor<T>>(o.global_cond_dim, frame_feature_dim, gen));
  }
  std::string type_name() const override { return "ForesightUnet1D"; }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<ForesightUnet1D>(this->options(), frame_feature_dim_, unused);
    c->copy_state_from(*this);
    return c;
  }
  std::shared_ptr<FeaturePredictor<T>> feature_predictor;

 private:
  int64_t frame_feature_dim_;
};

}  // namespace forediff
