// marionette/data/normalize.hpp: clip preparation: temporal crops (spec 1.3) and the per-clip
// normalization (spec 1.4), with the exact inverse so every output maps back to the input's units.
//
// Spec 1.4: bmin = per-axis minimum over all frames and points of the (cropped) clip, L = the largest
// extent max_a(bmax_a - bmin_a), and
//     p' = 2 * scale * (p - bmin) / (L + 1e-5) - 1 + offset
// The longest axis spans [-1, 1) (for scale 1, offset 0); the other axes start at -1 and are not
// centred; the global motion inside the clip is kept. Ground-truth joints get the same transform.
// Defaults: scale 1, offset 0; the retargeting target uses scale 0.8; offset is (x_trans, 0, z_trans).
// Computed in double; from_normalized(to_normalized(p)) == p up to float rounding of the stored points.
//
// Spec 1.3 with the padding bug fixed: a clip is T frames start, start+s, ..., start+(T-1)s. A clip
// shorter than T*s is padded with its last frame up to T*s frames (the original repeated it only T - L
// times, so its crop could come out short); start is uniform over [0, L' - 1 - s(T-1)] of the padded
// length L'.
// The crop always has exactly T frames.
//
//   Rng rng(seed);
//   std::vector<int> idx = crop_indices(seq.frames.size(), 10, 1, rng);
//   Sequence clip = select_frames(seq, idx, 1);
//   ClipNormalization norm = ClipNormalization::fit(clip);
//   Sequence x = norm.to_normalized(clip);           // -> voxelize(x, 64)
//   Eigen::Vector3d p = norm.from_normalized(q);     // a keypoint back in input units
#pragma once
#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "../core/error.hpp"
#include "../core/rng.hpp"
#include "../core/tensor.hpp"
#include "../io/sequence.hpp"

namespace marionette {

struct ClipNormalization {
  static constexpr double kEps = 1e-5;  // the spec's 1e-5 in L + 1e-5
  Eigen::Vector3d bmin = Eigen::Vector3d::Zero();
  double L = 0;  // max extent over the axes, input units
  double scale = 1;
  Eigen::Vector3d offset = Eigen::Vector3d::Zero();  // (x_trans, 0, z_trans) in the spec

  // bmin and L over every point of every frame.
  static ClipNormalization fit(const Sequence& clip, double scale = 1,
                               const Eigen::Vector3d& offset = Eigen::Vector3d::Zero()) {
    Eigen::Vector3d lo = Eigen::Vector3d::Constant(std::numeric_limits<double>::infinity());
    Eigen::Vector3d hi = -lo;
    std::size_t n = 0;
    for (const Points& f : clip.frames) {
      if (f.rows() == 0) continue;
      lo = lo.cwiseMin(f.colwise().minCoeff().cast<double>().transpose());
      hi = hi.cwiseMax(f.colwise().maxCoeff().cast<double>().transpose());
      n += std::size_t(f.rows());
    }
    MARIONETTE_CHECK(n > 0, "ClipNormalization::fit: ", clip.source.empty() ? "<unnamed sequence>" : clip.source,
                     ": the clip has no points");
    MARIONETTE_CHECK(lo.allFinite() && hi.allFinite(), "ClipNormalization::fit: ", clip.source,
                     ": non-finite coordinates (run validate_sequence first)");
    MARIONETTE_CHECK(scale > 0 && std::isfinite(scale), "ClipNormalization::fit: scale ", scale, " must be positive");
    ClipNormalization c;
    c.bmin = lo;
    c.L = (hi - lo).maxCoeff();
    c.scale = scale;
    c.offset = offset;
    return c;
  }

  // Multiplier from input lengths to normalized lengths: 2 * scale / (L + 1e-5).
  double factor() const { return 2 * scale / (L + kEps); }
  double length_to_normalized(double d) const { return d * factor(); }
  double length_from_normalized(double d) const { return d / factor(); }

  Eigen::Vector3d to_normalized(const Eigen::Vector3d& p) const {
    return (factor() * (p - bmin)).array() - 1.0 + offset.array();
  }
  Eigen::Vector3d from_normalized(const Eigen::Vector3d& q) const {
    return ((q - offset).array() + 1.0).matrix() / factor() + bmin;
  }
  Points to_normalized(const Points& p) const { return map(p, true); }
  Points from_normalized(const Points& p) const { return map(p, false); }
  Sequence to_normalized(const Sequence& s) const { return map(s, true); }
  Sequence from_normalized(const Sequence& s) const { return map(s, false); }
  // Any float tensor whose last axis is 3, e.g. GT joints (T, J, 3) or keypoints (B, T, K, 3).
  Tensor<float> to_normalized(const Tensor<float>& x) const { return map(x, true); }
  Tensor<float> from_normalized(const Tensor<float>& x) const { return map(x, false); }
  GroundTruth to_normalized(const GroundTruth& g) const { return GroundTruth{map(g.joints, true), g.parents, g.names}; }
  GroundTruth from_normalized(const GroundTruth& g) const { return GroundTruth{map(g.joints, false), g.parents, g.names}; }

