// First-order optimisers with torch.optim's exact update rules (single-tensor path of PyTorch 1.13):
// AdamW (decoupled weight decay, bias correction) and SGD (momentum, dampening, Nesterov), plus
// clip_grad_norm_. Parameters are held by name so that optimiser state saves and loads by name.
#pragma once

#include <cmath>
#include <map>
#include <string>
#include <utility>
#include <vector>

#include "forediff/autograd/variable.hpp"
#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"

namespace forediff {

template <class T>
using NamedParameters = std::vector<std::pair<std::string, Variable<T>>>;

// Optimiser state for resuming: tensors by "<param>.<slot>" name and integer counters by name.
template <class T>
struct OptimizerState {
  std::map<std::string, Tensor<T>> tensors;
  std::map<std::string, int64_t> counters;
};

namespace detail {
template <class T>
void check_param_grad(const std::string& name, const Variable<T>& p, const char* op) {
  FOREDIFF_CHECK(p.grad().shape() == p.value().shape(), op, ": parameter '", name, "' has shape ",
                 to_string(p.value().shape()), " but its gradient has shape ", to_string(p.grad().shape()));
  FOREDIFF_CHECK(p.value().is_contiguous(), op, ": parameter '", name, "' must be contiguous");
}
template <class T>
Tensor<T> contiguous_grad(const Variable<T>& p) {
  return p.grad().is_contiguous() ? p.grad() : p.grad().contiguous();
}
template <class T>
const Tensor<T>& state_tensor(const OptimizerState<T>& s, const std::string& key, const Shape& shape,
                              const char* op) {
  auto it = s.tensors.find(key);
  FOREDIFF_CHECK(it != s.tensors.end(), op, ": state has no tensor '", key, "'");
  FOREDIFF_CHECK(it->second.shape() == shape, op, ": state tensor '", key, "' has shape ",
                 to_string(it->second.shape()), ", the parameter needs ", to_string(shape));
  return it->second;
}
}  // namespace detail

struct AdamWOptions {
  double lr = 1e-4;  // DP3's defaults (the optimizer of DP3's config/dp3.yaml)
  double beta1 = 0.95, beta2 = 0.999;
  double eps = 1e-8;
  double weight_decay = 1e-6;
};

// torch.optim.AdamW, per parameter with a gradient (parameters whose grad is undefined are skipped and
// keep their step count, as in torch):
//   p *= 1 - lr*wd;  m = b1*m + (1-b1)*g;  v = b2*v + (1-b2)*g*g;
//   p += -(lr / (1 - b1^t)) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
// Scalars are formed in double and applied in T, as torch applies Python floats to float tensors.
template <class T>
class AdamW {
 public:
  AdamW(NamedParameters<T> params, AdamWOptions opt = {}) : params_(std::move(params)), opt_(opt) {
    FOREDIFF_CHECK(opt.lr >= 0 && opt.eps >= 0 && opt.weight_decay >= 0, "AdamW: lr ", opt.lr, ", eps ", opt.eps,
                   " and weight_decay ", opt.weight_decay, " must be >= 0");
    FOREDIFF_CHECK(opt.beta1 >= 0 && opt.beta1 < 1 && opt.beta2 >= 0 && opt.beta2 < 1, "AdamW: betas (",
                   opt.beta1, ", ", opt.beta2, ") must be in [0, 1)");
    for (const auto& [n, p] : params_) {
      slots_.push_back({Tensor<T>(p.value().shape()), Tensor<T>(p.value().shape()), 0});
    }
  }

  double lr() const { return opt_.lr; }
  void set_lr(double lr) { opt_.lr = lr; }
  const AdamWOptions& options() const { return opt_; }
  const NamedParameters<T>& parameters() const { return params_; }

  void zero_grad() {
    for (auto& [n, p] : params_) p.zero_grad();
  }

