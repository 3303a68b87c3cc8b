// marionette/model/keypoint_detector.hpp: the keypoint detector of Neural Marionette (spec 2, paper
// Sec. 3.1): voxels -> features -> heatmaps -> keypoints (position + intensity) -> Gaussian maps ->
// reconstructed voxels.
//
// Shapes (B clips, T frames, K keypoints, G voxel grid, g = G/4 heatmap grid, W encoder width):
//   vox        (B, T, 1, G, G, G)  binary occupancy, axis order (x, y, z) = (d0, d1, d2)
//   features   (B*T, W, g, g, g)   per-frame encoder f_feat(W) on [vox, CoordConv]
//   context    (B, Wc, g, g, g)    the same architecture, width Wc, on the temporal mean of vox
//   heatmap m  (B*T, K, g, g, g)   softplus(a h_t + b h_ctx + c), no softmax (spec 2.3)
//   keypoints  (B, T, K, 4)        (mu_x, mu_y, mu_z, alpha) with mu on linspace(-1, 1, g) coordinates
//   recon      (B, T, 1, G, G, G)  sigmoid(10 (tanh(o) + v_1 - 0.5)) (spec 2.5)
// The detector is a template on its encoder: DenseEncoder here, a sparse encoder in
// model/sparse_encoder.hpp; both map (N, 1, G, G, G) voxels to (N, W, g, g, g) features.
#pragma once
#include <array>
#include <cmath>
#include <string>
#include <vector>

#include "../ops/gaussian.hpp"
#include "../ops/reduce.hpp"
#include "../ops/shape.hpp"
#include "../ops/upsample.hpp"
#include "vox_blocks.hpp"

namespace marionette::model {

// The architecture. `paper()` is spec 2 exactly; `fast()` is the CPU-fast configuration (DESIGN.md).
struct DetectorConfig {
  std::string name = "paper";
  int grid = 64;                           // G (the heatmap grid is G/4)
  int keypoints = 24;                      // K
  index_t width = 128;                     // per-frame encoder width W
  index_t context_width = 256;             // temporal-mean encoder width Wc (0 disables the context branch)
  std::array<index_t, 3> hg_widths = {32, 48, 72};
  index_t dec_adjust = 128, dec_mid = 64, dec_out = 32;  // decoder widths at g, 2g, 4g
  double sigma_g = 1.5;                    // Gaussian std in heat-map cells (spec 2.4's 16^3 map: see sigma_std)
  std::string encoder = "dense";           // "dense" or "sparse"
  // Init of the 2->1 fusion m = softplus(a h + b h_ctx + c): 0 = the paper's N(0, 0.02^2) for a, b
  // (spec 2.6); s > 0 sets a = b = s, c = 0. With a ~ 0.02 the heatmaps start uniform, every keypoint
  // starts at the grid centre, and Adam (steps of ~lr) needs thousands of steps to grow a to O(1)
  // before the keypoints separate; the fast configuration starts at a = b = 1 instead.
  double fusion_init = 0;
  // Init of the fusion's bias c (spec 2.6: 0). The map's floor is softplus(c) wherever the heads are <= 0
  // (they pass a leaky ReLU first), so with c = 0 half the cells hold ~0.69 and every marginal expectation
  // sits near the grid centre; reaching c ~ -4 (floor 0.018) takes Adam ~10^4 steps of lr 4e-4. The CPU-fast
  // configuration starts at -4 (robot arm, 1000 steps: without it the keypoints stay clumped, L_sep ~0.7).
  double fusion_bias = 0;
  // Std of the 1x1 heat heads' init (spec 2.6: 0.02). The CPU-fast configuration uses 0.3, so that the K
  // heatmaps differ from the first step and the keypoints start apart: with 0.02 they all start at the
  // same point, receive the same gradients, and move as one clump for thousands of steps.
  double heat_init_std = kHeadInitStd;
  // Init of the convs inside the encoders' blocks (Basic, Pool, Res, Up). "paper": N(0, 0.001^2) (spec 2.6).
  // "kaiming": N(0, 2 / fan_in), the He init for the leaky ReLUs. Every block conv is followed by a
  // GroupNorm, which makes its output invariant to the weight's scale, so Adam's per-element step of ~lr
  // turns a weight of scale 0.001 by ~lr / 0.001 = 40% per step at lr 4e-4: the encoder's features are
  // re-randomized every few steps until the weights have grown (hundreds of steps), which a 20k-step GPU
  // run absorbs and a short CPU run does not. At He scale (~0.07 for 3^3 x 16 inputs) the step is ~0.6%.
  // Measured (docs/QUALITY.md): not better on the robot arm at 1000 steps, so no configuration defaults to it.
  std::string block_init = "paper";

