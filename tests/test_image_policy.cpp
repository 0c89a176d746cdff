// The image policy (diffusion_policy's hybrid image policy as the zoo's member "image"): its config and
// defaults, its state-dict names, predict_action's shapes and errors, the checkpoint round trip (robomimic's
// aliases ignored), a PyTorch twin's checkpoint reproduced (tests/reference/gen_image_policy.py), the area
// resize against torch's interpolate(mode="area"), the planned path's refusal, and training from a zarr with
// data/img: images resized once and kept as uint8, the loss falling, the checkpoint loading and the resume
// bit-identical.
#include <gtest/gtest.h>

#include <cmath>
#include <csignal>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "forediff/infer/plan.hpp"
#include "forediff/models/checkpoint.hpp"
#include "forediff/models/predict_checks.hpp"
#include "forediff/train/trainer.hpp"
#include "forediff/vision/image_resize.hpp"
#include "error_text.hpp"
#include "scratch_dir.hpp"
#include "synthetic_dataset.hpp"

using namespace forediff;
namespace fs = std::filesystem;
using forediff_test::error_of;

namespace {

std::string golden(const std::string& name) {
  return std::string(FOREDIFF_GOLDEN_DIR) + "/" + name + ".safetensors";
}

std::string temp_dir(const std::string& name) {
  static const forediff_test::ScratchDir root("test_image_policy");
  const fs::path p = root / name;
  fs::remove_all(p);
  return p.string();
}

// A small image policy: 40 x 40 images cropped to 36 (a 2 x 2 trunk output, so that the keypoints depend on
// the image), 8 keypoints, a two-level U-Net, 4 DDIM steps.
nlohmann::json tiny_policy_json() {
  return {{"policy", "image"},
          {"horizon", 8},
          {"n_obs_steps", 2},
          {"n_action_steps", 4},
          {"action_dim", 2},
          {"state_dim", 3},
          {"down_dims", {16, 32}},
          {"kernel_size", 3},
          {"n_groups", 4},
          {"diffusion_step_embed_dim", 16},
          {"num_inference_steps", 4},
          {"noise_scheduler", {{"type", "ddim"}}},
          {"image", {{"shape", {3, 40, 40}}, {"crop_shape", {36, 36}}, {"num_kp", 8}, {"feature_dim", 16}}}};
}

std::shared_ptr<DiffusionPolicy<float>> tiny_policy(uint64_t seed = 1) {
  Generator gen(seed);
  auto p = std::make_shared<DiffusionPolicy<float>>(PolicyConfig::from_json(tiny_policy_json()), gen);
  Generator data(seed + 7);
  p->normalizer().fit("action", Tensor<float>::randn({32, 2}, data));
  p->normalizer().fit("agent_pos", Tensor<float>::randn({32, 3}, data));
  p->eval();
  return p;
}

Observation<float> tiny_observation(int64_t batch, uint64_t seed = 3) {
  Generator gen(seed);
  Observation<float> obs;
  obs.agent_pos = Tensor<float>::randn({batch, 2, 3}, gen);
  Tensor<float> img({batch, 2, 3, 40, 40});
  for (int64_t i = 0; i < img.numel(); ++i) img.data()[i] = static_cast<float>(gen.randint(0, 256));
  obs.images["image"] = img;
  return obs;
}

float max_abs_diff(const Tensor<float>& a, const Tensor<float>& b) {
  EXPECT_EQ(a.shape(), b.shape());
  const Tensor<float> x = a.contiguous(), y = b.contiguous();
  float m = 0;
  for (int64_t i = 0; i < x.numel(); ++i) m = std::max(m, std::abs(x.data()[i] - y.data()[i]));
  return m;
}

// One thread: results do not depend on the thread count, and on a loaded 2-core machine OpenMP's barriers
// cost more than they give at these sizes.
struct OneThread : ::testing::Test {
  ThreadCountGuard guard{1};
};
using ImagePolicyInference = OneThread;
using ImagePolicyTraining = OneThread;

}  // namespace

