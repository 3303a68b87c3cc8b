// The GT-supervised variant of stage 1 (paper Table 2, "supervised" row; issue 4): the ground-truth
// joints go through each clip's crop and normalization into the linspace frame exactly as the points do,
// w_vol moves from L_vol to the joint MSE, K < J is refused, and the run resumes deterministically.
#include <marionette/pipeline/stage1.hpp>

#include "stage1_testing.hpp"
#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
// A static block and a bar swinging about its end (metres, off the origin), with three GT joints: the
// block's centre, the bar's pivot and the bar's tip.
struct BarClip {
  Sequence seq;
  GroundTruth gt;
};
BarClip swinging_bar_gt(int frames, std::uint64_t seed) {
  BarClip c;
  c.seq = swinging_bar(frames, seed);  // stage1_testing.hpp's body
  c.seq.source = "swinging_bar_gt";
  c.gt.joints = Tensor<float>({frames, 3, 3});
  c.gt.parents = {-1, 0, 1};
  c.gt.names = {"block", "pivot", "tip"};
  for (int t = 0; t < frames; ++t) {
    const double a = 0.6 * std::sin(0.5 * t);  // the bar's angle in swinging_bar
    const float j[9] = {10.2f, 2.2f, -2.8f, 10.4f, 2.2f, -2.8f, float(10.4 + 0.8 * std::cos(a)), float(2.2 + 0.8 * std::sin(a)),
                        -2.8f};
    std::copy(j, j + 9, c.gt.joints.data() + index_t(t) * 9);
  }
  return c;
}

pipeline::Stage1Options tiny_supervised(const BarClip& c) {
  pipeline::Stage1Options o = tiny_stage1_options(5, 4);
  o.checkpoint_every = 2;
  o.keypoints_override = 3;
  o.supervise_gt = true;
  o.ground_truth = {c.gt};
  return o;
}
}  // namespace

