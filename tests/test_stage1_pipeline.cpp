// Stage-1 pipeline: coordinate round trips, resume == uninterrupted run, NaN guard, keypoints in the
// input's coordinates.
#include <marionette/pipeline/stage1.hpp>

#include <fstream>
#include <set>

#include "stage1_testing.hpp"
#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
constexpr double kCoordRoundTrip = 1e-9;

pipeline::Stage1Options tiny_options() {
  pipeline::Stage1Options o = tiny_stage1_options(3, 4);
  o.checkpoint_every = 2;
  return o;
}
}  // namespace

TEST_CASE("linspace <-> normalized coordinates invert each other") {
  for (double c : {-1.0, -0.3, 0.0, 0.77, 1.0})
    CHECK(pipeline::normalized_to_linspace(pipeline::linspace_to_normalized(c, 64), 64) ==
          doctest::Approx(c).epsilon(kCoordRoundTrip));
  // Voxel 0's linspace coordinate (-1) maps to the centre of bin 0.
  CHECK(pipeline::linspace_to_normalized(-1, 32) == doctest::Approx(-1 + 0.5 * (2.0 / 32 + 1e-5)));
}

TEST_CASE("train_stage1: a resumed run equals the uninterrupted one; checkpoints are complete") {
  std::vector<Sequence> data = {swinging_bar(12, 1)};
  auto o = tiny_options();
  const std::string a = temp_dir("full"), b = temp_dir("resumed");
  auto ra = pipeline::train_stage1(data, o, a);
  CHECK(ra.steps_done == 4);
  auto o2 = o;
  o2.stop_after = 2;  // as if killed after step 2
  pipeline::train_stage1(data, o2, b);
  auto rb = pipeline::train_stage1(data, o, b);  // resumes at 2
  CHECK(rb.resumed_from == 2);
  CHECK(rb.steps_done == 4);
  auto ma = pipeline::load_skeleton_model(a), mb = pipeline::load_skeleton_model(b);
  auto pa = ma->named_parameters(), pb = mb->named_parameters();
  REQUIRE(pa.size() == pb.size());
  double worst = 0;
  for (std::size_t i = 0; i < pa.size(); ++i) worst = std::max(worst, max_abs_diff(pa[i].second.value(), pb[i].second.value()));
  CHECK(worst == 0.0);
  CHECK(ra.last_loss == rb.last_loss);
  // Options that change the model or the data stream are refused on resume.
  auto o3 = o;
  o3.seed = 4;
  CHECK(error_message([&] { pipeline::train_stage1(data, o3, a); }).find("different options") != std::string::npos);
  std::filesystem::remove_all(a);
  std::filesystem::remove_all(b);
}

