// Gaussian render (spec 2.4) and heatmap read-out (spec 2.3): gradients in double (probe and full
// Jacobian), fast float kernels vs reference float kernels on odd sizes, thread-count independence,
// known values, and shape errors.
#include <marionette/marionette.hpp>
#include <marionette/ops/gaussian.hpp>

#include <limits>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;
namespace ref = marionette::kernels::reference;
namespace fast = marionette::kernels::cpu;

namespace {

// Named tolerances of this file.
constexpr double kRenderPeakFloat = 1e-6;      // exp(0) * alpha evaluated in float
constexpr double kReadoutRoundTrip = 5e-3;     // eps bias plus grid sampling of a sigma = 0.7 cell Gaussian
constexpr double kReadoutMeanDouble = 1e-12;   // intensity vs a direct mean, in double
constexpr double kExpUlps = 4;                 // the fast kernels' exp vs exp in double, in float ulps

Var<double> positive_var(const Shape& s, std::uint64_t seed, double lo, double hi) {
  return rand_var(s, seed, true, lo, hi);
}

// Random float tensor in [lo, hi).
Tensor<float> rand_float(const Shape& s, std::uint64_t seed, double lo = -1, double hi = 1) {
  Rng rng(seed);
  return Tensor<float>::uniform(s, rng, lo, hi);
}

}  // namespace

TEST_CASE("gaussian_render: gradcheck in double (several K, g = 5 and 8, sigma 0.2)") {
  for (index_t K : {1, 3}) {
    for (int g : {5, 8}) {
      CAPTURE(K);
      CAPTURE(g);
      auto mu = rand_var({2, K, 3}, 100 + K * 10 + g, true, -0.9, 0.9);
      auto alpha = positive_var({2, K}, 200 + K * 10 + g, 0.2, 1.5);
      expect_gradcheck([g](const auto& in) { return gaussian_render(in[0], in[1], g, 0.2); }, {mu, alpha});
    }
  }
  // Gradient to one input only (the other a constant).
  auto mu = rand_var({1, 2, 3}, 301, true, -0.8, 0.8);
  auto alpha_const = rand_var({1, 2}, 302, false, 0.2, 1.0);
  expect_gradcheck([](const auto& in) { return gaussian_render(in[0], in[1], 5, 0.3); }, {mu, alpha_const});
}

TEST_CASE("gaussian_render: full Jacobian in double") {
  auto mu = rand_var({1, 2, 3}, 11, true, -0.7, 0.7);
  auto alpha = positive_var({1, 2}, 12, 0.3, 1.2);
  expect_full_jacobian([](const auto& in) { return gaussian_render(in[0], in[1], 5, 0.25); }, {mu, alpha});
}

TEST_CASE("heatmap_readout: gradcheck in double on positive maps") {
  for (index_t g : {5, 8}) {
    CAPTURE(g);
    auto m = positive_var({2, 3, g, g, g}, 400 + g, 0.05, 1.0);
    expect_gradcheck([](const auto& in) { return heatmap_readout(in[0]).mu; }, {m});
    expect_gradcheck([](const auto& in) { return heatmap_readout(in[0]).intensity; }, {m});
    // Both outputs feeding one loss: the two tape nodes add into the same dm.
    expect_gradcheck(
        [](const auto& in) {
          auto r = heatmap_readout(in[0]);
          return add(sum(r.mu), scale(sum(r.intensity), 3.0));
        },
        {m});
  }
}

TEST_CASE("heatmap_readout: full Jacobian in double") {
  auto m = positive_var({1, 2, 3, 3, 3}, 21, 0.05, 1.0);
  expect_full_jacobian([](const auto& in) { return heatmap_readout(in[0]).mu; }, {m});
  expect_full_jacobian([](const auto& in) { return heatmap_readout(in[0]).intensity; }, {m});
}

// The fast kernels have a generic path (any g, partial last vector) and unrolled paths for rows of 1, 2
// or 4 whole vectors; the odd sizes take the first, g = 16, 32, 64 the others (on AVX-512 and AVX2).
namespace {
struct DiffCase {
  index_t N, K, g;
};
std::vector<DiffCase> diff_cases() {
  std::vector<DiffCase> v;
  for (index_t N : {1, 3})
    for (index_t K : {1, 3, 24})
      for (index_t g : {5, 7, 17}) v.push_back({N, K, g});
  for (index_t g : {8, 16, 32, 64}) v.push_back({1, 3, g});
  v.push_back({2, 24, 16});
  return v;
}
}  // namespace

