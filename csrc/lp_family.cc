// The family path of the grasp LP (SolveFamilyBatch): many external wrenches, one grasp
// (Workspace::SolveFamily), each problem started from the previous one's optimal basis.
//
// Changing the external wrench changes only the right-hand sides hu, hl of the LP (through the
// particular solution): its rows (B, their norms) and so the basis matrix of any set of rows
// and its inverse Binv stay the same, and so do the multipliers lam = Binv[d] of a basis. The
// previous wrench's optimal basis is therefore dual feasible for the next one; at the next
// right-hand sides its vertex x = Binv b_B may violate some rows, and the dual simplex method
// restores primal feasibility while it keeps lam >= 0: each step takes the most violated row
// e into the basis and lets out the basis row q of the smallest lam_q / u_q over u_q > 0
// (u = a_e^T Binv: a_e in the basis rows), so that every multiplier stays >= 0. Primal and
// dual feasible is optimal. The pivot is the primal simplex's (Sherman-Morrison on Binv), and
// the answer goes through the same certificate (AfterSimplex).

#include "margin_lp.h"
#include "isa_probe.h"
#include "lp_common.h"
#include "lp_setup.h"
#include "lp_simplex.h"

#include <algorithm>
#include <cmath>
#include <limits>

namespace jaxstab {

namespace {
constexpr double kFeasTol = 1e-13;      // a normalized slack below -kFeasTol is violated
constexpr double kDualPivotTol = 1e-9;  // u_q at most this never leaves (a tiny pivot)
constexpr int kWarmRefresh = 32;        // updates of Binv before the warm start recomputes it
}  // namespace

// x = Binv b_B and one step of iterative refinement, x += Binv (b_B - A_B x), with A_B the basis
// rows; with `multipliers` also lam = Binv[d] (lam^T A_B = e_s^T): lam += (e_s - A_B^T lam)^T
// Binv. Each step squares the relative error that Binv leaves (its drift).
template <int M, int N>
void Workspace::RefineVertex(bool multipliers) {
  JAXSTAB_SIZES;
  double* A_ = A.data();
  double* Bi = Binv.data();
  double* b = u.data();
  double* r = row.data();
  const int* bas = basis.data();
  for (int i = 0; i < nv; ++i) {
    ConstraintRow<M, N>(bas[i], A_ + (i * ld));
    b[i] = Rhs<M, N>(bas[i]) / RowNorm<M, N>(bas[i]);
  }
  for (int i = 0; i < nv; ++i) x[i] = Dot(Bi + (i * ld), b, nv);
  for (int i = 0; i < nv; ++i) r[i] = b[i] - Dot(A_ + (i * ld), x.data(), nv);
  for (int i = 0; i < nv; ++i) x[i] += Dot(Bi + (i * ld), r, nv);
  if (!multipliers) return;
  double* lam = Bi + (static_cast<size_t>(d) * ld);
  for (int t = 0; t < nv; ++t) r[t] = t == d ? 1.0 : 0.0;
  for (int i = 0; i < nv; ++i)
    for (int t = 0; t < nv; ++t) r[t] -= lam[i] * A_[i * ld + t];
  for (int t = 0; t < nv; ++t) b[t] = 0.0;
  for (int t = 0; t < nv; ++t)
    for (int i = 0; i < nv; ++i) b[i] += r[t] * Bi[t * ld + i];
  for (int i = 0; i < nv; ++i) lam[i] += b[i];
}

// Dual simplex steps from the current basis (all real rows, Binv its inverse) at the current
// right-hand sides. True with x optimal for the steps' tolerances (status kConverged); false
// where it cannot go on (a non-finite slack, no admissible pivot, too many steps): the caller
// then solves cold.
template <int M, int N>
bool Workspace::WarmSimplex(const LpConfig& cfg) {
  JAXSTAB_SIZES;
  constexpr int LD = M > 0 ? ((M - 2) & ~3) : 0;
  steps = 0;
  double* Bi = Binv.data();
  const double* lam = Bi + (static_cast<size_t>(d) * ld);
  int* bas = basis.data();
  for (int i = 0; i < nv; ++i)
    if (bas[i] >= nc) return false;
  // x = Binv b_B at the new right-hand sides (Binv afresh after kWarmRefresh updates). Binv,
  // updated by the earlier pivots, can be off by far more than the vertices they found (by
  // 1e-6 after a cold start's pivots through its artificial rows, measured): the steps use
  // this x, the answer a refined one.
  if (updates > kWarmRefresh) {
    if (!Refactor<M, N>()) return false;  // (x too)
    updates = 0;
  } else {
    double* b = u.data();
    for (int c = 0; c < nv; ++c) b[c] = Rhs<M, N>(bas[c]) / RowNorm<M, N>(bas[c]);
    for (int r = 0; r < nv; ++r) x[r] = Dot(Bi + (r * ld), b, nv);
  }
  const double* B_ = B.data();
  const double* rinv_ = rinv.data();
  const double* hu_ = hu.data();
  const double* hl_ = hl.data();
  double* sl = slack.data();
  double* rt = rate.data();
  double* bd = bz.data();
  double* dr = dir.data();
  double* u_ = u.data();
  double* rw = row.data();
  double* x_ = x.data();
  // slacks of every row at x (zero for the basis rows)
  Combine<(M > 0 && N > 0) ? M + N : 0>(bd, x_, B_, d, p, p);
  for (int i = 0; i < p; ++i) {
    sl[i] = (hu_[i] - bd[i] - x_[d]) * rinv_[i];
    sl[p + i] = (hl_[i] + bd[i] - x_[d]) * rinv_[i];
  }
  sl[2 * p] = 1.0 - x_[d];
  for (int i = 0; i < nv; ++i) sl[bas[i]] = 0.0;
  const int64_t limit = std::min<int64_t>(cfg.max_steps, 4 * nv + 16);
  for (int64_t it = 0;; ++it) {
    int e = -1;
    double worst = -kFeasTol;
    for (int j = 0; j < nc; ++j) {
      const double sj = sl[j];
      if (!(sj == sj)) return false;
      if (!in_basis[j] && sj < worst) { worst = sj; e = j; }
    }
    if (e < 0) {  // optimal: the vertex and its multipliers refined
      RefineVertex<M, N>(true);
      status = kConverged;
      return true;
    }
    if (it >= limit) return false;
    ConstraintRow<M, N>(e, rw);
    RowTimes<LD>(u_, rw, Bi, nv, ld);
    int q = -1;
    double best = std::numeric_limits<double>::infinity();
    for (int i = 0; i < nv; ++i) {
      if (!(u_[i] > kDualPivotTol)) continue;
      const double r = std::max(lam[i], 0.0) / u_[i];
      if (r < best) { best = r; q = i; }
    }
    if (q < 0) return false;
    ++steps;
    ++updates;
    // off row q along -Binv[:, q] until row e is tight
    const double t = -sl[e] / u_[q];
    for (int r = 0; r < nv; ++r) dr[r] = -Bi[r * ld + q];
    for (int r = 0; r < nv; ++r) x_[r] += t * dr[r];
    Combine<(M > 0 && N > 0) ? M + N : 0>(bd, dr, B_, d, p, p);
    const double ds = dr[d];
    for (int i = 0; i < p; ++i) {
      rt[i] = (bd[i] + ds) * rinv_[i];
      rt[p + i] = (ds - bd[i]) * rinv_[i];
    }
    rt[2 * p] = ds;
    for (int j = 0; j < nc; ++j) sl[j] -= t * rt[j];
    sl[e] = 0.0;
    const double pivot = u_[q];
    u_[q] -= 1.0;
    RankOne<LD>(Bi, u_, q, 1.0 / pivot, nv, ld);
    in_basis[bas[q]] = 0;
    open[bas[q]] = 1.0;
    bas[q] = e;
    in_basis[e] = 1;
    open[e] = 0.0;
  }
}

// Wrench k of family c (SolveFamily): warm where *warm (the previous wrench's basis is
// optimal and certified), else cold; *warm then says whether this one's basis may start the
// next. The status means what it means for a problem solved alone: the certificate is the
// same (AfterSimplex), and a warm start that does not end certified is solved again cold.
template <int M, int N, typename TI, typename TO>
void Workspace::FamilyMember(const FamilyIo<TI, TO>& io, int64_t c, int64_t k,
                             bool shared_invalid, bool* warm, const LpConfig& cfg) {
  const TI* we = io.wext + (c * io.q + k) * 6;
  for (int j = 0; j < 6; ++j) wext[j] = static_cast<double>(we[j]);
  invalid = shared_invalid || CountNonFinite(wext.data(), 6) != 0;
  if (!invalid) SetupRhs<M, N>(cfg);
  bool done = false;
  if (*warm && !invalid && !inconsistent && WarmSimplex<M, N>(cfg)) {
    AfterSimplex<M, N>(cfg);
    done = status == kConverged;
  }
  if (!done) {  // (steps: the cold solve's, from 0; Start computes Binv afresh)
    Finish<M, N>(cfg);
    updates = steps;
  }
  *warm = !invalid && !inconsistent && !rank_deficient && status == kConverged;
  const int64_t b = c * io.q + k;
  io.margin[b] = std::isfinite(margin) ? static_cast<TO>(margin) : std::numeric_limits<TO>::lowest();
  io.status[b] = status;
  io.steps[b] = steps;
}

template <int M, int N, typename TI, typename TO>
void Workspace::SolveFamily(const FamilyIo<TI, TO>& io, int64_t c, const LpConfig& cfg) {
  JAXSTAB_SIZES;
  auto copy = [](const TI* src, int64_t count, double* dst) {
    for (int64_t i = 0; i < count; ++i) dst[i] = static_cast<double>(src[i]);
  };
  copy(io.G + c * 6 * m, 6 * m, G.data());
  copy(io.JT + c * n * m, n * m, JT.data());
  copy(io.tlo + c * n, n, lo.data());
  copy(io.wlo + c * m, m, lo.data() + n);
  copy(io.thi + c * n, n, hi.data());
  copy(io.whi + c * m, m, hi.data() + n);
  copy(io.toff + c * n, n, toff.data());
  std::fill(wext.begin(), wext.end(), 0.0);  // (each wrench is checked on its own)
  CheckInput<M, N>();
  const bool shared_invalid = invalid;
  if (!shared_invalid) SetupShared<M, N>(cfg);
  bool warm = false;
  for (int64_t k = 0; k < io.q; ++k) FamilyMember<M, N>(io, c, k, shared_invalid, &warm, cfg);
}

namespace {
template <int M, int N, typename TI, typename TO>
void FamilyChunks(const FamilyIo<TI, TO>& io, Chunks& chunks, int m, int n, const LpConfig& cfg) {
  Workspace ws(m, n);
  ws.want_answers = false;  // (only margin, status and steps are returned)
  for (int64_t begin, end; chunks.Next(&begin, &end);)
    for (int64_t c = begin; c < end; ++c) ws.SolveFamily<M, N>(io, c, cfg);
}
}  // namespace

template <typename TI, typename TO>
void SolveFamilyBatch(const FamilyIo<TI, TO>& io, Chunks& chunks, int m, int n,
                      const LpConfig& cfg) {
#ifndef JAXSTAB_RUNTIME_SIZES_ONLY
#define JAXSTAB_LP_SIZE(MM, NN) \
  if (m == MM && n == NN) return FamilyChunks<MM, NN>(io, chunks, m, n, cfg);
#define JAXSTAB_LP_GRIPS(MM) \
  if (m == MM) return FamilyChunks<MM, 0>(io, chunks, m, n, cfg);
#include "lp_sizes.def"
#endif
  FamilyChunks<0, 0>(io, chunks, m, n, cfg);
}

template void SolveFamilyBatch<float, float>(const FamilyIo<float, float>&, Chunks&, int, int,
                                             const LpConfig&);
template void SolveFamilyBatch<double, double>(const FamilyIo<double, double>&, Chunks&, int, int,
                                               const LpConfig&);
template void SolveFamilyBatch<float, double>(const FamilyIo<float, double>&, Chunks&, int, int,
                                              const LpConfig&);

}  // namespace jaxstab

JAXSTAB_ISA_PROBE(lp_family)
