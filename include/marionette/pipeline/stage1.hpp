// marionette/pipeline/stage1.hpp: training the skeleton module (stage 1, spec 6) and running it.
//
//   pipeline::Stage1Options opt;                         // CPU-fast detector, "panda" preset, T = 10
//   pipeline::train_stage1({seq}, opt, "runs/arm");      // checkpoints runs/arm/checkpoint.ckpt
//   auto m = pipeline::load_skeleton_model("runs/arm");
//   Tensor<float> kp = pipeline::detect_keypoints(*m, seq);   // (L, K, 4) in the input's coordinates
//   Skeleton s = pipeline::skeleton_of(*m);              // the run's tree (runs/arm/tree.json), else spec 4's
//
// What the loop does per step (B clips of T frames): draw each clip as a random temporal crop
// (spec 1.3, padding fixed), normalize it per clip (spec 1.4), voxelize (spec 1.5), run the detector
// and decoder, add every stage-1 loss with the preset's weights (spec 6.1), backward, Adam.
// Departures from the authors' code (spec 9.14), all switchable:
//   * Adam is kept across epochs (reset_optimizer_each_epoch = true restores the code's behaviour);
//   * gradient clipping, when asked for, really clips (the code's call had no effect);
//   * the LR steps at fractions of the run (first_decay, second_decay) instead of epoch numbers.
// Determinism and resume: the clips of sample i (= step * B + b) come from an Rng seeded by (seed, i),
// and sequence order per epoch from (seed, epoch), so a run resumed from a checkpoint draws exactly the
// clips the uninterrupted run would have drawn; the checkpoint holds the weights, Adam's moments and
// the step. A NaN or Inf loss stops the run with a message; the last good checkpoint is left as it was.
#pragma once
#include <sys/stat.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <functional>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

#include "../core/progress.hpp"
#include "../data/normalize.hpp"
#include "../data/voxelize.hpp"
#include "../geometry/kmeans_targets.hpp"
#include "../io/atomic_file.hpp"
#include "../io/checkpoint.hpp"
#include "../io/npy.hpp"
#include "../io/sequence.hpp"
#include "../model/affinity.hpp"
#include "../model/keypoint_detector.hpp"
#include "../model/losses.hpp"
#include "../model/skeleton.hpp"
#include "../model/sparse_encoder.hpp"
#include "../optim/adam.hpp"
#include "../optim/schedule.hpp"

