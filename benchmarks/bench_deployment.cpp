// The deployment path's latency (vision/ and deploy/): one or two 1280x720 depth frames (a RealSense
// D435's depth resolution) to the policy's 512-point cloud, and a whole control step, frame + state to
// the next actions through deploy::PolicyRunner with the full-size DP3 (random weights at DP3's
// MetaWorld size), so the loop's latency is one number. The frames are ray cast from a synthetic table
// scene (a table plane, a box and a cylinder seen from 0.8 m at 45 degrees, 1 mm Gaussian depth noise,
// 2 % missing pixels, uint16 millimetres). Counters: ms, points (cropped points before the voxel grid),
// voxels (points farthest point sampling chose from).
//
//   cloud/<cams>cam/voxel<mm>/t<threads>         CloudPipeline::run on one frame per camera
//   fps_only/full_frame                          farthest point sampling over every cropped point of one
//                                                frame (no voxel grid), once: what the voxel grid avoids
//   control_step/<cams>cam/<mode>/t<threads>     PolicyRunner observe + act, full-size DP3
#include <benchmark/benchmark.h>

#include <array>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "forediff/core/threading.hpp"
#include "forediff/deploy/policy_runner.hpp"
#include "forediff/infer/weights_mode.hpp"
#include "forediff/vision/cloud_pipeline.hpp"

namespace {

using forediff::vision::CameraFrame;
using forediff::vision::CloudPipeline;
using forediff::vision::CloudPipelineOptions;

constexpr int kWidth = 1280, kHeight = 720;

// A camera at `eye` looking at `target` (world z up), as an optical-frame pose.
forediff::vision::RigidTransform look_at(std::array<double, 3> eye, std::array<double, 3> target) {
  auto normalise = [](std::array<double, 3> v) {
    const double n = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    return std::array<double, 3>{v[0] / n, v[1] / n, v[2] / n};
  };
  auto cross = [](std::array<double, 3> a, std::array<double, 3> b) {
    return std::array<double, 3>{a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]};
  };
  const auto z = normalise({target[0] - eye[0], target[1] - eye[1], target[2] - eye[2]});
  const auto x = normalise(cross(z, {0, 0, 1}));
  const auto y = cross(z, x);
  forediff::vision::RigidTransform t;
  for (int r = 0; r < 3; ++r) {
    t.rotation[size_t(3 * r)] = x[size_t(r)], t.rotation[size_t(3 * r + 1)] = y[size_t(r)];
    t.rotation[size_t(3 * r + 2)] = z[size_t(r)];
  }
  t.translation = eye;
  return t;
}

// Distance along the unit-z camera ray (camera-frame depth) to the nearest surface of the scene.
double cast(const std::array<double, 3>& o, const std::array<double, 3>& d) {
  double best = std::numeric_limits<double>::infinity();
  if (d[2] < 0) best = -o[2] / d[2];  // the table plane z = 0
  // The box [-0.05, 0.05] x [-0.05, 0.05] x [0, 0.1] by slabs.
  double t0 = 0, t1 = best;
  const double lo[3] = {-0.05, -0.05, 0}, hi[3] = {0.05, 0.05, 0.1};
  bool hit = true;
  for (int a = 0; a < 3 && hit; ++a) {
    double ta = (lo[a] - o[size_t(a)]) / d[size_t(a)], tb = (hi[a] - o[size_t(a)]) / d[size_t(a)];
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta), t1 = std::min(t1, tb);
    hit = t0 <= t1;
  }
  if (hit) best = std::min(best, t0);
  // A cylinder of radius 0.04 m and height 0.15 m at (0.15, 0.1), its side only.
  const double px = o[0] - 0.15, py = o[1] - 0.1;
  const double a = d[0] * d[0] + d[1] * d[1], b = 2 * (px * d[0] + py * d[1]), c = px * px + py * py - 0.04 * 0.04;
  const double disc = b * b - 4 * a * c;
  if (disc >= 0 && a > 0) {
    const double t = (-b - std::sqrt(disc)) / (2 * a), z = o[2] + t * d[2];
    if (t > 0 && z >= 0 && z <= 0.15) best = std::min(best, t);
  }
  return best;
}

struct SyntheticCamera {
  forediff::vision::PinholeIntrinsics intrinsics{kWidth, kHeight, 910, 910, 640, 360};
  forediff::vision::RigidTransform pose;
  std::vector<uint16_t> depth;
  std::vector<uint8_t> rgb;

