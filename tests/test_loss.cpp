// Losses and distributions: BCE (hand values incl. the -100 clamp at p = 0 and 1, PyTorch's gradient),
// MSE, softmax, the diagonal-Gaussian KL against its closed form, the reparameterized sample; gradients
// in double, float against double, errors.
#include <marionette/marionette.hpp>
#include <marionette/ops/distributions.hpp>
#include <marionette/ops/loss.hpp>
#include <marionette/ops/softmax.hpp>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
// Hand values are written with 16 significant digits; double evaluation agrees to rounding.
constexpr double kHandValue = 1e-12;
// A float op against the same op in double, relative (elementwise logs/exps, sums in double).
constexpr double kFloatVsDouble = 1e-5;
}  // namespace

TEST_CASE("bce: hand-computed values, the -100 clamp at p = 0 and p = 1, PyTorch's gradients") {
  // p, t and loss_i = -(t log p + (1 - t) log(1 - p)) with each log clamped at -100:
  //   (0.5, 1)  -log 0.5                       = 0.6931471805599453
  //   (0.9, 0)  -log 0.1                       = 2.302585092994046
  //   (0.2, 0.3) -(0.3 log 0.2 + 0.7 log 0.8)  = 0.6390318596501768
  //   (0, 0), (1, 1)   0 · (-100) terms         = 0    (unclamped: 0 · -inf = NaN)
  //   (0, 1), (1, 0)   -(-100)                  = 100
  const std::vector<double> p{0.5, 0.9, 0.2, 0, 1, 0, 1}, t{1, 0, 0.3, 0, 1, 1, 0};
  const double n = 7;
  const double expected = (0.6931471805599453 + 2.302585092994046 + 0.6390318596501768 + 0 + 0 + 100 + 100) / n;
  Var<double> pred(Tensor<double>::from({7}, p), true), target(Tensor<double>::from({7}, t), true);
  Var<double> loss = bce(pred, target);
  CHECK(loss.shape() == Shape{});
  CHECK(std::abs(loss.item() - expected) <= kHandValue);
  loss.backward();
  // dL/dp = (p - t) / max((1 - p) p, 1e-12) / N: -0.5/0.25, 0.9/0.09, -0.1/0.16, 0, 0, -1e12, 1e12.
  const std::vector<double> dp{-2, 10, -0.625, 0, 0, -1e12, 1e12};
  // dL/dt = (max(log(1 - p), -100) - max(log p, -100)) / N: 0, log(1/9), log 4, 100, -100, 100, -100.
  const std::vector<double> dt{0, -2.1972245773362196, 1.3862943611198906, 100, -100, 100, -100};
  for (std::size_t i = 0; i < p.size(); ++i) {
    CAPTURE(i);
    CHECK(std::abs(pred.grad()[index_t(i)] - dp[i] / n) <= kHandValue * std::max(1.0, std::abs(dp[i])));
    CHECK(std::abs(target.grad()[index_t(i)] - dt[i] / n) <= kHandValue * std::max(1.0, std::abs(dt[i])));
  }
  // The same in float: finite at the edges, same values.
  Var<float> pf(Tensor<double>::from({7}, p).cast<float>(), true);
  Var<float> lf = bce(pf, Var<float>(Tensor<double>::from({7}, t).cast<float>()));
  CHECK(std::abs(double(lf.item()) - expected) <= kFloatVsDouble * expected);
  lf.backward();
  CHECK(std::abs(double(pf.grad()[5]) + 1e12 / n) <= kFloatVsDouble * 1e12 / n);
}

TEST_CASE("gradcheck: bce in the interior, both inputs, several shapes") {
  Rng rng(1);
  for (const Shape& s : {Shape{5}, Shape{3, 4}, Shape{2, 3, 4}}) {
    Var<double> p(Tensor<double>::uniform(s, rng, 0.05, 0.95), true), t(Tensor<double>::uniform(s, rng, 0, 1), true);
    expect_gradcheck([](const auto& in) { return bce(in[0], in[1]); }, {p, t});
  }
}

