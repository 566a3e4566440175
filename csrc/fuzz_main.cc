// A fuzz driver for the native margin-LP kernel, built and run by `make test-sanitize` with
// AddressSanitizer and UndefinedBehaviorSanitizer (no Python, no XLA: the kernel alone).
//
// It draws problems of random sizes (1 to 3 grips, 0 to 21 joint torques) whose entries mix
// ordinary values with the hard cases: zeros, NaN, +-inf, huge and tiny magnitudes, lo > hi,
// zero-width limits, repeated grasp-matrix columns (rank deficiency), and tiny step limits;
// solves each, and checks the contract: a status code in range, steps within the limit, and
// finite answers unless the status is INVALID_INPUT or INFEASIBLE (whose margin is -inf here,
// the caller's floor). Exit 1 on the first violation; sanitizer reports abort the run.
//
//   fuzz_main [problems] [seed]

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <random>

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

bool Check(const jaxstab::Workspace& ws, int64_t max_steps, long index) {
  const bool floor = ws.status == jaxstab::kInvalidInput || ws.status == jaxstab::kInfeasible;
  bool ok = ws.status >= 0 && ws.status <= jaxstab::kNumericalError;
  ok &= ws.steps >= 0 && ws.steps <= max_steps;
  ok &= floor ? !(ws.margin > -std::numeric_limits<double>::infinity())
              : (std::isfinite(ws.margin) && ws.margin <= 1.0 + 1e-9);
  for (double v : ws.w) ok &= std::isfinite(v);
  for (double v : ws.torques) ok &= std::isfinite(v);
  for (double v : ws.pu) ok &= std::isfinite(v) && v >= 0.0;
  for (double v : ws.pl) ok &= std::isfinite(v) && v >= 0.0;
  for (double v : ws.y) ok &= std::isfinite(v);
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
  return 0;
}
