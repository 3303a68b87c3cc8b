// Stage-2 pipeline: a tiny run learns a periodic 3-joint pendulum (the loss drops, generation continues
// the swing), resume == uninterrupted run, NaN guard, the stage-1/stage-2 checkpoint guards, the
// detector path end to end, interpolation (keyframes, intensities, choices) and the Lerp/Slerp baselines.
#include <marionette/pipeline/stage2.hpp>

#include <unistd.h>

#include <limits>

#include "stage1_testing.hpp"
#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
constexpr double kExactFloat = 0.0;         // copies of detections
constexpr double kArcFloat = 1e-5;          // slerp of rotations about one axis, float output
constexpr double kLossDropFactor = 0.25;    // the pendulum's loss must fall below a quarter of its start
constexpr double kPendulumGenError = 0.1;   // mean joint error of generated frames (swing amplitude ~0.5)
constexpr double kHoldFactor = 0.4;         // ... and well below holding the last frame (error ~0.28)
constexpr double kInBoxSlack = 0.05;        // detections lie in the clip's grid cube (input units, edge ~1.2)

Skeleton chain3() {
  Skeleton s;
  s.root = 0;
  s.parents = {-1, 0, 1};
  s.order = {0, 1, 2};
  s.names = {"pivot", "elbow", "tip"};
  return s;
}

// A double pendulum swinging in the xy plane with period P frames, hanging from (0, 0.5, 0.1).
Tensor<float> pendulum(int L, double P = 12, double phase = 0) {
  Tensor<float> t({L, 3, 4});
  for (int f = 0; f < L; ++f) {
    const double w = 2 * M_PI * (f + phase) / P;
    const double a1 = 0.7 * std::sin(w), a2 = a1 + 0.6 * std::sin(w + 1.0);
    const double p[3][3] = {{0, 0.5, 0.1},
                            {0.45 * std::sin(a1), 0.5 - 0.45 * std::cos(a1), 0.1},
                            {0.45 * std::sin(a1) + 0.35 * std::sin(a2), 0.5 - 0.45 * std::cos(a1) - 0.35 * std::cos(a2), 0.1}};
    const float alpha[3] = {1.0f, 0.8f, 0.6f};
    for (int k = 0; k < 3; ++k) {
      for (int c = 0; c < 3; ++c) t[(f * 3 + k) * 4 + c] = float(p[k][c]);
      t[(f * 3 + k) * 4 + 3] = alpha[k];
    }
  }
  return t;
}

pipeline::Stage2Options pendulum_options() {
  pipeline::Stage2Options o;
  o.vrnn.hidden = 32;
  o.vrnn.latent = 8;
  o.vrnn.mlp = 32;
  o.clip_len = 20;
  o.batch = 8;
  o.steps = 1000;
  o.lr = 3e-3;
  o.checkpoint_every = 1000;
  o.quiet = true;
  o.seed = 1;
  return o;
}

// Mean joint distance between (T, K, 4) a and b over frames [0, T).
double mean_joint_error(const float* a, const float* b, index_t T, index_t K) {
  double acc = 0;
  for (index_t i = 0; i < T * K; ++i) {
    const double dx = a[4 * i] - b[4 * i], dy = a[4 * i + 1] - b[4 * i + 1], dz = a[4 * i + 2] - b[4 * i + 2];
    acc += std::sqrt(dx * dx + dy * dy + dz * dz);
  }
  return acc / double(T * K);
}

// One pendulum run shared by the pendulum, guard and interpolation tests (trained once per process, removed at exit).
struct SharedPendulumRun {
  std::string dir = temp_dir("s2_shared_pendulum");
  pipeline::Stage2Result result;
  std::unique_ptr<pipeline::DynamicsModel> dm;
  SharedPendulumRun() {
    result = pipeline::train_stage2_on_keypoints({pendulum(96)}, chain3(), pendulum_options(), dir);
    dm = pipeline::load_dynamics_model(dir);
  }
  ~SharedPendulumRun() { std::filesystem::remove_all(dir); }
};
const SharedPendulumRun& pendulum_run() {
  static SharedPendulumRun run;
  return run;
}
const pipeline::DynamicsModel& pendulum_model() { return *pendulum_run().dm; }
}  // namespace

