// io/scene.hpp and io/assimp_scene.hpp: posing a rigged, animated character (keys interpolated and held,
// T * R * S locals, parents first), skinning (normalized weights, unweighted vertices on their node), the
// bones as ground-truth joints, and sampling into a sequence; then, when the build has assimp, our own glTF
// writer's skinned arm read back through assimp poses exactly as our LBS, a real character of Debian's
// assimp-testmodels (BCN_Epileptic.X) comes out as a rigid skeleton inside its surface, and bad files are
// refused with their name.
#include <marionette/geometry/skinning.hpp>
#include <marionette/io/gltf.hpp>
#include <marionette/io/scene.hpp>
#if MARIONETTE_HAVE_ASSIMP
#include <marionette/io/assimp_scene.hpp>
#endif

#include <filesystem>
#include <fstream>

#include "mesh_testing.hpp"
#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
namespace fs = std::filesystem;

Eigen::Matrix4d translation(double x, double y, double z) {
  Eigen::Matrix4d M = Eigen::Matrix4d::Identity();
  M.block<3, 1>(0, 3) = Eigen::Vector3d(x, y, z);
  return M;
}
Eigen::Quaterniond about(const Eigen::Vector3d& axis, double deg) {
  return Eigen::Quaterniond(Eigen::AngleAxisd(deg * M_PI / 180, axis.normalized()));
}

// root (at (1,0,0)) -> helper (no bone; turned 90 degrees about z, one unit up) -> bone "arm", whose channel
// turns it from 0 to 90 degrees about x over ticks 0..10 and keys no position; a second bone "hand" one
// unit along the arm. A 4-vertex mesh hangs from the root: vertex 0 on the arm, 1 half arm half hand,
// 2 on the hand with weights that do not sum to 1, 3 with no weight.
SceneRig toy_rig() {
  SceneRig r;
  r.source = "toy";
  r.node_names = {"root", "helper", "arm", "hand"};
  r.node_parents = {-1, 0, 1, 2};
  r.node_rest = {translation(1, 0, 0), translation(0, 1, 0), translation(0, 0, 0), translation(0, 1, 0)};
  r.node_rest[1].block<3, 3>(0, 0) = about(Eigen::Vector3d::UnitZ(), 90).toRotationMatrix();
  r.channels.resize(4);
  r.channels[2].rotation = {{0, Eigen::Quaterniond::Identity()}, {10, about(Eigen::Vector3d::UnitX(), 90)}};
  r.start = 0;
  r.end = 10;
  r.ticks_per_second = 5;  // 2 seconds
  SceneMesh m;
  m.name = "toy";
  m.node = 0;
  m.vertices.resize(4, 3);
  m.vertices << 0, 0.5f, 0, 0, 1, 0, 0, 1.5f, 0, 0.2f, 0, 0;  // in the root's frame
  m.faces.resize(2, 3);
  m.faces << 0, 1, 2, 0, 2, 3;
  // Bind pose = the rest pose at tick 0; offset = inverse of the bone's global bind transform, which
  // expressed in the mesh's (root's) frame is the product of the locals below the root.
  const std::vector<Eigen::Matrix4d> G0 = pose_nodes(r, 0);
  for (int node : {2, 3}) {
    SceneBone b;
    b.node = node;
    b.offset = (G0[std::size_t(node)].inverse() * G0[0]);
    m.bones.push_back(b);
  }
  m.bones[0].weights = {{0, 1.0f}, {1, 0.5f}};
  m.bones[1].weights = {{1, 0.5f}, {2, 0.25f}};  // vertex 2: weight 0.25 alone, normalized to 1
  r.meshes.push_back(m);
  validate_rig(r);
  return r;
}

Eigen::Vector3d origin(const Eigen::Matrix4d& M) { return M.block<3, 1>(0, 3); }
}  // namespace

