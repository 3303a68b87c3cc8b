// marionette/nn/conv3d.hpp: Conv3d(in, out, k, stride, padding, bias), cubic kernels, PyTorch's init.
#pragma once
#include "../ops/conv3d.hpp"
#include "init.hpp"
#include "module.hpp"

namespace marionette::nn {

template <class T>
class Conv3d : public Module<T> {
 public:
  Var<T> weight;  // (Co, Ci, k, k, k)
  Var<T> bias;    // (Co), undefined when bias = false

  // Arguments after the Rng follow torch.nn.Conv3d's positional order.
  Conv3d(Rng& rng, index_t in_channels, index_t out_channels, int kernel_size, int stride = 1, int padding = 0,
         bool with_bias = true)
      : Module<T>("Conv3d"), in_channels_(in_channels), out_channels_(out_channels), kernel_size_(kernel_size) {
    MARIONETTE_CHECK(in_channels > 0 && out_channels > 0 && kernel_size > 0 && stride > 0 && padding >= 0,
                     "Conv3d: bad arguments in ", in_channels, " out ", out_channels, " k ", kernel_size, " stride ",
                     stride, " padding ", padding);
    params_.stride = stride;
    params_.padding = padding;
    const index_t k = kernel_size;
    weight = this->register_parameter("weight", Var<T>::parameter(Tensor<T>({out_channels, in_channels, k, k, k})));
    if (with_bias) bias = this->register_parameter("bias", Var<T>::parameter(Tensor<T>({out_channels})));
    init::default_weight_bias_(weight.value(), with_bias ? &bias.value() : nullptr, rng);
  }

  // x: (N, Ci, D, H, W) -> (N, Co, D', H', W')
  Var<T> forward(const Var<T>& x) const { return conv3d(x, weight, bias, params_); }
  Var<T> operator()(const Var<T>& x) const { return forward(x); }

  index_t in_channels() const { return in_channels_; }
  index_t out_channels() const { return out_channels_; }
  int kernel_size() const { return kernel_size_; }
  const Conv3dParams& params() const { return params_; }

 private:
  index_t in_channels_, out_channels_;
  int kernel_size_;
  Conv3dParams params_;
};

}  // namespace marionette::nn
