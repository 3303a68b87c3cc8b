// marionette/kernels/reference/gemm.hpp: matrix products as plain loops; the spec for kernels/cpu/gemm.hpp.
//
// All buffers are row-major. gemm() is the one primitive; matmul and linear forward/backward are
// written on top of it, so the fast kernels (cpu/gemm.hpp) only have to replace gemm() and keep the
// same forward/backward structure. Backward kernels ACCUMULATE (+=) into the input gradients; a null
// gradient pointer means "not needed" and is skipped.
#pragma once
#include <vector>

#include "../../config.hpp"

namespace marionette::reference {

// C(M,N) = [C +] op(A)(M,K) · op(B)(K,N)
//   op(A) = A, stored (M,K) with row stride lda, or, if trans_a, Aᵀ with A stored (K,M);
//   op(B) = B, stored (K,N) with row stride ldb, or, if trans_b, Bᵀ with B stored (N,K).
// accumulate = false overwrites C; true adds to it.
template <class T>
void gemm(bool trans_a, bool trans_b, index_t M, index_t N, index_t K, const T* A, index_t lda, const T* B,
          index_t ldb, bool accumulate, T* C, index_t ldc) {
  for (index_t i = 0; i < M; ++i)
    for (index_t j = 0; j < N; ++j) {
      T acc = T(0);
      for (index_t k = 0; k < K; ++k) {
        const T a = trans_a ? A[k * lda + i] : A[i * lda + k];
        const T b = trans_b ? B[j * ldb + k] : B[k * ldb + j];
        acc += a * b;
      }
      C[i * ldc + j] = accumulate ? C[i * ldc + j] + acc : acc;
    }
}

// ---- linear: y(R,O) = x(R,I) · w(O,I)ᵀ + b(O), PyTorch's weight layout ------------------------------
// R = rows (the batch, or every leading dimension folded). Backward needs x (for dw) and w (for dx).
struct LinearShape {
  index_t R, I, O;
};

template <class T>
void linear_forward(T* y, const T* x, const T* w, const T* b /* (O) or null */, const LinearShape& s) {
  gemm<T>(false, true, s.R, s.O, s.I, x, s.I, w, s.I, false, y, s.O);
  if (b)
    for (index_t r = 0; r < s.R; ++r)
      for (index_t o = 0; o < s.O; ++o) y[r * s.O + o] += b[o];
}

// dx(R,I) += dy(R,O)·w(O,I);  dw(O,I) += dy(R,O)ᵀ·x(R,I);  db(O) += Σ_r dy(r,:)
template <class T>
void linear_backward(T* dx, T* dw, T* db, const T* dy, const T* x, const T* w, const LinearShape& s) {
  if (dx) gemm<T>(false, false, s.R, s.I, s.O, dy, s.O, w, s.I, true, dx, s.I);
  if (dw) gemm<T>(true, false, s.O, s.I, s.R, dy, s.O, x, s.I, true, dw, s.I);
  if (db)
    for (index_t r = 0; r < s.R; ++r)
      for (index_t o = 0; o < s.O; ++o) db[o] += dy[r * s.O + o];
}

// ---- matmul: c[o](M,N) = a[a_index[o]](M,K) · b[b_index[o]](K,N) for every output batch o ----------
// a is (A_batches, M, K), b is (B_batches, K, N), c is (a_index.size(), M, N). The index maps express
// NumPy batch broadcasting: a slice of a or b may serve several outputs (its gradient then sums them).
struct MatmulShape {
  index_t M, K, N;
  std::vector<index_t> a_index, b_index;  // one entry per output batch
};

template <class T>
void matmul_forward(T* c, const T* a, const T* b, const MatmulShape& s) {
  const index_t sa = s.M * s.K, sb = s.K * s.N, sc = s.M * s.N;
  for (std::size_t o = 0; o < s.a_index.size(); ++o)
    gemm<T>(false, false, s.M, s.N, s.K, a + s.a_index[o] * sa, s.K, b + s.b_index[o] * sb, s.N, false,
            c + index_t(o) * sc, s.N);
}

// da[a_index[o]] += dc[o]·b[b_index[o]]ᵀ;  db[b_index[o]] += a[a_index[o]]ᵀ·dc[o]
template <class T>
void matmul_backward(T* da, T* db, const T* dc, const T* a, const T* b, const MatmulShape& s) {
  const index_t sa = s.M * s.K, sb = s.K * s.N, sc = s.M * s.N;
  for (std::size_t o = 0; o < s.a_index.size(); ++o) {
    const T* dco = dc + index_t(o) * sc;
    if (da) gemm<T>(false, true, s.M, s.K, s.N, dco, s.N, b + s.b_index[o] * sb, s.N, true, da + s.a_index[o] * sa, s.K);
    if (db) gemm<T>(true, false, s.K, s.N, s.M, a + s.a_index[o] * sa, s.K, dco, s.N, true, db + s.b_index[o] * sb, s.N);
  }
}

}  // namespace marionette::reference
