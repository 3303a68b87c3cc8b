// marionette/nn/gru_cell.hpp: GRUCell(I, H), PyTorch's parameters (gate order r, z, n) and init.
// Every weight and bias is U(-1/sqrt(H), 1/sqrt(H)), drawn in the order weight_ih, weight_hh, bias_ih,
// bias_hh (PyTorch's registration order).
#pragma once
#include "../ops/gru.hpp"
#include "init.hpp"
#include "module.hpp"

namespace marionette::nn {

template <class T>
class GRUCell : public Module<T> {
 public:
  Var<T> weight_ih;  // (3H, I)
  Var<T> weight_hh;  // (3H, H)
  Var<T> bias_ih;    // (3H), undefined when bias = false
  Var<T> bias_hh;    // (3H), undefined when bias = false

  GRUCell(Rng& rng, index_t input_size, index_t hidden_size, bool with_bias = true)
      : Module<T>("GRUCell"), input_size_(input_size), hidden_size_(hidden_size) {
    MARIONETTE_CHECK(input_size > 0 && hidden_size > 0, "GRUCell: bad sizes input ", input_size, " hidden ",
                     hidden_size);
    const index_t H3 = 3 * hidden_size;
    weight_ih = this->register_parameter("weight_ih", Var<T>::parameter(Tensor<T>({H3, input_size})));
    weight_hh = this->register_parameter("weight_hh", Var<T>::parameter(Tensor<T>({H3, hidden_size})));
    if (with_bias) {
      bias_ih = this->register_parameter("bias_ih", Var<T>::parameter(Tensor<T>({H3})));
      bias_hh = this->register_parameter("bias_hh", Var<T>::parameter(Tensor<T>({H3})));
    }
    const double bound = init::default_bound(hidden_size);
    for (auto& p : this->parameters()) init::uniform_(p, rng, -bound, bound);
  }

  // x: (B, I), h: (B, H) -> h': (B, H). An undefined h means zeros, as PyTorch's hx = None.
  Var<T> forward(const Var<T>& x, const Var<T>& h) const {
    Var<T> h0 = h.defined() ? h : Var<T>(Tensor<T>::zeros({x.dim(0), hidden_size_}));
    return gru_cell(x, h0, weight_ih, weight_hh, bias_ih, bias_hh);
  }
  Var<T> operator()(const Var<T>& x, const Var<T>& h = Var<T>()) const { return forward(x, h); }

  index_t input_size() const { return input_size_; }
  index_t hidden_size() const { return hidden_size_; }

 private:
  index_t input_size_, hidden_size_;
};

}  // namespace marionette::nn
