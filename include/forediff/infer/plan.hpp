// InferencePlan: DiffusionPolicy<float>::predict_action compiled once per (policy, batch size, point
// count): weights prepacked (float32 or bfloat16) into the rows the GEMM kernel streams, every activation
// in one arena (no heap allocation inside predict after construction), one thread team per call with
// barriers between phases, the FiLM projections split into a per-timestep part (computed at build) and a
// per-observation part (once per action). Supports dp3, foresight and lowdim policies, DDIM and DDPM. The
// U-Net's GEMMs run in the numeric mode PlanOptions::weights names (infer/kernels.hpp, infer/amx.hpp);
// the encoder's and the FiLM projections' are always float32.
#pragma once

#include <chrono>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "forediff/core/threading.hpp"
#include "forediff/infer/amx.hpp"
#include "forediff/infer/kernels.hpp"
#include "forediff/models/diffusion_policy.hpp"

namespace forediff {
namespace infer {

struct PlanOptions {
  int64_t batch = 1;
  int64_t num_points = 0;  // N of the point clouds the plan takes (required for point-cloud policies)
  WeightType weights = WeightType::kFloat32;  // the AMX types need amx_supports(weights) (or reference)
  int threads = 0;         // 0: forediff::get_num_threads() at construction
  bool reference = false;  // run the plain reference twin of every kernel, single-threaded
  bool profile = false;    // time every U-Net phase (see InferencePlan::profile)
};

// Time spent in one phase of the U-Net (summed over the evaluations since the last reset), with what the
// phase streams: its GEMMs' weight bytes and their column count (0: no GEMM, a norm or update pass).
struct PhaseTime {
  double seconds = 0;
  double weight_bytes = 0;
  int64_t columns = 0;
};

class InferencePlan {
 public:
  InferencePlan(const DiffusionPolicy<float>& policy, const PlanOptions& options)
      : cfg_(policy.config()), opt_(options) {
    FOREDIFF_CHECK(opt_.batch > 0, "InferencePlan: batch must be positive, got ", opt_.batch);
    if (cfg_.uses_point_cloud())
      FOREDIFF_CHECK(opt_.num_points > 0, "InferencePlan: num_points must be positive for policy '", cfg_.policy,
                     "', got ", opt_.num_points);
    FOREDIFF_CHECK(
        !runs_on_amx(opt_.weights) || opt_.reference || amx_supports(opt_.weights),
        "InferencePlan: ", weight_type_name(opt_.weights),
        " weights need AMX tiles (AMX-BF16 / AMX-INT8: Intel Xeon Sapphire "
        "Rapids or later, Linux 5.16 or later), which this machine does not offer; use f32 or bf16");
    threads_ = opt_.reference ? 1 : (opt_.threads > 0 ? opt_.threads : get_num_threads());
    sd_ = policy.full_state_dict();
    normalizer_ = policy.normalizer();
    build_schedule(policy);
    layout(nullptr);  // measure the arena
    const size_t staging_floats = (assign_staging(nullptr) + sizeof(float) - 1) / sizeof(float);
    arena_ = AlignedBuffer<float>(arena_used_ + staging_floats);
    layout(arena_.data());
    assign_staging(reinterpret_cast<unsigned char*>(arena_.data() + arena_used_));
    sd_.clear();
    if (opt_.profile)
      for (const Phase& ph : unet_) {
        PhaseTime p;
        for (const GemmTask& g : ph.gemms) p.weight_bytes += static_cast<double>(g.w->bytes());
        p.columns = ph.gemms.empty() ? 0 : static_cast<int64_t>(ph.gemms.front().in.size());
        profile_.push_back(p);
      }
    const int64_t B = opt_.batch;
    out_.action_pred = Tensor<float>({B, cfg_.horizon, cfg_.action_dim});
    out_.action = Tensor<float>({B, cfg_.n_action_steps, cfg_.action_dim});
  }

  const PlanOptions& options() const { return opt_; }
  int threads() const { return threads_; }
  // Results do not depend on the thread count, so a plan may change it between calls.
  void set_threads(int n) { threads_ = opt_.reference ? 1 : std::max(1, n); }
  // Weight bytes streamed by one U-Net evaluation, and its multiply-add FLOPs (2 per MAC).
  double unet_weight_bytes() const { return unet_bytes_; }
  double unet_flops() const { return unet_flops_; }
  // Weight bytes / FLOPs of the once-per-action part (encoder, predictor, observation FiLM).
  double action_weight_bytes() const { return pre_bytes_ + unet_bytes_ * static_cast<double>(steps_.size()); }
  double action_flops() const { return pre_flops_ + unet_flops_ * static_cast<double>(steps_.size()); }
  size_t arena_bytes() const { return arena_.size() * sizeof(float); }

  // With PlanOptions::profile: wall time of every U-Net phase, measured by thread 0 from the phase's start
  // to the barrier after it (so a phase's time includes waiting for the slowest thread), and the number
  // of U-Net evaluations it covers. Empty without the option.
  const std::vector<PhaseTime>& profile() const { return profile_; }
  int64_t profiled_evaluations() const { return profiled_evaluations_; }
  void reset_profile() {
    for (PhaseTime& p : profile_) p.seconds = 0;
    profiled_evaluations_ = 0;
  }

  // The planned predict_action: same inputs and options as DiffusionPolicy::predict_action. Returns the
  // plan's own output tensors (overwritten by the next call).
  const PolicyOutput<float>& predict(const Observation<float>& obs, const SampleOptions<float>& so = {}) {
    stage_inputs(obs, so);
    gen_ = so.generator;
    execute(true, -1);
    return out_;
  }

  // One U-Net evaluation at denoising step `step` (0 = the first timestep) on the current trajectory and
  // conditions (those of the last predict call); for benchmarks.
  void denoise_once(int step) {
    FOREDIFF_CHECK(step >= 0 && step < static_cast<int>(steps_.size()), "InferencePlan::denoise_once: step ", step,
                   " outside [0, ", steps_.size(), ")");
    execute(false, step);
  }

