// The grasp-margin LP of one problem, in double precision: setup and an active-set solver.
//
// The LP (README, "What it computes"), for bounds lo <= v <= hi with half-width r:
//
//     maximize s  over (w, s)
//     subject to  G w + w_ext = 0
//                 tau_lo + s r_tau <= J^T w + tau_offset <= tau_hi - s r_tau
//                 w_lo   + s r_w   <= w                  <= w_hi   - s r_w
//                 s <= 1
//
// is brought into the same normalized form as the JAX kernel (jaxstab/solvers/lp/setup.py):
// every limit row is divided by its half-width sigma_i = max(r_i, delta_i), the wrench
// variables are expressed in units of their box half-widths, the balance rows are scaled
// to unit norm, and a Householder QR of the normalized G^T gives an orthonormal null-space
// basis U and the least-norm particular solution, so that w = w_p + sigma_w U z and the LP
// has only inequalities in x = (z, s):
//
//     maximize s   subject to   B_i z + s <= hu_i,   -B_i z + s <= hl_i,   s <= 1.
//
// It is solved by the primal simplex method on the inverse of the vertex basis. The start
// z = 0, s at the tightest right-hand side is a vertex of that row and d artificial rows
// z_a = 0; each step pivots one row out of the basis (first the artificial ones, then the
// real row of most negative multiplier; Bland's rule after a run of degenerate steps, so
// it cannot cycle) and the first row to block the move in. The basis inverse is updated by
// a rank-one (Sherman-Morrison) formula, O(nv^2) per step, and recomputed by Gauss-Jordan
// elimination at the end, where the multipliers are checked again and the vertex is
// recomputed from its rows. At the optimum the multipliers are exact (dual feasible to
// round-off) and the returned margin is the exact slack margin of the final z, the value
// of a feasible point. Weak duality with the multipliers, the residual of their
// stationarity accounted for, certifies it (status CONVERGED).
//
// Nothing here knows of XLA; ffi.cc binds it. Every buffer belongs to one Workspace, sized
// once for the problem dimensions (m grip-wrench variables, n joint torques), so one solve
// allocates nothing.
//
// The code, by algorithm: lp_setup.h the setup, lp_simplex.h the simplex with its
// certificate and answers, lp_block.h the same for four problems at once (the batch's common
// sizes), lp_smooth.cc the smooth margin, lp_family.cc the warm-started families, and
// margin_lp.cc the batch (dispatch on the sizes, input and output); lp_common.h holds what
// they share, lp_sizes.def the sizes with instances of their own, status.h the status codes.

#ifndef JAXSTAB_MARGIN_LP_H_
#define JAXSTAB_MARGIN_LP_H_

#include <cstdint>
#include <vector>

#include "parallel.h"
#include "status.h"

namespace jaxstab {

struct LpConfig {
  int64_t max_steps = 500;  // active-set steps at most
  double tol = 1e-10;       // certificate tolerance, margin units, relative to 1 + |margin|
  double eps_in = 2.220446049250313e-16;    // machine epsilon of the input dtype
  double tiny_in = 2.2250738585072014e-308; // smallest normal number of the input dtype
};

// The buffers of a batch of problems, batch-first, every array row-major as in the FFI call
// (ffi.cc): inputs of type TI, outputs of type TO (the kernel computes in double either way).
template <typename TI, typename TO>
struct BatchIo {
  const TI *G, *JT, *tlo, *thi, *wlo, *whi, *wext, *toff;  // (6, m), (n, m), n, n, m, m, 6, n
  TO* margin;                                             // INFEASIBLE, INVALID: TO's lowest
  TO *w, *torques;                                        // (m), (n)
  int32_t *status, *steps;
  TO *pu, *pl, *y;  // (n + m), (n + m), (6); all three null: not written (the eager path)
};

// The buffers of a batch of problem families: C candidates, each with q external wrenches
// that share its grasp matrix, Jacobian, limits and torque offset (SolveFamilyBatch). Inputs
// as BatchIo's, candidate-first, but wext (C, q, 6); outputs (C, q), candidate-major.
template <typename TI, typename TO>
struct FamilyIo {
  const TI *G, *JT, *tlo, *thi, *wlo, *whi, *wext, *toff;  // (6, m), (n, m), n, n, m, m, (q, 6), n
  int64_t q;
  TO* margin;  // INFEASIBLE, INVALID: TO's lowest
  int32_t *status, *steps;
};

// The LP rows of a block of Workspace::kLanes problems, structure of arrays (lp_block.h):
// SetupBlock writes them, SimplexBlock runs the block's simplex on them.
template <int M, int N> struct LaneLp;

// One problem's data (input, converted to double), working arrays and answers.
struct Workspace {
  Workspace(int m, int n);

