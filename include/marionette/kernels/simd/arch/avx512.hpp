// marionette/kernels/simd/arch/avx512.hpp: the SIMD vocabulary on AVX-512F (16 float lanes).
// Only vec.hpp includes this file.
#pragma once
#include <immintrin.h>

#include <cstring>

namespace marionette::simd {

constexpr int kLanes = 16;
constexpr const char* kIsa = "avx512";

struct VecF {
  __m512 v;
};

inline VecF zero() { return {_mm512_setzero_ps()}; }
inline VecF set1(float x) { return {_mm512_set1_ps(x)}; }
// p[0] p[1] p[0] p[1] ...: the two floats at p (any alignment) as one 64-bit broadcast (a plain load).
inline VecF broadcast2(const float* p) {
  double d;
  std::memcpy(&d, p, sizeof d);
  return {_mm512_castpd_ps(_mm512_set1_pd(d))};
}
inline VecF load(const float* p) { return {_mm512_load_ps(p)}; }   // p 64-byte aligned
inline VecF loadu(const float* p) { return {_mm512_loadu_ps(p)}; }
inline void store(float* p, VecF a) { _mm512_store_ps(p, a.v); }
inline void storeu(float* p, VecF a) { _mm512_storeu_ps(p, a.v); }
inline __mmask16 tail_mask(int n) { return __mmask16((1u << n) - 1u); }
// The first n (0 <= n <= kLanes) lanes; the others read as 0 and are not written.
inline VecF load_partial(const float* p, int n) { return {_mm512_maskz_loadu_ps(tail_mask(n), p)}; }
inline void store_partial(float* p, VecF a, int n) { _mm512_mask_storeu_ps(p, tail_mask(n), a.v); }
inline VecF add(VecF a, VecF b) { return {_mm512_add_ps(a.v, b.v)}; }
inline VecF sub(VecF a, VecF b) { return {_mm512_sub_ps(a.v, b.v)}; }
inline VecF mul(VecF a, VecF b) { return {_mm512_mul_ps(a.v, b.v)}; }
inline VecF fma(VecF a, VecF b, VecF c) { return {_mm512_fmadd_ps(a.v, b.v, c.v)}; }  // a*b + c
inline VecF max(VecF a, VecF b) { return {_mm512_max_ps(a.v, b.v)}; }
inline VecF min(VecF a, VecF b) { return {_mm512_min_ps(a.v, b.v)}; }
// (Not _mm512_reduce_add_ps: GCC 12 warns spuriously about it under -Wall.)
inline VecF div(VecF a, VecF b) { return {_mm512_div_ps(a.v, b.v)}; }
// round to the nearest integer (ties to even), and p * 2^n for integral n in [-126, 127]: the pieces of exp
inline VecF round_nearest(VecF a) { return {_mm512_roundscale_ps(a.v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC)}; }
inline VecF scale_pow2(VecF p, VecF n) { return {_mm512_scalef_ps(p.v, n.v)}; }
inline float hsum(VecF a) {
  __m256 lo = _mm512_castps512_ps256(a.v);
  __m256 hi = _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(a.v), 1));
  __m256 s8 = _mm256_add_ps(lo, hi);
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(s8), _mm256_extractf128_ps(s8, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}
// Lanes where a > b take x, the others y.
inline VecF select_gt(VecF a, VecF b, VecF x, VecF y) {
  return {_mm512_mask_blend_ps(_mm512_cmp_ps_mask(a.v, b.v, _CMP_GT_OQ), y.v, x.v)};
}
// Interleave: zip_lo(a, b) = a0 b0 a1 b1 ... a7 b7, zip_hi(a, b) = a8 b8 ... a15 b15.
inline VecF zip_lo(VecF a, VecF b) {
  return {_mm512_permutex2var_ps(a.v, _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23), b.v)};
}
inline VecF zip_hi(VecF a, VecF b) {
  return {_mm512_permutex2var_ps(a.v, _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31),
                                 b.v)};
}

}  // namespace marionette::simd