TEST_CASE("gaussian kernels: fast float vs reference float on odd g and K, and the unrolled sizes") {
  for (const DiffCase& dc : diff_cases()) {
    const index_t N = dc.N, K = dc.K, g = dc.g;
    CAPTURE(N);
    CAPTURE(K);
    CAPTURE(g);
    const ref::GaussianShape s{N * K, g};
    const std::uint64_t seed = std::uint64_t(N * 1000 + K * 100 + g);
    const float sigma = 0.15f;
    Tensor<float> mu = rand_float({N, K, 3}, seed, -1.1, 1.1), alpha = rand_float({N, K}, seed + 1, 0.1, 1.5);
    Tensor<float> out_r({N, K, g, g, g}), out_f({N, K, g, g, g});
    ref::gaussian_render_forward<float>(out_r.data(), mu.data(), alpha.data(), sigma, s);
    fast::gaussian_render_forward(out_f.data(), mu.data(), alpha.data(), sigma, s);
    CHECK(rel_max_diff(out_f, out_r) <= tol::kFastVsRefFloat);

    Tensor<float> dout = rand_float(out_r.shape(), seed + 2);
    Tensor<float> dmu_r = Tensor<float>::full(mu.shape(), 0.5f), dmu_f = dmu_r.clone();
    Tensor<float> dal_r = Tensor<float>::full(alpha.shape(), -0.5f), dal_f = dal_r.clone();
    ref::gaussian_render_backward<float>(dmu_r.data(), dal_r.data(), dout.data(), mu.data(), alpha.data(), sigma, s);
    fast::gaussian_render_backward(dmu_f.data(), dal_f.data(), dout.data(), mu.data(), alpha.data(), sigma, s);
    CHECK(rel_max_diff(dmu_f, dmu_r) <= tol::kFastVsRefFloat);
    CHECK(rel_max_diff(dal_f, dal_r) <= tol::kFastVsRefFloat);

    Tensor<float> m = rand_float(out_r.shape(), seed + 3, 0.0, 2.0);
    Tensor<float> rmu_r({N, K, 3}), rmu_f({N, K, 3}), ri_r({N, K}), ri_f({N, K}), S_r({N, K}), S_f({N, K});
    ref::heatmap_readout_forward<float>(rmu_r.data(), ri_r.data(), S_r.data(), m.data(), 1e-6f, s);
    fast::heatmap_readout_forward(rmu_f.data(), ri_f.data(), S_f.data(), m.data(), 1e-6f, s);
    CHECK(rel_max_diff(rmu_f, rmu_r) <= tol::kFastVsRefFloat);
    CHECK(rel_max_diff(ri_f, ri_r) <= tol::kFastVsRefFloat);
    CHECK(rel_max_diff(S_f, S_r) <= tol::kFastVsRefFloat);

    Tensor<float> gmu = rand_float({N, K, 3}, seed + 4), gi = rand_float({N, K}, seed + 5);
    Tensor<float> dm_r = Tensor<float>::full(m.shape(), 0.25f), dm_f = dm_r.clone();
    ref::heatmap_readout_backward<float>(dm_r.data(), gmu.data(), gi.data(), rmu_r.data(), S_r.data(), s);
    fast::heatmap_readout_backward(dm_f.data(), gmu.data(), gi.data(), rmu_r.data(), S_r.data(), s);
    CHECK(rel_max_diff(dm_f, dm_r) <= tol::kFastVsRefFloat);
    // One output's gradient only (the other pointer null), as the two tape nodes call it.
    Tensor<float> dm1_r = Tensor<float>::zeros(m.shape()), dm1_f = dm1_r.clone();
    ref::heatmap_readout_backward<float>(dm1_r.data(), nullptr, gi.data(), rmu_r.data(), S_r.data(), s);
    fast::heatmap_readout_backward(dm1_f.data(), nullptr, gi.data(), rmu_r.data(), S_r.data(), s);
    CHECK(rel_max_diff(dm1_f, dm1_r) <= tol::kFastVsRefFloat);
  }
}

