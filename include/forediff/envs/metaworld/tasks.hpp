// The MetaWorld v2 tasks of DP3 / ForeDiffusion on SawyerEnv: per task the scene file, seeded reset
// randomisation, the object readout of the 39-d obs, the success rule and MetaWorld's scripted expert
// (Sawyer<Task>V2Policy). Numbers follow DP3's MetaWorld fork (metaworld/envs/mujoco/sawyer_xyz/v2/ and
// metaworld/policies/ under third_party/Metaworld in xwz-z/ForeDiffusion 5c3362e6a475); obs indices are
// hand 0..2, grip 3, object 4..6 (+quat 7..10), second object 11..13, goal 36..38.
#pragma once

#include <functional>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "forediff/envs/metaworld/sawyer.hpp"

namespace forediff {
namespace metaworld {

namespace detail {
using O = std::array<double, 39>;
using A = std::array<double, 4>;
inline TaskSpec spec(const char* name, const char* xml, std::array<double, 6> lo, std::array<double, 6> hi) {
  TaskSpec s;
  s.name = name;
  s.xml = xml;
  s.rand_low = lo;
  s.rand_high = hi;
  return s;
}
}  // namespace detail

// ---- 2.1 basketball ----
class Basketball : public SawyerEnv {
 public:
  Basketball(const std::string& assets, Fidelity f)
      : SawyerEnv(detail::spec("basketball", "sawyer_basketball.xml", {-0.1, 0.6, 0.0299, -0.1, 0.85, 0.0},
                               {0.1, 0.7, 0.0301, 0.1, 0.9 + 1e-7, 0.0}),
                  assets, f) {
    ball_ = scene_.body("bsktball");
    hoop_ = scene_.body("basket_goal");
  }

 protected:
  void reset_task() override {
    const auto v = rand_vec_apart(0.15);
    scene_.set_body_pos(hoop_, {v[3], v[4], v[5]});
    const Vec3 obj{v[0], v[1], 0.03};
    if (fid_.basketball_qpos_offset) {
      set_qpos_xyz(9, 9, obj);  // MetaWorld's hard-coded qpos[9:12]: arm joints j2..j4 in this XML
    } else {
      set_obj_xyz("bsktball", obj);
    }
  }
  Vec3 target_pos_live() const override { return scene_.site_xpos(goal_site_); }
  std::vector<std::pair<int, Vec3>> target_sites() const override {
    return {{goal_site_, target_pos_live()}};
  }
  std::array<double, 14> object_obs() const override {
    return pad_objects(scene_.xpos(ball_), quat_wxyz(scene_.data(), ball_));
  }
  bool success(const detail::O& o) const override {
    Vec3 t = obs_goal(o);
    t[2] = 0.3;
    const Vec3 d = obs_obj(o) - t;
    return std::sqrt(d[0] * d[0] + d[1] * d[1] + 4 * d[2] * d[2]) <= 0.08;
  }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o), ball = obs_obj(o) + Vec3{0, 0, 0.01}, hoop{o[36], 0.875, 0.35};
    Vec3 to;
    if (norm_xy(hand, ball) > 0.04) to = ball + Vec3{0, 0, 0.3};
    else if (std::abs(hand[2] - ball[2]) > 0.025) to = ball;
    else if (std::abs(ball[2] - hoop[2]) > 0.025) to = {hand[0], hand[1], hoop[2]};
    else to = hoop;
    // _grab_effort measures from the ball's raw position, not the raised grasp point.
    const Vec3 raw = obs_obj(o);
    const double g = (norm_xy(hand, raw) > 0.04 || std::abs(hand[2] - raw[2]) > 0.15) ? -1.0 : 0.6;
    return move(hand, to, 25, g);
  }

 private:
  int ball_, hoop_;
};

// ---- 2.2 bin-picking ----
class BinPicking : public SawyerEnv {
 public:
  BinPicking(const std::string& assets, Fidelity f)
      : SawyerEnv(detail::spec("bin-picking", "sawyer_bin_picking.xml", {-0.21, 0.65, 0.02, 0.1199, 0.699, -0.001},
                               {-0.03, 0.75, 0.02, 0.1201, 0.701, 0.001}),
                  assets, f) {
    spec_.hand_low[2] = 0.07;
    obj_ = scene_.body("obj");
    bin_goal_ = scene_.body("bin_goal");
  }

