// marionette/kernels/cpu/conv3d_winograd.hpp: the 3^3 stride-1 pad-1 convolutions by Winograd's minimal
// filtering F(2x2x2, 3x3x3) (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016).
//
// Included by kernels/cpu/conv3d.hpp after its conv_detail helpers (Padded, pad_split, put, grain_for),
// which it uses; not meant to be included on its own.
//
// In one dimension, two outputs of a 3-tap correlation y_j = sum_t g_t d_{j+t} are, with 4 inputs d,
//   y = A^T [ (G g) .* (B^T d) ],
//   B^T = | 1  0 -1  0 |   G = | 1    0    0  |   A^T = | 1  1  1  0 |
//         | 0  1  1  0 |       | 1/2  1/2  1/2 |         | 0  1 -1 -1 |
//         | 0 -1  1  0 |       | 1/2 -1/2  1/2 |
//         | 0  1  0 -1 |       | 0    0    1  |
// 4 multiplications instead of 6. In 3-D the transforms act on each axis (a 4x4x4 input tile, 64
// "frequencies" xi, a 2x2x2 output tile), and summing over input channels turns the products into 64
// independent matrix products, one per xi:
//   M[xi][co][tile] = sum_ci U[xi][co][ci] V[xi][ci][tile],   U = (G (x) G (x) G) w,   V = (B^T (x) B^T (x) B^T) d,
// then y = (A^T (x) A^T (x) A^T) M per tile: 64 multiply-adds per (ci, co, tile of 8 outputs) instead of
// 27 * 8 = 216 (3.4x fewer). The transforms are additions only (and the 1/2s of G, applied to the weights
// once per call).
//
// Layout. The output is cut into 2x2x2 tiles; a tile row (n, td, th) has TW = ceil(W/2) tiles along W, cut
// into segments of at most kLanes tiles, one vector each: lane l of a segment is tile tw0 + l. The input is
// zero-padded by one voxel in front (and up to the tiles' extent behind) and its rows split into their even
// and odd columns (pad_split with s = 2), so that input column c in 0..3 of every tile of a segment is one
// contiguous vector: phase c % 2, offset tw0 + c / 2. Segments are packed into blocks of at most kR vectors
// of tiles (the register tile of the products); per block a thread transforms the input of every channel
// into V (64 x Ci x block), runs the 64 products into M (64 x Co x block) with a kCB x kR register tile,
// and transforms M back into the output rows. Every output is written by exactly one block, summed in the
// same order whatever the thread count.
//
// Accuracy: the transforms add up to 8 (input) and 8 (output) terms of either sign and the weights are
// scaled by 1/2 per axis, so the float rounding error is a small multiple of the direct sum's
// (tests/test_conv3d.cpp checks it against the reference kernel at the fast kernels' tolerance).
#pragma once
#include <algorithm>

#include "../../core/parallel.hpp"
#include "../../core/tensor.hpp"
#include "../simd/vec.hpp"

