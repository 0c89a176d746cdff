// Tests of the built-in task suite (envs/): registry, determinism, observation shapes and ranges,
// simple physics, the experts' success rates, hand-made success and failure states per task, the DP3
// zarr demonstrations (read back with the zarr reader) and closed-loop evaluation of a tiny policy.
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <string>

#include <nlohmann/json.hpp>

#include "forediff/envs/rollout.hpp"
#include "forediff/infer/avx512_panels.hpp"
#include "forediff/io/zarr.hpp"
#include "forediff/models/checkpoint.hpp"
#include "tool_runner.hpp"

namespace fs = std::filesystem;
using namespace forediff;
using namespace forediff::envs;

namespace {

const std::vector<std::string> kTasks{"reach",     "push",  "pick-place", "pick-place-shelf",
                                      "push-wall", "stack", "peg-insert"};

fs::path temp_dir(const std::string& name) {
  const fs::path p =
      fs::temp_directory_path() / ("forediff_test_envs_" + name + "_" + std::to_string(::getpid()));
  fs::remove_all(p);
  fs::create_directories(p);
  return p;
}

using forediff_test::tool_path;

// The command's output, its exit status in `status`.
std::string run_command(const std::string& cmd, int& status) {
  const forediff_test::CommandResult r = forediff_test::run_command(cmd);
  status = r.status;
  return r.output;
}

template <class Task>
std::unique_ptr<Task> make_task(uint64_t seed) {
  EnvOptions o;
  o.num_points = 0;
  auto t = std::make_unique<Task>(o);
  t->reset(seed);
  return t;
}

// A user environment: any registered task with its episodes cut to `limit` steps.
class ShortEpisodes : public Env {
 public:
  ShortEpisodes(std::unique_ptr<Env> inner, int64_t limit) : inner_(std::move(inner)), limit_(limit) {}
  std::string name() const override { return inner_->name() + "-short"; }
  EnvObservation reset(uint64_t seed) override {
    steps_ = 0;
    return inner_->reset(seed);
  }
  EnvStep step(const std::vector<float>& action) override {
    EnvStep r = inner_->step(action);
    r.done = r.done || ++steps_ >= limit_;
    return r;
  }
  int64_t action_dim() const override { return inner_->action_dim(); }
  int64_t state_dim() const override { return inner_->state_dim(); }
  int64_t num_points() const override { return inner_->num_points(); }
  int64_t max_episode_steps() const override { return limit_; }
  void set_render_cloud(bool on) override { inner_->set_render_cloud(on); }

 private:
  std::unique_ptr<Env> inner_;
  int64_t limit_;
  int64_t steps_ = 0;
};

}  // namespace

TEST(Envs, RegistryListsTheSuiteAndRejectsUnknownNames) {
  const auto names = env_names();
  for (const auto& t : kTasks) EXPECT_NE(std::find(names.begin(), names.end(), t), names.end()) << t;
  EXPECT_EQ(env_entry("reach").tier, "easy");
  EXPECT_EQ(env_entry("pick-place").tier, "medium");
  EXPECT_EQ(env_entry("stack").tier, "hard");
  EXPECT_THROW(make_env("no-such-task"), Error);
  EnvOptions bad;
  bad.num_points = -1;
  EXPECT_THROW(make_env("reach", bad), Error);
  auto env = make_env("push");
  env->reset(0);
  EXPECT_THROW(env->step({0.f, 0.f, 0.f}), Error);
}

TEST(Envs, UserEnvironmentsCanBeRegistered) {
  register_env(
      "test-reach-copy", [](const EnvOptions& o) { return std::make_unique<ReachTask>(o); }, "easy");
  auto env = make_env("test-reach-copy");
  EXPECT_EQ(env->name(), "reach");
  EXPECT_EQ(env->reset(3).state.numel(), 9);
}

