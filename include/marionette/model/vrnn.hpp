// marionette/model/vrnn.hpp: the dynamics module of Neural Marionette (spec 5, paper Sec. 3.3; the
// authors' HSVRNNBVH): a single-level VRNN over keypoint states whose decoder goes through the
// skeleton (6D rotations per joint + forward kinematics), and the paper's plain-VRNN baseline whose
// decoder outputs joint positions directly. One class, the decoder being the policy:
//
//   model::VrnnConfig c;                                   // K = 24, H = 512, Z = 128, best of 10
//   model::Vrnn<float, model::RotationFkDecoder> m(rng, c, skeleton);   // Neural Marionette
//   model::Vrnn<float, model::PositionDecoder>   b(rng, c, skeleton);   // the VRNN baseline
//   auto e = m.encode(keypoints /*(B, T, K, 4)*/, noise_rng);          // e.loss, e.recon, e.kl
//   e.loss.backward();
//
// Shapes: B batch (or trajectories), T frames, K keypoints, H hidden, Z latent, x = (K, 4) flattened
// to 4K = [x, y, z, alpha] per keypoint, in the detector's linspace frame ([-1, 1], spec 2.3).
//
//   prior      p(z_t | h)       extract_prior_dist      Linear(H -> 128) LReLU Linear(128 -> 2Z)
//   posterior  q(z_t | h, x_t)  extract_post_dist       Linear(H + 4K -> 128) LReLU Linear(128 -> 2Z)
//                               (both split into mean and softplus(.) + 1e-4 std)
//   phi_g                       root_intensity_decoder  Linear(H + Z -> 128) LReLU Linear(128 -> 3 + K) tanh
//                               root = first 3 (absolute, in [-1, 1]); alpha_k = (tanh + 1) / 2
//   phi_r (RotationFkDecoder)   joint_matrix_decoder    Linear(H + Z -> 128) LReLU Linear(128 -> 6K) -> 6D -> R
//   phi_p (PositionDecoder)     joint_position_decoder  Linear(H + Z -> 128) LReLU Linear(128 -> 3K) tanh
//   recurrence                  kypt_rnn_cell           GRUCell(4K + Z, H), h_0 = init_kypt_rnn_state (1, H)
//   offsets                     offset_param            (K, 3) randn buffer: frozen, saved in checkpoints
// The decoders take [h_{t-1}, z_t], the state before the update; the GRU then eats [x̂_t, z_t].
//
// FK (RotationFkDecoder): R_root = R̂_root, R_k = R_parent(k) R̂_k in the skeleton's order; mu_root = the
// decoded root, mu_k = mu_parent(k) + R_k d_k (the child's own accumulated rotation, Eq. 2), with
// d_k = o_k / (|o_k| + 1e-10) * length_k and d_root = 0. length_k = the temporal median over the input
// clip (per batch element, torch.median's lower middle for even T) of |mu_k - mu_parent(k)| of the
// detector's keypoints, detached (spec 5, Eq. 20 as coded; the paper says frame 1).
//
// One encode step (spec 5): prior and posterior from h; S = 10 reparameterized posterior samples, each
// decoded; per batch element the sample whose decoded 4K-vector is nearest the detection x_t (squared
// L2) is kept; the GRU input is [that x̂_t, that z_t] (the detections never reach the GRU).
//   loss = mean_{b,t} sum_{k,4} (x̂ - x)^2 + 0.003 mean_{b,t,z} KL(q || p)
// Same values and gradients as the code, computed more cheaply: the S candidates are decoded under
// NoGrad (only the winner's value is needed), and the winner, z = mu_q + std_q eps_best with the same
// eps, is decoded again on the tape. The losers get exactly zero gradient in the code too (they reach
// the loss only through argmin), so this saves S - 1 decoder backward passes and their tape memory.
// In float the winner's re-decode may differ from its candidate value by GEMM rounding (a different
// row count can take a different product kernel); in double the two are identical.
#pragma once
#include <algorithm>
#include <cmath>
#include <limits>
#include <string>
#include <vector>

#include "../nn/gru_cell.hpp"
#include "../nn/linear.hpp"
#include "../ops/distributions.hpp"
#include "../ops/reduce.hpp"
#include "../ops/rotation.hpp"
#include "../ops/shape.hpp"
#include "skeleton.hpp"