TEST_CASE("pose_nodes: keys interpolate by slerp, hold outside their range; other nodes keep their rest") {
  const SceneRig r = toy_rig();
  const Eigen::Vector3d up(0, 1, 0);  // the helper's offset; its 90-degree turn about z maps x to y, y to -x
  for (double t : {-3.0, 0.0, 2.5, 5.0, 10.0, 14.0}) {
    const std::vector<Eigen::Matrix4d> G = pose_nodes(r, t);
    const double deg = 90 * std::clamp(t, 0.0, 10.0) / 10;
    // The arm's pivot does not move (its channel keys no position, so its rest translation 0 stays).
    CHECK((origin(G[2]) - Eigen::Vector3d(1, 1, 0)).norm() < tol::kExactDouble);
    // The hand's pivot: one unit along the arm's y, which the channel turns by deg about the arm's x (the
    // root's y, after the helper's turn), then the helper's turn maps the arm's y to the root's -x.
    const Eigen::Vector3d local_hand = about(Eigen::Vector3d::UnitX(), deg) * up;
    const Eigen::Vector3d expect = Eigen::Vector3d(1, 1, 0) + about(Eigen::Vector3d::UnitZ(), 90) * local_hand;
    INFO("t " << t);
    CHECK((origin(G[3]) - expect).norm() < 1e-12);
  }
  // A channel that keys only a position keeps the rest rotation and scale.
  SceneRig s = toy_rig();
  s.channels[1].position = {{0, Eigen::Vector3d(0, 2, 0)}, {10, Eigen::Vector3d(0, 4, 0)}};
  const std::vector<Eigen::Matrix4d> G = pose_nodes(s, 5);
  CHECK((G[1].block<3, 3>(0, 0) - about(Eigen::Vector3d::UnitZ(), 90).toRotationMatrix()).norm() < 1e-12);
  CHECK((origin(G[1]) - Eigen::Vector3d(1, 3, 0)).norm() < 1e-12);
}

TEST_CASE("skinned_mesh: normalized weights; an unweighted vertex follows its mesh's node; bones are the joints") {
  const SceneRig r = toy_rig();
  // At the bind pose every vertex is where the mesh puts it, moved by the root.
  const Mesh m0 = skinned_mesh(r, pose_nodes(r, 0));
  REQUIRE(m0.vertices.rows() == 4);
  for (int v = 0; v < 4; ++v)
    CHECK((m0.vertices.row(v).cast<double>() - r.meshes[0].vertices.row(v).cast<double>() - Eigen::RowVector3d(1, 0, 0)).norm() <
          tol::kFloatExact);
  // At the end the arm has turned 90 degrees: vertex 0 rides the arm, 2 the hand (its lone 0.25 weight
  // normalized), 1 the mean of both (the same point: the arm is rigid here), 3 stays with the root.
  const std::vector<Eigen::Matrix4d> G = pose_nodes(r, 10);
  const Mesh m = skinned_mesh(r, G);
  auto bone_point = [&](int node, const Eigen::Vector3d& bind_world) {  // a bind-pose point carried by a bone
    const Eigen::Matrix4d M = G[std::size_t(node)] * pose_nodes(r, 0)[std::size_t(node)].inverse();
    return Eigen::Vector3d(M.block<3, 3>(0, 0) * bind_world + M.block<3, 1>(0, 3));
  };
  CHECK((m.vertices.row(0).cast<double>().transpose() - bone_point(2, {1, 0.5, 0})).norm() < tol::kFloatExact);
  CHECK((m.vertices.row(2).cast<double>().transpose() - bone_point(3, {1, 1.5, 0})).norm() < tol::kFloatExact);
  const Eigen::Vector3d half = 0.5 * (bone_point(2, {1, 1, 0}) + bone_point(3, {1, 1, 0}));
  CHECK((m.vertices.row(1).cast<double>().transpose() - half).norm() < tol::kFloatExact);
  CHECK((m.vertices.row(3).cast<double>() - Eigen::RowVector3d(1.2, 0, 0)).norm() < tol::kFloatExact);
  CHECK(m.faces(1, 2) == 3);
  // The joints: arm and hand (root and helper deform nothing); the arm's nearest bone ancestor is none.
  const SceneJoints j = scene_joints(r);
  CHECK(j.nodes == std::vector<int>({2, 3}));
  CHECK(j.parents == std::vector<int>({-1, 0}));
  CHECK(j.names == std::vector<std::string>({"arm", "hand"}));
  // Excluded bones leave the joints; a child re-hangs from the nearest kept bone above it (none here).
  const SceneJoints h = scene_joints(r, "^ar");
  CHECK(h.nodes == std::vector<int>({3}));
  CHECK(h.parents == std::vector<int>({-1}));
  expect_error([&] { scene_joints(r, "(arm"); }, {"toy: the bone pattern '(arm' is not a regular expression"});
  SceneSampling all;
  all.exclude = "a";
  expect_error([&] { sample_scene(r, all); }, {"every bone matches the excluded pattern 'a'"});
}

