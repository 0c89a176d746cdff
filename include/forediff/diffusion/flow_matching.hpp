// Consistency flow matching as FlowPolicy trains and samples it (zql-kk/FlowPolicy at ff3b3fe,
// flow_policy_3d/policy/flowpolicy.py: compute_loss and predict_action).
//
// Time runs from t = 0 (noise a0) to t = 1 (data a1) along the straight line x_t = t a1 + (1 - t) a0, and
// the network F(x, time_scale * t) predicts the velocity. Training draws t ~ U[eps, 1), r = min(t + delta,
// 1), and compares the Euler jumps of x_t and x_r to the end of t's segment of [0, 1]:
//   f_t = x_t + (s - t) F(x_t, .),   f_r = x_r + (s - r) F(x_r, .) if r < boundary, else x_s,
//   L   = mean_b [ mean (f_t - f_r)^2 + alpha mean m (F(x_t, .) - F(x_r, .))^2 ],
//   m   = [t < boundary] [s - t > 1.01 delta]  (no velocity term near a segment end).
// The released code differentiates both branches; stop_gradient (the reference Consistency_FM loss) holds
// the x_r branch constant. Sampling is num_inference_steps Euler steps z += F(z, time_scale t_i) / N at
// t_i = i / N (1 - eps) + eps, with no clamp.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/autograd/functions.hpp"
#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/diffusion/reverse_step.hpp"
#include "forediff/io/json.hpp"

namespace forediff {

// The `flow` object of a policy config (FlowPolicy's hard-coded Conditional_ConsistencyFM defaults).
struct FlowMatchingConfig {
  double eps = 1e-2;           // the smallest t drawn, and the first sampling time
  int64_t num_segments = 2;    // [0, 1] cut into this many equal segments
  double boundary = 1.0;       // r at or past it jumps to the segment end's data point
  double delta = 1e-2;         // r = t + delta
  double alpha = 1e-5;         // weight of the velocity term
  double time_scale = 99.0;    // the network's time input is time_scale * t
  bool stop_gradient = false;  // hold F(x_r) constant (the released code does not)
  // Hidden width of the released U-Net's var_est MLP, which is built and saved but never called; 0 omits
  // it. It only makes the released checkpoints load strictly.
  int64_t var_est_hidden_dim = 0;

  void validate() const {
    FOREDIFF_CHECK(std::isfinite(eps) && eps >= 0 && eps < 1, "config.flow.eps: must lie in [0, 1), got ", eps);
    FOREDIFF_CHECK(num_segments >= 1, "config.flow.num_segments: must be >= 1, got ", num_segments);
    FOREDIFF_CHECK(std::isfinite(boundary) && boundary >= 0 && boundary <= 1,
                   "config.flow.boundary: must lie in [0, 1], got ", boundary);
    FOREDIFF_CHECK(std::isfinite(delta) && delta > 0 && delta < 1, "config.flow.delta: must lie in (0, 1), got ", delta);
    FOREDIFF_CHECK(std::isfinite(alpha) && alpha >= 0, "config.flow.alpha: must be >= 0, got ", alpha);
    FOREDIFF_CHECK(std::isfinite(time_scale) && time_scale > 0, "config.flow.time_scale: must be positive, got ",
                   time_scale);
    FOREDIFF_CHECK(var_est_hidden_dim >= 0, "config.flow.var_est_hidden_dim: must be >= 0, got ", var_est_hidden_dim);
  }

  nlohmann::json to_json() const {
    return {{"eps", eps},
            {"num_segments", num_segments},
            {"boundary", boundary},
            {"delta", delta},
            {"alpha", alpha},
            {"time_scale", time_scale},
            {"stop_gradient", stop_gradient},
            {"var_est_hidden_dim", var_est_hidden_dim}};
  }

  // Reads the keys present over `base` (strict: unknown keys and wrong types are named errors).
  static FlowMatchingConfig from_json(const nlohmann::json& j, FlowMatchingConfig base) {
    const std::string ctx = "config.flow";
    FOREDIFF_CHECK(j.is_object(), ctx, ": expected a JSON object, got ", j.type_name());
    for (auto it = j.begin(); it != j.end(); ++it) {
      const std::string& k = it.key();
      const nlohmann::json& v = it.value();
      if (k == "eps") base.eps = detail::json_convert<double>(v, k, ctx);
      else if (k == "num_segments") base.num_segments = detail::json_convert<int64_t>(v, k, ctx);
      else if (k == "boundary") base.boundary = detail::json_convert<double>(v, k, ctx);
      else if (k == "delta") base.delta = detail::json_convert<double>(v, k, ctx);
      else if (k == "alpha") base.alpha = detail::json_convert<double>(v, k, ctx);
      else if (k == "time_scale") base.time_scale = detail::json_convert<double>(v, k, ctx);
      else if (k == "stop_gradient") base.stop_gradient = detail::json_convert<bool>(v, k, ctx);
      else if (k == "var_est_hidden_dim") base.var_est_hidden_dim = detail::json_convert<int64_t>(v, k, ctx);
      else
        fail("config.flow.", k, ": unknown key (known: eps, num_segments, boundary, delta, alpha, time_scale, "
             "stop_gradient, var_est_hidden_dim)");
    }
    return base;
  }

