// Tests for the plain-tensor kernels in ops/: elementwise maps with broadcasting, reductions, gemm and
// batched matmul, concat / stack / index_select / gather. Forward values are compared with torch
// (float64) golden data from tests/reference/gen_ops.py, for float and double, on contiguous and
// strided inputs; results must be bitwise identical for one and two threads; shape errors must name
// the op and the shapes.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <functional>
#include <limits>
#include <string>
#include <vector>

#include "forediff/core/tensor.hpp"
#include "forediff/core/threading.hpp"
#include "forediff/io/safetensors.hpp"
#include "forediff/ops/elementwise.hpp"
#include "forediff/ops/gemm.hpp"
#include "forediff/ops/indexing.hpp"
#include "forediff/ops/reduce.hpp"

namespace fd = forediff;
using fd::Shape;
using fd::Tensor;

namespace {

const fd::SafetensorsFile& golden() {
  static const fd::SafetensorsFile f =
      fd::SafetensorsFile::read(std::string(FOREDIFF_GOLDEN_DIR) + "/ops.safetensors");
  return f;
}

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

// The golden writer stores 0-d arrays as [1]; their names are listed in the "zero_dim" metadata.
bool is_zero_dim(const std::string& name) {
  const std::string list = "," + golden().metadata().at("zero_dim") + ",";
  return list.find("," + name + ",") != std::string::npos;
}

template <class T>
Tensor<T> G(const std::string& name) {
  Tensor<T> t = golden().get<T>(name);
  return is_zero_dim(name) ? t.reshape({}) : t;
}

template <class T>
double tolerance() {
  return std::is_same_v<T, float> ? 2e-5 : 1e-12;
}

// Compares got (any strides) with the golden array `name` elementwise: |got - want| <= tol (1 + |want|),
// where want is torch's float64 value rounded to T (so tol = 0 demands exact equality in T).
template <class T>
void expect_golden(const Tensor<T>& got, const std::string& name, double tol = tolerance<T>()) {
  SCOPED_TRACE(name);
  const Tensor<T> want = G<T>(name);
  ASSERT_EQ(got.shape(), want.shape()) << fd::to_string(got.shape()) << " vs " << fd::to_string(want.shape());
  const std::vector<T> g = got.to_vector();
  const std::vector<T> w = want.to_vector();
  int bad = 0;
  for (size_t i = 0; i < w.size(); ++i) {
    const double err = std::abs(static_cast<double>(g[i]) - static_cast<double>(w[i]));
    if (!(err <= tol * (1 + std::abs(static_cast<double>(w[i])))) && bad++ < 5)
      ADD_FAILURE() << name << " element " << i << ": got " << g[i] << ", torch " << w[i];
  }
}

template <class T>
bool bitwise_equal(const Tensor<T>& a, const Tensor<T>& b) {
  if (a.shape() != b.shape()) return false;
  const Tensor<T> ac = a.contiguous(), bc = b.contiguous();
  return std::memcmp(ac.data(), bc.data(), sizeof(T) * static_cast<size_t>(ac.numel())) == 0;
}

template <class T>
class OpsTyped : public ::testing::Test {};
using FloatTypes = ::testing::Types<float, double>;
TYPED_TEST_SUITE(OpsTyped, FloatTypes);

}  // namespace

// ---------------------------------------------------------------------------------------------
// elementwise

TYPED_TEST(OpsTyped, BinaryBroadcast3x1x4With2x1) {
  using T = TypeParam;
  const Tensor<T> a = G<T>("bin.a"), b = G<T>("bin.b");
  ASSERT_EQ(a.shape(), (Shape{3, 1, 4}));
  ASSERT_EQ(b.shape(), (Shape{2, 1}));
  expect_golden(fd::add(a, b), "bin.add");
  expect_golden(fd::sub(a, b), "bin.sub");
  expect_golden(fd::mul(a, b), "bin.mul");
  expect_golden(fd::div(a, b), "bin.div");
  expect_golden(fd::pow(a, b), "bin.pow");
  expect_golden(a + b, "bin.add");
  expect_golden(a - b, "bin.sub");
  expect_golden(a * b, "bin.mul");
  expect_golden(a / b, "bin.div");
}

