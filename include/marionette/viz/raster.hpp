// marionette/viz/raster.hpp: a small deterministic software rasterizer: point splats and lines with a
// z-buffer, an orthographic or perspective camera framing a bounding box, PNG output.
//
//   viz::Image img(256, 256);                                   // white, empty z-buffer
//   viz::Camera cam = viz::Camera::fit(lo, hi, {0, 0, 256, 256}, viz::CameraOptions{});
//   double sx, sy, z;  cam.project(p, sx, sy, z);               // world -> pixel (x right, y down), depth
//   viz::draw_disc(img, sx, sy, z, 1.5, viz::Rgb{90, 90, 90});  // a splat
//   viz::draw_line(img, a, b, 2.0, viz::Rgb{200, 30, 30});      // a bone (ScreenPoint a, b)
//   viz::write_png("out.png", img);                             // temp file + rename
//
// Why software: Open3D's offscreen rendering (the original's) needs a display or EGL and is a known
// source of black images on servers (ECOSYSTEM.md §3). Everything here is plain sequential float math
// over a fixed drawing order, so the same input gives the same pixels (tests hash the buffer).
//
// Conventions
// * Pixel (x, y) covers [x, x+1) x [y, y+1); its sample point is its centre. y grows downwards.
// * Depth: smaller is closer. A pixel is written if its depth is strictly closer than the z-buffer.
// * Coverage: with antialias, coverage = clamp(r + 0.5 - d, 0, 1) (d = centre-to-shape distance) and the
//   colour is blended by it; the depth is written only where coverage >= 0.5. Without antialias a pixel is
//   covered iff d <= max(r, 0.5), so a shape always covers the pixel holding its centre.
// * Every primitive is clipped to a Viewport, so tiles of a grid do not bleed into each other.
//
// PNG encoding uses stb_image_write (libstb-dev). This header compiles its implementation as `static`
// functions (STB_IMAGE_WRITE_STATIC), so it can be included in any number of translation units of a
// header-mostly library with no link-time duplicates and no "define the implementation in exactly one
// file" rule for users. A translation unit that already compiles stb_image_write's implementation itself
// defines MARIONETTE_STB_IMAGE_WRITE_EXTERNAL before including this header (then only the declarations
// are included and its own implementation is used).
#pragma once
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <limits>
#include <string>
#include <vector>

#ifndef INCLUDE_STB_IMAGE_WRITE_H
#ifndef MARIONETTE_STB_IMAGE_WRITE_EXTERNAL
#define STB_IMAGE_WRITE_STATIC
#define STB_IMAGE_WRITE_IMPLEMENTATION
#include <stb/stb_image_write.h>
#undef STB_IMAGE_WRITE_IMPLEMENTATION
#else
#include <stb/stb_image_write.h>
#endif
#endif

#include "../core/error.hpp"
#include "../io/atomic_file.hpp"

namespace marionette {
namespace viz {

struct Rgb {
  std::uint8_t r = 0, g = 0, b = 0;
};

// A w x h RGB8 image with a float z-buffer.
class Image {
 public:
  Image() = default;
  Image(int width, int height, Rgb background = Rgb{255, 255, 255}) : w_(width), h_(height) {
    MARIONETTE_CHECK(width >= 1 && height >= 1 && width <= 16384 && height <= 16384,
                     "viz::Image: size must be in 1..16384, got ", width, " x ", height);
    rgb_.resize(std::size_t(w_) * h_ * 3);
    for (std::size_t i = 0; i < std::size_t(w_) * h_; ++i) {
      rgb_[3 * i] = background.r;
      rgb_[3 * i + 1] = background.g;
      rgb_[3 * i + 2] = background.b;
    }
    clear_depth();
  }
  int width() const { return w_; }
  int height() const { return h_; }
  const std::vector<std::uint8_t>& pixels() const { return rgb_; }  // row-major RGB, h * w * 3
  Rgb at(int x, int y) const {
    const std::size_t i = 3 * (std::size_t(y) * w_ + x);
    return Rgb{rgb_[i], rgb_[i + 1], rgb_[i + 2]};
  }
  float depth_at(int x, int y) const { return z_[std::size_t(y) * w_ + x]; }
  void clear_depth() { z_.assign(std::size_t(w_) * h_, std::numeric_limits<float>::infinity()); }

