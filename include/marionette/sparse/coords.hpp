// marionette/sparse/coords.hpp: CoordSet, the immutable set of active sites of a sparse tensor, with
// its coordinate hash and the kernel maps computed from it (cached).
//
//   auto cs = sparse::CoordSet::make({0,1,2,3, 0,1,2,4}, {1, 8, 8, 8});    // (b, x, y, z) per row
//   auto cs = sparse::CoordSet::from_dense(vox);   // nonzero cells of a (B, C, D, H, W) tensor, dense order
//   auto m  = cs->kernel_map(3, 1);                // submanifold 3x3x3 map, built once, then shared
//   auto co = cs->downsampled();                   // the coarse cells (grid / 2) that hold any site
//   auto m2 = cs->kernel_map(2, 2);                // kernel-2 stride-2 map onto co
//
// Sparse tensors hold a shared_ptr<const CoordSet>; ops that keep the sites (submanifold convs, norms,
// activations) pass the same pointer on, so every layer at one resolution finds the maps already built.
// downsampled() is cached too, so the coarse set of a fine set is one object, and a transposed conv
// from it back onto the fine set reuses the strided conv's map. The caches are guarded by a mutex;
// the coordinates themselves never change after make().
#pragma once
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <utility>
#include <vector>

#include "../core/tensor.hpp"
#include "kernel_map.hpp"

namespace marionette::sparse {

class CoordSet {
  struct Private {};

 public:
  // Checks every row against the grid and for duplicates (both are marionette::Error naming `who`).
  // coords holds 4 int32 per row: (b, x, y, z).
  static std::shared_ptr<const CoordSet> make(std::vector<std::int32_t> coords, const Grid& g,
                                              const std::string& who = "CoordSet") {
    MARIONETTE_CHECK(g.B >= 1 && g.D >= 1 && g.H >= 1 && g.W >= 1, who, ": grid ", g, " must have positive extents");
    MARIONETTE_CHECK(coords.size() % 4 == 0, who, ": ", coords.size(),
                     " coordinate values are not rows of 4 (b, x, y, z)");
    auto cs = std::make_shared<CoordSet>(Private{}, std::move(coords), g);
    const index_t n = cs->size();
    cs->hash_.reserve(n);
    std::int64_t prev = -1;
    for (index_t r = 0; r < n; ++r) {
      const std::int32_t* p = cs->coord(r);
      MARIONETTE_CHECK(p[0] >= 0 && p[0] < g.B && p[1] >= 0 && p[1] < g.D && p[2] >= 0 && p[2] < g.H && p[3] >= 0 &&
                           p[3] < g.W,
                       who, ": coordinate row ", r, " (", p[0], ", ", p[1], ", ", p[2], ", ", p[3],
                       ") is outside the grid ", g);
      const std::int64_t key = g.key(p[0], p[1], p[2], p[3]);
      if (!cs->hash_.insert(key, std::int32_t(r)))
        fail(who, ": duplicate coordinate (", p[0], ", ", p[1], ", ", p[2], ", ", p[3], ") at rows ",
             cs->hash_.find(key), " and ", r);
      cs->sorted_ = cs->sorted_ && key > prev;
      prev = key;
    }
    return cs;
  }

  // The cells of a (B, C, D, H, W) tensor where any channel is nonzero, in dense memory order.
  template <class T>
  static std::shared_ptr<const CoordSet> from_dense(const Tensor<T>& dense) {
    MARIONETTE_CHECK(dense.rank() == 5, "CoordSet::from_dense: expected (B, C, D, H, W), got shape ", dense.shape());
    const Grid g{dense.dim(0), dense.dim(2), dense.dim(3), dense.dim(4)};
    const index_t C = dense.dim(1), S = g.D * g.H * g.W;
    std::vector<std::int32_t> c;
    for (index_t b = 0; b < g.B; ++b) {
      const T* base = dense.data() + b * C * S;
      for (index_t s = 0; s < S; ++s) {
        bool any = false;
        for (index_t ch = 0; ch < C && !any; ++ch) any = base[ch * S + s] != T(0);
        if (!any) continue;
        const index_t z = s % g.W, y = (s / g.W) % g.H, x = s / (g.W * g.H);
        c.insert(c.end(), {std::int32_t(b), std::int32_t(x), std::int32_t(y), std::int32_t(z)});
      }
    }
    return make(std::move(c), g, "CoordSet::from_dense");
  }

  CoordSet(Private, std::vector<std::int32_t> coords, const Grid& g) : coords_(std::move(coords)), grid_(g) {}
  CoordSet(const CoordSet&) = delete;
  CoordSet& operator=(const CoordSet&) = delete;

  index_t size() const { return index_t(coords_.size() / 4); }
  const Grid& grid() const { return grid_; }
  const std::vector<std::int32_t>& coords() const { return coords_; }
  const std::int32_t* coord(index_t row) const { return coords_.data() + 4 * row; }
  std::int64_t key(index_t row) const {
    const std::int32_t* p = coord(row);
    return grid_.key(p[0], p[1], p[2], p[3]);
  }
  const CoordHash& hash() const { return hash_; }
  // True when the rows are in key (dense memory) order, as from_dense and downsampled() make them.
  bool sorted() const { return sorted_; }
  // Row of site (b, x, y, z), or -1 (also for sites outside the grid).
  std::int32_t find(index_t b, index_t x, index_t y, index_t z) const {
    if (b < 0 || b >= grid_.B || x < 0 || x >= grid_.D || y < 0 || y >= grid_.H || z < 0 || z >= grid_.W) return -1;
    return hash_.find(grid_.key(b, x, y, z));
  }
  // Active sites per batch element.
  std::vector<index_t> batch_counts() const {
    std::vector<index_t> n(std::size_t(grid_.B), 0);
    for (index_t r = 0; r < size(); ++r) ++n[std::size_t(coord(r)[0])];
    return n;
  }
  // Same grid and the same sites in the same row order (what makes two feature matrices line up).
  bool equals(const CoordSet& o) const { return this == &o || (grid_ == o.grid_ && coords_ == o.coords_); }