  SyntheticCamera(std::array<double, 3> eye, uint32_t seed) : pose(look_at(eye, {0, 0, 0})) {
    std::mt19937 g(seed);
    std::normal_distribution<double> noise(0, 0.001);
    std::uniform_real_distribution<double> u(0, 1);
    depth.resize(size_t(kWidth) * kHeight);
    rgb.resize(depth.size() * 3);
    const auto& R = pose.rotation;
    for (int v = 0; v < kHeight; ++v)
      for (int x = 0; x < kWidth; ++x) {
        const double rc[3] = {(x - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, 1};
        const std::array<double, 3> d = {R[0] * rc[0] + R[1] * rc[1] + R[2], R[3] * rc[0] + R[4] * rc[1] + R[5],
                                         R[6] * rc[0] + R[7] * rc[1] + R[8]};
        const double z = cast(eye, d) + noise(g);
        const size_t i = size_t(v) * kWidth + size_t(x);
        depth[i] = u(g) < 0.02 || !(z < 10) ? 0 : uint16_t(std::lround(z * 1000));
        for (int c = 0; c < 3; ++c) rgb[3 * i + size_t(c)] = uint8_t(g() % 256);
      }
  }
  CameraFrame frame() const {
    CameraFrame f;
    f.depth = forediff::vision::DepthImage::from_uint16(depth.data(), kWidth, kHeight);
    f.color = forediff::vision::ColorImage::from_rgb(rgb.data(), kWidth, kHeight);
    f.intrinsics = intrinsics;
    f.camera_to_world = pose;
    return f;
  }
};

const std::vector<CameraFrame>& cameras(int n) {
  static const SyntheticCamera a({0, -0.57, 0.57}, 1), b({0.57, 0, 0.57}, 2);
  static const std::vector<CameraFrame> one = {a.frame()}, two = {a.frame(), b.frame()};
  return n == 1 ? one : two;
}

// The workspace above the table, the table's surface included.
CloudPipelineOptions workspace(double voxel_size) {
  CloudPipelineOptions o;
  o.num_points = 512;
  o.crop_min = {-0.35, -0.3, -0.01}, o.crop_max = {0.35, 0.3, 0.4};
  o.voxel_size = voxel_size;
  return o;
}

void set_counters(benchmark::State& state, const CloudPipeline& p, double seconds) {
  int64_t kept = 0;
  for (int64_t k : p.stats().kept) kept += k;
  state.counters["ms"] = benchmark::Counter(seconds * 1e3 / double(state.iterations()));
  state.counters["points"] = double(kept);
  state.counters["voxels"] = double(p.stats().sampled_from);
}

void bm_cloud(benchmark::State& state, int cams, double voxel, int threads) {
  forediff::ThreadCountGuard guard(threads);
  CloudPipeline p(workspace(voxel));
  std::vector<float> out(size_t(512 * p.channels()));
  p.run(cameras(cams), out.data());  // warm-up: the pipeline's buffers
  double seconds = 0;
  for (auto _ : state) {
    const auto t0 = std::chrono::steady_clock::now();
    p.run(cameras(cams), out.data());
    seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  }
  set_counters(state, p, seconds);
}

void bm_fps_full_frame(benchmark::State& state) {
  forediff::ThreadCountGuard guard(2);
  CloudPipeline all(workspace(0));
  double seconds = 0;
  for (auto _ : state) {
    const auto t0 = std::chrono::steady_clock::now();
    benchmark::DoNotOptimize(all.run(cameras(1)));
    seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  }
  set_counters(state, all, seconds);
}

void bm_control_step(benchmark::State& state, int cams, const std::string& mode, int threads) {
  static std::shared_ptr<forediff::DiffusionPolicy<float>> policy = [] {
    forediff::Generator gen(0);
    auto p = std::make_shared<forediff::DiffusionPolicy<float>>(
        forediff::PolicyConfig::defaults_for(forediff::PolicyKind::kDp3), gen);
    p->normalizer().fit("point_cloud", forediff::Tensor<float>::randn({64, 32, 6}, gen));
    p->normalizer().fit("agent_pos", forediff::Tensor<float>::randn({64, 9}, gen));
    p->normalizer().fit("action", forediff::Tensor<float>::randn({64, 4}, gen));
    return p;
  }();
  const std::optional<forediff::infer::WeightType> type = forediff::infer::planned_weight_type(mode);
  if (!type || !forediff::infer::weight_type_supported(*type)) {
    state.SkipWithError((mode + " is not supported on this machine").c_str());
    return;
  }
  forediff::deploy::RunnerOptions o;
  o.cloud = workspace(0.005);
  o.plan.weights = *type;
  o.plan.threads = threads;
  forediff::ThreadCountGuard guard(threads);
  forediff::deploy::PolicyRunner runner(policy, o);
  const std::vector<float> s(9, 0.1f);
  runner.observe(cameras(cams), s);
  runner.act();  // warm-up
  double seconds = 0, observe = 0, act = 0;
  for (auto _ : state) {
    const auto t0 = std::chrono::steady_clock::now();
    runner.observe(cameras(cams), s);
    benchmark::DoNotOptimize(runner.act().data());
    seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    observe += runner.last_observe_ms(), act += runner.last_act_ms();
  }
  state.counters["ms"] = benchmark::Counter(seconds * 1e3 / double(state.iterations()));
  state.counters["observe_ms"] = benchmark::Counter(observe / double(state.iterations()));
  state.counters["act_ms"] = benchmark::Counter(act / double(state.iterations()));
}

void register_all() {
  for (int cams : {1, 2})
    for (int threads : {1, 2})
      for (double voxel : {0.005, 0.01}) {
        const std::string name = "cloud/" + std::to_string(cams) + "cam/voxel" + std::to_string(int(voxel * 1000)) +
                                 "mm/t" + std::to_string(threads);
        benchmark::RegisterBenchmark(name.c_str(), bm_cloud, cams, voxel, threads)->Unit(benchmark::kMillisecond);
      }
  benchmark::RegisterBenchmark("fps_only/full_frame", bm_fps_full_frame)->Iterations(1)->Unit(benchmark::kMillisecond);
  for (int cams : {1, 2})
    for (const char* mode : {"f32", "bf16", "bf16-avx512", "int8-vnni", "bf16-amx", "int8-amx"}) {
      const std::string name = "control_step/" + std::to_string(cams) + "cam/" + mode + "/t2";
      benchmark::RegisterBenchmark(name.c_str(), bm_control_step, cams, std::string(mode), 2)
          ->Unit(benchmark::kMillisecond)
          ->MinTime(2.0);
    }
}

}  // namespace

int main(int argc, char** argv) {
  register_all();
  benchmark::Initialize(&argc, argv);
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
