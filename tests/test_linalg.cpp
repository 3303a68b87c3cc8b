// matmul and linear: gradients in double, the fast float GEMM against the reference loops, errors.
#include <marionette/marionette.hpp>
#include <marionette/ops/linalg.hpp>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
// Fast float GEMM vs the float reference loops, relative to max |ref| (K up to ~650 terms of O(1)).
constexpr double kGemmVsRef = tol::kFastVsRefFloat;
// The same float product with 1 and 2 threads: only Eigen's blocking differs.
constexpr double kThreadCountFloat = tol::kFastVsRefFloat;

Tensor<float> rand_f(const Shape& s, std::uint64_t seed) {
  Rng rng(seed);
  return Tensor<float>::uniform(s, rng);
}

struct ThreadCount {  // sets the thread count for one scope
  explicit ThreadCount(int n) : prev(num_threads()) { set_num_threads(n); }
  ~ThreadCount() { set_num_threads(prev); }
  int prev;
};
}  // namespace

TEST_CASE("matmul: values of a small product by hand") {
  Var<double> a(Tensor<double>::from({2, 3}, {1, 2, 3, 4, 5, 6}));
  Var<double> b(Tensor<double>::from({3, 2}, {7, 8, 9, 10, 11, 12}));
  Tensor<double> c = matmul(a, b).value();
  CHECK(c.shape() == Shape{2, 2});
  CHECK(c.at({0, 0}) == 58);
  CHECK(c.at({0, 1}) == 64);
  CHECK(c.at({1, 0}) == 139);
  CHECK(c.at({1, 1}) == 154);
}

TEST_CASE("gradcheck: matmul, 2-D, folded batch, same batch and broadcast batch") {
  auto mm = [](const auto& in) { return matmul(in[0], in[1]); };
  SUBCASE("2-D") { expect_gradcheck(mm, {rand_var({3, 4}, 1), rand_var({4, 5}, 2)}); }
  SUBCASE("1-row and 1-column") { expect_gradcheck(mm, {rand_var({1, 7}, 3), rand_var({7, 1}, 4)}); }
  SUBCASE("batched a, shared 2-D b (folded into one product)") {
    expect_gradcheck(mm, {rand_var({2, 3, 4}, 5), rand_var({4, 5}, 6)});
  }
  SUBCASE("same batch") { expect_gradcheck(mm, {rand_var({2, 3, 4}, 7), rand_var({2, 4, 5}, 8)}); }
  SUBCASE("2-D a, batched b") { expect_gradcheck(mm, {rand_var({3, 4}, 9), rand_var({2, 4, 5}, 10)}); }
  SUBCASE("broadcast on both sides") {
    auto r = matmul(rand_var({2, 1, 3, 4}, 11), rand_var({3, 4, 2}, 12));
    CHECK(r.shape() == Shape{2, 3, 3, 2});
    expect_gradcheck(mm, {rand_var({2, 1, 3, 4}, 11), rand_var({3, 4, 2}, 12)});
  }
  SUBCASE("only one input requires grad") {
    expect_gradcheck(mm, {rand_var({2, 3, 4}, 13), rand_var({1, 4, 5}, 14, false)});
    expect_gradcheck(mm, {rand_var({2, 3, 4}, 15, false), rand_var({1, 4, 5}, 16)});
  }
}

TEST_CASE("gradcheck: linear with and without bias, 1-D to 3-D inputs") {
  auto lin = [](const auto& in) { return linear(in[0], in[1], in[2]); };
  auto lin_nb = [](const auto& in) { return linear(in[0], in[1], Var<double>()); };
  expect_gradcheck(lin, {rand_var({4, 6}, 21), rand_var({5, 6}, 22), rand_var({5}, 23)});
  expect_gradcheck(lin, {rand_var({1, 3}, 24), rand_var({7, 3}, 25), rand_var({7}, 26)});
  expect_gradcheck(lin, {rand_var({2, 3, 6}, 27), rand_var({5, 6}, 28), rand_var({5}, 29)});
  expect_gradcheck(lin, {rand_var({6}, 30), rand_var({5, 6}, 31), rand_var({5}, 32)});
  expect_gradcheck(lin_nb, {rand_var({4, 6}, 33), rand_var({5, 6}, 34)});
  // A frozen weight: only x and b get gradients.
  expect_gradcheck(lin, {rand_var({4, 6}, 35), rand_var({5, 6}, 36, false), rand_var({5}, 37)});
}

