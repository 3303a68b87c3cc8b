// bench/bench_stage1.cpp: one whole stage-1 training step (issues 3 and 4), against bench/pytorch_stage1.py.
//
// stage_1 step as pipeline/stage1.hpp's train_stage1 does it, on B clips of T frames of the built-in humanoid
// (data/synth.hpp "walk", 20,000 surface points per frame as spec 1.1's data, seed 1), cut into B consecutive
// T-frame clips, each through pipeline::prepare_clip (spec 1.4 per-clip normalization, spec 1.5 voxelization,
// occupied voxel centres for L_vol):
//   SkeletonModel (detector with the config's encoder + affinity) -> forward with decoding -> stage1_losses with
//   the preset's weights (default "aist": K 24, sigma_g 1.5, w_vol 10, w_local 0.001, w_time 1, w_traj 1; the
//   fast config adds its reverse volume term, weight 1) -> zero_grad -> backward -> Adam (lr 4e-4).
// The clip preparation is done once, outside the timed region (PyTorch's side has no data pipeline either);
// its time is in the note.
//
// Case fields: config (paper | fast), encoder (dense | sparse), batch B, frames T, k K (default 24), preset
// (default aist), warmup (default 1) and reps (default 3: the paper configuration takes seconds per step),
// kernels: "library" (default: the library's switches as they are, Winograd on every grid it applies to),
// "direct" (no Winograd: what train_stage1 used in sessions 11-15, and with Stage1Options::winograd = false) or
// "winograd>=N" (Winograd only on grids of extent >= N, Stage1Options::winograd_min_extent; N = 32 is what
// train_stage1 uses by default since session 16), set for the case and restored after it.
// "fwd" = forward + losses with the tape recording (no backward); "f+b" = the whole step (forward, losses,
// backward, Adam), the median of `reps` steps after `warmup` untimed ones.
//
// Memory (Result::peak_mb, printed by bench_main beside PyTorch's): the process's peak resident set during
// the timed steps minus its resident set before the case built anything:
//   before the case: every block cached by the caching allocator is released and malloc_trim(0) returns
//     glibc's free memory, then VmRSS is read (base);
//   after the warm-up steps: /proc/self/clear_refs "5" resets VmHWM to the current VmRSS;
//   after the timed steps: VmHWM (peak) -> peak_mb = peak - base.
// So it counts the model, Adam's moments, the input clips, the tape's saved activations and whatever the
// caching allocator keeps between steps. bench/pytorch_stage1.py measures PyTorch the same way, in a fresh
// process per case. Also reported: the caching allocator's peak of live (in-use) bytes during the timed steps
// (core/storage.hpp peak_bytes, reset before them), which is what the tensors themselves need.
//
// GFLOP/s: the dense configuration's conv multiply-adds (spec 8's count, x2, x3 with the backward); the
// sparse encoder does far fewer, so its GFLOP/s column is left empty.
#include <malloc.h>

#include <marionette/core/storage.hpp>
#include <marionette/data/synth.hpp>
#include <marionette/marionette.hpp>
#include <marionette/pipeline/stage1.hpp>

#include <cstdio>
#include <cstring>
#include <string>

#include "bench_common.hpp"

using namespace marionette;