TEST_CASE("train_stage2_on_keypoints: a tiny run learns a pendulum; generation continues the swing") {
  const Tensor<float> track = pendulum(96);
  const pipeline::Stage2Result& r = pendulum_run().result;
  REQUIRE(r.steps_done == pendulum_options().steps);
  double tail = 0;
  for (std::size_t i = r.losses.size() - 20; i < r.losses.size(); ++i) tail += r.losses[i] / 20;
  INFO("first loss " << r.first_loss << ", mean of the last 20 " << tail);
  CHECK(tail < kLossDropFactor * r.first_loss);

  const pipeline::DynamicsModel* dm = &pendulum_model();
  REQUIRE(dm->fk);
  CHECK(dm->stage1.is_null());
  // Condition on 5 frames at several phases; the 15 generated frames must follow the true swing. The
  // prior is stochastic (and weakly trained at KL weight 0.003), so the error is averaged over 8 sampled
  // continuations at each of 5 phases and compared with holding the last frame still.
  pipeline::GenerateOptions g;
  g.gen_frames = 15;
  g.trajectories = 8;
  double mean = 0, hold = 0;
  const std::vector<int> starts = {3, 20, 41, 58, 70};
  for (int start : starts) {
    Tensor<float> cond({5, 3, 4});
    std::copy_n(track.data() + start * 12, 5 * 12, cond.data());
    auto gen = pipeline::generate(*dm->fk, cond, g);
    for (index_t m = 0; m < 8; ++m)
      mean += mean_joint_error(gen.gen.data() + m * 15 * 12, track.data() + (start + 5) * 12, 15, 3) / (8.0 * starts.size());
    Tensor<float> held({15, 3, 4});
    for (int t = 0; t < 15; ++t) std::copy_n(track.data() + (start + 4) * 12, 12, held.data() + t * 12);
    hold += mean_joint_error(held.data(), track.data() + (start + 5) * 12, 15, 3) / double(starts.size());
  }
  INFO("generated error: mean " << mean << "; hold-last-frame error " << hold);
  CHECK(mean < kPendulumGenError);
  CHECK(mean < kHoldFactor * hold);
}

namespace {
pipeline::Stage1Options tiny_stage1() { return tiny_stage1_options(3, 1); }
pipeline::Stage2Options tiny_stage2() {
  pipeline::Stage2Options o;
  o.vrnn.hidden = 16;
  o.vrnn.latent = 4;
  o.vrnn.mlp = 16;
  o.clip_len = 6;
  o.batch = 1;
  o.steps = 2;
  o.checkpoint_every = 1;
  o.quiet = true;
  return o;
}
}  // namespace

TEST_CASE("train_stage2_on_keypoints: a resumed run equals the uninterrupted one; changed options are refused") {
  const Tensor<float> track = pendulum(40);
  auto o = pendulum_options();
  o.steps = 6;
  o.checkpoint_every = 2;
  o.decoder = "position";  // the baseline trains through the same loop
  const std::string a = temp_dir("s2_full"), b = temp_dir("s2_resumed");
  auto ra = pipeline::train_stage2_on_keypoints({track}, chain3(), o, a);
  auto o2 = o;
  o2.stop_after = 3;
  CHECK(pipeline::train_stage2_on_keypoints({track}, chain3(), o2, b).steps_done == 3);
  auto rb = pipeline::train_stage2_on_keypoints({track}, chain3(), o, b);
  CHECK(rb.resumed_from == 3);
  CHECK(rb.steps_done == 6);
  CHECK(ra.last_loss == rb.last_loss);
  auto ma = pipeline::load_dynamics_model(a), mb = pipeline::load_dynamics_model(b);
  REQUIRE(ma->position);
  auto pa = ma->module().named_parameters(), pb = mb->module().named_parameters();
  REQUIRE(pa.size() == pb.size());
  double worst = 0;
  for (std::size_t i = 0; i < pa.size(); ++i) worst = std::max(worst, max_abs_diff(pa[i].second.value(), pb[i].second.value()));
  CHECK(worst == 0.0);
  // The frozen offset directions are a buffer: saved, reloaded, identical, and untouched by training.
  CHECK(max_abs_diff(ma->offset_param(), mb->offset_param()) == 0.0);
  auto o3 = o;
  o3.seed = 4;
  CHECK(error_message([&] { pipeline::train_stage2_on_keypoints({track}, chain3(), o3, a); }).find("different options") !=
        std::string::npos);
  auto o4 = o;
  o4.vrnn.keypoints = 5;
  CHECK(error_message([&] { pipeline::train_stage2_on_keypoints({track}, chain3(), o4, temp_dir("s2_k5")); })
            .find("ask for K = 5 but the tracks have K = 3") != std::string::npos);
  CHECK(error_message([&] { pipeline::train_stage2_on_keypoints({pendulum(30), Tensor<float>::zeros({9, 4, 4})}, chain3(), o, temp_dir("s2_k4")); })
            .find("track 1 has K = 4 keypoints but the skeleton has 3 joints") != std::string::npos);
  std::filesystem::remove_all(a);
  std::filesystem::remove_all(b);
}

