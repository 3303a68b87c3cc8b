// 02_gradcheck_your_op: add an op of your own (kernel pair, op wrapper) and check its gradient.
//
// What it shows: the three layers of every marionette op, on a small example, swish(x) = x * sigmoid(x):
//   1. a kernel pair: plain forward and backward loops, templated on the scalar, no autograd;
//   2. the op: computes the forward, saves what backward needs, registers the backward closure with
//      make_result in the same function body; backward ADDS into the input's gradient;
//   3. the check: gradcheck in double (central differences against the closure, plus a check that the
//      closure accumulates rather than overwrites).
// Run: ./example_02_gradcheck_your_op
// Expect: "swish: gradient check passed" and a deliberately wrong variant caught.
#include <marionette/marionette.hpp>

#include <cmath>
#include <cstdio>

namespace my {
using namespace marionette;

// 1. Kernels. out(n) = x s(x), with s the logistic sigmoid; dx(n) += dout * (s + x s (1 - s)).
template <class T>
void swish_forward(T* out, const T* x, index_t n) {
  for (index_t i = 0; i < n; ++i) out[i] = x[i] / (T(1) + std::exp(-x[i]));
}
template <class T>
void swish_backward(T* dx, const T* dout, const T* x, index_t n, bool wrong = false) {
  for (index_t i = 0; i < n; ++i) {
    T s = T(1) / (T(1) + std::exp(-x[i]));
    T d = s + x[i] * s * (T(1) - s);
    dx[i] += dout[i] * (wrong ? s : d);  // the wrong variant forgets the second term
  }
}

// 2. The op. Only x is saved (the closure captures the input Var, which keeps its value alive).
template <class T>
Var<T> swish(const Var<T>& x, bool wrong = false) {
  Tensor<T> out(x.shape());
  swish_forward(out.data(), x.value().data(), x.numel());
  return make_result<T>(std::move(out), "swish", {x}, [x, wrong](const Tensor<T>& dout) {
    swish_backward(x.grad_buffer().data(), dout.data(), x.value().data(), x.numel(), wrong);
  });
}
}  // namespace my

int main() {
  try {
    using namespace marionette;
    // 3. The check, in double. The inputs are seeded so the run is reproducible.
    Rng rng(42);
    Var<double> x(Tensor<double>::uniform({4, 5}, rng, -3, 3), true);
    auto ok = gradcheck<double>([](const auto& in) { return my::swish(in[0]); }, {x});
    std::printf("swish: gradient check %s (%lld elements, max error %.2e)\n", ok.ok ? "passed" : "FAILED",
                (long long)ok.checked, ok.max_abs_err);
    auto bad = gradcheck<double>([](const auto& in) { return my::swish(in[0], true); }, {x});
    std::printf("wrong swish: gradient check %s\n%s", bad.ok ? "passed (?!)" : "failed, as it should",
                bad.message.substr(0, 200).c_str());
    return ok.ok && !bad.ok ? 0 : 1;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 1;
  }
}
