// Reference-counted, 64-byte-aligned element buffers shared by tensors and their views.
#pragma once

#include <cstddef>
#include <cstring>
#include <memory>
#include <new>

#include "forediff/core/error.hpp"

namespace forediff {

inline constexpr std::size_t kStorageAlignment = 64;

// Tag of the constructor that leaves the elements unset.
struct Uninitialized {};

template <class T>
class Storage {
 public:
  // Allocates `size` elements, zero-filled.
  explicit Storage(int64_t size) : Storage(size, Uninitialized{}) {
    std::memset(static_cast<void*>(data_), 0, bytes());
  }
  // Allocates `size` elements and leaves them unset: for buffers that are written in full before they
  // are read (a large buffer's zero fill is a serial pass over memory that the writer repeats anyway).
  // With FOREDIFF_POISON_UNINITIALIZED defined (the tests define it) every byte is set to 0xFF, so a
  // float or double element read before it is written is NaN and shows in any comparison.
  Storage(int64_t size, Uninitialized) : size_(size) {
    FOREDIFF_CHECK(size >= 0, "Storage: negative size ", size);
    data_ = static_cast<T*>(::operator new(bytes(), std::align_val_t(kStorageAlignment)));
#ifdef FOREDIFF_POISON_UNINITIALIZED
    std::memset(static_cast<void*>(data_), 0xFF, bytes());
#endif
  }
  ~Storage() { ::operator delete(data_, std::align_val_t(kStorageAlignment)); }
  Storage(const Storage&) = delete;
  Storage& operator=(const Storage&) = delete;

  T* data() { return data_; }
  const T* data() const { return data_; }
  int64_t size() const { return size_; }

 private:
  std::size_t bytes() const { return static_cast<std::size_t>(size_ > 0 ? size_ : 1) * sizeof(T); }

  T* data_ = nullptr;
  int64_t size_ = 0;
};

}  // namespace forediff
