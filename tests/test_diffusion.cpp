// Noise schedules, DDIM and DDPM schedulers against golden data from tests/reference/gen_diffusion.py
// (an independent torch re-implementation of diffusers 0.11.1), plus config parsing and error paths.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <fstream>
#include <limits>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/diffusion/ddim.hpp"
#include "forediff/diffusion/ddpm.hpp"
#include "forediff/diffusion/schedule.hpp"
#include "forediff/diffusion/scheduler_config.hpp"

using namespace forediff;
using nlohmann::json;

namespace {

// Golden arrays: raw little-endian .bin files named by an index.json sidecar (until the C++
// safetensors reader is available to the tests).
class Golden {
 public:
  explicit Golden(const std::string& sub) : dir_(std::string(FOREDIFF_GOLDEN_DIR) + "/" + sub + "/") {
    std::ifstream f(dir_ + "index.json");
    if (!f) throw std::runtime_error("missing " + dir_ + "index.json; run tests/reference/gen_diffusion.py");
    f >> index_;
  }
  const json& cases() const { return index_.at("cases"); }
  template <class T>
  Tensor<T> get(const std::string& name) const {
    const json& a = index_.at("arrays").at(name);
    const std::string dtype = a.at("dtype");
    Shape shape = a.at("shape").get<Shape>();
    const std::string want = std::is_same_v<T, float>    ? "float32"
                             : std::is_same_v<T, double> ? "float64"
                                                         : "int64";
    if (dtype != want) throw std::runtime_error(name + ": dtype " + dtype + ", wanted " + want);
    std::ifstream f(dir_ + a.at("file").get<std::string>(), std::ios::binary);
    Tensor<T> t(shape);
    f.read(reinterpret_cast<char*>(t.data()), static_cast<std::streamsize>(t.numel() * sizeof(T)));
    if (!f || f.peek() != std::char_traits<char>::eof()) throw std::runtime_error(name + ": bad file size");
    return t;
  }
  template <class T>
  std::vector<T> vec(const std::string& name) const {
    return get<T>(name).to_vector();
  }

