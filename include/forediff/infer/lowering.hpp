// Lowering: a DiffusionPolicy<float> turned into the Program of an inference plan by walking its module
// tree: the U-Net's stages and residual blocks, each block's convolutions, GroupNorms and FiLM Linear,
// the layers of the observation encoder (DP3's, or the image policy's per camera through
// image_lowering.hpp) and of the foresight head. Shapes, strides, paddings, condition
// widths and norm settings come from the modules themselves, so a U-Net of any depth and any MLP of
// Linear / LayerNorm / ReLU layers lower without naming a parameter. The sampler enters only through its
// SamplingSchedule (the step-embedding part of FiLM and the update phase), so a new sampler needs no
// change here.
//
// Activations are channel-last, one row of ld floats per position, with zero pad rows around each batch
// element, so a convolution is one GEMM whose column for output position l is the K consecutive input
// rows from l * stride - padding. FiLM's Linear is split by input columns (Mish is elementwise): the
// step-embedding part is computed here for every sampling step, the observation's part once per action.
#pragma once

#include <deque>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/diffusion/reverse_step.hpp"
#include "forediff/infer/arena.hpp"
#include "forediff/infer/executor.hpp"
#include "forediff/infer/image_lowering.hpp"
#include "forediff/infer/kernels.hpp"
#include "forediff/models/diffusion_policy.hpp"
#include "forediff/ops/crop.hpp"

namespace forediff {
namespace infer {

// A channel-last activation [B][P + L + P][ld]; the P rows before and after each batch element's L rows
// stay zero (the convolutions' padding).
struct Activation {
  float* base = nullptr;
  int64_t L = 0, C = 0, ld = 0, P = 0;
  float* row(int64_t b, int64_t l) const { return base + ((b * (L + 2 * P)) + P + l) * ld; }
};

// The channels of an activation from c0 on (one half of a concatenation); act null: no destination.
struct ChannelSlice {
  const Activation* act = nullptr;
  int64_t c0 = 0;
  float* row(int64_t b, int64_t l) const { return act->row(b, l) + c0; }
};

// A convolution's raw output rows [B][L][ld] (no pad rows: only a GroupNorm reads them).
struct ScratchRows {
  float* base = nullptr;
  int64_t L = 0, ld = 0;
  float* row(int64_t b, int64_t l) const { return base + (b * L + l) * ld; }
};

// count vectors of width values, vector c at at(c), `depth` floats readable there (a GEMM reads them
// all; weights beyond width are zero).
struct Columns {
  int64_t count = 0, width = 0, depth = 0;
  std::function<float*(int64_t)> at;
};

inline Columns dense_columns(float* base, int64_t count, int64_t width, int64_t ld) {
  return Columns{count, width, ld, [base, ld](int64_t c) { return base + c * ld; }};
}

struct LoweringOptions {
  int64_t batch = 1;
  int64_t num_points = 0;                      // N of the point clouds (point-cloud encoders)
  WeightType unet_weights = WeightType::kFloat32;  // the encoder, the foresight head and FiLM stay float32
  bool fma_weights_in_panels = false;  // float32 / bfloat16 weights packed for the AVX-512 panel kernels
};

// One camera of the image policy: where the plan stages its frames for the lowered encoder, and how.
// Frame t of batch element b of the observed images [B, >= n_obs_steps, C, height, width] goes to
// images + (b * n_obs_steps + t) * C * crop_h * crop_w as the module path takes it: its centre crop_h x
// crop_w window from (top, left) (the evaluation crop), mapped from [0, 255] to [-1, 1]
// (image_range_value), then ImageNet-normalised where `imagenet`.
struct CameraInput {
  std::string key;
  float* images = nullptr;
  int64_t channels = 0, height = 0, width = 0;
  int64_t crop_h = 0, crop_w = 0, top = 0, left = 0;
  bool imagenet = false;
};

// Where the plan stages its inputs and finds its result (all in the arena).
struct PlanBuffers {
  // Frame t of batch element b's normalised agent_pos goes to state + b * state_batch_ld + t * state_ld:
  // rows [B * n_obs_steps][state_ld] for a point-cloud encoder, or straight into G (low-dim: G is the
  // states; image: beside the cameras' features).
  float* state = nullptr;
  int64_t state_ld = 0, state_batch_ld = 0;
  std::vector<CameraInput> cameras;  // the image policy's, in the encoder's key order
  float* points = nullptr;  // [B * n_obs_steps * N][points_ld]: normalised point channels
  int64_t points_ld = 0;
  float* condition = nullptr;  // [B][condition_ld]: G, then G_hat where the foresight head runs
  int64_t condition_ld = 0;
  Activation trajectory;          // the sample x, [B][H][Da] plus pad rows
  float* model_output = nullptr;  // [B][H][Da]
};

// Weight bytes streamed and FLOPs (2 per multiply-add): once per action (encoder, foresight head, the
// observation's FiLM part) and per U-Net evaluation.
struct PlanCost {
  double action_bytes = 0, action_flops = 0, unet_bytes = 0, unet_flops = 0;
};

class Lowering {
 public:
  Lowering(const DiffusionPolicy<float>& policy, const SamplingSchedule& schedule, const LoweringOptions& options,
           PlanArena& arena, std::vector<std::unique_ptr<PackedWeights>>& weights)
      : policy_(policy), schedule_(schedule), opt_(options), arena_(arena), weights_(weights) {
    const ConditionalUnet1D<float>& unet = *policy.model;
    const PolicyConfig& cfg = policy.config();
    const UnetOptions& uo = unet.options();
    B_ = opt_.batch;
    pad_ = std::max<int64_t>(uo.kernel_size / 2, 1);
    step_embed_dim_ = uo.diffusion_step_embed_dim;
    const int64_t G = uo.global_cond_dim, E = uo.extra_cond_dim;
    const int64_t foresight = policy.feature_predictor() ? cfg.frame_feature_dim() : 0;
    buffers.condition_ld = round_up(G + foresight, kDepthAlign);
    buffers.condition = arena_.floats(B_ * buffers.condition_ld);
    condition_mish_ = arena_.floats(B_ * buffers.condition_ld);

    lower_observation(cfg);
    if (E > 0) lower_foresight_head(G);
    {  // mish([G | G_hat]), the input of every block's FiLM Linear
      float* raw = buffers.condition;
      float* out = condition_mish_;
      const int64_t width = G + E, ld = buffers.condition_ld;
      Phase m;
      m.loops.push_back(RowLoop{B_, [raw, out, width, ld](int64_t b0, int64_t b1, int) {
                                  for (int64_t b = b0; b < b1; ++b)
                                    for (int64_t j = 0; j < width; ++j) out[b * ld + j] = mish(raw[b * ld + j]);
                                }});
      program.prologue.push_back(std::move(m));
    }
    step_embeddings(*policy.model);
    lower_unet(unet, cfg.horizon);
    program.prologue.push_back(std::move(film_projections_));
  }

