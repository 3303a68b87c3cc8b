// geometry/skinning.hpp: spec 7's skin weights (two influences, H = 8, threshold 0.2, bone points at
// the nearest valid ancestor, the original parent kept), LBS on a two-bone cylinder whose child bone
// turns 90 degrees, identity motion, FK with global rotations, rotations recovered from keypoint motion
// in both conventions, and bad input. No model and no pipeline headers: this compiles in seconds.
#include <marionette/geometry/skinning.hpp>

#include <cmath>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
constexpr double kRigidNearChild = 0.01;  // vertices past 0.82 of the child bone: w_parent < 5e-3 times a displacement ~1.2
constexpr double kDirection = 1e-5;    // bone directions recovered through float rotations


// A cylinder of radius 0.1 along y from 0 to 2: rings of 12 vertices every 0.05.
Tensor<float> cylinder() {
  const int rings = 41, seg = 12;
  Tensor<float> p({rings * seg, 3});
  for (int r = 0; r < rings; ++r)
    for (int s = 0; s < seg; ++s) {
      const double a = 2 * M_PI * s / seg;
      const index_t i = r * seg + s;
      p[3 * i] = float(0.1 * std::cos(a));
      p[3 * i + 1] = float(0.05 * r);
      p[3 * i + 2] = float(0.1 * std::sin(a));
    }
  return p;
}

Eigen::Matrix3d rot_z(double deg) { return Eigen::AngleAxisd(deg * M_PI / 180, Eigen::Vector3d::UnitZ()).toRotationMatrix(); }

Tensor<float> rotations_of(const std::vector<Eigen::Matrix3d>& R, index_t T = 1) {
  const index_t K = index_t(R.size());
  Tensor<float> t({T, K, 3, 3});
  for (index_t f = 0; f < T; ++f)
    for (index_t k = 0; k < K; ++k)
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) t[((f * K + k) * 3 + r) * 3 + c] = float(R[std::size_t(k)](r, c));
  return t;
}
Eigen::Vector3d row3(const Tensor<float>& t, index_t i) {
  const index_t C = t.dim(-1);
  return Eigen::Vector3d(t[i * C], t[i * C + 1], t[i * C + 2]);
}
Eigen::Matrix3d random_rotation(Rng& rng) {
  Eigen::Quaterniond q(rng.normal(), rng.normal(), rng.normal(), rng.normal());
  return q.normalized().toRotationMatrix();
}
}  // namespace

TEST_CASE("skin_weights: two influences per vertex, rows sum to 1, the root and the elbow hold the lower half") {
  const Tensor<float> p = cylinder();
  const SkinWeights w = skin_weights(p, arm_keypoints(), kArmParents);
  REQUIRE(w.influences() == 2);
  REQUIRE(w.vertices() == p.dim(0));
  const Tensor<float> d = dense_weights(w, 3);
  for (index_t v = 0; v < p.dim(0); ++v) {
    int nonzero = 0;
    double s = 0;
    for (index_t k = 0; k < 3; ++k) {
      s += d[v * 3 + k];
      nonzero += d[v * 3 + k] > 0;
    }
    CHECK(std::abs(s - 1) < tol::kWeightSum);
    CHECK(nonzero <= 2);
    const double y = p[3 * v + 1];
    // Nearest bone point: (0, 0.5, 0) below y = 1 (child 1, parent 0), (0, 1.5, 0) above (child 2, parent 1).
    if (y < 0.99) {
      CHECK(w.joints[2 * v] == 1);
      CHECK(w.joints[2 * v + 1] == 0);
    } else if (y > 1.01) {
      CHECK(w.joints[2 * v] == 2);
      CHECK(w.joints[2 * v + 1] == 1);
    }
  }
  // The formula for one vertex: w_c = e^{-H d_c} / (e^{-H d_c} + e^{-H d_p}).
  const index_t v = 30 * 12;  // ring at y = 1.5, angle 0: (0.1, 1.5, 0)
  const double dc = std::hypot(0.1, 0.5), dp = std::hypot(0.1, 0.5);
  CHECK(std::abs(w.weights[2 * v] - std::exp(-8 * dc) / (std::exp(-8 * dc) + std::exp(-8 * dp))) < tol::kFloatExact);
  const index_t u = 36 * 12;  // y = 1.8: d_c to the tip 0.2236, d_p to the elbow 0.806
  const double uc = std::hypot(0.1, 0.2), up = std::hypot(0.1, 0.8);
  CHECK(std::abs(w.weights[2 * u] - std::exp(-8 * uc) / (std::exp(-8 * uc) + std::exp(-8 * up))) < tol::kFloatExact);
}

