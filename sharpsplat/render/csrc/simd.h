// SIMD building blocks shared by the CPU kernels (rasterizer_impl.h, surfel.cpp): one
// native vector of LANES floats (16 with AVX-512, 8 with AVX, 4 otherwise) or, with
// SHARPSPLAT_SIMD=0, the same LANES as plain floats; per-pixel formulas are written once as
// kernels over a value type and run by `lanewise` on whole vectors or lane by lane. Both give
// the same float operations per lane in the same order, and the horizontal sums follow the
// same tree, so the two builds agree bit for bit where the compiler contracts alike.
#pragma once

#ifndef SHARPSPLAT_SIMD
#define SHARPSPLAT_SIMD 1
#endif

#if defined(__AVX512F__) || defined(__AVX2__) || defined(__SSE4_1__)
#include <immintrin.h>
#endif

#include <cstdint>
#include <cstring>
#include <tuple>
#include <type_traits>
#include <utility>

namespace {

#if defined(__AVX512F__)
#define SHARPSPLAT_LANES 16
#elif defined(__AVX__)
#define SHARPSPLAT_LANES 8
#else
#define SHARPSPLAT_LANES 4
#endif
constexpr int LANES = SHARPSPLAT_LANES;

#if SHARPSPLAT_SIMD
typedef float vf __attribute__((vector_size(SHARPSPLAT_LANES * 4)));
typedef int32_t vi __attribute__((vector_size(SHARPSPLAT_LANES * 4)));
static_assert(sizeof(vf) == LANES * sizeof(float), "one native vector per segment");
#else
template <class T>
struct Lanes {
  T v[LANES];
  T& operator[](int l) { return v[l]; }
  const T& operator[](int l) const { return v[l]; }
};
typedef Lanes<float> vf;
typedef Lanes<int32_t> vi;
#endif

// Broadcast, masks and selects for both value types (a mask lane is -1 or 0, as vector
// comparisons give).
template <class F>
static inline F bc(float s) {
  if constexpr (std::is_same_v<F, float>) {
    return s;
  } else {
#if SHARPSPLAT_SIMD
    return F{} + s;  // a whole or a half segment (vf, vh)
#else
    F r;
    for (int l = 0; l < LANES; ++l) r[l] = s;
    return r;
#endif
  }
}
static inline vf splat(float s) { return bc<vf>(s); }
static inline vi splati(int32_t s) {
#if SHARPSPLAT_SIMD
  return vi{} + s;
#else
  vi r;
  for (int l = 0; l < LANES; ++l) r[l] = s;
  return r;
#endif
}
template <class I>
static inline I bci(int32_t s) {
  if constexpr (std::is_same_v<I, int32_t>) {
    return s;
  } else {
#if SHARPSPLAT_SIMD
    return I{} + s;
#else
    return splati(s);
#endif
  }
}
static inline int32_t msk(bool b) { return b ? -1 : 0; }
#if SHARPSPLAT_SIMD
static inline vi msk(vi m) { return m; }
#endif
static inline int32_t bitsof(float f) {
  int32_t i;
  std::memcpy(&i, &f, 4);
  return i;
}
static inline float fbits(int32_t x) {
  float f;
  std::memcpy(&f, &x, 4);
  return f;
}
template <class M, class T>
static inline T sel(M m, T a, T b) { return m ? a : b; }
#if !SHARPSPLAT_SIMD
// Scalar selects as bit operations: both sides are always computed, as in the vector code, so
// the compiler cannot move a side's arithmetic under a branch (where it would contract it into
// fused multiply-adds differently and change the rounding).
static inline float sel(int32_t m, float a, float b) { return fbits((bitsof(a) & m) | (bitsof(b) & ~m)); }
#endif
static inline int32_t to_int(float x) { return (int32_t)x; }
static inline float vabs(float x) { return fbits(bitsof(x) & 0x7fffffff); }
#if SHARPSPLAT_SIMD
static inline vf fbits(vi x) { return (vf)x; }
static inline vi to_int(vf x) { return __builtin_convertvector(x, vi); }
static inline vf vabs(vf x) { return (vf)((vi)x & 0x7fffffff); }  // clears the sign bit
#endif

// Half segments. A Gaussian a few pixels wide reaches the 1/255 cut in one half of a 16-pixel
// segment only; the pixel kernels then run on that half alone, as 256-bit vectors (on
// AVX-512 machines with one 512-bit FMA unit, such as Skylake-SP, a 256-bit operation has
// twice the throughput of a 512-bit one), or on half the lanes in the scalar build. Per-pixel
// operations are independent across lanes and a lane that no pixel of the Gaussian reaches
// adds exact zeros to every sum, so a half pass gives bitwise what the whole pass gives.
// Not with 8-lane AVX2 vectors: 128-bit halves have the same throughput as 256-bit wholes,
// and the half pass measured slower there (docs/rendering.md).
constexpr bool HALVES = LANES == 16 || !SHARPSPLAT_SIMD;
constexpr int HL = LANES / 2;
#if SHARPSPLAT_SIMD
typedef float vh __attribute__((vector_size(HL * 4)));
typedef int32_t vhi __attribute__((vector_size(HL * 4)));
static inline vhi msk(vhi m) { return m; }
static inline vh fbits(vhi x) { return (vh)x; }
static inline vhi to_int(vh x) { return __builtin_convertvector(x, vhi); }
static inline vh vabs(vh x) { return (vh)((vhi)x & 0x7fffffff); }
template <class T>
struct half_of_t;
template <>
struct half_of_t<vf> {
  typedef vh type;
};
template <>
struct half_of_t<vi> {
  typedef vhi type;
};
// Half h (0: lanes 0 .. HL-1, 1: the rest) of a segment value, and writing one back.
template <class T>
static inline typename half_of_t<T>::type get_half(const T& v, int h) {
  typename half_of_t<T>::type r;
  std::memcpy(&r, reinterpret_cast<const char*>(&v) + h * sizeof(r), sizeof(r));
  return r;
}
template <class T, class H>
static inline void put_half(T& v, int h, const H& x) {
  std::memcpy(reinterpret_cast<char*>(&v) + h * sizeof(x), &x, sizeof(x));
}
#endif

// Run kernel k on the given segment values: once on the native vectors, or lane by lane.
template <class K, class... A>
__attribute__((always_inline)) static inline void lanewise(K&& k, A&&... a) {
#if SHARPSPLAT_SIMD
  k(a...);
#else
  for (int l = 0; l < LANES; ++l) k(a[l]...);
#endif
}

// Run kernel k on half h of the segment values only (HALVES builds); arguments passed const
// are inputs and are not written back.
#if SHARPSPLAT_SIMD
template <class H, class T>
__attribute__((always_inline)) static inline void put_half_unless_const(int h, const H& x, T& v) {
  if constexpr (!std::is_const_v<T>) put_half(v, h, x);
}
template <class P, std::size_t... I, class... A>
__attribute__((always_inline)) static inline void put_halves(int h, P& parts, std::index_sequence<I...>,
                                                             A&... a) {
  (put_half_unless_const(h, std::get<I>(parts), a), ...);
}
#endif
template <class K, class... A>
__attribute__((always_inline)) static inline void lanewise_half(int h, K&& k, A&&... a) {
#if SHARPSPLAT_SIMD
  auto parts = std::make_tuple(get_half(a, h)...);
  std::apply(k, parts);
  put_halves(h, parts, std::index_sequence_for<A...>{}, a...);
#else
  for (int l = h * HL; l < (h + 1) * HL; ++l) k(a[l]...);
#endif
}

// Horizontal any / sum over a segment, with the widest instructions the build targets; the
// scalar path sums in the same tree.
static inline bool any(const vi& m) {
#if SHARPSPLAT_SIMD && defined(__AVX512F__)
  __m512i x;
  std::memcpy(&x, &m, sizeof(x));
  return _mm512_test_epi32_mask(x, x) != 0;
#elif SHARPSPLAT_SIMD && defined(__AVX__)
  __m256i x;
  std::memcpy(&x, &m, sizeof(x));
  return !_mm256_testz_si256(x, x);
#elif SHARPSPLAT_SIMD
  int64_t q[2];
  std::memcpy(q, &m, sizeof(q));
  return (q[0] | q[1]) != 0;
#else
  int32_t o = 0;
  for (int l = 0; l < LANES; ++l) o |= m[l];
  return o != 0;
#endif
}
// Which halves of a segment mask have a set lane: bit 0 the first half, bit 1 the second
// (both bits whenever any lane is set without HALVES).
static inline int halves(const vi& m) {
#if SHARPSPLAT_SIMD && defined(__AVX512F__)
  __m512i x;
  std::memcpy(&x, &m, sizeof(x));
  const unsigned b = _mm512_test_epi32_mask(x, x);
  return (b & 0xFFu ? 1 : 0) | (b >> 8 ? 2 : 0);
#elif SHARPSPLAT_SIMD
  return any(m) ? 3 : 0;  // no halves at this width
#else
  int32_t lo = 0, hi = 0;
  for (int l = 0; l < LANES; ++l) (l < HL ? lo : hi) |= m[l];
  return (lo ? 1 : 0) | (hi ? 2 : 0);
#endif
}

static inline float hsum(const vf& v) {
#if SHARPSPLAT_SIMD && defined(__AVX512F__)
  __m512 x;
  std::memcpy(&x, &v, sizeof(x));
  return _mm512_reduce_add_ps(x);
#elif LANES == 16  // scalar: the tree of _mm512_reduce_add_ps (halves, quarters, pairs, one)
  float s8[8], s4[4];
  for (int l = 0; l < 8; ++l) s8[l] = v[l + 8] + v[l];
  for (int l = 0; l < 4; ++l) s4[l] = s8[l + 4] + s8[l];
  return (s4[0] + s4[2]) + (s4[1] + s4[3]);
#else
  float s = 0.f;
  for (int l = 0; l < LANES; ++l) s += v[l];
  return s;
#endif
}

// dst[i] += hsum(acc[i]) for i < NG (NG <= 16).
template <int NG>
static inline void add_hsums(float* dst, const vf* acc) {
#if SHARPSPLAT_SIMD && defined(__AVX512F__)
  // All NG sums at once with the tree of _mm512_reduce_add_ps, so each sum is bitwise the
  // same as that intrinsic's: halves (v[l + 8] + v[l]), quarters, pairs, then the last pair.
  static_assert(NG <= 16, "at most 16 sums");
  __m512 a[16];
  for (int i = 0; i < 16; ++i) a[i] = i < NG ? (__m512)acc[i] : _mm512_setzero_ps();
  __m512 p[8], q[4], u[2];
  for (int i = 0; i < 8; ++i)  // lanes 0-7: halves of a[2i], lanes 8-15: of a[2i+1]
    p[i] = _mm512_add_ps(_mm512_shuffle_f32x4(a[2 * i], a[2 * i + 1], 0xEE),
                         _mm512_shuffle_f32x4(a[2 * i], a[2 * i + 1], 0x44));
  for (int i = 0; i < 4; ++i)  // quarter j: the quarter sums of a[4i + j]
    q[i] = _mm512_add_ps(_mm512_shuffle_f32x4(p[2 * i], p[2 * i + 1], 0xDD),
                         _mm512_shuffle_f32x4(p[2 * i], p[2 * i + 1], 0x88));
  for (int i = 0; i < 2; ++i)  // quarter j, lanes 0-1: pairs of a[8i + j]; lanes 2-3: of a[8i + 4 + j]
    u[i] = _mm512_add_ps(_mm512_shuffle_ps(q[2 * i], q[2 * i + 1], 0xEE),
                         _mm512_shuffle_ps(q[2 * i], q[2 * i + 1], 0x44));
  // lane 4j + t: the sum of a[j + 4t]
  const __m512 w = _mm512_add_ps(_mm512_shuffle_ps(u[0], u[1], 0xDD), _mm512_shuffle_ps(u[0], u[1], 0x88));
  const __m512i idx = _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15);
  const __m512 s = _mm512_permutexvar_ps(idx, w);  // lane i: the sum of a[i]
  const __mmask16 m = (__mmask16)((1u << NG) - 1u);
  _mm512_mask_storeu_ps(dst, m, _mm512_add_ps(_mm512_maskz_loadu_ps(m, dst), s));
#else
  for (int i = 0; i < NG; ++i) dst[i] += hsum(acc[i]);
#endif
}

// exp on [-87, 0] (Cephes-style polynomial, ~1 ulp) in plain arithmetic, so it needs neither
// libm nor -ffast-math. Inputs are clamped to that range: below it every threshold here sees 0
// anyway, and a positive power (rounding only) is rejected by the caller.
template <class F>
static inline F vexp(F x) {
  x = sel(x < -87.f, bc<F>(-87.f), x);
  x = sel(x > 0.f, bc<F>(0.f), x);
  // Round to nearest with the 1.5 * 2^23 trick.
  F n = (x * 1.44269504088896341f + 12582912.0f) - 12582912.0f;
  F r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  F p = bc<F>(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  F y = p * r * r + r + 1.0f;
  auto bits = (to_int(n) + 127) << 23;
  return y * fbits(bits);
}

}  // namespace
