// The serial chain's compiled constants and the kernel pieces the dynamics kernels (_kernels.cpp) and the
// simulated servo (sim/_servo.cpp) share: SoA blocks of kBlock configurations, sin/cos, gravity g(q).
// The functions are in an anonymous namespace: each module (and each of _kernels' two units) compiles its own copy.
#pragma once

#include <nanobind/nanobind.h>

#include "_arrays.hpp"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <stdexcept>
#include <vector>

namespace nb = nanobind;

#define TW_SIMD _Pragma("omp simd")

// configurations per block (CMakeLists.txt sets it per instruction set: two vectors per loop)
#ifndef TW_BLOCK
#define TW_BLOCK 16
#endif
// bytes per vector of the hand-vectorized code (Vec below): CMakeLists.txt sets it per unit (64 in the AVX-512
// module's batched unit)
#ifndef TW_VECTOR_BYTES
#define TW_VECTOR_BYTES 32
#endif
#if defined(__AVX2__) || defined(__AVX512F__)
#include <immintrin.h>
#endif
// x86 before SSE4.1 (the baseline module) has no vector round and no 64-bit compare: sin/cos round and select
// through integer bits there
#if (defined(__x86_64__) || defined(__i386__)) && !defined(__SSE4_1__)
#define TW_SSE2_ONLY 1
#endif
#if TW_VECTOR_BYTES == 64 && defined(__AVX512F__)
#define TW_TRANSPOSE_8X8 1  // gather/scatter of full blocks by 8 x 8 transposes in registers
#elif TW_VECTOR_BYTES == 32 && defined(__AVX2__) && TW_BLOCK % 4 == 0
#define TW_TRANSPOSE_4X4 1  // the same by 4 x 4 transposes of 256-bit registers
#endif

// The types (named: the per-sample and the wide translation units of _kernels share them); the functions below
// are in an anonymous namespace, compiled by each unit with its own flags.
namespace torquewatch {

constexpr int kBlock = TW_BLOCK;  // configurations per block: two or four vectors per loop, independent chains in flight
constexpr int kMaxJoints = 16;
constexpr int kWideRows = 64;  // batched calls of this many rows or more run the batched unit (_kernels_wide.cpp)

struct Joint {
  double R[9];        // placement rotation, row-major: parent' <- child' (before the joint's own Rz(q))
  double p[3];        // placement translation in the parent' frame (m)
  double m;           // link mass (kg)
  double c[3];        // centre of mass in the joint frame (m)
  double mc[3];       // m * c
  double I[9];        // rotational inertia about the joint origin, joint frame, row-major (kg m^2)
  double armature;    // rotor inertia on the joint axis (kg m^2)
  double h_const[3];  // m c + M_child p_child: constant part of the subtree first moment
  // R as a signed permutation, when it is one to kPermutationTolerance (URDF placements of whole quarter turns,
  // e.g. rpy="1.57079632679 0 0"): row a of R has its +-1 in column col[a] with sign sgn[a]
  bool permutation;
  int col[3];
  double sgn[3];
  int row_of[3];  // the inverse permutation: col[row_of[b]] = b
};

// entries of a placement rotation within this of 0 or +-1 make it a signed permutation, applied as one (the
// gravity and seed_pf kernels: sign flips instead of a 3 x 3 product): a torque difference from the exact rotation
// of |R - P| |h g|, 3e-10 N·m for Baxter's "1.57079632679" (cos = 4.9e-12; the tests hold the kernels to Pinocchio
// at 1e-9 N·m)
constexpr double kPermutationTolerance = 1e-11;

struct Chain {
  int nq = 0;
  Joint J[kMaxJoints];
  double g[3];           // gravity in the base frame (m/s^2)
  double g0[3];          // R_0^T g: gravity in joint 0's frame before its rotation
  // joint 0 turns about gravity (g0 has no x, y: every arm on a level base): its rotation leaves g_0 = g0, and
  // nothing needs its angle's sin and cos
  bool first_axis_along_gravity;
  int first_angle;  // the first joint whose sin and cos the gravity recursion reads: 1 then, else 0
  double subtree_mass[kMaxJoints + 1];
  // a full block's transposes as index tables (the loops then compile to vector gathers with contiguous stores):
  // lane layout [j][l] (offset j kBlock + l) <- row layout (offset l nq + j), and back
  int32_t row_of_lane[kBlock * kMaxJoints];
  int32_t lane_of_row[kBlock * kMaxJoints];
};

bool gravity_rows_wide(const Chain& ch, const double* q, int n, double* out);
bool inverse_dynamics_rows_wide(const Chain& ch, const double* q, const double* qd, const double* qdd, int n,
                                double* out);
double seed_pf_rows(const Chain& ch, const double* q_ref, const double* tau, double sigma_q, double sigma_tau,
                    uint64_t seed, uint64_t step, int n, double* post, double* ll, double* prior, double* mean,
                    double* predicted);

}  // namespace torquewatch

