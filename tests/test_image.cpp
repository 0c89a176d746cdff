// Image layers and encoders: finite-difference gradchecks in double of conv2d, max_pool2d,
// adaptive_avg_pool2d, crop2d and spatial_softmax; PyTorch parity of the layers
// (tests/reference/gen_image.py: forward, input and parameter gradients, float and double); the crops'
// offsets; the encoders' state-dict names against robomimic's / diffusion_policy's, a strict load of the
// PyTorch weights, and the whole ResNet-18-GroupNorm encoders against their PyTorch twins
// (tests/reference/torch_image_encoders.py); thread-count determinism and error messages.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <functional>
#include <limits>
#include <map>
#include <set>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/autograd/gradcheck.hpp"
#include "forediff/autograd/image_functions.hpp"
#include "forediff/io/safetensors.hpp"
#include "forediff/models/image_encoder.hpp"
#include "forediff/models/resnet.hpp"
#include "forediff/nn/image_layers.hpp"
#include "forediff/nn/safetensors_source.hpp"
#include "forediff/nn/state_dict.hpp"
#include "forediff/ops/panel_gemm.hpp"
#include "gradcheck_cases.hpp"
#include "layer_parity.hpp"

namespace forediff {
namespace {

using test_support::expect_gradcheck;
using test_support::Inputs;
using test_support::leaf;
using test_support::max_abs;
using test_support::randn;
using test_support::relative_error;
using test_support::VarD;

std::string golden(const std::string& name) {
  return std::string(FOREDIFF_GOLDEN_DIR) + "/" + name + ".safetensors";
}

// ---------------------------------------------------------------------------------------------------
// Gradchecks (double, finite differences, random cotangent, accumulation into pre-filled grads).

TEST(ImageGradcheck, Conv2d) {
  struct Case {
    const char* name;
    Shape x, w;
    bool bias;
    Conv2dOptions o;
  };
  const Case cases[] = {
      {"3x3 stride 1 padding 1", {2, 3, 5, 4}, {4, 3, 3, 3}, true, Conv2dOptions::square(1, 1)},
      {"3x3 stride 2 padding 1", {2, 2, 7, 6}, {3, 2, 3, 3}, true, Conv2dOptions::square(2, 1)},
      {"7x7 stride 2 padding 3, no bias", {1, 2, 9, 8}, {2, 2, 7, 7}, false, Conv2dOptions::square(2, 3)},
      {"1x1 pointwise", {2, 4, 3, 3}, {3, 4, 1, 1}, true, {}},
      {"1x1 stride 2 (ResNet shortcut)", {2, 3, 5, 4}, {2, 3, 1, 1}, false, Conv2dOptions::square(2, 0)},
      {"2x3 kernel, mixed strides and padding", {2, 2, 6, 7}, {3, 2, 2, 3}, true, {2, 1, 1, 2}},
  };
  for (const Case& c : cases) {
    const Conv2dOptions o = c.o;
    auto f = [o](const Inputs& v) { return conv2d(v[0], v[1], v[2], o); };
    expect_gradcheck(f, {leaf(c.x, 1), leaf(c.w, 2), c.bias ? leaf({c.w[0]}, 3) : VarD()}, c.name);
  }
  auto f = [](const Inputs& v) { return conv2d(v[0], v[1], v[2], Conv2dOptions::square(2, 1)); };
  // A non-contiguous input (stored [B, C, W, H]) and weight; only the input, or only the weight, needs a
  // gradient.
  VarD xt(randn({2, 3, 5, 6}, 4).transpose(2, 3), true);
  VarD wt(randn({2, 3, 3, 3}, 5).transpose(2, 3), true);
  expect_gradcheck(f, {xt, wt, leaf({2}, 6)}, "non-contiguous input and weight");
  expect_gradcheck(f, {leaf({2, 3, 6, 5}, 7), VarD(randn({2, 3, 3, 3}, 8)), VarD()}, "input only");
  expect_gradcheck(f, {VarD(randn({2, 3, 6, 5}, 9)), leaf({2, 3, 3, 3}, 10), leaf({2}, 11)},
                   "weight and bias only");
}

TEST(ImageGradcheck, PoolingAndCrop) {
  // Distinct values keep the max away from ties, where the finite difference would straddle two branches.
  expect_gradcheck([](const Inputs& v) { return max_pool2d(v[0], MaxPool2dOptions::square(3, 2, 1)); },
                   {leaf({2, 2, 7, 6}, 1)}, "max_pool2d 3 / 2 / 1");
  expect_gradcheck(
      [](const Inputs& v) {
        return max_pool2d(v[0], MaxPool2dOptions{2, 3, 2, 1, 0, 1});
      },
      {leaf({1, 2, 5, 6}, 2)}, "max_pool2d 2x3, overlapping columns");
  expect_gradcheck([](const Inputs& v) { return adaptive_avg_pool2d(v[0], 1, 1); }, {leaf({2, 3, 4, 5}, 3)},
                   "adaptive_avg_pool2d 1x1");
  expect_gradcheck([](const Inputs& v) { return adaptive_avg_pool2d(v[0], 3, 2); }, {leaf({2, 2, 5, 7}, 4)},
                   "adaptive_avg_pool2d 3x2 (overlapping bins)");
  const std::vector<CropOffset> offsets{{0, 2}, {1, 0}};
  expect_gradcheck([offsets](const Inputs& v) { return crop2d(v[0], offsets, 3, 4); },
                   {leaf({2, 2, 5, 6}, 5)}, "crop2d");
}

TEST(ImageGradcheck, SpatialSoftmax) {
  Tensor<double> px, py;
  spatial_softmax_grids(3, 4, &px, &py);
  auto f = [px, py](const Inputs& v) { return spatial_softmax(v[0], v[1], px, py); };
  VarD t(Tensor<double>::full({1}, 0.7), true);
  expect_gradcheck(f, {leaf({2, 3, 3, 4}, 1), t}, "features and learnable temperature");
  expect_gradcheck(f, {leaf({2, 3, 3, 4}, 2), VarD(Tensor<double>::full({1}, 1.3))},
                   "features, fixed temperature");
  expect_gradcheck(f, {VarD(randn({1, 2, 3, 4}, 3)), VarD(Tensor<double>::full({1}, 0.9), true)},
                   "temperature only");
}

TEST(ImageGradcheck, TrunkChain) {
  // conv -> group_norm -> relu -> max_pool -> keypoint conv -> spatial softmax: gradients flow through all.
  Tensor<double> px, py;
  spatial_softmax_grids(3, 3, &px, &py);
  auto f = [px, py](const Inputs& v) {
    VarD h = relu(group_norm(conv2d(v[0], v[1], VarD(), Conv2dOptions::square(2, 1)), 2, v[2], v[3]));
    h = max_pool2d(h, MaxPool2dOptions::square(3, 2, 1));
    h = conv2d(h, v[4], v[5]);
    return spatial_softmax(h, VarD(Tensor<double>::full({1}, 1.0)), px, py);
  };
  expect_gradcheck(f,
                   {leaf({2, 2, 11, 10}, 1), leaf({4, 2, 3, 3}, 2), leaf({4}, 3), leaf({4}, 4),
                    leaf({3, 4, 1, 1}, 5), leaf({3}, 6)},
                   "trunk chain");
}

// ---------------------------------------------------------------------------------------------------
// Layer parity with torch (gen_image.py).

template <class T>
std::shared_ptr<UnaryModule<T>> build_layer(const std::string& name) {
  Generator gen(0);  // values are replaced by the torch state dict
  if (name == "conv2d_s2p1") return std::make_shared<Conv2d<T>>(Conv2dLayerOptions{3, 4, 3, 2, 1}, gen);
  if (name == "conv2d_7x7_nobias")
    return std::make_shared<Conv2d<T>>(Conv2dLayerOptions{3, 6, 7, 2, 3, false}, gen);
  if (name == "conv2d_1x1") return std::make_shared<Conv2d<T>>(Conv2dLayerOptions{5, 4, 1}, gen);
  if (name == "conv2d_k2s3") return std::make_shared<Conv2d<T>>(Conv2dLayerOptions{2, 3, 2, 3}, gen);
  if (name == "max_pool2d_k3s2p1") return std::make_shared<MaxPool2d<T>>(3, 2, 1);
  if (name == "max_pool2d_k2") return std::make_shared<MaxPool2d<T>>(2, 2, 0);
  if (name == "group_norm_2d") return std::make_shared<GroupNorm<T>>(2, 8);
  if (name == "adaptive_avg_pool2d_1") return std::make_shared<AdaptiveAvgPool2d<T>>(1, 1);
  if (name == "adaptive_avg_pool2d_2x3") return std::make_shared<AdaptiveAvgPool2d<T>>(2, 3);
  if (name == "spatial_softmax")
    return std::make_shared<SpatialSoftmax<T>>(SpatialSoftmaxOptions{6, 3, 4, 5, 0.7}, gen);
  if (name == "spatial_softmax_learnable")
    return std::make_shared<SpatialSoftmax<T>>(SpatialSoftmaxOptions{6, 3, 4, 5, 1.3, true}, gen);
  if (name == "spatial_softmax_no_kp")
    return std::make_shared<SpatialSoftmax<T>>(SpatialSoftmaxOptions{4, 2, 5, 0}, gen);
  auto eval_crop = [](int64_t h, int64_t w) {
    auto c = std::make_shared<CropRandomizer<T>>(h, w);
    c->eval();
    return c;
  };
  if (name == "center_crop") return eval_crop(6, 5);
  if (name == "center_crop_ties_even") return eval_crop(5, 4);
  if (name == "basic_block_down") return std::make_shared<BasicBlock<T>>(16, 32, 2, ResNet18Options{}, gen);
  fail("build_layer: unknown case ", name);
}

template <class T>
class ImageParity : public ::testing::Test {};
using ScalarTypes = ::testing::Types<float, double>;
TYPED_TEST_SUITE(ImageParity, ScalarTypes);

TYPED_TEST(ImageParity, LayersMatchTorch) {
  using T = TypeParam;
  const bool is_float = std::is_same<T, float>::value;
  const double tol = is_float ? 2e-6 : 1e-12;
  const std::vector<std::string> cases{
      "conv2d_s2p1",     "conv2d_7x7_nobias",         "conv2d_1x1",
      "conv2d_k2s3",     "max_pool2d_k3s2p1",         "max_pool2d_k2",
      "group_norm_2d",   "adaptive_avg_pool2d_1",     "adaptive_avg_pool2d_2x3",
      "spatial_softmax", "spatial_softmax_learnable", "spatial_softmax_no_kp",
      "center_crop",     "center_crop_ties_even",     "basic_block_down"};
  // The module's own buffers (spatial softmax grids) must equal robomimic's before the load replaces them.
  const auto grids_match = [](UnaryModule<T>& module, const SafetensorsFile& file) {
    for (auto& [n, b] : module.named_buffers()) {
      if (n != "pos_x" && n != "pos_y") continue;
      EXPECT_EQ(relative_error(*b, file.get<T>("state." + n)), 0.0) << n;
    }
  };
  test_support::expect_cases_parity<T>(cases, "image_", build_layer<T>, grids_match, tol,
                                       /*floor_at_input_gradient=*/true, "image layers");
}

TYPED_TEST(ImageParity, CropAtExplicitOffsetsMatchesTorch) {
  using T = TypeParam;
  const bool is_float = std::is_same<T, float>::value;
  const SafetensorsFile file =
      SafetensorsFile::read(golden(std::string("image_crop_offsets_") + (is_float ? "f32" : "f64")));
  const Tensor<int64_t> o = file.get<int64_t>("offsets");
  std::vector<CropOffset> offsets;
  for (int64_t b = 0; b < o.size(0); ++b) offsets.push_back({o.at({b, 0}), o.at({b, 1})});
  Variable<T> x(file.get<T>("input"), true);
  Variable<T> y = crop2d(x, offsets, 4, 5);
  EXPECT_EQ(relative_error(y.value(), file.get<T>("output")), 0.0);
  y.backward(file.get<T>("cotangent"));
  EXPECT_EQ(relative_error(x.grad(), file.get<T>("grad.input")), 0.0);
}

// ---------------------------------------------------------------------------------------------------
// Crop offsets.

TEST(ImageCrop, CenterOffsetRoundsHalfToEvenAsTorchvision) {
  // Python's round((L - l) / 2): 1.5 -> 2, 2.5 -> 2, 3.5 -> 4.
  EXPECT_EQ(center_crop_offset(84, 76), 4);
  EXPECT_EQ(center_crop_offset(9, 6), 2);
  EXPECT_EQ(center_crop_offset(10, 5), 2);
  EXPECT_EQ(center_crop_offset(11, 4), 4);
  EXPECT_EQ(center_crop_offset(7, 7), 0);
  EXPECT_THROW(center_crop_offset(7, 8), Error);
}

TEST(ImageCrop, RandomOffsetsAreReproducibleAndFollowRobomimic) {
  Generator a(11), b(11);
  const auto oa = random_crop_offsets(400, 84, 80, 76, 76, a),
             ob = random_crop_offsets(400, 84, 80, 76, 76, b);
  std::set<int64_t> tops, lefts;
  for (size_t i = 0; i < oa.size(); ++i) {
    EXPECT_EQ(oa[i].top, ob[i].top);
    EXPECT_EQ(oa[i].left, ob[i].left);
    tops.insert(oa[i].top);
    lefts.insert(oa[i].left);
  }
  // floor(u * (L - l)) with u in [0, 1): every offset in [0, L - l), never L - l itself.
  EXPECT_EQ(tops, (std::set<int64_t>{0, 1, 2, 3, 4, 5, 6, 7}));
  EXPECT_EQ(lefts, (std::set<int64_t>{0, 1, 2, 3}));
  // The formula, draw by draw: all tops first, then all lefts.
  Generator c(5);
  const auto oc = random_crop_offsets(3, 20, 30, 10, 12, c);
  Generator d(5);
  std::vector<double> u;
  for (int i = 0; i < 6; ++i) u.push_back(d.uniform_double());
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(oc[i].top, static_cast<int64_t>(10 * u[i]));
    EXPECT_EQ(oc[i].left, static_cast<int64_t>(18 * u[3 + i]));
  }
}

TEST(ImageCrop, RandomizerCropsRandomlyInTrainingAndCentredInEval) {
  Generator gen(3);
  Variable<float> x(Tensor<float>::randn({6, 2, 10, 12}, gen));
  CropRandomizer<float> a(6, 8, /*seed=*/42), b(6, 8, 42);
  const Tensor<float> ya = a.forward(x).value(), yb = b.forward(x).value();
  EXPECT_EQ(ya.to_vector(), yb.to_vector());  // one seed, one crop sequence
  Generator same(42);
  const auto offsets = random_crop_offsets(6, 10, 12, 6, 8, same);
  EXPECT_EQ(ya.to_vector(), crop2d(x.value(), offsets, 6, 8).to_vector());
  a.eval();
  const std::vector<CropOffset> centre(6, CropOffset{2, 2});
  EXPECT_EQ(a.forward(x).value().to_vector(), crop2d(x.value(), centre, 6, 8).to_vector());
}

// ---------------------------------------------------------------------------------------------------
// Encoders: names, loading, whole-trunk parity.

RobomimicObsEncoderOptions robomimic_options(int64_t image, int64_t crop) {
  RobomimicObsEncoderOptions o;
  o.rgb = {RgbKey{"img", 3, image, image}};
  o.low_dim = {LowDimKey{"agent_pos", 4}};
  o.order = {"img", "agent_pos"};
  o.crop_h = o.crop_w = crop;
  return o;
}
MultiImageObsEncoderOptions multi_options() {
  MultiImageObsEncoderOptions o;
  o.rgb = {RgbKey{"img", 3, 40, 40}};
  o.low_dim = {LowDimKey{"agent_pos", 4}};
  o.crop_h = o.crop_w = 32;
  return o;
}

std::map<std::string, Shape> names_in_metadata(const SafetensorsFile& f, const std::string& key) {
  std::map<std::string, Shape> out;
  for (const auto& item : nlohmann::json::parse(f.metadata().at(key))) out[item[0]] = item[1].get<Shape>();
  return out;
}

TEST(ImageEncoder, StateDictNamesAreRobomimicsAndDiffusionPolicys) {
  const SafetensorsFile w = SafetensorsFile::read(golden("image_encoder_weights"));
  Generator gen(1);
  RobomimicObsEncoder<float> robo(robomimic_options(80, 76), gen);
  std::map<std::string, Shape> mine;
  for (auto& [n, t] : robo.state_dict()) mine[n] = t.shape();
  // PyTorch's state dict also lists VisualCore's backbone / pool aliases; they are what the encoder ignores.
  std::map<std::string, Shape> torch_names = names_in_metadata(w, "robomimic_names");
  std::map<std::string, Shape> canonical;
  const auto aliases = robo.checkpoint_alias_prefixes();
  ASSERT_EQ(aliases.size(), 2u);
  size_t alias_count = 0;
  for (const auto& [n, s] : torch_names) {
    const bool alias = n.rfind(aliases[0], 0) == 0 || n.rfind(aliases[1], 0) == 0;
    alias_count += alias;
    if (!alias) canonical[n] = s;
  }
  EXPECT_EQ(alias_count, 65u);  // the trunk's 60 parameters and the pool's 5 tensors
  EXPECT_EQ(mine, canonical);
  EXPECT_EQ(mine.count("obs_nets.img.nets.0.nets.0.weight"), 1u);
  EXPECT_EQ(mine.at("obs_nets.img.nets.0.nets.5.0.downsample.1.weight"), (Shape{128}));
  EXPECT_EQ(mine.at("obs_nets.img.nets.1.pos_x"), (Shape{1, 9}));
  EXPECT_EQ(mine.at("obs_nets.img.nets.3.weight"), (Shape{64, 64}));
  EXPECT_EQ(robo.feature_dim(), 68);

  MultiImageObsEncoder<float> multi(multi_options(), gen);
  std::map<std::string, Shape> mine_multi;
  for (auto& [n, t] : multi.state_dict()) mine_multi[n] = t.shape();
  EXPECT_EQ(mine_multi, names_in_metadata(w, "multi_image_names"));
  EXPECT_EQ(multi.feature_dim(), 516);
}

// The robomimic weights file loaded strictly (aliases ignored) into a robomimic encoder.
template <class T>
void load_robomimic(RobomimicObsEncoder<T>& enc, bool keep_own_grids) {
  const SafetensorsFile w = SafetensorsFile::read(golden("image_encoder_weights"));
  LoadOptions opt;
  opt.ignore_prefixes = enc.checkpoint_alias_prefixes();
  if (keep_own_grids) {
    opt.strict = false;
    const LoadStateDictReport r = load_state_dict(enc, safetensors_source<T>(w), opt);
    EXPECT_TRUE(r.missing.empty() && r.unexpected.empty()) << r.summary();
    EXPECT_EQ(r.mismatched.size(), 2u) << r.summary();  // pos_x and pos_y of another feature-map size
  } else {
    const LoadStateDictReport r = load_state_dict(enc, safetensors_source<T>(w), opt);
    EXPECT_EQ(r.ignored.size(), 5u);  // the pool aliases in the file: nets.weight/bias, temperature, pos_x/y
  }
}

// The same trunk weights under torchvision's names (nets.0.nets.<i>.rest -> <child i>.rest).
template <class T>
void load_multi(MultiImageObsEncoder<T>& enc) {
  const SafetensorsFile w = SafetensorsFile::read(golden("image_encoder_weights"));
  const char* children[] = {"conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4"};
  StateDict<T> sd;
  const std::string from = "obs_nets.img.nets.0.nets.";
  for (const auto& n : w.names()) {
    if (n.rfind(from, 0) != 0) continue;
    const std::string rest = n.substr(from.size());
    const size_t dot = rest.find('.');
    sd["key_model_map.img." + std::string(children[std::stoi(rest.substr(0, dot))]) + rest.substr(dot)] =
        w.get<T>(n);
  }
  load_state_dict(enc, sd);  // strict
}

// Compares an encoder run with the golden file: output, input gradients and every parameter's gradient
// (in full, or at the sampled elements plus the whole gradient's norm). Returns the worst error.
template <class T, class Encoder>
double expect_encoder_parity(Encoder& enc, const SafetensorsFile& f, double tol) {
  ObservationBatch<T> obs;
  for (const std::string k : {"img", "agent_pos"}) obs[k] = Variable<T>(f.get<T>("input." + k), true);
  Variable<T> y = enc.forward(obs);
  double worst = relative_error(y.value(), f.get<T>("output"));
  EXPECT_LE(worst, tol) << "output";
  y.backward(f.get<T>("cotangent"));
  for (const std::string k : {"img", "agent_pos"}) {
    const double e = relative_error(obs[k].grad(), f.get<T>("grad.input." + k));
    EXPECT_LE(e, tol) << "grad.input." << k;
    worst = std::max(worst, e);
  }
  size_t checked = 0;
  const double grad_scale = max_abs(f.get<T>("grad.input.img"));  // the floor for gradients that are zero
  for (auto& [n, p] : enc.named_parameters()) {
    EXPECT_TRUE(p.grad().defined()) << n;
    if (!p.grad().defined()) continue;
    const Tensor<T> g = p.grad().contiguous();
    double e;
    if (f.contains("grad." + n)) {
      e = relative_error(g, f.get<T>("grad." + n), grad_scale);
    } else {
      const Tensor<T> ref = f.get<T>("grad_sample." + n);
      Tensor<T> sample({ref.numel()});
      for (int64_t j = 0; j < ref.numel(); ++j) sample.data()[j] = g.data()[(j * 7919) % g.numel()];
      double norm = 0;
      for (int64_t i = 0; i < g.numel(); ++i) norm += double(g.data()[i]) * double(g.data()[i]);
      const double ref_norm = f.get<double>("grad_norm." + n).item();
      e = std::max(relative_error(sample, ref), std::abs(std::sqrt(norm) - ref_norm) / ref_norm);
    }
    EXPECT_LE(e, tol) << "grad." << n;
    worst = std::max(worst, e);
    ++checked;
  }
  EXPECT_EQ(checked, enc.named_parameters().size());
  return worst;
}

TEST(ImageEncoder, RobomimicEncoderMatchesTorchFloat) {
  Generator gen(2);
  RobomimicObsEncoder<float> enc(robomimic_options(80, 76), gen);
  load_robomimic(enc, /*keep_own_grids=*/false);
  enc.eval();  // the centre crop
  const double worst =
      expect_encoder_parity<float>(enc, SafetensorsFile::read(golden("image_encoder_robomimic_f32")), 5e-5);
  std::printf("[ parity ] robomimic encoder (80 -> 76, batch 2), float: worst relative error %.3g\n", worst);
}

TEST(ImageEncoder, RobomimicEncoderMatchesTorchDouble) {
  Generator gen(3);
  RobomimicObsEncoder<double> enc(robomimic_options(40, 36), gen);
  const SafetensorsFile f = SafetensorsFile::read(golden("image_encoder_robomimic_f64"));
  // Its own 2 x 2 keypoint grids are robomimic's (float32 values).
  const auto core = enc.obs_nets->at("img");
  const auto pool = std::static_pointer_cast<SpatialSoftmax<double>>((*core->nets)[1]);
  EXPECT_EQ(relative_error(pool->pos_x, f.get<double>("pos_x")), 0.0);
  EXPECT_EQ(relative_error(pool->pos_y, f.get<double>("pos_y")), 0.0);
  load_robomimic(enc, /*keep_own_grids=*/true);
  enc.eval();
  const double worst = expect_encoder_parity<double>(enc, f, 1e-10);
  std::printf("[ parity ] robomimic encoder (40 -> 36, batch 1), double: worst relative error %.3g\n", worst);
}

TYPED_TEST(ImageParity, AveragePoolingEncoderMatchesTorch) {
  using T = TypeParam;
  const bool is_float = std::is_same<T, float>::value;
  Generator gen(4);
  MultiImageObsEncoder<T> enc(multi_options(), gen);
  load_multi(enc);
  enc.eval();
  const SafetensorsFile f =
      SafetensorsFile::read(golden(std::string("image_encoder_multi_") + (is_float ? "f32" : "f64")));
  const double worst = expect_encoder_parity<T>(enc, f, is_float ? 5e-5 : 1e-10);
  std::printf("[ parity ] average-pooling encoder (40 -> 32), %s: worst relative error %.3g\n",
              is_float ? "float" : "double", worst);
}

TEST(ImageEncoder, ImageNormaliserMapsByteRangeToMinusOneOne) {
  const Tensor<uint8_t> hwc = Tensor<uint8_t>::from_vector({1, 2, 1, 3}, {0, 255, 51, 102, 153, 204});
  const Tensor<float> x = images_from_hwc_uint8<float>(hwc);
  EXPECT_EQ(x.shape(), (Shape{1, 3, 2, 1}));
  // channel-major: c0 = {0, 102}, c1 = {255, 153}, c2 = {51, 204}; (v / 255) * 2 - 1 in float.
  const std::vector<float> want{-1.0f,
                                (102.0f / 255.0f) * 2.0f - 1.0f,
                                1.0f,
                                (153.0f / 255.0f) * 2.0f - 1.0f,
                                (51.0f / 255.0f) * 2.0f - 1.0f,
                                (204.0f / 255.0f) * 2.0f - 1.0f};
  EXPECT_EQ(x.to_vector(), want);
}

TEST(ImageEncoder, CloneIsDeepAndKeepsTheCropSequence) {
  Generator gen(5);
  RobomimicObsEncoderOptions o = robomimic_options(40, 36);
  RobomimicObsEncoder<float> enc(o, gen);
  auto copy = std::static_pointer_cast<RobomimicObsEncoder<float>>(enc.clone());
  ObservationBatch<float> obs{{"img", Variable<float>(Tensor<float>::rand({2, 3, 40, 40}, gen, -1, 1))},
                              {"agent_pos", Variable<float>(Tensor<float>::randn({2, 4}, gen))}};
  EXPECT_EQ(enc.forward(obs).value().to_vector(), copy->forward(obs).value().to_vector());  // training crops
  copy->named_parameters()[0].second.value().fill_(0.0f);
  EXPECT_NE(enc.named_parameters()[0].second.value().to_vector(),
            copy->named_parameters()[0].second.value().to_vector());
}

// ---------------------------------------------------------------------------------------------------
// Determinism and errors.

TEST(ImageThreading, ConvAndPoolingAreBitwiseIdenticalForOneAndTwoThreads) {
  Generator gen(7);
  const Tensor<float> x = Tensor<float>::randn({3, 8, 21, 19}, gen),
                      W = Tensor<float>::randn({16, 8, 3, 3}, gen);
  const Tensor<float> g = Tensor<float>::randn({3, 16, 11, 10}, gen);
  auto run = [&](int threads) {
    ThreadCountGuard guard(threads);
    std::vector<Tensor<float>> out;
    out.push_back(conv2d(x, W, Tensor<float>(), Conv2dOptions::square(2, 1)));
    Tensor<float> dx, dW, db;
    conv2d_backward(g, x, W, x.shape(), W.shape(), Conv2dOptions::square(2, 1), &dx, &dW, &db);
    out.insert(out.end(), {dx, dW, db});
    out.push_back(max_pool2d(x, MaxPool2dOptions::square(3, 2, 1)));
    out.push_back(adaptive_avg_pool2d(x, 1, 1));
    return out;
  };
  const auto one = run(1), two = run(2);
  for (size_t i = 0; i < one.size(); ++i) EXPECT_EQ(one[i].to_vector(), two[i].to_vector()) << i;
}

// The panel GEMM of the float convolutions against a plain double loop: every transpose, beta 0 and 1,
// row / column / depth tails (depths beyond one depth block, row counts beyond one row block), and
// bitwise equal results for one and two threads.
TEST(ImageGemm, PanelGemmMatchesPlainLoopAndIsThreadCountIndependent) {
#if !defined(FOREDIFF_AVX512_PANELS_COMPILED)
  GTEST_SKIP() << "not an x86-64 build: conv2d runs gemm_tiled";
#else
  if (!detail::panel_gemm_available()) GTEST_SKIP() << "no AVX-512 on this CPU: conv2d runs gemm_tiled";
  Generator gen(21);
  struct Case {
    int64_t M, N, K;
  };
  for (const Case c : {Case{1, 1, 1}, Case{29, 37, 600}, Case{64, 300, 147}, Case{130, 20, 9}, Case{7, 700, 16}}) {
    for (int ta = 0; ta < 2; ++ta)
      for (int tb = 0; tb < 2; ++tb)
        for (const float beta : {0.0f, 1.0f}) {
          const Tensor<float> A = Tensor<float>::randn(ta ? Shape{c.K, c.M} : Shape{c.M, c.K}, gen);
          const Tensor<float> B = Tensor<float>::randn(tb ? Shape{c.N, c.K} : Shape{c.K, c.N}, gen);
          const Tensor<float> C0 = Tensor<float>::randn({c.M, c.N}, gen);
          auto run = [&](int threads) {
            ThreadCountGuard guard(threads);
            Tensor<float> C = C0.clone();
            detail::panel_gemm(ta, tb, c.M, c.N, c.K, A.data(), ta ? c.M : c.K, B.data(), tb ? c.K : c.N, beta,
                               C.data(), c.N);
            return C;
          };
          const Tensor<float> one = run(1), two = run(2);
          EXPECT_EQ(one.to_vector(), two.to_vector()) << c.M << "x" << c.N << "x" << c.K;
          double worst = 0, scale = 0;
          for (int64_t m = 0; m < c.M; ++m)
            for (int64_t n = 0; n < c.N; ++n) {
              double s = beta * C0.data()[m * c.N + n];
              for (int64_t k = 0; k < c.K; ++k)
                s += static_cast<double>(ta ? A.data()[k * c.M + m] : A.data()[m * c.K + k]) *
                     (tb ? B.data()[n * c.K + k] : B.data()[k * c.N + n]);
              worst = std::max(worst, std::fabs(s - one.data()[m * c.N + n]));
              scale = std::max(scale, std::fabs(s));
            }
          EXPECT_LE(worst, 1e-5 * std::max(1.0, scale))
              << c.M << "x" << c.N << "x" << c.K << " trans " << ta << tb << " beta " << beta;
        }
  }
#endif
}

TEST(ImageNaN, PropagatesThroughConvPoolingAndSoftmax) {
  const float nan = std::numeric_limits<float>::quiet_NaN();
  Generator gen(9);
  Tensor<float> x = Tensor<float>::randn({1, 1, 4, 4}, gen);
  x.data()[5] = nan;  // (1, 1)
  const Tensor<float> pooled = max_pool2d(x, MaxPool2dOptions::square(2, 2, 0));
  EXPECT_TRUE(std::isnan(pooled.data()[0]));  // the window holding the NaN
  for (int i = 1; i < 4; ++i) EXPECT_FALSE(std::isnan(pooled.data()[i])) << i;
  const Tensor<float> y =
      conv2d(x, Tensor<float>::ones({1, 1, 3, 3}), Tensor<float>(), Conv2dOptions::square(1, 1));
  EXPECT_TRUE(std::isnan(y.data()[0]));
  EXPECT_FALSE(std::isnan(y.data()[15]));  // (3, 3) does not see (1, 1)
  Tensor<float> px, py;
  spatial_softmax_grids(4, 4, &px, &py);
  const Tensor<float> k = spatial_softmax(x, Tensor<float>::ones({1}), px, py);
  EXPECT_TRUE(std::isnan(k.data()[0]) && std::isnan(k.data()[1]));
  EXPECT_TRUE(std::isnan(adaptive_avg_pool2d(x, 1, 1).data()[0]));
}

TEST(ImageEncoder, ResNetStartsFromTorchvisionInit) {
  Generator gen(10);
  BasicBlock<double> block(128, 256, 2, ResNet18Options{}, gen);  // layer3.0
  // kaiming_normal(fan_out, relu): std sqrt(2 / (out * k * k)); norms at 1 and 0.
  auto rms = [](const Tensor<double>& w) {
    double s2 = 0;
    for (double v : w.to_vector()) s2 += v * v;
    return std::sqrt(s2 / double(w.numel()));
  };
  const StateDict<double> sd = block.state_dict();
  EXPECT_NEAR(rms(sd.at("conv1.weight")), std::sqrt(2.0 / (256 * 9)), 0.01 * std::sqrt(2.0 / (256 * 9)));
  EXPECT_NEAR(rms(sd.at("downsample.0.weight")), std::sqrt(2.0 / 256), 0.02 * std::sqrt(2.0 / 256));
  EXPECT_EQ(sd.at("bn1.weight").to_vector(), std::vector<double>(256, 1.0));
  EXPECT_EQ(sd.at("downsample.1.bias").to_vector(), std::vector<double>(256, 0.0));
  EXPECT_EQ(block.bn1->options().num_groups, 16);  // GroupNorm(C / 16, C)
  EXPECT_EQ(resnet18_feature_size(76), 3);
  EXPECT_EQ(resnet18_feature_size(84), 3);
  EXPECT_EQ(resnet18_feature_size(32), 1);
}

TEST(ImageErrors, BadShapesNameTheOpAndShapes) {
  Generator gen(8);
  const Tensor<float> x = Tensor<float>::randn({1, 3, 8, 8}, gen);
  auto message = [](const std::function<void()>& f) {
    try {
      f();
    } catch (const Error& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_NE(message([&] {
              conv2d(x, Tensor<float>::randn({4, 2, 3, 3}, gen));
            }).find("conv2d: weight [4, 2, 3, 3]"),
            std::string::npos);
  EXPECT_NE(message([&] {
              conv2d(x.reshape({3, 8, 8}), Tensor<float>::randn({4, 3, 3, 3}, gen));
            }).find("conv2d"),
            std::string::npos);
  EXPECT_NE(message([&] {
              conv2d(x, Tensor<float>::randn({4, 3, 9, 9}, gen));
            }).find("smaller than the kernel"),
            std::string::npos);
  EXPECT_NE(message([&] { max_pool2d(x, MaxPool2dOptions::square(3, 2, 2)); }).find("max_pool2d: padding"),
            std::string::npos);
  EXPECT_NE(message([&] {
              crop2d(x, {CropOffset{1, 1}}, 8, 8);
            }).find("leaves the input"),
            std::string::npos);
  EXPECT_NE(message([&] { crop2d(x, {}, 4, 4); }).find("0 offsets for a batch of 1"), std::string::npos);
  EXPECT_NE(message([&] { adaptive_avg_pool2d(x, 0, 1); }).find("adaptive_avg_pool2d"), std::string::npos);
  RobomimicObsEncoder<float> enc(robomimic_options(40, 36), gen);
  ObservationBatch<float> obs{{"img", Variable<float>(Tensor<float>::zeros({2, 3, 40, 40}))}};
  EXPECT_NE(message([&] { enc.forward(obs); }).find("observation 'agent_pos' is missing"), std::string::npos);
  obs["agent_pos"] = Variable<float>(Tensor<float>::zeros({2, 5}));
  EXPECT_NE(message([&] { enc.forward(obs); }).find("'agent_pos' [2, 5] must be [B, 4]"), std::string::npos);
  obs["agent_pos"] = Variable<float>(Tensor<float>::zeros({2, 4}));
  obs["img"] = Variable<float>(Tensor<float>::zeros({2, 3, 30, 40}));
  EXPECT_NE(message([&] { enc.forward(obs); }).find("camera 'img' [2, 3, 30, 40]"), std::string::npos);
  RobomimicObsEncoderOptions dup = robomimic_options(40, 36);
  dup.low_dim.push_back(LowDimKey{"img", 2});
  EXPECT_NE(message([&] { RobomimicObsEncoder<float> e(dup, gen); }).find("given twice"), std::string::npos);
  RobomimicObsEncoderOptions small = robomimic_options(30, 36);
  EXPECT_NE(message([&] { RobomimicObsEncoder<float> e(small, gen); }).find("smaller than the crop"),
            std::string::npos);
}

}  // namespace
}  // namespace forediff