 private:
  std::string dir_;
  json index_;
};

const Golden& golden() {
  static const Golden g("diffusion");
  return g;
}

// |a - b| <= ulps * eps(T) * max(1, |b|): a few roundings of the same arithmetic.
template <class T>
::testing::AssertionResult close(const Tensor<T>& actual, const Tensor<T>& expected, double ulps = 4) {
  if (actual.shape() != expected.shape())
    return ::testing::AssertionFailure()
           << "shape " << to_string(actual.shape()) << " vs " << to_string(expected.shape());
  const auto a = actual.to_vector(), b = expected.to_vector();
  double worst = 0;
  size_t at = 0;
  for (size_t i = 0; i < a.size(); ++i) {
    const double tol = ulps * std::numeric_limits<T>::epsilon() * std::max(1.0, std::fabs(double(b[i])));
    const double err = std::fabs(double(a[i]) - double(b[i]));
    if (!(err <= tol) && (err / tol > worst || std::isnan(err))) {
      worst = std::isnan(err) ? 1e300 : err / tol;
      at = i;
    }
  }
  if (worst > 0)
    return ::testing::AssertionFailure()
           << "element " << at << ": " << a[at] << " vs " << b[at] << " (" << worst << " x tolerance)";
  return ::testing::AssertionSuccess();
}

template <class T>
void run_ddim_case(const json& c) {
  SCOPED_TRACE(c.dump());
  const SchedulerConfig cfg = SchedulerConfig::from_json(c.at("config"));
  DDIMScheduler s(cfg);
  s.set_timesteps(c.at("num_inference_steps"));
  const std::string d = c.at("dtype");
  const auto mo = golden().get<T>("in_" + d + "/model_output");
  const auto x = golden().get<T>("in_" + d + "/sample");
  const auto nz = golden().get<T>("in_" + d + "/noise");
  const bool noisy = c.value("uses_noise", false) && cfg.eta > 0;
  const auto out = s.step<T>(mo, c.at("timestep"), x, nullptr, noisy ? &nz : nullptr);
  EXPECT_TRUE(close(out.prev_sample, golden().get<T>(c.at("prev_sample"))));
  EXPECT_TRUE(close(out.pred_original_sample, golden().get<T>(c.at("pred_original_sample"))));
  if (c.contains("variance_f32_bits")) {
    const float v = s.variance(c.at("timestep"), c.at("prev_timestep"));
    uint32_t bits;
    std::memcpy(&bits, &v, 4);
    EXPECT_EQ(bits, c.at("variance_f32_bits").get<uint32_t>()) << v << " vs " << c.at("variance");
  }
}

template <class T>
void run_ddpm_case(const json& c) {
  SCOPED_TRACE(c.dump());
  const SchedulerConfig cfg = SchedulerConfig::from_json(c.at("config"));
  DDPMScheduler s(cfg);
  s.set_timesteps(c.at("num_inference_steps"));
  const std::string d = c.at("dtype");
  const auto mo = golden().get<T>("in_" + d + "/model_output");
  const auto x = golden().get<T>("in_" + d + "/sample");
  const auto nz = golden().get<T>("in_" + d + "/noise");
  const int64_t t = c.at("timestep");
  const auto out = s.step<T>(mo, t, x, nullptr, t > 0 ? &nz : nullptr);
  // fixed_small_log goes through float exp/log, whose last bit differs between torch (SLEEF) and libm.
  const double ulps = cfg.variance_type == VarianceType::FixedSmallLog
                          ? 4.0 * std::numeric_limits<float>::epsilon() / std::numeric_limits<T>::epsilon()
                          : 4.0;
  EXPECT_TRUE(close(out.prev_sample, golden().get<T>(c.at("prev_sample")), ulps));
  EXPECT_TRUE(close(out.pred_original_sample, golden().get<T>(c.at("pred_original_sample"))));
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// tables

TEST(Schedule, SpecCheckValues) {
  const NoiseSchedule s = make_noise_schedule(BetaSchedule::SquaredCosCapV2, 100, 0.0001, 0.02);
  ASSERT_EQ(s.size(), 100);
  EXPECT_EQ(s.betas[0], 0.000631281582f);
  EXPECT_EQ(s.betas[99], 0.999f);
  const std::pair<int, float> expect[] = {
      {90, 0.0195443723f}, {80, 0.0851461813f}, {70, 0.190727443f}, {60, 0.326115131f}, {50, 0.478264421f},
      {40, 0.632515609f},  {30, 0.774006069f},  {20, 0.889102936f}, {10, 0.966716588f}, {0, 0.999368727f}};
  for (const auto& [t, v] : expect) EXPECT_EQ(s.alphas_cumprod[t], v) << "t = " << t;
}

TEST(Schedule, TablesMatchGolden) {
  int n = 0;
  for (const json& c : golden().cases()) {
    if (c.at("kind") != "table") continue;
    ++n;
    SCOPED_TRACE(c.dump());
    const NoiseSchedule s =
        make_noise_schedule(parse_beta_schedule(c.at("beta_schedule")), c.at("num_train_timesteps"),
                            c.at("beta_start"), c.at("beta_end"));
    EXPECT_EQ(s.betas, golden().vec<float>(c.at("betas")));
    EXPECT_EQ(s.alphas, golden().vec<float>(c.at("alphas")));
    EXPECT_EQ(s.alphas_cumprod, golden().vec<float>(c.at("alphas_cumprod")));
    // torch.linspace's vectorised kernel and torch 1.13's double-accumulating cumprod: within an ulp or two.
    const auto bt = golden().vec<float>(c.at("betas_torch"));
    const auto ct = golden().vec<float>(c.at("alphas_cumprod_torch_cumprod"));
    for (size_t i = 0; i < bt.size(); ++i) {
      EXPECT_NEAR(s.betas[i], bt[i], 1e-6 * bt[i]) << i;  // 1 ulp before squaring
      EXPECT_NEAR(s.alphas_cumprod[i], ct[i], 2e-5 * ct[i]) << i;
    }
  }
  EXPECT_EQ(n, 7);
}

TEST(Schedule, RejectsBadArguments) {
  EXPECT_THROW(make_noise_schedule(BetaSchedule::Linear, 0, 0.0001, 0.02), Error);
  EXPECT_THROW(make_noise_schedule(BetaSchedule::Linear, 10, 0.5, 1.5), Error);
  EXPECT_THROW(parse_beta_schedule("cosine"), Error);
  EXPECT_EQ(linspace_f32(0.25, 0.5, 1), std::vector<float>{0.25f});
  EXPECT_EQ(linspace_f32(0.0, 1.0, 5), (std::vector<float>{0.0f, 0.25f, 0.5f, 0.75f, 1.0f}));
}

// ---------------------------------------------------------------------------------------------
// set_timesteps

TEST(DDIM, SetTimestepsMatchesGolden) {
  int n = 0;
  for (const json& c : golden().cases()) {
    if (c.at("kind") != "ddim_timesteps") continue;
    ++n;
    SCOPED_TRACE(c.dump());
    SchedulerConfig cfg;
    cfg.num_train_timesteps = c.at("num_train_timesteps");
    cfg.steps_offset = c.at("steps_offset");
    DDIMScheduler s(cfg);
    const auto expected = c.at("timesteps").get<std::vector<int64_t>>();
    if (expected.front() >= cfg.num_train_timesteps) {
      // diffusers would index past the table at the first step; forediff refuses up front.
      EXPECT_THROW(s.set_timesteps(c.at("n")), Error);
      continue;
    }
    s.set_timesteps(c.at("n"));
    EXPECT_EQ(s.timesteps(), expected);
  }
  EXPECT_EQ(n, 28);
}

TEST(DDIM, DP3TimestepsAndRange) {
  DDIMScheduler s(SchedulerConfig::dp3_published());
  EXPECT_EQ(s.timesteps().size(), 100u);  // all training steps before set_timesteps
  s.set_timesteps(10);
  EXPECT_EQ(s.timesteps(), (std::vector<int64_t>{90, 80, 70, 60, 50, 40, 30, 20, 10, 0}));
  EXPECT_EQ(s.step_ratio(), 10);
  EXPECT_THROW(s.set_timesteps(0), Error);
  EXPECT_THROW(s.set_timesteps(101), Error);
}

TEST(DDPM, SetTimestepsMatchesGolden) {
  int n = 0;
  for (const json& c : golden().cases()) {
    if (c.at("kind") != "ddpm_timesteps") continue;
    ++n;
    SCOPED_TRACE(c.dump());
    SchedulerConfig cfg;
    cfg.type = SchedulerType::DDPM;
    cfg.num_train_timesteps = c.at("num_train_timesteps");
    DDPMScheduler s(cfg);
    s.set_timesteps(c.at("n"));
    EXPECT_EQ(s.timesteps(), c.at("timesteps").get<std::vector<int64_t>>());
  }
  EXPECT_EQ(n, 14);
  DDPMScheduler s;
  EXPECT_THROW(s.set_timesteps(0), Error);
  s.set_timesteps(1000);  // clamped to num_train_timesteps, as diffusers
  EXPECT_EQ(s.timesteps().size(), 100u);
}

// ---------------------------------------------------------------------------------------------
// single steps

TEST(DDIM, StepsMatchGolden) {
  int n = 0, noisy = 0;
  for (const json& c : golden().cases()) {
    if (c.at("kind") != "ddim_step") continue;
    ++n;
    if (c.value("uses_noise", false)) ++noisy;
    if (c.at("dtype") == "float32")
      run_ddim_case<float>(c);
    else
      run_ddim_case<double>(c);
  }
  EXPECT_EQ(n, 3 * 2 * 2 * 2 * 4 * 2 + 16);
  EXPECT_EQ(noisy, 16);
}

TEST(DDPM, StepsMatchGolden) {
  int n = 0;
  for (const json& c : golden().cases()) {
    if (c.at("kind") != "ddpm_step") continue;
    ++n;
    if (c.at("dtype") == "float32")
      run_ddpm_case<float>(c);
    else
      run_ddpm_case<double>(c);
  }
  EXPECT_EQ(n, 2 * 21);
}

TEST(DDIM, LegacyDirectionDiffersOnlyForSamplePrediction) {
  const auto mo = golden().get<float>("in_float32/model_output");
  const auto x = golden().get<float>("in_float32/sample");
  for (PredictionType pt : {PredictionType::Epsilon, PredictionType::Sample, PredictionType::VPrediction}) {
    SchedulerConfig a;
    a.prediction_type = pt;
    a.legacy_sample_direction = true;
    SchedulerConfig b = a;
    b.legacy_sample_direction = false;
    DDIMScheduler sa(a), sb(b);
    sa.set_timesteps(10);
    sb.set_timesteps(10);
    const auto pa = sa.step<float>(mo, 50, x).prev_sample.to_vector();
    const auto pb = sb.step<float>(mo, 50, x).prev_sample.to_vector();
    if (pt == PredictionType::Sample)
      EXPECT_NE(pa, pb);
    else
      EXPECT_EQ(pa, pb) << prediction_type_name(pt);
  }
}

TEST(DDIM, LegacyUpdateFormula) {
  // diffusers 0.11.1's DDIM step (scheduling_ddim.py) for prediction_type sample, eta 0:
  // x_prev = sqrt(abar_prev) * clamp(x0) + sqrt(1 - abar_prev) * model_output.
  DDIMScheduler s(SchedulerConfig::dp3_published());
  s.set_timesteps(10);
  const auto mo = Tensor<double>::from_vector({3}, {2.0, -0.5, 0.25});
  const auto x = Tensor<double>::from_vector({3}, {0.1, 0.2, 0.3});
  const auto out = s.step<double>(mo, 30, x);
  const double abar_prev = s.schedule().alphas_cumprod[20];
  for (int i = 0; i < 3; ++i) {
    const double x0 = std::clamp(mo.data()[i], -1.0, 1.0);
    EXPECT_NEAR(out.prev_sample.data()[i],
                std::sqrt(abar_prev) * x0 + std::sqrt(1 - abar_prev) * mo.data()[i], 1e-6);
    EXPECT_EQ(out.pred_original_sample.data()[i], x0);
  }
}

TEST(DDIM, GeneratorNoiseEqualsExplicitNoise) {
  SchedulerConfig cfg;
  cfg.eta = 1.0;
  DDIMScheduler s(cfg);
  s.set_timesteps(10);
  const auto mo = golden().get<float>("in_float32/model_output");
  const auto x = golden().get<float>("in_float32/sample");
  Generator g1(7), g2(7);
  const auto a = s.step<float>(mo, 60, x, &g1);
  const auto noise = Tensor<float>::randn(x.shape(), g2);
  const auto b = s.step<float>(mo, 60, x, nullptr, &noise);
  EXPECT_EQ(a.prev_sample.to_vector(), b.prev_sample.to_vector());
  // eta > 0 needs exactly one noise source.
  EXPECT_THROW(s.step<float>(mo, 60, x), Error);
  EXPECT_THROW(s.step<float>(mo, 60, x, &g1, &noise), Error);
  const auto wrong = Tensor<float>::zeros({2, 16});
  EXPECT_THROW(s.step<float>(mo, 60, x, nullptr, &wrong), Error);
}

TEST(DDPM, GeneratorNoiseAndTimestepZero) {
  SchedulerConfig cfg;
  cfg.type = SchedulerType::DDPM;
  cfg.prediction_type = PredictionType::Epsilon;
  DDPMScheduler s(cfg);
  const auto mo = golden().get<double>("in_float64/model_output");
  const auto x = golden().get<double>("in_float64/sample");
  Generator g1(3), g2(3);
  const auto a = s.step<double>(mo, 42, x, &g1);
  const auto noise = Tensor<double>::randn(x.shape(), g2);
  const auto b = s.step<double>(mo, 42, x, nullptr, &noise);
  EXPECT_EQ(a.prev_sample.to_vector(), b.prev_sample.to_vector());
  EXPECT_THROW(s.step<double>(mo, 42, x), Error);
  // t = 0 adds no noise and draws nothing from the generator.
  Generator g3(5);
  const auto before = g3.state().s;
  s.step<double>(mo, 0, x, &g3);
  EXPECT_EQ(g3.state().s, before);
  EXPECT_NO_THROW(s.step<double>(mo, 0, x));
  EXPECT_GT(s.noise_std(50), 0.0f);
}

TEST(Schedulers, StepArgumentErrors) {
  DDIMScheduler s;
  const auto a = Tensor<float>::zeros({2, 4});
  const auto b = Tensor<float>::zeros({2, 5});
  EXPECT_THROW(s.step<float>(a, 10, a), Error);  // before set_timesteps
  s.set_timesteps(10);
  EXPECT_THROW(s.step<float>(a, 10, b), Error);
  EXPECT_THROW(s.step<float>(a, 100, a), Error);
  EXPECT_THROW(s.step<float>(a, -1, a), Error);
  try {
    s.step<float>(a, 100, a);
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("timestep 100"), std::string::npos) << e.what();
  }
  DDPMScheduler p;
  EXPECT_THROW(p.step<float>(a, 0, b), Error);
  EXPECT_THROW(p.step<float>(a, 100, a), Error);
}

// ---------------------------------------------------------------------------------------------
// forward process

TEST(Schedulers, AddNoiseAndVelocityMatchGolden) {
  int n = 0;
  for (const json& c : golden().cases()) {
    if (c.at("kind") != "add_noise") continue;
    ++n;
    SCOPED_TRACE(c.dump());
    const SchedulerConfig cfg = SchedulerConfig::from_json(c.at("config"));
    const DDIMScheduler s(cfg);
    const DDPMScheduler p(cfg);
    const auto ts = c.at("timesteps").get<std::vector<int64_t>>();
    const auto ts_tensor = Tensor<int64_t>::from_vector({int64_t(ts.size())}, ts);
    auto check = [&](auto tag) {
      using T = decltype(tag);
      const auto x0 = golden().get<T>(c.at("original"));
      const auto nz = golden().get<T>(c.at("noise"));
      EXPECT_TRUE(close(s.add_noise(x0, nz, ts), golden().get<T>(c.at("noisy"))));
      EXPECT_TRUE(close(p.add_noise(x0, nz, ts_tensor), golden().get<T>(c.at("noisy"))));
      EXPECT_TRUE(close(s.get_velocity(x0, nz, ts_tensor), golden().get<T>(c.at("velocity"))));
    };
    if (c.at("dtype") == "float32")
      check(float{});
    else
      check(double{});
  }
  EXPECT_EQ(n, 4);
}

TEST(Schedulers, AddNoiseErrors) {
  const DDIMScheduler s;
  const auto x = Tensor<float>::zeros({3, 4});
  EXPECT_THROW(s.add_noise(x, x, std::vector<int64_t>{1, 2}), Error);       // 2 timesteps, batch 3
  EXPECT_THROW(s.add_noise(x, x, std::vector<int64_t>{1, 2, 100}), Error);  // out of range
  EXPECT_THROW(s.add_noise(x, x, std::vector<int64_t>{1, -1, 2}), Error);
  EXPECT_THROW(s.add_noise(x, Tensor<float>::zeros({3, 5}), std::vector<int64_t>{1, 2, 3}), Error);
  EXPECT_THROW(s.add_noise(x, x, Tensor<int64_t>::zeros({3, 1})), Error);
  // one timestep for the whole batch is allowed (broadcast, as in diffusers)
  const auto y = s.add_noise(Tensor<float>::ones({3, 4}), x, std::vector<int64_t>{0});
  EXPECT_FLOAT_EQ(y.at({2, 3}), std::sqrt(s.schedule().alphas_cumprod[0]));
}

// ---------------------------------------------------------------------------------------------
// full loops with a fake model

template <class T>
void run_loop(const json& c) {
  SCOPED_TRACE(c.dump());
  DDIMScheduler s(SchedulerConfig::from_json(c.at("config")));
  s.set_timesteps(c.at("num_inference_steps"));
  Tensor<T> x = golden().get<T>(c.at("init"));
  Tensor<T> noises;
  if (c.contains("noises")) noises = golden().get<T>(c.at("noises"));
  int i = 0;
  for (int64_t t : s.timesteps()) {
    Tensor<T> mo(x.shape());
    for (int64_t k = 0; k < x.numel(); ++k) mo.data()[k] = T(0.5) * x.data()[k];
    Tensor<T> nz;
    if (noises.defined()) nz = noises.select(0, i).contiguous();
    x = s.step<T>(mo, t, x, nullptr, noises.defined() ? &nz : nullptr).prev_sample;
    ++i;
  }
  EXPECT_TRUE(close(x, golden().get<T>(c.at("final")), 16));
}

TEST(DDIM, TenStepLoopMatchesGolden) {
  int n = 0;
  for (const json& c : golden().cases()) {
    if (c.at("kind") != "ddim_loop") continue;
    ++n;
    if (c.at("dtype") == "float32")
      run_loop<float>(c);
    else
      run_loop<double>(c);
  }
  EXPECT_EQ(n, 6);
}

// ---------------------------------------------------------------------------------------------
// configuration

TEST(SchedulerConfig, CheckpointObjectRoundTrip) {
  const json j =
      json::parse(R"({"type": "ddim", "num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2",
      "beta_start": 0.0001, "beta_end": 0.02, "clip_sample": true, "set_alpha_to_one": true,
      "steps_offset": 0, "prediction_type": "sample", "legacy_sample_direction": true})");
  const SchedulerConfig c = SchedulerConfig::from_json(j);
  EXPECT_EQ(c.type, SchedulerType::DDIM);
  EXPECT_EQ(c.prediction_type, PredictionType::Sample);
  EXPECT_TRUE(c.legacy_sample_direction);
  EXPECT_EQ(c.eta, 0.0);
  const json out = c.to_json();
  for (auto it = j.begin(); it != j.end(); ++it) EXPECT_EQ(out.at(it.key()), it.value()) << it.key();
  EXPECT_EQ(out.at("variance_type"), "fixed_small");
  EXPECT_EQ(SchedulerConfig::from_json(out).to_json(), out);
  EXPECT_EQ(SchedulerConfig::dp3_published().to_json(), out);
  // Defaults: the corrected update for new training.
  EXPECT_FALSE(SchedulerConfig::from_json(json::object()).legacy_sample_direction);

