// Tracked k-means (geometry/kmeans.hpp): centres that follow moving clusters keep their labels, equal the
// clusters' means, depend on the seed only, and bad input is named.
#include <marionette/core/rng.hpp>
#include <marionette/geometry/kmeans.hpp>
#include <marionette/geometry/kmeans_targets.hpp>

#include <cmath>

#include "testing.hpp"

using namespace marionette;
using mt_test::expect_error;

namespace {

// Three clusters of 40 points (a cube of side 0.2 around each centre) moving along their own straight lines,
// 0.05 per frame, always more than 2 apart: centre c of frame t is base_c + t * step_c.
const double kBase[3][3] = {{0, 0, 0}, {3, 0, 0}, {0, 3, 0}};
const double kStep[3][3] = {{0.05, 0, 0}, {0, 0.05, 0}, {0, 0, 0.05}};

Sequence moving_clusters(int T, int per_cluster, std::uint64_t seed) {
  Rng rng(seed);
  Sequence s;
  s.source = "clusters";
  for (int t = 0; t < T; ++t) {
    Points P(3 * per_cluster, 3);
    for (int c = 0; c < 3; ++c)
      for (int i = 0; i < per_cluster; ++i)
        for (int d = 0; d < 3; ++d) P(c * per_cluster + i, d) = float(kBase[c][d] + t * kStep[c][d] + rng.uniform(-0.1, 0.1));
    s.frames.push_back(P);
  }
  return s;
}

double cluster_mean(const Points& P, int c, int per_cluster, int d) {
  double m = 0;
  for (int i = 0; i < per_cluster; ++i) m += P(c * per_cluster + i, d);
  return m / per_cluster;
}

}  // namespace

TEST_CASE("tracked_kmeans: each centre follows one moving cluster and sits on its mean") {
  const int T = 30, n = 40;
  const Sequence s = moving_clusters(T, n, 7);
  for (std::uint64_t seed : {0u, 1u, 2u}) {
    const Tensor<float> c = tracked_kmeans(s, 3, seed);
    REQUIRE(c.shape() == Shape{T, 3, 3});
    // The cluster that centre k has in frame 0 is the one it has in every frame (the labels are carried over),
    // and the centre is that cluster's mean.
    for (int k = 0; k < 3; ++k) {
      int own = -1;
      double worst = 0;
      for (int t = 0; t < T; ++t) {
        int nearest = 0;
        double best = 1e30;
        for (int cl = 0; cl < 3; ++cl) {
          double e = 0;
          for (int d = 0; d < 3; ++d) e = std::max(e, std::abs(c[(t * 3 + k) * 3 + d] - cluster_mean(s.frames[std::size_t(t)], cl, n, d)));
          if (e < best) best = e, nearest = cl;
        }
        if (t == 0) own = nearest;
        INFO("seed " << seed << ", centre " << k << ", frame " << t);
        CHECK(nearest == own);
        worst = std::max(worst, best);
      }
      CHECK(worst < 1e-5);
    }
  }
}

TEST_CASE("tracked_kmeans: one centre is each frame's mean; the seed alone decides the result") {
  const Sequence s = moving_clusters(5, 10, 3);
  const Tensor<float> one = tracked_kmeans(s, 1, 0);
  for (int t = 0; t < 5; ++t)
    for (int d = 0; d < 3; ++d) {
      double m = 0;
      for (int c = 0; c < 3; ++c) m += cluster_mean(s.frames[std::size_t(t)], c, 10, d) / 3;
      CHECK(std::abs(one[t * 3 + d] - m) < 1e-5);
    }
  const Tensor<float> a = tracked_kmeans(s, 3, 11), b = tracked_kmeans(s, 3, 11);
  CHECK(std::equal(a.begin(), a.end(), b.begin()));
  // K = N: k-means++ draws every point of frame 0 once (a drawn point has weight 0 after), so each is a centre.
  const Tensor<float> all = tracked_kmeans(s, 30, 5);
  const Points& P = s.frames[0];
  for (int k = 0; k < 30; ++k) {
    double best = 1e30;
    for (index_t i = 0; i < P.rows(); ++i) {
      double e = 0;
      for (int d = 0; d < 3; ++d) e = std::max(e, double(std::abs(all[k * 3 + d] - P(i, d))));
      best = std::min(best, e);
    }
    CHECK(best == 0);
  }
}

// The cluster (0, 1, 2) whose mean, moved by shift, is nearest centre k of frame t of c (T, 3, 3); P holds the
// clusters' points as moving_clusters lays them out.
int label_of(const Tensor<float>& c, int t, int k, const Points& P, int n, const double shift[3]) {
  int nearest = 0;
  double best = 1e30;
  for (int cl = 0; cl < 3; ++cl) {
    double e = 0;
    for (int d = 0; d < 3; ++d) e = std::max(e, std::abs(c[(t * 3 + k) * 3 + d] - shift[d] - cluster_mean(P, cl, n, d)));
    if (e < best) best = e, nearest = cl;
  }
  return nearest;
}

