// Tests for Tensor<T> (views share storage, copies copy, alignment, creation, element access, errors)
// and the Generator stream (xoshiro256** seeded by splitmix64), whose expected outputs come from
// tests/reference/gen_ops.py (plain Python integer arithmetic) and are also written out below.
#include <gtest/gtest.h>

#include <cmath>
#include <cstdint>
#include <cstring>
#include <functional>
#include <limits>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#include "forediff/core/heap_retention.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/io/safetensors.hpp"

namespace fd = forediff;
using fd::Shape;
using fd::Tensor;

namespace {

const fd::SafetensorsFile& golden() {
  static const fd::SafetensorsFile f =
      fd::SafetensorsFile::read(std::string(FOREDIFF_GOLDEN_DIR) + "/ops.safetensors");
  return f;
}

// Runs fn, which must throw forediff::Error whose message contains every one of `parts`.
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

bool aligned64(const void* p) { return reinterpret_cast<std::uintptr_t>(p) % 64 == 0; }

template <class T>
Tensor<T> iota(Shape shape) {
  Tensor<T> t(shape);
  for (int64_t i = 0; i < t.numel(); ++i) t.data()[i] = static_cast<T>(i);
  return t;
}

template <class T>
class TensorTyped : public ::testing::Test {};
using FloatTypes = ::testing::Types<float, double>;
TYPED_TEST_SUITE(TensorTyped, FloatTypes);

}  // namespace

// ---------------------------------------------------------------------------------------------
// views share storage

TYPED_TEST(TensorTyped, ReshapeOfContiguousIsAViewOnTheSameStorage) {
  using T = TypeParam;
  Tensor<T> base = iota<T>({2, 3, 4});
  Tensor<T> r = base.reshape({6, -1});
  EXPECT_EQ(r.shape(), (Shape{6, 4}));
  EXPECT_EQ(r.storage(), base.storage());
  r.at({5, 3}) = T(-7);
  EXPECT_EQ(base.at({1, 2, 3}), T(-7));
  Tensor<T> v = base.view({24});
  v.data()[1] = T(42);
  EXPECT_EQ(base.at({0, 0, 1}), T(42));
  Tensor<T> f = base.flatten();
  EXPECT_EQ(f.storage(), base.storage());
}

TYPED_TEST(TensorTyped, NarrowSliceSelectWriteThroughToTheBase) {
  using T = TypeParam;
  Tensor<T> base = iota<T>({4, 6});
  Tensor<T> n = base.narrow(1, 2, 3);
  EXPECT_EQ(n.shape(), (Shape{4, 3}));
  EXPECT_EQ(n.at({1, 0}), T(8));
  n.at({1, 0}) = T(-1);
  EXPECT_EQ(base.at({1, 2}), T(-1));

  Tensor<T> s = base.slice(1, 1, 6, 2);  // columns 1, 3, 5
  EXPECT_EQ(s.shape(), (Shape{4, 3}));
  EXPECT_FALSE(s.is_contiguous());
  EXPECT_EQ(s.at({2, 2}), T(17));
  s.at({2, 2}) = T(-2);
  EXPECT_EQ(base.at({2, 5}), T(-2));
  // Negative bounds count from the end; end is clamped.
  Tensor<T> s2 = base.slice(0, -2, 100);
  EXPECT_EQ(s2.shape(), (Shape{2, 6}));
  EXPECT_EQ(s2.at({0, 0}), T(12));

  Tensor<T> row = base.select(0, -1);
  EXPECT_EQ(row.shape(), (Shape{6}));
  row.at({0}) = T(-3);
  EXPECT_EQ(base.at({3, 0}), T(-3));
  EXPECT_EQ(n.storage(), base.storage());
  EXPECT_EQ(s.storage(), base.storage());
}

