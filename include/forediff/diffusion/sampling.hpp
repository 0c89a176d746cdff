// The diffusion sampler a policy's scheduler config names, as the sampling loop it runs (the flow
// generator's loop is flow_matching.hpp's flow_euler_schedule). The policy's own loop and the inference
// plan run any SamplingSchedule, so a new sampler adds its SchedulerType and one case below, nothing more.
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
