// marionette/kernels/simd/arch/scalar.hpp: the SIMD vocabulary with one lane, for the `none` build and
// for machines without AVX2. Kernels written against the vocabulary compile to plain loops here.
#pragma once
#include <algorithm>
#include <cmath>

namespace marionette::simd {

constexpr int kLanes = 1;
constexpr const char* kIsa = "scalar";

struct VecF {
  float v;
};

inline VecF zero() { return {0.f}; }
inline VecF set1(float x) { return {x}; }
// Lane l holds p[l % 2]: with one lane, p[0].
inline VecF broadcast2(const float* p) { return {p[0]}; }
inline VecF load(const float* p) { return {*p}; }
inline VecF loadu(const float* p) { return {*p}; }
inline void store(float* p, VecF a) { *p = a.v; }
inline void storeu(float* p, VecF a) { *p = a.v; }
inline VecF load_partial(const float* p, int n) { return {n > 0 ? *p : 0.f}; }
inline void store_partial(float* p, VecF a, int n) { if (n > 0) *p = a.v; }
inline VecF add(VecF a, VecF b) { return {a.v + b.v}; }
inline VecF sub(VecF a, VecF b) { return {a.v - b.v}; }
inline VecF mul(VecF a, VecF b) { return {a.v * b.v}; }
inline VecF fma(VecF a, VecF b, VecF c) { return {a.v * b.v + c.v}; }
// As maxps / minps: the second operand when either is NaN (exp relies on it to keep a NaN).
inline VecF max(VecF a, VecF b) { return {a.v > b.v ? a.v : b.v}; }
inline VecF min(VecF a, VecF b) { return {a.v < b.v ? a.v : b.v}; }
inline VecF div(VecF a, VecF b) { return {a.v / b.v}; }
// round to the nearest integer (ties to even), and p * 2^n for integral n: the pieces of exp
inline VecF round_nearest(VecF a) { return {std::nearbyint(a.v)}; }
inline VecF scale_pow2(VecF p, VecF n) { return {std::isnan(n.v) ? n.v : std::ldexp(p.v, int(n.v))}; }
inline float hsum(VecF a) { return a.v; }
inline VecF select_gt(VecF a, VecF b, VecF x, VecF y) { return {a.v > b.v ? x.v : y.v}; }
// Interleave of one-lane vectors: a0 b0 is zip_lo = a, zip_hi = b.
inline VecF zip_lo(VecF a, VecF) { return a; }
inline VecF zip_hi(VecF, VecF b) { return b; }

}  // namespace marionette::simd
