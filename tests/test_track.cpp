// The assignment solver (geometry/assignment.hpp) against brute force, and keypoint identity tracking
// (pipeline/track.hpp) on hand-built sequences with switched labels, jitter and a switched start.
#include <marionette/core/rng.hpp>
#include <marionette/pipeline/track.hpp>

#include <algorithm>
#include <cmath>
#include <numeric>

#include "testing.hpp"

using namespace marionette;
using mt_test::error_message;

namespace {

double assignment_cost(const std::vector<double>& c, int n, const std::vector<int>& col) {
  double s = 0;
  for (int i = 0; i < n; ++i) s += c[std::size_t(i) * n + col[std::size_t(i)]];
  return s;
}

// K keypoints on separate circles (radius 0.3, centres 1 m apart), moving 2 cm per frame; intensity column
// = 0.1 * (k + 1) so a test can see which channel a slot holds. The tests pass 2.5 m as the extent.
Tensor<float> circles(int L, int K) {
  Tensor<float> kp({L, K, 4});
  for (int t = 0; t < L; ++t)
    for (int k = 0; k < K; ++k) {
      const double a = 0.067 * t + 0.9 * k;
      float* p = kp.data() + (index_t(t) * K + k) * 4;
      p[0] = float(1.0 * k + 0.3 * std::cos(a));
      p[1] = float(0.3 * std::sin(a));
      p[2] = float(0.1 * k);
      p[3] = float(0.1 * (k + 1));
    }
  return kp;
}

// Frame t's keypoints reordered: slot k gets channel perm[k].
void permute_frame(Tensor<float>& kp, int t, const std::vector<int>& perm) {
  const int K = int(kp.dim(1));
  Tensor<float> f({K, 4});
  for (int k = 0; k < K; ++k)
    std::copy_n(kp.data() + (index_t(t) * K + perm[std::size_t(k)]) * 4, 4, f.data() + index_t(k) * 4);
  std::copy_n(f.data(), K * 4, kp.data() + index_t(t) * K * 4);
}

bool same(const Tensor<float>& a, const Tensor<float>& b) {
  return a.shape() == b.shape() && std::equal(a.data(), a.data() + a.numel(), b.data());
}

}  // namespace

TEST_CASE("min_cost_assignment: the least total cost over all permutations (brute force, n = 0..7)") {
  Rng rng(7);
  for (int n = 0; n <= 7; ++n)
    for (int rep = 0; rep < 20; ++rep) {
      std::vector<double> c(std::size_t(n) * n);
      // Small integers make ties common (several optimal permutations); negative costs are allowed.
      for (double& x : c) x = rep % 2 ? std::floor(rng.uniform(-3.0, 4.0)) : rng.uniform(-1.0, 2.0);
      const std::vector<int> col = min_cost_assignment(c, n);
      std::vector<int> sorted = col;
      std::sort(sorted.begin(), sorted.end());
      std::vector<int> iota(std::size_t(n), 0);
      std::iota(iota.begin(), iota.end(), 0);
      REQUIRE(sorted == iota);  // a permutation
      std::vector<int> p = iota;
      double best = n ? 1e300 : 0.0;
      do best = std::min(best, assignment_cost(c, n, p));
      while (std::next_permutation(p.begin(), p.end()));
      CHECK(assignment_cost(c, n, col) == doctest::Approx(best).epsilon(1e-12));
    }
}

TEST_CASE("min_cost_assignment: a diagonal that is cheapest stays, and bad input is named") {
  const std::vector<double> c = {0, 5, 5, 5, 0, 5, 5, 5, 0};
  CHECK(min_cost_assignment(c, 3) == std::vector<int>{0, 1, 2});
  CHECK(min_cost_assignment({1, 0, 0, 1}, 2) == std::vector<int>{1, 0});
  CHECK(error_message([] { min_cost_assignment({1, 2, 3}, 2); }).find("n * n = 4") != std::string::npos);
  CHECK(error_message([] { min_cost_assignment({1, NAN, 3, 4}, 2); }).find("not finite") != std::string::npos);
}

TEST_CASE("track_keypoints: a smooth sequence comes back bit for bit") {
  const Tensor<float> ref = circles(40, 6);
  Tensor<float> kp = ref.clone();  // Tensor copies share their buffer
  const auto r = pipeline::track_keypoints(kp, 2.5);
  CHECK(r.relabelled_frames == 0);
  CHECK(r.changed_frames == 0);
  CHECK(same(kp, ref));
}