TEST_CASE("linear equals matmul with the transposed weight plus the bias") {
  auto x = rand_var({3, 4}, 41, false), w = rand_var({5, 4}, 42, false), b = rand_var({5}, 43, false);
  Tensor<double> wt({4, 5});
  for (index_t o = 0; o < 5; ++o)
    for (index_t i = 0; i < 4; ++i) wt.at({i, o}) = w.value().at({o, i});
  Tensor<double> ref = add(matmul(x, Var<double>(wt)), b).value();
  CHECK(max_abs_diff(linear(x, w, b).value(), ref) <= tol::kExactDouble);
}

TEST_CASE("fast float gemm matches the reference loops: odd sizes, transposes, strides, accumulate") {
  struct Case { index_t M, N, K; };
  const Case cases[] = {{1, 7, 13}, {33, 65, 17}, {1, 1, 1}, {17, 1, 40}, {5, 300, 3}, {64, 48, 100},
                        {200, 9, 31}, {1, 1536, 224}, {32, 1536, 224}, {3, 2, 0},
                        // threaded with narrow tiles, a threaded row split, a long dot product
                        {12, 12, 2000}, {40, 7, 1000}, {1, 1, 300000},
                        // packed panels far above Eigen's 128 KiB stack blocks, several depth blocks
                        {130, 523, 701}};
  std::uint64_t seed = 100;
  for (const Case& c : cases)
    for (int variant = 0; variant < 8; ++variant) {
      const bool ta = variant & 1, tb = variant & 2, acc = variant & 4;
      CAPTURE(c.M); CAPTURE(c.N); CAPTURE(c.K); CAPTURE(ta); CAPTURE(tb); CAPTURE(acc);
      // Leading dimensions larger than the rows, so sub-matrix strides are exercised.
      const index_t ar = ta ? c.K : c.M, ac = ta ? c.M : c.K, br = tb ? c.N : c.K, bc = tb ? c.K : c.N;
      const index_t lda = ac + 3, ldb = bc + 1, ldc = c.N + 2;
      Tensor<float> A = rand_f({ar, lda}, ++seed), B = rand_f({br, ldb}, ++seed), C0 = rand_f({c.M, ldc}, ++seed);
      Tensor<float> C_ref = C0.clone(), C_fast = C0.clone();
      reference::gemm<float>(ta, tb, c.M, c.N, c.K, A.data(), lda, B.data(), ldb, acc, C_ref.data(), ldc);
      cpu::gemm(ta, tb, c.M, c.N, c.K, A.data(), lda, B.data(), ldb, acc, C_fast.data(), ldc);
      // The padding columns of C must be untouched.
      CHECK(rel_max_diff(C_fast, C_ref) <= kGemmVsRef);
      for (index_t i = 0; i < c.M; ++i)
        for (index_t j = c.N; j < ldc; ++j) CHECK(C_fast.at({i, j}) == C0.at({i, j}));
    }
}

TEST_CASE("fast float linear matches the reference: forward and backward, GRU/MLP shapes and odd ones") {
  struct Case { index_t R, I, O; bool bias; };
  const Case cases[] = {{1, 7, 13, true}, {33, 65, 17, true}, {3, 5, 1, false}, {1, 224, 1536, true},
                        {16, 224, 1536, true}, {32, 640, 128, true}, {32, 512, 1536, false}};
  std::uint64_t seed = 300;
  for (const Case& c : cases) {
    CAPTURE(c.R); CAPTURE(c.I); CAPTURE(c.O);
    reference::LinearShape s{c.R, c.I, c.O};
    Tensor<float> x = rand_f({c.R, c.I}, ++seed), w = rand_f({c.O, c.I}, ++seed), b = rand_f({c.O}, ++seed);
    Tensor<float> dy = rand_f({c.R, c.O}, ++seed);
    const float* bp = c.bias ? b.data() : nullptr;
    Tensor<float> y_ref({c.R, c.O}), y_fast({c.R, c.O});
    reference::linear_forward<float>(y_ref.data(), x.data(), w.data(), bp, s);
    cpu::linear_forward(y_fast.data(), x.data(), w.data(), bp, s);
    CHECK(rel_max_diff(y_fast, y_ref) <= kGemmVsRef);
    // Backward accumulates: start both from the same nonzero gradients.
    Tensor<float> dx0 = rand_f({c.R, c.I}, ++seed), dw0 = rand_f({c.O, c.I}, ++seed), db0 = rand_f({c.O}, ++seed);
    Tensor<float> dx_r = dx0.clone(), dw_r = dw0.clone(), db_r = db0.clone();
    Tensor<float> dx_f = dx0.clone(), dw_f = dw0.clone(), db_f = db0.clone();
    reference::linear_backward<float>(dx_r.data(), dw_r.data(), db_r.data(), dy.data(), x.data(), w.data(), s);
    cpu::linear_backward(dx_f.data(), dw_f.data(), db_f.data(), dy.data(), x.data(), w.data(), s);
    CHECK(rel_max_diff(dx_f, dx_r) <= kGemmVsRef);
    CHECK(rel_max_diff(dw_f, dw_r) <= kGemmVsRef);
    CHECK(rel_max_diff(db_f, db_r) <= kGemmVsRef);
  }
}

