// marionette/kernels/cpu/gemm.hpp: fast float matrix products (Eigen GEMM, our own threading).
//
// Same functions and contracts as kernels/reference/gemm.hpp; only gemm() differs. It calls Eigen's
// single-threaded GEMM (Eigen 3.4's internal general_matrix_matrix_product, with packing buffers kept per
// thread: see gemm_detail::Blocking) on output tiles that parallel_for hands to the threads. Why not
// Eigen's own threading: on this machine it is poor on the shapes we have (PERF.md), and it would nest
// badly under other parallel loops. Each tile is a contiguous range of
// output columns (or rows, when the output is taller than wide), a multiple of 16 floats wide, so
// every thread reads only its part of the larger operand: for linear's y = x·wᵀ, each thread streams
// its own rows of w.
//
// Threading never changes which products are summed, only how Eigen blocks them, so results agree
// across thread counts up to float rounding.
#pragma once
#include <Eigen/Core>
#if !EIGEN_VERSION_AT_LEAST(3, 4, 0)
#error "marionette's GEMM needs Eigen >= 3.4 (it calls Eigen::internal::general_matrix_matrix_product)"
#endif
#include <algorithm>
#include <cstdlib>
#include <new>
#include <vector>

#include "../../core/parallel.hpp"
#include "../reference/gemm.hpp"

