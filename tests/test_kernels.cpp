// Tests of the network kernels (ops/linear, conv, norm, loss) and their Variable versions
// (autograd/nn_functions): finite-difference gradchecks in double, slow loop twins of the convolutions,
// PyTorch parity from golden files (gen_kernels.py), thread-count determinism and error messages.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <functional>
#include <map>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "forediff/autograd/functions.hpp"
#include "forediff/autograd/gradcheck.hpp"
#include "forediff/autograd/nn_functions.hpp"
#include "forediff/io/safetensors.hpp"
#include "forediff/ops/conv.hpp"
#include "forediff/ops/linear.hpp"
#include "forediff/ops/loss.hpp"
#include "forediff/ops/norm.hpp"
#include "forediff/ops/panel_gemm.hpp"
#include "gradcheck_cases.hpp"

using namespace forediff;

namespace {

using test_support::expect_gradcheck;
using test_support::Inputs;
using test_support::leaf;
using test_support::randn;
using test_support::transposed_leaf;
using test_support::VarD;

Conv1dOptions conv_opts(int64_t stride, int64_t padding, int64_t dilation, int64_t groups, int64_t output_padding = 0) {
  Conv1dOptions o;
  o.stride = stride;
  o.padding = padding;
  o.dilation = dilation;
  o.groups = groups;
  o.output_padding = output_padding;
  return o;
}

// ---- slow, obvious twins of the convolutions (direct loops over every tap) ----
template <class T>
Tensor<T> naive_conv1d(const Tensor<T>& x, const Tensor<T>& W, const Tensor<T>& b, const Conv1dOptions& o) {
  const int64_t B = x.size(0), Cin = x.size(1), L = x.size(2), Cout = W.size(0), K = W.size(2);
  const int64_t Cg = Cin / o.groups, Og = Cout / o.groups, Lout = conv1d_output_length(L, K, o);
  Tensor<T> y({B, Cout, Lout});
  for (int64_t n = 0; n < B; ++n)
    for (int64_t co = 0; co < Cout; ++co)
      for (int64_t t = 0; t < Lout; ++t) {
        double s = b.defined() ? b.at({co}) : 0.0;
        for (int64_t cl = 0; cl < Cg; ++cl)
          for (int64_t k = 0; k < K; ++k) {
            const int64_t pos = t * o.stride - o.padding + k * o.dilation;
            if (pos >= 0 && pos < L) s += double(W.at({co, cl, k})) * double(x.at({n, (co / Og) * Cg + cl, pos}));
          }
        y.data()[(n * Cout + co) * Lout + t] = T(s);
      }
  return y;
}

// dx, dW of conv1d for cotangent g (direct loops).
void naive_conv1d_backward(const Tensor<double>& g, const Tensor<double>& x, const Tensor<double>& W,
                           const Conv1dOptions& o, Tensor<double>* dx, Tensor<double>* dW) {
  const int64_t B = x.size(0), Cin = x.size(1), L = x.size(2), Cout = W.size(0), K = W.size(2);
  const int64_t Cg = Cin / o.groups, Og = Cout / o.groups, Lout = g.size(2);
  *dx = Tensor<double>(x.shape());
  *dW = Tensor<double>(W.shape());
  for (int64_t n = 0; n < B; ++n)
    for (int64_t co = 0; co < Cout; ++co)
      for (int64_t t = 0; t < Lout; ++t)
        for (int64_t cl = 0; cl < Cg; ++cl)
          for (int64_t k = 0; k < K; ++k) {
            const int64_t pos = t * o.stride - o.padding + k * o.dilation;
            if (pos < 0 || pos >= L) continue;
            const int64_t ci = (co / Og) * Cg + cl;
            const double gv = g.at({n, co, t});
            dx->data()[(n * Cin + ci) * L + pos] += gv * W.at({co, cl, k});
            dW->data()[(co * Cg + cl) * K + k] += gv * x.at({n, ci, pos});
          }
}

template <class T>
Tensor<T> naive_conv_transpose1d(const Tensor<T>& x, const Tensor<T>& W, const Tensor<T>& b, const Conv1dOptions& o) {
  const int64_t B = x.size(0), Cin = x.size(1), L = x.size(2), Og = W.size(1), K = W.size(2);
  const int64_t Cg = Cin / o.groups, Cout = Og * o.groups, Lout = conv_transpose1d_output_length(L, K, o);
  std::vector<double> acc(static_cast<size_t>(B * Cout * Lout), 0.0);
  for (int64_t n = 0; n < B; ++n)
    for (int64_t ci = 0; ci < Cin; ++ci)
      for (int64_t t = 0; t < L; ++t)
        for (int64_t ol = 0; ol < Og; ++ol)
          for (int64_t k = 0; k < K; ++k) {
            const int64_t pos = t * o.stride - o.padding + k * o.dilation;
            if (pos < 0 || pos >= Lout) continue;
            const int64_t co = (ci / Cg) * Og + ol;
            acc[(n * Cout + co) * Lout + pos] += double(x.at({n, ci, t})) * double(W.at({ci, ol, k}));
          }
  Tensor<T> y({B, Cout, Lout});
  for (int64_t i = 0; i < y.numel(); ++i)
    y.data()[i] = T(acc[i] + (b.defined() ? double(b.data()[(i / Lout) % Cout]) : 0.0));
  return y;
}

double max_abs_diff(const Tensor<double>& a, const Tensor<double>& b) {
  EXPECT_EQ(to_string(a.shape()), to_string(b.shape()));
  const Tensor<double> ac = a.contiguous(), bc = b.contiguous();
  double m = 0;
  for (int64_t i = 0; i < ac.numel(); ++i) m = std::max(m, std::abs(ac.data()[i] - bc.data()[i]));
  return m;
}

}  // namespace

