// Shape ops: values by hand, gradients in double (negative axes, several ranks), the threaded copy
// paths against index arithmetic on larger tensors, and error messages.
#include <marionette/marionette.hpp>
#include <marionette/ops/shape.hpp>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
Tensor<double> iota_tensor(const Shape& s) {
  Tensor<double> t(s);
  for (index_t i = 0; i < t.numel(); ++i) t[i] = double(i);
  return t;
}

// Multi-index of flat index i in shape s.
std::vector<index_t> unravel(index_t i, const Shape& s) {
  std::vector<index_t> idx(std::size_t(s.rank()));
  for (int d = s.rank() - 1; d >= 0; --d) {
    idx[std::size_t(d)] = i % s[d];
    i /= s[d];
  }
  return idx;
}
index_t ravel(const std::vector<index_t>& idx, const Shape& s) {
  index_t off = 0;
  for (int d = 0; d < s.rank(); ++d) off = off * s[d] + idx[std::size_t(d)];
  return off;
}
}  // namespace

TEST_CASE("reshape shares storage, infers -1, and routes the gradient back") {
  Var<double> x(iota_tensor({2, 3, 4}), true);
  Var<double> y = reshape(x, {4, -1});
  CHECK(y.shape() == Shape{4, 6});
  CHECK(y.value().shares_storage(x.value()));
  CHECK(reshape(x, {-1}).shape() == Shape{24});
  expect_gradcheck([](const auto& in) { return reshape(in[0], {3, 2, -1}); }, {rand_var({2, 3, 4}, 1)});
  expect_gradcheck([](const auto& in) { return reshape(in[0], {6}); }, {rand_var({2, 3}, 2)});
}

TEST_CASE("permute: values, gradients, negative axes, merged runs") {
  Var<double> x(iota_tensor({2, 3, 4}));
  Tensor<double> y = permute(x, {2, 0, 1}).value();
  CHECK(y.shape() == Shape{4, 2, 3});
  for (index_t a = 0; a < 2; ++a)
    for (index_t b = 0; b < 3; ++b)
      for (index_t c = 0; c < 4; ++c) CHECK(y.at({c, a, b}) == x.value().at({a, b, c}));
  CHECK(permute(x, {-1, 0, -2}).value().to_vector() == y.to_vector());
  Var<double> m(iota_tensor({2, 3}));
  CHECK(transpose(m, 0, 1).value().to_vector() == std::vector<double>{0, 3, 1, 4, 2, 5});

  expect_gradcheck([](const auto& in) { return permute(in[0], {2, 0, 1}); }, {rand_var({2, 3, 4}, 3)});
  expect_gradcheck([](const auto& in) { return permute(in[0], {1, 0}); }, {rand_var({5, 3}, 4)});
  // (B, T, C, D, H, W) -> (B, C, T, D, H, W): the last three axes stay one contiguous run.
  expect_gradcheck([](const auto& in) { return permute(in[0], {0, 2, 1, 3, 4, 5}); }, {rand_var({2, 3, 2, 2, 1, 3}, 5)});
  expect_gradcheck([](const auto& in) { return permute(in[0], {0, 1}); }, {rand_var({3, 4}, 6)});
  expect_gradcheck([](const auto& in) { return transpose(in[0], -1, 0); }, {rand_var({2, 3, 4}, 7)});
}

TEST_CASE("permute on a tensor large enough to be split across threads matches index arithmetic") {
  const Shape s{4, 8, 16, 32, 16};
  const std::vector<int> perm{3, 0, 4, 2, 1};
  Rng rng(8);
  Var<float> x(Tensor<float>::uniform(s, rng), true);
  Var<float> y = permute(x, perm);
  const Shape& os = y.shape();
  bool ok = true;
  for (index_t i = 0; i < y.numel() && ok; ++i) {
    std::vector<index_t> oi = unravel(i, os), xi(5);
    for (int j = 0; j < 5; ++j) xi[std::size_t(perm[std::size_t(j)])] = oi[std::size_t(j)];
    ok = y.value()[i] == x.value()[ravel(xi, s)];
  }
  CHECK(ok);
  // Backward is the inverse permutation: with dout = y itself, the gradient is x.
  y.backward(y.value());
  CHECK(max_abs_diff(x.grad(), x.value()) == 0);
}