 protected:
  void reset_task() override {
    const double z0 = scene_.xpos(obj_)[2];
    const auto v = rand_vec();
    set_obj_xyz("obj", {v[0], v[1], z0});
  }
  Vec3 target_pos_live() const override { return scene_.xpos(bin_goal_); }
  std::vector<std::pair<int, Vec3>> target_sites() const override { return {}; }
  std::array<double, 14> object_obs() const override {
    return pad_objects(scene_.xpos(obj_), quat_wxyz(scene_.data(), obj_));
  }
  bool success(const detail::O& o) const override { return norm3(obs_obj(o) - obs_goal(o)) <= 0.05; }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o);
    Vec3 cube = obs_obj(o) + Vec3{0, 0, 0.03};
    cube[1] = std::min(0.725, std::max(0.675, cube[1]));
    const Vec3 bin{0.12, 0.7, 0.02};
    Vec3 to;
    if (norm_xy(hand, cube) > 0.02) to = cube + Vec3{0, 0, 0.15};
    else if (std::abs(hand[2] - cube[2]) > 0.01) to = cube;
    else if (norm_xy(hand, bin) > 0.02) to = hand[2] < 0.15 ? hand + Vec3{0, 0, 0.1} : Vec3{bin[0], bin[1], 0.18};
    else to = bin;
    const double g = (norm_xy(hand, cube) <= 0.02 && std::abs(hand[2] - cube[2]) <= 0.02) ? 0.6 : -1.0;
    return move(hand, to, 25, g);
  }

 private:
  int obj_, bin_goal_;
};

// ---- 2.3 hammer ----
class Hammer : public SawyerEnv {
 public:
  Hammer(const std::string& assets, Fidelity f)
      : SawyerEnv(detail::spec("hammer", "sawyer_hammer.xml", {-0.1, 0.4, 0.0, 0.2399, 0.7399, 0.109},
                               {0.1, 0.5, 0.0, 0.2401, 0.7401, 0.111}),
                  assets, f) {
    spec_.hand_init = {0, 0.4, 0.2};
    hammer_ = scene_.body("hammer");
    box_ = scene_.body("box");
    nail_ = scene_.body("nail_link");
    nail_q_ = scene_.qpos_of_joint("NailSlideJoint");
  }

 protected:
  void reset_task() override {
    scene_.set_body_pos(box_, {0.24, 0.85, 0.0});
    target_pos_ = scene_.site_xpos(goal_site_);  // read before any forward, as MetaWorld does
    const auto v = rand_vec();
    set_obj_xyz("hammerbody", {v[0], v[1], v[2]});
  }
  std::array<double, 14> object_obs() const override {
    return pad_objects(scene_.xpos(hammer_), quat_wxyz(scene_.data(), hammer_), scene_.xpos(nail_),
                       quat_wxyz(scene_.data(), nail_));
  }
  bool success(const detail::O&) const override { return scene_.data()->qpos[nail_q_] > 0.09; }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o), h = obs_obj(o) + Vec3{-0.04, 0, -0.01}, g{0.05, 0.71, 0.16};
    Vec3 to;
    if (norm_xy(hand, h) > 0.04) to = h + Vec3{0, 0, 0.1};
    else if (std::abs(hand[2] - h[2]) > 0.05 && h[2] < 0.03) to = h + Vec3{0, 0, 0.03};
    else if (std::hypot(hand[0] - g[0], hand[2] - g[2]) > 0.02) to = {g[0], hand[1], g[2]};
    else to = g;
    const double grab = (norm_xy(hand, h) > 0.04 || std::abs(hand[2] - h[2]) > 0.1) ? 0.0 : 0.8;
    return move(hand, to, 10, grab);
  }

 private:
  int hammer_, box_, nail_, nail_q_;
};

// Push-like tasks with one free object "obj" and a goal drawn apart from it.
class ObjGoalTask : public SawyerEnv {
 public:
  ObjGoalTask(TaskSpec s, const std::string& assets, Fidelity f, bool geom_readout, bool scipy_quat)
      : SawyerEnv(std::move(s), assets, f), geom_readout_(geom_readout), scipy_quat_(scipy_quat) {
    obj_ = scene_.body("obj");
    obj_geom_ = scene_.geom("objGeom");
  }

 protected:
  Vec3 obj_pos() const { return geom_readout_ ? scene_.geom_xpos(obj_geom_) : scene_.xpos(obj_); }
  std::array<double, 14> object_obs() const override {
    const mjData* d = scene_.data();
    const std::array<double, 4> q =
        scipy_quat_ ? quat_xyzw_from_mat(geom_readout_ ? d->geom_xmat + 9 * obj_geom_ : d->xmat + 9 * obj_)
                    : quat_wxyz(d, obj_);
    return pad_objects(obj_pos(), q);
  }
  int obj_, obj_geom_;
  bool geom_readout_, scipy_quat_;
};

