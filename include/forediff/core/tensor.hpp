// Tensor<T>: an N-d view (shape, row-major strides, offset) over shared, 64-byte-aligned storage.
// Views (reshape of contiguous data, narrow, slice, transpose, permute, unsqueeze, squeeze, expand)
// share storage and cost O(ndim); clone() and contiguous() copy. T is float or double for numbers,
// int64_t for indices, uint8_t for masks.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <memory>
#include <numeric>
#include <type_traits>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/iteration.hpp"
#include "forediff/core/rng.hpp"
#include "forediff/core/shape.hpp"
#include "forediff/core/storage.hpp"

namespace forediff {

template <class T>
class Tensor {
 public:
  using value_type = T;

  // An undefined tensor (no storage); defined() is false.
  Tensor() = default;

  // A contiguous, zero-filled tensor of the given shape.
  explicit Tensor(Shape shape)
      : storage_(std::make_shared<Storage<T>>(shape_numel(shape))),
        shape_(std::move(shape)),
        strides_(contiguous_strides(shape_)) {}

  // A contiguous tensor whose elements are unset (like torch.empty): for outputs that the caller
  // writes in full before anything reads them. Saves the zero fill of Tensor(shape); see
  // Storage(size, Uninitialized) for how the tests catch an element left unwritten.
  static Tensor uninitialized(Shape shape) {
    Tensor t;
    t.storage_ = std::make_shared<Storage<T>>(shape_numel(shape), Uninitialized{});
    t.shape_ = std::move(shape);
    t.strides_ = contiguous_strides(t.shape_);
    return t;
  }

  // A view; used by the view operations and by code that builds views over existing storage.
  Tensor(std::shared_ptr<Storage<T>> storage, Shape shape, Shape strides, int64_t offset)
      : storage_(std::move(storage)), shape_(std::move(shape)), strides_(std::move(strides)), offset_(offset) {
    FOREDIFF_CHECK(shape_.size() == strides_.size(), "Tensor: shape ", to_string(shape_), " and strides ",
                   to_string(strides_), " differ in length");
  }

  // ---- creation ----
  static Tensor zeros(Shape shape) { return Tensor(std::move(shape)); }
  static Tensor full(Shape shape, T value) {
    Tensor t(std::move(shape));
    std::fill(t.data(), t.data() + t.numel(), value);
    return t;
  }
  static Tensor ones(Shape shape) { return full(std::move(shape), T(1)); }
  static Tensor scalar(T value) { return full({}, value); }
  // Values start, start+step, ... strictly below end (above end for negative step), like torch.arange.
  static Tensor arange(T start, T end, T step = T(1)) {
    FOREDIFF_CHECK(step != T(0), "arange: step must be non-zero");
    const double count = std::ceil((static_cast<double>(end) - static_cast<double>(start)) / static_cast<double>(step));
    const int64_t n = count > 0 ? static_cast<int64_t>(count) : 0;
    Tensor t({n});
    for (int64_t i = 0; i < n; ++i) t.data()[i] = static_cast<T>(start + static_cast<T>(i) * step);
    return t;
  }
  static Tensor from_vector(Shape shape, const std::vector<T>& values) {
    FOREDIFF_CHECK(shape_numel(shape) == static_cast<int64_t>(values.size()), "from_vector: shape ",
                   to_string(shape), " needs ", shape_numel(shape), " values, got ", values.size());
    Tensor t(std::move(shape));
    std::copy(values.begin(), values.end(), t.data());
    return t;
  }
  static Tensor from_data(Shape shape, const T* values) {
    Tensor t(std::move(shape));
    std::copy(values, values + t.numel(), t.data());
    return t;
  }
  // Uniform in [low, high).
  static Tensor rand(Shape shape, Generator& gen, T low = T(0), T high = T(1)) {
    static_assert(std::is_floating_point_v<T>, "rand needs a floating-point tensor");
    Tensor t(std::move(shape));
    for (int64_t i = 0; i < t.numel(); ++i) {
      const T u = std::is_same_v<T, float> ? static_cast<T>(gen.uniform_float()) : static_cast<T>(gen.uniform_double());
      t.data()[i] = low + (high - low) * u;
    }
    return t;
  }
  static Tensor randn(Shape shape, Generator& gen, T mean = T(0), T stddev = T(1)) {
    static_assert(std::is_floating_point_v<T>, "randn needs a floating-point tensor");
    Tensor t(std::move(shape));
    for (int64_t i = 0; i < t.numel(); ++i) t.data()[i] = mean + stddev * static_cast<T>(gen.normal());
    return t;
  }
  // Integers uniform in [low, high).
  static Tensor randint(int64_t low, int64_t high, Shape shape, Generator& gen) {
    Tensor t(std::move(shape));
    for (int64_t i = 0; i < t.numel(); ++i) t.data()[i] = static_cast<T>(gen.randint(low, high));
    return t;
  }

