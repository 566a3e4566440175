// The contact-margin interior point, four problems at a time in SIMD lanes (contact_socp.h
// explains the method and the lanes).

#pragma GCC optimize("unroll-loops")  // the short loops over rows and grips (-11% instructions)

#include "contact_socp.h"
#include "isa_probe.h"

#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstring>
#include <limits>

#ifdef __AVX__
#include <immintrin.h>
#endif

namespace jaxstab {
namespace {

constexpr double kEps = std::numeric_limits<double>::epsilon();
constexpr double kTiny = std::numeric_limits<double>::min() * 1e6;  // guards divisions
constexpr double kFloorRel = 1e-13;  // relative pivot floor of the Cholesky factors
constexpr int kStaleIterations = 5;  // certificate steps in a row without progress -> stop
constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kPi = 3.14159265358979323846;
// The relative duality gap below which the corrector's Newton solve gets a round of iterative
// refinement (above it the directions are accurate enough without; measured against Clarabel).
constexpr double kRefineGap = 1e-3;
// The largest balance residual (normalized rows: force in units of the load W, moment in W L)
// of a point that proves a lower bound, relative to 1 + max|b| (|b| <= 1): round-off of
// forces up to ~1e5 times the load; CONVERGED answers balance to this.
constexpr double kBalanceTol = 1e-9;
// The contacts' RMS spread below which they count as one point, relative to their largest
// coordinate (the round-off of their centroid is at most ~c eps of it; normalize.py's rule).
constexpr double kSpreadRel = 256 * kEps;

// -- lanes: V holds one value of each of the four problems, M a lane mask (all bits set or
// none), as GCC's vector comparisons give it.
constexpr int kL = ContactBlock::kLanes;
typedef double V __attribute__((vector_size(8 * kL)));
typedef int64_t M __attribute__((vector_size(8 * kL)));
static_assert(kL % 4 == 0, "the lanes are whole AVX vectors of four doubles");

inline V Bc(double x) { return V{} + x; }
inline V Sel(M m, V a, V b) { return m ? a : b; }
inline V Max(V a, V b) { return a < b ? b : a; }  // std::max lane by lane
inline V Min(V a, V b) { return b < a ? b : a; }  // std::min lane by lane
inline V Abs(V a) { return a < Bc(0.0) ? -a : a; }
inline V Sqrt(V a) {
#ifdef __AVX__
  __m256d h[kL / 4];
  std::memcpy(h, &a, sizeof(V));
  for (__m256d& x : h) x = _mm256_sqrt_pd(x);
  std::memcpy(&a, h, sizeof(V));
  return a;
#else
  for (int l = 0; l < kL; ++l) a[l] = std::sqrt(a[l]);
  return a;
#endif
}
// Finite lanes (NaN fails the comparison, inf exceeds it; the build has no finite-math-only).
inline M Finite(V a) { return Abs(a) <= Bc(DBL_MAX); }
inline bool Any(M m) {
  int64_t any = 0;
  for (int l = 0; l < kL; ++l) any |= m[l];
  return any != 0;
}
inline M Not(M m) { return ~m; }
constexpr M kAll = M{} - 1;
constexpr M kNone = M{};

M AllFinite(const V* v, size_t k) {
  M ok = kAll;
  for (size_t i = 0; i < k; ++i) ok &= Finite(v[i]);
  return ok;
}
M AllFinite(const std::vector<V>& v) { return AllFinite(v.data(), v.size()); }

// Lane l of entry k of a lane array.
inline double& At(V* a, size_t k, int l) { return reinterpret_cast<double*>(a + k)[l]; }
inline double At(const V* a, size_t k, int l) {
  return reinterpret_cast<const double*>(a + k)[l];
}

// -- small dense Cholesky (row-major, lower factor), pivots floored at `floor`; the diagonal
// holds the pivots' reciprocals (Fwd and Bwd multiply by them). With `drop`, a pivot at or
// below the floor is dropped instead (reciprocal 0: the solves leave that direction out), as
// a positive semidefinite matrix's zero pivots are: CholSolve then gives a solution of the
// consistent part of the system, not one blown up by 1 / floor.
void Chol(const V* A, int d, V floor, V* L, bool drop = false) {
  for (int j = 0; j < d; ++j) {
    V acc = A[j * d + j];
    for (int k = 0; k < j; ++k) acc -= L[j * d + k] * L[j * d + k];
    const V inv0 = 1.0 / Sqrt(Max(acc, floor));
    const V inv = drop ? Sel(acc > floor, inv0, Bc(0.0)) : inv0;
    L[j * d + j] = inv;
    for (int i = j + 1; i < d; ++i) {
      V a = A[i * d + j];
      for (int k = 0; k < j; ++k) a -= L[i * d + k] * L[j * d + k];
      L[i * d + j] = a * inv;
    }
    for (int i = 0; i < j; ++i) L[i * d + j] = Bc(0.0);
  }
}

void Fwd(const V* L, int d, V* b) {  // L y = b, in place
  for (int j = 0; j < d; ++j) {
    V acc = b[j];
    for (int k = 0; k < j; ++k) acc -= L[j * d + k] * b[k];
    b[j] = acc * L[j * d + j];
  }
}

void Bwd(const V* L, int d, V* y) {  // L' x = y, in place
  for (int j = d - 1; j >= 0; --j) {
    V acc = y[j];
    for (int k = j + 1; k < d; ++k) acc -= L[k * d + j] * y[k];
    y[j] = acc * L[j * d + j];
  }
}

void CholSolve(const V* L, int d, V* b) {
  Fwd(L, d, b);
  Bwd(L, d, b);
}

V MaxDiag(const V* A, int d) {
  V v = A[0];
  for (int i = 1; i < d; ++i) v = Max(v, A[i * d + i]);
  return v;
}

// -- the 3-D Lorentz cone {x : x0 >= |(x1, x2)|}
inline V Norm2(V a, V b) {
  const V sq = a * a + b * b;
  return Sel(sq > Bc(0.0), Sqrt(sq), Bc(0.0));
}

inline V SocDet(const V* x) {
  const V r = Norm2(x[1], x[2]);
  return (x[0] - r) * (x[0] + r);
}

// Per Lorentz cone and iteration: the Nesterov-Todd scaling W = eta [a b'; b I + bb'/(1+a)]
// of the pair (z, l), W^-1 z = W l, and the boost of v = W l.
struct Nt {
  V a, b1, b2, eta, ieta, ia1;  // a, b, eta, 1/eta, 1/(1+a)
  V w0, w1, w2, winv, iw01;     // the boost mapping v to a multiple of e, 1/sqrt(det v),
                                // 1/(1+w0)
};

// out = W x (inverse: W^-1 x); out may alias x.
inline void SocW(const Nt& sc, const V* x, bool inverse, V* out) {
  const V sgn = Bc(inverse ? -1.0 : 1.0);
  const V bx = sc.b1 * x[1] + sc.b2 * x[2];
  const V y0 = sc.a * x[0] + sgn * bx;
  const V k = sgn * x[0] + bx * sc.ia1;
  const V y1 = x[1] + sc.b1 * k, y2 = x[2] + sc.b2 * k;
  const V f = inverse ? sc.ieta : sc.eta;
  out[0] = f * y0;
  out[1] = f * y1;
  out[2] = f * y2;
}

void NtScaling(const V* z, const V* l, Nt& sc) {
  const V zn = Sqrt(Max(SocDet(z), Bc(kTiny)));
  const V ln = Sqrt(Max(SocDet(l), Bc(kTiny)));
  const V izn = 1.0 / zn, iln = 1.0 / ln;
  const V zb[3] = {z[0] * izn, z[1] * izn, z[2] * izn};
  const V lb[3] = {l[0] * iln, l[1] * iln, l[2] * iln};
  const V gam =
      Sqrt(Max(0.5 * (1.0 + zb[0] * lb[0] + zb[1] * lb[1] + zb[2] * lb[2]), Bc(kTiny)));
  const V ig = 0.5 / gam;
  sc.a = Max((zb[0] + lb[0]) * ig, Bc(1.0));
  sc.b1 = (zb[1] - lb[1]) * ig;
  sc.b2 = (zb[2] - lb[2]) * ig;
  sc.eta = Sqrt(zn * iln);
  sc.ieta = 1.0 / sc.eta;
  sc.ia1 = 1.0 / (1.0 + sc.a);
}

// The boost that maps v (interior) to a multiple of e, for SocStepInverse.
inline void VBoost(const V* v, Nt& sc) {
  const V inv = 1.0 / Sqrt(Max(SocDet(v), Bc(kTiny)));
  sc.w0 = Max(v[0] * inv, Bc(1.0));
  sc.iw01 = 1.0 / (1.0 + sc.w0);
  sc.w1 = v[1] * inv;
  sc.w2 = v[2] * inv;
  sc.winv = inv;
}

inline void Jordan(const V* x, const V* y, V* out) {
  const V o0 = x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
  const V o1 = x[0] * y[1] + y[0] * x[1];
  const V o2 = x[0] * y[2] + y[0] * x[2];
  out[0] = o0;
  out[1] = o1;
  out[2] = o2;
}

// u with v o u = r.
inline void JordanDiv(const V* v, const V* r, V* u) {
  const V det = Max(SocDet(v), Bc(kTiny));
  const V u0 = (v[0] * r[0] - v[1] * r[1] - v[2] * r[2]) / det;
  const V v0 = Max(v[0], Bc(kTiny));
  const V u1 = (r[1] - u0 * v[1]) / v0, u2 = (r[2] - u0 * v[2]) / v0;
  u[0] = u0;
  u[1] = u1;
  u[2] = u2;
}

// The inverse of the largest alpha with v + alpha d in the cone, or a value <= 0 where every
// alpha is (v interior; its boost in sc, VBoost): the boost mapping v to a multiple of e turns
// it into e + alpha d~, alpha = 1 / (|d~_1| - d~_0).
inline V SocStepInverse(const Nt& sc, const V* d) {
  const V wd = sc.w1 * d[1] + sc.w2 * d[2];
  const V t0 = (sc.w0 * d[0] - wd) * sc.winv;
  const V k = (-d[0] + wd * sc.iw01) * sc.winv;
  const V t1 = d[1] * sc.winv + sc.w1 * k, t2 = d[2] * sc.winv + sc.w2 * k;
  return Norm2(t1, t2) - t0;
}

bool AllFinite1(const std::vector<double>& v) {
  for (double x : v)
    if (!std::isfinite(x)) return false;
  return true;
}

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

// Raw data that no normalization can take (jaxstab.solvers.socp.solve._sanitize).
bool Invalid(const ContactInput& in, int c, int m, int n, bool has_fmax) {
  for (const auto* v :
       {&in.P, &in.N, &in.mu, &in.wext, &in.ref, &in.Gg, &in.wlo, &in.whi, &in.JT, &in.tlo,
        &in.thi, &in.toff})
    if (!AllFinite1(*v)) return true;
  if (has_fmax && !AllFinite1(in.fmax)) return true;
  for (int i = 0; i < c; ++i) {
    if (in.mu[i] < 0) return true;
    const double* nr = &in.N[3 * i];
    if (nr[0] * nr[0] + nr[1] * nr[1] + nr[2] * nr[2] < 1e-12) return true;
    if (has_fmax && in.fmax[i] < 0) return true;
  }
  for (int k = 0; k < m; ++k)
    if (in.wlo[k] > in.whi[k]) return true;
  for (int j = 0; j < n; ++j)
    if (in.tlo[j] > in.thi[j]) return true;
  return false;
}

}  // namespace

// The solver's state for four problems: every array entry holds the four lanes.
struct ContactBlock::Lanes {
  Lanes(int c, int m, int n, bool has_fmax, int p);

