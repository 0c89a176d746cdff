// forediff-demos on a MetaWorld task: the store it writes reads with python3-zarr exactly like DP3's
// MetaWorld demonstrations (whole 200-step episodes at 1024 points, DP3's layout and compression), and
// a policy trained on it is evaluated on DP3's 512-point clouds. Skipped, with the
// reason, where the tools lack the MetaWorld component or the scene files are absent.
#include <gtest/gtest.h>

#include <string>

#include "scene_files.hpp"
#include "tool_runner.hpp"

namespace {

using forediff_test::run_with_stderr;

TEST(MetaWorldDemos, StoreReadsLikeDp3Demonstrations) {
  if (!forediff_test::have_metaworld_assets()) GTEST_SKIP() << forediff_test::metaworld_assets_missing();
  const forediff_test::ToolPipeline tools("cli_metaworld", forediff_test::metaworld_assets_dir());
  const auto demos = tools.demos("--task metaworld/reach --episodes 2 --points 1024 --seed 0");
  if (forediff_test::built_without(demos, "MetaWorld"))
    GTEST_SKIP() << "the tools were built without MuJoCo: " << demos.output;
  ASSERT_EQ(demos.status, 0) << demos.output;
  EXPECT_NE(demos.output.find("\"mean_episode_length\":200"), std::string::npos) << demos.output;
  const auto check =
      run_with_stderr(std::string(FOREDIFF_PYTHON) + " " + FOREDIFF_SOURCE_DIR +
                      "/tests/reference/check_dp3_demos.py " + tools.store() + " 2 1024 200 --frame-records");
  EXPECT_EQ(check.status, 0) << check.output;

  // DP3's published setting: a policy trained on the stored 1024-point clouds is evaluated on 512.
  const auto train = tools.train(R"({"policy": {"policy": "dp3", "horizon": 8, "n_action_steps": 4,
      "encoder_output_dim": 16, "state_mlp_size": [16], "down_dims": [16, 32], "n_groups": 4, "kernel_size": 3,
      "diffusion_step_embed_dim": 8, "num_inference_steps": 2},
      "training": {"batch_size": 8, "max_steps": 2, "val_ratio": 0.5, "lr_warmup_steps": 1}})");
  ASSERT_EQ(train.status, 0) << train.output;
  const auto eval = tools.eval("--task metaworld/reach --episodes 1");
  ASSERT_EQ(eval.status, 0) << eval.output;
  const auto j = forediff_test::last_json(eval);
  EXPECT_EQ(j["train_num_points"], 1024) << eval.output;
  EXPECT_EQ(j["num_points"], 512) << eval.output;
}

// The image policy on MetaWorld: trained on the demonstrations' data/img (128 x 128, resized by area
// averaging to the policy's 40 x 40 once, at load), evaluated for one episode on the renderer's colour image
// through the same resize, on the planned path (the default; two episodes batched in one plan) and on the
// module forward (--weights zoo).
TEST(MetaWorldImagePolicy, TrainsOnRecordedImagesAndEvaluatesInClosedLoop) {
  if (!forediff_test::have_metaworld_assets()) GTEST_SKIP() << forediff_test::metaworld_assets_missing();
  const forediff_test::ToolPipeline tools("cli_metaworld_image", forediff_test::metaworld_assets_dir());
  const auto demos = tools.demos("--task metaworld/reach --episodes 2 --points 256 --seed 0");
  if (forediff_test::built_without(demos, "MetaWorld"))
    GTEST_SKIP() << "the tools were built without MuJoCo: " << demos.output;
  ASSERT_EQ(demos.status, 0) << demos.output;
  const auto train = tools.train(R"({"policy": {"policy": "image", "horizon": 8, "n_action_steps": 4,
      "down_dims": [16, 32], "n_groups": 4, "kernel_size": 3, "diffusion_step_embed_dim": 8,
      "noise_scheduler": {"type": "ddim"}, "num_inference_steps": 2,
      "image": {"shape": [3, 40, 40], "crop_shape": [36, 36], "num_kp": 8, "feature_dim": 16}},
      "training": {"batch_size": 4, "max_steps": 2, "val_ratio": 0.5, "lr_warmup_steps": 1}})");
  ASSERT_EQ(train.status, 0) << train.output;
  for (const std::string mode : {" --episodes 2", " --episodes 1 --weights zoo"}) {
    const auto eval = tools.eval("--task metaworld/reach" + mode);
    ASSERT_EQ(eval.status, 0) << mode << ": " << eval.output;
    const auto j = forediff_test::last_json(eval);
    EXPECT_EQ(j["episodes"], mode == " --episodes 2" ? 2 : 1) << eval.output;
    EXPECT_TRUE(j["success_rate"].is_number()) << eval.output;
  }
}

TEST(MetaWorldDemos, UnknownTaskAndBadAssetsAreNamed) {
  const std::string tool = forediff_test::tool_path("forediff-demos");
  const auto unknown =
      run_with_stderr(tool + " --task metaworld/juggle --episodes 1 --out /tmp/x.zarr --assets /tmp");
  EXPECT_EQ(unknown.status, 2) << unknown.output;
  EXPECT_NE(unknown.output.find("juggle"), std::string::npos) << unknown.output;
  const auto bad = run_with_stderr(
      tool + " --task metaworld/reach --episodes 1 --out /tmp/x.zarr --assets /nonexistent/assets");
  EXPECT_EQ(bad.status, 2) << bad.output;
  if (!forediff_test::built_without(bad, "MetaWorld")) {
    EXPECT_NE(bad.output.find("/nonexistent/assets"), std::string::npos) << bad.output;
  }
}

}  // namespace
