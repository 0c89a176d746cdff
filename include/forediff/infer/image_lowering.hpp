// Lowering of the image encoders' trunks into plan phases: robomimic's VisualCore (ResNet18Conv,
// SpatialSoftmax, Flatten, Linear, and the encoder's ReLU feature activation) and torchvision's ResNet18
// with its global average pool (diffusion_policy's MultiImageObsEncoder), for F frames of one camera.
//
// Activations are channel-last, one row of ld floats per position (frame, row, column). A convolution is
// one GEMM on the plan's kernels (kernels.hpp / avx512_panels.hpp) whose column for an output position is
// its receptive field, gathered by an im2col phase into rows of (kh, kw, channel) values (on weights in
// panels straight into the staged layout the panel kernels read, so the GEMM copies nothing more); a 1x1
// convolution without padding reads its input rows in place. GroupNorm is one pass with the ReLU and the
// residual add of a BasicBlock fused in; the stem's GroupNorm + ReLU is followed by the max pool. A
// block's shortcut convolution and its norm run in the phases of the block's first convolution. All
// buffers are in the plan's arena: running the phases allocates nothing.
//
// The entry points take the module and the input shape, hand out the images' buffer ([F][C][H][W], as
// the module takes them: cropped and normalised by the caller) and write frame f's features at
// out + f * out_ld, so a policy's plan can point them into its global condition.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstring>
#include <functional>
#include <limits>
#include <memory>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/infer/arena.hpp"
#include "forediff/infer/executor.hpp"
#include "forediff/infer/kernels.hpp"
#include "forediff/infer/panels.hpp"
#include "forediff/models/image_encoder.hpp"
#include "forediff/models/resnet.hpp"

namespace forediff {
namespace infer {

// The images one lowered encoder reads: frames x channels x height x width.
struct ImageShape {
  int64_t frames = 1, channels = 3, height = 76, width = 76;
};

// A channel-last image activation: frames x H x W positions, row (f, h, w) of ld floats holding C
// channels.
struct ImageActivation {
  float* base = nullptr;
  int64_t frames = 0, H = 0, W = 0, C = 0, ld = 0;
  int64_t positions() const { return frames * H * W; }
  float* at(int64_t f, int64_t h, int64_t w) const { return base + ((f * H + h) * W + w) * ld; }
};

// What a lowered encoder needs from its caller: its phases (to run in this order, after the images are
// staged) and where the images go.
struct LoweredImageEncoder {
  std::vector<Phase> phases;
  float* images = nullptr;  // [frames][channels][height][width]
  int64_t feature_dim = 0;
};

class ImageLowering {
 public:
  // Packed weights go to `weights` (float32, in panels when fma_weights_in_panels), activations to `arena`.
  ImageLowering(PlanArena& arena, std::vector<std::unique_ptr<PackedWeights>>& weights,
                bool fma_weights_in_panels)
      : arena_(arena), weights_(weights), panels_(fma_weights_in_panels) {}

  // Where frame f's features go (a policy's plan points them into its global condition).
  using FrameOutput = std::function<float*(int64_t frame)>;

