// viz/raster.hpp and viz/preview.hpp: determinism (pixel hash across runs), something is drawn where it
// should be, the PNG file is written atomically, errors.
#include <marionette/viz/preview.hpp>

#include <filesystem>
#include <unistd.h>

#include "testing.hpp"

using namespace marionette;
using mt_test::error_message;

namespace {

constexpr double kPixelTol = 1e-9;  // projected coordinates of exactly representable inputs

// A y-up stick figure: 5 keypoints (pelvis root, chest, head, two feet), points sampled along the bones,
// swaying over T frames.
struct Clip {
  std::vector<Tensor<float>> points;
  viz::PreviewSkeleton<float> skeleton;
};

Clip make_clip(int T, std::uint64_t seed) {
  Clip c;
  Rng rng(seed);
  c.skeleton.parents = {-1, 0, 1, 0, 0};
  for (int t = 0; t < T; ++t) {
    const float s = 0.1f * float(t);
    const std::vector<float> kp = {0.0f + s, 0.0f, 0.0f, 1.0f, 0.0f,            // pelvis
                                   0.1f + s, 0.6f, 0.0f, 1.0f, 0.0f,            // chest
                                   0.1f + s, 0.9f, 0.05f, 1.0f, 0.0f,           // head
                                   -0.2f + s, -0.8f, 0.0f, 1.0f, 0.0f,          // left foot
                                   0.25f + s, -0.8f, 0.1f, 1.0f, 0.0f};         // right foot
    Tensor<float> k = Tensor<float>::from(Shape{5, 5}, kp);  // 5 columns: xyz, alpha, unused
    c.skeleton.keypoints.push_back(k);
    c.skeleton.intensity.push_back({1.0, 1.0, 0.1, 1.0, 1.0});  // the head is dim
    std::vector<float> p;
    for (int b = 1; b < 5; ++b) {
      const int a = c.skeleton.parents[b];
      for (int i = 0; i < 150; ++i) {
        const float u = float(rng.uniform());
        for (int d = 0; d < 3; ++d)
          p.push_back(k[a * 5 + d] + u * (k[b * 5 + d] - k[a * 5 + d]) + float(rng.normal(0, 0.03)));
      }
    }
    c.points.push_back(Tensor<float>::from(Shape{index_t(p.size() / 3), 3}, p));
  }
  return c;
}

bool is_white(viz::Rgb c) { return c.r == 255 && c.g == 255 && c.b == 255; }

}  // namespace

TEST_CASE("viz: the same clip renders to the same pixels, and draws points, bones and joints") {
  const Clip c = make_clip(6, 1);
  viz::PreviewOptions opt;
  opt.columns = 4;
  opt.tile_width = 160;
  opt.tile_height = 120;
  const viz::Image a = viz::render_preview(c.points, &c.skeleton, opt);
  const viz::Image b = viz::render_preview(make_clip(6, 1).points, &c.skeleton, opt);
  REQUIRE(a.width() == 4 * 160);
  REQUIRE(a.height() == 2 * 120);
  CHECK(viz::pixel_hash(a) == viz::pixel_hash(b));

  // Something is drawn in every used tile, nothing in the two unused ones (beyond their frame).
  for (int tile = 0; tile < 8; ++tile) {
    int drawn = 0;
    for (int y = 1; y < 119; ++y)
      for (int x = 1; x < 159; ++x) drawn += !is_white(a.at((tile % 4) * 160 + x, (tile / 4) * 120 + y));
    CAPTURE(tile);
    if (tile < 6)
      CHECK(drawn > 500);
    else
      CHECK(drawn == 0);
  }

  // The root's dot is black at its projection; the camera is fitted to the clip's box in each tile.
  std::array<double, 3> lo{1e9, 1e9, 1e9}, hi{-1e9, -1e9, -1e9};
  auto grow = [&](const Tensor<float>& p) {
    for (index_t i = 0; i < p.dim(0); ++i)
      for (int d = 0; d < 3; ++d) {
        lo[d] = std::min(lo[d], double(p[i * p.dim(1) + d]));
        hi[d] = std::max(hi[d], double(p[i * p.dim(1) + d]));
      }
  };
  for (int t = 0; t < 6; ++t) {
    grow(c.points[t]);
    grow(c.skeleton.keypoints[t]);
  }
  for (int t = 0; t < 6; ++t) {
    const viz::Viewport vp{(t % 4) * 160, (t / 4) * 120, 160, 120};
    const viz::Camera cam = viz::Camera::fit(lo, hi, vp, opt.camera);
    const Tensor<float>& k = c.skeleton.keypoints[t];
    const double root[3] = {k[0], k[1], k[2]};
    const viz::ScreenPoint s = cam.project(root);
    const viz::Rgb px = a.at(int(s.x), int(s.y));
    CAPTURE(t);
    CHECK((px.r == 0 && px.g == 0 && px.b == 0));
    // A bright non-root joint has its palette colour (joint 1: orange-ish {255,127,14}).
    const double chest[3] = {k[5], k[6], k[7]};
    const viz::ScreenPoint sc = cam.project(chest);
    const viz::Rgb pc = a.at(int(sc.x), int(sc.y));
    CHECK((pc.r == 255 && pc.g == 127 && pc.b == 14));
  }
}

