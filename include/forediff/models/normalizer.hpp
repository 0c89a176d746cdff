// LinearNormalizer: DP3's per-field, per-channel affine normaliser in mode "limits" (output [-1, 1]),
// fitted on whole-dataset arrays (action, agent_pos, point_cloud, ...), with DP3's state-dict names
// normalizer.params_dict.<name>.{scale, offset, input_stats.{min, max, mean, std}}.
#pragma once

#include <cmath>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "forediff/core/tensor.hpp"

namespace forediff {

// The parameters of one field; every tensor has shape [C], C = the field's last-axis size.
template <class T>
struct NormalizerField {
  Tensor<T> scale, offset;
  Tensor<T> min, max, mean, std;  // input_stats; std is unbiased (n - 1), as torch.std
  int64_t channels() const { return scale.defined() ? scale.numel() : 0; }

  // The affine map of one row: its first n channels (n <= channels()), x * scale + offset forward and
  // (x - offset) / scale back. Every normalisation of the library goes through these two.
  void normalize_row(const T* x, T* out, int64_t n) const {
    const T* s = scale.data();
    const T* o = offset.data();
    for (int64_t c = 0; c < n; ++c) out[c] = x[c] * s[c] + o[c];
  }
  void unnormalize_row(const T* x, T* out, int64_t n) const {
    const T* s = scale.data();
    const T* o = offset.data();
    for (int64_t c = 0; c < n; ++c) out[c] = (x[c] - o[c]) / s[c];
  }
};

template <class T>
class LinearNormalizer {
  static_assert(std::is_floating_point_v<T>, "LinearNormalizer needs float or double");

 public:
  static constexpr double kRangeEps = 1e-4;

  // DP3's _fit, mode limits, last_n_dims 1, output [-1, 1]: every leading dim is flattened into rows,
  // per channel scale = 2 / (max - min), offset = -1 - scale * min; channels whose range is below
  // range_eps get scale 1 and offset -min (DP3: range := output_max - output_min, offset :=
  // (output_max + output_min) / 2 - min). scale/offset/min/max are computed in T as torch does in the
  // fit dtype; mean and std are accumulated in double and rounded to T.
  static NormalizerField<T> fit_field(const Tensor<T>& data, const std::string& name = "data",
                                      double range_eps = kRangeEps) {
    FOREDIFF_CHECK(data.defined() && data.dim() >= 1, "LinearNormalizer::fit: field '", name,
                   "' needs a tensor with at least one dimension, got ",
                   data.defined() ? to_string(data.shape()) : std::string("an undefined tensor"));
    const int64_t C = data.size(-1);
    FOREDIFF_CHECK(C >= 1 && data.numel() >= C, "LinearNormalizer::fit: field '", name,
                   "' has no data (shape ", to_string(data.shape()), ")");
    const int64_t rows = data.numel() / C;
    const Tensor<T> d = data.contiguous();
    const T* p = d.data();
    for (int64_t i = 0; i < d.numel(); ++i)
      FOREDIFF_CHECK(std::isfinite(p[i]), "LinearNormalizer::fit: field '", name,
                     "' holds a non-finite value (", p[i], ") at row ", i / C, ", channel ", i % C,
                     " (shape ", to_string(data.shape()), ")");
    NormalizerField<T> f;
    f.scale = Tensor<T>({C});
    f.offset = Tensor<T>({C});
    f.min = Tensor<T>({C});
    f.max = Tensor<T>({C});
    f.mean = Tensor<T>({C});
    f.std = Tensor<T>({C});
    std::vector<double> sum(static_cast<size_t>(C), 0.0), sq(static_cast<size_t>(C), 0.0);
    for (int64_t c = 0; c < C; ++c) f.min.data()[c] = f.max.data()[c] = p[c];
    for (int64_t r = 0; r < rows; ++r)
      for (int64_t c = 0; c < C; ++c) {
        const T v = p[r * C + c];
        f.min.data()[c] = std::min(f.min.data()[c], v);
        f.max.data()[c] = std::max(f.max.data()[c], v);
        sum[static_cast<size_t>(c)] += static_cast<double>(v);
      }
    for (int64_t c = 0; c < C; ++c) sum[static_cast<size_t>(c)] /= static_cast<double>(rows);
    for (int64_t r = 0; r < rows; ++r)
      for (int64_t c = 0; c < C; ++c) {
        const double dv = static_cast<double>(p[r * C + c]) - sum[static_cast<size_t>(c)];
        sq[static_cast<size_t>(c)] += dv * dv;
      }
    const T eps = static_cast<T>(range_eps);
    for (int64_t c = 0; c < C; ++c) {
      f.mean.data()[c] = static_cast<T>(sum[static_cast<size_t>(c)]);
      // rows == 1 gives NaN, as torch.std does (unused by mode limits).
      f.std.data()[c] = static_cast<T>(std::sqrt(sq[static_cast<size_t>(c)] / static_cast<double>(rows - 1)));
      const T lo = f.min.data()[c], hi = f.max.data()[c];
      const T range = hi - lo;
      if (range < eps) {
        f.scale.data()[c] = T(2) / T(2);
        f.offset.data()[c] = T(0) - lo;
      } else {
        const T s = T(2) / range;
        f.scale.data()[c] = s;
        f.offset.data()[c] = T(-1) - s * lo;
      }
    }
    return f;
  }

