// The sampler a policy's scheduler config names, as the sampling loop it runs: every generator of the
// zoo enters here, so the policy's own loop and the inference plan need no case of their own. A new
// sampler adds its SchedulerType and one case below.
#pragma once

#include <cstdint>

#include "forediff/diffusion/ddim.hpp"
#include "forediff/diffusion/ddpm.hpp"
#include "forediff/diffusion/reverse_step.hpp"
#include "forediff/diffusion/scheduler_config.hpp"

namespace forediff {

inline SamplingSchedule make_sampling_schedule(const SchedulerConfig& config, int64_t num_inference_steps) {
  switch (config.type) {
    case SchedulerType::DDIM: {
      DDIMScheduler s(config);
      s.set_timesteps(num_inference_steps);
      return s.sampling_schedule();
    }
    case SchedulerType::DDPM:
    default: {
      DDPMScheduler s(config);
      s.set_timesteps(num_inference_steps);
      return s.sampling_schedule();
    }
  }
}

}  // namespace forediff