TEST_CASE("prepare_clip with GT: the joints take the clip's crop and normalization into the linspace frame") {
  BarClip c = swinging_bar_gt(12, 1);
  // Frame 11 made far larger: outside the crop it must not change the normalization.
  for (Eigen::Index i = 0; i < c.seq.frames[11].rows(); ++i) c.seq.frames[11].row(i) *= 3.0f;
  const std::vector<int> frames = {2, 4, 6, 6};
  const int G = 32;
  pipeline::PreparedClip p = pipeline::prepare_clip(c.seq, c.gt, frames, G);
  REQUIRE(p.joints.shape() == Shape({4, 3, 3}));
  // By hand: bmin and L over the cropped frames' points, p' = 2 (x - bmin) / (L + 1e-5) - 1, then the
  // linspace coordinate of p', i = (p' + 1) / (2 / G + 1e-5) - 1/2, c = -1 + 2 i / (G - 1).
  double lo[3] = {1e30, 1e30, 1e30}, hi[3] = {-1e30, -1e30, -1e30};
  for (int f : frames)
    for (Eigen::Index i = 0; i < c.seq.frames[std::size_t(f)].rows(); ++i)
      for (int d = 0; d < 3; ++d) {
        lo[d] = std::min(lo[d], double(c.seq.frames[std::size_t(f)](i, d)));
        hi[d] = std::max(hi[d], double(c.seq.frames[std::size_t(f)](i, d)));
      }
  const double L = std::max({hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]});
  double worst = 0, worst_back = 0;
  for (int t = 0; t < 4; ++t)
    for (int j = 0; j < 3; ++j) {
      Eigen::Vector3d q;
      for (int d = 0; d < 3; ++d) {
        const double x = c.gt.joints.at({frames[std::size_t(t)], j, d});
        const double pn = 2 * (x - lo[d]) / (L + 1e-5) - 1;
        const double i = (pn + 1) / (2.0 / G + 1e-5) - 0.5;
        worst = std::max(worst, std::abs(double(p.joints.at({t, j, d})) - (-1 + 2 * i / (G - 1))));
        q[d] = pipeline::linspace_to_normalized(p.joints.at({t, j, d}), G);
      }
      // detect_keypoints's way back (linspace -> normalized -> input) returns the joint.
      const Eigen::Vector3d back = p.norm.from_normalized(q);
      for (int d = 0; d < 3; ++d)
        worst_back = std::max(worst_back, std::abs(back[d] - double(c.gt.joints.at({frames[std::size_t(t)], j, d}))));
    }
  CHECK(worst < 1e-5);       // float storage of coordinates in [-1, 1]
  CHECK(worst_back < 1e-5);  // metres, coordinates ~10
  // The frame of L_vol: a point of the clip mapped as the joints are lies within half a cell (max norm) of an
  // occupied voxel centre of its frame (the centres of its own cell), so joints and L_vol's targets agree.
  const double half_cell = 1.0 / (G - 1);
  Tensor<float> some({50, 3});
  for (int i = 0; i < 50; ++i)
    for (int d = 0; d < 3; ++d) some.at({i, d}) = c.seq.frames[2](i * 12, d);
  Tensor<float> some_ls = pipeline::to_linspace(p.norm, some, G);
  const Tensor<float>& P = p.points[0];  // frame 2
  double worst_cell = 0;
  for (int k = 0; k < 50; ++k) {
    double best = 1e30;
    for (index_t i = 0; i < P.dim(0); ++i) {
      double d = 0;
      for (int a = 0; a < 3; ++a) d = std::max(d, std::abs(double(P.at({i, a})) - double(some_ls.at({k, a}))));
      best = std::min(best, d);
    }
    worst_cell = std::max(worst_cell, best);
  }
  CHECK(worst_cell <= half_cell + 1e-5);
  // Shapes are checked.
  GroundTruth short_gt = select_frames(c.gt, {0, 1});
  CHECK(error_message([&] { pipeline::prepare_clip(c.seq, short_gt, frames, G); }).find("(12, J, 3)") != std::string::npos);
}

