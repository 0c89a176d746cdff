// MetaWorld tasks on MuJoCo 2.2.2: loading errors, the Sawyer machinery (weld layout, action scaling and
// clipping, obs layout), DP3's quirks and their switches, warnings as flagged failures, each task's
// scripted expert success rate, point clouds (shape, finite, inside the crop box), seed reproducibility
// and the parallel batch. Skipped, with the reason, where MuJoCo or the assets folder is absent.
#include <gtest/gtest.h>

#include <string>

#ifdef FOREDIFF_HAVE_METAWORLD
#include <mujoco/mujoco.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <filesystem>

#include "error_text.hpp"
#include "forediff/envs/metaworld/metaworld_env.hpp"
#include "forediff/envs/registry.hpp"
#include "scene_files.hpp"

namespace mw = forediff::metaworld;

namespace {

std::string assets_dir() { return forediff_test::metaworld_assets_dir(); }

#define REQUIRE_ASSETS() \
  if (!forediff_test::have_metaworld_assets()) GTEST_SKIP() << forediff_test::metaworld_assets_missing()

using forediff_test::error_of;

// Runs one expert episode of `len` steps; returns the number of successful steps (-1 on a warning).
int expert_episode(mw::SawyerEnv& env, uint64_t seed, int len = 200) {
  auto obs = env.reset(seed);
  int succ = 0;
  for (int t = 0; t < len; ++t) {
    const auto r = env.step(env.expert_action(obs));
    if (r.sim_warning) return -1;
    obs = r.obs;
    succ += r.success ? 1 : 0;
  }
  return succ;
}

}  // namespace

TEST(MetaWorldLoad, ClearErrors) {
  EXPECT_NE(error_of([] { mw::make_task("push", "/nonexistent/assets"); }).find("/nonexistent/assets"),
            std::string::npos);
  // A folder with the right layout but without the scene file names the file.
  const std::string tmp = std::filesystem::temp_directory_path() / ("mw_assets_" + std::to_string(::getpid()));
  for (const char* sub : {"sawyer_xyz", "objects", "scene"}) std::filesystem::create_directories(tmp + "/" + sub);
  const std::string e = error_of([&] { mw::make_task("push", tmp); });
  std::filesystem::remove_all(tmp);
  EXPECT_NE(e.find("sawyer_push_v2.xml"), std::string::npos) << e;
  EXPECT_NE(e.find("missing"), std::string::npos) << e;
  REQUIRE_ASSETS();
  const std::string u = error_of([] { mw::make_task("push-sideways", assets_dir()); });
  EXPECT_NE(u.find("unknown task 'push-sideways'"), std::string::npos) << u;
  EXPECT_NE(u.find("stick-pull"), std::string::npos) << u;  // lists the known tasks
}

TEST(MetaWorldSawyer, WeldLayoutActionScalingAndObs) {
  REQUIRE_ASSETS();
  auto env = mw::make_task("push", assets_dir());
  const mjModel* m = env->scene().model();
  ASSERT_EQ(m->neq, 1);
  const double want[11] = {0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1};
  for (int k = 0; k < 11; ++k) EXPECT_EQ(m->eq_data[k], want[k]) << k;

  env->reset(3);
  mjData* d = env->scene().data();
  const int mocap = m->body_mocapid[env->scene().body("mocap")];
  const double x0 = d->mocap_pos[3 * mocap], y0 = d->mocap_pos[3 * mocap + 1];
  // The hand reset ritual leaves the mocap at hand_init.
  EXPECT_NEAR(x0, 0.0, 1e-12);
  EXPECT_NEAR(y0, 0.6, 1e-12);
  env->step({5.0, -0.5, 0.0, 0.0});  // x clipped to 1 -> +0.01; y scaled -> -0.005
  EXPECT_NEAR(d->mocap_pos[3 * mocap] - x0, 0.01, 1e-12);
  EXPECT_NEAR(d->mocap_pos[3 * mocap + 1] - y0, -0.005, 1e-12);
  for (int t = 0; t < 120; ++t) env->step({0, 0, 1, 0});  // up to the hand box top, z 0.5
  EXPECT_NEAR(d->mocap_pos[3 * mocap + 2], 0.5, 1e-12);
  EXPECT_EQ(env->path_length(), 121);

  // obs layout: hand = body xpos, grip in [0, 1], the goal last; agent_pos = hand, right, left fingers.
  const auto o = env->last_obs();
  const auto ap = env->agent_pos();
  for (int k = 0; k < 3; ++k) EXPECT_EQ(o[k], ap[k]);
  EXPECT_GE(o[3], 0.0);
  EXPECT_LE(o[3], 1.0);
  const auto g = env->target_pos();
  for (int k = 0; k < 3; ++k) EXPECT_EQ(o[36 + k], g[k]);
  for (double v : o) EXPECT_TRUE(std::isfinite(v));
}

