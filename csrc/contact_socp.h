// The contact margin of one problem, in double precision: the exact-cone SOCP and the
// inscribed-pyramid LP (jaxstab/problems/contact.py defines the problem; this is the native
// twin of the JAX kernel in jaxstab/solvers/socp/).
//
// The raw data (contact points p_i, unit normals n_i, friction mu_i, the external wrench about
// the reference point r, optional max_normal_force, optional robot grips G, w_lo, w_hi and
// torque rows J^T, tau_lo, tau_hi, tau_offset) is normalized exactly as
// jaxstab.solvers.socp.normalize.normalize does: the load scale W, the length scale L (RMS
// distance of the contacts from their centroid c0; 1 where that is within the centroid's
// round-off), the balance written about c0, the tangent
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
// iterative refinement of the corrector's solve once the relative duality gap is below 1e-3.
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
// Lanes: ContactBlock solves kLanes = 4 problems at once, structure of arrays: every scalar of
// one problem's solve becomes a vector of four doubles (GCC vector types: one AVX2 operation
// per four problems, two SSE2 operations in the portable build), so each line of the method
// runs for the four problems together. The problems keep their own control: each lane has its
// own step lengths, refinement and certificate decisions and its own stopping (a lane that
// has stopped is frozen, its state no longer committed, while the others iterate), so a
// problem's answer does not depend on the problems beside it, bit for bit.
//
// Nothing here knows of XLA (contact_ffi.cc binds it); one ContactBlock per thread, sized
// once for the problem sizes, so a solve allocates nothing.

#ifndef JAXSTAB_CONTACT_SOCP_H_
#define JAXSTAB_CONTACT_SOCP_H_

#include <cstdint>
#include <memory>
#include <vector>

#include "parallel.h"
#include "status.h"

namespace jaxstab {

struct ContactConfig {
  int sides = 0;            // 0: exact cones; p >= 3: inscribed pyramids of p faces
  int max_iterations = 40;  // interior-point iterations at most
  double tol = 1e-8;        // certificate tolerance, margin units, relative to 1 + |s|
  double tiny_in = 2.2250738585072014e-308;  // smallest normal number of the input dtype
};

// The raw margin reported where there is no answer (invalid or infeasible input).
constexpr double kNoMargin = -1e30;

// One problem's raw data, float64 (contact_socp.h's top comment names them).
struct ContactInput {
  std::vector<double> P, N, mu, wext, ref, fmax;  // (c,3) (c,3) (c) (6) (3) (c)
  std::vector<double> Gg, wlo, whi;               // (6,m) (m) (m)
  std::vector<double> JT, tlo, thi, toff;         // (n,m) (n) (n) (n)
};

// One problem's answer.
struct ContactOutput {
  double s = 0;           // raw margin s* (kNoMargin where infeasible or invalid)
  int32_t status = kConverged;  // jaxstab.Status code (status.h)
  int32_t iterations = 0;
  std::vector<double> forces;     // (c,3) world frame
  std::vector<double> wrenches;   // (m) grip frames
  // the primal-dual point of the JVP rule, in the JAX kernel's layout (the forces of the best
  // certificate point; the multipliers of the iterate with the least dual residual plus gap,
  // as the last steps' round-off moves them):
  std::vector<double> x_out;      // xi (c), u1 (c), u2 (c), w_hat (m), s
  std::vector<double> y_out;      // (6)
  std::vector<double> lam_cone;   // exact: (3, c) the Lorentz multipliers; pyramid: (p, c)
  std::vector<double> lam_rows;   // fmax (c), cap (1), bu (m), bl (m), tu (n), tl (n)
};

class ContactBlock {
 public:
  static constexpr int kLanes = 4;

  // c contacts (>= 1), m grip-wrench variables (multiple of 6, or 0), n torque rows, whether
  // max_normal_force rows are present, the pyramid's sides (0: exact cones).
  ContactBlock(int c, int m, int n, bool has_fmax, int sides);
  ~ContactBlock();
  ContactBlock(const ContactBlock&) = delete;
  ContactBlock& operator=(const ContactBlock&) = delete;

  ContactInput in[kLanes];    // filled by the caller
  ContactOutput out[kLanes];  // written by Solve

  // Solves lanes [0, count) (1 <= count <= kLanes); the other lanes solve a copy of lane 0
  // and their outputs are left as they were.
  void Solve(const ContactConfig& cfg, int count);

  const int c, m, n, p;  // sizes; p = sides (0: exact)
  const bool has_fmax;

 private:
  struct Lanes;                   // the solver's state, in lanes (contact_socp.cc)
  std::unique_ptr<Lanes> lanes_;  // keeps the vector types out of this header
};

// The batch arrays of the FFI call (contact_ffi.cc lists their shapes), problem-major.
template <typename T>
struct ContactIo {
  const T *pts, *nrm, *mu, *wext, *ref, *fmax, *G, *wlo, *whi, *JT, *tlo, *thi, *toff;
  T *s, *forces, *wrenches, *x, *y, *lam_cone, *lam_rows;
  int32_t *status, *iters;
};

// Solves the problems of the chunks that this thread takes from `chunks` (parallel.h) until
// none is left, each on its own in double precision, with one ContactBlock for all of them.
// Instantiated for float and double.
template <typename T>
void SolveContactChunks(Chunks& chunks, int c, int m, int n, bool has_fmax,
                        const ContactConfig& cfg, const ContactIo<T>& io);


}  // namespace jaxstab

#endif  // JAXSTAB_CONTACT_SOCP_H_
