// marionette/core/storage.hpp: 64-byte aligned, reference-counted buffers from a caching allocator.
//
// Why a cache: on this machine first-touching fresh memory costs ~10 us per 4 KiB page (PERF.md), so a
// 64 MiB activation allocated fresh every training step costs ~150 ms of page faults, far more than the
// arithmetic on it. Freed memory is kept and handed out again; a training loop that allocates the same
// shapes every step reaches a steady state after its first step and stops growing.
//
// Two pools:
//   * small blocks (< 256 KiB): per-size free lists (multiples of 64 B below 64 KiB, of 4 KiB above), reused
//     only for the same size class;
//   * large blocks: one best-fit heap with splitting and coalescing, carved from a large reserved virtual
//     range (mmap PROT_NONE, committed in 64 MiB steps, advised as transparent huge pages). Any free range
//     can serve any request that fits, and neighbouring free blocks merge, so the resident memory follows
//     the peak of live bytes. (Exact-size free lists for large blocks hold, for every size, the most blocks
//     of that size ever live at once: measured on the paper configuration's stage-1 step, 10 GB resident for
//     a 6.6 GB live peak; see docs/BENCH.md, "Stage-1 training step".)
// Under AddressSanitizer, or when the range cannot be reserved, large blocks use aligned_alloc and exact-size
// free lists as small ones do (so ASan still sees every large buffer's bounds).
#pragma once
#include <sys/mman.h>

#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <map>
#include <memory>
#include <mutex>
#include <new>
#include <set>
#include <unordered_map>
#include <utility>
#include <vector>

#include "../config.hpp"
#include "error.hpp"

#if defined(__SANITIZE_ADDRESS__)
#define MARIONETTE_ALLOC_ASAN 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer)
#define MARIONETTE_ALLOC_ASAN 1
#endif
#endif

namespace marionette {

constexpr std::size_t kAlignment = 64;

namespace detail {

// One best-fit heap with splitting and coalescing over a reserved virtual range. [base, base + top) has been
// handed out at least once (committed, possibly resident); it is tiled by used blocks and free blocks (never
// two free ones adjacent). Every size is a multiple of the page size, so every block is page-aligned.
class Heap {
 public:
  static constexpr std::size_t kPage = 4096;
  static constexpr std::size_t kHugePage = std::size_t(2) << 20;
  static constexpr std::size_t kCommitStep = std::size_t(64) << 20;
  static constexpr std::size_t kMinSplit = std::size_t(256) << 10;  // smaller remainders stay with the block

  // Best fit: the smallest free block that holds sz (lowest address among equals), split if the rest is at
  // least kMinSplit; else the top is extended (taking in a free block that ends there). nullptr when the
  // range cannot be reserved or is exhausted (the caller falls back to aligned_alloc).
  void* allocate(std::size_t sz, std::size_t& cached) {
    if (!reserve()) return nullptr;
    auto fit = by_size_.lower_bound({sz, nullptr});
    if (fit != by_size_.end()) {
      char* p = fit->second;
      const std::size_t size = fit->first;
      remove_free(by_addr_.find(p), cached);
      if (size - sz >= kMinSplit) {
        add_free(p + sz, size - sz, cached);
        used_[p] = sz;
      } else {
        used_[p] = size;
      }
      return p;
    }
    char* p = base_ + top_;
    std::size_t have = 0;
    if (!by_addr_.empty()) {
      auto last = std::prev(by_addr_.end());
      if (last->first + last->second == base_ + top_) {
        p = last->first;
        have = last->second;
      }
    }
    if (!grow_top(top_ + (sz - have))) return nullptr;
    if (have) remove_free(by_addr_.find(p), cached);
    used_[p] = sz;
    return p;
  }
  // Returns p to the heap, merged with free neighbours; false if p is not one of this heap's blocks.
  bool free(char* p, std::size_t sz, std::size_t& cached) {
    auto u = used_.find(p);
    if (u == used_.end()) return false;
    MARIONETTE_ASSERT(u->second >= sz);
    (void)sz;
    std::size_t size = u->second;
    used_.erase(u);
    auto next = by_addr_.lower_bound(p);
    if (next != by_addr_.end() && next->first == p + size) {
      size += next->second;
      auto after = std::next(next);
      remove_free(next, cached);
      next = after;
    }
    if (next != by_addr_.begin()) {
      auto prev = std::prev(next);
      if (prev->first + prev->second == p) {
        p = prev->first;
        size += prev->second;
        remove_free(prev, cached);
      }
    }
    add_free(p, size, cached);
    return true;
  }
  // Gives the free ranges' memory back to the system (they stay reserved and fault in again, zeroed).
  void release() {
    for (const auto& [p, size] : by_addr_) madvise(p, size, MADV_DONTNEED);
  }
  // Reserves the range on first use; false if that failed (or under AddressSanitizer).
  bool available() { return reserve(); }
  std::size_t free_blocks() const { return by_addr_.size(); }
  std::size_t top() const { return top_; }  // bytes handed out at least once
  char* base() const { return base_; }