  void step() {
    const double lr = opt_.lr, b1 = opt_.beta1, b2 = opt_.beta2;
    for (size_t i = 0; i < params_.size(); ++i) {
      Variable<T>& p = params_[i].second;
      if (!p.grad().defined()) continue;
      detail::check_param_grad(params_[i].first, p, "AdamW::step");
      Slot& s = slots_[i];
      s.step += 1;
      const double bc1 = 1.0 - std::pow(b1, static_cast<double>(s.step));
      const double bc2 = 1.0 - std::pow(b2, static_cast<double>(s.step));
      const T decay = static_cast<T>(1.0 - lr * opt_.weight_decay);
      const T tb1 = static_cast<T>(b1), tb1c = static_cast<T>(1.0 - b1);
      const T tb2 = static_cast<T>(b2), tb2c = static_cast<T>(1.0 - b2);
      const T step_size = static_cast<T>(-(lr / bc1));
      const T bc2_sqrt = static_cast<T>(std::sqrt(bc2));
      const T eps = static_cast<T>(opt_.eps);
      const Tensor<T> g = detail::contiguous_grad(p);
      const T* gp = g.data();
      T* w = p.value().data();
      T* m = s.exp_avg.data();
      T* v = s.exp_avg_sq.data();
      const int64_t n = p.value().numel();
      for (int64_t k = 0; k < n; ++k) {
        w[k] = w[k] * decay;
        m[k] = m[k] * tb1 + gp[k] * tb1c;
        v[k] = v[k] * tb2 + (gp[k] * gp[k]) * tb2c;
        const T denom = std::sqrt(v[k]) / bc2_sqrt + eps;
        w[k] = w[k] + step_size * (m[k] / denom);
      }
    }
  }

  // Slots "<param>.exp_avg", "<param>.exp_avg_sq" (copies) and counters "<param>.step".
  OptimizerState<T> state() const {
    OptimizerState<T> out;
    for (size_t i = 0; i < params_.size(); ++i) {
      const std::string& n = params_[i].first;
      out.tensors[n + ".exp_avg"] = slots_[i].exp_avg.clone();
      out.tensors[n + ".exp_avg_sq"] = slots_[i].exp_avg_sq.clone();
      out.counters[n + ".step"] = slots_[i].step;
    }
    return out;
  }
  void load_state(const OptimizerState<T>& st) {
    for (size_t i = 0; i < params_.size(); ++i) {
      const std::string& n = params_[i].first;
      const Shape& shape = params_[i].second.value().shape();
      slots_[i].exp_avg = detail::state_tensor(st, n + ".exp_avg", shape, "AdamW::load_state").contiguous().clone();
      slots_[i].exp_avg_sq =
          detail::state_tensor(st, n + ".exp_avg_sq", shape, "AdamW::load_state").contiguous().clone();
      auto it = st.counters.find(n + ".step");
      FOREDIFF_CHECK(it != st.counters.end() && it->second >= 0, "AdamW::load_state: state has no valid counter '",
                     n, ".step'");
      slots_[i].step = it->second;
    }
  }

 private:
  struct Slot {
    Tensor<T> exp_avg, exp_avg_sq;
    int64_t step;
  };
  NamedParameters<T> params_;
  AdamWOptions opt_;
  std::vector<Slot> slots_;
};

struct SGDOptions {
  double lr = 1e-3;
  double momentum = 0;
  double dampening = 0;
  double weight_decay = 0;
  bool nesterov = false;
};

// torch.optim.SGD: d = g + wd*p; with momentum, buf = d on the first step, else
// buf = momentum*buf + (1-dampening)*d; d = nesterov ? d + momentum*buf : buf; p += -lr*d.
template <class T>
class SGD {
 public:
  SGD(NamedParameters<T> params, SGDOptions opt = {}) : params_(std::move(params)), opt_(opt) {
    FOREDIFF_CHECK(opt.lr >= 0 && opt.momentum >= 0 && opt.weight_decay >= 0, "SGD: lr ", opt.lr, ", momentum ",
                   opt.momentum, " and weight_decay ", opt.weight_decay, " must be >= 0");
    FOREDIFF_CHECK(!opt.nesterov || (opt.momentum > 0 && opt.dampening == 0),
                   "SGD: nesterov needs momentum > 0 and dampening 0");
    buffers_.resize(params_.size());
  }

  double lr() const { return opt_.lr; }
  void set_lr(double lr) { opt_.lr = lr; }
  void zero_grad() {
    for (auto& [n, p] : params_) p.zero_grad();
  }