  const int c, m, n, p;
  const bool has_fmax;
  int nx_, nlp_, ns_, o_f_, o_cap_, o_bu_, o_bl_, o_tu_, o_tl_;
  double cp_ = 1;                      // cos(pi / p) of the pyramid
  std::vector<double> cj_, sj_;        // its face normals (cos, sin)
  std::vector<double> ce_, se_;        // its edges (cos, sin), at 2 pi k / p

  // the normalized problems
  double W_[kL];                       // each lane's load scale
  V b_[6], a_s_[6];
  std::vector<V> Nn_, T1_, T2_;        // (c,3)
  std::vector<V> Ac_;                  // (c, 6, 3): contact i's balance block A_i
  std::vector<V> Aw_;                  // (6, m)
  std::vector<V> sigw_, isigw_, K_;    // (m), 1 / sigw_, (n, m)
  std::vector<V> hlp_;                 // right-hand sides of the orthant rows
  V L0_[36];                           // Cholesky factor of A_b A_b'

  // iterate and Newton work
  std::vector<V> x_, z_s_, l_s_, z_l_, l_l_;
  V y_[6];
  std::vector<V> rx_, rz_s_, rz_l_, tmpx_, tmpx2_, tmps_, tmpl_;
  std::vector<V> dxa_, dza_s_, dza_l_, dla_s_, dla_l_, dx_, dz_s_, dz_l_, dl_s_, dl_l_;
  V dya_[6], dy_[6], ry_[6];
  std::vector<Nt> nt_;                 // (c) per Lorentz cone
  std::vector<V> v_s_, d_l_, iz_l_, il_l_;  // d = l / z, 1 / z, 1 / l
  std::vector<V> rc_s_, rc_l_, q_s_, q_l_, rhs_, r1_, ddx_, hx_, gs_, gl_, gs2_, gl2_;
  std::vector<V> xn_, zn_s_, ln_s_, zn_l_, ln_l_, vsq_s_, vsq_l_;
  std::vector<V> bpd_;                 // BalancedPoint's scratch
  // factorization
  std::vector<V> blk_;                 // per contact: whitening data (9)
  std::vector<V> Y_, eh_;              // (c, 6, 3), (c, 3)
  std::vector<V> Hw_, Lw_, Yw_, ehw_, isqw_;  // (m,m) (m,m) (6,m) (m) (m)
  V LS_[36], g_[6], Sg_[6], denom_;
  // certificate
  std::vector<V> xb_, xc_, best_x_, def_, def_ok_;
  V lo_, hi_, y_hi_[6];
  // the multipliers of the JVP: those of the iterate with the least dual residual plus gap
  std::vector<V> ls_g_, ll_g_;
  V y_g_[6], merit_g_;

  bool Normalize(int l, const ContactInput& in, const ContactConfig& cfg);
  void A(const V* x, V* out) const;
  void AT(const V* y, V* out) const;
  void G(const V* x, V* gs, V* gl) const;
  void GT(const V* ls, const V* ll, V* out) const;
  V PrimalMargin(const V* xn_forces) const;
  V BalancedPoint(const V* x, V* out);
  void Deficits(const V* y, V* d) const;
  V DualBound(const V* y, const V* ll, const V* d) const;
  V RepairedDualBound(const V* y, const V* ll, V* yt);
  void MultipliersOf(const V* ls, const V* ll, V* y) const;
  void ApplyF(int i, const V* r, V* out) const;
  void ApplyFT(int i, const V* r, V* out) const;
  void Factor();
  void SolveKkt(const V* rhs, const V* ry, V* dx, V* dy) const;
  void Minv2(const V* qs, const V* ql, V* os, V* ol) const;
  void Newton(const V* ry, M refine, V* dx, V* dy, V* dzs, V* dzl, V* dls, V* dll);
  V MaxStep(const V* ivl, const V* dvl, const V* dvs, bool primal) const;
  V Gap(const V* zs, const V* ls, const V* zl, const V* ll) const;
  void KeepMultipliers(M lanes, V gap);
  void DualResidual();
  void Finish(int l, int32_t st, bool usable, const ContactInput& in, ContactOutput& out) const;
  void Solve(const ContactConfig& cfg, const ContactInput* in, ContactOutput* out, int count);
};

ContactBlock::Lanes::Lanes(int c_, int m_, int n_, bool fmax_, int sides)
    : c(c_), m(m_), n(n_), p(sides), has_fmax(fmax_) {
  nx_ = 3 * c + m + 1;
  o_f_ = p * c;
  o_cap_ = o_f_ + (has_fmax ? c : 0);
  o_bu_ = o_cap_ + 1;
  o_bl_ = o_bu_ + m;
  o_tu_ = o_bl_ + m;
  o_tl_ = o_tu_ + n;
  nlp_ = o_tl_ + n;
  ns_ = p > 0 ? 0 : 3 * c;
  const V zero = Bc(0.0);
  Nn_.assign(3 * c, zero);
  T1_.assign(3 * c, zero);
  T2_.assign(3 * c, zero);
  Ac_.assign(18 * c, zero);
  Aw_.assign(6 * m, zero);
  sigw_.assign(m, Bc(1.0));
  isigw_.assign(m, Bc(1.0));
  K_.assign(n * m, zero);
  hlp_.assign(nlp_, zero);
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
                  &xc_, &best_x_, &bpd_})
    v->assign(nx_, zero);
  for (auto* v : {&z_s_, &l_s_, &rz_s_, &tmps_, &dza_s_, &dla_s_, &dz_s_, &dl_s_, &v_s_, &rc_s_,
                  &q_s_, &gs_, &gs2_, &zn_s_, &ln_s_, &vsq_s_})
    v->assign(ns_, zero);
  for (auto* v : {&z_l_, &l_l_, &rz_l_, &tmpl_, &dza_l_, &dla_l_, &dz_l_, &dl_l_, &d_l_, &iz_l_,
                  &il_l_, &rc_l_, &q_l_, &gl_, &gl2_, &zn_l_, &ln_l_, &vsq_l_})
    v->assign(nlp_, zero);
  nt_.assign(c, Nt{});
  blk_.assign(9 * c, zero);
  Y_.assign(18 * c, zero);
  eh_.assign(3 * c, zero);
  Hw_.assign(m * m, zero);
  Lw_.assign(m * m, zero);
  Yw_.assign(6 * m, zero);
  ehw_.assign(m, zero);
  isqw_.assign(m, Bc(1.0));
  def_.assign(c, zero);
  def_ok_.assign(c, zero);
  ls_g_.assign(ns_, zero);
  ll_g_.assign(nlp_, zero);
}

// -- normalization of lane l (normalize.normalize), one problem at a time