TEST_CASE("bce on a large float tensor (threaded, per-chunk partial sums) matches double") {
  Rng rng(2);
  const Shape s{4, 32, 32, 32};
  Tensor<double> p = Tensor<double>::uniform(s, rng, 0.001, 0.999), t(s);
  for (auto& v : t) v = rng.uniform() < 0.3 ? 1 : 0;
  Var<double> pd(p, true);
  Var<float> pf(p.cast<float>(), true);
  Var<double> ld = bce(pd, Var<double>(t));
  Var<float> lf = bce(pf, Var<float>(t.cast<float>()));
  CHECK(std::abs(double(lf.item()) - ld.item()) <= kFloatVsDouble * ld.item());
  ld.backward();
  lf.backward();
  CHECK(rel_max_diff(pf.grad().cast<double>(), pd.grad()) <= kFloatVsDouble);
}

TEST_CASE("bce errors: shapes, pred outside [0, 1] or NaN") {
  Var<double> a(Tensor<double>::full({2, 3}, 0.5)), b(Tensor<double>::full({3, 2}, 0.5));
  std::string m = error_message([&] { bce(a, b); });
  CHECK(m.find("bce") != std::string::npos);
  CHECK(m.find("(2, 3)") != std::string::npos);
  CHECK(m.find("(3, 2)") != std::string::npos);
  Tensor<double> bad = Tensor<double>::full({2, 3}, 0.5);
  bad[4] = 1.5;
  m = error_message([&] { bce(Var<double>(bad), a); });
  CHECK(m.find("bce: all elements of pred should be between 0 and 1, element 4") != std::string::npos);
  bad[4] = std::nan("");
  CHECK(error_message([&] { bce(Var<double>(bad), a); }).find("between 0 and 1") != std::string::npos);
}

TEST_CASE("mse: value by hand, gradients, errors") {
  Var<double> a(Tensor<double>::from({2, 2}, {1, 2, 3, 4})), b(Tensor<double>::from({2, 2}, {0, 2, 5, 1}));
  CHECK(std::abs(mse(a, b).item() - (1.0 + 0 + 4 + 9) / 4) <= kHandValue);
  expect_gradcheck([](const auto& in) { return mse(in[0], in[1]); }, {rand_var({3, 4}, 3), rand_var({3, 4}, 4)});
  expect_gradcheck([](const auto& in) { return mse(in[0], in[1]); }, {rand_var({7}, 5), rand_var({7}, 6, false)});
  std::string m = error_message([&] { mse(a, Var<double>(Tensor<double>::ones({4}))); });
  CHECK(m.find("mse") != std::string::npos);
  CHECK(m.find("(2, 2)") != std::string::npos);
  CHECK(m.find("(4)") != std::string::npos);
}

TEST_CASE("softmax: hand values, rows sum to 1, stable for large inputs, every axis") {
  Var<double> x(Tensor<double>::from({3}, {1, 2, 3}));
  Tensor<double> y = softmax(x, 0).value();
  CHECK(std::abs(y[0] - 0.09003057317038046) <= kHandValue);
  CHECK(std::abs(y[1] - 0.24472847105479767) <= kHandValue);
  CHECK(std::abs(y[2] - 0.6652409557748219) <= kHandValue);
  // Shifting by 1000 changes nothing (exp(1003) would overflow without the max subtraction).
  Tensor<double> big = softmax(Var<double>(Tensor<double>::from({3}, {1001, 1002, 1003})), -1).value();
  CHECK(max_abs_diff(big, y) <= kHandValue);
  Var<float> xf(Tensor<float>::from({2}, {1000.f, -1000.f}));
  Tensor<float> yf = softmax(xf, 0).value();
  CHECK(yf[0] == 1.f);
  CHECK(yf[1] == 0.f);

  auto v = rand_var({3, 4, 5}, 7, true, -3, 3);
  for (int axis : {0, 1, 2, -1, -2}) {
    CAPTURE(axis);
    Tensor<double> s = softmax(v, axis).value();
    const int ax = axis < 0 ? axis + 3 : axis;
    double worst = 0;
    const Shape& sh = s.shape();
    for (index_t i = 0; i < s.numel(); ++i) {  // sum over the axis for every element with index 0 on it
      std::vector<index_t> idx{i / 20, (i / 5) % 4, i % 5};
      if (idx[std::size_t(ax)] != 0) continue;
      double tot = 0;
      for (index_t k = 0; k < sh[ax]; ++k) {
        idx[std::size_t(ax)] = k;
        tot += s[(idx[0] * 4 + idx[1]) * 5 + idx[2]];
      }
      worst = std::max(worst, std::abs(tot - 1));
    }
    CHECK(worst <= kHandValue);
    expect_gradcheck([axis](const auto& in) { return softmax(in[0], axis); }, {v});
  }
  expect_gradcheck([](const auto& in) { return softmax(in[0], 0); }, {rand_var({1}, 8)});
  CHECK(error_message([&] { softmax(v, 3); }).find("softmax: axis 3 out of range for shape (3, 4, 5)") !=
        std::string::npos);
}