// ---- 2.4 push-wall and 2.7 push ----
class Push : public ObjGoalTask {
 public:
  Push(const std::string& assets, Fidelity f, bool wall)
      : ObjGoalTask(wall ? detail::spec("push-wall", "sawyer_push_wall_v2.xml", {-0.05, 0.6, 0.015, -0.05, 0.85, 0.01},
                                        {0.05, 0.65, 0.015, 0.05, 0.9, 0.02})
                         : detail::spec("push", "sawyer_push_v2.xml", {-0.1, 0.6, 0.02, -0.1, 0.8, 0.01},
                                        {0.1, 0.7, 0.02, 0.1, 0.9, 0.02}),
                    assets, f, wall, true),
        wall_(wall) {}

 protected:
  void reset_task() override {
    const double z0 = obj_pos()[2];
    const auto v = rand_vec_apart(0.15);
    target_pos_ = {v[3], v[4], z0};
    set_obj_xyz("obj", {v[0], v[1], z0});
  }
  bool success(const detail::O& o) const override {
    return norm3(obs_obj(o) - obs_goal(o)) <= (wall_ ? 0.07 : 0.05);
  }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o), p = obs_obj(o) + Vec3{-0.005, 0, 0}, goal = obs_goal(o);
    Vec3 to;
    if (norm_xy(hand, p) > 0.02) to = p + Vec3{0, 0, 0.2};
    else if (std::abs(hand[2] - p[2]) > 0.04) to = p + Vec3{0, 0, 0.03};
    else if (wall_ && -0.1 <= p[0] && p[0] <= 0.3 && 0.65 <= p[1] && p[1] <= 0.75) to = hand + Vec3{-1, 0, 0};
    else if (wall_ && ((-0.15 < p[0] && p[0] < 0.05) || (0.15 < p[0] && p[0] < 0.35)) && 0.695 <= p[1] &&
             p[1] <= 0.755)
      to = hand + Vec3{0, 1, 0};
    else to = goal;
    // grab_effort measures from the puck's raw position, not the offset target p.
    const Vec3 raw = obs_obj(o);
    const double g = (norm_xy(hand, raw) > 0.02 || std::abs(hand[2] - raw[2]) > 0.1) ? 0.0 : 0.6;
    return move(hand, to, 10, g);
  }

 private:
  bool wall_;
};

// ---- 2.5 hand-insert ----
class HandInsert : public ObjGoalTask {
 public:
  HandInsert(const std::string& assets, Fidelity f)
      : ObjGoalTask(detail::spec("hand-insert", "sawyer_table_with_hole.xml", {-0.1, 0.6, 0.05, -0.04, 0.8, -0.0201},
                                 {0.1, 0.7, 0.05, 0.04, 0.88, -0.0199}),
                    assets, f, false, false) {
    spec_.hand_low[2] = -0.15;
  }

 protected:
  void reset_task() override {
    const auto v = rand_vec_apart(0.15);
    target_pos_ = {v[3], v[4], v[5]};
    set_obj_xyz("obj", {v[0], v[1], 0.05});
  }
  bool success(const detail::O& o) const override { return norm3(obs_obj(o) - obs_goal(o)) <= 0.05; }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o), obj = obs_obj(o), goal = obs_goal(o);
    Vec3 to;
    if (norm_xy(hand, obj) > 0.02) to = obj + Vec3{0, 0, 0.1};
    else if (std::abs(hand[2] - obj[2]) > 0.05) to = obj + Vec3{0, 0, 0.03};
    else if (norm_xy(hand, goal) > 0.04) to = {goal[0], goal[1], hand[2]};
    else to = goal;
    const double g = (norm_xy(hand, obj) > 0.02 || std::abs(hand[2] - obj[2]) > 0.1) ? 0.0 : 0.65;
    return move(hand, to, 10, g);
  }
};

// ---- 2.6 pick-out-of-hole ----
class PickOutOfHole : public ObjGoalTask {
 public:
  PickOutOfHole(const std::string& assets, Fidelity f)
      : ObjGoalTask(detail::spec("pick-out-of-hole", "sawyer_pick_out_of_hole.xml", {0, 0.75, 0.02, -0.1, 0.5, 0.15},
                                 {0, 0.75, 0.02, 0.1, 0.6, 0.3}),
                    assets, f, false, false) {
    spec_.hand_low[2] = -0.05;
  }

