// forediff-demos on a MetaWorld task: the store it writes reads with python3-zarr exactly like DP3's
// MetaWorld demonstrations (whole 200-step episodes, DP3's layout and compression). Skipped, with the
// reason, where the tools lack the MetaWorld component or the scene files are absent.
#include <gtest/gtest.h>

#include <cstdio>
#include <filesystem>
#include <string>

#include "scene_files.hpp"
#include "tool_runner.hpp"

namespace fs = std::filesystem;

namespace {

forediff_test::CommandResult run(const std::string& cmd) { return forediff_test::run_command(cmd + " 2>&1"); }

TEST(MetaWorldDemos, StoreReadsLikeDp3Demonstrations) {
  if (!forediff_test::have_metaworld_assets()) GTEST_SKIP() << forediff_test::metaworld_assets_missing();
  const std::string assets = forediff_test::metaworld_assets_dir();
  const fs::path dir = fs::temp_directory_path() / ("forediff_cli_metaworld_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  const std::string store = (dir / "reach.zarr").string();
  const auto demos = run(forediff_test::tool_path("forediff-demos") + " --task metaworld/reach --episodes 2 "
                         "--points 128 --seed 0 --out " + store + " --assets " + assets);
  if (demos.status == 2 && demos.output.find("needs the MetaWorld component") != std::string::npos) {
    fs::remove_all(dir);
    GTEST_SKIP() << "the tools were built without MuJoCo: " << demos.output;
  }
  ASSERT_EQ(demos.status, 0) << demos.output;
  EXPECT_NE(demos.output.find("\"mean_episode_length\":200"), std::string::npos) << demos.output;
  const auto check = run(std::string(FOREDIFF_PYTHON) + " " + FOREDIFF_SOURCE_DIR +
                         "/tests/reference/check_dp3_demos.py " + store + " 2 128 200 --frame-records");
  EXPECT_EQ(check.status, 0) << check.output;
  fs::remove_all(dir);
}

TEST(MetaWorldDemos, UnknownTaskAndBadAssetsAreNamed) {
  const std::string tool = forediff_test::tool_path("forediff-demos");
  const auto unknown = run(tool + " --task metaworld/juggle --episodes 1 --out /tmp/x.zarr --assets /tmp");
  EXPECT_EQ(unknown.status, 2) << unknown.output;
  EXPECT_NE(unknown.output.find("juggle"), std::string::npos) << unknown.output;
  const auto bad = run(tool + " --task metaworld/reach --episodes 1 --out /tmp/x.zarr --assets /nonexistent/assets");
  EXPECT_EQ(bad.status, 2) << bad.output;
  if (bad.output.find("needs the MetaWorld component") == std::string::npos) {
    EXPECT_NE(bad.output.find("/nonexistent/assets"), std::string::npos) << bad.output;
  }
}

}  // namespace
