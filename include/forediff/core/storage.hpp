// The element buffer behind a tensor and its views (shared through shared_ptr): an AlignedBuffer
// (core/aligned_buffer.hpp) on standard pages, with a signed element count, as tensor shapes count.
#pragma once

#include <cstdint>

#include "forediff/core/aligned_buffer.hpp"
#include "forediff/core/error.hpp"

namespace forediff {

template <class T>
class Storage {
 public:
  // Allocates `size` elements, zero-filled.
  explicit Storage(int64_t size) : buffer_(checked_count(size), PageSize::kStandard) {}
  // Allocates `size` elements and leaves them unset (every byte 0xFF, a NaN for float and double, under
  // FOREDIFF_POISON_UNINITIALIZED; see AlignedBuffer), for buffers written in full before they are read.
  Storage(int64_t size, Uninitialized) : buffer_(checked_count(size), Uninitialized{}, PageSize::kStandard) {}
  Storage(const Storage&) = delete;
  Storage& operator=(const Storage&) = delete;

  T* data() { return buffer_.data(); }
  const T* data() const { return buffer_.data(); }
  int64_t size() const { return static_cast<int64_t>(buffer_.size()); }

 private:
  static std::size_t checked_count(int64_t size) {
    FOREDIFF_CHECK(size >= 0, "Storage: negative size ", size);
    return static_cast<std::size_t>(size);
  }

  AlignedBuffer<T> buffer_;
};

}  // namespace forediff
