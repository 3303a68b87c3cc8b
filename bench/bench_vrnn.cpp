// bench/bench_vrnn.cpp: the dynamics module (spec 5) at its training and interpolation shapes.
//
// vrnn_step: one stage-2 training step of model/vrnn.hpp's Vrnn<float, RotationFkDecoder> (H = 512,
//   Z = 128, best of 10) on B clips of T frames of K keypoints. "fwd" is encode() with the tape recording
//   (prior, posterior, S candidate decodings under NoGrad, the winner's decoding, KL, GRU, per frame);
//   "f+b" is the whole step: encode, backward, Adam. Work (2 FLOP per multiply-add) per frame:
//     prior B (H 128 + 128 2Z), posterior B ((H + 4K) 128 + 128 2Z), GRU B 3H (4K + Z + H),
//     decode (S + 1) B rows of (H + Z) 128 2 + 128 (3 + K) + 128 6K;
//   backward about twice the recorded part (everything but the S candidate rows).
//   bench/pytorch_vrnn.py times the same step in PyTorch (the authors' loop of 10 decodes on the tape,
//   and the same candidates-under-no_grad scheme as ours).
// vrnn_interpolate: spec 7's interpolation (pipeline/interpolate.hpp) over one keyframe segment (frames
//   0..10, keyframes 0 and 10) with M trajectories, under NoGrad; "fwd" is the whole segment.
#include <marionette/marionette.hpp>
#include <marionette/model/vrnn.hpp>
#include <marionette/optim/adam.hpp>
#include <marionette/pipeline/interpolate.hpp>

#include <cmath>
#include <cstdio>

#include "bench_common.hpp"

using namespace marionette;

namespace {
// A binary tree over K joints: parent (k - 1) / 2, root 0.
Skeleton bench_skeleton(int K) {
  Skeleton s;
  s.root = 0;
  for (int k = 0; k < K; ++k) {
    s.parents.push_back(k == 0 ? -1 : (k - 1) / 2);
    s.order.push_back(k);
    s.names.push_back("j" + std::to_string(k));
  }
  return s;
}
// Smooth random motion (B, T, K, 4) in the linspace frame, intensities in [0.2, 1].
Tensor<float> bench_keypoints(index_t B, index_t T, index_t K, std::uint64_t seed) {
  Rng rng(seed);
  Tensor<float> kp({B, T, K, 4});
  for (index_t b = 0; b < B; ++b)
    for (index_t k = 0; k < K; ++k) {
      double base[3], amp[3], ph[3];
      for (int c = 0; c < 3; ++c) {
        base[c] = rng.uniform(-0.5, 0.5);
        amp[c] = rng.uniform(0.05, 0.3);
        ph[c] = rng.uniform(0, 6.28);
      }
      const double a = rng.uniform(0.2, 1.0);
      for (index_t t = 0; t < T; ++t) {
        float* p = kp.data() + ((b * T + t) * K + k) * 4;
        for (int c = 0; c < 3; ++c) p[c] = float(base[c] + amp[c] * std::sin(0.3 * double(t) + ph[c]));
        p[3] = float(a);
      }
    }
  return kp;
}
model::VrnnConfig bench_config(const mbench::json& c) {
  model::VrnnConfig v;
  v.keypoints = c.at("k");
  v.hidden = c.at("hidden");
  v.latent = c.at("latent");
  v.posterior_samples = c.value("samples", 10);
  return v;
}
}  // namespace

MARIONETTE_BENCH_OP(vrnn_step) {
  const model::VrnnConfig v = bench_config(c);
  const index_t B = c.at("batch"), T = c.at("frames"), K = v.keypoints, H = v.hidden, Z = v.latent, S = v.posterior_samples;
  Rng init(1);
  model::Vrnn<float, model::RotationFkDecoder> m(init, v, bench_skeleton(int(K)));
  optim::Adam<float> adam(m.parameters(), optim::AdamOptions{4e-4});
  const Tensor<float> kp = bench_keypoints(B, T, K, 2);
  long long step = 0;
  mbench::Result r;
  r.fwd_ms = mbench::time_ms([&] {
    Rng noise(std::uint64_t(++step));
    model::VrnnEncoding<float> e = m.encode(kp, noise);
  }, 1, 5);
  r.fwdbwd_ms = mbench::time_ms([&] {
    Rng noise(std::uint64_t(++step));
    model::VrnnEncoding<float> e = m.encode(kp, noise);
    m.zero_grad();
    e.loss.backward();
    adam.step();
  }, 1, 5);
  const double mlp = 128;
  const double prior = double(B) * (double(H) * mlp + mlp * 2 * double(Z));
  const double post = double(B) * (double(H + 4 * K) * mlp + mlp * 2 * double(Z));
  const double gru = double(B) * 3 * double(H) * double(4 * K + Z + H);
  const double dec_row = double(H + Z) * mlp * 2 + mlp * double(3 + K) + mlp * 6 * double(K);
  const double taped = prior + post + gru + double(B) * dec_row;
  r.flop_fwd = 2 * double(T) * (taped + double(S * B) * dec_row);
  r.flop_fwdbwd = r.flop_fwd + 2 * 2 * double(T) * taped;
  char note[96];
  std::snprintf(note, sizeof note, "f+b = encode + backward + Adam; %.0f steps/s", 1000.0 / r.fwdbwd_ms);
  r.note = note;
  return r;
}

MARIONETTE_BENCH_OP(vrnn_interpolate) {
  const model::VrnnConfig v = bench_config(c);
  const index_t L = c.at("frames"), K = v.keypoints;
  const int M = c.at("trajectories");
  Rng init(3);
  model::Vrnn<float, model::RotationFkDecoder> m(init, v, bench_skeleton(int(K)));
  const Tensor<float> kp = bench_keypoints(1, L, K, 4).reshape(std::vector<index_t>{L, K, 4});
  pipeline::InterpolateOptions o;
  o.trajectories = M;
  o.keyframes = {0, int(L) - 1};
  mbench::Result r;
  r.fwd_ms = mbench::time_ms([&] { pipeline::Interpolation<float> out = pipeline::interpolate(m, kp, o); }, 1, 3);
  // Per frame, per trajectory: prior + decode + GRU; keyframes add a posterior and a second decode, and
  // the GRU step after a keyframe runs on one row.
  const double H = double(v.hidden), Z = double(v.latent), Kd = double(K), mlp = 128;
  const double prior = H * mlp + mlp * 2 * Z, post = (H + 4 * Kd) * mlp + mlp * 2 * Z;
  const double dec = (H + Z) * mlp * 2 + mlp * (3 + Kd) + mlp * 6 * Kd, gru = 3 * H * (4 * Kd + Z + H);
  const double inner = double(L - 2), keys = 2;
  r.flop_fwd = 2 * double(M) * (inner * (prior + dec + gru) + keys * (prior + post + 2 * dec));
  char note[96];
  std::snprintf(note, sizeof note, "%d trajectories, %lld frames (one segment), no grad", M, static_cast<long long>(L));
  r.note = note;
  return r;
}
