// DP3's Adroit point clouds (D3/gym_util/mjpc_diffusion_wrapper.py, mujoco_point_cloud.py): camera top
// (door, hammer) or vil_camera (pen) at 84x84 with the model's own clip planes, the depth used as
// metres, and the cloud frame and crop of DP3's code. By default the pose is DP3's: camera 0's (fixed)
// whichever camera rendered, then DP3's task transform (door, hammer: Rx(-45 deg) and +1 m in z); with
// Fidelity::camera_pose_of_fixed_camera false, the rendering camera's own pose and world coordinates.
#pragma once

#include <mujoco/mujoco.h>

#include <array>
#include <cmath>
#include <memory>
#include <string>

#include "forediff/envs/adroit/hand.hpp"
#include "forediff/envs/mujoco/dp3_cloud_camera.hpp"

namespace forediff {
namespace adroit {

struct CloudOptions {
  int image_size = 84;
  // MuJoCo's shadow and reflection passes (the models ask for a 4096 shadow map): off gives the same
  // depth several times faster; the colour channels then lack shadows.
  bool shadows = false;
  bool reflections = false;
};

// The cloud frame and crop for a task.
struct CloudFrame {
  vision::RigidTransform pose;  // optical frame to the cloud's frame
  std::array<double, 3> crop_min, crop_max;
};

inline CloudFrame cloud_frame(const HandEnv& env, int camera_id) {
  const mjModel* m = env.scene().model();
  const mjData* d = env.scene().data();
  const bool door_or_hammer = env.spec().name == "door" || env.spec().name == "hammer";
  CloudFrame f;
  vision::RigidTransform gl;
  if (env.fidelity().camera_pose_of_fixed_camera) {
    // p = T (cam_mat0[0] q + body_pos[cam_bodyid[0]]) + offset, q the OpenGL camera frame's point.
    const double c = std::cos(M_PI / 4), s = std::sin(M_PI / 4);
    const double T[3][3] = {{1, 0, 0},
                            {0, door_or_hammer ? c : 1, door_or_hammer ? s : 0},
                            {0, door_or_hammer ? -s : 0, door_or_hammer ? c : 1}};
    const mjtNum* R0 = m->cam_mat0;
    const mjtNum* b0 = m->body_pos + 3 * m->cam_bodyid[0];
    for (int r = 0; r < 3; ++r) {
      for (int k = 0; k < 3; ++k)
        gl.rotation[size_t(3 * r + k)] = T[r][0] * R0[k] + T[r][1] * R0[3 + k] + T[r][2] * R0[6 + k];
      gl.translation[size_t(r)] =
          T[r][0] * b0[0] + T[r][1] * b0[1] + T[r][2] * b0[2] + (door_or_hammer && r == 2 ? 1 : 0);
    }
    const double zmin = env.spec().name == "door" ? -0.499 : env.spec().name == "hammer" ? -0.099 : -0.79;
    f.crop_min = {-10, -10, zmin};
  } else {
    for (int k = 0; k < 9; ++k) gl.rotation[size_t(k)] = d->cam_xmat[9 * camera_id + k];
    for (int k = 0; k < 3; ++k) gl.translation[size_t(k)] = d->cam_xpos[3 * camera_id + k];
    // DP3's crop in world terms: above the table top (door, hammer) or 1 cm above it (pen).
    f.crop_min = {-10, -10, door_or_hammer ? 0.001 : 0.01};
  }
  f.crop_max = {10, 10, 10};
  f.pose = vision::RigidTransform::from_opengl_camera(gl);
  return f;
}

// The task's DP3 camera and cloud; one per environment. Shrinks the model's offscreen buffer to the
// image (the models ask for 3024x1680 with 8 samples, hundreds of MB per environment); the image's
// pixels do not depend on it.
inline std::unique_ptr<mujoco::Dp3CloudCamera> make_cloud_camera(HandEnv& env, const CloudOptions& opt = {}) {
  mjModel* m = env.scene().model();
  const int cam = env.scene().camera(env.spec().camera);
  m->vis.global.offwidth = opt.image_size;
  m->vis.global.offheight = opt.image_size;
  const CloudFrame f = cloud_frame(env, cam);
  return std::make_unique<mujoco::Dp3CloudCamera>(
      m, cam, mujoco::OffscreenOptions{opt.image_size, opt.shadows, opt.reflections}, f.pose, f.crop_min,
      f.crop_max);
}

}  // namespace adroit
}  // namespace forediff