TEST_CASE("train_stage2: a NaN loss stops the run and keeps the last good checkpoint") {
  const Tensor<float> track = pendulum(40);
  auto o = pendulum_options();
  o.steps = 4;
  o.stop_after = 2;
  const std::string d = temp_dir("s2_nan");
  pipeline::train_stage2_on_keypoints({track}, chain3(), o, d);
  {
    const std::string ck = d + "/checkpoint.ckpt";
    auto dm = pipeline::load_dynamics_model(d);
    optim::Adam<float> adam(dm->module().parameters(), optim::AdamOptions{o.lr});
    io::CheckpointExtras ex;
    io::CheckpointInfo info = io::read_checkpoint_info(ck);
    io::load_checkpoint(ck, dm->module(), &adam, &ex, io::LoadOptions{});
    dm->fk->h0.value()[0] = std::numeric_limits<float>::quiet_NaN();
    io::save_checkpoint(ck, dm->module(), info.config, &adam, &ex);
  }
  o.stop_after = 0;
  const auto poisoned = std::filesystem::file_size(d + "/checkpoint.ckpt");
  std::string msg = error_message([&] { pipeline::train_stage2_on_keypoints({track}, chain3(), o, d); });
  INFO(msg);
  CHECK(msg.find("loss is") != std::string::npos);
  CHECK(msg.find("step 3") != std::string::npos);
  CHECK(msg.find("kept") != std::string::npos);
  CHECK(std::filesystem::file_size(d + "/checkpoint.ckpt") == poisoned);
  std::filesystem::remove_all(d);
}

