// ConditionalUnet1D: Diffusion Policy's / DP3's temporal U-Net with FiLM conditioning, with DP3's
// exact structure and parameter names (DP3's model/diffusion/conditional_unet1d.py): plain
// `scale * h + bias` FiLM (not 1 + scale), skips stored before downsampling, both up stages upsample,
// the skip of the first down stage never used. Per-block condition sizes are configurable so
// ForeDiffusion's injection variants (every block, or mid and up blocks only, get the foresight
// feature) are the same class.
#pragma once

#include <cmath>
#include <memory>
#include <string>
#include <vector>

#include "forediff/nn/containers.hpp"
#include "forediff/nn/layers.hpp"

namespace forediff {

// Conv1d(k, padding k//2) -> GroupNorm -> Mish, keys block.0 / block.1 (block.2 is the Mish).
template <class T>
class Conv1dBlock : public UnaryModule<T> {
 public:
  Conv1dBlock(int64_t in, int64_t out, int64_t kernel, int64_t groups, Generator& gen) : in_(in), out_(out), kernel_(kernel), groups_(groups) {
    block = this->register_module("block", std::make_shared<Sequential<T>>());
    conv_ = block->push_back(std::make_shared<Conv1d<T>>(Conv1dLayerOptions{in, out, kernel, 1, kernel / 2}, gen));
    norm_ = block->push_back(std::make_shared<GroupNorm<T>>(GroupNormOptions{groups, out}));
    block->push_back(std::make_shared<Mish<T>>());
  }
  std::string type_name() const override { return "Conv1dBlock"; }
  const Conv1d<T>& conv() const { return *conv_; }
  const GroupNorm<T>& norm() const { return *norm_; }
  int64_t out_channels() const { return out_; }
  Variable<T> forward(const Variable<T>& x) override { return block->forward(x); }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<Conv1dBlock>(in_, out_, kernel_, groups_, unused);
    c->copy_state_from(*this);
    return c;
  }
  std::shared_ptr<Sequential<T>> block;

 private:
  int64_t in_, out_, kernel_, groups_;
  std::shared_ptr<Conv1d<T>> conv_;
  std::shared_ptr<GroupNorm<T>> norm_;
};

// Sinusoidal timestep embedding: [sin(t f_i), cos(t f_i)], f_i = exp(-i ln(10000) / (half - 1)).
template <class T>
Tensor<T> sinusoidal_embedding(const Tensor<T>& timesteps, int64_t dim) {
  FOREDIFF_CHECK(dim % 2 == 0 && dim >= 4, "sinusoidal_embedding: dim must be even and >= 4, got ", dim);
  FOREDIFF_CHECK(timesteps.dim() == 1, "sinusoidal_embedding: timesteps must be 1-D, got ", to_string(timesteps.shape()));
  const int64_t half = dim / 2, batch = timesteps.size(0);
  // Frequencies in T precision, as torch computes them for a T-typed embedding.
  const T step = static_cast<T>(std::log(10000.0) / static_cast<double>(half - 1));
  std::vector<T> freq(half);
  for (int64_t i = 0; i < half; ++i) freq[i] = std::exp(static_cast<T>(i) * -step);
  Tensor<T> out({batch, dim});
  const Tensor<T> t = timesteps.contiguous();
  for (int64_t b = 0; b < batch; ++b)
    for (int64_t i = 0; i < half; ++i) {
      const T a = t.data()[b] * freq[i];
      out.data()[b * dim + i] = std::sin(a);
      out.data()[b * dim + half + i] = std::cos(a);
    }
  return out;
}

