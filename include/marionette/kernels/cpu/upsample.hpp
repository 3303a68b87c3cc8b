// marionette/kernels/cpu/upsample.hpp: the fast float trilinear x2 upsampling (same contract as
// kernels/reference/upsample.hpp, which holds the general formula).
//
// For scale 2 with align_corners=False the 1-D stencil is two fixed taps (the clamped source index
// reproduces PyTorch's border, where the position is clamped to 0 or the upper neighbour repeats):
//   out[2i]   = 0.25 x[max(i-1, 0)] + 0.75 x[i]
//   out[2i+1] = 0.75 x[i]           + 0.25 x[min(i+1, n-1)]
// and its adjoint, a 4-tap gather over the output (no scatter, so no write conflicts):
//   dx[i] = 0.25 g[max(2i-1, 0)] + 0.75 g[2i] + 0.75 g[2i+1] + 0.25 g[min(2i+2, 2n-1)]
// The 3-D op applies the stencil axis by axis. Work items are output planes (forward) and input planes
// (backward) of one (n, c) volume, so every value is computed by exactly one item, in an order that
// does not depend on the thread count.
//   forward, per output plane od:  blend two input planes along D (H x W), upsample that plane along W
//     (H x 2W), then blend pairs of its rows along H into the output rows (2H x 2W).
//   backward, per input plane d:  gather 4 output planes along D (2H x 2W), gather 4 rows of that along H
//     (H x 2W), then gather along W into the input plane (H x W).
// The along-W steps run over the whole flattened plane and then fix the values at the row borders, so
// the vector loops stay long when W is small (W = 16 is a single AVX-512 vector). They interleave
// (forward) / de-interleave (backward) even and odd lanes; the vocabulary has no shuffles, so that is a
// plain strided loop, which the compiler vectorizes with permutes. Scratch is per chunk, in L1/L2.
#pragma once
#include <algorithm>

#include "../../core/parallel.hpp"
#include "../../core/tensor.hpp"
#include "../reference/upsample.hpp"
#include "../simd/vec.hpp"

