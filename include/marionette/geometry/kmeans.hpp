// marionette/geometry/kmeans.hpp: k-means of a point-cloud sequence whose centres follow the points: every
// frame's Lloyd iterations start from the previous frame's centres, so that centre k keeps the points it had
// as they move a little, and so follows one part of the body through the sequence.
//
//   Tensor<float> c = tracked_kmeans(seq, 24, /*seed=*/0);   // (T, 24, 3), in the sequence's coordinates
//   std::vector<Tensor<float>> cs = tracked_kmeans(seqs, 24, 0);  // several clips of one body, numbered alike
//   KmeansChoice why;
//   cs = tracked_kmeans_best_of(seqs, 24, 0, /*restarts=*/16, {}, &why);  // the least deforming of 16 solutions
//   KmeansTracking still;               // how the centres follow the points (see KmeansTracking below)
//   still.motion = KmeansMotion::none;  // centres not moved with the body (sessions 19-23)
//   c = tracked_kmeans(seq, 24, 0, still);
//   cs = tracked_kmeans_best_of(seqs, 24, 0, 16, still, &why);  // every restart tracked so
//
// Frame 0 starts from k-means++ (Arthur and Vassilvitskii 2007: each next centre drawn with probability
// proportional to the squared distance to the nearest one drawn so far), with the seeded Rng; every frame
// then runs Lloyd iterations (assign each point to its nearest centre, move each centre to the mean of its
// points) until no point changes centre or max_iters (a field of KmeansTracking, as are motion, frame_iters and
// smooth below). A centre that loses all its points stays where it is. Sums are in double precision and in
// point order, so the result depends on the seed (and the KmeansTracking) only.
//
// KmeansMotion::rigid (the default since session 24; not the paper's): before a frame's Lloyd iterations the
// last frame's centres are moved by the rigid motion that takes the last frame's points onto this frame's
// (ICP, point to point, from the identity: frame_motion below). A body that walks, turns or waves moves by
// about a part's width from one frame to the next (the hand's wave: 1.2 cm median against 2.0 cm between
// neighbouring joints), and centres started where the parts were are then taken by the neighbouring part;
// moved with the body first, each needs only its own part's motion relative to the whole. KmeansMotion::none
// starts from the last frame's centres where they are (sessions 19-23).
//
// frame_iters > 0 (session 27; not the paper's; the `marionette` tool's default is 8): every frame after the
// first runs at most that many Lloyd iterations from the centres it was handed, the first frame max_iters.
// Run until no point changes centre, the iterations of a frame can carry a centre across to the next part
// (each moves the boundaries a little, and it takes many to move a centre off its part), so the numbering of
// the parts drifts over the clip; a few iterations still follow a part's own motion (a Lloyd step moves a
// centre to the mean of its points) but leave the partition where the last frame had it. The kept centres
// scored higher as keypoints with 8 than until convergence: 0.876 -> 0.886 in the mean of eleven clips over
// ten seeds (docs/QUALITY.md, session 27).
//
// Not the paper's: train-skeleton --kmeans-targets uses the centres as the targets of the GT-supervised
// variant's loss (no ground truth used), and tools/kmeans_keypoints.py is the same floor in numpy for
// `marionette eval` (docs/QUALITY.md, session 19). Restarted in every frame instead, the centres' numbering
// would be arbitrary from frame to frame (SC 0.09-0.15 on the built-in bodies).
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include <Eigen/Dense>

#include "../core/error.hpp"
#include "../core/parallel.hpp"
#include "../core/progress.hpp"
#include "../core/rng.hpp"
#include "../core/tensor.hpp"
#include "../io/sequence.hpp"
#include "knn.hpp"
#include "skinning.hpp"

