// The simulated tabletop of the built-in tasks: a two-finger gripper under position control, movable
// boxes and cylinders with quasi-static contact (pushing, grasping, carrying, dropping under gravity),
// static walls and shelves, goal markers, and point clouds of the surfaces a fixed camera sees.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <vector>

#include "forediff/core/rng.hpp"
#include "forediff/core/tensor.hpp"
#include "forediff/data/point_cloud.hpp"
#include "forediff/envs/geometry.hpp"

namespace forediff::envs {

using Rgb = std::array<uint8_t, 3>;

// Rendered only (goal markers); never collides.
struct Marker {
  Solid solid;
  Rgb rgb{40, 200, 60};
};

// Walls, shelves, frames: collide with the gripper and the objects, support dropped objects.
struct StaticBody {
  Solid solid;
  Rgb rgb{150, 110, 70};
};

// A movable rigid object. It rests on the table, a static body or another object; it falls when
// nothing is under it and it is not held.
struct Object {
  Solid solid;
  Rgb rgb{220, 40, 40};
  double vz = 0;  // vertical speed while falling, m/s (negative down)
};

// Gripper geometry and control, MetaWorld-like: action xyz moves the tool centre point (the point
// between the fingertips) by action * kActionScale metres, clipped to the hand box; the fourth action
// value in [-1, 1] sets the finger opening target kMaxWidth * (1 - g) / 2 (+1 closes, -1 opens), reached
// at kWidthRate metres per step.
struct GripperSpec {
  static constexpr double kActionScale = 0.01;
  static constexpr double kMaxWidth = 0.08;
  static constexpr double kWidthRate = 0.012;
  static constexpr double kFingerHalfX = 0.01, kFingerHalfY = 0.005, kFingerHalfZ = 0.02;
  static constexpr double kPalmHalfX = 0.015, kPalmHalfZ = 0.012;
  static constexpr double kStepSeconds = 0.0125;  // one step of MetaWorld (5 substeps of 2.5 ms)
  static constexpr double kGravity = 9.81;
};

struct Gripper {
  Vec3 tcp{0, -0.2, 0.15};
  double width = GripperSpec::kMaxWidth;
  int held = -1;     // index of the held object, -1 when none
  Vec3 hold_offset;  // held object centre minus tcp
};

class Scene {
 public:
  std::vector<StaticBody> statics;
  std::vector<Marker> markers;
  std::vector<Object> objects;
  Gripper gripper;
  Vec3 hand_low{-0.28, -0.28, 0.02}, hand_high{0.28, 0.28, 0.35};
  // Camera for the point cloud: surfaces facing it and not hidden behind another solid are sampled.
  Vec3 camera{0.45, -0.75, 0.65};

  // The gripper's solids at a tcp and opening: palm, right finger (+y), left finger (-y).
  static std::array<Solid, 3> gripper_solids(const Vec3& tcp, double width) {
    using G = GripperSpec;
    const double off = width / 2 + G::kFingerHalfY;
    const double palm_half_y = G::kMaxWidth / 2 + 2 * G::kFingerHalfY;
    return {Solid::box(tcp + Vec3(0, 0, G::kFingerHalfZ + G::kPalmHalfZ),
                       Vec3(G::kPalmHalfX, palm_half_y, G::kPalmHalfZ)),
            Solid::box(tcp + Vec3(0, off, 0), Vec3(G::kFingerHalfX, G::kFingerHalfY, G::kFingerHalfZ)),
            Solid::box(tcp + Vec3(0, -off, 0), Vec3(G::kFingerHalfX, G::kFingerHalfY, G::kFingerHalfZ))};
  }

  // DP3's MetaWorld agent_pos layout: tcp xyz, right finger centre xyz, left finger centre xyz.
  std::array<float, 9> state() const {
    const double off = gripper.width / 2 + GripperSpec::kFingerHalfY;
    const Vec3& t = gripper.tcp;
    return {float(t.x), float(t.y), float(t.z),       float(t.x), float(t.y + off),
            float(t.z), float(t.x), float(t.y - off), float(t.z)};
  }

  bool is_held(int i) const { return gripper.held == i; }

  // One control step: gripper opening, hand motion (with pushes and carrying), then gravity.
  void step(const std::array<double, 4>& action) {
    std::array<double, 4> a;
    for (int k = 0; k < 4; ++k) a[k] = std::isfinite(action[k]) ? std::clamp(action[k], -1.0, 1.0) : 0.0;
    update_fingers(a[3]);
    const Vec3 target = clamp_hand(gripper.tcp + Vec3(a[0], a[1], a[2]) * GripperSpec::kActionScale);
    const Vec3 delta = target - gripper.tcp;
    if (!try_move(delta)) {
      // Slide along whatever blocked the full motion: try each axis on its own.
      try_move(Vec3(delta.x, 0, 0));
      try_move(Vec3(0, delta.y, 0));
      try_move(Vec3(0, 0, delta.z));
    }
    apply_gravity();
  }

