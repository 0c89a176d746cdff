// LinearNormalizer (DP3, mode limits) against torch goldens of DP3's _fit / _normalize written by
// tests/reference/gen_diffusion.py, plus state-dict names, round trips and error paths.
#include <gtest/gtest.h>

#include <cmath>
#include <fstream>
#include <limits>
#include <string>

#include <nlohmann/json.hpp>

#include "forediff/models/normalizer.hpp"

using namespace forediff;
using nlohmann::json;

namespace {

// Raw little-endian .bin arrays named by an index.json sidecar.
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
    const std::string want = std::is_same_v<T, float> ? "float32" : "float64";
    if (a.at("dtype") != want) throw std::runtime_error(name + ": dtype mismatch");
    std::ifstream f(dir_ + a.at("file").get<std::string>(), std::ios::binary);
    Tensor<T> t(a.at("shape").get<Shape>());
    f.read(reinterpret_cast<char*>(t.data()), static_cast<std::streamsize>(t.numel() * sizeof(T)));
    if (!f || f.peek() != std::char_traits<char>::eof()) throw std::runtime_error(name + ": bad file size");
    return t;
  }

 private:
  std::string dir_;
  json index_;
};

const Golden& golden() {
  static const Golden g("normalizer");
  return g;
}

template <class T>
::testing::AssertionResult close(const Tensor<T>& a, const Tensor<T>& b, double rel) {
  if (a.shape() != b.shape())
    return ::testing::AssertionFailure() << to_string(a.shape()) << " vs " << to_string(b.shape());
  const auto va = a.to_vector(), vb = b.to_vector();
  for (size_t i = 0; i < va.size(); ++i) {
    const double tol = rel * std::max(1.0, std::fabs(double(vb[i])));
    if (!(std::fabs(double(va[i]) - double(vb[i])) <= tol))
      return ::testing::AssertionFailure() << "element " << i << ": " << va[i] << " vs " << vb[i];
  }
  return ::testing::AssertionSuccess();
}

template <class T>
void run_fit_case(const json& c) {
  SCOPED_TRACE(c.dump());
  const double eps = std::numeric_limits<T>::epsilon();
  const auto data = golden().get<T>(c.at("data"));
  const NormalizerField<T> f = LinearNormalizer<T>::fit_field(data, c.at("field"));
  // min/max/scale/offset: the same float operations as torch, so bit for bit.
  EXPECT_EQ(f.min.to_vector(), golden().get<T>(c.at("min")).to_vector());
  EXPECT_EQ(f.max.to_vector(), golden().get<T>(c.at("max")).to_vector());
  EXPECT_EQ(f.scale.to_vector(), golden().get<T>(c.at("scale")).to_vector());
  EXPECT_EQ(f.offset.to_vector(), golden().get<T>(c.at("offset")).to_vector());
  // mean/std: torch's summation order differs; a few roundings.
  EXPECT_TRUE(close(f.mean, golden().get<T>(c.at("mean")), 8 * eps));
  EXPECT_TRUE(close(f.std, golden().get<T>(c.at("std")), 8 * eps));

  LinearNormalizer<T> n;
  n.fit(c.at("field"), data);
  const auto probe = golden().get<T>(c.at("probe"));
  const auto normalized = n.normalize(c.at("field"), probe);
  EXPECT_TRUE(close(normalized, golden().get<T>(c.at("normalized")), 2 * eps));
  EXPECT_TRUE(
      close(n.unnormalize(c.at("field"), normalized), golden().get<T>(c.at("unnormalized")), 2 * eps));
}

}  // namespace

TEST(LinearNormalizer, FitMatchesDP3Golden) {
  int n = 0;
  for (const json& c : golden().cases()) {
    ++n;
    if (c.at("dtype") == "float32")
      run_fit_case<float>(c);
    else
      run_fit_case<double>(c);
  }
  EXPECT_EQ(n, 6);
}

TEST(LinearNormalizer, DegenerateChannelsAndRange) {
  // channel 0: range 4 -> scale 0.5, offset -1 - 0.5*(-1) = -0.5; channel 1 constant 3 -> scale 1, offset -3;
  // channel 2: range 5e-5 < 1e-4 -> degenerate too.
  const auto data = Tensor<double>::from_vector({3, 3}, {-1, 3, 0.1, 3, 3, 0.10005, 1, 3, 0.1});
  const auto f = LinearNormalizer<double>::fit_field(data);
  EXPECT_EQ(f.scale.to_vector(), (std::vector<double>{0.5, 1.0, 1.0}));
  EXPECT_EQ(f.offset.to_vector(), (std::vector<double>{-0.5, -3.0, -0.1}));
  LinearNormalizer<double> n;
  n.fit("action", data);
  const auto y = n.normalize("action", data);
  EXPECT_DOUBLE_EQ(y.at({0, 0}), -1.0);
  EXPECT_DOUBLE_EQ(y.at({1, 0}), 1.0);
  EXPECT_DOUBLE_EQ(y.at({1, 1}), 0.0);
  // unbiased std, as torch.std
  EXPECT_DOUBLE_EQ(f.std.to_vector()[0], 2.0);
  EXPECT_DOUBLE_EQ(f.mean.to_vector()[0], 1.0);
}

