// marionette/eval/metrics.hpp: the evaluation metrics of spec §7 (the code's utils/eval_utils.py, and the
// paper's M-CD, which the code does not have).
//
//   ScScoreAccumulator sc(J, K);                      // SC-score (Eq. 21), any number of clips
//   sc.add(gt_joints /*(..., J, >=3)*/, keypoints /*(..., K, 4): xyz + alpha*/);
//   ScScore r = sc.result(body_height);               // score, per-joint, assignment j -> k, distances
//   double cd = chamfer_distance(a, b);               // squared L2, mean-min both ways, summed (x1e4: caller)
//   VoxelChamfer vc = voxel_chamfer(gt, recon);       // Table 2: thresholded volumes, all occupied voxels
//   MotionChamfer mc = motion_chamfer(gt, pred);      // Eq. 22: CD of the +1 and -1 voxel changes
//   TreeAgreement ta = tree_agreement(gt, gt_parents, kp, kept, parents);  // not the paper's: bones vs the GT tree
//
// Conventions and the choices the spec leaves open (each is the documented behaviour, tested):
// * SC-score: keypoints with alpha < 0.2 are excluded (the code moves them to 1e4). For every GT joint and
//   frame the nearest valid keypoint (squared L2, ties to the lower index) gets one vote;
//   p_j(k) = votes / frames, SC = mean_j max_k p_j(k). A frame in which every keypoint is excluded still
//   counts as a frame but gives no vote (the code would vote for an arbitrary keypoint, all being at 1e4).
//   assignment[j] = argmax_k votes (ties to the lower k; -1 if j never got a vote).
//   joint_distance[j] = mean Euclidean distance from joint j to keypoint assignment[j] over the frames in
//   which that keypoint was valid (NaN if none); mean_distance = their mean over the joints where defined;
//   mean_distance_fraction = mean_distance / body_height (NaN unless body_height > 0).
// * Chamfer: CD(A, B) = mean_{a} min_b |a-b|^2 + mean_{b} min_a |a-b|^2, in double, via geometry/knn.hpp.
//   Both sets must be non-empty; the voxel versions below define the empty cases.
// * Voxel coordinates: index i on an n-cell axis -> i / ((n-1)/2) - 1 (= i/31.5 - 1 for n = 64, computed
//   as the code does; we use each axis' own n where the code uses the first axis' for all three:
//   identical for the cubic grids of the model).
//   Occupied = value >= threshold (0.5; the code thresholds the reconstruction so, and the GT is binary).
// * Empty sets (voxel Chamfer per frame and every M-CD term): both sets empty -> the term is 0 (nothing to
//   match, nothing missed); exactly one empty -> the term is skipped (Chamfer is undefined) and counted.
// * voxel_chamfer: the mean over the non-skipped frames (the code: mean over frames of each clip, then over
//   clips; the same number for equal-length clips). Leading dims are frames: (..., D, H, W).
// * motion_chamfer: for t = 1..T-1, V+ = {v_t = 1, v_{t-1} = 0} and V- = {v_t = 0, v_{t-1} = 1}, in the GT
//   and in the prediction; term(t, s) = CD(V^s_gt, V^s_pred). value = sum over s in {+, -} of the mean of
//   term(., s) over its non-skipped frames (a sign with no evaluated frame adds 0). With nothing skipped this
//   is the paper's (1/(T-1)) sum_t [CD+ + CD-]. Report `skipped` next to `value`: a prediction that does
//   not move at all skips every term of a moving GT.
#pragma once
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "../core/error.hpp"
#include "../core/parallel.hpp"
#include "../core/tensor.hpp"
#include "../geometry/knn.hpp"