// ---------------------------------------------------------------------------------------------------
// Slow twins: the fast conv kernels against direct loops over many option combinations.

TEST(Conv1dKernel, MatchesDirectLoopsOverOptionGrid) {
  int checked = 0;
  for (int64_t K : {1, 3, 4})
    for (int64_t s : {1, 2, 3})
      for (int64_t p : {0, 1, 2})
        for (int64_t d : {1, 2})
          for (int64_t grp : {1, 2})
            for (bool bias : {true, false}) {
              const Conv1dOptions o = conv_opts(s, p, d, grp);
              const int64_t L = 9;
              if (L + 2 * p < d * (K - 1) + 1) continue;
              const Tensor<double> x = randn({2, 4, L}, 1 + checked), W = randn({6, 4 / grp, K}, 100 + checked);
              const Tensor<double> b = bias ? randn({6}, 200 + checked) : Tensor<double>();
              const Tensor<double> fast = conv1d(x, W, b, o), slow = naive_conv1d(x, W, b, o);
              ASSERT_LT(max_abs_diff(fast, slow), 1e-12) << "K " << K << " s " << s << " p " << p << " d " << d;
              // Backward against the loops too.
              const Tensor<double> g = randn(fast.shape(), 300 + checked);
              Tensor<double> dx, dW, db, ndx, ndW;
              conv1d_backward(g, x, W, x.shape(), W.shape(), o, &dx, &dW, &db);
              naive_conv1d_backward(g, x, W, o, &ndx, &ndW);
              ASSERT_LT(max_abs_diff(dx, ndx), 1e-12) << "dx K " << K << " s " << s << " p " << p << " d " << d;
              ASSERT_LT(max_abs_diff(dW, ndW), 1e-12) << "dW K " << K << " s " << s << " p " << p << " d " << d;
              ASSERT_LT(max_abs_diff(db, sum(g, {0, 2})), 1e-12);
              ++checked;
            }
  EXPECT_GT(checked, 100);
}

TEST(Conv1dKernel, BatchBlocksGiveTheSameResultAsDirectLoops) {
  // 512 channels x K 5 x 16 columns per sample: the column budget splits 110 samples into two blocks.
  const Conv1dOptions o = conv_opts(1, 2, 1, 1);
  const int64_t B = 110, per = 512 * 5 * 16;
  ASSERT_LT(detail::conv_batch_block(B, per), B);
  const Tensor<double> x = randn({B, 512, 16}, 7), W = randn({3, 512, 5}, 8), b = randn({3}, 9);
  const Tensor<double> y = conv1d(x, W, b, o);
  EXPECT_LT(max_abs_diff(y, naive_conv1d(x, W, b, o)), 1e-10);
  const Tensor<double> g = randn(y.shape(), 10);
  Tensor<double> dx, dW, ndx, ndW;
  conv1d_backward<double>(g, x, W, x.shape(), W.shape(), o, &dx, &dW, nullptr);
  naive_conv1d_backward(g, x, W, o, &ndx, &ndW);
  EXPECT_LT(max_abs_diff(dx, ndx), 1e-10);
  EXPECT_LT(max_abs_diff(dW, ndW), 1e-9);
}

