// Sequential, ModuleList and ModuleDict: children named "0", "1", ... in order, parameter-free layers included,
// exactly as PyTorch numbers them (so DP3's Conv1dBlock GroupNorm is `block.1`).
#pragma once

#include <memory>
#include <utility>
#include <string>
#include <vector>

#include "forediff/nn/module.hpp"

namespace forediff {

template <class T>
class Sequential : public UnaryModule<T> {
 public:
  Sequential() = default;
  explicit Sequential(std::vector<std::shared_ptr<UnaryModule<T>>> layers) {
    for (auto& l : layers) push_back(std::move(l));
  }
  std::string type_name() const override { return "Sequential"; }

  template <class M>
  std::shared_ptr<M> push_back(std::shared_ptr<M> layer) {
    layers_.push_back(layer);
    return this->register_module(std::to_string(layers_.size() - 1), std::move(layer));
  }
  Variable<T> forward(const Variable<T>& x) override {
    Variable<T> h = x;
    for (auto& l : layers_) h = l->forward(h);
    return h;
  }
  size_t size() const { return layers_.size(); }
  const std::shared_ptr<UnaryModule<T>>& operator[](size_t i) const { return layers_.at(i); }

  std::shared_ptr<Module<T>> clone() const override {
    auto copy = std::make_shared<Sequential>();
    for (const auto& l : layers_) copy->push_back(std::static_pointer_cast<UnaryModule<T>>(l->clone()));
    copy->train(this->is_training());
    return copy;
  }

 private:
  std::vector<std::shared_ptr<UnaryModule<T>>> layers_;
};

// An indexable list of modules of type M (any Module<T>), registered as "0", "1", ...
template <class T, class M = Module<T>>
class ModuleList : public Module<T> {
 public:
  std::string type_name() const override { return "ModuleList"; }
  std::shared_ptr<M> push_back(std::shared_ptr<M> m) {
    items_.push_back(m);
    return this->register_module(std::to_string(items_.size() - 1), std::move(m));
  }
  size_t size() const { return items_.size(); }
  const std::shared_ptr<M>& operator[](size_t i) const { return items_.at(i); }
  typename std::vector<std::shared_ptr<M>>::const_iterator begin() const { return items_.begin(); }
  typename std::vector<std::shared_ptr<M>>::const_iterator end() const { return items_.end(); }

  std::shared_ptr<Module<T>> clone() const override {
    auto copy = std::make_shared<ModuleList>();
    for (const auto& m : items_) copy->push_back(std::static_pointer_cast<M>(m->clone()));
    copy->train(this->is_training());
    return copy;
  }

 private:
  std::vector<std::shared_ptr<M>> items_;
};

// Modules of type M by name (torch.nn.ModuleDict), in insertion order; names contain no '.'.
template <class T, class M = Module<T>>
class ModuleDict : public Module<T> {
 public:
  std::string type_name() const override { return "ModuleDict"; }
  std::shared_ptr<M> insert(const std::string& name, std::shared_ptr<M> m) {
    items_.emplace_back(name, m);
    return this->register_module(name, std::move(m));
  }
  const std::shared_ptr<M>& at(const std::string& name) const {
    for (const auto& [n, m] : items_)
      if (n == name) return m;
    fail("ModuleDict: no module named '", name, "'");
  }
  size_t size() const { return items_.size(); }
  using const_iterator = typename std::vector<std::pair<std::string, std::shared_ptr<M>>>::const_iterator;
  const_iterator begin() const { return items_.begin(); }
  const_iterator end() const { return items_.end(); }

  std::shared_ptr<Module<T>> clone() const override {
    auto copy = std::make_shared<ModuleDict>();
    for (const auto& [n, m] : items_) copy->insert(n, std::static_pointer_cast<M>(m->clone()));
    copy->train(this->is_training());
    return copy;
  }

 private:
  std::vector<std::pair<std::string, std::shared_ptr<M>>> items_;
};

}  // namespace forediff