  int m, n, p, d, nv, nc;
  int ld;  // row stride of Binv and A: nv rounded up to a multiple of 4 (the padding stays 0)
  // input, batch-first layout of one problem
  std::vector<double> G;     // (6, m) row-major
  std::vector<double> JT;    // (n, m) row-major
  std::vector<double> lo, hi;  // (p): torque rows first, then wrench rows
  std::vector<double> wext;  // (6)
  std::vector<double> toff;  // (n)
  bool invalid = false;

  // setup
  std::vector<double> sigma;  // (p)
  std::vector<double> rs;     // (6) balance row scales
  std::vector<double> cols;   // (6, m): columns of G_n^T, overwritten by the QR
  std::vector<double> hv;     // (6, m): Householder vectors
  std::vector<double> hscale; // (6)
  std::vector<double> R;      // (6, 6) row-major, upper triangular
  std::vector<double> en;     // (6)
  std::vector<double> Gn;     // (6, m): the normalized balance rows G_n
  std::vector<double> up;     // (m): particular solution, u units
  std::vector<double> B;      // (d, p): LP rows, column-major: B[a * p + i]; the box rows
                              // i >= n are the null-space basis U (column a at B[a * p + n])
  std::vector<double> hu, hl; // (p)
  std::vector<double> rnorm;  // (p): norms of (B_i, 1)
  std::vector<double> rinv;   // (p): their inverses
  std::vector<double> sinv;   // (p): 1 / sigma
  double rank_tol = 0.0;
  bool rank_deficient = false, inconsistent = false;

  // simplex
  std::vector<double> x;      // (nv) = (z, s)
  std::vector<double> slack;  // (nc)
  std::vector<double> rate;   // (nc)
  std::vector<int> basis;     // (nv): the basis rows; j >= nc is the artificial row z_{j-nc} = 0
  std::vector<char> in_basis; // (nc)
  std::vector<double> Binv;   // (nv, ld) row-major: the inverse of the basis rows' matrix
  std::vector<double> A;      // (nv, ld) scratch of the refactorization
  std::vector<double> ratio;  // (nc) scratch of the ratio test
  std::vector<double> open;   // (nc): 1 for the rows outside the basis, 0 for those in it
  std::vector<double> u;      // (ld) scratch
  std::vector<double> dir;    // (nv) scratch
  std::vector<double> row;    // (ld) scratch
  std::vector<double> Ut;     // (m, d) scratch of the setup: U row-major, then sw U
  std::vector<double> bz;     // (p) scratch
  std::vector<double> H;      // (d, d) scratch of the smooth margin's Newton steps
  std::vector<double> zt, zbest, g, wu, wl, wub, wlb;  // scratch of the smooth margin

  // whether AfterSimplex computes the answers w, torques and the multipliers (the family
  // path returns margin, status and steps only)
  bool want_answers = true;
  int updates = 0;  // rank-one updates of Binv since it was last computed afresh (SolveFamily)

  // answers (double)
  double margin = 0.0;
  int32_t status = kConverged;
  int32_t steps = 0;
  std::vector<double> w;        // (m)
  std::vector<double> torques;  // (n)
  std::vector<double> pu, pl;   // (p): multipliers of the upper and lower rows
  std::vector<double> y;        // (6): multipliers of the balance

  // Validates the loaded input (finite, lo <= hi), sets up and solves; fills the answers.
  void Solve(const LpConfig& cfg);

  // The smooth margin at temperature T (jaxstab.smooth_margin): after Solve, Newton's method
  // with Levenberg-Marquardt damping and a backtracking search maximizes the soft minimum
  // -T log sum_j exp(-g_j(z) / T) of the normalized slacks (both sides of every limit and the
  // cap 1), started at the LP's solution. Replaces `margin` by the smooth value, pu/pl by the
  // soft-min weights (the multipliers of its envelope gradient), and w, torques, y by those
  // of the maximizer; status as Solve's, except that an LP stopped early still gives a smooth
  // value (CONVERGED unless the balance is rank deficient, infeasible or invalid).
  void Smooth(const LpConfig& cfg, double temperature, int64_t newton_iterations);

  // The batch path of SolveBatch for compile-time sizes M > 6, N > 0: the chunks' problems
  // in blocks of kLanes whose setups run together (SetupBlock), then their simplex steps in
  // lockstep (SimplexBlock), their certificates and answers (FinishBlock); a problem that
  // leaves the lanes goes on alone (SimplexLoop, AfterSimplex, Finish).
  static constexpr int kLanes = 4;

