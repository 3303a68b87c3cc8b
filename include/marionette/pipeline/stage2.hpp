// marionette/pipeline/stage2.hpp: training the dynamics module (stage 2, spec 0, 5, 6.2) on the keypoints
// of a frozen stage-1 detector, loading it back, and running generation and interpolation on sequences.
//
//   pipeline::Stage2Options opt;                                      // T = 20, B = 16, Adam 4e-4 constant
//   pipeline::train_stage2({seq}, "runs/arm", opt, "runs/arm-dyn");   // checkpoints runs/arm-dyn/checkpoint.ckpt
//   auto dyn = pipeline::load_dynamics_model("runs/arm-dyn");
//   auto det = pipeline::load_detector_of(*dyn);                      // the stage-1 model it was trained on
//   auto g = pipeline::generate_motion(*dyn, *det, seq, {});          // g.gen (M, T_gen, K, 4), input coords
//   auto i = pipeline::interpolate_motion(*dyn, *det, seq, {});       // i.model / i.lerp / i.slerp (L, K, 4)
//
// The stage-2 step (B clips of T frames): each clip is a random temporal crop (spec 1.3), normalized on
// its own (spec 1.4) and voxelized (spec 1.5); the frozen detector gives its keypoints (T, K, 4) in the
// linspace frame ([-1, 1], spec 2.3); the VRNN encodes the B clips (model/vrnn.hpp) and Adam (constant
// LR, spec 6.2) steps on recon + 0.003 KL. The skeleton is the stage-1 run's (skeleton_of: its tree.json since
// session 36, else spec 4's extraction from the affinity; Stage2Options::tree) and is stored in the stage-2
// checkpoint, so a dynamics model loads on its own.
// Determinism and resume, as stage 1 (pipeline/stage1.hpp): the clips of sample i = step * B + b come
// from Rng(seed, i), the order of sequences per epoch from (seed, epoch), the posterior noise of a step
// from (seed, step), so a resumed run draws what the uninterrupted run would have drawn; the checkpoint
// holds the weights (and the frozen offset directions, a buffer), Adam's moments and the step. A NaN or
// Inf loss stops the run with a message and leaves the last good checkpoint as it was.
// The detector is frozen, so the keypoints of a (sequence, crop) never change: they are computed once and
// cached (Stage2Options::cache_keypoints), which makes the detector's cost per distinct crop, not per step.
//
// Checkpoint config (JSON): {"identity", "options" (with "stage": 2), "skeleton", "stage1", "step"}.
// "stage1" names the detector checkpoint and a fingerprint of its weights (null when trained on given
// keypoint tracks). Loading a stage-1 checkpoint as stage 2, or a stage-2 one as stage 1, or resuming a
// run in a folder that holds the other stage's checkpoint, is refused with a message saying which is which.
//
// Coordinates: the model works in each clip's linspace frame; every *_motion function maps its output back
// to the input's coordinates through that clip's normalization (linspace -> normalized -> input, the same
// maps as detect_keypoints). The map is a uniform scale plus a shift, so FK's fixed bone lengths stay fixed.
#pragma once
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <utility>
#include <vector>

#include "../core/progress.hpp"
#include "../io/checkpoint.hpp"
#include "../model/vrnn.hpp"
#include "../optim/adam.hpp"
#include "generate.hpp"
#include "interpolate.hpp"
#include "stage1.hpp"

namespace marionette::pipeline {

struct Stage2Options {
  model::VrnnConfig vrnn = auto_k();    // keypoints 0: K from the detector (or the tracks); else it must match
  std::string decoder = "rotation_fk";  // "rotation_fk" (Neural Marionette) or "position" (the VRNN baseline)
  int clip_len = 20;                    // T of stage 2
  int cond_len = 5;                     // T_cond (generation's default, recorded with the run)
  int sample_rate = 1;
  int batch = 16;                       // clips per step
  long long steps = 2000;
  double lr = 4e-4;                     // constant (spec 6.2: stage 2 has no decay)
  long long checkpoint_every = 250;
  long long stop_after = 0;             // > 0: stop (with a checkpoint) at this step, as if the run were killed
  std::uint64_t seed = 0;
  bool quiet = false;
  bool cache_keypoints = true;          // keep each (sequence, crop)'s detector keypoints (not part of the identity)
  // The skeleton FK runs along: "run", the stage-1 run's (skeleton_of: its tree.json, the motion tree, since
  // session 36; spec 4's for a run without one), or "affinity", spec 4's from the learned affinity (the paper's).
  // Stored in the options only when "affinity", so that runs of before session 36 keep their identity.
  std::string tree = "run";

