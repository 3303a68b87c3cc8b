// marionette/pipeline/dynamics_eval.hpp: scoring and exporting the motions of the dynamics module
// (generation and interpolation, pipeline/stage2.hpp): keypoints decoded back to voxels through the
// frozen stage-1 decoder, M-CD (paper Eq. 22) against the real frames, bone-length drift, diversity, and
// the BVH / PLY / preview files of `marionette generate` and `marionette interpolate` (docs/DYNAMICS.md).
//
//   Tensor<float> real = clip_voxels(seq, clip.frames, G);               // (T, G, G, G) the input frames
//   Tensor<float> vhat = decode_keypoints(det, kp_linspace, real_frame0); // (T, G, G, G) v_hat in [0, 1]
//   MotionChamfer m = keypoint_motion_chamfer(det, real, kp_linspace);   // motion_chamfer(real, vhat)
//   BoneDrift d = bone_length_drift(gen /*(M, T, K, >=3)*/, skeleton, ref_lengths /*(K)*/);
//   double apd = mean_pairwise_distance(gen);                            // diversity of M samples
//
// Decoding (spec 5 "Generate", spec 7): v_hat = f_dec(keypoints) with c_1 and v_1 of the clip's first
// real frame and g_1 the Gaussian maps of the keypoints' frame 0 (model::KeypointDetector::decode). For
// the motions here frame 0 is always a detection (generation: the first conditioning frame; interpolation:
// keyframe 0), so a decoded detection clip is exactly the stage-1 reconstruction. Frames are decoded in
// chunks, each with frame 0 prepended (then dropped) so that every chunk sees the clip's g_1.
// M-CD: eval::motion_chamfer on the real voxels and v_hat, both thresholded at 0.5 (spec 7), in the clip's
// voxel coordinates (index / ((G-1)/2) - 1); eval/metrics.hpp defines the empty-set cases.
// Bone-length drift: per sample m, frame t and bone k (non-root), |l_{m,t,k} - l_ref_k|; reported as the
// mean and the max, raw (input units) and relative to the mean reference bone length (so short bones do
// not blow the ratio up). With the rotation_fk decoder it is float rounding by construction.
// Diversity: the mean over frames and over sample pairs i < j of the mean joint distance |x_i - x_j|
// (the "average pairwise distance" of motion-generation papers), input units; 0 for M = 1.
// Files: write_motion_bvh / write_motion_gltf / write_motion_ply_frames export a keypoint motion over a
// pruned skeleton (dim keypoints dropped as `marionette skeleton` does), rest pose an observed frame.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <string>
#include <vector>

#include "../eval/metrics.hpp"
#include "../io/gltf.hpp"
#include "export.hpp"
#include "stage1.hpp"

