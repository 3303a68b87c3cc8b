// marionette/sparse/coord_hash.hpp: an open-addressing hash from voxel keys to feature rows.
//
// A key is the voxel's linear index in its (B, D, H, W) grid, ((b*D + x)*H + y)*W + z, so it is a
// non-negative int64 and neighbours differ from it by fixed strides. The table is a power-of-two array
// of (key, row) slots, at most half full, probed linearly from a Fibonacci hash of the key. Building
// allocates once; find() allocates nothing and touches one or two cache lines for a hit or a miss at
// this load factor. Empty slots hold key -1.
//
//   CoordHash h(keys.size());
//   for (i...) if (!h.insert(keys[i], i)) fail("duplicate");
//   int32_t row = h.find(key);   // -1 if absent
#pragma once
#include <cstdint>
#include <vector>

#include "../config.hpp"
#include "../core/error.hpp"
#include "../core/storage.hpp"

namespace marionette::sparse {

// A std::allocator over the caching allocator (core/storage.hpp).
template <class T>
struct CachingStdAlloc {
  using value_type = T;
  CachingStdAlloc() = default;
  template <class U>
  CachingStdAlloc(const CachingStdAlloc<U>&) {}
  T* allocate(std::size_t n) { return static_cast<T*>(CachingAllocator::instance().allocate(n * sizeof(T))); }
  void deallocate(T* p, std::size_t n) { CachingAllocator::instance().deallocate(p, n * sizeof(T)); }
  template <class U>
  bool operator==(const CachingStdAlloc<U>&) const { return true; }
  template <class U>
  bool operator!=(const CachingStdAlloc<U>&) const { return false; }
};

class CoordHash {
 public:
  CoordHash() { reserve(0); }
  explicit CoordHash(index_t n) { reserve(n); }

  // Empties the table and sizes it for n keys (capacity >= 2n, at least 16 slots).
  void reserve(index_t n) {
    MARIONETTE_CHECK(n >= 0 && n < (index_t(1) << 31), "CoordHash: ", n, " keys do not fit 32-bit rows");
    int bits = 4;
    while ((index_t(1) << bits) < 2 * n) ++bits;
    bits_ = bits;
    mask_ = (std::uint64_t(1) << bits) - 1;
    slots_.assign(std::size_t(1) << bits, Slot{-1, -1});
    size_ = 0;
  }

  // Inserts key -> row; returns false (and changes nothing) if the key is already present.
  bool insert(std::int64_t key, std::int32_t row) {
    MARIONETTE_ASSERT(key >= 0);
    MARIONETTE_CHECK(2 * (size_ + 1) <= index_t(slots_.size()), "CoordHash: more keys than reserved (", size_ + 1,
                     " > ", slots_.size() / 2, ")");
    for (std::uint64_t s = home(key);; s = (s + 1) & mask_) {
      Slot& e = slots_[s];
      if (e.key == key) return false;
      if (e.key < 0) {
        e.key = key;
        e.row = row;
        ++size_;
        return true;
      }
    }
  }

  // The row stored for key, or -1.
  std::int32_t find(std::int64_t key) const {
    for (std::uint64_t s = home(key);; s = (s + 1) & mask_) {
      const Slot& e = slots_[s];
      if (e.key == key) return e.row;
      if (e.key < 0) return -1;
    }
  }

  index_t size() const { return size_; }
  index_t capacity() const { return index_t(slots_.size()); }

 private:
  struct Slot {
    std::int64_t key;
    std::int32_t row;
  };
  std::uint64_t home(std::int64_t key) const {
    return (std::uint64_t(key) * 0x9E3779B97F4A7C15ull) >> (64 - bits_);
  }
  // From the caching allocator: a set per frame per step would otherwise fault in fresh pages each time.
  std::vector<Slot, CachingStdAlloc<Slot>> slots_;
  std::uint64_t mask_ = 0;
  int bits_ = 4;
  index_t size_ = 0;
};

}  // namespace marionette::sparse