  // The spec's configuration (paper()), whose training defaults follow spec 6 too (Stage1Options::resolve).
  bool is_paper() const { return name == "paper"; }
  int heat_grid() const { return grid / 4; }
  // sigma_g / 16 in normalized [-1, 1] units at g = 16 (spec 2.4); the same cell-relative width on
  // other heatmap grids.
  double sigma_std() const { return sigma_g / double(heat_grid()); }

  static DetectorConfig paper() { return {}; }
  static DetectorConfig fast() {
    DetectorConfig c;
    c.name = "fast";
    c.grid = 32;
    c.width = 32;
    c.context_width = 64;
    c.hg_widths = {8, 12, 18};
    c.dec_adjust = 32;
    c.dec_mid = 16;
    c.dec_out = 8;
    c.fusion_init = 1.0;
    c.heat_init_std = 0.3;
    c.fusion_bias = -4.0;
    return c;
  }
  void validate() const {
    MARIONETTE_CHECK(grid >= 32 && grid % 32 == 0, "DetectorConfig '", name, "': grid ", grid,
                     " must be a multiple of 32 (two pools to grid/4, then an hourglass of depth 3 down to grid/32)");
    MARIONETTE_CHECK(keypoints >= 2, "DetectorConfig '", name, "': needs at least 2 keypoints, got ", keypoints);
    MARIONETTE_CHECK(width >= 4 && width % 4 == 0, "DetectorConfig '", name, "': width ", width, " must be a multiple of 4");
    MARIONETTE_CHECK(context_width == 0 || context_width % 4 == 0, "DetectorConfig '", name, "': context_width ",
                     context_width, " must be 0 or a multiple of 4");
    for (index_t w : {dec_adjust, dec_mid, dec_out})
      MARIONETTE_CHECK(w >= 1 && (w <= 16 || w % 16 == 0), "DetectorConfig '", name, "': decoder widths ", dec_adjust, ",",
                       dec_mid, ",", dec_out, " must each be 1-16 or a multiple of 16 (GroupNorm of 16 channels a group)");
    MARIONETTE_CHECK(std::isfinite(sigma_g) && sigma_g > 0, "DetectorConfig '", name, "': sigma_g ", sigma_g,
                     " must be finite and > 0 (the Gaussians' std in heat-map cells)");
    MARIONETTE_CHECK(block_init == "paper" || block_init == "kaiming", "DetectorConfig '", name,
                     "': block_init must be paper or kaiming, got '", block_init, "'");
    MARIONETTE_CHECK(encoder == "dense" || encoder == "sparse", "DetectorConfig '", name, "': encoder must be dense or sparse, got '",
                     encoder, "'");
  }
};

// (n, 3, s, s, s) CoordConv channels: channel d holds the linspace(-1, 1, s) coordinate of axis d.
template <class T>
Tensor<T> coord_channels(index_t n, int s) {
  Tensor<T> t({n, 3, s, s, s});
  const index_t s3 = index_t(s) * s * s;
  for (index_t b = 0; b < n; ++b)
    for (int i = 0; i < s; ++i)
      for (int j = 0; j < s; ++j)
        for (int k = 0; k < s; ++k) {
          index_t off = (index_t(i) * s + j) * s + k;
          int idx[3] = {i, j, k};
          for (int d = 0; d < 3; ++d) t[(b * 3 + d) * s3 + off] = T(-1 + 2.0 * idx[d] / (s - 1));
        }
  return t;
}

// f_feat(W) of spec 2.2: input (N, 1, G, G, G); CoordConv added inside; output (N, W, G/4, G/4, G/4).
template <class T>
class DenseEncoder : public nn::Module<T> {
 public:
  Basic<T> b1;
  Pool<T> p1;
  Res<T> r1;
  Pool<T> p2;
  Hourglass<T> hg;
  Res<T> r2;
  DenseEncoder(Rng& rng, const DetectorConfig& c, index_t W)
      : nn::Module<T>("DenseEncoder"), b1(rng, 4, W / 4, 5), p1(rng, W / 4), r1(rng, W / 4, W / 2), p2(rng, W / 2),
        hg(rng, W / 2, W / 2, c.hg_widths), r2(rng, W / 2, W), grid_(c.grid) {
    this->register_module("b1", b1);
    this->register_module("p1", p1);
    this->register_module("r1", r1);
    this->register_module("p2", p2);
    this->register_module("hg", hg);
    this->register_module("r2", r2);
  }
  Var<T> operator()(const Var<T>& vox) const {
    Var<T> coords(coord_channels<T>(vox.dim(0), grid_));
    Var<T> x = concat<T>({vox, coords}, 1);
    return r2(hg(p2(r1(p1(b1(x))))));
  }

