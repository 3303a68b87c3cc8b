// The dynamics module's scoring (pipeline/dynamics_eval.hpp) and the detector's decode entry it uses:
// decode(keypoints, frame 1) is the forward pass's reconstruction, chunked decoding is the same as one
// call, M-CD of decoded detections is motion_chamfer against the forward reconstruction, bone-length
// drift is ~0 for FK generation and not for the position decoder, diversity and joint error on hand-made
// cases, and bad shapes give errors that name the function.
#include <marionette/data/synth.hpp>
#include <marionette/pipeline/dynamics_eval.hpp>
#include <marionette/pipeline/generate.hpp>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
constexpr double kDecodeVsForward = 1e-5;  // the same decoder on another batch size: float rounding of the convs
constexpr double kSameRowsExact = 0.0;        // the same computation, the same rows
constexpr double kFkDriftRel = 1e-5;       // FK with fixed offsets: float rounding of rotations
constexpr double kPositionDriftRel = 1e-2; // an untrained position decoder is nowhere near fixed lengths
constexpr double kHandExact = 1e-9;

pipeline::SkeletonModel<float> small_detector(std::uint64_t seed) {
  model::DetectorConfig c = model::DetectorConfig::fast();
  c.keypoints = 4;
  Rng rng(seed);
  return pipeline::SkeletonModel<float>(rng, c);
}

Sequence robot_clip(int frames) { return synthesize(Body::Robot, "wave", frames, 1500, 3).seq; }

double max_diff(const Tensor<float>& a, const Tensor<float>& b) {
  REQUIRE(a.numel() == b.numel());
  double m = 0;
  for (index_t i = 0; i < a.numel(); ++i) m = std::max(m, double(std::abs(a[i] - b[i])));
  return m;
}
}  // namespace

TEST_CASE("detector decode: keypoints + frame 1 give the forward pass's reconstruction") {
  auto det = small_detector(1);
  const int G = det.cfg.grid, T = 5;
  Sequence seq = robot_clip(T);
  std::vector<int> frames = {0, 1, 2, 3, 4};
  Tensor<float> vox = pipeline::clip_voxels(seq, frames, G);  // (T, G, G, G)
  NoGrad ng;
  Var<float> v(vox.reshape(std::vector<index_t>{1, T, 1, G, G, G}));
  auto out = det.detector.forward(v, true);
  Tensor<float> first({1, 1, G, G, G});
  std::copy_n(vox.data(), index_t(G) * G * G, first.data());
  Tensor<float> d = det.detector.decode(out.keypoints, Var<float>(first)).value();
  CHECK(d.shape() == out.recon.value().shape());
  CHECK(max_diff(d, out.recon.value()) <= kDecodeVsForward);
  // Chunked decoding with frame 0 prepended to each chunk equals one call.
  Tensor<float> kp = out.keypoints.value().reshape(std::vector<index_t>{T, 4, 4}).clone();
  Tensor<float> f0({G, G, G});
  std::copy_n(vox.data(), index_t(G) * G * G, f0.data());
  Tensor<float> all = pipeline::decode_keypoints(det, kp, f0, 100), chunked = pipeline::decode_keypoints(det, kp, f0, 2);
  CHECK(max_diff(all, chunked) <= kDecodeVsForward);
  CHECK(max_diff(all.reshape(std::vector<index_t>{1, T, 1, G, G, G}), out.recon.value()) <= kDecodeVsForward);
  // M-CD of the decoded detections = motion_chamfer against the forward reconstruction.
  Tensor<float> decoded;
  MotionChamfer m = pipeline::keypoint_motion_chamfer(det, vox, kp, &decoded);
  MotionChamfer ref = motion_chamfer(vox, out.recon.value().reshape(std::vector<index_t>{T, G, G, G}));
  CHECK(m.terms == 2 * (T - 1));
  CHECK(m.skipped == ref.skipped);
  CHECK(m.value == doctest::Approx(ref.value).epsilon(kDecodeVsForward));
  CHECK(max_diff(decoded, all) <= kSameRowsExact);
}

TEST_CASE("detector decode: bad shapes name the problem") {
  auto det = small_detector(2);
  const int G = det.cfg.grid;
  Tensor<float> kp({3, 5, 4}), f0({G, G, G});
  CHECK(error_message([&] { pipeline::decode_keypoints(det, kp, f0); }).find("(T, 4, 4)") != std::string::npos);
  Tensor<float> kp4({3, 4, 4}), small({G / 2, G / 2, G / 2});
  CHECK(error_message([&] { pipeline::decode_keypoints(det, kp4, small); }).find("first-frame voxels") != std::string::npos);
  NoGrad ng;
  CHECK(error_message([&] {
          det.detector.decode(Var<float>(Tensor<float>({1, 3, 4, 4})), Var<float>(Tensor<float>({2, 1, G, G, G})));
        }).find("first-frame voxels must be (1, 1,") != std::string::npos);
}

