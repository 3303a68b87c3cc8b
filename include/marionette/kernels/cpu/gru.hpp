// marionette/kernels/cpu/gru.hpp: the fast float GRU cell (same contract and math as
// kernels/reference/gru.hpp).
//
// One step is six small products (x and h against the r, z, n blocks of W_ih and W_hh) and a handful of
// elementwise gate operations. At batch 1 the products are matrix-vector (2.3 MFLOP, 4.5 MB of weights
// at I = 224, H = 512), so the cost is reading the weights once and not paying framework overhead.
// Both passes are a single parallel region over chunks of hidden units [j0, j1): a chunk owns rows
// j0..j1 of each gate block, so it computes its gates, the elementwise math and its rows of dW_ih, dW_hh,
// db_ih, db_hh without touching another chunk's memory. Only dx and dh (a sum over all 3H rows) need a
// reduction: each chunk writes a partial (B, I) / (B, H) product that is summed in chunk order afterwards.
// The products are gemm.hpp's single-threaded Eigen GEMM (cpu::gemm_serial).
#pragma once
#include <Eigen/Core>
#include <algorithm>
#include <cmath>

#include "../../core/parallel.hpp"
#include "../../core/tensor.hpp"
#include "../reference/gru.hpp"
#include "../simd/vec.hpp"
#include "gemm.hpp"

