// marionette/geometry/skinning.hpp: the rigid pieces of retargeting (spec 7 "Retargeting", the authors'
// vis_retarget.py) on plain tensors, with no model: skin weights, linear blend skinning (LBS), forward
// kinematics with given global rotations, rotations recovered from keypoint motion, and the BVH-style
// joint motion that glTF export uses. pipeline/retarget.hpp wires these to the detector and the VRNN.
//
//   SkinWeights w = skin_weights(points /*(V,3)*/, kp /*(K,4)*/, parents);       // <= 2 influences per vertex
//   Tensor<float> mu = fk_joint_positions(root /*(T,3)*/, R /*(T,K,3,3)*/, offsets /*(K,3)*/, parents);
//   Tensor<float> p = linear_blend_skinning(points, w, rest_mu, rest_R, mu, R);  // (T, V, 3)
//
// Conventions. parents[k] is k's parent, -1 for the one root. Rotation tensors are (..., 3, 3) row-major
// with y = R x (the VRNN's global_rot layout). Keypoints and joints are (..., C) with C >= 3; columns
// 0..2 are xyz and column 3, when present, is the intensity alpha. Quaternions are (x, y, z, w), glTF's
// order. Math is done in double, results are float.
//
// Skin weights (spec 7, vis_retarget.py extract_skin_weights), hardness H = 8, threshold 0.2:
//   1. a joint is valid when alpha >= threshold. Bone point b_k = (mu_k + mu_a(k)) / 2 where a(k) is the
//      nearest valid ancestor of k; b_root = mu_root.
//   2. per vertex p: c = argmin_k |p - b_k| over the valid non-root joints (ties: the lower index, as
//      torch.argmin); q = parents[c], the ORIGINAL parent, not re-linked even when q is invalid (as coded).
//   3. w_c = e^{-H d_c} / (e^{-H d_c} + e^{-H d_q}), w_q = 1 - w_c, with d_c = |p - mu_c|, d_q = |p - mu_q|
//      (evaluated as a logistic of H (d_q - d_c), which cannot overflow: the code's exp(+H d) can).
//   Guards where the code has none: the ancestor walk stops at the root even when the root is invalid
//   (the code's `while parent in invalids` never ends then), and when no non-root joint is valid every
//   vertex is bound rigidly to the root (the code would take argmin over all-1e4 distances, i.e. joint 0).
//   Distances are measured in the frame the points and keypoints are given in, so H = 8 means what it
//   means in the network's [-1, 1] frame only if they are given there (pipeline/retarget.hpp does that).
//
// LBS (spec 7): p'_t = sum_k w_k [R_{t,k} (R^rest_k)^T (p - mu^rest_k) + mu_{t,k}].
//
// FK with given GLOBAL rotations (spec 5, Eq. 2, the code's new_keypoints loop): mu_root = root_t,
// mu_k = mu_parent(k) + R_{t,k} d_k, with k's own rotation.
//
// Two ways to get rotations from keypoint motion, one per convention:
//   * bone_rotations (spec 5's convention, used by retargeting without a dynamics model): R_k is the
//     shortest-arc rotation taking the rest bone parent(k)->k onto the bone of frame t, so FK with the
//     rest bones as offsets reproduces every bone direction of the motion; the root's R is the Kabsch
//     rotation of its child bones (identity without children).
//   * joint_motion_from_keypoints (BVH's convention, pipeline/export.hpp keypoints_to_bvh): joint j's
//     global rotation turns its rest child bones onto frame t's (one child: shortest arc, which keeps the
//     rest pose's twist; several: Kabsch; a leaf inherits its parent's), local = R_parent^T R_j, and
//     offsets are the rest bones, so only the root translates. This is what glTF and BVH animate.
#pragma once
#include <Eigen/Geometry>
#include <Eigen/SVD>
#include <cmath>
#include <string>
#include <vector>

#include "../core/error.hpp"
#include "../core/tensor.hpp"