TYPED_TEST(TensorTyped, TransposePermuteShareStorage) {
  using T = TypeParam;
  Tensor<T> base = iota<T>({2, 3, 4});
  Tensor<T> t = base.transpose(0, 2);
  EXPECT_EQ(t.shape(), (Shape{4, 3, 2}));
  EXPECT_FALSE(t.is_contiguous());
  EXPECT_EQ(t.at({3, 1, 1}), base.at({1, 1, 3}));
  t.at({3, 1, 1}) = T(100);
  EXPECT_EQ(base.at({1, 1, 3}), T(100));

  Tensor<T> p = base.permute({1, 2, 0});
  EXPECT_EQ(p.shape(), (Shape{3, 4, 2}));
  EXPECT_EQ(p.strides(), (Shape{4, 1, 12}));
  p.at({2, 0, 1}) = T(-5);
  EXPECT_EQ(base.at({1, 2, 0}), T(-5));
  Tensor<T> pn = base.permute({-1, 0, 1});
  EXPECT_EQ(pn.shape(), (Shape{4, 2, 3}));
  EXPECT_EQ(p.storage(), base.storage());
}

TYPED_TEST(TensorTyped, UnsqueezeSqueezeExpandShareStorage) {
  using T = TypeParam;
  Tensor<T> base = iota<T>({3, 4});
  Tensor<T> u = base.unsqueeze(1);
  EXPECT_EQ(u.shape(), (Shape{3, 1, 4}));
  EXPECT_TRUE(u.is_contiguous());
  u.at({2, 0, 3}) = T(9);
  EXPECT_EQ(base.at({2, 3}), T(9));
  Tensor<T> ue = base.unsqueeze(-1);
  EXPECT_EQ(ue.shape(), (Shape{3, 4, 1}));
  Tensor<T> sq = u.squeeze(1);
  EXPECT_EQ(sq.shape(), (Shape{3, 4}));
  EXPECT_EQ(u.squeeze(0).shape(), (Shape{3, 1, 4}));  // size 3: unchanged, as PyTorch
  EXPECT_EQ(u.unsqueeze(0).squeeze().shape(), (Shape{3, 4}));
  sq.at({0, 0}) = T(-8);
  EXPECT_EQ(base.at({0, 0}), T(-8));

  Tensor<T> col = base.narrow(1, 1, 1);  // [3, 1], a view into column 1
  Tensor<T> e = col.expand({2, 3, 5});
  EXPECT_EQ(e.shape(), (Shape{2, 3, 5}));
  EXPECT_EQ(e.strides()[0], 0);
  EXPECT_EQ(e.strides()[2], 0);
  EXPECT_EQ(e.at({1, 2, 4}), base.at({2, 1}));
  base.at({2, 1}) = T(77);
  EXPECT_EQ(e.at({0, 2, 0}), T(77));
  EXPECT_EQ(e.storage(), base.storage());
  EXPECT_EQ(col.expand({-1, 5}).shape(), (Shape{3, 5}));
}

TYPED_TEST(TensorTyped, ContiguousAndCloneCopy) {
  using T = TypeParam;
  Tensor<T> base = iota<T>({3, 4});
  Tensor<T> same = base.contiguous();
  EXPECT_EQ(same.storage(), base.storage());  // already contiguous: no copy
  Tensor<T> t = base.transpose(0, 1);
  Tensor<T> c = t.contiguous();
  EXPECT_NE(c.storage(), base.storage());
  EXPECT_TRUE(c.is_contiguous());
  EXPECT_EQ(c.strides(), (Shape{3, 1}));
  for (int64_t i = 0; i < 4; ++i)
    for (int64_t j = 0; j < 3; ++j) EXPECT_EQ(c.at({i, j}), base.at({j, i}));
  c.at({0, 1}) = T(-1);
  EXPECT_EQ(base.at({1, 0}), T(4));

  Tensor<T> k = base.clone();
  EXPECT_NE(k.storage(), base.storage());
  k.at({0, 0}) = T(55);
  EXPECT_EQ(base.at({0, 0}), T(0));
  // reshape of a non-contiguous view copies (the base is untouched by writes into it).
  Tensor<T> r = t.reshape({12});
  EXPECT_NE(r.storage(), base.storage());
  EXPECT_EQ(r.to_vector(), (std::vector<T>{0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11}));
  r.data()[0] = T(99);
  EXPECT_EQ(base.at({0, 0}), T(0));
  // to_vector of a strided view is in row-major index order.
  EXPECT_EQ(base.slice(1, 0, 4, 3).to_vector(), (std::vector<T>{0, 3, 4, 7, 8, 11}));
}

