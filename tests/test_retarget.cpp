// pipeline/retarget.hpp with tiny untrained models: both rotation sources end to end (shapes, intensities,
// output in the target's own coordinates and units, target bone lengths with the source's bone
// directions, a static source gives static frames, determinism), the glTF export of the result, the
// file-level entry point on real stage-1 and stage-2 run folders, and every bad-input error.
// (The LBS and weights themselves are tested on plain tensors in test_skinning.cpp.)
#include <marionette/data/synth.hpp>
#include <marionette/pipeline/export.hpp>
#include <marionette/pipeline/retarget.hpp>

#include <unistd.h>

#include <cstdlib>
#include <fstream>

#include "model_testing.hpp"
#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
constexpr double kFloatRel = 1e-4;     // lengths and directions after float maps and float rotations (relative)
constexpr double kOrthonormal = 1e-5;  // R R^T = I for decoded float rotations
constexpr double kInBox = 1e-3;        // clipped joints lie in the grid cube (target units, cube edge ~125)
constexpr int K = 6;

model::DetectorConfig tiny_detector() {
  model::DetectorConfig c = tiny_detector_config();
  c.keypoints = K;
  return c;
}
const pipeline::SkeletonModel<float>& detector() {
  static Rng rng(11);
  static pipeline::SkeletonModel<float> m(rng, tiny_detector());
  return m;
}
Skeleton chain(int n) {
  Skeleton s;
  for (int k = 0; k < n; ++k) {
    s.parents.push_back(k - 1);
    s.order.push_back(k);
    s.names.push_back("j" + std::to_string(k));
  }
  return s;
}
pipeline::Stage2Options tiny_dynamics(int k, const std::string& decoder = "rotation_fk") {
  pipeline::Stage2Options o;
  o.vrnn.keypoints = k;
  o.vrnn.hidden = 16;
  o.vrnn.latent = 4;
  o.vrnn.mlp = 16;
  o.decoder = decoder;
  return o;
}
const pipeline::DynamicsModel& dynamics() {
  static Rng rng(12);
  static pipeline::DynamicsModel dm(tiny_dynamics(K), chain(K), rng);
  return dm;
}
Sequence source(int frames = 5) { return synthesize(Body::Humanoid, "walk", frames, 1500, 1).seq; }

// A target in other units and far away: a triangulated cylinder of radius 10 and height 100 at (1000, 0, -500).
Mesh target_mesh() {
  const int rings = 11, seg = 8;
  Mesh m;
  m.vertices.resize(rings * seg, 3);
  m.faces.resize((rings - 1) * seg * 2, 3);
  for (int r = 0; r < rings; ++r)
    for (int s = 0; s < seg; ++s) {
      const double a = 2 * M_PI * s / seg;
      m.vertices.row(r * seg + s) << float(1000 + 10 * std::cos(a) + 3 * r), float(10 * r), float(-500 + 10 * std::sin(a));
      if (r + 1 < rings) {
        const int i = r * seg + s, j = r * seg + (s + 1) % seg;
        m.faces.row(2 * i) << i, i + seg, j;
        m.faces.row(2 * i + 1) << j, i + seg, j + seg;
      }
    }
  return m;
}
Eigen::Vector3d xyz4(const Tensor<float>& t, index_t row) { return Eigen::Vector3d(t[4 * row], t[4 * row + 1], t[4 * row + 2]); }

// Bone lengths of the result's joints are the target's, bone directions the source's (no clipping).
void check_bones(const pipeline::RetargetResult& r, bool directions_from_source) {
  const index_t T = r.frames();
  const Skeleton& s = r.skeleton;
  for (index_t t = 0; t < T; ++t)
    for (index_t k = 0; k < K; ++k) {
      const int p = s.parents[std::size_t(k)];
      if (p < 0) continue;
      const Eigen::Vector3d b = xyz4(r.joints, t * K + k) - xyz4(r.joints, t * K + p);
      const Eigen::Vector3d tb = xyz4(r.target_keypoints, k) - xyz4(r.target_keypoints, p);
      CHECK(std::abs(b.norm() - tb.norm()) <= kFloatRel * tb.norm());
      if (directions_from_source) {
        const Eigen::Vector3d sb = xyz4(r.source_keypoints, t * K + k) - xyz4(r.source_keypoints, t * K + p);
        CHECK((b.normalized() - sb.normalized()).norm() < kFloatRel);
      }
    }
}
}  // namespace

