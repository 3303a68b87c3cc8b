// marionette/ops/gru.hpp: one GRU cell step (spec 5: the dynamics module's recurrence, GRUCell(4K+Z, 512)).
//
//   Var<T> h_new = gru_cell(x /*(B, I)*/, h /*(B, H)*/, w_ih /*(3H, I)*/, w_hh /*(3H, H)*/,
//                           b_ih /*(3H) or undefined*/, b_hh /*(3H) or undefined*/);   // (B, H)
//
// torch.nn.GRUCell's equations and gate layout (rows [r; z; n]; see kernels/reference/gru.hpp). One
// fused op: the forward saves r, z, n and W_hn h + b_hn, and one backward kernel produces the gradients
// of all six inputs. Float uses kernels/cpu/gru.hpp (Eigen products, threaded over hidden units).
#pragma once
#include <type_traits>

#include "../autograd/tape.hpp"
#include "../kernels/cpu/gru.hpp"
#include "../kernels/reference/gru.hpp"

namespace marionette {


template <class T>
Var<T> gru_cell(const Var<T>& x, const Var<T>& h, const Var<T>& w_ih, const Var<T>& w_hh, const Var<T>& b_ih,
                const Var<T>& b_hh) {
  auto str = [](const Var<T>& v) { return v.defined() ? v.shape().to_string() : std::string("undefined"); };
  MARIONETTE_CHECK(x.defined() && h.defined() && w_ih.defined() && w_hh.defined(),
                   "gru_cell: x, h, w_ih and w_hh must be defined (got x ", str(x), ", h ", str(h), ", w_ih ",
                   str(w_ih), ", w_hh ", str(w_hh), ")");
  MARIONETTE_CHECK(x.rank() == 2 && h.rank() == 2, "gru_cell: x ", x.shape(), " and h ", h.shape(),
                   " must be (B, I) and (B, H)");
  const index_t B = x.dim(0), I = x.dim(1), H = h.dim(1);
  MARIONETTE_CHECK(h.dim(0) == B, "gru_cell: batch of x ", x.shape(), " and of h ", h.shape(), " differ");
  const Shape wi_shape({3 * H, I}), wh_shape({3 * H, H}), b_shape({3 * H});
  MARIONETTE_CHECK(w_ih.shape() == wi_shape, "gru_cell: w_ih of shape ", w_ih.shape(), " for x ",
                   x.shape(), " and h ", h.shape(), " (expected ", wi_shape, ")");
  MARIONETTE_CHECK(w_hh.shape() == wh_shape, "gru_cell: w_hh of shape ", w_hh.shape(), " for h ",
                   h.shape(), " (expected ", wh_shape, ")");
  MARIONETTE_CHECK(!b_ih.defined() || b_ih.shape() == b_shape, "gru_cell: b_ih of shape ", str(b_ih),
                   " for h ", h.shape(), " (expected ", b_shape, ")");
  MARIONETTE_CHECK(!b_hh.defined() || b_hh.shape() == b_shape, "gru_cell: b_hh of shape ", str(b_hh),
                   " for h ", h.shape(), " (expected ", b_shape, ")");

  const kernels::ref::GruShape s{B, I, H};
  Tensor<T> h_new(Shape{B, H}), saved(Shape{4, B, H});  // saved: r, z, n, W_hn h + b_hn
  const T* bi = b_ih.defined() ? b_ih.value().data() : nullptr;
  const T* bh = b_hh.defined() ? b_hh.value().data() : nullptr;
  if constexpr (detail::use_fast_kernels<T>())
    kernels::cpu::gru_cell_forward(h_new.data(), saved.data(), x.value().data(), h.value().data(),
                                   w_ih.value().data(), w_hh.value().data(), bi, bh, s);
  else
    kernels::ref::gru_cell_forward(h_new.data(), saved.data(), x.value().data(), h.value().data(),
                                   w_ih.value().data(), w_hh.value().data(), bi, bh, s);

  return make_result<T>(std::move(h_new), "gru_cell", {x, h, w_ih, w_hh, b_ih, b_hh},
                        [x, h, w_ih, w_hh, b_ih, b_hh, saved, s](const Tensor<T>& dout) {
    auto grad = [](const Var<T>& v) -> T* { return needs_grad(v) ? v.grad_buffer().data() : nullptr; };
    T *dx = grad(x), *dh = grad(h), *dwi = grad(w_ih), *dwh = grad(w_hh), *dbi = grad(b_ih), *dbh = grad(b_hh);
    if constexpr (detail::use_fast_kernels<T>())
      kernels::cpu::gru_cell_backward(dx, dh, dwi, dwh, dbi, dbh, dout.data(), saved.data(), x.value().data(),
                                      h.value().data(), w_ih.value().data(), w_hh.value().data(), s);
    else
      kernels::ref::gru_cell_backward(dx, dh, dwi, dwh, dbi, dbh, dout.data(), saved.data(), x.value().data(),
                                      h.value().data(), w_ih.value().data(), w_hh.value().data(), s);
  });
}

}  // namespace marionette
