// nn layer: Module registration and naming (PyTorch's dotted names), buffers, state_dict, train/eval,
// clone, PyTorch default init, load_state_dict (strict and not, from F16/BF16/F64 files), error paths,
// and layer parity against torch (tests/reference/gen_nn.py: forward, input and parameter gradients).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <memory>
#include <set>
#include <string>
#include <vector>

#include "forediff/io/safetensors.hpp"
#include "forediff/models/unet1d.hpp"
#include "forediff/nn/containers.hpp"
#include "forediff/nn/layers.hpp"
#include "forediff/nn/module.hpp"
#include "forediff/nn/safetensors_source.hpp"
#include "forediff/nn/state_dict.hpp"
#include "layer_parity.hpp"

namespace forediff {
namespace {

std::vector<std::string> names_of(const std::vector<std::pair<std::string, Variable<float>>>& v) {
  std::vector<std::string> out;
  for (const auto& p : v) out.push_back(p.first);
  return out;
}

// A module with its own parameter and buffer registered around a child, for naming and buffer tests.
template <class T>
class Holder : public UnaryModule<T> {
 public:
  explicit Holder(Generator& gen) {
    scale = this->register_parameter("scale", Tensor<T>::full({3}, T(2)));
    encoder = this->register_module("encoder", std::make_shared<Sequential<T>>());
    encoder->push_back(std::make_shared<Linear<T>>(3, 4, gen));
    encoder->push_back(std::make_shared<ReLU<T>>());
    encoder->push_back(std::make_shared<Linear<T>>(4, 3, gen));
    running = this->register_buffer("running", Tensor<T>::full({3}, T(0.5)));
    head = this->register_module("head", std::make_shared<LayerNorm<T>>(3));
  }
  std::string type_name() const override { return "Holder"; }
  Variable<T> forward(const Variable<T>& x) override {
    return head->forward(encoder->forward(x * scale) + Variable<T>(running));
  }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<Holder>(unused);
    c->copy_state_from(*this);
    c->train(this->is_training());
    return c;
  }
  Variable<T> scale;
  Tensor<T> running;
  std::shared_ptr<Sequential<T>> encoder;
  std::shared_ptr<LayerNorm<T>> head;
};

template <class T>
class Bare : public Module<T> {
 public:
  std::string type_name() const override { return "Bare"; }
};

template <class T>
bool equal(const Tensor<T>& a, const Tensor<T>& b) {
  return a.shape() == b.shape() && a.to_vector() == b.to_vector();
}

// ---------------------------------------------------------------- registration and naming

TEST(Module, NestedNamesFollowPyTorchOrder) {
  Generator gen(1);
  Holder<float> h(gen);
  // PyTorch: a module's own parameters first, then each child's, recursively, in registration order.
  const std::vector<std::string> want{"scale",          "encoder.0.weight", "encoder.0.bias", "encoder.2.weight",
                                      "encoder.2.bias", "head.weight",      "head.bias"};
  EXPECT_EQ(names_of(h.named_parameters()), want);
  auto prefixed = names_of(h.named_parameters("policy."));
  EXPECT_EQ(prefixed.front(), "policy.scale");
  EXPECT_EQ(prefixed.back(), "policy.head.bias");
  const auto children = h.named_children();
  ASSERT_EQ(children.size(), 2u);
  EXPECT_EQ(children[0].first, "encoder");
  EXPECT_EQ(children[1].first, "head");
  EXPECT_EQ(h.child("head"), std::static_pointer_cast<Module<float>>(h.head));
}

TEST(Module, SequentialNumbersParameterFreeLayers) {
  Generator gen(2);
  Sequential<float> s;
  s.push_back(std::make_shared<Mish<float>>());
  s.push_back(std::make_shared<Linear<float>>(3, 2, gen));
  EXPECT_EQ(names_of(s.named_parameters()), (std::vector<std::string>{"1.weight", "1.bias"}));
  EXPECT_EQ(s.size(), 2u);
}

TEST(Module, Conv1dBlockGroupNormIsBlock1) {
  Generator gen(3);
  Conv1dBlock<float> b(4, 8, 5, 2, gen);
  EXPECT_EQ(names_of(b.named_parameters()), (std::vector<std::string>{"block.0.weight", "block.0.bias",
                                                                      "block.1.weight", "block.1.bias"}));
  EXPECT_EQ(b.named_parameters()[0].second.shape(), (Shape{8, 4, 5}));
  EXPECT_EQ(b.named_parameters()[2].second.shape(), (Shape{8}));
}

TEST(Module, ModuleListNumbersItems) {
  Generator gen(4);
  ModuleList<float, Linear<float>> list;
  list.push_back(std::make_shared<Linear<float>>(2, 2, gen));
  list.push_back(std::make_shared<Linear<float>>(2, 3, gen, /*with_bias=*/false));
  EXPECT_EQ(names_of(list.named_parameters()), (std::vector<std::string>{"0.weight", "0.bias", "1.weight"}));
  EXPECT_FALSE(list[1]->bias.value().defined());
}

TEST(Module, BuffersAndStateDict) {
  Generator gen(5);
  Holder<float> h(gen);
  auto buffers = h.named_buffers();
  ASSERT_EQ(buffers.size(), 1u);
  EXPECT_EQ(buffers[0].first, "running");
  EXPECT_EQ(h.named_buffers("m.")[0].first, "m.running");
  // The buffer slot is the module's own tensor: writing through the pointer changes the module's handle.
  buffers[0].second->fill_(3.0f);
  EXPECT_EQ(h.running.to_vector(), (std::vector<float>{3, 3, 3}));

  const StateDict<float> sd = h.state_dict();
  std::set<std::string> keys;
  for (const auto& kv : sd) keys.insert(kv.first);
  EXPECT_EQ(keys, (std::set<std::string>{"scale", "encoder.0.weight", "encoder.0.bias", "encoder.2.weight",
                                         "encoder.2.bias", "head.weight", "head.bias", "running"}));
  EXPECT_EQ(sd.at("encoder.0.weight").shape(), (Shape{4, 3}));
  // Values are shared, not copied.
  EXPECT_EQ(sd.at("scale").data(), h.scale.value().data());
  EXPECT_EQ(sd.at("running").data(), h.running.data());
}

TEST(Module, TrainEvalPropagates) {
  Generator gen(6);
  Holder<float> h(gen);
  EXPECT_TRUE(h.is_training());
  EXPECT_TRUE(h.encoder->operator[](0)->is_training());
  h.eval();
  EXPECT_FALSE(h.is_training());
  EXPECT_FALSE(h.encoder->is_training());
  EXPECT_FALSE(h.encoder->operator[](2)->is_training());
  EXPECT_FALSE(h.head->is_training());
  h.encoder->train();  // a subtree only
  EXPECT_FALSE(h.is_training());
  EXPECT_TRUE(h.encoder->operator[](1)->is_training());
  EXPECT_FALSE(h.head->is_training());
  h.train();
  EXPECT_TRUE(h.head->is_training());
}

TEST(Module, ParameterCount) {
  Generator gen(7);
  EXPECT_EQ(Linear<float>(5, 7, gen).parameter_count(), 5 * 7 + 7);
  EXPECT_EQ(Linear<float>(5, 7, gen, false).parameter_count(), 5 * 7);
  EXPECT_EQ(Conv1d<float>(Conv1dLayerOptions{6, 4, 3, 1, 0, 1, 2}, gen).parameter_count(), 4 * 3 * 3 + 4);
  EXPECT_EQ(ConvTranspose1d<float>(ConvTranspose1dLayerOptions{4, 6, 4, 2, 1, 0, 2}, gen).parameter_count(),
            4 * 3 * 4 + 6);
  EXPECT_EQ(GroupNorm<float>(2, 6).parameter_count(), 12);
  EXPECT_EQ(GroupNorm<float>(GroupNormOptions{2, 6, 1e-5, false}).parameter_count(), 0);
  Holder<float> h(gen);
  EXPECT_EQ(h.parameter_count(), 3 + (12 + 4) + (12 + 3) + 6);  // buffers do not count
  EXPECT_EQ(Mish<float>().parameter_count(), 0);
}

TEST(Module, ZeroGrad) {
  Generator gen(8);
  Holder<float> h(gen);
  Variable<float> x(Tensor<float>::randn({2, 3}, gen));
  sum(h.forward(x)).backward();
  for (auto& [n, p] : h.named_parameters()) EXPECT_TRUE(p.grad().defined()) << n;
  h.zero_grad();
  for (auto& [n, p] : h.named_parameters()) {
    const Tensor<float> g = p.grad();
    if (!g.defined()) continue;
    for (float v : g.to_vector()) EXPECT_EQ(v, 0.0f) << n;
  }
  // A second backward after zero_grad gives the same gradients as the first (no stale accumulation).
  sum(h.forward(x)).backward();
  const Tensor<float> g1 = h.scale.grad().clone();
  h.zero_grad();
  sum(h.forward(x)).backward();
  EXPECT_TRUE(equal(g1, h.scale.grad()));
}

TEST(Module, CloneIsDeep) {
  Generator gen(9);
  Sequential<float> s;
  s.push_back(std::make_shared<Conv1d<float>>(Conv1dLayerOptions{3, 4, 3, 1, 1}, gen));
  s.push_back(std::make_shared<GroupNorm<float>>(2, 4));
  s.push_back(std::make_shared<Mish<float>>());
  s.push_back(std::make_shared<ConvTranspose1d<float>>(ConvTranspose1dLayerOptions{4, 2, 4, 2, 1}, gen));
  s.push_back(std::make_shared<Holder<float>>(gen));  // brings a parameter and a buffer of its own
  s.eval();
  const Tensor<float> xin = Tensor<float>::randn({2, 3, 3}, gen);  // layers 0-3 give [2, 2, 6]
  auto copy_base = s.clone();
  auto copy = std::dynamic_pointer_cast<Sequential<float>>(copy_base);
  ASSERT_NE(copy, nullptr);
  EXPECT_FALSE(copy->is_training());
  EXPECT_EQ(names_of(copy->named_parameters()), names_of(s.named_parameters()));
  // Same hyper-parameters and values: the outputs agree exactly. Only layers 0-3 run (Holder wants a
  // last axis of 3), through Sequentials sharing those layers.
  Sequential<float> front, front_copy;
  for (size_t i = 0; i < 4; ++i) {
    front.push_back(s[i]);
    front_copy.push_back((*copy)[i]);
  }
  const Tensor<float> y0 = front.forward(Variable<float>(xin)).value();
  const Tensor<float> y1 = front_copy.forward(Variable<float>(xin)).value();
  EXPECT_TRUE(equal(y0, y1));
  // Modifying the copy leaves the original alone: parameters and buffers.
  const auto orig_sd = s.state_dict();
  std::map<std::string, std::vector<float>> before;
  for (const auto& [n, t] : orig_sd) before[n] = t.to_vector();
  for (auto& [n, p] : copy->named_parameters()) p.value().fill_(7.0f);
  for (auto& [n, b] : copy->named_buffers()) b->fill_(7.0f);
  for (const auto& [n, t] : s.state_dict()) EXPECT_EQ(t.to_vector(), before[n]) << n;
  EXPECT_FALSE(equal(front.forward(Variable<float>(xin)).value(), front_copy.forward(Variable<float>(xin)).value()));
  // Every leaf module clones on its own and keeps its mode.
  Mish<float> m;
  m.eval();
  EXPECT_FALSE(m.clone()->is_training());
  Linear<float> lin(3, 2, gen);
  lin.eval();
  auto lc = std::dynamic_pointer_cast<Linear<float>>(lin.clone());
  ASSERT_NE(lc, nullptr);
  EXPECT_FALSE(lc->is_training());
  EXPECT_TRUE(equal(lc->weight.value(), lin.weight.value()));
  EXPECT_NE(lc->weight.value().data(), lin.weight.value().data());
}

// ---------------------------------------------------------------- default initialisation

// weights (and biases) ~ U(-b, b), b = 1/sqrt(fan_in): all inside, near the edge, variance b^2/3.
void expect_uniform(const Tensor<float>& t, double bound, const std::string& what) {
  const std::vector<float> v = t.to_vector();
  ASSERT_GT(v.size(), 100u) << what;
  double mean = 0, sq = 0, max_abs = 0;
  for (float x : v) {
    mean += x;
    sq += double(x) * x;
    max_abs = std::max(max_abs, std::abs(double(x)));
  }
  mean /= v.size();
  const double var = sq / v.size() - mean * mean;
  EXPECT_LE(max_abs, bound * (1 + 1e-6)) << what;
  EXPECT_GE(max_abs, bound * 0.95) << what;
  EXPECT_NEAR(mean, 0.0, 4 * bound / std::sqrt(3.0 * v.size())) << what;
  EXPECT_NEAR(var / (bound * bound / 3), 1.0, 0.1) << what;
}

TEST(Init, PyTorchDefaultBounds) {
  Generator gen(10);
  Linear<float> lin(200, 300, gen);
  expect_uniform(lin.weight.value(), 1 / std::sqrt(200.0), "Linear.weight");
  expect_uniform(lin.bias.value(), 1 / std::sqrt(200.0), "Linear.bias");

  Conv1d<float> conv(Conv1dLayerOptions{12, 160, 5, 1, 0, 1, 2}, gen);  // weight [160, 6, 5]: fan_in 30
  EXPECT_EQ(conv.weight.shape(), (Shape{160, 6, 5}));
  expect_uniform(conv.weight.value(), 1 / std::sqrt(30.0), "Conv1d.weight");
  expect_uniform(conv.bias.value(), 1 / std::sqrt(30.0), "Conv1d.bias");

  // ConvTranspose1d weight [in, out/groups, k]: fan_in = size(1) * k = out/groups * k = 6 * 4 = 24.
  ConvTranspose1d<float> convt(ConvTranspose1dLayerOptions{160, 12, 4, 2, 1, 0, 2}, gen);
  EXPECT_EQ(convt.weight.shape(), (Shape{160, 6, 4}));
  EXPECT_EQ(init::fan_in(convt.weight.shape()), 24);
  expect_uniform(convt.weight.value(), 1 / std::sqrt(24.0), "ConvTranspose1d.weight");
  ConvTranspose1d<float> convt_wide(ConvTranspose1dLayerOptions{4, 200, 1}, gen);  // 200 biases, fan_in 200
  expect_uniform(convt_wide.bias.value(), 1 / std::sqrt(200.0), "ConvTranspose1d.bias");

  GroupNorm<float> gn(4, 8);
  EXPECT_EQ(gn.weight.value().to_vector(), std::vector<float>(8, 1.0f));
  EXPECT_EQ(gn.bias.value().to_vector(), std::vector<float>(8, 0.0f));
  LayerNorm<float> ln(5);
  EXPECT_EQ(ln.weight.value().to_vector(), std::vector<float>(5, 1.0f));
  EXPECT_EQ(ln.bias.value().to_vector(), std::vector<float>(5, 0.0f));
}

TEST(Init, SeedDeterminesWeights) {
  Generator a(11), b(11), c(12);
  Linear<float> la(4, 3, a), lb(4, 3, b), lc(4, 3, c);
  EXPECT_TRUE(equal(la.weight.value(), lb.weight.value()));
  EXPECT_FALSE(equal(la.weight.value(), lc.weight.value()));
}

// ---------------------------------------------------------------- load_state_dict

std::shared_ptr<Sequential<float>> small_net(uint64_t seed) {
  Generator gen(seed);
  auto s = std::make_shared<Sequential<float>>();
  s->push_back(std::make_shared<Linear<float>>(3, 4, gen));
  s->push_back(std::make_shared<ReLU<float>>());
  s->push_back(std::make_shared<Linear<float>>(4, 2, gen));
  return s;
}

StateDict<float> deep_copy(const StateDict<float>& sd) {
  StateDict<float> out;
  for (const auto& [n, t] : sd) out.emplace(n, t.clone());
  return out;
}

TEST(LoadStateDict, StrictLoadsEverythingAsCopies) {
  auto dst = small_net(20);
  auto src = small_net(21);
  StateDict<float> sd = deep_copy(src->state_dict());
  const LoadStateDictReport r = load_state_dict(*dst, sd);
  EXPECT_TRUE(r.ok());
  EXPECT_TRUE(r.missing.empty() && r.unexpected.empty() && r.ignored.empty() && r.mismatched.empty());
  for (const auto& [n, t] : dst->state_dict()) EXPECT_TRUE(equal(t, sd.at(n))) << n;
  sd.at("0.weight").fill_(9.0f);  // the module holds its own copy
  EXPECT_FALSE(equal(dst->state_dict().at("0.weight"), sd.at("0.weight")));
}

TEST(LoadStateDict, StrictFailureListsEverythingAndLoadsNothing) {
  auto dst = small_net(22);
  StateDict<float> before = deep_copy(dst->state_dict());
  StateDict<float> sd = deep_copy(small_net(23)->state_dict());
  sd.erase("2.bias");                                  // missing
  sd.emplace("3.weight", Tensor<float>::ones({2}));    // unexpected
  sd["0.weight"] = Tensor<float>::ones({4, 2});        // mismatched
  try {
    load_state_dict(*dst, sd);
    FAIL() << "strict load_state_dict did not throw";
  } catch (const Error& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find("2.bias"), std::string::npos) << msg;
    EXPECT_NE(msg.find("3.weight"), std::string::npos) << msg;
    EXPECT_NE(msg.find("0.weight"), std::string::npos) << msg;
    EXPECT_NE(msg.find("[4, 3]"), std::string::npos) << msg;
    EXPECT_NE(msg.find("[4, 2]"), std::string::npos) << msg;
    EXPECT_NE(msg.find("missing"), std::string::npos) << msg;
    EXPECT_NE(msg.find("unexpected"), std::string::npos) << msg;
  }
  // Nothing loaded, not even the keys that matched (0.bias, 2.weight).
  for (const auto& [n, t] : dst->state_dict()) EXPECT_TRUE(equal(t, before.at(n))) << n;
}

