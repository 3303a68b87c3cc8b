// marionette/core/parallel.hpp: the only place OpenMP appears.
//
// parallel_for(begin, end, grain, fn) splits [begin, end) into contiguous chunks, one per thread, and
// calls fn(chunk_begin, chunk_end). The split depends only on the range and the thread count, so a
// kernel that reduces per chunk and sums the chunks in order is deterministic for a fixed thread count.
// Work smaller than `grain` items runs serially on the calling thread. Nested calls run serially.
#pragma once
#include <algorithm>
#include <functional>

#include "../config.hpp"

#ifdef _OPENMP
#include <omp.h>
#endif

namespace marionette {

inline int num_threads() {
#ifdef _OPENMP
  return omp_get_max_threads();
#else
  return 1;
#endif
}

inline void set_num_threads(int n) {
#ifdef _OPENMP
  omp_set_num_threads(n < 1 ? 1 : n);
#else
  (void)n;
#endif
}

inline bool in_parallel() {
#ifdef _OPENMP
  return omp_in_parallel() != 0;
#else
  return false;
#endif
}

// Number of chunks parallel_for will use for a range of n items.
inline int parallel_chunks(index_t n, index_t grain = 1) {
  if (n <= 0) return 0;
  if (in_parallel() || n <= grain) return 1;
  return int(std::min<index_t>(num_threads(), (n + grain - 1) / std::max<index_t>(grain, 1)));
}

// fn(chunk_begin, chunk_end, chunk_index)
template <class F>
void parallel_for_chunks(index_t begin, index_t end, index_t grain, const F& fn) {
  index_t n = end - begin;
  int chunks = parallel_chunks(n, grain);
  if (chunks <= 1) {
    if (n > 0) fn(begin, end, 0);
    return;
  }
#ifdef _OPENMP
#pragma omp parallel for num_threads(chunks) schedule(static, 1)
#endif
  for (int c = 0; c < chunks; ++c) {
    index_t b = begin + n * c / chunks, e = begin + n * (c + 1) / chunks;
    if (b < e) fn(b, e, c);
  }
}

template <class F>
void parallel_for(index_t begin, index_t end, index_t grain, const F& fn) {
  parallel_for_chunks(begin, end, grain, [&](index_t b, index_t e, int) { fn(b, e); });
}

}  // namespace marionette