TEST(ImagePolicyConfig, DefaultsAreDiffusionPolicysHybridWorkspace) {
  const PolicyConfig c = PolicyConfig::from_json({{"policy", "image"}});
  EXPECT_EQ(c.policy, PolicyKind::kImage);
  EXPECT_TRUE(c.uses_images());
  EXPECT_FALSE(c.uses_point_cloud());
  EXPECT_EQ(c.horizon, 16);
  EXPECT_EQ(c.n_obs_steps, 2);
  EXPECT_EQ(c.n_action_steps, 8);
  EXPECT_EQ(c.down_dims, (std::vector<int64_t>{512, 1024, 2048}));
  EXPECT_EQ(c.diffusion_step_embed_dim, 128);
  EXPECT_EQ(c.kernel_size, 5);
  EXPECT_EQ(c.n_groups, 8);
  EXPECT_TRUE(c.cond_predict_scale);
  EXPECT_EQ(c.noise_scheduler.type, SchedulerType::DDPM);
  EXPECT_EQ(c.noise_scheduler.num_train_timesteps, 100);
  EXPECT_EQ(c.noise_scheduler.prediction_type, PredictionType::Epsilon);
  EXPECT_EQ(c.noise_scheduler.beta_schedule, BetaSchedule::SquaredCosCapV2);
  EXPECT_EQ(c.noise_scheduler.variance_type, VarianceType::FixedSmall);
  EXPECT_TRUE(c.noise_scheduler.clip_sample);
  EXPECT_EQ(c.num_inference_steps, 100);
  EXPECT_EQ(c.image.keys, (std::vector<std::string>{"image"}));
  EXPECT_EQ(c.image.shape, (std::vector<int64_t>{3, 84, 84}));
  EXPECT_EQ(c.image.crop_shape, (std::vector<int64_t>{76, 76}));
  EXPECT_EQ(c.image.encoder, ImageEncoderType::kRobomimic);
  EXPECT_EQ(c.image.num_kp, 32);
  EXPECT_EQ(c.image.feature_dim, 64);
  // Per frame: 64 per camera, then agent_pos (DP3's MetaWorld 9 values).
  EXPECT_EQ(c.global_cond_dim(), 2 * (64 + 9));
  EXPECT_EQ(PolicyConfig::from_json(c.to_json()).to_json(), c.to_json());

  PolicyConfig avg = PolicyConfig::from_json({{"policy", "image"}, {"image", {{"encoder", "multi_image"}}}});
  EXPECT_EQ(avg.image.encoder, ImageEncoderType::kMultiImage);
  EXPECT_EQ(avg.global_cond_dim(), 2 * (512 + 9));
  EXPECT_EQ(PolicyConfig::from_json(avg.to_json()).to_json(), avg.to_json());
}

// train_diffusion_unet_ddim_hybrid_workspace.yaml: DDIM, 100 train and 8 inference steps, epsilon; a partial
// noise_scheduler keeps the member's other settings.
TEST(ImagePolicyConfig, DdimVariantSamplesInEightStepsWithEpsilon) {
  const PolicyConfig c =
      PolicyConfig::from_json({{"policy", "image"}, {"noise_scheduler", {{"type", "ddim"}}}});
  EXPECT_EQ(c.noise_scheduler.type, SchedulerType::DDIM);
  EXPECT_EQ(c.noise_scheduler.prediction_type, PredictionType::Epsilon);
  EXPECT_TRUE(c.noise_scheduler.set_alpha_to_one);
  EXPECT_EQ(c.num_inference_steps, 8);
}