 private:
  struct Act {  // channel-last activation [B][P + L + P][ld], pad rows zero
    float* base = nullptr;
    int64_t L = 0, C = 0, ld = 0, P = 0;
    float* row(int64_t b, int64_t l) const { return base ? base + ((b * (L + 2 * P)) + P + l) * ld : nullptr; }
  };
  struct View {  // an Act with a channel offset (the halves of a concatenation)
    const Act* act = nullptr;
    int64_t c0 = 0;
    float* row(int64_t b, int64_t l) const { return act->base ? act->row(b, l) + c0 : nullptr; }
  };
  struct Phase {
    std::vector<GemmTask> gemms;
    std::vector<GroupNormJob> norms;
    std::function<void(int tid, int nt, int step)> custom;
  };
  // One denoising step's scheduler factors (DDIM: x0 and eps from the output, then sqrt_a_prev x0 + c_dir
  // eps + c_noise z; DDPM: coeff_x0 x0 + coeff_xt x + c_noise z, z drawn where t > 0) and its timestep's
  // embedding.
  struct StepInfo {
    int64_t t = 0;
    float sqrt_a = 0, sqrt_b = 0, sqrt_a_prev = 0, c_dir = 0, c_noise = 0;
    float coeff_x0 = 0, coeff_xt = 0;
    std::vector<float> temb_mish;  // mish(step embedding) [dsed]
  };
  struct FilmBlock {  // the per-step FiLM add of one residual block
    std::vector<float> tpart;  // [steps][F]
    float* gpart = nullptr;    // [B][F]
    float* film = nullptr;     // [B][F]
    int64_t F = 0;
  };

  // ---- build ----
  Tensor<float> param(const std::string& name) const {
    auto it = sd_.find(name);
    FOREDIFF_CHECK(it != sd_.end(), "InferencePlan: the policy has no tensor '", name, "'");
    return it->second.contiguous();
  }

  // The steps of the policy's scheduler, with the factors its step() uses (the DDPM ones from
  // DDPMScheduler::step_factors; the DDIM ones as DDIMScheduler::step computes them).
  void build_schedule(const DiffusionPolicy<float>& policy) {
    ddpm_ = cfg_.noise_scheduler.type == SchedulerType::DDPM;
    std::vector<int64_t> timesteps;
    if (ddpm_) {
      DDPMScheduler sch(cfg_.noise_scheduler);
      sch.set_timesteps(cfg_.num_inference_steps);
      for (int64_t t : sch.timesteps()) {
        const DDPMScheduler::StepFactors f = sch.step_factors(t);
        StepInfo s;
        s.t = t;
        s.sqrt_a = f.sqrt_a, s.sqrt_b = f.sqrt_b, s.coeff_x0 = f.coeff_x0, s.coeff_xt = f.coeff_xt;
        s.c_noise = f.noise_std;
        steps_.push_back(std::move(s));
      }
    } else {
      DDIMScheduler sch(cfg_.noise_scheduler);
      sch.set_timesteps(cfg_.num_inference_steps);
      for (int64_t t : sch.timesteps()) {
        StepInfo s;
        s.t = t;
        const int64_t prev = t - sch.step_ratio();
        const float a_t = sch.schedule().alphas_cumprod[static_cast<size_t>(t)];
        const float a_prev = sch.alpha_prod_prev(prev);
        const float b_t = 1.0f - a_t;
        const float var = sch.variance(t, prev);
        const float std_dev = static_cast<float>(cfg_.noise_scheduler.eta) * std::sqrt(var);
        s.sqrt_a = std::sqrt(a_t), s.sqrt_b = std::sqrt(b_t), s.sqrt_a_prev = std::sqrt(a_prev);
        s.c_dir = std::sqrt(1.0f - a_prev - std_dev * std_dev), s.c_noise = std_dev;
        steps_.push_back(std::move(s));
      }
    }
    NoGradGuard ng;
    for (StepInfo& s : steps_) {
      const Tensor<float> emb =
          policy.model->step_embedding(Tensor<float>::full({1}, static_cast<float>(s.t))).value();
      for (int64_t j = 0; j < emb.numel(); ++j) s.temb_mish.push_back(mish_reference(emb.data()[j]));
    }
  }
  // Whether a step draws noise from the generator (as the scheduler's step() does).
  bool draws_noise(const StepInfo& s) const { return ddpm_ ? s.t > 0 : cfg_.noise_scheduler.eta > 0; }

  float* alloc(int64_t n) {
    float* p = arena_base_ ? arena_base_ + arena_used_ : nullptr;
    arena_used_ += static_cast<size_t>(round_up(n, 16));
    return p;
  }
  Act make_act(int64_t C, int64_t L) {
    Act a;
    a.L = L, a.C = C, a.ld = round_up(C, kDepthAlign), a.P = pad_;
    a.base = alloc(opt_.batch * (L + 2 * pad_) * a.ld);
    return a;
  }
  PackedWeights* new_weights() {
    if (!weights_ready_) packed_.push_back(std::make_unique<PackedWeights>());
    return packed_[weight_cursor_++].get();
  }
  // Weights are packed in the first layout pass only; the second pass revisits them in the same order.
  template <class F>
  PackedWeights* weights(int64_t rows, int64_t depth, WeightType t, F value, const Tensor<float>& bias) {
    PackedWeights* w = new_weights();
    if (!weights_ready_) {
      w->pack(rows, depth, t, value);
      if (bias.defined())
        for (int64_t r = 0; r < rows; ++r) w->bias[static_cast<size_t>(r)] = bias.data()[r];
    }
    return w;
  }
  std::vector<float>& keep(std::vector<float> v) {
    kept_.push_back(std::move(v));
    return kept_.back();
  }
  const float* keep_tensor(const Tensor<float>& t) {
    return keep(std::vector<float>(t.data(), t.data() + t.numel())).data();
  }
  void account(const GemmTask& g, int64_t used_depth, bool unet) {
    const double flops = 2.0 * static_cast<double>(g.w->rows) * static_cast<double>(used_depth) *
                         static_cast<double>(g.in.size());
    (unet ? unet_flops_ : pre_flops_) += flops;
    (unet ? unet_bytes_ : pre_bytes_) += static_cast<double>(g.w->bytes());
  }

