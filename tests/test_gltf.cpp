// io/gltf.hpp: the glTF 2.0 writer read back: JSON structure, bufferViews (4-byte aligned, exact buffer
// length), accessors (counts, min/max), the decoded .bin (positions, indices, weights, quaternions), and
// glTF's own skinning evaluated from the file against geometry/skinning.hpp's LBS; the keypoint-motion
// proxy (boxes follow the bones, only the root translates); points; weight normalization; failed writes
// leave nothing behind. Set MARIONETTE_GLTF_TEST_OUT=DIR to keep the files (tools/validate_gltf.sh DIR/*.gltf).
#include <marionette/data/synth.hpp>
#include <marionette/io/gltf.hpp>

#include <unistd.h>

#include <algorithm>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <functional>
#include <limits>
#include <sstream>

#include "mesh_testing.hpp"
#include "testing.hpp"

using namespace marionette;
using namespace mt_test;
using json = nlohmann::json;

namespace {
constexpr double kSkinning = 1e-5;    // glTF's matrix skinning vs our LBS, both float inputs, coordinates ~2

namespace fs = std::filesystem;

struct OutDir {
  std::string path;
  bool keep = false;
  explicit OutDir(const std::string& name) {
    if (const char* d = std::getenv("MARIONETTE_GLTF_TEST_OUT")) {
      path = std::string(d) + "/" + name;
      keep = true;
    } else {
      path = fs::temp_directory_path().string() + "/marionette_test_gltf_" + name + "_" + std::to_string(::getpid());
    }
    fs::remove_all(path);
    fs::create_directories(path);
  }
  ~OutDir() {
    if (!keep) fs::remove_all(path);
  }
  std::vector<std::string> files() const {
    std::vector<std::string> f;
    for (const auto& e : fs::directory_iterator(path)) f.push_back(e.path().filename().string());
    std::sort(f.begin(), f.end());
    return f;
  }
};

std::string slurp(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  std::stringstream s;
  s << f.rdbuf();
  return s.str();
}

// A minimal glTF reader for what write_gltf writes (one buffer, tightly packed views).
struct Gltf {
  json doc;
  std::string bin;
  explicit Gltf(const std::string& path) {
    doc = json::parse(slurp(path));
    const std::string uri = doc["buffers"][0]["uri"].get<std::string>();
    std::string name;  // percent-decoded
    for (std::size_t i = 0; i < uri.size(); ++i)
      if (uri[i] == '%' && i + 2 < uri.size()) {
        name += char(std::stoi(uri.substr(i + 1, 2), nullptr, 16));
        i += 2;
      } else {
        name += uri[i];
      }
    const fs::path bin_path = fs::path(path).parent_path() / name;
    REQUIRE(fs::exists(bin_path));
    bin = slurp(bin_path.string());
  }
  static int components(const std::string& type) {
    if (type == "SCALAR") return 1;
    if (type == "VEC3") return 3;
    if (type == "VEC4") return 4;
    if (type == "MAT4") return 16;
    return 0;
  }
  template <class T>
  std::vector<T> read(int accessor) const {
    const json& a = doc["accessors"][std::size_t(accessor)];
    const json& v = doc["bufferViews"][a["bufferView"].get<std::size_t>()];
    const std::size_t n = a["count"].get<std::size_t>() * std::size_t(components(a["type"]));
    std::vector<T> out(n);
    REQUIRE(v["byteOffset"].get<std::size_t>() + a.value("byteOffset", std::size_t(0)) + n * sizeof(T) <= bin.size());
    std::memcpy(out.data(), bin.data() + v["byteOffset"].get<std::size_t>() + a.value("byteOffset", std::size_t(0)), n * sizeof(T));
    return out;
  }
  const json& primitive() const { return doc["meshes"][0]["primitives"][0]; }
  int attribute(const char* name) const { return primitive()["attributes"][name]; }
  // glTF skinning at keyframe t (times are the frames, so sample t is frame t exactly).
  std::vector<Eigen::Vector3d> skinned(index_t t) const {
    const std::size_t N = doc["nodes"].size();
    std::vector<Eigen::Vector3d> tr(N, Eigen::Vector3d::Zero());
    std::vector<Eigen::Quaterniond> rot(N, Eigen::Quaterniond::Identity());
    std::vector<int> parent(N, -1);
    for (std::size_t i = 0; i < N; ++i) {
      const json& n = doc["nodes"][i];
      if (n.contains("translation")) tr[i] = Eigen::Vector3d(n["translation"][0], n["translation"][1], n["translation"][2]);
      if (n.contains("rotation")) rot[i] = Eigen::Quaterniond(n["rotation"][3], n["rotation"][0], n["rotation"][1], n["rotation"][2]);
      if (n.contains("children"))
        for (int c : n["children"]) parent[std::size_t(c)] = int(i);
    }
    if (doc.contains("animations"))
      for (const json& ch : doc["animations"][0]["channels"]) {
        const json& smp = doc["animations"][0]["samplers"][ch["sampler"].get<std::size_t>()];
        const std::vector<float> out = read<float>(smp["output"]);
        const std::size_t node = ch["target"]["node"];
        if (ch["target"]["path"] == "rotation") {
          const float* q = out.data() + 4 * t;
          rot[node] = Eigen::Quaterniond(q[3], q[0], q[1], q[2]);
        } else {
          const float* x = out.data() + 3 * t;
          tr[node] = Eigen::Vector3d(x[0], x[1], x[2]);
        }
      }
    std::vector<Eigen::Isometry3d> G(N);
    std::vector<char> done(N, 0);
    std::function<void(std::size_t)> global = [&](std::size_t i) {
      if (done[i]) return;
      Eigen::Isometry3d L = Eigen::Isometry3d::Identity();
      L.linear() = rot[i].normalized().toRotationMatrix();
      L.translation() = tr[i];
      if (parent[i] >= 0) {
        global(std::size_t(parent[i]));
        G[i] = G[std::size_t(parent[i])] * L;
      } else {
        G[i] = L;
      }
      done[i] = 1;
    };
    const json& skin = doc["skins"][0];
    const std::vector<float> ibm = read<float>(skin["inverseBindMatrices"]);
    std::vector<Eigen::Matrix4d> S;
    for (std::size_t j = 0; j < skin["joints"].size(); ++j) {
      const std::size_t node = skin["joints"][j];
      global(node);
      Eigen::Matrix4d M;
      for (int c = 0; c < 4; ++c)
        for (int r = 0; r < 4; ++r) M(r, c) = ibm[16 * j + 4 * c + r];
      S.push_back(G[node].matrix() * M);
    }
    const std::vector<float> p = read<float>(attribute("POSITION"));
    const std::vector<std::uint16_t> js = read<std::uint16_t>(attribute("JOINTS_0"));
    const std::vector<float> ws = read<float>(attribute("WEIGHTS_0"));
    std::vector<Eigen::Vector3d> out;
    for (std::size_t v = 0; v < p.size() / 3; ++v) {
      Eigen::Vector4d x(p[3 * v], p[3 * v + 1], p[3 * v + 2], 1), y = Eigen::Vector4d::Zero();
      for (int i = 0; i < 4; ++i) y += ws[4 * v + i] * (S[js[4 * v + i]] * x);
      out.push_back(y.head<3>());
    }
    return out;
  }
};

// The structural rules every file must satisfy.
void check_structure(const Gltf& g, const std::string& bin_path) {
  CHECK(g.doc["asset"]["version"] == "2.0");
  REQUIRE(g.doc["buffers"].size() == 1);
  CHECK(g.doc["buffers"][0]["byteLength"].get<std::size_t>() == fs::file_size(bin_path));
  CHECK(g.bin.size() == fs::file_size(bin_path));
  for (const json& v : g.doc["bufferViews"]) {
    CHECK(v["byteOffset"].get<std::size_t>() % 4 == 0);
    CHECK(v["byteOffset"].get<std::size_t>() + v["byteLength"].get<std::size_t>() <= g.bin.size());
  }
  for (const json& a : g.doc["accessors"]) {
    const int ct = a["componentType"];
    const std::size_t size = ct == 5126 || ct == 5125 ? 4 : ct == 5123 ? 2 : 0;
    REQUIRE(size > 0);
    const json& v = g.doc["bufferViews"][a["bufferView"].get<std::size_t>()];
    CHECK(a["count"].get<std::size_t>() * size * std::size_t(Gltf::components(a["type"])) == v["byteLength"].get<std::size_t>());
  }
  // POSITION has min/max equal to the decoded values' extremes (the validator requires exactness).
  const json& pa = g.doc["accessors"][std::size_t(g.attribute("POSITION"))];
  const std::vector<float> p = g.read<float>(g.attribute("POSITION"));
  for (int c = 0; c < 3; ++c) {
    float lo = p[std::size_t(c)], hi = lo;
    for (std::size_t i = std::size_t(c); i < p.size(); i += 3) {
      lo = std::min(lo, p[i]);
      hi = std::max(hi, p[i]);
    }
    CHECK(pa["min"][c].get<float>() == lo);
    CHECK(pa["max"][c].get<float>() == hi);
  }
  const std::vector<float> w = g.read<float>(g.attribute("WEIGHTS_0"));
  const std::vector<std::uint16_t> j = g.read<std::uint16_t>(g.attribute("JOINTS_0"));
  for (std::size_t v = 0; v < w.size() / 4; ++v) {
    CHECK(std::abs(double(w[4 * v]) + w[4 * v + 1] + w[4 * v + 2] + w[4 * v + 3] - 1) < tol::kWeightSum);
    for (int i = 0; i < 4; ++i)
      if (w[4 * v + std::size_t(i)] == 0.0f) CHECK(j[4 * v + std::size_t(i)] == 0);  // unused influences: joint 0
  }
}

Tensor<float> to_tensor(const Points& p) {
  Tensor<float> t({index_t(p.rows()), 3});
  std::copy(p.data(), p.data() + p.size(), t.data());
  return t;
}
}  // namespace

