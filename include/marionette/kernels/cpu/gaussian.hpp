// marionette/kernels/cpu/gaussian.hpp: fast float kernels for the Gaussian render (spec 2.4) and the
// heatmap read-out (spec 2.3). Same signatures and buffer shapes as kernels/reference/gaussian.hpp.
//
// Both ops are separable, so no kernel evaluates anything per cell beyond one or two FMAs:
// - render forward: 3g exps per item (exp_nonpos, vectorized), then each row
//   out[i,j,:] = (alpha ex[i] ey[j]) * ez[:],
//   one vector multiply and store per kLanes cells;
// - render backward: one pass over dout that accumulates, per item,
//     D_i[l] = sum_j ey[j] dout[i,j,l]   (row vectors in registers, reset per i)
//     C_j[l] = sum_i ex[i] dout[i,j,l]   (a g x g buffer in L1)
//   and then contracts them with the factors: P0[i] = <D_i, ez>, P2 = sum_j ey[j] C_j, Q = sum_j ey'[j] C_j,
//   dalpha = sum_i ex[i] P0[i], dmu_0 = alpha sum_i ex'[i] P0[i], dmu_1 = alpha <Q, ez>,
//   dmu_2 = alpha <P2, ez'>;
// - read-out forward: the same pass with plain sums gives the three marginals;
// - read-out backward: dm[i,j,l] += h0[i] + h1[j] + h2[l], one vector add per kLanes cells.
// Work is split over the (n, k) items with parallel_for; every item is written by exactly one chunk, so
// results do not depend on the thread count.
//
// Speed notes (PERF.md shapes: g = 16 and 64, i.e. 1 and 4 AVX-512 vectors per grid row):
// - each per-item routine is a template on NV, the number of whole vectors per row, instantiated for
//   NV = 1, 2, 4 (no tail; the row and the factors live in registers) plus NV = 0, the generic loop with
//   a partial last vector, used for every other g;
// - the D_i sums run over j: a single accumulator would make each row wait for the previous FMA
//   (4 cycles), so rows are taken U at a time into U independent accumulators;
// - lambdas capture sizes by value: captured by reference, the compiler must reload g after every store
//   (it may alias), which cost 3x on the render's store loop.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

#include "../../core/parallel.hpp"
#include "../reference/gaussian.hpp"
#include "../simd/vec.hpp"