namespace {

using namespace torquewatch;  // NOLINT: the shared types and constants

// array arguments: C-contiguous float64 through the buffer protocol (_arrays.hpp); Out* must be writable
using In1 = Array<const double, 1>;
using In2 = Array<const double, 2>;
using In3 = Array<const double, 3>;
using Out1 = Array<double, 1>;
using Out2 = Array<double, 2>;
using Out3 = Array<double, 3>;
using InRows = Array<const double>;  // (nq,) or (N, nq)
using OutRows = Array<double>;

// NaN or inf, tested on the exponent bits (all ones): -ffast-math may fold std::isfinite and comparisons with
// NaN away, but not integer tests
inline bool non_finite(double x) {
  constexpr uint64_t kExponentBits = 0x7FF0000000000000ull;
  return (__builtin_bit_cast(uint64_t, x) & kExponentBits) == kExponentBits;
}

// ---------------------------------------------------------------------------------------------
// Block helpers: gather (N, nq) rows into [nq][kBlock] lanes, padding the tail with zeros.
// Returns false when a value is NaN or inf.
#if TW_TRANSPOSE_8X8
// rows r[k] (8 values each) -> columns c[i] = (r[0][i], ..., r[7][i]): unpacks of row pairs, then two-source
// permutes of 128-bit pairs, then of 256-bit halves: 24 shuffles for 8 rows, in place of nq vector gathers
inline void transpose8x8(const __m512d (&r)[8], __m512d (&c)[8]) {
  __m512d t[8], u[8];
  for (int k = 0; k < 4; ++k) {  // t[2k]: even columns of rows 2k, 2k+1; t[2k+1]: odd columns
    t[2 * k] = _mm512_unpacklo_pd(r[2 * k], r[2 * k + 1]);
    t[2 * k + 1] = _mm512_unpackhi_pd(r[2 * k], r[2 * k + 1]);
  }
  const __m512i low_pairs = _mm512_setr_epi64(0, 1, 8, 9, 4, 5, 12, 13);
  const __m512i high_pairs = _mm512_setr_epi64(2, 3, 10, 11, 6, 7, 14, 15);
  for (int h = 0; h < 2; ++h)  // rows 4h..4h+3: u[4h] columns 0|4, u[4h+1] 2|6, u[4h+2] 1|5, u[4h+3] 3|7
    for (int odd = 0; odd < 2; ++odd) {
      u[4 * h + 2 * odd] = _mm512_permutex2var_pd(t[4 * h + odd], low_pairs, t[4 * h + 2 + odd]);
      u[4 * h + 2 * odd + 1] = _mm512_permutex2var_pd(t[4 * h + odd], high_pairs, t[4 * h + 2 + odd]);
    }
  constexpr int kColumnOf[4] = {0, 2, 1, 3};  // u[k] and u[k + 4] hold columns kColumnOf[k] | kColumnOf[k] + 4
  for (int k = 0; k < 4; ++k) {
    c[kColumnOf[k]] = _mm512_shuffle_f64x2(u[k], u[k + 4], 0x44);
    c[kColumnOf[k] + 4] = _mm512_shuffle_f64x2(u[k], u[k + 4], 0xEE);
  }
}
#endif

#if defined(__AVX2__)
// lanes 0..3 of a row segment starting at joint `first`: all ones where first + i < nq (maskload / maskstore)
inline __m256i row_segment_mask(int nq, int first) {
  const __m256i index = _mm256_setr_epi64x(0, 1, 2, 3);
  return _mm256_cmpgt_epi64(_mm256_set1_epi64x(nq - first), index);
}
#endif
#if TW_TRANSPOSE_4X4
// rows r[k] (4 values each) -> columns c[i] = (r[0][i], ..., r[3][i]): unpacks of row pairs, then 128-bit
// halves; its own inverse
inline void transpose4x4(const __m256d (&r)[4], __m256d (&c)[4]) {
  const __m256d t0 = _mm256_unpacklo_pd(r[0], r[1]), t1 = _mm256_unpackhi_pd(r[0], r[1]);
  const __m256d t2 = _mm256_unpacklo_pd(r[2], r[3]), t3 = _mm256_unpackhi_pd(r[2], r[3]);
  c[0] = _mm256_permute2f128_pd(t0, t2, 0x20);
  c[1] = _mm256_permute2f128_pd(t1, t3, 0x20);
  c[2] = _mm256_permute2f128_pd(t0, t2, 0x31);
  c[3] = _mm256_permute2f128_pd(t1, t3, 0x31);
}
#endif

inline bool gather(const Chain& ch, const double* src, int n_rows, int row0, double (*dst)[kBlock]) {
  const int nq = ch.nq;
  const int valid = std::min(kBlock, n_rows - row0);
  uint64_t exponent_all_ones = 0;
#if TW_TRANSPOSE_8X8
  if (valid == kBlock && nq <= 8) {  // rows by masked loads (zeros past nq), 8 at a time
    const __mmask8 row_mask = static_cast<__mmask8>((1u << nq) - 1u);
    const __m512i exponent = _mm512_set1_epi64(0x7FF0000000000000ll);
    __mmask8 non_finite_lanes = 0;
    for (int g = 0; g < kBlock; g += 8) {
      __m512d r[8], c[8];
      for (int k = 0; k < 8; ++k) {
        r[k] = _mm512_maskz_loadu_pd(row_mask, src + static_cast<int64_t>(row0 + g + k) * nq);
        const __m512i bits = _mm512_and_si512(_mm512_castpd_si512(r[k]), exponent);
        non_finite_lanes |= _mm512_cmpeq_epi64_mask(bits, exponent);
      }
      transpose8x8(r, c);
      for (int j = 0; j < nq; ++j) _mm512_store_pd(dst[j] + g, c[j]);
    }
    return non_finite_lanes == 0;
  }
#endif
#if TW_TRANSPOSE_4X4
  if (valid == kBlock && nq <= 8) {  // rows by masked loads (zeros past nq), 4 rows x 4 joints at a time
    const __m256i exponent = _mm256_set1_epi64x(0x7FF0000000000000ll);
    __m256i non_finite_bits = _mm256_setzero_si256();
    for (int first = 0; first < nq; first += 4) {
      const __m256i mask = row_segment_mask(nq, first);
      for (int g = 0; g < kBlock; g += 4) {
        __m256d r[4], c[4];
        for (int k = 0; k < 4; ++k) {
          r[k] = _mm256_maskload_pd(src + static_cast<int64_t>(row0 + g + k) * nq + first, mask);
          const __m256i bits = _mm256_and_si256(_mm256_castpd_si256(r[k]), exponent);
          non_finite_bits = _mm256_or_si256(non_finite_bits, _mm256_cmpeq_epi64(bits, exponent));
        }
        transpose4x4(r, c);
        for (int j = first; j < std::min(nq, first + 4); ++j) _mm256_storeu_pd(dst[j] + g, c[j - first]);
      }
    }
    return _mm256_testz_si256(non_finite_bits, non_finite_bits) != 0;
  }
#endif
  if (valid == kBlock) {
    const double* base = src + static_cast<int64_t>(row0) * nq;
    // finiteness over the block's contiguous kBlock * nq values (one vector reduction), then the transpose
    _Pragma("omp simd reduction(|:exponent_all_ones)") for (int i = 0; i < kBlock * nq; ++i)
      exponent_all_ones |= static_cast<uint64_t>(non_finite(base[i]));
    double* lanes = dst[0];
    TW_SIMD for (int o = 0; o < kBlock * nq; ++o) lanes[o] = base[ch.row_of_lane[o]];
  } else {
    for (int j = 0; j < nq; ++j)
      for (int l = 0; l < kBlock; ++l) {
        const double v = l < valid ? src[(row0 + l) * nq + j] : 0.0;
        exponent_all_ones |= static_cast<uint64_t>(non_finite(v));
        dst[j][l] = v;
      }
  }
  return exponent_all_ones == 0;
}

inline void scatter(const Chain& ch, const double (*src)[kBlock], int n_rows, int row0, double* dst) {
  const int nq = ch.nq;
  const int valid = std::min(kBlock, n_rows - row0);
#if TW_TRANSPOSE_8X8
  if (valid == kBlock && nq <= 8) {  // the gather's transpose back, rows by masked stores
    const __mmask8 row_mask = static_cast<__mmask8>((1u << nq) - 1u);
    for (int g = 0; g < kBlock; g += 8) {
      __m512d c[8], r[8];
      for (int j = 0; j < 8; ++j) c[j] = j < nq ? _mm512_load_pd(src[j] + g) : _mm512_setzero_pd();
      transpose8x8(c, r);
      for (int k = 0; k < 8; ++k) _mm512_mask_storeu_pd(dst + static_cast<int64_t>(row0 + g + k) * nq, row_mask, r[k]);
    }
    return;
  }
#endif
#if TW_TRANSPOSE_4X4
  if (valid == kBlock && nq <= 8) {  // the gather's transpose back
    // rows in order, each as whole 4-wide stores whose lanes past the row's end fall on the block's next rows
    // (written after it); only where they would fall past the block's end (into rows not read yet when out is q)
    // a masked store (slow on AMD's cores: tens of micro-ops)
    __m256d r[2][kBlock];
    for (int first = 0, half = 0; first < nq; first += 4, ++half)
      for (int g = 0; g < kBlock; g += 4) {
        __m256d c[4];
        for (int i = 0; i < 4; ++i) c[i] = first + i < nq ? _mm256_loadu_pd(src[first + i] + g) : _mm256_setzero_pd();
        transpose4x4(c, reinterpret_cast<__m256d(&)[4]>(r[half][g]));
      }
    const int64_t end = static_cast<int64_t>(row0 + kBlock) * nq;
    for (int k = 0; k < kBlock; ++k)
      for (int first = 0, half = 0; first < nq; first += 4, ++half) {
        const int64_t at = static_cast<int64_t>(row0 + k) * nq + first;
        if (at + 4 <= end)
          _mm256_storeu_pd(dst + at, r[half][k]);
        else
          _mm256_maskstore_pd(dst + at, row_segment_mask(nq, first), r[half][k]);
      }
    return;
  }
#endif
  if (valid == kBlock) {
    double* base = dst + static_cast<int64_t>(row0) * nq;
    const double* lanes = src[0];
    TW_SIMD for (int i = 0; i < kBlock * nq; ++i) base[i] = lanes[ch.lane_of_row[i]];
    return;
  }
  for (int l = 0; l < valid; ++l)
    for (int j = 0; j < nq; ++j) dst[(row0 + l) * nq + j] = src[j][l];
}

// Branchless sin and cos (vectorizable; libm's scalar sincos is not): Cody-Waite reduction by pi/2
// and fdlibm's minimax kernels on [-pi/4, pi/4]. Error ~1 ulp for |x| < 1e5 rad.
// x + 1.5 2^52 for an integer |x| < 2^51 is exact and holds x + 2^51 in its mantissa's bits
constexpr double kIntegerShift = 0x1.8p52;
// an integer 0 <= v < 2^52 as a double, exactly, without a 64-bit integer conversion (AVX-512DQ's alone): v's bits
// as the mantissa of 2^52 + v, less 2^52
inline double small_uint_to_double(uint64_t v) {
  return __builtin_bit_cast(double, v | 0x4330000000000000ull) - 0x1.0p52;
}

inline void sincos_lane(double x, double& s_out, double& c_out) {
  constexpr double kTwoOverPi = 0.636619772367581343076;
  constexpr double kPio2Hi = 1.57079632673412561417e+00;  // first 33 bits of pi/2
  constexpr double kPio2Lo = 6.07710050650619224932e-11;  // pi/2 - kPio2Hi
#if !TW_SSE2_ONLY
  const double n = std::nearbyint(x * kTwoOverPi);  // a vector round (roundpd, frintn)
#else  // SSE2 has no vector round: x 2/pi + 1.5 2^52 rounds to an integer in the mantissa (to nearest, as above),
       // read back through the integer bits (a subtraction of the shift itself fast-math would fold away)
  const uint64_t rounded = __builtin_bit_cast(uint64_t, x * kTwoOverPi + kIntegerShift) & 0x000FFFFFFFFFFFFFull;
  const double n = small_uint_to_double(rounded) - 0x1.0p51;
#endif
  const double r = (x - n * kPio2Hi) - n * kPio2Lo;
  const double z = r * r;
  const double sr = r + r * z * (-1.66666666666666324348e-01 + z * (8.33333333332248946124e-03 +
                    z * (-1.98412698298579493134e-04 + z * (2.75573137070700676789e-06 +
                    z * (-2.50507602534068634195e-08 + z * 1.58969099521155010221e-10)))));
  const double cr = 1.0 - 0.5 * z + z * z * (4.16666666666666019037e-02 + z * (-1.38888888888741095749e-03 +
                    z * (2.48015872894767294178e-05 + z * (-2.75573143513906633035e-07 +
                    z * (2.08757232129817482790e-09 + z * -1.13596475577881948265e-11)))));
  // quadrant n mod 4: odd swaps sin and cos; bit 1 flips sin's sign, bit 1 of n + 1 (= bit 1 xor bit 0) cos's.
  // n's low bits from the mantissa of n + 1.5 2^52 (exact for |n| < 2^51; its mantissa holds n + 2^51, which is
  // n mod 4 in its low bits): a double-to-int64 conversion has no vector instruction before AVX-512
  const uint64_t quadrant = __builtin_bit_cast(uint64_t, n + kIntegerShift);
  const uint64_t odd = quadrant << 63;
  const uint64_t sin_sign = (quadrant >> 1) << 63;
  const uint64_t cos_sign = sin_sign ^ odd;
#if !TW_SSE2_ONLY
  const bool swap = odd != 0;  // a 64-bit compare and blends
  const double s = swap ? cr : sr;
  const double c = swap ? sr : cr;
#else  // SSE2 has no 64-bit compare: the select by an all-ones mask from the low bit
  const uint64_t swap_mask = 0 - (quadrant & 1u), sr_bits = __builtin_bit_cast(uint64_t, sr);
  const uint64_t exchanged = (sr_bits ^ __builtin_bit_cast(uint64_t, cr)) & swap_mask;
  const double s = __builtin_bit_cast(double, sr_bits ^ exchanged);
  const double c = __builtin_bit_cast(double, __builtin_bit_cast(uint64_t, cr) ^ exchanged);
#endif
  s_out = __builtin_bit_cast(double, __builtin_bit_cast(uint64_t, s) ^ sin_sign);
  c_out = __builtin_bit_cast(double, __builtin_bit_cast(uint64_t, c) ^ cos_sign);
}

// Natural log of a positive finite double, vectorizable: x = 2^k m with m in [sqrt(2)/2, sqrt(2)),
// then fdlibm's log kernel (error < 1 ulp).
inline double log_lane(double x) {
  const uint64_t bits = __builtin_bit_cast(uint64_t, x);
  double k = small_uint_to_double(bits >> 52) - 1023.0;  // x > 0: the biased exponent
  double m = __builtin_bit_cast(double, (bits & 0x000FFFFFFFFFFFFFull) | 0x3FF0000000000000ull);
  const bool big = m > 1.41421356237309504880;
  m = big ? 0.5 * m : m;
  k = big ? k + 1.0 : k;
  const double f = m - 1.0;
  const double s = f / (2.0 + f);
  const double z = s * s, w = z * z;
  const double t1 = w * (3.999999999940941908e-01 + w * (2.222219843214978396e-01 + w * 1.531383769920937332e-01));
  const double t2 = z * (6.666666666666735130e-01 + w * (2.857142874366239149e-01 +
                    w * (1.818357216161805012e-01 + w * 1.479819860511658591e-01)));
  const double hfsq = 0.5 * f * f;
  return k * 6.93147180369123816490e-01 - ((hfsq - (s * (hfsq + t2 + t1) + k * 1.90821492927058770002e-10)) - f);
}

// L lanes: kBlock for the batched kernels, 1 for the servo's single configuration
template <int L = kBlock>
inline void sincos_block(int nq, const double (*q)[L], double (*cs)[L], double (*sn)[L]) {
  // the block's nq L values as one loop (the rows are contiguous): independent polynomials of consecutive joints
  // in flight together
  const double* qv = q[0];
  double *cv = cs[0], *sv = sn[0];
  TW_SIMD for (int i = 0; i < nq * L; ++i) sincos_lane(qv[i], sv[i], cv[i]);
}

// ---------------------------------------------------------------------------------------------
// A block's lanes as whole vectors (GCC vector extensions) of TW_VECTOR_BYTES. Recursions written over these keep
// their running values in registers from joint to joint, where loops over the lanes at each joint would store
// and reload them at every joint. The same code runs on plain doubles for the servo's one configuration.
typedef double Vec __attribute__((vector_size(TW_VECTOR_BYTES)));
constexpr int kVecLanes = TW_VECTOR_BYTES / 8;
static_assert(kBlock % kVecLanes == 0, "a block holds whole vectors");

template <typename V>
inline V load_lanes(const double* p) {
  V v;
  std::memcpy(&v, p, sizeof v);
  return v;
}
template <typename V>
inline void store_lanes(double* p, V v) {
  std::memcpy(p, &v, sizeof v);
}
template <typename V>
inline V splat(double x) {
  return V{} + x;
}
// component `axis` (0, 1, 2; uniform across lanes, so a select rather than an indexed array in memory) of (x, y, z)
template <typename V>
inline V component(int axis, const V& x, const V& y, const V& z) {
  return axis == 0 ? x : (axis == 1 ? y : z);
}

// ---------------------------------------------------------------------------------------------
// Gravity torque g(q) for one block of L lanes (kBlock, or 1 for the servo), over values V of several lanes
// (Vec) or one (double); L / lanes of V independent recursions in flight.
//   forward:  gravity vector in each joint frame, g_j = Rz(q_j)^T R_j^T g_{j-1}
//   backward: subtree first moment h_j = m_j c_j + M_{j+1} p_{j+1} + R_{j+1} Rz(q_{j+1}) h_{j+1}
//   torque:   g(q)_j = dV/dq_j = -e_z . (h_j x g_j)
// Only g_j's x and y (for the backward pass) and the torques go to memory.
template <typename V, int L>
void gravity_recursion(const Chain& ch, const double (*cs)[L], const double (*sn)[L], double (*tau)[L]) {
  constexpr int lanes = static_cast<int>(sizeof(V) / sizeof(double)), nv = L / lanes;
  static_assert(L % lanes == 0, "whole values per block");
  const int nq = ch.nq;
  V gx[kMaxJoints][nv], gy[kMaxJoints][nv];
  V px[nv], py[nv], pz[nv];  // g_{j-1}, then g_j
  for (int j = 0; j < nq; ++j) {
    const Joint& Jj = ch.J[j];
    const double* R = Jj.R;
    for (int v = 0; v < nv; ++v) {
      V vx, vy, vz;
      if (j == 0) {  // v = R_0^T g is a constant
        vx = splat<V>(ch.g0[0]);
        vy = splat<V>(ch.g0[1]);
        vz = splat<V>(ch.g0[2]);
      } else if (Jj.permutation) {  // v = R^T p: v_b = sgn[a] p_a for the row a with col[a] = b
        const int a0 = Jj.row_of[0], a1 = Jj.row_of[1], a2 = Jj.row_of[2];
        vx = Jj.sgn[a0] * component(a0, px[v], py[v], pz[v]);
        vy = Jj.sgn[a1] * component(a1, px[v], py[v], pz[v]);
        vz = Jj.sgn[a2] * component(a2, px[v], py[v], pz[v]);
      } else {
        vx = R[0] * px[v] + R[3] * py[v] + R[6] * pz[v];  // v = R^T p
        vy = R[1] * px[v] + R[4] * py[v] + R[7] * pz[v];
        vz = R[2] * px[v] + R[5] * py[v] + R[8] * pz[v];
      }
      if (j == 0 && ch.first_axis_along_gravity) {  // Rz(q)^T (0, 0, z) = (0, 0, z): cs[0], sn[0] unused
        gx[j][v] = px[v] = splat<V>(0.0);
        gy[j][v] = py[v] = splat<V>(0.0);
      } else {
        const V c = load_lanes<V>(cs[j] + v * lanes), s = load_lanes<V>(sn[j] + v * lanes);
        gx[j][v] = px[v] = c * vx + s * vy;  // Rz(q)^T v
        gy[j][v] = py[v] = -s * vx + c * vy;
      }
      pz[v] = vz;
    }
  }
  V hx[nv], hy[nv], hz[nv];
  for (int j = nq - 1; j >= 0; --j) {
    const Joint& Jj = ch.J[j];
    for (int v = 0; v < nv; ++v) {
      if (j == nq - 1) {
        hx[v] = splat<V>(Jj.h_const[0]);
        hy[v] = splat<V>(Jj.h_const[1]);
        hz[v] = splat<V>(Jj.h_const[2]);
      } else {
        const Joint& Jc = ch.J[j + 1];
        const double* R = Jc.R;
        const V c = load_lanes<V>(cs[j + 1] + v * lanes), s = load_lanes<V>(sn[j + 1] + v * lanes);
        const V ux = c * hx[v] - s * hy[v];  // u = Rz(q_child) h_child
        const V uy = s * hx[v] + c * hy[v];
        const V uz = hz[v];
        if (Jc.permutation) {  // h = h_const + R u: (R u)_a = sgn[a] u_col[a]
          hx[v] = Jj.h_const[0] + Jc.sgn[0] * component(Jc.col[0], ux, uy, uz);
          hy[v] = Jj.h_const[1] + Jc.sgn[1] * component(Jc.col[1], ux, uy, uz);
          hz[v] = Jj.h_const[2] + Jc.sgn[2] * component(Jc.col[2], ux, uy, uz);
        } else {
          hx[v] = Jj.h_const[0] + R[0] * ux + R[1] * uy + R[2] * uz;
          hy[v] = Jj.h_const[1] + R[3] * ux + R[4] * uy + R[5] * uz;
          hz[v] = Jj.h_const[2] + R[6] * ux + R[7] * uy + R[8] * uz;
        }
      }
      store_lanes<V>(tau[j] + v * lanes, hy[v] * gx[j][v] - hx[v] * gy[j][v]);
    }
  }
}

template <int L = kBlock>
void gravity_block(const Chain& ch, const double (*cs)[L], const double (*sn)[L], double (*tau)[L]) {
  if constexpr (L % kVecLanes == 0) {
    gravity_recursion<Vec, L>(ch, cs, sn, tau);
  } else {
    gravity_recursion<double, L>(ch, cs, sn, tau);
  }
}

// ---------------------------------------------------------------------------------------------
Chain make_chain(const In3& R, const In2& p, const In1& mass, const In2& com, const In3& inertia, const In1& armature,
                 const In1& gravity) {
  const int nq = static_cast<int>(mass.shape(0));
  if (nq < 1 || nq > kMaxJoints) throw std::invalid_argument("chain must have 1..16 joints");
  Chain ch;
  ch.nq = nq;
  for (int k = 0; k < 3; ++k) ch.g[k] = gravity(k);
  ch.subtree_mass[nq] = 0.0;
  for (int j = nq - 1; j >= 0; --j) ch.subtree_mass[j] = ch.subtree_mass[j + 1] + mass(j);
  for (int j = 0; j < nq; ++j) {
    Joint& Jj = ch.J[j];
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) {
        Jj.R[3 * a + b] = R(j, a, b);
        Jj.I[3 * a + b] = inertia(j, a, b);
      }
    Jj.m = mass(j);
    Jj.armature = armature(j);
    for (int k = 0; k < 3; ++k) {
      Jj.p[k] = p(j, k);
      Jj.c[k] = com(j, k);
      Jj.mc[k] = Jj.m * Jj.c[k];
    }
  }
  for (int j = 0; j < nq; ++j)
    for (int k = 0; k < 3; ++k)
      ch.J[j].h_const[k] = ch.J[j].mc[k] + (j + 1 < nq ? ch.subtree_mass[j + 1] * ch.J[j + 1].p[k] : 0.0);
  for (int j = 0; j < nq; ++j) {
    Joint& Jj = ch.J[j];
    Jj.permutation = true;
    for (int a = 0; a < 3; ++a) {
      Jj.col[a] = Jj.row_of[a] = a;
      Jj.sgn[a] = 1.0;
    }
    int used = 0;
    for (int a = 0; a < 3 && Jj.permutation; ++a) {
      int found = -1;
      for (int b = 0; b < 3; ++b) {
        const double x = Jj.R[3 * a + b];
        if (std::fabs(std::fabs(x) - 1.0) <= kPermutationTolerance) {
          if (found >= 0) Jj.permutation = false;
          found = b;
          Jj.sgn[a] = x > 0 ? 1.0 : -1.0;
        } else if (std::fabs(x) > kPermutationTolerance) {
          Jj.permutation = false;
        }
      }
      if (found < 0 || (used & (1 << found))) Jj.permutation = false;
      if (found >= 0) used |= 1 << found;
      Jj.col[a] = found < 0 ? 0 : found;
    }
    if (Jj.permutation)
      for (int a = 0; a < 3; ++a) Jj.row_of[Jj.col[a]] = a;
  }
  for (int j = 0; j < nq; ++j)
    for (int l = 0; l < kBlock; ++l) {
      ch.row_of_lane[j * kBlock + l] = l * nq + j;
      ch.lane_of_row[l * nq + j] = j * kBlock + l;
    }
  // joint 0's gravity before its own rotation, R_0^T g: the same for every configuration
  for (int a = 0; a < 3; ++a)
    ch.g0[a] = ch.J[0].R[a] * ch.g[0] + ch.J[0].R[3 + a] * ch.g[1] + ch.J[0].R[6 + a] * ch.g[2];
  ch.first_axis_along_gravity = ch.g0[0] == 0.0 && ch.g0[1] == 0.0;
  ch.first_angle = ch.first_axis_along_gravity ? 1 : 0;
  return ch;
}

