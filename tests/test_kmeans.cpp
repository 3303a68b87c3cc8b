// Tracked k-means (geometry/kmeans.hpp): centres that follow moving clusters keep their labels, equal the
// clusters' means, depend on the seed only, and bad input is named.
#include <marionette/core/rng.hpp>
#include <marionette/geometry/kmeans.hpp>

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
}
