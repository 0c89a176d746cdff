// Reference-counted, 64-byte-aligned element buffers shared by tensors and their views.
#pragma once

#include <cstddef>
#include <cstring>
#include <memory>
#include <new>

#include "forediff/core/error.hpp"

namespace forediff {

inline constexpr std::size_t kStorageAlignment = 64;

template <class T>
class Storage {
 public:
  // Allocates `size` elements, zero-filled.
  explicit Storage(int64_t size) : size_(size) {
    FOREDIFF_CHECK(size >= 0, "Storage: negative size ", size);
    const std::size_t bytes = static_cast<std::size_t>(size > 0 ? size : 1) * sizeof(T);
    data_ = static_cast<T*>(::operator new(bytes, std::align_val_t(kStorageAlignment)));
    std::memset(static_cast<void*>(data_), 0, bytes);
  }
  ~Storage() { ::operator delete(data_, std::align_val_t(kStorageAlignment)); }
  Storage(const Storage&) = delete;
  Storage& operator=(const Storage&) = delete;

  T* data() { return data_; }
  const T* data() const { return data_; }
  int64_t size() const { return size_; }

 private:
  T* data_ = nullptr;
  int64_t size_ = 0;
};

}  // namespace forediff
