// bench/bench_sparse.cpp: sparse convolutions and the sparse keypoint encoder on voxelized humanoids.
//
// Ops (cases in bench/cases.json; pytorch_baseline.py times the dense conv3d / conv_transpose3d of the
// same grid for the sparse conv ops, which is the comparison the issue asks for):
//   sparse_conv3d            submanifold (stride 1, k odd) or k2 s2 downsample (stride 2)
//   sparse_conv_transpose3d  k2 s2 from the downsampled sites back onto the sites of the `size` grid
//   sparse_encoder           the whole f_feat(W) encoder, sparse (model/sparse_encoder.hpp), with our
//                            dense encoder on the same voxels beside it (no PyTorch number)
// Occupancy ("occupancy" in a case): absent = a frame of the synthetic humanoid walk, normalized
// (spec 1.4) and voxelized (spec 1.5) at `size` (1.25% of 64^3, 2.6% of 32^3); a number f = exactly a
// fraction f of the grid: the humanoid shell dilated, or the body shrunk and then dilated, to f, so the
// structure stays surface-like (13-25 active neighbours per site) rather than a random scatter.
// batch > 1 takes consecutive frames of the walk.
//
// Timing as bench_conv3d.cpp: forward with the tape recording; forward + backward seeded with a fixed
// random gradient, the input feature gradient released after each repetition. The kernel maps are
// cached on the coordinate set (built once per set, as in a training step where every layer at one
// resolution shares them); their build time is measured separately and printed as "map". Work: 2 Ci Co
// per (input, output) pair of the map (the useful FLOPs; %pk is the fraction of the measured FMA peak
// spent on them), x3 with the backward. The note also gives our dense conv3d on the same grid (timed
// once per shape and reused across occupancies) and the sparse speed-up over it.
#include <marionette/data/normalize.hpp>
#include <marionette/data/synth.hpp>
#include <marionette/data/voxelize.hpp>
#include <marionette/marionette.hpp>
#include <marionette/model/sparse_encoder.hpp>
#include <marionette/ops/conv3d.hpp>
#include <marionette/ops/sparse.hpp>
#include <marionette/ops/sparse_conv3d.hpp>

#include <cstdio>
#include <map>
#include <string>

#include "bench_common.hpp"

using namespace marionette;
using sparse::CoordSet;
using sparse::CoordSetPtr;
using sparse::SparseTensor;