namespace {

// A field of /proc/self/status in kB ("VmRSS", "VmHWM"), -1 if unreadable.
long status_kb(const char* key) {
  FILE* f = std::fopen("/proc/self/status", "r");
  if (!f) return -1;
  char line[256];
  long v = -1;
  const std::size_t n = std::strlen(key);
  while (std::fgets(line, sizeof line, f))
    if (std::strncmp(line, key, n) == 0 && line[n] == ':') {
      v = std::strtol(line + n + 1, nullptr, 10);
      break;
    }
  std::fclose(f);
  return v;
}
// Resets VmHWM to the current VmRSS (Linux >= 4.0).
bool reset_hwm() {
  FILE* f = std::fopen("/proc/self/clear_refs", "w");
  if (!f) return false;
  const bool ok = std::fputs("5", f) >= 0;
  return std::fclose(f) == 0 && ok;
}

// Multiply-adds of the dense architecture (spec 2, spec 8's table), per piece.
struct Macs {
  static double conv(double r, double ci, double co, double k) { return r * r * r * ci * co * k * k * k; }
  static double res(double r, double ci, double co) {
    return conv(r, ci, co, 3) + conv(r, co, co, 3) + (ci != co ? conv(r, ci, co, 1) : 0);
  }
  static double pool(double r_out, double c) { return conv(r_out, c, c, 2); }
  static double up(double r_out, double ci, double co) { return conv(r_out / 2, ci, co, 2); }  // k2 s2 transposed
  static double hourglass(double r, double ci, double co, const std::array<index_t, 3>& w) {
    const double w0 = double(w[0]), w1 = double(w[1]), w2 = double(w[2]);
    return res(r, ci, co) + pool(r / 2, ci) + res(r / 2, ci, w0) + res(r / 2, w0, w0) + pool(r / 4, w0) +
           res(r / 4, w0, w1) + res(r / 4, w1, w1) + pool(r / 8, w1) + res(r / 8, w1, w2) + res(r / 8, w2, w2) +
           up(r / 4, w2, w1) + res(r / 4, w1, w1) + up(r / 2, w1, w0) + res(r / 2, w0, w0) + up(r, w0, co);
  }
  static double encoder(const model::DetectorConfig& c, double W) {
    const double G = c.grid;
    return conv(G, 4, W / 4, 5) + pool(G / 2, W / 4) + res(G / 2, W / 4, W / 2) + pool(G / 4, W / 2) +
           hourglass(G / 4, W / 2, W / 2, c.hg_widths) + res(G / 4, W / 2, W);
  }
  static double decoder(const model::DetectorConfig& c) {
    const double g = c.heat_grid(), K = c.keypoints, a = double(c.dec_adjust), m = double(c.dec_mid), o = double(c.dec_out);
    return conv(g, double(c.width) + 2 * K + 3, a, 1) + conv(2 * g, a, m, 3) + conv(2 * g, m, m, 3) +
           conv(4 * g, m, o, 3) + conv(4 * g, o, o, 3) + conv(4 * g, o, 1, 1);
  }
  // Forward of one step: N = B T frames through f_feat(W), the per-frame head and f_dec; B clips through the
  // temporal-mean encoder and its head.
  static double step_forward(const model::DetectorConfig& c, double B, double T) {
    const double g = c.heat_grid(), K = c.keypoints, Wc = double(c.context_width);
    const double frame = encoder(c, double(c.width)) + conv(g, double(c.width), K, 1) + K * conv(g, 2, 1, 1) + decoder(c);
    const double clip = Wc > 0 ? encoder(c, Wc) + conv(g, Wc, K, 1) : 0;
    return B * T * frame + B * clip;
  }
};

}  // namespace

