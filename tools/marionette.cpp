// tools/marionette.cpp: the marionette command. Argument parsing and printing only; the work is done
// by include/marionette/pipeline (what an application embedding marionette calls too).
//
//   marionette synth --body robot --motion wave --frames 60 --out data/arm
//   marionette import --scene dancer.fbx --out data/dancer       (a rigged character, via assimp)
//   marionette train-skeleton --data data/arm --preset panda --out runs/arm
//   marionette skeleton --model runs/arm --input data/arm/points.npy --out out/arm
//   marionette eval --pred out/arm --gt data/arm
//   marionette train-dynamics --model runs/arm --data data/arm --out runs/arm-dyn   (cli_dynamics.cpp)
//   marionette generate --model runs/arm-dyn --input data/arm --out out/arm-gen
//   marionette interpolate --model runs/arm-dyn --input data/arm --out out/arm-interp
//   marionette demo
#include <CLI/CLI.hpp>
#include <marionette/data/synth.hpp>
#include <marionette/geometry/kmeans_targets.hpp>
#include <marionette/pipeline/evaluate.hpp>
#include <marionette/pipeline/export.hpp>
#include <marionette/pipeline/stage1.hpp>
#include <marionette/pipeline/track.hpp>
#if MARIONETTE_HAVE_ASSIMP
#include <marionette/io/assimp_scene.hpp>
#endif

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <optional>

#include "cli_common.hpp"

using namespace marionette;
namespace fs = std::filesystem;

