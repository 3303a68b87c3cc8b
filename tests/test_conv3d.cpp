// conv3d and conv_transpose3d: gradient checks in double (reference kernels), the fast float kernels against
// the reference float kernels on awkward shapes (forward and all three gradients, accumulation), and the
// shape errors.
#include <marionette/marionette.hpp>
#include <marionette/ops/conv3d.hpp>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {

struct Case {
  index_t N, Ci, Co, D, H, W;
  int k, s, p;
  bool bias;
  int op = 0;  // output_padding (transposed only)
};

std::string describe(const Case& c) {
  return detail::concat("N", c.N, " Ci", c.Ci, " Co", c.Co, " ", c.D, "x", c.H, "x", c.W, " k", c.k, " s", c.s,
                        " p", c.p, c.bias ? " bias" : " nobias", " op", c.op);
}

// Gradients in double: every input (x, w, b) is checked by central differences and for accumulation.
void gradcheck_conv(const Case& c, bool transposed) {
  INFO(describe(c));
  const index_t wi = transposed ? c.Ci : c.Co, wo = transposed ? c.Co : c.Ci;
  auto x = rand_var({c.N, c.Ci, c.D, c.H, c.W}, 101);
  auto w = rand_var({wi, wo, c.k, c.k, c.k}, 102);
  std::vector<Var<double>> in{x, w};
  if (c.bias) in.push_back(rand_var({c.Co}, 103));
  if (transposed) {
    ConvTranspose3dParams p{c.s, c.p, c.op};
    expect_gradcheck(
        [p](const auto& v) { return conv_transpose3d(v[0], v[1], v.size() > 2 ? v[2] : Var<double>(), p); }, in);
  } else {
    Conv3dParams p{c.s, c.p};
    expect_gradcheck([p](const auto& v) { return conv3d(v[0], v[1], v.size() > 2 ? v[2] : Var<double>(), p); },
                     in);
  }
}

Var<float> rand_fvar(const Shape& s, std::uint64_t seed) {
  Rng rng(seed);
  return Var<float>(Tensor<float>::uniform(s, rng, -1, 1), true);
}

// The fast float path (through the op, so also the op's wiring) against the reference float kernels called
// directly. Gradients are prefilled with a constant to check that the fast backward accumulates.
void fast_vs_reference(const Case& c, bool transposed) {
  INFO(describe(c) << (transposed ? " transposed" : " conv"));
  const index_t wi = transposed ? c.Ci : c.Co, wo = transposed ? c.Co : c.Ci;
  Var<float> x = rand_fvar({c.N, c.Ci, c.D, c.H, c.W}, 7 + c.W), w = rand_fvar({wi, wo, c.k, c.k, c.k}, 8 + c.k);
  Var<float> b = c.bias ? rand_fvar({c.Co}, 9) : Var<float>();
  Var<float> y = transposed ? conv_transpose3d(x, w, b, {c.s, c.p, c.op}) : conv3d(x, w, b, {c.s, c.p});
  Conv3dShape g;
  g.N = c.N, g.Ci = c.Ci, g.Co = c.Co, g.D = c.D, g.H = c.H, g.W = c.W, g.k = c.k, g.s = c.s, g.p = c.p;
  g.Do = y.dim(2), g.Ho = y.dim(3), g.Wo = y.dim(4);

  Tensor<float> ref(y.shape());
  const float* bd = c.bias ? b.value().data() : nullptr;
  if (transposed) conv_transpose3d_forward_ref<float>(ref.data(), x.value().data(), w.value().data(), bd, g);
  else conv3d_forward_ref<float>(ref.data(), x.value().data(), w.value().data(), bd, g);
  CHECK(rel_max_diff(y.value(), ref) <= tol::kFastVsRefFloat);

  Rng rng(77);
  const Tensor<float> probe = Tensor<float>::uniform(y.shape(), rng, -1, 1);
  const float prefill = 0.5f;
  x.grad_buffer().fill(prefill);
  w.grad_buffer().fill(prefill);
  if (c.bias) b.grad_buffer().fill(prefill);
  y.backward(probe);

  Tensor<float> dx = Tensor<float>::full(x.shape(), prefill), dw = Tensor<float>::full(w.shape(), prefill);
  Tensor<float> db = Tensor<float>::full({c.Co}, prefill);
  if (transposed)
    conv_transpose3d_backward_ref<float>(dx.data(), dw.data(), c.bias ? db.data() : nullptr, probe.data(),
                                         x.value().data(), w.value().data(), g);
  else
    conv3d_backward_ref<float>(dx.data(), dw.data(), c.bias ? db.data() : nullptr, probe.data(), x.value().data(),
                               w.value().data(), g);
  CHECK(rel_max_diff(x.grad(), dx) <= tol::kFastVsRefFloat);
  CHECK(rel_max_diff(w.grad(), dw) <= tol::kFastVsRefFloat);
  if (c.bias) CHECK(rel_max_diff(b.grad(), db) <= tol::kFastVsRefFloat);

  // The first gradient to reach x goes into a fresh buffer (written, not accumulated): same values.
  x.zero_grad(true);
  Var<float> y2 = transposed ? conv_transpose3d(x, w, b, {c.s, c.p, c.op}) : conv3d(x, w, b, {c.s, c.p});
  y2.backward(probe);
  for (index_t i = 0; i < dx.numel(); ++i) dx[i] -= prefill;
  CHECK(rel_max_diff(x.grad(), dx) <= tol::kFastVsRefFloat);
}

}  // namespace

