// A fuzz driver for the native margin-LP kernel, built and run by `make test-sanitize` with
// AddressSanitizer and UndefinedBehaviorSanitizer (no Python, no XLA: the kernel alone).
//
// It draws problems of random sizes (1 to 3 grips, 0 to 21 joint torques) whose entries mix
// ordinary values with the hard cases: zeros, NaN, +-inf, huge and tiny magnitudes, lo > hi,
// zero-width limits, repeated grasp-matrix columns (rank deficiency), and tiny step limits;
// solves each, and checks the contract: a status code in range, steps within the limit, and
// finite answers unless the status is INVALID_INPUT or INFEASIBLE (whose margin is -inf here,
// the caller's floor). Exit 1 on the first violation; sanitizer reports abort the run.
// Then the batch entry point (SolveBatch, whose compiled sizes set up four problems at once):
// batches of 1 to 11 problems of those sizes, the same draws, float64 and float32 input, a
// first part through the [begin, end) entry point and the rest in chunks of a random size (the
// FFI handlers' split, parallel.h, as one thread takes it), each problem's answers checked the
// same way.
//
//   fuzz_main [problems] [seed]

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <random>
#include <vector>

#include "margin_lp.h"

namespace {

// `wild`: the problem may hold special values (about three problems in ten).
double Draw(std::mt19937_64& rng, double scale, bool wild) {
  std::uniform_real_distribution<double> u(0.0, 1.0);
  const double r = wild ? u(rng) : 1.0;
  const double inf = std::numeric_limits<double>::infinity();
  if (r < 0.005) return std::numeric_limits<double>::quiet_NaN();
  if (r < 0.008) return inf;
  if (r < 0.011) return -inf;
  if (r < 0.02) return 0.0;
  if (r < 0.025) return 1e30 * (u(rng) - 0.5);
  if (r < 0.03) return 1e-30 * (u(rng) - 0.5);
  return scale * (2.0 * u(rng) - 1.0);
}

// One problem's input, drawn into ws (its sizes set).
void DrawProblem(std::mt19937_64& rng, jaxstab::Workspace& ws) {
  std::uniform_int_distribution<int> coin(0, 9);
  const int m = ws.m, n = ws.n;
  const bool wild = coin(rng) < 3;
  for (double& v : ws.G) v = Draw(rng, 1.0, wild);
  if (coin(rng) == 0)  // a repeated column pair: rank deficiency
    for (int j = 0; j < 6; ++j) ws.G[j * m + m - 1] = ws.G[j * m];
  for (double& v : ws.JT) v = Draw(rng, 1.0, wild);
  for (int i = 0; i < n + m; ++i) {
    const double c = Draw(rng, 10.0, wild), r = std::fabs(Draw(rng, 100.0, wild));
    ws.lo[i] = c - r;
    ws.hi[i] = wild && coin(rng) == 0 ? c - r : c + r;  // some zero-width limits
    if (wild && coin(rng) == 0 && i % 7 == 3) std::swap(ws.lo[i], ws.hi[i]);  // lo > hi
  }
  for (double& v : ws.wext) v = Draw(rng, 50.0, wild);
  for (double& v : ws.toff) v = Draw(rng, 5.0, wild);
}

// The answers of problem b of a batch, into ws (for Check).
template <typename T>
struct Batch {
  int m, n;
  std::vector<T> G, JT, tlo, thi, wlo, whi, wext, toff, margin, w, torques, pu, pl, y;
  std::vector<int32_t> status, steps;
  Batch(int b, int m_, int n_)
      : m(m_), n(n_), G(b * 6 * m), JT(b * n * m), tlo(b * n), thi(b * n), wlo(b * m), whi(b * m),
        wext(b * 6), toff(b * n), margin(b), w(b * m), torques(b * n), pu(b * (n + m)),
        pl(b * (n + m)), y(b * 6), status(b), steps(b) {}
  void Put(int b, const jaxstab::Workspace& ws) {
    for (int k = 0; k < 6 * m; ++k) G[b * 6 * m + k] = static_cast<T>(ws.G[k]);
    for (int k = 0; k < n * m; ++k) JT[b * n * m + k] = static_cast<T>(ws.JT[k]);
    for (int i = 0; i < n; ++i) {
      tlo[b * n + i] = static_cast<T>(ws.lo[i]);
      thi[b * n + i] = static_cast<T>(ws.hi[i]);
      toff[b * n + i] = static_cast<T>(ws.toff[i]);
    }
    for (int k = 0; k < m; ++k) {
      wlo[b * m + k] = static_cast<T>(ws.lo[n + k]);
      whi[b * m + k] = static_cast<T>(ws.hi[n + k]);
    }
    for (int j = 0; j < 6; ++j) wext[b * 6 + j] = static_cast<T>(ws.wext[j]);
  }
  void Get(int b, jaxstab::Workspace& ws) const {
    const int p = n + m;
    const bool floor = margin[b] == std::numeric_limits<T>::lowest();
    ws.margin = floor ? -std::numeric_limits<double>::infinity() : margin[b];
    ws.status = status[b];
    ws.steps = steps[b];
    for (int k = 0; k < m; ++k) ws.w[k] = w[b * m + k];
    for (int i = 0; i < n; ++i) ws.torques[i] = torques[b * n + i];
    for (int i = 0; i < p; ++i) { ws.pu[i] = pu[b * p + i]; ws.pl[i] = pl[b * p + i]; }
    for (int j = 0; j < 6; ++j) ws.y[j] = y[b * 6 + j];
  }
  jaxstab::BatchIo<T, T> Io() {
    return {G.data(), JT.data(), tlo.data(), thi.data(), wlo.data(), whi.data(), wext.data(),
            toff.data(), margin.data(), w.data(), torques.data(), status.data(), steps.data(),
            pu.data(), pl.data(), y.data()};
  }
};

// narrow: answers rounded to float32, where a huge double answer overflows to +-inf (then
// only NaN is a violation; a margin that overflowed is checked in double by the caller).
bool Check(const jaxstab::Workspace& ws, int64_t max_steps, long index, bool narrow = false) {
  const bool floor = ws.status == jaxstab::kInvalidInput || ws.status == jaxstab::kInfeasible;
  bool ok = ws.status >= 0 && ws.status <= jaxstab::kNumericalError;
  ok &= ws.steps >= 0 && ws.steps <= max_steps;
  ok &= floor ? !(ws.margin > -std::numeric_limits<double>::infinity())
              : (std::isfinite(ws.margin) && ws.margin <= 1.0 + 1e-9);
  auto fine = [narrow](double v) { return narrow ? !std::isnan(v) : std::isfinite(v); };
  for (double v : ws.w) ok &= fine(v);
  for (double v : ws.torques) ok &= fine(v);
  for (double v : ws.pu) ok &= fine(v) && v >= 0.0;
  for (double v : ws.pl) ok &= fine(v) && v >= 0.0;
  for (double v : ws.y) ok &= fine(v);
  if (!ok)
    std::fprintf(stderr, "problem %ld: contract violated (status %d, steps %d, margin %g)\n", index,
                 ws.status, ws.steps, ws.margin);
  return ok;
}

}  // namespace