  Heap() = default;
  Heap(const Heap&) = delete;
  Heap& operator=(const Heap&) = delete;
  ~Heap() {
    if (map_) munmap(map_, map_len_);
  }

 private:
  bool reserve() {
#ifdef MARIONETTE_ALLOC_ASAN
    return false;
#else
    if (state_ == 0) {
      state_ = -1;
      // Address space only: PROT_NONE costs no memory and no commit charge. The largest that works.
      for (std::size_t want = std::size_t(1) << 38; want >= (std::size_t(1) << 32); want >>= 1) {
        void* r = mmap(nullptr, want + kHugePage, PROT_NONE, MAP_PRIVATE | MAP_ANONYMOUS | MAP_NORESERVE, -1, 0);
        if (r == MAP_FAILED) continue;
        map_ = r;
        map_len_ = want + kHugePage;
        const auto a = reinterpret_cast<std::uintptr_t>(r);
        base_ = reinterpret_cast<char*>((a + kHugePage - 1) / kHugePage * kHugePage);
        reserved_ = want;
        state_ = 1;
        break;
      }
    }
    return state_ == 1;
#endif
  }
  bool grow_top(std::size_t new_top) {
    if (new_top > reserved_) return false;
    if (new_top > committed_) {
      const std::size_t c = std::min(reserved_, (new_top + kCommitStep - 1) / kCommitStep * kCommitStep);
      if (mprotect(base_ + committed_, c - committed_, PROT_READ | PROT_WRITE) != 0) return false;
      madvise(base_ + committed_, c - committed_, MADV_HUGEPAGE);
      committed_ = c;
    }
    top_ = new_top;
    return true;
  }
  void add_free(char* p, std::size_t size, std::size_t& cached) {
    by_addr_.emplace(p, size);
    by_size_.emplace(size, p);
    cached += size;
  }
  void remove_free(std::map<char*, std::size_t>::iterator it, std::size_t& cached) {
    by_size_.erase({it->second, it->first});
    cached -= it->second;
    by_addr_.erase(it);
  }

  int state_ = 0;  // 0 not tried, 1 reserved, -1 unavailable
  void* map_ = nullptr;
  std::size_t map_len_ = 0;
  char* base_ = nullptr;
  std::size_t reserved_ = 0, committed_ = 0, top_ = 0;
  std::unordered_map<char*, std::size_t> used_;
  std::map<char*, std::size_t> by_addr_;
  std::set<std::pair<std::size_t, char*>> by_size_;
};

}  // namespace detail

class CachingAllocator {
 public:
  static CachingAllocator& instance() {
    static CachingAllocator* a = new CachingAllocator();  // never destroyed: buffers may outlive statics
    return *a;
  }

  void* allocate(std::size_t bytes) {
    const std::size_t sz = round_up(bytes);
    std::lock_guard<std::mutex> lock(mu_);
    void* p = nullptr;
    if (sz >= kLargeMin) p = heap_for(sz).allocate(sz, cached_bytes_);
    if (!p) p = list_allocate(sz);
    in_use_bytes_ += sz;
    if (in_use_bytes_ > peak_bytes_) peak_bytes_ = in_use_bytes_;
    return p;
  }

  void deallocate(void* p, std::size_t bytes) {
    if (!p) return;
    const std::size_t sz = round_up(bytes);
    std::lock_guard<std::mutex> lock(mu_);
    in_use_bytes_ -= sz;
    if (sz >= kLargeMin && heap_for(sz).free(static_cast<char*>(p), sz, cached_bytes_)) return;
    free_[sz].push_back(p);
    cached_bytes_ += sz;
  }