TEST_CASE("tracked_kmeans over several clips: a later clip is bridged at the pose most like one seen before") {
  const int T = 20, n = 40;
  const Sequence a = moving_clusters(T, n, 7);
  // b replays a backwards 10 units away, its points in another order (cluster 2's first); c is a's second half,
  // 5 units away the other way. Neither can take the numbering from a's frame 0 (another shape), from where
  // the points are, or from their order.
  const double shift_b[3] = {10, -4, 2}, shift_c[3] = {-5, 0, 5}, zero[3] = {0, 0, 0};
  Sequence b, c;
  b.source = "b";
  c.source = "c";
  for (int t = T - 1; t >= 0; --t) {
    const Points& P = a.frames[std::size_t(t)];
    Points Q(P.rows(), 3);
    for (index_t i = 0; i < P.rows(); ++i)
      for (int d = 0; d < 3; ++d) Q((i + n) % P.rows(), d) = float(P(i, d) + shift_b[d]);
    b.frames.push_back(Q);
  }
  for (int t = T / 2; t < T; ++t) {
    Points P = a.frames[std::size_t(t)];
    for (index_t i = 0; i < P.rows(); ++i)
      for (int d = 0; d < 3; ++d) P(i, d) = float(P(i, d) + shift_c[d]);
    c.frames.push_back(P);
  }
  // e opens on 5 frames of a's first turned by 90 degrees about z (a pose not seen), then replays a. Tracked
  // from its first frame, one centre would take two clusters when the pose jumps back and another none;
  // bridged at a seen pose, its labels are a's from there on.
  Sequence e;
  e.source = "e";
  for (int t = 0; t < 5; ++t) {
    Points P = a.frames[0];
    for (index_t i = 0; i < P.rows(); ++i) {
      const float x = P(i, 0);
      P(i, 0) = -P(i, 1);
      P(i, 1) = x;
    }
    e.frames.push_back(P);
  }
  for (const Points& P : a.frames) e.frames.push_back(P);
  for (std::uint64_t seed : {0u, 1u, 2u, 3u}) {
    const std::vector<Tensor<float>> all = tracked_kmeans(std::vector<Sequence>{a, b, c, e}, 3, seed);
    REQUIRE(all.size() == 4);
    const Tensor<float> one = tracked_kmeans(a, 3, seed);
    CHECK(std::equal(one.begin(), one.end(), all[0].begin()));  // the first clip is tracked as on its own
    REQUIRE(all[1].shape() == Shape{T, 3, 3});
    REQUIRE(all[2].shape() == Shape{T / 2, 3, 3});
    for (int k = 0; k < 3; ++k) {
      const int own = label_of(all[0], 0, k, a.frames[0], n, zero);
      for (int t = 0; t < T; ++t) {
        INFO("seed " << seed << ", centre " << k << ", frame " << t);
        CHECK(label_of(all[1], t, k, a.frames[std::size_t(T - 1 - t)], n, shift_b) == own);  // b's frame t is a's T-1-t
        if (t < T / 2) CHECK(label_of(all[2], t, k, a.frames[std::size_t(T / 2 + t)], n, shift_c) == own);
        CHECK(label_of(all[3], 5 + t, k, a.frames[std::size_t(t)], n, zero) == own);
      }
    }
  }
}

TEST_CASE("tracked_kmeans: too few points, no frames or no centres are refused with the source's name") {
  Sequence s = moving_clusters(3, 2, 1);  // 6 points per frame
  s.frames[2].conservativeResize(4, 3);
  expect_error([&] { tracked_kmeans(s, 5, 0); }, {"clusters", "frame 2 has 4 points, fewer than the 5"});
  expect_error([&] { tracked_kmeans(s, 0, 0); }, {"clusters", "K >= 1"});
  expect_error([&] { tracked_kmeans(Sequence{}, 3, 0); }, {"at least one frame"});
  KmeansTracking no_iters;
  no_iters.max_iters = 0;
  expect_error([&] { tracked_kmeans(s, 3, 0, no_iters); }, {"clusters", "max_iters >= 1 (got 3, 0)"});
}

TEST_CASE("centre_deformation: 0 for centres that move rigidly, the mean coefficient of variation otherwise") {
  // Three centres turned and moved as one body over 5 frames: every pairwise distance is constant.
  Tensor<float> rigid({5, 3, 3});
  const double base[3][3] = {{0, 0, 0}, {1, 0, 0}, {0, 2, 0}};
  for (int t = 0; t < 5; ++t) {
    const double a = 0.3 * t, c = std::cos(a), s = std::sin(a);
    for (int k = 0; k < 3; ++k) {
      rigid[(t * 3 + k) * 3 + 0] = float(c * base[k][0] - s * base[k][1] + 0.5 * t);
      rigid[(t * 3 + k) * 3 + 1] = float(s * base[k][0] + c * base[k][1]);
      rigid[(t * 3 + k) * 3 + 2] = float(base[k][2] - 0.2 * t);
    }
  }
  CHECK(centre_deformation({rigid}) < 1e-6);
  // Two centres 1 apart in one frame and 3 in the other: mean 2, standard deviation 1, so 0.5. Split over two
  // clips, the frames are pooled: the same.
  Tensor<float> two({2, 2, 3});
  two.fill(0);
  two[(0 * 2 + 1) * 3 + 0] = 1;
  two[(1 * 2 + 1) * 3 + 1] = 3;
  CHECK(centre_deformation({two}) == doctest::Approx(0.5).epsilon(1e-12));
  Tensor<float> f0({1, 2, 3}), f1({1, 2, 3});
  std::copy(two.begin(), two.begin() + 6, f0.begin());
  std::copy(two.begin() + 6, two.end(), f1.begin());
  CHECK(centre_deformation({f0, f1}) == doctest::Approx(0.5).epsilon(1e-12));
  // Three centres, 1 and 2 on one point in both frames: pairs (0,1) and (0,2) as above (0.5 each), pair (1,2)
  // of mean distance 0 counts 0: (0.5 + 0.5 + 0) / 3.
  Tensor<float> three({2, 3, 3});
  three.fill(0);
  three[(0 * 3 + 1) * 3 + 0] = 1, three[(0 * 3 + 2) * 3 + 0] = 1;
  three[(1 * 3 + 1) * 3 + 1] = 3, three[(1 * 3 + 2) * 3 + 1] = 3;
  CHECK(centre_deformation({three}) == doctest::Approx(1.0 / 3).epsilon(1e-12));
  expect_error([&] { centre_deformation({}); }, {"(T, K, 3)"});
  expect_error([&] { centre_deformation({three, two}); }, {"every clip needs (T, 3, 3)"});
}