// x -> Conv1dBlock -> FiLM(cond) -> Conv1dBlock, plus a residual (1x1 conv when channels change).
template <class T>
class ConditionalResidualBlock1D : public Module<T> {
 public:
  ConditionalResidualBlock1D(int64_t in, int64_t out, int64_t cond_dim, int64_t kernel, int64_t groups,
                             bool film_scale, Generator& gen)
      : in_(in), out_(out), cond_dim_(cond_dim), kernel_(kernel), groups_(groups), film_scale_(film_scale) {
    blocks = this->register_module("blocks", std::make_shared<ModuleList<T, Conv1dBlock<T>>>());
    blocks->push_back(std::make_shared<Conv1dBlock<T>>(in, out, kernel, groups, gen));
    blocks->push_back(std::make_shared<Conv1dBlock<T>>(out, out, kernel, groups, gen));
    cond_encoder = this->register_module("cond_encoder", std::make_shared<Sequential<T>>());
    cond_encoder->push_back(std::make_shared<Mish<T>>());
    cond_linear = cond_encoder->push_back(std::make_shared<Linear<T>>(cond_dim, film_scale ? 2 * out : out, gen));
    if (in != out)
      residual_conv = this->register_module("residual_conv", std::make_shared<Conv1d<T>>(Conv1dLayerOptions{in, out, 1}, gen));
  }
  std::string type_name() const override { return "ConditionalResidualBlock1D"; }
  int64_t in_channels() const { return in_; }
  int64_t out_channels() const { return out_; }
  // The width of the condition this block's FiLM reads: [step embedding | the first cond_dim - dsed
  // values of the global (and extra) condition].
  int64_t cond_dim() const { return cond_dim_; }
  // FiLM with a scale and a bias (cond_linear gives 2 * out values), or a bias only.
  bool film_scale() const { return film_scale_; }

  // x [B, in, L], cond [B, cond_dim] -> [B, out, L].
  Variable<T> forward(const Variable<T>& x, const Variable<T>& cond) {
    FOREDIFF_CHECK(x.dim() == 3 && x.size(1) == in_, "ConditionalResidualBlock1D: input ", to_string(x.shape()),
                   " must be [B, ", in_, ", L]");
    FOREDIFF_CHECK(cond.dim() == 2 && cond.size(1) == cond_dim_, "ConditionalResidualBlock1D: condition ",
                   to_string(cond.shape()), " must be [B, ", cond_dim_, "]");
    Variable<T> h = (*blocks)[0]->forward(x);
    Variable<T> embed = unsqueeze(cond_encoder->forward(cond), -1);  // [B, 2*out or out, 1]
    if (film_scale_) {
      h = add(mul(narrow(embed, 1, 0, out_), h), narrow(embed, 1, out_, out_));
    } else {
      h = add(h, embed);
    }
    h = (*blocks)[1]->forward(h);
    return add(h, residual_conv ? residual_conv->forward(x) : x);
  }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<ConditionalResidualBlock1D>(in_, out_, cond_dim_, kernel_, groups_, film_scale_, unused);
    c->copy_state_from(*this);
    return c;
  }

  std::shared_ptr<ModuleList<T, Conv1dBlock<T>>> blocks;
  std::shared_ptr<Sequential<T>> cond_encoder;
  std::shared_ptr<Linear<T>> cond_linear;
  std::shared_ptr<Conv1d<T>> residual_conv;  // null when in == out

 private:
  int64_t in_, out_, cond_dim_, kernel_, groups_;
  bool film_scale_;
};

// Conv1d(d, d, 3, stride 2, padding 1) under the key `conv`.
template <class T>
class Downsample1d : public UnaryModule<T> {
 public:
  Downsample1d(int64_t dim, Generator& gen) : dim_(dim) {
    conv = this->register_module("conv", std::make_shared<Conv1d<T>>(Conv1dLayerOptions{dim, dim, 3, 2, 1}, gen));
  }
  std::string type_name() const override { return "Downsample1d"; }
  Variable<T> forward(const Variable<T>& x) override { return conv->forward(x); }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<Downsample1d>(dim_, unused);
    c->copy_state_from(*this);
    return c;
  }
  std::shared_ptr<Conv1d<T>> conv;

 private:
  int64_t dim_;
};

// ConvTranspose1d(d, d, 4, stride 2, padding 1) under the key `conv`.
template <class T>
class Upsample1d : public UnaryModule<T> {
 public:
  Upsample1d(int64_t dim, Generator& gen) : dim_(dim) {
    conv = this->register_module("conv", std::make_shared<ConvTranspose1d<T>>(ConvTranspose1dLayerOptions{dim, dim, 4, 2, 1}, gen));
  }
  std::string type_name() const override { return "Upsample1d"; }
  Variable<T> forward(const Variable<T>& x) override { return conv->forward(x); }
  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<Upsample1d>(dim_, unused);
    c->copy_state_from(*this);
    return c;
  }
  std::shared_ptr<ConvTranspose1d<T>> conv;

 private:
  int64_t dim_;
};