TEST(ConvTranspose1dKernel, MatchesDirectLoopsOverOptionGrid) {
  int checked = 0;
  for (int64_t K : {1, 3, 4})
    for (int64_t s : {1, 2, 3})
      for (int64_t p : {0, 1})
        for (int64_t d : {1, 2})
          for (int64_t op : {0, 1})
            for (int64_t grp : {1, 2}) {
              const Conv1dOptions o = conv_opts(s, p, d, grp, op);
              if (!(op < s || op < d)) continue;
              if (conv_transpose1d_output_length(5, K, o) <= 0) continue;
              const Tensor<double> x = randn({2, 4, 5}, 1 + checked), W = randn({4, 3, K}, 100 + checked);
              const Tensor<double> b = randn({3 * grp}, 200 + checked);
              ASSERT_LT(max_abs_diff(conv_transpose1d(x, W, b, o), naive_conv_transpose1d(x, W, b, o)), 1e-12)
                  << "K " << K << " s " << s << " p " << p << " d " << d << " op " << op << " g " << grp;
              ++checked;
            }
  EXPECT_GT(checked, 40);
}

TEST(ConvKernels, FloatMatchesDoubleLoops) {
  Generator gen(3);
  const Tensor<float> x = Tensor<float>::randn({3, 8, 12}, gen), W = Tensor<float>::randn({6, 4, 3}, gen);
  const Tensor<float> b = Tensor<float>::randn({6}, gen);
  const Conv1dOptions o = conv_opts(2, 1, 1, 2);
  const Tensor<float> y = conv1d(x, W, b, o), ref = naive_conv1d(x, W, b, o);
  EXPECT_LT(max_abs_diff(y.to<double>(), ref.to<double>()), 1e-5);
  const Tensor<float> Wt = Tensor<float>::randn({8, 3, 4}, gen);
  const Conv1dOptions ot = conv_opts(2, 1, 1, 2);
  EXPECT_LT(max_abs_diff(conv_transpose1d(x, Wt, Tensor<float>(), ot).to<double>(),
                         naive_conv_transpose1d(x, Wt, Tensor<float>(), ot).to<double>()),
            1e-5);
}

// ---------------------------------------------------------------------------------------------------
// Gradchecks (double, finite differences, random cotangent, accumulation into pre-filled grads).

TEST(Gradcheck, Linear) {
  expect_gradcheck([](const Inputs& v) { return linear(v[0], v[1], v[2]); },
                   {leaf({5, 7}, 1), leaf({3, 7}, 2), leaf({3}, 3)}, "linear 2-D with bias");
  expect_gradcheck([](const Inputs& v) { return linear(v[0], v[1], v[2]); },
                   {leaf({2, 4, 7}, 4), leaf({6, 7}, 5), VarD()}, "linear 3-D without bias");
  expect_gradcheck([](const Inputs& v) { return linear(v[0], v[1], v[2]); },
                   {transposed_leaf({2, 3, 4}, 6), leaf({5, 4}, 7), leaf({5}, 8)}, "linear non-contiguous input");
  // Only the weight needs a gradient: the input's data is still what dW reads.
  expect_gradcheck([](const Inputs& v) { return linear(v[0], v[1], v[2]); },
                   {VarD(randn({4, 3}, 9)), leaf({2, 3}, 10), VarD()}, "linear weight only");
}

TEST(Gradcheck, Conv1d) {
  struct Case {
    const char* name;
    Shape x, w;
    bool bias;
    int64_t s, p, d, g;
  };
  const Case cases[] = {
      {"basic", {2, 4, 9}, {5, 4, 3}, true, 1, 0, 1, 1},
      {"stride 2 padding 1", {2, 4, 9}, {5, 4, 3}, true, 2, 1, 1, 1},
      {"dilation 2", {2, 3, 10}, {4, 3, 3}, true, 1, 2, 2, 1},
      {"groups 2", {2, 4, 8}, {6, 2, 3}, true, 1, 1, 1, 2},
      {"no bias", {2, 4, 8}, {3, 4, 5}, false, 1, 2, 1, 1},
      {"kernel 1", {2, 6, 5}, {4, 6, 1}, true, 1, 0, 1, 1},
      {"all options", {2, 4, 13}, {6, 2, 3}, true, 3, 2, 2, 2},
  };
  for (const Case& c : cases) {
    const int64_t s = c.s, p = c.p, d = c.d, g = c.g;
    auto f = [s, p, d, g](const Inputs& v) { return conv1d(v[0], v[1], v[2], s, p, d, g); };
    expect_gradcheck(f, {leaf(c.x, 1), leaf(c.w, 2), c.bias ? leaf({c.w[0]}, 3) : VarD()}, c.name);
  }
  auto f = [](const Inputs& v) { return conv1d(v[0], v[1], v[2], 2, 1, 1, 1); };
  expect_gradcheck(f, {transposed_leaf({2, 4, 9}, 4), leaf({3, 4, 3}, 5), leaf({3}, 6)}, "non-contiguous input");
  // Only the input, or only the weight, needs a gradient (the closure keeps just what that one reads).
  expect_gradcheck(f, {leaf({2, 4, 9}, 9), VarD(randn({3, 4, 3}, 10)), VarD()}, "input only");
  expect_gradcheck(f, {VarD(randn({2, 4, 9}, 11)), leaf({3, 4, 3}, 12), leaf({3}, 13)}, "weight and bias only");
  // A non-contiguous weight (stored [Cout, K, Cin]).
  VarD w(randn({3, 3, 4}, 7).transpose(1, 2), true);
  expect_gradcheck(f, {leaf({2, 4, 9}, 8), w, VarD()}, "non-contiguous weight");
}

