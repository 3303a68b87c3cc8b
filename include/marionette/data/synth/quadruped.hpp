// marionette/data/synth/quadruped.hpp: a capsule dog (about 0.6 m at the shoulder, 1.2 m snout to tail
// tip), the stand-in for the paper's DeformingThings4D "Animals" data.
//
// 25 joints: Pelvis (root), Spine, Chest, Neck, Head, Snout, Tail1-3, and for each of the four legs
// (FrontLeft, FrontRight, HindLeft, HindRight) Shoulder/Hip, Elbow/Knee, Wrist/Hock, Paw.
//
// Motions: "walk" (lateral-sequence gait, hind-left, fore-left, hind-right, fore-right a quarter cycle
// apart, 1 s cycle, 0.8 m/s), "trot" (diagonal pairs, 0.6 s cycle, 1.6 m/s), "play" (standing play bows
// with a head shake and a wagging tail, turning in place). Walk and trot follow a slowly turning path;
// the spine sways, the head bobs and the tail wags throughout.
#pragma once
#include "body.hpp"

namespace marionette {
namespace synth {

inline std::vector<std::string> quadruped_motions() { return {"walk", "trot", "play"}; }

namespace quadruped_detail {

enum Joint : int { Pelvis, Spine, Chest, Neck, Head, Snout, Tail1, Tail2, Tail3, kLegs };
constexpr int kJoints = kLegs + 16;
// First joint of each leg: front left, front right, hind left, hind right.
constexpr int leg(int l) { return kLegs + 4 * l; }

inline Tree tree() {
  using V = Eigen::Vector3d;
  Tree t;
  t.add("Pelvis", -1, V::Zero());
  t.add("Spine", Pelvis, V(0, 0.02, 0.18));
  t.add("Chest", Spine, V(0, 0.0, 0.2));
  t.add("Neck", Chest, V(0, 0.1, 0.12));
  t.add("Head", Neck, V(0, 0.14, 0.1));
  t.add("Snout", Head, V(0, -0.03, 0.13));
  t.add("Tail1", Pelvis, V(0, 0.03, -0.12));
  t.add("Tail2", Tail1, V(0, -0.02, -0.13));
  t.add("Tail3", Tail2, V(0, -0.03, -0.12));
  const char* side[2] = {"Left", "Right"};
  for (int s = 0; s < 2; ++s) {
    const double x = s == 0 ? 1 : -1;
    const std::string f = std::string("Front") + side[s];
    const int sh = t.add(f + "Shoulder", Chest, V(0.09 * x, -0.06, 0.04));
    const int el = t.add(f + "Elbow", sh, V(0, -0.19, -0.02));
    const int wr = t.add(f + "Wrist", el, V(0, -0.2, 0.01));
    t.add(f + "Paw", wr, V(0, -0.07, 0.04));
  }
  for (int s = 0; s < 2; ++s) {
    const double x = s == 0 ? 1 : -1;
    const std::string h = std::string("Hind") + side[s];
    const int hp = t.add(h + "Hip", Pelvis, V(0.08 * x, -0.04, -0.02));
    const int kn = t.add(h + "Knee", hp, V(0, -0.2, 0.06));
    const int ho = t.add(h + "Hock", kn, V(0, -0.18, -0.08));
    t.add(h + "Paw", ho, V(0, -0.09, 0.04));
  }
  return t;
}

inline std::vector<CapsuleDef> capsules(const Tree& t) {
  using V = Eigen::Vector3d;
  const std::vector<Eigen::Vector3d> rest = rest_positions(t);
  std::vector<CapsuleDef> c = {
      bone(Pelvis, Spine, 0.085),
      bone(Spine, Chest, 0.09),
      CapsuleDef{Chest, V(0, 0, 0), Chest, V(0, -0.01, 0.07), 0.095},   // chest
      CapsuleDef{Pelvis, V(0, 0, 0), Pelvis, V(0, -0.01, -0.06), 0.08}, // rump
      bone(Chest, Neck, 0.065),
      bone(Neck, Head, 0.055),
      CapsuleDef{Head, V(0, 0.01, -0.03), Head, V(0, 0, 0.03), 0.07},   // skull
      bone(Head, Snout, 0.04),
      CapsuleDef{Head, V(0.04, 0.05, -0.02), Head, V(0.05, 0.1, -0.03), 0.015},   // ears
      CapsuleDef{Head, V(-0.04, 0.05, -0.02), Head, V(-0.05, 0.1, -0.03), 0.015},
      bone(Pelvis, Tail1, 0.03),
      bone(Tail1, Tail2, 0.025),
      bone(Tail2, Tail3, 0.02),
      extend(rest, t.parents, Tail3, 0, 0.08, 0.015),
  };
  for (int l = 0; l < 4; ++l) {
    const int a = leg(l);
    const bool front = l < 2;
    c.push_back(bone(a, a + 1, front ? 0.045 : 0.055));
    c.push_back(bone(a + 1, a + 2, front ? 0.032 : 0.035));
    c.push_back(bone(a + 2, a + 3, front ? 0.027 : 0.028));
    c.push_back(CapsuleDef{a + 3, V(0, 0, 0), a + 3, V(0, 0, 0.02), 0.03});  // paw
  }
  return c;
}

struct Gait {
  double period, speed, stride, lift;
  double phase[4];  // per leg (FL, FR, HL, HR), in cycles
};

}  // namespace quadruped_detail

inline BodyInstance make_quadruped(const std::string& motion, Rng& rng) {
  using namespace quadruped_detail;
  MARIONETTE_CHECK(motion == "walk" || motion == "trot" || motion == "play", "synthesize: quadruped has no motion '",
                   motion, "' (quadruped motions: walk, trot, play)");
  const Gait gait = motion == "walk"   ? Gait{1.0, 0.8, 0.4, 0.9, {0.25, 0.75, 0.0, 0.5}}
                    : motion == "trot" ? Gait{0.6, 1.6, 0.5, 1.0, {0.0, 0.5, 0.5, 0.0}}
                                       : Gait{2.0, 0.0, 0.0, 0.0, {0, 0, 0, 0}};
  const bool play = motion == "play";
  const MotionJitter jit(rng, gait.period);
  const Tree t = tree();
  const std::vector<CapsuleDef> defs = capsules(t);
  BodyInstance b;
  b.names = t.names;
  b.parents = t.parents;
  const double dt = b.frame_time;
  b.frame = [t, defs, jit, gait, play, dt](int frame, std::vector<Capsule>& caps, std::vector<Eigen::Vector3d>& joints) {
    const double time = jit.t0 + frame * dt, A = jit.amp, phi = 2 * kPi * time / gait.period;
    std::vector<Eigen::Matrix3d> L(kJoints, Eigen::Matrix3d::Identity());
    Eigen::Vector3d root = jit.start;
    const double wag = 2 * kPi * time / 0.5;
    L[Tail1] = rx(0.35) * ry((play ? 0.5 : 0.35) * std::sin(wag));
    L[Tail2] = ry(0.3 * std::sin(wag - 0.8));
    L[Tail3] = ry(0.25 * std::sin(wag - 1.6));
    if (!play) {
      // Rx(-a) swings a leg forward; each leg lifts (knee/elbow and wrist/hock fold) while it swings forward.
      for (int l = 0; l < 4; ++l) {
        const double psi = phi + 2 * kPi * gait.phase[l];
        const double lift = std::pow(std::max(0.0, std::cos(psi)), 2) * gait.lift * A;
        const int a = leg(l);
        L[std::size_t(a)] = rx(-A * gait.stride * std::sin(psi));
        if (l < 2) {
          L[std::size_t(a + 1)] = rx(-0.5 * lift);
          L[std::size_t(a + 2)] = rx(1.0 * lift);
        } else {
          L[std::size_t(a + 1)] = rx(0.6 * lift);
          L[std::size_t(a + 2)] = rx(-0.8 * lift);
        }
      }
      L[Spine] = ry(0.08 * std::sin(phi));
      L[Chest] = ry(-0.08 * std::sin(phi));
      L[Neck] = rx(0.08 * std::sin(2 * phi));
      L[Head] = ry(0.3 * std::sin(0.4 * time));
      const double w = 0.2, h = jit.heading + w * time, v = gait.speed * A;
      root += (v / w) * Eigen::Vector3d(std::cos(jit.heading) - std::cos(h), 0, std::sin(h) - std::sin(jit.heading));
      root.y() = 0.55 + 0.015 * std::cos(2 * phi);
      L[Pelvis] = ry(h) * rx(0.03 * std::sin(2 * phi)) * rz(0.03 * std::sin(phi));
    } else {
      // Play bow: the chest drops between the front legs, which reach forward; the head shakes.
      const double bow = A * (0.5 - 0.5 * std::cos(phi));
      for (int l = 0; l < 2; ++l) {
        const int a = leg(l);
        L[std::size_t(a)] = rx(-0.9 * bow);
        L[std::size_t(a + 1)] = rx(-0.4 * bow);
        L[std::size_t(a + 2)] = rx(0.5 * bow);
      }
      for (int l = 2; l < 4; ++l) L[std::size_t(leg(l))] = rx(0.25 * bow);
      L[Spine] = rx(0.25 * bow);
      L[Chest] = rx(0.1 * bow);
      L[Neck] = rx(-0.4 * bow);
      L[Head] = ry(0.5 * std::sin(2 * kPi * time / 0.5)) * rx(0.2 * bow);
      root.y() = 0.55 - 0.05 * bow;
      L[Pelvis] = ry(jit.heading + 0.5 * std::sin(0.5 * time)) * rx(0.3 * bow);
    }
    const Pose pose = forward(t, root, L);
    place(defs, pose, caps);
    joints = pose.p;
  };
  return b;
}

}  // namespace synth
}  // namespace marionette
