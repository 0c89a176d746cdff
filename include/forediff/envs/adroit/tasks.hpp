// The three Adroit tasks DP3 runs (hand_manipulation_suite/{door,hammer,pen}_v0.py of DP3's vendored
// mj_envs): resets, the DAPG experts' observations, goals and pen's drop termination; and make_task.
#pragma once

#include <cmath>
#include <memory>
#include <string>
#include <vector>

#include "forediff/envs/adroit/hand.hpp"

namespace forediff {
namespace adroit {

namespace detail {
inline Vec3 sub(const Vec3& a, const Vec3& b) { return {a[0] - b[0], a[1] - b[1], a[2] - b[2]}; }
inline double norm(const Vec3& a) { return std::sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]); }
inline double dot(const Vec3& a, const Vec3& b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

// mj_envs' quatmath.quat2euler for q = (w, x, y, z).
inline Vec3 quat2euler(const double* q) {
  const double w = q[0], x = q[1], y = q[2], z = q[3];
  const double nq = w * w + x * x + y * y + z * z;
  double M[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  if (nq > 2.220446049250313e-16) {
    const double s = 2.0 / nq;
    const double X = x * s, Y = y * s, Z = z * s;
    const double wX = w * X, wY = w * Y, wZ = w * Z, xX = x * X, xY = x * Y, xZ = x * Z;
    const double yY = y * Y, yZ = y * Z, zZ = z * Z;
    M[0][0] = 1.0 - (yY + zZ), M[0][1] = xY - wZ, M[0][2] = xZ + wY;
    M[1][0] = xY + wZ, M[1][1] = 1.0 - (xX + zZ), M[1][2] = yZ - wX;
    M[2][0] = xZ - wY, M[2][1] = yZ + wX, M[2][2] = 1.0 - (xX + yY);
  }
  const double cy = std::sqrt(M[2][2] * M[2][2] + M[1][2] * M[1][2]);
  if (cy > 8.881784197001252e-16)
    return {-std::atan2(M[1][2], M[2][2]), -std::atan2(-M[0][2], cy), -std::atan2(M[0][1], M[0][0])};
  return {0.0, -std::atan2(-M[0][2], cy), -std::atan2(-M[1][0], M[1][1])};
}

// mj_envs' quatmath.euler2quat, (w, x, y, z).
inline std::array<double, 4> euler2quat(const Vec3& e) {
  const double ai = e[2] / 2, aj = -e[1] / 2, ak = e[0] / 2;
  const double si = std::sin(ai), sj = std::sin(aj), sk = std::sin(ak);
  const double ci = std::cos(ai), cj = std::cos(aj), ck = std::cos(ak);
  const double cc = ci * ck, cs = ci * sk, sc = si * ck, ss = si * sk;
  return {cj * cc + sj * ss, cj * cs - sj * sc, -(cj * ss + sj * cc), cj * sc - sj * cs};
}
}  // namespace detail

// door-v0: open the door (unlatch the handle, swing the hinge past the goal angle).
class Door : public HandEnv {
 public:
  Door(const std::string& assets, Fidelity f)
      : HandEnv({"door", "DAPG_door.xml", 200, 4, 39, "top"}, assets, f) {
    hinge_ = scene_.qpos_of_joint("door_hinge");
    latch_ = scene_.qpos_of_joint("latch");
    grasp_ = scene_.site("S_grasp");
    handle_ = scene_.site("S_handle");
    frame_ = scene_.body("frame");
  }
  std::vector<double> expert_obs() const override {
    std::vector<double> o;
    for (int i = 1; i < 4; ++i) o.push_back(qpos(i));
    for (int i = 4; i < 28; ++i) o.push_back(qpos(i));
    o.push_back(qpos(latch_));
    o.push_back(qpos(hinge_));
    const Vec3 g = scene_.site_xpos(grasp_), h = scene_.site_xpos(handle_);
    append(o, g), append(o, h), append(o, detail::sub(g, h));
    o.push_back(qpos(hinge_) > 1.0 ? 1.0 : -1.0);
    return o;
  }
  bool goal_achieved() const override { return fid_.dp3_goals ? qpos(hinge_) > 1.4 : qpos(hinge_) >= 1.35; }

 protected:
  void reset_task() override {
    zero_state_and_forward();
    draw_body_positions({{frame_, 0, -0.3, -0.2}, {frame_, 1, 0.25, 0.35}, {frame_, 2, 0.252, 0.35}});
  }

 private:
  int hinge_, latch_, grasp_, handle_, frame_;
};

// hammer-v0: pick up the hammer and drive the nail into the board.
class Hammer : public HandEnv {
 public:
  Hammer(const std::string& assets, Fidelity f)
      : HandEnv({"hammer", "DAPG_hammer.xml", 200, 2, 46, "top"}, assets, f) {
    object_ = scene_.body("Object");
    board_ = scene_.body("nail_board");
    target_ = scene_.site("S_target");
    goal_ = scene_.site("nail_goal");
    grasp_ = scene_.site("S_grasp");
    nail_sensor_ = scene_.model()->sensor_adr[scene_.id(mjOBJ_SENSOR, "S_nail")];
  }
  std::vector<double> expert_obs() const override {
    std::vector<double> o;
    for (int i = 0; i < 27; ++i) o.push_back(qpos(i));
    for (int i = 27; i < 33; ++i) o.push_back(std::min(1.0, std::max(-1.0, qvel(i))));
    append(o, scene_.site_xpos(grasp_));
    append(o, scene_.xpos(object_));
    append(o, detail::quat2euler(scene_.data()->xquat + 4 * object_));
    append(o, scene_.site_xpos(target_));
    o.push_back(std::min(1.0, std::max(-1.0, scene_.data()->sensordata[nail_sensor_])));
    return o;
  }
  bool goal_achieved() const override {
    return detail::norm(detail::sub(scene_.site_xpos(target_), scene_.site_xpos(goal_))) < 0.010;
  }

 protected:
  void reset_task() override {
    mj_resetData(scene_.model(), scene_.data());
    draw_body_positions({{board_, 2, 0.1, 0.25}});
  }

 private:
  int object_, board_, target_, goal_, grasp_, nail_sensor_;
};

// pen-v0: twirl the pen in hand to the target pen's orientation.
class Pen : public HandEnv {
 public:
  Pen(const std::string& assets, Fidelity f)
      : HandEnv({"pen", "DAPG_pen.xml", 100, 0, 45, "vil_camera"}, assets, f) {
    object_ = scene_.body("Object");
    target_ = scene_.body("target");
    obj_top_ = scene_.site("object_top");
    obj_bottom_ = scene_.site("object_bottom");
    tar_top_ = scene_.site("target_top");
    tar_bottom_ = scene_.site("target_bottom");
    eps_ball_ = scene_.site("eps_ball");
    pen_length_ = detail::norm(detail::sub(scene_.site_xpos(obj_top_), scene_.site_xpos(obj_bottom_)));
    tar_length_ = detail::norm(detail::sub(scene_.site_xpos(tar_top_), scene_.site_xpos(tar_bottom_)));
    FOREDIFF_CHECK(pen_length_ > 0 && tar_length_ > 0, "adroit pen: ", scene_.path(),
                   ": the pen's top and bottom sites coincide");
  }
  std::vector<double> expert_obs() const override {
    std::vector<double> o;
    for (int i = 0; i < 24; ++i) o.push_back(qpos(i));
    const Vec3 p = scene_.xpos(object_), ob = orientation(), t = desired_orientation();
    append(o, p);
    for (int i = 24; i < 30; ++i) o.push_back(qvel(i));
    append(o, ob), append(o, t);
    append(o, detail::sub(p, scene_.site_xpos(eps_ball_)));
    append(o, detail::sub(ob, t));
    return o;
  }
  bool goal_achieved() const override {
    const bool aligned = detail::dot(orientation(), desired_orientation()) > 0.95;
    if (fid_.dp3_goals) return aligned;
    return aligned && detail::norm(detail::sub(scene_.xpos(object_), scene_.site_xpos(eps_ball_))) < 0.075;
  }
  bool terminated() const override { return scene_.xpos(object_)[2] < 0.075; }

 protected:
  void reset_task() override {
    zero_state_and_forward();
    const double ex = uniform(-1, 1), ey = uniform(-1, 1);
    const std::array<double, 4> q = detail::euler2quat({ex, ey, 0});
    for (int k = 0; k < 4; ++k) scene_.model()->body_quat[4 * target_ + k] = q[size_t(k)];
    mj_forward(scene_.model(), scene_.data());
  }

 private:
  Vec3 orientation() const {
    const Vec3 d = detail::sub(scene_.site_xpos(obj_top_), scene_.site_xpos(obj_bottom_));
    return {d[0] / pen_length_, d[1] / pen_length_, d[2] / pen_length_};
  }
  Vec3 desired_orientation() const {
    const Vec3 d = detail::sub(scene_.site_xpos(tar_top_), scene_.site_xpos(tar_bottom_));
    return {d[0] / tar_length_, d[1] / tar_length_, d[2] / tar_length_};
  }
  int object_, target_, obj_top_, obj_bottom_, tar_top_, tar_bottom_, eps_ball_;
  double pen_length_ = 0, tar_length_ = 0;
};

inline std::vector<std::string> task_names() { return {"door", "hammer", "pen"}; }

// The task by name; an unknown name is an error listing the known ones.
inline std::unique_ptr<HandEnv> make_task(const std::string& name, const std::string& assets_dir,
                                          Fidelity fidelity = Fidelity::dp3()) {
  if (name == "door") return std::make_unique<Door>(assets_dir, fidelity);
  if (name == "hammer") return std::make_unique<Hammer>(assets_dir, fidelity);
  if (name == "pen") return std::make_unique<Pen>(assets_dir, fidelity);
  fail("adroit: unknown task '", name, "' (known: door, hammer, pen)");
}

}  // namespace adroit
}  // namespace forediff
