// The four-lane path of the batch (Workspace::SolveBlocks, margin_lp.cc): kLanes problems
// of compile-time sizes M > 6, N > 0 side by side, structure of arrays (LaneLp), each
// operation one AVX2 vector for the four. Their setup (SetupBlock, and PutSetup, which puts
// its results into each problem's Workspace), their simplex steps in lockstep
// (SimplexBlock), and the certificate and answers of the lanes that converged there
// (FinishBlock). A lane that leaves the lockstep goes on alone through the scalar path of
// lp_simplex.h from the state it left, so that every problem's answer is the one it would
// have had alone.

#ifndef JAXSTAB_LP_BLOCK_H_
#define JAXSTAB_LP_BLOCK_H_

#include "lp_common.h"
#include "lp_setup.h"
#include "lp_simplex.h"

namespace jaxstab {
namespace lp {

// Between four problems' arrays and lanes: dst[i][l] = src[l][i] for i < count (GatherConvert,
// from the input), and back (ScatterLanes). With AVX a 4 x 4 transpose per four entries (four
// loads, eight shuffles, four stores) instead of sixteen scalar moves.
#ifdef __AVX__
inline void Transpose4(__m256d& r0, __m256d& r1, __m256d& r2, __m256d& r3) {
  const __m256d t0 = _mm256_unpacklo_pd(r0, r1), t1 = _mm256_unpackhi_pd(r0, r1);
  const __m256d t2 = _mm256_unpacklo_pd(r2, r3), t3 = _mm256_unpackhi_pd(r2, r3);
  r0 = _mm256_permute2f128_pd(t0, t2, 0x20);
  r1 = _mm256_permute2f128_pd(t1, t3, 0x20);
  r2 = _mm256_permute2f128_pd(t0, t2, 0x31);
  r3 = _mm256_permute2f128_pd(t1, t3, 0x31);
}
#endif

// (dst[l] may repeat: that lane's values are then stored twice, the later ones last.)
inline void ScatterLanes(double* const* dst, const double (*__restrict src)[4], int count) {
  int i = 0;
#ifdef __AVX__
  for (; i + 4 <= count; i += 4) {
    __m256d r0 = _mm256_loadu_pd(src[i]), r1 = _mm256_loadu_pd(src[i + 1]);
    __m256d r2 = _mm256_loadu_pd(src[i + 2]), r3 = _mm256_loadu_pd(src[i + 3]);
    Transpose4(r0, r1, r2, r3);
    _mm256_storeu_pd(dst[0] + i, r0);
    _mm256_storeu_pd(dst[1] + i, r1);
    _mm256_storeu_pd(dst[2] + i, r2);
    _mm256_storeu_pd(dst[3] + i, r3);
  }
#endif
  for (; i < count; ++i)
    for (int l = 0; l < 4; ++l) dst[l][i] = src[i][l];
}

// Four doubles as one GCC vector (an AVX register; SSE2 pairs in the portable build), and
// their comparisons' masks, for the lanes' code; V4u views a double[.][4] array of LaneLp.
// (The portable build warns that returning V4 has another ABI without AVX: only the inline
// helpers of this header pass V4 by value, and every file is compiled with the same flags.)
#pragma GCC diagnostic ignored "-Wpsabi"
typedef double V4 __attribute__((vector_size(32)));
typedef double V4u __attribute__((vector_size(32), may_alias));
typedef int64_t I4 __attribute__((vector_size(32)));

// out[l] = rows[idx[l]][l]: lane l's entry of row idx[l] (AVX2: one gather).
template <typename R>
inline V4 Pick(const R* rows, const I4& idx) {
#ifdef __AVX2__
  const I4 lane = {0, 1, 2, 3};
  return reinterpret_cast<V4>(_mm256_i64gather_pd(reinterpret_cast<const double*>(rows),
                                                  reinterpret_cast<__m256i>(idx * 4 + lane), 8));
#else
  return V4{rows[idx[0]][0], rows[idx[1]][1], rows[idx[2]][2], rows[idx[3]][3]};
#endif
}

inline V4 Sqrt4(const V4& v) {
#ifdef __AVX__
  return reinterpret_cast<V4>(_mm256_sqrt_pd(reinterpret_cast<__m256d>(v)));
#else
  return V4{std::sqrt(v[0]), std::sqrt(v[1]), std::sqrt(v[2]), std::sqrt(v[3])};
#endif
}

inline bool Any4(const I4& m) { return (m[0] | m[1] | m[2] | m[3]) != 0; }

}  // namespace lp

// The LP rows of a block (SetupBlock's lanes) and the working arrays of SimplexBlock's lanes
// (on the heap with the rows, not the stack: in memory, which the gathers read anyway).
template <int M, int N>
struct LaneLp {
  static constexpr int L = Workspace::kLanes, p = N + M, d = M - 6, nv = M - 5, nc = 2 * p + 1;
  static constexpr int m = M, n = N;
  // the input (GatherInput): limits (torque rows first), G, J^T, w_ext, tau_offset
  alignas(32) double lo[p][L], hi[p][L], G[6 * m][L], JT[n * m][L], wext[6][L], toff[n][L];
  alignas(32) double B[d * p][L], hu[p][L], hl[p][L], rnorm[p][L], rinv[p][L];
  // what FinishBlock reads besides: the setup's scales, the QR (reflectors, R), the particular
  // solution, and the rank tolerance
  alignas(32) double sigma[p][L], rs[6][L], hv[6 * m][L], hscale[6][L], R[36][L], up[m][L],
      rank_tol[L];
  V4 x[nv], sl[nc], rt[nc], op[nc], Bi[nv][nv], dr[nv], u[nv], rw[nv];
  I4 isart[nv];  // -1: the basis row is an artificial one
  int bas[L][nv];
  bool done[L];  // the lane's simplex converged in SimplexBlock: its vertex and multipliers
  V4 xd[nv], lamd[nv];  // (then x and Binv's row d go on as garbage: the other lanes' steps)
};

// Setup of a block of kLanes problems at once, structure of arrays: every scalar of Setup
// becomes kLanes lanes (x[i][l]: entry i of problem l) and every loop runs its lanes
// innermost, so the compiler emits one vector operation (AVX2: four doubles) for kLanes
// problems where the per-problem Setup has short dot products, horizontal sums and
// remainders. The arithmetic of each lane is Setup's, in its order but for the sums, which
// run in index order here (round-off only). The sizes are compile-time constants (M, N > 0):
// the scratch arrays live on the stack, the input (GatherInput, which also checks it) and the
// results in lp, which SimplexBlock and FinishBlock go on from (and PutSetup puts into a
// Workspace that goes on alone, exactly as after Setup); the flags go into each Workspace.
// An invalid lane computes garbage that nothing reads, and every operation is branch-free,
// so a lane never affects another.
template <int M, int N>
void Workspace::SetupBlock(Workspace* const* ws, const LpConfig& cfg, LaneLp<M, N>* lp) {
  static_assert(M > 6 && N > 0, "SetupBlock: compile-time sizes with a null space");
  constexpr int L = kLanes, m = M, n = N, p = N + M, d = M - 6;
  const double eps = cfg.eps_in, tiny = cfg.tiny_in;
#define JAXSTAB_LANES for (int l = 0; l < L; ++l)
  // Input, in lanes (GatherInput).
  const double (&lo)[p][L] = lp->lo;
  const double (&hi)[p][L] = lp->hi;
  const double (&G)[6 * m][L] = lp->G;
  const double (&JT)[n * m][L] = lp->JT;
  const double (&wext)[6][L] = lp->wext;
  const double (&toff)[n][L] = lp->toff;
  // Row scales sigma = max(r, delta), delta = 1e-6 max(|lo|, |hi|, the group's largest r).
  alignas(32) double sinv[p][L], gmax_t[L], gmax_w[L];
  double (&sigma)[p][L] = lp->sigma;
  JAXSTAB_LANES { gmax_t[l] = 0.0; gmax_w[l] = 0.0; }
  for (int i = 0; i < n; ++i)
    JAXSTAB_LANES gmax_t[l] = std::max(gmax_t[l], 0.5 * (hi[i][l] - lo[i][l]));
  for (int i = n; i < p; ++i)
    JAXSTAB_LANES gmax_w[l] = std::max(gmax_w[l], 0.5 * (hi[i][l] - lo[i][l]));
  for (int i = 0; i < p; ++i) {
    const double* gmax = i < n ? gmax_t : gmax_w;
    JAXSTAB_LANES {
      const double r = 0.5 * (hi[i][l] - lo[i][l]);
      const double mag = std::max(std::fabs(lo[i][l]), std::fabs(hi[i][l]));
      const double delta = 1e-6 * std::max(mag, gmax[l]) + 1e3 * tiny;
      sigma[i][l] = std::max(r, delta);
      sinv[i][l] = 1.0 / sigma[i][l];
    }
  }
  const double (*sw)[L] = sigma + n;
  // Balance rows in u units, scaled to unit norm: G_n (its rows, then the QR's columns).
  alignas(32) double cols[6 * m][L], Gn[6 * m][L], en[6][L];
  double (&rs)[6][L] = lp->rs;
  for (int j = 0; j < 6; ++j) {
    double (*c)[L] = cols + j * m;
    alignas(32) double nrm[L] = {};
    for (int k = 0; k < m; ++k) JAXSTAB_LANES {
      c[k][l] = G[j * m + k][l] * sw[k][l];
      nrm[l] += c[k][l] * c[k][l];
    }
    JAXSTAB_LANES {
      nrm[l] = std::sqrt(nrm[l]);
      rs[j][l] = nrm[l] > tiny ? nrm[l] : 1.0;
      nrm[l] = 1.0 / rs[j][l];  // (now the scale)
      en[j][l] = wext[j][l] / rs[j][l];
    }
    for (int k = 0; k < m; ++k) JAXSTAB_LANES {
      c[k][l] *= nrm[l];
      Gn[j * m + k][l] = c[k][l];
    }
  }
  // Householder QR of G_n^T; v_j has zeros above j (stored, for the scatter; the loops start
  // at j).
  alignas(32) double rdiag_max[L] = {};
  double (&hv)[6 * m][L] = lp->hv;
  double (&hscale)[6][L] = lp->hscale;
  double (&R)[36][L] = lp->R;
  for (int k = 0; k < 36; ++k) JAXSTAB_LANES R[k][l] = 0.0;
  for (int j = 0; j < 6; ++j)
    for (int t = 0; t < j; ++t) JAXSTAB_LANES hv[j * m + t][l] = 0.0;
  alignas(32) double rdiag[6][L];
  for (int j = 0; j < 6; ++j) {
    double (*v)[L] = hv + j * m;
    const double (*c)[L] = cols + j * m;
    alignas(32) double alpha[L] = {}, vn2[L] = {}, sign[L];
    for (int t = j; t < m; ++t) JAXSTAB_LANES {
      v[t][l] = c[t][l];
      alpha[l] += v[t][l] * v[t][l];
    }
    JAXSTAB_LANES {
      alpha[l] = std::sqrt(alpha[l]);
      sign[l] = v[j][l] >= 0 ? 1.0 : -1.0;
      v[j][l] += sign[l] * alpha[l];
    }
    for (int t = j; t < m; ++t) JAXSTAB_LANES vn2[l] += v[t][l] * v[t][l];
    JAXSTAB_LANES {
      hscale[j][l] = vn2[l] > tiny ? 2.0 / vn2[l] : 0.0;
      R[j * 6 + j][l] = -sign[l] * alpha[l];
    }
    for (int k = j + 1; k < 6; ++k) {
      double (*ck)[L] = cols + k * m;
      alignas(32) double f[L] = {};
      for (int t = j; t < m; ++t) JAXSTAB_LANES f[l] += v[t][l] * ck[t][l];
      JAXSTAB_LANES f[l] *= hscale[j][l];
      for (int t = j; t < m; ++t) JAXSTAB_LANES ck[t][l] -= f[l] * v[t][l];
      JAXSTAB_LANES R[j * 6 + k][l] = ck[j][l];
    }
    JAXSTAB_LANES {
      rdiag[j][l] = std::fabs(R[j * 6 + j][l]);
      rdiag_max[l] = std::max(rdiag_max[l], rdiag[j][l]);
    }
  }
  double (&rank_tol)[L] = lp->rank_tol;
  JAXSTAB_LANES rank_tol[l] = 64.0 * eps * m * std::max(rdiag_max[l], tiny);
  // The null-space basis U = H_0 ... H_5 [0; I_d] (m x d, row-major), as in Setup.
  alignas(32) double U[m * d][L];
  for (int k = 0; k < m * d; ++k) JAXSTAB_LANES U[k][l] = 0.0;
  for (int a = 0; a < d; ++a) JAXSTAB_LANES U[(6 + a) * d + a][l] = 1.0;
  for (int i = 5; i >= 0; --i) {
    const double (*v)[L] = hv + i * m;
    alignas(32) double r[d][L] = {};
    for (int t = i; t < m; ++t)
      for (int a = 0; a < d; ++a) JAXSTAB_LANES r[a][l] += v[t][l] * U[t * d + a][l];
    for (int t = i; t < m; ++t) {
      alignas(32) double f[L];
      JAXSTAB_LANES f[l] = hscale[i][l] * v[t][l];
      for (int a = 0; a < d; ++a) JAXSTAB_LANES U[t * d + a][l] -= f[l] * r[a][l];
    }
  }
  // Particular solution: R^T coef = -en (tiny pivots give zero), up = Q [coef; 0].
  double (&up)[m][L] = lp->up;
  for (int k = 0; k < m; ++k) JAXSTAB_LANES up[k][l] = 0.0;
  for (int j = 0; j < 6; ++j) {
    alignas(32) double acc[L];
    JAXSTAB_LANES acc[l] = -en[j][l];
    for (int i = 0; i < j; ++i) JAXSTAB_LANES acc[l] -= R[i * 6 + j][l] * up[i][l];
    JAXSTAB_LANES {
      const double piv = R[j * 6 + j][l];
      up[j][l] = std::fabs(piv) > rank_tol[l] ? acc[l] / piv : 0.0;
    }
  }
  for (int i = 5; i >= 0; --i) {
    const double (*v)[L] = hv + i * m;
    alignas(32) double f[L] = {};
    for (int t = i; t < m; ++t) JAXSTAB_LANES f[l] += v[t][l] * up[t][l];
    JAXSTAB_LANES f[l] *= hscale[i][l];
    for (int t = i; t < m; ++t) JAXSTAB_LANES up[t][l] -= f[l] * v[t][l];
  }
  // Consistency of the normalized balance.
  alignas(32) double res2[L] = {}, en2[L] = {}, up2[L] = {};
  for (int j = 0; j < 6; ++j) {
    alignas(32) double r[L];
    JAXSTAB_LANES r[l] = 0.0;
    for (int k = 0; k < m; ++k) JAXSTAB_LANES r[l] += Gn[j * m + k][l] * up[k][l];
    JAXSTAB_LANES {
      r[l] += en[j][l];
      res2[l] += r[l] * r[l];
      en2[l] += en[j][l] * en[j][l];
    }
  }
  for (int k = 0; k < m; ++k) JAXSTAB_LANES up2[l] += up[k][l] * up[k][l];
  // Right-hand sides at z = 0 (w = w_p = sw up).
  alignas(32) double w[m][L];
  double (&hu)[p][L] = lp->hu;
  double (&hl)[p][L] = lp->hl;
  for (int k = 0; k < m; ++k) JAXSTAB_LANES w[k][l] = sw[k][l] * up[k][l];
  for (int i = 0; i < n; ++i) {
    alignas(32) double t0[L];
    JAXSTAB_LANES t0[l] = 0.0;
    for (int k = 0; k < m; ++k) JAXSTAB_LANES t0[l] += JT[i * m + k][l] * w[k][l];
    JAXSTAB_LANES {
      t0[l] += toff[i][l];
      hu[i][l] = (hi[i][l] - t0[l]) * sinv[i][l];
      hl[i][l] = (t0[l] - lo[i][l]) * sinv[i][l];
    }
  }
  for (int k = 0; k < m; ++k) JAXSTAB_LANES {
    hu[n + k][l] = (hi[n + k][l] - w[k][l]) * sinv[n + k][l];
    hl[n + k][l] = (w[k][l] - lo[n + k][l]) * sinv[n + k][l];
  }
  // LP rows, column-major as Workspace::B: box rows U, torque rows JT_i (sw U) / sigma_i.
  double (&B)[d * p][L] = lp->B;
  double (&rnorm)[p][L] = lp->rnorm;
  for (int k = 0; k < m; ++k)
    for (int a = 0; a < d; ++a) JAXSTAB_LANES {
      B[a * p + n + k][l] = U[k * d + a][l];
      U[k * d + a][l] *= sw[k][l];  // U becomes W = sw U
    }
  for (int i = 0; i < n; ++i) {
    alignas(32) double acc[d][L] = {};
    for (int k = 0; k < m; ++k)
      for (int a = 0; a < d; ++a) JAXSTAB_LANES acc[a][l] += JT[i * m + k][l] * U[k * d + a][l];
    for (int a = 0; a < d; ++a) JAXSTAB_LANES B[a * p + i][l] = acc[a][l] * sinv[i][l];
  }
  for (int i = 0; i < p; ++i) JAXSTAB_LANES rnorm[i][l] = 1.0;
  for (int a = 0; a < d; ++a)
    for (int i = 0; i < p; ++i) JAXSTAB_LANES rnorm[i][l] += B[a * p + i][l] * B[a * p + i][l];
  double (&rinv)[p][L] = lp->rinv;
  for (int i = 0; i < p; ++i) JAXSTAB_LANES {
    rnorm[i][l] = std::sqrt(rnorm[i][l]);
    rinv[i][l] = 1.0 / rnorm[i][l];
  }
  // The flags (and the rank tolerance) into each Workspace; the rest stays in lp's lanes,
  // which SimplexBlock and FinishBlock read, and goes into a Workspace only where a problem
  // goes on alone (PutSetup).
  for (int l = 0; l < L; ++l) {
    Workspace& o = *ws[l];
    o.rank_tol = rank_tol[l];
    bool deficient = false;
    for (int j = 0; j < 6; ++j) deficient |= rdiag[j][l] <= rank_tol[l];
    o.rank_deficient = deficient;
    const double escale = std::sqrt(en2[l]) + std::sqrt(up2[l]);
    o.inconsistent = std::sqrt(res2[l]) > 1e3 * eps * (escale + tiny);
  }
#undef JAXSTAB_LANES
}

// SetupBlock's results into the Workspaces, what Finish, AfterSimplex and Smooth read (the
// multipliers: sigma, rs, hv, hscale, R; the answers: up, J^T, tau_offset; the simplex: B,
// hu, hl, rnorm, rinv): lane < 0 all four lanes (AVX transposes), else that lane's
// Workspace alone.
template <int M, int N>
void Workspace::PutSetup(Workspace* const* ws, const LaneLp<M, N>* lp, int lane) {
  constexpr int L = kLanes, m = M, n = N, p = N + M, d = M - 6;
  double* dst[L];
  auto scatter = [&](std::vector<double> Workspace::*array, const double (*from)[L], int count) {
    if (lane >= 0) {
      double* to = (ws[lane]->*array).data();
      for (int k = 0; k < count; ++k) to[k] = from[k][lane];
      return;
    }
    for (int l = 0; l < L; ++l) dst[l] = (ws[l]->*array).data();
    ScatterLanes(dst, from, count);
  };
  scatter(&Workspace::sigma, lp->sigma, p);
  scatter(&Workspace::hu, lp->hu, p);
  scatter(&Workspace::hl, lp->hl, p);
  scatter(&Workspace::rnorm, lp->rnorm, p);
  scatter(&Workspace::rinv, lp->rinv, p);
  scatter(&Workspace::B, lp->B, d * p);
  scatter(&Workspace::hv, lp->hv, 6 * m);
  scatter(&Workspace::R, lp->R, 36);
  scatter(&Workspace::rs, lp->rs, 6);
  scatter(&Workspace::hscale, lp->hscale, 6);
  scatter(&Workspace::up, lp->up, m);
  scatter(&Workspace::JT, lp->JT, n * m);
  scatter(&Workspace::toff, lp->toff, n);
}

// The simplex of a block of kLanes problems in lockstep: Start and the steps of SimplexLoop,
// structure of arrays as SetupBlock (x[i][l]: entry i of problem l), on the LP rows SetupBlock
// left in lp. Every lane takes its own rows (the leaving row q and the entering row e per
// lane: gathers, Pick), the loops over the rows and the inverse run on V4 (one AVX
// operation for the four problems), and each lane's arithmetic is Simplex's in its order (but
// the norm of the direction, a sum that may associate differently: it only scales the rate
// tolerance; with -ffp-contract=off -fno-associative-math the answers are bit-identical to
// the scalar path's). Only the common step runs here: a lane about to take any other (an
// artificial row with no blocking row, a NaN ratio or multiplier, a tiny pivot, Bland's
// rule, the refactorization every 64 steps, the step limit) leaves the lanes with its state
// of before that step, which its Workspace takes on (SimplexLoop goes on from there),
// exactly as if it had run there throughout. A lane that converges leaves x, the multipliers
// (Binv's row d) and the basis in its Workspace, what AfterSimplex reads. run[l]: lane l
// takes part (the others, and lanes that have left, compute garbage that nothing reads;
// their row indices stay in range).
template <int M, int N>
void Workspace::SimplexBlock(Workspace* const* ws, const bool* run, const LpConfig& cfg,
                             LaneLp<M, N>* lp) {
  static_assert(kLanes == 4, "V4 holds four lanes");
  constexpr int L = kLanes, p = N + M, d = M - 6, nv = M - 5, nc = 2 * p + 1;
  constexpr int ld = (M - 2) & ~3;
  const double inf = std::numeric_limits<double>::infinity();
  const V4 zero = {0.0, 0.0, 0.0, 0.0}, one = zero + 1.0, vinf = zero + inf;
  const I4 none = {0, 0, 0, 0};
  const V4u* B = reinterpret_cast<const V4u*>(lp->B);
  const V4u* hu = reinterpret_cast<const V4u*>(lp->hu);
  const V4u* hl = reinterpret_cast<const V4u*>(lp->hl);
  const V4u* rn = reinterpret_cast<const V4u*>(lp->rnorm);
  const V4u* ri = reinterpret_cast<const V4u*>(lp->rinv);
  V4* __restrict x = lp->x;
  V4* __restrict sl = lp->sl;
  V4* __restrict rt = lp->rt;
  V4* __restrict op = lp->op;
  V4 (*__restrict Bi)[nv] = lp->Bi;
  V4* __restrict dr = lp->dr;
  V4* __restrict u = lp->u;
  V4* __restrict rw = lp->rw;
  I4* __restrict isart = lp->isart;
  int (&bas)[L][nv] = lp->bas;
  // The loop state of SimplexLoop per lane: artificial rows left, steps, the degenerate run
  // (as doubles), Bland's rule and whether the lane is still here (masks).
  V4 art = zero + d, steps = zero, degrun = zero;
  I4 bland = none, live = none;
  const double stop = static_cast<double>(std::min<int64_t>(cfg.max_steps, 64));  // (refactor)
  // Start: the tightest right-hand side s0 (the smallest of hu, hl and the cap 1), the first
  // row that holds it (the rows in reverse order: the last one assigned is the first); a lane
  // with a NaN there goes the scalar way (Simplex) at once.
  V4 s0 = one;
  I4 j0 = none + 2 * p, nan = none;
  for (int i = 0; i < p; ++i) {
    nan |= (hu[i] != hu[i]) | (hl[i] != hl[i]);
    s0 = hu[i] < s0 ? hu[i] : s0;
    s0 = hl[i] < s0 ? hl[i] : s0;
  }
  for (int i = p - 1; i >= 0; --i) j0 = hl[i] <= s0 ? none + (p + i) : j0;
  for (int i = p - 1; i >= 0; --i) j0 = hu[i] <= s0 ? none + i : j0;
  for (int l = 0; l < L; ++l) {
    const int j = static_cast<int>(j0[l]);
    s0[l] = j < p ? hu[j][l] : j < 2 * p ? hl[j - p][l] : 1.0;  // (its zero's sign, as Start)
    live[l] = run[l] && nan[l] == 0 ? -1 : 0;
    lp->done[l] = false;
    if (run[l] && !live[l]) {
      PutSetup<M, N>(ws, lp, l);
      ws[l]->Simplex<M, N>(cfg);
    }
  }
  for (int a = 0; a < nv; ++a) x[a] = zero;
  x[d] = s0;
  for (int i = 0; i < p; ++i) {
    sl[i] = (hu[i] - s0) / rn[i];
    sl[p + i] = (hl[i] - s0) / rn[i];
  }
  sl[2 * p] = one - s0;
  for (int j = 0; j < nc; ++j) op[j] = one;
  for (int r = 0; r < nv; ++r)
    for (int c = 0; c < nv; ++c) Bi[r][c] = zero;
  for (int a = 0; a < nv; ++a) isart[a] = none - (a < d);
  for (int l = 0; l < L; ++l) {
    const int j = static_cast<int>(j0[l]);
    sl[j][l] = 0.0;
    op[j][l] = 0.0;
    for (int a = 0; a < d; ++a) bas[l][a] = nc + a;
    bas[l][d] = j;
    // the row (b', c) of j: the inverse is [[I, 0], [-b' / c, 1 / c]]
    const int i = j < p ? j : j - p;
    const double c = j < 2 * p ? ri[i][l] : 1.0;
    for (int a = 0; a < d; ++a) {
      const double ba = j < p ? ri[i][l] * B[a * p + i][l]
                              : j < 2 * p ? -ri[i][l] * B[a * p + i][l] : 0.0;
      Bi[a][a][l] = 1.0;
      Bi[d][a][l] = -ba / c;
    }
    Bi[d][d][l] = 1.0 / c;
  }
  // A lane's state into its Workspace: all of it (`all`: SimplexLoop goes on from there), or
  // what AfterSimplex reads (converged).
  auto put = [&](int l, bool all) {
    Workspace& w = *ws[l];
    w.steps = static_cast<int32_t>(steps[l]);
    for (int a = 0; a < nv; ++a) w.x[a] = x[a][l];
    for (int a = 0; a < nv; ++a) w.basis[a] = bas[l][a];
    double* wb = w.Binv.data();
    for (int r = all ? 0 : d; r < nv; ++r)
      for (int c = 0; c < nv; ++c) wb[r * ld + c] = Bi[r][c][l];
    if (!all) return;
    for (int j = 0; j < nc; ++j) w.slack[j] = sl[j][l];
    std::fill(w.in_basis.begin(), w.in_basis.end(), 0);
    std::fill(w.open.begin(), w.open.end(), 1.0);
    for (int a = 0; a < nv; ++a)
      if (bas[l][a] < nc) { w.in_basis[bas[l][a]] = 1; w.open[bas[l][a]] = 0.0; }
  };
  auto leave = [&](int l) {
    PutSetup<M, N>(ws, lp, l);
    put(l, true);
    ws[l]->SimplexLoop<M, N>(cfg, static_cast<int>(art[l]), static_cast<int>(degrun[l]),
                             bland[l] != 0);
    live[l] = 0;
  };
  while (Any4(live)) {
    // The row to leave (SimplexLoop's rules, both phases in every lane): the artificial row
    // of largest |multiplier| (and its sign), or the real row of most negative multiplier.
    const V4* lam = Bi[d];
    V4 best = zero - 1.0, sbest = zero, worst = zero - kLamTol;
    I4 qa = none - 1, qr = none - 1, bad = none;
#pragma GCC unroll 16
    for (int i = 0; i < nv; ++i) {
      const V4 li = lam[i], ai = li < 0.0 ? -li : li;
      bad |= ~(ai < inf);  // (not finite)
      const I4 ta = isart[i] & (ai > best);
      best = ta ? ai : best;
      sbest = ta ? li : sbest;
      qa = ta ? none + i : qa;
      const I4 tr = ~isart[i] & (li < worst);
      worst = tr ? li : worst;
      qr = tr ? none + i : qr;
    }
    const I4 in_art = art > 0.0;
    I4 q = in_art ? qa : qr;
    const I4 go = live & ~((steps + 1.0 >= stop) | bland | bad | (in_art & (qa < 0)));
    const I4 done = go & ~in_art & (qr < 0);  // no negative multiplier: optimal
    if (Any4(live & ~(go & ~done))) {
      for (int l = 0; l < L; ++l) {
        if (!live[l] || (go[l] && !done[l])) continue;
        if (go[l]) {
          put(l, false);
          ws[l]->status = kConverged;
          lp->done[l] = true;
          for (int a = 0; a < nv; ++a) {
            lp->xd[a][l] = x[a][l];
            lp->lamd[a][l] = lam[a][l];
          }
          live[l] = 0;
        } else {
          leave(l);
        }
      }
      if (!Any4(live)) break;
    }
    q = live ? q : none;  // (in range)
    const V4 sdir = in_art ? (sbest >= 0.0 ? one : -one) : -one;
    // The direction (sdir times the column q of Binv) and the rates of every real row.
    for (int r = 0; r < nv; ++r) dr[r] = sdir * Pick(Bi[r], q);
    V4 rtol = zero;
    for (int r = 0; r < nv; ++r) rtol += dr[r] * dr[r];
    rtol = kRateTol * Sqrt4(rtol);
    V4 dz[d];  // (in registers)
    for (int a = 0; a < d; ++a) dz[a] = dr[a];
    const V4 ds = dr[d];
#pragma GCC unroll 2
    for (int i = 0; i < p; ++i) {
      V4 acc = zero;
      for (int a = 0; a < d; ++a) acc += dz[a] * B[a * p + i];
      rt[i] = (acc + ds) * ri[i];
      rt[p + i] = (ds - acc) * ri[i];
    }
    rt[2 * p] = ds;
    // Ratio test (RatioTest's common case, FirstRatioMin): the first row at the smallest
    // ratio. The ratios are >= 0 or +inf but for NaN, so their sum is NaN only if one is: a
    // NaN ratio, or none finite, leaves the lanes.
    V4 tmin = vinf, nansum = zero;
    I4 e = none + nc, jv = none;
#pragma GCC unroll 128
    for (int j = 0; j < nc; ++j) {
      const V4 r = rt[j] * op[j];  // 0 (or NaN) in the basis: never blocks
      const V4 s = sl[j] < 0.0 ? zero : sl[j];  // std::max(slack, 0.0)
      const V4 tj = r > rtol ? s / r : vinf;
      nansum += tj;
      const I4 lt = tj < tmin;
      tmin = lt ? tj : tmin;
      e = lt ? jv : e;
      jv += 1;
    }
    I4 fail = (nansum != nansum) | (e >= nc);
    e = live & ~fail ? e : none + 2 * p;  // (in range)
    // The entering row a_e of each lane (ConstraintRow), u = a_e^T Binv, the pivot and the
    // step; a lane whose step fails leaves here, before any of its state changes.
    {
      const I4 upper = e < p, cap = e >= 2 * p;
      const I4 i = cap ? none : upper ? e : e - p;
      const V4 rie = Pick(ri, i);
      const V4 f = upper ? rie : -rie;
      for (int a = 0; a < d; ++a) rw[a] = cap ? zero : f * Pick(B + a * p, i);
      rw[d] = cap ? one : rie;
    }
    for (int c = 0; c < nv; ++c) {
      V4 acc = rw[0] * Bi[0][c];
      for (int r = 1; r < nv; ++r) acc += rw[r] * Bi[r][c];
      u[c] = acc;
    }
    const V4 pivot = Pick(u, q);
    const V4 se = Pick(sl, e);
    V4 te = (se < 0.0 ? zero : se) / Pick(rt, e);
    fail |= ~((te < 0.0 ? -te : te) < inf) | ~((pivot < 0.0 ? -pivot : pivot) > kPivotTol);
    if (Any4(live & fail)) {
      for (int l = 0; l < L; ++l)
        if (live[l] && fail[l]) leave(l);
      if (!Any4(live)) break;
    }
    const V4 inv = one / pivot;
    for (int l = 0; l < L; ++l) u[q[l]][l] -= 1.0;
    // The step, and the pivot: row q of the basis matrix becomes a_e (Sherman-Morrison; the
    // column q of Binv is sdir dr, exactly).
    for (int r = 0; r < nv; ++r) x[r] += te * dr[r];
#pragma GCC unroll 128
    for (int j = 0; j < nc; ++j) sl[j] -= te * rt[j];
    for (int r = 0; r < nv; ++r) {
      const V4 f = (sdir * dr[r]) * inv;
      for (int c = 0; c < nv; ++c) Bi[r][c] -= f * u[c];
    }
    for (int l = 0; l < L; ++l) {
      if (!live[l]) continue;
      const int qq = static_cast<int>(q[l]), ee = static_cast<int>(e[l]), old = bas[l][qq];
      sl[ee][l] = 0.0;
      if (old >= nc) { art[l] -= 1.0; isart[qq][l] = 0; } else op[old][l] = 1.0;
      bas[l][qq] = ee;
      op[ee][l] = 0.0;
    }
    steps = live ? steps + 1.0 : steps;
    degrun = te <= kStepTol ? degrun + 1.0 : zero;
    bland |= degrun > 2.0 * nv;
  }
}

// The certificate and the answers (Certified, then AfterSimplex's common case, Answers and
// BalanceMultipliers) of the lanes whose simplex converged in SimplexBlock (lp->done), on
// V4 as there, in each lane Certified's and Answers' arithmetic in their order (the smallest
// slack in row order: the same value as MinSlack's, which takes the rows four at a time but
// recomputes a zero in order); the answers are scattered into each problem's Workspace. A
// lane that is not certified here, or holds a NaN slack or a non-finite vertex, goes the
// scalar way instead (AfterSimplex: a refactorization, more steps, its fallbacks).
template <int M, int N>
void Workspace::FinishBlock(Workspace* const* ws, const LpConfig& cfg, LaneLp<M, N>* lp) {
  constexpr int L = kLanes, m = M, n = N, p = N + M, d = M - 6, nv = M - 5;
  bool any = false;
  for (int l = 0; l < L; ++l) any |= lp->done[l];
  if (!any) return;
  const V4 zero = {0.0, 0.0, 0.0, 0.0}, one = zero + 1.0;
  const I4 none = {0, 0, 0, 0};
  const double inf = std::numeric_limits<double>::infinity();
  const V4u* B = reinterpret_cast<const V4u*>(lp->B);
  const V4u* hu = reinterpret_cast<const V4u*>(lp->hu);
  const V4u* hl = reinterpret_cast<const V4u*>(lp->hl);
  const V4u* rn = reinterpret_cast<const V4u*>(lp->rnorm);
  const V4u* ri = reinterpret_cast<const V4u*>(lp->rinv);
  const V4u* JT = reinterpret_cast<const V4u*>(lp->JT);
  const V4u* toff = reinterpret_cast<const V4u*>(lp->toff);
  const V4u* sg = reinterpret_cast<const V4u*>(lp->sigma);
  const V4u* rs = reinterpret_cast<const V4u*>(lp->rs);
  const V4u* hv = reinterpret_cast<const V4u*>(lp->hv);
  const V4u* hs = reinterpret_cast<const V4u*>(lp->hscale);
  const V4u* R = reinterpret_cast<const V4u*>(lp->R);
  const V4u* up = reinterpret_cast<const V4u*>(lp->up);
  const V4 rtol = *reinterpret_cast<const V4u*>(lp->rank_tol);
  const V4* x = lp->xd;
  const V4* lam = lp->lamd;
  // The smallest normalized slack s at z (MinSlack), and a NaN among the slacks.
  V4 s = one;
  I4 bad = none;
  for (int i = 0; i < p; ++i) {
    V4 bz = zero;
    for (int a = 0; a < d; ++a) bz += x[a] * B[a * p + i];
    const V4 su = hu[i] - bz, sl = hl[i] + bz;
    bad |= (su != su) | (sl != sl);
    const V4 t = sl < su ? sl : su;  // std::min(su, sl)
    s = t < s ? t : s;
  }
  // Weak duality (Certified): the residual of stationarity dv = e_s - sum lam_i a_i and the
  // bound sum lam_i b_i; the multipliers of the unscaled rows into pu, pl (Answers).
  V4 dv[nv], pu[p], pl[p];
  for (int t = 0; t < nv; ++t) dv[t] = zero;
  dv[d] = one;
  for (int i = 0; i < p; ++i) { pu[i] = zero; pl[i] = zero; }
  V4 bound = zero;
  for (int i = 0; i < nv; ++i) {
    const I4 j = {lp->bas[0][i], lp->bas[1][i], lp->bas[2][i], lp->bas[3][i]};
    const I4 upper = j < p, cap = j >= 2 * p;  // (no artificial row is left in `done` lanes)
    const I4 k = upper ? j : cap ? none : j - p;  // (in range)
    bad |= lam[i] < -kLamTol;  // (not certified)
    const V4 li = lam[i] < 0.0 ? zero : lam[i];  // std::max(lam, 0.0)
    const V4 rie = Pick(ri, k), f = upper ? rie : -rie;
    for (int a = 0; a < d; ++a) dv[a] -= li * (cap ? zero : f * Pick(B + a * p, k));
    dv[d] -= li * (cap ? one : rie);
    const V4 rhs = upper ? Pick(hu, k) : cap ? one : Pick(hl, k);
    const V4 rnj = cap ? one : Pick(rn, k);
    bound += li * rhs / rnj;
    const V4 mult = li / rnj;
    for (int l = 0; l < L; ++l) {
      if (j[l] < p) pu[j[l]][l] = mult[l];
      else if (j[l] < 2 * p) pl[j[l] - p][l] = mult[l];
    }
  }
  V4 zb = zero;
  for (int k = 0; k < m; ++k) {
    const V4 v = (hu[n + k] < hl[n + k] ? hl[n + k] : hu[n + k]) - s;  // std::max, then - s
    zb = zb < v ? v : zb;
  }
  zb *= std::sqrt(static_cast<double>(m));
  V4 rz2 = zero;
  for (int a = 0; a < d; ++a) rz2 += dv[a] * dv[a];
  const V4 as = s < 0.0 ? -s : s, ad = dv[d] < 0.0 ? -dv[d] : dv[d];
  bound += Sqrt4(rz2) * zb + ad * (1.0 < as ? as : one);
  const V4 ab = bound < 0.0 ? -bound : bound;
  const I4 ok = ~bad & (ab < inf) & (bound - s <= 10.0 * cfg.tol * (1.0 + as));
  // The answers (Answers): w = sw (up + U z), torques = J^T w + tau_offset.
  V4 w[m], tq[n], g[m], y[6];
  I4 finite = none - 1;
  for (int a = 0; a < nv; ++a) finite &= (x[a] < 0.0 ? -x[a] : x[a]) < inf;
  for (int k = 0; k < m; ++k) {
    V4 acc = zero;
    for (int a = 0; a < d; ++a) acc += x[a] * B[a * p + n + k];
    w[k] = (acc + up[k]) * sg[n + k];
  }
  for (int i = 0; i < n; ++i) {
    V4 acc = zero;
    for (int k = 0; k < m; ++k) acc += JT[i * m + k] * w[k];
    tq[i] = acc + toff[i];
  }
  // The balance multipliers (BalanceMultipliers): R (rs y) = -Q1^T (sw gw).
  for (int k = 0; k < m; ++k) g[k] = (pl[n + k] - pu[n + k]) / sg[n + k];
  for (int i = 0; i < n; ++i) {
    const V4 ci = (pl[i] - pu[i]) / sg[i];
    for (int k = 0; k < m; ++k) g[k] -= (-ci) * JT[i * m + k];
  }
  for (int k = 0; k < m; ++k) g[k] *= sg[n + k];
  for (int i = 0; i < 6; ++i) {
    const V4u* v = hv + i * m;
    V4 dot = zero;
    for (int t = 0; t < m; ++t) dot += v[t] * g[t];
    const V4 f = hs[i] * dot;
    for (int t = 0; t < m; ++t) g[t] -= f * v[t];
  }
  for (int j = 5; j >= 0; --j) {
    V4 acc = -g[j];
    for (int i = j + 1; i < 6; ++i) acc -= R[j * 6 + i] * y[i];
    const V4 piv = R[j * 6 + j];
    y[j] = (piv < 0.0 ? -piv : piv) > rtol ? acc / piv : zero;
  }
  for (int j = 0; j < 6; ++j) y[j] /= rs[j];
  // Into the Workspaces, or the scalar way.
  static_assert(L == 4, "ScatterLanes moves four lanes");
  bool keep[L];
  double* dst[L];
  for (int l = 0; l < L; ++l) keep[l] = lp->done[l] && ok[l] && finite[l];
  for (int l = 0; l < L; ++l)
    if (lp->done[l] && !keep[l]) {
      PutSetup<M, N>(ws, lp, l);
      ws[l]->AfterSimplex<M, N>(cfg);
    }
  const bool all = keep[0] && keep[1] && keep[2] && keep[3];
  auto scatter = [&](std::vector<double> Workspace::*array, const V4* from, int count) {
    if (all) {
      for (int l = 0; l < L; ++l) dst[l] = (ws[l]->*array).data();
      ScatterLanes(dst, reinterpret_cast<const double (*)[4]>(from), count);
      return;
    }
    for (int l = 0; l < L; ++l)
      if (keep[l])
        for (int k = 0; k < count; ++k) (ws[l]->*array)[k] = from[k][l];
  };
  scatter(&Workspace::w, w, m);
  scatter(&Workspace::torques, tq, n);
  scatter(&Workspace::pu, pu, p);
  scatter(&Workspace::pl, pl, p);
  scatter(&Workspace::y, y, 6);
  for (int l = 0; l < L; ++l) {
    if (!keep[l]) continue;
    Workspace& o = *ws[l];
    o.margin = s[l];
    o.status = o.rank_deficient ? kRankDeficient : kConverged;
  }
}

}  // namespace jaxstab

#endif  // JAXSTAB_LP_BLOCK_H_
