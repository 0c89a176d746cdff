// The reduction behind data-parallel training whose result does not depend on the process count: a
// global batch is cut into G reduction groups (G a power of two, fixed by the configuration), each
// group's gradient (of its mean loss, weighted by its share of the batch) is flattened into one buffer
// of doubles, and the G buffers are summed as one balanced binary tree in group order. With K processes
// (K a power of two, at most G) rank r computes groups [r G / K, (r + 1) G / K) and sums them as that
// tree's subtree; the communicator's allreduce_sum (train/communicator.hpp) adds the K subtrees as the
// tree's top levels. So one process computing all G groups in turn gets the same bits as any K.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/optim/optimizer.hpp"
#include "forediff/train/communicator.hpp"

namespace forediff {

// The first sample of group g of a batch of m in `groups` (ceil(g m / groups)): group 0 is never empty.
inline int64_t reduction_group_begin(int64_t g, int64_t m, int64_t groups) {
  return (g * m + groups - 1) / groups;
}

// The groups [first, last) a rank computes.
inline std::pair<int64_t, int64_t> rank_reduction_groups(int rank, int size, int64_t groups) {
  FOREDIFF_CHECK(is_power_of_two(size) && is_power_of_two(groups) && size <= groups,
                 "reduction groups: ", size, " processes and ", groups,
                 " groups; both must be powers of two, the processes at most the groups");
  const int64_t per = groups / size;
  return {rank * per, (rank + 1) * per};
}

// Sums leaves, pushed in order, as a balanced binary tree (leaf count a power of two): a subtree is
// merged with its left neighbour as soon as both hold as many leaves. Buffers are kept for the next
// step, so a step allocates nothing once the first is done.
class PairwiseTreeSum {
 public:
  explicit PairwiseTreeSum(size_t length = 0) : length_(length) {}

  size_t length() const { return length_; }

  // A zeroed buffer for the next leaf, filled by the caller, then committed by push().
  std::vector<double>& next_leaf() {
    if (spare_.empty()) spare_.emplace_back();
    std::vector<double>& leaf = spare_.back();
    leaf.assign(length_, 0.0);
    return leaf;
  }
  // The leaf next_leaf() gave, not yet pushed.
  std::vector<double>& pending_leaf() {
    FOREDIFF_CHECK(!spare_.empty() && spare_.back().size() == length_, "PairwiseTreeSum: no pending leaf");
    return spare_.back();
  }
  void push() {
    add_range(0, length_);
    push_added();
  }

  // push() in parts, for a leaf that fills in piece by piece: add_range(lo, hi) forms in [lo, hi) the
  // sums push() forms there (the same additions in the same order) and returns the buffer they end in,
  // which is sum()'s when this leaf completes the tree; push_added() then commits the leaf once disjoint
  // ranges have covered it.
  double* add_range(size_t lo, size_t hi) {
    FOREDIFF_CHECK(!spare_.empty() && spare_.back().size() == length_ && lo <= hi && hi <= length_,
                   "PairwiseTreeSum::add_range: [", lo, ", ", hi, ") of a leaf of ", length_, ", or no leaf");
    double* right = spare_.back().data();
    int64_t leaves = 1;
    for (size_t j = stack_.size(); j-- > 0 && stack_[j].leaves == leaves; leaves *= 2) {
      double* left = stack_[j].sum.data();
      add_into(left + lo, right + lo, static_cast<int64_t>(hi - lo));
      right = left;
    }
    added_ += hi - lo;
    return right;
  }
  void push_added() {
    FOREDIFF_CHECK(!spare_.empty() && spare_.back().size() == length_ && added_ == length_,
                   "PairwiseTreeSum::push_added: ", added_, " of the leaf's ", length_, " elements added");
    added_ = 0;
    stack_.push_back({1, std::move(spare_.back())});
    spare_.pop_back();
    while (stack_.size() >= 2 && stack_[stack_.size() - 1].leaves == stack_[stack_.size() - 2].leaves) {
      stack_[stack_.size() - 2].leaves *= 2;
      spare_.push_back(std::move(stack_.back().sum));
      stack_.pop_back();
    }
  }

