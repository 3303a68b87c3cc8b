// 04_gru: the GRU cell, PyTorch's gate layout, unrolled over time with backpropagation through time.
//
// What it shows: h' = gru_cell(x, h, W_ih, W_hh, b_ih, b_hh) with the rows of W ordered [r; z; n]:
//   r = s(W_ir x + b_ir + W_hr h + b_hr),  z = s(W_iz x + b_iz + W_hz h + b_hz)
//   n = tanh(W_in x + b_in + r * (W_hn h + b_hn)),  h' = (1 - z) * n + z * h
// A GRUCell module owns those weights; calling it T times builds a graph through time, and one
// backward() gives the gradient of a loss at the end with respect to the weights (BPTT).
// Paper: the dynamics module's recurrence (spec 5) is a GRUCell of hidden size 512.
// Run: ./example_04_gru
// Expect: a small GRU learns to output the running mean of its inputs; the loss falls ~10x.
#include <marionette/marionette.hpp>
#include <marionette/nn/gru_cell.hpp>
#include <marionette/nn/linear.hpp>
#include <marionette/ops/loss.hpp>
#include <marionette/optim/adam.hpp>

#include <cstdio>

int main() {
  try {
    using namespace marionette;
    Rng rng(4);
    const int B = 16, T = 8, H = 16;
    nn::GRUCell<float> cell(rng, 1, H);
    nn::Linear<float> head(rng, H, 1);
    std::vector<Var<float>> params = cell.parameters();
    for (auto& p : head.parameters()) params.push_back(p);
    optim::Adam<float> adam(params, optim::AdamOptions{1e-2});

    double first = 0, last = 0;
    for (int step = 0; step < 300; ++step) {
      // A batch of sequences x_t ~ U(-1, 1); the target is the mean of x_1..x_T.
      Tensor<float> xs = Tensor<float>::uniform({T, B, 1}, rng);
      Tensor<float> target = Tensor<float>::zeros({B, 1});
      for (int t = 0; t < T; ++t)
        for (int b = 0; b < B; ++b) target[b] += xs[t * B + b] / T;
      Var<float> h(Tensor<float>::zeros({B, H}));
      for (int t = 0; t < T; ++t) {
        Tensor<float> xt({B, 1});
        std::copy(xs.data() + t * B, xs.data() + (t + 1) * B, xt.data());
        h = cell(Var<float>(xt), h);  // one step of the recurrence
      }
      Var<float> loss = mse(head(h), Var<float>(target));
      for (auto& p : params) p.zero_grad();
      loss.backward();  // through all T steps
      adam.step();
      if (step == 0) first = loss.item();
      last = loss.item();
    }
    std::printf("running-mean GRU: loss %.5f -> %.5f after 300 Adam steps\n", first, last);
    return last < first / 10 ? 0 : 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 1;
  }
}
