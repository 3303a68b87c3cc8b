// geometry/knn.hpp (the nanoflann 1.4.3 wrapper) and eval/metrics.hpp (spec §7): hand-computed small
// cases, brute-force oracles, the empty-set rules.
#include <marionette/eval/metrics.hpp>
#include <marionette/geometry/knn.hpp>

#include "testing.hpp"

using namespace marionette;
using mt_test::error_message;

namespace {

constexpr double kExact = mt_test::tol::kExactDouble;  // sums of a few exactly representable terms
constexpr double kFloatDist = 1e-5;                    // float-tree squared distances vs double brute force

template <class T>
double brute_sq(const T* a, const T* b) {
  double d = 0;
  for (int c = 0; c < 3; ++c) d += (double(a[c]) - double(b[c])) * (double(a[c]) - double(b[c]));
  return d;
}

// Brute-force Chamfer, the definition itself.
double brute_chamfer(const Tensor<double>& a, const Tensor<double>& b) {
  auto one_way = [](const Tensor<double>& p, const Tensor<double>& q) {
    double s = 0;
    for (index_t i = 0; i < p.dim(0); ++i) {
      double m = std::numeric_limits<double>::infinity();
      for (index_t j = 0; j < q.dim(0); ++j) m = std::min(m, brute_sq(p.data() + 3 * i, q.data() + 3 * j));
      s += m;
    }
    return s / double(p.dim(0));
  };
  return one_way(a, b) + one_way(b, a);
}

Tensor<double> pts(const std::vector<std::array<double, 3>>& v) {
  std::vector<double> flat;
  for (auto& p : v) flat.insert(flat.end(), p.begin(), p.end());
  return Tensor<double>::from(Shape{index_t(v.size()), 3}, flat);
}

}  // namespace

TEST_CASE_TEMPLATE("knn: nearest, knn and radius agree with brute force", T, float, double) {
  Rng rng(11);
  const index_t n = 500;
  const Tensor<T> P = Tensor<T>::uniform(Shape{n, 4}, rng);  // 4 columns: the 4th is ignored
  const KdTree3<T> tree(P, 8);
  CHECK(tree.size() == n);
  for (int q = 0; q < 50; ++q) {
    const T query[3] = {T(rng.uniform(-1.2, 1.2)), T(rng.uniform(-1.2, 1.2)), T(rng.uniform(-1.2, 1.2))};
    std::vector<std::pair<double, index_t>> all;
    for (index_t i = 0; i < n; ++i) all.push_back({brute_sq(query, P.data() + 4 * i), i});
    std::sort(all.begin(), all.end());
    const Neighbor<T> nn = tree.nearest(query);
    CHECK(nn.index == all[0].second);
    CHECK(std::abs(double(nn.dist_sq) - all[0].first) < kFloatDist);
    const auto five = tree.knn(query, 5);
    REQUIRE(five.size() == 5);
    for (int i = 0; i < 5; ++i) CHECK(five[i].index == all[i].second);
    const T r = T(0.3);
    const auto near = tree.radius(query, r);
    std::size_t expect = 0;
    for (auto& a : all) expect += a.first < double(r) * double(r) - kFloatDist;
    CHECK(near.size() >= expect);
    for (std::size_t i = 0; i < near.size(); ++i) {
      CHECK(double(near[i].dist_sq) < double(r) * double(r));
      if (i) CHECK(near[i - 1].dist_sq <= near[i].dist_sq);
    }
  }
}

