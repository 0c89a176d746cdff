// Non-owning views of one camera's depth and colour images and the frame that pairs them with the
// camera's calibration. The pixels stay where the driver put them (a librealsense frame, a ROS message
// buffer, a NumPy array); nothing is copied.
#pragma once

#include <cmath>
#include <cstdint>
#include <cstdlib>

#include "forediff/core/error.hpp"
#include "forediff/vision/camera.hpp"

namespace forediff {
namespace vision {

enum class DepthEncoding {
  kUint16,   // integer units of `metres_per_unit` (librealsense's Z16: 0.001 on most D400 cameras)
  kFloat32,  // metres (ROS's 32FC1)
};

// A depth image: image row v (row 0 at the top) starts at data + v * row_stride elements (row_stride
// is width for packed rows, negative for a buffer stored bottom-up; see flipped_rows). 0 (or any
// value <= 0) is "no measurement" in both encodings.
struct DepthImage {
  int width = 0, height = 0;
  DepthEncoding encoding = DepthEncoding::kFloat32;
  const void* data = nullptr;
  int64_t row_stride = 0;
  double metres_per_unit = 0.001;

  static DepthImage from_uint16(const uint16_t* pixels, int width, int height, double metres_per_unit = 0.001,
                                int64_t row_stride = 0) {
    return {width,          height, DepthEncoding::kUint16, pixels, row_stride > 0 ? row_stride : width,
            metres_per_unit};
  }
  static DepthImage from_float(const float* metres, int width, int height, int64_t row_stride = 0) {
    return {width, height, DepthEncoding::kFloat32, metres, row_stride > 0 ? row_stride : width, 1.0};
  }
  // The same pixels with the rows in the opposite order: a buffer stored bottom-up (OpenGL's readout,
  // DP3's recorded data/depth) read as the top-down image.
  DepthImage flipped_rows() const {
    DepthImage f = *this;
    const int64_t bytes = encoding == DepthEncoding::kUint16 ? 2 : 4;
    f.data = static_cast<const char*>(data) + (height - 1) * row_stride * bytes;
    f.row_stride = -row_stride;
    return f;
  }
};

// An 8-bit RGB image registered to the depth image (same size, pixel for pixel, as librealsense's
// align-to-depth gives); image row v starts at data + v * row_stride bytes (3 * width when packed).
struct ColorImage {
  int width = 0, height = 0;
  const uint8_t* data = nullptr;
  int64_t row_stride = 0;

  static ColorImage from_rgb(const uint8_t* rgb, int width, int height, int64_t row_stride = 0) {
    return {width, height, rgb, row_stride > 0 ? row_stride : int64_t(3) * width};
  }
  ColorImage flipped_rows() const {
    ColorImage f = *this;
    f.data = data + (height - 1) * row_stride;
    f.row_stride = -row_stride;
    return f;
  }
};

// One camera's images with its calibration; color.data == nullptr means no colour image.
struct CameraFrame {
  DepthImage depth;
  ColorImage color;
  PinholeIntrinsics intrinsics;
  RigidTransform camera_to_world;

  bool has_color() const { return color.data != nullptr; }

  // Names the first thing wrong; `what` says which camera this is.
  void check(const char* what) const {
    FOREDIFF_CHECK(depth.data != nullptr, what, ": no depth image");
    FOREDIFF_CHECK(depth.width > 0 && depth.height > 0, what, ": depth image size ", depth.width, "x",
                   depth.height, " must be positive");
    FOREDIFF_CHECK(std::abs(depth.row_stride) >= depth.width, what, ": depth row stride ", depth.row_stride,
                   " is shorter than a row of ", depth.width, " pixels");
    FOREDIFF_CHECK(depth.encoding == DepthEncoding::kFloat32 ||
                       (std::isfinite(depth.metres_per_unit) && depth.metres_per_unit > 0),
                   what, ": depth scale ", depth.metres_per_unit,
                   " metres per unit must be finite and positive");
    intrinsics.check(what);
    FOREDIFF_CHECK(intrinsics.width == depth.width && intrinsics.height == depth.height, what,
                   ": depth image is ", depth.width, "x", depth.height, " but the intrinsics are for ",
                   intrinsics.width, "x", intrinsics.height);
    if (has_color()) {
      FOREDIFF_CHECK(color.width == depth.width && color.height == depth.height, what, ": colour image is ",
                     color.width, "x", color.height, ", the depth image ", depth.width, "x", depth.height,
                     " (register colour to depth first)");
      FOREDIFF_CHECK(std::abs(color.row_stride) >= int64_t(3) * color.width, what, ": colour row stride ",
                     color.row_stride, " bytes is shorter than a row of ", color.width, " RGB pixels");
    }
    camera_to_world.check(what);
  }
};

}  // namespace vision
}  // namespace forediff
