// forediff's GEMM kernels against oneDNN's convolution primitives on the convolutions of the full-size
// DP3 / ForeDiffusion U-Net (ConditionalUnet1D, down_dims 512/1024/2048, kernel 5, horizon 16, action 4):
// every Conv1d of its residual blocks, their 1x1 residual convolutions, the stride-2 downsampling and the
// final convolutions, 97 % of its weight bytes (the two transposed convolutions and the FiLM Linears are
// left out). Each convolution has its own weights, so a pass over them streams them from memory as the
// U-Net does. Per mode, batch (1, 8) and thread count (1, 2): the best of --rounds passes, forediff and
// oneDNN alternated.
//
// forediff: the plan's GEMM (PackedWeights, im2col columns as pointers into a zero-padded channel-last
// activation, staging and the row split of infer/executor.hpp), on the kernels the plan takes for the
// mode. oneDNN 2.6: convolution_forward primitives with format_tag::any (its own choice of layouts; weights
// reordered once, outside the timing), bias fused, forward_inference, created once per thread count
// (oneDNN fixes a primitive's thread count when it is created); its activations are
// given in its chosen layout and type, so its time excludes the reorders and quantisation a network would
// pay between layers, while forediff's includes its staging (conversion to bf16 or int8). Modes: f32
// (both f32); bf16 (forediff bf16 weights x f32 columns; oneDNN has no such mode and runs bf16 x bf16);
// bf16x (forediff bf16-avx512, oneDNN bf16 src and weights, f32 dst); int8 (forediff int8-vnni, oneDNN
// u8 src x s8 weights, f32 dst, per-channel output scales). The f32 outputs of both are compared.
//
// Usage: bench_onednn_convs [--rounds R]   (built only where CMake finds oneDNN: libdnnl-dev)
#include <omp.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <memory>
#include <string>
#include <unordered_map>
#include <vector>

#include <oneapi/dnnl/dnnl.hpp>

#include "forediff/core/rng.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/infer/avx512_panels.hpp"
#include "forediff/infer/kernels.hpp"
#include "forediff/infer/panels.hpp"
#include "machine_probes.hpp"

