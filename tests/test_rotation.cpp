// Rotation ops (spec 5): 6D -> rotation, batched 3x3 products, forward kinematics. Gradients in double
// (probe gradcheck and full Jacobians), known values, orthonormality, a hand-computed chain, errors.
#include <marionette/marionette.hpp>
#include <marionette/ops/rotation.hpp>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {

// Named tolerances of this file.
constexpr double kOrthoFloat = 1e-5;    // R^T R = I, det R = 1 in float
constexpr double kOrthoDouble = 1e-8;   // the authors' + 1e-10 on each norm shrinks columns by 1e-10 / |v|
constexpr double kFkExact = 1e-6;       // hand-computed chain (90 degree rotations, float)

template <class T>
double ortho_tol() {
  return std::is_same_v<T, float> ? kOrthoFloat : kOrthoDouble;
}

// Random 6D inputs away from the degenerate set: |a| and |a/|a| × b| at least 0.3.
Tensor<double> nondegenerate_6d(const Shape& s, std::uint64_t seed) {
  Rng rng(seed);
  Tensor<double> t(s);
  for (index_t it = 0; it < t.numel() / 6; ++it) {
    double* p = t.data() + 6 * it;
    for (;;) {
      for (int q = 0; q < 6; ++q) p[q] = rng.normal();
      const double na = std::sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2]);
      const double c0 = p[1] * p[5] - p[2] * p[4], c1 = p[2] * p[3] - p[0] * p[5], c2 = p[0] * p[4] - p[1] * p[3];
      if (na > 0.3 && std::sqrt(c0 * c0 + c1 * c1 + c2 * c2) / na > 0.3) break;
    }
  }
  return t;
}

template <class T>
double det3(const T* m) {
  return double(m[0]) * (double(m[4]) * m[8] - double(m[5]) * m[7]) -
         double(m[1]) * (double(m[3]) * m[8] - double(m[5]) * m[6]) +
         double(m[2]) * (double(m[3]) * m[7] - double(m[4]) * m[6]);
}

}  // namespace

TEST_CASE("rotation_6d_to_matrix: gradcheck and full Jacobian in double") {
  Var<double> x(nondegenerate_6d({2, 3, 6}, 1), true);
  expect_gradcheck([](const auto& in) { return rotation_6d_to_matrix(in[0]); }, {x});
  Var<double> x1(nondegenerate_6d({3, 6}, 2), true);
  expect_full_jacobian([](const auto& in) { return rotation_6d_to_matrix(in[0]); }, {x1});
}

TEST_CASE("matmul3x3 / apply3x3: gradcheck and full Jacobian in double, batched") {
  auto a = rand_var({2, 3, 3, 3}, 10), b = rand_var({2, 3, 3, 3}, 11), v = rand_var({2, 3, 3}, 12);
  expect_gradcheck([](const auto& in) { return matmul3x3(in[0], in[1]); }, {a, b});
  expect_gradcheck([](const auto& in) { return apply3x3(in[0], in[1]); }, {a, v});
  auto a1 = rand_var({2, 3, 3}, 13), b1 = rand_var({2, 3, 3}, 14), v1 = rand_var({2, 3}, 15);
  expect_full_jacobian([](const auto& in) { return matmul3x3(in[0], in[1]); }, {a1, b1});
  expect_full_jacobian([](const auto& in) { return apply3x3(in[0], in[1]); }, {a1, v1});
  // One input constant.
  auto bc = rand_var({2, 3, 3}, 16, false);
  expect_gradcheck([](const auto& in) { return matmul3x3(in[0], in[1]); }, {a1, bc});
  expect_gradcheck([](const auto& in) { return apply3x3(in[1], in[0]); }, {v1, bc});
}