namespace {

// The demo's stage 2: the paper's VRNN (H 512, Z 128, batch 16 clips of 20 frames) for a short run, and an
// interpolation with 2000 of the paper's 10000 trajectories: ~65 s of one core in all (docs/DYNAMICS.md).
constexpr long long kDemoDynamicsSteps = 500;
constexpr int kDemoDynamicsBatch = 16;
constexpr long long kDemoDynamicsHidden = 512;
constexpr int kDemoTrajectories = 2000;

// ---- synth ------------------------------------------------------------------------------------------
struct SynthArgs {
  std::string body = "robot", motion, out, format = "npy", bvh, bvh_units = "auto";
  int frames = 60, points = 4000;
  std::uint64_t seed = 0;
};

using cli::frame_time_of;
using cli::load_data;
using cli::write_text_atomic;

std::string default_motion(Body b) {
  switch (b) {
    case Body::Robot: return "wave";
    case Body::Humanoid: return "walk";
    case Body::Hand: return "grasp";
    case Body::Quadruped: return "walk";
  }
  return "";
}

// The points of a synth folder, into dir: points.npy (every frame the same point count) or frames/*.ply.
void write_clip_points(const std::string& dir, const std::string& out, const std::string& format, const Sequence& seq) {
  if (format == "npy") {
    const index_t T = index_t(seq.frames.size()), N = seq.frames[0].rows();
    for (const Points& f : seq.frames)
      MARIONETTE_CHECK(f.rows() == N, out, ": the frames have different point counts (", N, ", ", f.rows(),
                       "), which points.npy cannot hold (--format ply can)");
    Tensor<float> pts({T, N, 3});
    for (index_t t = 0; t < T; ++t)
      std::copy(seq.frames[std::size_t(t)].data(), seq.frames[std::size_t(t)].data() + N * 3, pts.data() + t * N * 3);
    write_npy(dir + "/points.npy", pts);
  } else {
    fs::create_directories(dir + "/frames");
    for (std::size_t t = 0; t < seq.frames.size(); ++t) {
      char name[64];
      std::snprintf(name, sizeof name, "/frames/frame_%04zu.ply", t);
      write_ply(dir + name, seq.frames[t]);
    }
  }
}

// A synth folder: points.npy (or frames/*.ply), gt_joints.npy and gt_parents.json (parents, names,
// frame_time and what `meta` adds), written as one folder atomically. synth and import write these.
void write_clip_folder(const std::string& out, const std::string& format, const Sequence& seq, const GroundTruth& gt,
                       nlohmann::json meta) {
  pipeline::detail::write_folder_atomically(out, [&](const std::string& dir) {
    write_clip_points(dir, out, format, seq);
    write_npy(dir + "/gt_joints.npy", gt.joints);
    meta["parents"] = gt.parents;
    meta["names"] = gt.names;
    meta["frame_time"] = seq.frame_time;
    write_text_atomic(dir + "/gt_parents.json", meta.dump(1));
  });
}

void run_synth(SynthArgs a) {
  if (!a.bvh.empty()) {  // the humanoid driven by the file: the motion "bvh:FILE" (synth/humanoid.hpp)
    MARIONETTE_CHECK(a.motion.empty() && (a.body == "robot" || a.body == "humanoid"), "synth: --bvh drives the "
                     "humanoid; it cannot be combined with --motion or another --body");
    a.body = "humanoid";
    if (a.bvh_units == "auto") {
      std::printf("synth: %s: units %s (guessed from the leg length; --bvh-units sets them)\n", a.bvh.c_str(),
                  synth::humanoid_detail::bvh_units_guess(a.bvh).c_str());
      a.motion = "bvh:" + a.bvh;
    } else {
      a.motion = "bvh@" + a.bvh_units + ":" + a.bvh;
    }
  }
  const Body body = parse_body(a.body);
  const std::string motion = a.motion.empty() ? default_motion(body) : a.motion;
  SynthClip c = synthesize(body, motion, a.frames, a.points, a.seed);
  write_clip_folder(a.out, a.format, c.seq, c.gt, {{"body", a.body}, {"motion", motion}, {"seed", a.seed}});
  std::printf("synth: %s/%s, %d frames x %d points, %lld ground-truth joints -> %s\n", a.body.c_str(), motion.c_str(),
              a.frames, a.points, (long long)c.gt.joints.dim(1), a.out.c_str());
}

// ---- import -----------------------------------------------------------------------------------------
// A rigged, animated character file (FBX, glTF, Collada, .x, ... through assimp) as a synth folder: its
// skinned surface sampled per frame, and its bones' pivots as the ground-truth joints (io/scene.hpp).
struct ImportArgs {
  std::string scene, out, format = "npy", exclude;
  int animation = 0, frames = 0, points = 20000;
  double fps = 30, from = -1, to = -1;
  std::uint64_t seed = 0;
  bool list = false;
};

#if MARIONETTE_HAVE_ASSIMP
void run_import(const ImportArgs& a) {
  const AssimpFile file = assimp_read(a.scene);
  const aiScene* scene = file.scene;
  if (!file.warning.empty()) std::fprintf(stderr, "import: %s: %s\n", a.scene.c_str(), file.warning.c_str());
  if (a.list) {
    assimp_detail::check_array(scene->mAnimations, scene->mNumAnimations, a.scene, "the scene's animation count");
    std::printf("import: %s: %u animation(s)\n", a.scene.c_str(), scene->mNumAnimations);
    for (unsigned i = 0; i < scene->mNumAnimations; ++i) {
      const aiAnimation* an = scene->mAnimations[i];
      if (an == nullptr) continue;
      const auto [lo, hi] = assimp_key_range(an);
      const double tps = assimp_ticks_per_second(an);
      std::printf("  %u  %-24s %.3f to %.3f s (%g ticks/s), %u channels\n", i,
                  an->mName.length ? an->mName.C_Str() : "(no name)", lo / tps, hi / tps, tps, an->mNumChannels);
    }
    return;
  }
  MARIONETTE_CHECK(!a.out.empty(), "import: --out is required (unless --list)");
  const SceneRig rig = assimp_rig(scene, a.animation, a.scene);
  SceneSampling smp;
  smp.fps = a.fps;
  smp.frames = a.frames;
  smp.points = a.points;
  smp.seed = a.seed;
  smp.exclude = a.exclude;
  smp.from = a.from;
  smp.to = a.to;
  const SceneClip c = sample_scene(rig, smp);
  write_clip_folder(a.out, a.format, c.seq, c.gt,
                    {{"source", a.scene}, {"animation", rig.animation_name}, {"animation_index", a.animation},
                     {"seed", a.seed}, {"units", "the file's"}, {"excluded_bones", a.exclude}});
  Eigen::RowVector3f lo = c.seq.frames[0].colwise().minCoeff(), hi = c.seq.frames[0].colwise().maxCoeff();
  std::printf("import: %s, animation %d '%s': %zu frames at %g fps x %lld points, %lld joints (the bones' pivots), "
              "first frame's box %.3g x %.3g x %.3g (the file's units) -> %s\n",
              a.scene.c_str(), a.animation, rig.animation_name.c_str(), c.seq.frames.size(), a.fps,
              (long long)c.seq.frames[0].rows(), (long long)c.gt.joints.dim(1), hi(0) - lo(0), hi(1) - lo(1), hi(2) - lo(2),
              a.out.c_str());
}
#else
void run_import(const ImportArgs&) {
  fail("import: this marionette was built without assimp (Debian's libassimp-dev; CMake finds it and builds the "
       "command with it)");
}
#endif

// The tool's tracked k-means, shared by train-skeleton's targets and `marionette kmeans`: the same settings
// draw the same centres in both (the library's own defaults keep the sessions before each of these). Their
// defaults differ in one place: train-skeleton's motion follows the preset (motion_for_preset: none for panda),
// while `marionette kmeans` has no preset and tracks with the rigid motion unless --motion none, so on a panda
// body the two draw different centres unless told the same motion.
struct KmeansSettings {
  // KmeansRecipe's defaults (geometry/kmeans_targets.hpp), as the flags' names and values:
  int restarts = KmeansRecipe{}.restarts;               // the least deforming of 16 solutions (session 23)
  std::string motion = "rigid";                         // each tracked with the body's rigid motion (session 24)
  double smooth = KmeansRecipe{}.tracking.smooth;       // then averaged over the frames, sigma 1 frame (session 26)
  int frame_iters = KmeansRecipe{}.tracking.frame_iters;  // at most 8 Lloyd iterations a frame after the first (session 27)
  std::string points = "medial";                        // of the points moved onto the medial axis (session 28)
  double anchors = KmeansRecipe{}.tracking.anchors;     // 0: from frame 0, each frame from the last (session 30: off)
  // train-skeleton's motion when --kmeans-motion is not given: none for the panda preset, a robot arm whose base
  // stands still (or nearly: the built-in arm's platform drifts up to 10 cm over 80 frames), whose centres the
  // whole-body motion moves off the still base (docs/QUALITY.md, session 27); the default above for every other
  // body.
  static std::string motion_for_preset(const std::string& preset) {
    return preset == "panda" ? "none" : KmeansSettings{}.motion;
  }
  // train-skeleton's anchors and MSE weight when --kmeans-anchors and --weight joint= are not given (session 32):
  // the hanco preset anchors its targets (1.3) and weighs their MSE 160, not the fast configuration's 40, so that
  // the detector copies the anchored targets, better than the others on the hand's grasp and wave. Hand detector,
  // grid 32, 2000 steps: grasp 0.811 -> 0.835 (seeds 0-4), wave 0.894 -> 0.949 (0-3), but count 0.790 -> 0.737
  // (0-3: with the heavier MSE some keypoints grow dim and fall under the metric's alpha 0.2, which the intensity
  // floor below mends since session 33: 0.793); docs/QUALITY.md, sessions 32 and 33. Every other preset keeps 0
  // and 40: the anchors lose on the humanoid's jump (session 30), and 160 was not measured there.
  static double anchors_for_preset(const std::string& preset) {
    return preset == "hanco" ? 1.3 : KmeansSettings{}.anchors;
  }
  static double joint_weight_for_preset(const std::string& preset) {
    return preset == "hanco" ? 160 : pipeline::Stage1Options::kFastKmeansWeight;
  }
  // And the intensity floor when --weight floor= is not given (model::intensity_floor_loss, not the paper's),
  // weighed 100 by two presets: hanco since session 33, so that the keypoints the MSE of 160 leaves dim stay over
  // the metric's alpha 0.2 (the count's keypoint-frames under it 4.5-19% -> 0%), and panda since session 34 (the
  // robot's wave 0.952 -> 0.967 over seeds 0-4, none lower, the joint distance level). The aist and animals
  // presets keep 0: level there (the humanoid's walk 0.907 -> 0.904 over seeds 0-3, the quadruped's seeds 0-1
  // unchanged); docs/QUALITY.md, sessions 33 and 34.
  static double floor_weight_for_preset(const std::string& preset) {
    return preset == "hanco" || preset == "panda" ? 100 : 0;
  }
  // Which of the defaults above a run's value was before, for the library's message that refuses to resume a run
  // trained with other options (Stage1Options::resume_history; the library words its own defaults' history):
  // panda has tracked without the whole-body motion since session 27, hanco anchored its targets and weighed their
  // MSE 160 since session 32, hanco weighed the floor 100 since session 33 and panda since session 34.
  static std::string resume_history(const std::string& preset, const std::string& key, const nlohmann::json& v) {
    if (key == "kmeans_motion" && v == "none") return "the panda preset's since session 27";
    if (key == "kmeans_anchors" && v == 0) return "the hanco preset's before session 32";
    if (key == "joint_weight" && v == pipeline::Stage1Options::kFastKmeansWeight && preset == "hanco")
      return "the hanco preset's before session 32";
    if (key == "floor_weight" && v == 0 && (preset == "hanco" || preset == "panda"))
      return "the " + preset + " preset's before session " + (preset == "hanco" ? "33" : "34");
    return "";
  }
  // The library's recipe for these (geometry/kmeans_targets.hpp; max_iters its default: 100 Lloyd iterations in
  // the first frame); train-skeleton hands the same fields to Stage1Options, whose kmeans_recipe() is this.
  KmeansRecipe recipe() const { return KmeansRecipe::from_names(restarts, motion, smooth, frame_iters, points, anchors); }
};

// ---- train-skeleton ---------------------------------------------------------------------------------
struct TrainArgs {
  int keypoints = 0;         // > 0 overrides the preset
  double sigma_g = 0;        // > 0 overrides the preset
  int grid = 0;              // > 0 overrides the config's voxel grid G
  std::vector<int> decoder_widths;  // non-empty: the decoder's widths at g, 2g, 4g
  double fusion_init = -1;   // >= 0 overrides the config
  double heat_init_std = -1; // > 0 overrides the config
  std::optional<double> fusion_bias;  // overrides the config
  std::string encoder;                // non-empty overrides the config
  std::string block_init;             // non-empty overrides the config
  std::optional<double> first_decay, second_decay;  // default: the config's (Stage1Options::resolve)
  std::vector<std::string> weight_args;  // NAME=VALUE loss-weight overrides
  std::vector<std::string> data;
  std::string preset = "panda", config = "fast", out;
  // --kmeans-targets / --no-kmeans-targets; neither: on for the fast configuration, off for paper (session 22)
  bool kmeans_on = false, kmeans_off = false;
  // --kmeans-restarts, --kmeans-smooth, --kmeans-frame-iters, --kmeans-points; run_train sets its motion from
  // --kmeans-motion, or when that is empty from KmeansSettings::motion_for_preset(preset)
  KmeansSettings kmeans;
  std::string kmeans_motion;
  std::optional<double> kmeans_anchors;  // --kmeans-anchors; unset: KmeansSettings::anchors_for_preset(preset)
  pipeline::Stage1Options opt;
};

pipeline::Stage1Result run_train(TrainArgs a) {
  a.opt.detector = a.config == "paper" ? model::DetectorConfig::paper() : model::DetectorConfig::fast();
  a.opt.preset = a.preset;
  a.kmeans.motion = a.kmeans_motion.empty() ? KmeansSettings::motion_for_preset(a.preset) : a.kmeans_motion;
  a.kmeans.anchors = a.kmeans_anchors ? *a.kmeans_anchors : KmeansSettings::anchors_for_preset(a.preset);
  // The run's identity records the targets' settings (Stage1Options::kmeans_*), so that it is not resumed on others.
  a.opt.kmeans_restarts = a.kmeans.restarts;
  a.opt.kmeans_motion = a.kmeans.motion;
  a.opt.kmeans_smooth = a.kmeans.smooth;
  a.opt.kmeans_frame_iters = a.kmeans.frame_iters;
  a.opt.kmeans_points = a.kmeans.points;
  a.opt.kmeans_anchors = a.kmeans.anchors;
  a.opt.resume_history = [preset = a.preset](const std::string& key, const nlohmann::json& v) {
    return KmeansSettings::resume_history(preset, key, v);
  };
  if (a.grid > 0) a.opt.detector.grid = a.grid;
  if (!a.decoder_widths.empty()) {
    a.opt.detector.dec_adjust = a.decoder_widths[0];
    a.opt.detector.dec_mid = a.decoder_widths[1];
    a.opt.detector.dec_out = a.decoder_widths[2];
  }
  if (a.fusion_init >= 0) a.opt.detector.fusion_init = a.fusion_init;
  if (a.heat_init_std > 0) a.opt.detector.heat_init_std = a.heat_init_std;
  if (a.fusion_bias) a.opt.detector.fusion_bias = *a.fusion_bias;
  if (!a.encoder.empty()) a.opt.detector.encoder = a.encoder;
  if (!a.block_init.empty()) a.opt.detector.block_init = a.block_init;
  if (a.first_decay) a.opt.first_decay = *a.first_decay;
  if (a.second_decay) a.opt.second_decay = *a.second_decay;
  for (const auto& w : a.weight_args) {
    const auto eq = w.find('=');
    MARIONETTE_CHECK(eq != std::string::npos && eq > 0, "train-skeleton: --weight expects NAME=VALUE, got '", w, "'");
    double v = 0;
    try {
      v = std::stod(w.substr(eq + 1));
    } catch (const std::exception&) {
      fail("train-skeleton: --weight ", w, ": the value is not a number");
    }
    a.opt.weight_overrides.emplace_back(w.substr(0, eq), v);
  }
  a.opt.keypoints_override = a.keypoints;
  a.opt.sigma_override = a.sigma_g;
  std::vector<Sequence> seqs;
  for (const auto& p : a.data) seqs.push_back(load_data(p));
  MARIONETTE_CHECK(!(a.kmeans_on && a.kmeans_off), "train-skeleton: --kmeans-targets and --no-kmeans-targets: give one");
  MARIONETTE_CHECK(!(a.kmeans_on && a.opt.supervise_gt), "train-skeleton: --kmeans-targets and --supervise-gt "
                                                        "are two kinds of targets; give one");
  // The fast configuration trains on tracked k-means targets beside L_vol unless told not to (docs/QUALITY.md,
  // session 22: higher SC than the paper's losses on every body); --config paper keeps the paper's losses.
  a.opt.kmeans_targets = a.kmeans_on || (a.config == "fast" && !a.kmeans_off && !a.opt.supervise_gt);
  if (a.opt.supervise_gt) {  // paper Table 2's GT-supervised variant: the joints of each synth folder
    for (const auto& p : a.data) {
      MARIONETTE_CHECK(fs::is_directory(p) && fs::exists(p + "/gt_joints.npy"), "train-skeleton: --supervise-gt: ", p,
                       " is not a synth folder with gt_joints.npy (every --data must be one)");
      a.opt.ground_truth.push_back(GroundTruth{read_npy_tensor<float>(p + "/gt_joints.npy"), {}, {}});
    }
    const Tensor<float>& g = a.opt.ground_truth[0].joints;
    if (a.keypoints == 0 && g.rank() == 3) a.opt.keypoints_override = int(g.dim(1));  // K = J unless --keypoints
  }
  // Not the paper's: the GT-supervised loss, with tracked k-means centres (geometry/kmeans_targets.hpp, drawn
  // by train_stage1) for the joints.
  if (a.opt.kmeans_targets) a.opt.supervise_gt = true;
  // The preset's weights of that MSE and of the intensity floor in the fast configuration
  // (KmeansSettings::joint_weight_for_preset, floor_weight_for_preset), where they differ from the library's
  // (Stage1Options::resolve: 40 and 0), before any --weight joint=W / floor=W, which still decides.
  const auto preset_weight = [&a](const char* name, double preset_value, double library_value) {
    const bool given = std::any_of(a.opt.weight_overrides.begin(), a.opt.weight_overrides.end(),
                                   [name](const auto& o) { return o.first == name; });
    if (a.opt.kmeans_targets && a.config == "fast" && !given && preset_value != library_value)
      a.opt.weight_overrides.emplace_back(name, preset_value);
  };
  preset_weight("joint", KmeansSettings::joint_weight_for_preset(a.preset), pipeline::Stage1Options::kFastKmeansWeight);
  preset_weight("floor", KmeansSettings::floor_weight_for_preset(a.preset), 0);
  {  // a bad configuration fails before the banner (train_stage1 resolves and checks it again, the same way)
    pipeline::Stage1Options probe = a.opt;
    probe.resolve_and_check();
    std::fprintf(stderr, "train-skeleton: %zu sequence(s), config %s, preset %s (K = %d)%s, %lld steps of %d x %d frames -> %s\n",
                 seqs.size(), a.config.c_str(), a.preset.c_str(), probe.detector.keypoints,
                 a.opt.kmeans_targets ? ", on tracked k-means targets (not the paper's)"
                 : a.opt.supervise_gt ? ", GT-supervised (paper Table 2)" : "",
                 a.opt.steps, a.opt.batch, a.opt.clip_len, a.out.c_str());
    if (a.opt.kmeans_targets)
      std::fprintf(stderr, "train-skeleton: the targets' anchors %g, MSE weight %g and intensity floor weight %g "
                   "(--kmeans-anchors F, --weight joint=W and --weight floor=W to change them)\n", a.kmeans.anchors,
                   probe.weights.joint, probe.weights.floor);
    // With k-means targets, train_stage1 draws K centres (seeded by --seed, numbered alike in every sequence) to
    // stand in for the joints, and saves them in the run folder for a resumed run to read back.
  }
  auto r = pipeline::train_stage1(seqs, a.opt, a.out);
  std::fprintf(stderr, "train-skeleton: %lld steps%s in %.1f s, final loss %.4f, checkpoint %s\n", r.steps_done,
               r.resumed_from ? (" (resumed at " + std::to_string(r.resumed_from) + ")").c_str() : "", r.seconds,
               r.last_loss, r.checkpoint.c_str());
  return r;
}

// ---- skeleton ---------------------------------------------------------------------------------------
struct SkeletonArgs {
  std::string model, input, out;
  pipeline::ExportOptions exp;
  pipeline::DetectOptions detect;
  bool track = false;
  pipeline::TrackOptions track_opt;
  bool volumes = true;
  std::string tree = "run";  // run | affinity | motion
};

Tensor<float> u1_volume_npy(const std::string& path, const Tensor<float>& v) {
  NpyArray a;
  a.dtype = "|u1";
  a.shape = {v.dim(0), v.dim(2), v.dim(3), v.dim(4)};  // (T, G, G, G)
  a.bytes.resize(std::size_t(v.numel()));
  for (index_t i = 0; i < v.numel(); ++i) a.bytes[std::size_t(i)] = v[i] > 0.5f ? 1 : 0;
  write_npy(path, a);
  return v;
}

void run_skeleton(const SkeletonArgs& a) {
  auto m = pipeline::load_skeleton_model(a.model);
  Sequence seq = load_data(a.input);
  validate_sequence(seq, 1);
  seq.frame_time = frame_time_of(a.input, seq.frame_time);
  std::vector<pipeline::PreparedClip> clips;
  Tensor<float> recon;
  Progress progress("skeleton: keypoints, window", 0);
  pipeline::DetectOptions detect = a.detect;
  detect.progress = &progress;
  Tensor<float> kp = pipeline::detect_keypoints(*m, seq, detect, &clips, a.volumes ? &recon : nullptr);
  if (a.track) {
    const auto tr = pipeline::track_keypoints(kp, ClipNormalization::fit(seq).L, a.track_opt);
    std::printf("skeleton: --track relabelled %d of %lld frames (%d differ from the detector's numbering)\n",
                tr.relabelled_frames, (long long)kp.dim(0), tr.changed_frames);
  }
  // The tree: the run's (tree.json, the motion of its training data's keypoints; spec 4's affinity for a run of
  // before session 36), spec 4's from the affinity, or the motion tree of this input's own keypoints.
  Skeleton s;
  const char* from = "";
  if (a.tree == "affinity" || (a.tree == "run" && !m->tree)) {
    s = pipeline::affinity_skeleton(*m);
    from = a.tree == "run" ? "the affinity (spec 4; the run has no tree.json for its checkpoint)" : "the affinity (spec 4)";
  } else if (a.tree == "run") {
    s = *m->tree;
    from = "the run's tree.json (its training data's motion)";
  } else {
    s = motion_tree({kp});
    from = "this input's motion";
  }
  pipeline::ExportOptions eo = a.exp;
  eo.frame_time = seq.frame_time;
  auto sum = pipeline::export_skeleton(a.out, seq, kp, s, eo, [&](const std::string& dir) {
    if (!a.volumes) return;
    // The input voxels of each frame in its window's normalization, beside the reconstruction.
    const int G = m->cfg.grid;
    Tensor<float> vox({kp.dim(0), 1, G, G, G});
    const index_t G3 = index_t(G) * G * G;
    for (const auto& c : clips)
      for (std::size_t i = 0; i < c.frames.size(); ++i)
        std::copy(c.vox.data() + index_t(i) * G3, c.vox.data() + index_t(i + 1) * G3, vox.data() + c.frames[i] * G3);
    u1_volume_npy(dir + "/voxels.npy", vox);
    u1_volume_npy(dir + "/recon.npy", recon);
  });
  std::printf("skeleton: %d keypoints, %d joints exported (root %d), tree from %s, %lld frames -> %s\n", s.size(),
              sum.pruned.skeleton.size(), sum.pruned.kept[std::size_t(sum.pruned.skeleton.root)], from,
              (long long)kp.dim(0), a.out.c_str());
}

// ---- kmeans -------------------------------------------------------------------------------------------
// The floor without learning (docs/QUALITY.md, session 19) and the targets of train-skeleton --kmeans-targets:
// tracked k-means of each frame's points, written as keypoints.npy (T, K, 4; intensity 1) for `eval --pred`.
struct KmeansArgs {
  std::vector<std::string> data;
  std::string out;
  int k = 0;
  std::uint64_t seed = 0;
  KmeansSettings s;
};

void run_kmeans(const KmeansArgs& a) {
  std::vector<Sequence> seqs;
  for (const auto& p : a.data) seqs.push_back(load_data(p));
  const std::vector<Tensor<float>> cs = draw_kmeans_centres(seqs, a.k, a.seed, a.s.recipe(), "kmeans");
  for (std::size_t i = 0; i < cs.size(); ++i) {
    const std::string dir = seqs.size() == 1 ? a.out : a.out + "/clip_" + std::to_string(i);
    fs::create_directories(dir);
    const index_t T = cs[i].dim(0), K = cs[i].dim(1);
    Tensor<float> kp({T, K, 4});
    for (index_t j = 0; j < T * K; ++j) {
      for (int d = 0; d < 3; ++d) kp[j * 4 + d] = cs[i][j * 3 + d];
      kp[j * 4 + 3] = 1;
    }
    write_npy(dir + "/keypoints.npy", kp);
    std::printf("kmeans: %s: %lld frames x %lld centres (seed %llu) -> %s/keypoints.npy\n", a.data[i].c_str(),
                (long long)T, (long long)K, (unsigned long long)a.seed, dir.c_str());
  }
}

// ---- medial -------------------------------------------------------------------------------------------
// Each frame's points moved onto the body's medial axis (geometry/medial.hpp), as the k-means targets cluster
// them by default (train-skeleton --kmeans-points medial, session 28): one point per input point, in its order
// and coordinates, written as the points of a synth folder (no ground truth), to look at beside the input or to
// cluster with `kmeans --points surface` (the same centres as `kmeans` on the input).
struct MedialArgs {
  std::string data, out, format = "npy";
  MedialOptions options;  // the library's defaults, which the k-means targets use
};

void run_medial(const MedialArgs& a) {
  const Sequence seq = load_data(a.data);
  std::fprintf(stderr, "medial: moving the points of %zu frame(s) onto the medial axis\n", seq.frames.size());
  Progress progress("medial: frame", 0);
  const Sequence m = medial_sequence(seq, a.options, &progress);
  pipeline::detail::write_folder_atomically(a.out, [&](const std::string& dir) { write_clip_points(dir, a.out, a.format, m); });
  std::printf("medial: %s: %zu frames -> %s/%s\n", a.data.c_str(), m.frames.size(), a.out.c_str(),
              a.format == "npy" ? "points.npy" : "frames/*.ply");
}

// ---- eval ---------------------------------------------------------------------------------------------
pipeline::EvalReport run_eval(const std::string& pred, const std::string& gt, const std::string& json_out) {
  auto r = pipeline::evaluate_dirs(pred, gt);
  std::printf("eval: SC-score %.3f over %lld frames (%zu joints assigned to %d distinct keypoint(s)); mean joint-to-keypoint "
              "distance %.4f (%.1f%% of body size %.3f)",
              r.sc.score, (long long)r.frames, r.sc.per_joint.size(), r.sc.distinct_keypoints, r.sc.mean_distance,
              100 * r.sc.mean_distance_fraction, r.body_size);
  if (r.chamfer_x1e4 >= 0) std::printf("; Chamfer x1e4 %.3f", r.chamfer_x1e4);
  if (r.has_tree)
    std::printf("; bones following the ground truth's tree %d of %d (%.3f)", r.tree.agreeing, r.tree.bones,
                r.tree.fraction());
  std::printf("\n");
  if (!json_out.empty()) write_text_atomic(json_out, r.to_json().dump(1));
  return r;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"marionette: discover the skeleton of an articulated body from a point-cloud video "
               "(Neural Marionette, Bae et al. AAAI 2022), on the CPU."};
  app.require_subcommand(1);
  int threads = 0;
  app.add_option("--threads", threads, "OpenMP threads (default: OMP_NUM_THREADS or all cores)");