TEST_CASE("knn: ties prefer the lower index; empty trees; bad shapes") {
  // Three copies of the same point at indices 2, 5, 7 and far-away others.
  Tensor<double> P = Tensor<double>::zeros(Shape{9, 3});
  for (index_t i = 0; i < 9; ++i) P[i * 3] = 10.0 + double(i);
  for (index_t i : {7, 2, 5}) P[i * 3] = 0.5;
  const KdTree3<double> tree(P, 1);
  const double q[3] = {0, 0, 0};
  CHECK(tree.nearest(q).index == 2);
  const auto two = tree.knn(q, 2);
  CHECK(two[0].index == 2);
  CHECK(two[1].index == 5);
  const auto r = tree.radius(q, 1.0);
  REQUIRE(r.size() == 3);
  CHECK(r[0].index == 2);
  CHECK(r[2].index == 7);
  CHECK(tree.knn(q, 100).size() == 9);

  const KdTree3<double> empty(Tensor<double>::zeros(Shape{0, 3}));
  CHECK(empty.knn(q, 3).empty());
  CHECK(empty.radius(q, 1.0).empty());
  CHECK(error_message([&] { empty.nearest(q); }).find("empty") != std::string::npos);
  CHECK(error_message([] { KdTree3<double> t(Tensor<double>::zeros(Shape{4, 2})); })
            .find("KdTree3: points must be (N, C) with C >= 3, got (4, 2)") != std::string::npos);
}

TEST_CASE("chamfer: identical sets, hand-computed cases, brute force") {
  const Tensor<double> a = pts({{0, 0, 0}, {1, 2, 3}, {-1, 0.5, 2}});
  CHECK(chamfer_distance(a, a) == 0.0);
  // {0} vs {(1,0,0), (3,0,0)}: 0 -> 1 (mean 1); back: 1 and 9 (mean 5). Total 6.
  CHECK(std::abs(chamfer_distance(pts({{0, 0, 0}}), pts({{1, 0, 0}, {3, 0, 0}})) - 6.0) < kExact);
  // {(0,0,0), (2,0,0)} vs {(0,1,0)}: 1 and 5 (mean 3); back: 1. Total 4.
  CHECK(std::abs(chamfer_distance(pts({{0, 0, 0}, {2, 0, 0}}), pts({{0, 1, 0}})) - 4.0) < kExact);
  Rng rng(5);
  const Tensor<double> p = Tensor<double>::uniform(Shape{300, 3}, rng), q = Tensor<double>::normal(Shape{211, 3}, rng);
  CHECK(std::abs(chamfer_distance(p, q) - brute_chamfer(p, q)) < kExact * 100);
  CHECK(std::abs(chamfer_distance(p.cast<float>(), q.cast<float>()) - brute_chamfer(p, q)) < 1e-6);
  CHECK(error_message([] { chamfer_distance(Tensor<double>::zeros(Shape{0, 3}), Tensor<double>::zeros(Shape{2, 3})); })
            .find("empty point set") != std::string::npos);
  // The empty-set rule of the voxel metrics.
  const ChamferTerm both = chamfer_term(Tensor<double>::zeros(Shape{0, 3}), Tensor<double>::zeros(Shape{0, 3}));
  CHECK(both.value == 0.0);
  CHECK_FALSE(both.skipped);
  const ChamferTerm one = chamfer_term(Tensor<double>::zeros(Shape{0, 3}), a);
  CHECK(one.skipped);
  CHECK(std::isnan(one.value));
}