  void step() {
    const T wd = static_cast<T>(opt_.weight_decay), mom = static_cast<T>(opt_.momentum);
    const T damp = static_cast<T>(1.0 - opt_.dampening), neg_lr = static_cast<T>(-opt_.lr);
    for (size_t i = 0; i < params_.size(); ++i) {
      Variable<T>& p = params_[i].second;
      if (!p.grad().defined()) continue;
      detail::check_param_grad(params_[i].first, p, "SGD::step");
      const Tensor<T> g = detail::contiguous_grad(p);
      const int64_t n = p.value().numel();
      T* w = p.value().data();
      const T* gp = g.data();
      const bool first = !buffers_[i].defined();
      if (opt_.momentum != 0 && first) buffers_[i] = Tensor<T>(p.value().shape());
      T* buf = opt_.momentum != 0 ? buffers_[i].data() : nullptr;
      for (int64_t k = 0; k < n; ++k) {
        T d = opt_.weight_decay != 0 ? gp[k] + wd * w[k] : gp[k];
        if (buf) {
          buf[k] = first ? d : buf[k] * mom + d * damp;
          d = opt_.nesterov ? d + buf[k] * mom : buf[k];
        }
        w[k] = w[k] + d * neg_lr;
      }
    }
  }

  // Slots "<param>.momentum_buffer" for parameters that have one.
  OptimizerState<T> state() const {
    OptimizerState<T> out;
    for (size_t i = 0; i < params_.size(); ++i)
      if (buffers_[i].defined()) out.tensors[params_[i].first + ".momentum_buffer"] = buffers_[i].clone();
    return out;
  }
  void load_state(const OptimizerState<T>& st) {
    for (size_t i = 0; i < params_.size(); ++i) {
      const std::string key = params_[i].first + ".momentum_buffer";
      if (st.tensors.count(key) == 0) {
        buffers_[i] = Tensor<T>();
        continue;
      }
      buffers_[i] = detail::state_tensor(st, key, params_[i].second.value().shape(), "SGD::load_state")
                        .contiguous()
                        .clone();
    }
  }

 private:
  NamedParameters<T> params_;
  SGDOptions opt_;
  std::vector<Tensor<T>> buffers_;
};

// The name of the first parameter whose gradient holds a NaN or an infinity ("" if none). Parameters
// without a gradient are skipped.
template <class T>
std::string first_nonfinite_gradient(const NamedParameters<T>& params) {
  for (const auto& [n, p] : params) {
    if (!p.grad().defined()) continue;
    const Tensor<T> g = detail::contiguous_grad(p);
    for (int64_t k = 0; k < g.numel(); ++k)
      if (!std::isfinite(static_cast<double>(g.data()[k]))) return n;
  }
  return "";
}

// torch.nn.utils.clip_grad_norm_ (norm 2): total = ||(||g_1||, ..., ||g_n||)||, accumulated in double;
// when max_norm / (total + 1e-6) < 1 every gradient is scaled by it. Returns the total norm (before
// clipping). Parameters without a gradient are ignored.
template <class T>
double clip_grad_norm_(NamedParameters<T>& params, double max_norm) {
  FOREDIFF_CHECK(max_norm > 0, "clip_grad_norm_: max_norm ", max_norm, " must be > 0");
  double total_sq = 0;
  for (auto& [n, p] : params) {
    if (!p.grad().defined()) continue;
    const Tensor<T> g = detail::contiguous_grad(p);
    double s = 0;
    for (int64_t k = 0; k < g.numel(); ++k) s += static_cast<double>(g.data()[k]) * static_cast<double>(g.data()[k]);
    // torch forms each per-tensor norm in T before the norm of norms.
    const double norm_t = static_cast<double>(static_cast<T>(std::sqrt(s)));
    total_sq += norm_t * norm_t;
  }
  const double total = static_cast<double>(static_cast<T>(std::sqrt(total_sq)));
  const double coef = max_norm / (total + 1e-6);
  if (coef < 1.0) {
    const T c = static_cast<T>(coef);
    for (auto& [n, p] : params) {
      if (!p.grad().defined()) continue;
      if (!p.grad().is_contiguous()) p.grad() = p.grad().contiguous();
      T* g = p.grad().data();
      for (int64_t k = 0; k < p.grad().numel(); ++k) g[k] = g[k] * c;
    }
  }
  return total;
}

}  // namespace forediff