  // Conv1d (weight [Cout, Cin, K], stride s, padding K/2 or given) from an Act into out(b, l).
  template <class Out>
  GemmTask conv_task(const std::string& name, const Act& in, int64_t stride, int64_t padding, int64_t L_out, Out out,
                     WeightType wt) {
    const Tensor<float> w = param(name + ".weight");
    const int64_t cout = w.size(0), cin = w.size(1), K = w.size(2);
    FOREDIFF_CHECK(cin <= in.ld, "InferencePlan: ", name, " expects ", cin, " input channels");
    const int64_t ld = in.ld;
    const float* pw = w.data();
    GemmTask g;
    g.w = weights(cout, K * ld, wt, [&](int64_t co, int64_t j) {
      const int64_t k = j / ld, ci = j % ld;
      return ci < cin ? pw[(co * cin + ci) * K + k] : 0.0f;
    }, param(name + ".bias"));
    for (int64_t b = 0; b < opt_.batch; ++b)
      for (int64_t l = 0; l < L_out; ++l) {
        g.in.push_back(in.row(b, l * stride - padding));
        g.out.push_back(out(b, l));
      }
    account(g, cin * K, true);
    return g;
  }

  // Linear (weight [out, in]) on columns in(c) with in_depth padded floats each.
  template <class In, class Out>
  GemmTask linear_task(const std::string& name, int64_t ncols, int64_t in_depth, In in, Out out, WeightType wt,
                       bool relu, bool unet, int64_t col_offset = 0, int64_t used_in = -1) {
    const Tensor<float> w = param(name + ".weight");
    const int64_t rows = w.size(0), cin = w.size(1);
    const int64_t use = used_in < 0 ? cin : used_in;
    FOREDIFF_CHECK(use + col_offset <= cin && use <= in_depth, "InferencePlan: ", name, " input width");
    const float* pw = w.data();
    GemmTask g;
    g.w = weights(rows, round_up(in_depth, kDepthAlign), wt,
                  [&](int64_t r, int64_t j) { return j < use ? pw[r * cin + col_offset + j] : 0.0f; },
                  param(name + ".bias"));
    for (int64_t c = 0; c < ncols; ++c) {
      g.in.push_back(in(c));
      g.out.push_back(out(c));
    }
    g.relu = relu;
    account(g, use, unet);
    return g;
  }

  void add_norm_phase(std::vector<Phase>& phases, const float* src, int64_t src_ld, int64_t L, int64_t C,
                      const std::string& gn, const float* film, int64_t film_ld, bool film_scale, const float* res,
                      int64_t res_ld, std::function<float*(int64_t)> res_row, View dst, View dst2) {
    Phase ph;
    const float* gamma = keep_tensor(param(gn + ".weight"));
    const float* beta = keep_tensor(param(gn + ".bias"));
    const int64_t G = cfg_.n_groups, cg = C / G;
    for (int64_t b = 0; b < opt_.batch; ++b)
      for (int64_t g = 0; g < G; ++g) {
        GroupNormJob j{};
        j.src = src ? src + b * L * src_ld : nullptr;
        j.src_ld = src_ld, j.L = L, j.c0 = g * cg, j.cg = cg, j.gamma = gamma, j.beta = beta, j.eps = 1e-5;
        if (film) {
          const float* f = film + b * film_ld;
          j.film_scale = film_scale ? f : nullptr;
          j.film_bias = film_scale ? f + C : f;
        }
        if (res || res_row) {
          j.res = res_row ? res_row(b) : res + b * L * res_ld;
          j.res_ld = res_ld;
        }
        j.dst = dst.row(b, 0), j.dst_ld = dst.act->ld;
        if (dst2.act) j.dst2 = dst2.row(b, 0), j.dst2_ld = dst2.act->ld;
        ph.norms.push_back(j);
      }
    phases.push_back(std::move(ph));
  }