 private:
  Eigen::Vector3d apply(const Eigen::Vector3d& p, bool forward) const {
    return forward ? to_normalized(p) : from_normalized(p);
  }
  Points map(const Points& p, bool forward) const {
    Points out(p.rows(), 3);
    for (Eigen::Index i = 0; i < p.rows(); ++i)
      out.row(i) = apply(p.row(i).cast<double>().transpose(), forward).cast<float>().transpose();
    return out;
  }
  Sequence map(const Sequence& s, bool forward) const {
    return map_frames(s, [&](const Points& f) { return map(f, forward); });
  }
  Tensor<float> map(const Tensor<float>& x, bool forward) const {
    MARIONETTE_CHECK(x.defined() && x.rank() >= 1 && x.dim(-1) == 3, "ClipNormalization: expected a tensor (..., 3), got ",
                     x.defined() ? x.shape().to_string() : std::string("an undefined tensor"));
    Tensor<float> out(x.shape());
    for (index_t i = 0; i < x.numel(); i += 3) {
      const Eigen::Vector3d q = apply(Eigen::Vector3d(x[i], x[i + 1], x[i + 2]), forward);
      for (int c = 0; c < 3; ++c) out[i + c] = float(q[c]);
    }
    return out;
  }
};

// ---- temporal crops (spec 1.3, padding fixed) ----------------------------------------------------

// The T frame indices of one random crop of a length-L clip taken every `sample_rate` frames. Clips
// shorter than T * sample_rate are padded with the last frame (indices past the end become L - 1).
inline std::vector<int> crop_indices(int L, int T, int sample_rate, Rng& rng) {
  MARIONETTE_CHECK(L >= 1, "crop_indices: the clip has ", L, " frames");
  MARIONETTE_CHECK(T >= 1 && sample_rate >= 1, "crop_indices: T = ", T, " and sample_rate = ", sample_rate,
                   " must be >= 1");
  const long long span = (long long)sample_rate * (T - 1);  // last index - first index
  const long long padded = std::max<long long>(L, (long long)sample_rate * T);
  const long long start = (long long)rng.below(std::uint64_t(padded - span));  // uniform in [0, padded-1-span]
  std::vector<int> idx(static_cast<std::size_t>(T));
  for (int i = 0; i < T; ++i) idx[std::size_t(i)] = int(std::min<long long>(start + (long long)sample_rate * i, L - 1));
  return idx;
}

// The frames at `indices` (repeats allowed); frame_time is multiplied by sample_rate.
inline Sequence select_frames(const Sequence& s, const std::vector<int>& indices, int sample_rate = 1) {
  Sequence out;
  out.frame_time = s.frame_time * sample_rate;
  out.source = s.source;
  out.frames.reserve(indices.size());
  for (int i : indices) {
    MARIONETTE_CHECK(i >= 0 && i < int(s.frames.size()), "select_frames: ", s.source, ": frame ", i, " out of range (",
                     s.frames.size(), " frames)");
    out.frames.push_back(s.frames[std::size_t(i)]);
  }
  return out;
}
inline GroundTruth select_frames(const GroundTruth& g, const std::vector<int>& indices) {
  MARIONETTE_CHECK(g.joints.defined() && g.joints.rank() == 3 && g.joints.dim(2) == 3,
                   "select_frames: ground-truth joints must be (T, J, 3)");
  const index_t T = g.joints.dim(0), J = g.joints.dim(1);
  Tensor<float> out({index_t(indices.size()), J, 3});
  for (std::size_t k = 0; k < indices.size(); ++k) {
    MARIONETTE_CHECK(indices[k] >= 0 && indices[k] < T, "select_frames: frame ", indices[k], " out of range (", T,
                     " ground-truth frames)");
    std::copy(g.joints.data() + indices[k] * J * 3, g.joints.data() + (indices[k] + 1) * J * 3,
              out.data() + index_t(k) * J * 3);
  }
  return GroundTruth{out, g.parents, g.names};
}

// One random crop of T frames (always T), as the training loader draws each epoch.
inline Sequence temporal_crop(const Sequence& s, int T, int sample_rate, Rng& rng, std::vector<int>* indices = nullptr) {
  std::vector<int> idx = crop_indices(int(s.frames.size()), T, sample_rate, rng);
  Sequence out = select_frames(s, idx, sample_rate);
  if (indices) *indices = std::move(idx);
  return out;
}

}  // namespace marionette