TEST(Gradcheck, ConvTranspose1d) {
  struct Case {
    const char* name;
    Shape x, w;
    bool bias;
    int64_t s, p, op, g, d;
  };
  const Case cases[] = {
      {"basic", {2, 4, 5}, {4, 3, 3}, true, 1, 0, 0, 1, 1},
      {"DP3 upsample k4 s2 p1", {2, 4, 4}, {4, 3, 4}, true, 2, 1, 0, 1, 1},
      {"output_padding 1", {2, 3, 5}, {3, 4, 3}, true, 2, 1, 1, 1, 1},
      {"groups 2", {2, 4, 5}, {4, 3, 3}, false, 1, 1, 0, 2, 1},
      {"dilation 2", {2, 3, 5}, {3, 2, 3}, true, 2, 1, 1, 1, 2},
      {"no bias stride 3", {2, 2, 4}, {2, 3, 2}, false, 3, 0, 2, 1, 1},
  };
  for (const Case& c : cases) {
    const int64_t s = c.s, p = c.p, op = c.op, g = c.g, d = c.d;
    auto f = [s, p, op, g, d](const Inputs& v) { return conv_transpose1d(v[0], v[1], v[2], s, p, op, g, d); };
    expect_gradcheck(f, {leaf(c.x, 1), leaf(c.w, 2), c.bias ? leaf({c.w[1] * c.g}, 3) : VarD()}, c.name);
  }
  auto f = [](const Inputs& v) { return conv_transpose1d(v[0], v[1], v[2], 2, 1); };
  expect_gradcheck(f, {transposed_leaf({2, 4, 5}, 4), leaf({4, 3, 4}, 5), leaf({3}, 6)}, "non-contiguous input");
  expect_gradcheck(f, {leaf({2, 4, 5}, 7), VarD(randn({4, 3, 4}, 8)), VarD()}, "input only");
  expect_gradcheck(f, {VarD(randn({2, 4, 5}, 9)), leaf({4, 3, 4}, 10), VarD()}, "weight only");
}

TEST(Gradcheck, GroupNorm) {
  for (int64_t groups : {1, 2, 6}) {
    auto f = [groups](const Inputs& v) { return group_norm(v[0], groups, v[1], v[2]); };
    expect_gradcheck(f, {leaf({2, 6, 5}, 1), leaf({6}, 2), leaf({6}, 3)}, "groups " + std::to_string(groups));
  }
  auto f = [](const Inputs& v) { return group_norm(v[0], 2, v[1], v[2]); };
  expect_gradcheck(f, {leaf({3, 4, 7}, 4), VarD(), VarD()}, "no affine");
  expect_gradcheck(f, {leaf({2, 4, 3, 2}, 5), leaf({4}, 6), leaf({4}, 7)}, "4-D input");
  expect_gradcheck(f, {transposed_leaf({2, 4, 6}, 8), leaf({4}, 9), leaf({4}, 10)}, "non-contiguous input");
  expect_gradcheck([](const Inputs& v) { return group_norm(v[0], 2, v[1], v[2], 1e-3); },
                   {leaf({2, 4, 1}, 11), leaf({4}, 12), VarD()}, "length 1, weight only");
}

TEST(Gradcheck, LayerNorm) {
  expect_gradcheck([](const Inputs& v) { return layer_norm(v[0], 1, v[1], v[2]); },
                   {leaf({3, 4, 6}, 1), leaf({6}, 2), leaf({6}, 3)}, "last dim");
  expect_gradcheck([](const Inputs& v) { return layer_norm(v[0], Shape{4, 6}, v[1], v[2]); },
                   {leaf({3, 4, 6}, 4), leaf({4, 6}, 5), leaf({4, 6}, 6)}, "last two dims");
  expect_gradcheck([](const Inputs& v) { return layer_norm(v[0], 1, v[1], v[2]); },
                   {leaf({5, 6}, 7), VarD(), VarD()}, "no affine");
  expect_gradcheck([](const Inputs& v) { return layer_norm(v[0], 1, v[1], v[2]); },
                   {transposed_leaf({2, 5, 4}, 8), leaf({4}, 9), leaf({4}, 10)}, "non-contiguous input");
}

