// marionette/ops/linalg.hpp: matmul (with batch broadcasting) and linear (PyTorch's nn.Linear layout).
//
// Both are thin wrappers over kernels/{reference,cpu}/gemm.hpp: the op checks shapes, folds or maps the
// batch dimensions, runs the forward kernel and registers the backward kernel. float goes to the fast
// Eigen-based kernels, double (and everything under MARIONETTE_FORCE_REFERENCE) to the plain loops.
#pragma once
#include <algorithm>
#include <type_traits>
#include <vector>

#include "../autograd/tape.hpp"
#include "../kernels/cpu/gemm.hpp"
#include "../kernels/reference/gemm.hpp"
#include "elementwise.hpp"

namespace marionette {

namespace detail {
template <class T>
void matmul_forward_dispatch(T* c, const T* a, const T* b, const reference::MatmulShape& s) {
  if constexpr (use_fast_kernels<T>()) cpu::matmul_forward(c, a, b, s);
  else reference::matmul_forward(c, a, b, s);
}
template <class T>
void matmul_backward_dispatch(T* da, T* db, const T* dc, const T* a, const T* b, const reference::MatmulShape& s) {
  if constexpr (use_fast_kernels<T>()) cpu::matmul_backward(da, db, dc, a, b, s);
  else reference::matmul_backward(da, db, dc, a, b, s);
}
template <class T>
void linear_forward_dispatch(T* y, const T* x, const T* w, const T* b, const reference::LinearShape& s) {
  if constexpr (use_fast_kernels<T>()) cpu::linear_forward(y, x, w, b, s);
  else reference::linear_forward(y, x, w, b, s);
}
template <class T>
void linear_backward_dispatch(T* dx, T* dw, T* db, const T* dy, const T* x, const T* w,
                              const reference::LinearShape& s) {
  if constexpr (use_fast_kernels<T>()) cpu::linear_backward(dx, dw, db, dy, x, w, s);
  else reference::linear_backward(dx, dw, db, dy, x, w, s);
}
}  // namespace detail

// c = a · b over the last two axes: a (..., M, K), b (K, N) or (..., K, N). The leading (batch) axes
// broadcast as in NumPy / torch.matmul, e.g. (2, 1, M, K) · (3, K, N) -> (2, 3, M, N). A 2-D b is
// shared by every batch, so a is folded to one (batch·M, K) product. 1-D operands are not accepted.
template <class T>
Var<T> matmul(const Var<T>& a, const Var<T>& b) {
  MARIONETTE_CHECK(a.defined() && b.defined(), "matmul: undefined operand");
  const Shape &as = a.shape(), &bs = b.shape();
  MARIONETTE_CHECK(as.rank() >= 2 && bs.rank() >= 2, "matmul: operands must be (..., M, K) and (..., K, N), got ",
                   as, " and ", bs);
  const index_t M = as[-2], K = as[-1], N = bs[-1];
  MARIONETTE_CHECK(bs[-2] == K, "matmul: inner dimensions differ: a ", as, " has K = ", K, " but b ", bs,
                   " has K = ", bs[-2]);
  const std::vector<index_t> av = as.vec(), bv = bs.vec();
  const Shape a_batch(std::vector<index_t>(av.begin(), av.end() - 2)),
      b_batch(std::vector<index_t>(bv.begin(), bv.end() - 2));
  const int br = std::max(a_batch.rank(), b_batch.rank());
  std::vector<index_t> od(br);
  for (int i = 0; i < br; ++i) {
    const index_t da = i < br - a_batch.rank() ? 1 : a_batch[i - (br - a_batch.rank())];
    const index_t db = i < br - b_batch.rank() ? 1 : b_batch[i - (br - b_batch.rank())];
    MARIONETTE_CHECK(da == db || da == 1 || db == 1, "matmul: batch dimensions of a ", as, " and b ", bs,
                     " do not broadcast");
    od[i] = da == 1 ? db : da;
  }
  const Shape out_batch(od);
  reference::MatmulShape s{M, K, N, {}, {}};
  if (bs.rank() == 2) {  // one shared b: fold a's batch into its rows
    s.M = M * a_batch.numel();
    s.a_index = {0};
    s.b_index = {0};
  } else {
    detail::for_each_broadcast(out_batch, a_batch, b_batch, [&](index_t, index_t ia, index_t ib) {
      s.a_index.push_back(ia);
      s.b_index.push_back(ib);
    });
  }
  od.push_back(M);
  od.push_back(N);
  Tensor<T> out{Shape(od)};
  detail::matmul_forward_dispatch<T>(out.data(), a.value().data(), b.value().data(), s);
  return make_result<T>(std::move(out), "matmul", {a, b}, [a, b, s](const Tensor<T>& dc) {
    T* da = needs_grad(a) ? a.grad_buffer().data() : nullptr;
    T* db = needs_grad(b) ? b.grad_buffer().data() : nullptr;
    detail::matmul_backward_dispatch<T>(da, db, dc.data(), a.value().data(), b.value().data(), s);
  });
}

// y = x · wᵀ + b with x (..., I), w (O, I) (PyTorch's layout), b (O) or an undefined Var<T>() for no
// bias; y is (..., O). The leading axes of x are folded into the rows of one product.
template <class T>
Var<T> linear(const Var<T>& x, const Var<T>& w, const Var<T>& b = Var<T>()) {
  MARIONETTE_CHECK(x.defined() && w.defined(), "linear: undefined input or weight");
  const Shape &xs = x.shape(), &ws = w.shape();
  MARIONETTE_CHECK(ws.rank() == 2, "linear: weight must be (out, in), got ", ws, " for input ", xs);
  MARIONETTE_CHECK(xs.rank() >= 1 && xs[-1] == ws[1], "linear: input ", xs, " does not end in ", ws[1],
                   " features as weight ", ws, " expects");
  if (b.defined())
    MARIONETTE_CHECK(b.rank() == 1 && b.dim(0) == ws[0], "linear: bias ", b.shape(), " does not match weight ", ws,
                     " (expected (", ws[0], "))");
  std::vector<index_t> od = xs.vec();
  od.back() = ws[0];
  reference::LinearShape s{Shape(std::vector<index_t>(od.begin(), od.end() - 1)).numel(), ws[1], ws[0]};
  Tensor<T> out{Shape(od)};
  detail::linear_forward_dispatch<T>(out.data(), x.value().data(), w.value().data(),
                                     b.defined() ? b.value().data() : nullptr, s);
  return make_result<T>(std::move(out), "linear", {x, w, b}, [x, w, b, s](const Tensor<T>& dy) {
    T* dx = needs_grad(x) ? x.grad_buffer().data() : nullptr;
    T* dw = needs_grad(w) ? w.grad_buffer().data() : nullptr;
    T* db = needs_grad(b) ? b.grad_buffer().data() : nullptr;
    detail::linear_backward_dispatch<T>(dx, dw, db, dy.data(), x.value().data(), w.value().data(), s);
  });
}

}  // namespace marionette