bool ContactBlock::Lanes::Normalize(int l, const ContactInput& in, const ContactConfig& cfg) {
  const double tiny_in = cfg.tiny_in;
  const std::vector<double>& P = in.P;
  double cen[3] = {0, 0, 0};
  for (int i = 0; i < c; ++i)
    for (int k = 0; k < 3; ++k) cen[k] += P[3 * i + k];
  for (int k = 0; k < 3; ++k) cen[k] /= c;
  double L2 = 0;
  for (int i = 0; i < c; ++i)
    for (int k = 0; k < 3; ++k) L2 += (P[3 * i + k] - cen[k]) * (P[3 * i + k] - cen[k]);
  L2 /= c;
  // A spread within the centroid's round-off (contacts at one point: P_i - c0 is then the
  // rounding of c0, ~eps |P|) is no spread: L = 1 and the moment arms exactly 0, as in exact
  // arithmetic (a length scale made of round-off turned the moment rows into noise and the
  // load scale W into 1e17 times the load).
  double pscale = 0;
  for (int k = 0; k < 3 * c; ++k) pscale = std::max(pscale, std::fabs(P[k]));
  const double lfloor = kSpreadRel * pscale;
  const bool spread = L2 > 1e3 * tiny_in && L2 > lfloor * lfloor;
  const double Lv = spread ? std::sqrt(L2) : 1.0;
  const double f[3] = {in.wext[0], in.wext[1], in.wext[2]};
  const double arm[3] = {in.ref[0] - cen[0], in.ref[1] - cen[1], in.ref[2] - cen[2]};
  const double tau[3] = {in.wext[3] + arm[1] * f[2] - arm[2] * f[1],
                         in.wext[4] + arm[2] * f[0] - arm[0] * f[2],
                         in.wext[5] + arm[0] * f[1] - arm[1] * f[0]};
  double wsq = 0;
  for (int k = 0; k < 3; ++k) wsq += f[k] * f[k] + (tau[k] / Lv) * (tau[k] / Lv);
  const double Wv0 = wsq > 0 ? std::sqrt(wsq) : 0.0;
  const double Wv = Wv0 > 1e3 * tiny_in ? Wv0 : 1.0;
  W_[l] = Wv;
  bool ok = std::isfinite(Wv) && std::isfinite(Lv);
  auto put = [&ok, l](V* a, size_t k, double v) {
    ok &= std::isfinite(v);
    At(a, k, l) = v;
  };
  for (int k = 0; k < 3; ++k) {
    put(b_, k, -f[k] / Wv);
    put(b_, 3 + k, -tau[k] / (Wv * Lv));
  }
  double as[6] = {0, 0, 0, 0, 0, 0};
  for (int i = 0; i < c; ++i) {
    const double* nr = &in.N[3 * i];
    const double inv =
        1.0 / std::sqrt(std::max(nr[0] * nr[0] + nr[1] * nr[1] + nr[2] * nr[2], tiny_in));
    const double nn[3] = {nr[0] * inv, nr[1] * inv, nr[2] * inv};
    // tangent_basis: t1 = normalize(a x n), a = e_z unless |n_z| > 0.9 (then e_x); t2 = n x t1
    const bool use_x = std::fabs(nn[2]) > 0.9;
    double t1[3] = {use_x ? 0.0 : -nn[1], use_x ? -nn[2] : nn[0], use_x ? nn[1] : 0.0};
    const double ti =
        1.0 / std::sqrt(std::max(t1[0] * t1[0] + t1[1] * t1[1] + t1[2] * t1[2], 1e-12));
    for (double& t : t1) t *= ti;
    const double t2[3] = {nn[1] * t1[2] - nn[2] * t1[1], nn[2] * t1[0] - nn[0] * t1[2],
                          nn[0] * t1[1] - nn[1] * t1[0]};
    for (int k = 0; k < 3; ++k) {
      At(Nn_.data(), 3 * i + k, l) = nn[k];
      At(T1_.data(), 3 * i + k, l) = t1[k];
      At(T2_.data(), 3 * i + k, l) = t2[k];
    }
    const double q[3] = {spread ? (P[3 * i] - cen[0]) / Lv : 0.0,
                         spread ? (P[3 * i + 1] - cen[1]) / Lv : 0.0,
                         spread ? (P[3 * i + 2] - cen[2]) / Lv : 0.0};
    const double mu = in.mu[i];
    const double cols[3][3] = {{nn[0], nn[1], nn[2]},
                               {mu * t1[0], mu * t1[1], mu * t1[2]},
                               {mu * t2[0], mu * t2[1], mu * t2[2]}};
    for (int j = 0; j < 3; ++j) {
      const double* v = cols[j];
      const double tq[3] = {q[1] * v[2] - q[2] * v[1], q[2] * v[0] - q[0] * v[2],
                            q[0] * v[1] - q[1] * v[0]};
      for (int r = 0; r < 3; ++r) {
        put(Ac_.data(), 18 * i + r * 3 + j, v[r]);
        put(Ac_.data(), 18 * i + (3 + r) * 3 + j, tq[r]);
      }
    }
    for (int r = 0; r < 6; ++r) as[r] += At(Ac_.data(), 18 * i + r * 3, l);
    if (has_fmax) put(hlp_.data(), o_f_ + i, in.fmax[i] / Wv);
  }
  for (int r = 0; r < 6; ++r) At(a_s_, r, l) = as[r];
  At(hlp_.data(), o_cap_, l) = 1.0;
  if (m > 0) {
    std::vector<double> sig(m);
    HalfWidth(in.wlo, in.whi, tiny_in, sig.data());
    const std::vector<double>& Gg = in.Gg;
    for (int k = 0; k < m; ++k) {
      const double gf[3] = {Gg[k], Gg[m + k], Gg[2 * m + k]};
      const double tq[3] = {arm[1] * gf[2] - arm[2] * gf[1], arm[2] * gf[0] - arm[0] * gf[2],
                            arm[0] * gf[1] - arm[1] * gf[0]};
      for (int r = 0; r < 3; ++r) {
        put(Aw_.data(), r * m + k, gf[r]);
        put(Aw_.data(), (3 + r) * m + k, (Gg[(3 + r) * m + k] + tq[r]) / Lv);
      }
      put(sigw_.data(), k, sig[k] / Wv);
      put(hlp_.data(), o_bu_ + k, in.whi[k] / sig[k]);
      put(hlp_.data(), o_bl_ + k, -in.wlo[k] / sig[k]);
    }
    if (n > 0) {
      std::vector<double> sgt(n);
      HalfWidth(in.tlo, in.thi, tiny_in, sgt.data());
      for (int j = 0; j < n; ++j) {
        for (int k = 0; k < m; ++k) put(K_.data(), j * m + k, in.JT[j * m + k] * (Wv / sgt[j]));
        put(hlp_.data(), o_tu_ + j, (in.thi[j] - in.toff[j]) / sgt[j]);
        put(hlp_.data(), o_tl_ + j, (in.toff[j] - in.tlo[j]) / sgt[j]);
      }
    }
  }
  return ok;
}

// -- the linear maps (cones.py, _Maps): x = (xi, u1, u2 per contact | w_hat | s)

void ContactBlock::Lanes::A(const V* x, V* out) const {
  const V s = x[nx_ - 1];
  for (int r = 0; r < 6; ++r) out[r] = a_s_[r] * s;
  for (int i = 0; i < c; ++i) {
    const V* Ai = &Ac_[18 * i];
    const V* xi = x + 3 * i;
    for (int r = 0; r < 6; ++r)
      out[r] += Ai[r * 3] * xi[0] + Ai[r * 3 + 1] * xi[1] + Ai[r * 3 + 2] * xi[2];
  }
  const V* w = x + 3 * c;
  for (int r = 0; r < 6; ++r) {
    V acc = Bc(0.0);
    for (int k = 0; k < m; ++k) acc += Aw_[r * m + k] * w[k];
    out[r] += acc;
  }
}

void ContactBlock::Lanes::AT(const V* y, V* out) const {
  for (int i = 0; i < c; ++i) {
    const V* Ai = &Ac_[18 * i];
    for (int j = 0; j < 3; ++j) {
      V acc = Bc(0.0);
      for (int r = 0; r < 6; ++r) acc += Ai[r * 3 + j] * y[r];
      out[3 * i + j] = acc;
    }
  }
  for (int k = 0; k < m; ++k) {
    V acc = Bc(0.0);
    for (int r = 0; r < 6; ++r) acc += Aw_[r * m + k] * y[r];
    out[3 * c + k] = acc;
  }
  V acc = Bc(0.0);
  for (int r = 0; r < 6; ++r) acc += a_s_[r] * y[r];
  out[nx_ - 1] = acc;
}

// G x, the linear part of the cone rows (z = h - G x): Lorentz rows (-xi, -u1, -u2), pyramid
// faces -cp xi + cj u1 + sj u2, fmax xi + 2 s, cap s, box +-w/sigma + s, torques +-K w + s.
void ContactBlock::Lanes::G(const V* x, V* gs, V* gl) const {
  const V s = x[nx_ - 1];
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
  const V* w = x + 3 * c;
  for (int k = 0; k < m; ++k) {
    const V ws = w[k] * isigw_[k];
    gl[o_bu_ + k] = ws + s;
    gl[o_bl_ + k] = -ws + s;
  }
  for (int j = 0; j < n; ++j) {
    V kw = Bc(0.0);
    for (int k = 0; k < m; ++k) kw += K_[j * m + k] * w[k];
    gl[o_tu_ + j] = kw + s;
    gl[o_tl_ + j] = -kw + s;
  }
}

void ContactBlock::Lanes::GT(const V* ls, const V* ll, V* out) const {
  if (p == 0) {
    for (int k = 0; k < 3 * c; ++k) out[k] = -ls[k];
  } else {
    for (int i = 0; i < c; ++i) {
      V a0 = Bc(0.0), a1 = Bc(0.0), a2 = Bc(0.0);
      for (int j = 0; j < p; ++j) {
        const V l = ll[i * p + j];
        a0 += l;
        a1 += cj_[j] * l;
        a2 += sj_[j] * l;
      }
      out[3 * i] = -cp_ * a0;
      out[3 * i + 1] = a1;
      out[3 * i + 2] = a2;
    }
  }
  V s = ll[o_cap_];
  if (has_fmax)
    for (int i = 0; i < c; ++i) {
      out[3 * i] += ll[o_f_ + i];
      s += 2.0 * ll[o_f_ + i];
    }
  for (int k = 0; k < m; ++k) {
    const V bu = ll[o_bu_ + k], bl = ll[o_bl_ + k];
    out[3 * c + k] = (bu - bl) * isigw_[k];
    s += bu + bl;
  }
  for (int j = 0; j < n; ++j) {
    const V tu = ll[o_tu_ + j], tl = ll[o_tl_ + j];
    for (int k = 0; k < m; ++k) out[3 * c + k] += K_[j * m + k] * (tu - tl);
    s += tu + tl;
  }
  out[nx_ - 1] = s;
}