TEST(Gradcheck, MseLoss) {
  for (const char* red : {"mean", "sum", "none"}) {
    const std::string r = red;
    expect_gradcheck([r](const Inputs& v) { return mse_loss(v[0], v[1], r); }, {leaf({4, 5}, 1), leaf({4, 5}, 2)},
                     "reduction " + r);
  }
  // Target broadcast against the input (both directions), and a non-contiguous input.
  expect_gradcheck([](const Inputs& v) { return mse_loss(v[0], v[1]); }, {leaf({4, 3, 5}, 3), leaf({3, 1}, 4)},
                   "broadcast target");
  expect_gradcheck([](const Inputs& v) { return mse_loss(v[0], v[1], "none"); }, {leaf({3, 1}, 5), leaf({2, 3, 4}, 6)},
                   "broadcast input, none");
  expect_gradcheck([](const Inputs& v) { return mse_loss(v[0], v[1]); },
                   {transposed_leaf({2, 3, 4}, 7), VarD(randn({2, 3, 4}, 8))}, "non-contiguous input, fixed target");
}

TEST(Gradcheck, DP3ResidualBlockChain) {
  // conv -> group_norm -> mish -> conv_transpose -> mse: gradients flow through the composition.
  auto f = [](const Inputs& v) {
    VarD h = conv1d(v[0], v[1], v[2], 1, 2);
    h = mish(group_norm(h, 2, v[3], v[4]));
    h = conv_transpose1d(h, v[5], VarD(), 2, 1);
    return mse_loss(h, v[6]);
  };
  expect_gradcheck(f, {leaf({2, 3, 4}, 1), leaf({4, 3, 5}, 2), leaf({4}, 3), leaf({4}, 4), leaf({4}, 5),
                       leaf({4, 2, 4}, 6), leaf({2, 2, 8}, 7)},
                   "chain");
}

// ---------------------------------------------------------------------------------------------------
// PyTorch parity: every case in the golden files, forward and all gradients, float32 and float64.

namespace {

struct ParityStats {
  double worst_out = 0, worst_grad = 0;
  std::string worst_out_case, worst_grad_case;
};

// max |ours - torch| / max |torch| over the tensor (0 when both are zero).
template <class T>
double relative_error(const Tensor<T>& ours, const Tensor<T>& ref, const std::string& what) {
  EXPECT_EQ(to_string(ours.shape()), to_string(ref.shape())) << what;
  if (ours.shape() != ref.shape()) return 1e300;
  const Tensor<double> a = ours.template to<double>(), r = ref.template to<double>();
  double diff = 0, scale = 0;
  for (int64_t i = 0; i < a.numel(); ++i) {
    diff = std::max(diff, std::abs(a.data()[i] - r.data()[i]));
    scale = std::max(scale, std::abs(r.data()[i]));
  }
  if (!std::isfinite(diff)) return 1e300;
  return scale > 0 ? diff / scale : diff;
}

template <class T>
ParityStats run_parity(const std::string& file, double tol) {
  const SafetensorsFile st = SafetensorsFile::read(std::string(FOREDIFF_GOLDEN_DIR) + "/" + file);
  ParityStats stats;
  int cases = 0;
  for (const auto& [name, text] : st.metadata()) {
    const nlohmann::json opt = nlohmann::json::parse(text);
    const std::string op = opt.at("op").get<std::string>();
    auto get = [&](const std::string& key) {
      const std::string full = name + "." + key;
      return st.contains(full) ? Variable<T>(st.get<T>(full), true) : Variable<T>();
    };
    Variable<T> x = get("x"), w = get("w"), b = get("b"), target = get("target");
    Variable<T> y;
    if (op == "conv1d") {
      y = conv1d(x, w, b, opt["stride"], opt["padding"], opt["dilation"], opt["groups"]);
    } else if (op == "conv_transpose1d") {
      y = conv_transpose1d(x, w, b, opt["stride"], opt["padding"], opt["output_padding"], opt["groups"],
                           opt["dilation"]);
    } else if (op == "group_norm") {
      y = group_norm(x, opt["groups"].get<int64_t>(), w, b, opt["eps"].get<double>());
    } else if (op == "layer_norm") {
      y = layer_norm(x, opt["ndim"].get<int64_t>(), w, b, opt["eps"].get<double>());
    } else if (op == "linear") {
      y = linear(x, w, b);
    } else if (op == "mse_loss") {
      y = mse_loss(x, target, opt["reduction"].get<std::string>());
    } else {
      ADD_FAILURE() << "unknown op " << op << " in case " << name;
      continue;
    }
    // golden.py writes 0-d arrays as [1] (np.ascontiguousarray makes them 1-D): read those as 0-d.
    auto golden = [&](const std::string& key, const Shape& like) {
      Tensor<T> t = st.get<T>(name + "." + key);
      return (like.empty() && t.shape() == Shape{1}) ? t.reshape({}) : t;
    };
    const double e_out = relative_error(y.value(), golden("out", y.shape()), name + " out");
    EXPECT_LE(e_out, tol) << file << " " << name << " forward";
    if (e_out > stats.worst_out) stats.worst_out = e_out, stats.worst_out_case = name;
    y.backward(golden("cot", y.shape()));
    for (const auto& [key, var] : std::map<std::string, Variable<T>>{{"x", x}, {"w", w}, {"b", b}, {"target", target}}) {
      if (!st.contains(name + ".grad_" + key)) {
        EXPECT_FALSE(var.value().defined()) << name << ": torch has no gradient for " << key;
        continue;
      }
      const double e = relative_error(var.grad(), st.get<T>(name + ".grad_" + key), name + " grad_" + key);
      EXPECT_LE(e, tol) << file << " " << name << " grad_" << key;
      if (e > stats.worst_grad) stats.worst_grad = e, stats.worst_grad_case = name + ".grad_" + key;
    }
    ++cases;
  }
  EXPECT_GE(cases, 30) << file << " holds too few cases";
  std::printf("%s: %d cases, worst relative error: output %.3g (%s), gradient %.3g (%s)\n", file.c_str(), cases,
              stats.worst_out, stats.worst_out_case.c_str(), stats.worst_grad, stats.worst_grad_case.c_str());
  return stats;
}

}  // namespace