int main(int argc, char** argv) {
  const long count = argc > 1 ? std::atol(argv[1]) : 20000;
  std::mt19937_64 rng(argc > 2 ? std::strtoull(argv[2], nullptr, 10) : 7);
  std::uniform_int_distribution<int> grips(1, 3), joints(0, 21), coin(0, 9);
  long statuses[6] = {0, 0, 0, 0, 0, 0};
  for (long b = 0; b < count; ++b) {
    const int m = 6 * grips(rng), n = joints(rng);
    jaxstab::Workspace ws(m, n);
    DrawProblem(rng, ws);
    jaxstab::LpConfig cfg;
    cfg.max_steps = coin(rng) == 0 ? 1 + coin(rng) : 1000;
    if (coin(rng) < 5) {  // float32 input
      cfg.eps_in = std::numeric_limits<float>::epsilon();
      cfg.tiny_in = std::numeric_limits<float>::min();
      cfg.tol = 1e-5;
    }
    ws.Solve(cfg);
    if (!Check(ws, cfg.max_steps, b)) return 1;
    ++statuses[ws.status];
  }
  std::printf("fuzz: %ld problems, statuses", count);
  for (long s : statuses) std::printf(" %ld", s);
  std::printf(" (converged, max steps, rank deficient, infeasible, invalid, numerical)\n");
  // The batch entry point, sizes of its blocked instances.
  const int sizes[7][2] = {{12, 14}, {12, 13}, {12, 12}, {18, 18}, {18, 19}, {18, 20}, {18, 21}};
  std::uniform_int_distribution<int> pick(0, 6), batch_size(1, 11);
  long solved = 0;
  for (long b = 0; solved < count / 4; ++b) {
    const int k = pick(rng), mm = sizes[k][0], nn = sizes[k][1];
    const int size = batch_size(rng);
    jaxstab::Workspace ws(mm, nn);
    const bool single = coin(rng) < 5;
    jaxstab::LpConfig cfg;
    cfg.max_steps = coin(rng) == 0 ? 1 + coin(rng) : 1000;
    if (single) {
      cfg.eps_in = std::numeric_limits<float>::epsilon();
      cfg.tiny_in = std::numeric_limits<float>::min();
      cfg.tol = 1e-5;
    }
    Batch<double> bd(size, mm, nn);
    Batch<float> bf(size, mm, nn);
    for (int i = 0; i < size; ++i) {
      DrawProblem(rng, ws);
      if (single) bf.Put(i, ws); else bd.Put(i, ws);
    }
    // the split of the FFI handlers as one thread sees it: chunks of a random size (one
    // workspace for all of them), after a first part through the [begin, end) entry point
    const int cut = size > 1 ? batch_size(rng) % size : size;
    const int64_t chunk = 1 + batch_size(rng) % std::max(1, size);
    jaxstab::Chunks rest(cut, size, chunk);
    if (single) {
      jaxstab::SolveBatch<float, float>(bf.Io(), 0, cut, mm, nn, cfg, 0.0, 0);
      jaxstab::SolveBatch<float, float>(bf.Io(), rest, mm, nn, cfg, 0.0, 0);
    } else {
      jaxstab::SolveBatch<double, double>(bd.Io(), 0, cut, mm, nn, cfg, 0.0, 0);
      jaxstab::SolveBatch<double, double>(bd.Io(), rest, mm, nn, cfg, 0.0, 0);
    }
    for (int i = 0; i < size; ++i) {
      if (single) bf.Get(i, ws); else bd.Get(i, ws);
      if (single && ws.margin == -std::numeric_limits<double>::infinity() &&
          ws.status != jaxstab::kInvalidInput && ws.status != jaxstab::kInfeasible) {
        // a margin beyond float32's range rounds to -inf: solve it again with double answers
        Batch<double> wide(1, mm, nn);
        jaxstab::BatchIo<float, double> io{
            bf.G.data() + i * 6 * mm, bf.JT.data() + i * nn * mm, bf.tlo.data() + i * nn,
            bf.thi.data() + i * nn, bf.wlo.data() + i * mm, bf.whi.data() + i * mm,
            bf.wext.data() + i * 6, bf.toff.data() + i * nn, wide.margin.data(), wide.w.data(),
            wide.torques.data(), wide.status.data(), wide.steps.data(), wide.pu.data(),
            wide.pl.data(), wide.y.data()};
        jaxstab::SolveBatch<float, double>(io, 0, 1, mm, nn, cfg, 0.0, 0);
        if (std::isfinite(wide.margin[0]) && wide.margin[0] < std::numeric_limits<float>::lowest())
          ws.margin = wide.margin[0];
      }
      if (!Check(ws, cfg.max_steps, b, /*narrow=*/single)) return 1;
    }
    solved += size;
  }
  std::printf("fuzz: %ld problems through SolveBatch\n", solved);
  return 0;
}