namespace marionette::pipeline {

using json = nlohmann::json;

// The trained state of stage 1: the detector and the global affinity parameter.
template <class T>
class SkeletonModel : public nn::Module<T> {
 public:
  model::DetectorConfig cfg;
  // The encoder is picked by cfg.encoder at run time ("dense": spec 2.2; "sparse": docs/SPARSE.md), with the
  // same parameter names either way.
  model::KeypointDetector<T, model::ConfiguredEncoder<T>> detector;
  model::Affinity<T> affinity;
  // The clip length T it was trained with (not a parameter; load_skeleton_model reads it from the run):
  // detect_keypoints' default window, since the context branch was trained on the mean of T frames.
  int clip_len = 10;
  // The run's tree (not a parameter; RUN/tree.json, which train_stage1 writes when a run completes and
  // load_skeleton_model reads): the motion tree of the keypoints it detects on its training data
  // (model/skeleton.hpp, motion_tree; not the paper's). Empty: skeleton_of extracts spec 4's from the affinity.
  std::optional<Skeleton> tree;
  SkeletonModel(Rng& rng, const model::DetectorConfig& c)
      : nn::Module<T>("SkeletonModel"), cfg(c), detector(rng, c), affinity(c.keypoints) {
    this->register_module("detector", detector);
    this->register_module("affinity", affinity);
  }
};

inline json detector_to_json(const model::DetectorConfig& c) {
  return {{"name", c.name},
          {"grid", c.grid},
          {"keypoints", c.keypoints},
          {"width", c.width},
          {"context_width", c.context_width},
          {"hg_widths", {c.hg_widths[0], c.hg_widths[1], c.hg_widths[2]}},
          {"dec_adjust", c.dec_adjust},
          {"dec_mid", c.dec_mid},
          {"dec_out", c.dec_out},
          {"sigma_g", c.sigma_g},
          {"encoder", c.encoder},
          {"fusion_init", c.fusion_init},
          {"fusion_bias", c.fusion_bias},
          {"heat_init_std", c.heat_init_std},
          {"block_init", c.block_init}};
}
inline model::DetectorConfig detector_from_json(const json& j, const std::string& who) {
  try {
    model::DetectorConfig c;
    c.name = j.at("name");
    c.grid = j.at("grid");
    c.keypoints = j.at("keypoints");
    c.width = j.at("width");
    c.context_width = j.at("context_width");
    for (int i = 0; i < 3; ++i) c.hg_widths[i] = j.at("hg_widths").at(i);
    c.dec_adjust = j.at("dec_adjust");
    c.dec_mid = j.at("dec_mid");
    c.dec_out = j.at("dec_out");
    c.sigma_g = j.at("sigma_g");
    c.encoder = j.at("encoder");
    c.fusion_init = j.at("fusion_init");
    c.fusion_bias = j.value("fusion_bias", 0.0);  // absent in runs written before it existed
    c.heat_init_std = j.at("heat_init_std");
    c.block_init = j.value("block_init", std::string("paper"));  // absent in runs written before it existed
    c.validate();
    return c;
  } catch (const json::exception& e) {
    fail(who, ": bad detector config: ", e.what());
  }
}

struct Stage1Options {
  model::DetectorConfig detector = model::DetectorConfig::fast();
  std::string preset = "panda";   // K, sigma_g and loss weights of spec 6.1 (applied by resolve())
  model::LossWeights weights;     // filled from the preset by resolve()
  int clip_len = 10;              // T of stage 1
  int sample_rate = 1;
  int batch = 1;                  // clips per step
  long long steps = 1500;
  double lr = 4e-4;
  // LR/4 and LR/10 from these fractions of the run; < 0: the configuration's, set by resolve(). The paper's 200
  // epochs step at 0.3 / 0.7 (spec 6.2: the paper configuration's); a run of a few thousand CPU steps is still
  // far from converged at 30%, and stepping there stalls it (docs/QUALITY.md), so the fast one steps at 0.9 / 0.97.
  double first_decay = -1, second_decay = -1;
  bool reset_optimizer_each_epoch = false;
  double clip_grad_norm = 0;      // 0 = off
  long long checkpoint_every = 250;
  long long stop_after = 0;       // > 0: stop (with a checkpoint) at this step, as if the run were killed
  std::uint64_t seed = 0;
  bool quiet = false;
  // Write the run's tree (RUN/tree.json, motion_tree of the trained detector's keypoints on the training data)
  // when the run completes: one detection pass over the data, seconds at the fast configuration's size (session
  // 36). false: none, and skeleton_of gives spec 4's tree from the affinity. Not in the identity.
  bool write_tree = true;
  int keypoints_override = 0;     // > 0: use this K instead of the preset's
  double sigma_override = 0;      // != 0: use this sigma_g (heat-map cells, spec 2.4) instead of the preset's
  double vol_reverse = -1;        // >= 0 overrides the default (0 for paper, 1 for fast; docs/DESIGN.md)
  // Loss weights set after the preset ("recon", "sparse", "sep", "vol", "local", "time", "complex", "traj",
  // "vol_reverse"), for ablations: {{"recon", 0}} trains the keypoints on the volume and graph losses alone.
  std::vector<std::pair<std::string, double>> weight_overrides;
  // The GT-supervised variant of the paper's Table 2 ("supervised" row): L_vol is replaced by the MSE of
  // keypoint k to ground-truth joint k (model::joint_supervision_loss) with L_vol's weight w_vol, and L_vol
  // itself is off; so is vol_reverse (this project's reverse direction of L_vol) unless vol_reverse is set
  // explicitly. weight_overrides apply afterwards ("joint" names the MSE's weight). Needs ground_truth: one
  // GroundTruth per training sequence (same frames, (L, J, 3) in the sequence's coordinates; each clip's crop
  // and ClipNormalization are applied to it exactly as to the points), and K >= J (only the first J keypoints
  // are supervised when K > J).
  bool supervise_gt = false;
  std::vector<GroundTruth> ground_truth;  // data, not an option: not in to_json
  // Not the paper's: the ground_truth above holds tracked k-means centres (train-skeleton --kmeans-targets,
  // geometry/kmeans.hpp), not joints, and supervise_gt is set with it. The MSE to them gets w_vol as above
  // with --config paper and kFastKmeansWeight (40) in the fast configuration (session 25; w_vol = 10 before),
  // but L_vol and its reverse keep their weights too (session 20: higher SC than the MSE alone in 6 of 8
  // paired runs, the joint distance lower in all 8; docs/QUALITY.md); weight_overrides vol=0 and
  // vol_reverse=0 give session 19's MSE alone. The `marionette` tool turns it on for the fast configuration
  // by default since session 22 (train-skeleton --no-kmeans-targets: the paper's losses); this struct's
  // default stays the paper's losses. With ground_truth left empty (since session 29), train_stage1 draws the
  // centres itself, as the six fields below say (draw_kmeans_centres(data, K, seed, kmeans_recipe()),
  // geometry/kmeans_targets.hpp), sets supervise_gt, and saves them in the run folder (kmeans_targets_<i>.npy,
  // one per training sequence, in its coordinates); a resumed run reads them back there, after its identity
  // has been checked, so that it trains on what it started on. A caller may still fill ground_truth with
  // centres of its own (and set supervise_gt), as before session 29; those are neither saved nor read back.
  bool kmeans_targets = false;
  // The six fields below say how those targets are drawn (by train_stage1 when ground_truth is empty, or by
  // the caller), and each is recorded in the identity when it is not sessions 19-22's, so that a run is not
  // resumed on other targets.
  // How many tracked k-means solutions are drawn, keeping the least deforming one (tracked_kmeans_best_of;
  // train-skeleton --kmeans-restarts, 16 since session 23); in the identity when > 1.
  int kmeans_restarts = 1;
  // How those solutions were tracked from frame to frame: "none" (sessions 19-23) or "rigid" (KmeansMotion in
  // geometry/kmeans.hpp: each frame's centres first moved with the body's rigid motion; train-skeleton's default
  // since session 24, for every preset but panda since session 27); in the identity when "rigid". Its default
  // stays "none" so that a library caller's run of before keeps its identity; geometry/kmeans.hpp's own default
  // is rigid, so a caller who draws the centres with it sets "rigid" here.
  std::string kmeans_motion = "none";
  // Whether the kept solution's centres were then averaged over the frames (smooth_centres in
  // geometry/kmeans.hpp, this sigma in frames; 0: not, sessions 19-25; train-skeleton's default 1 since session
  // 26); in the identity when > 0.
  double kmeans_smooth = 0;
  // At most how many Lloyd iterations each frame after the first ran (KmeansTracking::frame_iters; 0: until no
  // point changed centre, sessions 19-26; train-skeleton's default 8 since session 27); in the
  // identity when > 0.
  int kmeans_frame_iters = 0;
  // Which points were clustered: "surface", the data's own (sessions 19-27), or "medial", each frame's points
  // moved onto the body's medial axis first (geometry/medial.hpp; train-skeleton's default since session 28).
  // In the identity when "medial".
  std::string kmeans_points = "surface";
  // Whether the first clip was tracked from anchors, the frames of its most spread-out pose (KmeansTracking::
  // anchors, this factor; 0: from frame 0, sessions 19-29, still train-skeleton's default); in the identity when > 0.
  double kmeans_anchors = 0;
  // The recipe the six fields above describe (geometry/kmeans_targets.hpp; max_iters its default).
  KmeansRecipe kmeans_recipe() const {
    return KmeansRecipe::from_names(kmeans_restarts, kmeans_motion, kmeans_smooth, kmeans_frame_iters, kmeans_points,
                                    kmeans_anchors);
  }
  // Not in the paper: > 0 adds model::window_consistency_loss with this weight. Each of the `batch` clips
  // then comes with a partner: the same sequence's window shifted by 1 to T-1 frames (either way, drawn
  // with the clip), normalized on its own, so a step runs 2 * batch clips; every other loss sees all of them.
  double consistency = 0;
  // Whether training computes the 3^3 stride-1 convs by Winograd (cpu::winograd_enabled()) or by the direct
  // kernels, and on which grids. On, on grids of 32^3 and up, since session 16: the paper step is then 1.93x
  // PyTorch's instead of 1.37x (docs/BENCH.md). Sessions 11-15 kept it off because robot runs trained with it
  // came out worse than one-thread direct runs of the same seeds; sessions 15-16 ran the direct kernels on two
  // threads (another summation order, what a user with two cores gets) on the same four seeds, and they land
  // where Winograd does (SC 0.902 / 0.922 / 0.823 / 0.722 against Winograd-on-32^3's 0.864 / 0.916 / 0.820 / 0.748):
  // any perturbation gives another draw of a chaotic run (docs/QUALITY.md, "Which convolution kernels").
  // false (`train-skeleton --no-winograd`) is the direct kernels, and the identity of runs from before.
  bool winograd = true;
  // With winograd: only on convs whose grid is at least this (cpu::winograd_min_extent(); 0 = all grids).
  // 32 keeps the 16^3-and-coarser layers on the direct kernels at 97% of full Winograd's speed.
  int winograd_min_extent = 32;
  // The caller's history of its own defaults, for the message that refuses to resume a run trained with other
  // options: given an identity key ("kmeans_motion", "kmeans_anchors", "joint_weight" or "floor_weight") and the
  // value the run trained with, the words that say which earlier default of the caller's that value was (the
  // `marionette` tool's presets: "the hanco preset's before session 32"), or "". The library words the history of
  // its own defaults itself. Not in the identity.
  std::function<std::string(const std::string& key, const json& value)> resume_history;

  static constexpr double kFastVolWeight = 10;  // L_vol's weight in the fast configuration, every preset
  // The MSE to the k-means targets in the fast configuration (session 25; w_vol = 10 before). At 10 the
  // reconstruction outweighs it (BCE 0.024 x 100 against MSE 0.01-0.04 x 10 at the end of a humanoid run) and
  // the detector misses its own targets where the parts look alike: on the humanoid's walk a foot keypoint
  // sat on the other foot for half of every stride, 0.24 from its target in the mean, and SC fell 0.08-0.09
  // under the targets' on two seeds of three. At 40 it keeps to them (0.04), SC rose in 9 of 10 paired runs,
  // and the last steps' BCE stayed within its clip-to-clip spread (docs/QUALITY.md, session 25). The paper's
  // configuration keeps w_vol.
  static constexpr double kFastKmeansWeight = 40;

