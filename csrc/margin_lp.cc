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
  for (double x : v)
    if (!std::isfinite(x)) return false;
  return true;
}

// Tolerances of the active-set method, for rows of order one (the normalized LP's).
constexpr double kDirTol = 1e-11;    // |projected objective| below this: no ascent direction
constexpr double kRateTol = 1e-11;   // a row blocks only if it tightens faster than this
constexpr double kLamTol = 1e-11;    // a multiplier below -kLamTol is negative
constexpr double kStepTol = 1e-14;   // a step shorter than this is degenerate

}  // namespace

Workspace::Workspace(int m_, int n_)
    : m(m_), n(n_), p(n_ + m_), d(m_ - 6), nv(m_ - 6 + 1), nc(2 * (n_ + m_) + 1),
      G(6 * m_), JT(static_cast<size_t>(n_) * m_), lo(n_ + m_), hi(n_ + m_), wext(6), toff(n_),
      sigma(n_ + m_), rs(6), cols(6 * m_), hv(6 * m_), hscale(6), R(36), en(6),
      U(static_cast<size_t>(m_ - 6) * m_), Q1(6 * m_), up(m_),
      B(static_cast<size_t>(m_ - 6) * (n_ + m_)), hu(n_ + m_), hl(n_ + m_), rnorm(n_ + m_),
      x(m_ - 5), slack(2 * (n_ + m_) + 1), rate(2 * (n_ + m_) + 1), work(m_ - 5),
      in_work(2 * (n_ + m_) + 1), Qw(static_cast<size_t>(m_ - 5) * (m_ - 5)),
      Rw(static_cast<size_t>(m_ - 5) * (m_ - 5)), lam(m_ - 5), row(m_ - 5), dir(m_ - 5), w(m_),
      torques(n_), pu(n_ + m_), pl(n_ + m_), y(6) {}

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
  }
  const double* sw = sigma.data() + n;
  // Balance rows in u units (w = sw * u), each scaled to unit norm.
  for (int j = 0; j < 6; ++j) {
    double nrm = 0.0;
    for (int k = 0; k < m; ++k) {
      const double g = G[j * m + k] * sw[k];
      cols[j * m + k] = g;
      nrm += g * g;
    }
    nrm = std::sqrt(nrm);
    rs[j] = nrm > tiny ? nrm : 1.0;
    for (int k = 0; k < m; ++k) cols[j * m + k] /= rs[j];
    en[j] = wext[j] / rs[j];
  }
  // G_n, kept for the consistency check (cols is overwritten by the QR).
  std::vector<double>& gn = Q1;  // borrowed: Q1 is filled after the check
  std::copy(cols.begin(), cols.end(), gn.begin());
  // Householder QR of G_n^T (m x 6), column by column.
  double rdiag_max = 0.0;
  double rdiag[6];
  for (int j = 0; j < 6; ++j) {
    double* v = &hv[j * m];
    const double* c = &cols[j * m];
    double alpha = 0.0;
    for (int k = 0; k < m; ++k) {
      v[k] = k >= j ? c[k] : 0.0;
      alpha += v[k] * v[k];
    }
    alpha = std::sqrt(alpha);
    const double sign = v[j] >= 0 ? 1.0 : -1.0;
    v[j] += sign * alpha;
    const double vn2 = Dot(v, v, m);
    hscale[j] = vn2 > tiny ? 2.0 / vn2 : 0.0;
    R[j * 6 + j] = -sign * alpha;
    for (int k = j + 1; k < 6; ++k) {
      double* ck = &cols[k * m];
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
  for (int j = 0; j < 6; ++j)
    if (rdiag[j] <= rank_tol) rank_deficient = true;
  // Q x = H_0 ... H_5 x.
  auto q_times = [&](double* vec) {
    for (int i = 5; i >= 0; --i) {
      const double* v = &hv[i * m];
      const double f = hscale[i] * Dot(v, vec, m);
      for (int t = 0; t < m; ++t) vec[t] -= f * v[t];
    }
  };
  // Particular solution: R^T coef = -en (tiny pivots give zero), up = Q [coef; 0].
  double coef[6];
  for (int j = 0; j < 6; ++j) {
    double acc = -en[j];
    for (int i = 0; i < j; ++i) acc -= R[i * 6 + j] * coef[i];
    const double piv = R[j * 6 + j];
    coef[j] = std::fabs(piv) > rank_tol ? acc / piv : 0.0;
  }
  std::fill(up.begin(), up.end(), 0.0);
  for (int j = 0; j < 6; ++j) up[j] = coef[j];
  q_times(up.data());
  // Consistency of the normalized balance.
  double res2 = 0.0, en2 = 0.0;
  for (int j = 0; j < 6; ++j) {
    const double r = en[j] + Dot(&gn[j * m], up.data(), m);
    res2 += r * r;
    en2 += en[j] * en[j];
  }
  const double escale = std::sqrt(en2) + std::sqrt(Dot(up.data(), up.data(), m));
  inconsistent = std::sqrt(res2) > 1e3 * eps * (escale + tiny);
  // Q1 (for the balance multipliers) and the null-space basis U.
  for (int c = 0; c < m; ++c) {
    double* out = c < 6 ? &Q1[c * m] : &U[(c - 6) * m];
    std::fill(out, out + m, 0.0);
    out[c] = 1.0;
    q_times(out);
  }
  // LP rows: torque rows J^T (sw U_a) / sigma_t, box rows U_a; right-hand sides.
  for (int k = 0; k < m; ++k) w[k] = sw[k] * up[k];  // w_p
  for (int i = 0; i < n; ++i) {
    const double* jrow = &JT[i * m];
    const double t0 = Dot(jrow, w.data(), m) + toff[i];
    hu[i] = (hi[i] - t0) / sigma[i];
    hl[i] = (t0 - lo[i]) / sigma[i];
  }
  for (int k = 0; k < m; ++k) {
    hu[n + k] = (hi[n + k] - w[k]) / sigma[n + k];
    hl[n + k] = (w[k] - lo[n + k]) / sigma[n + k];
  }
  for (int a = 0; a < d; ++a) {
    const double* ua = &U[a * m];
    double* ba = &B[a * p];
    for (int i = 0; i < n; ++i) {
      const double* jrow = &JT[i * m];
      double acc = 0.0;
      for (int k = 0; k < m; ++k) acc += jrow[k] * sw[k] * ua[k];
      ba[i] = acc / sigma[i];
    }
    for (int k = 0; k < m; ++k) ba[n + k] = ua[k];
  }
  for (int i = 0; i < p; ++i) {
    double acc = 1.0;
    for (int a = 0; a < d; ++a) acc += B[a * p + i] * B[a * p + i];
    rnorm[i] = std::sqrt(acc);
  }
}

// Constraint j of a_j x <= b_j: j < p the upper row i = j, (B_i, 1); p <= j < 2p the lower
// row i = j - p, (-B_i, 1); j = 2p the cap, (0, 1).
void Workspace::ConstraintRow(int j, double* out) const {
  if (j == 2 * p) {
    std::fill(out, out + d, 0.0);
  } else {
    const int i = j < p ? j : j - p;
    const double sgn = j < p ? 1.0 : -1.0;
    for (int a = 0; a < d; ++a) out[a] = sgn * B[a * p + i];
  }
  out[d] = 1.0;
}

double Workspace::Rhs(int j) const {
  if (j == 2 * p) return 1.0;
  return j < p ? hu[j] : hl[j - p];
}

// Appends constraint j's row to the orthonormal basis of the working rows (classical
// Gram-Schmidt, twice); false if the row is (numerically) in their span.
bool Workspace::AddToBasis(int j) {
  const int k = nw;
  double* q = &Qw[static_cast<size_t>(k) * nv];
  ConstraintRow(j, q);
  const double norm0 = std::sqrt(Dot(q, q, nv));
  for (int i = 0; i <= k; ++i) Rw[i * nv + k] = 0.0;
  for (int pass = 0; pass < 2; ++pass) {
    for (int i = 0; i < k; ++i) {
      const double* qi = &Qw[static_cast<size_t>(i) * nv];
      const double h = Dot(qi, q, nv);
      for (int t = 0; t < nv; ++t) q[t] -= h * qi[t];
      Rw[i * nv + k] += h;
    }
  }
  const double nrm = std::sqrt(Dot(q, q, nv));
  if (!(nrm > 1e-12 * norm0)) return false;
  for (int t = 0; t < nv; ++t) q[t] /= nrm;
  Rw[k * nv + k] = nrm;
  work[k] = j;
  in_work[j] = 1;
  nw = k + 1;
  return true;
}

// Recomputes the basis of the working rows from scratch (after a row left the set).
void Workspace::RebuildBasis() {
  // work[0:nw] holds the survivors in order; AddToBasis(work[i]) writes slot nw <= i.
  const int count = nw;
  for (int i = 0; i < count; ++i) in_work[work[i]] = 0;
  nw = 0;
  for (int i = 0; i < count; ++i) AddToBasis(work[i]);
}

// Multipliers of the working set from c = A_W^T lam with c = e_s: R_w lam = Q_w^T c.
void Workspace::SolveMultipliers() {
  for (int i = nw - 1; i >= 0; --i) {
    double acc = Qw[static_cast<size_t>(i) * nv + d];
    for (int k = i + 1; k < nw; ++k) acc -= Rw[i * nv + k] * lam[k];
    lam[i] = acc / Rw[i * nv + i];
  }
}

double Workspace::SlackMargin() const {
  double s = 1.0;
  for (int i = 0; i < p; ++i) {
    double bz = 0.0;
    for (int a = 0; a < d; ++a) bz += B[a * p + i] * x[a];
    s = std::min(s, std::min(hu[i] - bz, hl[i] + bz));
  }
  return s;
}

// Returns through `status`/`steps`; leaves x at the last (feasible) point and lam/work at the
// last working set. Sets `status` to kConverged only where every multiplier is >= -kLamTol.
void Workspace::ActiveSet(const LpConfig& cfg) {
  std::fill(x.begin(), x.end(), 0.0);
  std::fill(in_work.begin(), in_work.end(), 0);
  nw = 0;
  // Start: z = 0, s at the tightest right-hand side (that row enters the working set).
  int j0 = 0;
  double s0 = Rhs(0);
  for (int j = 1; j < nc; ++j)
    if (Rhs(j) < s0) { s0 = Rhs(j); j0 = j; }
  x[d] = s0;
  for (int j = 0; j < nc; ++j) slack[j] = Rhs(j) - s0;
  slack[j0] = 0.0;
  AddToBasis(j0);
  int degenerate_run = 0;
  bool bland = false;
  status = kMaxIterations;
  for (steps = 0; steps < cfg.max_steps;) {
    ++steps;
    // Ascent direction: the objective e_s projected onto the null space of the working rows.
    for (int t = 0; t < nv; ++t) dir[t] = t == d ? 1.0 : 0.0;
    for (int i = 0; i < nw; ++i) {
      const double* qi = &Qw[static_cast<size_t>(i) * nv];
      const double h = qi[d];
      for (int t = 0; t < nv; ++t) dir[t] -= h * qi[t];
    }
    const double dn = std::sqrt(Dot(dir.data(), dir.data(), nv));
    if (nw < nv && dn > kDirTol) {
      for (int t = 0; t < nv; ++t) dir[t] /= dn;
      // Rates a_j . dir of every row (the upper and lower rows share B_i . dir_z).
      const double ds = dir[d];
      for (int i = 0; i < p; ++i) rate[i] = 0.0;
      for (int a = 0; a < d; ++a) {
        const double da = dir[a];
        const double* ba = &B[a * p];
        for (int i = 0; i < p; ++i) rate[i] += ba[i] * da;
      }
      for (int i = 0; i < p; ++i) {
        const double bd = rate[i];
        rate[i] = bd + ds;
        rate[p + i] = ds - bd;
      }
      rate[2 * p] = ds;
      // Ratio test: the first row to block (ties: the smallest index).
      int jb = -1;
      double tb = std::numeric_limits<double>::infinity();
      for (int j = 0; j < nc; ++j) {
        if (in_work[j]) continue;
        const double rn = j < 2 * p ? rnorm[j < p ? j : j - p] : 1.0;
        if (!(rate[j] > kRateTol * rn)) continue;
        const double t = std::max(slack[j], 0.0) / rate[j];
        if (t < tb) { tb = t; jb = j; }
      }
      if (jb < 0 || !std::isfinite(tb)) { status = kNumericalError; return; }
      for (int t = 0; t < nv; ++t) x[t] += tb * dir[t];
      for (int j = 0; j < nc; ++j) slack[j] -= tb * rate[j];
      slack[jb] = 0.0;
      if (!AddToBasis(jb)) { status = kNumericalError; return; }
      degenerate_run = tb <= kStepTol ? degenerate_run + 1 : 0;
      if (degenerate_run > 2 * nv) bland = true;
      continue;
    }
    // The objective lies in the span of the working rows: check the multipliers.
    SolveMultipliers();
    int q = -1;
    double worst = -kLamTol;
    for (int i = 0; i < nw; ++i) {
      if (!std::isfinite(lam[i])) { status = kNumericalError; return; }
      if (bland) {
        if (lam[i] < -kLamTol && (q < 0 || work[i] < work[q])) q = i;
      } else if (lam[i] < worst) {
        worst = lam[i];
        q = i;
      }
    }
    if (q < 0) { status = kConverged; return; }
    in_work[work[q]] = 0;
    for (int i = q; i + 1 < nw; ++i) work[i] = work[i + 1];
    --nw;
    RebuildBasis();
  }
}

void Workspace::Answers(const LpConfig& cfg, bool have_multipliers) {
  const double* sw = sigma.data() + n;
  std::fill(pu.begin(), pu.end(), 0.0);
  std::fill(pl.begin(), pl.end(), 0.0);
  if (have_multipliers) {
    for (int i = 0; i < nw; ++i) {
      const int j = work[i];
      const double l = std::max(lam[i], 0.0);
      if (j < p) pu[j] = l; else if (j < 2 * p) pl[j - p] = l;
    }
  }
  // w = sw * (up + U z), torques = J^T w + tau_offset.
  for (int k = 0; k < m; ++k) {
    double u = up[k];
    for (int a = 0; a < d; ++a) u += U[a * m + k] * x[a];
    w[k] = sw[k] * u;
  }
  for (int i = 0; i < n; ++i) torques[i] = Dot(&JT[i * m], w.data(), m) + toff[i];
  // Balance multipliers from stationarity in w: G^T y = -gw, with gw the derivative of
  // sum pu (hi - v) / sigma + pl (v - lo) / sigma. Through the normalized balance
  // G^T = sw^-1 G_n^T rs and G_n^T = Q1 R: R (rs y) = -Q1^T (sw gw).
  double qtg[6] = {0, 0, 0, 0, 0, 0};
  for (int k = 0; k < m; ++k) {
    double g = (pl[n + k] - pu[n + k]) / sigma[n + k];
    for (int i = 0; i < n; ++i) g += JT[i * m + k] * (pl[i] - pu[i]) / sigma[i];
    g *= sw[k];
    for (int j = 0; j < 6; ++j) qtg[j] += Q1[j * m + k] * g;
  }
  for (int j = 5; j >= 0; --j) {
    double acc = -qtg[j];
    for (int i = j + 1; i < 6; ++i) acc -= R[j * 6 + i] * y[i];
    const double piv = R[j * 6 + j];
    y[j] = std::fabs(piv) > rank_tol ? acc / piv : 0.0;
  }
  for (int j = 0; j < 6; ++j) y[j] /= rs[j];
  (void)cfg;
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
    nw = 0;
    Answers(cfg, false);
    std::fill(y.begin(), y.end(), 0.0);
    margin = -std::numeric_limits<double>::infinity();
    status = kInfeasible;
    return;
  }
  ActiveSet(cfg);
  bool finite = true;
  for (double v : x) finite = finite && std::isfinite(v);
  if (!finite) {  // fall back to the starting point, which is feasible
    std::fill(x.begin(), x.end(), 0.0);
    nw = 0;
    status = kNumericalError;
  }
  margin = SlackMargin();
  const bool solved = status == kConverged;
  if (solved) {
    // Certificate (weak duality): with lam >= 0 and residual res = c - A_W^T lam, every
    // feasible point better than ours satisfies s <= lam . b + |res_z| zbound + |res_s| smax.
    std::fill(dir.begin(), dir.end(), 0.0);
    dir[d] = 1.0;
    double bound = 0.0;
    for (int i = 0; i < nw; ++i) {
      const double l = std::max(lam[i], 0.0);
      ConstraintRow(work[i], row.data());
      for (int t = 0; t < nv; ++t) dir[t] -= l * row[t];
      bound += l * Rhs(work[i]);
    }
    double zb = 0.0;
    for (int k = 0; k < m; ++k) zb = std::max(zb, std::max(hu[n + k], hl[n + k]) - margin);
    zb *= std::sqrt(static_cast<double>(m));
    const double rz = d ? std::sqrt(Dot(dir.data(), dir.data(), d)) : 0.0;
    bound += rz * zb + std::fabs(dir[d]) * std::max(1.0, std::fabs(margin));
    const bool certified = std::isfinite(bound) &&
                           bound - margin <= 10.0 * cfg.tol * (1.0 + std::fabs(margin));
    if (!certified) status = kMaxIterations;
  }
  Answers(cfg, solved);
  if (rank_deficient) status = kRankDeficient;
}

}  // namespace jaxstab