TYPED_TEST(TensorTyped, CopyFillAndConvert) {
  using T = TypeParam;
  Tensor<T> dst = Tensor<T>::zeros({3, 4});
  dst.copy_(Tensor<T>::from_vector({4}, {1, 2, 3, 4}));  // broadcast source
  EXPECT_EQ(dst.at({2, 3}), T(4));
  Tensor<T> view = dst.transpose(0, 1).narrow(0, 1, 2);  // strided destination: columns 1..2
  view.fill_(T(-1));
  EXPECT_EQ(dst.to_vector(), (std::vector<T>{1, -1, -1, 4, 1, -1, -1, 4, 1, -1, -1, 4}));
  // Strided source into strided destination: view(i, j) = dst(j, 1 + i) = src(i, j) = 2 j + i.
  view.copy_(iota<T>({3, 2}).transpose(0, 1));
  EXPECT_EQ(dst.to_vector(), (std::vector<T>{1, 0, 1, 4, 1, 2, 3, 4, 1, 4, 5, 4}));
  Tensor<int64_t> as_int = Tensor<T>::from_vector({3}, {1.75, -2.5, 3}).template to<int64_t>();
  EXPECT_EQ(as_int.to_vector(), (std::vector<int64_t>{1, -2, 3}));
}

// ---------------------------------------------------------------------------------------------
// alignment and creation

// The tests are built with FOREDIFF_POISON_UNINITIALIZED (tests/CMakeLists.txt), which makes every
// element of Tensor::uninitialized NaN until written: that is what lets the op tests catch an output
// element an op forgot to write. This checks the poison is live, and that the ordinary constructor and
// clone (which starts from an uninitialized buffer) are unaffected.
TEST(Tensor, UninitializedIsPoisonedInTestsAndZeroFillStaysForTheConstructor) {
#ifndef FOREDIFF_POISON_UNINITIALIZED
  FAIL() << "the tests must be built with FOREDIFF_POISON_UNINITIALIZED";
#endif
  const Tensor<float> f = Tensor<float>::uninitialized({3, 5});
  const Tensor<double> d = Tensor<double>::uninitialized({7});
  EXPECT_EQ(f.shape(), (Shape{3, 5}));
  EXPECT_TRUE(f.is_contiguous());
  EXPECT_TRUE(aligned64(f.data()));
  for (float v : f.to_vector()) EXPECT_TRUE(std::isnan(v));
  for (double v : d.to_vector()) EXPECT_TRUE(std::isnan(v));
  EXPECT_EQ(Tensor<float>::uninitialized({0}).numel(), 0);
  for (float v : Tensor<float>({3, 5}).to_vector()) EXPECT_EQ(v, 0.0f);
  const Tensor<float> base = Tensor<float>::arange(0.f, 12.f).reshape({3, 4});
  EXPECT_EQ(base.transpose(0, 1).clone().to_vector(),
            (std::vector<float>{0, 4, 8, 1, 5, 9, 2, 6, 10, 3, 7, 11}));
}

TEST(Tensor, FreshTensorsAre64ByteAligned) {
  fd::Generator gen(3);
  for (int64_t n : {1, 3, 7, 17, 64, 1000, 4097}) {
    EXPECT_TRUE(aligned64(Tensor<float>({n}).data())) << n;
    EXPECT_TRUE(aligned64(Tensor<double>({n, 3}).data())) << n;
    EXPECT_TRUE(aligned64(Tensor<int64_t>({n}).data())) << n;
    EXPECT_TRUE(aligned64(Tensor<float>::ones({n}).data())) << n;
    EXPECT_TRUE(aligned64(Tensor<double>::full({2, n}, 1.5).data())) << n;
    EXPECT_TRUE(aligned64(Tensor<float>::rand({n}, gen).data())) << n;
    EXPECT_TRUE(aligned64(Tensor<double>::randn({n}, gen).data())) << n;
    EXPECT_TRUE(aligned64(Tensor<float>::arange(0.f, static_cast<float>(n)).data())) << n;
    // A copy of an unaligned view is fresh and aligned again.
    Tensor<float> v = Tensor<float>::ones({n + 1}).narrow(0, 1, n);
    EXPECT_TRUE(aligned64(v.clone().data())) << n;
    EXPECT_TRUE(aligned64(Tensor<float>({n, 2}).transpose(0, 1).contiguous().data())) << n;
  }
  EXPECT_TRUE(aligned64(Tensor<double>({0}).storage()->data()));
  EXPECT_TRUE(aligned64(Tensor<double>::scalar(2.0).data()));
}

