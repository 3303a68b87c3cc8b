// optim/: Adam against PyTorch's formula, the step schedule, clip_grad_norm, and a tiny training run.
#include <marionette/marionette.hpp>
#include <marionette/nn/linear.hpp>
#include <marionette/nn/module.hpp>
#include <marionette/optim/adam.hpp>
#include <marionette/optim/schedule.hpp>

#include <cmath>
#include <limits>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
namespace otol {
constexpr double kAdamVsFormula = 1e-13;     // double Adam vs the textbook formula (reassociation only)
constexpr double kAdamFloatVsDouble = 1e-5;  // float Adam vs double Adam over a few steps (abs)
constexpr double kQuadraticSolution = 1e-4;  // Adam at a small final rate reaches the minimum this closely
constexpr double kClip = 1e-12;              // clip_grad_norm arithmetic in double
constexpr double kLossReduction = 10;        // the toy regression must cut its loss at least this much
}  // namespace otol

// loss = sum(p^2), so g = 2 p: the gradient is exactly known at every step.
template <class T>
void quadratic_grad(Var<T>& p) {
  p.zero_grad(true);
  sum(square(p)).backward();
}

void check_values(const Var<double>& p, const std::vector<double>& expect) {
  REQUIRE(p.numel() == index_t(expect.size()));
  for (std::size_t i = 0; i < expect.size(); ++i) CHECK(std::abs(p.value()[i] - expect[i]) <= otol::kAdamVsFormula);
}
}  // namespace

TEST_CASE("Adam: three steps match PyTorch's formula, computed by hand") {
  // Reference values: p -= lr * m_hat / (sqrt(v_hat) + eps) with m_hat = m / (1 - b1^t),
  // v_hat = v / (1 - b2^t), evaluated in Python float64 (step 1 by hand: m_hat = g, v_hat = g^2, so
  // p1 = p0 - lr * g / (|g| + eps) = 1 - 0.1 * 2 / (2 + 1e-8) = 0.9000000005).
  SUBCASE("defaults (betas 0.9/0.999, eps 1e-8), lr 0.1") {
    Var<double> p = Var<double>::parameter(Tensor<double>::from({3}, {1.0, -2.0, 0.5}));
    optim::AdamOptions o;
    o.lr = 0.1;
    optim::Adam<double> adam({p}, o);
    const std::vector<std::vector<double>> expect = {
        {0.90000000049999995, -1.9000000002499999, 0.40000000099999999},
        {0.80041222869179285, -1.8001664861157012, 0.30118742165916684},
        {0.70158627294603026, -1.7006233920464653, 0.20487125256029964}};
    for (int t = 0; t < 3; ++t) {
      quadratic_grad(p);
      adam.step();
      check_values(p, expect[t]);
      CHECK(adam.state()[0].step == t + 1);
    }
  }
  SUBCASE("betas 0.8/0.9, eps 1e-3 (eps visible), L2 weight decay 0.1") {
    Var<double> p = Var<double>::parameter(Tensor<double>::from({3}, {1.0, -2.0, 0.5}));
    optim::AdamOptions o;
    o.lr = 0.1, o.beta1 = 0.8, o.beta2 = 0.9, o.eps = 1e-3, o.weight_decay = 0.1;
    optim::Adam<double> adam({p}, o);
    const std::vector<std::vector<double>> expect = {
        {0.90004759638267495, -1.9000238038562247, 0.40009514747859182},
        {0.80054406186128413, -1.8002311006241234, 0.30146413284931689},
        {0.70186795155847537, -1.7007563979929741, 0.20553390085798229}};
    for (int t = 0; t < 3; ++t) {
      quadratic_grad(p);
      adam.step();
      check_values(p, expect[t]);
    }
  }
}

TEST_CASE("Adam: float follows double; params without grad are skipped; reset and set_lr") {
  Var<float> pf = Var<float>::parameter(Tensor<float>::from({2}, {0.3f, -0.7f}));
  Var<double> pd = Var<double>::parameter(Tensor<double>::from({2}, {0.3f, -0.7f}));
  optim::Adam<float> af({pf}, {0.05});
  optim::Adam<double> ad({pd}, {0.05});
  for (int t = 0; t < 5; ++t) {
    quadratic_grad(pf);
    quadratic_grad(pd);
    af.step();
    ad.step();
  }
  for (int i = 0; i < 2; ++i) CHECK(std::abs(double(pf.value()[i]) - pd.value()[i]) <= otol::kAdamFloatVsDouble);

  Var<double> a = Var<double>::parameter(Tensor<double>::ones({2}));
  Var<double> frozen = Var<double>::parameter(Tensor<double>::ones({2}));
  optim::Adam<double> adam({a, frozen}, {0.1});
  quadratic_grad(a);
  adam.step();
  CHECK(frozen.value()[0] == 1.0);
  CHECK(adam.state()[1].step == 0);
  CHECK_FALSE(adam.state()[1].exp_avg.defined());
  CHECK(adam.state()[0].step == 1);

  // A zero-filled (not released) gradient is still a gradient: the moments decay and p moves, as in
  // PyTorch with set_to_none=False.
  adam.zero_grad(false);
  const double before = a.value()[0];
  adam.step();
  CHECK(adam.state()[0].step == 2);
  CHECK(a.value()[0] < before);

  adam.reset();
  CHECK(adam.state()[0].step == 0);
  CHECK_FALSE(adam.state()[0].exp_avg.defined());
  adam.set_lr(0.25);
  CHECK(adam.lr() == 0.25);
  // After reset the first step is again lr * g / (|g| + eps): 0.25 * sign(g) up to eps.
  const double x0 = a.value()[0];
  quadratic_grad(a);
  adam.step();
  CHECK(std::abs((x0 - a.value()[0]) - 0.25) <= 1e-7);

  CHECK(error_message([&] { adam.set_lr(-1); }).find("negative") != std::string::npos);
  optim::AdamOptions bad;
  bad.beta1 = 1.0;
  CHECK(error_message([&] { optim::Adam<double>({a}, bad); }).find("betas") != std::string::npos);
}