// Which residual blocks receive the extra (foresight) condition features.
enum class ExtraConditionBlocks { kNone, kAll, kMidAndUp };

struct UnetOptions {
  int64_t input_dim = 4;                      // action dim Da
  int64_t global_cond_dim = 256;              // G
  int64_t extra_cond_dim = 0;                 // G_hat size (0: none)
  ExtraConditionBlocks extra_cond_blocks = ExtraConditionBlocks::kNone;
  int64_t diffusion_step_embed_dim = 128;
  std::vector<int64_t> down_dims{512, 1024, 2048};
  int64_t kernel_size = 5;
  int64_t n_groups = 8;
  bool cond_predict_scale = true;             // FiLM scale and bias (false: additive bias only)
  // FlowPolicy's var_est MLP (Da -> h -> h -> h -> 1, SiLU between), saved in its checkpoints but never
  // evaluated: held under "var_est" so that they load strictly. 0: none.
  int64_t variance_head_hidden_dim = 0;
};

template <class T>
class ConditionalUnet1D : public Module<T> {
 public:
  struct Stage {
    std::shared_ptr<ConditionalResidualBlock1D<T>> block1, block2;
    std::shared_ptr<UnaryModule<T>> resample;  // Downsample1d / Upsample1d / Identity
  };

  ConditionalUnet1D(const UnetOptions& o, Generator& gen) : options_(o) {
    FOREDIFF_CHECK(!o.down_dims.empty(), "ConditionalUnet1D: down_dims must not be empty");
    FOREDIFF_CHECK(o.input_dim > 0 && o.global_cond_dim >= 0 && o.diffusion_step_embed_dim >= 4 &&
                       o.diffusion_step_embed_dim % 2 == 0 && o.kernel_size > 0 && o.kernel_size % 2 == 1,
                   "ConditionalUnet1D: invalid sizes (input_dim ", o.input_dim, ", step embedding ",
                   o.diffusion_step_embed_dim, ", kernel ", o.kernel_size, "; kernel must be odd)");
    for (int64_t d : o.down_dims)
      FOREDIFF_CHECK(d > 0 && d % o.n_groups == 0, "ConditionalUnet1D: down_dims entry ", d,
                     " must be a positive multiple of n_groups = ", o.n_groups);
    FOREDIFF_CHECK((o.extra_cond_dim > 0) == (o.extra_cond_blocks != ExtraConditionBlocks::kNone),
                   "ConditionalUnet1D: extra_cond_dim and extra_cond_blocks must be set together");
    const int64_t dsed = o.diffusion_step_embed_dim;
    const int64_t base_cond = dsed + o.global_cond_dim;
    const int64_t full_cond = base_cond + o.extra_cond_dim;
    const int64_t down_cond = o.extra_cond_blocks == ExtraConditionBlocks::kAll ? full_cond : base_cond;
    const int64_t up_cond = o.extra_cond_blocks == ExtraConditionBlocks::kNone ? base_cond : full_cond;

    // Keys diffusion_step_encoder.1 / .3 (index 0 is the parameter-free sinusoidal embedding).
    step_encoder_ = this->register_module("diffusion_step_encoder", std::make_shared<Sequential<T>>());
    step_encoder_->push_back(std::make_shared<Identity<T>>());
    step_encoder_->push_back(std::make_shared<Linear<T>>(dsed, dsed * 4, gen));
    step_encoder_->push_back(std::make_shared<Mish<T>>());
    step_encoder_->push_back(std::make_shared<Linear<T>>(dsed * 4, dsed, gen));

    std::vector<int64_t> all_dims{o.input_dim};
    all_dims.insert(all_dims.end(), o.down_dims.begin(), o.down_dims.end());
    const size_t n = o.down_dims.size();
    auto make_block = [&](int64_t in, int64_t out, int64_t cond) {
      return std::make_shared<ConditionalResidualBlock1D<T>>(in, out, cond, o.kernel_size, o.n_groups, o.cond_predict_scale, gen);
    };
    auto down_list = this->register_module("down_modules", std::make_shared<ModuleList<T>>());
    for (size_t i = 0; i < n; ++i) {
      const bool last = i + 1 == n;
      Stage s;
      auto stage = std::make_shared<ModuleList<T>>();
      s.block1 = make_block(all_dims[i], all_dims[i + 1], down_cond);
      s.block2 = make_block(all_dims[i + 1], all_dims[i + 1], down_cond);
      s.resample = last ? std::static_pointer_cast<UnaryModule<T>>(std::make_shared<Identity<T>>())
                        : std::static_pointer_cast<UnaryModule<T>>(std::make_shared<Downsample1d<T>>(all_dims[i + 1], gen));
      stage->push_back(s.block1);
      stage->push_back(s.block2);
      stage->push_back(s.resample);
      down_list->push_back(stage);
      down_.push_back(s);
    }
    const int64_t mid = o.down_dims.back();
    auto mid_list = this->register_module("mid_modules", std::make_shared<ModuleList<T>>());
    mid_.push_back(make_block(mid, mid, up_cond));
    mid_.push_back(make_block(mid, mid, up_cond));
    for (auto& m : mid_) mid_list->push_back(m);

    auto up_list = this->register_module("up_modules", std::make_shared<ModuleList<T>>());
    // DP3 quirk: every up stage upsamples (is_last is never true in its loop over reversed dims[1:]).
    for (size_t i = n - 1; i >= 1; --i) {
      const int64_t dim_out = all_dims[i], dim_in = all_dims[i + 1];
      Stage s;
      auto stage = std::make_shared<ModuleList<T>>();
      s.block1 = make_block(dim_in * 2, dim_out, up_cond);
      s.block2 = make_block(dim_out, dim_out, up_cond);
      s.resample = std::make_shared<Upsample1d<T>>(dim_out, gen);
      stage->push_back(s.block1);
      stage->push_back(s.block2);
      stage->push_back(s.resample);
      up_list->push_back(stage);
      up_.push_back(s);
    }
    const int64_t start = o.down_dims.front();
    final_conv_ = this->register_module("final_conv", std::make_shared<Sequential<T>>());
    final_block_ = final_conv_->push_back(std::make_shared<Conv1dBlock<T>>(start, start, o.kernel_size, o.n_groups, gen));
    final_out_ = final_conv_->push_back(std::make_shared<Conv1d<T>>(Conv1dLayerOptions{start, o.input_dim, 1}, gen));

    if (const int64_t h = o.variance_head_hidden_dim; h > 0) {
      auto head = this->register_module("var_est", std::make_shared<Sequential<T>>());
      head->push_back(std::make_shared<Linear<T>>(o.input_dim, h, gen));
      head->push_back(std::make_shared<SiLU<T>>());
      head->push_back(std::make_shared<Linear<T>>(h, h, gen));
      head->push_back(std::make_shared<SiLU<T>>());
      head->push_back(std::make_shared<Linear<T>>(h, h, gen));
      head->push_back(std::make_shared<SiLU<T>>());
      head->push_back(std::make_shared<Linear<T>>(h, 1, gen));
    }
  }