namespace {

// Three rods of 200 points (length 1 along x, 0.1 thick) 2.5 apart; rods 0 and 1 stay, rod 2 spins about its
// middle, 0.15 rad a frame. Four centres split one rod in two: a still rod split, every centre stays put (the
// points are drawn anew each frame, so up to jitter); the spinning one split, its two halves swing about the
// other centres.
Sequence rods(int T, std::uint64_t seed) {
  Rng rng(seed);
  Sequence s;
  s.source = "rods";
  const double mid[3][3] = {{0, 0, 0}, {2.5, 0, 0}, {1.25, 2.5, 0}};
  for (int t = 0; t < T; ++t) {
    Points P(600, 3);
    for (int r = 0; r < 3; ++r) {
      const double a = r == 2 ? 0.15 * t : 0.0, c = std::cos(a), sn = std::sin(a);
      for (int i = 0; i < 200; ++i) {
        const double u = rng.uniform(-0.5, 0.5), v = rng.uniform(-0.05, 0.05), w = rng.uniform(-0.05, 0.05);
        P(r * 200 + i, 0) = float(mid[r][0] + c * u - sn * v);
        P(r * 200 + i, 1) = float(mid[r][1] + sn * u + c * v);
        P(r * 200 + i, 2) = float(mid[r][2] + w);
      }
    }
    s.frames.push_back(P);
  }
  return s;
}

// How many of frame 0's centres lie within 0.6 of the spinning rod's middle.
int centres_on_spinning_rod(const Tensor<float>& c) {
  int n = 0;
  for (index_t k = 0; k < c.dim(1); ++k) n += std::hypot(c[k * 3 + 0] - 1.25, c[k * 3 + 1] - 2.5) < 0.6;
  return n;
}

}  // namespace

TEST_CASE("tracked_kmeans_best_of: the least deforming of the restarts, the same on any thread count") {
  const std::vector<Sequence> seqs{rods(20, 3)};
  // One restart is tracked_kmeans itself.
  const Tensor<float> single = tracked_kmeans(seqs[0], 4, 5);
  const std::vector<Tensor<float>> one = tracked_kmeans_best_of(seqs, 4, 5, 1);
  REQUIRE(one.size() == 1);
  CHECK(std::equal(single.begin(), single.end(), one[0].begin()));
  CHECK(kmeans_restart_seed(5, 0) == 5);
  CHECK(kmeans_restart_seed(5, 1) != kmeans_restart_seed(5, 2));
  CHECK(kmeans_restart_seed(5, 1) != kmeans_restart_seed(6, 1));

  const int threads = num_threads();
  for (std::uint64_t seed : {0u, 1u, 2u}) {
    INFO("seed " << seed);
    KmeansChoice why;
    set_num_threads(1);
    const std::vector<Tensor<float>> best = tracked_kmeans_best_of(seqs, 4, seed, 12, {}, &why);
    set_num_threads(2);
    KmeansChoice why2;
    const std::vector<Tensor<float>> best2 = tracked_kmeans_best_of(seqs, 4, seed, 12, {}, &why2);
    set_num_threads(threads);
    CHECK(std::equal(best[0].begin(), best[0].end(), best2[0].begin()));
    CHECK(why.chosen == why2.chosen);
    // A Progress, ticked from the parallel region once a restart, changes nothing else.
    Progress progress("restarts", 0, 0, /*quiet=*/true);
    set_num_threads(2);
    const std::vector<Tensor<float>> best3 = tracked_kmeans_best_of(seqs, 4, seed, 12, {}, nullptr, &progress);
    set_num_threads(threads);
    CHECK(progress.total() == 12);
    CHECK(progress.done() == 12);
    CHECK(std::equal(best[0].begin(), best[0].end(), best3[0].begin()));
    REQUIRE(why.seeds.size() == 12);
    REQUIRE(why.deformation.size() == 12);
    // Each restart's deformation is that of tracked_kmeans from its seed, the kept one the least of them,
    // and what is returned is that restart's centres.
    for (int r = 0; r < 12; ++r) {
      const Tensor<float> c = tracked_kmeans(seqs[0], 4, why.seeds[std::size_t(r)]);
      CHECK(why.deformation[std::size_t(r)] == centre_deformation({c}));
      CHECK(why.deformation[std::size_t(why.chosen)] <= why.deformation[std::size_t(r)]);
      if (r == why.chosen) CHECK(std::equal(c.begin(), c.end(), best[0].begin()));
    }
    // The draws differ: some split the spinning rod, which deforms more than a still rod split (about 0.033
    // against 0.011), and the one kept splits a still rod.
    const auto [lo, hi] = std::minmax_element(why.deformation.begin(), why.deformation.end());
    CHECK(*hi > 2 * *lo);
    CHECK(centres_on_spinning_rod(best[0]) == 1);
  }
  expect_error([&] { tracked_kmeans_best_of(seqs, 4, 0, 0); }, {"at least one restart"});
  expect_error([&] { tracked_kmeans_best_of(seqs, 700, 0, 4); }, {"rods", "fewer than the 700"});
}

namespace {

// An L of three clusters (n points each, cubes of side 0.2 at (0,0,0), (1,0,0), (0,1.5,0)) that turns about z
// by `turn` rad and moves by `shift` per frame, the points drawn anew each frame: cluster c of frame t is
// R(t * turn) base_c + t * shift.
Sequence moving_l(int T, double turn, const double shift[3], std::uint64_t seed, int n = 60) {
  Rng rng(seed);
  Sequence s;
  s.source = "L";
  const double base[3][3] = {{0, 0, 0}, {1, 0, 0}, {0, 1.5, 0}};
  for (int t = 0; t < T; ++t) {
    const double a = turn * t, c = std::cos(a), sn = std::sin(a);
    Points P(3 * n, 3);
    for (int k = 0; k < 3; ++k)
      for (int i = 0; i < n; ++i) {
        const double x = base[k][0] + rng.uniform(-0.1, 0.1), y = base[k][1] + rng.uniform(-0.1, 0.1),
                     z = base[k][2] + rng.uniform(-0.1, 0.1);
        P(k * n + i, 0) = float(c * x - sn * y + t * shift[0]);
        P(k * n + i, 1) = float(sn * x + c * y + t * shift[1]);
        P(k * n + i, 2) = float(z + t * shift[2]);
      }
    s.frames.push_back(P);
  }
  return s;
}

}  // namespace

