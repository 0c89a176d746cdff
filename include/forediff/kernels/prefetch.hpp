// A software prefetch hint, shared by the kernels that stream weights (kernels/, infer/).
#pragma once

#include <cstdint>

namespace forediff {
namespace kernels {

// A prefetch of p + ahead bytes, with GCC's locality hint (3: into L1, 2: into L2).
template <int kLocality, class WT>
inline void prefetch(const WT* p, uintptr_t ahead) {
#if defined(__GNUC__) || defined(__clang__)
  // Address arithmetic on integers: the target may lie past the end of the buffer.
  __builtin_prefetch(reinterpret_cast<const void*>(reinterpret_cast<uintptr_t>(p) + ahead), 0, kLocality);
#else
  (void)p, (void)ahead;
#endif
}

}  // namespace kernels
}  // namespace forediff
