// marionette/ops/unary.hpp: pointwise functions and their derivatives.
//
// Each op is one line: y = f(x) and dy/dx written from x and y. unary_op computes the forward, saves
// x and y, and registers dx += dout * f'(x, y).
#pragma once
#include <cmath>

#include "../autograd/tape.hpp"

namespace marionette {

template <class T, class F, class D>
Var<T> unary_op(const char* op, const Var<T>& x, F f, D df) {
  Tensor<T> out(x.shape());
  const T* xd = x.value().data();
  T* od = out.data();
  for (index_t i = 0, n = out.numel(); i < n; ++i) od[i] = f(xd[i]);
  Tensor<T> y = out;  // shares the buffer: saved for backward without a copy
  return make_result<T>(std::move(out), op, {x}, [x, y, df](const Tensor<T>& dout) mutable {
    Tensor<T>& g = x.grad_buffer();
    const T *xd = x.value().data(), *yd = y.data(), *gd = dout.data();
    for (index_t i = 0, n = g.numel(); i < n; ++i) g[i] += gd[i] * df(xd[i], yd[i]);
  });
}

template <class T>
Var<T> relu(const Var<T>& x) {
  return unary_op<T>("relu", x, [](T v) { return v > 0 ? v : T(0); }, [](T v, T) { return T(v > 0); });
}
// PyTorch's default negative slope is 0.01; the model uses that everywhere (spec 2.1).
template <class T>
Var<T> leaky_relu(const Var<T>& x, T slope = T(0.01)) {
  return unary_op<T>("leaky_relu", x, [slope](T v) { return v > 0 ? v : slope * v; },
                     [slope](T v, T) { return v > 0 ? T(1) : slope; });
}
template <class T>
Var<T> sigmoid(const Var<T>& x) {
  return unary_op<T>("sigmoid", x, [](T v) { return T(1) / (T(1) + std::exp(-v)); },
                     [](T, T y) { return y * (T(1) - y); });
}
template <class T>
Var<T> tanh(const Var<T>& x) {
  return unary_op<T>("tanh", x, [](T v) { return std::tanh(v); }, [](T, T y) { return T(1) - y * y; });
}
// softplus(x) = log(1 + e^x), computed as PyTorch does: x itself above the threshold 20.
template <class T>
Var<T> softplus(const Var<T>& x) {
  return unary_op<T>("softplus", x,
                     [](T v) { return v > T(20) ? v : std::log1p(std::exp(v)); },
                     [](T v, T) { return v > T(20) ? T(1) : T(1) / (T(1) + std::exp(-v)); });
}
template <class T>
Var<T> exp(const Var<T>& x) {
  return unary_op<T>("exp", x, [](T v) { return std::exp(v); }, [](T, T y) { return y; });
}
template <class T>
Var<T> log(const Var<T>& x) {
  return unary_op<T>("log", x, [](T v) { return std::log(v); }, [](T v, T) { return T(1) / v; });
}
template <class T>
Var<T> abs(const Var<T>& x) {
  return unary_op<T>("abs", x, [](T v) { return std::abs(v); },
                     [](T v, T) { return v > 0 ? T(1) : (v < 0 ? T(-1) : T(0)); });
}
template <class T>
Var<T> sqrt(const Var<T>& x) {
  return unary_op<T>("sqrt", x, [](T v) { return std::sqrt(v); }, [](T, T y) { return T(0.5) / y; });
}
template <class T>
Var<T> square(const Var<T>& x) {
  return unary_op<T>("square", x, [](T v) { return v * v; }, [](T v, T) { return T(2) * v; });
}
// clamp to [lo, hi]; the gradient passes where lo <= x <= hi (PyTorch's convention).
template <class T>
Var<T> clamp(const Var<T>& x, T lo, T hi) {
  return unary_op<T>("clamp", x, [lo, hi](T v) { return v < lo ? lo : (v > hi ? hi : v); },
                     [lo, hi](T v, T) { return T(v >= lo && v <= hi); });
}

}  // namespace marionette