 private:
  int grid_;
};

template <class T>
struct DetectorOutput {
  Var<T> keypoints;  // (B, T, K, 4): mu (linspace frame) and normalized intensity alpha
  Var<T> mu;         // (B, T, K, 3)
  Var<T> alpha;      // (B, T, K) normalized: the strongest keypoint of each frame has alpha = 1
  Var<T> raw_alpha;  // (B, T, K) mean heat, the L_sparse term
  Var<T> recon;      // (B, T, 1, G, G, G), undefined when decoding was not asked for
};

template <class T, class Encoder = DenseEncoder<T>>
class KeypointDetector : public nn::Module<T> {
 public:
  DetectorConfig cfg;
  Encoder enc;                          // per-frame f_feat(W)
  std::unique_ptr<Encoder> ctx_enc;     // f_feat(Wc) on the temporal mean
  nn::Conv3d<T> heat, ctx_heat, fuse;   // 1x1 heads W->K, Wc->K, and the 2->1 fusion (spec 2.3)
  nn::Conv3d<T> adjust, c2a, c2b, c4a, c4b, out;  // decoder f_dec (spec 2.5)
  nn::GroupNorm<T> g2a, g2b, g4a, g4b;

  KeypointDetector(Rng& rng, const DetectorConfig& c)
      : nn::Module<T>("KeypointDetector"), cfg((c.validate(), c)), enc(rng, c, c.width),
        heat(rng, c.width, c.keypoints, 1), ctx_heat(rng, std::max<index_t>(c.context_width, 1), c.keypoints, 1),
        fuse(rng, 2, 1, 1), adjust(rng, c.width + 2 * c.keypoints + 3, c.dec_adjust, 1),
        c2a(rng, c.dec_adjust, c.dec_mid, 3, 1, 1), c2b(rng, c.dec_mid, c.dec_mid, 3, 1, 1),
        c4a(rng, c.dec_mid, c.dec_out, 3, 1, 1), c4b(rng, c.dec_out, c.dec_out, 3, 1, 1), out(rng, c.dec_out, 1, 1),
        g2a(gn_groups(c.dec_mid), c.dec_mid), g2b(gn_groups(c.dec_mid), c.dec_mid), g4a(gn_groups(c.dec_out), c.dec_out),
        g4b(gn_groups(c.dec_out), c.dec_out) {
    this->register_module("enc", enc);
    if (c.context_width > 0) {
      ctx_enc = std::make_unique<Encoder>(rng, c, c.context_width);
      this->register_module("ctx_enc", *ctx_enc);
    }
    if (c.block_init == "kaiming") {
      // Every weight of rank >= 2 in the encoders is a block conv's (their GroupNorms hold rank-1 affines).
      for (auto& [name, p] : this->named_parameters()) {
        if (p.rank() < 2) continue;
        const index_t fan_in = p.numel() / p.dim(0);  // inputs per output of a (Cout, Cin, k, k, k) weight
        nn::init::normal_(p, rng, 0.0, std::sqrt(2.0 / double(fan_in)));
      }
    }
    for (auto* m : {&heat, &ctx_heat, &fuse, &adjust, &c2a, &c2b, &c4a, &c4b, &out}) init_conv_normal<T>(*m, rng, kHeadInitStd);
    if (c.fusion_init > 0) nn::init::constant_(fuse.weight, c.fusion_init);
    if (c.fusion_bias != 0) nn::init::constant_(fuse.bias, c.fusion_bias);
    if (c.heat_init_std != kHeadInitStd) {
      nn::init::normal_(heat.weight, rng, 0.0, c.heat_init_std);
      nn::init::normal_(ctx_heat.weight, rng, 0.0, c.heat_init_std);
    }
    this->register_module("heat", heat);
    if (c.context_width > 0) this->register_module("ctx_heat", ctx_heat);
    this->register_module("fuse", fuse);
    this->register_module("adjust", adjust);
    this->register_module("c2a", c2a);
    this->register_module("g2a", g2a);
    this->register_module("c2b", c2b);
    this->register_module("g2b", g2b);
    this->register_module("c4a", c4a);
    this->register_module("g4a", g4a);
    this->register_module("c4b", c4b);
    this->register_module("g4b", g4b);
    this->register_module("out", out);
  }