TEST_CASE("viz: camera framing, perspective, plain lines, points only") {
  const viz::Viewport vp{10, 20, 100, 80};
  for (auto proj : {viz::Projection::kOrthographic, viz::Projection::kPerspective}) {
    viz::CameraOptions co;
    co.projection = proj;
    const viz::Camera cam = viz::Camera::fit({-1, -2, -3}, {3, 2, 1}, vp, co);
    const double centre[3] = {1, 0, -1};
    const viz::ScreenPoint s = cam.project(centre);
    CHECK(std::abs(s.x - 60.0) < kPixelTol);
    CHECK(std::abs(s.y - 60.0) < kPixelTol);
    CHECK(s.visible);
  }
  const Clip c = make_clip(3, 2);
  viz::PreviewOptions opt;
  opt.tile_width = opt.tile_height = 96;
  const auto ortho = viz::pixel_hash(viz::render_preview(c.points, &c.skeleton, opt));
  opt.camera.projection = viz::Projection::kPerspective;
  const viz::Image persp = viz::render_preview(c.points, &c.skeleton, opt);
  CHECK(viz::pixel_hash(persp) != ortho);
  CHECK(viz::pixel_hash(viz::render_preview(c.points, &c.skeleton, opt)) == viz::pixel_hash(persp));
  opt.antialias = false;
  const viz::Image plain = viz::render_preview(c.points, &c.skeleton, opt);
  CHECK(viz::pixel_hash(viz::render_preview(c.points, &c.skeleton, opt)) == viz::pixel_hash(plain));
  // Points only (no skeleton): only greys.
  const viz::Image gray = viz::render_preview(c.points, nullptr, opt);
  int grey_pixels = 0;
  for (int y = 0; y < gray.height(); ++y)
    for (int x = 0; x < gray.width(); ++x) {
      const viz::Rgb p = gray.at(x, y);
      CHECK((p.r == p.g && p.g == p.b));
      grey_pixels += p.r < 200;
    }
  CHECK(grey_pixels > 300);
}

TEST_CASE("viz: write_preview_png writes a PNG atomically, byte-identical across runs") {
  const mt_test::TempDir tmp("viz");
  const std::filesystem::path& dir = tmp.path;
  const Clip c = make_clip(4, 3);
  viz::PreviewOptions opt;
  opt.columns = 2;
  opt.tile_width = opt.tile_height = 64;
  const std::string p1 = (dir / "a.png").string(), p2 = (dir / "b.png").string();
  viz::write_preview_png(p1, c.points, &c.skeleton, opt);
  viz::write_preview_png(p2, c.points, &c.skeleton, opt);
  const std::string a = mt_test::read_bytes(p1), b = mt_test::read_bytes(p2);
  REQUIRE(a.size() > 8);
  CHECK(a.compare(0, 8, "\x89PNG\r\n\x1a\n") == 0);
  CHECK(a == b);
  viz::write_preview_png(p1, c.points, &c.skeleton, opt);  // overwrite in place
  CHECK(mt_test::read_bytes(p1) == a);
  int files = 0;
  for (const auto& e : std::filesystem::directory_iterator(dir)) {
    ++files;
    CHECK(e.path().string().find(".tmp.") == std::string::npos);
  }
  CHECK(files == 2);
  const std::string bad = (dir / "no_such_dir" / "x.png").string();
  const std::string msg = error_message([&] { viz::write_preview_png(bad, c.points, &c.skeleton, opt); });
  CHECK(msg.find("viz::write_png: " + bad) != std::string::npos);
  std::filesystem::remove_all(dir);
}

TEST_CASE("viz: bad inputs") {
  const Clip c = make_clip(2, 4);
  CHECK(error_message([] { viz::render_preview(std::vector<Tensor<float>>{}); }).find("no frames") != std::string::npos);
  CHECK(error_message([] { viz::render_preview(std::vector<Tensor<float>>{Tensor<float>::zeros(Shape{3, 2})}); })
            .find("frame 0 must be (N, >=3), got (3, 2)") != std::string::npos);
  viz::PreviewSkeleton<float> sk = c.skeleton;
  sk.parents = {-1, 0, 7, 0, 0};
  CHECK(error_message([&] { viz::render_preview(c.points, &sk); }).find("parents[2] = 7") != std::string::npos);
  sk = c.skeleton;
  sk.keypoints.pop_back();
  CHECK(error_message([&] { viz::render_preview(c.points, &sk); }).find("1 keypoint frames for 2") != std::string::npos);
  CHECK(error_message([] { viz::Image(0, 5); }).find("viz::Image") != std::string::npos);
}