// Every member: a partial noise_scheduler keeps the member's defaults for the keys it leaves out, so an
// empty object is the key left out. DP3's lineage predicts the sample (DP3's dp3.yaml) with the published
// DDIM update, the image member the noise (diffusion_policy's hybrid workspace).
TEST(PolicyConfigScheduler, PartialObjectKeepsTheMembersDefaults) {
  for (const PolicyKindInfo& k : policy_kinds()) {
    SCOPED_TRACE(k.name);
    const nlohmann::json left_out = PolicyConfig::from_json({{"policy", k.name}}).to_json();
    EXPECT_EQ(PolicyConfig::from_json({{"policy", k.name}, {"noise_scheduler", nlohmann::json::object()}})
                  .to_json(),
              left_out);
    const SchedulerConfig ddpm =
        PolicyConfig::from_json({{"policy", k.name}, {"noise_scheduler", {{"type", "ddpm"}}}})
            .noise_scheduler;
    SchedulerConfig want = PolicyConfig::defaults_for(k.kind).noise_scheduler;
    want.type = SchedulerType::DDPM;
    EXPECT_EQ(ddpm.to_json(), want.to_json());
    EXPECT_EQ(ddpm.prediction_type,
              k.kind == PolicyKind::kImage ? PredictionType::Epsilon : PredictionType::Sample);
  }
  const SchedulerConfig dp3 =
      PolicyConfig::from_json({{"policy", "dp3"}, {"noise_scheduler", {{"num_train_timesteps", 50}}}})
          .noise_scheduler;
  EXPECT_EQ(dp3.num_train_timesteps, 50);
  EXPECT_TRUE(dp3.legacy_sample_direction);  // the published update, as with the key left out
  EXPECT_FALSE(
      PolicyConfig::from_json({{"policy", "dp3"}, {"noise_scheduler", {{"legacy_sample_direction", false}}}})
          .noise_scheduler.legacy_sample_direction);
}

TEST(ImagePolicyConfig, ErrorsNameTheKey) {
  auto err = [](const nlohmann::json& j) { return error_of([&] { PolicyConfig::from_json(j); }); };
  EXPECT_NE(err({{"policy", "dp3"}, {"image", nlohmann::json::object()}})
                .find("config.image: only the image policy"),
            std::string::npos);
  EXPECT_NE(err({{"policy", "image"}, {"image", {{"crop_shape", {90, 76}}}}}).find("config.image.crop_shape"),
            std::string::npos);
  EXPECT_NE(err({{"policy", "image"}, {"image", {{"shape", {84, 84}}}}})
                .find("config.image.shape: expected [C, H, W]"),
            std::string::npos);
  EXPECT_NE(err({{"policy", "image"}, {"image", {{"encoder", "vit"}}}}).find("config.image.encoder"),
            std::string::npos);
  EXPECT_NE(err({{"policy", "image"}, {"image", {{"keys", {"a", "a"}}}}}).find("given twice"),
            std::string::npos);
  EXPECT_NE(err({{"policy", "image"}, {"image", {{"keys", {"agent_pos"}}}}}).find("invalid camera key"),
            std::string::npos);
  EXPECT_NE(
      err({{"policy", "image"}, {"image", {{"colour", true}}}}).find("config.image.colour: unknown key"),
      std::string::npos);
  EXPECT_NE(
      err({{"policy", "image"}, {"image", {{"keys", "image"}}}}).find("config.image.keys: expected a list"),
      std::string::npos);
}

// ResNet-18 maps a crop side under 33 to one cell, where robomimic's spatial softmax has a single grid
// position: the config refuses such a crop for the robomimic encoder, naming both sizes; the average-pooling
// encoder takes it.
TEST(ImagePolicyConfig, CropTooSmallForKeypointsIsRefused) {
  for (int64_t L = 1; L <= 200; ++L)
    EXPECT_EQ(ImageConfig::feature_map_side(L), resnet18_feature_size(L)) << L;
  auto err = [](const nlohmann::json& j) { return error_of([&] { PolicyConfig::from_json(j); }); };
  const std::string e = err({{"policy", "image"}, {"image", {{"crop_shape", {32, 76}}}}});
  EXPECT_NE(e.find("config.image.crop_shape: [32, 76] gives the spatial softmax a 1 x 3 feature map"),
            std::string::npos)
      << e;
  EXPECT_NE(e.find("a crop of at least 33 x 33"), std::string::npos) << e;
  EXPECT_NE(err({{"policy", "image"}, {"image", {{"crop_shape", {76, 20}}}}}).find("3 x 1 feature map"),
            std::string::npos);
  EXPECT_NO_THROW(PolicyConfig::from_json({{"policy", "image"}, {"image", {{"crop_shape", {33, 33}}}}}));
  EXPECT_NO_THROW(PolicyConfig::from_json(
      {{"policy", "image"}, {"image", {{"encoder", "multi_image"}, {"crop_shape", {16, 16}}}}}));
}