// -- the certificate (certificate.py)

// The largest s that fixed forces allow; x holds x_n (not xi) in the contacts' first slots.
V ContactBlock::Lanes::PrimalMargin(const V* x) const {
  V s = Bc(1.0);
  for (int i = 0; i < c; ++i) {
    const V xn = x[3 * i], u1 = x[3 * i + 1], u2 = x[3 * i + 2];
    if (p == 0) {
      s = Min(s, xn - Norm2(u1, u2));
    } else {
      for (int j = 0; j < p; ++j) s = Min(s, (cp_ * xn - cj_[j] * u1 - sj_[j] * u2) / cp_);
    }
    if (has_fmax) s = Min(s, hlp_[o_f_ + i] - xn);
  }
  const V* w = x + 3 * c;
  for (int k = 0; k < m; ++k) {
    const V ws = w[k] * isigw_[k];
    s = Min(s, Min(hlp_[o_bu_ + k] - ws, hlp_[o_bl_ + k] + ws));
  }
  for (int j = 0; j < n; ++j) {
    V kw = Bc(0.0);
    for (int k = 0; k < m; ++k) kw += K_[j * m + k] * w[k];
    s = Min(s, Min(hlp_[o_tu_ + j] - kw, hlp_[o_tl_ + j] + kw));
  }
  return s;
}

// The forces of x corrected to balance the load exactly (least-norm correction through
// A_b A_b'), with s the margin they attain; returns that margin (a feasible point's value).
V ContactBlock::Lanes::BalancedPoint(const V* x, V* out) {
  V r[6];
  A(x, r);
  for (int k = 0; k < 6; ++k) r[k] = b_[k] - r[k];
  CholSolve(L0_, 6, r);
  V* dx = bpd_.data();
  AT(r, dx);
  const V s = x[nx_ - 1];
  for (int i = 0; i < c; ++i) {
    out[3 * i] = x[3 * i] + s + dx[3 * i];
    out[3 * i + 1] = x[3 * i + 1] + dx[3 * i + 1];
    out[3 * i + 2] = x[3 * i + 2] + dx[3 * i + 2];
  }
  for (int k = 0; k < m; ++k) out[3 * c + k] = x[3 * c + k] + dx[3 * c + k];
  const V lo = PrimalMargin(out);
  for (int i = 0; i < c; ++i) out[3 * i] -= lo;
  out[nx_ - 1] = lo;
  // The point proves its margin only if its forces do balance the load: checked, not assumed
  // (forces grown to many times the load, or a direction the correction cannot reach, leave
  // a residual beyond round-off).
  A(out, r);
  V res = Bc(0.0), bmax = Bc(0.0);
  for (int k = 0; k < 6; ++k) {
    res = Max(res, Abs(r[k] - b_[k]));
    bmax = Max(bmax, Abs(b_[k]));
  }
  const M ok = Finite(lo) & (res <= kBalanceTol * (1.0 + bmax));
  return Sel(ok, lo, Bc(-kInf));
}

// How far each contact's A_i' y lies outside the dual cone (<= 0: inside).
void ContactBlock::Lanes::Deficits(const V* y, V* d) const {
  for (int i = 0; i < c; ++i) {
    const V* Ai = &Ac_[18 * i];
    V a[3];
    for (int j = 0; j < 3; ++j) {
      V acc = Bc(0.0);
      for (int r = 0; r < 6; ++r) acc += Ai[r * 3 + j] * y[r];
      a[j] = acc;
    }
    V need;
    if (p == 0) {
      need = Norm2(a[1], a[2]);
    } else {  // the largest projection of -(a1, a2) on the pyramid's edges
      need = Bc(-kInf);
      for (int k = 0; k < p; ++k) need = Max(need, -(ce_[k] * a[1] + se_[k] * a[2]));
    }
    d[i] = need - a[0];
  }
}

// Weak duality: the dual point completed from y (contact_socp.h), b'y + h'lam; +inf where no
// completion exists.
V ContactBlock::Lanes::DualBound(const V* y, const V* ll, const V* d) const {
  V num = Bc(0.0), used = Bc(0.0);
  M ok = kAll;
  for (int r = 0; r < 6; ++r) {
    num += b_[r] * y[r];
    used += a_s_[r] * y[r];
  }
  if (has_fmax) {
    for (int i = 0; i < c; ++i) {
      const V lf = Max(d[i], Max(ll[o_f_ + i], Bc(0.0)));
      num += hlp_[o_f_ + i] * lf;
      used += 2.0 * lf;
    }
  } else {
    for (int i = 0; i < c; ++i) ok &= d[i] <= Bc(0.0);
  }
  for (int k = 0; k < m; ++k) {
    V awy = Bc(0.0);
    for (int r = 0; r < 6; ++r) awy += Aw_[r * m + k] * y[r];
    for (int j = 0; j < n; ++j)
      awy += K_[j * m + k] * (Max(ll[o_tu_ + j], Bc(0.0)) - Max(ll[o_tl_ + j], Bc(0.0)));
    const V v = -sigw_[k] * awy;
    const V bu = Max(v, Bc(0.0)), bl = Max(-v, Bc(0.0));
    num += hlp_[o_bu_ + k] * bu + hlp_[o_bl_ + k] * bl;
    used += bu + bl;
  }
  for (int j = 0; j < n; ++j) {
    const V tu = Max(ll[o_tu_ + j], Bc(0.0)), tl = Max(ll[o_tl_ + j], Bc(0.0));
    num += hlp_[o_tu_ + j] * tu + hlp_[o_tl_ + j] * tl;
    used += tu + tl;
  }
  const V bound = Sel(used > Bc(1.0), num / used, num + (1.0 - used));
  return Sel(ok & Finite(bound), bound, Bc(kInf));
}

// DualBound at the point nearest y on the segment from y_hi_ (whose deficits are def_ok_) to y
// where every deficit is <= 0; the point goes to yt.
V ContactBlock::Lanes::RepairedDualBound(const V* y, const V* ll, V* yt) {
  Deficits(y, def_.data());
  if (has_fmax) {
    std::copy(y, y + 6, yt);
    return DualBound(y, ll, def_.data());
  }
  V t = Bc(1.0);
  for (int i = 0; i < c; ++i) {
    const V cut = Min(Bc(1.0), Max(Bc(0.0), -def_ok_[i] / Max(def_[i] - def_ok_[i], Bc(kTiny))));
    t = Sel(def_[i] > Bc(0.0), Min(t, cut), t);
  }
  for (int r = 0; r < 6; ++r) yt[r] = y_hi_[r] + t * (y[r] - y_hi_[r]);
  Deficits(yt, def_.data());
  return DualBound(yt, ll, def_.data());
}

// The balance multipliers that fit the cone multipliers best (least squares through L0).
void ContactBlock::Lanes::MultipliersOf(const V* ls, const V* ll, V* y) const {
  V rhs[6];
  for (V& v : rhs) v = Bc(0.0);
  for (int i = 0; i < c; ++i) {
    V t[3];
    if (p == 0) {
      t[0] = ls[3 * i];
      t[1] = ls[3 * i + 1];
      t[2] = ls[3 * i + 2];
    } else {
      V a0 = Bc(0.0), a1 = Bc(0.0), a2 = Bc(0.0);
      for (int j = 0; j < p; ++j) {
        const V l = ll[i * p + j];
        a0 += l;
        a1 += cj_[j] * l;
        a2 += sj_[j] * l;
      }
      t[0] = cp_ * a0;
      t[1] = -a1;
      t[2] = -a2;
    }
    if (has_fmax) t[0] -= ll[o_f_ + i];
    const V* Ai = &Ac_[18 * i];
    for (int r = 0; r < 6; ++r)
      rhs[r] += Ai[r * 3] * t[0] + Ai[r * 3 + 1] * t[1] + Ai[r * 3 + 2] * t[2];
  }
  for (int k = 0; k < m; ++k) {
    V tw = -(ll[o_bu_ + k] - ll[o_bl_ + k]) * isigw_[k];
    for (int j = 0; j < n; ++j) tw -= K_[j * m + k] * (ll[o_tu_ + j] - ll[o_tl_ + j]);
    for (int r = 0; r < 6; ++r) rhs[r] += Aw_[r * m + k] * tw;
  }
  CholSolve(L0_, 6, rhs);
  std::copy(rhs, rhs + 6, y);
}

// -- the Newton system (kernels.py, _factor and _solve)

// Contact i's whitening F (F'F = H_i^-1) and its transpose. blk: exact with fmax: g (3), beta;
// pyramid: the 3x3 Cholesky factor of H_i.
inline __attribute__((always_inline)) void ContactBlock::Lanes::ApplyF(int i, const V* r,
                                                                      V* out) const {
  const V* blk = &blk_[9 * i];
  if (p == 0) {
    SocW(nt_[i], r, false, out);
    if (has_fmax) {
      const V k = blk[3] * (blk[0] * out[0] + blk[1] * out[1] + blk[2] * out[2]);
      for (int j = 0; j < 3; ++j) out[j] -= k * blk[j];
    }
  } else {
    for (int j = 0; j < 3; ++j) out[j] = r[j];
    Fwd(blk, 3, out);
  }
}

