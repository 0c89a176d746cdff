// From depth cameras to the point cloud a DP3-style policy reads: every camera's depth back-projected
// into the world frame (with its colour when asked), the cameras fused into one cloud, DP3's crop box,
// an optional voxel grid, and farthest point sampling to the policy's N points (zero rows pad a cloud
// with fewer points, as DP3's point_cloud_sampling does).
//
// Deterministic: the same frames and options give the same cloud bit for bit, whatever the thread
// count (rows are processed in fixed bands whose results are combined in band order). A pipeline keeps
// its buffers between calls, so a control loop's frames stop allocating after the first.
#pragma once

#include <array>
#include <cstdint>
#include <limits>
#include <optional>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/rng.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/core/threading.hpp"
#include "forediff/data/farthest_point_sampler.hpp"
#include "forediff/data/point_cloud.hpp"
#include "forediff/vision/backprojection.hpp"
#include "forediff/vision/images.hpp"

namespace forediff {
namespace vision {

// What to do with a NaN or infinite depth pixel (float depth images only; uint16 depth is always finite).
enum class NonFiniteDepth {
  kError,  // stop with an error naming the camera and the pixel
  kSkip,   // treat it as no measurement (ROS's 32FC1 convention marks missing depth with NaN)
};

struct CloudPipelineOptions {
  int64_t num_points = 512;  // N of the output cloud
  bool color = false;        // [N, 6] (x, y, z, r, g, b with rgb in 0..255, DP3's layout) or [N, 3]
  // The crop box in the world frame; DP3's wrappers keep min < xyz < max (kStrict).
  std::array<double, 3> crop_min{-std::numeric_limits<double>::infinity(),
                                 -std::numeric_limits<double>::infinity(),
                                 -std::numeric_limits<double>::infinity()};
  std::array<double, 3> crop_max{std::numeric_limits<double>::infinity(),
                                 std::numeric_limits<double>::infinity(),
                                 std::numeric_limits<double>::infinity()};
  BoxBounds crop_bounds = BoxBounds::kStrict;
  // Depth measurements outside [min_depth, max_depth] metres are dropped (a sensor's reliable range).
  double min_depth = 0, max_depth = std::numeric_limits<double>::infinity();
  NonFiniteDepth non_finite_depth = NonFiniteDepth::kError;
  // Edge of the voxel grid in metres; 0 keeps every cropped point for the sampler (DP3 in simulation).
  // A few millimetres takes a megapixel frame to tens of thousands of points, which FPS handles fast.
  double voxel_size = 0;
  // Farthest point sampling starts at the first point (DP3, pytorch3d's default) or, with a seed, at a
  // point drawn from it (the same seed and point count pick the same start).
  std::optional<uint64_t> fps_seed;
  // No point left after the crop: an error naming each camera's counts, or (false) a cloud of zeros, as
  // DP3's point_cloud_sampling gives in simulation.
  bool empty_cloud_is_error = true;
};

// Counts from the last run, per camera and overall, for diagnostics and logging.
struct CloudStats {
  std::vector<int64_t> measured;  // per camera: pixels with a finite depth in range
  std::vector<int64_t> kept;      // per camera: of those, inside the crop box
  int64_t sampled_from = 0;       // points (or voxels) farthest point sampling chose from
  int64_t padded = 0;             // zero rows appended because fewer than num_points were left
};

class CloudPipeline {
 public:
  // Rows per band: the unit of work and of determinism (results never depend on the thread count).
  static constexpr int kBandRows = 32;

  explicit CloudPipeline(CloudPipelineOptions options = {}) : opt_(std::move(options)) {
    FOREDIFF_CHECK(opt_.num_points >= 1, "CloudPipeline: num_points must be >= 1, got ", opt_.num_points);
    for (int a = 0; a < 3; ++a)
      FOREDIFF_CHECK(!std::isnan(opt_.crop_min[size_t(a)]) && !std::isnan(opt_.crop_max[size_t(a)]) &&
                         opt_.crop_min[size_t(a)] < opt_.crop_max[size_t(a)],
                     "CloudPipeline: crop box axis ", a, " has min ", opt_.crop_min[size_t(a)], " and max ",
                     opt_.crop_max[size_t(a)], "; it needs min < max");
    FOREDIFF_CHECK(opt_.min_depth >= 0 && opt_.max_depth > opt_.min_depth, "CloudPipeline: depth range [",
                   opt_.min_depth, ", ", opt_.max_depth, "] needs 0 <= min_depth < max_depth");
    FOREDIFF_CHECK(std::isfinite(opt_.voxel_size) && opt_.voxel_size >= 0, "CloudPipeline: voxel_size ",
                   opt_.voxel_size, " must be finite and >= 0 (0: no voxel grid)");
    settings_.crop_min = opt_.crop_min, settings_.crop_max = opt_.crop_max;
    settings_.bounds = opt_.crop_bounds;
    settings_.min_depth = opt_.min_depth, settings_.max_depth = opt_.max_depth;
    settings_.color = opt_.color;
    settings_.voxels_per_metre = opt_.voxel_size > 0 ? 1.0 / opt_.voxel_size : 0.0;
  }

  const CloudPipelineOptions& options() const { return opt_; }
  int64_t channels() const { return opt_.color ? 6 : 3; }
  const CloudStats& stats() const { return stats_; }