TEST(LoadStateDict, NonStrictReportsAndLoadsTheRest) {
  auto dst = small_net(24);
  const StateDict<float> before = deep_copy(dst->state_dict());
  StateDict<float> sd = deep_copy(small_net(25)->state_dict());
  sd.erase("2.bias");
  sd.emplace("3.weight", Tensor<float>::ones({2}));
  sd["0.weight"] = Tensor<float>::ones({4, 2});
  LoadOptions opt;
  opt.strict = false;
  const LoadStateDictReport r = load_state_dict(*dst, sd, opt);
  EXPECT_FALSE(r.ok());
  EXPECT_EQ(r.missing, std::vector<std::string>{"2.bias"});
  EXPECT_EQ(r.unexpected, std::vector<std::string>{"3.weight"});
  ASSERT_EQ(r.mismatched.size(), 1u);
  EXPECT_NE(r.mismatched[0].find("0.weight"), std::string::npos);
  EXPECT_NE(r.mismatched[0].find("module [4, 3]"), std::string::npos) << r.mismatched[0];
  EXPECT_NE(r.mismatched[0].find("source [4, 2]"), std::string::npos) << r.mismatched[0];
  const StateDict<float> after = dst->state_dict();
  EXPECT_TRUE(equal(after.at("0.bias"), sd.at("0.bias")));
  EXPECT_TRUE(equal(after.at("2.weight"), sd.at("2.weight")));
  EXPECT_TRUE(equal(after.at("0.weight"), before.at("0.weight")));  // mismatched: left alone
  EXPECT_TRUE(equal(after.at("2.bias"), before.at("2.bias")));      // missing: left alone
  EXPECT_NE(r.summary().find("2.bias"), std::string::npos);
}