inline __attribute__((always_inline)) void ContactBlock::Lanes::ApplyFT(int i, const V* r,
                                                                       V* out) const {
  const V* blk = &blk_[9 * i];
  if (p == 0) {
    V t[3] = {r[0], r[1], r[2]};
    if (has_fmax) {
      const V k = blk[3] * (blk[0] * r[0] + blk[1] * r[1] + blk[2] * r[2]);
      for (int j = 0; j < 3; ++j) t[j] -= k * blk[j];
    }
    SocW(nt_[i], t, false, out);
  } else {
    for (int j = 0; j < 3; ++j) out[j] = r[j];
    Bwd(blk, 3, out);
  }
}

void ContactBlock::Lanes::Factor() {
  V S[36], v[6];
  for (V& e : S) e = Bc(0.0);
  for (V& e : v) e = Bc(0.0);
  V a = d_l_[o_cap_];
  for (int i = 0; i < c; ++i) {
    const V df = has_fmax ? d_l_[o_f_ + i] : Bc(0.0);
    V* blk = &blk_[9 * i];
    V* eh = &eh_[3 * i];
    eh[0] = eh[1] = eh[2] = Bc(0.0);
    if (p == 0) {
      if (has_fmax) {  // H = W^-2 + df e0 e0': F = (I - beta g g') W, g = W e0
        const V e0[3] = {Bc(1.0), Bc(0.0), Bc(0.0)};
        SocW(nt_[i], e0, false, blk);
        const V gg = blk[0] * blk[0] + blk[1] * blk[1] + blk[2] * blk[2];
        blk[3] = (1.0 - 1.0 / Sqrt(1.0 + df * gg)) / Max(gg, Bc(kTiny));
        for (int j = 0; j < 3; ++j) eh[j] = 2.0 * df * blk[j] * (1.0 - blk[3] * gg);
        a += 4.0 * df / (1.0 + df * gg);
      }
    } else {  // H = sum_j d_j g_j g_j' (+ df e0 e0'), g_j = (-cp, cj, sj): Cholesky
      const V* dp = &d_l_[i * p];
      V sd = Bc(0.0), sdc = sd, sds = sd, scc = sd, scs = sd, sss = sd;
      for (int j = 0; j < p; ++j) {
        sd += dp[j];
        sdc += dp[j] * cj_[j];
        sds += dp[j] * sj_[j];
        scc += dp[j] * cj_[j] * cj_[j];
        scs += dp[j] * cj_[j] * sj_[j];
        sss += dp[j] * sj_[j] * sj_[j];
      }
      const V D[9] = {cp_ * cp_ * sd + df, -cp_ * sdc, -cp_ * sds, -cp_ * sdc, scc, scs,
                      -cp_ * sds, scs, sss};
      const V dmax = Max(D[0], Max(D[4], D[8]));
      Chol(D, 3, kFloorRel * dmax + kTiny, blk);
      if (has_fmax) {
        eh[0] = 2.0 * df;
        Fwd(blk, 3, eh);
        a += 4.0 * df - (eh[0] * eh[0] + eh[1] * eh[1] + eh[2] * eh[2]);
      }
    }
    const V* Ai = &Ac_[18 * i];
    V* Yi = &Y_[18 * i];
    for (int r = 0; r < 6; ++r) ApplyF(i, Ai + 3 * r, Yi + 3 * r);
    for (int r = 0; r < 6; ++r) {
      const V* yr = Yi + 3 * r;
      for (int q = r; q < 6; ++q) {
        const V* yq = Yi + 3 * q;
        S[r * 6 + q] += yr[0] * yq[0] + yr[1] * yq[1] + yr[2] * yq[2];
      }
      v[r] += yr[0] * eh[0] + yr[1] * eh[1] + yr[2] * eh[2];
    }
  }
  if (m > 0) {
    if (n > 0) {  // H_w = diag(d_box) + K' diag(d_t) K: Cholesky
      for (int k = 0; k < m; ++k) {
        for (int l = k; l < m; ++l) {
          V acc = Bc(0.0);
          for (int j = 0; j < n; ++j)
            acc += K_[j * m + k] * (d_l_[o_tu_ + j] + d_l_[o_tl_ + j]) * K_[j * m + l];
          Hw_[k * m + l] = Hw_[l * m + k] = acc;
        }
        const V sg = sigw_[k];
        Hw_[k * m + k] += (d_l_[o_bu_ + k] + d_l_[o_bl_ + k]) / (sg * sg);
        V e = (d_l_[o_bu_ + k] - d_l_[o_bl_ + k]) / sg;
        for (int j = 0; j < n; ++j) e += K_[j * m + k] * (d_l_[o_tu_ + j] - d_l_[o_tl_ + j]);
        ehw_[k] = e;
      }
      Chol(Hw_.data(), m, kFloorRel * MaxDiag(Hw_.data(), m) + kTiny, Lw_.data());
      for (int r = 0; r < 6; ++r) {
        std::copy(&Aw_[r * m], &Aw_[r * m] + m, &Yw_[r * m]);
        Fwd(Lw_.data(), m, &Yw_[r * m]);
      }
      Fwd(Lw_.data(), m, ehw_.data());
      V e2 = Bc(0.0);
      for (int k = 0; k < m; ++k) {
        a += d_l_[o_bu_ + k] + d_l_[o_bl_ + k];
        e2 += ehw_[k] * ehw_[k];
      }
      for (int j = 0; j < n; ++j) a += d_l_[o_tu_ + j] + d_l_[o_tl_ + j];
      a -= e2;
    } else {  // diagonal
      for (int k = 0; k < m; ++k) {
        const V dbu = d_l_[o_bu_ + k], dbl = d_l_[o_bl_ + k], isg = isigw_[k];
        const V isq = 1.0 / Sqrt(Max((dbu + dbl) * (isg * isg), Bc(kTiny)));
        isqw_[k] = isq;
        for (int r = 0; r < 6; ++r) Yw_[r * m + k] = Aw_[r * m + k] * isq;
        ehw_[k] = (dbu - dbl) * isg * isq;
        a += 4.0 * dbu * dbl / Max(dbu + dbl, Bc(kTiny));  // no cancellation
      }
    }
    for (int r = 0; r < 6; ++r) {
      for (int q = r; q < 6; ++q) {
        V acc = Bc(0.0);
        for (int k = 0; k < m; ++k) acc += Yw_[r * m + k] * Yw_[q * m + k];
        S[r * 6 + q] += acc;
      }
      V acc = Bc(0.0);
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
  V gs = Bc(0.0);
  for (int r = 0; r < 6; ++r) gs += g_[r] * Sg_[r];
  denom_ = Max(a + gs, Bc(kTiny));
}

// [H A'; A 0] (dx, dy) = (rhs, ry) with the factors of Factor(): with t = F r_b,
// a ds + g'dy = rho_s and g ds - S dy = rho_y, then dx_b = F'(t - Y dy - eh ds).
void ContactBlock::Lanes::SolveKkt(const V* rhs, const V* ry, V* dx, V* dy) const {
  V rho_y[6], rho_s = rhs[nx_ - 1];
  std::copy(ry, ry + 6, rho_y);
  for (int i = 0; i < c; ++i) {
    V* t = dx + 3 * i;
    ApplyF(i, rhs + 3 * i, t);
    const V* Yi = &Y_[18 * i];
    for (int r = 0; r < 6; ++r)
      rho_y[r] -= Yi[3 * r] * t[0] + Yi[3 * r + 1] * t[1] + Yi[3 * r + 2] * t[2];
    const V* eh = &eh_[3 * i];
    rho_s -= eh[0] * t[0] + eh[1] * t[1] + eh[2] * t[2];
  }
  V* tw = dx + 3 * c;
  if (m > 0) {
    if (n > 0) {
      std::copy(rhs + 3 * c, rhs + 3 * c + m, tw);
      Fwd(Lw_.data(), m, tw);
    } else {
      for (int k = 0; k < m; ++k) tw[k] = rhs[3 * c + k] * isqw_[k];
    }
    for (int r = 0; r < 6; ++r) {
      V acc = Bc(0.0);
      for (int k = 0; k < m; ++k) acc += Yw_[r * m + k] * tw[k];
      rho_y[r] -= acc;
    }
    for (int k = 0; k < m; ++k) rho_s -= ehw_[k] * tw[k];
  }
  V Sr[6];
  std::copy(rho_y, rho_y + 6, Sr);
  CholSolve(LS_, 6, Sr);
  V gsr = Bc(0.0);
  for (int r = 0; r < 6; ++r) gsr += g_[r] * Sr[r];
  const V ds = (rho_s + gsr) / denom_;
  for (int r = 0; r < 6; ++r) dy[r] = Sg_[r] * ds - Sr[r];
  for (int i = 0; i < c; ++i) {
    const V* Yi = &Y_[18 * i];
    const V* eh = &eh_[3 * i];
    V wt[3];
    for (int j = 0; j < 3; ++j) {
      V acc = dx[3 * i + j] - eh[j] * ds;
      for (int r = 0; r < 6; ++r) acc -= Yi[3 * r + j] * dy[r];
      wt[j] = acc;
    }
    ApplyFT(i, wt, dx + 3 * i);
  }
  if (m > 0) {
    for (int k = 0; k < m; ++k) {
      V acc = tw[k] - ehw_[k] * ds;
      for (int r = 0; r < 6; ++r) acc -= Yw_[r * m + k] * dy[r];
      tw[k] = acc;
    }
    if (n > 0) {
      Bwd(Lw_.data(), m, tw);
    } else {
      for (int k = 0; k < m; ++k) tw[k] *= isqw_[k];
    }
  }
  dx[nx_ - 1] = ds;
}

void ContactBlock::Lanes::Minv2(const V* qs, const V* ql, V* os, V* ol) const {
  for (int k = 0; k < nlp_; ++k) ol[k] = d_l_[k] * ql[k];
  if (p == 0)
    for (int i = 0; i < c; ++i) {  // (W^-2 formed explicitly loses digits near the end)
      SocW(nt_[i], qs + 3 * i, true, os + 3 * i);
      SocW(nt_[i], os + 3 * i, true, os + 3 * i);
    }
}

// One Newton direction for the complementarity right-hand side rc_s_, rc_l_ (kernels.py's
// `newton`), with one round of iterative refinement in the lanes of `refine`.
void ContactBlock::Lanes::Newton(const V* ry, M refine, V* dx, V* dy, V* dzs, V* dzl, V* dls,
                                 V* dll) {
  // q = rz + W (v \ rc)
  // (orthant rows: W = sqrt(z / l), v = sqrt(z l), so W (v \ rc) = rc / l)
  for (int k = 0; k < nlp_; ++k) q_l_[k] = rz_l_[k] + rc_l_[k] * il_l_[k];
  if (p == 0)
    for (int i = 0; i < c; ++i) {
      V u[3];
      JordanDiv(&v_s_[3 * i], &rc_s_[3 * i], u);
      SocW(nt_[i], u, false, u);
      for (int j = 0; j < 3; ++j) q_s_[3 * i + j] = rz_s_[3 * i + j] + u[j];
    }
  Minv2(q_s_.data(), q_l_.data(), tmps_.data(), tmpl_.data());
  GT(tmps_.data(), tmpl_.data(), rhs_.data());
  for (int k = 0; k < nx_; ++k) rhs_[k] = -rx_[k] - rhs_[k];
  V nry[6];
  for (int r = 0; r < 6; ++r) nry[r] = -ry[r];
  SolveKkt(rhs_.data(), nry, dx, dy);
  if (Any(refine)) {  // iterative refinement on the reduced KKT system
    G(dx, gs_.data(), gl_.data());
    Minv2(gs_.data(), gl_.data(), tmps_.data(), tmpl_.data());
    GT(tmps_.data(), tmpl_.data(), hx_.data());
    AT(dy, tmpx2_.data());
    for (int k = 0; k < nx_; ++k) r1_[k] = rhs_[k] - (hx_[k] + tmpx2_[k]);
    V ax[6], r2[6], ddy[6];
    A(dx, ax);
    for (int r = 0; r < 6; ++r) r2[r] = nry[r] - ax[r];
    SolveKkt(r1_.data(), r2, ddx_.data(), ddy);
    for (int k = 0; k < nx_; ++k) dx[k] = Sel(refine, dx[k] + ddx_[k], dx[k]);
    for (int r = 0; r < 6; ++r) dy[r] = Sel(refine, dy[r] + ddy[r], dy[r]);
  }
  G(dx, gs_.data(), gl_.data());
  for (int k = 0; k < ns_; ++k) gs2_[k] = gs_[k] + q_s_[k];
  for (int k = 0; k < nlp_; ++k) gl2_[k] = gl_[k] + q_l_[k];
  Minv2(gs2_.data(), gl2_.data(), dls, dll);
  for (int k = 0; k < ns_; ++k) dzs[k] = -rz_s_[k] - gs_[k];
  for (int k = 0; k < nlp_; ++k) dzl[k] = -rz_l_[k] - gl_[k];
}

// The largest step along the primal (z) or dual (lam) direction (ivl: the reciprocals of
// the orthant part, 1/z or 1/lam); Lorentz cones in the scaled space, where both are at v.
// The inverse of the step is the largest of the rows' -d/v (one division in all).
V ContactBlock::Lanes::MaxStep(const V* ivl, const V* dvl, const V* dvs, bool primal) const {
  V t = Bc(0.0);
  for (int k = 0; k < nlp_; ++k) t = Max(t, -dvl[k] * ivl[k]);
  if (p == 0)
    for (int i = 0; i < c; ++i) {
      V d[3];
      SocW(nt_[i], dvs + 3 * i, primal, d);
      t = Max(t, SocStepInverse(nt_[i], d));
    }
  return Sel(t > Bc(0.0), 1.0 / t, Bc(kInf));
}

V ContactBlock::Lanes::Gap(const V* zs, const V* ls, const V* zl, const V* ll) const {
  V g = Bc(0.0);
  for (int k = 0; k < nlp_; ++k) g += zl[k] * ll[k];
  if (p == 0)
    for (int k = 0; k < 3 * c; ++k) g += zs[k] * ls[k];
  return g;
}

// The multipliers that the JVP rule reads (kernels.lagrangian) must be those of the optimum,
// and the iterate's drift from them once the gap is far below sqrt(eps): the Newton
// directions lose accuracy there and the dual residual grows from round-off (measured on
// tests/test_contact_native.py's torque-rows problem: 1e-13 at a gap of 1e-3, 7e-6 at 4e-11,
// and the last step, at a gap of 8e-12, moved a max_normal_force multiplier by 0.2%, as did
// the derivative). So the iterate with the least dual residual plus gap is kept, in the lanes
// `lanes`: rx_ holds its dual residual, `gap` its duality gap.
void ContactBlock::Lanes::KeepMultipliers(M lanes, V gap) {
  V r = Bc(0.0);
  for (int k = 0; k < nx_; ++k) r = Max(r, Abs(rx_[k]));
  const V merit = r + gap;
  const M take = lanes & (merit < merit_g_);
  merit_g_ = Sel(take, merit, merit_g_);
  for (int k = 0; k < 6; ++k) y_g_[k] = Sel(take, y_[k], y_g_[k]);
  for (int k = 0; k < ns_; ++k) ls_g_[k] = Sel(take, l_s_[k], ls_g_[k]);
  for (int k = 0; k < nlp_; ++k) ll_g_[k] = Sel(take, l_l_[k], ll_g_[k]);
}

// The dual residual rx_ = A'y + G'lam + c of the iterate.
void ContactBlock::Lanes::DualResidual() {
  AT(y_, rx_.data());
  GT(l_s_.data(), l_l_.data(), tmpx_.data());
  for (int k = 0; k < nx_; ++k) rx_[k] += tmpx_[k];
  rx_[nx_ - 1] -= 1.0;
}

// Lane l's answer (the best balanced point best_x_, y_, the multipliers); none where the
// lane has none (usable false) or it is not finite.
void ContactBlock::Lanes::Finish(int l, int32_t st, bool usable, const ContactInput& in,
                                 ContactOutput& out) const {
  out.status = st;
  for (auto* v : {&out.forces, &out.wrenches, &out.x_out, &out.y_out, &out.lam_cone,
                  &out.lam_rows})
    std::fill(v->begin(), v->end(), 0.0);
  if (!usable) {
    out.s = kNoMargin;
    return;
  }
  const double lo = At(&lo_, 0, l), W = W_[l];
  const V* bx = best_x_.data();
  out.s = lo;
  for (int i = 0; i < c; ++i) {
    const double x0 = At(bx, 3 * i, l), x1 = At(bx, 3 * i + 1, l), x2 = At(bx, 3 * i + 2, l);
    out.x_out[i] = x0;
    out.x_out[c + i] = x1;
    out.x_out[2 * c + i] = x2;
    const double xn = x0 + lo;
    for (int k = 0; k < 3; ++k)
      out.forces[3 * i + k] =
          W * (xn * At(Nn_.data(), 3 * i + k, l) +
               in.mu[i] * (x1 * At(T1_.data(), 3 * i + k, l) + x2 * At(T2_.data(), 3 * i + k, l)));
  }
  for (int k = 0; k < m; ++k) {
    out.x_out[3 * c + k] = At(bx, 3 * c + k, l);
    out.wrenches[k] = W * At(bx, 3 * c + k, l);
  }
  out.x_out[nx_ - 1] = lo;
  for (int r = 0; r < 6; ++r) out.y_out[r] = At(y_g_, r, l);
  if (p == 0) {
    for (int i = 0; i < c; ++i)
      for (int j = 0; j < 3; ++j) out.lam_cone[j * c + i] = At(ls_g_.data(), 3 * i + j, l);
  } else {
    for (int i = 0; i < c; ++i)
      for (int j = 0; j < p; ++j) out.lam_cone[j * c + i] = At(ll_g_.data(), i * p + j, l);
  }
  const V* ll = ll_g_.data();
  if (has_fmax)
    for (int i = 0; i < c; ++i) out.lam_rows[i] = At(ll, o_f_ + i, l);
  out.lam_rows[c] = At(ll, o_cap_, l);
  for (int k = 0; k < m; ++k) {
    out.lam_rows[c + 1 + k] = At(ll, o_bu_ + k, l);
    out.lam_rows[c + 1 + m + k] = At(ll, o_bl_ + k, l);
  }
  for (int j = 0; j < n; ++j) {
    out.lam_rows[c + 1 + 2 * m + j] = At(ll, o_tu_ + j, l);
    out.lam_rows[c + 1 + 2 * m + n + j] = At(ll, o_tl_ + j, l);
  }
  bool finite = std::isfinite(out.s);
  for (const auto* v : {&out.forces, &out.wrenches, &out.x_out, &out.y_out, &out.lam_cone,
                        &out.lam_rows})
    finite = finite && AllFinite1(*v);
  if (!finite) Finish(l, kNumericalError, false, in, out);
}

void ContactBlock::Lanes::Solve(const ContactConfig& cfg, const ContactInput* in,
                                ContactOutput* out, int count) {
  const ContactInput* lane_in[kL];
  for (int l = 0; l < kL; ++l) lane_in[l] = &in[l < count ? l : 0];
  // Per lane: the status decided before the iterations (-1: none), whether it has an answer.
  int32_t early[kL];
  M usable = kAll;
  auto stop = [&](int l, int32_t st) {
    if (early[l] >= 0) return;
    early[l] = st;
    usable[l] = 0;
  };
  for (int l = 0; l < kL; ++l) {
    early[l] = -1;
    if (Invalid(*lane_in[l], c, m, n, has_fmax)) {
      stop(l, kInvalidInput);
    } else if (!Normalize(l, *lane_in[l], cfg)) {
      stop(l, kNumericalError);
    }
  }
  for (int k = 0; k < m; ++k) isigw_[k] = 1.0 / sigw_[k];
  const double tol = cfg.tol;

  // The least-norm balanced start: x_b = A_b' (A_b A_b')^-1 b, s = 0.
  V S0[36];
  for (V& e : S0) e = Bc(0.0);
  for (int i = 0; i < c; ++i) {
    const V* Ai = &Ac_[18 * i];
    for (int r = 0; r < 6; ++r)
      for (int q = r; q < 6; ++q)
        S0[r * 6 + q] += Ai[3 * r] * Ai[3 * q] + Ai[3 * r + 1] * Ai[3 * q + 1] +
                         Ai[3 * r + 2] * Ai[3 * q + 2];
  }
  for (int r = 0; r < 6; ++r)
    for (int q = r; q < 6; ++q) {
      V acc = Bc(0.0);
      for (int k = 0; k < m; ++k) acc += Aw_[r * m + k] * Aw_[q * m + k];
      S0[r * 6 + q] += acc;
      S0[q * 6 + r] = S0[r * 6 + q];
    }
  // A_b A_b' is singular where the contacts cannot span every wrench (all at one point or on
  // one line: the moment about that line): its zero pivots are dropped (a floored pivot's
  // 1 / floor turned round-off in that direction into corrections of 1e8 times the load,
  // whose own round-off then broke the balance of the returned forces).
  Chol(S0, 6, kFloorRel * MaxDiag(S0, 6) + kTiny, L0_, true);
  V yy[6];
  std::copy(b_, b_ + 6, yy);
  CholSolve(L0_, 6, yy);
  AT(yy, x_.data());
  x_[nx_ - 1] = Bc(0.0);
  V res[6], res_norm = Bc(0.0), bmax = Bc(0.0);
  A(x_.data(), res);
  for (int r = 0; r < 6; ++r) {
    res_norm = Max(res_norm, Abs(res[r] - b_[r]));
    bmax = Max(bmax, Abs(b_[r]));
  }
  const M balanced = res_norm <= 1e-8 * (1.0 + bmax);
  const M res_finite = Finite(res_norm);
  for (int l = 0; l < kL; ++l)
    if (!balanced[l]) stop(l, res_finite[l] ? kInfeasible : kNumericalError);
  // s0 one below the margin of these forces; xi = x_n - s0 keeps them.
  const V s0 = PrimalMargin(x_.data()) - 1.0;
  for (int i = 0; i < c; ++i) x_[3 * i] -= s0;
  x_[nx_ - 1] = s0;
  G(x_.data(), gs_.data(), gl_.data());
  for (int k = 0; k < nlp_; ++k) {
    z_l_[k] = hlp_[k] - gl_[k];
    l_l_[k] = Bc(1.0);
  }
  for (int i = 0; i < ns_ / 3; ++i) {
    for (int j = 0; j < 3; ++j) z_s_[3 * i + j] = -gs_[3 * i + j];
    l_s_[3 * i] = Bc(1.0);
    l_s_[3 * i + 1] = l_s_[3 * i + 2] = Bc(0.0);
  }
  for (int r = 0; r < 6; ++r) y_[r] = y_hi_[r] = Bc(0.0);
  lo_ = BalancedPoint(x_.data(), best_x_.data());
  hi_ = Bc(1.0);  // y = 0 (every multiplier zero but the cap's) proves s <= 1
  const M start_ok = Finite(s0) & AllFinite(x_) & AllFinite(z_l_) & AllFinite(z_s_) & Finite(lo_);
  for (int l = 0; l < kL; ++l)
    if (!start_ok[l]) stop(l, kNumericalError);
  M conv = hi_ - lo_ <= tol * (1.0 + Abs(lo_));
  M active = usable & Not(conv);
  merit_g_ = Bc(kInf);
  std::copy(y_, y_ + 6, y_g_);
  std::copy(l_s_.begin(), l_s_.end(), ls_g_.begin());
  std::copy(l_l_.begin(), l_l_.end(), ll_g_.begin());
  M bad = kNone;
  V stale = Bc(0.0);
  int32_t iters[kL] = {};
  const double nu = (p == 0 ? c : 0) + nlp_;
  const double near_gap = 100.0 * std::sqrt(kEps);
  const int ns = ns_;

  for (int it = 0; it < cfg.max_iterations && Any(active); ++it) {
    // residuals: rx = A'y + G'lam + c, ry = A x - b, rz = G x + z - h
    DualResidual();
    A(x_.data(), ry_);
    for (int r = 0; r < 6; ++r) ry_[r] -= b_[r];
    G(x_.data(), gs_.data(), gl_.data());
    for (int k = 0; k < nlp_; ++k) rz_l_[k] = gl_[k] + z_l_[k] - hlp_[k];
    for (int k = 0; k < ns; ++k) rz_s_[k] = gs_[k] + z_s_[k];
    // scalings
    for (int k = 0; k < nlp_; ++k) {
      const V iz = 1.0 / z_l_[k];
      iz_l_[k] = iz;
      il_l_[k] = 1.0 / l_l_[k];
      d_l_[k] = l_l_[k] * iz;
      vsq_l_[k] = z_l_[k] * l_l_[k];
    }
    for (int i = 0; i < ns / 3; ++i) {
      NtScaling(&z_s_[3 * i], &l_s_[3 * i], nt_[i]);
      SocW(nt_[i], &l_s_[3 * i], false, &v_s_[3 * i]);
      VBoost(&v_s_[3 * i], nt_[i]);
    }
    Factor();
    const V g = Gap(z_s_.data(), l_s_.data(), z_l_.data(), l_l_.data());
    KeepMultipliers(active, g);
    const V mu_c = g / nu;
    for (int i = 0; i < ns / 3; ++i) Jordan(&v_s_[3 * i], &v_s_[3 * i], &vsq_s_[3 * i]);
    // predictor
    for (int k = 0; k < nlp_; ++k) rc_l_[k] = -vsq_l_[k];
    for (int k = 0; k < ns; ++k) rc_s_[k] = -vsq_s_[k];
    const V s_now = x_[nx_ - 1];
    // iterative refinement where the Newton directions need it: near the end, and for the
    // corrector's direction only (the predictor's sets the centering and the corrector's
    // second-order term; refining it too changed no status in tools/contact_ab.sh's families
    // and cost 6% of the instructions)
    const M refine = active & (g <= kRefineGap * (1.0 + Abs(s_now)));
    Newton(ry_, kNone, dxa_.data(), dya_, dza_s_.data(), dza_l_.data(), dla_s_.data(),
           dla_l_.data());
    const V aa = Min(Bc(1.0), Min(MaxStep(iz_l_.data(), dza_l_.data(), dza_s_.data(), true),
                                  MaxStep(il_l_.data(), dla_l_.data(), dla_s_.data(), false)));
    for (int k = 0; k < nlp_; ++k) {
      zn_l_[k] = z_l_[k] + aa * dza_l_[k];
      ln_l_[k] = l_l_[k] + aa * dla_l_[k];
    }
    for (int k = 0; k < ns; ++k) {
      zn_s_[k] = z_s_[k] + aa * dza_s_[k];
      ln_s_[k] = l_s_[k] + aa * dla_s_[k];
    }
    const V ratio =
        Gap(zn_s_.data(), ln_s_.data(), zn_l_.data(), ln_l_.data()) / Max(g, Bc(kTiny));
    const V cl = Min(Bc(1.0), Max(Bc(0.0), ratio));
    const V smu = cl * cl * cl * mu_c;
    // corrector: rc = -v o v - (W^-1 dz_a) o (W dl_a) + sigma mu e
    for (int k = 0; k < nlp_; ++k) rc_l_[k] = -vsq_l_[k] - dza_l_[k] * dla_l_[k] + smu;
    for (int i = 0; i < ns / 3; ++i) {
      V u[3], w[3], cr[3];
      SocW(nt_[i], &dza_s_[3 * i], true, u);
      SocW(nt_[i], &dla_s_[3 * i], false, w);
      Jordan(u, w, cr);
      rc_s_[3 * i] = -vsq_s_[3 * i] - cr[0] + smu;
      rc_s_[3 * i + 1] = -vsq_s_[3 * i + 1] - cr[1];
      rc_s_[3 * i + 2] = -vsq_s_[3 * i + 2] - cr[2];
    }
    Newton(ry_, refine, dx_.data(), dy_, dz_s_.data(), dz_l_.data(), dl_s_.data(), dl_l_.data());
    const M near = g <= near_gap * (1.0 + Abs(s_now));
    const V frac = Sel(near, Bc(0.8), Bc(0.99));
    const V alpha =
        Min(Bc(1.0), frac * Min(MaxStep(iz_l_.data(), dz_l_.data(), dz_s_.data(), true),
                                MaxStep(il_l_.data(), dl_l_.data(), dl_s_.data(), false)));
    // the new iterate (kept only if finite)
    for (int k = 0; k < nx_; ++k) xn_[k] = x_[k] + alpha * dx_[k];
    V yn[6];
    for (int r = 0; r < 6; ++r) yn[r] = y_[r] + alpha * dy_[r];
    for (int k = 0; k < nlp_; ++k) {
      zn_l_[k] = z_l_[k] + alpha * dz_l_[k];
      ln_l_[k] = l_l_[k] + alpha * dl_l_[k];
    }
    for (int k = 0; k < ns; ++k) {
      zn_s_[k] = z_s_[k] + alpha * dz_s_[k];
      ln_s_[k] = l_s_[k] + alpha * dl_s_[k];
    }
    const V gnew = Gap(zn_s_.data(), ln_s_.data(), zn_l_.data(), ln_l_.data());
    const M fin = Finite(alpha) & Finite(gnew) & AllFinite(xn_) & AllFinite(yn, 6) &
                  AllFinite(zn_l_) & AllFinite(ln_l_) & AllFinite(zn_s_) & AllFinite(ln_s_);
    bad |= active & Not(fin);
    const M commit = active & fin;
    for (int l = 0; l < kL; ++l) iters[l] += commit[l] ? 1 : 0;
    // the certificate's candidates, near the end (they use the old x, y with the full steps)
    const M cert = commit & near;
    V new_lo = lo_, new_hi = hi_;
    if (Any(cert)) {
      V cand_lo = BalancedPoint(xn_.data(), xb_.data());
      for (const std::vector<V>* d : {&dxa_, &dx_}) {
        for (int k = 0; k < nx_; ++k) tmpx_[k] = x_[k] + (*d)[k];
        const V lc = BalancedPoint(tmpx_.data(), xc_.data());
        const M take = lc > cand_lo;
        cand_lo = Sel(take, lc, cand_lo);
        for (int k = 0; k < nx_; ++k) xb_[k] = Sel(take, xc_[k], xb_[k]);
      }
      const M up_lo = cert & (cand_lo > lo_);
      new_lo = Sel(up_lo, cand_lo, lo_);
      for (int k = 0; k < nx_; ++k) best_x_[k] = Sel(up_lo, xb_[k], best_x_[k]);
      Deficits(y_hi_, def_ok_.data());
      V cands[4][6];
      std::copy(yn, yn + 6, cands[0]);
      MultipliersOf(ln_s_.data(), ln_l_.data(), cands[1]);
      for (int r = 0; r < 6; ++r) {
        cands[2][r] = y_[r] + dya_[r];
        cands[3][r] = y_[r] + dy_[r];
      }
      V best_hi = Bc(kInf), best_y[6];
      for (V& e : best_y) e = Bc(0.0);
      for (auto& yc : cands) {
        V yt[6];
        const V u = RepairedDualBound(yc, ln_l_.data(), yt);
        const M take = u < best_hi;
        best_hi = Sel(take, u, best_hi);
        for (int r = 0; r < 6; ++r) best_y[r] = Sel(take, yt[r], best_y[r]);
      }
      const M up_hi = cert & (best_hi < hi_);
      new_hi = Sel(up_hi, best_hi, hi_);
      for (int r = 0; r < 6; ++r) y_hi_[r] = Sel(up_hi, best_y[r], y_hi_[r]);
    }
    const V gain = (hi_ - lo_) - (new_hi - new_lo);
    lo_ = new_lo;
    hi_ = new_hi;
    // commit the iterate in the lanes that took the step
    for (int k = 0; k < nx_; ++k) x_[k] = Sel(commit, xn_[k], x_[k]);
    for (int r = 0; r < 6; ++r) y_[r] = Sel(commit, yn[r], y_[r]);
    for (int k = 0; k < nlp_; ++k) {
      z_l_[k] = Sel(commit, zn_l_[k], z_l_[k]);
      l_l_[k] = Sel(commit, ln_l_[k], l_l_[k]);
    }
    for (int k = 0; k < ns; ++k) {
      z_s_[k] = Sel(commit, zn_s_[k], z_s_[k]);
      l_s_[k] = Sel(commit, ln_s_[k], l_s_[k]);
    }
    const V scale = 1.0 + Abs(lo_);
    const M conv_now = hi_ - lo_ <= tol * scale;
    conv = commit ? conv_now : conv;
    const M progress = gain > 0.1 * tol * scale;
    stale = Sel(commit, Sel(progress | Not(near), Bc(0.0), stale + 1.0), stale);
    const M stalled =
        (alpha < Bc(1e-3)) & (gnew <= 1e3 * tol * (1.0 + Abs(x_[nx_ - 1])));
    active = commit & Not(conv_now) & Not(stale >= Bc(kStaleIterations)) & Not(stalled);
  }
  // the last iterate's multipliers and balanced forces too
  DualResidual();
  KeepMultipliers(usable, Gap(z_s_.data(), l_s_.data(), z_l_.data(), l_l_.data()));
  const V lo_last = BalancedPoint(x_.data(), xb_.data());
  const M up = usable & (lo_last > lo_);
  lo_ = Sel(up, lo_last, lo_);
  for (int k = 0; k < nx_; ++k) best_x_[k] = Sel(up, xb_[k], best_x_[k]);
  conv = up ? (hi_ - lo_ <= tol * (1.0 + Abs(lo_))) : conv;
  for (int l = 0; l < count; ++l) {
    out[l].iterations = iters[l];
    int32_t st = early[l];
    if (st < 0) {
      st = conv[l] ? kConverged : kMaxIterations;
      if (bad[l] && !conv[l]) st = kNumericalError;
    }
    Finish(l, st, early[l] < 0, *lane_in[l], out[l]);
  }
}

// -- the block

ContactBlock::ContactBlock(int c_, int m_, int n_, bool fmax_, int sides)
    : c(c_), m(m_), n(n_), p(sides), has_fmax(fmax_),
      lanes_(new Lanes(c_, m_, n_, fmax_, sides)) {
  const int kc = p > 0 ? p : 3;
  for (ContactInput& e : in) {
    e.P.assign(3 * c, 0.0);
    e.N.assign(3 * c, 0.0);
    e.mu.assign(c, 0.0);
    e.wext.assign(6, 0.0);
    e.ref.assign(3, 0.0);
    e.fmax.assign(c, 0.0);
    e.Gg.assign(6 * m, 0.0);
    e.wlo.assign(m, 0.0);
    e.whi.assign(m, 0.0);
    e.JT.assign(n * m, 0.0);
    e.tlo.assign(n, 0.0);
    e.thi.assign(n, 0.0);
    e.toff.assign(n, 0.0);
  }
  for (ContactOutput& o : out) {
    o.forces.assign(3 * c, 0.0);
    o.wrenches.assign(m, 0.0);
    o.x_out.assign(3 * c + m + 1, 0.0);
    o.y_out.assign(6, 0.0);
    o.lam_cone.assign(kc * c, 0.0);
    o.lam_rows.assign(c + 1 + 2 * m + 2 * n, 0.0);
  }
}

ContactBlock::~ContactBlock() = default;

void ContactBlock::Solve(const ContactConfig& cfg, int count) {
  lanes_->Solve(cfg, in, out, std::max(1, std::min(count, kLanes)));
}

// -- the batch loop (contact_ffi.cc's handler runs it on each thread)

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
void SolveContactChunks(Chunks& chunks, int c, int m, int n, bool has_fmax,
                        const ContactConfig& cfg, const ContactIo<T>& io) {
  ContactBlock blk(c, m, n, has_fmax, cfg.sides);
  const int64_t kc = cfg.sides > 0 ? cfg.sides : 3;
  for (int64_t begin, end; chunks.Next(&begin, &end);)
  for (int64_t b0 = begin; b0 < end; b0 += kL) {
    const int count = static_cast<int>(std::min<int64_t>(kL, end - b0));
    for (int l = 0; l < count; ++l) {
      const int64_t b = b0 + l;
      ContactInput& w = blk.in[l];
      Load(io.pts, b, 3 * c, w.P);
      Load(io.nrm, b, 3 * c, w.N);
      Load(io.mu, b, c, w.mu);
      Load(io.wext, b, 6, w.wext);
      Load(io.ref, b, 3, w.ref);
      if (has_fmax) Load(io.fmax, b, c, w.fmax);
      Load(io.G, b, 6 * m, w.Gg);
      Load(io.wlo, b, m, w.wlo);
      Load(io.whi, b, m, w.whi);
      Load(io.JT, b, n * m, w.JT);
      Load(io.tlo, b, n, w.tlo);
      Load(io.thi, b, n, w.thi);
      Load(io.toff, b, n, w.toff);
    }
    blk.Solve(cfg, count);
    for (int l = 0; l < count; ++l) {
      const int64_t b = b0 + l;
      const ContactOutput& o = blk.out[l];
      io.s[b] = static_cast<T>(o.s);
      io.status[b] = o.status;
      io.iters[b] = o.iterations;
      Store(o.forces, b, 3 * c, io.forces);
      Store(o.wrenches, b, m, io.wrenches);
      Store(o.x_out, b, 3 * c + m + 1, io.x);
      Store(o.y_out, b, 6, io.y);
      Store(o.lam_cone, b, kc * c, io.lam_cone);
      Store(o.lam_rows, b, c + 1 + 2 * m + 2 * n, io.lam_rows);
    }
  }
}

template void SolveContactChunks<float>(Chunks&, int, int, int, bool, const ContactConfig&,
                                        const ContactIo<float>&);
template void SolveContactChunks<double>(Chunks&, int, int, int, bool, const ContactConfig&,
                                         const ContactIo<double>&);

}  // namespace jaxstab

JAXSTAB_ISA_PROBE(contact_socp)