namespace marionette::cpu::conv_detail {

// Winograd pays where the products dominate the transforms: both channel counts at least this.
constexpr index_t kWinogradMinChannels = 16;

inline bool winograd_applies(const Conv3dShape& g) {
  return g.k == 3 && g.s == 1 && g.p == 1 && g.Do == g.D && g.Ho == g.H && g.Wo == g.W &&
         g.Ci >= kWinogradMinChannels && g.Co >= kWinogradMinChannels;
}

// G on three vectors: (g0, (g0 + g1 + g2) / 2, (g0 - g1 + g2) / 2, g2).
inline void g3(VecF g0, VecF g1, VecF g2, VecF (&u)[4]) {
  const VecF h = set1(0.5f), e = mul(add(g0, g2), h), o = mul(g1, h);
  u[0] = g0, u[1] = add(e, o), u[2] = sub(e, o), u[3] = g2;
}

// Floats between the xi of U: one cache line more than its (Co rounded up to kCB) x Ci matrix, so that the 64
// xi of one weight do not all fall into the same L1 set.
inline index_t winograd_xi_stride(index_t Co, index_t Ci) { return ceil_div(Co, kCB) * kCB * Ci + 16; }

// U (64, ceil(Co/kCB), kCB, Ci), xi winograd_xi_stride apart: the transformed weights, the kCB output channels of a block one after the
// other (zeros for the missing ones of the last block). With `adjoint`, the weights of the input gradient
// instead: w is (Ci, Co, 3,3,3) and the transformed kernel of output channel o, reduction channel r is
// w[r][o] flipped on every axis. Vectorized over kLanes reduction channels.
inline Tensor<float> winograd_weights(const float* w, index_t Co, index_t Ci, bool adjoint) {
  const index_t nb = ceil_div(Co, kCB), Co4 = nb * kCB, ncv = ceil_div(Ci, index_t(kLanes));
  const index_t uxi = winograd_xi_stride(Co, Ci);
  Tensor<float> U(Shape{64 * uxi + kLanes});
  float* u = U.data();
  parallel_for(0, Co4 * ncv, grain_for(64 * 8 * kLanes), [&](index_t b, index_t e) {
    alignas(64) float tap[27][kLanes];
    for (index_t i = b; i < e; ++i) {
      const index_t co = i / ncv, ci0 = i % ncv * kLanes;
      const int n = int(std::min<index_t>(kLanes, Ci - ci0));
      for (int t = 0; t < 27; ++t)
        for (int l = 0; l < kLanes; ++l) {
          const index_t ci = ci0 + l;
          float v = 0.f;
          if (co < Co && l < n) v = adjoint ? w[(ci * Co + co) * 27 + (26 - t)] : w[(co * Ci + ci) * 27 + t];
          tap[t][l] = v;
        }
      // Along W, then H, then D.
      VecF t1[3][3][4], t2[3][4][4];
      for (int kd = 0; kd < 3; ++kd)
        for (int kh = 0; kh < 3; ++kh) {
          const float* r = tap[(kd * 3 + kh) * 3];
          g3(loadu(r), loadu(r + kLanes), loadu(r + 2 * kLanes), t1[kd][kh]);
        }
      for (int kd = 0; kd < 3; ++kd)
        for (int c = 0; c < 4; ++c) {
          VecF q[4];
          g3(t1[kd][0][c], t1[kd][1][c], t1[kd][2][c], q);
          for (int a = 0; a < 4; ++a) t2[kd][a][c] = q[a];
        }
      float* dst = u + (co / kCB * kCB + co % kCB) * Ci + ci0;
      for (int bb = 0; bb < 4; ++bb)
        for (int c = 0; c < 4; ++c) {
          VecF q[4];
          g3(t2[0][bb][c], t2[1][bb][c], t2[2][bb][c], q);
          for (int a = 0; a < 4; ++a) {
            float* d = dst + ((a * 4 + bb) * 4 + c) * uxi;
            if (n == kLanes) storeu(d, q[a]);
            else store_partial(d, q[a], n);
          }
        }
    }
  });
  return U;
}

// B^T on four vectors, in place.
inline void bt4(VecF& d0, VecF& d1, VecF& d2, VecF& d3) {
  const VecF a = sub(d0, d2), b = add(d1, d2), c = sub(d2, d1), e = sub(d1, d3);
  d0 = a, d1 = b, d2 = c, d3 = e;
}
// A^T on four vectors: (m0 + m1 + m2, m1 - m2 - m3).
inline void at4(VecF m0, VecF m1, VecF m2, VecF m3, VecF& y0, VecF& y1) {
  y0 = add(add(m0, m1), m2);
  y1 = sub(sub(m1, m2), m3);
}

// One segment's input tiles of one channel: in points at padded (2td, 2th) row, phase 0, column tw0.
// Writes V[xi * vstride] for the 64 xi, n lanes.
inline void input_tiles(float* V, index_t vstride, const float* in, const Padded& P, int n) {
  VecF tmp[4][16];  // [h][d-freq * 4 + w-freq]
  const index_t wq = P.Wq;
  for (int h = 0; h < 4; ++h) {
    VecF t[4][4];  // [d][w-freq]
    for (int d = 0; d < 4; ++d) {
      const float* r = in + d * P.plane() + h * P.row();
      VecF c0 = loadu(r), c1 = loadu(r + wq), c2 = loadu(r + 1), c3 = loadu(r + wq + 1);
      bt4(c0, c1, c2, c3);
      t[d][0] = c0, t[d][1] = c1, t[d][2] = c2, t[d][3] = c3;
    }
    for (int c = 0; c < 4; ++c) {
      bt4(t[0][c], t[1][c], t[2][c], t[3][c]);
      for (int a = 0; a < 4; ++a) tmp[h][a * 4 + c] = t[a][c];
    }
  }
  for (int ac = 0; ac < 16; ++ac) {
    VecF h0 = tmp[0][ac], h1 = tmp[1][ac], h2 = tmp[2][ac], h3 = tmp[3][ac];
    bt4(h0, h1, h2, h3);
    const int a = ac / 4, c = ac % 4;
    const VecF hv[4] = {h0, h1, h2, h3};
    for (int b = 0; b < 4; ++b) {
      float* dst = V + ((a * 4 + b) * 4 + c) * vstride;
      if (n == kLanes) storeu(dst, hv[b]);
      else store_partial(dst, hv[b], n);
    }
  }
}

// One segment's output tiles of one channel from M[xi * mstride] (n lanes): the 2x2x2 outputs of each tile,
// stored at out (the output row (2td, 2th), column 2 tw0; row pitch W, plane pitch H*W) for the nd x nh rows
// and nw columns in range. accumulate: out += y, else out = y + bias.
inline void output_tiles(float* out, index_t H, index_t W, const float* M, index_t mstride, int nd, int nh,
                         index_t nw, float bias, bool accumulate) {
  VecF q[4][2][2];  // [d-freq][oh][ow]: A^T applied along W, then H
  for (int a = 0; a < 4; ++a) {
    VecF r[4][2];  // [h-freq][ow]
    for (int b = 0; b < 4; ++b) {
      const float* m = M + ((a * 4 + b) * 4) * mstride;
      at4(loadu(m), loadu(m + mstride), loadu(m + 2 * mstride), loadu(m + 3 * mstride), r[b][0], r[b][1]);
    }
    for (int ow = 0; ow < 2; ++ow) at4(r[0][ow], r[1][ow], r[2][ow], r[3][ow], q[a][0][ow], q[a][1][ow]);
  }
  const VecF vb = set1(bias);
  const int n0 = int(std::min<index_t>(nw, kLanes)), n1 = int(std::clamp<index_t>(nw - kLanes, 0, kLanes));
  VecF y[2][2][2];  // [od][oh][ow]: and along D
  for (int oh = 0; oh < 2; ++oh)
    for (int ow = 0; ow < 2; ++ow) at4(q[0][oh][ow], q[1][oh][ow], q[2][oh][ow], q[3][oh][ow], y[0][oh][ow], y[1][oh][ow]);
  for (int od = 0; od < nd; ++od)
    for (int oh = 0; oh < nh; ++oh) {
      VecF y0 = y[od][oh][0], y1 = y[od][oh][1];
      if (!accumulate) y0 = add(y0, vb), y1 = add(y1, vb);
      float* o = out + (od * H + oh) * W;
      put(o, zip_lo(y0, y1), n0, accumulate);
      put(o + kLanes, zip_hi(y0, y1), n1, accumulate);
    }
}

// M[blk rows][0 .. R vectors) = U (kCB x Cc, rows ustride apart) * V (Cc x R vectors, rows vstride apart):
// one xi, one block of kCB output channels, Cc reduction channels.
template <int R>
void winograd_product(float* M, index_t mstride, const float* U, index_t ustride, const float* V,
                      index_t vstride, index_t Cc) {
  VecF acc[kCB][R];
  for (int b = 0; b < kCB; ++b)
    for (int r = 0; r < R; ++r) acc[b][r] = zero();
  for (index_t ci = 0; ci < Cc; ++ci) {
    const float* v = V + ci * vstride;
    VecF x[R];
    for (int r = 0; r < R; ++r) x[r] = loadu(v + r * kLanes);
    for (int b = 0; b < kCB; ++b) {
      const VecF wb = set1(U[b * ustride + ci]);
      for (int r = 0; r < R; ++r) acc[b][r] = fma(wb, x[r], acc[b][r]);
    }
  }
  for (int b = 0; b < kCB; ++b)
    for (int r = 0; r < R; ++r) storeu(M + b * mstride + r * kLanes, acc[b][r]);
}

template <int R = kR>
void winograd_product_n(int n, float* M, index_t mstride, const float* U, index_t ustride, const float* V,
                        index_t vstride, index_t Cc) {
  if constexpr (R > 1) {
    if (n < R) return winograd_product_n<R - 1>(n, M, mstride, U, ustride, V, vstride, Cc);
  }
  winograd_product<R>(M, mstride, U, ustride, V, vstride, Cc);
}

// y (=|+=) the 3^3 s1 p1 correlation of x (N, Cr, D, H, W) with the transformed weights U of
// winograd_weights (Co output channels), + bias (may be null; only when not accumulating).
inline void winograd_correlate(float* y, const float* x, const Tensor<float>& U, const float* bias, index_t N,
                               index_t Cr, index_t Co, index_t D, index_t H, index_t W, bool accumulate) {
  const index_t TD = ceil_div(D, 2), TH = ceil_div(H, 2), TW = ceil_div(W, 2);
  Padded P;
  P.s = 2;
  P.Dp = 2 * TD + 2;
  P.Hp = 2 * TH + 2;
  P.Wq = TW + 1;
  const Tensor<float> xp = pad_split(x, N * Cr, D, H, W, 1, 1, 1, P);
  const float* xpd = xp.data();

  const index_t L = std::min<index_t>(TW, kLanes);       // tiles per full segment
  const index_t nseg_row = ceil_div(TW, index_t(kLanes)); // segments per tile row
  const index_t spb = std::max<index_t>(1, index_t(kR * kLanes) / L);  // segments per block
  const index_t nseg = N * TD * TH * nseg_row, nblocks = ceil_div(nseg, spb);
  const index_t nvec = ceil_div(spb * L, index_t(kLanes)), stride = nvec * kLanes;  // tile columns of V, M
  const index_t nb = ceil_div(Co, kCB), Co4 = nb * kCB;
  // Between the xi of V and M: one cache line more than the channels' rows, so that the 64 xi of one tile
  // (written and read together by the transforms) do not all fall into the same L1 set.
  const index_t vxi = Cr * stride + 16, mxi = Co4 * stride + 16, uxi = winograd_xi_stride(Co, Cr);
  const float* u = U.data();

  // Work per block: the products dominate (64 * Co4 * Cr * nvec vector FMAs).
  parallel_for(0, nblocks, grain_for(64 * Co4 * Cr * nvec / kCB), [&](index_t bb, index_t be) {
    Tensor<float> V(Shape{64 * vxi + kLanes}), M(Shape{64 * mxi + kLanes});
    float* vd = V.data();
    float* md = M.data();
    std::fill(vd, vd + V.numel(), 0.f);
    for (index_t blk = bb; blk < be; ++blk) {
      const index_t s0 = blk * spb, s1 = std::min(nseg, s0 + spb);
      // Input transform: every channel of every segment of the block.
      for (index_t si = s0; si < s1; ++si) {
        const index_t seg = si % nseg_row, row = si / nseg_row;
        const index_t n = row / (TD * TH), td = row / TH % TD, th = row % TH;
        const index_t tw0 = seg * kLanes;
        const int len = int(std::min<index_t>(kLanes, TW - tw0));
        const float* in = xpd + n * Cr * P.chan() + 2 * td * P.plane() + 2 * th * P.row() + tw0;
        for (index_t ci = 0; ci < Cr; ++ci)
          input_tiles(vd + ci * stride + (si - s0) * L, vxi, in + ci * P.chan(), P, len);
      }
      // Products: 64 of (Co4 x Cr) x (Cr x used columns).
      const int used = int(ceil_div((s1 - s0) * L, index_t(kLanes)));
      for (index_t xi = 0; xi < 64; ++xi)
        for (index_t b = 0; b < nb; ++b)
          winograd_product_n(used, md + xi * mxi + b * kCB * stride, stride, u + xi * uxi + b * kCB * Cr, Cr,
                             vd + xi * vxi, stride, Cr);
      // Output transform.
      for (index_t si = s0; si < s1; ++si) {
        const index_t seg = si % nseg_row, row = si / nseg_row;
        const index_t n = row / (TD * TH), td = row / TH % TD, th = row % TH;
        const index_t tw0 = seg * kLanes;
        const int nd = int(std::min<index_t>(2, D - 2 * td)), nh = int(std::min<index_t>(2, H - 2 * th));
        const index_t nw = std::min<index_t>(2 * kLanes, W - 2 * tw0);
        for (index_t co = 0; co < Co; ++co)
          output_tiles(y + (((n * Co + co) * D + 2 * td) * H + 2 * th) * W + 2 * tw0, H, W,
                       md + co * stride + (si - s0) * L, mxi, nd, nh, nw, bias ? bias[co] : 0.f,
                       accumulate);
      }
    }
  });
}

// The two uses, with `correlate`'s and `transposed`'s contracts for a conv3d geometry g (x (N,Ci,..) ->
// y (N,Co,..), w (Co,Ci,3,3,3)): y (=|+=) conv3d(x, w) + b, and dx (=|+=) conv3d^T(dy, w) + b, which for
// k = 3, s = 1, p = 1 is the correlation of dy with w flipped on every axis and its channels swapped.
inline void winograd_forward(float* y, const float* x, const float* w, const float* b, const Conv3dShape& g,
                             bool accumulate) {
  const Tensor<float> U = winograd_weights(w, g.Co, g.Ci, false);
  winograd_correlate(y, x, U, b, g.N, g.Ci, g.Co, g.D, g.H, g.W, accumulate);
}
inline void winograd_transposed(float* dx, const float* dy, const float* w, const float* b, const Conv3dShape& g,
                                bool accumulate) {
  const Tensor<float> U = winograd_weights(w, g.Ci, g.Co, true);
  winograd_correlate(dx, dy, U, b, g.N, g.Co, g.Ci, g.D, g.H, g.W, accumulate);
}

}  // namespace marionette::cpu::conv_detail