  Program program;
  PlanBuffers buffers;
  PlanCost cost;

 private:
  // The per-sampling-step FiLM add of one residual block: film = step part + observation part.
  struct FilmBlock {
    const float* step_part = nullptr;  // [steps][F]
    float* observation_part = nullptr;  // [B][F]
    float* film = nullptr;              // [B][F]
    int64_t F = 0;
  };
  struct GemmSettings {
    WeightType weights = WeightType::kFloat32;
    bool relu = false;
    bool in_unet = false;       // counted per U-Net evaluation (else once per action)
    int64_t col_tile = 0;
    int64_t weight_offset = 0;  // Linear only: the first weight column used
    int64_t used_inputs = -1;   // Linear only: weight columns used (-1: all from weight_offset on)
  };

  // ---- buffers ----
  Activation& activation(int64_t C, int64_t L) {
    Activation a;
    a.L = L, a.C = C, a.ld = round_up(C, kDepthAlign), a.P = pad_;
    a.base = arena_.floats(B_ * (L + 2 * pad_) * a.ld);
    activations_.push_back(a);  // a deque: references stay valid
    return activations_.back();
  }
  ScratchRows scratch(int64_t C, int64_t L) {
    const int64_t ld = round_up(C, kDepthAlign);
    return ScratchRows{arena_.floats(B_ * L * ld), L, ld};
  }

  // ---- GEMMs ----
  // fill_row(r, row) writes weight row r (depth values, zeroed before) as PackedWeights::pack_rows takes it.
  template <class FillRow>
  PackedWeights* pack(int64_t rows, int64_t depth, WeightType type, FillRow fill_row,
                      const Variable<float>& bias) {
    weights_.push_back(std::make_unique<PackedWeights>());
    PackedWeights* w = weights_.back().get();
    w->pack_rows(rows, depth, type, fill_row, opt_.fma_weights_in_panels);
    if (bias.value().defined()) {
      const Tensor<float> b = bias.value().contiguous();
      for (int64_t r = 0; r < rows; ++r) w->bias[static_cast<size_t>(r)] = b.data()[r];
    }
    return w;
  }
  void account(const GemmTask& g, int64_t used_depth, bool in_unet) {
    const double flops =
        2.0 * static_cast<double>(g.w->rows) * static_cast<double>(used_depth) * static_cast<double>(g.in.size());
    (in_unet ? cost.unet_flops : cost.action_flops) += flops;
    (in_unet ? cost.unet_bytes : cost.action_bytes) += static_cast<double>(g.w->bytes());
  }

  // A Linear on columns: out(c) = W in(c) + bias (ReLU when set).
  GemmTask linear(const Linear<float>& layer, const Columns& in, const std::function<float*(int64_t)>& out,
                  const GemmSettings& s) {
    const Tensor<float> w = layer.weight.value().contiguous();
    const int64_t rows = w.size(0), cin = w.size(1);
    const int64_t use = s.used_inputs < 0 ? cin - s.weight_offset : s.used_inputs;
    FOREDIFF_CHECK(use + s.weight_offset <= cin && use <= in.width && in.depth % kDepthAlign == 0,
                   "InferencePlan: a Linear(", cin, ", ", rows, ") cannot read ", in.width, " input values");
    const float* pw = w.data();
    const int64_t off = s.weight_offset;
    GemmTask g;
    g.w = pack(
        rows, in.depth, s.weights,
        [&](int64_t r, float* row) { std::copy(pw + r * cin + off, pw + r * cin + off + use, row); },
        layer.bias);
    for (int64_t c = 0; c < in.count; ++c) {
      g.in.push_back(in.at(c));
      g.out.push_back(out(c));
    }
    g.relu = s.relu;
    g.col_tile = s.col_tile;
    account(g, use, s.in_unet);
    return g;
  }

