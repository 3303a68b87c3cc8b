// tools/dynamics_quality.cpp: the dynamics module's quality on the built-in bodies (docs/DYNAMICS.md).
// A long run, not a test: every step count is a flag, and every stage resumes from its run folder.
//
//   marionette_dynamics_quality --out out/dynq --bodies humanoid,hand --stage1-steps 600 --stage2-steps 500
//
// Per body: training sequences = every motion of the body x --train-seeds seeds; held-out test clips = the
// same motions with other seeds (other phase, amplitude, heading and position; data/synth.hpp). Then
//   1. stage 1 (the CPU-fast detector, the body's preset) on the training sequences;
//   2. stage 2 twice on that frozen detector: decoder rotation_fk (Neural Marionette) and position (the
//      VRNN baseline), same options and seed;
//   3. on every test clip: interpolation (spec 7: L frames, keyframes every n, M trajectories) by both
//      models, Lerp and Slerp; M-CD (Eq. 22) x 1e4 of each, decoded through the frozen decoder, against
//      the clip's real voxels (pipeline/dynamics_eval.hpp), plus the decoded detections as the decoder's
//      floor; the in-between keypoint error against the detections;
//   4. generation from the clip's first T_cond frames by both models: bone-length drift (relative to the
//      mean conditioning bone length) and diversity (mean pairwise distance of the samples / body size);
//   5. the stage-1 SC-score of the test clips, for context.
// Body size = the clip's largest bounding-box edge (its normalization's L), not the keypoints' extent, which
// is ~0 when the stage-1 keypoints collapse. Statistics over test clips: mean and a 95% confidence interval (Student t, n - 1 degrees of freedom),
// and for M-CD also the paired difference NM - X per clip. An M-CD whose every term is undefined (a
// decoded motion without voxel changes, eval/metrics.hpp) is left out and counted; the decoded motion's
// voxel changes over the real clip's say how much motion the stage-1 decoder expresses at all.
// Output: <out>/dynamics_quality.json and <out>/dynamics_quality.md (written atomically), run folders under
// <out>/<body>/.
#include <CLI/CLI.hpp>
#include <marionette/data/synth.hpp>
#include <marionette/io/atomic_file.hpp>
#include <marionette/pipeline/dynamics_eval.hpp>
#include <marionette/pipeline/evaluate.hpp>
#include <marionette/pipeline/stage2.hpp>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <map>
#include <sstream>

using namespace marionette;
using json = nlohmann::json;