  // One ConditionalResidualBlock1D: x -> dst (and dst2).
  void residual_block(const std::string& name, const Act& x, int64_t out_c, int64_t cond_dim, View dst, View dst2) {
    const int64_t L = x.L, B = opt_.batch, K = cfg_.kernel_size;
    const WeightType wt = opt_.weights;
    const int64_t ld = round_up(out_c, kDepthAlign);
    float* s0 = alloc(B * L * ld);
    auto scratch_out = [&](float* s) { return [s, L, ld](int64_t b, int64_t l) { return s ? s + (b * L + l) * ld : nullptr; }; };
    Phase a;
    a.gemms.push_back(conv_task(name + ".blocks.0.block.0", x, 1, K / 2, L, scratch_out(s0), wt));
    float* sr = nullptr;
    if (sd_.count(name + ".residual_conv.weight")) {
      sr = alloc(B * L * ld);
      a.gemms.push_back(conv_task(name + ".residual_conv", x, 1, 0, L, scratch_out(sr), wt));
    }
    unet_.push_back(std::move(a));

    // FiLM: cond = [t_emb | G | G_hat]; Mish is elementwise, so the Linear splits by input columns.
    const Tensor<float> cw = param(name + ".cond_encoder.1.weight");
    const int64_t F = cw.size(0), dsed = cfg_.diffusion_step_embed_dim;
    FOREDIFF_CHECK(cw.size(1) == cond_dim, "InferencePlan: ", name, " condition width ", cw.size(1), " != ", cond_dim);
    FilmBlock fb;
    fb.F = F;
    fb.gpart = alloc(B * F);
    fb.film = alloc(B * F);
    for (const StepInfo& s : steps_)
      for (int64_t c = 0; c < F; ++c) {
        double acc = 0;
        for (int64_t j = 0; j < dsed; ++j) acc += static_cast<double>(cw.data()[c * cond_dim + j]) * s.temb_mish[j];
        fb.tpart.push_back(static_cast<float>(acc));
      }
    float* gpart = fb.gpart;
    float* cm = cond_mish_;
    const int64_t ldc = cond_ld_;
    cond_phase_.gemms.push_back(linear_task(
        name + ".cond_encoder.1", B, ldc, [cm, ldc](int64_t b) { return cm ? cm + b * ldc : nullptr; },
        [gpart, F](int64_t b) { return gpart ? gpart + b * F : nullptr; }, WeightType::kFloat32, false, false, dsed,
        cond_dim - dsed));
    const float* film = fb.film;
    films_.push_back(std::move(fb));

    Act h = make_act(out_c, L);
    add_norm_phase(unet_, s0, ld, L, out_c, name + ".blocks.0.block.1", film, F, cfg_.cond_predict_scale, nullptr, 0,
                   nullptr, View{&keep_act(h), 0}, View{});
    float* s1 = alloc(B * L * ld);
    Phase c;
    c.gemms.push_back(conv_task(name + ".blocks.1.block.0", acts_.back(), 1, K / 2, L, scratch_out(s1), wt));
    unet_.push_back(std::move(c));
    if (sr) {
      add_norm_phase(unet_, s1, ld, L, out_c, name + ".blocks.1.block.1", nullptr, 0, false, sr, ld, nullptr, dst, dst2);
    } else {
      const Act xa = x;
      add_norm_phase(unet_, s1, ld, L, out_c, name + ".blocks.1.block.1", nullptr, 0, false, nullptr, x.ld,
                     [xa](int64_t b) { return xa.row(b, 0); }, dst, dst2);
    }
  }
  const Act& keep_act(const Act& a) {
    FOREDIFF_CHECK(acts_.size() < acts_.capacity(), "InferencePlan: too many activation buffers");
    acts_.push_back(a);
    return acts_.back();
  }

  // Points every AMX GEMM at its part of one staging area for its converted columns (GEMMs of one
  // phase side by side, phases reusing it: a phase's columns are staged after the barrier ending the
  // previous phase). Returns the area's size in bytes; base null: only measure.
  size_t assign_staging(unsigned char* base) {
    size_t need = 0;
    for (std::vector<Phase>* phases : {&pre_, &unet_})
      for (Phase& ph : *phases) {
        size_t offset = 0;
        for (GemmTask& g : ph.gemms) {
          if (!runs_on_amx(g.w->type)) continue;
          if (base) g.staged = base + offset;
          offset += static_cast<size_t>(amx_staging_bytes(g));  // multiples of 64 bytes
        }
        need = std::max(need, offset);
      }
    return need;
  }