  // A Conv1d over an activation: output position l of batch element b goes to out(b, l).
  GemmTask conv(const Conv1d<float>& layer, const Activation& in, const std::function<float*(int64_t, int64_t)>& out,
                int64_t* L_out) {
    const Conv1dLayerOptions& o = layer.options();
    FOREDIFF_CHECK(o.dilation == 1 && o.groups == 1, "InferencePlan: Conv1d with dilation ", o.dilation, " and groups ",
                   o.groups, " cannot be planned (only 1 and 1)");
    const Tensor<float> w = layer.weight.value().contiguous();  // [Cout, Cin, K]
    const int64_t cout = w.size(0), cin = w.size(1), K = w.size(2);
    const int64_t L = (in.L + 2 * o.padding - K) / o.stride + 1;
    FOREDIFF_CHECK(cin <= in.ld && o.padding <= in.P && (L - 1) * o.stride - o.padding + K - 1 <= in.L - 1 + in.P,
                   "InferencePlan: Conv1d(", cin, ", ", cout, ", ", K, ") does not fit its input of ", in.C, " x ", in.L);
    const int64_t ld = in.ld;
    const float* pw = w.data();
    GemmTask g;
    g.w = pack(
        cout, K * ld, opt_.unet_weights,
        [&](int64_t co, float* row) {  // row[k * ld + ci] = W[co, ci, k]
          for (int64_t ci = 0; ci < cin; ++ci)
            for (int64_t k = 0; k < K; ++k) row[k * ld + ci] = pw[(co * cin + ci) * K + k];
        },
        layer.bias);
    for (int64_t b = 0; b < B_; ++b)
      for (int64_t l = 0; l < L; ++l) {
        g.in.push_back(in.row(b, l * o.stride - o.padding));
        g.out.push_back(out(b, l));
      }
    account(g, cin * K, true);
    *L_out = L;
    return g;
  }

  // ConvTranspose1d(kernel 4, stride 2, padding 1), the U-Net's upsampling, as two GEMMs by output parity:
  // out[2m] = W[:, :, 3] x[m-1] + W[:, :, 1] x[m], out[2m+1] = W[:, :, 2] x[m] + W[:, :, 0] x[m+1].
  Phase upsample(const ConvTranspose1d<float>& layer, const Activation& in, ChannelSlice dst) {
    const ConvTranspose1dLayerOptions& o = layer.options();
    FOREDIFF_CHECK(o.kernel_size == 4 && o.stride == 2 && o.padding == 1 && o.output_padding == 0 && o.groups == 1 &&
                       o.dilation == 1,
                   "InferencePlan: only ConvTranspose1d(kernel 4, stride 2, padding 1) can be planned, got kernel ",
                   o.kernel_size, ", stride ", o.stride, ", padding ", o.padding);
    const Tensor<float> w = layer.weight.value().contiguous();  // [Cin, Cout, 4]
    const int64_t cin = w.size(0), cout = w.size(1), ld = in.ld;
    FOREDIFF_CHECK(dst.act->L == 2 * in.L && dst.c0 + cout <= dst.act->C, "InferencePlan: an upsampling of ", cin,
                   " x ", in.L, " does not fit its destination");
    const float* pw = w.data();
    Phase ph;
    for (int parity = 0; parity < 2; ++parity) {
      const int k_first = parity == 0 ? 3 : 2, k_second = parity == 0 ? 1 : 0;
      GemmTask g;
      g.w = pack(
          cout, 2 * ld, opt_.unet_weights,
          [&](int64_t co, float* row) {
            for (int64_t ci = 0; ci < cin; ++ci) {
              row[ci] = pw[(ci * cout + co) * 4 + k_first];
              row[ld + ci] = pw[(ci * cout + co) * 4 + k_second];
            }
          },
          layer.bias);
      for (int64_t b = 0; b < B_; ++b)
        for (int64_t m = 0; m < in.L; ++m) {
          g.in.push_back(in.row(b, parity == 0 ? m - 1 : m));
          g.out.push_back(dst.row(b, 2 * m + parity));
        }
      account(g, 2 * cin, true);
      ph.gemms.push_back(std::move(g));
    }
    return ph;
  }