TEST(Envs, SameSeedGivesIdenticalTrajectories) {
  for (const auto& task : kTasks) {
    EnvOptions o;
    o.num_points = 64;
    o.noise_std = 0.002;
    auto a = make_env(task, o), b = make_env(task, o);
    EnvObservation oa = a->reset(11), ob = b->reset(11);
    ASSERT_EQ(oa.point_cloud.to_vector(), ob.point_cloud.to_vector()) << task;
    auto c = make_env(task, o);
    EXPECT_NE(c->reset(12).state.to_vector(), oa.state.to_vector())
        << task << ": seeds 11 and 12 start alike";
    for (int t = 0; t < 40; ++t) {
      const auto act = *a->expert_action();
      ASSERT_EQ(act, *b->expert_action());
      // Skipping the cloud on some steps must not change later clouds.
      b->set_render_cloud(t % 3 == 0 || t == 39);
      const EnvStep ra = a->step(act), rb = b->step(act);
      ASSERT_EQ(ra.observation.state.to_vector(), rb.observation.state.to_vector()) << task << " step " << t;
      ASSERT_EQ(ra.reward, rb.reward);
      ASSERT_EQ(ra.done, rb.done);
      if (rb.observation.point_cloud.defined()) {
        ASSERT_EQ(ra.observation.point_cloud.to_vector(), rb.observation.point_cloud.to_vector())
            << task << " " << t;
      }
      if (ra.done) break;
    }
  }
}

TEST(Envs, ObservationsHaveDp3ShapesAndFiniteCloudsInsideTheWorkspace) {
  for (const auto& task : kTasks) {
    EnvOptions o;
    o.num_points = 256;
    auto env = make_env(task, o);
    EXPECT_EQ(env->action_dim(), 4);
    EXPECT_EQ(env->state_dim(), 9);
    EXPECT_GE(env->max_episode_steps(), 100);
    EXPECT_LE(env->max_episode_steps(), 200);
    EnvObservation ob = env->reset(7);
    for (int t = 0; t < 60; ++t) {
      ASSERT_EQ(ob.point_cloud.shape(), Shape({256, 6})) << task;
      ASSERT_EQ(ob.state.shape(), Shape({9})) << task;
      const auto pc = ob.point_cloud.to_vector();
      int64_t zero_rows = 0;
      for (int64_t n = 0; n < 256; ++n) {
        const float* p = pc.data() + n * 6;
        for (int c = 0; c < 6; ++c) ASSERT_TRUE(std::isfinite(p[c])) << task;
        ASSERT_GE(p[0], -0.35f);
        ASSERT_LE(p[0], 0.35f);
        ASSERT_GE(p[1], -0.35f);
        ASSERT_LE(p[1], 0.35f);
        ASSERT_GE(p[2], -1e-4f);
        ASSERT_LE(p[2], 0.45f);
        for (int c = 3; c < 6; ++c) ASSERT_TRUE(p[c] >= 0 && p[c] <= 255);
        if (p[0] == 0 && p[1] == 0 && p[2] == 0) ++zero_rows;
      }
      EXPECT_EQ(zero_rows, 0) << task << ": too few visible points";
      // state: tcp, right finger, left finger; the fingers straddle the tcp along y.
      const auto s = ob.state.to_vector();
      EXPECT_FLOAT_EQ(s[0], s[3]);
      EXPECT_FLOAT_EQ(s[2], s[8]);
      EXPECT_GT(s[4], s[1]);
      EXPECT_LT(s[7], s[1]);
      EnvStep r = env->step(*env->expert_action());
      ob = r.observation;
    }
  }
  EnvOptions none;
  none.num_points = 0;
  EXPECT_FALSE(make_env("push", none)->reset(0).point_cloud.defined());
}

TEST(Envs, HiddenSurfacesAreNotSampled) {
  // A block directly between the camera and another block hides the far block's facing side.
  Scene s;
  s.gripper.tcp = Vec3(-0.25, -0.25, 0.3);
  const Vec3 far(0, 0, 0.02), cam = s.camera;
  const Vec3 dir = (cam - far) * (1.0 / (cam - far).norm());
  s.objects.push_back(Object{Solid::box(far, Vec3(0.02, 0.02, 0.02)), Rgb{255, 0, 0}});
  s.objects.push_back(Object{Solid::box(far + dir * 0.2, Vec3(0.06, 0.06, 0.06)), Rgb{0, 0, 255}});
  Generator g(0);
  const auto pc = s.point_cloud(512, 0.0, g).to_vector();
  int red = 0, blue = 0;
  for (int n = 0; n < 512; ++n) {
    red += pc[n * 6 + 3] == 255;
    blue += pc[n * 6 + 5] == 255;
  }
  EXPECT_EQ(red, 0);
  EXPECT_GT(blue, 100);
}