TEST_CASE("skin_weights: keypoints below the 0.2 threshold are never a bone's child") {
  const Tensor<float> p = cylinder();
  // A dim tip (0.1 < 0.2): the only candidate child is the elbow, so the tip gets no weight anywhere.
  const SkinWeights w = skin_weights(p, arm_keypoints(0.1f), kArmParents);
  const Tensor<float> d = dense_weights(w, 3);
  for (index_t v = 0; v < p.dim(0); ++v) {
    CHECK(w.joints[2 * v] == 1);
    CHECK(d[v * 3 + 2] == 0.0f);
  }
  // At exactly the threshold the joint counts as valid (alpha >= 0.2).
  const SkinWeights w2 = skin_weights(p, arm_keypoints(0.2f), kArmParents);
  CHECK(w2.joints[2 * (40 * 12)] == 2);

  // Chain 0 -> 1 -> 2 -> 3 along y with keypoint 1 dim: bone 2's point is the midpoint to its nearest
  // valid ancestor 0, i.e. (0, 1, 0), not (0, 1.5, 0), and its second influence is still its original
  // parent 1 (vis_retarget.py does not re-link it).
  const Tensor<float> kp = Tensor<float>::from({4, 4}, {0, 0, 0, 1, 0, 1, 0, 0.05f, 0, 2, 0, 1, 0, 3, 0, 1});
  const std::vector<int> par = {-1, 0, 1, 2};
  const Tensor<float> q = Tensor<float>::from({2, 3}, {0.01f, 1.9f, 0, 0.01f, 1.2f, 0});
  const SkinWeights wq = skin_weights(q, kp, par);
  CHECK(wq.joints[0] == 3);  // (0,1.9): bone point 3 (0, 2.5) is 0.6 away, bone point 2 (0, 1) 0.9
  CHECK(wq.joints[1] == 2);
  CHECK(wq.joints[2] == 2);  // (0,1.2): bone point 2 (0, 1)
  CHECK(wq.joints[3] == 1);  // the dim original parent
}

TEST_CASE("skin_weights: guards the code lacks (dim root, nothing valid, far vertices)") {
  const Tensor<float> p = cylinder();
  // A dim root: the ancestor walk stops at the root instead of looping.
  Tensor<float> kp = arm_keypoints();
  kp[3] = 0.0f;
  const SkinWeights w = skin_weights(p, kp, kArmParents);
  check_skin_weights(w, p.dim(0), 3, "test");
  // Nothing valid but the root: every vertex rigidly on the root.
  Tensor<float> dim = arm_keypoints(0.0f);
  dim[7] = 0.0f;
  const SkinWeights r = skin_weights(p, dim, kArmParents);
  for (index_t v = 0; v < p.dim(0); ++v) {
    CHECK(r.joints[2 * v] == 0);
    CHECK(r.weights[2 * v] == 1.0f);
    CHECK(r.weights[2 * v + 1] == 0.0f);
  }
  // A vertex 1000 units away: exp(+H d) would overflow; the logistic form gives finite weights.
  const Tensor<float> far = Tensor<float>::from({1, 3}, {1000, 0.5f, 0});
  const SkinWeights f = skin_weights(far, arm_keypoints(), kArmParents);
  CHECK(std::isfinite(f.weights[0]));
  CHECK(std::abs(f.weights[0] + f.weights[1] - 1) < tol::kWeightSum);
}