TEST_CASE("write_gltf: a skinned, animated cylinder reads back, and glTF's skinning reproduces the LBS") {
  OutDir dir("arm");
  Points p;
  Faces f;
  arm_cylinder(p, f);
  const Tensor<float> kp = arm_keypoints();
  const SkinWeights w = skin_weights(to_tensor(p), kp, kArmParents);
  // 3 frames: the whole arm turns about a tilted axis and moves; the elbow's bone turns with the root,
  // the tip's bone bends 0, 45, 90 degrees further.
  const index_t T = 3;
  Tensor<float> R, root;
  arm_motion(T, 20, 45, R, root);
  const Tensor<float> off = Tensor<float>::from({3, 3}, {0, 0, 0, 0, 1, 0, 0, 1, 0});
  const Tensor<float> mu = fk_joint_positions(root, R, off, kArmParents);
  const Tensor<float> lbs = linear_blend_skinning(to_tensor(p), w, kp, identity_rotations(3), mu, R);

  GltfScene s = gltf_lbs_scene(p, f, w, kArmParents, {"root", "elbow", "tip"}, kp, R, mu, 0.1);
  s.normals = vertex_normals(p, f);
  const std::string path = dir.path + "/arm.gltf";
  write_gltf(path, s);
  CHECK(dir.files() == std::vector<std::string>({"arm.bin", "arm.gltf"}));

  const Gltf g(path);
  check_structure(g, dir.path + "/arm.bin");
  CHECK(g.doc["buffers"][0]["uri"] == "arm.bin");
  CHECK(g.primitive()["mode"] == 4);
  CHECK(g.primitive()["attributes"].contains("NORMAL"));
  // Nodes: 3 joints (named, a chain) + the mesh node; the scene holds the mesh node and the root joint.
  REQUIRE(g.doc["nodes"].size() == 4);
  CHECK(g.doc["nodes"][1]["name"] == "elbow");
  CHECK(g.doc["nodes"][0]["children"] == json::array({1}));
  CHECK(g.doc["nodes"][3]["mesh"] == 0);
  CHECK(g.doc["nodes"][3]["skin"] == 0);
  CHECK(g.doc["scenes"][0]["nodes"] == json::array({3, 0}));
  CHECK(g.doc["skins"][0]["skeleton"] == 0);
  // Decoded positions and indices are the input's.
  const std::vector<float> pos = g.read<float>(g.attribute("POSITION"));
  for (Eigen::Index i = 0; i < p.size(); ++i) CHECK(pos[std::size_t(i)] == p.data()[i]);
  const std::vector<std::uint32_t> idx = g.read<std::uint32_t>(g.primitive()["indices"]);
  REQUIRE(idx.size() == std::size_t(f.size()));
  for (Eigen::Index i = 0; i < f.size(); ++i) CHECK(idx[std::size_t(i)] == std::uint32_t(f.data()[i]));
  // Animation: LINEAR, times 0, 0.1, 0.2 with min/max; a rotation channel per joint; translations for the
  // root and for the tip, whose bone turns by its own rotation (the elbow's local translation is constant).
  const json& anim = g.doc["animations"][0];
  const json& in = g.doc["accessors"][anim["samplers"][0]["input"].get<std::size_t>()];
  CHECK(in["min"][0].get<float>() == 0.0f);
  CHECK(in["max"][0].get<float>() == 0.2f);
  int rotations = 0;
  std::vector<int> translated;
  for (const json& ch : anim["channels"]) {
    CHECK(anim["samplers"][ch["sampler"].get<std::size_t>()]["interpolation"] == "LINEAR");
    if (ch["target"]["path"] == "rotation") ++rotations;
    else translated.push_back(ch["target"]["node"]);
  }
  CHECK(rotations == 3);
  CHECK(translated == std::vector<int>({0, 2}));
  // Quaternions decode to the scene's (normalized), and are unit.
  for (const json& ch : anim["channels"]) {
    if (ch["target"]["path"] != "rotation") continue;
    const int node = ch["target"]["node"];
    const std::vector<float> q = g.read<float>(anim["samplers"][ch["sampler"].get<std::size_t>()]["output"]);
    for (index_t t = 0; t < T; ++t) {
      Eigen::Vector4d a(q[4 * t], q[4 * t + 1], q[4 * t + 2], q[4 * t + 3]);
      Eigen::Vector4d b(s.rotations[(t * 3 + node) * 4], s.rotations[(t * 3 + node) * 4 + 1], s.rotations[(t * 3 + node) * 4 + 2],
                        s.rotations[(t * 3 + node) * 4 + 3]);
      b.normalize();
      if (a.dot(b) < 0) b = -b;
      CHECK((a - b).norm() < tol::kFloatExact);
      CHECK(std::abs(a.norm() - 1) < tol::kFloatExact);
    }
  }
  // glTF's skinning (joint matrices x inverse bind matrices, JOINTS_0/WEIGHTS_0) is our LBS.
  const index_t V = p.rows();
  for (index_t t = 0; t < T; ++t) {
    const std::vector<Eigen::Vector3d> x = g.skinned(t);
    REQUIRE(index_t(x.size()) == V);
    double err = 0;
    for (index_t v = 0; v < V; ++v)
      err = std::max(err, (x[std::size_t(v)] - Eigen::Vector3d(lbs[(t * V + v) * 3], lbs[(t * V + v) * 3 + 1], lbs[(t * V + v) * 3 + 2])).norm());
    INFO("frame " << t << ": max |glTF - LBS| = " << err);
    CHECK(err < kSkinning);
  }
}