  // Height of the highest surface under object i's footprint and at or below its bottom.
  double support_top(int i) const {
    const Solid& s = objects[i].solid;
    const double bottom = s.zmin() + 1e-6;
    double top = 0;
    for (const auto& b : statics)
      if (b.solid.zmax() <= bottom && footprints_overlap(b.solid, s)) top = std::max(top, b.solid.zmax());
    for (size_t j = 0; j < objects.size(); ++j)
      if (int(j) != i && objects[j].solid.zmax() <= bottom && footprints_overlap(objects[j].solid, s))
        top = std::max(top, objects[j].solid.zmax());
    return top;
  }
  // Resting: not held, not falling, bottom on its support.
  bool resting(int i) const {
    return !is_held(i) && std::abs(objects[i].solid.zmin() - support_top(i)) < 1e-4;
  }

  // The visible surfaces as an [num_points, 6] float cloud (xyz metres, rgb 0..255): about
  // 8 * num_points raw surface samples (area-weighted), kept when they face the camera and the
  // segment to the camera meets no other solid, then farthest point sampling down to num_points
  // (zero rows pad a cloud with too few visible points, as DP3 does). noise_std adds Gaussian xyz noise.
  Tensor<float> point_cloud(int64_t num_points, double noise_std, Generator& gen) const {
    std::vector<std::pair<Solid, Rgb>> solids;
    for (const auto& b : statics) solids.push_back({b.solid, b.rgb});
    for (const auto& o : objects) solids.push_back({o.solid, o.rgb});
    const auto g = gripper_solids(gripper.tcp, gripper.width);
    solids.push_back({g[0], Rgb{90, 90, 100}});
    solids.push_back({g[1], Rgb{160, 160, 170}});
    solids.push_back({g[2], Rgb{160, 160, 170}});
    const size_t n_occluders = solids.size();
    for (const auto& m : markers) solids.push_back({m.solid, m.rgb});
    std::vector<double> cum;
    double total = 0;
    for (const auto& s : solids) cum.push_back(total += surface_area(s.first));
    const int64_t raw = 8 * num_points;
    std::vector<float> pts;
    pts.reserve(size_t(raw) * 6);
    int64_t kept = 0;
    for (int64_t r = 0; r < raw; ++r) {
      const double u = gen.uniform_double() * total;
      const size_t k =
          std::min(size_t(std::upper_bound(cum.begin(), cum.end(), u) - cum.begin()), solids.size() - 1);
      Vec3 p, n;
      sample_surface(solids[k].first, gen, p, n);
      const Vec3 to_cam = camera - p;
      if (n.dot(to_cam) <= 0) continue;
      bool hidden = false;
      for (size_t j = 0; j < n_occluders && !hidden; ++j)
        if (j != k && segment_hits(solids[j].first, p, camera)) hidden = true;
      if (hidden) continue;
      if (noise_std > 0) p += Vec3(gen.normal(), gen.normal(), gen.normal()) * noise_std;
      const Rgb& c = solids[k].second;
      pts.insert(pts.end(), {float(p.x), float(p.y), float(p.z), float(c[0]), float(c[1]), float(c[2])});
      ++kept;
    }
    if (kept == 0) return Tensor<float>({num_points, 6});
    return farthest_point_sample(Tensor<float>::from_vector({kept, 6}, pts), num_points);
  }

 private:
  Vec3 clamp_hand(const Vec3& p) const {
    return {std::clamp(p.x, hand_low.x, hand_high.x), std::clamp(p.y, hand_low.y, hand_high.y),
            std::clamp(p.z, hand_low.z, hand_high.z)};
  }

  bool hits_static(const Solid& s) const {
    for (const auto& b : statics)
      if (overlaps(b.solid, s)) return true;
    return false;
  }
  bool hits_object(const Solid& s, int skip_a, int skip_b) const {
    for (size_t j = 0; j < objects.size(); ++j)
      if (int(j) != skip_a && int(j) != skip_b && overlaps(objects[j].solid, s)) return true;
    return false;
  }

