// marionette/ops/sparse_conv3d.hpp: differentiable sparse 3D convolutions on SparseTensor<T>.
//
//   y = sparse::submanifold_conv3d(x, w, b);        w (Co, Ci, k, k, k), k odd: output sites = input sites,
//                                                   = dense conv3d(padding (k-1)/2) read at the active sites
//   y = sparse::downsample_conv3d(x, w, b);         w (Co, Ci, 2, 2, 2): stride 2 onto the coarse cells that
//                                                   hold any input, = dense conv3d(stride 2) read there
//   y = sparse::conv_transpose3d(x, w, b, fine);    w (Ci, Co, 2, 2, 2): stride 2 back onto the given finer
//                                                   coordinate set, = dense conv_transpose3d read there
// The weights have the dense ops' layouts (ops/conv3d.hpp), so a module's parameters work for either.
// b is (Co) or an undefined Var for no bias. The kernel maps come from the coordinate sets' caches
// (sparse/coords.hpp): a stack of layers at one resolution builds its map once, and the transposed
// conv from coarse = fine->downsampled() back onto fine reuses the downsample's map.
//
// float runs kernels/cpu/sparse_conv3d.hpp (the reference kernels under MARIONETTE_FORCE_REFERENCE);
// double runs kernels/reference/sparse_conv3d.hpp. Backward saves x, w and the map (no copies) and
// computes only the gradients that are needed.
#pragma once
#include <memory>
#include <string>
#include <type_traits>

#include "../autograd/tape.hpp"
#include "../kernels/cpu/sparse_conv3d.hpp"
#include "../kernels/reference/sparse_conv3d.hpp"
#include "../sparse/sparse_tensor.hpp"

