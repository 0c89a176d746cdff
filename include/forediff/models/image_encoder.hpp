// The image observation encoders of diffusion_policy (Chi et al. 2023), one encoder per camera key, low-dim
// keys appended raw, each frame encoded on its own (a policy folds [B, n_obs, ...] into [B * n_obs, ...]):
//   - RobomimicObsEncoder: the hybrid image policy's encoder, robomimic's ObservationEncoder with per rgb key
//     a crop (random in training, centre in evaluation: diffusion_policy's eval_fixed_crop) and a
//     VisualCore = Sequential(ResNet18Conv, SpatialSoftmax(num_kp), Flatten, Linear(2 num_kp, feature_dim)),
//     then robomimic's feature activation (ReLU); keys in the order given. State dict names
//     `obs_nets.<key>.nets.0.nets.0.weight`, ..., `obs_nets.<key>.nets.1.nets.weight` (keypoint conv),
//     `obs_nets.<key>.nets.1.temperature` / `pos_x` / `pos_y`, `obs_nets.<key>.nets.3.weight` (the Linear).
//   - MultiImageObsEncoder: diffusion_policy's average-pooling encoder, per rgb key a crop, optional
//     ImageNet normalisation and torchvision's resnet18 (fc = Identity, 512 features); rgb keys sorted, then
//     low-dim keys sorted. Names `key_model_map.<key>.conv1.weight`,
//     `key_model_map.<key>.layer1.0.bn1.weight`.
// Both take images already in [-1, 1] (normalize_image_range); the crop runs inside the encoder as upstream.
#pragma once

#include <algorithm>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "forediff/models/resnet.hpp"
#include "forediff/nn/containers.hpp"
#include "forediff/nn/image_layers.hpp"

namespace forediff {

// diffusion_policy's image range: the dataset divides by 255, the normaliser maps [0, 1] to [-1, 1]
// (scale 2, offset -1), in that order. x is [..., C, H, W] of values in [0, 255].
template <class T>
T image_range_value(T v) {
  return (v / T(255)) * T(2) + T(-1);
}
template <class T>
Tensor<T> normalize_image_range(const Tensor<T>& x) {
  return unary_map(x, [](T v) { return image_range_value(v); });
}

// torchvision's ImageNet normalisation, (x - mean) / std per channel (MultiImageObsEncoder).
inline constexpr double kImageNetMean[3] = {0.485, 0.456, 0.406};
inline constexpr double kImageNetStd[3] = {0.229, 0.224, 0.225};

// uint8 images [N, H, W, C] (as zarr's data/img) -> [N, C, H, W] in [-1, 1].
template <class T>
Tensor<T> images_from_hwc_uint8(const Tensor<uint8_t>& hwc) {
  FOREDIFF_CHECK(hwc.defined() && hwc.dim() == 4, "images_from_hwc_uint8: images must be [N, H, W, C], got ",
                 hwc.defined() ? to_string(hwc.shape()) : std::string("undefined"));
  const Tensor<uint8_t> c = hwc.permute({0, 3, 1, 2}).contiguous();
  Tensor<T> out = Tensor<T>::uninitialized(c.shape());
  for (int64_t i = 0; i < c.numel(); ++i) out.data()[i] = static_cast<T>(c.data()[i]);
  return normalize_image_range(out);
}

// Crops images [B, C, H, W] to crop_h x crop_w: in training at robomimic's random offsets (one per image,
// drawn from the module's own generator, so a seed reproduces them), in evaluation at the centre.
template <class T>
class CropRandomizer : public UnaryModule<T> {
 public:
  CropRandomizer(int64_t crop_h, int64_t crop_w, uint64_t seed = 0)
      : crop_h_(crop_h), crop_w_(crop_w), gen_(seed) {
    FOREDIFF_CHECK(crop_h > 0 && crop_w > 0, "CropRandomizer: crop size must be positive, got ", crop_h,
                   " x ", crop_w);
  }
  std::string type_name() const override { return "CropRandomizer"; }
  Variable<T> forward(const Variable<T>& x) override {
    FOREDIFF_CHECK(x.dim() == 4 && x.size(2) >= crop_h_ && x.size(3) >= crop_w_, "CropRandomizer: images ",
                   to_string(x.shape()), " must be [B, C, H >= ", crop_h_, ", W >= ", crop_w_, "]");
    return crop2d(x, offsets(x.size(0), x.size(2), x.size(3)), crop_h_, crop_w_);
  }
  // The offsets forward uses next (training draws them, advancing the generator).
  std::vector<CropOffset> offsets(int64_t batch, int64_t H, int64_t W) {
    if (this->is_training()) return random_crop_offsets(batch, H, W, crop_h_, crop_w_, gen_);
    return std::vector<CropOffset>(static_cast<size_t>(batch), CropOffset{center_crop_offset(H, crop_h_),
                                                                          center_crop_offset(W, crop_w_)});
  }
  Generator& generator() { return gen_; }
  std::shared_ptr<Module<T>> clone() const override {
    auto copy = std::make_shared<CropRandomizer>(crop_h_, crop_w_);
    copy->gen_ = gen_;
    copy->train(this->is_training());
    return copy;
  }

