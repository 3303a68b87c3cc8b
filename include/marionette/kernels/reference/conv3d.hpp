// marionette/kernels/reference/conv3d.hpp: dense 3-D convolution and transposed convolution as plain
// loops over the defining sums. This file is the specification the fast kernels (kernels/cpu/conv3d.hpp)
// are tested against; it favours reading like the math over speed.
//
// Semantics are PyTorch's Conv3d / ConvTranspose3d with a cubic kernel k, one stride s and one zero
// padding p on every axis:
//   conv3d            y[n,co,o] = b[co] + sum_{ci,t} w[co,ci,t] x[n,ci,s*o + t - p]     (t, o 3-vectors)
//   conv_transpose3d  y[n,co,s*i + t - p] += w[ci,co,t] x[n,ci,i]   (y starts at b[co]), i.e. the adjoint
//                     of conv3d in x, with the weight in PyTorch's (Ci, Co, k, k, k) layout.
// Out-of-range input positions read as zero (zero padding); out-of-range output positions are dropped.
#pragma once
#include "../../config.hpp"

namespace marionette {

// The sizes of one call. x (N, Ci, D, H, W) is the op's input and y (N, Co, Do, Ho, Wo) its output.
//   conv3d:           w (Co, Ci, k, k, k), Do = (D + 2p - k) / s + 1
//   conv_transpose3d: w (Ci, Co, k, k, k), Do = (D - 1) s - 2p + k + output_padding
// The output sizes are stored, not derived, so that conv_transpose3d's output_padding needs no field.
struct Conv3dShape {
  index_t N = 0, Ci = 0, Co = 0;
  index_t D = 0, H = 0, W = 0;     // input spatial size
  index_t Do = 0, Ho = 0, Wo = 0;  // output spatial size
  int k = 1, s = 1, p = 0;
};

namespace detail {
// Visits every (input position, output position, tap) triple linked by i = s*o + t - p on all three axes
// with both positions in range, as f(i_offset, o_offset, t_offset) with offsets into one (D,H,W) volume,
// one (Do,Ho,Wo) volume and the k^3 taps. Both conv3d and conv_transpose3d are sums over these triples.
template <class F>
void for_each_conv_triple(const Conv3dShape& g, F&& f) {
  const index_t k = g.k;
  for (index_t od = 0; od < g.Do; ++od)
    for (index_t kd = 0; kd < k; ++kd) {
      const index_t id = od * g.s + kd - g.p;
      if (id < 0 || id >= g.D) continue;
      for (index_t oh = 0; oh < g.Ho; ++oh)
        for (index_t kh = 0; kh < k; ++kh) {
          const index_t ih = oh * g.s + kh - g.p;
          if (ih < 0 || ih >= g.H) continue;
          for (index_t ow = 0; ow < g.Wo; ++ow)
            for (index_t kw = 0; kw < k; ++kw) {
              const index_t iw = ow * g.s + kw - g.p;
              if (iw < 0 || iw >= g.W) continue;
              f((id * g.H + ih) * g.W + iw, (od * g.Ho + oh) * g.Wo + ow, (kd * k + kh) * k + kw);
            }
        }
    }
}

// The same triples for conv_transpose3d, whose input is the small side: o = s*i + t - p.
template <class F>
void for_each_transposed_triple(const Conv3dShape& g, F&& f) {
  Conv3dShape c = g;  // as a conv3d from the transposed conv's output (Do,...) to its input (D,...)
  c.D = g.Do, c.H = g.Ho, c.W = g.Wo, c.Do = g.D, c.Ho = g.H, c.Wo = g.W;
  for_each_conv_triple(c, [&](index_t o, index_t i, index_t t) { f(i, o, t); });
}
}  // namespace detail

// conv3d forward. y (N,Co,Do,Ho,Wo) = conv(x (N,Ci,D,H,W), w (Co,Ci,k,k,k)) + b (Co); b may be null.
// y is overwritten. Backward needs x and w.
template <class T>
void conv3d_forward_ref(T* y, const T* x, const T* w, const T* b, const Conv3dShape& g) {
  const index_t in_vol = g.D * g.H * g.W, out_vol = g.Do * g.Ho * g.Wo, taps = index_t(g.k) * g.k * g.k;
  for (index_t n = 0; n < g.N; ++n)
    for (index_t co = 0; co < g.Co; ++co) {
      T* yc = y + (n * g.Co + co) * out_vol;
      for (index_t o = 0; o < out_vol; ++o) yc[o] = b ? b[co] : T(0);
      for (index_t ci = 0; ci < g.Ci; ++ci) {
        const T* xc = x + (n * g.Ci + ci) * in_vol;
        const T* wc = w + (co * g.Ci + ci) * taps;
        detail::for_each_conv_triple(g, [&](index_t i, index_t o, index_t t) { yc[o] += wc[t] * xc[i]; });
      }
    }
}

// conv3d backward, accumulating: dx (N,Ci,D,H,W) += d/dx, dw (Co,Ci,k,k,k) += d/dw, db (Co) += d/db,
// from dy (N,Co,Do,Ho,Wo) and the saved x, w. Any of dx, dw, db may be null (not needed).
template <class T>
void conv3d_backward_ref(T* dx, T* dw, T* db, const T* dy, const T* x, const T* w, const Conv3dShape& g) {
  const index_t in_vol = g.D * g.H * g.W, out_vol = g.Do * g.Ho * g.Wo, taps = index_t(g.k) * g.k * g.k;
  for (index_t n = 0; n < g.N; ++n)
    for (index_t co = 0; co < g.Co; ++co) {
      const T* dyc = dy + (n * g.Co + co) * out_vol;
      if (db)
        for (index_t o = 0; o < out_vol; ++o) db[co] += dyc[o];
      for (index_t ci = 0; ci < g.Ci; ++ci) {
        const T* xc = x + (n * g.Ci + ci) * in_vol;
        const T* wc = w + (co * g.Ci + ci) * taps;
        T* dxc = dx ? dx + (n * g.Ci + ci) * in_vol : nullptr;
        T* dwc = dw ? dw + (co * g.Ci + ci) * taps : nullptr;
        detail::for_each_conv_triple(g, [&](index_t i, index_t o, index_t t) {
          if (dxc) dxc[i] += wc[t] * dyc[o];
          if (dwc) dwc[t] += dyc[o] * xc[i];
        });
      }
    }
}

// conv_transpose3d forward. y (N,Co,Do,Ho,Wo) = b (Co) + sum over x (N,Ci,D,H,W) scattered through
// w (Ci,Co,k,k,k); b may be null. y is overwritten. Backward needs x and w.
template <class T>
void conv_transpose3d_forward_ref(T* y, const T* x, const T* w, const T* b, const Conv3dShape& g) {
  const index_t in_vol = g.D * g.H * g.W, out_vol = g.Do * g.Ho * g.Wo, taps = index_t(g.k) * g.k * g.k;
  for (index_t n = 0; n < g.N; ++n)
    for (index_t co = 0; co < g.Co; ++co) {
      T* yc = y + (n * g.Co + co) * out_vol;
      for (index_t o = 0; o < out_vol; ++o) yc[o] = b ? b[co] : T(0);
      for (index_t ci = 0; ci < g.Ci; ++ci) {
        const T* xc = x + (n * g.Ci + ci) * in_vol;
        const T* wc = w + (ci * g.Co + co) * taps;
        detail::for_each_transposed_triple(g, [&](index_t i, index_t o, index_t t) { yc[o] += wc[t] * xc[i]; });
      }
    }
}

// conv_transpose3d backward, accumulating: dx (N,Ci,D,H,W), dw (Ci,Co,k,k,k), db (Co) from
// dy (N,Co,Do,Ho,Wo) and the saved x, w. Any of dx, dw, db may be null.
template <class T>
void conv_transpose3d_backward_ref(T* dx, T* dw, T* db, const T* dy, const T* x, const T* w,
                                   const Conv3dShape& g) {
  const index_t in_vol = g.D * g.H * g.W, out_vol = g.Do * g.Ho * g.Wo, taps = index_t(g.k) * g.k * g.k;
  for (index_t n = 0; n < g.N; ++n)
    for (index_t co = 0; co < g.Co; ++co) {
      const T* dyc = dy + (n * g.Co + co) * out_vol;
      if (db)
        for (index_t o = 0; o < out_vol; ++o) db[co] += dyc[o];
      for (index_t ci = 0; ci < g.Ci; ++ci) {
        const T* xc = x + (n * g.Ci + ci) * in_vol;
        const T* wc = w + (ci * g.Co + co) * taps;
        T* dxc = dx ? dx + (n * g.Ci + ci) * in_vol : nullptr;
        T* dwc = dw ? dw + (ci * g.Co + co) * taps : nullptr;
        detail::for_each_transposed_triple(g, [&](index_t i, index_t o, index_t t) {
          if (dxc) dxc[i] += wc[t] * dyc[o];
          if (dwc) dwc[t] += dyc[o] * xc[i];
        });
      }
    }
}

}  // namespace marionette
