// The contact-margin interior point of one problem (contact_socp.h explains the method).

#include "contact_socp.h"

#include <algorithm>
#include <cmath>
#include <limits>

namespace jaxstab {
namespace {

// jaxstab.Status codes used here.
constexpr int32_t kStConverged = 0, kStMaxIterations = 1, kStInfeasible = 3,
                  kStInvalidInput = 4, kStNumericalError = 5;

constexpr double kEps = std::numeric_limits<double>::epsilon();
constexpr double kTiny = std::numeric_limits<double>::min() * 1e6;  // guards divisions
constexpr double kFloorRel = 1e-13;  // relative pivot floor of the Cholesky factors
constexpr int kStaleIterations = 5;  // certificate steps in a row without progress -> stop
constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kPi = 3.14159265358979323846;
// Per Lorentz cone and iteration: the NT scaling (a, b1, b2, eta, 1/eta, 1/(1+a)), unused
// slots, and the boost of v = W lam (w0, w1, w2, 1/sqrt(det v)).
constexpr int kNt = 16;
// The relative duality gap below which each Newton solve gets a round of iterative refinement
// (above it the directions are accurate enough without; measured against Clarabel).
constexpr double kRefineGap = 1e-3;

// -- small dense Cholesky (row-major, lower factor), pivots floored at `floor`
void Chol(const double* A, int d, double floor, double* L) {
  for (int j = 0; j < d; ++j) {
    double acc = A[j * d + j];
    for (int k = 0; k < j; ++k) acc -= L[j * d + k] * L[j * d + k];
    const double ljj = std::sqrt(std::max(acc, floor));
    L[j * d + j] = ljj;
    const double inv = 1.0 / ljj;
    for (int i = j + 1; i < d; ++i) {
      double a = A[i * d + j];
      for (int k = 0; k < j; ++k) a -= L[i * d + k] * L[j * d + k];
      L[i * d + j] = a * inv;
    }
    for (int i = 0; i < j; ++i) L[i * d + j] = 0.0;
  }
}

void Fwd(const double* L, int d, double* b) {  // L y = b, in place
  for (int j = 0; j < d; ++j) {
    double acc = b[j];
    for (int k = 0; k < j; ++k) acc -= L[j * d + k] * b[k];
    b[j] = acc / L[j * d + j];
  }
}

void Bwd(const double* L, int d, double* y) {  // L' x = y, in place
  for (int j = d - 1; j >= 0; --j) {
    double acc = y[j];
    for (int k = j + 1; k < d; ++k) acc -= L[k * d + j] * y[k];
    y[j] = acc / L[j * d + j];
  }
}

void CholSolve(const double* L, int d, double* b) {
  Fwd(L, d, b);
  Bwd(L, d, b);
}

double MaxDiag(const double* A, int d) {
  double v = A[0];
  for (int i = 1; i < d; ++i) v = std::max(v, A[i * d + i]);
  return v;
}

// -- the 3-D Lorentz cone {x : x0 >= |(x1, x2)|}
inline double Norm2(double a, double b) {
  const double sq = a * a + b * b;
  return sq > 0 ? std::sqrt(sq) : 0.0;
}

inline double SocDet(const double* x) {
  const double r = Norm2(x[1], x[2]);
  return (x[0] - r) * (x[0] + r);
}

// Nesterov-Todd scaling of the pair (z, l): W = eta [a b'; b I + bb'/(1+a)], W^-1 z = W l;
// sc gets its first 6 entries (the boost of v is filled by VBoost).
void NtScaling(const double* z, const double* l, double* sc);

// out = W x (inverse: W^-1 x); out may alias x.
inline void SocW(const double* sc, const double* x, bool inverse, double* out) {
  const double a = sc[0], b1 = sc[1], b2 = sc[2];
  const double sgn = inverse ? -1.0 : 1.0;
  const double bx = b1 * x[1] + b2 * x[2];
  const double y0 = a * x[0] + sgn * bx;
  const double k = sgn * x[0] + bx * sc[5];
  const double y1 = x[1] + b1 * k, y2 = x[2] + b2 * k;
  const double f = inverse ? sc[4] : sc[3];
  out[0] = f * y0;
  out[1] = f * y1;
  out[2] = f * y2;
}

void NtScaling(const double* z, const double* l, double* sc) {
  const double zn = std::sqrt(std::max(SocDet(z), kTiny));
  const double ln = std::sqrt(std::max(SocDet(l), kTiny));
  const double izn = 1.0 / zn, iln = 1.0 / ln;
  const double zb[3] = {z[0] * izn, z[1] * izn, z[2] * izn};
  const double lb[3] = {l[0] * iln, l[1] * iln, l[2] * iln};
  const double gam =
      std::sqrt(std::max(0.5 * (1.0 + zb[0] * lb[0] + zb[1] * lb[1] + zb[2] * lb[2]), kTiny));
  const double ig = 0.5 / gam;
  sc[0] = std::max((zb[0] + lb[0]) * ig, 1.0);
  sc[1] = (zb[1] - lb[1]) * ig;
  sc[2] = (zb[2] - lb[2]) * ig;
  sc[3] = std::sqrt(zn * iln);
  sc[4] = 1.0 / sc[3];
  sc[5] = 1.0 / (1.0 + sc[0]);
}

// The boost that maps v (interior) to a multiple of e, for SocScaledStep.
inline void VBoost(const double* v, double* sc) {
  const double inv = 1.0 / std::sqrt(std::max(SocDet(v), kTiny));
  sc[12] = std::max(v[0] * inv, 1.0);
  sc[13] = v[1] * inv;
  sc[14] = v[2] * inv;
  sc[15] = inv;
}

inline void Jordan(const double* x, const double* y, double* out) {
  const double o0 = x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
  const double o1 = x[0] * y[1] + y[0] * x[1];
  const double o2 = x[0] * y[2] + y[0] * x[2];
  out[0] = o0;
  out[1] = o1;
  out[2] = o2;
}

// u with v o u = r.
inline void JordanDiv(const double* v, const double* r, double* u) {
  const double det = std::max(SocDet(v), kTiny);
  const double u0 = (v[0] * r[0] - v[1] * r[1] - v[2] * r[2]) / det;
  const double v0 = std::max(v[0], kTiny);
  const double u1 = (r[1] - u0 * v[1]) / v0, u2 = (r[2] - u0 * v[2]) / v0;
  u[0] = u0;
  u[1] = u1;
  u[2] = u2;
}

// Largest alpha with v + alpha d in the cone (v interior; its boost in sc, VBoost): the boost
// mapping v to a multiple of e turns it into e + alpha d~, alpha = 1 / (|d~_1| - d~_0).
inline double SocScaledStep(const double* sc, const double* d) {
  const double w0 = sc[12], w1 = sc[13], w2 = sc[14], inv = sc[15];
  const double wd = w1 * d[1] + w2 * d[2];
  const double t0 = (w0 * d[0] - wd) * inv;
  const double k = (-d[0] + wd / (1.0 + w0)) * inv;
  const double t1 = d[1] * inv + w1 * k, t2 = d[2] * inv + w2 * k;
  const double worst = Norm2(t1, t2) - t0;
  return worst > 0 ? 1.0 / worst : kInf;
}

bool AllFinite(const double* v, size_t k) {
  for (size_t i = 0; i < k; ++i)
    if (!std::isfinite(v[i])) return false;
  return true;
}

bool AllFinite(const std::vector<double>& v) { return AllFinite(v.data(), v.size()); }

}  // namespace

ContactWorkspace::ContactWorkspace(int c_, int m_, int n_, bool fmax_, int sides)
    : c(c_), m(m_), n(n_), p(sides), has_fmax(fmax_) {
  P.assign(3 * c, 0.0);
  N.assign(3 * c, 0.0);
  mu.assign(c, 0.0);
  wext.assign(6, 0.0);
  ref.assign(3, 0.0);
  fmax.assign(c, 0.0);
  Gg.assign(6 * m, 0.0);
  wlo.assign(m, 0.0);
  whi.assign(m, 0.0);
  JT.assign(n * m, 0.0);
  tlo.assign(n, 0.0);
  thi.assign(n, 0.0);
  toff.assign(n, 0.0);
  forces.assign(3 * c, 0.0);
  wrenches.assign(m, 0.0);
  nx_ = 3 * c + m + 1;
  x_out.assign(nx_, 0.0);
  y_out.assign(6, 0.0);
  lam_cone.assign((p > 0 ? p : 3) * c, 0.0);
  lam_rows.assign(c + 1 + 2 * m + 2 * n, 0.0);

  o_f_ = p * c;
  o_cap_ = o_f_ + (has_fmax ? c : 0);
  o_bu_ = o_cap_ + 1;
  o_bl_ = o_bu_ + m;
  o_tu_ = o_bl_ + m;
  o_tl_ = o_tu_ + n;
  nlp_ = o_tl_ + n;
  const int ns = p > 0 ? 0 : 3 * c;
  Nn_.assign(3 * c, 0.0);
  T1_.assign(3 * c, 0.0);
  T2_.assign(3 * c, 0.0);
  Ac_.assign(18 * c, 0.0);
  Aw_.assign(6 * m, 0.0);
  sigw_.assign(m, 1.0);
  K_.assign(n * m, 0.0);
  hlp_.assign(nlp_, 0.0);
  if (p > 0) {
    cp_ = std::cos(kPi / p);
    for (int j = 0; j < p; ++j) {
      const double a = (2 * j + 1) * kPi / p, e = 2 * kPi * j / p;
      cj_.push_back(std::cos(a));
      sj_.push_back(std::sin(a));
      ce_.push_back(std::cos(e));
      se_.push_back(std::sin(e));
    }
  }
  for (auto* v : {&x_, &rx_, &tmpx_, &tmpx2_, &dxa_, &dx_, &rhs_, &r1_, &ddx_, &hx_, &xn_, &xb_,
                  &xc_, &best_x_, &bp_, &bpd_})
    v->assign(nx_, 0.0);
  for (auto* v : {&z_s_, &l_s_, &rz_s_, &tmps_, &tmps2_, &dza_s_, &dla_s_, &dz_s_, &dl_s_,
                  &v_s_, &rc_s_, &q_s_, &gs_, &gs2_, &zn_s_, &ln_s_, &vsq_s_})
    v->assign(ns, 0.0);
  for (auto* v : {&z_l_, &l_l_, &rz_l_, &tmpl_, &tmpl2_, &dza_l_, &dla_l_, &dz_l_, &dl_l_,
                  &v_l_, &d_l_, &w_l_, &rc_l_, &q_l_, &gl_, &gl2_, &zn_l_, &ln_l_, &vsq_l_})
    v->assign(nlp_, 0.0);
  nt_.assign(kNt * c, 0.0);
  blk_.assign(9 * c, 0.0);
  Y_.assign(18 * c, 0.0);
  eh_.assign(3 * c, 0.0);
  Hw_.assign(m * m, 0.0);
  Lw_.assign(m * m, 0.0);
  Yw_.assign(6 * m, 0.0);
  ehw_.assign(m, 0.0);
  sqw_.assign(m, 1.0);
  yc_tmp_.assign(6, 0.0);
  def_.assign(c, 0.0);
  def_ok_.assign(c, 0.0);
}

// -- input checks and normalization (jaxstab.solvers.socp.solve._sanitize, normalize.normalize)

bool ContactWorkspace::Invalid() const {
  for (const auto* v : {&P, &N, &mu, &wext, &ref, &Gg, &wlo, &whi, &JT, &tlo, &thi, &toff})
    if (!AllFinite(*v)) return true;
  if (has_fmax && !AllFinite(fmax)) return true;
  for (int i = 0; i < c; ++i) {
    if (mu[i] < 0) return true;
    if (N[3 * i] * N[3 * i] + N[3 * i + 1] * N[3 * i + 1] + N[3 * i + 2] * N[3 * i + 2] < 1e-12)
      return true;
    if (has_fmax && fmax[i] < 0) return true;
  }
  for (int k = 0; k < m; ++k)
    if (wlo[k] > whi[k]) return true;
  for (int j = 0; j < n; ++j)
    if (tlo[j] > thi[j]) return true;
  return false;
}

namespace {
// sigma = max(r, delta), r = (hi - lo) / 2, delta = 1e-6 of the row's magnitude or of the
// group's largest half-width (normalize._half_width).
void HalfWidth(const std::vector<double>& lo, const std::vector<double>& hi, double tiny_in,
               double* sig) {
  const size_t k = lo.size();
  double gmax = -kInf;
  for (size_t i = 0; i < k; ++i) gmax = std::max(gmax, 0.5 * (hi[i] - lo[i]));
  for (size_t i = 0; i < k; ++i) {
    const double r = 0.5 * (hi[i] - lo[i]);
    const double mag = std::max(std::fabs(lo[i]), std::fabs(hi[i]));
    sig[i] = std::max(r, 1e-6 * std::max(mag, gmax) + 1e3 * tiny_in);
  }
}
}  // namespace

bool ContactWorkspace::Normalize(const ContactConfig& cfg) {
  const double tiny_in = cfg.tiny_in;
  double cen[3] = {0, 0, 0};
  for (int i = 0; i < c; ++i)
    for (int k = 0; k < 3; ++k) cen[k] += P[3 * i + k];
  for (int k = 0; k < 3; ++k) cen[k] /= c;
  double L2 = 0;
  for (int i = 0; i < c; ++i)
    for (int k = 0; k < 3; ++k) L2 += (P[3 * i + k] - cen[k]) * (P[3 * i + k] - cen[k]);
  L2 /= c;
  L_ = L2 > 1e3 * tiny_in ? std::sqrt(L2) : 1.0;
  const double f[3] = {wext[0], wext[1], wext[2]};
  const double arm[3] = {ref[0] - cen[0], ref[1] - cen[1], ref[2] - cen[2]};
  const double tau[3] = {wext[3] + arm[1] * f[2] - arm[2] * f[1],
                         wext[4] + arm[2] * f[0] - arm[0] * f[2],
                         wext[5] + arm[0] * f[1] - arm[1] * f[0]};
  double wsq = 0;
  for (int k = 0; k < 3; ++k) wsq += f[k] * f[k] + (tau[k] / L_) * (tau[k] / L_);
  const double Wv = wsq > 0 ? std::sqrt(wsq) : 0.0;
  W_ = Wv > 1e3 * tiny_in ? Wv : 1.0;
  for (int k = 0; k < 3; ++k) {
    b_[k] = -f[k] / W_;
    b_[3 + k] = -tau[k] / (W_ * L_);
  }
  for (int r = 0; r < 6; ++r) a_s_[r] = 0.0;
  for (int i = 0; i < c; ++i) {
    const double* nr = &N[3 * i];
    const double inv =
        1.0 / std::sqrt(std::max(nr[0] * nr[0] + nr[1] * nr[1] + nr[2] * nr[2], tiny_in));
    double* nn = &Nn_[3 * i];
    for (int k = 0; k < 3; ++k) nn[k] = nr[k] * inv;
    // tangent_basis: t1 = normalize(a x n), a = e_z unless |n_z| > 0.9 (then e_x); t2 = n x t1
    const bool use_x = std::fabs(nn[2]) > 0.9;
    double t1[3] = {use_x ? 0.0 : -nn[1], use_x ? -nn[2] : nn[0], use_x ? nn[1] : 0.0};
    const double ti = 1.0 / std::sqrt(std::max(t1[0] * t1[0] + t1[1] * t1[1] + t1[2] * t1[2], 1e-12));
    for (double& t : t1) t *= ti;
    const double t2[3] = {nn[1] * t1[2] - nn[2] * t1[1], nn[2] * t1[0] - nn[0] * t1[2],
                          nn[0] * t1[1] - nn[1] * t1[0]};
    for (int k = 0; k < 3; ++k) {
      T1_[3 * i + k] = t1[k];
      T2_[3 * i + k] = t2[k];
    }
    const double q[3] = {(P[3 * i] - cen[0]) / L_, (P[3 * i + 1] - cen[1]) / L_,
                         (P[3 * i + 2] - cen[2]) / L_};
    const double cols[3][3] = {{nn[0], nn[1], nn[2]},
                               {mu[i] * t1[0], mu[i] * t1[1], mu[i] * t1[2]},
                               {mu[i] * t2[0], mu[i] * t2[1], mu[i] * t2[2]}};
    double* Ai = &Ac_[18 * i];
    for (int j = 0; j < 3; ++j) {
      const double* v = cols[j];
      const double tq[3] = {q[1] * v[2] - q[2] * v[1], q[2] * v[0] - q[0] * v[2],
                            q[0] * v[1] - q[1] * v[0]};
      for (int r = 0; r < 3; ++r) {
        Ai[r * 3 + j] = v[r];
        Ai[(3 + r) * 3 + j] = tq[r];
      }
    }
    for (int r = 0; r < 6; ++r) a_s_[r] += Ai[r * 3];
    if (has_fmax) hlp_[o_f_ + i] = fmax[i] / W_;
  }
  hlp_[o_cap_] = 1.0;
  if (m > 0) {
    std::vector<double>& sig = sqw_;  // (scratch; Factor() rewrites it)
    HalfWidth(wlo, whi, tiny_in, sig.data());
    for (int k = 0; k < m; ++k) {
      const double gf[3] = {Gg[k], Gg[m + k], Gg[2 * m + k]};
      const double tq[3] = {arm[1] * gf[2] - arm[2] * gf[1], arm[2] * gf[0] - arm[0] * gf[2],
                            arm[0] * gf[1] - arm[1] * gf[0]};
      for (int r = 0; r < 3; ++r) {
        Aw_[r * m + k] = gf[r];
        Aw_[(3 + r) * m + k] = (Gg[(3 + r) * m + k] + tq[r]) / L_;
      }
      sigw_[k] = sig[k] / W_;
      hlp_[o_bu_ + k] = whi[k] / sig[k];
      hlp_[o_bl_ + k] = -wlo[k] / sig[k];
    }
    if (n > 0) {
      std::vector<double> sgt(n);
      HalfWidth(tlo, thi, tiny_in, sgt.data());
      for (int j = 0; j < n; ++j) {
        for (int k = 0; k < m; ++k) K_[j * m + k] = JT[j * m + k] * (W_ / sgt[j]);
        hlp_[o_tu_ + j] = (thi[j] - toff[j]) / sgt[j];
        hlp_[o_tl_ + j] = (toff[j] - tlo[j]) / sgt[j];
      }
    }
  }
  return std::isfinite(W_) && std::isfinite(L_) && AllFinite(Ac_) && AllFinite(Aw_) &&
         AllFinite(K_) && AllFinite(hlp_) && AllFinite(sigw_) && AllFinite(b_, 6);
}

// -- the linear maps (cones.py, _Maps): x = (xi, u1, u2 per contact | w_hat | s)

void ContactWorkspace::A(const double* x, double* out) const {
  const double s = x[nx_ - 1];
  for (int r = 0; r < 6; ++r) out[r] = a_s_[r] * s;
  for (int i = 0; i < c; ++i) {
    const double* Ai = &Ac_[18 * i];
    const double* xi = x + 3 * i;
    for (int r = 0; r < 6; ++r)
      out[r] += Ai[r * 3] * xi[0] + Ai[r * 3 + 1] * xi[1] + Ai[r * 3 + 2] * xi[2];
  }
  const double* w = x + 3 * c;
  for (int r = 0; r < 6; ++r) {
    double acc = 0;
    for (int k = 0; k < m; ++k) acc += Aw_[r * m + k] * w[k];
    out[r] += acc;
  }
}

void ContactWorkspace::AT(const double* y, double* out) const {
  for (int i = 0; i < c; ++i) {
    const double* Ai = &Ac_[18 * i];
    for (int j = 0; j < 3; ++j) {
      double acc = 0;
      for (int r = 0; r < 6; ++r) acc += Ai[r * 3 + j] * y[r];
      out[3 * i + j] = acc;
    }
  }
  for (int k = 0; k < m; ++k) {
    double acc = 0;
    for (int r = 0; r < 6; ++r) acc += Aw_[r * m + k] * y[r];
    out[3 * c + k] = acc;
  }
  double acc = 0;
  for (int r = 0; r < 6; ++r) acc += a_s_[r] * y[r];
  out[nx_ - 1] = acc;
}

// G x, the linear part of the cone rows (z = h - G x): Lorentz rows (-xi, -u1, -u2), pyramid
// faces -cp xi + cj u1 + sj u2, fmax xi + 2 s, cap s, box +-w/sigma + s, torques +-K w + s.
void ContactWorkspace::G(const double* x, double* gs, double* gl) const {
  const double s = x[nx_ - 1];
  if (p == 0) {
    for (int k = 0; k < 3 * c; ++k) gs[k] = -x[k];
  } else {
    for (int i = 0; i < c; ++i)
      for (int j = 0; j < p; ++j)
        gl[i * p + j] = -cp_ * x[3 * i] + cj_[j] * x[3 * i + 1] + sj_[j] * x[3 * i + 2];
  }
  if (has_fmax)
    for (int i = 0; i < c; ++i) gl[o_f_ + i] = x[3 * i] + 2.0 * s;
  gl[o_cap_] = s;
  const double* w = x + 3 * c;
  for (int k = 0; k < m; ++k) {
    const double ws = w[k] / sigw_[k];
    gl[o_bu_ + k] = ws + s;
    gl[o_bl_ + k] = -ws + s;
  }
  for (int j = 0; j < n; ++j) {
    double kw = 0;
    for (int k = 0; k < m; ++k) kw += K_[j * m + k] * w[k];
    gl[o_tu_ + j] = kw + s;
    gl[o_tl_ + j] = -kw + s;
  }
}

void ContactWorkspace::GT(const double* ls, const double* ll, double* out) const {
  if (p == 0) {
    for (int k = 0; k < 3 * c; ++k) out[k] = -ls[k];
  } else {
    for (int i = 0; i < c; ++i) {
      double a0 = 0, a1 = 0, a2 = 0;
      for (int j = 0; j < p; ++j) {
        const double l = ll[i * p + j];
        a0 += l;
        a1 += cj_[j] * l;
        a2 += sj_[j] * l;
      }
      out[3 * i] = -cp_ * a0;
      out[3 * i + 1] = a1;
      out[3 * i + 2] = a2;
    }
  }
  double s = ll[o_cap_];
  if (has_fmax)
    for (int i = 0; i < c; ++i) {
      out[3 * i] += ll[o_f_ + i];
      s += 2.0 * ll[o_f_ + i];
    }
  for (int k = 0; k < m; ++k) {
    const double bu = ll[o_bu_ + k], bl = ll[o_bl_ + k];
    out[3 * c + k] = (bu - bl) / sigw_[k];
    s += bu + bl;
  }
  for (int j = 0; j < n; ++j) {
    const double tu = ll[o_tu_ + j], tl = ll[o_tl_ + j];
    for (int k = 0; k < m; ++k) out[3 * c + k] += K_[j * m + k] * (tu - tl);
    s += tu + tl;
  }
  out[nx_ - 1] = s;
}

// -- the certificate (certificate.py)

// The largest s that fixed forces allow; x holds x_n (not xi) in the contacts' first slots.
double ContactWorkspace::PrimalMargin(const double* x) const {
  double s = 1.0;
  for (int i = 0; i < c; ++i) {
    const double xn = x[3 * i], u1 = x[3 * i + 1], u2 = x[3 * i + 2];
    if (p == 0) {
      s = std::min(s, xn - Norm2(u1, u2));
    } else {
      for (int j = 0; j < p; ++j) s = std::min(s, (cp_ * xn - cj_[j] * u1 - sj_[j] * u2) / cp_);
    }
    if (has_fmax) s = std::min(s, hlp_[o_f_ + i] - xn);
  }
  const double* w = x + 3 * c;
  for (int k = 0; k < m; ++k) {
    const double ws = w[k] / sigw_[k];
    s = std::min(s, std::min(hlp_[o_bu_ + k] - ws, hlp_[o_bl_ + k] + ws));
  }
  for (int j = 0; j < n; ++j) {
    double kw = 0;
    for (int k = 0; k < m; ++k) kw += K_[j * m + k] * w[k];
    s = std::min(s, std::min(hlp_[o_tu_ + j] - kw, hlp_[o_tl_ + j] + kw));
  }
  return s;
}

// The forces of x corrected to balance the load exactly (least-norm correction through
// A_b A_b'), with s the margin they attain; returns that margin (a feasible point's value).
double ContactWorkspace::BalancedPoint(const double* x, double* out) const {
  double r[6];
  A(x, r);
  for (int k = 0; k < 6; ++k) r[k] = b_[k] - r[k];
  CholSolve(L0_, 6, r);
  double* dx = bpd_.data();
  AT(r, dx);
  const double s = x[nx_ - 1];
  for (int i = 0; i < c; ++i) {
    out[3 * i] = x[3 * i] + s + dx[3 * i];
    out[3 * i + 1] = x[3 * i + 1] + dx[3 * i + 1];
    out[3 * i + 2] = x[3 * i + 2] + dx[3 * i + 2];
  }
  for (int k = 0; k < m; ++k) out[3 * c + k] = x[3 * c + k] + dx[3 * c + k];
  const double lo = PrimalMargin(out);
  for (int i = 0; i < c; ++i) out[3 * i] -= lo;
  out[nx_ - 1] = lo;
  return std::isfinite(lo) ? lo : -kInf;
}

// How far each contact's A_i' y lies outside the dual cone (<= 0: inside).
void ContactWorkspace::Deficits(const double* y, double* d) const {
  for (int i = 0; i < c; ++i) {
    const double* Ai = &Ac_[18 * i];
    double a[3];
    for (int j = 0; j < 3; ++j) {
      double acc = 0;
      for (int r = 0; r < 6; ++r) acc += Ai[r * 3 + j] * y[r];
      a[j] = acc;
    }
    double need;
    if (p == 0) {
      need = Norm2(a[1], a[2]);
    } else {  // the largest projection of -(a1, a2) on the pyramid's edges
      need = -kInf;
      for (int k = 0; k < p; ++k) need = std::max(need, -(ce_[k] * a[1] + se_[k] * a[2]));
    }
    d[i] = need - a[0];
  }
}

// Weak duality: the dual point completed from y (contact_socp.h), b'y + h'lam; +inf where no
// completion exists.
double ContactWorkspace::DualBound(const double* y, const double* ll, const double* d) const {
  double num = 0, used = 0;
  for (int r = 0; r < 6; ++r) {
    num += b_[r] * y[r];
    used += a_s_[r] * y[r];
  }
  if (has_fmax) {
    for (int i = 0; i < c; ++i) {
      const double lf = std::max(d[i], std::max(ll[o_f_ + i], 0.0));
      num += hlp_[o_f_ + i] * lf;
      used += 2.0 * lf;
    }
  } else {
    for (int i = 0; i < c; ++i)
      if (!(d[i] <= 0.0)) return kInf;
  }
  for (int k = 0; k < m; ++k) {
    double awy = 0;
    for (int r = 0; r < 6; ++r) awy += Aw_[r * m + k] * y[r];
    for (int j = 0; j < n; ++j)
      awy += K_[j * m + k] * (std::max(ll[o_tu_ + j], 0.0) - std::max(ll[o_tl_ + j], 0.0));
    const double v = -sigw_[k] * awy;
    const double bu = std::max(v, 0.0), bl = std::max(-v, 0.0);
    num += hlp_[o_bu_ + k] * bu + hlp_[o_bl_ + k] * bl;
    used += bu + bl;
  }
  for (int j = 0; j < n; ++j) {
    const double tu = std::max(ll[o_tu_ + j], 0.0), tl = std::max(ll[o_tl_ + j], 0.0);
    num += hlp_[o_tu_ + j] * tu + hlp_[o_tl_ + j] * tl;
    used += tu + tl;
  }
  const double bound = used > 1.0 ? num / used : num + (1.0 - used);
  return std::isfinite(bound) ? bound : kInf;
}

// DualBound at the point nearest y on the segment from y_hi_ (whose deficits are def_ok_) to y
// where every deficit is <= 0; the point goes to yt.
double ContactWorkspace::RepairedDualBound(const double* y, const double* ll, double* yt) {
  Deficits(y, def_.data());
  if (has_fmax) {
    std::copy(y, y + 6, yt);
    return DualBound(y, ll, def_.data());
  }
  double t = 1.0;
  for (int i = 0; i < c; ++i)
    if (def_[i] > 0)
      t = std::min(t, std::min(1.0, std::max(0.0, -def_ok_[i] / std::max(def_[i] - def_ok_[i], kTiny))));
  for (int r = 0; r < 6; ++r) yt[r] = y_hi_[r] + t * (y[r] - y_hi_[r]);
  Deficits(yt, def_.data());
  return DualBound(yt, ll, def_.data());
}

// The balance multipliers that fit the cone multipliers best (least squares through L0).
void ContactWorkspace::MultipliersOf(const double* ls, const double* ll, double* y) const {
  double rhs[6] = {0, 0, 0, 0, 0, 0};
  for (int i = 0; i < c; ++i) {
    double t[3];
    if (p == 0) {
      t[0] = ls[3 * i];
      t[1] = ls[3 * i + 1];
      t[2] = ls[3 * i + 2];
    } else {
      double a0 = 0, a1 = 0, a2 = 0;
      for (int j = 0; j < p; ++j) {
        const double l = ll[i * p + j];
        a0 += l;
        a1 += cj_[j] * l;
        a2 += sj_[j] * l;
      }
      t[0] = cp_ * a0;
      t[1] = -a1;
      t[2] = -a2;
    }
    if (has_fmax) t[0] -= ll[o_f_ + i];
    const double* Ai = &Ac_[18 * i];
    for (int r = 0; r < 6; ++r)
      rhs[r] += Ai[r * 3] * t[0] + Ai[r * 3 + 1] * t[1] + Ai[r * 3 + 2] * t[2];
  }
  for (int k = 0; k < m; ++k) {
    double tw = -(ll[o_bu_ + k] - ll[o_bl_ + k]) / sigw_[k];
    for (int j = 0; j < n; ++j) tw -= K_[j * m + k] * (ll[o_tu_ + j] - ll[o_tl_ + j]);
    for (int r = 0; r < 6; ++r) rhs[r] += Aw_[r * m + k] * tw;
  }
  CholSolve(L0_, 6, rhs);
  std::copy(rhs, rhs + 6, y);
}

// -- the Newton system (kernels.py, _factor and _solve)

namespace {
// Contact i's whitening F (F'F = H_i^-1) and its transpose. blk: exact with fmax: g (3), beta;
// pyramid: the 3x3 Cholesky factor of H_i.
inline void ApplyF(int p, bool fmax, const double* sc, const double* blk, const double* r,
                   double* out) {
  if (p == 0) {
    SocW(sc, r, false, out);
    if (fmax) {
      const double k = blk[3] * (blk[0] * out[0] + blk[1] * out[1] + blk[2] * out[2]);
      for (int j = 0; j < 3; ++j) out[j] -= k * blk[j];
    }
  } else {
    for (int j = 0; j < 3; ++j) out[j] = r[j];
    Fwd(blk, 3, out);
  }
}

inline void ApplyFT(int p, bool fmax, const double* sc, const double* blk, const double* r,
                    double* out) {
  if (p == 0) {
    double t[3] = {r[0], r[1], r[2]};
    if (fmax) {
      const double k = blk[3] * (blk[0] * r[0] + blk[1] * r[1] + blk[2] * r[2]);
      for (int j = 0; j < 3; ++j) t[j] -= k * blk[j];
    }
    SocW(sc, t, false, out);
  } else {
    for (int j = 0; j < 3; ++j) out[j] = r[j];
    Bwd(blk, 3, out);
  }
}
}  // namespace

void ContactWorkspace::Factor() {
  double S[36] = {0}, v[6] = {0};
  double a = d_l_[o_cap_];
  for (int i = 0; i < c; ++i) {
    const double df = has_fmax ? d_l_[o_f_ + i] : 0.0;
    const double* sc = &nt_[kNt * i];
    double* blk = &blk_[9 * i];
    double* eh = &eh_[3 * i];
    eh[0] = eh[1] = eh[2] = 0.0;
    if (p == 0) {
      if (has_fmax) {  // H = W^-2 + df e0 e0': F = (I - beta g g') W, g = W e0
        const double e0[3] = {1.0, 0.0, 0.0};
        SocW(sc, e0, false, blk);
        const double gg = blk[0] * blk[0] + blk[1] * blk[1] + blk[2] * blk[2];
        blk[3] = (1.0 - 1.0 / std::sqrt(1.0 + df * gg)) / std::max(gg, kTiny);
        for (int j = 0; j < 3; ++j) eh[j] = 2.0 * df * blk[j] * (1.0 - blk[3] * gg);
        a += 4.0 * df / (1.0 + df * gg);
      }
    } else {  // H = sum_j d_j g_j g_j' (+ df e0 e0'), g_j = (-cp, cj, sj): Cholesky
      const double* dp = &d_l_[i * p];
      double sd = 0, sdc = 0, sds = 0, scc = 0, scs = 0, sss = 0;
      for (int j = 0; j < p; ++j) {
        sd += dp[j];
        sdc += dp[j] * cj_[j];
        sds += dp[j] * sj_[j];
        scc += dp[j] * cj_[j] * cj_[j];
        scs += dp[j] * cj_[j] * sj_[j];
        sss += dp[j] * sj_[j] * sj_[j];
      }
      double D[9] = {cp_ * cp_ * sd + df, -cp_ * sdc, -cp_ * sds, -cp_ * sdc, scc, scs,
                     -cp_ * sds, scs, sss};
      const double dmax = std::max(D[0], std::max(D[4], D[8]));
      Chol(D, 3, kFloorRel * dmax + kTiny, blk);
      if (has_fmax) {
        eh[0] = 2.0 * df;
        Fwd(blk, 3, eh);
        a += 4.0 * df - (eh[0] * eh[0] + eh[1] * eh[1] + eh[2] * eh[2]);
      }
    }
    const double* Ai = &Ac_[18 * i];
    double* Yi = &Y_[18 * i];
    for (int r = 0; r < 6; ++r) ApplyF(p, has_fmax, sc, blk, Ai + 3 * r, Yi + 3 * r);
    for (int r = 0; r < 6; ++r) {
      const double* yr = Yi + 3 * r;
      for (int q = r; q < 6; ++q) {
        const double* yq = Yi + 3 * q;
        S[r * 6 + q] += yr[0] * yq[0] + yr[1] * yq[1] + yr[2] * yq[2];
      }
      v[r] += yr[0] * eh[0] + yr[1] * eh[1] + yr[2] * eh[2];
    }
  }
  if (m > 0) {
    if (n > 0) {  // H_w = diag(d_box) + K' diag(d_t) K: Cholesky
      for (int k = 0; k < m; ++k) {
        for (int l = k; l < m; ++l) {
          double acc = 0;
          for (int j = 0; j < n; ++j)
            acc += K_[j * m + k] * (d_l_[o_tu_ + j] + d_l_[o_tl_ + j]) * K_[j * m + l];
          Hw_[k * m + l] = Hw_[l * m + k] = acc;
        }
        const double sg = sigw_[k];
        Hw_[k * m + k] += (d_l_[o_bu_ + k] + d_l_[o_bl_ + k]) / (sg * sg);
        double e = (d_l_[o_bu_ + k] - d_l_[o_bl_ + k]) / sg;
        for (int j = 0; j < n; ++j) e += K_[j * m + k] * (d_l_[o_tu_ + j] - d_l_[o_tl_ + j]);
        ehw_[k] = e;
      }
      Chol(Hw_.data(), m, kFloorRel * MaxDiag(Hw_.data(), m) + kTiny, Lw_.data());
      for (int r = 0; r < 6; ++r) {
        std::copy(&Aw_[r * m], &Aw_[r * m] + m, &Yw_[r * m]);
        Fwd(Lw_.data(), m, &Yw_[r * m]);
      }
      Fwd(Lw_.data(), m, ehw_.data());
      double e2 = 0;
      for (int k = 0; k < m; ++k) {
        a += d_l_[o_bu_ + k] + d_l_[o_bl_ + k];
        e2 += ehw_[k] * ehw_[k];
      }
      for (int j = 0; j < n; ++j) a += d_l_[o_tu_ + j] + d_l_[o_tl_ + j];
      a -= e2;
    } else {  // diagonal
      for (int k = 0; k < m; ++k) {
        const double dbu = d_l_[o_bu_ + k], dbl = d_l_[o_bl_ + k], sg = sigw_[k];
        const double sq = std::sqrt(std::max((dbu + dbl) / (sg * sg), kTiny));
        sqw_[k] = sq;
        for (int r = 0; r < 6; ++r) Yw_[r * m + k] = Aw_[r * m + k] / sq;
        ehw_[k] = (dbu - dbl) / sg / sq;
        a += 4.0 * dbu * dbl / std::max(dbu + dbl, kTiny);  // no cancellation
      }
    }
    for (int r = 0; r < 6; ++r) {
      for (int q = r; q < 6; ++q) {
        double acc = 0;
        for (int k = 0; k < m; ++k) acc += Yw_[r * m + k] * Yw_[q * m + k];
        S[r * 6 + q] += acc;
      }
      double acc = 0;
      for (int k = 0; k < m; ++k) acc += Yw_[r * m + k] * ehw_[k];
      v[r] += acc;
    }
  }
  for (int r = 0; r < 6; ++r)
    for (int q = 0; q < r; ++q) S[r * 6 + q] = S[q * 6 + r];
  for (int r = 0; r < 6; ++r) g_[r] = a_s_[r] - v[r];
  Chol(S, 6, kFloorRel * MaxDiag(S, 6) + kTiny, LS_);
  std::copy(g_, g_ + 6, Sg_);
  CholSolve(LS_, 6, Sg_);
  double gs = 0;
  for (int r = 0; r < 6; ++r) gs += g_[r] * Sg_[r];
  denom_ = std::max(a + gs, kTiny);
}

// [H A'; A 0] (dx, dy) = (rhs, ry) with the factors of Factor(): with t = F r_b,
// a ds + g'dy = rho_s and g ds - S dy = rho_y, then dx_b = F'(t - Y dy - eh ds).
void ContactWorkspace::SolveKkt(const double* rhs, const double* ry, double* dx,
                                double* dy) const {
  double rho_y[6], rho_s = rhs[nx_ - 1];
  std::copy(ry, ry + 6, rho_y);
  for (int i = 0; i < c; ++i) {
    double* t = dx + 3 * i;
    ApplyF(p, has_fmax, &nt_[kNt * i], &blk_[9 * i], rhs + 3 * i, t);
    const double* Yi = &Y_[18 * i];
    for (int r = 0; r < 6; ++r)
      rho_y[r] -= Yi[3 * r] * t[0] + Yi[3 * r + 1] * t[1] + Yi[3 * r + 2] * t[2];
    const double* eh = &eh_[3 * i];
    rho_s -= eh[0] * t[0] + eh[1] * t[1] + eh[2] * t[2];
  }
  double* tw = dx + 3 * c;
  if (m > 0) {
    if (n > 0) {
      std::copy(rhs + 3 * c, rhs + 3 * c + m, tw);
      Fwd(Lw_.data(), m, tw);
    } else {
      for (int k = 0; k < m; ++k) tw[k] = rhs[3 * c + k] / sqw_[k];
    }
    for (int r = 0; r < 6; ++r) {
      double acc = 0;
      for (int k = 0; k < m; ++k) acc += Yw_[r * m + k] * tw[k];
      rho_y[r] -= acc;
    }
    for (int k = 0; k < m; ++k) rho_s -= ehw_[k] * tw[k];
  }
  double Sr[6];
  std::copy(rho_y, rho_y + 6, Sr);
  CholSolve(LS_, 6, Sr);
  double gsr = 0;
  for (int r = 0; r < 6; ++r) gsr += g_[r] * Sr[r];
  const double ds = (rho_s + gsr) / denom_;
  for (int r = 0; r < 6; ++r) dy[r] = Sg_[r] * ds - Sr[r];
  for (int i = 0; i < c; ++i) {
    const double* Yi = &Y_[18 * i];
    const double* eh = &eh_[3 * i];
    double wt[3];
    for (int j = 0; j < 3; ++j) {
      double acc = dx[3 * i + j] - eh[j] * ds;
      for (int r = 0; r < 6; ++r) acc -= Yi[3 * r + j] * dy[r];
      wt[j] = acc;
    }
    ApplyFT(p, has_fmax, &nt_[kNt * i], &blk_[9 * i], wt, dx + 3 * i);
  }
  if (m > 0) {
    for (int k = 0; k < m; ++k) {
      double acc = tw[k] - ehw_[k] * ds;
      for (int r = 0; r < 6; ++r) acc -= Yw_[r * m + k] * dy[r];
      tw[k] = acc;
    }
    if (n > 0) {
      Bwd(Lw_.data(), m, tw);
    } else {
      for (int k = 0; k < m; ++k) tw[k] /= sqw_[k];
    }
  }
  dx[nx_ - 1] = ds;
}

void ContactWorkspace::Minv2(const double* qs, const double* ql, double* os, double* ol) const {
  for (int k = 0; k < nlp_; ++k) ol[k] = d_l_[k] * ql[k];
  if (p == 0)
    for (int i = 0; i < c; ++i) {
      SocW(&nt_[kNt * i], qs + 3 * i, true, os + 3 * i);
      SocW(&nt_[kNt * i], os + 3 * i, true, os + 3 * i);
    }
}

// One Newton direction for the complementarity right-hand side rc_s_, rc_l_ (kernels.py's
// `newton`), with one round of iterative refinement.
void ContactWorkspace::Newton(const double* ry, double* dx, double* dy, double* dzs,
                              double* dzl, double* dls, double* dll) {
  // q = rz + W (v \ rc)
  for (int k = 0; k < nlp_; ++k) q_l_[k] = rz_l_[k] + w_l_[k] * (rc_l_[k] / v_l_[k]);
  if (p == 0)
    for (int i = 0; i < c; ++i) {
      double u[3];
      JordanDiv(&v_s_[3 * i], &rc_s_[3 * i], u);
      SocW(&nt_[kNt * i], u, false, u);
      for (int j = 0; j < 3; ++j) q_s_[3 * i + j] = rz_s_[3 * i + j] + u[j];
    }
  Minv2(q_s_.data(), q_l_.data(), tmps_.data(), tmpl_.data());
  GT(tmps_.data(), tmpl_.data(), rhs_.data());
  for (int k = 0; k < nx_; ++k) rhs_[k] = -rx_[k] - rhs_[k];
  double nry[6];
  for (int r = 0; r < 6; ++r) nry[r] = -ry[r];
  SolveKkt(rhs_.data(), nry, dx, dy);
  if (refine_) {  // iterative refinement on the reduced KKT system
    G(dx, gs_.data(), gl_.data());
    Minv2(gs_.data(), gl_.data(), tmps_.data(), tmpl_.data());
    GT(tmps_.data(), tmpl_.data(), hx_.data());
    AT(dy, tmpx2_.data());
    for (int k = 0; k < nx_; ++k) r1_[k] = rhs_[k] - (hx_[k] + tmpx2_[k]);
    double ax[6], r2[6], ddy[6];
    A(dx, ax);
    for (int r = 0; r < 6; ++r) r2[r] = nry[r] - ax[r];
    SolveKkt(r1_.data(), r2, ddx_.data(), ddy);
    for (int k = 0; k < nx_; ++k) dx[k] += ddx_[k];
    for (int r = 0; r < 6; ++r) dy[r] += ddy[r];
  }
  G(dx, gs_.data(), gl_.data());
  for (size_t k = 0; k < gs_.size(); ++k) gs2_[k] = gs_[k] + q_s_[k];
  for (int k = 0; k < nlp_; ++k) gl2_[k] = gl_[k] + q_l_[k];
  Minv2(gs2_.data(), gl2_.data(), dls, dll);
  for (size_t k = 0; k < gs_.size(); ++k) dzs[k] = -rz_s_[k] - gs_[k];
  for (int k = 0; k < nlp_; ++k) dzl[k] = -rz_l_[k] - gl_[k];
}

// The largest step along the primal (z) or dual (lam) direction; Lorentz cones in the
// scaled space, where both are at v.
double ContactWorkspace::MaxStep(const double* vl, const double* dvl, const double* dvs,
                                 bool primal) const {
  double a = kInf;
  for (int k = 0; k < nlp_; ++k)
    if (dvl[k] < 0) a = std::min(a, -vl[k] / dvl[k]);
  if (p == 0)
    for (int i = 0; i < c; ++i) {
      double d[3];
      SocW(&nt_[kNt * i], dvs + 3 * i, primal, d);
      a = std::min(a, SocScaledStep(&nt_[kNt * i], d));
    }
  return a;
}

double ContactWorkspace::Gap(const double* zs, const double* ls, const double* zl,
                             const double* ll) const {
  double g = 0;
  for (int k = 0; k < nlp_; ++k) g += zl[k] * ll[k];
  if (p == 0)
    for (int k = 0; k < 3 * c; ++k) g += zs[k] * ls[k];
  return g;
}

void ContactWorkspace::Finish(int32_t st, bool usable) {
  status = st;
  std::fill(forces.begin(), forces.end(), 0.0);
  std::fill(wrenches.begin(), wrenches.end(), 0.0);
  std::fill(x_out.begin(), x_out.end(), 0.0);
  std::fill(y_out.begin(), y_out.end(), 0.0);
  std::fill(lam_cone.begin(), lam_cone.end(), 0.0);
  std::fill(lam_rows.begin(), lam_rows.end(), 0.0);
  if (!usable) {
    s = kNoMargin;
    return;
  }
  s = lo_;
  for (int i = 0; i < c; ++i) {
    x_out[i] = best_x_[3 * i];
    x_out[c + i] = best_x_[3 * i + 1];
    x_out[2 * c + i] = best_x_[3 * i + 2];
    const double xn = best_x_[3 * i] + lo_;
    for (int k = 0; k < 3; ++k)
      forces[3 * i + k] = W_ * (xn * Nn_[3 * i + k] +
                                mu[i] * (best_x_[3 * i + 1] * T1_[3 * i + k] +
                                         best_x_[3 * i + 2] * T2_[3 * i + k]));
  }
  for (int k = 0; k < m; ++k) {
    x_out[3 * c + k] = best_x_[3 * c + k];
    wrenches[k] = W_ * best_x_[3 * c + k];
  }
  x_out[nx_ - 1] = lo_;
  std::copy(y_, y_ + 6, y_out.begin());
  if (p == 0) {
    for (int i = 0; i < c; ++i)
      for (int j = 0; j < 3; ++j) lam_cone[j * c + i] = l_s_[3 * i + j];
  } else {
    for (int i = 0; i < c; ++i)
      for (int j = 0; j < p; ++j) lam_cone[j * c + i] = l_l_[i * p + j];
  }
  if (has_fmax)
    for (int i = 0; i < c; ++i) lam_rows[i] = l_l_[o_f_ + i];
  lam_rows[c] = l_l_[o_cap_];
  for (int k = 0; k < m; ++k) {
    lam_rows[c + 1 + k] = l_l_[o_bu_ + k];
    lam_rows[c + 1 + m + k] = l_l_[o_bl_ + k];
  }
  for (int j = 0; j < n; ++j) {
    lam_rows[c + 1 + 2 * m + j] = l_l_[o_tu_ + j];
    lam_rows[c + 1 + 2 * m + n + j] = l_l_[o_tl_ + j];
  }
  const bool finite = std::isfinite(s) && AllFinite(forces) && AllFinite(wrenches) &&
                      AllFinite(x_out) && AllFinite(y_out) && AllFinite(lam_cone) &&
                      AllFinite(lam_rows);
  if (!finite) Finish(kStNumericalError, false);
}

void ContactWorkspace::Solve(const ContactConfig& cfg) {
  iterations = 0;
  if (Invalid()) return Finish(kStInvalidInput, false);
  if (!Normalize(cfg)) return Finish(kStNumericalError, false);
  const double tol = cfg.tol;
  const int ns = p == 0 ? 3 * c : 0;

  // The least-norm balanced start: x_b = A_b' (A_b A_b')^-1 b, s = 0.
  double S0[36] = {0};
  for (int i = 0; i < c; ++i) {
    const double* Ai = &Ac_[18 * i];
    for (int r = 0; r < 6; ++r)
      for (int q = r; q < 6; ++q)
        S0[r * 6 + q] += Ai[3 * r] * Ai[3 * q] + Ai[3 * r + 1] * Ai[3 * q + 1] +
                         Ai[3 * r + 2] * Ai[3 * q + 2];
  }
  for (int r = 0; r < 6; ++r)
    for (int q = r; q < 6; ++q) {
      double acc = 0;
      for (int k = 0; k < m; ++k) acc += Aw_[r * m + k] * Aw_[q * m + k];
      S0[r * 6 + q] += acc;
      S0[q * 6 + r] = S0[r * 6 + q];
    }
  Chol(S0, 6, kFloorRel * MaxDiag(S0, 6) + kTiny, L0_);
  double yy[6];
  std::copy(b_, b_ + 6, yy);
  CholSolve(L0_, 6, yy);
  AT(yy, x_.data());
  x_[nx_ - 1] = 0.0;
  double res[6], res_norm = 0, bmax = 0;
  A(x_.data(), res);
  for (int r = 0; r < 6; ++r) {
    res_norm = std::max(res_norm, std::fabs(res[r] - b_[r]));
    bmax = std::max(bmax, std::fabs(b_[r]));
  }
  if (!(res_norm <= 1e-8 * (1.0 + bmax))) {
    if (!std::isfinite(res_norm)) return Finish(kStNumericalError, false);
    return Finish(kStInfeasible, false);
  }
  // s0 one below the margin of these forces; xi = x_n - s0 keeps them.
  const double s0 = PrimalMargin(x_.data()) - 1.0;
  for (int i = 0; i < c; ++i) x_[3 * i] -= s0;
  x_[nx_ - 1] = s0;
  G(x_.data(), gs_.data(), gl_.data());
  for (int k = 0; k < nlp_; ++k) {
    z_l_[k] = hlp_[k] - gl_[k];
    l_l_[k] = 1.0;
  }
  for (int i = 0; i < ns / 3; ++i) {
    for (int j = 0; j < 3; ++j) z_s_[3 * i + j] = -gs_[3 * i + j];
    l_s_[3 * i] = 1.0;
    l_s_[3 * i + 1] = l_s_[3 * i + 2] = 0.0;
  }
  std::fill(y_, y_ + 6, 0.0);
  std::fill(y_hi_, y_hi_ + 6, 0.0);
  lo_ = BalancedPoint(x_.data(), best_x_.data());
  hi_ = 1.0;  // y = 0 (every multiplier zero but the cap's) proves s <= 1
  if (!std::isfinite(s0) || !AllFinite(x_) || !AllFinite(z_l_) || !AllFinite(z_s_) ||
      !std::isfinite(lo_))
    return Finish(kStNumericalError, false);
  bool conv = hi_ - lo_ <= tol * (1.0 + std::fabs(lo_));
  bool bad = false;
  int stale = 0;
  const double nu = (p == 0 ? c : 0) + nlp_;
  const double near_gap = 100.0 * std::sqrt(kEps);

  while (!conv && iterations < cfg.max_iterations) {
    // residuals: rx = A'y + G'lam + c, ry = A x - b, rz = G x + z - h
    AT(y_, rx_.data());
    GT(l_s_.data(), l_l_.data(), tmpx_.data());
    for (int k = 0; k < nx_; ++k) rx_[k] += tmpx_[k];
    rx_[nx_ - 1] -= 1.0;
    A(x_.data(), ry_);
    for (int r = 0; r < 6; ++r) ry_[r] -= b_[r];
    G(x_.data(), gs_.data(), gl_.data());
    for (int k = 0; k < nlp_; ++k) rz_l_[k] = gl_[k] + z_l_[k] - hlp_[k];
    for (int k = 0; k < ns; ++k) rz_s_[k] = gs_[k] + z_s_[k];
    // scalings
    for (int k = 0; k < nlp_; ++k) {
      d_l_[k] = l_l_[k] / z_l_[k];
      w_l_[k] = std::sqrt(z_l_[k] / l_l_[k]);
      v_l_[k] = std::sqrt(z_l_[k] * l_l_[k]);
    }
    for (int i = 0; i < ns / 3; ++i) {
      NtScaling(&z_s_[3 * i], &l_s_[3 * i], &nt_[kNt * i]);
      SocW(&nt_[kNt * i], &l_s_[3 * i], false, &v_s_[3 * i]);
      VBoost(&v_s_[3 * i], &nt_[kNt * i]);
    }
    Factor();
    const double g = Gap(z_s_.data(), l_s_.data(), z_l_.data(), l_l_.data());
    const double mu_c = g / nu;
    for (int k = 0; k < nlp_; ++k) vsq_l_[k] = v_l_[k] * v_l_[k];
    for (int i = 0; i < ns / 3; ++i) Jordan(&v_s_[3 * i], &v_s_[3 * i], &vsq_s_[3 * i]);
    // predictor
    for (int k = 0; k < nlp_; ++k) rc_l_[k] = -vsq_l_[k];
    for (int k = 0; k < ns; ++k) rc_s_[k] = -vsq_s_[k];
    // iterative refinement where the Newton directions need it: near the end
    refine_ = g <= kRefineGap * (1.0 + std::fabs(x_[nx_ - 1]));
    Newton(ry_, dxa_.data(), dya_, dza_s_.data(), dza_l_.data(), dla_s_.data(), dla_l_.data());
    const double aa = std::min(1.0, std::min(MaxStep(z_l_.data(), dza_l_.data(), dza_s_.data(), true),
                                             MaxStep(l_l_.data(), dla_l_.data(), dla_s_.data(), false)));
    for (int k = 0; k < nlp_; ++k) {
      zn_l_[k] = z_l_[k] + aa * dza_l_[k];
      ln_l_[k] = l_l_[k] + aa * dla_l_[k];
    }
    for (int k = 0; k < ns; ++k) {
      zn_s_[k] = z_s_[k] + aa * dza_s_[k];
      ln_s_[k] = l_s_[k] + aa * dla_s_[k];
    }
    const double ratio = Gap(zn_s_.data(), ln_s_.data(), zn_l_.data(), ln_l_.data()) /
                         std::max(g, kTiny);
    const double cl = std::min(1.0, std::max(0.0, ratio));
    const double smu = cl * cl * cl * mu_c;
    // corrector: rc = -v o v - (W^-1 dz_a) o (W dl_a) + sigma mu e
    for (int k = 0; k < nlp_; ++k) rc_l_[k] = -vsq_l_[k] - dza_l_[k] * dla_l_[k] + smu;
    for (int i = 0; i < ns / 3; ++i) {
      double u[3], w[3], cr[3];
      SocW(&nt_[kNt * i], &dza_s_[3 * i], true, u);
      SocW(&nt_[kNt * i], &dla_s_[3 * i], false, w);
      Jordan(u, w, cr);
      rc_s_[3 * i] = -vsq_s_[3 * i] - cr[0] + smu;
      rc_s_[3 * i + 1] = -vsq_s_[3 * i + 1] - cr[1];
      rc_s_[3 * i + 2] = -vsq_s_[3 * i + 2] - cr[2];
    }
    Newton(ry_, dx_.data(), dy_, dz_s_.data(), dz_l_.data(), dl_s_.data(), dl_l_.data());
    const bool near = g <= near_gap * (1.0 + std::fabs(x_[nx_ - 1]));
    const double frac = near ? 0.8 : 0.99;
    const double alpha = std::min(
        1.0, frac * std::min(MaxStep(z_l_.data(), dz_l_.data(), dz_s_.data(), true),
                             MaxStep(l_l_.data(), dl_l_.data(), dl_s_.data(), false)));
    // the new iterate (kept only if finite)
    for (int k = 0; k < nx_; ++k) xn_[k] = x_[k] + alpha * dx_[k];
    double yn[6];
    for (int r = 0; r < 6; ++r) yn[r] = y_[r] + alpha * dy_[r];
    for (int k = 0; k < nlp_; ++k) {
      zn_l_[k] = z_l_[k] + alpha * dz_l_[k];
      ln_l_[k] = l_l_[k] + alpha * dl_l_[k];
    }
    for (int k = 0; k < ns; ++k) {
      zn_s_[k] = z_s_[k] + alpha * dz_s_[k];
      ln_s_[k] = l_s_[k] + alpha * dl_s_[k];
    }
    const double gnew = Gap(zn_s_.data(), ln_s_.data(), zn_l_.data(), ln_l_.data());
    if (!(std::isfinite(alpha) && std::isfinite(gnew) && AllFinite(xn_) && AllFinite(yn, 6) &&
          AllFinite(zn_l_) && AllFinite(ln_l_) && AllFinite(zn_s_) && AllFinite(ln_s_))) {
      bad = true;
      break;
    }
    ++iterations;
    // the certificate's candidates, near the end (they use the old x, y with the full steps)
    double new_lo = lo_, new_hi = hi_;
    if (near) {
      double cand_lo = BalancedPoint(xn_.data(), xb_.data());
      for (const std::vector<double>* d : {&dxa_, &dx_}) {
        for (int k = 0; k < nx_; ++k) tmpx_[k] = x_[k] + (*d)[k];
        const double l = BalancedPoint(tmpx_.data(), xc_.data());
        if (l > cand_lo) {
          cand_lo = l;
          std::swap(xb_, xc_);
        }
      }
      if (cand_lo > lo_) {
        new_lo = cand_lo;
        std::swap(best_x_, xb_);
      }
      Deficits(y_hi_, def_ok_.data());
      double cands[4][6];
      std::copy(yn, yn + 6, cands[0]);
      MultipliersOf(ln_s_.data(), ln_l_.data(), cands[1]);
      for (int r = 0; r < 6; ++r) {
        cands[2][r] = y_[r] + dya_[r];
        cands[3][r] = y_[r] + dy_[r];
      }
      double best_hi = kInf, best_y[6];
      for (auto& yc : cands) {
        double yt[6];
        const double u = RepairedDualBound(yc, ln_l_.data(), yt);
        if (u < best_hi) {
          best_hi = u;
          std::copy(yt, yt + 6, best_y);
        }
      }
      if (best_hi < hi_) {
        new_hi = best_hi;
        std::copy(best_y, best_y + 6, y_hi_);
      }
    }
    const double gain = (hi_ - lo_) - (new_hi - new_lo);
    lo_ = new_lo;
    hi_ = new_hi;
    // commit the iterate
    std::swap(x_, xn_);
    std::copy(yn, yn + 6, y_);
    std::swap(z_l_, zn_l_);
    std::swap(l_l_, ln_l_);
    std::swap(z_s_, zn_s_);
    std::swap(l_s_, ln_s_);
    conv = hi_ - lo_ <= tol * (1.0 + std::fabs(lo_));
    if (conv) break;
    const bool progress = gain > 0.1 * tol * (1.0 + std::fabs(lo_));
    stale = (progress || !near) ? 0 : stale + 1;
    if (stale >= kStaleIterations) break;
    if (alpha < 1e-3 && gnew <= 1e3 * tol * (1.0 + std::fabs(x_[nx_ - 1]))) break;  // stalled
  }
  // the last iterate's balanced forces too
  const double lo_last = BalancedPoint(x_.data(), xb_.data());
  if (lo_last > lo_) {
    lo_ = lo_last;
    std::swap(best_x_, xb_);
    conv = hi_ - lo_ <= tol * (1.0 + std::fabs(lo_));
  }
  int32_t st = conv ? kStConverged : kStMaxIterations;
  if (bad && !conv) st = kStNumericalError;
  Finish(st, true);
}

// -- the batch loop (contact_ffi.cc's handler calls it on each thread's part)

namespace {
template <typename T>
void Load(const T* src, int64_t b, int64_t per, std::vector<double>& dst) {
  if (per == 0) return;
  const T* s = src + b * per;
  for (int64_t k = 0; k < per; ++k) dst[k] = static_cast<double>(s[k]);
}

template <typename T>
void Store(const std::vector<double>& src, int64_t b, int64_t per, T* dst) {
  if (per == 0) return;
  T* d = dst + b * per;
  for (int64_t k = 0; k < per; ++k) d[k] = static_cast<T>(src[k]);
}
}  // namespace

template <typename T>
void SolveContactRange(int64_t begin, int64_t end, int c, int m, int n, bool has_fmax,
                       const ContactConfig& cfg, const ContactIo<T>& io) {
  ContactWorkspace ws(c, m, n, has_fmax, cfg.sides);
  const int64_t kc = cfg.sides > 0 ? cfg.sides : 3;
  for (int64_t b = begin; b < end; ++b) {
    Load(io.pts, b, 3 * c, ws.P);
    Load(io.nrm, b, 3 * c, ws.N);
    Load(io.mu, b, c, ws.mu);
    Load(io.wext, b, 6, ws.wext);
    Load(io.ref, b, 3, ws.ref);
    if (has_fmax) Load(io.fmax, b, c, ws.fmax);
    Load(io.G, b, 6 * m, ws.Gg);
    Load(io.wlo, b, m, ws.wlo);
    Load(io.whi, b, m, ws.whi);
    Load(io.JT, b, n * m, ws.JT);
    Load(io.tlo, b, n, ws.tlo);
    Load(io.thi, b, n, ws.thi);
    Load(io.toff, b, n, ws.toff);
    ws.Solve(cfg);
    io.s[b] = static_cast<T>(ws.s);
    io.status[b] = ws.status;
    io.iters[b] = ws.iterations;
    Store(ws.forces, b, 3 * c, io.forces);
    Store(ws.wrenches, b, m, io.wrenches);
    Store(ws.x_out, b, 3 * c + m + 1, io.x);
    Store(ws.y_out, b, 6, io.y);
    Store(ws.lam_cone, b, kc * c, io.lam_cone);
    Store(ws.lam_rows, b, c + 1 + 2 * m + 2 * n, io.lam_rows);
  }
}

template void SolveContactRange<float>(int64_t, int64_t, int, int, int, bool,
                                       const ContactConfig&, const ContactIo<float>&);
template void SolveContactRange<double>(int64_t, int64_t, int, int, int, bool,
                                        const ContactConfig&, const ContactIo<double>&);

}  // namespace jaxstab