namespace marionette {

constexpr double kScAlphaThreshold = 0.2;  // spec §7: keypoints with alpha < 0.2 are excluded
constexpr double kVoxelThreshold = 0.5;    // spec §7: reconstructions thresholded at 0.5

// ------------------------------------------------------------------------------------------------------
// SC-score (Eq. 21)

struct ScScore {
  double score = 0;                     // mean_j max_k p_j(k)
  std::vector<double> per_joint;        // max_k p_j(k), (J)
  std::vector<int> assignment;          // j -> argmax_k votes, -1 if no vote
  // How many different keypoints the joints are assigned to. Read SC beside it: keypoints that do not move
  // relative to each other score 1.0 (an untrained detector's clump gives every joint the same nearest keypoint
  // in every frame: robot at grid 64, 2 training steps, SC 1.000 with 1 distinct keypoint; docs/QUALITY.md).
  int distinct_keypoints = 0;
  std::vector<double> probability;      // p_j(k), (J, K) row-major
  std::vector<double> joint_distance;   // mean |joint_j - keypoint_assignment[j]|, NaN if undefined
  double mean_distance = std::numeric_limits<double>::quiet_NaN();
  double mean_distance_fraction = std::numeric_limits<double>::quiet_NaN();
  index_t frames = 0;
};

class ScScoreAccumulator {
 public:
  ScScoreAccumulator(int joints, int keypoints, double alpha_threshold = kScAlphaThreshold)
      : J_(joints), K_(keypoints), thr_(alpha_threshold) {
    MARIONETTE_CHECK(joints >= 1 && keypoints >= 1, "ScScoreAccumulator: need >= 1 joint and keypoint, got J = ",
                     joints, ", K = ", keypoints);
    votes_.assign(std::size_t(J_) * K_, 0);
    dist_sum_.assign(std::size_t(J_) * K_, 0.0);
    valid_frames_.assign(K_, 0);
  }

  // One frame. joints: J rows of `joint_stride` values (xyz first); keypoints: K rows of `kp_stride`
  // values (xyz first); alpha: K intensities (alpha[k * alpha_stride]).
  template <class T>
  void add_frame(const T* joints, index_t joint_stride, const T* kp, index_t kp_stride, const T* alpha,
                 index_t alpha_stride) {
    ++frames_;
    std::vector<char> valid(K_);
    for (int k = 0; k < K_; ++k) {
      valid[k] = double(alpha[k * alpha_stride]) >= thr_;
      if (valid[k]) ++valid_frames_[k];
    }
    for (int j = 0; j < J_; ++j) {
      const T* g = joints + j * joint_stride;
      int best = -1;
      double best_d = 0;
      for (int k = 0; k < K_; ++k) {
        if (!valid[k]) continue;
        const T* p = kp + k * kp_stride;
        double d = 0;
        for (int c = 0; c < 3; ++c) d += (double(g[c]) - double(p[c])) * (double(g[c]) - double(p[c]));
        dist_sum_[std::size_t(j) * K_ + k] += std::sqrt(d);
        if (best < 0 || d < best_d) {
          best = k;
          best_d = d;
        }
      }
      if (best >= 0) ++votes_[std::size_t(j) * K_ + best];
    }
  }

  // Frames along the leading dims. gt: (..., J, >=3); keypoints: (..., K, 4) with alpha in column 3.
  template <class T>
  void add(const Tensor<T>& gt, const Tensor<T>& keypoints) {
    check_pair(gt, keypoints, "add");
    MARIONETTE_CHECK(keypoints.dim(-1) >= 4, "ScScoreAccumulator::add: keypoints ", keypoints.shape(),
                     " have no alpha column (need (..., K, 4)); pass alpha separately");
    const index_t F = frames_of(gt), jc = gt.dim(-1), kc = keypoints.dim(-1);
    for (index_t f = 0; f < F; ++f) {
      const T* kp = keypoints.data() + f * K_ * kc;
      add_frame(gt.data() + f * J_ * jc, jc, kp, kc, kp + 3, kc);
    }
  }
  // The same with alpha given separately: keypoints (..., K, >=3), alpha (..., K).
  template <class T>
  void add(const Tensor<T>& gt, const Tensor<T>& keypoints, const Tensor<T>& alpha) {
    check_pair(gt, keypoints, "add");
    const index_t F = frames_of(gt), jc = gt.dim(-1), kc = keypoints.dim(-1);
    MARIONETTE_CHECK(alpha.defined() && alpha.numel() == F * K_, "ScScoreAccumulator::add: alpha ",
                     alpha.defined() ? alpha.shape().to_string() : std::string("undefined"), " is not (..., K = ", K_,
                     ") for ", F, " frames");
    for (index_t f = 0; f < F; ++f)
      add_frame(gt.data() + f * J_ * jc, jc, keypoints.data() + f * K_ * kc, kc, alpha.data() + f * K_, 1);
  }

  index_t frames() const { return frames_; }