 private:
  int64_t crop_h_, crop_w_;
  Generator gen_;
};

// One camera: its key, channels and (uncropped) size.
struct RgbKey {
  std::string name;
  int64_t channels = 3, height = 84, width = 84;
};
// One low-dim observation: its key and feature size (the input is [B, dim]).
struct LowDimKey {
  std::string name;
  int64_t dim = 0;
};

struct VisualCoreOptions {
  int64_t input_channels = 3, height = 76, width = 76;  // what the trunk sees (after the crop)
  int64_t num_kp = 32;
  int64_t feature_dim = 64;
  double temperature = 1.0;
  bool learnable_temperature = false;
  ResNet18Options resnet{};
};

// robomimic's VisualCore with the ResNet18Conv backbone and SpatialSoftmax pool: [B, C, H, W] -> [B,
// feature_dim].
template <class T>
class VisualCore : public UnaryModule<T> {
 public:
  VisualCore(const VisualCoreOptions& o, Generator& gen) : options_(o) {
    ResNet18Options r = o.resnet;
    r.input_channels = o.input_channels;
    FOREDIFF_CHECK(o.height > 0 && o.width > 0 && o.num_kp > 0 && o.feature_dim > 0,
                   "VisualCore: invalid options: ", o.height, " x ", o.width, " input, num_kp ", o.num_kp,
                   ", feature_dim ", o.feature_dim);
    nets = this->register_module("nets", std::make_shared<Sequential<T>>());
    nets->push_back(std::make_shared<ResNet18Conv<T>>(r, gen));
    SpatialSoftmaxOptions s;
    s.in_channels = ResNet18Conv<T>::kOutputChannels;
    s.height = resnet18_feature_size(o.height);
    s.width = resnet18_feature_size(o.width);
    s.num_kp = o.num_kp;
    s.temperature = o.temperature;
    s.learnable_temperature = o.learnable_temperature;
    nets->push_back(std::make_shared<SpatialSoftmax<T>>(s, gen));
    nets->push_back(std::make_shared<Flatten<T>>());
    nets->push_back(std::make_shared<Linear<T>>(2 * o.num_kp, o.feature_dim, gen));
  }
  std::string type_name() const override { return "VisualCore"; }
  Variable<T> forward(const Variable<T>& x) override {
    FOREDIFF_CHECK(x.dim() == 4 && x.size(1) == options_.input_channels && x.size(2) == options_.height &&
                       x.size(3) == options_.width,
                   "VisualCore: images ", to_string(x.shape()), " must be [B, ", options_.input_channels,
                   ", ", options_.height, ", ", options_.width, "]");
    return nets->forward(x);
  }
  std::shared_ptr<Module<T>> clone() const override { return detail::clone_by_options<VisualCore, T>(*this); }
  const VisualCoreOptions& options() const { return options_; }

  std::shared_ptr<Sequential<T>> nets;