TYPED_TEST(OpsTyped, BinaryWithScalars) {
  using T = TypeParam;
  const Tensor<T> a = G<T>("sc.a"), s = G<T>("sc.s");
  ASSERT_EQ(s.dim(), 0);
  expect_golden(fd::add(a, s), "sc.add");
  expect_golden(fd::add(s, a), "sc.add");
  expect_golden(fd::sub(s, a), "sc.sub_sa");
  expect_golden(fd::mul(a, s), "sc.mul");
  expect_golden(fd::div(a, s), "sc.div_as");
  expect_golden(fd::div(s, a), "sc.div_sa");
  expect_golden(fd::pow(a, s), "sc.pow_as");
  expect_golden(fd::pow(a, s.item()), "sc.pow_as");
  expect_golden(fd::mul(s, s), "sc.ss_mul");
  expect_golden(fd::add_scalar(fd::mul_scalar(a, s.item()), T(0)), "sc.mul");
  expect_golden(fd::add_scalar(a, s.item()), "sc.add");
  // A [1]-shaped operand broadcasts like a scalar.
  expect_golden(fd::mul(a, s.reshape({1})), "sc.mul");
}

TYPED_TEST(OpsTyped, NonContiguousOperands) {
  using T = TypeParam;
  const Tensor<T> a = G<T>("nc.a_base").transpose(0, 1);
  const Tensor<T> b = G<T>("nc.b_base").slice(1, 0, 8, 2);
  const Tensor<T> c = G<T>("nc.c_base").expand({3, 4});
  ASSERT_FALSE(a.is_contiguous());
  ASSERT_FALSE(b.is_contiguous());
  ASSERT_FALSE(c.is_contiguous());
  expect_golden(fd::add(a, b), "nc.add_ab");
  expect_golden(fd::sub(c, a), "nc.sub_ca");
  expect_golden(fd::mul(a, c), "nc.mul_ac");
  expect_golden(fd::div(b, c), "nc.div_bc");
  expect_golden(fd::exp(a), "nc.exp_a");
  expect_golden(fd::tanh(b), "nc.tanh_b");
  expect_golden(fd::neg(c), "nc.neg_c");
  expect_golden(-c, "nc.neg_c");
  // Results are fresh contiguous tensors, the inputs are untouched.
  const Tensor<T> r = fd::add(a, b);
  EXPECT_TRUE(r.is_contiguous());
  EXPECT_NE(r.storage(), a.storage());
}

TYPED_TEST(OpsTyped, UnaryOpsContiguousTransposedSliced) {
  using T = TypeParam;
  const Tensor<T> x = G<T>("un.x");
  const Tensor<T> xt = x.transpose(0, 1), xs = x.slice(1, 1, 7, 2);
  using Fn = std::function<Tensor<T>(const Tensor<T>&)>;
  const std::vector<std::pair<std::string, Fn>> ops = {
      {"neg", [](const Tensor<T>& t) { return fd::neg(t); }},
      {"exp", [](const Tensor<T>& t) { return fd::exp(t); }},
      {"sin", [](const Tensor<T>& t) { return fd::sin(t); }},
      {"cos", [](const Tensor<T>& t) { return fd::cos(t); }},
      {"tanh", [](const Tensor<T>& t) { return fd::tanh(t); }},
      {"sigmoid", [](const Tensor<T>& t) { return fd::sigmoid(t); }},
      {"relu", [](const Tensor<T>& t) { return fd::relu(t); }},
      {"softplus", [](const Tensor<T>& t) { return fd::softplus(t); }},
      {"mish", [](const Tensor<T>& t) { return fd::mish(t); }},
      {"silu", [](const Tensor<T>& t) { return fd::silu(t); }},
      {"abs", [](const Tensor<T>& t) { return fd::abs(t); }},
      {"square", [](const Tensor<T>& t) { return fd::square(t); }},
  };
  for (const auto& [name, f] : ops) {
    expect_golden(f(x), "un." + name);
    expect_golden(f(xt), "un_t." + name);
    expect_golden(f(xs), "un_s." + name);
  }
  expect_golden(fd::clamp(x, T(-0.5), T(0.7)), "un.clamp");
  const Tensor<T> p = G<T>("un.p");
  expect_golden(fd::log(p), "un.log");
  expect_golden(fd::sqrt(p), "un.sqrt");
  expect_golden(fd::rsqrt(p), "un.rsqrt");
  expect_golden(fd::pow(p, T(2.5)), "un.pow2_5");
  expect_golden(fd::log(p.transpose(0, 1)), "un_t.log");
}