  // The sum of the leaves pushed since the last reset(); their count must be a power of two.
  std::vector<double>& sum() {
    FOREDIFF_CHECK(stack_.size() == 1, "PairwiseTreeSum::sum: ", stack_.size(),
                   " subtrees left; the leaf count must be a power of two");
    return stack_.back().sum;
  }
  void reset() {
    for (Subtree& s : stack_) spare_.push_back(std::move(s.sum));
    stack_.clear();
    added_ = 0;
  }

  // a[k] = a[k] + b[k]: a lone addition (no multiply for the compiler to fuse it with), so a sum of two
  // subtrees has the same bits wherever it is formed.
  static void add_into(double* ap, const double* bp, int64_t n) {
#pragma omp parallel for schedule(static) if (n > (int64_t(1) << 16))
    for (int64_t k = 0; k < n; ++k) ap[k] = ap[k] + bp[k];
  }

 private:
  struct Subtree {
    int64_t leaves;
    std::vector<double> sum;
  };
  size_t length_;
  size_t added_ = 0;  // of the pending leaf, by add_range
  std::vector<Subtree> stack_;
  std::vector<std::vector<double>> spare_;
};

// Where each parameter's gradient lies in the flat buffer: the parameters in order, then one flag per
// parameter (whether its gradient is defined), then `extras` scalars (the loss terms).
class FlatGradientLayout {
 public:
  FlatGradientLayout() = default;
  FlatGradientLayout(const NamedParameters<float>& params, size_t extras) {
    size_t at = 0;
    for (const auto& [n, p] : params) {
      offsets_.push_back(at);
      at += static_cast<size_t>(p.value().numel());
    }
    flags_ = at;
    extras_ = at + params.size();
    length_ = extras_ + extras;
  }

  size_t length() const { return length_; }
  size_t gradient_length() const { return flags_; }
  size_t extras_offset() const { return extras_; }

  // One group's leaf: weight * gradient of every parameter (zero where undefined) and its flag.
  void write_leaf(const NamedParameters<float>& params, double weight, std::vector<double>& leaf) const {
    check(params, leaf, "FlatGradientLayout::write_leaf");
    for (size_t i = 0; i < params.size(); ++i) write_parameter(params, i, weight, leaf);
  }
  // Parameter i's part of write_leaf (for a leaf written as the parameters' gradients complete).
  void write_parameter(const NamedParameters<float>& params, size_t i, double weight,
                       std::vector<double>& leaf) const {
    const Variable<float>& p = params[i].second;
    if (!p.grad().defined()) return;
    detail::check_param_grad(params[i].first, p, "FlatGradientLayout::write_leaf");
    const Tensor<float> g = detail::contiguous_grad(p);
    const float* gp = g.data();
    double* out = leaf.data() + offsets_[i];
    const int64_t n = g.numel();
    for (int64_t k = 0; k < n; ++k) out[k] = weight * static_cast<double>(gp[k]);
    leaf[flags_ + i] = 1.0;
  }

  size_t parameter_count() const { return offsets_.size(); }
  // Where parameter i's gradient starts (i = parameter_count(): where the flags start).
  size_t parameter_offset(size_t i) const { return i < offsets_.size() ? offsets_[i] : flags_; }

  // Sets every parameter's gradient from a summed buffer (rounded to float); a parameter that no group
  // gave a gradient keeps none, as after a single backward.
  void read_gradients(const std::vector<double>& sum, NamedParameters<float>& params) const {
    check(params, sum, "FlatGradientLayout::read_gradients");
    for (size_t i = 0; i < params.size(); ++i) {
      Variable<float> p = params[i].second;
      if (sum[flags_ + i] == 0) {
        p.zero_grad();
        continue;
      }
      Tensor<float> g(p.value().shape());
      float* gp = g.data();
      const double* in = sum.data() + offsets_[i];
      const int64_t n = g.numel();
      for (int64_t k = 0; k < n; ++k) gp[k] = static_cast<float>(in[k]);
      p.grad() = g;
    }
  }

 private:
  void check(const NamedParameters<float>& params, const std::vector<double>& buffer, const char* op) const {
    FOREDIFF_CHECK(params.size() == offsets_.size() && buffer.size() == length_, op, ": ", params.size(),
                   " parameters and a buffer of ", buffer.size(), " for a layout of ", offsets_.size(),
                   " and ", length_);
  }

  std::vector<size_t> offsets_;
  size_t flags_ = 0, extras_ = 0, length_ = 0;
};

}  // namespace forediff
