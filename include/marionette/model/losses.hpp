// marionette/model/losses.hpp: the stage-1 losses of Neural Marionette (spec 3.2 and 6.1).
//
//   L = w_recon L_recon + w_sparse L_sparse + w_sep L_sep + w_vol L_vol
//     + w_local L_local + w_time L_time + w_complex L_complex + w_traj L_traj
// with the code's definitions (spec 3.2, 9.6-9.7): squared distances, |.| in the time loss, the
// squared Hadamard complex loss, the trajectory loss at 2 C(.) with separate temporal means, and no
// intensity weighting (graph_loss_ver = 1). Keypoints are not detached: the graph losses move them.
#pragma once
#include <limits>
#include <string>
#include <vector>

#include "../ops/elementwise.hpp"
#include "../ops/gaussian.hpp"
#include "../ops/loss.hpp"
#include "../ops/reduce.hpp"
#include "../ops/shape.hpp"
#include "../ops/unary.hpp"

namespace marionette::model {

struct LossWeights {
  double recon = 100, sparse = 5, sep = 0.1, vol = 10, local = 0.001, time = 1, complex = 0.01, traj = 1;
  // Not in the paper (0 there): the reverse direction of L_vol, each keypoint to its nearest occupied
  // voxel (keypoint_volume_loss). See DetectorConfig::fast() and docs/DESIGN.md.
  double vol_reverse = 0;
  // Not a term of the unsupervised model: the GT-supervised variant of the paper's Table 2 ("supervised" row),
  // joint_supervision_loss with this weight. 0 unless Stage1Options::supervise_gt moves w_vol here.
  double joint = 0;
  // Not in the paper (0 there and by default): intensity_floor_loss with this weight, which keeps every keypoint's
  // normalized intensity over the read-out's threshold (session 33; docs/QUALITY.md). Meant for training on k-means
  // targets, where every keypoint has a part of the body to follow and none should fade out.
  double floor = 0;
};

// Per-dataset presets of spec 6.1 (K, sigma_g and the weights that differ).
struct Preset {
  std::string name;
  int keypoints;
  double sigma_g;
  LossWeights w;
};
inline std::vector<Preset> presets() {
  auto p = [](std::string n, int K, double s, double vol, double local, double time, double traj) {
    LossWeights w;
    w.vol = vol;
    w.local = local;
    w.time = time;
    w.traj = traj;
    return Preset{std::move(n), K, s, w};
  };
  return {p("dfaust", 24, 1.5, 10, 0.001, 1, 1), p("aist", 24, 1.5, 10, 0.001, 1, 1),
          p("animals", 24, 2.0, 10, 0.001, 1, 1e-6), p("panda", 12, 1.5, 10, 1.0, 1, 0.001),
          p("hanco", 28, 1.0, 0.1, 1.0, 1, 1e-6)};
}
inline Preset preset(const std::string& name) {
  std::string known;
  for (const auto& p : presets()) {
    if (p.name == name) return p;
    known += (known.empty() ? "" : ", ") + p.name;
  }
  fail("unknown preset '", name, "' (known: ", known, ")");
}

// L_vol (spec 6.1): for every occupied voxel p of frame n, min_k |p - mu_{n,k}|^2, averaged over the
// frame's voxels, then over frames. mu: (N, K, 3); points[n]: (M_n, 3) occupied voxel centres in the
// linspace frame. Frames without points contribute 0 and are not counted. The gradient goes to the
// nearest keypoint of each voxel. One fused op: the dense form would keep an (N, K, 3, G^3) temporary.
template <class T>
Var<T> volume_loss(const Var<T>& mu, const std::vector<Tensor<T>>& points) {
  MARIONETTE_CHECK(mu.rank() == 3 && mu.dim(2) == 3 && index_t(points.size()) == mu.dim(0), "volume_loss: mu ",
                   mu.shape(), " needs shape (N, K, 3) with N = ", points.size(), " point sets");
  const index_t N = mu.dim(0), K = mu.dim(1);
  const T* m = mu.value().data();
  std::vector<std::vector<int>> nearest(static_cast<std::size_t>(N));
  double total = 0;
  index_t frames = 0;
  for (index_t n = 0; n < N; ++n) {
    const Tensor<T>& P = points[std::size_t(n)];
    if (!P.defined() || P.numel() == 0) continue;
    MARIONETTE_CHECK(P.rank() == 2 && P.dim(1) == 3, "volume_loss: point set ", n, " has shape ", P.shape(),
                     ", expected (M, 3)");
    const index_t M = P.dim(0);
    ++frames;
    nearest[std::size_t(n)].resize(std::size_t(M));
    double s = 0;
    for (index_t i = 0; i < M; ++i) {
      T best = std::numeric_limits<T>::max();
      int bk = 0;
      for (index_t k = 0; k < K; ++k) {
        const T* q = m + (n * K + k) * 3;
        T dx = P[i * 3] - q[0], dy = P[i * 3 + 1] - q[1], dz = P[i * 3 + 2] - q[2];
        T d = dx * dx + dy * dy + dz * dz;
        if (d < best) {
          best = d;
          bk = int(k);
        }
      }
      nearest[std::size_t(n)][std::size_t(i)] = bk;
      s += double(best);
    }
    total += s / double(M);
  }
  const double denom = frames ? double(frames) : 1.0;
  return make_result<T>(Tensor<T>::scalar(T(total / denom)), "volume_loss", {mu},
                        [mu, points, nearest, N, K, denom](const Tensor<T>& dout) {
                          Tensor<T>& g = mu.grad_buffer();
                          const T* m = mu.value().data();
                          for (index_t n = 0; n < N; ++n) {
                            const auto& nn_ = nearest[std::size_t(n)];
                            if (nn_.empty()) continue;
                            const Tensor<T>& P = points[std::size_t(n)];
                            const T c = T(2.0 / (double(nn_.size()) * denom)) * dout[0];
                            for (std::size_t i = 0; i < nn_.size(); ++i) {
                              const index_t k = nn_[i];
                              for (int d = 0; d < 3; ++d)
                                g[(n * K + k) * 3 + d] += c * (m[(n * K + k) * 3 + d] - P[index_t(i) * 3 + d]);
                            }
                          }
                        });
}

// The reverse of L_vol (not in the paper): for every keypoint, min over the frame's occupied voxels of
// |p - mu_{n,k}|^2, averaged over keypoints and frames. L_vol only moves a keypoint that is the nearest
// one to some voxel; a keypoint stranded in empty space (all keypoints start near the grid centre,
// which the corner-anchored normalization of spec 1.4 often leaves outside the body) gets no gradient
// from it and stays dead. This term pulls every keypoint onto the body, where L_vol takes over.
template <class T>
Var<T> keypoint_volume_loss(const Var<T>& mu, const std::vector<Tensor<T>>& points) {
  MARIONETTE_CHECK(mu.rank() == 3 && mu.dim(2) == 3 && index_t(points.size()) == mu.dim(0), "keypoint_volume_loss: mu ",
                   mu.shape(), " needs shape (N, K, 3) with N = ", points.size(), " point sets");
  const index_t N = mu.dim(0), K = mu.dim(1);
  const T* m = mu.value().data();
  std::vector<index_t> nearest(static_cast<std::size_t>(N * K), -1);
  double total = 0;
  index_t frames = 0;
  for (index_t n = 0; n < N; ++n) {
    const Tensor<T>& P = points[std::size_t(n)];
    if (!P.defined() || P.numel() == 0) continue;
    ++frames;
    const index_t M = P.dim(0);
    for (index_t k = 0; k < K; ++k) {
      const T* q = m + (n * K + k) * 3;
      T best = std::numeric_limits<T>::max();
      index_t bi = 0;
      for (index_t i = 0; i < M; ++i) {
        T dx = P[i * 3] - q[0], dy = P[i * 3 + 1] - q[1], dz = P[i * 3 + 2] - q[2];
        T d = dx * dx + dy * dy + dz * dz;
        if (d < best) {
          best = d;
          bi = i;
        }
      }
      nearest[std::size_t(n * K + k)] = bi;
      total += double(best) / double(K);
    }
  }
  const double denom = frames ? double(frames) : 1.0;
  return make_result<T>(Tensor<T>::scalar(T(total / denom)), "keypoint_volume_loss", {mu},
                        [mu, points, nearest, N, K, denom](const Tensor<T>& dout) {
                          Tensor<T>& g = mu.grad_buffer();
                          const T* m = mu.value().data();
                          const T c = T(2.0 / (double(K) * denom)) * dout[0];
                          for (index_t n = 0; n < N; ++n)
                            for (index_t k = 0; k < K; ++k) {
                              const index_t i = nearest[std::size_t(n * K + k)];
                              if (i < 0) continue;
                              const T* P = points[std::size_t(n)].data() + i * 3;
                              for (int d = 0; d < 3; ++d) g[(n * K + k) * 3 + d] += c * (m[(n * K + k) * 3 + d] - P[d]);
                            }
                        });
}

// The GT-supervised variant's term (paper Table 2, "supervised" row: L_vol replaced by an MSE to the
// ground-truth joints): the squared distance |mu_{b,t,j} - g_{b,t,j}|^2 averaged over (b, t, j), for mu
// (B, T, K, 3) and joints (B, T, J, 3) in the same frame (the linspace frame of the voxel grid after the
// clip's normalization; pipeline::prepare_clip maps the joints there). Keypoint k is tied to joint k.
// With K > J only the first J keypoints are supervised (the rest get no gradient from this term); K < J
// is refused, since some joints would have no keypoint. Composed of differentiable ops.
template <class T>
Var<T> joint_supervision_loss(const Var<T>& mu, const Tensor<T>& joints) {
  MARIONETTE_CHECK(mu.rank() == 4 && mu.dim(3) == 3, "joint_supervision_loss: mu ", mu.shape(),
                   " needs shape (B, T, K, 3)");
  MARIONETTE_CHECK(joints.defined() && joints.rank() == 4 && joints.dim(3) == 3 && joints.dim(0) == mu.dim(0) &&
                       joints.dim(1) == mu.dim(1),
                   "joint_supervision_loss: ground-truth joints ",
                   joints.defined() ? joints.shape().to_string() : std::string("(undefined)"),
                   " need shape (B, T, J, 3) with B, T of the keypoints ", mu.shape());
  const index_t K = mu.dim(2), J = joints.dim(2);
  MARIONETTE_CHECK(J >= 1, "joint_supervision_loss: no ground-truth joints");
  MARIONETTE_CHECK(K >= J, "joint_supervision_loss: ", K, " keypoints but ", J,
                   " ground-truth joints; GT supervision ties keypoint k to joint k and needs K >= J "
                   "(use at least ", J, " keypoints)");
  Var<T> m = K == J ? mu : slice(mu, 2, 0, J);
  return mean(sum(square(m - Var<T>(joints)), {3}));
}

// Pairwise squared distances l[b,t,k,k'] = |mu_k - mu_k'|^2 for mu (B, T, K, 3).
template <class T>
Var<T> pairwise_sq_dist(const Var<T>& mu) {
  const index_t B = mu.dim(0), T_ = mu.dim(1), K = mu.dim(2);
  Var<T> a = reshape(mu, {B, T_, K, 1, 3}), b = reshape(mu, {B, T_, 1, K, 3});
  return sum(square(a - b), {4});
}

// Cosine similarity of every pair of keypoint vectors, v (B, T', K, 3) -> (B, T', K, K), as PyTorch
// 1.13: x.y / sqrt(max(|x|^2 |y|^2, eps^2)), eps = 1e-6.
template <class T>
Var<T> pairwise_cosine(const Var<T>& v) {
  const index_t B = v.dim(0), T_ = v.dim(1), K = v.dim(2);
  Var<T> a = reshape(v, {B, T_, K, 1, 3}), b = reshape(v, {B, T_, 1, K, 3});
  Var<T> dot = sum(a * b, {4});
  Var<T> n2 = sum(square(v), {3});  // (B, T', K)
  Var<T> prod = reshape(n2, {B, T_, K, 1}) * reshape(n2, {B, T_, 1, K});
  const T eps2 = T(1e-12);
  return dot / sqrt(clamp(prod, eps2, std::numeric_limits<T>::max()));
}

// Not in the paper: cross-window consistency. A frame seen in two overlapping windows of one sequence is
// normalized differently in each (spec 1.4 fits each window's box), and nothing in spec 3 ties keypoint k
// of one window to keypoint k of another, so the detector may place it differently (docs/QUALITY.md
// measures the jumps where exported windows meet). mu (N, T, K, 3) in each clip's linspace frame; row r
// of the pairs says that clip-frame rows_a[r] and rows_b[r] (indices into N*T) show the same input frame,
// and that p -> scale[r] * p + shift[r] (per axis) maps clip b's linspace frame to clip a's.
//   L_cons = mean over (r, k) of |mu[rows_a[r], k] - (scale[r] * mu[rows_b[r], k] + shift[r])|^2
// Gradients reach both windows. With no pairs it is 0.
template <class T>
Var<T> window_consistency_loss(const Var<T>& mu, const std::vector<index_t>& rows_a, const std::vector<index_t>& rows_b,
                               const Tensor<T>& scale, const Tensor<T>& shift) {
  MARIONETTE_CHECK(mu.rank() == 4 && mu.dim(3) == 3, "window_consistency_loss: mu must be (N, T, K, 3), got ", mu.shape());
  const index_t R = index_t(rows_a.size()), K = mu.dim(2);
  MARIONETTE_CHECK(rows_b.size() == rows_a.size() && scale.shape() == Shape({R, 1, 3}) && shift.shape() == Shape({R, 1, 3}),
                   "window_consistency_loss: ", R, " pairs need (", R, ", 1, 3) scale and shift, got ", scale.shape(),
                   " and ", shift.shape());
  if (R == 0) return Var<T>(Tensor<T>::scalar(0));
  Var<T> rows = reshape(mu, {mu.dim(0) * mu.dim(1), K, 3});
  Var<T> a = index_select(rows, 0, rows_a), b = index_select(rows, 0, rows_b);
  Var<T> d = a - (b * Var<T>(scale) + Var<T>(shift));
  return mean(sum(square(d), {2}));
}

// The intensity floor (not in the paper): mean over (b, t, k) of max(0, kFloor - alpha_{b,t,k})^2, with alpha the
// read-out's normalized intensity (spec 2.3; normalized_intensity in ops/gaussian.hpp, as the detector's alpha)
// computed here from raw_alpha (B, T, K).
// kFloor 0.3 sits above the 0.2 under which the metrics and the skeleton export drop a keypoint (spec 7), so the
// term acts only on keypoints close to being dropped and is 0 while every keypoint is brighter. Differentiable ops.
inline constexpr double kIntensityFloor = 0.3;
template <class T>
Var<T> intensity_floor_loss(const Var<T>& raw_alpha) {
  MARIONETTE_CHECK(raw_alpha.rank() == 3, "intensity_floor_loss: raw_alpha ", raw_alpha.shape(), " must be (B, T, K)");
  Var<T> alpha = normalized_intensity(raw_alpha);
  return mean(square(relu(affine(alpha, T(-1), T(kIntensityFloor)))));
}

template <class T>
struct Stage1Losses {
  Var<T> total, recon, sparse, sep, vol, local, time, complex, traj, vol_reverse;
  Var<T> joint;  // joint_supervision_loss (0 unless w.joint > 0)
  Var<T> floor;  // intensity_floor_loss (0 unless w.floor > 0)
};

// All stage-1 terms. mu (B, T, K, 3), raw_alpha (B, T, K), recon/target (B, T, 1, G, G, G) (recon may be
// undefined, then L_recon is 0), A (K, K) combined and A_n (N, K, K) decomposed affinities, points the
// occupied voxel centres per frame (B*T sets, linspace frame), gt_joints (B, T, J, 3) in the linspace frame
// (needed only when w.joint > 0: the GT-supervised variant).
template <class T>
Stage1Losses<T> stage1_losses(const Var<T>& mu, const Var<T>& raw_alpha, const Var<T>& recon, const Var<T>& target,
                              const Var<T>& A, const Var<T>& An, const std::vector<Tensor<T>>& points,
                              const LossWeights& w, const Tensor<T>& gt_joints = Tensor<T>()) {
  const index_t B = mu.dim(0), T_ = mu.dim(1), K = mu.dim(2);
  MARIONETTE_CHECK(T_ >= 3, "stage1_losses: the trajectory loss needs at least 3 frames per clip, got ", T_);
  Stage1Losses<T> L;
  L.recon = recon.defined() ? bce(recon, target) : Var<T>(Tensor<T>::scalar(0));
  L.sparse = mean(raw_alpha);

  // L_sep (spec 6.1): s = mu - mean_t mu; D = mean_t |s_k - s_k'|^2; exp(-D / (2 0.02^2)) off-diagonal.
  Var<T> s = mu - mean(mu, {1}, true);
  Var<T> D = mean(pairwise_sq_dist(s), {1});  // (B, K, K)
  Tensor<T> offdiag = Tensor<T>::ones({K, K});
  for (index_t k = 0; k < K; ++k) offdiag[k * K + k] = 0;
  const T inv_2s2 = T(1.0 / (2 * 0.02 * 0.02));
  L.sep = scale(sum(exp(scale(D, -inv_2s2)) * Var<T>(offdiag)), T(1.0 / double(B * K * (K - 1))));

  L.vol = volume_loss(reshape(mu, {B * T_, K, 3}), points);  // computed (and reported) even at weight 0
  L.vol_reverse = w.vol_reverse > 0 ? keypoint_volume_loss(reshape(mu, {B * T_, K, 3}), points)
                                    : Var<T>(Tensor<T>::scalar(0));

  // Graph losses (spec 3.2), A broadcast over (B, T).
  Var<T> l = pairwise_sq_dist(mu);  // (B, T, K, K)
  L.local = mean(A * l);
  L.time = mean(A * abs(l - mean(l, {1}, true)));
  const index_t N = An.dim(0);
  Var<T> cplx(Tensor<T>::scalar(0));
  for (index_t n = 0; n < N; ++n)
    for (index_t m = 0; m < N; ++m)
      if (n != m) {
        Var<T> an = reshape(slice(An, 0, n, n + 1), {K, K}), am = reshape(slice(An, 0, m, m + 1), {K, K});
        cplx = cplx + mean(square(an * am));
      }
  L.complex = cplx;
  Var<T> v = slice(mu, 1, 1, T_) - slice(mu, 1, 0, T_ - 1);   // (B, T-1, K, 3)
  Var<T> u = slice(v, 1, 1, T_ - 1) - slice(v, 1, 0, T_ - 2);  // (B, T-2, K, 3)
  Var<T> cv = mean(affine(pairwise_cosine(v), T(-0.5), T(0.5)), {0, 1});  // mean_{b,t} (1 - cos)/2, (K, K)
  Var<T> cu = mean(affine(pairwise_cosine(u), T(-0.5), T(0.5)), {0, 1});
  L.traj = mean(A * (cv + cu));
  MARIONETTE_CHECK(w.joint == 0 || gt_joints.defined(),
                   "stage1_losses: the joint-supervision weight is ", w.joint, " but no ground-truth joints were given");
  L.joint = w.joint > 0 ? joint_supervision_loss(mu, gt_joints) : Var<T>(Tensor<T>::scalar(0));
  L.floor = w.floor > 0 ? intensity_floor_loss(raw_alpha) : Var<T>(Tensor<T>::scalar(0));

  L.total = scale(L.recon, T(w.recon)) + scale(L.sparse, T(w.sparse)) + scale(L.sep, T(w.sep)) +
            scale(L.vol, T(w.vol)) + scale(L.local, T(w.local)) + scale(L.time, T(w.time)) +
            scale(L.complex, T(w.complex)) + scale(L.traj, T(w.traj)) + scale(L.vol_reverse, T(w.vol_reverse)) +
            scale(L.joint, T(w.joint)) + scale(L.floor, T(w.floor));
  return L;
}

}  // namespace marionette::model
