// Tests for reverse-mode autograd: a finite-difference gradcheck (double) of every differentiable op in
// autograd/functions.hpp, on broadcast and non-contiguous inputs; gradient accumulation, zero_grad,
// detach, NoGradGuard (thread-local), retain_graph, graph release, gradient-complete hooks; gradients at
// non-smooth points and of a composite graph against torch autograd (tests/reference/gen_ops.py).
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <functional>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "forediff/autograd/functions.hpp"
#include "forediff/autograd/gradcheck.hpp"
#include "forediff/autograd/variable.hpp"
#include "forediff/io/safetensors.hpp"

namespace fd = forediff;
using fd::Shape;
using fd::Tensor;
using V = fd::Variable<double>;
using Vs = std::vector<V>;
using TD = Tensor<double>;

namespace {

const fd::SafetensorsFile& golden() {
  static const fd::SafetensorsFile f =
      fd::SafetensorsFile::read(std::string(FOREDIFF_GOLDEN_DIR) + "/ops.safetensors");
  return f;
}
TD G(const std::string& name) { return golden().get<double>(name); }

void expect_error(const std::function<void()>& fn, const std::vector<std::string>& parts) {
  try {
    fn();
  } catch (const fd::Error& e) {
    const std::string what = e.what();
    for (const auto& p : parts)
      EXPECT_NE(what.find(p), std::string::npos) << "message '" << what << "' lacks '" << p << "'";
    return;
  }
  ADD_FAILURE() << "no forediff::Error thrown (expected one mentioning '" << (parts.empty() ? "" : parts[0])
                << "')";
}

void expect_tensor_near(const TD& got, const TD& want, double tol, const std::string& what) {
  ASSERT_TRUE(got.defined()) << what;
  ASSERT_EQ(got.shape(), want.shape()) << what;
  const auto g = got.to_vector(), w = want.to_vector();
  for (size_t i = 0; i < g.size(); ++i)
    EXPECT_NEAR(g[i], w[i], tol * (1 + std::abs(w[i]))) << what << " element " << i;
}

// Random leaf of the given shape; values (offset + scale * N(0,1)), kept at least `min_abs` from zero
// where asked (so that relu / abs / clamp are differentiable at every input).
V leaf(Shape shape, uint64_t seed, double scale = 1.0, double offset = 0.0) {
  fd::Generator gen(seed);
  return V(fd::add_scalar(fd::mul_scalar(TD::randn(std::move(shape), gen), scale), offset), true);
}
V positive_leaf(Shape shape, uint64_t seed) {
  fd::Generator gen(seed);
  return V(TD::rand(std::move(shape), gen, 0.5, 2.0), true);
}
// A leaf whose value is a non-contiguous view: the transpose of a fresh [cols, rows] tensor.
V transposed_leaf(int64_t rows, int64_t cols, uint64_t seed) {
  fd::Generator gen(seed);
  TD base = TD::randn({cols, rows}, gen);
  return V(base.transpose(0, 1), true);
}
// A leaf over every other column of a fresh [rows, 2 cols] tensor.
V sliced_leaf(int64_t rows, int64_t cols, uint64_t seed, double offset = 0.0) {
  fd::Generator gen(seed);
  TD base = fd::add_scalar(TD::randn({rows, 2 * cols}, gen), offset);
  return V(base.slice(1, 1, 2 * cols, 2), true);
}

void check(const std::string& name, const std::function<V(const Vs&)>& f, const Vs& inputs) {
  SCOPED_TRACE(name);
  for (const auto& in : inputs) ASSERT_TRUE(in.is_leaf());
  const fd::GradcheckResult r = fd::gradcheck(f, inputs);
  EXPECT_TRUE(r.ok) << name << ": max abs error " << r.max_abs_error << "\n" << r.report;
}

}  // namespace

// ---------------------------------------------------------------------------------------------
// gradcheck of every differentiable op

