// marionette/nn/group_norm.hpp: GroupNorm(groups, C) with affine weight (init 1) and bias (init 0).
// Spec 2.1 uses groups = C/16; the decoder uses GN(4) and GN(2). affine = false has no parameters.
#pragma once
#include "../ops/norm.hpp"
#include "module.hpp"

namespace marionette::nn {

template <class T>
class GroupNorm : public Module<T> {
 public:
  Var<T> weight;  // (C), gamma; undefined when affine = false
  Var<T> bias;    // (C), beta; undefined when affine = false

  // No Rng: the init is constant. Arguments as torch.nn.GroupNorm(num_groups, num_channels, eps, affine).
  GroupNorm(int num_groups, index_t num_channels, double eps = 1e-5, bool affine = true)
      : Module<T>("GroupNorm"), num_groups_(num_groups), num_channels_(num_channels), eps_(eps) {
    MARIONETTE_CHECK(num_groups > 0 && num_channels > 0 && num_channels % num_groups == 0, "GroupNorm: ",
                     num_channels, " channels cannot be split into ", num_groups, " groups");
    if (affine) {
      weight = this->register_parameter("weight", Var<T>::parameter(Tensor<T>::ones({num_channels})));
      bias = this->register_parameter("bias", Var<T>::parameter(Tensor<T>::zeros({num_channels})));
    }
  }

  // x: (N, C, ...) -> same shape
  Var<T> forward(const Var<T>& x) const { return group_norm(x, num_groups_, weight, bias, T(eps_)); }
  Var<T> operator()(const Var<T>& x) const { return forward(x); }

  int num_groups() const { return num_groups_; }
  index_t num_channels() const { return num_channels_; }
  double eps() const { return eps_; }

 private:
  int num_groups_;
  index_t num_channels_;
  double eps_;
};

}  // namespace marionette::nn
