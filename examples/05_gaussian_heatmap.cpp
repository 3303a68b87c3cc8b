// 05_gaussian_heatmap: keypoints -> Gaussian heatmaps -> keypoints again.
//
// What it shows: the two differentiable ops at the heart of the keypoint detector.
//   gaussian_render(mu, alpha, g, s): K separable Gaussians of std s (normalized units) on a g^3 grid
//     with cell coordinates linspace(-1, 1, g), each scaled by its intensity alpha (spec 2.4);
//   heatmap_readout(m): per-axis marginal expectations (+1e-6 per cell) and the mean heat (spec 2.3).
// Rendering and reading back recovers the positions, and gradients flow through both, which is how
// the detector's keypoints learn from a reconstruction loss.
// Paper: Sec. 3 (keypoint detection through Gaussian heatmaps); spec 2.3-2.4.
// Run: ./example_05_gaussian_heatmap
// Expect: the read-out positions close to the rendered ones, and a keypoint pulled toward a target.
#include <marionette/marionette.hpp>
#include <marionette/ops/gaussian.hpp>

#include <cstdio>

int main() {
  try {
    using namespace marionette;
    const int g = 16, K = 3;
    const float sigma = 1.5f / 16;  // sigma_g = 1.5 cells of a 16-grid
    // 1. Three keypoints with intensities.
    Var<float> mu = Var<float>::parameter(Tensor<float>::from({1, K, 3}, {-0.5f, 0.2f, 0.0f, 0.3f, -0.4f, 0.6f, 0.0f, 0.0f, -0.7f}));
    Var<float> alpha(Tensor<float>::from({1, K}, {1.0f, 0.6f, 0.3f}));
    Var<float> maps = gaussian_render(mu, alpha, g, sigma);  // (1, K, 16, 16, 16)
    std::printf("heatmaps %s\n", maps.shape().to_string().c_str());

    // 2. Read them back: the expectation of each map is (close to) its centre.
    auto ro = heatmap_readout(maps);
    double worst = 0;
    for (int k = 0; k < K; ++k) {
      std::printf("keypoint %d: rendered (%.3f %.3f %.3f), read back (%.3f %.3f %.3f), mean heat %.5f\n", k,
                  mu.value()[k * 3], mu.value()[k * 3 + 1], mu.value()[k * 3 + 2], ro.mu.value()[k * 3],
                  ro.mu.value()[k * 3 + 1], ro.mu.value()[k * 3 + 2], ro.intensity.value()[k]);
      for (int d = 0; d < 3; ++d) worst = std::max(worst, double(std::abs(ro.mu.value()[k * 3 + d] - mu.value()[k * 3 + d])));
    }

    // 3. Gradient descent on mu so that keypoint 0's map matches a map rendered at a target.
    Var<float> target = gaussian_render(Var<float>(Tensor<float>::from({1, 1, 3}, {0.4f, 0.4f, 0.4f})),
                                        Var<float>(Tensor<float>::ones({1, 1})), g, sigma);
    Var<float> p = Var<float>::parameter(Tensor<float>::from({1, 1, 3}, {0.25f, 0.3f, 0.3f}));
    for (int it = 0; it < 200; ++it) {
      Var<float> m = gaussian_render(p, Var<float>(Tensor<float>::ones({1, 1})), g, sigma);
      Var<float> loss = sum(square(m - target));
      p.zero_grad();
      loss.backward();
      for (int d = 0; d < 3; ++d) p.value()[d] -= 0.002f * p.grad()[d];
    }
    std::printf("fitted keypoint: (%.3f %.3f %.3f), target (0.4 0.4 0.4)\n", p.value()[0], p.value()[1], p.value()[2]);
    return worst < 0.05 && std::abs(p.value()[0] - 0.4f) < 0.02f ? 0 : 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 1;
  }
}