// diffusion_policy's DiffusionUnetHybridImagePolicy: obs_encoder is robomimic's ObservationEncoder, model the
// U-Net.
TEST(ImagePolicy, StateDictNamesAreDiffusionPolicys) {
  const auto p = tiny_policy();
  const StateDict<float> sd = p->state_dict();
  for (const char* name :
       {"obs_encoder.obs_nets.image.nets.0.nets.0.weight", "obs_encoder.obs_nets.image.nets.0.nets.1.weight",
        "obs_encoder.obs_nets.image.nets.0.nets.5.0.downsample.1.bias",
        "obs_encoder.obs_nets.image.nets.1.nets.weight", "obs_encoder.obs_nets.image.nets.1.pos_x",
        "obs_encoder.obs_nets.image.nets.3.weight", "model.final_conv.1.weight"})
    EXPECT_EQ(sd.count(name), 1u) << name;
  EXPECT_EQ(p->checkpoint_alias_prefixes(), (std::vector<std::string>{"obs_encoder.obs_nets.image.backbone.",
                                                                      "obs_encoder.obs_nets.image.pool."}));
  nlohmann::json j = tiny_policy_json();
  j["image"]["encoder"] = "multi_image";
  Generator gen(0);
  const DiffusionPolicy<float> avg(PolicyConfig::from_json(j), gen);
  const StateDict<float> sa = avg.state_dict();
  EXPECT_EQ(sa.count("obs_encoder.key_model_map.image.conv1.weight"), 1u);
  EXPECT_EQ(sa.count("obs_encoder.key_model_map.image.layer4.1.bn2.weight"), 1u);
}

TEST_F(ImagePolicyInference, PredictActionShapesAndErrors) {
  const auto p = tiny_policy();
  Observation<float> obs = tiny_observation(2);
  Generator gen(5);
  SampleOptions<float> so;
  so.generator = &gen;
  const PolicyOutput<float> out = p->predict_action(obs, so);
  EXPECT_EQ(out.action.shape(), (Shape{2, 4, 2}));
  EXPECT_EQ(out.action_pred.shape(), (Shape{2, 8, 2}));
  // The evaluation crop is the centre: the same noise gives the same actions.
  const Tensor<float> noise = Tensor<float>::randn({2, 8, 2}, gen);
  SampleOptions<float> fixed;
  fixed.initial_noise = &noise;
  EXPECT_EQ(max_abs_diff(p->predict_action(obs, fixed).action, p->predict_action(obs, fixed).action), 0.0f);
  // The images are observed: other images, other actions.
  Observation<float> other = obs;
  other.images["image"] = tiny_observation(2, 99).images["image"];
  EXPECT_GT(max_abs_diff(p->predict_action(obs, fixed).action, p->predict_action(other, fixed).action), 0.0f);

  Observation<float> missing = obs;
  missing.images.clear();
  EXPECT_NE(error_of([&] { p->predict_action(missing, so); }).find("no images 'image'"), std::string::npos);
  Observation<float> wrong = obs;
  wrong.images["image"] = Tensor<float>({2, 2, 3, 36, 36});
  EXPECT_NE(error_of([&] { p->predict_action(wrong, so); }).find("must be [2, >= 2, 3, 40, 40]"),
            std::string::npos);
}

// predict_action's trust boundary (forediff-infer's files): the camera present, its shape, finite values.
TEST(ImagePolicy, ObservationChecksNameTheCamera) {
  const auto p = tiny_policy();
  Observation<float> obs = tiny_observation(2);
  EXPECT_NO_THROW(check_observation<float>(*p, obs, nullptr, "obs"));
  Observation<float> missing = obs;
  missing.images.erase("image");
  EXPECT_NE(error_of([&] {
              check_observation<float>(*p, missing, nullptr, "obs");
            }).find("obs: policy 'image' observes camera 'image'"),
            std::string::npos);
  Observation<float> wrong = obs;
  wrong.images["image"] = Tensor<float>({2, 2, 3, 40, 39});
  EXPECT_NE(error_of([&] {
              check_observation<float>(*p, wrong, nullptr, "obs");
            }).find("images 'image' [2, 2, 3, 40, 39] must be [2, 2, 3, 40, 40]"),
            std::string::npos);
  Observation<float> nan = obs;
  nan.images["image"] = obs.images["image"].clone();
  nan.images["image"].data()[17] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_NE(error_of([&] { check_observation<float>(*p, nan, nullptr, "obs"); }).find("obs: images 'image'"),
            std::string::npos);
}