TEST_CASE("stage 2 through a frozen stage-1 detector: train, load, generate, interpolate; stage guards") {
  std::vector<Sequence> data = {swinging_bar(12, 1)};
  const std::string s1 = temp_dir("s2_s1"), s2 = temp_dir("s2_s2");
  auto o1 = tiny_stage1();
  o1.write_tree = true;  // the library's default: stage 2 takes the run's tree
  pipeline::train_stage1(data, o1, s1);
  auto o = tiny_stage2();
  auto r = pipeline::train_stage2(data, s1, o, s2);
  CHECK(r.steps_done == 2);
  CHECK(std::isfinite(r.last_loss));
  CHECK(r.skeleton.size() == 12);  // the panda preset's K

  auto dm = pipeline::load_dynamics_model(s2);
  CHECK(dm->keypoints() == 12);
  CHECK(dm->stage1_checkpoint().find("checkpoint.ckpt") != std::string::npos);
  auto det = pipeline::load_detector_of(*dm);
  // The skeleton stored with the dynamics is the stage-1 run's: its tree.json (session 36), the motion tree.
  REQUIRE(det->tree.has_value());
  const Skeleton sk = pipeline::skeleton_of(*det);
  CHECK(sk.parents == det->tree->parents);
  CHECK(sk.parents == dm->skeleton.parents);
  CHECK(sk.order == dm->skeleton.order);
  CHECK_FALSE(dm->options.to_json().contains("tree"));  // the default is not stored: older runs keep their identity
  {  // Stage2Options::tree = "affinity": spec 4's, from the learned affinity, stored with the run's options
    auto oa = o;
    oa.tree = "affinity";
    const std::string s3 = temp_dir("s2_aff");
    const auto ra = pipeline::train_stage2(data, s1, oa, s3);
    CHECK(ra.skeleton.parents == pipeline::affinity_skeleton(*det).parents);
    auto da = pipeline::load_dynamics_model(s3);
    CHECK(da->options.tree == "affinity");
    CHECK(da->skeleton.parents == ra.skeleton.parents);
    oa.tree = "mst";
    CHECK(error_message([&] { pipeline::train_stage2(data, s1, oa, s3 + "_bad"); })
              .find("tree must be run or affinity, got 'mst'") != std::string::npos);
    std::filesystem::remove_all(s3);
  }

  pipeline::GenerateOptions g;
  g.cond_frames = 3;
  g.gen_frames = 4;
  g.trajectories = 2;
  auto gm = pipeline::generate_motion(*dm, *det, data[0], g, 2, 2);
  CHECK(gm.clip.frames == std::vector<int>({2, 4, 6}));
  CHECK(gm.gen.shape() == Shape({2, 4, 12, 4}));
  CHECK(gm.full.shape() == Shape({2, 7, 12, 4}));
  // Conditioning detections come back in metres.
  // Keypoints are expectations over the clip's grid cube, which spans the longest extent (x, ~1.2) on
  // every axis from the clip's min corner: x in [10, 11.2], z in [-3, -1.8].
  for (index_t i = 0; i < 3 * 12; ++i) {
    CHECK(gm.cond[4 * i] > 10 - kInBoxSlack);
    CHECK(gm.cond[4 * i] < 11.2 + kInBoxSlack);
    CHECK(gm.cond[4 * i + 2] > -3 - kInBoxSlack);
    CHECK(gm.cond[4 * i + 2] < -1.8 + kInBoxSlack);
  }
  // And generated frames map through the same normalization: linspace -> input.
  CHECK(max_abs_diff(pipeline::keypoints_to_input(gm.net.gen, gm.clip.norm, gm.clip.grid), gm.gen) == kExactFloat);

  pipeline::InterpolateOptions io_;
  io_.keyframe_every = 5;
  io_.trajectories = 16;
  auto im = pipeline::interpolate_motion(*dm, *det, data[0], io_, 0, 11);
  CHECK(im.net.keyframes == std::vector<int>({0, 5, 10}));
  CHECK(im.model.shape() == Shape({11, 12, 4}));
  for (int t : {0, 5, 10})
    for (index_t k = 0; k < 12; ++k)
      for (int c = 0; c < 3; ++c) {
        const index_t i = (t * 12 + k) * 4 + c;
        CHECK(im.model[i] == im.detected[i]);
        CHECK(im.lerp[i] == im.detected[i]);
        CHECK(im.slerp[i] == im.detected[i]);
      }

  // Guards: the other stage's checkpoint, the same folder for both stages, mismatched models, keyframes.
  CHECK(error_message([&] { pipeline::load_dynamics_model(s1); }).find("is a stage-1 (skeleton) checkpoint, not a stage-2") !=
        std::string::npos);
  CHECK(error_message([&] { pipeline::load_skeleton_model(s2); }).find("not a stage-1 (skeleton) checkpoint") !=
        std::string::npos);
  CHECK(error_message([&] { pipeline::train_stage2(data, s1, o, s1); }).find("stage-1 (skeleton) checkpoint; the dynamics need") !=
        std::string::npos);
  CHECK(error_message([&] { pipeline::train_stage2(data, s2, o, temp_dir("s2_s3")); }).find("not a stage-1 (skeleton) checkpoint") !=
        std::string::npos);
  auto o3 = o;
  o3.vrnn.keypoints = 24;
  CHECK(error_message([&] { pipeline::train_stage2(data, s1, o3, temp_dir("s2_s4")); }).find("K = 24 but the stage-1 detector has K = 12") !=
        std::string::npos);
  const pipeline::DynamicsModel& pend = pendulum_model();
  CHECK(error_message([&] { pipeline::generate_motion(pend, *det, data[0], g); }).find("the dynamics model has K = 3 keypoints but the stage-1 model has K = 12") !=
        std::string::npos);
  auto bad = io_;
  bad.keyframes = {0, 5, 30};
  CHECK(error_message([&] { pipeline::interpolate_motion(*dm, *det, data[0], bad, 0, 11); }).find("keyframe 30 is out of range") !=
        std::string::npos);
  CHECK(error_message([&] { pipeline::generate_motion(*dm, *det, data[0], g, 40); }).find("start frame 40 is out of range") !=
        std::string::npos);
  std::filesystem::remove_all(s1);
  std::filesystem::remove_all(s2);
}

