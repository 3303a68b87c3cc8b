// marionette/kernels/reference/rotation.hpp: rotation kernels for the dynamics module (spec 5): the 6D
// rotation representation (Zhou et al. 2019, as in the authors' geo_utils), batched 3x3 products, and
// forward kinematics over a joint tree. Plain loops; backward kernels ADD into input gradients and
// accept null for a gradient nobody needs. These are small (9-27 flops per item), so float and double
// share them; there is no separate fast version.
//
// Matrices are row-major 3x3 blocks: M[r][c] = M[3 r + c].
#pragma once
#include <cmath>
#include <vector>

#include "../../config.hpp"

namespace marionette::kernels::reference {

namespace rot_detail {
template <class T>
void cross(T* o, const T* u, const T* v) {
  o[0] = u[1] * v[2] - u[2] * v[1];
  o[1] = u[2] * v[0] - u[0] * v[2];
  o[2] = u[0] * v[1] - u[1] * v[0];
}
template <class T>
T dot(const T* u, const T* v) {
  return u[0] * v[0] + u[1] * v[1] + u[2] * v[2];
}
// o = v / (|v| + eps), as geo_utils.normalize_vector (eps added to the norm, not under the root).
template <class T>
T normalize(T* o, const T* v, T eps) {
  const T n = std::sqrt(dot(v, v));
  for (int r = 0; r < 3; ++r) o[r] = v[r] / (n + eps);
  return n;
}
// gv += J^T go for o = v / (|v| + eps):  J = I / (n + eps) - v v^T / ((n + eps)^2 n).
template <class T>
void normalize_backward(T* gv, const T* go, const T* v, T n, T eps) {
  const T inv = T(1) / (n + eps);
  const T k = n > T(0) ? dot(v, go) * inv * inv / n : T(0);
  for (int r = 0; r < 3; ++r) gv[r] += go[r] * inv - v[r] * k;
}
}  // namespace rot_detail

// ---- 6D -> rotation ---------------------------------------------------------------------------------
// x = a/|a|, z = (x × b)/|x × b|, y = z × x, R = [x | y | z] (columns), a = in[0:3], b = in[3:6].
// R  (items, 3, 3)
// in (items, 6)
template <class T>
void rotation_6d_forward(T* R, const T* in, T eps, index_t items) {
  using namespace rot_detail;
  for (index_t it = 0; it < items; ++it) {
    const T *a = in + 6 * it, *b = a + 3;
    T x[3], w[3], z[3], y[3];
    normalize(x, a, eps);
    cross(w, x, b);
    normalize(z, w, eps);
    cross(y, z, x);
    T* o = R + 9 * it;
    for (int r = 0; r < 3; ++r) {
      o[3 * r + 0] = x[r];
      o[3 * r + 1] = y[r];
      o[3 * r + 2] = z[r];
    }
  }
}

// din (items, 6) +=
// dR  (items, 3, 3)
// in  (items, 6)      the forward's input; the intermediates are recomputed
// For y = u × v:  du += v × gy,  dv += gy × u.
template <class T>
void rotation_6d_backward(T* din, const T* dR, const T* in, T eps, index_t items) {
  using namespace rot_detail;
  for (index_t it = 0; it < items; ++it) {
    const T *a = in + 6 * it, *b = a + 3;
    T x[3], w[3], z[3];
    const T na = normalize(x, a, eps);
    cross(w, x, b);
    const T nw = normalize(z, w, eps);
    const T* g = dR + 9 * it;
    T gx[3], gy[3], gz[3];
    for (int r = 0; r < 3; ++r) {
      gx[r] = g[3 * r + 0];
      gy[r] = g[3 * r + 1];
      gz[r] = g[3 * r + 2];
    }
    T t[3];
    cross(t, x, gy);  // y = z × x
    for (int r = 0; r < 3; ++r) gz[r] += t[r];
    cross(t, gy, z);
    for (int r = 0; r < 3; ++r) gx[r] += t[r];
    T gw[3] = {0, 0, 0};  // z = w / (|w| + eps)
    normalize_backward(gw, gz, w, nw, eps);
    cross(t, b, gw);  // w = x × b
    for (int r = 0; r < 3; ++r) gx[r] += t[r];
    T* da = din + 6 * it;
    T* db = da + 3;
    cross(t, gw, x);
    for (int r = 0; r < 3; ++r) db[r] += t[r];
    normalize_backward(da, gx, a, na, eps);  // x = a / (|a| + eps)
  }
}

// ---- batched 3x3 products ---------------------------------------------------------------------------
// C, A, B (items, 3, 3):  C = A B
template <class T>
void matmul3x3_forward(T* C, const T* A, const T* B, index_t items) {
  for (index_t it = 0; it < items; ++it) {
    const T *a = A + 9 * it, *b = B + 9 * it;
    T* c = C + 9 * it;
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 3; ++q) c[3 * r + q] = a[3 * r] * b[q] + a[3 * r + 1] * b[3 + q] + a[3 * r + 2] * b[6 + q];
  }
}
// dA += dC B^T, dB += A^T dC; either may be null.
template <class T>
void matmul3x3_backward(T* dA, T* dB, const T* dC, const T* A, const T* B, index_t items) {
  for (index_t it = 0; it < items; ++it) {
    const T *a = A + 9 * it, *b = B + 9 * it, *g = dC + 9 * it;
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 3; ++q) {
        if (dA) dA[9 * it + 3 * r + q] += g[3 * r] * b[3 * q] + g[3 * r + 1] * b[3 * q + 1] + g[3 * r + 2] * b[3 * q + 2];
        if (dB) dB[9 * it + 3 * r + q] += a[r] * g[q] + a[3 + r] * g[3 + q] + a[6 + r] * g[6 + q];
      }
  }
}

