// marionette/ops/rotation.hpp: differentiable rotation ops for the dynamics module (spec 5).
//
//   Var<T> R  = rotation_6d_to_matrix(x);     // (..., 6) -> (..., 3, 3), Zhou et al.'s 6D representation
//   Var<T> C  = matmul3x3(A, B);              // (..., 3, 3) x (..., 3, 3), batched, same shapes
//   Var<T> y  = apply3x3(R, v);               // (..., 3, 3) x (..., 3) -> (..., 3)
//   auto  fk  = forward_kinematics(local_rot /*(B,K,3,3)*/, root_pos /*(B,3)*/, offsets /*(B,K,3)*/,
//                                  parents, order);   // fk.global_rot (B,K,3,3), fk.positions (B,K,3)
//
// FK follows spec 5 (and the paper's Eq. 2): R_root = local_root; for k in `order` (root first)
// R_k = R_parent(k) local_k; mu_root = root_pos; mu_k = mu_parent(k) + R_k d_k with the child's OWN
// accumulated rotation. offsets[:, root] is ignored (the root has d = 0) and receives a zero gradient.
// It is two fused ops, fk_global_rotations and fk_positions (positions take the global rotations as an
// input, so gradients reach local_rot through both outputs); both are public for callers that need only one.
// All kernels are the reference ones (kernels/reference/rotation.hpp): they are tiny per item.
#pragma once
#include <string>
#include <vector>

#include "../autograd/tape.hpp"
#include "../kernels/reference/rotation.hpp"

