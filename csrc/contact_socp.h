// The contact margin of one problem, in double precision: the exact-cone SOCP and the
// inscribed-pyramid LP (jaxstab/problems/contact.py defines the problem; this is the native
// twin of the JAX kernel in jaxstab/solvers/socp/).
//
// The raw data (contact points p_i, unit normals n_i, friction mu_i, the external wrench about
// the reference point r, optional max_normal_force, optional robot grips G, w_lo, w_hi and
// torque rows J^T, tau_lo, tau_hi, tau_offset) is normalized exactly as
// jaxstab.solvers.socp.normalize.normalize does: the load scale W, the length scale L (RMS
// distance of the contacts from their centroid c0), the balance written about c0, the tangent
// basis (t1, t2) of tangent_basis, and the half-widths of the grip and torque rows. In the
// normalized cone coordinates (contact force f_i = W (x_n n_i + mu_i (u1 t1 + u2 t2)), grip
// wrench w = W w_hat) the program is
//
//     minimize    -s                                   over x = (xi, u1, u2 per contact, w_hat, s)
//     subject to  sum_i A_i (xi, u1, u2)_i + a_s s + A_w w_hat = b      (6 balance rows)
//                 (xi, u1, u2)_i in Q^3                                  (exact), or
//                 cos(pi/p) xi - cos(phi_j) u1 - sin(phi_j) u2 >= 0      (pyramid, phi_j = (2j+1) pi / p)
//                 fmax_i / W - xi_i - 2 s >= 0                            (optional)
//                 h_bu - w_hat / sigma - s >= 0,  h_bl + w_hat / sigma - s >= 0
//                 h_tu - K w_hat - s >= 0,        h_tl + K w_hat - s >= 0   (torque rows)
//                 1 - s >= 0
//
// with xi = x_n - s (the cone's first coordinate; a_s = sum_i A_i e_0). That is
// min c'x s.t. A x = b, G x + z = h, z in K, K a product of orthants and 3-D Lorentz cones.
// The variables, multipliers and their order are the JAX kernel's (kernels.py, cones.py), so
// the envelope-theorem JVP (jaxstab.solvers.socp.kernels.lagrangian) reads this solver's
// primal-dual point unchanged.
//
// Method: Mehrotra's predictor-corrector interior point with Nesterov-Todd scaling, started
// from the least-norm balanced forces with s one below the margin they allow. The Newton
// system [H A'; A 0] with H = G' W^-2 G is solved by block elimination: H is block diagonal in
// the contacts (3x3) and the grips (m x m) plus the column of s; each block is whitened by a
// factor F with F'F = H_block^-1 (for a Lorentz cone F = W itself, or W corrected by
// Sherman-Morrison for a max_normal_force row; a Cholesky factor otherwise), which leaves a
// 6x6 Schur complement on the balance multipliers (Cholesky) and a scalar for s. One round of
// iterative refinement per solve once the relative duality gap is below 1e-3.
//
// Certificate (status CONVERGED): two bounds that trust nothing of the iterate. Below, the
// margin that exactly balanced forces attain (the iterate's forces corrected by the
// least-norm balance correction, s set to the largest value those forces allow: a feasible
// point). Above, the weak-duality bound b'y + h'lam of a dual point completed from the
// balance multipliers y alone so that the dual equations hold exactly (each contact's cone
// multiplier A_i'y must lie in the dual cone; a max_normal_force row makes up a deficit; the
// grip rows take the part of -sigma A_w'y of their sign; the s <= 1 row the rest of the s
// equation, or the whole point is scaled). Candidates each iteration near the end: the
// iterate and the full predictor and corrector steps for both bounds, plus the
// least-squares fit of y to the cone multipliers; a y without completion is pulled back
// towards the one that proved the bound so far. CONVERGED when hi - lo <= tol (1 + |lo|).
//
// Nothing here knows of XLA (contact_ffi.cc binds it); one ContactWorkspace per thread,
// sized once for the problem sizes, so a solve allocates nothing.

#ifndef JAXSTAB_CONTACT_SOCP_H_
#define JAXSTAB_CONTACT_SOCP_H_

#include <cstdint>
#include <vector>

namespace jaxstab {

struct ContactConfig {
  int sides = 0;            // 0: exact cones; p >= 3: inscribed pyramids of p faces
  int max_iterations = 40;  // interior-point iterations at most
  double tol = 1e-8;        // certificate tolerance, margin units, relative to 1 + |s|
  double tiny_in = 2.2250738585072014e-308;  // smallest normal number of the input dtype
};

// The raw margin reported where there is no answer (invalid or infeasible input).
constexpr double kNoMargin = -1e30;

class ContactWorkspace {
 public:
  // c contacts (>= 1), m grip-wrench variables (multiple of 6, or 0), n torque rows, whether
  // max_normal_force rows are present, the pyramid's sides (0: exact cones).
  ContactWorkspace(int c, int m, int n, bool has_fmax, int sides);

  // -- inputs (raw problem data, float64), filled by the caller
  std::vector<double> P, N, mu, wext, ref, fmax;  // (c,3) (c,3) (c) (6) (3) (c)
  std::vector<double> Gg, wlo, whi;               // (6,m) (m) (m)
  std::vector<double> JT, tlo, thi, toff;         // (n,m) (n) (n) (n)

  void Solve(const ContactConfig& cfg);

