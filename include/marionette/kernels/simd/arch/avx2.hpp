// marionette/kernels/simd/arch/avx2.hpp: the SIMD vocabulary on AVX2 + FMA (8 float lanes).
// Only vec.hpp includes this file.
#pragma once
#include <immintrin.h>

#include <cstring>

namespace marionette::simd {

constexpr int kLanes = 8;
constexpr const char* kIsa = "avx2";

struct VecF {
  __m256 v;
};

inline VecF zero() { return {_mm256_setzero_ps()}; }
inline VecF set1(float x) { return {_mm256_set1_ps(x)}; }
// p[0] p[1] p[0] p[1] ...: the two floats at p (any alignment) as one 64-bit broadcast (a plain load).
inline VecF broadcast2(const float* p) {
  double d;
  std::memcpy(&d, p, sizeof d);
  return {_mm256_castpd_ps(_mm256_set1_pd(d))};
}
inline VecF load(const float* p) { return {_mm256_load_ps(p)}; }   // p 32-byte aligned
inline VecF loadu(const float* p) { return {_mm256_loadu_ps(p)}; }
inline void store(float* p, VecF a) { _mm256_store_ps(p, a.v); }
inline void storeu(float* p, VecF a) { _mm256_storeu_ps(p, a.v); }
inline __m256i tail_mask(int n) {
  return _mm256_cmpgt_epi32(_mm256_set1_epi32(n), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
}
inline VecF load_partial(const float* p, int n) { return {_mm256_maskload_ps(p, tail_mask(n))}; }
inline void store_partial(float* p, VecF a, int n) { _mm256_maskstore_ps(p, tail_mask(n), a.v); }
inline VecF add(VecF a, VecF b) { return {_mm256_add_ps(a.v, b.v)}; }
inline VecF sub(VecF a, VecF b) { return {_mm256_sub_ps(a.v, b.v)}; }
inline VecF mul(VecF a, VecF b) { return {_mm256_mul_ps(a.v, b.v)}; }
inline VecF fma(VecF a, VecF b, VecF c) { return {_mm256_fmadd_ps(a.v, b.v, c.v)}; }  // a*b + c
inline VecF max(VecF a, VecF b) { return {_mm256_max_ps(a.v, b.v)}; }
inline VecF min(VecF a, VecF b) { return {_mm256_min_ps(a.v, b.v)}; }
inline VecF div(VecF a, VecF b) { return {_mm256_div_ps(a.v, b.v)}; }
// round to the nearest integer (ties to even), and p * 2^n for integral n in [-126, 127] (built in the
// exponent field): the pieces of exp
inline VecF round_nearest(VecF a) { return {_mm256_round_ps(a.v, _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC)}; }
inline VecF scale_pow2(VecF p, VecF n) {
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n.v), _mm256_set1_epi32(127)), 23);
  return {_mm256_mul_ps(p.v, _mm256_castsi256_ps(e))};
}
inline float hsum(VecF a) {
  __m128 s = _mm_add_ps(_mm256_castps256_ps128(a.v), _mm256_extractf128_ps(a.v, 1));
  s = _mm_add_ps(s, _mm_movehl_ps(s, s));
  s = _mm_add_ss(s, _mm_movehdup_ps(s));
  return _mm_cvtss_f32(s);
}
inline VecF select_gt(VecF a, VecF b, VecF x, VecF y) {
  return {_mm256_blendv_ps(y.v, x.v, _mm256_cmp_ps(a.v, b.v, _CMP_GT_OQ))};
}
// Interleave: zip_lo(a, b) = a0 b0 a1 b1 a2 b2 a3 b3, zip_hi(a, b) = a4 b4 ... a7 b7.
inline VecF zip_lo(VecF a, VecF b) {
  return {_mm256_permute2f128_ps(_mm256_unpacklo_ps(a.v, b.v), _mm256_unpackhi_ps(a.v, b.v), 0x20)};
}
inline VecF zip_hi(VecF a, VecF b) {
  return {_mm256_permute2f128_ps(_mm256_unpacklo_ps(a.v, b.v), _mm256_unpackhi_ps(a.v, b.v), 0x31)};
}

}  // namespace marionette::simd