// core/aligned_buffer.hpp: the one allocator behind tensors and the inference plan.
TEST(AlignedBuffer, AlignsSmallBuffersToCacheLinesAndLargeOnesToHugePages) {
  for (size_t n : {size_t(0), size_t(1), size_t(3), size_t(1000)}) {
    const fd::AlignedBuffer<float> b(n);
    EXPECT_EQ(b.size(), n);
    ASSERT_NE(b.data(), nullptr) << n;  // even for n == 0
    EXPECT_TRUE(aligned64(b.data())) << n;
    EXPECT_EQ(b.alignment(), fd::kBufferAlignment) << n;
  }
  const size_t large = fd::kHugePageBytes / sizeof(double);  // exactly one huge page
  const fd::AlignedBuffer<double> big(large);
  EXPECT_EQ(big.alignment(), fd::kHugePageBytes);
  EXPECT_EQ(reinterpret_cast<std::uintptr_t>(big.data()) % fd::kHugePageBytes, 0u);
  const fd::AlignedBuffer<double> just_below(large - 1);
  EXPECT_EQ(just_below.alignment(), fd::kBufferAlignment);
  // Standard pages on request, as tensors have them.
  const fd::AlignedBuffer<double> standard(large, fd::PageSize::kStandard);
  EXPECT_EQ(standard.alignment(), fd::kBufferAlignment);
  EXPECT_TRUE(aligned64(standard.data()));
  EXPECT_TRUE(aligned64(Tensor<double>({static_cast<int64_t>(large)}).data()));
  const fd::AlignedBuffer<float> empty;
  EXPECT_EQ(empty.data(), nullptr);
  EXPECT_EQ(empty.size(), 0u);
}

// core/heap_retention.hpp: after the call a large tensor's storage comes from the heap, not from a
// mapping of its own. What the header states about the bound is measured too: in a loop that frees and
// allocates the same huge-page-aligned block, the heap grows by at most one block (plus its alignment)
// per round (glibc 2.36 grows it by about one block every round: docs/training.md, "Speed").
TEST(HeapRetention, LargeStorageComesFromTheHeapWhichGrowsByAtMostABlockPerRound) {
#if !defined(__GLIBC__)
  GTEST_SKIP() << "not glibc: retain_freed_heap_memory changes nothing";
#else
  // False where glibc's malloc is not the one in use (a sanitizer's replaces it) or refuses.
  if (!fd::retain_freed_heap_memory()) GTEST_SKIP() << "malloc is not glibc's: mallopt refused";
  const int64_t n = int64_t(40) << 18;  // 40 MiB of floats: above glibc's largest mmap threshold
  const size_t block = size_t(n) * sizeof(float), slack = fd::kHugePageBytes + (size_t(1) << 20);
  const size_t mapped_blocks = mallinfo2().hblks;
  std::vector<size_t> heap_after_round;
  heap_after_round.reserve(5);  // no allocation inside the loop but the tensors'
  for (int round = 0; round < 5; ++round) {
    const Tensor<float> step_activation = Tensor<float>::uninitialized({n});
    EXPECT_EQ(mallinfo2().hblks, mapped_blocks) << "round " << round << ": a mapping of its own";
    heap_after_round.push_back(mallinfo2().arena);
  }
  for (size_t round = 1; round < heap_after_round.size(); ++round)
    EXPECT_LE(heap_after_round[round] - heap_after_round[round - 1], block + slack) << "round " << round;
#endif
}