TEST_CASE("retarget (keypoint rotations): the target's bone lengths with the source's bone directions, in target units") {
  const Sequence src = source();
  const Mesh tgt = target_mesh();
  pipeline::RetargetOptions o;
  o.rotations = "keypoints";
  o.clip = false;
  const pipeline::RetargetResult r = pipeline::retarget(detector(), chain(K), src, tgt, o);
  const index_t T = 5, V = tgt.vertices.rows();
  REQUIRE(r.vertices.shape() == Shape({T, V, 3}));
  CHECK(r.faces == tgt.faces);
  CHECK(r.source_frames == std::vector<int>({0, 1, 2, 3, 4}));
  CHECK(r.frame_time == src.frame_time);
  for (float v : r.vertices) CHECK(std::isfinite(v));
  check_skin_weights(r.weights, V, K, "test");
  CHECK(r.weights.influences() == 2);
  // Intensities: every frame's and the target's are the source's frame 0.
  for (index_t t = 0; t < T; ++t)
    for (index_t k = 0; k < K; ++k) {
      CHECK(r.joints[(t * K + k) * 4 + 3] == r.source_keypoints[k * 4 + 3]);
      CHECK(r.source_keypoints[(t * K + k) * 4 + 3] == r.source_keypoints[k * 4 + 3]);
    }
  for (index_t k = 0; k < K; ++k) CHECK(r.target_keypoints[4 * k + 3] == r.source_keypoints[4 * k + 3]);
  // R^tgt = I and the rotation LBS applies is R^s.
  CHECK(max_abs_diff(r.target_rotations, identity_rotations(K)) == 0.0f);
  CHECK(max_abs_diff(r.rotations, r.source_rotations) == 0.0f);
  check_bones(r, true);
  // The target is ~100 units tall at x ~ 1000: the joints and the mesh stay in those units.
  for (index_t i = 0; i < T * K; ++i) CHECK(std::abs(r.joints[4 * i] - 1000) < 200);
  for (index_t i = 0; i < T * V; ++i) CHECK(std::abs(r.vertices[3 * i] - 1000) < 400);

  // root = relative: frame 0's root is the target's own root.
  o.root = "relative";
  const pipeline::RetargetResult rel = pipeline::retarget(detector(), chain(K), src, tgt, o);
  CHECK((xyz4(rel.joints, 0) - xyz4(rel.target_keypoints, 0)).norm() <= kFloatRel * 100);
  check_bones(rel, true);

  // Clipped (the default): every joint inside the target-unit image of the network's [-1, 1] cube.
  o.root = "source";
  o.clip = true;
  const pipeline::RetargetResult c = pipeline::retarget(detector(), chain(K), src, tgt, o);
  const int G = c.grid;
  const Eigen::Vector3d lo = c.target_norm.from_normalized(Eigen::Vector3d(Eigen::Vector3d::Constant(pipeline::linspace_to_normalized(-1, G))));
  const Eigen::Vector3d hi = c.target_norm.from_normalized(Eigen::Vector3d(Eigen::Vector3d::Constant(pipeline::linspace_to_normalized(1, G))));
  for (index_t i = 0; i < T * K; ++i)
    for (int d = 0; d < 3; ++d) {
      CHECK(c.joints[4 * i + d] >= lo[d] - kInBox);
      CHECK(c.joints[4 * i + d] <= hi[d] + kInBox);
    }
}