namespace marionette::kernels::cpu {

using ref::Upsample2xShape;

namespace up_detail {

constexpr index_t kGrainValues = 32768;  // output values per chunk below which the work stays serial

// y = a * p + b * q over n values.
inline void blend2(float* y, const float* p, float a, const float* q, float b, index_t n) {
  namespace v = simd;
  constexpr index_t L = v::kLanes;
  const v::VecF av = v::set1(a), bv = v::set1(b);
  index_t i = 0;
  for (; i + L <= n; i += L) v::storeu(y + i, v::fma(v::loadu(p + i), av, v::mul(v::loadu(q + i), bv)));
  if (i < n) {
    const int m = int(n - i);
    v::store_partial(y + i, v::fma(v::load_partial(p + i, m), av, v::mul(v::load_partial(q + i, m), bv)), m);
  }
}

// y (+)= 0.25 (p0 + p3) + 0.75 (p1 + p2) over n values.
template <bool kAccumulate>
inline void gather4(float* y, const float* p0, const float* p1, const float* p2, const float* p3, index_t n) {
  namespace v = simd;
  constexpr index_t L = v::kLanes;
  const v::VecF q = v::set1(0.25f), t = v::set1(0.75f);
  index_t i = 0;
  for (; i + L <= n; i += L) {
    v::VecF r = v::fma(v::add(v::loadu(p1 + i), v::loadu(p2 + i)), t,
                       v::mul(v::add(v::loadu(p0 + i), v::loadu(p3 + i)), q));
    if (kAccumulate) r = v::add(r, v::loadu(y + i));
    v::storeu(y + i, r);
  }
  if (i < n) {
    const int m = int(n - i);
    v::VecF r = v::fma(v::add(v::load_partial(p1 + i, m), v::load_partial(p2 + i, m)), t,
                       v::mul(v::add(v::load_partial(p0 + i, m), v::load_partial(p3 + i, m)), q));
    if (kAccumulate) r = v::add(r, v::load_partial(y + i, m));
    v::store_partial(y + i, r, m);
  }
}

// Along W, forward, for a whole (H, W) plane p flattened to n = H*W values (p[-1] and p[n] readable):
// even[i] = 0.25 p[i-1] + 0.75 p[i], odd[i] = 0.75 p[i] + 0.25 p[i+1], then the row borders are fixed
// (the clamped neighbour is the value itself), and out (H, 2W) = interleave(even, odd). Working on the
// whole plane keeps the vector loops long when W is small (W = 16 at 16^3 is one vector).
inline void upsample_rows(float* out, const float* p, index_t H, index_t W, float* even, float* odd) {
  namespace v = simd;
  constexpr index_t L = v::kLanes;
  const index_t n = H * W;
  const v::VecF q = v::set1(0.25f), t = v::set1(0.75f);
  index_t i = 0;
  for (; i + L <= n; i += L) {
    const v::VecF c = v::mul(v::loadu(p + i), t);
    v::storeu(even + i, v::fma(v::loadu(p + i - 1), q, c));
    v::storeu(odd + i, v::fma(v::loadu(p + i + 1), q, c));
  }
  if (i < n) {
    const int m = int(n - i);
    const v::VecF c = v::mul(v::load_partial(p + i, m), t);
    v::store_partial(even + i, v::fma(v::load_partial(p + i - 1, m), q, c), m);
    v::store_partial(odd + i, v::fma(v::load_partial(p + i + 1, m), q, c), m);
  }
  for (index_t h = 0; h < H; ++h) {  // borders: PyTorch's output there is exactly the border value
    even[h * W] = p[h * W];
    odd[h * W + W - 1] = p[h * W + W - 1];
  }
  for (index_t j = 0; j < n; ++j) {  // interleave (vectorized by the compiler)
    out[2 * j] = even[j];
    out[2 * j + 1] = odd[j];
  }
}

// Along W, backward, for a whole (H, 2W) gradient plane g: dx[h, i] (+)= 0.25 g[h, 2i-1] + 0.75 (g[h, 2i] +
// g[h, 2i+1]) + 0.25 g[h, 2i+2] with indices clamped to the row. even: n + 1 values, odd: n + 1 values,
// tmp: n values of scratch, n = H*W.
template <bool kAccumulate>
inline void downsample_rows(float* dx, const float* g, index_t H, index_t W, float* even, float* odd, float* tmp) {
  namespace v = simd;
  constexpr index_t L = v::kLanes;
  const index_t n = H * W;
  float* e = even;     // e[i] = g[2i]
  float* o = odd + 1;  // o[i] = g[2i+1]
  for (index_t j = 0; j < n; ++j) {  // de-interleave (vectorized by the compiler)
    e[j] = g[2 * j];
    o[j] = g[2 * j + 1];
  }
  e[n] = 0.f;  // read by the vector loop at the last row's end, which is fixed below
  o[-1] = 0.f;
  const v::VecF q = v::set1(0.25f), t = v::set1(0.75f);
  index_t i = 0;
  for (; i + L <= n; i += L)
    v::storeu(tmp + i, v::fma(v::add(v::loadu(e + i), v::loadu(o + i)), t,
                              v::mul(v::add(v::loadu(o + i - 1), v::loadu(e + i + 1)), q)));
  if (i < n) {
    const int m = int(n - i);
    v::store_partial(tmp + i, v::fma(v::add(v::load_partial(e + i, m), v::load_partial(o + i, m)), t,
                                     v::mul(v::add(v::load_partial(o + i - 1, m), v::load_partial(e + i + 1, m)), q)),
                     m);
  }
  // Row borders: the left neighbour of the row's first value and the right one of its last are clamped.
  for (index_t h = 0; h < H; ++h) {
    const index_t a = h * W, z = a + W - 1;
    auto at = [&](index_t k) { return k < 2 * a ? g[2 * a] : (k > 2 * z + 1 ? g[2 * z + 1] : g[k]); };
    tmp[a] = 0.25f * at(2 * a - 1) + 0.75f * (e[a] + o[a]) + 0.25f * at(2 * a + 2);
    tmp[z] = 0.25f * at(2 * z - 1) + 0.75f * (e[z] + o[z]) + 0.25f * at(2 * z + 2);
  }
  i = 0;
  for (; i + L <= n; i += L) {
    v::VecF r = v::loadu(tmp + i);
    if (kAccumulate) r = v::add(r, v::loadu(dx + i));
    v::storeu(dx + i, r);
  }
  if (i < n) {
    const int m = int(n - i);
    v::VecF r = v::load_partial(tmp + i, m);
    if (kAccumulate) r = v::add(r, v::load_partial(dx + i, m));
    v::store_partial(dx + i, r, m);
  }
}

// The two source planes / rows of output index o along an axis of size n: (lo, 0.25 or 0.75), (hi, ...).
struct Taps {
  index_t a, b;
  float wa, wb;
};
inline Taps forward_taps(index_t o, index_t n) {
  const index_t i = o / 2;
  if (o % 2 == 0) return {std::max<index_t>(i - 1, 0), i, 0.25f, 0.75f};
  return {i, std::min<index_t>(i + 1, n - 1), 0.75f, 0.25f};
}

}  // namespace up_detail

// Same contract as ref::upsample_trilinear2x_forward (float).
inline void upsample_trilinear2x_forward(float* y, const float* x, const Upsample2xShape& s) {
  using namespace up_detail;
  const index_t D = s.D, H = s.H, W = s.W, OH = 2 * H, OW = 2 * W;
  if (s.NC * D * H * W == 0) return;
  const index_t plane_in = H * W, plane_out = OH * OW;
  const index_t items = s.NC * 2 * D;
  parallel_for(0, items, std::max<index_t>(1, kGrainValues / plane_out), [&](index_t b, index_t e) {
    Tensor<float> buf(Shape{5 * plane_in + 2});  // caching allocator: no page faults per call
    float* P = buf.data() + 1;       // (H, W): two input planes blended along D; P[-1], P[H*W] padding
    float* even = P + plane_in + 1;  // (H, W)
    float* odd = even + plane_in;    // (H, W)
    float* Q = odd + plane_in;       // (H, 2W): P upsampled along W
    P[-1] = P[plane_in] = 0.f;       // only feed lanes that the border fix overwrites
    for (index_t item = b; item < e; ++item) {
      const index_t nc = item / (2 * D), od = item % (2 * D);
      const Taps td = forward_taps(od, D);
      const float* xa = x + (nc * D + td.a) * plane_in;
      const float* xb = x + (nc * D + td.b) * plane_in;
      if (td.a == td.b) std::copy(xa, xa + plane_in, P);  // the clamped border plane
      else blend2(P, xa, td.wa, xb, td.wb, plane_in);
      upsample_rows(Q, P, H, W, even, odd);
      float* yp = y + (nc * 2 * D + od) * plane_out;
      for (index_t oh = 0; oh < OH; ++oh) {
        const Taps th = forward_taps(oh, H);
        if (th.a == th.b) std::copy(Q + th.a * OW, Q + th.a * OW + OW, yp + oh * OW);
        else blend2(yp + oh * OW, Q + th.a * OW, th.wa, Q + th.b * OW, th.wb, OW);
      }
    }
  });
}

// Same contract as ref::upsample_trilinear2x_backward (float): accumulates into dx, or, if overwrite_dx,
// writes dx without reading it (the op passes that for a freshly allocated gradient).
inline void upsample_trilinear2x_backward(float* dx, const float* dy, const Upsample2xShape& s,
                                          bool overwrite_dx = false) {
  using namespace up_detail;
  const index_t D = s.D, H = s.H, W = s.W, OD = 2 * D, OH = 2 * H, OW = 2 * W;
  if (s.NC * D * H * W == 0) return;
  const index_t plane_in = H * W, plane_out = OH * OW;
  const index_t items = s.NC * D;
  parallel_for(0, items, std::max<index_t>(1, kGrainValues / (4 * plane_out)), [&](index_t b, index_t e) {
    Tensor<float> buf(Shape{plane_out + 2 * plane_in + 3 * (plane_in + 1)});
    float* R = buf.data();          // (2H, 2W): 4 output planes gathered along D
    float* S = R + plane_out;       // (H, 2W): R gathered along H
    float* even = S + 2 * plane_in;  // plane_in + 1 values
    float* odd = even + plane_in + 1;
    float* tmp = odd + plane_in + 1;
    for (index_t item = b; item < e; ++item) {
      const index_t nc = item / D, d = item % D;
      auto plane = [&](index_t od) { return dy + (nc * OD + od) * plane_out; };
      gather4<false>(R, plane(std::max<index_t>(2 * d - 1, 0)), plane(2 * d), plane(2 * d + 1),
                     plane(std::min<index_t>(2 * d + 2, OD - 1)), plane_out);
      auto row = [&](index_t oh) { return R + oh * OW; };
      for (index_t h = 0; h < H; ++h)
        gather4<false>(S + h * OW, row(std::max<index_t>(2 * h - 1, 0)), row(2 * h), row(2 * h + 1),
                       row(std::min<index_t>(2 * h + 2, OH - 1)), OW);
      float* dxp = dx + (nc * D + d) * plane_in;
      if (overwrite_dx) downsample_rows<false>(dxp, S, H, W, even, odd, tmp);
      else downsample_rows<true>(dxp, S, H, W, even, odd, tmp);
    }
  });
}

}  // namespace marionette::kernels::cpu
