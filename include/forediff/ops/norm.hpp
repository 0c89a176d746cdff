// Normalisation kernels on plain tensors: group_norm and layer_norm (torch.nn.functional semantics,
// biased variance) with their backward passes. Statistics are computed two-pass, in double for float,
// one group / row per task in a fixed order (8 interleaved lanes per sum), so results do not depend on the
// thread count.
#pragma once

#include <cmath>
#include <type_traits>
#include <vector>

#include "forediff/core/tensor.hpp"
#include "forediff/ops/reduce.hpp"

namespace forediff {

// Per-group (group_norm, [B * groups]) or per-row (layer_norm, [rows]) mean and 1/sqrt(var + eps),
// kept by the forward pass for the backward.
template <class T>
struct NormStats {
  Tensor<accumulate_t<T>> mean;
  Tensor<accumulate_t<T>> rstd;
};

namespace detail {

// Sums f(i) for i in [0, n) in 8 interleaved lanes (lane i % 8), the lanes then added pairwise in a
// fixed order: a sequential sum is one long dependency chain, the lanes vectorise. The order depends on
// n only, never on the thread count.
template <class A, class F>
A lane_sum(int64_t n, F f) {
  A acc[8] = {A(0), A(0), A(0), A(0), A(0), A(0), A(0), A(0)};
  int64_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int l = 0; l < 8; ++l) acc[l] += f(i + l);
  for (int l = 0; i < n; ++i, ++l) acc[l] += f(i);
  return ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
}

// Mean and 1/sqrt(biased var + eps) of n contiguous values, two-pass, accumulated in A.
template <class T, class A = accumulate_t<T>>
void row_moments(const T* x, int64_t n, double eps, A* mean, A* rstd) {
  const A s = lane_sum<A>(n, [x](int64_t i) { return static_cast<A>(x[i]); });
  const A m = n > 0 ? s / static_cast<A>(n) : A(0);
  A v = lane_sum<A>(n, [x, m](int64_t i) {
    const A d = static_cast<A>(x[i]) - m;
    return d * d;
  });
  v = n > 0 ? v / static_cast<A>(n) : A(0);
  *mean = m;
  *rstd = A(1) / std::sqrt(v + static_cast<A>(eps));
}

template <class T>
void check_affine(const Tensor<T>& p, int64_t C, const char* op, const char* what, const Shape& xs) {
  if (!p.defined()) return;
  FOREDIFF_CHECK(p.dim() == 1 && p.size(0) == C, op, ": ", what, " must be [", C, "] for input ", to_string(xs),
                 ", got ", to_string(p.shape()));
}

}  // namespace detail

// Checks group_norm's operands: x [B, C, ...] with C divisible by groups, weight/bias [C] or undefined.
template <class T>
void check_group_norm_args(const Tensor<T>& x, int64_t groups, const Tensor<T>& weight, const Tensor<T>& bias) {
  const char* op = "group_norm";
  FOREDIFF_CHECK(x.defined(), op, ": input is undefined");
  FOREDIFF_CHECK(x.dim() >= 2, op, ": input must be [batch, channels, ...], got ", to_string(x.shape()));
  FOREDIFF_CHECK(groups > 0, op, ": groups must be positive, got ", groups);
  FOREDIFF_CHECK(x.size(1) % groups == 0, op, ": groups ", groups, " does not divide the ", x.size(1),
                 " channels of input ", to_string(x.shape()));
  detail::check_affine(weight, x.size(1), op, "weight", x.shape());
  detail::check_affine(bias, x.size(1), op, "bias", x.shape());
}

// group_norm as torch.nn.functional.group_norm: x [B, C, *] is normalised over each group of C/groups
// channels and all trailing positions, then y = xhat * weight[c] + bias[c] (either may be undefined).
// Returns a contiguous tensor of x's shape; fills *stats ([B * groups]) when given.
template <class T>
Tensor<T> group_norm(const Tensor<T>& x, int64_t groups, const Tensor<T>& weight = Tensor<T>(),
                     const Tensor<T>& bias = Tensor<T>(), double eps = 1e-5, NormStats<T>* stats = nullptr) {
  using A = accumulate_t<T>;
  check_group_norm_args(x, groups, weight, bias);
  const int64_t B = x.size(0), C = x.size(1), Cg = C / groups;
  const int64_t S = C > 0 ? x.numel() / std::max<int64_t>(1, B * C) : 0, M = Cg * S;
  const Tensor<T> xc = x.contiguous();
  const Tensor<T> wc = weight.defined() ? weight.contiguous() : Tensor<T>();
  const Tensor<T> bc = bias.defined() ? bias.contiguous() : Tensor<T>();
  Tensor<T> out = Tensor<T>::uninitialized(x.shape());  // every row written below
  Tensor<A> mean({B * groups}), rstd({B * groups});
  const T* xp = xc.data();
  T* yp = out.data();
  parallel_for_chunks(B * groups, 1, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      A m, rs;
      detail::row_moments(xp + r * M, M, eps, &m, &rs);
      mean.data()[r] = m;
      rstd.data()[r] = rs;
      const int64_t g = r % groups;
      for (int64_t cl = 0; cl < Cg; ++cl) {
        const int64_t c = g * Cg + cl;
        const A a = rs * (wc.defined() ? static_cast<A>(wc.data()[c]) : A(1));
        const T scale = static_cast<T>(a);
        const T shift = static_cast<T>((bc.defined() ? static_cast<A>(bc.data()[c]) : A(0)) - m * a);
        const T* xs = xp + r * M + cl * S;
        T* ys = yp + r * M + cl * S;
        for (int64_t s = 0; s < S; ++s) ys[s] = xs[s] * scale + shift;
      }
    }
  }, 6.0 * static_cast<double>(x.numel()));
  if (stats) *stats = {mean, rstd};
  return out;
}

