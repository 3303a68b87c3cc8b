// tools/cli_dynamics.cpp: the stage-2 subcommands of the marionette command (docs/DYNAMICS.md).
//
//   marionette train-dynamics --model runs/arm --data data/arm --out runs/arm-dyn
//   marionette generate --model runs/arm-dyn --input data/arm --out out/arm-gen
//   marionette interpolate --model runs/arm-dyn --input data/arm --out out/arm-interp
//   (retarget: cli_retarget.cpp)
//
// Argument parsing, checks of the command line's own values and printing; the work is in
// include/marionette/pipeline (stage2.hpp, dynamics_eval.hpp).
#include <CLI/CLI.hpp>
#include <marionette/pipeline/dynamics_eval.hpp>
#include <marionette/pipeline/stage2.hpp>

#include <chrono>
#include <cstdio>
#include <memory>

#include "cli_common.hpp"

namespace marionette::cli {
namespace fs = std::filesystem;
using json = nlohmann::json;

namespace {

double seconds_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

std::string checkpoint_of(const std::string& run_or_ckpt) {
  return fs::is_directory(run_or_ckpt) ? pipeline::detail::checkpoint_path(run_or_ckpt) : run_or_ckpt;
}

// The stage of a run folder or checkpoint: 1, 2, or 0 (missing or not a run checkpoint).
int stage_of(const std::string& run_or_ckpt) {
  const std::string c = checkpoint_of(run_or_ckpt);
  if (!fs::exists(c)) return 0;
  return pipeline::detail::stage_of_config(io::read_checkpoint_info(c).config);
}

// The dynamics model and the detector to run it with (the stored stage-1 run, or --detector).
struct Models {
  std::unique_ptr<pipeline::DynamicsModel> dyn;
  std::unique_ptr<pipeline::SkeletonModel<float>> det;
  std::string detector_path;
};
Models load_models(const char* who, const std::string& model, const std::string& detector) {
  MARIONETTE_CHECK(stage_of(model) != 1, who, ": --model ", model, " is a stage-1 (skeleton) run; train the dynamics on it ",
                   "first (marionette train-dynamics --model ", model, " ...) and pass that run");
  Models m;
  m.dyn = pipeline::load_dynamics_model(model);
  if (detector.empty()) {
    m.detector_path = m.dyn->stage1_checkpoint();
    m.det = pipeline::load_detector_of(*m.dyn);
  } else {
    MARIONETTE_CHECK(stage_of(detector) != 2, who, ": --detector ", detector, " is a stage-2 (dynamics) run, not a stage-1 one");
    m.detector_path = detector;
    m.det = pipeline::load_skeleton_model(detector);
    MARIONETTE_CHECK(m.det->cfg.keypoints == m.dyn->keypoints(), who, ": --detector ", detector, " has K = ",
                     m.det->cfg.keypoints, " keypoints but the dynamics model ", model, " has K = ", m.dyn->keypoints(),
                     " (its skeleton has ", m.dyn->skeleton.size(), " joints)");
  }
  return m;
}

// The input sequence, checked to hold frames start .. start + (n - 1) sr.
Sequence load_input(const char* who, const std::string& path, int start, int n, int sr) {
  Sequence seq = load_data(path);
  validate_sequence(seq, 1);
  seq.frame_time = frame_time_of(path, seq.frame_time);
  const long long L = (long long)seq.frames.size(), last = (long long)start + (long long)(n - 1) * sr;
  MARIONETTE_CHECK(start >= 0 && last < L, who, ": ", path, " has ", L, " frames, but --start ", start, " with ", n,
                   " frames at --sample-rate ", sr, " needs frames ", start, "..", last);
  return seq;
}

json drift_json(const pipeline::BoneDrift& d) {
  return {{"mean_abs", d.mean_abs}, {"max_abs", d.max_abs}, {"mean_rel", d.mean_rel}, {"max_rel", d.max_rel},
          {"mean_reference_length", d.mean_ref_length}};
}
json mcd_json(const MotionChamfer& m) {
  json v = m.skipped == m.terms ? json(nullptr) : json(m.value * 1e4);  // null: undefined (every term skipped)
  return {{"mcd_x1e4", v}, {"terms", m.terms}, {"skipped", m.skipped}, {"empty", m.empty}};
}
// "0.123", "0.123 (3/40 terms skipped)", or "undefined (...)" when no term could be evaluated: a decoded
// motion without voxel changes against a moving clip (eval/metrics.hpp: a Chamfer term with exactly one
// empty set is skipped, so 0 there would mean nothing).
std::string mcd_text(const MotionChamfer& m, index_t changes) {
  char b[160];
  if (m.skipped == m.terms && changes == 0)
    std::snprintf(b, sizeof b, "undefined (the decoded motion has no voxel change)");
  else if (m.skipped == m.terms)
    std::snprintf(b, sizeof b, "undefined (all %d terms skipped)", m.terms);
  else if (m.skipped > 0)
    std::snprintf(b, sizeof b, "%.3f (%d/%d terms skipped)", m.value * 1e4, m.skipped, m.terms);
  else
    std::snprintf(b, sizeof b, "%.3f", m.value * 1e4);
  return b;
}
json skeleton_json(const Skeleton& s, const PrunedSkeleton& ps) {
  return {{"parents", s.parents}, {"root", s.root}, {"exported_parents", ps.skeleton.parents}, {"exported_kept", ps.kept}};
}

// (M, T, K, 4) rows of a batch concatenated: a (Ta, K, 4) shared prefix then b's (M, Tb, K, 4).
Tensor<float> prepend(const Tensor<float>& a, const Tensor<float>& b) {
  const index_t M = b.dim(0), Ta = a.dim(0), Tb = b.dim(1), X = a.dim(1) * 4;
  Tensor<float> r({M, Ta + Tb, a.dim(1), 4});
  for (index_t m = 0; m < M; ++m) {
    std::copy_n(a.data(), Ta * X, r.data() + m * (Ta + Tb) * X);
    std::copy_n(b.data() + m * Tb * X, Tb * X, r.data() + (m * (Ta + Tb) + Ta) * X);
  }
  return r;
}
Tensor<float> row(const Tensor<float>& batch, index_t m) {
  const index_t n = batch.numel() / batch.dim(0);
  std::vector<index_t> shape = batch.shape().vec();
  shape.erase(shape.begin());
  Tensor<float> r{Shape(shape)};
  std::copy_n(batch.data() + m * n, n, r.data());
  return r;
}

}  // namespace

// ---- train-dynamics ---------------------------------------------------------------------------------

TrainDynamicsSummary run_train_dynamics(const TrainDynamicsArgs& a) {
  const int st = stage_of(a.model);
  MARIONETTE_CHECK(st != 2, "train-dynamics: --model ", a.model, " is a stage-2 (dynamics) run; pass the stage-1 run ",
                   "(the --out of train-skeleton) whose detector the dynamics learn from");
  MARIONETTE_CHECK(stage_of(a.out) != 1, "train-dynamics: --out ", a.out, " holds a stage-1 (skeleton) checkpoint; the ",
                   "dynamics need their own run folder");
  pipeline::Stage2Options o;
  o.decoder = a.decoder;
  o.vrnn.keypoints = 0;
  o.vrnn.hidden = a.hidden;
  o.vrnn.latent = a.latent;
  o.vrnn.mlp = a.mlp;
  o.vrnn.posterior_samples = a.posterior_samples;
  o.vrnn.kl_weight = a.kl_weight;
  o.clip_len = a.clip_len;
  o.cond_len = a.cond_len;
  o.sample_rate = a.sample_rate;
  o.batch = a.batch;
  o.steps = a.steps;
  o.lr = a.lr;
  o.checkpoint_every = a.checkpoint_every;
  o.seed = a.seed;
  o.quiet = a.quiet;
  o.tree = a.tree;
  std::vector<Sequence> seqs;
  for (const auto& p : a.data) seqs.push_back(load_data(p));
  std::fprintf(stderr, "train-dynamics: %zu sequence(s), decoder %s, H %lld Z %lld, %lld steps of %d x %d frames, on %s -> %s\n",
               seqs.size(), a.decoder.c_str(), a.hidden, a.latent, a.steps, a.batch, a.clip_len, a.model.c_str(),
               a.out.c_str());
  const bool existed = fs::exists(a.out);
  pipeline::Stage2Result r;
  try {
    r = pipeline::train_stage2(seqs, a.model, o, a.out);
  } catch (...) {
    // A run that failed before its first checkpoint leaves no folder behind.
    std::error_code ec;
    if (!existed && !fs::exists(pipeline::detail::checkpoint_path(a.out))) fs::remove_all(a.out, ec);
    throw;
  }
  std::fprintf(stderr, "train-dynamics: %lld steps%s in %.1f s, loss %.4f -> %.4f (recon %.4f, kl %.4f), checkpoint %s\n",
               r.steps_done, r.resumed_from ? (" (resumed at " + std::to_string(r.resumed_from) + ")").c_str() : "",
               r.seconds, r.first_loss, r.last_loss, r.last_recon, r.last_kl, r.checkpoint.c_str());
  return {r.steps_done, r.seconds, r.first_loss, r.last_loss};
}

// ---- generate -----------------------------------------------------------------------------------------

GenerateSummary run_generate(const GenerateArgs& a) {
  const auto t0 = std::chrono::steady_clock::now();
  Models mm = load_models("generate", a.model, a.detector);
  const pipeline::DynamicsModel& dm = *mm.dyn;
  const pipeline::SkeletonModel<float>& det = *mm.det;
  Sequence seq = load_input("generate", a.input, a.start, a.cond_frames, a.sample_rate);
  pipeline::GenerateOptions go;
  go.cond_frames = a.cond_frames;
  go.gen_frames = a.frames;
  go.trajectories = a.samples;
  go.posterior_samples = a.posterior_samples;
  go.seed = a.seed;
  std::fprintf(stderr, "generate: %d conditioning frames from %d, %d samples of %d frames (decoder %s)\n", a.cond_frames,
               a.start, a.samples, a.frames, dm.options.decoder.c_str());
  pipeline::MotionGeneration g = pipeline::generate_motion(dm, det, seq, go, a.start, a.sample_rate);

  const int G = det.cfg.grid, K = dm.keypoints();
  const index_t M = g.full.dim(0), T = g.full.dim(1), Tc = g.cond.dim(0), G3 = index_t(G) * G * G;
  // Decoded voxels of [cond + gen] through the frozen decoder, c_1 and v_1 of the conditioning clip.
  const Tensor<float> real = pipeline::clip_voxels(seq, g.clip.frames, G);
  Tensor<float> first({G, G, G});
  std::copy_n(real.data(), G3, first.data());
  const Tensor<float> full_ls = prepend(g.clip.keypoints, g.net.gen);
  Tensor<float> decoded({M, T, G, G, G});
  for (index_t m = 0; m < M; ++m) {
    Tensor<float> v = pipeline::decode_keypoints(det, row(full_ls, m), first);
    std::copy_n(v.data(), v.numel(), decoded.data() + m * T * G3);
  }
  // Bone lengths: the conditioning medians (what FK uses), in input units.
  const Tensor<float> ref =
      model::median_bone_lengths(g.cond.reshape(std::vector<index_t>{1, Tc, index_t(K), 4}), dm.skeleton).reshape(
          std::vector<index_t>{index_t(K)});
  const pipeline::BoneDrift drift = pipeline::bone_length_drift(g.gen, dm.skeleton, ref);
  // Body size: the conditioning clip's largest bounding-box edge (its normalization's L, input units), not
  // the keypoints' extent, which is ~0 when the stage-1 keypoints collapse.
  const double apd = pipeline::mean_pairwise_distance(g.gen), extent = g.clip.norm.L;
  const PrunedSkeleton ps = prune_dim(dm.skeleton, pipeline::mean_intensity(g.cond), a.threshold);
  const double ft = seq.frame_time * a.sample_rate;

  json info = {{"model", fs::absolute(a.model).lexically_normal().string()},
               {"detector", mm.detector_path},
               {"decoder", dm.options.decoder},
               {"input", a.input},
               {"input_frames", g.clip.frames},
               {"start", a.start},
               {"sample_rate", a.sample_rate},
               {"cond_frames", a.cond_frames},
               {"gen_frames", a.frames},
               {"samples", a.samples},
               {"posterior_samples", a.posterior_samples},
               {"seed", a.seed},
               {"frame_time", ft},
               {"keypoints", "keypoints.npy (M, cond_frames + gen_frames, K, 4), input coordinates; frames < cond_frames are the detections"},
               {"skeleton", skeleton_json(dm.skeleton, ps)},
               {"bone_lengths", std::vector<float>(ref.begin(), ref.end())},
               {"bone_length_drift", drift_json(drift)},
               {"diversity", {{"mean_pairwise_distance", apd}, {"relative", extent > 0 ? apd / extent : 0.0}, {"body_size", extent}}}};
  // The preview's keypoints: the rows of g.full seen as (M * T, K, 4).
  const Tensor<float> flat = g.full.reshape(std::vector<index_t>{M * T, index_t(K), 4});
  pipeline::detail::write_folder_atomically(a.out, [&](const std::string& dir) {
    write_npy(dir + "/keypoints.npy", g.full);
    std::vector<pipeline::PreviewTile> tiles;
    const std::vector<index_t> cols = pipeline::spaced_frames(T, 6);
    for (index_t m = 0; m < M; ++m) {
      char name[64];
      std::snprintf(name, sizeof name, "sample_%02lld", (long long)m);
      const Tensor<float> km = row(g.full, m);
      pipeline::write_motion_bvh(dir + "/" + name + ".bvh", km, ps, 0, ft);
      pipeline::write_motion_gltf(dir + "/" + name + ".gltf", km, ps, 0, ft);
      pipeline::write_motion_ply_frames(dir + "/frames/" + name, km, ps);
      if (m < 4)
        for (index_t f : cols) {
          pipeline::PreviewTile t;
          t.points = pipeline::voxels_to_input_points(decoded.data() + (m * T + f) * G3, G, g.clip.norm);
          t.kp = &flat;
          t.frame = m * T + f;
          tiles.push_back(std::move(t));
        }
    }
    pipeline::write_motion_preview(dir + "/preview.png", tiles, ps, int(cols.size()));
    if (a.volumes) write_u1_volumes(dir + "/decoded.npy", decoded.data(), {M, T, G, G, G});
    write_text_atomic(dir + "/generation.json", info.dump(1));
  });
  GenerateSummary s{seconds_since(t0), drift.max_rel, apd};
  std::printf("generate: %lld samples x %lld frames (%lld conditioning) -> %s; bone-length drift max %.2e of the mean bone "
              "(%s), diversity %.4f (%.1f%% of the body size); %.1f s\n",
              (long long)M, (long long)T, (long long)Tc, a.out.c_str(), drift.max_rel,
              dm.options.decoder == "rotation_fk" ? "FK: rounding only" : "position decoder", apd,
              extent > 0 ? 100 * apd / extent : 0.0, s.seconds);
  return s;
}

// ---- interpolate ------------------------------------------------------------------------------------

InterpolateSummary run_interpolate(const InterpolateArgs& a) {
  const auto t0 = std::chrono::steady_clock::now();
  Models mm = load_models("interpolate", a.model, a.detector);
  const pipeline::DynamicsModel& dm = *mm.dyn;
  const pipeline::SkeletonModel<float>& det = *mm.det;
  pipeline::InterpolateOptions io;
  io.keyframe_every = a.keyframe_every;
  io.keyframes = a.keyframes;
  io.trajectories = a.trajectories;
  io.seed = a.seed;
  MARIONETTE_CHECK(a.frames >= 2, "interpolate: --frames ", a.frames, " must be >= 2 (two keyframes)");
  const std::vector<int> kf = pipeline::resolve_keyframes(a.frames, io);  // bad keyframes fail before anything runs
  Sequence seq = load_input("interpolate", a.input, a.start, a.frames, a.sample_rate);
  std::fprintf(stderr, "interpolate: %d frames from %d, %zu keyframes, %d trajectories (decoder %s)\n", a.frames, a.start,
               kf.size(), a.trajectories, dm.options.decoder.c_str());
  const auto t1 = std::chrono::steady_clock::now();
  pipeline::MotionInterpolation r = pipeline::interpolate_motion(dm, det, seq, io, a.start, a.frames, a.sample_rate);
  std::fprintf(stderr, "interpolate: trajectories done in %.1f s; decoding 4 x %d frames for M-CD\n", seconds_since(t1),
               a.frames);

  const int G = det.cfg.grid;
  const index_t L = r.detected.dim(0), G3 = index_t(G) * G * G;
  const Tensor<float> real = pipeline::clip_voxels(seq, r.clip.frames, G);
  struct Method {
    const char* name;
    Tensor<float> linspace, input;
    MotionChamfer mcd;
    Tensor<float> decoded;
    double joint_error = 0;
  };
  std::vector<Method> ms = {
      {"detected", r.clip.keypoints, r.detected, {}, {}, 0},
      {"model", r.net.keypoints, r.model, {}, {}, 0},
      {"lerp", pipeline::lerp_interpolate(r.clip.keypoints, r.net.keyframes), r.lerp, {}, {}, 0},
      {"slerp", pipeline::slerp_interpolate(r.clip.keypoints, r.net.keyframes, dm.skeleton, dm.offset_param()), r.slerp, {}, {}, 0}};
  std::vector<char> between(std::size_t(L), 1);
  for (int k : r.net.keyframes) between[std::size_t(k)] = 0;
  const double extent = r.clip.norm.L;  // body size: the clip's largest bounding-box edge, input units
  json methods = json::object(), mcd = json::object();
  for (Method& m : ms) {
    m.mcd = pipeline::keypoint_motion_chamfer(det, real, m.linspace, &m.decoded);
    m.joint_error = pipeline::mean_joint_error(m.input, r.detected, between);
    json j = mcd_json(m.mcd);
    j["decoded_voxel_changes"] = pipeline::voxel_changes(m.decoded);
    if (std::string(m.name) != "detected") {
      j["joint_error"] = m.joint_error;
      j["joint_error_rel"] = extent > 0 ? m.joint_error / extent : 0.0;
    }
    mcd[m.name] = j["mcd_x1e4"];
    methods[m.name] = std::move(j);
  }
  const PrunedSkeleton ps = prune_dim(dm.skeleton, pipeline::mean_intensity(r.detected), a.threshold);
  const double ft = seq.frame_time * a.sample_rate;
  json info = {{"model", fs::absolute(a.model).lexically_normal().string()},
               {"detector", mm.detector_path},
               {"decoder", dm.options.decoder},
               {"input", a.input},
               {"input_frames", r.clip.frames},
               {"start", a.start},
               {"frames", a.frames},
               {"sample_rate", a.sample_rate},
               {"keyframes", r.net.keyframes},
               {"chosen", r.net.chosen},
               {"continued", r.net.continued},
               {"trajectories", a.trajectories},
               {"seed", a.seed},
               {"frame_time", ft},
               {"body_size", extent},
               {"real_voxel_changes", pipeline::voxel_changes(real)},
               {"skeleton", skeleton_json(dm.skeleton, ps)},
               {"methods", methods},
               {"notes", "mcd_x1e4: M-CD (paper Eq. 22) x 1e4 of the decoded keypoints against the real frames' voxels; "
                         "'detected' is the decoder's own floor; null = undefined: every term had exactly one empty "
                         "set, e.g. decoded_voxel_changes 0 (a stage-1 decoder that only copies frame 1). joint_error: mean keypoint distance to the detections "
                         "over the in-between frames, input units; joint_error_rel: / body_size (the clip's largest bounding-box edge)."}};
  pipeline::detail::write_folder_atomically(a.out, [&](const std::string& dir) {
    const std::vector<index_t> cols = pipeline::spaced_frames(L, 7);
    std::vector<pipeline::PreviewTile> tiles;
    for (const Method& m : ms) {
      write_npy(dir + "/keypoints_" + m.name + ".npy", m.input);
      if (std::string(m.name) != "detected") {
        pipeline::write_motion_bvh(dir + "/" + m.name + ".bvh", m.input, ps, 0, ft);
        pipeline::write_motion_gltf(dir + "/" + m.name + ".gltf", m.input, ps, 0, ft);
        pipeline::write_motion_ply_frames(dir + "/frames/" + m.name, m.input, ps);
      }
      for (index_t f : cols) {
        pipeline::PreviewTile t;
        if (std::string(m.name) == "detected") {  // the real points under the detections
          t.points = points_tensor(seq.frames[std::size_t(r.clip.frames[std::size_t(f)])]);
        } else {  // what the decoder makes of the method's keypoints
          t.points = pipeline::voxels_to_input_points(m.decoded.data() + f * G3, G, r.clip.norm);
        }
        t.kp = &m.input;
        t.frame = f;
        tiles.push_back(std::move(t));
      }
    }
    pipeline::write_motion_preview(dir + "/preview.png", tiles, ps, int(cols.size()));
    if (a.volumes) {
      Tensor<float> all({4, L, G, G, G});
      for (std::size_t i = 0; i < ms.size(); ++i) std::copy_n(ms[i].decoded.data(), L * G3, all.data() + index_t(i) * L * G3);
      write_u1_volumes(dir + "/decoded.npy", all.data(), {4, L, G, G, G});
      write_u1_volumes(dir + "/voxels.npy", real.data(), {L, G, G, G});
    }
    write_text_atomic(dir + "/interpolation.json", info.dump(1));
  });
  InterpolateSummary s{seconds_since(t0), mcd};
  std::printf("interpolate: %lld frames, keyframes", (long long)L);
  for (int k : r.net.keyframes) std::printf(" %d", k);
  std::printf(" -> %s (%.1f s)\n", a.out.c_str(), s.seconds);
  std::printf("  %-9s %-52s %-14s %s\n", "method", "M-CD x1e4 vs the real frames", "voxel changes", "in-between joint error");
  for (const Method& m : ms)
    std::printf("  %-9s %-52s %-14lld %s\n", m.name, mcd_text(m.mcd, pipeline::voxel_changes(m.decoded)).c_str(),
                (long long)pipeline::voxel_changes(m.decoded),
                std::string(m.name) == "detected" ? "(the decoder's floor)" : std::to_string(m.joint_error).c_str());
  std::printf("  %-9s %-52s %-14lld\n", "real", "", (long long)pipeline::voxel_changes(real));
  return s;
}

// ---- registration -------------------------------------------------------------------------------------

std::function<bool()> add_dynamics_commands(CLI::App& app) {
  auto td = std::make_shared<TrainDynamicsArgs>();
  auto ga = std::make_shared<GenerateArgs>();
  auto ia = std::make_shared<InterpolateArgs>();
  auto ra = std::make_shared<RetargetArgs>();

  auto* train = app.add_subcommand("train-dynamics", "Train stage 2 (the VRNN dynamics module) on the keypoints of a frozen "
                                                     "stage-1 detector");
  train->add_option("--model", td->model, "stage-1 run folder or checkpoint (the --out of train-skeleton)")->required();
  train->add_option("--data", td->data, "sequences (as train-skeleton's --data)")->required()->expected(1, -1);
  train->add_option("--out", td->out, "run folder (resumed if it holds a stage-2 checkpoint)")->required();
  train->add_option("--decoder", td->decoder, "rotation_fk (Neural Marionette) or position (the VRNN baseline)")
      ->capture_default_str()->check(CLI::IsMember({"rotation_fk", "position"}));
  train->add_option("--steps", td->steps, "training steps")->capture_default_str()->check(CLI::PositiveNumber);
  train->add_option("--batch", td->batch, "clips per step")->capture_default_str()->check(CLI::PositiveNumber);
  train->add_option("--clip-len", td->clip_len, "frames per clip (T)")->capture_default_str()->check(CLI::Range(2, 1000));
  train->add_option("--cond-len", td->cond_len, "conditioning frames recorded with the run")->capture_default_str()
      ->check(CLI::PositiveNumber);
  train->add_option("--sample-rate", td->sample_rate, "take every n-th frame")->capture_default_str()->check(CLI::PositiveNumber);
  train->add_option("--lr", td->lr, "Adam learning rate (constant)")->capture_default_str();
  train->add_option("--hidden", td->hidden, "GRU hidden size H")->capture_default_str()->check(CLI::PositiveNumber);
  train->add_option("--latent", td->latent, "latent size Z")->capture_default_str()->check(CLI::PositiveNumber);
  train->add_option("--mlp", td->mlp, "width of the MLPs' hidden layer")->capture_default_str()->check(CLI::PositiveNumber);
  train->add_option("--posterior-samples", td->posterior_samples, "best-of-S posterior samples per frame")
      ->capture_default_str()->check(CLI::PositiveNumber);
  train->add_option("--kl-weight", td->kl_weight, "weight of the KL term")->capture_default_str()->check(CLI::NonNegativeNumber);
  train->add_option("--checkpoint-every", td->checkpoint_every, "steps between checkpoints")->capture_default_str()
      ->check(CLI::PositiveNumber);
  train->add_option("--seed", td->seed, "random seed (init, crops, noise)")->capture_default_str();
  train->add_flag("--quiet", td->quiet, "no progress lines");
  train->add_option("--tree", td->tree,
                    "the skeleton FK runs along: run (the stage-1 run's tree.json, the motion of its keypoints; not "
                    "the paper's) or affinity (spec 4's, the paper's); docs/QUALITY.md, session 36")
      ->capture_default_str()->check(CLI::IsMember({"run", "affinity"}));

  auto* gen = app.add_subcommand("generate", "Generate motion continuations of a sequence with a trained dynamics run");
  gen->add_option("--model", ga->model, "stage-2 run folder or checkpoint (the --out of train-dynamics)")->required();
  gen->add_option("--input", ga->input, "sequence whose frames condition the generation")->required();
  gen->add_option("--out", ga->out, "output folder")->required();
  gen->add_option("--detector", ga->detector, "stage-1 run to detect with (default: the one stored with the model)");
  gen->add_option("--cond-frames", ga->cond_frames, "conditioning frames (T_cond)")->capture_default_str()
      ->check(CLI::PositiveNumber);
  gen->add_option("--frames", ga->frames, "generated frames (T_gen)")->capture_default_str()->check(CLI::NonNegativeNumber);
  gen->add_option("--samples", ga->samples, "generated trajectories (M)")->capture_default_str()->check(CLI::PositiveNumber);
  gen->add_option("--start", ga->start, "first conditioning frame")->capture_default_str()->check(CLI::NonNegativeNumber);
  gen->add_option("--sample-rate", ga->sample_rate, "take every n-th input frame")->capture_default_str()
      ->check(CLI::PositiveNumber);
  gen->add_option("--posterior-samples", ga->posterior_samples, "best-of-S posterior samples at the conditioning frames")
      ->capture_default_str()->check(CLI::PositiveNumber);
  gen->add_option("--seed", ga->seed, "random seed of the samples")->capture_default_str();
  gen->add_option("--threshold", ga->threshold, "BVH/PLY: drop keypoints with mean intensity below this")->capture_default_str();
  gen->add_flag("!--no-volumes", ga->volumes, "do not write decoded.npy");

  auto* itp = app.add_subcommand("interpolate", "Interpolate between keyframes of a sequence with a trained dynamics run, "
                                                "with the Lerp and Slerp baselines and their M-CD");
  itp->add_option("--model", ia->model, "stage-2 run folder or checkpoint (the --out of train-dynamics)")->required();
  itp->add_option("--input", ia->input, "sequence to take the clip from")->required();
  itp->add_option("--out", ia->out, "output folder")->required();
  itp->add_option("--detector", ia->detector, "stage-1 run to detect with (default: the one stored with the model)");
  itp->add_option("--start", ia->start, "first frame of the clip")->capture_default_str()->check(CLI::NonNegativeNumber);
  itp->add_option("--frames", ia->frames, "frames of the clip (L)")->capture_default_str()->check(CLI::PositiveNumber);
  itp->add_option("--sample-rate", ia->sample_rate, "take every n-th input frame")->capture_default_str()
      ->check(CLI::PositiveNumber);
  itp->add_option("--keyframe-every", ia->keyframe_every, "keyframes 0, n, 2n, ... and the last frame")->capture_default_str()
      ->check(CLI::PositiveNumber);
  itp->add_option("--keyframes", ia->keyframes, "explicit keyframes instead (from 0 to frames - 1, increasing)")
      ->delimiter(',');
  itp->add_option("--trajectories", ia->trajectories, "parallel trajectories (M)")->capture_default_str()
      ->check(CLI::PositiveNumber);
  itp->add_option("--seed", ia->seed, "random seed")->capture_default_str();
  itp->add_option("--threshold", ia->threshold, "BVH/PLY: drop keypoints with mean intensity below this")->capture_default_str();
  itp->add_flag("!--no-volumes", ia->volumes, "do not write decoded.npy / voxels.npy");

  CLI::App* rt = add_retarget_command(app, *ra);

  return [=]() {
    if (*train) run_train_dynamics(*td);
    else if (*gen) run_generate(*ga);
    else if (*itp) run_interpolate(*ia);
    else if (*rt) run_retarget(*ra);
    else return false;
    return true;
  };
}

}  // namespace marionette::cli