 protected:
  void reset_task() override {
    const auto v = rand_vec_apart(0.15);
    obj_init_ = {v[0], v[1], v[2]};
    target_pos_ = {v[3], v[4], v[5]};
    set_obj_xyz("obj", obj_init_);
  }
  std::vector<std::pair<int, Vec3>> target_sites() const override { return {{goal_site_, obj_init_}}; }
  bool success(const detail::O& o) const override { return norm3(obs_obj(o) - obs_goal(o)) <= 0.07; }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o), puck = obs_obj(o) + Vec3{0, 0, 0.02}, goal = obs_goal(o);
    Vec3 to;
    if (norm_xy(hand, puck) > 0.02) to = puck + Vec3{0, 0, 0.15};
    else if (std::abs(hand[2] - puck[2]) > 0.01) to = puck;
    else if (std::abs(hand[2] - goal[2]) > 0.04) to = {hand[0], hand[1], goal[2]};
    else to = goal;
    const double g = (norm_xy(hand, puck) > 0.02 || std::abs(hand[2] - puck[2]) > 0.15) ? 0.0 : 0.1;
    return move(hand, to, 25, g);
  }

 private:
  Vec3 obj_init_{0, 0.75, 0.02};
};

// ---- 2.8 disassemble ----
class Disassemble : public SawyerEnv {
 public:
  Disassemble(const std::string& assets, Fidelity f)
      : SawyerEnv(detail::spec("disassemble", "sawyer_assembly_peg.xml", {0.1, 0.6, 0.025, -0.1, 0.6, 0.1699},
                               {0.0, 0.75, 0.02501, 0.1, 0.75, 0.1701}),
                  assets, f) {
    spec_.hand_init = {0, 0.4, 0.2};
    nut_ = scene_.body("RoundNut");
    nut_site_ = scene_.site("RoundNut-8");
    peg_ = scene_.body("peg");
    peg_top_ = scene_.site("pegTop");
  }

 protected:
  void reset_task() override {
    const auto v = rand_vec_apart(0.1);
    const Vec3 obj{v[0], v[1], v[2]};
    target_pos_ = obj + Vec3{0, 0, 0.15};
    scene_.set_body_pos(peg_, obj + Vec3{0, 0, 0.03});
    const Vec3 top = obj + Vec3{0, 0, 0.08};
    for (int k = 0; k < 3; ++k) scene_.model()->site_pos[3 * peg_top_ + k] = top[k];
    set_obj_xyz("RoundNut", obj);
  }
  std::vector<std::pair<int, Vec3>> target_sites() const override { return {{peg_top_, target_pos_}}; }
  std::array<double, 14> object_obs() const override {
    return pad_objects(scene_.site_xpos(nut_site_), quat_wxyz(scene_.data(), nut_));
  }
  bool success(const detail::O& o) const override { return o[6] > target_pos_[2]; }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o), w = obs_obj(o) + Vec3{-0.02, 0, 0.01};
    Vec3 to;
    if (norm_xy(hand, w) > 0.02) to = w + Vec3{0, 0, 0.1};
    else if (std::abs(hand[2] - w[2]) > 0.03) to = w;
    else to = hand + Vec3{0, 0, 0.1};
    const double g = (norm_xy(hand, w) > 0.02 || std::abs(hand[2] - w[2]) > 0.07) ? 0.0 : 0.8;
    return move(hand, to, 10, g);
  }

 private:
  int nut_, nut_site_, peg_, peg_top_;
};

// ---- 2.9 pick-place-wall and (extra) pick-place ----
class PickPlace : public ObjGoalTask {
 public:
  PickPlace(const std::string& assets, Fidelity f, bool wall)
      : ObjGoalTask(wall ? detail::spec("pick-place-wall", "sawyer_pick_place_wall_v2.xml",
                                        {-0.05, 0.6, 0.015, -0.05, 0.85, 0.05}, {0.05, 0.65, 0.015, 0.05, 0.9, 0.3})
                         : detail::spec("pick-place", "sawyer_pick_place_v2.xml", {-0.1, 0.6, 0.02, -0.1, 0.8, 0.05},
                                        {0.1, 0.7, 0.02, 0.1, 0.9, 0.3}),
                    assets, f, wall, true),
        wall_(wall) {}

