// marionette/kernels/cpu/sparse_conv3d.hpp: fast float sparse convolution (gather-GEMM-scatter fused
// in registers) and group norm over active sites. Same contracts as kernels/reference/sparse_conv3d.hpp.
//
// apply_pairs: dst[d] (+)= src[s] · A_k over the pairs of one view of a kernel map. This is the forward
//   (dst = output rows, A_k = the (Ci, Co) weight slice) and the backward-data (dst = input rows, the bwd
//   view, A_kᵀ). A register tile holds R pairs x NV vectors of destination channels; for each source
//   channel it loads NV weight vectors once and issues R x NV FMAs with the source value broadcast
//   (AVX-512 folds the broadcast into the FMA's memory operand), i.e. the gather is the broadcast load
//   and the scatter is one read-add-write of R destination rows per (tile, offset). Inside one offset a
//   destination row appears at most once, and every thread owns whole blocks of destination rows
//   (PairList::blk), so there are no atomics; each row adds its offsets in offset order, so the result
//   does not depend on the thread count at all. Weights are repacked per call into (K, Cs, ld) with
//   ld = Cd rounded up to whole vectors (zero columns), which makes every weight load one aligned vector;
//   the destination's last vector is stored with a mask.
// weight_grad: dA_k += sum over the pairs of x[i]ᵀ dy[o]: a tile of CIB input channels x NV vectors of
//   output channels stays in registers over the pairs of one (block of output rows, offset) (one dy
//   vector load and CIB broadcasts per pair). Threads take contiguous groups of offsets balanced by pair
//   count and walk the blocks in order, so each offset is summed by one thread in pair order:
//   deterministic for any thread count, no partial buffers.
// group norm: per-chunk partial sums per (batch element, channel) in double, summed in chunk order
//   (deterministic for a fixed thread count), then one vectorized FMA pass per row.
#pragma once
#include <algorithm>
#include <cstring>
#include <vector>

#include "../../core/parallel.hpp"
#include "../../core/tensor.hpp"
#include "../reference/sparse_conv3d.hpp"
#include "../simd/vec.hpp"