  static model::VrnnConfig auto_k() {
    model::VrnnConfig c;
    c.keypoints = 0;
    return c;
  }
  void validate() const {
    vrnn.validate();
    MARIONETTE_CHECK(decoder == "rotation_fk" || decoder == "position", "stage 2: decoder must be rotation_fk or position, got '",
                     decoder, "'");
    MARIONETTE_CHECK(clip_len >= 2, "stage 2: clip_len ", clip_len, " must be >= 2");
    MARIONETTE_CHECK(cond_len >= 1 && cond_len <= clip_len, "stage 2: cond_len ", cond_len, " must be in [1, clip_len = ",
                     clip_len, "]");
    MARIONETTE_CHECK(sample_rate >= 1 && batch >= 1 && steps >= 1 && checkpoint_every >= 1,
                     "stage 2: sample_rate, batch, steps and checkpoint_every must be >= 1");
    MARIONETTE_CHECK(lr > 0 && std::isfinite(lr), "stage 2: lr ", lr, " must be positive");
    MARIONETTE_CHECK(tree == "run" || tree == "affinity", "stage 2: tree must be run or affinity, got '", tree, "'");
  }
  json to_json() const {
    json j = {{"stage", 2},
            {"vrnn",
             {{"keypoints", vrnn.keypoints},
              {"hidden", vrnn.hidden},
              {"latent", vrnn.latent},
              {"mlp", vrnn.mlp},
              {"posterior_samples", vrnn.posterior_samples},
              {"kl_weight", vrnn.kl_weight}}},
            {"decoder", decoder},
            {"clip_len", clip_len},
            {"cond_len", cond_len},
            {"sample_rate", sample_rate},
            {"batch", batch},
            {"steps", steps},
            {"lr", lr},
            {"seed", seed}};
    if (tree != "run") j["tree"] = tree;
    return j;
  }
  static Stage2Options from_json(const json& j, const std::string& who) {
    try {
      Stage2Options o;
      const json& v = j.at("vrnn");
      o.vrnn.keypoints = v.at("keypoints");
      o.vrnn.hidden = v.at("hidden");
      o.vrnn.latent = v.at("latent");
      o.vrnn.mlp = v.at("mlp");
      o.vrnn.posterior_samples = v.at("posterior_samples");
      o.vrnn.kl_weight = v.at("kl_weight");
      o.decoder = j.at("decoder");
      o.clip_len = j.at("clip_len");
      o.cond_len = j.at("cond_len");
      o.sample_rate = j.at("sample_rate");
      o.batch = j.at("batch");
      o.steps = j.at("steps");
      o.lr = j.at("lr");
      o.seed = j.at("seed");
      o.tree = j.value("tree", std::string("run"));
      o.validate();
      return o;
    } catch (const json::exception& e) {
      fail(who, ": bad stage-2 options: ", e.what());
    }
  }
};

inline json skeleton_to_json(const Skeleton& s) {
  return {{"root", s.root}, {"parents", s.parents}, {"order", s.order}, {"names", s.names}};
}
inline Skeleton skeleton_from_json(const json& j, const std::string& who) {
  Skeleton s;
  try {
    s.root = j.at("root");
    s.parents = j.at("parents").get<std::vector<int>>();
    s.order = j.at("order").get<std::vector<int>>();
    s.names = j.at("names").get<std::vector<std::string>>();
  } catch (const json::exception& e) {
    fail(who, ": bad skeleton: ", e.what());
  }
  check_skeleton(s, who);
  return s;
}

// A trained (or freshly built) dynamics module with what it needs to run on its own: its options, the
// skeleton FK runs along, and which detector produced its training keypoints.
struct DynamicsModel {
  Stage2Options options;
  Skeleton skeleton;
  json stage1;  // {"checkpoint": path, "fingerprint": hex} or null
  std::unique_ptr<model::Vrnn<float, model::RotationFkDecoder>> fk;      // decoder == "rotation_fk"
  std::unique_ptr<model::Vrnn<float, model::PositionDecoder>> position;  // decoder == "position"