namespace {

constexpr int kPointsPerFrame = 40000;  // dense enough that the 64^3 surface has no holes

// One frame normalized on its own (spec 1.4, body scale `scale`: 1 fills the grid along its longest
// axis) and voxelized (spec 1.5) at G.
Tensor<float> voxelize_frame(const Points& p, int G, double scale) {
  Sequence one;
  one.frames = {p};
  return voxelize(ClipNormalization::fit(one, scale).to_normalized(one), G);
}

// (B, 1, G, G, G) occupancy: B frames of the humanoid walk, each normalized on its own (so the body
// fills the grid as a detector input does). With fraction > 0 each frame gets exactly that fraction of
// the grid: above the body's own occupancy by dilating its shell (6-neighbour layers, the last one
// thinned at random), below it by shrinking the body (the largest scale whose voxels fit, then dilated
// up to the fraction). Either way the sites stay a surface-like shell, not a random scatter.
Tensor<float> humanoid_voxels(int G, index_t B, double fraction) {
  SynthClip clip = synthesize(Body::Humanoid, "walk", int(B), kPointsPerFrame, 1);
  const index_t G3 = index_t(G) * G * G;
  Tensor<float> v = Tensor<float>::zeros({B, 1, G, G, G});
  Rng rng(7);
  auto count = [&](const Tensor<float>& f) {
    index_t n = 0;
    for (index_t i = 0; i < G3; ++i) n += f[i] != 0;
    return n;
  };
  for (index_t t = 0; t < B; ++t) {
    const Points& pts = clip.seq.frames[std::size_t(t)];
    Tensor<float> f = voxelize_frame(pts, G, 1.0);
    const index_t target = index_t(fraction * double(G3) + 0.5);
    if (fraction > 0 && count(f) > target) {  // bisect the body scale
      double lo = 0.05, hi = 1.0;
      for (int it = 0; it < 20; ++it) {
        const double mid = 0.5 * (lo + hi);
        (count(voxelize_frame(pts, G, mid)) > target ? hi : lo) = mid;
      }
      f = voxelize_frame(pts, G, lo);
    }
    float* d = v.data() + t * G3;
    std::copy(f.begin(), f.end(), d);
    if (fraction <= 0) continue;
    index_t active = count(f);
    while (active < target) {
      std::vector<index_t> layer;  // empty cells with an active 6-neighbour
      for (index_t x = 0; x < G; ++x)
        for (index_t y = 0; y < G; ++y)
          for (index_t z = 0; z < G; ++z) {
            const index_t i = (x * G + y) * G + z;
            if (d[i] != 0) continue;
            const bool nb = (x > 0 && d[i - G * G] != 0) || (x + 1 < G && d[i + G * G] != 0) ||
                            (y > 0 && d[i - G] != 0) || (y + 1 < G && d[i + G] != 0) || (z > 0 && d[i - 1] != 0) ||
                            (z + 1 < G && d[i + 1] != 0);
            if (nb) layer.push_back(i);
          }
      if (layer.empty()) break;
      for (index_t j = index_t(layer.size()) - 1; j > 0; --j)
        std::swap(layer[std::size_t(j)], layer[rng.below(std::uint64_t(j + 1))]);
      const index_t take = std::min<index_t>(index_t(layer.size()), target - active);
      for (index_t j = 0; j < take; ++j) d[layer[std::size_t(j)]] = 1;
      active += take;
    }
  }
  return v;
}

double occupancy_fraction(const mbench::json& c) {
  if (!c.contains("occupancy")) return 0;
  const auto& o = c.at("occupancy");
  return o.is_number() ? o.get<double>() : 0.0;
}

// Sites of a case, cached by (size, batch, occupancy): several cases share one set.
CoordSetPtr case_sites(const mbench::json& c) {
  static std::map<std::string, CoordSetPtr> cache;
  const int G = c.at("size");
  const index_t B = c.value("batch", 1);
  const double f = occupancy_fraction(c);
  const std::string key = std::to_string(G) + "/" + std::to_string(B) + "/" + std::to_string(f);
  auto it = cache.find(key);
  if (it != cache.end()) return it->second;
  return cache[key] = CoordSet::from_dense(humanoid_voxels(G, B, f));
}

struct DenseTimes {
  double fwd = 0, fwdbwd = 0;
};

// Our dense conv3d / conv_transpose3d on the full grid, once per shape.
DenseTimes dense_times(const mbench::json& c, bool transposed) {
  static std::map<std::string, DenseTimes> cache;
  const index_t B = c.value("batch", 1), Ci = c.at("cin"), Co = c.at("cout"), S = c.at("size");
  const int k = c.at("k"), s = c.value("stride", 1);
  const std::string key = std::to_string(transposed) + "/" + std::to_string(B) + "/" + std::to_string(Ci) + "/" +
                          std::to_string(Co) + "/" + std::to_string(S) + "/" + std::to_string(k) + "/" +
                          std::to_string(s);
  auto it = cache.find(key);
  if (it != cache.end()) return it->second;
  Rng rng(5);
  const index_t in = transposed ? S / 2 : S;
  Var<float> x(Tensor<float>::normal({B, Ci, in, in, in}, rng), true);
  Var<float> w(Tensor<float>::normal(transposed ? Shape{Ci, Co, k, k, k} : Shape{Co, Ci, k, k, k}, rng, 0, 0.05), true);
  Var<float> b(Tensor<float>::normal({Co}, rng), true);
  auto op = [&] {
    return transposed ? conv_transpose3d(x, w, b, {2, 0, 0}) : conv3d(x, w, b, {s, s == 1 ? (k - 1) / 2 : 0});
  };
  const Tensor<float> probe = Tensor<float>::normal(op().shape(), rng);
  DenseTimes t;
  t.fwd = mbench::time_ms([&] { Var<float> y = op(); }, 1, 3);
  t.fwdbwd = mbench::time_ms([&] {
    Var<float> y = op();
    y.backward(probe);
    x.zero_grad(true);
  }, 1, 3);
  return cache[key] = t;
}

mbench::Result time_sparse_conv(const mbench::json& c, bool transposed) {
  const index_t Ci = c.at("cin"), Co = c.at("cout");
  const int k = c.at("k"), stride = transposed ? 2 : c.value("stride", 1);
  CoordSetPtr fine = case_sites(c);
  CoordSetPtr in = transposed ? fine->downsampled() : fine;
  Rng rng(3);
  SparseTensor<float> x(in, Var<float>(Tensor<float>::normal({in->size(), Ci}, rng), true));
  Var<float> w(Tensor<float>::normal(transposed ? Shape{Ci, Co, k, k, k} : Shape{Co, Ci, k, k, k}, rng, 0, 0.05), true);
  Var<float> b(Tensor<float>::normal({Co}, rng), true);
  auto op = [&] {
    if (transposed) return sparse::conv_transpose3d(x, w, b, fine);
    return stride == 1 ? sparse::submanifold_conv3d(x, w, b) : sparse::downsample_conv3d(x, w, b);
  };
  // The map: built (and timed) apart from the convolution, then cached for every repetition.
  auto build = [&] {
    fine->clear_cache();
    if (stride == 1) fine->kernel_map(k, 1);
    else fine->kernel_map(2, 2);
  };
  const double map_ms = mbench::time_ms(build, 1, 5);
  build();
  std::shared_ptr<const sparse::KernelMap> map = stride == 1 ? fine->kernel_map(k, 1) : fine->kernel_map(2, 2);
  const SparseTensor<float> y0 = op();
  const Tensor<float> probe = Tensor<float>::normal(y0.feats.shape(), rng);
  mbench::Result r;
  r.fwd_ms = mbench::time_ms([&] { SparseTensor<float> y = op(); });
  r.fwdbwd_ms = mbench::time_ms([&] {
    SparseTensor<float> y = op();
    y.feats.backward(probe);
    x.feats.zero_grad(true);
  });
  r.flop_fwd = 2.0 * double(Ci) * double(Co) * double(map->pairs());
  r.flop_fwdbwd = 3 * r.flop_fwd;
  const double cells = double(fine->grid().cells());
  char buf[512];
  std::snprintf(buf, sizeof buf, "occ %.2f%% (%lld sites), %.1f pairs/site, map %.2f ms", 100.0 * double(fine->size()) / cells,
                (long long)fine->size(), double(map->pairs()) / double(std::max<index_t>(1, y0.size())), map_ms);
  r.note = buf;
  if (c.value("dense", true)) {
    const DenseTimes d = dense_times(c, transposed);
    std::snprintf(buf, sizeof buf, "; ours dense %.1f / %.1f ms = %.1fx / %.1fx", d.fwd, d.fwdbwd, d.fwd / r.fwd_ms,
                  d.fwdbwd / r.fwdbwd_ms);
    r.note += buf;
  }
  return r;
}

}  // namespace

