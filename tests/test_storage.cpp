// tests/test_storage.cpp: the caching allocator's heap (core/storage.hpp) and the tape's early release of
// activations during backward (autograd/tape.hpp), the two things that set a training step's peak memory.
#include <marionette/marionette.hpp>

#include <cstdio>
#include <cstring>
#include <vector>

#include "testing.hpp"

using namespace marionette;

namespace {
constexpr std::size_t kMiB = std::size_t(1) << 20;
constexpr std::size_t kKiB = std::size_t(1) << 10;

long rss_kb() {
  FILE* f = std::fopen("/proc/self/status", "r");
  if (!f) return -1;
  char line[256];
  long v = -1;
  while (std::fgets(line, sizeof line, f))
    if (std::strncmp(line, "VmRSS:", 6) == 0) v = std::strtol(line + 6, nullptr, 10);
  std::fclose(f);
  return v;
}

struct LocalHeap {
  detail::Heap h;
  std::size_t cached = 0;
  char* alloc(std::size_t n) { return static_cast<char*>(h.allocate(n, cached)); }
  void free(char* p, std::size_t n) { CHECK(h.free(p, n, cached)); }
};
}  // namespace

TEST_CASE("heap: blocks come from the top in order, a freed range is split for smaller requests") {
  LocalHeap L;
  if (!L.h.available()) {
    MESSAGE("no heap in this build (AddressSanitizer): the exact-size lists serve every block");
    return;
  }
  char* a = L.alloc(1 * kMiB);
  char* b = L.alloc(2 * kMiB);
  char* c = L.alloc(1 * kMiB);
  CHECK(a == L.h.base());
  CHECK(b == a + 1 * kMiB);
  CHECK(c == b + 2 * kMiB);
  CHECK(L.h.top() == 4 * kMiB);
  L.free(b, 2 * kMiB);
  CHECK(L.cached == 2 * kMiB);
  char* d = L.alloc(1 * kMiB);  // best fit: b's range, split
  CHECK(d == b);
  CHECK(L.cached == 1 * kMiB);
  char* e = L.alloc(1 * kMiB);
  CHECK(e == b + 1 * kMiB);
  CHECK(L.cached == 0);
  CHECK(L.h.top() == 4 * kMiB);  // nothing new was taken
  L.free(a, 1 * kMiB);
  L.free(d, 1 * kMiB);
  L.free(e, 1 * kMiB);
  L.free(c, 1 * kMiB);
  CHECK(L.h.free_blocks() == 1);  // every neighbour merged
  CHECK(L.cached == 4 * kMiB);
  CHECK(L.alloc(4 * kMiB) == a);  // the whole range again
}

TEST_CASE("heap: best fit picks the smallest hole; the top grows into a trailing free block") {
  LocalHeap L;
  if (!L.h.available()) return;
  char* h3 = L.alloc(3 * kMiB);
  char* u1 = L.alloc(1 * kMiB);
  char* h2 = L.alloc(2 * kMiB);
  char* u2 = L.alloc(1 * kMiB);
  L.free(h3, 3 * kMiB);
  L.free(h2, 2 * kMiB);
  CHECK(L.alloc(2 * kMiB) == h2);  // not the larger, lower hole
  CHECK(L.alloc(3 * kMiB) == h3);
  L.free(u2, 1 * kMiB);  // free block at the top
  char* big = L.alloc(5 * kMiB);
  CHECK(big == u2);  // extends the trailing block instead of starting after it
  CHECK(L.h.top() == std::size_t(u2 - L.h.base()) + 5 * kMiB);
  (void)u1;
}

TEST_CASE("heap: a remainder below the split size stays with the block and comes back on free") {
  LocalHeap L;
  if (!L.h.available()) return;
  const std::size_t hole = 1 * kMiB + 100 * 4 * kKiB;  // 1 MiB + 400 KiB
  char* a = L.alloc(hole);
  char* guard = L.alloc(1 * kMiB);
  L.free(a, hole);
  char* b = L.alloc(1 * kMiB + 256 * kKiB - 4 * kKiB);  // rest (~148 KiB) is below the split size
  CHECK(b == a);
  CHECK(L.cached == 0);
  L.free(b, 1 * kMiB + 256 * kKiB - 4 * kKiB);
  CHECK(L.cached == hole);
  CHECK(L.alloc(hole) == a);
  (void)guard;
}

