// marionette/geometry/kmeans.hpp: k-means of a point-cloud sequence whose centres follow the points: every
// frame's Lloyd iterations start from the previous frame's centres, so that centre k keeps the points it had
// as they move a little, and so follows one part of the body through the sequence.
//
//   Tensor<float> c = tracked_kmeans(seq, 24, /*seed=*/0);   // (T, 24, 3), in the sequence's coordinates
//
// Frame 0 starts from k-means++ (Arthur and Vassilvitskii 2007: each next centre drawn with probability
// proportional to the squared distance to the nearest one drawn so far), with the seeded Rng; every frame
// then runs Lloyd iterations (assign each point to its nearest centre, move each centre to the mean of its
// points) until no point changes centre or max_iters. A centre that loses all its points stays where it is.
// Sums are in double precision and in point order, so the result depends on the seed only.
//
// Not the paper's: train-skeleton --kmeans-targets uses the centres as the targets of the GT-supervised
// variant's loss (no ground truth used), and tools/kmeans_keypoints.py is the same floor in numpy for
// `marionette eval` (docs/QUALITY.md, session 19). Restarted in every frame instead, the centres' numbering
// would be arbitrary from frame to frame (SC 0.09-0.15 on the built-in bodies).
#pragma once
#include <algorithm>
#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include "../core/error.hpp"
#include "../core/rng.hpp"
#include "../core/tensor.hpp"
#include "../io/sequence.hpp"

namespace marionette {

namespace kmeans_detail {

inline double dist2(const Points& P, index_t i, const double* c) {
  const double dx = double(P(i, 0)) - c[0], dy = double(P(i, 1)) - c[1], dz = double(P(i, 2)) - c[2];
  return dx * dx + dy * dy + dz * dz;
}

// Index of the nearest of the K centres (the first among equals).
inline int nearest(const Points& P, index_t i, const std::vector<double>& c, int K) {
  int best = 0;
  double bd = std::numeric_limits<double>::infinity();
  for (int k = 0; k < K; ++k) {
    const double d = dist2(P, i, &c[std::size_t(k) * 3]);
    if (d < bd) bd = d, best = k;
  }
  return best;
}

inline std::vector<double> kmeans_pp(const Points& P, int K, Rng& rng) {
  const index_t N = P.rows();
  std::vector<double> c(std::size_t(K) * 3);
  auto put = [&](int k, index_t i) {
    for (int d = 0; d < 3; ++d) c[std::size_t(k) * 3 + d] = double(P(i, d));
  };
  put(0, index_t(rng.below(std::uint64_t(N))));
  std::vector<double> d2(static_cast<std::size_t>(N));
  double total = 0;
  for (index_t i = 0; i < N; ++i) total += d2[std::size_t(i)] = dist2(P, i, &c[0]);
  for (int k = 1; k < K; ++k) {
    index_t pick = N - 1;
    if (total > 0) {
      // If rounding leaves r >= 0 after the last point, take the last point with weight: a zero-weight one
      // already lies on a centre.
      while (pick > 0 && d2[std::size_t(pick)] == 0) --pick;
      double r = rng.uniform() * total;
      for (index_t i = 0; i < N; ++i)
        if ((r -= d2[std::size_t(i)]) < 0) {
          pick = i;
          break;
        }
    } else {
      pick = index_t(rng.below(std::uint64_t(N)));  // every point on a centre already
    }
    put(k, pick);
    total = 0;
    for (index_t i = 0; i < N; ++i) total += d2[std::size_t(i)] = std::min(d2[std::size_t(i)], dist2(P, i, &c[std::size_t(k) * 3]));
  }
  return c;
}

inline void lloyd(const Points& P, std::vector<double>& c, int K, int max_iters) {
  const index_t N = P.rows();
  std::vector<int> assign(static_cast<std::size_t>(N), -1);
  std::vector<double> sum(std::size_t(K) * 3);
  std::vector<index_t> count(static_cast<std::size_t>(K));
  for (int it = 0; it < max_iters; ++it) {
    bool changed = false;
    for (index_t i = 0; i < N; ++i) {
      const int k = nearest(P, i, c, K);
      changed |= k != assign[std::size_t(i)];
      assign[std::size_t(i)] = k;
    }
    if (!changed) return;
    std::fill(sum.begin(), sum.end(), 0.0);
    std::fill(count.begin(), count.end(), index_t(0));
    for (index_t i = 0; i < N; ++i) {
      const int k = assign[std::size_t(i)];
      ++count[std::size_t(k)];
      for (int d = 0; d < 3; ++d) sum[std::size_t(k) * 3 + d] += double(P(i, d));
    }
    for (int k = 0; k < K; ++k)
      if (count[std::size_t(k)] > 0)
        for (int d = 0; d < 3; ++d) c[std::size_t(k) * 3 + d] = sum[std::size_t(k) * 3 + d] / double(count[std::size_t(k)]);
  }
}

}  // namespace kmeans_detail

// (T, K, 3) centres per frame, in the sequence's coordinates. Every frame needs at least K points.
inline Tensor<float> tracked_kmeans(const Sequence& seq, int K, std::uint64_t seed, int max_iters = 100) {
  const std::string who = seq.source.empty() ? std::string("tracked_kmeans") : seq.source;
  MARIONETTE_CHECK(!seq.frames.empty(), who, ": k-means needs at least one frame");
  MARIONETTE_CHECK(K >= 1 && max_iters >= 1, who, ": k-means needs K >= 1 and max_iters >= 1 (got ", K, ", ", max_iters, ")");
  const index_t T = index_t(seq.frames.size());
  Tensor<float> out({T, index_t(K), 3});
  Rng rng(seed);
  std::vector<double> c;
  for (index_t t = 0; t < T; ++t) {
    const Points& P = seq.frames[std::size_t(t)];
    MARIONETTE_CHECK(P.rows() >= K, who, ": frame ", t, " has ", P.rows(), " points, fewer than the ", K, " k-means centres");
    if (t == 0) c = kmeans_detail::kmeans_pp(P, K, rng);
    kmeans_detail::lloyd(P, c, K, max_iters);
    for (int k = 0; k < K; ++k)
      for (int d = 0; d < 3; ++d) out[(t * K + k) * 3 + d] = float(c[std::size_t(k) * 3 + d]);
  }
  return out;
}

}  // namespace marionette