  // Depth-tested write of colour c with coverage in (0, 1].
  void shade(int x, int y, float depth, Rgb c, float coverage) {
    const std::size_t i = std::size_t(y) * w_ + x;
    if (!(depth < z_[i])) return;
    if (coverage >= 0.5f) z_[i] = depth;
    std::uint8_t* p = &rgb_[3 * i];
    const std::uint8_t src[3] = {c.r, c.g, c.b};
    for (int k = 0; k < 3; ++k)
      p[k] = std::uint8_t(std::lround(float(p[k]) + (float(src[k]) - float(p[k])) * coverage));
  }
  // Unconditional fill of a rectangle (no depth), clipped to the image.
  void fill_rect(int x0, int y0, int x1, int y1, Rgb c) {
    for (int y = std::max(0, y0); y < std::min(h_, y1); ++y)
      for (int x = std::max(0, x0); x < std::min(w_, x1); ++x) {
        std::uint8_t* p = &rgb_[3 * (std::size_t(y) * w_ + x)];
        p[0] = c.r;
        p[1] = c.g;
        p[2] = c.b;
      }
  }

 private:
  int w_ = 0, h_ = 0;
  std::vector<std::uint8_t> rgb_;
  std::vector<float> z_;
};

// A pixel rectangle [x, x+w) x [y, y+h).
struct Viewport {
  int x = 0, y = 0, w = 0, h = 0;
};

struct ScreenPoint {
  double x = 0, y = 0, depth = 0;
  bool visible = false;  // false if behind a perspective camera
};

enum class Projection { kOrthographic, kPerspective };

struct CameraOptions {
  Projection projection = Projection::kOrthographic;
  double yaw_deg = 30;    // rotation about the world y axis (y-up data): 0 = looking at the x-y plane from +z
  double pitch_deg = 15;  // tilt: positive looks slightly down on the subject
  double fov_deg = 40;    // perspective only: full field of view fitted to the bounding sphere
  double margin = 0.06;   // fraction of the half-size left empty around the bounding sphere
};

// A camera that frames a box [lo, hi] in a viewport: orthographic fits the box's projected corners,
// perspective fits its bounding sphere in the field of view. World data is y-up; the camera
// looks from the front (+z) towards -z after the yaw/pitch rotation; screen x is right, screen y up (the
// pixel y flips it).
class Camera {
 public:
  static Camera fit(const std::array<double, 3>& lo, const std::array<double, 3>& hi, const Viewport& vp,
                    const CameraOptions& opt = {}) {
    MARIONETTE_CHECK(vp.w >= 1 && vp.h >= 1, "viz::Camera::fit: empty viewport ", vp.w, " x ", vp.h);
    MARIONETTE_CHECK(opt.margin >= 0 && opt.margin < 1, "viz::Camera::fit: margin must be in [0, 1), got ",
                     opt.margin);
    MARIONETTE_CHECK(opt.projection == Projection::kOrthographic || (opt.fov_deg > 1 && opt.fov_deg < 170),
                     "viz::Camera::fit: fov_deg must be in (1, 170), got ", opt.fov_deg);
    Camera c;
    c.opt_ = opt;
    double r2 = 0;
    for (int i = 0; i < 3; ++i) {
      MARIONETTE_CHECK(std::isfinite(lo[i]) && std::isfinite(hi[i]) && lo[i] <= hi[i],
                       "viz::Camera::fit: bad bounding box on axis ", i, ": [", lo[i], ", ", hi[i], "]");
      c.center_[i] = 0.5 * (lo[i] + hi[i]);
      r2 += 0.25 * (hi[i] - lo[i]) * (hi[i] - lo[i]);
    }
    c.radius_ = std::max(std::sqrt(r2), 1e-9);
    const double kDeg = 3.14159265358979323846 / 180.0;
    const double cy = std::cos(opt.yaw_deg * kDeg), sy = std::sin(opt.yaw_deg * kDeg);
    const double cp = std::cos(opt.pitch_deg * kDeg), sp = std::sin(opt.pitch_deg * kDeg);
    // R = Rx(pitch) * Ry(yaw): camera coords of a world offset.
    const double ry[3][3] = {{cy, 0, sy}, {0, 1, 0}, {-sy, 0, cy}};
    const double rx[3][3] = {{1, 0, 0}, {0, cp, -sp}, {0, sp, cp}};
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        c.rot_[i][j] = 0;
        for (int k = 0; k < 3; ++k) c.rot_[i][j] += rx[i][k] * ry[k][j];
      }
    c.cx_ = vp.x + 0.5 * vp.w;
    c.cy_ = vp.y + 0.5 * vp.h;
    const double half = 0.5 * std::min(vp.w, vp.h) * (1.0 - opt.margin);
    if (opt.projection == Projection::kOrthographic) {
      // Fit the 8 projected box corners in both directions (tighter than the sphere; a box projects
      // symmetrically about its centre, so the centre stays in the middle of the viewport).
      double ex = 0, ey = 0;
      for (int corner = 0; corner < 8; ++corner) {
        double q[3];
        for (int i = 0; i < 3; ++i) q[i] = ((corner >> i) & 1 ? hi[i] : lo[i]) - c.center_[i];
        ex = std::max(ex, std::abs(c.rot_[0][0] * q[0] + c.rot_[0][1] * q[1] + c.rot_[0][2] * q[2]));
        ey = std::max(ey, std::abs(c.rot_[1][0] * q[0] + c.rot_[1][1] * q[1] + c.rot_[1][2] * q[2]));
      }
      const double sx = ex > 0 ? 0.5 * vp.w * (1.0 - opt.margin) / ex : std::numeric_limits<double>::infinity();
      const double sy = ey > 0 ? 0.5 * vp.h * (1.0 - opt.margin) / ey : std::numeric_limits<double>::infinity();
      c.scale_ = std::min(sx, sy);
      if (!std::isfinite(c.scale_)) c.scale_ = half / c.radius_;  // a single point
    } else {
      const double t = std::tan(0.5 * opt.fov_deg * kDeg);
      c.dist_ = c.radius_ / std::sin(0.5 * opt.fov_deg * kDeg);  // the sphere exactly fills the field of view
      c.scale_ = half / t;
    }
    return c;
  }

