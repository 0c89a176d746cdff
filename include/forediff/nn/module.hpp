// Module<T>: the base of every network piece. Parameters, buffers and child modules are registered
// by name in insertion order, so named_parameters() and state_dict() yield exactly the dotted names of
// the PyTorch twin (the interchange contract for checkpoints).
#pragma once

#include <functional>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "forediff/autograd/variable.hpp"
#include "forediff/core/tensor.hpp"

namespace forediff {

template <class T>
using StateDict = std::map<std::string, Tensor<T>>;

template <class T>
class Module {
 public:
  virtual ~Module() = default;
  Module() = default;
  Module(const Module&) = delete;
  Module& operator=(const Module&) = delete;

  // A short type name for messages ("Linear", "ConditionalUnet1D").
  virtual std::string type_name() const = 0;

  // A deep copy: same structure and hyper-parameters, its own copies of every parameter and buffer.
  virtual std::shared_ptr<Module<T>> clone() const {
    fail(type_name(), ": clone() is not implemented for this module type");
  }

  // ---- registration ----
  // Returns a handle sharing the registered variable (assigning its value() updates the module).
  Variable<T> register_parameter(const std::string& name, Tensor<T> value) {
    check_new_name(name);
    parameters_.emplace_back(name, Variable<T>(std::move(value), /*requires_grad=*/true));
    return parameters_.back().second;
  }
  // Returns a tensor sharing the buffer's storage; loaders write buffers in place (copy_), so a module
  // may keep this handle.
  Tensor<T> register_buffer(const std::string& name, Tensor<T> value) {
    check_new_name(name);
    buffers_.emplace_back(name, std::move(value));
    return buffers_.back().second;
  }
  template <class M>
  std::shared_ptr<M> register_module(const std::string& name, std::shared_ptr<M> module) {
    check_new_name(name);
    FOREDIFF_CHECK(module != nullptr, type_name(), ": register_module('", name, "') got a null module");
    children_.emplace_back(name, module);
    return module;
  }

  // ---- traversal (recursive, insertion order, PyTorch's dotted names) ----
  std::vector<std::pair<std::string, Variable<T>>> named_parameters(const std::string& prefix = "") const {
    std::vector<std::pair<std::string, Variable<T>>> out;
    visit([&](const std::string& p, const Module& m) {
      for (const auto& [n, v] : m.parameters_) out.emplace_back(p + n, v);
    }, prefix);
    return out;
  }
  std::vector<Variable<T>> parameters() const {
    std::vector<Variable<T>> out;
    for (auto& [n, v] : named_parameters()) out.push_back(v);
    return out;
  }
  // Pointers to the modules' buffer slots (loaders write into them in place).
  std::vector<std::pair<std::string, Tensor<T>*>> named_buffers(const std::string& prefix = "") {
    std::vector<std::pair<std::string, Tensor<T>*>> out;
    visit_mutable([&](const std::string& p, Module& m) {
      for (auto& [n, b] : m.buffers_) out.emplace_back(p + n, &b);
    }, prefix);
    return out;
  }
  std::vector<std::pair<std::string, std::shared_ptr<Module<T>>>> named_children() const { return children_; }
  std::shared_ptr<Module<T>> child(const std::string& name) const {
    for (const auto& [n, c] : children_)
      if (n == name) return c;
    fail(type_name(), ": no child module named '", name, "'");
  }

  // Parameters and buffers by dotted name, values shared (not copied).
  StateDict<T> state_dict() const {
    StateDict<T> out;
    for (const auto& [n, v] : named_parameters()) out.emplace(n, v.value());
    visit([&](const std::string& p, const Module& m) {
      for (const auto& [n, b] : m.buffers_) out.emplace(p + n, b);
    }, "");
    return out;
  }

  int64_t parameter_count() const {
    int64_t n = 0;
    for (const auto& [name, v] : named_parameters()) n += v.numel();
    return n;
  }
  void zero_grad() {
    for (auto& [n, v] : named_parameters()) v.zero_grad();
  }