TEST_CASE("forward_kinematics: gradcheck on a 5-joint tree with a branch and a non-trivial order") {
  // Root 2 with two branches: 2 -> 0 -> 1 and 2 -> 3 -> 4. The order interleaves the branches.
  for (int root_parent : {2, -1}) {
    CAPTURE(root_parent);
    const std::vector<int> parents = {2, 0, root_parent, 2, 3};
    const std::vector<int> order = {2, 3, 0, 4, 1};
    auto L = rand_var({2, 5, 3, 3}, 20), root = rand_var({2, 3}, 21), d = rand_var({2, 5, 3}, 22);
    auto fk_pos = [&](const auto& in) { return forward_kinematics(in[0], in[1], in[2], parents, order).positions; };
    auto fk_rot = [&](const auto& in) { return forward_kinematics(in[0], in[1], in[2], parents, order).global_rot; };
    auto fk_both = [&](const auto& in) {
      auto r = forward_kinematics(in[0], in[1], in[2], parents, order);
      return add(sum(r.positions), scale(sum(square(r.global_rot)), 0.5));
    };
    expect_gradcheck(fk_pos, {L, root, d});
    expect_gradcheck(fk_rot, {L, root, d});
    expect_gradcheck(fk_both, {L, root, d});
    // Rotations from 6D parameters, as the model composes them.
    Var<double> x(nondegenerate_6d({2, 5, 6}, 23), true);
    expect_gradcheck(
        [&](const auto& in) { return forward_kinematics(rotation_6d_to_matrix(in[0]), in[1], in[2], parents, order).positions; },
        {x, root, d});
  }
  // The root's offset is unused: its gradient is exactly zero.
  const std::vector<int> parents = {2, 0, 2, 2, 3}, order = {2, 3, 0, 4, 1};
  auto L = rand_var({1, 5, 3, 3}, 30), root = rand_var({1, 3}, 31), d = rand_var({1, 5, 3}, 32);
  sum(forward_kinematics(L, root, d, parents, order).positions).backward();
  for (int r = 0; r < 3; ++r) CHECK(d.grad().at({0, 2, r}) == 0.0);
}

TEST_CASE_TEMPLATE("rotation_6d_to_matrix: identity columns give I; outputs are rotations", T, float, double) {
  Var<T> e(Tensor<T>::from({1, 6}, {T(1), T(0), T(0), T(0), T(1), T(0)}));
  Tensor<T> R = rotation_6d_to_matrix(e).value();
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) CHECK(std::abs(double(R.at({0, r, c})) - (r == c ? 1.0 : 0.0)) <= ortho_tol<T>());
  // Scaled, non-orthogonal versions of the same two columns give I as well.
  Var<T> e2(Tensor<T>::from({1, 6}, {T(3), T(0), T(0), T(0.5), T(2), T(0)}));
  CHECK(max_abs_diff(rotation_6d_to_matrix(e2).value(), R) <= ortho_tol<T>());

  Var<T> x(nondegenerate_6d({4, 2, 6}, 40).cast<T>());
  Tensor<T> Rs = rotation_6d_to_matrix(x).value();
  CHECK(Rs.shape() == Shape{4, 2, 3, 3});
  for (index_t it = 0; it < 8; ++it) {
    const T* m = Rs.data() + 9 * it;
    for (int p = 0; p < 3; ++p)
      for (int q = 0; q < 3; ++q) {
        double s = 0;  // (R^T R)[p][q] = <column p, column q>
        for (int r = 0; r < 3; ++r) s += double(m[3 * r + p]) * double(m[3 * r + q]);
        CHECK(std::abs(s - (p == q ? 1.0 : 0.0)) <= ortho_tol<T>());
      }
    CHECK(std::abs(det3(m) - 1.0) <= ortho_tol<T>());
    // The first column is a/|a|, and the first two columns span the plane of a and b.
    const T* in = x.value().data() + 6 * it;
    const double na = std::sqrt(double(in[0]) * in[0] + double(in[1]) * in[1] + double(in[2]) * in[2]);
    for (int r = 0; r < 3; ++r) CHECK(std::abs(double(m[3 * r]) - in[r] / na) <= ortho_tol<T>());
    double bz = 0;
    for (int r = 0; r < 3; ++r) bz += double(in[3 + r]) * double(m[3 * r + 2]);
    CHECK(std::abs(bz) <= ortho_tol<T>() * 10);
  }
  // Round trip: the first two columns of a rotation give the rotation back.
  Tensor<T> cols({8, 6});
  for (index_t it = 0; it < 8; ++it)
    for (int r = 0; r < 3; ++r) {
      cols[6 * it + r] = Rs[9 * it + 3 * r + 0];
      cols[6 * it + 3 + r] = Rs[9 * it + 3 * r + 1];
    }
  CHECK(max_abs_diff(rotation_6d_to_matrix(Var<T>(cols)).value(), Rs.reshape(Shape{8, 3, 3})) <= ortho_tol<T>() * 10);
}