TEST_CASE("conv3d gradcheck (double, reference kernels)") {
  // N=2, odd spatial 5x4x3, Ci/Co = 3/5.
  for (bool bias : {true, false}) {
    gradcheck_conv({2, 3, 5, 5, 4, 3, 1, 1, 0, bias}, false);
    gradcheck_conv({2, 3, 5, 5, 4, 3, 2, 2, 0, bias}, false);
    gradcheck_conv({2, 3, 5, 5, 4, 3, 3, 1, 1, bias}, false);
    gradcheck_conv({2, 3, 5, 5, 4, 3, 3, 2, 1, bias}, false);
  }
  gradcheck_conv({2, 3, 5, 5, 4, 3, 5, 1, 2, true}, false);
}

TEST_CASE("conv_transpose3d gradcheck (double, reference kernels)") {
  gradcheck_conv({2, 3, 5, 3, 2, 3, 2, 2, 0, true}, true);
  gradcheck_conv({2, 3, 5, 3, 2, 3, 2, 2, 0, false}, true);
  gradcheck_conv({2, 3, 4, 3, 2, 3, 3, 2, 1, true, 1}, true);
}

TEST_CASE("conv3d fast float kernels match the reference") {
  const Case cases[] = {
      {1, 3, 5, 7, 6, 17, 3, 1, 1, true},    // W not a multiple of the lanes
      {2, 4, 8, 5, 9, 33, 3, 1, 1, false},   // W = 33: two full vectors and a 1-lane tail
      {1, 1, 17, 6, 5, 16, 3, 1, 1, true},   // Ci = 1, Co = 17 (channel blocks with a tail)
      {2, 17, 3, 4, 4, 4, 3, 1, 0, true},    // no padding
      {1, 3, 4, 1, 1, 19, 3, 1, 1, true},    // 1-sized D and H
      {1, 2, 3, 1, 1, 1, 3, 1, 1, false},    // a single voxel
      {2, 3, 5, 9, 7, 13, 3, 2, 1, true},    // stride 2, odd sizes
      {1, 5, 6, 8, 6, 34, 3, 2, 1, true},    // stride 2, W/2 = 17
      {2, 3, 4, 7, 8, 17, 2, 2, 0, true},    // k2 s2 with odd sizes (last row unused)
      {1, 16, 16, 8, 8, 32, 2, 2, 0, false}, // k2 s2 aligned
      {2, 5, 6, 4, 6, 10, 2, 2, 0, true},    // k2 s2 on a small volume: the channels-last path
      {1, 4, 6, 7, 5, 17, 5, 1, 2, true},    // the 5^3 first conv, small
      {1, 3, 5, 6, 6, 21, 5, 2, 2, true},    // k5 s2
      {2, 17, 9, 3, 5, 7, 1, 1, 0, true},    // k1
      {2, 5, 3, 2, 4, 8, 1, 1, 0, true},     // k1 on a volume of whole vectors: x and dy read in place
      {1, 3, 17, 3, 4, 5, 1, 1, 0, true},    // k1 with Co >= 16: channels-last weight gradient
      {1, 3, 4, 4, 5, 18, 3, 1, 0, true},    // no padding, Wo = 16: x read in place
      {1, 3, 4, 4, 5, 6, 1, 2, 0, true},     // k1 s2
      {1, 6, 7, 5, 5, 18, 4, 2, 1, true},    // k4 (a W-tap group of 4)
      {1, 2, 3, 4, 4, 9, 7, 1, 3, true},     // k7: two W-tap groups
      {1, 3, 4, 5, 5, 11, 3, 1, 2, true},    // padding larger than (k-1)/2
      {1, 9, 5, 3, 3, 130, 3, 1, 1, true},   // long rows (9 vectors per row)
      {1, 9, 5, 3, 6, 130, 3, 2, 1, true},   // the same with stride 2
      {1, 2, 3, 7, 7, 10, 3, 3, 1, true},    // stride 3: reference fallback for the backward
      // Co <= kLanes / 4, stride 1: the weight gradient vectorized over W (weight_grad_small_co)
      {1, 8, 1, 6, 5, 33, 3, 1, 1, true},    // the decoder's last conv: Co = 1, two vectors and a tail
      {2, 3, 2, 4, 3, 9, 3, 1, 1, false},    // Co = 2, rows shorter than a vector
      {1, 4, 4, 5, 4, 20, 5, 1, 2, true},    // Co = 4, k5
      {1, 5, 1, 4, 4, 7, 3, 1, 0, true},     // Co = 1 without padding
      {1, 3, 1, 5, 4, 16, 2, 1, 0, true},    // Co = 1, k2 s1, whole vectors
      {1, 2, 3, 6, 5, 19, 4, 1, 2, true},    // Co = 3, k4
      // kLanes / 4 < Co <= kLanes / 2, stride 1: two output positions per vector in the weight gradient
      {2, 4, 8, 4, 3, 21, 5, 1, 2, true},    // the fast encoder's first conv (4 -> 8, k5), an odd row
      {1, 3, 7, 4, 4, 18, 3, 1, 0, true},    // no padding, even Wo = 16: x read in place
      {1, 3, 8, 4, 4, 19, 3, 1, 0, true},    // no padding, odd Wo = 17: one position per vector
      {1, 1, 6, 3, 3, 3, 3, 1, 1, false},    // Ci = 1, Wo = 3 (one pair and a half)
      // k3 s1 p1 with 16+ channels: Winograd F(2x2x2, 3x3x3) for the forward and the input gradient
      {1, 16, 16, 5, 3, 7, 3, 1, 1, true},   // odd D, H, W: partial tiles on every axis
      {2, 17, 19, 4, 5, 35, 3, 1, 1, false}, // 18 tiles per row: a full segment and a 2-tile one; Co % 4 = 3
      {1, 16, 20, 3, 4, 64, 3, 1, 1, true},  // 32 tiles per row: two full segments
      {2, 24, 16, 3, 2, 16, 3, 1, 1, true},  // 8 tiles per row (the 16^3 layers): 12 rows per block
      {1, 16, 16, 1, 1, 1, 3, 1, 1, true},   // a single voxel
      {1, 20, 16, 2, 3, 18, 3, 1, 1, true},  // 9 tiles per row: a block of 10 segments, 6 vectors
      {1, 64, 33, 2, 3, 64, 3, 1, 1, true},  // 64 / 33 channels and 64-wide rows: the Winograd weight gradient too
      {1, 16, 16, 3, 2, 31, 3, 1, 1, true},  // odd W with a full 16-tile segment (a 15-lane store)
  };
  for (const Case& c : cases) fast_vs_reference(c, false);
}

