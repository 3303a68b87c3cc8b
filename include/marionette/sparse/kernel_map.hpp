// marionette/sparse/kernel_map.hpp: kernel maps, the (output row, input row) pairs of a sparse
// convolution, one list per kernel offset (MinkowskiEngine / torchsparse), built from coordinates only.
//
// A convolution from an input site set to an output site set is, for every kernel offset k (the dense
// kernel tap, k = (tx*ks + ty)*ks + tz, the weight layout of ops/conv3d.hpp), a list of pairs
// (out row o, in row i) whose sites are related by that tap:
//   submanifold, kernel ks odd:    in site = out site + (t - (ks-1)/2) per axis  (output sites = input sites)
//   strided, kernel 2 stride 2:    in site = 2 * out site + t                     (output = coarse cells)
//   transposed, kernel 2 stride 2: the strided map read the other way round      (output = the fine sites)
// so that y[o] = b + sum over k and pairs (o, i) of x[i] · A_k is exactly the dense convolution read at
// the output sites (A_k the (Ci, Co) slice of the weight at tap k).
//
// Each map has two views (PairView), both sorted by their destination row inside every offset:
//   forward:  dst = output row, src = input row   (forward: out += in · A_k; also the weight gradient)
//   backward: dst = input row,  src = output row  (backward-data: din += dout · A_kᵀ)
// Inside one offset a destination row appears at most once, so threads that own disjoint ranges of
// destination rows scatter without atomics; `blk` indexes each offset's pairs by blocks of kBlock
// destination rows, so a kernel walks (block, offset) ranges without searching. A destination row adds
// its offsets in offset order whatever the thread count: results are deterministic.
// For a submanifold map the backward view of offset k is the forward list of the mirrored offset
// K-1-k (the pair (o, i) at offset d is the pair (i, o) at offset -d), so it is not stored.
//
// Building a map is separate from applying it (kernels/cpu/sparse_conv3d.hpp); sparse/coords.hpp caches
// the maps of a coordinate set per (kernel, stride), so stacked layers at one resolution share them.
// The pair arrays come from the caching allocator with sizes rounded to a geometric grid, so maps of
// slightly different sizes from step to step reuse the same memory instead of faulting in fresh pages
// (~10 us per 4 KiB page on this machine, shared/PERF.md).
#pragma once
#include <algorithm>
#include <chrono>
#include <cstdint>
#include <new>
#include <ostream>
#include <vector>

#include "../core/parallel.hpp"
#include "../core/storage.hpp"
#include "coord_hash.hpp"

namespace marionette::sparse {

// std::allocator replacement: the caching allocator, geometric size classes above 64 KiB (4 per octave,
// <= 25% slack), and default-initialisation on resize (no zero fill of arrays that are written anyway).
template <class T>
struct CachedAlloc {
  using value_type = T;
  CachedAlloc() = default;
  template <class U>
  CachedAlloc(const CachedAlloc<U>&) {}
  static std::size_t bucket(std::size_t bytes) {
    if (bytes <= (std::size_t(64) << 10)) return bytes;
    int lg = 0;
    while ((std::size_t(2) << lg) <= bytes) ++lg;
    const std::size_t step = std::size_t(1) << (lg - 2);
    return (bytes + step - 1) / step * step;
  }
  T* allocate(std::size_t n) { return static_cast<T*>(CachingAllocator::instance().allocate(bucket(n * sizeof(T)))); }
  void deallocate(T* p, std::size_t n) { CachingAllocator::instance().deallocate(p, bucket(n * sizeof(T))); }
  template <class U, class... Args>
  void construct(U* p, Args&&... args) {
    if constexpr (sizeof...(Args) == 0) ::new (static_cast<void*>(p)) U;
    else ::new (static_cast<void*>(p)) U(std::forward<Args>(args)...);
  }
  template <class U>
  bool operator==(const CachedAlloc<U>&) const { return true; }
  template <class U>
  bool operator!=(const CachedAlloc<U>&) const { return false; }
};
template <class T>
using cvector = std::vector<T, CachedAlloc<T>>;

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

// The stored pairs of one direction of a kernel map.
struct PairList {
  static constexpr index_t kBlock = 256;  // destination rows per block
  index_t K = 0;                          // kernel offsets
  index_t n_dst = 0, n_src = 0;           // rows of the destination and source sets
  std::vector<index_t> off;               // (K + 1): offset k owns pairs [off[k], off[k+1])
  cvector<std::int32_t> dst, src;         // the pairs, sorted by dst inside every offset
  std::vector<index_t> blk;               // (K, blocks() + 1): first pair of offset k with dst >= b*kBlock