TEST(MetaWorldSawyer, WarningsBecomeFlaggedFailedEpisodes) {
  REQUIRE_ASSETS();
  auto env = mw::make_task("push", assets_dir());
  env->reset(1);
  env->step({0, 0, 0, 0});
  const auto before = env->last_obs();
  env->scene().data()->qvel[0] = std::nan("");  // MuJoCo warns (bad qvel) and resets its data
  const auto r = env->step({0.1, 0, 0, 0});
  EXPECT_TRUE(r.sim_warning);
  EXPECT_FALSE(r.success);
  EXPECT_FALSE(r.warning_text.empty());
  EXPECT_EQ(r.obs, before);  // the last stable obs
  const auto r2 = env->step({0.1, 0, 0, 0});
  EXPECT_TRUE(r2.sim_warning);
  EXPECT_EQ(r2.obs, before);
  // A new episode starts clean.
  env->reset(2);
  EXPECT_FALSE(env->step({0, 0, 0, 0}).sim_warning);
  EXPECT_TRUE(env->step({std::nanf(""), 0, 0, 0}).sim_warning);
}

TEST(MetaWorldQuirks, Dp3DefaultsAndCorrectedSwitches) {
  REQUIRE_ASSETS();
  // Basketball: DP3's fork never moves the ball; corrected, it lands at the sampled xy.
  {
    auto dp3 = mw::make_task("basketball", assets_dir());
    auto fixed = mw::make_task("basketball", assets_dir(), mw::Fidelity::corrected());
    for (uint64_t s : {1, 2}) {
      const auto a = dp3->reset(s);
      EXPECT_NEAR(a[4], 0.0, 0.01);
      EXPECT_NEAR(a[5], 0.6, 0.01);
      const auto b = fixed->reset(s);
      EXPECT_GT(std::hypot(b[4] - 0.0, b[5] - 0.6), 1e-3);
    }
  }
  // Reach: the goal grid follows the reset count (episode k of a fresh env uses count k + 1).
  {
    auto env = mw::make_task("reach", assets_dir());
    const double zs[3] = {0.12, 0.14, 0.16};
    for (int k = 0; k < 3; ++k) {
      const auto o = env->reset(100 + k);
      EXPECT_NEAR(o[36], -0.1, 1e-12);
      EXPECT_NEAR(o[37], 0.7, 1e-12);
      EXPECT_NEAR(o[38], zs[k], 1e-12);
    }
    auto uni = mw::make_task("reach", assets_dir(), mw::Fidelity::corrected());
    const double z0 = uni->reset(100)[38], z1 = uni->reset(101)[38];
    EXPECT_NE(z0, z1);
  }
  // Stale first frame: obs[18:36] holds the second draw's state; corrected, it equals obs[0:18].
  {
    auto dp3 = mw::make_task("push", assets_dir());
    auto fixed = mw::make_task("push", assets_dir(), mw::Fidelity::corrected());
    const auto a = dp3->reset(5), b = fixed->reset(5);
    bool differs = false;
    for (int k = 0; k < 18; ++k) differs |= a[k] != a[18 + k];
    EXPECT_TRUE(differs);
    for (int k = 0; k < 18; ++k) EXPECT_EQ(b[k], b[18 + k]);
  }
  // Expert actions are stored unclipped by default.
  {
    auto env = mw::make_task("basketball", assets_dir());
    double mx = 0;
    auto obs = env->reset(4);
    for (int t = 0; t < 40; ++t) {
      const auto a = env->expert_action(obs);
      for (double v : a) mx = std::max(mx, std::abs(v));
      obs = env->step(a).obs;
    }
    EXPECT_GT(mx, 1.0);
    mw::Fidelity f;
    f.clip_expert_actions = true;
    auto clipped = mw::make_task("basketball", assets_dir(), f);
    for (double v : clipped->expert_action(clipped->reset(4))) EXPECT_LE(std::abs(v), 1.0);
  }
}