TYPED_TEST(OpsTyped, SoftplusThresholdIsTwentyAsInPyTorch) {
  using T = TypeParam;
  // Linear strictly above 20; log1p(exp(x)) at and below (they differ by exp(-20) ~ 2e-9 at 20).
  const Tensor<T> x = Tensor<T>::from_vector({4}, {T(20), T(20.5), T(100), T(-100)});
  const Tensor<T> y = fd::softplus(x);
  EXPECT_EQ(y.data()[1], T(20.5));
  EXPECT_EQ(y.data()[2], T(100));
  EXPECT_TRUE(std::isfinite(y.data()[2]));
  EXPECT_GT(y.data()[3], T(0));
  if constexpr (std::is_same_v<T, double>) {
    EXPECT_NEAR(y.data()[0], 20.0 + 2.061153618190204e-9, 1e-15);
  }
}

TYPED_TEST(OpsTyped, WhereBroadcastsAllThree) {
  using T = TypeParam;
  const Tensor<T> out = fd::where(G<T>("where.cond"), G<T>("where.a"), G<T>("where.b"));
  EXPECT_EQ(out.shape(), (Shape{3, 2, 4}));
  expect_golden(out, "where.out", 0.0);
}

TYPED_TEST(OpsTyped, InPlaceAddBroadcastsIntoStridedDestination) {
  using T = TypeParam;
  Tensor<T> base = Tensor<T>::zeros({4, 3});
  Tensor<T> dst = base.transpose(0, 1);  // [3, 4] view
  fd::add_(dst, Tensor<T>::from_vector({4}, {1, 2, 3, 4}));
  EXPECT_EQ(base.to_vector(), (std::vector<T>{1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4}));
  Tensor<T> c = Tensor<T>::ones({2, 2});
  fd::add_(c, Tensor<T>::scalar(T(0.5)));
  EXPECT_EQ(c.to_vector(), std::vector<T>(4, T(1.5)));
}

// ---------------------------------------------------------------------------------------------
// reductions

namespace {
const std::vector<std::pair<std::string, std::vector<int64_t>>> kDimSets = {
    {"all", {}},   {"d0", {0}},      {"d1", {1}},      {"d2", {2}},
    {"dm1", {-1}}, {"d0_2", {0, 2}}, {"d1_2", {1, 2}}, {"d012", {0, 1, 2}}};
}

TYPED_TEST(OpsTyped, SumMeanVarOverAnyDims) {
  using T = TypeParam;
  const Tensor<T> x = G<T>("red.x");
  const Tensor<T> xp = x.permute({2, 0, 1});
  for (const auto& [key, dims] : kDimSets) {
    for (int keep = 0; keep < 2; ++keep) {
      const std::string s = key + ".k" + std::to_string(keep);
      for (const auto& [prefix, t] : {std::pair<std::string, Tensor<T>>{"red", x}, {"redp", xp}}) {
        expect_golden(fd::sum(t, dims, keep), prefix + ".sum." + s);
        expect_golden(fd::mean(t, dims, keep), prefix + ".mean." + s);
        expect_golden(fd::var(t, dims, /*unbiased=*/true, keep), prefix + ".var1." + s);
        expect_golden(fd::var(t, dims, /*unbiased=*/false, keep), prefix + ".var0." + s);
      }
    }
  }
  // Default arguments reduce everything to a 0-d tensor; var is unbiased by default.
  EXPECT_EQ(fd::sum(x).dim(), 0);
  expect_golden(fd::var(x), "red.var1.all.k0");
  // Repeated dims (given twice, once negative) count once.
  expect_golden(fd::sum(x, {2, -1}), "red.sum.d2.k0");
}