TEST_CASE("bone-length drift: hand-made, FK generation keeps lengths, the position baseline does not") {
  Skeleton s;
  s.root = 0;
  s.parents = {-1, 0, 1};
  s.order = {0, 1, 2};
  s.names = {"a", "b", "c"};
  // Two frames of a chain: bones 1 and 2 of lengths (1, 2) then (1.5, 2).
  Tensor<float> m = Tensor<float>::from({2, 3, 4}, {0, 0, 0, 1, 1, 0, 0, 1, 3, 0, 0, 1,  //
                                                    0, 0, 0, 1, 0, 1.5f, 0, 1, 0, 3.5f, 0, 1});
  Tensor<float> ref = Tensor<float>::from({3}, {0, 1, 2});
  pipeline::BoneDrift d = pipeline::bone_length_drift(m, s, ref);
  CHECK(d.bones == 2);
  CHECK(d.frames == 2);
  CHECK(d.mean_abs == doctest::Approx(0.125).epsilon(kHandExact));
  CHECK(d.max_abs == doctest::Approx(0.5).epsilon(kHandExact));
  CHECK(d.mean_rel == doctest::Approx(0.125 / 1.5).epsilon(kHandExact));
  CHECK(error_message([&] { pipeline::bone_length_drift(Tensor<float>({2, 4, 4}), s, ref); }).find("bone_length_drift") !=
        std::string::npos);

  model::VrnnConfig c;
  c.keypoints = 3;
  c.hidden = 16;
  c.latent = 4;
  c.mlp = 16;
  Rng r1(5), r2(5);
  model::Vrnn<float, model::RotationFkDecoder> fk(r1, c, s);
  model::Vrnn<float, model::PositionDecoder> pos(r2, c, s);
  Tensor<float> cond = Tensor<float>::from({2, 3, 4}, {0, 0, 0, 1, 0.3f, 0, 0, 1, 0.3f, 0.4f, 0, 1,  //
                                                       0, 0, 0, 1, 0.3f, 0, 0, 1, 0.3f, 0.4f, 0, 1});
  pipeline::GenerateOptions o;
  o.cond_frames = 2;
  o.gen_frames = 6;
  o.trajectories = 3;
  auto gf = pipeline::generate(fk, cond, o);
  auto gp = pipeline::generate(pos, cond, o);
  pipeline::BoneDrift df = pipeline::bone_length_drift(gf.gen, s, gf.lengths);
  pipeline::BoneDrift dp = pipeline::bone_length_drift(gp.gen, s, gp.lengths);
  CHECK(df.mean_ref_length == doctest::Approx(0.35).epsilon(kFkDriftRel));
  CHECK(df.max_rel <= kFkDriftRel);
  CHECK(dp.mean_rel > kPositionDriftRel);
  // Three FK samples from the prior differ.
  CHECK(pipeline::mean_pairwise_distance(gf.gen) > 0);
}

TEST_CASE("diversity and joint error: hand-made") {
  // Two samples, one frame, two joints: distances 1 and 3 -> mean 2; a third sample equal to the first
  // adds pairs with distances (0, 0) and (1, 3): mean over 3 pairs = (2 + 0 + 2) / 3.
  Tensor<float> a = Tensor<float>::from({2, 1, 2, 3}, {0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 3, 0});
  CHECK(pipeline::mean_pairwise_distance(a) == doctest::Approx(2.0).epsilon(kHandExact));
  Tensor<float> b = Tensor<float>::from({3, 1, 2, 3}, {0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 3, 0, 0, 0, 0, 0, 0, 0});
  CHECK(pipeline::mean_pairwise_distance(b) == doctest::Approx(4.0 / 3).epsilon(kHandExact));
  Tensor<float> one = Tensor<float>::from({1, 1, 2, 3}, {0, 0, 0, 1, 1, 1});
  CHECK(pipeline::mean_pairwise_distance(one) == 0.0);
  // Joint error over the masked frames only.
  Tensor<float> p = Tensor<float>::from({2, 1, 4}, {0, 0, 0, 1, 0, 0, 0, 1});
  Tensor<float> q = Tensor<float>::from({2, 1, 4}, {0, 2, 0, 1, 0, 0, 5, 1});
  CHECK(pipeline::mean_joint_error(p, q, {1, 0}) == doctest::Approx(2.0).epsilon(kHandExact));
  CHECK(pipeline::mean_joint_error(p, q, {1, 1}) == doctest::Approx(3.5).epsilon(kHandExact));
  CHECK(std::isnan(pipeline::mean_joint_error(p, q, {0, 0})));
  CHECK(pipeline::keypoint_extent(q) == doctest::Approx(5.0).epsilon(kHandExact));
}

TEST_CASE("voxel changes: cells that flip between consecutive frames") {
  // Three frames of 2x2x2: frame 1 adds a cell, frame 2 moves it (one off, one on) -> 1 + 2 = 3.
  Tensor<float> v = Tensor<float>::zeros({3, 2, 2, 2});
  v[0] = 1;
  v[8 + 0] = 1, v[8 + 3] = 0.7f;
  v[16 + 0] = 1, v[16 + 5] = 0.9f;
  CHECK(pipeline::voxel_changes(v) == 3);
  Tensor<float> still = Tensor<float>::ones({4, 2, 2, 2});
  CHECK(pipeline::voxel_changes(still) == 0);
}

TEST_CASE("voxels back to input points: bin centres through the clip normalization") {
  Sequence seq = robot_clip(2);
  const int G = 32;
  pipeline::PreparedClip c = pipeline::prepare_clip(seq, {0, 1}, G);
  Tensor<float> pts = pipeline::voxels_to_input_points(c.vox.data(), G, c.norm);
  REQUIRE(pts.dim(0) > 0);
  // Every point re-voxelizes into an occupied cell of the same frame.
  Points p(pts.dim(0), 3);
  std::copy_n(pts.data(), pts.numel(), p.data());
  Points q = c.norm.to_normalized(p);
  for (index_t i = 0; i < q.rows(); ++i) {
    const int x = voxel_cell(q(i, 0), G), y = voxel_cell(q(i, 1), G), z = voxel_cell(q(i, 2), G);
    CHECK(c.vox[(index_t(x) * G + y) * G + z] == 1.0f);
  }
}
