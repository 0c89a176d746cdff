// The numeric mode of predict_action by name, as the tools' --weights option and the Python bindings
// take it: `zoo` runs the policy's own module forward, any weight type name (f32, bf16, bf16-amx,
// int8-amx, bf16-avx512, int8-vnni; kernels.hpp) the planned inference path (plan.hpp) with those weights.
#pragma once

#include <optional>
#include <string>

#include "forediff/infer/kernels.hpp"

namespace forediff {
namespace infer {

inline constexpr const char* kModuleForward = "zoo";

// The planned path's weight type for a mode name; nullopt for the module forward. Anything else is an
// error naming the choices, prefixed by `what` (where the name came from, e.g. a command-line option).
inline std::optional<WeightType> planned_weight_type(
    const std::string& mode, const std::string& what = "weights (zoo or a weight type)") {
  if (mode == kModuleForward) return std::nullopt;
  return parse_weight_type(mode, what);
}

}  // namespace infer
}  // namespace forediff
