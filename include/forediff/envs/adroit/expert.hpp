// The DAPG expert policies of hand_dapg (aravindr93/hand_dapg, dapg/policies/<task>-v0.pickle) as
// forediff modules: mjrl's FCNetwork, two tanh hidden layers and a linear output, with its input and
// output normalisation, read from the policy's safetensors conversion (tensors fc_layers.{0,1,2}.{weight,
// bias}, in_shift, in_scale, out_shift, out_scale, log_std). The deterministic expert is the Gaussian
// mean (mjrl's "evaluation" action): unsquashed, so it can leave [-1, 1].
#pragma once

#include <cmath>
#include <memory>
#include <string>
#include <vector>

#include "forediff/autograd/functions.hpp"
#include "forediff/core/error.hpp"
#include "forediff/core/finite.hpp"
#include "forediff/io/safetensors.hpp"
#include "forediff/nn/containers.hpp"
#include "forediff/nn/layers.hpp"
#include "forediff/nn/safetensors_source.hpp"

namespace forediff {
namespace adroit {

class DapgPolicy : public Module<double> {
 public:
  // Layer sizes come from the file's fc_layers weights; every tensor must be there with a matching
  // shape (load_state_dict's strict check names what is not).
  explicit DapgPolicy(const std::string& path) {
    const SafetensorsFile file = SafetensorsFile::read(path);
    for (int i = 0; i < 3; ++i) {
      const std::string w = "fc_layers." + std::to_string(i) + ".weight";
      FOREDIFF_CHECK(file.contains(w) && file.shape(w).size() == 2, "adroit expert: '", path,
                     "' has no 2-D tensor '", w, "' (expected hand_dapg's FCNetwork as safetensors)");
    }
    const int64_t in = file.shape("fc_layers.0.weight")[1], out = file.shape("fc_layers.2.weight")[0];
    const int64_t h0 = file.shape("fc_layers.0.weight")[0], h1 = file.shape("fc_layers.1.weight")[0];
    Generator unused(0);
    fc_layers_ = register_module("fc_layers", std::make_shared<ModuleList<double, Linear<double>>>());
    fc_layers_->push_back(std::make_shared<Linear<double>>(in, h0, unused));
    fc_layers_->push_back(std::make_shared<Linear<double>>(h0, h1, unused));
    fc_layers_->push_back(std::make_shared<Linear<double>>(h1, out, unused));
    in_shift_ = register_buffer("in_shift", Tensor<double>({in}));
    in_scale_ = register_buffer("in_scale", Tensor<double>({in}));
    out_shift_ = register_buffer("out_shift", Tensor<double>({out}));
    out_scale_ = register_buffer("out_scale", Tensor<double>({out}));
    log_std_ = register_buffer("log_std", Tensor<double>({out}));
    load_state_dict(*this, safetensors_source<double>(file));
    for (const auto& [name, v] : named_parameters())
      check_finite(v.value(), "adroit expert: '" + path + "' " + name);
    for (const auto& [name, b] : named_buffers()) check_finite(*b, "adroit expert: '" + path + "' " + name);
  }
  std::string type_name() const override { return "DapgPolicy"; }
  int64_t obs_dim() const { return in_shift_.numel(); }
  int64_t action_dim() const { return out_shift_.numel(); }

  // mjrl's FCNetwork.forward on one observation: h = (obs - in_shift) / (in_scale + 1e-8), two tanh
  // layers, then a = out * out_scale + out_shift.
  std::vector<double> mean_action(const std::vector<double>& obs) const {
    FOREDIFF_CHECK(int64_t(obs.size()) == obs_dim(), "adroit expert: observation has ", obs.size(),
                   " values, the policy takes ", obs_dim());
    NoGradGuard no_grad;
    Tensor<double> h({1, obs_dim()});
    for (int64_t k = 0; k < obs_dim(); ++k)
      h.data()[k] = (obs[size_t(k)] - in_shift_.data()[k]) / (in_scale_.data()[k] + 1e-8);
    Variable<double> x(h);
    x = tanh((*fc_layers_)[0]->forward(x));
    x = tanh((*fc_layers_)[1]->forward(x));
    x = (*fc_layers_)[2]->forward(x);
    const Tensor<double> y = x.value().contiguous();
    std::vector<double> a(static_cast<size_t>(action_dim()));
    for (int64_t k = 0; k < action_dim(); ++k)
      a[size_t(k)] = y.data()[k] * out_scale_.data()[k] + out_shift_.data()[k];
    return a;
  }

 private:
  std::shared_ptr<ModuleList<double, Linear<double>>> fc_layers_;
  Tensor<double> in_shift_, in_scale_, out_shift_, out_scale_, log_std_;
};

}  // namespace adroit
}  // namespace forediff