TEST_CASE("retarget: a static source gives identical frames; frame(t) is the mesh of frame t") {
  Sequence still = source(1);
  still.frames = {still.frames[0], still.frames[0], still.frames[0]};
  pipeline::RetargetOptions o;
  o.rotations = "keypoints";
  const pipeline::RetargetResult r = pipeline::retarget(detector(), chain(K), still, target_mesh(), o);
  const index_t V = r.vertices.dim(1);
  for (index_t t = 1; t < 3; ++t)
    for (index_t i = 0; i < V * 3; ++i) CHECK(r.vertices[t * V * 3 + i] == r.vertices[i]);
  const Mesh m = r.frame(2);
  CHECK(m.faces == r.faces);
  CHECK(m.vertices(V - 1, 2) == r.vertices[(2 * V + V - 1) * 3 + 2]);
  CHECK(error_message([&] { r.frame(3); }).find("frame 3 out of range (3 frames)") != std::string::npos);
}

TEST_CASE("retarget (VRNN rotations): decoded rotations, target bone lengths along R^s o_k, seeded; glTF export") {
  const Sequence src = source();
  const Mesh tgt = target_mesh();
  pipeline::RetargetOptions o;
  o.clip = false;
  const pipeline::DynamicsModel& dm = dynamics();
  const pipeline::RetargetResult r = pipeline::retarget(dm, detector(), src, tgt, o);
  const index_t T = 5;
  REQUIRE(r.source_rotations.shape() == Shape({T, K, 3, 3}));
  REQUIRE(r.target_rotations.shape() == Shape({K, 3, 3}));
  auto mat = [](const Tensor<float>& t, index_t i) {
    Eigen::Matrix3d R;
    for (int a = 0; a < 3; ++a)
      for (int b = 0; b < 3; ++b) R(a, b) = t[9 * i + 3 * a + b];
    return R;
  };
  for (index_t i = 0; i < T * K; ++i) {
    const Eigen::Matrix3d Rs = mat(r.source_rotations, i), Rt = mat(r.target_rotations, i % K);
    CHECK((Rs * Rs.transpose() - Eigen::Matrix3d::Identity()).norm() < kOrthonormal);
    CHECK((mat(r.rotations, i) - Rs * Rt.transpose()).norm() < kOrthonormal);
  }
  check_bones(r, false);
  // Each bone points along R^s_{t,k} o_k (the frozen random direction), as FK builds it.
  for (index_t t = 0; t < T; ++t)
    for (index_t k = 1; k < K; ++k) {
      const Eigen::Vector3d o_k(dm.offset_param()[3 * k], dm.offset_param()[3 * k + 1], dm.offset_param()[3 * k + 2]);
      const Eigen::Vector3d b = xyz4(r.joints, t * K + k) - xyz4(r.joints, t * K + k - 1);
      CHECK((b.normalized() - (mat(r.source_rotations, t * K + k) * o_k).normalized()).norm() < kFloatRel);
    }
  // Seeded: the same seed gives the same motion, another seed another posterior draw.
  const pipeline::RetargetResult again = pipeline::retarget(dm, detector(), src, tgt, o);
  CHECK(max_abs_diff(again.vertices, r.vertices) == 0.0f);
  o.seed = 7;
  CHECK(max_abs_diff(pipeline::retarget(dm, detector(), src, tgt, o).vertices, r.vertices) > 0.0f);

  // The glTF scene animates joint k by the global map x -> rotations_k (x - mu^tgt_k) + mu'_k from an
  // unrotated bind pose (gltf_lbs_scene, whose skinning test_gltf checks); that is the same LBS.
  Tensor<float> vin({tgt.vertices.rows(), 3});
  std::copy_n(tgt.vertices.data(), vin.numel(), vin.data());
  const Tensor<float> same = linear_blend_skinning(vin, r.weights, r.target_keypoints, identity_rotations(K), r.joints, r.rotations);
  CHECK(rel_max_diff(same, r.vertices) < kFloatRel);
  // glTF: a skinned mesh with K joints and the T frames.
  // MARIONETTE_GLTF_TEST_OUT=DIR keeps the file for tools/validate_gltf.sh.
  const char* keep = std::getenv("MARIONETTE_GLTF_TEST_OUT");
  const std::string dir = keep ? std::string(keep) + "/retarget" : temp_dir("retarget_gltf");
  std::filesystem::create_directories(dir);
  pipeline::write_retarget_gltf(dir + "/r.gltf", r);
  std::ifstream f(dir + "/r.gltf");
  const nlohmann::json g = nlohmann::json::parse(f);
  CHECK(g["nodes"].size() == std::size_t(K + 1));
  CHECK(g["skins"][0]["joints"].size() == std::size_t(K));
  CHECK(g["meshes"][0]["primitives"][0]["attributes"].contains("NORMAL"));
  const std::size_t pos = g["meshes"][0]["primitives"][0]["attributes"]["POSITION"];
  CHECK(g["accessors"][pos]["count"] == tgt.vertices.rows());
  const std::size_t in = g["animations"][0]["samplers"][0]["input"];
  CHECK(g["accessors"][in]["count"] == T);
  CHECK(std::filesystem::file_size(dir + "/r.bin") == g["buffers"][0]["byteLength"].get<std::uintmax_t>());
  if (!keep) std::filesystem::remove_all(dir);
}