TYPED_TEST(OpsTyped, MaxMinValuesAndFirstIndexOfTies) {
  using T = TypeParam;
  const Tensor<T> x = G<T>("mm.x");
  for (int dim = 0; dim < 2; ++dim) {
    for (int keep = 0; keep < 2; ++keep) {
      const std::string s = ".d" + std::to_string(dim) + ".k" + std::to_string(keep);
      const auto mx = fd::max(x, dim, keep);
      expect_golden(mx.values, "mm.max" + s + ".values", 0.0);
      EXPECT_EQ(mx.indices.shape(), G<int64_t>("mm.max" + s + ".indices").shape());
      EXPECT_EQ(mx.indices.to_vector(), G<int64_t>("mm.max" + s + ".indices").to_vector()) << s;
      const auto mn = fd::min(x, dim - 2, keep);  // negative dim
      expect_golden(mn.values, "mm.min" + s + ".values", 0.0);
      EXPECT_EQ(mn.indices.to_vector(), G<int64_t>("mm.min" + s + ".indices").to_vector()) << s;
    }
  }
  const auto m3 = fd::max(G<T>("mm3.x").permute({1, 2, 0}), 1);
  expect_golden(m3.values, "mm3.max_perm.values", 0.0);
  EXPECT_EQ(m3.indices.to_vector(), G<int64_t>("mm3.max_perm.indices").to_vector());
  // An explicit tie: first index wins for both max and min.
  const Tensor<T> tie = Tensor<T>::from_vector({1, 5}, {T(1), T(3), T(0), T(3), T(0)});
  EXPECT_EQ(fd::max(tie, 1).indices.item(), 1);
  EXPECT_EQ(fd::min(tie, 1).indices.item(), 2);
}

TYPED_TEST(OpsTyped, SumToUndoesBroadcasting) {
  using T = TypeParam;
  const Tensor<T> g = Tensor<T>::ones({2, 3, 4});
  EXPECT_EQ(fd::sum_to(g, {3, 1}).to_vector(), std::vector<T>(3, T(8)));
  EXPECT_EQ(fd::sum_to(g, {}).item(), T(24));
  EXPECT_EQ(fd::sum_to(g, {1, 3, 4}).shape(), (Shape{1, 3, 4}));
  EXPECT_EQ(fd::sum_to(g, {2, 3, 4}).storage(), g.storage());
  expect_error([&] { fd::sum_to(g, {5, 4}); }, {"sum_to", "[2, 3, 4]", "[5, 4]"});
}

// ---------------------------------------------------------------------------------------------
// gemm and matmul

namespace {
// The obvious triple loop, the slow twin of gemm.
template <class T>
void naive_gemm(bool ta, bool tb, int64_t M, int64_t N, int64_t K, T alpha, const T* A, int64_t lda,
                const T* B, int64_t ldb, T beta, T* C, int64_t ldc) {
  for (int64_t i = 0; i < M; ++i)
    for (int64_t j = 0; j < N; ++j) {
      double s = 0;
      for (int64_t k = 0; k < K; ++k)
        s += double(ta ? A[k * lda + i] : A[i * lda + k]) * double(tb ? B[j * ldb + k] : B[k * ldb + j]);
      C[i * ldc + j] = static_cast<T>(alpha * s + (beta == T(0) ? 0.0 : double(beta) * C[i * ldc + j]));
    }
}
}  // namespace

TYPED_TEST(OpsTyped, GemmMatchesTripleLoopForAllTransposes) {
  using T = TypeParam;
  fd::Generator gen(5);
  const int64_t M = 7, N = 300, K = 9;  // N > 256: several column chunks
  for (int ta = 0; ta < 2; ++ta)
    for (int tb = 0; tb < 2; ++tb)
      for (T beta : {T(0), T(0.5)}) {
        const int64_t lda = (ta ? M : K) + 3, ldb = (tb ? K : N) + 2, ldc = N + 5;  // padded leading dims
        Tensor<T> A = Tensor<T>::randn({(ta ? K : M) * lda}, gen);
        Tensor<T> B = Tensor<T>::randn({(tb ? N : K) * ldb}, gen);
        Tensor<T> C0 = Tensor<T>::randn({M * ldc}, gen);
        if (beta == T(0))
          for (int64_t i = 0; i < M * ldc; i += 2) C0.data()[i] = std::numeric_limits<T>::quiet_NaN();
        Tensor<T> C = C0.clone(), R = C0.clone();
        fd::gemm<T>(ta, tb, M, N, K, T(1.5), A.data(), lda, B.data(), ldb, beta, C.data(), ldc);
        naive_gemm<T>(ta, tb, M, N, K, T(1.5), A.data(), lda, B.data(), ldb, beta, R.data(), ldc);
        for (int64_t i = 0; i < M; ++i)
          for (int64_t j = 0; j < N; ++j)
            ASSERT_NEAR(C.data()[i * ldc + j], R.data()[i * ldc + j], 50 * tolerance<T>())
                << "ta " << ta << " tb " << tb << " beta " << beta << " at " << i << "," << j;
        // Padding between rows is left alone.
        for (int64_t i = 0; i < M; ++i)
          for (int64_t j = N; j < ldc; ++j) {
            const T c = C.data()[i * ldc + j], c0 = C0.data()[i * ldc + j];
            ASSERT_TRUE(c == c0 || (std::isnan(c) && std::isnan(c0)));
          }
      }
  // K == 0: C = beta C.
  Tensor<T> C = Tensor<T>::full({6}, T(2));
  fd::gemm<T>(false, false, 2, 3, 0, T(1), nullptr, 1, nullptr, 3, T(0.5), C.data(), 3);
  EXPECT_EQ(C.to_vector(), std::vector<T>(6, T(1)));
}