  void layout(float* base) {
    arena_base_ = base;
    arena_used_ = 0;
    weight_cursor_ = 0;
    weights_ready_ = base != nullptr;
    acts_.clear(), kept_.clear(), films_.clear(), pre_.clear(), unet_.clear();
    cond_phase_ = Phase{};
    unet_bytes_ = unet_flops_ = pre_bytes_ = pre_flops_ = 0;
    const int64_t B = opt_.batch, H = cfg_.horizon, Da = cfg_.action_dim, To = cfg_.n_obs_steps;
    pad_ = std::max<int64_t>(cfg_.kernel_size / 2, 1);
    const int64_t G = cfg_.global_cond_dim();
    const bool foresight = cfg_.uses_foresight();
    const bool inject = foresight && cfg_.foresight.injection != "none";
    const int64_t E = inject ? cfg_.frame_feature_dim() : 0;
    cond_ld_ = round_up(G + (foresight ? cfg_.frame_feature_dim() : 0), kDepthAlign);
    cond_raw_ = alloc(B * cond_ld_);
    cond_mish_ = alloc(B * cond_ld_);

    // ---- observation encoder ----
    if (cfg_.uses_point_cloud()) build_encoder();
    else {
      state_ld_ = round_up(cfg_.state_dim, kDepthAlign);
      state_in_ = alloc(B * To * state_ld_);
    }
    if (foresight && inject) build_predictor();
    {
      Phase m;
      const int64_t width = G + E, ldc = cond_ld_;
      float* raw = cond_raw_;
      float* cm = cond_mish_;
      m.custom = [raw, cm, width, ldc, B](int tid, int nt, int) {
        for (int64_t b = B * tid / nt; b < B * (tid + 1) / nt; ++b)
          for (int64_t j = 0; j < width; ++j) cm[b * ldc + j] = mish(raw[b * ldc + j]);
      };
      pre_.push_back(std::move(m));
    }

    // ---- U-Net ----
    const int64_t dsed = cfg_.diffusion_step_embed_dim;
    const auto inj = cfg_.uses_foresight() && inject
                         ? (cfg_.foresight.injection == "early" ? ExtraConditionBlocks::kAll : ExtraConditionBlocks::kMidAndUp)
                         : ExtraConditionBlocks::kNone;
    const int64_t down_cond = dsed + G + (inj == ExtraConditionBlocks::kAll ? E : 0);
    const int64_t up_cond = dsed + G + (inj == ExtraConditionBlocks::kNone ? 0 : E);
    std::vector<int64_t> dims{Da};
    dims.insert(dims.end(), cfg_.down_dims.begin(), cfg_.down_dims.end());
    const int64_t n = static_cast<int64_t>(cfg_.down_dims.size());
    acts_.reserve(1024);  // Views keep pointers into acts_

    x_ = keep_act(make_act(Da, H));
    model_out_ = alloc(B * H * Da);
    // Concatenation buffers of the up stages, by down-stage index i (1..n-1).
    std::vector<const Act*> cat(static_cast<size_t>(n), nullptr);
    for (int64_t i = n - 1; i >= 1; --i) cat[static_cast<size_t>(i)] = &keep_act(make_act(2 * dims[i + 1], H >> i));
    const Act& fin = keep_act(make_act(dims[1], H));

    // Step start: film = tpart[step] + gpart (all blocks are registered by then).
    unet_.push_back(Phase{});
    const size_t film_phase = 0;

    const Act* x = &acts_[0];
    for (int64_t i = 0; i < n; ++i) {
      const std::string p = "model.down_modules." + std::to_string(i);
      const int64_t L = H >> i, C = dims[i + 1];
      const Act& a1 = keep_act(make_act(C, L));
      residual_block(p + ".0", *x, C, down_cond, View{&a1, 0}, View{});
      const Act& a2 = keep_act(make_act(C, L));
      residual_block(p + ".1", a1, C, down_cond, View{&a2, 0}, i >= 1 ? View{cat[static_cast<size_t>(i)], dims[i + 1]} : View{});
      if (i + 1 < n) {
        const Act& d = keep_act(make_act(C, L / 2));
        Phase ph;
        ph.gemms.push_back(conv_task(p + ".2.conv", a2, 2, 1, L / 2, [&d](int64_t b, int64_t l) { return d.row(b, l); },
                                     opt_.weights));
        unet_.push_back(std::move(ph));
        x = &d;
      } else {
        x = &a2;
      }
    }
    {
      const int64_t C = dims[static_cast<size_t>(n)];
      const Act& m0 = keep_act(make_act(C, x->L));
      residual_block("model.mid_modules.0", *x, C, up_cond, View{&m0, 0}, View{});
      residual_block("model.mid_modules.1", m0, C, up_cond, n >= 2 ? View{cat[static_cast<size_t>(n - 1)], 0} : View{&fin, 0},
                     View{});
    }
    for (int64_t i = n - 1, k = 0; i >= 1; --i, ++k) {
      const std::string p = "model.up_modules." + std::to_string(k);
      const Act& in = *cat[static_cast<size_t>(i)];
      const int64_t C = dims[static_cast<size_t>(i)];
      const Act& u1 = keep_act(make_act(C, in.L));
      residual_block(p + ".0", in, C, up_cond, View{&u1, 0}, View{});
      const Act& u2 = keep_act(make_act(C, in.L));
      residual_block(p + ".1", u1, C, up_cond, View{&u2, 0}, View{});
      const View dst = i >= 2 ? View{cat[static_cast<size_t>(i - 1)], 0} : View{&fin, 0};
      upsample(p + ".2.conv", u2, dst);
    }
    {
      const int64_t C = dims[1], ld = round_up(C, kDepthAlign);
      float* s = alloc(B * H * ld);
      Phase ph;
      ph.gemms.push_back(conv_task("model.final_conv.0.block.0", fin, 1, cfg_.kernel_size / 2, H,
                                   [s, H, ld](int64_t b, int64_t l) { return s ? s + (b * H + l) * ld : nullptr; },
                                   opt_.weights));
      unet_.push_back(std::move(ph));
      const Act& fh = keep_act(make_act(C, H));
      add_norm_phase(unet_, s, ld, H, C, "model.final_conv.0.block.1", nullptr, 0, false, nullptr, 0, nullptr,
                     View{&fh, 0}, View{});
      float* mo = model_out_;
      Phase last;
      last.gemms.push_back(conv_task("model.final_conv.1", fh, 1, 0, H,
                                     [mo, H, Da](int64_t b, int64_t l) { return mo ? mo + (b * H + l) * Da : nullptr; },
                                     opt_.weights));
      unet_.push_back(std::move(last));
    }
    {
      std::vector<FilmBlock>* films = &films_;
      unet_[film_phase].custom = [films, B](int tid, int nt, int step) {
        const int64_t nb = static_cast<int64_t>(films->size());
        for (int64_t i = nb * tid / nt; i < nb * (tid + 1) / nt; ++i) {
          FilmBlock& f = (*films)[static_cast<size_t>(i)];
          const float* tp = f.tpart.data() + step * f.F;
          for (int64_t b = 0; b < B; ++b)
            for (int64_t c = 0; c < f.F; ++c) f.film[b * f.F + c] = tp[c] + f.gpart[b * f.F + c];
        }
      };
    }
    pre_.push_back(std::move(cond_phase_));
    cond_phase_ = Phase{};
    weights_ready_ = true;
  }

  void upsample(const std::string& name, const Act& in, View dst) {
    const Tensor<float> w = param(name + ".weight");  // [Cin, Cout, 4]
    const Tensor<float> bias = param(name + ".bias");
    FOREDIFF_CHECK(w.dim() == 3 && w.size(2) == 4, "InferencePlan: ", name, " must be a 4-tap transposed conv");
    const int64_t cin = w.size(0), cout = w.size(1), ld = in.ld;
    const float* pw = w.data();
    Phase ph;
    // out[2m] = W[:, :, 3] x[m-1] + W[:, :, 1] x[m]; out[2m+1] = W[:, :, 2] x[m] + W[:, :, 0] x[m+1].
    for (int parity = 0; parity < 2; ++parity) {
      const int k_first = parity == 0 ? 3 : 2, k_second = parity == 0 ? 1 : 0;
      GemmTask g;
      g.w = weights(cout, 2 * ld, opt_.weights, [&](int64_t co, int64_t j) {
        const int64_t ci = j % ld;
        const int k = j < ld ? k_first : k_second;
        return ci < cin ? pw[(ci * cout + co) * 4 + k] : 0.0f;
      }, bias);
      for (int64_t b = 0; b < opt_.batch; ++b)
        for (int64_t m = 0; m < in.L; ++m) {
          g.in.push_back(in.row(b, parity == 0 ? m - 1 : m));
          g.out.push_back(dst.row(b, 2 * m + parity));
        }
      account(g, 2 * cin, true);
      ph.gemms.push_back(std::move(g));
    }
    unet_.push_back(std::move(ph));
  }