TEST(Gradcheck, BinaryOpsWithBroadcasting) {
  const V a = leaf({3, 1, 4}, 1), b = leaf({2, 1}, 2, 0.3, 1.5);  // b away from zero for div
  check("add", [](const Vs& v) { return fd::add(v[0], v[1]); }, {a, b});
  check("sub", [](const Vs& v) { return fd::sub(v[0], v[1]); }, {a, b});
  check("mul", [](const Vs& v) { return fd::mul(v[0], v[1]); }, {a, b});
  check("div", [](const Vs& v) { return fd::div(v[0], v[1]); }, {a, b});
  check("operators", [](const Vs& v) { return (v[0] + v[1]) * v[0] / v[1] - v[1]; }, {a, b});
  check("pow", [](const Vs& v) { return fd::pow(v[0], v[1]); },
        {positive_leaf({3, 1, 4}, 3), leaf({2, 1}, 4)});
  check("pow scalar", [](const Vs& v) { return fd::pow(v[0], 2.5); }, {positive_leaf({3, 4}, 5)});
  check("pow scalar 3 of negatives", [](const Vs& v) { return fd::pow(v[0], 3.0); }, {leaf({5}, 6)});
  check("add_scalar", [](const Vs& v) { return fd::add_scalar(v[0], 2.0); }, {a});
  check("mul_scalar", [](const Vs& v) { return fd::mul_scalar(v[0], -3.0); }, {a});
  // A 0-d operand and a [1]-shaped operand.
  const V s(TD::scalar(0.7), true);
  check("mul by 0-d", [](const Vs& v) { return fd::mul(v[0], v[1]); }, {a, s});
  check("div by [1]", [](const Vs& v) { return fd::div(v[0], v[1]); }, {a, V(TD::full({1}, 1.3), true)});
  // Only one input requires grad: the other is held fixed.
  check("mul with a constant", [](const Vs& v) { return fd::mul(v[0], v[1]); }, {a, V(b.value(), false)});
}

TEST(Gradcheck, BinaryOpsOnNonContiguousInputs) {
  const V t = transposed_leaf(3, 4, 7), s = sliced_leaf(3, 4, 8, 3.0);  // s away from zero
  ASSERT_FALSE(t.value().is_contiguous());
  ASSERT_FALSE(s.value().is_contiguous());
  check("add nc", [](const Vs& v) { return fd::add(v[0], v[1]); }, {t, s});
  check("mul nc", [](const Vs& v) { return fd::mul(v[0], v[1]); }, {t, s});
  check("div nc", [](const Vs& v) { return fd::div(v[0], v[1]); }, {t, s});
  check("pow nc", [](const Vs& v) { return fd::pow(v[0], v[1]); }, {s, t});
  check("sub nc expanded",
        [](const Vs& v) {
          return fd::sub(v[0], fd::expand(v[1], {3, 4}));
        },
        {t, leaf({1, 4}, 9)});
}

TEST(Gradcheck, UnaryOps) {
  using F = V (*)(const V&);
  const std::vector<std::pair<std::string, F>> anywhere = {
      {"neg", [](const V& x) { return fd::neg(x); }},
      {"exp", [](const V& x) { return fd::exp(x); }},
      {"sin", [](const V& x) { return fd::sin(x); }},
      {"cos", [](const V& x) { return fd::cos(x); }},
      {"tanh", [](const V& x) { return fd::tanh(x); }},
      {"sigmoid", [](const V& x) { return fd::sigmoid(x); }},
      {"relu", [](const V& x) { return fd::relu(x); }},
      {"softplus", [](const V& x) { return fd::softplus(x); }},
      {"mish", [](const V& x) { return fd::mish(x); }},
      {"silu", [](const V& x) { return fd::silu(x); }},
      {"abs", [](const V& x) { return fd::abs(x); }},
      {"square", [](const V& x) { return fd::square(x); }},
      {"unary minus", [](const V& x) { return -x; }},
  };
  const std::vector<std::pair<std::string, F>> positive = {
      {"log", [](const V& x) { return fd::log(x); }},
      {"sqrt", [](const V& x) { return fd::sqrt(x); }},
      {"rsqrt", [](const V& x) { return fd::rsqrt(x); }},
  };
  // Inputs: contiguous, transposed and sliced; values well away from 0 (relu, abs).
  V x = leaf({3, 4}, 11, 2.0);
  for (double v : x.value().to_vector()) ASSERT_GT(std::abs(v), 1e-3);
  // Beyond softplus's threshold on both sides, for softplus and mish.
  const V wide(TD::from_vector({6}, {-30.0, -5.0, 0.5, 19.0, 21.0, 30.0}), true);
  const V t = transposed_leaf(3, 4, 12), s = sliced_leaf(2, 3, 13);
  for (const auto& [name, f] : anywhere) {
    const auto fn = [f = f](const Vs& v) { return f(v[0]); };
    check(name, fn, {x});
    check(name + " transposed", fn, {t});
    check(name + " sliced", fn, {s});
    if (name == "softplus" || name == "mish" || name == "silu" || name == "sigmoid")
      check(name + " wide", fn, {wide});
  }
  for (const auto& [name, f] : positive) {
    const auto fn = [f = f](const Vs& v) { return f(v[0]); };
    check(name, fn, {positive_leaf({3, 4}, 14)});
    check(name + " sliced", fn, {sliced_leaf(2, 3, 15, 4.0)});
  }
}