  index_t blocks() const { return (n_dst + kBlock - 1) / kBlock; }
  index_t pairs() const { return off.empty() ? 0 : off.back(); }

  // Fills blk from dst/off (dst sorted inside each offset).
  void index_blocks() {
    const index_t nb = blocks();
    blk.assign(std::size_t(K * (nb + 1)), 0);
    for (index_t k = 0; k < K; ++k) {
      index_t p = off[k];
      for (index_t b = 0; b < nb; ++b) {
        const index_t lo = b * kBlock;
        while (p < off[k + 1] && dst[std::size_t(p)] < lo) ++p;
        blk[std::size_t(k * (nb + 1) + b)] = p;
      }
      blk[std::size_t(k * (nb + 1) + nb)] = off[k + 1];
    }
  }
};

// One direction of a map as the kernels read it: offset k's pairs are list k of `pl`, or, for a
// mirrored (submanifold backward) view, list K-1-k.
struct PairView {
  const PairList* pl = nullptr;
  bool mirror = false;
  index_t K() const { return pl->K; }
  index_t n_dst() const { return pl->n_dst; }
  index_t n_src() const { return pl->n_src; }
  index_t blocks() const { return pl->blocks(); }
  index_t pairs() const { return pl->pairs(); }
  index_t list(index_t k) const { return mirror ? pl->K - 1 - k : k; }
  index_t begin(index_t k) const { return pl->off[list(k)]; }
  index_t end(index_t k) const { return pl->off[list(k) + 1]; }
  index_t count(index_t k) const { return end(k) - begin(k); }
  // Pairs of offset k whose destination lies in block b: [block_begin, block_end).
  index_t block_begin(index_t k, index_t b) const { return pl->blk[std::size_t(list(k) * (blocks() + 1) + b)]; }
  index_t block_end(index_t k, index_t b) const { return pl->blk[std::size_t(list(k) * (blocks() + 1) + b + 1)]; }
  const std::int32_t* dst() const { return pl->dst.data(); }
  const std::int32_t* src() const { return pl->src.data(); }
};

struct KernelMap {
  int kernel = 0, stride = 0;
  index_t n_in = 0, n_out = 0;
  PairList out_sorted;  // dst = output rows
  PairList in_sorted;   // dst = input rows; empty for a submanifold map (the mirror of out_sorted)
  bool mirrored = false;
  double build_ms = 0;  // wall time of the build (reported by the benchmark)