  SynthArgs sa;
  auto* synth = app.add_subcommand("synth", "Write a built-in body's motion (points + ground-truth joints)");
  synth->add_option("--body", sa.body, "robot | humanoid | hand | quadruped")->capture_default_str();
  synth->add_option("--motion", sa.motion, "motion name (default: the body's first)");
  synth->add_option("--bvh", sa.bvh, "drive the humanoid with this BVH file (a human rig: CMU, Mixamo, Motion Builder "
                                     "or Daz joint names; units guessed from the leg length)");
  synth->add_option("--bvh-units", sa.bvh_units, "units of the --bvh file: auto, m, cm, mm, inch or cmu (1/0.45 inch)")
      ->capture_default_str()
      ->check(CLI::IsMember({"auto", "m", "cm", "mm", "inch", "cmu"}));
  synth->add_option("--frames", sa.frames, "frames")->capture_default_str()->check(CLI::PositiveNumber);
  synth->add_option("--points", sa.points, "surface points per frame")->capture_default_str()->check(CLI::PositiveNumber);
  synth->add_option("--seed", sa.seed, "random seed")->capture_default_str();
  synth->add_option("--format", sa.format, "npy (points.npy) or ply (frames/*.ply)")->capture_default_str()
      ->check(CLI::IsMember({"npy", "ply"}));
  synth->add_option("--out", sa.out, "output folder")->required();