 protected:
  void reset_task() override {
    const auto v = rand_vec_apart(0.15);
    target_pos_ = {v[3], v[4], v[5]};
    set_obj_xyz("obj", {v[0], v[1], v[2]});
  }
  bool success(const detail::O& o) const override { return norm3(obs_obj(o) - obs_goal(o)) <= 0.07; }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o), raw = obs_obj(o), p = raw + Vec3{-0.005, 0, 0}, goal = obs_goal(o);
    Vec3 to;
    double grab;
    if (wall_) {
      const bool in_wall = -0.15 <= hand[0] && hand[0] <= 0.35 && 0.6 <= hand[1] && hand[1] <= 0.8;
      if (norm_xy(hand, p) > 0.015) to = p + Vec3{0, 0, 0.1};
      else if (std::abs(hand[2] - p[2]) > 0.04 && p[2] < 0.03) to = p + Vec3{0, 0, 0.03};
      else if (in_wall && hand[2] < 0.25) to = hand + Vec3{0, 0, 1};
      else if (in_wall && hand[2] < 0.35) to = {goal[0], goal[1], hand[2]};
      else if (std::abs(hand[2] - goal[2]) > 0.04) to = {hand[0], hand[1], goal[2]};
      else to = goal;
      // grab_effort measures from the puck's raw position, not the offset target p.
      grab = (norm_xy(hand, raw) > 0.015 || std::abs(hand[2] - raw[2]) > 0.1) ? 0.0 : 0.9;
    } else {
      // The fork's SawyerPickPlaceV2Policy: above the puck, down onto it, wait until the fingers have
      // closed (obs[3], the gripper opening, at most 0.73), then straight to the goal; the grab closes
      // fully once the hand is within 0.07 of the puck.
      if (norm_xy(hand, p) > 0.02) to = p + Vec3{0, 0, 0.1};
      else if (std::abs(hand[2] - p[2]) > 0.05 && p[2] < 0.04) to = p + Vec3{0, 0, 0.03};
      else if (o[3] > 0.73) to = hand;
      else to = goal;
      grab = norm3(hand - raw) < 0.07 ? 1.0 : 0.0;
    }
    return move(hand, to, 10, grab);
  }

 private:
  bool wall_;
};

// ---- 2.10 shelf-place ----
class ShelfPlace : public ObjGoalTask {
 public:
  ShelfPlace(const std::string& assets, Fidelity f)
      : ObjGoalTask(detail::spec("shelf-place", "sawyer_shelf_placing.xml", {-0.1, 0.5, 0.019, -0.1, 0.8, 0.299},
                                 {0.1, 0.6, 0.021, 0.1, 0.9, 0.301}),
                    assets, f, false, true) {
    shelf_ = scene_.body("shelf");
  }

 protected:
  void reset_task() override {
    // adjust_initObjPos: the block keeps the height its body has after the hand reset; the draw's
    // z (v[2]) is never used.
    const double z0 = scene_.xpos(obj_)[2];
    const auto v = rand_vec_apart(0.1);
    const Vec3 shelf{v[3], v[4], v[5] - 0.3};
    scene_.set_body_pos(shelf_, shelf);
    const mjtNum* sp = scene_.model()->site_pos + 3 * goal_site_;
    target_pos_ = Vec3{sp[0], sp[1], sp[2]} + shelf;
    set_obj_xyz("obj", {v[0], v[1], z0});
  }
  bool success(const detail::O& o) const override { return norm3(obs_obj(o) - obs_goal(o)) <= 0.07; }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o), b = obs_obj(o) + Vec3{-0.005, 0, 0.015}, goal = obs_goal(o);
    Vec3 to;
    if (norm_xy(hand, b) > 0.04) to = b + Vec3{0, 0, 0.3};
    else if (std::abs(hand[2] - b[2]) > 0.04) to = b;
    else if (std::abs(hand[0] - goal[0]) > 0.02) to = {goal[0], hand[1], 0.3};
    else if (hand[2] < 0.3) to = hand + Vec3{0, 0, 0.3};
    else to = hand + Vec3{0, 0.05, 0};
    // _grab_effort measures from the raw block position, not the offset grasp point b. Measured from b
    // the fingers close earlier (1.5 cm higher), the block sits lower between the pads, creeps out of
    // them on the way to the shelf and the regrasp stage then drives it into the shelf's front edge.
    const Vec3 block = obs_obj(o);
    const double g = (norm_xy(hand, block) > 0.04 || std::abs(hand[2] - block[2]) > 0.15) ? -1.0 : 0.7;
    return move(hand, to, 25, g);
  }

 private:
  int shelf_;
};

