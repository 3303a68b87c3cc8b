// marionette/kernels/cpu/conv3d.hpp: fast float conv3d / conv_transpose3d, forward and backward.
//
// Three direct, register-blocked primitives, written against the SIMD vocabulary, do the work
// (g is a conv3d geometry: x (N,Ci,D,H,W) -> y (N,Co,Do,Ho,Wo), w (Co,Ci,k,k,k)), except for the 3^3
// stride-1 pad-1 convs with 16+ channels, which use Winograd F(2x2x2, 3x3x3) (conv3d_winograd.hpp) for
// the forward, the input gradient and (on the shapes where it measured faster) the weight gradient:
//
//   correlate   y = conv(x, w) (+ b, or += into y). The lanes of a vector are kLanes consecutive output
//               positions along W, so y is written in place in NCDHW. The input is first copied into a
//               zero-padded buffer whose rows are split into s phases along W (phase q holds the padded
//               columns q, q+s, ...), so that a stride-s output vector reads one contiguous input vector
//               per tap (x itself when there is nothing to pad or split). A tile holds kCB output channels
//               x kR vectors in registers; each (ci, tap) step loads kR input vectors, broadcasts kCB
//               weights and issues kCB*kR FMAs.
//   transposed  dx (+)= conv^T(dy, w), the adjoint of correlate in its input (conv3d's backward-data and
//               conv_transpose3d's forward). Polyphase: for dx index i = s*j + e on an axis, only taps
//               t = (e+p) mod s + s*m contribute, reading dy[j + (e+p) div s - m], so every phase is a
//               stride-1 correlation of zero-padded dy with a sub-kernel. The D and H phases of a dx row
//               pick its tap list (all four classes run inside one tile, sharing its dy rows); for s = 2
//               both W phases of a vector of j are computed in one tile, each dy vector loaded once for
//               the taps of both, and interleaved on the store (zip), so dx is again written in place.
//   weight_grad dw += sum over output positions of dy (x) x, an outer product per position: dy is
//               transposed to channels-last (N,Do,Ho,Wo,Co rounded up to whole vectors), a vector holds
//               kLanes output channels, and a tile of CIB input channels x KW W-taps x CV vectors stays in
//               registers over a group of output rows, broadcasting single floats of the zero-padded x.
//               Threads take contiguous ranges of rows and add into their own partial buffer; the partials
//               are summed in chunk order (deterministic for a fixed thread count). Pointwise convs with
//               few output channels use dot products over positions instead; stride-1 convs with
//               Co <= kLanes/4 vectorize over W, and with Co <= kLanes/2 put two output positions in one
//               vector (lanes 2c + j), so that no vector is half padding.
//
// conv3d backward-data and conv_transpose3d forward use `transposed`; conv_transpose3d backward-data uses
// `correlate`; both ops' weight gradients use `weight_grad` with the roles of x and dy swapped (the
// Winograd kernels take the same three roles: the entry points at the end pick one or the other).
// Scratch (padded copies, transposes, partials) are Tensor<float>s, so the caching allocator reuses them
// across steps. `transposed` and `weight_grad` handle strides 1 and 2; larger strides use the reference.
#pragma once
#include <algorithm>
#include <cstring>
#include <type_traits>
#include <vector>

#include "../../core/parallel.hpp"
#include "../../core/tensor.hpp"
#include "../reference/conv3d.hpp"
#include "../simd/vec.hpp"