TEST(Envs, PhysicsPushGraspCarryAndDrop) {
  Scene s;
  s.objects.push_back(Object{Solid::box(Vec3(0, 0, 0.02), Vec3(0.02, 0.02, 0.02))});
  // Closed fingers at table height pushed in +x move the block.
  s.gripper.tcp = Vec3(-0.06, 0, 0.02);
  for (int t = 0; t < 8; ++t) s.step({0, 0, 0, 1});
  for (int t = 0; t < 10; ++t) s.step({1, 0, 0, 1});
  EXPECT_GT(s.objects[0].solid.center.x, 0.03);
  EXPECT_NEAR(s.objects[0].solid.center.y, 0, 1e-9);
  // Opening, moving over the block and closing grasps it; lifting carries it.
  const Vec3 c = s.objects[0].solid.center;
  for (int t = 0; t < 10; ++t) s.step({0, 0, 1, -1});
  s.gripper.tcp = Vec3(c.x, c.y + 0.005, 0.12);
  for (int t = 0; t < 12; ++t) s.step({0, 0, -1, -1});
  EXPECT_NEAR(s.gripper.tcp.z, 0.02, 1e-9);
  for (int t = 0; t < 6; ++t) s.step({0, 0, 0, 1});
  EXPECT_EQ(s.gripper.held, 0);
  EXPECT_NEAR(s.gripper.width, 0.04, 1e-9);
  for (int t = 0; t < 8; ++t) s.step({0, 0, 1, 1});
  EXPECT_NEAR(s.objects[0].solid.zmin(), 0.08, 1e-6);
  // Released, it falls back onto the table.
  for (int t = 0; t < 30; ++t) s.step({0, 0, 0, -1});
  EXPECT_EQ(s.gripper.held, -1);
  EXPECT_NEAR(s.objects[0].solid.zmin(), 0, 1e-9);
  EXPECT_TRUE(s.resting(0));
  // A wall stops the hand.
  s.statics.push_back(StaticBody{Solid::box(Vec3(0, 0.15, 0.1), Vec3(0.2, 0.01, 0.1))});
  s.gripper.tcp = Vec3(-0.1, 0.05, 0.05);
  for (int t = 0; t < 20; ++t) s.step({0, 1, 0, -1});
  EXPECT_LT(s.gripper.tcp.y + 0.05, 0.14 + 1e-6);
}

TEST(Envs, ExpertsSucceedInAtLeast90PercentOf50SeededEpisodes) {
  for (const auto& task : kTasks) {
    EnvOptions o;
    o.num_points = 0;
    auto env = make_env(task, o);
    int ok = 0;
    for (uint64_t seed = 0; seed < 50; ++seed) {
      env->reset(1000 + seed);
      for (int64_t t = 0; t < env->max_episode_steps(); ++t) {
        const EnvStep r = env->step(*env->expert_action());
        if (r.info.success) {
          ++ok;
          break;
        }
        if (r.done) break;
      }
    }
    EXPECT_GE(ok, 45) << task << ": expert solved " << ok << " of 50";
  }
}

TEST(Envs, InitialStatesAreNotAlreadySolved) {
  for (const auto& task : kTasks) {
    EnvOptions o;
    o.num_points = 0;
    auto env = make_env(task, o);
    for (uint64_t seed = 0; seed < 20; ++seed) {
      env->reset(seed);
      EXPECT_FALSE(env->step({0, 0, 0, -1}).info.success) << task << " seed " << seed;
    }
  }
}

