// marionette/kernels/reference/sparse_conv3d.hpp: sparse convolution and sparse group norm as plain
// loops over a kernel map (sparse/kernel_map.hpp). The spec the fast kernels are tested against, and the
// kernels every double op runs.
//
// Buffers (rows of features are channels-last):
//   x  (n_in, Ci)   input features            y  (n_out, Co)   output features
//   w  (Co, Ci, K)  conv3d layout, or (Ci, Co, K) with weight_in_out (conv_transpose3d layout);
//                   K = ks^3 kernel offsets, offset k = (tx*ks + ty)*ks + tz as in the dense weight
//   b  (Co) or null
// With A_k(ci, co) the weight at offset k, the convolution is
//   y[o] = b + sum_k sum_{(o, i) in map.fwd[k]} x[i] · A_k
// and its backward (dout = dy; these ACCUMULATE into dx, dw, db):
//   dx[i] += dy[o] · A_kᵀ,   dA_k += x[i]ᵀ dy[o],   db += sum_o dy[o]        over the same pairs.
// The reference walks the forward view only, so testing the fast kernels against it also checks the
// backward view that they use for dx.
//
// Group norm over active sites (spec 2.1's GN with the statistics of a batch element taken over its
// active sites only): for batch element b and group g (C/G consecutive channels), over the rows r of b
//   mean = avg x[r][c],  var = avg (x[r][c] - mean)^2  (biased),  rstd = 1/sqrt(var + eps)
//   y[r][c] = (x[r][c] - mean) rstd gamma[c] + beta[c]
// Saved for backward: mean and rstd, (B, G) each. A batch element with no active site has no statistics
// (mean = rstd = 0, never read).
#pragma once
#include <cmath>
#include <cstdint>
#include <vector>

#include "../../sparse/kernel_map.hpp"