namespace marionette::cpu {

namespace conv_detail {
using namespace simd;

// Register tile of `correlate`/`transposed`: kCB output channels x kR vectors (AVX2 has 16 registers,
// AVX-512 32). 4 x 6 measured best on Zen 5 among 4x6, 6x4, 8x3, 3x8, 5x5; kCB = 4 also divides every
// channel count of the model (24, 32, 48, 72, ...). Outputs with fewer than 4 channels use 1 x 2kR tiles.
constexpr int kCB = 4;
constexpr int kR = kLanes == 8 ? 3 : 6;
constexpr int kAccBudget = kLanes == 8 ? 12 : 24;  // accumulators for the weight-gradient tile
constexpr index_t kSlack = 4 * 64;             // floats after every padded buffer: vector over-reads

inline index_t ceil_div(index_t a, index_t b) { return (a + b - 1) / b; }

// parallel_for grain for items of `per_item` units of work each (a unit ~ one vector FMA or a few floats
// moved): a chunk gets at least kParallelWork units (some 10 us), below which fork and join cost more than
// the second thread saves (the hourglass layers at 2^3..8^3 are all small).
constexpr index_t kParallelWork = index_t(1) << 16;
inline index_t grain_for(index_t per_item) { return std::max<index_t>(1, kParallelWork / std::max<index_t>(1, per_item)); }

// ---- zero-padded, W-phase-split copies ----------------------------------------------------------------
// A (NC, D, H, W) tensor as (NC, Dp, Hp, s, Wq): element (dp, hp, q, j) is src[dp - ld][hp - lh][s*j + q - lw]
// or 0 outside the source. Row pitch s*Wq, so phase q of a row starts at q*Wq.
struct Padded {
  index_t Dp = 0, Hp = 0, Wq = 0, s = 1;
  index_t row() const { return s * Wq; }
  index_t plane() const { return Hp * row(); }
  index_t chan() const { return Dp * plane(); }
};

// The inverse of zip: (a, b) = (even lanes, odd lanes) of the 2*kLanes floats a:b. zip is the perfect
// shuffle x -> 2x mod (2L - 1) on 2L elements, of order log2(2L), so applying it log2(L) times inverts it.
inline void unzip(VecF& a, VecF& b) {
  for (int n = kLanes; n > 1; n /= 2) {
    const VecF lo = zip_lo(a, b), hi = zip_hi(a, b);
    a = lo, b = hi;
  }
}

// One source row of W floats into its two W phases, padded by lw on the left: d0/d1 (Wq floats each,
// zero where no source column lands) get column w at phase (w + lw) mod 2, index (w + lw) div 2.
inline void split_row2(float* d0, float* d1, const float* src, index_t W, index_t lw, index_t Wq) {
  std::fill(d0, d0 + Wq, 0.f);
  std::fill(d1, d1 + Wq, 0.f);
  float* de = lw % 2 == 0 ? d0 : d1;  // even columns 2m go to index m + lw/2
  float* dod = lw % 2 == 0 ? d1 : d0; // odd columns 2m+1 go to index m + (lw+1)/2
  const index_t je = lw / 2, jo = (lw + 1) / 2;
  index_t m = 0;
  for (; 2 * (m + kLanes) <= W && m + kLanes + jo <= Wq; m += kLanes) {
    VecF a = loadu(src + 2 * m), b = loadu(src + 2 * m + kLanes);
    unzip(a, b);
    storeu(de + je + m, a);
    storeu(dod + jo + m, b);
  }
  for (index_t w = 2 * m; w < W; ++w) {
    const index_t j = (w + lw) / 2;
    if (j < Wq) ((w + lw) % 2 == 0 ? d0 : d1)[j] = src[w];
  }
}

inline Tensor<float> pad_split(const float* src, index_t NC, index_t D, index_t H, index_t W, index_t ld,
                               index_t lh, index_t lw, const Padded& P) {
  Tensor<float> buf(Shape{NC * P.chan() + kSlack});
  float* dst = buf.data();
  const index_t row = P.row();
  parallel_for(0, NC * P.Dp, grain_for(P.plane() / 4), [&](index_t b, index_t e) {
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
        if (P.s == 2) {
          split_row2(drow, drow + P.Wq, srow, W, lw, P.Wq);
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

// What is the same for every tile of one class of slots: the taps, as offsets from a slot's input pointer and
// as tap indices into the packed weights of one reduction channel (CB consecutive floats per tap, where CB
// is the tile's channel count).
struct TileArgs {
  index_t Cred = 0;        // reduction channels
  index_t in_cstride = 0;  // between reduction channels in the padded input
  index_t out_cstride = 0;
  // One W phase (NPH = 1): taps (ioff[t], woff[t]).
  const index_t* ioff = nullptr;
  const index_t* woff = nullptr;
  int ntaps = 0;
  // Two W phases (NPH = 2): groups of taps that read the same input vector at goff[g]; gn[2g] taps of phase
  // 0 then gn[2g + 1] of phase 1, whose weight offsets follow one another in gw.
  const index_t* goff = nullptr;
  const int* gn = nullptr;
  const index_t* gw = nullptr;
  int ngroups = 0;
  // Two W phases with a compile-time W program (WProg2): rows at input offset roff[i] whose W taps have
  // their weights at tap rw[i] + kw.
  const index_t* roff = nullptr;
  const index_t* rw = nullptr;
  int nrows = 0;
};

inline void put(float* o, VecF v, int n, bool accumulate) {
  if (n <= 0) return;
  if (n == kLanes) {
    storeu(o, accumulate ? add(v, loadu(o)) : v);
  } else {
    store_partial(o, accumulate ? add(v, load_partial(o, n)) : v, n);
  }
}

// acc[b][r] += w[t][b] * in_r[t] over the taps of one reduction channel.
template <int R, int CB>
inline void tap_loop(VecF (&acc)[CB][R], const float* const (&in)[R], const float* wc, const index_t* io,
                     const index_t* wo, int nt) {
  for (int t = 0; t < nt; ++t) {
    const index_t off = io[t];
    const float* wt = wc + wo[t] * CB;
    VecF v[R];
    MARIONETTE_UNROLL
    for (int r = 0; r < R; ++r) v[r] = loadu(in[r] + off);
    MARIONETTE_UNROLL
    for (int b = 0; b < CB; ++b) {
      const VecF wb = set1(wt[b]);
      MARIONETTE_UNROLL
      for (int r = 0; r < R; ++r) acc[b][r] = fma(wb, v[r], acc[b][r]);
    }
  }
}

template <int R, int CB>
inline void fma_taps(VecF (&acc)[CB][R], const VecF (&v)[R], const float* wc, const index_t*& wo, int n) {
  for (int i = 0; i < n; ++i, ++wo) {
    const float* wt = wc + *wo * CB;
    MARIONETTE_UNROLL
    for (int b = 0; b < CB; ++b) {
      const VecF wb = set1(wt[b]);
      MARIONETTE_UNROLL
      for (int r = 0; r < R; ++r) acc[b][r] = fma(wb, v[r], acc[b][r]);
    }
  }
}

// The same for two W phases: each input vector is loaded once and feeds the taps of both phases that read it.
template <int R, int CB>
inline void group_loop(VecF (&acc)[2][CB][R], const float* const (&in)[R], const float* wc, const TileArgs& a) {
  const index_t* wo = a.gw;
  for (int g = 0; g < a.ngroups; ++g) {
    const index_t off = a.goff[g];
    VecF v[R];
    MARIONETTE_UNROLL
    for (int r = 0; r < R; ++r) v[r] = loadu(in[r] + off);
    fma_taps<R, CB>(acc[0], v, wc, wo, a.gn[2 * g]);
    fma_taps<R, CB>(acc[1], v, wc, wo, a.gn[2 * g + 1]);
  }
}

// The W taps of stride-2 polyphase with kernel K and padding PAD, known at compile time: phase e of
// dx[2j + e] uses tap t = r + 2m reading dy[j + c - m] (r = (e+PAD) mod 2, c = (e+PAD) div 2), i.e. the input
// at offset u = c - m. tap(e, u) is that tap or -1.
template <int K, int PAD>
struct WProg2 {
  static constexpr int r(int e) { return (e + PAD) % 2; }
  static constexpr int c(int e) { return (e + PAD) / 2; }
  static constexpr int M(int e) { return r(e) < K ? (K - r(e) + 1) / 2 : 0; }
  static constexpr int tap(int e, int u) { return c(e) - u >= 0 && c(e) - u < M(e) ? r(e) + 2 * (c(e) - u) : -1; }
  static constexpr int ulo = std::min(c(0) - M(0) + 1, c(1) - M(1) + 1);
  static constexpr int uhi = std::max(c(0), c(1));
};

template <class Prog, int U, int R, int CB>
inline void wprog_step(VecF (&acc)[2][CB][R], const float* const (&in)[R], index_t off, const float* wr) {
  constexpr int t0 = Prog::tap(0, U), t1 = Prog::tap(1, U);
  if constexpr (t0 >= 0 || t1 >= 0) {
    VecF v[R];
    MARIONETTE_UNROLL
    for (int r = 0; r < R; ++r) v[r] = loadu(in[r] + off + U);
    MARIONETTE_UNROLL
    for (int b = 0; b < CB; ++b) {
      if constexpr (t0 >= 0) {
        const VecF wb = set1(wr[t0 * CB + b]);
        MARIONETTE_UNROLL
        for (int r = 0; r < R; ++r) acc[0][b][r] = fma(wb, v[r], acc[0][b][r]);
      }
      if constexpr (t1 >= 0) {
        const VecF wb = set1(wr[t1 * CB + b]);
        MARIONETTE_UNROLL
        for (int r = 0; r < R; ++r) acc[1][b][r] = fma(wb, v[r], acc[1][b][r]);
      }
    }
  }
  if constexpr (U < Prog::uhi) wprog_step<Prog, U + 1, R, CB>(acc, in, off, wr);
}

// The taps of one reduction channel for both W phases, branch-free: rows from the list, W from Prog.
template <class Prog, int R, int CB>
inline void wprog_loop(VecF (&acc)[2][CB][R], const float* const (&in)[R], const float* wc, const TileArgs& a) {
  for (int i = 0; i < a.nrows; ++i) wprog_step<Prog, Prog::ulo, R, CB>(acc, in, a.roff[i], wc + a.rw[i] * CB);
}

// One register tile over all reduction channels: CB output channels (ncb of them real; the packed
// weights of the others are zero) x R vectors x NPH W phases, weights w (Cred, taps, CB). accumulate:
// out += result, else out = result + bias (bias may be null).
template <int R, int NPH, class Prog, int CB>
void corr_tile(const TileArgs& a, const Slot* sl, const float* w, index_t wstride, const float* bias, int ncb,
               bool accumulate) {
  VecF acc[NPH][CB][R];
  MARIONETTE_UNROLL
  for (int ph = 0; ph < NPH; ++ph)
    MARIONETTE_UNROLL
    for (int b = 0; b < CB; ++b) {
      const VecF init = (!accumulate && bias && b < ncb) ? set1(bias[b]) : zero();
      MARIONETTE_UNROLL
      for (int r = 0; r < R; ++r) acc[ph][b][r] = init;
    }
  const float* in[R];
  MARIONETTE_UNROLL
  for (int r = 0; r < R; ++r) in[r] = sl[r].in;
  for (index_t c = 0; c < a.Cred; ++c) {
    const float* wc = w + c * wstride;
    if constexpr (NPH == 1) tap_loop<R, CB>(acc[0], in, wc, a.ioff, a.woff, a.ntaps);
    else if constexpr (std::is_void_v<Prog>) group_loop<R, CB>(acc, in, wc, a);
    else wprog_loop<Prog, R, CB>(acc, in, wc, a);
    MARIONETTE_UNROLL
    for (int r = 0; r < R; ++r) in[r] += a.in_cstride;
  }
  for (int b = 0; b < ncb; ++b)
    MARIONETTE_UNROLL
    for (int r = 0; r < R; ++r) {
      float* o = sl[r].out + b * a.out_cstride;
      if constexpr (NPH == 1) {
        put(o, acc[0][b][r], sl[r].n0, accumulate);
      } else {
        put(o, zip_lo(acc[0][b][r], acc[1][b][r]), sl[r].n0, accumulate);
        put(o + kLanes, zip_hi(acc[0][b][r], acc[1][b][r]), sl[r].n1, accumulate);
      }
    }
}

// Vectors per tile: kR for kCB channels and one W phase; 2kR for one channel; two phases hold two
// accumulators per vector.
template <int NPH, int CB>
constexpr int tile_vectors() {
  return (CB == 1 ? 2 * kR : kR) / NPH;
}

template <int NPH, class Prog, int CB, int R = tile_vectors<NPH, CB>()>
void corr_tile_n(int n, const TileArgs& a, const Slot* sl, const float* w, index_t wstride, const float* bias,
                 int ncb, bool accumulate) {
  if constexpr (R > 1) {
    if (n < R) return corr_tile_n<NPH, Prog, CB, R - 1>(n, a, sl, w, wstride, bias, ncb, accumulate);
  }
  corr_tile<R, NPH, Prog, CB>(a, sl, w, wstride, bias, ncb, accumulate);
}

// Packs w (Co, Ci, taps) into blocks of CB channels along axis `blocked` (0: output channels, for
// correlate; 1: input channels, for transposed): (ceil(C/CB), other channels, taps, CB), zeros for the
// missing channels of the last block, so that the CB weights a tile broadcasts for one tap are adjacent.
template <int CB>
Tensor<float> pack_blocks(const float* w, index_t Co, index_t Ci, index_t taps, int blocked) {
  const index_t C = blocked == 0 ? Co : Ci, O = blocked == 0 ? Ci : Co, nb = ceil_div(C, CB);
  Tensor<float> p(Shape{nb * O * taps * CB});
  float* d = p.data();
  parallel_for(0, nb * O, grain_for(taps * CB), [&](index_t b, index_t e) {
    for (index_t i = b; i < e; ++i) {
      const index_t blk = i / O, o = i % O;
      float* di = d + i * taps * CB;
      MARIONETTE_UNROLL
      for (int q = 0; q < CB; ++q) {
        const index_t c = blk * CB + q;
        const index_t co = blocked == 0 ? c : o, ci = blocked == 0 ? o : c;
        if (c >= C) {
          for (index_t t = 0; t < taps; ++t) di[t * CB + q] = 0.f;
        } else {
          const float* src = w + (co * Ci + ci) * taps;
          for (index_t t = 0; t < taps; ++t) di[t * CB + q] = src[t];
        }
      }
    }
  });
  return p;
}

// Every tile of one call: tiles of tile_vectors() consecutive slots run in parallel. A call may have
// several classes of output rows (the D and H phases of `transposed`) that read the same input rows with
// different taps: slot_of(cls, i, slot) fills slot i of class cls and says whether it exists. Each tile runs
// every class and every block of CB output channels, so that they reuse the tile's input rows from cache
// (splitting the reduction into L1-sized channel groups measured slower: the accumulators are then loaded
// and stored once per group). w (Co, Ci, taps) is packed here, blocked along axis `blocked` (the output
// channels of the call, nout of them); bias (nout) may be null.
template <int NPH, class Prog, int CB, class SlotOf>
void run_tiles_cb(const TileArgs* cls, int ncls, index_t nslots, const SlotOf& slot_of, index_t nout,
                  const float* w, index_t Co, index_t Ci, index_t taps, int blocked, const float* bias,
                  bool accumulate) {
  constexpr int R = tile_vectors<NPH, CB>();
  constexpr int kMaxClasses = 4;
  const Tensor<float> packed = pack_blocks<CB>(w, Co, Ci, taps, blocked);
  const float* wp = packed.data();
  const index_t ntiles = ceil_div(nslots, R), nblk = ceil_div(nout, CB), Cred = cls[0].Cred;
  const index_t wstride = taps * CB, out_cstride = cls[0].out_cstride;
  index_t ctaps = 0;
  for (int c = 0; c < ncls; ++c) ctaps += cls[c].ntaps + cls[c].ngroups + cls[c].nrows * 2;
  parallel_for(0, ntiles, grain_for(nblk * Cred * ctaps * CB * R / ncls), [&](index_t tb, index_t te) {
    Slot sl[kMaxClasses][R], sc[R];
    int nsl[kMaxClasses];
    for (index_t tile = tb; tile < te; ++tile) {
      const index_t s0 = tile * R, s1 = std::min(nslots, s0 + R);
      for (int c = 0; c < ncls; ++c) {
        nsl[c] = 0;
        for (index_t si = s0; si < s1; ++si)
          if (slot_of(c, si, sl[c][nsl[c]])) ++nsl[c];
      }
      for (int c = 0; c < ncls; ++c) {
        if (nsl[c] == 0) continue;
        for (index_t blk = 0; blk < nblk; ++blk) {
          for (int r = 0; r < nsl[c]; ++r) sc[r] = sl[c][r], sc[r].out += blk * CB * out_cstride;
          const int nc = int(std::min<index_t>(CB, nout - blk * CB));
          corr_tile_n<NPH, Prog, CB>(nsl[c], cls[c], sc, wp + blk * Cred * wstride, wstride,
                                     bias ? bias + blk * CB : nullptr, nc, accumulate);
        }
      }
    }
  });
}

template <int NPH, class Prog, class SlotOf>
void run_tiles(const TileArgs* cls, int ncls, index_t nslots, const SlotOf& slot_of, index_t nout,
               const float* w, index_t Co, index_t Ci, index_t taps, int blocked, const float* bias,
               bool accumulate) {
  if (nout < kCB)
    run_tiles_cb<NPH, Prog, 1>(cls, ncls, nslots, slot_of, nout, w, Co, Ci, taps, blocked, bias, accumulate);
  else
    run_tiles_cb<NPH, Prog, kCB>(cls, ncls, nslots, slot_of, nout, w, Co, Ci, taps, blocked, bias, accumulate);
}

// ---- k2 s2 p0 on small volumes, channels-last ---------------------------------------------------------
// Pool (conv k2 s2) and Up (conv_transpose k2 s2) layers of the hourglass run at 2^3..16^3, where a vector of
// output W positions would be mostly empty. A k2 s2 p0 conv is a GEMM over (input channel, tap) pairs,
// j = ci*8 + (td*4 + th*2 + tw), and the weights (Co, Ci*8) are already its matrix: so the vectors here run
// along j (or along output channels), the volume is gathered position-major, and nothing is padded or
// packed. Used when the big side is exactly twice the small side and the small side's rows are shorter
// than a vector.
inline bool k2_small(const Conv3dShape& c) {
  return c.k == 2 && c.s == 2 && c.p == 0 && c.D == 2 * c.Do && c.H == 2 * c.Ho && c.W == 2 * c.Wo &&
         c.Wo < kLanes;
}

// Offset of tap t = td*4 + th*2 + tw of output position o = (od, oh, ow) in one (D, H, W) channel.
inline index_t k2_offset(const Conv3dShape& c, index_t o, int t) {
  const index_t od = o / (c.Ho * c.Wo), oh = o / c.Wo % c.Ho, ow = o % c.Wo;
  return ((2 * od + t / 4) * c.H + 2 * oh + t / 2 % 2) * c.W + 2 * ow + t % 2;
}

// G[n*vs + o][ci*8 + t] = x[n][ci][2o + t] for x (N, Ci, D, H, W), vs = Do*Ho*Wo.
inline Tensor<float> k2_gather(const float* x, const Conv3dShape& c) {
  const index_t vs = c.Do * c.Ho * c.Wo, J = c.Ci * 8, vb = c.D * c.H * c.W;
  Tensor<float> G(Shape{c.N * vs * J});
  float* gd = G.data();
  parallel_for(0, c.N * c.Ci, grain_for(8 * vs), [&](index_t b, index_t e) {
    for (index_t nc = b; nc < e; ++nc) {
      const index_t n = nc / c.Ci, ci = nc % c.Ci;
      const float* src = x + nc * vb;
      for (index_t o = 0; o < vs; ++o)
        for (int t = 0; t < 8; ++t) gd[(n * vs + o) * J + ci * 8 + t] = src[k2_offset(c, o, t)];
    }
  });
  return G;
}

// y[n][co][o] (=|+=) b[co] + sum_j w[co][j] G[n*vs + o][j]: tiles of kCB channels x kR positions, vectors
// along j, one horizontal sum per output. Rows beyond the last channel or position repeat the last one and
// are not stored.
inline void k2_dot(float* y, const float* w, const float* G, const float* b, const Conv3dShape& c, bool accumulate) {
  const index_t vs = c.Do * c.Ho * c.Wo, J = c.Ci * 8, npos = c.N * vs;
  const index_t ncb = ceil_div(c.Co, kCB), npb = ceil_div(npos, kR);
  parallel_for(0, ncb * npb, grain_for(kCB * kR * J / kLanes), [&](index_t tb, index_t te) {
    for (index_t tile = tb; tile < te; ++tile) {
      const index_t co0 = tile / npb * kCB, p0 = tile % npb * kR;
      const float* wr[kCB];
      const float* gr[kR];
      MARIONETTE_UNROLL
      for (int q = 0; q < kCB; ++q) wr[q] = w + std::min(co0 + q, c.Co - 1) * J;
      MARIONETTE_UNROLL
      for (int r = 0; r < kR; ++r) gr[r] = G + std::min(p0 + r, npos - 1) * J;
      VecF acc[kCB][kR];
      for (auto& row : acc)
        for (auto& v : row) v = zero();
      for (index_t j = 0; j < J; j += kLanes) {
        const int n = int(std::min<index_t>(kLanes, J - j));
        VecF wv[kCB];
        MARIONETTE_UNROLL
        for (int q = 0; q < kCB; ++q) wv[q] = n == kLanes ? loadu(wr[q] + j) : load_partial(wr[q] + j, n);
        MARIONETTE_UNROLL
        for (int r = 0; r < kR; ++r) {
          const VecF gv = n == kLanes ? loadu(gr[r] + j) : load_partial(gr[r] + j, n);
          MARIONETTE_UNROLL
          for (int q = 0; q < kCB; ++q) acc[q][r] = fma(wv[q], gv, acc[q][r]);
        }
      }
      for (int q = 0; q < kCB && co0 + q < c.Co; ++q)
        for (int r = 0; r < kR && p0 + r < npos; ++r) {
          const index_t pos = p0 + r, n = pos / vs, o = pos % vs;
          float& out = y[(n * c.Co + co0 + q) * vs + o];
          const float v = hsum(acc[q][r]);
          out = accumulate ? out + v : v + (b ? b[co0 + q] : 0.f);
        }
    }
  });
}

// dx[n][ci][2o + t] (=|+=) b[ci] + sum_co dy[n][co][o] w[co][ci*8 + t]: tiles of kCB positions x kR vectors
// along j, reduced over co, then scattered to the 8 taps of each position.
inline void k2_scatter(float* dx, const float* w, const float* dy, const float* b, const Conv3dShape& c,
                       bool accumulate) {
  constexpr int kP = kCB, kV = kR;
  const index_t vs = c.Do * c.Ho * c.Wo, J = c.Ci * 8, npos = c.N * vs, vb = c.D * c.H * c.W;
  const index_t npb = ceil_div(npos, kP), njb = ceil_div(J, kV * kLanes);
  parallel_for(0, npb * njb, grain_for(kP * kV * c.Co), [&](index_t tb, index_t te) {
    alignas(64) float tmp[kP][kV * kLanes];
    for (index_t tile = tb; tile < te; ++tile) {
      const index_t p0 = tile / njb * kP, j0 = tile % njb * kV * kLanes;
      const float* dr[kP];
      MARIONETTE_UNROLL
      for (int q = 0; q < kP; ++q) {
        const index_t pos = std::min(p0 + q, npos - 1);
        dr[q] = dy + (pos / vs * c.Co) * vs + pos % vs;
      }
      VecF acc[kP][kV];
      for (auto& row : acc)
        for (auto& v : row) v = zero();
      for (index_t co = 0; co < c.Co; ++co) {
        VecF wv[kV];
        MARIONETTE_UNROLL
        for (int v = 0; v < kV; ++v) {
          const index_t j = j0 + v * kLanes;
          const int n = int(std::clamp<index_t>(J - j, 0, kLanes));
          wv[v] = n == kLanes ? loadu(w + co * J + j) : load_partial(w + co * J + j, n);
        }
        MARIONETTE_UNROLL
        for (int q = 0; q < kP; ++q) {
          const VecF xv = set1(dr[q][co * vs]);
          MARIONETTE_UNROLL
          for (int v = 0; v < kV; ++v) acc[q][v] = fma(xv, wv[v], acc[q][v]);
        }
      }
      MARIONETTE_UNROLL
      for (int q = 0; q < kP; ++q)
        MARIONETTE_UNROLL
        for (int v = 0; v < kV; ++v) store(tmp[q] + v * kLanes, acc[q][v]);
      for (int q = 0; q < kP && p0 + q < npos; ++q) {
        const index_t pos = p0 + q, n = pos / vs, o = pos % vs;
        for (index_t jj = j0; jj < std::min(J, j0 + kV * kLanes); ++jj) {
          const index_t ci = jj / 8;
          float& out = dx[(n * c.Ci + ci) * vb + k2_offset(c, o, int(jj % 8))];
          const float v = tmp[q][jj - j0];
          out = accumulate ? out + v : v + (b ? b[ci] : 0.f);
        }
      }
    }
  });
}

// dw[co][j] += sum_{n,o} dy[n][co][o] G[n*vs + o][j]: tiles of kCB output channels x kR vectors along j,
// each owned by one thread (no partials), positions in order.
inline void k2_wgrad(float* dw, const float* dy, const float* G, const Conv3dShape& c) {
  const index_t vs = c.Do * c.Ho * c.Wo, J = c.Ci * 8, npos = c.N * vs;
  const index_t ncb = ceil_div(c.Co, kCB), njb = ceil_div(J, kR * kLanes);
  parallel_for(0, ncb * njb, grain_for(kCB * kR * npos), [&](index_t tb, index_t te) {
    for (index_t tile = tb; tile < te; ++tile) {
      const index_t co0 = tile / njb * kCB, j0 = tile % njb * kR * kLanes;
      int nj[kR];
      MARIONETTE_UNROLL
      for (int v = 0; v < kR; ++v) nj[v] = int(std::clamp<index_t>(J - j0 - v * kLanes, 0, kLanes));
      VecF acc[kCB][kR];
      for (auto& row : acc)
        for (auto& v : row) v = zero();
      for (index_t pos = 0; pos < npos; ++pos) {
        const index_t n = pos / vs, o = pos % vs;
        const float* g = G + pos * J + j0;
        VecF gv[kR];
        MARIONETTE_UNROLL
        for (int v = 0; v < kR; ++v) gv[v] = nj[v] == kLanes ? loadu(g + v * kLanes) : load_partial(g + v * kLanes, nj[v]);
        MARIONETTE_UNROLL
        for (int q = 0; q < kCB; ++q) {
          const VecF xv = set1(dy[(n * c.Co + std::min(co0 + q, c.Co - 1)) * vs + o]);
          MARIONETTE_UNROLL
          for (int v = 0; v < kR; ++v) acc[q][v] = fma(xv, gv[v], acc[q][v]);
        }
      }
      for (int q = 0; q < kCB && co0 + q < c.Co; ++q)
        MARIONETTE_UNROLL
        for (int v = 0; v < kR; ++v) {
          if (nj[v] == 0) continue;
          float* d = dw + (co0 + q) * J + j0 + v * kLanes;
          if (nj[v] == kLanes) storeu(d, add(acc[q][v], loadu(d)));
          else store_partial(d, add(acc[q][v], load_partial(d, nj[v])), nj[v]);
        }
    }
  });
}

// A pointwise conv (k = 1, s = 1, p = 0) seen as one over a single row holding the whole volume: longer
// rows, fewer partial vectors.
inline Conv3dShape flatten_pointwise(const Conv3dShape& g) {
  if (g.k != 1 || g.s != 1 || g.p != 0) return g;
  Conv3dShape f = g;
  f.D = f.H = f.Do = f.Ho = 1;
  f.W = f.Wo = g.D * g.H * g.W;
  return f;
}

// ---- correlate: y (=|+=) conv3d(x, w) (+ b) -------------------------------------------------------------
inline void correlate(float* y, const float* x, const float* w, const float* b, const Conv3dShape& g0,
                      bool accumulate) {
  if (k2_small(g0)) return k2_dot(y, w, k2_gather(x, g0).data(), b, g0, accumulate);
  const Conv3dShape g = flatten_pointwise(g0);
  const index_t k = g.k, s = g.s, taps = k * k * k;
  Padded P;
  P.s = s;
  P.Dp = g.D + 2 * g.p;
  P.Hp = g.H + 2 * g.p;
  P.Wq = ceil_div(g.W + 2 * g.p, s);
  // Without padding or stride, x itself has the padded layout; if the output rows are whole vectors no
  // load reads past the end of a row either, so no copy is needed.
  const bool direct = g.p == 0 && s == 1 && g.Wo % kLanes == 0;
  Tensor<float> xp = direct ? Tensor<float>() : pad_split(x, g.N * g.Ci, g.D, g.H, g.W, g.p, g.p, g.p, P);
  const float* xpd = direct ? x : xp.data();
  std::vector<index_t> ioff(taps), woff(taps);
  for (index_t kd = 0; kd < k; ++kd)
    for (index_t kh = 0; kh < k; ++kh)
      for (index_t kw = 0; kw < k; ++kw) {
        const index_t t = (kd * k + kh) * k + kw;
        ioff[t] = kd * P.plane() + kh * P.row() + (kw % s) * P.Wq + kw / s;
        woff[t] = t;
      }
  TileArgs a;
  a.Cred = g.Ci;
  a.in_cstride = P.chan();
  a.out_cstride = g.Do * g.Ho * g.Wo;
  a.ioff = ioff.data();
  a.woff = woff.data();
  a.ntaps = int(taps);

  const index_t nwv = ceil_div(g.Wo, kLanes), per_n = g.Do * g.Ho * nwv;
  auto slot_of = [&](int, index_t si, Slot& sl) {
    const index_t n = si / per_n, rem = si % per_n;
    const index_t od = rem / (g.Ho * nwv), oh = rem / nwv % g.Ho, wv = rem % nwv;
    sl.in = xpd + n * g.Ci * P.chan() + (s * od) * P.plane() + (s * oh) * P.row() + wv * kLanes;
    sl.out = y + ((n * g.Co * g.Do + od) * g.Ho + oh) * g.Wo + wv * kLanes;
    sl.n0 = int(std::min<index_t>(kLanes, g.Wo - wv * kLanes));
    sl.n1 = 0;
    return true;
  };
  run_tiles<1, void>(&a, 1, g.N * per_n, slot_of, g.Co, w, g.Co, g.Ci, taps, 0, b, accumulate);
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

inline void transposed(float* dx, const float* dy, const float* w, const float* b, const Conv3dShape& g0,
                       bool accumulate) {
  if (k2_small(g0)) return k2_scatter(dx, w, dy, b, g0, accumulate);
  const Conv3dShape g = flatten_pointwise(g0);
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
  // As in correlate: dy itself when it needs no padding and its rows are whole vectors.
  const bool direct = lpad == 0 && P.Dp == g.Do && P.Hp == g.Ho && P.Wq == g.Wo && g.Wo % kLanes == 0;
  Tensor<float> yp = direct ? Tensor<float>() : pad_split(dy, g.N * g.Co, g.Do, g.Ho, g.Wo, lpad, lpad, lpad, P);
  const float* ypd = direct ? dy : yp.data();

  // Per (D phase, H phase) class, the taps of every W phase: (input offset, weight offset) with the input
  // offsets ascending (m descending: the order the forward reads in). s = 2 computes both W phases in one
  // tile, grouped by input offset.
  struct ClassTaps {
    std::vector<index_t> ioff, woff;  // s = 1
    std::vector<index_t> goff, gw;    // s = 2, runtime W groups
    std::vector<int> gn;
    std::vector<index_t> roff, rw;    // s = 2, rows for a compile-time W program
  };
  std::vector<ClassTaps> cls(s * s);
  for (index_t ed = 0; ed < s; ++ed)
    for (index_t eh = 0; eh < s; ++eh) {
      const AxisPhase pd = axis_phase(ed, g), ph = axis_phase(eh, g);
      ClassTaps& ct = cls[ed * s + eh];
      for (index_t md = pd.M - 1; md >= 0; --md)
        for (index_t mh = ph.M - 1; mh >= 0; --mh) {
          const index_t row_off = (pd.c - md) * P.plane() + (ph.c - mh) * P.row();
          const index_t wrow = ((pd.r + s * md) * k + (ph.r + s * mh)) * k;
          ct.roff.push_back(row_off);
          ct.rw.push_back(wrow);
          // u = c - m per W phase; group the taps of all phases by u.
          index_t ulo = 0, uhi = -1;
          for (index_t e = 0; e < s; ++e) {
            const AxisPhase pw = axis_phase(e, g);
            if (pw.M == 0) continue;
            ulo = uhi < ulo ? pw.c - (pw.M - 1) : std::min(ulo, pw.c - (pw.M - 1));
            uhi = std::max(uhi, pw.c);
          }
          for (index_t u = ulo; u <= uhi; ++u) {
            int n[2] = {0, 0};
            std::vector<index_t> wl;
            for (index_t e = 0; e < s; ++e) {
              const AxisPhase pw = axis_phase(e, g);
              const index_t mw = pw.c - u;
              if (mw < 0 || mw >= pw.M) continue;
              const index_t wo = wrow + pw.r + s * mw;
              if (s == 1) {
                ct.ioff.push_back(row_off + u);
                ct.woff.push_back(wo);
              } else {
                wl.push_back(wo);
                ++n[e];
              }
            }
            if (s == 2 && !wl.empty()) {
              ct.goff.push_back(row_off + u);
              ct.gn.push_back(n[0]);
              ct.gn.push_back(n[1]);
              ct.gw.insert(ct.gw.end(), wl.begin(), wl.end());
            }
          }
        }
    }
  const index_t in_vol = g.D * g.H * g.W;
  const index_t nwv = ceil_div(ceil_div(g.W, s), kLanes);  // vectors of j per dx row
  // Slots (n, jd, jh, jv) over j < ceil(size / s); in class (ed, eh) a slot exists if s*jd + ed < D and
  // s*jh + eh < H.
  const index_t Jd = ceil_div(g.D, s), Jh = ceil_div(g.H, s), per_n = Jd * Jh * nwv;
  TileArgs args[4];
  for (index_t c = 0; c < s * s; ++c) {
    TileArgs& a = args[c];
    a.Cred = g.Co;
    a.in_cstride = P.chan();
    a.out_cstride = in_vol;
    const ClassTaps& ct = cls[c];
    a.ioff = ct.ioff.data();
    a.woff = ct.woff.data();
    a.ntaps = int(ct.ioff.size());
    a.goff = ct.goff.data();
    a.gn = ct.gn.data();
    a.gw = ct.gw.data();
    a.ngroups = int(ct.goff.size());
    a.roff = ct.roff.data();
    a.rw = ct.rw.data();
    a.nrows = int(ct.roff.size());
  }
  auto slot_of = [&](int c, index_t si, Slot& sl) {
    const index_t ed = c / s, eh = c % s;
    const index_t n = si / per_n, rem = si % per_n;
    const index_t jd = rem / (Jh * nwv), jh = rem / nwv % Jh, jv = rem % nwv;
    const index_t id = s * jd + ed, ih = s * jh + eh, iw0 = s * jv * kLanes;
    if (id >= g.D || ih >= g.H) return false;
    sl.in = ypd + n * g.Co * P.chan() + (jd + lpad) * P.plane() + (jh + lpad) * P.row() + jv * kLanes + lpad;
    sl.out = dx + ((n * g.Ci * g.D + id) * g.H + ih) * g.W + iw0;
    sl.n0 = int(std::clamp<index_t>(g.W - iw0, 0, kLanes));
    sl.n1 = int(std::clamp<index_t>(g.W - iw0 - kLanes, 0, kLanes));
    return true;
  };
  auto run = [&](auto prog) {
    using Prog = typename decltype(prog)::type;
    run_tiles<2, Prog>(args, 4, g.N * per_n, slot_of, g.Ci, w, g.Co, g.Ci, taps, 1, b, accumulate);
  };
  if (s == 1) run_tiles<1, void>(args, 1, g.N * per_n, slot_of, g.Ci, w, g.Co, g.Ci, taps, 1, b, accumulate);
  else if (k == 2 && g.p == 0) run(std::common_type<WProg2<2, 0>>{});
  else if (k == 3 && g.p == 1) run(std::common_type<WProg2<3, 1>>{});
  else if (k == 4 && g.p == 1) run(std::common_type<WProg2<4, 1>>{});
  else run(std::common_type<void>{});
}

// ---- weight_grad: dw (Co,Ci,k,k,k) += sum_n,o dy[n,co,o] x[n,ci,s*o + t - p] ------------------------------
// Transposes the kLanes x kLanes block held in r (row i = r[i]): log2(kLanes) rounds of
// r'[2i] = zip_lo(r[i], r[i + L/2]), r'[2i+1] = zip_hi(r[i], r[i + L/2]).
inline void transpose_block(VecF (&r)[kLanes]) {
  for (int n = kLanes; n > 1; n /= 2) {
    VecF t[kLanes];
    MARIONETTE_UNROLL
    for (int i = 0; i < kLanes / 2; ++i) {
      t[2 * i] = zip_lo(r[i], r[i + kLanes / 2]);
      t[2 * i + 1] = zip_hi(r[i], r[i + kLanes / 2]);
    }
    MARIONETTE_UNROLL
    for (int i = 0; i < kLanes; ++i) r[i] = t[i];
  }
}

// Channels-last copy of dy: (N, Do*Ho*Wo, Cp) with Cp = Co rounded up to whole vectors, zeros beyond Co.
// Blocks of kLanes positions x kLanes channels are transposed in registers.
inline Tensor<float> channels_last(const float* src, index_t N, index_t C, index_t vol, index_t Cp) {
  Tensor<float> t(Shape{N * vol * Cp});
  float* dst = t.data();
  constexpr index_t kSpan = 4 * kLanes;  // positions per task: 4 consecutive vectors of every channel row
  const index_t nblk = ceil_div(vol, kSpan);
  parallel_for(0, N * nblk, grain_for(kSpan * Cp / 4), [&](index_t b, index_t e) {
    for (index_t i = b; i < e; ++i) {
      const index_t n = i / nblk, pb = i % nblk * kSpan, pe = std::min(vol, pb + kSpan);
      for (index_t c0 = 0; c0 < Cp; c0 += kLanes)
        for (index_t p0 = pb; p0 < pe; p0 += kLanes) {
          const index_t np = std::min<index_t>(kLanes, pe - p0);
          const float* sn = src + n * C * vol + p0;
          VecF r[kLanes];
          MARIONETTE_UNROLL
          for (int q = 0; q < kLanes; ++q) {
            const index_t c = c0 + q;
            r[q] = c >= C ? zero() : np == kLanes ? loadu(sn + c * vol) : load_partial(sn + c * vol, int(np));
          }
          transpose_block(r);
          float* d = dst + (n * vol + p0) * Cp + c0;
          for (index_t j = 0; j < np; ++j) store(d + j * Cp, r[j]);
        }
    }
  });
  return t;
}

struct WgradArgs {
  index_t Wo = 0, Cp = 0;  // output row length, padded channel count of dyT (whole vectors)
  index_t xc = 0, xrow = 0;  // channel and row strides of the padded x
  index_t Ci = 0, k = 0;
};

// One register tile: acc[i][q][v] += x[ci][row + kh, column s*ow + kw0 + q] * dyT[row][ow][c0 + v*kLanes ...]
// summed over every output position of a group of rows, for the CIB (kh, ci) pairs f = f0 + i with
// f = kh*Ci + ci (blocking over pairs rather than channels keeps the tile full when Ci is small).
// part points at the partial gradient (k, k, Ci, k, Cp) at [kd][0][0][0][0], where pair f's entries start
// at f*k*Cp; xrow0[r] + xoff is the zero-padded x of output row r at (ci 0, kd, kh 0).
// Pairs (P, stride 1, Co <= kLanes / 2, so CV = 1 and half of every dyT vector is padding): one vector holds
// two output positions 2m + j, lane 2c + j = zip_lo(dyT[2m], dyT[2m + 1]), times broadcast2 of the two x
// columns 2m + q, 2m + 1 + q; the partial's lanes are then (channel, parity), folded by the reduction. An odd
// row's last pair has a zero second half (its x read lands one column past the row: padding or the slack).
template <int CV, int CIB, int KW, int S, bool P = false>
void wgrad_tile(const WgradArgs& a, float* part, const float* const* xrow0, index_t xoff, index_t f0,
                const float* const* dyrow, int nrows, index_t kw0, index_t c0) {
  static_assert(!P || (CV == 1 && S == 1), "pairs need one vector of channels and stride 1");
  index_t xo[CIB];
  float* pp[CIB];
  MARIONETTE_UNROLL
  for (int i = 0; i < CIB; ++i) {
    const index_t f = f0 + i;
    xo[i] = xoff + (f % a.Ci) * a.xc + (f / a.Ci) * a.xrow + kw0;
    pp[i] = part + (f * a.k + kw0) * a.Cp + c0;
  }
  VecF acc[CIB][KW][CV];
  MARIONETTE_UNROLL
  for (int i = 0; i < CIB; ++i)
    MARIONETTE_UNROLL
    for (int q = 0; q < KW; ++q)
      MARIONETTE_UNROLL
      for (int v = 0; v < CV; ++v) acc[i][q][v] = loadu(pp[i] + q * a.Cp + v * kLanes);
  for (int rr = 0; rr < nrows; ++rr) {
    const float* d = dyrow[rr] + c0;
    const float* xs[CIB];
    MARIONETTE_UNROLL
    for (int i = 0; i < CIB; ++i) xs[i] = xrow0[rr] + xo[i];
    if constexpr (P) {
      for (index_t ow = 0; ow < a.Wo; ow += 2) {
        const VecF dv = zip_lo(load(d + ow * a.Cp), ow + 1 < a.Wo ? load(d + (ow + 1) * a.Cp) : zero());
        MARIONETTE_UNROLL
        for (int i = 0; i < CIB; ++i)
          MARIONETTE_UNROLL
          for (int q = 0; q < KW; ++q) acc[i][q][0] = fma(broadcast2(xs[i] + ow + q), dv, acc[i][q][0]);
      }
    } else {
      for (index_t ow = 0; ow < a.Wo; ++ow) {
        VecF dv[CV];
        MARIONETTE_UNROLL
        for (int v = 0; v < CV; ++v) dv[v] = load(d + ow * a.Cp + v * kLanes);
        MARIONETTE_UNROLL
        for (int i = 0; i < CIB; ++i)
          MARIONETTE_UNROLL
          for (int q = 0; q < KW; ++q) {
            const VecF xv = set1(xs[i][S * ow + q]);
            MARIONETTE_UNROLL
            for (int v = 0; v < CV; ++v) acc[i][q][v] = fma(xv, dv[v], acc[i][q][v]);
          }
      }
    }
  }
  MARIONETTE_UNROLL
  for (int i = 0; i < CIB; ++i)
    MARIONETTE_UNROLL
    for (int q = 0; q < KW; ++q)
      MARIONETTE_UNROLL
      for (int v = 0; v < CV; ++v) storeu(pp[i] + q * a.Cp + v * kLanes, acc[i][q][v]);
}

// All tiles of one (kd, W-tap group) over a group of rows: the (kh, ci) pairs [f, k*Ci) in blocks of CIB,
// the remainder in blocks of CIB/2, CIB/4, ..., and within each block every block of CV vectors of output
// channels.
template <int CV, int KW, int S, bool P = false, int CIB = std::max(1, kAccBudget / (CV * KW))>
void wgrad_pairs(const WgradArgs& a, float* part_kd, const float* const* xrow0, index_t xoff,
                 const float* const* dyrow, int nrows, index_t kw0, index_t f = 0) {
  const index_t nv = a.Cp / kLanes, npairs = a.k * a.Ci;
  for (; f + CIB <= npairs; f += CIB)
    for (index_t v0 = 0; v0 < nv; v0 += CV)
      wgrad_tile<CV, CIB, KW, S, P>(a, part_kd, xrow0, xoff, f, dyrow, nrows, kw0, v0 * kLanes);
  if constexpr (CIB > 1) {
    if (f < npairs) wgrad_pairs<CV, KW, S, P, CIB / 2>(a, part_kd, xrow0, xoff, dyrow, nrows, kw0, f);
  }
}

using WgradFn = void (*)(const WgradArgs&, float*, const float* const*, index_t, const float* const*, int, index_t,
                         index_t);
template <int CV, int S, bool P = false>
WgradFn wgrad_pick_kw(int kw) {
  switch (kw) {
    case 1: return &wgrad_pairs<CV, 1, S, P>;
    case 2: return &wgrad_pairs<CV, 2, S, P>;
    case 3: return &wgrad_pairs<CV, 3, S, P>;
    case 4: return &wgrad_pairs<CV, 4, S, P>;
    default: return &wgrad_pairs<CV, 5, S, P>;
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

// The weight gradient of a pointwise conv with few output channels, dw[co][ci] += sum_o dy[co][o] x[ci][o],
// as dot products vectorized over positions (the channels-last form would pad Co up to kLanes). Threads
// take contiguous position ranges of every sample into their own partials, summed in chunk order.
inline void weight_grad_pointwise(float* dw, const float* dy, const float* x, const Conv3dShape& g) {
  const index_t Ci = g.Ci, Co = g.Co, vol = g.D * g.H * g.W;
  constexpr int kCoB = 2, kCiB = kAccBudget / 2 / kCoB;  // accumulators: kCoB x kCiB
  const index_t grain = std::max<index_t>(4096, grain_for(g.N * Co * Ci / kLanes));
  const int nchunks = parallel_chunks(vol, grain);
  std::vector<double> parts(std::size_t(nchunks) * Co * Ci, 0.0);
  parallel_for_chunks(0, vol, grain, [&](index_t pb, index_t pe, int chunk) {
    double* part = parts.data() + std::size_t(chunk) * Co * Ci;
    for (index_t n = 0; n < g.N; ++n)
      for (index_t co0 = 0; co0 < Co; co0 += kCoB)
        for (index_t ci0 = 0; ci0 < Ci; ci0 += kCiB) {
          const int nco = int(std::min<index_t>(kCoB, Co - co0)), nci = int(std::min<index_t>(kCiB, Ci - ci0));
          VecF acc[kCoB][kCiB];
          for (auto& row : acc)
            for (auto& v : row) v = zero();
          const float* dyn = dy + (n * Co + co0) * vol;
          const float* xn = x + (n * Ci + ci0) * vol;
          index_t o = pb;
          for (; o + kLanes <= pe; o += kLanes) {
            VecF d[kCoB];
            MARIONETTE_UNROLL
            for (int a = 0; a < kCoB; ++a) d[a] = a < nco ? loadu(dyn + a * vol + o) : zero();
            MARIONETTE_UNROLL
            for (int b = 0; b < kCiB; ++b) {
              if (b >= nci) break;
              const VecF xv = loadu(xn + b * vol + o);
              MARIONETTE_UNROLL
              for (int a = 0; a < kCoB; ++a) acc[a][b] = fma(d[a], xv, acc[a][b]);
            }
          }
          for (int a = 0; a < nco; ++a)
            for (int b = 0; b < nci; ++b) {
              double t = hsum(acc[a][b]);
              for (index_t r = o; r < pe; ++r) t += double(dyn[a * vol + r]) * xn[b * vol + r];
              part[(co0 + a) * Ci + ci0 + b] += t;
            }
        }
  });
  for (index_t i = 0; i < Co * Ci; ++i) {
    double t = 0;
    for (int c = 0; c < nchunks; ++c) t += parts[std::size_t(c) * Co * Ci + i];
    dw[i] += float(t);
  }
}

// The weight gradient of a stride-1 conv with few output channels (Co <= kLanes / 4: the decoder's last conv
// to one channel). The channels-last tile below pads Co up to kLanes, so at Co = 1 fifteen of its sixteen
// lanes multiply zeros; this one vectorizes over output positions along W instead. For every (co, ci, kd, kh)
// it keeps K accumulators, one per kw, over a group of rows:
//   acc[kw] += dy[co][row][ow .. ow + kLanes) * xpad[ci][row + (kd, kh)][ow + kw .. ow + kw + kLanes)
// then adds their sums (in double) to the chunk's partial; chunks are summed in order, as everywhere here.
template <int K>
void weight_grad_small_co(float* dw, const float* dy, const float* xpd, const Padded& P, const Conv3dShape& g) {
  const index_t Ci = g.Ci, Co = g.Co, Wo = g.Wo, vol = g.Do * g.Ho * g.Wo, taps = index_t(K) * K * K;
  const index_t nrows = g.N * g.Do * g.Ho, nvec = ceil_div(Wo, kLanes);
  const index_t grain = grain_for(Co * Ci * K * K * K * nvec);
  const int nchunks = parallel_chunks(nrows, grain);
  std::vector<double> parts(std::size_t(nchunks) * std::size_t(Co * Ci * taps), 0.0);
  const index_t group = std::max<index_t>(1, 1024 / std::max<index_t>(1, Wo));  // rows per pass over (co, ci, kd, kh)
  const int tail = int(Wo % kLanes);
  const index_t full = Wo - tail;
  parallel_for_chunks(0, nrows, grain, [&](index_t rb, index_t re, int chunk) {
    double* part = parts.data() + std::size_t(chunk) * std::size_t(Co * Ci * taps);
    std::vector<const float*> xrow(static_cast<std::size_t>(group)), dyrow(static_cast<std::size_t>(group));
    for (index_t r0 = rb; r0 < re; r0 += group) {
      const int nr = int(std::min(group, re - r0));
      for (int rr = 0; rr < nr; ++rr) {
        const index_t row = r0 + rr, n = row / (g.Do * g.Ho), od = row / g.Ho % g.Do, oh = row % g.Ho;
        xrow[std::size_t(rr)] = xpd + n * Ci * P.chan() + od * P.plane() + oh * P.row();
        dyrow[std::size_t(rr)] = dy + n * Co * vol + (od * g.Ho + oh) * Wo;
      }
      for (index_t co = 0; co < Co; ++co)
        for (index_t ci = 0; ci < Ci; ++ci)
          MARIONETTE_UNROLL
          for (int kd = 0; kd < K; ++kd)
            MARIONETTE_UNROLL
            for (int kh = 0; kh < K; ++kh) {
              const index_t xo = ci * P.chan() + kd * P.plane() + kh * P.row(), dyo = co * vol;
              VecF acc[K];
              MARIONETTE_UNROLL
              for (int q = 0; q < K; ++q) acc[q] = zero();
              for (int rr = 0; rr < nr; ++rr) {
                const float* d = dyrow[std::size_t(rr)] + dyo;
                const float* x = xrow[std::size_t(rr)] + xo;
                for (index_t ow = 0; ow < full; ow += kLanes) {
                  const VecF dv = loadu(d + ow);
                  MARIONETTE_UNROLL
                  for (int q = 0; q < K; ++q) acc[q] = fma(dv, loadu(x + ow + q), acc[q]);
                }
                if (tail) {
                  const VecF dv = load_partial(d + full, tail);
                  MARIONETTE_UNROLL
                  for (int q = 0; q < K; ++q) acc[q] = fma(dv, load_partial(x + full + q, tail), acc[q]);
                }
              }
              double* pk = part + ((co * Ci + ci) * K + kd) * K * K + kh * K;
              MARIONETTE_UNROLL
              for (int q = 0; q < K; ++q) pk[q] += double(hsum(acc[q]));
            }
    }
  });
  const index_t nw = Co * Ci * taps;
  for (index_t i = 0; i < nw; ++i) {
    double t = 0;
    for (int c = 0; c < nchunks; ++c) t += parts[std::size_t(c) * std::size_t(nw) + std::size_t(i)];
    dw[i] += float(t);
  }
}

// dw (Co, Ci, k, k, k) += the weight gradient of correlate(x, w) given dy. Needs s in {1, 2}.
inline void weight_grad(float* dw, const float* dy, const float* x, const Conv3dShape& g) {
  if (k2_small(g)) return k2_wgrad(dw, dy, k2_gather(x, g).data(), g);
  if (g.k == 1 && g.s == 1 && g.p == 0 && g.Co < kLanes) return weight_grad_pointwise(dw, dy, x, g);
  const index_t k = g.k, s = g.s, Ci = g.Ci, Co = g.Co;
  // x zero-padded but not phase-split (the tile broadcasts single floats at column s*ow + kw); without
  // padding, x itself.
  Padded P;
  P.Dp = g.D + 2 * g.p;
  P.Hp = g.H + 2 * g.p;
  P.Wq = g.W + 2 * g.p;
  Tensor<float> xp = g.p == 0 ? Tensor<float>() : pad_split(x, g.N * Ci, g.D, g.H, g.W, g.p, g.p, g.p, P);
  const float* xpd = g.p == 0 ? x : xp.data();
  if (s == 1 && Co * 4 <= kLanes) {
    switch (k) {
      case 2: return weight_grad_small_co<2>(dw, dy, xpd, P, g);
      case 3: return weight_grad_small_co<3>(dw, dy, xpd, P, g);
      case 4: return weight_grad_small_co<4>(dw, dy, xpd, P, g);
      case 5: return weight_grad_small_co<5>(dw, dy, xpd, P, g);
      default: break;
    }
  }
  const index_t vol = g.Do * g.Ho * g.Wo, Cp = ceil_div(Co, kLanes) * kLanes;
  Tensor<float> dyt = channels_last(dy, g.N, Co, vol, Cp);

  WgradArgs a;
  a.Wo = g.Wo;
  a.Cp = Cp;
  a.xc = P.chan();
  a.xrow = P.row();
  a.Ci = Ci;
  a.k = k;
  const index_t nv = Cp / kLanes;
  const int cv = nv % 4 == 0 ? 4 : nv % 3 == 0 ? 3 : nv % 2 == 0 ? 2 : 1;
  // Two output positions per vector when half of it would be padding (x must have a column past each row's
  // end for an odd row: the padding, or an even Wo when x is read in place).
  const bool pairs = s == 1 && 2 * Co <= kLanes && (g.p > 0 || g.Wo % 2 == 0);
  // W taps in groups of at most 5 (of 4 above that).
  std::vector<std::pair<index_t, int>> kw_groups;
  for (index_t kw0 = 0; kw0 < k; kw0 += (k <= 5 ? k : 4)) kw_groups.push_back({kw0, int(std::min<index_t>(k <= 5 ? k : 4, k - kw0))});

  const index_t nrows = g.N * g.Do * g.Ho, psize = k * k * Ci * k * Cp;
  const index_t grain = grain_for(g.Wo * k * k * k * Ci * nv);
  const int nchunks = parallel_chunks(nrows, grain);
  Tensor<float> parts = Tensor<float>::zeros(Shape{index_t(nchunks) * psize});
  const index_t group = std::max<index_t>(1, 256 / std::max<index_t>(1, g.Wo));  // rows per pass over the taps
  const float* dyd = dyt.data();
  parallel_for_chunks(0, nrows, grain, [&](index_t rb, index_t re, int chunk) {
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
        for (const auto& [kw0, kw] : kw_groups) {
          WgradFn fn = pairs ? wgrad_pick_kw<1, 1, true>(kw) : s == 1 ? wgrad_pick<1>(cv, kw) : wgrad_pick<2>(cv, kw);
          fn(a, part + kd * k * Ci * k * Cp, xrow0.data(), kd * P.plane(), dyrow.data(), nr, kw0, 0);
        }
    }
  });
  // dw[co][u] += sum over chunks (in chunk order) of part[kd][kh][ci][kw][co], u = ci*k^3 + t: blocks of
  // kLanes output channels x kLanes consecutive u, one vector of partials per u, transposed in registers so
  // that every output channel gets a contiguous run of dw.
  const float* pd = parts.data();
  const index_t taps = k * k * k, nu = Ci * taps, nub = ceil_div(nu, kLanes);
  parallel_for(0, nv * nub, grain_for(kLanes * kLanes * nchunks), [&](index_t b, index_t e) {
    for (index_t i = b; i < e; ++i) {
      const index_t co0 = i / nub * kLanes, u0 = i % nub * kLanes;
      const int nuv = int(std::min<index_t>(kLanes, nu - u0)), ncv = int(std::min<index_t>(kLanes, Co - co0));
      VecF r[kLanes];
      MARIONETTE_UNROLL
      for (int q = 0; q < kLanes; ++q) {
        r[q] = zero();
        if (q >= nuv) continue;
        const index_t u = u0 + q, ci = u / taps, t = u % taps;
        const index_t src = ((t / k) * Ci + ci) * k * Cp + (t % k) * Cp + co0;
        for (int c = 0; c < nchunks; ++c) r[q] = add(r[q], load(pd + c * psize + src));
        if (pairs) {  // lanes (2c, 2c + 1) -> lane c
          VecF odd = zero();
          unzip(r[q], odd);
          r[q] = add(r[q], odd);
        }
      }
      transpose_block(r);
      for (int j = 0; j < ncv; ++j) {
        float* d = dw + (co0 + j) * nu + u0;
        if (nuv == kLanes) storeu(d, add(r[j], loadu(d)));
        else store_partial(d, add(r[j], load_partial(d, nuv)), nuv);
      }
    }
  });
}

// db (C) += sum over n and positions of dy (N, C, vol); one channel per task, a fixed order within it.
inline void bias_grad(float* db, const float* dy, index_t N, index_t C, index_t vol) {
  parallel_for(0, C, grain_for(N * vol / kLanes), [&](index_t b, index_t e) {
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
}  // namespace marionette::cpu

#include "conv3d_winograd.hpp"  // uses the conv_detail helpers above

namespace marionette::cpu {

// Whether the 3^3 stride-1 convs with 16+ channels use Winograd (conv3d_winograd.hpp) or the direct
// `correlate` / `transposed` / `weight_grad` kernels (the weight gradient only on the shapes of
// winograd_wgrad_applies); on by default. The switch exists for training (Stage1Options::winograd and
// winograd_min_extent, through WinogradScope) and for benchmarks and tests that compare the two; it is not
// thread-safe against running convs.
inline bool& winograd_enabled() {
  static bool on = true;
  return on;
}

// With winograd_enabled(): Winograd only on grids whose smallest extent is at least this (0: every grid).
// Lets training keep the direct kernels on the coarse layers (docs/QUALITY.md, "Which convolution kernels").
inline index_t& winograd_min_extent() {
  static index_t e = 0;
  return e;
}

// Sets both switches for a scope (a training run, a benchmark case) and restores them on the way out,
// exceptions included.
class WinogradScope {
 public:
  WinogradScope(bool on, index_t min_extent) {
    winograd_enabled() = on;
    winograd_min_extent() = min_extent;
  }
  ~WinogradScope() {
    winograd_enabled() = saved_on_;
    winograd_min_extent() = saved_extent_;
  }
  WinogradScope(const WinogradScope&) = delete;
  WinogradScope& operator=(const WinogradScope&) = delete;

 private:
  bool saved_on_ = winograd_enabled();
  index_t saved_extent_ = winograd_min_extent();
};

namespace conv_detail {
inline bool winograd_extent_ok(const Conv3dShape& g) { return std::min({g.D, g.H, g.W}) >= winograd_min_extent(); }
inline bool use_winograd(const Conv3dShape& g) { return winograd_enabled() && winograd_applies(g) && winograd_extent_ok(g); }
inline bool use_winograd_wgrad(const Conv3dShape& g) {
  return winograd_enabled() && winograd_wgrad_applies(g) && winograd_extent_ok(g);
}
}  // namespace conv_detail

// ---- the four entry points (same contracts as the reference kernels) ------------------------------------
// y (N,Co,Do,Ho,Wo) = conv3d(x (N,Ci,D,H,W), w (Co,Ci,k,k,k)) + b (Co, may be null); y is overwritten.
inline void conv3d_forward(float* y, const float* x, const float* w, const float* b, const Conv3dShape& g) {
  if (conv_detail::use_winograd(g)) return conv_detail::winograd_forward(y, x, w, b, g, false);
  conv_detail::correlate(y, x, w, b, g, false);
}

// dx += d/dx, dw += d/dw, db += d/db (any may be null) from dy (N,Co,Do,Ho,Wo) and the saved x, w.
// With accumulate_dx = false, dx is overwritten instead (it may then be uninitialised memory).
inline void conv3d_backward(float* dx, float* dw, float* db, const float* dy, const float* x, const float* w,
                            const Conv3dShape& g, bool accumulate_dx = true) {
  if (g.s > 2) {
    if (dx && !accumulate_dx) std::fill(dx, dx + g.N * g.Ci * g.D * g.H * g.W, 0.f);
    conv3d_backward_ref<float>(dx, dw, nullptr, dy, x, w, g);
  } else {
    if (dx && conv_detail::use_winograd(g)) conv_detail::winograd_transposed(dx, dy, w, nullptr, g, accumulate_dx);
    else if (dx) conv_detail::transposed(dx, dy, w, nullptr, g, accumulate_dx);
    if (dw && conv_detail::use_winograd_wgrad(g)) conv_detail::winograd_weight_grad(dw, dy, x, g);
    else if (dw) conv_detail::weight_grad(dw, dy, x, g);
  }
  if (db) conv_detail::bias_grad(db, dy, g.N, g.Co, g.Do * g.Ho * g.Wo);
}

// y (N,Co,Do,Ho,Wo) = conv_transpose3d(x (N,Ci,D,H,W), w (Ci,Co,k,k,k)) + b (Co, may be null).
inline void conv_transpose3d_forward(float* y, const float* x, const float* w, const float* b,
                                     const Conv3dShape& g) {
  if (g.s > 2) return conv_transpose3d_forward_ref<float>(y, x, w, b, g);
  const Conv3dShape c = conv_detail::adjoint_conv(g);
  if (conv_detail::use_winograd(c)) return conv_detail::winograd_transposed(y, x, w, b, c, false);
  conv_detail::transposed(y, x, w, b, c, false);
}

// dx (N,Ci,D,H,W) +=, dw (Ci,Co,k,k,k) +=, db (Co) += from dy (N,Co,Do,Ho,Wo) and the saved x, w.
// With accumulate_dx = false, dx is overwritten instead.
inline void conv_transpose3d_backward(float* dx, float* dw, float* db, const float* dy, const float* x,
                                      const float* w, const Conv3dShape& g, bool accumulate_dx = true) {
  const Conv3dShape c = conv_detail::adjoint_conv(g);
  if (dx && conv_detail::use_winograd(c)) conv_detail::winograd_forward(dx, dy, w, nullptr, c, accumulate_dx);
  else if (dx) conv_detail::correlate(dx, dy, w, nullptr, c, accumulate_dx);
  if (dw) {
    if (g.s > 2) conv_transpose3d_backward_ref<float>(nullptr, dw, nullptr, dy, x, w, g);
    else if (conv_detail::use_winograd_wgrad(c)) conv_detail::winograd_weight_grad(dw, x, dy, c);
    else conv_detail::weight_grad(dw, x, dy, c);
  }
  if (db) conv_detail::bias_grad(db, dy, g.N, g.Co, g.Do * g.Ho * g.Wo);
}

}  // namespace marionette::cpu
