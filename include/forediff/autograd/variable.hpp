// Variable<T>: a tensor value with an optional gradient record, the unit of reverse-mode autograd.
// A Variable is shared data (value, grad, requires_grad) plus, for op results, the inputs and a
// backward closure. backward() walks the records in reverse topological order and frees them as it
// goes (unless the graph is retained). Broadcasting is undone in one place: accumulate_grad reduces
// every incoming gradient to the variable's shape. A leaf may carry a hook that backward() calls once
// per pass as soon as the leaf's gradient is final (data-parallel training starts summing a parameter's
// gradient over the processes while the rest of the pass still runs).
#pragma once

#include <functional>
#include <memory>
#include <string>
#include <unordered_map>
#include <unordered_set>
#include <utility>
#include <vector>

#include "forediff/core/tensor.hpp"
#include "forediff/ops/elementwise.hpp"
#include "forediff/ops/reduce.hpp"

namespace forediff {

// ---- gradient mode ----
namespace detail {
inline bool& grad_mode_enabled() {
  thread_local bool enabled = true;
  return enabled;
}
}  // namespace detail

inline bool is_grad_enabled() { return detail::grad_mode_enabled(); }

// Disables recording of gradients on this thread for its scope (inference, EMA updates, optimisers).
class NoGradGuard {
 public:
  NoGradGuard() : previous_(detail::grad_mode_enabled()) { detail::grad_mode_enabled() = false; }
  ~NoGradGuard() { detail::grad_mode_enabled() = previous_; }
  NoGradGuard(const NoGradGuard&) = delete;
  NoGradGuard& operator=(const NoGradGuard&) = delete;

 private:
  bool previous_;
};

template <class T>
class Variable;

template <class T>
struct VariableNode;

// What a backward closure writes: one gradient per input, for the inputs that need one.
template <class T>
class GradientSink {
 public:
  explicit GradientSink(VariableNode<T>& node) : node_(node) {}
  bool needs(size_t input) const;
  // Adds g (any shape broadcastable to the input's) to input's gradient. Passing a gradient the closure
  // no longer needs as an rvalue (a temporary, or std::move of a local) lets the first gradient of an
  // input be taken over without a copy.
  void add(size_t input, const Tensor<T>& g);
  void add(size_t input, Tensor<T>&& g);

 private:
  VariableNode<T>& node_;
};

template <class T>
using BackwardFn = std::function<void(const Tensor<T>& grad_output, GradientSink<T>& sink)>;

// Called with a leaf's gradient (undefined when the pass gave it none) once no later step of the pass can
// add to it.
template <class T>
using GradCompleteHook = std::function<void(const Tensor<T>& grad)>;

template <class T>
struct VariableNode {
  Tensor<T> value;
  Tensor<T> grad;  // undefined until a gradient arrives
  bool requires_grad = false;
  std::vector<std::shared_ptr<VariableNode<T>>> inputs;  // empty for leaves
  BackwardFn<T> backward;                                // empty for leaves
  const char* op = "leaf";
  bool is_result = false;  // produced by an op (not a leaf), even after its record is released
  GradCompleteHook<T> grad_complete_hook;  // leaves only; empty unless set

  bool is_leaf() const { return !is_result; }

