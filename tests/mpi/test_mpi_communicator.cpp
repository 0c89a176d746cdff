// MpiCommunicator under mpirun (any power-of-two rank count): allreduce_sum gives every rank the same
// bits, those of the balanced tree over the ranks formed in one process, for buffers shorter than the
// rank count, of odd lengths and longer than one bucket, and when started in the background; broadcast
// and any agree on every rank; and the grouped reduction of train/gradient_reduction.hpp, split over the
// ranks, equals the single-process sum of all groups bitwise.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <vector>

#include "forediff/core/rng.hpp"
#include "forediff/train/gradient_reduction.hpp"
#include "forediff/train/mpi_communicator.hpp"

using namespace forediff;

namespace {

MpiCommunicator* g_comm = nullptr;

// Values of wildly different magnitudes, so that a different bracketing would change the bits.
std::vector<double> values_of(int64_t source, size_t n) {
  Generator gen(1000 + static_cast<uint64_t>(source));
  std::vector<double> v(n);
  for (double& x : v) x = gen.normal() * std::pow(10.0, static_cast<double>(gen.randint(-8, 9)));
  return v;
}

// The balanced tree over sources [lo, hi) formed in this process, element by element.
double tree_sum(const std::vector<std::vector<double>>& leaves, size_t lo, size_t hi, size_t k) {
  if (hi - lo == 1) return leaves[lo][k];
  const size_t mid = lo + (hi - lo) / 2;
  return tree_sum(leaves, lo, mid, k) + tree_sum(leaves, mid, hi, k);
}

bool same_bits(const std::vector<double>& a, const std::vector<double>& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), a.size() * sizeof(double)) == 0;
}

TEST(MpiCommunicator, AllreduceIsTheFixedTreeOnEveryRank) {
  const int k = g_comm->size();
  for (size_t n : {size_t(1), size_t(3), size_t(k), size_t(1001), size_t(70000)}) {
    std::vector<std::vector<double>> all;
    for (int r = 0; r < k; ++r) all.push_back(values_of(r, n));
    std::vector<double> expected(n);
    for (size_t e = 0; e < n; ++e) expected[e] = tree_sum(all, 0, all.size(), e);
    std::vector<double> mine = all[static_cast<size_t>(g_comm->rank())];
    g_comm->allreduce_sum(mine.data(), mine.size());
    EXPECT_TRUE(same_bits(mine, expected)) << "length " << n << ", rank " << g_comm->rank();
  }
}

TEST(MpiCommunicator, SmallBucketsGiveTheSameBits) {
  MpiCommunicator small(nullptr, nullptr, 7 * sizeof(double));
  std::vector<double> a = values_of(g_comm->rank(), 500), b = a;
  small.allreduce_sum(a.data(), a.size());
  g_comm->allreduce_sum(b.data(), b.size());
  EXPECT_TRUE(same_bits(a, b));
}

// Sums started together (in buckets of seven, more butterflies than their tag slots), moved on by
// progress() and waited for in order, give the fixed tree's bits.
TEST(MpiCommunicator, StartedSumsAreTheFixedTree) {
  MpiCommunicator small(nullptr, nullptr, 7 * sizeof(double));
  const int k = g_comm->size();
  const size_t sums = 100;
  std::vector<std::vector<double>> expected(sums);
  for (size_t i = 0; i < sums; ++i) {
    std::vector<std::vector<double>> all;
    for (int r = 0; r < k; ++r) all.push_back(values_of(r * 1000 + static_cast<int64_t>(i), 1 + i % 40));
    for (size_t e = 0; e < all[0].size(); ++e) expected[i].push_back(tree_sum(all, 0, all.size(), e));
  }
  for (MpiCommunicator* comm : {&small, g_comm}) {
    std::vector<std::vector<double>> mine;
    mine.reserve(sums);  // the buffers stay where their sums were started
    std::vector<Communicator::Request> requests;
    for (size_t i = 0; i < sums; ++i) {
      mine.push_back(values_of(g_comm->rank() * 1000 + static_cast<int64_t>(i), 1 + i % 40));
      requests.push_back(comm->start_allreduce_sum(mine.back().data(), mine.back().size()));
      if (i % 3 == 0) comm->progress();
    }
    for (Communicator::Request r : requests) comm->wait(r);
    for (size_t i = 0; i < sums; ++i) EXPECT_TRUE(same_bits(mine[i], expected[i])) << "sum " << i;
  }
  std::vector<double> empty;
  g_comm->wait(g_comm->start_allreduce_sum(empty.data(), 0));
}

TEST(MpiCommunicator, BroadcastAndAnyAgree) {
  std::vector<uint8_t> bytes;
  if (g_comm->is_root()) bytes = {1, 2, 3, 250};
  g_comm->broadcast(bytes, 0);
  EXPECT_EQ(bytes, (std::vector<uint8_t>{1, 2, 3, 250}));
  EXPECT_FALSE(g_comm->any(false));
  EXPECT_TRUE(g_comm->any(g_comm->rank() == g_comm->size() - 1));
  g_comm->barrier();
}

// Eight groups: one process pushes all eight, each of K ranks its 8 / K, then allreduce_sum.
TEST(MpiCommunicator, GroupedReductionDoesNotDependOnTheRankCount) {
  const int64_t groups = 8;
  const size_t n = 333;
  PairwiseTreeSum alone(n), split(n);
  for (int64_t g = 0; g < groups; ++g) {
    alone.next_leaf() = values_of(100 + g, n);
    alone.push();
  }
  const auto [first, last] = rank_reduction_groups(g_comm->rank(), g_comm->size(), groups);
  for (int64_t g = first; g < last; ++g) {
    split.next_leaf() = values_of(100 + g, n);
    split.push();
  }
  std::vector<double>& sum = split.sum();
  g_comm->allreduce_sum(sum.data(), sum.size());
  EXPECT_TRUE(same_bits(sum, alone.sum()));
}

}  // namespace

int main(int argc, char** argv) {
  MpiCommunicator comm(&argc, &argv);
  g_comm = &comm;
  ::testing::InitGoogleTest(&argc, argv);
  // Only rank 0 prints the results; every rank's failures still fail the run.
  if (!comm.is_root())
    delete ::testing::UnitTest::GetInstance()->listeners().Release(
        ::testing::UnitTest::GetInstance()->listeners().default_result_printer());
  const int failed = RUN_ALL_TESTS();
  return comm.any(failed != 0) ? 1 : 0;
}
