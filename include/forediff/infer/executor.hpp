// How a lowered plan runs: a Program is a list of phases, a phase is work whose pieces are independent
// of each other (GEMMs split by rows, GroupNorm jobs, loops split by rows), and the executor runs one
// thread team per call with a barrier after every phase. Each thread's share of a phase depends only on
// its index and the team size, and every sum is taken in a fixed order, so results do not depend on the
// number of threads.
#pragma once

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <functional>
#include <vector>

#include "forediff/core/threading.hpp"
#include "forediff/infer/arena.hpp"
#include "forediff/infer/avx512_panels.hpp"
#include "forediff/infer/kernels.hpp"

namespace forediff {
namespace infer {

// count independent pieces of elementwise work; run(first, last, step) does pieces [first, last) at
// sampling step `step`. A loop with count 1 is serial (one thread runs it, the others wait).
struct RowLoop {
  int64_t count = 0;
  std::function<void(int64_t first, int64_t last, int step)> run;
};

struct Phase {
  std::vector<GemmTask> gemms;
  std::vector<GroupNormJob> norms;
  std::vector<RowLoop> loops;

  bool empty() const { return gemms.empty() && norms.empty() && loops.empty(); }
  // Adds another phase's work (which must not depend on this phase's).
  void absorb(Phase&& other) {
    for (GemmTask& g : other.gemms) gemms.push_back(std::move(g));
    for (GroupNormJob& j : other.norms) norms.push_back(j);
    for (RowLoop& l : other.loops) loops.push_back(std::move(l));
  }
};

// Phase lists a and b that do not depend on each other, run side by side: phase i of the result holds
// phase i of both (fewer barriers than running one list after the other).
inline std::vector<Phase> side_by_side(std::vector<Phase> a, std::vector<Phase> b) {
  if (a.size() < b.size()) std::swap(a, b);
  for (size_t i = 0; i < b.size(); ++i) a[i].absorb(std::move(b[i]));
  return a;
}

// A planned predict_action: the prologue once per call (encoder, conditions, the observation's share of
// FiLM), then per sampling step the denoiser (one U-Net evaluation) and the sampler's update.
struct Program {
  std::vector<Phase> prologue, denoiser, update;
};

// Points every GEMM of a program on weights in panels (AMX tiles or AVX-512 panel kernels) at its part of
// one staging area in the arena for its converted columns: the GEMMs of one phase side by side; phases
// reuse it, since a phase stages its columns after the barrier ending the previous one. A task whose
// columns are already staged (GemmTask::columns_staged) keeps its own.
inline void point_staged_columns(Program& program, PlanArena& arena) {
  size_t need = 0;
  for (std::vector<Phase>* phases : {&program.prologue, &program.denoiser})
    for (const Phase& ph : *phases) {
      size_t bytes = 0;
      for (const GemmTask& g : ph.gemms)
        if (g.w->panels && !g.columns_staged)
          bytes += static_cast<size_t>(staging_bytes(g));  // 64-byte multiples
      need = std::max(need, bytes);
    }
  if (need == 0) return;
  unsigned char* base = arena.bytes(need);
  for (std::vector<Phase>* phases : {&program.prologue, &program.denoiser})
    for (Phase& ph : *phases) {
      size_t offset = 0;
      for (GemmTask& g : ph.gemms) {
        if (!g.w->panels || g.columns_staged) continue;
        g.staged = base + offset;
        offset += static_cast<size_t>(staging_bytes(g));
      }
    }
}

// Time spent in one denoiser phase (summed over the evaluations since the last reset), with what the
// phase streams: its GEMMs' weight bytes and their column count (0: no GEMM, a norm or update pass).
struct PhaseTime {
  double seconds = 0;
  double weight_bytes = 0;
  int64_t columns = 0;
};

class Executor {
 public:
  // reference: run the plain reference twin of every kernel, single-threaded.
  Executor(int threads, bool reference, bool profile) : reference_(reference), profile_enabled_(profile) {
    set_threads(threads);
  }

  int threads() const { return threads_; }
  void set_threads(int n) { threads_ = reference_ ? 1 : std::max(1, n); }

