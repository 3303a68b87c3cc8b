// marionette/model/sparse_encoder.hpp: a sparse variant of the feature encoder f_feat(W) of spec 2.2,
// for KeypointDetector<T, SparseEncoder<T>> (model/keypoint_detector.hpp; DetectorConfig::encoder ==
// "sparse"). Our own addition, not in the paper or the authors' code (docs/SPARSE.md).
//
// The layers and parameters are the DenseEncoder's, applied to the active sites only:
//   active sites   = the nonzero cells of the input (N, 1, G, G, G): the occupied voxels of a frame, or,
//                    for the temporal-mean encoder, every cell occupied in any frame (soft values in (0, 1])
//   features       = [voxel value, CoordConv x, y, z] at those sites (N_active, 4)
//   b1  Basic(4, W/4, k5)    submanifold 5^3 conv -> GN over active sites -> LeakyReLU      at G
//   p1  Pool(W/4)            k2 s2 conv onto the coarse cells that hold any site -> GN -> LReLU  G/2
//   r1  Res(W/4, W/2)        submanifold 3^3 convs (both share one kernel map), 1^3 skip       at G/2
//   p2  Pool(W/2)                                                                             G/4
//   then, with the default SparseTail::Dense, the features are densified (zeros at inactive cells) and
//   the dense Hourglass and Res(W/2, W) run at G/4 exactly as in DenseEncoder; with SparseTail::Sparse
//   they run on the active sites too (the hourglass's Up is the transposed conv back onto the sites its
//   skip branch had) and only the output is densified.
// Output: dense (N, W, G/4, G/4, G/4), as DenseEncoder.
//
// What differs from the dense encoder (on a fully occupied grid the two are identical, which the tests
// check): submanifold convs do not dilate the occupied set (an empty cell stays empty, and a site only
// sees active neighbours), and group norm takes its statistics over active sites instead of over the
// whole grid with its zeros. Why the default keeps the tail dense: it is simple, it lets features spread
// into the empty interior of the body at G/4 (joints lie inside it), and at G/4 the dense cost is
// moderate; SparseTail::Sparse removes it where speed matters more (docs/SPARSE.md has both timings).
//
// ConfiguredEncoder<T> (at the end) picks DenseEncoder or SparseEncoder from DetectorConfig::encoder at
// run time.
//
// The member modules are the dense blocks themselves (Basic, Pool, Res, Hourglass of vox_blocks.hpp,
// built in the same order from the same Rng), so a SparseEncoder and a DenseEncoder made from one seed
// have identical parameters, with identical names: a checkpoint of either loads into the other.
#pragma once
#include <memory>

#include "../ops/sparse.hpp"
#include "../ops/sparse_conv3d.hpp"
#include "../ops/sparse_norm.hpp"
#include "keypoint_detector.hpp"