namespace marionette::cpu {

using reference::LinearShape;
using reference::MatmulShape;

namespace gemm_detail {
using MatF = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using ConstMap = Eigen::Map<const MatF, 0, Eigen::OuterStride<>>;
using Map = Eigen::Map<MatF, 0, Eigen::OuterStride<>>;

// Below this many multiply-adds one thread does the whole product. A fork/join costs ~4-5 us here and
// a batch-1 GEMV streams at ~25-45 GFLOP/s on one core, so splitting starts to pay at ~200k MACs
// (1x224x1536: 14.9 us on one thread, 10.7 us on two; 1x224x512: 4.0 us vs 6.6 us).
#ifndef MARIONETTE_GEMM_PARALLEL_MIN_MACS
#define MARIONETTE_GEMM_PARALLEL_MIN_MACS (256.0 * 1024)
#endif
constexpr double kParallelMinMacs = MARIONETTE_GEMM_PARALLEL_MIN_MACS;
// Tile granularity in output elements along the split axis (one AVX-512 register of floats).
constexpr index_t kTile = 16;

inline bool all_distinct(const std::vector<index_t>& idx) {
  if (idx.empty()) return true;
  std::vector<bool> seen(std::size_t(*std::max_element(idx.begin(), idx.end()) + 1), false);
  for (index_t i : idx) {
    if (seen[std::size_t(i)]) return false;
    seen[std::size_t(i)] = true;
  }
  return true;
}

// Runs fn(o) for o in [0, n). Independent outputs (distinct) of modest size go one batch per thread;
// otherwise batches run in order and each product is tile-parallel inside (gemm() below), which is
// also what keeps accumulation into a shared (broadcast) gradient slice race-free.
template <class F>
void for_batches(index_t n, double macs_per_batch, bool distinct, const F& fn) {
  const int threads = in_parallel() ? 1 : num_threads();
  const bool by_batch = distinct && n >= 2 && threads > 1 && double(n) * macs_per_batch >= kParallelMinMacs &&
                        (n % threads == 0 || n >= 4 * threads || macs_per_batch < kParallelMinMacs);
  if (by_batch) {
    parallel_for(0, n, 1, [&](index_t b, index_t e) {
      for (index_t o = b; o < e; ++o) fn(o);
    });
  } else {
    for (index_t o = 0; o < n; ++o) fn(o);
  }
}

// Eigen's GEMM packs panels of op(A) and op(B) into two blocks that it allocates per call: on the stack up
// to 128 KiB, else with malloc. glibc gives such blocks back to the system on free (munmap, or trimming
// the heap top), so every call page-faults them in again (~10 us per 4 KiB page here, PERF.md), and once
// two threads run, every unmap is a TLB shootdown across both CPUs. Measured on the stage-2 step (B 16,
// H 512, two threads): 116 ms with per-call blocks, 75 ms with these. So the blocks are per thread and
// kept for the thread's life: Blocking hands Eigen our buffers, with the block sizes Eigen itself picks
// for a single-threaded product (the same as c.noalias() = a * b would use, so the same results).
struct PackBuffers {
  float* p[2] = {nullptr, nullptr};
  std::size_t cap[2] = {0, 0};
  float* get(int which, std::size_t n) {
    if (n > cap[which]) {
      std::free(p[which]);
      const std::size_t bytes = (n * sizeof(float) + 63) / 64 * 64;
      p[which] = static_cast<float*>(std::aligned_alloc(64, bytes));
      if (!p[which]) {
        cap[which] = 0;
        throw std::bad_alloc();
      }
      cap[which] = n;
    }
    return p[which];
  }
  ~PackBuffers() { std::free(p[0]); std::free(p[1]); }
};
inline PackBuffers& pack_buffers() {
  thread_local PackBuffers b;
  return b;
}
// In Eigen's column-major terms: rows x cols result, depth the inner size.
class Blocking : public Eigen::internal::level3_blocking<float, float> {
 public:
  Blocking(index_t rows, index_t cols, index_t depth) {
    this->m_mc = rows;
    this->m_nc = cols;
    this->m_kc = depth;
    Eigen::internal::computeProductBlockingSizes<float, float, 1, Eigen::Index>(this->m_kc, this->m_mc, this->m_nc,
                                                                               Eigen::Index(1));
    PackBuffers& b = pack_buffers();
    this->m_blockA = b.get(0, std::size_t(this->m_mc) * std::size_t(this->m_kc));
    this->m_blockB = b.get(1, std::size_t(this->m_kc) * std::size_t(this->m_nc));
  }
};
template <int AOrder, int BOrder>
void gemm_packed(index_t M, index_t N, index_t K, const float* A, index_t lda, const float* B, index_t ldb, float* C,
                 index_t ldc) {
  Blocking blocking(N, M, K);  // a row-major C is Eigen's column-major Cᵀ = op(B)ᵀ op(A)ᵀ
  Eigen::internal::general_matrix_matrix_product<Eigen::Index, float, AOrder, false, float, BOrder, false,
                                                 Eigen::RowMajor, 1>::run(M, N, K, A, lda, B, ldb, C, 1, ldc, 1.0f,
                                                                          blocking, nullptr);
}
}  // namespace gemm_detail

// One product on the calling thread (never threaded by Eigen); see reference::gemm for the arguments.
inline void gemm_serial(bool trans_a, bool trans_b, index_t M, index_t N, index_t K, const float* A, index_t lda,
                        const float* B, index_t ldb, bool accumulate, float* C, index_t ldc) {
  using namespace gemm_detail;
  if (M == 0 || N == 0) return;
  Map c(C, M, N, Eigen::OuterStride<>(ldc));
  if (!accumulate) c.setZero();
  if (K == 0) return;
  if (M == 1 || N == 1) {  // a matrix-vector product: Eigen's GEMV packs nothing
    ConstMap a(A, trans_a ? K : M, trans_a ? M : K, Eigen::OuterStride<>(lda));
    ConstMap b(B, trans_b ? N : K, trans_b ? K : N, Eigen::OuterStride<>(ldb));
    if (!trans_a && !trans_b) c.noalias() += a * b;
    else if (!trans_a) c.noalias() += a * b.transpose();
    else if (!trans_b) c.noalias() += a.transpose() * b;
    else c.noalias() += a.transpose() * b.transpose();
    return;
  }
  // op(A) is row-major M x K with stride lda, or (trans_a) column-major; likewise op(B).
  constexpr int R = Eigen::RowMajor, Cm = Eigen::ColMajor;
  if (!trans_a && !trans_b) gemm_packed<R, R>(M, N, K, A, lda, B, ldb, C, ldc);
  else if (!trans_a) gemm_packed<R, Cm>(M, N, K, A, lda, B, ldb, C, ldc);
  else if (!trans_b) gemm_packed<Cm, R>(M, N, K, A, lda, B, ldb, C, ldc);
  else gemm_packed<Cm, Cm>(M, N, K, A, lda, B, ldb, C, ldc);
}

// C(M,N) = [C +] op(A)·op(B), split over output tiles across the threads (serial when nested in another
// parallel loop, when there is one thread, or when the product is small).
inline void gemm(bool trans_a, bool trans_b, index_t M, index_t N, index_t K, const float* A, index_t lda,
                 const float* B, index_t ldb, bool accumulate, float* C, index_t ldc) {
  using namespace gemm_detail;
  const int threads = in_parallel() ? 1 : num_threads();
  if (threads <= 1 || double(M) * double(N) * double(K) < kParallelMinMacs) {
    gemm_serial(trans_a, trans_b, M, N, K, A, lda, B, ldb, accumulate, C, ldc);
    return;
  }
  // Tiles of kTile along the longer side of C; narrower ones if kTile would leave a thread idle.
  const bool by_cols = N >= M;
  const index_t len = by_cols ? N : M;
  index_t unit = kTile;
  if ((len + unit - 1) / unit < threads) unit = std::max<index_t>(1, (len + threads - 1) / threads);
  const index_t tiles = (len + unit - 1) / unit;
  parallel_for(0, tiles, 1, [&](index_t t0, index_t t1) {
    const index_t p0 = t0 * unit, p1 = std::min(len, t1 * unit);
    if (by_cols)  // columns [p0, p1) of C and of op(B)
      gemm_serial(trans_a, trans_b, M, p1 - p0, K, A, lda, trans_b ? B + p0 * ldb : B + p0, ldb, accumulate,
                  C + p0, ldc);
    else  // rows [p0, p1) of C and of op(A)
      gemm_serial(trans_a, trans_b, p1 - p0, N, K, trans_a ? A + p0 : A + p0 * lda, lda, B, ldb, accumulate,
                  C + p0 * ldc, ldc);
  });
}

// ---- linear: y(R,O) = x(R,I) · w(O,I)ᵀ + b(O) ------------------------------------------------------
inline void linear_forward(float* y, const float* x, const float* w, const float* b, const LinearShape& s) {
  if (b)  // start from the bias and let the product accumulate onto it: one pass over y
    for (index_t r = 0; r < s.R; ++r) std::copy(b, b + s.O, y + r * s.O);
  gemm(false, true, s.R, s.O, s.I, x, s.I, w, s.I, b != nullptr, y, s.O);
}

// dx(R,I) += dy·w;  dw(O,I) += dyᵀ·x;  db(O) += Σ_r dy(r,:)
inline void linear_backward(float* dx, float* dw, float* db, const float* dy, const float* x, const float* w,
                            const LinearShape& s) {
  if (dx) gemm(false, false, s.R, s.I, s.O, dy, s.O, w, s.I, true, dx, s.I);
  if (dw) gemm(true, false, s.O, s.I, s.R, dy, s.O, x, s.I, true, dw, s.I);
  if (db)
    for (index_t r = 0; r < s.R; ++r) {
      const float* g = dy + r * s.O;
      for (index_t o = 0; o < s.O; ++o) db[o] += g[o];
    }
}

// ---- matmul: c[o] = a[a_index[o]] · b[b_index[o]] --------------------------------------------------
inline void matmul_forward(float* c, const float* a, const float* b, const MatmulShape& s) {
  const index_t sa = s.M * s.K, sb = s.K * s.N, sc = s.M * s.N, n = index_t(s.a_index.size());
  gemm_detail::for_batches(n, double(s.M) * s.N * s.K, true, [&](index_t o) {
    gemm(false, false, s.M, s.N, s.K, a + s.a_index[o] * sa, s.K, b + s.b_index[o] * sb, s.N, false, c + o * sc, s.N);
  });
}

// da[a_index[o]] += dc[o]·b[b_index[o]]ᵀ;  db[b_index[o]] += a[a_index[o]]ᵀ·dc[o]
inline void matmul_backward(float* da, float* db, const float* dc, const float* a, const float* b,
                            const MatmulShape& s) {
  const index_t sa = s.M * s.K, sb = s.K * s.N, sc = s.M * s.N, n = index_t(s.a_index.size());
  const double macs = double(s.M) * s.N * s.K;
  if (da)
    gemm_detail::for_batches(n, macs, gemm_detail::all_distinct(s.a_index), [&](index_t o) {
      gemm(false, true, s.M, s.K, s.N, dc + o * sc, s.N, b + s.b_index[o] * sb, s.N, true, da + s.a_index[o] * sa, s.K);
    });
  if (db)
    gemm_detail::for_batches(n, macs, gemm_detail::all_distinct(s.b_index), [&](index_t o) {
      gemm(true, false, s.K, s.N, s.M, a + s.a_index[o] * sa, s.K, dc + o * sc, s.N, true, db + s.b_index[o] * sb, s.N);
    });
}

}  // namespace marionette::cpu
