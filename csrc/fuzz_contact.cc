// A fuzz driver for the native contact kernel (contact_socp.h), built and run by
// `make test-sanitize` with AddressSanitizer and UndefinedBehaviorSanitizer (no Python, no
// XLA: the kernel alone).
//
// It draws problems of random sizes (1 to 20 contacts, 0 to 3 grips, 0 to 9 torque rows,
// with or without max_normal_force, exact cones or pyramids of 3 to 12 sides) whose entries
// mix ordinary values with the hard cases: zeros, NaN, +-inf, huge and tiny magnitudes, zero
// or near-zero normals, negative or zero friction, lo > hi, zero-width limits, coincident
// contacts, tiny iteration limits; solves each, and checks the contract: a status code of the
// kernel's, iterations within the limit, finite outputs always, the raw margin -1e30 exactly
// for INVALID_INPUT and INFEASIBLE and at most 1 otherwise, nonnegative orthant multipliers
// and Lorentz multipliers in their cone. The problems of one size go to the kernel's lanes
// one to four at a time (ContactBlock), and each lane's answer must equal, bit for bit, the
// answer of the same problem solved alone: the lanes do not leak into each other. Exit 1 on
// the first violation; sanitizer reports abort the run.
//
//   fuzz_contact [problems] [seed]

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <random>

#include "contact_socp.h"

namespace {

double Draw(std::mt19937_64& rng, double scale, bool wild) {
  std::uniform_real_distribution<double> u(0.0, 1.0);
  const double r = wild ? u(rng) : 1.0;
  const double inf = std::numeric_limits<double>::infinity();
  if (r < 0.004) return std::numeric_limits<double>::quiet_NaN();
  if (r < 0.006) return inf;
  if (r < 0.008) return -inf;
  if (r < 0.02) return 0.0;
  if (r < 0.025) return 1e30 * (u(rng) - 0.5);
  if (r < 0.03) return 1e-30 * (u(rng) - 0.5);
  return scale * (2.0 * u(rng) - 1.0);
}

bool Check(const jaxstab::ContactOutput& ws, int c, int p, int max_it, long index) {
  const int st = ws.status;
  bool ok = st == 0 || st == 1 || st == 3 || st == 4 || st == 5;
  ok &= ws.iterations >= 0 && ws.iterations <= max_it;
  const bool none = st == 3 || st == 4;
  ok &= std::isfinite(ws.s);
  if (none) ok &= ws.s == jaxstab::kNoMargin;
  else ok &= ws.s <= 1.0 + 1e-9;
  for (const auto* v : {&ws.forces, &ws.wrenches, &ws.x_out, &ws.y_out, &ws.lam_cone, &ws.lam_rows})
    for (double x : *v) ok &= std::isfinite(x);
  for (double x : ws.lam_rows) ok &= x >= 0.0;
  if (p > 0) {
    for (double x : ws.lam_cone) ok &= x >= 0.0;
  } else {
    for (int i = 0; i < c; ++i) {
      const double l0 = ws.lam_cone[i], l1 = ws.lam_cone[c + i], l2 = ws.lam_cone[2 * c + i];
      ok &= l0 >= std::sqrt(l1 * l1 + l2 * l2) * (1.0 - 1e-9) - 1e-300;
    }
  }
  if (!ok)
    std::fprintf(stderr, "problem %ld: contract violated (status %d, iterations %d, s %g)\n",
                 index, st, ws.iterations, ws.s);
  return ok;
}

// One random problem of the block's sizes into `in`.
void DrawProblem(std::mt19937_64& rng, const jaxstab::ContactBlock& blk, bool wild,
                 jaxstab::ContactInput& ws) {
  std::uniform_int_distribution<int> coin(0, 9);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  const int c = blk.c, m = blk.m, n = blk.n;
  for (int i = 0; i < c; ++i) {
    for (int k = 0; k < 3; ++k) ws.P[3 * i + k] = Draw(rng, 0.3, wild);
    if (i > 0 && coin(rng) == 0)  // coincident contacts
      for (int k = 0; k < 3; ++k) ws.P[3 * i + k] = ws.P[3 * (i - 1) + k];
    double nr[3] = {0.2 * (u(rng) - 0.5), 0.2 * (u(rng) - 0.5), 1.0};
    if (coin(rng) < 3) {
      nr[0] = 1.0;
      nr[2] = 0.1 * (u(rng) - 0.5);
    }
    const double len = std::sqrt(nr[0] * nr[0] + nr[1] * nr[1] + nr[2] * nr[2]);
    for (int k = 0; k < 3; ++k)
      ws.N[3 * i + k] = wild && coin(rng) == 0 ? Draw(rng, 1.0, wild) : nr[k] / len;
    ws.mu[i] = coin(rng) == 0 ? 0.0 : std::fabs(Draw(rng, 1.5, wild));
    if (wild && coin(rng) == 0) ws.mu[i] = -ws.mu[i] - 0.1;
    ws.fmax[i] = std::fabs(Draw(rng, 30.0, wild));
  }
  for (int k = 0; k < 6; ++k) ws.wext[k] = Draw(rng, 20.0, wild);
  if (coin(rng) == 0)
    for (int k = 0; k < 6; ++k) ws.wext[k] = 0.0;  // no load
  for (int k = 0; k < 3; ++k) ws.ref[k] = Draw(rng, 0.2, wild);
  for (double& v : ws.Gg) v = Draw(rng, 1.0, wild);
  for (double& v : ws.JT) v = Draw(rng, 1.0, wild);
  for (int k = 0; k < m; ++k) {
    const double ctr = Draw(rng, 2.0, wild), r = std::fabs(Draw(rng, 10.0, wild));
    ws.wlo[k] = ctr - r;
    ws.whi[k] = wild && coin(rng) == 0 ? ctr - r : ctr + r;  // zero-width limits
    if (wild && coin(rng) == 0 && k % 5 == 2) std::swap(ws.wlo[k], ws.whi[k]);  // lo > hi
  }
  for (int j = 0; j < n; ++j) {
    const double ctr = Draw(rng, 5.0, wild), r = std::fabs(Draw(rng, 50.0, wild));
    ws.tlo[j] = ctr - r;
    ws.thi[j] = ctr + r;
    if (wild && coin(rng) == 0) std::swap(ws.tlo[j], ws.thi[j]);
    ws.toff[j] = Draw(rng, 5.0, wild);
  }
}

bool Same(const jaxstab::ContactOutput& a, const jaxstab::ContactOutput& b) {
  return a.s == b.s && a.status == b.status && a.iterations == b.iterations &&
         a.forces == b.forces && a.wrenches == b.wrenches && a.x_out == b.x_out &&
         a.y_out == b.y_out && a.lam_cone == b.lam_cone && a.lam_rows == b.lam_rows;
}

}  // namespace