  // ---- norms ----
  // What the fused GroupNorm -> Mish pass adds after Mish, and where it writes.
  struct NormEpilogue {
    const float* film = nullptr;  // [B][film_ld]: FiLM of a residual block's first half (scale, bias or bias)
    int64_t film_ld = 0;
    bool film_scale = false;
    std::function<const float*(int64_t b)> residual;  // rows of batch element b, residual_ld apart
    int64_t residual_ld = 0;
    ChannelSlice dst, dst2;  // dst2: a second copy (a skip connection), or none
  };
  Phase group_norm(const GroupNorm<float>& norm, const ScratchRows& src, const NormEpilogue& e) {
    const GroupNormOptions& o = norm.options();
    FOREDIFF_CHECK(o.affine, "InferencePlan: a GroupNorm without affine parameters cannot be planned");
    const int64_t C = o.num_channels, G = o.num_groups, cg = C / G;
    const float* gamma = arena_.copy(norm.weight.value());
    const float* beta = arena_.copy(norm.bias.value());
    Phase ph;
    for (int64_t b = 0; b < B_; ++b)
      for (int64_t g = 0; g < G; ++g) {
        GroupNormJob j{};
        j.src = src.row(b, 0), j.src_ld = src.ld, j.L = src.L, j.c0 = g * cg, j.cg = cg;
        j.gamma = gamma, j.beta = beta, j.eps = o.eps;
        if (e.film) {
          const float* f = e.film + b * e.film_ld;
          j.film_scale = e.film_scale ? f : nullptr;
          j.film_bias = e.film_scale ? f + C : f;
        }
        if (e.residual) j.res = e.residual(b), j.res_ld = e.residual_ld;
        j.dst = e.dst.row(b, 0), j.dst_ld = e.dst.act->ld;
        if (e.dst2.act) j.dst2 = e.dst2.row(b, 0), j.dst2_ld = e.dst2.act->ld;
        ph.norms.push_back(j);
      }
    return ph;
  }

  // ---- MLPs (Sequential of Linear, LayerNorm, ReLU, Identity) ----
  // Lowers the layers in order from `in`; the last Linear writes to `out` when given (else to a new
  // buffer). Returns where the result is.
  Columns mlp(const Sequential<float>& seq, Columns in, std::vector<Phase>& phases, int64_t col_tile,
              const std::function<float*(int64_t)>& out = nullptr) {
    size_t last_linear = seq.size();
    for (size_t i = 0; i < seq.size(); ++i)
      if (dynamic_cast<const Linear<float>*>(seq[i].get())) last_linear = i;
    for (size_t i = 0; i < seq.size(); ++i) {
      const Module<float>* layer = seq[i].get();
      const bool relu_next = i + 1 < seq.size() && dynamic_cast<const ReLU<float>*>(seq[i + 1].get());
      if (const auto* lin = dynamic_cast<const Linear<float>*>(layer)) {
        const int64_t width = lin->options().out_features;
        Columns next;
        if (i == last_linear && out) {
          next = Columns{in.count, width, 0, out};
        } else {
          next = dense_columns(arena_.floats(in.count * round_up(width, kDepthAlign)), in.count, width,
                               round_up(width, kDepthAlign));
        }
        const bool norm_next = i + 1 < seq.size() && dynamic_cast<const LayerNorm<float>*>(seq[i + 1].get());
        GemmSettings s;
        s.relu = relu_next && !norm_next;
        s.col_tile = col_tile;
        Phase ph;
        ph.gemms.push_back(linear(*lin, in, next.at, s));
        phases.push_back(std::move(ph));
        in = std::move(next);
        if (s.relu) ++i;  // the ReLU is applied on store
      } else if (const auto* ln = dynamic_cast<const LayerNorm<float>*>(layer)) {
        phases.push_back(layer_norm(*ln, in, relu_next));
        if (relu_next) ++i;
      } else if (dynamic_cast<const ReLU<float>*>(layer)) {
        phases.push_back(relu_pass(in));
      } else if (!dynamic_cast<const Identity<float>*>(layer)) {
        fail("InferencePlan: cannot plan a ", layer->type_name(), " layer inside a Sequential");
      }
    }
    return in;
  }
  std::vector<float*> column_pointers(const Columns& c) {
    std::vector<float*> rows;
    for (int64_t i = 0; i < c.count; ++i) rows.push_back(c.at(i));
    return rows;
  }
  Phase layer_norm(const LayerNorm<float>& ln, const Columns& x, bool relu) {
    const LayerNormOptions& o = ln.options();
    FOREDIFF_CHECK(o.elementwise_affine && o.normalized_shape.size() == 1 && o.normalized_shape[0] == x.width,
                   "InferencePlan: a LayerNorm over ", to_string(o.normalized_shape), " cannot normalise ", x.width,
                   " values");
    const float* gamma = arena_.copy(ln.weight.value());
    const float* beta = arena_.copy(ln.bias.value());
    Phase ph;
    ph.loops.push_back(RowLoop{x.count, [rows = column_pointers(x), n = x.width, gamma, beta, eps = o.eps, relu](
                                            int64_t r0, int64_t r1, int) {
                                 for (int64_t r = r0; r < r1; ++r)
                                   layer_norm_row(rows[static_cast<size_t>(r)], n, gamma, beta, eps, relu);
                               }});
    return ph;
  }
  Phase relu_pass(const Columns& x) {
    Phase ph;
    ph.loops.push_back(RowLoop{x.count, [rows = column_pointers(x), n = x.width](int64_t r0, int64_t r1, int) {
                                 for (int64_t r = r0; r < r1; ++r)
                                   for (int64_t c = 0; c < n; ++c)
                                     rows[static_cast<size_t>(r)][c] = std::max(rows[static_cast<size_t>(r)][c], 0.0f);
                               }});
    return ph;
  }

