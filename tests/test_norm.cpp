// Group norm: gradients in double, the fast float kernel against the reference, PyTorch's semantics on a
// hand-computed case, thread-count independence, and error messages.
#include <marionette/marionette.hpp>
#include <marionette/ops/norm.hpp>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
namespace tol_gn {
constexpr double kHandValue = 1e-12;        // the 1-group, 4-value case computed by hand in double
constexpr double kLargeMeanFloat = 2e-3;    // float kernel vs double reference on mean 1e3, std 1
constexpr double kFastVsRefFloat = tol::kFastVsRefFloat;
}  // namespace tol_gn

// Runs the fast and the reference float kernels on the same inputs and compares y, dx, dgamma, dbeta.
void compare_fast_and_reference(index_t N, index_t C, index_t S, index_t G, bool affine, std::uint64_t seed) {
  CAPTURE(N);
  CAPTURE(C);
  CAPTURE(S);
  CAPTURE(G);
  CAPTURE(affine);
  Rng rng(seed);
  kernels::ref::GroupNormShape s{N, C, S, G};
  Tensor<float> x = Tensor<float>::normal({N, C, S}, rng, 0.5, 2.0), dy = Tensor<float>::normal({N, C, S}, rng);
  Tensor<float> gamma = Tensor<float>::uniform({C}, rng, 0.5, 1.5), beta = Tensor<float>::uniform({C}, rng);
  const float* gp = affine ? gamma.data() : nullptr;
  const float* bp = affine ? beta.data() : nullptr;
  Tensor<float> y_ref({N, C, S}), y_fast({N, C, S}), st_ref({2, N, G}), st_fast({2, N, G});
  kernels::ref::group_norm_forward(y_ref.data(), st_ref.data(), st_ref.data() + N * G, x.data(), gp, bp, s, 1e-5f);
  kernels::cpu::group_norm_forward(y_fast.data(), st_fast.data(), st_fast.data() + N * G, x.data(), gp, bp, s, 1e-5f);
  CHECK(rel_max_diff(y_fast, y_ref) < tol_gn::kFastVsRefFloat);
  CHECK(rel_max_diff(st_fast, st_ref) < tol_gn::kFastVsRefFloat);

  // Backward: the reference accumulates into a prefilled buffer; the fast kernel does too, and in its
  // overwrite mode writes the same values minus the prefill.
  const float prefill = 0.5f;
  Tensor<float> dx_ref = Tensor<float>::full({N, C, S}, prefill), dx_acc = dx_ref.clone();
  Tensor<float> dx_new = Tensor<float>::full({N, C, S}, std::nanf(""));
  Tensor<float> dg_ref = Tensor<float>::full({C}, prefill), dg_fast = dg_ref.clone();
  Tensor<float> db_ref = Tensor<float>::full({C}, prefill), db_fast = db_ref.clone();
  kernels::ref::group_norm_backward(dx_ref.data(), dg_ref.data(), db_ref.data(), dy.data(), x.data(), st_ref.data(),
                                    st_ref.data() + N * G, gp, s);
  kernels::cpu::group_norm_backward(dx_acc.data(), dg_fast.data(), db_fast.data(), dy.data(), x.data(),
                                    st_fast.data(), st_fast.data() + N * G, gp, s);
  kernels::cpu::group_norm_backward(dx_new.data(), nullptr, nullptr, dy.data(), x.data(), st_fast.data(),
                                    st_fast.data() + N * G, gp, s, /*overwrite_dx=*/true);
  CHECK(rel_max_diff(dx_acc, dx_ref) < tol_gn::kFastVsRefFloat);
  for (auto& v : dx_new) v += prefill;
  CHECK(rel_max_diff(dx_new, dx_ref) < tol_gn::kFastVsRefFloat);
  CHECK(rel_max_diff(dg_fast, dg_ref) < tol_gn::kFastVsRefFloat);
  CHECK(rel_max_diff(db_fast, db_ref) < tol_gn::kFastVsRefFloat);
}
}  // namespace