TEST_CASE("LBS: turning the child bone 90 degrees moves the vertices near it rigidly and leaves the root half in place") {
  const Tensor<float> p = cylinder();
  const Tensor<float> kp = arm_keypoints();
  const SkinWeights w = skin_weights(p, kp, kArmParents);
  // Spec 5's FK convention: R_2 turns bone elbow -> tip. New joints by FK with the same bone offsets.
  const std::vector<Eigen::Matrix3d> R = {Eigen::Matrix3d::Identity(), Eigen::Matrix3d::Identity(), rot_z(90)};
  const Tensor<float> rot = rotations_of(R);
  const Tensor<float> offsets = Tensor<float>::from({3, 3}, {0, 0, 0, 0, 1, 0, 0, 1, 0});
  const Tensor<float> root = Tensor<float>::zeros({1, 3});
  const Tensor<float> mu = fk_joint_positions(root, rot, offsets, kArmParents);
  CHECK((row3(mu, 2) - Eigen::Vector3d(-1, 1, 0)).norm() < tol::kFloatExact);
  const Tensor<float> out = linear_blend_skinning(p, w, kp, identity_rotations(3), mu, rot);
  REQUIRE(out.shape() == Shape({1, p.dim(0), 3}));
  int near_child = 0, near_root = 0;
  for (index_t v = 0; v < p.dim(0); ++v) {
    const Eigen::Vector3d x = row3(p, v), y = row3(out, v);
    if (x.y() < 0.99) {  // weights only on joints 0 and 1, which did not move
      CHECK((y - x).norm() < tol::kFloatExact);
      ++near_root;
    } else if (x.y() > 1.82) {  // the rigid rotation about the elbow
      const Eigen::Vector3d e = Eigen::Vector3d(0, 1, 0) + rot_z(90) * (x - Eigen::Vector3d(0, 1, 0));
      CHECK((y - e).norm() < kRigidNearChild);
      ++near_child;
    }
  }
  CHECK(near_root == 20 * 12);
  CHECK(near_child == 4 * 12);
  // The tip ring's centre ends at the new tip.
  Eigen::Vector3d c = Eigen::Vector3d::Zero();
  for (index_t s = 0; s < 12; ++s) c += row3(out, 40 * 12 + s) / 12.0;
  CHECK((c - Eigen::Vector3d(-1, 1, 0)).norm() < kRigidNearChild);
}

TEST_CASE("LBS: identity motion reproduces the mesh, whatever the rest rotations") {
  const Tensor<float> p = cylinder();
  const Tensor<float> kp = arm_keypoints();
  const SkinWeights w = skin_weights(p, kp, kArmParents);
  Rng rng(5);
  std::vector<Eigen::Matrix3d> R;
  for (int k = 0; k < 3; ++k) R.push_back(random_rotation(rng));
  const Tensor<float> rest_rot = rotations_of(R).reshape(std::vector<index_t>{3, 3, 3});
  Tensor<float> joints({4, 3, 4});  // 4 identical frames: joints at rest, the rest rotations
  for (index_t t = 0; t < 4; ++t) std::copy_n(kp.data(), 12, joints.data() + 12 * t);
  const Tensor<float> out = linear_blend_skinning(p, w, kp, rest_rot, joints, rotations_of(R, 4));
  for (index_t t = 0; t < 4; ++t)
    for (index_t v = 0; v < p.dim(0); ++v) CHECK((row3(out, t * p.dim(0) + v) - row3(p, v)).norm() < tol::kFloatExact);
}

TEST_CASE("bone_rotations: FK with the rest bones reproduces the motion's bone directions (spec 5 convention)") {
  // A branching tree: 0 root with children 1 and 3; 1 -> 2; 3 -> 4.
  const std::vector<int> par = {-1, 0, 1, 0, 3};
  Rng rng(9);
  const Tensor<float> rest = Tensor<float>::uniform({5, 3}, rng);
  const Tensor<float> motion = Tensor<float>::uniform({3, 5, 3}, rng);
  const Tensor<float> R = bone_rotations(rest, motion, par);
  Tensor<float> off({5, 3}), root({3, 3});
  for (index_t k = 0; k < 5; ++k) {
    const Eigen::Vector3d o = par[std::size_t(k)] < 0 ? Eigen::Vector3d::Zero() : Eigen::Vector3d(row3(rest, k) - row3(rest, par[std::size_t(k)]));
    for (int c = 0; c < 3; ++c) off[3 * k + c] = float(o[c]);
  }
  for (index_t t = 0; t < 3; ++t)
    for (int c = 0; c < 3; ++c) root[3 * t + c] = motion[(t * 5) * 3 + c];
  const Tensor<float> mu = fk_joint_positions(root, R, off, par);
  for (index_t t = 0; t < 3; ++t)
    for (index_t k = 1; k < 5; ++k) {
      const int q = par[std::size_t(k)];
      const Eigen::Vector3d a = (row3(mu, t * 5 + k) - row3(mu, t * 5 + q)).normalized();
      const Eigen::Vector3d b = (row3(motion, t * 5 + k) - row3(motion, t * 5 + q)).normalized();
      CHECK((a - b).norm() < kDirection);
      // ... with the rest bone lengths.
      CHECK(std::abs((row3(mu, t * 5 + k) - row3(mu, t * 5 + q)).norm() - (row3(rest, k) - row3(rest, q)).norm()) < kDirection);
    }
}