namespace marionette::kernels::ref {

struct SparseConvShape {
  index_t n_in = 0, n_out = 0, Ci = 0, Co = 0, K = 0;
  bool weight_in_out = false;  // w is (Ci, Co, K) instead of (Co, Ci, K)
  index_t w_index(index_t k, index_t ci, index_t co) const {
    return weight_in_out ? (ci * Co + co) * K + k : (co * Ci + ci) * K + k;
  }
};

template <class T>
void sparse_conv3d_forward(T* y, const T* x, const T* w, const T* b, const sparse::PairView& fwd,
                           const SparseConvShape& s) {
  for (index_t o = 0; o < s.n_out; ++o)
    for (index_t co = 0; co < s.Co; ++co) y[o * s.Co + co] = b ? b[co] : T(0);
  for (index_t k = 0; k < s.K; ++k)
    for (index_t p = fwd.begin(k); p < fwd.end(k); ++p) {
      const index_t o = fwd.dst()[p], i = fwd.src()[p];
      for (index_t co = 0; co < s.Co; ++co) {
        T acc = 0;
        for (index_t ci = 0; ci < s.Ci; ++ci) acc += x[i * s.Ci + ci] * w[s.w_index(k, ci, co)];
        y[o * s.Co + co] += acc;
      }
    }
}

template <class T>
void sparse_conv3d_backward(T* dx, T* dw, T* db, const T* dy, const T* x, const T* w, const sparse::PairView& fwd,
                            const SparseConvShape& s) {
  if (db)
    for (index_t o = 0; o < s.n_out; ++o)
      for (index_t co = 0; co < s.Co; ++co) db[co] += dy[o * s.Co + co];
  for (index_t k = 0; k < s.K; ++k)
    for (index_t p = fwd.begin(k); p < fwd.end(k); ++p) {
      const index_t o = fwd.dst()[p], i = fwd.src()[p];
      for (index_t ci = 0; ci < s.Ci; ++ci)
        for (index_t co = 0; co < s.Co; ++co) {
          const index_t wi = s.w_index(k, ci, co);
          if (dx) dx[i * s.Ci + ci] += dy[o * s.Co + co] * w[wi];
          if (dw) dw[wi] += x[i * s.Ci + ci] * dy[o * s.Co + co];
        }
    }
}

// ---- group norm over active sites ---------------------------------------------------------------------
struct SparseGroupNormShape {
  index_t N = 0, C = 0, G = 1, B = 1;    // rows, channels, groups, batch elements
  const std::int32_t* coords = nullptr;  // (N, 4): the batch element of row r is coords[4 r]
  index_t batch(index_t r) const { return coords[4 * r]; }
};

template <class T>
void sparse_group_norm_forward(T* y, T* mean, T* rstd, const T* x, const T* gamma, const T* beta,
                               const SparseGroupNormShape& s, T eps) {
  const index_t Cg = s.C / s.G;
  std::vector<double> sum(std::size_t(s.B * s.G), 0.0), sq(std::size_t(s.B * s.G), 0.0);
  std::vector<index_t> cnt(std::size_t(s.B), 0);
  for (index_t r = 0; r < s.N; ++r) {
    ++cnt[std::size_t(s.batch(r))];
    for (index_t c = 0; c < s.C; ++c) sum[std::size_t(s.batch(r) * s.G + c / Cg)] += double(x[r * s.C + c]);
  }
  for (index_t bg = 0; bg < s.B * s.G; ++bg) {
    const index_t m = cnt[std::size_t(bg / s.G)] * Cg;
    mean[bg] = m ? T(sum[std::size_t(bg)] / double(m)) : T(0);
  }
  for (index_t r = 0; r < s.N; ++r)
    for (index_t c = 0; c < s.C; ++c) {
      const index_t bg = s.batch(r) * s.G + c / Cg;
      const double d = double(x[r * s.C + c]) - double(mean[bg]);
      sq[std::size_t(bg)] += d * d;
    }
  for (index_t bg = 0; bg < s.B * s.G; ++bg) {
    const index_t m = cnt[std::size_t(bg / s.G)] * Cg;
    rstd[bg] = m ? T(1.0 / std::sqrt(sq[std::size_t(bg)] / double(m) + double(eps))) : T(0);
  }
  for (index_t r = 0; r < s.N; ++r)
    for (index_t c = 0; c < s.C; ++c) {
      const index_t bg = s.batch(r) * s.G + c / Cg;
      T v = (x[r * s.C + c] - mean[bg]) * rstd[bg];
      if (gamma) v *= gamma[c];
      if (beta) v += beta[c];
      y[r * s.C + c] = v;
    }
}

// dx += rstd (dy gamma - mean_group(dy gamma) - xhat mean_group(dy gamma xhat)); dgamma += sum dy xhat;
// dbeta += sum dy.
template <class T>
void sparse_group_norm_backward(T* dx, T* dgamma, T* dbeta, const T* dy, const T* x, const T* mean, const T* rstd,
                                const T* gamma, const SparseGroupNormShape& s) {
  const index_t Cg = s.C / s.G;
  std::vector<double> s1(std::size_t(s.B * s.G), 0.0), s2(std::size_t(s.B * s.G), 0.0);
  std::vector<index_t> cnt(std::size_t(s.B), 0);
  for (index_t r = 0; r < s.N; ++r) {
    ++cnt[std::size_t(s.batch(r))];
    for (index_t c = 0; c < s.C; ++c) {
      const index_t bg = s.batch(r) * s.G + c / Cg;
      const double xhat = (double(x[r * s.C + c]) - double(mean[bg])) * double(rstd[bg]);
      const double g = double(dy[r * s.C + c]);
      if (dgamma) dgamma[c] += T(g * xhat);
      if (dbeta) dbeta[c] += T(g);
      const double gg = gamma ? g * double(gamma[c]) : g;
      s1[std::size_t(bg)] += gg;
      s2[std::size_t(bg)] += gg * xhat;
    }
  }
  if (!dx) return;
  for (index_t r = 0; r < s.N; ++r)
    for (index_t c = 0; c < s.C; ++c) {
      const index_t bg = s.batch(r) * s.G + c / Cg;
      const double m = double(cnt[std::size_t(s.batch(r))] * Cg);
      const double xhat = (double(x[r * s.C + c]) - double(mean[bg])) * double(rstd[bg]);
      const double gg = gamma ? double(dy[r * s.C + c]) * double(gamma[c]) : double(dy[r * s.C + c]);
      dx[r * s.C + c] += T(double(rstd[bg]) * (gg - s1[std::size_t(bg)] / m - xhat * s2[std::size_t(bg)] / m));
    }
}

}  // namespace marionette::kernels::ref
