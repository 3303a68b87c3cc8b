// marionette/kernels/cpu/gaussian.hpp: fast float kernels for the Gaussian render (spec 2.4) and the
// heatmap read-out (spec 2.3). Same signatures and buffer shapes as kernels/reference/gaussian.hpp.
//
// Both ops are separable, so no kernel evaluates anything per cell beyond one or two FMAs:
// - render forward: 3g scalar exps per item, then each row out[i,j,:] = (alpha ex[i] ey[j]) * ez[:],
//   one vector multiply and store per kLanes cells;
// - render backward: one pass over dout that accumulates, per item,
//     D_i[l] = sum_j ey[j] dout[i,j,l]   (a row vector, reset per i)
//     C_j[l] = sum_i ex[i] dout[i,j,l]   (a g x g buffer in L1)
//   and then contracts them with the factors: P0[i] = <D_i, ez>, P1[j] = <C_j, ez>, P2 = sum_j ey[j] C_j,
//   dalpha = sum_i ex[i] P0[i], dmu_0 = alpha sum_i ex'[i] P0[i], dmu_1 = alpha sum_j ey'[j] P1[j],
//   dmu_2 = alpha <P2, ez'>;
// - read-out forward: the same pass with plain sums gives the three marginals;
// - read-out backward: dm[i,j,l] += h0[i] + h1[j] + h2[l], one vector add per kLanes cells.
// Work is split over the (n, k) items with parallel_for; every item is written by exactly one chunk, so
// results do not depend on the thread count. Scratch rows are padded to a whole number of vectors
// (zeros in the padding), grid rows are not: their last vector is a partial load/store.
#pragma once
#include <algorithm>
#include <vector>

#include "../../core/parallel.hpp"
#include "../reference/gaussian.hpp"
#include "../simd/vec.hpp"