  // robomimic's VisualCore: frame f's feature_dim features (ReLU'd when feature_relu, as the
  // RobomimicObsEncoder's feature activation) at out + f * out_ld, or at out(f).
  LoweredImageEncoder visual_core(const VisualCore<float>& core, const ImageShape& in, float* out,
                                  int64_t out_ld, bool feature_relu) {
    return visual_core(
        core, in, [out, out_ld](int64_t f) { return out + f * out_ld; }, feature_relu);
  }
  LoweredImageEncoder visual_core(const VisualCore<float>& core, const ImageShape& in, const FrameOutput& out,
                                  bool feature_relu) {
    const VisualCoreOptions& o = core.options();
    FOREDIFF_CHECK(
        in.channels == o.input_channels && in.height == o.height && in.width == o.width && in.frames > 0,
        "ImageLowering: VisualCore takes ", o.input_channels, " x ", o.height, " x ", o.width,
        " images, not ", in.frames, " frames of ", in.channels, " x ", in.height, " x ", in.width);
    const Sequential<float>& nets = *core.nets;
    const auto* trunk = nets.size() == 4 ? dynamic_cast<const ResNet18Conv<float>*>(nets[0].get()) : nullptr;
    const auto* pool = nets.size() == 4 ? dynamic_cast<const SpatialSoftmax<float>*>(nets[1].get()) : nullptr;
    const auto* head = nets.size() == 4 ? dynamic_cast<const Linear<float>*>(nets[3].get()) : nullptr;
    FOREDIFF_CHECK(
        trunk && pool && head && pool->nets,
        "ImageLowering: a VisualCore must be ResNet18Conv, SpatialSoftmax (with keypoints), Flatten, "
        "Linear");
    LoweredImageEncoder r;
    std::vector<std::shared_ptr<UnaryModule<float>>> layers;
    for (size_t i = 0; i < trunk->nets->size(); ++i) layers.push_back((*trunk->nets)[i]);
    const ImageActivation h = lower_trunk(layers, in, &r);
    const ImageActivation kp = conv(*pool->nets, h, r.phases);
    const int64_t K = kp.C, D = 2 * K;
    FOREDIFF_CHECK(head->options().in_features == D && pool->pos_x.numel() == kp.H * kp.W,
                   "ImageLowering: the SpatialSoftmax gives ", D, " values for a feature map of ", kp.H,
                   " x ", kp.W, "; the Linear takes ", head->options().in_features);
    const int64_t feat_ld = round_up(D, kDepthAlign);
    float* feat = arena_.floats(in.frames * feat_ld);
    r.phases.push_back(spatial_softmax(*pool, kp, feat, feat_ld));
    const Tensor<float> w = head->weight.value().contiguous();
    const int64_t rows = w.size(0);
    GemmTask g;
    g.w = pack(
        rows, feat_ld,
        [&](int64_t co, float* row) { std::copy(w.data() + co * D, w.data() + (co + 1) * D, row); },
        head->bias.value());
    for (int64_t f = 0; f < in.frames; ++f) {
      g.in.push_back(feat + f * feat_ld);
      g.out.push_back(out(f));
    }
    g.relu = feature_relu;
    account(g, D);
    Phase ph;
    ph.gemms.push_back(std::move(g));
    r.phases.push_back(std::move(ph));
    r.feature_dim = rows;
    return r;
  }

  // torchvision's ResNet18 with fc = Identity: frame f's 512 averaged features at out + f * out_ld, or
  // at out(f).
  LoweredImageEncoder resnet18_pooled(const ResNet18<float>& net, const ImageShape& in, float* out,
                                      int64_t out_ld) {
    return resnet18_pooled(net, in, [out, out_ld](int64_t f) { return out + f * out_ld; });
  }
  LoweredImageEncoder resnet18_pooled(const ResNet18<float>& net, const ImageShape& in,
                                      const FrameOutput& out) {
    FOREDIFF_CHECK(
        in.channels == net.options().input_channels && in.frames > 0 && in.height > 0 && in.width > 0,
        "ImageLowering: ResNet18 takes ", net.options().input_channels, "-channel images, not ", in.frames,
        " frames of ", in.channels, " x ", in.height, " x ", in.width);
    FOREDIFF_CHECK(net.avgpool->output_h() == 1 && net.avgpool->output_w() == 1,
                   "ImageLowering: only ResNet18's global average pool can be planned");
    LoweredImageEncoder r;
    const ImageActivation h = lower_trunk(net.trunk(), in, &r);
    const int64_t P = h.H * h.W, C = h.C;
    const float* src = h.base;
    const int64_t ld = h.ld;
    std::vector<float*> dst;
    for (int64_t f = 0; f < in.frames; ++f) dst.push_back(out(f));
    Phase ph;
    ph.loops.push_back(RowLoop{in.frames, [src, dst, P, C, ld](int64_t f0, int64_t f1, int) {
                                 for (int64_t f = f0; f < f1; ++f)
                                   for (int64_t c = 0; c < C; ++c) {
                                     double s = 0;
                                     for (int64_t p = 0; p < P; ++p) s += src[(f * P + p) * ld + c];
                                     dst[static_cast<size_t>(f)][c] =
                                         static_cast<float>(s / static_cast<double>(P));
                                   }
                               }});
    r.phases.push_back(std::move(ph));
    r.feature_dim = C;
    return r;
  }

  // FLOPs (2 per multiply-add) and weight bytes of what was lowered so far.
  double flops = 0, weight_bytes = 0;