TEST(Envs, SuccessRulesOnHandMadeStates) {
  {
    auto t = make_task<ReachTask>(1);
    t->mutable_scene().gripper.tcp = t->goal() + Vec3(0.01, 0, 0.005);
    EXPECT_TRUE(t->success());
    t->mutable_scene().gripper.tcp = t->goal() + Vec3(0.02, 0.01, 0);
    EXPECT_FALSE(t->success());
  }
  {
    auto t = make_task<PushTask>(1);
    auto& o = t->mutable_scene().objects[0].solid;
    o.center = Vec3(t->goal().x + 0.02, t->goal().y, 0.02);
    EXPECT_TRUE(t->success());
    o.center = Vec3(t->goal().x + 0.04, t->goal().y, 0.02);
    EXPECT_FALSE(t->success());
  }
  {
    auto t = make_task<PickPlaceTask>(2);
    Scene& s = t->mutable_scene();
    s.objects[0].solid.center = Vec3(t->goal().x, t->goal().y - 0.02, 0.02);
    EXPECT_TRUE(t->success());
    s.objects[0].solid.center.z = 0.1;  // above the goal, not put down
    EXPECT_FALSE(t->success());
    s.objects[0].solid.center.z = 0.02;
    s.gripper.held = 0;  // still held
    EXPECT_FALSE(t->success());
  }
  {
    auto t = make_task<PickPlaceShelfTask>(3);
    Scene& s = t->mutable_scene();
    s.objects[0].solid.center = Vec3(t->goal().x, t->goal().y, PickPlaceShelfTask::kShelfTop + 0.02);
    EXPECT_TRUE(t->success());
    s.objects[0].solid.center.z = 0.02;  // under the shelf, on the table
    EXPECT_FALSE(t->success());
  }
  {
    auto t = make_task<PushWallTask>(4);
    auto& o = t->mutable_scene().objects[0].solid;
    const Vec3 start = o.center;
    o.center = Vec3(t->goal().x, t->goal().y + 0.01, 0.02);
    EXPECT_TRUE(t->success());
    o.center = start;
    EXPECT_FALSE(t->success());
  }
  {
    auto t = make_task<StackTask>(5);
    Scene& s = t->mutable_scene();
    const Vec3 b = s.objects[1].solid.center;
    s.objects[0].solid.center = Vec3(b.x + 0.01, b.y, 0.07);
    EXPECT_TRUE(t->success());
    s.objects[0].solid.center = Vec3(b.x + 0.06, b.y, 0.02);  // beside it
    EXPECT_FALSE(t->success());
    s.objects[0].solid.center = Vec3(b.x + 0.03, b.y, 0.07);  // on it, but too far off centre
    EXPECT_FALSE(t->success());
  }
  {
    auto t = make_task<PegInsertTask>(6);
    Scene& s = t->mutable_scene();
    s.objects[0].solid.center = Vec3(t->hole().x + 0.005, t->hole().y, 0.04);
    EXPECT_TRUE(t->success());
    s.objects[0].solid.center = Vec3(t->hole().x + 0.03, t->hole().y, 0.07);  // resting on the frame
    EXPECT_FALSE(t->success());
  }
}

