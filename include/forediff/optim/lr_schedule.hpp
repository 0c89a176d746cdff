// Learning-rate schedules with diffusers' definitions (get_constant_schedule_with_warmup,
// get_linear_schedule_with_warmup, get_cosine_schedule_with_warmup with num_cycles 0.5) under
// torch's LambdaLR semantics: the optimiser step with index s (0-based) runs at base_lr * lambda(s).
#pragma once

#include <algorithm>
#include <cmath>
#include <string>

#include "forediff/core/error.hpp"

namespace forediff {

enum class LrScheduleType { kConstant, kLinear, kCosine };

inline LrScheduleType parse_lr_schedule(const std::string& name) {
  if (name == "constant" || name == "constant_with_warmup") return LrScheduleType::kConstant;
  if (name == "linear") return LrScheduleType::kLinear;
  if (name == "cosine") return LrScheduleType::kCosine;
  fail("lr_scheduler: unknown schedule '", name, "' (expected \"constant\", \"linear\" or \"cosine\")");
}

inline const char* lr_schedule_name(LrScheduleType t) {
  switch (t) {
    case LrScheduleType::kConstant: return "constant";
    case LrScheduleType::kLinear: return "linear";
    case LrScheduleType::kCosine: return "cosine";
  }
  return "?";
}

struct LrSchedule {
  LrScheduleType type = LrScheduleType::kCosine;
  int64_t warmup_steps = 500;
  int64_t training_steps = 1;  // only linear and cosine read it
  double num_cycles = 0.5;     // cosine: half a cosine from 1 to 0

  // The multiplier of the base lr at optimiser step s (diffusers' lr_lambda, in double as Python does).
  double lambda(int64_t s) const {
    const double step = static_cast<double>(s);
    if (s < warmup_steps) return step / static_cast<double>(std::max<int64_t>(1, warmup_steps));
    switch (type) {
      case LrScheduleType::kConstant: return 1.0;
      case LrScheduleType::kLinear:
        return std::max(0.0, static_cast<double>(training_steps - s) /
                                 static_cast<double>(std::max<int64_t>(1, training_steps - warmup_steps)));
      case LrScheduleType::kCosine: {
        const double progress = static_cast<double>(s - warmup_steps) /
                                static_cast<double>(std::max<int64_t>(1, training_steps - warmup_steps));
        return std::max(0.0, 0.5 * (1.0 + std::cos(M_PI * num_cycles * 2.0 * progress)));
      }
    }
    return 1.0;
  }
  double lr(double base_lr, int64_t s) const { return base_lr * lambda(s); }
};

}  // namespace forediff