TEST_CASE_TEMPLATE("forward_kinematics: a hand-computed 3-link chain of 90 degree rotations", T, float, double) {
  // Rz(90) maps x -> y; Rx(90) maps y -> z.
  const std::vector<T> Rz90 = {0, -1, 0, 1, 0, 0, 0, 0, 1}, Rx90 = {1, 0, 0, 0, 0, -1, 0, 1, 0};
  std::vector<T> L;
  for (const auto* m : {&Rz90, &Rx90, &Rz90}) L.insert(L.end(), m->begin(), m->end());
  Var<T> local(Tensor<T>::from({1, 3, 3, 3}, L));
  Var<T> root(Tensor<T>::from({1, 3}, {T(1), T(2), T(3)}));
  // The root's offset (5, 5, 5) must be ignored.
  Var<T> d(Tensor<T>::from({1, 3, 3}, {T(5), T(5), T(5), T(0), T(1), T(0), T(0), T(1), T(0)}));
  auto fk = forward_kinematics(local, root, d, {-1, 0, 1}, {0, 1, 2});
  // G0 = Rz90; G1 = Rz90 Rx90 = [[0,0,1],[1,0,0],[0,1,0]]; G2 = G1 Rz90 = [[0,0,1],[0,-1,0],[1,0,0]].
  const std::vector<T> G = {0, -1, 0, 1, 0, 0, 0, 0, 1,   //
                            0, 0, 1, 1, 0, 0, 0, 1, 0,    //
                            0, 0, 1, 0, -1, 0, 1, 0, 0};
  CHECK(max_abs_diff(fk.global_rot.value(), Tensor<T>::from({1, 3, 3, 3}, G)) <= kFkExact);
  // P0 = (1,2,3); P1 = P0 + G1 (0,1,0) = (1,2,4); P2 = P1 + G2 (0,1,0) = (1,1,4).
  const std::vector<T> P = {1, 2, 3, 1, 2, 4, 1, 1, 4};
  CHECK(max_abs_diff(fk.positions.value(), Tensor<T>::from({1, 3, 3}, P)) <= kFkExact);
  // The same chain with the joints relabelled (root 2, then 0, then 1) gives the same positions.
  std::vector<T> L2(27), d2(9);
  const int relabel[3] = {2, 0, 1};  // old joint -> new index
  for (int k = 0; k < 3; ++k)
    for (int q = 0; q < 9; ++q) L2[std::size_t(9 * relabel[k] + q)] = L[std::size_t(9 * k + q)];
  for (int k = 0; k < 3; ++k)
    for (int q = 0; q < 3; ++q) d2[std::size_t(3 * relabel[k] + q)] = d.value()[3 * k + q];
  auto fk2 = forward_kinematics(Var<T>(Tensor<T>::from({1, 3, 3, 3}, L2)), root, Var<T>(Tensor<T>::from({1, 3, 3}, d2)),
                                {2, 0, 2}, {2, 0, 1});
  for (int k = 0; k < 3; ++k)
    for (int q = 0; q < 3; ++q)
      CHECK(std::abs(double(fk2.positions.value()[3 * relabel[k] + q]) - double(P[std::size_t(3 * k + q)])) <= kFkExact);
}

TEST_CASE("rotation ops: errors name the op and the shapes") {
  Var<float> x(Tensor<float>::zeros({4, 5}));
  std::string e = error_message([&] { rotation_6d_to_matrix(x); });
  CHECK(e.find("rotation_6d_to_matrix") != std::string::npos);
  CHECK(e.find("(4, 5)") != std::string::npos);
  Var<float> a(Tensor<float>::zeros({2, 3, 3})), b(Tensor<float>::zeros({3, 3, 3})), v(Tensor<float>::zeros({3, 3}));
  e = error_message([&] { matmul3x3(a, b); });
  CHECK(e.find("matmul3x3") != std::string::npos);
  CHECK(e.find("(2, 3, 3)") != std::string::npos);
  CHECK(e.find("(3, 3, 3)") != std::string::npos);
  e = error_message([&] { apply3x3(a, v); });
  CHECK(e.find("apply3x3") != std::string::npos);
  CHECK(e.find("(3, 3)") != std::string::npos);

  Var<float> L(Tensor<float>::zeros({2, 3, 3, 3})), root(Tensor<float>::zeros({2, 3})), d(Tensor<float>::zeros({2, 3, 3}));
  Var<float> d_bad(Tensor<float>::zeros({2, 4, 3}));
  e = error_message([&] { forward_kinematics(L, root, d_bad, {-1, 0, 1}, {0, 1, 2}); });
  CHECK(e.find("forward_kinematics") != std::string::npos);
  CHECK(e.find("(2, 4, 3)") != std::string::npos);
  // A child before its parent, a non-root first, a non-permutation, a wrong joint count.
  CHECK(error_message([&] { forward_kinematics(L, root, d, {-1, 0, 1}, {0, 2, 1}); }).find("after its parent") !=
        std::string::npos);
  CHECK(error_message([&] { forward_kinematics(L, root, d, {-1, 0, 1}, {1, 0, 2}); }).find("not a root") !=
        std::string::npos);
  CHECK(error_message([&] { forward_kinematics(L, root, d, {-1, 0, 1}, {0, 1, 1}); }).find("permutation") !=
        std::string::npos);
  CHECK(error_message([&] { forward_kinematics(L, root, d, {-1, 0}, {0, 1}); }).find("K = 3") != std::string::npos);
}