// ---- 2.11 stick-pull and 2.12 stick-push ----
class Stick : public SawyerEnv {
 public:
  Stick(const std::string& assets, Fidelity f, bool pull)
      : SawyerEnv(pull ? detail::spec("stick-pull", "sawyer_stick_obj.xml", {-0.1, 0.55, 0.0, 0.35, 0.45, 0.0199},
                                      {0.0, 0.65, 0.001, 0.45, 0.55, 0.0201})
                       : detail::spec("stick-push", "sawyer_stick_obj.xml", {-0.08, 0.58, 0.0, 0.399, 0.55, 0.1319},
                                      {-0.03, 0.62, 0.001, 0.401, 0.6, 0.1321}),
                  assets, f),
        pull_(pull) {
    if (pull_) spec_.hand_low[1] = 0.35;
    stick_ = scene_.body("stick");
    end_ = scene_.site("stick_end");
    insertion_ = scene_.site("insertion");
    slide_x_ = scene_.qpos_of_joint("obj_slidex");
    slide_y_ = scene_.qpos_of_joint("obj_slidey");
    FOREDIFF_CHECK(slide_y_ == slide_x_ + 1, "metaworld stick: obj_slidex/obj_slidey are not adjacent in qpos");
  }

 protected:
  void reset_task() override {
    const auto v = rand_vec_apart(0.1);
    set_obj_xyz("stick", {v[0], v[1], 0.02});
    // The thermos slides, written like MetaWorld's overridden _set_obj_xyz (qpos 16..17, qvel zero).
    mjData* d = scene_.data();
    const int dx = scene_.dof_of_joint("obj_slidex");
    d->qpos[slide_x_] = 0;
    d->qpos[slide_y_] = pull_ ? 0.09 : 0.0;
    d->qvel[dx] = d->qvel[dx + 1] = 0;
    mj_forward(scene_.model(), d);
    target_pos_ = {v[3], v[4], pull_ ? 0.02 : scene_.site_xpos(insertion_)[2]};
  }
  std::array<double, 14> object_obs() const override {
    const mjData* d = scene_.data();
    Vec3 o2 = scene_.site_xpos(insertion_);
    if (!pull_) o2 = o2 + Vec3{0, 0.09, 0};
    return pad_objects(scene_.xpos(stick_), quat_xyzw_from_mat(d->xmat + 9 * stick_), o2, {0, 0, 0, 0});
  }
  bool success(const detail::O& o) const override {
    if (pull_) {
      const Vec3 end = scene_.site_xpos(end_), handle = scene_.site_xpos(insertion_);
      const bool inserted = end[0] >= handle[0] && std::abs(end[1] - handle[1]) <= 0.04 &&
                            std::abs(end[2] - handle[2]) <= 0.06;
      return norm3(obs_obj2(o) - obs_goal(o)) <= 0.12 && inserted;
    }
    const bool touching = fid_.stick_push_always_touching || touching_body(stick_);
    return norm3(obs_obj2(o) - obs_goal(o)) <= 0.12 && touching && o[3] > 0 && o[6] - 0.01 > 0.02;
  }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o);
    const Vec3 s = obs_obj(o) + Vec3{pull_ ? -0.015 : 0.015, 0, 0.03};
    const Vec3 th = pull_ ? obs_obj2(o) + Vec3{-0.015, 0, 0.03} : obs_obj2(o);
    const Vec3 g = pull_ ? obs_goal(o) + Vec3{-0.05, 0, 0} : obs_goal(o) + Vec3{0, 0, 0.132};
    Vec3 to;
    if (std::abs(s[0] - th[0]) > 0.04) {
      if (norm_xy(hand, s) > 0.02) to = s + Vec3{0, 0, 0.1};
      else if (std::abs(hand[2] - s[2]) > 0.02) to = s;
      else if (std::abs(s[1] - th[1]) > 0.02) to = {s[0], th[1], s[2]};
      else if (std::abs(s[2] - th[2]) > 0.02) to = {s[0], th[1], th[2]};
      else to = th;
    } else {
      to = g;
    }
    const double grab = (norm_xy(hand, s) > 0.02 || std::abs(hand[2] - s[2]) > 0.1) ? -1.0 : 0.7;
    return move(hand, to, pull_ ? 25 : 10, grab);
  }

 private:
  bool pull_;
  int stick_, end_, insertion_, slide_x_, slide_y_;
};