 private:
  [[noreturn]] static void fail(const std::string& what) { throw Error(what); }

  ImageActivation activation(int64_t frames, int64_t H, int64_t W, int64_t C) {
    const int64_t ld = round_up(C, kDepthAlign);
    return ImageActivation{arena_.floats(frames * H * W * ld), frames, H, W, C, ld};
  }

  // fill_row(r, row) writes weight row r (depth values, zeroed before), as PackedWeights::pack_rows takes it.
  template <class FillRow>
  PackedWeights* pack(int64_t rows, int64_t depth, FillRow fill_row, const Tensor<float>& bias) {
    weights_.push_back(std::make_unique<PackedWeights>());
    PackedWeights* w = weights_.back().get();
    w->pack_rows(rows, depth, WeightType::kFloat32, fill_row, panels_);
    if (bias.defined()) {
      const Tensor<float> b = bias.contiguous();
      for (int64_t r = 0; r < rows; ++r) w->bias[static_cast<size_t>(r)] = b.data()[r];
    }
    return w;
  }
  void account(const GemmTask& g, int64_t used_depth) {
    flops += 2.0 * static_cast<double>(g.w->rows) * static_cast<double>(used_depth) *
             static_cast<double>(g.in.size());
    weight_bytes += static_cast<double>(g.w->bytes());
  }

  // The images [F][C][H][W] into a channel-last activation (one phase).
  ImageActivation stage_images(const ImageShape& in, LoweredImageEncoder* r) {
    r->images = arena_.floats(in.frames * in.channels * in.height * in.width);
    // Rows of exactly C values (not padded): the first convolution's im2col copies whole runs of taps.
    ImageActivation a{arena_.floats(in.frames * in.height * in.width * in.channels),
                      in.frames,
                      in.height,
                      in.width,
                      in.channels,
                      in.channels};
    const float* src = r->images;
    Phase ph;
    ph.loops.push_back(RowLoop{in.frames * in.height, [a, src](int64_t i0, int64_t i1, int) {
                                 for (int64_t i = i0; i < i1; ++i) {
                                   const int64_t f = i / a.H, h = i % a.H;
                                   for (int64_t c = 0; c < a.C; ++c) {
                                     const float* s = src + ((f * a.C + c) * a.H + h) * a.W;
                                     for (int64_t w = 0; w < a.W; ++w) a.at(f, h, w)[c] = s[w];
                                   }
                                 }
                               }});
    r->phases.push_back(std::move(ph));
    return a;
  }

  // conv1, bn1, relu, maxpool, layer1..layer4 (Sequentials of BasicBlocks) from the staged images.
  ImageActivation lower_trunk(const std::vector<std::shared_ptr<UnaryModule<float>>>& layers,
                              const ImageShape& in, LoweredImageEncoder* r) {
    ImageActivation h = stage_images(in, r);
    for (size_t i = 0; i < layers.size(); ++i) {
      const Module<float>* m = layers[i].get();
      if (const auto* c = dynamic_cast<const Conv2d<float>*>(m)) {
        h = conv(*c, h, r->phases);
        const auto* gn =
            i + 1 < layers.size() ? dynamic_cast<const GroupNorm<float>*>(layers[i + 1].get()) : nullptr;
        if (gn) {
          const bool relu = i + 2 < layers.size() && dynamic_cast<const ReLU<float>*>(layers[i + 2].get());
          Phase ph;
          ph.loops.push_back(group_norm(*gn, h, nullptr, relu, h));
          r->phases.push_back(std::move(ph));
          i += relu ? 2 : 1;
        }
      } else if (const auto* mp = dynamic_cast<const MaxPool2d<float>*>(m)) {
        h = max_pool(mp->options(), h, r->phases);
      } else if (const auto* seq = dynamic_cast<const Sequential<float>*>(m)) {
        for (size_t j = 0; j < seq->size(); ++j) {
          const auto* block = dynamic_cast<const BasicBlock<float>*>((*seq)[j].get());
          if (!block)
            fail("ImageLowering: cannot plan a " + (*seq)[j]->type_name() + " inside a ResNet layer");
          h = basic_block(*block, h, r->phases);
        }
      } else if (const auto* block = dynamic_cast<const BasicBlock<float>*>(m)) {
        h = basic_block(*block, h, r->phases);
      } else {
        fail("ImageLowering: cannot plan a " + m->type_name() + " in a ResNet trunk");
      }
    }
    return h;
  }

