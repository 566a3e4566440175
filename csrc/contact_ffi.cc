// XLA FFI handlers of the native contact-margin kernel (contact_socp.h).
//
// jaxstab_contact_margin_f32 / _f64: the contact problem of a whole batch. Inputs, batch-first,
// every leading axis a batch axis (vmap's "broadcast_all" adds them), c contacts, m grip-wrench
// variables (0 without grips), n torque rows (0 without):
//   points, normals (..., c, 3), friction (..., c), external_wrench (..., 6),
//   reference_point (..., 3), max_normal_force (..., c) (read only with has_fmax),
//   grasp_matrix (..., 6, m), wrench_lo, wrench_hi (..., m), jacobian_t (..., n, m),
//   torque_lo, torque_hi, torque_offset (..., n), count (): int32, the leading problems to solve
//   (the others are padding that keeps the number of compiled shapes small; their outputs are
//   zero; any other shape of count, as vmap broadcasts it, means the whole batch)
// Outputs: s (...) the raw margin (-1e30 where infeasible or invalid), forces (..., c, 3),
//   wrenches (..., m), status (...) int32, iterations (...) int32, and the primal-dual point of
//   the JVP rule: x (..., 3c + m + 1) = (xi, u1, u2, w_hat, s), y (..., 6),
//   lam_cone (..., 3 or p, c), lam_rows (..., c + 1 + 2m + 2n) = (fmax, cap, bu, bl, tu, tl).
// Attributes: sides (int64: 0 exact cones, p >= 3 pyramids), max_iterations (int64),
//   tol (float64), threads (int64: 0 picks the core count), has_fmax (int64: 0 or 1).
//
// The batch is cut into chunks that the threads take in turn (parallel.h); each problem is
// solved on its own in double precision, so answers do not depend on the thread count or on
// which thread took which chunk, bit for bit.

#include <algorithm>
#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#include "contact_socp.h"
#include "isa_probe.h"
#include "parallel.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Problems per thread below which another thread is not worth its start-up.
constexpr int64_t kMinPerThread = 16;

template <ffi::DataType DT>
ffi::Error ContactImpl(ffi::Buffer<DT> pts, ffi::Buffer<DT> nrm, ffi::Buffer<DT> mu,
                       ffi::Buffer<DT> wext, ffi::Buffer<DT> ref, ffi::Buffer<DT> fmax,
                       ffi::Buffer<DT> G, ffi::Buffer<DT> wlo, ffi::Buffer<DT> whi,
                       ffi::Buffer<DT> JT, ffi::Buffer<DT> tlo, ffi::Buffer<DT> thi,
                       ffi::Buffer<DT> toff, ffi::Buffer<ffi::S32> count, ffi::ResultBuffer<DT> s,
                       ffi::ResultBuffer<DT> forces, ffi::ResultBuffer<DT> wrenches,
                       ffi::ResultBuffer<ffi::S32> status, ffi::ResultBuffer<ffi::S32> iters,
                       ffi::ResultBuffer<DT> x, ffi::ResultBuffer<DT> y,
                       ffi::ResultBuffer<DT> lam_cone, ffi::ResultBuffer<DT> lam_rows,
                       int64_t sides, int64_t max_iterations, double tol, int64_t threads,
                       int64_t has_fmax) {
  using T = ffi::NativeType<DT>;
  const auto pd = pts.dimensions();
  if (pd.size() < 2 || pd[pd.size() - 1] != 3 || pd[pd.size() - 2] < 1)
    return ffi::Error::InvalidArgument("points: expected shape (..., c, 3) with c >= 1");
  const int64_t c = pd[pd.size() - 2];
  const auto gd = G.dimensions();
  if (gd.size() < 2 || gd[gd.size() - 2] != 6 || gd[gd.size() - 1] % 6 != 0)
    return ffi::Error::InvalidArgument("grasp_matrix: expected shape (..., 6, 6k)");
  const int64_t m = gd[gd.size() - 1];
  const auto jd = JT.dimensions();
  if (jd.size() < 2 || jd[jd.size() - 1] != m)
    return ffi::Error::InvalidArgument("jacobian_t: expected shape (..., n, m)");
  const int64_t n = jd[jd.size() - 2];
  if (sides != 0 && sides < 3) return ffi::Error::InvalidArgument("sides: expected 0 or >= 3");
  if (max_iterations < 1) return ffi::Error::InvalidArgument("max_iterations: expected >= 1");
  const int64_t batch = static_cast<int64_t>(pts.element_count()) / (3 * c);
  const int64_t kc = sides > 0 ? sides : 3;
  auto expect = [batch](size_t got, int64_t per, const char* name) -> std::string {
    if (static_cast<int64_t>(got) != batch * per)
      return std::string(name) + ": element count does not match the batch";
    return std::string();
  };
  for (const std::string& e :
       {expect(nrm.element_count(), 3 * c, "normals"), expect(mu.element_count(), c, "friction"),
        expect(wext.element_count(), 6, "external_wrench"),
        expect(ref.element_count(), 3, "reference_point"),
        expect(fmax.element_count(), c, "max_normal_force"),
        expect(G.element_count(), 6 * m, "grasp_matrix"),
        expect(wlo.element_count(), m, "wrench_lo"), expect(whi.element_count(), m, "wrench_hi"),
        expect(JT.element_count(), n * m, "jacobian_t"),
        expect(tlo.element_count(), n, "torque_lo"), expect(thi.element_count(), n, "torque_hi"),
        expect(toff.element_count(), n, "torque_offset"), expect(s->element_count(), 1, "s"),
        expect(forces->element_count(), 3 * c, "forces"),
        expect(wrenches->element_count(), m, "wrenches"),
        expect(status->element_count(), 1, "status"),
        expect(iters->element_count(), 1, "iterations"),
        expect(x->element_count(), 3 * c + m + 1, "x"), expect(y->element_count(), 6, "y"),
        expect(lam_cone->element_count(), kc * c, "lam_cone"),
        expect(lam_rows->element_count(), c + 1 + 2 * m + 2 * n, "lam_rows")})
    if (!e.empty()) return ffi::Error::InvalidArgument(e);
  int64_t solve = batch;
  if (count.element_count() == 1)
    solve = std::max<int64_t>(0, std::min<int64_t>(batch, count.typed_data()[0]));
  if (solve < batch) {
    auto zero = [&](auto* out, int64_t per) {
      std::fill(out + solve * per, out + batch * per, 0);
    };
    zero(s->typed_data(), 1);
    zero(forces->typed_data(), 3 * c);
    zero(wrenches->typed_data(), m);
    zero(status->typed_data(), 1);
    zero(iters->typed_data(), 1);
    zero(x->typed_data(), 3 * c + m + 1);
    zero(y->typed_data(), 6);
    zero(lam_cone->typed_data(), kc * c);
    zero(lam_rows->typed_data(), c + 1 + 2 * m + 2 * n);
  }
  if (solve == 0) return ffi::Error::Success();

  jaxstab::ContactConfig cfg;
  cfg.sides = static_cast<int>(sides);
  cfg.max_iterations = static_cast<int>(std::min<int64_t>(max_iterations, 1 << 20));
  cfg.tol = tol;
  cfg.tiny_in = std::numeric_limits<T>::min();
  jaxstab::ContactIo<T> io{pts.typed_data(),      nrm.typed_data(),       mu.typed_data(),
                           wext.typed_data(),     ref.typed_data(),       fmax.typed_data(),
                           G.typed_data(),        wlo.typed_data(),       whi.typed_data(),
                           JT.typed_data(),       tlo.typed_data(),       thi.typed_data(),
                           toff.typed_data(),     s->typed_data(),        forces->typed_data(),
                           wrenches->typed_data(), x->typed_data(),       y->typed_data(),
                           lam_cone->typed_data(), lam_rows->typed_data(), status->typed_data(),
                           iters->typed_data()};
  jaxstab::SplitOverThreads(solve, threads, kMinPerThread, [&](jaxstab::Chunks& chunks) {
    jaxstab::SolveContactChunks<T>(chunks, static_cast<int>(c), static_cast<int>(m),
                                   static_cast<int>(n), has_fmax != 0, cfg, io);
  });
  return ffi::Error::Success();
}

}  // namespace