  // The end of t's segment: the first of k / num_segments (k >= 1) at or above t (torch.searchsorted, side
  // "left", clamped to index 1), in T as the loss computes it.
  template <class T>
  T segment_end(T t) const {
    for (int64_t k = 1; k < num_segments; ++k) {
      const T end = static_cast<T>(k) / static_cast<T>(num_segments);
      if (end >= t) return end;
    }
    return T(1);
  }
};

// The Euler sampler as a sampling schedule: a velocity v read as prediction "sample" with coeff_x0 = 1/N
// and coeff_x = 1 is the step x + v / N.
inline SamplingSchedule flow_euler_schedule(const FlowMatchingConfig& c, int64_t steps) {
  FOREDIFF_CHECK(steps >= 1, "flow sampler: needs at least one step, got ", steps);
  SamplingSchedule s;
  s.rule = ReverseStepRule{PredictionType::Sample, false, false};
  const double dt = 1.0 / static_cast<double>(steps);
  for (int64_t i = 0; i < steps; ++i) {
    const double t = static_cast<double>(i) / static_cast<double>(steps) * (1.0 - c.eps) + c.eps;
    s.times.push_back(c.time_scale * t);
    ReverseStepFactors f;
    f.coeff_x0 = static_cast<float>(dt);
    f.coeff_x = 1.0f;
    s.factors.push_back(f);
  }
  return s;
}

template <class T>
struct FlowLossTerms {
  Variable<T> loss;
  T euler_term = 0;     // mean_b mean (f_t - f_r)^2
  T velocity_term = 0;  // mean_b mean m (v_t - v_r)^2, before alpha
};

// The loss for data a1 and noise a0 ([B, H, D], normalised) at times t [B] in [0, 1]. `velocity(x, time,
// with_grad)` evaluates the network on a constant input x at network times `time` [B]; with_grad false
// asks for a value outside the graph (the stop_gradient branch).
template <class T, class Velocity>
FlowLossTerms<T> consistency_flow_loss(const FlowMatchingConfig& c, const Tensor<T>& data, const Tensor<T>& noise,
                                       const std::vector<double>& times, Velocity&& velocity) {
  detail::check_same_shape(noise, "noise", data, "data", "consistency_flow_loss");
  FOREDIFF_CHECK(data.dim() == 3, "consistency_flow_loss: data must be [B, horizon, dim], got ", to_string(data.shape()));
  const int64_t batch = data.size(0), per = data.size(1) * data.size(2);
  FOREDIFF_CHECK(static_cast<int64_t>(times.size()) == batch, "consistency_flow_loss: ", times.size(),
                 " times for a batch of ", batch);
  const Tensor<T> a1 = data.contiguous(), a0 = noise.contiguous();
  const Shape shape = a1.shape();
  Tensor<T> xt(shape), xr(shape), xs(shape), to_end_t(shape), to_end_r(shape), r_before(shape), mask(shape);
  Tensor<T> time_t({batch}), time_r({batch});
  const T one(1), delta = static_cast<T>(c.delta), boundary = static_cast<T>(c.boundary);
  const T near_end = static_cast<T>(1.01 * c.delta), scale = static_cast<T>(c.time_scale);
  for (int64_t b = 0; b < batch; ++b) {
    const T t = static_cast<T>(times[static_cast<size_t>(b)]);
    FOREDIFF_CHECK(std::isfinite(static_cast<double>(t)) && t >= T(0) && t <= one, "consistency_flow_loss: time ", t,
                   " of sample ", b, " must lie in [0, 1]");
    const T r = std::min(t + delta, one);
    const T s = c.segment_end(t);  // r's jump ends at t's segment end too, as released
    time_t.data()[b] = t * scale;
    time_r.data()[b] = r * scale;
    const bool r_jumps = r < boundary;
    const bool velocity_counts = t < boundary && (s - t) > near_end;
    for (int64_t i = b * per; i < (b + 1) * per; ++i) {
      const T d = a1.data()[i], z = a0.data()[i];
      xt.data()[i] = t * d + (one - t) * z;
      xr.data()[i] = r * d + (one - r) * z;
      xs.data()[i] = s * d + (one - s) * z;
      to_end_t.data()[i] = s - t;
      to_end_r.data()[i] = s - r;
      r_before.data()[i] = r_jumps ? one : T(0);
      mask.data()[i] = velocity_counts ? one : T(0);
    }
  }
  const Variable<T> vt = velocity(xt, time_t, true);
  const Variable<T> vr = velocity(xr, time_r, !c.stop_gradient);
  const Variable<T> ft = add(Variable<T>(xt), mul(Variable<T>(to_end_t), vt));
  const Variable<T> fr = where(r_before, add(Variable<T>(xr), mul(Variable<T>(to_end_r), vr)), Variable<T>(xs));
  const Variable<T> df = sub(ft, fr), dv = sub(vt, vr);
  const Variable<T> per_f = mean(mul(df, df), {1, 2});
  const Variable<T> per_v = mean(mul(Variable<T>(mask), mul(dv, dv)), {1, 2});
  FlowLossTerms<T> out;
  out.loss = mean(add(per_f, mul_scalar(per_v, static_cast<T>(c.alpha))));
  out.euler_term = mean(per_f.value()).item();
  out.velocity_term = mean(per_v.value()).item();
  return out;
}

}  // namespace forediff
