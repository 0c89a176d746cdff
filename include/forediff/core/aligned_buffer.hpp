// AlignedBuffer<T>: a fixed-size, move-only array of trivially copyable elements on a 64-byte (cache
// line) boundary; the one allocator of the library's element memory, behind tensors (core/storage.hpp)
// and the inference plan's arena and packed weights (infer/). A buffer of kHugePageBytes or more may
// also start on a huge-page boundary and ask the kernel for transparent huge pages, where the OS has
// them (a hint it may ignore): a large buffer streamed through 4 KiB pages costs a TLB miss every 4 KiB,
// dear under a hypervisor's nested paging. That suits long-lived buffers read over and over (the plan's
// weights); tensors, many and short-lived, keep standard pages, since a huge page's first touch costs
// the kernel a 2 MiB clear and possibly a compaction (docs/tensor_autograd.md).
#pragma once

#include <cstddef>
#include <cstdint>
#include <cstring>
#include <limits>
#include <new>
#include <type_traits>

#if defined(__linux__)
#include <sys/mman.h>
#endif

#include "forediff/core/allocation_budget.hpp"
#include "forediff/core/error.hpp"

namespace forediff {

inline constexpr std::size_t kBufferAlignment = 64;
inline constexpr std::size_t kHugePageBytes = std::size_t(2) << 20;

// Tag of the constructors that leave the elements unset.
struct Uninitialized {};

// Whether a large buffer asks for transparent huge pages (see above).
enum class PageSize { kHugeWhenLarge, kStandard };

template <class T>
class AlignedBuffer {
  static_assert(std::is_trivially_copyable_v<T> && std::is_trivially_destructible_v<T>,
                "AlignedBuffer holds plain element types (no constructors or destructors are run)");

 public:
  // No elements and no memory; data() is null.
  AlignedBuffer() = default;
  // `n` elements, zero-filled.
  explicit AlignedBuffer(std::size_t n, PageSize pages = PageSize::kHugeWhenLarge)
      : AlignedBuffer(n, Uninitialized{}, pages) {
    std::memset(static_cast<void*>(data_), 0, allocated_bytes());
  }
  // `n` elements left unset: for buffers written in full before they are read (a large buffer's zero
  // fill is a serial pass over memory that the writer repeats anyway). With FOREDIFF_POISON_UNINITIALIZED
  // defined (the tests define it) every byte is set to 0xFF instead, so a float or double element read
  // before it is written is NaN and shows in any comparison.
  AlignedBuffer(std::size_t n, Uninitialized, PageSize pages = PageSize::kHugeWhenLarge) : size_(n) {
    FOREDIFF_CHECK(n <= std::numeric_limits<std::size_t>::max() / sizeof(T), "AlignedBuffer: ", n,
                   " elements of ", sizeof(T), " bytes overflow the address space");
    const std::size_t bytes = allocated_bytes();
    AllocationBudget::charge(bytes);
    const bool huge = pages == PageSize::kHugeWhenLarge && bytes >= kHugePageBytes;
    alignment_ = huge ? kHugePageBytes : kBufferAlignment;
    try {
      data_ = static_cast<T*>(::operator new(bytes, std::align_val_t(alignment_)));
    } catch (const std::bad_alloc&) {
      fail("AlignedBuffer: cannot allocate ", bytes, " bytes (", n, " elements of ", sizeof(T), " bytes)");
    }
#if defined(__linux__) && defined(MADV_HUGEPAGE)
    if (alignment_ == kHugePageBytes) (void)::madvise(static_cast<void*>(data_), bytes, MADV_HUGEPAGE);
#endif
#ifdef FOREDIFF_POISON_UNINITIALIZED
    std::memset(static_cast<void*>(data_), 0xFF, bytes);
#endif
  }

  ~AlignedBuffer() { release(); }
  AlignedBuffer(const AlignedBuffer&) = delete;
  AlignedBuffer& operator=(const AlignedBuffer&) = delete;
  AlignedBuffer(AlignedBuffer&& other) noexcept
      : data_(other.data_), size_(other.size_), alignment_(other.alignment_) {
    other.data_ = nullptr;
    other.size_ = 0;
  }
  AlignedBuffer& operator=(AlignedBuffer&& other) noexcept {
    if (this != &other) {
      release();
      data_ = other.data_;
      size_ = other.size_;
      alignment_ = other.alignment_;
      other.data_ = nullptr;
      other.size_ = 0;
    }
    return *this;
  }

  // Never null once constructed with a count, even a count of 0 (so pointer arithmetic and memcpy of
  // zero bytes stay defined).
  T* data() { return data_; }
  const T* data() const { return data_; }
  std::size_t size() const { return size_; }
  // The boundary data() starts on: kBufferAlignment, or kHugePageBytes for a large buffer on huge pages.
  std::size_t alignment() const { return alignment_; }

 private:
  // A count of 0 still allocates one element.
  std::size_t allocated_bytes() const { return (size_ > 0 ? size_ : 1) * sizeof(T); }
  void release() {
    if (data_) ::operator delete(static_cast<void*>(data_), std::align_val_t(alignment_));
    data_ = nullptr;
  }

  T* data_ = nullptr;
  std::size_t size_ = 0;
  std::size_t alignment_ = kBufferAlignment;
};

}  // namespace forediff
