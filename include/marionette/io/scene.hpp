// marionette/io/scene.hpp: a rigged, animated character (a node hierarchy, keyframed node transforms,
// meshes skinned to nodes) posed at any time, and sampled into the point-cloud sequence and ground-truth
// joints that the skeleton module reads and evaluates against. The format readers live elsewhere:
// io/assimp_scene.hpp fills a SceneRig from any file the Open Asset Import Library reads (FBX, glTF,
// Collada, DirectX .x, ...); this header needs nothing but Eigen, so the posing is tested without it.
//
//   SceneRig rig = ...;                                   // e.g. assimp_rig(path)
//   std::vector<Eigen::Matrix4d> G = pose_nodes(rig, t);  // global node transforms at time t (ticks)
//   Mesh m = skinned_mesh(rig, G);                        // every mesh, skinned, in world coordinates
//   SceneClip c = sample_scene(rig, SceneSampling{});     // Sequence + GroundTruth (bone pivots)
//
// Conventions (those of assimp, glTF and FBX alike):
//   * a node's local transform is T * R * S of its channel at time t (keys linearly interpolated,
//     rotations by slerp, held constant before the first key and after the last), or its rest transform
//     when it has no channel; global = parent's global * local;
//   * a skinned vertex is sum_b w_b * G(node_b) * offset_b * v (offset_b: mesh space -> bone space in the
//     bind pose), with the weights of each vertex normalized to sum 1; a vertex without weights, and every
//     vertex of an unskinned mesh, moves with its mesh's node: G(mesh node) * v;
//   * the ground-truth joints are the pivots (global origins) of the nodes that deform a mesh (the
//     bones), each parented to its nearest bone ancestor (-1: none), as SMPL joints are pivots.
// Everything stays in the file's own units and axes.
#pragma once
#include <Eigen/Core>
#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <regex>
#include <string>
#include <vector>

#include "../core/error.hpp"
#include "../core/rng.hpp"
#include "sequence.hpp"

