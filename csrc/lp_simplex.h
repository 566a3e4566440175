// The primal simplex method of one problem on the explicit basis inverse (margin_lp.h
// explains the method): the rows (ConstraintRow, RowNorm, Rhs), the start vertex (Start),
// the ratio test, the steps (Simplex, SimplexLoop), the refactorization (Refactor), the
// weak-duality certificate (Certified), the answers and multipliers (Answers,
// BalanceMultipliers) and the sequence of it all after the setup (SolveT, Finish,
// AfterSimplex). Member templates of Workspace on the sizes <M, N> (lp_common.h): the block
// path (lp_block.h) hands a lane that leaves its lockstep to SimplexLoop and AfterSimplex,
// the family path (lp_family.cc) solves cold through Finish, the smooth margin
// (lp_smooth.cc) reads MinSlack and the answers.

#ifndef JAXSTAB_LP_SIMPLEX_H_
#define JAXSTAB_LP_SIMPLEX_H_

#include "lp_common.h"
#include "lp_setup.h"

namespace jaxstab {
namespace lp {

// The ratio test's pass over the rows: t[j] = max(slack_j, 0) / r_j for the rows that block
// (r_j = rate_j * open_j > rtol), +inf elsewhere; returns the smallest t's bits as a signed
// integer (see RatioTest).
inline int64_t Ratios(double* __restrict t, const double* __restrict rt,
                      const double* __restrict op, const double* __restrict sl, double rtol,
                      int k) {
  const double inf = std::numeric_limits<double>::infinity();
  int64_t best = std::numeric_limits<int64_t>::max();
  for (int j = 0; j < k; ++j) {
    const double r = rt[j] * op[j];  // 0 (or NaN) in the basis: never blocks
    const double tj = r > rtol ? std::max(sl[j], 0.0) / r : inf;
    t[j] = tj;
    int64_t bits;
    std::memcpy(&bits, &tj, sizeof bits);
    best = bits < best ? bits : best;
  }
  return best;
}

// The first j with t[j] <= tmin (k if none), by a reduction rather than an early exit.
inline int FirstAtMost(const double* __restrict t, double tmin, int k) {
  int first = k;
  for (int j = 0; j < k; ++j) {
    const int i = t[j] <= tmin ? j : k;
    first = i < first ? i : first;
  }
  return first;
}

// *lo = min(*lo, a[i], b[i]) over i < k (lo starts at 1, the cap); true if any of them is a
// NaN (the value is then not used). Branch-free; with AVX four at a time.
inline bool MinAndNan(const double* __restrict a, const double* __restrict b, int k, double* lo) {
  double best = *lo;
  bool nan = false;
  int i = 0;
#ifdef __AVX__
  if (k >= 4) {
    __m256d vbest = _mm256_set1_pd(best), vnan = _mm256_setzero_pd();
    for (; i + 4 <= k; i += 4) {
      const __m256d va = _mm256_loadu_pd(a + i), vb = _mm256_loadu_pd(b + i);
      vnan = _mm256_or_pd(vnan, _mm256_cmp_pd(va, vb, _CMP_UNORD_Q));
      vbest = _mm256_min_pd(vbest, _mm256_min_pd(va, vb));
    }
    alignas(32) double b4[4];
    _mm256_store_pd(b4, vbest);
    nan = _mm256_movemask_pd(vnan) != 0;
    for (int l = 0; l < 4; ++l) best = b4[l] < best ? b4[l] : best;
  }
#endif
  for (; i < k; ++i) {
    nan |= (a[i] != a[i]) | (b[i] != b[i]);
    best = a[i] < best ? a[i] : best;
    best = b[i] < best ? b[i] : best;
  }
  *lo = best;
  return nan;
}

}  // namespace lp

// Row j of a_j x <= b_j, scaled to unit norm (the simplex works on unit rows, so that a row
// normalized by a tiny half-width, a zero-width limit, weighs like any other): j < p the
// upper row i = j, (B_i, 1) / |(B_i, 1)|; p <= j < 2p the lower row i = j - p,
// (-B_i, 1) / |.|; j = 2p the cap, (0, 1); j >= nc the artificial row z_{j - nc} = 0.
template <int M, int N>
void Workspace::ConstraintRow(int j, double* out) const {
  JAXSTAB_SIZES;
  if (j >= nc) {
    for (int a = 0; a < nv; ++a) out[a] = 0.0;
    out[j - nc] = 1.0;
    return;
  }
  if (j == 2 * p) {
    for (int a = 0; a < d; ++a) out[a] = 0.0;
    out[d] = 1.0;
    return;
  }
  const int i = j < p ? j : j - p;
  const double f = j < p ? rinv[i] : -rinv[i];
  const double* B_ = B.data();
  for (int a = 0; a < d; ++a) out[a] = f * B_[a * p + i];
  out[d] = rinv[i];
}

// The norm of row j before its scaling (1 for the cap and the artificial rows).
template <int M, int N>
double Workspace::RowNorm(int j) const {
  JAXSTAB_SIZES;
  if (j >= 2 * p) return 1.0;
  return rnorm[j < p ? j : j - p];
}

// The right-hand side of the unscaled row j (the normalized slack at z = 0).
template <int M, int N>
double Workspace::Rhs(int j) const {
  JAXSTAB_SIZES;
  if (j >= nc) return 0.0;
  if (j == 2 * p) return 1.0;
  return j < p ? hu[j] : hl[j - p];
}

// bz = B z, and the smallest normalized slack min(1, hu - B z, hl + B z) at z.
template <int M, int N>
double Workspace::MinSlack(const double* z) {
  JAXSTAB_SIZES;
  double* bz_ = bz.data();
  const double* B_ = B.data();
  Combine<(M > 0 && N > 0) ? M + N : 0>(bz_, z, B_, d, p, p);
  const double* hu_ = hu.data();
  const double* hl_ = hl.data();
  double s = 1.0;
  int i = 0;
#ifdef __AVX__
  // Four rows at a time: _mm256_min_pd(a, b) is (a < b ? a : b), std::min(b, a), so each lane
  // skips what the scalar loop skips (a NaN upper slack hides its row; a NaN lower one gives
  // the upper); the lanes' minima, then the rest. Only the sign of a zero minimum can depend
  // on that order: a zero takes the scalar loop's own.
  if (p >= 4) {
    __m256d vs = _mm256_set1_pd(1.0);
    for (; i + 4 <= p; i += 4) {
      const __m256d b4 = _mm256_loadu_pd(bz_ + i);
      const __m256d u = _mm256_sub_pd(_mm256_loadu_pd(hu_ + i), b4);
      const __m256d l = _mm256_add_pd(_mm256_loadu_pd(hl_ + i), b4);
      vs = _mm256_min_pd(_mm256_min_pd(l, u), vs);
    }
    alignas(32) double s4[4];
    _mm256_store_pd(s4, vs);
    for (int k = 0; k < 4; ++k) s = std::min(s, s4[k]);
  }
#endif
  for (; i < p; ++i) s = std::min(s, std::min(hu_[i] - bz_[i], hl_[i] + bz_[i]));
  if (s == 0.0 && i > 0) {
    s = 1.0;
    for (int k = 0; k < p; ++k) s = std::min(s, std::min(hu_[k] - bz_[k], hl_[k] + bz_[k]));
  }
  return s;
}

// Binv = inverse of the basis rows' matrix, by Gauss-Jordan elimination with partial
// pivoting; then x = Binv b (the vertex, recomputed from its rows). False if singular.
template <int M, int N>
bool Workspace::Refactor() {
  JAXSTAB_SIZES;
  double* A_ = A.data();
  double* Bi = Binv.data();
  std::fill(A.begin(), A.end(), 0.0);
  std::fill(Binv.begin(), Binv.end(), 0.0);
  for (int r = 0; r < nv; ++r) ConstraintRow<M, N>(basis[r], A_ + (r * ld));
  for (int r = 0; r < nv; ++r) Bi[r * ld + r] = 1.0;
  // Solve A X = I: X = A^{-1}.
  for (int c = 0; c < nv; ++c) {
    int piv = c;
    for (int r = c + 1; r < nv; ++r)
      if (std::fabs(A_[r * ld + c]) > std::fabs(A_[piv * ld + c])) piv = r;
    if (!(std::fabs(A_[piv * ld + c]) > kPivotTol)) return false;
    if (piv != c) {
      std::swap_ranges(A_ + (piv * ld), A_ + (piv * ld) + nv, A_ + (c * ld));
      std::swap_ranges(Bi + (piv * ld), Bi + (piv * ld) + nv, Bi + (c * ld));
    }
    const double inv = 1.0 / A_[c * ld + c];
    for (int t = 0; t < nv; ++t) { A_[c * ld + t] *= inv; Bi[c * ld + t] *= inv; }
    for (int r = 0; r < nv; ++r) {
      if (r == c) continue;
      const double f = A_[r * ld + c];
      if (f == 0.0) continue;
      for (int t = 0; t < nv; ++t) { A_[r * ld + t] -= f * A_[c * ld + t]; Bi[r * ld + t] -= f * Bi[c * ld + t]; }
    }
  }
  for (int r = 0; r < nv; ++r) {
    double acc = 0.0;
    for (int c = 0; c < nv; ++c) acc += Bi[r * ld + c] * Rhs<M, N>(basis[c]) / RowNorm<M, N>(basis[c]);
    x[r] = acc;
  }
  return true;
}

// The starting vertex: z = 0, s at the tightest right-hand side; the basis is that row and
// the d artificial rows z_a = 0.
template <int M, int N>
void Workspace::Start() {
  JAXSTAB_SIZES;
  for (int a = 0; a < nv; ++a) x[a] = 0.0;
  std::fill(in_basis.begin(), in_basis.end(), 0);
  std::fill(open.begin(), open.end(), 1.0);
  // the tightest right-hand side, the first of equals (upper rows, lower rows, the cap 1)
  const double* hu_ = hu.data();
  const double* hl_ = hl.data();
  const double* rn = rnorm.data();
  // The smallest value (MinAndNan), then the first row that holds it (FirstAtMost): the
  // same row as the scan in order with `<` (of equal values, -0 and +0 among them, the first),
  // which a NaN among the right-hand sides takes instead.
  double s0 = 1.0;
  int j0 = 2 * p;
  if (MinAndNan(hu_, hl_, p, &s0)) {
    j0 = 0;
    s0 = hu_[0];
    for (int i = 1; i < p; ++i)
      if (hu_[i] < s0) { s0 = hu_[i]; j0 = i; }
    for (int i = 0; i < p; ++i)
      if (hl_[i] < s0) { s0 = hl_[i]; j0 = p + i; }
    if (1.0 < s0) { s0 = 1.0; j0 = 2 * p; }
  } else if (s0 < 1.0) {
    j0 = FirstAtMost(hu_, s0, p);
    if (j0 == p) j0 = p + FirstAtMost(hl_, s0, p);
  } else {  // s0 == 1: a row at 1 comes before the cap
    const int ju = FirstAtMost(hu_, s0, p);
    const int jl = FirstAtMost(hl_, s0, p);
    j0 = ju < p ? ju : jl < p ? p + jl : 2 * p;
  }
  s0 = j0 < p ? hu_[j0] : j0 < 2 * p ? hl_[j0 - p] : 1.0;  // (its zero's sign, as the scan)
  x[d] = s0;
  double* sl = slack.data();
  for (int i = 0; i < p; ++i) {
    sl[i] = (hu_[i] - s0) / rn[i];
    sl[p + i] = (hl_[i] - s0) / rn[i];
  }
  sl[2 * p] = 1.0 - s0;
  sl[j0] = 0.0;
  for (int a = 0; a < d; ++a) basis[a] = nc + a;
  basis[d] = j0;
  in_basis[j0] = 1;
  open[j0] = 0.0;
  double* rw = row.data();
  ConstraintRow<M, N>(j0, rw);   // (b', c): the inverse is [[I, 0], [-b' / c, 1 / c]]
  double* Bi = Binv.data();
  for (int k = 0; k < nv * ld; ++k) Bi[k] = 0.0;
  for (int a = 0; a < d; ++a) {
    Bi[a * ld + a] = 1.0;
    Bi[d * ld + a] = -rw[a] / rw[d];
  }
  Bi[d * ld + d] = 1.0 / rw[d];
}

// The first real row outside the basis to block a move along `dir` (rates in `rate`, those of
// the basis rows masked off by `open`; only rows tightening faster than `rtol`): the smallest
// slack / rate, ties to the smallest index. The ratios are formed branch-free (vectorized),
// then the first row at their minimum taken. -1: none.
template <int M, int N>
int Workspace::RatioTest(double rtol) {
  JAXSTAB_SIZES;
  const double inf = std::numeric_limits<double>::infinity();
  const double* rt = rate.data();
  const double* sl = slack.data();
  double* t = ratio.data();
  const double* op = open.data();
  // Most tests: one pass (FirstRatioMin); a NaN among the ratios, or none finite, takes the
  // general way below.
  const int e1 = FirstRatioMin(rt, op, sl, rtol, nc);
  if (e1 >= 0 && e1 < nc) return e1;
  // The ratios are >= 0 (or -0, NaN): their smallest by their bits as signed integers, an
  // order that agrees with theirs for signs +, -0 first, and that vectorizes (NaN of either
  // sign, or no finite ratio, takes the scalar loop below).
  const int64_t best = Ratios(t, rt, op, sl, rtol, nc);
  double tmin;
  std::memcpy(&tmin, &best, sizeof tmin);
  if (tmin < inf) return FirstAtMost(t, tmin, nc);  // the first row at the minimum
  // no finite ratio: the first blocking row (if any) by cross-multiplication
  int e = -1;
  double num = 1.0, den = 0.0;  // the best ratio so far, num / den (+inf at first)
  for (int j = 0; j < nc; ++j) {
    const double r = rt[j] * op[j];  // 0 (or NaN) in the basis: never blocks
    if (!(r > rtol)) continue;
    const double s = std::max(sl[j], 0.0);
    if (s * den < num * r) { num = s; den = r; e = j; }
  }
  return e;
}

// slack_j = b_j - a_j . x for every real row (zero for the rows of the basis).
template <int M, int N>
void Workspace::RecomputeSlacks() {
  JAXSTAB_SIZES;
  for (int j = 0; j < nc; ++j) {
    ConstraintRow<M, N>(j, row.data());
    slack[j] = in_basis[j] ? 0.0 : Rhs<M, N>(j) / RowNorm<M, N>(j) - Dot(row.data(), x.data(), nv);
  }
}

// Leaves x at the last vertex (feasible), `basis`/Binv at its basis, and sets `status`
// (kConverged where every multiplier Binv[d][i] of a real basis row is >= -kLamTol).
template <int M, int N>
void Workspace::Simplex(const LpConfig& cfg, bool restart) {
  JAXSTAB_SIZES;
  int artificial = d;
  int degenerate_run = 0;
  bool bland = false;
  if (restart) {
    steps = 0;
    Start<M, N>();
  } else {  // go on from the current basis, its slacks recomputed from x
    artificial = 0;
    // (the flags of the basis rows, from `basis`: SimplexBlock leaves only that)
    std::fill(in_basis.begin(), in_basis.end(), 0);
    std::fill(open.begin(), open.end(), 1.0);
    for (int i = 0; i < nv; ++i) {
      artificial += basis[i] >= nc;
      if (basis[i] < nc) { in_basis[basis[i]] = 1; open[basis[i]] = 0.0; }
    }
    RecomputeSlacks<M, N>();
    bland = true;
  }
  SimplexLoop<M, N>(cfg, artificial, degenerate_run, bland);
}

// The steps of Simplex from the state it (or SimplexBlock) left: x, slack, basis, in_basis,
// open, Binv, steps, and the loop's own state (the artificial rows left in the basis, the
// run of degenerate steps, Bland's rule on or off).
template <int M, int N>
void Workspace::SimplexLoop(const LpConfig& cfg, int artificial, int degenerate_run, bool bland) {
  JAXSTAB_SIZES;
  status = kMaxIterations;
  double* Bi = Binv.data();
  const double* lam = Bi + (static_cast<size_t>(d) * ld);  // multipliers: c^T Binv, c = e_s
  const double* B_ = B.data();
  const double* rinv_ = rinv.data();
  double* rt = rate.data();
  double* sl = slack.data();
  double* dr = dir.data();
  double* x_ = x.data();
  double* u_ = u.data();
  double* rw = row.data();
  int* bas = basis.data();
  for (; steps < cfg.max_steps;) {
    // The row to leave and the direction: for an artificial row either way along its column
    // of Binv, uphill; for a real row with a negative multiplier, off it (-Binv[:, q]).
    int q = -1;
    double sigma_dir = -1.0;
    if (artificial > 0) {
      double best = -1.0;
      for (int i = 0; i < nv; ++i)
        if (bas[i] >= nc && std::fabs(lam[i]) > best) { best = std::fabs(lam[i]); q = i; }
      sigma_dir = lam[q] >= 0 ? 1.0 : -1.0;
    } else {
      double worst = -kLamTol;
      for (int i = 0; i < nv; ++i) {
        if (!std::isfinite(lam[i])) { status = kNumericalError; return; }
        const double li = lam[i];
        if (bland) {
          if (li < -kLamTol && (q < 0 || bas[i] < bas[q])) q = i;
        } else if (li < worst) {
          worst = li;
          q = i;
        }
      }
      if (q < 0) { status = kConverged; return; }
    }
    ++steps;
    for (int r = 0; r < nv; ++r) dr[r] = sigma_dir * Bi[r * ld + q];
    const double dnorm = std::sqrt(Dot(dr, dr, nv));
    // Rates a_j . dir of every real row (the upper and lower rows share B_i . dir_z).
    double* bd = bz.data();
    Combine<(M > 0 && N > 0) ? M + N : 0>(bd, dr, B_, d, p, p);
    const double ds = dr[d];
    for (int i = 0; i < p; ++i) {
      rt[i] = (bd[i] + ds) * rinv_[i];
      rt[p + i] = (ds - bd[i]) * rinv_[i];
    }
    rt[2 * p] = ds;
    // Ratio test: the first row to block (ties: the smallest index).
    const double rtol = kRateTol * dnorm;
    int e = RatioTest<M, N>(rtol);
    if (e < 0 && artificial > 0 && bas[q] >= nc) {
      // an artificial row with a zero multiplier may leave the other way
      for (int j = 0; j < nc; ++j) rt[j] = -rt[j];
      for (int r = 0; r < nv; ++r) dr[r] = -dr[r];
      e = RatioTest<M, N>(rtol);
    }
    const double te = e < 0 ? 0.0 : std::max(sl[e], 0.0) / rt[e];
    if (e < 0 || !std::isfinite(te)) { status = kNumericalError; return; }
    for (int r = 0; r < nv; ++r) x_[r] += te * dr[r];
    for (int j = 0; j < nc; ++j) sl[j] -= te * rt[j];
    sl[e] = 0.0;
    // Pivot: row q of the basis matrix becomes a_e (Sherman-Morrison on Binv).
    ConstraintRow<M, N>(e, rw);
    constexpr int LD = M > 0 ? ((M - 2) & ~3) : 0;
    RowTimes<LD>(u_, rw, Bi, nv, ld);
    const double pivot = u_[q];  // a_e . Binv[:, q]
    if (!(std::fabs(pivot) > kPivotTol)) { status = kNumericalError; return; }
    u_[q] -= 1.0;
    const double inv = 1.0 / pivot;
    RankOne<LD>(Bi, u_, q, inv, nv, ld);
    if (bas[q] >= nc) --artificial; else { in_basis[bas[q]] = 0; open[bas[q]] = 1.0; }
    bas[q] = e;
    in_basis[e] = 1;
    open[e] = 0.0;
    degenerate_run = te <= kStepTol ? degenerate_run + 1 : 0;
    if (degenerate_run > 2 * nv) bland = true;
    if (steps % 64 == 0) {  // bound the drift of the updated inverse
      if (!Refactor<M, N>()) { status = kNumericalError; return; }
      RecomputeSlacks<M, N>();
    }
  }
}

template <int M, int N>
void Workspace::Answers(bool have_multipliers) {
  JAXSTAB_SIZES;
  const double* sw = sigma.data() + n;
  double* pu_ = pu.data();
  double* pl_ = pl.data();
  for (int i = 0; i < p; ++i) { pu_[i] = 0.0; pl_[i] = 0.0; }
  if (have_multipliers) {
    const double* lam = Binv.data() + (static_cast<size_t>(d) * ld);
    for (int i = 0; i < nv; ++i) {
      const int j = basis[i];
      const double l = std::max(lam[i], 0.0) / RowNorm<M, N>(j);  // of the unscaled row
      if (j < p) pu_[j] = l; else if (j < 2 * p) pl_[j - p] = l;
    }
  }
  // w = sw * (up + U z), torques = J^T w + tau_offset (U: B's box rows).
  double* w_ = w.data();
  Combine<M>(w_, x.data(), B.data() + n, d, m, p);
  for (int k = 0; k < m; ++k) w_[k] = (w_[k] + up[k]) * sw[k];
  const double* JT_ = JT.data();
  for (int i = 0; i < n; ++i) torques[i] = Dot(JT_ + (i * m), w_, m) + toff[i];
  BalanceMultipliers<M, N>();
}

// The balance multipliers y from pu, pl (stationarity in w).
template <int M, int N>
void Workspace::BalanceMultipliers() {
  JAXSTAB_SIZES;
  const double* sw = sigma.data() + n;
  // Balance multipliers from stationarity in w: G^T y = -gw, with gw the derivative of
  // sum pu (hi - v) / sigma + pl (v - lo) / sigma. Through the normalized balance
  // G^T = sw^-1 G_n^T rs and G_n^T = Q1 R (Q1: the first six columns of Q): R (rs y) =
  // -Q1^T (sw gw), with Q1^T g the first six entries of Q^T g = H_5 ... H_0 g.
  double* g_ = bz.data();  // (m <= p)
  const double* pu_ = pu.data();
  const double* pl_ = pl.data();
  const double* sg = sigma.data();
  for (int k = 0; k < m; ++k) g_[k] = (pl_[n + k] - pu_[n + k]) / sg[n + k];
  const double* JT_ = JT.data();
  for (int i = 0; i < n; ++i) {
    const double ci = (pl_[i] - pu_[i]) / sg[i];
    if (ci == 0.0) continue;
    Axpy(g_, JT_ + (i * m), -ci, m);
  }
  for (int k = 0; k < m; ++k) g_[k] *= sw[k];
  for (int i = 0; i < 6; ++i) ReflectVector(g_, hv.data() + (i * m), hscale[i], m);
  const double* qtg = g_;
  for (int j = 5; j >= 0; --j) {
    double acc = -qtg[j];
    for (int i = j + 1; i < 6; ++i) acc -= R[j * 6 + i] * y[i];
    const double piv = R[j * 6 + j];
    y[j] = std::fabs(piv) > rank_tol ? acc / piv : 0.0;
  }
  for (int j = 0; j < 6; ++j) y[j] /= rs[j];
}

// Weak duality with the current multipliers lam = Binv[d] >= 0 and the residual
// res = c - A_B^T lam of their stationarity: every feasible point better than ours has
// s <= lam . b + |res_z| zbound + |res_s| smax, where |z| <= zbound because the box rows
// U z (orthonormal U) lie within their slacks. True if that bound is within the tolerance
// of the exact slack margin of the current z.
template <int M, int N>
bool Workspace::Certified(const LpConfig& cfg, double* margin_out) {
  JAXSTAB_SIZES;
  const double* lam = Binv.data() + (static_cast<size_t>(d) * ld);
  const double s = MinSlack<M, N>(x.data());
  *margin_out = s;
  double* dr = dir.data();
  double* rw = row.data();
  for (int t = 0; t < nv; ++t) dr[t] = 0.0;
  dr[d] = 1.0;
  double bound = 0.0;
  for (int i = 0; i < nv; ++i) {
    if (lam[i] < -kLamTol) return false;
    const double l = std::max(lam[i], 0.0);
    ConstraintRow<M, N>(basis[i], rw);
    for (int t = 0; t < nv; ++t) dr[t] -= l * rw[t];
    bound += l * Rhs<M, N>(basis[i]) / RowNorm<M, N>(basis[i]);
  }
  double zb = 0.0;
  for (int k = 0; k < m; ++k) zb = std::max(zb, std::max(hu[n + k], hl[n + k]) - s);
  zb *= std::sqrt(static_cast<double>(m));
  const double rz = d ? std::sqrt(Dot(dr, dr, d)) : 0.0;
  bound += rz * zb + std::fabs(dr[d]) * std::max(1.0, std::fabs(s));
  return std::isfinite(bound) && bound - s <= 10.0 * cfg.tol * (1.0 + std::fabs(s));
}

template <int M, int N>
void Workspace::SolveT(const LpConfig& cfg) {
  CheckInput<M, N>();
  if (!invalid) Setup<M, N>(cfg);
  Finish<M, N>(cfg);
}

// Everything after the setup (which an invalid problem skips): the simplex, its certificate,
// the answers.
template <int M, int N>
void Workspace::Finish(const LpConfig& cfg) {
  JAXSTAB_SIZES;
  steps = 0;
  if (invalid) {
    margin = -std::numeric_limits<double>::infinity();  // the caller writes the dtype's floor
    status = kInvalidInput;
    std::fill(w.begin(), w.end(), 0.0);
    std::fill(torques.begin(), torques.end(), 0.0);
    std::fill(pu.begin(), pu.end(), 0.0);
    std::fill(pl.begin(), pl.end(), 0.0);
    std::fill(y.begin(), y.end(), 0.0);
    return;
  }
  if (inconsistent) {
    std::fill(x.begin(), x.end(), 0.0);
    Answers<M, N>(false);
    std::fill(y.begin(), y.end(), 0.0);
    margin = -std::numeric_limits<double>::infinity();
    status = kInfeasible;
    return;
  }
  Simplex<M, N>(cfg);
  AfterSimplex<M, N>(cfg);
}

// The certificate (and, where it fails, a refactorization and more steps) and the answers,
// after the simplex.
template <int M, int N>
void Workspace::AfterSimplex(const LpConfig& cfg) {
  JAXSTAB_SIZES;
  double s = 0.0;         // the slack margin of x, where known
  bool s_known = false;
  if (status == kConverged) {
    s_known = true;
    if (!Certified<M, N>(cfg, &s)) {
      // The updated inverse drifted: recompute it (and the vertex) and go on from there.
      s_known = false;
      status = Refactor<M, N>() ? kMaxIterations : kNumericalError;
      if (status == kMaxIterations) Simplex<M, N>(cfg, /*restart=*/false);
      if (status == kConverged) {
        s_known = true;
        if (!Certified<M, N>(cfg, &s)) status = kMaxIterations;
      }
    }
  }
  bool finite = true;
  for (int a = 0; a < nv; ++a) finite &= std::isfinite(x[a]);
  if (!finite) {  // fall back to the starting point z = 0, which is feasible
    std::fill(x.begin(), x.end(), 0.0);
    status = kNumericalError;
    s_known = false;
  }
  margin = s_known ? s : MinSlack<M, N>(x.data());
  const bool solved = status == kConverged;
  if (want_answers) Answers<M, N>(solved);
  if (rank_deficient) status = kRankDeficient;
}

}  // namespace jaxstab

#endif  // JAXSTAB_LP_SIMPLEX_H_
