// marionette/kernels/cpu/group_norm.hpp: the fast float group norm (same contract as
// kernels/reference/group_norm.hpp, which holds the math).
//
// Group norm is memory bound (a few flops per element), so the kernel is organised around passes over
// memory, each split into the same fixed work items:
//   item = one piece of one (n, c) row; a row of S values is cut into pieces of at most kPiece values.
// The cut depends only on the shape, never on the thread count, and every reduction is first done per
// item (in float SIMD lanes folded into double every kFold values) and then summed in item order, so the
// result is deterministic and identical for any thread count. Fixed pieces also give parallelism when
// N*G is tiny (1 sample x 2 groups at 64^3 x 32 channels: 32 rows x 16 pieces).
//   forward:  pass 1 reads x (shifted sum and sum of squares per item), pass 2 reads x, writes y.
//   backward: pass 1 reads x, dy (sum dy, sum dy*(x-mean) per item), pass 2 reads x, dy, writes dx.
// The variance uses sums of (x - K) with K the first value of the group, which avoids the catastrophic
// cancellation of E[x^2] - E[x]^2 when |mean| >> std, while reading x only once.
#pragma once
#include <algorithm>
#include <cmath>

#include "../../core/parallel.hpp"
#include "../../core/tensor.hpp"
#include "../reference/group_norm.hpp"
#include "../simd/vec.hpp"