TEST_CASE("gaussian kernels: the fast exp is within a few ulp of exp, 1 at 0, 0 far below") {
  using fast::detail_gauss::exp_nonpos;
  double worst = 0;
  for (double x = -87.25; x <= 0; x += 1.3e-3) {
    const float xf = float(x);
    const double e = std::exp(double(xf));
    worst = std::max(worst, std::abs(double(exp_nonpos(xf)) - e) / e);
  }
  CHECK(worst <= kExpUlps * std::numeric_limits<float>::epsilon() / 2);
  CHECK(exp_nonpos(0.f) == 1.f);
  CHECK(exp_nonpos(-0.f) == 1.f);
  for (float x : {-87.4f, -104.f, -1e30f, -std::numeric_limits<float>::infinity()}) CHECK(exp_nonpos(x) == 0.f);
}

TEST_CASE("gaussian kernels: results do not depend on the thread count") {
  const index_t N = 3, K = 24, g = 16;
  const ref::GaussianShape s{N * K, g};
  Tensor<float> mu = rand_float({N, K, 3}, 77, -0.9, 0.9), alpha = rand_float({N, K}, 78, 0.1, 1.0);
  Tensor<float> dout = rand_float({N, K, g, g, g}, 79);
  auto run = [&](int threads) {
    set_num_threads(threads);
    Tensor<float> out({N, K, g, g, g}), dmu = Tensor<float>::zeros(mu.shape()), dal = Tensor<float>::zeros(alpha.shape());
    fast::gaussian_render_forward(out.data(), mu.data(), alpha.data(), 0.09375f, s);
    fast::gaussian_render_backward(dmu.data(), dal.data(), dout.data(), mu.data(), alpha.data(), 0.09375f, s);
    Tensor<float> rmu({N, K, 3}), ri({N, K}), S({N, K});
    fast::heatmap_readout_forward(rmu.data(), ri.data(), S.data(), out.data(), 1e-6f, s);
    return std::vector<Tensor<float>>{out, dmu, dal, rmu, ri};
  };
  const int saved = num_threads();
  auto one = run(1), two = run(2);
  set_num_threads(saved);
  for (std::size_t i = 0; i < one.size(); ++i) CHECK(max_abs_diff(one[i], two[i]) == 0.0);
}

TEST_CASE_TEMPLATE("gaussian_render: a mu on a cell centre peaks at alpha there", T, float, double) {
  const int g = 9;  // cell coordinates -1, -0.75, ..., 1
  const index_t i = 2, j = 4, l = 7;
  Var<T> mu(Tensor<T>::from({1, 1, 3}, {T(-1 + 0.25 * i), T(-1 + 0.25 * j), T(-1 + 0.25 * l)}));
  Var<T> alpha(Tensor<T>::from({1, 1}, {T(0.7)}));
  Tensor<T> out = gaussian_render(mu, alpha, g, 0.2).value();
  CHECK(std::abs(double(out.at({0, 0, i, j, l})) - 0.7) <= kRenderPeakFloat);
  CHECK(*std::max_element(out.begin(), out.end()) == out.at({0, 0, i, j, l}));
  // Neighbours along each axis: the axis order is mu[0] -> D, mu[1] -> H, mu[2] -> W.
  const double side = 0.7 * std::exp(-0.25 * 0.25 / (2 * 0.2 * 0.2));
  CHECK(std::abs(double(out.at({0, 0, i + 1, j, l})) - side) <= kRenderPeakFloat);
  CHECK(std::abs(double(out.at({0, 0, i, j + 1, l})) - side) <= kRenderPeakFloat);
  CHECK(std::abs(double(out.at({0, 0, i, j, l + 1})) - side) <= kRenderPeakFloat);
}

TEST_CASE_TEMPLATE("heatmap_readout of a rendered Gaussian recovers mu", T, float, double) {
  const int g = 16;
  const index_t N = 2, K = 5;
  Rng rng(5);
  Var<T> mu(Tensor<T>::uniform({N, K, 3}, rng, -0.6, 0.6));
  Var<T> alpha(Tensor<T>::uniform({N, K}, rng, 0.3, 1.0));
  Var<T> m = gaussian_render(mu, alpha, g, 1.5 / 16);
  auto r = heatmap_readout(m);
  CHECK(max_abs_diff(r.mu.value(), mu.value()) <= kReadoutRoundTrip);
  // The raw intensity is the plain mean of the cells.
  for (index_t n = 0; n < N * K; ++n) {
    double s = 0;
    for (index_t c = 0; c < g * g * g; ++c) s += double(m.value()[n * g * g * g + c]);
    CHECK(std::abs(double(r.intensity.value()[n]) - s / (g * g * g)) <=
          (std::is_same_v<T, float> ? tol::kFastVsRefFloat : kReadoutMeanDouble) * std::max(1.0, s / (g * g * g)));
  }
}