  // relu(bn2(conv2(relu(bn1(conv1(x))))) + shortcut(x)).
  ImageActivation basic_block(const BasicBlock<float>& b, const ImageActivation& x,
                              std::vector<Phase>& phases) {
    std::vector<Phase> first, shortcut;
    const ImageActivation a = conv(*b.conv1, x, first);
    ImageActivation s = x;
    const GroupNorm<float>* sgn = nullptr;
    if (b.downsample) {
      const auto* sc =
          b.downsample->size() == 2 ? dynamic_cast<const Conv2d<float>*>((*b.downsample)[0].get()) : nullptr;
      sgn = b.downsample->size() == 2 ? dynamic_cast<const GroupNorm<float>*>((*b.downsample)[1].get())
                                      : nullptr;
      if (!sc || !sgn) fail("ImageLowering: a BasicBlock's downsample must be Conv2d, GroupNorm");
      s = conv(*sc, x, shortcut);
    }
    for (Phase& ph : side_by_side(std::move(first), std::move(shortcut))) phases.push_back(std::move(ph));
    Phase norms;
    norms.loops.push_back(group_norm(*b.bn1, a, nullptr, true, a));
    if (sgn) norms.loops.push_back(group_norm(*sgn, s, nullptr, false, s));
    phases.push_back(std::move(norms));
    const ImageActivation c = conv(*b.conv2, a, phases);
    FOREDIFF_CHECK(s.C == c.C && s.H == c.H && s.W == c.W, "ImageLowering: a BasicBlock's shortcut gives ",
                   s.C, " x ", s.H, " x ", s.W, ", its second convolution ", c.C, " x ", c.H, " x ", c.W);
    Phase out;
    out.loops.push_back(group_norm(*b.bn2, c, &s, true, c));
    phases.push_back(std::move(out));
    return c;
  }

