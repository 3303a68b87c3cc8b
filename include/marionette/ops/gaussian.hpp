// marionette/ops/gaussian.hpp: keypoints -> Gaussian heatmaps (spec 2.4) and heatmaps -> keypoints
// (spec 2.3), each one fused op with a hand-written backward.
//
//   Var<float> g  = gaussian_render(mu /*(N,K,3)*/, alpha /*(N,K)*/, 16, 1.5f / 16);  // (N,K,16,16,16)
//   auto r        = heatmap_readout(m /*(N,K,g,g,g), m >= 0*/);   // r.mu (N,K,3), r.intensity (N,K)
//   Var<float> a  = normalized_intensity(r.intensity);           // (N,K): each frame's brightest is ~1
//
// Axis convention (both ops): component 0 of mu pairs with grid dim 2 (D), 1 with dim 3 (H), 2 with dim 4
// (W); cell coordinates are linspace(-1, 1, g). So heatmap_readout(gaussian_render(mu, 1, g, s)).mu ~ mu.
// The paper's intensity normalisation (divide by the per-frame max over keypoints) is not part of the
// read-out: `intensity` is the raw mean over the g^3 cells, and normalized_intensity (a composite of
// differentiable ops, at the end of this file) is the one place that divides it.
// Float uses the fast kernels (kernels/cpu/gaussian.hpp), double the reference kernels, as does float
// when MARIONETTE_FORCE_REFERENCE is defined.
#pragma once
#include <cmath>
#include <type_traits>

#include "../autograd/tape.hpp"
#include "elementwise.hpp"
#include "reduce.hpp"
#include "../kernels/cpu/gaussian.hpp"
#include "../kernels/reference/gaussian.hpp"