namespace marionette {

// How a frame's k-means starts from the last frame's centres (see the top of this file).
enum class KmeansMotion { none, rigid };

inline const char* kmeans_motion_name(KmeansMotion m) { return m == KmeansMotion::rigid ? "rigid" : "none"; }
inline KmeansMotion kmeans_motion_from_name(const std::string& s) {
  MARIONETTE_CHECK(s == "rigid" || s == "none", "k-means motion '", s, "': expected rigid or none");
  return s == "rigid" ? KmeansMotion::rigid : KmeansMotion::none;
}

// How tracked_kmeans and tracked_kmeans_best_of follow the points from frame to frame, and what they do with
// the centres after. One struct for all three functions, and every field means the same in each, so that
// tracked_kmeans_best_of with one restart is tracked_kmeans with the same KmeansTracking. The defaults are the
// library's and stay as they are, so that a caller's results of before do not change; the `marionette` tool
// draws with its own (KmeansSettings in tools/marionette.cpp: frame_iters 8, smooth 1, and 16 restarts).
// How many restarts is not here: it is tracked_kmeans_best_of's own argument, the one thing that function adds.
struct KmeansTracking {
  // At most this many Lloyd iterations in the first frame (>= 1), and in every frame when frame_iters = 0.
  int max_iters = 100;
  // How each frame's centres start from the last frame's: moved with the body (rigid, since session 24) or where
  // they are (none, sessions 19-23); the top of this file.
  KmeansMotion motion = KmeansMotion::rigid;
  // > 0: at most this many in every frame after the first (and never more than max_iters; session 27, the top
  // of this file); 0: max_iters in every frame. Must be >= 0.
  int frame_iters = 0;
  // > 0: the centres of each clip then averaged over the frames, smooth_centres with this sigma in frames and
  // the clip's motion (session 26); by tracked_kmeans_best_of after it has chosen, its deformation scored on the
  // centres as tracked. 0: as tracked. Must be finite and >= 0.
  double smooth = 0;
  // > 0 (session 30; not the paper's): anchored to the poses that come back. The first clip's k-means starts in
  // its most spread-out frame (the points' largest RMS distance from their mean: an open hand, not a fist), and
  // every frame whose points that frame's fit rigidly (ICP) within `anchors` times as far as its best fit of
  // any other frame (the same pose again) starts from that frame's centres moved there; every other frame is
  // tracked from its nearest anchor (the earlier of two as near), so that a centre handed to another part while
  // the body passes through contact gets its own part back when the pose returns (kmeans_detail::find_anchors,
  // docs/QUALITY.md, session 30). 0: the first clip from frame 0, every frame from the last (sessions 19-29).
  // Later clips are bridged as before. Must be 0 or >= 1.
  double anchors = 0;
};

// A rigid motion x -> R x + t.
struct RigidMotion {
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
};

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

// argmin over rotations R and translations t of sum_i |R a_i + t - b_i|^2: both sets moved to their means,
// then skinning.hpp's kabsch_rotation (det R = +1), and t takes a's mean onto b's.
inline RigidMotion fit_rigid(const std::vector<Eigen::Vector3d>& a, const std::vector<Eigen::Vector3d>& b) {
  Eigen::Vector3d ma = Eigen::Vector3d::Zero(), mb = Eigen::Vector3d::Zero();
  for (std::size_t i = 0; i < a.size(); ++i) ma += a[i], mb += b[i];
  ma /= double(std::max<std::size_t>(a.size(), 1));
  mb /= double(std::max<std::size_t>(b.size(), 1));
  std::vector<Eigen::Vector3d> ac(a.size()), bc(b.size());
  for (std::size_t i = 0; i < a.size(); ++i) ac[i] = a[i] - ma, bc[i] = b[i] - mb;
  RigidMotion m;
  m.R = kabsch_rotation(ac, bc);
  m.t = mb - m.R * ma;
  return m;
}

inline void check_tracking(const KmeansTracking& t) {
  MARIONETTE_CHECK(t.frame_iters >= 0, "tracked_kmeans: frame_iters ", t.frame_iters,
                   " must be >= 0 (0: max_iters in every frame)");
  MARIONETTE_CHECK(std::isfinite(t.smooth) && t.smooth >= 0, "tracked_kmeans: smooth ", t.smooth,
                   " must be finite and >= 0 (0: the centres as tracked)");
  MARIONETTE_CHECK(std::isfinite(t.anchors) && (t.anchors == 0 || t.anchors >= 1), "tracked_kmeans: anchors ", t.anchors,
                   " must be 0 (none) or a factor >= 1");
}

inline void check_frames(const Sequence& seq, int K, int max_iters) {
  const std::string who = seq.source.empty() ? std::string("tracked_kmeans") : seq.source;
  MARIONETTE_CHECK(!seq.frames.empty(), who, ": k-means needs at least one frame");
  MARIONETTE_CHECK(K >= 1 && max_iters >= 1, who, ": k-means needs K >= 1 and max_iters >= 1 (got ", K, ", ", max_iters, ")");
  for (std::size_t t = 0; t < seq.frames.size(); ++t)
    MARIONETTE_CHECK(seq.frames[t].rows() >= K, who, ": frame ", t, " has ", seq.frames[t].rows(), " points, fewer than the ",
                     K, " k-means centres");
}

// Every check of the public functions' arguments, before any work (and outside any parallel region).
// The clips are [first, last), so that one clip is checked without copying it into a vector.
inline void check(const Sequence* first, const Sequence* last, int K, const KmeansTracking& tracking) {
  for (const Sequence* s = first; s != last; ++s) check_frames(*s, K, tracking.max_iters);
  check_tracking(tracking);
}

// The frames a clip's tracking starts from (KmeansTracking::anchors): frames[0] = t0, where the k-means is
// drawn, then the other anchors in order, each with the rigid motion that takes frame t0 onto it. Only t0: the
// tracking of sessions 19-29.
struct Anchors {
  std::vector<index_t> frames;
  std::vector<RigidMotion> from_t0;  // alongside frames; the identity for t0
};

inline Anchors only(index_t t0) { return Anchors{{t0}, {RigidMotion{}}}; }

// Tracks seq from the centres c of frame anchors.frames[0] = t0: Lloyd's iterations in frame t0 (at most
// tracking.max_iters); in each other anchor from t0's centres moved there; then each frame from its nearest
// anchor (the earlier of two as near), forward from the one before it or back from the one after it, each at
// most tracking.frame_iters when that is > 0 (checked by the caller: check_tracking). With t0 the only anchor:
// each later frame from the one before it, then each earlier frame (t0 - 1 down to 0) from the one after it.
// motion: empty, or frame_motion(seq) (motion[t] takes frame t - 1 onto frame t; its inverse is used going
// back), as the caller chose by tracking.motion; tracking.smooth is the caller's to apply, too.
inline Tensor<float> track_from(const Sequence& seq, std::vector<double> c, const Anchors& anchors, int K,
                                const std::vector<RigidMotion>& motion, const KmeansTracking& tracking = {}) {
  const int max_iters = tracking.max_iters, frame_iters = tracking.frame_iters;
  const int iters = frame_iters <= 0 ? max_iters : std::min(frame_iters, max_iters);
  const index_t T = index_t(seq.frames.size()), t0 = anchors.frames[0];
  Tensor<float> out({T, index_t(K), 3});
  auto move = [&](const RigidMotion& m, bool inverse) {
    for (int k = 0; k < K; ++k) {
      const Eigen::Vector3d x(c[std::size_t(k) * 3], c[std::size_t(k) * 3 + 1], c[std::size_t(k) * 3 + 2]);
      const Eigen::Vector3d y = inverse ? Eigen::Vector3d(m.R.transpose() * (x - m.t)) : Eigen::Vector3d(m.R * x + m.t);
      for (int d = 0; d < 3; ++d) c[std::size_t(k) * 3 + d] = y[d];
    }
  };
  auto fit = [&](index_t t, int n) {
    lloyd(seq.frames[std::size_t(t)], c, K, n);
    for (int k = 0; k < K; ++k)
      for (int d = 0; d < 3; ++d) out[(t * K + k) * 3 + d] = float(c[std::size_t(k) * 3 + d]);
  };
  auto load = [&](index_t t) {
    for (int k = 0; k < K; ++k)
      for (int d = 0; d < 3; ++d) c[std::size_t(k) * 3 + d] = double(out[(t * K + k) * 3 + d]);
  };
  std::vector<index_t> sorted = anchors.frames;
  std::sort(sorted.begin(), sorted.end());
  auto nearest_anchor = [&](index_t t) {
    index_t best = sorted[0];
    for (index_t a : sorted)
      if (std::abs(a - t) < std::abs(best - t)) best = a;  // sorted: the earlier of two as near stays
    return best;
  };
  fit(t0, max_iters);
  for (std::size_t i = 1; i < anchors.frames.size(); ++i) {
    load(t0);
    move(anchors.from_t0[i], false);
    fit(anchors.frames[i], iters);
  }
  for (std::size_t i = 0; i < anchors.frames.size(); ++i) {
    const index_t a = anchors.frames[i];
    load(a);
    for (index_t t = a + 1; t < T && nearest_anchor(t) == a; ++t) {
      if (!motion.empty()) move(motion[std::size_t(t)], false);
      fit(t, iters);
    }
    load(a);
    for (index_t t = a - 1; t >= 0 && nearest_anchor(t) == a; --t) {
      if (!motion.empty()) move(motion[std::size_t(t + 1)], true);
      fit(t, iters);
    }
  }
  return out;
}

inline void mean_of(const Points& P, double m[3]) {
  m[0] = m[1] = m[2] = 0;
  for (index_t i = 0; i < P.rows(); ++i)
    for (int d = 0; d < 3; ++d) m[d] += double(P(i, d));
  for (int d = 0; d < 3; ++d) m[d] /= double(std::max<index_t>(P.rows(), 1));
}

// At most 1024 evenly spaced points of P.
inline std::vector<Eigen::Vector3d> subsample(const Points& P) {
  const index_t step = std::max<index_t>(1, (index_t(P.rows()) + 1023) / 1024);
  std::vector<Eigen::Vector3d> a;
  for (index_t i = 0; i < index_t(P.rows()); i += step) a.emplace_back(P(i, 0), P(i, 1), P(i, 2));
  return a;
}

// ICP (point to point) of the points a onto `to` (its KD-tree given) from the motion m: `rounds` rounds of
// matching each moved point to its nearest and refitting (fit_rigid), or until the matches repeat.
inline RigidMotion icp(const std::vector<Eigen::Vector3d>& a, const Points& to, const KdTree3<float>& tree, RigidMotion m,
                       int rounds) {
  std::vector<Eigen::Vector3d> b(a.size());
  std::vector<index_t> match(a.size(), -1);
  for (int it = 0; it < rounds; ++it) {
    bool changed = false;
    for (std::size_t i = 0; i < a.size(); ++i) {
      const Eigen::Vector3d y = m.R * a[i] + m.t;
      const float q[3] = {float(y[0]), float(y[1]), float(y[2])};
      const index_t j = tree.nearest(q).index;
      changed |= j != match[i];
      match[i] = j;
      b[i] = Eigen::Vector3d(to(j, 0), to(j, 1), to(j, 2));
    }
    if (!changed) break;
    m = fit_rigid(a, b);
  }
  return m;
}

// motion[t], t >= 1: the rigid motion taking frame t - 1's points onto frame t's, by ICP (Besl and McKay
// 1992, point to point): from the identity, rounds of matching each of at most 1024 evenly spaced points of
// frame t - 1, moved by the current estimate, to its nearest point of frame t (a KD-tree) and refitting
// (fit_rigid), `rounds` of them or until the matches repeat (then so would the fit). motion[0] is the
// identity. It does not depend on the centres, so tracked_kmeans_best_of computes it once for all restarts.
// Ten rounds, not convergence: a body is not rigid, and ICP run until the matches repeat also fits the limbs'
// own motion into the whole body's; the centres then tracked worse on the hand's grasp and count and the
// humanoid's jump (SC of the kept solutions 0.749 / 0.697 / 0.898 at 10 rounds, 0.695 / 0.679 / 0.811 run to
// convergence; its walk and dance a little better converged, 0.898 / 0.923 against 0.887 / 0.900;
// docs/QUALITY.md, session 24).
inline std::vector<RigidMotion> frame_motion(const Sequence& seq, int rounds = 10) {
  const std::size_t T = seq.frames.size();
  std::vector<RigidMotion> motion(T);
  parallel_for(1, index_t(T), 1, [&](index_t b, index_t e) {
    for (index_t t = b; t < e; ++t) {
      const Points& to = seq.frames[std::size_t(t)];
      const Tensor<float> dst = points_tensor(to);
      const KdTree3<float> tree(dst);
      motion[std::size_t(t)] = icp(subsample(seq.frames[std::size_t(t - 1)]), to, tree, RigidMotion{}, rounds);
    }
  });
  return motion;
}

// The frame whose points lie furthest from their mean (root mean square; the first of equals): the pose most
// spread out, where parts that touch in other frames (a fist's fingers) are apart.
inline index_t spread_frame(const Sequence& seq) {
  index_t best = 0;
  double best_r = -1;
  for (std::size_t t = 0; t < seq.frames.size(); ++t) {
    const Points& P = seq.frames[t];
    double m[3], r = 0;
    mean_of(P, m);
    for (index_t i = 0; i < P.rows(); ++i)
      for (int d = 0; d < 3; ++d) r += (double(P(i, d)) - m[d]) * (double(P(i, d)) - m[d]);
    r /= double(std::max<index_t>(P.rows(), 1));
    if (r > best_r) best_r = r, best = index_t(t);
  }
  return best;
}

// KmeansTracking::anchors (session 30): frame t0 = spread_frame(seq) and the frames its points fit as well as
// the same pose again. For each frame f, frame t0's points (at most 1024) are moved onto f's by ICP (30 rounds)
// from the motion that chains motion[] from t0 to f (the identity without motion), and the fit is the mean of
// two median distances: from those moved points to their nearest of f's, and from f's (at most 1024) to their
// nearest moved point. The anchors are t0 and every frame whose fit is at most `factor` times the least fit of
// any frame but t0. One frame: t0 alone.
inline Anchors find_anchors(const Sequence& seq, const std::vector<RigidMotion>& motion, double factor) {
  const index_t T = index_t(seq.frames.size()), t0 = spread_frame(seq);
  std::vector<RigidMotion> chain(static_cast<std::size_t>(T));  // chain[f] takes frame t0 onto frame f
  if (!motion.empty()) {
    for (index_t f = t0 + 1; f < T; ++f) {
      const RigidMotion& a = motion[std::size_t(f)];
      chain[std::size_t(f)].R = a.R * chain[std::size_t(f - 1)].R;
      chain[std::size_t(f)].t = a.R * chain[std::size_t(f - 1)].t + a.t;
    }
    for (index_t f = t0 - 1; f >= 0; --f) {  // x_{f+1} = R x_f + t, so x_f = R^T (x_{f+1} - t)
      const RigidMotion& a = motion[std::size_t(f + 1)];
      chain[std::size_t(f)].R = a.R.transpose() * chain[std::size_t(f + 1)].R;
      chain[std::size_t(f)].t = a.R.transpose() * (chain[std::size_t(f + 1)].t - a.t);
    }
  }
  const std::vector<Eigen::Vector3d> src = subsample(seq.frames[std::size_t(t0)]);
  std::vector<RigidMotion> fitted(static_cast<std::size_t>(T));
  std::vector<double> fit(static_cast<std::size_t>(T), 0.0);
  parallel_for(0, T, 1, [&](index_t b, index_t e) {
    for (index_t f = b; f < e; ++f) {
      if (f == t0) continue;
      const Points& to = seq.frames[std::size_t(f)];
      const Tensor<float> dst = points_tensor(to);
      const KdTree3<float> tree(dst);
      const RigidMotion m = icp(src, to, tree, chain[std::size_t(f)], 30);
      Tensor<float> moved({index_t(src.size()), 3});
      std::vector<double> d1, d2;
      for (std::size_t i = 0; i < src.size(); ++i) {
        const Eigen::Vector3d y = m.R * src[i] + m.t;
        for (int d = 0; d < 3; ++d) moved[index_t(i) * 3 + d] = float(y[d]);
        d1.push_back(std::sqrt(double(tree.nearest(&moved[index_t(i) * 3]).dist_sq)));
      }
      const KdTree3<float> mtree(moved);
      for (const Eigen::Vector3d& q : subsample(to)) {
        const float qq[3] = {float(q[0]), float(q[1]), float(q[2])};
        d2.push_back(std::sqrt(double(mtree.nearest(qq).dist_sq)));
      }
      auto median = [](std::vector<double>& v) {
        std::nth_element(v.begin(), v.begin() + std::ptrdiff_t(v.size() / 2), v.end());
        return v[v.size() / 2];
      };
      fitted[std::size_t(f)] = m;
      fit[std::size_t(f)] = 0.5 * (median(d1) + median(d2));
    }
  });
  Anchors out = only(t0);
  double least = std::numeric_limits<double>::infinity();
  for (index_t f = 0; f < T; ++f)
    if (f != t0) least = std::min(least, fit[std::size_t(f)]);
  for (index_t f = 0; f < T; ++f)
    if (f != t0 && fit[std::size_t(f)] <= factor * least) {
      out.frames.push_back(f);
      out.from_t0.push_back(fitted[std::size_t(f)]);
    }
  return out;
}

// The anchors a clip's tracking starts from (KmeansTracking::anchors, its motion as track_from's), or its frame 0
// alone. Only the first clip's: a later one is bridged at one frame (track_clips).
inline Anchors first_anchors(const Sequence& seq, const std::vector<RigidMotion>& motion, const KmeansTracking& tracking) {
  return tracking.anchors > 0 ? find_anchors(seq, motion, tracking.anchors) : only(0);
}

// The k-means energy of every step-th point of P, moved by -m, against the centres c: the mean squared
// distance to the nearest centre.
inline double energy(const Points& P, const double m[3], index_t step, const double* c, int K) {
  double e = 0;
  index_t n = 0;
  for (index_t i = 0; i < P.rows(); i += step, ++n) {
    double bd = std::numeric_limits<double>::infinity();
    for (int k = 0; k < K; ++k) {
      double d2 = 0;
      for (int d = 0; d < 3; ++d) {
        const double x = double(P(i, d)) - m[d] - c[std::size_t(k) * 3 + d];
        d2 += x * x;
      }
      bd = std::min(bd, d2);
    }
    e += bd;
  }
  return e / double(std::max<index_t>(n, 1));
}

}  // namespace kmeans_detail