TEST_CASE("conv_transpose3d fast float kernels match the reference") {
  const Case cases[] = {
      {1, 3, 5, 3, 4, 5, 2, 2, 0, true},       // k2 s2
      {2, 17, 4, 4, 3, 9, 2, 2, 0, false},     // odd channel counts, W out = 18
      {1, 8, 16, 1, 2, 17, 2, 2, 0, true},     // W out = 34
      {1, 4, 3, 3, 3, 5, 3, 2, 1, true, 1},    // k3 s2 p1 output_padding 1
      {1, 4, 3, 3, 4, 8, 3, 2, 1, true, 0},    // k3 s2 p1
      {1, 3, 2, 4, 3, 6, 4, 2, 1, true},       // k4 s2 p1 (PERF.md's upsample shape)
      {1, 3, 4, 5, 4, 7, 3, 1, 1, true},       // stride 1
      {1, 16, 17, 5, 4, 19, 3, 1, 1, true},    // stride 1 with 16+ channels: Winograd both ways
      {2, 33, 64, 3, 2, 37, 3, 1, 1, true},    // and with 33 / 64 channels, W >= 32: the Winograd weight gradient
      {2, 1, 1, 2, 2, 2, 2, 2, 0, true},       // 1 channel in and out
      {2, 32, 17, 8, 8, 8, 2, 2, 0, true},     // channels-last k2 s2 path, big enough to run in parallel
      {1, 2, 3, 3, 3, 4, 3, 3, 0, true, 2},    // stride 3: reference fallback
  };
  for (const Case& c : cases) fast_vs_reference(c, true);
}

