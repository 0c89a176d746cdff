// Adroit tasks (door, hammer, pen) on MuJoCo 2.2.2: loading errors, model sizes, the action mapping and
// gain patch, seeded resets, the DAPG expert's forward pass against hand_dapg's PyTorch model
// (golden.json beside the experts), the expert's success under DP3's protocol on a fixed seed set, DP3's
// step and episode rules (action repeat, pen's drop and 100-step demo tail), and the clouds (512 finite
// points inside the crop box, hammer zero-padded). Skipped, with the reason, where MuJoCo or the assets
// folder is absent.
#include <gtest/gtest.h>

#include <string>

#ifdef FOREDIFF_HAVE_ADROIT
#include <mujoco/mujoco.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>

#include <nlohmann/json.hpp>

#include "error_text.hpp"
#include "forediff/envs/adroit/adroit_env.hpp"
#include "forediff/envs/registry.hpp"
#include "scene_files.hpp"
#include "scratch_dir.hpp"

namespace ad = forediff::adroit;

namespace {

std::string assets_dir() { return forediff_test::adroit_assets_dir(); }
std::string experts_dir() { return ad::resolve_experts_dir("", assets_dir()); }

#define REQUIRE_ASSETS() \
  if (!forediff_test::have_adroit_assets()) GTEST_SKIP() << forediff_test::adroit_assets_missing()

using forediff_test::error_of;

ad::AdroitEnv state_env(const std::string& task, ad::Fidelity f = ad::Fidelity::dp3()) {
  ad::AdroitEnvOptions o;
  o.assets_dir = assets_dir();
  o.num_points = 0;
  o.fidelity = f;
  return ad::AdroitEnv(task, o);
}

// DP3's runner score of one expert episode: the mean goal flag of its last 2 DP3 steps.
double expert_score(ad::AdroitEnv& env, uint64_t seed) {
  env.reset(seed);
  bool prev = false, last = false;
  for (int64_t t = 0; t < env.max_episode_steps(); ++t) {
    const forediff::EnvStep s = env.step(*env.expert_action());
    EXPECT_FALSE(s.info.sim_warning) << env.sim().warning_text();
    prev = last, last = s.info.success;
    if (s.done) break;
  }
  return 0.5 * (double(prev) + double(last));
}

}  // namespace

TEST(AdroitLoad, ClearErrors) {
  EXPECT_NE(error_of([] { ad::make_task("door", "/nonexistent/assets"); }).find("/nonexistent/assets"),
            std::string::npos);
  const std::string tmp =
      std::filesystem::temp_directory_path() / ("adroit_assets_" + std::to_string(::getpid()));
  for (const char* sub : {"mj_envs/hand_manipulation_suite/assets", "dependencies/Adroit/resources"})
    std::filesystem::create_directories(tmp + "/" + sub);
  const std::string e = error_of([&] { ad::make_task("hammer", tmp); });
  EXPECT_NE(e.find("DAPG_hammer.xml"), std::string::npos) << e;
  EXPECT_NE(e.find("missing"), std::string::npos) << e;
  const std::string x = error_of([&] { ad::expert_path(tmp, "pen"); });
  std::filesystem::remove_all(tmp);
  EXPECT_NE(x.find("pen.safetensors"), std::string::npos) << x;
  EXPECT_NE(error_of([] { ad::make_task("relocate", "/tmp"); }).find("unknown task 'relocate'"),
            std::string::npos);
}

// step_checked() reports only what the step it ran raised: after a warning on this thread, a later
// state that turns non-finite without any warning is not reported with the earlier warning's text.
TEST(MujocoStep, WarningTextNeverOutlivesItsStep) {
  const forediff_test::ScratchDir dir("mujoco_step");
  const std::string xml = dir / "slider.xml";
  // No force acts on the slider, so a huge timestep drives qpos to infinity without a MuJoCo warning.
  std::ofstream(xml) << "<mujoco><option timestep='1e300' gravity='0 0 0'/><worldbody><body>"
                        "<joint name='x' type='slide' axis='1 0 0'/><geom size='0.1' mass='1'/>"
                        "</body></worldbody></mujoco>";
  forediff::mujoco::Scene warned(xml, "test"), runaway(xml, "test");

  warned.data()->qpos[0] = std::nan("");
  const std::string first = forediff::mujoco::step_checked(warned.model(), warned.data(), 1);
  EXPECT_NE(first.find("QPOS"), std::string::npos) << first;

  runaway.data()->qvel[0] = 1e9;
  EXPECT_EQ(forediff::mujoco::step_checked(runaway.model(), runaway.data(), 1), "non-finite qpos");
  mj_resetData(runaway.model(), runaway.data());
  EXPECT_EQ(forediff::mujoco::step_checked(runaway.model(), runaway.data(), 1), "");
}

