// marionette/data/synth/robot.hpp: a 7-joint arm with a parallel gripper, after the Franka Emika Panda
// (the paper's "Panda" data: CoppeliaSim clips with link centroids as ground truth, spec 1.1).
//
// Kinematics: Franka's published modified Denavit-Hartenberg parameters (Craig's convention,
// T_i = RotX(alpha_i) TransX(a_i) RotZ(q_i) TransZ(d_i)), flange 0.107 m past joint 7, hand rotated
// -45 degrees about the flange axis, two prismatic fingers 0.0584 m out. The arm's z-up frame is turned
// y-up, and its base rides on a slowly moving platform (global translation and yaw).
// Geometry: capsules per link (joint housings, link bodies, palm, fingers), sized like the real arm.
// Ground truth: 11 link centroids (area-weighted capsule centres) named panda_link0..7, panda_hand,
// panda_leftfinger, panda_rightfinger, in a chain with both fingers under the hand.
//
// Motions: "wave" (all joints oscillate), "reach" (out to a seeded target and back, the gripper closing
// at the far end), "grip" (down to a grasp, close, lift, with the wrist turning).
#pragma once
#include "body.hpp"

namespace marionette {
namespace synth {

inline std::vector<std::string> robot_motions() { return {"wave", "reach", "grip"}; }

namespace robot_detail {

struct Dh {
  double a, d, alpha;
};
// Franka Emika Panda, modified DH (Franka documentation, "Robot and interface specifications").
constexpr Dh kPanda[7] = {{0, 0.333, 0},      {0, 0, -kPi / 2},      {0, 0.316, kPi / 2}, {0.0825, 0, kPi / 2},
                          {-0.0825, 0.384, -kPi / 2}, {0, 0, kPi / 2}, {0.088, 0, kPi / 2}};
constexpr double kFlange = 0.107, kFingerOut = 0.0584;
constexpr int kLinks = 11;  // link0..7, hand, left finger, right finger

struct LinkCapsule {
  int link;
  Eigen::Vector3d a, b;
  double r;
};

// Capsules in each link's own frame.
inline std::vector<LinkCapsule> geometry() {
  using V = Eigen::Vector3d;
  return {
      {0, V(-0.07, 0, 0.05), V(0.02, 0, 0.07), 0.07},        // base
      {1, V(0, 0, -0.19), V(0, 0, -0.0), 0.06},             // column up to joint 2
      {2, V(0, 0, -0.06), V(0, 0, 0.06), 0.06},             // joint-2 housing (horizontal)
      {2, V(0, 0, 0), V(0, -0.2, 0), 0.055},                // lower upper arm
      {3, V(0, 0, -0.12), V(0, 0, 0), 0.055},               // upper upper arm along joint 3's axis
      {3, V(0, 0, 0), V(0.0825, 0, 0), 0.055},              // elbow offset
      {4, V(0, 0, -0.06), V(0, 0, 0.06), 0.058},            // joint-4 housing (elbow)
      {4, V(0, 0, 0), V(-0.0825, 0, 0), 0.052},             // back to the forearm line
      {4, V(-0.0825, 0, 0), V(-0.0825, 0.1, 0), 0.052},     // forearm start
      {5, V(0, 0, -0.27), V(0, 0, -0.04), 0.05},            // forearm along joint 5's axis
      {6, V(0, 0, -0.055), V(0, 0, 0.055), 0.052},          // wrist housing
      {6, V(0, 0, 0), V(0.088, 0, 0), 0.045},               // wrist offset
      {7, V(0, 0, -0.04), V(0, 0, 0.08), 0.045},            // joint-7 housing up to the flange
      {8, V(0, 0, 0), V(0, 0, 0.02), 0.04},                 // hand stub
      {8, V(0, -0.075, 0.035), V(0, 0.075, 0.035), 0.028},  // palm bar across the finger travel
      {9, V(0, 0, 0.012), V(0, 0, 0.05), 0.011},            // left finger
      {10, V(0, 0, 0.012), V(0, 0, 0.05), 0.011},           // right finger
  };
}

inline Eigen::Isometry3d dh(const Dh& p, double q) {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.rotate(Eigen::AngleAxisd(p.alpha, Eigen::Vector3d::UnitX()));
  T.translate(Eigen::Vector3d(p.a, 0, 0));
  T.rotate(Eigen::AngleAxisd(q, Eigen::Vector3d::UnitZ()));
  T.translate(Eigen::Vector3d(0, 0, p.d));
  return T;
}

// Joint angles (7) and finger opening (0..0.04 m each) at time t.
struct Config {
  double q[7];
  double finger;
};

}  // namespace robot_detail

inline BodyInstance make_robot(const std::string& motion, Rng& rng) {
  using namespace robot_detail;
  MARIONETTE_CHECK(motion == "wave" || motion == "reach" || motion == "grip", "synthesize: robot has no motion '", motion,
                   "' (robot motions: wave, reach, grip)");
  const double period = motion == "wave" ? 1.6 : motion == "reach" ? 2.0 : 2.2;
  const MotionJitter jit(rng, period);
  double phase[7], target[7];
  for (double& p : phase) p = rng.uniform(0, 2 * kPi);
  const double lo[7] = {-1.2, 0.2, -0.6, -1.4, -1.0, 2.0, -1.0}, hi[7] = {1.2, 0.6, 0.6, -0.9, 1.0, 2.6, 1.0};
  for (int i = 0; i < 7; ++i) target[i] = rng.uniform(lo[i], hi[i]);
  const double ready[7] = {0, -0.6, 0, -2.2, 0, 1.6, 0.8};
  const double base_phase = rng.uniform(0, 2 * kPi);

  auto config = [=](double t) {
    Config c{};
    const double A = jit.amp, w = 2 * kPi / period;
    if (motion == "wave") {
      const double amp[7] = {0.9, 0.35, 0.4, 0.45, 0.8, 0.5, 1.2}, freq[7] = {1, 1, 0.7, 1.3, 1.1, 1.5, 0.9};
      for (int i = 0; i < 7; ++i) c.q[i] = ready[i] + A * amp[i] * std::sin(freq[i] * w * t + phase[i]);
      c.finger = 0.02 + 0.018 * std::sin(2 * w * t + phase[0]);
    } else if (motion == "reach") {
      const double s = 0.5 - 0.5 * std::cos(w * t);  // 0 at ready, 1 at the target
      for (int i = 0; i < 7; ++i) c.q[i] = ready[i] + A * s * (target[i] - ready[i]) + 0.1 * std::sin(w * t + phase[i]);
      c.finger = 0.04 * (1 - smoothstep((s - 0.6) / 0.35));
    } else {  // grip
      const double s = frac(t / period);
      const double down = smoothstep(s / 0.3) * (1 - smoothstep((s - 0.6) / 0.3));  // lower, hold, lift
      const double closed = smoothstep((s - 0.3) / 0.12) * (1 - smoothstep((s - 0.85) / 0.1));
      const double d[7] = {0.25 * std::sin(w * t + phase[0]), 0.55, 0.2 * std::sin(w * t + phase[2]), 0.65, 0,
                           0.45, 0};
      for (int i = 0; i < 7; ++i) c.q[i] = ready[i] + A * (i == 0 || i == 2 ? d[i] : down * d[i]);
      c.q[4] = 0.3 * std::sin(w * t + phase[4]);
      c.q[6] = ready[6] + 1.2 * std::sin(w * t + phase[6]);
      c.finger = 0.04 * (1 - closed);
    }
    c.finger = std::clamp(c.finger, 0.0, 0.04);
    return c;
  };

  const std::vector<LinkCapsule> geo = geometry();
  BodyInstance b;
  b.names = {"panda_link0", "panda_link1", "panda_link2", "panda_link3", "panda_link4", "panda_link5",
             "panda_link6", "panda_link7", "panda_hand", "panda_leftfinger", "panda_rightfinger"};
  b.parents = {-1, 0, 1, 2, 3, 4, 5, 6, 7, 8, 8};
  const double dt = b.frame_time;
  b.frame = [=](int frame, std::vector<Capsule>& caps, std::vector<Eigen::Vector3d>& joints) {
    const double t = jit.t0 + frame * dt;
    const Config c = config(t);
    Eigen::Isometry3d F[kLinks];
    // Base: on a platform that drifts and turns slowly; the arm's z axis becomes the world's y axis.
    Eigen::Isometry3d base = Eigen::Isometry3d::Identity();
    base.translate(Eigen::Vector3d(jit.start.x() + 0.25 * std::sin(0.5 * t + base_phase), 0,
                                   jit.start.z() + 0.15 * std::sin(0.35 * t)));
    base.rotate(Eigen::AngleAxisd(jit.heading + 0.3 * std::sin(0.4 * t + base_phase), Eigen::Vector3d::UnitY()));
    base.rotate(Eigen::AngleAxisd(-kPi / 2, Eigen::Vector3d::UnitX()));
    F[0] = base;
    for (int i = 0; i < 7; ++i) F[i + 1] = F[i] * dh(kPanda[i], c.q[i]);
    F[8] = F[7] * Eigen::Translation3d(0, 0, kFlange) * Eigen::AngleAxisd(-kPi / 4, Eigen::Vector3d::UnitZ());
    // Finger pads meet at finger = 0; the finger bodies sit 12 mm further out.
    F[9] = F[8] * Eigen::Translation3d(0, c.finger + 0.012, kFingerOut);
    F[10] = F[8] * Eigen::Translation3d(0, -c.finger - 0.012, kFingerOut);
    caps.clear();
    std::vector<Eigen::Vector3d> sum(kLinks, Eigen::Vector3d::Zero());
    std::vector<double> area(kLinks, 0.0);
    for (const LinkCapsule& g : geo) {
      const Capsule cap{F[g.link] * g.a, F[g.link] * g.b, g.r};
      caps.push_back(cap);
      const double A = 2 * kPi * g.r * (g.b - g.a).norm() + 4 * kPi * g.r * g.r;
      sum[std::size_t(g.link)] += A * 0.5 * (cap.a + cap.b);
      area[std::size_t(g.link)] += A;
    }
    joints.resize(kLinks);
    for (int l = 0; l < kLinks; ++l) joints[std::size_t(l)] = sum[std::size_t(l)] / area[std::size_t(l)];
  };
  return b;
}

}  // namespace synth
}  // namespace marionette