TEST_CASE("write_keypoint_motion_gltf: a box per bone follows the keypoints; only the root translates") {
  OutDir dir("proxy");
  // A 4-joint chain keypoint motion (T, K = 5, 4): keypoint 4 is not exported (kept = 0..3).
  const index_t T = 6, K = 5;
  Tensor<float> kp({T, K, 4});
  for (index_t t = 0; t < T; ++t) {
    const double a = 0.4 * std::sin(0.7 * t), b = 0.3 * t;
    const Eigen::Vector3d x[5] = {{0.1 * t, 1, 0},
                                  {0.1 * t, 1.5, 0.1},
                                  {0.1 * t + 0.4 * std::sin(a), 1.5 + 0.4 * std::cos(a), 0.1},
                                  {0.1 * t + 0.4 * std::sin(a) + 0.3 * std::cos(b), 1.5 + 0.4 * std::cos(a), 0.1 + 0.3 * std::sin(b)},
                                  {5, 5, 5}};
    for (index_t k = 0; k < K; ++k) {
      for (int c = 0; c < 3; ++c) kp[(t * K + k) * 4 + c] = float(x[k][c]);
      kp[(t * K + k) * 4 + 3] = 1.0f;
    }
  }
  const std::vector<int> parents = {-1, 0, 1, 2};
  const std::string path = dir.path + "/motion.gltf";
  write_keypoint_motion_gltf(path, kp, parents, {"a", "b", "c", "d"}, 0, 1.0 / 30, {0, 1, 2, 3});
  const Gltf g(path);
  check_structure(g, dir.path + "/motion.bin");
  CHECK(g.doc["meshes"][0]["name"] == "skeleton_proxy");
  CHECK(g.doc["accessors"][std::size_t(g.attribute("POSITION"))]["count"] == 3 * 8);  // 3 bones
  int rotations = 0, translations = 0;
  for (const json& ch : g.doc["animations"][0]["channels"]) {
    if (ch["target"]["path"] == "rotation") ++rotations;
    else {
      ++translations;
      CHECK(ch["target"]["node"] == 0);
    }
  }
  CHECK(rotations == 4);
  CHECK(translations == 1);
  // Each bone's box: corners 0-3 around the parent end, 4-7 around the child end; their centres follow
  // the keypoints in every frame (each joint of a chain has one child, so its rotation carries the bone).
  for (index_t t = 0; t < T; ++t) {
    const std::vector<Eigen::Vector3d> x = g.skinned(t);
    for (int b = 0; b < 3; ++b) {
      Eigen::Vector3d lo = Eigen::Vector3d::Zero(), hi = Eigen::Vector3d::Zero();
      for (int i = 0; i < 4; ++i) {
        lo += x[std::size_t(8 * b + i)] / 4;
        hi += x[std::size_t(8 * b + 4 + i)] / 4;
      }
      const float* pp = kp.data() + (t * K + b) * 4;
      const float* pc = kp.data() + (t * K + b + 1) * 4;
      CHECK((lo - Eigen::Vector3d(pp[0], pp[1], pp[2])).norm() < kSkinning);
      CHECK((hi - Eigen::Vector3d(pc[0], pc[1], pc[2])).norm() < kSkinning);
    }
  }
  // Triangles face outwards: each box's triangle normals point away from its centre.
  const std::vector<float> pos = g.read<float>(g.attribute("POSITION"));
  const std::vector<std::uint32_t> idx = g.read<std::uint32_t>(g.primitive()["indices"]);
  REQUIRE(idx.size() == 3 * 12 * 3);
  auto P = [&](std::uint32_t i) { return Eigen::Vector3d(pos[3 * i], pos[3 * i + 1], pos[3 * i + 2]); };
  for (std::size_t tri = 0; tri < idx.size() / 3; ++tri) {
    const std::size_t box = tri / 12;
    Eigen::Vector3d c = Eigen::Vector3d::Zero();
    for (int i = 0; i < 8; ++i) c += P(std::uint32_t(8 * box + i)) / 8;
    const Eigen::Vector3d a = P(idx[3 * tri]), b = P(idx[3 * tri + 1]), d = P(idx[3 * tri + 2]);
    CHECK((b - a).cross(d - a).dot(a - c) > 0);
  }
  // A one-frame motion is fine too (one keyframe).
  Tensor<float> one({1, K, 4});
  std::copy_n(kp.data(), K * 4, one.data());
  write_keypoint_motion_gltf(dir.path + "/one_frame.gltf", one, parents, {}, 0, 1.0 / 30, {0, 1, 2, 3});
  const Gltf g1(dir.path + "/one_frame.gltf");
  check_structure(g1, dir.path + "/one_frame.bin");
  CHECK(g1.doc["nodes"][0]["name"] == "joint0");
}

