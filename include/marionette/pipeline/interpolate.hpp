// marionette/pipeline/interpolate.hpp: motion interpolation between keyframes with a trained dynamics
// module (spec 7 "Interpolation", the authors' vis_interpolation.py), and the Lerp and Slerp baselines.
//
//   pipeline::InterpolateOptions o;                       // keyframes every 10 frames, M = 10000
//   auto r = pipeline::interpolate(vrnn, kp, o);          // kp (L, K, 4) detections, linspace frame
//   Tensor<float> lerp  = pipeline::lerp_interpolate(kp, r.keyframes);
//   Tensor<float> slerp = pipeline::slerp_interpolate(kp, r.keyframes, vrnn.skeleton(), vrnn.offset_param);
//
// The model's procedure, frame by frame over M parallel trajectories (all start at h_0):
//   * keyframe t: every trajectory draws one posterior sample and one prior sample from its own state.
//     m  = the trajectory whose posterior decoding is nearest the detection x_t;
//     m2 = the trajectory whose PRIOR decoding is nearest that posterior decoding of m (the prior's
//          prediction that "ends closest" to the keyframe);
//     the output gets m2's in-between frames since the previous keyframe, then the detection x_t itself.
//     Every trajectory then continues from m's state with m's posterior sample as the GRU input
//     (state[m], [x̂_m, z_m]). m and m2 can differ: the kept in-betweens come from m2 but the next
//     segment grows out of m. This is the code's behaviour and it is kept on purpose (spec 7 calls it a
//     quirk); Interpolation::chosen and ::continued report both per keyframe.
//   * other frames: each trajectory samples its prior, decodes, and feeds [x̂, z] to the GRU.
//   * Finally the intensities of every frame are overwritten with frame 0's (a detection).
// Distances are squared L2 over the whole 4K-vector (positions and intensities); ties go to the lowest
// trajectory index (torch.argmin). Bone lengths are the medians over the whole clip, in-betweens
// included, as the script computes them (get_offset(keypoints) on all L frames).
// Noise: Rng(seed), per keyframe the M posterior then the M prior samples, per other frame M prior ones.
// Keyframes: 0, every, 2 every, ... and always the last frame (the script's t % 10 == 0 or t == T - 1),
// or an explicit list, which must start at 0, end at L - 1 and increase strictly.
// Cost: one GRU step of M rows per frame dominates (about 1.1 MMAC per row at H = 512, K = 24): ~11 GMAC
// per frame for M = 10000. After a keyframe every row holds the same state and input, so that GRU step
// runs on one row and is repeated (identical values, 1/M of the work).
//
// Baselines (the paper's Table 3; not in the authors' code, spec 7), both keeping the keyframes exact:
//   Lerp:  joint positions linearly interpolated between consecutive keyframes.
//   Slerp: at each keyframe the skeleton's local rotations are recovered from the detections: the global
//          rotation of joint k is the minimal rotation taking the rest direction u_k (the model's frozen
//          offset direction o_k / |o_k|) to the observed bone direction (mu_k - mu_parent) / |.|, the root's is
//          the identity, and local R̂_k = R_parent^T R_k. Local rotations are slerped (quaternions, shortest
//          arc), bone lengths and the root position are lerped, and FK (R_k = R_parent R̂_k,
//          mu_k = mu_parent + R_k u_k length_k) gives the positions.
//   Both give every frame frame 0's intensities, as the model's output.
#pragma once
#include <Eigen/Geometry>
#include <cstdint>
#include <limits>
#include <vector>

#include "../model/vrnn.hpp"

