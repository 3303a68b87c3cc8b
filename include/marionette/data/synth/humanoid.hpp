// marionette/data/synth/humanoid.hpp: a capsule humanoid on a 21-joint CMU-like skeleton.
//
// Joints (CMU names; the CMU rig's zero-length helper joints LHipJoint, LowerBack, Neck and the finger
// joints are left out, so no two GT joints coincide):
//   Hips; Left/Right UpLeg, Leg, Foot, ToeBase; Spine, Spine1, Neck, Head;
//   Left/Right Shoulder (the clavicle's midpoint), Arm, ForeArm, Hand.
// Rest pose: standing, arms hanging, 1.69 m from sole to the top of the head, facing +z, left = +x.
// Surface: capsules for pelvis, two spine segments, chest, neck, head, clavicles, upper/lower arms,
// hands, thighs, shins, feet, heels and toes.
//
// Motions:
//   "walk"         a gait cycle of 1.1 s at 1.2 m/s along a slowly turning path
//   "dance"        arms raised and swinging, hip sway, knee bounce, a kick, the body spinning
//   "jump"         every 1.6 s: crouch, jump forward with arms swinging up and a 35-degree turn, land
//   "mocap_01_01"  CMU subject 1 trial 1 (forward jumps, turn around), from the cgspeed BVH conversion
//   "mocap_01_03"  CMU subject 1 trial 3 (playground climbing)
//   "mocap_boxing" assimp's Boxing_Toes.bvh (a different rig, mapped onto the same 21 joints)
//   "bvh:FILE"     any BVH file of a human rig: its joints found by name (CMU, Mixamo, Motion Builder,
//                  Daz / Poser, SMPL and Blender naming; auto_rig), its units guessed from its leg length
//                  (auto_units); "bvh@cm:FILE" (m, cm, mm, inch, cmu) gives the units instead
// The mocap motions read the BVH files of Debian's assimp-testmodels from /usr/share/assimp/models/BVH/
// (or from the folder in the MARIONETTE_BVH_DIR environment variable), take every k-th frame for about
// 30 fps, start at a seeded frame, and build the same capsule body on the file's own proportions, so
// the ground truth is the mocap skeleton itself.
#pragma once
#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <memory>

#include "../../io/bvh.hpp"
#include "body.hpp"