TEST(TorchParity, Float64) { run_parity<double>("kernels_float64.safetensors", 1e-10); }
TEST(TorchParity, Float32) { run_parity<float>("kernels_float32.safetensors", 1e-5); }

// ---------------------------------------------------------------------------------------------------
// Thread determinism: one thread and two threads give bitwise identical outputs and gradients.

namespace {

template <class T>
bool bitwise_equal(const Tensor<T>& a, const Tensor<T>& b) {
  if (a.shape() != b.shape()) return false;
  const Tensor<T> ac = a.contiguous(), bc = b.contiguous();
  return std::memcmp(ac.data(), bc.data(), sizeof(T) * static_cast<size_t>(ac.numel())) == 0;
}

// Runs f (building a graph from fresh leaves and calling backward) under n threads and returns the
// output followed by every leaf's gradient.
using Recorder = std::function<std::vector<Tensor<float>>()>;
void expect_thread_independent(const Recorder& f, const std::string& what) {
  std::vector<Tensor<float>> one, two;
  {
    ThreadCountGuard guard(1);
    one = f();
  }
  {
    ThreadCountGuard guard(2);
    two = f();
  }
  ASSERT_EQ(one.size(), two.size());
  for (size_t i = 0; i < one.size(); ++i) EXPECT_TRUE(bitwise_equal(one[i], two[i])) << what << " tensor " << i;
}

std::vector<Tensor<float>> outputs_and_grads(const Variable<float>& y, std::vector<Variable<float>> leaves,
                                             uint64_t seed) {
  Generator g(seed);
  y.backward(Tensor<float>::randn(y.shape(), g));
  std::vector<Tensor<float>> r{y.value()};
  for (auto& l : leaves)
    if (l.requires_grad()) r.push_back(l.grad());
  return r;
}

Variable<float> fleaf(const Shape& s, uint64_t seed) {
  Generator g(seed);
  return Variable<float>(Tensor<float>::randn(s, g), true);
}

}  // namespace

TEST(ThreadDeterminism, Conv1dDP3Shapes) {
  expect_thread_independent([] {
    auto x = fleaf({8, 64, 16}, 1), w = fleaf({128, 64, 5}, 2), b = fleaf({128}, 3);
    return outputs_and_grads(conv1d(x, w, b, 1, 2), {x, w, b}, 4);
  }, "conv1d 64->128 k5");
  expect_thread_independent([] {
    auto x = fleaf({8, 128, 16}, 5), w = fleaf({128, 128, 3}, 6), b = fleaf({128}, 7);
    return outputs_and_grads(conv1d(x, w, b, 2, 1), {x, w, b}, 8);
  }, "conv1d downsample");
  expect_thread_independent([] {
    auto x = fleaf({4, 512, 4}, 9), w = fleaf({256, 512, 1}, 10);
    return outputs_and_grads(conv1d(x, w, Variable<float>()), {x, w}, 11);
  }, "conv1d k1 residual");
}

TEST(ThreadDeterminism, ConvTranspose1d) {
  expect_thread_independent([] {
    auto x = fleaf({8, 128, 8}, 1), w = fleaf({128, 128, 4}, 2), b = fleaf({128}, 3);
    return outputs_and_grads(conv_transpose1d(x, w, b, 2, 1), {x, w, b}, 4);
  }, "conv_transpose1d k4 s2 p1");
}