TEST(Envs, DemonstrationsRoundTripThroughDp3Zarr) {
  const fs::path dir = temp_dir("demos");
  const DemoSet d = collect_demonstrations("push", 2, 128, 3);
  ASSERT_EQ(d.episode_ends.size(), 2u);
  const std::string path = (dir / "push.zarr").string();
  write_dp3_zarr(path, d);
  write_dp3_zarr(path, d);  // an existing store is replaced
  const ZarrGroup g = ZarrGroup::open(path);
  const ZarrArray pc = g.array("data/point_cloud"), st = g.array("data/state"), ac = g.array("data/action"),
                  ends = g.array("meta/episode_ends");
  const int64_t T = d.frames();
  EXPECT_EQ(pc.shape(), Shape({T, 128, 6}));
  EXPECT_EQ(pc.chunks(), Shape({100, 128, 6}));
  EXPECT_EQ(pc.dtype(), DType::F32);
  EXPECT_EQ(st.shape(), Shape({T, 9}));
  EXPECT_EQ(ac.shape(), Shape({T, 4}));
  EXPECT_EQ(ends.dtype(), DType::I64);
  EXPECT_EQ(pc.compressor().id, "blosc");
  EXPECT_EQ(pc.compressor().cname, "zstd");
  EXPECT_EQ(pc.compressor().clevel, 3);
  EXPECT_EQ(pc.compressor().shuffle, 1);
  EXPECT_EQ(pc.read<float>().to_vector(), d.point_cloud);
  EXPECT_EQ(st.read<float>().to_vector(), d.state);
  EXPECT_EQ(ac.read<float>().to_vector(), d.action);
  EXPECT_EQ(ends.read<int64_t>().to_vector(), d.episode_ends);
  // The recorded actions replay the episode to success.
  auto env = make_env("push", EnvOptions{0, 0.0});
  env->reset(d.seeds[0]);
  bool ok = false;
  for (int64_t t = 0; t < d.episode_ends[0]; ++t)
    ok = env->step({d.action[t * 4], d.action[t * 4 + 1], d.action[t * 4 + 2], d.action[t * 4 + 3]})
             .info.success;
  EXPECT_TRUE(ok);
  // A folder that is not a zarr group is refused.
  fs::create_directories(dir / "other");
  std::ofstream(dir / "other" / "keep.txt") << "x";
  EXPECT_THROW(write_dp3_zarr((dir / "other").string(), d), Error);
  EXPECT_TRUE(fs::exists(dir / "other" / "keep.txt"));

  const fs::path tool = tool_path("forediff-demos");
  if (fs::exists(tool)) {
    int status = 0;
    const std::string out_path = (dir / "tool.zarr").string();
    const std::string out = run_command(
        tool.string() + " --task stack --episodes 2 --points 64 --seed 4 --out " + out_path + " 2>&1",
        status);
    ASSERT_EQ(status, 0) << out;
    const auto j = nlohmann::json::parse(out);
    EXPECT_EQ(j["episodes"], 2);
    const ZarrGroup tg = ZarrGroup::open(out_path);
    EXPECT_EQ(tg.array("meta/episode_ends").read<int64_t>().to_vector().back(), j["frames"].get<int64_t>());
    EXPECT_EQ(tg.array("data/point_cloud").shape()[1], 64);
    const std::string err = run_command(
        tool.string() + " --task nope --episodes 1 --points 8 --out " + out_path + "_x 2>&1", status);
    EXPECT_EQ(status, 2);
    EXPECT_NE(err.find("unknown task"), std::string::npos) << err;
  } else {
    std::fprintf(stderr, "note: %s not built; its command-line check was skipped\n", tool.c_str());
  }
  fs::remove_all(dir);
}

namespace {

// A tiny untrained DP3 policy for reach (2 observed steps, 4 executed per call), its normaliser fitted
// on a few expert frames of 32-point clouds.
std::unique_ptr<DiffusionPolicy<float>> tiny_reach_policy() {
  PolicyConfig cfg;
  cfg.policy = PolicyKind::kDp3;
  cfg.horizon = 8;
  cfg.n_obs_steps = 2;
  cfg.n_action_steps = 4;
  cfg.encoder_output_dim = 16;
  cfg.state_mlp_size = {16};
  cfg.down_dims = {16, 32};
  cfg.n_groups = 4;
  cfg.kernel_size = 3;
  cfg.diffusion_step_embed_dim = 8;
  cfg.num_inference_steps = 2;
  Generator gen(0);
  auto policy = std::make_unique<DiffusionPolicy<float>>(cfg, gen);
  const DemoSet d = collect_demonstrations("reach", 1, 32, 0);
  const int64_t T = d.frames();
  std::vector<float> xyz;
  for (int64_t i = 0; i < T * 32; ++i)
    xyz.insert(xyz.end(), d.point_cloud.begin() + i * 6, d.point_cloud.begin() + i * 6 + 3);
  policy->normalizer().fit("action", Tensor<float>::from_vector({T, 4}, d.action));
  policy->normalizer().fit("agent_pos", Tensor<float>::from_vector({T, 9}, d.state));
  policy->normalizer().fit("point_cloud", Tensor<float>::from_vector({T * 32, 3}, xyz));
  policy->eval();
  return policy;
}

// Reach with a scripted success signal: the success rule "holds" exactly at the steps in
// `success_steps` (1-based) and the episode runs to `limit` steps whatever happens, as MetaWorld's do.
// Records the episodes_before it was made with.
class ScriptedSuccess : public ShortEpisodes {
 public:
  ScriptedSuccess(const EnvOptions& o, std::vector<int64_t> success_steps, int64_t limit)
      : ShortEpisodes(make_env("reach", o), limit), success_steps_(std::move(success_steps)) {
    made_with().push_back(o.episodes_before);
  }
  EnvObservation reset(uint64_t seed) override {
    step_ = 0;
    return ShortEpisodes::reset(seed);
  }
  EnvStep step(const std::vector<float>& action) override {
    EnvStep r = ShortEpisodes::step(action);
    ++step_;
    r.info.success = std::find(success_steps_.begin(), success_steps_.end(), step_) != success_steps_.end();
    r.done = step_ >= max_episode_steps();
    return r;
  }
  static std::vector<int64_t>& made_with() {
    static std::vector<int64_t> v;
    return v;
  }