TEST_CASE("track_keypoints: a swapped block and a 3-cycle are undone, intensities travel with positions") {
  const Tensor<float> ref = circles(40, 6);
  Tensor<float> kp = ref.clone();  // Tensor copies share their buffer
  for (int t = 10; t < 20; ++t) permute_frame(kp, t, {0, 3, 2, 1, 4, 5});  // channels 1 and 3 trade parts
  for (int t = 25; t < 29; ++t) permute_frame(kp, t, {4, 1, 2, 3, 5, 0});  // 0 -> 4 -> 5 -> 0
  for (int t = 35; t < 40; ++t) permute_frame(kp, t, {1, 0, 2, 3, 4, 5});  // to the end
  REQUIRE_FALSE(same(kp, ref));
  const Tensor<float> alias = kp;  // shares kp's buffer: relabelled too
  const auto r = pipeline::track_keypoints(kp, 2.5);
  CHECK(same(alias, ref));
  CHECK(r.relabelled_frames == 5);  // in at 10, out at 20, in at 25, out at 29, in at 35
  CHECK(r.changed_frames == 19);    // the frames above; the tracks keep the detector's majority numbering
  CHECK(same(kp, ref));
}

TEST_CASE("track_keypoints: when the switched labels come first, the tracks keep the majority's channels") {
  const Tensor<float> ref = circles(30, 4);
  Tensor<float> kp = ref.clone();  // Tensor copies share their buffer
  for (int t = 0; t < 8; ++t) permute_frame(kp, t, {2, 1, 0, 3});
  const auto r = pipeline::track_keypoints(kp, 2.5);
  CHECK(r.relabelled_frames == 1);
  CHECK(r.changed_frames == 8);  // frames 0-7 renumbered to the channels of frames 8-29
  CHECK(same(kp, ref));
}

TEST_CASE("track_keypoints: jitter between two neighbouring keypoints is left alone under the margin") {
  // Keypoints 0 and 1 sit 4 mm apart and take turns being first along x; every 3rd frame they trade places
  // exactly, which saves at most 8 mm of displacement (|d - e| + |d + e| - 2|d| <= 2|e|): under 0.05 x 2.5 m,
  // over a zero margin.
  Tensor<float> ref = circles(30, 4);
  for (int t = 0; t < 30; ++t) {
    float* a = ref.data() + index_t(t) * 4 * 4;
    float* b = a + 4;
    for (int d = 0; d < 3; ++d) b[d] = a[d];
    b[0] += 0.004f;
  }
  Tensor<float> kp = ref.clone();  // Tensor copies share their buffer
  for (int t = 0; t < 30; t += 3) permute_frame(kp, t, {1, 0, 2, 3});
  Tensor<float> untouched = kp.clone();
  auto r = pipeline::track_keypoints(untouched, 2.5);
  CHECK(r.relabelled_frames == 0);
  CHECK(same(untouched, kp));
  pipeline::TrackOptions zero;
  zero.margin = 0;
  Tensor<float> eager = kp.clone();
  r = pipeline::track_keypoints(eager, 2.5, zero);
  CHECK(r.relabelled_frames > 0);
  CHECK(same(eager, ref));  // position continuity restores the 4 mm order (majority: channels of frames 1, 2, 4, ...)
}

TEST_CASE("track_keypoints: one frame, one keypoint, and bad arguments") {
  Tensor<float> one = circles(1, 5), ref1 = one.clone();
  CHECK(pipeline::track_keypoints(one, 1.0).relabelled_frames == 0);
  CHECK(same(one, ref1));
  Tensor<float> k1 = circles(12, 1), refk = k1.clone();
  CHECK(pipeline::track_keypoints(k1, 1.0).relabelled_frames == 0);
  CHECK(same(k1, refk));
  Tensor<float> flat({10, 3});
  CHECK(error_message([&] { pipeline::track_keypoints(flat, 1.0); }).find("(L, K, >=3)") != std::string::npos);
  Tensor<float> kp = circles(5, 3);
  CHECK(error_message([&] { pipeline::track_keypoints(kp, NAN); }).find("extent") != std::string::npos);
  pipeline::TrackOptions bad;
  bad.margin = -1;
  CHECK(error_message([&] { pipeline::track_keypoints(kp, 1.0, bad); }).find("margin") != std::string::npos);
}