TEST_CASE("unsqueeze and squeeze") {
  auto x = rand_var({2, 3}, 9);
  CHECK(unsqueeze(x, 0).shape() == Shape{1, 2, 3});
  CHECK(unsqueeze(x, -1).shape() == Shape{2, 3, 1});
  CHECK(unsqueeze(x, 1).shape() == Shape{2, 1, 3});
  CHECK(squeeze(unsqueeze(x, 1), 1).shape() == Shape{2, 3});
  expect_gradcheck([](const auto& in) { return squeeze(unsqueeze(in[0], -2), 1); }, {x});
}

TEST_CASE("concat: values, gradients on every axis, negative axes") {
  Var<double> a(Tensor<double>::from({2, 2}, {1, 2, 3, 4})), b(Tensor<double>::from({2, 1}, {5, 6}));
  CHECK(concat<double>({a, b}, 1).value().to_vector() == std::vector<double>{1, 2, 5, 3, 4, 6});
  CHECK(concat<double>({a, a}, 0).value().to_vector() == std::vector<double>{1, 2, 3, 4, 1, 2, 3, 4});
  CHECK(concat<double>({a, b}, -1).shape() == Shape{2, 3});

  auto x = rand_var({2, 3, 4}, 10), y = rand_var({2, 1, 4}, 11), z = rand_var({2, 2, 4}, 12);
  auto cat1 = [](const auto& in) { return concat<double>({in[0], in[1], in[2]}, 1); };
  expect_gradcheck(cat1, {x, y, z});
  expect_gradcheck([](const auto& in) { return concat<double>({in[0], in[1]}, 0); },
                   {rand_var({2, 3}, 13), rand_var({1, 3}, 14)});
  expect_gradcheck([](const auto& in) { return concat<double>({in[0], in[1]}, -1); },
                   {rand_var({2, 3, 2}, 15), rand_var({2, 3, 5}, 16)});
  // Fan-in from the same Var and an input that needs no gradient.
  expect_gradcheck([](const auto& in) { return concat<double>({in[0], in[1], in[0]}, 0); },
                   {rand_var({2, 3}, 17), rand_var({2, 3}, 18, false)});
}

TEST_CASE("stack: new axis at the front, middle, end, negative") {
  Var<double> a(Tensor<double>::from({2}, {1, 2})), b(Tensor<double>::from({2}, {3, 4}));
  CHECK(stack<double>({a, b}, 0).value().to_vector() == std::vector<double>{1, 2, 3, 4});
  CHECK(stack<double>({a, b}, 1).value().to_vector() == std::vector<double>{1, 3, 2, 4});
  CHECK(stack<double>({a, b}, -1).shape() == Shape{2, 2});
  auto x = rand_var({2, 3}, 19), y = rand_var({2, 3}, 20);
  for (int axis : {0, 1, 2, -1, -3}) {
    CAPTURE(axis);
    expect_gradcheck([axis](const auto& in) { return stack<double>({in[0], in[1]}, axis); }, {x, y});
  }
  CHECK(stack<double>({x, y}, -3).shape() == Shape{2, 2, 3});
}

TEST_CASE("slice: values, gradients, empty and full ranges") {
  Var<double> x(iota_tensor({3, 4}));
  CHECK(slice(x, 1, 1, 3).value().to_vector() == std::vector<double>{1, 2, 5, 6, 9, 10});
  CHECK(slice(x, -2, 2, 3).value().to_vector() == std::vector<double>{8, 9, 10, 11});
  CHECK(slice(x, 0, 1, 1).shape() == Shape{0, 4});
  auto v = rand_var({3, 4, 5}, 21);
  expect_gradcheck([](const auto& in) { return slice(in[0], 1, 1, 3); }, {v});
  expect_gradcheck([](const auto& in) { return slice(in[0], -1, 0, 2); }, {v});
  expect_gradcheck([](const auto& in) { return slice(in[0], 0, 0, 3); }, {v});
  // Two overlapping slices of one Var: their gradients add.
  expect_gradcheck([](const auto& in) { return slice(in[0], 1, 1, 4) - slice(in[0], 1, 0, 3); }, {v});
}

TEST_CASE("index_select: gather with repeats and any order; backward scatter-adds") {
  Var<double> x(iota_tensor({3, 2}), true);
  Var<double> y = index_select(x, 0, {2, 0, 2});
  CHECK(y.value().to_vector() == std::vector<double>{4, 5, 0, 1, 4, 5});
  y.backward(Tensor<double>::ones(y.shape()));
  CHECK(x.grad().to_vector() == std::vector<double>{1, 1, 0, 0, 2, 2});
  auto v = rand_var({2, 5, 3}, 22);
  expect_gradcheck([](const auto& in) { return index_select(in[0], 1, {4, 0, 0, 2}); }, {v});
  expect_gradcheck([](const auto& in) { return index_select(in[0], -1, {1, 1}); }, {v});
  expect_gradcheck([](const auto& in) { return index_select(in[0], 0, {1}); }, {v});
  CHECK(index_select(v, 1, {}).shape() == Shape{2, 0, 3});
}

