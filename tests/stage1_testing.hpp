// tests/stage1_testing.hpp: the tiny stage-1 setup shared by the pipeline tests.
#pragma once
#include <marionette/pipeline/stage1.hpp>

namespace mt_test {

// The smallest stage-1 options that still run every part of the pipeline: the fast configuration at widths 8,
// hourglass 4/4/4 and decoder 4/4/4, the panda preset, 4-frame clips, no progress lines. For tests of what the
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
  return o;
}

}  // namespace mt_test
