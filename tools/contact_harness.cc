// A benchmark and A/B harness of the native contact-margin kernel alone (no Python, no XLA):
// it runs the FFI handler's per-thread work (jaxstab::SolveContactChunks over the split of
// contact_ffi.cc) over a batch written by tools/contact_dump.py, so callgrind can count its
// instructions deterministically on a loaded machine, and writes the answers for an A/B
// comparison (tools/contact_compare.py).
//
//   tools/contact_bench.sh BINARY [TREE]
//   BINARY IN.bin [reps [threads [OUT.bin]]]
//
// reps: the batch is solved that many times (timing; the median per problem is printed);
// threads: split as contact_ffi.cc does (1 by default); OUT.bin: per problem s, status,
// iterations, forces, wrenches, x, y, lam_cone, lam_rows, all as double (computed from
// float64 outputs whatever the input dtype).

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <limits>
#include <thread>
#include <vector>

#include "contact_socp.h"
#include "parallel.h"

namespace {

template <typename T>
struct Batch {
  int64_t N = 0, c = 0, m = 0, n = 0, fmax = 0, sides = 0;
  std::vector<T> pts, nrm, mu, wext, ref, fm, G, wlo, whi, JT, tlo, thi, toff;
};

template <typename T>
bool ReadAll(FILE* f, Batch<T>& b) {
  const int64_t N = b.N, c = b.c, m = b.m, n = b.n;
  bool ok = true;
  auto rd = [&](std::vector<T>& v, int64_t per) {
    v.resize(static_cast<size_t>(N * per));
    ok &= std::fread(v.data(), sizeof(T), v.size(), f) == v.size();
  };
  rd(b.pts, 3 * c);
  rd(b.nrm, 3 * c);
  rd(b.mu, c);
  rd(b.wext, 6);
  rd(b.ref, 3);
  rd(b.fm, c);
  rd(b.G, 6 * m);
  rd(b.wlo, m);
  rd(b.whi, m);
  rd(b.JT, n * m);
  rd(b.tlo, n);
  rd(b.thi, n);
  rd(b.toff, n);
  return ok;
}

template <typename T, typename TO>
struct Outs {
  std::vector<TO> s, forces, wrenches, x, y, lam_cone, lam_rows;
  std::vector<int32_t> status, iters;
  Outs(const Batch<T>& b) {
    const int64_t N = b.N, c = b.c, m = b.m, n = b.n, kc = b.sides > 0 ? b.sides : 3;
    s.resize(N);
    forces.resize(N * 3 * c);
    wrenches.resize(N * m);
    x.resize(N * (3 * c + m + 1));
    y.resize(N * 6);
    lam_cone.resize(N * kc * c);
    lam_rows.resize(N * (c + 1 + 2 * m + 2 * n));
    status.resize(N);
    iters.resize(N);
  }
};

// The input read as TI (the file's type), solved with outputs of type TO.
template <typename TI, typename TO>
void Run(const Batch<TI>& b, Outs<TI, TO>& o, int threads) {
  static_assert(sizeof(TI) == sizeof(TO), "the kernel's input and output types agree");
  jaxstab::ContactConfig cfg;
  cfg.sides = static_cast<int>(b.sides);
  cfg.tiny_in = std::numeric_limits<TI>::min();
  jaxstab::ContactIo<TI> io{b.pts.data(), b.nrm.data(), b.mu.data(), b.wext.data(),
                            b.ref.data(), b.fm.data(), b.G.data(), b.wlo.data(),
                            b.whi.data(), b.JT.data(), b.tlo.data(), b.thi.data(),
                            b.toff.data(), o.s.data(), o.forces.data(), o.wrenches.data(),
                            o.x.data(), o.y.data(), o.lam_cone.data(), o.lam_rows.data(),
                            o.status.data(), o.iters.data()};
#ifdef JAXSTAB_PARALLEL_CHUNKS  // the split of contact_ffi.cc (its kMinPerThread)
  jaxstab::SplitOverThreads(b.N, threads, 16, [&](jaxstab::Chunks& chunks) {
    jaxstab::SolveContactChunks<TI>(chunks, static_cast<int>(b.c), static_cast<int>(b.m),
                                    static_cast<int>(b.n), b.fmax != 0, cfg, io);
  });
#else  // a tree from before the chunks
  jaxstab::SplitOverThreads(b.N, threads, 16, [&](int64_t begin, int64_t end) {
    jaxstab::SolveContactRange<TI>(begin, end, static_cast<int>(b.c), static_cast<int>(b.m),
                                   static_cast<int>(b.n), b.fmax != 0, cfg, io);
  });
#endif
}

template <typename T>
int Main(FILE* f, Batch<T>& b, int reps, int threads, const char* out) {
  if (!ReadAll(f, b)) {
    std::fprintf(stderr, "short file\n");
    return 1;
  }
  Outs<T, T> o(b);
  std::vector<double> times;
  for (int r = 0; r < reps; ++r) {
    const auto t0 = std::chrono::steady_clock::now();
    Run(b, o, threads);
    times.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count());
  }
  std::sort(times.begin(), times.end());
  long it = 0;
  for (int32_t v : o.iters) it += v;
  std::printf("%ld problems, %d reps, %d threads: median %.3f us/problem, %.2f iterations\n",
              static_cast<long>(b.N), reps, threads, 1e6 * times[times.size() / 2] / b.N,
              static_cast<double>(it) / b.N);
  if (out) {
    FILE* g = std::fopen(out, "wb");
    if (!g) return 1;
    const int64_t c = b.c, m = b.m, n = b.n, kc = b.sides > 0 ? b.sides : 3;
    std::vector<double> row;
    for (int64_t i = 0; i < b.N; ++i) {
      row.clear();
      row.push_back(o.s[i]);
      row.push_back(o.status[i]);
      row.push_back(o.iters[i]);
      auto put = [&](const std::vector<T>& v, int64_t per) {
        for (int64_t k = 0; k < per; ++k) row.push_back(v[i * per + k]);
      };
      put(o.forces, 3 * c);
      put(o.wrenches, m);
      put(o.x, 3 * c + m + 1);
      put(o.y, 6);
      put(o.lam_cone, kc * c);
      put(o.lam_rows, c + 1 + 2 * m + 2 * n);
      std::fwrite(row.data(), sizeof(double), row.size(), g);
    }
    std::fclose(g);
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) {
    std::fprintf(stderr, "usage: %s IN.bin [reps [threads [OUT.bin]]]\n", argv[0]);
    return 2;
  }
  FILE* f = std::fopen(argv[1], "rb");
  int32_t head[2];
  int64_t dims[6];
  if (!f || std::fread(head, 4, 2, f) != 2 || std::fread(dims, 8, 6, f) != 6 ||
      head[0] != 0x43504231) {
    std::fprintf(stderr, "not a contact_dump.py file: %s\n", argv[1]);
    return 1;
  }
  const int reps = argc > 2 ? std::atoi(argv[2]) : 1;
  const int threads = argc > 3 ? std::atoi(argv[3]) : 1;
  const char* out = argc > 4 ? argv[4] : nullptr;
  auto fill = [&](auto& b) {
    b.N = dims[0], b.c = dims[1], b.m = dims[2], b.n = dims[3], b.fmax = dims[4],
    b.sides = dims[5];
  };
  if (head[1] == 4) {
    Batch<float> b;
    fill(b);
    return Main(f, b, reps, threads, out);
  }
  Batch<double> b;
  fill(b);
  return Main(f, b, reps, threads, out);
}
