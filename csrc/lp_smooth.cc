// The smooth margin (jaxstab.smooth_margin) of one problem, after its LP: Workspace::Smooth
// (margin_lp.h says what it computes) and the soft minimum it maximizes (SoftMin). It runs on
// the runtime sizes (the <0, 0> instances of lp_simplex.h's MinSlack, Answers and
// BalanceMultipliers), after either path of the batch (margin_lp.cc) has solved the LP.

#include "margin_lp.h"
#include "isa_probe.h"
#include "lp_common.h"
#include "lp_simplex.h"

#include <algorithm>
#include <cmath>
#include <limits>

namespace jaxstab {

// The soft minimum f(z) = gmin - T log sum_j exp(-(g_j - gmin) / T) of the normalized slacks
// g (upper, lower rows and the cap 1) at z; its weights e_j / sum into wu, wl.
double Workspace::SoftMin(const double* z, double temperature, double* wu_out, double* wl_out) {
  const double gmin = MinSlack<0, 0>(z);   // (leaves B z in bz)
  double sum = std::exp(-(1.0 - gmin) / temperature);
  for (int i = 0; i < p; ++i) {
    wu_out[i] = std::exp(-(hu[i] - bz[i] - gmin) / temperature);
    wl_out[i] = std::exp(-(hl[i] + bz[i] - gmin) / temperature);
    sum += wu_out[i] + wl_out[i];
  }
  const double inv = 1.0 / sum;
  for (int i = 0; i < p; ++i) { wu_out[i] *= inv; wl_out[i] *= inv; }
  return gmin - temperature * std::log(sum);
}

void Workspace::Smooth(const LpConfig& cfg, double temperature, int64_t newton_iterations) {
  if (status == kInvalidInput || status == kInfeasible) return;
  const int32_t lp_status = status;
  const double T = temperature;
  double* z = x.data();  // the LP's solution (or its last feasible point)
  double f = SoftMin(z, T, wu.data(), wl.data());
  double lm = 1e-6;
  for (int64_t it = 0; it < newton_iterations && d > 0; ++it) {
    // gradient: sum (pl - pu) B_i; Hessian of -f: (sum (pu + pl) B_i B_i^T - g g^T) / T
    for (int a = 0; a < d; ++a) {
      const double* ba = B.data() + (a * p);
      double acc = 0.0;
      for (int i = 0; i < p; ++i) acc += (wl[i] - wu[i]) * ba[i];
      g[a] = acc;
    }
    double diag_max = 0.0;
    for (int a = 0; a < d; ++a) {
      const double* ba = B.data() + (a * p);
      for (int b = a; b < d; ++b) {
        const double* bb = B.data() + (b * p);
        double acc = 0.0;
        for (int i = 0; i < p; ++i) acc += (wu[i] + wl[i]) * ba[i] * bb[i];
        H[a * d + b] = H[b * d + a] = (acc - g[a] * g[b]) / T;
      }
      diag_max = std::max(diag_max, H[a * d + a]);
    }
    const double floor = 1e-12 * diag_max + 1e3 * std::numeric_limits<double>::min();
    for (int a = 0; a < d; ++a) H[a * d + a] += lm * diag_max + floor;
    // Cholesky in place (lower), pivots floored, then H dz = g into zt.
    for (int a = 0; a < d; ++a) {
      for (int b = 0; b <= a; ++b) {
        double acc = H[a * d + b];
        for (int k = 0; k < b; ++k) acc -= H[a * d + k] * H[b * d + k];
        if (a == b) H[a * d + a] = std::sqrt(std::max(acc, floor));
        else H[a * d + b] = acc / H[b * d + b];
      }
    }
    for (int a = 0; a < d; ++a) {
      double acc = g[a];
      for (int k = 0; k < a; ++k) acc -= H[a * d + k] * zt[k];
      zt[a] = acc / H[a * d + a];
    }
    for (int a = d - 1; a >= 0; --a) {
      double acc = zt[a];
      for (int k = a + 1; k < d; ++k) acc -= H[k * d + a] * zt[k];
      zt[a] = acc / H[a * d + a];
    }
    double decrement = 0.0;
    for (int a = 0; a < d; ++a) decrement += g[a] * zt[a];
    // backtracking: the best of four step lengths that improves f; a shorter step displaces
    // a longer improving one only by more than round-off (near the maximum the four values
    // tie to a few ulps, and the full Newton step is the one to take, not the lucky ulp)
    double fbest = f;
    bool improved = false;
    const double tie = 16.0 * std::numeric_limits<double>::epsilon() * (1.0 + std::fabs(f));
    for (double alpha : {1.0, 0.5, 0.25, 0.125}) {
      for (int a = 0; a < d; ++a) zbest[a] = z[a] + alpha * zt[a];
      const double ft = SoftMin(zbest.data(), T, wub.data(), wlb.data());
      if (std::isfinite(ft) && ft > (improved ? fbest + tie : fbest)) {
        fbest = ft;
        improved = true;
        std::copy(zbest.begin(), zbest.end(), row.begin());  // keep the step (nv > d)
        std::swap(wub, wu);
        std::swap(wlb, wl);
      }
    }
    if (improved) {
      std::copy(row.begin(), row.begin() + d, z);
      f = fbest;
    }
    lm = improved ? std::max(lm * 0.25, 1e-12) : lm * 16.0;
    if (decrement <= cfg.tol * (1.0 + std::fabs(f)) || lm > 1e8) break;
  }
  if (d == 0) f = SoftMin(z, T, wu.data(), wl.data());
  margin = f;
  std::copy(wu.begin(), wu.end(), pu.begin());
  std::copy(wl.begin(), wl.end(), pl.begin());
  Answers<0, 0>(false);            // w, torques of the maximizer (multipliers kept: pu, pl above)
  std::copy(wu.begin(), wu.end(), pu.begin());
  std::copy(wl.begin(), wl.end(), pl.begin());
  BalanceMultipliers<0, 0>();
  status = lp_status == kRankDeficient ? kRankDeficient : kConverged;
}

}  // namespace jaxstab

JAXSTAB_ISA_PROBE(lp_smooth)
