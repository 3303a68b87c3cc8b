// marionette/core/storage.hpp: 64-byte aligned, reference-counted buffers from a caching allocator.
//
// Why a cache: on this machine first-touching fresh memory costs ~10 us per 4 KiB page (PERF.md), so a
// 64 MiB activation allocated fresh every training step costs ~150 ms of page faults, far more than the
// arithmetic on it. Freed blocks go back to a per-size free list and are handed out again; a training
// loop that allocates the same shapes every step reaches a steady state after its first step and stops
// growing. Blocks of 2 MiB or more are advised as transparent huge pages.
#pragma once
#include <sys/mman.h>

#include <cstdlib>
#include <cstring>
#include <map>
#include <memory>
#include <mutex>
#include <new>
#include <vector>

#include "../config.hpp"
#include "error.hpp"

namespace marionette {

constexpr std::size_t kAlignment = 64;

class CachingAllocator {
 public:
  static CachingAllocator& instance() {
    static CachingAllocator* a = new CachingAllocator();  // never destroyed: buffers may outlive statics
    return *a;
  }

  void* allocate(std::size_t bytes) {
    std::size_t sz = round_up(bytes);
    {
      std::lock_guard<std::mutex> lock(mu_);
      auto it = free_.find(sz);
      if (it != free_.end() && !it->second.empty()) {
        void* p = it->second.back();
        it->second.pop_back();
        cached_bytes_ -= sz;
        in_use_bytes_ += sz;
        if (in_use_bytes_ > peak_bytes_) peak_bytes_ = in_use_bytes_;
        return p;
      }
    }
    void* p = std::aligned_alloc(kAlignment, sz);
    if (!p) {
      release_cache();  // retry once with nothing held back
      p = std::aligned_alloc(kAlignment, sz);
    }
    if (!p) throw std::bad_alloc();
    if (sz >= (std::size_t(2) << 20)) madvise(p, sz, MADV_HUGEPAGE);
    std::lock_guard<std::mutex> lock(mu_);
    in_use_bytes_ += sz;
    if (in_use_bytes_ > peak_bytes_) peak_bytes_ = in_use_bytes_;
    return p;
  }

  void deallocate(void* p, std::size_t bytes) {
    if (!p) return;
    std::size_t sz = round_up(bytes);
    std::lock_guard<std::mutex> lock(mu_);
    in_use_bytes_ -= sz;
    free_[sz].push_back(p);
    cached_bytes_ += sz;
  }

  // Gives every cached block back to the system.
  void release_cache() {
    std::lock_guard<std::mutex> lock(mu_);
    for (auto& kv : free_)
      for (void* p : kv.second) std::free(p);
    free_.clear();
    cached_bytes_ = 0;
  }

  std::size_t in_use_bytes() const { std::lock_guard<std::mutex> l(mu_); return in_use_bytes_; }
  std::size_t cached_bytes() const { std::lock_guard<std::mutex> l(mu_); return cached_bytes_; }
  std::size_t peak_bytes() const { std::lock_guard<std::mutex> l(mu_); return peak_bytes_; }
  // Restarts peak_bytes() from the bytes in use now (to measure the peak of one phase, e.g. a step).
  void reset_peak() { std::lock_guard<std::mutex> l(mu_); peak_bytes_ = in_use_bytes_; }

 private:
  // Size classes: multiples of 64 B below 64 KiB, of 4 KiB below 4 MiB, then of 1 MiB. Blocks are only
  // reused for the same class, so the waste is bounded by the class step (< 25% for big blocks).
  static std::size_t round_up(std::size_t b) {
    if (b == 0) b = 1;
    std::size_t step = b < (64u << 10) ? 64 : (b < (4u << 20) ? 4096 : (1u << 20));
    return (b + step - 1) / step * step;
  }
  mutable std::mutex mu_;
  std::map<std::size_t, std::vector<void*>> free_;
  std::size_t cached_bytes_ = 0, in_use_bytes_ = 0, peak_bytes_ = 0;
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
