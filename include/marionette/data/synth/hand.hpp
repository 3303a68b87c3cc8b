// marionette/data/synth/hand.hpp: a capsule hand with five fingers on the 21-joint hand skeleton of
// MANO / HanCo (the paper's "HanCo" data): wrist; thumb CMC, MCP, IP, tip; and MCP, PIP, DIP, tip of the
// index, middle, ring and pinky fingers, in that order (indices 0, 1-4, 5-8, 9-12, 13-16, 17-20).
// Rest pose: fingers straight along +y, the palm facing +z, the thumb on the +x side; wrist to middle
// fingertip 0.187 m.
//
// Motions: "grasp" (all fingers close into a fist and open, thumb opposing), "count" (from a fist the
// fingers extend one after the other, index first, thumb last, then close), "wave" (open hand, fingers
// rippling and spreading, the wrist swinging side to side). The wrist always turns and drifts a little.
#pragma once
#include "body.hpp"

namespace marionette {
namespace synth {

inline std::vector<std::string> hand_motions() { return {"grasp", "count", "wave"}; }

namespace hand_detail {

constexpr int kJoints = 21, kWrist = 0, kThumb = 1;
// First joint (MCP) of index, middle, ring, pinky.
constexpr int kFinger[4] = {5, 9, 13, 17};

inline Tree tree() {
  using V = Eigen::Vector3d;
  Tree t;
  t.add("Wrist", -1, V::Zero());
  const char* thumb[4] = {"Thumb1", "Thumb2", "Thumb3", "Thumb4"};
  const V thumb_off[4] = {V(0.022, 0.025, 0.012), V(0.022, 0.030, 0.008), V(0.014, 0.026, 0.004), V(0.010, 0.022, 0.002)};
  for (int k = 0; k < 4; ++k) t.add(thumb[k], k == 0 ? kWrist : kThumb + k - 1, thumb_off[k]);
  const char* finger[4] = {"Index", "Middle", "Ring", "Pinky"};
  const V mcp[4] = {V(0.024, 0.088, 0), V(0.004, 0.092, 0), V(-0.015, 0.086, 0), V(-0.032, 0.076, 0)};
  const double len[4][3] = {{0.040, 0.025, 0.020}, {0.045, 0.028, 0.022}, {0.042, 0.027, 0.021}, {0.033, 0.021, 0.019}};
  const double drift[4] = {0.002, 0.0, -0.001, -0.002};  // the fingers fan out slightly
  for (int f = 0; f < 4; ++f) {
    t.add(std::string(finger[f]) + "1", kWrist, mcp[f]);
    for (int k = 0; k < 3; ++k)
      t.add(std::string(finger[f]) + std::to_string(k + 2), kFinger[f] + k, V(drift[f] * (k < 2), len[f][k], 0));
  }
  return t;
}

inline std::vector<CapsuleDef> capsules() {
  using V = Eigen::Vector3d;
  std::vector<CapsuleDef> c = {
      CapsuleDef{kWrist, V(0, -0.03, 0), kWrist, V(0, 0, 0), 0.016},              // wrist / forearm end
      CapsuleDef{kWrist, V(-0.02, 0.015, 0), kWrist, V(0.02, 0.015, 0), 0.016},   // heel of the palm
      CapsuleDef{kWrist, V(-0.026, 0.05, 0), kWrist, V(0.022, 0.05, 0), 0.014},   // mid palm
      bone(kFinger[0], kFinger[3], 0.012),                                        // knuckles
      bone(kWrist, kThumb, 0.016), bone(kThumb, kThumb + 1, 0.013), bone(kThumb + 1, kThumb + 2, 0.011),
      bone(kThumb + 2, kThumb + 3, 0.0095),
  };
  const double r[4][3] = {{0.0100, 0.0090, 0.0080}, {0.0105, 0.0095, 0.0085}, {0.0100, 0.0090, 0.0080}, {0.0090, 0.0080, 0.0072}};
  for (int f = 0; f < 4; ++f) {
    c.push_back(bone(kWrist, kFinger[f], f == 3 ? 0.012 : 0.013));  // palm ray
    for (int k = 0; k < 3; ++k) c.push_back(bone(kFinger[f] + k, kFinger[f] + k + 1, r[f][k]));
  }
  return c;
}

// Per-finger flexion (MCP, PIP, DIP; radians, +x rotation curls toward the palm) and spread (about z),
// thumb opposition (about z) and flexion (about the axis across the thumb), wrist frame.
struct HandPose {
  double flex[4][3] = {};
  double spread[4] = {};
  double thumb_opp = 0, thumb_flex[3] = {};
  Eigen::Matrix3d wrist_R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d wrist_p = Eigen::Vector3d::Zero();
};

constexpr double kSpread[4] = {0.10, 0.02, -0.06, -0.14};

inline HandPose grasp(double t, const MotionJitter& j) {
  HandPose h;
  const double w = 2 * kPi / 1.4, g = std::min(1.0, j.amp * (0.5 - 0.5 * std::cos(w * t)));
  for (int f = 0; f < 4; ++f) {
    h.flex[f][0] = 1.45 * g;
    h.flex[f][1] = 1.7 * g;
    h.flex[f][2] = 1.1 * g;
    h.spread[f] = kSpread[f] * (1 - g);
  }
  h.thumb_opp = 0.55 * g;
  h.thumb_flex[0] = 0.35 * g;
  h.thumb_flex[1] = 0.6 * g;
  h.thumb_flex[2] = 0.9 * g;
  h.wrist_R = ry(j.heading) * rx(0.35 * std::sin(0.5 * w * t)) * rz(0.3 * std::sin(0.3 * w * t));
  h.wrist_p = j.start + Eigen::Vector3d(0.04 * std::sin(0.7 * w * t), 0.03 * std::sin(0.5 * w * t), 0);
  return h;
}

inline HandPose count(double t, const MotionJitter& j) {
  HandPose h;
  const double U = 0.5, tau = frac(t / (6 * U)) * 6 * U;  // one finger per U seconds, then all close
  auto open = [&](int k) { return smoothstep((tau - k * U) / (0.9 * U)) * (1 - smoothstep((tau - 5.0 * U) / (0.9 * U))); };
  for (int f = 0; f < 4; ++f) {
    const double c = 1 - open(f);
    h.flex[f][0] = 1.5 * c;
    h.flex[f][1] = 1.7 * c;
    h.flex[f][2] = 1.0 * c;
    h.spread[f] = kSpread[f] * (1 - c);
  }
  const double c = 1 - open(4);
  h.thumb_opp = 0.7 * c;
  h.thumb_flex[0] = 0.4 * c;
  h.thumb_flex[1] = 0.7 * c;
  h.thumb_flex[2] = 0.8 * c;
  h.wrist_R = ry(j.heading + 0.4 * j.amp * std::sin(0.4 * t)) * rx(0.2 * std::sin(0.7 * t));
  h.wrist_p = j.start + Eigen::Vector3d(0.02 * std::sin(0.5 * t), 0.02 * std::sin(0.3 * t), 0);
  return h;
}

inline HandPose wave(double t, const MotionJitter& j) {
  HandPose h;
  const double w = 2 * kPi / 1.0;
  for (int f = 0; f < 4; ++f) {
    const double m = j.amp * (0.3 + 0.3 * std::sin(w * t - 0.9 * f));
    h.flex[f][0] = m;
    h.flex[f][1] = 0.7 * m;
    h.flex[f][2] = 0.45 * m;
    h.spread[f] = kSpread[f] * (1 + 0.6 * std::sin(w * t));
  }
  h.thumb_opp = 0.2 + 0.2 * std::sin(w * t);
  h.thumb_flex[1] = 0.2 + 0.2 * std::sin(w * t - 1);
  h.wrist_R = ry(j.heading) * rz(0.6 * j.amp * std::sin(w * t)) * rx(0.25 * std::sin(2 * w * t));
  h.wrist_p = j.start + Eigen::Vector3d(0.05 * std::sin(w * t), 0.02 * std::sin(2 * w * t), 0);
  return h;
}

}  // namespace hand_detail

inline BodyInstance make_hand(const std::string& motion, Rng& rng) {
  using namespace hand_detail;
  HandPose (*fn)(double, const MotionJitter&) =
      motion == "grasp" ? grasp : motion == "count" ? count : motion == "wave" ? wave : nullptr;
  MARIONETTE_CHECK(fn != nullptr, "synthesize: hand has no motion '", motion, "' (hand motions: grasp, count, wave)");
  const MotionJitter jit(rng, motion == "count" ? 3.0 : motion == "grasp" ? 1.4 : 1.0);
  const Tree t = tree();
  const std::vector<CapsuleDef> defs = capsules();
  // The thumb flexes about the axis across it (its direction x the palm normal).
  const Eigen::Vector3d thumb_axis = t.offsets[kThumb + 1].normalized().cross(Eigen::Vector3d::UnitZ()).normalized();
  BodyInstance b;
  b.names = t.names;
  b.parents = t.parents;
  const double dt = b.frame_time;
  b.frame = [t, defs, jit, fn, dt, thumb_axis](int frame, std::vector<Capsule>& caps, std::vector<Eigen::Vector3d>& joints) {
    const HandPose h = fn(jit.t0 + frame * dt, jit);
    std::vector<Eigen::Matrix3d> L(kJoints, Eigen::Matrix3d::Identity());
    L[kWrist] = h.wrist_R;
    for (int f = 0; f < 4; ++f) {
      L[std::size_t(kFinger[f])] = rz(h.spread[f]) * rx(h.flex[f][0]);
      L[std::size_t(kFinger[f] + 1)] = rx(h.flex[f][1]);
      L[std::size_t(kFinger[f] + 2)] = rx(h.flex[f][2]);
    }
    L[kThumb] = rz(h.thumb_opp) * Eigen::AngleAxisd(h.thumb_flex[0], thumb_axis).toRotationMatrix();
    L[kThumb + 1] = Eigen::AngleAxisd(h.thumb_flex[1], thumb_axis).toRotationMatrix();
    L[kThumb + 2] = Eigen::AngleAxisd(h.thumb_flex[2], thumb_axis).toRotationMatrix();
    const Pose pose = forward(t, h.wrist_p, L);
    place(defs, pose, caps);
    joints = pose.p;
  };
  return b;
}

}  // namespace synth
}  // namespace marionette