 private:
  VisualCoreOptions options_;
};

namespace detail {
template <class T>
const Variable<T>& observation(const std::map<std::string, Variable<T>>& obs, const std::string& key,
                               const char* who) {
  const auto it = obs.find(key);
  FOREDIFF_CHECK(it != obs.end(), who, ": observation '", key, "' is missing");
  return it->second;
}
template <class T>
Variable<T> low_dim_feature(const Variable<T>& x, const LowDimKey& k, const char* who) {
  FOREDIFF_CHECK(x.dim() == 2 && x.size(1) == k.dim, who, ": observation '", k.name, "' ",
                 to_string(x.shape()), " must be [B, ", k.dim, "]");
  return x;
}
template <class T>
void check_camera(const Variable<T>& x, const RgbKey& k, const char* who) {
  FOREDIFF_CHECK(x.dim() == 4 && x.size(1) == k.channels && x.size(2) == k.height && x.size(3) == k.width, who,
                 ": camera '", k.name, "' ", to_string(x.shape()), " must be [B, ", k.channels, ", ", k.height, ", ",
                 k.width, "]");
}
inline void check_crop_fits(const RgbKey& k, int64_t crop_h, int64_t crop_w, const char* who) {
  FOREDIFF_CHECK(k.height >= crop_h && k.width >= crop_w, who, ": camera '", k.name, "' ", k.height, " x ", k.width,
                 " is smaller than the crop ", crop_h, " x ", crop_w);
}
template <class T>
void check_batch(const Variable<T>& x, int64_t* batch, const std::string& key, const char* who) {
  if (*batch < 0) *batch = x.size(0);
  FOREDIFF_CHECK(x.size(0) == *batch, who, ": observation '", key, "' has batch ", x.size(0), ", others ",
                 *batch);
}
inline void check_keys(const std::vector<RgbKey>& rgb, const std::vector<LowDimKey>& low_dim,
                       const char* who) {
  FOREDIFF_CHECK(!rgb.empty(), who, ": at least one rgb key is needed");
  std::vector<std::string> names;
  for (const auto& k : rgb) names.push_back(k.name);
  for (const auto& k : low_dim) {
    FOREDIFF_CHECK(k.dim > 0, who, ": low-dim key '", k.name, "' needs a positive dim, got ", k.dim);
    names.push_back(k.name);
  }
  std::sort(names.begin(), names.end());
  for (size_t i = 0; i < names.size(); ++i) {
    FOREDIFF_CHECK(!names[i].empty() && names[i].find('.') == std::string::npos, who, ": invalid key '",
                   names[i], "'");
    FOREDIFF_CHECK(i == 0 || names[i] != names[i - 1], who, ": key '", names[i], "' given twice");
  }
}
}  // namespace detail

// Observations of one frame per batch element: rgb keys [B, C, H, W] in [-1, 1], low-dim keys [B, dim].
template <class T>
using ObservationBatch = std::map<std::string, Variable<T>>;

// What an image policy needs of its encoder, whichever it is: the features of one frame per batch element,
// their width, the checkpoint names to ignore, and the crops (so that a training step can draw their
// offsets from its own generator).
template <class T>
class ImageObsEncoder : public Module<T> {
 public:
  virtual Variable<T> forward(const ObservationBatch<T>& obs) = 0;
  virtual int64_t feature_dim() const = 0;
  virtual std::vector<std::string> checkpoint_alias_prefixes(const std::string& prefix = "") const {
    (void)prefix;
    return {};
  }
  virtual std::vector<CropRandomizer<T>*> crops() = 0;

