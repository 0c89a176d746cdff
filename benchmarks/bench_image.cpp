// The image encoders' speed: the convolutions of ResNet-18 at a 76 x 76 input (the diffusion policy's
// crop), forward + backward (input and weight gradients) at the training batch of 64 windows x 2 frames
// = 128 images, and forward alone at 1-2 images; the whole robomimic encoder (ResNet-18-GN + spatial
// softmax + Linear + ReLU) in training (forward + backward through every parameter at 128 images) and
// its planned forward (infer/image_lowering.hpp) at batch 1 (2 frames), 1 and 2 threads, beside the
// module's own forward. The PyTorch side is benchmarks/compare_image_encoder.py, which writes its
// twin's weights to a safetensors file and names it in FOREDIFF_BENCH_IMAGE_WEIGHTS (robomimic's
// VisualCore names: nets.0.nets.0.weight, ...; without it the weights are random). Run with
// --benchmark_repetitions=N for medians.
//
// Arguments: conv/* (case, batch); encoder/train (images, threads); encoder/plan and encoder/module
// (threads).
#include <benchmark/benchmark.h>

#include <cstdlib>
#include <memory>
#include <vector>

#include "forediff/autograd/image_functions.hpp"
#include "forediff/core/threading.hpp"
#include "forediff/infer/image_lowering.hpp"
#include "forediff/models/image_encoder.hpp"
#include "forediff/nn/safetensors_source.hpp"