TEST_CASE("conv3d and conv_transpose3d give the same results on one and two threads") {
  // Shapes big enough that every parallel loop of the fast kernels splits (small ones run serially).
  const int prev = num_threads();
  for (int s : {1, 2}) {
    for (bool transposed : {false, true}) {
      INFO("stride " << s << (transposed ? " transposed" : " conv"));
      std::vector<Tensor<float>> res[2];
      for (int t = 0; t < 2; ++t) {
        set_num_threads(t + 1);
        // 64 -> 32 channels, W = 32: at stride 1 every Winograd kernel (weight gradient included) runs.
        Var<float> x = rand_fvar({2, 64, 6, 8, 32}, 21), b = rand_fvar({32}, 23);
        Var<float> w = transposed ? rand_fvar({64, 32, 3, 3, 3}, 22) : rand_fvar({32, 64, 3, 3, 3}, 22);
        Var<float> y = transposed ? conv_transpose3d(x, w, b, {s, 1, s - 1}) : conv3d(x, w, b, {s, 1});
        Rng rng(5);
        y.backward(Tensor<float>::uniform(y.shape(), rng, -1, 1));
        res[t] = {y.value(), x.grad(), w.grad(), b.grad()};
      }
      for (std::size_t i = 0; i < res[0].size(); ++i) CHECK(rel_max_diff(res[1][i], res[0][i]) <= tol::kFastVsRefFloat);
    }
  }
  set_num_threads(prev);
}

