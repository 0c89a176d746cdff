// The trainer's resume file (RUN_DIR/resume.safetensors, format "forediff-train-resume/1"): everything a
// run needs to continue bit-identically. The file's layout is written down once, in visit_fields, and
// both directions walk it, so save and load cannot disagree on a name:
//
//   model.<name>            the policy's full_state_dict (parameters, buffers, normaliser)    F32
//   optim.<name>            AdamW's tensors (exp_avg, exp_avg_sq per parameter)               F32
//   counter.optim.<name>    AdamW's counters                                                   I64 [1]
//   ema.<name>              the EMA copy's tensors (when EMA is on)                            F32
//   counter.ema.<name>      the EMA's counters                                                 I64 [1]
//   target.<name>           the consistency distillation's target U-Net (manicm)               F32
//   fake.<name>             the score distillation's fake-score U-Net (sdm)                    F32
//   fake_optim.<name>       its AdamW's tensors                                                F32
//   counter.fake_optim.<name>  its AdamW's counters                                            I64 [1]
//   carried_grad.<name>     what the generator's gradients hold between its steps (sdm as      F32
//                           released: the fake-score loss's gradients since the last step)
//   rng.train.s             the training generator's state words                               I64 [4]
//   rng.train.has_spare     whether it holds a spare normal draw                               I64 [1]
//   rng.train.spare         that draw                                                          F64 [1]
//   counter.step, counter.epoch, counter.batch_in_epoch                                        I64 [1]
//   sampler.order           the current epoch's window order (absent before the first batch)   I64 [N]
//
// Metadata: format, policy_config and train_config (their JSON). Written atomically.
#pragma once

#include <cstdint>
#include <map>
#include <optional>
#include <set>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/rng.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/io/safetensors.hpp"
#include "forediff/optim/optimizer.hpp"

namespace forediff {

inline constexpr const char* kResumeFormat = "forediff-train-resume/1";

struct ResumeState {
  std::map<std::string, Tensor<float>> model;
  OptimizerState<float> optimizer;
  std::optional<OptimizerState<float>> ema;
  std::map<std::string, Tensor<float>> distill_target;  // empty unless distilling (manicm)
  std::map<std::string, Tensor<float>> fake_score;      // empty unless score-distilling (sdm)
  std::optional<OptimizerState<float>> fake_score_optimizer;
  std::map<std::string, Tensor<float>> carried_grad;    // the generator's gradients with a value (sdm)
  Generator::State train_rng;
  int64_t step = 0, epoch = 0, batch_in_epoch = 0;
  std::vector<int64_t> sampler_order;  // empty: not saved
  std::string policy_config, train_config;  // JSON text

  // Writes the state to `path` (atomically).
  void write(const std::string& path) const;
  // The file's bytes (what write() writes), e.g. to send to other processes.
  std::vector<uint8_t> serialize() const;
  // Reads a resume file; anything missing, misshapen or unknown is a forediff::Error naming the file and
  // the tensor.
  static ResumeState read(const SafetensorsFile& file);

  // The layout: every field with its name in the file. `v` is a writer or a reader (below).
  template <class State, class Visitor>
  static void visit_fields(State& s, Visitor& v) {
    v.tensors("model.", s.model);
    v.optimizer("optim.", "counter.optim.", s.optimizer);
    v.optional_optimizer("ema.", "counter.ema.", s.ema);
    v.tensors("target.", s.distill_target);
    v.tensors("fake.", s.fake_score);
    v.optional_optimizer("fake_optim.", "counter.fake_optim.", s.fake_score_optimizer);
    v.tensors("carried_grad.", s.carried_grad);
    v.rng("rng.train.", s.train_rng);
    v.counter("counter.step", s.step);
    v.counter("counter.epoch", s.epoch);
    v.counter("counter.batch_in_epoch", s.batch_in_epoch);
    v.optional_indices("sampler.order", s.sampler_order);
    v.metadata("policy_config", s.policy_config);
    v.metadata("train_config", s.train_config);
  }
};

namespace detail {

// The rng fields under their prefix.
inline constexpr const char* kRngWords = "s";
inline constexpr const char* kRngHasSpare = "has_spare";
inline constexpr const char* kRngSpare = "spare";

class ResumeWriter {
 public:
  void tensors(const std::string& prefix, const std::map<std::string, Tensor<float>>& group) {
    for (const auto& [name, t] : group) out_.add(prefix + name, t);
  }
  void counters(const std::string& prefix, const std::map<std::string, int64_t>& group) {
    for (const auto& [name, value] : group) counter(prefix + name, value);
  }
  void optimizer(const std::string& tensor_prefix, const std::string& counter_prefix, const OptimizerState<float>& s) {
    tensors(tensor_prefix, s.tensors);
    counters(counter_prefix, s.counters);
  }
  void optional_optimizer(const std::string& tensor_prefix, const std::string& counter_prefix,
                          const std::optional<OptimizerState<float>>& s) {
    if (s) optimizer(tensor_prefix, counter_prefix, *s);
  }
  void rng(const std::string& prefix, const Generator::State& g) {
    std::vector<int64_t> words;
    for (uint64_t x : g.s) words.push_back(static_cast<int64_t>(x));
    out_.add(prefix + kRngWords, Tensor<int64_t>::from_vector({static_cast<int64_t>(words.size())}, words));
    counter(prefix + kRngHasSpare, g.has_spare_normal ? 1 : 0);
    out_.add(prefix + kRngSpare, Tensor<double>::from_vector({1}, {g.spare_normal}));
  }
  void counter(const std::string& name, int64_t value) { out_.add(name, Tensor<int64_t>::from_vector({1}, {value})); }
  void optional_indices(const std::string& name, const std::vector<int64_t>& values) {
    if (!values.empty()) out_.add(name, Tensor<int64_t>::from_vector({static_cast<int64_t>(values.size())}, values));
  }
  void metadata(const std::string& key, const std::string& value) { metadata_[key] = value; }