  // ---- metadata ----
  bool defined() const { return storage_ != nullptr; }
  const Shape& shape() const { return shape_; }
  const Shape& strides() const { return strides_; }
  int64_t offset() const { return offset_; }
  int64_t dim() const { return static_cast<int64_t>(shape_.size()); }
  int64_t size(int64_t d) const { return shape_[wrap_dim(d, dim(), "size")]; }
  int64_t stride(int64_t d) const { return strides_[wrap_dim(d, dim(), "stride")]; }
  int64_t numel() const { return shape_numel(shape_); }
  const std::shared_ptr<Storage<T>>& storage() const { return storage_; }
  bool is_contiguous() const {
    int64_t expected = 1;
    for (int64_t d = dim() - 1; d >= 0; --d) {
      if (shape_[d] == 1) continue;
      if (strides_[d] != expected) return false;
      expected *= shape_[d];
    }
    return true;
  }
  // True when this tensor is the only user of its storage (so it may be reused in place).
  bool storage_is_unique() const { return storage_ && storage_.use_count() == 1; }

  // Pointer to the element at index 0 (storage + offset). Contiguous layout is not implied.
  T* data() { return require_defined("data")->data() + offset_; }
  const T* data() const { return require_defined("data")->data() + offset_; }

  // Element access with bounds checks (negative indices count from the end).
  T& at(std::initializer_list<int64_t> index) { return data()[element_offset(index)]; }
  const T& at(std::initializer_list<int64_t> index) const { return data()[element_offset(index)]; }
  T item() const {
    FOREDIFF_CHECK(numel() == 1, "item: tensor of shape ", to_string(shape_), " has ", numel(),
                   " elements, not one");
    return data()[0];
  }

