// marionette/kernels/cpu/conv3d.hpp: fast float conv3d / conv_transpose3d, forward and backward.
//
// Three direct, register-blocked primitives, written against the SIMD vocabulary, do all the work
// (g is a conv3d geometry: x (N,Ci,D,H,W) -> y (N,Co,Do,Ho,Wo), w (Co,Ci,k,k,k)):
//
//   correlate   y = conv(x, w) (+ b, or += into y). The lanes of a vector are kLanes consecutive output
//               positions along W, so y is written in place in NCDHW. The input is first copied into a
//               zero-padded buffer whose rows are split into s phases along W (phase q holds the padded
//               columns q, q+s, ...), so that a stride-s output vector reads one contiguous input vector
//               per tap. A tile holds CB output channels x R vectors in registers; each (ci, tap) step
//               loads R input vectors, broadcasts CB weights and issues CB*R FMAs.
//   transposed  dx (+)= conv^T(dy, w), the adjoint of correlate in its input (conv3d's backward-data and
//               conv_transpose3d's forward). Polyphase: for dx index i = s*j + e on an axis, only taps
//               t = (e+p) mod s + s*m contribute, reading dy[j + (e+p) div s - m], so every phase is a
//               stride-1 correlation of zero-padded dy with a sub-kernel. D and H phases pick the tap list
//               per dx row; for s = 2 both W phases of a vector of j are computed in one tile and
//               interleaved on the store, so dx is again written in place.
//   weight_grad dw += sum over output positions of dy (x) x, an outer product per position: dy is
//               transposed to channels-last (N,Do,Ho,Wo,Co rounded up to whole vectors), a vector holds
//               kLanes output channels, and a tile of CIB input channels x KW W-taps x CV vectors stays in
//               registers over a group of output rows. Threads take contiguous ranges of rows and add into
//               their own partial buffer; the partials are summed in chunk order (deterministic for a
//               fixed thread count).
//
// conv3d backward-data and conv_transpose3d forward use `transposed`; conv_transpose3d backward-data uses
// `correlate`; both ops' weight gradients use `weight_grad` with the roles of x and dy swapped.
// Scratch (padded copies, transposes, partials) are Tensor<float>s, so the caching allocator reuses them
// across steps. Strides other than 1 and 2 fall back to the reference kernels.
#pragma once
#include <algorithm>
#include <cstring>
#include <vector>

#include "../../core/parallel.hpp"
#include "../../core/tensor.hpp"
#include "../reference/conv3d.hpp"
#include "../simd/vec.hpp"