  DynamicsModel(const Stage2Options& o, const Skeleton& s, Rng& rng) : options(o), skeleton(s) {
    o.validate();
    MARIONETTE_CHECK(s.size() == o.vrnn.keypoints, "DynamicsModel: the skeleton has ", s.size(),
                     " joints but the options ask for K = ", o.vrnn.keypoints, " keypoints");
    if (o.decoder == "rotation_fk") fk = std::make_unique<model::Vrnn<float, model::RotationFkDecoder>>(rng, o.vrnn, s);
    else position = std::make_unique<model::Vrnn<float, model::PositionDecoder>>(rng, o.vrnn, s);
  }
  nn::Module<float>& module() { return fk ? static_cast<nn::Module<float>&>(*fk) : *position; }
  const nn::Module<float>& module() const { return fk ? static_cast<const nn::Module<float>&>(*fk) : *position; }
  int keypoints() const { return options.vrnn.keypoints; }
  const Tensor<float>& offset_param() const { return fk ? fk->offset_param : position->offset_param; }
  // f(vrnn) with the concrete Vrnn type; both branches must return the same type.
  template <class F>
  decltype(auto) visit(F&& f) const {
    if (fk) return f(*fk);
    return f(*position);
  }
  std::string stage1_checkpoint() const {
    return stage1.is_object() ? stage1.value("checkpoint", std::string()) : std::string();
  }
};

struct Stage2Result {
  long long steps_done = 0;
  long long resumed_from = 0;  // 0 = fresh run
  double first_loss = 0;       // loss of the first step of this call
  double last_loss = 0, last_recon = 0, last_kl = 0;
  std::vector<double> losses;  // every step of this call
  double seconds = 0;
  std::string checkpoint;
  Skeleton skeleton;
};

namespace detail {
constexpr std::uint64_t kStage2InitSalt = 0x57a6e2;       // init: Rng(mix(mix(seed, salt), 0))
constexpr std::uint64_t kStage2NoiseSalt = 0x5eedf00d;    // posterior noise of step s: Rng(mix(mix(seed, salt), s))

// FNV-1a over the bytes of every parameter and buffer, in order: identifies a stage-1 model's weights.
inline std::string weights_fingerprint(const nn::Module<float>& m) {
  std::uint64_t h = 1469598103934665603ull;
  auto eat = [&](const Tensor<float>& t) {
    const unsigned char* p = reinterpret_cast<const unsigned char*>(t.data());
    for (std::size_t i = 0, n = std::size_t(t.numel()) * sizeof(float); i < n; ++i) h = (h ^ p[i]) * 1099511628211ull;
  };
  for (const auto& [n, v] : m.named_parameters()) eat(v.value());
  for (const auto& [n, t] : m.named_buffers()) eat(t);
  char buf[20];
  std::snprintf(buf, sizeof buf, "%016llx", static_cast<unsigned long long>(h));
  return buf;
}

// What a checkpoint file is, from its config text: 1, 2, or 0 (not a marionette run checkpoint).
inline int stage_of_config(const std::string& cfg_text) {
  json f = json::parse(cfg_text, nullptr, false);
  if (f.is_discarded() || !f.is_object() || !f.contains("options") || !f["options"].is_object()) return 0;
  return f["options"].value("stage", 0);
}

// The stored identity of a stage-2 run: options (steps excluded: a run may be extended), skeleton, stage 1.
inline std::string stage2_identity(const Stage2Options& o, const Skeleton& s, const json& stage1) {
  json j = o.to_json();
  j.erase("steps");
  j["skeleton"] = skeleton_to_json(s);
  j["stage1_fingerprint"] = stage1.is_object() ? stage1.value("fingerprint", std::string()) : std::string();
  return j.dump();
}

// (T, K, 4) keypoints of global sample i, in the linspace frame.
using ClipSource = std::function<Tensor<float>(long long sample)>;

template <class D>
Stage2Result run_stage2(model::Vrnn<float, D>& vrnn, DynamicsModel& dm, const ClipSource& clip_of,
                        const Stage2Options& opt, const std::string& run_dir) {
  std::filesystem::create_directories(run_dir);
  const std::string ckpt = checkpoint_path(run_dir);
  const std::string identity = stage2_identity(opt, dm.skeleton, dm.stage1);
  optim::Adam<float> adam(vrnn.parameters(), optim::AdamOptions{opt.lr});
  io::CheckpointExtras extras;
  long long step = 0;
  Stage2Result res;
  res.skeleton = dm.skeleton;
  if (std::filesystem::exists(ckpt)) {
    io::LoadOptions lo;
    lo.check_config = [&](const std::string& file_cfg) -> std::string {
      const int st = stage_of_config(file_cfg);
      if (st == 1) return "it is a stage-1 (skeleton) checkpoint, not a stage-2 (dynamics) run; use another --out";
      if (st != 2) return "not a stage-2 (dynamics) run checkpoint";
      json f = json::parse(file_cfg);
      if (f.value("identity", std::string()) != identity)
        return "it was trained with different options, skeleton or detector (" + f.value("identity", std::string()) +
               "); use another --out";
      return "";
    };
    io::load_checkpoint(ckpt, vrnn, &adam, &extras, lo);
    step = extras.get_pod<long long>("step");
    res.resumed_from = step;
  }
  auto save = [&](long long s) {
    extras.set_pod("step", s);
    json cfg = {{"identity", identity}, {"options", opt.to_json()}, {"skeleton", skeleton_to_json(dm.skeleton)},
                {"stage1", dm.stage1}, {"step", s}};
    io::save_checkpoint(ckpt, vrnn, cfg.dump(), &adam, &extras);
  };

  const index_t T = opt.clip_len, B = opt.batch, K = vrnn.keypoints();
  Progress progress("train-dynamics", opt.steps, step, opt.quiet);
  const auto t0 = std::chrono::steady_clock::now();
  const long long stop = opt.stop_after > 0 ? std::min(opt.stop_after, opt.steps) : opt.steps;
  while (step < stop) {
    Tensor<float> kp({B, T, K, 4});
    for (index_t b = 0; b < B; ++b) {
      Tensor<float> c = clip_of(step * B + b);
      MARIONETTE_ASSERT(c.shape() == Shape({T, K, 4}));
      std::copy(c.begin(), c.end(), kp.data() + b * T * K * 4);
    }
    Rng noise(mix(mix(opt.seed, kStage2NoiseSalt), std::uint64_t(step)));
    model::VrnnEncoding<float> e = vrnn.encode(kp, noise);
    const double total = e.loss.item();
    if (!std::isfinite(total)) {
      char terms[96];
      std::snprintf(terms, sizeof terms, "recon %g, kl %g", e.recon.item(), e.kl.item());
      fail("train-dynamics: the loss is ", total, " (", terms, ") at step ", step + 1, "; stopped. ",
           std::filesystem::exists(ckpt) ? "The last good checkpoint " + ckpt + " is kept."
                                         : std::string("No checkpoint had been written yet."));
    }
    vrnn.zero_grad();
    e.loss.backward();
    adam.step();
    ++step;
    if (res.losses.empty()) res.first_loss = total;
    res.losses.push_back(total);
    res.last_loss = total;
    res.last_recon = e.recon.item();
    res.last_kl = e.kl.item();
    char text[128];
    std::snprintf(text, sizeof text, "loss %.5f recon %.5f kl %.4f", total, res.last_recon, res.last_kl);
    progress.update(step, text);
    if (step % opt.checkpoint_every == 0 || step == stop) save(step);
  }
  res.steps_done = step;
  res.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  res.checkpoint = ckpt;
  return res;
}

inline void refuse_stage1_folder(const std::string& run_dir, const char* who) {
  const std::string ckpt = checkpoint_path(run_dir);
  if (!std::filesystem::exists(ckpt)) return;
  const int st = stage_of_config(io::read_checkpoint_info(ckpt).config);
  MARIONETTE_CHECK(st != 1, who, ": ", ckpt, " is a stage-1 (skeleton) checkpoint; the dynamics need their own run folder",
                   " (use another --out)");
}

inline Stage2Result train_with_source(DynamicsModel& dm, const ClipSource& src, const Stage2Options& opt,
                                      const std::string& run_dir) {
  if (dm.fk) return run_stage2(*dm.fk, dm, src, opt, run_dir);
  return run_stage2(*dm.position, dm, src, opt, run_dir);
}
}  // namespace detail

// ---- keypoints of clips through the frozen detector ---------------------------------------------------

// A clip's detections in the network's linspace frame and the normalization that maps them back.
struct DetectedClip {
  Tensor<float> keypoints;  // (T, K, 4): x, y, z in the clip's linspace frame, intensity
  ClipNormalization norm;
  int grid = 0;
  std::vector<int> frames;
};

// The whole list of frames is one clip: normalized together (spec 1.4), detected in one forward (the
// context branch sees their temporal mean), as the authors' stage 2 and demo scripts do.
inline DetectedClip detect_clip(const SkeletonModel<float>& m, const Sequence& seq, const std::vector<int>& frames) {
  MARIONETTE_CHECK(!frames.empty(), "detect_clip: no frames");
  const int G = m.cfg.grid, K = m.cfg.keypoints, T = int(frames.size());
  PreparedClip c = prepare_clip(seq, frames, G);
  NoGrad ng;
  Var<float> v(c.vox.reshape(std::vector<index_t>{1, T, 1, G, G, G}));
  model::DetectorOutput<float> out = m.detector.forward(v, false);
  DetectedClip d;
  d.keypoints = out.keypoints.value().reshape(std::vector<index_t>{T, K, 4}).clone();
  d.norm = c.norm;
  d.grid = G;
  d.frames = frames;
  return d;
}

// (..., 4) keypoints in a clip's linspace frame -> the input's coordinates (intensity unchanged).
inline Tensor<float> keypoints_to_input(const Tensor<float>& kp, const ClipNormalization& norm, int G) {
  MARIONETTE_CHECK(kp.defined() && kp.rank() >= 1 && kp.dim(-1) == 4, "keypoints_to_input: expected (..., 4), got ",
                   kp.defined() ? kp.shape().to_string() : std::string("undefined"));
  Tensor<float> out(kp.shape());
  for (index_t i = 0; i < kp.numel(); i += 4) {
    Eigen::Vector3d q(linspace_to_normalized(kp[i], G), linspace_to_normalized(kp[i + 1], G),
                      linspace_to_normalized(kp[i + 2], G));
    const Eigen::Vector3d p = norm.from_normalized(q);
    for (int c = 0; c < 3; ++c) out[i + c] = float(p[c]);
    out[i + 3] = kp[i + 3];
  }
  return out;
}

// ---- training --------------------------------------------------------------------------------------

// Stage 2 on sequences, with the frozen stage-1 model in `stage1_run` (a run folder or checkpoint).
inline Stage2Result train_stage2(const std::vector<Sequence>& data, const std::string& stage1_run, Stage2Options opt,
                                 const std::string& run_dir) {
  MARIONETTE_CHECK(!data.empty(), "train_stage2: no training sequences");
  for (const Sequence& s : data) validate_sequence(s, 1);
  detail::refuse_stage1_folder(run_dir, "train_stage2");
  std::shared_ptr<SkeletonModel<float>> det = load_skeleton_model(stage1_run);
  std::string ckpt1 = stage1_run;
  if (std::filesystem::is_directory(stage1_run)) ckpt1 = detail::checkpoint_path(stage1_run);
  MARIONETTE_CHECK(std::filesystem::absolute(ckpt1) != std::filesystem::absolute(detail::checkpoint_path(run_dir)),
                   "train_stage2: the stage-2 run folder is the stage-1 run folder (", run_dir, "); use another --out");
  const int K = det->cfg.keypoints;
  MARIONETTE_CHECK(opt.vrnn.keypoints == 0 || opt.vrnn.keypoints == K, "train_stage2: the options ask for K = ",
                   opt.vrnn.keypoints, " but the stage-1 detector has K = ", K);
  opt.vrnn.keypoints = K;
  opt.validate();
  const Skeleton sk = opt.tree == "affinity" ? affinity_skeleton(*det) : skeleton_of(*det);
  Rng init_rng(detail::mix(detail::mix(opt.seed, detail::kStage2InitSalt), 0));
  DynamicsModel dm(opt, sk, init_rng);
  dm.stage1 = {{"checkpoint", std::filesystem::absolute(ckpt1).lexically_normal().string()},
               {"fingerprint", detail::weights_fingerprint(*det)}};
  const int nseq = int(data.size());
  auto cache = std::make_shared<std::map<std::pair<int, std::vector<int>>, Tensor<float>>>();
  detail::ClipSource src = [&, det, cache, nseq](long long i) {
    const int si = detail::sequence_of_sample(i, nseq, opt.seed);
    const Sequence& s = data[std::size_t(si)];
    Rng crop_rng(detail::mix(opt.seed, std::uint64_t(i) * 2 + 2));
    std::vector<int> frames = crop_indices(int(s.frames.size()), opt.clip_len, opt.sample_rate, crop_rng);
    auto key = std::make_pair(si, frames);
    if (opt.cache_keypoints) {
      auto it = cache->find(key);
      if (it != cache->end()) return it->second;
    }
    Tensor<float> kp = detect_clip(*det, s, frames).keypoints;
    if (opt.cache_keypoints) (*cache)[key] = kp;
    return kp;
  };
  return detail::train_with_source(dm, src, opt, run_dir);
}

// Stage 2 on given keypoint tracks (L_i, K, 4) in the linspace frame ([-1, 1]) with a given skeleton: for
// keypoints from elsewhere (another detector, motion capture, tests). Clips are crops as above.
inline Stage2Result train_stage2_on_keypoints(const std::vector<Tensor<float>>& tracks, const Skeleton& skeleton,
                                              Stage2Options opt, const std::string& run_dir) {
  MARIONETTE_CHECK(!tracks.empty(), "train_stage2_on_keypoints: no keypoint tracks");
  check_skeleton(skeleton, "train_stage2_on_keypoints");
  const int K = skeleton.size();
  for (std::size_t i = 0; i < tracks.size(); ++i) {
    const Tensor<float>& t = tracks[i];
    MARIONETTE_CHECK(t.defined() && t.rank() == 3 && t.dim(2) == 4 && t.dim(0) >= 1, "train_stage2_on_keypoints: track ", i,
                     " must be (L, K, 4), got ", t.defined() ? t.shape().to_string() : std::string("undefined"));
    MARIONETTE_CHECK(t.dim(1) == K, "train_stage2_on_keypoints: track ", i, " has K = ", t.dim(1), " keypoints but the skeleton has ",
                     K, " joints");
    for (float v : t) MARIONETTE_CHECK(std::isfinite(v), "train_stage2_on_keypoints: track ", i, " has a non-finite value");
  }
  MARIONETTE_CHECK(opt.vrnn.keypoints == 0 || opt.vrnn.keypoints == K,
                   "train_stage2_on_keypoints: the options ask for K = ", opt.vrnn.keypoints, " but the tracks have K = ", K);
  opt.vrnn.keypoints = K;
  opt.validate();
  detail::refuse_stage1_folder(run_dir, "train_stage2_on_keypoints");
  Rng init_rng(detail::mix(detail::mix(opt.seed, detail::kStage2InitSalt), 0));
  DynamicsModel dm(opt, skeleton, init_rng);
  dm.stage1 = nullptr;
  const int n = int(tracks.size());
  detail::ClipSource src = [&, n](long long i) {
    const Tensor<float>& t = tracks[std::size_t(detail::sequence_of_sample(i, n, opt.seed))];
    Rng crop_rng(detail::mix(opt.seed, std::uint64_t(i) * 2 + 2));
    const std::vector<int> frames = crop_indices(int(t.dim(0)), opt.clip_len, opt.sample_rate, crop_rng);
    Tensor<float> c({index_t(frames.size()), index_t(K), 4});
    for (std::size_t f = 0; f < frames.size(); ++f)
      std::copy_n(t.data() + index_t(frames[f]) * K * 4, K * 4, c.data() + index_t(f) * K * 4);
    return c;
  };
  return detail::train_with_source(dm, src, opt, run_dir);
}

// ---- loading ---------------------------------------------------------------------------------------

inline std::unique_ptr<DynamicsModel> load_dynamics_model(const std::string& run_or_ckpt) {
  std::string ckpt = run_or_ckpt;
  if (std::filesystem::is_directory(run_or_ckpt)) ckpt = detail::checkpoint_path(run_or_ckpt);
  MARIONETTE_CHECK(std::filesystem::exists(ckpt), "load_dynamics_model: ", ckpt, ": no such checkpoint");
  io::CheckpointInfo info = io::read_checkpoint_info(ckpt);
  const int st = detail::stage_of_config(info.config);
  MARIONETTE_CHECK(st != 1, "load_dynamics_model: ", ckpt, " is a stage-1 (skeleton) checkpoint, not a stage-2 (dynamics) one;",
                   " train the dynamics on it first (train_stage2 / train-dynamics)");
  MARIONETTE_CHECK(st == 2, "load_dynamics_model: ", ckpt, ": not a stage-2 (dynamics) checkpoint");
  json cfg = json::parse(info.config);
  Stage2Options o = Stage2Options::from_json(cfg.at("options"), ckpt);
  Skeleton s = skeleton_from_json(cfg.at("skeleton"), ckpt);
  Rng rng(0);
  auto dm = std::make_unique<DynamicsModel>(o, s, rng);
  dm->stage1 = cfg.value("stage1", json());
  io::load_checkpoint(ckpt, dm->module(), nullptr, nullptr, io::LoadOptions{});
  return dm;
}

// The stage-1 model a dynamics model was trained on (from the path stored in its checkpoint), checked
// against the stored fingerprint.
inline std::unique_ptr<SkeletonModel<float>> load_detector_of(const DynamicsModel& dm) {
  const std::string p = dm.stage1_checkpoint();
  MARIONETTE_CHECK(!p.empty(), "load_detector_of: this dynamics model was trained on given keypoint tracks, not through a",
                   " stage-1 detector; pass a stage-1 model explicitly");
  auto m = load_skeleton_model(p);
  MARIONETTE_CHECK(detail::weights_fingerprint(*m) == dm.stage1.value("fingerprint", std::string()), "load_detector_of: ", p,
                   " no longer holds the weights the dynamics were trained on (it was retrained or replaced)");
  return m;
}

namespace detail {
inline void check_pair(const DynamicsModel& dm, const SkeletonModel<float>& det, const char* who) {
  MARIONETTE_CHECK(det.cfg.keypoints == dm.keypoints(), who, ": the dynamics model has K = ", dm.keypoints(),
                   " keypoints but the stage-1 model has K = ", det.cfg.keypoints);
  if (dm.stage1.is_object())
    MARIONETTE_CHECK(weights_fingerprint(det) == dm.stage1.value("fingerprint", std::string()), who,
                     ": the stage-1 model is not the one the dynamics were trained on (weights fingerprint ",
                     weights_fingerprint(det), ", expected ", dm.stage1.value("fingerprint", std::string()), ")");
}
// Frames start, start + sr, ... (n of them) of a length-L sequence, padded with the last frame.
inline std::vector<int> clip_frames(int L, int start, int n, int sr, const char* who) {
  MARIONETTE_CHECK(start >= 0 && start < L, who, ": start frame ", start, " is out of range for a sequence of ", L, " frames");
  MARIONETTE_CHECK(n >= 1 && sr >= 1, who, ": ", n, " frames at sample rate ", sr);
  std::vector<int> f;
  for (int i = 0; i < n; ++i) f.push_back(std::min(start + i * sr, L - 1));
  return f;
}
}  // namespace detail

// ---- generation and interpolation on sequences -------------------------------------------------------

struct MotionGeneration {
  Generation<float> net;    // everything in the conditioning clip's linspace frame (generate.hpp)
  Tensor<float> cond;       // (T_cond, K, 4) the detections, input coordinates
  Tensor<float> gen;        // (M, T_gen, K, 4) generated keypoints, input coordinates
  Tensor<float> full;       // (M, T_cond + T_gen, K, 4): cond then gen, as vis_generation.py decodes them
  DetectedClip clip;        // the conditioning clip (frames, normalization)
};

// Generation from frames start, start + sample_rate, ... (o.cond_frames of them) of `seq`: they are
// normalized and detected as one clip (spec 7: the detector sees the conditioning frames only).
inline MotionGeneration generate_motion(const DynamicsModel& dm, const SkeletonModel<float>& det, const Sequence& seq,
                                        const GenerateOptions& o = {}, int start = 0, int sample_rate = 1) {
  o.validate();
  detail::check_pair(dm, det, "generate_motion");
  validate_sequence(seq, 1);
  MotionGeneration r;
  r.clip = detect_clip(det, seq, detail::clip_frames(int(seq.frames.size()), start, o.cond_frames, sample_rate, "generate_motion"));
  r.net = dm.visit([&](const auto& m) { return generate(m, r.clip.keypoints, o); });
  r.cond = keypoints_to_input(r.clip.keypoints, r.clip.norm, r.clip.grid);
  r.gen = keypoints_to_input(r.net.gen, r.clip.norm, r.clip.grid);
  const index_t M = r.gen.dim(0), Tc = r.cond.dim(0), Tg = r.gen.dim(1), X = 4 * index_t(dm.keypoints());
  r.full = Tensor<float>({M, Tc + Tg, index_t(dm.keypoints()), 4});
  for (index_t i = 0; i < M; ++i) {
    std::copy_n(r.cond.data(), Tc * X, r.full.data() + i * (Tc + Tg) * X);
    std::copy_n(r.gen.data() + i * Tg * X, Tg * X, r.full.data() + (i * (Tc + Tg) + Tc) * X);
  }
  return r;
}

struct MotionInterpolation {
  Interpolation<float> net;  // the model's result in the clip's linspace frame (keyframes, choices)
  Tensor<float> detected;    // (L, K, 4) the detections of every frame, input coordinates (ground truth)
  Tensor<float> model;       // (L, K, 4) the dynamics model's interpolation, input coordinates
  Tensor<float> lerp;        // (L, K, 4) Lerp baseline
  Tensor<float> slerp;       // (L, K, 4) Slerp baseline (local rotations of the model's skeleton)
  DetectedClip clip;
};

// Interpolation over `frames` frames start, start + sample_rate, ... (spec 7: 21 frames, keyframes at
// 0, 10, 20, 10000 trajectories), detected and normalized as one clip. The baselines see the keyframes only.
inline MotionInterpolation interpolate_motion(const DynamicsModel& dm, const SkeletonModel<float>& det, const Sequence& seq,
                                              const InterpolateOptions& o = {}, int start = 0, int frames = 21,
                                              int sample_rate = 1) {
  detail::check_pair(dm, det, "interpolate_motion");
  validate_sequence(seq, 1);
  resolve_keyframes(frames, o);  // bad keyframes fail before the detector runs
  MotionInterpolation r;
  r.clip = detect_clip(det, seq, detail::clip_frames(int(seq.frames.size()), start, frames, sample_rate, "interpolate_motion"));
  r.net = dm.visit([&](const auto& m) { return interpolate(m, r.clip.keypoints, o); });
  const int G = r.clip.grid;
  r.detected = keypoints_to_input(r.clip.keypoints, r.clip.norm, G);
  r.model = keypoints_to_input(r.net.keypoints, r.clip.norm, G);
  r.lerp = keypoints_to_input(lerp_interpolate(r.clip.keypoints, r.net.keyframes), r.clip.norm, G);
  r.slerp = keypoints_to_input(slerp_interpolate(r.clip.keypoints, r.net.keyframes, dm.skeleton, dm.offset_param()),
                               r.clip.norm, G);
  return r;
}

}  // namespace marionette::pipeline
