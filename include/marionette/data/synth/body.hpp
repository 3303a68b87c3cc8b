// marionette/data/synth/body.hpp: the pieces every built-in synthetic body is made of.
//
// A body is a union of capsules (a segment a-b swept by a sphere of radius r) attached to the frames of
// a kinematic tree. Per frame, a body places its capsules in the world and reports its ground-truth
// joint positions; sample_capsule_union then draws points uniformly on the union's outer surface, the
// way the paper's data was drawn uniformly on mesh surfaces (spec 1.1).
//
// Units are meters, y is up, bodies face +z and their left is +x (the CMU/BVH convention).
#pragma once
#include <Eigen/Core>
#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <functional>
#include <string>
#include <vector>

#include "../../core/error.hpp"
#include "../../core/rng.hpp"
#include "../../io/sequence.hpp"

namespace marionette {
namespace synth {

constexpr double kPi = 3.14159265358979323846;

inline Eigen::Matrix3d rx(double a) { return Eigen::AngleAxisd(a, Eigen::Vector3d::UnitX()).toRotationMatrix(); }
inline Eigen::Matrix3d ry(double a) { return Eigen::AngleAxisd(a, Eigen::Vector3d::UnitY()).toRotationMatrix(); }
inline Eigen::Matrix3d rz(double a) { return Eigen::AngleAxisd(a, Eigen::Vector3d::UnitZ()).toRotationMatrix(); }

// 0 below 0, 1 above 1, 3x^2 - 2x^3 between: a smooth ramp.
inline double smoothstep(double x) {
  x = std::clamp(x, 0.0, 1.0);
  return x * x * (3 - 2 * x);
}
// sin^2 bump on [a, b], zero outside; smooth (zero slope) at both ends.
inline double bump(double s, double a, double b) {
  if (s <= a || s >= b) return 0;
  const double v = std::sin(kPi * (s - a) / (b - a));
  return v * v;
}
// The fractional part in [0, 1).
inline double frac(double x) { return x - std::floor(x); }

struct Capsule {
  Eigen::Vector3d a, b;
  double r;
};

inline double point_segment_distance(const Eigen::Vector3d& p, const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  const Eigen::Vector3d ab = b - a;
  const double l2 = ab.squaredNorm();
  const double t = l2 > 0 ? std::clamp((p - a).dot(ab) / l2, 0.0, 1.0) : 0.0;
  return (p - (a + t * ab)).norm();
}

// n points uniformly distributed on the outer surface of a union of capsules: a capsule is drawn with
// probability proportional to its area, a point uniformly on its surface (cylinder or end caps), and the
// point is rejected if it lies inside another capsule. Rejection keeps the density uniform on what
// remains, which is exactly the union's boundary. Throws if the capsules hide their own surface
// entirely (no acceptance after many attempts) instead of looping forever.
inline Points sample_capsule_union(const std::vector<Capsule>& caps, int n, Rng& rng) {
  MARIONETTE_CHECK(n >= 0, "sample_capsule_union: negative point count ", n);
  MARIONETTE_CHECK(!caps.empty(), "sample_capsule_union: no capsules");
  struct Prep {
    Eigen::Vector3d a, b, axis, e1, e2, center;
    double len, r, cyl, area, bound;
  };
  std::vector<Prep> pre(caps.size());
  std::vector<double> cdf(caps.size());
  double total = 0;
  for (std::size_t i = 0; i < caps.size(); ++i) {
    Prep& q = pre[i];
    q.a = caps[i].a;
    q.b = caps[i].b;
    q.r = caps[i].r;
    MARIONETTE_CHECK(q.r > 0 && q.a.allFinite() && q.b.allFinite(), "sample_capsule_union: capsule ", i,
                     " is degenerate (radius ", q.r, ")");
    q.len = (q.b - q.a).norm();
    q.axis = q.len > 1e-12 ? Eigen::Vector3d((q.b - q.a) / q.len) : Eigen::Vector3d::UnitY();
    q.e1 = q.axis.unitOrthogonal();
    q.e2 = q.axis.cross(q.e1);
    q.cyl = 2 * kPi * q.r * q.len;
    q.area = q.cyl + 4 * kPi * q.r * q.r;
    q.center = 0.5 * (q.a + q.b);
    q.bound = 0.5 * q.len + q.r;
    total += q.area;
    cdf[i] = total;
  }
  Points out(n, 3);
  const long long max_attempts = 1000LL * n + 10000;
  long long attempts = 0;
  for (int got = 0; got < n;) {
    MARIONETTE_CHECK(++attempts <= max_attempts, "sample_capsule_union: only ", got, " of ", n,
                     " points found outside the other capsules after ", max_attempts, " attempts");
    std::size_t i = std::size_t(std::upper_bound(cdf.begin(), cdf.end(), rng.uniform() * total) - cdf.begin());
    if (i >= pre.size()) i = pre.size() - 1;
    const Prep& q = pre[i];
    Eigen::Vector3d p;
    if (rng.uniform() * q.area < q.cyl) {
      const double h = rng.uniform() * q.len, th = 2 * kPi * rng.uniform();
      p = q.a + h * q.axis + q.r * (std::cos(th) * q.e1 + std::sin(th) * q.e2);
    } else {
      // A uniform direction; the hemisphere facing away from the segment belongs to the nearer end.
      const double z = 2 * rng.uniform() - 1, ph = 2 * kPi * rng.uniform(), s = std::sqrt(std::max(0.0, 1 - z * z));
      const Eigen::Vector3d d(s * std::cos(ph), s * std::sin(ph), z);
      p = (d.dot(q.axis) < 0 ? q.a : q.b) + q.r * d;
    }
    bool inside = false;
    for (std::size_t j = 0; j < pre.size() && !inside; ++j) {
      if (j == i || (p - pre[j].center).norm() >= pre[j].bound) continue;
      inside = point_segment_distance(p, pre[j].a, pre[j].b) < pre[j].r * (1 - 1e-9);
    }
    if (inside) continue;
    out.row(got++) = p.cast<float>().transpose();
  }
  return out;
}

// A kinematic tree with rest offsets: offsets[j] is joint j's position in its parent's frame when every
// local rotation is the identity (rest frames are aligned with the world, as in BVH).
struct Tree {
  std::vector<std::string> names;
  std::vector<int> parents;
  std::vector<Eigen::Vector3d> offsets;