namespace marionette::model {

struct VrnnConfig {
  int keypoints = 24;          // K
  index_t hidden = 512;        // H
  index_t latent = 128;        // Z
  index_t mlp = 128;           // width of the hidden layer of every MLP
  int posterior_samples = 10;  // S of the best-of-S posterior sampling
  double kl_weight = 0.003;
  void validate() const {
    MARIONETTE_CHECK(keypoints >= 1 && hidden >= 1 && latent >= 1 && mlp >= 1, "VrnnConfig: sizes must be >= 1 (K ",
                     keypoints, ", H ", hidden, ", Z ", latent, ", mlp ", mlp, ")");
    MARIONETTE_CHECK(posterior_samples >= 1, "VrnnConfig: posterior_samples ", posterior_samples, " must be >= 1");
    MARIONETTE_CHECK(kl_weight >= 0 && std::isfinite(kl_weight), "VrnnConfig: kl_weight ", kl_weight,
                     " must be finite and >= 0");
  }
};

template <class T>
struct DiagGaussian {
  Var<T> mean, std;  // (N, Z) each
};

// Linear -> LeakyReLU(0.01) -> Linear, with children "0" and "2" as torch.nn.Sequential names them.
template <class T>
class Mlp2 : public nn::Module<T> {
 public:
  nn::Linear<T> fc0, fc2;
  Mlp2(Rng& rng, index_t in, index_t mid, index_t out) : nn::Module<T>("Sequential"), fc0(rng, in, mid), fc2(rng, mid, out) {
    this->register_module("0", fc0);
    this->register_module("2", fc2);
  }
  Var<T> operator()(const Var<T>& x) const { return fc2(leaky_relu(fc0(x), T(0.01))); }
};

// What a joint head returns for N rows.
template <class T>
struct JointOutput {
  Var<T> positions;   // (N, K, 3)
  Var<T> local_rot;   // (N, K, 3, 3) R̂ (RotationFkDecoder only; undefined otherwise)
  Var<T> global_rot;  // (N, K, 3, 3) R
};

// Neural Marionette's decoder: 6D local rotations per joint (root included) and FK along the skeleton.
struct RotationFkDecoder {
  static constexpr const char* kName = "rotation_fk";
  static constexpr const char* kHeadName = "joint_matrix_decoder";
  static constexpr bool kHasRotations = true;
  template <class T>
  class Head : public Mlp2<T> {
   public:
    Head(Rng& rng, const VrnnConfig& c) : Mlp2<T>(rng, c.hidden + c.latent, c.mlp, 6 * index_t(c.keypoints)) {}
    // hz (N, H + Z), root (N, 3), offsets (N, K, 3).
    JointOutput<T> joints(const Var<T>& hz, const Var<T>& root, const Var<T>& offsets, const Skeleton& s) const {
      const index_t N = hz.dim(0), K = s.size();
      Var<T> local = rotation_6d_to_matrix(reshape((*this)(hz), {N, K, 6}));  // (N, K, 3, 3)
      FkResult<T> fk = forward_kinematics(local, root, offsets, s.parents, s.order);
      return {fk.positions, local, fk.global_rot};
    }
  };
};

// The paper's VRNN baseline: positions straight from the latent (tanh-bounded); phi_g's alpha is used
// and its root output is not (it keeps phi_g the same module in both models).
struct PositionDecoder {
  static constexpr const char* kName = "position";
  static constexpr const char* kHeadName = "joint_position_decoder";
  static constexpr bool kHasRotations = false;
  template <class T>
  class Head : public Mlp2<T> {
   public:
    Head(Rng& rng, const VrnnConfig& c) : Mlp2<T>(rng, c.hidden + c.latent, c.mlp, 3 * index_t(c.keypoints)) {}
    JointOutput<T> joints(const Var<T>& hz, const Var<T>&, const Var<T>&, const Skeleton& s) const {
      return {reshape(tanh((*this)(hz)), {hz.dim(0), index_t(s.size()), 3}), Var<T>(), Var<T>()};
    }
  };
};

template <class T>
struct Decoded {
  Var<T> x;           // (N, 4K): [x, y, z, alpha] per keypoint
  Var<T> local_rot;   // (N, K, 3, 3) or undefined (PositionDecoder)
  Var<T> global_rot;  // (N, K, 3, 3) or undefined
};

template <class T>
struct PosteriorPick {
  Var<T> z;                     // (N, Z) the kept sample
  Decoded<T> dec;               // its decoding
  std::vector<index_t> choice;  // per row, which of the S samples won
};

// The result of encode(): the training step's forward pass.
template <class T>
struct VrnnEncoding {
  Var<T> loss;           // recon + kl_weight * kl
  Var<T> recon;          // mean_{b,t} sum_{k,4} (x̂ - x)^2
  Var<T> kl;             // mean_{b,t,z} KL(q || p)
  Tensor<T> x_hat;       // (B, T, K, 4) the kept decodings
  Tensor<T> z;           // (B, T, Z) the kept latents
  Tensor<T> local_rot;   // (B, T, K, 3, 3), RotationFkDecoder only
  Tensor<T> global_rot;  // (B, T, K, 3, 3), RotationFkDecoder only
  Tensor<T> lengths;     // (B, K) bone lengths used (root 0)
  Var<T> h;              // (B, H) the state after the last frame
};

// Bone lengths (B, K) of keypoints kp (B, T, K, >=3): per b and k, the lower median over t of
// |mu_k - mu_parent(k)| (torch.median: element (T - 1) / 2 of the sorted values); 0 for the root.
template <class T>
Tensor<T> median_bone_lengths(const Tensor<T>& kp, const Skeleton& s) {
  MARIONETTE_CHECK(kp.defined() && kp.rank() == 4 && kp.dim(3) >= 3 && kp.dim(1) >= 1,
                   "median_bone_lengths: keypoints must be (B, T, K, >=3), got ",
                   kp.defined() ? kp.shape().to_string() : std::string("undefined"));
  const index_t B = kp.dim(0), T_ = kp.dim(1), K = kp.dim(2), C = kp.dim(3);
  MARIONETTE_CHECK(K == s.size(), "median_bone_lengths: keypoints ", kp.shape(), " have K = ", K,
                   " but the skeleton has ", s.size(), " joints");
  Tensor<T> len = Tensor<T>::zeros({B, K});
  std::vector<T> d(static_cast<std::size_t>(T_));
  for (index_t b = 0; b < B; ++b)
    for (index_t k = 0; k < K; ++k) {
      const int p = s.parents[std::size_t(k)];
      if (p < 0) continue;
      for (index_t t = 0; t < T_; ++t) {
        const T* a = kp.data() + ((b * T_ + t) * K + k) * C;
        const T* q = kp.data() + ((b * T_ + t) * K + p) * C;
        const T dx = a[0] - q[0], dy = a[1] - q[1], dz = a[2] - q[2];
        d[std::size_t(t)] = std::sqrt(dx * dx + dy * dy + dz * dz);
      }
      const auto mid = d.begin() + (T_ - 1) / 2;
      std::nth_element(d.begin(), mid, d.end());
      len[b * K + k] = *mid;
    }
  return len;
}

template <class T, class Decoder>
class Vrnn : public nn::Module<T> {
 public:
  using Head = typename Decoder::template Head<T>;
  VrnnConfig cfg;
  // Members in the order the authors' __init__ draws them (posterior, prior, phi_g, phi_r, GRU, h_0, o).
  Mlp2<T> posterior;   // extract_post_dist
  Mlp2<T> prior;       // extract_prior_dist
  Mlp2<T> global;      // root_intensity_decoder (phi_g)
  Head head;           // joint_matrix_decoder (phi_r) or joint_position_decoder
  nn::GRUCell<T> gru;  // kypt_rnn_cell
  Var<T> h0;           // init_kypt_rnn_state (1, H)
  Tensor<T> offset_param;  // (K, 3) random directions, a buffer (never trained)