TEST_CASE("normalized_intensity: hand-computed values on (2, 3) and (1, 2, 3), and a gradcheck in double") {
  // Each row over its own maximum (+ 1e-6), so that the brightest keypoint of each frame is just under 1.
  Var<double> raw(Tensor<double>::from({2, 3}, {0.2, 0.8, 0.4, 3.0, 1.5, 0.3}));
  const Tensor<double> a = normalized_intensity(raw).value();
  const double want[6] = {0.2 / (0.8 + 1e-6), 0.8 / (0.8 + 1e-6), 0.4 / (0.8 + 1e-6),
                          3.0 / (3.0 + 1e-6), 1.5 / (3.0 + 1e-6), 0.3 / (3.0 + 1e-6)};
  for (int i = 0; i < 6; ++i) CHECK(a[i] == doctest::Approx(want[i]).epsilon(1e-14));
  // Rank 3, (B, T, K) as the intensity floor calls it: the last axis is the keypoints'.
  Var<double> raw3(Tensor<double>::from({1, 2, 3}, {0.2, 0.8, 0.4, 3.0, 1.5, 0.3}));
  const Tensor<double> a3 = normalized_intensity(raw3).value();
  REQUIRE(a3.shape() == Shape{1, 2, 3});
  for (int i = 0; i < 6; ++i) CHECK(a3[i] == a[i]);
  // The max's gradient goes to the brightest entry of each row (no ties here).
  expect_gradcheck([](const auto& in) { return normalized_intensity(in[0]); }, {positive_var({2, 4, 5}, 77, 0.05, 1.0)});
}

TEST_CASE("gaussian ops: float op matches double op (dispatch to the fast kernels)") {
  const index_t N = 2, K = 7, g = 11;
  auto mu_d = rand_var({N, K, 3}, 31, true, -0.9, 0.9), al_d = positive_var({N, K}, 32, 0.2, 1.0);
  Var<float> mu_f(mu_d.value().cast<float>(), true), al_f(al_d.value().cast<float>(), true);
  Var<double> out_d = gaussian_render(mu_d, al_d, int(g), 0.12);
  Var<float> out_f = gaussian_render(mu_f, al_f, int(g), 0.12);
  CHECK(rel_max_diff(out_f.value().cast<double>(), out_d.value()) <= tol::kFastVsRefFloat);
  auto r_d = heatmap_readout(out_d);
  auto r_f = heatmap_readout(out_f);
  CHECK(rel_max_diff(r_f.mu.value().cast<double>(), r_d.mu.value()) <= tol::kFastVsRefFloat);
  add(sum(r_d.mu), sum(r_d.intensity)).backward();
  add(sum(r_f.mu), sum(r_f.intensity)).backward();
  CHECK(rel_max_diff(mu_f.grad().cast<double>(), mu_d.grad()) <= tol::kFastVsRefFloat);
  CHECK(rel_max_diff(al_f.grad().cast<double>(), al_d.grad()) <= tol::kFastVsRefFloat);
}

TEST_CASE("gaussian ops: shape errors name the op and the shapes") {
  Var<float> mu(Tensor<float>::zeros({2, 4, 3})), alpha(Tensor<float>::ones({2, 5}));
  std::string e = error_message([&] { gaussian_render(mu, alpha, 8, 0.1f); });
  CHECK(e.find("gaussian_render") != std::string::npos);
  CHECK(e.find("(2, 4, 3)") != std::string::npos);
  CHECK(e.find("(2, 5)") != std::string::npos);
  Var<float> mu2(Tensor<float>::zeros({2, 4, 2})), alpha2(Tensor<float>::ones({2, 4}));
  e = error_message([&] { gaussian_render(mu2, alpha2, 8, 0.1f); });
  CHECK(e.find("(2, 4, 2)") != std::string::npos);
  CHECK(error_message([&] { gaussian_render(mu, Var<float>(Tensor<float>::ones({2, 4})), 8, -1.f); })
            .find("sigma") != std::string::npos);
  CHECK(error_message([&] { gaussian_render(mu, Var<float>(Tensor<float>::ones({2, 4})), 0, 0.1f); })
            .find("g must be") != std::string::npos);
  Var<float> m(Tensor<float>::ones({2, 4, 8, 8, 7}));
  e = error_message([&] { heatmap_readout(m); });
  CHECK(e.find("heatmap_readout") != std::string::npos);
  CHECK(e.find("(2, 4, 8, 8, 7)") != std::string::npos);
}