TEST(AdroitLoad, ModelSizesObservationsAndActions) {
  REQUIRE_ASSETS();
  struct Want {
    const char* task;
    int nq, nu, obs;
    int64_t episode;
  };
  for (const Want w :
       {Want{"door", 30, 28, 39, 100}, Want{"hammer", 33, 26, 46, 100}, Want{"pen", 30, 24, 45, 50}}) {
    ad::AdroitEnv env = state_env(w.task);
    const mjModel* m = env.sim().scene().model();
    EXPECT_EQ(m->nq, w.nq) << w.task;
    EXPECT_EQ(m->nu, w.nu) << w.task;
    EXPECT_EQ(env.action_dim(), w.nu) << w.task;
    EXPECT_EQ(env.state_dim(), 24) << w.task;
    EXPECT_EQ(env.max_episode_steps(), w.episode) << w.task;
    const forediff::EnvObservation o = env.reset(1);
    EXPECT_EQ(o.state.numel(), 24) << w.task;
    EXPECT_FALSE(o.point_cloud.defined()) << w.task;
    EXPECT_EQ(int(env.sim().expert_obs().size()), w.obs) << w.task;
    // The gain patch equals the compiled values: wrist servos gain 10, finger servos gain 1.
    const int wr = env.sim().scene().actuator("A_WRJ1"), th = env.sim().scene().actuator("A_THJ0");
    EXPECT_EQ(m->actuator_gainprm[wr * mjNGAIN], 10);
    EXPECT_EQ(m->actuator_biasprm[wr * mjNBIAS + 1], -10);
    EXPECT_EQ(m->actuator_gainprm[th * mjNGAIN], 1);
    EXPECT_EQ(m->actuator_biasprm[th * mjNBIAS + 1], -1);
    // Action mapping: -1 and +1 map to the ends of each ctrlrange, values outside are clipped.
    std::vector<float> a(size_t(w.nu), 5.0f);
    a[0] = -1.0f;
    env.step(a);
    EXPECT_DOUBLE_EQ(env.sim().scene().data()->ctrl[0], m->actuator_ctrlrange[0]);
    EXPECT_DOUBLE_EQ(env.sim().scene().data()->ctrl[1], m->actuator_ctrlrange[3]);
    EXPECT_EQ(env.sim().env_steps(), 2) << "one DP3 step is two env steps";
  }
}

TEST(AdroitReset, SeededDrawsFollowUpstreamRanges) {
  REQUIRE_ASSETS();
  ad::AdroitEnv door = state_env("door"), hammer = state_env("hammer"), pen = state_env("pen");
  for (uint64_t seed : {0u, 1u, 7u}) {
    door.reset(seed);
    const mjModel* dm = door.sim().scene().model();
    const int frame = door.sim().scene().body("frame");
    EXPECT_GE(dm->body_pos[3 * frame], -0.3);
    EXPECT_LT(dm->body_pos[3 * frame], -0.2);
    EXPECT_GE(dm->body_pos[3 * frame + 1], 0.25);
    EXPECT_LT(dm->body_pos[3 * frame + 2], 0.35);
    hammer.reset(seed);
    const int board = hammer.sim().scene().body("nail_board");
    const double z = hammer.sim().scene().model()->body_pos[3 * board + 2];
    EXPECT_GE(z, 0.1);
    EXPECT_LT(z, 0.25);
    pen.reset(seed);
    for (int i = 0; i < pen.sim().scene().model()->nq; ++i) EXPECT_EQ(pen.sim().scene().data()->qpos[i], 0);
  }
  // The same seed gives the same episode, another seed another one.
  auto trace = [&](uint64_t seed) {
    door.reset(seed);
    std::vector<double> v;
    for (int t = 0; t < 5; ++t) {
      door.step(*door.expert_action());
      const auto o = door.sim().expert_obs();
      v.insert(v.end(), o.begin(), o.end());
    }
    return v;
  };
  EXPECT_EQ(trace(3), trace(3));
  EXPECT_NE(trace(3), trace(4));
}