  Vrnn(Rng& rng, const VrnnConfig& c, const Skeleton& s)
      : nn::Module<T>(std::string("Vrnn.") + Decoder::kName),
        cfg((c.validate(), c)),
        posterior(rng, c.hidden + 4 * index_t(c.keypoints), c.mlp, 2 * c.latent),
        prior(rng, c.hidden, c.mlp, 2 * c.latent),
        global(rng, c.hidden + c.latent, c.mlp, 3 + index_t(c.keypoints)),
        head(rng, c),
        gru(rng, 4 * index_t(c.keypoints) + c.latent, c.hidden) {
    h0 = this->register_parameter("init_kypt_rnn_state", Var<T>::parameter(Tensor<T>::normal({1, c.hidden}, rng)));
    offset_param = this->register_buffer("offset_param", Tensor<T>::normal({index_t(c.keypoints), 3}, rng));
    this->register_module("extract_post_dist", posterior);
    this->register_module("extract_prior_dist", prior);
    this->register_module("root_intensity_decoder", global);
    this->register_module(Decoder::kHeadName, head);
    this->register_module("kypt_rnn_cell", gru);
    set_skeleton(s);
  }

  // The tree FK runs along; its size must be K.
  void set_skeleton(const Skeleton& s) {
    check_skeleton(s, "Vrnn");
    MARIONETTE_CHECK(s.size() == cfg.keypoints, "Vrnn: the skeleton has ", s.size(), " joints but the model has K = ",
                     cfg.keypoints, " keypoints");
    skel_ = s;
  }
  const Skeleton& skeleton() const { return skel_; }
  int keypoints() const { return cfg.keypoints; }

