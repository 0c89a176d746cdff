// forediff's process-wide thread count (core/threading.hpp) as the bindings share it. It is a plain
// setting that some code reads while it runs (the module forward, the cloud pipeline's bands), so the
// bindings read and set it under one lock, held for the whole run of such code. Plans never read it,
// since they are given their count.
#pragma once

#include <mutex>

#include "forediff/core/error.hpp"
#include "forediff/core/threading.hpp"

namespace forediff::python {

inline std::mutex& thread_setting_mutex() {
  static std::mutex m;
  return m;
}

// A `threads` argument as a count: threads > 0 as given, 0 forediff's default (OMP_NUM_THREADS, else every
// core), resolved now.
inline int resolve_threads(int threads) {
  FOREDIFF_CHECK(threads >= 0 && threads <= kMaxThreads, "threads must be in [0, ", kMaxThreads,
                 "] (0: all cores), got ", threads);
  if (threads > 0) return threads;
  std::lock_guard<std::mutex> lock(thread_setting_mutex());
  return get_num_threads();
}

// Runs f() with forediff's thread count set to `threads`, one such run at a time in the process.
template <class F>
decltype(auto) with_thread_count(int threads, F&& f) {
  std::lock_guard<std::mutex> lock(thread_setting_mutex());
  ThreadCountGuard guard(threads);
  return f();
}

}  // namespace forediff::python