namespace marionette {

template <class T>
struct HeatmapReadout {
  Var<T> mu;         // (N, K, 3) per-axis marginal expectation
  Var<T> intensity;  // (N, K) raw mean over the g^3 cells
};

// out[n,k,i,j,l] = alpha[n,k] exp(-(x_i-mu_0)^2/(2s^2)) exp(-(x_j-mu_1)^2/(2s^2)) exp(-(x_l-mu_2)^2/(2s^2)),
// x = linspace(-1, 1, g), s = sigma_std (the paper's sigma_g / 16). Gradients flow to mu and alpha.
// (sigma_std and eps below are not deduced, so a Var<float> call may pass a double literal.)
template <class T>
Var<T> gaussian_render(const Var<T>& mu, const Var<T>& alpha, int g,
                       std::common_type_t<T> sigma_std) {
  MARIONETTE_CHECK(mu.defined() && alpha.defined(), "gaussian_render: undefined input");
  MARIONETTE_CHECK(mu.rank() == 3 && mu.dim(2) == 3, "gaussian_render: mu must be (N, K, 3), got ", mu.shape(),
                   " (alpha ", alpha.shape(), ")");
  MARIONETTE_CHECK(alpha.rank() == 2 && alpha.dim(0) == mu.dim(0) && alpha.dim(1) == mu.dim(1),
                   "gaussian_render: alpha must be (N, K) = (", mu.dim(0), ", ", mu.dim(1), ") for mu ", mu.shape(),
                   ", got ", alpha.shape());
  MARIONETTE_CHECK(g >= 1, "gaussian_render: grid size g must be >= 1, got ", g, " (mu ", mu.shape(), ")");
  MARIONETTE_CHECK(sigma_std > 0 && std::isfinite(double(sigma_std)),
                   "gaussian_render: sigma_std must be positive and finite, got ", sigma_std);
  const index_t N = mu.dim(0), K = mu.dim(1);
  const kernels::reference::GaussianShape s{N * K, g};
  const T sigma = sigma_std;
  Tensor<T> out({N, K, index_t(g), index_t(g), index_t(g)});
  if constexpr (detail::use_fast_kernels<T>())
    kernels::cpu::gaussian_render_forward(out.data(), mu.value().data(), alpha.value().data(), sigma, s);
  else
    kernels::reference::gaussian_render_forward<T>(out.data(), mu.value().data(), alpha.value().data(), sigma, s);
  return make_result<T>(std::move(out), "gaussian_render", {mu, alpha},
                        [mu, alpha, sigma, s](const Tensor<T>& dout) {
                          T* dmu = needs_grad(mu) ? mu.grad_buffer().data() : nullptr;
                          T* dal = needs_grad(alpha) ? alpha.grad_buffer().data() : nullptr;
                          if constexpr (detail::use_fast_kernels<T>())
                            kernels::cpu::gaussian_render_backward(dmu, dal, dout.data(), mu.value().data(),
                                                                   alpha.value().data(), sigma, s);
                          else
                            kernels::reference::gaussian_render_backward<T>(dmu, dal, dout.data(), mu.value().data(),
                                                                            alpha.value().data(), sigma, s);
                        });
}

// From a nonnegative heatmap m (N, K, g, g, g): mu_d = sum_i w_d(i) x_i with w_d the marginal of (m + eps)
// along axis d normalised over i, and intensity = mean of m. Gradients flow to m from both outputs.
template <class T>
HeatmapReadout<T> heatmap_readout(const Var<T>& m, std::common_type_t<T> eps = T(1e-6)) {
  MARIONETTE_CHECK(m.defined(), "heatmap_readout: undefined input");
  MARIONETTE_CHECK(m.rank() == 5 && m.dim(2) == m.dim(3) && m.dim(3) == m.dim(4) && m.dim(2) >= 1,
                   "heatmap_readout: m must be (N, K, g, g, g) with g >= 1, got ", m.shape());
  MARIONETTE_CHECK(eps >= 0, "heatmap_readout: eps must be >= 0, got ", eps, " (m ", m.shape(), ")");
  const index_t N = m.dim(0), K = m.dim(1), g = m.dim(2);
  const kernels::reference::GaussianShape s{N * K, g};
  Tensor<T> mu({N, K, 3}), intensity({N, K}), S({N, K});
  if constexpr (detail::use_fast_kernels<T>())
    kernels::cpu::heatmap_readout_forward(mu.data(), intensity.data(), S.data(), m.value().data(), T(eps), s);
  else
    kernels::reference::heatmap_readout_forward<T>(mu.data(), intensity.data(), S.data(), m.value().data(), T(eps), s);
  // Two results, two tape nodes; each backward adds its own (separable) part into dm.
  auto backward = [m, s](const T* dmu, const T* dint, const Tensor<T>& mu_saved, const Tensor<T>& S_saved) {
    T* dm = m.grad_buffer().data();
    if constexpr (detail::use_fast_kernels<T>())
      kernels::cpu::heatmap_readout_backward(dm, dmu, dint, mu_saved.data(), S_saved.data(), s);
    else
      kernels::reference::heatmap_readout_backward<T>(dm, dmu, dint, mu_saved.data(), S_saved.data(), s);
  };
  Tensor<T> mu_saved = mu;  // shares the buffer
  HeatmapReadout<T> r;
  r.mu = make_result<T>(std::move(mu), "heatmap_readout.mu", {m},
                        [backward, mu_saved, S](const Tensor<T>& dmu) {
                          backward(dmu.data(), nullptr, mu_saved, S);
                        });
  r.intensity = make_result<T>(std::move(intensity), "heatmap_readout.intensity", {m},
                               [backward, mu_saved, S](const Tensor<T>& dint) {
                                 backward(nullptr, dint.data(), mu_saved, S);
                               });
  return r;
}

// Spec 2.3's normalized intensity: each keypoint's raw intensity over the brightest of its frame (the last
// axis), raw / (max_k raw + 1e-6). The detector's alpha and the intensity floor's (model/losses.hpp) both come
// from here, so that the loss sees the alpha that the metrics threshold.
template <class T>
Var<T> normalized_intensity(const Var<T>& raw) {
  MARIONETTE_CHECK(raw.defined() && raw.rank() >= 1, "normalized_intensity: needs a tensor of rank >= 1");
  return raw / add_scalar(max(raw, int(raw.rank()) - 1, true), T(1e-6));
}

}  // namespace marionette
