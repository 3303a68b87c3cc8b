// marionette/ops/upsample.hpp: trilinear x2 upsampling (spec 2.5: the decoder's 16^3 -> 32^3 -> 64^3).
//
//   Var<T> y = upsample_trilinear2x(x /*(N, C, D, H, W)*/);   // y: (N, C, 2D, 2H, 2W)
//
// torch.nn.functional.interpolate(x, scale_factor=2, mode='trilinear', align_corners=False): half-pixel
// source positions, clamped at 0 (see kernels/reference/upsample.hpp). The backward is the adjoint,
// computed as a gather over the output (kernels/cpu/upsample.hpp) for float.
#pragma once
#include <type_traits>

#include "../autograd/tape.hpp"
#include "../kernels/cpu/upsample.hpp"
#include "../kernels/reference/upsample.hpp"

namespace marionette {


template <class T>
Var<T> upsample_trilinear2x(const Var<T>& x) {
  MARIONETTE_CHECK(x.defined() && x.rank() == 5, "upsample_trilinear2x: input must be (N, C, D, H, W), got ",
                   x.defined() ? x.shape().to_string() : std::string("an undefined Var"));
  kernels::ref::Upsample2xShape s;
  s.NC = x.dim(0) * x.dim(1);
  s.D = x.dim(2);
  s.H = x.dim(3);
  s.W = x.dim(4);
  Tensor<T> y(Shape{x.dim(0), x.dim(1), 2 * s.D, 2 * s.H, 2 * s.W});
  if constexpr (detail::use_fast_kernels<T>())
    kernels::cpu::upsample_trilinear2x_forward(y.data(), x.value().data(), s);
  else
    kernels::ref::upsample_trilinear2x_forward(y.data(), x.value().data(), s);
  return make_result<T>(std::move(y), "upsample_trilinear2x", {x}, [x, s](const Tensor<T>& dout) {
    if constexpr (detail::use_fast_kernels<T>()) {
      bool fresh = false;
      T* dx = detail::grad_for_overwrite(x, fresh);
      kernels::cpu::upsample_trilinear2x_backward(dx, dout.data(), s, fresh);
    } else {
      kernels::ref::upsample_trilinear2x_backward(x.grad_buffer().data(), dout.data(), s);
    }
  });
}

}  // namespace marionette