  void fit(const std::string& name, const Tensor<T>& data, double range_eps = kRangeEps) {
    FOREDIFF_CHECK(!name.empty() && name.find('.') == std::string::npos,
                   "LinearNormalizer::fit: field name '", name, "' must be non-empty and contain no '.'");
    fields_[name] = fit_field(data, name, range_eps);
  }

  // Installs given parameters (all six of shape [C]).
  void set_field(const std::string& name, NormalizerField<T> f) {
    check_field(name, f, "LinearNormalizer::set_field");
    for (Tensor<T>* t : {&f.scale, &f.offset, &f.min, &f.max, &f.mean, &f.std}) *t = t->contiguous();
    fields_[name] = std::move(f);
  }

  bool has(const std::string& name) const { return fields_.count(name) != 0; }
  const NormalizerField<T>& field(const std::string& name) const {
    return require(name, "LinearNormalizer::field");
  }
  std::vector<std::string> names() const {
    std::vector<std::string> out;
    for (const auto& kv : fields_) out.push_back(kv.first);
    return out;
  }

  // x * scale + offset along the last axis (which must have the field's C channels).
  Tensor<T> normalize(const std::string& name, const Tensor<T>& x) const {
    return apply(name, x, true, "LinearNormalizer::normalize");
  }
  // (x - offset) / scale along the last axis.
  Tensor<T> unnormalize(const std::string& name, const Tensor<T>& x) const {
    return apply(name, x, false, "LinearNormalizer::unnormalize");
  }

  // Tensors under DP3's names: <prefix>params_dict.<name>.scale, .offset, .input_stats.min/max/mean/std.
  std::map<std::string, Tensor<T>> state_dict(const std::string& prefix = "normalizer.") const {
    std::map<std::string, Tensor<T>> out;
    for (const auto& [name, f] : fields_) {
      const std::string base = prefix + "params_dict." + name + ".";
      out[base + "scale"] = f.scale;
      out[base + "offset"] = f.offset;
      out[base + "input_stats.min"] = f.min;
      out[base + "input_stats.max"] = f.max;
      out[base + "input_stats.mean"] = f.mean;
      out[base + "input_stats.std"] = f.std;
    }
    return out;
  }