// Gradients of group_norm for the cotangent g (x's shape), from the forward's stats. Null outputs are
// skipped; dweight/dbias are [C] (computed whenever asked, even if the forward had no weight/bias).
template <class T>
void group_norm_backward(const Tensor<T>& g, const Tensor<T>& x, int64_t groups, const Tensor<T>& weight,
                         const NormStats<T>& stats, Tensor<T>* dx, Tensor<T>* dweight, Tensor<T>* dbias) {
  using A = accumulate_t<T>;
  const int64_t B = x.size(0), C = x.size(1), Cg = C / groups;
  const int64_t S = C > 0 ? x.numel() / std::max<int64_t>(1, B * C) : 0, M = Cg * S;
  const Tensor<T> xc = x.contiguous(), gc = g.contiguous();
  const Tensor<T> wc = weight.defined() ? weight.contiguous() : Tensor<T>();
  const T* xp = xc.data();
  const T* gp = gc.data();
  const A* mp = stats.mean.data();
  const A* rp = stats.rstd.data();
  // Per (b, c): sum_s g * x and sum_s g, the only reductions the gradients need.
  std::vector<A> sgx(static_cast<size_t>(B * C)), sg(static_cast<size_t>(B * C));
  if (dx) *dx = Tensor<T>(x.shape());
  parallel_for_chunks(B * groups, 1, [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t b = r / groups, g0 = (r % groups) * Cg;
      const A m = mp[r], rs = rp[r];
      A sum1 = 0, sum2 = 0;  // sum of dxhat and of dxhat * (x - mean), dxhat = g * w
      for (int64_t cl = 0; cl < Cg; ++cl) {
        const int64_t c = g0 + cl;
        const T* xs = xp + r * M + cl * S;
        const T* gs = gp + r * M + cl * S;
        A a = 0, d = 0;
        for (int64_t s = 0; s < S; ++s) {
          a += static_cast<A>(gs[s]) * static_cast<A>(xs[s]);
          d += static_cast<A>(gs[s]);
        }
        sgx[b * C + c] = a;
        sg[b * C + c] = d;
        const A w = wc.defined() ? static_cast<A>(wc.data()[c]) : A(1);
        sum1 += w * d;
        sum2 += w * (a - m * d);
      }
      if (!dx) continue;
      // dx = rstd * (dxhat - mean(dxhat) - xhat * mean(dxhat * xhat))
      const A inv_m = M > 0 ? A(1) / static_cast<A>(M) : A(0);
      const A k1 = -rs * rs * rs * sum2 * inv_m;  // times (x - mean)
      const A k0 = -rs * sum1 * inv_m;
      T* dxp = dx->data();
      for (int64_t cl = 0; cl < Cg; ++cl) {
        const int64_t c = g0 + cl;
        const A a = rs * (wc.defined() ? static_cast<A>(wc.data()[c]) : A(1));
        const T* xs = xp + r * M + cl * S;
        const T* gs = gp + r * M + cl * S;
        T* ds = dxp + r * M + cl * S;
        for (int64_t s = 0; s < S; ++s)
          ds[s] = static_cast<T>(a * static_cast<A>(gs[s]) + k1 * (static_cast<A>(xs[s]) - m) + k0);
      }
    }
  }, 6.0 * static_cast<double>(x.numel()));
  if (dweight) *dweight = Tensor<T>({C});
  if (dbias) *dbias = Tensor<T>({C});
  if (!dweight && !dbias) return;
  parallel_for_chunks(C, 64, [&](int64_t c0, int64_t c1) {
    for (int64_t c = c0; c < c1; ++c) {
      A w = 0, bsum = 0;
      for (int64_t b = 0; b < B; ++b) {
        const int64_t r = b * groups + c / Cg;
        w += (sgx[b * C + c] - mp[r] * sg[b * C + c]) * rp[r];
        bsum += sg[b * C + c];
      }
      if (dweight) dweight->data()[c] = static_cast<T>(w);
      if (dbias) dbias->data()[c] = static_cast<T>(bsum);
    }
  }, static_cast<double>(B) * static_cast<double>(C));
}

