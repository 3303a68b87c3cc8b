// bench/bench_common.hpp: the shared timer, peak measurement and op registry of marionette_bench.
//
// Each bench_<family>.cpp registers one runner per op name:
//   MARIONETTE_BENCH_OP(conv3d) { ... c is the case's JSON (bench/cases.json); fill r and return it }
// A runner builds the inputs from the case, then times forward and forward+backward with time_ms(),
// and reports the work (flop and/or bytes) so that bench_main can print GFLOP/s, GB/s and % of peak.
// bench_main runs every case of cases.json in order, puts PyTorch's numbers from the same run beside
// ours (bench/pytorch_baseline.py writes them), and prints one table.
#pragma once
#include <algorithm>
#include <chrono>
#include <functional>
#include <map>
#include <marionette/core/parallel.hpp>
#include <marionette/kernels/simd/vec.hpp>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

namespace mbench {

using json = nlohmann::json;

struct Result {
  double fwd_ms = 0;      // median forward time
  double fwdbwd_ms = 0;   // median forward + backward time (0 if not measured)
  double flop_fwd = 0;    // useful floating-point operations of one forward (2 per multiply-add)
  double flop_fwdbwd = 0; // ... of forward + backward
  double bytes_fwd = 0;   // minimal bytes moved by one forward (for memory-bound ops)
  // Whole-model runners (bench_stage1.cpp): memory and parameter count, printed beside PyTorch's when its
  // JSON has "peak_mb" / "params" for the case (0 = not measured).
  double peak_mb = 0;        // peak RSS growth of the process over the timed steps, MiB (the runner says how)
  double alloc_peak_mb = 0;  // the caching allocator's peak of live bytes during the timed steps, MiB
  double params = 0;         // trainable + frozen parameters of the model
  std::string note;
};

using Runner = std::function<Result(const json& c)>;

inline std::map<std::string, Runner>& registry() {
  static std::map<std::string, Runner> r;
  return r;
}
struct Register {
  Register(const char* name, Runner fn) { registry()[name] = std::move(fn); }
};

inline double now_ms() {
  using namespace std::chrono;
  return duration<double, std::milli>(steady_clock::now().time_since_epoch()).count();
}

// Median wall time in ms of f() after `warmup` untimed calls. reps adapts so that fast ops get more
// repetitions (at least `min_reps`, and up to ~0.3 s of timing per case), as PERF.md recommends.
template <class F>
double time_ms(F&& f, int warmup = 2, int min_reps = 5) {
  for (int i = 0; i < warmup; ++i) f();
  std::vector<double> t;
  double spent = 0;
  while (int(t.size()) < min_reps || (spent < 300 && t.size() < 200)) {
    double a = now_ms();
    f();
    double d = now_ms() - a;
    t.push_back(d);
    spent += d;
  }
  std::sort(t.begin(), t.end());
  return t[t.size() / 2];
}

// FP32 FMA peak in GFLOP/s with `threads` threads: 12 independent accumulator chains of VecF per
// thread (FMA latency 4 x 2 pipes needs >= 8 in flight), written against the SIMD vocabulary.
inline double measure_fma_peak_gflops(int threads) {
  namespace s = marionette::simd;
  const long iters = 20'000'000 / s::kLanes;
  std::vector<float> sink(size_t(threads) * 64, 0.f);
  auto run = [&] {
    marionette::parallel_for_chunks(0, threads, 1, [&](marionette::index_t b, marionette::index_t e, int) {
      for (marionette::index_t th = b; th < e; ++th) {
        s::VecF a0 = s::set1(1.f), a1 = s::set1(1.f), a2 = s::set1(1.f), a3 = s::set1(1.f), a4 = s::set1(1.f),
                a5 = s::set1(1.f), a6 = s::set1(1.f), a7 = s::set1(1.f), a8 = s::set1(1.f), a9 = s::set1(1.f),
                a10 = s::set1(1.f), a11 = s::set1(1.f);
        const s::VecF m = s::set1(0.999999f), c = s::set1(1e-7f);
        for (long i = 0; i < iters; ++i) {
          a0 = s::fma(a0, m, c); a1 = s::fma(a1, m, c); a2 = s::fma(a2, m, c); a3 = s::fma(a3, m, c);
          a4 = s::fma(a4, m, c); a5 = s::fma(a5, m, c); a6 = s::fma(a6, m, c); a7 = s::fma(a7, m, c);
          a8 = s::fma(a8, m, c); a9 = s::fma(a9, m, c); a10 = s::fma(a10, m, c); a11 = s::fma(a11, m, c);
        }
        s::VecF sum = s::add(s::add(s::add(a0, a1), s::add(a2, a3)), s::add(s::add(a4, a5), s::add(a6, a7)));
        sum = s::add(sum, s::add(s::add(a8, a9), s::add(a10, a11)));
        sink[size_t(th) * 64] = s::hsum(sum);
      }
    });
  };
  int prev = marionette::num_threads();
  marionette::set_num_threads(threads);
  double ms = time_ms(run, 1, 5);
  marionette::set_num_threads(prev);
  return double(threads) * double(iters) * 12.0 * s::kLanes * 2.0 / (ms * 1e6);
}

}  // namespace mbench

#define MARIONETTE_BENCH_CAT2(a, b) a##b
#define MARIONETTE_BENCH_CAT(a, b) MARIONETTE_BENCH_CAT2(a, b)
#define MARIONETTE_BENCH_OP(name)                                                        \
  static mbench::Result MARIONETTE_BENCH_CAT(bench_op_, name)(const mbench::json& c);   \
  static mbench::Register MARIONETTE_BENCH_CAT(bench_reg_, name)(#name, &MARIONETTE_BENCH_CAT(bench_op_, name)); \
  static mbench::Result MARIONETTE_BENCH_CAT(bench_op_, name)([[maybe_unused]] const mbench::json& c)