  // A Conv2d as one GEMM (after an im2col phase unless it is 1x1 without padding); returns its raw output.
  ImageActivation conv(const Conv2d<float>& layer, const ImageActivation& x, std::vector<Phase>& phases) {
    const Conv2dLayerOptions& o = layer.options();
    const int64_t k = o.kernel_size, s = o.stride, p = o.padding, cin = o.in_channels, cout = o.out_channels;
    FOREDIFF_CHECK(cin == x.C, "ImageLowering: a Conv2d(", cin, ", ", cout, ") cannot read ", x.C,
                   " channels");
    const int64_t Ho = conv2d_output_size(x.H, k, s, p), Wo = conv2d_output_size(x.W, k, s, p);
    FOREDIFF_CHECK(Ho > 0 && Wo > 0, "ImageLowering: a ", k, " x ", k, " Conv2d does not fit its ", x.H,
                   " x ", x.W, " input");
    const ImageActivation y = activation(x.frames, Ho, Wo, cout);
    const Tensor<float> wt = layer.weight.value().contiguous();  // [Cout, Cin, k, k]
    const float* pw = wt.data();
    GemmTask g;
    if (k == 1 && p == 0 && x.ld % kDepthAlign == 0) {
      g.w = pack(
          cout, x.ld, [&](int64_t co, float* row) { std::copy(pw + co * cin, pw + (co + 1) * cin, row); },
          layer.bias.value());
      for (int64_t f = 0; f < x.frames; ++f)
        for (int64_t oh = 0; oh < Ho; ++oh)
          for (int64_t ow = 0; ow < Wo; ++ow) g.in.push_back(x.at(f, oh * s, ow * s));
    } else {
      const int64_t used = k * k * cin, depth = round_up(used, kDepthAlign);
      g.w = pack(
          cout, depth,
          [&](int64_t co, float* row) {  // row[(kh * k + kw) * cin + ci] = W[co, ci, kh, kw]
            for (int64_t ci = 0; ci < cin; ++ci)
              for (int64_t tap = 0; tap < k * k; ++tap)
                row[tap * cin + ci] = pw[(co * cin + ci) * k * k + tap];
          },
          layer.bias.value());
      // On weights in panels the columns are gathered straight into the layout the panel kernels read
      // (infer/panels.hpp's staged columns: float copies at the staged stride), so the GEMM stages nothing;
      // on the row kernels they are packed at the depth.
      const bool in_place = g.w->panels && !stages_columns(g.w->type);
      const int64_t stride = in_place ? staged_column_stride_bytes(*g.w) / int64_t(sizeof(float)) : depth;
      // The padding depths (and the staged layout's padding columns) stay zero.
      float* col = arena_.floats(in_place ? staged_column_tiles(y.positions()) * kStagedTileColumns * stride
                                          : y.positions() * depth);
      if (in_place) {
        g.staged = reinterpret_cast<unsigned char*>(col);
        g.columns_staged = true;
      }
      Phase gather;
      gather.loops.push_back(RowLoop{
          x.frames * Ho, [x, col, stride, k, s, p, Ho, Wo](int64_t i0, int64_t i1, int) {
            for (int64_t i = i0; i < i1; ++i) {
              const int64_t f = i / Ho, oh = i % Ho;
              for (int64_t ow = 0; ow < Wo; ++ow) {
                float* dst = col + (i * Wo + ow) * stride;
                // Per kernel row, the valid taps in one copy where the input's rows are
                // packed (ld == C: consecutive positions are adjacent), zeros elsewhere.
                const int64_t kw_lo = std::clamp<int64_t>(p - ow * s, 0, k);
                const int64_t kw_hi = std::clamp<int64_t>(x.W + p - ow * s, kw_lo, k);
                for (int64_t kh = 0; kh < k; ++kh, dst += k * x.C) {
                  const int64_t ih = oh * s - p + kh;
                  if (ih < 0 || ih >= x.H) {
                    std::fill(dst, dst + k * x.C, 0.0f);
                    continue;
                  }
                  std::fill(dst, dst + kw_lo * x.C, 0.0f);
                  if (kw_hi > kw_lo) {
                    const float* src = x.at(f, ih, ow * s - p + kw_lo);
                    if (x.ld == x.C)
                      std::memcpy(dst + kw_lo * x.C, src, static_cast<size_t>((kw_hi - kw_lo) * x.C) * 4);
                    else
                      for (int64_t kw = kw_lo; kw < kw_hi; ++kw)
                        std::memcpy(dst + kw * x.C, src + (kw - kw_lo) * x.ld, static_cast<size_t>(x.C) * 4);
                  }
                  std::fill(dst + kw_hi * x.C, dst + k * x.C, 0.0f);
                }
              }
            }
          }});
      phases.push_back(std::move(gather));
      for (int64_t c = 0; c < y.positions(); ++c) g.in.push_back(col + c * stride);
    }
    for (int64_t c = 0; c < y.positions(); ++c) g.out.push_back(y.base + c * y.ld);
    g.col_tile = kColumnTile;
    account(g, k * k * cin);
    Phase ph;
    ph.gemms.push_back(std::move(g));
    phases.push_back(std::move(ph));
    return y;
  }