// DP3's runner reuses one environment, so reach's goal grid advances from episode to episode of one
// evaluation: an environment made with episodes_before = k starts where k episodes left it.
TEST(MetaWorldQuirks, ReachGoalAdvancesAcrossEpisodesOfOneEnvironment) {
  REQUIRE_ASSETS();
  mw::register_metaworld_envs(assets_dir());
  double previous = 0;
  for (int64_t k = 0; k < 3; ++k) {
    forediff::EnvOptions o;
    o.num_points = 0;
    o.episodes_before = k;
    auto env = forediff::make_env("metaworld/reach", o);
    env->reset(100);
    const double z = dynamic_cast<mw::MetaWorldEnv&>(*env).full_state()[38];
    EXPECT_NEAR(z, 0.12 + 0.02 * double(k), 1e-12) << k;  // grid count k + 1
    if (k > 0) {
      EXPECT_NE(z, previous);
    }
    previous = z;
  }
}

// The experts' rules where they differ from a plausible rewrite: observations made by hand, the action
// read off. obs: hand 0..2, gripper opening 3, object 4..6, goal 36..38.
TEST(MetaWorldQuirks, ExpertsFollowTheForksPolicies) {
  REQUIRE_ASSETS();
  auto obs_with = [](std::array<double, 3> hand, double opening, std::array<double, 3> obj,
                     std::array<double, 3> goal) {
    std::array<double, 39> o{};
    for (int k = 0; k < 3; ++k) o[k] = hand[k], o[4 + k] = obj[k], o[36 + k] = goal[k];
    o[3] = opening;
    return o;
  };
  // pick-place (SawyerPickPlaceV2Policy): over the puck and down, it holds still until the fingers
  // have closed to an opening of 0.73, then heads for the goal; the grab is 1 within 0.07 of the puck.
  {
    auto env = mw::make_task("pick-place", assets_dir());
    const std::array<double, 3> puck{0.0, 0.65, 0.02}, goal{0.05, 0.85, 0.2}, hand{-0.005, 0.65, 0.05};
    const auto wait = env->expert_action(obs_with(hand, 0.8, puck, goal));
    for (int k = 0; k < 3; ++k) EXPECT_EQ(wait[k], 0.0) << k;
    EXPECT_EQ(wait[3], 1.0);
    const auto go = env->expert_action(obs_with(hand, 0.7, puck, goal));
    for (int k = 0; k < 3; ++k) EXPECT_NEAR(go[k], 10 * (goal[k] - hand[k]), 1e-12) << k;
    // Puck still above 0.04 (lifted): no descent stage, straight to the wait/goal stages.
    const auto far = env->expert_action(obs_with({-0.005, 0.65, 0.2}, 1.0, puck, goal));
    EXPECT_EQ(far[3], 0.0);  // 0.18 from the puck: open
    // A whole episode: the grab is only ever 0 or 1.
    auto o = env->reset(3);
    for (int t = 0; t < 200; ++t) {
      const auto a = env->expert_action(o);
      ASSERT_TRUE(a[3] == 0.0 || a[3] == 1.0) << "step " << t << ": grab " << a[3];
      o = env->step(a).obs;
    }
  }
  // The grab effort is measured from the object's raw position, not the offset point the hand aims at.
  {
    // basketball aims 0.01 above the ball; 0.155 above the raw ball is out of the 0.15 grab range.
    auto env = mw::make_task("basketball", assets_dir());
    const auto a = env->expert_action(obs_with({0, 0.6, 0.185}, 1.0, {0, 0.6, 0.03}, {0, 0.9, 0.3}));
    EXPECT_EQ(a[3], -1.0);
  }
  for (const char* task : {"push", "push-wall"}) {
    // push aims 0.005 in -x of the puck; 0.0225 from the raw puck is out of the 0.02 range.
    auto env = mw::make_task(task, assets_dir());
    const auto a = env->expert_action(obs_with({-0.0225, 0.6, 0.02}, 1.0, {0, 0.6, 0.02}, {0.1, 0.8, 0.02}));
    EXPECT_EQ(a[3], 0.0) << task;
    const auto b = env->expert_action(obs_with({-0.0175, 0.6, 0.02}, 1.0, {0, 0.6, 0.02}, {0.1, 0.8, 0.02}));
    EXPECT_EQ(b[3], 0.6) << task;
  }
  {
    auto env = mw::make_task("pick-place-wall", assets_dir());
    const auto a = env->expert_action(obs_with({-0.0175, 0.6, 0.02}, 1.0, {0, 0.6, 0.015}, {0.05, 0.85, 0.2}));
    EXPECT_EQ(a[3], 0.0);
    const auto b = env->expert_action(obs_with({-0.0125, 0.6, 0.02}, 1.0, {0, 0.6, 0.015}, {0.05, 0.85, 0.2}));
    EXPECT_EQ(b[3], 0.9);
  }
}