TYPED_TEST(OpsTyped, MatmulAgainstTorch) {
  using T = TypeParam;
  auto check = [](const std::string& name, const Tensor<T>& a, const Tensor<T>& b) {
    expect_golden(fd::matmul(a, b), "mat." + name + ".out", 10 * tolerance<T>());
  };
  for (const char* name :
       {"batch_2d", "bcast", "wide", "vec_mat", "mat_vec", "vec_vec", "bmat_vec", "vec_bmat"})
    check(name, G<T>(std::string("mat.") + name + ".a"), G<T>(std::string("mat.") + name + ".b"));
  // Transposed views (no copy needed), a batched transposed view and a column slice.
  check("trans_wide", G<T>("mat.trans_wide.a").transpose(0, 1), G<T>("mat.trans_wide.b").transpose(0, 1));
  check("batch_trans", G<T>("mat.batch_trans.a"), G<T>("mat.batch_trans.b").transpose(1, 2));
  check("sliced", G<T>("mat.sliced.a").narrow(1, 2, 4), G<T>("mat.sliced.b"));
  EXPECT_EQ(fd::matmul(G<T>("mat.vec_vec.a"), G<T>("mat.vec_vec.b")).dim(), 0);
  EXPECT_EQ(fd::matmul(G<T>("mat.bcast.a"), G<T>("mat.bcast.b")).shape(), (Shape{5, 2, 3, 6}));
  // A strided slice (step 2) and an expanded operand need a copy; results must still be right.
  const Tensor<T> a = G<T>("mat.wide.a"), b = G<T>("mat.wide.b");
  Tensor<T> b2 = Tensor<T>::zeros({4, 600});
  b2.slice(1, 0, 600, 2).copy_(b);
  expect_golden(fd::matmul(a, b2.slice(1, 0, 600, 2)), "mat.wide.out", 10 * tolerance<T>());
  const Tensor<T> ones_col = Tensor<T>::ones({4, 1}).expand({4, 3});
  const Tensor<T> want = fd::sum(a, {1}, true).expand({3, 3});
  const Tensor<T> got = fd::matmul(a, ones_col);
  for (int64_t i = 0; i < 3; ++i)
    for (int64_t j = 0; j < 3; ++j) EXPECT_NEAR(got.at({i, j}), want.at({i, j}), 10 * tolerance<T>());
}

// ---------------------------------------------------------------------------------------------
// joining and indexing

TYPED_TEST(OpsTyped, ConcatStackAgainstTorch) {
  using T = TypeParam;
  const Tensor<T> p0 = G<T>("cat.p0"), p1 = G<T>("cat.p1"), p2 = G<T>("cat.p2");
  expect_golden(fd::concat<T>({p0, p1}, 1), "cat.d1", 0.0);
  expect_golden(fd::concat<T>({p0, p1}, -1), "cat.d1", 0.0);
  expect_golden(fd::concat<T>({p0, p2, p0}, 0), "cat.d0", 0.0);
  expect_golden(fd::concat<T>({p0, G<T>("cat.p3_base").transpose(0, 1)}, 0), "cat.nc", 0.0);
  const Tensor<T> s0 = G<T>("stack.s0"), s1 = G<T>("stack.s1"), s2 = G<T>("stack.s2");
  for (int d = 0; d < 3; ++d)
    expect_golden(fd::stack<T>({s0, s1, s2}, d), "stack.d" + std::to_string(d), 0.0);
  expect_golden(fd::stack<T>({s0, s1, s2}, -1), "stack.d2", 0.0);
}

