// The planned image encoders (infer/image_lowering.hpp) against the modules' own forward: robomimic's
// VisualCore (ResNet18Conv + SpatialSoftmax + Linear + ReLU) and the average-pooled ResNet18, float32,
// with random weights and norm parameters; on the panel kernels (where the CPU has AVX-512), the row
// kernels and the plain reference twin; 1 and 2 threads bitwise equal; no heap allocation per call;
// errors for images of the wrong shape.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "counting_allocator.hpp"
#include "forediff/core/threading.hpp"
#include "forediff/infer/image_lowering.hpp"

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

}  // namespace
}  // namespace forediff
