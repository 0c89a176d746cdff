// The communicator on MPI (train/communicator.hpp): link the forediff::mpi target, which carries MPI.
// allreduce_sum is forediff's own butterfly (recursive halving, then recursive doubling) rather than
// MPI_Allreduce, whose bracketing the MPI standard leaves to the implementation: at distance 1, 2, 4, ...
// each pair of ranks swaps halves of its current segment and adds, so every element is summed as the
// balanced tree over the ranks in rank order, and each rank moves 2 (size - 1) / size of the buffer, as
// a ring allreduce does. The buffer goes in buckets, so the scratch space stays one bucket.
#pragma once

#include <mpi.h>

#include <algorithm>
#include <climits>
#include <cstdint>
#include <cstdlib>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/train/communicator.hpp"

namespace forediff {

// Whether this process was started by an MPI launcher (mpirun / mpiexec of Open MPI or MPICH, or
// SLURM's srun with PMI or PMIx), so that a program can run as one rank of a job or on its own.
inline bool launched_by_mpi() {
  for (const char* name : {"OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_RANK"})
    if (std::getenv(name)) return true;
  return false;
}

class MpiCommunicator final : public Communicator {
 public:
  // Initialises MPI unless the program already has, and then finalises it when destroyed. OpenMP's
  // threads never call MPI, so the main thread's level (MPI_THREAD_FUNNELED) is all it asks for.
  // `bucket_bytes`: the size of one bucket of allreduce_sum.
  explicit MpiCommunicator(int* argc = nullptr, char*** argv = nullptr,
                           size_t bucket_bytes = size_t(64) << 20)
      : bucket_(std::max<size_t>(2, bucket_bytes / sizeof(double))) {
    int initialized = 0;
    MPI_Initialized(&initialized);
    if (!initialized) {
      int provided = 0;
      MPI_Init_thread(argc, argv, MPI_THREAD_FUNNELED, &provided);
      owns_mpi_ = true;
    }
    MPI_Comm_rank(MPI_COMM_WORLD, &rank_);
    MPI_Comm_size(MPI_COMM_WORLD, &size_);
    if (!is_power_of_two(size_)) {
      if (owns_mpi_) MPI_Finalize();  // every rank refuses alike
      fail("MpiCommunicator: ", size_,
           " processes; the deterministic reduction needs a power of two (1, 2, 4, 8, ...)");
    }
    scratch_.resize(bucket_ / 2 + 1);
  }
  ~MpiCommunicator() override {
    if (owns_mpi_) MPI_Finalize();
  }
  MpiCommunicator(const MpiCommunicator&) = delete;
  MpiCommunicator& operator=(const MpiCommunicator&) = delete;

  int rank() const override { return rank_; }
  int size() const override { return size_; }

  void broadcast(std::vector<uint8_t>& bytes, int root) override {
    FOREDIFF_CHECK(root >= 0 && root < size_, "MpiCommunicator::broadcast: root ", root, " of ", size_,
                   " ranks");
    uint64_t n = bytes.size();
    MPI_Bcast(&n, 1, MPI_UINT64_T, root, MPI_COMM_WORLD);
    bytes.resize(n);
    for (uint64_t at = 0; at < n; at += kMaxMessage) {
      const int part = static_cast<int>(std::min<uint64_t>(kMaxMessage, n - at));
      MPI_Bcast(bytes.data() + at, part, MPI_BYTE, root, MPI_COMM_WORLD);
    }
  }

  void allreduce_sum(double* data, size_t count) override {
    for (size_t at = 0; at < count; at += bucket_) reduce_bucket(data + at, std::min(bucket_, count - at));
  }

  bool any(bool flag) override {
    int in = flag ? 1 : 0, out = 0;
    MPI_Allreduce(&in, &out, 1, MPI_INT, MPI_LOR, MPI_COMM_WORLD);
    return out != 0;
  }

  void barrier() override { MPI_Barrier(MPI_COMM_WORLD); }

  // Ends every rank of the job with `code` (a rank that failed while the others wait in a collective).
  [[noreturn]] void abort(int code) {
    MPI_Abort(MPI_COMM_WORLD, code);
    std::abort();
  }

 private:
  static constexpr uint64_t kMaxMessage = uint64_t(1) << 30;

  struct Segment {
    size_t lo, hi;
  };

  // The butterfly on data[0, n): n is at most one bucket, so every message fits an int count.
  void reduce_bucket(double* data, size_t n) {
    std::vector<Segment> held;  // the segment before each halving, to gather back in reverse
    Segment seg{0, n};
    for (int d = 1; d < size_; d <<= 1) {
      const int partner = rank_ ^ d;
      const size_t mid = seg.lo + (seg.hi - seg.lo) / 2;
      const bool lower = (rank_ & d) == 0;
      const Segment keep = lower ? Segment{seg.lo, mid} : Segment{mid, seg.hi};
      const Segment give = lower ? Segment{mid, seg.hi} : Segment{seg.lo, mid};
      MPI_Sendrecv(data + give.lo, count_of(give), MPI_DOUBLE, partner, 0, scratch_.data(), count_of(keep),
                   MPI_DOUBLE, partner, 0, MPI_COMM_WORLD, MPI_STATUS_IGNORE);
      // IEEE addition is commutative, so both partners form the same sum of the two subtrees.
      double* mine = data + keep.lo;
      const double* theirs = scratch_.data();
      for (size_t k = 0; k < keep.hi - keep.lo; ++k) mine[k] = mine[k] + theirs[k];
      held.push_back(seg);
      seg = keep;
    }
    for (int d = size_ >> 1; d >= 1; d >>= 1) {
      const int partner = rank_ ^ d;
      const Segment whole = held.back();
      held.pop_back();
      const Segment other = seg.lo == whole.lo ? Segment{seg.hi, whole.hi} : Segment{whole.lo, seg.lo};
      MPI_Sendrecv(data + seg.lo, count_of(seg), MPI_DOUBLE, partner, 1, data + other.lo, count_of(other),
                   MPI_DOUBLE, partner, 1, MPI_COMM_WORLD, MPI_STATUS_IGNORE);
      seg = whole;
    }
  }

  static int count_of(const Segment& s) { return static_cast<int>(s.hi - s.lo); }

  int rank_ = 0, size_ = 1;
  bool owns_mpi_ = false;
  size_t bucket_;
  std::vector<double> scratch_;
};

}  // namespace forediff