TEST_CASE("fast float matmul matches the reference, including broadcast (shared) gradient slices") {
  // Shapes (a, b): the folded path, the per-batch parallel path, and a and b both broadcast.
  const std::pair<Shape, Shape> cases[] = {{{3, 5, 7, 13}, {13, 9}},    {{8, 33, 65}, {8, 65, 17}},
                                           {{3, 20, 40}, {3, 40, 30}}, {{2, 1, 9, 11}, {3, 11, 6}},
                                           {{1, 70, 50}, {5, 50, 60}}, {{40, 30}, {4, 30, 50}},
                                           // a's one slice serves 3 large products: tile-parallel accumulation
                                           {{1, 128, 256}, {3, 256, 64}}};
  std::uint64_t seed = 500;
  for (const auto& [sa, sb] : cases) {
    CAPTURE(sa); CAPTURE(sb);
    Var<float> a(rand_f(sa, ++seed), true), b(rand_f(sb, ++seed), true);
    Var<double> ad(a.value().cast<double>(), true), bd(b.value().cast<double>(), true);
    Var<float> c = matmul(a, b);
    Var<double> cd = matmul(ad, bd);
    Tensor<float> probe = rand_f(c.shape(), ++seed);
    c.backward(probe);
    cd.backward(probe.cast<double>());
    CHECK(rel_max_diff(c.value().cast<double>(), cd.value()) <= kGemmVsRef);
    CHECK(rel_max_diff(a.grad().cast<double>(), ad.grad()) <= kGemmVsRef);
    CHECK(rel_max_diff(b.grad().cast<double>(), bd.grad()) <= kGemmVsRef);
  }
}

TEST_CASE("float linear and matmul agree across thread counts") {
  Tensor<float> x = rand_f({16, 224}, 601), w = rand_f({1536, 224}, 602), b = rand_f({1536}, 603);
  Tensor<float> y1, y2;
  {
    ThreadCount t(1);
    y1 = linear(Var<float>(x), Var<float>(w), Var<float>(b)).value();
  }
  {
    ThreadCount t(2);
    y2 = linear(Var<float>(x), Var<float>(w), Var<float>(b)).value();
  }
  CHECK(rel_max_diff(y2, y1) <= kThreadCountFloat);
}

TEST_CASE("matmul and linear errors name the op and the shapes") {
  Var<double> a(Tensor<double>::ones({2, 3}), true), b(Tensor<double>::ones({4, 5}), true);
  std::string m = error_message([&] { matmul(a, b); });
  CHECK(m.find("matmul") != std::string::npos);
  CHECK(m.find("inner") != std::string::npos);
  CHECK(m.find("(2, 3)") != std::string::npos);
  CHECK(m.find("(4, 5)") != std::string::npos);

  m = error_message([&] { matmul(Var<double>(Tensor<double>::ones({3})), b); });
  CHECK(m.find("matmul") != std::string::npos);
  CHECK(m.find("(3)") != std::string::npos);

  m = error_message([] {
    matmul(Var<double>(Tensor<double>::ones({2, 2, 3})), Var<double>(Tensor<double>::ones({3, 3, 4})));
  });
  CHECK(m.find("broadcast") != std::string::npos);
  CHECK(m.find("(2, 2, 3)") != std::string::npos);
  CHECK(m.find("(3, 3, 4)") != std::string::npos);

  Var<double> x(Tensor<double>::ones({4, 6})), w(Tensor<double>::ones({5, 7})), bias(Tensor<double>::ones({4}));
  m = error_message([&] { linear(x, w, Var<double>()); });
  CHECK(m.find("linear") != std::string::npos);
  CHECK(m.find("(4, 6)") != std::string::npos);
  CHECK(m.find("(5, 7)") != std::string::npos);
  m = error_message([&] { linear(x, Var<double>(Tensor<double>::ones({5, 6})), bias); });
  CHECK(m.find("linear: bias (4)") != std::string::npos);
}
