// marionette/nn/init.hpp: parameter initializers, PyTorch's defaults, all drawn from a seeded Rng.
//
// PyTorch's default for Linear and Conv/ConvTranspose weights is kaiming_uniform_(w, a = sqrt(5)):
//   gain  = sqrt(2 / (1 + a^2)) = sqrt(1/3),  bound = sqrt(3) * gain / sqrt(fan_in) = 1 / sqrt(fan_in),
// and the bias is U(-1/sqrt(fan_in), 1/sqrt(fan_in)) with the same fan_in. fan_in is computed from the
// weight's shape as torch.nn.init._calculate_fan_in_and_fan_out does: dim 1 times the product of dims
// 2.. (the receptive field). For a ConvTranspose weight (Ci, Co, k, k, k) that is Co * k^3, which is
// what PyTorch does too (it does not swap the dims). GRU/LSTM cells draw every weight and bias from
// U(-1/sqrt(H), 1/sqrt(H)). Spec 2.6's custom stage-1 init is normal_(w, 0, std) plus zeros_(b).
//
// Values are drawn in memory order, one Rng draw per element (normal: Box-Muller pairs), so a seed
// gives the same weights on every platform. They are not PyTorch's numbers (its generator differs).
#pragma once
#include <cmath>
#include <utility>

#include "../autograd/var.hpp"
#include "../core/error.hpp"
#include "../core/rng.hpp"
#include "../core/tensor.hpp"

namespace marionette::nn::init {

// (fan_in, fan_out) of a weight of rank >= 2: (dim1 * receptive, dim0 * receptive).
inline std::pair<index_t, index_t> fan_in_fan_out(const Shape& s) {
  MARIONETTE_CHECK(s.rank() >= 2, "init: fan in and fan out need a weight of rank >= 2, got shape ", s);
  index_t receptive = 1;
  for (int i = 2; i < s.rank(); ++i) receptive *= s[i];
  return {s[1] * receptive, s[0] * receptive};
}

template <class T>
void uniform_(Tensor<T>& t, Rng& rng, double lo, double hi) {
  for (auto& v : t) v = T(rng.uniform(lo, hi));
}
template <class T>
void normal_(Tensor<T>& t, Rng& rng, double mean, double std) {
  for (auto& v : t) v = T(rng.normal(mean, std));
}
template <class T>
void constant_(Tensor<T>& t, double value) {
  t.fill(T(value));
}
template <class T>
void zeros_(Tensor<T>& t) {
  t.fill(T(0));
}
template <class T>
void ones_(Tensor<T>& t) {
  t.fill(T(1));
}

// kaiming_uniform_ with mode fan_in and the leaky_relu gain for slope a (PyTorch's defaults otherwise).
template <class T>
void kaiming_uniform_(Tensor<T>& w, Rng& rng, double a = 0) {
  const index_t fan_in = fan_in_fan_out(w.shape()).first;
  MARIONETTE_CHECK(fan_in > 0, "kaiming_uniform_: zero fan in for shape ", w.shape());
  const double gain = std::sqrt(2.0 / (1.0 + a * a));
  const double bound = std::sqrt(3.0) * gain / std::sqrt(double(fan_in));
  uniform_(w, rng, -bound, bound);
}

// 1/sqrt(fan_in): the bound of PyTorch's default bias init (and, for a = sqrt(5), of the weight).
inline double default_bound(index_t fan_in) { return fan_in > 0 ? 1.0 / std::sqrt(double(fan_in)) : 0.0; }

// PyTorch's reset_parameters() of Linear, Conv*d and ConvTranspose*d: weight kaiming_uniform_(a=sqrt(5)),
// bias (if defined) U(-1/sqrt(fan_in), 1/sqrt(fan_in)). Weight first, then bias, from the same Rng.
template <class T>
void default_weight_bias_(Tensor<T>& w, Tensor<T>* b, Rng& rng) {
  kaiming_uniform_(w, rng, std::sqrt(5.0));
  if (b && b->defined()) {
    const double bound = default_bound(fan_in_fan_out(w.shape()).first);
    uniform_(*b, rng, -bound, bound);
  }
}

// Var overloads write into the parameter's value buffer (the handle stays the same).
template <class T>
void uniform_(Var<T>& v, Rng& rng, double lo, double hi) { uniform_(v.value(), rng, lo, hi); }
template <class T>
void normal_(Var<T>& v, Rng& rng, double mean, double std) { normal_(v.value(), rng, mean, std); }
template <class T>
void constant_(Var<T>& v, double value) { constant_(v.value(), value); }
template <class T>
void zeros_(Var<T>& v) { zeros_(v.value()); }
template <class T>
void ones_(Var<T>& v) { ones_(v.value()); }
template <class T>
void kaiming_uniform_(Var<T>& v, Rng& rng, double a = 0) { kaiming_uniform_(v.value(), rng, a); }

}  // namespace marionette::nn::init
