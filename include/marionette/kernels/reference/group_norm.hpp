// marionette/kernels/reference/group_norm.hpp: group normalization, plain loops (the spec for the fast
// kernel in kernels/cpu/group_norm.hpp). Spec 2.1: every block uses GN with 16 channels per group.
//
// PyTorch semantics (torch.nn.functional.group_norm): for each sample n and group g, the statistics run
// over the Cg = C/G channels of the group and all S spatial positions, with the biased variance and eps
// inside the square root:
//   mean = (1/M) sum x,  var = (1/M) sum (x - mean)^2,  rstd = 1/sqrt(var + eps),  M = Cg*S
//   y[n,c,s] = (x[n,c,s] - mean[n,g]) * rstd[n,g] * gamma[c] + beta[c]
// Forward caches mean and rstd (N,G) for backward. With xhat = (x - mean) rstd and dxhat = dy gamma:
//   dgamma[c] += sum_{n,s} dy xhat,   dbeta[c] += sum_{n,s} dy
//   dx = rstd (dxhat - mean_group(dxhat) - xhat mean_group(dxhat xhat))
// Buffers (row-major): x, y, dx, dy (N, C, S); mean, rstd (N, G); gamma, beta, dgamma, dbeta (C).
// gamma/beta may be null (no affine: gamma = 1, beta = 0); a null gradient pointer is not computed.
// Backward ACCUMULATES (+=) into dx, dgamma, dbeta.
#pragma once
#include <cmath>

#include "../../config.hpp"

namespace marionette::kernels::ref {

struct GroupNormShape {
  index_t N = 0, C = 0, S = 0;  // batch, channels, product of the spatial dims
  index_t G = 1;                // groups; C % G == 0
  index_t channels_per_group() const { return C / G; }
};

template <class T>
void group_norm_forward(T* y, T* mean, T* rstd, const T* x, const T* gamma, const T* beta,
                        const GroupNormShape& s, T eps) {
  const index_t Cg = s.channels_per_group(), M = Cg * s.S;
  for (index_t n = 0; n < s.N; ++n) {
    for (index_t g = 0; g < s.G; ++g) {
      const T* xg = x + (n * s.C + g * Cg) * s.S;  // the group's Cg*S values are contiguous
      double sum = 0;
      for (index_t i = 0; i < M; ++i) sum += double(xg[i]);
      const double mu = sum / double(M);
      double sq = 0;
      for (index_t i = 0; i < M; ++i) sq += (double(xg[i]) - mu) * (double(xg[i]) - mu);
      const double var = sq / double(M);
      const double rs = 1.0 / std::sqrt(var + double(eps));
      mean[n * s.G + g] = T(mu);
      rstd[n * s.G + g] = T(rs);
      for (index_t cc = 0; cc < Cg; ++cc) {
        const index_t c = g * Cg + cc;
        const T ga = gamma ? gamma[c] : T(1), be = beta ? beta[c] : T(0);
        const T* xr = xg + cc * s.S;
        T* yr = y + (n * s.C + c) * s.S;
        for (index_t i = 0; i < s.S; ++i) yr[i] = (xr[i] - T(mu)) * T(rs) * ga + be;
      }
    }
  }
}

template <class T>
void group_norm_backward(T* dx, T* dgamma, T* dbeta, const T* dy, const T* x, const T* mean, const T* rstd,
                         const T* gamma, const GroupNormShape& s) {
  const index_t Cg = s.channels_per_group(), M = Cg * s.S;
  for (index_t n = 0; n < s.N; ++n) {
    for (index_t g = 0; g < s.G; ++g) {
      const T mu = mean[n * s.G + g], rs = rstd[n * s.G + g];
      // Group means of dxhat and dxhat * xhat.
      double sum_dxhat = 0, sum_dxhat_xhat = 0;
      for (index_t cc = 0; cc < Cg; ++cc) {
        const index_t c = g * Cg + cc, off = (n * s.C + c) * s.S;
        const T ga = gamma ? gamma[c] : T(1);
        double sum_dy = 0, sum_dy_xhat = 0;
        for (index_t i = 0; i < s.S; ++i) {
          const double xhat = (double(x[off + i]) - double(mu)) * double(rs);
          sum_dy += double(dy[off + i]);
          sum_dy_xhat += double(dy[off + i]) * xhat;
        }
        if (dgamma) dgamma[c] += T(sum_dy_xhat);
        if (dbeta) dbeta[c] += T(sum_dy);
        sum_dxhat += double(ga) * sum_dy;
        sum_dxhat_xhat += double(ga) * sum_dy_xhat;
      }
      if (!dx) continue;
      const double m1 = sum_dxhat / double(M), m2 = sum_dxhat_xhat / double(M);
      for (index_t cc = 0; cc < Cg; ++cc) {
        const index_t c = g * Cg + cc, off = (n * s.C + c) * s.S;
        const double ga = gamma ? double(gamma[c]) : 1.0;
        for (index_t i = 0; i < s.S; ++i) {
          const double xhat = (double(x[off + i]) - double(mu)) * double(rs);
          dx[off + i] += T(double(rs) * (double(dy[off + i]) * ga - m1 - xhat * m2));
        }
      }
    }
  }
}

}  // namespace marionette::kernels::ref