  void build_encoder() {
    const int64_t B = opt_.batch, To = cfg_.n_obs_steps, N = opt_.num_points, BT = B * To, P = BT * N;
    const int64_t pc_ch = cfg_.use_pc_color ? 6 : 3, f = cfg_.frame_feature_dim();
    const int64_t eo = cfg_.encoder_output_dim;
    const int64_t tile = 96;
    points_in_ = alloc(P * kDepthAlign);
    float* in = points_in_;
    int64_t width = kDepthAlign, used = pc_ch;
    const std::string ex = "obs_encoder.extractor.";
    std::vector<std::pair<int, int>> layers{{0, 1}, {3, 4}, {6, 7}};
    if (cfg_.use_pc_color) layers.push_back({9, -1});
    for (auto [li, ni] : layers) {
      const int64_t out_c = param(ex + "mlp." + std::to_string(li) + ".weight").size(0), ld = round_up(out_c, kDepthAlign);
      float* out = alloc(P * ld);
      Phase g;
      const int64_t w_in = width;
      g.gemms.push_back(linear_task(
          ex + "mlp." + std::to_string(li), P, w_in, [in, w_in](int64_t c) { return in ? in + c * w_in : nullptr; },
          [out, ld](int64_t c) { return out ? out + c * ld : nullptr; }, WeightType::kFloat32, false, false, 0, used));
      g.gemms.back().col_tile = tile;
      pre_.push_back(std::move(g));
      if (ni >= 0) {
        const float* gamma = keep_tensor(param(ex + "mlp." + std::to_string(ni) + ".weight"));
        const float* beta = keep_tensor(param(ex + "mlp." + std::to_string(ni) + ".bias"));
        Phase ln;
        ln.custom = [out, ld, out_c, gamma, beta, P](int tid, int nt, int) {
          for (int64_t p = P * tid / nt; p < P * (tid + 1) / nt; ++p) layer_norm_row(out + p * ld, out_c, gamma, beta, 1e-5, true);
        };
        pre_.push_back(std::move(ln));
      }
      in = out, width = ld, used = out_c;
    }
    // Max over points, then the projection straight into G = [frame 0 | frame 1 | ...].
    const int64_t C = used, ldm = width;
    float* pooled = alloc(BT * ldm);
    {
      Phase mx;
      const float* h = in;
      mx.custom = [h, pooled, C, ldm, N, BT](int tid, int nt, int) {
        for (int64_t bt = BT * tid / nt; bt < BT * (tid + 1) / nt; ++bt) {
          float* o = pooled + bt * ldm;
          for (int64_t c = 0; c < C; ++c) o[c] = h[bt * N * ldm + c];
          for (int64_t p = 1; p < N; ++p) {
            const float* r = h + (bt * N + p) * ldm;
            for (int64_t c = 0; c < C; ++c) o[c] = std::max(o[c], r[c]);
          }
        }
      };
      pre_.push_back(std::move(mx));
    }
    float* g = cond_raw_;
    const int64_t ldc = cond_ld_;
    auto g_at = [g, ldc, To, f](int64_t bt, int64_t off) {
      return g ? g + (bt / To) * ldc + (bt % To) * f + off : nullptr;
    };
    state_ld_ = round_up(cfg_.state_dim, kDepthAlign);
    state_in_ = alloc(BT * state_ld_);
    Phase proj;
    proj.gemms.push_back(linear_task(
        ex + "final_projection.0", BT, ldm, [pooled, ldm](int64_t c) { return pooled ? pooled + c * ldm : nullptr; },
        [g_at](int64_t c) { return g_at(c, 0); }, WeightType::kFloat32, false, false));
    // State MLP: Linear/ReLU ..., last Linear into G after the point feature.
    float* s_in = state_in_;
    int64_t s_w = state_ld_;
    const size_t nl = cfg_.state_mlp_size.size();
    std::vector<Phase> state_phases;
    for (size_t i = 0; i < nl; ++i) {
      const std::string nm = "obs_encoder.state_mlp." + std::to_string(2 * i);
      const int64_t oc = cfg_.state_mlp_size[i], ld = round_up(oc, kDepthAlign);
      const bool last = i + 1 == nl;
      float* out = last ? nullptr : alloc(BT * ld);
      const int64_t w_in = s_w;
      float* si = s_in;
      auto in_fn = [si, w_in](int64_t c) { return si ? si + c * w_in : nullptr; };
      GemmTask t = last ? linear_task(nm, BT, w_in, in_fn, [g_at, eo](int64_t c) { return g_at(c, eo); },
                                      WeightType::kFloat32, false, false)
                        : linear_task(nm, BT, w_in, in_fn, [out, ld](int64_t c) { return out ? out + c * ld : nullptr; },
                                      WeightType::kFloat32, true, false);
      if (i == 0) proj.gemms.push_back(std::move(t));
      else {
        Phase ph;
        ph.gemms.push_back(std::move(t));
        state_phases.push_back(std::move(ph));
      }
      s_in = out, s_w = ld;
    }
    pre_.push_back(std::move(proj));
    for (auto& ph : state_phases) pre_.push_back(std::move(ph));
    {
      const float* gamma = keep_tensor(param(ex + "final_projection.1.weight"));
      const float* beta = keep_tensor(param(ex + "final_projection.1.bias"));
      Phase ln;
      ln.custom = [g_at, gamma, beta, eo, BT](int tid, int nt, int) {
        for (int64_t bt = BT * tid / nt; bt < BT * (tid + 1) / nt; ++bt) layer_norm_row(g_at(bt, 0), eo, gamma, beta, 1e-5, false);
      };
      pre_.push_back(std::move(ln));
    }
  }

