// bench/bench_gaussian.cpp: the Gaussian render (spec 2.4) and the heatmap read-out (spec 2.3) at the
// shapes of bench/cases.json (K = 24 at 16^3 for batch 1, 10, 32; 64^3 at batch 1).
//
// Forward: the op with inputs that require grad (the tape node is recorded, as in training).
// Forward + backward: the op, then backward seeded with a fixed random gradient of the output(s).
// Work: the render writes g^3 floats per (n, k) with one multiply each and its backward reads them with
// two FMAs each; the read-out reads g^3 floats with two adds each and its backward writes them back.
#include <marionette/marionette.hpp>
#include <marionette/ops/gaussian.hpp>

#include "bench_common.hpp"

using namespace marionette;

MARIONETTE_BENCH_OP(gaussian_render) {
  const index_t N = c.at("batch"), K = c.at("k");
  const int g = c.at("g");
  const float sigma = c.value("sigma", 1.5f / 16);
  Rng rng(1);
  Var<float> mu(Tensor<float>::uniform({N, K, 3}, rng, -0.8, 0.8), true);
  Var<float> alpha(Tensor<float>::uniform({N, K}, rng, 0.1, 1.0), true);
  const Tensor<float> probe = Tensor<float>::normal({N, K, g, g, g}, rng);
  mbench::Result r;
  r.fwd_ms = mbench::time_ms([&] { Var<float> y = gaussian_render(mu, alpha, g, sigma); });
  r.fwdbwd_ms = mbench::time_ms([&] {
    Var<float> y = gaussian_render(mu, alpha, g, sigma);
    y.backward(probe);
  });
  const double cells = double(N * K) * g * g * g;
  r.flop_fwd = cells;
  r.flop_fwdbwd = cells * 5;
  r.bytes_fwd = cells * sizeof(float);
  // Var::backward(seed) zero-fills the output's grad buffer and adds the seed into it: three passes over
  // an output-sized buffer before the render's own backward runs (DRAM-bound at 64^3).
  r.note = "f+b includes the tape's seed copy";
  return r;
}

MARIONETTE_BENCH_OP(heatmap_readout) {
  const index_t N = c.at("batch"), K = c.at("k"), g = c.at("g");
  Rng rng(2);
  Var<float> m(Tensor<float>::uniform({N, K, g, g, g}, rng, 0.0, 1.0), true);
  const Tensor<float> dmu = Tensor<float>::normal({N, K, 3}, rng), dint = Tensor<float>::normal({N, K}, rng);
  mbench::Result r;
  r.fwd_ms = mbench::time_ms([&] { auto y = heatmap_readout(m); });
  r.fwdbwd_ms = mbench::time_ms([&] {
    auto y = heatmap_readout(m);
    y.mu.backward(dmu);
    y.intensity.backward(dint);
  });
  const double cells = double(N * K) * double(g * g * g);
  r.flop_fwd = cells * 2;
  r.flop_fwdbwd = cells * 5;
  r.bytes_fwd = cells * sizeof(float);
  r.note = "torch column: softmax + expectation";
  return r;
}