TEST_CASE("group_norm: PyTorch semantics on a hand-computed case") {
  // One sample, one group, 2 channels x 2 values: mean 2.5, biased var 1.25.
  Var<double> x(Tensor<double>::from({1, 2, 2}, {1, 2, 3, 4}));
  Var<double> g(Tensor<double>::from({2}, {2, 1})), b(Tensor<double>::from({2}, {0, 10}));
  Tensor<double> y = group_norm(x, 1, g, b, 0.0).value();
  const double rs = 1 / std::sqrt(1.25);
  const double expect[4] = {-1.5 * rs * 2, -0.5 * rs * 2, 0.5 * rs + 10, 1.5 * rs + 10};
  for (int i = 0; i < 4; ++i) CHECK(std::abs(y[i] - expect[i]) < tol_gn::kHandValue);
  // eps sits inside the square root.
  Tensor<double> y2 = group_norm(x, 1, 0.75).value();
  CHECK(std::abs(y2[0] - (-1.5 / std::sqrt(2.0))) < tol_gn::kHandValue);
}

TEST_CASE("group_norm: gradcheck in double") {
  struct Case { Shape shape; int groups; };
  const Case cases[] = {{{2, 6, 3, 5}, 1}, {{2, 6, 3, 5}, 2}, {{2, 6, 3, 5}, 6}, {{1, 4, 3, 1, 2}, 2},
                        {{3, 3, 1}, 3},    {{2, 4}, 2}};
  std::uint64_t seed = 100;
  for (const Case& c : cases) {
    CAPTURE(c.shape);
    CAPTURE(c.groups);
    const index_t C = c.shape[1];
    auto x = rand_var(c.shape, seed++), gamma = rand_var({C}, seed++, true, 0.5, 1.5), beta = rand_var({C}, seed++);
    const int G = c.groups;
    expect_gradcheck([G](const auto& in) { return group_norm(in[0], G, in[1], in[2]); }, {x, gamma, beta});
    expect_gradcheck([G](const auto& in) { return group_norm(in[0], G); }, {x});
    // gamma only / beta only, and x not requiring grad.
    expect_gradcheck([G](const auto& in) { return group_norm(in[0], G, in[1], Var<double>()); }, {x, gamma});
    expect_gradcheck([G](const auto& in) { return group_norm(in[0], G, Var<double>(), in[1]); }, {x, beta});
    auto xc = rand_var(c.shape, seed++, false);
    expect_gradcheck([G](const auto& in) { return group_norm(in[0], G, in[1], in[2]); }, {xc, gamma, beta});
  }
}

TEST_CASE("group_norm: fast float kernel matches the reference on odd sizes") {
  std::uint64_t seed = 7;
  for (index_t side : {1, 3, 7, 17}) {
    const index_t S = side * side * side;
    compare_fast_and_reference(1, 4, S, 2, true, seed++);
    compare_fast_and_reference(2, 6, S, 3, false, seed++);
    compare_fast_and_reference(3, 20, S, 5, true, seed++);
    compare_fast_and_reference(1, 5, S, 1, true, seed++);
  }
  compare_fast_and_reference(2, 48, 13, 48, true, seed++);      // one channel per group, tails only
  compare_fast_and_reference(1, 2, 40 * 40 * 41, 2, true, seed++);  // rows split into several pieces
  compare_fast_and_reference(1, 3, 16384 * 2 + 5, 1, false, seed++);
}

