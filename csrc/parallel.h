// The thread split shared by the native kernels' batch entry points.
#ifndef JAXSTAB_PARALLEL_H_
#define JAXSTAB_PARALLEL_H_

#include <algorithm>
#include <cstdint>
#include <thread>
#include <vector>

namespace jaxstab {

// Runs fn(begin, end) over [0, n) in contiguous parts of ceil(n / k) items on k threads (the
// caller's thread takes the first part): k = `threads` (0 or less: the core count), fewer
// where a part would hold under `min_per_thread` items (a thread costs more than it saves
// there). Each item is computed on its own, so the answers do not depend on k.
template <typename Fn>
void SplitOverThreads(int64_t n, int64_t threads, int64_t min_per_thread, Fn fn) {
  int64_t k = threads > 0 ? threads : std::max<int64_t>(1, std::thread::hardware_concurrency());
  k = std::max<int64_t>(1, std::min(k, n / min_per_thread));
  std::vector<std::thread> pool;
  pool.reserve(static_cast<size_t>(k - 1));
  const int64_t per = (n + k - 1) / k;
  for (int64_t t = 1; t < k; ++t) {
    const int64_t begin = t * per, end = std::min(n, (t + 1) * per);
    if (begin < end) pool.emplace_back(fn, begin, end);
  }
  fn(int64_t{0}, std::min(n, per));
  for (auto& th : pool) th.join();
}

}  // namespace jaxstab

#endif  // JAXSTAB_PARALLEL_H_