TEST(LoadStateDict, IgnoredPrefixesAndComponentPrefix) {
  auto dst = small_net(26);
  StateDict<float> sd;
  for (const auto& [n, t] : small_net(27)->state_dict()) sd.emplace("model." + n, t.clone());
  sd.emplace("model.decs.0.weight", Tensor<float>::ones({2, 2}));
  sd.emplace("model.pose_predictor.x", Tensor<float>::ones({1}));
  sd.emplace("obs_encoder.w", Tensor<float>::ones({1}));  // another component: neither unexpected nor ignored
  LoadOptions opt;
  opt.prefix = "model.";
  opt.ignore_prefixes = {"model.decs.", "model.pose_predictor."};
  const LoadStateDictReport r = load_state_dict(*dst, sd, opt);  // strict, passes: ignored keys are not errors
  EXPECT_TRUE(r.ok());
  EXPECT_EQ(r.ignored, (std::vector<std::string>{"model.decs.0.weight", "model.pose_predictor.x"}));
  EXPECT_TRUE(r.unexpected.empty());
  EXPECT_TRUE(equal(dst->state_dict().at("2.bias"), sd.at("model.2.bias")));
  // Without the ignore list the same keys are unexpected and strict fails.
  opt.ignore_prefixes.clear();
  EXPECT_THROW(load_state_dict(*dst, sd, opt), Error);
}