  // Prepares the per-phase profile of a program's denoiser (PlanOptions::profile).
  void attach_profile(const Program& p) {
    if (!profile_enabled_) return;
    profile_.clear();
    for (const Phase& ph : p.denoiser) {
      PhaseTime t;
      for (const GemmTask& g : ph.gemms) t.weight_bytes += static_cast<double>(g.w->bytes());
      t.columns = ph.gemms.empty() ? 0 : static_cast<int64_t>(ph.gemms.front().in.size());
      profile_.push_back(t);
    }
  }
  const std::vector<PhaseTime>& profile() const { return profile_; }
  int64_t profiled_evaluations() const { return profiled_evaluations_; }
  void reset_profile() {
    for (PhaseTime& p : profile_) p.seconds = 0;
    profiled_evaluations_ = 0;
  }

  // The whole program over `steps` sampling steps.
  void run(const Program& p, int steps) { team([&](int tid, int nt) { body(p, tid, nt, 0, steps, true); }); }
  // Only the denoiser at sampling step `step` (benchmarks).
  void run_denoiser(const Program& p, int step) {
    team([&](int tid, int nt) { body(p, tid, nt, step, step + 1, false); });
  }

 private:
  template <class F>
  void team(F&& f) {
    const int nt = threads_;
#ifdef _OPENMP
    if (nt > 1) {
#pragma omp parallel num_threads(nt)
      f(omp_get_thread_num(), omp_get_num_threads());
      return;
    }
#endif
    f(0, 1);
  }

  // Waits for the team (called by every thread of it, or by the only one).
  static void barrier(int nt) {
#ifdef _OPENMP
    if (nt > 1) {
#pragma omp barrier
    }
#else
    (void)nt;
#endif
  }

  void run_phase(const Phase& ph, int tid, int nt, int step) const {
    if (reference_) {
      for (const GemmTask& g : ph.gemms) gemm_reference(g);
      for (const GroupNormJob& j : ph.norms) group_norm_mish<true>(j);
    } else {
      bool staged = false;  // the same on every thread: the phase decides
      for (const GemmTask& g : ph.gemms)
        if (g.staged && !g.columns_staged) stage_columns(g, tid, nt), staged = true;
      if (staged) barrier(nt);
      for (const GemmTask& g : ph.gemms) {
        int64_t r0, r1;
        split_rows(g, tid, nt, &r0, &r1);
        if (g.staged)
          staged_gemm_rows(g, r0, r1);
        else
          gemm_rows(g, r0, r1);
      }
      const int64_t nj = static_cast<int64_t>(ph.norms.size());
      for (int64_t i = nj * tid / nt; i < nj * (tid + 1) / nt; ++i) group_norm_mish(ph.norms[static_cast<size_t>(i)]);
    }
    for (const RowLoop& l : ph.loops) {
      const int64_t first = l.count * tid / nt, last = l.count * (tid + 1) / nt;
      if (first < last) l.run(first, last, step);
    }
  }

  void run_phases(const std::vector<Phase>& phases, int tid, int nt, int step) {
    for (const Phase& ph : phases) {
      run_phase(ph, tid, nt, step);
      barrier(nt);
    }
  }

  void body(const Program& p, int tid, int nt, int s0, int s1, bool whole) {
    if (whole) run_phases(p.prologue, tid, nt, 0);
    const bool timed = profile_enabled_ && tid == 0;
    for (int s = s0; s < s1; ++s) {
      for (size_t i = 0; i < p.denoiser.size(); ++i) {
        const auto start = timed ? std::chrono::steady_clock::now() : std::chrono::steady_clock::time_point();
        run_phase(p.denoiser[i], tid, nt, s);
        barrier(nt);
        if (timed) profile_[i].seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
      }
      if (timed) ++profiled_evaluations_;
      if (whole) run_phases(p.update, tid, nt, s);
    }
  }

  bool reference_ = false;
  bool profile_enabled_ = false;
  int threads_ = 1;
  std::vector<PhaseTime> profile_;
  int64_t profiled_evaluations_ = 0;
};

}  // namespace infer
}  // namespace forediff
