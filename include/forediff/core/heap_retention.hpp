// Keeping freed memory in the process for a training loop: glibc's malloc otherwise gives each large
// block its own mmap and unmaps it on free, so a training step's large activations, freed and allocated
// again every step, come back as fresh zero-filled pages each time (page faults and kernel zeroing that
// cost about as much as the step's GEMMs on a loaded machine; docs/training.md, "Speed").
#pragma once

#include <climits>

#if defined(__GLIBC__)
#include <malloc.h>
#endif

namespace forediff {

// Tells glibc's malloc to keep what the program frees for its next allocations: no block is served by
// its own mmap (M_MMAP_MAX 0: large blocks come from the heap, where freed ones are reused) and free
// memory at the top of a heap is returned to the OS only beyond INT_MAX bytes (M_TRIM_THRESHOLD, the
// most mallopt takes). Not bounded: nothing freed goes back to the OS until exit, and glibc's memalign
// asks its free lists for the block plus its alignment, so a freed huge-page-aligned tensor block is
// too small for the next one of the same size, which extends the heap instead (test_tensor's
// HeapRetention test shows the heap growing by one block per round). Opt-in for short runs and
// measurements (benchmarks/side_by_side.py's --keep-heap); forediff-train does not call it. Returns
// false, changing nothing, where the C library is not glibc or glibc refuses.
inline bool retain_freed_heap_memory() {
#if defined(__GLIBC__)
  return mallopt(M_MMAP_MAX, 0) == 1 && mallopt(M_TRIM_THRESHOLD, INT_MAX) == 1;
#else
  return false;
#endif
}

}  // namespace forediff