  // vox: (B, T, 1, G, G, G). decode = false skips f_dec (keypoints only, for inference).
  DetectorOutput<T> forward(const Var<T>& vox, bool decode = true) const {
    const int G = cfg.grid, g = cfg.heat_grid(), K = cfg.keypoints;
    MARIONETTE_CHECK(vox.rank() == 6 && vox.dim(2) == 1 && vox.dim(3) == G && vox.dim(4) == G && vox.dim(5) == G,
                     "KeypointDetector: voxels must be (B, T, 1, ", G, ", ", G, ", ", G, "), got ", vox.shape());
    const index_t B = vox.dim(0), T_ = vox.dim(1), N = B * T_;
    Var<T> frames = reshape(vox, {N, 1, G, G, G});
    std::vector<index_t> clip_of(N), first_of(N);
    for (index_t n = 0; n < N; ++n) {
      clip_of[n] = n / T_;
      first_of[n] = (n / T_) * T_;
    }

    // Heatmaps (spec 2.3): m = softplus(a h_t + b h_ctx + c).
    Var<T> c = enc(frames);                                      // (N, W, g, g, g)
    Var<T> h = leaky_relu(heat(c), T(0.01));                     // (N, K, g, g, g)
    Var<T> hc;
    if (ctx_enc) {
      Var<T> vmean = mean(vox, {1});                             // (B, 1, G, G, G) soft occupancy
      Var<T> cc = (*ctx_enc)(vmean);                             // (B, Wc, g, g, g)
      hc = index_select(leaky_relu(ctx_heat(cc), T(0.01)), 0, clip_of);
    } else {
      hc = Var<T>(Tensor<T>::zeros(h.shape()));
    }
    Var<T> pair = reshape(stack<T>({h, hc}, 2), {N * K, 2, g, g, g});
    Var<T> m = reshape(softplus(fuse(pair)), {N, K, g, g, g});

    // Read-out (spec 2.3): marginal expectations and intensities normalized per frame.
    HeatmapReadout<T> ro = heatmap_readout(m);                   // mu (N, K, 3), intensity (N, K)
    Var<T> raw = ro.intensity;
    Var<T> alpha = normalized_intensity(raw);

    DetectorOutput<T> o;
    o.mu = reshape(ro.mu, {B, T_, K, 3});
    o.alpha = reshape(alpha, {B, T_, K});
    o.raw_alpha = reshape(raw, {B, T_, K});
    o.keypoints = concat<T>({o.mu, reshape(o.alpha, {B, T_, K, 1})}, 3);
    if (!decode) return o;

    // Decoder (spec 2.5): [g_t, c_1, g_1, CoordConv] -> 1x1 -> up -> 2 convs -> up -> 2 convs -> 1x1.
    Var<T> gt = gaussian_render(ro.mu, alpha, g, T(cfg.sigma_std()));  // (N, K, g, g, g)
    Var<T> vhat = decoder(gt, index_select(c, 0, first_of), index_select(gt, 0, first_of),
                          index_select(frames, 0, first_of).detach());  // frame 1 of each clip, a residual prior
    o.recon = reshape(vhat, {B, T_, 1, G, G, G});
    return o;
  }