  // Applies the preset's K, sigma_g and weights to the detector config and the weights, and the configuration's
  // defaults to the LR steps and vol_reverse.
  void resolve() {
    model::Preset p = model::preset(preset);
    detector.keypoints = keypoints_override > 0 ? keypoints_override : p.keypoints;
    detector.sigma_g = sigma_override != 0 ? sigma_override : p.sigma_g;  // a bad one: DetectorConfig::validate
    weights = p.w;
    // The fast configuration weighs L_vol by 10 on every preset, as spec 6.1 does on all but HanCo (0.1). With
    // 0.1 a short CPU run never spreads the hand's keypoints over its fingers nor reconstructs its volume
    // (hand, 2000 steps: SC 0.337, joint distance 24.8%, Chamfer 99.4; with 10: 0.435, 16.6%, 56.0;
    // docs/QUALITY.md). --config paper keeps the spec's weights; --weight vol=... still applies after this.
    const bool paper = detector.is_paper();
    if (!paper) weights.vol = kFastVolWeight;
    weights.vol_reverse = vol_reverse >= 0 ? vol_reverse : (paper ? 0.0 : 1.0);
    if (first_decay < 0) first_decay = paper ? 0.3 : 0.9;
    if (second_decay < 0) second_decay = paper ? 0.7 : 0.97;
    if (supervise_gt) {  // paper Table 2, "supervised": w_vol moves from L_vol to the MSE to the GT joints
      weights.joint = kmeans_targets && !paper ? kFastKmeansWeight : weights.vol;
      if (!kmeans_targets) {  // the k-means targets keep L_vol beside the MSE (kmeans_targets above)
        weights.vol = 0;
        if (vol_reverse < 0) weights.vol_reverse = 0;
      }
    }
    for (const auto& [name, value] : weight_overrides) {
      double* w = name == "recon"     ? &weights.recon
                : name == "sparse"    ? &weights.sparse
                : name == "sep"       ? &weights.sep
                : name == "vol"       ? &weights.vol
                : name == "local"     ? &weights.local
                : name == "time"      ? &weights.time
                : name == "complex"   ? &weights.complex
                : name == "traj"      ? &weights.traj
                : name == "vol_reverse" ? &weights.vol_reverse
                : name == "joint"     ? &weights.joint
                : name == "floor"     ? &weights.floor
                                      : nullptr;
      MARIONETTE_CHECK(w != nullptr, "Stage1Options: unknown loss weight '", name,
                       "' (recon, sparse, sep, vol, local, time, complex, traj, vol_reverse, joint, floor)");
      MARIONETTE_CHECK(std::isfinite(value) && value >= 0, "Stage1Options: loss weight '", name, "' must be finite and >= 0, got ", value);
      *w = value;
    }
  }
  // resolve(), then every check that needs the options alone (no data, no files). train_stage1 starts with it;
  // a caller can run it on a copy to fail before doing anything else (train-skeleton does, before its banner).
  // Running it twice gives the same options.
  void resolve_and_check() {
    resolve();
    detector.validate();
    MARIONETTE_CHECK(clip_len >= 3, "Stage1Options: clip_len ", clip_len, " must be >= 3 (the trajectory loss)");
    MARIONETTE_CHECK(batch >= 1 && steps >= 1, "Stage1Options: batch ", batch, " and steps ", steps, " must be >= 1");
    MARIONETTE_CHECK(sample_rate >= 1, "Stage1Options: sample_rate ", sample_rate, " must be >= 1");
    MARIONETTE_CHECK(std::isfinite(lr) && lr > 0, "Stage1Options: learning rate ", lr, " must be finite and > 0");
    MARIONETTE_CHECK(first_decay >= 0 && first_decay <= 1 && second_decay >= 0 && second_decay <= 1,
                     "Stage1Options: first_decay ", first_decay, " and second_decay ", second_decay,
                     " are fractions of the run and must be in [0, 1]");
    MARIONETTE_CHECK(std::isfinite(consistency) && consistency >= 0, "Stage1Options: the consistency weight ",
                     consistency, " must be finite and >= 0");
    MARIONETTE_CHECK(winograd_min_extent >= 0, "Stage1Options: winograd_min_extent ", winograd_min_extent,
                     " must be >= 0");
    MARIONETTE_CHECK(kmeans_restarts >= 1, "Stage1Options: kmeans_restarts ", kmeans_restarts, " must be >= 1");
    MARIONETTE_CHECK(kmeans_motion == "none" || kmeans_motion == "rigid", "Stage1Options: kmeans_motion '", kmeans_motion,
                     "' must be none or rigid");
    MARIONETTE_CHECK(kmeans_points == "surface" || kmeans_points == "medial", "Stage1Options: kmeans_points '",
                     kmeans_points, "' must be surface or medial");
    MARIONETTE_CHECK(kmeans_frame_iters >= 0, "Stage1Options: kmeans_frame_iters ", kmeans_frame_iters,
                     " must be >= 0 (0: until the centres settle)");
    MARIONETTE_CHECK(std::isfinite(kmeans_smooth) && kmeans_smooth >= 0, "Stage1Options: kmeans_smooth ", kmeans_smooth,
                     " must be finite and >= 0");
    MARIONETTE_CHECK(std::isfinite(kmeans_anchors) && (kmeans_anchors == 0 || kmeans_anchors >= 1),
                     "Stage1Options: kmeans_anchors ", kmeans_anchors, " must be 0 (none) or a factor >= 1");
  }
  json to_json() const {
    json j = {{"stage", 1},
            {"detector", detector_to_json(detector)},
            {"preset", preset},
            {"weights",
             {weights.recon, weights.sparse, weights.sep, weights.vol, weights.local, weights.time, weights.complex,
              weights.traj, weights.vol_reverse, weights.joint}},
            {"supervise_gt", supervise_gt},
            {"clip_len", clip_len},
            {"sample_rate", sample_rate},
            {"batch", batch},
            {"steps", steps},
            {"lr", lr},
            {"first_decay", first_decay},
            {"second_decay", second_decay},
            {"reset_optimizer_each_epoch", reset_optimizer_each_epoch},
            {"clip_grad_norm", clip_grad_norm},
            {"seed", seed}};
    if (consistency > 0) j["consistency"] = consistency;  // absent when off, so older runs keep their identity
    if (weights.floor > 0) j["floor_weight"] = weights.floor;  // likewise (not in the positional "weights")
    if (kmeans_targets) j["targets"] = "kmeans";          // likewise
    if (kmeans_targets && kmeans_restarts > 1) j["kmeans_restarts"] = kmeans_restarts;  // likewise
    if (kmeans_targets && kmeans_motion != "none") j["kmeans_motion"] = kmeans_motion;  // likewise
    if (kmeans_targets && kmeans_smooth > 0) j["kmeans_smooth"] = kmeans_smooth;          // likewise
    if (kmeans_targets && kmeans_frame_iters > 0) j["kmeans_frame_iters"] = kmeans_frame_iters;  // likewise
    if (kmeans_targets && kmeans_points != "surface") j["kmeans_points"] = kmeans_points;          // likewise
    if (kmeans_targets && kmeans_anchors > 0) j["kmeans_anchors"] = kmeans_anchors;                // likewise
    if (winograd) j["winograd"] = true;                   // likewise
    if (winograd && winograd_min_extent > 0) j["winograd_min_extent"] = winograd_min_extent;
    return j;
  }
};

// One prepared clip: voxels (T, 1, G, G, G), the occupied voxel centres per frame in the linspace
// frame (for L_vol), and the normalization that maps network coordinates back to the input's.
struct PreparedClip {
  Tensor<float> vox;
  std::vector<Tensor<float>> points;
  ClipNormalization norm;
  std::vector<int> frames;
  Tensor<float> joints;  // (T, J, 3) ground-truth joints in the linspace frame; only from the GT overload
};

inline PreparedClip prepare_clip(const Sequence& seq, const std::vector<int>& frames, int G) {
  PreparedClip c;
  c.frames = frames;
  Sequence clip = select_frames(seq, frames);
  c.norm = ClipNormalization::fit(clip);
  Sequence x = c.norm.to_normalized(clip);
  c.vox = voxelize(x, G);
  for (const VoxelCoords& occ : occupied_voxels(x, G)) {
    c.points.push_back(points_tensor(voxel_centers(occ, G)));
  }
  return c;
}

// Network coordinates (the linspace frame of the G-grid, spec 1.5) -> the clip's normalized frame:
// linspace value c is voxel index i = (c + 1)(G - 1)/2, whose bin centre is -1 + (i + 1/2)(2/G + 1e-5).
inline double linspace_to_normalized(double c, int G) {
  const double i = (c + 1.0) * (G - 1) / 2.0;
  return -1.0 + (i + 0.5) * (2.0 / G + kVoxelBinEps);
}
inline double normalized_to_linspace(double p, int G) {
  const double i = (p + 1.0) / (2.0 / G + kVoxelBinEps) - 0.5;
  return -1.0 + 2.0 * i / (G - 1);
}

// One point of a clip's linspace frame in the input's coordinates (the way keypoints go back), and back.
inline Eigen::Vector3d from_linspace(const ClipNormalization& norm, const Eigen::Vector3d& c, int G) {
  return norm.from_normalized(Eigen::Vector3d(linspace_to_normalized(c[0], G), linspace_to_normalized(c[1], G),
                                              linspace_to_normalized(c[2], G)));
}
inline Eigen::Vector3d to_linspace(const ClipNormalization& norm, const Eigen::Vector3d& p, int G) {
  const Eigen::Vector3d q = norm.to_normalized(p);
  return Eigen::Vector3d(normalized_to_linspace(q[0], G), normalized_to_linspace(q[1], G), normalized_to_linspace(q[2], G));
}

// Points (..., 3) in the input's coordinates -> the network's linspace frame of one clip: the clip's
// ClipNormalization (spec 1.4), then normalized_to_linspace per coordinate (the inverse of the path
// detect_keypoints takes keypoints back by).
inline Tensor<float> to_linspace(const ClipNormalization& norm, const Tensor<float>& x, int G) {
  Tensor<float> out = norm.to_normalized(x);
  for (float& v : out) v = float(normalized_to_linspace(v, G));
  return out;
}

// prepare_clip plus the ground-truth joints of the same frames, (T, J, 3) in the linspace frame through the
// clip's own ClipNormalization (fitted on the points only, as the spec's loader: GT joints get the same
// transform), in PreparedClip::joints. For the GT-supervised variant (Stage1Options::supervise_gt).
// Throws unless gt holds (T, J, 3) joints, one frame per frame of seq; `who` and `src` start the message.
inline void check_ground_truth_shape(const Sequence& seq, const GroundTruth& gt, const char* who, const std::string& src) {
  const Tensor<float>& g = gt.joints;
  MARIONETTE_CHECK(g.defined() && g.rank() == 3 && g.dim(2) == 3 && g.dim(0) == index_t(seq.frames.size()), who, ": ",
                   src, ": ground-truth joints ", g.defined() ? g.shape().to_string() : std::string("(none)"),
                   " must be (", seq.frames.size(), ", J, 3), one frame per sequence frame");
}

inline PreparedClip prepare_clip(const Sequence& seq, const GroundTruth& gt, const std::vector<int>& frames, int G) {
  check_ground_truth_shape(seq, gt, "prepare_clip", seq.source);
  PreparedClip c = prepare_clip(seq, frames, G);
  c.joints = to_linspace(c.norm, select_frames(gt, frames).joints, G);
  return c;
}

namespace detail {
inline std::uint64_t mix(std::uint64_t a, std::uint64_t b) {
  std::uint64_t z = a * 0x9e3779b97f4a7c15ull + b + 0x632be59bd9b4e019ull;
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
  return z ^ (z >> 31);
}
// Sequence index of global sample i: epochs are permutations of the sequences, seeded by (seed, epoch).
inline int sequence_of_sample(long long i, int nseq, std::uint64_t seed) {
  const long long epoch = i / nseq;
  std::vector<int> perm(static_cast<std::size_t>(nseq));
  for (int k = 0; k < nseq; ++k) perm[std::size_t(k)] = k;
  Rng r(mix(seed, std::uint64_t(epoch) * 2 + 1));
  for (int k = nseq - 1; k > 0; --k) std::swap(perm[std::size_t(k)], perm[std::size_t(r.below(std::uint64_t(k) + 1))]);
  return perm[std::size_t(i % nseq)];
}
inline std::string checkpoint_path(const std::string& run_dir) { return run_dir + "/checkpoint.ckpt"; }
// A fingerprint of a sequence's points (FNV-1a over the frame count, each frame's point count and the bits of
// every coordinate, as 16 hex digits): the same for the same points however they were read (a folder of PLY or an
// .npy of the same float32 values), different for other points. Stored in a stage-1 checkpoint (since session 29)
// so that a resume on other data is refused.
inline std::string points_fingerprint(const Sequence& s) {
  std::uint64_t h = 0xcbf29ce484222325ull;
  auto eat = [&](std::uint64_t v, int bytes) {
    for (int b = 0; b < bytes; ++b) h = (h ^ ((v >> (8 * b)) & 0xff)) * 0x100000001b3ull;
  };
  eat(s.frames.size(), 8);
  for (const Points& P : s.frames) {
    eat(std::uint64_t(P.rows()), 8);
    for (Eigen::Index i = 0; i < P.size(); ++i) {
      std::uint32_t u;
      const float x = P.data()[i];
      std::memcpy(&u, &x, 4);
      eat(u, 4);
    }
  }
  char buf[17];
  std::snprintf(buf, sizeof buf, "%016llx", (unsigned long long)h);
  return buf;
}
// The k-means targets train_stage1 drew for training sequence i (Stage1Options::kmeans_targets).
inline std::string kmeans_targets_path(const std::string& run_dir, std::size_t i) {
  return run_dir + "/kmeans_targets_" + std::to_string(i) + ".npy";
}

// The consistency term's partner of a clip (frames of a sequence of L frames, every `rate`-th): the same
// window shifted by d frames of the clip, d drawn uniformly from the shifts 1 <= |d| <= T-1 that stay inside
// the sequence; the clip itself when none does (a sequence of T frames or fewer).
inline std::vector<int> shifted_window(const std::vector<int>& frames, int L, int rate, Rng& rng) {
  const int T = int(frames.size());
  std::vector<int> shifts;
  for (int d = -(T - 1); d <= T - 1; ++d)
    if (d != 0 && frames.front() + d * rate >= 0 && frames.back() + d * rate <= L - 1) shifts.push_back(d);
  std::vector<int> out = frames;
  if (shifts.empty()) return out;
  const int d = shifts[std::size_t(rng.below(std::uint64_t(shifts.size())))];
  for (int& f : out) f += d * rate;
  return out;
}

// A point of clip b's linspace frame (grid G) in clip a's linspace frame, through the input's coordinates.
inline Eigen::Vector3d linspace_between(const ClipNormalization& from, const ClipNormalization& to,
                                        const Eigen::Vector3d& c, int G) {
  return to_linspace(to, from_linspace(from, c, G), G);
}
}  // namespace detail

struct Stage1Result {
  long long steps_done = 0;
  long long resumed_from = 0;   // 0 = fresh run
  double last_loss = 0;
  json last_terms;
  double seconds = 0;
  std::string checkpoint;
};

// The config text stored in a run's checkpoint and compared on resume: only what fixes the model's
// shapes and the data stream (changing `steps` to extend a run is allowed).
inline std::string stage1_identity(const Stage1Options& o) {
  json j = o.to_json();
  j.erase("steps");
  return j.dump();
}

inline std::string tree_path(const std::string& run_dir) { return run_dir + "/tree.json"; }

// Detects the keypoints of every training sequence with the trained model, takes their motion tree
// (motion_tree) and writes it to RUN/tree.json atomically, with the checkpoint step it belongs to; sets m.tree.
// train_stage1 calls it when a run completes. The keypoints come from disjoint windows (DetectOptions::stride =
// the window), a tenth of `skeleton`'s passes: on 29 runs of sessions 30-36 (robot, humanoid, quadruped, hand,
// BCN_Epileptic, the Wuson) the trees agree with the ground truth's as often as from stride 1 (the same count
// on 21 of them, 495 against 497 of 651 bones in all; docs/QUALITY.md), and a 1128-frame clip takes 5 s, not 48.
// progress: as DetectOptions::progress, over every sequence's windows. Defined below detect_keypoints.
inline Skeleton write_run_tree(const std::string& run_dir, SkeletonModel<float>& m, const std::vector<Sequence>& data,
                               long long step, Progress* progress = nullptr);

inline Stage1Result train_stage1(const std::vector<Sequence>& data, Stage1Options opt, const std::string& run_dir) {
  MARIONETTE_CHECK(!data.empty(), "train_stage1: no training sequences");
  // k-means targets the caller did not draw are drawn here (Stage1Options::kmeans_targets): a fresh run's before
  // its folder exists, a resumed run's read back from it once its identity has been checked.
  const bool own_targets = opt.kmeans_targets && opt.ground_truth.empty();
  if (own_targets) opt.supervise_gt = true;
  MARIONETTE_CHECK(!opt.kmeans_targets || opt.supervise_gt, "train_stage1: kmeans_targets with the caller's ground_truth "
                   "needs supervise_gt (the MSE to them); or leave ground_truth empty and train_stage1 draws them");
  opt.resolve_and_check();  // before the run folder exists, as every check here
  for (const Sequence& s : data) validate_sequence(s, 2);
  // The conv kernels of this run (Stage1Options::winograd, winograd_min_extent), restored on the way out,
  // exceptions included.
  cpu::WinogradScope kernels(opt.winograd, opt.winograd_min_extent);
  const std::string ckpt = detail::checkpoint_path(run_dir);
  const bool resuming = std::filesystem::exists(ckpt);
  const char* who = opt.quiet ? nullptr : "train-skeleton";
  auto draw_targets = [&] {
    opt.ground_truth.clear();
    for (Tensor<float>& c : draw_kmeans_centres(data, opt.detector.keypoints, opt.seed, opt.kmeans_recipe(), who))
      opt.ground_truth.push_back(GroundTruth{std::move(c), {}, {}});
  };
  if (own_targets && !resuming) draw_targets();
  index_t gt_J = 0;
  auto check_ground_truth = [&] {
    MARIONETTE_CHECK(opt.ground_truth.size() == data.size(), "train_stage1: supervise_gt needs the ground truth of "
                     "every training sequence: ", data.size(), " sequence(s) but ", opt.ground_truth.size(), " ground truth(s)");
    for (std::size_t i = 0; i < data.size(); ++i) {
      const Tensor<float>& g = opt.ground_truth[i].joints;
      const std::string src = data[i].source.empty() ? std::string("sequence ") + std::to_string(i) : data[i].source;
      check_ground_truth_shape(data[i], opt.ground_truth[i], "train_stage1", src);
      for (float x : g) MARIONETTE_CHECK(std::isfinite(x), "train_stage1: ", src, ": non-finite ground-truth joint coordinate");
      if (i == 0) gt_J = g.dim(1);
      MARIONETTE_CHECK(g.dim(1) == gt_J, "train_stage1: ", src, " has ", g.dim(1), " ground-truth joints but the first sequence ",
                       gt_J, "; supervised training needs the same joints in every sequence");
    }
    MARIONETTE_CHECK(opt.detector.keypoints >= gt_J, "train_stage1: supervise_gt: K = ", opt.detector.keypoints,
                     " keypoints but the ground truth has J = ", gt_J, " joints; keypoint k is supervised by joint k, so K "
                     "must be >= J (use ", gt_J, " or more keypoints)");
  };
  if (opt.supervise_gt && !(own_targets && resuming)) check_ground_truth();
  std::filesystem::create_directories(run_dir);
  auto save_targets = [&] {
    for (std::size_t i = 0; i < data.size(); ++i) write_npy(detail::kmeans_targets_path(run_dir, i), opt.ground_truth[i].joints);
  };
  if (!resuming) {  // a fresh run: no target file of an earlier run in this folder is left to be read back
    for (const auto& e : std::filesystem::directory_iterator(run_dir)) {
      const std::string n = e.path().filename().string();
      if (n.rfind("kmeans_targets_", 0) == 0 && e.path().extension() == ".npy") std::filesystem::remove(e.path());
    }
    if (own_targets) save_targets();
  }
  const std::string identity = stage1_identity(opt);
  json fingerprints = json::array();  // of the training sequences, in order (detail::points_fingerprint)
  for (const Sequence& s : data) fingerprints.push_back(detail::points_fingerprint(s));

  Rng init_rng(detail::mix(opt.seed, 0));
  SkeletonModel<float> model(init_rng, opt.detector);
  model.clip_len = opt.clip_len;
  optim::Adam<float> adam(model.parameters(), optim::AdamOptions{opt.lr});
  io::CheckpointExtras extras;
  long long step = 0;
  Stage1Result res;
  if (resuming) {
    io::LoadOptions lo;
    lo.check_config = [&](const std::string& file_cfg) -> std::string {
      json f = json::parse(file_cfg, nullptr, false);
      if (f.is_discarded() || !f.contains("identity")) return "not a stage-1 run checkpoint";
      const std::string was = f["identity"].get<std::string>();
      if (was != identity) {
        const json w = json::parse(was, nullptr, false);
        const bool keyed = w.is_object();
        // Runs of sessions 11-15 trained with the direct kernels, whose identity has no "winograd" key.
        const bool direct_run = opt.winograd && keyed && !w.contains("winograd");
        // Fast runs before session 22 trained on the paper's losses: no "targets" key and not GT-supervised
        // (a GT-supervised run has no "targets" key either, and --no-kmeans-targets does not continue it).
        const bool paper_losses_run =
            opt.kmeans_targets && keyed && !w.contains("targets") && !w.value("supervise_gt", false);
        // The k-means settings, which entered the identity one session at a time: where the run drew its targets
        // otherwise, the flag that draws them as it did, with the run's value, or when the run has no key for it
        // the value of before that setting's session.
        const bool kmeans_run = opt.kmeans_targets && keyed && w.value("targets", "") == "kmeans";
        const json now = opt.to_json();
        const struct {
          const char* key;
          const char* flag;
          json before;         // the value a run without the key drew with
          const char* absent;  // what such a run is
        } kmeans_keys[] = {
            {"kmeans_restarts", "--kmeans-restarts", 1, "the default before session 23"},
            {"kmeans_motion", "--kmeans-motion", "none", "the default before session 24"},
            {"kmeans_smooth", "--kmeans-smooth", 0, "the default before session 26"},
            {"kmeans_frame_iters", "--kmeans-frame-iters", 0, "the default before session 27"},
            {"kmeans_points", "--kmeans-points", "surface", "the default before session 28"},
            {"kmeans_anchors", "--kmeans-anchors", 0, "the default"}};
        // ", " and what the library says of a value (`own`, "" for nothing), and the caller's history of it
        // (Stage1Options::resume_history) after ", and ".
        const auto history = [&opt](const char* key, const json& v, const std::string& own) {
          const std::string theirs = opt.resume_history ? opt.resume_history(key, v) : std::string();
          const std::string both = own.empty() ? theirs : theirs.empty() ? own : own + ", and " + theirs;
          return both.empty() ? both : ", " + both;
        };
        // As a flag takes a value: a string as it is, a whole number without a point, any other value in full.
        const auto flag_value = [](const json& v) {
          const bool whole = v.is_number() && std::floor(v.get<double>()) == v.get<double>() &&
                             std::abs(v.get<double>()) < 1e15;
          return v.is_string() ? v.get<std::string>() : whole ? std::to_string((long long)v.get<double>()) : v.dump();
        };
        std::string added_hints;
        for (const auto& k : kmeans_keys) {
          if (!kmeans_run) break;
          const json was_v = w.contains(k.key) ? w[k.key] : k.before, now_v = now.contains(k.key) ? now[k.key] : k.before;
          if (was_v == now_v) continue;  // (json compares an integer and a float by value)
          const std::string v = flag_value(was_v);
          added_hints += std::string(" (its k-means targets were drawn with ") + k.flag + " " + v +
                         history(k.key, was_v, w.contains(k.key) ? "" : k.absent) + ": train-skeleton " + k.flag +
                         " " + v + " continues it)";
        }
        // The MSE to the k-means targets of a fast run weighed otherwise: w_vol = 10 in sessions 22-24, or any
        // --weight joint=W (weights[9]: joint is the last of to_json's ten weights).
        const json ww = keyed ? w.value("weights", json::array()) : json::array();
        const bool other_kmeans_weight = kmeans_run && !opt.detector.is_paper() && ww.is_array() && ww.size() == 10 &&
                                         ww[9].is_number() && ww[9].get<double>() != opt.weights.joint;
        if (other_kmeans_weight) {
          const double v = ww[9].get<double>();
          added_hints += " (the MSE to its k-means targets weighed " + flag_value(ww[9]) +
                         history("joint_weight", ww[9], v == Stage1Options::kFastVolWeight ? "the default before session 25" : "") +
                         ": train-skeleton --weight joint=" + flag_value(ww[9]) + " continues it)";
        }
        // The intensity floor (session 33; "floor_weight", absent when 0, as the library's default and every run
        // before it): the weight the run trained with.
        const double was_floor = keyed && w.contains("floor_weight") && w["floor_weight"].is_number()
                                     ? w["floor_weight"].get<double>() : 0.0;
        if (keyed && was_floor != opt.weights.floor)
          added_hints += " (its intensity floor weighed " + flag_value(json(was_floor)) +
                         history("floor_weight", json(was_floor), "") + ": train-skeleton --weight floor=" +
                         flag_value(json(was_floor)) + " continues it)";
        return "it was trained with different options (" + was + "); use another --out" +
               (direct_run ? " (it was trained with the direct conv kernels, the default before session 16: "
                             "train-skeleton --no-winograd / Stage1Options::winograd = false continues it)"
                           : "") +
               (paper_losses_run ? " (it was trained without k-means targets, the fast configuration's default "
                                   "before session 22: train-skeleton --no-kmeans-targets continues it)"
                                 : "") +
               added_hints;
      }
      // The data it was trained on (checkpoints since session 29 record it): a run continues on its own.
      if (f.contains("data") && f["data"] != fingerprints) {
        std::string which;
        const json& fd = f["data"];
        for (std::size_t i = 0; i < data.size(); ++i)
          if (!fd.is_array() || i >= fd.size() || fd[i] != fingerprints[i])
            which += (which.empty() ? "" : ", ") + std::string("sequence ") + std::to_string(i) +
                     (data[i].source.empty() ? "" : " (" + data[i].source + ")");
        return "it was trained on other data (" + std::to_string(fd.is_array() ? fd.size() : 0) + " sequence(s); " +
               (which.empty() ? std::string("a different count") : which + " differ") +
               "); a run continues on the points it started on, in the same order: use another --out";
      }
      return "";
    };
    io::load_checkpoint(ckpt, model, &adam, &extras, lo);
    step = extras.get_pod<long long>("step");
    res.resumed_from = step;
    if (own_targets) {  // what the run started on; a run of before session 29 saved none and draws them again
      std::size_t saved = 0;
      std::string missing;
      for (std::size_t i = 0; i < data.size(); ++i) {
        const std::string p = detail::kmeans_targets_path(run_dir, i);
        if (std::filesystem::exists(p)) ++saved;
        else missing += (missing.empty() ? "" : ", ") + p;
      }
      MARIONETTE_CHECK(saved == 0 || saved == data.size(), "train_stage1: ", run_dir, " holds the k-means targets of ",
                       saved, " of its ", data.size(), " training sequences; missing: ", missing,
                       " (a run continues on the targets it started on: use another --out)");
      if (saved) {
        for (std::size_t i = 0; i < data.size(); ++i) {
          const std::string p = detail::kmeans_targets_path(run_dir, i);
          Tensor<float> c = read_npy_tensor<float>(p);
          MARIONETTE_CHECK(c.rank() == 3 && c.dim(0) == index_t(data[i].frames.size()) && c.dim(1) == opt.detector.keypoints &&
                               c.dim(2) == 3,
                           "train_stage1: ", p, ": k-means targets ", c.shape().to_string(), " must be (",
                           data[i].frames.size(), ", ", opt.detector.keypoints, ", 3): K centres per frame of training "
                           "sequence ", i, " (", data[i].source, "); is this the run's own data?");
          opt.ground_truth.push_back(GroundTruth{std::move(c), {}, {}});
        }
        if (who) std::fprintf(stderr, "%s: k-means: the targets drawn when the run started, %s\n", who,
                              (detail::kmeans_targets_path(run_dir, 0) + (data.size() > 1 ? " ..." : "")).c_str());
      } else {
        draw_targets();
        save_targets();
      }
      check_ground_truth();
    }
  }
  auto save = [&](long long s) {
    extras.set_pod("step", s);
    json cfg = {{"identity", identity}, {"options", opt.to_json()}, {"step", s}, {"data", fingerprints}};
    io::save_checkpoint(ckpt, model, cfg.dump(), &adam, &extras);
  };

  const int G = opt.detector.grid, T = opt.clip_len, B = opt.batch;
  const bool with_partner = opt.consistency > 0;
  const index_t NB = index_t(B) * (with_partner ? 2 : 1);
  const int nseq = int(data.size());
  const long long samples_per_epoch = nseq;
  optim::StepSchedule sched{opt.lr, std::int64_t(opt.first_decay * double(opt.steps)),
                            std::int64_t(opt.second_decay * double(opt.steps))};
  Progress progress("train-skeleton", opt.steps, step, opt.quiet);
  const auto t0 = std::chrono::steady_clock::now();
  long long last_epoch = (step * B) / samples_per_epoch;
  const long long stop = opt.stop_after > 0 ? std::min(opt.stop_after, opt.steps) : opt.steps;
  while (step < stop) {
    // ---- the batch of this step, fully determined by (seed, step) ----
    // NB clips: the B drawn ones, each followed by its shifted partner when the consistency term is on.
    Tensor<float> vox({NB, T, 1, G, G, G});
    std::vector<Tensor<float>> points;
    Tensor<float> gt_joints;  // (NB, T, J, 3), linspace frame; supervise_gt only
    if (opt.supervise_gt) gt_joints = Tensor<float>({NB, T, gt_J, 3});
    std::vector<index_t> rows_a, rows_b;  // window_consistency_loss's pairs
    std::vector<float> pair_scale, pair_shift;
    for (int b = 0; b < B; ++b) {
      const long long i = step * B + b;
      const int si = detail::sequence_of_sample(i, nseq, opt.seed);
      const Sequence& s = data[std::size_t(si)];
      Rng crop_rng(detail::mix(opt.seed, std::uint64_t(i) * 2 + 2));
      const std::vector<int> frames = crop_indices(int(s.frames.size()), T, opt.sample_rate, crop_rng);
      std::vector<std::vector<int>> clip_frames = {frames};
      if (with_partner) clip_frames.push_back(detail::shifted_window(frames, int(s.frames.size()), opt.sample_rate, crop_rng));
      std::vector<ClipNormalization> norms;
      for (const std::vector<int>& f : clip_frames) {
        const index_t n = index_t(b) * (with_partner ? 2 : 1) + index_t(norms.size());
        PreparedClip c = opt.supervise_gt ? prepare_clip(s, opt.ground_truth[std::size_t(si)], f, G) : prepare_clip(s, f, G);
        if (opt.supervise_gt) std::copy(c.joints.begin(), c.joints.end(), gt_joints.data() + n * c.joints.numel());
        std::copy(c.vox.begin(), c.vox.end(), vox.data() + n * c.vox.numel());
        points.insert(points.end(), c.points.begin(), c.points.end());
        norms.push_back(c.norm);
      }
      if (!with_partner) continue;
      // Pairs: each frame of the clip (first occurrence) and the partner's frame showing the same input frame.
      const index_t na = index_t(b) * 2 * T, nb = na + T;
      const Eigen::Vector3d m0 = detail::linspace_between(norms[1], norms[0], Eigen::Vector3d::Zero(), G);
      const Eigen::Vector3d m1 = detail::linspace_between(norms[1], norms[0], Eigen::Vector3d::Ones(), G);
      for (int ta = 0; ta < T; ++ta) {
        if (ta > 0 && frames[std::size_t(ta)] == frames[std::size_t(ta - 1)]) continue;  // padding
        for (int tb = 0; tb < T; ++tb)
          if (clip_frames[1][std::size_t(tb)] == frames[std::size_t(ta)]) {
            rows_a.push_back(na + ta);
            rows_b.push_back(nb + tb);
            for (int d = 0; d < 3; ++d) {
              pair_scale.push_back(float(m1[d] - m0[d]));
              pair_shift.push_back(float(m0[d]));
            }
            break;
          }
      }
    }
    const long long epoch = (step * B) / samples_per_epoch;
    if (opt.reset_optimizer_each_epoch && epoch != last_epoch) adam.reset();
    last_epoch = epoch;
    adam.set_lr(sched.lr_at(step));  // the schedule counts steps here

    // ---- forward, losses, backward, update ----
    Var<float> v(vox);
    auto out = model.detector.forward(v);
    auto stop_nonfinite = [&](const std::string& what) {
      fail("train-skeleton: ", what, " at step ", step + 1, "; stopped. ",
           std::filesystem::exists(ckpt) ? "The last good checkpoint " + ckpt + " is kept."
                                         : std::string("No checkpoint had been written yet."));
    };
    auto all_finite = [](const Tensor<float>& t) {
      for (float x : t)
        if (!std::isfinite(x)) return false;
      return true;
    };
    if (!all_finite(out.keypoints.value()) || !all_finite(out.recon.value()))
      stop_nonfinite("the network output is not finite (NaN or Inf), so the loss is NaN,");
    auto L = model::stage1_losses(out.mu, out.raw_alpha, out.recon, v, model.affinity.combined(),
                                  model.affinity.decomposed(), points, opt.weights, gt_joints);
    Var<float> cons(Tensor<float>::scalar(0));
    if (with_partner) {
      const index_t R = index_t(rows_a.size());
      cons = model::window_consistency_loss(out.mu, rows_a, rows_b, Tensor<float>::from({R, 1, 3}, pair_scale),
                                            Tensor<float>::from({R, 1, 3}, pair_shift));
      L.total = L.total + scale(cons, float(opt.consistency));
    }
    const double total = L.total.item();
    json terms = {{"recon", L.recon.item()}, {"sparse", L.sparse.item()}, {"sep", L.sep.item()},
                  {"vol", L.vol.item()},     {"local", L.local.item()},   {"time", L.time.item()},
                  {"complex", L.complex.item()}, {"traj", L.traj.item()}};
    if (opt.supervise_gt) terms["joint"] = L.joint.item();
    if (opt.weights.floor > 0) terms["floor"] = L.floor.item();
    if (with_partner) terms["consistency"] = cons.item();
    if (!std::isfinite(total)) stop_nonfinite("the loss is " + std::to_string(total) + " (terms " + terms.dump() + ")");
    model.zero_grad();
    L.total.backward();
    if (opt.clip_grad_norm > 0) optim::clip_grad_norm(model.parameters(), opt.clip_grad_norm);
    adam.step();
    ++step;
    res.last_loss = total;
    res.last_terms = terms;
    terms["vol_reverse"] = L.vol_reverse.item();
    char text[240];
    std::snprintf(text, sizeof text, "loss %.4f recon %.4f vol %.4f rev %.4f sep %.3f traj %.3f", total, L.recon.item(),
                  L.vol.item(), L.vol_reverse.item(), L.sep.item(), L.traj.item());
    if (opt.supervise_gt)
      std::snprintf(text + std::strlen(text), sizeof text - std::strlen(text), " joint %.4f", L.joint.item());
    if (opt.weights.floor > 0)
      std::snprintf(text + std::strlen(text), sizeof text - std::strlen(text), " floor %.5f", L.floor.item());
    if (with_partner) std::snprintf(text + std::strlen(text), sizeof text - std::strlen(text), " cons %.4f", cons.item());
    progress.update(step, text);
    if (step % opt.checkpoint_every == 0 || step == stop) save(step);
  }
  res.steps_done = step;
  res.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  res.checkpoint = ckpt;
  if (res.resumed_from == step && step > 0 && !std::filesystem::exists(ckpt)) save(step);
  if (opt.write_tree && step == opt.steps && step > 0) {  // a completed run: its tree (kept if this step's already)
    bool current = false;
    if (std::filesystem::exists(tree_path(run_dir))) {
      std::ifstream in(tree_path(run_dir));
      const json t = json::parse(in, nullptr, false);
      current = !t.is_discarded() && t.is_object() && t.value("step", -1LL) == step;
    }
    if (!current) {
      Progress p("train-skeleton: the tree's keypoints, window", 0, 0, opt.quiet);
      const Skeleton tree = write_run_tree(run_dir, model, data, step, &p);
      if (!opt.quiet)
        std::fprintf(stderr, "train-skeleton: the tree of the keypoints' motion (root %d) -> %s\n", tree.root,
                     tree_path(run_dir).c_str());
    }
  }
  return res;
}

// Loads a trained stage-1 run (its checkpoint.ckpt) with the architecture it was trained with.
inline std::unique_ptr<SkeletonModel<float>> load_skeleton_model(const std::string& run_or_ckpt) {
  std::string ckpt = run_or_ckpt;
  if (std::filesystem::is_directory(run_or_ckpt)) ckpt = detail::checkpoint_path(run_or_ckpt);
  MARIONETTE_CHECK(std::filesystem::exists(ckpt), "load_skeleton_model: ", ckpt, ": no such checkpoint");
  io::CheckpointInfo info = io::read_checkpoint_info(ckpt);
  json cfg = json::parse(info.config, nullptr, false);
  MARIONETTE_CHECK(!cfg.is_discarded() && cfg.contains("options") && cfg["options"].value("stage", 0) == 1,
                   "load_skeleton_model: ", ckpt, ": not a stage-1 (skeleton) checkpoint");
  model::DetectorConfig dc = detector_from_json(cfg["options"]["detector"], ckpt);
  Rng rng(0);
  auto m = std::make_unique<SkeletonModel<float>>(rng, dc);
  m->clip_len = cfg["options"].value("clip_len", 10);
  MARIONETTE_CHECK(m->clip_len >= 1, "load_skeleton_model: ", ckpt, ": options.clip_len ", m->clip_len, " must be >= 1");
  io::load_checkpoint(ckpt, *m, nullptr, nullptr, io::LoadOptions{});
  // The run's tree, if it has one for this checkpoint's step (a run extended and stopped before completing
  // keeps the tree of its earlier end: not this model's, so not used).
  const std::string tp = tree_path(std::filesystem::path(ckpt).parent_path().string());
  if (std::filesystem::exists(tp)) {
    std::ifstream in(tp);
    const json t = json::parse(in, nullptr, false);
    MARIONETTE_CHECK(!t.is_discarded() && t.is_object() && t.value("format", "") == "marionette-tree",
                     "load_skeleton_model: ", tp, ": not a marionette-tree JSON file");
    const long long step = cfg.value("step", -1LL);
    if (t.value("step", -2LL) == step) {
      Skeleton s;
      try {
        s.root = t.at("root").get<int>();
        s.parents = t.at("parents").get<std::vector<int>>();
        s.order = t.at("order").get<std::vector<int>>();
      } catch (const json::exception& e) {
        fail("load_skeleton_model: ", tp, ": bad root, parents or order (", e.what(), ")");
      }
      MARIONETTE_CHECK(int(s.parents.size()) == dc.keypoints, "load_skeleton_model: ", tp, ": ", s.parents.size(),
                       " parents for the model's ", dc.keypoints, " keypoints");
      for (int k = 0; k < dc.keypoints; ++k) s.names.push_back(skeleton_detail::default_name(k));
      check_skeleton(s, "load_skeleton_model: " + tp);
      m->tree = std::move(s);
    }
  }
  return m;
}

// How detect_keypoints cuts a sequence into the detector's clips.
struct DetectOptions {
  // Frames per window; 0 = the clip length the model was trained with (SkeletonModel::clip_len), whose
  // temporal mean the context branch has learned on. Longer ones are allowed (docs/QUALITY.md: 20 and 30, no gain).
  int clip_len = 0;
  // A window starts every `stride` frames, and each frame's keypoints (position in the input's coordinates
  // and intensity) are the mean over the windows that contain it. stride = clip_len is one pass per frame
  // (disjoint windows); the default 1 averages clip_len passes, each with its own normalization and
  // temporal mean, which removes most of the keypoints' jumps at window boundaries (docs/QUALITY.md).
  int stride = 1;
  // If given (not owned), its total grows by the window count and it ticks once a window (core/progress.hpp).
  Progress* progress = nullptr;
  // The window length these options give with model m.
  template <class S>
  int window(const SkeletonModel<S>& m) const { return clip_len > 0 ? clip_len : m.clip_len; }
  template <class S>
  void validate(const SkeletonModel<S>& m) const {
    MARIONETTE_CHECK(clip_len >= 0, "detect_keypoints: clip_len ", clip_len, " must be >= 1 (or 0: the model's, ",
                     m.clip_len, ")");
    const int T = window(m);
    MARIONETTE_CHECK(stride >= 1 && stride <= T, "detect_keypoints: stride ", stride, " must be in [1, clip_len = ", T,
                     "]");
  }
};

// Keypoints of a whole sequence, (L, K, 4): x, y, z in the input's coordinates and intensity. The
// sequence is covered by windows of clip_len frames: the disjoint tiling (starts 0, clip_len, 2 clip_len,
// ..., the last one aligned to the end, overlapping the one before; a shorter sequence is padded with its
// last frame) plus one window every `stride` frames. Each window is normalized on its own, as in
// training, its keypoints are mapped back through that window's normalization, and a frame's keypoints
// are the mean over its windows. `clips` and `recon` (the decoder's output, (L, 1, G, G, G)) come from the
// tiling's windows only, so a frame's position in its decoding window is f % clip_len as before.
inline Tensor<float> detect_keypoints(const SkeletonModel<float>& m, const Sequence& seq, const DetectOptions& opt = {},
                                      std::vector<PreparedClip>* clips = nullptr, Tensor<float>* recon = nullptr) {
  validate_sequence(seq, 1);
  opt.validate(m);
  const int L = int(seq.frames.size()), K = m.cfg.keypoints, G = m.cfg.grid, T = opt.window(m);
  Tensor<double> sum = Tensor<double>::zeros({L, K, 4});
  std::vector<int> count(std::size_t(L), 0);
  if (recon) *recon = Tensor<float>({L, 1, G, G, G});
  std::vector<int> tiling, starts;
  for (int s = 0; s + T <= L; s += T) tiling.push_back(s);
  if (tiling.empty() || tiling.back() + T < L) tiling.push_back(std::max(0, L - T));
  for (int s = 0; s + T <= L; s += opt.stride) starts.push_back(s);
  starts.insert(starts.end(), tiling.begin(), tiling.end());
  std::sort(starts.begin(), starts.end());
  starts.erase(std::unique(starts.begin(), starts.end()), starts.end());
  NoGrad ng;
  if (opt.progress) opt.progress->add(index_t(starts.size()));
  for (int s : starts) {
    const bool tile = std::binary_search(tiling.begin(), tiling.end(), s);
    std::vector<int> frames;
    for (int i = 0; i < T; ++i) frames.push_back(std::min(s + i, L - 1));
    PreparedClip c = prepare_clip(seq, frames, G);
    Var<float> v(c.vox.reshape(std::vector<index_t>{1, T, 1, G, G, G}));
    auto out = m.detector.forward(v, recon != nullptr && tile);
    const Tensor<float>& k4 = out.keypoints.value();  // (1, T, K, 4)
    for (int i = 0; i < T; ++i) {
      const int f = frames[std::size_t(i)];
      if (i > 0 && frames[std::size_t(i)] == frames[std::size_t(i - 1)]) continue;  // padding
      ++count[std::size_t(f)];
      for (int k = 0; k < K; ++k) {
        const float* src = k4.data() + (index_t(i) * K + k) * 4;
        const Eigen::Vector3d p = from_linspace(c.norm, Eigen::Vector3d(src[0], src[1], src[2]), G);
        double* dst = sum.data() + (index_t(f) * K + k) * 4;
        for (int d = 0; d < 3; ++d) dst[d] += p[d];
        dst[3] += src[3];
      }
      if (recon && tile) {
        const index_t G3 = index_t(G) * G * G;
        std::copy(out.recon.value().data() + i * G3, out.recon.value().data() + (i + 1) * G3, recon->data() + f * G3);
      }
    }
    if (clips && tile) clips->push_back(std::move(c));
    if (opt.progress) opt.progress->tick();
  }
  Tensor<float> kp({L, K, 4});
  for (index_t f = 0; f < L; ++f)
    for (index_t j = 0; j < index_t(K) * 4; ++j)
      kp.data()[f * K * 4 + j] = float(sum.data()[f * K * 4 + j] / count[std::size_t(f)]);
  return kp;
}

// Spec 4's tree skeleton of a trained model, from its decomposed affinities.
inline Skeleton affinity_skeleton(const SkeletonModel<float>& m, SkeletonReport* report = nullptr) {
  NoGrad ng;
  Tensor<double> An = m.affinity.decomposed().value().cast<double>();
  return extract_skeleton(An, SkeletonOptions{}, report);
}

// The tree skeleton of a trained model: its run's tree (SkeletonModel::tree, the motion tree of its training
// data) when it has one, else spec 4's from the affinity (a run of before session 36, or one not completed);
// `report` is filled only in the second case.
inline Skeleton skeleton_of(const SkeletonModel<float>& m, SkeletonReport* report = nullptr) {
  return m.tree ? *m.tree : affinity_skeleton(m, report);
}

inline Skeleton write_run_tree(const std::string& run_dir, SkeletonModel<float>& m, const std::vector<Sequence>& data,
                               long long step, Progress* progress) {
  std::vector<Tensor<float>> kps;
  DetectOptions d;
  d.stride = d.window(m);  // disjoint windows, one pass a frame: the same trees as stride 1, 10x sooner (above)
  d.progress = progress;
  for (const Sequence& s : data) kps.push_back(detect_keypoints(m, s, d));
  const MotionTreeOptions o;
  MotionTreeReport rep;
  Skeleton tree = motion_tree(kps, o, &rep);
  json t = {{"format", "marionette-tree"},
            {"version", 1},
            {"method", "motion"},
            {"step", step},
            {"mean_weight", o.mean_weight},
            {"min_intensity", o.min_intensity},
            {"root", tree.root},
            {"parents", tree.parents},
            {"order", tree.order},
            {"mean_intensity", rep.mean_intensity}};
  write_file_atomic(tree_path(run_dir), t.dump(1) + "\n", "train-skeleton");
  m.tree = tree;
  return tree;
}

}  // namespace marionette::pipeline