  // ---- observation encoder (the family's observation part) ----
  void lower_observation(const PolicyConfig& cfg) {
    const int64_t BT = B_ * cfg.n_obs_steps;
    switch (cfg.parts().observation) {
      case ObservationKind::kLowDim:  // the plan stages the normalised states straight into G
        buffers.state = buffers.condition;
        buffers.state_ld = cfg.state_dim;
        buffers.state_batch_ld = buffers.condition_ld;
        break;
      case ObservationKind::kPointCloud:
        FOREDIFF_CHECK(policy_.obs_encoder, "InferencePlan: the policy has no observation encoder");
        buffers.state_ld = round_up(cfg.state_dim, kDepthAlign);
        buffers.state_batch_ld = cfg.n_obs_steps * buffers.state_ld;
        buffers.state = arena_.floats(BT * buffers.state_ld);
        lower_point_cloud_encoder(*policy_.obs_encoder, cfg.n_obs_steps);
        break;
      case ObservationKind::kImage:
        FOREDIFF_CHECK(policy_.image_encoder, "InferencePlan: the image policy has no image encoder");
        lower_image_encoder(*policy_.image_encoder, cfg);
        break;
    }
  }

  // The image policy's encoder (models/image_encoder.hpp) on the B * n_obs_steps frames: per camera its
  // trunk lowered by image_lowering.hpp (robomimic's VisualCore with its ReLU feature activation, or the
  // average-pooled ResNet18), the cameras side by side; frame t of batch element b writes its feature
  // [the keys' features in the encoder's order] to G at b, t * f, agent_pos's normalised values staged
  // there directly (the encoders append them as they are).
  void lower_image_encoder(const ImageObsEncoder<float>& enc, const PolicyConfig& cfg) {
    const int64_t frames = cfg.n_obs_steps, BT = B_ * frames, f = cfg.frame_feature_dim();
    float* g = buffers.condition;
    const int64_t ldc = buffers.condition_ld;
    auto feature = [g, ldc, frames, f](int64_t offset) {
      return [g, ldc, frames, f, offset](int64_t bt) {
        return g + (bt / frames) * ldc + (bt % frames) * f + offset;
      };
    };
    ImageLowering low(arena_, weights_, opt_.fma_weights_in_panels);
    std::vector<Phase> phases;
    int64_t offset = 0;
    // One camera: its staging and the shape its trunk sees (cropped where crop_h > 0).
    auto camera = [&](const RgbKey& k, int64_t crop_h, int64_t crop_w, bool imagenet) {
      CameraInput c;
      c.key = k.name, c.channels = k.channels, c.height = k.height, c.width = k.width, c.imagenet = imagenet;
      c.crop_h = crop_h > 0 ? crop_h : k.height, c.crop_w = crop_h > 0 ? crop_w : k.width;
      c.top = center_crop_offset(k.height, c.crop_h), c.left = center_crop_offset(k.width, c.crop_w);
      buffers.cameras.push_back(c);
      return ImageShape{BT, k.channels, c.crop_h, c.crop_w};
    };
    auto add = [&](LoweredImageEncoder&& lowered) {
      buffers.cameras.back().images = lowered.images;
      phases = side_by_side(std::move(phases), std::move(lowered.phases));
      offset += lowered.feature_dim;
    };
    auto state = [&](const LowDimKey& k) {
      FOREDIFF_CHECK(k.name == DiffusionPolicy<float>::kImageStateKey && k.dim == cfg.state_dim,
                     "InferencePlan: the image encoder's low-dim key '", k.name, "' is not agent_pos of ",
                     cfg.state_dim, " values");
      buffers.state = g + offset, buffers.state_ld = f, buffers.state_batch_ld = ldc;
      offset += k.dim;
    };
    if (const auto* rm = dynamic_cast<const RobomimicObsEncoder<float>*>(&enc)) {
      const RobomimicObsEncoderOptions& o = rm->options();
      for (const std::string& name : o.order) {
        const auto is = [&name](const auto& k) { return k.name == name; };
        const auto rgb = std::find_if(o.rgb.begin(), o.rgb.end(), is);
        if (rgb == o.rgb.end()) {
          state(*std::find_if(o.low_dim.begin(), o.low_dim.end(), is));  // the encoder checked its order
          continue;
        }
        const ImageShape in = camera(*rgb, o.crop_h, o.crop_w, false);
        add(low.visual_core(*rm->obs_nets->at(name), in, feature(offset), o.feature_activation));
      }
    } else if (const auto* mi = dynamic_cast<const MultiImageObsEncoder<float>*>(&enc)) {
      const MultiImageObsEncoderOptions& o = mi->options();  // keys sorted, rgb first
      for (const RgbKey& k : o.rgb) {
        const ImageShape in = camera(k, o.crop_h, o.crop_w, o.imagenet_norm);
        add(low.resnet18_pooled(*mi->key_model_map->at(k.name), in, feature(offset)));
      }
      for (const LowDimKey& k : o.low_dim) state(k);
    } else {
      fail("InferencePlan: cannot plan the image encoder ", enc.type_name());
    }
    FOREDIFF_CHECK(offset == f && buffers.state, "InferencePlan: the image encoder gives ", offset,
                   " features per frame (agent_pos ", buffers.state ? "included" : "missing",
                   "), the config ", f);
    for (Phase& ph : phases) program.prologue.push_back(std::move(ph));
    cost.action_flops += low.flops;
    cost.action_bytes += low.weight_bytes;
  }