  // ---- mode ----
  void train(bool on = true) {
    visit_mutable([on](const std::string&, Module& m) { m.training_ = on; }, "");
  }
  void eval() { train(false); }
  bool is_training() const { return training_; }

  // Copies every parameter and buffer value, and every submodule's training mode, from a module of the
  // same structure (names and shapes must match exactly). Used by clone() and by EMA.
  void copy_state_from(const Module& other) {
    std::vector<Module*> mine_modules;
    std::vector<const Module*> their_modules;
    visit_mutable([&](const std::string&, Module& m) { mine_modules.push_back(&m); }, "");
    other.visit([&](const std::string&, const Module& m) { their_modules.push_back(&m); }, "");
    FOREDIFF_CHECK(mine_modules.size() == their_modules.size(), type_name(), ": copy_state_from: ",
                   mine_modules.size(), " vs ", their_modules.size(), " modules");
    for (size_t i = 0; i < mine_modules.size(); ++i) mine_modules[i]->training_ = their_modules[i]->training_;
    const auto mine = named_parameters();
    const auto theirs = other.named_parameters();
    FOREDIFF_CHECK(mine.size() == theirs.size(), type_name(), ": copy_state_from: ", mine.size(), " vs ",
                   theirs.size(), " parameters");
    for (size_t i = 0; i < mine.size(); ++i) {
      FOREDIFF_CHECK(mine[i].first == theirs[i].first && mine[i].second.shape() == theirs[i].second.shape(),
                     type_name(), ": copy_state_from: parameter '", mine[i].first, "' ",
                     to_string(mine[i].second.shape()), " does not match '", theirs[i].first, "' ",
                     to_string(theirs[i].second.shape()));
      Variable<T> dst = mine[i].second;
      dst.value() = theirs[i].second.value().clone();
    }
    auto my_buffers = named_buffers();
    auto their_buffers = const_cast<Module&>(other).named_buffers();
    FOREDIFF_CHECK(my_buffers.size() == their_buffers.size(), type_name(), ": copy_state_from: buffer count differs");
    for (size_t i = 0; i < my_buffers.size(); ++i) {
      FOREDIFF_CHECK(my_buffers[i].second->shape() == their_buffers[i].second->shape(), type_name(),
                     ": copy_state_from: buffer '", my_buffers[i].first, "' shape differs");
      my_buffers[i].second->copy_(*their_buffers[i].second);
    }
  }

 protected:
  void check_new_name(const std::string& name) const {
    FOREDIFF_CHECK(!name.empty() && name.find('.') == std::string::npos, type_name(), ": invalid name '", name,
                   "' (names are non-empty and contain no '.')");
    for (const auto& [n, v] : parameters_) FOREDIFF_CHECK(n != name, type_name(), ": name '", name, "' already used");
    for (const auto& [n, v] : buffers_) FOREDIFF_CHECK(n != name, type_name(), ": name '", name, "' already used");
    for (const auto& [n, v] : children_) FOREDIFF_CHECK(n != name, type_name(), ": name '", name, "' already used");
  }

 private:
  template <class F>
  void visit(F&& f, const std::string& prefix) const {
    f(prefix, *this);
    for (const auto& [n, c] : children_) c->visit(f, prefix + n + ".");
  }
  template <class F>
  void visit_mutable(F&& f, const std::string& prefix) {
    f(prefix, *this);
    for (auto& [n, c] : children_) c->visit_mutable(f, prefix + n + ".");
  }

  std::vector<std::pair<std::string, Variable<T>>> parameters_;
  std::vector<std::pair<std::string, Tensor<T>>> buffers_;
  std::vector<std::pair<std::string, std::shared_ptr<Module<T>>>> children_;
  bool training_ = true;
};

// A module with one input and one output, the kind Sequential chains.
template <class T>
class UnaryModule : public Module<T> {
 public:
  virtual Variable<T> forward(const Variable<T>& x) = 0;
  Variable<T> operator()(const Variable<T>& x) { return forward(x); }
};

}  // namespace forediff
