// bench/bench_conv3d.cpp: conv3d and conv_transpose3d at the shapes of bench/cases.json (PERF.md section 4).
//
// Forward: the op on inputs that require grad (the tape node is recorded, as in training).
// Forward + backward: the op, then backward seeded with a fixed random gradient, computing dx, dw and db
// (what PyTorch's autograd.grad over input and parameters computes). x's gradient is released after every
// repetition, as an activation's gradient is in a training step (so its zero-filled buffer is part of the
// time); w's and b's accumulate, as parameters' do.
// Work: 2 Ci Co k^3 per output voxel (conv3d) or per input voxel (conv_transpose3d); the backward does the
// same twice more (data and weight gradients).
#include <marionette/marionette.hpp>
#include <marionette/ops/conv3d.hpp>

#include "bench_common.hpp"

using namespace marionette;

namespace {

template <class Op>
mbench::Result time_conv(Var<float>& x, Var<float>& w, Var<float>& b, Op op, double flop_fwd) {
  Rng rng(3);
  Var<float> y0 = op();
  const Tensor<float> probe = Tensor<float>::normal(y0.shape(), rng);
  y0 = Var<float>();
  mbench::Result r;
  r.fwd_ms = mbench::time_ms([&] { Var<float> y = op(); });
  r.fwdbwd_ms = mbench::time_ms([&] {
    Var<float> y = op();
    y.backward(probe);
    x.zero_grad(true);
  });
  r.flop_fwd = flop_fwd;
  r.flop_fwdbwd = 3 * flop_fwd;
  (void)w, (void)b;
  return r;
}

}  // namespace

MARIONETTE_BENCH_OP(conv3d) {
  const index_t N = c.at("batch"), Ci = c.at("cin"), Co = c.at("cout"), S = c.at("size");
  const int k = c.at("k"), s = c.at("stride"), p = c.at("pad");
  Rng rng(1);
  Var<float> x(Tensor<float>::normal({N, Ci, S, S, S}, rng), true);
  Var<float> w(Tensor<float>::normal({Co, Ci, k, k, k}, rng, 0, 0.05), true);
  Var<float> b(Tensor<float>::normal({Co}, rng), true);
  const index_t o = (S + 2 * p - k) / s + 1;
  const double flop = 2.0 * double(Ci * Co) * k * k * k * double(N * o * o * o);
  return time_conv(x, w, b, [&] { return conv3d(x, w, b, {s, p}); }, flop);
}

MARIONETTE_BENCH_OP(conv_transpose3d) {
  const index_t N = c.at("batch"), Ci = c.at("cin"), Co = c.at("cout"), S = c.at("size");
  const int k = c.at("k"), s = c.at("stride"), p = c.value("pad", 0), op = c.value("output_padding", 0);
  Rng rng(2);
  Var<float> x(Tensor<float>::normal({N, Ci, S, S, S}, rng), true);
  Var<float> w(Tensor<float>::normal({Ci, Co, k, k, k}, rng, 0, 0.05), true);
  Var<float> b(Tensor<float>::normal({Co}, rng), true);
  const double flop = 2.0 * double(Ci * Co) * k * k * k * double(N * S * S * S);
  return time_conv(x, w, b, [&] { return conv_transpose3d(x, w, b, {s, p, op}); }, flop);
}