TEST(LoadStateDict, LoadsBuffersInPlace) {
  Generator gen(28);
  Holder<float> h(gen);
  const float* slot = h.running.data();
  StateDict<float> sd = deep_copy(h.state_dict());
  sd.at("running").fill_(-1.5f);
  load_state_dict(h, sd);
  EXPECT_EQ(h.running.data(), slot);  // the module's handle still sees the buffer
  EXPECT_EQ(h.running.to_vector(), std::vector<float>(3, -1.5f));
}

std::string temp_path(const std::string& name) {
  return std::string(FOREDIFF_GOLDEN_DIR) + "/../nn_tmp_" + name + ".safetensors";
}

// Values exactly representable in F16 and BF16 (multiples of 1/8 in [-4, 4]), so conversion is exact.
StateDict<float> representable_state(const Module<float>& m) {
  StateDict<float> out;
  int k = 0;
  for (const auto& [n, t] : m.state_dict()) {
    std::vector<float> v(t.numel());
    for (auto& x : v) x = static_cast<float>((k++ % 65) - 32) / 8.0f;
    out.emplace(n, Tensor<float>::from_vector(t.shape(), v));
  }
  return out;
}

TEST(LoadStateDict, FromF16Bf16F64FilesIntoFloat) {
  auto dst = small_net(29);
  const StateDict<float> want = representable_state(*dst);
  for (DType d : {DType::F16, DType::BF16, DType::F64, DType::F32}) {
    SafetensorsWriter w;
    for (const auto& [n, t] : want) {
      if (d == DType::F64) {
        w.add(n, t.to<double>());
      } else {
        w.add(n, t, d);
      }
    }
    const std::string path = temp_path(dtype_name(d));
    w.write(path);
    auto m = small_net(30);
    const LoadStateDictReport r = load_state_dict_file(*m, path);
    EXPECT_TRUE(r.ok()) << dtype_name(d);
    for (const auto& [n, t] : m->state_dict()) EXPECT_TRUE(equal(t, want.at(n))) << dtype_name(d) << " " << n;
    std::remove(path.c_str());
  }
}