TEST_CASE("Winograd F(2x2x2, 3x3x3) agrees with the direct kernels: forward, input and weight gradients") {
  // The kernels called directly: the op-level cases above cannot tell which path ran. The shapes have tails
  // on every axis (odd sizes, a 2-tile segment, Co % 4 = 3, Ci not a multiple of the lanes).
  struct S { index_t N, Ci, Co, D, H, W; };
  // 2x8x14x7: 4-tile rows, several full blocks of 24 segments (kR * kLanes / 4 on AVX-512).
  for (const S& c : {S{2, 17, 19, 5, 3, 35}, S{1, 32, 16, 4, 4, 16}, S{1, 16, 24, 3, 5, 9},
                     S{2, 16, 16, 8, 14, 7}, S{1, 100, 20, 2, 2, 31}}) {  // Ci > kR * kLanes: two R blocks
    INFO("N" << c.N << " Ci" << c.Ci << " Co" << c.Co << " " << c.D << "x" << c.H << "x" << c.W);
    Conv3dShape g;
    g.N = c.N, g.Ci = c.Ci, g.Co = c.Co, g.D = g.Do = c.D, g.H = g.Ho = c.H, g.W = g.Wo = c.W;
    g.k = 3, g.s = 1, g.p = 1;
    REQUIRE(cpu::conv_detail::winograd_applies(g));
    Rng rng(31);
    const auto x = Tensor<float>::uniform({g.N, g.Ci, g.D, g.H, g.W}, rng, -1, 1);
    const auto w = Tensor<float>::uniform({g.Co, g.Ci, 3, 3, 3}, rng, -1, 1);
    const auto b = Tensor<float>::uniform({g.Co}, rng, -1, 1);
    const auto dy = Tensor<float>::uniform({g.N, g.Co, g.D, g.H, g.W}, rng, -1, 1);
    for (bool accumulate : {false, true}) {
      INFO("accumulate " << accumulate);
      // Both kernels add the bias only when writing (not when accumulating).
      const float* bias = accumulate ? nullptr : b.data();
      Tensor<float> y0 = Tensor<float>::full(dy.shape(), 0.25f), y1 = y0.clone();
      cpu::conv_detail::correlate(y0.data(), x.data(), w.data(), bias, g, accumulate);
      cpu::conv_detail::winograd_forward(y1.data(), x.data(), w.data(), bias, g, accumulate);
      CHECK(rel_max_diff(y1, y0) <= tol::kFastVsRefFloat);
      Tensor<float> dx0 = Tensor<float>::full(x.shape(), 0.25f), dx1 = dx0.clone();
      cpu::conv_detail::transposed(dx0.data(), dy.data(), w.data(), nullptr, g, accumulate);
      cpu::conv_detail::winograd_transposed(dx1.data(), dy.data(), w.data(), nullptr, g, accumulate);
      CHECK(rel_max_diff(dx1, dx0) <= tol::kFastVsRefFloat);
    }
    // The weight gradient (it always accumulates), against the direct one.
    Tensor<float> dw0 = Tensor<float>::full(w.shape(), 0.25f), dw1 = dw0.clone();
    cpu::conv_detail::weight_grad(dw0.data(), dy.data(), x.data(), g);
    cpu::conv_detail::winograd_weight_grad(dw1.data(), dy.data(), x.data(), g);
    CHECK(rel_max_diff(dw1, dw0) <= tol::kFastVsRefFloat);
  }
  // Where it is not used: other kernels, strides, paddings, and few channels.
  Conv3dShape g;
  g.N = 1, g.Ci = g.Co = 32, g.D = g.H = g.W = g.Do = g.Ho = g.Wo = 8, g.k = 3, g.s = 1, g.p = 1;
  CHECK(cpu::conv_detail::winograd_applies(g));
  Conv3dShape f = g;
  f.Ci = 8;
  CHECK_FALSE(cpu::conv_detail::winograd_applies(f));
  f = g, f.k = 5, f.p = 2;
  CHECK_FALSE(cpu::conv_detail::winograd_applies(f));
  f = g, f.s = 2, f.Do = f.Ho = f.Wo = 4;
  CHECK_FALSE(cpu::conv_detail::winograd_applies(f));
  f = g, f.p = 0, f.Do = f.Ho = f.Wo = 6;
  CHECK_FALSE(cpu::conv_detail::winograd_applies(f));
  // The weight gradient: 32+ channels both ways, 64+ one way, and 32+ columns.
  f = g, f.Ci = 64;
  CHECK_FALSE(cpu::conv_detail::winograd_wgrad_applies(f));
  f.W = f.Wo = 32;
  CHECK(cpu::conv_detail::winograd_wgrad_applies(f));
  f.Ci = 32;
  CHECK_FALSE(cpu::conv_detail::winograd_wgrad_applies(f));
  f.Ci = 16, f.Co = 64;
  CHECK_FALSE(cpu::conv_detail::winograd_wgrad_applies(f));
  // cpu::winograd_min_extent(): Winograd only on grids of at least that extent on every axis.
  f = g, f.Ci = f.Co = 64, f.D = f.Do = 32, f.H = f.Ho = f.W = f.Wo = 32;
  REQUIRE(cpu::winograd_min_extent() == 0);
  CHECK(cpu::conv_detail::use_winograd(g) == cpu::winograd_enabled());
  {
    cpu::WinogradScope only_32(cpu::winograd_enabled(), 32);  // restores the switches on the way out, exceptions included
    CHECK_FALSE(cpu::conv_detail::use_winograd(g));  // 8^3
    CHECK(cpu::conv_detail::use_winograd(f) == cpu::winograd_enabled());
    CHECK(cpu::conv_detail::use_winograd_wgrad(f) == cpu::winograd_enabled());
    f.H = f.Ho = 16;  // one axis under the extent
    CHECK_FALSE(cpu::conv_detail::use_winograd(f));
    CHECK_FALSE(cpu::conv_detail::use_winograd_wgrad(f));
  }
  CHECK(cpu::winograd_min_extent() == 0);
}

