// marionette/nn/linear.hpp: Linear(in, out), y = x W^T + b, PyTorch's parameters and default init.
#pragma once
#include "../ops/linalg.hpp"
#include "init.hpp"
#include "module.hpp"

namespace marionette::nn {

template <class T>
class Linear : public Module<T> {
 public:
  Var<T> weight;  // (out, in)
  Var<T> bias;    // (out), undefined when bias = false

  Linear(Rng& rng, index_t in_features, index_t out_features, bool with_bias = true)
      : Module<T>("Linear"), in_features_(in_features), out_features_(out_features) {
    MARIONETTE_CHECK(in_features > 0 && out_features > 0, "Linear: bad sizes in ", in_features, " out ",
                     out_features);
    weight = this->register_parameter("weight", Var<T>::parameter(Tensor<T>({out_features, in_features})));
    if (with_bias) bias = this->register_parameter("bias", Var<T>::parameter(Tensor<T>({out_features})));
    init::default_weight_bias_(weight.value(), with_bias ? &bias.value() : nullptr, rng);
  }

  // x: (B, in) -> (B, out)
  Var<T> forward(const Var<T>& x) const { return linear(x, weight, bias); }
  Var<T> operator()(const Var<T>& x) const { return forward(x); }

  index_t in_features() const { return in_features_; }
  index_t out_features() const { return out_features_; }

 private:
  index_t in_features_, out_features_;
};

}  // namespace marionette::nn
