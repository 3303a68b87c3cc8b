// marionette/sparse/kernel_map.hpp: kernel maps, the (input row, output row) pairs of a sparse
// convolution, one list per kernel offset (MinkowskiEngine / torchsparse), built from coordinates only.
//
// A convolution from an input site set to an output site set is, for every kernel offset k (the dense
// kernel tap, k = (tx*ks + ty)*ks + tz, the weight layout of ops/conv3d.hpp), a list of pairs
// (out row o, in row i) whose sites are related by that tap:
//   submanifold, kernel ks odd:   in site = out site + (t - (ks-1)/2) per axis   (output sites = input sites)
//   strided, kernel 2 stride 2:   in site = 2 * out site + t                      (output = coarse cells)
//   transposed, kernel 2 stride 2: the strided map read the other way round     (output = the fine sites)
// so that y[o] = b + sum over k and pairs (o, i) of x[i] · A_k is exactly the dense convolution read at
// the output sites (A_k the (Ci, Co) slice of the weight at tap k).
//
// Each map is kept in two views, both sorted by their destination row inside every offset:
//   fwd: dst = output row, src = input row   (forward: out += in · A_k)
//   bwd: dst = input row,  src = output row  (backward-data: din += dout · A_kᵀ)
// Inside one offset a destination row appears at most once, so threads that own disjoint ranges of
// destination rows scatter without atomics; `blk` indexes each offset's pairs by blocks of kBlock
// destination rows, so a kernel walks (block, offset) ranges without searching. A destination row
// accumulates its offsets in offset order whatever the thread count: results are deterministic.
//
// Building a map is separate from applying it (kernels/cpu/sparse_conv3d.hpp); sparse/coords.hpp caches
// the maps of a coordinate set per (kernel, stride), so stacked layers at one resolution share them.
#pragma once
#include <algorithm>
#include <chrono>
#include <cstdint>
#include <ostream>
#include <vector>

#include "../core/parallel.hpp"
#include "coord_hash.hpp"

namespace marionette::sparse {

// The extent of a coordinate set: B batch elements of a D x H x W grid. Coordinates are (b, x, y, z)
// with x along D, y along H, z along W, as the dense (B, C, D, H, W) layout.
struct Grid {
  index_t B = 0, D = 0, H = 0, W = 0;
  index_t cells() const { return B * D * H * W; }
  bool operator==(const Grid& o) const { return B == o.B && D == o.D && H == o.H && W == o.W; }
  bool operator!=(const Grid& o) const { return !(*this == o); }
  // The dense linear index of a site: the key of the coordinate hash.
  std::int64_t key(index_t b, index_t x, index_t y, index_t z) const { return ((b * D + x) * H + y) * W + z; }
};

inline std::ostream& operator<<(std::ostream& os, const Grid& g) {
  return os << "(B " << g.B << ", " << g.D << "x" << g.H << "x" << g.W << ")";
}

// One view of a kernel map.
struct PairList {
  static constexpr index_t kBlock = 128;  // destination rows per block
  index_t K = 0;                          // kernel offsets
  index_t n_dst = 0, n_src = 0;           // rows of the destination and source sets
  std::vector<index_t> off;               // (K + 1): offset k owns pairs [off[k], off[k+1])
  std::vector<std::int32_t> dst, src;     // the pairs, sorted by dst inside every offset
  std::vector<index_t> blk;               // (K, blocks() + 1): first pair of offset k with dst >= b*kBlock

  index_t blocks() const { return (n_dst + kBlock - 1) / kBlock; }
  index_t pairs() const { return off.empty() ? 0 : off.back(); }
  index_t count(index_t k) const { return off[k + 1] - off[k]; }
  // Pairs of offset k whose destination lies in block b: [begin, end).
  index_t block_begin(index_t k, index_t b) const { return blk[std::size_t(k * (blocks() + 1) + b)]; }
  index_t block_end(index_t k, index_t b) const { return blk[std::size_t(k * (blocks() + 1) + b + 1)]; }