// Checks layer_norm's operands: the trailing dims of x equal normalized_shape; weight/bias have that
// shape or are undefined.
template <class T>
void check_layer_norm_args(const Tensor<T>& x, const Shape& normalized_shape, const Tensor<T>& weight,
                           const Tensor<T>& bias) {
  const char* op = "layer_norm";
  FOREDIFF_CHECK(x.defined(), op, ": input is undefined");
  const int64_t n = static_cast<int64_t>(normalized_shape.size());
  FOREDIFF_CHECK(n >= 1 && n <= x.dim(), op, ": normalized_shape ", to_string(normalized_shape),
                 " must name 1 to ", x.dim(), " trailing dims of input ", to_string(x.shape()));
  const Shape tail(x.shape().end() - n, x.shape().end());
  FOREDIFF_CHECK(tail == normalized_shape, op, ": input ", to_string(x.shape()), " does not end in normalized_shape ",
                 to_string(normalized_shape));
  if (weight.defined())
    FOREDIFF_CHECK(weight.shape() == normalized_shape, op, ": weight must be ", to_string(normalized_shape), ", got ",
                   to_string(weight.shape()));
  if (bias.defined())
    FOREDIFF_CHECK(bias.shape() == normalized_shape, op, ": bias must be ", to_string(normalized_shape), ", got ",
                   to_string(bias.shape()));
}

// The normalized_shape made of the last ndim dims of x.
inline Shape trailing_shape(const Shape& x, int64_t ndim, const char* op) {
  FOREDIFF_CHECK(ndim >= 1 && ndim <= static_cast<int64_t>(x.size()), op, ": cannot normalise over the last ", ndim,
                 " dims of input ", to_string(x));
  return Shape(x.end() - ndim, x.end());
}

// layer_norm as torch.nn.functional.layer_norm: each row of the trailing normalized_shape dims is
// normalised, then y = xhat * weight + bias (elementwise over normalized_shape; either may be undefined).
template <class T>
Tensor<T> layer_norm(const Tensor<T>& x, const Shape& normalized_shape, const Tensor<T>& weight = Tensor<T>(),
                     const Tensor<T>& bias = Tensor<T>(), double eps = 1e-5, NormStats<T>* stats = nullptr) {
  using A = accumulate_t<T>;
  check_layer_norm_args(x, normalized_shape, weight, bias);
  const int64_t N = shape_numel(normalized_shape), R = N > 0 ? x.numel() / N : 0;
  const Tensor<T> xc = x.contiguous();
  const Tensor<T> wc = weight.defined() ? weight.contiguous() : Tensor<T>();
  const Tensor<T> bc = bias.defined() ? bias.contiguous() : Tensor<T>();
  Tensor<T> out = Tensor<T>::uninitialized(x.shape());  // every row written below
  Tensor<A> mean({R}), rstd({R});
  const T* xp = xc.data();
  T* yp = out.data();
  const T* wp = wc.defined() ? wc.data() : nullptr;
  const T* bp = bc.defined() ? bc.data() : nullptr;
  parallel_for_chunks(R, std::max<int64_t>(1, 4096 / std::max<int64_t>(1, N)), [&](int64_t r0, int64_t r1) {
    for (int64_t r = r0; r < r1; ++r) {
      A m, rs;
      detail::row_moments(xp + r * N, N, eps, &m, &rs);
      mean.data()[r] = m;
      rstd.data()[r] = rs;
      const T tm = static_cast<T>(m), trs = static_cast<T>(rs);
      const T* xs = xp + r * N;
      T* ys = yp + r * N;
      for (int64_t j = 0; j < N; ++j) {
        T v = (xs[j] - tm) * trs;
        if (wp) v *= wp[j];
        if (bp) v += bp[j];
        ys[j] = v;
      }
    }
  }, 6.0 * static_cast<double>(x.numel()));
  if (stats) *stats = {mean, rstd};
  return out;
}

template <class T, class I, std::enable_if_t<std::is_integral_v<I>, int> = 0>
Tensor<T> layer_norm(const Tensor<T>& x, I normalized_ndim, const Tensor<T>& weight = Tensor<T>(),
                     const Tensor<T>& bias = Tensor<T>(), double eps = 1e-5, NormStats<T>* stats = nullptr) {
  return layer_norm(x, trailing_shape(x.shape(), static_cast<int64_t>(normalized_ndim), "layer_norm"), weight, bias,
                    eps, stats);
}