  // ---- cached maps ---------------------------------------------------------------------------------
  // stride 1: the submanifold map of kernel `kernel` (odd) on this set; kernel 2 stride 2: the map from
  // this set onto downsampled(). Built on first use, then shared.
  std::shared_ptr<const KernelMap> kernel_map(int kernel, int stride) const {
    if (stride == 1) {
      MARIONETTE_CHECK(kernel >= 1 && kernel % 2 == 1, "CoordSet::kernel_map: a submanifold kernel must be odd, got ",
                       kernel);
      std::lock_guard<std::mutex> lock(mu_);
      auto& m = submanifold_[kernel];
      if (!m) {
        std::vector<std::int64_t> keys;
        if (sorted_) {
          keys.resize(std::size_t(size()));
          for (index_t r = 0; r < size(); ++r) keys[std::size_t(r)] = key(r);
        }
        m = std::make_shared<KernelMap>(
            build_submanifold_map(coords_.data(), size(), grid_, hash_, kernel, sorted_ ? keys.data() : nullptr));
      }
      return m;
    }
    MARIONETTE_CHECK(kernel == 2 && stride == 2, "CoordSet::kernel_map: only submanifold (stride 1) and kernel 2 ",
                     "stride 2 maps exist, asked for kernel ", kernel, " stride ", stride);
    return stride2_map(downsampled());
  }

  // The coarse cells (b, x/2, y/2, z/2) that hold any site, on the grid (B, D/2, H/2, W/2), in dense
  // order. D, H and W must be even (as for a dense kernel-2 stride-2 conv to cover every cell).
  std::shared_ptr<const CoordSet> downsampled() const {
    std::lock_guard<std::mutex> lock(mu_);
    if (coarse_) return coarse_;
    MARIONETTE_CHECK(grid_.D % 2 == 0 && grid_.H % 2 == 0 && grid_.W % 2 == 0,
                     "sparse downsample (kernel 2, stride 2): grid ", grid_, " must have even extents");
    const Grid cg{grid_.B, grid_.D / 2, grid_.H / 2, grid_.W / 2};
    std::vector<std::int64_t> keys(static_cast<std::size_t>(size()));
    for (index_t r = 0; r < size(); ++r) {
      const std::int32_t* p = coord(r);
      keys[std::size_t(r)] = cg.key(p[0], p[1] >> 1, p[2] >> 1, p[3] >> 1);
    }
    std::sort(keys.begin(), keys.end());
    keys.erase(std::unique(keys.begin(), keys.end()), keys.end());
    std::vector<std::int32_t> c(keys.size() * 4);
    for (std::size_t r = 0; r < keys.size(); ++r) {
      std::int64_t k = keys[r];
      c[4 * r + 3] = std::int32_t(k % cg.W);
      k /= cg.W;
      c[4 * r + 2] = std::int32_t(k % cg.H);
      k /= cg.H;
      c[4 * r + 1] = std::int32_t(k % cg.D);
      c[4 * r + 0] = std::int32_t(k / cg.D);
    }
    coarse_ = make(std::move(c), cg, "sparse downsample");
    return coarse_;
  }

  // The kernel-2 stride-2 map from this (fine) set onto `coarse`, whose grid must be this grid / 2.
  // Pairs exist for fine sites whose parent cell is in `coarse`. Cached per coarse set.
  std::shared_ptr<const KernelMap> stride2_map(const std::shared_ptr<const CoordSet>& coarse) const {
    MARIONETTE_CHECK(coarse != nullptr, "sparse stride-2 map: undefined coarse set");
    const Grid& cg = coarse->grid();
    MARIONETTE_CHECK(cg.B == grid_.B && 2 * cg.D == grid_.D && 2 * cg.H == grid_.H && 2 * cg.W == grid_.W,
                     "sparse stride-2 map: the coarse grid ", cg, " is not half the fine grid ", grid_);
    std::lock_guard<std::mutex> lock(mu_);
    for (auto it = stride2_.begin(); it != stride2_.end();) {  // drop entries whose coarse set is gone
      if (it->first.expired()) it = stride2_.erase(it);
      else if (it->first.lock() == coarse) return it->second;
      else ++it;
    }
    auto m = std::make_shared<KernelMap>(build_stride2_map(coords_.data(), size(), coarse->size(), cg, coarse->hash()));
    stride2_.emplace_back(coarse, m);
    return m;
  }

  // Drops every cached map and the cached coarse set (the benchmark uses this to time map building).
  void clear_cache() const {
    std::lock_guard<std::mutex> lock(mu_);
    submanifold_.clear();
    stride2_.clear();
    coarse_.reset();
  }

 private:
  std::vector<std::int32_t> coords_;
  Grid grid_;
  CoordHash hash_;
  bool sorted_ = true;
  mutable std::mutex mu_;
  mutable std::map<int, std::shared_ptr<const KernelMap>> submanifold_;
  mutable std::vector<std::pair<std::weak_ptr<const CoordSet>, std::shared_ptr<const KernelMap>>> stride2_;
  mutable std::shared_ptr<const CoordSet> coarse_;
};

using CoordSetPtr = std::shared_ptr<const CoordSet>;

}  // namespace marionette::sparse