TEST(Gradcheck, ClampAndWhere) {
  // Values away from the clamp edges (the finite difference would straddle them).
  const V x(TD::from_vector({2, 4}, {-1.2, -0.3, 0.1, 0.45, 0.8, -0.7, 0.2, 2.0}), true);
  check("clamp", [](const Vs& v) { return fd::clamp(v[0], -0.5, 0.5); }, {x});
  check("clamp transposed", [](const Vs& v) { return fd::clamp(v[0], -0.5, 0.5); },
        {transposed_leaf(2, 3, 21)});
  const TD cond = G("where.cond");  // [3, 1, 4]
  check("where broadcast", [cond](const Vs& v) { return fd::where(cond, v[0], v[1]); },
        {leaf({2, 1}, 22), leaf({4}, 23)});
  check("where nc", [cond](const Vs& v) { return fd::where(cond.select(1, 0), v[0], v[1]); },
        {transposed_leaf(3, 4, 24), leaf({3, 4}, 25)});
}

TEST(Gradcheck, Reductions) {
  const V x = leaf({3, 4, 5}, 31);
  fd::Generator gen(32);
  const V xp(TD::randn({5, 3, 4}, gen).permute({1, 2, 0}), true);  // [3, 4, 5], non-contiguous
  const std::vector<std::vector<int64_t>> dim_sets = {{}, {0}, {1}, {-1}, {0, 2}, {1, 2}};
  for (const auto& in : {x, xp}) {
    for (const auto& dims : dim_sets) {
      for (bool keep : {false, true}) {
        const std::string tag = fd::to_string(Shape(dims.begin(), dims.end())) + (keep ? " keepdim" : "") +
                                (in.value().is_contiguous() ? "" : " permuted");
        check("sum " + tag, [dims, keep](const Vs& v) { return fd::sum(v[0], dims, keep); }, {in});
        check("mean " + tag, [dims, keep](const Vs& v) { return fd::mean(v[0], dims, keep); }, {in});
        check("var unbiased " + tag, [dims, keep](const Vs& v) { return fd::var(v[0], dims, true, keep); },
              {in});
        check("var biased " + tag, [dims, keep](const Vs& v) { return fd::var(v[0], dims, false, keep); },
              {in});
      }
    }
    for (int64_t dim : {0, 1, -1}) {
      for (bool keep : {false, true}) {
        check("max", [dim, keep](const Vs& v) { return fd::max(v[0], dim, keep).values; }, {in});
        check("min", [dim, keep](const Vs& v) { return fd::min(v[0], dim, keep).values; }, {in});
      }
    }
  }
}

TEST(Gradcheck, Matmul) {
  check("matmul batch x 2d", [](const Vs& v) { return fd::matmul(v[0], v[1]); },
        {leaf({2, 3, 4}, 41), leaf({4, 5}, 42)});
  check("matmul broadcast", [](const Vs& v) { return fd::matmul(v[0], v[1]); },
        {leaf({2, 1, 3, 4}, 43), leaf({3, 4, 2}, 44)});
  check("matmul transposed views", [](const Vs& v) { return fd::matmul(v[0], v[1]); },
        {transposed_leaf(3, 4, 45), transposed_leaf(4, 5, 46)});
  check("matmul sliced", [](const Vs& v) { return fd::matmul(v[0], v[1]); },
        {sliced_leaf(3, 4, 47), leaf({4, 2}, 48)});
  check("matmul wide", [](const Vs& v) { return fd::matmul(v[0], v[1]); },
        {leaf({2, 3}, 49), leaf({3, 300}, 50)});
  check("matmul of unsqueezed vector", [](const Vs& v) { return fd::matmul(fd::unsqueeze(v[0], 0), v[1]); },
        {leaf({4}, 51), leaf({4, 3}, 52)});
}

