// forediff-demos and forediff-eval on an Adroit task: the store forediff-demos writes reads with
// python3-zarr in DP3's Adroit layout (100-step episodes, 24-value state, clipped actions, 84x84 image
// and depth), and a policy trained on it is evaluated with DP3's Adroit score. Skipped, with the reason,
// where the tools lack the Adroit component or the assets are absent.
#include <gtest/gtest.h>

#include <string>

#include "scene_files.hpp"
#include "tool_runner.hpp"

namespace {

using forediff_test::run_with_stderr;

TEST(AdroitDemos, StoreReadsLikeDp3AdroitDemonstrations) {
  if (!forediff_test::have_adroit_assets()) GTEST_SKIP() << forediff_test::adroit_assets_missing();
  const forediff_test::ToolPipeline tools("cli_adroit", forediff_test::adroit_assets_dir());
  const auto demos = tools.demos("--task adroit/hammer --episodes 1 --points 512 --seed 0");
  if (forediff_test::built_without(demos, "Adroit"))
    GTEST_SKIP() << "the tools were built without MuJoCo: " << demos.output;
  ASSERT_EQ(demos.status, 0) << demos.output;
  EXPECT_NE(demos.output.find("\"mean_episode_length\":100"), std::string::npos) << demos.output;
  const auto check = run_with_stderr(std::string(FOREDIFF_PYTHON) + " " + FOREDIFF_SOURCE_DIR +
                                     "/tests/reference/check_dp3_demos.py " + tools.store() +
                                     " 1 512 100 --frame-records --adroit 26");
  EXPECT_EQ(check.status, 0) << check.output;

  const auto train = tools.train(R"({"policy": {"policy": "dp3", "horizon": 8, "n_action_steps": 4,
      "encoder_output_dim": 16, "state_mlp_size": [16], "down_dims": [16, 32], "n_groups": 4, "kernel_size": 3,
      "diffusion_step_embed_dim": 8, "num_inference_steps": 2},
      "training": {"batch_size": 8, "max_steps": 2, "val_ratio": 0.5, "lr_warmup_steps": 1}})");
  ASSERT_EQ(train.status, 0) << train.output;
  const auto eval = tools.eval("--task adroit/hammer --episodes 1");
  ASSERT_EQ(eval.status, 0) << eval.output;
  const auto j = forediff_test::last_json(eval);
  EXPECT_EQ(j["success_counting"], "final_steps") << eval.output;
  EXPECT_EQ(j["mean_episode_length"], 100) << eval.output;
  EXPECT_EQ(j["num_points"], 512) << eval.output;
}

TEST(AdroitDemos, MissingAssetsAndExpertsAreNamed) {
  const std::string tool = forediff_test::tool_path("forediff-demos");
  const auto bad = run_with_stderr(
      tool + " --task adroit/door --episodes 1 --out /tmp/x.zarr --assets /nonexistent/assets");
  EXPECT_EQ(bad.status, 2) << bad.output;
  if (forediff_test::built_without(bad, "Adroit")) return;
  EXPECT_NE(bad.output.find("/nonexistent/assets"), std::string::npos) << bad.output;
  if (!forediff_test::have_adroit_assets()) return;
  const auto no_expert =
      run_with_stderr(tool + " --task adroit/door --episodes 1 --out /tmp/x.zarr --assets " +
                      forediff_test::adroit_assets_dir() + " --experts /nonexistent/experts");
  EXPECT_EQ(no_expert.status, 2) << no_expert.output;
  EXPECT_NE(no_expert.output.find("/nonexistent/experts/door.safetensors"), std::string::npos)
      << no_expert.output;
}

}  // namespace