TEST_CASE("frame_motion: ICP finds the rigid motion from one frame's points to the next's") {
  const double shift[3] = {0.2, -0.1, 0.05};
  const Sequence s = moving_l(4, 0.1, shift, 2, 400);
  const std::vector<RigidMotion> m = kmeans_detail::frame_motion(s), conv = kmeans_detail::frame_motion(s, 1000);
  REQUIRE(m.size() == 4);
  CHECK((m[0].R - Eigen::Matrix3d::Identity()).norm() == 0);
  CHECK(m[0].t.norm() == 0);
  for (int t = 1; t < 4; ++t) {
    INFO("frame " << t);
    // Frame t - 1's turn is (t - 1) * 0.1, so x -> R(0.1) x + (t * shift - R(0.1) (t - 1) * shift).
    const Eigen::Matrix3d R = Eigen::AngleAxisd(0.1, Eigen::Vector3d::UnitZ()).toRotationMatrix();
    const Eigen::Vector3d d(shift[0], shift[1], shift[2]);
    const Eigen::Vector3d tt = double(t) * d - R * (double(t - 1) * d);
    // The points are drawn anew each frame, so the fit is as good as the sampling (0.2-wide cubes of 400
    // points; the identity is 0.14 and 0.2 off): run until the matches repeat, within 0.02; the default ten
    // rounds stop short of that, within 0.04.
    CHECK((conv[std::size_t(t)].R - R).norm() < 0.02);
    CHECK((conv[std::size_t(t)].t - tt).norm() < 0.02);
    CHECK((m[std::size_t(t)].R - R).norm() < 0.04);
    CHECK((m[std::size_t(t)].t - tt).norm() < 0.04);
  }
  // The same points moved exactly: run until its matches repeat, ICP lands on the motion itself.
  Sequence exact;
  exact.frames = {s.frames[0], s.frames[0]};
  const Eigen::Matrix3d R = Eigen::AngleAxisd(0.08, Eigen::Vector3d(1, 2, 3).normalized()).toRotationMatrix();
  const Eigen::Vector3d tt(0.1, 0.05, -0.07);
  for (index_t i = 0; i < exact.frames[1].rows(); ++i) {
    const Eigen::Vector3d y = R * Eigen::Vector3d(s.frames[0](i, 0), s.frames[0](i, 1), s.frames[0](i, 2)) + tt;
    for (int d = 0; d < 3; ++d) exact.frames[1](i, d) = float(y[d]);
  }
  const RigidMotion e = kmeans_detail::frame_motion(exact, 1000)[1];
  CHECK((e.R - R).norm() < 1e-5);
  CHECK((e.t - tt).norm() < 1e-5);
}

TEST_CASE("tracked_kmeans, KmeansMotion::rigid: clusters that move by more than their spacing keep their centres") {
  // The L moves 0.8 along x per frame (its clusters are 1 apart) and turns 0.15 rad: started where the
  // clusters were, a centre is nearer the neighbouring cluster than its own, and the labels slide; moved with
  // the body first, each centre stays on its cluster.
  const double shift[3] = {0.8, 0.1, 0}, zero[3] = {0, 0, 0};
  const Sequence s = moving_l(12, 0.15, shift, 4);
  const std::vector<Sequence> seqs{s};
  KmeansTracking with_body, without;
  with_body.motion = KmeansMotion::rigid;
  without.motion = KmeansMotion::none;
  for (std::uint64_t seed : {0u, 1u, 2u}) {
    INFO("seed " << seed);
    const Tensor<float> rigid = tracked_kmeans(s, 3, seed);  // the default
    const Tensor<float> still = tracked_kmeans(s, 3, seed, without);
    CHECK(std::equal(rigid.begin(), rigid.end(), tracked_kmeans(s, 3, seed, with_body).begin()));
    CHECK(std::equal(rigid.begin(), rigid.end(), tracked_kmeans(seqs, 3, seed)[0].begin()));
    bool slid = false;
    for (int k = 0; k < 3; ++k) {
      const int own = label_of(rigid, 0, k, s.frames[0], 60, zero);
      CHECK(own == label_of(still, 0, k, s.frames[0], 60, zero));  // frame 0 is the same k-means
      for (int t = 1; t < 12; ++t) {
        INFO("centre " << k << ", frame " << t);
        CHECK(label_of(rigid, t, k, s.frames[std::size_t(t)], 60, zero) == own);
        for (int d = 0; d < 3; ++d)
          CHECK(std::abs(rigid[(t * 3 + k) * 3 + d] - cluster_mean(s.frames[std::size_t(t)], own, 60, d)) < 1e-5);
        for (int d = 0; d < 3; ++d)  // off its cluster: empty, or on two
          slid |= std::abs(still[(t * 3 + k) * 3 + d] - cluster_mean(s.frames[std::size_t(t)], own, 60, d)) > 0.1;
      }
    }
    CHECK(slid);  // without the motion they do not keep them (what the test is about)
    // tracked_kmeans_best_of tracks every restart the same way.
    KmeansChoice why;
    const std::vector<Tensor<float>> best = tracked_kmeans_best_of(seqs, 3, seed, 4, {}, &why);
    const Tensor<float> kept = tracked_kmeans(s, 3, why.seeds[std::size_t(why.chosen)]);
    CHECK(std::equal(kept.begin(), kept.end(), best[0].begin()));
    const std::vector<Tensor<float>> best_still = tracked_kmeans_best_of(seqs, 3, seed, 4, without, &why);
    const Tensor<float> kept_still = tracked_kmeans(s, 3, why.seeds[std::size_t(why.chosen)], without);
    CHECK(std::equal(kept_still.begin(), kept_still.end(), best_still[0].begin()));
  }
  CHECK(kmeans_motion_from_name("rigid") == KmeansMotion::rigid);
  CHECK(std::string(kmeans_motion_name(KmeansMotion::none)) == "none");
  expect_error([&] { kmeans_motion_from_name("affine"); }, {"'affine'", "rigid or none"});
}