  int add(const std::string& name, int parent, const Eigen::Vector3d& offset) {
    MARIONETTE_CHECK(parent < int(names.size()), "synth::Tree: parent ", parent, " of '", name, "' not defined yet");
    names.push_back(name);
    parents.push_back(parent);
    offsets.push_back(offset);
    return int(names.size()) - 1;
  }
  int size() const { return int(names.size()); }
  int index(const std::string& name) const {
    for (std::size_t j = 0; j < names.size(); ++j)
      if (names[j] == name) return int(j);
    fail("synth::Tree: no joint named '", name, "'");
  }
};

// World frames of every joint.
struct Pose {
  std::vector<Eigen::Matrix3d> R;
  std::vector<Eigen::Vector3d> p;
};

// R_j = R_parent * local_j, p_j = p_parent + R_parent * offset_j; the root sits at root_position with
// orientation local[0].
inline Pose forward(const Tree& tree, const Eigen::Vector3d& root_position, const std::vector<Eigen::Matrix3d>& local) {
  MARIONETTE_CHECK(int(local.size()) == tree.size(), "synth::forward: ", local.size(), " rotations for ", tree.size(),
                   " joints");
  Pose pose;
  pose.R.resize(local.size());
  pose.p.resize(local.size());
  for (int j = 0; j < tree.size(); ++j) {
    const int par = tree.parents[std::size_t(j)];
    if (par < 0) {
      pose.R[std::size_t(j)] = local[std::size_t(j)];
      pose.p[std::size_t(j)] = root_position;
    } else {
      pose.R[std::size_t(j)] = pose.R[std::size_t(par)] * local[std::size_t(j)];
      pose.p[std::size_t(j)] = pose.p[std::size_t(par)] + pose.R[std::size_t(par)] * tree.offsets[std::size_t(j)];
    }
  }
  return pose;
}

// Rest-pose world positions (all local rotations identity, root at the origin).
inline std::vector<Eigen::Vector3d> rest_positions(const Tree& tree) {
  return forward(tree, Eigen::Vector3d::Zero(), std::vector<Eigen::Matrix3d>(std::size_t(tree.size()), Eigen::Matrix3d::Identity())).p;
}

// A capsule whose ends are fixed in joint frames: end = p_j + R_j * local.
struct CapsuleDef {
  int ja;
  Eigen::Vector3d la;
  int jb;
  Eigen::Vector3d lb;
  double r;
};

inline void place(const std::vector<CapsuleDef>& defs, const Pose& pose, std::vector<Capsule>& out) {
  out.clear();
  for (const CapsuleDef& d : defs)
    out.push_back(Capsule{pose.p[std::size_t(d.ja)] + pose.R[std::size_t(d.ja)] * d.la,
                          pose.p[std::size_t(d.jb)] + pose.R[std::size_t(d.jb)] * d.lb, d.r});
}

// Helpers to write capsule lists: a bone between two joints, and a capsule along the direction of the
// bone that ends at joint j (its parent -> j, in j's rest frame) from `from` to `to` meters past j.
inline CapsuleDef bone(int a, int b, double r) { return CapsuleDef{a, Eigen::Vector3d::Zero(), b, Eigen::Vector3d::Zero(), r}; }
inline CapsuleDef extend(const std::vector<Eigen::Vector3d>& rest, const std::vector<int>& parents, int j, double from,
                         double to, double r, const Eigen::Vector3d& shift = Eigen::Vector3d::Zero()) {
  const Eigen::Vector3d dir = (rest[std::size_t(j)] - rest[std::size_t(parents[std::size_t(j)])]).normalized();
  return CapsuleDef{j, from * dir + shift, j, to * dir + shift, r};
}

// One body set up for one clip: the GT skeleton and a per-frame generator of capsules and joints.
struct BodyInstance {
  std::vector<std::string> names;  // GT joints
  std::vector<int> parents;        // -1 root
  double frame_time = 1.0 / 30.0;
  std::function<void(int frame, std::vector<Capsule>& capsules, std::vector<Eigen::Vector3d>& joints)> frame;
};

// Seeded variation shared by the procedural motions: a time offset, an amplitude scale, a start heading
// and a start position on the floor.
struct MotionJitter {
  double t0, amp, heading;
  Eigen::Vector3d start;
  MotionJitter(Rng& rng, double period)
      : t0(rng.uniform(0, period)), amp(rng.uniform(0.85, 1.15)), heading(rng.uniform(0, 2 * kPi)),
        start(rng.uniform(-0.5, 0.5), 0, rng.uniform(-0.5, 0.5)) {}
};

}  // namespace synth
}  // namespace marionette