TEST(ThreadDeterminism, LinearAndNorms) {
  expect_thread_independent([] {
    auto x = fleaf({64, 384}, 1), w = fleaf({1024, 384}, 2), b = fleaf({1024}, 3);
    return outputs_and_grads(linear(x, w, b), {x, w, b}, 4);
  }, "linear");
  expect_thread_independent([] {
    auto x = fleaf({16, 256, 16}, 5), w = fleaf({256}, 6), b = fleaf({256}, 7);
    return outputs_and_grads(group_norm(x, 8, w, b), {x, w, b}, 8);
  }, "group_norm");
  expect_thread_independent([] {
    auto x = fleaf({128, 512}, 9), w = fleaf({512}, 10), b = fleaf({512}, 11);
    return outputs_and_grads(layer_norm(x, 1, w, b), {x, w, b}, 12);
  }, "layer_norm");
  expect_thread_independent([] {
    auto a = fleaf({64, 100}, 13), t = fleaf({64, 100}, 14);
    return outputs_and_grads(mse_loss(a, t), {a, t}, 15);
  }, "mse_loss");
}

// The float kernels' GEMMs on the AVX-512 panel kernel (gemm_fast, where the CPU has it) against the same
// kernels on the Eigen path (EigenGemmGuard): output and every gradient of conv1d (groups, stride,
// dilation, several batch blocks), conv_transpose1d and linear (3-D input with bias; a depth of 3 without
// bias, as the point encoder's first layer), within float rounding of the largest value; and the panel
// path bitwise the same for one and two threads.
TEST(PanelGemmPath, FloatKernelsMatchTheEigenPathAndAreThreadIndependent) {
  if (!detail::panel_gemm_available())
    GTEST_SKIP() << "no AVX-512 on this CPU: the float kernels run gemm_tiled";
  const std::vector<std::pair<std::string, Recorder>> cases{
      {"conv1d 64->128 k5",
       [] {
         auto x = fleaf({8, 64, 16}, 1), w = fleaf({128, 64, 5}, 2), b = fleaf({128}, 3);
         return outputs_and_grads(conv1d(x, w, b, 1, 2), {x, w, b}, 4);
       }},
      {"conv1d groups 3, stride 2, dilation 2",
       [] {
         auto x = fleaf({5, 12, 23}, 5), w = fleaf({18, 4, 3}, 6), b = fleaf({18}, 7);
         return outputs_and_grads(conv1d(x, w, b, 2, 2, 2, 3), {x, w, b}, 8);
       }},
      {"conv1d in two batch blocks",
       [] {
         auto x = fleaf({45, 32, 1024}, 9), w = fleaf({16, 32, 3}, 10), b = fleaf({16}, 11);
         return outputs_and_grads(conv1d(x, w, b, 1, 1), {x, w, b}, 12);
       }},
      {"conv_transpose1d k4 s2 p1",
       [] {
         auto x = fleaf({8, 128, 8}, 13), w = fleaf({128, 64, 4}, 14), b = fleaf({64}, 15);
         return outputs_and_grads(conv_transpose1d(x, w, b, 2, 1), {x, w, b}, 16);
       }},
      {"linear 3-D with bias",
       [] {
         auto x = fleaf({4, 33, 70}, 17), w = fleaf({130, 70}, 18), b = fleaf({130}, 19);
         return outputs_and_grads(linear(x, w, b), {x, w, b}, 20);
       }},
      {"linear depth 3 without bias",
       [] {
         auto x = fleaf({1000, 3}, 21), w = fleaf({64, 3}, 22);
         return outputs_and_grads(linear(x, w, Variable<float>()), {x, w}, 23);
       }},
  };
  for (const auto& [what, run] : cases) {
    expect_thread_independent(run, what + " (panel path)");
    const std::vector<Tensor<float>> panel = run();
    std::vector<Tensor<float>> eigen;
    {
      EigenGemmGuard guard;
      eigen = run();
    }
    ASSERT_EQ(panel.size(), eigen.size()) << what;
    for (size_t i = 0; i < panel.size(); ++i) {
      ASSERT_EQ(panel[i].shape(), eigen[i].shape()) << what << " tensor " << i;
      double worst = 0, scale = 0;
      const std::vector<float> p = panel[i].to_vector(), e = eigen[i].to_vector();
      for (size_t j = 0; j < p.size(); ++j) {
        worst = std::max(worst, std::fabs(static_cast<double>(p[j]) - e[j]));
        scale = std::max(scale, std::fabs(static_cast<double>(e[j])));
      }
      EXPECT_LE(worst, 1e-5 * std::max(1.0, scale)) << what << " tensor " << i;
    }
  }
}

