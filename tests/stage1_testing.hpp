// tests/stage1_testing.hpp: the tiny stage-1 setup and the small synthetic body shared by the pipeline tests.
#pragma once
#include <marionette/pipeline/stage1.hpp>

#include <cmath>

namespace mt_test {

// The smallest stage-1 options that still run every part of the pipeline: the fast configuration at widths 8,
// hourglass 4/4/4 and decoder 4/4/4, the panda preset, 4-frame clips, no progress lines, no tree.json at the end
// (Stage1Options::write_tree; the tests of the tree turn it on). For tests of what the
// pipeline does, not of how well it learns (tests/test_stage1_e2e.cpp is that).
inline marionette::pipeline::Stage1Options tiny_stage1_options(std::uint64_t seed, long long steps) {
  marionette::pipeline::Stage1Options o;
  o.preset = "panda";
  o.detector.width = 8;
  o.detector.context_width = 8;
  o.detector.hg_widths = {4, 4, 4};
  o.detector.dec_adjust = 4;
  o.detector.dec_mid = 4;
  o.detector.dec_out = 4;
  o.clip_len = 4;
  o.steps = steps;
  o.quiet = true;
  o.seed = seed;
  o.write_tree = false;  // the detection pass at the end, where a test asks for the tree (session 36)
  return o;
}

// A two-part body: a static block and a bar swinging about its end, in metres, offset from the origin.
inline marionette::Sequence swinging_bar(int frames, std::uint64_t seed) {
  marionette::Rng rng(seed);
  marionette::Sequence s;
  s.source = "swinging_bar";
  for (int t = 0; t < frames; ++t) {
    marionette::Points p(600, 3);
    const double a = 0.6 * std::sin(0.5 * t);
    for (int i = 0; i < 600; ++i) {
      if (i < 300) {
        p.row(i) << float(10 + rng.uniform(0, 0.4)), float(2 + rng.uniform(0, 0.4)), float(-3 + rng.uniform(0, 0.4));
      } else {
        double r = rng.uniform(0, 0.8), w = rng.uniform(-0.05, 0.05);
        p.row(i) << float(10.4 + r * std::cos(a)), float(2.2 + r * std::sin(a) + w), float(-2.8 + w);
      }
    }
    s.frames.push_back(p);
  }
  return s;
}

}  // namespace mt_test