TEST_CASE("conv3d backward computes only the gradients that are needed") {
  Var<float> x = rand_fvar({1, 3, 4, 4, 4}, 1), w = rand_fvar({2, 3, 3, 3, 3}, 2), b = rand_fvar({2}, 3);
  x.set_requires_grad(false);
  Var<float> y = conv3d(x, w, b, {1, 1});
  y.backward(Tensor<float>::ones(y.shape()));
  CHECK_FALSE(x.has_grad());
  CHECK(w.has_grad());
  CHECK(b.has_grad());
}

TEST_CASE("conv3d and conv_transpose3d shape errors name the op and the shapes") {
  auto x = rand_var({2, 3, 5, 5, 5}, 1, false), w = rand_var({4, 3, 3, 3, 3}, 2, false);
  auto w_bad_c = rand_var({4, 2, 3, 3, 3}, 3, false), w_rect = rand_var({4, 3, 3, 3, 1}, 4, false);
  auto x4 = rand_var({3, 5, 5, 5}, 5, false), b_bad = rand_var({5}, 6, false);
  std::string m = error_message([&] { conv3d(x, w_bad_c, Var<double>()); });
  CHECK(m.find("conv3d") != std::string::npos);
  CHECK(m.find("(2, 3, 5, 5, 5)") != std::string::npos);
  CHECK(m.find("(4, 2, 3, 3, 3)") != std::string::npos);
  m = error_message([&] { conv3d(x4, w, Var<double>()); });
  CHECK(m.find("conv3d") != std::string::npos);
  CHECK(m.find("(3, 5, 5, 5)") != std::string::npos);
  CHECK(error_message([&] { conv3d(x, w_rect, Var<double>()); }).find("cubic") != std::string::npos);
  m = error_message([&] { conv3d(x, w, b_bad); });
  CHECK(m.find("bias") != std::string::npos);
  CHECK(m.find("(5)") != std::string::npos);
  auto big = rand_var({4, 3, 7, 7, 7}, 7, false);
  m = error_message([&] { conv3d(x, big, Var<double>()); });
  CHECK(m.find("output size") != std::string::npos);
  CHECK(m.find("(4, 3, 7, 7, 7)") != std::string::npos);
  CHECK(error_message([&] { conv3d(x, w, Var<double>(), {0, 1}); }).find("stride") != std::string::npos);
  CHECK(error_message([&] { conv3d(x, w, Var<double>(), {1, -1}); }).find("padding") != std::string::npos);

  auto wt = rand_var({3, 4, 2, 2, 2}, 8, false), wt_bad = rand_var({4, 3, 2, 2, 2}, 9, false);
  m = error_message([&] { conv_transpose3d(x, wt_bad, Var<double>()); });
  CHECK(m.find("conv_transpose3d") != std::string::npos);
  CHECK(m.find("(4, 3, 2, 2, 2)") != std::string::npos);
  m = error_message([&] { conv_transpose3d(x, wt, Var<double>(), {2, 0, 2}); });
  CHECK(m.find("output_padding") != std::string::npos);
  auto x1 = rand_var({1, 3, 1, 1, 1}, 10, false), wt3 = rand_var({3, 4, 3, 3, 3}, 11, false);
  m = error_message([&] { conv_transpose3d(x1, wt3, Var<double>(), {1, 2, 0}); });
  CHECK(m.find("output size") != std::string::npos);
  // Valid calls produce PyTorch's output sizes.
  CHECK(conv3d(x, w, Var<double>(), {2, 1}).shape() == Shape{2, 4, 3, 3, 3});
  CHECK(conv_transpose3d(x, wt, Var<double>()).shape() == Shape{2, 4, 10, 10, 10});
}
