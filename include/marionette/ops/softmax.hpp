// marionette/ops/softmax.hpp: softmax along one axis, numerically stable.
//
// y = exp(x - max x) / Σ exp(x - max x) over `axis`; backward dx = y ⊙ (dy - Σ dy ⊙ y) over the same
// axis. The tensor is viewed as (outer, n, inner) around the axis; for inner > 1 each pass runs along
// `inner` (contiguous) with n-strided rows, so no transposed copy is made. Forward saves y only.
#pragma once
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "../autograd/tape.hpp"
#include "shape.hpp"  // outer_n_inner, op_axis, for_rows

namespace marionette {

namespace detail {
// y(outer, n, inner) = softmax over n of x(outer, n, inner); `tmp` holds 2·inner scratch values.
template <class T>
void softmax_rows(T* y, const T* x, index_t n, index_t inner, T* tmp) {
  T* m = tmp;
  T* sum = tmp + inner;
  std::fill(m, m + inner, -std::numeric_limits<T>::infinity());
  std::fill(sum, sum + inner, T(0));
  for (index_t k = 0; k < n; ++k)
    for (index_t i = 0; i < inner; ++i) m[i] = std::max(m[i], x[k * inner + i]);
  for (index_t k = 0; k < n; ++k)
    for (index_t i = 0; i < inner; ++i) {
      const T e = std::exp(x[k * inner + i] - m[i]);
      y[k * inner + i] = e;
      sum[i] += e;
    }
  for (index_t i = 0; i < inner; ++i) sum[i] = T(1) / sum[i];
  for (index_t k = 0; k < n; ++k)
    for (index_t i = 0; i < inner; ++i) y[k * inner + i] *= sum[i];
}

// dx += y ⊙ (dy - Σ_n dy ⊙ y); `tmp` holds inner scratch values.
template <class T>
void softmax_rows_backward(T* dx, const T* dy, const T* y, index_t n, index_t inner, T* tmp) {
  std::fill(tmp, tmp + inner, T(0));
  for (index_t k = 0; k < n; ++k)
    for (index_t i = 0; i < inner; ++i) tmp[i] += dy[k * inner + i] * y[k * inner + i];
  for (index_t k = 0; k < n; ++k)
    for (index_t i = 0; i < inner; ++i) dx[k * inner + i] += y[k * inner + i] * (dy[k * inner + i] - tmp[i]);
}
}  // namespace detail

// Softmax of x along `axis` (negative counts from the end).
template <class T>
Var<T> softmax(const Var<T>& x, int axis) {
  const Shape& xs = x.shape();
  index_t outer, n, inner;
  detail::outer_n_inner(xs, detail::op_axis("softmax", axis, xs), outer, n, inner);
  Tensor<T> out(xs);
  {
    const T* xd = x.value().data();
    T* yd = out.data();
    detail::for_rows(outer, n * inner, [&](index_t b, index_t e) {
      std::vector<T> tmp(std::size_t(2 * inner));
      for (index_t o = b; o < e; ++o) detail::softmax_rows(yd + o * n * inner, xd + o * n * inner, n, inner, tmp.data());
    });
  }
  Tensor<T> y = out;  // shares the buffer: saved for backward without a copy
  return make_result<T>(std::move(out), "softmax", {x}, [x, y, outer, n, inner](const Tensor<T>& dy) {
    T* dx = x.grad_buffer().data();
    const T *dyd = dy.data(), *yd = y.data();
    detail::for_rows(outer, n * inner, [&](index_t b, index_t e) {
      std::vector<T> tmp(static_cast<std::size_t>(inner));
      for (index_t o = b; o < e; ++o)
        detail::softmax_rows_backward(dx + o * n * inner, dyd + o * n * inner, yd + o * n * inner, n, inner, tmp.data());
    });
  });
}

}  // namespace marionette
