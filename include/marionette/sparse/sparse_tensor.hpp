// marionette/sparse/sparse_tensor.hpp: SparseTensor<T>, active-site coordinates plus a feature matrix.
//
//   coords  shared_ptr<const CoordSet>: N sites (b, x, y, z) of a (B, D, H, W) grid, with hash and maps
//   feats   Var<T> of shape (N, C): row r holds the C channels of site r (channels-last, the layout
//           gather-GEMM-scatter wants: a site's channels are one contiguous row)
//
// Features are an ordinary Var, so any row-wise op of the engine (leaky_relu, +, scale, ...) applies to
// them directly and autograd flows through; ops/sparse*.hpp add the ops that need the coordinates
// (convolutions, group norm per batch element, densify / sparsify).
//
//   auto x = sparse::SparseTensor<float>::from_rows(coords_b_x_y_z, grid, feats);   // validated
//   auto x = sparse::to_sparse(dense_var);       // ops/sparse.hpp: the nonzero cells of a dense grid
//   Var<float> d = sparse::to_dense(x);          // (B, C, D, H, W), zeros at inactive cells
#pragma once
#include <string>
#include <vector>

#include "../autograd/var.hpp"
#include "coords.hpp"

namespace marionette::sparse {

template <class T>
class SparseTensor {
 public:
  CoordSetPtr coords;
  Var<T> feats;  // (N, C)

  SparseTensor() = default;
  // Checks that feats is (coords->size(), C); `who` names the caller in the error.
  SparseTensor(CoordSetPtr c, Var<T> f, const std::string& who = "SparseTensor")
      : coords(std::move(c)), feats(std::move(f)) {
    MARIONETTE_CHECK(coords != nullptr, who, ": undefined coordinate set");
    MARIONETTE_CHECK(feats.defined() && feats.rank() == 2, who, ": features must be (N, C), got ",
                     feats.defined() ? feats.shape().to_string() : std::string("an undefined Var"));
    MARIONETTE_CHECK(feats.dim(0) == coords->size(), who, ": ", feats.dim(0), " feature rows (shape ", feats.shape(),
                     ") for ", coords->size(), " coordinates");
  }
  // From explicit coordinates (4 int32 per row: b, x, y, z): checks the grid, duplicates and row count.
  static SparseTensor from_rows(std::vector<std::int32_t> coords, const Grid& g, Var<T> f) {
    MARIONETTE_CHECK(f.defined() && f.rank() == 2 && index_t(coords.size()) == 4 * f.dim(0),
                     "SparseTensor::from_rows: ", coords.size() / 4, " coordinate rows for features of shape ",
                     f.defined() ? f.shape().to_string() : std::string("(undefined)"));
    return SparseTensor(CoordSet::make(std::move(coords), g, "SparseTensor::from_rows"), std::move(f),
                        "SparseTensor::from_rows");
  }

  bool defined() const { return coords != nullptr; }
  index_t size() const { return coords->size(); }
  index_t channels() const { return feats.dim(1); }
  const Grid& grid() const { return coords->grid(); }
  // The same sites with other features (e.g. an activation of these): rows must match.
  SparseTensor with_feats(Var<T> f) const { return SparseTensor(coords, std::move(f), "SparseTensor::with_feats"); }
};

}  // namespace marionette::sparse
