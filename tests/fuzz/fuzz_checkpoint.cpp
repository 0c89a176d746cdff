// Fuzz target: the whole policy-checkpoint loader. An input is a checkpoint file: it is parsed as
// safetensors, its `config` metadata read as a PolicyConfig, the policy built and every tensor (the
// normaliser's included) loaded into it, as forediff-infer and forediff-eval load --checkpoint.
#include <cstdint>
#include <string>

#include "forediff/models/checkpoint.hpp"
#include "fuzz_target.hpp"

namespace {

// A policy small enough that building it costs little next to parsing the file.
forediff::PolicyConfig tiny_config(forediff::PolicyKind kind) {
  forediff::PolicyConfig c = forediff::PolicyConfig::defaults_for(kind);
  c.down_dims = {8, 16};
  c.diffusion_step_embed_dim = 8;
  c.encoder_output_dim = 8;
  c.state_mlp_size = {8};
  c.state_dim = 3;
  c.action_dim = 2;
  c.horizon = 4;
  c.n_action_steps = 2;
  if (kind == forediff::PolicyKind::kFlowPolicy) c.flow.var_est_hidden_dim = 8;
  return c;
}

forediff_fuzz::Bytes checkpoint_bytes(const forediff::PolicyConfig& config) {
  using namespace forediff;
  Generator gen(5);
  DiffusionPolicy<float> policy(config, gen);
  policy.normalizer().fit(kActionField, Tensor<float>::randn({16, config.action_dim}, gen));
  policy.normalizer().fit(kAgentPosField, Tensor<float>::randn({16, config.state_dim}, gen));
  if (config.uses_point_cloud())
    policy.normalizer().fit(kPointCloudField, Tensor<float>::randn({16, config.use_pc_color ? 6 : 3}, gen));
  const std::string path = (forediff_fuzz::scratch_dir() / "seed.safetensors").string();
  save_policy_checkpoint(path, policy);
  return read_file_bytes(path);
}

void write_seeds(const std::string& dir) {
  using namespace forediff;
  for (PolicyKind kind : {PolicyKind::kLowDim, PolicyKind::kDp3, PolicyKind::kForeDiffusion, PolicyKind::kFlowPolicy,
                          PolicyKind::kManiCM, PolicyKind::kSdm}) {
    forediff_fuzz::write_seed(dir, std::string(policy_kind_name(kind)) + ".safetensors",
                              checkpoint_bytes(tiny_config(kind)));
  }
}

}  // namespace

extern "C" int LLVMFuzzerInitialize(int* argc, char*** argv) {
  forediff_fuzz::seed_mode(argc, argv, write_seeds);
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  return forediff_fuzz::run_input([&] {
    const forediff::SafetensorsFile file =
        forediff::SafetensorsFile::parse(std::vector<uint8_t>(data, data + size), "input.safetensors");
    forediff::load_policy_checkpoint<float>(file);
  });
}