TEST(AlignedBuffer, ZeroFillsUnlessAskedNotToAndThenPoisonsInTests) {
#ifndef FOREDIFF_POISON_UNINITIALIZED
  FAIL() << "the tests must be built with FOREDIFF_POISON_UNINITIALIZED";
#endif
  for (size_t n : {size_t(5), fd::kHugePageBytes / sizeof(float) + 3}) {
    const fd::AlignedBuffer<float> zeros(n);
    const fd::AlignedBuffer<float> unset(n, fd::Uninitialized{});
    const fd::AlignedBuffer<float> unset_standard(n, fd::Uninitialized{}, fd::PageSize::kStandard);
    const fd::AlignedBuffer<int64_t> unset_ints(n, fd::Uninitialized{});
    for (size_t i : {size_t(0), n / 2, n - 1}) {
      EXPECT_EQ(zeros.data()[i], 0.0f) << n;
      EXPECT_TRUE(std::isnan(unset.data()[i])) << n;
      EXPECT_TRUE(std::isnan(unset_standard.data()[i])) << n;
      EXPECT_EQ(unset_ints.data()[i], -1) << n;  // every byte 0xFF
    }
  }
}

TEST(AlignedBuffer, MovesOwnershipAndRefusesImpossibleSizes) {
  fd::AlignedBuffer<int32_t> a(10);
  a.data()[3] = 7;
  const int32_t* p = a.data();
  fd::AlignedBuffer<int32_t> b(std::move(a));
  EXPECT_EQ(b.data(), p);
  EXPECT_EQ(b.size(), 10u);
  EXPECT_EQ(b.data()[3], 7);
  EXPECT_EQ(a.data(), nullptr);  // NOLINT(bugprone-use-after-move): the moved-from state is the contract
  EXPECT_EQ(a.size(), 0u);
  fd::AlignedBuffer<int32_t> c(2);
  c = std::move(b);
  EXPECT_EQ(c.data(), p);
  EXPECT_EQ(c.size(), 10u);
  static_assert(!std::is_copy_constructible_v<fd::AlignedBuffer<float>>);
  static_assert(!std::is_copy_assignable_v<fd::AlignedBuffer<float>>);
  EXPECT_THROW(fd::AlignedBuffer<double>(std::numeric_limits<size_t>::max() / 4), fd::Error);
  EXPECT_THROW(fd::AlignedBuffer<double>(std::numeric_limits<size_t>::max() / 16), fd::Error);
}

TYPED_TEST(TensorTyped, Creation) {
  using T = TypeParam;
  Tensor<T> z = Tensor<T>::zeros({2, 3});
  EXPECT_EQ(z.shape(), (Shape{2, 3}));
  EXPECT_EQ(z.to_vector(), std::vector<T>(6, T(0)));
  EXPECT_EQ(Tensor<T>({4}).to_vector(), std::vector<T>(4, T(0)));
  EXPECT_EQ(Tensor<T>::ones({3}).to_vector(), std::vector<T>(3, T(1)));
  EXPECT_EQ(Tensor<T>::full({2, 2}, T(2.5)).to_vector(), std::vector<T>(4, T(2.5)));
  Tensor<T> s = Tensor<T>::scalar(T(3));
  EXPECT_EQ(s.dim(), 0);
  EXPECT_EQ(s.numel(), 1);
  EXPECT_EQ(s.item(), T(3));
  EXPECT_EQ(Tensor<T>::arange(T(0), T(5)).to_vector(), (std::vector<T>{0, 1, 2, 3, 4}));
  EXPECT_EQ(Tensor<T>::arange(T(1), T(2), T(0.25)).to_vector(), (std::vector<T>{1, 1.25, 1.5, 1.75}));
  EXPECT_EQ(Tensor<T>::arange(T(5), T(1), T(-2)).to_vector(), (std::vector<T>{5, 3}));
  EXPECT_EQ(Tensor<T>::arange(T(3), T(3)).numel(), 0);
  EXPECT_EQ(Tensor<T>::arange(T(0), T(1), T(0.3)).numel(), 4);  // torch.arange(0, 1, 0.3) has 4
  Tensor<T> fv = Tensor<T>::from_vector({2, 2}, {1, 2, 3, 4});
  EXPECT_EQ(fv.at({1, 0}), T(3));
  EXPECT_EQ(fv.at({-1, -1}), T(4));
  const T raw[3] = {7, 8, 9};
  EXPECT_EQ(Tensor<T>::from_data({3}, raw).to_vector(), (std::vector<T>{7, 8, 9}));
  EXPECT_FALSE(Tensor<T>().defined());
  EXPECT_TRUE(z.defined());
}

