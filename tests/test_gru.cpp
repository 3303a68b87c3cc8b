// GRU cell: PyTorch's gate layout on a hand-computed case, gradients in double (random probe and the full
// Jacobian), the fast float kernels against the reference, and error messages.
#include <marionette/marionette.hpp>
#include <marionette/ops/gru.hpp>

#include <marionette/kernels/simd/vec.hpp>

#include <limits>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
namespace tol_gru {
constexpr double kHandValue = 1e-12;
constexpr double kFastVsRefFloat = tol::kFastVsRefFloat;
constexpr double kJacobianAtol = 1e-7;  // central differences in double, eps 1e-6
}  // namespace tol_gru

struct GruInputs {
  Var<double> x, h, w_ih, w_hh, b_ih, b_hh;
  std::vector<Var<double>> all(bool biases) const {
    if (biases) return {x, h, w_ih, w_hh, b_ih, b_hh};
    return {x, h, w_ih, w_hh};
  }
};
GruInputs make_inputs(index_t B, index_t I, index_t H, std::uint64_t seed) {
  return {rand_var({B, I}, seed), rand_var({B, H}, seed + 1), rand_var({3 * H, I}, seed + 2),
          rand_var({3 * H, H}, seed + 3), rand_var({3 * H}, seed + 4), rand_var({3 * H}, seed + 5)};
}
Var<double> gru_of(const std::vector<Var<double>>& in) {
  if (in.size() == 6) return gru_cell(in[0], in[1], in[2], in[3], in[4], in[5]);
  return gru_cell(in[0], in[1], in[2], in[3], Var<double>(), Var<double>());
}

void compare_fast_and_reference(index_t B, index_t I, index_t H, bool biases, std::uint64_t seed) {
  CAPTURE(B);
  CAPTURE(I);
  CAPTURE(H);
  CAPTURE(biases);
  Rng rng(seed);
  const kernels::ref::GruShape s{B, I, H};
  const float scale = 1.f / std::sqrt(float(H));  // PyTorch's init range keeps the gates off saturation
  Tensor<float> x = Tensor<float>::uniform({B, I}, rng), h = Tensor<float>::uniform({B, H}, rng);
  Tensor<float> wi = Tensor<float>::uniform({3 * H, I}, rng, -scale, scale);
  Tensor<float> wh = Tensor<float>::uniform({3 * H, H}, rng, -scale, scale);
  Tensor<float> bi = Tensor<float>::uniform({3 * H}, rng, -scale, scale), bh = Tensor<float>::uniform({3 * H}, rng, -scale, scale);
  Tensor<float> g = Tensor<float>::normal({B, H}, rng);
  const float* bip = biases ? bi.data() : nullptr;
  const float* bhp = biases ? bh.data() : nullptr;
  Tensor<float> y_ref({B, H}), y_fast({B, H}), sv_ref({4, B, H}), sv_fast({4, B, H});
  kernels::ref::gru_cell_forward(y_ref.data(), sv_ref.data(), x.data(), h.data(), wi.data(), wh.data(), bip, bhp, s);
  kernels::cpu::gru_cell_forward(y_fast.data(), sv_fast.data(), x.data(), h.data(), wi.data(), wh.data(), bip, bhp, s);
  CHECK(rel_max_diff(y_fast, y_ref) < tol_gru::kFastVsRefFloat);
  CHECK(rel_max_diff(sv_fast, sv_ref) < tol_gru::kFastVsRefFloat);

  // Backward into prefilled buffers (the contract is +=).
  const float prefill = 0.5f;
  auto filled = [&](const Shape& sh) { return Tensor<float>::full(sh, prefill); };
  std::vector<Tensor<float>> ref = {filled({B, I}), filled({B, H}), filled({3 * H, I}), filled({3 * H, H}),
                                    filled({3 * H}), filled({3 * H})};
  std::vector<Tensor<float>> fast;
  for (auto& t : ref) fast.push_back(t.clone());
  kernels::ref::gru_cell_backward(ref[0].data(), ref[1].data(), ref[2].data(), ref[3].data(), ref[4].data(),
                                  ref[5].data(), g.data(), sv_ref.data(), x.data(), h.data(), wi.data(), wh.data(), s);
  kernels::cpu::gru_cell_backward(fast[0].data(), fast[1].data(), fast[2].data(), fast[3].data(), fast[4].data(),
                                  fast[5].data(), g.data(), sv_fast.data(), x.data(), h.data(), wi.data(), wh.data(), s);
  for (std::size_t i = 0; i < ref.size(); ++i) {
    CAPTURE(i);
    CHECK(rel_max_diff(fast[i], ref[i]) < tol_gru::kFastVsRefFloat);
  }
  // Null gradient pointers are skipped; the others are unchanged by that.
  Tensor<float> dh_only = filled({B, H});
  kernels::cpu::gru_cell_backward(nullptr, dh_only.data(), nullptr, nullptr, nullptr, nullptr, g.data(),
                                  sv_fast.data(), x.data(), h.data(), wi.data(), wh.data(), s);
  CHECK(rel_max_diff(dh_only, ref[1]) < tol_gru::kFastVsRefFloat);
}
}  // namespace

