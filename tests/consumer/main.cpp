// Built by scripts/consumer_check.sh against an installed marionette: fits y = 3x with one parameter.
#include <marionette/marionette.hpp>

#include <cstdio>

int main() {
  using namespace marionette;
  Var<float> w = Var<float>::parameter(Tensor<float>::zeros({1}), "w");
  Var<float> x(Tensor<float>::from({4}, {1, 2, 3, 4})), y(Tensor<float>::from({4}, {3, 6, 9, 12}));
  for (int step = 0; step < 200; ++step) {
    Var<float> loss = mean(square(w * x - y));
    loss.backward();
    w.value()[0] -= 0.02f * w.grad()[0];
    w.zero_grad();
  }
  std::printf("marionette %s consumer: w = %.4f (expected 3)\n", MARIONETTE_VERSION_STRING, w.value()[0]);
  return std::abs(w.value()[0] - 3.f) < 1e-3f ? 0 : 1;
}