  // The one place where broadcast gradients are reduced to this variable's shape.
  void accumulate_grad(Tensor<T> g) {
    if (!requires_grad) return;
    Tensor<T> reduced = g.shape() == value.shape() ? std::move(g) : sum_to(g, value.shape());
    if (!grad.defined()) {
      // Take ownership when nobody else holds the buffer; otherwise copy so that later in-place
      // accumulation cannot alias someone else's data.
      grad = (reduced.is_contiguous() && reduced.storage_is_unique() && reduced.offset() == 0 &&
              reduced.storage()->size() == reduced.numel())
                 ? reduced
                 : reduced.clone();
    } else {
      add_(grad, reduced);
    }
  }
};

template <class T>
bool GradientSink<T>::needs(size_t input) const {
  return input < node_.inputs.size() && node_.inputs[input] && node_.inputs[input]->requires_grad;
}

template <class T>
void GradientSink<T>::add(size_t input, const Tensor<T>& g) {
  if (needs(input)) node_.inputs[input]->accumulate_grad(g);
}

template <class T>
void GradientSink<T>::add(size_t input, Tensor<T>&& g) {
  if (needs(input)) node_.inputs[input]->accumulate_grad(std::move(g));
}

namespace detail {
// For backward's nodes in topological order (inputs first): per node, the hooked leaves among its inputs
// that no node processed after it (earlier in `order`) consumes, each once, in input order.
template <class T>
std::vector<std::vector<VariableNode<T>*>> leaves_finished_by(
    const std::vector<std::shared_ptr<VariableNode<T>>>& order) {
  std::unordered_map<VariableNode<T>*, size_t> last_consumer;  // the lowest index: backward runs downwards
  for (size_t i = 0; i < order.size(); ++i)
    for (const auto& in : order[i]->inputs)
      if (in->is_leaf() && in->requires_grad && in->grad_complete_hook) last_consumer.emplace(in.get(), i);
  std::vector<std::vector<VariableNode<T>*>> finished(order.size());
  for (size_t i = 0; i < order.size(); ++i)
    for (const auto& in : order[i]->inputs) {
      auto it = last_consumer.find(in.get());
      if (it == last_consumer.end() || it->second != i) continue;
      finished[i].push_back(in.get());
      last_consumer.erase(it);  // a leaf that is the node's input twice is called once
    }
  return finished;
}
}  // namespace detail

template <class T>
class Variable {
 public:
  using value_type = T;

  Variable() : node_(std::make_shared<VariableNode<T>>()) {}
  explicit Variable(Tensor<T> value, bool requires_grad = false) : node_(std::make_shared<VariableNode<T>>()) {
    node_->value = std::move(value);
    node_->requires_grad = requires_grad;
  }

  // The result of an op: records inputs and the backward closure when gradients are wanted.
  static Variable from_op(Tensor<T> value, const std::vector<Variable>& inputs, BackwardFn<T> backward,
                          const char* op) {
    Variable out(std::move(value));
    if (!is_grad_enabled()) return out;
    bool any = false;
    for (const auto& in : inputs) any = any || in.requires_grad();
    if (!any) return out;
    out.node_->requires_grad = true;
    out.node_->op = op;
    out.node_->is_result = true;
    for (const auto& in : inputs) out.node_->inputs.push_back(in.node_);
    out.node_->backward = std::move(backward);
    return out;
  }

  const Tensor<T>& value() const { return node_->value; }
  Tensor<T>& value() { return node_->value; }
  const Tensor<T>& grad() const { return node_->grad; }
  Tensor<T>& grad() { return node_->grad; }
  const Shape& shape() const { return node_->value.shape(); }
  int64_t dim() const { return node_->value.dim(); }
  int64_t size(int64_t d) const { return node_->value.size(d); }
  int64_t numel() const { return node_->value.numel(); }
  bool requires_grad() const { return node_->requires_grad; }
  bool is_leaf() const { return node_->is_leaf(); }
  const char* op_name() const { return node_->op; }

  // Only leaves may change requires_grad (results get theirs from their inputs).
  Variable& set_requires_grad(bool r) {
    FOREDIFF_CHECK(node_->is_leaf(), "set_requires_grad: only leaf variables can change requires_grad (this is the "
                   "result of ", node_->op, ")");
    node_->requires_grad = r;
    return *this;
  }
  void zero_grad() { node_->grad = Tensor<T>(); }
  // Sets (or, with an empty function, removes) the hook backward() calls once per pass that reaches this
  // leaf, right after the pass's last contribution to its gradient: hooked leaves are called in the
  // order the pass finishes them (the same for the same graph), several finished by one op in that op's
  // input order, and a leaf the pass does not reach is not called.
  Variable& set_grad_complete_hook(GradCompleteHook<T> hook) {
    FOREDIFF_CHECK(node_->is_leaf(), "set_grad_complete_hook: only leaf variables have a final gradient "
                   "(this is the result of ", node_->op, ")");
    node_->grad_complete_hook = std::move(hook);
    return *this;
  }
  // The same value, cut from the graph.
  Variable detach() const { return Variable(node_->value, false); }