  // DP3's encoder: PointNet per point, max over points, projection, LayerNorm; beside it the state MLP.
  // Frame t of batch element b writes its feature [point feature | state feature] to G at b, t * f.
  void lower_point_cloud_encoder(const Dp3Encoder<float>& enc, int64_t frames) {
    const Dp3EncoderOptions& eo = enc.options();
    const int64_t N = opt_.num_points, BT = B_ * frames, P = BT * N, f = eo.feature_dim();
    const int64_t point_tile = 96;  // columns per sweep: keeps a tile of point rows in cache
    buffers.points_ld = kDepthAlign;
    FOREDIFF_CHECK(eo.point_channels() <= buffers.points_ld, "InferencePlan: ", eo.point_channels(),
                   " point channels do not fit");
    buffers.points = arena_.floats(P * buffers.points_ld);
    float* g = buffers.condition;
    const int64_t ldc = buffers.condition_ld;
    auto feature = [g, ldc, frames, f](int64_t offset) {
      return [g, ldc, frames, f, offset](int64_t bt) { return g + (bt / frames) * ldc + (bt % frames) * f + offset; };
    };

    std::vector<Phase> points;
    const Columns per_point = mlp(*enc.extractor->mlp,
                                  dense_columns(buffers.points, P, eo.point_channels(), buffers.points_ld), points,
                                  point_tile);
    const int64_t C = per_point.width, ld = per_point.depth;
    float* pooled = arena_.floats(BT * ld);
    {  // max over each frame's N points
      const float* h = per_point.at(0);
      Phase mx;
      mx.loops.push_back(RowLoop{BT, [h, pooled, C, ld, N](int64_t b0, int64_t b1, int) {
                                   for (int64_t bt = b0; bt < b1; ++bt) {
                                     float* o = pooled + bt * ld;
                                     for (int64_t c = 0; c < C; ++c) o[c] = h[bt * N * ld + c];
                                     for (int64_t p = 1; p < N; ++p) {
                                       const float* r = h + (bt * N + p) * ld;
                                       for (int64_t c = 0; c < C; ++c) o[c] = std::max(o[c], r[c]);
                                     }
                                   }
                                 }});
      points.push_back(std::move(mx));
    }
    mlp(*enc.extractor->final_projection, dense_columns(pooled, BT, C, ld), points, 0, feature(0));

    std::vector<Phase> state;
    mlp(*enc.state_mlp, dense_columns(buffers.state, BT, eo.state_dim, buffers.state_ld), state, 0,
        feature(eo.encoder_output_dim));
    for (Phase& ph : side_by_side(std::move(points), std::move(state))) program.prologue.push_back(std::move(ph));
  }

  // ---- conditioning: the foresight head G -> G_hat, written after G ----
  void lower_foresight_head(int64_t G) {
    const auto& predictor = policy_.feature_predictor();
    FOREDIFF_CHECK(predictor, "InferencePlan: the U-Net takes an extra condition but the policy has no foresight head");
    float* c = buffers.condition;
    const int64_t ldc = buffers.condition_ld;
    Columns g{B_, G, round_up(G, kDepthAlign), [c, ldc](int64_t b) { return c + b * ldc; }};
    mlp(*predictor->model, g, program.prologue, 0, [c, ldc, G](int64_t b) { return c + b * ldc + G; });
  }

  // ---- the U-Net ----
  // mish(step embedding) of every sampling step's model time.
  void step_embeddings(ConditionalUnet1D<float>& unet) {
    NoGradGuard no_grad;
    for (double t : schedule_.times) {
      const Tensor<float> emb = unet.step_embedding(Tensor<float>::full({1}, static_cast<float>(t))).value();
      std::vector<float> m;
      for (int64_t j = 0; j < emb.numel(); ++j) m.push_back(mish_reference(emb.data()[j]));
      step_embedding_mish_.push_back(std::move(m));
    }
  }