  // ---- views ----
  // Reshape: a view when the data is contiguous, otherwise a contiguous copy. One size may be -1.
  Tensor reshape(Shape new_shape) const {
    new_shape = infer_size(std::move(new_shape));
    if (!is_contiguous()) return contiguous().reshape(std::move(new_shape));
    Shape strides = contiguous_strides(new_shape);
    return Tensor(storage_, std::move(new_shape), std::move(strides), offset_);
  }
  // Like reshape, but throws instead of copying when the data is not contiguous.
  Tensor view(Shape new_shape) const {
    FOREDIFF_CHECK(is_contiguous(), "view: tensor of shape ", to_string(shape_), " with strides ",
                   to_string(strides_), " is not contiguous; use reshape()");
    return reshape(std::move(new_shape));
  }
  Tensor flatten() const { return reshape({numel()}); }
  // Elements [start, start + length) along dim.
  Tensor narrow(int64_t d, int64_t start, int64_t length) const {
    d = wrap_dim(d, dim(), "narrow");
    if (start < 0) start += shape_[d];
    FOREDIFF_CHECK(start >= 0 && length >= 0 && start + length <= shape_[d], "narrow: range [", start, ", ",
                   start + length, ") is outside dimension ", d, " of size ", shape_[d], " (shape ",
                   to_string(shape_), ")");
    Shape shape = shape_;
    shape[d] = length;
    return Tensor(storage_, std::move(shape), strides_, offset_ + start * strides_[d]);
  }
  // Python-style slice [start:end:step] along dim (step > 0; start/end clamped, negatives count from the end).
  Tensor slice(int64_t d, int64_t start, int64_t end, int64_t step = 1) const {
    d = wrap_dim(d, dim(), "slice");
    FOREDIFF_CHECK(step > 0, "slice: step must be positive, got ", step);
    const int64_t n = shape_[d];
    if (start < 0) start += n;
    if (end < 0) end += n;
    start = std::clamp<int64_t>(start, 0, n);
    end = std::clamp<int64_t>(end, start, n);
    Shape shape = shape_;
    Shape strides = strides_;
    shape[d] = (end - start + step - 1) / step;
    strides[d] *= step;
    return Tensor(storage_, std::move(shape), std::move(strides), offset_ + start * strides_[d]);
  }
  // Index one position along dim and drop that dim.
  Tensor select(int64_t d, int64_t index) const {
    d = wrap_dim(d, dim(), "select");
    if (index < 0) index += shape_[d];
    FOREDIFF_CHECK(index >= 0 && index < shape_[d], "select: index ", index, " is out of range for dimension ",
                   d, " of size ", shape_[d]);
    return narrow(d, index, 1).squeeze(d);
  }
  Tensor transpose(int64_t d0, int64_t d1) const {
    d0 = wrap_dim(d0, dim(), "transpose");
    d1 = wrap_dim(d1, dim(), "transpose");
    Shape shape = shape_, strides = strides_;
    std::swap(shape[d0], shape[d1]);
    std::swap(strides[d0], strides[d1]);
    return Tensor(storage_, std::move(shape), std::move(strides), offset_);
  }
  Tensor permute(const Shape& dims) const {
    FOREDIFF_CHECK(static_cast<int64_t>(dims.size()) == dim(), "permute: ", dims.size(),
                   " dims given for a tensor of shape ", to_string(shape_));
    Shape shape(dims.size()), strides(dims.size());
    std::vector<bool> seen(dims.size(), false);
    for (size_t i = 0; i < dims.size(); ++i) {
      const int64_t d = wrap_dim(dims[i], dim(), "permute");
      FOREDIFF_CHECK(!seen[d], "permute: dimension ", d, " repeated in ", to_string(dims), " for a tensor of shape ",
                     to_string(shape_));
      seen[d] = true;
      shape[i] = shape_[d];
      strides[i] = strides_[d];
    }
    return Tensor(storage_, std::move(shape), std::move(strides), offset_);
  }
  Tensor unsqueeze(int64_t d) const {
    d = wrap_dim(d, dim() + 1, "unsqueeze");
    Shape shape = shape_, strides = strides_;
    const int64_t stride = d < dim() ? strides_[d] * shape_[d] : 1;
    shape.insert(shape.begin() + d, 1);
    strides.insert(strides.begin() + d, stride);
    return Tensor(storage_, std::move(shape), std::move(strides), offset_);
  }
  // Removes dim d if its size is 1 (otherwise returns the tensor unchanged, as PyTorch does).
  Tensor squeeze(int64_t d) const {
    d = wrap_dim(d, dim(), "squeeze");
    if (shape_[d] != 1) return *this;
    Shape shape = shape_, strides = strides_;
    shape.erase(shape.begin() + d);
    strides.erase(strides.begin() + d);
    return Tensor(storage_, std::move(shape), std::move(strides), offset_);
  }
  Tensor squeeze() const {
    Shape shape, strides;
    for (int64_t d = 0; d < dim(); ++d)
      if (shape_[d] != 1) {
        shape.push_back(shape_[d]);
        strides.push_back(strides_[d]);
      }
    return Tensor(storage_, std::move(shape), std::move(strides), offset_);
  }
  // Broadcast view to `shape` (size-1 dims get stride 0; new leading dims may be added; -1 keeps a size).
  Tensor expand(const Shape& shape) const {
    FOREDIFF_CHECK(shape.size() >= shape_.size(), "expand: cannot expand shape ", to_string(shape_), " to ",
                   to_string(shape));
    const size_t lead = shape.size() - shape_.size();
    Shape out_shape(shape.size()), out_strides(shape.size(), 0);
    for (size_t i = 0; i < shape.size(); ++i) {
      if (i < lead) {
        FOREDIFF_CHECK(shape[i] >= 0, "expand: size -1 is not allowed for new dimension ", i);
        out_shape[i] = shape[i];
        continue;
      }
      const int64_t have = shape_[i - lead];
      const int64_t want = shape[i] == -1 ? have : shape[i];
      FOREDIFF_CHECK(have == want || have == 1, "expand: cannot expand shape ", to_string(shape_), " to ",
                     to_string(shape));
      out_shape[i] = want;
      out_strides[i] = (have == want) ? strides_[i - lead] : 0;
    }
    return Tensor(storage_, std::move(out_shape), std::move(out_strides), offset_);
  }