  PairView forward_view() const { return {&out_sorted, false}; }
  PairView backward_view() const { return mirrored ? PairView{&out_sorted, true} : PairView{&in_sorted, false}; }
  index_t offsets() const { return out_sorted.K; }
  index_t pairs() const { return out_sorted.pairs(); }
};

namespace map_detail {

// Map builds below this many candidate neighbours (sites x offsets) run on the calling thread.
constexpr index_t kParallelMinProbes = index_t(1) << 16;

inline double ms_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

// Pairs found by one chunk of destination rows, in destination order: offsets and (dst, src).
struct ChunkPairs {
  cvector<std::uint16_t> k;
  cvector<std::int32_t> ds;  // dst, src interleaved
  std::vector<index_t> count;  // per offset
};

// Joins chunks (in order) into `pl`: counting sort by offset, keeping each chunk's destination order,
// so every offset's list is sorted by dst. The scatter runs one chunk per thread.
inline void join_chunks(PairList& pl, std::vector<ChunkPairs>& ch) {
  const index_t K = pl.K;
  pl.off.assign(std::size_t(K + 1), 0);
  for (const auto& c : ch)
    for (index_t k = 0; k < K; ++k) pl.off[k + 1] += c.count[std::size_t(k)];
  for (index_t k = 0; k < K; ++k) pl.off[k + 1] += pl.off[k];
  std::vector<std::vector<index_t>> cur(ch.size(), std::vector<index_t>(std::size_t(K)));
  for (index_t k = 0; k < K; ++k) {
    index_t p = pl.off[k];
    for (std::size_t c = 0; c < ch.size(); ++c) {
      cur[c][std::size_t(k)] = p;
      p += ch[c].count[std::size_t(k)];
    }
  }
  pl.dst.resize(std::size_t(pl.pairs()));
  pl.src.resize(std::size_t(pl.pairs()));
  parallel_for(0, index_t(ch.size()), pl.pairs() < map_detail::kParallelMinProbes ? index_t(ch.size()) : 1,
               [&](index_t c0, index_t c1) {
    for (index_t c = c0; c < c1; ++c) {
      const ChunkPairs& cp = ch[std::size_t(c)];
      std::vector<index_t>& cc = cur[std::size_t(c)];
      for (std::size_t j = 0; j < cp.k.size(); ++j) {
        const index_t p = cc[cp.k[j]]++;
        pl.dst[std::size_t(p)] = cp.ds[2 * j];
        pl.src[std::size_t(p)] = cp.ds[2 * j + 1];
      }
    }
  });
  pl.index_blocks();
}

}  // namespace map_detail

// Submanifold map of kernel ks (odd) on one site set: coords (n, 4) = (b, x, y, z), h the hash of its
// keys. Neighbours outside the grid are absent (the dense op's zero padding).
//
// Rows in key order (`keys` non-null: the sorted keys, as every set from from_dense or downsampled()
// has them): a merge join, no hashing. For a fixed (dx, dy) the neighbour column's key range
// [key(b, x+dx, y+dy, z-pad), key(..., z+pad)] only moves forward as the output rows go up, so one
// cursor per (dx, dy) walks the key array once, and the rows it passes over are the ks z-neighbours,
// found in output order: each offset's list comes out sorted by dst. Sequential reads only; the
// ks^2 passes run in parallel. Otherwise (rows in any order): ks^3 hash lookups per site, in parallel
// over chunks of output rows, joined in order.
inline KernelMap build_submanifold_map(const std::int32_t* coords, index_t n, const Grid& g, const CoordHash& h,
                                       int ks, const std::int64_t* keys = nullptr) {
  const auto t0 = std::chrono::steady_clock::now();
  MARIONETTE_CHECK(ks >= 1 && ks % 2 == 1 && ks <= 15, "submanifold map: kernel size ", ks, " must be odd and <= 15");
  KernelMap m;
  m.kernel = ks;
  m.stride = 1;
  m.n_in = m.n_out = n;
  m.mirrored = true;
  const index_t K = index_t(ks) * ks * ks, pad = (ks - 1) / 2;
  PairList& pl = m.out_sorted;
  pl.K = K;
  pl.n_dst = pl.n_src = n;
  if (keys) {
    // Per offset, room for n pairs (an offset pairs each output row at most once), (dst, src) interleaved.
    std::vector<cvector<std::int32_t>> lists(static_cast<std::size_t>(K));
    std::vector<index_t> cnt(static_cast<std::size_t>(K), 0);
    const index_t passes = index_t(ks) * ks;
    parallel_for(0, passes, n * K < map_detail::kParallelMinProbes ? passes : 1, [&](index_t p0, index_t p1) {
      for (index_t pass = p0; pass < p1; ++pass) {
        const index_t dx = pass / ks - pad, dy = pass % ks - pad, kbase = pass * ks;
        std::int32_t* out[16];
        index_t* c = cnt.data() + kbase;
        for (index_t dz = 0; dz < ks; ++dz) {
          lists[std::size_t(kbase + dz)].resize(std::size_t(2 * n));
          out[dz] = lists[std::size_t(kbase + dz)].data();
        }
        index_t cur = 0;
        for (index_t o = 0; o < n; ++o) {
          const std::int32_t* p = coords + 4 * o;
          const index_t xx = p[1] + dx, yy = p[2] + dy, z = p[3];
          if (xx < 0 || xx >= g.D || yy < 0 || yy >= g.H) continue;
          const std::int64_t base = g.key(p[0], xx, yy, 0);
          const std::int64_t lo = base + std::max<index_t>(0, z - pad), hi = base + std::min<index_t>(g.W - 1, z + pad);
          while (cur < n && keys[cur] < lo) ++cur;
          for (index_t r = cur; r < n && keys[r] <= hi; ++r) {
            const index_t dz = index_t(keys[r] - base) - z + pad;
            std::int32_t* q = out[dz] + 2 * c[dz]++;
            q[0] = std::int32_t(o);
            q[1] = std::int32_t(r);
          }
        }
      }
    });
    pl.off.assign(std::size_t(K + 1), 0);
    for (index_t k = 0; k < K; ++k) pl.off[k + 1] = pl.off[k] + cnt[std::size_t(k)];
    pl.dst.resize(std::size_t(pl.pairs()));
    pl.src.resize(std::size_t(pl.pairs()));
    parallel_for(0, K, pl.pairs() < map_detail::kParallelMinProbes ? K : 1, [&](index_t k0, index_t k1) {
      for (index_t k = k0; k < k1; ++k) {
        const auto& l = lists[std::size_t(k)];
        for (std::size_t j = 0, q = std::size_t(pl.off[k]); j < std::size_t(2 * cnt[std::size_t(k)]); j += 2, ++q) {
          pl.dst[q] = l[j];
          pl.src[q] = l[j + 1];
        }
      }
    });
    pl.index_blocks();
    m.build_ms = map_detail::ms_since(t0);
    return m;
  }
  const index_t kGrain = std::max<index_t>(256, map_detail::kParallelMinProbes / K);
  std::vector<map_detail::ChunkPairs> ch(std::size_t(std::max(1, parallel_chunks(n, kGrain))));
  for (auto& c : ch) c.count.assign(std::size_t(K), 0);
  parallel_for_chunks(0, n, kGrain, [&](index_t b, index_t e, int ci) {
    map_detail::ChunkPairs& cp = ch[std::size_t(ci)];
    cp.k.reserve(std::size_t((e - b) * std::min<index_t>(K, 32)));
    cp.ds.reserve(cp.k.capacity() * 2);
    for (index_t o = b; o < e; ++o) {
      const std::int32_t* p = coords + 4 * o;
      const index_t bb = p[0], x = p[1], y = p[2], z = p[3];
      for (index_t dx = -pad; dx <= pad; ++dx) {
        const index_t xx = x + dx;
        if (xx < 0 || xx >= g.D) continue;
        for (index_t dy = -pad; dy <= pad; ++dy) {
          const index_t yy = y + dy;
          if (yy < 0 || yy >= g.H) continue;
          const index_t kbase = ((dx + pad) * ks + (dy + pad)) * ks + pad - z;  // + zz gives the offset
          const std::int64_t row_key = g.key(bb, xx, yy, 0);
          for (index_t zz = std::max<index_t>(0, z - pad); zz <= std::min<index_t>(g.W - 1, z + pad); ++zz) {
            const std::int32_t i = h.find(row_key + zz);
            if (i < 0) continue;
            cp.k.push_back(std::uint16_t(kbase + zz));
            cp.ds.push_back(std::int32_t(o));
            cp.ds.push_back(i);
            ++cp.count[std::size_t(kbase + zz)];
          }
        }
      }
    }
  });
  map_detail::join_chunks(pl, ch);
  m.build_ms = map_detail::ms_since(t0);
  return m;
}

// Kernel-2, stride-2 map from fine sites to coarse sites (coarse grid = fine grid / 2): the pair
// (coarse c, fine i) at offset t = parity of i exists when i's parent cell is in the coarse set. The
// strided conv uses it as is; the transposed conv onto the fine sites reads it the other way round
// (its forward is this map's backward view).
inline KernelMap build_stride2_map(const std::int32_t* fine, index_t n_fine, index_t n_coarse, const Grid& coarse_grid,
                                   const CoordHash& coarse_hash) {
  const auto t0 = std::chrono::steady_clock::now();
  KernelMap m;
  m.kernel = 2;
  m.stride = 2;
  m.n_in = n_fine;
  m.n_out = n_coarse;
  const index_t K = 8;
  // One pass over the fine rows finds every pair: per fine row its coarse row (or -1) and parity.
  cvector<std::int32_t> parent(static_cast<std::size_t>(n_fine));
  cvector<std::uint8_t> parity(static_cast<std::size_t>(n_fine));
  parallel_for(0, n_fine, 16384, [&](index_t b, index_t e) {
    for (index_t i = b; i < e; ++i) {
      const std::int32_t* p = fine + 4 * i;
      parent[std::size_t(i)] = coarse_hash.find(coarse_grid.key(p[0], p[1] >> 1, p[2] >> 1, p[3] >> 1));
      parity[std::size_t(i)] = std::uint8_t(((p[1] & 1) * 2 + (p[2] & 1)) * 2 + (p[3] & 1));
    }
  });
  // in_sorted (dst = fine): fine rows in order.
  std::vector<map_detail::ChunkPairs> ch(1);
  ch[0].count.assign(std::size_t(K), 0);
  ch[0].k.reserve(std::size_t(n_fine));
  ch[0].ds.reserve(std::size_t(2 * n_fine));
  for (index_t i = 0; i < n_fine; ++i) {
    if (parent[std::size_t(i)] < 0) continue;
    ch[0].k.push_back(parity[std::size_t(i)]);
    ch[0].ds.push_back(std::int32_t(i));
    ch[0].ds.push_back(parent[std::size_t(i)]);
    ++ch[0].count[parity[std::size_t(i)]];
  }
  m.in_sorted.K = K;
  m.in_sorted.n_dst = n_fine;
  m.in_sorted.n_src = n_coarse;
  map_detail::join_chunks(m.in_sorted, ch);
  // out_sorted (dst = coarse): inside one offset every coarse row has at most one child, so a counting
  // sort by coarse row per offset (a slot per coarse row) orders them.
  m.out_sorted.K = K;
  m.out_sorted.n_dst = n_coarse;
  m.out_sorted.n_src = n_fine;
  m.out_sorted.off = m.in_sorted.off;
  m.out_sorted.dst.resize(m.in_sorted.dst.size());
  m.out_sorted.src.resize(m.in_sorted.src.size());
  parallel_for(0, K, n_fine < 16384 ? K : 1, [&](index_t k0, index_t k1) {
    cvector<std::int32_t> slot(static_cast<std::size_t>(n_coarse));
    for (index_t k = k0; k < k1; ++k) {
      std::fill(slot.begin(), slot.end(), -1);
      for (index_t p = m.in_sorted.off[k]; p < m.in_sorted.off[k + 1]; ++p)
        slot[std::size_t(m.in_sorted.src[std::size_t(p)])] = m.in_sorted.dst[std::size_t(p)];
      index_t q = m.out_sorted.off[k];
      for (index_t c = 0; c < n_coarse; ++c)
        if (slot[std::size_t(c)] >= 0) {
          m.out_sorted.dst[std::size_t(q)] = std::int32_t(c);
          m.out_sorted.src[std::size_t(q)] = slot[std::size_t(c)];
          ++q;
        }
    }
  });
  m.out_sorted.index_blocks();
  m.build_ms = map_detail::ms_since(t0);
  return m;
}

}  // namespace marionette::sparse