TEST_CASE("track_from, KmeansMotion::rigid: tracked back from the last frame, the centres follow the clusters too") {
  // The backward pass (frames before t0, each from the one after it by the inverse motion) on an L that moves
  // 0.3 along x and turns 0.15 rad a frame (at 0.8, the test above, ICP from the identity lands in a wrong
  // minimum on this clip's first pair of frames, and Lloyd's iterations recover from it going forward), started
  // from the forward run's last frame: the same clusters, on their means, in every frame. Given each motion's
  // inverse instead (so that going back moves the centres the wrong way), they are lost.
  const double shift[3] = {0.3, 0.1, 0}, zero[3] = {0, 0, 0};
  const Sequence s = moving_l(12, 0.15, shift, 4);
  const std::vector<RigidMotion> m = kmeans_detail::frame_motion(s);
  std::vector<RigidMotion> wrong = m;
  for (RigidMotion& w : wrong) {
    w.R = w.R.transpose().eval();
    w.t = -(w.R * w.t);
  }
  const Tensor<float> fwd = tracked_kmeans(s, 3, 0);
  std::vector<double> last(9);
  for (int i = 0; i < 9; ++i) last[std::size_t(i)] = fwd[11 * 9 + i];
  const Tensor<float> back = kmeans_detail::track_from(s, last, kmeans_detail::only(11), 3, m);
  const Tensor<float> lost = kmeans_detail::track_from(s, last, kmeans_detail::only(11), 3, wrong);
  bool slid = false;
  for (int k = 0; k < 3; ++k) {
    const int own = label_of(fwd, 0, k, s.frames[0], 60, zero);
    for (int t = 0; t < 12; ++t) {
      INFO("centre " << k << ", frame " << t);
      CHECK(label_of(back, t, k, s.frames[std::size_t(t)], 60, zero) == own);
      for (int d = 0; d < 3; ++d) {
        CHECK(std::abs(back[(t * 3 + k) * 3 + d] - fwd[(t * 3 + k) * 3 + d]) < 1e-5);
        slid |= std::abs(lost[(t * 3 + k) * 3 + d] - fwd[(t * 3 + k) * 3 + d]) > 0.1;
      }
    }
  }
  CHECK(slid);
}

namespace {

// Centres (T, K, 3) of a body that turns about z by `turn` rad a frame (about the origin) and moves by (0.1, 0,
// 0) a frame, plus noise of +-noise on every coordinate; the exact motion of each frame from the one before.
Tensor<float> turning_centres(int T, int K, double turn, double noise, std::uint64_t seed,
                              std::vector<RigidMotion>* motion, std::vector<Eigen::Vector3d>* exact = nullptr) {
  Rng rng(seed);
  std::vector<Eigen::Vector3d> base;
  for (int k = 0; k < K; ++k) base.emplace_back(rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-1, 1));
  Tensor<float> c({T, index_t(K), 3});
  motion->assign(std::size_t(T), RigidMotion{});
  const Eigen::Vector3d shift(0.1, 0, 0);
  if (exact) exact->clear();
  for (int t = 0; t < T; ++t) {
    const Eigen::Matrix3d R = Eigen::AngleAxisd(turn * t, Eigen::Vector3d::UnitZ()).toRotationMatrix();
    if (t > 0) {  // x_t = R(turn) (x_{t-1} - (t-1) shift) + t shift
      (*motion)[std::size_t(t)].R = Eigen::AngleAxisd(turn, Eigen::Vector3d::UnitZ()).toRotationMatrix();
      (*motion)[std::size_t(t)].t = t * shift - (*motion)[std::size_t(t)].R * ((t - 1) * shift);
    }
    for (int k = 0; k < K; ++k) {
      const Eigen::Vector3d x = R * base[std::size_t(k)] + t * shift;
      if (exact) exact->push_back(x);
      for (int d = 0; d < 3; ++d) c[(t * K + k) * 3 + d] = float(x[d] + rng.uniform(-noise, noise));
    }
  }
  return c;
}

double rms_to(const Tensor<float>& c, const std::vector<Eigen::Vector3d>& exact, index_t t_lo, index_t t_hi) {
  const index_t K = c.dim(1);
  double s = 0;
  for (index_t t = t_lo; t < t_hi; ++t)
    for (index_t k = 0; k < K; ++k)
      for (int d = 0; d < 3; ++d) {
        const double e = double(c[(t * K + k) * 3 + d]) - exact[std::size_t(t * K + k)][d];
        s += e * e;
      }
  return std::sqrt(s / double((t_hi - t_lo) * K * 3));
}

}  // namespace

