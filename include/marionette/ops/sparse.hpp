// marionette/ops/sparse.hpp: differentiable moves between dense grids and sparse tensors, and the
// row-wise ops on sparse features (activations, sums and concatenation on equal coordinate sets).
//
//   SparseTensor<T> s = sparse::to_sparse(dense);         // dense (B, C, D, H, W): sites = nonzero cells
//   SparseTensor<T> s = sparse::to_sparse(dense, coords); // the features of dense read at given sites
//   Var<T> d = sparse::to_dense(s);                       // (B, C, D, H, W), zeros at inactive cells
//   sparse::leaky_relu(s), sparse::add(a, b), sparse::concat({a, b})   // same sites, rows line up
//
// to_sparse gathers (its backward scatters into the dense gradient), to_dense scatters (its backward
// gathers). Both are parallel over sites, each site one row: no races.
#pragma once
#include <string>
#include <vector>

#include "../autograd/tape.hpp"
#include "../sparse/sparse_tensor.hpp"
#include "elementwise.hpp"
#include "shape.hpp"
#include "unary.hpp"

namespace marionette::sparse {

namespace detail {
constexpr index_t kSiteGrain = 8192;  // sites per chunk below which a gather/scatter runs on one thread

inline void check_dense_grid(const char* op, const Shape& s, const Grid& g) {
  MARIONETTE_CHECK(s.rank() == 5 && s[0] == g.B && s[2] == g.D && s[3] == g.H && s[4] == g.W, op, ": dense shape ", s,
                   " does not match the coordinate grid ", g, " (expected (", g.B, ", C, ", g.D, ", ", g.H, ", ", g.W,
                   "))");
}

// fn(row, offset of the site in a (B, C, D, H, W) buffer at channel 0, channel stride)
template <class F>
void for_sites(const CoordSet& cs, index_t C, const F& fn) {
  const Grid& g = cs.grid();
  const index_t S = g.D * g.H * g.W;
  parallel_for(0, cs.size(), kSiteGrain, [&](index_t b, index_t e) {
    for (index_t r = b; r < e; ++r) {
      const std::int32_t* p = cs.coord(r);
      fn(r, (index_t(p[0]) * C * S) + (index_t(p[1]) * g.H + p[2]) * g.W + p[3], S);
    }
  });
}
}  // namespace detail

// The features of `dense` (B, C, D, H, W) at the sites of `coords` (its grid must match).
template <class T>
SparseTensor<T> to_sparse(const Var<T>& dense, CoordSetPtr coords) {
  MARIONETTE_CHECK(dense.defined() && coords != nullptr, "to_sparse: undefined dense input or coordinate set");
  detail::check_dense_grid("to_sparse", dense.shape(), coords->grid());
  const index_t C = dense.dim(1), N = coords->size();
  Tensor<T> f({N, C});
  {
    const T* d = dense.value().data();
    T* o = f.data();
    detail::for_sites(*coords, C, [&](index_t r, index_t base, index_t S) {
      for (index_t c = 0; c < C; ++c) o[r * C + c] = d[base + c * S];
    });
  }
  Var<T> fv = make_result<T>(std::move(f), "to_sparse", {dense}, [dense, coords, C](const Tensor<T>& df) {
    T* g = dense.grad_buffer().data();
    const T* s = df.data();
    detail::for_sites(*coords, C, [&](index_t r, index_t base, index_t S) {
      for (index_t c = 0; c < C; ++c) g[base + c * S] += s[r * C + c];
    });
  });
  return SparseTensor<T>(std::move(coords), std::move(fv), "to_sparse");
}

// The nonzero cells of `dense` (any channel nonzero) as a sparse tensor, rows in dense memory order.
template <class T>
SparseTensor<T> to_sparse(const Var<T>& dense) {
  MARIONETTE_CHECK(dense.defined() && dense.rank() == 5, "to_sparse: expected a dense (B, C, D, H, W) input, got ",
                   dense.defined() ? dense.shape().to_string() : std::string("an undefined Var"));
  return to_sparse(dense, CoordSet::from_dense(dense.value()));
}

// (B, C, D, H, W) with the features at the active sites and zeros elsewhere.
template <class T>
Var<T> to_dense(const SparseTensor<T>& x) {
  MARIONETTE_CHECK(x.defined(), "to_dense: undefined sparse tensor");
  const Grid& g = x.grid();
  const index_t C = x.channels();
  Tensor<T> d = Tensor<T>::zeros({g.B, C, g.D, g.H, g.W});
  {
    T* o = d.data();
    const T* f = x.feats.value().data();
    detail::for_sites(*x.coords, C, [&](index_t r, index_t base, index_t S) {
      for (index_t c = 0; c < C; ++c) o[base + c * S] = f[r * C + c];
    });
  }
  return make_result<T>(std::move(d), "to_dense", {x.feats}, [feats = x.feats, coords = x.coords, C](const Tensor<T>& dd) {
    T* g = feats.grad_buffer().data();
    const T* s = dd.data();
    detail::for_sites(*coords, C, [&](index_t r, index_t base, index_t S) {
      for (index_t c = 0; c < C; ++c) g[r * C + c] += s[base + c * S];
    });
  });
}

// ---- row-wise ops on equal coordinate sets ---------------------------------------------------------------
namespace detail {
template <class T>
void check_same_sites(const char* op, const SparseTensor<T>& a, const SparseTensor<T>& b) {
  MARIONETTE_CHECK(a.defined() && b.defined(), op, ": undefined sparse tensor");
  MARIONETTE_CHECK(a.coords->equals(*b.coords), op, ": the coordinate sets differ (", a.size(), " sites on grid ",
                   a.grid(), " vs ", b.size(), " sites on grid ", b.grid(), "); features only line up on equal sets");
}
}  // namespace detail

template <class T>
SparseTensor<T> leaky_relu(const SparseTensor<T>& x, T slope = T(0.01)) {
  return x.with_feats(marionette::leaky_relu(x.feats, slope));
}

template <class T>
SparseTensor<T> add(const SparseTensor<T>& a, const SparseTensor<T>& b) {
  detail::check_same_sites("sparse::add", a, b);
  MARIONETTE_CHECK(a.channels() == b.channels(), "sparse::add: features of shape ", a.feats.shape(), " and ",
                   b.feats.shape(), " differ");
  return a.with_feats(a.feats + b.feats);
}

// Features side by side (channels of xs[0], then xs[1], ...).
template <class T>
SparseTensor<T> concat(const std::vector<SparseTensor<T>>& xs) {
  MARIONETTE_CHECK(!xs.empty(), "sparse::concat: no inputs");
  std::vector<Var<T>> f;
  for (const auto& x : xs) {
    detail::check_same_sites("sparse::concat", xs[0], x);
    f.push_back(x.feats);
  }
  return xs[0].with_feats(marionette::concat<T>(f, 1));
}

}  // namespace marionette::sparse