TEST(LoadStateDict, FloatFileIntoDoubleModuleAndIntegerTensorRejected) {
  Generator gen(31);
  Linear<double> lin(3, 2, gen);
  SafetensorsWriter w;
  w.add("weight", Tensor<float>::full({2, 3}, 0.25f));
  w.add("bias", Tensor<int64_t>::full({2}, 1));
  const std::string path = temp_path("mixed");
  w.write(path);
  LoadOptions opt;
  opt.strict = false;
  EXPECT_THROW(load_state_dict_file(lin, path, opt), Error);  // bias is I64
  SafetensorsWriter w2;
  w2.add("weight", Tensor<float>::full({2, 3}, 0.25f));
  w2.add("bias", Tensor<float>::full({2}, -0.5f));
  w2.write(path);
  EXPECT_TRUE(load_state_dict_file(lin, path).ok());
  EXPECT_EQ(lin.weight.value().to_vector(), std::vector<double>(6, 0.25));
  EXPECT_EQ(lin.bias.value().to_vector(), std::vector<double>(2, -0.5));
  std::remove(path.c_str());
  EXPECT_THROW(load_state_dict_file(lin, path), Error);  // no such file
}

// ---------------------------------------------------------------- error paths

TEST(ModuleErrors, DuplicateAndInvalidNames) {
  Generator gen(32);
  Bare<float> m;
  m.register_parameter("w", Tensor<float>::ones({2}));
  EXPECT_THROW(m.register_parameter("w", Tensor<float>::ones({2})), Error);
  EXPECT_THROW(m.register_buffer("w", Tensor<float>::ones({2})), Error);
  EXPECT_THROW(m.register_module("w", std::make_shared<Mish<float>>()), Error);
  m.register_module("child", std::make_shared<Mish<float>>());
  EXPECT_THROW(m.register_parameter("child", Tensor<float>::ones({1})), Error);
  EXPECT_THROW(m.register_parameter("a.b", Tensor<float>::ones({1})), Error);
  EXPECT_THROW(m.register_parameter("", Tensor<float>::ones({1})), Error);
  EXPECT_THROW(m.register_module("null", std::shared_ptr<Mish<float>>()), Error);
  EXPECT_THROW(m.child("nope"), Error);
  EXPECT_THROW(m.clone(), Error);  // Bare does not implement clone
  try {
    m.register_parameter("w", Tensor<float>::ones({2}));
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("'w'"), std::string::npos) << e.what();
  }
}