 private:
  std::vector<int64_t> success_steps_;
  int64_t step_ = 0;
};

}  // namespace

TEST(Envs, EvaluationCountsSuccessAsDp3sRunner) {
  const auto policy = tiny_reach_policy();
  // n_obs_steps 2, n_action_steps 4: chunks are steps 1-4, 5-8, ...; DP3 reads steps 3-4, 7-8, ...
  auto rate = [&](std::vector<int64_t> steps, SuccessCounting counting, int64_t limit = 12) {
    register_env("test-scripted-success", [steps, limit](const EnvOptions& eo) {
      return std::make_unique<ScriptedSuccess>(eo, steps, limit);
    });
    EvalOptions o;
    o.episodes = 2;
    o.num_points = 32;
    o.success_counting = counting;
    return evaluate_policy(*policy, "test-scripted-success", o);
  };
  const SuccessCounting dp3 = SuccessCounting::kLastObservedSteps, any = SuccessCounting::kAnyStep;
  // A success that holds only in the first steps of chunks is not counted by default.
  EXPECT_EQ(rate({1, 2, 5, 6, 9}, dp3).success_rate, 0.0);
  EXPECT_EQ(rate({1, 2, 5, 6, 9}, any).success_rate, 1.0);
  // One in the last two steps of a chunk is, and the episode stops there.
  const EvalResult late = rate({7}, dp3);
  EXPECT_EQ(late.success_rate, 1.0);
  EXPECT_EQ(late.lengths, (std::vector<int64_t>{8, 8}));
  EXPECT_EQ(rate({4}, dp3).success_rate, 1.0);
  // An episode that ends inside a chunk: its last steps are the observed ones.
  EXPECT_EQ(rate({9}, dp3, 10).success_rate, 1.0);
  // Without a success the episode runs to its limit.
  EXPECT_EQ(rate({}, dp3).lengths, (std::vector<int64_t>{12, 12}));
}

TEST(Envs, EvaluationReusesOneEnvironmentHistoryByDefault) {
  const auto policy = tiny_reach_policy();
  register_env("test-scripted-success", [](const EnvOptions& eo) {
    return std::make_unique<ScriptedSuccess>(eo, std::vector<int64_t>{}, 4);
  });
  EvalOptions o;
  o.episodes = 3;
  o.num_points = 32;
  ScriptedSuccess::made_with().clear();
  evaluate_policy(*policy, "test-scripted-success", o);
  // Episode i runs on an environment that has been through i episodes, as DP3's one reused environment.
  EXPECT_EQ(ScriptedSuccess::made_with(), (std::vector<int64_t>{0, 1, 2}));
  ScriptedSuccess::made_with().clear();
  o.reuse_environment = false;
  evaluate_policy(*policy, "test-scripted-success", o);
  EXPECT_EQ(ScriptedSuccess::made_with(), (std::vector<int64_t>{0, 0, 0}));
  EnvOptions bad;
  bad.episodes_before = -1;
  EXPECT_THROW(make_env("reach", bad), Error);
}