  // Gives cached memory back to the system: the small lists' blocks are freed, and the large heap's free
  // ranges are returned with MADV_DONTNEED (they stay reserved and fault in again, zeroed, when reused).
  void release_cache() {
    std::lock_guard<std::mutex> lock(mu_);
    for (auto& kv : free_)
      for (void* p : kv.second) std::free(p);
    cached_bytes_ -= list_cached_bytes();
    free_.clear();
    for (detail::Heap& h : heaps_) h.release();
  }

  std::size_t in_use_bytes() const { std::lock_guard<std::mutex> l(mu_); return in_use_bytes_; }
  // Bytes held for reuse (small lists plus the large heap's free ranges below its top).
  std::size_t cached_bytes() const { std::lock_guard<std::mutex> l(mu_); return cached_bytes_; }
  std::size_t peak_bytes() const { std::lock_guard<std::mutex> l(mu_); return peak_bytes_; }
  // Restarts peak_bytes() from the bytes in use now (to measure the peak of one phase, e.g. a step).
  void reset_peak() { std::lock_guard<std::mutex> l(mu_); peak_bytes_ = in_use_bytes_; }
  // Whether blocks of `bytes` come from a heap (false under AddressSanitizer, or if no range could be reserved).
  bool uses_heap(std::size_t bytes) {
    const std::size_t sz = round_up(bytes);
    std::lock_guard<std::mutex> l(mu_);
    return sz >= kLargeMin && heap_for(sz).available();
  }

 private:
  static constexpr std::size_t kLargeMin = std::size_t(256) << 10;  // heap threshold
  static constexpr std::size_t kBigMin = std::size_t(8) << 20;      // the second heap's threshold
  static constexpr std::size_t kPage = 4096;

  // Small classes: multiples of 64 B below 64 KiB, else of 4 KiB (every large block is a whole number of pages).
  static std::size_t round_up(std::size_t b) {
    if (b == 0) b = 1;
    const std::size_t step = b < (64u << 10) ? 64 : kPage;
    return (b + step - 1) / step * step;
  }

  // ---- exact-size free lists (small blocks; large ones too when the heap is unavailable) -------------
  void* list_allocate(std::size_t sz) {
    auto it = free_.find(sz);
    if (it != free_.end() && !it->second.empty()) {
      void* p = it->second.back();
      it->second.pop_back();
      cached_bytes_ -= sz;
      return p;
    }
    void* p = std::aligned_alloc(kAlignment, sz);
    if (!p) {  // retry once with nothing held back
      for (auto& kv : free_)
        for (void* q : kv.second) std::free(q);
      cached_bytes_ -= list_cached_bytes();
      free_.clear();
      p = std::aligned_alloc(kAlignment, sz);
    }
    if (!p) throw std::bad_alloc();
    if (sz >= detail::Heap::kHugePage) madvise(p, sz, MADV_HUGEPAGE);
    return p;
  }
  std::size_t list_cached_bytes() const {
    std::size_t n = 0;
    for (const auto& kv : free_) n += kv.first * kv.second.size();
    return n;
  }

  // ---- the large heaps ---------------------------------------------------------------------------
  // Two heaps, split by size, so that the many medium blocks (parameters, optimizer state, scratch) do not
  // leave holes between the big activations of a training step: [kLargeMin, kBigMin) and >= kBigMin.
  detail::Heap& heap_for(std::size_t sz) { return heaps_[sz >= kBigMin ? 1 : 0]; }

  mutable std::mutex mu_;
  std::map<std::size_t, std::vector<void*>> free_;
  std::size_t cached_bytes_ = 0, in_use_bytes_ = 0, peak_bytes_ = 0;
  detail::Heap heaps_[2];
};

// A typed, aligned, shared buffer. Tensors hold a shared_ptr<Storage<T>>.
template <class T>
class Storage {
 public:
  explicit Storage(index_t n) : n_(n) {
    data_ = static_cast<T*>(CachingAllocator::instance().allocate(sizeof(T) * std::size_t(n > 0 ? n : 1)));
  }
  ~Storage() { CachingAllocator::instance().deallocate(data_, sizeof(T) * std::size_t(n_ > 0 ? n_ : 1)); }
  Storage(const Storage&) = delete;
  Storage& operator=(const Storage&) = delete;
  T* data() { return data_; }
  const T* data() const { return data_; }
  index_t size() const { return n_; }

 private:
  T* data_ = nullptr;
  index_t n_ = 0;
};

}  // namespace marionette