TEST_CASE("threaded concat / slice / index_select on large tensors match index arithmetic") {
  Rng rng(23);
  Var<float> a(Tensor<float>::uniform({6, 100, 300}, rng), true), b(Tensor<float>::uniform({6, 50, 300}, rng), true);
  Var<float> c = concat<float>({a, b}, 1);
  Var<float> s = slice(c, 1, 90, 110);  // straddles the seam
  Var<float> g = index_select(c, 1, {149, 0, 100, 100});
  bool ok = true;
  for (index_t o = 0; o < 6; ++o)
    for (index_t j = 0; j < 300; ++j) {
      for (index_t k = 0; k < 150; ++k)
        ok = ok && c.value().at({o, k, j}) == (k < 100 ? a.value().at({o, k, j}) : b.value().at({o, k - 100, j}));
      for (index_t k = 0; k < 20; ++k) ok = ok && s.value().at({o, k, j}) == c.value().at({o, 90 + k, j});
      ok = ok && g.value().at({o, 0, j}) == b.value().at({o, 49, j}) && g.value().at({o, 2, j}) == b.value().at({o, 0, j});
    }
  CHECK(ok);
  sum(s).backward();
  double ga = 0, gb = 0;
  for (float v : a.grad()) ga += v;
  for (float v : b.grad()) gb += v;
  CHECK(ga == 6 * 10 * 300);
  CHECK(gb == 6 * 10 * 300);
}

TEST_CASE("shape op errors name the op and the shapes") {
  Var<double> x(Tensor<double>::ones({2, 3}));
  std::string m = error_message([&] { reshape(x, {4, 2}); });
  CHECK(m.find("reshape") != std::string::npos);
  CHECK(m.find("(2, 3)") != std::string::npos);
  CHECK(m.find("(4, 2)") != std::string::npos);
  CHECK(error_message([&] { reshape(x, {-1, -1}); }).find("reshape") != std::string::npos);
  CHECK(error_message([&] { reshape(x, {-2, -3}); }).find("reshape: invalid dimension -2") != std::string::npos);

  m = error_message([&] { permute(x, {0, 0}); });
  CHECK(m.find("permute") != std::string::npos);
  CHECK(m.find("(2, 3)") != std::string::npos);
  CHECK(error_message([&] { permute(x, {0}); }).find("permute: 1 axes given for shape (2, 3)") != std::string::npos);

  Var<double> y(Tensor<double>::ones({2, 3, 1}));
  m = error_message([&] { concat<double>({x, y}, 0); });
  CHECK(m.find("concat: rank mismatch") != std::string::npos);
  CHECK(m.find("(2, 3)") != std::string::npos);
  CHECK(m.find("(2, 3, 1)") != std::string::npos);
  m = error_message([&] { concat<double>({x, Var<double>(Tensor<double>::ones({3, 3}))}, 1); });
  CHECK(m.find("concat") != std::string::npos);
  CHECK(m.find("(3, 3)") != std::string::npos);
  CHECK(error_message([&] { concat<double>({x}, 2); }).find("concat: axis 2 out of range for shape (2, 3)") !=
        std::string::npos);
  CHECK(error_message([&] { concat<double>({}, 0); }).find("concat") != std::string::npos);

  m = error_message([&] { stack<double>({x, y}, 0); });
  CHECK(m.find("stack") != std::string::npos);
  CHECK(m.find("(2, 3, 1)") != std::string::npos);
  CHECK(error_message([&] { stack<double>({x}, 3); }).find("stack: axis 3") != std::string::npos);

  m = error_message([&] { slice(x, 1, 2, 4); });
  CHECK(m.find("slice: range [2, 4) out of range for axis 1 (size 3) of shape (2, 3)") != std::string::npos);
  CHECK(error_message([&] { slice(x, 0, 2, 1); }).find("slice") != std::string::npos);
  CHECK(error_message([&] { slice(x, -3, 0, 1); }).find("slice: axis -3 out of range for shape (2, 3)") !=
        std::string::npos);

  m = error_message([&] { index_select(x, 1, {0, 3}); });
  CHECK(m.find("index_select: index 3 out of range for axis 1 (size 3) of shape (2, 3)") != std::string::npos);
  CHECK(error_message([&] { squeeze(x, 0); }).find("squeeze") != std::string::npos);
}
