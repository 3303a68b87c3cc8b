// marionette/kernels/reference/gaussian.hpp: the Gaussian heatmap render (spec 2.4) and the heatmap
// read-out (spec 2.3), as plain loops that read like the math. No tape, no intrinsics, no checks.
//
// Grid: g cells per axis with linspace(-1, 1, g) coordinates c_0..c_{g-1}. A heatmap block is (g, g, g)
// indexed [i, j, l]; axis 0 of mu/the read-out pairs with i (grid dim D), 1 with j (H), 2 with l (W).
// "items" counts the (n, k) pairs: every (n, k) is independent, so kernels loop over items.
//
// Render, per item:  out[i,j,l] = alpha * ex[i] * ey[j] * ez[l],  ex[i] = exp(-(c_i - mu_0)^2 / (2 s^2))
//   (ey, ez likewise with mu_1, mu_2). The backward recomputes the 1-D factors from mu (nothing cached).
// Read-out, per item: M_0(i) = sum_{j,l} m[i,j,l] (M_1, M_2 likewise), T = sum m,
//   S = T + eps g^3                           (eps added to every cell before summing)
//   mu_d = sum_i (M_d(i) + eps g^2) c_i / S    (the normalised marginal expectation)
//   intensity = T / g^3                        (raw mean, no eps)
//   The forward caches S per item for the backward: dm[i,j,l] = sum_d dmu_d (c_{i_d} - mu_d) / S + dI / g^3.
#pragma once
#include <cmath>
#include <vector>

#include "../../config.hpp"