// ---------------------------------------------------------------------------------------------
// A dual number a + b eps with eps^2 = 0 (forward-mode derivative): rnea_block on Dual lanes differentiates the
// recursion along a direction (the momentum observer's terms, _kernels.cpp)
struct Dual {
  double a = 0.0, b = 0.0;
  Dual() = default;
  Dual(double value) : a(value) {}  // NOLINT: constants lift to Dual
  Dual(double value, double derivative) : a(value), b(derivative) {}
};
inline Dual operator+(Dual x, Dual y) { return {x.a + y.a, x.b + y.b}; }
inline Dual operator-(Dual x, Dual y) { return {x.a - y.a, x.b - y.b}; }
inline Dual operator-(Dual x) { return {-x.a, -x.b}; }
inline Dual operator*(Dual x, Dual y) { return {x.a * y.a, x.a * y.b + x.b * y.a}; }
inline Dual operator*(double x, Dual y) { return {x * y.a, x * y.b}; }
inline Dual operator*(Dual x, double y) { return {x.a * y, x.b * y}; }
inline Dual& operator+=(Dual& x, Dual y) { return x = x + y; }

// Inverse dynamics (RNEA, classical Newton-Euler in joint frames) for one block of L configurations (scalar type
// T: double, or Dual for derivatives):
//   tau = M(q) qdd + C(q, qd) qd + g(q) (+ armature * qdd, as Pinocchio's rnea); without the g(q) term when
//   with_gravity is false
template <class T = double, int L = kBlock>
void rnea_block(const Chain& ch, const T (*cs)[L], const T (*sn)[L], const T (*qd)[L], const T (*qdd)[L],
                bool with_gravity, T (*tau)[L]) {
  const int nq = ch.nq;
  alignas(64) T fx[kMaxJoints][L], fy[kMaxJoints][L], fz[kMaxJoints][L];
  alignas(64) T nx[kMaxJoints][L], ny[kMaxJoints][L], nz[kMaxJoints][L];
  // parent state (in the parent frame): angular velocity w, angular acceleration al, classical
  // linear acceleration a of the frame origin; the base accelerates at -g (gravity trick).
  alignas(64) T wx[L], wy[L], wz[L];
  alignas(64) T alx[L], aly[L], alz[L];
  alignas(64) T ax[L], ay[L], az[L];
  const double base_x = with_gravity ? -ch.g[0] : 0.0, base_y = with_gravity ? -ch.g[1] : 0.0,
               base_z = with_gravity ? -ch.g[2] : 0.0;
  TW_SIMD for (int l = 0; l < L; ++l) {
    wx[l] = wy[l] = wz[l] = 0.0;
    alx[l] = aly[l] = alz[l] = 0.0;
    ax[l] = base_x;
    ay[l] = base_y;
    az[l] = base_z;
  }
  for (int j = 0; j < nq; ++j) {
    const Joint& Jj = ch.J[j];
    const double* R = Jj.R;
    const double px = Jj.p[0], py = Jj.p[1], pz = Jj.p[2];
    const double m = Jj.m, cx = Jj.c[0], cy = Jj.c[1], cz = Jj.c[2];
    const double* I = Jj.I;
    TW_SIMD for (int l = 0; l < L; ++l) {
      const T c = cs[j][l], s = sn[j][l];
      // t = a + al x p + w x (w x p)  (acceleration of the child origin, parent frame)
      const T wpx = wy[l] * pz - wz[l] * py;
      const T wpy = wz[l] * px - wx[l] * pz;
      const T wpz = wx[l] * py - wy[l] * px;
      const T tx = ax[l] + (aly[l] * pz - alz[l] * py) + (wy[l] * wpz - wz[l] * wpy);
      const T ty = ay[l] + (alz[l] * px - alx[l] * pz) + (wz[l] * wpx - wx[l] * wpz);
      const T tz = az[l] + (alx[l] * py - aly[l] * px) + (wx[l] * wpy - wy[l] * wpx);
      // rotate w, al, t into the child frame: E = (R Rz(q))^T
      const T rwx = R[0] * wx[l] + R[3] * wy[l] + R[6] * wz[l];
      const T rwy = R[1] * wx[l] + R[4] * wy[l] + R[7] * wz[l];
      const T rwz = R[2] * wx[l] + R[5] * wy[l] + R[8] * wz[l];
      const T ralx = R[0] * alx[l] + R[3] * aly[l] + R[6] * alz[l];
      const T raly = R[1] * alx[l] + R[4] * aly[l] + R[7] * alz[l];
      const T ralz = R[2] * alx[l] + R[5] * aly[l] + R[8] * alz[l];
      const T rtx = R[0] * tx + R[3] * ty + R[6] * tz;
      const T rty = R[1] * tx + R[4] * ty + R[7] * tz;
      const T rtz = R[2] * tx + R[5] * ty + R[8] * tz;
      const T v = qd[j][l], acc = qdd[j][l];
      const T Wx = c * rwx + s * rwy;
      const T Wy = -s * rwx + c * rwy;
      const T Wz = rwz + v;
      const T Ax = c * ralx + s * raly + Wy * v;  // + w x (e_z qd)
      const T Ay = -s * ralx + c * raly - Wx * v;
      const T Az = ralz + acc;
      const T Lx = c * rtx + s * rty;
      const T Ly = -s * rtx + c * rty;
      const T Lz = rtz;
      // link force: f = m (a + al x c + w x (w x c))
      const T wcx = Wy * cz - Wz * cy, wcy = Wz * cx - Wx * cz, wcz = Wx * cy - Wy * cx;
      fx[j][l] = m * (Lx + (Ay * cz - Az * cy) + (Wy * wcz - Wz * wcy));
      fy[j][l] = m * (Ly + (Az * cx - Ax * cz) + (Wz * wcx - Wx * wcz));
      fz[j][l] = m * (Lz + (Ax * cy - Ay * cx) + (Wx * wcy - Wy * wcx));
      // link moment about the origin: n = I al + w x (I w) + m c x a
      const T Iwx = I[0] * Wx + I[1] * Wy + I[2] * Wz;
      const T Iwy = I[3] * Wx + I[4] * Wy + I[5] * Wz;
      const T Iwz = I[6] * Wx + I[7] * Wy + I[8] * Wz;
      nx[j][l] = I[0] * Ax + I[1] * Ay + I[2] * Az + (Wy * Iwz - Wz * Iwy) + m * (cy * Lz - cz * Ly);
      ny[j][l] = I[3] * Ax + I[4] * Ay + I[5] * Az + (Wz * Iwx - Wx * Iwz) + m * (cz * Lx - cx * Lz);
      nz[j][l] = I[6] * Ax + I[7] * Ay + I[8] * Az + (Wx * Iwy - Wy * Iwx) + m * (cx * Ly - cy * Lx);
      wx[l] = Wx; wy[l] = Wy; wz[l] = Wz;
      alx[l] = Ax; aly[l] = Ay; alz[l] = Az;
      ax[l] = Lx; ay[l] = Ly; az[l] = Lz;
    }
  }
  // backward: F_j += X_{j+1} F_{j+1}, N_j += X_{j+1} N_{j+1} + p_{j+1} x (X_{j+1} F_{j+1})
  for (int j = nq - 1; j >= 0; --j) {
    const double arm = ch.J[j].armature;
    TW_SIMD for (int l = 0; l < L; ++l) tau[j][l] = nz[j][l] + arm * qdd[j][l];
    if (j == 0) break;
    const Joint& Jj = ch.J[j];
    const double* R = Jj.R;
    const double px = Jj.p[0], py = Jj.p[1], pz = Jj.p[2];
    TW_SIMD for (int l = 0; l < L; ++l) {
      const T c = cs[j][l], s = sn[j][l];
      const T ufx = c * fx[j][l] - s * fy[j][l], ufy = s * fx[j][l] + c * fy[j][l], ufz = fz[j][l];
      const T unx = c * nx[j][l] - s * ny[j][l], uny = s * nx[j][l] + c * ny[j][l], unz = nz[j][l];
      const T Fx = R[0] * ufx + R[1] * ufy + R[2] * ufz;
      const T Fy = R[3] * ufx + R[4] * ufy + R[5] * ufz;
      const T Fz = R[6] * ufx + R[7] * ufy + R[8] * ufz;
      const T Nx = R[0] * unx + R[1] * uny + R[2] * unz;
      const T Ny = R[3] * unx + R[4] * uny + R[5] * unz;
      const T Nz = R[6] * unx + R[7] * uny + R[8] * unz;
      fx[j - 1][l] += Fx;
      fy[j - 1][l] += Fy;
      fz[j - 1][l] += Fz;
      nx[j - 1][l] += Nx + (py * Fz - pz * Fy);
      ny[j - 1][l] += Ny + (pz * Fx - px * Fz);
      nz[j - 1][l] += Nz + (px * Fy - py * Fx);
    }
  }
}