TEST_CASE("voxel chamfer: the linspace coordinates, a one-voxel shift, empty frames") {
  const index_t G = 64;
  Tensor<float> v = Tensor<float>::zeros(Shape{G, G, G});
  v.at({0, 1, 63}) = 1.0f;
  v.at({5, 6, 7}) = 0.4f;  // below the 0.5 threshold
  const Tensor<double> c = occupied_voxel_coords(v);
  REQUIRE(c.shape() == Shape({1, 3}));
  CHECK(c[0] == -1.0);
  CHECK(std::abs(c[1] - (1.0 / 31.5 - 1.0)) < kExact);  // index / 31.5 - 1
  CHECK(c[2] == 1.0);

  // Two frames: frame 0 a voxel shifted by one cell along x; frame 1 identical.
  Tensor<float> gt = Tensor<float>::zeros(Shape{2, G, G, G}), rec = Tensor<float>::zeros(Shape{2, G, G, G});
  gt.at({0, 10, 20, 30}) = 1;
  rec.at({0, 11, 20, 30}) = 0.7f;
  gt.at({1, 3, 3, 3}) = 1;
  rec.at({1, 3, 3, 3}) = 1;
  const VoxelChamfer r = voxel_chamfer(gt, rec);
  const double cell = 2.0 / 63.0;
  CHECK(r.frames == 2);
  CHECK(r.skipped == 0);
  CHECK(std::abs(r.per_frame[0] - 2 * cell * cell) < kExact);
  CHECK(r.per_frame[1] == 0.0);
  CHECK(std::abs(r.mean - cell * cell) < kExact);

  // Empty frames: both empty -> 0 (kept); one empty -> skipped and out of the mean.
  Tensor<float> g2 = Tensor<float>::zeros(Shape{3, 4, 4, 4}), p2 = Tensor<float>::zeros(Shape{3, 4, 4, 4});
  g2.at({1, 0, 0, 0}) = 1;  // frame 1: prediction empty
  g2.at({2, 1, 1, 1}) = 1;
  p2.at({2, 1, 1, 2}) = 1;  // frame 2: one cell (2/3) apart
  const VoxelChamfer e = voxel_chamfer(g2, p2);
  CHECK(e.skipped == 1);
  CHECK(e.per_frame[0] == 0.0);
  CHECK(std::isnan(e.per_frame[1]));
  const double c3 = 2.0 / 3.0;
  CHECK(std::abs(e.mean - (0.0 + 2 * c3 * c3) / 2) < kExact);
  CHECK(error_message([&] { voxel_chamfer(g2, gt); }).find("same shape") != std::string::npos);
}

TEST_CASE("motion chamfer (M-CD, Eq. 22): a moving voxel, static clips, the skipped terms") {
  const index_t G = 8;
  const double cell = 2.0 / 7.0;
  auto clip = [&](const std::vector<std::array<index_t, 3>>& cells) {
    Tensor<float> v = Tensor<float>::zeros(Shape{index_t(cells.size()), G, G, G});
    for (index_t t = 0; t < index_t(cells.size()); ++t) v.at({t, cells[t][0], cells[t][1], cells[t][2]}) = 1;
    return v;
  };
  // GT: a voxel moves +x each frame; V+_t = {new cell}, V-_t = {old cell}.
  const Tensor<float> gt = clip({{1, 1, 1}, {2, 1, 1}, {3, 1, 1}});
  SUBCASE("perfect prediction") {
    const MotionChamfer m = motion_chamfer(gt, gt);
    CHECK(m.value == 0.0);
    CHECK(m.terms == 4);
    CHECK(m.skipped == 0);
    CHECK(m.empty == 0);
  }
  SUBCASE("prediction one cell off in y at every frame") {
    const MotionChamfer m = motion_chamfer(gt, clip({{1, 2, 1}, {2, 2, 1}, {3, 2, 1}}));
    // Every term: one point each side, one cell apart: CD = 2 cell^2. value = mean(+) + mean(-) = 4 cell^2.
    CHECK(std::abs(m.plus[0] - 2 * cell * cell) < kExact);
    CHECK(std::abs(m.value - 4 * cell * cell) < kExact);
  }
  SUBCASE("static GT and static prediction: every term has two empty sets, value 0") {
    const Tensor<float> still = clip({{1, 1, 1}, {1, 1, 1}, {1, 1, 1}});
    const MotionChamfer m = motion_chamfer(still, still);
    CHECK(m.value == 0.0);
    CHECK(m.empty == 4);
    CHECK(m.skipped == 0);
  }
  SUBCASE("a prediction that does not move skips every term of a moving GT") {
    const MotionChamfer m = motion_chamfer(gt, clip({{1, 1, 1}, {1, 1, 1}, {1, 1, 1}}));
    CHECK(m.skipped == 4);
    CHECK(m.value == 0.0);
    CHECK(std::isnan(m.plus[0]));
  }
  SUBCASE("some terms skipped: the mean runs over the evaluated ones") {
    // Prediction moves only in the second step: V+_1, V-_1 skipped; step 2 exact.
    const MotionChamfer m = motion_chamfer(gt, clip({{2, 1, 1}, {2, 1, 1}, {3, 1, 1}}));
    CHECK(m.skipped == 2);
    CHECK(m.value == 0.0);
    CHECK(m.plus[1] == 0.0);
  }
  CHECK(error_message([&] { motion_chamfer(Tensor<float>::zeros(Shape{1, 4, 4, 4}), Tensor<float>::zeros(Shape{1, 4, 4, 4})); })
            .find("T >= 2") != std::string::npos);
}