TEST(ImagePolicy, CheckpointRoundTripsAndIgnoresRobomimicAliases) {
  const auto p = tiny_policy();
  const std::string path = temp_dir("roundtrip.safetensors");
  save_policy_checkpoint(path, *p);
  const Observation<float> obs = tiny_observation(1);
  Generator gen(2);
  const Tensor<float> noise = Tensor<float>::randn({1, 8, 2}, gen);
  SampleOptions<float> so;
  so.initial_noise = &noise;
  const auto loaded = load_policy_checkpoint<float>(path);
  EXPECT_EQ(loaded.policy->config().to_json(), p->config().to_json());
  EXPECT_EQ(max_abs_diff(loaded.policy->predict_action(obs, so).action, p->predict_action(obs, so).action),
            0.0f);

  // A PyTorch export repeats the backbone and pool under their attribute names, and carries the camera's
  // image range normaliser: both load; any other camera normaliser is refused.
  SafetensorsWriter w;
  for (const auto& [name, t] : p->full_state_dict()) w.add(name, t);
  w.add("obs_encoder.obs_nets.image.backbone.nets.0.weight",
        p->state_dict().at("obs_encoder.obs_nets.image.nets.0.nets.0.weight"));
  w.add("obs_encoder.obs_nets.image.pool.nets.weight",
        p->state_dict().at("obs_encoder.obs_nets.image.nets.1.nets.weight"));
  auto add_image_field = [](SafetensorsWriter& writer, float scale) {
    const std::string base = "normalizer.params_dict.image.";
    writer.add(base + "scale", Tensor<float>::from_vector({1}, {scale}));
    writer.add(base + "offset", Tensor<float>::from_vector({1}, {-1.0f}));
    writer.add(base + "input_stats.min", Tensor<float>::from_vector({1}, {0.0f}));
    writer.add(base + "input_stats.max", Tensor<float>::from_vector({1}, {1.0f}));
    writer.add(base + "input_stats.mean", Tensor<float>::from_vector({1}, {0.5f}));
    writer.add(base + "input_stats.std", Tensor<float>::from_vector({1}, {0.3f}));
  };
  const std::map<std::string, std::string> meta{{"format", kPolicyFormat},
                                                {"config", p->config().to_json().dump()}};
  SafetensorsWriter exported = w;
  add_image_field(exported, 2.0f);
  const std::string exported_path = temp_dir("exported.safetensors");
  exported.write(exported_path, meta);
  const auto e = load_policy_checkpoint<float>(exported_path);
  EXPECT_EQ(e.report.ignored.size(), 2u);
  EXPECT_EQ(max_abs_diff(e.policy->predict_action(obs, so).action, p->predict_action(obs, so).action), 0.0f);
  SafetensorsWriter bad = w;
  add_image_field(bad, 3.0f);
  const std::string bad_path = temp_dir("bad_normalizer.safetensors");
  bad.write(bad_path, meta);
  EXPECT_NE(
      error_of([&] { load_policy_checkpoint<float>(bad_path); }).find("is not the image range normaliser"),
      std::string::npos);
}