TEST_CASE("Stage1Options: supervise_gt moves w_vol to the joint MSE and turns L_vol off; to_json records it") {
  BarClip c = swinging_bar_gt(6, 2);
  pipeline::Stage1Options u = tiny_supervised(c);
  u.supervise_gt = false;
  pipeline::Stage1Options s = tiny_supervised(c);
  u.resolve();
  s.resolve();
  CHECK(u.weights.vol == 10);  // panda
  CHECK(u.weights.joint == 0);
  CHECK(u.weights.vol_reverse == 1);  // the fast configuration's default
  CHECK(s.weights.joint == 10);
  CHECK(s.weights.vol == 0);
  CHECK(s.weights.vol_reverse == 0);
  CHECK(s.weights.recon == u.weights.recon);
  CHECK(s.to_json().at("supervise_gt") == true);
  CHECK(u.to_json().at("supervise_gt") == false);
  CHECK(pipeline::stage1_identity(s) != pipeline::stage1_identity(u));
  // An explicit vol_reverse and later overrides still apply.
  pipeline::Stage1Options e = tiny_supervised(c);
  e.vol_reverse = 0.5;
  e.weight_overrides = {{"joint", 3.0}, {"vol", 1.0}};
  e.resolve();
  CHECK(e.weights.vol_reverse == 0.5);
  CHECK(e.weights.joint == 3.0);
  CHECK(e.weights.vol == 1.0);
  // The k-means targets (not the paper's) keep L_vol and its reverse, and their MSE weighs 40 in the fast
  // configuration (session 25), w_vol with the paper's.
  pipeline::Stage1Options k = tiny_supervised(c);
  k.kmeans_targets = true;
  k.resolve();
  CHECK(k.weights.joint == pipeline::Stage1Options::kFastKmeansWeight);
  CHECK(k.weights.joint == 40);
  CHECK(k.weights.vol == 10);
  CHECK(k.weights.vol_reverse == 1);
  CHECK(k.to_json().at("targets") == "kmeans");
  CHECK(pipeline::stage1_identity(k) != pipeline::stage1_identity(s));
  // How the k-means targets were drawn is in the identity when it is not sessions 19-22's way (one solution,
  // tracked without the motion, not averaged), and without the k-means targets it says nothing. Each setting,
  // applied to `with` (k-means targets, the settings before it) and to s (GT-supervised): with it the key and
  // another identity, without targets the same identity. Returns `with` so changed.
  auto recorded = [&](pipeline::Stage1Options with, const char* key, auto set, const nlohmann::json& value) {
    INFO(key);
    CHECK_FALSE(with.to_json().contains(key));
    pipeline::Stage1Options changed = with, plain = s;
    set(changed);
    set(plain);
    CHECK(changed.to_json().at(key) == value);
    CHECK(pipeline::stage1_identity(changed) != pipeline::stage1_identity(with));
    CHECK(pipeline::stage1_identity(plain) == pipeline::stage1_identity(s));
    return changed;
  };
  // The count of solutions the least deforming was chosen from (session 23), the body's rigid motion (session
  // 24), the average over the frames (session 26), the Lloyd iterations per frame (session 27), the points
  // moved onto the medial axis (session 28).
  using O = pipeline::Stage1Options;
  const O k16 = recorded(k, "kmeans_restarts", [](O& o) { o.kmeans_restarts = 16; }, 16);
  const O kr = recorded(k16, "kmeans_motion", [](O& o) { o.kmeans_motion = "rigid"; }, "rigid");
  const O ks = recorded(kr, "kmeans_smooth", [](O& o) { o.kmeans_smooth = 1; }, 1.0);
  const O kf = recorded(ks, "kmeans_frame_iters", [](O& o) { o.kmeans_frame_iters = 8; }, 8);
  recorded(kf, "kmeans_points", [](O& o) { o.kmeans_points = "medial"; }, "medial");
  pipeline::Stage1Options kp = tiny_supervised(c);
  kp.kmeans_targets = true;
  kp.detector = model::DetectorConfig::paper();
  kp.resolve();
  CHECK(kp.weights.joint == kp.weights.vol);
  CHECK(kp.weights.joint == 10);  // panda's w_vol
  // Session 19's MSE alone is two overrides away (at session 19's weight, a third).
  k = tiny_supervised(c);
  k.kmeans_targets = true;
  k.weight_overrides = {{"vol", 0.0}, {"vol_reverse", 0.0}, {"joint", 10.0}};
  k.resolve();
  CHECK(k.weights.joint == 10);
  CHECK(k.weights.vol == 0);
  CHECK(k.weights.vol_reverse == 0);
}

TEST_CASE("train_stage1 supervise_gt: K < J, missing or mismatched ground truth are refused before any output") {
  BarClip c = swinging_bar_gt(8, 3);
  const std::string d = temp_dir("sup_bad");
  auto o = tiny_supervised(c);
  o.keypoints_override = 2;  // J = 3
  std::string msg = error_message([&] { pipeline::train_stage1({c.seq}, o, d); });
  CHECK(msg.find("K = 2 keypoints but the ground truth has J = 3 joints") != std::string::npos);
  o = tiny_supervised(c);
  o.ground_truth.clear();
  CHECK(error_message([&] { pipeline::train_stage1({c.seq}, o, d); }).find("1 sequence(s) but 0 ground truth(s)") !=
        std::string::npos);
  o = tiny_supervised(c);
  o.ground_truth[0] = select_frames(c.gt, {0, 1, 2});
  CHECK(error_message([&] { pipeline::train_stage1({c.seq}, o, d); }).find("must be (8, J, 3)") != std::string::npos);
  CHECK(!std::filesystem::exists(d));
}

