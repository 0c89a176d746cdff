// DP3's point clouds from one camera of a MuJoCo scene (DP3's mujoco_point_cloud.py and wrappers): the
// offscreen render, Open3D's back-projection with the depth as metres, a fixed camera-to-cloud-frame
// pose (each benchmark's, DP3's quirks included), the strict crop box, and farthest point sampling from
// the first point to N points with zero rows padding a shorter cloud, through forediff's camera pipeline
// (vision/).
#pragma once

#include <mujoco/mujoco.h>

#include <array>
#include <cstdint>
#include <memory>
#include <utility>

#include "forediff/core/tensor.hpp"
#include "forediff/data/point_cloud.hpp"
#include "forediff/envs/mujoco/offscreen_camera.hpp"
#include "forediff/vision/cloud_pipeline.hpp"

namespace forediff {
namespace mujoco {

class Dp3CloudCamera {
 public:
  // pose: the optical frame (x right, y down, z forward) to the cloud's frame; crop bounds exclusive.
  Dp3CloudCamera(const mjModel* m, int camera_id, OffscreenOptions render, const vision::RigidTransform& pose,
                 const std::array<double, 3>& crop_min, const std::array<double, 3>& crop_max)
      : camera_(m, camera_id, render), pose_(pose), crop_min_(crop_min), crop_max_(crop_max) {
    pose_.check("Dp3CloudCamera");
  }

  int camera_id() const { return camera_.camera_id(); }
  Frame render(mjData* d) { return camera_.render(d); }
  vision::PinholeIntrinsics intrinsics() const { return camera_.intrinsics(); }
  const vision::RigidTransform& pose() const { return pose_; }
  const std::array<double, 3>& crop_min() const { return crop_min_; }
  const std::array<double, 3>& crop_max() const { return crop_max_; }

  // A rendered frame as the pipeline's camera frame (views into f's pixels).
  vision::CameraFrame camera_frame(const Frame& f) const {
    vision::CameraFrame c;
    c.depth = vision::DepthImage::from_float(f.depth.data(), f.width, f.height);
    c.color = vision::ColorImage::from_rgb(f.rgb.data(), f.width, f.height);
    c.intrinsics = intrinsics();
    c.camera_to_world = pose_;
    return c;
  }
  // DP3's cloud settings for the pipeline: the strict crop box, colour, no voxel grid, FPS from the
  // first point, an empty crop giving zeros as DP3's point_cloud_sampling does.
  vision::CloudPipelineOptions pipeline_options(int64_t num_points) const {
    vision::CloudPipelineOptions o;
    o.num_points = num_points;
    o.color = true;
    o.crop_min = crop_min_, o.crop_max = crop_max_;
    o.crop_bounds = BoxBounds::kStrict;
    o.empty_cloud_is_error = false;
    return o;
  }

  // DP3's cloud before sampling: [M, 6] float (xyz in the cloud's frame, rgb 0..255), the crop applied.
  Tensor<float> cropped_cloud(const Frame& f) const {
    vision::CloudPipeline all(pipeline_options(int64_t(f.width) * f.height));
    const Tensor<float> padded = all.run({camera_frame(f)});
    return padded.narrow(0, 0, all.stats().sampled_from).contiguous();
  }

  // The full pipeline: render, back-project, crop, FPS to num_points (zero rows pad a short cloud).
  Tensor<float> point_cloud(mjData* d, int64_t num_points, Frame* frame_out = nullptr) {
    Frame f = render(d);
    if (!pipeline_ || pipeline_->options().num_points != num_points)
      pipeline_ = std::make_unique<vision::CloudPipeline>(pipeline_options(num_points));
    Tensor<float> c = pipeline_->run({camera_frame(f)});
    if (frame_out) *frame_out = std::move(f);
    return c;
  }
  // Counts of the last point_cloud call (points inside the crop, zero rows padded).
  const vision::CloudStats& last_stats() const { return pipeline_->stats(); }

 private:
  OffscreenCamera camera_;
  vision::RigidTransform pose_;
  std::array<double, 3> crop_min_, crop_max_;
  std::unique_ptr<vision::CloudPipeline> pipeline_;
};

}  // namespace mujoco
}  // namespace forediff
