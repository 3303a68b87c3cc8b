// marionette/pipeline/track.hpp: keep each keypoint on the same body part from frame to frame (not in the paper).
//
//   Tensor<float> kp = detect_keypoints(model, seq);             // (L, K, 4): x, y, z, intensity
//   TrackReport r = track_keypoints(kp, ClipNormalization::fit(seq).L);  // relabels kp in place
//
// Why: the detector numbers its keypoints by heat-map channel, and nothing in training (spec 3) ties a
// channel to one part across poses. On some robot runs at grid 64 (docs/QUALITY.md, "Identity switches")
// the channels trade parts for a block of frames at certain poses: keypoint 1 sits on link 3 and keypoint 4
// on the hand, then for 14 frames the other way round, while the body moves at most 10 cm per frame.
// Positions stay what the detector said; only which slot holds which keypoint changes, so a bone of the
// exported skeleton keeps joining the same two parts.
//
// How: frame by frame, match the keypoints of frame t to the (relabelled) keypoints of frame t - 1 by the
// least total displacement (min_cost_assignment, geometry/assignment.hpp). Keep the previous frame's labels
// unless the best matching moves the keypoints less in total by more than `margin` x `extent` (the
// sequence's longest side): small differences are jitter between neighbouring keypoints, not a switch,
// and relabelling them would trade one flicker for another. Finally each track takes the detector channel
// it followed in most frames (a second assignment, on those counts), so that a sequence without switches
// comes back unchanged and the skeleton's affinity (indexed by channel) still names the right keypoints.
#pragma once
#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

#include "../core/error.hpp"
#include "../core/tensor.hpp"
#include "../geometry/assignment.hpp"

namespace marionette::pipeline {

struct TrackOptions {
  // A frame is relabelled only when that lowers the total frame-to-frame displacement of its K keypoints
  // by more than margin x extent. 0.02: of 0, 0.02, 0.05 and 0.1, tried on eleven trained runs, the one that
  // lowered none of their SC-scores (docs/QUALITY.md, "Identity switches").
  double margin = 0.02;
};

struct TrackReport {
  int relabelled_frames = 0;  // frames whose labels differ from the frame before's
  int changed_frames = 0;     // frames whose output differs from the detector's numbering
};

// kp: (L, K, C >= 3), columns 0..2 positions (all C columns move together). Relabels kp's own buffer, so
// every Tensor sharing it sees the new order.
inline TrackReport track_keypoints(Tensor<float>& kp, double extent, const TrackOptions& opt = {}) {
  MARIONETTE_CHECK(kp.defined() && kp.rank() == 3 && kp.dim(2) >= 3, "track_keypoints: expected keypoints (L, K, >=3), got ",
                   kp.defined() ? kp.shape().to_string() : std::string("an undefined tensor"));
  MARIONETTE_CHECK(std::isfinite(extent) && extent >= 0, "track_keypoints: extent ", extent, " must be finite and >= 0");
  MARIONETTE_CHECK(std::isfinite(opt.margin) && opt.margin >= 0, "track_keypoints: margin ", opt.margin,
                   " must be finite and >= 0");
  const int L = int(kp.dim(0)), K = int(kp.dim(1)), C = int(kp.dim(2));
  TrackReport rep;
  if (L < 2 || K < 2) return rep;
  auto at = [&](int t, int k) { return kp.data() + (index_t(t) * K + k) * C; };
  auto dist = [&](int t0, int k0, int t1, int k1) {
    const float *a = at(t0, k0), *b = at(t1, k1);
    double s = 0;
    for (int d = 0; d < 3; ++d) s += (double(a[d]) - b[d]) * (double(a[d]) - b[d]);
    return std::sqrt(s);
  };
  // chan[t][s]: the detector channel that track s follows in frame t.
  std::vector<std::vector<int>> chan(std::size_t(L), std::vector<int>(std::size_t(K), 0));
  for (int s = 0; s < K; ++s) chan[0][std::size_t(s)] = s;
  std::vector<double> cost(std::size_t(K) * std::size_t(K));
  for (int t = 1; t < L; ++t) {
    const std::vector<int>& prev = chan[std::size_t(t - 1)];
    for (int s = 0; s < K; ++s)
      for (int c = 0; c < K; ++c) cost[std::size_t(s) * K + c] = dist(t - 1, prev[std::size_t(s)], t, c);
    const std::vector<int> best = min_cost_assignment(cost, K);
    double keep = 0, moved = 0;
    for (int s = 0; s < K; ++s) {
      keep += cost[std::size_t(s) * K + prev[std::size_t(s)]];
      moved += cost[std::size_t(s) * K + best[std::size_t(s)]];
    }
    const bool relabel = keep - moved > opt.margin * extent && best != prev;
    chan[std::size_t(t)] = relabel ? best : prev;
    rep.relabelled_frames += relabel;
  }
  // Name each track after the channel it followed most: maximize the frames that keep their channel.
  std::vector<double> neg_count(std::size_t(K) * std::size_t(K), 0.0);
  for (int t = 0; t < L; ++t)
    for (int s = 0; s < K; ++s) neg_count[std::size_t(s) * K + chan[std::size_t(t)][std::size_t(s)]] -= 1;
  const std::vector<int> label = min_cost_assignment(neg_count, K);
  Tensor<float> out(kp.shape());
  for (int t = 0; t < L; ++t) {
    bool changed = false;
    for (int s = 0; s < K; ++s) {
      const int c = chan[std::size_t(t)][std::size_t(s)], l = label[std::size_t(s)];
      std::copy(at(t, c), at(t, c) + C, out.data() + (index_t(t) * K + l) * C);
      changed |= c != l;
    }
    rep.changed_frames += changed;
  }
  std::copy(out.data(), out.data() + out.numel(), kp.data());
  return rep;
}

}  // namespace marionette::pipeline