TEST(ThreadDeterminism, MatmulAndSum) {
  expect_thread_independent([] {
    auto a = fleaf({4, 96, 200}, 1), b = fleaf({200, 600}, 2);
    return outputs_and_grads(matmul(a, b), {a, b}, 3);
  }, "matmul");
  expect_thread_independent([] {
    auto a = fleaf({300, 400}, 4);
    auto s = sum(a);
    return outputs_and_grads(s, {a}, 5);
  }, "sum");
}

// ---------------------------------------------------------------------------------------------------
// Error paths: forediff::Error whose message names the op.

namespace {
template <class F>
void expect_error(F&& f, const std::string& op, const std::string& also = "") {
  try {
    f();
    ADD_FAILURE() << "no error thrown; expected one from " << op;
  } catch (const Error& e) {
    const std::string msg = e.what();
    EXPECT_NE(msg.find(op), std::string::npos) << msg;
    if (!also.empty()) {
      EXPECT_NE(msg.find(also), std::string::npos) << msg;
    }
  }
}
}  // namespace

TEST(KernelErrors, Conv1d) {
  const Tensor<double> x = randn({2, 4, 8}, 1);
  expect_error([&] { conv1d(x, randn({5, 3, 3}, 2)); }, "conv1d", "[2, 4, 8]");           // wrong channels
  expect_error([&] { conv1d(x, randn({5, 4}, 2)); }, "conv1d", "weight");                  // wrong weight rank
  expect_error([&] { conv1d(randn({4, 8}, 1), randn({5, 4, 3}, 2)); }, "conv1d", "input");  // 2-D input
  expect_error([&] { conv1d(x, randn({5, 2, 3}, 2), Tensor<double>(), conv_opts(1, 0, 1, 3)); }, "conv1d", "groups");
  expect_error([&] { conv1d(x, randn({5, 2, 3}, 2), Tensor<double>(), conv_opts(1, 0, 1, 2)); }, "conv1d", "groups");
  expect_error([&] { conv1d(x, randn({5, 4, 3}, 2), randn({4}, 3)); }, "conv1d", "bias");
  expect_error([&] { conv1d(x, randn({5, 4, 9}, 2)); }, "conv1d", "non-positive");        // output length < 1
  expect_error([&] { conv1d(x, randn({5, 4, 3}, 2), Tensor<double>(), conv_opts(0, 0, 1, 1)); }, "conv1d", "stride");
  // Variable version checks the same things.
  expect_error([&] { conv1d(VarD(x, true), VarD(randn({5, 3, 3}, 2)), VarD()); }, "conv1d");
}

TEST(KernelErrors, ConvTranspose1d) {
  const Tensor<double> x = randn({2, 4, 5}, 1);
  expect_error([&] { conv_transpose1d(x, randn({3, 4, 3}, 2)); }, "conv_transpose1d", "input channels");
  expect_error([&] { conv_transpose1d(x, randn({4, 3, 3}, 2), Tensor<double>(), conv_opts(1, 0, 1, 3)); },
               "conv_transpose1d", "groups");
  expect_error([&] { conv_transpose1d(x, randn({4, 3, 3}, 2), Tensor<double>(), conv_opts(1, 0, 1, 1, 1)); },
               "conv_transpose1d", "output_padding");
  expect_error([&] { conv_transpose1d(randn({2, 4, 1}, 1), randn({4, 3, 2}, 2), Tensor<double>(), conv_opts(1, 3, 1, 1)); },
               "conv_transpose1d", "non-positive");
  expect_error([&] { conv_transpose1d(x, randn({4, 3, 3}, 2), randn({4}, 3)); }, "conv_transpose1d", "bias");
}

TEST(KernelErrors, NormsLinearLoss) {
  expect_error([] { group_norm(randn({2, 6, 4}, 1), 4); }, "group_norm", "groups");
  expect_error([] { group_norm(randn({2, 6, 4}, 1), 2, randn({5}, 2)); }, "group_norm", "weight");
  expect_error([] { group_norm(randn({6}, 1), 2); }, "group_norm", "[6]");
  expect_error([] { layer_norm(randn({3, 4}, 1), Shape{5}); }, "layer_norm", "[3, 4]");
  expect_error([] { layer_norm(randn({3, 4}, 1), 1, randn({3}, 2)); }, "layer_norm", "weight");
  expect_error([] { layer_norm(randn({3, 4}, 1), 3); }, "layer_norm");
  expect_error([] { linear(randn({3, 4}, 1), randn({5, 3}, 2)); }, "linear", "[5, 3]");
  expect_error([] { linear(randn({3, 4}, 1), randn({5, 4}, 2), randn({4}, 3)); }, "linear", "bias");
  expect_error([] { mse_loss(randn({3, 4}, 1), randn({3, 5}, 2)); }, "mse_loss");
  expect_error([] { mse_loss(VarD(randn({3}, 1), true), VarD(randn({3}, 2)), "average"); }, "mse_loss", "average");
}