// Not the paper's (session 26): the centres c (T, K, 3) of one clip averaged over the frames around each, with
// Gaussian weights exp(-d^2 / (2 sigma^2)) over the frames d = -ceil(3 sigma) .. ceil(3 sigma) away (fewer at
// the clip's ends, the weights renormalized), each neighbour's centres first carried into frame t by the
// body's rigid motion between the two frames (motion as track_from's: motion[t] takes frame t - 1 onto frame
// t; empty: no motion, a plain moving average). A frame's k-means centre moves with the random sample of
// points of that frame (3000 per frame on the built-in bodies: 107 per centre on the hand), and where two
// centres are about as near a joint that noise decides from frame to frame which is the nearer; averaged over
// the frames the centres of the kept solutions scored higher as keypoints on each of the eleven built-in and
// motion-capture clips measured (sigma 1, five seeds each: 0.859 -> 0.871 in the mean, docs/QUALITY.md,
// session 26). Carried with the body so that a body that travels or turns fast is not blurred: on the hand's
// wave a plain average with sigma 2 scored 0.727 in a numpy prototype, carried 0.795. sigma = 0 returns c
// unchanged.
inline Tensor<float> smooth_centres(const Tensor<float>& c, const std::vector<RigidMotion>& motion, double sigma) {
  MARIONETTE_CHECK(c.rank() == 3 && c.dim(2) == 3, "smooth_centres: needs (T, K, 3) centres");
  MARIONETTE_CHECK(std::isfinite(sigma) && sigma >= 0, "smooth_centres: sigma ", sigma, " must be finite and >= 0");
  const index_t T = c.dim(0), K = c.dim(1);
  MARIONETTE_CHECK(motion.empty() || index_t(motion.size()) == T, "smooth_centres: ", motion.size(),
                   " motions for ", T, " frames");
  if (sigma == 0 || T < 2) return c;
  const index_t r = std::min<index_t>(T - 1, index_t(std::ceil(3 * sigma)));
  Tensor<float> out({T, K, 3});
  parallel_for(0, T, 1, [&](index_t b, index_t e) {
    std::vector<Eigen::Vector3d> acc(static_cast<std::size_t>(K));
    for (index_t t = b; t < e; ++t) {
      std::fill(acc.begin(), acc.end(), Eigen::Vector3d::Zero());
      double wsum = 0;
      for (int dir = -1; dir <= 1; dir += 2) {  // walk away from t both ways, carrying the motion along
        RigidMotion m;                          // takes frame s onto frame t
        for (index_t d = dir < 0 ? 0 : 1; d <= r; ++d) {
          const index_t s = t + dir * d;
          if (s < 0 || s >= T) break;
          if (d > 0 && !motion.empty()) {
            // dir > 0: frame s = (s - 1) + 1, so x_s = R_s x_{s-1} + t_s and x_t = m(x_{s-1}) = m(R_s^T (x_s - t_s)).
            // dir < 0: x_{s+1} = R_{s+1} x_s + t_{s+1}, so m becomes m o motion[s + 1].
            const RigidMotion& a = motion[std::size_t(dir > 0 ? s : s + 1)];
            if (dir > 0) {
              m.t = m.t - m.R * a.R.transpose() * a.t;
              m.R = m.R * a.R.transpose();
            } else {
              m.t = m.R * a.t + m.t;
              m.R = m.R * a.R;
            }
          }
          const double w = std::exp(-0.5 * double(d * d) / (sigma * sigma));
          wsum += w;
          for (index_t k = 0; k < K; ++k) {
            const Eigen::Vector3d x(c[(s * K + k) * 3], c[(s * K + k) * 3 + 1], c[(s * K + k) * 3 + 2]);
            acc[std::size_t(k)] += w * (m.R * x + m.t);
          }
        }
      }
      for (index_t k = 0; k < K; ++k)
        for (int d = 0; d < 3; ++d) out[(t * K + k) * 3 + d] = float(acc[std::size_t(k)][d] / wsum);
    }
  });
  return out;
}

