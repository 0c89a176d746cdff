// Joining and indexing: concat, stack, index_select, gather, and their scatter-add twins that the
// backward passes use.
#pragma once

#include <vector>

#include "forediff/core/tensor.hpp"

namespace forediff {

// Concatenates tensors along dim; all other sizes must agree.
template <class T>
Tensor<T> concat(const std::vector<Tensor<T>>& parts, int64_t dim) {
  FOREDIFF_CHECK(!parts.empty(), "concat: no tensors given");
  const int64_t nd = parts[0].dim();
  FOREDIFF_CHECK(nd > 0, "concat: zero-dimensional tensors cannot be concatenated");
  dim = wrap_dim(dim, nd, "concat");
  Shape shape = parts[0].shape();
  shape[dim] = 0;
  for (const auto& p : parts) {
    bool same = p.dim() == nd;
    for (int64_t d = 0; same && d < nd; ++d) same = d == dim || p.size(d) == parts[0].size(d);
    FOREDIFF_CHECK(same, "concat: shape ", to_string(p.shape()), " does not match ", to_string(parts[0].shape()),
                   " outside dimension ", dim);
    shape[dim] += p.size(dim);
  }
  Tensor<T> out(shape);
  int64_t at = 0;
  for (const auto& p : parts) {
    Tensor<T> dst = out.narrow(dim, at, p.size(dim));
    dst.copy_(p);
    at += p.size(dim);
  }
  return out;
}

// Stacks equally shaped tensors along a new dim.
template <class T>
Tensor<T> stack(const std::vector<Tensor<T>>& parts, int64_t dim) {
  FOREDIFF_CHECK(!parts.empty(), "stack: no tensors given");
  dim = wrap_dim(dim, parts[0].dim() + 1, "stack");
  std::vector<Tensor<T>> expanded;
  for (const auto& p : parts) {
    FOREDIFF_CHECK(p.shape() == parts[0].shape(), "stack: shape ", to_string(p.shape()), " differs from ",
                   to_string(parts[0].shape()));
    expanded.push_back(p.unsqueeze(dim));
  }
  return concat(expanded, dim);
}

namespace detail {
inline void check_index(int64_t i, const Shape& shape, int64_t dim, const char* op) {
  FOREDIFF_CHECK(i >= 0 && i < shape[dim], op, ": index ", i, " is out of range for dimension ", dim, " of size ",
                 shape[dim], " (input shape ", to_string(shape), ")");
}
}  // namespace detail

// out = a.index_select(dim, index): rows of dim picked by a 1-D index tensor.
template <class T>
Tensor<T> index_select(const Tensor<T>& a, int64_t dim, const Tensor<int64_t>& index) {
  dim = wrap_dim(dim, a.dim(), "index_select");
  FOREDIFF_CHECK(index.dim() == 1, "index_select: index must be 1-D, got shape ", to_string(index.shape()));
  Shape shape = a.shape();
  shape[dim] = index.numel();
  Tensor<T> out(shape);
  const Tensor<int64_t> idx = index.contiguous();
  for (int64_t i = 0; i < idx.numel(); ++i) {
    detail::check_index(idx.data()[i], a.shape(), dim, "index_select");
    Tensor<T> dst = out.narrow(dim, i, 1);
    dst.copy_(a.narrow(dim, idx.data()[i], 1));
  }
  return out;
}

// Backward twin of index_select: adds rows of src into a zero tensor of `shape` at `index` along dim.
template <class T>
Tensor<T> index_add_zeros(const Shape& shape, int64_t dim, const Tensor<int64_t>& index, const Tensor<T>& src) {
  Tensor<T> out(shape);
  const Tensor<int64_t> idx = index.contiguous();
  for (int64_t i = 0; i < idx.numel(); ++i) {
    Tensor<T> dst = out.narrow(dim, idx.data()[i], 1);
    add_inplace_view(dst, src.narrow(dim, i, 1));
  }
  return out;
}

// dst += src elementwise for same-shaped (possibly strided) tensors.
template <class T>
void add_inplace_view(Tensor<T>& dst, const Tensor<T>& src) {
  FOREDIFF_CHECK(dst.shape() == src.shape(), "add_inplace_view: shapes ", to_string(dst.shape()), " and ",
                 to_string(src.shape()), " differ");
  T* d = dst.data();
  const T* s = src.data();
  detail::for_each_strided<2>(dst.shape(), {&dst.strides(), &src.strides()},
                              [&](const std::array<int64_t, 2>& o) { d[o[0]] += s[o[1]]; }, /*parallel=*/false);
}

// torch.gather: out[i][j][k] = a[i][index[i][j][k]][k] for dim 1 (likewise any dim). index has a's
// number of dims and sizes no larger than a's outside dim.
template <class T>
Tensor<T> gather(const Tensor<T>& a, int64_t dim, const Tensor<int64_t>& index) {
  dim = wrap_dim(dim, a.dim(), "gather");
  FOREDIFF_CHECK(index.dim() == a.dim(), "gather: index shape ", to_string(index.shape()),
                 " must have as many dims as the input ", to_string(a.shape()));
  for (int64_t d = 0; d < a.dim(); ++d)
    FOREDIFF_CHECK(d == dim || index.size(d) <= a.size(d), "gather: index shape ", to_string(index.shape()),
                   " is larger than input ", to_string(a.shape()), " in dimension ", d);
  Tensor<T> out(index.shape());
  const T* src = a.data();
  const int64_t* ip = index.data();
  T* o = out.data();
  const int64_t sd = a.stride(dim);
  // Offsets: 0 output, 1 index, 2 input with dim's stride zeroed (the index supplies it).
  Shape a_strides = a.strides();
  a_strides[dim] = 0;
  detail::for_each_strided<3>(index.shape(), {&out.strides(), &index.strides(), &a_strides},
                              [&](const std::array<int64_t, 3>& off) {
                                const int64_t i = ip[off[1]];
                                detail::check_index(i, a.shape(), dim, "gather");
                                o[off[0]] = src[off[2] + i * sd];
                              }, /*parallel=*/false);
  return out;
}

// Backward twin of gather: a zero tensor of `shape` with src scattered-added at index along dim.
template <class T>
Tensor<T> scatter_add_zeros(const Shape& shape, int64_t dim, const Tensor<int64_t>& index, const Tensor<T>& src) {
  Tensor<T> out(shape);
  T* o = out.data();
  const T* s = src.data();
  const int64_t* ip = index.data();
  const int64_t sd = out.stride(dim);
  Shape o_strides = out.strides();
  o_strides[dim] = 0;
  detail::for_each_strided<3>(index.shape(), {&src.strides(), &index.strides(), &o_strides},
                              [&](const std::array<int64_t, 3>& off) { o[off[2] + ip[off[1]] * sd] += s[off[0]]; },
                              /*parallel=*/false);
  return out;
}

}  // namespace forediff