TEST(Gradcheck, JoiningAndIndexing) {
  const V a = leaf({2, 3}, 61), b = leaf({2, 5}, 62), t = transposed_leaf(2, 3, 63);
  check("concat dim 1", [](const Vs& v) { return fd::concat<double>({v[0], v[1], v[0]}, 1); }, {a, b});
  check("concat dim 0 nc", [](const Vs& v) { return fd::concat<double>({v[0], v[1]}, 0); }, {a, t});
  check("concat with a constant",
        [](const Vs& v) {
          return fd::concat<double>({v[0], v[1]}, -1);
        },
        {a, V(b.value())});
  check("stack", [](const Vs& v) { return fd::stack<double>({v[0], v[1]}, 1); }, {a, t});
  check("stack last", [](const Vs& v) { return fd::stack<double>({v[0], v[1], v[0]}, -1); }, {a, t});
  const Tensor<int64_t> rows = Tensor<int64_t>::from_vector({4}, {2, 0, 2, 2});  // repeats accumulate
  check("index_select", [rows](const Vs& v) { return fd::index_select(v[0], 0, rows); }, {leaf({3, 4}, 64)});
  check("index_select nc", [rows](const Vs& v) { return fd::index_select(v[0], 1, rows); },
        {transposed_leaf(2, 3, 65)});
  const Tensor<int64_t> gi = Tensor<int64_t>::from_vector({3, 3}, {0, 0, 3, 1, 2, 1, 3, 3, 3});
  check("gather", [gi](const Vs& v) { return fd::gather(v[0], 1, gi); }, {leaf({3, 4}, 66)});
  check("gather nc", [gi](const Vs& v) { return fd::gather(v[0], 1, gi.narrow(1, 0, 2)); },
        {transposed_leaf(3, 4, 67)});
  const Tensor<int64_t> g0 = Tensor<int64_t>::from_vector({2, 4}, {2, 0, 1, 1, 2, 2, 0, 1});
  check("gather dim 0", [g0](const Vs& v) { return fd::gather(v[0], 0, g0); }, {leaf({3, 4}, 68)});
}

TEST(Gradcheck, Views) {
  const V x = leaf({2, 3, 4}, 71);
  const V t(leaf({4, 3, 2}, 72).value().permute({2, 1, 0}), true);  // [2, 3, 4] non-contiguous
  for (const V& in : {x, t}) {
    const std::string tag = in.value().is_contiguous() ? "" : " nc";
    check("reshape" + tag, [](const Vs& v) { return fd::reshape(v[0], {4, -1}); }, {in});
    check("transpose" + tag, [](const Vs& v) { return fd::transpose(v[0], 0, 2); }, {in});
    check("permute" + tag, [](const Vs& v) { return fd::permute(v[0], {1, -1, 0}); }, {in});
    check("narrow" + tag, [](const Vs& v) { return fd::narrow(v[0], 2, 1, 2); }, {in});
    check("narrow negative start" + tag, [](const Vs& v) { return fd::narrow(v[0], -2, -2, 2); }, {in});
    check("slice" + tag, [](const Vs& v) { return fd::slice(v[0], 2, 0, 4, 3); }, {in});
    check("slice negative" + tag, [](const Vs& v) { return fd::slice(v[0], 1, -2, 3); }, {in});
    check("unsqueeze" + tag, [](const Vs& v) { return fd::unsqueeze(v[0], 1); }, {in});
    check("squeeze" + tag, [](const Vs& v) { return fd::squeeze(fd::narrow(v[0], 1, 1, 1), 1); }, {in});
    check("contiguous" + tag, [](const Vs& v) { return fd::contiguous(v[0]); }, {in});
    check("chain" + tag,
          [](const Vs& v) { return fd::mul(fd::transpose(v[0], 0, 1), fd::transpose(v[0], 0, 1)); }, {in});
  }
  check("expand", [](const Vs& v) { return fd::expand(v[0], {2, 3, 4}); }, {leaf({3, 1}, 73)});
  check("expand new dims", [](const Vs& v) { return fd::expand(v[0], {5, -1, 2}); }, {leaf({3, 1}, 74)});
  check("expand then reduce",
        [](const Vs& v) {
          return fd::sum(fd::mul(fd::expand(v[0], {4, 3}), v[1]), {0});
        },
        {leaf({1, 3}, 75), leaf({4, 3}, 76)});
}

TEST(Gradcheck, CatchesAWrongGradient) {
  // A deliberately wrong backward (factor 2 missing) must be reported: the check can fail.
  auto wrong_square = [](const Vs& v) {
    const TD x = v[0].value();
    return V::from_op(
        fd::mul(x, x), {v[0]}, [x](const TD& g, fd::GradientSink<double>& s) { s.add(0, fd::mul(g, x)); },
        "wrong_square");
  };
  const fd::GradcheckResult r = fd::gradcheck(wrong_square, {leaf({4}, 81)});
  EXPECT_FALSE(r.ok);
  EXPECT_FALSE(r.report.empty());
  // A backward that overwrites instead of accumulating is caught by the pre-filled gradients.
  auto overwrite = [](const Vs& v) {
    auto node = v[0].node();
    return V::from_op(
        v[0].value().clone(), {v[0]},
        [node](const TD& g, fd::GradientSink<double>&) { node->grad = g.clone(); }, "overwrite");
  };
  EXPECT_FALSE(fd::gradcheck(overwrite, {leaf({4}, 82)}).ok);
}