TEST_CASE("train_stage1: a completed run writes its tree (tree.json), which skeleton_of returns") {
  std::vector<Sequence> data = {swinging_bar(12, 1)};
  auto o = tiny_options();
  o.write_tree = true;  // the library's default (tiny_stage1_options turns it off)
  {
    auto off = o;
    off.write_tree = false;
    const std::string n = temp_dir("tree_off");
    pipeline::train_stage1(data, off, n);
    CHECK_FALSE(std::filesystem::exists(pipeline::tree_path(n)));
    const auto mn = pipeline::load_skeleton_model(n);
    CHECK(pipeline::skeleton_of(*mn).parents == pipeline::affinity_skeleton(*mn).parents);
    std::filesystem::remove_all(n);
  }
  const std::string d = temp_dir("tree"), p = temp_dir("tree_partial");
  auto o2 = o;
  o2.stop_after = 2;
  pipeline::train_stage1(data, o2, p);
  CHECK_FALSE(std::filesystem::exists(pipeline::tree_path(p)));  // not completed: no tree
  CHECK_FALSE(pipeline::load_skeleton_model(p)->tree.has_value());
  pipeline::train_stage1(data, o, d);
  REQUIRE(std::filesystem::exists(pipeline::tree_path(d)));
  auto m = pipeline::load_skeleton_model(d);
  REQUIRE(m->tree.has_value());
  // The motion tree of the keypoints the trained model detects on its training data, in disjoint windows.
  pipeline::DetectOptions disjoint;
  disjoint.stride = disjoint.window(*m);
  const Skeleton want = motion_tree({pipeline::detect_keypoints(*m, data[0], disjoint)});
  CHECK(m->tree->parents == want.parents);
  CHECK(m->tree->root == want.root);
  CHECK(m->tree->order == want.order);
  CHECK(pipeline::skeleton_of(*m).parents == want.parents);
  CHECK(pipeline::load_skeleton_model(d + "/checkpoint.ckpt")->tree.has_value());  // beside the checkpoint too
  const Skeleton aff = pipeline::affinity_skeleton(*m);
  m->tree.reset();
  CHECK(pipeline::skeleton_of(*m).parents == aff.parents);
  // Extending the run to more steps and stopping it early leaves the old tree, which is then not used.
  auto o3 = o;
  o3.steps = 6;
  o3.stop_after = 5;
  pipeline::train_stage1(data, o3, d);
  CHECK(std::filesystem::exists(pipeline::tree_path(d)));
  CHECK_FALSE(pipeline::load_skeleton_model(d)->tree.has_value());
  o3.stop_after = 0;
  pipeline::train_stage1(data, o3, d);  // completes at 6: a new tree
  CHECK(pipeline::load_skeleton_model(d)->tree.has_value());
  // A damaged tree.json is an error that names the file.
  {
    std::ofstream(pipeline::tree_path(d)) << "{\"format\": \"marionette-tree\", \"step\": 6, \"root\": 0}";
  }
  std::string msg = error_message([&] { pipeline::load_skeleton_model(d); });
  CHECK(msg.find("tree.json") != std::string::npos);
  CHECK(msg.find("bad root, parents or order") != std::string::npos);
  {
    std::ofstream(pipeline::tree_path(d)) << "not json";
  }
  CHECK(error_message([&] { pipeline::load_skeleton_model(d); }).find("not a marionette-tree JSON file") !=
        std::string::npos);
  std::filesystem::remove_all(d);
  std::filesystem::remove_all(p);
}

TEST_CASE("train_stage1: Stage1Options::winograd picks the conv kernels for the run and restores the switch") {
  std::vector<Sequence> data = {swinging_bar(12, 1)};
  auto o = tiny_options();
  o.steps = 2;
  // Training defaults to Winograd on grids of 32^3 and up (since session 16, docs/QUALITY.md); off, the keys are
  // absent, so runs trained with the direct kernels before keep their identity.
  CHECK(o.winograd);
  CHECK(o.winograd_min_extent == 32);
  CHECK(o.to_json().value("winograd", false));
  CHECK(o.to_json().value("winograd_min_extent", 0) == 32);
  o.winograd = false;
  o.winograd_min_extent = 0;
  CHECK_FALSE(o.to_json().contains("winograd"));
  CHECK_FALSE(o.to_json().contains("winograd_min_extent"));
  const bool before = cpu::winograd_enabled();
  const std::string d = temp_dir("kernels");
  for (bool on : {true, false}) {
    cpu::winograd_enabled() = !on;
    auto q = o;
    q.winograd = on;
    pipeline::train_stage1(data, q, d + (on ? "_w" : "_d"));
    CHECK(cpu::winograd_enabled() == !on);  // restored after the run
  }
  // The choice is part of the run's identity: resuming with the other one is refused, and the switch is
  // restored when the run throws.
  auto q = o;
  q.winograd = true;
  q.steps = 4;
  CHECK(q.to_json().value("winograd", false));
  cpu::winograd_enabled() = false;
  const std::string refused = error_message([&] { pipeline::train_stage1(data, q, d + "_d"); });
  CHECK(refused.find("different options") != std::string::npos);
  CHECK(refused.find("--no-winograd") != std::string::npos);  // a direct run of before: how to continue it
  CHECK(cpu::winograd_enabled() == false);
  CHECK(pipeline::train_stage1(data, q, d + "_w").resumed_from == 2);  // with the same choice it resumes
  // winograd_min_extent: set for the run, restored after it, part of the identity (only with winograd).
  CHECK_FALSE(q.to_json().contains("winograd_min_extent"));
  q.winograd_min_extent = 8;
  CHECK(q.to_json().value("winograd_min_extent", 0) == 8);
  CHECK(error_message([&] { pipeline::train_stage1(data, q, d + "_w"); }).find("different options") != std::string::npos);
  CHECK(cpu::winograd_min_extent() == 0);
  q.steps = 1;
  pipeline::train_stage1(data, q, d + "_e");
  CHECK(cpu::winograd_min_extent() == 0);
  q.winograd = false;
  CHECK_FALSE(q.to_json().contains("winograd_min_extent"));  // no effect without winograd
  q.winograd_min_extent = -1;
  CHECK(error_message([&] { pipeline::train_stage1(data, q, d + "_n"); }).find("winograd_min_extent") != std::string::npos);
  std::filesystem::remove_all(d + "_e");
  cpu::winograd_enabled() = before;
  std::filesystem::remove_all(d + "_w");
  std::filesystem::remove_all(d + "_d");
}