  // GroupNorm over each frame's positions (statistics in double, as ops/norm.hpp), then + res, then
  // ReLU, into dst (which may be src). One piece of work per (frame, group).
  RowLoop group_norm(const GroupNorm<float>& gn, const ImageActivation& src, const ImageActivation* res,
                     bool relu, const ImageActivation& dst) {
    const GroupNormOptions& o = gn.options();
    FOREDIFF_CHECK(o.num_channels == src.C, "ImageLowering: a GroupNorm of ", o.num_channels,
                   " channels cannot read ", src.C);
    const int64_t G = o.num_groups, cg = src.C / G, L = src.H * src.W;
    FOREDIFF_CHECK(cg <= kMaxGroupChannels, "ImageLowering: a GroupNorm of ", cg,
                   " channels per group (at most ", kMaxGroupChannels, " can be planned)");
    const float* gamma = o.affine ? arena_.copy(gn.weight.value()) : nullptr;
    const float* beta = o.affine ? arena_.copy(gn.bias.value()) : nullptr;
    const ImageActivation rs = res ? *res : ImageActivation{};
    const double eps = o.eps;
    return RowLoop{
        src.frames * G, [src, rs, relu, dst, G, cg, L, gamma, beta, eps](int64_t i0, int64_t i1, int) {
          for (int64_t i = i0; i < i1; ++i) {
            const int64_t f = i / G, c0 = (i % G) * cg;
            GroupNormJob job{};
            job.src = src.at(f, 0, 0);
            job.src_ld = src.ld;
            job.L = L;
            job.c0 = c0;
            job.cg = cg;
            const double n = static_cast<double>(L * cg);
            const double mean = detail::group_sum<false>(job, [](float v) { return double(v); }) / n;
            const double var = detail::group_sum<false>(job,
                                                        [mean](float v) {
                                                          const double d = v - mean;
                                                          return d * d;
                                                        }) /
                               n;
            const double rstd = 1.0 / std::sqrt(var + eps);
            float a[kMaxGroupChannels], b[kMaxGroupChannels];
            for (int64_t c = 0; c < cg; ++c) {
              const double w = gamma ? gamma[c0 + c] : 1.0, bb = beta ? beta[c0 + c] : 0.0;
              a[c] = static_cast<float>(rstd * w);
              b[c] = static_cast<float>(bb - mean * rstd * w);
            }
            for (int64_t l = 0; l < L; ++l) {
              const float* x = job.src + l * src.ld + c0;
              float* y = dst.at(f, 0, 0) + l * dst.ld + c0;
              const float* r = rs.base ? rs.at(f, 0, 0) + l * rs.ld + c0 : nullptr;
              for (int64_t c = 0; c < cg; ++c) {
                float v = x[c] * a[c] + b[c];
                if (r) v += r[c];
                y[c] = relu ? std::max(v, 0.0f) : v;
              }
            }
          }
        }};
  }

  // MaxPool2d (PyTorch's rule: padding never wins, a NaN propagates), one piece per output row.
  ImageActivation max_pool(const MaxPool2dOptions& o, const ImageActivation& x, std::vector<Phase>& phases) {
    const int64_t Ho = max_pool2d_output_size(x.H, o.kernel_h, o.stride_h, o.padding_h);
    const int64_t Wo = max_pool2d_output_size(x.W, o.kernel_w, o.stride_w, o.padding_w);
    const ImageActivation y = activation(x.frames, Ho, Wo, x.C);
    Phase ph;
    ph.loops.push_back(RowLoop{x.frames * Ho, [x, y, o](int64_t i0, int64_t i1, int) {
                                 for (int64_t i = i0; i < i1; ++i) {
                                   const int64_t f = i / y.H, oh = i % y.H;
                                   for (int64_t ow = 0; ow < y.W; ++ow) {
                                     float* best = y.at(f, oh, ow);
                                     std::fill(best, best + x.C, -std::numeric_limits<float>::infinity());
                                     for (int64_t kh = 0; kh < o.kernel_h; ++kh) {
                                       const int64_t ih = oh * o.stride_h - o.padding_h + kh;
                                       if (ih < 0 || ih >= x.H) continue;
                                       for (int64_t kw = 0; kw < o.kernel_w; ++kw) {
                                         const int64_t iw = ow * o.stride_w - o.padding_w + kw;
                                         if (iw < 0 || iw >= x.W) continue;
                                         const float* v = x.at(f, ih, iw);
                                         for (int64_t c = 0; c < x.C; ++c)
                                           best[c] =
                                               v[c] > best[c] || v[c] != v[c] ? v[c] : best[c];  // NaN wins
                                       }
                                     }
                                   }
                                 }
                               }});
    phases.push_back(std::move(ph));
    return y;
  }

