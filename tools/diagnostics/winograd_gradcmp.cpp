// tools/diagnostics/winograd_gradcmp.cpp: one stage-1 step's parameter gradients with the Winograd convs on
// and off (cpu::winograd_enabled()), same model, same clip; prints the loss of both and every parameter whose
// gradients differ by more than 1e-3 relative (L2). A diagnostic, not built by CMake:
//   g++ -O2 -DNDEBUG -march=native -fopenmp -std=c++17 -Iinclude -I/usr/include/eigen3 \
//       tools/diagnostics/winograd_gradcmp.cpp -o /tmp/gradcmp && /tmp/gradcmp 64 sparse
// Arguments: grid (32 or 64) and encoder (dense or sparse); the fast configuration, the robot's reach clip.
// Session 10 (binary of the tree at 696ba3d): grid 32 dense, worst 4.5e-6; grid 64 sparse, every parameter of
// the context encoder (ctx_enc.*) 1e-3..4.5e-3, the rest < 1e-3 (see the session-10 note on issue 4).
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
  opt.resolve();
  const int T = 10;
  SynthClip synth = synthesize(Body::Robot, "reach", T, 3000, 0);
  std::vector<int> frames; for (int t = 0; t < T; ++t) frames.push_back(t);
  pipeline::PreparedClip pc = pipeline::prepare_clip(synth.seq, frames, G);
  Tensor<float> vox = pc.vox.reshape(std::vector<index_t>{1, T, 1, G, G, G});
  Rng init_rng(pipeline::detail::mix(opt.seed, 0));
  pipeline::SkeletonModel<float> model(init_rng, opt.detector);
  std::vector<std::vector<Tensor<float>>> grads(2); double loss[2];
  for (int mode = 0; mode < 2; ++mode) {
    cpu::winograd_enabled() = mode == 0;
    Var<float> v(vox);
    auto out = model.detector.forward(v);
    auto L = model::stage1_losses(out.mu, out.raw_alpha, out.recon, v, model.affinity.combined(), model.affinity.decomposed(), pc.points, opt.weights);
    loss[mode] = L.total.item();
    model.zero_grad();
    L.total.backward();
    for (auto& [n, p] : model.named_parameters()) grads[mode].push_back(p.grad().clone());
  }
  printf("loss wino %.8f direct %.8f\n", loss[0], loss[1]);
  int i = 0; double worst = 0; std::string wn;
  for (auto& [n, p] : model.named_parameters()) {
    const Tensor<float>& a = grads[0][i]; const Tensor<float>& b = grads[1][i]; ++i;
    double dn = 0, bn = 0; for (index_t k = 0; k < a.numel(); ++k) { dn += double(a[k]-b[k])*(a[k]-b[k]); bn += double(b[k])*b[k]; }
    double r = std::sqrt(dn) / (std::sqrt(bn) + 1e-30);
    if (r > worst) { worst = r; wn = n; }
    if (r > 1e-3) printf("  %s rel %.3e (|g| %.3e)\n", n.c_str(), r, std::sqrt(bn));
  }
  printf("worst relative grad difference %.3e at %s (%zu params)\n", worst, wn.c_str(), grads[0].size());
}
