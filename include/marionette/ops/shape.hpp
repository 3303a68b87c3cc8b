// marionette/ops/shape.hpp: ops that move data without arithmetic.
//
//   reshape        shares the buffer (no copy); backward reshapes the gradient back
//   permute        writes a contiguous result (every Tensor is contiguous, see core/tensor.hpp)
//   transpose      permute of two axes
//   unsqueeze, squeeze   insert / remove a size-1 axis (reshape)
//   concat, stack  join along an existing / a new axis
//   slice          [begin, end) along one axis, step 1
//   index_select   gather along one axis; backward scatter-adds (repeated indices accumulate)
//
// Everything is a copy of contiguous runs: around an axis a tensor is (outer, n, inner) with inner
// contiguous, so concat/slice/stack/index_select move runs of inner (or n·inner) elements per outer
// row, and outer rows are split across threads for large tensors. Backward passes ADD into the input
// gradients, like every op.
#pragma once
#include <algorithm>
#include <numeric>
#include <vector>

#include "../autograd/tape.hpp"
#include "../core/parallel.hpp"

namespace marionette {

namespace detail {

// Elements per thread chunk below which a copy runs on one thread (a fork/join costs a few us).
constexpr index_t kShapeCopyGrain = index_t(1) << 15;

// (outer, n, inner) around axis `ax` of `s`.
inline void outer_n_inner(const Shape& s, int ax, index_t& outer, index_t& n, index_t& inner) {
  outer = 1;
  inner = 1;
  for (int i = 0; i < ax; ++i) outer *= s[i];
  for (int i = ax + 1; i < s.rank(); ++i) inner *= s[i];
  n = s[ax];
}

// Axis `axis` (negative from the end) of a rank-r tensor, with an error naming the op and the shape.
inline int op_axis(const char* op, int axis, const Shape& s) {
  MARIONETTE_CHECK(axis >= -s.rank() && axis < s.rank(), op, ": axis ", axis, " out of range for shape ", s);
  return axis < 0 ? axis + s.rank() : axis;
}

// Rows [0, rows) split across threads when there is enough data; fn(row_begin, row_end).
template <class F>
void for_rows(index_t rows, index_t row_len, const F& fn) {
  parallel_for(0, rows, std::max<index_t>(1, kShapeCopyGrain / std::max<index_t>(1, row_len)), fn);
}

template <class T>
void copy_or_add(T* dst, const T* src, index_t n, bool add) {
  if (add)
    for (index_t i = 0; i < n; ++i) dst[i] += src[i];
  else
    std::copy(src, src + n, dst);
}

// dst (+)= src permuted: dst's axis j is src's axis perm[j]. Output axes that stay adjacent in src are
// merged first, so e.g. (B, T, C, D, H, W) -> (B, C, T, D, H, W) copies runs of D·H·W.
template <class T>
void permute_copy(T* dst, const T* src, const Shape& src_shape, const std::vector<int>& perm, bool add) {
  const auto ss = src_shape.strides();
  std::vector<index_t> dim, st;  // merged output dims and their strides in src
  for (std::size_t j = 0; j < perm.size(); ++j) {
    const index_t d = src_shape[perm[j]], s = ss[perm[j]];
    if (d == 1) continue;
    if (!dim.empty() && st.back() == s * d) {
      dim.back() *= d;
      st.back() = s;
    } else {
      dim.push_back(d);
      st.push_back(s);
    }
  }
  const index_t total = src_shape.numel();
  if (total == 0) return;
  if (dim.empty()) {  // a single element
    copy_or_add(dst, src, 1, add);
    return;
  }
  const int r = int(dim.size());
  const index_t last = dim.back(), lst = st.back(), rows = total / last;
  for_rows(rows, last, [&](index_t b, index_t e) {
    std::vector<index_t> idx(std::size_t(r), 0);
    index_t off = 0, rem = b;
    for (int j = r - 2; j >= 0; --j) {
      idx[j] = rem % dim[j];
      rem /= dim[j];
      off += idx[j] * st[j];
    }
    for (index_t row = b; row < e; ++row) {
      T* d = dst + row * last;
      const T* s = src + off;
      if (lst == 1) copy_or_add(d, s, last, add);
      else if (add)
        for (index_t i = 0; i < last; ++i) d[i] += s[i * lst];
      else
        for (index_t i = 0; i < last; ++i) d[i] = s[i * lst];
      for (int j = r - 2; j >= 0; --j) {  // odometer over the outer output axes
        off += st[j];
        if (++idx[j] < dim[j]) break;
        off -= st[j] * dim[j];
        idx[j] = 0;
      }
    }
  });
}

// Joins xs along rows: per outer row, input i contributes a run of lens[i] elements, in order.
// Used by concat (lens[i] = n_i · inner) and stack (lens[i] = inner).
template <class T>
Var<T> join_rows(const char* op, const std::vector<Var<T>>& xs, index_t outer, const std::vector<index_t>& lens,
                 const Shape& out_shape) {
  std::vector<index_t> offs(lens.size(), 0);
  for (std::size_t i = 1; i < lens.size(); ++i) offs[i] = offs[i - 1] + lens[i - 1];
  const index_t row = offs.back() + lens.back();
  Tensor<T> out(out_shape);
  {
    T* od = out.data();
    for_rows(outer, row, [&](index_t b, index_t e) {
      for (index_t o = b; o < e; ++o)
        for (std::size_t i = 0; i < xs.size(); ++i)
          copy_or_add(od + o * row + offs[i], xs[i].value().data() + o * lens[i], lens[i], false);
    });
  }
  return make_result_list<T>(std::move(out), op, xs, [xs, outer, lens, offs, row](const Tensor<T>& dout) {
    const T* gd = dout.data();
    std::vector<T*> g(xs.size(), nullptr);
    for (std::size_t i = 0; i < xs.size(); ++i)
      if (needs_grad(xs[i])) g[i] = xs[i].grad_buffer().data();
    for_rows(outer, row, [&](index_t b, index_t e) {
      for (index_t o = b; o < e; ++o)
        for (std::size_t i = 0; i < xs.size(); ++i)
          if (g[i]) copy_or_add(g[i] + o * lens[i], gd + o * row + offs[i], lens[i], true);
    });
  });
}

}  // namespace detail

// Same data, new shape; one dimension may be -1 (inferred). The result shares x's buffer.
template <class T>
Var<T> reshape(const Var<T>& x, std::vector<index_t> dims) {
  for (index_t d : dims)
    MARIONETTE_CHECK(d >= -1, "reshape: invalid dimension ", d, " in the new shape for ", x.shape());
  const Shape in = x.shape();
  Tensor<T> out = x.value().reshape(std::move(dims));  // checks the element count, names both shapes
  return make_result<T>(std::move(out), "reshape", {x}, [x, in](const Tensor<T>& dout) {
    x.grad_buffer().add_(dout.reshape(in));
  });
}

// Axis j of the result is axis perm[j] of x (negative axes allowed). The result is a new contiguous tensor.
template <class T>
Var<T> permute(const Var<T>& x, std::vector<int> perm) {
  const Shape& xs = x.shape();
  const int r = xs.rank();
  MARIONETTE_CHECK(int(perm.size()) == r, "permute: ", perm.size(), " axes given for shape ", xs);
  std::vector<bool> used(std::size_t(r), false);
  std::vector<index_t> od(static_cast<std::size_t>(r));
  for (int j = 0; j < r; ++j) {
    const int p = perm[j];
    MARIONETTE_CHECK(p >= -r && p < r && !used[std::size_t(p < 0 ? p + r : p)], "permute: axis list is not a ",
                     "permutation of the ", r, " axes of shape ", xs);
    perm[j] = p < 0 ? p + r : p;
    used[std::size_t(perm[j])] = true;
    od[j] = xs[perm[j]];
  }
  Tensor<T> out{Shape(od)};
  detail::permute_copy(out.data(), x.value().data(), xs, perm, false);
  std::vector<int> inv(static_cast<std::size_t>(r));
  for (int j = 0; j < r; ++j) inv[std::size_t(perm[j])] = j;
  const Shape os = out.shape();
  return make_result<T>(std::move(out), "permute", {x}, [x, inv, os](const Tensor<T>& dout) {
    detail::permute_copy(x.grad_buffer().data(), dout.data(), os, inv, true);
  });
}

// Swaps axes a and b.
template <class T>
Var<T> transpose(const Var<T>& x, int a, int b) {
  const int r = x.rank();
  const int aa = detail::op_axis("transpose", a, x.shape()), bb = detail::op_axis("transpose", b, x.shape());
  std::vector<int> perm(static_cast<std::size_t>(r));
  std::iota(perm.begin(), perm.end(), 0);
  std::swap(perm[std::size_t(aa)], perm[std::size_t(bb)]);
  return permute(x, perm);
}

// Inserts a size-1 axis at position `axis` of the result (-1 appends), as torch.unsqueeze.
template <class T>
Var<T> unsqueeze(const Var<T>& x, int axis) {
  const int r = x.rank();
  MARIONETTE_CHECK(axis >= -(r + 1) && axis <= r, "unsqueeze: axis ", axis, " out of range for shape ", x.shape());
  std::vector<index_t> d = x.shape().vec();
  d.insert(d.begin() + (axis < 0 ? axis + r + 1 : axis), 1);
  return reshape(x, d);
}

// Removes axis `axis`, which must have size 1.
template <class T>
Var<T> squeeze(const Var<T>& x, int axis) {
  const int ax = detail::op_axis("squeeze", axis, x.shape());
  MARIONETTE_CHECK(x.dim(ax) == 1, "squeeze: axis ", axis, " of shape ", x.shape(), " has size ", x.dim(ax), ", not 1");
  std::vector<index_t> d = x.shape().vec();
  d.erase(d.begin() + ax);
  return reshape(x, d);
}

// Joins xs along an existing axis; all other dimensions must agree.
template <class T>
Var<T> concat(const std::vector<Var<T>>& xs, int axis) {
  MARIONETTE_CHECK(!xs.empty(), "concat: no inputs");
  const Shape& s0 = xs[0].shape();
  MARIONETTE_CHECK(s0.rank() >= 1, "concat: inputs must have rank >= 1, input 0 has shape ", s0);
  const int ax = detail::op_axis("concat", axis, s0);
  std::vector<index_t> lens(xs.size());
  std::vector<index_t> od = s0.vec();
  od[ax] = 0;
  index_t outer = 1, n = 0, inner = 1;
  detail::outer_n_inner(s0, ax, outer, n, inner);
  for (std::size_t i = 0; i < xs.size(); ++i) {
    const Shape& si = xs[i].shape();
    MARIONETTE_CHECK(si.rank() == s0.rank(), "concat: rank mismatch: input 0 has shape ", s0, " but input ", i,
                     " has shape ", si);
    for (int d = 0; d < s0.rank(); ++d)
      MARIONETTE_CHECK(d == ax || si[d] == s0[d], "concat: input ", i, " has shape ", si, ", which differs from input 0 ",
                       s0, " outside axis ", axis);
    lens[i] = si[ax] * inner;
    od[ax] += si[ax];
  }
  return detail::join_rows<T>("concat", xs, outer, lens, Shape(od));
}

// Joins same-shaped xs along a new axis at position `axis` of the result (negative from the end).
template <class T>
Var<T> stack(const std::vector<Var<T>>& xs, int axis) {
  MARIONETTE_CHECK(!xs.empty(), "stack: no inputs");
  const Shape& s0 = xs[0].shape();
  const int r = s0.rank();
  MARIONETTE_CHECK(axis >= -(r + 1) && axis <= r, "stack: axis ", axis, " out of range for inputs of shape ", s0);
  const int ax = axis < 0 ? axis + r + 1 : axis;
  for (std::size_t i = 1; i < xs.size(); ++i)
    MARIONETTE_CHECK(xs[i].shape() == s0, "stack: input ", i, " has shape ", xs[i].shape(), " but input 0 has shape ",
                     s0);
  index_t outer = 1, inner = 1;
  for (int d = 0; d < ax; ++d) outer *= s0[d];
  for (int d = ax; d < r; ++d) inner *= s0[d];
  std::vector<index_t> od = s0.vec();
  od.insert(od.begin() + ax, index_t(xs.size()));
  return detail::join_rows<T>("stack", xs, outer, std::vector<index_t>(xs.size(), inner), Shape(od));
}

// Elements [begin, end) of axis `axis` (negative from the end); 0 <= begin <= end <= size of the axis.
template <class T>
Var<T> slice(const Var<T>& x, int axis, index_t begin, index_t end) {
  const Shape& xs = x.shape();
  const int ax = detail::op_axis("slice", axis, xs);
  MARIONETTE_CHECK(0 <= begin && begin <= end && end <= xs[ax], "slice: range [", begin, ", ", end,
                   ") out of range for axis ", axis, " (size ", xs[ax], ") of shape ", xs);
  index_t outer, n, inner;
  detail::outer_n_inner(xs, ax, outer, n, inner);
  const index_t len = (end - begin) * inner, src_row = n * inner, off = begin * inner;
  std::vector<index_t> od = xs.vec();
  od[ax] = end - begin;
  Tensor<T> out{Shape(od)};
  {
    const T* xd = x.value().data();
    T* yd = out.data();
    detail::for_rows(outer, len, [&](index_t b, index_t e) {
      for (index_t o = b; o < e; ++o) detail::copy_or_add(yd + o * len, xd + o * src_row + off, len, false);
    });
  }
  return make_result<T>(std::move(out), "slice", {x}, [x, outer, len, src_row, off](const Tensor<T>& dout) {
    T* g = x.grad_buffer().data();
    const T* gd = dout.data();
    detail::for_rows(outer, len, [&](index_t b, index_t e) {
      for (index_t o = b; o < e; ++o) detail::copy_or_add(g + o * src_row + off, gd + o * len, len, true);
    });
  });
}

// Gathers the entries idx of axis `axis`: result axis size idx.size(), result[..., j, ...] = x[..., idx[j], ...].
// Indices may repeat (their gradients add up) and appear in any order.
template <class T>
Var<T> index_select(const Var<T>& x, int axis, const std::vector<index_t>& idx) {
  const Shape& xs = x.shape();
  const int ax = detail::op_axis("index_select", axis, xs);
  for (index_t v : idx)
    MARIONETTE_CHECK(v >= 0 && v < xs[ax], "index_select: index ", v, " out of range for axis ", axis, " (size ",
                     xs[ax], ") of shape ", xs);
  index_t outer, n, inner;
  detail::outer_n_inner(xs, ax, outer, n, inner);
  const index_t m = index_t(idx.size());
  std::vector<index_t> od = xs.vec();
  od[ax] = m;
  Tensor<T> out{Shape(od)};
  {
    const T* xd = x.value().data();
    T* yd = out.data();
    detail::for_rows(outer, m * inner, [&](index_t b, index_t e) {
      for (index_t o = b; o < e; ++o)
        for (index_t j = 0; j < m; ++j)
          detail::copy_or_add(yd + (o * m + j) * inner, xd + (o * n + idx[j]) * inner, inner, false);
    });
  }
  return make_result<T>(std::move(out), "index_select", {x}, [x, idx, outer, n, m, inner](const Tensor<T>& dout) {
    T* g = x.grad_buffer().data();
    const T* gd = dout.data();
    // Threads own disjoint outer rows, so repeated indices accumulate without races.
    detail::for_rows(outer, m * inner, [&](index_t b, index_t e) {
      for (index_t o = b; o < e; ++o)
        for (index_t j = 0; j < m; ++j)
          detail::copy_or_add(g + (o * n + idx[j]) * inner, gd + (o * m + j) * inner, inner, true);
    });
  });
}

}  // namespace marionette
