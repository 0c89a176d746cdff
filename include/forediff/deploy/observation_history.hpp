// The observation window a control loop keeps for a policy with n_obs_steps frames: the last
// n_obs_steps observations, oldest first, with the first observation after a reset repeated into every
// slot (DP3's MultiStepWrapper, which forediff-eval follows too). Storage is fixed at construction;
// pushing copies one frame in and allocates nothing.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "forediff/core/error.hpp"

namespace forediff {
namespace deploy {

class ObservationHistory {
 public:
  // cloud_values: floats per frame's cloud (num_points * channels; 0 for state-only policies).
  ObservationHistory(int64_t steps, int64_t state_dim, int64_t cloud_values)
      : steps_(steps), state_dim_(state_dim), cloud_values_(cloud_values) {
    FOREDIFF_CHECK(steps >= 1 && state_dim >= 1 && cloud_values >= 0, "ObservationHistory: steps ", steps,
                   " and state_dim ", state_dim, " must be >= 1, cloud_values ", cloud_values, " >= 0");
    states_.resize(size_t(steps * state_dim));
    clouds_.resize(size_t(steps * cloud_values));
  }

  int64_t steps() const { return steps_; }
  int64_t state_dim() const { return state_dim_; }
  int64_t cloud_values() const { return cloud_values_; }
  bool empty() const { return pushed_ == 0; }
  // Observations pushed since the last reset.
  int64_t pushed() const { return pushed_; }

  void reset() { pushed_ = 0; }

  // Appends one observation (state_dim values; cloud_values values, or nullptr when 0), dropping the
  // oldest. The state must be finite: a NaN from a driver would silently poison every later action.
  void push(const float* state, const float* cloud) {
    for (int64_t k = 0; k < state_dim_; ++k)
      FOREDIFF_CHECK(std::isfinite(state[k]), "ObservationHistory: state value ", k, " is ", state[k],
                     "; the agent state must be finite");
    FOREDIFF_CHECK(cloud_values_ == 0 || cloud != nullptr, "ObservationHistory: no point cloud given");
    if (pushed_ == 0) {
      for (int64_t t = 0; t < steps_; ++t) copy_in(t, state, cloud);
    } else {
      std::copy(states_.begin() + state_dim_, states_.end(), states_.begin());
      std::copy(clouds_.begin() + cloud_values_, clouds_.end(), clouds_.begin());
      copy_in(steps_ - 1, state, cloud);
    }
    ++pushed_;
  }

  // The window, oldest first: [steps, state_dim] and [steps, cloud_values].
  const float* states() const { return states_.data(); }
  const float* clouds() const { return clouds_.data(); }

 private:
  void copy_in(int64_t slot, const float* state, const float* cloud) {
    std::copy(state, state + state_dim_, states_.begin() + slot * state_dim_);
    if (cloud_values_ > 0) std::copy(cloud, cloud + cloud_values_, clouds_.begin() + slot * cloud_values_);
  }

  int64_t steps_, state_dim_, cloud_values_;
  int64_t pushed_ = 0;
  std::vector<float> states_, clouds_;
};

}  // namespace deploy
}  // namespace forediff
