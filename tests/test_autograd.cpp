// Tape semantics: accumulation on fan-out, no_grad, detach, memory release, broadcasting, errors.
#include <marionette/marionette.hpp>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

TEST_CASE("fan-out accumulates: d/dx (x*x + x) = 2x + 1") {
  Var<double> x(Tensor<double>::from({3}, {1, -2, 0.5}), true);
  Var<double> y = sum(x * x + x);
  y.backward();
  CHECK(x.grad()[0] == doctest::Approx(3));
  CHECK(x.grad()[1] == doctest::Approx(-3));
  CHECK(x.grad()[2] == doctest::Approx(2));
  // A second backward adds to the existing gradient.
  sum(x * x + x).backward();
  CHECK(x.grad()[0] == doctest::Approx(6));
  x.zero_grad();
  CHECK(x.grad()[0] == 0);
}

TEST_CASE("no_grad records nothing, detach cuts history") {
  Var<double> x(Tensor<double>::ones({2}), true);
  {
    NoGrad ng;
    Var<double> y = x * x;
    CHECK_FALSE(y.requires_grad());
  }
  Var<double> d = (x * x).detach();
  CHECK_FALSE(d.requires_grad());
  Var<double> z = sum(d * x);
  z.backward();
  CHECK(x.grad()[0] == doctest::Approx(1));  // d is treated as a constant 1
}

TEST_CASE("backward releases the graph; memory reaches a steady state over steps") {
  auto& alloc = CachingAllocator::instance();
  Var<float> w(Tensor<float>::ones({256, 256}), true);
  std::size_t after_first = 0;
  for (int step = 0; step < 2000; ++step) {
    Var<float> x(Tensor<float>::full({256, 256}, 0.5f));
    Var<float> loss = mean(tanh(w * x + w));
    loss.backward();
    w.zero_grad();
    if (step == 1) after_first = alloc.in_use_bytes();
  }
  CHECK(alloc.in_use_bytes() <= after_first);
}

TEST_CASE("backward of a non-scalar needs a seed; shape errors name op and shapes") {
  Var<double> a(Tensor<double>::ones({2, 3}), true), b(Tensor<double>::ones({4, 3}), true);
  std::string m = error_message([&] { add(a, b); });
  CHECK(m.find("add") != std::string::npos);
  CHECK(m.find("(2, 3)") != std::string::npos);
  CHECK(m.find("(4, 3)") != std::string::npos);
  CHECK(error_message([&] { (a * a).backward(); }).find("not a scalar") != std::string::npos);
}

TEST_CASE("gradcheck: elementwise with broadcasting") {
  auto a = rand_var({2, 3, 4}, 1), b = rand_var({3, 1}, 2), c = rand_var({4}, 3, true, 0.5, 2.0);
  expect_gradcheck([](const auto& in) { return add(in[0], in[1]); }, {a, b});
  expect_gradcheck([](const auto& in) { return sub(in[0], in[1]); }, {a, b});
  expect_gradcheck([](const auto& in) { return mul(in[0], in[1]); }, {a, b});
  expect_gradcheck([](const auto& in) { return div(in[0], in[1]); }, {a, c});
  expect_gradcheck([](const auto& in) { return affine(in[0], 2.5, -1.0); }, {a});
}

TEST_CASE("gradcheck: unary ops") {
  // Values kept away from kinks (0 for relu/abs, the clamp bounds).
  Rng rng(7);
  Tensor<double> t({3, 5});
  for (auto& v : t) { double u = rng.uniform(0.1, 1.5); v = rng.uniform() < 0.5 ? -u : u; }
  Var<double> x(t, true);
  Var<double> pos(Tensor<double>::uniform({3, 5}, rng, 0.2, 3.0), true);
  expect_gradcheck([](const auto& in) { return relu(in[0]); }, {x});
  expect_gradcheck([](const auto& in) { return leaky_relu(in[0], 0.01); }, {x});
  expect_gradcheck([](const auto& in) { return sigmoid(in[0]); }, {x});
  expect_gradcheck([](const auto& in) { return marionette::tanh(in[0]); }, {x});
  expect_gradcheck([](const auto& in) { return softplus(in[0]); }, {x});
  expect_gradcheck([](const auto& in) { return marionette::exp(in[0]); }, {x});
  expect_gradcheck([](const auto& in) { return marionette::log(in[0]); }, {pos});
  expect_gradcheck([](const auto& in) { return marionette::abs(in[0]); }, {x});
  expect_gradcheck([](const auto& in) { return marionette::sqrt(in[0]); }, {pos});
  expect_gradcheck([](const auto& in) { return square(in[0]); }, {x});
  expect_gradcheck([](const auto& in) { return clamp(in[0], -1.0, 1.0); }, {x});
}

TEST_CASE("gradcheck: reductions") {
  auto x = rand_var({2, 3, 4}, 11);
  expect_gradcheck([](const auto& in) { return sum(in[0]); }, {x});
  expect_gradcheck([](const auto& in) { return sum(in[0], {1}); }, {x});
  expect_gradcheck([](const auto& in) { return sum(in[0], {0, 2}, true); }, {x});
  expect_gradcheck([](const auto& in) { return mean(in[0], {-1}); }, {x});
  expect_gradcheck([](const auto& in) { return marionette::max(in[0], 1); }, {x});
}

TEST_CASE("gradcheck catches a wrong backward") {
  // A deliberately wrong op: forward x^2, backward claims 3x.
  auto wrong = [](const Var<double>& x) {
    return unary_op<double>("wrong", x, [](double v) { return v * v; }, [](double v, double) { return 3 * v; });
  };
  auto r = gradcheck<double>([&](const auto& in) { return wrong(in[0]); }, {rand_var({4}, 5)});
  CHECK_FALSE(r.ok);
  // And one that overwrites instead of accumulating.
  auto overwrite = [](const Var<double>& x) {
    Tensor<double> out = x.value().clone();
    return make_result<double>(std::move(out), "overwrite", {x}, [x](const Tensor<double>& d) mutable {
      x.grad_buffer() = d.clone();
    });
  };
  auto r2 = gradcheck<double>([&](const auto& in) { return overwrite(in[0]); }, {rand_var({4}, 6)});
  CHECK_FALSE(r2.ok);
  CHECK(r2.message.find("accumulate") != std::string::npos);
}