TEST_CASE("train_stage1: a NaN loss stops the run and keeps the last good checkpoint") {
  std::vector<Sequence> data = {swinging_bar(12, 2)};
  auto o = tiny_options();
  o.stop_after = 2;
  const std::string d = temp_dir("nan");
  pipeline::train_stage1(data, o, d);
  // Poison one weight in the checkpoint (weights, Adam state and step kept), then resume: the first
  // step's loss is NaN and the run must stop without overwriting the checkpoint.
  {
    Rng rng(0);
    auto q = o;
    q.resolve();
    pipeline::SkeletonModel<float> m(rng, q.detector);
    optim::Adam<float> adam(m.parameters(), optim::AdamOptions{q.lr});
    io::CheckpointExtras ex;
    io::CheckpointInfo info = io::read_checkpoint_info(d + "/checkpoint.ckpt");
    io::load_checkpoint(d + "/checkpoint.ckpt", m, &adam, &ex, io::LoadOptions{});
    m.named_parameters()[0].second.value()[0] = std::numeric_limits<float>::quiet_NaN();
    io::save_checkpoint(d + "/checkpoint.ckpt", m, info.config, &adam, &ex);
  }
  o.stop_after = 0;
  const auto poisoned = std::filesystem::file_size(d + "/checkpoint.ckpt");
  std::string msg = error_message([&] { pipeline::train_stage1(data, o, d); });
  INFO(msg);
  CHECK(msg.find("loss is") != std::string::npos);
  CHECK(msg.find("step 3") != std::string::npos);
  CHECK(msg.find("kept") != std::string::npos);
  CHECK(std::filesystem::file_size(d + "/checkpoint.ckpt") == poisoned);  // not overwritten
  std::filesystem::remove_all(d);
}

