// optim/ against PyTorch: AdamW, SGD, clip_grad_norm_, LambdaLR over diffusers' schedules and DP3's EMA,
// 50 steps fed the same gradients (golden files from tests/reference/gen_optim.py), float and double.
#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <limits>
#include <string>

#include "forediff/io/safetensors.hpp"
#include "forediff/nn/module.hpp"
#include "forediff/optim/ema.hpp"
#include "forediff/optim/lr_schedule.hpp"
#include "forediff/optim/optimizer.hpp"

using namespace forediff;

namespace {

constexpr int kSteps = 50;
constexpr int kParams = 3;

template <class T>
std::string dtype_name() {
  return std::is_same_v<T, float> ? "float32" : "float64";
}

template <class T>
const SafetensorsFile& golden() {
  static const SafetensorsFile f =
      SafetensorsFile::read(std::string(FOREDIFF_GOLDEN_DIR) + "/optim_" + dtype_name<T>() + ".safetensors");
  return f;
}

template <class T>
class Tiny : public Module<T> {
 public:
  explicit Tiny(const SafetensorsFile& g) {
    for (int i = 0; i < kParams; ++i) this->register_parameter("p" + std::to_string(i), g.get<T>("init.p" + std::to_string(i)));
    buffer = this->register_buffer("b", Tensor<T>({3}));
  }
  Tiny() = default;
  std::string type_name() const override { return "Tiny"; }
  std::shared_ptr<Module<T>> clone() const override {
    auto c = std::make_shared<Tiny>();
    for (const auto& [n, p] : this->named_parameters()) c->register_parameter(n, p.value().clone());
    c->buffer = c->register_buffer("b", buffer.clone());
    return c;
  }
  Tensor<T> buffer;
};

template <class T>
void expect_close(const Tensor<T>& got, const Tensor<T>& want, const std::string& what) {
  ASSERT_EQ(got.shape(), want.shape()) << what;
  const double rtol = std::is_same_v<T, float> ? 2e-5 : 1e-12, atol = std::is_same_v<T, float> ? 2e-6 : 1e-13;
  const Tensor<T> g = got.contiguous(), w = want.contiguous();
  for (int64_t k = 0; k < g.numel(); ++k) {
    const double a = g.data()[k], b = w.data()[k];
    ASSERT_LE(std::abs(a - b), atol + rtol * std::abs(b)) << what << " element " << k << ": " << a << " vs " << b;
  }
}

// Runs an optimiser over the golden gradients and compares every step's parameters with torch's.
template <class T, class Opt>
void check_trajectory(const std::string& name, std::function<Opt(NamedParameters<T>)> make, const LrSchedule* sched,
                      double base_lr, double clip) {
  const SafetensorsFile& g = golden<T>();
  NamedParameters<T> params;
  for (int i = 0; i < kParams; ++i)
    params.emplace_back("p" + std::to_string(i), Variable<T>(g.get<T>("init.p" + std::to_string(i)), true));
  Opt opt = make(params);
  const Tensor<double> lrs = g.get<double>(name + ".lr");
  const bool has_norm = g.entries().count(name + ".norm") > 0;
  const Tensor<double> norms = has_norm ? g.get<double>(name + ".norm") : Tensor<double>();
  std::vector<Tensor<T>> grads, trajs;
  for (int i = 0; i < kParams; ++i) {
    grads.push_back(g.get<T>("grads.p" + std::to_string(i)));
    trajs.push_back(g.get<T>(name + ".p" + std::to_string(i)));
  }
  for (int k = 0; k < kSteps; ++k) {
    if (sched) opt.set_lr(sched->lr(base_lr, k));
    EXPECT_NEAR(opt.lr(), lrs.data()[k], 1e-15 + 1e-12 * lrs.data()[k]) << name << " step " << k;
    for (int i = 0; i < kParams; ++i) params[i].second.grad() = grads[i].select(0, k).contiguous().clone();
    if (k == 10) params[1].second.zero_grad();
    if (clip > 0) {
      const double n = clip_grad_norm_(params, clip);
      ASSERT_TRUE(has_norm);
      EXPECT_NEAR(n, norms.data()[k], (std::is_same_v<T, float> ? 1e-5 : 1e-12) * norms.data()[k]) << name << " step " << k;
    }
    opt.step();
    for (int i = 0; i < kParams; ++i)
      expect_close(params[i].second.value(), trajs[i].select(0, k),
                   name + " step " + std::to_string(k) + " p" + std::to_string(i));
  }
}

template <class T>
class OptimParity : public ::testing::Test {};
using Scalars = ::testing::Types<float, double>;
TYPED_TEST_SUITE(OptimParity, Scalars);

TYPED_TEST(OptimParity, AdamWMatchesTorch) {
  using T = TypeParam;
  check_trajectory<T, AdamW<T>>(
      "adamw", [](NamedParameters<T> p) { return AdamW<T>(p, {1e-2, 0.95, 0.999, 1e-8, 1e-6}); }, nullptr, 1e-2, 0);
}

TYPED_TEST(OptimParity, AdamWWithCosineWarmupAndClippingMatchesTorch) {
  using T = TypeParam;
  LrSchedule s{LrScheduleType::kCosine, 5, kSteps};
  check_trajectory<T, AdamW<T>>(
      "adamw_cosine_clip", [](NamedParameters<T> p) { return AdamW<T>(p, {3e-2, 0.9, 0.99, 1e-6, 0.05}); }, &s,
      3e-2, 1.0);
}

TYPED_TEST(OptimParity, SGDMomentumDampeningMatchesTorch) {
  using T = TypeParam;
  LrSchedule s{LrScheduleType::kLinear, 5, kSteps};
  SGDOptions o;
  o.lr = 1e-2, o.momentum = 0.9, o.dampening = 0.1, o.weight_decay = 0.01;
  check_trajectory<T, SGD<T>>("sgd_momentum", [o](NamedParameters<T> p) { return SGD<T>(p, o); }, &s, 1e-2, 0);
}

TYPED_TEST(OptimParity, SGDNesterovWithClippingMatchesTorch) {
  using T = TypeParam;
  LrSchedule s{LrScheduleType::kConstant, 7, kSteps};
  SGDOptions o;
  o.lr = 1e-2, o.momentum = 0.8, o.nesterov = true;
  check_trajectory<T, SGD<T>>("sgd_nesterov", [o](NamedParameters<T> p) { return SGD<T>(p, o); }, &s, 1e-2, 2.0);
}

TYPED_TEST(OptimParity, PlainSGDMatchesTorch) {
  using T = TypeParam;
  SGDOptions o;
  o.lr = 5e-2;
  check_trajectory<T, SGD<T>>("sgd_plain", [o](NamedParameters<T> p) { return SGD<T>(p, o); }, nullptr, 5e-2, 0);
}

TYPED_TEST(OptimParity, EmaMatchesDp3EmaModel) {
  using T = TypeParam;
  const SafetensorsFile& g = golden<T>();
  Tiny<T> model(g);
  EmaOptions eo;
  eo.update_after_step = 3;
  EmaModel<T, Tiny<T>> ema(model, eo);
  const Tensor<double> decays = g.get<double>("ema.decay");
  for (int k = 0; k < kSteps; ++k) {
    for (int i = 0; i < kParams; ++i) {
      Variable<T> p = model.named_parameters()[i].second;
      p.value() = add(p.value(), g.get<T>("grads.p" + std::to_string(i)).select(0, k).contiguous());
    }
    model.buffer.fill_(static_cast<T>(k));
    ema.step(model);
    EXPECT_DOUBLE_EQ(ema.decay(), decays.data()[k]) << "step " << k;
    for (const auto& [n, p] : ema.averaged().named_parameters())
      expect_close(p.value(), g.get<T>("ema." + n).select(0, k), "ema " + n + " step " + std::to_string(k));
    expect_close(ema.averaged().buffer, g.get<T>("ema.b").select(0, k), "ema buffer step " + std::to_string(k));
  }
  EXPECT_EQ(ema.optimization_step(), kSteps);
}

TEST(LrSchedule, MatchesDiffusersLambdasThroughLambdaLR) {
  const SafetensorsFile& g = golden<double>();
  for (auto [name, type] : {std::pair{"constant", LrScheduleType::kConstant}, {"linear", LrScheduleType::kLinear},
                            {"cosine", LrScheduleType::kCosine}}) {
    const Tensor<double> want = g.get<double>(std::string("schedule.") + name);
    LrSchedule s{type, 10, 50};
    for (int64_t k = 0; k < want.numel(); ++k)
      EXPECT_NEAR(s.lr(0.25, k), want.data()[k], 1e-16) << name << " step " << k;
  }
  EXPECT_EQ(parse_lr_schedule("cosine"), LrScheduleType::kCosine);
  EXPECT_THROW(parse_lr_schedule("cosine_with_restarts"), Error);
}

TEST(Ema, Dp3DecayScheduleValues) {
  EmaOptions o;  // DP3: power 0.75, inv_gamma 1, max 0.9999
  EXPECT_EQ(ema_decay(o, 0), 0.0);
  EXPECT_EQ(ema_decay(o, 1), 0.0);
  EXPECT_DOUBLE_EQ(ema_decay(o, 2), 1.0 - std::pow(2.0, -0.75));
  EXPECT_EQ(ema_decay(o, 100000000), 0.9999);
  o.update_after_step = 5;
  EXPECT_EQ(ema_decay(o, 6), 0.0);
  EXPECT_GT(ema_decay(o, 7), 0.0);
}

// Saving and loading state by name continues exactly where the first optimiser left off.
TEST(OptimState, AdamWAndEmaStateRoundTripBitwise) {
  const SafetensorsFile& g = golden<float>();
  auto make_params = [&] {
    NamedParameters<float> p;
    for (int i = 0; i < kParams; ++i)
      p.emplace_back("p" + std::to_string(i), Variable<float>(g.get<float>("init.p" + std::to_string(i)), true));
    return p;
  };
  auto feed = [&](NamedParameters<float>& p, int k) {
    for (int i = 0; i < kParams; ++i) p[i].second.grad() = g.get<float>("grads.p" + std::to_string(i)).select(0, k).contiguous();
  };
  NamedParameters<float> a = make_params(), b = make_params();
  AdamW<float> oa(a), ob(b);
  for (int k = 0; k < 20; ++k) {
    feed(a, k), oa.step();
    feed(b, k), ob.step();
  }
  NamedParameters<float> c = make_params();
  for (int i = 0; i < kParams; ++i) c[i].second.value() = b[i].second.value().clone();
  AdamW<float> oc(c);
  oc.load_state(ob.state());
  for (int k = 20; k < kSteps; ++k) {
    feed(a, k), oa.step();
    feed(c, k), oc.step();
  }
  for (int i = 0; i < kParams; ++i)
    for (int64_t e = 0; e < a[i].second.numel(); ++e)
      ASSERT_EQ(a[i].second.value().data()[e], c[i].second.value().data()[e]);
  OptimizerState<float> bad = ob.state();
  bad.tensors.erase("p0.exp_avg");
  EXPECT_THROW(oc.load_state(bad), Error);

  Tiny<float> m(g);
  EmaModel<float, Tiny<float>> e1(m), e2(m);
  for (int k = 0; k < 5; ++k) e1.step(m);
  e2.load_state(e1.state());
  EXPECT_EQ(e2.optimization_step(), 5);
  e1.step(m), e2.step(m);
  EXPECT_EQ(e1.decay(), e2.decay());
}

TEST(ClipGradNorm, LeavesSmallGradientsAloneAndRejectsBadNorm) {
  NamedParameters<float> p{{"w", Variable<float>(Tensor<float>::zeros({2}), true)}};
  p[0].second.grad() = Tensor<float>::from_vector({2}, {0.3f, 0.4f});
  EXPECT_NEAR(clip_grad_norm_(p, 1.0), 0.5, 1e-7);
  EXPECT_EQ(p[0].second.grad().data()[0], 0.3f);
  EXPECT_THROW(clip_grad_norm_(p, 0.0), Error);
}

TEST(FirstNonfiniteGradient, NamesTheFirstParameterWithNanOrInf) {
  NamedParameters<float> p{{"a", Variable<float>(Tensor<float>::zeros({2}), true)},
                           {"no_grad", Variable<float>(Tensor<float>::zeros({1}), true)},
                           {"b", Variable<float>(Tensor<float>::zeros({3}), true)},
                           {"c", Variable<float>(Tensor<float>::zeros({1}), true)}};
  p[0].second.grad() = Tensor<float>::from_vector({2}, {1.0f, -2.0f});
  p[2].second.grad() = Tensor<float>::from_vector({3}, {0.0f, 3.0e38f, -1.0e-40f});  // large and subnormal
  p[3].second.grad() = Tensor<float>::from_vector({1}, {0.5f});
  EXPECT_EQ(first_nonfinite_gradient(p), "");  // "no_grad" has no gradient: skipped
  p[2].second.grad().data()[2] = -std::numeric_limits<float>::infinity();
  EXPECT_EQ(first_nonfinite_gradient(p), "b");
  p[3].second.grad().data()[0] = std::nanf("");
  p[2].second.grad().data()[2] = 1.0f;
  EXPECT_EQ(first_nonfinite_gradient(p), "c");
}

}  // namespace