// The twin's files in `dir` (tests/reference/gen_image_policy.py): its checkpoint loaded by name and run on
// its observations give its actions within 1e-4 of the action scale, on the module forward or on the
// planned path (float32 weights).
void expect_twins_actions(const std::string& dir, bool planned = false) {
  const auto loaded = load_policy_checkpoint<float>(dir + "/image_policy_checkpoint.safetensors");
  EXPECT_FALSE(loaded.report.ignored.empty());  // robomimic's pool. aliases
  const SafetensorsFile obs_file = SafetensorsFile::read(dir + "/image_policy_obs.safetensors");
  const SafetensorsFile expected = SafetensorsFile::read(dir + "/image_policy_expected.safetensors");
  Observation<float> obs;
  obs.agent_pos = obs_file.get<float>("agent_pos");
  obs.images["image"] = obs_file.get<float>("image");
  const Tensor<float> noise = obs_file.get<float>("noise");
  check_observation(*loaded.policy, obs, &noise, "obs");
  SampleOptions<float> so;
  so.initial_noise = &noise;
  std::unique_ptr<infer::InferencePlan> plan;
  if (planned) {
    infer::PlanOptions po;
    po.batch = obs.agent_pos.size(0);
    plan = std::make_unique<infer::InferencePlan>(*loaded.policy, po);
  }
  const PolicyOutput<float> out = plan ? plan->predict(obs, so) : loaded.policy->predict_action(obs, so);
  const Tensor<float> want = expected.get<float>("action_pred");
  float scale = 0;
  for (int64_t i = 0; i < want.numel(); ++i) scale = std::max(scale, std::abs(want.data()[i]));
  EXPECT_LE(max_abs_diff(out.action_pred, want), 1e-4f * scale);
  EXPECT_LE(max_abs_diff(out.action, expected.get<float>("action")), 1e-4f * scale);
}

// A PyTorch twin of the hybrid image policy (robomimic's encoder, the U-Net, DDIM with epsilon), small: 40 x
// 40 images cropped to 36, 8 keypoints, U-Net [16, 32], 4 steps.
TEST_F(ImagePolicyInference, ReproducesThePyTorchTwinsActions) { expect_twins_actions(FOREDIFF_GOLDEN_DIR); }

// The full-size twin (84 x 84 cropped to 76, 32 keypoints, U-Net [512, 1024, 2048], 8 DDIM steps), too large
// for CI: run where $FOREDIFF_IMAGE_POLICY_FULL_DIR names the folder `gen_image_policy.py --full DIR` wrote.
TEST(ImagePolicy, ReproducesTheFullSizePyTorchTwinsActions) {
  const char* dir = std::getenv("FOREDIFF_IMAGE_POLICY_FULL_DIR");
  if (!dir || !*dir)
    GTEST_SKIP()
        << "set FOREDIFF_IMAGE_POLICY_FULL_DIR to a folder written by tests/reference/gen_image_policy.py "
           "--full";
  expect_twins_actions(dir);
  expect_twins_actions(dir, /*planned=*/true);
}

// The planned inference path (infer::InferencePlan) gives the twin's actions as the module forward does
// (tests/test_image_plan.cpp compares the two on both encoders).
TEST_F(ImagePolicyInference, PlannedPathReproducesThePyTorchTwinsActions) {
  expect_twins_actions(FOREDIFF_GOLDEN_DIR, /*planned=*/true);
}

TEST(ImageResize, MatchesTorchAreaInterpolation) {
  const SafetensorsFile f = SafetensorsFile::read(golden("image_resize"));
  const Tensor<uint8_t> in = f.get<uint8_t>("input");
  for (const auto& [h, w] : std::vector<std::pair<int64_t, int64_t>>{{84, 84}, {60, 100}}) {
    const Tensor<uint8_t> want = f.get<uint8_t>("out_" + std::to_string(h) + "x" + std::to_string(w));
    const Tensor<uint8_t> got = vision::resize_images_area(in, h, w);
    ASSERT_EQ(got.shape(), want.shape());
    int64_t differ = 0;
    for (int64_t i = 0; i < got.numel(); ++i) differ += got.data()[i] != want.data()[i];
    EXPECT_EQ(differ, 0) << h << "x" << w;
  }
  const Tensor<uint8_t> same = vision::resize_images_area(in, 128, 128);
  EXPECT_EQ(std::memcmp(same.data(), in.contiguous().data(), static_cast<size_t>(in.numel())), 0);
  EXPECT_NE(error_of([&] {
              vision::resize_images_area(Tensor<uint8_t>({4, 4, 3}), 2, 2);
            }).find("[N, H, W, C]"),
            std::string::npos);
}