TEST_CASE("detect_keypoints: keypoints come back in the input's coordinates") {
  std::vector<Sequence> data = {swinging_bar(9, 3)};
  auto o = tiny_options();
  const std::string d = temp_dir("detect");
  pipeline::train_stage1(data, o, d);
  auto m = pipeline::load_skeleton_model(d);
  Tensor<float> kp = pipeline::detect_keypoints(*m, data[0], {o.clip_len});
  CHECK(kp.shape() == Shape({9, 12, 4}));
  // A Progress counts one tick a window (stride 1: one window at each start 0 .. 9 - clip_len) and changes
  // nothing else.
  Progress progress("windows", 0, 0, /*quiet=*/true);
  pipeline::DetectOptions with_progress{o.clip_len};
  with_progress.progress = &progress;
  const Tensor<float> kp2 = pipeline::detect_keypoints(*m, data[0], with_progress);
  CHECK(progress.total() == 9 - o.clip_len + 1);
  CHECK(progress.done() == progress.total());
  CHECK(std::equal(kp.begin(), kp.end(), kp2.begin()));
  // The body lives in x in [10, 11.2], y in [1.6, 3], z in [-3, -2.6]: keypoints are expectations over
  // the clip's box, so they must lie inside the clip's bounding box (in input units).
  for (index_t f = 0; f < 9; ++f)
    for (index_t k = 0; k < 12; ++k) {
      const float* p = kp.data() + (f * 12 + k) * 4;
      CHECK(p[0] > 9.9f);
      CHECK(p[0] < 11.3f);
      CHECK(p[2] > -3.1f);
      CHECK(p[2] < -1.7f);
      CHECK(p[3] >= 0.0f);
      CHECK(p[3] <= 1.0f);
    }
  Skeleton s = pipeline::skeleton_of(*m);
  CHECK(s.size() == 12);

  // Overlapping windows: with stride 1 (the default) a frame's keypoints are the mean over every 4-frame
  // window that contains it, each window normalized on its own; recomputed here window by window.
  const int G = m->cfg.grid, T = o.clip_len, L = 9;
  auto window = [&](int s) {  // (T, K, 4) of the window starting at s, in input coordinates
    std::vector<int> frames;
    for (int i = 0; i < T; ++i) frames.push_back(s + i);
    pipeline::PreparedClip c = pipeline::prepare_clip(data[0], frames, G);
    NoGrad ng;
    Tensor<float> k4 = m->detector.forward(Var<float>(c.vox.reshape(std::vector<index_t>{1, T, 1, G, G, G})), false)
                           .keypoints.value();
    Tensor<double> out({T, 12, 4});
    for (index_t i = 0; i < T * 12; ++i) {
      const float* q = k4.data() + i * 4;
      const Eigen::Vector3d p = pipeline::from_linspace(c.norm, Eigen::Vector3d(q[0], q[1], q[2]), G);
      for (int e = 0; e < 3; ++e) out.data()[i * 4 + e] = p[e];
      out.data()[i * 4 + 3] = q[3];
    }
    return out;
  };
  std::vector<Tensor<double>> w;
  for (int s = 0; s + T <= L; ++s) w.push_back(window(s));
  double worst = 0;
  for (int f = 0; f < L; ++f)
    for (index_t j = 0; j < 12 * 4; ++j) {
      double mean = 0;
      int n = 0;
      for (int s = std::max(0, f - T + 1); s <= std::min(f, L - T); ++s, ++n) mean += w[std::size_t(s)].data()[(f - s) * 48 + j];
      worst = std::max(worst, std::abs(mean / n - double(kp.data()[f * 48 + j])));
    }
  CHECK(worst < 1e-5);  // float keypoints of magnitude ~10 (metres from the origin)
  // stride = clip_len: the disjoint tiling (starts 0 and 4) plus the window aligned to the end (start 5),
  // so frames 0-4 come from one window each and frames 5-7 are the mean of two.
  Tensor<float> kt = pipeline::detect_keypoints(*m, data[0], {T, T});
  worst = 0;
  for (index_t j = 0; j < 48; ++j) {
    worst = std::max(worst, std::abs(w[0].data()[2 * 48 + j] - kt.data()[2 * 48 + j]));
    worst = std::max(worst, std::abs(w[4].data()[0 * 48 + j] - kt.data()[4 * 48 + j]));
    worst = std::max(worst, std::abs(0.5 * (w[4].data()[2 * 48 + j] + w[5].data()[1 * 48 + j]) - kt.data()[6 * 48 + j]));
    worst = std::max(worst, std::abs(w[5].data()[3 * 48 + j] - kt.data()[8 * 48 + j]));
  }
  CHECK(worst < 1e-5);
  CHECK(max_abs_diff(kt, kp) > 1e-4);  // the two really differ
  for (int bad : {0, T + 1})
    CHECK(error_message([&] { pipeline::detect_keypoints(*m, data[0], {T, bad}); }).find("stride") != std::string::npos);
  // The default window is the clip length the run was trained with (here 4, not DetectOptions' old 10),
  // read back from the checkpoint; an explicit longer window really uses more frames per pass.
  CHECK(m->clip_len == T);
  CHECK(max_abs_diff(pipeline::detect_keypoints(*m, data[0]), kp) == 0.0);
  CHECK(error_message([&] { pipeline::detect_keypoints(*m, data[0], {0, T + 1}); }).find("stride") != std::string::npos);
  Tensor<float> k8 = pipeline::detect_keypoints(*m, data[0], {8, 8});  // windows 0-7 and 1-8
  CHECK(k8.shape() == kp.shape());
  CHECK(max_abs_diff(k8, kp) > 1e-4);
  std::filesystem::remove_all(d);
}