// ---------------------------------------------------------------------------------------------
// gradients at non-smooth points and of a composite graph, against torch autograd

namespace {
TD grad_of(const std::function<V(const V&)>& f, const TD& x_value) {
  V x(x_value.clone(), true);
  V y = f(x);
  y.backward(TD::ones(y.shape()));
  return x.grad();
}
}  // namespace

TEST(AutogradTorch, NonSmoothPointsFollowPyTorch) {
  const TD x = G("ag.x");  // [-1, 0, 2, -0, 1e-300]
  const TD gr = grad_of([](const V& v) { return fd::relu(v); }, x);
  expect_tensor_near(gr, G("ag.relu"), 0, "relu");
  EXPECT_EQ(gr.data()[1], 0.0) << "relu'(0) = 0";
  const TD ga = grad_of([](const V& v) { return fd::abs(v); }, x);
  expect_tensor_near(ga, G("ag.abs"), 0, "abs");
  EXPECT_EQ(ga.data()[1], 0.0) << "abs'(0) = 0";
  // clamp passes the gradient at the edges: x == min and x == max give 1.
  const TD gc = grad_of([](const V& v) { return fd::clamp(v, -0.5, 0.5); }, G("ag.clamp_x"));
  expect_tensor_near(gc, G("ag.clamp"), 0, "clamp");
  EXPECT_EQ(gc.to_vector(), (std::vector<double>{0, 1, 1, 1, 0, 1}));
  expect_tensor_near(grad_of([](const V& v) { return fd::softplus(v); }, G("ag.softplus_x")),
                     G("ag.softplus"), 1e-14, "softplus");
  expect_tensor_near(grad_of([](const V& v) { return fd::mish(v); }, G("ag.softplus_x")), G("ag.mish"), 1e-14,
                     "mish");
  // max / min along a dim with ties: the whole gradient goes to the first index.
  const TD xm = G("ag.max_x");
  const TD g1 = grad_of([](const V& v) { return fd::max(v, 1).values; }, xm);
  expect_tensor_near(g1, G("ag.max_d1"), 0, "max dim 1");
  EXPECT_EQ(g1.to_vector(), (std::vector<double>{0, 1, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0}));
  expect_tensor_near(grad_of([](const V& v) { return fd::max(v, 0).values; }, xm), G("ag.max_d0"), 0,
                     "max dim 0");
  expect_tensor_near(grad_of([](const V& v) { return fd::min(v, 1).values; }, xm), G("ag.min_d1"), 0,
                     "min dim 1");
  expect_tensor_near(grad_of([](const V& v) { return fd::max(v, 1, true).values; }, xm), G("ag.max_d1"), 0,
                     "max dim 1 keepdim");
}

TEST(AutogradTorch, CompositeGraphMatchesTorch) {
  // loss = sum(mish(A @ B + c) * w) + sum(var(A, dim 1))
  V A(G("comp.A"), true), B(G("comp.B"), true), c(G("comp.c"), true);
  const V w(G("comp.w"));
  V loss = fd::add(fd::sum(fd::mul(fd::mish(fd::add(fd::matmul(A, B), c)), w)), fd::sum(fd::var(A, {1})));
  EXPECT_NEAR(loss.value().item(), G("comp.loss").item(), 1e-12);
  loss.backward();
  expect_tensor_near(A.grad(), G("comp.gA"), 1e-12, "dA");
  expect_tensor_near(B.grad(), G("comp.gB"), 1e-12, "dB");
  expect_tensor_near(c.grad(), G("comp.gc"), 1e-12, "dc");
  EXPECT_FALSE(w.grad().defined());
}

// ---------------------------------------------------------------------------------------------
// graph mechanics

