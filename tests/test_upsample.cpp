// Trilinear x2 upsampling: PyTorch's values on a hand-computed case, gradients in double, the fast float
// kernels against the reference on odd sizes, thread-count independence, and error messages.
#include <marionette/marionette.hpp>
#include <marionette/ops/upsample.hpp>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
namespace tol_up {
constexpr double kHandValue = 1e-12;  // values of F.interpolate(..., align_corners=False) written out by hand
constexpr double kFastVsRefFloat = tol::kFastVsRefFloat;
}  // namespace tol_up

void compare_fast_and_reference(index_t NC, index_t D, index_t H, index_t W, std::uint64_t seed) {
  CAPTURE(NC);
  CAPTURE(D);
  CAPTURE(H);
  CAPTURE(W);
  Rng rng(seed);
  kernels::ref::Upsample2xShape s{NC, D, H, W};
  const Shape in{NC, D, H, W}, out{NC, 2 * D, 2 * H, 2 * W};
  Tensor<float> x = Tensor<float>::normal(in, rng), dy = Tensor<float>::normal(out, rng);
  Tensor<float> y_ref(out), y_fast(out);
  kernels::ref::upsample_trilinear2x_forward(y_ref.data(), x.data(), s);
  kernels::cpu::upsample_trilinear2x_forward(y_fast.data(), x.data(), s);
  CHECK(rel_max_diff(y_fast, y_ref) < tol_up::kFastVsRefFloat);

  const float prefill = 0.5f;
  Tensor<float> dx_ref = Tensor<float>::full(in, prefill), dx_acc = dx_ref.clone();
  Tensor<float> dx_new = Tensor<float>::full(in, std::nanf(""));
  kernels::ref::upsample_trilinear2x_backward(dx_ref.data(), dy.data(), s);
  kernels::cpu::upsample_trilinear2x_backward(dx_acc.data(), dy.data(), s);
  kernels::cpu::upsample_trilinear2x_backward(dx_new.data(), dy.data(), s, /*overwrite_dx=*/true);
  CHECK(rel_max_diff(dx_acc, dx_ref) < tol_up::kFastVsRefFloat);
  for (auto& v : dx_new) v += prefill;
  CHECK(rel_max_diff(dx_new, dx_ref) < tol_up::kFastVsRefFloat);
}
}  // namespace

TEST_CASE("upsample_trilinear2x: PyTorch's align_corners=False values") {
  // Along W: [1, 2, 4] -> [1, 1.25, 1.75, 2.5, 3.5, 4] (the first and last outputs copy the border);
  // the size-1 axes D and H just repeat.
  Var<double> x(Tensor<double>::from({1, 1, 1, 1, 3}, {1, 2, 4}));
  Tensor<double> y = upsample_trilinear2x(x).value();
  REQUIRE(y.shape() == Shape{1, 1, 2, 2, 6});
  const double row[6] = {1, 1.25, 1.75, 2.5, 3.5, 4};
  for (index_t i = 0; i < y.numel(); ++i) CHECK(std::abs(y[i] - row[i % 6]) < tol_up::kHandValue);
  // Along D (size 2): [0, 8] -> [0, 2, 6, 8]; the float kernel gives the same values.
  Var<float> xd(Tensor<float>::from({1, 1, 2, 1, 1}, {0, 8}));
  Tensor<float> yd = upsample_trilinear2x(xd).value();
  const double col[4] = {0, 2, 6, 8};
  for (index_t i = 0; i < yd.numel(); ++i) CHECK(std::abs(yd[i] - col[i / 4]) < tol_up::kHandValue);
}

TEST_CASE("upsample_trilinear2x: gradcheck in double") {
  const Shape shapes[] = {{1, 2, 3, 2, 5}, {2, 1, 1, 1, 1}, {1, 1, 1, 4, 3}, {1, 2, 2, 3, 1}, {1, 1, 3, 3, 3}};
  std::uint64_t seed = 40;
  for (const Shape& sh : shapes) {
    CAPTURE(sh);
    expect_gradcheck([](const auto& in) { return upsample_trilinear2x(in[0]); }, {rand_var(sh, seed++)});
  }
}

TEST_CASE("upsample_trilinear2x: fast float kernels match the reference on odd sizes") {
  std::uint64_t seed = 1;
  for (index_t d : {1, 3, 7, 17})
    for (index_t w : {1, 3, 7, 17}) compare_fast_and_reference(2, d, 3, w, seed++);
  compare_fast_and_reference(3, 5, 17, 7, seed++);
  compare_fast_and_reference(1, 2, 2, 33, seed++);  // W = 2 lanes + 1
  compare_fast_and_reference(5, 4, 4, 16, seed++);  // W a multiple of the lane count
  compare_fast_and_reference(1, 1, 1, 1, seed++);
}

TEST_CASE("upsample_trilinear2x: float results do not depend on the thread count") {
  Rng rng(9);
  Var<float> x(Tensor<float>::normal({2, 3, 9, 10, 11}, rng), true);
  Tensor<float> dy = Tensor<float>::normal({2, 3, 18, 20, 22}, rng);
  auto run = [&](int threads) {
    const int prev = num_threads();
    set_num_threads(threads);
    x.zero_grad(true);
    Var<float> y = upsample_trilinear2x(x);
    y.backward(dy);
    set_num_threads(prev);
    return std::vector<Tensor<float>>{y.value(), x.grad().clone()};
  };
  auto one = run(1), two = run(2);
  for (std::size_t i = 0; i < one.size(); ++i) CHECK(max_abs_diff(one[i], two[i]) == 0.0);
}

TEST_CASE("upsample_trilinear2x: the float op's gradient matches double, first and accumulated") {
  Rng rng(2);
  Var<float> x(Tensor<float>::normal({1, 2, 5, 6, 7}, rng), true);
  Tensor<float> dy = Tensor<float>::normal({1, 2, 10, 12, 14}, rng);
  upsample_trilinear2x(x).backward(dy);
  Tensor<float> first = x.grad().clone();
  upsample_trilinear2x(x).backward(dy);
  Var<double> xd(x.value().cast<double>(), true);
  upsample_trilinear2x(xd).backward(dy.cast<double>());
  CHECK(rel_max_diff(first.cast<double>(), xd.grad()) < tol_up::kFastVsRefFloat);
  for (auto& v : first) v *= 2;
  CHECK(rel_max_diff(x.grad(), first) < tol_up::kFastVsRefFloat);
}

TEST_CASE("upsample_trilinear2x: bad shapes name the op and the shape") {
  Var<double> x(Tensor<double>::zeros({2, 3, 4, 4}));
  std::string m = error_message([&] { upsample_trilinear2x(x); });
  CHECK(m.find("upsample_trilinear2x") != std::string::npos);
  CHECK(m.find("(2, 3, 4, 4)") != std::string::npos);
  CHECK(m.find("(N, C, D, H, W)") != std::string::npos);
}