TEST_CASE("Stage1Options: loss-weight overrides apply after the preset; unknown names and bad values are refused") {
  pipeline::Stage1Options o;
  o.preset = "hanco";
  o.weight_overrides = {{"recon", 0.0}, {"vol_reverse", 3.0}};
  o.resolve();
  CHECK(o.weights.recon == 0.0);
  CHECK(o.weights.vol_reverse == 3.0);
  CHECK(o.weights.vol == 10.0);  // the fast configuration's L_vol weight, on every preset
  o.detector = model::DetectorConfig::paper();
  o.resolve();
  CHECK(o.weights.vol == 0.1);  // the paper keeps HanCo's (spec 6.1)
  CHECK(o.weights.recon == 0.0);
  o.detector = model::DetectorConfig::fast();
  o.resolve();
  CHECK(o.to_json().at("weights").at(0) == 0.0);
  // The intensity floor (session 33) is 0 by default and then absent from the identity, which older runs keep; set,
  // it is recorded beside the ten positional weights.
  CHECK(o.weights.floor == 0.0);
  CHECK(!o.to_json().contains("floor_weight"));
  CHECK(o.to_json().at("weights").size() == 10);
  o.weight_overrides = {{"floor", 100.0}};
  o.resolve();
  CHECK(o.weights.floor == 100.0);
  CHECK(o.to_json().at("floor_weight") == 100.0);
  CHECK(o.to_json().at("weights").size() == 10);
  o.weight_overrides = {{"volume", 1.0}};
  CHECK(error_message([&] { o.resolve(); }).find("unknown loss weight 'volume'") != std::string::npos);
  o.weight_overrides = {{"sep", -1.0}};
  CHECK(error_message([&] { o.resolve(); }).find("'sep' must be finite and >= 0") != std::string::npos);
}

TEST_CASE("Stage1Options: K and sigma_g come from the preset unless overridden, and go into the detector's config") {
  pipeline::Stage1Options o;
  o.preset = "animals";
  o.resolve();
  CHECK(o.detector.keypoints == 24);
  CHECK(o.detector.sigma_g == 2.0);
  CHECK(o.detector.sigma_std() == doctest::Approx(2.0 / 8));  // the fast grid's 8^3 heat map
  o.keypoints_override = 7;
  o.sigma_override = 0.75;
  o.resolve();
  CHECK(o.detector.keypoints == 7);
  CHECK(o.detector.sigma_g == 0.75);
  CHECK(o.to_json().at("detector").at("sigma_g") == 0.75);  // a resumed run keeps it
}

TEST_CASE("Stage1Options: the LR steps default to the configuration's (paper 0.3 / 0.7, fast 0.9 / 0.97); set ones stay") {
  pipeline::Stage1Options o;
  o.detector = model::DetectorConfig::paper();
  o.resolve();
  CHECK(o.first_decay == 0.3);  // spec 6.2
  CHECK(o.second_decay == 0.7);
  pipeline::Stage1Options f;
  f.resolve();
  CHECK(f.first_decay == 0.9);
  CHECK(f.second_decay == 0.97);
  CHECK(f.to_json().at("first_decay") == 0.9);
  pipeline::Stage1Options s;
  s.detector = model::DetectorConfig::paper();
  s.first_decay = 0.5;
  s.resolve();
  CHECK(s.first_decay == 0.5);
  CHECK(s.second_decay == 0.7);
}

TEST_CASE("Stage1Options::resolve_and_check: refuses each bad option by name, gives the same options twice") {
  pipeline::Stage1Options good;
  good.resolve_and_check();
  const nlohmann::json once = good.to_json();
  good.resolve_and_check();
  CHECK(good.to_json() == once);
  const auto refused = [](auto edit, const char* what) {
    pipeline::Stage1Options o;
    edit(o);
    const std::string msg = error_message([&] { o.resolve_and_check(); });
    CHECK_MESSAGE(msg.find(what) != std::string::npos, what, " not in: ", msg);
  };
  using O = pipeline::Stage1Options;
  refused([](O& o) { o.clip_len = 2; }, "clip_len 2 must be >= 3");
  refused([](O& o) { o.batch = 0; }, "batch 0");
  refused([](O& o) { o.steps = 0; }, "steps 0");
  refused([](O& o) { o.sample_rate = 0; }, "sample_rate 0");
  refused([](O& o) { o.lr = 0; }, "learning rate 0");
  refused([](O& o) { o.lr = std::numeric_limits<double>::infinity(); }, "learning rate inf");
  refused([](O& o) { o.first_decay = 1.5; }, "first_decay 1.5");
  refused([](O& o) { o.consistency = std::nan(""); }, "consistency weight");
  refused([](O& o) { o.winograd_min_extent = -2; }, "winograd_min_extent -2");
  refused([](O& o) { o.kmeans_restarts = 0; }, "kmeans_restarts 0");
  refused([](O& o) { o.kmeans_motion = "affine"; }, "kmeans_motion 'affine'");
  refused([](O& o) { o.kmeans_smooth = -1; }, "kmeans_smooth -1");
  refused([](O& o) { o.kmeans_smooth = std::nan(""); }, "kmeans_smooth");
  refused([](O& o) { o.kmeans_frame_iters = -1; }, "kmeans_frame_iters -1");
  refused([](O& o) { o.kmeans_points = "skin"; }, "kmeans_points 'skin'");
  refused([](O& o) { o.sigma_override = -1; }, "sigma_g -1");
  refused([](O& o) { o.detector.grid = 48; }, "grid");  // the detector's own check (DetectorConfig::validate)
  refused([](O& o) { o.weight_overrides = {{"sep", -1.0}}; }, "'sep' must be finite");  // resolve()'s
}

