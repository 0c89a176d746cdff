// The camera-to-cloud pipeline (vision/): back-projection against closed-form geometry, encodings,
// crop bounds, the voxel grid against a brute-force twin, farthest point sampling's start, fusion
// order, independence from the thread count, and the errors for bad frames.
#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <map>
#include <random>
#include <string>
#include <vector>

#include "error_text.hpp"
#include "forediff/core/threading.hpp"
#include "forediff/envs/camera_calibration.hpp"
#include "forediff/vision/cloud_pipeline.hpp"

namespace forediff {
namespace {

using vision::CameraFrame;
using vision::CloudPipeline;
using vision::CloudPipelineOptions;
using vision::ColorImage;
using vision::DepthImage;
using vision::PinholeIntrinsics;
using vision::RigidTransform;

using forediff_test::error_of;

void expect_error(const std::function<void()>& f, const std::vector<std::string>& parts) {
  const std::string msg = error_of(f);
  ASSERT_FALSE(msg.empty()) << "no forediff::Error thrown";
  for (const auto& p : parts)
    EXPECT_NE(msg.find(p), std::string::npos) << "'" << msg << "' lacks '" << p << "'";
}

// A w x h float depth image of random depths in [0.5, 1.5] m with some holes, and a colour image.
struct Scene {
  int w, h;
  std::vector<float> depth;
  std::vector<uint8_t> rgb;
  Scene(int width, int height, uint32_t seed, double holes = 0.1) : w(width), h(height) {
    std::mt19937 g(seed);
    std::uniform_real_distribution<float> u(0.5f, 1.5f), p(0, 1);
    for (int i = 0; i < w * h; ++i) depth.push_back(p(g) < holes ? 0.0f : u(g));
    for (int i = 0; i < 3 * w * h; ++i) rgb.push_back(uint8_t(g() % 256));
  }
  CameraFrame frame(bool colour = true) const {
    CameraFrame f;
    f.depth = DepthImage::from_float(depth.data(), w, h);
    if (colour) f.color = ColorImage::from_rgb(rgb.data(), w, h);
    f.intrinsics = {w, h, 0.8 * w, 0.8 * w, 0.5 * w - 0.3, 0.5 * h + 0.2};
    return f;
  }
};

// A rotation about z by `deg` and a translation.
RigidTransform pose(double deg, double tx, double ty, double tz) {
  const double a = deg * M_PI / 180;
  RigidTransform t;
  t.rotation = {std::cos(a), -std::sin(a), 0, std::sin(a), std::cos(a), 0, 0, 0, 1};
  t.translation = {tx, ty, tz};
  return t;
}

// Every cropped point, in raster order (num_points large enough that nothing is sampled).
std::vector<float> all_points(const std::vector<CameraFrame>& cams, CloudPipelineOptions o) {
  int64_t pixels = 0;
  for (const auto& c : cams) pixels += int64_t(c.depth.width) * c.depth.height;
  o.num_points = pixels;
  CloudPipeline p(o);
  const Tensor<float> t = p.run(cams);
  std::vector<float> v = t.to_vector();
  v.resize(size_t(p.stats().sampled_from * p.channels()));
  return v;
}

TEST(CloudPipeline, BackProjectsEveryPixelThroughIntrinsicsAndPose) {
  const Scene s(7, 5, 1);
  CameraFrame f = s.frame();
  f.camera_to_world = pose(30, 0.1, -0.2, 0.3);
  CloudPipelineOptions o;
  o.color = true;
  const std::vector<float> pts = all_points({f}, o);
  // The closed form: camera point z ((u - cx) / fx, (v - cy) / fy, 1), then R p + t.
  size_t n = 0;
  for (int v = 0; v < s.h; ++v)
    for (int u = 0; u < s.w; ++u) {
      const double z = s.depth[size_t(v * s.w + u)];
      if (!(z > 0)) continue;
      const double xc = (u - f.intrinsics.cx) / f.intrinsics.fx * z,
                   yc = (v - f.intrinsics.cy) / f.intrinsics.fy * z;
      const auto& R = f.camera_to_world.rotation;
      const auto& t = f.camera_to_world.translation;
      const double want[3] = {R[0] * xc + R[1] * yc + R[2] * z + t[0],
                              R[3] * xc + R[4] * yc + R[5] * z + t[1],
                              R[6] * xc + R[7] * yc + R[8] * z + t[2]};
      ASSERT_LT(n * 6 + 5, pts.size());
      for (int k = 0; k < 3; ++k) EXPECT_NEAR(pts[n * 6 + k], want[k], 1e-6) << u << "," << v;
      for (int k = 0; k < 3; ++k) EXPECT_EQ(pts[n * 6 + 3 + k], float(s.rgb[size_t(3 * (v * s.w + u) + k)]));
      ++n;
    }
  EXPECT_EQ(pts.size(), n * 6);
}

TEST(CloudPipeline, Uint16DepthIsUnitsOfItsScaleAndZeroIsNoMeasurement) {
  const int w = 6, h = 4;
  std::vector<uint16_t> mm(w * h);
  std::vector<float> metres(w * h);
  for (int i = 0; i < w * h; ++i) {
    mm[size_t(i)] = uint16_t(i % 5 == 0 ? 0 : 400 + 37 * i);
    metres[size_t(i)] = float(mm[size_t(i)] * 0.00025);
  }
  CameraFrame a, b;
  a.depth = DepthImage::from_uint16(mm.data(), w, h, 0.00025);  // an L515's depth unit
  b.depth = DepthImage::from_float(metres.data(), w, h);
  a.intrinsics = b.intrinsics = {w, h, 5, 5, 3, 2};
  const std::vector<float> pa = all_points({a}, {}), pb = all_points({b}, {});
  ASSERT_EQ(pa.size(), pb.size());
  EXPECT_EQ(pa.size(), size_t(3 * (w * h - (w * h + 4) / 5)));
  for (size_t i = 0; i < pa.size(); ++i) EXPECT_NEAR(pa[i], pb[i], 1e-6);
}

TEST(CloudPipeline, CropBoundsAndDepthRange) {
  // One row of depths 1..5 m straight ahead (u = cx): points (0, 0, z).
  const std::vector<float> d = {1, 2, 3, 4, 5};
  CameraFrame f;
  f.depth = DepthImage::from_float(d.data(), 1, 5, 1);
  f.intrinsics = {1, 5, 1, 1, 0, 0};
  // Only the u = 0, v = 0 pixel lies on the axis; keep the depth image a column so every point is
  // (0, v z, z): crop on z alone.
  CloudPipelineOptions o;
  o.crop_min = {-100, -100, 2}, o.crop_max = {100, 100, 4};
  EXPECT_EQ(all_points({f}, o).size(), 3u * 1);  // strict: only z = 3
  o.crop_bounds = BoxBounds::kInclusive;
  EXPECT_EQ(all_points({f}, o).size(), 3u * 3);  // z = 2, 3, 4
  CloudPipelineOptions r;
  r.min_depth = 1.5, r.max_depth = 4;
  EXPECT_EQ(all_points({f}, r).size(), 3u * 3);  // depths 2, 3, 4
}

// The voxel grid's twin: mean per floor(p / size) cell, cells in order of first appearance.
std::vector<float> voxel_twin(const std::vector<float>& pts, int ch, double size) {
  std::map<std::array<int64_t, 3>, size_t> index;
  std::vector<std::vector<double>> sums;
  std::vector<int64_t> counts;
  for (size_t i = 0; i < pts.size() / size_t(ch); ++i) {
    const std::array<int64_t, 3> key = {int64_t(std::floor(pts[i * ch] / size)),
                                        int64_t(std::floor(pts[i * ch + 1] / size)),
                                        int64_t(std::floor(pts[i * ch + 2] / size))};
    auto [it, fresh] = index.emplace(key, sums.size());
    if (fresh) sums.emplace_back(size_t(ch), 0.0), counts.push_back(0);
    for (int c = 0; c < ch; ++c) sums[it->second][size_t(c)] += pts[i * ch + c];
    ++counts[it->second];
  }
  std::vector<float> out;
  for (size_t v = 0; v < sums.size(); ++v)
    for (int c = 0; c < ch; ++c) out.push_back(float(sums[v][size_t(c)] / double(counts[v])));
  return out;
}

TEST(CloudPipeline, VoxelGridMatchesBruteForceMeans) {
  const Scene s(64, 48, 2);
  CameraFrame f = s.frame();
  f.camera_to_world = pose(-20, 0.05, 0, 0);
  CloudPipelineOptions o;
  o.color = true;
  const std::vector<float> raw = all_points({f}, o);
  o.voxel_size = 0.25;
  const std::vector<float> got = all_points({f}, o);
  const std::vector<float> want = voxel_twin(raw, 6, 0.25);
  ASSERT_EQ(got.size(), want.size());
  EXPECT_LT(got.size(), raw.size() / 2);  // it does merge
  // Means of float-rounded points (the twin) against means of exact points: within float rounding.
  for (size_t i = 0; i < got.size(); ++i) EXPECT_NEAR(got[i], want[i], 1e-5 * (1 + std::abs(want[i]))) << i;
}

TEST(CloudPipeline, SamplingStartsAtTheFirstPointOrAtTheSeededOne) {
  const Scene s(40, 30, 3);
  const CameraFrame f = s.frame(false);
  CloudPipelineOptions o;
  const std::vector<float> raw = all_points({f}, o);
  o.num_points = 64;
  CloudPipeline first(o);
  const Tensor<float> a = first.run({f});
  // DP3's sampling: FPS over the cropped cloud from its first point.
  const Tensor<float> dp3 =
      farthest_point_sample(Tensor<float>::from_vector({int64_t(raw.size() / 3), 3}, raw), 64);
  EXPECT_EQ(a.to_vector(), dp3.to_vector());
  o.fps_seed = 7;
  CloudPipeline seeded(o), again(o);
  const Tensor<float> b = seeded.run({f}), c = again.run({f});
  EXPECT_EQ(b.to_vector(), c.to_vector());
  EXPECT_NE(b.to_vector(), a.to_vector());
  // Fewer points than asked: all of them, then zero rows.
  o.num_points = int64_t(raw.size() / 3) + 5;
  CloudPipeline big(o);
  const std::vector<float> padded = big.run({f}).to_vector();
  EXPECT_EQ(std::vector<float>(padded.begin(), padded.begin() + int64_t(raw.size())), raw);
  EXPECT_EQ(big.stats().padded, 5);
  for (size_t i = raw.size(); i < padded.size(); ++i) EXPECT_EQ(padded[i], 0.0f);
}

TEST(CloudPipeline, FusesCamerasInOrderInTheWorldFrame) {
  const Scene s0(20, 10, 4), s1(16, 12, 5);
  CameraFrame c0 = s0.frame(), c1 = s1.frame();
  c1.camera_to_world = pose(90, 1, 2, 3);
  CloudPipelineOptions o;
  o.color = true;
  std::vector<float> want = all_points({c0}, o);
  const std::vector<float> second = all_points({c1}, o);
  want.insert(want.end(), second.begin(), second.end());
  EXPECT_EQ(all_points({c0, c1}, o), want);
}

TEST(CloudPipeline, ResultsDoNotDependOnTheThreadCount) {
  // Tall enough for many row bands, wide enough that the bands run in parallel.
  const Scene s(300, 200, 6), t(300, 200, 7);
  CameraFrame a = s.frame(), b = t.frame();
  b.camera_to_world = pose(45, 0.2, 0, 0.1);
  for (double voxel : {0.0, 0.02}) {
    CloudPipelineOptions o;
    o.color = true, o.voxel_size = voxel, o.num_points = 256;
    std::vector<float> one, two;
    {
      ThreadCountGuard g(1);
      CloudPipeline p(o);
      one = p.run({a, b}).to_vector();
    }
    {
      ThreadCountGuard g(2);
      CloudPipeline p(o);
      two = p.run({a, b}).to_vector();
      EXPECT_EQ(p.run({a, b}).to_vector(), two);  // reused buffers give the same cloud
    }
    EXPECT_EQ(one, two) << "voxel " << voxel;
  }
}

TEST(CloudPipeline, BadFramesGetNamedErrors) {
  Scene s(8, 6, 8, 0.0);
  CloudPipelineOptions o;
  o.num_points = 4;
  CloudPipeline p(o);
  s.depth[size_t(2 * 8 + 5)] = std::numeric_limits<float>::quiet_NaN();
  expect_error([&] { p.run({s.frame()}); }, {"camera 0", "row 2, column 5", "not finite", "kSkip"});
  CloudPipelineOptions skip = o;
  skip.non_finite_depth = vision::NonFiniteDepth::kSkip;
  CloudPipeline ps(skip);
  EXPECT_NO_THROW(ps.run({s.frame()}));
  EXPECT_EQ(ps.stats().measured[0], 8 * 6 - 1);
  s.depth[size_t(2 * 8 + 5)] = 1.0f;

  CameraFrame f = s.frame();
  f.intrinsics.width = 9;
  expect_error([&] { p.run({s.frame(), f}); }, {"camera 1", "8x6", "intrinsics are for 9x6"});
  f = s.frame();
  f.color.width = 4;
  expect_error([&] { p.run({f}); }, {"camera 0", "colour image is 4x6", "register"});
  f = s.frame();
  f.camera_to_world.rotation[0] = 2;
  expect_error([&] { p.run({f}); }, {"not orthonormal"});
  f = s.frame();
  f.camera_to_world.rotation = {1, 0, 0, 0, -1, 0, 0, 0, 1};
  expect_error([&] { p.run({f}); }, {"determinant", "from_opengl_camera"});
  f = s.frame();
  f.intrinsics.fx = 0;
  expect_error([&] { p.run({f}); }, {"focal lengths"});
  expect_error([&] { p.run({}); }, {"no camera frames"});
  CloudPipelineOptions colour = o;
  colour.color = true;
  CloudPipeline pc(colour);
  expect_error([&] { pc.run({s.frame(false)}); }, {"camera 0 has no colour image"});

  CloudPipelineOptions far = o;
  far.crop_min = {-1, -1, 10}, far.crop_max = {1, 1, 20};
  CloudPipeline pf(far);
  expect_error([&] { pf.run({s.frame()}); }, {"cloud is empty", "48 of 48 pixels", "0 inside the crop box"});
  far.empty_cloud_is_error = false;
  CloudPipeline pz(far);
  EXPECT_EQ(pz.run({s.frame()}).to_vector(), std::vector<float>(12, 0.0f));

  CloudPipelineOptions tiny = o;
  tiny.voxel_size = 1e-7;  // 2^20 voxels is 0.1 m: the scene's depths lie beyond
  CloudPipeline pt(tiny);
  expect_error([&] { pt.run({s.frame()}); }, {"2^20 voxels", "enlarge voxel_size"});

  expect_error(
      [&] {
        CloudPipelineOptions b = o;
        b.num_points = 0;
        CloudPipeline x(b);
      },
      {"num_points"});
  expect_error(
      [&] {
        CloudPipelineOptions b = o;
        b.crop_min[1] = 5, b.crop_max[1] = 5;
        CloudPipeline x(b);
      },
      {"crop box axis 1"});
  expect_error(
      [&] {
        CloudPipelineOptions b = o;
        b.voxel_size = -1;
        CloudPipeline x(b);
      },
      {"voxel_size"});
  expect_error(
      [&] {
        CloudPipelineOptions b = o;
        b.max_depth = 0;
        CloudPipeline x(b);
      },
      {"depth range"});
}

TEST(CloudPipeline, OpenGLCameraPosesConvert) {
  // An OpenGL camera at the origin looking down -z sees a point 2 m ahead at world (0, 0, -2).
  const std::vector<float> d = {2.0f};
  CameraFrame f;
  f.depth = DepthImage::from_float(d.data(), 1, 1);
  f.intrinsics = {1, 1, 1, 1, 0, 0};
  f.camera_to_world = RigidTransform::from_opengl_camera(RigidTransform::identity());
  const std::vector<float> p = all_points({f}, {});
  ASSERT_EQ(p.size(), 3u);
  EXPECT_EQ(p[0], 0.0f);
  EXPECT_EQ(p[1], 0.0f);
  EXPECT_EQ(p[2], -2.0f);
  const auto m = RigidTransform::from_matrix({1, 0, 0, 5, 0, 1, 0, 6, 0, 0, 1, 7, 0, 0, 0, 1});
  EXPECT_EQ(m.translation, (std::array<double, 3>{5, 6, 7}));
  expect_error(
      [] {
        RigidTransform::from_matrix({1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 1, 1});
      },
      {"last row"});
}

// A store's "camera" attribute states each recorded array's row order (DP3's Adroit store keeps its image
// bottom-up and its depth top-down); one written before that has a single "rows" for both.
TEST(CameraCalibration, RowOrdersArePerArrayAndAnOlderSingleOrderReadsForBoth) {
  CameraCalibration c;
  c.intrinsics = PinholeIntrinsics::from_fovy(84, 84, 45);
  c.image_rows_bottom_up = true;
  c.depth_rows_bottom_up = false;
  c.crop_max = {1, 1, 1};
  const nlohmann::json j = to_json(c);
  EXPECT_EQ(j.at("image_rows"), "bottom-up");
  EXPECT_EQ(j.at("depth_rows"), "top-down");
  EXPECT_FALSE(j.contains("rows"));
  const CameraCalibration back = camera_calibration_from_json(j, "store");
  EXPECT_TRUE(back.image_rows_bottom_up);
  EXPECT_FALSE(back.depth_rows_bottom_up);

  nlohmann::json older = j;
  older.erase("image_rows"), older.erase("depth_rows");
  older["rows"] = "bottom-up";
  const CameraCalibration o = camera_calibration_from_json(older, "store");
  EXPECT_TRUE(o.image_rows_bottom_up && o.depth_rows_bottom_up);

  nlohmann::json half = j;
  half.erase("depth_rows");
  expect_error([&] { camera_calibration_from_json(half, "store"); }, {"store", "has no 'depth_rows'"});
  older.erase("rows");
  expect_error([&] { camera_calibration_from_json(older, "store"); }, {"has no 'rows'", "'image_rows'"});
  nlohmann::json bad = j;
  bad["depth_rows"] = "up";
  expect_error([&] { camera_calibration_from_json(bad, "store"); },
               {"'depth_rows' must be \"bottom-up\" or \"top-down\""});
}

TEST(FarthestPointSampler, MatchesTheSequentialDefinitionOnLargeCloudsWithTies) {
  // Coordinates on a coarse grid give many equal distances; a cloud large enough to split the scan.
  std::mt19937 g(9);
  const int64_t n = 70000;
  std::vector<float> p(size_t(n * 3));
  for (auto& v : p) v = float(g() % 64) / 64.0f;
  std::vector<float> min_d2(size_t(n), std::numeric_limits<float>::infinity());
  std::vector<int64_t> want = {0};
  for (int s = 1; s < 64; ++s) {
    const int64_t l = want.back();
    int64_t best = 0;
    float best_d2 = -1;
    for (int64_t i = 0; i < n; ++i) {
      const float dx = p[size_t(i * 3)] - p[size_t(l * 3)], dy = p[size_t(i * 3 + 1)] - p[size_t(l * 3 + 1)],
                  dz = p[size_t(i * 3 + 2)] - p[size_t(l * 3 + 2)];
      const float d2 = (dx * dx + dy * dy) + dz * dz;
      if (d2 < min_d2[size_t(i)]) min_d2[size_t(i)] = d2;
      if (min_d2[size_t(i)] > best_d2) best_d2 = min_d2[size_t(i)], best = i;
    }
    want.push_back(best);
  }
  for (int threads : {1, 2}) {
    ThreadCountGuard guard(threads);
    FarthestPointSampler<float> s;
    EXPECT_EQ(s.sample(p.data(), 3, n, 64), want) << threads << " threads";
  }
}

}  // namespace
}  // namespace forediff