  ImportArgs ia;
  auto* imp = app.add_subcommand("import", "Sample a rigged, animated character (FBX, glTF, Collada, .x, ... via assimp) "
                                           "into points and ground-truth joints (the bones' pivots)");
  imp->add_option("--scene", ia.scene, "the character file")->required();
  imp->add_option("--out", ia.out, "output folder (a synth folder: points.npy, gt_joints.npy, gt_parents.json)");
  imp->add_flag("--list", ia.list, "list the file's animations and stop");
  imp->add_option("--animation", ia.animation, "which animation (an index of --list)")->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  imp->add_option("--fps", ia.fps, "frames per second to sample the animation at")->capture_default_str()
      ->check(CLI::PositiveNumber);
  imp->add_option("--frames", ia.frames, "frames (0: the whole animation at --fps)")->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  imp->add_option("--from", ia.from, "start at this time, in seconds on the animation's clock as --list prints it "
                                     "(default: its first key; for files with several motions on one timeline)")
      ->check(CLI::NonNegativeNumber);
  imp->add_option("--to", ia.to, "stop at this time, in seconds (default: the animation's last key)")
      ->check(CLI::NonNegativeNumber);
  imp->add_option("--points", ia.points, "surface points per frame (0: the skinned vertices)")->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  imp->add_option("--seed", ia.seed, "surface sampling seed (frame t uses seed + t)")->capture_default_str();
  imp->add_option("--exclude", ia.exclude, "leave the bones whose names match this regular expression out of the "
                                           "ground truth (e.g. \"Eye|Lip|Jaw\" for a face rig); the surface still moves with them");
  imp->add_option("--format", ia.format, "npy (points.npy) or ply (frames/*.ply)")->capture_default_str()
      ->check(CLI::IsMember({"npy", "ply"}));

