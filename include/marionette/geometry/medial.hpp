// marionette/geometry/medial.hpp: each surface point moved onto the medial axis of the body it samples, by the
// shrinking-ball method (Ma, Bai, Zhang, Mok and van Oosterom 2012, "3D medial axis point approximation using
// nearest neighbors and the normal field"). Not the paper's (session 28).
//
//   Points m = medial_points(frame);          // one point per input point, in the same order and coordinates
//   Sequence ms = medial_sequence(seq);       // every frame's (a Progress* third: ticked once a frame)
//
// Why: the `marionette` tool's k-means targets (geometry/kmeans.hpp) cluster the points of each frame, and a
// cluster's centre is where a keypoint is taught to be. On the surface, a thick part (a palm, a torso) holds
// many points and draws many centres, two fingers that touch are one blob, and the boundary between two
// centres' points is a plane that cuts a thin part wherever the other centre is. Moved to the medial axis, a
// limb is a line along its bones, two touching fingers are two lines a finger's width apart, and the centres
// land on the bones, where the joints are: the kept k-means centres scored higher as keypoints on each of the
// eleven clips measured, 0.886 -> 0.931 in their mean (docs/QUALITY.md, session 28).
//
// For a point p with inward unit normal n, the medial ball is the largest ball touching p whose inside holds
// no sample: centre p + r n. From r = r_max, each step takes the sample q nearest the centre (other than p)
// and shrinks r to the ball through p and q that touches the surface at p:
//     |p + r n - q| = r   =>   r = |q - p|^2 / (2 n . (q - p)),
// until no sample is nearer the centre than p and q (r stops changing) or `iters` steps. Samples among p's
// normal_k nearest are not taken for q (the ball would stop at the first one the normal's error tilts it
// into; Ma et al. guard against noise with a separation angle instead). The medial point is p + r n.
// A ball that never shrank from r_max is tried the other way along the normal. If neither shrinks, the part
// may be thicker than r_max (a ball, a torso alone): both ways are tried again from a ball as large as the
// frame's bounding box, and the smaller ball kept; a point whose ball finds no sample on either side even so
// (a flat patch of an open or one-sided scan) stays where it is. The normal is the direction of least
// variance of p's `normal_k` nearest samples (principal component analysis, as Hoppe et al. 1992), turned to
// point to the mean of its `inward_k` nearest ones, which for a closed surface sampled across a part's
// cross-section lies inside it.
//
// Deterministic: the KD-tree (geometry/knn.hpp) breaks ties by index, the points are independent and
// parallel_for only splits them. A frame of normal_k points or fewer is returned as it is.
#pragma once
#include <algorithm>
#include <cmath>
#include <vector>

#include <Eigen/Dense>

#include "marionette/core/error.hpp"
#include "marionette/core/parallel.hpp"
#include "marionette/core/progress.hpp"
#include "marionette/geometry/knn.hpp"
#include "marionette/io/sequence.hpp"