TEST_CASE("write_keypoint_motion_gltf: a branching humanoid's ground-truth motion; every proxy bone follows its joints") {
  OutDir dir("humanoid");
  // Rigid offsets in each parent's frame, so the Kabsch rotations at the branching joints are exact too.
  const SynthClip c = synthesize(Body::Humanoid, "dance", 8, 10, 3);
  const Tensor<float>& kp = c.gt.joints;  // (T, J, 3)
  const index_t T = kp.dim(0), J = kp.dim(1);
  const std::string path = dir.path + "/humanoid.gltf";
  write_keypoint_motion_gltf(path, kp, c.gt.parents, c.gt.names, 0, c.seq.frame_time);
  const Gltf g(path);
  check_structure(g, dir.path + "/humanoid.bin");
  std::vector<std::pair<int, int>> bones;  // (parent, child) in proxy_bone_mesh's order
  for (index_t j = 0; j < J; ++j)
    if (c.gt.parents[std::size_t(j)] >= 0) bones.push_back({c.gt.parents[std::size_t(j)], int(j)});
  REQUIRE(g.doc["accessors"][std::size_t(g.attribute("POSITION"))]["count"] == 8 * bones.size());
  auto joint = [&](index_t t, int j) { return Eigen::Vector3d(kp[(t * J + j) * 3], kp[(t * J + j) * 3 + 1], kp[(t * J + j) * 3 + 2]); };
  for (index_t t = 0; t < T; ++t) {
    const std::vector<Eigen::Vector3d> x = g.skinned(t);
    double err = 0;
    for (std::size_t b = 0; b < bones.size(); ++b) {
      Eigen::Vector3d lo = Eigen::Vector3d::Zero(), hi = Eigen::Vector3d::Zero();
      for (int i = 0; i < 4; ++i) {
        lo += x[8 * b + std::size_t(i)] / 4;
        hi += x[8 * b + 4 + std::size_t(i)] / 4;
      }
      err = std::max({err, (lo - joint(t, bones[b].first)).norm(), (hi - joint(t, bones[b].second)).norm()});
    }
    INFO("frame " << t << ": max bone-end error " << err);
    CHECK(err < kSkinning);
  }
}