TEST(AdroitExpert, ForwardMatchesHandDapgPyTorch) {
  REQUIRE_ASSETS();
  const std::string golden = experts_dir() + "/golden.json";
  ASSERT_TRUE(std::filesystem::exists(golden)) << golden;
  const nlohmann::json j = nlohmann::json::parse(std::ifstream(golden));
  for (const std::string& task : ad::task_names()) {
    const ad::DapgPolicy p(ad::expert_path(experts_dir(), task));
    const nlohmann::json& t = j.at("tasks").at(task);
    const auto sizes = t.at("layer_sizes").get<std::vector<int64_t>>();
    EXPECT_EQ(p.obs_dim(), sizes.front()) << task;
    EXPECT_EQ(p.action_dim(), sizes.back()) << task;
    const auto& inputs = t.at("inputs");
    ASSERT_GE(inputs.size(), 1u);
    for (size_t i = 0; i < inputs.size(); ++i) {
      const std::vector<double> a = p.mean_action(inputs[i].get<std::vector<double>>());
      const auto f64 = t.at("mean_f64")[i].get<std::vector<double>>();
      const auto f32 = t.at("mean_f32")[i].get<std::vector<double>>();
      ASSERT_EQ(a.size(), f64.size()) << task;
      for (size_t k = 0; k < a.size(); ++k) {
        EXPECT_NEAR(a[k], f64[k], 1e-12) << task << " input " << i << " output " << k;
        EXPECT_NEAR(a[k], f32[k], 1e-5) << task << " input " << i << " output " << k;
      }
    }
  }
  EXPECT_NE(error_of([] {
              ad::DapgPolicy(ad::expert_path(experts_dir(), "door")).mean_action({1, 2});
            }).find("observation has 2 values"),
            std::string::npos);
}

// DP3's protocol (action repeat 2, DP3's goals, the mean goal flag of the last 2 DP3 steps) on a fixed
// seed set (seeds 100, 101, ...): 4 episodes per task, or $FOREDIFF_ADROIT_EXPERT_EPISODES to measure
// the rates docs/adroit.md reports (each task's rate is printed).
TEST(AdroitExpert, SuccessAtLeast90PercentOnFixedSeeds) {
  REQUIRE_ASSETS();
  const char* episodes = std::getenv("FOREDIFF_ADROIT_EXPERT_EPISODES");
  const int n = episodes && *episodes ? std::max(1, std::atoi(episodes)) : 4;
  for (const std::string& task : ad::task_names()) {
    ad::AdroitEnv env = state_env(task);
    double score = 0;
    for (int i = 0; i < n; ++i) score += expert_score(env, uint64_t(100 + i));
    std::printf("adroit/%s expert, DP3 score over %d episodes: %.4f\n", task.c_str(), n, score / n);
    EXPECT_GE(score / n, 0.9) << task;
  }
}

TEST(AdroitEnv, PenDropEndsTheEpisodeAndStepsOnOneEnvStepEach) {
  REQUIRE_ASSETS();
  ad::AdroitEnv pen = state_env("pen");
  pen.reset(0);
  // Put the pen below the drop height (its body frame is turned about y, so OBJTx slides along world
  // -z): the next DP3 step ends the episode after its first env step.
  const int x = pen.sim().scene().qpos_of_joint("OBJTx");
  pen.sim().scene().data()->qpos[x] = 0.3;
  mj_forward(pen.sim().scene().model(), pen.sim().scene().data());
  ASSERT_LT(pen.sim().scene().xpos(pen.sim().scene().body("Object"))[2], 0.0);
  const std::vector<float> zero(size_t(pen.action_dim()), 0.0f);
  forediff::EnvStep s = pen.step(zero);
  EXPECT_TRUE(s.done);
  EXPECT_TRUE(pen.sim().terminated());
  EXPECT_EQ(pen.sim().env_steps(), 1) << "the second env step of a DP3 step is skipped once done";
  const std::vector<float> open(size_t(pen.action_dim()), -1.0f);
  const int64_t before = pen.sim().env_steps();
  s = pen.step(open);
  EXPECT_TRUE(s.done);
  EXPECT_EQ(pen.sim().env_steps(), before + 1) << "after done a DP3 step runs one env step";
  const forediff::Env::DemoRule r = pen.demo_rule();
  EXPECT_EQ(r.episode_steps, 100);
  EXPECT_EQ(r.min_success_steps, 10);
  EXPECT_TRUE(r.count_success_substeps);
}