  void lower_unet(const ConditionalUnet1D<float>& unet, int64_t horizon) {
    const auto& down = unet.down_stages();
    const auto& mid = unet.mid_blocks();
    const auto& up = unet.up_stages();
    const int64_t action_dim = unet.options().input_dim;
    FOREDIFF_CHECK(up.size() <= down.size(), "InferencePlan: more up stages than down stages");
    buffers.trajectory = activation(action_dim, horizon);
    buffers.model_output = arena_.floats(B_ * horizon * action_dim);
    const size_t film_phase = program.denoiser.size();
    program.denoiser.push_back(Phase{});  // filled once every block's FiLM is known

    // Down stage i's output is the skip of up stage n - 1 - i (the U-Net pops its skips in reverse), which
    // reads it from the second half of its concatenated input.
    const size_t n = down.size();
    std::vector<int64_t> level_length(n);
    {
      int64_t L = horizon;
      for (size_t i = 0; i < n; ++i) {
        level_length[i] = L;
        if (dynamic_cast<const Downsample1d<float>*>(down[i].resample.get())) L /= 2;
      }
    }
    std::vector<const Activation*> concat(up.size());
    for (size_t k = 0; k < up.size(); ++k)
      concat[k] = &activation(up[k].block1->in_channels(), level_length[n - 1 - k]);
    const Activation& final_in = activation(unet.final_block().conv().options().in_channels, horizon);
    // Where the output of the stage before up stage k goes: the first half of its input.
    auto up_input = [&](size_t k) { return k < up.size() ? ChannelSlice{concat[k], 0} : ChannelSlice{&final_in, 0}; };

    const Activation* x = &buffers.trajectory;
    for (size_t i = 0; i < n; ++i) {
      const Stage& s = down[i];
      const int64_t C = s.block2->out_channels();
      const Activation& h1 = activation(C, x->L);
      residual_block(*s.block1, *x, ChannelSlice{&h1, 0}, ChannelSlice{});
      const size_t k = n - 1 - i;
      const ChannelSlice skip =
          k < up.size() ? ChannelSlice{concat[k], concat[k]->C - C} : ChannelSlice{};
      const Activation& h2 = activation(C, x->L);
      residual_block(*s.block2, h1, ChannelSlice{&h2, 0}, skip);
      x = &h2;
      if (const auto* ds = dynamic_cast<const Downsample1d<float>*>(s.resample.get())) {
        const Activation& d = activation(C, x->L / 2);
        int64_t L_out = 0;
        Phase ph;
        ph.gemms.push_back(conv(*ds->conv, *x, [&d](int64_t b, int64_t l) { return d.row(b, l); }, &L_out));
        FOREDIFF_CHECK(L_out == d.L, "InferencePlan: a downsampling stage gives ", L_out, " positions, not ", d.L);
        program.denoiser.push_back(std::move(ph));
        x = &d;
      } else {
        require_identity(*s.resample, "down");
      }
    }
    for (size_t j = 0; j < mid.size(); ++j) {
      const bool last = j + 1 == mid.size();
      const ChannelSlice dst = last ? up_input(0) : ChannelSlice{&activation(mid[j]->out_channels(), x->L), 0};
      residual_block(*mid[j], *x, dst, ChannelSlice{});
      x = dst.act;
    }
    for (size_t k = 0; k < up.size(); ++k) {
      const Stage& s = up[k];
      const int64_t C = s.block2->out_channels();
      const Activation& in = *concat[k];
      const Activation& h1 = activation(C, in.L);
      residual_block(*s.block1, in, ChannelSlice{&h1, 0}, ChannelSlice{});
      if (const auto* us = dynamic_cast<const Upsample1d<float>*>(s.resample.get())) {
        const Activation& h2 = activation(C, in.L);
        residual_block(*s.block2, h1, ChannelSlice{&h2, 0}, ChannelSlice{});
        program.denoiser.push_back(upsample(*us->conv, h2, up_input(k + 1)));
      } else {
        require_identity(*s.resample, "up");
        residual_block(*s.block2, h1, up_input(k + 1), ChannelSlice{});
      }
    }
    FOREDIFF_CHECK(final_in.L == horizon, "InferencePlan: the U-Net's stages do not return to the horizon");

    // final_conv: Conv1dBlock, then the 1x1 Conv1d to the action dimension into model_output.
    const Conv1dBlock<float>& fb = unet.final_block();
    const ScratchRows s = scratch(fb.out_channels(), horizon);
    int64_t L_out = 0;
    Phase c;
    c.gemms.push_back(conv(fb.conv(), final_in, [s](int64_t b, int64_t l) { return s.row(b, l); }, &L_out));
    program.denoiser.push_back(std::move(c));
    const Activation& fh = activation(fb.out_channels(), horizon);
    NormEpilogue e;
    e.dst = ChannelSlice{&fh, 0};
    program.denoiser.push_back(group_norm(fb.norm(), s, e));
    float* mo = buffers.model_output;
    Phase last;
    last.gemms.push_back(conv(unet.final_projection(), fh,
                              [mo, horizon, action_dim](int64_t b, int64_t l) { return mo + (b * horizon + l) * action_dim; },
                              &L_out));
    program.denoiser.push_back(std::move(last));

    const int64_t B = B_;
    program.denoiser[film_phase].loops.push_back(RowLoop{
        static_cast<int64_t>(films_.size()), [films = films_, B](int64_t i0, int64_t i1, int step) {
          for (int64_t i = i0; i < i1; ++i) {
            const FilmBlock& f = films[static_cast<size_t>(i)];
            const float* tp = f.step_part + step * f.F;
            for (int64_t b = 0; b < B; ++b)
              for (int64_t c = 0; c < f.F; ++c) f.film[b * f.F + c] = tp[c] + f.observation_part[b * f.F + c];
          }
        }});
  }
  using Stage = ConditionalUnet1D<float>::Stage;
  static void require_identity(const Module<float>& m, const char* where) {
    FOREDIFF_CHECK(dynamic_cast<const Identity<float>*>(&m), "InferencePlan: cannot plan a ", m.type_name(),
                   " as the resampling of a ", where, " stage");
  }