namespace marionette {

// ---- trees and shapes ------------------------------------------------------------------------------

// FK order of a parent array: the root first, then breadth-first with children by ascending index.
// Throws unless there is exactly one root (-1) and every joint reaches it.
inline std::vector<int> tree_order(const std::vector<int>& parents, const std::string& who) {
  const int K = int(parents.size());
  MARIONETTE_CHECK(K >= 1, who, ": the skeleton has no joints");
  int root = -1;
  for (int k = 0; k < K; ++k) {
    const int p = parents[std::size_t(k)];
    if (p == -1) {
      MARIONETTE_CHECK(root < 0, who, ": joints ", root, " and ", k, " are both roots (parent -1); one root is needed");
      root = k;
    } else {
      MARIONETTE_CHECK(p >= 0 && p < K && p != k, who, ": parents[", k, "] = ", p, " is not another joint of ", K);
    }
  }
  MARIONETTE_CHECK(root >= 0, who, ": no joint has parent -1 (no root)");
  std::vector<std::vector<int>> children(static_cast<std::size_t>(K));
  for (int k = 0; k < K; ++k)
    if (k != root) children[std::size_t(parents[std::size_t(k)])].push_back(k);
  std::vector<int> order{root};
  for (std::size_t i = 0; i < order.size(); ++i)
    for (int c : children[std::size_t(order[i])]) order.push_back(c);
  MARIONETTE_CHECK(int(order.size()) == K, who, ": ", K - int(order.size()),
                   " joint(s) do not reach the root (the parents form a cycle)");
  return order;
}

inline int tree_root(const std::vector<int>& parents) {
  for (std::size_t k = 0; k < parents.size(); ++k)
    if (parents[k] == -1) return int(k);
  return -1;
}

namespace skin_detail {
inline std::string shape_of(const Tensor<float>& t) { return t.defined() ? t.shape().to_string() : "undefined"; }
// (K, C >= 3) or (T, K, C >= 3) with finite xyz.
inline void check_points(const Tensor<float>& t, int rank, index_t K, const char* what, const std::string& who) {
  MARIONETTE_CHECK(t.defined() && t.rank() == rank && t.dim(-1) >= 3 && (K < 0 || t.dim(-2) == K), who, ": ", what,
                   " must be (", rank == 3 ? "T, " : "", K < 0 ? std::string("N") : std::to_string(K), ", >=3), got ",
                   shape_of(t));
  const index_t C = t.dim(-1);
  for (index_t i = 0; i < t.numel(); i += C)
    for (int c = 0; c < 3; ++c)
      MARIONETTE_CHECK(std::isfinite(t[i + c]), who, ": ", what, " has a non-finite coordinate (row ", i / C, ")");
}
inline void check_rotations(const Tensor<float>& t, int rank, index_t K, const char* what, const std::string& who) {
  MARIONETTE_CHECK(t.defined() && t.rank() == rank && t.dim(-1) == 3 && t.dim(-2) == 3 && t.dim(-3) == K, who, ": ", what,
                   " must be (", rank == 4 ? "T, " : "", K, ", 3, 3), got ", shape_of(t));
  for (float v : t) MARIONETTE_CHECK(std::isfinite(v), who, ": ", what, " has a non-finite entry");
}
inline Eigen::Vector3d xyz(const Tensor<float>& t, index_t row) {
  const float* p = t.data() + row * t.dim(-1);
  return Eigen::Vector3d(p[0], p[1], p[2]);
}
inline Eigen::Matrix3d mat(const Tensor<float>& t, index_t i) {
  Eigen::Matrix3d R;
  const float* p = t.data() + 9 * i;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) R(r, c) = p[3 * r + c];
  return R;
}
inline void put_mat(Tensor<float>& t, index_t i, const Eigen::Matrix3d& R) {
  float* p = t.data() + 9 * i;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) p[3 * r + c] = float(R(r, c));
}
}  // namespace skin_detail

// ---- rotations -------------------------------------------------------------------------------------

