// The planned image encoders (infer/image_lowering.hpp) against the modules' own forward: robomimic's
// VisualCore (ResNet18Conv + SpatialSoftmax + Linear + ReLU) and the average-pooled ResNet18, float32,
// with random weights and norm parameters; on the panel kernels (where the CPU has AVX-512), the row
// kernels and the plain reference twin; 1 and 2 threads bitwise equal; no heap allocation per call;
// errors for images of the wrong shape. Then the whole image policy on the planned path
// (infer::InferencePlan) against its predict_action, with both encoders and two cameras.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "counting_allocator.hpp"
#include "error_text.hpp"
#include "forediff/core/threading.hpp"
#include "forediff/infer/image_lowering.hpp"
#include "forediff/infer/plan.hpp"
#include "forediff/models/predict_checks.hpp"

namespace forediff {
namespace {

using infer::FmaKernels;
using infer::ImageEncoderPlan;
using infer::ImageShape;

// Every parameter perturbed at random (the norms' weights and biases too, so the norm passes are tested
// beyond their initial 1 and 0).
template <class M>
void randomize(M& m, uint64_t seed) {
  Generator gen(seed);
  for (auto& [name, p] : m.named_parameters()) {
    Tensor<float>& v = p.value();
    const Tensor<float> r = Tensor<float>::randn(v.shape(), gen);
    const float spread = v.dim() == 1 ? 0.3f : 0.05f;  // norm weights and biases, and the layers' biases
    for (int64_t i = 0; i < v.numel(); ++i) v.data()[i] += spread * r.data()[i];
  }
}

double relative_max_error(const Tensor<float>& got, const Tensor<float>& want) {
  EXPECT_EQ(got.shape(), want.shape());
  double err = 0, scale = 0;
  for (int64_t i = 0; i < want.numel(); ++i) {
    err = std::max(err, static_cast<double>(std::fabs(got.data()[i] - want.data()[i])));
    scale = std::max(scale, static_cast<double>(std::fabs(want.data()[i])));
  }
  return err / std::max(scale, 1e-30);
}

std::vector<FmaKernels> kernel_choices() {
  std::vector<FmaKernels> k{FmaKernels::kRows};
  if (infer::avx512_features().foundation) k.push_back(FmaKernels::kPanels);
  return k;
}

TEST(ImagePlan, VisualCoreMatchesModuleForward) {
  Generator gen(3);
  VisualCoreOptions vo;  // 76 x 76, 32 keypoints, 64 features
  VisualCore<float> core(vo, gen);
  randomize(core, 11);
  core.eval();
  const Tensor<float> images = Tensor<float>::rand({2, 3, 76, 76}, gen, -1.0f, 1.0f);
  const Tensor<float> want = relu(core.forward(Variable<float>(images))).value().contiguous();
  const ImageShape in{2, 3, 76, 76};
  for (FmaKernels k : kernel_choices()) {
    ImageEncoderPlan one(core, in, /*feature_relu=*/true, 1, k);
    const Tensor<float> got = one.forward(images).clone();
    const double err = relative_max_error(got, want);
    std::printf("[ plan ] VisualCore 2 x 76 x 76, %s kernels: max error %.2e of the feature scale\n",
                infer::fma_kernels_name(k), err);
    EXPECT_LE(err, 1e-4) << infer::fma_kernels_name(k);
    ImageEncoderPlan two(core, in, true, 2, k);
    EXPECT_EQ(two.forward(images).to_vector(), got.to_vector()) << "1 and 2 threads differ";
  }
  ImageEncoderPlan reference(core, in, true, 1, FmaKernels::kRows, /*reference=*/true);
  EXPECT_LE(relative_max_error(reference.forward(images), want), 1e-4);
  // Without the feature activation the Linear's outputs come back as they are.
  ImageEncoderPlan raw(core, in, false, 1);
  EXPECT_LE(
      relative_max_error(raw.forward(images), core.forward(Variable<float>(images)).value().contiguous()),
      1e-4);
}

TEST(ImagePlan, AveragePooledResNetMatchesModuleForward) {
  Generator gen(5);
  ResNet18<float> net(ResNet18Options{}, gen);
  randomize(net, 13);
  net.eval();
  const Tensor<float> images = Tensor<float>::rand({3, 3, 40, 36}, gen, -2.0f, 2.0f);
  const Tensor<float> want = net.forward(Variable<float>(images)).value().contiguous();
  for (FmaKernels k : kernel_choices()) {
    ImageEncoderPlan plan(net, ImageShape{3, 3, 40, 36}, 2, k);
    EXPECT_LE(relative_max_error(plan.forward(images), want), 1e-4) << infer::fma_kernels_name(k);
  }
}

TEST(ImagePlan, ForwardAllocatesNothing) {
  Generator gen(7);
  VisualCoreOptions vo;
  vo.height = vo.width = 36;
  VisualCore<float> core(vo, gen);
  const Tensor<float> images = Tensor<float>::rand({2, 3, 36, 36}, gen, -1.0f, 1.0f);
  for (FmaKernels k : kernel_choices()) {
    ImageEncoderPlan plan(core, ImageShape{2, 3, 36, 36}, true, 2, k);
    plan.forward(images);  // warm-up (starts the thread team)
    const long long before = g_allocations.load();
    for (int i = 0; i < 3; ++i) plan.forward(images);
    EXPECT_EQ(g_allocations.load() - before, 0) << infer::fma_kernels_name(k);
  }
  // The counter works: the module's forward allocates.
  const long long before = g_allocations.load();
  (void)core.forward(Variable<float>(images));
  EXPECT_GT(g_allocations.load() - before, 0);
}

TEST(ImagePlan, WrongImagesAreClearErrors) {
  Generator gen(9);
  VisualCoreOptions vo;
  vo.height = vo.width = 36;
  VisualCore<float> core(vo, gen);
  EXPECT_THROW(ImageEncoderPlan(core, ImageShape{2, 3, 40, 36}, true), Error);
  ImageEncoderPlan plan(core, ImageShape{2, 3, 36, 36}, true);
  try {
    plan.forward(Tensor<float>({1, 3, 36, 36}));
    FAIL() << "no error";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("must be a contiguous [2, 3, 36, 36]"), std::string::npos)
        << e.what();
  }
}

// ---- the whole image policy on the planned path ----

// A small image policy, by default with two cameras given out of name order ("wrist" before "image":
// robomimic keeps the order, the average-pooling encoder sorts), 40 x 40 images cropped to 36, a
// two-level U-Net, 4 DDIM steps; every parameter perturbed.
std::unique_ptr<DiffusionPolicy<float>> image_policy(const std::string& encoder,
                                                     const std::vector<std::string>& cameras = {"wrist",
                                                                                                "image"},
                                                     uint64_t seed = 1) {
  nlohmann::json image{
      {"keys", cameras}, {"shape", {3, 40, 40}}, {"crop_shape", {36, 36}}, {"encoder", encoder}};
  if (encoder == "robomimic") image["num_kp"] = 8, image["feature_dim"] = 16;
  const nlohmann::json j{{"policy", "image"},
                         {"horizon", 8},
                         {"n_obs_steps", 2},
                         {"n_action_steps", 4},
                         {"action_dim", 3},
                         {"state_dim", 5},
                         {"down_dims", {16, 32}},
                         {"kernel_size", 3},
                         {"n_groups", 4},
                         {"diffusion_step_embed_dim", 16},
                         {"num_inference_steps", 4},
                         {"noise_scheduler", {{"type", "ddim"}}},
                         {"image", image}};
  Generator gen(seed);
  auto p = std::make_unique<DiffusionPolicy<float>>(PolicyConfig::from_json(j), gen);
  randomize(*p, seed + 1);
  Generator data(seed + 7);
  p->normalizer().fit("action", Tensor<float>::randn({32, 3}, data, 0.2f, 2.0f));
  p->normalizer().fit("agent_pos", Tensor<float>::randn({32, 5}, data, -0.5f, 1.5f));
  p->eval();
  return p;
}

// Observations of `batch` elements with `frames` frames (the plan reads the first n_obs_steps), pixel
// values in [0, 255].
Observation<float> image_observation(int64_t batch, int64_t frames = 3, uint64_t seed = 3) {
  Generator gen(seed);
  Observation<float> obs;
  obs.agent_pos = Tensor<float>::randn({batch, frames, 5}, gen);
  for (const char* key : {"wrist", "image"}) {
    Tensor<float> img({batch, frames, 3, 40, 40});
    for (int64_t i = 0; i < img.numel(); ++i) img.data()[i] = static_cast<float>(gen.randint(0, 256));
    obs.images[key] = img;
  }
  return obs;
}

struct PlannedActions {
  std::vector<float> action, action_pred;
};
PlannedActions planned(const DiffusionPolicy<float>& p, const Observation<float>& obs,
                       const Tensor<float>& noise, infer::PlanOptions o) {
  infer::InferencePlan plan(p, o);
  SampleOptions<float> so;
  so.initial_noise = &noise;
  const PolicyOutput<float>& out = plan.predict(obs, so);
  return {out.action.to_vector(), out.action_pred.to_vector()};
}

double relative_max_error(const std::vector<float>& got, const Tensor<float>& want) {
  return relative_max_error(Tensor<float>::from_vector(want.shape(), got), want.contiguous());
}

class ImagePolicyPlan : public ::testing::TestWithParam<std::string> {};

// f32 within float rounding of the module forward on both kernel families and the reference twin, 1 and
// 2 threads bitwise equal; bf16 weights (the U-Net's; the encoder stays float32) within bf16's tolerance.
TEST_P(ImagePolicyPlan, MatchesModuleForward) {
  const auto p = image_policy(GetParam());
  const int64_t B = 2;
  const Observation<float> obs = image_observation(B);
  Generator gen(5);
  const Tensor<float> noise = Tensor<float>::randn({B, 8, 3}, gen);
  SampleOptions<float> so;
  so.initial_noise = &noise;
  const PolicyOutput<float> want = p->predict_action(obs, so);
  infer::PlanOptions o;
  o.batch = B;
  for (FmaKernels k : kernel_choices()) {
    SCOPED_TRACE(infer::fma_kernels_name(k));
    o.fma_kernels = k, o.threads = 1;
    const PlannedActions one = planned(*p, obs, noise, o);
    const double err = relative_max_error(one.action_pred, want.action_pred);
    std::printf("[ plan ] image policy (%s), %s kernels: max error %.2e of the action scale\n",
                GetParam().c_str(), infer::fma_kernels_name(k), err);
    EXPECT_LE(err, 1e-4);
    EXPECT_LE(relative_max_error(one.action, want.action), 1e-4);
    o.threads = 2;
    const PlannedActions two = planned(*p, obs, noise, o);
    EXPECT_EQ(two.action_pred, one.action_pred) << "1 and 2 threads differ";
    o.weights = infer::WeightType::kBFloat16;
    EXPECT_LE(relative_max_error(planned(*p, obs, noise, o).action_pred, want.action_pred), 5e-2);
    o.weights = infer::WeightType::kFloat32;
  }
  o.threads = 1, o.reference = true, o.fma_kernels = FmaKernels::kAuto;
  EXPECT_LE(relative_max_error(planned(*p, obs, noise, o).action_pred, want.action_pred), 1e-4);
}

// The tile layouts (bf16 and int8 columns) in the U-Net (the encoder, float32 in every mode, is the same
// lowering as above): the reference twin on any machine, each engine where this machine has it (1 and 2
// threads bitwise equal), a clear error where it has not.
TEST(ImagePolicyPlanModes, RunsInEveryWeightMode) {
  const auto p = image_policy("robomimic", {"image"});
  const Observation<float> obs = image_observation(1);
  Generator gen(6);
  const Tensor<float> noise = Tensor<float>::randn({1, 8, 3}, gen);
  SampleOptions<float> so;
  so.initial_noise = &noise;
  const PolicyOutput<float> want = p->predict_action(obs, so);
  for (infer::WeightType wt : {infer::WeightType::kBFloat16Amx, infer::WeightType::kBFloat16Avx512,
                               infer::WeightType::kInt8Amx, infer::WeightType::kInt8Vnni}) {
    SCOPED_TRACE(infer::weight_type_name(wt));
    const double tol = infer::int8_columns(wt) ? 1e-1 : 5e-2;
    infer::PlanOptions o;
    o.weights = wt, o.reference = true;
    EXPECT_LE(relative_max_error(planned(*p, obs, noise, o).action_pred, want.action_pred), tol);
    o.reference = false;
    if (!infer::weight_type_supported(wt)) {
      EXPECT_THROW(planned(*p, obs, noise, o), Error);
      continue;
    }
    o.threads = 1;
    const PlannedActions one = planned(*p, obs, noise, o);
    EXPECT_LE(relative_max_error(one.action_pred, want.action_pred), tol);
    o.threads = 2;
    EXPECT_EQ(planned(*p, obs, noise, o).action_pred, one.action_pred) << "1 and 2 threads differ";
  }
}

TEST_P(ImagePolicyPlan, PredictAllocatesNothing) {
  const auto p = image_policy(GetParam(), {"wrist"});
  const Observation<float> obs = image_observation(1);
  Generator gen(8);
  const Tensor<float> noise = Tensor<float>::randn({1, 8, 3}, gen);
  SampleOptions<float> so;
  so.initial_noise = &noise;
  so.generator = &gen;
  for (FmaKernels k : kernel_choices()) {
    infer::PlanOptions o;
    o.threads = 2, o.fma_kernels = k;
    infer::InferencePlan plan(*p, o);
    plan.predict(obs, so);  // warm-up (starts the thread team)
    const long long before = g_allocations.load();
    for (int i = 0; i < 2; ++i) plan.predict(obs, so);
    EXPECT_EQ(g_allocations.load() - before, 0) << infer::fma_kernels_name(k);
    EXPECT_GT(plan.action_flops(), 10 * plan.unet_flops() * 4) << "the encoder's FLOPs are counted";
  }
}

INSTANTIATE_TEST_SUITE_P(Encoders, ImagePolicyPlan, ::testing::Values("robomimic", "multi_image"),
                         [](const ::testing::TestParamInfo<std::string>& p) { return p.param; });

// Wrong observations are clear errors through the planned path, as through the module path: a missing
// camera, a camera of the wrong size or batch, and (at the trust boundary, check_observation, which
// forediff-infer runs before the plan) a NaN pixel.
TEST(ImagePolicyPlanErrors, WrongObservationsAreClearErrors) {
  const auto p = image_policy("robomimic");
  infer::PlanOptions o;
  o.batch = 2;
  infer::InferencePlan plan(*p, o);
  Generator gen(9);
  const Tensor<float> noise = Tensor<float>::randn({2, 8, 3}, gen);
  SampleOptions<float> so;
  so.initial_noise = &noise;
  Observation<float> missing = image_observation(2);
  missing.images.erase("wrist");
  const std::string m = forediff_test::error_of([&] { plan.predict(missing, so); });
  EXPECT_NE(m.find("no images 'wrist' (the policy's cameras: wrist, image)"), std::string::npos) << m;
  Observation<float> wrong = image_observation(2);
  wrong.images["image"] = Tensor<float>({2, 2, 3, 40, 39});
  const std::string w = forediff_test::error_of([&] { plan.predict(wrong, so); });
  EXPECT_NE(w.find("images 'image' [2, 2, 3, 40, 39] must be [2, >= 2, 3, 40, 40]"), std::string::npos) << w;
  const Observation<float> one = image_observation(1);
  EXPECT_NE(forediff_test::error_of([&] { plan.predict(one, so); }).find("agent_pos"), std::string::npos);
  Observation<float> nan = image_observation(2, 2);
  nan.images["image"].data()[17] = std::numeric_limits<float>::quiet_NaN();
  EXPECT_NE(forediff_test::error_of([&] {
              check_observation<float>(*p, nan, &noise, "obs");
            }).find("obs: images 'image'"),
            std::string::npos);
}

}  // namespace
}  // namespace forediff