namespace marionette {

template <class T>
struct FkResult {
  Var<T> global_rot;  // (B, K, 3, 3)
  Var<T> positions;   // (B, K, 3)
};

namespace detail {
inline bool ends_with_3x3(const Shape& s) { return s.rank() >= 2 && s[-1] == 3 && s[-2] == 3; }
inline index_t leading_numel(const Shape& s, int drop) {
  index_t n = 1;
  for (int i = 0; i < s.rank() - drop; ++i) n *= s[i];
  return n;
}
inline std::string tree_string(const std::vector<int>& parents, const std::vector<int>& order) {
  std::string s = "parents [";
  for (std::size_t i = 0; i < parents.size(); ++i) s += (i ? ", " : "") + std::to_string(parents[i]);
  s += "], order [";
  for (std::size_t i = 0; i < order.size(); ++i) s += (i ? ", " : "") + std::to_string(order[i]);
  return s + "]";
}
// order must be a permutation of 0..K-1 whose first entry is the root (parents[root] == root or -1) and in
// which every other joint comes after its parent.
inline void check_fk_tree(const char* op, const std::vector<int>& parents, const std::vector<int>& order,
                          index_t K) {
  MARIONETTE_CHECK(index_t(parents.size()) == K && index_t(order.size()) == K && K >= 1, op, ": ",
                   parents.size(), " parents and ", order.size(), " order entries for K = ", K, " joints");
  std::vector<int> pos(std::size_t(K), -1);
  for (std::size_t t = 0; t < order.size(); ++t) {
    const int k = order[t];
    MARIONETTE_CHECK(k >= 0 && k < K && pos[std::size_t(k)] < 0, op, ": order is not a permutation of 0..", K - 1,
                     " (", tree_string(parents, order), ")");
    pos[std::size_t(k)] = int(t);
  }
  const int root = order[0];
  MARIONETTE_CHECK(parents[std::size_t(root)] == root || parents[std::size_t(root)] == -1, op, ": order[0] = ", root,
                   " is not a root (its parent must be itself or -1; ", tree_string(parents, order), ")");
  for (std::size_t t = 1; t < order.size(); ++t) {
    const int k = order[t], p = parents[std::size_t(k)];
    MARIONETTE_CHECK(p >= 0 && p < K && p != k && pos[std::size_t(p)] < int(t), op, ": joint ", k, " (parent ", p,
                     ") must come after its parent in the order (", tree_string(parents, order), ")");
  }
}
}  // namespace detail

// x (..., 6): a = x[..., 0:3], b = x[..., 3:6] -> R (..., 3, 3) with columns x = a/|a|, y = z × x,
// z = (x × b)/|x × b| (norms with + 1e-10, as the authors' code). Degenerate when a = 0 or b ∥ a.
template <class T>
Var<T> rotation_6d_to_matrix(const Var<T>& x) {
  MARIONETTE_CHECK(x.defined() && x.rank() >= 1 && x.shape()[-1] == 6 && x.rank() < kMaxRank,
                   "rotation_6d_to_matrix: input must be (..., 6) with rank < ", kMaxRank, ", got ",
                   x.defined() ? x.shape().to_string() : std::string("undefined"));
  std::vector<index_t> dims = x.shape().vec();
  dims.back() = 3;
  dims.push_back(3);
  const index_t items = detail::leading_numel(x.shape(), 1);
  const T eps = T(1e-10);
  Tensor<T> out{Shape(dims)};
  kernels::reference::rotation_6d_forward<T>(out.data(), x.value().data(), eps, items);
  return make_result<T>(std::move(out), "rotation_6d_to_matrix", {x}, [x, eps, items](const Tensor<T>& dout) {
    kernels::reference::rotation_6d_backward<T>(x.grad_buffer().data(), dout.data(), x.value().data(), eps, items);
  });
}

// C = A B per item; A, B (..., 3, 3) of the same shape.
template <class T>
Var<T> matmul3x3(const Var<T>& a, const Var<T>& b) {
  MARIONETTE_CHECK(a.defined() && b.defined(), "matmul3x3: undefined input");
  MARIONETTE_CHECK(detail::ends_with_3x3(a.shape()) && a.shape() == b.shape(),
                   "matmul3x3: inputs must both be (..., 3, 3) of the same shape, got ", a.shape(), " and ", b.shape());
  const index_t items = detail::leading_numel(a.shape(), 2);
  Tensor<T> out(a.shape());
  kernels::reference::matmul3x3_forward<T>(out.data(), a.value().data(), b.value().data(), items);
  return make_result<T>(std::move(out), "matmul3x3", {a, b}, [a, b, items](const Tensor<T>& dout) {
    kernels::reference::matmul3x3_backward<T>(needs_grad(a) ? a.grad_buffer().data() : nullptr,
                                              needs_grad(b) ? b.grad_buffer().data() : nullptr, dout.data(),
                                              a.value().data(), b.value().data(), items);
  });
}

// y = R v per item; R (..., 3, 3), v (..., 3) with the same leading dimensions.
template <class T>
Var<T> apply3x3(const Var<T>& R, const Var<T>& v) {
  MARIONETTE_CHECK(R.defined() && v.defined(), "apply3x3: undefined input");
  bool ok = detail::ends_with_3x3(R.shape()) && v.rank() == R.rank() - 1 && v.shape()[-1] == 3;
  for (int i = 0; ok && i < v.rank() - 1; ++i) ok = v.shape()[i] == R.shape()[i];
  MARIONETTE_CHECK(ok, "apply3x3: R must be (..., 3, 3) and v (..., 3) with the same leading dimensions, got ",
                   R.shape(), " and ", v.shape());
  const index_t items = detail::leading_numel(v.shape(), 1);
  Tensor<T> out(v.shape());
  kernels::reference::apply3x3_forward<T>(out.data(), R.value().data(), v.value().data(), items);
  return make_result<T>(std::move(out), "apply3x3", {R, v}, [R, v, items](const Tensor<T>& dout) {
    kernels::reference::apply3x3_backward<T>(needs_grad(R) ? R.grad_buffer().data() : nullptr,
                                             needs_grad(v) ? v.grad_buffer().data() : nullptr, dout.data(),
                                             R.value().data(), v.value().data(), items);
  });
}

// local_rot (B, K, 3, 3) -> global rotations (B, K, 3, 3) along the tree.
template <class T>
Var<T> fk_global_rotations(const Var<T>& local_rot, const std::vector<int>& parents, const std::vector<int>& order) {
  MARIONETTE_CHECK(local_rot.defined() && local_rot.rank() == 4 && detail::ends_with_3x3(local_rot.shape()),
                   "fk_global_rotations: local_rot must be (B, K, 3, 3), got ",
                   local_rot.defined() ? local_rot.shape().to_string() : std::string("undefined"));
  const kernels::reference::FkShape s{local_rot.dim(0), local_rot.dim(1)};
  detail::check_fk_tree("fk_global_rotations", parents, order, s.K);
  Tensor<T> G(local_rot.shape());
  kernels::reference::fk_rotations_forward<T>(G.data(), local_rot.value().data(), parents, order, s);
  Tensor<T> G_saved = G;  // shares the buffer
  return make_result<T>(std::move(G), "fk_global_rotations", {local_rot},
                        [local_rot, G_saved, parents, order, s](const Tensor<T>& dG) {
                          kernels::reference::fk_rotations_backward<T>(local_rot.grad_buffer().data(), dG.data(),
                                                                       G_saved.data(), local_rot.value().data(),
                                                                       parents, order, s);
                        });
}

// Joint positions (B, K, 3) from global rotations (B, K, 3, 3), the root position (B, 3) and the bone
// offsets (B, K, 3) in each joint's own frame.
template <class T>
Var<T> fk_positions(const Var<T>& global_rot, const Var<T>& root_pos, const Var<T>& offsets,
                    const std::vector<int>& parents, const std::vector<int>& order) {
  MARIONETTE_CHECK(global_rot.defined() && root_pos.defined() && offsets.defined(), "fk_positions: undefined input");
  const Shape &gs = global_rot.shape(), &rs = root_pos.shape(), &os = offsets.shape();
  MARIONETTE_CHECK(gs.rank() == 4 && detail::ends_with_3x3(gs) && rs.rank() == 2 && rs[0] == gs[0] && rs[1] == 3 &&
                       os.rank() == 3 && os[0] == gs[0] && os[1] == gs[1] && os[2] == 3,
                   "fk_positions: expected rotations (B, K, 3, 3), root_pos (B, 3), offsets (B, K, 3), got ", gs, ", ",
                   rs, ", ", os);
  const kernels::reference::FkShape s{gs[0], gs[1]};
  detail::check_fk_tree("fk_positions", parents, order, s.K);
  Tensor<T> P({s.B, s.K, 3});
  kernels::reference::fk_positions_forward<T>(P.data(), global_rot.value().data(), root_pos.value().data(),
                                              offsets.value().data(), parents, order, s);
  return make_result<T>(std::move(P), "fk_positions", {global_rot, root_pos, offsets},
                        [global_rot, root_pos, offsets, parents, order, s](const Tensor<T>& dP) {
                          kernels::reference::fk_positions_backward<T>(
                              needs_grad(global_rot) ? global_rot.grad_buffer().data() : nullptr,
                              needs_grad(root_pos) ? root_pos.grad_buffer().data() : nullptr,
                              needs_grad(offsets) ? offsets.grad_buffer().data() : nullptr, dP.data(),
                              global_rot.value().data(), offsets.value().data(), parents, order, s);
                        });
}

// Spec 5 FK. parents[root] is root or -1; order lists every joint once, root first, parents before children.
template <class T>
FkResult<T> forward_kinematics(const Var<T>& local_rot, const Var<T>& root_pos, const Var<T>& offsets,
                               const std::vector<int>& parents, const std::vector<int>& order) {
  MARIONETTE_CHECK(local_rot.defined() && root_pos.defined() && offsets.defined(),
                   "forward_kinematics: undefined input");
  const Shape &ls = local_rot.shape(), &rs = root_pos.shape(), &os = offsets.shape();
  MARIONETTE_CHECK(ls.rank() == 4 && detail::ends_with_3x3(ls) && rs.rank() == 2 && rs[0] == ls[0] && rs[1] == 3 &&
                       os.rank() == 3 && os[0] == ls[0] && os[1] == ls[1] && os[2] == 3,
                   "forward_kinematics: expected local_rot (B, K, 3, 3), root_pos (B, 3), offsets (B, K, 3), got ",
                   ls, ", ", rs, ", ", os);
  detail::check_fk_tree("forward_kinematics", parents, order, ls[1]);
  FkResult<T> r;
  r.global_rot = fk_global_rotations(local_rot, parents, order);
  r.positions = fk_positions(r.global_rot, root_pos, offsets, parents, order);
  return r;
}

}  // namespace marionette