TEST_CASE("smooth_centres: carried with the body, a rigid motion passes unchanged and the noise is averaged out") {
  std::vector<RigidMotion> motion;
  std::vector<Eigen::Vector3d> exact;
  // Noise-free, turning 0.3 rad a frame: carried by the exact motion every neighbour lands on the frame's own
  // centres, at the clip's ends too; a plain average (no motion) cuts the turn's corners and lags the shift at
  // the ends, by far more.
  const Tensor<float> clean = turning_centres(12, 5, 0.3, 0.0, 1, &motion, &exact);
  const Tensor<float> carried = smooth_centres(clean, motion, 1.5), plain = smooth_centres(clean, {}, 1.5);
  CHECK(rms_to(carried, exact, 0, 12) < 1e-5);
  CHECK(rms_to(plain, exact, 0, 12) > 0.05);
  // sigma 0 and a single frame: unchanged.
  const Tensor<float> same = smooth_centres(clean, motion, 0.0);
  CHECK(std::equal(same.begin(), same.end(), clean.begin()));
  Tensor<float> one({1, 5, 3});
  std::copy(clean.begin(), clean.begin() + 15, one.begin());
  const Tensor<float> one_s = smooth_centres(one, {}, 2.0);
  CHECK(std::equal(one_s.begin(), one_s.end(), one.begin()));

  // Uniform noise of +-0.05 (rms 0.0289) on the same turning body: sigma 1 takes 7 frames with weights
  // exp(-d^2 / 2), which leave sqrt(sum w^2) / sum w = 0.531 of independent noise in the clip's middle.
  const Tensor<float> noisy = turning_centres(40, 6, 0.2, 0.05, 2, &motion, &exact);
  const double raw = rms_to(noisy, exact, 3, 37), smoothed = rms_to(smooth_centres(noisy, motion, 1.0), exact, 3, 37);
  INFO("rms raw " << raw << ", smoothed " << smoothed);
  CHECK(raw == doctest::Approx(0.0289).epsilon(0.05));
  CHECK(smoothed == doctest::Approx(0.531 * raw).epsilon(0.1));
  // Another sigma, another reduction: sigma 2 averages more frames.
  CHECK(rms_to(smooth_centres(noisy, motion, 2.0), exact, 6, 34) < 0.8 * smoothed);

  expect_error([&] { smooth_centres(noisy, motion, -1.0); }, {"sigma", "must be finite and >= 0"});
  expect_error([&] { smooth_centres(noisy, std::vector<RigidMotion>(3), 1.0); }, {"3 motions for 40 frames"});
  expect_error([&] { smooth_centres(Tensor<float>({4, 3}), {}, 1.0); }, {"(T, K, 3)"});
}

TEST_CASE("tracked_kmeans_best_of, smooth > 0: the kept solution, then smooth_centres with the clip's motion; tracked_kmeans alike") {
  const double shift[3] = {0.3, 0.1, 0};
  const std::vector<Sequence> seqs{moving_l(10, 0.2, shift, 4)};
  for (KmeansMotion m : {KmeansMotion::rigid, KmeansMotion::none}) {
    INFO("motion " << kmeans_motion_name(m));
    KmeansTracking tracked, smoothed;
    tracked.motion = smoothed.motion = m;
    smoothed.smooth = 1.0;
    KmeansChoice why, why_s;
    const std::vector<Tensor<float>> raw = tracked_kmeans_best_of(seqs, 3, 7, 4, tracked, &why);
    const std::vector<Tensor<float>> sm = tracked_kmeans_best_of(seqs, 3, 7, 4, smoothed, &why_s);
    CHECK(why.chosen == why_s.chosen);  // chosen on the centres as tracked
    const std::vector<RigidMotion> motion =
        m == KmeansMotion::rigid ? kmeans_detail::frame_motion(seqs[0]) : std::vector<RigidMotion>{};
    const Tensor<float> want = smooth_centres(raw[0], motion, 1.0);
    CHECK(std::equal(want.begin(), want.end(), sm[0].begin()));
    CHECK(!std::equal(raw[0].begin(), raw[0].end(), sm[0].begin()));
    // tracked_kmeans smooths alike, so that one restart is tracked_kmeans with the same KmeansTracking.
    const Tensor<float> single = tracked_kmeans(seqs[0], 3, 7, smoothed);
    const Tensor<float> single_want = smooth_centres(tracked_kmeans(seqs[0], 3, 7, tracked), motion, 1.0);
    CHECK(std::equal(single_want.begin(), single_want.end(), single.begin()));
    CHECK(std::equal(single.begin(), single.end(), tracked_kmeans(seqs, 3, 7, smoothed)[0].begin()));
    CHECK(std::equal(single.begin(), single.end(), tracked_kmeans_best_of(seqs, 3, 7, 1, smoothed)[0].begin()));
  }
}