namespace marionette::pipeline {

// The real voxels (T, G, G, G) of `frames` of seq, normalized together as one clip (as detect_clip does).
inline Tensor<float> clip_voxels(const Sequence& seq, const std::vector<int>& frames, int G) {
  PreparedClip c = prepare_clip(seq, frames, G);
  return c.vox.reshape(std::vector<index_t>{index_t(frames.size()), G, G, G}).clone();
}

// v_hat (T, G, G, G) of keypoints kp (T, K, 4) in the linspace frame of a clip whose first real frame has
// voxels first_vox (G, G, G), through det's decoder; `chunk` frames per decoder call (memory).
inline Tensor<float> decode_keypoints(const SkeletonModel<float>& det, const Tensor<float>& kp, const Tensor<float>& first_vox,
                                      int chunk = 8) {
  const int G = det.cfg.grid, K = det.cfg.keypoints;
  MARIONETTE_CHECK(kp.defined() && kp.rank() == 3 && kp.dim(1) == K && kp.dim(2) == 4 && kp.dim(0) >= 1,
                   "decode_keypoints: keypoints must be (T, ", K, ", 4) for this stage-1 model, got ",
                   kp.defined() ? kp.shape().to_string() : std::string("undefined"));
  MARIONETTE_CHECK(first_vox.defined() && first_vox.numel() == index_t(G) * G * G, "decode_keypoints: first-frame voxels ",
                   first_vox.defined() ? first_vox.shape().to_string() : std::string("undefined"), " for a grid of ", G);
  MARIONETTE_CHECK(chunk >= 1, "decode_keypoints: chunk ", chunk, " must be >= 1");
  const index_t T = kp.dim(0), X = index_t(K) * 4, G3 = index_t(G) * G * G;
  Tensor<float> out({T, G, G, G});
  NoGrad ng;
  const Var<float> v1(first_vox.reshape(std::vector<index_t>{1, 1, G, G, G}));
  for (index_t a = 0; a < T; a += chunk) {
    const index_t b = std::min<index_t>(T, a + chunk), n = b - a + (a > 0 ? 1 : 0);
    Tensor<float> c({1, n, index_t(K), 4});
    index_t o = 0;
    if (a > 0) std::copy_n(kp.data(), X, c.data()), o = 1;  // frame 0 first: its maps are g_1
    std::copy_n(kp.data() + a * X, (b - a) * X, c.data() + o * X);
    const Tensor<float> vh = det.detector.decode(Var<float>(c), v1).value();  // (1, n, 1, G, G, G)
    std::copy_n(vh.data() + o * G3, (b - a) * G3, out.data() + a * G3);
  }
  return out;
}

// M-CD of keypoints kp (T, K, 4, linspace frame of the clip) against the clip's real voxels (T, G, G, G).
inline MotionChamfer keypoint_motion_chamfer(const SkeletonModel<float>& det, const Tensor<float>& real,
                                             const Tensor<float>& kp, Tensor<float>* decoded = nullptr) {
  const int G = det.cfg.grid;
  MARIONETTE_CHECK(real.defined() && real.rank() == 4 && real.dim(0) == kp.dim(0) && real.dim(1) == G,
                   "keypoint_motion_chamfer: real voxels ", real.defined() ? real.shape().to_string() : std::string("undefined"),
                   " do not match keypoints ", kp.shape(), " on a grid of ", G);
  const index_t G3 = index_t(G) * G * G;
  Tensor<float> first({G, G, G});
  std::copy_n(real.data(), G3, first.data());
  Tensor<float> vhat = decode_keypoints(det, kp, first);
  MotionChamfer m = motion_chamfer(real, vhat);
  if (decoded) *decoded = std::move(vhat);
  return m;
}

// How many cells change occupancy (>= 0.5) from frame t - 1 to t, summed over t, of volumes (T, ...): the
// size of all of M-CD's V+ and V- sets together. 0 for a decoded motion means every M-CD term against a
// moving clip is undefined (a decoder that only copies v_1).
inline index_t voxel_changes(const Tensor<float>& v) {
  MARIONETTE_CHECK(v.defined() && v.rank() >= 2 && v.dim(0) >= 1, "voxel_changes: volumes must be (T, ...), got ",
                   v.defined() ? v.shape().to_string() : std::string("undefined"));
  const index_t T = v.dim(0), n = v.numel() / T;
  index_t c = 0;
  for (index_t t = 1; t < T; ++t)
    for (index_t i = 0; i < n; ++i) c += (v[t * n + i] >= kVoxelThreshold) != (v[(t - 1) * n + i] >= kVoxelThreshold);
  return c;
}

// Occupied cells (>= 0.5) of one (G, G, G) volume of a clip, as points in the input's coordinates
// (the spec 1.5 bin centres mapped back through the clip's normalization).
inline Tensor<float> voxels_to_input_points(const float* vol, int G, const ClipNormalization& norm) {
  std::vector<float> xyz;
  const double w = 2.0 / G + kVoxelBinEps;
  for (int i = 0; i < G; ++i)
    for (int j = 0; j < G; ++j)
      for (int k = 0; k < G; ++k)
        if (vol[(index_t(i) * G + j) * G + k] >= kVoxelThreshold) {
          const Eigen::Vector3d p = norm.from_normalized(
              Eigen::Vector3d(-1.0 + (i + 0.5) * w, -1.0 + (j + 0.5) * w, -1.0 + (k + 0.5) * w));
          for (int d = 0; d < 3; ++d) xyz.push_back(float(p[d]));
        }
  return Tensor<float>::from(Shape{index_t(xyz.size() / 3), 3}, xyz);
}

struct BoneDrift {
  double mean_abs = 0, max_abs = 0;  // input units
  double mean_rel = 0, max_rel = 0;  // / mean reference bone length
  double mean_ref_length = 0;
  index_t bones = 0, frames = 0;
};

// Drift of the bone lengths of motion (M, T, K, >=3) or (T, K, >=3) from ref (K) (root entry ignored).
inline BoneDrift bone_length_drift(const Tensor<float>& motion, const Skeleton& s, const Tensor<float>& ref) {
  check_skeleton(s, "bone_length_drift");
  const index_t K = s.size();
  MARIONETTE_CHECK(motion.defined() && (motion.rank() == 3 || motion.rank() == 4) && motion.dim(-2) == K &&
                       motion.dim(-1) >= 3,
                   "bone_length_drift: motion must be (M, T, ", K, ", >=3) or (T, ", K, ", >=3), got ",
                   motion.defined() ? motion.shape().to_string() : std::string("undefined"));
  MARIONETTE_CHECK(ref.defined() && ref.numel() == K, "bone_length_drift: reference lengths must have ", K, " entries");
  BoneDrift d;
  const index_t C = motion.dim(-1), F = motion.numel() / (K * C);
  for (index_t k = 0; k < K; ++k)
    if (s.parents[std::size_t(k)] >= 0) {
      d.mean_ref_length += ref[k];
      ++d.bones;
    }
  d.frames = F;
  if (d.bones == 0 || F == 0) return d;
  d.mean_ref_length /= double(d.bones);
  double sum = 0;
  for (index_t f = 0; f < F; ++f)
    for (index_t k = 0; k < K; ++k) {
      const int p = s.parents[std::size_t(k)];
      if (p < 0) continue;
      const float* a = motion.data() + (f * K + k) * C;
      const float* q = motion.data() + (f * K + p) * C;
      const double len = std::sqrt(double(a[0] - q[0]) * (a[0] - q[0]) + double(a[1] - q[1]) * (a[1] - q[1]) +
                                   double(a[2] - q[2]) * (a[2] - q[2]));
      const double e = std::abs(len - double(ref[k]));
      sum += e;
      d.max_abs = std::max(d.max_abs, e);
    }
  d.mean_abs = sum / double(F * d.bones);
  if (d.mean_ref_length > 0) {
    d.mean_rel = d.mean_abs / d.mean_ref_length;
    d.max_rel = d.max_abs / d.mean_ref_length;
  }
  return d;
}

// Mean over frames and sample pairs of the mean joint distance, motion (M, T, K, >=3).
inline double mean_pairwise_distance(const Tensor<float>& motion) {
  MARIONETTE_CHECK(motion.defined() && motion.rank() == 4 && motion.dim(-1) >= 3,
                   "mean_pairwise_distance: motion must be (M, T, K, >=3), got ",
                   motion.defined() ? motion.shape().to_string() : std::string("undefined"));
  const index_t M = motion.dim(0), T = motion.dim(1), K = motion.dim(2), C = motion.dim(3);
  if (M < 2 || T == 0 || K == 0) return 0;
  double sum = 0;
  index_t n = 0;
  for (index_t i = 0; i < M; ++i)
    for (index_t j = i + 1; j < M; ++j)
      for (index_t t = 0; t < T; ++t)
        for (index_t k = 0; k < K; ++k) {
          const float* a = motion.data() + ((i * T + t) * K + k) * C;
          const float* b = motion.data() + ((j * T + t) * K + k) * C;
          sum += std::sqrt(double(a[0] - b[0]) * (a[0] - b[0]) + double(a[1] - b[1]) * (a[1] - b[1]) +
                           double(a[2] - b[2]) * (a[2] - b[2]));
          ++n;
        }
  return sum / double(n);
}

// Mean joint distance between a and b (L, K, >=3) over the frames where use[t] is true (NaN if none).
inline double mean_joint_error(const Tensor<float>& a, const Tensor<float>& b, const std::vector<char>& use) {
  MARIONETTE_CHECK(a.defined() && b.defined() && a.rank() == 3 && a.shape() == b.shape() && a.dim(2) >= 3 &&
                       index_t(use.size()) == a.dim(0),
                   "mean_joint_error: keypoints must have the same (L, K, >=3) shape and a frame mask of L entries");
  const index_t L = a.dim(0), K = a.dim(1), C = a.dim(2);
  double sum = 0;
  index_t n = 0;
  for (index_t t = 0; t < L; ++t) {
    if (!use[std::size_t(t)]) continue;
    for (index_t k = 0; k < K; ++k) {
      const float* p = a.data() + (t * K + k) * C;
      const float* q = b.data() + (t * K + k) * C;
      sum += std::sqrt(double(p[0] - q[0]) * (p[0] - q[0]) + double(p[1] - q[1]) * (p[1] - q[1]) +
                       double(p[2] - q[2]) * (p[2] - q[2]));
      ++n;
    }
  }
  return n ? sum / double(n) : std::numeric_limits<double>::quiet_NaN();
}

// Largest bounding-box extent of keypoints (..., K, >=3), over all frames: a body-size scale.
inline double keypoint_extent(const Tensor<float>& kp) {
  const index_t C = kp.dim(-1), n = kp.numel() / C;
  double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
  for (index_t i = 0; i < n; ++i)
    for (int d = 0; d < 3; ++d) {
      lo[d] = std::min(lo[d], double(kp[i * C + d]));
      hi[d] = std::max(hi[d], double(kp[i * C + d]));
    }
  return n ? std::max({hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]}) : 0.0;
}