namespace {

using forediff::infer::GemmTask;
using forediff::infer::PackedWeights;
using forediff::infer::WeightType;

struct ConvShape {
  std::string name;
  int64_t cin, cout, kernel, stride, pad, length;  // length: of the input
  int64_t out_length() const { return (length + 2 * pad - kernel) / stride + 1; }
};

// ConditionalUnet1D's convolutions (diffusion_policy's, as DP3 uses it) for input dim `action`, the
// down_dims and the horizon: down levels (two residual blocks, the first with a 1x1 residual when the
// width changes, then a stride-2 downsampling but after the last level), two mid blocks, the up levels
// (two residual blocks on the concatenated skip) and the final Conv1dBlock and 1x1 projection.
std::vector<ConvShape> unet_convolutions(int64_t action, const std::vector<int64_t>& down, int64_t horizon) {
  std::vector<ConvShape> convs;
  auto block = [&](const std::string& name, int64_t cin, int64_t cout, int64_t length) {
    convs.push_back({name + ".conv0", cin, cout, 5, 1, 2, length});
    convs.push_back({name + ".conv1", cout, cout, 5, 1, 2, length});
    if (cin != cout) convs.push_back({name + ".residual", cin, cout, 1, 1, 0, length});
  };
  std::vector<int64_t> dims{action};
  dims.insert(dims.end(), down.begin(), down.end());
  int64_t length = horizon;
  for (size_t i = 0; i + 1 < dims.size(); ++i) {
    const std::string level = "down" + std::to_string(i);
    block(level + ".block0", dims[i], dims[i + 1], length);
    block(level + ".block1", dims[i + 1], dims[i + 1], length);
    if (i + 2 < dims.size()) {
      convs.push_back({level + ".downsample", dims[i + 1], dims[i + 1], 3, 2, 1, length});
      length /= 2;
    }
  }
  block("mid0", down.back(), down.back(), length);
  block("mid1", down.back(), down.back(), length);
  for (size_t i = dims.size() - 1; i >= 2; --i) {  // up levels: (dims[i-1], dims[i]) reversed, first pair left out
    const std::string level = "up" + std::to_string(dims.size() - 1 - i);
    block(level + ".block0", 2 * dims[i], dims[i - 1], length);
    block(level + ".block1", dims[i - 1], dims[i - 1], length);
    length *= 2;  // the transposed convolution (not timed)
  }
  convs.push_back({"final.block", down.front(), down.front(), 5, 1, 2, length});
  convs.push_back({"final.projection", down.front(), action, 1, 1, 0, length});
  return convs;
}

// One convolution on forediff's kernels: packed weights, the zero-padded channel-last input
// [B][pad + L + pad][ld] (ld: cin rounded up to kDepthAlign, as the plan's activations) and the GEMM
// task whose column (b, l) points at input row l * stride, K rows of ld values deep.
struct ForediffConv {
  PackedWeights w;
  std::vector<float> input, output;
  forediff::AlignedBuffer<unsigned char> staged;
  GemmTask task;
};

std::unique_ptr<ForediffConv> make_forediff(const ConvShape& s, int64_t batch, WeightType type,
                                            const std::vector<float>& weights, const std::vector<float>& bias,
                                            const std::vector<float>& x_ncw) {
  auto c = std::make_unique<ForediffConv>();
  const int64_t ld = forediff::infer::round_up(s.cin, forediff::infer::kDepthAlign);
  const int64_t depth = s.kernel * ld, rows = s.length + 2 * s.pad, lout = s.out_length();
  const auto value = [&](int64_t o, int64_t j) {
    const int64_t tap = j / ld, ch = j % ld;
    return ch < s.cin ? weights[static_cast<size_t>((o * s.cin + ch) * s.kernel + tap)] : 0.0f;
  };
  c->w.pack(s.cout, depth, type, value, forediff::infer::fma_weights_in_panels(forediff::infer::FmaKernels::kAuto));
  std::copy(bias.begin(), bias.end(), c->w.bias.begin());
  c->input.assign(static_cast<size_t>(batch * rows * ld), 0.0f);
  for (int64_t b = 0; b < batch; ++b)
    for (int64_t ch = 0; ch < s.cin; ++ch)
      for (int64_t l = 0; l < s.length; ++l)
        c->input[static_cast<size_t>((b * rows + s.pad + l) * ld + ch)] =
            x_ncw[static_cast<size_t>((b * s.cin + ch) * s.length + l)];
  c->output.assign(static_cast<size_t>(batch * lout * s.cout), 0.0f);
  for (int64_t b = 0; b < batch; ++b)
    for (int64_t l = 0; l < lout; ++l) {
      c->task.in.push_back(c->input.data() + (b * rows + l * s.stride) * ld);
      c->task.out.push_back(c->output.data() + (b * lout + l) * s.cout);
    }
  c->task.w = &c->w;
  if (c->w.panels) {
    c->staged = forediff::AlignedBuffer<unsigned char>(static_cast<size_t>(forediff::infer::staging_bytes(c->task)));
    c->task.staged = c->staged.data();
  }
  return c;
}

// One pass over every convolution on a team of `threads`: stage, barrier, each thread's rows, barrier.
void run_forediff(std::vector<std::unique_ptr<ForediffConv>>& convs, int threads) {
#pragma omp parallel num_threads(threads)
  {
    const int tid = omp_get_thread_num(), nt = omp_get_num_threads();
    for (auto& c : convs) {
      const GemmTask& t = c->task;
      if (t.staged) {
        forediff::infer::stage_columns(t, tid, nt);
#pragma omp barrier
      }
      int64_t r0, r1;
      forediff::infer::split_rows(t, tid, nt, &r0, &r1);
      if (t.staged)
        forediff::infer::staged_gemm_rows(t, r0, r1);
      else
        forediff::infer::gemm_rows(t, r0, r1);
#pragma omp barrier
    }
  }
}

// One convolution on oneDNN: the primitive, its arguments in the layouts it chose.
struct OnednnConv {
  dnnl::convolution_forward prim;
  std::string implementation;  // the kernel oneDNN chose (primitive_desc::impl_info_str)
  std::unordered_map<int, dnnl::memory> args;
  dnnl::memory dst_ncw;  // f32 mode: the output reordered for the comparison
  dnnl::reorder to_ncw;
};

std::unique_ptr<OnednnConv> make_onednn(const ConvShape& s, int64_t batch, const std::string& mode,
                                        const std::vector<float>& weights, const std::vector<float>& bias,
                                        const std::vector<float>& x_ncw, dnnl::engine& eng, dnnl::stream& strm) {
  using dt = dnnl::memory::data_type;
  using tag = dnnl::memory::format_tag;
  const dt src_t = mode == "f32" ? dt::f32 : mode == "int8" ? dt::u8 : dt::bf16;
  const dt wei_t = mode == "f32" ? dt::f32 : mode == "int8" ? dt::s8 : dt::bf16;
  const dnnl::memory::dims src_dims{batch, s.cin, s.length}, wei_dims{s.cout, s.cin, s.kernel},
      dst_dims{batch, s.cout, s.out_length()}, bias_dims{s.cout};
  const dnnl::memory::desc src_any(src_dims, src_t, tag::any), wei_any(wei_dims, wei_t, tag::any),
      bias_md(bias_dims, dt::f32, tag::x), dst_any(dst_dims, dt::f32, tag::any);
  dnnl::convolution_forward::desc d(dnnl::prop_kind::forward_inference, dnnl::algorithm::convolution_direct,
                                    src_any, wei_any, bias_md, dst_any, {s.stride}, {s.pad}, {s.pad});
  dnnl::primitive_attr attr;
  std::vector<float> wscale(static_cast<size_t>(s.cout), 1.0f);
  if (mode == "int8") {
    // Per-output-channel weight scales (as forediff's), one activation scale: fixed values (timing only).
    for (int64_t o = 0; o < s.cout; ++o) wscale[static_cast<size_t>(o)] = 1.0f / 127.0f / 64.0f;
    attr.set_output_scales(1 << 1, wscale);
  }
  dnnl::convolution_forward::primitive_desc pd(d, attr, eng);
  auto c = std::make_unique<OnednnConv>();
  c->prim = dnnl::convolution_forward(pd);
  c->implementation = pd.impl_info_str();

  // The plain-layout f32 data, converted (reordered, with quantisation for int8) into oneDNN's choice.
  dnnl::memory src_plain({src_dims, dt::f32, tag::ncw}, eng, const_cast<float*>(x_ncw.data()));
  dnnl::memory wei_plain({wei_dims, dt::f32, tag::oiw}, eng, const_cast<float*>(weights.data()));
  dnnl::memory src(pd.src_desc(), eng), wei(pd.weights_desc(), eng), dst(pd.dst_desc(), eng);
  dnnl::memory bias_mem(bias_md, eng);
  std::memcpy(bias_mem.get_data_handle(), bias.data(), bias.size() * sizeof(float));
  dnnl::primitive_attr quant;
  if (mode == "int8") quant.set_output_scales(0, {64.0f});  // values of |x| <= 2 into u8's range
  dnnl::reorder(src_plain, src, quant).execute(strm, src_plain, src);
  dnnl::primitive_attr wquant;
  if (mode == "int8") wquant.set_output_scales(0, {127.0f * 4.0f});
  dnnl::reorder(wei_plain, wei, wquant).execute(strm, wei_plain, wei);
  strm.wait();
  c->args = {{DNNL_ARG_SRC, src}, {DNNL_ARG_WEIGHTS, wei}, {DNNL_ARG_BIAS, bias_mem}, {DNNL_ARG_DST, dst}};
  c->dst_ncw = dnnl::memory({dst_dims, dt::f32, tag::ncw}, eng);
  c->to_ncw = dnnl::reorder(dst, c->dst_ncw);
  return c;
}

void run_onednn(std::vector<std::unique_ptr<OnednnConv>>& convs, dnnl::stream& strm) {
  for (auto& c : convs) c->prim.execute(strm, c->args);
  strm.wait();
}

double seconds_of(const std::function<void()>& f) {
  const auto t0 = std::chrono::steady_clock::now();
  f();
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace

int main(int argc, char** argv) {
  int rounds = 7;
  for (int i = 1; i < argc; ++i) {
    if (std::string(argv[i]) == "--rounds" && i + 1 < argc) {
      rounds = std::max(1, std::atoi(argv[++i]));
    } else {
      std::fprintf(stderr, "usage: %s [--rounds R]\n", argv[0]);
      return 2;
    }
  }
  const std::vector<ConvShape> shapes = unet_convolutions(4, {512, 1024, 2048}, 16);
  double f32_bytes = 0;
  for (const auto& s : shapes) f32_bytes += 4.0 * static_cast<double>(s.cin * s.cout * s.kernel);
  const double bandwidth = forediff_bench::probe_bandwidth(2);
  const dnnl::version_t* v = dnnl_version();
  std::printf("%zu convolutions, %.1f MB of f32 weights; oneDNN %d.%d.%d (%s); bandwidth probe %.1f GB/s; "
              "forediff weight types here: %s\n",
              shapes.size(), f32_bytes * 1e-6, v->major, v->minor, v->patch, v->cpu_runtime == DNNL_RUNTIME_OMP ? "OpenMP" : "other runtime",
              bandwidth * 1e-9, forediff::infer::supported_weight_types().c_str());

  // The same random weights, biases and inputs for both libraries.
  forediff::Generator gen(7);
  std::vector<std::vector<float>> weights, biases;
  for (const auto& s : shapes) {
    const float bound = 1.0f / std::sqrt(static_cast<float>(s.cin * s.kernel));
    weights.push_back(forediff::Tensor<float>::rand({s.cout * s.cin * s.kernel}, gen, -bound, bound).to_vector());
    biases.push_back(forediff::Tensor<float>::rand({s.cout}, gen, -bound, bound).to_vector());
  }
  dnnl::engine eng(dnnl::engine::kind::cpu, 0);
  dnnl::stream strm(eng);

  struct Mode {
    std::string name;
    WeightType forediff;
  };
  std::vector<Mode> modes{{"f32", WeightType::kFloat32}, {"bf16", WeightType::kBFloat16}};
  if (forediff::infer::weight_type_supported(WeightType::kBFloat16Avx512)) modes.push_back({"bf16x", WeightType::kBFloat16Avx512});
  if (forediff::infer::weight_type_supported(WeightType::kInt8Vnni)) modes.push_back({"int8", WeightType::kInt8Vnni});

  std::printf("\n%-6s %5s %7s %12s %12s %10s %14s\n", "mode", "batch", "threads", "forediff ms", "oneDNN ms",
              "oneDNN/fd", "max rel diff");
  for (int64_t batch : {1, 8}) {
    std::vector<std::vector<float>> inputs;
    for (const auto& s : shapes)
      inputs.push_back(forediff::Tensor<float>::rand({batch * s.cin * s.length}, gen, -2.0f, 2.0f).to_vector());
    for (const Mode& mode : modes) {
      std::vector<std::unique_ptr<ForediffConv>> fd;
      for (size_t i = 0; i < shapes.size(); ++i)
        fd.push_back(make_forediff(shapes[i], batch, mode.forediff, weights[i], biases[i], inputs[i]));
      // oneDNN fixes a primitive's thread count when it creates it (omp_get_max_threads then): the
      // primitives are made again for each thread count.
      std::vector<std::unique_ptr<OnednnConv>> dn;
      const auto make_all = [&](int threads) {
        omp_set_num_threads(threads);
        dn.clear();
        const std::string onednn_mode = mode.name == "bf16x" ? "bf16" : mode.name;
        for (size_t i = 0; i < shapes.size(); ++i)
          dn.push_back(make_onednn(shapes[i], batch, onednn_mode, weights[i], biases[i], inputs[i], eng, strm));
      };
      make_all(1);
      std::vector<std::string> kernels;  // the implementations oneDNN chose, with how many convolutions each
      for (const auto& c : dn) kernels.push_back(c->implementation);
      std::sort(kernels.begin(), kernels.end());
      std::string chosen;
      for (size_t i = 0; i < kernels.size();) {
        size_t j = i;
        while (j < kernels.size() && kernels[j] == kernels[i]) ++j;
        chosen += (chosen.empty() ? "" : ", ") + kernels[i] + " x" + std::to_string(j - i);
        i = j;
      }
      std::printf("  %s batch %ld: oneDNN chose %s\n", mode.name.c_str(), static_cast<long>(batch), chosen.c_str());
      for (int threads : {1, 2}) {
        if (threads != 1) make_all(threads);
        run_forediff(fd, threads);  // warm-up: first touch, the primitives' caches
        run_onednn(dn, strm);
        double best_fd = 1e30, best_dn = 1e30;
        for (int r = 0; r < rounds; ++r) {
          best_fd = std::min(best_fd, seconds_of([&] { run_forediff(fd, threads); }));
          best_dn = std::min(best_dn, seconds_of([&] { run_onednn(dn, strm); }));
        }
        // f32: the two libraries' outputs, relative to the output's largest magnitude.
        std::string diff = "-";
        if (mode.name == "f32") {
          double worst = 0, scale = 0;
          for (size_t i = 0; i < shapes.size(); ++i) {
            dn[i]->to_ncw.execute(strm, dn[i]->args.at(DNNL_ARG_DST), dn[i]->dst_ncw);
            strm.wait();
            const float* ref = static_cast<const float*>(dn[i]->dst_ncw.get_data_handle());
            const ConvShape& s = shapes[i];
            const int64_t lout = s.out_length();
            for (int64_t b = 0; b < batch; ++b)
              for (int64_t o = 0; o < s.cout; ++o)
                for (int64_t l = 0; l < lout; ++l) {
                  const double a = fd[i]->output[static_cast<size_t>((b * lout + l) * s.cout + o)];
                  const double r = ref[(b * s.cout + o) * lout + l];
                  worst = std::max(worst, std::fabs(a - r));
                  scale = std::max(scale, std::fabs(r));
                }
          }
          char buf[32];
          std::snprintf(buf, sizeof buf, "%.1e", worst / std::max(scale, 1e-30));
          diff = buf;
        }
        std::printf("%-6s %5ld %7d %12.2f %12.2f %9.2fx %14s\n", mode.name.c_str(), static_cast<long>(batch), threads,
                    best_fd * 1e3, best_dn * 1e3, best_dn / best_fd, diff.c_str());
        std::fflush(stdout);
      }
    }
  }
  std::printf("\nbandwidth probe after the run: %.1f GB/s\n", forediff_bench::probe_bandwidth(2) * 1e-9);
  return 0;
}