TEST(LinearNormalizer, StateDictNamesAndRoundTrip) {
  Generator g(1);
  LinearNormalizer<float> n;
  n.fit("action", Tensor<float>::randn({50, 4}, g));
  n.fit("agent_pos", Tensor<float>::randn({50, 9}, g));
  n.fit("point_cloud", Tensor<float>::rand({5, 2, 32, 6}, g));
  const auto sd = n.state_dict();
  EXPECT_EQ(sd.size(), 18u);
  for (const char* name : {"action", "agent_pos", "point_cloud"})
    for (const char* member :
         {"scale", "offset", "input_stats.min", "input_stats.max", "input_stats.mean", "input_stats.std"})
      EXPECT_EQ(sd.count(std::string("normalizer.params_dict.") + name + "." + member), 1u) << name << member;
  EXPECT_EQ(sd.at("normalizer.params_dict.agent_pos.scale").shape(), (Shape{9}));
  EXPECT_EQ(sd.at("normalizer.params_dict.point_cloud.input_stats.std").shape(), (Shape{6}));

  // Extra checkpoint keys are ignored; the three fields come back.
  auto checkpoint = sd;
  checkpoint["model.final_conv.1.weight"] = Tensor<float>::zeros({4, 512, 1});
  LinearNormalizer<float> m;
  m.load_state_dict(checkpoint, "normalizer.", {"action", "agent_pos", "point_cloud"});
  EXPECT_EQ(m.names(), (std::vector<std::string>{"action", "agent_pos", "point_cloud"}));
  const auto x = Tensor<float>::randn({7, 16, 4}, g);
  EXPECT_EQ(m.normalize("action", x).to_vector(), n.normalize("action", x).to_vector());
  const auto back = m.unnormalize("action", m.normalize("action", x));
  for (int64_t i = 0; i < x.numel(); ++i) EXPECT_NEAR(back.data()[i], x.data()[i], 1e-5);
  // A different prefix.
  LinearNormalizer<float> k;
  k.load_state_dict(n.state_dict("policy.normalizer."), "policy.normalizer.");
  EXPECT_TRUE(k.has("point_cloud"));
}

TEST(LinearNormalizer, Errors) {
  LinearNormalizer<float> n;
  auto nan_data = Tensor<float>::zeros({4, 2});
  nan_data.at({2, 1}) = std::numeric_limits<float>::quiet_NaN();
  try {
    n.fit("action", nan_data);
    ADD_FAILURE() << "NaN accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("row 2, channel 1"), std::string::npos) << e.what();
  }
  EXPECT_THROW(n.fit("action", Tensor<float>()), Error);
  EXPECT_THROW(n.fit("action", Tensor<float>::zeros({0, 3})), Error);
  EXPECT_THROW(n.fit("bad.name", Tensor<float>::zeros({2, 3})), Error);
  n.fit("action", Tensor<float>::from_vector({2, 2}, {0, 1, 2, 3}));
  EXPECT_THROW(n.normalize("agent_pos", Tensor<float>::zeros({2, 2})), Error);
  try {
    n.normalize("action", Tensor<float>::zeros({2, 3}));
    ADD_FAILURE() << "wrong channel count accepted";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("[2, 3]"), std::string::npos) << e.what();
  }
  EXPECT_THROW(n.unnormalize("action", Tensor<float>::zeros({4})), Error);

  const auto good = n.state_dict();
  {
    auto sd = good;
    sd.erase("normalizer.params_dict.action.input_stats.std");
    LinearNormalizer<float> m;
    try {
      m.load_state_dict(sd);
      ADD_FAILURE() << "missing member accepted";
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find("input_stats.std"), std::string::npos) << e.what();
    }
  }
  {
    auto sd = good;
    sd["normalizer.params_dict.action.offset"] = Tensor<float>::zeros({3});
    LinearNormalizer<float> m;
    EXPECT_THROW(m.load_state_dict(sd), Error);
  }
  {
    auto sd = good;
    sd["normalizer.params_dict.action.bias"] = Tensor<float>::zeros({2});
    LinearNormalizer<float> m;
    EXPECT_THROW(m.load_state_dict(sd), Error);
  }
  {
    auto sd = good;
    sd["normalizer.params_dict.action.scale"] = Tensor<float>::zeros({2});
    LinearNormalizer<float> m;
    EXPECT_THROW(m.load_state_dict(sd), Error);  // zero scale cannot be inverted
  }
  {
    LinearNormalizer<float> m;
    EXPECT_THROW(m.load_state_dict(good, "normalizer.", {"action", "point_cloud"}), Error);
    EXPECT_FALSE(m.has("action"));  // a failed load leaves the normalizer unchanged
  }
}
