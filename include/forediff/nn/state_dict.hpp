// Loading named tensors into a module: strict or not, with missing, unexpected and shape-mismatched
// keys reported by name (with both shapes). Values are converted to the module's scalar type by the
// source (F16 / BF16 / F64 files load into float modules).
#pragma once

#include <functional>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include "forediff/nn/module.hpp"

namespace forediff {

struct LoadStateDictReport {
  std::vector<std::string> missing;     // in the module, not in the source
  std::vector<std::string> unexpected;  // in the source, not in the module (and not ignored)
  std::vector<std::string> ignored;     // in the source under an ignored prefix (reported, not loaded)
  std::vector<std::string> mismatched;  // "name: module [..] vs source [..]"
  bool ok() const { return missing.empty() && unexpected.empty() && mismatched.empty(); }
  std::string summary() const {
    std::ostringstream os;
    auto list = [&](const char* what, const std::vector<std::string>& v) {
      if (v.empty()) return;
      os << what << " (" << v.size() << "):";
      for (size_t i = 0; i < v.size() && i < 20; ++i) os << " " << v[i];
      if (v.size() > 20) os << " ...";
      os << "; ";
    };
    list("missing keys", missing);
    list("unexpected keys", unexpected);
    list("shape mismatches", mismatched);
    return os.str();
  }
};

// Where named tensors come from: a list of names, their shapes, and a converting getter.
template <class T>
struct TensorSource {
  std::vector<std::string> names;
  std::function<Shape(const std::string&)> shape;
  std::function<Tensor<T>(const std::string&)> get;
};

template <class T>
TensorSource<T> tensor_source(const StateDict<T>& sd) {
  TensorSource<T> src;
  for (const auto& [n, t] : sd) src.names.push_back(n);
  src.shape = [&sd](const std::string& n) { return sd.at(n).shape(); };
  src.get = [&sd](const std::string& n) { return sd.at(n); };
  return src;
}

struct LoadOptions {
  bool strict = true;
  std::string prefix;                        // source names are prefix + module name
  std::vector<std::string> ignore_prefixes;  // source keys under these are reported as ignored
  std::vector<std::string> ignore_suffixes;  // and source keys ending with these
};

// Copies every matching tensor into the module (in place). With strict, any missing, unexpected or
// mismatched key throws forediff::Error listing them all, and nothing is loaded.
template <class T>
LoadStateDictReport load_state_dict(Module<T>& module, const TensorSource<T>& src, const LoadOptions& opt = {}) {
  LoadStateDictReport report;
  std::set<std::string> source_names(src.names.begin(), src.names.end());
  std::set<std::string> used;
  struct Slot {
    std::string key;
    Tensor<T>* buffer;
    Variable<T> param;
  };
  std::vector<Slot> slots;
  for (auto& [n, v] : module.named_parameters()) slots.push_back({n, nullptr, v});
  for (auto& [n, b] : module.named_buffers()) slots.push_back({n, b, Variable<T>()});
  std::vector<std::pair<Slot*, std::string>> to_load;
  for (auto& slot : slots) {
    const std::string key = opt.prefix + slot.key;
    if (!source_names.count(key)) {
      report.missing.push_back(key);
      continue;
    }
    used.insert(key);
    const Shape want = slot.buffer ? slot.buffer->shape() : slot.param.shape();
    const Shape have = src.shape(key);
    if (want != have) {
      report.mismatched.push_back(key + ": module " + to_string(want) + " vs source " + to_string(have));
      continue;
    }
    to_load.emplace_back(&slot, key);
  }
  for (const auto& n : src.names) {
    if (used.count(n)) continue;
    if (!opt.prefix.empty() && n.compare(0, opt.prefix.size(), opt.prefix) != 0) continue;  // other component
    bool ignored = false;
    for (const auto& p : opt.ignore_prefixes) ignored = ignored || n.compare(0, p.size(), p) == 0;
    for (const auto& p : opt.ignore_suffixes)
      ignored = ignored || (n.size() >= p.size() && n.compare(n.size() - p.size(), p.size(), p) == 0);
    (ignored ? report.ignored : report.unexpected).push_back(n);
  }
  if (opt.strict && !report.ok()) fail(module.type_name(), ": load_state_dict failed: ", report.summary());
  for (auto& [slot, key] : to_load) {
    Tensor<T> value = src.get(key);
    if (slot->buffer) {
      slot->buffer->copy_(value);
    } else {
      Variable<T> p = slot->param;
      p.value() = value.clone();
    }
  }
  return report;
}

template <class T>
LoadStateDictReport load_state_dict(Module<T>& module, const StateDict<T>& sd, const LoadOptions& opt = {}) {
  return load_state_dict(module, tensor_source(sd), opt);
}

}  // namespace forediff
