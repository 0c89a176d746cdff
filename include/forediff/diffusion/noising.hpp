// The forward process shared by DDPM and DDIM: add_noise (x_t = sqrt(abar_t) x0 + sqrt(1-abar_t) eps)
// and get_velocity (the v_prediction target), with one training timestep per batch element, plus the
// checks on elementwise step arguments both schedulers use.
#pragma once

#include <cmath>
#include <cstdint>
#include <vector>

#include "forediff/core/tensor.hpp"
#include "forediff/diffusion/schedule.hpp"

namespace forediff {
namespace detail {

inline void check_timestep(const NoiseSchedule& s, int64_t t, const char* op) {
  FOREDIFF_CHECK(t >= 0 && t < s.size(), op, ": timestep ", t,
                 " is outside [0, num_train_timesteps = ", s.size(), ")");
}

template <class T>
void check_same_shape(const Tensor<T>& a, const char* a_name, const Tensor<T>& b, const char* b_name,
                      const char* op) {
  FOREDIFF_CHECK(a.defined() && b.defined(), op, ": ", a_name, " and ", b_name, " must be defined tensors");
  FOREDIFF_CHECK(a.shape() == b.shape(), op, ": ", a_name, " has shape ", to_string(a.shape()), " but ",
                 b_name, " has shape ", to_string(b.shape()));
}

// Per-sample coefficients as diffusers' add_noise computes them: alphas_cumprod is first converted to
// the sample's dtype, then sqrt(abar) and sqrt(1 - abar) are taken in that dtype. `timesteps` holds one
// value per element of dim 0 (or a single value for the whole batch).
template <class T, class F>
Tensor<T> forward_process_combine(const NoiseSchedule& s, const Tensor<T>& a, const Tensor<T>& b,
                                  const std::vector<int64_t>& timesteps, const char* op, F combine) {
  FOREDIFF_CHECK(a.dim() >= 1, op, ": samples need a batch dimension, got shape ", to_string(a.shape()));
  const int64_t batch = a.size(0);
  FOREDIFF_CHECK(static_cast<int64_t>(timesteps.size()) == batch || timesteps.size() == 1, op, ": ",
                 timesteps.size(), " timesteps given for a batch of ", batch, " (shape ",
                 to_string(a.shape()), "); give one per sample or one for all");
  for (int64_t t : timesteps) check_timestep(s, t, op);
  const Tensor<T> ac = a.contiguous(), bc = b.contiguous();
  Tensor<T> out(a.shape());
  const int64_t per = batch > 0 ? a.numel() / batch : 0;
  const T* pa = ac.data();
  const T* pb = bc.data();
  T* po = out.data();
  for (int64_t i = 0; i < batch; ++i) {
    const int64_t t = timesteps[timesteps.size() == 1 ? 0 : static_cast<size_t>(i)];
    const T abar = static_cast<T>(s.alphas_cumprod[static_cast<size_t>(t)]);
    const T sqrt_abar = std::sqrt(abar);
    const T sqrt_one_minus = std::sqrt(T(1) - abar);
    for (int64_t k = i * per; k < (i + 1) * per; ++k)
      po[k] = combine(sqrt_abar, sqrt_one_minus, pa[k], pb[k]);
  }
  return out;
}

inline std::vector<int64_t> timesteps_vector(const Tensor<int64_t>& timesteps, const char* op) {
  FOREDIFF_CHECK(timesteps.defined() && timesteps.dim() <= 1, op,
                 ": timesteps must be a 0-d or 1-d tensor, got ",
                 timesteps.defined() ? to_string(timesteps.shape()) : std::string("an undefined tensor"));
  return timesteps.to_vector();
}

}  // namespace detail

// x_t = sqrt(abar_t) * x0 + sqrt(1 - abar_t) * noise, t = timesteps[b] for batch element b.
template <class T>
Tensor<T> add_noise(const NoiseSchedule& s, const Tensor<T>& original, const Tensor<T>& noise,
                    const std::vector<int64_t>& timesteps) {
  detail::check_same_shape(original, "original", noise, "noise", "add_noise");
  return detail::forward_process_combine(s, original, noise, timesteps, "add_noise",
                                         [](T sa, T sb, T x, T n) { return sa * x + sb * n; });
}
template <class T>
Tensor<T> add_noise(const NoiseSchedule& s, const Tensor<T>& original, const Tensor<T>& noise,
                    const Tensor<int64_t>& timesteps) {
  return add_noise(s, original, noise, detail::timesteps_vector(timesteps, "add_noise"));
}

// The v_prediction training target v = sqrt(abar_t) * noise - sqrt(1 - abar_t) * x0.
template <class T>
Tensor<T> get_velocity(const NoiseSchedule& s, const Tensor<T>& sample, const Tensor<T>& noise,
                       const std::vector<int64_t>& timesteps) {
  detail::check_same_shape(sample, "sample", noise, "noise", "get_velocity");
  return detail::forward_process_combine(s, sample, noise, timesteps, "get_velocity",
                                         [](T sa, T sb, T x, T n) { return sa * n - sb * x; });
}
template <class T>
Tensor<T> get_velocity(const NoiseSchedule& s, const Tensor<T>& sample, const Tensor<T>& noise,
                       const Tensor<int64_t>& timesteps) {
  return get_velocity(s, sample, noise, detail::timesteps_vector(timesteps, "get_velocity"));
}

}  // namespace forediff