TYPED_TEST(OpsTyped, IndexSelectGatherAgainstTorch) {
  using T = TypeParam;
  const Tensor<T> x = G<T>("isel.x");
  expect_golden(fd::index_select(x, 0, G<int64_t>("isel.i0")), "isel.d0", 0.0);
  expect_golden(fd::index_select(x, 1, G<int64_t>("isel.i1")), "isel.d1", 0.0);
  expect_golden(fd::index_select(x, -1, G<int64_t>("isel.i1")), "isel.d1", 0.0);
  expect_golden(fd::index_select(x.transpose(0, 1), 1, G<int64_t>("isel.i0")), "isel.d1_t", 0.0);
  const Tensor<T> g = G<T>("gather.x");
  expect_golden(fd::gather(g, 1, G<int64_t>("gather.i1")), "gather.d1", 0.0);
  expect_golden(fd::gather(g, 0, G<int64_t>("gather.i0")), "gather.d0", 0.0);
  expect_golden(fd::gather(G<T>("gather3.x"), 1, G<int64_t>("gather3.i")), "gather3.d1", 0.0);
  // Transposed input with a transposed index: out = gather(x.t(), 0, i.t()) = gather(x, 1, i).t().
  const Tensor<T> gt = fd::gather(g.transpose(0, 1), 0, G<int64_t>("gather.i1").transpose(0, 1));
  expect_golden(gt.transpose(0, 1), "gather.d1", 0.0);
}

TYPED_TEST(OpsTyped, ScatterTwinsAreTheAdjointsOfIndexing) {
  using T = TypeParam;
  // <gather(x, i), g> == <x, scatter_add(g, i)> for any x, g; likewise for index_select.
  fd::Generator gen(9);
  const Tensor<T> x = Tensor<T>::randn({3, 4}, gen);
  const Tensor<int64_t> idx = G<int64_t>("gather.i1");
  const Tensor<T> gy = Tensor<T>::randn(idx.shape(), gen);
  const double lhs = fd::sum(fd::mul(fd::gather(x, 1, idx), gy)).item();
  const double rhs = fd::sum(fd::mul(x, fd::scatter_add_zeros(x.shape(), 1, idx, gy))).item();
  EXPECT_NEAR(lhs, rhs, 1e2 * tolerance<T>());
  const Tensor<int64_t> i0 = G<int64_t>("isel.i0");  // repeats index 3
  const Tensor<T> xs = Tensor<T>::randn({4, 5}, gen), gs = Tensor<T>::randn({3, 5}, gen);
  const double l2 = fd::sum(fd::mul(fd::index_select(xs, 0, i0), gs)).item();
  const double r2 = fd::sum(fd::mul(xs, fd::index_add_zeros(xs.shape(), 0, i0, gs))).item();
  EXPECT_NEAR(l2, r2, 1e2 * tolerance<T>());
}

// ---------------------------------------------------------------------------------------------
// thread-count independence: bitwise identical for 1 and 2 threads

TEST(OpsThreading, ResultsAreBitwiseIdenticalForOneAndTwoThreads) {
  fd::Generator gen(2718);
  const Tensor<float> big = Tensor<float>::randn({400, 500}, gen);  // 200k elements
  const Tensor<double> bigd = Tensor<double>::randn({300, 700}, gen);
  const Tensor<float> row = Tensor<float>::randn({500}, gen);
  const Tensor<float> A = Tensor<float>::randn({3, 40, 64}, gen);
  const Tensor<float> B = Tensor<float>::randn({64, 1100}, gen);  // N > 256: column chunks
  const Tensor<double> Ad = Tensor<double>::randn({50, 64}, gen), Bd = Tensor<double>::randn({64, 700}, gen);
  auto run = [&](int threads) {
    fd::ThreadCountGuard guard(threads);
#ifdef _OPENMP
    EXPECT_EQ(fd::get_num_threads(), threads);
#endif
    std::vector<Tensor<float>> f;
    std::vector<Tensor<double>> d;
    f.push_back(fd::sum(big));
    f.push_back(fd::mean(big));
    f.push_back(fd::var(big));
    f.push_back(fd::sum(big, {1}));
    f.push_back(fd::sum(big, {0}, true));
    f.push_back(fd::var(big.transpose(0, 1), {1}, false));
    f.push_back(fd::mean(big.transpose(0, 1)));
    d.push_back(fd::sum(bigd));
    d.push_back(fd::var(bigd, {0, 1}, false));
    d.push_back(fd::mean(bigd, {1}));
    f.push_back(fd::matmul(A, B));
    f.push_back(fd::matmul(A.select(0, 1), B));
    d.push_back(fd::matmul(Ad, Bd));
    d.push_back(fd::matmul(Bd.transpose(0, 1), Ad.transpose(0, 1)));
    f.push_back(fd::add(big, row));
    f.push_back(fd::mish(big));
    f.push_back(fd::exp(big.transpose(0, 1)));
    f.push_back(fd::mul(big, big.slice(1, 0, 500, 1)));
    d.push_back(fd::tanh(bigd));
    return std::make_pair(f, d);
  };
  const auto one = run(1);
  const auto two = run(2);
  ASSERT_EQ(one.first.size(), two.first.size());
  for (size_t i = 0; i < one.first.size(); ++i)
    EXPECT_TRUE(bitwise_equal(one.first[i], two.first[i])) << "float result " << i;
  for (size_t i = 0; i < one.second.size(); ++i)
    EXPECT_TRUE(bitwise_equal(one.second[i], two.second[i])) << "double result " << i;
  // The float sum of 200k values (accumulated in double) is close to a plain double sum.
  double ref = 0;
  for (float v : big.to_vector()) ref += v;
  EXPECT_NEAR(one.first[0].item(), ref, 1e-3);
}