namespace marionette::kernels::reference {

struct GaussianShape {
  index_t items = 0;  // N * K
  index_t g = 0;      // cells per axis
};

// linspace(-1, 1, g)[i], evaluated the way torch.linspace does (symmetric about the middle), so the
// coordinates are exactly antisymmetric and match tensors written by the golden scripts.
template <class T>
T grid_coord(index_t i, index_t g) {
  if (g <= 1) return T(-1);
  const T step = T(2) / T(g - 1);
  return i < g / 2 ? T(-1) + step * T(i) : T(1) - step * T(g - 1 - i);
}

// f[i] = exp(-(c_i - m)^2 / (2 s^2)) for i < g; if df is given, df[i] = d f[i] / d m = f[i] (c_i - m) / s^2.
template <class T>
void gaussian_factors(T* f, T* df, T m, T s, index_t g) {
  const T inv2s2 = T(1) / (T(2) * s * s), invs2 = T(1) / (s * s);
  for (index_t i = 0; i < g; ++i) {
    const T d = grid_coord<T>(i, g) - m;
    f[i] = std::exp(-d * d * inv2s2);
    if (df) df[i] = f[i] * d * invs2;
  }
}

// out   (items, g, g, g)
// mu    (items, 3)
// alpha (items)
template <class T>
void gaussian_render_forward(T* out, const T* mu, const T* alpha, T sigma, const GaussianShape& s) {
  const index_t g = s.g;
  std::vector<T> ex(g), ey(g), ez(g);
  for (index_t it = 0; it < s.items; ++it) {
    gaussian_factors<T>(ex.data(), nullptr, mu[3 * it + 0], sigma, g);
    gaussian_factors<T>(ey.data(), nullptr, mu[3 * it + 1], sigma, g);
    gaussian_factors<T>(ez.data(), nullptr, mu[3 * it + 2], sigma, g);
    T* o = out + it * g * g * g;
    for (index_t i = 0; i < g; ++i)
      for (index_t j = 0; j < g; ++j)
        for (index_t l = 0; l < g; ++l) o[(i * g + j) * g + l] = alpha[it] * ex[i] * ey[j] * ez[l];
  }
}

// dmu    (items, 3)       += ; may be null
// dalpha (items)          += ; may be null
// dout   (items, g, g, g)
// mu, alpha as in the forward.
// With G(i,j,l) = ex[i] ey[j] ez[l]:  dalpha = sum dout G,  dmu_0 = alpha sum dout ex'[i] ey[j] ez[l], ...
template <class T>
void gaussian_render_backward(T* dmu, T* dalpha, const T* dout, const T* mu, const T* alpha, T sigma,
                              const GaussianShape& s) {
  const index_t g = s.g;
  std::vector<T> ex(g), ey(g), ez(g), dex(g), dey(g), dez(g);
  for (index_t it = 0; it < s.items; ++it) {
    gaussian_factors<T>(ex.data(), dex.data(), mu[3 * it + 0], sigma, g);
    gaussian_factors<T>(ey.data(), dey.data(), mu[3 * it + 1], sigma, g);
    gaussian_factors<T>(ez.data(), dez.data(), mu[3 * it + 2], sigma, g);
    const T* d = dout + it * g * g * g;
    T ga = 0, g0 = 0, g1 = 0, g2 = 0;
    for (index_t i = 0; i < g; ++i)
      for (index_t j = 0; j < g; ++j)
        for (index_t l = 0; l < g; ++l) {
          const T v = d[(i * g + j) * g + l];
          ga += v * ex[i] * ey[j] * ez[l];
          g0 += v * dex[i] * ey[j] * ez[l];
          g1 += v * ex[i] * dey[j] * ez[l];
          g2 += v * ex[i] * ey[j] * dez[l];
        }
    if (dalpha) dalpha[it] += ga;
    if (dmu) {
      dmu[3 * it + 0] += alpha[it] * g0;
      dmu[3 * it + 1] += alpha[it] * g1;
      dmu[3 * it + 2] += alpha[it] * g2;
    }
  }
}

// mu        (items, 3)
// intensity (items)
// S         (items)      cached for the backward: sum of (m + eps) over the block
// m         (items, g, g, g), nonnegative
template <class T>
void heatmap_readout_forward(T* mu, T* intensity, T* S, const T* m, T eps, const GaussianShape& s) {
  const index_t g = s.g, cells = g * g * g;
  std::vector<T> M0(g), M1(g), M2(g);
  for (index_t it = 0; it < s.items; ++it) {
    const T* b = m + it * cells;
    for (index_t i = 0; i < g; ++i) M0[i] = M1[i] = M2[i] = T(0);
    T total = 0;
    for (index_t i = 0; i < g; ++i)
      for (index_t j = 0; j < g; ++j)
        for (index_t l = 0; l < g; ++l) {
          const T v = b[(i * g + j) * g + l];
          M0[i] += v;
          M1[j] += v;
          M2[l] += v;
          total += v;
        }
    const T sum_eps = total + eps * T(cells), cell_eps = eps * T(g * g);
    T e0 = 0, e1 = 0, e2 = 0;
    for (index_t i = 0; i < g; ++i) {
      const T c = grid_coord<T>(i, g);
      e0 += (M0[i] + cell_eps) * c;
      e1 += (M1[i] + cell_eps) * c;
      e2 += (M2[i] + cell_eps) * c;
    }
    mu[3 * it + 0] = e0 / sum_eps;
    mu[3 * it + 1] = e1 / sum_eps;
    mu[3 * it + 2] = e2 / sum_eps;
    intensity[it] = total / T(cells);
    S[it] = sum_eps;
  }
}

// dm         (items, g, g, g) +=
// dmu        (items, 3); may be null (no gradient reached mu)
// dintensity (items);    may be null
// mu, S      as written by the forward
template <class T>
void heatmap_readout_backward(T* dm, const T* dmu, const T* dintensity, const T* mu, const T* S,
                              const GaussianShape& s) {
  const index_t g = s.g, cells = g * g * g;
  for (index_t it = 0; it < s.items; ++it) {
    T* d = dm + it * cells;
    const T di = dintensity ? dintensity[it] / T(cells) : T(0);
    const T w0 = dmu ? dmu[3 * it + 0] / S[it] : T(0), w1 = dmu ? dmu[3 * it + 1] / S[it] : T(0),
            w2 = dmu ? dmu[3 * it + 2] / S[it] : T(0);
    for (index_t i = 0; i < g; ++i)
      for (index_t j = 0; j < g; ++j)
        for (index_t l = 0; l < g; ++l)
          d[(i * g + j) * g + l] += w0 * (grid_coord<T>(i, g) - mu[3 * it + 0]) +
                                    w1 * (grid_coord<T>(j, g) - mu[3 * it + 1]) +
                                    w2 * (grid_coord<T>(l, g) - mu[3 * it + 2]) + di;
  }
}

}  // namespace marionette::kernels::reference
