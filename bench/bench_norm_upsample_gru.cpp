// bench/bench_norm_upsample_gru.cpp: group norm (spec 2.1, 2.5), trilinear x2 upsampling (spec 2.5) and
// the GRU cell (spec 5) at the shapes of bench/cases.json.
//
// Forward: the op with inputs that require grad (the tape node is recorded, as in training).
// Forward + backward: the op, then backward seeded with a fixed random gradient of the output, into
// every input and parameter (PyTorch's column: torch.autograd.grad over the same set). The input's
// gradient is released before each repetition, as for an activation inside a network, whose gradient
// is created by the backward sweep (the kernels then write it instead of accumulating into it).
// Work: group norm and trilinear are memory bound, so they report bytes: the minimal traffic is
//   group norm   forward read x, write y (2 tensors); backward read x, dy, write dx (3 more)
//   trilinear    forward read x, write y = 8 x (9 input-sized tensors); backward the same again
// The GRU reports FLOP: 2 B 3H (I + H) forward, three times that for forward + backward.
#include <marionette/marionette.hpp>
#include <marionette/ops/gru.hpp>
#include <marionette/ops/norm.hpp>
#include <marionette/ops/upsample.hpp>

#include <cstdio>

#include "bench_common.hpp"

using namespace marionette;

namespace {
std::string fwdbwd_bandwidth_note(double bytes, double ms) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "f+b %.1f GB/s", bytes / (ms * 1e6));
  return buf;
}
}  // namespace

MARIONETTE_BENCH_OP(group_norm) {
  const index_t N = c.at("batch"), C = c.at("channels"), s = c.at("size");
  const int G = c.at("groups");
  Rng rng(1);
  Var<float> x(Tensor<float>::normal({N, C, s, s, s}, rng), true);
  Var<float> gamma(Tensor<float>::uniform({C}, rng, 0.5, 1.5), true), beta(Tensor<float>::uniform({C}, rng, -0.5, 0.5), true);
  const Tensor<float> probe = Tensor<float>::normal(x.shape(), rng);
  mbench::Result r;
  r.fwd_ms = mbench::time_ms([&] { Var<float> y = group_norm(x, G, gamma, beta); });
  r.fwdbwd_ms = mbench::time_ms([&] {
    x.zero_grad(true);
    Var<float> y = group_norm(x, G, gamma, beta);
    y.backward(probe);
  });
  const double tensor_bytes = double(x.numel()) * sizeof(float);
  r.bytes_fwd = 2 * tensor_bytes;
  r.note = fwdbwd_bandwidth_note(5 * tensor_bytes, r.fwdbwd_ms);
  return r;
}

MARIONETTE_BENCH_OP(upsample_trilinear2x) {
  const index_t N = c.at("batch"), C = c.at("channels"), s = c.at("size");
  Rng rng(2);
  Var<float> x(Tensor<float>::normal({N, C, s, s, s}, rng), true);
  const Tensor<float> probe = Tensor<float>::normal({N, C, 2 * s, 2 * s, 2 * s}, rng);
  mbench::Result r;
  r.fwd_ms = mbench::time_ms([&] { Var<float> y = upsample_trilinear2x(x); });
  r.fwdbwd_ms = mbench::time_ms([&] {
    x.zero_grad(true);
    Var<float> y = upsample_trilinear2x(x);
    y.backward(probe);
  });
  const double in_bytes = double(x.numel()) * sizeof(float);
  r.bytes_fwd = 9 * in_bytes;
  r.note = fwdbwd_bandwidth_note(18 * in_bytes, r.fwdbwd_ms);
  return r;
}

MARIONETTE_BENCH_OP(gru_cell) {
  const index_t B = c.at("batch"), I = c.at("input"), H = c.at("hidden");
  Rng rng(3);
  const double k = 1.0 / std::sqrt(double(H));  // PyTorch's GRUCell init range
  auto param = [&](const Shape& sh) { return Var<float>::parameter(Tensor<float>::uniform(sh, rng, -k, k)); };
  Var<float> w_ih = param({3 * H, I}), w_hh = param({3 * H, H}), b_ih = param({3 * H}), b_hh = param({3 * H});
  Var<float> x(Tensor<float>::normal({B, I}, rng), true), h(Tensor<float>::normal({B, H}, rng), true);
  const Tensor<float> probe = Tensor<float>::normal({B, H}, rng);
  mbench::Result r;
  r.fwd_ms = mbench::time_ms([&] { Var<float> y = gru_cell(x, h, w_ih, w_hh, b_ih, b_hh); });
  r.fwdbwd_ms = mbench::time_ms([&] {
    x.zero_grad(true);
    h.zero_grad(true);
    Var<float> y = gru_cell(x, h, w_ih, w_hh, b_ih, b_hh);
    y.backward(probe);
  });
  r.flop_fwd = 2.0 * double(B) * 3 * double(H) * double(I + H);
  r.flop_fwdbwd = 3 * r.flop_fwd;
  return r;
}