  TrainArgs ta;
  int keypoints_override = 0;
  double fusion_init = -1, heat_init_std = -1;
  auto* train = app.add_subcommand("train-skeleton", "Train stage 1 (keypoint detector + affinity) on sequences");
  train->add_option("--data", ta.data, "sequences: .npy (T,N,>=3), .anime, folders of .ply/.obj/.xyz, synth folders")
      ->required()->expected(1, -1);
  train->add_option("--preset", ta.preset, "dfaust | aist | animals | panda | hanco (K, sigma, loss weights)")
      ->capture_default_str();
  train->add_option("--config", ta.config, "fast (CPU) or paper (spec 2 exactly)")->capture_default_str()
      ->check(CLI::IsMember({"fast", "paper"}));
  train->add_option("--steps", ta.opt.steps, "training steps")->capture_default_str()->check(CLI::PositiveNumber);
  train->add_option("--batch", ta.opt.batch, "clips per step")->capture_default_str()->check(CLI::PositiveNumber);
  train->add_option("--clip-len", ta.opt.clip_len, "frames per clip (T)")->capture_default_str()->check(CLI::Range(3, 1000));
  train->add_option("--sample-rate", ta.opt.sample_rate, "take every n-th frame")->capture_default_str()->check(CLI::PositiveNumber);
  train->add_option("--lr", ta.opt.lr, "Adam learning rate")->capture_default_str();
  train->add_option("--first-decay", ta.first_decay,
                    "fraction of the run after which the LR is divided by 4 (default: paper 0.3 as spec 6.2, fast 0.9)")
      ->check(CLI::Range(0.0, 1.0));
  train->add_option("--second-decay", ta.second_decay, "fraction of the run after which the LR is divided by 10 (paper 0.7, fast 0.97)")
      ->check(CLI::Range(0.0, 1.0));
  train->add_option("--keypoints", keypoints_override, "override the preset's K");
  train->add_option("--sigma-g", ta.sigma_g,
                    "override the preset's Gaussian width sigma_g, in heat-map cells (spec 2.4: 1.5 on a 16^3 map is a "
                    "std of 1.5/16 in [-1, 1] units; the fast 32^3 grid's 8^3 map makes the same 1.5 twice as wide)")
      ->check(CLI::PositiveNumber);
  train->add_option("--grid", ta.grid, "override the config's voxel grid G (a multiple of 32; the heat map is G/4)")
      ->check(CLI::PositiveNumber);
  train->add_option("--decoder-widths", ta.decoder_widths,
                    "override the decoder's widths at the heat-map grid, 2x and 4x it: three numbers, each 1-16 or a "
                    "multiple of 16 (fast 32 16 8, paper 128 64 32)")
      ->expected(3)
      ->delimiter(',');
  train->add_option("--fusion-init", fusion_init, "fusion weights init (0 = the paper's N(0, 0.02^2))");
  train->add_option("--heat-init-std", heat_init_std, "std of the heat heads' init (paper 0.02)");
  train->add_option("--fusion-bias", ta.fusion_bias, "init of the fusion's bias c (paper 0)");
  train->add_option("--weight", ta.weight_args, "override a loss weight, NAME=VALUE (recon, sparse, sep, vol, local, time, complex, traj, vol_reverse, joint, floor: not the paper's, keeps every keypoint's intensity over 0.3 of the brightest, 0 by default, 100 with --preset hanco or panda); repeatable");
  train->add_option("--encoder", ta.encoder, "dense (spec 2.2) or sparse (submanifold convs on occupied voxels, docs/SPARSE.md)")
      ->check(CLI::IsMember({"dense", "sparse"}));
  train->add_option("--block-init", ta.block_init, "init of the encoders' block convs: paper (N(0, 0.001^2), spec 2.6; the default of both configs) or kaiming (He init, docs/DESIGN.md)")
      ->check(CLI::IsMember({"paper", "kaiming"}));
  train->add_option("--vol-reverse", ta.opt.vol_reverse, "weight of the keypoint-to-voxel term (default: 0 paper, 1 fast)");
  train->add_option("--consistency", ta.opt.consistency,
                    "weight of the cross-window consistency term (not the paper's; 0 = off): each clip gets a "
                    "shifted partner window whose keypoints on the shared frames must agree, 2x the work per step")
      ->capture_default_str()->check(CLI::NonNegativeNumber);
  train->add_flag("--winograd,!--no-winograd", ta.opt.winograd,
                  "compute the 3^3 convs by Winograd while training (the default since session 16: 1.4x faster; "
                  "--no-winograd: the direct kernels, as runs trained before it; docs/QUALITY.md)");
  train->add_option("--winograd-min-extent", ta.opt.winograd_min_extent,
                    "with Winograd: only on grids of at least N^3 (0: all; 32 keeps the 16^3 layers direct)")
      ->capture_default_str()->check(CLI::NonNegativeNumber);
  train->add_option("--checkpoint-every", ta.opt.checkpoint_every, "steps between checkpoints")->capture_default_str();
  train->add_option("--seed", ta.opt.seed, "random seed (init and data order)")->capture_default_str();
  train->add_flag("--reset-optimizer-each-epoch", ta.opt.reset_optimizer_each_epoch,
                  "re-create Adam every epoch, as the authors' code does");
  train->add_option("--clip-grad-norm", ta.opt.clip_grad_norm, "max gradient norm (0 = off)")->capture_default_str();
  train->add_flag("--supervise-gt", ta.opt.supervise_gt,
                  "GT-supervised variant (paper Table 2): L_vol replaced by the MSE of keypoint k to GT joint k, same "
                  "weight; every --data must be a synth folder with gt_joints.npy; K = J unless --keypoints");
  train->add_flag("--kmeans-targets", ta.kmeans_on,
                  "not the paper's, the fast configuration's default: beside L_vol, the MSE of keypoint k to centre k "
                  "of a k-means of each frame's points started from the last frame's centres (moved with the body: "
                  "--kmeans-motion; weight 40 in the fast configuration (10 before session 25; 160 with --preset hanco since "
                  "session 32), w_vol with --config paper, --weight joint=W; seeded "
                  "by --seed; no ground truth used; several --data clips are numbered alike, each later one bridged "
                  "at its frame most like one seen); higher SC than the paper's losses on every body "
                  "(docs/QUALITY.md, sessions 19-22); with --config paper, adds it to the paper's losses");
  train->add_option("--kmeans-restarts", ta.kmeans.restarts,
                    "not the paper's: draw this many tracked k-means solutions for the targets and keep the one whose "
                    "centres deform least over the frames (the mean coefficient of variation of their pairwise "
                    "distances; docs/QUALITY.md, session 23); 1: the single solution of sessions 19-22")
      ->capture_default_str()->check(CLI::PositiveNumber);
  train->add_option("--kmeans-motion", ta.kmeans_motion,
                    "not the paper's: rigid: each frame's k-means starts from the last frame's centres moved by the "
                    "rigid motion (ICP) taking the last frame's points onto this one's, so that centres keep their "
                    "parts when the body walks, turns or waves (docs/QUALITY.md, session 24); none: from the last "
                    "frame's centres where they are (sessions 19-23), for a body on a still base. Default: none "
                    "with --preset panda (a robot arm; since session 27), rigid with every other preset")
      ->check(CLI::IsMember({"rigid", "none"}));
  train->add_option("--kmeans-smooth", ta.kmeans.smooth,
                    "not the paper's: average the kept centres over the frames with Gaussian weights of this sigma "
                    "(in frames), each neighbour carried with the body's rigid motion, so that the sampling noise of "
                    "single frames does not decide which centre is nearest a joint (docs/QUALITY.md, session 26); "
                    "0: as tracked (sessions 19-25)")
      ->capture_default_str()->check(CLI::NonNegativeNumber);
  train->add_option("--kmeans-frame-iters", ta.kmeans.frame_iters,
                    "not the paper's: at most this many Lloyd iterations in each frame after the first, so that a "
                    "centre follows its part's motion without being carried across to the next part as the "
                    "iterations settle (docs/QUALITY.md, session 27); 0: until no point changes centre (sessions "
                    "19-26)")
      ->capture_default_str()->check(CLI::NonNegativeNumber);
  train->add_option("--kmeans-points", ta.kmeans.points,
                    "not the paper's: medial: cluster each frame's points moved onto the body's medial axis "
                    "(shrinking balls), so that a limb is a line along its bones, touching fingers are apart and "
                    "the centres sit on the bones, where the joints are (docs/QUALITY.md, session 28); surface: "
                    "the points themselves (sessions 19-27)")
      ->capture_default_str()->check(CLI::IsMember({"medial", "surface"}));
  train->add_option("--kmeans-anchors", ta.kmeans_anchors,
                    "not the paper's: F >= 1: the targets' k-means starts in the clip's most spread-out frame, and every "
                    "frame that frame's points fit rigidly within F times its best fit of another frame (the same pose "
                    "again) starts from its centres, the others tracked from the nearest such frame (docs/QUALITY.md, "
                    "session 30; 1.3 measured); 0: from frame 0, each frame from the last. Default: 1.3 with --preset "
                    "hanco (a hand; since session 32, with the MSE weighed 160), 0 with every other preset")
      ->check(CLI::NonNegativeNumber);
  train->add_flag("--no-kmeans-targets", ta.kmeans_off,
                  "the paper's losses only (the fast configuration's training before session 22; every table of "
                  "docs/QUALITY.md before it)");
  train->add_flag("--quiet", ta.opt.quiet, "no progress lines");
  train->add_option("--out", ta.out, "run folder (resumed if it holds a checkpoint)")->required();

