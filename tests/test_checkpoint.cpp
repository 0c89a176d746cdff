// The policy checkpoint loader against hostile and damaged files: config sizes that would overflow, a
// config that names a larger model than its file holds, non-finite weights, changed bytes. Each is a
// forediff::Error naming the file and the reason, raised before the memory or the work it asks for.
#include <gtest/gtest.h>

#include <chrono>
#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/core/allocation_budget.hpp"
#include "forediff/models/checkpoint.hpp"
#include "scratch_dir.hpp"

using namespace forediff;
using forediff_test::ScratchDir;

namespace {

template <class F>
void expect_error(F&& f, const std::vector<std::string>& parts) {
  try {
    f();
    ADD_FAILURE() << "no forediff::Error thrown";
  } catch (const Error& e) {
    for (const auto& p : parts)
      EXPECT_NE(std::string(e.what()).find(p), std::string::npos) << "message '" << e.what() << "' lacks '" << p << "'";
  }
}

PolicyConfig small_config() {
  PolicyConfig c;
  c.down_dims = {16, 32};
  c.diffusion_step_embed_dim = 16;
  c.encoder_output_dim = 16;
  c.state_mlp_size = {16, 16};
  return c;
}

// The weights of a small fitted policy, and a writer of checkpoints with any config metadata.
class CheckpointFiles : public ::testing::Test {
 protected:
  void SetUp() override {
    Generator gen(3);
    policy_ = std::make_shared<DiffusionPolicy<float>>(small_config(), gen);
    policy_->normalizer().fit("point_cloud", Tensor<float>::randn({32, 16, 3}, gen));
    policy_->normalizer().fit("agent_pos", Tensor<float>::randn({32, 9}, gen));
    policy_->normalizer().fit("action", Tensor<float>::randn({32, 4}, gen));
  }
  std::string write(const std::string& name, const nlohmann::json& config,
                    const std::string& poisoned_tensor = "") const {
    SafetensorsWriter w;
    for (const auto& [key, t] : policy_->full_state_dict()) {
      Tensor<float> v = t.clone();
      if (key == poisoned_tensor) v.data()[v.numel() - 1] = std::numeric_limits<float>::quiet_NaN();
      w.add(key, v);
    }
    const std::string path = dir_ / name;
    w.write(path, {{"format", kPolicyFormat}, {"config", config.dump()}});
    return path;
  }
  ScratchDir dir_{"checkpoint"};
  std::shared_ptr<DiffusionPolicy<float>> policy_;
};

}  // namespace

TEST_F(CheckpointFiles, TheUntouchedFileLoads) {
  const std::string path = write("good.safetensors", small_config().to_json());
  const auto loaded = load_policy_checkpoint<float>(path);
  EXPECT_EQ(loaded.policy->config().to_json(), small_config().to_json());
  EXPECT_NO_THROW(load_policy_checkpoint<double>(path));
}

// Sizes whose sums or products overflow int64 are errors, never wrapped values.
TEST(PolicyConfigLimits, SizesThatWouldOverflowAreRefused) {
  const int64_t huge = std::numeric_limits<int64_t>::max() - 1;
  expect_error([&] { PolicyConfig::from_json({{"n_obs_steps", huge}, {"n_action_steps", huge}}); },
               {"config.n_obs_steps", "larger than the limit"});
  expect_error([&] { PolicyConfig::from_json({{"policy", "foresight"}, {"n_obs_steps", huge}}); },
               {"config.n_obs_steps", "larger than the limit"});
  expect_error([&] { PolicyConfig::from_json({{"encoder_output_dim", huge}}); }, {"config.encoder_output_dim"});
  expect_error([&] { PolicyConfig::from_json({{"down_dims", {huge, 8}}}); }, {"config.down_dims"});
  expect_error([&] { PolicyConfig::from_json({{"down_dims", std::vector<int64_t>(70, 8)}}); },
               {"config.down_dims", "does not fit int64"});
  expect_error([&] { PolicyConfig::from_json({{"noise_scheduler", {{"num_train_timesteps", huge}}}}); },
               {"num_train_timesteps", "larger than the limit"});
  EXPECT_NO_THROW(PolicyConfig::from_json({{"horizon", kMaxConfigSize}, {"n_action_steps", 8}}));
}

