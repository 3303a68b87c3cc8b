// marionette/kernels/reference/upsample.hpp: trilinear x2 upsampling, plain loops (the spec for the fast
// kernel in kernels/cpu/upsample.hpp). Spec 2.5: the decoder upsamples 16^3 -> 32^3 -> 64^3 with
// torch.nn.functional.interpolate(scale_factor=2, mode='trilinear', align_corners=False).
//
// Along each axis of input size n, output index o (0 <= o < 2n) samples the half-pixel source position
//   src = max((o + 0.5) / 2 - 0.5, 0)        (PyTorch clamps negative positions to 0)
//   i0 = floor(src), i1 = min(i0 + 1, n - 1), l1 = src - i0, l0 = 1 - l1
// and the output is the product of the three axes' weights over the 8 corners:
//   y[o_d, o_h, o_w] = sum_{a,b,c in {0,1}} ld_a lh_b lw_c x[id_a, ih_b, iw_c]
// For scale 2 the weights are 0.25 / 0.75 (and 1 / 0 at o = 0, where src is clamped).
// Backward scatters dy through the same weights (adjoint). Nothing is cached.
// Buffers (row-major): x, dx (NC, D, H, W); y, dy (NC, 2D, 2H, 2W), NC = batch x channels.
// Backward ACCUMULATES (+=) into dx.
#pragma once
#include <algorithm>
#include <cmath>

#include "../../config.hpp"

namespace marionette::kernels::ref {

struct Upsample2xShape {
  index_t NC = 0, D = 0, H = 0, W = 0;  // input sizes; the output is (NC, 2D, 2H, 2W)
};

// The two source indices and weights of output index o along an axis of input size n (scale 2,
// align_corners=False), exactly as PyTorch's area_pixel_compute_source_index + linear weights.
template <class T>
struct LinearTap {
  index_t i0, i1;
  T l0, l1;
};
template <class T>
LinearTap<T> upsample2x_tap(index_t o, index_t n) {
  const T scale = T(0.5);  // input size / output size
  T src = (T(o) + T(0.5)) * scale - T(0.5);
  if (src < T(0)) src = T(0);
  const index_t i0 = std::min<index_t>(index_t(src), n - 1);
  const index_t i1 = i0 + (i0 < n - 1 ? 1 : 0);
  const T l1 = src - T(i0);
  return {i0, i1, T(1) - l1, l1};
}

template <class T>
void upsample_trilinear2x_forward(T* y, const T* x, const Upsample2xShape& s) {
  const index_t OD = 2 * s.D, OH = 2 * s.H, OW = 2 * s.W;
  for (index_t nc = 0; nc < s.NC; ++nc) {
    const T* xv = x + nc * s.D * s.H * s.W;
    T* yv = y + nc * OD * OH * OW;
    for (index_t od = 0; od < OD; ++od) {
      const LinearTap<T> td = upsample2x_tap<T>(od, s.D);
      for (index_t oh = 0; oh < OH; ++oh) {
        const LinearTap<T> th = upsample2x_tap<T>(oh, s.H);
        for (index_t ow = 0; ow < OW; ++ow) {
          const LinearTap<T> tw = upsample2x_tap<T>(ow, s.W);
          auto at = [&](index_t d, index_t h, index_t w) { return xv[(d * s.H + h) * s.W + w]; };
          yv[(od * OH + oh) * OW + ow] =
              td.l0 * (th.l0 * (tw.l0 * at(td.i0, th.i0, tw.i0) + tw.l1 * at(td.i0, th.i0, tw.i1)) +
                       th.l1 * (tw.l0 * at(td.i0, th.i1, tw.i0) + tw.l1 * at(td.i0, th.i1, tw.i1))) +
              td.l1 * (th.l0 * (tw.l0 * at(td.i1, th.i0, tw.i0) + tw.l1 * at(td.i1, th.i0, tw.i1)) +
                       th.l1 * (tw.l0 * at(td.i1, th.i1, tw.i0) + tw.l1 * at(td.i1, th.i1, tw.i1)));
        }
      }
    }
  }
}

template <class T>
void upsample_trilinear2x_backward(T* dx, const T* dy, const Upsample2xShape& s) {
  const index_t OD = 2 * s.D, OH = 2 * s.H, OW = 2 * s.W;
  for (index_t nc = 0; nc < s.NC; ++nc) {
    T* dxv = dx + nc * s.D * s.H * s.W;
    const T* dyv = dy + nc * OD * OH * OW;
    for (index_t od = 0; od < OD; ++od) {
      const LinearTap<T> td = upsample2x_tap<T>(od, s.D);
      for (index_t oh = 0; oh < OH; ++oh) {
        const LinearTap<T> th = upsample2x_tap<T>(oh, s.H);
        for (index_t ow = 0; ow < OW; ++ow) {
          const LinearTap<T> tw = upsample2x_tap<T>(ow, s.W);
          const T g = dyv[(od * OH + oh) * OW + ow];
          auto at = [&](index_t d, index_t h, index_t w) -> T& { return dxv[(d * s.H + h) * s.W + w]; };
          at(td.i0, th.i0, tw.i0) += td.l0 * th.l0 * tw.l0 * g;
          at(td.i0, th.i0, tw.i1) += td.l0 * th.l0 * tw.l1 * g;
          at(td.i0, th.i1, tw.i0) += td.l0 * th.l1 * tw.l0 * g;
          at(td.i0, th.i1, tw.i1) += td.l0 * th.l1 * tw.l1 * g;
          at(td.i1, th.i0, tw.i0) += td.l1 * th.l0 * tw.l0 * g;
          at(td.i1, th.i0, tw.i1) += td.l1 * th.l0 * tw.l1 * g;
          at(td.i1, th.i1, tw.i0) += td.l1 * th.l1 * tw.l0 * g;
          at(td.i1, th.i1, tw.i1) += td.l1 * th.l1 * tw.l1 * g;
        }
      }
    }
  }
}

}  // namespace marionette::kernels::ref