// Each task's scripted expert: at least 90% of seeded episodes kept by DP3's rule (>= 5 success steps).
// 10 fixed seeds per task here; docs/metaworld.md records the 100-episode measurement.
class MetaWorldExpert : public ::testing::TestWithParam<std::string> {};

TEST_P(MetaWorldExpert, SuccessRateAtLeast90Percent) {
  REQUIRE_ASSETS();
  auto env = mw::make_task(GetParam(), assets_dir());
  const int episodes = 10;
  int kept = 0;
  for (int e = 0; e < episodes; ++e) kept += expert_episode(*env, static_cast<uint64_t>(e)) >= 5 ? 1 : 0;
  EXPECT_GE(kept, 9) << GetParam() << ": expert kept " << kept << " / " << episodes;
}

INSTANTIATE_TEST_SUITE_P(AllTasks, MetaWorldExpert, ::testing::ValuesIn(mw::task_names()),
                         [](const ::testing::TestParamInfo<std::string>& i) {
                           std::string n = i.param;
                           for (char& c : n)
                             if (c == '-') c = '_';
                           return n;
                         });

TEST(MetaWorldEnv, ObservationShapesCloudsAndSeedReproducibility) {
  REQUIRE_ASSETS();
  mw::MetaWorldEnvOptions opt;
  opt.assets_dir = assets_dir();
  opt.num_points = 512;
  mw::MetaWorldEnv a("push", opt), b("push", opt);
  EXPECT_EQ(a.name(), "metaworld/push");
  auto oa = a.reset(11), ob = b.reset(11);
  ASSERT_EQ(oa.point_cloud.shape(), (forediff::Shape{512, 6}));
  ASSERT_EQ(oa.state.shape(), (forediff::Shape{9}));
  const auto& cmin = opt.cloud.crop_min;
  const auto& cmax = opt.cloud.crop_max;
  for (int t = 0; t < 6; ++t) {
    EXPECT_EQ(oa.point_cloud.to_vector(), ob.point_cloud.to_vector()) << t;
    EXPECT_EQ(oa.state.to_vector(), ob.state.to_vector()) << t;
    const float* p = oa.point_cloud.data();
    int inside = 0;
    for (int64_t i = 0; i < 512; ++i) {
      bool in = true;
      for (int k = 0; k < 6; ++k) ASSERT_TRUE(std::isfinite(p[i * 6 + k]));
      for (int k = 0; k < 3; ++k) in = in && p[i * 6 + k] > cmin[k] && p[i * 6 + k] < cmax[k];
      for (int k = 3; k < 6; ++k) in = in && p[i * 6 + k] >= 0 && p[i * 6 + k] <= 255;
      inside += in ? 1 : 0;
    }
    EXPECT_EQ(inside, 512) << "step " << t;  // push keeps > 512 points, so no zero padding
    const auto act = *a.expert_action();
    EXPECT_EQ(act, *b.expert_action());
    const auto sa = a.step(act), sb = b.step(act);
    EXPECT_EQ(sa.info.success, sb.info.success);
    EXPECT_FALSE(sa.done);
    EXPECT_EQ(sa.info.step, t + 1);
    oa = sa.observation;
    ob = sb.observation;
  }
  EXPECT_EQ(a.full_state(), b.full_state());
  // Another seed gives another episode.
  const auto oc = b.reset(12);
  EXPECT_NE(oc.point_cloud.to_vector(), a.reset(11).point_cloud.to_vector());
  EXPECT_EQ(a.last_frame().width, 128);
}

