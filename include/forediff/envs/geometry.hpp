// Geometry of the built-in task suite: 3-vectors, the two solid kinds (axis-aligned boxes and upright
// cylinders), their contact test in the table plane, segment intersection for visibility, and uniform
// surface sampling. Units are metres; z points up; the table top is the plane z = 0.
#pragma once

#include <algorithm>
#include <cmath>

#include "forediff/core/rng.hpp"

namespace forediff::envs {

struct Vec3 {
  double x = 0, y = 0, z = 0;
  Vec3() = default;
  Vec3(double x_, double y_, double z_) : x(x_), y(y_), z(z_) {}
  Vec3 operator+(const Vec3& o) const { return {x + o.x, y + o.y, z + o.z}; }
  Vec3 operator-(const Vec3& o) const { return {x - o.x, y - o.y, z - o.z}; }
  Vec3 operator*(double s) const { return {x * s, y * s, z * s}; }
  Vec3& operator+=(const Vec3& o) {
    x += o.x;
    y += o.y;
    z += o.z;
    return *this;
  }
  double dot(const Vec3& o) const { return x * o.x + y * o.y + z * o.z; }
  double norm() const { return std::sqrt(dot(*this)); }
  double norm_xy() const { return std::hypot(x, y); }
  double max_abs() const { return std::max({std::abs(x), std::abs(y), std::abs(z)}); }
};

// A box is axis-aligned with half extents `half`; a cylinder stands upright with radius half.x
// (half.y is kept equal to it) and half height half.z. Neither rotates.
enum class SolidKind { kBox, kCylinder };

struct Solid {
  SolidKind kind = SolidKind::kBox;
  Vec3 center;
  Vec3 half;