TEST_CASE("sample_scene: frames over the key range at fps, the bone pivots, surface samples, seeded") {
  const SceneRig r = toy_rig();
  SceneSampling s;
  s.fps = 10;  // 2 seconds -> 21 frames
  s.points = 50;
  const SceneClip c = sample_scene(r, s);
  REQUIRE(c.seq.frames.size() == 21);
  CHECK(c.seq.frame_time == doctest::Approx(0.1));
  REQUIRE(c.gt.joints.shape() == Shape({21, 2, 3}));
  for (index_t t = 0; t < 21; ++t) {
    const std::vector<Eigen::Matrix4d> G = pose_nodes(r, double(t) / 10 * 5);
    for (int j = 0; j < 2; ++j)
      for (int d = 0; d < 3; ++d) CHECK(c.gt.joints[(t * 2 + j) * 3 + d] == float(G[std::size_t(2 + j)](d, 3)));
    CHECK(c.seq.frames[std::size_t(t)].rows() == 50);
  }
  // Samples lie on the posed triangles: here every frame's mesh is planar at z = 0 until the arm turns, so
  // check the first frame's points against the plane and the box of its vertices.
  for (index_t i = 0; i < 50; ++i) CHECK(std::abs(c.seq.frames[0](i, 2)) < tol::kFloatExact);
  const SceneClip again = sample_scene(r, s);
  CHECK(again.seq.frames[7] == c.seq.frames[7]);
  s.seed = 1;
  CHECK(!(sample_scene(r, s).seq.frames[7] == c.seq.frames[7]));
  s.frames = 3;
  s.points = 0;  // the skinned vertices themselves
  const SceneClip v = sample_scene(r, s);
  CHECK(v.seq.frames.size() == 3);
  CHECK(v.seq.frames[0].rows() == 4);
  // A range of the timeline (from/to, seconds on the animation's clock): the frames of the whole clip at the
  // same times, from `from` on; outside the keys it is an error.
  s.frames = 0;
  s.points = 50;
  s.from = 0.5;  // tick 2.5: frame 5 of the whole clip
  s.to = 1.25;   // frames 5..12
  const SceneClip cut = sample_scene(r, s);
  REQUIRE(cut.seq.frames.size() == 8);
  for (index_t t = 0; t < 8; ++t)
    for (int k = 0; k < 6; ++k) CHECK(cut.gt.joints[t * 6 + k] == c.gt.joints[(t + 5) * 6 + k]);
  s.to = 2.5;
  expect_error([&] { sample_scene(r, s); },
               {"toy: the range 0.5 to 2.5 s is not within the animation's keys (0 to 2 s)"});
  s.from = 1.5, s.to = 1;
  expect_error([&] { sample_scene(r, s); }, {"the range 1.5 to 1 s"});
  s.from = s.to = -1;
  // Bad settings and rigs name the source.
  s.fps = 0;
  expect_error([&] { sample_scene(r, s); }, {"toy: frames per second"});
  SceneRig bad = toy_rig();
  bad.meshes[0].bones[0].weights.push_back({9, 1.0f});
  expect_error([&] { validate_rig(bad); }, {"weighs vertex 9 of 4"});
  bad = toy_rig();
  bad.node_parents[1] = 2;
  expect_error([&] { validate_rig(bad); }, {"parents must come first"});
  bad = toy_rig();
  bad.meshes[0].bones.clear();
  expect_error([&] { sample_scene(bad, SceneSampling{}); }, {"no mesh is skinned"});
}