TEST_CASE("joint_motion_from_keypoints: BVH-style local rotations; the rest frame is the identity; FK reproduces a chain") {
  const std::vector<int> par = {-1, 0, 1, 2};  // a chain: every joint but the leaf has one child
  Rng rng(4);
  const Tensor<float> kp = Tensor<float>::uniform({5, 4, 4}, rng);  // C = 4: the intensity column is ignored
  const JointMotion m = joint_motion_from_keypoints(kp, par, 2);
  REQUIRE(m.rotations.shape() == Shape({5, 4, 4}));
  for (index_t j = 0; j < 4; ++j) CHECK(std::abs(std::abs(m.rotations[(2 * 4 + j) * 4 + 3]) - 1) < tol::kFloatExact);
  for (index_t t = 0; t < 5; ++t) {
    // FK in BVH's convention: x_c = x_j + G_j offset_c, G_j = G_parent * local_j.
    std::vector<Eigen::Matrix3d> G(4);
    std::vector<Eigen::Vector3d> x(4);
    for (int j = 0; j < 4; ++j) {
      const float* q = m.rotations.data() + (t * 4 + j) * 4;
      CHECK(std::abs(Eigen::Vector4d(q[0], q[1], q[2], q[3]).norm() - 1) < tol::kFloatExact);
      if (t > 0) {  // sign continuity
        const float* r = q - 16;
        CHECK(q[0] * r[0] + q[1] * r[1] + q[2] * r[2] + q[3] * r[3] >= 0);
      }
      const Eigen::Matrix3d L = Eigen::Quaterniond(q[3], q[0], q[1], q[2]).toRotationMatrix();
      const int p = par[std::size_t(j)];
      G[std::size_t(j)] = p < 0 ? L : Eigen::Matrix3d(G[std::size_t(p)] * L);
      x[std::size_t(j)] = p < 0 ? Eigen::Vector3d(m.root_translation[3 * t], m.root_translation[3 * t + 1], m.root_translation[3 * t + 2])
                                : Eigen::Vector3d(x[std::size_t(p)] + G[std::size_t(p)] * row3(m.rest_offsets, j));
    }
    for (int j = 1; j < 4; ++j) {
      const int p = par[std::size_t(j)];
      const Eigen::Vector3d a = (x[std::size_t(j)] - x[std::size_t(p)]).normalized();
      const Eigen::Vector3d b = (row3(kp, t * 4 + j) - row3(kp, t * 4 + p)).normalized();
      CHECK((a - b).norm() < kDirection);
    }
    CHECK((x[0] - row3(kp, t * 4)).norm() < tol::kFloatExact);
  }
}

TEST_CASE("skinning: bad input gives errors that name the function and the problem") {
  const Tensor<float> p = cylinder();
  CHECK(error_message([&] { skin_weights(p, arm_keypoints(), {-1, 0}); }).find("3 keypoints for a skeleton of 2 joints") !=
        std::string::npos);
  CHECK(error_message([&] { skin_weights(p, arm_keypoints(), {-1, 2, 1}); }).find("do not reach the root") != std::string::npos);
  CHECK(error_message([&] { skin_weights(p, arm_keypoints(), {-1, -1, 1}); }).find("are both roots") != std::string::npos);
  CHECK(error_message([&] { skin_weights(Tensor<float>({0, 3}), arm_keypoints(), kArmParents); }).find("no points") !=
        std::string::npos);
  Tensor<float> bad = p.clone();
  bad[4] = std::numeric_limits<float>::quiet_NaN();
  CHECK(error_message([&] { skin_weights(bad, arm_keypoints(), kArmParents); }).find("points has a non-finite coordinate (row 1)") !=
        std::string::npos);
  const SkinWeights w = skin_weights(p, arm_keypoints(), kArmParents);
  const Tensor<float> rot = rotations_of({Eigen::Matrix3d::Identity(), Eigen::Matrix3d::Identity()});
  CHECK(error_message([&] { linear_blend_skinning(p, w, arm_keypoints(), identity_rotations(3), arm_keypoints().reshape(std::vector<index_t>{1, 3, 4}), rot); })
            .find("rotations must be (T, 3, 3, 3)") != std::string::npos);
  SkinWeights w2 = w;
  w2.weights = w.weights.clone();
  w2.weights[0] = 0.5f;
  CHECK(error_message([&] {
          linear_blend_skinning(p, w2, arm_keypoints(), identity_rotations(3), arm_keypoints().reshape(std::vector<index_t>{1, 3, 4}),
                                rotations_of({Eigen::Matrix3d::Identity(), Eigen::Matrix3d::Identity(), Eigen::Matrix3d::Identity()}));
        }).find("the weights of vertex 0 sum to") != std::string::npos);
}
