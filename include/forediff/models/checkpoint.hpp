// Policy checkpoints (docs/checkpoint_format.md): one safetensors file with every parameter and buffer
// under its PyTorch name, the normaliser under normalizer.params_dict.*, and metadata
// format=forediff-policy/1 plus the policy configuration as JSON. Loading is strict: every tensor the
// policy needs must be present with its shape; extra tensors under the release's unused modules are
// reported, not fatal.
#pragma once

#include <cmath>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/core/allocation_budget.hpp"
#include "forediff/core/finite.hpp"
#include "forediff/io/json.hpp"
#include "forediff/io/safetensors.hpp"
#include "forediff/models/diffusion_policy.hpp"
#include "forediff/nn/state_dict.hpp"

namespace forediff {

inline constexpr const char* kPolicyFormat = "forediff-policy/1";

// Modules the ForeDiffusion release builds but never calls: reported as unused when present.
inline const std::vector<std::string>& unused_release_prefixes() {
  static const std::vector<std::string> p{"model.decs.", "model.pose_predictor."};
  return p;
}
// DP3's ModuleAttrMixin registers an empty `_dummy_variable` parameter (a device marker) in modules.
inline const std::vector<std::string>& unused_release_suffixes() {
  static const std::vector<std::string> s{"_dummy_variable"};
  return s;
}

// Reads and validates the `config` metadata of a policy file.
inline PolicyConfig read_policy_config(const SafetensorsFile& file) {
  const auto& meta = file.metadata();
  auto fmt = meta.find("format");
  FOREDIFF_CHECK(fmt != meta.end(), file.source(), ": not a forediff policy checkpoint (no 'format' metadata)");
  FOREDIFF_CHECK(fmt->second == kPolicyFormat, file.source(), ": unsupported checkpoint format '", fmt->second,
                 "' (expected ", kPolicyFormat, ")");
  auto cfg = meta.find("config");
  FOREDIFF_CHECK(cfg != meta.end(), file.source(), ": checkpoint has no 'config' metadata");
  try {
    return PolicyConfig::from_json(parse_json_text(cfg->second, "the 'config' metadata"));
  } catch (const Error& e) {
    fail(file.source(), ": ", e.what());
  }
}

template <class T>
struct LoadedPolicy {
  std::shared_ptr<DiffusionPolicy<T>> policy;
  LoadStateDictReport report;  // `ignored` lists unused release modules found in the file
};

// Building a checkpoint's policy may allocate at most kCheckpointBuildFactor times the bytes of the
// tensors the file holds (as elements of T), plus kCheckpointBuildAllowanceBytes for buffers and
// initialisation: the parameters, their initial values and the decoded tensors fit in that, and a config
// that names a larger model than its file can fill is refused before the memory is asked for.
inline constexpr uint64_t kCheckpointBuildFactor = 4;
inline constexpr uint64_t kCheckpointBuildAllowanceBytes = uint64_t{64} << 20;

// One tensor of a policy file as T; a weight that is NaN or infinite is an error (a corrupt file, or a
// training run that diverged), never a policy that acts on it.
template <class T>
Tensor<T> checkpoint_tensor(const SafetensorsFile& file, const std::string& name) {
  Tensor<T> t = file.get<T>(name);
  check_finite(t, file.source() + ": tensor '" + name + "'");
  return t;
}

// The build budget of `file` for element type T (see above).
template <class T>
uint64_t checkpoint_build_budget(const SafetensorsFile& file) {
  uint64_t elements = 0;
  for (const auto& name : file.names()) elements += static_cast<uint64_t>(shape_numel(file.shape(name)));
  return kCheckpointBuildFactor * elements * sizeof(T) + kCheckpointBuildAllowanceBytes;
}

// The image policy maps pixels to [-1, 1] by the fixed image range (normalize_image_range); a checkpoint
// exported from diffusion_policy carries that map as the cameras' normaliser fields (scale 2, offset -1 on
// images in [0, 1]). Any other map there would mean images the policy was not trained on.
template <class T>
void check_image_normalizer_fields(const DiffusionPolicy<T>& policy, const std::string& source) {
  for (const std::string& key : policy.config().image.keys) {
    if (!policy.normalizer().has(key)) continue;
    const NormalizerField<T>& f = policy.normalizer().field(key);
    for (int64_t c = 0; c < f.channels(); ++c)
      FOREDIFF_CHECK(std::abs(static_cast<double>(f.scale.data()[c]) - 2.0) < 1e-6 &&
                         std::abs(static_cast<double>(f.offset.data()[c]) + 1.0) < 1e-6,
                     source, ": normalizer.params_dict.", key,
                     " is not the image range normaliser (scale 2, offset -1): channel ", c, " has scale ",
                     f.scale.data()[c], " and offset ", f.offset.data()[c]);
  }
}

// Builds the policy its config describes and loads every tensor (converted to T), within the build
// budget above.
template <class T>
LoadedPolicy<T> load_policy_checkpoint(const SafetensorsFile& file) {
  const PolicyConfig config = read_policy_config(file);
  AllocationBudget budget(checkpoint_build_budget<T>(file),
                          file.source() + ": the model its config describes is larger than the file's tensors");
  Generator unused(0);
  LoadedPolicy<T> out;
  out.policy = std::make_shared<DiffusionPolicy<T>>(config, unused);
  TensorSource<T> src;
  for (const auto& name : file.names())
    if (name.rfind("normalizer.", 0) != 0) src.names.push_back(name);
  src.shape = [&file](const std::string& n) { return file.shape(n); };
  src.get = [&file](const std::string& n) { return checkpoint_tensor<T>(file, n); };
  LoadOptions opt;
  opt.ignore_prefixes = unused_release_prefixes();
  for (const std::string& p : out.policy->checkpoint_alias_prefixes()) opt.ignore_prefixes.push_back(p);
  opt.ignore_suffixes = unused_release_suffixes();
  try {
    out.report = load_state_dict(*out.policy, src, opt);
  } catch (const Error& e) {
    fail(file.source(), ": ", e.what());
  }
  StateDict<T> norm;
  for (const auto& name : file.names())
    if (name.rfind("normalizer.", 0) == 0) norm.emplace(name, checkpoint_tensor<T>(file, name));
  std::vector<std::string> required{kActionField, kAgentPosField};
  if (config.uses_point_cloud()) required.push_back(kPointCloudField);
  try {
    out.policy->normalizer().load_state_dict(norm, "normalizer.", required);
  } catch (const Error& e) {
    fail(file.source(), ": ", e.what());
  }
  if (config.uses_images()) check_image_normalizer_fields(*out.policy, file.source());
  out.policy->eval();
  return out;
}

template <class T>
LoadedPolicy<T> load_policy_checkpoint(const std::string& path) {
  return load_policy_checkpoint<T>(SafetensorsFile::read(path));
}

// An integer metadata value of a checkpoint (0 where it is absent or not a positive integer).
inline int64_t checkpoint_metadata_count(const SafetensorsFile& f, const std::string& key) {
  const auto& meta = f.metadata();
  const auto it = meta.find(key);
  if (it == meta.end()) return 0;
  try {
    const nlohmann::json j = parse_json_text(it->second, "metadata");
    return j.is_number_integer() && j.get<int64_t>() > 0 ? j.get<int64_t>() : 0;
  } catch (const Error&) {
    return 0;  // a value that is not JSON records no count
  }
}

// The cloud size the policy was trained on, where the checkpoint records it (train_num_points; files
// of earlier versions: num_points, or data.num_points of an embedded training config); 0 where not.
inline int64_t checkpoint_train_points(const SafetensorsFile& f) {
  if (const int64_t n = checkpoint_metadata_count(f, "train_num_points")) return n;
  if (const int64_t n = checkpoint_metadata_count(f, "num_points")) return n;
  for (const auto& [key, value] : f.metadata()) {
    nlohmann::json j;
    try {
      j = parse_json_text(value, "metadata");
    } catch (const Error&) {
      continue;
    }
    if (j.is_object() && j.contains("data") && j["data"].is_object() && j["data"].contains("num_points") &&
        j["data"]["num_points"].is_number_integer() && j["data"]["num_points"].get<int64_t>() > 0)
      return j["data"]["num_points"].get<int64_t>();
  }
  return 0;
}

// Writes the policy (its current weights: pass the EMA policy to save EMA weights) atomically, in F32.
// Extra metadata entries (e.g. training provenance) are added beside format and config.
template <class T>
void save_policy_checkpoint(const std::string& path, const DiffusionPolicy<T>& policy,
                            std::map<std::string, std::string> metadata = {}) {
  SafetensorsWriter writer;
  for (const auto& [name, t] : policy.full_state_dict()) writer.add(name, t.template to<float>());
  metadata["format"] = kPolicyFormat;
  metadata["config"] = policy.config().to_json().dump();
  writer.write(path, metadata);
}

}  // namespace forediff