  // Reverse-mode pass from this variable. With no cotangent the variable must hold one element (the
  // gradient seed is 1). Gradients accumulate into leaves' grad(); the graph is freed unless retained.
  void backward(const Tensor<T>& cotangent = Tensor<T>(), bool retain_graph = false) const;

  const std::shared_ptr<VariableNode<T>>& node() const { return node_; }

 private:
  std::shared_ptr<VariableNode<T>> node_;
};

template <class T>
void Variable<T>::backward(const Tensor<T>& cotangent, bool retain_graph) const {
  FOREDIFF_CHECK(node_->is_leaf() || node_->backward, "backward: the graph of '", node_->op,
                 "' was already freed by an earlier backward; pass retain_graph = true to go through it twice");
  FOREDIFF_CHECK(node_->requires_grad, "backward: the variable does not require grad (no input requires grad, or "
                 "it was computed under NoGradGuard)");
  Tensor<T> seed;
  if (cotangent.defined()) {
    FOREDIFF_CHECK(cotangent.shape() == shape(), "backward: cotangent shape ", to_string(cotangent.shape()),
                   " differs from the variable's shape ", to_string(shape()));
    seed = cotangent.clone();
  } else {
    FOREDIFF_CHECK(numel() == 1, "backward: a cotangent is needed for a variable of shape ", to_string(shape()),
                   " (only single-element variables have an implied gradient of 1)");
    seed = Tensor<T>::ones(shape());
  }
  // Topological order by iterative depth-first search over nodes that require grad.
  // `order` owns the nodes: releasing a record below may drop the last other reference to its inputs.
  std::vector<std::shared_ptr<VariableNode<T>>> order;
  std::unordered_set<VariableNode<T>*> visited;
  std::vector<std::pair<std::shared_ptr<VariableNode<T>>, size_t>> stack{{node_, 0}};
  visited.insert(node_.get());
  bool hooked_leaves = false;
  while (!stack.empty()) {
    auto& [n, next] = stack.back();
    if (next < n->inputs.size()) {
      std::shared_ptr<VariableNode<T>> child = n->inputs[next++];
      if (child->is_leaf())
        hooked_leaves = hooked_leaves || (child->requires_grad && child->grad_complete_hook);
      if (child->requires_grad && !child->is_leaf() && visited.insert(child.get()).second) {
        FOREDIFF_CHECK(child->backward, "backward: the graph through '", child->op, "' was already freed by an "
                       "earlier backward; pass retain_graph = true to the first call to go through it twice");
        stack.push_back({std::move(child), 0});
      }
    } else {
      order.push_back(std::move(n));
      stack.pop_back();
    }
  }
  // With hooked leaves: finished[i], the hooked leaves whose last consumer is order[i].
  const std::vector<std::vector<VariableNode<T>*>> finished =
      hooked_leaves ? detail::leaves_finished_by(order) : std::vector<std::vector<VariableNode<T>*>>();
  // The root is not a leaf's gradient: clear what an earlier retained pass may have left.
  if (!node_->is_leaf()) node_->grad = Tensor<T>();
  node_->accumulate_grad(std::move(seed));
  for (size_t i = order.size(); i-- > 0;) {
    VariableNode<T>* n = order[i].get();
    if (n->is_leaf()) {  // a leaf root: its grad is the seed
      if (n->grad_complete_hook) n->grad_complete_hook(n->grad);
      continue;
    }
    if (n->grad.defined()) {
      GradientSink<T> sink(*n);
      n->backward(n->grad, sink);
    }
    if (hooked_leaves)
      for (VariableNode<T>* leaf : finished[i]) leaf->grad_complete_hook(leaf->grad);
    n->grad = Tensor<T>();  // intermediate gradients are not kept
    if (!retain_graph) {
      n->backward = nullptr;
      n->inputs.clear();  // frees the graph (and the tensors closures kept) as the pass goes
    }
  }
}

}  // namespace forediff