TEST_CASE("gru_cell: PyTorch's gate layout [r; z; n] and b_hn inside the reset product") {
  // Zero weights isolate the biases: r = sigmoid(b_ir + b_hr), z = sigmoid(b_iz + b_hz),
  // n = tanh(b_in + r * b_hn), h' = (1 - z) n + z h.
  const index_t H = 1;
  Var<double> x(Tensor<double>::from({1, 2}, {0.3, -0.7})), h(Tensor<double>::from({1, 1}, {0.8}));
  Var<double> wi(Tensor<double>::zeros({3 * H, 2})), wh(Tensor<double>::zeros({3 * H, H}));
  Var<double> bi(Tensor<double>::from({3}, {0.1, -0.4, 0.7})), bh(Tensor<double>::from({3}, {0.2, 0.3, -1.1}));
  const double r = 1 / (1 + std::exp(-(0.1 + 0.2))), z = 1 / (1 + std::exp(-(-0.4 + 0.3)));
  const double n = std::tanh(0.7 + r * -1.1), expect = (1 - z) * n + z * 0.8;
  CHECK(std::abs(gru_cell(x, h, wi, wh, bi, bh).item() - expect) < tol_gru::kHandValue);
  Var<float> xf(x.value().cast<float>()), hf(h.value().cast<float>()), wif(wi.value().cast<float>()),
      whf(wh.value().cast<float>()), bif(bi.value().cast<float>()), bhf(bh.value().cast<float>());
  CHECK(std::abs(gru_cell(xf, hf, wif, whf, bif, bhf).item() - expect) < tol_gru::kFastVsRefFloat);
  // Without biases and weights every gate is 0.5 and n = 0: h' = h / 2.
  CHECK(std::abs(gru_cell(x, h, wi, wh, Var<double>(), Var<double>()).item() - 0.4) < tol_gru::kHandValue);
}

TEST_CASE("gru_cell: gradcheck in double, with and without biases, B = 1 and 3") {
  std::uint64_t seed = 300;
  for (index_t B : {1, 3})
    for (bool biases : {true, false}) {
      CAPTURE(B);
      CAPTURE(biases);
      GruInputs in = make_inputs(B, 5, 4, seed += 10);
      expect_gradcheck([](const auto& v) { return gru_of(v); }, in.all(biases));
    }
  // Only some inputs requiring grad (e.g. a frozen input projection, a constant initial state).
  GruInputs in = make_inputs(2, 3, 3, 400);
  in.x.set_requires_grad(false);
  in.w_ih.set_requires_grad(false);
  in.b_hh.set_requires_grad(false);
  expect_gradcheck([](const auto& v) { return gru_of(v); }, in.all(true));
}

TEST_CASE("gru_cell: full Jacobian against central differences (B = 2, I = 3, H = 2)") {
  GruInputs in = make_inputs(2, 3, 2, 500);
  std::vector<Var<double>> vars = in.all(true);
  const Tensor<double> y0 = gru_of(vars).value();
  const double eps = 1e-6;
  double worst = 0;
  for (index_t o = 0; o < y0.numel(); ++o) {
    for (auto& v : vars) v.zero_grad(true);
    Tensor<double> seed_grad = Tensor<double>::zeros(y0.shape());
    seed_grad[o] = 1;
    gru_of(vars).backward(seed_grad);
    for (auto& v : vars) {
      Tensor<double>& t = v.value();
      for (index_t i = 0; i < t.numel(); ++i) {
        const double orig = t[i];
        double f[2];
        for (int side = 0; side < 2; ++side) {
          t[i] = orig + (side ? -eps : eps);
          NoGrad ng;
          f[side] = gru_of(vars).value()[o];
        }
        t[i] = orig;
        worst = std::max(worst, std::abs((f[0] - f[1]) / (2 * eps) - v.grad()[i]));
      }
    }
  }
  CHECK(worst < tol_gru::kJacobianAtol);
}