TEST(Tensor, ShapeErrorsNameTheOpAndShapes) {
  Tensor<float> a = iota<float>({2, 3});
  expect_error([&] { a.reshape({4}); }, {"reshape", "[2, 3]", "[4]"});
  expect_error([&] { a.reshape({-1, 4}); }, {"reshape", "[2, 3]"});
  expect_error([&] { a.reshape({-1, -1}); }, {"reshape", "-1"});
  expect_error([&] { a.transpose(0, 1).view({6}); }, {"view", "[3, 2]", "not contiguous"});
  expect_error([&] { a.narrow(1, 2, 2); }, {"narrow", "[2, 3]", "size 3"});
  expect_error([&] { a.narrow(2, 0, 1); }, {"narrow", "dimension 2"});
  expect_error([&] { a.expand({2, 4}); }, {"expand", "[2, 3]", "[2, 4]"});
  expect_error([&] { a.expand({3}); }, {"expand", "[2, 3]", "[3]"});
  expect_error([&] { a.permute({0, 0}); }, {"permute", "repeated", "[2, 3]"});
  expect_error([&] { a.permute({0}); }, {"permute", "[2, 3]"});
  expect_error([&] { a.item(); }, {"item", "[2, 3]", "6 elements"});
  expect_error([&] { a.at({2, 0}); }, {"at", "index 2", "size 2"});
  expect_error([&] { a.at({0}); }, {"at", "[2, 3]"});
  expect_error([&] { a.select(0, 5); }, {"select", "index 5"});
  expect_error([&] { a.slice(0, 0, 2, 0); }, {"slice", "step"});
  expect_error([&] { Tensor<float>::from_vector({2, 2}, {1, 2, 3}); }, {"from_vector", "[2, 2]", "4"});
  expect_error([&] { Tensor<float>::arange(0.f, 1.f, 0.f); }, {"arange", "step"});
  expect_error([&] { Tensor<float>({-1, 2}); }, {"[-1, 2]", "negative"});
  expect_error([&] { Tensor<float>().data(); }, {"data", "undefined"});
}

// ---------------------------------------------------------------------------------------------
// RNG: xoshiro256** seeded by splitmix64

namespace {
// First outputs, from gen_ops.py's integer transcription of the reference C code
// (prng.di.unimi.it/splitmix64.c and xoshiro256starstar.c).
// seed 0: splitmix64 words e220a8397b1dcdaf 6e789e6aa1b965f4 06c45d188009454f f88bb8a8724c81ec
//         (the first is splitmix64's published first output for seed 0).
constexpr uint64_t kSeed0[4] = {0x99ec5f36cb75f2b4ULL, 0xbf6e1f784956452aULL, 0x1a5f849d4933e6e0ULL,
                                0x6aa594f1262d2d2cULL};
constexpr uint64_t kSeed42[4] = {0x15780b2e0c2ec716ULL, 0x6104d9866d113a7eULL, 0xae17533239e499a1ULL,
                                 0xecb8ad4703b360a1ULL};

std::vector<uint64_t> golden_u64(const std::string& name) {
  const Tensor<int64_t> t = golden().get<int64_t>(name);
  std::vector<uint64_t> out;
  for (int64_t v : t.to_vector()) out.push_back(static_cast<uint64_t>(v));
  return out;
}
}  // namespace

