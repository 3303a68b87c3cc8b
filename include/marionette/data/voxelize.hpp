// marionette/data/voxelize.hpp: binary occupancy grids from normalized points (spec 1.5).
//
// Binning (spec 1.5, as the original loader does it): on each axis
//     cell = floor((p' + 1) / (2/G + 1e-5)),  clamped into [0, G-1]
// so cell i covers about [-1 + 2i/G, -1 + 2(i+1)/G). Every hit cell is 1, others 0: one channel, no
// normals, no dilation, no count normalization. Layout (T, 1, G, G, G), axis order (x, y, z) = (d0, d1, d2).
//
// The network and the losses use a different frame, the linspace convention: voxel index i on an n-cell
// axis sits at -1 + 2i/(n-1) (both ends included); voxel_center() is that mapping. It is used for the
// CoordConv channels (n = 64), the volume loss (n = 64), the keypoint expectation and the Gaussian render
// (n = 16), and the Chamfer metric's voxel coordinates (index/31.5 - 1 for n = 64, spec 7). The two
// frames differ by up to ~5% near the borders; both are kept exactly as the original has them.
//
//   Tensor<float> v = voxelize(norm.to_normalized(clip), 64);   // (T, 1, 64, 64, 64)
//   std::vector<VoxelCoords> occ = occupied_voxels(v);          // per frame, (M, 3) int32 (x, y, z)
#pragma once
#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include "../core/error.hpp"
#include "../core/tensor.hpp"
#include "../io/sequence.hpp"

namespace marionette {

constexpr double kVoxelBinEps = 1e-5;  // the spec's 1e-5 in 2/G + 1e-5

// The spec 1.5 cell of a normalized coordinate on a G-cell axis.
inline int voxel_cell(double p, int G) {
  const double c = std::floor((p + 1.0) / (2.0 / G + kVoxelBinEps));
  if (!(c >= 0)) return 0;  // also NaN
  return c > G - 1 ? G - 1 : int(c);
}

// The linspace convention: index i on an n-cell axis -> -1 + 2i/(n-1).
inline double voxel_center(int i, int n) { return n > 1 ? -1.0 + 2.0 * i / (n - 1) : 0.0; }

// Occupied cells of one frame: (M, 3) int32 (x, y, z), unique, sorted as the dense memory order.
using VoxelCoords = Eigen::Matrix<std::int32_t, Eigen::Dynamic, 3, Eigen::RowMajor>;

// The (T, 1, G, G, G) binary grid of a normalized sequence.
inline Tensor<float> voxelize(const Sequence& normalized, int G = 64) {
  MARIONETTE_CHECK(G >= 1, "voxelize: grid size ", G, " must be >= 1");
  MARIONETTE_CHECK(!normalized.frames.empty(), "voxelize: ", normalized.source, ": no frames");
  const index_t T = index_t(normalized.frames.size()), g = G, G3 = g * g * g;
  Tensor<float> v = Tensor<float>::zeros({T, 1, g, g, g});
  for (index_t t = 0; t < T; ++t) {
    const Points& p = normalized.frames[std::size_t(t)];
    float* d = v.data() + t * G3;
    for (Eigen::Index i = 0; i < p.rows(); ++i) {
      const index_t x = voxel_cell(p(i, 0), G), y = voxel_cell(p(i, 1), G), z = voxel_cell(p(i, 2), G);
      d[(x * g + y) * g + z] = 1.0f;
    }
  }
  return v;
}

// Occupied voxels of a dense grid (T, 1, G, G, G) or (T, G, G, G): cells with value > threshold.
inline std::vector<VoxelCoords> occupied_voxels(const Tensor<float>& vox, float threshold = 0.5f) {
  MARIONETTE_CHECK(vox.defined() && (vox.rank() == 5 || vox.rank() == 4), "occupied_voxels: expected (T, 1, G, G, G) or (T, G, G, G), got ",
                   vox.defined() ? vox.shape().to_string() : std::string("an undefined tensor"));
  const bool five = vox.rank() == 5;
  MARIONETTE_CHECK(!five || vox.dim(1) == 1, "occupied_voxels: expected one channel, got ", vox.shape());
  const index_t T = vox.dim(0), X = vox.dim(-3), Y = vox.dim(-2), Z = vox.dim(-1);
  std::vector<VoxelCoords> out(static_cast<std::size_t>(T));
  std::vector<std::int32_t> buf;
  for (index_t t = 0; t < T; ++t) {
    buf.clear();
    const float* d = vox.data() + t * X * Y * Z;
    for (index_t x = 0; x < X; ++x)
      for (index_t y = 0; y < Y; ++y)
        for (index_t z = 0; z < Z; ++z)
          if (d[(x * Y + y) * Z + z] > threshold) buf.insert(buf.end(), {std::int32_t(x), std::int32_t(y), std::int32_t(z)});
    out[std::size_t(t)] = Eigen::Map<VoxelCoords>(buf.data(), Eigen::Index(buf.size() / 3), 3);
  }
  return out;
}

// Occupied voxels of a normalized sequence without building the dense grid (same cells as voxelize).
inline std::vector<VoxelCoords> occupied_voxels(const Sequence& normalized, int G = 64) {
  MARIONETTE_CHECK(G >= 1, "occupied_voxels: grid size ", G, " must be >= 1");
  std::vector<VoxelCoords> out;
  out.reserve(normalized.frames.size());
  std::vector<std::int64_t> keys;
  for (const Points& p : normalized.frames) {
    keys.resize(std::size_t(p.rows()));
    for (Eigen::Index i = 0; i < p.rows(); ++i)
      keys[std::size_t(i)] = (std::int64_t(voxel_cell(p(i, 0), G)) * G + voxel_cell(p(i, 1), G)) * G + voxel_cell(p(i, 2), G);
    std::sort(keys.begin(), keys.end());
    keys.erase(std::unique(keys.begin(), keys.end()), keys.end());
    VoxelCoords c(Eigen::Index(keys.size()), 3);
    for (std::size_t k = 0; k < keys.size(); ++k) {
      c(Eigen::Index(k), 0) = std::int32_t(keys[k] / (std::int64_t(G) * G));
      c(Eigen::Index(k), 1) = std::int32_t(keys[k] / G % G);
      c(Eigen::Index(k), 2) = std::int32_t(keys[k] % G);
    }
    out.push_back(std::move(c));
  }
  return out;
}

// Cell coordinates -> points in the linspace convention (voxel_center), e.g. for the Chamfer metric.
inline Points voxel_centers(const VoxelCoords& c, int G) {
  Points p(c.rows(), 3);
  for (Eigen::Index i = 0; i < c.rows(); ++i)
    for (int a = 0; a < 3; ++a) p(i, a) = float(voxel_center(c(i, a), G));
  return p;
}

}  // namespace marionette