  ScScore result(double body_height = 0) const {
    MARIONETTE_CHECK(frames_ > 0, "ScScoreAccumulator::result: no frames were added");
    ScScore r;
    r.frames = frames_;
    r.per_joint.assign(J_, 0.0);
    r.assignment.assign(J_, -1);
    r.probability.assign(std::size_t(J_) * K_, 0.0);
    r.joint_distance.assign(J_, std::numeric_limits<double>::quiet_NaN());
    double sum = 0, dsum = 0;
    int dcount = 0;
    for (int j = 0; j < J_; ++j) {
      long best = 0;
      for (int k = 0; k < K_; ++k) {
        const long v = votes_[std::size_t(j) * K_ + k];
        r.probability[std::size_t(j) * K_ + k] = double(v) / double(frames_);
        if (v > best) {
          best = v;
          r.assignment[j] = k;
        }
      }
      r.per_joint[j] = double(best) / double(frames_);
      sum += r.per_joint[j];
      const int a = r.assignment[j];
      if (a >= 0 && valid_frames_[a] > 0) {
        r.joint_distance[j] = dist_sum_[std::size_t(j) * K_ + a] / double(valid_frames_[a]);
        dsum += r.joint_distance[j];
        ++dcount;
      }
    }
    r.score = sum / J_;
    std::vector<char> used(std::size_t(K_), 0);
    for (int a : r.assignment)
      if (a >= 0 && !used[std::size_t(a)]) used[std::size_t(a)] = 1, ++r.distinct_keypoints;
    if (dcount > 0) r.mean_distance = dsum / dcount;
    if (body_height > 0 && dcount > 0) r.mean_distance_fraction = r.mean_distance / body_height;
    return r;
  }