// ---- files -------------------------------------------------------------------------------------------

// The BVH of motion kp (L, K, 4) over the pruned skeleton, names as in `marionette skeleton`; rest pose
// = frame rest_frame (an observed detection in every caller).
inline void write_motion_bvh(const std::string& path, const Tensor<float>& kp, const PrunedSkeleton& ps, int rest_frame,
                             double frame_time) {
  PrunedSkeleton named = ps;
  if (named.skeleton.names.size() != std::size_t(named.skeleton.size())) {
    named.skeleton.names.clear();
    for (int j = 0; j < named.skeleton.size(); ++j) named.skeleton.names.push_back("joint" + std::to_string(ps.kept[std::size_t(j)]));
  }
  write_bvh(path, keypoints_to_bvh(kp, named, rest_frame, frame_time));
}

// The same motion as a glTF 2.0 skinned proxy (a box per bone) with its animation (io/gltf.hpp): path.gltf
// and its .bin; rest pose = frame rest_frame, joint rotations in BVH's convention.
inline void write_motion_gltf(const std::string& path, const Tensor<float>& kp, const PrunedSkeleton& ps, int rest_frame,
                              double frame_time) {
  std::vector<std::string> names = ps.skeleton.names;
  if (names.size() != std::size_t(ps.skeleton.size())) {
    names.clear();
    for (int j = 0; j < ps.skeleton.size(); ++j) names.push_back("joint" + std::to_string(ps.kept[std::size_t(j)]));
  }
  write_keypoint_motion_gltf(path, kp, ps.skeleton.parents, names, rest_frame, frame_time, ps.kept);
}