// A config may not ask for more memory than its file's tensors can fill: a 1.9 TB U-Net described by a
// small file is refused at once, before it is allocated or initialised.
TEST_F(CheckpointFiles, AConfigLargerThanItsFileIsRefusedBeforeAllocating) {
  nlohmann::json huge = small_config().to_json();
  huge["down_dims"] = {8, 400000};
  const std::string path = write("huge.safetensors", huge);
  const auto t0 = std::chrono::steady_clock::now();
  expect_error([&] { load_policy_checkpoint<float>(path); },
               {"huge.safetensors", "larger than the file's tensors", "limit of"});
  EXPECT_LT(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count(), 30.0);
  nlohmann::json wide = small_config().to_json();
  wide["down_dims"] = {512, 1024, 2048};  // the full-size U-Net, 250 MB of weights, from a small file
  expect_error([&] { load_policy_checkpoint<float>(write("wide.safetensors", wide)); },
               {"larger than the file's tensors"});
}

// The budget fits what an honest load needs: the build of a policy, measured, stays inside the factor.
TEST_F(CheckpointFiles, AnHonestLoadStaysWellInsideItsBudget) {
  const std::string path = write("good.safetensors", small_config().to_json());
  const SafetensorsFile file = SafetensorsFile::read(path);
  uint64_t elements = 0;
  for (const auto& name : file.names()) elements += static_cast<uint64_t>(shape_numel(file.shape(name)));
  AllocationBudget outer(std::numeric_limits<uint64_t>::max(), "test");
  load_policy_checkpoint<double>(file);
  // Without the fixed allowance, the load allocates within the factor of the file's elements.
  EXPECT_LE(outer.charged_bytes(), kCheckpointBuildFactor * elements * sizeof(double));
  EXPECT_GE(outer.charged_bytes(), elements * sizeof(double));
}

TEST_F(CheckpointFiles, NonFiniteWeightsAreAnErrorNamingTheTensor) {
  const std::string path = write("nan.safetensors", small_config().to_json(), "model.final_conv.1.weight");
  expect_error([&] { load_policy_checkpoint<float>(path); },
               {"nan.safetensors", "tensor 'model.final_conv.1.weight'", "non-finite"});
  const std::string norm = write("nan_norm.safetensors", small_config().to_json(), "normalizer.params_dict.action.scale");
  expect_error([&] { load_policy_checkpoint<float>(norm); }, {"normalizer.params_dict.action.scale", "non-finite"});
}

// Changed bytes in the data (a disk or copy fault) fail the checksum every forediff checkpoint carries.
TEST_F(CheckpointFiles, CorruptWeightBytesFailTheChecksum) {
  const std::string path = write("good.safetensors", small_config().to_json());
  std::vector<uint8_t> bytes = read_file_bytes(path);
  for (size_t i = bytes.size() - 400; i < bytes.size() - 100; ++i) bytes[i] = 0xFF;
  write_file_atomic(path, bytes);
  expect_error([&] { load_policy_checkpoint<float>(path); }, {"good.safetensors", "CRC-32", "corrupt"});
}

// The config metadata is parsed with the nesting limit (its error once dumped the value recursively).
TEST_F(CheckpointFiles, DeeplyNestedConfigIsRefused) {
  SafetensorsWriter w;
  for (const auto& [key, t] : policy_->full_state_dict()) w.add(key, t);
  const std::string path = dir_ / "deep.safetensors";
  w.write(path, {{"format", kPolicyFormat},
                 {"config", "{\"lr\": " + std::string(100000, '[') + std::string(100000, ']') + "}"}});
  expect_error([&] { load_policy_checkpoint<float>(path); }, {"deep.safetensors", "nested deeper than"});
}
