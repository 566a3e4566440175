// A benchmark and A/B harness of the native grasp-margin LP kernel alone (no Python, no XLA):
// it runs the FFI handler's per-problem work (jaxstab::SolveBatch, which ffi.cc calls) over
// a batch written by tools/lp_dump.py, so callgrind can count its instructions
// deterministically on a loaded machine, and writes the answers for an A/B comparison.
//
//   tools/lp_bench.sh BINARY    (g++ with setup.py's AVX2 flags, the LP kernel's sources and this)
//   BINARY IN.bin [reps [threads [OUT.bin]]]
//
// reps: the batch is solved that many times (timing); threads: split as ffi.cc does (1 by
// default); OUT.bin: per problem margin, status, steps, w, torques, pu, pl, y, all as
// double (the kernel's double answers, before the cast to the input dtype; the timed runs
// write the input dtype as the FFI call does). -DLP_OLD builds it against a kernel from
// before SolveBatch existed (the per-problem loop of that ffi.cc, copied below).

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <thread>
#include <vector>

#include "margin_lp.h"
#if __has_include("parallel.h")
#include "parallel.h"  // (defines JAXSTAB_PARALLEL_CHUNKS where the split hands out chunks)
#endif

namespace {

template <typename T>
struct Data {
  int64_t N = 0, m = 0, n = 0;
  std::vector<T> G, JT, tlo, thi, wlo, whi, wext, toff;
};

template <typename TO>
struct Out {
  std::vector<TO> margin, w, torques, pu, pl, y;
  std::vector<int32_t> status, steps;
  Out(int64_t N, int64_t m, int64_t n)
      : margin(N), w(N * m), torques(N * n), pu(N * (n + m)), pl(N * (n + m)), y(N * 6),
        status(N), steps(N) {}
};

#ifdef LP_OLD
// The FFI handler's loop before SolveBatch (ffi.cc at dc9eeb2), outputs of type TO.
template <typename T, typename TO>
__attribute__((noinline)) void Range(const Data<T>& in, Out<TO>& o, int64_t begin, int64_t end,
                                     const jaxstab::LpConfig& cfg) {
  const int m = static_cast<int>(in.m), n = static_cast<int>(in.n), p = n + m;
  jaxstab::Workspace ws(m, n);
  const TO floor = std::numeric_limits<TO>::lowest();
  for (int64_t b = begin; b < end; ++b) {
    std::copy(&in.G[b * 6 * m], &in.G[(b + 1) * 6 * m], ws.G.begin());
    std::copy(&in.JT[b * n * m], &in.JT[(b + 1) * n * m], ws.JT.begin());
    std::copy(&in.tlo[b * n], &in.tlo[(b + 1) * n], ws.lo.begin());
    std::copy(&in.wlo[b * m], &in.wlo[(b + 1) * m], ws.lo.begin() + n);
    std::copy(&in.thi[b * n], &in.thi[(b + 1) * n], ws.hi.begin());
    std::copy(&in.whi[b * m], &in.whi[(b + 1) * m], ws.hi.begin() + n);
    std::copy(&in.wext[b * 6], &in.wext[(b + 1) * 6], ws.wext.begin());
    std::copy(&in.toff[b * n], &in.toff[(b + 1) * n], ws.toff.begin());
    ws.Solve(cfg);
    o.margin[b] = std::isfinite(ws.margin) ? static_cast<TO>(ws.margin) : floor;
    o.status[b] = ws.status;
    o.steps[b] = ws.steps;
    std::copy(ws.w.begin(), ws.w.end(), &o.w[b * m]);
    std::copy(ws.torques.begin(), ws.torques.end(), &o.torques[b * n]);
    std::copy(ws.pu.begin(), ws.pu.end(), &o.pu[b * p]);
    std::copy(ws.pl.begin(), ws.pl.end(), &o.pl[b * p]);
    std::copy(ws.y.begin(), ws.y.end(), &o.y[b * 6]);
  }
}
#else
// The harness's arrays as the kernel's batch buffers.
template <typename T, typename TO>
jaxstab::BatchIo<T, TO> IoOf(const Data<T>& in, Out<TO>& o) {
  return {in.G.data(),     in.JT.data(),  in.tlo.data(),     in.thi.data(),
          in.wlo.data(),   in.whi.data(), in.wext.data(),    in.toff.data(),
          o.margin.data(), o.w.data(),    o.torques.data(),  o.status.data(),
          o.steps.data(),  o.pu.data(),   o.pl.data(),       o.y.data()};
}

template <typename T, typename TO>
__attribute__((noinline)) void Range(const Data<T>& in, Out<TO>& o, int64_t begin, int64_t end,
                                     const jaxstab::LpConfig& cfg) {
  const jaxstab::BatchIo<T, TO> io = IoOf(in, o);
  jaxstab::SolveBatch<T, TO>(io, begin, end, static_cast<int>(in.m), static_cast<int>(in.n), cfg,
                             0.0, 0);
}
#endif

#ifdef JAXSTAB_PARALLEL_CHUNKS
// One thread's part of the split of ffi.cc: the chunks it takes.
template <typename T, typename TO>
__attribute__((noinline)) void RangeOfChunks(const Data<T>& in, Out<TO>& o,
                                             jaxstab::Chunks& chunks,
                                             const jaxstab::LpConfig& cfg) {
  const jaxstab::BatchIo<T, TO> io = IoOf(in, o);
  jaxstab::SolveBatch<T, TO>(io, chunks, static_cast<int>(in.m), static_cast<int>(in.n), cfg,
                             0.0, 0);
}
#endif

// LP_FAMILY=Q (environment): the batch read as families of Q consecutive problems that share
// everything but the external wrench (lp_dump.py --scene writes such batches), solved by
// jaxstab::SolveFamilyBatch (the shared data taken from each family's first problem); only
// margin, status and steps are written then.
int64_t FamilySize() {
  const char* env = std::getenv("LP_FAMILY");
  return env ? std::max<int64_t>(0, std::atoll(env)) : 0;
}

template <typename T, typename TO>
__attribute__((noinline)) void FamilyRange(const Data<T>& in, Out<TO>& o, int64_t q,
                                           jaxstab::Chunks& chunks, const jaxstab::LpConfig& cfg,
                                           const std::vector<T>* shared) {
  const jaxstab::FamilyIo<T, TO> io{shared[0].data(), shared[1].data(), shared[2].data(),
                                    shared[3].data(), shared[4].data(), shared[5].data(),
                                    in.wext.data(),   shared[6].data(), q,
                                    o.margin.data(),  o.status.data(),  o.steps.data()};
  jaxstab::SolveFamilyBatch<T, TO>(io, chunks, static_cast<int>(in.m), static_cast<int>(in.n),
                                   cfg);
}

template <typename T, typename TO>
void RunFamily(const Data<T>& in, Out<TO>& o, int threads, int64_t q,
               const jaxstab::LpConfig& cfg) {
  const int64_t C = in.N / q, m = in.m, n = in.n;
  std::vector<T> shared[7];
  auto take = [&](std::vector<T>& dst, const std::vector<T>& src, int64_t per) {
    dst.resize(C * per);
    for (int64_t c = 0; c < C; ++c)
      std::copy(&src[c * q * per], &src[c * q * per] + per, &dst[c * per]);
  };
  take(shared[0], in.G, 6 * m);
  take(shared[1], in.JT, n * m);
  take(shared[2], in.tlo, n);
  take(shared[3], in.thi, n);
  take(shared[4], in.wlo, m);
  take(shared[5], in.whi, m);
  take(shared[6], in.toff, n);
  jaxstab::SplitOverThreads(C, threads, std::max<int64_t>(1, 64 / q), [&](jaxstab::Chunks& ch) {
    FamilyRange<T, TO>(in, o, q, ch, cfg, shared);
  });
}

template <typename T, typename TO>
void Run(const Data<T>& in, Out<TO>& o, int threads) {
  jaxstab::LpConfig cfg;
  cfg.max_steps = 500;
  cfg.tol = std::numeric_limits<T>::epsilon() > 1e-10 ? 1e-5 : 1e-10;  // the Python defaults
  cfg.eps_in = std::numeric_limits<T>::epsilon();
  cfg.tiny_in = std::numeric_limits<T>::min();
  if (const int64_t q = FamilySize(); q > 0) {
    if (in.N % q) {
      std::fprintf(stderr, "LP_FAMILY=%ld does not divide the batch\n", static_cast<long>(q));
      std::exit(2);
    }
    return RunFamily<T, TO>(in, o, threads, q, cfg);
  }
#ifdef JAXSTAB_PARALLEL_CHUNKS
  // the split of ffi.cc (its kMinPerThread)
  jaxstab::SplitOverThreads(in.N, threads, 64, [&](jaxstab::Chunks& chunks) {
    RangeOfChunks<T, TO>(in, o, chunks, cfg);
  });
#else  // a tree from before the chunks: contiguous parts, one per thread, as its ffi.cc
  const int64_t per = (in.N + threads - 1) / threads;
  std::vector<std::thread> pool;
  for (int t = 1; t < threads; ++t) {
    const int64_t b = t * per, e = std::min(in.N, (t + 1) * per);
    if (b < e) pool.emplace_back([&, b, e] { Range<T, TO>(in, o, b, e, cfg); });
  }
  Range<T, TO>(in, o, 0, std::min(in.N, per), cfg);
  for (auto& th : pool) th.join();
#endif
}

template <typename T>
int Main(FILE* f, int64_t N, int64_t m, int64_t n, int reps, int threads, const char* out_path) {
  Data<T> in;
  in.N = N; in.m = m; in.n = n;
  auto read = [&](std::vector<T>& v, int64_t per) {
    v.resize(N * per);
    return std::fread(v.data(), sizeof(T), v.size(), f) == v.size();
  };
  if (!(read(in.G, 6 * m) && read(in.JT, n * m) && read(in.tlo, n) && read(in.thi, n) &&
        read(in.wlo, m) && read(in.whi, m) && read(in.wext, 6) && read(in.toff, n))) {
    std::fprintf(stderr, "short input\n");
    return 1;
  }
  if (out_path) {  // answers in double
    Out<double> o(N, m, n);
    Run<T, double>(in, o, threads);
    FILE* g = std::fopen(out_path, "wb");
    if (!g) return 1;
    const int64_t p = n + m;
    for (int64_t b = 0; b < N; ++b) {
      const double st[2] = {static_cast<double>(o.status[b]), static_cast<double>(o.steps[b])};
      std::fwrite(&o.margin[b], sizeof(double), 1, g);
      std::fwrite(st, sizeof(double), 2, g);
      std::fwrite(&o.w[b * m], sizeof(double), m, g);
      std::fwrite(&o.torques[b * n], sizeof(double), n, g);
      std::fwrite(&o.pu[b * p], sizeof(double), p, g);
      std::fwrite(&o.pl[b * p], sizeof(double), p, g);
      std::fwrite(&o.y[b * 6], sizeof(double), 6, g);
    }
    std::fclose(g);
    return 0;
  }
  Out<T> o(N, m, n);
  double best = 1e300;
  long steps = 0;
  for (int r = 0; r < reps; ++r) {
    const auto t0 = std::chrono::steady_clock::now();
    Run<T, T>(in, o, threads);
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    best = std::min(best, s);
    std::printf("rep %d: %.3f us/LP\n", r, 1e6 * s / N);
  }
  for (int64_t b = 0; b < N; ++b) steps += o.steps[b];
  std::printf("best %.3f us/LP over %d reps, %d threads; %.2f steps/LP\n", 1e6 * best / N, reps,
              threads, static_cast<double>(steps) / N);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) {
    std::fprintf(stderr, "usage: %s IN.bin [reps [threads [OUT.bin]]]\n", argv[0]);
    return 2;
  }
  FILE* f = std::fopen(argv[1], "rb");
  if (!f) return 1;
  int32_t head[2];
  int64_t dims[3];
  if (std::fread(head, 4, 2, f) != 2 || std::fread(dims, 8, 3, f) != 3 || head[0] != 0x4c504231) {
    std::fprintf(stderr, "not an lp_dump.py file\n");
    return 1;
  }
  const int reps = argc > 2 ? std::atoi(argv[2]) : 1;
  const int threads = argc > 3 ? std::max(1, std::atoi(argv[3])) : 1;
  const char* out = argc > 4 ? argv[4] : nullptr;
  const int rc = head[1] == 4 ? Main<float>(f, dims[0], dims[1], dims[2], reps, threads, out)
                              : Main<double>(f, dims[0], dims[1], dims[2], reps, threads, out);
  std::fclose(f);
  return rc;
}