  // The q problems of one family (FamilyIo's candidate c), solved in order: the checks of the
  // shared input and SetupShared once, then per wrench SetupRhs and the simplex started from
  // the previous wrench's optimal basis (WarmSimplex), or cold where there is none or the
  // warm start fails; the same certificate (AfterSimplex) either way. Writes margin, status
  // and steps of each.
  template <int M, int N, typename TI, typename TO>
  void SolveFamily(const FamilyIo<TI, TO>& io, int64_t c, const LpConfig& cfg);
  template <int M, int N, typename TI, typename TO>
  static void SolveBlocks(const BatchIo<TI, TO>& io, Chunks& chunks, const LpConfig& cfg,
                          double temperature, int64_t newton_iterations);

 private:
  // Every step is a template on the problem sizes: M, N > 0 are m and n known at compile time
  // (Solve picks an instance for the common sizes), 0 takes the runtime size.
  template <int M, int N> void SolveT(const LpConfig& cfg);
  template <int M, int N> void CheckInput();
  template <int M, int N> void Setup(const LpConfig& cfg);
  template <int M, int N> void SetupShared(const LpConfig& cfg);
  template <int M, int N> void SetupRhs(const LpConfig& cfg);
  template <int M, int N> bool WarmSimplex(const LpConfig& cfg);
  template <int M, int N> void RefineVertex(bool multipliers);
  template <int M, int N, typename TI, typename TO>
  void FamilyMember(const FamilyIo<TI, TO>& io, int64_t c, int64_t k, bool shared_invalid,
                    bool* warm, const LpConfig& cfg);
  template <int M, int N>
  static void SetupBlock(Workspace* const* ws, const LpConfig& cfg, LaneLp<M, N>* lp);
  template <int M, int N>
  static void SimplexBlock(Workspace* const* ws, const bool* run, const LpConfig& cfg,
                           LaneLp<M, N>* lp);
  template <int M, int N>
  static void PutSetup(Workspace* const* ws, const LaneLp<M, N>* lp, int lane);
  template <int M, int N>
  static void FinishBlock(Workspace* const* ws, const LpConfig& cfg, LaneLp<M, N>* lp);
  template <int M, int N> void Finish(const LpConfig& cfg);
  template <int M, int N> void AfterSimplex(const LpConfig& cfg);
  template <int M, int N> void Start();
  template <int M, int N> void RecomputeSlacks();
  template <int M, int N> int RatioTest(double rtol);
  template <int M, int N> void Simplex(const LpConfig& cfg, bool restart = true);
  template <int M, int N>
  void SimplexLoop(const LpConfig& cfg, int artificial, int degenerate_run, bool bland);
  template <int M, int N> bool Certified(const LpConfig& cfg, double* margin_out);
  template <int M, int N> bool Refactor();
  template <int M, int N> void Answers(bool have_multipliers);
  template <int M, int N> void BalanceMultipliers();
  template <int M, int N> void ConstraintRow(int j, double* out) const;
  template <int M, int N> double Rhs(int j) const;
  template <int M, int N> double RowNorm(int j) const;
  template <int M, int N> double MinSlack(const double* z);
  double SoftMin(const double* z, double temperature, double* wu, double* wl);
};

// Solves the problems of the chunks that this thread takes from `chunks` (parallel.h) until
// none is left, each on its own in double precision (temperature > 0: the smooth margin, see
// Workspace::Smooth); the working memory is set up once for all of them. Instances for
// <float, float>, <double, double> (the FFI handlers) and <float, double>.
template <typename TI, typename TO>
void SolveBatch(const BatchIo<TI, TO>& io, Chunks& chunks, int m, int n, const LpConfig& cfg,
                double temperature, int64_t newton_iterations);

// The families of the chunks of candidates that this thread takes (Workspace::SolveFamily),
// each family on one thread, so the answers depend neither on the thread count nor on the
// split. Instances as SolveBatch's.
template <typename TI, typename TO>
void SolveFamilyBatch(const FamilyIo<TI, TO>& io, Chunks& chunks, int m, int n,
                      const LpConfig& cfg);

// The same for problems [begin, end), on the calling thread.
template <typename TI, typename TO>
void SolveBatch(const BatchIo<TI, TO>& io, int64_t begin, int64_t end, int m, int n,
                const LpConfig& cfg, double temperature, int64_t newton_iterations);

}  // namespace jaxstab

#endif  // JAXSTAB_MARGIN_LP_H_
