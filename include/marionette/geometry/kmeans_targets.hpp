// marionette/geometry/kmeans_targets.hpp: the recipe of the tracked k-means centres that the fast
// configuration trains its keypoints towards (not the paper's; sessions 19-28), in one function, so that
// train_stage1 (pipeline/stage1.hpp), `marionette kmeans` and a library caller draw the same centres from the
// same settings (KmeansRecipe's defaults are the tool's; Stage1Options' own kmeans_* defaults stay sessions 19-22's,
// and Stage1Options::kmeans_recipe() converts them):
//
//   KmeansRecipe r;                                  // the `marionette` tool's defaults, below
//   std::vector<Tensor<float>> cs = draw_kmeans_centres(seqs, /*K=*/24, /*seed=*/0, r);  // (T, 24, 3) per clip
//   draw_kmeans_centres(seqs, 24, 0, r, "my-app");   // the same, saying on stderr what it did
//
// The recipe: each frame's points moved onto the body's medial axis first (medial_sequence,
// geometry/medial.hpp; session 28) unless `medial` is false, then `restarts` tracked k-means solutions and
// the least deforming kept (tracked_kmeans_best_of, geometry/kmeans.hpp; session 23), tracked as `tracking`
// says. Deterministic: the result depends on the points, K, the seed and the recipe only.
#pragma once

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <string>
#include <vector>

#include "../core/error.hpp"
#include "../core/progress.hpp"
#include "../core/tensor.hpp"
#include "../io/sequence.hpp"
#include "kmeans.hpp"
#include "medial.hpp"

namespace marionette {

struct KmeansRecipe {
  int restarts = 16;  // solutions drawn, the least deforming kept (session 23); 1: the single solution
  // The `marionette` tool's tracking: moved with the body's rigid motion (session 24), at most 8 Lloyd iterations
  // in each frame after the first (session 27), the kept centres averaged over the frames with sigma 1 frame
  // (session 26). (KmeansTracking's own defaults are sessions 19-24's, for the callers of before.)
  KmeansTracking tracking = [] {
    KmeansTracking t;
    t.frame_iters = 8;
    t.smooth = 1;
    return t;
  }();
  bool medial = true;  // of the points moved onto the medial axis (session 28); false: of the points themselves

  // From the names the tool's flags and Stage1Options's fields use: motion "rigid" or "none", points "medial" or
  // "surface"; any other name is refused, naming it.
  static KmeansRecipe from_names(int restarts, const std::string& motion, double smooth, int frame_iters,
                                 const std::string& points, double anchors = 0) {
    MARIONETTE_CHECK(points == "medial" || points == "surface", "k-means points '", points,
                     "': expected medial or surface");
    KmeansRecipe r;
    r.restarts = restarts;
    r.tracking = KmeansTracking{};
    r.tracking.motion = kmeans_motion_from_name(motion);
    r.tracking.smooth = smooth;
    r.tracking.frame_iters = frame_iters;
    r.tracking.anchors = anchors;
    r.medial = points == "medial";
    return r;
  }
};

// One line on which of the solutions was kept and, when anchored, from which frames; empty with one restart and no
// anchors (nothing was chosen).
inline std::string describe(const KmeansChoice& c) {
  std::string out;
  char buf[200];
  if (c.seeds.size() >= 2) {
    const auto [lo, hi] = std::minmax_element(c.deformation.begin(), c.deformation.end());
    std::snprintf(buf, sizeof buf, "kept solution %d of %zu (seed %llu), the least deforming: %.4f (the others up to %.4f)",
                  c.chosen, c.seeds.size(), (unsigned long long)c.seeds[std::size_t(c.chosen)], *lo, *hi);
    out = buf;
  }
  if (c.anchors.size() > 1 || (c.anchors.size() == 1 && c.anchors[0] != 0)) {
    std::snprintf(buf, sizeof buf, "%sstarted in frame %lld, the most spread out, and anchored to %zu other frame(s) of the same pose",
                  out.empty() ? "" : "; ", (long long)c.anchors[0], c.anchors.size() - 1);
    out += buf;
  }
  return out;
}

// K centres per frame of every clip (each (T_i, K, 3), in the clip's own coordinates; the clips numbered
// alike, as tracked_kmeans_best_of), seeded by `seed`. who: if given, lines on stderr, "who: k-means: ..."
// (the medial axis, 3 s of one core for 80 frames of 3000 points and 44 s for BCN's 100 of 20,000; the
// solution kept) and progress lines for the medial axis (a frame at a time) and the restarts. choice: if given,
// which solution was kept and why.
inline std::vector<Tensor<float>> draw_kmeans_centres(const std::vector<Sequence>& seqs, int K, std::uint64_t seed,
                                                      const KmeansRecipe& r, const char* who = nullptr,
                                                      KmeansChoice* choice = nullptr) {
  // Every argument checked before the medial axis (44 s on BCN) is computed: the medial points are one per point.
  MARIONETTE_CHECK(r.restarts >= 1, "draw_kmeans_centres: needs at least one restart (got ", r.restarts, ")");
  kmeans_detail::check(seqs.data(), seqs.data() + seqs.size(), K, r.tracking);
  const std::string label = who ? who : "";  // of the progress lines (quiet without `who`)
  std::vector<Sequence> medial;
  if (r.medial) {
    std::size_t frames = 0;
    for (const Sequence& s : seqs) frames += s.frames.size();
    if (who) std::fprintf(stderr, "%s: k-means: moving the points of %zu frame(s) onto the medial axis\n", who, frames);
    Progress p(label + ": k-means: medial axis, frame", 0, 0, who == nullptr);
    for (const Sequence& s : seqs) medial.push_back(medial_sequence(s, {}, &p));
  }
  KmeansChoice why;
  Progress p(label + ": k-means: tracked solution", 0, 0, who == nullptr);
  std::vector<Tensor<float>> cs =
      tracked_kmeans_best_of(r.medial ? medial : seqs, K, seed, r.restarts, r.tracking, &why, &p);
  const std::string kept = describe(why);
  if (who && !kept.empty()) std::fprintf(stderr, "%s: k-means: %s\n", who, kept.c_str());
  if (choice) *choice = std::move(why);
  return cs;
}

}  // namespace marionette