TEST(Autograd, GradientsAccumulateAcrossBackwardCalls) {
  V x(TD::from_vector({3}, {1.0, -2.0, 0.5}), true);
  for (int i = 0; i < 2; ++i) fd::sum(fd::mul(x, x)).backward();
  EXPECT_EQ(x.grad().to_vector(), (std::vector<double>{4.0, -8.0, 2.0}));  // 2 * 2x
  x.zero_grad();
  EXPECT_FALSE(x.grad().defined());
  fd::sum(fd::mul_scalar(x, 3.0)).backward();
  EXPECT_EQ(x.grad().to_vector(), (std::vector<double>{3.0, 3.0, 3.0}));
  // A leaf used twice in one graph (diamond): d/dx (h*h + h) with h = exp(x) is (2h + 1) h.
  x.zero_grad();
  const V h = fd::exp(x);
  fd::sum(fd::add(fd::mul(h, h), h)).backward();
  for (int i = 0; i < 3; ++i) {
    const double e = std::exp(x.value().data()[i]);
    EXPECT_NEAR(x.grad().data()[i], (2 * e + 1) * e, 1e-12);
  }
  // A leaf as the root: its gradient is the cotangent.
  V y(TD::zeros({2}), true);
  y.backward(TD::from_vector({2}, {5.0, 6.0}));
  EXPECT_EQ(y.grad().to_vector(), (std::vector<double>{5.0, 6.0}));
}

TEST(Autograd, OnlyInputsThatRequireGradGetGradients) {
  V a(TD::ones({2}), true), b(TD::full({2}, 3.0), false);
  V y = fd::sum(fd::mul(a, b));
  EXPECT_TRUE(y.requires_grad());
  EXPECT_FALSE(y.is_leaf());
  y.backward();
  EXPECT_EQ(a.grad().to_vector(), (std::vector<double>{3.0, 3.0}));
  EXPECT_FALSE(b.grad().defined());
  const V z = fd::mul(b, b);
  EXPECT_FALSE(z.requires_grad());
  EXPECT_TRUE(z.node()->inputs.empty());
  expect_error([&] { z.backward(TD::ones({2})); }, {"backward", "does not require grad"});
  V r = fd::mul(a, a);
  expect_error([&] { r.set_requires_grad(false); }, {"set_requires_grad", "mul"});
}

TEST(Autograd, DetachCutsTheGraphAndSharesTheValue) {
  V x(TD::from_vector({2}, {2.0, 3.0}), true);
  const V d = x.detach();
  EXPECT_FALSE(d.requires_grad());
  EXPECT_EQ(d.value().storage(), x.value().storage());
  const V c = fd::mul(d, d);
  EXPECT_FALSE(c.requires_grad());
  // y = x * detach(x): dy/dx = detach(x) = x, not 2x.
  fd::sum(fd::mul(x, x.detach())).backward();
  EXPECT_EQ(x.grad().to_vector(), (std::vector<double>{2.0, 3.0}));
  // Detaching a result keeps its value and drops its record.
  const V r = fd::exp(x);
  const V rd = r.detach();
  EXPECT_TRUE(rd.is_leaf());
  EXPECT_FALSE(rd.requires_grad());
  EXPECT_EQ(rd.value().to_vector(), r.value().to_vector());
}

TEST(Autograd, NoGradGuardRecordsNothingAndIsThreadLocal) {
  V x(TD::from_vector({2}, {1.0, 2.0}), true);
  {
    fd::NoGradGuard guard;
    EXPECT_FALSE(fd::is_grad_enabled());
    const V y = fd::mul(x, x);
    EXPECT_FALSE(y.requires_grad());
    EXPECT_TRUE(y.is_leaf());
    EXPECT_TRUE(y.node()->inputs.empty());
    EXPECT_FALSE(static_cast<bool>(y.node()->backward));
    EXPECT_EQ(y.value().to_vector(), (std::vector<double>{1.0, 4.0}));
    {
      fd::NoGradGuard nested;
      EXPECT_FALSE(fd::is_grad_enabled());
    }
    EXPECT_FALSE(fd::is_grad_enabled());  // the nested guard restores "off", not "on"

    // Another thread is unaffected: it records and can run backward.
    bool other_enabled = false, other_records = false;
    std::vector<double> other_grad;
    std::thread worker([&] {
      other_enabled = fd::is_grad_enabled();
      V z(TD::from_vector({2}, {1.0, 2.0}), true);
      V w = fd::sum(fd::mul(z, z));
      other_records = w.requires_grad() && !w.node()->inputs.empty();
      try {  // an exception must not escape the thread (it would terminate the test program)
        w.backward();
        other_grad = z.grad().to_vector();
      } catch (const fd::Error&) {
      }
    });
    worker.join();
    EXPECT_TRUE(other_enabled);
    EXPECT_TRUE(other_records);
    EXPECT_EQ(other_grad, (std::vector<double>{2.0, 4.0}));
    // And a guard in another thread does not switch recording off here after the guard ends.
  }
  EXPECT_TRUE(fd::is_grad_enabled());
  std::thread off([] {
    fd::NoGradGuard g;
    std::this_thread::yield();
  });
  off.join();
  EXPECT_TRUE(fd::is_grad_enabled());
  EXPECT_TRUE(fd::mul(x, x).requires_grad());
}