TEST(Envs, ClosedLoopEvaluationOfATinyRandomPolicy) {
  const auto owned = tiny_reach_policy();
  const DiffusionPolicy<float>& policy = *owned;

  register_env("test-reach-short", [](const EnvOptions& eo) {
    return std::make_unique<ShortEpisodes>(make_env("reach", eo), 24);
  });
  EvalOptions o;
  o.episodes = 3;
  o.seed = 5;
  o.num_points = 32;
  const EvalResult r = evaluate_policy(policy, "test-reach-short", o);
  EXPECT_EQ(r.episodes, 3);
  EXPECT_GE(r.success_rate, 0.0);
  EXPECT_LE(r.success_rate, 1.0);
  ASSERT_FALSE(r.predict_ms.empty());
  EXPECT_EQ(r.predict_batch.front(), 3);
  for (size_t k = 1; k < r.predict_batch.size(); ++k) EXPECT_LE(r.predict_batch[k], r.predict_batch[k - 1]);
  for (int64_t len : r.lengths) {
    EXPECT_GE(len, 1);
    EXPECT_LE(len, 24);
  }
  // Deterministic given the seed.
  const EvalResult again = evaluate_policy(policy, "test-reach-short", o);
  EXPECT_EQ(again.lengths, r.lengths);
  EXPECT_EQ(again.successes, r.successes);

  const fs::path dir = temp_dir("eval");
  const std::string ckpt = (dir / "tiny.safetensors").string();
  save_policy_checkpoint(ckpt, policy, {{"train_num_points", "32"}});
  const fs::path tool = tool_path("forediff-eval");
  if (fs::exists(tool)) {
    int status = 0;
    const std::string out = run_command(
        tool.string() + " --checkpoint " + ckpt + " --task reach --episodes 1 --seed 1 --threads 1 2>&1",
        status);
    ASSERT_EQ(status, 0) << out;
    const auto j = nlohmann::json::parse(out);
    EXPECT_EQ(j["episodes"], 1);
    EXPECT_EQ(j["num_points"], 32);
    EXPECT_TRUE(j["success_rate"].is_number());
    EXPECT_TRUE(j["mean_episode_length"].is_number());
    EXPECT_GT(j["ms_per_predict_median"].get<double>(), 0.0);
    EXPECT_EQ(j["train_num_points"], 32);
    EXPECT_EQ(j["success_counting"], "last_observed_steps");
    // The cloud size: --points, else the checkpoint's eval_num_points, else (no task size for reach) the
    // training size; files of earlier versions name the training size num_points.
    auto points_of = [&](const std::string& file, const std::string& extra) {
      const std::string o = run_command(tool.string() + " --checkpoint " + file +
                                            " --task reach --episodes 1 --seed 1 --threads 1 " + extra + " 2>&1",
                                        status);
      EXPECT_EQ(status, 0) << o;
      return status == 0 ? nlohmann::json::parse(o)["num_points"].get<int64_t>() : -1;
    };
    EXPECT_EQ(points_of(ckpt, "--points 16"), 16);
    const std::string both = (dir / "both.safetensors").string(), legacy = (dir / "legacy.safetensors").string();
    save_policy_checkpoint(both, policy, {{"train_num_points", "32"}, {"eval_num_points", "24"}});
    save_policy_checkpoint(legacy, policy, {{"num_points", "40"}});
    EXPECT_EQ(points_of(both, ""), 24);
    EXPECT_EQ(points_of(legacy, ""), 40);
    const std::string bad_rule = run_command(
        tool.string() + " --checkpoint " + ckpt + " --task reach --episodes 1 --success-counting often 2>&1", status);
    EXPECT_EQ(status, 2) << bad_rule;
    EXPECT_NE(bad_rule.find("any_step"), std::string::npos) << bad_rule;
    const std::string err =
        run_command(tool.string() + " --checkpoint " + ckpt + " --task nope --episodes 1 2>&1", status);
    EXPECT_EQ(status, 2) << err;
    const std::string bad_weights = run_command(
        tool.string() + " --checkpoint " + ckpt + " --task reach --episodes 1 --weights int4 2>&1", status);
    EXPECT_EQ(status, 2) << bad_weights;
    EXPECT_NE(bad_weights.find("--weights"), std::string::npos) << bad_weights;
    // The bf16-column mode runs an episode on whichever engine this machine has.
    for (const auto t : {forediff::infer::WeightType::kBFloat16Amx, forediff::infer::WeightType::kBFloat16Avx512}) {
      if (!forediff::infer::weight_type_supported(t)) continue;
      const std::string name = forediff::infer::weight_type_name(t);
      const std::string out = run_command(tool.string() + " --checkpoint " + ckpt +
                                              " --task reach --episodes 1 --seed 1 --threads 1 --weights " + name +
                                              " 2>&1",
                                          status);
      ASSERT_EQ(status, 0) << out;
      EXPECT_EQ(nlohmann::json::parse(out)["weights"], name);
    }
  } else {
    std::fprintf(stderr, "note: %s not built; its command-line check was skipped\n", tool.c_str());
  }
  fs::remove_all(dir);
}