TEST_CASE("Adam converges on a quadratic") {
  // f(p) = sum (p - c)^2 with an ill-conditioned scale per coordinate.
  Var<double> p = Var<double>::parameter(Tensor<double>::zeros({4}));
  Var<double> c(Tensor<double>::from({4}, {1.0, -3.0, 0.25, 10.0}));
  Var<double> s(Tensor<double>::from({4}, {1.0, 100.0, 0.01, 3.0}));
  optim::Adam<double> adam({p}, {0.1});
  for (int t = 0; t < 3000; ++t) {
    if (t == 2000) adam.set_lr(0.001);
    adam.zero_grad();
    sum(s * square(p - c)).backward();
    adam.step();
  }
  for (int i = 0; i < 4; ++i) CHECK(std::abs(p.value()[i] - c.value()[i]) <= otol::kQuadraticSolution);
}

TEST_CASE("StepSchedule: spec 6.2 (lr, lr/4 from the first decay, lr/10 from the second)") {
  optim::StepSchedule aist{4e-4, 60, 140};
  CHECK(aist.lr_at(0) == 4e-4);
  CHECK(aist.lr_at(59) == 4e-4);
  CHECK(aist.lr_at(60) == 4e-4 * 0.25);
  CHECK(aist.lr_at(139) == 4e-4 * 0.25);
  CHECK(aist.lr_at(140) == 4e-4 * 0.1);
  CHECK(aist.lr_at(199) == 4e-4 * 0.1);
  CHECK(aist.factor_at(100) == 0.25);
  auto stage2 = optim::StepSchedule::constant(4e-4);
  CHECK(stage2.lr_at(1000000) == 4e-4);
  optim::StepSchedule bad{1e-3, 50, 10};
  CHECK(error_message([&] { bad.lr_at(0); }).find("first decay") != std::string::npos);
}

TEST_CASE("clip_grad_norm: PyTorch semantics") {
  Var<double> a = Var<double>::parameter(Tensor<double>::zeros({2}));
  Var<double> b = Var<double>::parameter(Tensor<double>::zeros({1}));
  Var<double> none = Var<double>::parameter(Tensor<double>::zeros({3}));  // no grad: skipped
  auto set = [&] {
    a.grad_buffer()[0] = 3, a.grad_buffer()[1] = 4;
    b.grad_buffer()[0] = -12;
  };
  set();
  double total = optim::clip_grad_norm<double>({a, b, none}, 6.5);
  CHECK(std::abs(total - 13) <= otol::kClip);
  const double coef = 6.5 / (13 + 1e-6);
  CHECK(std::abs(a.grad()[0] - 3 * coef) <= otol::kClip);
  CHECK(std::abs(b.grad()[0] + 12 * coef) <= otol::kClip);
  CHECK_FALSE(none.has_grad());

  set();  // below the limit: untouched
  total = optim::clip_grad_norm<double>({a, b}, 100);
  CHECK(std::abs(total - 13) <= otol::kClip);
  CHECK(a.grad()[1] == 4);

  set();  // infinity norm: max |g| = 12
  total = optim::clip_grad_norm<double>({a, b}, 6, std::numeric_limits<double>::infinity());
  CHECK(std::abs(total - 12) <= otol::kClip);
  CHECK(std::abs(b.grad()[0] + 12 * 6 / (12 + 1e-6)) <= otol::kClip);

  set();  // 1-norm: 19
  CHECK(std::abs(optim::clip_grad_norm<double>({a, b}, 1000, 1.0) - 19) <= otol::kClip);

  CHECK(optim::clip_grad_norm<double>({none}, 1.0) == 0.0);
  CHECK(error_message([&] { optim::clip_grad_norm<double>({a}, -1.0); }).find("max_norm") != std::string::npos);
}

namespace {
struct Mlp : nn::Module<float> {
  nn::Linear<float> fc1, fc2;
  explicit Mlp(Rng& rng) : nn::Module<float>("Mlp"), fc1(rng, 1, 16), fc2(rng, 16, 1) {
    register_module("fc1", fc1);
    register_module("fc2", fc2);
  }
  Var<float> forward(const Var<float>& x) const { return fc2(marionette::tanh(fc1(x))); }
};
}  // namespace

TEST_CASE("training: Linear + tanh + Linear on a toy regression cuts the loss 10x with Adam") {
  Rng rng(0);
  Mlp net(rng);
  const index_t n = 64;
  Tensor<float> xs({n, 1}), ys({n, 1});
  for (index_t i = 0; i < n; ++i) {
    xs[i] = -2.0f + 4.0f * float(i) / float(n - 1);
    ys[i] = std::sin(1.5f * xs[i]);
  }
  Var<float> x(xs), y(ys);
  optim::Adam<float> adam(net.parameters(), {0.01});
  auto loss_fn = [&] { return mean(square(net.forward(x) - y)); };
  const float first = loss_fn().item();
  float last = first;
  for (int step = 0; step < 500; ++step) {
    adam.zero_grad();
    Var<float> loss = loss_fn();
    loss.backward();
    adam.step();
    last = loss.item();
  }
  INFO("loss " << first << " -> " << last);
  CHECK(last * otol::kLossReduction <= first);
}