// DP3's wrapper sets the clip planes to znear 0.1 and zfar 1.5 (of the extent): the background (the
// skybox) then lies within 1.5 extents, not tens of metres away. DP3 stores data/depth bottom-up, like
// data/img.
TEST(MetaWorldEnv, ClipPlanesAndFrameRecordRowsAsDp3) {
  REQUIRE_ASSETS();
  mw::MetaWorldEnvOptions opt;
  opt.assets_dir = assets_dir();
  opt.num_points = 128;
  mw::MetaWorldEnv env("push", opt);
  env.reset(2);
  const mjModel* m = env.sim().scene().model();
  EXPECT_FLOAT_EQ(m->vis.map.znear, 0.1f);
  EXPECT_FLOAT_EQ(m->vis.map.zfar, 1.5f);
  const mw::Frame& f = env.last_frame();
  const double far = 1.5 * m->stat.extent;
  float deepest = 0;
  for (float d : f.depth) deepest = std::max(deepest, d);
  EXPECT_LE(deepest, far * 1.0001);
  EXPECT_GT(deepest, 0.5 * far);  // the background is in view
  const auto record = env.frame_record();
  ASSERT_TRUE(record.has_value());
  ASSERT_EQ(record->depth.size(), f.depth.size());
  const int64_t h = f.height, w = f.width;
  for (int64_t i = 0; i < h; ++i)
    for (int64_t j = 0; j < w; ++j) {
      ASSERT_EQ(record->depth[i * w + j], f.depth[(h - 1 - i) * w + j]) << i << "," << j;
      for (int c = 0; c < 3; ++c) ASSERT_EQ(record->image[(i * w + j) * 3 + c], f.rgb[((h - 1 - i) * w + j) * 3 + c]);
    }
  mw::MetaWorldEnvOptions bad = opt;
  bad.cloud.zfar = 0.05;
  EXPECT_NE(error_of([&] { mw::MetaWorldEnv e("push", bad); }).find("zfar"), std::string::npos);
}

// clouds = false (an image policy's evaluation): the same frames, bit for bit, and no cloud; the registry
// passes the option on.
TEST(MetaWorldEnv, FramesWithoutCloudsAreTheCloudsFrames) {
  REQUIRE_ASSETS();
  mw::MetaWorldEnvOptions opt;
  opt.assets_dir = assets_dir();
  opt.num_points = 128;
  mw::MetaWorldEnvOptions frames_only = opt;
  frames_only.clouds = false;
  mw::MetaWorldEnv with("reach", opt), without("reach", frames_only);
  auto ow = with.reset(5), oo = without.reset(5);
  for (int t = 0; t < 3; ++t) {
    EXPECT_TRUE(ow.point_cloud.defined());
    EXPECT_FALSE(oo.point_cloud.defined()) << t;
    EXPECT_EQ(ow.state.to_vector(), oo.state.to_vector()) << t;
    const auto rw = with.frame_record(), ro = without.frame_record();
    ASSERT_TRUE(rw && ro);
    EXPECT_EQ(rw->image, ro->image) << t;
    EXPECT_EQ(rw->depth, ro->depth) << t;
    const auto act = *with.expert_action();
    ow = with.step(act).observation, oo = without.step(act).observation;
  }
  mw::register_metaworld_envs(assets_dir());
  forediff::EnvOptions eo;
  eo.num_points = 128;
  eo.clouds = false;
  auto env = forediff::make_env("metaworld/reach", eo);
  EXPECT_FALSE(env->reset(5).point_cloud.defined());
  mw::MetaWorldEnv reference("reach", opt);
  reference.reset(5);
  ASSERT_TRUE(env->frame_record().has_value());
  EXPECT_EQ(env->frame_record()->image, reference.frame_record()->image);
}