// ---------------------------------------------------------------------------------------------
// Counter-based random numbers (the SplitMix64 sequence, indexed): value = f(key, index), no hidden state, so
// draws are reproducible from (seed, step) and independent of how the work is split into blocks.
inline uint64_t mix64(uint64_t z) {
  z += 0x9E3779B97F4A7C15ull;
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}
inline double uniform_open(uint64_t key, uint64_t index) {  // in (0, 1)
  // the 53 random bits as a double in two exact parts (vectorizable without AVX-512DQ's conversion): their sum,
  // and the sum with 0.5, round once as double(bits) + 0.5 does, however they are associated
  const uint64_t bits = mix64(key + index * 0x9E3779B97F4A7C15ull) >> 11;
  return (small_uint_to_double(bits >> 26) * 0x1.0p26 + small_uint_to_double(bits & 0x3FFFFFFull) + 0.5) * 0x1.0p-53;
}
inline uint64_t step_key(uint64_t seed, uint64_t step) { return mix64(seed ^ mix64(step + 0x51ED27ull)); }
constexpr uint64_t kRedrawStream = 0xA5A5A5A5DEADBEEFull;
constexpr uint64_t kResampleStream = 0x0123456789ABCDEFull;
constexpr double kTwoPi = 6.283185307179586476925286766559;

