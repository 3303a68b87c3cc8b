// marionette/ops/norm.hpp: group normalization (spec 2.1: GN with C/16 groups after every conv in the
// detector blocks; 2.5: GN(4), GN(2) in the decoder).
//
//   Var<T> y = group_norm(x /*(N, C, *spatial)*/, groups, gamma /*(C) or undefined*/, beta, eps);
//
// PyTorch's torch.nn.functional.group_norm: statistics per (sample, group) over the group's channels and
// all spatial positions, biased variance, eps inside the square root, then the per-channel affine
// (skipped when gamma / beta are undefined Vars). The backward is one fused kernel for x, gamma, beta.
// Float uses kernels/cpu/group_norm.hpp; double (and any type under MARIONETTE_FORCE_REFERENCE) uses
// the reference loops.
#pragma once
#include <type_traits>

#include "../autograd/tape.hpp"
#include "../kernels/cpu/group_norm.hpp"
#include "../kernels/reference/group_norm.hpp"

namespace marionette {


template <class T>
Var<T> group_norm(const Var<T>& x, int groups, const Var<T>& gamma, const Var<T>& beta, T eps = T(1e-5)) {
  MARIONETTE_CHECK(x.defined() && x.rank() >= 2, "group_norm: input must be (N, C, *spatial), got ",
                   x.defined() ? x.shape().to_string() : std::string("an undefined Var"));
  const index_t C = x.dim(1);
  MARIONETTE_CHECK(groups > 0 && C % groups == 0, "group_norm: ", C, " channels of input ", x.shape(),
                   " are not divisible into ", groups, " groups");
  MARIONETTE_CHECK(!gamma.defined() || gamma.shape() == Shape{C}, "group_norm: gamma of shape ",
                   gamma.defined() ? gamma.shape().to_string() : "", " does not match input ", x.shape(),
                   " (expected (", C, "))");
  MARIONETTE_CHECK(!beta.defined() || beta.shape() == Shape{C}, "group_norm: beta of shape ",
                   beta.defined() ? beta.shape().to_string() : "", " does not match input ", x.shape(),
                   " (expected (", C, "))");
  MARIONETTE_CHECK(eps >= T(0), "group_norm: eps must be >= 0, got ", eps);

  kernels::ref::GroupNormShape s;
  s.N = x.dim(0);
  s.C = C;
  s.S = 1;
  for (int i = 2; i < x.rank(); ++i) s.S *= x.dim(i);
  s.G = groups;
  Tensor<T> y(x.shape()), stats(Shape{2, s.N, s.G});  // stats[0] = mean, stats[1] = rstd
  const T* gp = gamma.defined() ? gamma.value().data() : nullptr;
  const T* bp = beta.defined() ? beta.value().data() : nullptr;
  T* mean = stats.data();
  T* rstd = stats.data() + s.N * s.G;
  if constexpr (detail::use_fast_kernels<T>())
    kernels::cpu::group_norm_forward(y.data(), mean, rstd, x.value().data(), gp, bp, s, eps);
  else
    kernels::ref::group_norm_forward(y.data(), mean, rstd, x.value().data(), gp, bp, s, eps);

  return make_result<T>(std::move(y), "group_norm", {x, gamma, beta},
                        [x, gamma, beta, stats, s](const Tensor<T>& dout) {
    const T* mean = stats.data();
    const T* rstd = stats.data() + s.N * s.G;
    T* dg = needs_grad(gamma) ? gamma.grad_buffer().data() : nullptr;
    T* db = needs_grad(beta) ? beta.grad_buffer().data() : nullptr;
    const T* gp = gamma.defined() ? gamma.value().data() : nullptr;
    if constexpr (detail::use_fast_kernels<T>()) {
      bool fresh = false;
      T* dx = needs_grad(x) ? detail::grad_for_overwrite(x, fresh) : nullptr;
      kernels::cpu::group_norm_backward(dx, dg, db, dout.data(), x.value().data(), mean, rstd, gp, s, fresh);
    } else {
      T* dx = needs_grad(x) ? x.grad_buffer().data() : nullptr;
      kernels::ref::group_norm_backward(dx, dg, db, dout.data(), x.value().data(), mean, rstd, gp, s);
    }
  });
}

// Without affine parameters.
template <class T>
Var<T> group_norm(const Var<T>& x, int groups, T eps = T(1e-5)) {
  return group_norm(x, groups, Var<T>(), Var<T>(), eps);
}

}  // namespace marionette