  SkeletonArgs ka;
  auto* skel = app.add_subcommand("skeleton", "Detect keypoints and the skeleton of a sequence with a trained run");
  skel->add_option("--model", ka.model, "run folder or checkpoint of train-skeleton")->required();
  skel->add_option("--input", ka.input, "sequence (as --data of train-skeleton)")->required();
  skel->add_option("--out", ka.out, "output folder")->required();
  skel->add_option("--rest-frame", ka.exp.rest_frame, "frame used as the BVH rest pose")->capture_default_str();
  skel->add_option("--threshold", ka.exp.intensity_threshold, "drop keypoints with mean intensity below this")
      ->capture_default_str();
  skel->add_option("--window", ka.detect.clip_len,
                   "frames per detector window (0: the clip length the run was trained with, 10 by default; "
                   "docs/QUALITY.md measured 20 and 30 on the robot: no better)")
      ->capture_default_str()->check(CLI::Range(0, 100000));
  skel->add_option("--stride", ka.detect.stride,
                   "a detector window starts every N frames and each frame's keypoints are the mean over its "
                   "windows (N = the window: disjoint windows, the least work)")
      ->capture_default_str()->check(CLI::Range(1, 100000));
  auto* track_flag = skel->add_flag("--track", ka.track,
                 "keep each keypoint on one body part across frames: relabel a frame's keypoints where that moves them "
                 "much less from the frame before (not in the paper; docs/QUALITY.md)");
  skel->add_option("--track-margin", ka.track_opt.margin,
                   "with --track: relabel only if the keypoints' total displacement falls by more than this fraction "
                   "of the sequence's longest side")
      ->capture_default_str()->check(CLI::NonNegativeNumber)->needs(track_flag);
  skel->add_flag("!--no-volumes", ka.volumes, "do not write voxels.npy / recon.npy");
  skel->add_option("--tree", ka.tree,
                   "where the tree comes from: run (the run's tree.json, the minimum spanning tree of how its "
                   "training data's keypoints move: not the paper's; the affinity for a run without one), affinity "
                   "(spec 4, the paper's: the learned affinity, which 2000 steps leave nearly uniform), or motion "
                   "(as run, from this input's keypoints); docs/QUALITY.md, session 36")
      ->capture_default_str()->check(CLI::IsMember({"run", "affinity", "motion"}));

