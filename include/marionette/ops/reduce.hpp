// marionette/ops/reduce.hpp: sum, mean and max over all elements or over chosen axes.
#pragma once
#include <algorithm>
#include <limits>
#include <vector>

#include "elementwise.hpp"

namespace marionette {

namespace detail {
// Splits a shape around a set of reduced axes: the reduction maps (outer..inner) with reduced axes
// removed. Works for any axis set by iterating with broadcast strides.
inline Shape reduced_shape(const Shape& s, const std::vector<int>& axes, bool keepdim, std::vector<bool>& red) {
  red.assign(s.rank(), false);
  for (int a : axes) red[s.norm_axis(a)] = true;
  if (axes.empty()) red.assign(s.rank(), true);
  std::vector<index_t> d;
  for (int i = 0; i < s.rank(); ++i) {
    if (!red[i]) d.push_back(s[i]);
    else if (keepdim) d.push_back(1);
  }
  return Shape(d);
}
inline Shape keepdim_shape(const Shape& s, const std::vector<bool>& red) {
  std::vector<index_t> d;
  for (int i = 0; i < s.rank(); ++i) d.push_back(red[i] ? 1 : s[i]);
  return Shape(d);
}
}  // namespace detail

// Sum over `axes` (all axes if empty).
template <class T>
Var<T> sum(const Var<T>& x, const std::vector<int>& axes = {}, bool keepdim = false) {
  std::vector<bool> red;
  const Shape os = detail::reduced_shape(x.shape(), axes, keepdim, red);
  const Shape ks = detail::keepdim_shape(x.shape(), red);
  Tensor<T> acc = Tensor<T>::zeros(ks);
  const T* xd = x.value().data();
  T* ad = acc.data();
  detail::for_each_broadcast(x.shape(), ks, ks, [&](index_t i, index_t o, index_t) { ad[o] += xd[i]; });
  return make_result<T>(acc.reshape(os), "sum", {x}, [x, ks](const Tensor<T>& dout) mutable {
    Tensor<T>& g = x.grad_buffer();
    const T* gd = dout.data();
    detail::for_each_broadcast(g.shape(), ks, ks, [&](index_t i, index_t o, index_t) { g[i] += gd[o]; });
  });
}

template <class T>
Var<T> mean(const Var<T>& x, const std::vector<int>& axes = {}, bool keepdim = false) {
  Var<T> s = sum(x, axes, keepdim);
  index_t n = x.numel() / std::max<index_t>(s.numel(), 1);
  return scale(s, T(1) / T(std::max<index_t>(n, 1)));
}

// Max over one axis; the gradient goes to the first maximal element.
template <class T>
Var<T> max(const Var<T>& x, int axis, bool keepdim = false) {
  std::vector<bool> red;
  const Shape os = detail::reduced_shape(x.shape(), {axis}, keepdim, red);
  const Shape ks = detail::keepdim_shape(x.shape(), red);
  Tensor<T> m = Tensor<T>::full(ks, -std::numeric_limits<T>::infinity());
  std::vector<index_t> arg(std::size_t(ks.numel()), 0);
  const T* xd = x.value().data();
  detail::for_each_broadcast(x.shape(), ks, ks, [&](index_t i, index_t o, index_t) {
    if (xd[i] > m[o]) {
      m[o] = xd[i];
      arg[std::size_t(o)] = i;
    }
  });
  return make_result<T>(m.reshape(os), "max", {x}, [x, arg](const Tensor<T>& dout) mutable {
    Tensor<T>& g = x.grad_buffer();
    for (std::size_t o = 0; o < arg.size(); ++o) g[arg[o]] += dout[index_t(o)];
  });
}

}  // namespace marionette
