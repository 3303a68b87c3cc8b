// tools/cli_retarget.cpp: `marionette retarget` (spec 7 "Retargeting", pipeline/retarget.hpp; docs/DYNAMICS.md).
//
//   marionette retarget --model runs/arm-dyn --source data/arm --target robot.obj --out out/arm-retarget
//
// Writes the animated target mesh per frame (OBJ), the retargeted joints (joints.npy, BVH), the skinned and
// animated glTF, a preview and retarget.json; everything into a staging folder renamed into place at the end.
#include <CLI/CLI.hpp>
#include <marionette/io/obj.hpp>
#include <marionette/pipeline/dynamics_eval.hpp>
#include <marionette/pipeline/retarget.hpp>

#include <chrono>
#include <cstdio>
#include <memory>

#include "cli_common.hpp"

namespace marionette::cli {
namespace fs = std::filesystem;
using json = nlohmann::json;

RetargetSummary run_retarget(const RetargetArgs& a) {
  const auto t0 = std::chrono::steady_clock::now();
  const std::string ckpt = fs::is_directory(a.model) ? pipeline::detail::checkpoint_path(a.model) : a.model;
  MARIONETTE_CHECK(fs::exists(ckpt), "retarget: --model ", a.model, ": no such run or checkpoint");
  const int stage = pipeline::detail::stage_of_config(io::read_checkpoint_info(ckpt).config);
  MARIONETTE_CHECK(stage == 1 || stage == 2, "retarget: --model ", ckpt, ": not a marionette run checkpoint");
  MARIONETTE_CHECK(stage == 2 || a.rotations == "keypoints", "retarget: --model ", a.model, " is a stage-1 (skeleton) run; ",
                   "--rotations vrnn needs a stage-2 (dynamics) run trained on it (or pass --rotations keypoints)");
  pipeline::RetargetOptions o;
  o.rotations = a.rotations;
  o.root = a.root;
  o.source_start = a.start;
  o.source_frames = a.frames;
  o.source_sample_rate = a.sample_rate;
  o.target_scale = a.target_scale;
  o.target_samples = a.target_samples;
  o.seed = a.seed;
  o.validate();
  // Both inputs are read (and refused) before any model work.
  const Mesh target = pipeline::read_target_mesh(a.target);
  Sequence source = load_data(a.source);
  validate_sequence(source, 1);
  source.frame_time = frame_time_of(a.source, source.frame_time);
  MARIONETTE_CHECK(a.start < int(source.frames.size()), "retarget: ", a.source, " has ", source.frames.size(),
                   " frames, --start ", a.start, " is past its end");

  std::unique_ptr<pipeline::DynamicsModel> dm;
  std::unique_ptr<pipeline::SkeletonModel<float>> det;
  if (stage == 2) {
    dm = pipeline::load_dynamics_model(ckpt);
    if (a.detector.empty()) {
      det = pipeline::load_detector_of(*dm);
    } else {
      det = pipeline::load_skeleton_model(a.detector);
      MARIONETTE_CHECK(det->cfg.keypoints == dm->keypoints(), "retarget: --detector ", a.detector, " has K = ",
                       det->cfg.keypoints, " keypoints but the dynamics model ", a.model, " has K = ", dm->keypoints());
    }
  } else {
    MARIONETTE_CHECK(a.detector.empty(), "retarget: --detector goes with a stage-2 --model; ", a.model, " is the stage-1 run itself");
    det = pipeline::load_skeleton_model(ckpt);
  }
  std::fprintf(stderr, "retarget: %s -> %s (%lld vertices, %lld faces), rotations %s, root %s\n", a.source.c_str(),
               a.target.c_str(), (long long)target.vertices.rows(), (long long)target.faces.rows(), a.rotations.c_str(),
               a.root.c_str());
  const pipeline::RetargetResult r = dm ? pipeline::retarget(*dm, *det, source, target, o, a.target)
                                        : pipeline::retarget(*det, pipeline::skeleton_of(*det), source, target, o, a.target);

  const index_t T = r.frames();
  const PrunedSkeleton ps = prune_dim(r.skeleton, pipeline::mean_intensity(r.joints), a.threshold);
  json info = {{"model", fs::absolute(a.model).lexically_normal().string()},
               {"stage", stage},
               {"source", a.source},
               {"target", a.target},
               {"source_frames", r.source_frames},
               {"frames", T},
               {"frame_time", r.frame_time},
               {"rotations", a.rotations},
               {"root", a.root},
               {"target_scale", a.target_scale},
               {"target_samples", a.target_samples},
               {"seed", a.seed},
               {"vertices", r.rest_vertices.rows()},
               {"faces", r.faces.rows()},
               {"skeleton", {{"parents", r.skeleton.parents}, {"root", r.skeleton.root},
                             {"exported_parents", ps.skeleton.parents}, {"exported_kept", ps.kept}}},
               {"files", "frames/frame_XXXX.obj (the animated target, its own coordinates), joints.npy (T, K, 4), "
                         "target_keypoints.npy (K, 4), retarget.bvh, retarget.gltf/.bin, preview.png"}};
  pipeline::detail::write_folder_atomically(a.out, [&](const std::string& dir) {
    fs::create_directories(dir + "/frames");
    for (index_t t = 0; t < T; ++t) {
      char name[64];
      std::snprintf(name, sizeof name, "/frames/frame_%04lld.obj", (long long)t);
      write_obj(dir + name, r.frame(t));
    }
    write_npy(dir + "/joints.npy", r.joints);
    write_npy(dir + "/target_keypoints.npy", r.target_keypoints);
    pipeline::write_motion_bvh(dir + "/retarget.bvh", r.joints, ps, 0, r.frame_time);
    pipeline::write_retarget_gltf(dir + "/retarget.gltf", r);
    // Preview: the animated target (its vertices and joints); the source and target have their own units,
    // so they are not drawn by one camera.
    std::vector<pipeline::PreviewTile> tiles;
    const std::vector<index_t> cols = pipeline::spaced_frames(T, 8);
    for (index_t f : cols) {
      pipeline::PreviewTile tile;
      const Mesh m = r.frame(f);
      tile.points = points_tensor(m.vertices);
      tile.kp = &r.joints;
      tile.frame = f;
      tiles.push_back(std::move(tile));
    }
    pipeline::write_motion_preview(dir + "/preview.png", tiles, ps, 4);
    write_text_atomic(dir + "/retarget.json", info.dump(1));
  });
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::printf("retarget: %lld frames of %s onto %s -> %s (frames/*.obj, retarget.bvh, retarget.gltf, preview.png); %.1f s\n",
              (long long)T, a.source.c_str(), a.target.c_str(), a.out.c_str(), s);
  return {s, T};
}

CLI::App* add_retarget_command(CLI::App& app, RetargetArgs& a) {
  auto* rt = app.add_subcommand("retarget", "Retarget a sequence's motion onto a single-frame target mesh through the learned "
                                            "skeleton (linear blend skinning)");
  rt->add_option("--model", a.model, "stage-2 run (or a stage-1 run with --rotations keypoints)")->required();
  rt->add_option("--source", a.source, "sequence whose motion is transferred")->required();
  rt->add_option("--target", a.target, "target mesh (.obj or .ply), one frame")->required();
  rt->add_option("--out", a.out, "output folder")->required();
  rt->add_option("--detector", a.detector, "stage-1 run to detect with (default: the one stored with the model)");
  rt->add_option("--rotations", a.rotations, "vrnn (the dynamics posterior, as the authors' code) or keypoints")
      ->capture_default_str()->check(CLI::IsMember({"vrnn", "keypoints"}));
  rt->add_option("--root", a.root, "source (the source's absolute root, as the code) or relative (the target's own root, "
                                   "moved by the source's displacement)")
      ->capture_default_str()->check(CLI::IsMember({"source", "relative"}));
  rt->add_option("--start", a.start, "first source frame")->capture_default_str()->check(CLI::NonNegativeNumber);
  rt->add_option("--frames", a.frames, "source frames (0: all from --start)")->capture_default_str()->check(CLI::NonNegativeNumber);
  rt->add_option("--sample-rate", a.sample_rate, "take every n-th source frame")->capture_default_str()->check(CLI::PositiveNumber);
  rt->add_option("--target-scale", a.target_scale, "normalization scale of the target (spec 7: 0.8)")->capture_default_str();
  rt->add_option("--target-samples", a.target_samples, "surface samples added to the target's vertices for its voxels")
      ->capture_default_str()->check(CLI::NonNegativeNumber);
  rt->add_option("--seed", a.seed, "random seed (posterior noise, surface samples)")->capture_default_str();
  rt->add_option("--threshold", a.threshold, "BVH: drop keypoints with mean intensity below this")->capture_default_str();
  return rt;
}

}  // namespace marionette::cli