namespace marionette {

struct MedialOptions {
  int normal_k = 16;        // neighbours whose least-variance direction is the normal
  int inward_k = 40;        // neighbours whose mean says which way is in
  double max_radius = 0.25;  // the first ball's radius, as a fraction of the frame's largest extent (> 0, finite)
  int iters = 30;           // shrinking steps at most
  int candidates = 8;       // samples nearest a ball's centre looked at for one beyond p's neighbours
};

namespace medial_detail {
inline void check(const MedialOptions& o) {
  MARIONETTE_CHECK(o.normal_k >= 3 && o.inward_k >= 1 && std::isfinite(o.max_radius) && o.max_radius > 0 && o.iters >= 1 && o.candidates >= 1,
                   "medial_points: needs normal_k >= 3, inward_k >= 1, a finite max_radius > 0, iters >= 1 and candidates >= 1 "
                   "(got ", o.normal_k, ", ", o.inward_k, ", ", o.max_radius, ", ", o.iters, ", ", o.candidates, ")");
}
}  // namespace medial_detail

inline Points medial_points(const Points& P, const MedialOptions& o = {}) {
  medial_detail::check(o);
  const index_t N = index_t(P.rows());
  if (N <= o.normal_k) return P;  // too few for a normal from neighbours beyond p's own
  const Tensor<float> pts = points_tensor(P);
  const KdTree3<float> tree(pts);
  const Eigen::Vector3f extent = P.colwise().maxCoeff() - P.colwise().minCoeff();
  const double r_max = o.max_radius * double(extent.maxCoeff());
  const double r_box = double(extent.norm());  // a ball as large as the frame's bounding box
  Points out(P.rows(), 3);
  parallel_for(0, N, 64, [&](index_t b, index_t e) {
    for (index_t i = b; i < e; ++i) {
      const Eigen::Vector3d p = P.row(i).cast<double>().transpose();
      const std::vector<Neighbor<float>> nb = tree.knn(&pts[i * 3], std::max(o.normal_k, o.inward_k));
      Eigen::Vector3d mu = Eigen::Vector3d::Zero(), in = Eigen::Vector3d::Zero();
      const std::size_t nk = std::min<std::size_t>(std::size_t(o.normal_k), nb.size());
      const std::size_t ik = std::min<std::size_t>(std::size_t(o.inward_k), nb.size());
      for (std::size_t j = 0; j < nk; ++j) mu += P.row(nb[j].index).cast<double>().transpose();
      mu /= double(nk);
      Eigen::Matrix3d C = Eigen::Matrix3d::Zero();
      for (std::size_t j = 0; j < nk; ++j) {
        const Eigen::Vector3d x = P.row(nb[j].index).cast<double>().transpose() - mu;
        C += x * x.transpose();
      }
      for (std::size_t j = 0; j < ik; ++j) in += P.row(nb[j].index).cast<double>().transpose();
      in = in / double(ik) - p;
      Eigen::Vector3d n = Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d>(C).eigenvectors().col(0);  // ascending
      if (n.dot(in) < 0) n = -n;
      // Samples as near p as its normal_k-th neighbour do not bound the ball: the estimated normal is a few
      // degrees off, and a ball tilted by an angle a is cut at radius d / (2 sin a) by a neighbour d away, so
      // the nearest ones would stop it short of the axis (a capsule's points came 77% of the way in the
      // median, 90% with them left out; docs/QUALITY.md, session 28).
      const float near_sq = nb[nk - 1].dist_sq;
      auto shrink = [&](const Eigen::Vector3d& dir, const double r0) {
        double r = r0;
        for (int it = 0; it < o.iters; ++it) {
          const Eigen::Vector3d c = p + r * dir;
          const float q[3] = {float(c[0]), float(c[1]), float(c[2])};
          index_t j = -1;
          for (const Neighbor<float>& cand : tree.knn(q, o.candidates))
            if ((P.row(cand.index) - P.row(i)).squaredNorm() > near_sq) {
              j = cand.index;
              break;
            }
          if (j < 0) break;  // every candidate is one of p's near neighbours: keep the ball
          const Eigen::Vector3d pq = P.row(j).cast<double>().transpose() - p;
          const double den = 2 * dir.dot(pq);
          const double rn = den > 1e-12 ? std::min(pq.squaredNorm() / den, r) : r;
          if (rn == r) break;  // no sample beyond p's neighbours nearer the centre than q: the ball is empty
          r = rn;
        }
        return r;
      };
      // A ball that never shrank found no side opposite p within r_max. Where the surface is closed, the
      // neighbours' mean pointed the wrong way (0.1-0.3% of the built-in bodies' points, most on the hand), and
      // the other way finds it. Where neither does, the part may be thicker than r_max: both ways again from a
      // ball as large as the frame, the smaller kept (6 of the built-in quadruped's 240,000 points get this
      // far, none of the other bodies'). A point whose ball finds no sample on either side even so (a flat
      // patch of an open or one-sided scan) has no medial point to move to, and stays where it is.
      double r = shrink(n, r_max);
      if (r == r_max) {
        n = -n;
        r = shrink(n, r_max);
      }
      if (r == r_max) {
        const double back = shrink(-n, r_box), here = shrink(n, r_box);
        r = std::min(back, here);
        if (back < here) n = -n;
        if (r == r_box) r = 0;  // stays
      }
      out.row(i) = (p + r * n).cast<float>().transpose();
    }
  });
  return out;
}

// progress: if given, its total grows by the frame count and it ticks once a frame (core/progress.hpp).
inline Sequence medial_sequence(const Sequence& seq, const MedialOptions& o = {}, Progress* progress = nullptr) {
  if (progress) progress->add(index_t(seq.frames.size()));
  return map_frames(seq, [&](const Points& P) {
    Points m = medial_points(P, o);
    if (progress) progress->tick();
    return m;
  });
}

}  // namespace marionette