namespace {

using forediff::Conv2dOptions;
using forediff::Generator;
using forediff::Tensor;
using forediff::ThreadCountGuard;
using forediff::Variable;

// The distinct convolutions of ResNet-18 at 76 x 76 (input channels, output channels, kernel, stride,
// padding, input size): conv1, then per layer its first 3x3 (stride 2 from layer2 on), its other 3x3s
// and the 1x1 downsample.
struct ConvCase {
  const char* name;
  int64_t cin, cout, k, stride, pad, size;
};
constexpr ConvCase kCases[] = {
    {"conv1_3x64_k7s2_76", 3, 64, 7, 2, 3, 76},         {"layer1_64x64_k3_19", 64, 64, 3, 1, 1, 19},
    {"layer2.0_64x128_k3s2_19", 64, 128, 3, 2, 1, 19},  {"layer2_128x128_k3_10", 128, 128, 3, 1, 1, 10},
    {"layer2.ds_64x128_k1s2_19", 64, 128, 1, 2, 0, 19}, {"layer3.0_128x256_k3s2_10", 128, 256, 3, 2, 1, 10},
    {"layer3_256x256_k3_5", 256, 256, 3, 1, 1, 5},      {"layer3.ds_128x256_k1s2_10", 128, 256, 1, 2, 0, 10},
    {"layer4.0_256x512_k3s2_5", 256, 512, 3, 2, 1, 5},  {"layer4_512x512_k3_3", 512, 512, 3, 1, 1, 3},
    {"layer4.ds_256x512_k1s2_5", 256, 512, 1, 2, 0, 5},
};
constexpr int kNumCases = static_cast<int>(sizeof(kCases) / sizeof(kCases[0]));

struct ConvData {
  Tensor<float> x, W, g;
  Conv2dOptions o;
};
ConvData conv_data(const ConvCase& c, int64_t batch) {
  Generator gen(1);
  ConvData d;
  d.o = Conv2dOptions::square(c.stride, c.pad);
  d.x = Tensor<float>::randn({batch, c.cin, c.size, c.size}, gen);
  d.W = Tensor<float>::randn({c.cout, c.cin, c.k, c.k}, gen);
  const int64_t out = forediff::conv2d_output_size(c.size, c.k, c.stride, c.pad);
  d.g = Tensor<float>::randn({batch, c.cout, out, out}, gen);
  return d;
}

void BM_ConvTrain(benchmark::State& state) {
  const ConvCase& c = kCases[state.range(0)];
  const ConvData d = conv_data(c, state.range(1));
  for (auto _ : state) {
    Tensor<float> y = forediff::conv2d(d.x, d.W, Tensor<float>(), d.o);
    Tensor<float> dx, dW;
    forediff::conv2d_backward(d.g, d.x, d.W, d.x.shape(), d.W.shape(), d.o, &dx, &dW,
                              static_cast<Tensor<float>*>(nullptr));
    benchmark::DoNotOptimize(y.data());
    benchmark::DoNotOptimize(dW.data());
  }
  state.SetLabel(c.name);
}

void BM_ConvForward(benchmark::State& state) {
  const ConvCase& c = kCases[state.range(0)];
  const ConvData d = conv_data(c, state.range(1));
  for (auto _ : state) {
    Tensor<float> y = forediff::conv2d(d.x, d.W, Tensor<float>(), d.o);
    benchmark::DoNotOptimize(y.data());
  }
  state.SetLabel(c.name);
}

void conv_args(benchmark::internal::Benchmark* b, std::vector<int64_t> batches) {
  for (int i = 0; i < kNumCases; ++i)
    for (int64_t n : batches) b->Args({i, n});
}

// robomimic's VisualCore at 76 x 76 with its ReLU feature activation, eval mode (no crop inside).
forediff::VisualCore<float>& core() {
  static std::unique_ptr<forediff::VisualCore<float>> c = [] {
    Generator gen(3);
    auto c = std::make_unique<forediff::VisualCore<float>>(forediff::VisualCoreOptions{}, gen);
    if (const char* path = std::getenv("FOREDIFF_BENCH_IMAGE_WEIGHTS")) {
      forediff::LoadOptions o;
      o.ignore_prefixes = {"backbone.", "pool."};  // robomimic's aliases of nets.0 and nets.1
      forediff::load_state_dict(
          *c, forediff::safetensors_source<float>(forediff::SafetensorsFile::read(path)), o);
    }
    return c;
  }();
  return *c;
}

void BM_EncoderTrain(benchmark::State& state) {
  ThreadCountGuard guard(static_cast<int>(state.range(1)));
  Generator gen(5);
  const Tensor<float> images = Tensor<float>::rand({state.range(0), 3, 76, 76}, gen, -1.0f, 1.0f);
  auto& enc = core();
  enc.train();
  auto step = [&] {
    enc.zero_grad();
    Variable<float> y = forediff::relu(enc.forward(Variable<float>(images)));
    forediff::sum(y).backward();
    benchmark::DoNotOptimize(y.value().data());
  };
  step();  // warm-up: the first step also grows the heap and conv2d's work buffers
  for (auto _ : state) step();
  state.SetItemsProcessed(state.iterations() * state.range(0));
}

void BM_EncoderModuleForward(benchmark::State& state) {
  ThreadCountGuard guard(static_cast<int>(state.range(0)));
  Generator gen(5);
  const Tensor<float> images = Tensor<float>::rand({2, 3, 76, 76}, gen, -1.0f, 1.0f);
  auto& enc = core();
  enc.eval();
  for (auto _ : state) {
    forediff::NoGradGuard no_grad;
    Variable<float> y = forediff::relu(enc.forward(Variable<float>(images)));
    benchmark::DoNotOptimize(y.value().data());
  }
}

void BM_EncoderPlan(benchmark::State& state) {
  Generator gen(5);
  const Tensor<float> images = Tensor<float>::rand({2, 3, 76, 76}, gen, -1.0f, 1.0f);
  forediff::infer::ImageEncoderPlan plan(core(), forediff::infer::ImageShape{2, 3, 76, 76}, true,
                                         static_cast<int>(state.range(0)));
  plan.forward(images);
  for (auto _ : state) benchmark::DoNotOptimize(plan.forward(images).data());
  state.counters["GFLOP/s"] =
      benchmark::Counter(plan.flops() * 1e-9, benchmark::Counter::kIsIterationInvariantRate);
}

}  // namespace

BENCHMARK(BM_ConvTrain)->Name("conv/train")->Apply([](auto* b) {
                                             conv_args(b, {64});
                                           }) -> Unit(benchmark::kMillisecond);
BENCHMARK(BM_ConvForward)->Name("conv/forward")->Apply([](auto* b) {
                                                 conv_args(b, {1, 2});
                                               }) -> Unit(benchmark::kMillisecond);
BENCHMARK(BM_EncoderTrain)
    ->Name("encoder/train")
    ->Args({128, 1})
    ->Args({128, 2})
    ->Unit(benchmark::kMillisecond);
BENCHMARK(BM_EncoderModuleForward)->Name("encoder/module")->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_EncoderPlan)->Name("encoder/plan")->Arg(1)->Arg(2)->Unit(benchmark::kMillisecond);

BENCHMARK_MAIN();