namespace {

struct Args {
  std::string out;
  std::vector<std::string> bodies = {"humanoid", "hand"};
  long long stage1_steps = 600, stage2_steps = 500;
  int train_seeds = 2, test_seeds = 2, frames = 60, points = 2000;
  int stage1_batch = 1, stage2_batch = 8;
  long long hidden = 256, latent = 128;
  int interp_frames = 21, keyframe_every = 10, trajectories = 1000;
  int cond_frames = 5, gen_frames = 25, gen_samples = 3;
  std::uint64_t seed = 0;
  bool quiet = false;
  std::string tree = "run";  // Stage2Options::tree
  bool kmeans_targets = false;  // Stage1Options::kmeans_targets, with the library's k-means settings
};

// Student t quantile t_{0.975, df} (table to 30, then t ~ z + (z^3 + z) / (4 df)).
double t975(int df) {
  static const double tab[] = {12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
                               2.201,  2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
                               2.080,  2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042};
  if (df >= 1 && df <= 30) return tab[df - 1];
  const double z = 1.959964;
  return z + (z * z * z + z) / (4.0 * df);
}

// Mean and the half-width of its 95% CI over the finite values (NaN = undefined, left out).
struct Stat {
  double mean = std::numeric_limits<double>::quiet_NaN(), ci = std::numeric_limits<double>::quiet_NaN();
  int n = 0, undefined = 0;
  json to_json() const {
    auto num = [](double v) { return std::isfinite(v) ? json(v) : json(nullptr); };
    return {{"mean", num(mean)}, {"ci95", num(ci)}, {"n", n}, {"undefined", undefined}};
  }
  std::string text(const char* fmt = "%.3f") const {
    if (n == 0) return undefined ? "undefined (" + std::to_string(undefined) + " of " + std::to_string(undefined) + ")" : "n/a";
    char a[64], b[64], out[160];
    std::snprintf(a, sizeof a, fmt, mean);
    if (n >= 2) {
      std::snprintf(b, sizeof b, fmt, ci);
      std::snprintf(out, sizeof out, "%s ± %s", a, b);
    } else {
      std::snprintf(out, sizeof out, "%s", a);
    }
    std::string s = out;
    if (undefined) s += " (" + std::to_string(undefined) + " undef.)";
    return s;
  }
};
Stat stat_of(const std::vector<double>& v) {
  Stat s;
  double sum = 0;
  for (double x : v)
    if (std::isfinite(x)) sum += x, ++s.n;
    else ++s.undefined;
  if (s.n == 0) return s;
  s.mean = sum / s.n;
  if (s.n >= 2) {
    double ss = 0;
    for (double x : v)
      if (std::isfinite(x)) ss += (x - s.mean) * (x - s.mean);
    s.ci = t975(s.n - 1) * std::sqrt(ss / (s.n - 1) / s.n);
  }
  return s;
}

double mcd_value(const MotionChamfer& m) {
  return m.skipped == m.terms ? std::numeric_limits<double>::quiet_NaN() : m.value * 1e4;
}

double since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

std::string preset_of(Body b) { return b == Body::Hand ? "hanco" : b == Body::Robot ? "panda" : b == Body::Quadruped ? "animals" : "aist"; }

json run_body(const Args& a, const std::string& body_name, std::ostringstream& md) {
  const Body body = parse_body(body_name);
  const std::string dir = a.out + "/" + body_name;
  const auto t0 = std::chrono::steady_clock::now();
  const std::vector<std::string> motions = [&] {
    std::vector<std::string> m;
    for (const std::string& s : body_motions(body))
      if (s.rfind("mocap", 0) != 0) m.push_back(s);  // the procedural motions (mocap clips need their files)
    return m;
  }();
  const int test_len = std::max(a.interp_frames, a.cond_frames + 1);
  std::vector<Sequence> train;
  std::vector<SynthClip> test;
  for (const std::string& mo : motions) {
    for (int s = 0; s < a.train_seeds; ++s)
      train.push_back(synthesize(body, mo, a.frames, a.points, a.seed * 1000 + std::uint64_t(s)).seq);
    for (int s = 0; s < a.test_seeds; ++s)
      test.push_back(synthesize(body, mo, test_len, a.points, a.seed * 1000 + 500 + std::uint64_t(s)));
  }
  std::fprintf(stderr, "[%s] %zu training sequences of %d frames, %zu held-out clips of %d frames (motions:", body_name.c_str(),
               train.size(), a.frames, test.size(), test_len);
  for (const auto& m : motions) std::fprintf(stderr, " %s", m.c_str());
  std::fprintf(stderr, ")\n");

  // 1. stage 1
  pipeline::Stage1Options o1;
  o1.preset = preset_of(body);
  o1.steps = a.stage1_steps;
  o1.batch = a.stage1_batch;
  o1.seed = a.seed;
  o1.kmeans_targets = a.kmeans_targets;
  o1.quiet = a.quiet;
  o1.checkpoint_every = std::max<long long>(1, a.stage1_steps / 5);
  const std::string run1 = dir + "/stage1";
  auto r1 = pipeline::train_stage1(train, o1, run1);
  std::fprintf(stderr, "[%s] stage 1: %lld steps, loss %.4f (%.0f s this call)\n", body_name.c_str(), r1.steps_done,
               r1.last_loss, r1.seconds);
  auto det = pipeline::load_skeleton_model(run1);

  // 2. stage 2, both decoders
  std::map<std::string, std::unique_ptr<pipeline::DynamicsModel>> dyn;
  json train_info = {{"stage1", {{"steps", r1.steps_done}, {"last_loss", r1.last_loss}, {"preset", o1.preset}}}};
  for (const std::string dec : {"rotation_fk", "position"}) {
    pipeline::Stage2Options o2;
    o2.decoder = dec;
    o2.vrnn.hidden = a.hidden;
    o2.vrnn.latent = a.latent;
    o2.steps = a.stage2_steps;
    o2.batch = a.stage2_batch;
    o2.seed = a.seed;
    o2.quiet = a.quiet;
    o2.tree = a.tree;
    o2.checkpoint_every = std::max<long long>(1, a.stage2_steps / 5);
    const std::string run2 = dir + "/dyn_" + dec;
    auto r2 = pipeline::train_stage2(train, run1, o2, run2);
    std::fprintf(stderr, "[%s] stage 2 %s: %lld steps, loss %.4f -> %.4f (%.0f s this call)\n", body_name.c_str(), dec.c_str(),
                 r2.steps_done, r2.first_loss, r2.last_loss, r2.seconds);
    train_info["stage2_" + dec] = {{"steps", r2.steps_done}, {"last_loss", r2.last_loss}};
    dyn[dec] = pipeline::load_dynamics_model(run2);
  }

  // 3-5. held-out clips
  const char* methods[] = {"nm", "vrnn", "lerp", "slerp", "detected"};
  std::map<std::string, std::vector<double>> mcd, err, drift, div, changes;
  std::vector<double> sc;
  pipeline::InterpolateOptions io;
  io.keyframe_every = a.keyframe_every;
  io.trajectories = a.trajectories;
  pipeline::GenerateOptions go;
  go.cond_frames = a.cond_frames;
  go.gen_frames = a.gen_frames;
  go.trajectories = a.gen_samples;
  Progress progress(body_name + " test clips", (long long)test.size(), 0, a.quiet);
  for (std::size_t c = 0; c < test.size(); ++c) {
    const Sequence& seq = test[c].seq;
    pipeline::MotionInterpolation in = pipeline::interpolate_motion(*dyn["rotation_fk"], *det, seq, io, 0, a.interp_frames);
    pipeline::MotionInterpolation ib = pipeline::interpolate_motion(*dyn["position"], *det, seq, io, 0, a.interp_frames);
    const Tensor<float> real = pipeline::clip_voxels(seq, in.clip.frames, det->cfg.grid);
    const Tensor<float> ls[] = {in.net.keypoints, ib.net.keypoints, pipeline::lerp_interpolate(in.clip.keypoints, in.net.keyframes),
                                pipeline::slerp_interpolate(in.clip.keypoints, in.net.keyframes, dyn["rotation_fk"]->skeleton,
                                                            dyn["rotation_fk"]->offset_param()),
                                in.clip.keypoints};
    const Tensor<float>* inp[] = {&in.model, &ib.model, &in.lerp, &in.slerp, &in.detected};
    std::vector<char> between(std::size_t(a.interp_frames), 1);
    for (int k : in.net.keyframes) between[std::size_t(k)] = 0;
    const double extent = in.clip.norm.L;  // body size: the clip's largest bounding-box edge (input units)
    const double real_changes = double(pipeline::voxel_changes(real));
    for (int m = 0; m < 5; ++m) {
      Tensor<float> decoded;
      mcd[methods[m]].push_back(mcd_value(pipeline::keypoint_motion_chamfer(*det, real, ls[m], &decoded)));
      changes[methods[m]].push_back(real_changes > 0 ? double(pipeline::voxel_changes(decoded)) / real_changes
                                                     : std::numeric_limits<double>::quiet_NaN());
      if (m < 4)
        err[methods[m]].push_back(extent > 0 ? pipeline::mean_joint_error(*inp[m], in.detected, between) / extent
                                             : std::numeric_limits<double>::quiet_NaN());
    }
    for (const std::string dec : {"rotation_fk", "position"}) {
      const pipeline::DynamicsModel& dm = *dyn[dec];
      pipeline::MotionGeneration g = pipeline::generate_motion(dm, *det, seq, go, 0);
      const index_t Tc = g.cond.dim(0), K = dm.keypoints();
      const Tensor<float> ref = model::median_bone_lengths(g.cond.reshape(std::vector<index_t>{1, Tc, K, 4}), dm.skeleton)
                                    .reshape(std::vector<index_t>{K});
      const std::string key = dec == "rotation_fk" ? "nm" : "vrnn";
      const pipeline::BoneDrift bd = pipeline::bone_length_drift(g.gen, dm.skeleton, ref);
      drift[key].push_back(bd.mean_rel);
      drift[key + "_max"].push_back(bd.max_rel);
      const double e = g.clip.norm.L;
      div[key].push_back(e > 0 ? pipeline::mean_pairwise_distance(g.gen) / e : 0.0);
    }
    Tensor<float> kp = pipeline::detect_keypoints(*det, seq);
    sc.push_back(pipeline::evaluate_keypoints(test[c].gt.joints, kp).sc.score);
    progress.update((long long)c + 1);
  }

  // Statistics and the table.
  json res = {{"training", train_info}, {"test_clips", test.size()}, {"train_sequences", train.size()}, {"motions", motions}};
  json jm = json::object();
  for (const char* m : methods) {
    json e = {{"mcd_x1e4", stat_of(mcd[m]).to_json()}, {"voxel_changes_vs_real", stat_of(changes[m]).to_json()}};
    if (std::string(m) != "detected") e["inbetween_error_rel"] = stat_of(err[m]).to_json();
    if (std::string(m) != "nm" && std::string(m) != "detected") {
      std::vector<double> d;
      for (std::size_t i = 0; i < mcd["nm"].size(); ++i) d.push_back(mcd["nm"][i] - mcd[m][i]);
      e["mcd_nm_minus_this"] = stat_of(d).to_json();
    }
    jm[m] = e;
  }
  res["interpolation"] = jm;
  res["generation"] = {{"nm", {{"drift_mean_rel", stat_of(drift["nm"]).to_json()}, {"drift_max_rel", stat_of(drift["nm_max"]).to_json()},
                               {"diversity_rel", stat_of(div["nm"]).to_json()}}},
                       {"vrnn", {{"drift_mean_rel", stat_of(drift["vrnn"]).to_json()},
                                 {"drift_max_rel", stat_of(drift["vrnn_max"]).to_json()}, {"diversity_rel", stat_of(div["vrnn"]).to_json()}}}};
  res["stage1_sc_score_test"] = stat_of(sc).to_json();
  res["seconds"] = since(t0);

  md << "### " << body_name << "\n\n"
     << train.size() << " training sequences (" << a.frames << " frames), " << test.size()
     << " held-out clips; stage-1 SC-score on them " << stat_of(sc).text() << ". Mean ± 95% CI over the clips.\n\n"
     << "| method | M-CD x1e4 | NM − method (paired) | decoded voxel changes / real | in-between error / body size |\n"
     << "|---|---|---|---|---|\n";
  const char* label[] = {"Neural Marionette (rotation_fk)", "VRNN baseline (position)", "Lerp", "Slerp", "decoded detections (floor)"};
  for (int m = 0; m < 5; ++m) {
    std::vector<double> d;
    for (std::size_t i = 0; i < mcd["nm"].size(); ++i) d.push_back(mcd["nm"][i] - mcd[methods[m]][i]);
    md << "| " << label[m] << " | " << stat_of(mcd[methods[m]]).text() << " | "
       << (m == 0 || m == 4 ? std::string("") : stat_of(d).text()) << " | " << stat_of(changes[methods[m]]).text("%.4f") << " | "
       << (m == 4 ? std::string("") : stat_of(err[methods[m]]).text("%.4f")) << " |\n";
  }
  md << "\n| generation (" << a.gen_samples << " samples of " << a.gen_frames << " frames) | bone-length drift, mean | drift, max | diversity (APD / body size) |\n|---|---|---|---|\n"
     << "| Neural Marionette | " << stat_of(drift["nm"]).text("%.2e") << " | " << stat_of(drift["nm_max"]).text("%.2e") << " | "
     << stat_of(div["nm"]).text("%.4f") << " |\n"
     << "| VRNN baseline | " << stat_of(drift["vrnn"]).text("%.2e") << " | " << stat_of(drift["vrnn_max"]).text("%.2e") << " | "
     << stat_of(div["vrnn"]).text("%.4f") << " |\n\n";
  std::fprintf(stderr, "[%s] done in %.0f s\n", body_name.c_str(), since(t0));
  return res;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"marionette_dynamics_quality: stage 1 + stage 2 (both decoders) on built-in bodies, then M-CD of "
               "interpolation (Neural Marionette, the VRNN baseline, Lerp, Slerp), bone-length drift and diversity of "
               "generation on held-out clips, with 95% confidence intervals (docs/DYNAMICS.md)"};
  Args a;
  std::string bodies = "humanoid,hand";
  app.add_option("--out", a.out, "output folder (run folders are resumed)")->required();
  app.add_option("--bodies", bodies, "comma-separated built-in bodies")->capture_default_str();
  app.add_option("--stage1-steps", a.stage1_steps, "stage-1 steps per body")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--stage2-steps", a.stage2_steps, "stage-2 steps per decoder")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--stage1-batch", a.stage1_batch, "stage-1 clips per step")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--stage2-batch", a.stage2_batch, "stage-2 clips per step")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--hidden", a.hidden, "GRU hidden size H")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--latent", a.latent, "latent size Z")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--train-seeds", a.train_seeds, "training sequences per motion")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--test-seeds", a.test_seeds, "held-out clips per motion")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--frames", a.frames, "frames per training sequence")->capture_default_str()->check(CLI::Range(10, 100000));
  app.add_option("--points", a.points, "surface points per frame")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--interp-frames", a.interp_frames, "frames of an interpolation clip")->capture_default_str()->check(CLI::Range(2, 1000));
  app.add_option("--keyframe-every", a.keyframe_every, "keyframe spacing")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--trajectories", a.trajectories, "interpolation trajectories")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--cond-frames", a.cond_frames, "generation: conditioning frames")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--gen-frames", a.gen_frames, "generation: generated frames")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--gen-samples", a.gen_samples, "generation: samples (>= 2 for diversity)")->capture_default_str()->check(CLI::PositiveNumber);
  app.add_option("--seed", a.seed, "seed of the data, the inits and the noise")->capture_default_str();
  app.add_flag("--quiet", a.quiet, "no progress lines");
  app.add_option("--tree", a.tree, "stage 2's skeleton: run (the stage-1 run's tree.json) or affinity (spec 4's)")
      ->capture_default_str()->check(CLI::IsMember({"run", "affinity"}));
  app.add_flag("--kmeans-targets", a.kmeans_targets,
               "stage 1 on tracked k-means targets beside L_vol (train-skeleton's fast default since session 22, with "
               "the library's k-means settings: not the hanco and panda presets' own; off: the paper's losses)");
  CLI11_PARSE(app, argc, argv);
  a.bodies.clear();
  for (std::size_t p = 0; p <= bodies.size();) {
    const std::size_t q = std::min(bodies.find(',', p), bodies.size());
    if (q > p) a.bodies.push_back(bodies.substr(p, q - p));
    p = q + 1;
  }
  try {
    for (const auto& b : a.bodies) parse_body(b);  // an unknown body fails before any training
    std::filesystem::create_directories(a.out);
    const auto t0 = std::chrono::steady_clock::now();
    json all = {{"settings",
                 {{"bodies", a.bodies}, {"stage1_steps", a.stage1_steps}, {"stage2_steps", a.stage2_steps},
                  {"stage1_batch", a.stage1_batch}, {"stage2_batch", a.stage2_batch}, {"hidden", a.hidden}, {"latent", a.latent},
                  {"train_seeds", a.train_seeds}, {"test_seeds", a.test_seeds}, {"frames", a.frames}, {"points", a.points},
                  {"interp_frames", a.interp_frames}, {"keyframe_every", a.keyframe_every}, {"trajectories", a.trajectories},
                  {"cond_frames", a.cond_frames}, {"gen_frames", a.gen_frames}, {"gen_samples", a.gen_samples}, {"seed", a.seed}, {"tree", a.tree}, {"kmeans_targets", a.kmeans_targets}}}};
    std::ostringstream md;
    md << "## Dynamics quality (marionette_dynamics_quality)\n\nSettings: " << all["settings"].dump() << "\n\n";
    for (const auto& b : a.bodies) all[b] = run_body(a, b, md);
    all["seconds"] = since(t0);
    md << "Total " << int(since(t0)) << " s.\n";
    write_file_atomic(a.out + "/dynamics_quality.json", all.dump(1), "dynamics_quality");
    write_file_atomic(a.out + "/dynamics_quality.md", md.str(), "dynamics_quality");
    std::printf("%s", md.str().c_str());
  } catch (const std::exception& e) {
    std::fprintf(stderr, "marionette_dynamics_quality: error: %s\n", e.what());
    return 1;
  }
  return 0;
}