// Standard normal truncated to [-3, 3]: Box-Muller (both outputs) on counter-based uniforms; a draw outside
// (0.27 %) is redrawn from a separate stream until it falls inside.
// Two uniforms in (0, 1) with 32-bit resolution from one hash (enough for particle noise).
inline void uniform_pair(uint64_t key, uint64_t index, double& u1, double& u2) {
  const uint64_t bits = mix64(key + index * 0x9E3779B97F4A7C15ull);
  u1 = (small_uint_to_double(bits >> 32) + 0.5) * 0x1.0p-32;
  u2 = (small_uint_to_double(bits & 0xFFFFFFFFull) + 0.5) * 0x1.0p-32;
}

void truncated_normal(uint64_t key, int64_t count, double* out) {
  // pairs in chunks of kBlock, the last one through a buffer: every Box-Muller pair comes from the same vector
  // code (a loop's scalar remainder would round differently, and the two builds of _kernels split a loop
  // differently); the few redraws outside +-3 below are scalar code, the same in both builds
  const int64_t pairs = (count + 1) / 2;
  for (int64_t first = 0; first < pairs; first += kBlock) {
    alignas(64) double even[kBlock], odd[kBlock];
    TW_SIMD for (int l = 0; l < kBlock; ++l) {
      double u1, u2, s, c;
      uniform_pair(key, static_cast<uint64_t>(first + l), u1, u2);
      const double radius = std::sqrt(-2.0 * log_lane(u1));
      sincos_lane(kTwoPi * u2, s, c);
      even[l] = radius * c;
      odd[l] = radius * s;
    }
    double* to = out + 2 * first;
    if (2 * (first + kBlock) <= count) {
      TW_SIMD for (int l = 0; l < kBlock; ++l) {
        to[2 * l] = even[l];
        to[2 * l + 1] = odd[l];
      }
    } else {
      for (int64_t i = 0; i < count - 2 * first; ++i) to[i] = (i % 2 == 0) ? even[i / 2] : odd[i / 2];
    }
  }
  const uint64_t redraw_key = key ^ kRedrawStream;
  constexpr int64_t kScan = 64;  // find the few draws outside +-3 by a vectorized max per chunk
  for (int64_t start = 0; start < count; start += kScan) {
    const int64_t stop = std::min(count, start + kScan);
    double largest = 0.0;
    TW_SIMD for (int64_t i = start; i < stop; ++i) largest = std::max(largest, std::fabs(out[i]));
    if (largest <= 3.0) continue;
    for (int64_t i = start; i < stop; ++i) {
      uint64_t attempt = 0;
      while (std::fabs(out[i]) > 3.0) {
        double u1, u2;
        uniform_pair(redraw_key, (static_cast<uint64_t>(i) << 20) + attempt++, u1, u2);
        out[i] = std::sqrt(-2.0 * log_lane(u1)) * std::cos(kTwoPi * u2);
      }
    }
  }
}



