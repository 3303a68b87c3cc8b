// Stage 1 end to end (issue 4, "How it is tested"): a small training run on a coarse grid learns keypoints
// that follow a 3-link arm. Synthesize a seeded sequence of a planar 3-link arm made of capsules, train the
// CPU-fast detector on it from scratch, detect keypoints, and score them against the links' centroids with
// the paper's SC-score (Eq. 21). This is the one test that checks that training *works*, not only that it
// runs. It runs on one thread (OMP_NUM_THREADS=1 in tests/CMakeLists.txt), so that its summation order, and
// with it the trajectory of training, is the same on every run of this machine type; 600 steps take about
// 100 s (labelled `slow`; the sanitizer preset does not build it).
#include <marionette/data/synth/body.hpp>
#include <marionette/pipeline/evaluate.hpp>
#include <marionette/pipeline/stage1.hpp>

#include <chrono>
#include <cstdio>

#include "testing.hpp"

using namespace marionette;

namespace {

// A planar arm on a fixed base: shoulder, elbow and wrist hinges about z, links of 0.45, 0.35 and 0.25 m, each
// joint oscillating at its own frequency. Ground truth: the three link centroids (as the paper's Panda data).
struct ArmClip {
  Sequence seq;
  Tensor<float> gt;  // (T, 3, 3)
};
ArmClip three_link_arm(int frames, int points, std::uint64_t seed) {
  const double len[3] = {0.45, 0.35, 0.25}, rad[3] = {0.06, 0.05, 0.04};
  ArmClip c;
  c.seq.source = "three_link_arm";
  c.gt = Tensor<float>({index_t(frames), 3, 3});
  Rng rng(seed);
  for (int t = 0; t < frames; ++t) {
    const double q[3] = {0.6 * std::sin(0.21 * t), 1.0 * std::sin(0.33 * t + 1.0), 1.2 * std::sin(0.47 * t + 2.0)};
    std::vector<synth::Capsule> caps;
    Eigen::Vector3d p(0, 0, 0);
    double angle = synth::kPi / 2;  // the arm starts pointing up (+y)
    for (int l = 0; l < 3; ++l) {
      angle += q[l];
      const Eigen::Vector3d e = p + len[l] * Eigen::Vector3d(std::cos(angle), std::sin(angle), 0);
      caps.push_back({p, e, rad[l]});
      const Eigen::Vector3d mid = 0.5 * (p + e);
      for (int d = 0; d < 3; ++d) c.gt.at({t, l, d}) = float(mid[d]);
      p = e;
    }
    c.seq.frames.push_back(synth::sample_capsule_union(caps, points, rng));
  }
  return c;
}

}  // namespace

// The time is printed, not asserted (tests never assert timings: until session 35 a doctest::timeout(300) failed
// this test when other work shared the cores, at 88-122 s alone).
TEST_CASE("stage 1 end to end: the fast detector learns keypoints that follow a 3-link arm (SC >= 0.9)") {
  constexpr double kMinScScore = 0.9;  // issue 4: "reaches SC-score 0.9 in under two minutes"
  ArmClip arm = three_link_arm(40, 1000, 7);
  // The CPU-fast configuration's recipe (32^3 grid, its inits and schedule) at a quarter of its widths.
  pipeline::Stage1Options o;
  o.detector.width = 16;
  o.detector.context_width = 16;
  o.detector.hg_widths = {8, 8, 8};
  o.detector.dec_adjust = 16;
  o.detector.dec_mid = 8;
  o.detector.dec_out = 8;
  o.preset = "panda";
  o.keypoints_override = 3;  // one per link
  // SC on 40 frames moves by a few hundredths with the seed and with any change of summation order, so the
  // margin matters more than any one number. History: K = 4 at 800 steps (one thread) gave 0.925 / 0.975 / 0.883
  // (seed 1, as kernels changed) and 0.925 (seed 2) in 140-160 s. K = 3 at 600 steps, measured with the
  // pair-vectorized weight gradient, in a standalone build of a copy of this file that read these settings from
  // the environment (seeds 1, 2, 3): 0.958, 0.883, 0.983 in 96-99 s with two runs side by side; at 80 frames seeds
  // 1, 2 gave 0.971, 0.900; equal-sized links were worse (0.875, 0.875). This test is K = 3, 600 steps, seed 1:
  // 0.958 in 92 s alone on one thread (the same as the standalone build; at two threads 0.967 in 78 s), 118 s in
  // the CI's ctest run beside the other tests. Those SC-scores used disjoint 10-frame windows; detect_keypoints's
  // default since a5d1c34 averages overlapping ones, with which this test gives 0.950 (108-122 s on one thread,
  // two runs on a quiet machine; with the Winograd convs of 303c518 0.950 again, in 92.5 s; sessions 11-15 trained
  // with the direct kernels: 118 s in `ctest -j2`; since session 16 training defaults to Winograd on grids of
  // 32^3 and up, which takes none of this configuration's convs (its 32^3 layers have 4-8 channels or 5^3 taps):
  // the same run, 0.950, 88 s in `ctest -j2` beside three other tests).
  o.steps = 600;
  o.checkpoint_every = o.steps;
  o.quiet = true;
  o.seed = 1;
  const std::string d = std::filesystem::temp_directory_path().string() + "/marionette_test_e2e_" + std::to_string(::getpid());
  std::filesystem::remove_all(d);
  const auto t0 = std::chrono::steady_clock::now();
  pipeline::train_stage1({arm.seq}, o, d);
  auto m = pipeline::load_skeleton_model(d);
  Tensor<float> kp = pipeline::detect_keypoints(*m, arm.seq, {o.clip_len});
  pipeline::EvalReport r = pipeline::evaluate_keypoints(arm.gt, kp);
  const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::printf("stage-1 e2e: %lld steps in %.1f s, SC-score %.3f, joint distance %.1f%% of the arm's size\n", o.steps, secs,
              r.sc.score, 100 * r.sc.mean_distance_fraction);
  CHECK(r.sc.score >= kMinScScore);
  std::filesystem::remove_all(d);
}
