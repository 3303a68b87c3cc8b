// marionette/kernels/simd/vec.hpp: the one small SIMD vocabulary every fast kernel is written against.
//
// Names (all in marionette::simd, float lanes only):
//   kLanes, kIsa                      lane count and the name of the selected instruction set
//   VecF                              one register of kLanes floats
//   zero, set1, load, loadu, store, storeu, load_partial(p, n), store_partial(p, v, n)
//   add, sub, mul, fma(a, b, c) = a*b + c, max, min, hsum, select_gt(a, b, x, y)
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
