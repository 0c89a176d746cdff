// The grouped reduction's last group on a rank (train/gradient_reduction.hpp) summed over the ranks
// while its backward pass still runs. The parameters are cut into buckets of whole parameters, from the
// last parameter back (the order a backward pass tends to finish them). Each parameter's gradient-complete
// hook (autograd/variable.hpp) writes the parameter into the tree's pending leaf; once a bucket's
// parameters are all written, the rank's subtree sum for the bucket's part of the buffer is formed
// (PairwiseTreeSum::add_range: the same additions as after the pass) and its allreduce started, buckets
// in order on every rank. After the pass the buckets the pass did not finish, then the flags and the loss
// terms, follow; wait() then leaves in the tree's sum() the same bits as summing after the pass.
#pragma once

#include <algorithm>
#include <cstddef>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/optim/optimizer.hpp"
#include "forediff/train/communicator.hpp"
#include "forediff/train/gradient_reduction.hpp"

namespace forediff {

class OverlappedReduction {
 public:
  OverlappedReduction() = default;
  // A bucket closes once it holds at least `bucket_elements` gradient elements.
  OverlappedReduction(const FlatGradientLayout& layout, size_t bucket_elements) : layout_(layout) {
    const size_t n = layout.parameter_count();
    bucket_of_.assign(n, 0);
    size_t last = n, elements = 0;
    for (size_t i = n; i-- > 0;) {
      bucket_of_[i] = buckets_.size();
      elements += layout.parameter_offset(i + 1) - layout.parameter_offset(i);
      if (elements >= bucket_elements || i == 0) {
        buckets_.push_back({i, last});
        last = i;
        elements = 0;
      }
    }
  }

  // Parameters [first, last) of the layout, in the order their allreduces start.
  struct Bucket {
    size_t first, last;
  };
  const std::vector<Bucket>& buckets() const { return buckets_; }

  // One backward pass of a rank's last group. Made before the pass (the tree's pending leaf zeroed by
  // next_leaf(), `weight` the group's), it hooks the parameters; end_backward() after the pass (the
  // leaf's loss terms written) unhooks them, starts what is left and commits the leaf; wait() before the
  // sum is read. Unhooks when destroyed, should the pass throw.
  class Pass {
   public:
    Pass(OverlappedReduction& plan, NamedParameters<float>& params, double weight, PairwiseTreeSum& tree,
         Communicator& comm)
        : plan_(plan), params_(params), weight_(weight), tree_(tree), comm_(comm) {
      FOREDIFF_CHECK(params.size() == plan.bucket_of_.size() && tree.length() == plan.layout_.length(),
                     "OverlappedReduction: ", params.size(), " parameters and a sum of ", tree.length(),
                     " for a plan of ", plan.bucket_of_.size(), " and ", plan.layout_.length());
      pending_.assign(plan.buckets_.size(), 0);
      for (size_t b = 0; b < plan.buckets_.size(); ++b)
        pending_[b] = plan.buckets_[b].last - plan.buckets_[b].first;
      written_.assign(params.size(), false);
      for (size_t i = 0; i < params.size(); ++i)
        params_[i].second.set_grad_complete_hook([this, i](const Tensor<float>&) { parameter_done(i); });
    }
    ~Pass() { unhook(); }
    Pass(const Pass&) = delete;
    Pass& operator=(const Pass&) = delete;

    // After the backward pass: the parameters it did not reach keep no gradient.
    void end_backward() {
      unhook();
      while (next_ < plan_.buckets_.size()) start_bucket(next_++);
      start(plan_.layout_.gradient_length(), plan_.layout_.length());
      tree_.push_added();
    }
    void wait() {
      for (Communicator::Request r : requests_) comm_.wait(r);
      requests_.clear();
    }

   private:
    void parameter_done(size_t i) {
      FOREDIFF_CHECK(!written_[i], "OverlappedReduction: parameter ", params_[i].first,
                     " completed twice in one backward pass");
      written_[i] = true;
      plan_.layout_.write_parameter(params_, i, weight_, tree_.pending_leaf());
      --pending_[plan_.bucket_of_[i]];
      while (next_ < plan_.buckets_.size() && pending_[next_] == 0) start_bucket(next_++);
      comm_.progress();
    }
    void start_bucket(size_t b) {
      start(plan_.layout_.parameter_offset(plan_.buckets_[b].first),
            plan_.layout_.parameter_offset(plan_.buckets_[b].last));
    }
    void start(size_t lo, size_t hi) {
      double* sum = tree_.add_range(lo, hi);
      requests_.push_back(comm_.start_allreduce_sum(sum + lo, hi - lo));
    }
    void unhook() {
      if (hooked_)
        for (auto& p : params_) p.second.set_grad_complete_hook(nullptr);
      hooked_ = false;
    }

    OverlappedReduction& plan_;
    NamedParameters<float>& params_;
    double weight_;
    PairwiseTreeSum& tree_;
    Communicator& comm_;
    std::vector<size_t> pending_;  // per bucket, its parameters not yet written
    std::vector<bool> written_;
    size_t next_ = 0;  // the next bucket to start
    std::vector<Communicator::Request> requests_;
    bool hooked_ = true;
  };

 private:
  FlatGradientLayout layout_;
  std::vector<Bucket> buckets_;
  std::vector<size_t> bucket_of_;
};

}  // namespace forediff