TEST_CASE("softmax in float (threaded over rows) matches double") {
  Rng rng(9);
  Tensor<double> x = Tensor<double>::uniform({64, 24, 23}, rng, -5, 5);
  for (int axis : {1, 2}) {
    Var<double> xd(x, true);
    Var<float> xf(x.cast<float>(), true);
    Var<double> yd = softmax(xd, axis);
    Var<float> yf = softmax(xf, axis);
    CHECK(rel_max_diff(yf.value().cast<double>(), yd.value()) <= kFloatVsDouble);
    Tensor<double> probe = Tensor<double>::uniform(x.shape(), rng);
    yd.backward(probe);
    yf.backward(probe.cast<float>());
    CHECK(rel_max_diff(xf.grad().cast<double>(), xd.grad()) <= kFloatVsDouble);
  }
}

TEST_CASE("kl_diag_gaussian matches the closed form log(sp/sq) + (sq² + (mq - mp)²) / (2 sp²) - 1/2") {
  // (mu_q, std_q, mu_p, std_p) and KL computed by hand:
  //   (0.3, 0.5, -0.2, 1.5): log 3 + (0.25 + 0.25) / 4.5 - 0.5 = 0.7097233997792209
  //   (1, 2, 0, 1):          log 0.5 + (4 + 1) / 2 - 0.5      = 1.3068528194400546
  //   (0.7, 0.4, 0.7, 0.4):  identical distributions          = 0
  Var<double> mq(Tensor<double>::from({3}, {0.3, 1, 0.7})), sq(Tensor<double>::from({3}, {0.5, 2, 0.4}));
  Var<double> mp(Tensor<double>::from({3}, {-0.2, 0, 0.7})), sp(Tensor<double>::from({3}, {1.5, 1, 0.4}));
  Tensor<double> kl = kl_diag_gaussian(mq, sq, mp, sp).value();
  CHECK(kl.shape() == Shape{3});
  CHECK(std::abs(kl[0] - 0.7097233997792209) <= kHandValue);
  CHECK(std::abs(kl[1] - 1.3068528194400546) <= kHandValue);
  CHECK(std::abs(kl[2]) <= kHandValue);

  Rng rng(10);
  auto pos = [&](const Shape& s) { return Var<double>(Tensor<double>::uniform(s, rng, 0.3, 2.0), true); };
  for (const Shape& s : {Shape{4}, Shape{2, 3}}) {
    expect_gradcheck([](const auto& in) { return kl_diag_gaussian(in[0], in[1], in[2], in[3]); },
                     {rand_var(s, 11), pos(s), rand_var(s, 12), pos(s)});
  }
  std::string m = error_message([&] { kl_diag_gaussian(mq, sq, mp, Var<double>(Tensor<double>::ones({2}))); });
  CHECK(m.find("kl_diag_gaussian") != std::string::npos);
  CHECK(m.find("(2)") != std::string::npos);
}

TEST_CASE("reparameterize: mu + std * eps with eps drawn in memory order; gradients dmu = 1, dstd = eps") {
  auto mu = rand_var({2, 3}, 13), sd = rand_var({2, 3}, 14, true, 0.2, 1.5);
  Rng rng(15), same(15);
  Var<double> z = reparameterize(mu, sd, rng);
  for (index_t i = 0; i < 6; ++i) {
    const double eps = same.normal();
    CHECK(std::abs(z.value()[i] - (mu.value()[i] + sd.value()[i] * eps)) <= kHandValue);
  }
  // The Rng advanced by exactly one draw per element: the next draws agree.
  CHECK(rng.normal() == same.normal());
  // A fresh generator per evaluation, so every evaluation of the gradient check sees the same eps.
  expect_gradcheck([](const auto& in) {
    Rng r(16);
    return reparameterize(in[0], in[1], r);
  }, {mu, sd});
  Rng r(17);
  std::string m = error_message([&] { reparameterize(mu, Var<double>(Tensor<double>::ones({3, 2})), r); });
  CHECK(m.find("reparameterize") != std::string::npos);
  CHECK(m.find("(3, 2)") != std::string::npos);
}