TEST(Autograd, RetainGraphAllowsASecondBackward) {
  V x(TD::from_vector({2}, {1.0, -1.0}), true);
  V y = fd::sum(fd::mul(fd::exp(x), x));
  y.backward({}, /*retain_graph=*/true);
  const std::vector<double> once = x.grad().to_vector();
  y.backward();  // works thanks to retain_graph, and frees the graph
  for (int i = 0; i < 2; ++i) EXPECT_NEAR(x.grad().data()[i], 2 * once[i], 1e-15);
  expect_error([&] { y.backward(); }, {"backward", "retain_graph"});

  // Without retain_graph the second call throws forediff::Error.
  V z = fd::sum(fd::square(x));
  z.backward();
  EXPECT_THROW(z.backward(), fd::Error);
  // A new graph on top of a freed intermediate cannot go back through it.
  V h = fd::exp(x);
  fd::sum(h).backward();
  V again = fd::sum(fd::mul(h, h));
  expect_error([&] { again.backward(); }, {"backward", "exp", "retain_graph"});
}

TEST(Autograd, BackwardNeedsACotangentOfTheRightShape) {
  V x(TD::ones({2, 3}), true);
  V y = fd::mul_scalar(x, 2.0);
  expect_error([&] { y.backward(); }, {"backward", "cotangent", "[2, 3]"});
  expect_error([&] { y.backward(TD::ones({3, 2})); }, {"backward", "[3, 2]", "[2, 3]"});
  y.backward(TD::full({2, 3}, 0.5));
  EXPECT_EQ(x.grad().to_vector(), std::vector<double>(6, 1.0));
  // A single-element non-0-d result has the implied seed 1.
  V s = fd::sum(x, {0, 1}, /*keepdim=*/true);
  EXPECT_EQ(s.shape(), (Shape{1, 1}));
  x.zero_grad();
  s.backward();
  EXPECT_EQ(x.grad().to_vector(), std::vector<double>(6, 1.0));
}

TEST(Autograd, GraphIsReleasedAfterBackward) {
  V x(TD::from_vector({3}, {0.1, 0.2, 0.3}), true);
  std::weak_ptr<fd::VariableNode<double>> mid_node, root_node;
  std::weak_ptr<fd::Storage<double>> mid_value;
  V y;
  {
    V mid = fd::tanh(fd::mul(x, x));
    mid_node = mid.node();
    mid_value = mid.value().storage();
    y = fd::sum(fd::exp(mid));
  }
  ASSERT_FALSE(mid_node.expired());  // held by the graph
  y.backward();
  EXPECT_TRUE(mid_node.expired()) << "backward must drop the records of intermediate results";
  EXPECT_TRUE(mid_value.expired()) << "and the tensors their closures kept";
  EXPECT_TRUE(y.node()->inputs.empty());
  EXPECT_TRUE(x.grad().defined());

  // With retain_graph the records stay until a final backward.
  V z;
  {
    V mid = fd::sin(x);
    mid_node = mid.node();
    z = fd::sum(fd::square(mid));
  }
  z.backward({}, true);
  EXPECT_FALSE(mid_node.expired());
  z.backward();
  EXPECT_TRUE(mid_node.expired());
  // Intermediate gradients are not kept on results that the user still holds.
  V m = fd::exp(x);
  fd::sum(m).backward();
  EXPECT_FALSE(m.grad().defined());
}

