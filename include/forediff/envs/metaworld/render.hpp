// Offscreen rendering of a MetaWorld scene with MuJoCo 2.2.2 on EGL (no display; Mesa's llvmpipe on a
// CPU box, the GPU driver where one exists) and DP3's point clouds from it: camera corner2 moved to
// DP3's position, 128x128 depth, and the cloud through forediff's camera pipeline (vision/) with
// Open3D's intrinsics, DP3's frame convention, crop and farthest point sampling. One Renderer per environment; it may be used from any thread, one at a time.
#pragma once

#include <mujoco/mujoco.h>

#include <cmath>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "forediff/core/error.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/data/point_cloud.hpp"
#include "forediff/envs/mujoco/dp3_cloud_camera.hpp"
#include "forediff/vision/cloud_pipeline.hpp"

namespace forediff {
namespace metaworld {

// DP3's cloud settings (metaworld_wrapper.py, mujoco_point_cloud.py).
struct CloudOptions {
  int image_size = 128;
  double camera_pos[3] = {0.6, 0.295, 0.8};  // corner2's cam_pos as DP3 overrides it
  std::array<double, 3> crop_min{-0.5, -1.5, -0.795};
  std::array<double, 3> crop_max{1.0, -0.4, 100.0};
  // The clip planes DP3's wrapper sets (vis.map.znear / zfar, fractions of the model's extent); they
  // also fix the depth decode's near and far. With the scene files' own values (0.01 and MuJoCo's
  // default far, 50) the skybox's pixels decode to tens of metres.
  double znear = 0.1, zfar = 1.5;
  // MuJoCo's shadow and reflection passes: off gives the same depth several times faster.
  bool shadows = false;
  bool reflections = false;
};

using Frame = mujoco::Frame;

class Renderer {
 public:
  // Edits corner2's model->cam_pos and the model's clip planes (DP3 does the same); the model must
  // outlive the renderer.
  Renderer(mjModel* m, CloudOptions opt = {}) : m_(m), opt_(opt) {
    FOREDIFF_CHECK(opt_.znear > 0 && opt_.zfar > opt_.znear, "metaworld Renderer: clip planes znear ", opt_.znear,
                   " and zfar ", opt_.zfar, " must satisfy 0 < znear < zfar");
    const int cam_id = mj_name2id(m_, mjOBJ_CAMERA, "corner2");
    FOREDIFF_CHECK(cam_id >= 0, "metaworld Renderer: the scene has no camera 'corner2'");
    for (int k = 0; k < 3; ++k) m_->cam_pos[3 * cam_id + k] = opt_.camera_pos[k];
    m_->vis.map.znear = static_cast<float>(opt_.znear);
    m_->vis.map.zfar = static_cast<float>(opt_.zfar);
    camera_ = std::make_unique<mujoco::Dp3CloudCamera>(
        m_, cam_id, mujoco::OffscreenOptions{opt_.image_size, opt_.shadows, opt_.reflections}, camera_pose(),
        opt_.crop_min, opt_.crop_max);
  }
  Renderer(const Renderer&) = delete;
  Renderer& operator=(const Renderer&) = delete;

  const CloudOptions& options() const { return opt_; }
  int camera_id() const { return camera_->camera_id(); }

  // Renders corner2 from the current mjData (as it is: site_xpos edits included).
  Frame render(mjData* d) { return camera_->render(d); }

  // The camera as forediff's cloud pipeline sees it: Open3D's intrinsics for an s x s image with
  // corner2's fovy, and as its pose camera 0's (topview, identity) as DP3's code uses it: the OpenGL
  // camera frame (x, -y, -z) followed by DP3's fixed rotation T = Rx(61.4 deg) Ry(-7 deg).
  vision::PinholeIntrinsics intrinsics() const { return camera_->intrinsics(); }
  static vision::RigidTransform camera_pose() {
    const double ax = 61.4 * M_PI / 180.0, ay = -7.0 * M_PI / 180.0;
    const double c = std::cos(ax), sn = std::sin(ax), cyy = std::cos(ay), sy = std::sin(ay);
    const double rx[3][3] = {{1, 0, 0}, {0, c, sn}, {0, -sn, c}};
    const double ry[3][3] = {{cyy, 0, sy}, {0, 1, 0}, {-sy, 0, cyy}};
    vision::RigidTransform gl;
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 3; ++k)
        gl.rotation[size_t(3 * r + k)] = rx[r][0] * ry[0][k] + rx[r][1] * ry[1][k] + rx[r][2] * ry[2][k];
    return vision::RigidTransform::from_opengl_camera(gl);
  }
  // A rendered frame as the pipeline's camera frame (views into f's pixels).
  vision::CameraFrame camera_frame(const Frame& f) const { return camera_->camera_frame(f); }
  // DP3's cloud settings for the pipeline (mujoco::Dp3CloudCamera).
  vision::CloudPipelineOptions pipeline_options(int64_t num_points) const {
    return camera_->pipeline_options(num_points);
  }
  // DP3's cloud before sampling: [M, 6] float (xyz in DP3's frame, rgb 0..255), the strict crop applied.
  Tensor<float> cropped_cloud(const Frame& f) const { return camera_->cropped_cloud(f); }
  // The full pipeline: render, back-project, crop, FPS to num_points (zero rows pad a short cloud).
  Tensor<float> point_cloud(mjData* d, int64_t num_points, Frame* frame_out = nullptr) {
    return camera_->point_cloud(d, num_points, frame_out);
  }

 private:
  mjModel* m_;
  CloudOptions opt_;
  std::unique_ptr<mujoco::Dp3CloudCamera> camera_;
};

}  // namespace metaworld
}  // namespace forediff
