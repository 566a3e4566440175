// The setup of one problem's LP (margin_lp.h, "brought into the same normalized form"):
// the input check (CheckInput), the row scales, the Householder QR of the normalized
// balance and the null-space rows B (SetupShared), and the particular solution and the
// right-hand sides, which depend on the external wrench (SetupRhs). Member templates of
// Workspace on the sizes <M, N> (lp_common.h), instantiated by the files that solve: the
// batch path (margin_lp.cc) and the family path (lp_family.cc). The four-lane setup of a
// block of problems, SetupBlock, is lp_block.h's.

#ifndef JAXSTAB_LP_SETUP_H_
#define JAXSTAB_LP_SETUP_H_

#include "lp_common.h"

namespace jaxstab {
namespace lp {

// X <- H X for the reflector H = I - h v v^T whose first `i` entries are zero, X an m x width
// row-major matrix (only its rows t >= i change; W > 0: width = W at compile time); r: width
// scratch.
template <int W>
inline void ApplyReflector(double* __restrict X, double* __restrict r, const double* __restrict v,
                           double h, int i, int m, int width_) {
  const int width = W > 0 ? W : width_;
  Combine<W>(r, v + i, X + (i * width), m - i, width, width);  // r = v^T X
  for (int t = i; t < m; ++t) {
    const double f = h * v[t];
    double* xt = X + (t * width);
    for (int c = 0; c < width; ++c) xt[c] -= f * r[c];
  }
}

// c = g * s elementwise (k entries); returns c . c.
inline double ScaleInto(double* __restrict c, const double* __restrict g,
                        const double* __restrict s, int k) {
  double acc = 0.0;
  for (int t = 0; t < k; ++t) {
    c[t] = g[t] * s[t];
    acc += c[t] * c[t];
  }
  return acc;
}

// c *= f and a copy of the result into out (k entries).
inline void ScaleCopy(double* __restrict c, double* __restrict out, double f, int k) {
  for (int t = 0; t < k; ++t) {
    c[t] *= f;
    out[t] = c[t];
  }
}

// v = (0, ..., 0, c[j], ..., c[k-1]); returns v . v.
inline double TailInto(double* __restrict v, const double* __restrict c, int j, int k) {
  double acc = 0.0;
  for (int t = 0; t < k; ++t) {
    v[t] = t >= j ? c[t] : 0.0;
    acc += v[t] * v[t];
  }
  return acc;
}

}  // namespace lp

template <int M, int N>
void Workspace::CheckInput() {
  JAXSTAB_SIZES;
  int64_t bad = CountNonFinite(G.data(), 6 * m) + CountNonFinite(JT.data(), n * m) +
                CountNonFinite(lo.data(), p) + CountNonFinite(hi.data(), p) +
                CountNonFinite(wext.data(), 6) + CountNonFinite(toff.data(), n);
  const double* l = lo.data();
  const double* h = hi.data();
  for (int i = 0; i < p; ++i) bad += l[i] > h[i];
  invalid = bad != 0;
}

// Setup = SetupShared (everything that does not depend on the external wrench: the row scales,
// the QR of the balance, the LP rows B) and SetupRhs (what does: the particular solution and
// the right-hand sides). A family of problems that differ only in the external wrench
// (SolveFamily) runs SetupShared once and SetupRhs per wrench; the values are the same.
template <int M, int N>
void Workspace::Setup(const LpConfig& cfg) {
  SetupShared<M, N>(cfg);
  SetupRhs<M, N>(cfg);
}

template <int M, int N>
void Workspace::SetupShared(const LpConfig& cfg) {
  JAXSTAB_SIZES;
  const double eps = cfg.eps_in, tiny = cfg.tiny_in;
  const double* lo_ = lo.data();
  const double* hi_ = hi.data();
  double* sigma_ = sigma.data();
  double* sinv_ = sinv.data();
  // Row scales sigma = max(r, delta), delta = 1e-6 max(|lo|, |hi|, the group's largest r).
  double gmax_t = 0.0, gmax_w = 0.0;
  for (int i = 0; i < n; ++i) gmax_t = std::max(gmax_t, 0.5 * (hi_[i] - lo_[i]));
  for (int i = n; i < p; ++i) gmax_w = std::max(gmax_w, 0.5 * (hi_[i] - lo_[i]));
  for (int i = 0; i < p; ++i) {
    const double r = 0.5 * (hi_[i] - lo_[i]);
    const double mag = std::max(std::fabs(lo_[i]), std::fabs(hi_[i]));
    const double delta = 1e-6 * std::max(mag, i < n ? gmax_t : gmax_w) + 1e3 * tiny;
    sigma_[i] = std::max(r, delta);
    sinv_[i] = 1.0 / sigma_[i];
  }
  const double* sw = sigma_ + n;
  // Balance rows in u units (w = sw * u), each scaled to unit norm: the rows of G_n.
  double* cols_ = cols.data();
  double* Gn_ = Gn.data();
  const double* G_ = G.data();
  for (int j = 0; j < 6; ++j) {
    double* c = cols_ + (j * m);
    const double nrm = std::sqrt(ScaleInto(c, G_ + (j * m), sw, m));
    rs[j] = nrm > tiny ? nrm : 1.0;
    ScaleCopy(c, Gn_ + (j * m), 1.0 / rs[j], m);  // G_n kept for the consistency check
  }
  // Householder QR of G_n^T (m x 6), column by column.
  double* hv_ = hv.data();
  double* R_ = R.data();
  double rdiag[6];
  double rdiag_max = 0.0;
  for (int k = 0; k < 36; ++k) R_[k] = 0.0;
  for (int j = 0; j < 6; ++j) {
    double* v = hv_ + (j * m);
    const double* c = cols_ + (j * m);
    const double alpha = std::sqrt(TailInto(v, c, j, m));
    const double sign = v[j] >= 0 ? 1.0 : -1.0;
    v[j] += sign * alpha;
    const double vn2 = Dot(v, v, m);
    hscale[j] = vn2 > tiny ? 2.0 / vn2 : 0.0;
    R_[j * 6 + j] = -sign * alpha;
    for (int k = j + 1; k < 6; ++k) {
      double* ck = cols_ + (k * m);
      const double f = hscale[j] * Dot(v, ck, m);
      Axpy(ck, v, f, m);
      R_[j * 6 + k] = ck[j];
    }
    rdiag[j] = std::fabs(R_[j * 6 + j]);
    rdiag_max = std::max(rdiag_max, rdiag[j]);
  }
  rank_tol = 64.0 * eps * m * std::max(rdiag_max, tiny);
  rank_deficient = false;
  for (int j = 0; j < 6; ++j) rank_deficient |= rdiag[j] <= rank_tol;
  // Q = H_0 ... H_5 is not formed (the balance multipliers apply the reflectors to a vector
  // instead, BalanceMultipliers): only its last d columns, the null-space basis
  // U = H_0 ... H_5 [0; I_d], into Ut (m x d, row-major), the reflectors applied from the
  // right one (H_5) on. H_i changes rows t >= i only, and only d columns are carried: a
  // quarter of the work of accumulating the m x m Q.
  constexpr int D = M > 0 ? M - 6 : 0;
  double* Ut_ = Ut.data();
  double* scratch = bz.data();  // (d <= p)
  for (int k = 0; k < m * d; ++k) Ut_[k] = 0.0;
  for (int a = 0; a < d; ++a) Ut_[(6 + a) * d + a] = 1.0;
  for (int i = 5; i >= 0; --i) ApplyReflector<D>(Ut_, scratch, hv_ + (i * m), hscale[i], i, m, d);
  const double* JT_ = JT.data();
  // LP rows: box rows U_a (B's rows n .. p - 1 hold U, column a at B[a * p + n]), torque rows
  // J^T (sw U_a) / sigma_t. With W = sw U (m x d, row k at W[k * d], Ut scaled in place), the
  // torque rows are JT_i W / sigma_i, row by row.
  double* B_ = B.data();
  for (int k = 0; k < m; ++k) {
    const double* uk = Ut_ + (k * d);
    for (int a = 0; a < d; ++a) B_[a * p + n + k] = uk[a];
  }
  double* W_ = Ut_;
  for (int k = 0; k < m; ++k) {
    double* wk = W_ + (k * d);
    for (int a = 0; a < d; ++a) wk[a] *= sw[k];
  }
  double* rnorm_ = rnorm.data();
  double* rinv_ = rinv.data();
  double bt[M > 6 ? M - 6 : 1];
  double* bti = M > 0 ? bt : ratio.data();  // (d <= nc) scratch
  for (int i = 0; i < n; ++i) {
    Combine<M - 6>(bti, JT_ + (i * m), W_, m, d, d);
    for (int a = 0; a < d; ++a) B_[a * p + i] = bti[a] * sinv_[i];
  }
  for (int i = 0; i < p; ++i) rnorm_[i] = 1.0;
  for (int a = 0; a < d; ++a) {
    const double* ba = B_ + (a * p);
    for (int i = 0; i < p; ++i) rnorm_[i] += ba[i] * ba[i];
  }
  for (int i = 0; i < p; ++i) {
    rnorm_[i] = std::sqrt(rnorm_[i]);
    rinv_[i] = 1.0 / rnorm_[i];
  }
}

// The part of the setup that depends on the external wrench, after SetupShared: the
// normalized wrench en, the least-norm particular solution up, the consistency of the
// balance, and the right-hand sides hu, hl at z = 0.
template <int M, int N>
void Workspace::SetupRhs(const LpConfig& cfg) {
  JAXSTAB_SIZES;
  const double eps = cfg.eps_in, tiny = cfg.tiny_in;
  const double* lo_ = lo.data();
  const double* hi_ = hi.data();
  const double* sinv_ = sinv.data();
  const double* sw = sigma.data() + n;
  const double* Gn_ = Gn.data();
  const double* hv_ = hv.data();
  const double* R_ = R.data();
  for (int j = 0; j < 6; ++j) en[j] = wext[j] / rs[j];
  // Particular solution: R^T coef = -en (tiny pivots give zero), up = Q [coef; 0].
  double* up_ = up.data();
  for (int k = 0; k < m; ++k) up_[k] = 0.0;
  for (int j = 0; j < 6; ++j) {
    double acc = -en[j];
    for (int i = 0; i < j; ++i) acc -= R_[i * 6 + j] * up_[i];
    const double piv = R_[j * 6 + j];
    up_[j] = std::fabs(piv) > rank_tol ? acc / piv : 0.0;
  }
  for (int i = 5; i >= 0; --i) ReflectVector(up_, hv_ + (i * m), hscale[i], m);
  // Consistency of the normalized balance.
  double res2 = 0.0, en2 = 0.0;
  for (int j = 0; j < 6; ++j) {
    const double r = en[j] + Dot(Gn_ + (j * m), up_, m);
    res2 += r * r;
    en2 += en[j] * en[j];
  }
  const double escale = std::sqrt(en2) + std::sqrt(Dot(up_, up_, m));
  inconsistent = std::sqrt(res2) > 1e3 * eps * (escale + tiny);
  // Right-hand sides at z = 0 (w = w_p = sw up).
  double* w_ = w.data();
  double* hu_ = hu.data();
  double* hl_ = hl.data();
  const double* JT_ = JT.data();
  const double* toff_ = toff.data();
  for (int k = 0; k < m; ++k) w_[k] = sw[k] * up_[k];
  for (int i = 0; i < n; ++i) {
    const double t0 = Dot(JT_ + (i * m), w_, m) + toff_[i];
    hu_[i] = (hi_[i] - t0) * sinv_[i];
    hl_[i] = (t0 - lo_[i]) * sinv_[i];
  }
  for (int k = 0; k < m; ++k) {
    hu_[n + k] = (hi_[n + k] - w_[k]) * sinv_[n + k];
    hl_[n + k] = (w_[k] - lo_[n + k]) * sinv_[n + k];
  }
}

}  // namespace jaxstab

#endif  // JAXSTAB_LP_SETUP_H_
