// --weights, as forediff-infer and forediff-eval take it: `zoo` runs the policy's own module forward,
// any weight type (f32, bf16, bf16-amx, int8-amx, bf16-avx512, int8-vnni) the planned inference path with
// those weights.
#pragma once

#include <optional>
#include <string>

#include "cli/options.hpp"
#include "forediff/infer/weights_mode.hpp"

namespace forediff::cli {

// The planned path's weight type for a --weights value (infer/weights_mode.hpp); nullopt for the module
// forward. Anything else is an error naming the option and the choices.
inline std::optional<infer::WeightType> planned_weight_type(const std::string& weights) {
  return infer::planned_weight_type(weights, "option --weights (zoo or a weight type)");
}

// `weights` keeps its initial value (the default) when the option is absent.
inline void add_weights_option(OptionTable& options, std::string& weights) {
  options.add("--weights", "zoo|f32|bf16|bf16-amx|int8-amx|bf16-avx512|int8-vnni",
              "f32 and bf16: the planned inference path with prepacked float32 / bfloat16 weights; bf16-amx also "
              "rounds the U-Net's activations to bfloat16 and int8-amx quantises its weights and activations to "
              "int8, both running its GEMMs on AMX tiles (Sapphire Rapids or later); bf16-avx512 and int8-vnni: "
              "the same two numeric modes on AVX512-BF16 / AVX512-VNNI dot products (CPUs without AMX, e.g. AMD "
              "Zen 4 and 5); zoo: the ordinary module forward (docs/performance.md gives each mode's speed and "
              "error)",
              weights, Check<std::string>([](const std::string& w, const std::string&) { planned_weight_type(w); }));
}

}  // namespace forediff::cli
