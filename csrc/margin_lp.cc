// The batch path of the grasp LP: the Workspace, the dispatch of a problem to the instance
// of its sizes (Solve; the list is lp_sizes.def), the batch's input and output (Load, Store,
// and the four-lane gather GatherInput), and SolveBatch, which runs a thread's chunks either
// four problems at a time (SolveBlocks: lp_block.h) or one at a time (Solve, then the smooth
// margin, lp_smooth.cc). The method is margin_lp.h's; the scalar simplex is lp_simplex.h, the
// family path lp_family.cc.

#include "margin_lp.h"
#include "isa_probe.h"
#include "lp_block.h"
#include "lp_common.h"
#include "lp_setup.h"
#include "lp_simplex.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>
#include <vector>

namespace jaxstab {

Workspace::Workspace(int m_, int n_)
    : m(m_), n(n_), p(n_ + m_), d(m_ - 6), nv(m_ - 5), nc(2 * (n_ + m_) + 1), ld((m_ - 2) & ~3),
      G(6 * m_), JT(static_cast<size_t>(n_) * m_), lo(p), hi(p), wext(6), toff(n_),
      sigma(p), rs(6), cols(6 * m_), hv(6 * m_), hscale(6), R(36), en(6),
      Gn(6 * m_), up(m_), B(static_cast<size_t>(d) * p),
      hu(p), hl(p), rnorm(p), rinv(p), sinv(p), x(nv), slack(nc), rate(nc), basis(nv), in_basis(nc),
      Binv(static_cast<size_t>(nv) * ld), A(static_cast<size_t>(nv) * ld), ratio(nc), open(nc), u(ld),
      dir(nv), row(ld), Ut(static_cast<size_t>(m_) * (m_ - 6)), bz(p),
      H(static_cast<size_t>(d) * d), zt(d), zbest(d), g(d), wu(p), wl(p), wub(p), wlb(p),
      w(m_), torques(n_), pu(p), pl(p), y(6) {}

// The sizes with instances of their own (lp_sizes.def): one to three grips (m = 6, 12, 18)
// with the joint counts of six- and seven-joint arms; any other n of those m takes the
// instance of m alone.
void Workspace::Solve(const LpConfig& cfg) {
#ifndef JAXSTAB_RUNTIME_SIZES_ONLY  // (defined: every size takes <0, 0>, to test that path)
#define JAXSTAB_LP_SIZE(MM, NN) \
  if (m == MM && n == NN) return SolveT<MM, NN>(cfg);
#define JAXSTAB_LP_GRIPS(MM) \
  if (m == MM) return SolveT<MM, 0>(cfg);
#include "lp_sizes.def"
#endif
  SolveT<0, 0>(cfg);
}

namespace {

// One problem's input from the batch into its Workspace (converted to double).
template <typename TI, typename TO>
void Load(Workspace& ws, const BatchIo<TI, TO>& io, int64_t b) {
  const int m = ws.m, n = ws.n;
  std::copy(io.G + b * 6 * m, io.G + (b + 1) * 6 * m, ws.G.begin());
  std::copy(io.JT + b * n * m, io.JT + (b + 1) * n * m, ws.JT.begin());
  std::copy(io.tlo + b * n, io.tlo + (b + 1) * n, ws.lo.begin());
  std::copy(io.wlo + b * m, io.wlo + (b + 1) * m, ws.lo.begin() + n);
  std::copy(io.thi + b * n, io.thi + (b + 1) * n, ws.hi.begin());
  std::copy(io.whi + b * m, io.whi + (b + 1) * m, ws.hi.begin() + n);
  std::copy(io.wext + b * 6, io.wext + (b + 1) * 6, ws.wext.begin());
  std::copy(io.toff + b * n, io.toff + (b + 1) * n, ws.toff.begin());
}

// One problem's answers into the batch's outputs. A margin rounded to TO never exceeds the
// double value by more than half an ulp; the floor (TO's lowest value) marks INFEASIBLE and
// INVALID_INPUT.
template <typename TI, typename TO>
void Store(const Workspace& ws, const BatchIo<TI, TO>& io, int64_t b) {
  const int m = ws.m, n = ws.n, p = n + m;
  io.margin[b] = std::isfinite(ws.margin) ? static_cast<TO>(ws.margin)
                                          : std::numeric_limits<TO>::lowest();
  io.status[b] = ws.status;
  io.steps[b] = ws.steps;
  std::copy(ws.w.begin(), ws.w.end(), io.w + b * m);
  std::copy(ws.torques.begin(), ws.torques.end(), io.torques + b * n);
  if (io.pu == nullptr) return;  // the multipliers not asked for (BatchIo)
  std::copy(ws.pu.begin(), ws.pu.end(), io.pu + b * p);
  std::copy(ws.pl.begin(), ws.pl.end(), io.pl + b * p);
  std::copy(ws.y.begin(), ws.y.end(), io.y + b * 6);
}

// dst = src converted to TO (k entries, K > 0: k = K at compile time), a plain loop that
// vectorizes (static_cast, as std::copy converts).
template <int K, typename TO>
inline void ConvertOut(TO* __restrict dst, const double* __restrict src, int k_) {
  const int k = K > 0 ? K : k_;
  for (int i = 0; i < k; ++i) dst[i] = static_cast<TO>(src[i]);
}

// Store with the sizes at compile time (the blocked path): the same outputs.
template <int M, int N, typename TI, typename TO>
void StoreT(const Workspace& ws, const BatchIo<TI, TO>& io, int64_t b) {
  constexpr int m = M, n = N, p = N + M;
  io.margin[b] = std::isfinite(ws.margin) ? static_cast<TO>(ws.margin)
                                          : std::numeric_limits<TO>::lowest();
  io.status[b] = ws.status;
  io.steps[b] = ws.steps;
  ConvertOut<m>(io.w + b * m, ws.w.data(), m);
  ConvertOut<n>(io.torques + b * n, ws.torques.data(), n);
  if (io.pu == nullptr) return;
  ConvertOut<p>(io.pu + b * p, ws.pu.data(), p);
  ConvertOut<p>(io.pl + b * p, ws.pl.data(), p);
  ConvertOut<6>(io.y + b * 6, ws.y.data(), 6);
}

}  // namespace

namespace {

// dst[i][l] = src[l][i] converted to double, i < count (AVX: four floats converted by one
// instruction, then Transpose4).
#ifdef __AVX__
inline __m256d Load4(const double* a) { return _mm256_loadu_pd(a); }
inline __m256d Load4(const float* a) { return _mm256_cvtps_pd(_mm_loadu_ps(a)); }
#endif

template <typename TI>
inline void GatherConvert(double (*__restrict dst)[4], const TI* const* src, int count) {
  int i = 0;
#ifdef __AVX__
  for (; i + 4 <= count; i += 4) {
    __m256d r0 = Load4(src[0] + i), r1 = Load4(src[1] + i);
    __m256d r2 = Load4(src[2] + i), r3 = Load4(src[3] + i);
    Transpose4(r0, r1, r2, r3);
    _mm256_storeu_pd(dst[i], r0);
    _mm256_storeu_pd(dst[i + 1], r1);
    _mm256_storeu_pd(dst[i + 2], r2);
    _mm256_storeu_pd(dst[i + 3], r3);
  }
#endif
  for (; i < count; ++i)
    for (int l = 0; l < 4; ++l) dst[i][l] = static_cast<double>(src[l][i]);
}

// acc += a[i] * 0 over i < count, lane by lane: NaN in a lane where one of its entries is
// not finite (inf * 0 and NaN * 0 are NaN), +-0 elsewhere; one multiply-add per four
// entries. The zero is read from a volatile, so that the compiler cannot fold the products
// away (with -fassociative-math -fno-signed-zeros it would).
volatile double kOpaqueZero = 0.0;

inline void NonFiniteLanes(V4* acc, const double (*a)[4], int count) {
  const double z = kOpaqueZero;
  const V4 zero = {z, z, z, z};
  const V4u* v = reinterpret_cast<const V4u*>(a);
  V4 s = *acc;
#pragma GCC unroll 8
  for (int i = 0; i < count; ++i) s += v[i] * zero;
  *acc = s;
}

// Load and CheckInput of a block (sizes M, N at compile time) straight into lp's lanes:
// problems b0 .. b0 + count - 1 of the batch, converted to double by AVX 4 x 4 transposes (a
// short block repeats its first problem in the lanes left over), and each problem's
// `invalid` flag (an entry not finite, or lo > hi) into its Workspace: the same values and
// flags as Load and CheckInput. The Workspace takes no copy of the input: PutSetup gives it
// J^T and tau_offset, all that a problem going on alone reads of it.
template <int M, int N, typename TI, typename TO>
void GatherInput(const BatchIo<TI, TO>& io, int64_t b0, int count, LaneLp<M, N>* lp,
                 Workspace* const* ws) {
  constexpr int L = Workspace::kLanes, m = M, n = N, p = N + M;
  static_assert(L == 4, "GatherConvert moves four lanes");
  const TI* src[L];
  auto gather = [&](double (*dst)[L], const TI* base, int per, int offset, int k) {
    for (int l = 0; l < L; ++l) src[l] = base + (b0 + (l < count ? l : 0)) * per;
    GatherConvert(dst + offset, src, k);
  };
  gather(lp->lo, io.tlo, n, 0, n);
  gather(lp->lo, io.wlo, m, n, m);
  gather(lp->hi, io.thi, n, 0, n);
  gather(lp->hi, io.whi, m, n, m);
  gather(lp->G, io.G, 6 * m, 0, 6 * m);
  gather(lp->JT, io.JT, n * m, 0, n * m);
  gather(lp->wext, io.wext, 6, 0, 6);
  gather(lp->toff, io.toff, n, 0, n);
  V4 acc = {0.0, 0.0, 0.0, 0.0};
  NonFiniteLanes(&acc, lp->lo, p);
  NonFiniteLanes(&acc, lp->hi, p);
  NonFiniteLanes(&acc, lp->G, 6 * m);
  NonFiniteLanes(&acc, lp->JT, n * m);
  NonFiniteLanes(&acc, lp->wext, 6);
  NonFiniteLanes(&acc, lp->toff, n);
  I4 bad = acc != acc;
  const V4u* lo = reinterpret_cast<const V4u*>(lp->lo);
  const V4u* hi = reinterpret_cast<const V4u*>(lp->hi);
  for (int i = 0; i < p; ++i) bad |= lo[i] > hi[i];
  for (int l = 0; l < count; ++l) ws[l]->invalid = bad[l] != 0;
}

}  // namespace

template <int M, int N, typename TI, typename TO>
void Workspace::SolveBlocks(const BatchIo<TI, TO>& io, Chunks& chunks, const LpConfig& cfg,
                            double temperature, int64_t newton_iterations) {
  std::vector<Workspace> ws(kLanes, Workspace(M, N));
  std::unique_ptr<LaneLp<M, N>> lp(new LaneLp<M, N>);
  for (int64_t begin, end; chunks.Next(&begin, &end);)
  for (int64_t b0 = begin; b0 < end; b0 += kLanes) {
    const int count = static_cast<int>(std::min<int64_t>(kLanes, end - b0));
    // A short last block repeats its first problem in the lanes left over (the same input
    // gives the same values, scattered twice into that problem's Workspace).
    Workspace* lanes[kLanes];
    for (int l = 0; l < kLanes; ++l) lanes[l] = &ws[l < count ? l : 0];
    GatherInput<M, N>(io, b0, count, lp.get(), lanes);  // (Load, then CheckInput)
    SetupBlock<M, N>(lanes, cfg, lp.get());
    if (temperature > 0) PutSetup<M, N>(lanes, lp.get(), -1);  // (Smooth reads it all)
    // The simplex in lanes for the problems that reach it in Finish (valid, consistent).
    bool run[kLanes];
    for (int l = 0; l < kLanes; ++l) run[l] = l < count && !ws[l].invalid && !ws[l].inconsistent;
    SimplexBlock<M, N>(lanes, run, cfg, lp.get());
    FinishBlock<M, N>(lanes, cfg, lp.get());  // (the lanes that converged there)
    for (int l = 0; l < count; ++l) {
      if (!run[l]) {
        if (!ws[l].invalid) PutSetup<M, N>(lanes, lp.get(), l);
        ws[l].Finish<M, N>(cfg);
      }
      else if (!lp->done[l]) ws[l].AfterSimplex<M, N>(cfg);
      if (temperature > 0) ws[l].Smooth(cfg, temperature, newton_iterations);
      StoreT<M, N>(ws[l], io, b0 + l);
    }
  }
}

namespace {

// Workspace::SolveBlocks<M, N> where the sizes have a null space (M > 6; true), else
// nothing (false): the size list (lp_sizes.def) holds both kinds.
template <int M, int N, typename TI, typename TO>
bool SolveBlocksIfNullSpace(const BatchIo<TI, TO>& io, Chunks& chunks, const LpConfig& cfg,
                            double temperature, int64_t newton_iterations) {
  if constexpr (M > 6) {
    Workspace::SolveBlocks<M, N>(io, chunks, cfg, temperature, newton_iterations);
    return true;
  } else {
    return false;
  }
}

}  // namespace

template <typename TI, typename TO>
void SolveBatch(const BatchIo<TI, TO>& io, Chunks& chunks, int m, int n, const LpConfig& cfg,
                double temperature, int64_t newton_iterations) {
#ifndef JAXSTAB_RUNTIME_SIZES_ONLY
  // The sizes of Solve's instances that have a null space (m > 6): their setup blocked
  // (SetupBlock); the others go the per-problem way below.
#define JAXSTAB_LP_SIZE(MM, NN)                                                        \
  if (m == MM && n == NN &&                                                            \
      SolveBlocksIfNullSpace<MM, NN>(io, chunks, cfg, temperature, newton_iterations)) \
    return;
#include "lp_sizes.def"
#endif
  Workspace ws(m, n);
  for (int64_t begin, end; chunks.Next(&begin, &end);)
    for (int64_t b = begin; b < end; ++b) {
      Load(ws, io, b);
      ws.Solve(cfg);
      if (temperature > 0) ws.Smooth(cfg, temperature, newton_iterations);
      Store(ws, io, b);
    }
}

template <typename TI, typename TO>
void SolveBatch(const BatchIo<TI, TO>& io, int64_t begin, int64_t end, int m, int n,
                const LpConfig& cfg, double temperature, int64_t newton_iterations) {
  Chunks all(begin, end, end - begin);
  SolveBatch(io, all, m, n, cfg, temperature, newton_iterations);
}

#define JAXSTAB_SOLVE_BATCH(TI, TO)                                                         \
  template void SolveBatch<TI, TO>(const BatchIo<TI, TO>&, Chunks&, int, int, const LpConfig&, \
                                   double, int64_t);                                      \
  template void SolveBatch<TI, TO>(const BatchIo<TI, TO>&, int64_t, int64_t, int, int,      \
                                   const LpConfig&, double, int64_t);
JAXSTAB_SOLVE_BATCH(float, float)
JAXSTAB_SOLVE_BATCH(double, double)
JAXSTAB_SOLVE_BATCH(float, double)
#undef JAXSTAB_SOLVE_BATCH

}  // namespace jaxstab

JAXSTAB_ISA_PROBE(margin_lp)
