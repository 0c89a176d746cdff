// EMA of a module's weights with the decay schedule of DP3's EMAModel (diffusion_policy/model/diffusion/
// ema_model.py): decay(k) = 0 for step <= 0, else clamp(1 - (1 + step/inv_gamma)^-power, min, max) with
// step = max(0, k - update_after_step - 1), k = the number of EMA updates done before this one.
#pragma once

#include <algorithm>
#include <cmath>
#include <memory>
#include <string>

#include "forediff/core/error.hpp"
#include "forediff/nn/module.hpp"
#include "forediff/optim/optimizer.hpp"

namespace forediff {

struct EmaOptions {
  int64_t update_after_step = 0;
  double inv_gamma = 1.0;
  double power = 0.75;  // DP3's yaml (the class default is 2/3)
  double min_value = 0.0;
  double max_value = 0.9999;
};

inline double ema_decay(const EmaOptions& o, int64_t optimization_step) {
  const int64_t step = std::max<int64_t>(0, optimization_step - o.update_after_step - 1);
  if (step <= 0) return 0.0;
  const double value = 1.0 - std::pow(1.0 + static_cast<double>(step) / o.inv_gamma, -o.power);
  return std::max(o.min_value, std::min(value, o.max_value));
}

// average = average * decay + param * (1 - decay) for every parameter of two modules of the same structure
// (decay and 1 - decay rounded to T), then every buffer copied from `model`.
template <class T>
void ema_update(Module<T>& average, const Module<T>& model, double decay, const char* op) {
  const T d = static_cast<T>(decay), one_minus = static_cast<T>(1.0 - decay);
  const auto src = model.named_parameters();
  auto dst = average.named_parameters();
  FOREDIFF_CHECK(src.size() == dst.size(), op, ": the model has ", src.size(), " parameters, the average ", dst.size());
  for (size_t i = 0; i < src.size(); ++i) {
    FOREDIFF_CHECK(src[i].first == dst[i].first && src[i].second.shape() == dst[i].second.shape(), op,
                   ": parameter '", src[i].first, "' ", to_string(src[i].second.shape()), " does not match '",
                   dst[i].first, "' ", to_string(dst[i].second.shape()));
    const Tensor<T> p = src[i].second.value().contiguous();
    Tensor<T>& e = dst[i].second.value();
    if (!e.is_contiguous()) e = e.contiguous();
    T* ep = e.data();
    const T* pp = p.data();
    for (int64_t k = 0; k < e.numel(); ++k) ep[k] = ep[k] * d + pp[k] * one_minus;
  }
  auto src_buf = const_cast<Module<T>&>(model).named_buffers();
  auto dst_buf = average.named_buffers();
  FOREDIFF_CHECK(src_buf.size() == dst_buf.size(), op, ": buffer counts differ");
  for (size_t i = 0; i < src_buf.size(); ++i) dst_buf[i].second->copy_(*src_buf[i].second);
}

// Holds the averaged copy (Module::clone() of the model at construction). step(model):
//   ema = ema*decay + param*(1-decay) for every parameter (decay and 1-decay rounded to T), then
//   every buffer copied from the model (DP3 copies non-trainable tensors instead of averaging them),
//   then optimization_step += 1.
template <class T, class M>
class EmaModel {
 public:
  EmaModel(const M& model, EmaOptions opt = {}) : opt_(opt) {
    averaged_ = std::dynamic_pointer_cast<M>(model.clone());
    FOREDIFF_CHECK(averaged_ != nullptr, "EmaModel: clone() of ", model.type_name(), " returned another type");
    FOREDIFF_CHECK(opt.inv_gamma > 0, "EmaModel: inv_gamma ", opt.inv_gamma, " must be > 0");
    FOREDIFF_CHECK(opt.min_value <= opt.max_value, "EmaModel: min_value ", opt.min_value, " > max_value ",
                   opt.max_value);
  }

  M& averaged() { return *averaged_; }
  const M& averaged() const { return *averaged_; }
  std::shared_ptr<M> averaged_ptr() const { return averaged_; }
  int64_t optimization_step() const { return optimization_step_; }
  double decay() const { return decay_; }  // the decay of the latest step
  const EmaOptions& options() const { return opt_; }

  void step(const M& model) {
    decay_ = ema_decay(opt_, optimization_step_);
    ema_update<T>(*averaged_, model, decay_, "EmaModel::step");
    ++optimization_step_;
  }

  // The averaged weights by their parameter names (copies) and the counter "optimization_step".
  OptimizerState<T> state() const {
    OptimizerState<T> out;
    for (const auto& [n, t] : averaged_->state_dict()) out.tensors[n] = t.clone();
    out.counters["optimization_step"] = optimization_step_;
    return out;
  }
  void load_state(const OptimizerState<T>& st) {
    for (auto& [n, p] : averaged_->named_parameters()) {
      Variable<T> v = p;
      v.value() = detail::state_tensor(st, n, v.value().shape(), "EmaModel::load_state").contiguous().clone();
    }
    for (auto& [n, b] : averaged_->named_buffers()) b->copy_(detail::state_tensor(st, n, b->shape(), "EmaModel::load_state"));
    auto it = st.counters.find("optimization_step");
    FOREDIFF_CHECK(it != st.counters.end() && it->second >= 0,
                   "EmaModel::load_state: state has no valid counter 'optimization_step'");
    optimization_step_ = it->second;
  }

 private:
  std::shared_ptr<M> averaged_;
  EmaOptions opt_;
  int64_t optimization_step_ = 0;
  double decay_ = 0;
};

}  // namespace forediff