TEST(MetaWorldEnv, EveryTaskRendersAFiniteCroppedCloud) {
  REQUIRE_ASSETS();
  mw::MetaWorldEnvOptions opt;
  opt.assets_dir = assets_dir();
  opt.num_points = 256;
  for (const auto& task : mw::task_names()) {
    mw::MetaWorldEnv env(task, opt);
    const auto o = env.reset(0);
    const auto full = env.renderer()->cropped_cloud(env.last_frame());
    EXPECT_GT(full.size(0), 256) << task;
    const float* p = o.point_cloud.data();
    for (int64_t i = 0; i < 256; ++i)
      for (int k = 0; k < 3; ++k) {
        ASSERT_TRUE(std::isfinite(p[i * 6 + k])) << task;
        EXPECT_GT(p[i * 6 + k], opt.cloud.crop_min[k]) << task;
        EXPECT_LT(p[i * 6 + k], opt.cloud.crop_max[k]) << task;
      }
  }
}

TEST(MetaWorldEnv, EpisodeEndsAt200StepsAndRegistryHook) {
  REQUIRE_ASSETS();
  mw::register_metaworld_envs(assets_dir());
  forediff::EnvOptions o;
  o.num_points = 0;
  auto env = forediff::make_env("metaworld/reach", o);
  EXPECT_EQ(env->max_episode_steps(), 200);
  EXPECT_EQ(env->action_dim(), 4);
  EXPECT_EQ(env->state_dim(), 9);
  auto obs = env->reset(0);
  EXPECT_FALSE(obs.point_cloud.defined());
  bool any = false;
  forediff::EnvStep s;
  for (int t = 0; t < 200; ++t) {
    s = env->step(*env->expert_action());
    any |= s.info.success;
    EXPECT_EQ(s.done, t == 199);
  }
  EXPECT_TRUE(any);
  EXPECT_THROW(env->step({0, 0, 0, 0}), forediff::Error);
}

TEST(MetaWorldBatch, ParallelMatchesSequential) {
  REQUIRE_ASSETS();
  mw::MetaWorldEnvOptions opt;
  opt.assets_dir = assets_dir();
  opt.num_points = 128;
  std::vector<uint64_t> seeds = {21, 22, 23};
  std::vector<std::vector<float>> par_clouds, seq_clouds;
  {
    forediff::ThreadCountGuard g(2);
    mw::MetaWorldBatch batch("pick-place", 3, opt);
    batch.reset(seeds);
    for (int t = 0; t < 4; ++t) {
      const auto steps = batch.step(batch.expert_actions());
      for (const auto& s : steps) par_clouds.push_back(s.observation.point_cloud.to_vector());
    }
  }
  std::vector<std::unique_ptr<mw::MetaWorldEnv>> envs;
  for (int i = 0; i < 3; ++i) {
    envs.push_back(std::make_unique<mw::MetaWorldEnv>("pick-place", opt));
    envs.back()->reset(seeds[i]);
  }
  for (int t = 0; t < 4; ++t)
    for (auto& e : envs) seq_clouds.push_back(e->step(*e->expert_action()).observation.point_cloud.to_vector());
  ASSERT_EQ(par_clouds.size(), seq_clouds.size());
  for (size_t i = 0; i < par_clouds.size(); ++i) EXPECT_EQ(par_clouds[i], seq_clouds[i]) << i;
}

#else  // MuJoCo (libmujoco-dev) or EGL was not found at configure time

TEST(MetaWorld, Skipped) {
  GTEST_SKIP() << "forediff was configured without MuJoCo/EGL (forediff::metaworld not built); "
                  "run scripts/install_deps.sh and re-run cmake";
}

#endif