MARIONETTE_BENCH_OP(sparse_conv3d) { return time_sparse_conv(c, false); }
MARIONETTE_BENCH_OP(sparse_conv_transpose3d) { return time_sparse_conv(c, true); }

// The encoder f_feat(width) at `size`: "frames" > 1 feeds the temporal mean of that many frames (the
// context encoder's input, a soft occupancy); "tail" picks the SparseTail. Our dense encoder with the
// same weights runs beside it unless "dense" is false.
MARIONETTE_BENCH_OP(sparse_encoder) {
  using namespace marionette::model;
  const int G = c.at("size");
  const index_t W = c.at("width"), B = c.value("batch", 1), frames = c.value("frames", 1);
  const bool sparse_tail = c.value("tail", std::string("dense")) == "sparse";
  DetectorConfig cfg = DetectorConfig::paper();
  cfg.grid = G;
  Tensor<float> v = humanoid_voxels(G, B * frames, occupancy_fraction(c));
  if (frames > 1) {  // temporal mean per clip of `frames` consecutive frames
    const index_t G3 = index_t(G) * G * G;
    Tensor<float> m = Tensor<float>::zeros({B, 1, G, G, G});
    for (index_t b = 0; b < B; ++b)
      for (index_t t = 0; t < frames; ++t)
        for (index_t i = 0; i < G3; ++i) m[b * G3 + i] += v[(b * frames + t) * G3 + i] / float(frames);
    v = m;
  }
  Var<float> vox(v);
  Rng r1(11), r2(11);
  SparseEncoder<float, SparseTail::Dense> enc_d(r1, cfg, W);
  SparseEncoder<float, SparseTail::Sparse> enc_s(r2, cfg, W);
  auto run = [&] { return sparse_tail ? enc_s(vox) : enc_d(vox); };
  Rng rng(12);
  const Tensor<float> probe = Tensor<float>::normal(run().shape(), rng);
  mbench::Result r;
  r.fwd_ms = mbench::time_ms([&] { Var<float> y = run(); }, 1, 3);
  r.fwdbwd_ms = mbench::time_ms([&] {
    Var<float> y = run();
    y.backward(probe);
  }, 1, 3);
  // No GFLOP/s column: the work mixes sparse layers and (tail "dense") dense ones; the note has the
  // occupancy at G and at G/4 and our dense encoder's times.
  CoordSetPtr s0 = CoordSet::from_dense(v);
  CoordSetPtr s2 = s0->downsampled()->downsampled();
  const double sites16 = double(s2->size()), cells16 = double(s2->grid().cells());
  char buf[512];
  std::snprintf(buf, sizeof buf, "%s tail; occ %.2f%% at G, %.1f%% at G/4", sparse_tail ? "sparse" : "dense",
                100.0 * double(s0->size()) / double(s0->grid().cells()), 100.0 * sites16 / cells16);
  r.note = buf;
  if (c.value("dense", true)) {  // once per (input, width): both tails compare against the same numbers
    static std::map<std::string, DenseTimes> cache;
    const std::string key = std::to_string(G) + "/" + std::to_string(W) + "/" + std::to_string(B) + "/" +
                            std::to_string(frames) + "/" + std::to_string(occupancy_fraction(c));
    if (!cache.count(key)) {
      Rng r3(11);
      DenseEncoder<float> dense(r3, cfg, W);
      DenseTimes t;
      t.fwd = mbench::time_ms([&] { Var<float> y = dense(vox); }, 1, 3);
      t.fwdbwd = mbench::time_ms([&] {
        Var<float> y = dense(vox);
        y.backward(probe);
      }, 1, 3);
      cache[key] = t;
    }
    const DenseTimes& d = cache[key];
    std::snprintf(buf, sizeof buf, "; ours dense %.0f / %.0f ms = %.1fx / %.1fx", d.fwd, d.fwdbwd, d.fwd / r.fwd_ms,
                  d.fwdbwd / r.fwdbwd_ms);
    r.note += buf;
  }
  return r;
}