// Gradients of layer_norm for the cotangent g (x's shape). dweight/dbias get normalized_shape.
template <class T>
void layer_norm_backward(const Tensor<T>& g, const Tensor<T>& x, const Shape& normalized_shape,
                         const Tensor<T>& weight, const NormStats<T>& stats, Tensor<T>* dx, Tensor<T>* dweight,
                         Tensor<T>* dbias) {
  using A = accumulate_t<T>;
  const int64_t N = shape_numel(normalized_shape), R = N > 0 ? x.numel() / N : 0;
  const Tensor<T> xc = x.contiguous(), gc = g.contiguous();
  const Tensor<T> wc = weight.defined() ? weight.contiguous() : Tensor<T>();
  const T* xp = xc.data();
  const T* gp = gc.data();
  const T* wp = wc.defined() ? wc.data() : nullptr;
  const A* mp = stats.mean.data();
  const A* rp = stats.rstd.data();
  // One pass over fixed blocks of rows: each block writes its rows of dx and its own partial sums for
  // dweight / dbias, which are then added block by block in order. Blocks depend on N only, so the
  // result does not depend on the thread count.
  const int64_t rb = std::max<int64_t>(1, 65536 / std::max<int64_t>(1, N));
  const int64_t nblocks = (R + rb - 1) / rb;
  const bool want_affine = dweight || dbias;
  std::vector<A> pw(want_affine ? static_cast<size_t>(nblocks * N) : 0, A(0));
  std::vector<A> pb(want_affine ? static_cast<size_t>(nblocks * N) : 0, A(0));
  if (dx) *dx = Tensor<T>::uninitialized(x.shape());  // every row written below
  T* dxp = dx ? dx->data() : nullptr;
  const A inv_n = A(1) / static_cast<A>(std::max<int64_t>(1, N));
  parallel_for_chunks(nblocks, 1, [&](int64_t b0, int64_t b1) {
    for (int64_t blk = b0; blk < b1; ++blk) {
      A* w = want_affine ? pw.data() + blk * N : nullptr;
      A* bs = want_affine ? pb.data() + blk * N : nullptr;
      const int64_t r_end = std::min(R, (blk + 1) * rb);
      for (int64_t r = blk * rb; r < r_end; ++r) {
        const T* xs = xp + r * N;
        const T* gs = gp + r * N;
        const A m = mp[r], rs = rp[r];
        if (want_affine) {
          for (int64_t j = 0; j < N; ++j) {
            const A gv = static_cast<A>(gs[j]);
            w[j] += gv * (static_cast<A>(xs[j]) - m) * rs;
            bs[j] += gv;
          }
        }
        if (!dxp) continue;
        // sum of dxhat, and of dxhat * xhat / rstd
        const A sum1 = wp ? detail::lane_sum<A>(N, [gs, wp](int64_t j) {
          return static_cast<A>(gs[j]) * static_cast<A>(wp[j]);
        })
                          : detail::lane_sum<A>(N, [gs](int64_t j) { return static_cast<A>(gs[j]); });
        const A sum2 = wp ? detail::lane_sum<A>(N, [gs, wp, xs, m](int64_t j) {
          return static_cast<A>(gs[j]) * static_cast<A>(wp[j]) * (static_cast<A>(xs[j]) - m);
        })
                          : detail::lane_sum<A>(N, [gs, xs, m](int64_t j) {
          return static_cast<A>(gs[j]) * (static_cast<A>(xs[j]) - m);
        });
        const A k1 = -rs * rs * rs * sum2 * inv_n, k0 = -rs * sum1 * inv_n;
        T* ds = dxp + r * N;
        for (int64_t j = 0; j < N; ++j) {
          const A dh = static_cast<A>(gs[j]) * (wp ? static_cast<A>(wp[j]) : A(1));
          ds[j] = static_cast<T>(rs * dh + k1 * (static_cast<A>(xs[j]) - m) + k0);
        }
      }
    }
  }, 8.0 * static_cast<double>(R) * static_cast<double>(N));
  if (!want_affine) return;
  if (dweight) *dweight = Tensor<T>(normalized_shape);
  if (dbias) *dbias = Tensor<T>(normalized_shape);
  for (int64_t j = 0; j < N; ++j) {
    A w = 0, b = 0;
    for (int64_t blk = 0; blk < nblocks; ++blk) {
      w += pw[static_cast<size_t>(blk * N + j)];
      b += pb[static_cast<size_t>(blk * N + j)];
    }
    if (dweight) dweight->data()[j] = static_cast<T>(w);
    if (dbias) dbias->data()[j] = static_cast<T>(b);
  }
}

}  // namespace forediff