  // f_dec alone on given keypoints (spec 5 "Generate", spec 7: generated or interpolated keypoints are
  // rendered to voxels through the frozen decoder with c_1 and v_1 of the clip). kp: (B, T, K, 4) mu in
  // the linspace frame and alpha; first_vox: (B, 1, G, G, G) the voxels of each clip's frame 1, whose
  // features give c_1; g_1 is the Gaussian maps of kp's frame 0. Returns v_hat (B, T, 1, G, G, G).
  // decode(forward(v).keypoints, v[:, 0]) is forward(v).recon.
  Var<T> decode(const Var<T>& kp, const Var<T>& first_vox) const {
    const int G = cfg.grid, g = cfg.heat_grid(), K = cfg.keypoints;
    MARIONETTE_CHECK(kp.rank() == 4 && kp.dim(2) == K && kp.dim(3) == 4 && kp.dim(1) >= 1,
                     "KeypointDetector::decode: keypoints must be (B, T, ", K, ", 4), got ", kp.shape());
    const index_t B = kp.dim(0), T_ = kp.dim(1), N = B * T_;
    MARIONETTE_CHECK(first_vox.shape() == Shape({B, 1, G, G, G}), "KeypointDetector::decode: first-frame voxels must be (",
                     B, ", 1, ", G, ", ", G, ", ", G, "), got ", first_vox.shape());
    std::vector<index_t> clip_of(N), first_of(N);
    for (index_t n = 0; n < N; ++n) {
      clip_of[n] = n / T_;
      first_of[n] = (n / T_) * T_;
    }
    Var<T> flat = reshape(kp, {N, index_t(K), 4});
    Var<T> gt = gaussian_render(slice(flat, 2, 0, 3), reshape(slice(flat, 2, 3, 4), {N, index_t(K)}), g,
                                T(cfg.sigma_std()));                   // (N, K, g, g, g)
    Var<T> c1 = index_select(enc(first_vox), 0, clip_of);              // (N, W, g, g, g)
    Var<T> vhat = decoder(gt, c1, index_select(gt, 0, first_of), index_select(first_vox, 0, clip_of).detach());
    return reshape(vhat, {B, T_, 1, G, G, G});
  }

 private:
  // f_dec (spec 2.5) for N frames: gt, g1 (N, K, g, g, g) maps of the frame and of its clip's frame 1, c1
  // (N, W, g, g, g) the features of frame 1, v1 (N, 1, G, G, G) its voxels -> v_hat (N, 1, G, G, G).
  Var<T> decoder(const Var<T>& gt, const Var<T>& c1, const Var<T>& g1, const Var<T>& v1) const {
    Var<T> coords(coord_channels<T>(gt.dim(0), cfg.heat_grid()));
    Var<T> y = leaky_relu(adjust(concat<T>({gt, c1, g1, coords}, 1)), T(0.01));
    y = upsample_trilinear2x(y);
    y = leaky_relu(g2a(c2a(y)), T(0.01));
    y = leaky_relu(g2b(c2b(y)), T(0.01));
    y = upsample_trilinear2x(y);
    y = leaky_relu(g4a(c4a(y)), T(0.01));
    y = leaky_relu(g4b(c4b(y)), T(0.01));
    Var<T> o_ = out(y);                                          // (N, 1, G, G, G)
    return sigmoid(scale(add_scalar(tanh(o_) + v1, T(-0.5)), T(10)));
  }
};

}  // namespace marionette::model