TEST_CASE("SkeletonModel: the encoder follows DetectorConfig::encoder, with the same parameter names") {
  model::DetectorConfig c = model::DetectorConfig::fast();
  c.keypoints = 4;
  Rng r1(3), r2(3);
  pipeline::SkeletonModel<float> dense(r1, c);
  c.encoder = "sparse";
  pipeline::SkeletonModel<float> sparse(r2, c);
  const auto a = dense.named_parameters(), b = sparse.named_parameters();
  REQUIRE(a.size() == b.size());
  for (std::size_t i = 0; i < a.size(); ++i) CHECK(a[i].first == b[i].first);
  CHECK(!dense.detector.enc.is_sparse());
  CHECK(sparse.detector.enc.is_sparse());
}

TEST_CASE("consistency term: partner windows, the map between two windows' frames, and a run that uses them") {
  // shifted_window: the same window moved by 1 <= |d| <= T-1 frames (times the sample rate), inside the sequence.
  Rng rng(5);
  std::set<int> seen;
  for (int n = 0; n < 200; ++n) {
    const std::vector<int> a = {6, 8, 10, 12}, b = pipeline::detail::shifted_window(a, 20, 2, rng);
    const int d = (b[0] - a[0]) / 2;
    CHECK(d != 0);
    CHECK(std::abs(d) <= 3);
    CHECK(b.front() >= 0);
    CHECK(b.back() <= 19);
    for (std::size_t i = 0; i < a.size(); ++i) CHECK(b[i] - a[i] == 2 * d);
    seen.insert(d);
  }
  CHECK(seen.size() == 6);  // -3..-1 and 1..3 all fit
  CHECK(pipeline::detail::shifted_window({0, 1, 2}, 3, 1, rng) == std::vector<int>({0, 1, 2}));  // nothing fits
  // linspace_between: a point of one window's frame lands on the same input point through the other's.
  Sequence s = swinging_bar(12, 1);
  const int G = 32;
  ClipNormalization na = ClipNormalization::fit(select_frames(s, {0, 1, 2, 3})),
                    nb = ClipNormalization::fit(select_frames(s, {5, 6, 7, 8}));
  const Eigen::Vector3d c(-0.3, 0.1, 0.8), m = pipeline::detail::linspace_between(nb, na, c, G);
  CHECK((pipeline::from_linspace(na, m, G) - pipeline::from_linspace(nb, c, G)).norm() < 1e-9);
  CHECK((pipeline::to_linspace(nb, pipeline::from_linspace(nb, c, G), G) - c).norm() < 1e-9);  // a round trip
  CHECK((m - c).norm() > 1e-3);  // the two windows' boxes differ
  // A run with the term reports it (finite, > 0: random keypoints disagree between windows); the identity of a
  // run without it has no "consistency" key, so runs from before the option resume as they did.
  std::vector<Sequence> data = {swinging_bar(12, 3)};
  auto o = tiny_stage1_options(3, 2);
  CHECK(o.to_json().dump().find("consistency") == std::string::npos);
  o.consistency = 10;
  const std::string d = temp_dir("consistency");
  auto r = pipeline::train_stage1(data, o, d);
  REQUIRE(r.last_terms.contains("consistency"));
  const double c_term = r.last_terms["consistency"].get<double>();
  CHECK(std::isfinite(c_term));
  CHECK(c_term > 0);
  CHECK(o.to_json()["consistency"].get<double>() == 10.0);
  o.consistency = -1;
  CHECK(error_message([&] { pipeline::train_stage1(data, o, d + "_bad"); }).find("consistency weight") != std::string::npos);
  CHECK(!std::filesystem::exists(d + "_bad"));
  std::filesystem::remove_all(d);
}