int main(int argc, char** argv) {
  const long count = argc > 1 ? std::atol(argv[1]) : 20000;
  std::mt19937_64 rng(argc > 2 ? std::strtoull(argv[2], nullptr, 10) : 11);
  std::uniform_int_distribution<int> contacts(1, 20), grips(0, 3), joints(0, 9), coin(0, 9),
      side_count(3, 12), lanes(1, jaxstab::ContactBlock::kLanes);
  long statuses[6] = {0, 0, 0, 0, 0, 0};
  for (long b = 0; b < count;) {
    const int c = contacts(rng), m = 6 * grips(rng), n = m > 0 ? joints(rng) : 0;
    const bool fmax = coin(rng) < 4;
    const int sides = coin(rng) < 5 ? 0 : side_count(rng);
    jaxstab::ContactBlock blk(c, m, n, fmax, sides), alone(c, m, n, fmax, sides);
    jaxstab::ContactConfig cfg;
    cfg.sides = sides;
    cfg.max_iterations = coin(rng) == 0 ? 1 + coin(rng) : 40;
    if (coin(rng) < 5) cfg.tiny_in = std::numeric_limits<float>::min();  // float32 input
    const int k = lanes(rng);
    for (int l = 0; l < k; ++l) DrawProblem(rng, blk, coin(rng) < 3, blk.in[l]);
    blk.Solve(cfg, k);
    for (int l = 0; l < k; ++l, ++b) {
      const jaxstab::ContactOutput& o = blk.out[l];
      if (!Check(o, c, sides, cfg.max_iterations, b)) return 1;
      ++statuses[o.status < 6 ? o.status : 0];
      alone.in[0] = blk.in[l];
      alone.Solve(cfg, 1);
      if (!Same(o, alone.out[0])) {
        std::fprintf(stderr, "problem %ld: lane %d of %d differs from the problem alone\n", b, l,
                     k);
        return 1;
      }
    }
  }
  std::printf("fuzz_contact: %ld problems, statuses", count);
  for (long s : statuses) std::printf(" %ld", s);
  std::printf(" (converged, max iterations, -, infeasible, invalid, numerical)\n");
  return 0;
}