 protected:
  // One camera's features: its observation, checked against the key and the batch so far (*batch, -1
  // before the first key), cropped by `crop` (null: uncropped), then run through `trunk` (the camera's
  // network with what the encoder applies around it).
  template <class Trunk>
  static Variable<T> camera_feature(const ObservationBatch<T>& obs, const RgbKey& k, CropRandomizer<T>* crop,
                                    int64_t* batch, const char* who, Trunk&& trunk) {
    const Variable<T>& x = detail::observation(obs, k.name, who);
    detail::check_batch(x, batch, k.name, who);
    detail::check_camera(x, k, who);
    return trunk(crop ? crop->forward(x) : x);
  }
  // One low-dim key's features: its observation as it is, checked against the key and the batch so far.
  static Variable<T> low_dim_feature(const ObservationBatch<T>& obs, const LowDimKey& k, int64_t* batch,
                                     const char* who) {
    const Variable<T>& x = detail::observation(obs, k.name, who);
    detail::check_batch(x, batch, k.name, who);
    return detail::low_dim_feature(x, k, who);
  }
};

struct RobomimicObsEncoderOptions {
  // Keys in robomimic's obs_shapes order (diffusion_policy's shape_meta order), rgb and low-dim interleaved
  // as `order` lists them; empty `order`: the rgb keys, then the low-dim keys.
  std::vector<RgbKey> rgb;
  std::vector<LowDimKey> low_dim;
  std::vector<std::string> order;
  int64_t crop_h = 76, crop_w = 76;
  int64_t num_kp = 32, feature_dim = 64;
  bool learnable_temperature = false;
  bool feature_activation = true;  // robomimic's ReLU after each VisualCore
  uint64_t crop_seed = 0;
};

template <class T>
class RobomimicObsEncoder : public ImageObsEncoder<T> {
 public:
  RobomimicObsEncoder(const RobomimicObsEncoderOptions& o, Generator& gen) : options_(o) {
    detail::check_keys(o.rgb, o.low_dim, "RobomimicObsEncoder");
    if (options_.order.empty()) {
      for (const auto& k : o.rgb) options_.order.push_back(k.name);
      for (const auto& k : o.low_dim) options_.order.push_back(k.name);
    }
    FOREDIFF_CHECK(options_.order.size() == o.rgb.size() + o.low_dim.size(),
                   "RobomimicObsEncoder: order names ", options_.order.size(), " keys, the encoder has ",
                   o.rgb.size() + o.low_dim.size());
    obs_nets = this->register_module("obs_nets", std::make_shared<ModuleDict<T, VisualCore<T>>>());
    obs_randomizers =
        this->register_module("obs_randomizers", std::make_shared<ModuleDict<T, CropRandomizer<T>>>());
    uint64_t seed = o.crop_seed;
    for (const std::string& name : options_.order) {
      const RgbKey* k = find_rgb(name);
      if (!k) {
        FOREDIFF_CHECK(find_low_dim(name), "RobomimicObsEncoder: order names unknown key '", name, "'");
        continue;
      }
      detail::check_crop_fits(*k, o.crop_h, o.crop_w, "RobomimicObsEncoder");
      obs_randomizers->insert(name, std::make_shared<CropRandomizer<T>>(o.crop_h, o.crop_w, seed++));
      VisualCoreOptions v;
      v.input_channels = k->channels;
      v.height = o.crop_h;
      v.width = o.crop_w;
      v.num_kp = o.num_kp;
      v.feature_dim = o.feature_dim;
      v.learnable_temperature = o.learnable_temperature;
      obs_nets->insert(name, std::make_shared<VisualCore<T>>(v, gen));
    }
  }
  std::string type_name() const override { return "RobomimicObsEncoder"; }
  // -> [B, feature_dim()], the keys' features concatenated in order.
  Variable<T> forward(const ObservationBatch<T>& obs) override {
    std::vector<Variable<T>> feats;
    int64_t batch = -1;
    for (const std::string& name : options_.order) {
      if (const LowDimKey* k = find_low_dim(name)) {
        feats.push_back(this->low_dim_feature(obs, *k, &batch, "RobomimicObsEncoder"));
        continue;
      }
      feats.push_back(this->camera_feature(obs, *find_rgb(name), obs_randomizers->at(name).get(), &batch,
                                           "RobomimicObsEncoder", [&](const Variable<T>& x) {
                                             Variable<T> h = obs_nets->at(name)->forward(x);
                                             return options_.feature_activation ? relu(h) : h;
                                           }));
    }
    return concat(feats, 1);
  }
  int64_t feature_dim() const override {
    int64_t d = static_cast<int64_t>(options_.rgb.size()) * options_.feature_dim;
    for (const auto& k : options_.low_dim) d += k.dim;
    return d;
  }
  // robomimic's VisualCore also holds its backbone and pool as attributes, so a PyTorch state dict names
  // them twice: `obs_nets.<key>.backbone.*` and `obs_nets.<key>.pool.*` repeat `nets.0.*` and `nets.1.*`.
  // These are the prefixes (after `prefix`) a checkpoint load should ignore.
  std::vector<std::string> checkpoint_alias_prefixes(const std::string& prefix = "") const override {
    std::vector<std::string> out;
    for (const auto& [name, m] : *obs_nets) {
      out.push_back(prefix + "obs_nets." + name + ".backbone.");
      out.push_back(prefix + "obs_nets." + name + ".pool.");
    }
    return out;
  }
  std::vector<CropRandomizer<T>*> crops() override {
    std::vector<CropRandomizer<T>*> out;
    for (const auto& [name, m] : *obs_randomizers) out.push_back(m.get());
    return out;
  }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<RobomimicObsEncoder>(options_, unused);
    c->copy_state_from(*this);
    for (const auto& [name, m] : *obs_randomizers) c->obs_randomizers->at(name)->generator() = m->generator();
    return c;
  }
  const RobomimicObsEncoderOptions& options() const { return options_; }

  std::shared_ptr<ModuleDict<T, VisualCore<T>>> obs_nets;
  std::shared_ptr<ModuleDict<T, CropRandomizer<T>>> obs_randomizers;

 private:
  const RgbKey* find_rgb(const std::string& name) const {
    for (const auto& k : options_.rgb)
      if (k.name == name) return &k;
    return nullptr;
  }
  const LowDimKey* find_low_dim(const std::string& name) const {
    for (const auto& k : options_.low_dim)
      if (k.name == name) return &k;
    return nullptr;
  }
  RobomimicObsEncoderOptions options_;
};

struct MultiImageObsEncoderOptions {
  std::vector<RgbKey> rgb;
  std::vector<LowDimKey> low_dim;
  int64_t crop_h = 76, crop_w = 76;  // 0: no crop
  bool imagenet_norm = true;         // (x - mean) / std per channel after the crop, as diffusion_policy does
  uint64_t crop_seed = 0;
};