  // -- outputs
  double s = 0;              // raw margin s* (kNoMargin where infeasible or invalid)
  int32_t status = 0;        // jaxstab.Status code
  int32_t iterations = 0;
  std::vector<double> forces;     // (c,3) world frame
  std::vector<double> wrenches;   // (m) grip frames
  // the primal-dual point of the JVP rule, in the JAX kernel's layout:
  std::vector<double> x_out;      // xi (c), u1 (c), u2 (c), w_hat (m), s
  std::vector<double> y_out;      // (6)
  std::vector<double> lam_cone;   // exact: (3, c) the Lorentz multipliers; pyramid: (p, c)
  std::vector<double> lam_rows;   // fmax (c), cap (1), bu (m), bl (m), tu (n), tl (n)

  int c, m, n, p;  // sizes; p = sides (0: exact)
  bool has_fmax;

 private:
  // the normalized problem
  double W_ = 1, L_ = 1;
  double b_[6], a_s_[6];
  std::vector<double> Nn_, T1_, T2_;   // (c,3)
  std::vector<double> Ac_;             // (c, 6, 3): contact i's balance block A_i
  std::vector<double> Aw_;             // (6, m)
  std::vector<double> sigw_, K_;       // (m), (n, m)
  std::vector<double> hlp_;            // right-hand sides of the orthant rows
  double cp_ = 1;
  std::vector<double> cj_, sj_;        // face normals (cos, sin) of the pyramid
  std::vector<double> ce_, se_;        // its edges (cos, sin), at 2 pi k / p
  int nx_, nlp_, o_f_, o_cap_, o_bu_, o_bl_, o_tu_, o_tl_;
  double L0_[36];                      // Cholesky factor of A_b A_b'

  // iterate and Newton work
  std::vector<double> x_, z_s_, l_s_, z_l_, l_l_;
  double y_[6];
  std::vector<double> rx_, rz_s_, rz_l_, tmpx_, tmpx2_, tmps_, tmps2_, tmpl_, tmpl2_;
  std::vector<double> dxa_, dza_s_, dza_l_, dla_s_, dla_l_, dx_, dz_s_, dz_l_, dl_s_, dl_l_;
  double dya_[6], dy_[6];
  std::vector<double> nt_;             // (c, 4): a, b1, b2, eta per Lorentz cone
  std::vector<double> v_s_, v_l_, d_l_, w_l_;
  std::vector<double> rc_s_, rc_l_, q_s_, q_l_, rhs_, r1_, ddx_, hx_, gs_, gl_, gs2_, gl2_;
  std::vector<double> xn_, zn_s_, ln_s_, zn_l_, ln_l_, vsq_s_, vsq_l_, bp_;
  mutable std::vector<double> bpd_;  // BalancedPoint's scratch
  double ry_[6];
  // factorization
  std::vector<double> blk_;            // per contact: whitening data (8)
  std::vector<double> Y_, eh_;         // (c, 6, 3), (c, 3)
  std::vector<double> Hw_, Lw_, Yw_, ehw_, sqw_;  // (m,m) (m,m) (6,m) (m) (m)
  double LS_[36], g_[6], Sg_[6], denom_ = 1;
  // certificate
  std::vector<double> xb_, xc_, best_x_, yc_tmp_, def_, def_ok_;
  double lo_ = 0, hi_ = 1, y_hi_[6];
  bool refine_ = true;

  bool Normalize(const ContactConfig& cfg);
  bool Invalid() const;
  void A(const double* x, double* out) const;
  void AT(const double* y, double* out) const;
  void G(const double* x, double* gs, double* gl) const;
  void GT(const double* ls, const double* ll, double* out) const;
  double PrimalMargin(const double* xn_forces) const;
  double BalancedPoint(const double* x, double* out) const;
  void Deficits(const double* y, double* d) const;
  double DualBound(const double* y, const double* ll, const double* d) const;
  double RepairedDualBound(const double* y, const double* ll, double* yt);
  void MultipliersOf(const double* ls, const double* ll, double* y) const;
  void Factor();
  void SolveKkt(const double* rhs, const double* ry, double* dx, double* dy) const;
  void Minv2(const double* qs, const double* ql, double* os, double* ol) const;
  void Newton(const double* ry, double* dx, double* dy, double* dzs, double* dzl, double* dls,
              double* dll);
  double MaxStep(const double* vl, const double* dvl, const double* dvs, bool primal) const;
  double Gap(const double* zs, const double* ls, const double* zl, const double* ll) const;
  void Finish(int32_t st, bool usable);
};

// The batch arrays of the FFI call (contact_ffi.cc lists their shapes), problem-major.
template <typename T>
struct ContactIo {
  const T *pts, *nrm, *mu, *wext, *ref, *fmax, *G, *wlo, *whi, *JT, *tlo, *thi, *toff;
  T *s, *forces, *wrenches, *x, *y, *lam_cone, *lam_rows;
  int32_t *status, *iters;
};

// Solves problems [begin, end) of a batch (one thread's part), each on its own in double
// precision. Instantiated for float and double.
template <typename T>
void SolveContactRange(int64_t begin, int64_t end, int c, int m, int n, bool has_fmax,
                       const ContactConfig& cfg, const ContactIo<T>& io);

}  // namespace jaxstab

#endif  // JAXSTAB_CONTACT_SOCP_H_