namespace marionette::kernels::cpu {

using reference::GaussianShape;

namespace detail_gauss {
using simd::kLanes;
using simd::VecF;

inline index_t padded(index_t g) { return (g + kLanes - 1) / kLanes * kLanes; }
// Items per chunk so that a chunk holds at least ~32k cells of work (the fork costs a few us).
inline index_t grain(index_t g) { return std::max<index_t>(1, 32768 / std::max<index_t>(1, g * g * g)); }
// <a, b> over n padded floats (n a multiple of kLanes).
inline float dot_padded(const float* a, const float* b, index_t n) {
  VecF acc = simd::zero();
  for (index_t l = 0; l < n; l += kLanes) acc = simd::fma(simd::loadu(a + l), simd::loadu(b + l), acc);
  return simd::hsum(acc);
}
// The grid coordinates, zero-padded to gp.
inline std::vector<float> coords(index_t g, index_t gp) {
  std::vector<float> c(std::size_t(gp), 0.f);
  for (index_t i = 0; i < g; ++i) c[std::size_t(i)] = reference::grid_coord<float>(i, g);
  return c;
}
// exp(x) for x <= 0 in plain, branch-free float code that the compiler vectorizes (the SIMD vocabulary
// has no exp; a libm call per factor was a third of the render's time at g = 16). Cody-Waite reduction
// x = n ln2 + r, |r| <= ln2/2, and Cephes' degree-6 polynomial for e^r: within 2 ulp of expf for
// x >= -87.3, exactly 1 at x = 0; results below FLT_MIN (x < -87.3) flush to 0 instead of denormals.
// n = round(x / ln2) comes from t = x / ln2 + 1.5 2^23, whose ulp is 1: the addition rounds, t's low bits
// hold n, and t - 1.5 2^23 is n exactly. (Under GCC's default -ftrapping-math neither std::floor nor an
// int<->float conversion after the clamp's select vectorizes; -ffast-math would fold t - 1.5 2^23 back
// to x / ln2, so that build uses std::floor, which it does vectorize.)
inline float exp_nonpos(float x) {
  const float xc = x > -87.3f ? x : -87.3f;
#ifdef __FAST_MATH__
  const float n = std::floor(xc * 1.44269504088896341f + 0.5f);
  const std::int32_t ni = std::int32_t(n);
#else
  constexpr float kShift = 12582912.f;  // 1.5 * 2^23
  std::int32_t shift_bits, tb;
  std::memcpy(&shift_bits, &kShift, sizeof shift_bits);
  const float t = xc * 1.44269504088896341f + kShift;
  std::memcpy(&tb, &t, sizeof tb);
  const std::int32_t ni = tb - shift_bits;  // in [-126, 0]
  const float n = t - kShift;
#endif
  const float r = (xc - n * 0.693359375f) + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  const float er = p * r * r + r + 1.f;
  // 2^n as bits, 0 below the range: an integer select, so the loop stays branch-free.
  const std::int32_t bits = x < -87.3f ? 0 : (ni + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof scale);
  return er * scale;
}
// reference::gaussian_factors with the coordinates precomputed and exp_nonpos for std::exp.
inline void factors(float* f, float* df, const float* c, float m, float s, index_t g) {
  const float inv2s2 = 1.f / (2.f * s * s), invs2 = 1.f / (s * s);
  for (index_t i = 0; i < g; ++i) {
    const float d = c[i] - m;
    f[i] = exp_nonpos(-d * d * inv2s2);
  }
  if (df)
    for (index_t i = 0; i < g; ++i) df[i] = f[i] * (c[i] - m) * invs2;
}
// Calls f(std::integral_constant<int, NV>) with NV = g / kLanes when that is 1, 2 or 4 and
// g % kLanes == 0, else NV = 0 (the generic path).
template <class F>
void dispatch_nv(index_t g, F&& f) {
  const index_t nv = g % kLanes == 0 ? g / kLanes : 0;
  if (kLanes > 1 && nv == 1) f(std::integral_constant<int, 1>{});
  else if (kLanes > 1 && nv == 2) f(std::integral_constant<int, 2>{});
  else if (kLanes > 1 && nv == 4) f(std::integral_constant<int, 4>{});
  else f(std::integral_constant<int, 0>{});
}

// ---- render forward, one item ----
template <int NV>
void render_item(float* o, const float* fx, const float* fy, const float* fz, float a, index_t g) {
  using namespace simd;
  if constexpr (NV > 0) {
    VecF ez[NV];
    MARIONETTE_UNROLL
    for (int v = 0; v < NV; ++v) ez[v] = loadu(fz + v * kLanes);
    for (index_t i = 0; i < g; ++i) {
      const float ai = a * fx[i];  // the reference's (alpha ex[i]) ey[j] ez[l], same rounding
      for (index_t j = 0; j < g; ++j, o += NV * kLanes) {
        const VecF c = set1(ai * fy[j]);
        MARIONETTE_UNROLL
        for (int v = 0; v < NV; ++v) storeu(o + v * kLanes, mul(c, ez[v]));
      }
    }
  } else {
    const int tail = int(g % kLanes);
    const index_t full = g - tail;
    for (index_t i = 0; i < g; ++i) {
      const float ai = a * fx[i];
      for (index_t j = 0; j < g; ++j, o += g) {
        const VecF c = set1(ai * fy[j]);
        for (index_t l = 0; l < full; l += kLanes) storeu(o + l, mul(c, loadu(fz + l)));
        if (tail) store_partial(o + full, mul(c, loadu(fz + full)), tail);  // fz is zero-padded
      }
    }
  }
}

// ---- one pass over a block x (g, g, g): D_i = sum_j wy[j] x[i,j,:] (then <D_i, ez> -> p0[i]) and
// C_j += wx[i] x[i,j,:]. The render backward uses the factors as weights, the read-out ones (wx = wy = 1
// and ez = 1 on [0, g) turn the same pass into the three marginal sums). C is g x gp, zeroed by the caller.
template <int NV>
void contract_item(float* p0, float* C, const float* x, const float* wx, const float* wy, const float* ez,
                   index_t g, index_t gp) {
  using namespace simd;
  if constexpr (NV > 0) {
    constexpr int U = NV >= 4 ? 1 : 4 / NV;  // independent accumulator sets: >= 4 FMA chains in flight
    VecF ezv[NV];
    MARIONETTE_UNROLL
    for (int v = 0; v < NV; ++v) ezv[v] = loadu(ez + v * kLanes);
    constexpr index_t row = NV * kLanes;
    for (index_t i = 0; i < g; ++i) {
      VecF D[U][NV];
      MARIONETTE_UNROLL
      for (int u = 0; u < U; ++u)
        MARIONETTE_UNROLL
        for (int v = 0; v < NV; ++v) D[u][v] = zero();
      const VecF w = set1(wx[i]);
      const float* xi = x + i * g * row;
      index_t j = 0;
      for (; j + U <= g; j += U)
        MARIONETTE_UNROLL
        for (int u = 0; u < U; ++u) {
          const VecF wyj = set1(wy[j + u]);
          float* Cj = C + (j + u) * gp;
          MARIONETTE_UNROLL
          for (int v = 0; v < NV; ++v) {
            const VecF r = loadu(xi + (j + u) * row + v * kLanes);
            D[u][v] = fma(wyj, r, D[u][v]);
            storeu(Cj + v * kLanes, fma(w, r, loadu(Cj + v * kLanes)));
          }
        }
      for (; j < g; ++j) {
        const VecF wyj = set1(wy[j]);
        float* Cj = C + j * gp;
        MARIONETTE_UNROLL
        for (int v = 0; v < NV; ++v) {
          const VecF r = loadu(xi + j * row + v * kLanes);
          D[0][v] = fma(wyj, r, D[0][v]);
          storeu(Cj + v * kLanes, fma(w, r, loadu(Cj + v * kLanes)));
        }
      }
      VecF acc = zero();
      MARIONETTE_UNROLL
      for (int v = 0; v < NV; ++v) {
        VecF d = D[0][v];
        MARIONETTE_UNROLL
        for (int u = 1; u < U; ++u) d = add(d, D[u][v]);
        acc = fma(d, ezv[v], acc);
      }
      p0[i] = hsum(acc);
    }
  } else {
    std::vector<float> Dbuf(static_cast<std::size_t>(gp));
    float* D = Dbuf.data();
    const int tail = int(g % kLanes);
    const index_t full = g - tail;
    for (index_t i = 0; i < g; ++i) {
      std::fill(D, D + gp, 0.f);
      const VecF w = set1(wx[i]);
      for (index_t j = 0; j < g; ++j) {
        const VecF wyj = set1(wy[j]);
        const float* r = x + (i * g + j) * g;
        float* Cj = C + j * gp;
        for (index_t l = 0; l < full; l += kLanes) {
          const VecF v = loadu(r + l);
          storeu(D + l, fma(wyj, v, loadu(D + l)));
          storeu(Cj + l, fma(w, v, loadu(Cj + l)));
        }
        if (tail) {
          const VecF v = load_partial(r + full, tail);  // lanes past the row read as 0
          storeu(D + full, fma(wyj, v, loadu(D + full)));
          storeu(Cj + full, fma(w, v, loadu(Cj + full)));
        }
      }
      p0[i] = dot_padded(D, ez, gp);
    }
  }
}

// ---- read-out backward, one item: x[i,j,:] += h0[i] + h1[j] + h2[:] ----
template <int NV>
void add_separable_item(float* x, const float* h0, const float* h1, const float* h2, index_t g) {
  using namespace simd;
  if constexpr (NV > 0) {
    VecF hv[NV];
    MARIONETTE_UNROLL
    for (int v = 0; v < NV; ++v) hv[v] = loadu(h2 + v * kLanes);
    for (index_t i = 0; i < g; ++i)
      for (index_t j = 0; j < g; ++j, x += NV * kLanes) {
        const VecF base = set1(h0[i] + h1[j]);
        MARIONETTE_UNROLL
        for (int v = 0; v < NV; ++v) storeu(x + v * kLanes, add(loadu(x + v * kLanes), add(base, hv[v])));
      }
  } else {
    const int tail = int(g % kLanes);
    const index_t full = g - tail;
    for (index_t i = 0; i < g; ++i)
      for (index_t j = 0; j < g; ++j, x += g) {
        const VecF base = set1(h0[i] + h1[j]);
        for (index_t l = 0; l < full; l += kLanes) storeu(x + l, add(loadu(x + l), add(base, loadu(h2 + l))));
        if (tail) store_partial(x + full, add(load_partial(x + full, tail), add(base, loadu(h2 + full))), tail);
      }
  }
}
}  // namespace detail_gauss

inline void gaussian_render_forward(float* out, const float* mu, const float* alpha, float sigma,
                                    const GaussianShape& s) {
  const index_t g = s.g, cells = g * g * g, gp = detail_gauss::padded(g);
  const std::vector<float> cvec = detail_gauss::coords(g, gp);
  const float* c = cvec.data();
  detail_gauss::dispatch_nv(g, [=](auto nv) {
    constexpr int NV = decltype(nv)::value;
    parallel_for(0, s.items, detail_gauss::grain(g), [=](index_t b, index_t e) {
      std::vector<float> buf(std::size_t(3 * gp), 0.f);
      float *fx = buf.data(), *fy = fx + gp, *fz = fy + gp;
      for (index_t it = b; it < e; ++it) {
        detail_gauss::factors(fx, nullptr, c, mu[3 * it + 0], sigma, g);
        detail_gauss::factors(fy, nullptr, c, mu[3 * it + 1], sigma, g);
        detail_gauss::factors(fz, nullptr, c, mu[3 * it + 2], sigma, g);
        detail_gauss::render_item<NV>(out + it * cells, fx, fy, fz, alpha[it], g);
      }
    });
  });
}

inline void gaussian_render_backward(float* dmu, float* dalpha, const float* dout, const float* mu,
                                     const float* alpha, float sigma, const GaussianShape& s) {
  using namespace simd;
  const index_t g = s.g, cells = g * g * g, gp = detail_gauss::padded(g);
  const std::vector<float> cvec = detail_gauss::coords(g, gp);
  const float* c = cvec.data();
  detail_gauss::dispatch_nv(g, [=](auto nv) {
    constexpr int NV = decltype(nv)::value;
    parallel_for(0, s.items, detail_gauss::grain(g), [=](index_t b, index_t e) {
      std::vector<float> buf(std::size_t(6 * gp + g * gp + g), 0.f);
      float *ex = buf.data(), *ey = ex + gp, *ez = ey + gp, *dex = ez + gp, *dey = dex + gp, *dez = dey + gp;
      float *C = dez + gp, *P0 = C + g * gp;
      for (index_t it = b; it < e; ++it) {
        detail_gauss::factors(ex, dex, c, mu[3 * it + 0], sigma, g);
        detail_gauss::factors(ey, dey, c, mu[3 * it + 1], sigma, g);
        detail_gauss::factors(ez, dez, c, mu[3 * it + 2], sigma, g);
        std::fill(C, C + g * gp, 0.f);
        detail_gauss::contract_item<NV>(P0, C, dout + it * cells, ex, ey, ez, g, gp);
        float ga = 0, g0 = 0;
        for (index_t i = 0; i < g; ++i) {
          ga += ex[i] * P0[i];
          g0 += dex[i] * P0[i];
        }
        // P2 = sum_j ey[j] C_j and Q = sum_j ey'[j] C_j, so that dmu_1 / alpha = <Q, ez> and
        // dmu_2 / alpha = <P2, ez'>. The sums over j run in registers (l outer): accumulated in memory,
        // every j would wait for the previous store to forward.
        VecF a1 = zero(), a2 = zero();
        for (index_t l = 0; l < gp; l += kLanes) {
          VecF p2 = zero(), q = zero();
          for (index_t j = 0; j < g; ++j) {
            const VecF cj = loadu(C + j * gp + l);
            p2 = fma(set1(ey[j]), cj, p2);
            q = fma(set1(dey[j]), cj, q);
          }
          a1 = fma(q, loadu(ez + l), a1);
          a2 = fma(p2, loadu(dez + l), a2);
        }
        const float g1 = hsum(a1), g2 = hsum(a2);
        if (dalpha) dalpha[it] += ga;
        if (dmu) {
          dmu[3 * it + 0] += alpha[it] * g0;
          dmu[3 * it + 1] += alpha[it] * g1;
          dmu[3 * it + 2] += alpha[it] * g2;
        }
      }
    });
  });
}

inline void heatmap_readout_forward(float* mu, float* intensity, float* S, const float* m, float eps,
                                    const GaussianShape& s) {
  using namespace simd;
  const index_t g = s.g, cells = g * g * g, gp = detail_gauss::padded(g);
  const std::vector<float> cvec = detail_gauss::coords(g, gp);
  const float* c = cvec.data();
  detail_gauss::dispatch_nv(g, [=](auto nv) {
    constexpr int NV = decltype(nv)::value;
    parallel_for(0, s.items, detail_gauss::grain(g), [=](index_t b, index_t e) {
      std::vector<float> buf(std::size_t(2 * gp + g * gp + 3 * g), 0.f);
      float *ones = buf.data(), *M2 = ones + gp, *C = M2 + gp, *M0 = C + g * gp, *M1 = M0 + g, *w1 = M1 + g;
      std::fill(ones, ones + g, 1.f);  // zero in the padding, so <D_i, ones> sums exactly the row
      std::fill(w1, w1 + g, 1.f);
      for (index_t it = b; it < e; ++it) {
        std::fill(C, C + g * gp, 0.f);
        detail_gauss::contract_item<NV>(M0, C, m + it * cells, w1, w1, ones, g, gp);
        for (index_t j = 0; j < g; ++j) {  // M1[j] = sum of row C_j (independent per j)
          const float* Cj = C + j * gp;
          VecF acc = loadu(Cj);
          for (index_t l = kLanes; l < gp; l += kLanes) acc = add(acc, loadu(Cj + l));
          M1[j] = hsum(acc);
        }
        for (index_t l = 0; l < gp; l += kLanes) {  // M2 = sum_j C_j, in registers (l outer)
          VecF acc = zero();
          for (index_t j = 0; j < g; ++j) acc = add(acc, loadu(C + j * gp + l));
          storeu(M2 + l, acc);
        }
        float total = 0;
        for (index_t i = 0; i < g; ++i) total += M0[i];
        const float sum_eps = total + eps * float(cells), cell_eps = eps * float(g * g);
        float e0 = 0, e1 = 0, e2 = 0;
        for (index_t i = 0; i < g; ++i) {
          e0 += (M0[i] + cell_eps) * c[i];
          e1 += (M1[i] + cell_eps) * c[i];
          e2 += (M2[i] + cell_eps) * c[i];
        }
        mu[3 * it + 0] = e0 / sum_eps;
        mu[3 * it + 1] = e1 / sum_eps;
        mu[3 * it + 2] = e2 / sum_eps;
        intensity[it] = total / float(cells);
        S[it] = sum_eps;
      }
    });
  });
}

inline void heatmap_readout_backward(float* dm, const float* dmu, const float* dintensity, const float* mu,
                                     const float* S, const GaussianShape& s) {
  const index_t g = s.g, cells = g * g * g, gp = detail_gauss::padded(g);
  const std::vector<float> cvec = detail_gauss::coords(g, gp);
  const float* c = cvec.data();
  detail_gauss::dispatch_nv(g, [=](auto nv) {
    constexpr int NV = decltype(nv)::value;
    parallel_for(0, s.items, detail_gauss::grain(g), [=](index_t b, index_t e) {
      std::vector<float> buf(std::size_t(gp + 2 * g), 0.f);
      float *h2 = buf.data(), *h0 = h2 + gp, *h1 = h0 + g;
      for (index_t it = b; it < e; ++it) {
        const float di = dintensity ? dintensity[it] / float(cells) : 0.f;
        const float w0 = dmu ? dmu[3 * it + 0] / S[it] : 0.f, w1 = dmu ? dmu[3 * it + 1] / S[it] : 0.f,
                    w2 = dmu ? dmu[3 * it + 2] / S[it] : 0.f;
        for (index_t i = 0; i < g; ++i) {
          h0[i] = w0 * (c[i] - mu[3 * it + 0]) + di;
          h1[i] = w1 * (c[i] - mu[3 * it + 1]);
          h2[i] = w2 * (c[i] - mu[3 * it + 2]);
        }
        detail_gauss::add_separable_item<NV>(dm + it * cells, h0, h1, h2, g);
      }
    });
  });
}

}  // namespace marionette::kernels::cpu
