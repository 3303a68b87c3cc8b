// 01_tensors_and_tape: tensors, the autograd tape, and one gradient you can check by hand.
//
// What it shows: a Tensor is a shape plus an aligned buffer; a Var records the ops applied to it;
// backward() walks that record in reverse and leaves d(loss)/d(param) in each parameter's grad().
// Paper: none yet; this is the engine under every later example.
// Run: ./example_01_tensors_and_tape
// Expect: the analytic gradient of loss = mean((w * x + b - y)^2) printed next to a hand-derived one.
#include <marionette/marionette.hpp>

#include <cstdio>

int main() {
  try {
    using namespace marionette;
    // 1. Tensors: shape (2, 3), filled from values; copies share storage, clone() copies.
    Tensor<float> x = Tensor<float>::from({2, 3}, {1, 2, 3, 4, 5, 6});
    Tensor<float> y = Tensor<float>::from({2, 3}, {2, 4, 6, 8, 10, 12});
    std::printf("x has shape %s and %lld elements\n", x.shape().to_string().c_str(), (long long)x.numel());

    // 2. Parameters are Vars that require grad; inputs are plain Vars.
    Var<float> w = Var<float>::parameter(Tensor<float>::full({1}, 0.5f), "w");
    Var<float> b = Var<float>::parameter(Tensor<float>::zeros({3}), "b");  // broadcast over rows
    Var<float> vx(x), vy(y);

    // 3. The forward pass records a graph (the tape): mul, add, sub, square, mean.
    Var<float> pred = w * vx + b;
    Var<float> loss = mean(square(pred - vy));
    std::printf("loss = %.4f\n", loss.item());

    // 4. backward() fills w.grad() and b.grad(). By hand: dL/dw = mean(2 (w x + b - y) x).
    loss.backward();
    double by_hand = 0;
    for (int i = 0; i < 6; ++i) by_hand += 2.0 * (0.5 * x[i] - y[i]) * x[i] / 6.0;
    std::printf("dL/dw: tape %.4f, by hand %.4f\n", w.grad()[0], by_hand);
    std::printf("dL/db: %.4f %.4f %.4f (each sums over the 2 broadcast rows)\n", b.grad()[0], b.grad()[1],
                b.grad()[2]);

    // 5. Inside NoGrad nothing is recorded: cheap inference.
    {
      NoGrad ng;
      Var<float> p = w * vx + b;
      std::printf("under NoGrad the result requires grad: %s\n", p.requires_grad() ? "yes" : "no");
    }
    return std::abs(w.grad()[0] - by_hand) < 1e-3 ? 0 : 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 1;
  }
}
