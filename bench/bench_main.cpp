// bench/bench_main.cpp: runs the cases of bench/cases.json and prints one table.
//
//   marionette_bench [--cases bench/cases.json] [--torch torch.json] [--only SUBSTR] [--json out.json]
//
// With --torch, PyTorch's medians for the same cases (written by bench/pytorch_baseline.py in the same
// run, see bench/run.sh) are printed beside ours as speed ratios (>1 means marionette is faster).
// The FMA peak is measured first, so "%pk" is relative to this machine at this moment.
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iostream>

#include "bench_common.hpp"

int main(int argc, char** argv) {
  std::string cases_path = MARIONETTE_BENCH_DIR "/cases.json", torch_path, only, out_path;
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    auto next = [&]() -> std::string {
      if (i + 1 >= argc) { std::fprintf(stderr, "%s needs a value\n", a.c_str()); std::exit(2); }
      return argv[++i];
    };
    if (a == "--cases") cases_path = next();
    else if (a == "--torch") torch_path = next();
    else if (a == "--only") only = next();
    else if (a == "--json") out_path = next();
    else if (a == "--help" || a == "-h") {
      std::printf("usage: marionette_bench [--cases FILE] [--torch FILE] [--only SUBSTR] [--json OUT]\n"
                  "Times marionette's ops on the shapes in cases.json (forward and forward+backward),\n"
                  "with PyTorch's numbers from --torch beside them. Threads: OMP_NUM_THREADS.\n");
      return 0;
    } else {
      std::fprintf(stderr, "unknown argument %s (see --help)\n", a.c_str());
      return 2;
    }
  }
  mbench::json cases, torch = mbench::json::object(), out = mbench::json::array();
  {
    std::ifstream f(cases_path);
    if (!f) { std::fprintf(stderr, "cannot open %s\n", cases_path.c_str()); return 1; }
    f >> cases;
  }
  if (!torch_path.empty()) {
    std::ifstream f(torch_path);
    if (!f) { std::fprintf(stderr, "cannot open %s\n", torch_path.c_str()); return 1; }
    f >> torch;
  }
  const int threads = marionette::num_threads();
  const double peak = mbench::measure_fma_peak_gflops(threads);
  std::printf("marionette_bench: %d threads, SIMD %s, measured FP32 FMA peak %.0f GFLOP/s\n", threads,
              marionette::simd::kIsa, peak);
  std::printf("%-44s %9s %8s %5s %9s %8s %5s %8s %8s\n", "case", "fwd ms", "GFLOP/s", "%pk", "f+b ms",
              "GFLOP/s", "%pk", "xTorch f", "xTorch fb");
  for (const auto& c : cases) {
    const std::string name = c.at("name"), op = c.at("op");
    if (!only.empty() && name.find(only) == std::string::npos) continue;
    auto it = mbench::registry().find(op);
    if (it == mbench::registry().end()) {
      std::printf("%-44s (no runner for op '%s' yet)\n", name.c_str(), op.c_str());
      continue;
    }
    mbench::Result r = it->second(c);
    double gf = r.flop_fwd > 0 ? r.flop_fwd / (r.fwd_ms * 1e6) : 0;
    double gfb = r.flop_fwdbwd > 0 && r.fwdbwd_ms > 0 ? r.flop_fwdbwd / (r.fwdbwd_ms * 1e6) : 0;
    double tf = 0, tfb = 0;
    if (torch.contains(name)) {
      tf = torch[name].value("fwd_ms", 0.0);
      tfb = torch[name].value("fwdbwd_ms", 0.0);
    }
    auto ratio = [](double theirs, double ours) { return theirs > 0 && ours > 0 ? theirs / ours : 0.0; };
    char rf[16] = "-", rfb[16] = "-";
    if (ratio(tf, r.fwd_ms) > 0) std::snprintf(rf, sizeof rf, "%.2fx", ratio(tf, r.fwd_ms));
    if (ratio(tfb, r.fwdbwd_ms) > 0) std::snprintf(rfb, sizeof rfb, "%.2fx", ratio(tfb, r.fwdbwd_ms));
    std::printf("%-44s %9.3f %8.1f %5.0f %9.3f %8.1f %5.0f %8s %8s", name.c_str(), r.fwd_ms, gf,
                100 * gf / peak, r.fwdbwd_ms, gfb, 100 * gfb / peak, rf, rfb);
    if (r.bytes_fwd > 0) std::printf("  fwd %.1f GB/s", r.bytes_fwd / (r.fwd_ms * 1e6));
    if (r.peak_mb > 0) {
      const double tm = torch.contains(name) ? torch[name].value("peak_mb", 0.0) : 0.0;
      std::printf("  peak RSS %.0f MB", r.peak_mb);
      if (tm > 0) std::printf(" (torch %.0f MB, ours/torch %.2f)", tm, r.peak_mb / tm);
    }
    if (r.params > 0) {
      const double tp = torch.contains(name) ? torch[name].value("params", 0.0) : 0.0;
      std::printf("  params %.0f", r.params);
      if (tp > 0) std::printf(" (torch %.0f: %s)", tp, tp == r.params ? "match" : "MISMATCH");
    }
    if (!r.note.empty()) std::printf("  %s", r.note.c_str());
    std::printf("\n");
    std::fflush(stdout);
    out.push_back({{"name", name}, {"fwd_ms", r.fwd_ms}, {"fwdbwd_ms", r.fwdbwd_ms}, {"fwd_gflops", gf},
                   {"fwdbwd_gflops", gfb}, {"torch_fwd_ms", tf}, {"torch_fwdbwd_ms", tfb}});
    if (r.peak_mb > 0 || r.params > 0) {
      auto& o = out.back();
      o["peak_mb"] = r.peak_mb;
      o["alloc_peak_mb"] = r.alloc_peak_mb;
      o["params"] = r.params;
      o["note"] = r.note;
      if (torch.contains(name)) {
        o["torch_peak_mb"] = torch[name].value("peak_mb", 0.0);
        o["torch_params"] = torch[name].value("params", 0.0);
      }
    }
  }
  if (!out_path.empty()) {
    std::ofstream f(out_path);
    f << mbench::json{{"threads", threads}, {"peak_gflops", peak}, {"isa", marionette::simd::kIsa}, {"cases", out}}.dump(1);
  }
  return 0;
}