  // Finger opening. Closing on an object whose centre lies between the fingers slides it to the middle,
  // stops at its width and grasps it; opening releases whatever is held.
  void update_fingers(double g) {
    using G = GripperSpec;
    const double target = G::kMaxWidth * (1 - g) / 2;
    double w = gripper.width + std::clamp(target - gripper.width, -G::kWidthRate, G::kWidthRate);
    if (gripper.held >= 0) {
      const double hold_w = 2 * objects[gripper.held].solid.half_y();
      if (g >= 0) {
        gripper.width = hold_w;
        return;
      }
      objects[gripper.held].vz = 0;
      gripper.held = -1;
    }
    if (w < gripper.width) {
      const Vec3& t = gripper.tcp;
      for (size_t i = 0; i < objects.size(); ++i) {
        const Solid& s = objects[i].solid;
        const double hy = s.half_y(), off = s.center.y - t.y;
        const bool between =
            std::abs(off) < gripper.width / 2 && std::abs(s.center.x - t.x) < G::kFingerHalfX + s.half_x() &&
            std::min(s.zmax(), t.z + G::kFingerHalfZ) - std::max(s.zmin(), t.z - G::kFingerHalfZ) > 0.005;
        if (!between || std::abs(off) + hy <= w / 2) continue;
        // The nearer finger reaches the object and slides it toward the middle; at the object's width
        // both fingers touch and it is held.
        Solid pushed = s;
        const double room = std::max(0.0, w / 2 - hy);
        pushed.center.y = t.y + std::clamp(off, -room, room);
        if (hits_static(pushed) || hits_object(pushed, int(i), -1)) {
          w = gripper.width;  // jammed: the fingers stay where they are
          break;
        }
        objects[i].solid = pushed;
        if (w <= 2 * hy) {
          w = 2 * hy;
          objects[i].vz = 0;
          gripper.held = int(i);
          gripper.hold_offset = pushed.center - t;
          break;
        }
      }
    }
    gripper.width = w;
  }

  // Moves the hand by delta if nothing static blocks it. The held object moves along and must not
  // enter the table, a static body or another object. Free objects the fingers run into are pushed in
  // the table plane: pressed into (motion along the contact normal) they follow the hand's motion
  // (high friction); otherwise they are moved out along the normal. An object that would be pushed
  // into something, or that the hand meets from above or below, blocks the move.
  bool try_move(const Vec3& delta) {
    if (delta.max_abs() < 1e-12) return true;
    const Vec3 tcp = gripper.tcp + delta;
    const auto parts = gripper_solids(tcp, gripper.width);
    for (const auto& p : parts)
      if (hits_static(p)) return false;
    const int held = gripper.held;
    if (held >= 0) {
      Solid s = objects[held].solid;
      s.center = tcp + gripper.hold_offset;
      if (s.zmin() < -1e-9 || hits_static(s) || hits_object(s, held, -1)) return false;
    }
    std::vector<Vec3> moved(objects.size());
    for (size_t i = 0; i < objects.size(); ++i) moved[i] = objects[i].solid.center;
    for (size_t i = 0; i < objects.size(); ++i) {
      if (int(i) == held) continue;
      Solid s = objects[i].solid;
      for (const auto& p : parts) {
        const Contact c = contact(p, s);
        if (!c.hit) continue;
        if (c.depth_z < c.depth_xy) return false;
        const double along = delta.x * c.nx + delta.y * c.ny;
        if (along > 0) {
          s.center += Vec3(delta.x, delta.y, 0);
          const Contact again = contact(p, s);
          if (again.hit) s.center += Vec3(again.nx, again.ny, 0) * (again.depth_xy + 1e-6);
        } else {
          s.center += Vec3(c.nx, c.ny, 0) * (c.depth_xy + 1e-6);
        }
      }
      if (s.center.x != objects[i].solid.center.x || s.center.y != objects[i].solid.center.y) {
        for (const auto& p : parts)
          if (overlaps(p, s)) return false;
        if (hits_static(s) || hits_object(s, int(i), -1)) return false;
        if (held >= 0) {
          Solid h = objects[held].solid;
          h.center = tcp + gripper.hold_offset;
          if (overlaps(h, s)) return false;
        }
        moved[i] = s.center;
      }
    }
    gripper.tcp = tcp;
    for (size_t i = 0; i < objects.size(); ++i) objects[i].solid.center = moved[i];
    if (held >= 0) objects[held].solid.center = tcp + gripper.hold_offset;
    return true;
  }

  // Free objects fall at g until they land on their support (lowest first, so stacks settle in order).
  void apply_gravity() {
    std::vector<int> order;
    for (size_t i = 0; i < objects.size(); ++i) order.push_back(int(i));
    std::sort(order.begin(), order.end(),
              [&](int a, int b) { return objects[a].solid.zmin() < objects[b].solid.zmin(); });
    for (int i : order) {
      if (is_held(i)) continue;
      Object& o = objects[i];
      const double top = support_top(i);
      if (o.solid.zmin() <= top + 1e-9) {
        o.vz = 0;
        o.solid.center.z = top + o.solid.half.z;
        continue;
      }
      o.vz -= GripperSpec::kGravity * GripperSpec::kStepSeconds;
      const double z = o.solid.center.z + o.vz * GripperSpec::kStepSeconds;
      if (z - o.solid.half.z <= top) {
        o.solid.center.z = top + o.solid.half.z;
        o.vz = 0;
      } else {
        o.solid.center.z = z;
      }
    }
  }
};

}  // namespace forediff::envs
