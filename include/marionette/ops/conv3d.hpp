// marionette/ops/conv3d.hpp: differentiable conv3d and conv_transpose3d (PyTorch semantics, NCDHW).
//
//   Var<T> y = conv3d(x, w, b, {stride, padding});                       x (N,Ci,D,H,W), w (Co,Ci,k,k,k)
//   Var<T> y = conv_transpose3d(x, w, b, {stride, padding, output_padding});   w (Ci,Co,k,k,k)
// b is (Co) or an undefined Var<T>() for no bias. Cubic kernels, one stride and one zero padding for all
// three axes. float runs the fast kernels of kernels/cpu/conv3d.hpp (the reference ones if
// MARIONETTE_FORCE_REFERENCE is defined); double runs kernels/reference/conv3d.hpp.
// Backward saves x and w (shared buffers, no copies) and computes only the gradients that are needed.
#pragma once
#include "../autograd/tape.hpp"
#include "../kernels/cpu/conv3d.hpp"
#include "../kernels/reference/conv3d.hpp"

namespace marionette {

struct Conv3dParams {
  int stride = 1;
  int padding = 0;
};
struct ConvTranspose3dParams {
  int stride = 2;
  int padding = 0;
  int output_padding = 0;
};

namespace detail {

// Kernel selection: one place decides fast (float) or reference. The backward kernels accumulate into dx;
// the fast ones can also overwrite it (kOverwritesDx), which spares zero-filling a fresh gradient buffer.
template <class T>
struct ConvKernels {
  static constexpr bool kOverwritesDx = false;
  static void conv_fwd(T* y, const T* x, const T* w, const T* b, const Conv3dShape& g) {
    conv3d_forward_ref<T>(y, x, w, b, g);
  }
  static void conv_bwd(T* dx, T* dw, T* db, const T* dy, const T* x, const T* w, const Conv3dShape& g, bool) {
    conv3d_backward_ref<T>(dx, dw, db, dy, x, w, g);
  }
  static void tconv_fwd(T* y, const T* x, const T* w, const T* b, const Conv3dShape& g) {
    conv_transpose3d_forward_ref<T>(y, x, w, b, g);
  }
  static void tconv_bwd(T* dx, T* dw, T* db, const T* dy, const T* x, const T* w, const Conv3dShape& g, bool) {
    conv_transpose3d_backward_ref<T>(dx, dw, db, dy, x, w, g);
  }
};
#ifndef MARIONETTE_FORCE_REFERENCE
template <>
struct ConvKernels<float> {
  static constexpr bool kOverwritesDx = true;
  static void conv_fwd(float* y, const float* x, const float* w, const float* b, const Conv3dShape& g) {
    cpu::conv3d_forward(y, x, w, b, g);
  }
  static void conv_bwd(float* dx, float* dw, float* db, const float* dy, const float* x, const float* w,
                       const Conv3dShape& g, bool accumulate_dx) {
    cpu::conv3d_backward(dx, dw, db, dy, x, w, g, accumulate_dx);
  }
  static void tconv_fwd(float* y, const float* x, const float* w, const float* b, const Conv3dShape& g) {
    cpu::conv_transpose3d_forward(y, x, w, b, g);
  }
  static void tconv_bwd(float* dx, float* dw, float* db, const float* dy, const float* x, const float* w,
                        const Conv3dShape& g, bool accumulate_dx) {
    cpu::conv_transpose3d_backward(dx, dw, db, dy, x, w, g, accumulate_dx);
  }
};
#endif

// The backward of both ops: gradients only for the inputs that need them. When no gradient has reached x
// yet and the kernels can overwrite, dx goes into a fresh (not zero-filled) buffer that becomes x's grad.
template <class T, class Bwd>
void conv_backward_into(const Var<T>& x, const Var<T>& w, const Var<T>& b, const Tensor<T>& dy, Bwd&& bwd) {
  Tensor<T> fresh;
  T* dx = nullptr;
  if (needs_grad(x)) {
    if (ConvKernels<T>::kOverwritesDx && !x.has_grad()) {
      fresh = Tensor<T>(x.shape());
      dx = fresh.data();
    } else {
      dx = x.grad_buffer().data();
    }
  }
  T* dw = needs_grad(w) ? w.grad_buffer().data() : nullptr;
  T* db = needs_grad(b) ? b.grad_buffer().data() : nullptr;
  bwd(dx, dw, db, dy.data(), !fresh.defined());
  if (fresh.defined()) x.node()->grad = std::move(fresh);
}

// Shared checks; `wc_in` is the weight axis that must match x's channels (1 for conv3d, 0 for the
// transposed conv) and `wc_out` the one that gives the output channels.
template <class T>
Conv3dShape conv_common_checks(const char* op, const Var<T>& x, const Var<T>& w, const Var<T>& b, int wc_in,
                               int wc_out, int stride, int padding) {
  MARIONETTE_CHECK(x.defined() && w.defined(), op, ": undefined input or weight");
  MARIONETTE_CHECK(x.rank() == 5, op, ": input must be (N, C, D, H, W), got shape ", x.shape());
  MARIONETTE_CHECK(w.rank() == 5, op, ": weight must be rank 5, got shape ", w.shape());
  MARIONETTE_CHECK(w.dim(2) == w.dim(3) && w.dim(3) == w.dim(4) && w.dim(2) >= 1, op,
                   ": weight must have a cubic kernel, got shape ", w.shape());
  MARIONETTE_CHECK(x.dim(1) == w.dim(wc_in), op, ": input shape ", x.shape(), " has ", x.dim(1),
                   " channels but weight shape ", w.shape(), " expects ", w.dim(wc_in));
  MARIONETTE_CHECK(stride >= 1, op, ": stride must be >= 1, got ", stride);
  MARIONETTE_CHECK(padding >= 0, op, ": padding must be >= 0, got ", padding);
  if (b.defined())
    MARIONETTE_CHECK(b.rank() == 1 && b.dim(0) == w.dim(wc_out), op, ": bias shape ", b.shape(),
                     " does not match weight shape ", w.shape(), " (expected (", w.dim(wc_out), "))");
  Conv3dShape g;
  g.N = x.dim(0), g.Ci = x.dim(1), g.Co = w.dim(wc_out);
  g.D = x.dim(2), g.H = x.dim(3), g.W = x.dim(4);
  g.k = int(w.dim(2)), g.s = stride, g.p = padding;
  return g;
}

}  // namespace detail

// y = conv3d(x, w) + b, PyTorch's F.conv3d with a cubic kernel: Do = (D + 2 padding - k) / stride + 1.
template <class T>
Var<T> conv3d(const Var<T>& x, const Var<T>& w, const Var<T>& b, Conv3dParams p = {}) {
  Conv3dShape g = detail::conv_common_checks("conv3d", x, w, b, 1, 0, p.stride, p.padding);
  auto out_len = [&](index_t n) { return n + 2 * g.p - g.k < 0 ? index_t(0) : (n + 2 * g.p - g.k) / g.s + 1; };
  g.Do = out_len(g.D), g.Ho = out_len(g.H), g.Wo = out_len(g.W);
  MARIONETTE_CHECK(g.Do > 0 && g.Ho > 0 && g.Wo > 0, "conv3d: output size would be <= 0 for input shape ",
                   x.shape(), ", weight shape ", w.shape(), ", stride ", g.s, ", padding ", g.p);
  Tensor<T> y(Shape{g.N, g.Co, g.Do, g.Ho, g.Wo});
  detail::ConvKernels<T>::conv_fwd(y.data(), x.value().data(), w.value().data(),
                                   b.defined() ? b.value().data() : nullptr, g);
  return make_result<T>(std::move(y), "conv3d", {x, w, b}, [x, w, b, g](const Tensor<T>& dy) {
    detail::conv_backward_into<T>(x, w, b, dy, [&](T* dx, T* dw, T* db, const T* d, bool acc) {
      detail::ConvKernels<T>::conv_bwd(dx, dw, db, d, x.value().data(), w.value().data(), g, acc);
    });
  });
}

// y = conv_transpose3d(x, w) + b, PyTorch's F.conv_transpose3d with a cubic kernel and w (Ci, Co, k, k, k):
// Do = (D - 1) stride - 2 padding + k + output_padding, output_padding < stride.
template <class T>
Var<T> conv_transpose3d(const Var<T>& x, const Var<T>& w, const Var<T>& b, ConvTranspose3dParams p = {}) {
  Conv3dShape g = detail::conv_common_checks("conv_transpose3d", x, w, b, 0, 1, p.stride, p.padding);
  MARIONETTE_CHECK(p.output_padding >= 0 && p.output_padding < p.stride,
                   "conv_transpose3d: output_padding must be in [0, stride), got ", p.output_padding,
                   " with stride ", p.stride);
  auto out_len = [&](index_t n) { return (n - 1) * g.s - 2 * g.p + g.k + p.output_padding; };
  g.Do = out_len(g.D), g.Ho = out_len(g.H), g.Wo = out_len(g.W);
  MARIONETTE_CHECK(g.Do > 0 && g.Ho > 0 && g.Wo > 0,
                   "conv_transpose3d: output size would be <= 0 for input shape ", x.shape(), ", weight shape ",
                   w.shape(), ", stride ", g.s, ", padding ", g.p, ", output_padding ", p.output_padding);
  Tensor<T> y(Shape{g.N, g.Co, g.Do, g.Ho, g.Wo});
  detail::ConvKernels<T>::tconv_fwd(y.data(), x.value().data(), w.value().data(),
                                    b.defined() ? b.value().data() : nullptr, g);
  return make_result<T>(std::move(y), "conv_transpose3d", {x, w, b}, [x, w, b, g](const Tensor<T>& dy) {
    detail::conv_backward_into<T>(x, w, b, dy, [&](T* dx, T* dw, T* db, const T* d, bool acc) {
      detail::ConvKernels<T>::tconv_bwd(dx, dw, db, d, x.value().data(), w.value().data(), g, acc);
    });
  });
}

}  // namespace marionette