TEST(ModuleErrors, InvalidOptions) {
  Generator gen(33);
  EXPECT_THROW(Linear<float>(0, 3, gen), Error);
  EXPECT_THROW(Linear<float>(3, -1, gen), Error);
  EXPECT_THROW(Conv1d<float>(Conv1dLayerOptions{6, 4, 3, 1, 0, 1, 4}, gen), Error);  // 6 % 4
  EXPECT_THROW(Conv1d<float>(Conv1dLayerOptions{4, 4, 0}, gen), Error);
  EXPECT_THROW(ConvTranspose1d<float>(ConvTranspose1dLayerOptions{4, 6, 3, 1, 0, 0, 4}, gen), Error);
  EXPECT_THROW(GroupNorm<float>(4, 6), Error);
  EXPECT_THROW(GroupNorm<float>(0, 6), Error);
  EXPECT_THROW(LayerNorm<float>(LayerNormOptions{{}}), Error);
  EXPECT_THROW(LayerNorm<float>(LayerNormOptions{{3, 0}}), Error);
  Linear<float> lin(3, 2, gen);
  EXPECT_THROW(lin.forward(Variable<float>(Tensor<float>::ones({2, 4}))), Error);
}

TEST(ModuleErrors, CopyStateFromRequiresSameStructure) {
  auto a = small_net(34);
  Generator gen(35);
  Sequential<float> b;
  b.push_back(std::make_shared<Linear<float>>(3, 5, gen));
  EXPECT_THROW(a->copy_state_from(b), Error);
}