TEST_CASE("heap: random allocations never overlap, and everything merges back at the end") {
  LocalHeap L;
  if (!L.h.available()) return;
  Rng rng(7);
  struct Block {
    char* p;
    std::size_t n;
    unsigned char tag;
  };
  std::vector<Block> live;
  auto check_block = [](const Block& b) {
    // first, middle and last byte of every page
    bool ok = true;
    for (std::size_t off = 0; off < b.n; off += 4 * kKiB)
      ok = ok && b.p[off] == char(b.tag) && b.p[std::min(b.n - 1, off + 4 * kKiB - 1)] == char(b.tag);
    return ok;
  };
  for (int i = 0; i < 3000; ++i) {
    if (live.empty() || (live.size() < 64 && rng.below(100) < 55)) {
      const std::size_t n = (64 + rng.below(512)) * 4 * kKiB;  // 256 KiB .. 2.25 MiB
      char* p = L.alloc(n);
      REQUIRE(p != nullptr);
      Block b{p, n, static_cast<unsigned char>(i & 0xff)};
      for (std::size_t off = 0; off < n; off += 4 * kKiB) {
        p[off] = char(b.tag);
        p[std::min(n - 1, off + 4 * kKiB - 1)] = char(b.tag);
      }
      live.push_back(b);
    } else {
      const std::size_t k = std::size_t(rng.below(live.size()));
      CHECK(check_block(live[k]));
      L.free(live[k].p, live[k].n);
      live[k] = live.back();
      live.pop_back();
    }
  }
  for (const Block& b : live) {
    CHECK(check_block(b));
    L.free(b.p, b.n);
  }
  CHECK(L.h.free_blocks() == 1);
  CHECK(L.cached == L.h.top());
}

TEST_CASE("caching allocator: tensors of every size keep their data; release_cache returns memory") {
  auto& A = CachingAllocator::instance();
  const std::size_t before = A.in_use_bytes();
  {
    std::vector<Tensor<float>> ts;
    for (index_t n : {index_t(1), index_t(17), index_t(5000), index_t(70000), index_t(300000), index_t(3000000)})
      for (int rep = 0; rep < 3; ++rep) ts.push_back(Tensor<float>::full({n}, float(n % 97 + rep)));
    for (std::size_t i = 0; i < ts.size(); ++i) {
      const float want = float(ts[i].numel() % 97 + index_t(i % 3));
      CHECK(ts[i][0] == want);
      CHECK(ts[i][ts[i].numel() - 1] == want);
    }
  }
  CHECK(A.in_use_bytes() == before);
  long rss_before = -1;
  {
    Tensor<float> big = Tensor<float>::full({index_t(64 * kMiB / sizeof(float))}, 1.f);  // touches 64 MiB
    CHECK(big[big.numel() - 1] == 1.f);
  }
  rss_before = rss_kb();
  A.release_cache();
  const long rss_after = rss_kb();
  // Only where the block came from our heap (MADV_DONTNEED): under AddressSanitizer the allocator falls back
  // to malloc, whose freed blocks ASan keeps resident in its quarantine, so RSS says nothing there.
  if (A.uses_heap(64 * kMiB) && rss_before > 0 && rss_after > 0) CHECK(rss_after <= rss_before - long(32 * kMiB / kKiB));
}

TEST_CASE("backward releases each activation as soon as its gradient has been passed on") {
  auto& A = CachingAllocator::instance();
  const index_t n = index_t(4 * kMiB / sizeof(float));
  Var<float> x(Tensor<float>::full({n}, 0.25f), true);
  std::size_t at_first_op = 0;
  // The first op of the forward, so its closure is the last of the backward: by then the 8 tanh
  // activations above it (32 MiB) must have been freed.
  Var<float> p = make_result<float>(x.value().clone(), "probe", {x}, [x, &A, &at_first_op](const Tensor<float>& d) {
    at_first_op = A.in_use_bytes();
    x.grad_buffer().add_(d);
  });
  Var<float> y = p;
  Var<float> held;
  for (int i = 0; i < 8; ++i) {
    y = tanh(y);
    if (i == 3) held = y;  // a value the caller keeps must survive
  }
  const Tensor<float> held_copy = held.value().clone();
  Var<float> loss = sum(y);
  y = Var<float>();
  const std::size_t before = A.in_use_bytes();
  loss.backward();
  CHECK(at_first_op + 16 * kMiB < before);
  CHECK(held.value()[0] == held_copy[0]);
  CHECK(held.value()[n - 1] == held_copy[n - 1]);
  CHECK(x.grad()[0] > 0.f);
}
