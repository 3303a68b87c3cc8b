// marionette/ops/sparse_norm.hpp: group norm over the active sites of a sparse tensor.
//
//   SparseTensor<T> y = sparse::group_norm(x, groups, gamma /*(C) or undefined*/, beta, eps);
//
// PyTorch's group_norm semantics with the spatial positions replaced by the active sites: statistics per
// (batch element, group of C/groups channels) over that element's active sites, biased variance, eps
// inside the square root, then the per-channel affine. On a fully active grid this is exactly the dense
// group_norm (ops/norm.hpp). A batch element with no active site contributes nothing.
// float uses kernels/cpu/sparse_conv3d.hpp, double the reference loops.
#pragma once
#include <string>

#include "sparse_conv3d.hpp"

namespace marionette::sparse {

template <class T>
SparseTensor<T> group_norm(const SparseTensor<T>& x, int groups, const Var<T>& gamma, const Var<T>& beta,
                           T eps = T(1e-5)) {
  const char* op = "sparse::group_norm";
  MARIONETTE_CHECK(x.defined() && x.feats.defined(), op, ": undefined sparse input");
  const index_t C = x.channels();
  MARIONETTE_CHECK(groups > 0 && C % groups == 0, op, ": ", C, " channels of features ", x.feats.shape(),
                   " are not divisible into ", groups, " groups");
  MARIONETTE_CHECK(!gamma.defined() || gamma.shape() == Shape{C}, op, ": gamma of shape ",
                   gamma.defined() ? gamma.shape().to_string() : "", " does not match features ", x.feats.shape(),
                   " (expected (", C, "))");
  MARIONETTE_CHECK(!beta.defined() || beta.shape() == Shape{C}, op, ": beta of shape ",
                   beta.defined() ? beta.shape().to_string() : "", " does not match features ", x.feats.shape(),
                   " (expected (", C, "))");
  MARIONETTE_CHECK(eps >= T(0), op, ": eps must be >= 0, got ", eps);
  kernels::ref::SparseGroupNormShape s;
  s.N = x.size();
  s.C = C;
  s.G = groups;
  s.B = x.grid().B;
  s.coords = x.coords->coords().data();
  Tensor<T> y({s.N, C}), stats({2, s.B, s.G});  // stats[0] = mean, stats[1] = rstd
  const T* gp = gamma.defined() ? gamma.value().data() : nullptr;
  const T* bp = beta.defined() ? beta.value().data() : nullptr;
  if constexpr (marionette::detail::use_fast_kernels<T>())
    kernels::cpu::sparse_group_norm_forward(y.data(), stats.data(), stats.data() + s.B * s.G, x.feats.value().data(),
                                            gp, bp, s, eps);
  else
    kernels::ref::sparse_group_norm_forward<T>(y.data(), stats.data(), stats.data() + s.B * s.G,
                                               x.feats.value().data(), gp, bp, s, eps);
  Var<T> yv = make_result<T>(std::move(y), op, {x.feats, gamma, beta},
                             [xf = x.feats, coords = x.coords, gamma, beta, stats, s](const Tensor<T>& dy) {
    const T* mean = stats.data();
    const T* rstd = stats.data() + s.B * s.G;
    T* dx = needs_grad(xf) ? xf.grad_buffer().data() : nullptr;
    T* dg = needs_grad(gamma) ? gamma.grad_buffer().data() : nullptr;
    T* db = needs_grad(beta) ? beta.grad_buffer().data() : nullptr;
    const T* gp = gamma.defined() ? gamma.value().data() : nullptr;
    (void)coords;  // keeps s.coords alive
    if constexpr (marionette::detail::use_fast_kernels<T>())
      kernels::cpu::sparse_group_norm_backward(dx, dg, db, dy.data(), xf.value().data(), mean, rstd, gp, s);
    else
      kernels::ref::sparse_group_norm_backward<T>(dx, dg, db, dy.data(), xf.value().data(), mean, rstd, gp, s);
  });
  return x.with_feats(std::move(yv));
}

// Without affine parameters.
template <class T>
SparseTensor<T> group_norm(const SparseTensor<T>& x, int groups, T eps = T(1e-5)) {
  return group_norm(x, groups, Var<T>(), Var<T>(), eps);
}

}  // namespace marionette::sparse