#if MARIONETTE_HAVE_ASSIMP
TEST_CASE("assimp_rig: our glTF writer's skinned arm, read through assimp, poses as our LBS") {
  TempDir dir("scene_arm");
  Points p;
  Faces f;
  arm_cylinder(p, f);
  Tensor<float> pts({index_t(p.rows()), 3});
  std::copy(p.data(), p.data() + p.size(), pts.data());
  const Tensor<float> kp = arm_keypoints();
  const SkinWeights w = skin_weights(pts, kp, kArmParents);
  const index_t T = 4;
  Tensor<float> R, root;
  arm_motion(T, 17, 40, R, root);
  const Tensor<float> off = Tensor<float>::from({3, 3}, {0, 0, 0, 0, 1, 0, 0, 1, 0});
  const Tensor<float> mu = fk_joint_positions(root, R, off, kArmParents);
  const Tensor<float> lbs = linear_blend_skinning(pts, w, kp, identity_rotations(3), mu, R);
  const std::string path = dir.file("arm.gltf");
  write_gltf(path, gltf_lbs_scene(p, f, w, kArmParents, {"root", "elbow", "tip"}, kp, R, mu, 0.1));

  const SceneRig rig = assimp_rig(path);
  const SceneJoints j = scene_joints(rig);
  CHECK(j.names == std::vector<std::string>({"root", "elbow", "tip"}));
  CHECK(j.parents == kArmParents);
  SceneSampling s;
  s.fps = 10;  // the file's frame time 0.1 s
  s.points = 0;
  const SceneClip c = sample_scene(rig, s);
  REQUIRE(c.seq.frames.size() == std::size_t(T));
  const index_t V = p.rows();
  REQUIRE(c.seq.frames[0].rows() == V);  // assimp keeps the glTF's vertices in order
  for (index_t t = 0; t < T; ++t) {
    double err = 0, jerr = 0;
    for (index_t v = 0; v < V; ++v)
      for (int d = 0; d < 3; ++d) err = std::max(err, double(std::abs(c.seq.frames[std::size_t(t)](v, d) - lbs[(t * V + v) * 3 + d])));
    for (index_t k = 0; k < 3; ++k)
      for (int d = 0; d < 3; ++d) jerr = std::max(jerr, double(std::abs(c.gt.joints[(t * 3 + k) * 3 + d] - mu[(t * 3 + k) * 3 + d])));
    INFO("frame " << t << ": max |assimp pose - LBS| = " << err << ", joints " << jerr);
    CHECK(err < 1e-5);   // float file, coordinates ~2
    CHECK(jerr < 1e-5);
  }

  // A second node instancing the same skinned mesh (glTF ignores the transform of a skinned mesh's node, so it
  // is the same surface): read once, not twice.
  json doc = json::parse(std::ifstream(path));
  json twin = doc["nodes"][doc["scenes"][0]["nodes"][0].get<int>()];
  REQUIRE(twin.contains("skin"));
  twin["translation"] = json::array({5, 0, 0});
  doc["nodes"].push_back(twin);
  doc["scenes"][0]["nodes"].push_back(doc["nodes"].size() - 1);
  std::ofstream(path) << doc.dump();
  const SceneRig twice = assimp_rig(path);
  CHECK(twice.meshes.size() == 1);
  const SceneClip d = sample_scene(twice, s);
  REQUIRE(d.seq.frames.size() == std::size_t(T));
  REQUIRE(d.seq.frames[1].rows() == V);
  CHECK(d.seq.frames[1] == c.seq.frames[1]);
}

