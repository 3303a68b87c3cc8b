// marionette/viz/preview.hpp: a grid of frames of a clip as one PNG: points in grey, bones as coloured
// lines, joints as dots, all frames seen by the same fixed camera.
//
//   std::vector<Tensor<float>> frames = ...;           // per frame (N_t, >=3), y-up
//   viz::PreviewSkeleton<float> sk;                    // optional
//   sk.keypoints = per-frame (K, >=3); sk.parents = skeleton.parents; sk.intensity = per-frame K alphas;
//   viz::write_preview_png("clip.png", frames, &sk);   // PreviewOptions: columns, tile size, camera
//   viz::Image img = viz::render_preview(frames, &sk); // the same pixels, in memory
//
// Layout and look (all deterministic: the same input gives the same pixels):
// * Tiles of tile_width x tile_height, `columns` per row (fewer if the clip is shorter), frame order row by
//   row, a 1-pixel light-grey frame around each tile.
// * The camera is fitted once to the bounding box of the whole clip (points and keypoints of all frames),
//   so global motion stays visible. Default: orthographic, yaw 30 deg, pitch 15 deg (CameraOptions).
// * Points: grey discs, darker when closer. The skeleton is drawn over the point cloud (the z-buffer is
//   cleared between the two layers: joints sit inside the body and would otherwise be hidden) and is
//   depth-tested within itself; a joint's dot is drawn at the depth of the front of a ball of its radius,
//   so it covers the bones that start at it. Bone k -> parents[k] and joint k share the colour palette[k mod 10]; the
//   root's dot is black. Joints with intensity < dim_threshold are drawn smaller and faded, and bones
//   touching them thinner.
#pragma once
#include <algorithm>
#include <array>
#include <cmath>
#include <limits>
#include <string>
#include <vector>

#include "../core/error.hpp"
#include "../core/tensor.hpp"
#include "raster.hpp"

