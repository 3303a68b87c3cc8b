// marionette/kernels/simd/vec.hpp: the one small SIMD vocabulary every fast kernel is written against.
//
// Names (all in marionette::simd, float lanes only):
//   kLanes, kIsa                      lane count and the name of the selected instruction set
//   VecF                              one register of kLanes floats
//   zero, set1, load, loadu, store, storeu, load_partial(p, n), store_partial(p, v, n)
//   add, sub, mul, div, fma(a, b, c) = a*b + c, max, min, hsum, select_gt(a, b, x, y)
//   round_nearest, scale_pow2(p, n) = p * 2^n; from them (below, once for every instruction set) exp,
//   sigmoid and tanh
//   zip_lo(a, b), zip_hi(a, b)       interleave: a0 b0 a1 b1 ... (low halves), then the high halves
//   broadcast2(p)                     p[0] p[1] p[0] p[1] ... (lane l holds p[l % 2])
// The instruction set is chosen at build time from the compiler's target macros; define
// MARIONETTE_SIMD_NONE to force the one-lane scalar build (CMake: -DMARIONETTE_SIMD=none).
// Intrinsics appear nowhere else in marionette.
//
// MARIONETTE_UNROLL, before a loop with a small compile-time trip count (a register tile's rows and
// vectors, a transform's 4 taps): unroll it completely. The kernels keep their accumulators in arrays of
// VecF indexed by such loops, and those arrays stay in registers only once the loops are unrolled. GCC
// does that by itself at -O3 but not at -O2, where the register tiles then live on the stack and the conv
// kernels ran 4-5x slower (a whole stage-1 step 2.4x; docs/BENCH.md): an application that embeds these
// headers and builds with -O2 (CMake's RelWithDebInfo, most distributions' packages) gets the same kernels.
#pragma once
#define MARIONETTE_UNROLL _Pragma("GCC unroll 32")

#if defined(MARIONETTE_SIMD_NONE)
#include "arch/scalar.hpp"
#elif defined(__AVX512F__) && !defined(MARIONETTE_SIMD_AVX2)
#include "arch/avx512.hpp"
#elif defined(__AVX2__) && defined(__FMA__)
#include "arch/avx2.hpp"
#else
#include "arch/scalar.hpp"
#endif

namespace marionette::simd {
// Composed from the vocabulary, the same on every instruction set.
// e^x for x in [-87.3, 88] (clamped outside; a NaN stays NaN: max / min return their second operand then):
// x = n ln2 + r with |r| <= ln2 / 2 (ln2 in two parts, Cephes' expf), a degree-6 polynomial for e^r, times 2^n.
// About 2e-7 relative error (tests/test_gru.cpp).
inline VecF exp(VecF x) {
  const VecF v = min(set1(88.f), max(set1(-87.33654f), x));
  const VecF n = round_nearest(mul(v, set1(1.44269504088896341f)));
  VecF r = fma(n, set1(-0.693359375f), v);
  r = fma(n, set1(2.12194440e-4f), r);
  VecF p = set1(1.9875691500e-4f);
  p = fma(p, r, set1(1.3981999507e-3f));
  p = fma(p, r, set1(8.3334519073e-3f));
  p = fma(p, r, set1(4.1665795894e-2f));
  p = fma(p, r, set1(1.6666665459e-1f));
  p = fma(p, r, set1(5.0000001201e-1f));
  p = fma(p, mul(r, r), add(r, set1(1.f)));
  return scale_pow2(p, n);
}
// tanh(x) = 1 - 2 / (e^{2x} + 1) is exact at the tails (+-1) and has an absolute (not relative) error of
// ~2e-7 near 0.
inline VecF sigmoid(VecF x) { return div(set1(1.f), add(set1(1.f), exp(sub(zero(), x)))); }
inline VecF tanh(VecF x) { return sub(set1(1.f), div(set1(2.f), add(exp(add(x, x)), set1(1.f)))); }
}  // namespace marionette::simd