  // ---- copies ----
  Tensor contiguous() const { return is_contiguous() ? *this : clone(); }
  Tensor clone() const {
    Tensor out = uninitialized(shape_);
    out.copy_(*this);
    return out;
  }
  // Copies src into this tensor's elements; src is broadcast to this shape.
  Tensor& copy_(const Tensor& src) {
    const Tensor s = src.expand(shape_);
    if (is_contiguous() && s.is_contiguous()) {
      std::copy(s.data(), s.data() + numel(), data());
      return *this;
    }
    T* dst_ptr = data();
    const T* src_ptr = s.data();
    detail::for_each_strided<2>(shape_, {&strides_, &s.strides_},
                                [&](const std::array<int64_t, 2>& o) { dst_ptr[o[0]] = src_ptr[o[1]]; });
    return *this;
  }
  Tensor& fill_(T value) {
    T* p = data();
    detail::for_each_strided<1>(shape_, {&strides_}, [&](const std::array<int64_t, 1>& o) { p[o[0]] = value; });
    return *this;
  }
  // Element type conversion (always a new contiguous tensor).
  template <class U>
  Tensor<U> to() const {
    const Tensor c = contiguous();
    Tensor<U> out(shape_);
    const T* src = c.data();
    U* dst = out.data();
    for (int64_t i = 0; i < numel(); ++i) dst[i] = static_cast<U>(src[i]);
    return out;
  }
  std::vector<T> to_vector() const {
    const Tensor c = contiguous();
    return std::vector<T>(c.data(), c.data() + c.numel());
  }

 private:
  const Storage<T>* require_defined(const char* op) const {
    FOREDIFF_CHECK(storage_ != nullptr, op, ": tensor is undefined");
    return storage_.get();
  }
  Storage<T>* require_defined(const char* op) {
    FOREDIFF_CHECK(storage_ != nullptr, op, ": tensor is undefined");
    return storage_.get();
  }
  int64_t element_offset(std::initializer_list<int64_t> index) const {
    FOREDIFF_CHECK(static_cast<int64_t>(index.size()) == dim(), "at: ", index.size(),
                   " indices given for a tensor of shape ", to_string(shape_));
    int64_t off = 0, d = 0;
    for (int64_t i : index) {
      const int64_t idx = i < 0 ? i + shape_[d] : i;
      FOREDIFF_CHECK(idx >= 0 && idx < shape_[d], "at: index ", i, " is out of range for dimension ", d,
                     " of size ", shape_[d]);
      off += idx * strides_[d];
      ++d;
    }
    return off;
  }
  Shape infer_size(Shape s) const {
    int64_t known = 1, infer = -1;
    for (size_t i = 0; i < s.size(); ++i) {
      if (s[i] == -1) {
        FOREDIFF_CHECK(infer < 0, "reshape: more than one -1 in ", to_string(s));
        infer = static_cast<int64_t>(i);
      } else {
        FOREDIFF_CHECK(s[i] >= 0, "reshape: negative size in ", to_string(s));
        known *= s[i];
      }
    }
    if (infer >= 0) {
      FOREDIFF_CHECK(known != 0 && numel() % known == 0, "reshape: cannot reshape ", to_string(shape_), " to ",
                     to_string(s));
      s[infer] = numel() / known;
    }
    FOREDIFF_CHECK(shape_numel(s) == numel(), "reshape: cannot reshape ", to_string(shape_), " (", numel(),
                   " elements) to ", to_string(s));
    return s;
  }

  std::shared_ptr<Storage<T>> storage_;
  Shape shape_;
  Shape strides_;
  int64_t offset_ = 0;
};

using TensorF = Tensor<float>;
using TensorD = Tensor<double>;
using TensorI64 = Tensor<int64_t>;

}  // namespace forediff