TEST(Generator, HardCodedFirstOutputs) {
  fd::Generator g0(0);
  EXPECT_EQ(g0.state().s[0], 0xe220a8397b1dcdafULL);
  EXPECT_EQ(g0.state().s[3], 0xf88bb8a8724c81ecULL);
  for (uint64_t want : kSeed0) EXPECT_EQ(g0.next_u64(), want);
  fd::Generator g42(42);
  for (uint64_t want : kSeed42) EXPECT_EQ(g42.next_u64(), want);
  // uniform_double of seed 42: (0x15780b2e0c2ec716 >> 11) * 2^-53
  EXPECT_EQ(fd::Generator(42).uniform_double(), static_cast<double>(0x15780b2e0c2ec716ULL >> 11) * 0x1.0p-53);
  EXPECT_DOUBLE_EQ(fd::Generator(42).uniform_double(), 0.08386297105988216);
}

TEST(Generator, MatchesIndependentTranscriptionForSeveralSeeds) {
  for (uint64_t seed : {0ULL, 42ULL, 123456789ULL}) {
    const std::string p = "rng.s" + std::to_string(seed);
    fd::Generator g(seed);
    const auto state = golden_u64(p + ".state");
    ASSERT_EQ(state.size(), 4u);
    for (int i = 0; i < 4; ++i) EXPECT_EQ(g.state().s[i], state[i]) << "seed " << seed << " word " << i;
    for (uint64_t want : golden_u64(p + ".u64")) EXPECT_EQ(g.next_u64(), want) << "seed " << seed;
  }
  fd::Generator gd(42), gf(42), gi(42), gn(7);
  for (double want : golden().get<double>("rng.s42.uniform_double").to_vector())
    EXPECT_EQ(gd.uniform_double(), want);
  for (float want : golden().get<float>("rng.s42.uniform_float").to_vector())
    EXPECT_EQ(gf.uniform_float(), want);
  for (int64_t want : golden().get<int64_t>("rng.s42.randint_m3_7").to_vector())
    EXPECT_EQ(gi.randint(-3, 7), want);
  // Box-Muller through libm: allow a few ulps.
  for (double want : golden().get<double>("rng.s7.normal").to_vector()) EXPECT_NEAR(gn.normal(), want, 1e-14);
}

TEST(Generator, TensorCreationDrawsTheStreamInOrder) {
  const auto ud = golden().get<double>("rng.s42.uniform_double").to_vector();
  const auto uf = golden().get<float>("rng.s42.uniform_float").to_vector();
  fd::Generator g(42);
  Tensor<double> d = Tensor<double>::rand({2, 3}, g, -1.0, 3.0);
  for (int i = 0; i < 6; ++i) EXPECT_DOUBLE_EQ(d.data()[i], -1.0 + 4.0 * ud[i]);
  fd::Generator h(42);
  Tensor<float> f = Tensor<float>::rand({6}, h);
  for (int i = 0; i < 6; ++i) EXPECT_EQ(f.data()[i], uf[i]);
  fd::Generator n(7);
  const auto nd = golden().get<double>("rng.s7.normal").to_vector();
  Tensor<double> r = Tensor<double>::randn({7}, n, 1.0, 2.0);
  for (int i = 0; i < 7; ++i) EXPECT_NEAR(r.data()[i], 1.0 + 2.0 * nd[i], 1e-13);
  fd::Generator k(42);
  Tensor<int64_t> ri = Tensor<int64_t>::randint(-3, 7, {4, 8}, k);
  EXPECT_EQ(ri.to_vector(), golden().get<int64_t>("rng.s42.randint_m3_7").to_vector());
}

