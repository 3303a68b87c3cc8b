// marionette/nn/conv_transpose3d.hpp: ConvTranspose3d(in, out, k, stride, padding, output_padding, bias).
//
// The weight is (Ci, Co, k, k, k) as in PyTorch, so the default init's fan_in is Co * k^3 (init.hpp).
// The default stride is 1, as torch.nn.ConvTranspose3d's (the op's ConvTranspose3dParams defaults to 2,
// the hourglass's Up block).
#pragma once
#include "../ops/conv3d.hpp"
#include "init.hpp"
#include "module.hpp"

namespace marionette::nn {

template <class T>
class ConvTranspose3d : public Module<T> {
 public:
  Var<T> weight;  // (Ci, Co, k, k, k)
  Var<T> bias;    // (Co), undefined when bias = false

  // Arguments after the Rng follow torch.nn.ConvTranspose3d's positional order (without groups).
  ConvTranspose3d(Rng& rng, index_t in_channels, index_t out_channels, int kernel_size, int stride = 1,
                  int padding = 0, int output_padding = 0, bool with_bias = true)
      : Module<T>("ConvTranspose3d"),
        in_channels_(in_channels),
        out_channels_(out_channels),
        kernel_size_(kernel_size) {
    MARIONETTE_CHECK(in_channels > 0 && out_channels > 0 && kernel_size > 0 && stride > 0 && padding >= 0 &&
                         output_padding >= 0 && output_padding < stride,
                     "ConvTranspose3d: bad arguments in ", in_channels, " out ", out_channels, " k ", kernel_size,
                     " stride ", stride, " padding ", padding, " output_padding ", output_padding);
    params_.stride = stride;
    params_.padding = padding;
    params_.output_padding = output_padding;
    const index_t k = kernel_size;
    weight = this->register_parameter("weight", Var<T>::parameter(Tensor<T>({in_channels, out_channels, k, k, k})));
    if (with_bias) bias = this->register_parameter("bias", Var<T>::parameter(Tensor<T>({out_channels})));
    init::default_weight_bias_(weight.value(), with_bias ? &bias.value() : nullptr, rng);
  }

  // x: (N, Ci, D, H, W) -> (N, Co, (D-1)*stride - 2*padding + k + output_padding, ...)
  Var<T> forward(const Var<T>& x) const { return conv_transpose3d(x, weight, bias, params_); }
  Var<T> operator()(const Var<T>& x) const { return forward(x); }

  index_t in_channels() const { return in_channels_; }
  index_t out_channels() const { return out_channels_; }
  int kernel_size() const { return kernel_size_; }
  const ConvTranspose3dParams& params() const { return params_; }

 private:
  index_t in_channels_, out_channels_;
  int kernel_size_;
  ConvTranspose3dParams params_;
};

}  // namespace marionette::nn