namespace marionette::model {

namespace sparse_blocks {
using sparse::SparseTensor;

template <class T>
SparseTensor<T> gn(const nn::GroupNorm<T>& g, const SparseTensor<T>& x) {
  return sparse::group_norm(x, g.num_groups(), g.weight, g.bias, T(g.eps()));
}
template <class T>
SparseTensor<T> lrelu(const SparseTensor<T>& x) {
  return sparse::leaky_relu(x, T(0.01));
}

// Basic(cin, cout, k): submanifold conv k^3 -> GN -> LeakyReLU.
template <class T>
SparseTensor<T> forward(const Basic<T>& m, const SparseTensor<T>& x) {
  return lrelu(gn(m.gn, sparse::submanifold_conv3d(x, m.conv.weight, m.conv.bias)));
}
// Pool(c): conv 2^3 stride 2 onto the coarse cells that hold any site -> GN -> LeakyReLU.
template <class T>
SparseTensor<T> forward(const Pool<T>& m, const SparseTensor<T>& x) {
  return lrelu(gn(m.gn, sparse::downsample_conv3d(x, m.conv.weight, m.conv.bias)));
}
// Res(cin, cout): branch conv3 -> GN -> LReLU -> conv3 -> GN, skip identity or conv1 -> GN; no
// activation after the sum (spec 9.5).
template <class T>
SparseTensor<T> forward(const Res<T>& m, const SparseTensor<T>& x) {
  SparseTensor<T> branch = lrelu(gn(m.gn1, sparse::submanifold_conv3d(x, m.conv1.weight, m.conv1.bias)));
  branch = gn(m.gn2, sparse::submanifold_conv3d(branch, m.conv2.weight, m.conv2.bias));
  SparseTensor<T> skip = m.skip_conv ? gn(*m.skip_gn, sparse::submanifold_conv3d(x, m.skip_conv->weight, m.skip_conv->bias)) : x;
  return sparse::add(branch, skip);
}
// Up(cin, cout): transposed conv 2^3 stride 2 back onto `fine` -> GN -> LeakyReLU.
template <class T>
SparseTensor<T> forward(const Up<T>& m, const SparseTensor<T>& x, const sparse::CoordSetPtr& fine) {
  return lrelu(gn(m.gn, sparse::conv_transpose3d(x, m.conv.weight, m.conv.bias, fine)));
}
// The hourglass of vox_blocks.hpp on active sites; every Up returns onto the sites of its skip branch.
template <class T>
SparseTensor<T> forward(const Hourglass<T>& h, const SparseTensor<T>& x) {
  SparseTensor<T> a1 = forward(h.s1, x);
  SparseTensor<T> y = forward(h.r1a, forward(h.p1, x));
  SparseTensor<T> a2 = forward(h.s2, y);
  y = forward(h.r2a, forward(h.p2, y));
  SparseTensor<T> a3 = forward(h.s3, y);
  y = forward(h.r3a, forward(h.p3, y));
  y = sparse::add(forward(h.u3, forward(h.r3b, y), a3.coords), a3);
  y = sparse::add(forward(h.u2, forward(h.r2b, y), a2.coords), a2);
  y = sparse::add(forward(h.u1, forward(h.r1b, y), a1.coords), a1);
  return y;
}

// (N_active, 3) CoordConv features: the linspace(-1, 1, n) coordinate of every site (spec 1.5).
template <class T>
Var<T> coord_features(const sparse::CoordSet& cs) {
  const sparse::Grid& g = cs.grid();
  Tensor<T> f({cs.size(), 3});
  const index_t n[3] = {g.D, g.H, g.W};
  for (index_t r = 0; r < cs.size(); ++r)
    for (int d = 0; d < 3; ++d) f[r * 3 + d] = T(n[d] > 1 ? -1 + 2.0 * cs.coord(r)[1 + d] / double(n[d] - 1) : 0.0);
  return Var<T>(std::move(f));
}
}  // namespace sparse_blocks

enum class SparseTail {
  Dense,   // densify after the two strided stages; dense Hourglass + Res at G/4 (the default)
  Sparse,  // Hourglass and Res on active sites too; densify the output only
};

// f_feat(W) on active sites: input (N, 1, G, G, G), CoordConv added inside, output (N, W, G/4, G/4, G/4).
template <class T, SparseTail Tail = SparseTail::Dense>
class SparseEncoder : public nn::Module<T> {
 public:
  Basic<T> b1;
  Pool<T> p1;
  Res<T> r1;
  Pool<T> p2;
  Hourglass<T> hg;
  Res<T> r2;
  SparseEncoder(Rng& rng, const DetectorConfig& c, index_t W)
      : nn::Module<T>("SparseEncoder"), b1(rng, 4, W / 4, 5), p1(rng, W / 4), r1(rng, W / 4, W / 2), p2(rng, W / 2),
        hg(rng, W / 2, W / 2, c.hg_widths), r2(rng, W / 2, W), grid_(c.grid) {
    MARIONETTE_CHECK(c.grid >= 4 && c.grid % 4 == 0, "SparseEncoder: grid ", c.grid, " must be a multiple of 4");
    this->register_module("b1", b1);
    this->register_module("p1", p1);
    this->register_module("r1", r1);
    this->register_module("p2", p2);
    this->register_module("hg", hg);
    this->register_module("r2", r2);
  }

  Var<T> operator()(const Var<T>& vox) const {
    const int G = grid_;
    MARIONETTE_CHECK(vox.defined() && vox.rank() == 5 && vox.dim(1) == 1 && vox.dim(2) == G && vox.dim(3) == G &&
                         vox.dim(4) == G,
                     "SparseEncoder: voxels must be (N, 1, ", G, ", ", G, ", ", G, "), got ",
                     vox.defined() ? vox.shape().to_string() : std::string("an undefined Var"));
    using namespace sparse_blocks;
    SparseTensor<T> v = sparse::to_sparse(vox);  // active sites = nonzero cells
    SparseTensor<T> x = sparse::concat<T>({v, v.with_feats(coord_features<T>(*v.coords))});
    x = forward(p2, forward(r1, forward(p1, forward(b1, x))));
    if constexpr (Tail == SparseTail::Dense) {
      return r2(hg(sparse::to_dense(x)));
    } else {
      return sparse::to_dense(forward(r2, forward(hg, x)));
    }
  }

 private:
  int grid_;
};

// The encoder that DetectorConfig::encoder names ("dense" or "sparse"), chosen at run time, for code
// that picks it from a config file: KeypointDetector<T, ConfiguredEncoder<T>>. The chosen encoder's
// blocks are registered as this module's own children, so the parameter names are DenseEncoder's
// ("enc.b1.conv.weight", ...) either way, and checkpoints of the two kinds load into each other.
template <class T>
class ConfiguredEncoder : public nn::Module<T> {
 public:
  ConfiguredEncoder(Rng& rng, const DetectorConfig& c, index_t W)
      : nn::Module<T>(c.encoder == "sparse" ? "SparseEncoder" : "DenseEncoder") {
    MARIONETTE_CHECK(c.encoder == "dense" || c.encoder == "sparse", "ConfiguredEncoder: encoder must be dense or sparse, got '",
                     c.encoder, "'");
    if (c.encoder == "sparse") sparse_ = std::make_unique<SparseEncoder<T>>(rng, c, W);
    else dense_ = std::make_unique<DenseEncoder<T>>(rng, c, W);
    const nn::Module<T>& impl = sparse_ ? static_cast<const nn::Module<T>&>(*sparse_) : *dense_;
    for (const auto& [name, child] : impl.children()) this->register_module(name, *child);
  }
  Var<T> operator()(const Var<T>& vox) const { return sparse_ ? (*sparse_)(vox) : (*dense_)(vox); }
  bool is_sparse() const { return sparse_ != nullptr; }

 private:
  std::unique_ptr<DenseEncoder<T>> dense_;
  std::unique_ptr<SparseEncoder<T>> sparse_;
};

}  // namespace marionette::model