TEST_CASE("assimp_rig: a real character (BCN_Epileptic.X of assimp-testmodels) as a rigid skeleton in its surface") {
  const std::string path = "/usr/share/assimp/models/X/BCN_Epileptic.X";
  if (!fs::exists(path)) {
    MESSAGE("skipped: " << path << " not found (Debian package assimp-testmodels)");
    return;
  }
  const SceneRig rig = assimp_rig(path);
  CHECK(rig.animation_name == "Epileptisch");
  SceneSampling s;
  s.points = 4000;
  const SceneClip c = sample_scene(rig, s);
  CHECK(c.seq.frames.size() == 100);  // 3.3 s at 30 fps
  REQUIRE(c.gt.joints.dim(1) == 54);
  CHECK(c.gt.names[3] == "B_Knee_Left");
  CHECK(c.gt.parents[3] == 2);
  const index_t T = c.gt.joints.dim(0), J = 54;
  auto joint = [&](index_t t, index_t k) {
    const float* x = c.gt.joints.data() + (t * J + k) * 3;
    return Eigen::Vector3d(x[0], x[1], x[2]);
  };
  // The skeleton is rigid: every bone keeps its length over the clip (the FK is right), and the body moves.
  double worst_stretch = 0, travel = 0;
  for (index_t k = 0; k < J; ++k) {
    const int par = c.gt.parents[std::size_t(k)];
    const double len0 = par < 0 ? 0 : (joint(0, k) - joint(0, par)).norm();
    for (index_t t = 0; t < T; ++t) {
      travel = std::max(travel, (joint(t, k) - joint(0, k)).norm());  // (the clip loops: the last frame is the first)
      if (par >= 0) worst_stretch = std::max(worst_stretch, std::abs((joint(t, k) - joint(t, par)).norm() - len0));
    }
  }
  CHECK(worst_stretch < 1e-5);
  CHECK(travel > 0.5);  // measured 1.5 (the file's units, the body 1.8 tall)
  // The joints sit inside the skinned surface (the skinning agrees with the bones): every joint's nearest
  // surface sample is within 7% of the body's 1.8 height, and the median within 2%, in every tenth frame.
  std::vector<double> d;
  for (index_t t = 0; t < T; t += 10)
    for (index_t k = 0; k < J; ++k) {
      const Points& P = c.seq.frames[std::size_t(t)];
      double best = 1e30;
      for (index_t i = 0; i < P.rows(); ++i) best = std::min(best, (P.row(i).cast<double>().transpose() - joint(t, k)).norm());
      d.push_back(best);
    }
  std::sort(d.begin(), d.end());
  CHECK(d.back() < 0.07 * 1.8);
  CHECK(d[d.size() / 2] < 0.02 * 1.8);
  // Without the 18 face and hair bones: 36 joints, the neck's children still there, the same surface.
  s.exclude = "Lip|Jaw|Mouth|Eye|Cheek|PTail";
  s.frames = 2;
  const SceneClip b = sample_scene(rig, s);
  REQUIRE(b.gt.joints.dim(1) == 36);
  CHECK(b.gt.names.back() == "B_Neck");
  CHECK(b.seq.frames[1] == c.seq.frames[1]);
}

namespace {
// A minimal Blitz3D (.b3d) file: a root node with a triangle, and a child bone that weighs all three vertices
// and keys its position at frames 1, 2, 3 (x = 0, 1, 2; rotation and scale the identity) under an ANIM chunk
// of 2 frames at 30 fps. B3D keys count from 1, so assimp's reader declares a duration of 2 ticks with keys up
// to 3, and its validation rejects the scene, as it does Minetest's player model (character.b3d, Debian's
// minetest-data).
std::string b3d_two_frame_bone() {
  auto i32 = [](std::string& s, std::int32_t v) { s.append(reinterpret_cast<const char*>(&v), 4); };
  auto f32 = [](std::string& s, float v) { s.append(reinterpret_cast<const char*>(&v), 4); };
  auto chunk = [&](const char* tag, const std::string& body) {
    std::string s(tag, 4);
    i32(s, std::int32_t(body.size()));
    return s + body;
  };
  auto node = [&](const std::string& name, const std::string& children) {
    std::string s = name + '\0';
    for (float v : {0.f, 0.f, 0.f, 1.f, 1.f, 1.f, 1.f, 0.f, 0.f, 0.f}) f32(s, v);  // position, scale, quat w x y z
    return chunk("NODE", s + children);
  };
  std::string vrts, tris, bone, keys, anim, mesh;
  for (std::int32_t v : {0, 0, 0}) i32(vrts, v);  // flags, texture coordinate sets, their size
  for (float v : {0.f, 0.f, 0.f, 1.f, 0.f, 0.f, 0.f, 1.f, 0.f}) f32(vrts, v);
  i32(tris, -1);  // no brush
  for (std::int32_t v : {0, 1, 2}) i32(tris, v);
  for (std::int32_t v = 0; v < 3; ++v) i32(bone, v), f32(bone, 1.f);
  i32(keys, 7);  // position, scale and rotation (assimp gives a channel that lacks one a key at tick 0)
  for (std::int32_t f = 1; f <= 3; ++f) {
    i32(keys, f);
    for (float v : {float(f - 1), 0.f, 0.f, 1.f, 1.f, 1.f, 1.f, 0.f, 0.f, 0.f}) f32(keys, v);
  }
  i32(anim, 0), i32(anim, 2), f32(anim, 30.f);
  i32(mesh, -1);
  mesh += chunk("VRTS", vrts) + chunk("TRIS", tris);
  std::string version;
  i32(version, 1);
  return chunk("BB3D", version + node("root", chunk("ANIM", anim) + chunk("MESH", mesh) +
                                                  node("bone", chunk("BONE", bone) + chunk("KEYS", keys))));
}
}  // namespace

