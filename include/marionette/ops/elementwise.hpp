// marionette/ops/elementwise.hpp: binary arithmetic with NumPy broadcasting, scalar arithmetic.
//
// Broadcasting aligns shapes on the right; a dimension of 1 (or a missing one) stretches. The backward
// of a broadcast input sums the incoming gradient over the stretched dimensions (sum_to).
#pragma once
#include <algorithm>
#include <cmath>

#include "../autograd/tape.hpp"

namespace marionette {

namespace detail {

inline Shape broadcast_shape(const char* op, const Shape& a, const Shape& b) {
  int r = std::max(a.rank(), b.rank());
  std::vector<index_t> d(r);
  for (int i = 0; i < r; ++i) {
    index_t da = i < r - a.rank() ? 1 : a[i - (r - a.rank())];
    index_t db = i < r - b.rank() ? 1 : b[i - (r - b.rank())];
    MARIONETTE_CHECK(da == db || da == 1 || db == 1, op, ": shapes ", a, " and ", b, " do not broadcast");
    d[i] = da == 1 ? db : da;
  }
  return Shape(d);
}

// Strides of `in` as seen from an output of shape `out` (0 on broadcast axes).
inline std::array<index_t, kMaxRank> broadcast_strides(const Shape& in, const Shape& out) {
  std::array<index_t, kMaxRank> s{};
  auto st = in.strides();
  int off = out.rank() - in.rank();
  for (int i = 0; i < out.rank(); ++i) {
    int j = i - off;
    s[i] = (j < 0 || in[j] == 1) ? 0 : st[j];
  }
  return s;
}

// Calls f(out_index, a_offset, b_offset) for every element of `out`, in memory order.
template <class F>
void for_each_broadcast(const Shape& out, const Shape& a, const Shape& b, F&& f) {
  auto sa = broadcast_strides(a, out), sb = broadcast_strides(b, out);
  const int r = out.rank();
  std::array<index_t, kMaxRank> idx{};
  index_t oa = 0, ob = 0;
  for (index_t i = 0, n = out.numel(); i < n; ++i) {
    f(i, oa, ob);
    for (int d = r - 1; d >= 0; --d) {  // odometer increment
      ++idx[d];
      oa += sa[d];
      ob += sb[d];
      if (idx[d] < out[d]) break;
      oa -= sa[d] * out[d];
      ob -= sb[d] * out[d];
      idx[d] = 0;
    }
  }
}

}  // namespace detail

// Sums `g` down to `shape` (the inverse of broadcasting `shape` up to g's shape).
template <class T>
Tensor<T> sum_to(const Tensor<T>& g, const Shape& shape) {
  if (g.shape() == shape) return g;
  Tensor<T> r = Tensor<T>::zeros(shape);
  T* rd = r.data();
  const T* gd = g.data();
  detail::for_each_broadcast(g.shape(), shape, shape, [&](index_t i, index_t o, index_t) { rd[o] += gd[i]; });
  return r;
}

// out = f(a, b) elementwise with broadcasting; da = dfa(a, b, out) * dout, db likewise.
template <class T, class F, class DA, class DB>
Var<T> binary_op(const char* op, const Var<T>& a, const Var<T>& b, F f, DA dfa, DB dfb) {
  const Shape os = detail::broadcast_shape(op, a.shape(), b.shape());
  Tensor<T> out(os);
  const Tensor<T> &av = a.value(), &bv = b.value();
  {
    const T *ad = av.data(), *bd = bv.data();
    T* od = out.data();
    if (av.shape() == os && bv.shape() == os) {
      for (index_t i = 0, n = out.numel(); i < n; ++i) od[i] = f(ad[i], bd[i]);
    } else {
      detail::for_each_broadcast(os, av.shape(), bv.shape(),
                                 [&](index_t i, index_t ia, index_t ib) { od[i] = f(ad[ia], bd[ib]); });
    }
  }
  return make_result<T>(std::move(out), op, {a, b}, [a, b, os, dfa, dfb](const Tensor<T>& dout) mutable {
    const Tensor<T> &av = a.value(), &bv = b.value();
    const T *ad = av.data(), *bd = bv.data(), *gd = dout.data();
    const bool ga = needs_grad(a), gb = needs_grad(b);
    Tensor<T> da = ga ? Tensor<T>::zeros(os) : Tensor<T>(), db = gb ? Tensor<T>::zeros(os) : Tensor<T>();
    detail::for_each_broadcast(os, av.shape(), bv.shape(), [&](index_t i, index_t ia, index_t ib) {
      if (ga) da[i] = gd[i] * dfa(ad[ia], bd[ib]);
      if (gb) db[i] = gd[i] * dfb(ad[ia], bd[ib]);
    });
    if (ga) a.grad_buffer().add_(sum_to(da, av.shape()));
    if (gb) b.grad_buffer().add_(sum_to(db, bv.shape()));
  });
}

template <class T>
Var<T> add(const Var<T>& a, const Var<T>& b) {
  return binary_op<T>("add", a, b, [](T x, T y) { return x + y; }, [](T, T) { return T(1); },
                      [](T, T) { return T(1); });
}
template <class T>
Var<T> sub(const Var<T>& a, const Var<T>& b) {
  return binary_op<T>("sub", a, b, [](T x, T y) { return x - y; }, [](T, T) { return T(1); },
                      [](T, T) { return T(-1); });
}
template <class T>
Var<T> mul(const Var<T>& a, const Var<T>& b) {
  return binary_op<T>("mul", a, b, [](T x, T y) { return x * y; }, [](T, T y) { return y; },
                      [](T x, T) { return x; });
}
template <class T>
Var<T> div(const Var<T>& a, const Var<T>& b) {
  return binary_op<T>("div", a, b, [](T x, T y) { return x / y; }, [](T, T y) { return T(1) / y; },
                      [](T x, T y) { return -x / (y * y); });
}
// Elementwise max / min with broadcasting; at ties the gradient goes to `a`.
template <class T>
Var<T> maximum(const Var<T>& a, const Var<T>& b) {
  return binary_op<T>("maximum", a, b, [](T x, T y) { return x >= y ? x : y; },
                      [](T x, T y) { return T(x >= y); }, [](T x, T y) { return T(x < y); });
}
template <class T>
Var<T> minimum(const Var<T>& a, const Var<T>& b) {
  return binary_op<T>("minimum", a, b, [](T x, T y) { return x <= y ? x : y; },
                      [](T x, T y) { return T(x <= y); }, [](T x, T y) { return T(x > y); });
}

// y = s * x + c, the affine map by constants.
template <class T>
Var<T> affine(const Var<T>& x, T s, T c = T(0)) {
  Tensor<T> out(x.shape());
  const T* xd = x.value().data();
  for (index_t i = 0; i < out.numel(); ++i) out[i] = s * xd[i] + c;
  return make_result<T>(std::move(out), "affine", {x}, [x, s](const Tensor<T>& dout) mutable {
    Tensor<T>& g = x.grad_buffer();
    for (index_t i = 0; i < g.numel(); ++i) g[i] += s * dout[i];
  });
}
template <class T> Var<T> scale(const Var<T>& x, T s) { return affine(x, s, T(0)); }
template <class T> Var<T> add_scalar(const Var<T>& x, T c) { return affine(x, T(1), c); }
template <class T> Var<T> neg(const Var<T>& x) { return affine(x, T(-1), T(0)); }

template <class T> Var<T> operator+(const Var<T>& a, const Var<T>& b) { return add(a, b); }
template <class T> Var<T> operator-(const Var<T>& a, const Var<T>& b) { return sub(a, b); }
template <class T> Var<T> operator*(const Var<T>& a, const Var<T>& b) { return mul(a, b); }
template <class T> Var<T> operator/(const Var<T>& a, const Var<T>& b) { return div(a, b); }
template <class T> Var<T> operator-(const Var<T>& a) { return neg(a); }
template <class T> Var<T> operator*(const Var<T>& a, T s) { return scale(a, s); }
template <class T> Var<T> operator*(T s, const Var<T>& a) { return scale(a, s); }
template <class T> Var<T> operator+(const Var<T>& a, T c) { return add_scalar(a, c); }
template <class T> Var<T> operator-(const Var<T>& a, T c) { return add_scalar(a, -c); }

}  // namespace marionette