namespace {

// The circle dataset (synthetic_dataset.hpp) with a camera: data/img uint8 [T, 48, 48, 3], a bright square
// where the state's (cos, sin) puts it, so the images carry the state.
std::string write_image_dataset(const std::string& name, int episodes, int length) {
  const std::string dir = temp_dir(name);
  forediff_test::write_circle_dataset(dir, episodes, length);
  const ZarrGroup data = ZarrGroup::open(dir).group("data");
  const Tensor<float> state = data.array("state").read<float>();
  const int64_t T = state.size(0), S = 48;
  Tensor<uint8_t> img({T, S, S, 3});
  for (int64_t f = 0; f < T; ++f) {
    const int64_t cy = 12 + static_cast<int64_t>(std::lround(10 * (state.data()[f * 3] + 1)));
    const int64_t cx = 12 + static_cast<int64_t>(std::lround(10 * (state.data()[f * 3 + 1] + 1)));
    for (int64_t y = 0; y < S; ++y)
      for (int64_t x = 0; x < S; ++x)
        for (int64_t c = 0; c < 3; ++c) {
          const bool on = std::abs(y - cy) < 5 && std::abs(x - cx) < 5;
          img.data()[((f * S + y) * S + x) * 3 + c] = static_cast<uint8_t>(on ? 200 + 20 * c : 30 + c);
        }
  }
  ZarrGroup(data).create_array("img", img);
  return dir;
}

nlohmann::json tiny_training_json(int64_t max_steps) {
  nlohmann::json p = tiny_policy_json();
  p.erase("action_dim");
  p.erase("state_dim");
  return {{"policy", p},
          {"training",
           {{"seed", 3},
            {"batch_size", 4},
            {"num_epochs", 1000},
            {"max_steps", max_steps},
            {"lr", 3e-3},
            {"lr_warmup_steps", 1},
            {"val_ratio", 0.25},
            {"checkpoint_every_epochs", 1000},
            {"val_every_epochs", 1000},
            {"ema", {{"enabled", false}}}}}};
}

}  // namespace

TEST_F(ImagePolicyTraining, DatasetResizesImagesOnceAndKeepsThemAsUint8) {
  const std::string data = write_image_dataset("prep", 4, 16);
  const TrainConfig cfg = TrainConfig::from_json(tiny_training_json(1));
  const PreparedDataset d = prepare_dataset(data, cfg.dataset_spec());
  ASSERT_EQ(d.images.count("image"), 1u);
  const Tensor<uint8_t>& img = d.images.at("image");
  EXPECT_EQ(img.shape(), (Shape{64, 40, 40, 3}));
  const Tensor<uint8_t> stored = ZarrGroup::open(data).group("data").array("img").read<uint8_t>();
  EXPECT_EQ(std::memcmp(img.data(), vision::resize_images_area(stored, 40, 40).data(),
                        static_cast<size_t>(img.numel())),
            0);
  // A batch holds [B, frames, C, H, W] floats in [0, 255] of the window's frames.
  const int64_t idx[] = {0, 5};
  const WindowBatch b = gather_batch(d, d.train_windows, idx, 2);
  const Tensor<float>& x = b.images.at("image");
  EXPECT_EQ(x.shape(), (Shape{2, 2, 3, 40, 40}));
  const SequenceWindow& w = d.train_windows[5];
  EXPECT_EQ(x.data()[(((1 * 2 + 1) * 3 + 2) * 40 + 7) * 40 + 9],
            float(img.data()[((w.frame(1) * 40 + 7) * 40 + 9) * 3 + 2]));

  nlohmann::json j = tiny_training_json(1);
  j["data"] = {{"image_keys", {{"image", "rgb"}}}};
  EXPECT_NE(error_of([&] {
              prepare_dataset(data, TrainConfig::from_json(j).dataset_spec());
            }).find("has no data/rgb"),
            std::string::npos);
  j["data"] = {{"image_keys", {{"image", "state"}}}};
  EXPECT_NE(error_of([&] {
              prepare_dataset(data, TrainConfig::from_json(j).dataset_spec());
            }).find("data/state must be uint8 images [T, H, W, C]"),
            std::string::npos);
}

