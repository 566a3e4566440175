// The thread split shared by the native kernels' batch entry points.
#ifndef JAXSTAB_PARALLEL_H_
#define JAXSTAB_PARALLEL_H_

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <thread>
#include <vector>

// (for the tools that build against older trees too: this split hands out Chunks)
#define JAXSTAB_PARALLEL_CHUNKS 1

namespace jaxstab {

// Chunks per thread of a split: a call ends at most about one chunk after its fastest thread
// could, so a core slowed by the host (or a run of hard problems in one part of the batch)
// holds the call up by about 1 / kChunksPerThread of its share instead of all of it.
constexpr int64_t kChunksPerThread = 8;
// Chunks hold whole blocks of this many items (the kernels' SIMD lanes), the last one aside.
constexpr int64_t kChunkAlign = 4;

// The items [begin, end) cut into chunks that the threads of one split take in turn.
class Chunks {
 public:
  Chunks(int64_t begin, int64_t end, int64_t chunk)
      : next_(begin), end_(end), chunk_(std::max<int64_t>(1, chunk)) {}

  // The next chunk [*b, *e) that no thread has taken yet; false when none is left.
  bool Next(int64_t* b, int64_t* e) {
    const int64_t at = next_.fetch_add(chunk_, std::memory_order_relaxed);
    if (at >= end_) return false;
    *b = at;
    *e = std::min(end_, at + chunk_);
    return true;
  }

 private:
  std::atomic<int64_t> next_;
  const int64_t end_, chunk_;
};

// Runs body(chunks) on k threads (the caller's among them) over the items [0, n): k =
// `threads` (0 or less: the core count), fewer where a thread would hold under
// `min_per_thread` items (a thread costs more than it saves there). Each body takes chunks
// with chunks.Next until none is left. With k > 1 there are c chunks per thread, c as many of
// kChunksPerThread as chunks of about `min_per_thread` items allow (at least one), so that
// equal cores end together: the chunk count is k c (less where rounding the chunks up to
// whole blocks of kChunkAlign leaves the last ones empty). Every thread calls the same `body`
// (a lambda that captures by reference, as the kernels' entry points pass). Each item is
// computed on its own, so the answers depend neither on k nor on which thread took which
// chunk.
template <typename Body>
void SplitOverThreads(int64_t n, int64_t threads, int64_t min_per_thread, Body body) {
  if (n <= 0) return;
  min_per_thread = std::max<int64_t>(1, min_per_thread);
  int64_t k = threads > 0 ? threads : std::max<int64_t>(1, std::thread::hardware_concurrency());
  k = std::max<int64_t>(1, std::min(k, n / min_per_thread));
  int64_t chunk = n;
  if (k > 1) {
    const int64_t c = std::max<int64_t>(1, std::min(kChunksPerThread, n / (k * min_per_thread)));
    chunk = (n + k * c - 1) / (k * c);
    chunk = (chunk + kChunkAlign - 1) / kChunkAlign * kChunkAlign;
  }
  Chunks chunks(0, n, chunk);
  std::vector<std::thread> pool;
  pool.reserve(static_cast<size_t>(k - 1));
  for (int64_t t = 1; t < k; ++t) pool.emplace_back([&chunks, &body] { body(chunks); });
  body(chunks);
  for (auto& th : pool) th.join();
}

}  // namespace jaxstab

#endif  // JAXSTAB_PARALLEL_H_