// ---------------------------------------------------------------- layer parity with torch

template <class T>
struct Golden {
  SafetensorsFile file;
  Tensor<T> get(const std::string& n) const { return file.get<T>(n); }
};

template <class T>
std::shared_ptr<UnaryModule<T>> build(const std::string& name) {
  Generator gen(0);  // values are replaced by the torch state dict
  if (name == "linear") return std::make_shared<Linear<T>>(5, 7, gen);
  if (name == "linear_nobias") return std::make_shared<Linear<T>>(5, 3, gen, false);
  if (name == "conv1d") return std::make_shared<Conv1d<T>>(Conv1dLayerOptions{6, 4, 3, 2, 1, 1, 2}, gen);
  if (name == "conv1d_dilated") return std::make_shared<Conv1d<T>>(Conv1dLayerOptions{3, 5, 3, 1, 2, 2, 1}, gen);
  if (name == "conv_transpose1d")
    return std::make_shared<ConvTranspose1d<T>>(ConvTranspose1dLayerOptions{4, 6, 4, 2, 1, 1, 2}, gen);
  if (name == "conv_transpose1d_plain")
    return std::make_shared<ConvTranspose1d<T>>(ConvTranspose1dLayerOptions{3, 5, 3}, gen);
  if (name == "group_norm") return std::make_shared<GroupNorm<T>>(2, 6);
  if (name == "layer_norm") return std::make_shared<LayerNorm<T>>(8);
  if (name == "mish") return std::make_shared<Mish<T>>();
  if (name == "relu") return std::make_shared<ReLU<T>>();
  if (name == "silu") return std::make_shared<SiLU<T>>();
  if (name == "sequential") {
    auto s = std::make_shared<Sequential<T>>();
    s->push_back(std::make_shared<Conv1d<T>>(Conv1dLayerOptions{3, 8, 5, 1, 2}, gen));
    s->push_back(std::make_shared<GroupNorm<T>>(2, 8));
    s->push_back(std::make_shared<Mish<T>>());
    s->push_back(std::make_shared<ConvTranspose1d<T>>(ConvTranspose1dLayerOptions{8, 4, 4, 2, 1}, gen));
    s->push_back(std::make_shared<SiLU<T>>());
    s->push_back(std::make_shared<Linear<T>>(12, 5, gen));
    s->push_back(std::make_shared<ReLU<T>>());
    s->push_back(std::make_shared<LayerNorm<T>>(5));
    return s;
  }
  fail("build: unknown case ", name);
}

template <class T>
class LayerParity : public ::testing::Test {};
using ScalarTypes = ::testing::Types<float, double>;
TYPED_TEST_SUITE(LayerParity, ScalarTypes);

TYPED_TEST(LayerParity, ForwardAndGradientsMatchTorch) {
  using T = TypeParam;
  const bool is_float = std::is_same<T, float>::value;
  const double tol = is_float ? 1e-6 : 1e-12;
  const std::vector<std::string> cases{"linear",        "linear_nobias",          "conv1d", "conv1d_dilated",
                                       "conv_transpose1d", "conv_transpose1d_plain", "group_norm", "layer_norm",
                                       "mish",          "relu",                   "silu",   "sequential"};
  const auto nothing_before_the_load = [](UnaryModule<T>&, const SafetensorsFile&) {};
  test_support::expect_cases_parity<T>(cases, "nn_", build<T>, nothing_before_the_load, tol,
                                       /*floor_at_input_gradient=*/false, "layers");
}

}  // namespace
}  // namespace forediff
