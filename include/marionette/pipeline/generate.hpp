// marionette/pipeline/generate.hpp: motion generation with a trained dynamics module (spec 5 "Generate",
// spec 7 "Generation"; the authors' HSVRNNBVH.generate and vis_generation.py).
//
//   pipeline::GenerateOptions o;                 // T_cond = 5, T_gen = 25, M = 3 trajectories, seed 2
//   auto g = pipeline::generate(vrnn, cond);     // cond (T_cond, K, 4) detections, linspace frame
//   // g.gen (M, T_gen, K, 4): M continuations; g.cond_recon (T_cond, K, 4): the conditioning decodings
//
// 1. Bone lengths: the median over the T_cond conditioning frames (spec 7: the offsets come from those).
// 2. Conditioning, t < T_cond: a posterior step with the best of S = 10 samples (the model's
//    generate(); vis_generation.py draws M samples instead and keeps the best, i.e. best of M). Every
//    trajectory shares this state: one row is run and then repeated M times, which is the same thing
//    as the script's collapse of all trajectories onto the best sample.
// 3. Generation: for each future frame, z ~ prior(h) per trajectory, decode, feed [x̂, z] to the GRU.
// All of it under NoGrad. Noise is drawn from Rng(seed): the conditioning samples (S x Z per frame),
// then the prior samples (M x Z per frame), so a seed gives the same motion on every platform.
// With the RotationFkDecoder the bone lengths of every generated frame are the conditioning medians
// exactly (up to float rounding): positions come out of FK with fixed offsets and rotation matrices.
#pragma once
#include <cstdint>

#include "../model/vrnn.hpp"

namespace marionette::pipeline {

struct GenerateOptions {
  int cond_frames = 5;         // T_cond
  int gen_frames = 25;         // T_gen
  int trajectories = 3;        // M
  int posterior_samples = 10;  // S at the conditioning frames
  std::uint64_t seed = 2;      // vis_generation.py's seed
  void validate() const {
    MARIONETTE_CHECK(cond_frames >= 1, "generate: cond_frames ", cond_frames, " must be >= 1");
    MARIONETTE_CHECK(gen_frames >= 0, "generate: gen_frames ", gen_frames, " must be >= 0");
    MARIONETTE_CHECK(trajectories >= 1, "generate: trajectories ", trajectories, " must be >= 1");
    MARIONETTE_CHECK(posterior_samples >= 1, "generate: posterior_samples ", posterior_samples, " must be >= 1");
  }
};

template <class T>
struct Generation {
  Tensor<T> cond;            // (T_cond, K, 4) the detections conditioned on
  Tensor<T> cond_recon;      // (T_cond, K, 4) their best posterior decodings
  Tensor<T> gen;             // (M, T_gen, K, 4) the generated frames
  Tensor<T> gen_global_rot;  // (M, T_gen, K, 3, 3) global joint rotations (RotationFkDecoder only)
  Tensor<T> lengths;         // (K) bone lengths used (root 0)
};

// cond: (T_cond, K, 4) in the linspace frame. Only the first o.cond_frames frames are used.
template <class T, class D>
Generation<T> generate(const model::Vrnn<T, D>& m, const Tensor<T>& cond, const GenerateOptions& o = {}) {
  o.validate();
  const index_t K = m.keypoints(), X = 4 * K, M = o.trajectories;
  MARIONETTE_CHECK(cond.defined() && cond.rank() == 3 && cond.dim(2) == 4 && cond.dim(1) == K,
                   "generate: conditioning keypoints must be (T, ", K, ", 4) for this model (K = ", K, "), got ",
                   cond.defined() ? cond.shape().to_string() : std::string("undefined"));
  MARIONETTE_CHECK(cond.dim(0) >= o.cond_frames, "generate: ", o.cond_frames, " conditioning frames asked for, the clip has ",
                   cond.dim(0));
  const index_t Tc = o.cond_frames, Tg = o.gen_frames;
  NoGrad ng;
  Rng rng(o.seed);
  Generation<T> g;
  g.cond = Tensor<T>({Tc, K, 4});
  std::copy_n(cond.data(), Tc * X, g.cond.data());
  const Tensor<T> len = m.bone_lengths(g.cond.reshape(std::vector<index_t>{1, Tc, K, 4}));  // (1, K)
  g.lengths = len.reshape(std::vector<index_t>{K});
  const Var<T> off1(m.offsets_from_lengths(len));
  g.cond_recon = Tensor<T>({Tc, K, 4});
  Var<T> h = m.initial_state(1);
  for (index_t t = 0; t < Tc; ++t) {
    Tensor<T> xt({1, X});
    std::copy_n(g.cond.data() + t * X, X, xt.data());
    const model::DiagGaussian<T> q = m.posterior_of(h, Var<T>(xt));
    const model::PosteriorPick<T> pick = m.pick_posterior(h, q, xt, off1, o.posterior_samples, rng);
    std::copy_n(pick.dec.x.value().data(), X, g.cond_recon.data() + t * X);
    h = m.advance(h, pick.dec.x, pick.z);
  }
  const std::vector<index_t> rep(std::size_t(M), 0);
  h = index_select(h, 0, rep);
  const Var<T> off = index_select(off1, 0, rep);
  g.gen = Tensor<T>({M, Tg, K, 4});
  if constexpr (D::kHasRotations) g.gen_global_rot = Tensor<T>({M, Tg, K, 3, 3});
  for (index_t t = 0; t < Tg; ++t) {
    const model::DiagGaussian<T> p = m.prior_of(h);
    const Var<T> z = reparameterize(p.mean, p.std, rng);
    const model::Decoded<T> d = m.decode(h, z, off);
    for (index_t r = 0; r < M; ++r) {
      std::copy_n(d.x.value().data() + r * X, X, g.gen.data() + (r * Tg + t) * X);
      if constexpr (D::kHasRotations)
        std::copy_n(d.global_rot.value().data() + r * K * 9, K * 9, g.gen_global_rot.data() + (r * Tg + t) * K * 9);
    }
    h = m.advance(h, d.x, z);
  }
  return g;
}

}  // namespace marionette::pipeline