namespace marionette::kernels::cpu {

using reference::GaussianShape;

namespace detail_gauss {
inline index_t padded(index_t g) { return (g + simd::kLanes - 1) / simd::kLanes * simd::kLanes; }
// Items per chunk so that a chunk holds at least ~32k cells of work (the fork costs a few us).
inline index_t grain(index_t g) { return std::max<index_t>(1, 32768 / std::max<index_t>(1, g * g * g)); }
// <a, b> over n padded floats (n a multiple of kLanes).
inline float dot_padded(const float* a, const float* b, index_t n) {
  simd::VecF acc = simd::zero();
  for (index_t l = 0; l < n; l += simd::kLanes) acc = simd::fma(simd::loadu(a + l), simd::loadu(b + l), acc);
  return simd::hsum(acc);
}
}  // namespace detail_gauss

inline void gaussian_render_forward(float* out, const float* mu, const float* alpha, float sigma,
                                    const GaussianShape& s) {
  using namespace simd;
  const index_t g = s.g, cells = g * g * g, gp = detail_gauss::padded(g);
  parallel_for(0, s.items, detail_gauss::grain(g), [&](index_t b, index_t e) {
    std::vector<float> buf(std::size_t(3 * gp), 0.f);
    float *fx = buf.data(), *fy = fx + gp, *fz = fy + gp;
    for (index_t it = b; it < e; ++it) {
      reference::gaussian_factors<float>(fx, nullptr, mu[3 * it + 0], sigma, g);
      reference::gaussian_factors<float>(fy, nullptr, mu[3 * it + 1], sigma, g);
      reference::gaussian_factors<float>(fz, nullptr, mu[3 * it + 2], sigma, g);
      const float a = alpha[it];
      float* o = out + it * cells;
      for (index_t i = 0; i < g; ++i) {
        const float ai = a * fx[i];  // the reference's (alpha ex[i]) ey[j] ez[l], same rounding
        for (index_t j = 0; j < g; ++j) {
          const VecF c = set1(ai * fy[j]);
          float* row = o + (i * g + j) * g;
          index_t l = 0;
          for (; l + kLanes <= g; l += kLanes) storeu(row + l, mul(c, loadu(fz + l)));
          if (l < g) store_partial(row + l, mul(c, loadu(fz + l)), int(g - l));
        }
      }
    }
  });
}

inline void gaussian_render_backward(float* dmu, float* dalpha, const float* dout, const float* mu,
                                     const float* alpha, float sigma, const GaussianShape& s) {
  using namespace simd;
  const index_t g = s.g, cells = g * g * g, gp = detail_gauss::padded(g);
  parallel_for(0, s.items, detail_gauss::grain(g), [&](index_t b, index_t e) {
    std::vector<float> buf(std::size_t(8 * gp + g * gp), 0.f);
    float *ex = buf.data(), *ey = ex + gp, *ez = ey + gp, *dex = ez + gp, *dey = dex + gp, *dez = dey + gp;
    float *D = dez + gp, *P2 = D + gp, *C = P2 + gp;
    for (index_t it = b; it < e; ++it) {
      reference::gaussian_factors<float>(ex, dex, mu[3 * it + 0], sigma, g);
      reference::gaussian_factors<float>(ey, dey, mu[3 * it + 1], sigma, g);
      reference::gaussian_factors<float>(ez, dez, mu[3 * it + 2], sigma, g);
      std::fill(C, C + g * gp, 0.f);
      const float* d = dout + it * cells;
      float ga = 0, g0 = 0, g1 = 0, g2 = 0;
      for (index_t i = 0; i < g; ++i) {
        std::fill(D, D + gp, 0.f);
        const VecF wx = set1(ex[i]);
        for (index_t j = 0; j < g; ++j) {
          const VecF wy = set1(ey[j]);
          const float* row = d + (i * g + j) * g;
          float* Cj = C + j * gp;
          index_t l = 0;
          for (; l + kLanes <= g; l += kLanes) {
            const VecF r = loadu(row + l);
            storeu(D + l, fma(wy, r, loadu(D + l)));
            storeu(Cj + l, fma(wx, r, loadu(Cj + l)));
          }
          if (l < g) {
            const VecF r = load_partial(row + l, int(g - l));  // padding lanes read as 0
            storeu(D + l, fma(wy, r, loadu(D + l)));
            storeu(Cj + l, fma(wx, r, loadu(Cj + l)));
          }
        }
        const float p0 = detail_gauss::dot_padded(D, ez, gp);
        ga += ex[i] * p0;
        g0 += dex[i] * p0;
      }
      std::fill(P2, P2 + gp, 0.f);
      for (index_t j = 0; j < g; ++j) {
        const float* Cj = C + j * gp;
        g1 += dey[j] * detail_gauss::dot_padded(Cj, ez, gp);
        const VecF wy = set1(ey[j]);
        for (index_t l = 0; l < gp; l += kLanes) storeu(P2 + l, fma(wy, loadu(Cj + l), loadu(P2 + l)));
      }
      g2 = detail_gauss::dot_padded(P2, dez, gp);
      if (dalpha) dalpha[it] += ga;
      if (dmu) {
        dmu[3 * it + 0] += alpha[it] * g0;
        dmu[3 * it + 1] += alpha[it] * g1;
        dmu[3 * it + 2] += alpha[it] * g2;
      }
    }
  });
}

inline void heatmap_readout_forward(float* mu, float* intensity, float* S, const float* m, float eps,
                                    const GaussianShape& s) {
  using namespace simd;
  const index_t g = s.g, cells = g * g * g, gp = detail_gauss::padded(g);
  parallel_for(0, s.items, detail_gauss::grain(g), [&](index_t b, index_t e) {
    std::vector<float> buf(std::size_t(2 * gp + g * gp + 2 * g), 0.f);
    float *D = buf.data(), *M2 = D + gp, *C = M2 + gp, *M0 = C + g * gp, *M1 = M0 + g;
    for (index_t it = b; it < e; ++it) {
      std::fill(C, C + g * gp, 0.f);
      const float* blk = m + it * cells;
      for (index_t i = 0; i < g; ++i) {
        std::fill(D, D + gp, 0.f);
        for (index_t j = 0; j < g; ++j) {
          const float* row = blk + (i * g + j) * g;
          float* Cj = C + j * gp;
          index_t l = 0;
          for (; l + kLanes <= g; l += kLanes) {
            const VecF r = loadu(row + l);
            storeu(D + l, add(r, loadu(D + l)));
            storeu(Cj + l, add(r, loadu(Cj + l)));
          }
          if (l < g) {
            const VecF r = load_partial(row + l, int(g - l));
            storeu(D + l, add(r, loadu(D + l)));
            storeu(Cj + l, add(r, loadu(Cj + l)));
          }
        }
        VecF acc = zero();
        for (index_t l = 0; l < gp; l += kLanes) acc = add(acc, loadu(D + l));
        M0[i] = hsum(acc);
      }
      std::fill(M2, M2 + gp, 0.f);
      for (index_t j = 0; j < g; ++j) {
        const float* Cj = C + j * gp;
        VecF acc = zero();
        for (index_t l = 0; l < gp; l += kLanes) {
          const VecF c = loadu(Cj + l);
          acc = add(acc, c);
          storeu(M2 + l, add(c, loadu(M2 + l)));
        }
        M1[j] = hsum(acc);
      }
      float total = 0;
      for (index_t i = 0; i < g; ++i) total += M0[i];
      const float sum_eps = total + eps * float(cells), cell_eps = eps * float(g * g);
      float e0 = 0, e1 = 0, e2 = 0;
      for (index_t i = 0; i < g; ++i) {
        const float c = reference::grid_coord<float>(i, g);
        e0 += (M0[i] + cell_eps) * c;
        e1 += (M1[i] + cell_eps) * c;
        e2 += (M2[i] + cell_eps) * c;
      }
      mu[3 * it + 0] = e0 / sum_eps;
      mu[3 * it + 1] = e1 / sum_eps;
      mu[3 * it + 2] = e2 / sum_eps;
      intensity[it] = total / float(cells);
      S[it] = sum_eps;
    }
  });
}

inline void heatmap_readout_backward(float* dm, const float* dmu, const float* dintensity, const float* mu,
                                     const float* S, const GaussianShape& s) {
  using namespace simd;
  const index_t g = s.g, cells = g * g * g, gp = detail_gauss::padded(g);
  parallel_for(0, s.items, detail_gauss::grain(g), [&](index_t b, index_t e) {
    std::vector<float> buf(std::size_t(gp + 2 * g), 0.f);
    float *h2 = buf.data(), *h0 = h2 + gp, *h1 = h0 + g;
    for (index_t it = b; it < e; ++it) {
      const float di = dintensity ? dintensity[it] / float(cells) : 0.f;
      const float w0 = dmu ? dmu[3 * it + 0] / S[it] : 0.f, w1 = dmu ? dmu[3 * it + 1] / S[it] : 0.f,
                  w2 = dmu ? dmu[3 * it + 2] / S[it] : 0.f;
      for (index_t i = 0; i < g; ++i) {
        const float c = reference::grid_coord<float>(i, g);
        h0[i] = w0 * (c - mu[3 * it + 0]) + di;
        h1[i] = w1 * (c - mu[3 * it + 1]);
        h2[i] = w2 * (c - mu[3 * it + 2]);
      }
      float* d = dm + it * cells;
      for (index_t i = 0; i < g; ++i)
        for (index_t j = 0; j < g; ++j) {
          const VecF base = set1(h0[i] + h1[j]);
          float* row = d + (i * g + j) * g;
          index_t l = 0;
          for (; l + kLanes <= g; l += kLanes) storeu(row + l, add(loadu(row + l), add(base, loadu(h2 + l))));
          if (l < g) {
            const int n = int(g - l);
            store_partial(row + l, add(load_partial(row + l, n), add(base, loadu(h2 + l))), n);
          }
        }
    }
  });
}

}  // namespace marionette::kernels::cpu