namespace marionette {
namespace viz {

struct PreviewOptions {
  int columns = 5;
  int tile_width = 240, tile_height = 240;
  CameraOptions camera;
  double point_radius = 0.9;    // pixels
  double joint_radius = 3.0;
  double bone_width = 2.0;
  double dim_threshold = 0.2;   // the original's alpha cut-off
  bool antialias = true;
  int max_points_per_frame = 0;  // 0 = draw all; else every ceil(N / max)-th point
};

template <class T>
struct PreviewSkeleton {
  std::vector<Tensor<T>> keypoints;            // per frame (K, >=3); empty = no skeleton
  std::vector<int> parents;                    // K entries, -1 for a root; empty = joints only
  std::vector<std::vector<double>> intensity;  // per frame K values; empty = all bright
};

namespace preview_detail {

// Keeps T deduced from the frames only, so that `nullptr` can be passed for the skeleton (C++17 has no
// std::type_identity).
template <class T>
struct Same {
  using type = T;
};

inline Rgb palette(int k) {
  static const Rgb kColors[10] = {{31, 119, 180}, {255, 127, 14}, {44, 160, 44},  {214, 39, 40},  {148, 103, 189},
                                  {140, 86, 75},  {227, 119, 194}, {188, 189, 34}, {23, 190, 207}, {255, 187, 120}};
  return kColors[k % 10];
}
inline Rgb fade(Rgb c) {
  auto f = [](std::uint8_t v) { return std::uint8_t(v + (255 - v) * 3 / 5); };
  return Rgb{f(c.r), f(c.g), f(c.b)};
}

template <class T>
void check_inputs(const std::vector<Tensor<T>>& frames, const PreviewSkeleton<T>* sk, const PreviewOptions& opt) {
  MARIONETTE_CHECK(!frames.empty(), "viz::render_preview: no frames");
  MARIONETTE_CHECK(opt.columns >= 1 && opt.tile_width >= 8 && opt.tile_height >= 8,
                   "viz::render_preview: need columns >= 1 and tiles >= 8 x 8, got columns = ", opt.columns,
                   ", tile ", opt.tile_width, " x ", opt.tile_height);
  for (std::size_t f = 0; f < frames.size(); ++f)
    MARIONETTE_CHECK(frames[f].defined() && frames[f].rank() == 2 && frames[f].dim(1) >= 3,
                     "viz::render_preview: frame ", f, " must be (N, >=3), got ",
                     frames[f].defined() ? frames[f].shape().to_string() : std::string("undefined"));
  if (!sk || sk->keypoints.empty()) return;
  MARIONETTE_CHECK(sk->keypoints.size() == frames.size(), "viz::render_preview: ", sk->keypoints.size(),
                   " keypoint frames for ", frames.size(), " point frames");
  const index_t K = sk->keypoints[0].defined() && sk->keypoints[0].rank() == 2 ? sk->keypoints[0].dim(0) : -1;
  for (std::size_t f = 0; f < frames.size(); ++f) {
    const Tensor<T>& kp = sk->keypoints[f];
    MARIONETTE_CHECK(kp.defined() && kp.rank() == 2 && kp.dim(0) == K && kp.dim(1) >= 3,
                     "viz::render_preview: keypoints of frame ", f, " must be (K = ", K, ", >=3), got ",
                     kp.defined() ? kp.shape().to_string() : std::string("undefined"));
  }
  MARIONETTE_CHECK(sk->parents.empty() || index_t(sk->parents.size()) == K, "viz::render_preview: ",
                   sk->parents.size(), " parents for K = ", K, " keypoints");
  for (std::size_t k = 0; k < sk->parents.size(); ++k)
    MARIONETTE_CHECK(sk->parents[k] >= -1 && sk->parents[k] < K && sk->parents[k] != int(k),
                     "viz::render_preview: parents[", k, "] = ", sk->parents[k], " out of range");
  MARIONETTE_CHECK(sk->intensity.empty() || sk->intensity.size() == frames.size(), "viz::render_preview: ",
                   sk->intensity.size(), " intensity frames for ", frames.size(), " frames");
  for (std::size_t f = 0; f < sk->intensity.size(); ++f)
    MARIONETTE_CHECK(index_t(sk->intensity[f].size()) == K, "viz::render_preview: intensity of frame ", f,
                     " has ", sk->intensity[f].size(), " values for K = ", K);
}

template <class T>
void grow_box(const Tensor<T>& p, std::array<double, 3>& lo, std::array<double, 3>& hi, bool& any) {
  const index_t n = p.dim(0), c = p.dim(1);
  for (index_t i = 0; i < n; ++i) {
    const double v[3] = {double(p[i * c]), double(p[i * c + 1]), double(p[i * c + 2])};
    if (!std::isfinite(v[0]) || !std::isfinite(v[1]) || !std::isfinite(v[2])) continue;  // not drawn either
    for (int d = 0; d < 3; ++d) {
      lo[d] = any ? std::min(lo[d], v[d]) : v[d];
      hi[d] = any ? std::max(hi[d], v[d]) : v[d];
    }
    any = true;
  }
}

}  // namespace preview_detail

template <class T>
Image render_preview(const std::vector<Tensor<T>>& frames,
                     const typename preview_detail::Same<PreviewSkeleton<T>>::type* sk = nullptr,
                     const PreviewOptions& opt = {}) {
  using namespace preview_detail;
  check_inputs(frames, sk, opt);
  const bool has_kp = sk && !sk->keypoints.empty();
  const int F = int(frames.size());
  const int cols = std::min(opt.columns, F), rows = (F + cols - 1) / cols;
  const int TW = opt.tile_width, TH = opt.tile_height;
  Image img(cols * TW, rows * TH);

  std::array<double, 3> lo{-1, -1, -1}, hi{1, 1, 1};
  bool any = false;
  for (int f = 0; f < F; ++f) {
    grow_box(frames[f], lo, hi, any);
    if (has_kp) grow_box(sk->keypoints[f], lo, hi, any);
  }
  if (!any) lo = {-1, -1, -1}, hi = {1, 1, 1};

  for (int f = 0; f < F; ++f) {
    const Viewport vp{(f % cols) * TW, (f / cols) * TH, TW, TH};
    const Camera cam = Camera::fit(lo, hi, vp, opt.camera);
    const double c[3] = {0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])};
    const double dc = cam.project(c).depth, R = cam.radius();