namespace marionette::kernels::cpu {

using ref::SparseConvShape;
using ref::SparseGroupNormShape;

namespace sparse_detail {
using namespace simd;

// Accumulator registers per tile (AVX-512 has 32 vector registers, AVX2 16) and the widest tile in vectors.
constexpr int kAccRegs = kLanes == 8 ? 12 : 24;
constexpr int kMaxNV = kLanes == 8 ? 2 : 4;
// Below this many multiply-adds (~10 us on one core) a kernel runs on the calling thread: a fork/join
// costs ~5 us on an idle machine and a scheduler slice (~10 ms) when other jobs hold the cores, and
// the hourglass has dozens of layers with only a few hundred sites.
constexpr double kParallelMinMacs = 1024.0 * 1024;

inline index_t round_up(index_t n, index_t m) { return (n + m - 1) / m * m; }

// A (K, Cs, ld), zero-padded: forward (Cs = Ci): A[k][ci][co] = w(k, ci, co); transposed (Cs = Co):
// A[k][co][ci] = w(k, ci, co).
// The stride between the K slabs (Cs, ld) of a packed weight: one vector more than Cs*ld, so that the
// K lines a pack writes for one channel pair are not all in one L1 set (Cs*ld floats is often a
// multiple of 4 KiB).
inline index_t slab_stride(index_t Cs, index_t ld) { return Cs * ld + kLanes; }

// Offset in w of the K taps of (source channel si, destination channel d).
inline index_t w_row(const SparseConvShape& s, bool transpose, index_t si, index_t d) {
  const index_t ci = transpose ? d : si, co = transpose ? si : d;
  return s.weight_in_out ? (ci * s.Co + co) * s.K : (co * s.Ci + ci) * s.K;
}

// A (K slabs of (Cs, ld), slab stride `slab`), zero-padded: forward (Cs = Ci): A[k][ci][co] =
// w(k, ci, co); transposed (Cs = Co): A[k][co][ci] = w(k, ci, co). A blocked transpose: for a block of
// 16 destination channels and one source channel, the K taps of each weight row are read in order
// (k is w's innermost axis) and one line of A is filled per slab, all in L1. (Walking A in order
// instead reads every weight a cache line, for 128 channels a page, apart: at the hourglass's few
// sites that cost more than the convolution.)
inline void pack_weight(float* A, index_t ld, index_t slab, const float* w, const SparseConvShape& s, bool transpose) {
  const index_t Cs = transpose ? s.Co : s.Ci, Cd = transpose ? s.Ci : s.Co;
  if (ld != Cd) std::memset(A, 0, sizeof(float) * std::size_t(s.K * slab));
  constexpr index_t kB = 16;
  for (index_t d0 = 0; d0 < Cd; d0 += kB) {
    const index_t d1 = std::min(Cd, d0 + kB);
    for (index_t si = 0; si < Cs; ++si)
      for (index_t d = d0; d < d1; ++d) {
        const float* wr = w + w_row(s, transpose, si, d);
        float* a = A + si * ld + d;
        for (index_t k = 0; k < s.K; ++k) a[k * slab] = wr[k];
      }
  }
}

// dw (+)= dA, dA packed as the forward A, with the same blocking as pack_weight.
inline void unpack_weight_grad(float* dw, const float* dA, index_t ld, index_t slab, const SparseConvShape& s) {
  constexpr index_t kB = 16;
  for (index_t c0 = 0; c0 < s.Co; c0 += kB) {
    const index_t c1 = std::min(s.Co, c0 + kB);
    for (index_t ci = 0; ci < s.Ci; ++ci)
      for (index_t co = c0; co < c1; ++co) {
        float* d = dw + w_row(s, false, ci, co);
        const float* a = dA + ci * ld + co;
        for (index_t k = 0; k < s.K; ++k) d[k] += a[k * slab];
      }
  }
}

// R pairs: dst[drow[r]][0 .. NV vectors) += src[srow[r]][0 .. Cs) · Ak (Cs rows of lda floats, aligned).
// The last destination vector holds `tail` (1..kLanes) channels.
template <int NV, int R>
inline void pair_tile(float* dst, index_t ldd, const std::int32_t* drow, const float* src, index_t lds,
                      const std::int32_t* srow, const float* Ak, index_t lda, index_t Cs, int tail) {
  VecF acc[R][NV];
  const float* sp[R];
  MARIONETTE_UNROLL
  for (int r = 0; r < R; ++r) {
    sp[r] = src + index_t(srow[r]) * lds;
    MARIONETTE_UNROLL
    for (int v = 0; v < NV; ++v) acc[r][v] = zero();
  }
  // A do-while (Cs >= 1): with a loop that may run zero times GCC 12 keeps the accumulators in a stack
  // array and stores all of them every iteration; with this one they stay in registers.
  index_t c = 0;
  do {
    const float* wr = Ak + c * lda;
    VecF wv[NV];
    MARIONETTE_UNROLL
    for (int v = 0; v < NV; ++v) wv[v] = load(wr + v * kLanes);
    MARIONETTE_UNROLL
    for (int r = 0; r < R; ++r) {
      const VecF xb = set1(sp[r][c]);
      MARIONETTE_UNROLL
      for (int v = 0; v < NV; ++v) acc[r][v] = fma(xb, wv[v], acc[r][v]);
    }
  } while (++c < Cs);
  MARIONETTE_UNROLL
  for (int r = 0; r < R; ++r) {
    float* d = dst + index_t(drow[r]) * ldd;
    MARIONETTE_UNROLL
    for (int v = 0; v < NV - 1; ++v) storeu(d + v * kLanes, add(loadu(d + v * kLanes), acc[r][v]));
    float* dl = d + (NV - 1) * kLanes;
    if (tail == kLanes) storeu(dl, add(loadu(dl), acc[r][NV - 1]));
    else store_partial(dl, add(load_partial(dl, tail), acc[r][NV - 1]), tail);
  }
}

template <int NV>
inline void pair_range(float* dst, index_t ldd, const std::int32_t* drow, const float* src, index_t lds,
                       const std::int32_t* srow, index_t n, const float* Ak, index_t lda, index_t Cs, int tail) {
  constexpr int R = kAccRegs / NV;
  index_t p = 0;
  for (; p + R <= n; p += R) pair_tile<NV, R>(dst, ldd, drow + p, src, lds, srow + p, Ak, lda, Cs, tail);
  // The remainder in tiles of 8, 4, 2, 1 (a 1-row tile has only NV accumulator chains: latency bound).
  if constexpr (R > 8)
    for (; p + 8 <= n; p += 8) pair_tile<NV, 8>(dst, ldd, drow + p, src, lds, srow + p, Ak, lda, Cs, tail);
  if constexpr (R > 4)
    if (p + 4 <= n) {
      pair_tile<NV, 4>(dst, ldd, drow + p, src, lds, srow + p, Ak, lda, Cs, tail);
      p += 4;
    }
  if (p + 2 <= n) {
    pair_tile<NV, 2>(dst, ldd, drow + p, src, lds, srow + p, Ak, lda, Cs, tail);
    p += 2;
  }
  if (p < n) pair_tile<NV, 1>(dst, ldd, drow + p, src, lds, srow + p, Ak, lda, Cs, tail);
}

// CIB input channels x NV output-channel vectors of dA_k (rows of lda floats, aligned) += over n pairs
// x[irow][0 .. CIB)ᵀ dy[orow][0 .. NV vectors), the last vector holding `tail` channels.
template <int CIB, int NV>
inline void wgrad_tile(float* dA, index_t lda, const float* x, index_t ldx, const std::int32_t* irow, const float* dy,
                       index_t ldy, const std::int32_t* orow, index_t n, int tail) {
  VecF acc[CIB][NV];
  MARIONETTE_UNROLL
  for (int u = 0; u < CIB; ++u)
    MARIONETTE_UNROLL
    for (int v = 0; v < NV; ++v) acc[u][v] = zero();
  index_t p = 0;
  do {  // n >= 1; a do-while keeps the accumulators in registers (see pair_tile)
    const float* g = dy + index_t(orow[p]) * ldy;
    const float* xr = x + index_t(irow[p]) * ldx;
    VecF gv[NV];
    MARIONETTE_UNROLL
    for (int v = 0; v < NV - 1; ++v) gv[v] = loadu(g + v * kLanes);
    gv[NV - 1] = load_partial(g + (NV - 1) * kLanes, tail);
    MARIONETTE_UNROLL
    for (int u = 0; u < CIB; ++u) {
      const VecF xb = set1(xr[u]);
      MARIONETTE_UNROLL
      for (int v = 0; v < NV; ++v) acc[u][v] = fma(xb, gv[v], acc[u][v]);
    }
  } while (++p < n);
  MARIONETTE_UNROLL
  for (int u = 0; u < CIB; ++u)
    MARIONETTE_UNROLL
    for (int v = 0; v < NV; ++v) store(dA + u * lda + v * kLanes, add(load(dA + u * lda + v * kLanes), acc[u][v]));
}

template <int NV>
inline void wgrad_range(float* dA, index_t lda, index_t Ci, const float* x, const std::int32_t* irow, const float* dy,
                        index_t ldy, const std::int32_t* orow, index_t n, int tail) {
  constexpr int CIB = kAccRegs / NV;
  index_t ci = 0;
  for (; ci + CIB <= Ci; ci += CIB) wgrad_tile<CIB, NV>(dA + ci * lda, lda, x + ci, Ci, irow, dy, ldy, orow, n, tail);
  if constexpr (CIB > 8)
    for (; ci + 8 <= Ci; ci += 8) wgrad_tile<8, NV>(dA + ci * lda, lda, x + ci, Ci, irow, dy, ldy, orow, n, tail);
  if constexpr (CIB > 4)
    for (; ci + 4 <= Ci; ci += 4) wgrad_tile<4, NV>(dA + ci * lda, lda, x + ci, Ci, irow, dy, ldy, orow, n, tail);
  for (; ci + 2 <= Ci; ci += 2) wgrad_tile<2, NV>(dA + ci * lda, lda, x + ci, Ci, irow, dy, ldy, orow, n, tail);
  for (; ci < Ci; ++ci) wgrad_tile<1, NV>(dA + ci * lda, lda, x + ci, Ci, irow, dy, ldy, orow, n, tail);
}

// Splits the column range [0, Cd) into chunks of at most kMaxNV vectors: fn(c0, nv, tail).
template <class F>
inline void for_column_chunks(index_t Cd, const F& fn) {
  for (index_t c0 = 0; c0 < Cd; c0 += kMaxNV * kLanes) {
    const index_t rem = Cd - c0;
    const int nv = int(std::min<index_t>(kMaxNV, (rem + kLanes - 1) / kLanes));
    fn(c0, nv, int(rem - index_t(nv - 1) * kLanes));
  }
}

}  // namespace sparse_detail

// dst (n_dst, Cd) (+)= over pl's pairs src (n_src, Cs) · A_k, A packed (K, Cs, lda) by pack_weight.
// overwrite: every destination row is first set to `init` (Cd floats, or zeros if null); otherwise the
// kernel accumulates into dst.
inline void sparse_apply_pairs(float* dst, index_t Cd, const float* src, index_t Cs, const float* A, index_t lda,
                               index_t slab, const sparse::PairView& pl, const float* init, bool overwrite) {
  using namespace sparse_detail;
  const index_t nb = pl.blocks(), K = pl.K(), n_dst = pl.n_dst();
  const bool any_work = Cs > 0 && Cd > 0;  // the tiles need Cs >= 1
  const double macs = double(pl.pairs()) * double(Cs) * double(Cd);
  parallel_for(0, nb, macs < kParallelMinMacs ? std::max<index_t>(nb, 1) : 1, [&](index_t b0, index_t b1) {
    for (index_t b = b0; b < b1; ++b) {
      if (overwrite) {
        const index_t r1 = std::min(n_dst, (b + 1) * sparse::PairList::kBlock);
        for (index_t r = b * sparse::PairList::kBlock; r < r1; ++r) {
          if (init) std::memcpy(dst + r * Cd, init, sizeof(float) * std::size_t(Cd));
          else std::memset(dst + r * Cd, 0, sizeof(float) * std::size_t(Cd));
        }
      }
      for (index_t k = 0; k < K && any_work; ++k) {
        const index_t s = pl.block_begin(k, b), e = pl.block_end(k, b);
        if (s == e) continue;
        const float* Ak = A + k * slab;
        const std::int32_t* dr = pl.dst() + s;
        const std::int32_t* sr = pl.src() + s;
        for_column_chunks(Cd, [&](index_t c0, int nv, int tail) {
          switch (nv) {
            case 1: pair_range<1>(dst + c0, Cd, dr, src, Cs, sr, e - s, Ak + c0, lda, Cs, tail); break;
            case 2: pair_range<2>(dst + c0, Cd, dr, src, Cs, sr, e - s, Ak + c0, lda, Cs, tail); break;
            case 3: pair_range<3>(dst + c0, Cd, dr, src, Cs, sr, e - s, Ak + c0, lda, Cs, tail); break;
            case 4: pair_range<4>(dst + c0, Cd, dr, src, Cs, sr, e - s, Ak + c0, lda, Cs, tail); break;
            default: break;
          }
        });
      }
    }
  });
}

// y (n_out, Co) = b + conv over fwd. Scratch for the packed weight comes from the caching allocator.
inline void sparse_conv3d_forward(float* y, const float* x, const float* w, const float* b,
                                  const sparse::PairView& fwd, const SparseConvShape& s) {
  using namespace sparse_detail;
  const index_t ld = round_up(s.Co, kLanes);
  const index_t slab = slab_stride(s.Ci, ld);
  Tensor<float> A({s.K * slab});
  pack_weight(A.data(), ld, slab, w, s, false);
  sparse_apply_pairs(y, s.Co, x, s.Ci, A.data(), ld, slab, fwd, b, true);
}

// dx (n_in, Ci) += over bwd: dy · A_kᵀ;  dw += over fwd: x[i]ᵀ dy[o];  db += sum dy. Null pointers skip.
inline void sparse_conv3d_backward(float* dx, float* dw, float* db, const float* dy, const float* x, const float* w,
                                   const sparse::PairView& fwd, const sparse::PairView& bwd,
                                   const SparseConvShape& s) {
  using namespace sparse_detail;
  if (dx) {
    const index_t ld = round_up(s.Ci, kLanes);
    const index_t slab = slab_stride(s.Co, ld);
    Tensor<float> At({s.K * slab});
    pack_weight(At.data(), ld, slab, w, s, true);
    sparse_apply_pairs(dx, s.Ci, dy, s.Co, At.data(), ld, slab, bwd, nullptr, false);
  }
  if (dw) {
    const index_t ld = round_up(s.Co, kLanes);
    const index_t slab = slab_stride(s.Ci, ld);
    Tensor<float> dA = Tensor<float>::zeros({s.K * slab});
    // Contiguous groups of offsets, about equal in pairs, one per thread.
    const double macs = double(fwd.pairs()) * double(s.Ci) * double(s.Co);
    const int T = macs < kParallelMinMacs || in_parallel() ? 1 : std::max(1, std::min<int>(num_threads(), int(s.K)));
    std::vector<index_t> kb(std::size_t(T + 1), s.K);
    kb[0] = 0;
    for (index_t t = 1, k = 0, done = 0; t < T; ++t) {
      const double goal = double(fwd.pairs()) * double(t) / T;
      while (k < s.K && double(done + fwd.count(k)) <= goal) done += fwd.count(k++);
      kb[std::size_t(t)] = std::max<index_t>(kb[std::size_t(t - 1)], k);
    }
    // Each thread walks the blocks of output rows and, inside a block, its own offsets: the block's dy
    // rows and their neighbours' x rows are read from cache by all of the thread's offsets (walking one
    // offset at a time instead streams every feature row once per offset, which at 33k sites is
    // memory-bound). An offset's pairs are still summed by one thread in pair order.
    const index_t nb = fwd.blocks();
    parallel_for(0, T, 1, [&](index_t t0, index_t t1) {
      for (index_t b = 0; b < nb; ++b)
        for (index_t k = kb[std::size_t(t0)]; k < kb[std::size_t(t1)]; ++k) {
          const index_t p0 = fwd.block_begin(k, b), n = fwd.block_end(k, b) - p0;
          if (n == 0) continue;
          const std::int32_t* orow = fwd.dst() + p0;
          const std::int32_t* irow = fwd.src() + p0;
          float* dAk = dA.data() + k * slab;
          for_column_chunks(s.Co, [&](index_t c0, int nv, int tail) {
            switch (nv) {
              case 1: wgrad_range<1>(dAk + c0, ld, s.Ci, x, irow, dy + c0, s.Co, orow, n, tail); break;
              case 2: wgrad_range<2>(dAk + c0, ld, s.Ci, x, irow, dy + c0, s.Co, orow, n, tail); break;
              case 3: wgrad_range<3>(dAk + c0, ld, s.Ci, x, irow, dy + c0, s.Co, orow, n, tail); break;
              case 4: wgrad_range<4>(dAk + c0, ld, s.Ci, x, irow, dy + c0, s.Co, orow, n, tail); break;
              default: break;
            }
          });
        }
    });
    unpack_weight_grad(dw, dA.data(), ld, slab, s);
  }
  if (db) {
    for (index_t o = 0; o < s.n_out; ++o) {
      const float* g = dy + o * s.Co;
      for (index_t co = 0; co < s.Co; ++co) db[co] += g[co];
    }
  }
}

// ---- group norm over active sites -------------------------------------------------------------------
namespace sparse_detail {
constexpr index_t kNormGrainElems = 128 * 1024;  // elements per chunk below which one thread does a pass

inline index_t norm_grain(const SparseGroupNormShape& s) { return std::max<index_t>(64, kNormGrainElems / std::max<index_t>(1, s.C)); }

// part[chunk][b*C + c] = sum over the chunk's rows of batch b of f(row, c); returns the sum over chunks
// (in chunk order) as (B, C) doubles.
template <class F>
std::vector<double> per_batch_channel_sums(const SparseGroupNormShape& s, const F& f) {
  const index_t grain = norm_grain(s);
  const int chunks = std::max(1, parallel_chunks(s.N, grain));
  std::vector<std::vector<double>> part(std::size_t(chunks), std::vector<double>(std::size_t(s.B * s.C), 0.0));
  parallel_for_chunks(0, s.N, grain, [&](index_t b, index_t e, int c) {
    std::vector<double>& pc = part[std::size_t(c)];
    for (index_t r = b; r < e; ++r) f(r, pc.data() + s.batch(r) * s.C);
  });
  std::vector<double> sum(std::size_t(s.B * s.C), 0.0);
  for (const auto& pc : part)
    for (std::size_t i = 0; i < sum.size(); ++i) sum[i] += pc[i];
  return sum;
}
}  // namespace sparse_detail

inline void sparse_group_norm_forward(float* y, float* mean, float* rstd, const float* x, const float* gamma,
                                      const float* beta, const SparseGroupNormShape& s, float eps) {
  using namespace sparse_detail;
  const index_t C = s.C, G = s.G, Cg = C / G;
  std::vector<index_t> cnt(std::size_t(s.B), 0);
  for (index_t r = 0; r < s.N; ++r) ++cnt[std::size_t(s.batch(r))];
  std::vector<double> sum = per_batch_channel_sums(s, [&](index_t r, double* acc) {
    const float* xr = x + r * C;
    for (index_t c = 0; c < C; ++c) acc[c] += double(xr[c]);
  });
  std::vector<float> mc(std::size_t(s.B * C));  // the group mean of every (b, c)
  for (index_t b = 0; b < s.B; ++b)
    for (index_t g = 0; g < G; ++g) {
      double t = 0;
      for (index_t c = g * Cg; c < (g + 1) * Cg; ++c) t += sum[std::size_t(b * C + c)];
      const double m = double(cnt[std::size_t(b)] * Cg);
      mean[b * G + g] = m > 0 ? float(t / m) : 0.f;
      for (index_t c = g * Cg; c < (g + 1) * Cg; ++c) mc[std::size_t(b * C + c)] = mean[b * G + g];
    }
  std::vector<double> sq = per_batch_channel_sums(s, [&](index_t r, double* acc) {
    const float* xr = x + r * C;
    const float* m = mc.data() + s.batch(r) * C;
    for (index_t c = 0; c < C; ++c) {
      const double d = double(xr[c] - m[c]);
      acc[c] += d * d;
    }
  });
  // y = x * scale + shift with scale = rstd gamma, shift = beta - mean scale, per (b, c).
  std::vector<float> scale(std::size_t(s.B * C)), shift(std::size_t(s.B * C));
  for (index_t b = 0; b < s.B; ++b)
    for (index_t g = 0; g < G; ++g) {
      double t = 0;
      for (index_t c = g * Cg; c < (g + 1) * Cg; ++c) t += sq[std::size_t(b * C + c)];
      const double m = double(cnt[std::size_t(b)] * Cg);
      rstd[b * G + g] = m > 0 ? float(1.0 / std::sqrt(t / m + double(eps))) : 0.f;
      for (index_t c = g * Cg; c < (g + 1) * Cg; ++c) {
        const float sc = rstd[b * G + g] * (gamma ? gamma[c] : 1.f);
        scale[std::size_t(b * C + c)] = sc;
        shift[std::size_t(b * C + c)] = (beta ? beta[c] : 0.f) - mean[b * G + g] * sc;
      }
    }
  parallel_for(0, s.N, norm_grain(s), [&](index_t r0, index_t r1) {
    for (index_t r = r0; r < r1; ++r) {
      const float* sc = scale.data() + s.batch(r) * C;
      const float* sh = shift.data() + s.batch(r) * C;
      const float* xr = x + r * C;
      float* yr = y + r * C;
      index_t c = 0;
      for (; c + simd::kLanes <= C; c += simd::kLanes)
        simd::storeu(yr + c, simd::fma(simd::loadu(xr + c), simd::loadu(sc + c), simd::loadu(sh + c)));
      if (c < C) {
        const int n = int(C - c);
        simd::store_partial(
            yr + c, simd::fma(simd::load_partial(xr + c, n), simd::load_partial(sc + c, n), simd::load_partial(sh + c, n)),
            n);
      }
    }
  });
}

inline void sparse_group_norm_backward(float* dx, float* dgamma, float* dbeta, const float* dy, const float* x,
                                       const float* mean, const float* rstd, const float* gamma,
                                       const SparseGroupNormShape& s) {
  using namespace sparse_detail;
  const index_t C = s.C, G = s.G, Cg = C / G;
  std::vector<index_t> cnt(std::size_t(s.B), 0);
  for (index_t r = 0; r < s.N; ++r) ++cnt[std::size_t(s.batch(r))];
  std::vector<float> mc(std::size_t(s.B * C)), rc(std::size_t(s.B * C));
  for (index_t b = 0; b < s.B; ++b)
    for (index_t c = 0; c < C; ++c) {
      mc[std::size_t(b * C + c)] = mean[b * G + c / Cg];
      rc[std::size_t(b * C + c)] = rstd[b * G + c / Cg];
    }
  // Per (b, c): sum dy and sum dy xhat, in one pass (interleaved as 2C doubles per batch element).
  SparseGroupNormShape s2 = s;
  s2.C = 2 * C;
  std::vector<double> sums = per_batch_channel_sums(s2, [&](index_t r, double* acc) {
    const float* xr = x + r * C;
    const float* g = dy + r * C;
    const float* m = mc.data() + s.batch(r) * C;
    const float* rs = rc.data() + s.batch(r) * C;
    for (index_t c = 0; c < C; ++c) {
      acc[c] += double(g[c]);
      acc[C + c] += double(g[c]) * double((xr[c] - m[c]) * rs[c]);
    }
  });
  for (index_t b = 0; b < s.B; ++b)
    for (index_t c = 0; c < C; ++c) {
      if (dbeta) dbeta[c] += float(sums[std::size_t(b * 2 * C + c)]);
      if (dgamma) dgamma[c] += float(sums[std::size_t(b * 2 * C + C + c)]);
    }
  if (!dx) return;
  // dx += dy P + x Q + R per (b, c): P = rstd gamma, Q = -rstd^2 s2 / M, R = -rstd s1 / M - mean Q, with
  // s1 = sum over the group of gamma dy and s2 = sum of gamma dy xhat.
  std::vector<float> P(std::size_t(s.B * C)), Q(std::size_t(s.B * C)), R(std::size_t(s.B * C));
  for (index_t b = 0; b < s.B; ++b)
    for (index_t g = 0; g < G; ++g) {
      const double m = double(cnt[std::size_t(b)] * Cg);
      double a1 = 0, a2 = 0;
      for (index_t c = g * Cg; c < (g + 1) * Cg; ++c) {
        const double ga = gamma ? double(gamma[c]) : 1.0;
        a1 += ga * sums[std::size_t(b * 2 * C + c)];
        a2 += ga * sums[std::size_t(b * 2 * C + C + c)];
      }
      const double rs = rstd[b * G + g], mu = mean[b * G + g];
      const double q = m > 0 ? -rs * rs * a2 / m : 0.0, rr = m > 0 ? -rs * a1 / m - mu * q : 0.0;
      for (index_t c = g * Cg; c < (g + 1) * Cg; ++c) {
        P[std::size_t(b * C + c)] = float(rs * (gamma ? double(gamma[c]) : 1.0));
        Q[std::size_t(b * C + c)] = float(q);
        R[std::size_t(b * C + c)] = float(rr);
      }
    }
  parallel_for(0, s.N, norm_grain(s), [&](index_t r0, index_t r1) {
    namespace v = simd;
    for (index_t r = r0; r < r1; ++r) {
      const index_t o = s.batch(r) * C;
      const float *p = P.data() + o, *q = Q.data() + o, *rr = R.data() + o, *xr = x + r * C, *g = dy + r * C;
      float* d = dx + r * C;
      index_t c = 0;
      for (; c + v::kLanes <= C; c += v::kLanes) {
        v::VecF acc = v::fma(v::loadu(g + c), v::loadu(p + c), v::add(v::loadu(d + c), v::loadu(rr + c)));
        v::storeu(d + c, v::fma(v::loadu(xr + c), v::loadu(q + c), acc));
      }
      for (; c < C; ++c) d[c] += g[c] * p[c] + xr[c] * q[c] + rr[c];
    }
  });
}

}  // namespace marionette::kernels::cpu
