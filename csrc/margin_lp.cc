// The grasp-margin LP of one problem: see margin_lp.h for the method.

#include "margin_lp.h"

#include <algorithm>
#include <cmath>
#include <limits>

namespace jaxstab {

namespace {

inline double Dot(const double* a, const double* b, int k) {
  double acc = 0.0;
  for (int i = 0; i < k; ++i) acc += a[i] * b[i];
  return acc;
}

inline bool AllFinite(const std::vector<double>& v) {
  bool ok = true;
  for (double x : v) ok &= std::isfinite(x);
  return ok;
}

// Tolerances of the simplex method, for rows of order one (the normalized LP's).
constexpr double kRateTol = 1e-11;   // a row blocks only if it tightens faster (per unit move)
constexpr double kLamTol = 1e-11;    // a multiplier below -kLamTol is negative
constexpr double kStepTol = 1e-14;   // a step shorter than this is degenerate
constexpr double kPivotTol = 1e-13;  // smallest pivot of the refactorization

}  // namespace

Workspace::Workspace(int m_, int n_)
    : m(m_), n(n_), p(n_ + m_), d(m_ - 6), nv(m_ - 5), nc(2 * (n_ + m_) + 1),
      G(6 * m_), JT(static_cast<size_t>(n_) * m_), lo(p), hi(p), wext(6), toff(n_),
      sigma(p), rs(6), cols(6 * m_), hv(6 * m_), hscale(6), R(36), en(6),
      U(static_cast<size_t>(d) * m_), Q1(6 * m_), up(m_), B(static_cast<size_t>(d) * p),
      hu(p), hl(p), rnorm(p), rinv(p), sinv(p), x(nv), slack(nc), rate(nc), basis(nv), in_basis(nc),
      Binv(static_cast<size_t>(nv) * nv), A(static_cast<size_t>(nv) * nv), u(nv), dir(nv),
      row(nv), Q(static_cast<size_t>(m_) * m_), JTs(static_cast<size_t>(m_) * n_), bz(p),
      H(static_cast<size_t>(d) * d), zt(d), zbest(d), g(d), wu(p), wl(p), wub(p), wlb(p),
      w(m_), torques(n_), pu(p), pl(p), y(6) {}

void Workspace::CheckInput() {
  invalid = !(AllFinite(G) && AllFinite(JT) && AllFinite(lo) && AllFinite(hi) &&
              AllFinite(wext) && AllFinite(toff));
  for (int i = 0; i < p && !invalid; ++i)
    if (lo[i] > hi[i]) invalid = true;
}

void Workspace::Setup(const LpConfig& cfg) {
  const double eps = cfg.eps_in, tiny = cfg.tiny_in;
  // Row scales sigma = max(r, delta), delta = 1e-6 max(|lo|, |hi|, the group's largest r).
  double gmax_t = 0.0, gmax_w = 0.0;
  for (int i = 0; i < p; ++i) {
    const double r = 0.5 * (hi[i] - lo[i]);
    if (i < n) gmax_t = std::max(gmax_t, r); else gmax_w = std::max(gmax_w, r);
  }
  for (int i = 0; i < p; ++i) {
    const double r = 0.5 * (hi[i] - lo[i]);
    const double mag = std::max(std::fabs(lo[i]), std::fabs(hi[i]));
    const double delta = 1e-6 * std::max(mag, i < n ? gmax_t : gmax_w) + 1e3 * tiny;
    sigma[i] = std::max(r, delta);
    sinv[i] = 1.0 / sigma[i];
  }
  const double* sw = sigma.data() + n;
  // Balance rows in u units (w = sw * u), each scaled to unit norm: the rows of G_n.
  for (int j = 0; j < 6; ++j) {
    double* c = cols.data() + (j * m);
    for (int k = 0; k < m; ++k) c[k] = G[j * m + k] * sw[k];
    const double nrm = std::sqrt(Dot(c, c, m));
    rs[j] = nrm > tiny ? nrm : 1.0;
    const double inv = 1.0 / rs[j];
    for (int k = 0; k < m; ++k) c[k] *= inv;
    en[j] = wext[j] / rs[j];
  }
  std::copy(cols.begin(), cols.end(), Q1.begin());  // G_n kept for the consistency check
  // Householder QR of G_n^T (m x 6), column by column.
  double rdiag[6];
  double rdiag_max = 0.0;
  for (int j = 0; j < 6; ++j) {
    double* v = hv.data() + (j * m);
    const double* c = cols.data() + (j * m);
    for (int k = 0; k < m; ++k) v[k] = k >= j ? c[k] : 0.0;
    const double alpha = std::sqrt(Dot(v, v, m));
    const double sign = v[j] >= 0 ? 1.0 : -1.0;
    v[j] += sign * alpha;
    const double vn2 = Dot(v, v, m);
    hscale[j] = vn2 > tiny ? 2.0 / vn2 : 0.0;
    R[j * 6 + j] = -sign * alpha;
    for (int k = j + 1; k < 6; ++k) {
      double* ck = cols.data() + (k * m);
      const double f = hscale[j] * Dot(v, ck, m);
      for (int t = 0; t < m; ++t) ck[t] -= f * v[t];
      R[j * 6 + k] = ck[j];
    }
    for (int k = 0; k < j; ++k) R[j * 6 + k] = 0.0;
    rdiag[j] = std::fabs(R[j * 6 + j]);
    rdiag_max = std::max(rdiag_max, rdiag[j]);
  }
  rank_tol = 64.0 * eps * m * std::max(rdiag_max, tiny);
  rank_deficient = false;
  for (int j = 0; j < 6; ++j) rank_deficient |= rdiag[j] <= rank_tol;
  // Q = H_0 ... H_5, accumulated from the right: Q <- H_i Q for i = 5 .. 0 (rows t >= i).
  std::fill(Q.begin(), Q.end(), 0.0);
  for (int k = 0; k < m; ++k) Q[k * m + k] = 1.0;
  for (int i = 5; i >= 0; --i) {
    const double* v = hv.data() + (i * m);
    double* r = bz.data();  // (m <= p) scratch: r = v^T Q
    std::fill(r, r + m, 0.0);
    for (int t = i; t < m; ++t) {
      const double vt = v[t];
      const double* qt = Q.data() + (t * m);
      for (int c = 0; c < m; ++c) r[c] += vt * qt[c];
    }
    for (int t = i; t < m; ++t) {
      const double f = hscale[i] * v[t];
      double* qt = Q.data() + (t * m);
      for (int c = 0; c < m; ++c) qt[c] -= f * r[c];
    }
  }
  // Particular solution: R^T coef = -en (tiny pivots give zero), up = Q [coef; 0].
  double coef[6];
  for (int j = 0; j < 6; ++j) {
    double acc = -en[j];
    for (int i = 0; i < j; ++i) acc -= R[i * 6 + j] * coef[i];
    const double piv = R[j * 6 + j];
    coef[j] = std::fabs(piv) > rank_tol ? acc / piv : 0.0;
  }
  for (int k = 0; k < m; ++k) up[k] = Dot(Q.data() + (k * m), coef, 6);
  // Consistency of the normalized balance (Q1 still holds G_n).
  double res2 = 0.0, en2 = 0.0;
  for (int j = 0; j < 6; ++j) {
    const double r = en[j] + Dot(Q1.data() + (j * m), up.data(), m);
    res2 += r * r;
    en2 += en[j] * en[j];
  }
  const double escale = std::sqrt(en2) + std::sqrt(Dot(up.data(), up.data(), m));
  inconsistent = std::sqrt(res2) > 1e3 * eps * (escale + tiny);
  // Q1 (first six columns, for the balance multipliers) and the null-space basis U.
  for (int k = 0; k < m; ++k) {
    const double* qk = Q.data() + (k * m);
    for (int c = 0; c < 6; ++c) Q1[c * m + k] = qk[c];
    for (int a = 0; a < d; ++a) U[a * m + k] = qk[6 + a];
  }
  // Right-hand sides at z = 0 (w = w_p = sw up).
  for (int k = 0; k < m; ++k) w[k] = sw[k] * up[k];
  for (int i = 0; i < n; ++i) {
    const double t0 = Dot(JT.data() + (i * m), w.data(), m) + toff[i];
    hu[i] = (hi[i] - t0) * sinv[i];
    hl[i] = (t0 - lo[i]) * sinv[i];
  }
  for (int k = 0; k < m; ++k) {
    hu[n + k] = (hi[n + k] - w[k]) * sinv[n + k];
    hl[n + k] = (w[k] - lo[n + k]) * sinv[n + k];
  }
  // LP rows: torque rows J^T (sw U_a) / sigma_t, box rows U_a.
  for (int k = 0; k < m; ++k)
    for (int i = 0; i < n; ++i) JTs[k * n + i] = JT[i * m + k] * (sw[k] * sinv[i]);
  for (int a = 0; a < d; ++a) {
    const double* ua = U.data() + (a * m);
    double* ba = B.data() + (a * p);
    std::fill(ba, ba + n, 0.0);
    for (int k = 0; k < m; ++k) {
      const double uk = ua[k];
      const double* jk = JTs.data() + (k * n);
      for (int i = 0; i < n; ++i) ba[i] += uk * jk[i];
    }
    std::copy(ua, ua + m, ba + n);
  }
  std::fill(rnorm.begin(), rnorm.end(), 1.0);
  for (int a = 0; a < d; ++a) {
    const double* ba = B.data() + (a * p);
    for (int i = 0; i < p; ++i) rnorm[i] += ba[i] * ba[i];
  }
  for (int i = 0; i < p; ++i) {
    rnorm[i] = std::sqrt(rnorm[i]);
    rinv[i] = 1.0 / rnorm[i];
  }
}

// Row j of a_j x <= b_j, scaled to unit norm (the simplex works on unit rows, so that a row
// normalized by a tiny half-width, a zero-width limit, weighs like any other): j < p the
// upper row i = j, (B_i, 1) / |(B_i, 1)|; p <= j < 2p the lower row i = j - p,
// (-B_i, 1) / |.|; j = 2p the cap, (0, 1); j >= nc the artificial row z_{j - nc} = 0.
void Workspace::ConstraintRow(int j, double* out) const {
  if (j >= nc) {
    std::fill(out, out + nv, 0.0);
    out[j - nc] = 1.0;
    return;
  }
  if (j == 2 * p) {
    std::fill(out, out + d, 0.0);
    out[d] = 1.0;
    return;
  }
  const int i = j < p ? j : j - p;
  const double f = j < p ? rinv[i] : -rinv[i];
  for (int a = 0; a < d; ++a) out[a] = f * B[a * p + i];
  out[d] = rinv[i];
}

// The norm of row j before its scaling (1 for the cap and the artificial rows).
double Workspace::RowNorm(int j) const {
  if (j >= 2 * p) return 1.0;
  return rnorm[j < p ? j : j - p];
}

// The right-hand side of the unscaled row j (the normalized slack at z = 0).
double Workspace::Rhs(int j) const {
  if (j >= nc) return 0.0;
  if (j == 2 * p) return 1.0;
  return j < p ? hu[j] : hl[j - p];
}

// bz = B z, and the smallest normalized slack min(1, hu - B z, hl + B z) at z.
double Workspace::MinSlack(const double* z) {
  std::fill(bz.begin(), bz.end(), 0.0);
  for (int a = 0; a < d; ++a) {
    const double za = z[a];
    const double* ba = B.data() + (a * p);
    for (int i = 0; i < p; ++i) bz[i] += ba[i] * za;
  }
  double s = 1.0;
  for (int i = 0; i < p; ++i) s = std::min(s, std::min(hu[i] - bz[i], hl[i] + bz[i]));
  return s;
}

double Workspace::SlackMargin() { return MinSlack(x.data()); }

// Binv = inverse of the basis rows' matrix, by Gauss-Jordan elimination with partial
// pivoting; then x = Binv b (the vertex, recomputed from its rows). False if singular.
bool Workspace::Refactor() {
  for (int r = 0; r < nv; ++r) ConstraintRow(basis[r], A.data() + (r * nv));
  std::fill(Binv.begin(), Binv.end(), 0.0);
  for (int r = 0; r < nv; ++r) Binv[r * nv + r] = 1.0;
  // Solve A X = I: X = A^{-1}.
  for (int c = 0; c < nv; ++c) {
    int piv = c;
    for (int r = c + 1; r < nv; ++r)
      if (std::fabs(A[r * nv + c]) > std::fabs(A[piv * nv + c])) piv = r;
    if (!(std::fabs(A[piv * nv + c]) > kPivotTol)) return false;
    if (piv != c) {
      std::swap_ranges(A.data() + (piv * nv), A.data() + (piv * nv) + nv, A.data() + (c * nv));
      std::swap_ranges(Binv.data() + (piv * nv), Binv.data() + (piv * nv) + nv, Binv.data() + (c * nv));
    }
    const double inv = 1.0 / A[c * nv + c];
    for (int t = 0; t < nv; ++t) { A[c * nv + t] *= inv; Binv[c * nv + t] *= inv; }
    for (int r = 0; r < nv; ++r) {
      if (r == c) continue;
      const double f = A[r * nv + c];
      if (f == 0.0) continue;
      for (int t = 0; t < nv; ++t) { A[r * nv + t] -= f * A[c * nv + t]; Binv[r * nv + t] -= f * Binv[c * nv + t]; }
    }
  }
  for (int r = 0; r < nv; ++r) {
    double acc = 0.0;
    for (int c = 0; c < nv; ++c) acc += Binv[r * nv + c] * Rhs(basis[c]) / RowNorm(basis[c]);
    x[r] = acc;
  }
  return true;
}

// The starting vertex: z = 0, s at the tightest right-hand side; the basis is that row and
// the d artificial rows z_a = 0.
void Workspace::Start() {
  std::fill(x.begin(), x.end(), 0.0);
  std::fill(in_basis.begin(), in_basis.end(), 0);
  int j0 = 0;
  double s0 = Rhs(0);
  for (int j = 1; j < nc; ++j)
    if (Rhs(j) < s0) { s0 = Rhs(j); j0 = j; }
  x[d] = s0;
  for (int j = 0; j < nc; ++j) slack[j] = (Rhs(j) - s0) / RowNorm(j);
  slack[j0] = 0.0;
  for (int a = 0; a < d; ++a) basis[a] = nc + a;
  basis[d] = j0;
  in_basis[j0] = 1;
  ConstraintRow(j0, row.data());   // (b', c): the inverse is [[I, 0], [-b' / c, 1 / c]]
  std::fill(Binv.begin(), Binv.end(), 0.0);
  for (int a = 0; a < d; ++a) {
    Binv[a * nv + a] = 1.0;
    Binv[d * nv + a] = -row[a] / row[d];
  }
  Binv[d * nv + d] = 1.0 / row[d];
}

// The first real row outside the basis to block a move along `dir` (rates in `rate`, only
// rows tightening faster than `rtol`): the smallest slack / rate, ties to the smallest index;
// compared by cross-multiplication (rates are positive), so no division per row. -1: none.
int Workspace::RatioTest(double rtol) const {
  int e = -1;
  double num = 1.0, den = 0.0;  // the best ratio so far, num / den (+inf at first)
  for (int j = 0; j < nc; ++j) {
    const double r = rate[j];
    if (in_basis[j] || !(r > rtol)) continue;
    const double s = std::max(slack[j], 0.0);
    if (s * den < num * r) { num = s; den = r; e = j; }
  }
  return e;
}

// slack_j = b_j - a_j . x for every real row (zero for the rows of the basis).
void Workspace::RecomputeSlacks() {
  for (int j = 0; j < nc; ++j) {
    ConstraintRow(j, row.data());
    slack[j] = in_basis[j] ? 0.0 : Rhs(j) / RowNorm(j) - Dot(row.data(), x.data(), nv);
  }
}

// Leaves x at the last vertex (feasible), `basis`/Binv at its basis, and sets `status`
// (kConverged where every multiplier Binv[d][i] of a real basis row is >= -kLamTol).
void Workspace::Simplex(const LpConfig& cfg, bool restart) {
  int artificial = d;
  int degenerate_run = 0;
  bool bland = false;
  status = kMaxIterations;
  const double* lam = Binv.data() + (static_cast<size_t>(d) * nv);  // multipliers: c^T Binv, c = e_s
  if (restart) {
    steps = 0;
    Start();
  } else {  // go on from the current basis, its slacks recomputed from x
    artificial = 0;
    for (int i = 0; i < nv; ++i) artificial += basis[i] >= nc;
    RecomputeSlacks();
    bland = true;
  }
  for (; steps < cfg.max_steps;) {
    // The row to leave and the direction: for an artificial row either way along its column
    // of Binv, uphill; for a real row with a negative multiplier, off it (-Binv[:, q]).
    int q = -1;
    double sigma_dir = -1.0;
    if (artificial > 0) {
      double best = -1.0;
      for (int i = 0; i < nv; ++i)
        if (basis[i] >= nc && std::fabs(lam[i]) > best) { best = std::fabs(lam[i]); q = i; }
      sigma_dir = lam[q] >= 0 ? 1.0 : -1.0;
    } else {
      double worst = -kLamTol;
      for (int i = 0; i < nv; ++i) {
        if (!std::isfinite(lam[i])) { status = kNumericalError; return; }
        const double li = lam[i];
        if (bland) {
          if (li < -kLamTol && (q < 0 || basis[i] < basis[q])) q = i;
        } else if (li < worst) {
          worst = li;
          q = i;
        }
      }
      if (q < 0) { status = kConverged; return; }
    }
    ++steps;
    for (int r = 0; r < nv; ++r) dir[r] = sigma_dir * Binv[r * nv + q];
    const double dnorm = std::sqrt(Dot(dir.data(), dir.data(), nv));
    // Rates a_j . dir of every real row (the upper and lower rows share B_i . dir_z).
    double* bd = bz.data();
    std::fill(bd, bd + p, 0.0);
    for (int a = 0; a < d; ++a) {
      const double da = dir[a];
      const double* ba = B.data() + (a * p);
      for (int i = 0; i < p; ++i) bd[i] += ba[i] * da;
    }
    const double ds = dir[d];
    for (int i = 0; i < p; ++i) {
      rate[i] = (bd[i] + ds) * rinv[i];
      rate[p + i] = (ds - bd[i]) * rinv[i];
    }
    rate[2 * p] = ds;
    // Ratio test: the first row to block (ties: the smallest index).
    const double rtol = kRateTol * dnorm;
    int e = RatioTest(rtol);
    if (e < 0 && artificial > 0 && basis[q] >= nc) {
      // an artificial row with a zero multiplier may leave the other way
      for (int j = 0; j < nc; ++j) rate[j] = -rate[j];
      for (int r = 0; r < nv; ++r) dir[r] = -dir[r];
      e = RatioTest(rtol);
    }
    const double te = e < 0 ? 0.0 : std::max(slack[e], 0.0) / rate[e];
    if (e < 0 || !std::isfinite(te)) { status = kNumericalError; return; }
    for (int r = 0; r < nv; ++r) x[r] += te * dir[r];
    for (int j = 0; j < nc; ++j) slack[j] -= te * rate[j];
    slack[e] = 0.0;
    // Pivot: row q of the basis matrix becomes a_e (Sherman-Morrison on Binv).
    ConstraintRow(e, row.data());
    std::fill(u.begin(), u.end(), 0.0);
    for (int r = 0; r < nv; ++r) {
      const double ar = row[r];
      const double* br = Binv.data() + (r * nv);
      for (int c = 0; c < nv; ++c) u[c] += ar * br[c];
    }
    const double pivot = u[q];  // a_e . Binv[:, q]
    if (!(std::fabs(pivot) > kPivotTol)) { status = kNumericalError; return; }
    u[q] -= 1.0;
    const double inv = 1.0 / pivot;
    for (int r = 0; r < nv; ++r) {
      double* br = Binv.data() + (r * nv);
      const double f = br[q] * inv;
      for (int c = 0; c < nv; ++c) br[c] -= f * u[c];
    }
    if (basis[q] >= nc) --artificial; else in_basis[basis[q]] = 0;
    basis[q] = e;
    in_basis[e] = 1;
    degenerate_run = te <= kStepTol ? degenerate_run + 1 : 0;
    if (degenerate_run > 2 * nv) bland = true;
    if (steps % 64 == 0) {  // bound the drift of the updated inverse
      if (!Refactor()) { status = kNumericalError; return; }
      RecomputeSlacks();
    }
  }
}

void Workspace::Answers(bool have_multipliers) {
  const double* sw = sigma.data() + n;
  std::fill(pu.begin(), pu.end(), 0.0);
  std::fill(pl.begin(), pl.end(), 0.0);
  if (have_multipliers) {
    const double* lam = Binv.data() + (static_cast<size_t>(d) * nv);
    for (int i = 0; i < nv; ++i) {
      const int j = basis[i];
      const double l = std::max(lam[i], 0.0) / RowNorm(j);  // of the unscaled row
      if (j < p) pu[j] = l; else if (j < 2 * p) pl[j - p] = l;
    }
  }
  // w = sw * (up + U z), torques = J^T w + tau_offset.
  std::copy(up.begin(), up.end(), w.begin());
  for (int a = 0; a < d; ++a) {
    const double xa = x[a];
    const double* ua = U.data() + (a * m);
    for (int k = 0; k < m; ++k) w[k] += ua[k] * xa;
  }
  for (int k = 0; k < m; ++k) w[k] *= sw[k];
  for (int i = 0; i < n; ++i) torques[i] = Dot(JT.data() + (i * m), w.data(), m) + toff[i];
  BalanceMultipliers();
}

// The balance multipliers y from pu, pl (stationarity in w).
void Workspace::BalanceMultipliers() {
  const double* sw = sigma.data() + n;
  // Balance multipliers from stationarity in w: G^T y = -gw, with gw the derivative of
  // sum pu (hi - v) / sigma + pl (v - lo) / sigma. Through the normalized balance
  // G^T = sw^-1 G_n^T rs and G_n^T = Q1 R: R (rs y) = -Q1^T (sw gw).
  double* g = bz.data();  // (m <= p)
  for (int k = 0; k < m; ++k) g[k] = (pl[n + k] - pu[n + k]) / sigma[n + k];
  for (int i = 0; i < n; ++i) {
    const double ci = (pl[i] - pu[i]) / sigma[i];
    if (ci == 0.0) continue;
    const double* jr = JT.data() + (i * m);
    for (int k = 0; k < m; ++k) g[k] += jr[k] * ci;
  }
  for (int k = 0; k < m; ++k) g[k] *= sw[k];
  double qtg[6];
  for (int j = 0; j < 6; ++j) qtg[j] = Dot(Q1.data() + (j * m), g, m);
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
bool Workspace::Certified(const LpConfig& cfg) {
  const double* lam = Binv.data() + (static_cast<size_t>(d) * nv);
  const double s = SlackMargin();
  std::fill(dir.begin(), dir.end(), 0.0);
  dir[d] = 1.0;
  double bound = 0.0;
  for (int i = 0; i < nv; ++i) {
    if (lam[i] < -kLamTol) return false;
    const double l = std::max(lam[i], 0.0);
    ConstraintRow(basis[i], row.data());
    for (int t = 0; t < nv; ++t) dir[t] -= l * row[t];
    bound += l * Rhs(basis[i]) / RowNorm(basis[i]);
  }
  double zb = 0.0;
  for (int k = 0; k < m; ++k) zb = std::max(zb, std::max(hu[n + k], hl[n + k]) - s);
  zb *= std::sqrt(static_cast<double>(m));
  const double rz = d ? std::sqrt(Dot(dir.data(), dir.data(), d)) : 0.0;
  bound += rz * zb + std::fabs(dir[d]) * std::max(1.0, std::fabs(s));
  return std::isfinite(bound) && bound - s <= 10.0 * cfg.tol * (1.0 + std::fabs(s));
}

void Workspace::Solve(const LpConfig& cfg) {
  CheckInput();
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
  Setup(cfg);
  if (inconsistent) {
    std::fill(x.begin(), x.end(), 0.0);
    Answers(false);
    std::fill(y.begin(), y.end(), 0.0);
    margin = -std::numeric_limits<double>::infinity();
    status = kInfeasible;
    return;
  }
  Simplex(cfg);
  if (status == kConverged && !Certified(cfg)) {
    // The updated inverse drifted: recompute it (and the vertex) and go on from there.
    status = Refactor() ? kMaxIterations : kNumericalError;
    if (status == kMaxIterations) Simplex(cfg, /*restart=*/false);
    if (status == kConverged && !Certified(cfg)) status = kMaxIterations;
  }
  bool finite = true;
  for (double v : x) finite &= std::isfinite(v);
  if (!finite) {  // fall back to the starting point z = 0, which is feasible
    std::fill(x.begin(), x.end(), 0.0);
    status = kNumericalError;
  }
  margin = SlackMargin();
  const bool solved = status == kConverged;
  Answers(solved);
  if (rank_deficient) status = kRankDeficient;
}

// The soft minimum f(z) = gmin - T log sum_j exp(-(g_j - gmin) / T) of the normalized slacks
// g (upper, lower rows and the cap 1) at z; its weights e_j / sum into wu, wl.
double Workspace::SoftMin(const double* z, double temperature, double* wu_out, double* wl_out) {
  const double gmin = MinSlack(z);   // (leaves B z in bz)
  double sum = std::exp(-(1.0 - gmin) / temperature);
  for (int i = 0; i < p; ++i) {
    wu_out[i] = std::exp(-(hu[i] - bz[i] - gmin) / temperature);
    wl_out[i] = std::exp(-(hl[i] + bz[i] - gmin) / temperature);
    sum += wu_out[i] + wl_out[i];
  }
  const double inv = 1.0 / sum;
  for (int i = 0; i < p; ++i) { wu_out[i] *= inv; wl_out[i] *= inv; }
  return gmin - temperature * std::log(sum);
}

void Workspace::Smooth(const LpConfig& cfg, double temperature, int64_t newton_iterations) {
  if (status == kInvalidInput || status == kInfeasible) return;
  const int32_t lp_status = status;
  const double T = temperature;
  double* z = x.data();  // the LP's solution (or its last feasible point)
  double f = SoftMin(z, T, wu.data(), wl.data());
  double lm = 1e-6;
  for (int64_t it = 0; it < newton_iterations && d > 0; ++it) {
    // gradient: sum (pl - pu) B_i; Hessian of -f: (sum (pu + pl) B_i B_i^T - g g^T) / T
    for (int a = 0; a < d; ++a) {
      const double* ba = B.data() + (a * p);
      double acc = 0.0;
      for (int i = 0; i < p; ++i) acc += (wl[i] - wu[i]) * ba[i];
      g[a] = acc;
    }
    double diag_max = 0.0;
    for (int a = 0; a < d; ++a) {
      const double* ba = B.data() + (a * p);
      for (int b = a; b < d; ++b) {
        const double* bb = B.data() + (b * p);
        double acc = 0.0;
        for (int i = 0; i < p; ++i) acc += (wu[i] + wl[i]) * ba[i] * bb[i];
        H[a * d + b] = H[b * d + a] = (acc - g[a] * g[b]) / T;
      }
      diag_max = std::max(diag_max, H[a * d + a]);
    }
    const double floor = 1e-12 * diag_max + 1e3 * std::numeric_limits<double>::min();
    for (int a = 0; a < d; ++a) H[a * d + a] += lm * diag_max + floor;
    // Cholesky in place (lower), pivots floored, then H dz = g into zt.
    for (int a = 0; a < d; ++a) {
      for (int b = 0; b <= a; ++b) {
        double acc = H[a * d + b];
        for (int k = 0; k < b; ++k) acc -= H[a * d + k] * H[b * d + k];
        if (a == b) H[a * d + a] = std::sqrt(std::max(acc, floor));
        else H[a * d + b] = acc / H[b * d + b];
      }
    }
    for (int a = 0; a < d; ++a) {
      double acc = g[a];
      for (int k = 0; k < a; ++k) acc -= H[a * d + k] * zt[k];
      zt[a] = acc / H[a * d + a];
    }
    for (int a = d - 1; a >= 0; --a) {
      double acc = zt[a];
      for (int k = a + 1; k < d; ++k) acc -= H[k * d + a] * zt[k];
      zt[a] = acc / H[a * d + a];
    }
    double decrement = 0.0;
    for (int a = 0; a < d; ++a) decrement += g[a] * zt[a];
    // backtracking: the best of four step lengths that improves f
    double fbest = f;
    bool improved = false;
    for (double alpha : {1.0, 0.5, 0.25, 0.125}) {
      for (int a = 0; a < d; ++a) zbest[a] = z[a] + alpha * zt[a];
      const double ft = SoftMin(zbest.data(), T, wub.data(), wlb.data());
      if (std::isfinite(ft) && ft > fbest) {
        fbest = ft;
        improved = true;
        std::copy(zbest.begin(), zbest.end(), row.begin());  // keep the step (nv > d)
        std::swap(wub, wu);
        std::swap(wlb, wl);
      }
    }
    if (improved) {
      std::copy(row.begin(), row.begin() + d, z);
      f = fbest;
    }
    lm = improved ? std::max(lm * 0.25, 1e-12) : lm * 16.0;
    if (decrement <= cfg.tol * (1.0 + std::fabs(f)) || lm > 1e8) break;
  }
  if (d == 0) f = SoftMin(z, T, wu.data(), wl.data());
  margin = f;
  std::copy(wu.begin(), wu.end(), pu.begin());
  std::copy(wl.begin(), wl.end(), pl.begin());
  Answers(false);            // w, torques of the maximizer (multipliers kept: pu, pl above)
  std::copy(wu.begin(), wu.end(), pu.begin());
  std::copy(wl.begin(), wl.end(), pl.begin());
  BalanceMultipliers();
  status = lp_status == kRankDeficient ? kRankDeficient : kConverged;
}

}  // namespace jaxstab