  // Fuses the cameras into one cloud, written to out[num_points * channels()] row by row.
  void run(const std::vector<CameraFrame>& cameras, float* out) {
    FOREDIFF_CHECK(!cameras.empty(), "CloudPipeline: no camera frames");
    plan_bands(cameras);
    const int64_t nb = int64_t(bands_.size());
    double pixels = 0;
    for (const auto& c : cameras) pixels += double(c.depth.width) * c.depth.height;
    parallel_for_chunks(
        nb, 1,
        [&](int64_t lo, int64_t hi) {
          for (int64_t b = lo; b < hi; ++b) {
            const Band& band = bands_[size_t(b)];
            backproject_band(cameras[size_t(band.camera)], band.v0, band.v1, settings_, results_[size_t(b)]);
          }
        },
        pixels * 40);
    gather(cameras);
    sample(out);
  }

  Tensor<float> run(const std::vector<CameraFrame>& cameras) {
    Tensor<float> cloud({opt_.num_points, channels()});
    run(cameras, cloud.data());
    return cloud;
  }

 private:
  struct Band {
    int camera, v0, v1;
  };

  void plan_bands(const std::vector<CameraFrame>& cameras) {
    bands_.clear();
    // Named once per camera count, so steady-state calls do not allocate.
    while (camera_names_.size() < cameras.size())
      camera_names_.push_back("CloudPipeline: camera " + std::to_string(camera_names_.size()));
    for (size_t c = 0; c < cameras.size(); ++c) {
      const std::string& what = camera_names_[c];
      cameras[c].check(what.c_str());
      FOREDIFF_CHECK(
          !opt_.color || cameras[c].has_color(), what,
          " has no colour image, and the pipeline's clouds carry colour (CloudPipelineOptions::color)");
      for (int v = 0; v < cameras[c].depth.height; v += kBandRows)
        bands_.push_back({int(c), v, std::min(cameras[c].depth.height, v + kBandRows)});
    }
    if (results_.size() < bands_.size()) results_.resize(bands_.size());
  }

  // Checks the bands, counts, and concatenates their points (or merges their voxels) in band order.
  void gather(const std::vector<CameraFrame>& cameras) {
    stats_.measured.assign(cameras.size(), 0);
    stats_.kept.assign(cameras.size(), 0);
    const int64_t ch = channels();
    points_.clear();
    merged_.reset(int(ch));
    for (size_t b = 0; b < bands_.size(); ++b) {
      const BandResult& r = results_[b];
      const int cam = bands_[b].camera;
      FOREDIFF_CHECK(r.non_finite == 0 || opt_.non_finite_depth == NonFiniteDepth::kSkip,
                     "CloudPipeline: camera ", cam, ": depth at row ", r.first_non_finite_row, ", column ",
                     r.first_non_finite_column,
                     " is not finite (NaN or infinite); mark missing depth with 0, or set "
                     "CloudPipelineOptions::non_finite_depth to kSkip");
      FOREDIFF_CHECK(!r.voxel_overflow, "CloudPipeline: camera ", cam,
                     ": a point inside the crop box lies more "
                     "than 2^20 voxels of ",
                     opt_.voxel_size,
                     " m from the origin; bound the crop box or "
                     "enlarge voxel_size");
      stats_.measured[size_t(cam)] += r.measured;
      stats_.kept[size_t(cam)] += r.kept;
      if (settings_.voxels_per_metre > 0)
        merged_.merge(r.voxels);
      else
        points_.insert(points_.end(), r.points.begin(), r.points.end());
    }
    if (settings_.voxels_per_metre > 0) {
      points_.resize(size_t(merged_.voxels() * ch));
      merged_.write_means(points_.data());
    }
    stats_.sampled_from = int64_t(points_.size()) / ch;
    if (stats_.sampled_from == 0 && opt_.empty_cloud_is_error) {
      std::string detail;
      for (size_t c = 0; c < cameras.size(); ++c)
        detail += (c ? "; camera " : "camera ") + std::to_string(c) + ": " +
                  std::to_string(stats_.measured[c]) + " of " +
                  std::to_string(int64_t(cameras[c].depth.width) * cameras[c].depth.height) +
                  " pixels with depth in range, " + std::to_string(stats_.kept[c]) + " inside the crop box";
      FOREDIFF_CHECK(false, "CloudPipeline: the cloud is empty (", detail,
                     "); check the depth scale, the camera pose and the crop box");
    }
  }

  void sample(float* out) {
    const int64_t ch = channels(), n = stats_.sampled_from, k = opt_.num_points;
    stats_.padded = std::max<int64_t>(0, k - n);
    if (n <= k) {
      std::copy(points_.begin(), points_.end(), out);
      std::fill(out + n * ch, out + k * ch, 0.0f);
      return;
    }
    int64_t start = 0;
    if (opt_.fps_seed) start = int64_t(Generator(*opt_.fps_seed).next_u64() % uint64_t(n));
    const std::vector<int64_t>& picks = sampler_.sample(points_.data(), ch, n, k, start);
    for (int64_t r = 0; r < k; ++r)
      std::copy(points_.data() + picks[size_t(r)] * ch, points_.data() + (picks[size_t(r)] + 1) * ch,
                out + r * ch);
  }

  CloudPipelineOptions opt_;
  BackprojectionSettings settings_;
  std::vector<Band> bands_;
  std::vector<std::string> camera_names_;
  std::vector<BandResult> results_;
  std::vector<float> points_;
  VoxelAccumulator merged_;
  FarthestPointSampler<float> sampler_;
  CloudStats stats_;
};

}  // namespace vision
}  // namespace forediff