namespace marionette {

template <class V>
struct SceneKey {
  double time = 0;  // ticks
  V value;
};

struct SceneChannel {  // keyframes of one node's local transform
  std::vector<SceneKey<Eigen::Vector3d>> position, scaling;
  std::vector<SceneKey<Eigen::Quaterniond>> rotation;
};

struct SceneBone {
  int node = -1;                                   // the node whose transform moves this bone
  Eigen::Matrix4d offset = Eigen::Matrix4d::Identity();  // mesh space -> bone space, bind pose
  std::vector<std::pair<int, float>> weights;      // (vertex, weight)
};

struct SceneMesh {
  std::string name;
  int node = -1;  // the node the mesh hangs from
  Points vertices;
  Faces faces;
  std::vector<SceneBone> bones;
};

struct SceneRig {
  std::vector<std::string> node_names;
  std::vector<int> node_parents;                  // -1: a root; parents come before their children
  std::vector<Eigen::Matrix4d> node_rest;         // local transforms without animation
  std::vector<SceneChannel> channels;             // per node; empty = not animated
  std::vector<SceneMesh> meshes;
  double start = 0, end = 0;                      // the animation's key range (ticks)
  double ticks_per_second = 25;
  std::string animation_name, source;
};

namespace scene_detail {

template <class V, class Lerp>
V sample_keys(const std::vector<SceneKey<V>>& keys, double t, const Lerp& lerp) {
  if (t <= keys.front().time) return keys.front().value;
  if (t >= keys.back().time) return keys.back().value;
  auto it = std::upper_bound(keys.begin(), keys.end(), t, [](double x, const SceneKey<V>& k) { return x < k.time; });
  const SceneKey<V>& b = *it;
  const SceneKey<V>& a = *(it - 1);
  const double span = b.time - a.time;
  return lerp(a.value, b.value, span > 0 ? (t - a.time) / span : 0.0);
}

inline Eigen::Vector3d lerp3(const Eigen::Vector3d& a, const Eigen::Vector3d& b, double u) { return a + u * (b - a); }
inline Eigen::Quaterniond slerp(const Eigen::Quaterniond& a, const Eigen::Quaterniond& b, double u) {
  return a.slerp(u, b);  // Eigen takes the shorter arc
}

// The rest transform split into T, R, S (for a channel that keys only some of them).
inline void decompose(const Eigen::Matrix4d& M, Eigen::Vector3d& t, Eigen::Quaterniond& r, Eigen::Vector3d& s) {
  t = M.block<3, 1>(0, 3);
  Eigen::Matrix3d A = M.block<3, 3>(0, 0);
  for (int c = 0; c < 3; ++c) s[c] = A.col(c).norm();
  if (A.determinant() < 0) s[0] = -s[0];
  for (int c = 0; c < 3; ++c) A.col(c) /= (s[c] != 0 ? s[c] : 1.0);
  r = Eigen::Quaterniond(A).normalized();
}

inline Eigen::Matrix4d trs(const Eigen::Vector3d& t, const Eigen::Quaterniond& r, const Eigen::Vector3d& s) {
  Eigen::Matrix4d M = Eigen::Matrix4d::Identity();
  M.block<3, 3>(0, 0) = r.normalized().toRotationMatrix() * s.asDiagonal();
  M.block<3, 1>(0, 3) = t;
  return M;
}

inline Eigen::Vector3d apply(const Eigen::Matrix4d& M, const Eigen::Vector3d& v) {
  return M.block<3, 3>(0, 0) * v + M.block<3, 1>(0, 3);
}

}  // namespace scene_detail

// Checks what posing relies on; a reader calls it before returning a rig.
inline void validate_rig(const SceneRig& rig) {
  const std::string& who = rig.source;
  const int n = int(rig.node_names.size());
  MARIONETTE_CHECK(n > 0 && int(rig.node_parents.size()) == n && int(rig.node_rest.size()) == n &&
                       int(rig.channels.size()) == n,
                   who, ": the scene's node arrays disagree (", n, " names)");
  for (int i = 0; i < n; ++i)
    MARIONETTE_CHECK(rig.node_parents[i] < i && rig.node_parents[i] >= -1, who, ": node ", i, " ('",
                     rig.node_names[i], "') has parent ", rig.node_parents[i], " (parents must come first)");
  MARIONETTE_CHECK(std::isfinite(rig.start) && std::isfinite(rig.end) && rig.end >= rig.start, who,
                   ": the animation's time range [", rig.start, ", ", rig.end, "] is not a range");
  MARIONETTE_CHECK(rig.ticks_per_second > 0 && std::isfinite(rig.ticks_per_second), who, ": ticks per second ",
                   rig.ticks_per_second);
  for (const SceneChannel& c : rig.channels) {
    auto sorted = [](const auto& keys) {
      for (std::size_t k = 1; k < keys.size(); ++k)
        if (!(keys[k].time >= keys[k - 1].time)) return false;
      return true;
    };
    MARIONETTE_CHECK(sorted(c.position) && sorted(c.rotation) && sorted(c.scaling), who,
                     ": an animation channel's keys are not in time order");
  }
  for (const SceneMesh& m : rig.meshes) {
    MARIONETTE_CHECK(m.node >= 0 && m.node < n, who, ": mesh '", m.name, "' hangs from node ", m.node);
    const index_t V = m.vertices.rows();
    for (index_t f = 0; f < m.faces.rows(); ++f)
      for (int k = 0; k < 3; ++k)
        MARIONETTE_CHECK(m.faces(f, k) >= 0 && m.faces(f, k) < V, who, ": mesh '", m.name, "' face ", f,
                         " indexes vertex ", m.faces(f, k), " of ", V);
    for (const SceneBone& b : m.bones) {
      MARIONETTE_CHECK(b.node >= 0 && b.node < n, who, ": a bone of mesh '", m.name, "' names node ", b.node);
      for (const auto& [v, w] : b.weights)
        MARIONETTE_CHECK(v >= 0 && v < V && std::isfinite(w), who, ": bone '", rig.node_names[b.node], "' of mesh '",
                         m.name, "' weighs vertex ", v, " of ", V, " by ", w);
    }
  }
}

// Global transforms of every node at time t (ticks).
inline std::vector<Eigen::Matrix4d> pose_nodes(const SceneRig& rig, double t) {
  using namespace scene_detail;
  const std::size_t n = rig.node_names.size();
  std::vector<Eigen::Matrix4d> G(n);
  for (std::size_t i = 0; i < n; ++i) {
    Eigen::Matrix4d local = rig.node_rest[i];
    const SceneChannel& c = rig.channels[i];
    if (!c.position.empty() || !c.rotation.empty() || !c.scaling.empty()) {
      Eigen::Vector3d tr, sc;
      Eigen::Quaterniond rot;
      decompose(rig.node_rest[i], tr, rot, sc);
      if (!c.position.empty()) tr = sample_keys(c.position, t, lerp3);
      if (!c.rotation.empty()) rot = sample_keys(c.rotation, t, slerp);
      if (!c.scaling.empty()) sc = sample_keys(c.scaling, t, lerp3);
      local = trs(tr, rot, sc);
    }
    G[i] = rig.node_parents[i] < 0 ? local : Eigen::Matrix4d(G[std::size_t(rig.node_parents[i])] * local);
  }
  return G;
}

// Every mesh of the rig posed by the global transforms G (pose_nodes), in one mesh.
inline Mesh skinned_mesh(const SceneRig& rig, const std::vector<Eigen::Matrix4d>& G) {
  using scene_detail::apply;
  index_t V = 0, F = 0;
  for (const SceneMesh& m : rig.meshes) V += m.vertices.rows(), F += m.faces.rows();
  Mesh out;
  out.vertices.resize(V, 3);
  out.faces.resize(F, 3);
  index_t v0 = 0, f0 = 0;
  for (const SceneMesh& m : rig.meshes) {
    const index_t nv = m.vertices.rows();
    Eigen::MatrixXd acc = Eigen::MatrixXd::Zero(nv, 3);
    Eigen::VectorXd wsum = Eigen::VectorXd::Zero(nv);
    for (const SceneBone& b : m.bones) {
      const Eigen::Matrix4d M = G[std::size_t(b.node)] * b.offset;
      for (const auto& [v, w] : b.weights) {
        if (w <= 0) continue;
        acc.row(v) += w * apply(M, m.vertices.row(v).transpose().cast<double>()).transpose();
        wsum[v] += w;
      }
    }
    const Eigen::Matrix4d& Gm = G[std::size_t(m.node)];
    for (index_t v = 0; v < nv; ++v) {
      const Eigen::Vector3d p = wsum[v] > 0 ? Eigen::Vector3d(acc.row(v).transpose() / wsum[v])
                                            : apply(Gm, m.vertices.row(v).transpose().cast<double>());
      out.vertices.row(v0 + v) = p.cast<float>().transpose();
    }
    for (index_t f = 0; f < m.faces.rows(); ++f) out.faces.row(f0 + f) = m.faces.row(f).array() + int(v0);
    v0 += nv;
    f0 += m.faces.rows();
  }
  return out;
}

// The bones: nodes that deform some mesh, in node order, parented to their nearest bone ancestor.
struct SceneJoints {
  std::vector<int> nodes, parents;
  std::vector<std::string> names;
};
// `exclude` (an ECMAScript regular expression, searched in each bone's name; empty: none) leaves bones out,
// e.g. "Eye|Lip|Jaw" for a face rig's; their children then hang from the nearest bone kept above them.
inline SceneJoints scene_joints(const SceneRig& rig, const std::string& exclude = "") {
  std::regex skip;
  try {
    if (!exclude.empty()) skip = std::regex(exclude, std::regex::ECMAScript);
  } catch (const std::regex_error& e) {
    fail(rig.source, ": the bone pattern '", exclude, "' is not a regular expression (", e.what(), ")");
  }
  std::vector<int> index(rig.node_names.size(), -1);
  for (const SceneMesh& m : rig.meshes)
    for (const SceneBone& b : m.bones)
      if (exclude.empty() || !std::regex_search(rig.node_names[std::size_t(b.node)], skip)) index[std::size_t(b.node)] = 0;
  SceneJoints j;
  for (std::size_t i = 0; i < index.size(); ++i) {
    if (index[i] < 0) continue;
    index[i] = int(j.nodes.size());
    int p = rig.node_parents[i];
    while (p >= 0 && index[std::size_t(p)] < 0) p = rig.node_parents[std::size_t(p)];
    j.nodes.push_back(int(i));
    j.parents.push_back(p < 0 ? -1 : index[std::size_t(p)]);
    j.names.push_back(rig.node_names[i]);
  }
  return j;
}

struct SceneSampling {
  double fps = 30;          // frames per second of the sequence
  int frames = 0;           // 0 = every frame of the animation's key range at fps
  int points = 20000;       // surface samples per frame (spec 1.1's P); 0 = the skinned vertices
  std::uint64_t seed = 0;   // frame t samples with seed + t
  std::string exclude;      // bones left out of the ground truth (scene_joints); their meshes still move
  double from = -1;         // where to start, in seconds on the animation's clock (ticks / ticks per second);
  double to = -1;           //   and to stop (the last frame is the last at fps not after it); < 0: the key range's end
};

struct SceneClip {
  Sequence seq;
  GroundTruth gt;
};

// Samples the animation at t_i = from + i / fps seconds (from: the first key unless given): surface points of
// the skinned meshes and the bone pivots, both in the file's coordinates. A range outside the keys is an error
// (many game files keep several motions on one timeline, and from/to cut one out).
inline SceneClip sample_scene(const SceneRig& rig, const SceneSampling& s) {
  const std::string& who = rig.source;
  MARIONETTE_CHECK(s.fps > 0 && std::isfinite(s.fps), who, ": frames per second must be positive, not ", s.fps);
  MARIONETTE_CHECK(s.frames >= 0 && s.points >= 0, who, ": frames ", s.frames, " and points ", s.points);
  const SceneJoints joints = scene_joints(rig, s.exclude);
  MARIONETTE_CHECK(!joints.nodes.empty(), who, s.exclude.empty() ? ": no mesh is skinned to a bone, so there are no "
                                                                   "joints to evaluate against (marionette needs a rigged character)"
                                                                 : ": every bone matches the excluded pattern '" + s.exclude + "'");
  const double tps = rig.ticks_per_second, first = rig.start / tps, last = rig.end / tps;
  const double from = s.from >= 0 ? s.from : first, to = s.to >= 0 ? s.to : last;
  const double slack = 1e-9 * std::max(1.0, std::abs(last));
  MARIONETTE_CHECK(std::isfinite(from) && std::isfinite(to) && from >= first - slack && to <= last + slack &&
                       to >= from, who, ": the range ", from, " to ", to, " s is not within the animation's keys (",
                   first, " to ", last, " s)");
  const int T = s.frames > 0 ? s.frames : int(std::floor((to - from) * s.fps + 1e-9)) + 1;
  SceneClip c;
  c.seq.frame_time = 1.0 / s.fps;
  c.seq.source = who;
  c.gt.parents = joints.parents;
  c.gt.names = joints.names;
  const index_t J = index_t(joints.nodes.size());
  c.gt.joints = Tensor<float>({index_t(T), J, 3});
  for (int t = 0; t < T; ++t) {
    const std::vector<Eigen::Matrix4d> G = pose_nodes(rig, (from + t / s.fps) * tps);
    Mesh m = skinned_mesh(rig, G);
    MARIONETTE_CHECK(m.vertices.rows() > 0, who, ": the scene has no vertices");
    if (s.points > 0) {
      MARIONETTE_CHECK(m.faces.rows() > 0, who, ": the scene has no triangles to sample (use 0 points for its vertices)");
      Rng rng(s.seed + std::uint64_t(t));
      try {
        c.seq.frames.push_back(sample_surface(m.vertices, m.faces, s.points, rng));
      } catch (const Error& e) {
        fail(who, ", frame ", t, ": ", e.what());
      }
    } else {
      c.seq.frames.push_back(std::move(m.vertices));
    }
    for (index_t j = 0; j < J; ++j)
      for (int d = 0; d < 3; ++d)
        c.gt.joints.data()[(index_t(t) * J + j) * 3 + d] = float(G[std::size_t(joints.nodes[std::size_t(j)])](d, 3));
  }
  for (std::size_t t = 0; t < c.seq.frames.size(); ++t)
    io_detail::check_finite(c.seq.frames[t], who, "frame " + std::to_string(t));
  return c;
}

}  // namespace marionette