// Gradient-complete hooks: each hooked leaf the pass reaches is called once, after its last
// contribution (its gradient then equals the final one bit for bit, also for a leaf used at two depths
// and twice by one op), in the order the pass finishes the leaves, the same on every run.
TEST(Autograd, GradCompleteHooksFireOnceWithTheFinalGradientInPassOrder) {
  const V x = leaf({4, 3}, 11);
  V w1 = leaf({3, 5}, 12), w2 = leaf({5, 2}, 13), a = leaf({3, 5}, 14), unused = leaf({2}, 15);
  V fixed(TD::ones({4, 2}), false);
  struct Call {
    std::string name;
    TD grad;
  };
  std::vector<Call> calls;
  const std::vector<std::pair<std::string, V*>> hooked{
      {"w1", &w1}, {"w2", &w2}, {"a", &a}, {"unused", &unused}, {"fixed", &fixed}};
  for (const auto& [name, v] : hooked) {
    v->set_grad_complete_hook([&calls, name = name](const TD& g) {
      calls.push_back({name, g.defined() ? g.clone() : TD()});
    });
  }
  // a feeds the first layer beside w1 and, later in the pass, the loss directly (twice to one mul).
  const auto loss = [&] {
    const V h = fd::tanh(fd::matmul(x, fd::add(w1, a)));
    return fd::add(fd::sum(fd::mul(fd::matmul(h, w2), fixed)), fd::sum(fd::mul(a, a)));
  };
  loss().backward();
  const std::vector<std::string> first_order = [&] {
    std::vector<std::string> names;
    for (const Call& c : calls) names.push_back(c.name);
    return names;
  }();
  // The loss's own term finishes nothing; w2's matmul comes before the first layer's add of w1 and a.
  EXPECT_EQ(first_order, (std::vector<std::string>{"w2", "w1", "a"}));
  for (const Call& c : calls) {
    const V& v =
        *std::find_if(hooked.begin(), hooked.end(), [&](const auto& h) { return h.first == c.name; })->second;
    ASSERT_TRUE(c.grad.defined()) << c.name;
    EXPECT_EQ(c.grad.to_vector(), v.grad().to_vector()) << c.name << ": called before its final gradient";
  }
  // A second pass accumulates; each leaf is called again, once, with the sum, in the same order.
  const std::vector<double> once = a.grad().to_vector();
  calls.clear();
  loss().backward();
  ASSERT_EQ(calls.size(), 3u);
  for (size_t i = 0; i < 3; ++i) EXPECT_EQ(calls[i].name, first_order[i]);
  for (size_t k = 0; k < once.size(); ++k) EXPECT_EQ(calls[2].grad.data()[k], a.grad().data()[k]);
  // Removed hooks are not called; a hooked leaf as the root is called with its seed.
  for (const auto& [name, v] : hooked) v->set_grad_complete_hook(nullptr);
  calls.clear();
  loss().backward();
  EXPECT_TRUE(calls.empty());
  unused.set_grad_complete_hook([&calls](const TD& g) { calls.push_back({"root", g.clone()}); });
  unused.backward(TD::from_vector({2}, {5.0, 6.0}));
  ASSERT_EQ(calls.size(), 1u);
  EXPECT_EQ(calls[0].grad.to_vector(), (std::vector<double>{5.0, 6.0}));
  // Only leaves have a final gradient.
  const V r = fd::exp(x);
  expect_error([&] { V(r).set_grad_complete_hook([](const TD&) {}); }, {"set_grad_complete_hook", "exp"});
}

// A pass with hooked inputs computes the same gradients: finite differences agree, and the gradients
// match those of the pass without hooks bit for bit.
TEST(Autograd, GradCompleteHooksLeaveGradientsUnchanged) {
  // in[1] at two depths, in[2] broadcast.
  const auto f = [](const Vs& in) {
    const V h = fd::mish(fd::add(fd::matmul(in[0], in[1]), in[2]));
    return fd::add(fd::matmul(h, in[3]), fd::sum(fd::mul(in[1], in[1])));
  };
  Vs inputs{leaf({3, 4}, 21), leaf({4, 2}, 22), leaf({1, 2}, 23), leaf({2, 3}, 24)};
  Vs plain;
  for (const V& in : inputs) plain.push_back(V(in.value().clone(), true));
  int calls = 0;
  for (V& in : inputs) in.set_grad_complete_hook([&calls](const TD&) { ++calls; });
  check("hooked", f, inputs);
  EXPECT_GT(calls, 0);
  for (V& in : inputs) in.zero_grad();
  const TD cotangent = TD::full({3, 3}, 0.25);
  f(inputs).backward(cotangent);
  f(plain).backward(cotangent);
  for (size_t i = 0; i < inputs.size(); ++i)
    EXPECT_EQ(inputs[i].grad().to_vector(), plain[i].grad().to_vector()) << "input " << i;
}

TEST(Autograd, MatmulNeedsMatrices) {
  const V v(TD::ones({3}), true), m(TD::ones({3, 2}), true);
  expect_error([&] { fd::matmul(v, m); }, {"matmul", "[3]", "[3, 2]"});
}
