// tools/diagnostics/winograd_gradcmp.cpp: one stage-1 step's parameter gradients with the Winograd convs on
// and off (cpu::winograd_enabled()), same model, same clip, and the same step in double precision (direct
// kernels, the same weights) as the judge; prints the three losses and every parameter whose gradients
// differ by more than 1e-3 relative (L2) between any two of them. A diagnostic, not built by CMake:
//   g++ -O2 -DNDEBUG -march=native -fopenmp -std=c++17 -Iinclude -I/usr/include/eigen3 \
//       tools/diagnostics/winograd_gradcmp.cpp -o /tmp/gradcmp && /tmp/gradcmp 64 sparse
// Arguments: grid (32 or 64) and encoder (dense or sparse); the fast configuration, the robot's reach clip.
// ZERO=<term> sets one loss weight to 0 (recon, sparse, sep, vol, local, time, complex, traj, vol_reverse).
// THREADS=1: compare two threads ("wino" in the output) with one ("direct"), both on the direct kernels, and the
// double judge on one thread (session 16: the two are equally far from it, docs/QUALITY.md).
// Session 10: grid 32 dense, worst 4.5e-6; grid 64 sparse, every parameter of the context encoder
// (ctx_enc.*) 1e-3..4.5e-3 away. Session 11 (docs/QUALITY.md, "Which convolution kernels"): the double
// judge sides with the direct kernels there (2e-6), yet every Winograd call of the step agrees with the
// direct kernel within 1.4e-6 (centred, per channel), and uniform noise of +-1.5e-6 (relative) on the direct
// kernels' outputs moves the gradients as far (4.5e-3): the step's gradient is that sensitive, whichever
// kernel perturbs it; no single loss term carries it (each set to 0 in turn leaves 3.8e-3..6.3e-3).
#include <marionette/data/synth.hpp>
#include <marionette/marionette.hpp>
#include <marionette/pipeline/stage1.hpp>
#include <cstdio>
#include <cmath>
using namespace marionette;
int main(int argc, char** argv) {
  const int G = atoi(argv[1]); const std::string enc = argv[2];
  pipeline::Stage1Options opt;
  opt.detector = model::DetectorConfig::fast();
  opt.detector.encoder = enc; opt.detector.grid = G;
  opt.preset = "panda"; opt.clip_len = 10; opt.batch = 1;
  // ZERO=name sets one loss weight to 0 (which term carries the difference?), as train-skeleton --weight NAME=0.
  if (const char* z = getenv("ZERO")) opt.weight_overrides = {{z, 0.0}};
  opt.resolve();
  const int T = 10;
  SynthClip synth = synthesize(Body::Robot, "reach", T, 3000, 0);
  std::vector<int> frames; for (int t = 0; t < T; ++t) frames.push_back(t);
  pipeline::PreparedClip pc = pipeline::prepare_clip(synth.seq, frames, G);
  Tensor<float> vox = pc.vox.reshape(std::vector<index_t>{1, T, 1, G, G, G});
  Rng init_rng(pipeline::detail::mix(opt.seed, 0));
  pipeline::SkeletonModel<float> model(init_rng, opt.detector);
  // CKPT=<run or checkpoint>: the trained weights of a run (same configuration) instead of the initialization.
  if (const char* ck = getenv("CKPT")) {
    auto trained = pipeline::load_skeleton_model(ck);
    auto src = trained->named_parameters(); auto dst = model.named_parameters();
    for (size_t k = 0; k < src.size(); ++k) dst[k].second.value() = src[k].second.value().clone();
  }
  std::vector<std::vector<Tensor<float>>> grads(2); double loss[2];
  std::vector<Tensor<float>> mus(2);
  for (int mode = 0; mode < 2; ++mode) {
    if (getenv("THREADS")) {
      cpu::winograd_enabled() = false;
      set_num_threads(mode == 0 ? 2 : 1);
    } else {
      cpu::winograd_enabled() = mode == 0;
    }
    Var<float> v(vox);
    auto out = model.detector.forward(v);
    auto L = model::stage1_losses(out.mu, out.raw_alpha, out.recon, v, model.affinity.combined(), model.affinity.decomposed(), pc.points, opt.weights);
    loss[mode] = L.total.item();
    mus[mode] = out.mu.value().clone();
    {  // the intensity normalization's max_k (spec 2.3): how close is the runner-up in each frame?
      const Tensor<float>& ra = out.raw_alpha.value(); const index_t K = ra.dim(2);
      double worst_gap = 1;
      for (index_t t = 0; t < ra.dim(1); ++t) {
        double m1 = -1e30, m2 = -1e30;
        for (index_t k = 0; k < K; ++k) { double a = ra[t * K + k]; if (a > m1) { m2 = m1; m1 = a; } else if (a > m2) m2 = a; }
        worst_gap = std::min(worst_gap, (m1 - m2) / m1);
      }
      printf("mode %d: smallest relative gap between the two brightest keypoints of a frame %.3e\n", mode, worst_gap);
    }
    model.zero_grad();
    L.total.backward();
    for (auto& [n, p] : model.named_parameters()) grads[mode].push_back(p.grad().clone());
  }
  {  // L_vol's nearest-keypoint assignment (losses.hpp volume_loss) in the two modes, and the keypoints' spread
    const index_t K = mus[0].dim(2);
    long flips = 0, total = 0; double spread = 0, mudiff = 0;
    for (index_t t = 0; t < T; ++t) {
      const Tensor<float>& P = pc.points[std::size_t(t)];
      for (index_t i = 0; i < P.dim(0); ++i) {
        int bk[2];
        for (int m = 0; m < 2; ++m) {
          float best = 1e30f; bk[m] = 0;
          for (index_t k = 0; k < K; ++k) {
            const float* q = mus[m].data() + (t * K + k) * 3;
            float dx = P[i * 3] - q[0], dy = P[i * 3 + 1] - q[1], dz = P[i * 3 + 2] - q[2], d = dx * dx + dy * dy + dz * dz;
            if (d < best) { best = d; bk[m] = int(k); }
          }
        }
        flips += bk[0] != bk[1]; ++total;
      }
      for (index_t k = 0; k < K; ++k) for (int d = 0; d < 3; ++d) {
        double mean = 0; for (index_t j = 0; j < K; ++j) mean += mus[1][(t * K + j) * 3 + d] / K;
        spread += std::pow(mus[1][(t * K + k) * 3 + d] - mean, 2) / (T * K);
        mudiff = std::max(mudiff, (double)std::abs(mus[0][(t * K + k) * 3 + d] - mus[1][(t * K + k) * 3 + d]));
      }
    }
    printf("L_vol assignments that differ: %ld of %ld; keypoint spread (rms over k) %.3e; max |mu diff| %.3e\n", flips, total, std::sqrt(spread), mudiff);
  }
  // The judge: the same step in double precision (direct kernels; Winograd is float-only), same weights.
  if (getenv("THREADS")) set_num_threads(1);
  Rng init_rng_d(pipeline::detail::mix(opt.seed, 0));
  pipeline::SkeletonModel<double> dmodel(init_rng_d, opt.detector);
  {
    auto fp = model.named_parameters(); auto dp = dmodel.named_parameters();
    for (size_t k = 0; k < fp.size(); ++k) dp[k].second.value() = fp[k].second.value().cast<double>();
    auto fb = model.named_buffers(); auto db = dmodel.named_buffers();
    for (size_t k = 0; k < fb.size(); ++k) for (index_t e = 0; e < fb[k].second.numel(); ++e) db[k].second[e] = fb[k].second[e];
  }
  std::vector<Tensor<float>> dgrads;
  double dloss;
  {
    std::vector<Tensor<double>> pts; for (auto& q : pc.points) pts.push_back(q.cast<double>());
    Var<double> v(vox.cast<double>());
    auto out = dmodel.detector.forward(v);
    auto L = model::stage1_losses(out.mu, out.raw_alpha, out.recon, v, dmodel.affinity.combined(), dmodel.affinity.decomposed(), pts, opt.weights);
    dloss = L.total.item();
    dmodel.zero_grad();
    L.total.backward();
    for (auto& [n, p] : dmodel.named_parameters()) dgrads.push_back(p.grad().cast<float>());
  }
  printf("loss wino %.8f direct %.8f double %.8f\n", loss[0], loss[1], dloss);
  auto rel = [](const Tensor<float>& a, const Tensor<float>& b) {
    double dn = 0, bn = 0; for (index_t k = 0; k < a.numel(); ++k) { dn += double(a[k]-b[k])*(a[k]-b[k]); bn += double(b[k])*b[k]; }
    return std::sqrt(dn) / (std::sqrt(bn) + 1e-30);
  };
  int i = 0; double worst[3] = {0, 0, 0}; std::string wn[3];
  for (auto& [n, p] : model.named_parameters()) {
    const double r[3] = {rel(grads[0][i], grads[1][i]), rel(grads[0][i], dgrads[i]), rel(grads[1][i], dgrads[i])};
    for (int m = 0; m < 3; ++m) if (r[m] > worst[m]) { worst[m] = r[m]; wn[m] = n; }
    if (r[0] > 1e-3 || r[1] > 1e-3 || r[2] > 1e-3)
      printf("  %-40s wino-direct %.3e  wino-double %.3e  direct-double %.3e\n", n.c_str(), r[0], r[1], r[2]);
    ++i;
  }
  const char* what[3] = {"wino vs direct", "wino vs double", "direct vs double"};
  for (int m = 0; m < 3; ++m) printf("worst %-17s %.3e at %s\n", what[m], worst[m], wn[m].c_str());
}