TEST_CASE("tracked_kmeans, frame_iters: the first frame until it settles, every later one at most that many steps") {
  // Five centres on three moving clusters: two clusters are split, and their halves take several iterations
  // a frame to settle, so one iteration a frame leaves them somewhere else than running to the end does.
  const Sequence s = moving_clusters(8, 40, 3);
  const std::vector<Sequence> seqs{s};
  const int K = 5;
  for (std::uint64_t seed : {0u, 1u, 2u}) {
    INFO("seed " << seed);
    for (KmeansMotion m : {KmeansMotion::none, KmeansMotion::rigid}) {
      INFO("motion " << kmeans_motion_name(m));
      KmeansTracking one_step, settle, capped_high;
      one_step.motion = settle.motion = capped_high.motion = m;
      one_step.frame_iters = 1;
      capped_high.frame_iters = 100;
      const Tensor<float> one = tracked_kmeans(s, K, seed, one_step);
      // By hand: k-means++ and Lloyd until nothing changes in frame 0, then (after the motion) one step a frame.
      Rng rng(seed);
      std::vector<double> c = kmeans_detail::kmeans_pp(s.frames[0], K, rng);
      const std::vector<RigidMotion> motion =
          m == KmeansMotion::rigid ? kmeans_detail::frame_motion(s) : std::vector<RigidMotion>{};
      for (int t = 0; t < 8; ++t) {
        if (t > 0 && !motion.empty())
          for (int k = 0; k < K; ++k) {
            const Eigen::Vector3d y = motion[std::size_t(t)].R * Eigen::Vector3d(c[k * 3], c[k * 3 + 1], c[k * 3 + 2]) +
                                      motion[std::size_t(t)].t;
            for (int d = 0; d < 3; ++d) c[std::size_t(k * 3 + d)] = y[d];
          }
        kmeans_detail::lloyd(s.frames[std::size_t(t)], c, K, t == 0 ? 100 : 1);
        for (int i = 0; i < K * 3; ++i) CHECK(one[t * K * 3 + i] == float(c[std::size_t(i)]));
      }
      const Tensor<float> settled = tracked_kmeans(s, K, seed, settle);
      // 0 and a cap no frame reaches are the same; 1 is not (what the case is about).
      const Tensor<float> high = tracked_kmeans(s, K, seed, capped_high);
      CHECK(std::equal(settled.begin(), settled.end(), high.begin()));
      CHECK(std::equal(settled.begin(), settled.begin() + K * 3, one.begin()));  // frame 0 alike
      CHECK(!std::equal(settled.begin(), settled.end(), one.begin()));
      // tracked_kmeans_best_of and the several-clip form pass it on.
      CHECK(std::equal(one.begin(), one.end(), tracked_kmeans(seqs, K, seed, one_step)[0].begin()));
      KmeansChoice why;
      const std::vector<Tensor<float>> best = tracked_kmeans_best_of(seqs, K, seed, 3, one_step, &why);
      const Tensor<float> kept = tracked_kmeans(s, K, why.seeds[std::size_t(why.chosen)], one_step);
      CHECK(std::equal(kept.begin(), kept.end(), best[0].begin()));
    }
  }
  KmeansTracking negative;
  negative.motion = KmeansMotion::none;
  negative.frame_iters = -1;
  expect_error([&] { tracked_kmeans(s, 3, 0, negative); }, {"frame_iters -1", ">= 0"});
  negative.frame_iters = -3;
  expect_error([&] { tracked_kmeans_best_of(seqs, 3, 0, 2, negative); }, {"frame_iters -3"});
  expect_error([&] { tracked_kmeans(seqs, 3, 0, negative); }, {"frame_iters -3"});
  KmeansTracking bad_smooth;
  bad_smooth.smooth = -0.5;
  expect_error([&] { tracked_kmeans(s, 3, 0, bad_smooth); }, {"smooth -0.5", ">= 0"});
  bad_smooth.smooth = std::nan("");
  expect_error([&] { tracked_kmeans_best_of(seqs, 3, 0, 2, bad_smooth); }, {"smooth", "finite"});
  expect_error([&] { tracked_kmeans(seqs, 3, 0, bad_smooth); }, {"smooth", "finite"});
}

TEST_CASE("draw_kmeans_centres: the recipe is the medial points, then the least deforming of the restarts; names checked") {
  const std::vector<Sequence> seqs = {moving_clusters(6, 40, 11), moving_clusters(4, 40, 12)};
  KmeansRecipe r;  // the tool's defaults
  CHECK(r.restarts == 16);
  CHECK(r.medial);
  CHECK(r.tracking.motion == KmeansMotion::rigid);
  CHECK(r.tracking.frame_iters == 8);
  CHECK(r.tracking.smooth == 1);
  r.restarts = 3;
  KmeansChoice why;
  const std::vector<Tensor<float>> got = draw_kmeans_centres(seqs, 3, 9, r, nullptr, &why);
  const std::vector<Sequence> medial = {medial_sequence(seqs[0]), medial_sequence(seqs[1])};
  const std::vector<Tensor<float>> want = tracked_kmeans_best_of(medial, 3, 9, 3, r.tracking);
  REQUIRE(got.size() == 2);
  for (std::size_t i = 0; i < 2; ++i) {
    REQUIRE(got[i].shape() == want[i].shape());
    CHECK(std::equal(got[i].begin(), got[i].end(), want[i].begin()));
  }
  CHECK(why.seeds.size() == 3);
  CHECK(describe(why).find("kept solution " + std::to_string(why.chosen) + " of 3") == 0);
  CHECK(describe(KmeansChoice{}).empty());  // one restart: nothing was chosen
  // Without the medial axis: the points themselves.
  r.medial = false;
  const std::vector<Tensor<float>> raw = draw_kmeans_centres(seqs, 3, 9, r);
  const std::vector<Tensor<float>> raw_want = tracked_kmeans_best_of(seqs, 3, 9, 3, r.tracking);
  REQUIRE(raw.size() == 2);
  for (std::size_t i = 0; i < 2; ++i) {
    REQUIRE(raw[i].shape() == raw_want[i].shape());
    CHECK(std::equal(raw[i].begin(), raw[i].end(), raw_want[i].begin()));
  }
  // Bad arguments are refused before the medial axis: K over a frame's points, no restarts.
  expect_error([&] { draw_kmeans_centres(seqs, 500, 9, KmeansRecipe{}); }, {"fewer than the 500"});
  KmeansRecipe none = KmeansRecipe{};
  none.restarts = 0;
  expect_error([&] { draw_kmeans_centres(seqs, 3, 9, none); }, {"at least one restart"});
  // from_names: the flags' names, each refused by name.
  const KmeansRecipe n = KmeansRecipe::from_names(4, "none", 0.5, 2, "surface");
  CHECK(n.restarts == 4);
  CHECK(n.tracking.motion == KmeansMotion::none);
  CHECK(n.tracking.smooth == 0.5);
  CHECK(n.tracking.frame_iters == 2);
  CHECK_FALSE(n.medial);
  CHECK(n.tracking.max_iters == KmeansTracking{}.max_iters);
  expect_error([] { KmeansRecipe::from_names(4, "affine", 0, 0, "medial"); }, {"affine"});
  expect_error([] { KmeansRecipe::from_names(4, "rigid", 0, 0, "skin"); }, {"skin", "medial or surface"});
}