// (T, K, 3) centres per frame, in the sequence's coordinates. Every frame needs at least K points.
inline Tensor<float> tracked_kmeans(const Sequence& seq, int K, std::uint64_t seed, const KmeansTracking& tracking = {}) {
  kmeans_detail::check(&seq, &seq + 1, K, tracking);
  Rng rng(seed);
  const std::vector<RigidMotion> motion =
      tracking.motion == KmeansMotion::rigid ? kmeans_detail::frame_motion(seq) : std::vector<RigidMotion>{};
  const kmeans_detail::Anchors anchors = kmeans_detail::first_anchors(seq, motion, tracking);
  const Tensor<float> out = kmeans_detail::track_from(
      seq, kmeans_detail::kmeans_pp(seq.frames[std::size_t(anchors.frames[0])], K, rng), anchors, K, motion, tracking);
  return tracking.smooth > 0 ? smooth_centres(out, motion, tracking.smooth) : out;
}

// Several sequences of one body, their centres numbered alike. The first is tracked as above. A later one is
// bridged to the frames tracked before it at the pair of frames that look most alike: of its frames and the
// frames already tracked (of any sequence before it), the pair whose k-means energy is least, the new frame's
// points against the old frame's centres with both frames moved to their points' mean. The new sequence is
// tracked from that frame, started from the old frame's centres moved with it, forward to its end and back to
// its start. So centre k keeps its part in a clip wherever the clip passes through a pose the body took
// before, wherever in the room it is. Not matched: a clip whose poses are all new, or that faces another way
// (the energy is not rotated); it gets the nearest pose's centres and Lloyd's iterations move them, so the
// numbering is carried as far as the poses allow. The search looks at most at 32 frames of the new clip, 512
// of the old ones and 500 points of a frame, evenly spaced, so its cost does not grow with the data.
// (kmeans_detail::track_clips takes each clip's frame_motion, or empty ones, computed by the caller from
// tracking.motion: clip_motions; and leaves tracking.smooth to the caller: smooth_clips.)
namespace kmeans_detail {
inline std::vector<Tensor<float>> track_clips(const std::vector<Sequence>& seqs, int K, std::uint64_t seed,
                                              const std::vector<std::vector<RigidMotion>>& motions,
                                              const Anchors& first, const KmeansTracking& tracking = {}) {
  Rng rng(seed);
  std::vector<Tensor<float>> out;
  std::vector<std::vector<double>> seen;  // every tracked frame's centres, moved by minus its points' mean
  for (std::size_t i = 0; i < seqs.size(); ++i) {
    const Sequence& s = seqs[i];
    const index_t T = index_t(s.frames.size());
    if (seen.empty()) {
      out.push_back(track_from(s, kmeans_pp(s.frames[std::size_t(first.frames[0])], K, rng), first, K, motions[i], tracking));
    } else {
      const index_t F = index_t(seen.size()), new_step = (T + 31) / 32, old_step = (F + 511) / 512;
      double best = std::numeric_limits<double>::infinity();
      index_t t0 = 0, f0 = 0;
      for (index_t t = 0; t < T; t += new_step) {
        const Points& P = s.frames[std::size_t(t)];
        double m[3];
        mean_of(P, m);
        const index_t pstep = std::max<index_t>(1, P.rows() / 500);
        for (index_t f = 0; f < F; f += old_step) {
          const double e = energy(P, m, pstep, seen[std::size_t(f)].data(), K);
          if (e < best) best = e, t0 = t, f0 = f;  // the first among equals
        }
      }
      double m[3];
      mean_of(s.frames[std::size_t(t0)], m);
      std::vector<double> c = seen[std::size_t(f0)];
      for (int k = 0; k < K; ++k)
        for (int d = 0; d < 3; ++d) c[std::size_t(k) * 3 + d] += m[d];
      out.push_back(track_from(s, std::move(c), only(t0), K, motions[i], tracking));
    }
    const Tensor<float>& o = out.back();
    for (index_t t = 0; t < T; ++t) {
      double m[3];
      mean_of(s.frames[std::size_t(t)], m);
      std::vector<double> cand(std::size_t(K) * 3);
      for (int k = 0; k < K; ++k)
        for (int d = 0; d < 3; ++d) cand[std::size_t(k) * 3 + d] = double(o[(t * K + k) * 3 + d]) - m[d];
      seen.push_back(std::move(cand));
    }
  }
  return out;
}

inline std::vector<std::vector<RigidMotion>> clip_motions(const std::vector<Sequence>& seqs, KmeansMotion motion) {
  std::vector<std::vector<RigidMotion>> m(seqs.size());
  if (motion == KmeansMotion::rigid)
    for (std::size_t i = 0; i < seqs.size(); ++i) m[i] = frame_motion(seqs[i]);
  return m;
}

// smooth > 0: each clip's centres averaged over its frames with its motion (smooth_centres); else as tracked.
inline void smooth_clips(std::vector<Tensor<float>>& cs, const std::vector<std::vector<RigidMotion>>& motions,
                         double smooth) {
  if (smooth > 0)
    for (std::size_t i = 0; i < cs.size(); ++i) cs[i] = smooth_centres(cs[i], motions[i], smooth);
}
}  // namespace kmeans_detail