  ScreenPoint project(const double p[3]) const {
    double q[3] = {p[0] - center_[0], p[1] - center_[1], p[2] - center_[2]};
    double v[3];
    for (int i = 0; i < 3; ++i) v[i] = rot_[i][0] * q[0] + rot_[i][1] * q[1] + rot_[i][2] * q[2];
    ScreenPoint s;
    if (opt_.projection == Projection::kOrthographic) {
      s.x = cx_ + scale_ * v[0];
      s.y = cy_ - scale_ * v[1];
      s.depth = -v[2];
      s.visible = true;
    } else {
      const double z = dist_ - v[2];  // distance along the view axis from the eye at +dist
      s.visible = z > 1e-9 * radius_;
      const double inv = s.visible ? 1.0 / z : 0.0;
      s.x = cx_ + scale_ * v[0] * inv;
      s.y = cy_ - scale_ * v[1] * inv;
      s.depth = z;
    }
    return s;
  }
  double radius() const { return radius_; }
  // World length of one pixel at a given depth (as returned by project()).
  double pixel_size(double depth) const {
    return opt_.projection == Projection::kOrthographic ? 1.0 / scale_ : std::max(depth, 0.0) / scale_;
  }

 private:
  CameraOptions opt_;
  double center_[3] = {0, 0, 0};
  double rot_[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  double radius_ = 1, scale_ = 1, dist_ = 1, cx_ = 0, cy_ = 0;
};

namespace raster_detail {
inline float coverage(double d, double r, bool antialias) {
  if (antialias) return float(std::clamp(r + 0.5 - d, 0.0, 1.0));
  return d <= std::max(r, 0.5) ? 1.0f : 0.0f;
}
inline void clip_box(const Image& img, const Viewport& vp, double x0, double y0, double x1, double y1, int& ix0,
                     int& iy0, int& ix1, int& iy1) {
  const int vx1 = std::min(img.width(), vp.x + vp.w), vy1 = std::min(img.height(), vp.y + vp.h);
  ix0 = std::max({0, vp.x, int(std::floor(std::max(x0, -1e6)))});
  iy0 = std::max({0, vp.y, int(std::floor(std::max(y0, -1e6)))});
  ix1 = std::min(vx1, int(std::ceil(std::min(x1, 1e6))) + 1);
  iy1 = std::min(vy1, int(std::ceil(std::min(y1, 1e6))) + 1);
}
inline Viewport whole(const Image& img) { return Viewport{0, 0, img.width(), img.height()}; }
}  // namespace raster_detail

// A filled disc of radius r (pixels) centred at (sx, sy), constant depth.
inline void draw_disc(Image& img, double sx, double sy, double depth, double r, Rgb c, bool antialias = true,
                      const Viewport* clip = nullptr) {
  if (!std::isfinite(sx) || !std::isfinite(sy) || !std::isfinite(depth)) return;
  const Viewport vp = clip ? *clip : raster_detail::whole(img);
  const double reach = std::max(r, 0.5) + 1.0;
  int x0, y0, x1, y1;
  raster_detail::clip_box(img, vp, sx - reach, sy - reach, sx + reach, sy + reach, x0, y0, x1, y1);
  for (int y = y0; y < y1; ++y)
    for (int x = x0; x < x1; ++x) {
      const double dx = x + 0.5 - sx, dy = y + 0.5 - sy;
      const float cov = raster_detail::coverage(std::sqrt(dx * dx + dy * dy), r, antialias);
      if (cov > 0) img.shade(x, y, float(depth), c, cov);
    }
}

// A segment of the given width (pixels) from a to b, depth interpolated along it, round caps.
inline void draw_line(Image& img, const ScreenPoint& a, const ScreenPoint& b, double width, Rgb c,
                      bool antialias = true, const Viewport* clip = nullptr) {
  if (!a.visible || !b.visible) return;
  for (double v : {a.x, a.y, a.depth, b.x, b.y, b.depth})
    if (!std::isfinite(v)) return;
  const Viewport vp = clip ? *clip : raster_detail::whole(img);
  const double hw = 0.5 * width, reach = std::max(hw, 0.5) + 1.0;
  int x0, y0, x1, y1;
  raster_detail::clip_box(img, vp, std::min(a.x, b.x) - reach, std::min(a.y, b.y) - reach,
                          std::max(a.x, b.x) + reach, std::max(a.y, b.y) + reach, x0, y0, x1, y1);
  const double ex = b.x - a.x, ey = b.y - a.y, len2 = ex * ex + ey * ey;
  for (int y = y0; y < y1; ++y)
    for (int x = x0; x < x1; ++x) {
      const double px = x + 0.5 - a.x, py = y + 0.5 - a.y;
      const double t = len2 > 0 ? std::clamp((px * ex + py * ey) / len2, 0.0, 1.0) : 0.0;
      const double dx = px - t * ex, dy = py - t * ey;
      const float cov = raster_detail::coverage(std::sqrt(dx * dx + dy * dy), hw, antialias);
      if (cov > 0) img.shade(x, y, float(a.depth + t * (b.depth - a.depth)), c, cov);
    }
}

// FNV-1a over the pixel buffer: a cheap fingerprint for determinism tests.
inline std::uint64_t pixel_hash(const Image& img) {
  std::uint64_t h = 1469598103934665603ull;
  for (std::uint8_t v : img.pixels()) {
    h ^= v;
    h *= 1099511628211ull;
  }
  return h;
}

// The PNG bytes of an image (stb_image_write, default compression).
inline std::string encode_png(const Image& img) {
  MARIONETTE_CHECK(img.width() > 0 && img.height() > 0, "viz::encode_png: empty image");
  std::string out;
  auto sink = [](void* ctx, void* data, int size) {
    static_cast<std::string*>(ctx)->append(static_cast<const char*>(data), std::size_t(size));
  };
  const int ok = stbi_write_png_to_func(sink, &out, img.width(), img.height(), 3, img.pixels().data(),
                                        img.width() * 3);
  MARIONETTE_CHECK(ok != 0 && !out.empty(), "viz::encode_png: stb_image_write failed for a ", img.width(), " x ",
                   img.height(), " image");
  return out;
}

// Encodes and writes atomically (temp file + rename).
inline void write_png(const std::string& path, const Image& img) {
  write_file_atomic(path, encode_png(img), "viz::write_png");
}

}  // namespace viz
}  // namespace marionette