  // The FiLM of one block: its Linear's weight split into the step-embedding columns (a table per
  // sampling step, here) and the condition columns (a GEMM on mish([G | G_hat]) once per action).
  FilmBlock film(const ConditionalResidualBlock1D<float>& block) {
    const Linear<float>& lin = *block.cond_linear;
    const Tensor<float> w = lin.weight.value().contiguous();
    const int64_t F = w.size(0), cond = block.cond_dim(), dsed = step_embed_dim_;
    FOREDIFF_CHECK(w.size(1) == cond && cond > dsed, "InferencePlan: a FiLM Linear reads ", w.size(1),
                   " values, its block's condition has ", cond);
    FilmBlock fb;
    fb.F = F;
    fb.observation_part = arena_.floats(B_ * F);
    fb.film = arena_.floats(B_ * F);
    float* table = arena_.floats(static_cast<int64_t>(step_embedding_mish_.size()) * F);
    for (size_t s = 0; s < step_embedding_mish_.size(); ++s)
      for (int64_t c = 0; c < F; ++c) {
        double acc = 0;
        for (int64_t j = 0; j < dsed; ++j)
          acc += static_cast<double>(w.data()[c * cond + j]) * step_embedding_mish_[s][static_cast<size_t>(j)];
        table[static_cast<int64_t>(s) * F + c] = static_cast<float>(acc);
      }
    fb.step_part = table;
    float* cm = condition_mish_;
    const int64_t ldc = buffers.condition_ld;
    float* obs = fb.observation_part;
    GemmSettings gs;
    gs.weight_offset = dsed;
    gs.used_inputs = cond - dsed;
    film_projections_.gemms.push_back(linear(lin, Columns{B_, cond - dsed, ldc, [cm, ldc](int64_t b) { return cm + b * ldc; }},
                                             [obs, F](int64_t b) { return obs + b * F; }, gs));
    films_.push_back(fb);
    return fb;
  }

  // One ConditionalResidualBlock1D: x -> dst (and dst2).
  void residual_block(const ConditionalResidualBlock1D<float>& block, const Activation& x, ChannelSlice dst,
                      ChannelSlice dst2) {
    const Conv1dBlock<float>& first = *(*block.blocks)[0];
    const Conv1dBlock<float>& second = *(*block.blocks)[1];
    const int64_t C = block.out_channels(), L = x.L;
    FOREDIFF_CHECK(block.in_channels() <= x.C, "InferencePlan: a residual block reads ", block.in_channels(),
                   " channels of an input with ", x.C);
    for (const ChannelSlice& d : {dst, dst2})
      FOREDIFF_CHECK(!d.act || (d.act->L == L && d.c0 + C <= d.act->C), "InferencePlan: a residual block's ", C,
                     " x ", L, " output does not fit its destination");
    int64_t L_out = 0;
    const ScratchRows s0 = scratch(C, L);
    Phase a;
    a.gemms.push_back(conv(first.conv(), x, [s0](int64_t b, int64_t l) { return s0.row(b, l); }, &L_out));
    ScratchRows sr;
    if (block.residual_conv) {
      sr = scratch(C, L);
      a.gemms.push_back(conv(*block.residual_conv, x, [sr](int64_t b, int64_t l) { return sr.row(b, l); }, &L_out));
    }
    program.denoiser.push_back(std::move(a));

    const FilmBlock fb = film(block);
    NormEpilogue with_film;
    with_film.film = fb.film;
    with_film.film_ld = fb.F;
    with_film.film_scale = block.film_scale();
    FOREDIFF_CHECK(fb.F == (block.film_scale() ? 2 * C : C), "InferencePlan: a FiLM Linear gives ", fb.F,
                   " values for ", C, " channels");
    const Activation& h = activation(C, L);
    with_film.dst = ChannelSlice{&h, 0};
    program.denoiser.push_back(group_norm(first.norm(), s0, with_film));

    const ScratchRows s1 = scratch(C, L);
    Phase c;
    c.gemms.push_back(conv(second.conv(), h, [s1](int64_t b, int64_t l) { return s1.row(b, l); }, &L_out));
    program.denoiser.push_back(std::move(c));

    NormEpilogue with_residual;
    if (block.residual_conv) {
      with_residual.residual = [sr](int64_t b) { return sr.row(b, 0); };
      with_residual.residual_ld = sr.ld;
    } else {
      with_residual.residual = [x](int64_t b) { return x.row(b, 0); };
      with_residual.residual_ld = x.ld;
    }
    with_residual.dst = dst, with_residual.dst2 = dst2;
    program.denoiser.push_back(group_norm(second.norm(), s1, with_residual));
  }

  const DiffusionPolicy<float>& policy_;
  const SamplingSchedule& schedule_;
  LoweringOptions opt_;
  PlanArena& arena_;
  std::vector<std::unique_ptr<PackedWeights>>& weights_;
  int64_t B_ = 1, pad_ = 1, step_embed_dim_ = 0;
  float* condition_mish_ = nullptr;
  std::deque<Activation> activations_;
  std::vector<std::vector<float>> step_embedding_mish_;
  std::vector<FilmBlock> films_;
  Phase film_projections_;
};

}  // namespace infer
}  // namespace forediff
