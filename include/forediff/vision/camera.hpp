// A calibrated depth camera: pinhole intrinsics and its pose in the world (the robot's base or table
// frame, the frame the policy's crop box and training clouds are in).
//
// Conventions: pixel (u, v) is (column, row), row 0 at the top, and a pixel's value is the depth at
// (u, v) itself (no half-pixel shift). The camera frame is the optical frame of OpenCV, librealsense
// and ROS's *_optical_frame: x right, y down, z forward along the viewing axis. An OpenGL / MuJoCo
// camera (x right, y up, looking down -z) converts with from_opengl_camera.
#pragma once

#include <array>
#include <cmath>

#include "forediff/core/error.hpp"

namespace forediff {
namespace vision {

struct PinholeIntrinsics {
  int width = 0, height = 0;  // the image the intrinsics belong to
  double fx = 0, fy = 0;      // focal lengths in pixels
  double cx = 0, cy = 0;      // principal point in pixels

  // A square-pixel camera with vertical field of view fovy_deg and the principal point at the image
  // centre (width / 2, height / 2), as Open3D builds intrinsics from a field of view.
  static PinholeIntrinsics from_fovy(int width, int height, double fovy_deg) {
    FOREDIFF_CHECK(fovy_deg > 0 && fovy_deg < 180, "PinholeIntrinsics::from_fovy: field of view ", fovy_deg,
                   " degrees must be in (0, 180)");
    const double f = height / (2.0 * std::tan(fovy_deg * M_PI / 360.0));
    return {width, height, f, f, width / 2.0, height / 2.0};
  }

  // Names the first thing wrong; `what` says whose intrinsics these are.
  void check(const char* what) const {
    FOREDIFF_CHECK(width > 0 && height > 0, what, ": intrinsics image size ", width, "x", height,
                   " must be positive");
    FOREDIFF_CHECK(std::isfinite(fx) && std::isfinite(fy) && fx > 0 && fy > 0, what, ": focal lengths fx ",
                   fx, ", fy ", fy, " must be finite and positive");
    FOREDIFF_CHECK(std::isfinite(cx) && std::isfinite(cy), what, ": principal point (", cx, ", ", cy,
                   ") must be finite");
  }
};

// p_world = rotation * p_camera + translation; rotation row-major.
struct RigidTransform {
  std::array<double, 9> rotation{1, 0, 0, 0, 1, 0, 0, 0, 1};
  std::array<double, 3> translation{0, 0, 0};

  static RigidTransform identity() { return {}; }
  // From a row-major 4x4 homogeneous matrix (its last row must be 0 0 0 1).
  static RigidTransform from_matrix(const std::array<double, 16>& m) {
    FOREDIFF_CHECK(m[12] == 0 && m[13] == 0 && m[14] == 0 && m[15] == 1,
                   "RigidTransform::from_matrix: the last row must be 0 0 0 1, got ", m[12], " ", m[13], " ",
                   m[14], " ", m[15]);
    RigidTransform t;
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) t.rotation[size_t(3 * r + c)] = m[size_t(4 * r + c)];
      t.translation[size_t(r)] = m[size_t(4 * r + 3)];
    }
    return t;
  }
  // The pose of an OpenGL-convention camera (y up, looking down -z) as an optical-frame pose: the same
  // camera with its y and z axes negated.
  static RigidTransform from_opengl_camera(const RigidTransform& opengl_camera_to_world) {
    RigidTransform t = opengl_camera_to_world;
    for (int r = 0; r < 3; ++r) {
      t.rotation[size_t(3 * r + 1)] = -t.rotation[size_t(3 * r + 1)];
      t.rotation[size_t(3 * r + 2)] = -t.rotation[size_t(3 * r + 2)];
    }
    return t;
  }

  // Checks the entries are finite and the rotation orthonormal with determinant +1 (to 1e-6).
  void check(const char* what) const {
    for (double v : rotation)
      FOREDIFF_CHECK(std::isfinite(v), what, ": camera pose has a non-finite rotation entry");
    for (double v : translation)
      FOREDIFF_CHECK(std::isfinite(v), what, ": camera pose has a non-finite translation entry");
    const auto& R = rotation;
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) {
        const double dot = R[size_t(a)] * R[size_t(b)] + R[size_t(3 + a)] * R[size_t(3 + b)] +
                           R[size_t(6 + a)] * R[size_t(6 + b)];
        FOREDIFF_CHECK(std::abs(dot - (a == b ? 1.0 : 0.0)) < 1e-6, what,
                       ": camera pose rotation is not orthonormal (columns ", a, " and ", b,
                       " have dot product ", dot, ")");
      }
    const double det = R[0] * (R[4] * R[8] - R[5] * R[7]) - R[1] * (R[3] * R[8] - R[5] * R[6]) +
                       R[2] * (R[3] * R[7] - R[4] * R[6]);
    FOREDIFF_CHECK(det > 0, what, ": camera pose rotation has determinant ", det,
                   " (a reflection; an OpenGL-convention pose needs RigidTransform::from_opengl_camera)");
  }
};

}  // namespace vision
}  // namespace forediff