  const json d =
      json::parse(R"({"type": "ddpm", "prediction_type": "v_prediction", "variance_type": "fixed_large",
      "beta_schedule": "linear", "num_train_timesteps": 1000, "eta": 0.5})");
  const SchedulerConfig e = SchedulerConfig::from_json(d);
  EXPECT_EQ(e.type, SchedulerType::DDPM);
  EXPECT_EQ(e.prediction_type, PredictionType::VPrediction);
  EXPECT_EQ(e.variance_type, VarianceType::FixedLarge);
  EXPECT_EQ(e.beta_schedule, BetaSchedule::Linear);
  EXPECT_EQ(SchedulerConfig::from_json(e.to_json()).to_json(), e.to_json());
}

TEST(SchedulerConfig, ErrorsNameTheKey) {
  auto expect_error = [](const std::string& text, const std::string& needle) {
    try {
      SchedulerConfig::from_json(json::parse(text));
      ADD_FAILURE() << "no error for " << text;
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << text << " -> " << e.what();
    }
  };
  expect_error(R"({"num_train_steps": 100})", "num_train_steps");
  expect_error(R"([1, 2])", "noise_scheduler");
  expect_error(R"({"type": "pndm"})", "pndm");
  expect_error(R"({"type": 1})", "type");
  expect_error(R"({"num_train_timesteps": 100.5})", "num_train_timesteps");
  expect_error(R"({"num_train_timesteps": "100"})", "num_train_timesteps");
  expect_error(R"({"num_train_timesteps": 0})", "num_train_timesteps");
  expect_error(R"({"beta_schedule": "cosine"})", "cosine");
  expect_error(R"({"beta_schedule": true})", "beta_schedule");
  expect_error(R"({"beta_start": "small"})", "beta_start");
  expect_error(R"({"beta_end": 2.0})", "beta_end");
  expect_error(R"({"clip_sample": 1})", "clip_sample");
  expect_error(R"({"set_alpha_to_one": "yes"})", "set_alpha_to_one");
  expect_error(R"({"steps_offset": -1})", "steps_offset");
  expect_error(R"({"steps_offset": 1.0})", "steps_offset");
  expect_error(R"({"prediction_type": "noise"})", "noise");
  expect_error(R"({"prediction_type": null})", "prediction_type");
  expect_error(R"({"legacy_sample_direction": "true"})", "legacy_sample_direction");
  expect_error(R"({"eta": -0.5})", "eta");
  expect_error(R"({"eta": [0]})", "eta");
  expect_error(R"({"variance_type": "learned"})", "learned");
}
