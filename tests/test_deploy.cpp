// The control-loop side (deploy/): the observation window, and PolicyRunner against the planned
// predict_action on the same observations, with no allocation per control step.
#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "counting_allocator.hpp"
#include "error_text.hpp"
#include "forediff/deploy/policy_runner.hpp"

namespace forediff {
namespace {

using deploy::ObservationHistory;
using deploy::PolicyRunner;
using deploy::RunnerOptions;

using forediff_test::error_of;

TEST(ObservationHistory, RepeatsTheFirstObservationThenSlides) {
  ObservationHistory h(3, 2, 1);
  EXPECT_TRUE(h.empty());
  const float s0[2] = {1, 2}, c0[1] = {10};
  h.push(s0, c0);
  EXPECT_EQ(std::vector<float>(h.states(), h.states() + 6), (std::vector<float>{1, 2, 1, 2, 1, 2}));
  EXPECT_EQ(std::vector<float>(h.clouds(), h.clouds() + 3), (std::vector<float>{10, 10, 10}));
  const float s1[2] = {3, 4}, c1[1] = {11};
  h.push(s1, c1);
  EXPECT_EQ(std::vector<float>(h.states(), h.states() + 6), (std::vector<float>{1, 2, 1, 2, 3, 4}));
  EXPECT_EQ(std::vector<float>(h.clouds(), h.clouds() + 3), (std::vector<float>{10, 10, 11}));
  h.reset();
  h.push(s1, c1);
  EXPECT_EQ(std::vector<float>(h.states(), h.states() + 6), (std::vector<float>{3, 4, 3, 4, 3, 4}));
  const float bad[2] = {0, std::numeric_limits<float>::quiet_NaN()};
  EXPECT_NE(error_of([&] { h.push(bad, c1); }).find("state value 1 is nan"), std::string::npos);
}

// A small DP3 policy whose normaliser covers xyz + rgb (as DP3 fits it) while its encoder reads xyz.
std::shared_ptr<DiffusionPolicy<float>> small_dp3() {
  PolicyConfig c = PolicyConfig::defaults_for(PolicyKind::kDp3);
  c.down_dims = {16, 32};
  c.diffusion_step_embed_dim = 16;
  c.encoder_output_dim = 16;
  c.state_mlp_size = {16, 16};
  c.num_inference_steps = 4;
  Generator gen(5);
  auto p = std::make_shared<DiffusionPolicy<float>>(c, gen);
  p->normalizer().fit("point_cloud", Tensor<float>::rand({64, 32, 6}, gen));
  p->normalizer().fit("agent_pos", Tensor<float>::randn({64, c.state_dim}, gen));
  p->normalizer().fit("action", Tensor<float>::randn({64, c.action_dim}, gen));
  return p;
}

struct Camera {
  int w = 24, h = 16;
  std::vector<float> depth;
  explicit Camera(uint32_t seed) {
    std::mt19937 g(seed);
    std::uniform_real_distribution<float> u(0.4f, 0.9f);
    for (int i = 0; i < w * h; ++i) depth.push_back(u(g));
  }
  vision::CameraFrame frame() const {
    vision::CameraFrame f;
    f.depth = vision::DepthImage::from_float(depth.data(), w, h);
    f.intrinsics = {w, h, 20, 20, 12, 8};
    return f;
  }
};

TEST(PolicyRunner, GivesThePlannedPolicysActionsOnItsObservationWindow) {
  const auto policy = small_dp3();
  const PolicyConfig& cfg = policy->config();
  RunnerOptions o;
  o.cloud.num_points = 32;
  o.seed = 11;
  PolicyRunner runner(policy, o);
  ASSERT_NE(runner.pipeline(), nullptr);
  EXPECT_EQ(runner.pipeline()->channels(), 3);  // the encoder reads xyz only
  const Camera a(1), b(2);
  const std::vector<float> s0(size_t(cfg.state_dim), 0.25f), s1(size_t(cfg.state_dim), -0.5f);
  runner.observe({a.frame()}, s0);
  runner.observe({b.frame()}, s1);
  const Tensor<float> got = runner.act().clone();
  ASSERT_EQ(got.shape(), Shape({cfg.n_action_steps, cfg.action_dim}));

  // The same window by hand: the pipeline's clouds with zero rgb, through a plan with the same noise stream.
  vision::CloudPipelineOptions co = o.cloud;
  co.color = false;
  vision::CloudPipeline pipe(co);
  const std::vector<float> ca = pipe.run({a.frame()}).to_vector(), cb = pipe.run({b.frame()}).to_vector();
  Observation<float> obs;
  obs.agent_pos = Tensor<float>({1, cfg.n_obs_steps, cfg.state_dim});
  obs.point_cloud = Tensor<float>::zeros({1, cfg.n_obs_steps, 32, 6});
  ASSERT_EQ(cfg.n_obs_steps, 2);
  for (int t = 0; t < 2; ++t) {
    const std::vector<float>& s = t == 0 ? s0 : s1;
    const std::vector<float>& c = t == 0 ? ca : cb;
    std::copy(s.begin(), s.end(), obs.agent_pos.data() + t * cfg.state_dim);
    for (int p = 0; p < 32; ++p)
      for (int k = 0; k < 3; ++k) obs.point_cloud.data()[(t * 32 + p) * 6 + k] = c[size_t(p * 3 + k)];
  }
  infer::PlanOptions po;
  po.num_points = 32;
  infer::InferencePlan plan(*policy, po);
  Generator gen(11);
  SampleOptions<float> so;
  so.generator = &gen;
  EXPECT_EQ(plan.predict(obs, so).action.to_vector(), got.to_vector());
  EXPECT_GT(runner.last_act_ms(), 0.0);
}

TEST(PolicyRunner, ControlStepsAllocateNothing) {
  const auto policy = small_dp3();
  RunnerOptions o;
  o.cloud.num_points = 32;
  o.cloud.voxel_size = 0.01;
  o.plan.threads = 2;
  PolicyRunner runner(policy, o);
  const Camera a(3);
  const std::vector<vision::CameraFrame> cams = {a.frame()};
  const std::vector<float> s(size_t(policy->config().state_dim), 0.1f);
  runner.observe(cams, s);
  runner.act();  // warm-up: the pipeline's buffers and the plan's thread team
  runner.observe(cams, s);
  const long long before = g_allocations.load();
  for (int i = 0; i < 3; ++i) {
    runner.observe(cams, s);
    runner.act();
  }
  EXPECT_EQ(g_allocations.load() - before, 0);
}

TEST(PolicyRunner, BadCallsGetNamedErrors) {
  const auto policy = small_dp3();
  RunnerOptions o;
  o.cloud.num_points = 32;
  PolicyRunner runner(policy, o);
  EXPECT_NE(error_of([&] { runner.act(); }).find("no observation yet"), std::string::npos);
  const Camera a(4);
  EXPECT_NE(error_of([&] {
              runner.observe({a.frame()}, {1, 2});
            }).find("the state has 2 values"),
            std::string::npos);
  const std::vector<float> s(size_t(policy->config().state_dim), 0.0f);
  EXPECT_NE(error_of([&] {
              runner.observe_cloud(Tensor<float>({32, 3}), s);
            }).find("must be [32, 6]"),
            std::string::npos);
  Tensor<float> cloud = Tensor<float>::zeros({32, 6});
  cloud.data()[7] = std::numeric_limits<float>::infinity();
  EXPECT_NE(error_of([&] { runner.observe_cloud(cloud, s); }).find("cloud"), std::string::npos);
  EXPECT_NE(error_of([&] { PolicyRunner r(nullptr, o); }).find("no policy"), std::string::npos);
  // The image policy observes camera images, not the runner's clouds: refused by name.
  Generator gen(2);
  const auto image = std::make_shared<DiffusionPolicy<float>>(
      PolicyConfig::from_json({{"policy", "image"},
                               {"down_dims", {16, 32}},
                               {"n_groups", 4},
                               {"diffusion_step_embed_dim", 8},
                               {"image", {{"shape", {3, 40, 40}}, {"crop_shape", {36, 36}}}}}),
      gen);
  EXPECT_NE(error_of([&] { PolicyRunner r(image, o); }).find("policy 'image' observes camera images"),
            std::string::npos);
}

}  // namespace
}  // namespace forediff
