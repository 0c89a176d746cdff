// The registry of environments by task name: the built-in suite (envs/tasks.hpp) is present from the
// start; register_env adds an environment of your own (or replaces one) under a name that make_env and
// the forediff-demos / forediff-eval tools then accept.
#pragma once

#include <map>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/envs/env.hpp"
#include "forediff/envs/tasks.hpp"

namespace forediff {

namespace detail {
inline std::map<std::string, EnvEntry>& env_registry_map() {
  static std::map<std::string, EnvEntry> m;
  return m;
}
inline std::map<std::string, EnvEntry>& env_registry() {
  static const bool once = [] {
    for (auto& e : envs::builtin_env_entries()) env_registry_map()[e.first] = e.second;
    return true;
  }();
  (void)once;
  return env_registry_map();
}
}  // namespace detail

// Registers (or replaces) an environment under `name`.
inline void register_env(const std::string& name, EnvFactory factory, std::string tier = "",
                         std::string description = "", std::optional<int64_t> evaluation_num_points = std::nullopt,
                         std::optional<SuccessCounting> evaluation_success_counting = std::nullopt) {
  FOREDIFF_CHECK(!name.empty() && factory, "register_env: needs a non-empty name and a factory");
  FOREDIFF_CHECK(!evaluation_num_points || *evaluation_num_points >= 1, "register_env: '", name,
                 "': evaluation_num_points must be >= 1, got ", evaluation_num_points.value_or(0));
  detail::env_registry()[name] = EnvEntry{std::move(factory), std::move(tier), std::move(description),
                                          evaluation_num_points, evaluation_success_counting};
}

inline std::vector<std::string> env_names() {
  std::vector<std::string> out;
  for (const auto& kv : detail::env_registry()) out.push_back(kv.first);
  return out;
}

inline const EnvEntry& env_entry(const std::string& name) {
  const auto& reg = detail::env_registry();
  auto it = reg.find(name);
  if (it == reg.end()) {
    std::string known;
    for (const auto& kv : reg) known += (known.empty() ? "" : ", ") + kv.first;
    fail("make_env: unknown task '", name, "' (known: ", known, ")");
  }
  return it->second;
}

inline std::unique_ptr<Env> make_env(const std::string& name, const EnvOptions& options = {}) {
  FOREDIFF_CHECK(options.num_points >= 0 && options.noise_std >= 0 && options.episodes_before >= 0,
                 "make_env: num_points ", options.num_points, ", noise_std ", options.noise_std,
                 " and episodes_before ", options.episodes_before, " must be >= 0");
  return env_entry(name).factory(options);
}

}  // namespace forediff