  void write(const std::string& path) {
    metadata_["format"] = kResumeFormat;
    out_.write(path, metadata_);
  }
  std::vector<uint8_t> serialize() {
    metadata_["format"] = kResumeFormat;
    return out_.serialize(metadata_);
  }

 private:
  SafetensorsWriter out_;
  std::map<std::string, std::string> metadata_;
};

class ResumeReader {
 public:
  explicit ResumeReader(const SafetensorsFile& file) : f_(file) {
    const auto& meta = f_.metadata();
    auto format = meta.find("format");
    FOREDIFF_CHECK(format != meta.end() && format->second == kResumeFormat, f_.source(),
                   ": not a forediff resume file");
  }

  void tensors(const std::string& prefix, std::map<std::string, Tensor<float>>& group) {
    for (const std::string& name : names_under(prefix)) group[name.substr(prefix.size())] = f_.get<float>(claim(name));
  }
  void counters(const std::string& prefix, std::map<std::string, int64_t>& group) {
    for (const std::string& name : names_under(prefix)) counter(name, group[name.substr(prefix.size())]);
  }
  void optimizer(const std::string& tensor_prefix, const std::string& counter_prefix, OptimizerState<float>& s) {
    tensors(tensor_prefix, s.tensors);
    counters(counter_prefix, s.counters);
  }
  void optional_optimizer(const std::string& tensor_prefix, const std::string& counter_prefix,
                          std::optional<OptimizerState<float>>& s) {
    if (names_under(tensor_prefix).empty() && names_under(counter_prefix).empty()) return;
    optimizer(tensor_prefix, counter_prefix, s.emplace());
  }
  void rng(const std::string& prefix, Generator::State& g) {
    const std::string words = prefix + kRngWords, spare = prefix + kRngSpare;
    FOREDIFF_CHECK(f_.contains(words) && f_.shape(words) == Shape{static_cast<int64_t>(g.s.size())} &&
                       f_.contains(spare) && f_.shape(spare) == Shape{1},
                   f_.source(), ": missing the RNG state");
    const Tensor<int64_t> s = f_.get<int64_t>(claim(words));
    for (size_t i = 0; i < g.s.size(); ++i) g.s[i] = static_cast<uint64_t>(s.data()[i]);
    int64_t has_spare = 0;
    counter(prefix + kRngHasSpare, has_spare);
    g.has_spare_normal = has_spare != 0;
    g.spare_normal = f_.get<double>(claim(spare)).data()[0];
  }
  void counter(const std::string& name, int64_t& value) {
    FOREDIFF_CHECK(f_.contains(name) && f_.shape(name) == Shape{1}, f_.source(), ": missing counter '", name, "'");
    value = f_.get<int64_t>(claim(name)).data()[0];
  }
  void optional_indices(const std::string& name, std::vector<int64_t>& values) {
    if (!f_.contains(name)) return;
    FOREDIFF_CHECK(f_.shape(name).size() == 1, f_.source(), ": '", name, "' must be one-dimensional, has shape ",
                   to_string(f_.shape(name)));
    values = f_.get<int64_t>(claim(name)).to_vector();
  }
  void metadata(const std::string& key, std::string& value) {
    auto it = f_.metadata().find(key);
    FOREDIFF_CHECK(it != f_.metadata().end(), f_.source(), ": no ", key, " metadata");
    value = it->second;
  }

  // Every tensor of the file belongs to a field: anything else means a file of another layout.
  void check_all_claimed() const {
    for (const std::string& name : f_.names())
      FOREDIFF_CHECK(claimed_.count(name), f_.source(), ": unknown tensor '", name, "' in a resume file");
  }

 private:
  std::vector<std::string> names_under(const std::string& prefix) const {
    std::vector<std::string> out;
    for (const std::string& name : f_.names())
      if (name.compare(0, prefix.size(), prefix) == 0) out.push_back(name);
    return out;
  }
  const std::string& claim(const std::string& name) {
    claimed_.insert(name);
    return name;
  }

  const SafetensorsFile& f_;
  std::set<std::string> claimed_;
};

}  // namespace detail

inline void ResumeState::write(const std::string& path) const {
  detail::ResumeWriter writer;
  visit_fields(*this, writer);
  writer.write(path);
}

inline std::vector<uint8_t> ResumeState::serialize() const {
  detail::ResumeWriter writer;
  visit_fields(*this, writer);
  return writer.serialize();
}

inline ResumeState ResumeState::read(const SafetensorsFile& file) {
  detail::ResumeReader reader(file);
  ResumeState s;
  visit_fields(s, reader);  // every error names the file (SafetensorsFile::get's too)
  reader.check_all_claimed();
  return s;
}

}  // namespace forediff