// ---------------------------------------------------------------------------------------------
// Systematic resampling, shared by the seed's filter and the contact filter.
// The cumulative weights cdf_i = sum_{m <= i} exp(ll_m - max_ll), summed in order; returns their total.
inline double cumulative_weights(const double* ll, double max_ll, int64_t n, double* cdf, double* weights = nullptr) {
  TW_SIMD for (int64_t i = 0; i < n; ++i) cdf[i] = std::exp(ll[i] - max_ll);  // vectorized, then summed
  if (weights != nullptr) std::copy(cdf, cdf + n, weights);  // the weights themselves, when asked for
  double total = 0.0;
  for (int64_t i = 0; i < n; ++i) {
    total += cdf[i];
    cdf[i] = total;
  }
  return total;
}

// u_k = (u0 + k) scale, scale = cdf_{n-1} / n: index[k] is the first particle i with cdf_i >= u_k (the last
// one, should rounding put u_k above cdf_{n-1}). No search loop, whose exit branch mispredicts about once per
// particle: count_i = #{k : u_k <= cdf_i} in one vector pass (a floor, then the exact comparisons with the
// neighbouring u_k), particle i + 1's first copy marked at count_i, and a running max over the marks.
// A total weight of 0 (every log-likelihood -inf), inf, NaN or below 1e-290 has no resampling: every index is 0
// (the search loop's result before). The corrections compare (u0 + k) scale with c as written; the tests hold them to numpy's searchsorted at the
// boundaries, which would catch a reassociation by the compiler.
inline void systematic_indices(const double* cdf, int64_t n, double u0, int32_t* index) {
  if (n < 1) return;
  const double total = cdf[n - 1], rows = static_cast<double>(n);
  // not finite, not positive, or so small that n / total would overflow (the filters' totals are >= 1: their
  // weights are relative to the largest)
  if (non_finite(total) || total < 1e-290) {
    std::fill(index, index + n, 0);
    return;
  }
  const double scale = total / rows, inv_scale = rows / total;
  std::vector<int32_t> count(static_cast<size_t>(n));
  TW_SIMD for (int64_t i = 0; i < n; ++i) {
    const double c = cdf[i];
    double k = std::min(std::max(std::floor(c * inv_scale - u0) + 1.0, 0.0), rows);  // within 1 of the count
    k = (k > 0.0 && (u0 + (k - 1.0)) * scale > c) ? k - 1.0 : k;
    k = (k < rows && (u0 + k) * scale <= c) ? k + 1.0 : k;
    count[i] = static_cast<int32_t>(k);
  }
  std::fill(index, index + n, 0);
  for (int64_t i = 1; i < n; ++i)  // increasing i: a later mark at the same place is the particle copied
    if (count[i - 1] < n) index[count[i - 1]] = static_cast<int32_t>(i);
  int32_t source = 0;
  for (int64_t k = 0; k < n; ++k) index[k] = source = std::max(source, index[k]);
}