TEST(AdroitEnv, CloudsHave512FinitePointsInsideTheCropBox) {
  REQUIRE_ASSETS();
  for (const std::string& task : ad::task_names()) {
    for (const bool dp3_pose : {true, false}) {
      if (!dp3_pose && task != "door") continue;  // one task is enough for the switch
      ad::AdroitEnvOptions o;
      o.assets_dir = assets_dir();
      o.fidelity.camera_pose_of_fixed_camera = dp3_pose;
      ad::AdroitEnv env(task, o);
      const forediff::EnvObservation obs = env.reset(5);
      ASSERT_TRUE(obs.point_cloud.defined());
      ASSERT_EQ(obs.point_cloud.shape(), (forediff::Shape{512, 6}));
      const auto lo = env.camera()->crop_min(), hi = env.camera()->crop_max();
      const float* p = obs.point_cloud.data();
      const int64_t kept = env.camera()->last_stats().sampled_from;
      EXPECT_GT(kept, 300) << task;
      for (int64_t i = 0; i < 512; ++i) {
        for (int k = 0; k < 6; ++k) ASSERT_TRUE(std::isfinite(p[i * 6 + k])) << task;
        if (i >= kept) continue;  // zero padding
        for (int k = 0; k < 3; ++k) {
          EXPECT_GT(p[i * 6 + k], lo[size_t(k)]) << task << " point " << i;
          EXPECT_LT(p[i * 6 + k], hi[size_t(k)]) << task << " point " << i;
        }
      }
      // Hammer's crop keeps fewer than 512 points (DP3 pads with zeros), door's and pen's more.
      if (task == "hammer") {
        EXPECT_LT(kept, 512);
      } else {
        EXPECT_GT(kept, 512) << task;
      }
      // DP3's frame for door: (x, -y, 1 - depth) of the top camera; the world frame: z above the table.
      const forediff::CameraCalibration c = *env.camera_calibration();
      EXPECT_EQ(c.intrinsics.width, 84);
      EXPECT_NEAR(c.intrinsics.fx, 101.39697, 1e-4);
      if (task == "door") {
        EXPECT_NEAR(c.camera_to_world.translation[2], dp3_pose ? 1.0 : 1.5, 1e-9);
      }
      ASSERT_TRUE(env.frame_record().has_value());
      const forediff::FrameRecord r = *env.frame_record();
      EXPECT_EQ(r.height, 84);
      float dmin = 1e9f;
      for (float d : r.depth) dmin = std::min(dmin, d);
      EXPECT_GT(dmin, 0.3f) << task << ": depth is in metres";
    }
  }
}

// DP3's Adroit store keeps data/img bottom-up (its unflipped render) and data/depth top-down (its cloud
// generator's flipped depth): the frame record follows, and the calibration states each order. Without
// clouds the same frame comes without a cloud.
TEST(AdroitEnv, FrameRecordRowsAsDp3) {
  REQUIRE_ASSETS();
  ad::AdroitEnvOptions o;
  o.assets_dir = assets_dir();
  ad::AdroitEnv env("hammer", o);
  env.reset(3);
  const forediff::mujoco::Frame& f = env.last_frame();
  const forediff::FrameRecord r = *env.frame_record();
  ASSERT_EQ(r.depth.size(), f.depth.size());
  EXPECT_EQ(r.depth, f.depth);  // top-down, as rendered
  const int64_t h = f.height, w = f.width;
  for (int64_t i = 0; i < h; ++i)
    for (int64_t j = 0; j < w * 3; ++j) ASSERT_EQ(r.image[i * w * 3 + j], f.rgb[(h - 1 - i) * w * 3 + j]);
  const forediff::CameraCalibration c = *env.camera_calibration();
  EXPECT_TRUE(c.image_rows_bottom_up);
  EXPECT_FALSE(c.depth_rows_bottom_up);
  const nlohmann::json j = forediff::to_json(c);
  EXPECT_EQ(j.at("image_rows"), "bottom-up");
  EXPECT_EQ(j.at("depth_rows"), "top-down");

  ad::AdroitEnvOptions frames_only = o;
  frames_only.clouds = false;
  ad::AdroitEnv without("hammer", frames_only);
  EXPECT_FALSE(without.reset(3).point_cloud.defined());
  EXPECT_EQ(without.frame_record()->depth, r.depth);
  EXPECT_EQ(without.frame_record()->image, r.image);
}

TEST(AdroitEnv, RegistryHook) {
  REQUIRE_ASSETS();
  ad::register_adroit_envs(assets_dir());
  const forediff::EnvEntry& e = forediff::env_entry("adroit/hammer");
  EXPECT_EQ(e.evaluation_num_points, 512);
  EXPECT_EQ(e.evaluation_success_counting, forediff::SuccessCounting::kFinalSteps);
  forediff::EnvOptions o;
  o.num_points = 0;
  auto env = forediff::make_env("adroit/hammer", o);
  EXPECT_EQ(env->name(), "adroit/hammer");
  EXPECT_EQ(env->action_dim(), 26);
}

#else

TEST(Adroit, Skipped) {
  GTEST_SKIP() << "forediff was configured without MuJoCo/EGL (forediff::adroit not built); "
                  "install libmujoco-dev and the EGL packages (scripts/install_deps.sh)";
}

#endif
