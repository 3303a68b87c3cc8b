// marionette/kernels/simd/vec.hpp: the one small SIMD vocabulary every fast kernel is written against.
//
// Names (all in marionette::simd, float lanes only):
//   kLanes, kIsa                      lane count and the name of the selected instruction set
//   VecF                              one register of kLanes floats
//   zero, set1, load, loadu, store, storeu, load_partial(p, n), store_partial(p, v, n)
//   add, sub, mul, div, fma(a, b, c) = a*b + c, max, min, hsum, select_gt(a, b, x, y)
//   exp (about 1 ulp on [-87.3, 88], clamped outside), and from it sigmoid and tanh (below)
//   zip_lo(a, b), zip_hi(a, b)       interleave: a0 b0 a1 b1 ... (low halves), then the high halves
// The instruction set is chosen at build time from the compiler's target macros; define
// MARIONETTE_SIMD_NONE to force the one-lane scalar build (CMake: -DMARIONETTE_SIMD=none).
// Intrinsics appear nowhere else in marionette.
#pragma once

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
// Composed from the vocabulary, the same on every instruction set. tanh(x) = 1 - 2 / (e^{2x} + 1) is exact
// at the tails (+-1) and has an absolute (not relative) error of ~1e-7 near 0.
inline VecF sigmoid(VecF x) { return div(set1(1.f), add(set1(1.f), exp(sub(zero(), x)))); }
inline VecF tanh(VecF x) { return sub(set1(1.f), div(set1(2.f), add(exp(add(x, x)), set1(1.f)))); }
}  // namespace marionette::simd