// ---------------------------------------------------------------------------------------------
// Row loops over (n, nq) arrays; false (output incomplete) when an input holds NaN or inf.
inline bool gravity_rows(const Chain& ch, const double* q, int n, double* out) {
  alignas(64) double qb[kMaxJoints][kBlock], cs[kMaxJoints][kBlock], sn[kMaxJoints][kBlock], tb[kMaxJoints][kBlock];
  for (int row = 0; row < n; row += kBlock) {
    if (!gather(ch, q, n, row, qb)) return false;
    const int first = ch.first_angle;
    sincos_block(ch.nq - first, qb + first, cs + first, sn + first);
    gravity_block(ch, cs, sn, tb);
    scatter(ch, tb, n, row, out);
  }
  return true;
}

inline bool inverse_dynamics_rows(const Chain& ch, const double* q, const double* qd, const double* qdd, int n,
                                  double* out) {
  alignas(64) double qb[kMaxJoints][kBlock], vb[kMaxJoints][kBlock], ab[kMaxJoints][kBlock],
      cs[kMaxJoints][kBlock], sn[kMaxJoints][kBlock], tb[kMaxJoints][kBlock];
  for (int row = 0; row < n; row += kBlock) {
    const bool finite = gather(ch, q, n, row, qb) & gather(ch, qd, n, row, vb) & gather(ch, qdd, n, row, ab);
    if (!finite) return false;
    sincos_block(ch.nq, qb, cs, sn);
    rnea_block(ch, cs, sn, vb, ab, true, tb);
    scatter(ch, tb, n, row, out);
  }
  return true;
}

}  // namespace