// The shortest-arc rotation taking direction a onto direction b (identity if either is ~0).
inline Eigen::Matrix3d shortest_arc_rotation(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  if (a.norm() < 1e-12 || b.norm() < 1e-12) return Eigen::Matrix3d::Identity();
  return Eigen::Quaterniond::FromTwoVectors(a, b).toRotationMatrix();
}
// argmin_R sum_i |R a_i - b_i|^2 over proper rotations (Kabsch, det +1).
inline Eigen::Matrix3d kabsch_rotation(const std::vector<Eigen::Vector3d>& a, const std::vector<Eigen::Vector3d>& b) {
  Eigen::Matrix3d H = Eigen::Matrix3d::Zero();
  for (std::size_t i = 0; i < a.size(); ++i) H += a[i] * b[i].transpose();
  Eigen::JacobiSVD<Eigen::Matrix3d> svd(H, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Eigen::Matrix3d D = Eigen::Matrix3d::Identity();
  if ((svd.matrixV() * svd.matrixU().transpose()).determinant() < 0) D(2, 2) = -1;
  return svd.matrixV() * D * svd.matrixU().transpose();
}

// The global rotation of joint j at frame t from keypoint positions pos(frame, joint), relative to frame
// `rest`: the bone to its only child turned by the shortest arc, the bones to several children by Kabsch;
// a leaf (no children) keeps `inherited` (its parent's global rotation, or the identity at the root).
// Shared by joint_motion_from_keypoints and pipeline/export.hpp's keypoints_to_bvh.
template <class Pos>
Eigen::Matrix3d joint_global_rotation(const Pos& pos, index_t rest, index_t t, int j, const std::vector<int>& children,
                                      const Eigen::Matrix3d& inherited) {
  if (children.size() == 1)
    return shortest_arc_rotation(pos(rest, children[0]) - pos(rest, j), pos(t, children[0]) - pos(t, j));
  if (children.empty()) return inherited;
  std::vector<Eigen::Vector3d> a, b;
  for (int c : children) {
    a.push_back(pos(rest, c) - pos(rest, j));
    b.push_back(pos(t, c) - pos(t, j));
  }
  return kabsch_rotation(a, b);
}

// (K, 3, 3) identity rotations.
inline Tensor<float> identity_rotations(index_t K) {
  Tensor<float> R = Tensor<float>::zeros({K, 3, 3});
  for (index_t k = 0; k < K; ++k)
    for (int d = 0; d < 3; ++d) R[9 * k + 4 * d] = 1.0f;
  return R;
}

// ---- skin weights ----------------------------------------------------------------------------------

// Influences per vertex: joints (V, M) and weights (V, M) >= 0 whose rows sum to 1. Unused slots have
// weight 0 and repeat slot 0's joint.
struct SkinWeights {
  Tensor<int> joints;
  Tensor<float> weights;
  index_t vertices() const { return weights.defined() ? weights.dim(0) : 0; }
  index_t influences() const { return weights.defined() ? weights.dim(1) : 0; }
};

// Throws unless w is (V, M) over joints [0, K) with finite non-negative weights summing to 1 (+- tol).
inline void check_skin_weights(const SkinWeights& w, index_t V, index_t K, const std::string& who, double tol = 1e-4) {
  MARIONETTE_CHECK(w.joints.defined() && w.weights.defined() && w.weights.rank() == 2 && w.joints.shape() == w.weights.shape(),
                   who, ": skin weights must be joints (V, M) and weights (V, M) of one shape, got ",
                   w.joints.defined() ? w.joints.shape().to_string() : "undefined", " and ",
                   skin_detail::shape_of(w.weights));
  MARIONETTE_CHECK(w.weights.dim(0) == V && w.weights.dim(1) >= 1, who, ": skin weights ", w.weights.shape(), " for ", V,
                   " vertices");
  const index_t M = w.weights.dim(1);
  for (index_t v = 0; v < V; ++v) {
    double s = 0;
    for (index_t m = 0; m < M; ++m) {
      const int j = w.joints[v * M + m];
      const float x = w.weights[v * M + m];
      MARIONETTE_CHECK(j >= 0 && j < K, who, ": vertex ", v, " is bound to joint ", j, " of a skeleton of ", K);
      MARIONETTE_CHECK(std::isfinite(x) && x >= 0, who, ": vertex ", v, " has weight ", x, " (must be finite and >= 0)");
      s += x;
    }
    MARIONETTE_CHECK(std::abs(s - 1) <= tol, who, ": the weights of vertex ", v, " sum to ", s, ", not 1");
  }
}

struct SkinOptions {
  double hardness = 8.0;   // H
  double threshold = 0.2;  // alpha below it: not a bone's child, skipped as a bone end point
};

// Spec 7's two-influence weights (see the file comment). points (V, >=3), keypoints (K, 4): xyz, alpha.
inline SkinWeights skin_weights(const Tensor<float>& points, const Tensor<float>& keypoints, const std::vector<int>& parents,
                                const SkinOptions& o = {}) {
  const std::string who = "skin_weights";
  MARIONETTE_CHECK(o.hardness >= 0 && std::isfinite(o.hardness), who, ": hardness ", o.hardness, " must be finite and >= 0");
  const index_t K = index_t(parents.size());
  tree_order(parents, who);
  const int root = tree_root(parents);
  skin_detail::check_points(points, 2, -1, "points", who);
  MARIONETTE_CHECK(keypoints.defined() && keypoints.rank() == 2 && keypoints.dim(1) == 4, who,
                   ": keypoints must be (K, 4) (x, y, z, intensity), got ", skin_detail::shape_of(keypoints));
  MARIONETTE_CHECK(keypoints.dim(0) == K, who, ": ", keypoints.dim(0), " keypoints for a skeleton of ", K, " joints");
  skin_detail::check_points(keypoints, 2, K, "keypoints", who);
  MARIONETTE_CHECK(points.dim(0) >= 1, who, ": no points");
  const index_t V = points.dim(0);

  std::vector<char> valid(static_cast<std::size_t>(K));
  std::vector<Eigen::Vector3d> mu(static_cast<std::size_t>(K)), bone(static_cast<std::size_t>(K));
  for (index_t k = 0; k < K; ++k) {
    MARIONETTE_CHECK(std::isfinite(keypoints[4 * k + 3]), who, ": keypoint ", k, " has a non-finite intensity");
    valid[std::size_t(k)] = keypoints[4 * k + 3] >= o.threshold;
    mu[std::size_t(k)] = skin_detail::xyz(keypoints, k);
  }
  std::vector<int> candidates;
  for (int k = 0; k < int(K); ++k) {
    if (k == root) {
      bone[std::size_t(k)] = mu[std::size_t(k)];
      continue;
    }
    int a = parents[std::size_t(k)];
    while (a != root && !valid[std::size_t(a)]) a = parents[std::size_t(a)];
    bone[std::size_t(k)] = 0.5 * (mu[std::size_t(k)] + mu[std::size_t(a)]);
    if (valid[std::size_t(k)]) candidates.push_back(k);
  }

  SkinWeights w;
  w.joints = Tensor<int>({V, 2});
  w.weights = Tensor<float>({V, 2});
  for (index_t v = 0; v < V; ++v) {
    const Eigen::Vector3d p = skin_detail::xyz(points, v);
    if (candidates.empty()) {  // nothing to skin to but the root: rigid
      w.joints[2 * v] = w.joints[2 * v + 1] = root;
      w.weights[2 * v] = 1.0f;
      w.weights[2 * v + 1] = 0.0f;
      continue;
    }
    int c = candidates[0];
    double best = (p - bone[std::size_t(c)]).squaredNorm();
    for (std::size_t i = 1; i < candidates.size(); ++i) {
      const double d = (p - bone[std::size_t(candidates[i])]).squaredNorm();
      if (d < best) {  // strict: ties keep the lower index
        best = d;
        c = candidates[i];
      }
    }
    const int q = parents[std::size_t(c)];
    const double x = o.hardness * ((p - mu[std::size_t(q)]).norm() - (p - mu[std::size_t(c)]).norm());
    // w_c = 1 / (1 + e^{-x}) and w_q = 1 / (1 + e^{x}), each in the form that cannot overflow.
    const double wc = x >= 0 ? 1 / (1 + std::exp(-x)) : std::exp(x) / (1 + std::exp(x));
    w.joints[2 * v] = c;
    w.joints[2 * v + 1] = q;
    w.weights[2 * v] = float(wc);
    w.weights[2 * v + 1] = float(1 - wc);
  }
  return w;
}

// Dense (V, K) weights, for tests and inspection.
inline Tensor<float> dense_weights(const SkinWeights& w, index_t K) {
  const index_t V = w.vertices(), M = w.influences();
  Tensor<float> d = Tensor<float>::zeros({V, K});
  for (index_t v = 0; v < V; ++v)
    for (index_t m = 0; m < M; ++m) d[v * K + w.joints[v * M + m]] += w.weights[v * M + m];
  return d;
}

// ---- FK and LBS ------------------------------------------------------------------------------------

// mu_root = root_t, mu_k = mu_parent(k) + R_{t,k} d_k. root (T, >=3), R (T, K, 3, 3) global rotations,
// offsets (K, >=3) (the root's is ignored). Returns (T, K, 3).
inline Tensor<float> fk_joint_positions(const Tensor<float>& root, const Tensor<float>& R, const Tensor<float>& offsets,
                                        const std::vector<int>& parents) {
  const std::string who = "fk_joint_positions";
  const std::vector<int> order = tree_order(parents, who);
  const index_t K = index_t(parents.size());
  skin_detail::check_points(root, 2, -1, "root positions", who);
  const index_t T = root.dim(0);
  skin_detail::check_rotations(R, 4, K, "rotations", who);
  MARIONETTE_CHECK(R.dim(0) == T, who, ": rotations ", R.shape(), " for ", T, " frames of root positions");
  skin_detail::check_points(offsets, 2, K, "offsets", who);
  Tensor<float> mu({T, K, 3});
  std::vector<Eigen::Vector3d> m(static_cast<std::size_t>(K));
  for (index_t t = 0; t < T; ++t) {
    for (int k : order) {
      const int p = parents[std::size_t(k)];
      m[std::size_t(k)] = p < 0 ? skin_detail::xyz(root, t)
                                : Eigen::Vector3d(m[std::size_t(p)] + skin_detail::mat(R, t * K + k) * skin_detail::xyz(offsets, k));
    }
    for (index_t k = 0; k < K; ++k)
      for (int c = 0; c < 3; ++c) mu[(t * K + k) * 3 + c] = float(m[std::size_t(k)][c]);
  }
  return mu;
}

// p'_t = sum_k w_k [R_{t,k} (R^rest_k)^T (p - mu^rest_k) + mu_{t,k}].
// points (V, >=3); rest_joints (K, >=3); rest_rot (K, 3, 3); joints (T, K, >=3); rot (T, K, 3, 3). -> (T, V, 3).
inline Tensor<float> linear_blend_skinning(const Tensor<float>& points, const SkinWeights& w, const Tensor<float>& rest_joints,
                                           const Tensor<float>& rest_rot, const Tensor<float>& joints, const Tensor<float>& rot) {
  const std::string who = "linear_blend_skinning";
  skin_detail::check_points(rest_joints, 2, -1, "rest joints", who);
  const index_t K = rest_joints.dim(0);
  skin_detail::check_points(points, 2, -1, "points", who);
  const index_t V = points.dim(0);
  skin_detail::check_rotations(rest_rot, 3, K, "rest rotations", who);
  skin_detail::check_points(joints, 3, K, "joints", who);
  const index_t T = joints.dim(0);
  skin_detail::check_rotations(rot, 4, K, "rotations", who);
  MARIONETTE_CHECK(rot.dim(0) == T, who, ": rotations ", rot.shape(), " for joints ", joints.shape());
  check_skin_weights(w, V, K, who);
  const index_t M = w.influences();
  Tensor<float> out({T, V, 3});
  std::vector<Eigen::Matrix3d> A(static_cast<std::size_t>(K));
  std::vector<Eigen::Vector3d> b(static_cast<std::size_t>(K));
  for (index_t t = 0; t < T; ++t) {
    // Per joint the affine map x -> A_k x + b_k, A_k = R_{t,k} (R^rest_k)^T, b_k = mu_{t,k} - A_k mu^rest_k.
    for (index_t k = 0; k < K; ++k) {
      A[std::size_t(k)] = skin_detail::mat(rot, t * K + k) * skin_detail::mat(rest_rot, k).transpose();
      b[std::size_t(k)] = skin_detail::xyz(joints, t * K + k) - A[std::size_t(k)] * skin_detail::xyz(rest_joints, k);
    }
    for (index_t v = 0; v < V; ++v) {
      const Eigen::Vector3d p = skin_detail::xyz(points, v);
      Eigen::Vector3d q = Eigen::Vector3d::Zero();
      for (index_t m = 0; m < M; ++m) {
        const double x = w.weights[v * M + m];
        if (x == 0) continue;
        const std::size_t k = std::size_t(w.joints[v * M + m]);
        q += x * (A[k] * p + b[k]);
      }
      for (int c = 0; c < 3; ++c) out[(t * V + v) * 3 + c] = float(q[c]);
    }
  }
  return out;
}

// ---- rotations from keypoint motion ----------------------------------------------------------------

// Spec 5's convention (see the file comment): global rotations (T, K, 3, 3) carrying rest (K, >=3) onto
// motion (T, K, >=3); fk_joint_positions(motion roots, R, rest bones) reproduces the motion's bone directions.
inline Tensor<float> bone_rotations(const Tensor<float>& rest, const Tensor<float>& motion, const std::vector<int>& parents) {
  const std::string who = "bone_rotations";
  const std::vector<int> order = tree_order(parents, who);
  const index_t K = index_t(parents.size());
  skin_detail::check_points(rest, 2, K, "rest keypoints", who);
  skin_detail::check_points(motion, 3, K, "keypoint motion", who);
  const index_t T = motion.dim(0);
  const int root = order[0];
  std::vector<int> root_children;
  for (int k = 0; k < int(K); ++k)
    if (parents[std::size_t(k)] == root) root_children.push_back(k);
  Tensor<float> R({T, K, 3, 3});
  for (index_t t = 0; t < T; ++t)
    for (index_t k = 0; k < K; ++k) {
      const int p = parents[std::size_t(k)];
      Eigen::Matrix3d g = Eigen::Matrix3d::Identity();
      if (p >= 0) {
        g = shortest_arc_rotation(skin_detail::xyz(rest, k) - skin_detail::xyz(rest, p),
                                  skin_detail::xyz(motion, t * K + k) - skin_detail::xyz(motion, t * K + p));
      } else if (!root_children.empty()) {
        std::vector<Eigen::Vector3d> a, b;
        for (int c : root_children) {
          a.push_back(skin_detail::xyz(rest, c) - skin_detail::xyz(rest, k));
          b.push_back(skin_detail::xyz(motion, t * K + c) - skin_detail::xyz(motion, t * K + k));
        }
        g = root_children.size() == 1 ? shortest_arc_rotation(a[0], b[0]) : kabsch_rotation(a, b);
      }
      skin_detail::put_mat(R, t * K + k, g);
    }
  return R;
}

// BVH's convention: what glTF's node hierarchy animates.
struct JointMotion {
  Tensor<float> rest_offsets;      // (K, 3): the root's rest position, then each joint's rest offset from its parent
  Tensor<float> rotations;         // (T, K, 4) local rotations, unit quaternions (x, y, z, w), sign-continuous over t
  Tensor<float> root_translation;  // (T, 3) the root's position per frame
};

// kp (T, K, >=3) keypoint motion; the rest pose is frame rest_frame (see the file comment; the same
// rotations as pipeline/export.hpp keypoints_to_bvh).
inline JointMotion joint_motion_from_keypoints(const Tensor<float>& kp, const std::vector<int>& parents, int rest_frame = 0) {
  const std::string who = "joint_motion_from_keypoints";
  const std::vector<int> order = tree_order(parents, who);
  const index_t K = index_t(parents.size());
  skin_detail::check_points(kp, 3, K, "keypoint motion", who);
  const index_t T = kp.dim(0);
  MARIONETTE_CHECK(T >= 1, who, ": no frames");
  MARIONETTE_CHECK(rest_frame >= 0 && rest_frame < T, who, ": rest frame ", rest_frame, " out of range (", T, " frames)");
  const int root = order[0];
  std::vector<std::vector<int>> children(static_cast<std::size_t>(K));
  for (int k = 0; k < int(K); ++k)
    if (k != root) children[std::size_t(parents[std::size_t(k)])].push_back(k);
  auto pos = [&](index_t t, int k) { return skin_detail::xyz(kp, t * K + k); };
  JointMotion m;
  m.rest_offsets = Tensor<float>({K, 3});
  for (int k = 0; k < int(K); ++k) {
    const int p = parents[std::size_t(k)];
    const Eigen::Vector3d o = p < 0 ? pos(rest_frame, k) : Eigen::Vector3d(pos(rest_frame, k) - pos(rest_frame, p));
    for (int c = 0; c < 3; ++c) m.rest_offsets[3 * k + c] = float(o[c]);
  }
  m.rotations = Tensor<float>({T, K, 4});
  m.root_translation = Tensor<float>({T, 3});
  std::vector<Eigen::Matrix3d> G(static_cast<std::size_t>(K));
  for (index_t t = 0; t < T; ++t) {
    for (int j : order) {
      const int p = parents[std::size_t(j)];
      const Eigen::Matrix3d g = joint_global_rotation(pos, rest_frame, t, j, children[std::size_t(j)],
                                                      p < 0 ? Eigen::Matrix3d::Identity() : G[std::size_t(p)]);
      G[std::size_t(j)] = g;
      const Eigen::Matrix3d local = p < 0 ? g : Eigen::Matrix3d(G[std::size_t(p)].transpose() * g);
      Eigen::Quaterniond q(local);
      q.normalize();
      float* dst = m.rotations.data() + (t * K + j) * 4;
      if (t > 0) {  // keep q and -q choices continuous, so that interpolation takes the short way
        const float* prev = dst - K * 4;
        if (prev[0] * q.x() + prev[1] * q.y() + prev[2] * q.z() + prev[3] * q.w() < 0) q.coeffs() = -q.coeffs();
      }
      dst[0] = float(q.x());
      dst[1] = float(q.y());
      dst[2] = float(q.z());
      dst[3] = float(q.w());
    }
    for (int c = 0; c < 3; ++c) m.root_translation[3 * t + c] = float(pos(t, root)[c]);
  }
  return m;
}

}  // namespace marionette