TEST_CASE("simd exp, sigmoid and tanh (the GRU gates) against std, tails and NaN included") {
  // Every kLanes-wide group of a sweep over [-100, 100], in steps that hit no special points.
  std::vector<float> xs;
  for (double v = -100; v <= 100; v += 0.0137) xs.push_back(float(v));
  for (float v : {0.f, -0.f, 1e-8f, -1e-8f, 1e-3f, 88.f, -87.33f, 88.5f, -87.5f, 1e30f, -1e30f}) xs.push_back(v);
  while (xs.size() % simd::kLanes) xs.push_back(0.5f);
  std::vector<float> e(xs.size()), sg(xs.size()), th(xs.size());
  for (std::size_t i = 0; i < xs.size(); i += simd::kLanes) {
    const simd::VecF v = simd::loadu(xs.data() + i);
    simd::storeu(e.data() + i, simd::exp(v));
    simd::storeu(sg.data() + i, simd::sigmoid(v));
    simd::storeu(th.data() + i, simd::tanh(v));
  }
  double worst_exp = 0, worst_sig = 0, worst_tanh = 0;
  for (std::size_t i = 0; i < xs.size(); ++i) {
    const double x = xs[i], xc = std::min(88.0, std::max(-87.33654, x));  // the documented clamp
    worst_exp = std::max(worst_exp, std::abs(e[i] - std::exp(xc)) / std::exp(xc));
    worst_sig = std::max(worst_sig, std::abs(sg[i] - 1 / (1 + std::exp(-x))));
    worst_tanh = std::max(worst_tanh, std::abs(th[i] - std::tanh(x)));
    CHECK(std::isfinite(e[i]));
  }
  CAPTURE(simd::kIsa);
  CHECK(worst_exp < 5e-7);   // a few ulp
  CHECK(worst_sig < 3e-7);
  CHECK(worst_tanh < 5e-7);
  float nan[simd::kLanes];
  for (float& v : nan) v = std::numeric_limits<float>::quiet_NaN();
  float out[simd::kLanes];
  simd::storeu(out, simd::exp(simd::loadu(nan)));
  CHECK(std::isnan(out[0]));
  simd::storeu(out, simd::tanh(simd::loadu(nan)));
  CHECK(std::isnan(out[0]));
}

TEST_CASE("gru_cell: fast float kernels match the reference") {
  std::uint64_t seed = 1;
  for (index_t B : {1, 3})
    for (index_t I : {1, 7, 20})
      for (index_t H : {1, 5, 33}) compare_fast_and_reference(B, I, H, (I + H) % 2 == 0, seed++);
  compare_fast_and_reference(1, 224, 512, true, seed++);  // the model's shape: several chunks when threaded
  compare_fast_and_reference(17, 224, 512, false, seed++);
  compare_fast_and_reference(160, 224, 512, true, seed++);  // interpolation-sized batches: large packed panels
}

TEST_CASE("gru_cell: the float op agrees with double and accumulates") {
  Rng rng(8);
  const index_t B = 2, I = 9, H = 70;
  auto mk = [&](const Shape& s) { return Var<float>(Tensor<float>::uniform(s, rng, -0.3, 0.3), true); };
  std::vector<Var<float>> v = {mk({B, I}), mk({B, H}), mk({3 * H, I}), mk({3 * H, H}), mk({3 * H}), mk({3 * H})};
  std::vector<Var<double>> d;
  for (auto& t : v) d.emplace_back(t.value().cast<double>(), true);
  Tensor<float> g = Tensor<float>::normal({B, H}, rng);
  gru_cell(v[0], v[1], v[2], v[3], v[4], v[5]).backward(g);
  gru_cell(v[0], v[1], v[2], v[3], v[4], v[5]).backward(g);
  gru_cell(d[0], d[1], d[2], d[3], d[4], d[5]).backward(g.cast<double>());
  for (std::size_t i = 0; i < v.size(); ++i) {
    CAPTURE(i);
    Tensor<double> twice = d[i].grad().clone();
    for (auto& e : twice) e *= 2;
    CHECK(rel_max_diff(v[i].grad().cast<double>(), twice) < tol_gru::kFastVsRefFloat);
  }
}

TEST_CASE("gru_cell: bad shapes name the op and the shapes") {
  Var<double> x(Tensor<double>::zeros({2, 5})), h(Tensor<double>::zeros({2, 4}));
  Var<double> wi(Tensor<double>::zeros({12, 5})), wh(Tensor<double>::zeros({12, 4})), b(Tensor<double>::zeros({12}));
  Var<double> bad_wi(Tensor<double>::zeros({12, 6})), bad_wh(Tensor<double>::zeros({4, 4}));
  Var<double> bad_b(Tensor<double>::zeros({11})), h3(Tensor<double>::zeros({3, 4}));
  CHECK(error_message([&] { gru_cell(x, h, wi, wh, b, b); }).empty());
  std::string m = error_message([&] { gru_cell(x, h, bad_wi, wh, b, b); });
  CHECK(m.find("gru_cell") != std::string::npos);
  CHECK(m.find("w_ih") != std::string::npos);
  CHECK(m.find("(12, 6)") != std::string::npos);
  CHECK(m.find("(2, 5)") != std::string::npos);
  m = error_message([&] { gru_cell(x, h, wi, bad_wh, b, b); });
  CHECK(m.find("w_hh") != std::string::npos);
  CHECK(m.find("(4, 4)") != std::string::npos);
  m = error_message([&] { gru_cell(x, h, wi, wh, bad_b, b); });
  CHECK(m.find("b_ih") != std::string::npos);
  CHECK(m.find("(11)") != std::string::npos);
  m = error_message([&] { gru_cell(x, h, wi, wh, b, bad_b); });
  CHECK(m.find("b_hh") != std::string::npos);
  m = error_message([&] { gru_cell(x, h3, wi, wh, b, b); });
  CHECK(m.find("gru_cell") != std::string::npos);
  CHECK(m.find("(3, 4)") != std::string::npos);
  m = error_message([&] { gru_cell(x, Var<double>(), wi, wh, b, b); });
  CHECK(m.find("undefined") != std::string::npos);
}