  // ---- the pieces --------------------------------------------------------------------------------
  // Offsets d (B, K, 3) from bone lengths (B, K): d_k = o_k / (|o_k| + 1e-10) * length_k.
  Tensor<T> offsets_from_lengths(const Tensor<T>& len) const {
    const index_t K = cfg.keypoints;
    MARIONETTE_CHECK(len.defined() && len.rank() == 2 && len.dim(1) == K, "Vrnn: bone lengths must be (B, ", K,
                     "), got ", len.defined() ? len.shape().to_string() : std::string("undefined"));
    const index_t B = len.dim(0);
    Tensor<T> d({B, K, 3});
    for (index_t k = 0; k < K; ++k) {
      const T* o = offset_param.data() + 3 * k;
      const T n = std::sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]) + T(1e-10);
      for (index_t b = 0; b < B; ++b)
        for (int r = 0; r < 3; ++r) d[(b * K + k) * 3 + r] = o[r] / n * len[b * K + k];
    }
    return d;
  }
  Tensor<T> bone_lengths(const Tensor<T>& kp) const { return median_bone_lengths(kp, skel_); }

  DiagGaussian<T> prior_of(const Var<T>& h) const { return split(prior(h)); }
  DiagGaussian<T> posterior_of(const Var<T>& h, const Var<T>& x) const {
    return split(posterior(concat<T>({h, x}, 1)));
  }

  // h (N, H), z (N, Z), offsets (N, K, 3) -> the decoded state.
  Decoded<T> decode(const Var<T>& h, const Var<T>& z, const Var<T>& offsets) const {
    const index_t N = h.dim(0), K = cfg.keypoints;
    Var<T> hz = concat<T>({h, z}, 1);
    Var<T> g = tanh(global(hz));                                     // (N, 3 + K)
    Var<T> root = slice(g, 1, 0, 3);
    Var<T> alpha = affine(slice(g, 1, 3, 3 + K), T(0.5), T(0.5));  // (tanh + 1) / 2
    JointOutput<T> j = head.joints(hz, root, offsets, skel_);
    Var<T> x = reshape(concat<T>({j.positions, unsqueeze(alpha, -1)}, 2), {N, 4 * K});
    return {x, j.local_rot, j.global_rot};
  }

  // The recurrence: h' = GRU([x̂, z], h).
  Var<T> advance(const Var<T>& h, const Var<T>& x, const Var<T>& z) const { return gru(concat<T>({x, z}, 1), h); }

  // h_0 repeated over n rows (gradients of every row flow back into h_0).
  Var<T> initial_state(index_t n) const { return index_select(h0, 0, std::vector<index_t>(std::size_t(n), 0)); }

  // Best of S posterior samples per row: target (N, 4K) is what the decodings are compared with.
  PosteriorPick<T> pick_posterior(const Var<T>& h, const DiagGaussian<T>& q, const Tensor<T>& target,
                                  const Var<T>& offsets, int S, Rng& rng) const {
    const index_t N = h.dim(0), Z = cfg.latent, X = 4 * index_t(cfg.keypoints);
    MARIONETTE_CHECK(S >= 1, "Vrnn::pick_posterior: ", S, " samples");
    MARIONETTE_CHECK(target.shape() == Shape({N, X}), "Vrnn::pick_posterior: target ", target.shape(),
                     " for ", N, " rows (expected (", N, ", ", X, "))");
    Tensor<T> eps = Tensor<T>::normal({index_t(S) * N, Z}, rng);  // (S, N, Z) in memory order, as rsample((S,))
    PosteriorPick<T> pick;
    pick.choice.assign(std::size_t(N), 0);
    Decoded<T> all;
    {
      NoGrad ng;
      std::vector<index_t> rep(std::size_t(S * N));
      for (index_t i = 0; i < S * N; ++i) rep[std::size_t(i)] = i % N;
      Var<T> zs = index_select(q.mean, 0, rep) + index_select(q.std, 0, rep) * Var<T>(eps);
      all = decode(index_select(h, 0, rep), zs, index_select(offsets, 0, rep));
      const T* xs = all.x.value().data();
      for (index_t b = 0; b < N; ++b) {
        T best = std::numeric_limits<T>::infinity();
        for (index_t s = 0; s < S; ++s) {
          const T* c = xs + (s * N + b) * X;
          const T* y = target.data() + b * X;
          T d = 0;
          for (index_t j = 0; j < X; ++j) d += (c[j] - y[j]) * (c[j] - y[j]);
          if (d < best) {  // strict: ties keep the first sample, as torch.argmin
            best = d;
            pick.choice[std::size_t(b)] = s;
          }
        }
      }
    }
    Tensor<T> eps_best({N, Z});
    for (index_t b = 0; b < N; ++b)
      std::copy(eps.data() + (pick.choice[std::size_t(b)] * N + b) * Z,
                eps.data() + (pick.choice[std::size_t(b)] * N + b + 1) * Z, eps_best.data() + b * Z);
    pick.z = q.mean + q.std * Var<T>(eps_best);
    if (grad_enabled()) {
      pick.dec = decode(h, pick.z, offsets);  // the winner again, on the tape
    } else {
      std::vector<index_t> rows(static_cast<std::size_t>(N));
      for (index_t b = 0; b < N; ++b) rows[std::size_t(b)] = pick.choice[std::size_t(b)] * N + b;
      pick.dec.x = index_select(all.x, 0, rows);
      if (all.local_rot.defined()) {
        pick.dec.local_rot = index_select(all.local_rot, 0, rows);
        pick.dec.global_rot = index_select(all.global_rot, 0, rows);
      }
    }
    return pick;
  }

  // The stage-2 training forward (spec 5): kp (B, T, K, 4) detections in the linspace frame. Draws the
  // posterior noise from `rng` (S x B x Z normals per frame, in frame order). samples <= 0: cfg's S.
  VrnnEncoding<T> encode(const Tensor<T>& kp, Rng& rng, int samples = 0) const {
    const index_t K = cfg.keypoints, X = 4 * K;
    MARIONETTE_CHECK(kp.defined() && kp.rank() == 4 && kp.dim(2) == K && kp.dim(3) == 4 && kp.dim(1) >= 1 &&
                         kp.dim(0) >= 1,
                     "Vrnn::encode: keypoints must be (B, T, ", K, ", 4), got ",
                     kp.defined() ? kp.shape().to_string() : std::string("undefined"));
    const int S = samples > 0 ? samples : cfg.posterior_samples;
    const index_t B = kp.dim(0), T_ = kp.dim(1), Z = cfg.latent;
    VrnnEncoding<T> e;
    e.lengths = bone_lengths(kp);
    const Var<T> off(offsets_from_lengths(e.lengths));
    e.x_hat = Tensor<T>({B, T_, K, 4});
    e.z = Tensor<T>({B, T_, Z});
    if (Decoder::kHasRotations) {
      e.local_rot = Tensor<T>({B, T_, K, 3, 3});
      e.global_rot = Tensor<T>({B, T_, K, 3, 3});
    }
    Var<T> h = initial_state(B);
    std::vector<Var<T>> recon_t, kl_t;
    for (index_t t = 0; t < T_; ++t) {
      Tensor<T> xt({B, X});
      for (index_t b = 0; b < B; ++b) std::copy_n(kp.data() + (b * T_ + t) * X, X, xt.data() + b * X);
      const Var<T> x(xt);
      DiagGaussian<T> p = prior_of(h), q = posterior_of(h, x);
      PosteriorPick<T> pick = pick_posterior(h, q, xt, off, S, rng);
      recon_t.push_back(sum(square(pick.dec.x - x), {1}));                        // (B)
      kl_t.push_back(mean(kl_diag_gaussian(q.mean, q.std, p.mean, p.std), {1}));  // (B)
      h = advance(h, pick.dec.x, pick.z);
      for (index_t b = 0; b < B; ++b) {
        std::copy_n(pick.dec.x.value().data() + b * X, X, e.x_hat.data() + (b * T_ + t) * X);
        std::copy_n(pick.z.value().data() + b * Z, Z, e.z.data() + (b * T_ + t) * Z);
        if (Decoder::kHasRotations) {
          std::copy_n(pick.dec.local_rot.value().data() + b * K * 9, K * 9, e.local_rot.data() + (b * T_ + t) * K * 9);
          std::copy_n(pick.dec.global_rot.value().data() + b * K * 9, K * 9, e.global_rot.data() + (b * T_ + t) * K * 9);
        }
      }
    }
    e.recon = mean(stack(recon_t, 1));
    e.kl = mean(stack(kl_t, 1));
    e.loss = e.recon + e.kl * T(cfg.kl_weight);
    e.h = h;
    return e;
  }

 private:
  DiagGaussian<T> split(const Var<T>& params) const {
    const index_t Z = cfg.latent;
    return {slice(params, 1, 0, Z), add_scalar(softplus(slice(params, 1, Z, 2 * Z)), T(1e-4))};
  }
  Skeleton skel_;
};

}  // namespace marionette::model