// ---------------------------------------------------------------------------------------------
// errors

TEST(OpsErrors, ShapeMismatchesNameTheOpAndShapes) {
  const Tensor<float> a({3, 4}), b({2, 4}), v({5});
  expect_error([&] { fd::add(a, b); }, {"add", "[3, 4]", "[2, 4]", "broadcast"});
  expect_error([&] { fd::mul(a, v); }, {"mul", "[3, 4]", "[5]"});
  expect_error([&] { fd::where(a, a, b); }, {"where", "[3, 4]", "[2, 4]"});
  expect_error([&] { fd::matmul(a, a); }, {"matmul", "[3, 4]", "inner"});
  expect_error(
      [&] {
        fd::matmul(Tensor<float>({2, 3, 4}), Tensor<float>({3, 4, 5}));
      },
      {"matmul", "[2]", "[3]"});
  expect_error([&] { fd::matmul(v, a); }, {"matmul", "[5]", "[3, 4]"});
  expect_error([&] { fd::matmul(Tensor<float>::scalar(1.f), a); }, {"matmul", "[]"});
  expect_error([&] { fd::concat<float>({a, Tensor<float>({3, 5})}, 0); }, {"concat", "[3, 5]", "[3, 4]"});
  expect_error([&] { fd::concat<float>({a, Tensor<float>({3})}, 0); }, {"concat", "[3]", "[3, 4]"});
  expect_error([&] { fd::concat<float>({}, 0); }, {"concat"});
  expect_error([&] { fd::stack<float>({a, b}, 0); }, {"stack", "[2, 4]", "[3, 4]"});
  expect_error(
      [&] {
        fd::index_select(a, 0, Tensor<int64_t>::from_vector({2}, {1, 3}));
      },
      {"index_select", "3", "[3, 4]"});
  expect_error([&] { fd::index_select(a, 1, Tensor<int64_t>::from_vector({1}, {-1})); },
               {"index_select", "-1", "[3, 4]"});
  expect_error([&] { fd::index_select(a, 0, Tensor<int64_t>({1, 1})); }, {"index_select", "[1, 1]"});
  expect_error([&] { fd::gather(a, 1, Tensor<int64_t>::full({3, 2}, 4)); }, {"gather", "4", "[3, 4]"});
  expect_error([&] { fd::gather(a, 1, Tensor<int64_t>({3})); }, {"gather", "[3]", "[3, 4]"});
  expect_error([&] { fd::gather(a, 1, Tensor<int64_t>({4, 2})); }, {"gather", "[4, 2]", "[3, 4]"});
  expect_error([&] { fd::clamp(a, 1.f, 0.f); }, {"clamp", "min (1)", "max (0)"});
  expect_error([&] { fd::sum(a, {2}); }, {"sum", "dimension 2"});
  expect_error([&] { fd::var(a, {-3}); }, {"var", "dimension -3"});
  expect_error([&] { fd::max(Tensor<float>({3, 0}), 1); }, {"max", "[3, 0]"});
  expect_error([&] { fd::min(a, 5); }, {"min", "dimension 5"});
}