  std::string type_name() const override { return "ConditionalUnet1D"; }
  const UnetOptions& options() const { return options_; }

  // The horizon must be divisible by 2^(number of downsampling stages) (4 for three down_dims).
  int64_t horizon_multiple() const { return int64_t(1) << (options_.down_dims.size() - 1); }

  // Step embedding for timesteps [B] -> [B, dsed].
  Variable<T> step_embedding(const Tensor<T>& timesteps) {
    return step_encoder_->forward(Variable<T>(sinusoidal_embedding(timesteps, options_.diffusion_step_embed_dim)));
  }

  // sample [B, horizon, Da], timesteps [B], global_cond [B, G], extra_cond [B, E] (or undefined).
  Variable<T> forward(const Variable<T>& sample, const Tensor<T>& timesteps, const Variable<T>& global_cond,
                      const Variable<T>& extra_cond = Variable<T>()) {
    const auto& o = options_;
    FOREDIFF_CHECK(sample.dim() == 3 && sample.size(2) == o.input_dim, "ConditionalUnet1D: sample ",
                   to_string(sample.shape()), " must be [B, horizon, ", o.input_dim, "]");
    const int64_t batch = sample.size(0), horizon = sample.size(1);
    FOREDIFF_CHECK(horizon % horizon_multiple() == 0 && horizon > 0, "ConditionalUnet1D: horizon ", horizon,
                   " must be a positive multiple of ", horizon_multiple(), " (one halving per down stage)");
    FOREDIFF_CHECK(timesteps.dim() == 1 && timesteps.size(0) == batch, "ConditionalUnet1D: timesteps ",
                   to_string(timesteps.shape()), " must be [", batch, "]");
    FOREDIFF_CHECK(global_cond.dim() == 2 && global_cond.size(0) == batch && global_cond.size(1) == o.global_cond_dim,
                   "ConditionalUnet1D: global_cond ", to_string(global_cond.shape()), " must be [", batch, ", ",
                   o.global_cond_dim, "]");
    const bool has_extra = o.extra_cond_dim > 0;
    if (has_extra)
      FOREDIFF_CHECK(extra_cond.value().defined() && extra_cond.dim() == 2 && extra_cond.size(0) == batch &&
                         extra_cond.size(1) == o.extra_cond_dim,
                     "ConditionalUnet1D: extra_cond must be [", batch, ", ", o.extra_cond_dim, "]");
    Variable<T> base = concat(std::vector<Variable<T>>{step_embedding(timesteps), global_cond}, 1);
    Variable<T> full = has_extra ? concat(std::vector<Variable<T>>{base, extra_cond}, 1) : base;
    const Variable<T>& down_cond = o.extra_cond_blocks == ExtraConditionBlocks::kAll ? full : base;
    const Variable<T>& up_cond = has_extra ? full : base;

    Variable<T> x = transpose(sample, 1, 2);  // [B, Da, horizon]
    std::vector<Variable<T>> skips;
    for (auto& s : down_) {
      x = s.block1->forward(x, down_cond);
      x = s.block2->forward(x, down_cond);
      skips.push_back(x);
      x = s.resample->forward(x);
    }
    for (auto& m : mid_) x = m->forward(x, up_cond);
    for (auto& s : up_) {
      x = concat(std::vector<Variable<T>>{x, skips.back()}, 1);
      skips.pop_back();
      x = s.block1->forward(x, up_cond);
      x = s.block2->forward(x, up_cond);
      x = s.resample->forward(x);
    }
    x = final_conv_->forward(x);
    return transpose(x, 1, 2);  // [B, horizon, Da]
  }