  void build_predictor() {
    const int64_t B = opt_.batch, G = cfg_.global_cond_dim(), ldc = cond_ld_;
    const std::string p = "model.feature_predictor.model.";
    float* raw = cond_raw_;
    const int64_t l1 = round_up(2 * G, kDepthAlign), l2 = round_up(G, kDepthAlign);
    float* h1 = alloc(B * l1);
    float* h2 = alloc(B * l2);
    auto col = [](float* base, int64_t ld, int64_t off) {
      return [base, ld, off](int64_t c) { return base ? base + c * ld + off : nullptr; };
    };
    Phase a, b, c;
    a.gemms.push_back(linear_task(p + "0", B, round_up(G, kDepthAlign), col(raw, ldc, 0), col(h1, l1, 0),
                                  WeightType::kFloat32, true, false));
    b.gemms.push_back(linear_task(p + "2", B, l1, col(h1, l1, 0), col(h2, l2, 0), WeightType::kFloat32, true, false));
    c.gemms.push_back(linear_task(p + "4", B, l2, col(h2, l2, 0), col(raw, ldc, G), WeightType::kFloat32, false, false));
    pre_.push_back(std::move(a));
    pre_.push_back(std::move(b));
    pre_.push_back(std::move(c));
  }

  // ---- run ----
  void stage_inputs(const Observation<float>& obs, const SampleOptions<float>& so) {
    const int64_t B = opt_.batch, To = cfg_.n_obs_steps, H = cfg_.horizon, Da = cfg_.action_dim;
    const Tensor<float>& ap = obs.agent_pos;
    FOREDIFF_CHECK(ap.defined() && ap.dim() == 3 && ap.size(0) == B && ap.size(1) >= To && ap.size(2) == cfg_.state_dim,
                   "InferencePlan::predict: agent_pos ", ap.defined() ? to_string(ap.shape()) : "undefined",
                   " must be [", B, ", >= ", To, ", ", cfg_.state_dim, "]");
    FOREDIFF_CHECK(ap.is_contiguous(), "InferencePlan::predict: agent_pos must be contiguous");
    const auto& sf = normalizer_.field("agent_pos");
    for (int64_t b = 0; b < B; ++b)
      for (int64_t t = 0; t < To; ++t)
        for (int64_t d = 0; d < cfg_.state_dim; ++d) {
          const float v = ap.data()[(b * ap.size(1) + t) * cfg_.state_dim + d] * sf.scale.data()[d] + sf.offset.data()[d];
          if (cfg_.uses_point_cloud()) state_in_[(b * To + t) * state_ld_ + d] = v;
          else cond_raw_[b * cond_ld_ + t * cfg_.state_dim + d] = v;
        }
    if (cfg_.uses_point_cloud()) {
      const Tensor<float>& pc = obs.point_cloud;
      const int64_t ch = cfg_.use_pc_color ? 6 : 3, N = opt_.num_points;
      FOREDIFF_CHECK(pc.defined() && pc.dim() == 4 && pc.size(0) == B && pc.size(1) >= To && pc.size(2) == N &&
                         pc.size(3) >= ch,
                     "InferencePlan::predict: point_cloud ", pc.defined() ? to_string(pc.shape()) : "undefined",
                     " must be [", B, ", >= ", To, ", ", N, ", >= ", ch, "] (the plan's batch and num_points)");
      FOREDIFF_CHECK(pc.is_contiguous(), "InferencePlan::predict: point_cloud must be contiguous");
      const auto& pf = normalizer_.field("point_cloud");
      const int64_t C = pc.size(3);
      FOREDIFF_CHECK(pf.channels() == C, "InferencePlan::predict: the point_cloud normaliser has ", pf.channels(),
                     " channels, the point cloud ", C);
      for (int64_t b = 0; b < B; ++b)
        for (int64_t t = 0; t < To; ++t)
          for (int64_t p = 0; p < N; ++p) {
            const float* src = pc.data() + ((b * pc.size(1) + t) * N + p) * C;
            float* dst = points_in_ + ((b * To + t) * N + p) * kDepthAlign;
            for (int64_t c = 0; c < ch; ++c) dst[c] = src[c] * pf.scale.data()[c] + pf.offset.data()[c];
          }
    }
    if (so.initial_noise) {
      const Tensor<float>& nzt = *so.initial_noise;  // compared without building a Shape (no allocation)
      FOREDIFF_CHECK(nzt.dim() == 3 && nzt.size(0) == B && nzt.size(1) == H && nzt.size(2) == Da && nzt.is_contiguous(),
                     "InferencePlan::predict: initial noise ", to_string(so.initial_noise->shape()), " must be a contiguous [",
                     B, ", ", H, ", ", Da, "]");
      const float* nz = so.initial_noise->data();
      for (int64_t b = 0; b < B; ++b)
        for (int64_t l = 0; l < H; ++l)
          for (int64_t a = 0; a < Da; ++a) x_.row(b, l)[a] = nz[(b * H + l) * Da + a];
    } else {
      FOREDIFF_CHECK(so.generator, "InferencePlan::predict: give either initial noise or a generator");
      for (int64_t b = 0; b < B; ++b)
        for (int64_t l = 0; l < H; ++l)
          for (int64_t a = 0; a < Da; ++a) x_.row(b, l)[a] = static_cast<float>(so.generator->normal());
    }
    bool noisy = false;
    for (const StepInfo& s : steps_) noisy = noisy || draws_noise(s);
    if (noisy)
      FOREDIFF_CHECK(so.generator, "InferencePlan::predict: the ",
                     ddpm_ ? "DDPM steps" : "DDIM steps with eta > 0", " draw noise and need a generator");
  }

  // Waits for the team (called by every thread of it, or by the only one).
  static void barrier(int nt) {
#ifdef _OPENMP
    if (nt > 1) {
#pragma omp barrier
    }
#else
    (void)nt;
#endif
  }