// ---- 2.13 reach (DP3-modified goal grid) ----
class Reach : public ObjGoalTask {
 public:
  Reach(const std::string& assets, Fidelity f)
      : ObjGoalTask(detail::spec("reach", "sawyer_reach_v2.xml", {-0.1, 0.6, 0.02, -0.1, 0.8, 0.05},
                                 {0.1, 0.7, 0.02, 0.1, 0.9, 0.3}),
                    assets, f, false, true) {}

 protected:
  void reset_task() override {
    const auto v = rand_vec();
    if (fid_.reach_goal_grid) {
      // count = (num_resets // 3) % 1000 over a 10x10x10 grid, read before this reset is counted.
      const int64_t count = (num_resets() / 3) % 1000;
      const int64_t ix = count / 100, iy = (count / 10) % 10, iz = count % 10;
      target_pos_ = {-0.1 + 0.02 * ix, 0.7 + 0.02 * iy, 0.1 + 0.02 * iz};
    } else {
      target_pos_ = {v[3], v[4], v[5]};
    }
    set_obj_xyz("obj", {v[0], v[1], v[2]});
  }
  bool success(const detail::O&) const override { return norm3(tcp_center() - target_pos_) <= 0.05; }
  detail::A policy(const detail::O& o) const override { return move(obs_hand(o), obs_goal(o), 5, 0.0); }
};

// ---- 2.14 button-press ----
class ButtonPress : public SawyerEnv {
 public:
  ButtonPress(const std::string& assets, Fidelity f)
      : SawyerEnv(detail::spec("button-press", "sawyer_button_press.xml", {-0.1, 0.85, 0.115, 0, 0, 0},
                               {0.1, 0.9, 0.115, 0, 0, 0}),
                  assets, f) {
    spec_.hand_init = {0, 0.4, 0.2};
    box_ = scene_.body("box");
    button_ = scene_.body("button");
    hole_ = scene_.site("hole");
    btn_q_ = scene_.qpos_of_joint("btnbox_joint");
    btn_d_ = scene_.dof_of_joint("btnbox_joint");
  }

 protected:
  void reset_task() override {
    const auto v = rand_vec();
    scene_.set_body_pos(box_, {v[0], v[1], v[2]});
    mjData* d = scene_.data();
    d->qpos[btn_q_] = 0;
    d->qvel[btn_d_] = 0;
    mj_forward(scene_.model(), d);
    target_pos_ = scene_.site_xpos(hole_);
  }
  std::vector<std::pair<int, Vec3>> target_sites() const override { return {}; }
  std::array<double, 14> object_obs() const override {
    return pad_objects(scene_.xpos(button_) + Vec3{0, -0.193, 0}, quat_wxyz(scene_.data(), button_));
  }
  bool success(const detail::O& o) const override { return std::abs(target_pos_[1] - o[5]) <= 0.02; }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o), b = obs_obj(o) + Vec3{0, 0, -0.07};
    auto close = [](double a, double c) { return std::abs(a - c) <= 0.02 + 1e-5 * std::abs(c); };
    const Vec3 to = (close(hand[0], b[0]) && close(hand[2], b[2])) ? Vec3{b[0], b[1] + 0.02, b[2]}
                                                                   : Vec3{b[0], hand[1] - 0.1, b[2]};
    return move(hand, to, 25, 0.0);
  }

 private:
  int box_, button_, hole_, btn_q_, btn_d_;
};

// ---- 2.15 drawer-open ----
class DrawerOpen : public SawyerEnv {
 public:
  DrawerOpen(const std::string& assets, Fidelity f)
      : SawyerEnv(detail::spec("drawer-open", "sawyer_drawer.xml", {-0.1, 0.9, 0.0, 0, 0, 0}, {0.1, 0.9, 0.0, 0, 0, 0}),
                  assets, f) {
    drawer_ = scene_.body("drawer");
    link_ = scene_.body("drawer_link");
  }