TEST_CASE("detect_source: one normalization over the whole source; windows of the detector only past source_window") {
  const Sequence src = source();
  const std::vector<int> frames = {0, 1, 2, 3, 4};
  const pipeline::DetectedClip whole = pipeline::detect_clip(detector(), src, frames);
  const pipeline::DetectedClip same = pipeline::detect_source(detector(), src, frames, 5);
  CHECK(max_abs_diff(same.keypoints, whole.keypoints) == 0.0f);
  const pipeline::DetectedClip win = pipeline::detect_source(detector(), src, frames, 2);
  REQUIRE(win.keypoints.shape() == whole.keypoints.shape());
  CHECK(win.norm.bmin == whole.norm.bmin);
  CHECK(win.norm.L == whole.norm.L);
  CHECK(win.frames == frames);
  for (float v : win.keypoints) CHECK(std::isfinite(v));
  pipeline::RetargetOptions o;
  o.rotations = "keypoints";
  o.source_window = 2;
  CHECK(pipeline::retarget(detector(), chain(K), src, target_mesh(), o).vertices.dim(0) == 5);
}

TEST_CASE("joint_motion_from_keypoints (the glTF proxy's rotations) gives skeleton.bvh's local rotations") {
  // A branching humanoid with noisy keypoints: Kabsch at the hips and the chest, shortest arcs elsewhere.
  const SynthClip c = synthesize(Body::Humanoid, "jump", 6, 10, 4);
  const index_t T = c.gt.joints.dim(0), J = c.gt.joints.dim(1);
  Rng rng(8);
  Tensor<float> kp({T, J, 4});
  for (index_t i = 0; i < T * J; ++i) {
    for (int d = 0; d < 3; ++d) kp[4 * i + d] = c.gt.joints[3 * i + d] + float(rng.uniform(-0.02, 0.02));
    kp[4 * i + 3] = 1.0f;
  }
  PrunedSkeleton ps;
  ps.skeleton.parents = c.gt.parents;
  ps.skeleton.order = tree_order(c.gt.parents, "test");
  ps.skeleton.root = ps.skeleton.order[0];
  ps.skeleton.names = c.gt.names;
  for (index_t j = 0; j < J; ++j) ps.kept.push_back(int(j));
  const int rest = 2;
  const BvhMotion bvh = pipeline::keypoints_to_bvh(kp, ps, rest, c.seq.frame_time);
  const JointMotion jm = joint_motion_from_keypoints(kp, c.gt.parents, rest);
  const std::vector<int> off = bvh_channel_offsets(bvh);
  for (index_t t = 0; t < T; ++t)
    for (std::size_t i = 0; i < ps.skeleton.order.size(); ++i) {
      const int j = ps.skeleton.order[i];  // the BVH file lists joints in FK order
      std::vector<double> vals;  // frames is column-major: gather the joint's channels
      for (std::size_t ch = 0; ch < bvh.joints[i].channels.size(); ++ch) vals.push_back(bvh.frames(t, off[i] + int(ch)));
      const Eigen::Matrix3d B = bvh_local_rotation(bvh.joints[i], vals.data());
      const float* q = jm.rotations.data() + (t * J + j) * 4;
      const Eigen::Matrix3d G = Eigen::Quaterniond(q[3], q[0], q[1], q[2]).toRotationMatrix();
      CHECK((B - G).norm() < kOrthonormal);
    }
}