namespace marionette::sparse {

namespace detail {

// Checks shared by the three convs: w is rank 5 with a cubic kernel of size k (0: any), and its axis
// `wc_in` matches x's channels; b is (w.dim(wc_out)).
template <class T>
void check_conv_args(const char* op, const SparseTensor<T>& x, const Var<T>& w, const Var<T>& b, int wc_in, int wc_out) {
  MARIONETTE_CHECK(x.defined() && x.feats.defined(), op, ": undefined sparse input");
  MARIONETTE_CHECK(w.defined() && w.rank() == 5 && w.dim(2) == w.dim(3) && w.dim(3) == w.dim(4) && w.dim(2) >= 1, op,
                   ": weight must be rank 5 with a cubic kernel, got shape ",
                   w.defined() ? w.shape().to_string() : std::string("(undefined)"));
  MARIONETTE_CHECK(x.channels() == w.dim(wc_in), op, ": input features ", x.feats.shape(), " have ", x.channels(),
                   " channels but weight shape ", w.shape(), " expects ", w.dim(wc_in));
  if (b.defined())
    MARIONETTE_CHECK(b.rank() == 1 && b.dim(0) == w.dim(wc_out), op, ": bias shape ", b.shape(),
                     " does not match weight shape ", w.shape(), " (expected (", w.dim(wc_out), "))");
}

// The convolution of x over `map` onto `out` (reversed: the map is read from its output side to its
// input side, as the transposed conv does). weight_in_out: w is (Ci, Co, k, k, k).
template <class T>
SparseTensor<T> conv_over_map(const char* op, const SparseTensor<T>& x, const Var<T>& w, const Var<T>& b,
                              std::shared_ptr<const KernelMap> map, bool reversed, CoordSetPtr out,
                              bool weight_in_out) {
  const PairView fwd = reversed ? map->backward_view() : map->forward_view();
  kernels::ref::SparseConvShape s;
  s.n_in = x.size();
  s.n_out = out->size();
  s.Ci = x.channels();
  s.Co = w.dim(weight_in_out ? 1 : 0);
  s.K = w.dim(2) * w.dim(3) * w.dim(4);
  s.weight_in_out = weight_in_out;
  MARIONETTE_ASSERT(fwd.K() == s.K && fwd.n_dst() == s.n_out && fwd.n_src() == s.n_in);
  Tensor<T> y({s.n_out, s.Co});
  const T* bp = b.defined() ? b.value().data() : nullptr;
  if constexpr (marionette::detail::use_fast_kernels<T>())
    kernels::cpu::sparse_conv3d_forward(y.data(), x.feats.value().data(), w.value().data(), bp, fwd, s);
  else
    kernels::ref::sparse_conv3d_forward<T>(y.data(), x.feats.value().data(), w.value().data(), bp, fwd, s);
  Var<T> yv = make_result<T>(std::move(y), op, {x.feats, w, b},
                             [xf = x.feats, w, b, map, reversed, s](const Tensor<T>& dy) {
    const PairView f = reversed ? map->backward_view() : map->forward_view();
    const PairView bw = reversed ? map->forward_view() : map->backward_view();
    T* dx = needs_grad(xf) ? xf.grad_buffer().data() : nullptr;
    T* dw = needs_grad(w) ? w.grad_buffer().data() : nullptr;
    T* db = needs_grad(b) ? b.grad_buffer().data() : nullptr;
    if constexpr (marionette::detail::use_fast_kernels<T>())
      kernels::cpu::sparse_conv3d_backward(dx, dw, db, dy.data(), xf.value().data(), w.value().data(), f, bw, s);
    else
      kernels::ref::sparse_conv3d_backward<T>(dx, dw, db, dy.data(), xf.value().data(), w.value().data(), f, s);
  });
  return SparseTensor<T>(std::move(out), std::move(yv), op);
}

}  // namespace detail

// Submanifold convolution, kernel k = w.dim(2) (odd, e.g. 3 or 5; 1 is a per-site linear map): the
// output has x's sites, y[p] = b + sum over taps t with p + t - (k-1)/2 active of x[p + t - (k-1)/2] · w[:, :, t].
template <class T>
SparseTensor<T> submanifold_conv3d(const SparseTensor<T>& x, const Var<T>& w, const Var<T>& b = Var<T>()) {
  const char* op = "sparse::submanifold_conv3d";
  detail::check_conv_args(op, x, w, b, 1, 0);
  const int k = int(w.dim(2));
  MARIONETTE_CHECK(k % 2 == 1, op, ": the kernel size must be odd (output sites = input sites), got weight shape ",
                   w.shape());
  return detail::conv_over_map(op, x, w, b, x.coords->kernel_map(k, 1), false, x.coords, false);
}

// Kernel-2 stride-2 convolution onto x.coords->downsampled(): y[c] = b + sum over the (up to 8) sites
// 2c + t of x[2c + t] · w[:, :, t]. The grid's extents must be even.
template <class T>
SparseTensor<T> downsample_conv3d(const SparseTensor<T>& x, const Var<T>& w, const Var<T>& b = Var<T>()) {
  const char* op = "sparse::downsample_conv3d";
  detail::check_conv_args(op, x, w, b, 1, 0);
  MARIONETTE_CHECK(w.dim(2) == 2, op, ": only kernel 2 (stride 2) is supported, got weight shape ", w.shape());
  CoordSetPtr coarse = x.coords->downsampled();
  return detail::conv_over_map(op, x, w, b, x.coords->stride2_map(coarse), false, coarse, false);
}

// Kernel-2 stride-2 transposed convolution from x (coarse) onto the sites of `fine` (grid = 2 x x's
// grid): y[q] = b + x[q / 2] · w[:, :, q mod 2] when the parent cell q / 2 is active in x, else b.
template <class T>
SparseTensor<T> conv_transpose3d(const SparseTensor<T>& x, const Var<T>& w, const Var<T>& b, CoordSetPtr fine) {
  const char* op = "sparse::conv_transpose3d";
  detail::check_conv_args(op, x, w, b, 0, 1);
  MARIONETTE_CHECK(w.dim(2) == 2, op, ": only kernel 2 (stride 2) is supported, got weight shape ", w.shape());
  MARIONETTE_CHECK(fine != nullptr, op, ": undefined target coordinate set");
  const Grid &cg = x.grid(), &fg = fine->grid();
  MARIONETTE_CHECK(fg.B == cg.B && fg.D == 2 * cg.D && fg.H == 2 * cg.H && fg.W == 2 * cg.W, op, ": target grid ", fg,
                   " is not twice the input grid ", cg);
  auto map = fine->stride2_map(x.coords);
  return detail::conv_over_map(op, x, w, b, std::move(map), true, std::move(fine), true);
}

}  // namespace marionette::sparse