namespace marionette::cpu {

namespace conv_detail {
using namespace simd;

constexpr int kCB = 4;                         // output channels per register tile
constexpr int kR = kLanes == 8 ? 3 : 6;        // vectors per tile (AVX2 has 16 registers, AVX-512 32)
constexpr int kAccBudget = kLanes == 8 ? 12 : 24;  // accumulators for the weight-gradient tile
constexpr index_t kSlack = 4 * 64;             // floats after every padded buffer: vector over-reads

inline index_t ceil_div(index_t a, index_t b) { return (a + b - 1) / b; }

// ---- zero-padded, W-phase-split copies ----------------------------------------------------------------
// A (NC, D, H, W) tensor as (NC, Dp, Hp, s, Wq): element (dp, hp, q, j) is src[dp - ld][hp - lh][s*j + q - lw]
// or 0 outside the source. Row pitch s*Wq, so phase q of a row starts at q*Wq.
struct Padded {
  index_t Dp = 0, Hp = 0, Wq = 0, s = 1;
  index_t row() const { return s * Wq; }
  index_t plane() const { return Hp * row(); }
  index_t chan() const { return Dp * plane(); }
};

inline Tensor<float> pad_split(const float* src, index_t NC, index_t D, index_t H, index_t W, index_t ld,
                               index_t lh, index_t lw, const Padded& P) {
  Tensor<float> buf(Shape{NC * P.chan() + kSlack});
  float* dst = buf.data();
  const index_t row = P.row();
  parallel_for(0, NC * P.Dp, 4, [&](index_t b, index_t e) {
    for (index_t cd = b; cd < e; ++cd) {
      const index_t c = cd / P.Dp, dp = cd % P.Dp, d = dp - ld;
      float* dpl = dst + c * P.chan() + dp * P.plane();
      if (d < 0 || d >= D) {
        std::memset(dpl, 0, sizeof(float) * P.plane());
        continue;
      }
      for (index_t hp = 0; hp < P.Hp; ++hp) {
        float* drow = dpl + hp * row;
        const index_t h = hp - lh;
        if (h < 0 || h >= H) {
          std::memset(drow, 0, sizeof(float) * row);
          continue;
        }
        const float* srow = src + ((c * D + d) * H + h) * W;
        if (P.s == 1) {
          const index_t a = std::min(lw, P.Wq), n = std::max<index_t>(0, std::min(W, P.Wq - lw));
          std::memset(drow, 0, sizeof(float) * a);
          if (n > 0) std::memcpy(drow + lw, srow, sizeof(float) * n);
          const index_t tail = std::max(a, lw + n);
          std::memset(drow + tail, 0, sizeof(float) * (P.Wq - tail));
          continue;
        }
        for (index_t q = 0; q < P.s; ++q)
          for (index_t j = 0; j < P.Wq; ++j) {
            const index_t w = P.s * j + q - lw;
            drow[q * P.Wq + j] = (w >= 0 && w < W) ? srow[w] : 0.f;
          }
      }
    }
  });
  std::memset(dst + NC * P.chan(), 0, sizeof(float) * kSlack);
  return buf;
}

// ---- the correlation tile, shared by `correlate` (NPH = 1) and `transposed` (NPH = 1 or 2) -----------
// One output vector position: where its input starts, where its output goes, and how many lanes are real
// (for NPH = 2 the two interleaved output vectors have n0 and n1 real lanes).
struct Slot {
  const float* in;
  float* out;
  int n0, n1;
};

// What is the same for every tile of one call. Taps are (input offset, weight offset) pairs, one list per
// W phase; the weights of one reduction channel sit at w + c*wstride, CB consecutive floats per tap.
struct TileArgs {
  index_t Cred = 0;       // reduction channels
  index_t in_cstride = 0; // between reduction channels in the padded input
  index_t wstride = 0;    // between reduction channels in the packed weights
  index_t out_cstride = 0;
  const index_t* ioff[2] = {nullptr, nullptr};
  const index_t* woff[2] = {nullptr, nullptr};
  int ntaps[2] = {0, 0};
  bool accumulate = false;  // out += result (else out = result + bias)
};

inline void interleave(VecF a, VecF b, VecF& lo, VecF& hi) {
  alignas(64) float fa[kLanes], fb[kLanes], fl[2 * kLanes];
  storeu(fa, a);
  storeu(fb, b);
  for (int i = 0; i < kLanes; ++i) fl[2 * i] = fa[i], fl[2 * i + 1] = fb[i];
  lo = loadu(fl);
  hi = loadu(fl + kLanes);
}

inline void put(float* o, VecF v, int n, bool accumulate) {
  if (n <= 0) return;
  if (n == kLanes) {
    storeu(o, accumulate ? add(v, loadu(o)) : v);
  } else {
    store_partial(o, accumulate ? add(v, load_partial(o, n)) : v, n);
  }
}

template <int R, int NPH>
struct TapLoop {
  // acc[b][r] += w[t][b] * in_r[t] over the taps of one phase of one reduction channel.
  static inline void run(VecF (&acc)[kCB][R], const float* const (&in)[R], const float* wc,
                         const index_t* io, const index_t* wo, int nt) {
    for (int t = 0; t < nt; ++t) {
      const index_t off = io[t];
      const float* wt = wc + wo[t];
      VecF v[R];
      for (int r = 0; r < R; ++r) v[r] = loadu(in[r] + off);
      for (int b = 0; b < kCB; ++b) {
        const VecF wb = set1(wt[b]);
        for (int r = 0; r < R; ++r) acc[b][r] = fma(wb, v[r], acc[b][r]);
      }
    }
  }
};

// ncb: how many of the kCB channels are real (the packed weights of the others are zero).
template <int R, int NPH>
void corr_tile(const TileArgs& a, const Slot* sl, const float* w, const float* bias, int ncb) {
  VecF acc[NPH][kCB][R];
  for (int ph = 0; ph < NPH; ++ph)
    for (int b = 0; b < kCB; ++b) {
      const VecF init = (!a.accumulate && bias && b < ncb) ? set1(bias[b]) : zero();
      for (int r = 0; r < R; ++r) acc[ph][b][r] = init;
    }
  const float* in[R];
  for (int r = 0; r < R; ++r) in[r] = sl[r].in;
  for (index_t c = 0; c < a.Cred; ++c) {
    const float* wc = w + c * a.wstride;
    TapLoop<R, NPH>::run(acc[0], in, wc, a.ioff[0], a.woff[0], a.ntaps[0]);
    if constexpr (NPH == 2) TapLoop<R, NPH>::run(acc[1], in, wc, a.ioff[1], a.woff[1], a.ntaps[1]);
    for (int r = 0; r < R; ++r) in[r] += a.in_cstride;
  }
  for (int b = 0; b < ncb; ++b)
    for (int r = 0; r < R; ++r) {
      float* o = sl[r].out + b * a.out_cstride;
      if constexpr (NPH == 1) {
        put(o, acc[0][b][r], sl[r].n0, a.accumulate);
      } else {
        VecF lo, hi;
        interleave(acc[0][b][r], acc[1][b][r], lo, hi);
        put(o, lo, sl[r].n0, a.accumulate);
        put(o + kLanes, hi, sl[r].n1, a.accumulate);
      }
    }
}

template <int NPH>
void corr_tile_n(int n, const TileArgs& a, const Slot* sl, const float* w, const float* bias, int ncb) {
  static_assert(kR <= 6, "corr_tile_n dispatches up to 6 vectors");
  switch (n) {
    case 1: corr_tile<1, NPH>(a, sl, w, bias, ncb); break;
    case 2: corr_tile<2, NPH>(a, sl, w, bias, ncb); break;
    case 3: corr_tile<3, NPH>(a, sl, w, bias, ncb); break;
    case 4: if constexpr (kR >= 4) corr_tile<4, NPH>(a, sl, w, bias, ncb); break;
    case 5: if constexpr (kR >= 5) corr_tile<5, NPH>(a, sl, w, bias, ncb); break;
    case 6: if constexpr (kR >= 6) corr_tile<6, NPH>(a, sl, w, bias, ncb); break;
    default: break;
  }
}

// Packs w (Co, Ci, taps) as (ceil(Co/kCB), Ci, taps, kCB), zero for the missing channels of the last block:
// the kCB weights a tile broadcasts for one (ci, tap) are adjacent.
inline Tensor<float> pack_out_blocks(const float* w, index_t Co, index_t Ci, index_t taps) {
  const index_t nb = ceil_div(Co, kCB);
  Tensor<float> p = Tensor<float>::zeros(Shape{nb * Ci * taps * kCB});
  float* d = p.data();
  for (index_t co = 0; co < Co; ++co)
    for (index_t ci = 0; ci < Ci; ++ci)
      for (index_t t = 0; t < taps; ++t)
        d[((co / kCB * Ci + ci) * taps + t) * kCB + co % kCB] = w[(co * Ci + ci) * taps + t];
  return p;
}
// The same for the transposed direction: w (Co, Ci, taps) packed by blocks of *input* channels,
// (ceil(Ci/kCB), Co, taps, kCB).
inline Tensor<float> pack_in_blocks(const float* w, index_t Co, index_t Ci, index_t taps) {
  const index_t nb = ceil_div(Ci, kCB);
  Tensor<float> p = Tensor<float>::zeros(Shape{nb * Co * taps * kCB});
  float* d = p.data();
  for (index_t co = 0; co < Co; ++co)
    for (index_t ci = 0; ci < Ci; ++ci)
      for (index_t t = 0; t < taps; ++t)
        d[((ci / kCB * Co + co) * taps + t) * kCB + ci % kCB] = w[(co * Ci + ci) * taps + t];
  return p;
}

// ---- correlate: y (=|+=) conv3d(x, w) (+ b) -------------------------------------------------------------
inline void correlate(float* y, const float* x, const float* w, const float* b, const Conv3dShape& g,
                      bool accumulate) {
  const index_t k = g.k, s = g.s, taps = k * k * k;
  Padded P;
  P.s = s;
  P.Dp = g.D + 2 * g.p;
  P.Hp = g.H + 2 * g.p;
  P.Wq = ceil_div(g.W + 2 * g.p, s);
  Tensor<float> xp = pad_split(x, g.N * g.Ci, g.D, g.H, g.W, g.p, g.p, g.p, P);
  Tensor<float> wp = pack_out_blocks(w, g.Co, g.Ci, taps);
  std::vector<index_t> ioff(taps), woff(taps);
  for (index_t kd = 0; kd < k; ++kd)
    for (index_t kh = 0; kh < k; ++kh)
      for (index_t kw = 0; kw < k; ++kw) {
        const index_t t = (kd * k + kh) * k + kw;
        ioff[t] = kd * P.plane() + kh * P.row() + (kw % s) * P.Wq + kw / s;
        woff[t] = t * kCB;
      }
  TileArgs a;
  a.Cred = g.Ci;
  a.in_cstride = P.chan();
  a.wstride = taps * kCB;
  a.out_cstride = g.Do * g.Ho * g.Wo;
  a.ioff[0] = ioff.data();
  a.woff[0] = woff.data();
  a.ntaps[0] = int(taps);
  a.accumulate = accumulate;

  const index_t nwv = ceil_div(g.Wo, kLanes), per_n = g.Do * g.Ho * nwv, nslots = g.N * per_n;
  const index_t ntiles = ceil_div(nslots, kR), ncb = ceil_div(g.Co, kCB);
  const float* xpd = xp.data();
  const float* wpd = wp.data();
  parallel_for(0, ntiles, 1, [&](index_t tb, index_t te) {
    Slot sl[kR];
    for (index_t tile = tb; tile < te; ++tile) {
      const index_t s0 = tile * kR;
      const int nsl = int(std::min<index_t>(kR, nslots - s0));
      for (int r = 0; r < nsl; ++r) {
        const index_t si = s0 + r, n = si / per_n, rem = si % per_n;
        const index_t od = rem / (g.Ho * nwv), oh = rem / nwv % g.Ho, wv = rem % nwv;
        sl[r].in = xpd + n * g.Ci * P.chan() + (s * od) * P.plane() + (s * oh) * P.row() + wv * kLanes;
        sl[r].out = y + ((n * g.Co * g.Do + od) * g.Ho + oh) * g.Wo + wv * kLanes;
        sl[r].n0 = int(std::min<index_t>(kLanes, g.Wo - wv * kLanes));
        sl[r].n1 = 0;
      }
      for (index_t cb = 0; cb < ncb; ++cb) {
        Slot sc[kR];
        for (int r = 0; r < nsl; ++r) sc[r] = sl[r], sc[r].out += cb * kCB * a.out_cstride;
        const int nc = int(std::min<index_t>(kCB, g.Co - cb * kCB));
        corr_tile_n<1>(nsl, a, sc, wpd + cb * g.Ci * a.wstride, b ? b + cb * kCB : nullptr, nc);
      }
    }
  });
}

// ---- transposed: dx (=|+=) conv3d^T(dy, w) (+ b) ---------------------------------------------------------
// Per axis, the phase e of dx index i = s*j + e uses taps t = r + s*m (m < M) reading dy[j + c - m], with
// r = (e + p) mod s and c = (e + p) div s.
struct AxisPhase {
  index_t r, c, M;
};
inline AxisPhase axis_phase(index_t e, const Conv3dShape& g) {
  AxisPhase a;
  a.r = (e + g.p) % g.s;
  a.c = (e + g.p) / g.s;
  a.M = a.r < g.k ? ceil_div(g.k - a.r, g.s) : 0;
  return a;
}

inline void transposed(float* dx, const float* dy, const float* w, const float* b, const Conv3dShape& g,
                       bool accumulate) {
  const index_t k = g.k, s = g.s, taps = k * k * k;
  // dy is read at j + c - m for j < ceil(size/s): pad it so that every such read is in the buffer.
  index_t lpad = 0, cmax = 0;
  for (index_t e = 0; e < s; ++e) {
    const AxisPhase a = axis_phase(e, g);
    lpad = std::max(lpad, a.M - 1 - a.c);
    cmax = std::max(cmax, a.c);
  }
  auto padded_len = [&](index_t in_len, index_t out_len, index_t round) {
    const index_t jmax = ceil_div(ceil_div(in_len, s), round) * round;  // j < jmax
    return lpad + std::max(out_len, jmax + cmax);
  };
  Padded P;
  P.s = 1;
  P.Dp = padded_len(g.D, g.Do, 1);
  P.Hp = padded_len(g.H, g.Ho, 1);
  P.Wq = padded_len(g.W, g.Wo, kLanes);
  Tensor<float> yp = pad_split(dy, g.N * g.Co, g.Do, g.Ho, g.Wo, lpad, lpad, lpad, P);
  Tensor<float> wp = pack_in_blocks(w, g.Co, g.Ci, taps);

  // Tap lists per (D phase, H phase, W phase).
  const int nph = int(s);  // W phases computed together (1 or 2)
  std::vector<std::vector<index_t>> ioff(s * s * s), woff(s * s * s);
  for (index_t ed = 0; ed < s; ++ed)
    for (index_t eh = 0; eh < s; ++eh)
      for (index_t ew = 0; ew < s; ++ew) {
        const AxisPhase pd = axis_phase(ed, g), ph = axis_phase(eh, g), pw = axis_phase(ew, g);
        auto& io = ioff[(ed * s + eh) * s + ew];
        auto& wo = woff[(ed * s + eh) * s + ew];
        for (index_t md = 0; md < pd.M; ++md)
          for (index_t mh = 0; mh < ph.M; ++mh)
            for (index_t mw = 0; mw < pw.M; ++mw) {
              io.push_back((pd.c - md) * P.plane() + (ph.c - mh) * P.row() + (pw.c - mw));
              wo.push_back((((pd.r + s * md) * k + (ph.r + s * mh)) * k + (pw.r + s * mw)) * kCB);
            }
      }
  const index_t in_vol = g.D * g.H * g.W;
  const index_t nwv = ceil_div(ceil_div(g.W, s), kLanes);  // vectors of j per dx row
  const index_t ncb = ceil_div(g.Ci, kCB);
  const float* ypd = yp.data();
  const float* wpd = wp.data();
  // Slots of one (ed, eh) class: (n, jd, jh, jv) with s*jd + ed < D and s*jh + eh < H.
  for (index_t ed = 0; ed < s; ++ed)
    for (index_t eh = 0; eh < s; ++eh) {
      const index_t Jd = g.D > ed ? ceil_div(g.D - ed, s) : 0, Jh = g.H > eh ? ceil_div(g.H - eh, s) : 0;
      const index_t per_n = Jd * Jh * nwv, nslots = g.N * per_n;
      if (nslots == 0) continue;
      TileArgs a;
      a.Cred = g.Co;
      a.in_cstride = P.chan();
      a.wstride = taps * kCB;
      a.out_cstride = in_vol;
      for (int q = 0; q < nph; ++q) {
        const auto& io = ioff[(ed * s + eh) * s + q];
        a.ioff[q] = io.data();
        a.woff[q] = woff[(ed * s + eh) * s + q].data();
        a.ntaps[q] = int(io.size());
      }
      a.accumulate = accumulate;
      const index_t ntiles = ceil_div(nslots, kR);
      parallel_for(0, ntiles, 1, [&](index_t tb, index_t te) {
        Slot sl[kR];
        for (index_t tile = tb; tile < te; ++tile) {
          const index_t s0 = tile * kR;
          const int nsl = int(std::min<index_t>(kR, nslots - s0));
          for (int r = 0; r < nsl; ++r) {
            const index_t si = s0 + r, n = si / per_n, rem = si % per_n;
            const index_t jd = rem / (Jh * nwv), jh = rem / nwv % Jh, jv = rem % nwv;
            const index_t id = s * jd + ed, ih = s * jh + eh, iw0 = s * jv * kLanes;
            sl[r].in = ypd + n * g.Co * P.chan() + (jd + lpad) * P.plane() + (jh + lpad) * P.row() +
                       jv * kLanes + lpad;
            sl[r].out = dx + ((n * g.Ci * g.D + id) * g.H + ih) * g.W + iw0;
            sl[r].n0 = int(std::clamp<index_t>(g.W - iw0, 0, kLanes));
            sl[r].n1 = int(std::clamp<index_t>(g.W - iw0 - kLanes, 0, kLanes));
          }
          for (index_t cb = 0; cb < ncb; ++cb) {
            Slot sc[kR];
            for (int r = 0; r < nsl; ++r) sc[r] = sl[r], sc[r].out += cb * kCB * in_vol;
            const int nc = int(std::min<index_t>(kCB, g.Ci - cb * kCB));
            const float* wb = wpd + cb * g.Co * a.wstride;
            const float* bb = b ? b + cb * kCB : nullptr;
            if (nph == 1) corr_tile_n<1>(nsl, a, sc, wb, bb, nc);
            else corr_tile_n<2>(nsl, a, sc, wb, bb, nc);
          }
        }
      });
    }
}

// ---- weight_grad: dw (Co,Ci,k,k,k) += sum_n,o dy[n,co,o] x[n,ci,s*o + t - p] ------------------------------
// Channels-last copy of dy: (N, Do*Ho*Wo, Cp) with Cp = Co rounded up to whole vectors, zeros beyond Co.
inline Tensor<float> channels_last(const float* src, index_t N, index_t C, index_t vol, index_t Cp) {
  Tensor<float> t(Shape{N * vol * Cp});
  float* dst = t.data();
  constexpr index_t kBlock = 64;
  const index_t nblk = ceil_div(vol, kBlock);
  parallel_for(0, N * nblk, 4, [&](index_t b, index_t e) {
    for (index_t i = b; i < e; ++i) {
      const index_t n = i / nblk, p0 = i % nblk * kBlock, np = std::min(kBlock, vol - p0);
      float* d = dst + (n * vol + p0) * Cp;
      for (index_t c = 0; c < C; ++c) {
        const float* sc = src + (n * C + c) * vol + p0;
        for (index_t j = 0; j < np; ++j) d[j * Cp + c] = sc[j];
      }
      for (index_t j = 0; j < np; ++j)
        for (index_t c = C; c < Cp; ++c) d[j * Cp + c] = 0.f;
    }
  });
  return t;
}

struct WgradArgs {
  index_t Wo = 0, Cp = 0;  // output row length, padded channel count of dyT (whole vectors)
  index_t xc = 0;          // channel stride of the padded x
  index_t Wq = 0;          // phase pitch of the padded x rows
  index_t k = 0;
};

// One register tile: acc[i][q][v] += x[ci0 + i][row, tap (kd, kh, kw0 + q)] * dyT[row][ow][c0 + v*kLanes ...]
// summed over every output position of a group of rows. part points at the partial gradient
// (k, k, Ci, k, Cp) at [kd][kh][ci0][0][0]; xrow0[r] + xoff is x at (ci0, kd, kh) for row r.
// kw0 is a multiple of S, so tap kw0 + q reads phase q mod S at column ow + kw0/S + q/S.
template <int CV, int CIB, int KW, int S>
void wgrad_tile(const WgradArgs& a, float* part, const float* const* xrow0, index_t xoff,
                const float* const* dyrow, int nrows, index_t kw0, index_t c0) {
  VecF acc[CIB][KW][CV];
  for (int i = 0; i < CIB; ++i)
    for (int q = 0; q < KW; ++q)
      for (int v = 0; v < CV; ++v) acc[i][q][v] = loadu(part + (i * a.k + kw0 + q) * a.Cp + c0 + v * kLanes);
  for (int rr = 0; rr < nrows; ++rr) {
    const float* d = dyrow[rr] + c0;
    const float* xs[CIB][S];
    for (int i = 0; i < CIB; ++i)
      for (int ph = 0; ph < S; ++ph) xs[i][ph] = xrow0[rr] + xoff + i * a.xc + ph * a.Wq + kw0 / S;
    for (index_t ow = 0; ow < a.Wo; ++ow) {
      VecF dv[CV];
      for (int v = 0; v < CV; ++v) dv[v] = load(d + ow * a.Cp + v * kLanes);
      for (int i = 0; i < CIB; ++i)
        for (int q = 0; q < KW; ++q) {
          const VecF xv = set1(xs[i][q % S][ow + q / S]);
          for (int v = 0; v < CV; ++v) acc[i][q][v] = fma(xv, dv[v], acc[i][q][v]);
        }
    }
  }
  for (int i = 0; i < CIB; ++i)
    for (int q = 0; q < KW; ++q)
      for (int v = 0; v < CV; ++v) storeu(part + (i * a.k + kw0 + q) * a.Cp + c0 + v * kLanes, acc[i][q][v]);
}

// All tiles of one (kd, kh, W-tap group) over a group of rows: blocks of CIB input channels (then single
// channels for the remainder), and within each, every block of CV vectors of output channels.
template <int CV, int KW, int S>
void wgrad_taps(const WgradArgs& a, index_t Ci, float* part_kk, const float* const* xrow0, index_t xoff,
                const float* const* dyrow, int nrows, index_t kw0) {
  constexpr int CIB = std::max(1, kAccBudget / (CV * KW));
  const index_t nv = a.Cp / kLanes, cstep = a.k * a.Cp;
  index_t ci = 0;
  for (; ci + CIB <= Ci; ci += CIB)
    for (index_t v0 = 0; v0 < nv; v0 += CV)
      wgrad_tile<CV, CIB, KW, S>(a, part_kk + ci * cstep, xrow0, xoff + ci * a.xc, dyrow, nrows, kw0, v0 * kLanes);
  for (; ci < Ci; ++ci)
    for (index_t v0 = 0; v0 < nv; v0 += CV)
      wgrad_tile<CV, 1, KW, S>(a, part_kk + ci * cstep, xrow0, xoff + ci * a.xc, dyrow, nrows, kw0, v0 * kLanes);
}

using WgradFn = void (*)(const WgradArgs&, index_t, float*, const float* const*, index_t, const float* const*,
                         int, index_t);
template <int CV, int S>
WgradFn wgrad_pick_kw(int kw) {
  switch (kw) {
    case 1: return &wgrad_taps<CV, 1, S>;
    case 2: return &wgrad_taps<CV, 2, S>;
    case 3: return &wgrad_taps<CV, 3, S>;
    case 4: return &wgrad_taps<CV, 4, S>;
    default: return &wgrad_taps<CV, 5, S>;
  }
}
template <int S>
WgradFn wgrad_pick(int cv, int kw) {
  switch (cv) {
    case 4: return wgrad_pick_kw<4, S>(kw);
    case 3: return wgrad_pick_kw<3, S>(kw);
    case 2: return wgrad_pick_kw<2, S>(kw);
    default: return wgrad_pick_kw<1, S>(kw);
  }
}

// dw (Co, Ci, k, k, k) += the weight gradient of correlate(x, w) given dy. Needs s in {1, 2}.
inline void weight_grad(float* dw, const float* dy, const float* x, const Conv3dShape& g) {
  const index_t k = g.k, s = g.s, Ci = g.Ci, Co = g.Co;
  Padded P;
  P.s = s;
  P.Dp = g.D + 2 * g.p;
  P.Hp = g.H + 2 * g.p;
  P.Wq = ceil_div(g.W + 2 * g.p, s);
  Tensor<float> xp = pad_split(x, g.N * Ci, g.D, g.H, g.W, g.p, g.p, g.p, P);
  const index_t vol = g.Do * g.Ho * g.Wo, Cp = ceil_div(Co, kLanes) * kLanes;
  Tensor<float> dyt = channels_last(dy, g.N, Co, vol, Cp);

  WgradArgs a;
  a.Wo = g.Wo;
  a.Cp = Cp;
  a.xc = P.chan();
  a.Wq = P.Wq;
  a.k = k;
  const index_t nv = Cp / kLanes;
  const int cv = nv % 4 == 0 ? 4 : nv % 3 == 0 ? 3 : nv % 2 == 0 ? 2 : 1;
  // W taps in groups of at most 5 (groups of 4 above that, so that every group starts at a multiple of s).
  std::vector<std::pair<index_t, int>> kw_groups;
  for (index_t kw0 = 0; kw0 < k; kw0 += (k <= 5 ? k : 4)) kw_groups.push_back({kw0, int(std::min<index_t>(k <= 5 ? k : 4, k - kw0))});

  const index_t nrows = g.N * g.Do * g.Ho, psize = k * k * Ci * k * Cp;
  const int nchunks = parallel_chunks(nrows, 1);
  Tensor<float> parts = Tensor<float>::zeros(Shape{index_t(nchunks) * psize});
  const index_t group = std::max<index_t>(1, 256 / std::max<index_t>(1, g.Wo));  // rows per pass over the taps
  const float* xpd = xp.data();
  const float* dyd = dyt.data();
  parallel_for_chunks(0, nrows, 1, [&](index_t rb, index_t re, int chunk) {
    float* part = parts.data() + chunk * psize;
    std::vector<const float*> xrow0(group), dyrow(group);
    for (index_t r0 = rb; r0 < re; r0 += group) {
      const int nr = int(std::min(group, re - r0));
      for (int rr = 0; rr < nr; ++rr) {
        const index_t row = r0 + rr, n = row / (g.Do * g.Ho), od = row / g.Ho % g.Do, oh = row % g.Ho;
        xrow0[rr] = xpd + n * Ci * P.chan() + (s * od) * P.plane() + (s * oh) * P.row();
        dyrow[rr] = dyd + row * g.Wo * Cp;
      }
      for (index_t kd = 0; kd < k; ++kd)
        for (index_t kh = 0; kh < k; ++kh) {
          float* part_kk = part + (kd * k + kh) * Ci * k * Cp;
          const index_t xoff = kd * P.plane() + kh * P.row();
          for (const auto& [kw0, kw] : kw_groups) {
            WgradFn fn = s == 1 ? wgrad_pick<1>(cv, kw) : wgrad_pick<2>(cv, kw);
            fn(a, Ci, part_kk, xrow0.data(), xoff, dyrow.data(), nr, kw0);
          }
        }
    }
  });
  // dw[co][ci][kd][kh][kw] += sum over chunks, in chunk order.
  const float* pd = parts.data();
  parallel_for(0, k * k * Ci, 8, [&](index_t b, index_t e) {
    for (index_t i = b; i < e; ++i) {
      const index_t kd = i / (k * Ci), kh = i / Ci % k, ci = i % Ci;
      for (index_t kw = 0; kw < k; ++kw) {
        const index_t t = (kd * k + kh) * k + kw;
        for (index_t co = 0; co < Co; ++co) {
          float acc = 0;
          for (int c = 0; c < nchunks; ++c) acc += pd[c * psize + (i * k + kw) * Cp + co];
          dw[(co * Ci + ci) * k * k * k + t] += acc;
        }
      }
    }
  });
}

// db (C) += sum over n and positions of dy (N, C, vol); one channel per task, a fixed order within it.
inline void bias_grad(float* db, const float* dy, index_t N, index_t C, index_t vol) {
  parallel_for(0, C, 1, [&](index_t b, index_t e) {
    for (index_t c = b; c < e; ++c) {
      double acc = 0;
      for (index_t n = 0; n < N; ++n) {
        const float* p = dy + (n * C + c) * vol;
        VecF v = zero();
        index_t i = 0;
        for (; i + kLanes <= vol; i += kLanes) v = add(v, loadu(p + i));
        float t = hsum(v);
        for (; i < vol; ++i) t += p[i];
        acc += t;
      }
      db[c] += float(acc);
    }
  });
}

// The conv3d geometry whose backward-data is the given conv_transpose3d (the adjoint pair).
inline Conv3dShape adjoint_conv(const Conv3dShape& t) {
  Conv3dShape c = t;
  c.Ci = t.Co, c.Co = t.Ci;
  c.D = t.Do, c.H = t.Ho, c.W = t.Wo;
  c.Do = t.D, c.Ho = t.H, c.Wo = t.W;
  return c;
}

}  // namespace conv_detail

// ---- the four entry points (same contracts as the reference kernels) ------------------------------------
// y (N,Co,Do,Ho,Wo) = conv3d(x (N,Ci,D,H,W), w (Co,Ci,k,k,k)) + b (Co, may be null); y is overwritten.
inline void conv3d_forward(float* y, const float* x, const float* w, const float* b, const Conv3dShape& g) {
  conv_detail::correlate(y, x, w, b, g, false);
}

// dx += d/dx, dw += d/dw, db += d/db (any may be null) from dy (N,Co,Do,Ho,Wo) and the saved x, w.
inline void conv3d_backward(float* dx, float* dw, float* db, const float* dy, const float* x, const float* w,
                            const Conv3dShape& g) {
  if (g.s > 2) {
    conv3d_backward_ref<float>(dx, dw, nullptr, dy, x, w, g);
  } else {
    if (dx) conv_detail::transposed(dx, dy, w, nullptr, g, true);
    if (dw) conv_detail::weight_grad(dw, dy, x, g);
  }
  if (db) conv_detail::bias_grad(db, dy, g.N, g.Co, g.Do * g.Ho * g.Wo);
}

// y (N,Co,Do,Ho,Wo) = conv_transpose3d(x (N,Ci,D,H,W), w (Ci,Co,k,k,k)) + b (Co, may be null).
inline void conv_transpose3d_forward(float* y, const float* x, const float* w, const float* b,
                                     const Conv3dShape& g) {
  if (g.s > 2) return conv_transpose3d_forward_ref<float>(y, x, w, b, g);
  conv_detail::transposed(y, x, w, b, conv_detail::adjoint_conv(g), false);
}

// dx (N,Ci,D,H,W) +=, dw (Ci,Co,k,k,k) +=, db (Co) += from dy (N,Co,Do,Ho,Wo) and the saved x, w.
inline void conv_transpose3d_backward(float* dx, float* dw, float* db, const float* dy, const float* x,
                                      const float* w, const Conv3dShape& g) {
  const Conv3dShape c = conv_detail::adjoint_conv(g);
  if (dx) conv_detail::correlate(dx, dy, w, nullptr, c, true);
  if (dw) {
    if (g.s > 2) conv_transpose3d_backward_ref<float>(nullptr, dw, nullptr, dy, x, w, g);
    else conv_detail::weight_grad(dw, x, dy, c);
  }
  if (db) conv_detail::bias_grad(db, dy, g.N, g.Co, g.Do * g.Ho * g.Wo);
}

}  // namespace marionette::cpu
