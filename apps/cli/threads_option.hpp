// --threads N, as every tool that computes takes it: forediff's worker count, declared once.
#pragma once

#include <cstdint>

#include "cli/options.hpp"
#include "forediff/core/threading.hpp"

namespace forediff::cli {

// `threads` stays 0 when the option is absent: forediff's default (OMP_NUM_THREADS, else every core).
inline void add_threads_option(OptionTable& options, int64_t& threads) {
  options.add("--threads", "N", "worker threads", threads, in_range(1, kMaxThreads)).default_text("all");
}

inline void apply_threads_option(int64_t threads) {
  if (threads > 0) set_num_threads(static_cast<int>(threads));
}

}  // namespace forediff::cli