 private:
  template <class T>
  void check_pair(const Tensor<T>& gt, const Tensor<T>& kp, const char* fn) const {
    MARIONETTE_CHECK(gt.defined() && gt.rank() >= 2 && gt.dim(-2) == J_ && gt.dim(-1) >= 3,
                     "ScScoreAccumulator::", fn, ": gt joints must be (..., J = ", J_, ", >=3), got ",
                     gt.defined() ? gt.shape().to_string() : std::string("undefined"));
    MARIONETTE_CHECK(kp.defined() && kp.rank() >= 2 && kp.dim(-2) == K_ && kp.dim(-1) >= 3,
                     "ScScoreAccumulator::", fn, ": keypoints must be (..., K = ", K_, ", >=3), got ",
                     kp.defined() ? kp.shape().to_string() : std::string("undefined"));
    MARIONETTE_CHECK(frames_of(gt) == frames_of(kp), "ScScoreAccumulator::", fn, ": gt ", gt.shape(),
                     " and keypoints ", kp.shape(), " have different frame counts");
  }
  template <class T>
  static index_t frames_of(const Tensor<T>& t) {
    return t.numel() / (t.dim(-2) * t.dim(-1));
  }
  int J_, K_;
  double thr_;
  index_t frames_ = 0;
  std::vector<long> votes_;         // (J, K)
  std::vector<double> dist_sum_;    // (J, K): sum over frames where k is valid of |joint_j - kp_k|
  std::vector<index_t> valid_frames_;  // (K)
};

// ------------------------------------------------------------------------------------------------------
// Tree agreement (not the paper's, which scores keypoints only; session 36): how many of an exported
// skeleton's bones follow the ground truth's tree.
// * Each exported keypoint stands for its modal joint: the GT joint nearest it (ties to the lower index) in
//   the most frames (ties to the lower joint), over all frames.
// * The GT tree induced on those joints: each one linked to its nearest proper ancestor among them (a
//   keypoint on the forearm and one on the hand are linked, skipping the wrist if no keypoint stands for it).
// * A bone (joint, parent) agrees when both ends stand for the same GT joint or for two joints linked in the
//   induced tree. So a hand hung from the spine past keypoints on its arm disagrees, and so does a bone
//   between two siblings (the left and the right hip) whose parent no keypoint stands for: strict, on
//   purpose, since an FK chain through a sibling is wrong too.
// * Read it beside SC's distinct keypoints, as SC itself: keypoints in one clump all stand for one joint, and
//   every bone between them agrees.
struct TreeAgreement {
  int bones = 0;                               // exported joints other than the root
  int agreeing = 0;
  std::vector<int> modal_joint;                // per exported joint
  std::vector<std::pair<int, int>> disagreeing;  // (exported joint, its parent)
  double fraction() const { return bones > 0 ? double(agreeing) / bones : 1.0; }
};

// gt: (T, J, >=3); gt_parents: J entries, -1 for roots; keypoints: (T, K, >=3); kept[i] = the keypoint of
// exported joint i; parents[i] = exported parent of joint i (-1: the root).
template <class T>
TreeAgreement tree_agreement(const Tensor<T>& gt, const std::vector<int>& gt_parents, const Tensor<T>& keypoints,
                             const std::vector<int>& kept, const std::vector<int>& parents) {
  MARIONETTE_CHECK(gt.defined() && gt.rank() == 3 && gt.dim(2) >= 3, "tree_agreement: ground truth must be (T, J, >=3)");
  MARIONETTE_CHECK(keypoints.defined() && keypoints.rank() == 3 && keypoints.dim(2) >= 3 &&
                       keypoints.dim(0) == gt.dim(0),
                   "tree_agreement: keypoints must be (T = ", gt.dim(0), ", K, >=3), got ", keypoints.shape());
  const index_t F = gt.dim(0), J = gt.dim(1), K = keypoints.dim(1), gc = gt.dim(2), kc = keypoints.dim(2);
  MARIONETTE_CHECK(index_t(gt_parents.size()) == J, "tree_agreement: ", gt_parents.size(), " ground-truth parents for ",
                   J, " joints");
  for (index_t j = 0; j < J; ++j)
    MARIONETTE_CHECK(gt_parents[j] >= -1 && gt_parents[j] < J && gt_parents[j] != j, "tree_agreement: ground-truth ",
                     "parent ", gt_parents[j], " of joint ", j, " is not another joint or -1");
  MARIONETTE_CHECK(kept.size() == parents.size(), "tree_agreement: ", kept.size(), " kept keypoints but ",
                   parents.size(), " parents");
  const int M = int(kept.size());
  TreeAgreement r;
  r.modal_joint.resize(M);
  for (int i = 0; i < M; ++i) {
    MARIONETTE_CHECK(kept[i] >= 0 && kept[i] < K, "tree_agreement: kept keypoint ", kept[i], " out of range (K = ", K,
                     ")");
    MARIONETTE_CHECK(parents[i] >= -1 && parents[i] < M && parents[i] != i, "tree_agreement: parent ", parents[i],
                     " of exported joint ", i, " out of range");
    std::vector<index_t> votes(J, 0);
    for (index_t f = 0; f < F; ++f) {
      const T* p = keypoints.data() + (f * K + kept[i]) * kc;
      index_t best = 0;
      double bd = std::numeric_limits<double>::infinity();
      for (index_t j = 0; j < J; ++j) {
        const T* g = gt.data() + (f * J + j) * gc;
        double d = 0;
        for (int c = 0; c < 3; ++c) d += (double(g[c]) - double(p[c])) * (double(g[c]) - double(p[c]));
        if (d < bd) {
          bd = d;
          best = j;
        }
      }
      ++votes[best];
    }
    r.modal_joint[i] = int(std::max_element(votes.begin(), votes.end()) - votes.begin());
  }
  std::vector<char> stands(J, 0);
  for (int m : r.modal_joint) stands[m] = 1;
  auto nearest_ancestor = [&](int j) {
    int a = gt_parents[j];
    for (index_t guard = 0; a >= 0 && !stands[a] && guard <= J; ++guard) a = gt_parents[a];
    return a;
  };
  for (int i = 0; i < M; ++i) {
    if (parents[i] < 0) continue;
    ++r.bones;
    const int a = r.modal_joint[i], b = r.modal_joint[parents[i]];
    if (a == b || nearest_ancestor(a) == b || nearest_ancestor(b) == a)
      ++r.agreeing;
    else
      r.disagreeing.push_back({i, parents[i]});
  }
  return r;
}

// ------------------------------------------------------------------------------------------------------
// Chamfer

namespace metrics_detail {

// Columns 0..2 of an (N, >=3) tensor as a fresh (N, 3) double tensor (shares the buffer if already so).
template <class T>
Tensor<double> xyz_double(const Tensor<T>& p, const char* who) {
  MARIONETTE_CHECK(p.defined() && p.rank() == 2 && p.dim(1) >= 3, who, ": points must be (N, >=3), got ",
                   p.defined() ? p.shape().to_string() : std::string("undefined"));
  if constexpr (std::is_same<T, double>::value)
    if (p.dim(1) == 3) return p;
  Tensor<double> out(Shape{p.dim(0), 3});
  for (index_t i = 0; i < p.dim(0); ++i)
    for (int c = 0; c < 3; ++c) out[i * 3 + c] = double(p[i * p.dim(1) + c]);
  return out;
}

// mean over the rows of q of the squared distance to the nearest point of `tree`. Per-point minima are
// computed in parallel and summed serially in index order, so the value does not depend on the threads.
inline double mean_min_sq(const Tensor<double>& q, const KdTree3<double>& tree) {
  const index_t n = q.dim(0);
  std::vector<double> mins(static_cast<std::size_t>(n));
  parallel_for(0, n, 4096, [&](index_t b, index_t e) {
    for (index_t i = b; i < e; ++i) mins[std::size_t(i)] = tree.nearest(q.data() + 3 * i).dist_sq;
  });
  double s = 0;
  for (double m : mins) s += m;
  return s / double(n);
}

}  // namespace metrics_detail

// Squared-L2 Chamfer distance between two non-empty point sets (N, >=3) and (M, >=3). Not scaled (the
// paper's tables report x1e4: the caller multiplies).
template <class T>
double chamfer_distance(const Tensor<T>& a, const Tensor<T>& b) {
  const Tensor<double> pa = metrics_detail::xyz_double(a, "chamfer_distance");
  const Tensor<double> pb = metrics_detail::xyz_double(b, "chamfer_distance");
  MARIONETTE_CHECK(pa.dim(0) > 0 && pb.dim(0) > 0, "chamfer_distance: empty point set (", pa.dim(0), " and ",
                   pb.dim(0), " points)");
  const KdTree3<double> ta(pa), tb(pb);
  return metrics_detail::mean_min_sq(pa, tb) + metrics_detail::mean_min_sq(pb, ta);
}

// One Chamfer term with the empty-set rule: both empty -> {0, false}; exactly one empty -> {NaN, true}.
struct ChamferTerm {
  double value = 0;
  bool skipped = false;
};
template <class T>
ChamferTerm chamfer_term(const Tensor<T>& a, const Tensor<T>& b) {
  const bool ea = a.dim(0) == 0, eb = b.dim(0) == 0;
  if (ea && eb) return {0.0, false};
  if (ea || eb) return {std::numeric_limits<double>::quiet_NaN(), true};
  return {chamfer_distance(a, b), false};
}

// ------------------------------------------------------------------------------------------------------
// Voxel sets

// Coordinates (M, 3) of the cells of a (D, H, W) grid selected by `pick(i)`, i the flat cell index, in
// flat-index order; axis coordinate i / ((n-1)/2) - 1.
template <class Pick>
Tensor<double> voxel_coords_where(index_t D, index_t H, index_t W, const Pick& pick) {
  std::vector<double> xyz;
  // i / ((n-1)/2) - 1, the code's expression: exact at both ends (-1 and 1).
  const double hd = double(D - 1) / 2.0, hh = double(H - 1) / 2.0, hw = double(W - 1) / 2.0;
  for (index_t d = 0; d < D; ++d)
    for (index_t h = 0; h < H; ++h)
      for (index_t w = 0; w < W; ++w)
        if (pick((d * H + h) * W + w)) {
          xyz.push_back(double(d) / hd - 1.0);
          xyz.push_back(double(h) / hh - 1.0);
          xyz.push_back(double(w) / hw - 1.0);
        }
  return Tensor<double>::from(Shape{index_t(xyz.size() / 3), 3}, xyz);
}

namespace metrics_detail {
template <class T>
void check_volumes(const Tensor<T>& a, const Tensor<T>& b, int min_rank, const char* who) {
  MARIONETTE_CHECK(a.defined() && b.defined() && a.rank() >= min_rank && a.shape() == b.shape(), who,
                   ": volumes must have the same shape of rank >= ", min_rank, ", got ",
                   a.defined() ? a.shape().to_string() : std::string("undefined"), " and ",
                   b.defined() ? b.shape().to_string() : std::string("undefined"));
  for (int i = 1; i <= 3; ++i)
    MARIONETTE_CHECK(a.dim(-i) >= 2, who, ": every grid axis needs >= 2 cells, got ", a.shape());
}
}  // namespace metrics_detail

// Occupied cells (value >= threshold) of one (D, H, W) volume as (M, 3) coordinates.
template <class T>
Tensor<double> occupied_voxel_coords(const Tensor<T>& vol, double threshold = kVoxelThreshold) {
  MARIONETTE_CHECK(vol.defined() && vol.rank() == 3 && vol.dim(0) >= 2 && vol.dim(1) >= 2 && vol.dim(2) >= 2,
                   "occupied_voxel_coords: volume must be (D, H, W) with every axis >= 2, got ",
                   vol.defined() ? vol.shape().to_string() : std::string("undefined"));
  const T* v = vol.data();
  return voxel_coords_where(vol.dim(0), vol.dim(1), vol.dim(2),
                            [&](index_t i) { return double(v[i]) >= threshold; });
}

struct VoxelChamfer {
  double mean = 0;                // over the non-skipped frames (0 if none)
  index_t frames = 0;             // all frames
  index_t skipped = 0;            // frames with exactly one empty set
  std::vector<double> per_frame;  // NaN where skipped
};

// Table 2's Chamfer between GT and reconstruction volumes (..., D, H, W); leading dims are frames.
template <class T>
VoxelChamfer voxel_chamfer(const Tensor<T>& gt, const Tensor<T>& recon, double threshold = kVoxelThreshold) {
  metrics_detail::check_volumes(gt, recon, 3, "voxel_chamfer");
  const index_t D = gt.dim(-3), H = gt.dim(-2), W = gt.dim(-1), cells = D * H * W, F = gt.numel() / cells;
  VoxelChamfer r;
  r.frames = F;
  double sum = 0;
  index_t used = 0;
  for (index_t f = 0; f < F; ++f) {
    const T* g = gt.data() + f * cells;
    const T* p = recon.data() + f * cells;
    const ChamferTerm t =
        chamfer_term(voxel_coords_where(D, H, W, [&](index_t i) { return double(g[i]) >= threshold; }),
                     voxel_coords_where(D, H, W, [&](index_t i) { return double(p[i]) >= threshold; }));
    r.per_frame.push_back(t.value);
    if (t.skipped) {
      ++r.skipped;
    } else {
      sum += t.value;
      ++used;
    }
  }
  r.mean = used ? sum / double(used) : 0.0;
  return r;
}

struct MotionChamfer {
  double value = 0;            // sum over signs of the mean non-skipped term (see the file header)
  int terms = 0;               // 2 (T-1)
  int skipped = 0;             // terms with exactly one empty set
  int empty = 0;               // terms with both sets empty (counted as 0)
  std::vector<double> plus;    // term(t, +) for t = 1..T-1, NaN where skipped
  std::vector<double> minus;   // term(t, -)
};

// M-CD (paper Eq. 22) between GT and predicted volumes (T, D, H, W), T >= 2, thresholded at `threshold`.
template <class T>
MotionChamfer motion_chamfer(const Tensor<T>& gt, const Tensor<T>& pred, double threshold = kVoxelThreshold) {
  metrics_detail::check_volumes(gt, pred, 4, "motion_chamfer");
  MARIONETTE_CHECK(gt.rank() == 4 && gt.dim(0) >= 2, "motion_chamfer: volumes must be (T >= 2, D, H, W), got ",
                   gt.shape());
  const index_t F = gt.dim(0), D = gt.dim(1), H = gt.dim(2), W = gt.dim(3), cells = D * H * W;
  MotionChamfer r;
  double sum[2] = {0, 0};
  int used[2] = {0, 0};
  for (index_t t = 1; t < F; ++t) {
    for (int s = 0; s < 2; ++s) {
      // s = 0: V+ (appears: now 1, before 0); s = 1: V- (disappears).
      auto changed = [&](const Tensor<T>& v) {
        const T* now = v.data() + t * cells;
        const T* before = v.data() + (t - 1) * cells;
        return voxel_coords_where(D, H, W, [&](index_t i) {
          const bool a = double(now[i]) >= threshold, b = double(before[i]) >= threshold;
          return s == 0 ? (a && !b) : (!a && b);
        });
      };
      const Tensor<double> vg = changed(gt), vp = changed(pred);
      const ChamferTerm term = chamfer_term(vg, vp);
      (s == 0 ? r.plus : r.minus).push_back(term.value);
      ++r.terms;
      if (term.skipped) {
        ++r.skipped;
        continue;
      }
      if (vg.dim(0) == 0) ++r.empty;
      sum[s] += term.value;
      ++used[s];
    }
  }
  for (int s = 0; s < 2; ++s)
    if (used[s]) r.value += sum[s] / used[s];
  return r;
}

}  // namespace marionette
