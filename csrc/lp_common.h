// What the grasp LP's files share (internal to csrc/, not part of the library's interface):
// the sizes of the <M, N> instances, the small inline kernels that the scalar and the
// four-lane paths both call (dot products, combinations of rows, the rank-one update of the
// basis inverse, the ratio test's one-pass minimum) and the simplex method's tolerances.
//
// Every step of the LP is a member template of Workspace on the problem sizes <M, N>: for
// the common sizes (lp_sizes.def) m and n are compile-time constants, so the short loops over
// them unroll and vectorize without remainders; <0, 0> takes the sizes of the Workspace (any
// other size, and the smooth margin). The instances compute the same thing in the same order.
// The helpers are inline in this header so that their callers in every file inline them (the
// kernel's speed depends on it).

#ifndef JAXSTAB_LP_COMMON_H_
#define JAXSTAB_LP_COMMON_H_

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#ifdef __AVX__
#include <immintrin.h>
#endif

#include "margin_lp.h"

// The sizes of a template instance: compile-time constants where M, N > 0 (they shadow the
// members of the same names, which hold the same values).
#define JAXSTAB_SIZES                                   \
  const int m = M > 0 ? M : this->m;                    \
  const int n = N > 0 ? N : this->n;                    \
  const int p = n + m, d = m - 6, nv = m - 5;           \
  const int nc = 2 * p + 1, ld = M > 0 ? ((M - 2) & ~3) : this->ld; \
  (void)m; (void)n; (void)p; (void)d; (void)nv; (void)nc; (void)ld