// y (items, 3), R (items, 3, 3), v (items, 3):  y = R v
template <class T>
void apply3x3_forward(T* y, const T* R, const T* v, index_t items) {
  for (index_t it = 0; it < items; ++it) {
    const T *m = R + 9 * it, *x = v + 3 * it;
    for (int r = 0; r < 3; ++r) y[3 * it + r] = m[3 * r] * x[0] + m[3 * r + 1] * x[1] + m[3 * r + 2] * x[2];
  }
}
// dR += dy v^T, dv += R^T dy; either may be null.
template <class T>
void apply3x3_backward(T* dR, T* dv, const T* dy, const T* R, const T* v, index_t items) {
  for (index_t it = 0; it < items; ++it) {
    const T *m = R + 9 * it, *x = v + 3 * it, *g = dy + 3 * it;
    for (int r = 0; r < 3; ++r) {
      if (dR)
        for (int q = 0; q < 3; ++q) dR[9 * it + 3 * r + q] += g[r] * x[q];
      if (dv) dv[3 * it + r] += m[r] * g[0] + m[3 + r] * g[1] + m[6 + r] * g[2];
    }
  }
}

// ---- forward kinematics (spec 5) --------------------------------------------------------------------
// A joint tree: order[0] is the root; every other joint k has parents[k] earlier in `order`.
struct FkShape {
  index_t B = 0, K = 0;
};