TEST_CASE("write_gltf: points, weight normalization and merging, URI encoding") {
  OutDir dir("points");
  GltfScene s;
  s.positions.resize(3, 3);
  s.positions << 0, 0, 0, 1, 0, 0, 0, 1, 0;
  s.parents = {-1, 0};
  s.rest_translation = Tensor<float>::from({2, 3}, {0, 0, 0, 1, 0, 0});
  s.skin.joints = Tensor<int>::from({3, 4}, {0, 1, 0, 1, 1, 1, 1, 1, 0, 0, 0, 0});
  s.skin.weights = Tensor<float>::from({3, 4}, {0.5f, 0.25f, 0.25f, 0, 3, 1, 0, 0, 2, 0, 0, 0});
  const std::string path = dir.path + "/my points.gltf";
  write_gltf(path, s);
  const Gltf g(path);
  check_structure(g, dir.path + "/my points.bin");
  CHECK(g.doc["buffers"][0]["uri"] == "my%20points.bin");
  CHECK(g.primitive()["mode"] == 0);
  CHECK(!g.primitive().contains("indices"));
  CHECK(!g.doc.contains("animations"));
  const std::vector<float> w = g.read<float>(g.attribute("WEIGHTS_0"));
  const std::vector<std::uint16_t> j = g.read<std::uint16_t>(g.attribute("JOINTS_0"));
  // Vertex 0: joint 0 listed twice (0.5 + 0.25) and joint 1 once. Vertex 1: joint 1 (3 + 1). Vertex 2: joint 0.
  CHECK(j[0] == 0);
  CHECK(w[0] == 0.75f);
  CHECK(j[1] == 1);
  CHECK(w[1] == 0.25f);
  CHECK(w[2] == 0.0f);
  CHECK(j[4] == 1);
  CHECK(w[4] == 1.0f);
  CHECK(w[5] == 0.0f);
  CHECK(w[8] == 1.0f);
}