TEST_CASE("SC-score (Eq. 21): identity, a constructed 0.5, exclusion, accumulation, distances") {
  SUBCASE("keypoints equal to the joints give 1.0, the identity assignment and zero distances") {
    Rng rng(2);
    const int T = 6, J = 5;
    const Tensor<double> joints = Tensor<double>::uniform(Shape{T, J, 3}, rng);
    Tensor<double> kp(Shape{T, J, 4});
    for (index_t i = 0; i < T * J; ++i) {
      for (int c = 0; c < 3; ++c) kp[i * 4 + c] = joints[i * 3 + c];
      kp[i * 4 + 3] = 1.0;
    }
    ScScoreAccumulator sc(J, J);
    sc.add(joints, kp);
    const ScScore r = sc.result(1.7);
    CHECK(r.score == 1.0);
    for (int j = 0; j < J; ++j) {
      CHECK(r.assignment[j] == j);
      CHECK(r.joint_distance[j] == 0.0);
    }
    CHECK(r.mean_distance == 0.0);
    CHECK(r.mean_distance_fraction == 0.0);
    CHECK(r.frames == T);
  }
  SUBCASE("keypoints in one clump score 1.0 on one distinct keypoint; spread ones count each") {
    // Three joints moving apart; five keypoints near the origin, all joints nearest keypoint 2 in every frame.
    const int T = 5, J = 3, K = 5;
    Tensor<double> joints = Tensor<double>::zeros(Shape{T, J, 3});
    Tensor<double> kp = Tensor<double>::zeros(Shape{T, K, 4});
    for (int t = 0; t < T; ++t) {
      for (int j = 0; j < J; ++j) joints.at({t, j, 0}) = double(j) * (1.0 + 0.1 * t);
      for (int k = 0; k < K; ++k) kp.at({t, k, 0}) = k == 2 ? 0.001 : -0.01 * (k + 1), kp.at({t, k, 3}) = 1.0;
    }
    ScScoreAccumulator clump(J, K);
    clump.add(joints, kp);
    const ScScore c = clump.result(2.0);
    CHECK(c.score == 1.0);
    CHECK(c.assignment == std::vector<int>({2, 2, 2}));
    CHECK(c.distinct_keypoints == 1);
    for (int t = 0; t < T; ++t)  // keypoints 0, 3, 4 on the joints: three distinct, SC still 1.0
      for (int j = 0; j < J; ++j) kp.at({t, j == 0 ? 0 : j + 2, 0}) = joints.at({t, j, 0});
    ScScoreAccumulator spread(J, K);
    spread.add(joints, kp);
    const ScScore s = spread.result(2.0);
    CHECK(s.score == 1.0);
    CHECK(s.assignment == std::vector<int>({0, 3, 4}));
    CHECK(s.distinct_keypoints == 3);
  }
  SUBCASE("a joint nearest to keypoint 0 in half the frames and to keypoint 1 in the other half: 0.5") {
    // One joint at the origin; keypoints at x = +-1 with the closer one alternating.
    const int T = 4;
    Tensor<double> joints = Tensor<double>::zeros(Shape{T, 1, 3});
    Tensor<double> kp = Tensor<double>::zeros(Shape{T, 2, 4});
    for (int t = 0; t < T; ++t) {
      kp.at({t, 0, 0}) = t % 2 == 0 ? 1.0 : 3.0;
      kp.at({t, 1, 0}) = t % 2 == 0 ? -3.0 : -1.0;
      kp.at({t, 0, 3}) = kp.at({t, 1, 3}) = 1.0;
    }
    ScScoreAccumulator sc(1, 2);
    sc.add(joints, kp);
    const ScScore r = sc.result(2.0);
    CHECK(r.score == 0.5);
    CHECK(r.assignment[0] == 0);  // tie 2:2 -> the lower keypoint
    CHECK(r.probability[0] == 0.5);
    CHECK(r.probability[1] == 0.5);
    // Distance to keypoint 0 over its valid frames: 1, 3, 1, 3 -> 2; as a fraction of height 2: 1.
    CHECK(std::abs(r.joint_distance[0] - 2.0) < kExact);
    CHECK(std::abs(r.mean_distance_fraction - 1.0) < kExact);
  }
  SUBCASE("alpha < 0.2 excludes a keypoint; a frame with none valid counts but votes for nobody") {
    Tensor<double> joints = Tensor<double>::zeros(Shape{3, 1, 3});
    Tensor<double> kp = Tensor<double>::zeros(Shape{3, 2, 3});
    Tensor<double> alpha = Tensor<double>::from(Shape{3, 2}, {0.19, 1.0, 0.2, 0.9, 0.0, 0.1});
    kp.at({0, 1, 0}) = 5.0;  // frame 0: keypoint 0 (dim, at the joint) excluded -> keypoint 1 votes
    kp.at({1, 1, 0}) = 5.0;  // frame 1: keypoint 0 (alpha exactly 0.2 is kept) votes
    ScScoreAccumulator sc(1, 2);
    sc.add(joints, kp, alpha);
    const ScScore r = sc.result();
    CHECK(r.frames == 3);
    CHECK(r.probability[0] == 1.0 / 3.0);
    CHECK(r.probability[1] == 1.0 / 3.0);
    CHECK(std::abs(r.score - 1.0 / 3.0) < kExact);
    CHECK(std::isnan(r.mean_distance_fraction));  // no body height given
  }
  SUBCASE("accumulating clips one by one equals one call over all of them") {
    Rng rng(9);
    const int J = 7, K = 5;
    const Tensor<double> joints = Tensor<double>::uniform(Shape{3, 4, J, 3}, rng);
    Tensor<double> kp = Tensor<double>::uniform(Shape{3, 4, K, 4}, rng, 0, 1);
    ScScoreAccumulator all(J, K), parts(J, K);
    all.add(joints, kp);
    for (int b = 0; b < 3; ++b) {
      Tensor<double> jb(Shape{4, J, 3}), kb(Shape{4, K, 4});
      std::copy(joints.data() + b * 4 * J * 3, joints.data() + (b + 1) * 4 * J * 3, jb.data());
      std::copy(kp.data() + b * 4 * K * 4, kp.data() + (b + 1) * 4 * K * 4, kb.data());
      parts.add(jb, kb);
    }
    const ScScore a = all.result(), p = parts.result();
    CHECK(a.score == p.score);
    CHECK(a.assignment == p.assignment);
    CHECK(a.probability == p.probability);
    CHECK(a.frames == 12);
  }
  CHECK(error_message([] { ScScoreAccumulator(2, 3).result(); }).find("no frames") != std::string::npos);
  CHECK(error_message([] {
          ScScoreAccumulator sc(2, 3);
          sc.add(Tensor<double>::zeros(Shape{4, 2, 3}), Tensor<double>::zeros(Shape{4, 3, 3}));
        }).find("no alpha column") != std::string::npos);
  CHECK(error_message([] {
          ScScoreAccumulator sc(2, 3);
          sc.add(Tensor<double>::zeros(Shape{4, 5, 3}), Tensor<double>::zeros(Shape{4, 3, 4}));
        }).find("gt joints must be (..., J = 2, >=3), got (4, 5, 3)") != std::string::npos);
}