// G (B, K, 3, 3), L (B, K, 3, 3):  G_root = L_root; for k in order after the root: G_k = G_parent(k) L_k.
template <class T>
void fk_rotations_forward(T* G, const T* L, const std::vector<int>& parents, const std::vector<int>& order,
                          const FkShape& s) {
  for (index_t b = 0; b < s.B; ++b) {
    T* g = G + b * s.K * 9;
    const T* l = L + b * s.K * 9;
    const int root = order[0];
    for (int q = 0; q < 9; ++q) g[9 * root + q] = l[9 * root + q];
    for (std::size_t t = 1; t < order.size(); ++t) {
      const int k = order[t], p = parents[std::size_t(k)];
      matmul3x3_forward<T>(g + 9 * k, g + 9 * p, l + 9 * k, 1);
    }
  }
}
// dL (B, K, 3, 3) +=;  dG (B, K, 3, 3);  G, L as in the forward.
// Reverse order: dL_k += G_p^T dG_k and dG_p += dG_k L_k^T, with dG accumulated in a working copy.
template <class T>
void fk_rotations_backward(T* dL, const T* dG, const T* G, const T* L, const std::vector<int>& parents,
                           const std::vector<int>& order, const FkShape& s) {
  std::vector<T> work(std::size_t(s.K * 9));
  for (index_t b = 0; b < s.B; ++b) {
    const index_t off = b * s.K * 9;
    for (index_t q = 0; q < s.K * 9; ++q) work[std::size_t(q)] = dG[off + q];
    for (std::size_t t = order.size() - 1; t >= 1; --t) {
      const int k = order[t], p = parents[std::size_t(k)];
      matmul3x3_backward<T>(work.data() + 9 * p, dL + off + 9 * k, work.data() + 9 * k, G + off + 9 * p, L + off + 9 * k, 1);
    }
    const int root = order[0];
    for (int q = 0; q < 9; ++q) dL[off + 9 * root + q] += work[std::size_t(9 * root + q)];
  }
}

// P (B, K, 3), G (B, K, 3, 3), root (B, 3), d (B, K, 3):
// P_root = root; for k in order after the root: P_k = P_parent(k) + G_k d_k. d_root is not used.
template <class T>
void fk_positions_forward(T* P, const T* G, const T* root, const T* d, const std::vector<int>& parents,
                          const std::vector<int>& order, const FkShape& s) {
  for (index_t b = 0; b < s.B; ++b) {
    T* pb = P + b * s.K * 3;
    const T *gb = G + b * s.K * 9, *db = d + b * s.K * 3;
    const int r0 = order[0];
    for (int r = 0; r < 3; ++r) pb[3 * r0 + r] = root[3 * b + r];
    for (std::size_t t = 1; t < order.size(); ++t) {
      const int k = order[t], p = parents[std::size_t(k)];
      apply3x3_forward<T>(pb + 3 * k, gb + 9 * k, db + 3 * k, 1);
      for (int r = 0; r < 3; ++r) pb[3 * k + r] += pb[3 * p + r];
    }
  }
}
// dG (B, K, 3, 3) +=, droot (B, 3) +=, dd (B, K, 3) +=, each may be null;  dP (B, K, 3).
// Reverse order: dG_k += dP_k d_k^T, dd_k += G_k^T dP_k, dP_parent += dP_k (working copy); droot += dP_root.
template <class T>
void fk_positions_backward(T* dG, T* droot, T* dd, const T* dP, const T* G, const T* d,
                           const std::vector<int>& parents, const std::vector<int>& order, const FkShape& s) {
  std::vector<T> work(std::size_t(s.K * 3));
  for (index_t b = 0; b < s.B; ++b) {
    const index_t o3 = b * s.K * 3, o9 = b * s.K * 9;
    for (index_t q = 0; q < s.K * 3; ++q) work[std::size_t(q)] = dP[o3 + q];
    for (std::size_t t = order.size() - 1; t >= 1; --t) {
      const int k = order[t], p = parents[std::size_t(k)];
      apply3x3_backward<T>(dG ? dG + o9 + 9 * k : nullptr, dd ? dd + o3 + 3 * k : nullptr, work.data() + 3 * k,
                           G + o9 + 9 * k, d + o3 + 3 * k, 1);
      for (int r = 0; r < 3; ++r) work[std::size_t(3 * p + r)] += work[std::size_t(3 * k + r)];
    }
    const int r0 = order[0];
    if (droot)
      for (int r = 0; r < 3; ++r) droot[3 * b + r] += work[std::size_t(3 * r0 + r)];
  }
}

}  // namespace marionette::kernels::reference