  std::shared_ptr<Module<T>> clone() const override {
    Generator unused(0);
    auto c = std::make_shared<ConditionalUnet1D>(options_, unused);
    c->copy_state_from(*this);
    return c;
  }

  const std::vector<Stage>& down_stages() const { return down_; }
  const std::vector<std::shared_ptr<ConditionalResidualBlock1D<T>>>& mid_blocks() const { return mid_; }
  const std::vector<Stage>& up_stages() const { return up_; }
  const std::shared_ptr<Sequential<T>>& step_encoder() const { return step_encoder_; }
  const std::shared_ptr<Sequential<T>>& final_conv() const { return final_conv_; }
  // The two layers of final_conv: a Conv1dBlock, then the 1x1 Conv1d to the action dimension.
  const Conv1dBlock<T>& final_block() const { return *final_block_; }
  const Conv1d<T>& final_projection() const { return *final_out_; }

 private:
  UnetOptions options_;
  std::shared_ptr<Sequential<T>> step_encoder_, final_conv_;
  std::shared_ptr<Conv1dBlock<T>> final_block_;
  std::shared_ptr<Conv1d<T>> final_out_;
  std::vector<Stage> down_, up_;
  std::vector<std::shared_ptr<ConditionalResidualBlock1D<T>>> mid_;
};

}  // namespace forediff