  static Solid box(Vec3 c, Vec3 h) { return Solid{SolidKind::kBox, c, h}; }
  static Solid cylinder(Vec3 c, double radius, double half_height) {
    return Solid{SolidKind::kCylinder, c, Vec3(radius, radius, half_height)};
  }
  double zmin() const { return center.z - half.z; }
  double zmax() const { return center.z + half.z; }
  // Half width along the table axes (for a cylinder, its radius).
  double half_x() const { return half.x; }
  double half_y() const { return half.y; }
};

// Contact of solid b against solid a. `normal` is the unit xy direction that separates b from a
// (pointing from a toward b); `depth_xy` how far b must move along it; `depth_z` the overlap of the
// height intervals. hit is false unless both overlaps exceed kContactEps.
struct Contact {
  bool hit = false;
  double nx = 0, ny = 0, depth_xy = 0, depth_z = 0;
};

inline constexpr double kContactEps = 1e-7;

namespace detail {

// b is a circle of radius r centred at (cx, cy); a an axis-aligned rectangle.
inline Contact circle_vs_rect(const Solid& rect, double cx, double cy, double r) {
  Contact c;
  const double lx = rect.center.x - rect.half.x, hx = rect.center.x + rect.half.x;
  const double ly = rect.center.y - rect.half.y, hy = rect.center.y + rect.half.y;
  const double qx = std::clamp(cx, lx, hx), qy = std::clamp(cy, ly, hy);
  const double dx = cx - qx, dy = cy - qy, d = std::hypot(dx, dy);
  if (d > 0) {
    if (d >= r - kContactEps) return c;
    c.hit = true;
    c.nx = dx / d;
    c.ny = dy / d;
    c.depth_xy = r - d;
    return c;
  }
  // Centre inside the rectangle: leave through the nearest side.
  const double to_lx = cx - lx, to_hx = hx - cx, to_ly = cy - ly, to_hy = hy - cy;
  const double m = std::min({to_lx, to_hx, to_ly, to_hy});
  c.hit = true;
  c.depth_xy = m + r;
  if (m == to_hx)
    c.nx = 1;
  else if (m == to_lx)
    c.nx = -1;
  else if (m == to_hy)
    c.ny = 1;
  else
    c.ny = -1;
  return c;
}

}  // namespace detail

inline Contact contact(const Solid& a, const Solid& b) {
  Contact c;
  const double dz = std::min(a.zmax(), b.zmax()) - std::max(a.zmin(), b.zmin());
  if (dz <= kContactEps) return c;
  const double dx = b.center.x - a.center.x, dy = b.center.y - a.center.y;
  if (a.kind == SolidKind::kBox && b.kind == SolidKind::kBox) {
    const double ox = a.half.x + b.half.x - std::abs(dx), oy = a.half.y + b.half.y - std::abs(dy);
    if (ox <= kContactEps || oy <= kContactEps) return c;
    c.hit = true;
    if (ox < oy) {
      c.nx = dx >= 0 ? 1 : -1;
      c.depth_xy = ox;
    } else {
      c.ny = dy >= 0 ? 1 : -1;
      c.depth_xy = oy;
    }
  } else if (a.kind == SolidKind::kBox) {
    c = detail::circle_vs_rect(a, b.center.x, b.center.y, b.half.x);
  } else if (b.kind == SolidKind::kBox) {
    c = detail::circle_vs_rect(b, a.center.x, a.center.y, a.half.x);
    c.nx = -c.nx;
    c.ny = -c.ny;
  } else {
    const double d = std::hypot(dx, dy), depth = a.half.x + b.half.x - d;
    if (depth <= kContactEps) return c;
    c.hit = true;
    c.nx = d > 0 ? dx / d : 1;
    c.ny = d > 0 ? dy / d : 0;
    c.depth_xy = depth;
  }
  c.depth_z = dz;
  return c;
}

inline bool overlaps(const Solid& a, const Solid& b) { return contact(a, b).hit; }

// Whether the footprints of a and b overlap in the table plane (used for resting on a support).
inline bool footprints_overlap(const Solid& a, const Solid& b) {
  Solid ta = a, tb = b;
  ta.center.z = tb.center.z = 0;
  ta.half.z = tb.half.z = 1;
  return overlaps(ta, tb);
}

// Whether the open segment p0 -> p1 (parameters in (t_lo, 1)) passes through the solid's interior.
inline bool segment_hits(const Solid& s, const Vec3& p0, const Vec3& p1, double t_lo = 1e-9) {
  const Vec3 d = p1 - p0;
  double t0 = t_lo, t1 = 1.0;
  auto slab = [&](double p, double dd, double lo, double hi) {
    if (std::abs(dd) < 1e-15) return p > lo && p < hi;
    double a = (lo - p) / dd, b = (hi - p) / dd;
    if (a > b) std::swap(a, b);
    t0 = std::max(t0, a);
    t1 = std::min(t1, b);
    return t0 < t1;
  };
  if (!slab(p0.z, d.z, s.zmin(), s.zmax())) return false;
  if (s.kind == SolidKind::kBox) {
    return slab(p0.x, d.x, s.center.x - s.half.x, s.center.x + s.half.x) &&
           slab(p0.y, d.y, s.center.y - s.half.y, s.center.y + s.half.y);
  }
  const double ox = p0.x - s.center.x, oy = p0.y - s.center.y, r = s.half.x;
  const double a = d.x * d.x + d.y * d.y, b = 2 * (ox * d.x + oy * d.y), c = ox * ox + oy * oy - r * r;
  if (a < 1e-18) return c < 0;
  const double disc = b * b - 4 * a * c;
  if (disc <= 0) return false;
  const double sq = std::sqrt(disc);
  t0 = std::max(t0, (-b - sq) / (2 * a));
  t1 = std::min(t1, (-b + sq) / (2 * a));
  return t0 < t1;
}

// Total surface area, and a point drawn uniformly on the surface with its outward normal.
inline double surface_area(const Solid& s) {
  if (s.kind == SolidKind::kBox) return 8 * (s.half.x * s.half.y + s.half.x * s.half.z + s.half.y * s.half.z);
  const double r = s.half.x;
  return 2 * M_PI * r * r + 2 * M_PI * r * 2 * s.half.z;
}

inline void sample_surface(const Solid& s, Generator& gen, Vec3& point, Vec3& normal) {
  const double u = gen.uniform_double(), v = gen.uniform_double() * 2 - 1, w = gen.uniform_double() * 2 - 1;
  const Vec3& h = s.half;
  if (s.kind == SolidKind::kBox) {
    const double axy = h.x * h.y, axz = h.x * h.z, ayz = h.y * h.z, total = axy + axz + ayz;
    const double side = gen.uniform_double() < 0.5 ? -1.0 : 1.0;
    const double pick = u * total;
    if (pick < axy) {
      point = s.center + Vec3(v * h.x, w * h.y, side * h.z);
      normal = Vec3(0, 0, side);
    } else if (pick < axy + axz) {
      point = s.center + Vec3(v * h.x, side * h.y, w * h.z);
      normal = Vec3(0, side, 0);
    } else {
      point = s.center + Vec3(side * h.x, v * h.y, w * h.z);
      normal = Vec3(side, 0, 0);
    }
    return;
  }
  const double r = h.x, cap = M_PI * r * r, wall = 2 * M_PI * r * 2 * h.z;
  const double angle = 2 * M_PI * gen.uniform_double();
  if (u * (2 * cap + wall) < 2 * cap) {
    const double side = u * (2 * cap + wall) < cap ? 1.0 : -1.0;
    const double rr = r * std::sqrt(gen.uniform_double());
    point = s.center + Vec3(rr * std::cos(angle), rr * std::sin(angle), side * h.z);
    normal = Vec3(0, 0, side);
  } else {
    point = s.center + Vec3(r * std::cos(angle), r * std::sin(angle), w * h.z);
    normal = Vec3(std::cos(angle), std::sin(angle), 0);
  }
}

}  // namespace forediff::envs