MARIONETTE_BENCH_OP(stage1_step) {
  const std::string config = c.value("config", std::string("paper")), encoder = c.value("encoder", std::string("dense"));
  const int B = c.value("batch", 1), T = c.value("frames", 10), K = c.value("k", 24);
  const int warmup = c.value("warmup", 1), reps = c.value("reps", 3);
  MARIONETTE_CHECK(config == "paper" || config == "fast", "stage1_step: config must be paper or fast, got '", config, "'");
  const std::string kernels = c.value("kernels", std::string("library"));
  MARIONETTE_CHECK(kernels == "library" || kernels == "direct" || kernels.rfind("winograd>=", 0) == 0,
                   "stage1_step: kernels must be library, direct or winograd>=N, got '", kernels, "'");
  // The case's conv kernels, restored on the way out; "library" keeps the switches as they are.
  const bool library = kernels == "library", direct = kernels == "direct";
  cpu::WinogradScope scope(library ? cpu::winograd_enabled() : !direct,
                           library || direct ? cpu::winograd_min_extent() : index_t(std::stoi(kernels.substr(10))));

  pipeline::Stage1Options opt;
  opt.detector = config == "paper" ? model::DetectorConfig::paper() : model::DetectorConfig::fast();
  opt.detector.encoder = encoder;
  opt.preset = c.value("preset", std::string("aist"));
  opt.keypoints_override = K;
  opt.clip_len = T;
  opt.batch = B;
  opt.resolve();  // K, sigma_g, the preset's weights, vol_reverse (0 paper, 1 fast) as train_stage1 does
  const int G = opt.detector.grid;

  // ---- memory baseline: nothing of this case exists yet; give back what earlier cases left cached ----
  CachingAllocator& alloc = CachingAllocator::instance();
  alloc.release_cache();
  malloc_trim(0);
  const long base_kb = status_kb("VmRSS");

  // ---- data: B clips of T frames of the humanoid walk, prepared as train_stage1 prepares a batch ----
  const double t_data = mbench::now_ms();
  SynthClip synth = synthesize(Body::Humanoid, "walk", B * T, 20000, 1);
  Tensor<float> vox({B, T, 1, G, G, G});
  std::vector<Tensor<float>> points;
  for (int b = 0; b < B; ++b) {
    std::vector<int> frames;
    for (int t = 0; t < T; ++t) frames.push_back(b * T + t);
    pipeline::PreparedClip pc = pipeline::prepare_clip(synth.seq, frames, G);
    std::copy(pc.vox.begin(), pc.vox.end(), vox.data() + index_t(b) * pc.vox.numel());
    points.insert(points.end(), pc.points.begin(), pc.points.end());
  }
  const double data_ms = mbench::now_ms() - t_data;
  double occupied = 0;
  for (const Tensor<float>& p : points) occupied += double(p.dim(0));
  const double occupancy = occupied / double(points.size()) / (double(G) * G * G);

  // ---- the model and the optimizer, as train_stage1 builds them ----
  Rng init_rng(pipeline::detail::mix(opt.seed, 0));
  pipeline::SkeletonModel<float> model(init_rng, opt.detector);
  optim::Adam<float> adam(model.parameters(), optim::AdamOptions{opt.lr});

  double last_loss = 0;
  auto forward_losses = [&] {
    Var<float> v(vox);
    auto out = model.detector.forward(v);
    return model::stage1_losses(out.mu, out.raw_alpha, out.recon, v, model.affinity.combined(),
                                model.affinity.decomposed(), points, opt.weights);
  };
  auto step = [&] {
    auto L = forward_losses();
    last_loss = L.total.item();
    model.zero_grad();
    L.total.backward();
    adam.step();
  };

  for (int i = 0; i < warmup; ++i) step();
  const bool hwm_ok = reset_hwm();
  alloc.reset_peak();
  mbench::Result r;
  r.fwdbwd_ms = mbench::time_ms(step, 0, reps);
  const long peak_kb = status_kb("VmHWM");
  r.alloc_peak_mb = double(alloc.peak_bytes()) / (1024.0 * 1024.0);
  r.peak_mb = hwm_ok && base_kb >= 0 && peak_kb >= 0 ? double(peak_kb - base_kb) / 1024.0 : 0;
  r.fwd_ms = mbench::time_ms([&] { auto L = forward_losses(); last_loss = L.total.item(); }, warmup, reps);
  r.params = double(model.num_parameters());

  if (encoder == "dense") {
    r.flop_fwd = 2 * Macs::step_forward(opt.detector, B, T);
    r.flop_fwdbwd = 3 * r.flop_fwd;
  }
  char note[320];
  std::snprintf(note, sizeof note,
                "%s/%s G%d; kernels %s; occ %.2f%%; %.1f steps/min; loss %.4g; live-tensor peak %.0f MB; data prep %.0f ms (untimed)%s",
                config.c_str(), encoder.c_str(), G, kernels.c_str(), 100 * occupancy, 60000.0 / r.fwdbwd_ms, last_loss, r.alloc_peak_mb,
                data_ms, hwm_ok ? "" : "; VmHWM reset failed: no RSS peak");
  r.note = note;
  return r;
}