// A few training steps: the denoising loss of a fixed batch (fixed noise and timesteps, the evaluation crop)
// falls, the checkpoint loads and acts, and a resumed run is bit-identical to a straight one (the random
// crops draw from the training generator).
TEST_F(ImagePolicyTraining, TrainsFromZarrImagesAndResumesBitIdentically) {
  const std::string data = write_image_dataset("train", 4, 12);
  TrainerOptions quiet;
  quiet.progress = ProgressMode::kNone;
  TrainerOptions watch = quiet;
  std::shared_ptr<Module<float>> initial;
  watch.before_step = [&initial](int64_t step, DiffusionPolicy<float>& p) {
    if (step == 0) initial = p.clone();
  };
  const std::string a = temp_dir("run_a");
  const int64_t steps = 12;
  Trainer straight(TrainConfig::from_json(tiny_training_json(steps)), data, a, watch);
  EXPECT_EQ(straight.run().steps, steps);
  ASSERT_TRUE(initial);
  auto& before = dynamic_cast<DiffusionPolicy<float>&>(*initial);
  std::vector<int64_t> idx(8);
  for (int64_t i = 0; i < 8; ++i) idx[static_cast<size_t>(i)] = 3 * i;
  const PolicyBatch<float> batch =
      policy_batch(gather_batch(straight.dataset(), straight.dataset().train_windows, idx.data(), 8));
  Generator gen(9);
  const Tensor<float> noise = Tensor<float>::randn({8, 8, 2}, gen);
  const std::vector<int64_t> timesteps{5, 17, 30, 44, 58, 71, 85, 96};
  LossOptions<float> lo;
  lo.noise = &noise;
  lo.timesteps = &timesteps;
  auto fixed_loss = [&](DiffusionPolicy<float>& p) {
    p.eval();
    NoGradGuard no_grad;
    return p.compute_loss(batch, lo).diffusion_loss;
  };
  const float l0 = fixed_loss(before), l1 = fixed_loss(straight.policy());
  EXPECT_LT(l1, 0.9f * l0) << "loss " << l0 << " -> " << l1;
  // The encoder is trained end to end, its first convolution included.
  const std::string conv1 = "obs_encoder.obs_nets.image.nets.0.nets.0.weight";
  EXPECT_GT(max_abs_diff(before.state_dict().at(conv1), straight.policy().state_dict().at(conv1)), 0.0f);

  const auto loaded = load_policy_checkpoint<float>(a + "/checkpoint.safetensors");
  EXPECT_EQ(loaded.policy->config().state_dim, 3);
  Observation<float> obs = tiny_observation(1);
  SampleOptions<float> so;
  so.generator = &gen;
  EXPECT_EQ(loaded.policy->predict_action(obs, so).action.shape(), (Shape{1, 4, 2}));

  // The same run stopped after 5 steps (as forediff-train's SIGINT handler stops it) and resumed.
  const std::string b = temp_dir("run_b");
  static volatile std::sig_atomic_t stop_flag = 0;
  TrainerOptions stop = quiet;
  stop.interrupt_flag = &stop_flag;
  stop.before_step = [](int64_t step, DiffusionPolicy<float>&) {
    if (step == 4) stop_flag = 1;
  };
  EXPECT_EQ(Trainer(TrainConfig::from_json(tiny_training_json(steps)), data, b, stop).run().steps, 5);
  EXPECT_EQ(
      Trainer(TrainConfig::from_json(tiny_training_json(steps)), data, b, quiet).run(/*resume=*/true).steps,
      steps);
  const StateDict<float> sa =
      load_policy_checkpoint<float>(a + "/checkpoint.safetensors").policy->full_state_dict();
  const StateDict<float> sb =
      load_policy_checkpoint<float>(b + "/checkpoint.safetensors").policy->full_state_dict();
  ASSERT_EQ(sa.size(), sb.size());
  for (const auto& [name, t] : sa) EXPECT_EQ(max_abs_diff(t, sb.at(name)), 0.0f) << name;
}