  // Replaces the fields with every <prefix>params_dict.<name>.* group found in `dict` (keys without the
  // prefix are ignored, so a whole checkpoint may be passed). A group missing one of its six tensors,
  // a tensor not of shape [C], an unknown member or a requested name absent from the dict is an error.
  void load_state_dict(const std::map<std::string, Tensor<T>>& dict,
                       const std::string& prefix = "normalizer.",
                       const std::vector<std::string>& required = {}) {
    const char* op = "LinearNormalizer::load_state_dict";
    const std::string head = prefix + "params_dict.";
    std::map<std::string, NormalizerField<T>> loaded;
    for (const auto& [key, tensor] : dict) {
      if (key.compare(0, head.size(), head) != 0) continue;
      const std::string rest = key.substr(head.size());
      const size_t dot = rest.find('.');
      FOREDIFF_CHECK(dot != std::string::npos && dot > 0, op, ": malformed key '", key, "'");
      const std::string name = rest.substr(0, dot), member = rest.substr(dot + 1);
      NormalizerField<T>& f = loaded[name];
      Tensor<T>* slot = member == "scale"              ? &f.scale
                        : member == "offset"           ? &f.offset
                        : member == "input_stats.min"  ? &f.min
                        : member == "input_stats.max"  ? &f.max
                        : member == "input_stats.mean" ? &f.mean
                        : member == "input_stats.std"  ? &f.std
                                                       : nullptr;
      FOREDIFF_CHECK(slot != nullptr, op, ": unknown normalizer member in key '", key,
                     "' (expected scale, offset, input_stats.min, .max, .mean, .std)");
      *slot = tensor.contiguous();
    }
    for (auto& [name, f] : loaded) check_field(name, f, op, head + name + ".");
    for (const std::string& name : required)
      FOREDIFF_CHECK(loaded.count(name) != 0, op, ": no '", head, name, ".*' tensors in the state dict");
    fields_ = std::move(loaded);
  }

 private:
  static void check_field(const std::string& name, const NormalizerField<T>& f, const char* op,
                          const std::string& key_prefix = "") {
    const std::pair<const char*, const Tensor<T>*> members[] = {
        {"scale", &f.scale},         {"offset", &f.offset},         {"input_stats.min", &f.min},
        {"input_stats.max", &f.max}, {"input_stats.mean", &f.mean}, {"input_stats.std", &f.std}};
    FOREDIFF_CHECK(f.scale.defined(), op, ": field '", name, "' lacks ", key_prefix, "scale");
    const int64_t C = f.scale.numel();
    for (const auto& [member, t] : members) {
      FOREDIFF_CHECK(t->defined(), op, ": field '", name, "' lacks ", key_prefix, member);
      FOREDIFF_CHECK(t->dim() == 1 && t->size(0) == C && C >= 1, op, ": field '", name, "': ", key_prefix,
                     member, " has shape ", to_string(t->shape()), ", expected [", C, "] like scale");
    }
    const Tensor<T> scale = f.scale.contiguous();
    const T* s = scale.data();
    for (int64_t c = 0; c < C; ++c)
      FOREDIFF_CHECK(s[c] != T(0) && std::isfinite(s[c]), op, ": field '", name, "': scale[", c, "] = ", s[c],
                     " cannot be inverted");
  }

  const NormalizerField<T>& require(const std::string& name, const char* op) const {
    auto it = fields_.find(name);
    if (it == fields_.end()) {
      std::string known;
      for (const auto& kv : fields_) known += (known.empty() ? "" : ", ") + kv.first;
      fail(op, ": no field '", name, "' (fitted fields: ", known.empty() ? "none" : known, ")");
    }
    return it->second;
  }

  Tensor<T> apply(const std::string& name, const Tensor<T>& x, bool forward, const char* op) const {
    const NormalizerField<T>& f = require(name, op);
    const int64_t C = f.channels();
    FOREDIFF_CHECK(x.defined() && x.dim() >= 1 && x.size(-1) == C, op, ": field '", name, "' has ", C,
                   " channels but the input has shape ",
                   x.defined() ? to_string(x.shape()) : std::string("(undefined)"));
    const Tensor<T> xc = x.contiguous();
    Tensor<T> out(x.shape());
    const T* px = xc.data();
    T* po = out.data();
    const int64_t rows = x.numel() / C;
    for (int64_t r = 0; r < rows; ++r) {
      if (forward) f.normalize_row(px + r * C, po + r * C, C);
      else f.unnormalize_row(px + r * C, po + r * C, C);
    }
    return out;
  }

  std::map<std::string, NormalizerField<T>> fields_;
};

}  // namespace forediff
