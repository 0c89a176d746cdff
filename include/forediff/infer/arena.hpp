// PlanArena: the memory of an inference plan's activations, scratch rows, copied norm parameters and
// AMX staging area. It hands out zeroed, 64-byte aligned pieces while the plan is lowered, so every
// pointer a task holds is real from the moment the task is built (the lowering runs once, with no
// measuring pass), and it never allocates again once the plan runs: predict only reads and writes what
// was handed out. Pieces come from large blocks (huge-page backed where the OS offers it, as every
// AlignedBuffer of this size); a block is never moved or freed before the arena, so pointers stay valid.
#pragma once

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/infer/kernels.hpp"

namespace forediff {
namespace infer {

class PlanArena {
 public:
  static constexpr size_t kBlockFloats = size_t(1) << 20;  // a block is at least two huge pages
  static constexpr size_t kAlignFloats = 16;               // 64 bytes

  // n zeroed floats (rounded up to whole 64-byte lines, so pieces never share a cache line).
  float* floats(int64_t n) {
    FOREDIFF_CHECK(n >= 0, "PlanArena: negative size ", n);
    const size_t need = round_to_line(static_cast<size_t>(n));
    if (blocks_.empty() || used_ + need > blocks_.back().size()) {
      blocks_.emplace_back(std::max(kBlockFloats, need));
      used_ = 0;
    }
    float* p = blocks_.back().data() + used_;
    used_ += need;
    handed_out_ += need;
    return p;
  }
  // n zeroed bytes, 64-byte aligned.
  unsigned char* bytes(size_t n) {
    return reinterpret_cast<unsigned char*>(floats(static_cast<int64_t>((n + sizeof(float) - 1) / sizeof(float))));
  }
  // A copy of a tensor's values (a norm's gamma or beta) that lives as long as the plan.
  const float* copy(const Tensor<float>& t) {
    const Tensor<float> c = t.contiguous();
    float* p = floats(c.numel());
    if (c.numel() > 0) std::memcpy(p, c.data(), static_cast<size_t>(c.numel()) * sizeof(float));
    return p;
  }

  // Bytes handed out so far, and bytes held in blocks.
  size_t bytes_used() const { return handed_out_ * sizeof(float); }
  size_t bytes_reserved() const {
    size_t n = 0;
    for (const AlignedBuffer<float>& b : blocks_) n += b.size() * sizeof(float);
    return n;
  }

 private:
  static size_t round_to_line(size_t n) { return (n + kAlignFloats - 1) / kAlignFloats * kAlignFloats; }

  std::vector<AlignedBuffer<float>> blocks_;
  size_t used_ = 0;        // floats used in the last block
  size_t handed_out_ = 0;  // floats handed out in all blocks
};

}  // namespace infer
}  // namespace forediff