  // Per (frame, keypoint): softmax of the keypoint map / temperature over the positions, then the
  // expected positions (ops/spatial_softmax.hpp's arithmetic), to feat[f * ld + 2 k], [+ 1].
  Phase spatial_softmax(const SpatialSoftmax<float>& s, const ImageActivation& kp, float* feat, int64_t ld) {
    const float t = s.temperature.value().contiguous().data()[0];
    const float* px = arena_.copy(s.pos_x);
    const float* py = arena_.copy(s.pos_y);
    const int64_t K = kp.C, P = kp.H * kp.W;
    Phase ph;
    ph.loops.push_back(RowLoop{kp.frames * K, [kp, feat, ld, t, px, py, K, P](int64_t i0, int64_t i1, int) {
                                 for (int64_t i = i0; i < i1; ++i) {
                                   const int64_t f = i / K, k = i % K;
                                   const float* src = kp.at(f, 0, 0) + k;
                                   float m = src[0] / t;
                                   for (int64_t q = 1; q < P; ++q) m = std::max(m, src[q * kp.ld] / t);
                                   double sum = 0, ex = 0, ey = 0;
                                   for (int64_t q = 0; q < P; ++q) sum += std::exp(src[q * kp.ld] / t - m);
                                   const float inv = static_cast<float>(1.0 / sum);
                                   for (int64_t q = 0; q < P; ++q) {
                                     const float a = std::exp(src[q * kp.ld] / t - m) * inv;
                                     ex += static_cast<double>(a) * px[q];
                                     ey += static_cast<double>(a) * py[q];
                                   }
                                   feat[f * ld + 2 * k] = static_cast<float>(ex);
                                   feat[f * ld + 2 * k + 1] = static_cast<float>(ey);
                                 }
                               }});
    return ph;
  }

  static constexpr int64_t kColumnTile = 96;         // columns per sweep of the row kernels
  static constexpr int64_t kMaxGroupChannels = 512;  // channels per GroupNorm group the norm pass holds

  PlanArena& arena_;
  std::vector<std::unique_ptr<PackedWeights>>& weights_;
  bool panels_;
};

// A planned image encoder on its own (tests, benchmarks, a caller without a policy plan): one camera's
// VisualCore or pooled ResNet18 for F frames, its arena, weights and thread team. forward() stages the
// images, runs the phases and returns the features [F, feature_dim] (the plan's own tensor, overwritten
// by the next call); it allocates nothing.
class ImageEncoderPlan {
 public:
  ImageEncoderPlan(const VisualCore<float>& core, const ImageShape& in, bool feature_relu, int threads = 1,
                   FmaKernels kernels = FmaKernels::kAuto, bool reference = false)
      : in_(in), executor_(threads, reference, false) {
    ImageLowering low(arena_, weights_, fma_weights_in_panels(kernels));
    out_ = Tensor<float>({in.frames, core.options().feature_dim});
    finish(low.visual_core(core, in, out_.data(), out_.size(1), feature_relu), low);
  }
  ImageEncoderPlan(const ResNet18<float>& net, const ImageShape& in, int threads = 1,
                   FmaKernels kernels = FmaKernels::kAuto, bool reference = false)
      : in_(in), executor_(threads, reference, false) {
    ImageLowering low(arena_, weights_, fma_weights_in_panels(kernels));
    out_ = Tensor<float>({in.frames, ResNet18<float>::kOutputChannels});
    finish(low.resnet18_pooled(net, in, out_.data(), out_.size(1)), low);
  }

  // images: a contiguous [frames, channels, height, width].
  const Tensor<float>& forward(const Tensor<float>& images) {
    FOREDIFF_CHECK(images.dim() == 4 && images.size(0) == in_.frames && images.size(1) == in_.channels &&
                       images.size(2) == in_.height && images.size(3) == in_.width && images.is_contiguous(),
                   "ImageEncoderPlan: images ", to_string(images.shape()), " must be a contiguous [",
                   in_.frames, ", ", in_.channels, ", ", in_.height, ", ", in_.width, "]");
    std::memcpy(images_, images.data(), static_cast<size_t>(images.numel()) * sizeof(float));
    executor_.run(program_, 0);
    return out_;
  }
  void set_threads(int n) { executor_.set_threads(n); }
  double flops() const { return flops_; }
  double weight_bytes() const { return weight_bytes_; }
  size_t arena_bytes() const { return arena_.bytes_used(); }

 private:
  void finish(LoweredImageEncoder&& lowered, const ImageLowering& low) {
    images_ = lowered.images;
    program_.prologue = std::move(lowered.phases);
    point_staged_columns(program_, arena_);
    flops_ = low.flops;
    weight_bytes_ = low.weight_bytes;
  }

  ImageShape in_;
  Executor executor_;
  PlanArena arena_;
  std::vector<std::unique_ptr<PackedWeights>> weights_;
  Program program_;
  float* images_ = nullptr;
  Tensor<float> out_;
  double flops_ = 0, weight_bytes_ = 0;
};

}  // namespace infer
}  // namespace forediff
