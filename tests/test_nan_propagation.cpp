// NaN must travel through the network as in PyTorch, so that a poisoned weight shows up in the loss
// (the trainer stops on a non-finite loss) instead of being silently masked.
#include <gtest/gtest.h>

#include <cmath>
#include <limits>

#include "forediff/models/dp3_encoder.hpp"

using namespace forediff;

namespace {
constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();
}

TEST(NanPropagation, ReluPassesNaN) {
  const Tensor<float> x = Tensor<float>::from_vector({3}, {-1.0f, kNaN, 2.0f});
  const auto y = relu(x).to_vector();
  EXPECT_EQ(y[0], 0.0f);
  EXPECT_TRUE(std::isnan(y[1]));
  EXPECT_EQ(y[2], 2.0f);
}

TEST(NanPropagation, MaxAlongDimReturnsNaN) {
  const Tensor<float> x = Tensor<float>::from_vector({2, 3}, {1.0f, kNaN, 3.0f, 4.0f, 5.0f, 6.0f});
  const auto r = max(x, 1);
  EXPECT_TRUE(std::isnan(r.values.to_vector()[0]));
  EXPECT_EQ(r.indices.to_vector()[0], 1);
  EXPECT_EQ(r.values.to_vector()[1], 6.0f);
}

TEST(NanPropagation, PoisonedEncoderWeightGivesNaNFeatures) {
  Generator gen(0);
  Dp3Encoder<float> enc(Dp3EncoderOptions{}, gen);
  auto bias = enc.named_parameters()[1].second;  // extractor.mlp.0.bias
  ASSERT_EQ(enc.named_parameters()[1].first, "extractor.mlp.0.bias");
  bias.value().data()[0] = kNaN;
  NoGradGuard no_grad;
  const auto out = enc.forward(Variable<float>(Tensor<float>::randn({2, 16, 3}, gen)),
                               Variable<float>(Tensor<float>::randn({2, 9}, gen)));
  const auto v = out.value().to_vector();
  EXPECT_TRUE(std::isnan(v[0]));
}