  void run_phase(const Phase& ph, int tid, int nt, int step) {
    if (opt_.reference) {
      for (const GemmTask& g : ph.gemms) gemm_reference(g);
      for (const GroupNormJob& j : ph.norms) group_norm_mish<true>(j);
    } else {
      bool staged = false;  // the same on every thread: the phase decides
      for (const GemmTask& g : ph.gemms)
        if (g.staged) amx_stage_columns(g, tid, nt), staged = true;
      if (staged) barrier(nt);
      for (const GemmTask& g : ph.gemms) {
        int64_t r0, r1;
        split_rows(g, tid, nt, &r0, &r1);
        if (g.staged)
          amx_gemm_rows(g, r0, r1);
        else
          gemm_rows(g, r0, r1);
      }
      const int64_t nj = static_cast<int64_t>(ph.norms.size());
      for (int64_t i = nj * tid / nt; i < nj * (tid + 1) / nt; ++i) group_norm_mish(ph.norms[static_cast<size_t>(i)]);
    }
    if (ph.custom) ph.custom(tid, nt, step);
  }

  // The scheduler's update of the trajectory after step `step`'s U-Net output (elementwise, in the
  // order and with the factors of DDIMScheduler::step / DDPMScheduler::step, the noise drawn likewise).
  void scheduler_step(int step) {
    const StepInfo& s = steps_[static_cast<size_t>(step)];
    const int64_t B = opt_.batch, H = cfg_.horizon, Da = cfg_.action_dim;
    const PredictionType pt = cfg_.noise_scheduler.prediction_type;
    const bool legacy = cfg_.noise_scheduler.legacy_sample_direction, clip = cfg_.noise_scheduler.clip_sample;
    const bool noise = draws_noise(s);
    for (int64_t b = 0; b < B; ++b)
      for (int64_t l = 0; l < H; ++l)
        for (int64_t a = 0; a < Da; ++a) {
          float& xv = x_.row(b, l)[a];
          const float m = model_out_[(b * H + l) * Da + a];
          float x0, eps;
          switch (pt) {
            case PredictionType::Epsilon: x0 = (xv - s.sqrt_b * m) / s.sqrt_a, eps = m; break;
            case PredictionType::Sample: x0 = m, eps = legacy ? m : (xv - s.sqrt_a * x0) / s.sqrt_b; break;
            default: x0 = s.sqrt_a * xv - s.sqrt_b * m, eps = s.sqrt_a * m + s.sqrt_b * xv; break;
          }
          if (clip) x0 = std::clamp(x0, -1.0f, 1.0f);
          float p = ddpm_ ? s.coeff_x0 * x0 + s.coeff_xt * xv : s.sqrt_a_prev * x0 + s.c_dir * eps;
          if (noise) p = p + s.c_noise * static_cast<float>(gen_->normal());
          xv = p;
        }
  }

  void finish() {
    const int64_t B = opt_.batch, H = cfg_.horizon, Da = cfg_.action_dim;
    const auto& af = normalizer_.field("action");
    for (int64_t b = 0; b < B; ++b)
      for (int64_t l = 0; l < H; ++l)
        for (int64_t a = 0; a < Da; ++a) {
          const float v = (x_.row(b, l)[a] - af.offset.data()[a]) / af.scale.data()[a];
          out_.action_pred.data()[(b * H + l) * Da + a] = v;
          const int64_t e = l - (cfg_.n_obs_steps - 1);
          if (e >= 0 && e < cfg_.n_action_steps) out_.action.data()[(b * cfg_.n_action_steps + e) * Da + a] = v;
        }
  }

  void body(int tid, int nt, bool full, int only_step) {
    if (full)
      for (const Phase& ph : pre_) {
        run_phase(ph, tid, nt, 0);
        barrier(nt);
      }
    const int s0 = full ? 0 : only_step, s1 = full ? static_cast<int>(steps_.size()) : only_step + 1;
    const bool timed = opt_.profile && tid == 0;
    for (int s = s0; s < s1; ++s) {
      for (size_t i = 0; i < unet_.size(); ++i) {
        const auto start = timed ? std::chrono::steady_clock::now() : std::chrono::steady_clock::time_point();
        run_phase(unet_[i], tid, nt, s);
        barrier(nt);
        if (timed)
          profile_[i].seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
      }
      if (timed) ++profiled_evaluations_;
      if (full) {
        if (tid == 0) scheduler_step(s);
        barrier(nt);
      }
    }
    if (full && tid == 0) finish();
  }

  void execute(bool full, int step) {
    const int nt = threads_;
#ifdef _OPENMP
    if (nt > 1) {
#pragma omp parallel num_threads(nt)
      body(omp_get_thread_num(), omp_get_num_threads(), full, step);
      return;
    }
#endif
    body(0, 1, full, step);
  }

  PolicyConfig cfg_;
  PlanOptions opt_;
  int threads_ = 1;
  StateDict<float> sd_;
  LinearNormalizer<float> normalizer_;
  std::vector<StepInfo> steps_;
  AlignedBuffer<float> arena_;
  float* arena_base_ = nullptr;
  size_t arena_used_ = 0;
  std::vector<std::unique_ptr<PackedWeights>> packed_;
  size_t weight_cursor_ = 0;
  bool weights_ready_ = false;
  std::vector<Act> acts_;
  std::vector<std::vector<float>> kept_;
  std::vector<FilmBlock> films_;
  std::vector<Phase> pre_, unet_;
  std::vector<PhaseTime> profile_;
  int64_t profiled_evaluations_ = 0;
  Phase cond_phase_;
  bool ddpm_ = false;  // the policy's scheduler is DDPM (else DDIM)
  int64_t pad_ = 2, cond_ld_ = 0, state_ld_ = 0;
  float* cond_raw_ = nullptr;
  float* cond_mish_ = nullptr;
  float* points_in_ = nullptr;
  float* state_in_ = nullptr;
  float* model_out_ = nullptr;
  Act x_;
  double unet_bytes_ = 0, unet_flops_ = 0, pre_bytes_ = 0, pre_flops_ = 0;
  Generator* gen_ = nullptr;
  PolicyOutput<float> out_;
};

// Builds a plan for a policy (copies what it needs: packed weights, normaliser, schedule).
inline std::unique_ptr<InferencePlan> make_plan(const DiffusionPolicy<float>& policy, const PlanOptions& options) {
  return std::make_unique<InferencePlan>(policy, options);
}

}  // namespace infer
}  // namespace forediff