// diffusion_policy's MultiImageObsEncoder (share_rgb_model false, resize none, GroupNorm resnet18).
template <class T>
class MultiImageObsEncoder : public ImageObsEncoder<T> {
 public:
  MultiImageObsEncoder(const MultiImageObsEncoderOptions& o, Generator& gen) : options_(o) {
    detail::check_keys(o.rgb, o.low_dim, "MultiImageObsEncoder");
    auto by_name = [](const auto& a, const auto& b) { return a.name < b.name; };
    std::sort(options_.rgb.begin(), options_.rgb.end(), by_name);
    std::sort(options_.low_dim.begin(), options_.low_dim.end(), by_name);
    key_model_map = this->register_module("key_model_map", std::make_shared<ModuleDict<T, ResNet18<T>>>());
    key_transform_map =
        this->register_module("key_transform_map", std::make_shared<ModuleDict<T, UnaryModule<T>>>());
    // Upstream builds the models in shape_meta order; the names do not depend on it.
    uint64_t seed = o.crop_seed;
    for (const auto& k : options_.rgb) {
      if (o.crop_h > 0) detail::check_crop_fits(k, o.crop_h, o.crop_w, "MultiImageObsEncoder");
      ResNet18Options r;
      r.input_channels = k.channels;
      key_model_map->insert(k.name, std::make_shared<ResNet18<T>>(r, gen));
      crops_.push_back(o.crop_h > 0 ? std::make_shared<CropRandomizer<T>>(o.crop_h, o.crop_w, seed++)
                                    : nullptr);
      if (crops_.back())
        key_transform_map->insert(k.name, crops_.back());
      else
        key_transform_map->insert(k.name, std::make_shared<Identity<T>>());
    }
  }
  std::string type_name() const override { return "MultiImageObsEncoder"; }
  Variable<T> forward(const ObservationBatch<T>& obs) override {
    std::vector<Variable<T>> feats;
    int64_t batch = -1;
    for (size_t i = 0; i < options_.rgb.size(); ++i) {
      const RgbKey& k = options_.rgb[i];
      feats.push_back(this->camera_feature(
          obs, k, crops_[i].get(), &batch, "MultiImageObsEncoder", [&](const Variable<T>& x) {
            return key_model_map->at(k.name)->forward(options_.imagenet_norm ? imagenet_normalize(x) : x);
          }));
    }
    for (const auto& k : options_.low_dim)
      feats.push_back(this->low_dim_feature(obs, k, &batch, "MultiImageObsEncoder"));
    return concat(feats, 1);
  }
  int64_t feature_dim() const override {
    int64_t d = static_cast<int64_t>(options_.rgb.size()) * ResNet18<T>::kOutputChannels;
    for (const auto& k : options_.low_dim) d += k.dim;
    return d;
  }
  std::vector<CropRandomizer<T>*> crops() override {
    std::vector<CropRandomizer<T>*> out;
    for (const auto& c : crops_)
      if (c) out.push_back(c.get());
    return out;
  }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<MultiImageObsEncoder>(options_, unused);
    c->copy_state_from(*this);
    for (size_t i = 0; i < crops_.size(); ++i)
      if (crops_[i]) c->crops_[i]->generator() = crops_[i]->generator();
    return c;
  }
  const MultiImageObsEncoderOptions& options() const { return options_; }

  std::shared_ptr<ModuleDict<T, ResNet18<T>>> key_model_map;
  std::shared_ptr<ModuleDict<T, UnaryModule<T>>> key_transform_map;  // the crops (parameter-free)

 private:
  // torchvision.transforms.Normalize(mean=kImageNetMean, std=kImageNetStd) on 3 channels.
  static Variable<T> imagenet_normalize(const Variable<T>& x) {
    FOREDIFF_CHECK(x.size(1) == 3, "MultiImageObsEncoder: ImageNet normalisation needs 3 channels, got ",
                   to_string(x.shape()));
    const Tensor<T> mean =
        Tensor<T>::from_vector({1, 3, 1, 1}, {T(kImageNetMean[0]), T(kImageNetMean[1]), T(kImageNetMean[2])});
    const Tensor<T> stdv =
        Tensor<T>::from_vector({1, 3, 1, 1}, {T(kImageNetStd[0]), T(kImageNetStd[1]), T(kImageNetStd[2])});
    return (x - Variable<T>(mean)) / Variable<T>(stdv);
  }
  MultiImageObsEncoderOptions options_;
  std::vector<std::shared_ptr<CropRandomizer<T>>> crops_;  // per rgb key (sorted), null without a crop
};

}  // namespace forediff
