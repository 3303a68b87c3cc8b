// marionette/geometry/knn.hpp: a thin wrapper over nanoflann 1.4.3 (Debian 12) for 3-D nearest neighbours.
//
// Why a wrapper: nanoflann changed its API in 1.5 (SearchParams -> SearchParameters, std::pair radius
// results -> ResultItem), again in 1.6 and 1.7 (ECOSYSTEM.md). Everything in marionette that needs
// neighbours goes through this header, so a newer nanoflann means editing only this file.
//
//   Tensor<float> pts = ...;                   // (N, C), C >= 3: columns 0..2 are xyz, the rest are ignored
//   KdTree3<float> tree(pts);                  // builds the index; shares pts' buffer (no copy)
//   Neighbor<float> nn = tree.nearest(q);      // q points at 3 values; nn.index, nn.dist_sq
//   auto five = tree.knn(q, 5);                // up to 5, ascending (dist_sq, index)
//   auto near = tree.radius(q, 0.1f);          // EUCLIDEAN radius (squared internally), ascending (dist_sq, index)
//
// Conventions
// * Distances are squared L2 in the tree's scalar type T (float trees compute in float).
// * Ties: results are ordered by (dist_sq, index). knn()/nearest() prefer the lower index among points at
//   exactly the same distance (our own result set lets equal-distance points in; nanoflann's own keeps the
//   first one found). The pruning bound is computed incrementally in floating point, so for points at
//   exactly equal distance in different leaves this preference is best effort; code that needs an exact
//   tie rule on tiny sets (e.g. the SC-score's K keypoints) uses brute force instead.
// * radius() takes the Euclidean radius r and returns points with dist_sq < r*r (strict, as nanoflann).
// * An empty point set is allowed: nearest() then throws, knn()/radius() return nothing.
#pragma once
#include <nanoflann.hpp>

#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>
#include <vector>

#include "../core/error.hpp"
#include "../core/tensor.hpp"

namespace marionette {

template <class T>
struct Neighbor {
  index_t index = -1;
  T dist_sq = T(0);
};

namespace detail {

// nanoflann's dataset adaptor over a row-major (N, stride) buffer; columns 0..2 are the coordinates.
template <class T>
struct PointRows {
  const T* data = nullptr;
  index_t count = 0;
  index_t stride = 3;
  std::size_t kdtree_get_point_count() const { return std::size_t(count); }
  T kdtree_get_pt(std::size_t i, std::size_t d) const { return data[index_t(i) * stride + index_t(d)]; }
  template <class BBox>
  bool kdtree_get_bbox(BBox&) const { return false; }  // let nanoflann compute it
};

// A k-best result set ordered by (dist, index). worstDist() reports the next float above the current
// worst once full, so that nanoflann's strict `dist < worst` test lets an equal-distance point in and
// addPoint can prefer the lower index.
template <class T>
class OrderedKnnResult {
 public:
  using DistanceType = T;
  explicit OrderedKnnResult(std::size_t capacity) : cap_(capacity) { items_.reserve(capacity); }
  std::size_t size() const { return items_.size(); }
  bool full() const { return !items_.empty() && items_.size() >= cap_; }  // never with capacity 0: nothing to compare
  bool addPoint(T dist, std::uint32_t index) {
    Neighbor<T> nb{index_t(index), dist};
    auto less = [](const Neighbor<T>& a, const Neighbor<T>& b) {
      return a.dist_sq < b.dist_sq || (a.dist_sq == b.dist_sq && a.index < b.index);
    };
    if (full() && !less(nb, items_.back())) return true;
    auto pos = std::upper_bound(items_.begin(), items_.end(), nb, less);
    items_.insert(pos, nb);
    if (items_.size() > cap_) items_.pop_back();
    return true;
  }
  T worstDist() const {
    if (!full()) return std::numeric_limits<T>::max();
    return std::nextafter(items_.back().dist_sq, std::numeric_limits<T>::max());
  }
  std::vector<Neighbor<T>>& items() { return items_; }