inline std::vector<Tensor<float>> tracked_kmeans(const std::vector<Sequence>& seqs, int K, std::uint64_t seed,
                                                 const KmeansTracking& tracking = {}) {
  kmeans_detail::check(seqs.data(), seqs.data() + seqs.size(), K, tracking);
  const std::vector<std::vector<RigidMotion>> motions = kmeans_detail::clip_motions(seqs, tracking.motion);
  std::vector<Tensor<float>> out =
      kmeans_detail::track_clips(seqs, K, seed, motions, kmeans_detail::first_anchors(seqs[0], motions[0], tracking), tracking);
  kmeans_detail::smooth_clips(out, motions, tracking.smooth);
  return out;
}

// How much a solution's centres change their configuration over the frames (not the paper's; session 23): the
// mean, over every pair of centres, of the coefficient of variation of their distance (its standard deviation
// over the frames of every clip, over its mean). A body is rigid parts that turn at joints, so centres that
// each stay on one part keep their distances but for the turning between the parts; a centre that slides over
// a joint, or hands its points to another part, changes them. Pairs whose mean distance is 0 (two centres on
// one point throughout) count 0. cs: (T, K, 3) per clip, as tracked_kmeans returns; K >= 2 (K = 1 gives 0).
inline double centre_deformation(const std::vector<Tensor<float>>& cs) {
  MARIONETTE_CHECK(!cs.empty() && cs[0].rank() == 3 && cs[0].dim(2) == 3, "centre_deformation: needs (T, K, 3) centres");
  const index_t K = cs[0].dim(1);
  std::vector<double> s1(std::size_t(K * K)), s2(std::size_t(K * K));
  double frames = 0;
  for (const Tensor<float>& c : cs) {
    MARIONETTE_CHECK(c.rank() == 3 && c.dim(1) == K && c.dim(2) == 3, "centre_deformation: every clip needs (T, ", K, ", 3) centres");
    for (index_t t = 0; t < c.dim(0); ++t, ++frames)
      for (index_t a = 0; a < K; ++a)
        for (index_t b = a + 1; b < K; ++b) {
          double d2 = 0;
          for (int d = 0; d < 3; ++d) {
            const double x = double(c[(t * K + a) * 3 + d]) - double(c[(t * K + b) * 3 + d]);
            d2 += x * x;
          }
          const double dist = std::sqrt(d2);
          s1[std::size_t(a * K + b)] += dist;
          s2[std::size_t(a * K + b)] += d2;
        }
  }
  double sum = 0;
  index_t pairs = 0;
  for (index_t a = 0; a < K; ++a)
    for (index_t b = a + 1; b < K; ++b, ++pairs) {
      const double m = s1[std::size_t(a * K + b)] / frames, v = s2[std::size_t(a * K + b)] / frames - m * m;
      if (m > 0) sum += std::sqrt(std::max(v, 0.0)) / m;
    }
  return pairs ? sum / double(pairs) : 0.0;
}

