// The communicator on MPI (train/communicator.hpp): link the forediff::mpi target, which carries MPI.
// allreduce_sum is forediff's own butterfly (recursive halving, then recursive doubling) rather than
// MPI_Allreduce, whose bracketing the MPI standard leaves to the implementation: at distance 1, 2, 4, ...
// each pair of ranks swaps halves of its current segment and adds, so every element is summed as the
// balanced tree over the ranks in rank order, and each rank moves 2 (size - 1) / size of the buffer, as
// a ring allreduce does. The buffer goes in buckets, each its own butterfly on nonblocking messages
// that moves a stage on whenever its messages have arrived: start_allreduce_sum returns at once, and
// progress() / wait() move the started sums on (MPI_Iallreduce is not used: its bracketing is the
// implementation's too). The bracketing, and so the bits, are the same however the stages interleave
// with other work; the scratch space is half of what is in flight.
#pragma once

#include <mpi.h>

#include <algorithm>
#include <climits>
#include <cstdint>
#include <cstdlib>
#include <list>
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

  void allreduce_sum(double* data, size_t count) override { wait(start_allreduce_sum(data, count)); }

  Request start_allreduce_sum(double* data, size_t count) override {
    const Request request = next_request_++;
    for (size_t at = 0; at < count; at += bucket_) {
      // A butterfly's messages are told apart by its serial's tag slot: one whose slot comes round again
      // is finished first.
      if (!in_flight_.empty() && next_serial_ - in_flight_.front().serial >= kTagSlots) {
        advance(in_flight_.front(), true);
        retire(in_flight_.begin());
      }
      Butterfly& b = in_flight_.emplace_back();
      b.request = request;
      b.serial = next_serial_++;
      b.data = data + at;
      b.whole = {0, std::min(bucket_, count - at)};
      b.scratch = take_scratch(b.whole.hi);
      advance(b, false);
    }
    return request;
  }

  void progress() override {
    for (auto it = in_flight_.begin(); it != in_flight_.end();) it = advance(*it, false) ? retire(it) : ++it;
  }

  void wait(Request request) override {
    for (auto it = in_flight_.begin(); it != in_flight_.end();) {
      if (it->request != request) {
        ++it;
        continue;
      }
      advance(*it, true);
      it = retire(it);
    }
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

  // Tags: kTagSlots butterflies in flight at most, each of at most kStages stages (2 log2 size).
  static constexpr uint64_t kTagSlots = 256;
  static constexpr int kStages = 64;

  struct Segment {
    size_t lo, hi;
  };

  // One bucket's butterfly on data[0, n) (n at most one bucket, so every message fits an int count), a
  // stage at a time: stages [0, levels) halve (partner at distance 1, 2, 4, ...), stages
  // [levels, 2 levels) double back (distance size / 2, ..., 1).
  struct Butterfly {
    Request request = 0;
    uint64_t serial = 0;
    double* data = nullptr;
    Segment whole{0, 0}, seg{0, 0}, keep{0, 0};
    std::vector<Segment> held;  // the segment before each halving, to gather back in reverse
    int stage = 0;
    bool posted = false;
    MPI_Request requests[2] = {MPI_REQUEST_NULL, MPI_REQUEST_NULL};
    std::vector<double> scratch;
  };

  int levels() const {
    int l = 0;
    while ((1 << l) < size_) ++l;
    return l;
  }

  void post(Butterfly& b) {
    const int tag = static_cast<int>((b.serial % kTagSlots) * kStages) + b.stage;
    if (b.stage == 0) b.seg = b.whole;
    if (b.stage < levels()) {
      const int d = 1 << b.stage, partner = rank_ ^ d;
      const size_t mid = b.seg.lo + (b.seg.hi - b.seg.lo) / 2;
      const bool lower = (rank_ & d) == 0;
      b.keep = lower ? Segment{b.seg.lo, mid} : Segment{mid, b.seg.hi};
      const Segment give = lower ? Segment{mid, b.seg.hi} : Segment{b.seg.lo, mid};
      MPI_Irecv(b.scratch.data(), count_of(b.keep), MPI_DOUBLE, partner, tag, MPI_COMM_WORLD, &b.requests[0]);
      MPI_Isend(b.data + give.lo, count_of(give), MPI_DOUBLE, partner, tag, MPI_COMM_WORLD, &b.requests[1]);
    } else {
      const int partner = rank_ ^ (size_ >> (b.stage - levels() + 1));
      const Segment whole = b.held.back();
      const Segment other = b.seg.lo == whole.lo ? Segment{b.seg.hi, whole.hi} : Segment{whole.lo, b.seg.lo};
      MPI_Irecv(b.data + other.lo, count_of(other), MPI_DOUBLE, partner, tag, MPI_COMM_WORLD, &b.requests[0]);
      MPI_Isend(b.data + b.seg.lo, count_of(b.seg), MPI_DOUBLE, partner, tag, MPI_COMM_WORLD, &b.requests[1]);
    }
    b.posted = true;
  }

  void finish_stage(Butterfly& b) {
    if (b.stage < levels()) {
      // IEEE addition is commutative, so both partners form the same sum of the two subtrees.
      double* mine = b.data + b.keep.lo;
      const double* theirs = b.scratch.data();
      for (size_t k = 0; k < b.keep.hi - b.keep.lo; ++k) mine[k] = mine[k] + theirs[k];
      b.held.push_back(b.seg);
      b.seg = b.keep;
    } else {
      b.seg = b.held.back();
      b.held.pop_back();
    }
    ++b.stage;
    b.posted = false;
  }

  // Runs b's stages as far as its messages allow (with `block`, to the end); whether it is done.
  bool advance(Butterfly& b, bool block) {
    while (true) {
      if (!b.posted) {
        if (b.stage == 2 * levels()) return true;
        post(b);
      }
      if (block) {
        MPI_Waitall(2, b.requests, MPI_STATUSES_IGNORE);
      } else {
        int done = 0;
        MPI_Testall(2, b.requests, &done, MPI_STATUSES_IGNORE);
        if (!done) return false;
      }
      finish_stage(b);
    }
  }

  std::list<Butterfly>::iterator retire(std::list<Butterfly>::iterator it) {
    spare_scratch_.push_back(std::move(it->scratch));
    return in_flight_.erase(it);
  }

  // Room for the larger half of a butterfly of n.
  std::vector<double> take_scratch(size_t n) {
    std::vector<double> s;
    if (!spare_scratch_.empty()) {
      s = std::move(spare_scratch_.back());
      spare_scratch_.pop_back();
    }
    s.resize(n / 2 + 1);
    return s;
  }

  static int count_of(const Segment& s) { return static_cast<int>(s.hi - s.lo); }

  int rank_ = 0, size_ = 1;
  bool owns_mpi_ = false;
  size_t bucket_;
  Request next_request_ = 0;
  uint64_t next_serial_ = 0;
  std::list<Butterfly> in_flight_;  // in the order started
  std::vector<std::vector<double>> spare_scratch_;
};

}  // namespace forediff
