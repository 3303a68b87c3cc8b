// 06_tiny_model: a tiny keypoint model trained end to end: voxels -> conv -> heatmap -> keypoint.
//
// What it shows: the whole engine in one loop. A two-layer 3D conv net turns a voxel grid holding one
// random ball into a softplus heatmap (as the detector's head does, spec 2.3); heatmap_readout turns
// the heatmap into a position; the loss is the squared distance to the ball's centre; Adam trains the
// convs through the read-out. After a few hundred steps the model finds balls it has never seen.
// Paper: the detector's "voxels to heatmap to keypoint" path (spec 2), at toy size.
// Run: ./example_06_tiny_model          (a few seconds on 2 cores)
// Expect: the mean error on fresh balls falls well below its initial value.
#include <marionette/marionette.hpp>
#include <marionette/nn/conv3d.hpp>
#include <marionette/ops/gaussian.hpp>
#include <marionette/optim/adam.hpp>

#include <cstdio>

using namespace marionette;

// One 16^3 grid with a ball of radius 2.5 cells at a random centre (linspace coordinates).
static Tensor<float> ball(Rng& rng, float centre[3]) {
  const int G = 16;
  Tensor<float> v = Tensor<float>::zeros({1, 1, G, G, G});
  int c[3];
  for (int d = 0; d < 3; ++d) {
    c[d] = 3 + int(rng.below(G - 6));
    centre[d] = -1.0f + 2.0f * c[d] / (G - 1);
  }
  for (int i = 0; i < G; ++i)
    for (int j = 0; j < G; ++j)
      for (int k = 0; k < G; ++k) {
        int di = i - c[0], dj = j - c[1], dk = k - c[2];
        if (di * di + dj * dj + dk * dk <= 6) v.at({0, 0, i, j, k}) = 1;
      }
  return v;
}

int main() {
  try {
    Rng rng(6);
    nn::Conv3d<float> c1(rng, 1, 8, 3, 1, 1), c2(rng, 8, 1, 3, 1, 1);
    std::vector<Var<float>> params = c1.parameters();
    for (auto& p : c2.parameters()) params.push_back(p);
    optim::Adam<float> adam(params, optim::AdamOptions{3e-3});
    auto predict = [&](const Tensor<float>& v) {
      Var<float> h = softplus(c2(leaky_relu(c1(Var<float>(v)), 0.01f)));  // (1, 1, 16, 16, 16) heatmap
      return heatmap_readout(h).mu;                                       // (1, 1, 3)
    };
    auto test_error = [&] {
      NoGrad ng;
      Rng test(99);
      double e = 0;
      for (int i = 0; i < 20; ++i) {
        float c[3];
        Tensor<float> v = ball(test, c);
        Tensor<float> p = predict(v).value();
        for (int d = 0; d < 3; ++d) e += std::abs(p[d] - c[d]) / 60.0;
      }
      return e;
    };
    const double before = test_error();
    for (int step = 0; step < 300; ++step) {
      float c[3];
      Tensor<float> v = ball(rng, c);
      Var<float> loss = sum(square(predict(v) - Var<float>(Tensor<float>::from({1, 1, 3}, {c[0], c[1], c[2]}))));
      for (auto& p : params) p.zero_grad();
      loss.backward();
      adam.step();
      if (step % 100 == 0) std::printf("step %3d  loss %.4f\n", step, loss.item());
    }
    const double after = test_error();
    std::printf("mean |error| per axis on unseen balls: %.3f before training, %.3f after\n", before, after);
    return after < 0.5 * before ? 0 : 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 1;
  }
}