namespace marionette::kernels::cpu {

using ref::GruShape;

namespace gru_detail {
using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using CMap = Eigen::Map<const RowMat>;
using Map = Eigen::Map<RowMat>;
using Stride = Eigen::OuterStride<>;
using CStrided = Eigen::Map<const RowMat, 0, Stride>;
using Strided = Eigen::Map<RowMat, 0, Stride>;

// C (m x n) = op(A) op(B) [+ C] on the calling thread: gemm.hpp's single-threaded product, whose packing
// buffers are kept per thread (malloc'ed per call, they were page-faulted in again on every step).
using ::marionette::cpu::gemm_serial;

// Hidden units per chunk: at least this many, so small problems stay on one thread.
inline index_t hidden_grain(const GruShape& s) {
  const index_t flops_per_unit = 6 * s.B * (s.I + s.H);
  return std::max<index_t>(16, 200000 / std::max<index_t>(flops_per_unit, 1));
}

}  // namespace gru_detail

// Same contract as ref::gru_cell_forward (float). saved: (4, B, H) = r, z, n, hn.
inline void gru_cell_forward(float* h_new, float* saved, const float* x, const float* h, const float* w_ih,
                             const float* w_hh, const float* b_ih, const float* b_hh, const GruShape& s) {
  using namespace gru_detail;
  const index_t B = s.B, I = s.I, H = s.H;
  if (B * H == 0) return;
  float* r = saved;
  float* z = saved + B * H;
  float* n = saved + 2 * B * H;
  float* hn = saved + 3 * B * H;
  parallel_for(0, H, hidden_grain(s), [&](index_t j0, index_t j1) {
    const index_t nj = j1 - j0;
    // Scratch from the caching allocator (a malloc'ed block this size would be page-faulted in per step).
    // Columns [g * nj, (g + 1) * nj) of gi, gh: gate g of this chunk's units.
    Tensor<float> scratch(Shape{2, B, 3 * nj});
    Map gi(scratch.data(), B, 3 * nj), gh(scratch.data() + B * 3 * nj, B, 3 * nj);
    for (index_t g = 0; g < 3; ++g) {
      gemm_serial(false, true, B, nj, I, x, I, w_ih + (g * H + j0) * I, I, false, gi.data() + g * nj, 3 * nj);
      gemm_serial(false, true, B, nj, H, h, H, w_hh + (g * H + j0) * H, H, false, gh.data() + g * nj, 3 * nj);
    }
    // The gates, kLanes units at a time: sigmoid and tanh from the SIMD vocabulary's exp (about 1e-7 from
    // std::exp / std::tanh), which the scalar libm calls were ~35% of the interpolation's time before.
    using namespace simd;
    auto ld = [](const float* p, int m) { return m == kLanes ? loadu(p) : load_partial(p, m); };
    auto st = [](float* p, VecF v, int m) {
      if (m == kLanes) storeu(p, v);
      else store_partial(p, v, m);
    };
    for (index_t b = 0; b < B; ++b) {
      const float* pi = gi.data() + b * 3 * nj;
      const float* ph = gh.data() + b * 3 * nj;
      for (index_t jj = 0; jj < nj; jj += kLanes) {
        const int m = int(std::min<index_t>(kLanes, nj - jj));
        const index_t j = j0 + jj, o = b * H + j;
        VecF ar = add(ld(pi + jj, m), ld(ph + jj, m)), az = add(ld(pi + nj + jj, m), ld(ph + nj + jj, m));
        VecF ain = ld(pi + 2 * nj + jj, m), ahn = ld(ph + 2 * nj + jj, m);
        if (b_ih) {
          ar = add(ar, ld(b_ih + j, m));
          az = add(az, ld(b_ih + H + j, m));
          ain = add(ain, ld(b_ih + 2 * H + j, m));
        }
        if (b_hh) {
          ar = add(ar, ld(b_hh + j, m));
          az = add(az, ld(b_hh + H + j, m));
          ahn = add(ahn, ld(b_hh + 2 * H + j, m));
        }
        const VecF rv = simd::sigmoid(ar), zv = simd::sigmoid(az), nv = simd::tanh(fma(rv, ahn, ain));
        st(r + o, rv, m);
        st(z + o, zv, m);
        st(n + o, nv, m);
        st(hn + o, ahn, m);
        st(h_new + o, fma(zv, sub(ld(h + o, m), nv), nv), m);  // (1 - z) n + z h
      }
    }
  });
}

// Same contract as ref::gru_cell_backward (float): accumulates into every non-null gradient.
inline void gru_cell_backward(float* dx, float* dh, float* dw_ih, float* dw_hh, float* db_ih, float* db_hh,
                              const float* dh_new, const float* saved, const float* x, const float* h,
                              const float* w_ih, const float* w_hh, const GruShape& s) {
  using namespace gru_detail;
  const index_t B = s.B, I = s.I, H = s.H;
  if (B * H == 0) return;
  const float* r = saved;
  const float* z = saved + B * H;
  const float* n = saved + 2 * B * H;
  const float* hn = saved + 3 * B * H;
  const index_t grain = hidden_grain(s);
  const int chunks = parallel_chunks(H, grain);
  // Per-chunk partial products for dx and dh, summed in chunk order below.
  Tensor<float> part_dx(Shape{dx ? chunks : 0, B, I}), part_dh(Shape{dh ? chunks : 0, B, H});
  parallel_for_chunks(0, H, grain, [&](index_t j0, index_t j1, int chunk) {
    const index_t nj = j1 - j0;
    Tensor<float> scratch(Shape{2, B, 3 * nj});
    Map dgi(scratch.data(), B, 3 * nj), dgh(scratch.data() + B * 3 * nj, B, 3 * nj);
    for (index_t b = 0; b < B; ++b) {
      float* gi = dgi.data() + b * 3 * nj;
      float* gh = dgh.data() + b * 3 * nj;
      for (index_t jj = 0; jj < nj; ++jj) {
        const index_t o = b * H + j0 + jj;
        const float g = dh_new[o], rv = r[o], zv = z[o], nv = n[o];
        const float dan = g * (1.f - zv) * (1.f - nv * nv);
        const float dar = dan * hn[o] * rv * (1.f - rv);
        const float daz = g * (h[o] - nv) * zv * (1.f - zv);
        gi[jj] = gh[jj] = dar;
        gi[nj + jj] = gh[nj + jj] = daz;
        gi[2 * nj + jj] = dan;
        gh[2 * nj + jj] = dan * rv;
      }
    }
    for (index_t g = 0; g < 3; ++g) {
      const auto dgi_g = dgi.middleCols(g * nj, nj);
      const auto dgh_g = dgh.middleCols(g * nj, nj);
      const index_t row0 = g * H + j0;
      if (dw_ih) gemm_serial(true, false, nj, I, B, dgi.data() + g * nj, 3 * nj, x, I, true, dw_ih + row0 * I, I);
      if (dw_hh) gemm_serial(true, false, nj, H, B, dgh.data() + g * nj, 3 * nj, h, H, true, dw_hh + row0 * H, H);
      if (db_ih) Eigen::Map<Eigen::RowVectorXf>(db_ih + row0, nj) += dgi_g.colwise().sum();
      if (db_hh) Eigen::Map<Eigen::RowVectorXf>(db_hh + row0, nj) += dgh_g.colwise().sum();
    }
    if (dx) {
      float* pdx = part_dx.data() + std::size_t(chunk) * B * I;
      for (index_t g = 0; g < 3; ++g)
        gemm_serial(false, false, B, I, nj, dgi.data() + g * nj, 3 * nj, w_ih + (g * H + j0) * I, I, g > 0, pdx, I);
    }
    if (dh) {
      float* pdh = part_dh.data() + std::size_t(chunk) * B * H;
      for (index_t g = 0; g < 3; ++g)
        gemm_serial(false, false, B, H, nj, dgh.data() + g * nj, 3 * nj, w_hh + (g * H + j0) * H, H, g > 0, pdh, H);
      // The direct path h' = ... + z h, for this chunk's units (disjoint from other chunks' units).
      Strided pd(part_dh.data() + std::size_t(chunk) * B * H + j0, B, nj, Stride(H));
      pd += (CStrided(dh_new + j0, B, nj, Stride(H)).array() * CStrided(z + j0, B, nj, Stride(H)).array()).matrix();
    }
  });
  for (int c = 0; c < chunks; ++c) {
    if (dx) Map(dx, B, I) += CMap(part_dx.data() + std::size_t(c) * B * I, B, I);
    if (dh) Map(dh, B, H) += CMap(part_dh.data() + std::size_t(c) * B * H, B, H);
  }
}

}  // namespace marionette::kernels::cpu
