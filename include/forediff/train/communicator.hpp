// The communicator data-parallel training runs on: the ranks of a job (rank, size), broadcast of bytes
// from one rank, the sum of one contiguous buffer of doubles over the ranks (at once, or started and
// waited for so that it runs beside other work), a logical OR, a barrier.
// The library holds the interface and the single-process implementation; the MPI one is its own header
// (train/mpi_communicator.hpp), so that only a program that includes it links MPI.
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

#include "forediff/core/error.hpp"

namespace forediff {

class Communicator {
 public:
  virtual ~Communicator() = default;

  virtual int rank() const = 0;
  virtual int size() const = 0;
  bool is_root() const { return rank() == 0; }

  // Replaces `bytes` on every rank by root's (its length too).
  virtual void broadcast(std::vector<uint8_t>& bytes, int root) = 0;
  // Replaces data[0, count) on every rank by the element-wise sum over the ranks, bracketed as a balanced
  // binary tree over the ranks in rank order (ranks 2i and 2i + 1 first, then pairs of those, ...), so
  // the result is bitwise the same on every rank and is the same tree's sum however the ranks' buffers
  // were formed. size() is a power of two.
  virtual void allreduce_sum(double* data, size_t count) = 0;

  // allreduce_sum in the background: starts the same sum (the same bits) and returns its request, to be
  // passed to wait(); data[0, count) must be left alone until then. Every rank starts the same sums in
  // the same order. progress() lets started sums advance (call it now and then while working: the
  // transfers move only inside the communicator's calls). The default completes the sum at once.
  using Request = uint64_t;
  virtual Request start_allreduce_sum(double* data, size_t count) {
    allreduce_sum(data, count);
    return 0;
  }
  virtual void progress() {}
  // Returns once the sum of `request` is in its buffer.
  virtual void wait(Request) {}
  // Whether `flag` is set on any rank (every rank gets the same answer).
  virtual bool any(bool flag) = 0;
  virtual void barrier() = 0;
};

// One process: rank 0 of 1; every collective returns its input.
class SingleProcessCommunicator final : public Communicator {
 public:
  int rank() const override { return 0; }
  int size() const override { return 1; }
  void broadcast(std::vector<uint8_t>&, int root) override {
    FOREDIFF_CHECK(root == 0, "SingleProcessCommunicator::broadcast: root ", root, " of 1 rank");
  }
  void allreduce_sum(double*, size_t) override {}
  bool any(bool flag) override { return flag; }
  void barrier() override {}
};

inline bool is_power_of_two(int64_t n) { return n > 0 && (n & (n - 1)) == 0; }

}  // namespace forediff