TEST_CASE("train_stage1 supervise_gt: trains on the joint MSE (K > J too), resumes to the same weights") {
  BarClip c = swinging_bar_gt(12, 4);
  auto o = tiny_supervised(c);
  o.keypoints_override = 4;  // K > J: keypoint 3 unsupervised
  const std::string a = temp_dir("sup_full"), b = temp_dir("sup_resumed");
  auto ra = pipeline::train_stage1({c.seq}, o, a);
  CHECK(ra.steps_done == 4);
  REQUIRE(ra.last_terms.contains("joint"));
  const double joint = ra.last_terms["joint"], vol = ra.last_terms["vol"];
  CHECK(std::isfinite(joint));
  CHECK(joint > 0);
  CHECK(std::isfinite(vol));  // still computed and reported, at weight 0
  auto o2 = o;
  o2.stop_after = 2;
  pipeline::train_stage1({c.seq}, o2, b);
  auto rb = pipeline::train_stage1({c.seq}, o, b);
  CHECK(rb.resumed_from == 2);
  CHECK(rb.last_loss == ra.last_loss);
  auto ma = pipeline::load_skeleton_model(a), mb = pipeline::load_skeleton_model(b);
  CHECK(ma->cfg.keypoints == 4);
  auto pa = ma->named_parameters(), pb = mb->named_parameters();
  REQUIRE(pa.size() == pb.size());
  double worst = 0;
  for (std::size_t i = 0; i < pa.size(); ++i) worst = std::max(worst, max_abs_diff(pa[i].second.value(), pb[i].second.value()));
  CHECK(worst == 0.0);
  // The unsupervised run with the same options is refused on resume (supervise_gt is part of the identity).
  auto u = o;
  u.supervise_gt = false;
  CHECK(error_message([&] { pipeline::train_stage1({c.seq}, u, a); }).find("different options") != std::string::npos);
  std::filesystem::remove_all(a);
  std::filesystem::remove_all(b);
}

TEST_CASE("train_stage1 supervise_gt: the joint MSE falls over a short run") {
  // The supervision has to reach the keypoints: at a raised LR the MSE of the last step is well below the first's.
  BarClip c = swinging_bar_gt(12, 6);
  auto o = tiny_supervised(c);
  o.lr = 1e-2;
  o.first_decay = o.second_decay = 1.0;
  o.checkpoint_every = 1000;
  o.steps = 1;
  const std::string a = temp_dir("sup_first"), b = temp_dir("sup_long");
  const double first = pipeline::train_stage1({c.seq}, o, a).last_terms["joint"];
  o.steps = 30;
  const double last = pipeline::train_stage1({c.seq}, o, b).last_terms["joint"];
  MESSAGE("joint MSE at step 1 ", first, ", at step 30 ", last);
  CHECK(last < 0.5 * first);
  std::filesystem::remove_all(a);
  std::filesystem::remove_all(b);
}

namespace {
double weight_difference(const std::string& a, const std::string& b) {
  auto ma = pipeline::load_skeleton_model(a), mb = pipeline::load_skeleton_model(b);
  auto pa = ma->named_parameters(), pb = mb->named_parameters();
  REQUIRE(pa.size() == pb.size());
  double worst = 0;
  for (std::size_t i = 0; i < pa.size(); ++i) worst = std::max(worst, max_abs_diff(pa[i].second.value(), pb[i].second.value()));
  return worst;
}
}  // namespace