// One preview tile: points (N, 3) and the kept joints of frame f of kp (L, K, 4).
struct PreviewTile {
  Tensor<float> points;
  const Tensor<float>* kp = nullptr;
  index_t frame = 0;
};
inline void write_motion_preview(const std::string& path, const std::vector<PreviewTile>& tiles, const PrunedSkeleton& ps,
                                 int columns) {
  const int J = ps.skeleton.size();
  std::vector<Tensor<float>> frames;
  viz::PreviewSkeleton<float> sk;
  sk.parents = ps.skeleton.parents;
  for (const PreviewTile& t : tiles) {
    frames.push_back(t.points);
    Tensor<float> k({J, 3});
    std::vector<double> inten;
    const index_t K = t.kp->dim(1);
    for (int j = 0; j < J; ++j) {
      const Eigen::Vector3d q = keypoint(*t.kp, t.frame, ps.kept[std::size_t(j)]);
      for (int d = 0; d < 3; ++d) k[j * 3 + d] = float(q[d]);
      inten.push_back((*t.kp)[(t.frame * K + ps.kept[std::size_t(j)]) * 4 + 3]);
    }
    sk.keypoints.push_back(k);
    sk.intensity.push_back(inten);
  }
  viz::PreviewOptions po;
  po.columns = std::max(1, columns);
  po.tile_width = po.tile_height = 200;
  viz::write_preview_png(path, frames, &sk, po);
}

// n evenly spaced frame indices of an L-frame clip (all of them if L <= n).
inline std::vector<index_t> spaced_frames(index_t L, int n) {
  std::vector<index_t> f;
  const index_t m = std::min<index_t>(L, n);
  for (index_t i = 0; i < m; ++i) f.push_back(m > 1 ? i * (L - 1) / (m - 1) : 0);
  return f;
}

}  // namespace marionette::pipeline