 private:
  std::size_t cap_;
  std::vector<Neighbor<T>> items_;
};

}  // namespace detail

// A KD-tree over the first three columns of an (N, C) tensor, C >= 3. Movable, not copyable.
template <class T>
class KdTree3 {
  static_assert(std::is_floating_point<T>::value, "KdTree3: T must be float or double");
  using Adaptor = detail::PointRows<T>;
  using Index = nanoflann::KDTreeSingleIndexAdaptor<nanoflann::L2_Simple_Adaptor<T, Adaptor, T>, Adaptor, 3,
                                                    std::uint32_t>;

 public:
  explicit KdTree3(const Tensor<T>& points, int leaf_max_size = 10) : impl_(std::make_unique<Impl>()) {
    MARIONETTE_CHECK(points.defined() && points.rank() == 2 && points.dim(1) >= 3,
                     "KdTree3: points must be (N, C) with C >= 3, got ",
                     points.defined() ? points.shape().to_string() : std::string("an undefined tensor"));
    MARIONETTE_CHECK(points.dim(0) < index_t(std::numeric_limits<std::uint32_t>::max()),
                     "KdTree3: too many points (", points.dim(0), ")");
    MARIONETTE_CHECK(leaf_max_size >= 1, "KdTree3: leaf_max_size must be >= 1, got ", leaf_max_size);
    impl_->points = points;  // keeps the buffer alive for the adaptor
    impl_->rows = Adaptor{points.data(), points.dim(0), points.dim(1)};
    impl_->index = std::make_unique<Index>(
        3, impl_->rows, nanoflann::KDTreeSingleIndexAdaptorParams(std::size_t(leaf_max_size)));
  }

  index_t size() const { return impl_->rows.count; }

  // The closest point to q[0..2]. Throws on an empty tree.
  Neighbor<T> nearest(const T* q) const {
    MARIONETTE_CHECK(size() > 0, "KdTree3::nearest: the tree is empty");
    return knn(q, 1).front();
  }

  // Up to k closest points, ascending (dist_sq, index).
  std::vector<Neighbor<T>> knn(const T* q, int k) const {
    MARIONETTE_CHECK(k >= 0, "KdTree3::knn: k must be >= 0, got ", k);
    if (k == 0 || size() == 0) return {};
    detail::OrderedKnnResult<T> result(std::size_t(std::min<index_t>(k, size())));
    impl_->index->findNeighbors(result, q, nanoflann::SearchParams());
    return std::move(result.items());
  }

  // Points with squared distance < radius^2, ascending (dist_sq, index). `radius` is Euclidean.
  std::vector<Neighbor<T>> radius(const T* q, T radius) const {
    MARIONETTE_CHECK(radius >= T(0), "KdTree3::radius: radius must be >= 0, got ", radius);
    std::vector<Neighbor<T>> out;
    if (size() == 0) return out;
    std::vector<std::pair<std::uint32_t, T>> found;
    nanoflann::SearchParams params;
    params.sorted = false;  // we sort by (dist, index) ourselves; nanoflann's sort ignores the index
    impl_->index->radiusSearch(q, radius * radius, found, params);
    out.reserve(found.size());
    for (const auto& p : found) out.push_back(Neighbor<T>{index_t(p.first), p.second});
    std::sort(out.begin(), out.end(), [](const Neighbor<T>& a, const Neighbor<T>& b) {
      return a.dist_sq < b.dist_sq || (a.dist_sq == b.dist_sq && a.index < b.index);
    });
    return out;
  }

 private:
  struct Impl {
    Tensor<T> points;
    Adaptor rows;
    std::unique_ptr<Index> index;  // refers to `rows`, which lives at a stable address inside Impl
  };
  std::unique_ptr<Impl> impl_;
};

}  // namespace marionette