  KmeansArgs ma;
  auto* km = app.add_subcommand("kmeans", "Tracked k-means of each frame's points as keypoints (not the paper's: a floor "
                                          "without learning, and the targets of train-skeleton --kmeans-targets)");
  km->add_option("--data", ma.data, "sequence(s) (as --data of train-skeleton); several clips of one body are numbered "
                 "alike, each written to OUT/clip_<i>")->required();
  km->add_option("--k", ma.k, "centres (the detector's K to compare with)")->required()->check(CLI::PositiveNumber);
  km->add_option("--seed", ma.seed, "seed of the first frame's k-means++")->capture_default_str();
  km->add_option("--restarts", ma.s.restarts, "solutions drawn (restart 0 from --seed); the least deforming is written, as "
                 "train-skeleton --kmeans-restarts keeps; 1: the single solution of sessions 19-22")
      ->capture_default_str()->check(CLI::PositiveNumber);
  km->add_option("--motion", ma.s.motion, "rigid: each frame starts from the last frame's centres moved with the body's "
                 "rigid motion (ICP), as train-skeleton --kmeans-motion; none: where they are (sessions 19-23)")
      ->capture_default_str()->check(CLI::IsMember({"rigid", "none"}));
  km->add_option("--smooth", ma.s.smooth, "sigma in frames of the average over the frames of the kept centres, as "
                 "train-skeleton --kmeans-smooth; 0: as tracked (sessions 19-25)")
      ->capture_default_str()->check(CLI::NonNegativeNumber);
  km->add_option("--frame-iters", ma.s.frame_iters, "at most this many Lloyd iterations in each frame after the first, "
                 "as train-skeleton --kmeans-frame-iters; 0: until no point changes centre (sessions 19-26)")
      ->capture_default_str()->check(CLI::NonNegativeNumber);
  km->add_option("--points", ma.s.points, "medial: of each frame's points moved onto the body's medial axis, as "
                 "train-skeleton --kmeans-points; surface: of the points themselves (sessions 19-27)")
      ->capture_default_str()->check(CLI::IsMember({"medial", "surface"}));
  km->add_option("--anchors", ma.s.anchors, "F >= 1: start in the clip's most spread-out frame and anchor every frame of "
                 "the same pose (fit within F times the best), as train-skeleton --kmeans-anchors; 0: from frame 0")
      ->capture_default_str()->check(CLI::NonNegativeNumber);
  km->add_option("--out", ma.out, "output folder (keypoints.npy, for eval --pred)")->required();