TEST_CASE("retarget: bad input gives clear errors") {
  const Sequence src = source(3);
  const Mesh tgt = target_mesh();
  pipeline::RetargetOptions kp;
  kp.rotations = "keypoints";
  auto msg = [&](auto&& f) { return error_message(f); };
  CHECK(msg([&] { pipeline::retarget(detector(), chain(K), src, Mesh{}, kp); }).find("the target mesh has no vertices") !=
        std::string::npos);
  Mesh nan = tgt;
  nan.vertices(4, 1) = std::numeric_limits<float>::quiet_NaN();
  CHECK(msg([&] { pipeline::retarget(detector(), chain(K), src, nan, kp); }).find("non-finite") != std::string::npos);
  Mesh bad_face = tgt;
  bad_face.faces(0, 2) = 1000;
  CHECK(msg([&] { pipeline::retarget(detector(), chain(K), src, bad_face, kp); }).find("face 0 refers to vertex 1000 of 88") !=
        std::string::npos);
  // A skeleton whose K differs from the model's; a dynamics model of another K; the wrong decoder.
  CHECK(msg([&] { pipeline::retarget(detector(), chain(K + 1), src, tgt, kp); })
            .find("the skeleton has 7 joints but the stage-1 model has K = 6 keypoints") != std::string::npos);
  Rng rng(3);
  const pipeline::DynamicsModel small(tiny_dynamics(3), chain(3), rng);
  CHECK(msg([&] { pipeline::retarget(small, detector(), src, tgt); })
            .find("the dynamics model has K = 3 keypoints but the stage-1 model has K = 6") != std::string::npos);
  const pipeline::DynamicsModel baseline(tiny_dynamics(K, "position"), chain(K), rng);
  CHECK(msg([&] { pipeline::retarget(baseline, detector(), src, tgt); }).find("'position' decoder (the VRNN baseline)") !=
        std::string::npos);
  pipeline::RetargetOptions vr;
  CHECK(msg([&] { pipeline::retarget(detector(), chain(K), src, tgt, vr); }).find("rotations = vrnn needs a dynamics (stage-2) model") !=
        std::string::npos);
  // Options.
  pipeline::RetargetOptions o = kp;
  o.rotations = "euler";
  CHECK(msg([&] { pipeline::retarget(detector(), chain(K), src, tgt, o); }).find("rotations must be vrnn or keypoints, got 'euler'") !=
        std::string::npos);
  o = kp;
  o.root = "floor";
  CHECK(msg([&] { pipeline::retarget(detector(), chain(K), src, tgt, o); }).find("root must be source or relative") != std::string::npos);
  o = kp;
  o.target_scale = 0;
  CHECK(msg([&] { pipeline::retarget(detector(), chain(K), src, tgt, o); }).find("target_scale 0 must be in (0, 1]") != std::string::npos);
  o = kp;
  o.source_start = 3;
  CHECK(msg([&] { pipeline::retarget(detector(), chain(K), src, tgt, o); }).find("source_start 3 is out of range for a source of 3 frames") !=
        std::string::npos);
  CHECK(msg([&] { pipeline::retarget(detector(), chain(K), Sequence{}, tgt, kp); }).find("0 frame(s), but at least 1 are needed") !=
        std::string::npos);
}

