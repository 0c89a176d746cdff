// AllocationBudget: a cap on the element memory one thread may allocate while the budget is in scope.
// Readers of untrusted files build objects whose sizes the file chooses (a checkpoint's config names the
// model's widths); a budget derived from what the file itself holds makes an oversized request an error
// before the memory is asked for, instead of an allocation of any size. Every allocation of element
// memory goes through AlignedBuffer (core/aligned_buffer.hpp), which charges the innermost budget of its
// thread. The charge is cumulative (freed memory is not given back), so a budget bounds the total work
// of the scope as well as its peak.
#pragma once

#include <cstdint>
#include <string>
#include <utility>

#include "forediff/core/error.hpp"

namespace forediff {

class AllocationBudget {
 public:
  // `what` names the scope in the error, e.g. "checkpoint 'policy.safetensors'".
  AllocationBudget(std::uint64_t max_bytes, std::string what)
      : max_bytes_(max_bytes), what_(std::move(what)), outer_(active()) {
    active() = this;
  }
  ~AllocationBudget() { active() = outer_; }
  AllocationBudget(const AllocationBudget&) = delete;
  AllocationBudget& operator=(const AllocationBudget&) = delete;

  std::uint64_t max_bytes() const { return max_bytes_; }
  std::uint64_t charged_bytes() const { return charged_; }

  // Charges `bytes` to every budget in scope on this thread, or throws (charging nothing) when one of
  // them would be exceeded. Called by the allocator before it allocates.
  static void charge(std::uint64_t bytes) {
    for (AllocationBudget* b = active(); b; b = b->outer_)
      if (bytes > b->max_bytes_ - b->charged_)
        fail(b->what_, ": needs more than its limit of ", b->max_bytes_, " bytes of memory (", b->charged_,
             " bytes allocated, ", bytes, " more asked for)");
    for (AllocationBudget* b = active(); b; b = b->outer_) b->charged_ += bytes;
  }

 private:
  static AllocationBudget*& active() {
    thread_local AllocationBudget* innermost = nullptr;
    return innermost;
  }

  std::uint64_t max_bytes_;
  std::uint64_t charged_ = 0;
  std::string what_;
  AllocationBudget* outer_;
};

}  // namespace forediff