  // Fills blk from dst/off (dst sorted inside each offset).
  void index_blocks() {
    const index_t nb = blocks();
    blk.assign(std::size_t(K * (nb + 1)), 0);
    for (index_t k = 0; k < K; ++k) {
      index_t p = off[k];
      for (index_t b = 0; b <= nb; ++b) {
        const index_t lo = b * kBlock;
        while (p < off[k + 1] && dst[std::size_t(p)] < lo) ++p;
        blk[std::size_t(k * (nb + 1) + b)] = p;
      }
      blk[std::size_t(k * (nb + 1) + nb)] = off[k + 1];
    }
  }
};

struct KernelMap {
  int kernel = 0, stride = 0;
  index_t n_in = 0, n_out = 0;
  PairList fwd;  // dst = output rows
  PairList bwd;  // dst = input rows
  double build_ms = 0;  // wall time of the build (for the benchmark's report)
  index_t offsets() const { return fwd.K; }
  index_t pairs() const { return fwd.pairs(); }
};

namespace map_detail {

// The same pairs with dst and src exchanged, sorted by the new dst inside each offset.
inline PairList transpose(const PairList& a) {
  PairList t;
  t.K = a.K;
  t.n_dst = a.n_src;
  t.n_src = a.n_dst;
  t.off = a.off;
  t.dst.resize(a.dst.size());
  t.src.resize(a.src.size());
  std::vector<std::uint64_t> tmp;
  for (index_t k = 0; k < a.K; ++k) {
    const index_t b = a.off[k], e = a.off[k + 1];
    tmp.resize(std::size_t(e - b));
    for (index_t p = b; p < e; ++p)
      tmp[std::size_t(p - b)] = (std::uint64_t(std::uint32_t(a.src[p])) << 32) | std::uint32_t(a.dst[p]);
    std::sort(tmp.begin(), tmp.end());
    for (index_t p = b; p < e; ++p) {
      t.dst[p] = std::int32_t(tmp[std::size_t(p - b)] >> 32);
      t.src[p] = std::int32_t(tmp[std::size_t(p - b)] & 0xffffffffu);
    }
  }
  t.index_blocks();
  return t;
}

// Concatenates per-chunk, per-offset pair lists (chunks in order) into one PairList.
inline void gather_chunks(PairList& pl, const std::vector<std::vector<std::vector<std::int32_t>>>& cd,
                          const std::vector<std::vector<std::vector<std::int32_t>>>& cs) {
  pl.off.assign(std::size_t(pl.K + 1), 0);
  for (index_t k = 0; k < pl.K; ++k) {
    index_t n = 0;
    for (const auto& c : cd) n += index_t(c[k].size());
    pl.off[k + 1] = pl.off[k] + n;
  }
  pl.dst.resize(std::size_t(pl.pairs()));
  pl.src.resize(std::size_t(pl.pairs()));
  for (index_t k = 0; k < pl.K; ++k) {
    index_t p = pl.off[k];
    for (std::size_t c = 0; c < cd.size(); ++c) {
      std::copy(cd[c][k].begin(), cd[c][k].end(), pl.dst.begin() + p);
      std::copy(cs[c][k].begin(), cs[c][k].end(), pl.src.begin() + p);
      p += index_t(cd[c][k].size());
    }
  }
  pl.index_blocks();
}

inline double ms_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

}  // namespace map_detail

// Submanifold map of kernel ks (odd) on one site set: coords (n, 4) = (b, x, y, z), hash of its keys.
// Neighbours outside the grid are absent (the dense op's zero padding). Built in parallel over chunks
// of output rows; each chunk's pairs come out sorted by output row, and the chunks are joined in order.
inline KernelMap build_submanifold_map(const std::int32_t* coords, index_t n, const Grid& g, const CoordHash& h,
                                       int ks) {
  const auto t0 = std::chrono::steady_clock::now();
  MARIONETTE_CHECK(ks >= 1 && ks % 2 == 1, "submanifold map: kernel size ", ks, " must be odd");
  KernelMap m;
  m.kernel = ks;
  m.stride = 1;
  m.n_in = m.n_out = n;
  const index_t K = index_t(ks) * ks * ks, pad = (ks - 1) / 2;
  m.fwd.K = K;
  m.fwd.n_dst = m.fwd.n_src = n;
  const int chunks = std::max(1, parallel_chunks(n, 512));
  std::vector<std::vector<std::vector<std::int32_t>>> cd(static_cast<std::size_t>(chunks)), cs(static_cast<std::size_t>(chunks));
  parallel_for_chunks(0, n, 512, [&](index_t b, index_t e, int c) {
    auto& d = cd[std::size_t(c)];
    auto& s = cs[std::size_t(c)];
    d.assign(std::size_t(K), {});
    s.assign(std::size_t(K), {});
    for (auto& v : d) v.reserve(std::size_t(e - b));
    for (auto& v : s) v.reserve(std::size_t(e - b));
    for (index_t o = b; o < e; ++o) {
      const std::int32_t* p = coords + 4 * o;
      const index_t bb = p[0], x = p[1], y = p[2], z = p[3];
      index_t k = 0;
      for (index_t dx = -pad; dx <= pad; ++dx) {
        const index_t xx = x + dx;
        if (xx < 0 || xx >= g.D) {
          k += index_t(ks) * ks;
          continue;
        }
        for (index_t dy = -pad; dy <= pad; ++dy) {
          const index_t yy = y + dy;
          if (yy < 0 || yy >= g.H) {
            k += ks;
            continue;
          }
          const std::int64_t row_key = g.key(bb, xx, yy, 0);
          for (index_t dz = -pad; dz <= pad; ++dz, ++k) {
            const index_t zz = z + dz;
            if (zz < 0 || zz >= g.W) continue;
            const std::int32_t i = h.find(row_key + zz);
            if (i >= 0) {
              d[std::size_t(k)].push_back(std::int32_t(o));
              s[std::size_t(k)].push_back(i);
            }
          }
        }
      }
    }
  });
  for (auto& c : cd)  // chunks that did not run (n == 0)
    if (c.empty()) c.assign(std::size_t(K), {});
  for (auto& c : cs)
    if (c.empty()) c.assign(std::size_t(K), {});
  map_detail::gather_chunks(m.fwd, cd, cs);
  // The backward view of offset k is the forward view of the mirrored offset K-1-k (the pair (o, i) at
  // offset d is the pair (i, o) at offset -d), already sorted by its destination: a copy, no sort.
  m.bwd.K = K;
  m.bwd.n_dst = m.bwd.n_src = n;
  m.bwd.off.assign(std::size_t(K + 1), 0);
  for (index_t k = 0; k < K; ++k) m.bwd.off[k + 1] = m.bwd.off[k] + m.fwd.count(K - 1 - k);
  m.bwd.dst.resize(m.fwd.dst.size());
  m.bwd.src.resize(m.fwd.src.size());
  for (index_t k = 0; k < K; ++k) {
    const index_t from = m.fwd.off[K - 1 - k], cnt = m.fwd.count(K - 1 - k), to = m.bwd.off[k];
    std::copy(m.fwd.dst.begin() + from, m.fwd.dst.begin() + from + cnt, m.bwd.dst.begin() + to);
    std::copy(m.fwd.src.begin() + from, m.fwd.src.begin() + from + cnt, m.bwd.src.begin() + to);
  }
  m.bwd.index_blocks();
  m.build_ms = map_detail::ms_since(t0);
  return m;
}

// Kernel-2, stride-2 map from fine sites to coarse sites (coarse grid = fine grid / 2): the pair
// (coarse c, fine i) at offset t = parity of i exists when i's parent cell is in the coarse set. The
// strided conv uses it as is (fwd: dst = coarse); the transposed conv onto the fine sites reads it the
// other way round (its forward is this map's bwd view).
inline KernelMap build_stride2_map(const std::int32_t* fine, index_t n_fine, const std::int32_t* /*coarse*/,
                                   index_t n_coarse, const Grid& coarse_grid, const CoordHash& coarse_hash) {
  const auto t0 = std::chrono::steady_clock::now();
  KernelMap m;
  m.kernel = 2;
  m.stride = 2;
  m.n_in = n_fine;
  m.n_out = n_coarse;
  const index_t K = 8;
  m.bwd.K = K;
  m.bwd.n_dst = n_fine;
  m.bwd.n_src = n_coarse;
  std::vector<std::vector<std::vector<std::int32_t>>> cd(1), cs(1);
  cd[0].assign(std::size_t(K), {});
  cs[0].assign(std::size_t(K), {});
  for (auto& v : cd[0]) v.reserve(std::size_t(n_fine / 4 + 8));
  for (auto& v : cs[0]) v.reserve(std::size_t(n_fine / 4 + 8));
  for (index_t i = 0; i < n_fine; ++i) {  // fine rows in order: the bwd view comes out sorted by dst
    const std::int32_t* p = fine + 4 * i;
    const std::int32_t c = coarse_hash.find(coarse_grid.key(p[0], p[1] >> 1, p[2] >> 1, p[3] >> 1));
    if (c < 0) continue;
    const index_t t = ((p[1] & 1) * 2 + (p[2] & 1)) * 2 + (p[3] & 1);
    cd[0][std::size_t(t)].push_back(std::int32_t(i));
    cs[0][std::size_t(t)].push_back(c);
  }
  map_detail::gather_chunks(m.bwd, cd, cs);
  m.fwd = map_detail::transpose(m.bwd);
  m.build_ms = map_detail::ms_since(t0);
  return m;
}

}  // namespace marionette::sparse