TEST_CASE("tree agreement (session 36; not the paper's): the ground truth's tree induced on the keypoints' joints") {
  // GT: 0 root; a chain 0-1-2-3 (an arm) and 0-4-5 (a leg). Two frames, the joints on a line apart.
  const std::vector<int> gpar = {-1, 0, 1, 2, 0, 4};
  Tensor<double> gt = Tensor<double>::zeros(Shape{2, 6, 3});
  for (index_t f = 0; f < 2; ++f)
    for (index_t j = 0; j < 6; ++j) {
      gt.at({f, j, 0}) = double(j) * 10;
      gt.at({f, j, 1}) = double(f);
    }
  // Keypoints at (near) GT joints 0, 1, 3, 5 and a second one at 3; keypoint 4 at joint 3 in frame 0 only.
  auto kp_at = [&](const std::vector<std::vector<int>>& joint_per_frame) {
    const index_t K = index_t(joint_per_frame[0].size());
    Tensor<double> kp = Tensor<double>::zeros(Shape{2, K, 4});
    for (index_t f = 0; f < 2; ++f)
      for (index_t k = 0; k < K; ++k) {
        const int j = joint_per_frame[std::size_t(f)][std::size_t(k)];
        for (int c = 0; c < 3; ++c) kp.at({f, k, c}) = gt.at({f, index_t(j), c}) + 0.5;
        kp.at({f, k, 3}) = 1;
      }
    return kp;
  };
  const Tensor<double> kp = kp_at({{0, 1, 3, 5, 3}, {0, 1, 3, 5, 3}});
  const std::vector<int> kept = {0, 1, 2, 3, 4};
  SUBCASE("the true tree, a skipped joint and a duplicate agree") {
    // 1 -> 0, 2 (joint 3) -> 1 (joint 1: joint 2 has no keypoint, skipped), 3 (joint 5) -> 0 (joint 4
    // skipped), 4 (joint 3 again) -> 2 (the same joint).
    const TreeAgreement r = tree_agreement(gt, gpar, kp, kept, {-1, 0, 1, 0, 2});
    CHECK(r.bones == 4);
    CHECK(r.agreeing == 4);
    CHECK(r.fraction() == 1.0);
    CHECK(r.modal_joint == std::vector<int>{0, 1, 3, 5, 3});
    CHECK(r.disagreeing.empty());
  }
  SUBCASE("a hand hung from the root past the keypoint on its arm, and a bone across branches, disagree") {
    const TreeAgreement r = tree_agreement(gt, gpar, kp, kept, {-1, 0, 0, 2, 2});
    CHECK(r.bones == 4);
    CHECK(r.agreeing == 2);  // 1 -> 0 and 4 -> 2 (the same joint)
    CHECK(r.disagreeing == std::vector<std::pair<int, int>>{{2, 0}, {3, 2}});
    CHECK(r.fraction() == 0.5);
  }
  SUBCASE("the parent's direction does not matter; the modal joint is the most frequent (ties: lower)") {
    const TreeAgreement r = tree_agreement(gt, gpar, kp, kept, {1, -1, 1, 0, 2});
    CHECK(r.agreeing == 4);
    const Tensor<double> moving = kp_at({{0, 1, 3, 5, 3}, {0, 1, 3, 5, 1}});  // keypoint 4: joint 3, then 1
    CHECK(tree_agreement(gt, gpar, moving, kept, {-1, 0, 1, 0, 2}).modal_joint[4] == 1);
  }
  SUBCASE("only the exported keypoints stand for joints") {
    // Without keypoint 1 (joint 1), joint 3 links to the root directly.
    const TreeAgreement r = tree_agreement(gt, gpar, kp, {0, 2, 3}, {-1, 0, 0});
    CHECK(r.agreeing == 2);
  }
  SUBCASE("bad input") {
    CHECK(error_message([&] { tree_agreement(gt, {-1, 0}, kp, kept, {-1, 0, 1, 0, 2}); })
              .find("2 ground-truth parents for 6 joints") != std::string::npos);
    CHECK(error_message([&] { tree_agreement(gt, gpar, kp, {0, 9}, {-1, 0}); }).find("kept keypoint 9 out of range") !=
          std::string::npos);
    CHECK(error_message([&] { tree_agreement(gt, gpar, kp, kept, {-1, 0}); }).find("5 kept keypoints but 2 parents") !=
          std::string::npos);
    CHECK(error_message([&] { tree_agreement(gt, {-1, 0, 1, 2, 0, 5}, kp, kept, {-1, 0, 1, 0, 2}); })
              .find("parent 5 of joint 5") != std::string::npos);
  }
}