TEST_CASE("assimp_read: a scene that fails assimp's validation is read without it, and says so") {
  TempDir dir("scene_b3d");
  const std::string path = dir.file("bone.b3d");
  std::ofstream(path, std::ios::binary) << b3d_two_frame_bone();
  Assimp::Importer strict;
  CHECK(strict.ReadFile(path, kAssimpFlags) == nullptr);  // what assimp alone does with it
  CHECK(std::string(strict.GetErrorString()).find("is larger than aiAnimation::mDuration") != std::string::npos);
  const AssimpFile file = assimp_read(path);
  CHECK(file.warning.find("assimp's validation failed (Validation failed: aiNodeAnim::mPositionKeys[2]") == 0);
  const SceneRig rig = assimp_rig(file.scene, 0, path);
  CHECK(rig.start == 1);  // the keys' range, not the declared duration
  CHECK(rig.end == 3);
  CHECK(rig.ticks_per_second == 30);
  SceneSampling s;
  s.fps = 30;
  s.points = 0;
  const SceneClip c = sample_scene(rig, s);
  REQUIRE(c.gt.joints.shape() == Shape({3, 1, 3}));
  for (index_t t = 0; t < 3; ++t) {
    CHECK(c.gt.joints[t * 3] == doctest::Approx(double(t)));
    // The vertex at x = 1 rides the bone.
    CHECK(c.seq.frames[std::size_t(t)](1, 0) == doctest::Approx(1.0 + double(t)));
  }
  s.from = 2.0 / 30;  // frames 2 and 3 of the file
  const SceneClip cut = sample_scene(rig, s);
  REQUIRE(cut.gt.joints.dim(0) == 2);
  CHECK(cut.gt.joints[0] == doctest::Approx(1.0));
  s.from = 0;
  expect_error([&] { sample_scene(rig, s); }, {"bone.b3d: the range 0 to 0.1 s is not within the animation's keys"});
}

TEST_CASE("assimp_rig: bad files are refused with their name") {
  TempDir dir("scene_bad");
  expect_error([&] { assimp_rig(dir.file("missing.fbx")); }, {"missing.fbx: no such file"});
  const std::string junk = dir.file("junk.gltf");
  std::ofstream(junk) << "{ not json";
  expect_error([&] { assimp_rig(junk); }, {"junk.gltf: assimp cannot read it"});
  // A still mesh: no animation.
  const std::string still = dir.file("still.obj");
  std::ofstream(still) << "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
  expect_error([&] { assimp_rig(still); }, {"still.obj: the file has no animation"});
  // An animation index out of range, and a file whose bones name missing nodes (anim_test.x of
  // assimp-testmodels lacks the frames of two of its four bones).
  const std::string x = "/usr/share/assimp/models/X/BCN_Epileptic.X";
  if (fs::exists(x)) expect_error([&] { assimp_rig(x, 3); }, {"animation 3 asked for, the file has 1"});
  const std::string a = "/usr/share/assimp/models/X/anim_test.x";
  if (fs::exists(a)) expect_error([&] { assimp_rig(a); }, {"bone 'joint3' of mesh 'pCylinder1' names no node"});
  // A file that fails assimp's validation and has no animation: read again by a fresh importer (assimp's
  // OpenGEX reader crashed on a second read by the same one), then refused by marionette's own checks.
  const std::string gex = "/usr/share/assimp/models/OpenGEX/camera.ogex";
  if (fs::exists(gex)) {
    CHECK(assimp_read(gex).warning.find("aiScene::mLights[1] has no corresponding node") != std::string::npos);
    expect_error([&] { assimp_rig(gex); }, {"camera.ogex: the file has no animation"});
  }
  if (fs::exists(x)) CHECK(assimp_read(x).warning.empty());  // a file that passes the validation
}
#endif
