// marionette/kernels/cpu/conv3d_winograd.hpp: the 3^3 stride-1 pad-1 convolutions by Winograd's minimal
// filtering F(2x2x2, 3x3x3) (Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016).
//
// Included by kernels/cpu/conv3d.hpp after its conv_detail helpers, which it uses (Padded, pad_split, put,
// transpose_block, ceil_div, grain_for, kCB, kR); not meant to be included on its own.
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
// Accuracy: a transformed input sums 8 inputs (B^T has 2 non-zeros per row), a transformed weight or an
// output up to 27 terms (G and A^T have 3), all with coefficients +-1 or +-1/2 per axis, so the float
// rounding error is a small multiple of the direct sum's (1e-6..3e-6 relative on the model's shapes;
// tests/test_conv3d.cpp checks it against the reference kernel at the fast kernels' tolerance).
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

// The weight gradient (winograd_weight_grad) pays on fewer shapes: it transforms both x and dy and transposes
// V, so it needs 32+ channels each way, 64+ one way, and rows of at least 16 tiles (measured on 2 threads
// against the direct weight_grad: 1.1-1.5x at 64..128 channels at 32^3 and 64^3; 0.84-1.12x at 32->32 64^3
// over five runs; 0.9-1.1x at 16^3, where a row of 8 tiles fills half of every transform vector; 0.5x at
// 16->16).
inline bool winograd_wgrad_applies(const Conv3dShape& g) {
  return winograd_applies(g) && std::min(g.Ci, g.Co) >= 32 && std::max(g.Ci, g.Co) >= 64 && g.W >= 32;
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
        MARIONETTE_UNROLL
        for (int l = 0; l < kLanes; ++l) {
          const index_t ci = ci0 + l;
          float v = 0.f;
          if (co < Co && l < n) v = adjoint ? w[(ci * Co + co) * 27 + (26 - t)] : w[(co * Ci + ci) * 27 + t];
          tap[t][l] = v;
        }
      // Along W, then H, then D.
      VecF t1[3][3][4], t2[3][4][4];
      MARIONETTE_UNROLL
      for (int kd = 0; kd < 3; ++kd)
        MARIONETTE_UNROLL
        for (int kh = 0; kh < 3; ++kh) {
          const float* r = tap[(kd * 3 + kh) * 3];
          g3(loadu(r), loadu(r + kLanes), loadu(r + 2 * kLanes), t1[kd][kh]);
        }
      MARIONETTE_UNROLL
      for (int kd = 0; kd < 3; ++kd)
        MARIONETTE_UNROLL
        for (int c = 0; c < 4; ++c) {
          VecF q[4];
          g3(t1[kd][0][c], t1[kd][1][c], t1[kd][2][c], q);
          MARIONETTE_UNROLL
          for (int a = 0; a < 4; ++a) t2[kd][a][c] = q[a];
        }
      float* dst = u + co * Ci + ci0;
      MARIONETTE_UNROLL
      for (int bb = 0; bb < 4; ++bb)
        MARIONETTE_UNROLL
        for (int c = 0; c < 4; ++c) {
          VecF q[4];
          g3(t2[0][bb][c], t2[1][bb][c], t2[2][bb][c], q);
          MARIONETTE_UNROLL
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
  MARIONETTE_UNROLL
  for (int h = 0; h < 4; ++h) {
    VecF t[4][4];  // [d][w-freq]
    MARIONETTE_UNROLL
    for (int d = 0; d < 4; ++d) {
      const float* r = in + d * P.plane() + h * P.row();
      VecF c0 = loadu(r), c1 = loadu(r + wq), c2 = loadu(r + 1), c3 = loadu(r + wq + 1);
      bt4(c0, c1, c2, c3);
      t[d][0] = c0, t[d][1] = c1, t[d][2] = c2, t[d][3] = c3;
    }
    MARIONETTE_UNROLL
    for (int c = 0; c < 4; ++c) {
      bt4(t[0][c], t[1][c], t[2][c], t[3][c]);
      MARIONETTE_UNROLL
      for (int a = 0; a < 4; ++a) tmp[h][a * 4 + c] = t[a][c];
    }
  }
  for (int ac = 0; ac < 16; ++ac) {
    VecF h0 = tmp[0][ac], h1 = tmp[1][ac], h2 = tmp[2][ac], h3 = tmp[3][ac];
    bt4(h0, h1, h2, h3);
    const int a = ac / 4, c = ac % 4;
    const VecF hv[4] = {h0, h1, h2, h3};
    MARIONETTE_UNROLL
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
  MARIONETTE_UNROLL
  for (int a = 0; a < 4; ++a) {
    VecF r[4][2];  // [h-freq][ow]
    MARIONETTE_UNROLL
    for (int b = 0; b < 4; ++b) {
      const float* m = M + ((a * 4 + b) * 4) * mstride;
      at4(loadu(m), loadu(m + mstride), loadu(m + 2 * mstride), loadu(m + 3 * mstride), r[b][0], r[b][1]);
    }
    MARIONETTE_UNROLL
    for (int ow = 0; ow < 2; ++ow) at4(r[0][ow], r[1][ow], r[2][ow], r[3][ow], q[a][0][ow], q[a][1][ow]);
  }
  const VecF vb = set1(bias);
  const int n0 = int(std::min<index_t>(nw, kLanes)), n1 = int(std::clamp<index_t>(nw - kLanes, 0, kLanes));
  VecF y[2][2][2];  // [od][oh][ow]: and along D
  MARIONETTE_UNROLL
  for (int oh = 0; oh < 2; ++oh)
    MARIONETTE_UNROLL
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

// The register tile of every product here: C[b][0 .. R vectors) (=|+=) sum_k A[b][k] B[k][0 .. R vectors) for
// kCB rows b (A's rows astride apart, C's cstride apart) and nk reduction steps (B's rows bstride apart). The
// forward's products are M[xi] = U[xi] V[xi] (k: input channels); the weight gradient's dU[xi] += Z[xi] VT[xi]
// (k: tiles).
template <int R>
void product_tile(float* C, index_t cstride, const float* A, index_t astride, const float* B, index_t bstride,
                  index_t nk, bool accumulate) {
  VecF acc[kCB][R];
  MARIONETTE_UNROLL
  for (int b = 0; b < kCB; ++b)
    MARIONETTE_UNROLL
    for (int r = 0; r < R; ++r) acc[b][r] = zero();
  for (index_t k = 0; k < nk; ++k) {
    const float* v = B + k * bstride;
    VecF x[R];
    MARIONETTE_UNROLL
    for (int r = 0; r < R; ++r) x[r] = loadu(v + r * kLanes);
    MARIONETTE_UNROLL
    for (int b = 0; b < kCB; ++b) {
      const VecF ab = set1(A[b * astride + k]);
      MARIONETTE_UNROLL
      for (int r = 0; r < R; ++r) acc[b][r] = fma(ab, x[r], acc[b][r]);
    }
  }
  MARIONETTE_UNROLL
  for (int b = 0; b < kCB; ++b)
    MARIONETTE_UNROLL
    for (int r = 0; r < R; ++r) {
      float* c = C + b * cstride + r * kLanes;
      storeu(c, accumulate ? add(loadu(c), acc[b][r]) : acc[b][r]);
    }
}

// product_tile with R = n (1 <= n <= kR) chosen at run time.
template <int R = kR>
void product_tile_n(int n, float* C, index_t cstride, const float* A, index_t astride, const float* B,
                    index_t bstride, index_t nk, bool accumulate) {
  if constexpr (R > 1) {
    if (n < R) return product_tile_n<R - 1>(n, C, cstride, A, astride, B, bstride, nk, accumulate);
  }
  product_tile<R>(C, cstride, A, astride, B, bstride, nk, accumulate);
}

// The cut of the output into work (see Layout above), shared by the correlation and the weight gradient:
// 2x2x2 tiles, TD x TH x TW per sample; a tile row of TW tiles is cut into segments of at most kLanes tiles,
// and segments are packed spb to a block (at most kR vectors of tiles, i.e. `stride` tile columns of V).
// P is the padded, W-phase-split layout of the input (pad_split with s = 2) whose tiles cover the output.
struct WinogradTiling {
  index_t TD, TH, TW;
  index_t L;         // tiles per full segment
  index_t nseg_row;  // segments per tile row
  index_t spb;       // segments per block
  index_t nseg, nblocks;
  index_t nvec, stride;  // vectors of tiles per block, and the tile columns of V, M and Z (nvec * kLanes)
  Padded P;
  WinogradTiling(index_t N, index_t D, index_t H, index_t W)
      : TD(ceil_div(D, 2)), TH(ceil_div(H, 2)), TW(ceil_div(W, 2)), L(std::min<index_t>(TW, kLanes)),
        nseg_row(ceil_div(TW, index_t(kLanes))), spb(std::max<index_t>(1, index_t(kR * kLanes) / L)),
        nseg(N * TD * TH * nseg_row), nblocks(ceil_div(nseg, spb)), nvec(ceil_div(spb * L, index_t(kLanes))),
        stride(nvec * kLanes) {
    P.s = 2, P.Dp = 2 * TD + 2, P.Hp = 2 * TH + 2, P.Wq = TW + 1;
  }
  // Segment si: sample n, tile row (td, th), first tile tw0 and its len tiles.
  struct Segment {
    index_t n, td, th, tw0;
    int len;
  };
  Segment segment(index_t si) const {
    const index_t seg = si % nseg_row, row = si / nseg_row;
    const index_t tw0 = seg * kLanes;
    return {row / (TD * TH), row / TH % TD, row % TH, tw0, int(std::min<index_t>(kLanes, TW - tw0))};
  }
  // The segments of block blk, [first, last), and the vectors of tiles they fill.
  index_t first(index_t blk) const { return blk * spb; }
  index_t last(index_t blk) const { return std::min(nseg, first(blk) + spb); }
  int used(index_t blk) const { return int(ceil_div((last(blk) - first(blk)) * L, index_t(kLanes))); }
  // Where segment s of channel 0 starts in a tensor of C channels padded and split as `lay` (P for the input,
  // the weight gradient's whole-tile layout for dy).
  static index_t offset(const Segment& s, index_t C, const Padded& lay) {
    return s.n * C * lay.chan() + 2 * s.td * lay.plane() + 2 * s.th * lay.row() + s.tw0;
  }
};

// y (=|+=) the 3^3 s1 p1 correlation of x (N, Cr, D, H, W) with the transformed weights U of
// winograd_weights (Co output channels), + bias (may be null; only when not accumulating).
inline void winograd_correlate(float* y, const float* x, const Tensor<float>& U, const float* bias, index_t N,
                               index_t Cr, index_t Co, index_t D, index_t H, index_t W, bool accumulate) {
  const WinogradTiling tl(N, D, H, W);
  const Padded& P = tl.P;
  const Tensor<float> xp = pad_split(x, N * Cr, D, H, W, 1, 1, 1, P);
  const float* xpd = xp.data();
  const index_t L = tl.L, stride = tl.stride;
  const index_t nb = ceil_div(Co, kCB), Co4 = nb * kCB;
  // Between the xi of V and M: one cache line more than the channels' rows, so that the 64 xi of one tile
  // (written and read together by the transforms) do not all fall into the same L1 set.
  const index_t vxi = Cr * stride + 16, mxi = Co4 * stride + 16, uxi = winograd_xi_stride(Co, Cr);
  const float* u = U.data();

  // Work per block: the products dominate (64 * Co4 * Cr * nvec vector FMAs).
  parallel_for(0, tl.nblocks, grain_for(64 * Co4 * Cr * tl.nvec / kCB), [&](index_t bb, index_t be) {
    Tensor<float> V(Shape{64 * vxi + kLanes}), M(Shape{64 * mxi + kLanes});
    float* vd = V.data();
    float* md = M.data();
    std::fill(vd, vd + V.numel(), 0.f);  // lanes that belong to no tile stay finite (and not denormal)
    std::fill(md, md + M.numel(), 0.f);
    for (index_t blk = bb; blk < be; ++blk) {
      const index_t s0 = tl.first(blk), s1 = tl.last(blk);
      // Input transform: every channel of every segment of the block.
      for (index_t si = s0; si < s1; ++si) {
        const WinogradTiling::Segment sg = tl.segment(si);
        const float* in = xpd + WinogradTiling::offset(sg, Cr, P);
        for (index_t ci = 0; ci < Cr; ++ci)
          input_tiles(vd + ci * stride + (si - s0) * L, vxi, in + ci * P.chan(), P, sg.len);
      }
      // Products: 64 of (Co4 x Cr) x (Cr x used columns).
      const int used = tl.used(blk);
      for (index_t xi = 0; xi < 64; ++xi)
        for (index_t b = 0; b < nb; ++b)
          product_tile_n(used, md + xi * mxi + b * kCB * stride, stride, u + xi * uxi + b * kCB * Cr, Cr,
                         vd + xi * vxi, stride, Cr, false);
      // Output transform.
      for (index_t si = s0; si < s1; ++si) {
        const WinogradTiling::Segment sg = tl.segment(si);
        const int nd = int(std::min<index_t>(2, D - 2 * sg.td)), nh = int(std::min<index_t>(2, H - 2 * sg.th));
        const index_t nw = std::min<index_t>(2 * kLanes, W - 2 * sg.tw0);
        for (index_t co = 0; co < Co; ++co)
          output_tiles(y + (((sg.n * Co + co) * D + 2 * sg.td) * H + 2 * sg.th) * W + 2 * sg.tw0, H, W,
                       md + co * stride + (si - s0) * L, mxi, nd, nh, nw, bias ? bias[co] : 0.f,
                       accumulate);
      }
    }
  });
}

// ---- the weight gradient -------------------------------------------------------------------------------
// y = A^T M per tile and M = U V per xi are linear, so with Z = (A (x) A (x) A) dy per tile (the adjoint of the
// output transform: a 2-vector (y0, y1) becomes (y0, y0 + y1, y0 - y1, -y1)),
//   dU[xi][co][ci] = sum_tiles Z[xi][co][tile] V[xi][ci][tile],   dw = (G^T (x) G^T (x) G^T) dU,
// 64 products whose reduction runs over the tiles. Per block, V is transposed to VT[xi][tile][ci] (channels
// in the lanes) and product_tile sums kCB output channels x R vectors of input channels over the block's
// tiles into the thread's partial dU; the partials are added in chunk order at the end (deterministic
// for a fixed thread count) and transformed back into dw.

// (y0, y1) -> (y0, y0 + y1, y0 - y1, -y1): A = (A^T)^T on two vectors.
inline void a2(VecF y0, VecF y1, VecF (&z)[4]) {
  z[0] = y0, z[1] = add(y0, y1), z[2] = sub(y0, y1), z[3] = sub(zero(), y1);
}

// One segment's Z tiles of one channel: dy points at the zero-padded, W-phase-split dy (no front padding) at
// row (2td, 2th), phase 0, column tw0; n lanes are real (the others read as zero). Writes Z[xi * zstride].
inline void output_tiles_adjoint(float* Z, index_t zstride, const float* dy, const Padded& Q, int n) {
  VecF y[2][2][2];  // [od][oh][ow]
  MARIONETTE_UNROLL
  for (int od = 0; od < 2; ++od)
    MARIONETTE_UNROLL
    for (int oh = 0; oh < 2; ++oh) {
      const float* r = dy + od * Q.plane() + oh * Q.row();
      y[od][oh][0] = n == kLanes ? loadu(r) : load_partial(r, n);
      y[od][oh][1] = n == kLanes ? loadu(r + Q.Wq) : load_partial(r + Q.Wq, n);
    }
  VecF q[2][2][4];  // [oh][ow][d-freq]
  MARIONETTE_UNROLL
  for (int oh = 0; oh < 2; ++oh)
    MARIONETTE_UNROLL
    for (int ow = 0; ow < 2; ++ow) a2(y[0][oh][ow], y[1][oh][ow], q[oh][ow]);
  MARIONETTE_UNROLL
  for (int a = 0; a < 4; ++a) {
    VecF r[2][4];  // [ow][h-freq]
    MARIONETTE_UNROLL
    for (int ow = 0; ow < 2; ++ow) a2(q[0][ow][a], q[1][ow][a], r[ow]);
    MARIONETTE_UNROLL
    for (int b = 0; b < 4; ++b) {
      VecF z[4];
      a2(r[0][b], r[1][b], z);
      MARIONETTE_UNROLL
      for (int c = 0; c < 4; ++c) {
        float* d = Z + ((a * 4 + b) * 4 + c) * zstride;
        if (n == kLanes) storeu(d, z[c]);
        else store_partial(d, z[c], n);  // not into the next segment's tiles (or the next row)
      }
    }
  }
}

// G^T on four vectors: (u0 + (u1 + u2) / 2, (u1 - u2) / 2, (u1 + u2) / 2 + u3).
inline void gt4(VecF u0, VecF u1, VecF u2, VecF u3, VecF (&g)[3]) {
  const VecF h = set1(0.5f), e = mul(add(u1, u2), h);
  g[0] = add(u0, e), g[1] = mul(sub(u1, u2), h), g[2] = add(e, u3);
}

// dw (Co, Ci, 3,3,3) += the weight gradient of the 3^3 s1 p1 conv3d g from dy (N, Co, D, H, W) and x.
inline void winograd_weight_grad(float* dw, const float* dy, const float* x, const Conv3dShape& g) {
  const index_t N = g.N, Ci = g.Ci, Co = g.Co, D = g.D, H = g.H, W = g.W;
  const WinogradTiling tl(N, D, H, W);
  const Padded& P = tl.P;  // x as in winograd_correlate
  Padded Q;                // dy over whole tiles: zeros past its end
  Q.s = 2, Q.Dp = 2 * tl.TD, Q.Hp = 2 * tl.TH, Q.Wq = tl.TW;
  const Tensor<float> xp = pad_split(x, N * Ci, D, H, W, 1, 1, 1, P), yp = pad_split(dy, N * Co, D, H, W, 0, 0, 0, Q);
  const float* xpd = xp.data();
  const float* ypd = yp.data();

  const index_t L = tl.L, stride = tl.stride, nblocks = tl.nblocks;
  const index_t nb = ceil_div(Co, kCB), Co4 = nb * kCB, ncv = ceil_div(Ci, index_t(kLanes)), Cip = ncv * kLanes;
  // xi strides of V (Ci rows of tiles), VT (tiles of Cip channels), Z (Co4 rows of tiles) and dU (Co4 x Cip),
  // each a cache line more than its matrix (see winograd_correlate).
  const index_t vxi = Ci * stride + 16, txi = stride * Cip + 16, zxi = Co4 * stride + 16, uxi = Co4 * Cip + 16;
  const index_t grain = grain_for(64 * Co4 * ncv * stride / kCB);
  const int nchunks = parallel_chunks(nblocks, grain);
  Tensor<float> part(Shape{nchunks * 64 * uxi});

  parallel_for_chunks(0, nblocks, grain, [&](index_t bb, index_t be, int chunk) {
    Tensor<float> V(Shape{64 * vxi + kLanes}), VT(Shape{64 * txi}), Z(Shape{64 * zxi + kLanes});
    float* vd = V.data();
    float* td_ = VT.data();
    float* zd = Z.data();
    std::fill(vd, vd + V.numel(), 0.f);
    std::fill(zd, zd + Z.numel(), 0.f);  // rows of the missing output channels stay zero
    float* du = part.data() + chunk * 64 * uxi;
    std::fill(du, du + 64 * uxi, 0.f);
    std::vector<char> valid(stride);
    for (index_t blk = bb; blk < be; ++blk) {
      const index_t s0 = tl.first(blk), s1 = tl.last(blk);
      const int used = tl.used(blk);
      std::fill(valid.begin(), valid.end(), 0);
      for (index_t si = s0; si < s1; ++si) {
        const WinogradTiling::Segment sg = tl.segment(si);
        const index_t off = (si - s0) * L;
        for (int l = 0; l < sg.len; ++l) valid[off + l] = 1;
        const float* in = xpd + WinogradTiling::offset(sg, Ci, P);
        for (index_t ci = 0; ci < Ci; ++ci) input_tiles(vd + ci * stride + off, vxi, in + ci * P.chan(), P, sg.len);
        const float* gy = ypd + WinogradTiling::offset(sg, Co, Q);
        for (index_t co = 0; co < Co; ++co)
          output_tiles_adjoint(zd + co * stride + off, zxi, gy + co * Q.chan(), Q, sg.len);
      }
      // VT[xi][t][ci] = V[xi][ci][t], kLanes x kLanes blocks in registers; zero for the missing channels
      // and for the tiles that are not real (their lanes of V hold whatever the buffer held).
      for (index_t xi = 0; xi < 64; ++xi)
        for (index_t c0 = 0; c0 < Cip; c0 += kLanes)
          for (int t0 = 0; t0 < used * kLanes; t0 += kLanes) {
            VecF r[kLanes];
            MARIONETTE_UNROLL
            for (int q = 0; q < kLanes; ++q)
              r[q] = c0 + q < Ci ? loadu(vd + xi * vxi + (c0 + q) * stride + t0) : zero();
            transpose_block(r);
            float* d = td_ + xi * txi + index_t(t0) * Cip + c0;
            MARIONETTE_UNROLL
            for (int j = 0; j < kLanes; ++j) storeu(d + j * Cip, valid[t0 + j] ? r[j] : zero());
          }
      const index_t nt = index_t(used) * kLanes;
      for (index_t xi = 0; xi < 64; ++xi)
        for (index_t b = 0; b < nb; ++b)
          for (index_t cv = 0; cv < ncv; cv += kR)
            product_tile_n(int(std::min<index_t>(kR, ncv - cv)), du + xi * uxi + b * kCB * Cip + cv * kLanes, Cip,
                           zd + xi * zxi + b * kCB * stride, stride, td_ + xi * txi + cv * kLanes, Cip, nt, true);
    }
  });
  float* du = part.data();
  if (nchunks > 1)
    parallel_for(0, 64 * uxi, grain_for(nchunks), [&](index_t b, index_t e) {
      for (int c = 1; c < nchunks; ++c) {
        const float* src = part.data() + c * 64 * uxi;
        for (index_t i = b; i < e; ++i) du[i] += src[i];
      }
    });
  // dw += G^T dU, vectorized over input channels.
  parallel_for(0, Co * ncv, grain_for(64 * 4), [&](index_t b, index_t e) {
    alignas(64) float tap[27][kLanes];
    for (index_t i = b; i < e; ++i) {
      const index_t co = i / ncv, ci0 = i % ncv * kLanes;
      const float* u = du + co * Cip + ci0;
      VecF t1[4][4][3], t2[4][3][3];  // along W: [a][b][kw]; then H: [a][kh][kw]
      MARIONETTE_UNROLL
      for (int a = 0; a < 4; ++a)
        MARIONETTE_UNROLL
        for (int bq = 0; bq < 4; ++bq) {
          const float* r = u + ((a * 4 + bq) * 4) * uxi;
          gt4(loadu(r), loadu(r + uxi), loadu(r + 2 * uxi), loadu(r + 3 * uxi), t1[a][bq]);
        }
      MARIONETTE_UNROLL
      for (int a = 0; a < 4; ++a)
        MARIONETTE_UNROLL
        for (int kw = 0; kw < 3; ++kw) {
          VecF h[3];
          gt4(t1[a][0][kw], t1[a][1][kw], t1[a][2][kw], t1[a][3][kw], h);
          MARIONETTE_UNROLL
          for (int kh = 0; kh < 3; ++kh) t2[a][kh][kw] = h[kh];
        }
      MARIONETTE_UNROLL
      for (int kh = 0; kh < 3; ++kh)
        MARIONETTE_UNROLL
        for (int kw = 0; kw < 3; ++kw) {
          VecF d3[3];
          gt4(t2[0][kh][kw], t2[1][kh][kw], t2[2][kh][kw], t2[3][kh][kw], d3);
          MARIONETTE_UNROLL
          for (int kd = 0; kd < 3; ++kd) storeu(tap[(kd * 3 + kh) * 3 + kw], d3[kd]);
        }
      const int n = int(std::min<index_t>(kLanes, Ci - ci0));
      for (int l = 0; l < n; ++l) {
        float* d = dw + (co * Ci + ci0 + l) * 27;
        for (int t = 0; t < 27; ++t) d[t] += tap[t][l];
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