// The seed of restart r of tracked_kmeans_best_of: r = 0 is `seed` itself (so one restart is tracked_kmeans),
// the others are drawn in order from a generator of its own, so that they share no stream with Rng(seed).
inline std::uint64_t kmeans_restart_seed(std::uint64_t seed, int r) {
  if (r == 0) return seed;
  Rng g(seed ^ 0x6b6d65616e73ull);  // "kmeans"
  std::uint64_t s = 0;
  for (int i = 0; i < r; ++i) s = g.next_u64();
  return s;
}

struct KmeansChoice {
  int chosen = 0;                    // the restart kept
  std::vector<std::uint64_t> seeds;  // of every restart
  std::vector<double> deformation;   // of every restart (centre_deformation)
  std::vector<index_t> anchors;      // the first clip's frames tracked from (KmeansTracking::anchors; the first: t0)
};

// Not the paper's (session 23): `restarts` tracked k-means solutions of the same clips from different
// k-means++ draws (kmeans_restart_seed(seed, r)), and the one whose centres deform least (centre_deformation,
// the first among equals) is returned: the unsupervised choice, as scikit-learn's n_init keeps the least
// energy, but by rigidity, because the solutions' energies barely differ while their numbering of the parts
// does (docs/QUALITY.md, "Sixteen k-means solutions, the most rigid kept"). The restarts run in parallel_for;
// the result depends on the seed, the restart count and the tracking only. Every restart is tracked as
// `tracking` says, and tracking.smooth > 0 then averages the kept centres over the frames (after the choice: the
// deformation is scored on the centres as tracked). choice: if given, which restart was kept and why.
// progress: if given, its total grows by `restarts` and it ticks as each restart ends (core/progress.hpp).
inline std::vector<Tensor<float>> tracked_kmeans_best_of(const std::vector<Sequence>& seqs, int K, std::uint64_t seed,
                                                         int restarts, const KmeansTracking& tracking = {},
                                                         KmeansChoice* choice = nullptr, Progress* progress = nullptr) {
  MARIONETTE_CHECK(restarts >= 1, "tracked_kmeans_best_of: needs at least one restart (got ", restarts, ")");
  kmeans_detail::check(seqs.data(), seqs.data() + seqs.size(), K, tracking);  // before the parallel region
  const std::vector<std::vector<RigidMotion>> motions = kmeans_detail::clip_motions(seqs, tracking.motion);  // shared
  const kmeans_detail::Anchors anchors = kmeans_detail::first_anchors(seqs[0], motions[0], tracking);      // likewise
  std::vector<std::vector<Tensor<float>>> sol(static_cast<std::size_t>(restarts));
  KmeansChoice c;
  c.deformation.assign(std::size_t(restarts), 0.0);
  for (int r = 0; r < restarts; ++r) c.seeds.push_back(kmeans_restart_seed(seed, r));
  if (progress) progress->add(restarts);
  parallel_for(0, restarts, 1, [&](index_t b, index_t e) {
    for (index_t r = b; r < e; ++r) {
      sol[std::size_t(r)] = kmeans_detail::track_clips(seqs, K, c.seeds[std::size_t(r)], motions, anchors, tracking);
      c.deformation[std::size_t(r)] = centre_deformation(sol[std::size_t(r)]);
      if (progress) progress->tick();
    }
  });
  for (int r = 1; r < restarts; ++r)
    if (c.deformation[std::size_t(r)] < c.deformation[std::size_t(c.chosen)]) c.chosen = r;
  std::vector<Tensor<float>> out = std::move(sol[std::size_t(c.chosen)]);
  kmeans_detail::smooth_clips(out, motions, tracking.smooth);
  c.anchors = anchors.frames;
  if (choice) *choice = std::move(c);
  return out;
}

}  // namespace marionette