TEST_CASE("train_stage1 kmeans_targets, no ground truth given: draws the recipe's centres, saves them, reads them back on resume") {
  const Sequence s = swinging_bar(12, 4);
  pipeline::Stage1Options o = tiny_stage1_options(5, 4);
  o.checkpoint_every = 2;
  o.keypoints_override = 3;
  o.kmeans_targets = true;  // and ground_truth empty: train_stage1 draws them (since session 29)
  o.kmeans_restarts = 3;
  o.kmeans_motion = "rigid";
  o.kmeans_smooth = 1;
  o.kmeans_frame_iters = 8;
  o.kmeans_points = "medial";
  TempDir ta("kmt_full"), tb("kmt_resumed"), tc("kmt_caller"), td("kmt_edited"), tw("kmt_wrong");
  const std::string a = ta.path.string(), b = tb.path.string(), c = tc.path.string(), d = td.path.string(),
                    w = tw.path.string();
  const pipeline::Stage1Result ra = pipeline::train_stage1({s}, o, a);
  REQUIRE(ra.last_terms.contains("joint"));  // the MSE to the targets is on: supervise_gt was set
  // The saved targets are the recipe's centres, in the sequence's coordinates.
  const std::vector<Tensor<float>> drawn = draw_kmeans_centres({s}, 3, 5, o.kmeans_recipe());
  const Tensor<float> saved = read_npy_tensor<float>(a + "/kmeans_targets_0.npy");
  REQUIRE(saved.shape() == Shape({12, 3, 3}));
  CHECK(max_abs_diff(saved, drawn[0]) == 0.0);
  // The same training as a caller who draws them itself (as before session 29), which saves nothing.
  pipeline::Stage1Options oc = o;
  oc.supervise_gt = true;
  oc.ground_truth = {GroundTruth{drawn[0], {}, {}}};
  CHECK(pipeline::train_stage1({s}, oc, c).last_loss == ra.last_loss);
  CHECK(weight_difference(a, c) == 0.0);
  CHECK_FALSE(std::filesystem::exists(c + "/kmeans_targets_0.npy"));
  // Stopped at step 2 and resumed: the uninterrupted run's weights.
  pipeline::Stage1Options o2 = o;
  o2.stop_after = 2;
  pipeline::train_stage1({s}, o2, b);
  const pipeline::Stage1Result rb = pipeline::train_stage1({s}, o, b);
  CHECK(rb.resumed_from == 2);
  CHECK(rb.last_loss == ra.last_loss);
  CHECK(weight_difference(a, b) == 0.0);
  // Resumed, the run reads its targets back rather than drawing them again: moved by 0.05, it trains on them.
  pipeline::train_stage1({s}, o2, d);
  const std::string dt = d + "/kmeans_targets_0.npy";
  Tensor<float> moved = read_npy_tensor<float>(dt);
  for (float& x : moved) x += 0.05f;
  write_npy(dt, moved);
  CHECK(pipeline::train_stage1({s}, o, d).last_loss != ra.last_loss);
  // A saved file of the wrong shape is refused, naming it.
  pipeline::train_stage1({s}, o2, w);
  write_npy(w + "/kmeans_targets_0.npy", Tensor<float>({12, 2, 3}));
  expect_error([&] { pipeline::train_stage1({s}, o, w); },
               {"kmeans_targets_0.npy", "(12, 2, 3)", "must be (12, 3, 3)"});
  // Other options are refused before anything is drawn: with the file gone, the refusal leaves none.
  std::filesystem::remove(w + "/kmeans_targets_0.npy");
  pipeline::Stage1Options other = o;
  other.kmeans_restarts = 2;
  expect_error([&] { pipeline::train_stage1({s}, other, w); },
               {"different options", "drawn with --kmeans-restarts 3: train-skeleton --kmeans-restarts 3 continues it"});
  // The caller's history of its defaults (Stage1Options::resume_history) is asked of the run's value, and its words
  // follow that value; it is not in the identity.
  std::vector<std::string> asked;
  other.resume_history = [&asked](const std::string& key, const nlohmann::json& v) {
    asked.push_back(key + "=" + v.dump());
    return key == "kmeans_restarts" && v == 3 ? std::string("the caller's default of before") : std::string();
  };
  expect_error([&] { pipeline::train_stage1({s}, other, w); },
               {"--kmeans-restarts 3, the caller's default of before: train-skeleton --kmeans-restarts 3 continues it"});
  CHECK(asked == std::vector<std::string>{"kmeans_restarts=3"});
  CHECK_FALSE(std::filesystem::exists(w + "/kmeans_targets_0.npy"));
  // A run that saved none (sessions 22-28) draws them again, the same, and saves them (resumed by options with a
  // resume_history: not in the identity).
  pipeline::Stage1Options oh = o;
  oh.resume_history = other.resume_history;
  const pipeline::Stage1Result rw = pipeline::train_stage1({s}, oh, w);
  CHECK(rw.resumed_from == 2);
  CHECK(rw.last_loss == ra.last_loss);
  CHECK(max_abs_diff(read_npy_tensor<float>(w + "/kmeans_targets_0.npy"), drawn[0]) == 0.0);
  // Resumed on other points (another draw of the bar), the run is refused before anything is drawn or trained,
  // whatever its options (checkpoints record their data's fingerprint since session 29); on its own, not.
  pipeline::Stage1Options o1 = o;
  o1.stop_after = 1;
  TempDir tx("kmt_other");
  const std::string x = tx.path.string();
  pipeline::train_stage1({s}, o1, x);
  std::filesystem::remove(x + "/kmeans_targets_0.npy");
  expect_error([&] { pipeline::train_stage1({swinging_bar(12, 5)}, o, x); }, {"other data", "sequence 0", "use another --out"});
  expect_error([&] { pipeline::train_stage1({s, s}, o, x); }, {"other data", "1 sequence(s)"});
  CHECK_FALSE(std::filesystem::exists(x + "/kmeans_targets_0.npy"));
  CHECK(pipeline::train_stage1({s}, o, x).resumed_from == 1);
  CHECK(pipeline::detail::points_fingerprint(s) == pipeline::detail::points_fingerprint(swinging_bar(12, 4)));
  CHECK(pipeline::detail::points_fingerprint(s) != pipeline::detail::points_fingerprint(swinging_bar(12, 5)));
  // Two sequences, one file gone: refused, naming it (not drawn again over the other's).
  TempDir tp("kmt_partial");
  const std::string y = tp.path.string();
  const Sequence s2 = swinging_bar(10, 6);
  pipeline::train_stage1({s, s2}, o1, y);
  REQUIRE(std::filesystem::exists(y + "/kmeans_targets_1.npy"));
  std::filesystem::remove(y + "/kmeans_targets_1.npy");
  expect_error([&] { pipeline::train_stage1({s, s2}, o, y); }, {"1 of its 2", "kmeans_targets_1.npy", "missing"});
  // A fresh run leaves no target file of an earlier run in its folder (here one of a fifth sequence).
  TempDir ts("kmt_stale");
  const std::string z = ts.path.string();
  write_npy(z + "/kmeans_targets_4.npy", Tensor<float>({12, 3, 3}));
  pipeline::train_stage1({s}, o1, z);
  CHECK_FALSE(std::filesystem::exists(z + "/kmeans_targets_4.npy"));
  CHECK(std::filesystem::exists(z + "/kmeans_targets_0.npy"));
  // The caller's own targets without supervise_gt would train without them: refused.
  pipeline::Stage1Options unsup = oc;
  unsup.supervise_gt = false;
  expect_error([&] { pipeline::train_stage1({s}, unsup, temp_dir("kmt_unsup")); }, {"needs supervise_gt"});
  // Centres that cannot be drawn (more than a frame's 600 points) fail a fresh run before its folder exists.
  const std::string none = temp_dir("kmt_none");
  pipeline::Stage1Options many = o;
  many.keypoints_override = 700;
  expect_error([&] { pipeline::train_stage1({s}, many, none); }, {"700"});
  CHECK_FALSE(std::filesystem::exists(none));
}