namespace marionette::kernels::cpu {

using ref::GroupNormShape;

namespace gn_detail {

constexpr index_t kPiece = 16384;  // values per work item (64 KiB of floats)
constexpr index_t kFold = 1024;    // float lane partials are folded into double this often
constexpr index_t kGrainValues = 32768;  // below about this many values per thread, stay serial

struct Items {
  index_t pieces_per_row, rows, count, grain;
  explicit Items(const GroupNormShape& s) {
    pieces_per_row = std::max<index_t>(1, (s.S + kPiece - 1) / kPiece);
    rows = s.N * s.C;
    count = rows * pieces_per_row;
    const index_t piece_len = (s.S + pieces_per_row - 1) / pieces_per_row;
    grain = std::max<index_t>(1, kGrainValues / std::max<index_t>(piece_len, 1));
  }
  // [begin, end) of piece p inside a row of S values.
  index_t begin(index_t p, index_t S) const { return S * p / pieces_per_row; }
  index_t end(index_t p, index_t S) const { return S * (p + 1) / pieces_per_row; }
};

// sum (x - k) and sum (x - k)^2 over n values.
inline void shifted_moments(const float* x, index_t n, float k, double& s_out, double& q_out) {
  namespace v = simd;
  constexpr index_t L = v::kLanes;
  const v::VecF kv = v::set1(k);
  double s = 0, q = 0;
  index_t i = 0;
  for (; i + 2 * L <= n;) {
    const index_t stop = std::min(n, i + kFold) - 2 * L;
    v::VecF s0 = v::zero(), s1 = v::zero(), q0 = v::zero(), q1 = v::zero();
    for (; i <= stop; i += 2 * L) {
      const v::VecF a = v::sub(v::loadu(x + i), kv), b = v::sub(v::loadu(x + i + L), kv);
      s0 = v::add(s0, a);
      s1 = v::add(s1, b);
      q0 = v::fma(a, a, q0);
      q1 = v::fma(b, b, q1);
    }
    s += double(v::hsum(v::add(s0, s1)));
    q += double(v::hsum(v::add(q0, q1)));
  }
  for (; i < n; ++i) {
    const double d = double(x[i]) - double(k);
    s += d;
    q += d * d;
  }
  s_out = s;
  q_out = q;
}

// sum dy and sum dy * (x - mu) over n values.
inline void grad_moments(const float* dy, const float* x, index_t n, float mu, double& s_out, double& p_out) {
  namespace v = simd;
  constexpr index_t L = v::kLanes;
  const v::VecF mv = v::set1(mu);
  double s = 0, p = 0;
  index_t i = 0;
  for (; i + 2 * L <= n;) {
    const index_t stop = std::min(n, i + kFold) - 2 * L;
    v::VecF s0 = v::zero(), s1 = v::zero(), p0 = v::zero(), p1 = v::zero();
    for (; i <= stop; i += 2 * L) {
      const v::VecF g0 = v::loadu(dy + i), g1 = v::loadu(dy + i + L);
      s0 = v::add(s0, g0);
      s1 = v::add(s1, g1);
      p0 = v::fma(g0, v::sub(v::loadu(x + i), mv), p0);
      p1 = v::fma(g1, v::sub(v::loadu(x + i + L), mv), p1);
    }
    s += double(v::hsum(v::add(s0, s1)));
    p += double(v::hsum(v::add(p0, p1)));
  }
  for (; i < n; ++i) {
    s += double(dy[i]);
    p += double(dy[i]) * (double(x[i]) - double(mu));
  }
  s_out = s;
  p_out = p;
}

// y = a (x - mu) + b over n values. (Centering before scaling keeps precision when |mu| >> std.)
inline void affine_row(float* y, const float* x, index_t n, float mu, float a, float b) {
  namespace v = simd;
  constexpr index_t L = v::kLanes;
  const v::VecF mv = v::set1(mu), av = v::set1(a), bv = v::set1(b);
  index_t i = 0;
  for (; i + 2 * L <= n; i += 2 * L) {
    v::storeu(y + i, v::fma(v::sub(v::loadu(x + i), mv), av, bv));
    v::storeu(y + i + L, v::fma(v::sub(v::loadu(x + i + L), mv), av, bv));
  }
  for (; i < n; i += L) {
    const int m = int(std::min<index_t>(L, n - i));
    v::store_partial(y + i, v::fma(v::sub(v::load_partial(x + i, m), mv), av, bv), m);
  }
}

// dx (+)= a dy + b (x - mu) + c over n values.
template <bool kAccumulate>
inline void grad_row(float* dx, const float* dy, const float* x, index_t n, float mu, float a, float b,
                     float c) {
  namespace v = simd;
  constexpr index_t L = v::kLanes;
  const v::VecF mv = v::set1(mu), av = v::set1(a), bv = v::set1(b), cv = v::set1(c);
  index_t i = 0;
  for (; i + L <= n; i += L) {
    v::VecF r = v::fma(v::loadu(dy + i), av, v::fma(v::sub(v::loadu(x + i), mv), bv, cv));
    if (kAccumulate) r = v::add(r, v::loadu(dx + i));
    v::storeu(dx + i, r);
  }
  if (i < n) {
    const int m = int(n - i);
    v::VecF r = v::fma(v::load_partial(dy + i, m), av, v::fma(v::sub(v::load_partial(x + i, m), mv), bv, cv));
    if (kAccumulate) r = v::add(r, v::load_partial(dx + i, m));
    v::store_partial(dx + i, r, m);
  }
}

}  // namespace gn_detail

// Same contract as ref::group_norm_forward (float). mean, rstd: (N, G), cached for backward.
inline void group_norm_forward(float* y, float* mean, float* rstd, const float* x, const float* gamma,
                               const float* beta, const GroupNormShape& s, float eps) {
  using namespace gn_detail;
  if (s.N * s.C * s.S == 0) return;
  const Items it(s);
  const index_t Cg = s.channels_per_group();
  // Per-item partial sums; scratch from the caching allocator (a large malloc would page-fault per call).
  Tensor<double> partial(Shape{2, it.count});
  double* psum = partial.data();
  double* psq = psum + it.count;
  // Pass 1: per item, moments of (x - K) with K the group's first value.
  parallel_for(0, it.count, it.grain, [&](index_t b, index_t e) {
    for (index_t item = b; item < e; ++item) {
      const index_t row = item / it.pieces_per_row, p = item % it.pieces_per_row;
      const index_t n = row / s.C, g = (row % s.C) / Cg;
      const float k = x[(n * s.C + g * Cg) * s.S];
      const index_t i0 = it.begin(p, s.S), i1 = it.end(p, s.S);
      shifted_moments(x + row * s.S + i0, i1 - i0, k, psum[item], psq[item]);
    }
  });
  // Per group: combine the items in order; then per (n, c) the coefficients of y = a (x - mean) + b.
  const index_t per_group = Cg * it.pieces_per_row;
  const double M = double(Cg * s.S);
  Tensor<float> coef(Shape{2, s.N * s.C});
  float* coef_a = coef.data();
  float* coef_b = coef_a + s.N * s.C;
  for (index_t n = 0; n < s.N; ++n) {
    for (index_t g = 0; g < s.G; ++g) {
      const index_t first = (n * s.C + g * Cg) * it.pieces_per_row;
      double sm = 0, sq = 0;
      for (index_t j = first; j < first + per_group; ++j) {
        sm += psum[j];
        sq += psq[j];
      }
      const double k = double(x[(n * s.C + g * Cg) * s.S]);
      const double d = sm / M, var = std::max(0.0, sq / M - d * d);
      const float mu = float(k + d), rs = float(1.0 / std::sqrt(var + double(eps)));
      mean[n * s.G + g] = mu;
      rstd[n * s.G + g] = rs;
      for (index_t c = g * Cg; c < (g + 1) * Cg; ++c) {
        const float ga = gamma ? gamma[c] : 1.f, be = beta ? beta[c] : 0.f;
        coef_a[n * s.C + c] = rs * ga;
        coef_b[n * s.C + c] = be;
      }
    }
  }
  // Pass 2: y = a (x - mean) + b.
  parallel_for(0, it.count, it.grain, [&](index_t b, index_t e) {
    for (index_t item = b; item < e; ++item) {
      const index_t row = item / it.pieces_per_row, p = item % it.pieces_per_row;
      const index_t i0 = it.begin(p, s.S), i1 = it.end(p, s.S);
      const index_t n = row / s.C, g = (row % s.C) / Cg;
      affine_row(y + row * s.S + i0, x + row * s.S + i0, i1 - i0, mean[n * s.G + g], coef_a[row],
                 coef_b[row]);
    }
  });
}

// Same contract as ref::group_norm_backward (float): accumulates into dx, dgamma, dbeta (any may be
// null). If overwrite_dx, dx is treated as uninitialised and written, not accumulated (the op passes it
// for a freshly allocated gradient, which saves the zero fill and one read of dx).
inline void group_norm_backward(float* dx, float* dgamma, float* dbeta, const float* dy, const float* x,
                                const float* mean, const float* rstd, const float* gamma,
                                const GroupNormShape& s, bool overwrite_dx = false) {
  using namespace gn_detail;
  if (s.N * s.C * s.S == 0) return;
  const Items it(s);
  const index_t Cg = s.channels_per_group();
  Tensor<double> partial(Shape{2, it.count});
  double* psum = partial.data();
  double* pdot = psum + it.count;
  // Pass 1: per item, sum dy and sum dy (x - mean).
  parallel_for(0, it.count, it.grain, [&](index_t b, index_t e) {
    for (index_t item = b; item < e; ++item) {
      const index_t row = item / it.pieces_per_row, p = item % it.pieces_per_row;
      const index_t n = row / s.C, g = (row % s.C) / Cg;
      const index_t i0 = it.begin(p, s.S), i1 = it.end(p, s.S);
      grad_moments(dy + row * s.S + i0, x + row * s.S + i0, i1 - i0, mean[n * s.G + g],
                   psum[item], pdot[item]);
    }
  });
  // Per (n, c) sums in item order; dgamma, dbeta summed over n in order; per group the coefficients of
  // dx = a dy + b (x - mean) + c.
  Tensor<float> coef(Shape{3, s.N * s.C});
  float* ca = coef.data();
  float* cb = ca + s.N * s.C;
  float* cc = cb + s.N * s.C;
  Tensor<double> dgb = Tensor<double>::zeros(Shape{2, s.C});
  double* dg = dgb.data();
  double* db = dg + s.C;
  const double M = double(Cg * s.S);
  for (index_t n = 0; n < s.N; ++n) {
    for (index_t g = 0; g < s.G; ++g) {
      const double rs = rstd[n * s.G + g];
      double sum_dxhat = 0, sum_dxhat_xhat = 0;
      for (index_t c = g * Cg; c < (g + 1) * Cg; ++c) {
        const index_t first = (n * s.C + c) * it.pieces_per_row;
        double sdy = 0, sdx = 0;
        for (index_t j = first; j < first + it.pieces_per_row; ++j) {
          sdy += psum[j];
          sdx += pdot[j];
        }
        const double ga = gamma ? double(gamma[c]) : 1.0;
        dg[c] += sdx * rs;  // sum dy xhat
        db[c] += sdy;
        sum_dxhat += ga * sdy;
        sum_dxhat_xhat += ga * sdx * rs;
      }
      const double m1 = sum_dxhat / M, m2 = sum_dxhat_xhat / M;
      // dx = rs (ga dy - m1 - (x - mu) rs m2)
      for (index_t c = g * Cg; c < (g + 1) * Cg; ++c) {
        const double ga = gamma ? double(gamma[c]) : 1.0;
        ca[n * s.C + c] = float(rs * ga);
        cb[n * s.C + c] = float(-rs * rs * m2);
        cc[n * s.C + c] = float(-rs * m1);
      }
    }
  }
  for (index_t c = 0; c < s.C; ++c) {
    if (dgamma) dgamma[c] += float(dg[c]);
    if (dbeta) dbeta[c] += float(db[c]);
  }
  if (!dx) return;
  // Pass 2: dx (+)= a dy + b (x - mean) + c.
  parallel_for(0, it.count, it.grain, [&](index_t b, index_t e) {
    for (index_t item = b; item < e; ++item) {
      const index_t row = item / it.pieces_per_row, p = item % it.pieces_per_row;
      const index_t i0 = it.begin(p, s.S), i1 = it.end(p, s.S), off = row * s.S + i0;
      const float mu = mean[(row / s.C) * s.G + (row % s.C) / Cg];
      const float a = ca[row], bb = cb[row], c = cc[row];
      if (overwrite_dx) grad_row<false>(dx + off, dy + off, x + off, i1 - i0, mu, a, bb, c);
      else grad_row<true>(dx + off, dy + off, x + off, i1 - i0, mu, a, bb, c);
    }
  });
}

}  // namespace marionette::kernels::cpu