#define JAXSTAB_CONTACT_BINDING(DT)                 \
  ffi::Ffi::Bind()                                  \
      .Arg<ffi::Buffer<DT>>() /* points */          \
      .Arg<ffi::Buffer<DT>>() /* normals */         \
      .Arg<ffi::Buffer<DT>>() /* friction */        \
      .Arg<ffi::Buffer<DT>>() /* external_wrench */ \
      .Arg<ffi::Buffer<DT>>() /* reference_point */ \
      .Arg<ffi::Buffer<DT>>() /* max_normal_force */ \
      .Arg<ffi::Buffer<DT>>() /* grasp_matrix */    \
      .Arg<ffi::Buffer<DT>>() /* wrench_lo */       \
      .Arg<ffi::Buffer<DT>>() /* wrench_hi */       \
      .Arg<ffi::Buffer<DT>>() /* jacobian_t */      \
      .Arg<ffi::Buffer<DT>>() /* torque_lo */       \
      .Arg<ffi::Buffer<DT>>() /* torque_hi */       \
      .Arg<ffi::Buffer<DT>>() /* torque_offset */   \
      .Arg<ffi::Buffer<ffi::S32>>() /* count */     \
      .Ret<ffi::Buffer<DT>>() /* s */               \
      .Ret<ffi::Buffer<DT>>() /* forces */          \
      .Ret<ffi::Buffer<DT>>() /* wrenches */        \
      .Ret<ffi::Buffer<ffi::S32>>() /* status */    \
      .Ret<ffi::Buffer<ffi::S32>>() /* iterations */ \
      .Ret<ffi::Buffer<DT>>() /* x */               \
      .Ret<ffi::Buffer<DT>>() /* y */               \
      .Ret<ffi::Buffer<DT>>() /* lam_cone */        \
      .Ret<ffi::Buffer<DT>>() /* lam_rows */        \
      .Attr<int64_t>("sides")                       \
      .Attr<int64_t>("max_iterations")              \
      .Attr<double>("tol")                          \
      .Attr<int64_t>("threads")                     \
      .Attr<int64_t>("has_fmax")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxstabContactMarginF32, ContactImpl<ffi::F32>,
                              JAXSTAB_CONTACT_BINDING(ffi::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxstabContactMarginF64, ContactImpl<ffi::F64>,
                              JAXSTAB_CONTACT_BINDING(ffi::F64));

JAXSTAB_ISA_PROBE(contact_ffi)