TEST_CASE("retarget_files: stage-1 and stage-2 run folders, source and target files; wrong stage and bad files") {
  const std::string dir = temp_dir("retarget_files"), s1 = dir + "/s1", s2 = dir + "/s2";
  std::filesystem::create_directories(dir);
  const std::vector<Sequence> data = {synthesize(Body::Robot, "wave", 8, 1500, 2).seq};
  pipeline::Stage1Options o1;
  o1.detector = tiny_detector();
  o1.keypoints_override = K;
  o1.clip_len = 4;
  o1.steps = 1;
  o1.quiet = true;
  pipeline::train_stage1(data, o1, s1);
  pipeline::Stage2Options o2 = tiny_dynamics(0);
  o2.clip_len = 4;
  o2.cond_len = 2;
  o2.batch = 1;
  o2.steps = 1;
  o2.quiet = true;
  pipeline::train_stage2(data, s1, o2, s2);

  // The source as a .npy (T, N, 3), the target as .obj and .ply.
  const Sequence src = source(4);
  Tensor<float> pts({4, index_t(src.frames[0].rows()), 3});
  for (index_t t = 0; t < 4; ++t) std::copy_n(src.frames[std::size_t(t)].data(), pts.dim(1) * 3, pts.data() + t * pts.dim(1) * 3);
  write_npy(dir + "/src.npy", pts);
  const Mesh tgt = target_mesh();
  write_obj(dir + "/tgt.obj", tgt);
  PlyWriteOptions po;
  po.faces = tgt.faces;
  write_ply(dir + "/tgt.ply", tgt.vertices, po);

  pipeline::RetargetOptions kp;
  kp.rotations = "keypoints";
  const pipeline::RetargetResult a = pipeline::retarget_files(s1, dir + "/src.npy", dir + "/tgt.obj", kp);
  CHECK(a.vertices.shape() == Shape({4, tgt.vertices.rows(), 3}));
  CHECK(a.skeleton.size() == K);
  const pipeline::RetargetResult b = pipeline::retarget_files(s2, dir + "/src.npy", dir + "/tgt.ply");  // rotations = vrnn
  CHECK(b.vertices.shape() == Shape({4, tgt.vertices.rows(), 3}));
  CHECK(b.faces == tgt.faces);
  const pipeline::RetargetResult c = pipeline::retarget_files(s2, dir + "/src.npy", dir + "/tgt.obj", kp);  // stage 2, keypoint rotations
  CHECK(c.skeleton.parents == b.skeleton.parents);

  // The wrong stage, not a checkpoint, missing and wrong files.
  CHECK(error_message([&] { pipeline::retarget_files(s1, dir + "/src.npy", dir + "/tgt.obj"); })
            .find("is a stage-1 (skeleton) checkpoint; rotations = vrnn needs a stage-2 (dynamics) run") != std::string::npos);
  CHECK(error_message([&] { pipeline::retarget_files(dir + "/none", dir + "/src.npy", dir + "/tgt.obj", kp); })
            .find("none: no such checkpoint") != std::string::npos);
  CHECK(error_message([&] { pipeline::retarget_files(dir + "/src.npy", dir + "/src.npy", dir + "/tgt.obj", kp); }).find("src.npy") !=
        std::string::npos);
  CHECK(error_message([&] { pipeline::retarget_files(s1, dir + "/src.npy", dir + "/tgt.xyz", kp); }).find("no such target mesh file") !=
        std::string::npos);
  { std::ofstream(dir + "/tgt.xyz") << "0 0 0\n"; }
  CHECK(error_message([&] { pipeline::retarget_files(s1, dir + "/src.npy", dir + "/tgt.xyz", kp); })
            .find("the target must be an .obj or .ply mesh, got '.xyz'") != std::string::npos);
  { std::ofstream(dir + "/empty.obj") << "# nothing\n"; }
  CHECK(error_message([&] { pipeline::retarget_files(s1, dir + "/src.npy", dir + "/empty.obj", kp); })
            .find("empty.obj: the target mesh has no vertices") != std::string::npos);
  std::filesystem::remove_all(dir);
}