namespace marionette::pipeline {

struct InterpolateOptions {
  int keyframe_every = 10;     // keyframes 0, every, 2 every, ..., and the last frame
  std::vector<int> keyframes;  // explicit keyframes instead (non-empty overrides keyframe_every)
  int trajectories = 10000;    // M
  std::uint64_t seed = 2;      // vis_interpolation.py's seed
};

// The keyframes of an L-frame clip under `o`, validated (a clear marionette::Error otherwise).
inline std::vector<int> resolve_keyframes(int L, const InterpolateOptions& o) {
  MARIONETTE_CHECK(L >= 2, "interpolate: the clip has ", L, " frame(s); at least 2 are needed (two keyframes)");
  std::vector<int> kf = o.keyframes;
  if (kf.empty()) {
    MARIONETTE_CHECK(o.keyframe_every >= 1, "interpolate: keyframe_every ", o.keyframe_every, " must be >= 1");
    for (int t = 0; t < L; ++t)
      if (t % o.keyframe_every == 0 || t == L - 1) kf.push_back(t);
  }
  for (std::size_t i = 0; i < kf.size(); ++i)
    MARIONETTE_CHECK(kf[i] >= 0 && kf[i] < L, "interpolate: keyframe ", kf[i], " is out of range for a clip of ", L,
                     " frames (0..", L - 1, ")");
  MARIONETTE_CHECK(kf.size() >= 2, "interpolate: ", kf.size(), " keyframe(s); at least 2 are needed");
  for (std::size_t i = 1; i < kf.size(); ++i)
    MARIONETTE_CHECK(kf[i] > kf[i - 1], "interpolate: keyframes must increase strictly, got ", kf[i - 1], " then ", kf[i]);
  MARIONETTE_CHECK(kf.front() == 0 && kf.back() == L - 1, "interpolate: the keyframes must start at frame 0 and end at the ",
                   "last frame ", L - 1, " (got ", kf.front(), " .. ", kf.back(), ")");
  return kf;
}

template <class T>
struct Interpolation {
  Tensor<T> keypoints;             // (L, K, 4): detections at keyframes, the kept trajectory in between
  std::vector<int> keyframes;
  std::vector<index_t> chosen;     // per keyframe: m2, whose prior in-betweens were kept (keyframe 0: 0)
  std::vector<index_t> continued;  // per keyframe: m, whose posterior sample every trajectory continues from
};

namespace interp_detail {
inline void check_clip(const char* who, const Shape& s, index_t K) {
  MARIONETTE_CHECK(s.rank() == 3 && s[2] == 4 && (K < 0 || s[1] == K), who, ": keypoints must be (L, ",
                   K < 0 ? std::string("K") : std::to_string(K), ", 4), got ", s);
}
// Index of the row of a (N, X) that is nearest y (X) in squared L2; ties to the lowest index.
template <class T>
index_t nearest_row(const T* a, index_t N, index_t X, const T* y) {
  index_t best = 0;
  T bd = std::numeric_limits<T>::infinity();
  for (index_t r = 0; r < N; ++r) {
    T d = 0;
    for (index_t j = 0; j < X; ++j) d += (a[r * X + j] - y[j]) * (a[r * X + j] - y[j]);
    if (d < bd) {
      bd = d;
      best = r;
    }
  }
  return best;
}
template <class T>
void intensities_of_frame0(Tensor<T>& out) {
  const index_t L = out.dim(0), K = out.dim(1);
  for (index_t t = 1; t < L; ++t)
    for (index_t k = 0; k < K; ++k) out[(t * K + k) * 4 + 3] = out[k * 4 + 3];
}
}  // namespace interp_detail

template <class T, class D>
Interpolation<T> interpolate(const model::Vrnn<T, D>& m, const Tensor<T>& kp, const InterpolateOptions& o = {}) {
  const index_t K = m.keypoints(), X = 4 * K;
  MARIONETTE_CHECK(kp.defined(), "interpolate: undefined keypoints");
  interp_detail::check_clip("interpolate", kp.shape(), K);
  MARIONETTE_CHECK(o.trajectories >= 1, "interpolate: trajectories ", o.trajectories, " must be >= 1");
  const index_t L = kp.dim(0), M = o.trajectories;
  Interpolation<T> r;
  r.keyframes = resolve_keyframes(int(L), o);
  std::vector<char> is_key(std::size_t(L), 0);
  for (int t : r.keyframes) is_key[std::size_t(t)] = 1;

  NoGrad ng;
  Rng rng(o.seed);
  const std::vector<index_t> all_rows0(std::size_t(M), 0);
  const Var<T> off = index_select(Var<T>(m.offsets_from_lengths(m.bone_lengths(kp.reshape(std::vector<index_t>{1, L, K, 4})))),
                                  0, all_rows0);  // (M, K, 3)
  r.keypoints = Tensor<T>({L, K, 4});
  Var<T> h = m.initial_state(M);
  std::vector<std::pair<index_t, Tensor<T>>> pending;  // (frame, (M, X) prior decodings) since the last keyframe
  for (index_t t = 0; t < L; ++t) {
    const T* xt = kp.data() + t * X;
    if (is_key[std::size_t(t)]) {
      Tensor<T> xm({M, X});
      for (index_t i = 0; i < M; ++i) std::copy_n(xt, X, xm.data() + i * X);
      const model::DiagGaussian<T> q = m.posterior_of(h, Var<T>(xm)), p = m.prior_of(h);
      const Var<T> zq = reparameterize(q.mean, q.std, rng), zp = reparameterize(p.mean, p.std, rng);
      const model::Decoded<T> dq = m.decode(h, zq, off), dp = m.decode(h, zp, off);
      const index_t mi = interp_detail::nearest_row(dq.x.value().data(), M, X, xt);
      const index_t m2 = interp_detail::nearest_row(dp.x.value().data(), M, X, dq.x.value().data() + mi * X);
      r.continued.push_back(mi);
      r.chosen.push_back(m2);
      for (const auto& [f, dec] : pending) std::copy_n(dec.data() + m2 * X, X, r.keypoints.data() + f * X);
      pending.clear();
      std::copy_n(xt, X, r.keypoints.data() + t * X);
      // Everything collapses onto row mi: run its GRU step once, then repeat the new state.
      const std::vector<index_t> one{mi};
      Var<T> h1 = m.advance(index_select(h, 0, one), index_select(dq.x, 0, one), index_select(zq, 0, one));
      h = index_select(h1, 0, all_rows0);
    } else {
      const model::DiagGaussian<T> p = m.prior_of(h);
      const Var<T> z = reparameterize(p.mean, p.std, rng);
      const model::Decoded<T> d = m.decode(h, z, off);
      pending.emplace_back(t, d.x.value());
      h = m.advance(h, d.x, z);
    }
  }
  interp_detail::intensities_of_frame0(r.keypoints);
  return r;
}

// Lerp baseline: positions linearly interpolated between keyframes; intensities of frame 0.
template <class T>
Tensor<T> lerp_interpolate(const Tensor<T>& kp, const std::vector<int>& keyframes) {
  MARIONETTE_CHECK(kp.defined(), "lerp_interpolate: undefined keypoints");
  interp_detail::check_clip("lerp_interpolate", kp.shape(), -1);
  const index_t L = kp.dim(0), K = kp.dim(1), X = 4 * K;
  InterpolateOptions o;
  o.keyframes = keyframes;
  const std::vector<int> kf = resolve_keyframes(int(L), o);
  Tensor<T> out({L, K, 4});
  for (std::size_t s = 0; s + 1 < kf.size(); ++s) {
    const index_t a = kf[s], b = kf[s + 1];
    for (index_t t = a; t <= b; ++t) {
      const T w = T(t - a) / T(b - a);
      for (index_t j = 0; j < X; ++j) out[t * X + j] = (T(1) - w) * kp[a * X + j] + w * kp[b * X + j];
    }
  }
  for (int t : kf) std::copy_n(kp.data() + index_t(t) * X, X, out.data() + index_t(t) * X);  // exact keyframes
  interp_detail::intensities_of_frame0(out);
  return out;
}

// Slerp baseline (see the file comment). rest_dirs (K, 3): the rest direction of every bone (the model's
// offset_param; only directions matter).
template <class T>
Tensor<T> slerp_interpolate(const Tensor<T>& kp, const std::vector<int>& keyframes, const Skeleton& s,
                            const Tensor<T>& rest_dirs) {
  MARIONETTE_CHECK(kp.defined() && rest_dirs.defined(), "slerp_interpolate: undefined input");
  check_skeleton(s, "slerp_interpolate");
  const index_t K = s.size(), X = 4 * K;
  interp_detail::check_clip("slerp_interpolate", kp.shape(), K);
  MARIONETTE_CHECK(rest_dirs.shape() == Shape({K, 3}), "slerp_interpolate: rest directions ", rest_dirs.shape(),
                   " for a skeleton of ", K, " joints (expected (", K, ", 3))");
  const index_t L = kp.dim(0);
  InterpolateOptions o;
  o.keyframes = keyframes;
  const std::vector<int> kf = resolve_keyframes(int(L), o);
  using Vec = Eigen::Vector3d;
  using Quat = Eigen::Quaterniond;
  auto pos = [&](index_t t, index_t k) {
    const T* p = kp.data() + (t * K + k) * 4;
    return Vec(double(p[0]), double(p[1]), double(p[2]));
  };
  std::vector<Vec> u(static_cast<std::size_t>(K));
  for (index_t k = 0; k < K; ++k) {
    Vec d(double(rest_dirs[3 * k]), double(rest_dirs[3 * k + 1]), double(rest_dirs[3 * k + 2]));
    MARIONETTE_CHECK(d.norm() > 0, "slerp_interpolate: rest direction of joint ", k, " is zero");
    u[std::size_t(k)] = d.normalized();
  }
  // Per keyframe: local rotations and bone lengths.
  struct Pose {
    std::vector<Quat> local;
    std::vector<double> len;
  };
  std::vector<Pose> poses;
  for (int t : kf) {
    Pose P;
    P.local.assign(std::size_t(K), Quat::Identity());
    P.len.assign(std::size_t(K), 0.0);
    std::vector<Quat> global(std::size_t(K), Quat::Identity());
    for (int k : s.order) {
      const int p = s.parents[std::size_t(k)];
      if (p < 0) continue;
      const Vec bone = pos(t, k) - pos(t, p);
      P.len[std::size_t(k)] = bone.norm();
      global[std::size_t(k)] = bone.norm() > 1e-12 ? Quat::FromTwoVectors(u[std::size_t(k)], bone) : Quat::Identity();
      P.local[std::size_t(k)] = global[std::size_t(p)].conjugate() * global[std::size_t(k)];
    }
    poses.push_back(std::move(P));
  }
  Tensor<T> out({L, K, 4});
  for (std::size_t sg = 0; sg + 1 < kf.size(); ++sg) {
    const index_t a = kf[sg], b = kf[sg + 1];
    const Pose &Pa = poses[sg], &Pb = poses[sg + 1];
    for (index_t t = a; t <= b; ++t) {
      const double w = double(t - a) / double(b - a);
      std::vector<Quat> global(std::size_t(K), Quat::Identity());
      std::vector<Vec> mu(static_cast<std::size_t>(K));
      mu[std::size_t(s.root)] = (1 - w) * pos(a, s.root) + w * pos(b, s.root);
      for (int k : s.order) {
        const int p = s.parents[std::size_t(k)];
        if (p < 0) continue;
        const Quat local = Pa.local[std::size_t(k)].slerp(w, Pb.local[std::size_t(k)]);  // shortest arc
        global[std::size_t(k)] = global[std::size_t(p)] * local;
        const double len = (1 - w) * Pa.len[std::size_t(k)] + w * Pb.len[std::size_t(k)];
        mu[std::size_t(k)] = mu[std::size_t(p)] + global[std::size_t(k)] * (u[std::size_t(k)] * len);
      }
      for (index_t k = 0; k < K; ++k)
        for (int c = 0; c < 3; ++c) out[(t * K + k) * 4 + c] = T(mu[std::size_t(k)][c]);
    }
  }
  for (int t : kf) std::copy_n(kp.data() + index_t(t) * X, X, out.data() + index_t(t) * X);  // exact keyframes
  interp_detail::intensities_of_frame0(out);
  return out;
}

}  // namespace marionette::pipeline