TEST(Generator, SameSeedSameStreamAndStateResumes) {
  fd::Generator a(2024), b(2024), c(2025);
  std::vector<uint64_t> sa, sb, sc;
  for (int i = 0; i < 100; ++i) {
    sa.push_back(a.next_u64());
    sb.push_back(b.next_u64());
    sc.push_back(c.next_u64());
  }
  EXPECT_EQ(sa, sb);
  EXPECT_NE(sa, sc);

  // Resume in the middle of a Box-Muller pair: the spare normal is part of the state.
  fd::Generator g(11);
  g.normal();
  const fd::Generator::State saved = g.state();
  ASSERT_TRUE(saved.has_spare_normal);
  std::vector<double> first;
  for (int i = 0; i < 5; ++i) first.push_back(g.normal());
  const uint64_t next_bits = g.next_u64();
  fd::Generator other(999);
  other.set_state(saved);
  for (int i = 0; i < 5; ++i) EXPECT_EQ(other.normal(), first[i]) << i;
  EXPECT_EQ(other.next_u64(), next_bits);

  // manual_seed restarts the stream and drops a pending spare.
  fd::Generator m(5);
  m.normal();
  m.manual_seed(42);
  EXPECT_FALSE(m.state().has_spare_normal);
  EXPECT_EQ(m.next_u64(), kSeed42[0]);
}

TEST(Generator, RandintRangeAndUnbiased) {
  fd::Generator g(77);
  // Range 6 does not divide 2^64, so rejection sampling is needed for exact uniformity.
  constexpr int kBuckets = 6, kN = 120000;
  std::vector<int> count(kBuckets, 0);
  for (int i = 0; i < kN; ++i) {
    const int64_t v = g.randint(-2, 4);
    ASSERT_GE(v, -2);
    ASSERT_LT(v, 4);
    ++count[v + 2];
  }
  double chi2 = 0;
  for (int c : count) chi2 += (c - kN / kBuckets) * double(c - kN / kBuckets) / (kN / kBuckets);
  EXPECT_LT(chi2, 20.5) << "chi-square with 5 degrees of freedom (p = 0.001 at 20.5)";

  // high - low = 3 * 2^62: an unbiased draw lies in the lowest 2^62 values with probability 1/3; a
  // plain modulo without rejection would fold the top quarter of 2^64 there and give 1/2.
  const int64_t low = std::numeric_limits<int64_t>::min();
  const int64_t high = int64_t(1) << 62;
  int below = 0;
  constexpr int kM = 30000;
  for (int i = 0; i < kM; ++i) {
    const int64_t v = g.randint(low, high);
    ASSERT_LT(v, high);
    if (static_cast<uint64_t>(v) - static_cast<uint64_t>(low) < (1ULL << 62)) ++below;
  }
  EXPECT_NEAR(below / double(kM), 1.0 / 3.0, 0.015);
  // A one-value range always gives that value.
  for (int i = 0; i < 10; ++i) EXPECT_EQ(g.randint(5, 6), 5);
  EXPECT_THROW(g.randint(3, 3), fd::Error);
}

TEST(Generator, NormalAndUniformMoments) {
  fd::Generator g(31337);
  constexpr int kN = 400000;
  double s = 0, s2 = 0, s3 = 0, us = 0;
  for (int i = 0; i < kN; ++i) {
    const double x = g.normal();
    s += x;
    s2 += x * x;
    s3 += x * x * x;
  }
  for (int i = 0; i < kN; ++i) {
    const double u = g.uniform_double();
    ASSERT_GE(u, 0.0);
    ASSERT_LT(u, 1.0);
    us += u;
  }
  const double mean = s / kN, var = s2 / kN - mean * mean;
  EXPECT_NEAR(mean, 0.0, 0.01);  // standard error 0.0016
  EXPECT_NEAR(var, 1.0, 0.015);  // standard error 0.0022
  EXPECT_NEAR(s3 / kN, 0.0, 0.03);
  EXPECT_NEAR(us / kN, 0.5, 0.003);
  fd::Generator h(8);
  Tensor<float> t = Tensor<float>::randn({200000}, h, 3.f, 0.5f);
  double ts = 0, ts2 = 0;
  for (float v : t.to_vector()) {
    ts += v;
    ts2 += double(v) * v;
  }
  const double tm = ts / t.numel();
  EXPECT_NEAR(tm, 3.0, 0.01);
  EXPECT_NEAR(ts2 / t.numel() - tm * tm, 0.25, 0.01);
}