namespace {

// Three clusters (cubes of side 0.2, n points each, drawn anew every frame) in one of two poses: spread, at
// (0,0,0), (3,0,0), (0,3,0), turned about z by `turn` and moved by `shift`; or folded, the two outer ones pulled in
// to (2,0,0) and (0,2,0). Cluster c's centre in frame t: centre(t, c).
struct TwoPoses {
  std::vector<int> spread;  // 1: spread, 0: folded, per frame
  std::vector<double> turn, shift;
  Eigen::Vector3d centre(int t, int c) const {
    const double r = spread[std::size_t(t)] ? 3.0 : 2.0;
    const Eigen::Vector3d b = c == 0 ? Eigen::Vector3d(0, 0, 0) : c == 1 ? Eigen::Vector3d(r, 0, 0) : Eigen::Vector3d(0, r, 0);
    const double a = turn[std::size_t(t)];
    return Eigen::Vector3d(std::cos(a) * b[0] - std::sin(a) * b[1] + shift[std::size_t(t)],
                           std::sin(a) * b[0] + std::cos(a) * b[1], b[2]);
  }
  Sequence draw(int n, std::uint64_t seed) const {
    Rng rng(seed);
    Sequence s;
    s.source = "two poses";
    for (std::size_t t = 0; t < spread.size(); ++t) {
      Points P(3 * n, 3);
      for (int c = 0; c < 3; ++c) {
        const Eigen::Vector3d m = centre(int(t), c);
        for (int i = 0; i < n; ++i)
          for (int d = 0; d < 3; ++d) P(c * n + i, d) = float(m[d] + rng.uniform(-0.1, 0.1));
      }
      s.frames.push_back(P);
    }
    return s;
  }
};

}  // namespace

TEST_CASE("KmeansTracking::anchors: the spread pose's frames are found again, and their centres keep their clusters") {
  // Spread in frames 0, 3 and 6 (each turned and moved a little), folded in between.
  const TwoPoses poses{{1, 0, 0, 1, 0, 0, 1}, {0, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35}, {0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3}};
  const Sequence s = poses.draw(40, 3);
  const std::vector<RigidMotion> motion = kmeans_detail::frame_motion(s);
  const index_t t0 = kmeans_detail::spread_frame(s);
  CHECK((t0 == 0 || t0 == 3 || t0 == 6));
  const kmeans_detail::Anchors a = kmeans_detail::find_anchors(s, motion, 2.0);
  REQUIRE(a.frames.size() == a.from_t0.size());
  CHECK(a.frames[0] == t0);
  std::vector<index_t> sorted = a.frames;
  std::sort(sorted.begin(), sorted.end());
  CHECK(sorted == std::vector<index_t>{0, 3, 6});  // the folded frames fit frame t0 far worse
  // The motion found onto each anchor takes t0's cluster centres onto its own.
  for (std::size_t i = 0; i < a.frames.size(); ++i)
    for (int c = 0; c < 3; ++c) {
      const Eigen::Vector3d moved = a.from_t0[i].R * poses.centre(int(t0), c) + a.from_t0[i].t;
      CHECK((moved - poses.centre(int(a.frames[i]), c)).norm() < 0.05);
    }
  // Tracked with anchors, each centre is the mean of one cluster in every frame, the same cluster in every spread
  // frame; and the frames between are tracked from the nearest anchor.
  KmeansTracking tr;
  tr.anchors = 2.0;
  for (std::uint64_t seed : {0u, 1u, 2u}) {
    const Tensor<float> c = tracked_kmeans(s, 3, seed, tr);
    REQUIRE(c.shape() == Shape{7, 3, 3});
    for (int k = 0; k < 3; ++k) {
      auto cluster_of = [&](int t) {
        int best = -1;
        double bd = 1e30;
        for (int cl = 0; cl < 3; ++cl) {
          const Eigen::Vector3d x(c[(t * 3 + k) * 3], c[(t * 3 + k) * 3 + 1], c[(t * 3 + k) * 3 + 2]);
          const double d = (x - poses.centre(t, cl)).norm();
          if (d < bd) bd = d, best = cl;
        }
        CHECK(bd < 0.1);  // on a cluster's mean, not between two
        return best;
      };
      const int own = cluster_of(int(t0));
      for (int t : {0, 3, 6}) CHECK(cluster_of(t) == own);
      for (int t : {1, 2, 4, 5}) cluster_of(t);
    }
    // One restart of best_of is tracked_kmeans, with the same anchors reported.
    KmeansChoice why;
    const std::vector<Tensor<float>> one = tracked_kmeans_best_of({s}, 3, seed, 1, tr, &why);
    CHECK(std::equal(one[0].begin(), one[0].end(), c.begin()));
    CHECK(why.anchors == a.frames);
    CHECK(describe(why).find("started in frame " + std::to_string(t0)) != std::string::npos);
  }
  // Off (the default): frame 0 alone, and the result of before.
  KmeansChoice off;
  const std::vector<Tensor<float>> plain = tracked_kmeans_best_of({s}, 3, 1, 1, KmeansTracking{}, &off);
  CHECK(off.anchors == std::vector<index_t>{0});
  const Tensor<float> from0 = kmeans_detail::track_from(s, [&] {
    Rng rng(1);
    return kmeans_detail::kmeans_pp(s.frames[0], 3, rng);
  }(), kmeans_detail::only(0), 3, kmeans_detail::frame_motion(s));
  CHECK(std::equal(plain[0].begin(), plain[0].end(), from0.begin()));
  // A factor under 1 (no frame fits better than the best) or not finite is refused, naming the field.
  KmeansTracking bad;
  bad.anchors = 0.5;
  expect_error([&] { tracked_kmeans(s, 3, 0, bad); }, {"anchors 0.5", ">= 1"});
  bad.anchors = std::nan("");
  expect_error([&] { tracked_kmeans(s, 3, 0, bad); }, {"anchors"});
  // The recipe carries it: from_names' last argument.
  CHECK(KmeansRecipe::from_names(4, "rigid", 1, 8, "medial", 1.3).tracking.anchors == 1.3);
  CHECK(KmeansRecipe::from_names(4, "rigid", 1, 8, "medial").tracking.anchors == 0);
}