TEST_CASE("group_norm: float kernel stays accurate when |mean| >> std") {
  Rng rng(3);
  const index_t N = 1, C = 4, S = 20000, G = 2;
  Tensor<float> x = Tensor<float>::normal({N, C, S}, rng, 1000.0, 1.0);
  Tensor<float> y({N, C, S}), st({2, N, G});
  kernels::cpu::group_norm_forward(y.data(), st.data(), st.data() + N * G, x.data(), nullptr, nullptr,
                                   {N, C, S, G}, 1e-5f);
  Tensor<double> xd = x.cast<double>(), yd({N, C, S}), sd({2, N, G});
  kernels::ref::group_norm_forward(yd.data(), sd.data(), sd.data() + N * G, xd.data(), (const double*)nullptr,
                                   (const double*)nullptr, {N, C, S, G}, 1e-5);
  CHECK(max_abs_diff(y.cast<double>(), yd) < tol_gn::kLargeMeanFloat);
}

TEST_CASE("group_norm: float results do not depend on the thread count") {
  Rng rng(11);
  Var<float> x(Tensor<float>::normal({1, 32, 40, 40, 20}, rng), true);
  Var<float> g(Tensor<float>::uniform({32}, rng), true), b(Tensor<float>::uniform({32}, rng), true);
  Tensor<float> dy = Tensor<float>::normal(x.shape(), rng);
  auto run = [&](int threads) {
    const int prev = num_threads();
    set_num_threads(threads);
    x.zero_grad(true);
    g.zero_grad(true);
    b.zero_grad(true);
    Var<float> y = group_norm(x, 2, g, b);
    y.backward(dy);
    set_num_threads(prev);
    return std::vector<Tensor<float>>{y.value(), x.grad().clone(), g.grad().clone(), b.grad().clone()};
  };
  auto one = run(1), two = run(2);
  for (std::size_t i = 0; i < one.size(); ++i) CHECK(max_abs_diff(one[i], two[i]) == 0.0);
}

TEST_CASE("group_norm: the float op's gradients match the reference, first and accumulated") {
  Rng rng(5);
  Var<float> x(Tensor<float>::normal({2, 6, 5, 3, 7}, rng), true);
  Var<float> g(Tensor<float>::uniform({6}, rng), true), b(Tensor<float>::uniform({6}, rng), true);
  Tensor<float> dy = Tensor<float>::normal(x.shape(), rng);
  group_norm(x, 3, g, b).backward(dy);  // fresh gradient: the kernel overwrites
  Tensor<float> first = x.grad().clone();
  group_norm(x, 3, g, b).backward(dy);  // existing gradient: the kernel accumulates
  Tensor<float> twice = x.grad().clone();
  Var<double> xd(x.value().cast<double>(), true), gd(g.value().cast<double>(), true), bd(b.value().cast<double>(), true);
  group_norm(xd, 3, gd, bd).backward(dy.cast<double>());
  CHECK(rel_max_diff(first.cast<double>(), xd.grad()) < tol_gn::kFastVsRefFloat);
  for (auto& v : first) v *= 2;
  CHECK(rel_max_diff(twice, first) < tol_gn::kFastVsRefFloat);
}

TEST_CASE("group_norm: bad shapes name the op and the shapes") {
  Var<double> x(Tensor<double>::zeros({2, 6, 4})), g(Tensor<double>::ones({5})), x1(Tensor<double>::zeros({6}));
  std::string m = error_message([&] { group_norm(x, 4); });
  CHECK(m.find("group_norm") != std::string::npos);
  CHECK(m.find("(2, 6, 4)") != std::string::npos);
  CHECK(m.find("4 groups") != std::string::npos);
  m = error_message([&] { group_norm(x, 2, g, Var<double>()); });
  CHECK(m.find("gamma") != std::string::npos);
  CHECK(m.find("(5)") != std::string::npos);
  CHECK(m.find("(2, 6, 4)") != std::string::npos);
  m = error_message([&] { group_norm(x, 2, Var<double>(), g); });
  CHECK(m.find("beta") != std::string::npos);
  m = error_message([&] { group_norm(x1, 1); });
  CHECK(m.find("group_norm") != std::string::npos);
  CHECK(m.find("(6)") != std::string::npos);
  CHECK(error_message([&] { group_norm(x, 0); }).find("group_norm") != std::string::npos);
}