TEST_CASE("write_gltf: bad input is refused before writing; a failed write leaves nothing behind") {
  OutDir dir("fail");
  Points p;
  Faces f;
  arm_cylinder(p, f);
  const Tensor<float> kp = arm_keypoints();
  const SkinWeights w = skin_weights(to_tensor(p), kp, kArmParents);
  Tensor<float> R = identity_rotations(3).reshape(std::vector<index_t>{1, 3, 3, 3});
  Tensor<float> mu = kp.reshape(std::vector<index_t>{1, 3, 4});
  const GltfScene good = gltf_lbs_scene(p, f, w, kArmParents, {}, kp, R, mu, 0.1);

  auto nothing_written = [&] { CHECK(dir.files().empty()); };
  // A NaN position.
  GltfScene s = good;
  s.positions(5, 1) = std::numeric_limits<float>::quiet_NaN();
  CHECK(error_message([&] { write_gltf(dir.path + "/a.gltf", s); }).find("a.gltf (positions)") != std::string::npos);
  nothing_written();
  // A joint index out of range, too many influences, a bad face, a rotation of the wrong shape.
  s = good;
  s.skin.joints = w.joints.clone();
  s.skin.joints[3] = 7;
  CHECK(error_message([&] { write_gltf(dir.path + "/a.gltf", s); }).find("skin: vertex 1 is bound to joint 7 of 3") !=
        std::string::npos);
  s = good;
  s.skin.joints = Tensor<int>::zeros({p.rows(), 5});
  s.skin.weights = Tensor<float>::ones({p.rows(), 5});
  CHECK(error_message([&] { write_gltf(dir.path + "/a.gltf", s); }).find("5 influences per vertex") != std::string::npos);
  s = good;
  s.faces(2, 1) = int(p.rows());
  CHECK(error_message([&] { write_gltf(dir.path + "/a.gltf", s); }).find("face 2 refers to vertex 168 of 168") != std::string::npos);
  s = good;
  s.rotations = Tensor<float>::zeros({1, 2, 4});
  CHECK(error_message([&] { write_gltf(dir.path + "/a.gltf", s); }).find("rotations must be (T >= 1, 3, 4)") != std::string::npos);
  s = good;
  s.parents = {-1, 2, 1};
  CHECK(error_message([&] { write_gltf(dir.path + "/a.gltf", s); }).find("do not reach the root") != std::string::npos);
  CHECK(error_message([&] { write_gltf(dir.path + "/a.glb", good); }).find("the file name must end in .gltf") != std::string::npos);
  nothing_written();
  // The folder does not exist: nothing is created.
  CHECK(error_message([&] { write_gltf(dir.path + "/missing/a.gltf", good); }).find("cannot create temp file") != std::string::npos);
  nothing_written();
  // The .gltf cannot be renamed into place (a non-empty folder has its name): the .bin is removed again.
  fs::create_directories(dir.path + "/b.gltf/x");
  CHECK(error_message([&] { write_gltf(dir.path + "/b.gltf", good); }).find("cannot rename the temp file into place") !=
        std::string::npos);
  CHECK(dir.files() == std::vector<std::string>({"b.gltf"}));
  // And a good write over an older pair replaces both.
  write_gltf(dir.path + "/c.gltf", good);
  const auto first = fs::file_size(dir.path + "/c.bin");
  GltfScene bigger = good;
  bigger.normals = vertex_normals(p, f);
  write_gltf(dir.path + "/c.gltf", bigger);
  CHECK(fs::file_size(dir.path + "/c.bin") == first + std::uintmax_t(p.rows()) * 12);
  CHECK(dir.files() == std::vector<std::string>({"b.gltf", "c.bin", "c.gltf"}));
}