    // Layer 1: the points.
    const Tensor<T>& P = frames[f];
    const index_t n = P.dim(0), pc = P.dim(1);
    const index_t stride =
        opt.max_points_per_frame > 0 && n > opt.max_points_per_frame ? (n + opt.max_points_per_frame - 1) / opt.max_points_per_frame : 1;
    for (index_t i = 0; i < n; i += stride) {
      const double p[3] = {double(P[i * pc]), double(P[i * pc + 1]), double(P[i * pc + 2])};
      const ScreenPoint s = cam.project(p);
      if (!s.visible) continue;
      const double t = std::clamp((s.depth - (dc - R)) / (2 * R), 0.0, 1.0);
      const std::uint8_t g = std::uint8_t(70 + std::lround(120 * t));
      draw_disc(img, s.x, s.y, s.depth, opt.point_radius, Rgb{g, g, g}, opt.antialias, &vp);
    }

    // Layer 2: the skeleton, over the points.
    if (has_kp) {
      img.clear_depth();
      const Tensor<T>& kp = sk->keypoints[f];
      const int K = int(kp.dim(0)), kc = int(kp.dim(1));
      std::vector<ScreenPoint> s(K);
      std::vector<char> dim(K, 0);
      for (int k = 0; k < K; ++k) {
        const double p[3] = {double(kp[k * kc]), double(kp[k * kc + 1]), double(kp[k * kc + 2])};
        s[k] = cam.project(p);
        if (!sk->intensity.empty()) dim[k] = sk->intensity[f][k] < opt.dim_threshold;
      }
      for (int k = 0; k < int(sk->parents.size()); ++k) {
        const int p = sk->parents[k];
        if (p < 0) continue;
        const bool faint = dim[k] || dim[p];
        draw_line(img, s[p], s[k], faint ? 0.5 * opt.bone_width : opt.bone_width,
                  faint ? fade(palette(k)) : palette(k), opt.antialias, &vp);
      }
      for (int k = 0; k < K; ++k) {
        if (!s[k].visible) continue;
        const bool is_root = !sk->parents.empty() && sk->parents[k] < 0;
        Rgb col = is_root ? Rgb{0, 0, 0} : palette(k);
        if (dim[k]) col = fade(col);
        const double r = dim[k] ? 0.6 * opt.joint_radius : opt.joint_radius;
        // A dot is a ball: its depth is the ball's front, so it covers the bones that start at its centre.
        draw_disc(img, s[k].x, s[k].y, s[k].depth - r * cam.pixel_size(s[k].depth), r, col, opt.antialias, &vp);
      }
    }
    // Tile frame.
    const Rgb edge{210, 210, 210};
    img.fill_rect(vp.x, vp.y, vp.x + TW, vp.y + 1, edge);
    img.fill_rect(vp.x, vp.y + TH - 1, vp.x + TW, vp.y + TH, edge);
    img.fill_rect(vp.x, vp.y, vp.x + 1, vp.y + TH, edge);
    img.fill_rect(vp.x + TW - 1, vp.y, vp.x + TW, vp.y + TH, edge);
  }
  return img;
}

// render_preview, then write_png (temp file + rename). Errors name the path.
template <class T>
void write_preview_png(const std::string& path, const std::vector<Tensor<T>>& frames,
                       const typename preview_detail::Same<PreviewSkeleton<T>>::type* sk = nullptr,
                       const PreviewOptions& opt = {}) {
  write_png(path, render_preview(frames, sk, opt));
}

}  // namespace viz
}  // namespace marionette