namespace marionette {
namespace synth {

inline std::vector<std::string> humanoid_motions() {
  return {"walk", "dance", "jump", "mocap_01_01", "mocap_01_03", "mocap_boxing"};
}

namespace humanoid_detail {

enum Joint : int {
  Hips, LeftUpLeg, LeftLeg, LeftFoot, LeftToeBase, RightUpLeg, RightLeg, RightFoot, RightToeBase, Spine, Spine1, Neck,
  Head, LeftShoulder, LeftArm, LeftForeArm, LeftHand, RightShoulder, RightArm, RightForeArm, RightHand, kJoints
};
inline const std::vector<std::string>& names() {
  static const std::vector<std::string> n = {
      "Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RightUpLeg", "RightLeg", "RightFoot",
      "RightToeBase", "Spine", "Spine1", "Neck", "Head", "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
      "RightShoulder", "RightArm", "RightForeArm", "RightHand"};
  return n;
}
inline const std::vector<int>& parents() {
  static const std::vector<int> p = {-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 10, 13, 14, 15, 10, 17, 18, 19};
  return p;
}

inline Tree procedural_tree() {
  Tree t;
  const std::vector<int>& par = parents();
  using V = Eigen::Vector3d;
  const V off[kJoints] = {
      V(0, 0, 0),                                                                           // Hips (root)
      V(0.09, -0.07, 0), V(0, -0.42, 0.01), V(0, -0.39, -0.02), V(0, -0.035, 0.13),        // left leg
      V(-0.09, -0.07, 0), V(0, -0.42, 0.01), V(0, -0.39, -0.02), V(0, -0.035, 0.13),       // right leg
      V(0, 0.12, -0.01), V(0, 0.16, 0), V(0, 0.17, 0), V(0, 0.09, 0.02),                   // spine, neck, head
      V(0.05, 0.13, 0), V(0.14, 0, 0), V(0, -0.28, 0), V(0, -0.25, 0),                     // left arm
      V(-0.05, 0.13, 0), V(-0.14, 0, 0), V(0, -0.28, 0), V(0, -0.25, 0)};                  // right arm
  for (int j = 0; j < kJoints; ++j) t.add(names()[std::size_t(j)], par[std::size_t(j)], off[j]);
  return t;
}

// The capsule body on a skeleton with the given rest positions (so that the mocap rigs' own proportions
// can be used); local offsets are in the joints' rest frames, which are world-aligned.
inline std::vector<CapsuleDef> capsules(const std::vector<Eigen::Vector3d>& rest) {
  const std::vector<int>& par = parents();
  using V = Eigen::Vector3d;
  const double chest_up = 0.4 * (rest[Neck] - rest[Spine1]).norm();
  std::vector<CapsuleDef> c = {
      bone(LeftUpLeg, RightUpLeg, 0.10),                                       // pelvis
      bone(Hips, Spine, 0.11),
      bone(Spine, Spine1, 0.11),
      CapsuleDef{Spine1, V(-0.06, chest_up, 0), Spine1, V(0.06, chest_up, 0), 0.105},  // chest
      bone(Spine1, Neck, 0.065),
      bone(Neck, Head, 0.05),
      extend(rest, par, Head, 0.05, 0.11, 0.09, V(0, 0, 0.015)),               // skull
      bone(LeftShoulder, RightShoulder, 0.06),
  };
  for (int side = 0; side < 2; ++side) {
    const int o = side == 0 ? 0 : RightShoulder - LeftShoulder, l = side == 0 ? 0 : RightUpLeg - LeftUpLeg;
    c.push_back(bone(LeftShoulder + o, LeftArm + o, 0.055));
    c.push_back(bone(LeftArm + o, LeftForeArm + o, 0.047));
    c.push_back(bone(LeftForeArm + o, LeftHand + o, 0.038));
    c.push_back(extend(rest, par, LeftHand + o, 0.0, 0.09, 0.036));          // hand
    c.push_back(bone(LeftUpLeg + l, LeftLeg + l, 0.075));
    c.push_back(bone(LeftLeg + l, LeftFoot + l, 0.052));
    c.push_back(bone(LeftFoot + l, LeftToeBase + l, 0.042));
    c.push_back(CapsuleDef{LeftFoot + l, V(0, 0, 0), LeftFoot + l, V(0, -0.02, -0.045), 0.042});  // heel
    c.push_back(extend(rest, par, LeftToeBase + l, 0.0, 0.05, 0.032));       // toes
  }
  return c;
}

struct Local {
  std::vector<Eigen::Matrix3d> L = std::vector<Eigen::Matrix3d>(kJoints, Eigen::Matrix3d::Identity());
  Eigen::Vector3d root = Eigen::Vector3d::Zero();
};

// Conventions for the local rotations (rest: limbs hanging, facing +z): Rx(-a) swings a limb forward,
// Rx(+k) bends a knee, Rx(-e) bends an elbow, Rx(+b) bends the spine forward, Rz(+a) raises the left arm
// sideways (Rz(-a) the right one), Ry turns about the vertical.
inline Local walk(double t, const MotionJitter& j) {
  Local p;
  const double P = 1.1, phi = 2 * kPi * t / P, A = j.amp;
  for (int side = 0; side < 2; ++side) {
    const double s = side == 0 ? 1 : -1, psi = phi + (side == 0 ? 0 : kPi);
    const int l = side == 0 ? 0 : RightUpLeg - LeftUpLeg, o = side == 0 ? 0 : RightShoulder - LeftShoulder;
    const double hip = A * 0.45 * std::sin(psi);
    const double knee = A * (0.08 + 0.65 * std::pow(0.5 + 0.5 * std::cos(psi), 2));
    p.L[LeftUpLeg + l] = rx(-hip) * rz(s * 0.03);
    p.L[LeftLeg + l] = rx(knee);
    p.L[LeftFoot + l] = rx(-A * 0.25 * std::sin(psi - 0.6));
    p.L[LeftToeBase + l] = rx(0.2 * (0.5 - 0.5 * std::cos(psi)));
    p.L[LeftArm + o] = rz(s * 0.12) * rx(A * 0.35 * std::sin(psi));  // opposite to the same-side leg
    p.L[LeftForeArm + o] = rx(-A * (0.3 + 0.2 * (0.5 - 0.5 * std::sin(psi))));
  }
  p.L[Spine] = ry(0.08 * A * std::sin(phi)) * rx(0.05);
  p.L[Spine1] = ry(0.08 * A * std::sin(phi));
  p.L[Neck] = ry(-0.1 * std::sin(phi));
  p.L[Head] = rx(0.05 * std::sin(2 * phi));
  // A constant turn rate w along heading h(t): position = (v/w) (cos h0 - cos h, 0, sin h - sin h0).
  const double v = 1.2 * A, w = 0.25, h = j.heading + w * t;
  p.root = j.start + (v / w) * Eigen::Vector3d(std::cos(j.heading) - std::cos(h), 0, std::sin(h) - std::sin(j.heading));
  p.root.y() = 0.93 + 0.025 * std::cos(2 * phi);
  p.L[Hips] = ry(h) * ry(-0.1 * A * std::sin(phi)) * rz(0.04 * std::sin(phi));
  return p;
}

inline Local dance(double t, const MotionJitter& j) {
  Local p;
  const double P = 1.6, phi = 2 * kPi * t / P, A = j.amp;
  const double bounce = 0.5 - 0.5 * std::cos(2 * phi), kick = bump(frac(t / (2 * P)), 0.5, 0.75);
  for (int side = 0; side < 2; ++side) {
    const double s = side == 0 ? 1 : -1, psi = phi + (side == 0 ? 0 : kPi);
    const int l = side == 0 ? 0 : RightUpLeg - LeftUpLeg, o = side == 0 ? 0 : RightShoulder - LeftShoulder;
    const double k = side == 0 ? kick : 0;
    const double hip = A * 0.35 * bounce + 1.0 * k, knee = std::max(0.0, A * 0.7 * bounce - 0.5 * k);
    p.L[LeftUpLeg + l] = rz(s * 0.15 * (0.5 + 0.5 * std::sin(phi))) * rx(-hip);
    p.L[LeftLeg + l] = rx(knee);
    p.L[LeftFoot + l] = rx(-(knee - hip) * 0.8);
    p.L[LeftShoulder + o] = rz(s * 0.1 * std::sin(2 * phi));
    p.L[LeftArm + o] = rz(s * A * (1.2 + 0.5 * std::sin(psi))) * rx(-0.5 * std::sin(2 * phi));
    p.L[LeftForeArm + o] = rx(-A * (0.7 + 0.6 * std::sin(2 * phi + s)));
  }
  p.L[Spine] = rz(0.2 * A * std::sin(phi)) * ry(0.25 * std::sin(phi));
  p.L[Spine1] = rx(0.1 * std::sin(2 * phi));
  p.L[Neck] = ry(0.3 * std::sin(0.5 * phi));
  p.L[Head] = rx(0.15 * std::sin(2 * phi));
  const double h = j.heading + 0.9 * t;
  p.root = j.start + Eigen::Vector3d(0.12 * std::sin(phi), 0, 0.12 * std::sin(0.5 * phi));
  p.root.y() = 0.93 - 0.06 * bounce;
  p.L[Hips] = ry(h) * rz(0.12 * A * std::sin(phi));
  return p;
}

inline Local jump(double t, const MotionJitter& j) {
  Local p;
  const double P = 1.6, s = frac(t / P), k = std::floor(t / P), A = j.amp;
  const double crouch = bump(s, 0.0, 0.4) + 0.8 * bump(s, 0.66, 1.0), tuck = bump(s, 0.34, 0.7);
  const double height = A * 0.35 * bump(s, 0.3, 0.72);  // smooth lift-off and landing, not ballistic
  const double hip = 1.1 * crouch + 0.9 * tuck, knee = 2.0 * crouch + 1.2 * tuck;
  for (int side = 0; side < 2; ++side) {
    const double sd = side == 0 ? 1 : -1;
    const int l = side == 0 ? 0 : RightUpLeg - LeftUpLeg, o = side == 0 ? 0 : RightShoulder - LeftShoulder;
    p.L[LeftUpLeg + l] = rx(-hip) * rz(sd * 0.05);
    p.L[LeftLeg + l] = rx(knee);
    p.L[LeftFoot + l] = rx(-(knee - hip));  // feet flat while on the ground
    p.L[LeftArm + o] = rz(sd * 0.15) * rx(-A * (-0.6 * bump(s, 0.0, 0.4) + 1.9 * bump(s, 0.2, 0.85)));
    p.L[LeftForeArm + o] = rx(-(0.3 + 0.4 * tuck));
  }
  p.L[Spine] = rx(0.45 * crouch);
  p.L[Spine1] = rx(0.15 * crouch);
  p.L[Head] = rx(-0.3 * crouch);
  const double travel = 0.7 * A * (k + smoothstep((s - 0.3) / 0.45));
  p.root = j.start + travel * Eigen::Vector3d(std::sin(j.heading), 0, std::cos(j.heading));
  p.root.y() = 0.93 - 0.28 * crouch + height;
  p.L[Hips] = ry(j.heading + 0.6 * (k + smoothstep((s - 0.35) / 0.35)));
  return p;
}

// One of our joints on a BVH rig: the rig's joint, or a point part-way to one of its children.
// RigJoint::toward naming the joint's End Site rather than a child.
inline const char* const kEndSite = "<End Site>";
struct RigJoint {
  std::string joint;
  std::string toward = {};  // empty: the joint itself
  double fraction = 0;
};
struct MocapSpec {
  std::string motion;
  std::string file;  // in bvh_dir(), or a path of its own (full_path)
  double meters_per_unit;
  RigJoint map[kJoints];
  bool full_path = false;
};
inline const std::vector<MocapSpec>& mocap_specs() {
  static const std::vector<MocapSpec> s = {
      // CMU ASF lengths are in units of 1/0.45 inch.
      {"mocap_01_01", "01_01.bvh", 0.0254 / 0.45,
       {{"Hips"}, {"LeftUpLeg"}, {"LeftLeg"}, {"LeftFoot"}, {"LeftToeBase"}, {"RightUpLeg"}, {"RightLeg"},
        {"RightFoot"}, {"RightToeBase"}, {"Spine"}, {"Spine1"}, {"Neck1"}, {"Head"}, {"LeftShoulder", "LeftArm", 0.5},
        {"LeftArm"}, {"LeftForeArm"}, {"LeftHand"}, {"RightShoulder", "RightArm", 0.5}, {"RightArm"},
        {"RightForeArm"}, {"RightHand"}}},
      {"mocap_01_03", "01_03.bvh", 0.0254 / 0.45,
       {{"Hips"}, {"LeftUpLeg"}, {"LeftLeg"}, {"LeftFoot"}, {"LeftToeBase"}, {"RightUpLeg"}, {"RightLeg"},
        {"RightFoot"}, {"RightToeBase"}, {"Spine"}, {"Spine1"}, {"Neck1"}, {"Head"}, {"LeftShoulder", "LeftArm", 0.5},
        {"LeftArm"}, {"LeftForeArm"}, {"LeftHand"}, {"RightShoulder", "RightArm", 0.5}, {"RightArm"},
        {"RightForeArm"}, {"RightHand"}}},
      {"mocap_boxing", "Boxing_Toes.bvh", 0.01,  // centimetres
       {{"Hips"}, {"LeftHip"}, {"LeftKnee"}, {"LeftAnkle"}, {"LeftToes"}, {"RightHip"}, {"RightKnee"},
        {"RightAnkle"}, {"RightToes"}, {"Ab"}, {"Chest"}, {"Neck"}, {"Head"}, {"LeftCollar", "LeftShoulder", 0.5},
        {"LeftShoulder"}, {"LeftElbow"}, {"LeftWrist"}, {"RightCollar", "RightShoulder", 0.5}, {"RightShoulder"},
        {"RightElbow"}, {"RightWrist"}}},
  };
  return s;
}

inline std::string bvh_dir() {
  const char* env = std::getenv("MARIONETTE_BVH_DIR");
  return env && *env ? std::string(env) : std::string("/usr/share/assimp/models/BVH");
}

inline int rig_index(const BvhMotion& m, const std::string& name, const std::string& path) {
  for (std::size_t j = 0; j < m.joints.size(); ++j)
    if (m.joints[j].name == name) return int(j);
  fail("synthesize: ", path, " has no joint '", name, "' (not the expected rig)");
}

// Our 21 joints' world frames from a BVH frame's transforms.
inline Pose rig_pose(const std::vector<Eigen::Isometry3d>& G, const std::vector<int>& joint,
                     const std::vector<Eigen::Vector3d>& local) {
  Pose p;
  for (int j = 0; j < kJoints; ++j) {
    const Eigen::Isometry3d& g = G[std::size_t(joint[std::size_t(j)])];
    p.R.push_back(g.linear());
    p.p.push_back(g * local[std::size_t(j)]);
  }
  return p;
}

// ---- any BVH file ("bvh:PATH"): the rig's joints found by name, the units from its size ----
// A joint name as compared here: without a namespace ("mixamorig:LeftArm" -> "leftarm"), lower case, no '_',
// '-', '.' or spaces.
inline std::string rig_key(const std::string& name) {
  const std::size_t colon = name.rfind(':');
  std::string k;
  for (char c : name.substr(colon == std::string::npos ? 0 : colon + 1))
    if (c != '_' && c != '-' && c != '.' && c != ' ') k += char(std::tolower(static_cast<unsigned char>(c)));
  return k;
}

// The first of `bases` that names a joint of m not in `used` (on a side: "left"/"l" before or after the base).
// -1 if none.
inline int find_rig_joint(const BvhMotion& m, const std::vector<std::string>& bases, const char* side,
                          const std::vector<int>& used = {}) {
  const std::string s = side ? side : "";
  for (const std::string& b : bases) {
    std::vector<std::string> forms;
    if (s.empty()) forms = {b};
    else forms = {s + b, std::string(1, s[0]) + b, b + s, b + std::string(1, s[0])};
    for (const std::string& f : forms)
      for (std::size_t j = 0; j < m.joints.size(); ++j)
        if (rig_key(m.joints[j].name) == f && std::find(used.begin(), used.end(), int(j)) == used.end()) return int(j);
  }
  return -1;
}

// Whether joint a is b or one of b's ancestors.
inline bool rig_above(const BvhMotion& m, int a, int b) {
  for (; b >= 0; b = m.joints[std::size_t(b)].parent)
    if (b == a) return true;
  return false;
}

// Our 21 joints on a rig of the usual naming schemes: CMU (LeftUpLeg, LeftLeg, LeftFoot, LeftToeBase,
// Spine1, LeftShoulder/LeftArm, LeftForeArm, LeftHand), Mixamo (the same with a "mixamorig:" namespace),
// Motion Builder style (LeftHip, LeftKnee, LeftAnkle, LeftToes, Ab, Chest, LeftCollar/LeftShoulder,
// LeftElbow, LeftWrist), Daz / Poser (hip, lThigh, lShin, lFoot, abdomen, chest, lCollar, lShldr, lForeArm,
// lHand), SMPL (L_Hip, L_Knee, L_Ankle, L_Foot, L_Shoulder, L_Elbow, L_Wrist), Blender (thigh.L, shin.L,
// foot.L, toe.L, upper_arm.L, forearm.L, hand.L), and L/R, _L/_R variants. Then the chains are made whole:
// a limb's upper joint is the knee's (elbow's) parent when the name picked a joint off the chain (a pelvis
// helper "Hip_L", a clavicle named "Shoulder"); the chest (Spine1) is the joint both clavicles hang from
// (Mixamo's Spine2, CMU's Spine1), and the clavicle joint (LeftShoulder here) is the midpoint of the arm joint
// and its parent, as for the built-in mocap motions. Where a rig has no toe joint, the foot's End Site stands
// for it. Throws, naming the file, the joints it cannot find and the file's joints.
inline std::vector<RigJoint> auto_rig(const BvhMotion& m, const std::string& path) {
  using B = std::vector<std::string>;
  std::vector<int> at(kJoints, -1);  // the rig's joint index of each of ours
  const auto find = [&](int ours, const B& bases, const char* side = nullptr) {
    at[std::size_t(ours)] = find_rig_joint(m, bases, side, at);
  };
  find(Hips, {"hips", "hip", "pelvis", "root"});
  find(Spine, {"spine", "abdomen", "ab", "spine0", "spine01", "lowerback", "spine1"});  // SMPL: Spine1..3
  find(Neck, {"neck1", "neck", "neck01"});
  find(Head, {"head"});
  // Most specific names first: "ankle" before "foot" (SMPL's L_Foot is the toe), "thigh" before "hip" (a
  // pelvis helper), "wrist" before "hand" (SMPL's L_Hand is the knuckles).
  for (const char* sd : {"left", "right"}) {
    const int o = sd[0] == 'l' ? 0 : RightUpLeg - LeftUpLeg, a = sd[0] == 'l' ? 0 : RightArm - LeftArm;
    find(LeftUpLeg + o, {"upleg", "thigh", "upperleg", "hip"}, sd);
    find(LeftLeg + o, {"knee", "shin", "lowerleg", "calf", "leg"}, sd);
    find(LeftFoot + o, {"ankle", "foot"}, sd);
    find(LeftToeBase + o, {"toebase", "toes", "toe", "ball", "foot"}, sd);
    find(LeftArm + a, {"upperarm", "uparm", "arm", "shldr", "shoulder"}, sd);
    find(LeftForeArm + a, {"forearm", "elbow", "lowerarm"}, sd);
    find(LeftHand + a, {"wrist", "hand"}, sd);
  }
  // Whole chains: the limb's upper joint above the middle one, the middle one above the end.
  for (int o : {0, RightUpLeg - LeftUpLeg})
    if (at[std::size_t(LeftLeg + o)] >= 0 && at[std::size_t(LeftUpLeg + o)] >= 0 &&
        !rig_above(m, at[std::size_t(LeftUpLeg + o)], m.joints[std::size_t(at[std::size_t(LeftLeg + o)])].parent))
      at[std::size_t(LeftUpLeg + o)] = m.joints[std::size_t(at[std::size_t(LeftLeg + o)])].parent;
  for (int a : {0, RightArm - LeftArm})
    if (at[std::size_t(LeftForeArm + a)] >= 0 && at[std::size_t(LeftArm + a)] >= 0 &&
        m.joints[std::size_t(at[std::size_t(LeftForeArm + a)])].parent != at[std::size_t(LeftArm + a)])
      at[std::size_t(LeftArm + a)] = m.joints[std::size_t(at[std::size_t(LeftForeArm + a)])].parent;
  // The chest: where the two clavicles (the arm joints' parents) meet; else by name.
  if (at[LeftArm] >= 0 && at[RightArm] >= 0) {
    int c = m.joints[std::size_t(at[LeftArm])].parent;
    const int r = m.joints[std::size_t(at[RightArm])].parent;
    while (c >= 0 && !rig_above(m, c, r)) c = m.joints[std::size_t(c)].parent;
    if (c >= 0 && c != at[Neck] && c != at[Hips] && c != at[Spine] && c != at[LeftArm] && c != at[RightArm]) at[Spine1] = c;
  }
  if (at[Spine1] < 0) find(Spine1, {"spine1", "chest", "spine2", "upperchest", "spine02"});

  std::vector<RigJoint> rj(kJoints);
  for (int j = 0; j < kJoints; ++j)
    if (at[std::size_t(j)] >= 0) rj[std::size_t(j)].joint = m.joints[std::size_t(at[std::size_t(j)])].name;
  // Stand-ins for what some rigs leave out.
  for (int toe : {LeftToeBase, RightToeBase}) {
    const int foot = at[std::size_t(toe - 1)];
    if (at[std::size_t(toe)] < 0 && foot >= 0 && m.joints[std::size_t(foot)].has_end_site)
      rj[std::size_t(toe)] = {m.joints[std::size_t(foot)].name, kEndSite, 1.0};
  }
  if (at[Spine1] < 0 && at[Spine] >= 0 && at[Neck] >= 0 && m.joints[std::size_t(at[Neck])].parent == at[Spine])
    rj[Spine1] = {m.joints[std::size_t(at[Spine])].name, m.joints[std::size_t(at[Neck])].name, 0.5};
  std::string missing;
  for (int j = 0; j < kJoints; ++j)
    if (rj[std::size_t(j)].joint.empty() && j != LeftShoulder && j != RightShoulder)
      missing += (missing.empty() ? "" : ", ") + names()[std::size_t(j)];
  if (!missing.empty()) {
    std::string have;
    for (const BvhJoint& j : m.joints) have += (have.empty() ? "" : " ") + j.name;
    fail("synthesize: ", path, ": cannot map the rig onto the humanoid's joints: no joint for ", missing,
         " (names looked for, compared without namespace, case, '_', '-', '.' or spaces, a side as 'left'/'l' or "
         "'right'/'r' before or after: hips|hip|pelvis|root; side + upleg|thigh|upperleg|hip, "
         "knee|shin|lowerleg|calf|leg, ankle|foot, toebase|toes|toe|ball|foot; spine|abdomen|ab|spine0|spine01|lowerback|spine1; "
         "the joint both arms hang from, or spine1|chest|spine2|upperchest|spine02; neck1|neck|neck01; head; side + "
         "upperarm|uparm|arm|shldr|shoulder, forearm|elbow|lowerarm, wrist|hand). The file's joints: ", have);
  }
  for (int j = 0; j < kJoints; ++j)
    if (at[std::size_t(j)] >= 0)
      for (std::size_t k = 0; k < m.joints.size(); ++k)
        MARIONETTE_CHECK(int(k) == at[std::size_t(j)] || m.joints[k].name != rj[std::size_t(j)].joint, "synthesize: ",
                         path, ": two joints are named '", rj[std::size_t(j)].joint, "'; the humanoid's ",
                         names()[std::size_t(j)], " needs one");
  for (int a : {LeftArm, RightArm}) {
    const int p = m.joints[std::size_t(at[std::size_t(a)])].parent;
    MARIONETTE_CHECK(p >= 0, "synthesize: ", path, ": the arm joint ", rj[std::size_t(a)].joint, " has no parent");
    rj[std::size_t(a == LeftArm ? LeftShoulder : RightShoulder)] = {m.joints[std::size_t(p)].name, rj[std::size_t(a)].joint, 0.5};
  }
  return rj;
}

// A BVH file's units: meters per file unit.
struct BvhUnits {
  const char* name;
  double meters;
};
inline const std::vector<BvhUnits>& bvh_units() {
  static const std::vector<BvhUnits> u = {{"m", 1.0}, {"cm", 0.01}, {"mm", 0.001}, {"inch", 0.0254}, {"cmu", 0.0254 / 0.45}};
  return u;
}
inline double bvh_units_named(const std::string& name, const std::string& who) {
  for (const BvhUnits& u : bvh_units())
    if (name == u.name) return u.meters;
  fail(who, ": unknown BVH units '", name, "' (m, cm, mm, inch, cmu = 1/0.45 inch as in CMU's files)");
}

// The rig's rest pose: a one-frame motion with every channel zero.
inline BvhMotion bvh_rest(const BvhMotion& m) {
  BvhMotion rest = m;
  rest.frames = Eigen::MatrixXd::Zero(1, m.frames.cols());
  return rest;
}

// The rest pose's leg (hip to knee to ankle, world distances with every channel zero), in file units.
inline double rig_leg_length(const BvhMotion& m, const std::vector<RigJoint>& r, const std::string& path) {
  const std::vector<Eigen::Isometry3d> G = bvh_global_transforms(bvh_rest(m), 0);
  const auto at = [&](int ours) { return G[std::size_t(rig_index(m, r[std::size_t(ours)].joint, path))].translation(); };
  return 0.5 * ((at(LeftUpLeg) - at(LeftLeg)).norm() + (at(LeftLeg) - at(LeftFoot)).norm() +
                (at(RightUpLeg) - at(RightLeg)).norm() + (at(RightLeg) - at(RightFoot)).norm());
}

// Meters per file unit, guessed: of metres, centimetres, millimetres, inches and CMU's 1/0.45 inch, the one
// that makes the rest pose's leg closest to 0.85 m (an adult's is 0.75-0.95). The candidates are 2.2x or more
// apart, so an adult picks its units; a child's 0.5 m leg in centimetres reads as inches, and a leg more than
// 1.6x off 0.85 m in every unit stops with an error: `synth --bvh-units` sets the units instead.
inline double auto_units(const BvhMotion& m, const std::vector<RigJoint>& r, const std::string& path) {
  const double leg = rig_leg_length(m, r, path);
  double best = 1, err = 1e300;
  for (const BvhUnits& u : bvh_units()) {
    const double e = std::abs(std::log(std::max(leg * u.meters, 1e-300) / 0.85));
    if (e < err) err = e, best = u.meters;
  }
  MARIONETTE_CHECK(err < std::log(1.6), "synthesize: ", path, ": cannot tell the file's units: its rest-pose leg (hip to "
                   "ankle) is ", leg, " file units, which is no adult's leg in m, cm, mm, inch or CMU units; give them "
                   "(marionette synth --bvh-units, motion bvh@UNITS:FILE)");
  return best;
}

// The units auto_units picks for a BVH file, by name (m, cm, mm, inch, cmu).
inline std::string bvh_units_guess(const std::string& path) {
  const BvhMotion m = read_bvh(path);
  const double u = auto_units(m, auto_rig(m, path), path);
  for (const BvhUnits& b : bvh_units())
    if (b.meters == u) return b.name;
  return "?";
}

// m: the file already read (by the bvh:FILE path, which needed it for the rig); null reads it here.
inline BodyInstance make_mocap(const MocapSpec& spec, int frames, Rng& rng, std::shared_ptr<BvhMotion> m = nullptr) {
  const std::string path = spec.full_path ? spec.file : (std::filesystem::path(bvh_dir()) / spec.file).string();
  MARIONETTE_CHECK(spec.full_path || std::filesystem::exists(path), "synthesize: humanoid motion '", spec.motion, "' needs ", path,
                   ", which is missing: install Debian's assimp-testmodels package (apt-get install assimp-testmodels)"
                   " or point MARIONETTE_BVH_DIR at a folder holding ", spec.file);
  if (!m) m = std::make_shared<BvhMotion>(read_bvh(path));
  bvh_scale(*m, spec.meters_per_unit);
  std::vector<int> joint(kJoints);
  std::vector<Eigen::Vector3d> local(kJoints, Eigen::Vector3d::Zero());
  for (int j = 0; j < kJoints; ++j) {
    const RigJoint& r = spec.map[j];
    joint[std::size_t(j)] = rig_index(*m, r.joint, path);
    if (r.toward == kEndSite) local[std::size_t(j)] = r.fraction * m->joints[std::size_t(joint[std::size_t(j)])].end_site;
    else if (!r.toward.empty()) local[std::size_t(j)] = r.fraction * m->joints[std::size_t(rig_index(*m, r.toward, path))].offset;
  }
  // About 30 fps: every step-th frame; a seeded start.
  const int step = int(std::clamp<double>(std::round((1.0 / 30.0) / m->frame_time), 1, 1e6));
  const long long span = (long long)(frames - 1) * step;
  MARIONETTE_CHECK(span < m->frames.rows(), "synthesize: humanoid motion '", spec.motion, "' has ",
                   (m->frames.rows() - 1) / step + 1, " frames at ", 1.0 / (step * m->frame_time), " fps; ", frames,
                   " were asked for");
  const int start = int(rng.below(std::uint64_t(m->frames.rows() - span)));
  // Rest pose: the same rig with every channel zero.
  const BvhMotion rest = bvh_rest(*m);
  const Pose rest_pose = rig_pose(bvh_global_transforms(rest, 0), joint, local);
  const std::vector<CapsuleDef> defs = capsules(rest_pose.p);

  BodyInstance b;
  b.names = names();
  b.parents = parents();
  b.frame_time = step * m->frame_time;
  b.frame = [m, joint, local, defs, start, step](int frame, std::vector<Capsule>& caps, std::vector<Eigen::Vector3d>& joints) {
    const Pose pose = rig_pose(bvh_global_transforms(*m, start + frame * step), joint, local);
    place(defs, pose, caps);
    joints = pose.p;
  };
  return b;
}

}  // namespace humanoid_detail

inline BodyInstance make_humanoid(const std::string& motion, int frames, Rng& rng) {
  using namespace humanoid_detail;
  for (const MocapSpec& s : mocap_specs())
    if (motion == s.motion) return make_mocap(s, frames, rng);
  // Any BVH file: "bvh:FILE" (units guessed) or "bvh@UNITS:FILE"; the rig mapped by joint names.
  if (motion.rfind("bvh:", 0) == 0 || motion.rfind("bvh@", 0) == 0) {
    MocapSpec s;
    s.motion = motion;
    const std::size_t colon = motion.find(':');
    MARIONETTE_CHECK(colon != std::string::npos, "synthesize: humanoid motion '", motion, "': expected bvh:FILE or bvh@UNITS:FILE");
    s.file = motion.substr(colon + 1);
    s.full_path = true;
    MARIONETTE_CHECK(!s.file.empty(), "synthesize: humanoid motion '", motion, "' needs a file path after the colon");
    MARIONETTE_CHECK(std::filesystem::is_regular_file(s.file), "synthesize: humanoid motion '", motion, "': no such BVH file ", s.file);
    auto m = std::make_shared<BvhMotion>(read_bvh(s.file));
    const std::vector<RigJoint> r = auto_rig(*m, s.file);
    std::copy(r.begin(), r.end(), s.map);
    s.meters_per_unit = motion[3] == '@' ? bvh_units_named(motion.substr(4, colon - 4), "synthesize: " + motion)
                                         : auto_units(*m, r, s.file);
    return make_mocap(s, frames, rng, m);
  }
  Local (*fn)(double, const MotionJitter&) = motion == "walk" ? walk : motion == "dance" ? dance : motion == "jump" ? jump : nullptr;
  MARIONETTE_CHECK(fn != nullptr, "synthesize: humanoid has no motion '", motion,
                   "' (humanoid motions: walk, dance, jump, mocap_01_01, mocap_01_03, mocap_boxing, or bvh:FILE for "
                   "any BVH file)");
  const double period = motion == "walk" ? 1.1 : motion == "dance" ? 3.2 : 1.6;
  const MotionJitter jit(rng, period);
  const Tree tree = procedural_tree();
  const std::vector<CapsuleDef> defs = capsules(rest_positions(tree));
  BodyInstance b;
  b.names = names();
  b.parents = parents();
  const double dt = b.frame_time;
  b.frame = [tree, defs, jit, fn, dt](int frame, std::vector<Capsule>& caps, std::vector<Eigen::Vector3d>& joints) {
    const Local l = fn(jit.t0 + frame * dt, jit);
    const Pose pose = forward(tree, l.root, l.L);
    place(defs, pose, caps);
    joints = pose.p;
  };
  return b;
}

}  // namespace synth
}  // namespace marionette
