// Back-projection of a band of depth rows into world-frame points, cropped to a box: the per-pixel part
// of the cloud pipeline. Each row is first transformed whole (a loop the compiler vectorises), then
// compacted; the points of a band keep raster order. A band's result depends only on its own pixels, so
// bands can run on any thread in any order.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <limits>
#include <type_traits>
#include <vector>

#include "forediff/data/point_cloud.hpp"
#include "forediff/vision/images.hpp"
#include "forediff/vision/voxel_grid.hpp"

namespace forediff {
namespace vision {

struct BackprojectionSettings {
  std::array<double, 3> crop_min{}, crop_max{};
  BoxBounds bounds = BoxBounds::kStrict;
  double min_depth = 0, max_depth = 0;  // metres; measurements outside [min_depth, max_depth] are dropped
  bool color = false;                   // keep r, g, b (0..255) after x, y, z
  double voxels_per_metre = 0;          // > 0: accumulate voxel means instead of keeping points
};

// What one band produced, with its scratch rows (kept between frames so a reused band allocates nothing).
struct BandResult {
  std::vector<float> points;  // kept points, channels each (when not voxelising)
  VoxelAccumulator voxels;    // voxel sums (when voxelising)
  int64_t measured = 0;       // pixels with a finite depth in range
  int64_t kept = 0;           // of those, inside the crop box
  int64_t non_finite = 0;     // NaN or infinite depth pixels
  int first_non_finite_row = -1, first_non_finite_column = -1;
  bool voxel_overflow = false;  // a kept point lay beyond the voxel key's range
  std::vector<double> ray_x, wx, wy, wz;
  std::vector<int64_t> keep;  // as wide as a double: byte flags stop the row loop vectorising
  std::vector<uint64_t> keys;
};

namespace detail {
template <class Pixel>
inline double depth_metres(Pixel p, double metres_per_unit) {
  if constexpr (std::is_same_v<Pixel, uint16_t>) {
    return double(p) * metres_per_unit;
  } else {
    return double(p);
  }
}

// The voxel key of every pixel of a row (used only where keep is set); returns how many kept points lie
// outside the key's range. GCC vectorises std::floor only without trapping-math, which this loop does
// not need (it never reads the floating-point exception flags).
#if defined(__GNUC__) && !defined(__clang__)
__attribute__((optimize("no-trapping-math")))
#endif
inline int64_t voxel_keys_row(const double* wx, const double* wy, const double* wz, const int64_t* keep,
                              uint64_t* keys, int w, double voxels_per_metre) {
  const double lim = double(kVoxelCoordinateLimit);
  // Clamped into the key's range first (NaN to its low end), so every conversion is defined.
  auto cell = [lim](double c) {
    const double lo = c >= -lim ? c : -lim;
    return int64_t(lo < lim ? lo : lim - 1);
  };
  int64_t overflow = 0;
  for (int u = 0; u < w; ++u) {
    const double cx = std::floor(wx[u] * voxels_per_metre), cy = std::floor(wy[u] * voxels_per_metre),
                 cz = std::floor(wz[u] * voxels_per_metre);
    const bool fits = (cx >= -lim) & (cx < lim) & (cy >= -lim) & (cy < lim) & (cz >= -lim) & (cz < lim);
    overflow += keep[u] & int64_t(!fits);
    keys[u] = pack_voxel_key(cell(cx), cell(cy), cell(cz));
  }
  return overflow;
}

// Transforms row v of the frame into world coordinates and marks the pixels kept. r.ray_x holds
// (u - cx) / fx per column. Written without branches (bitwise & on the tests) so it vectorises.
template <class Pixel>
void transform_row(const CameraFrame& f, const Pixel* row, int v, const BackprojectionSettings& s,
                   BandResult& r) {
  const int w = f.depth.width;
  const auto& R = f.camera_to_world.rotation;
  const auto& t = f.camera_to_world.translation;
  const double scale = f.depth.metres_per_unit, ray_y = (double(v) - f.intrinsics.cy) / f.intrinsics.fy;
  // The row's rays in the world frame: R (ray_x, ray_y, 1) = ray_x R[:, 0] + (ray_y R[:, 1] + R[:, 2]).
  const double bx = ray_y * R[1] + R[2], by = ray_y * R[4] + R[5], bz = ray_y * R[7] + R[8];
  // Locals, not the arrays: the stores below could otherwise alias them and stop the vectoriser.
  const double r0 = R[0], r3 = R[3], r6 = R[6], tx = t[0], ty = t[1], tz = t[2];
  // Inclusive bounds as strict ones: v >= a exactly when v > the double just below a.
  const bool strict = s.bounds == BoxBounds::kStrict;
  auto lower = [&](int a) { return strict ? s.crop_min[a] : std::nextafter(s.crop_min[a], -HUGE_VAL); };
  auto upper = [&](int a) { return strict ? s.crop_max[a] : std::nextafter(s.crop_max[a], HUGE_VAL); };
  const double x0 = lower(0), x1 = upper(0), y0 = lower(1), y1 = upper(1), z0 = lower(2), z1 = upper(2);
  const double dmin = s.min_depth, dmax = s.max_depth;
  const double* ray_x = r.ray_x.data();
  double* wx = r.wx.data();
  double* wy = r.wy.data();
  double* wz = r.wz.data();
  int64_t* keep = r.keep.data();
  uint64_t* keys = r.keys.data();
  const double inv = s.voxels_per_metre;
  int64_t measured = 0, kept = 0, non_finite = 0, overflow = 0;
  for (int u = 0; u < w; ++u) {
    const double z = depth_metres(row[u], scale);
    const bool finite = std::abs(z) <= std::numeric_limits<double>::max();
    const bool valid = finite & (z > 0) & (z >= dmin) & (z <= dmax);
    const double px = z * (ray_x[u] * r0 + bx) + tx;
    const double py = z * (ray_x[u] * r3 + by) + ty;
    const double pz = z * (ray_x[u] * r6 + bz) + tz;
    const bool inside = (px > x0) & (px < x1) & (py > y0) & (py < y1) & (pz > z0) & (pz < z1);
    wx[u] = px, wy[u] = py, wz[u] = pz;
    keep[u] = int64_t(valid & inside);
    measured += valid;
    kept += valid & inside;
    non_finite += !finite;
  }
  if (inv > 0) overflow = voxel_keys_row(wx, wy, wz, keep, keys, w, inv);
  r.measured += measured, r.kept += kept;
  r.voxel_overflow = r.voxel_overflow || overflow > 0;
  if (non_finite > 0 && r.non_finite == 0) {
    r.first_non_finite_row = v;
    for (int u = 0; u < w; ++u)
      if (!(std::abs(depth_metres(row[u], scale)) <= std::numeric_limits<double>::max())) {
        r.first_non_finite_column = u;
        break;
      }
  }
  r.non_finite += non_finite;
}
}  // namespace detail

namespace detail {
// Adds the row's kept points to the band's voxels. A run of pixels in one voxel (the common case: a
// voxel spans several pixels) is summed here and added to the table once.
inline void accumulate_row(BandResult& r, const uint8_t* rgb, int w, bool color) {
  double run[6] = {0, 0, 0, 0, 0, 0};
  int64_t run_count = 0;
  uint64_t run_key = 0;
  for (int u = 0; u < w; ++u) {
    if (!r.keep[size_t(u)]) continue;
    const uint64_t key = r.keys[size_t(u)];
    if (run_count > 0 && key != run_key) {
      r.voxels.add(run_key, run, run_count);
      std::fill(run, run + 6, 0.0);
      run_count = 0;
    }
    run_key = key;
    run[0] += r.wx[size_t(u)], run[1] += r.wy[size_t(u)], run[2] += r.wz[size_t(u)];
    if (color)
      for (int c = 0; c < 3; ++c) run[3 + c] += rgb[3 * u + c];
    ++run_count;
  }
  if (run_count > 0) r.voxels.add(run_key, run, run_count);
}
}  // namespace detail

// Back-projects rows [v0, v1) of the frame into r (cleared first).
inline void backproject_band(const CameraFrame& f, int v0, int v1, const BackprojectionSettings& s,
                             BandResult& r) {
  const int w = f.depth.width, channels = s.color ? 6 : 3;
  r.points.clear();
  r.voxels.reset(channels);
  r.measured = r.kept = r.non_finite = 0;
  r.first_non_finite_row = r.first_non_finite_column = -1;
  r.voxel_overflow = false;
  r.wx.resize(size_t(w)), r.wy.resize(size_t(w)), r.wz.resize(size_t(w)), r.keep.resize(size_t(w));
  r.ray_x.resize(size_t(w)), r.keys.resize(size_t(w));
  for (int u = 0; u < w; ++u) r.ray_x[size_t(u)] = (double(u) - f.intrinsics.cx) / f.intrinsics.fx;
  const bool voxelise = s.voxels_per_metre > 0;
  for (int v = v0; v < v1; ++v) {
    if (f.depth.encoding == DepthEncoding::kUint16)
      detail::transform_row(f, static_cast<const uint16_t*>(f.depth.data) + int64_t(v) * f.depth.row_stride,
                            v, s, r);
    else
      detail::transform_row(f, static_cast<const float*>(f.depth.data) + int64_t(v) * f.depth.row_stride, v,
                            s, r);
    const uint8_t* rgb = f.has_color() ? f.color.data + int64_t(v) * f.color.row_stride : nullptr;
    if (voxelise) {
      detail::accumulate_row(r, rgb, w, s.color);
      continue;
    }
    for (int u = 0; u < w; ++u) {
      if (!r.keep[size_t(u)]) continue;
      const float p[6] = {float(r.wx[size_t(u)]),
                          float(r.wy[size_t(u)]),
                          float(r.wz[size_t(u)]),
                          rgb ? float(rgb[3 * u]) : 0.0f,
                          rgb ? float(rgb[3 * u + 1]) : 0.0f,
                          rgb ? float(rgb[3 * u + 2]) : 0.0f};
      r.points.insert(r.points.end(), p, p + channels);
    }
  }
}

}  // namespace vision
}  // namespace forediff