  MedialArgs mda;
  auto* med = app.add_subcommand("medial", "Each frame's points moved onto the body's medial axis, as the k-means targets "
                                           "cluster them (not the paper's; session 28)");
  med->add_option("--data", mda.data, "a sequence (as --data of train-skeleton)")->required();
  med->add_option("--out", mda.out, "output folder (points.npy or frames/*.ply, one medial point per input point)")->required();
  med->add_option("--format", mda.format, "npy (points.npy) or ply (frames/*.ply)")->capture_default_str()
      ->check(CLI::IsMember({"npy", "ply"}));
  med->add_option("--normal-k", mda.options.normal_k, "neighbours whose least-variance direction is a point's normal (the "
                  "targets' default; docs/QUALITY.md, session 30, measures others on noisy points)")
      ->capture_default_str()->check(CLI::Range(3, 1000));
  med->add_option("--inward-k", mda.options.inward_k, "neighbours whose mean says which way is in")
      ->capture_default_str()->check(CLI::Range(1, 1000));

  std::string ep, eg, ej;
  auto* ev = app.add_subcommand("eval", "SC-score, joint distance and Chamfer of a skeleton output vs ground truth");
  ev->add_option("--pred", ep, "output folder of `marionette skeleton`")->required();
  ev->add_option("--gt", eg, "folder with gt_joints.npy (T, J, 3), as written by synth")->required();
  ev->add_option("--json", ej, "also write the report as JSON");

  std::string dout = "out/demo", dbody = "robot";
  long long dsteps = 0, ddyn_steps = kDemoDynamicsSteps;
  int dtraj = kDemoTrajectories;
  auto* demo = app.add_subcommand("demo", "synth -> train-skeleton (fast) -> skeleton -> eval -> train-dynamics -> generate "
                                          "-> interpolate on a built-in body");
  demo->add_option("--out", dout, "output folder")->capture_default_str();
  demo->add_option("--body", dbody, "robot | humanoid | hand | quadruped")->capture_default_str();
  demo->add_option("--steps", dsteps, "stage-1 training steps (default: per body)");
  demo->add_option("--dynamics-steps", ddyn_steps, "stage-2 training steps (0: stop after the skeleton)")->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  demo->add_option("--trajectories", dtraj, "interpolation trajectories")->capture_default_str()->check(CLI::PositiveNumber);

  const std::function<bool()> run_dynamics = cli::add_dynamics_commands(app);

  CLI11_PARSE(app, argc, argv);
  if (threads > 0) set_num_threads(threads);
  try {
    if (*synth) run_synth(sa);
    if (*imp) run_import(ia);
    if (*train) {
      ta.keypoints = keypoints_override;
      ta.fusion_init = fusion_init;
      ta.heat_init_std = heat_init_std;
      run_train(ta);
    }
    if (*skel) run_skeleton(ka);
    if (*km) run_kmeans(ma);
    if (*med) run_medial(mda);
    if (*ev) run_eval(ep, eg, ej);
    if (*demo) {
      const Body body = parse_body(dbody);
      const auto t0 = std::chrono::steady_clock::now();
      SynthArgs s;
      s.body = dbody;
      s.frames = 80;
      s.points = 3000;
      s.out = dout + "/data";
      run_synth(s);
      TrainArgs t;
      t.data = {s.out};
      t.preset = body == Body::Robot ? "panda" : body == Body::Hand ? "hanco" : body == Body::Quadruped ? "animals" : "aist";
      // 1200 steps: ~400 s of one idle core at ~3 steps/s (docs/QUALITY.md), leaving the stage-2 half (~65 s)
      // inside the 10-minute budget; the quality runs of docs/QUALITY.md train 4000-8000 steps.
      t.opt.steps = dsteps > 0 ? dsteps : 1200;
      t.out = dout + "/run";
      run_train(t);
      SkeletonArgs k;
      k.model = t.out;
      k.input = s.out;
      k.out = dout + "/skeleton";
      run_skeleton(k);
      run_eval(k.out, s.out, dout + "/eval.json");
      const double stage1_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      if (ddyn_steps > 0) {
        // The paper's second half on the same sequence: the dynamics on the frozen detector, then a
        // generation from its first frames and an interpolation between keyframes (docs/DYNAMICS.md).
        cli::TrainDynamicsArgs d;
        d.model = t.out;
        d.data = {s.out};
        d.out = dout + "/dynamics";
        d.steps = ddyn_steps;
        d.batch = kDemoDynamicsBatch;
        d.hidden = kDemoDynamicsHidden;
        d.checkpoint_every = std::max<long long>(1, ddyn_steps / 4);
        cli::run_train_dynamics(d);
        cli::GenerateArgs g;
        g.model = d.out;
        g.input = s.out;
        g.out = dout + "/generate";
        cli::run_generate(g);
        cli::InterpolateArgs i;
        i.model = d.out;
        i.input = s.out;
        i.out = dout + "/interpolate";
        i.start = s.frames / 2;
        i.trajectories = dtraj;
        cli::run_interpolate(i);
      }
      const double total_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      std::printf("demo: done in %.0f s (skeleton %.0f s, dynamics %.0f s); outputs in %s: skeleton/ (skeleton.json, "
                  "skeleton.bvh, keypoints.npy, preview.png), eval.json%s\n",
                  total_s, stage1_s, total_s - stage1_s, dout.c_str(),
                  ddyn_steps > 0 ? ", generate/ (keypoints.npy, sample_*.bvh, preview.png), interpolate/ (model/lerp/slerp "
                                   ".bvh, interpolation.json with M-CD, preview.png)"
                                 : "");
    }
    run_dynamics();
  } catch (const std::exception& e) {
    std::fprintf(stderr, "marionette: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