namespace jaxstab {
namespace lp {

inline double Dot(const double* a, const double* b, int k) {
  double acc = 0.0;
  for (int i = 0; i < k; ++i) acc += a[i] * b[i];
  return acc;
}

// The number of entries that are not finite (all-ones exponent), branch-free so that it
// vectorizes.
inline int64_t CountNonFinite(const double* a, int k) {
  constexpr uint64_t kExp = 0x7ff0000000000000ull;
  int64_t bad = 0;
  for (int i = 0; i < k; ++i) {
    uint64_t b;
    std::memcpy(&b, a + i, sizeof b);
    bad += (b & kExp) == kExp;
  }
  return bad;
}

// out[i] = sum_{k < count} coef[k] * rows[k * stride + i] for i < width (W > 0: width = W, a
// compile-time constant, so the sums stay in registers).
template <int W>
inline void Combine(double* __restrict out, const double* __restrict coef,
                    const double* __restrict rows, int count, int width, int stride) {
  if constexpr (W > 0) {
    double acc[W];
    for (int i = 0; i < W; ++i) acc[i] = 0.0;
    for (int k = 0; k < count; ++k) {
      const double c = coef[k];
      const double* rk = rows + static_cast<size_t>(k) * stride;
      for (int i = 0; i < W; ++i) acc[i] += c * rk[i];
    }
    for (int i = 0; i < W; ++i) out[i] = acc[i];
  } else {
    for (int i = 0; i < width; ++i) out[i] = 0.0;
    for (int k = 0; k < count; ++k) {
      const double c = coef[k];
      const double* rk = rows + static_cast<size_t>(k) * stride;
      for (int i = 0; i < width; ++i) out[i] += c * rk[i];
    }
  }
}

// y[t] -= f x[t], t < k (restrict: the compiler need not fear that y overlaps x).
inline void Axpy(double* __restrict y, const double* __restrict x, double f, int k) {
  for (int t = 0; t < k; ++t) y[t] -= f * x[t];
}

// x <- H x for the reflector H = I - h v v^T (m entries).
inline void ReflectVector(double* __restrict x, const double* __restrict v, double h, int m) {
  Axpy(x, v, h * Dot(v, x, m), m);
}

// u = a^T Bi over the first `rows` rows of the row-major Bi (row stride LD, a multiple of 4;
// LD > 0: a compile-time constant).
template <int LD>
inline void RowTimes(double* __restrict u, const double* __restrict a, const double* __restrict Bi,
                     int rows, int ld_) {
  const int ld = LD > 0 ? LD : ld_;
  for (int c = 0; c < ld; ++c) u[c] = 0.0;
  for (int r = 0; r < rows; ++r) {
    const double ar = a[r];
    const double* br = Bi + (r * ld);
    for (int c = 0; c < ld; ++c) u[c] += ar * br[c];
  }
}

// Bi <- Bi - (Bi[:, q] / pivot) u^T over the first `rows` rows (stride LD as above).
template <int LD>
inline void RankOne(double* __restrict Bi, const double* __restrict u, int q, double inv, int rows,
                    int ld_) {
  const int ld = LD > 0 ? LD : ld_;
  for (int r = 0; r < rows; ++r) {
    double* br = Bi + (r * ld);
    const double f = br[q] * inv;
    for (int c = 0; c < ld; ++c) br[c] -= f * u[c];
  }
}

// The ratio test's common case in one pass: the first j of the smallest ratio
// t_j = max(slack_j, 0) / r_j over the rows that block (r_j = rate_j * open_j > rtol), in the
// order of doubles (strict <: the first of equals). Returns k where no ratio is finite and -1
// where some ratio is a NaN: the two-pass Ratios / FirstAtMost and the caller's scalar loop
// then decide, exactly as without this pass (for ratios that are no NaN the first j at the
// smallest bits, Ratios' order, is the first j at the smallest value: they are >= 0 or -0,
// and FirstAtMost's `<=` takes -0 and +0 alike). With AVX, lane l of four keeps the first
// smallest of the rows j = l mod 4, the lanes reduced at the end (ties: the smaller index).
inline int FirstRatioMin(const double* __restrict rt, const double* __restrict op,
                         const double* __restrict sl, double rtol, int k) {
  const double inf = std::numeric_limits<double>::infinity();
  double best = inf;
  int first = k;
  bool nan = false;
  int j = 0;
#ifdef __AVX__
  if (k >= 4) {
    const __m256d vinf = _mm256_set1_pd(inf), vtol = _mm256_set1_pd(rtol);
    const __m256d zero = _mm256_setzero_pd(), four = _mm256_set1_pd(4.0);
    __m256d vbest = vinf, vidx = _mm256_set1_pd(static_cast<double>(k));
    __m256d vj = _mm256_set_pd(3.0, 2.0, 1.0, 0.0), vnan = zero;
    for (; j + 4 <= k; j += 4) {
      const __m256d r = _mm256_mul_pd(_mm256_loadu_pd(rt + j), _mm256_loadu_pd(op + j));
      // max(slack, 0) as std::max(slack, 0.0): the slack unless it is < 0 (NaN stays)
      const __m256d s = _mm256_max_pd(zero, _mm256_loadu_pd(sl + j));
      const __m256d t = _mm256_blendv_pd(vinf, _mm256_div_pd(s, r), _mm256_cmp_pd(r, vtol, _CMP_GT_OQ));
      const __m256d lt = _mm256_cmp_pd(t, vbest, _CMP_LT_OQ);
      vbest = _mm256_blendv_pd(vbest, t, lt);
      vidx = _mm256_blendv_pd(vidx, vj, lt);
      vnan = _mm256_or_pd(vnan, _mm256_cmp_pd(t, t, _CMP_UNORD_Q));
      vj = _mm256_add_pd(vj, four);
    }
    alignas(32) double b4[4], i4[4];
    _mm256_store_pd(b4, vbest);
    _mm256_store_pd(i4, vidx);
    nan = _mm256_movemask_pd(vnan) != 0;
    for (int l = 0; l < 4; ++l) {
      const int il = static_cast<int>(i4[l]);
      if (b4[l] < best || (b4[l] == best && il < first)) { best = b4[l]; first = il; }
    }
  }
#endif
  for (; j < k; ++j) {
    const double r = rt[j] * op[j];
    const double tj = r > rtol ? std::max(sl[j], 0.0) / r : inf;
    nan |= tj != tj;
    if (tj < best) { best = tj; first = j; }
  }
  if (nan) return -1;
  return best < inf ? first : k;
}

// Tolerances of the simplex method, for rows of order one (the normalized LP's).
inline constexpr double kRateTol = 1e-11;   // a row tightening slower (per unit move) never blocks
inline constexpr double kLamTol = 1e-11;    // a multiplier below -kLamTol is negative
inline constexpr double kStepTol = 1e-14;   // a step shorter than this is degenerate
inline constexpr double kPivotTol = 1e-13;  // smallest pivot of the refactorization

}  // namespace lp

// (the LP's files call these unqualified)
using namespace lp;

}  // namespace jaxstab

#endif  // JAXSTAB_LP_COMMON_H_