 protected:
  void reset_task() override {
    const auto v = rand_vec();
    const Vec3 p{v[0], v[1], v[2]};
    scene_.set_body_pos(drawer_, p);  // DP3: no forward, so the reset obs shows the previous pose
    if (forward_after_body_edit()) mj_forward(scene_.model(), scene_.data());
    target_pos_ = p + Vec3{0, -0.36, 0.09};
  }
  std::array<double, 14> object_obs() const override {
    return pad_objects(scene_.xpos(link_) + Vec3{0, -0.16, 0}, quat_wxyz(scene_.data(), link_));
  }
  bool success(const detail::O& o) const override { return norm3(obs_obj(o) - target_pos_) <= 0.03; }
  detail::A policy(const detail::O& o) const override {
    const Vec3 hand = obs_hand(o), dp = obs_obj(o) + Vec3{0, 0, -0.02};
    if (norm_xy(hand, dp) > 0.06) return move(hand, dp + Vec3{0, 0, 0.3}, 4, -1.0);
    if (std::abs(hand[2] - dp[2]) > 0.04) return move(hand, dp, 4, -1.0);
    return move(hand, dp + Vec3{0, -0.06, 0}, 50, -1.0);
  }

 private:
  int drawer_, link_;
};

// The tasks by MetaWorld name (without "-v2"), with the paper's difficulty tier.
struct TaskInfo {
  std::string tier;
  std::function<std::unique_ptr<SawyerEnv>(const std::string& assets, Fidelity)> make;
};

inline const std::map<std::string, TaskInfo>& task_table() {
  using P = std::unique_ptr<SawyerEnv>;
  static const std::map<std::string, TaskInfo> t = {
      {"basketball", {"medium", [](const std::string& a, Fidelity f) -> P { return std::make_unique<Basketball>(a, f); }}},
      {"bin-picking", {"medium", [](const std::string& a, Fidelity f) -> P { return std::make_unique<BinPicking>(a, f); }}},
      {"hammer", {"medium", [](const std::string& a, Fidelity f) -> P { return std::make_unique<Hammer>(a, f); }}},
      {"push-wall", {"medium", [](const std::string& a, Fidelity f) -> P { return std::make_unique<Push>(a, f, true); }}},
      {"hand-insert", {"hard", [](const std::string& a, Fidelity f) -> P { return std::make_unique<HandInsert>(a, f); }}},
      {"pick-out-of-hole",
       {"hard", [](const std::string& a, Fidelity f) -> P { return std::make_unique<PickOutOfHole>(a, f); }}},
      {"push", {"hard", [](const std::string& a, Fidelity f) -> P { return std::make_unique<Push>(a, f, false); }}},
      {"pick-place", {"hard", [](const std::string& a, Fidelity f) -> P { return std::make_unique<PickPlace>(a, f, false); }}},
      {"disassemble",
       {"very hard", [](const std::string& a, Fidelity f) -> P { return std::make_unique<Disassemble>(a, f); }}},
      {"pick-place-wall",
       {"very hard", [](const std::string& a, Fidelity f) -> P { return std::make_unique<PickPlace>(a, f, true); }}},
      {"shelf-place", {"very hard", [](const std::string& a, Fidelity f) -> P { return std::make_unique<ShelfPlace>(a, f); }}},
      {"stick-pull", {"very hard", [](const std::string& a, Fidelity f) -> P { return std::make_unique<Stick>(a, f, true); }}},
      {"stick-push", {"very hard", [](const std::string& a, Fidelity f) -> P { return std::make_unique<Stick>(a, f, false); }}},
      {"reach", {"easy", [](const std::string& a, Fidelity f) -> P { return std::make_unique<Reach>(a, f); }}},
      {"button-press", {"easy", [](const std::string& a, Fidelity f) -> P { return std::make_unique<ButtonPress>(a, f); }}},
      {"drawer-open", {"easy", [](const std::string& a, Fidelity f) -> P { return std::make_unique<DrawerOpen>(a, f); }}},
  };
  return t;
}

inline std::vector<std::string> task_names() {
  std::vector<std::string> n;
  for (const auto& kv : task_table()) n.push_back(kv.first);
  return n;
}

// Makes a task by name ("push", also accepted as "push-v2" or "metaworld/push").
inline std::unique_ptr<SawyerEnv> make_task(std::string name, const std::string& assets_dir,
                                            Fidelity fidelity = Fidelity::dp3()) {
  if (name.rfind("metaworld/", 0) == 0) name = name.substr(10);
  if (name.size() > 3 && name.compare(name.size() - 3, 3, "-v2") == 0) name.resize(name.size() - 3);
  const auto& t = task_table();
  auto it = t.find(name);
  if (it == t.end()) {
    std::string known;
    for (const auto& kv : t) known += (known.empty() ? "" : ", ") + kv.first;
    fail("metaworld: unknown task '", name, "' (known: ", known, ")");
  }
  return it->second.make(assets_dir, fidelity);
}

}  // namespace metaworld
}  // namespace forediff