TEST_CASE("interpolate: keyframes are the detections, intensities are frame 0's, in-betweens follow the swing") {
  const pipeline::DynamicsModel& dm = pendulum_model();
  Tensor<float> clip({21, 3, 4});
  const Tensor<float> track = pendulum(96);
  std::copy_n(track.data() + 30 * 12, 21 * 12, clip.data());
  for (index_t t = 0; t < 21; ++t) clip[(t * 3 + 2) * 4 + 3] = 0.6f - 0.01f * float(t);  // intensity changes over time
  pipeline::InterpolateOptions o;
  o.trajectories = 500;
  auto r = pipeline::interpolate(*dm.fk, clip, o);
  REQUIRE(r.keyframes == std::vector<int>({0, 10, 20}));
  CHECK(r.chosen.size() == 3);
  CHECK(r.continued.size() == 3);
  for (std::size_t i = 0; i < 3; ++i) {
    CHECK(r.chosen[i] < 500);
    CHECK(r.continued[i] < 500);
  }
  for (int t : {0, 10, 20})
    for (index_t i = 0; i < 12; ++i)
      if (i % 4 != 3) CHECK(r.keypoints[t * 12 + i] == clip[t * 12 + i]);
  for (index_t t = 0; t < 21; ++t)
    for (index_t k = 0; k < 3; ++k) CHECK(r.keypoints[(t * 3 + k) * 4 + 3] == clip[k * 4 + 3]);
  // The in-betweens: far better than Lerp across 10-frame gaps of a 12-frame swing.
  const Tensor<float> lerp = pipeline::lerp_interpolate(clip, r.keyframes);
  const double e_model = mean_joint_error(r.keypoints.data(), clip.data(), 21, 3);
  const double e_lerp = mean_joint_error(lerp.data(), clip.data(), 21, 3);
  INFO("mean joint error: model " << e_model << ", lerp " << e_lerp);
  CHECK(e_model < kHoldFactor * e_lerp);
  // Seeded: the same result again; another seed, another result.
  CHECK(max_abs_diff(pipeline::interpolate(*dm.fk, clip, o).keypoints, r.keypoints) == 0.0);
  o.seed = 7;
  CHECK(max_abs_diff(pipeline::interpolate(*dm.fk, clip, o).keypoints, r.keypoints) > 0.0);
  // Bad keyframes.
  auto bad = o;
  bad.keyframes = {0, 10, 25};
  CHECK(error_message([&] { pipeline::interpolate(*dm.fk, clip, bad); }).find("keyframe 25 is out of range for a clip of 21") !=
        std::string::npos);
  bad.keyframes = {0, 12, 10, 20};
  CHECK(error_message([&] { pipeline::interpolate(*dm.fk, clip, bad); }).find("increase strictly") != std::string::npos);
  bad.keyframes = {2, 10, 20};
  CHECK(error_message([&] { pipeline::interpolate(*dm.fk, clip, bad); }).find("start at frame 0") != std::string::npos);
  CHECK(error_message([&] { pipeline::interpolate(*dm.fk, Tensor<float>::zeros({21, 4, 4}), o); }).find("(L, 3, 4)") !=
        std::string::npos);
}

TEST_CASE("lerp and slerp baselines: exact keyframes; slerp follows a rotation arc that lerp cuts across") {
  // A rigid 3-joint chain turning about z through the root at 9 degrees per frame; rest directions in
  // the xy plane, so every local rotation is about z and slerp is exact.
  const Skeleton s = chain3();
  const Eigen::Vector3d root(0.1, -0.1, 0.2), b1(0.4, 0.1, 0), b2(0.1, 0.3, 0);
  Tensor<float> clip({11, 3, 4});
  for (int t = 0; t < 11; ++t) {
    const Eigen::Matrix3d R = Eigen::AngleAxisd(M_PI / 20 * t, Eigen::Vector3d::UnitZ()).toRotationMatrix();
    const Eigen::Vector3d p[3] = {root, root + R * b1, root + R * (b1 + b2)};
    for (int k = 0; k < 3; ++k) {
      for (int c = 0; c < 3; ++c) clip[(t * 3 + k) * 4 + c] = float(p[k][c]);
      clip[(t * 3 + k) * 4 + 3] = 0.5f + 0.1f * float(k);
    }
  }
  const Tensor<float> dirs = Tensor<float>::from({3, 3}, {1, 0, 0, 0.3f, -1, 0, -1, 2, 0});
  const std::vector<int> kf = {0, 10};
  const Tensor<float> sl = pipeline::slerp_interpolate(clip, kf, s, dirs), le = pipeline::lerp_interpolate(clip, kf);
  CHECK(max_abs_diff(sl, clip) < kArcFloat);
  CHECK(max_abs_diff(le, clip) > 0.05);  // the chord
  // Lerp's midpoint is the average of the keyframes.
  for (index_t i = 0; i < 12; ++i)
    if (i % 4 != 3) CHECK(le[5 * 12 + i] == doctest::Approx(0.5 * (clip[i] + clip[10 * 12 + i])));
  CHECK(error_message([&] { pipeline::slerp_interpolate(clip, kf, s, Tensor<float>::zeros({4, 3})); }).find("rest directions") !=
        std::string::npos);
  CHECK(error_message([&] { pipeline::lerp_interpolate(clip, {0, 12}); }).find("keyframe 12 is out of range") !=
        std::string::npos);
}
