// marionette/io/gltf.hpp: a glTF 2.0 writer for skinned, animated meshes: NAME.gltf (JSON) + NAME.bin.
//
//   GltfScene s = gltf_lbs_scene(vertices, faces, weights, parents, names, bind, R, mu, frame_time);
//   write_gltf("out/retarget.gltf", s);                         // + out/retarget.bin, both atomically
//   write_keypoint_motion_gltf("out/motion.gltf", kp, parents, names, 0, 1.0 / 30);   // boxes per bone
//
// What is written (docs/FORMATS.md, glTF section):
//   * one mesh with one primitive: POSITION (with min/max), optional NORMAL, JOINTS_0 (unsigned short
//     VEC4) and WEIGHTS_0 (float VEC4, each row normalized to sum 1; at most 4 influences, unused ones
//     weight 0 and joint 0, duplicates merged), and triangle indices (unsigned int), or no indices and
//     mode POINTS for a point cloud;
//   * one node per joint (named, children from the parent array; translation and rotation of the bind
//     pose), a mesh node at the scene root (glTF ignores a skinned mesh node's own transform), one skin
//     (joints, inverseBindMatrices = the inverse bind-pose global transforms, skeleton = the root joint);
//   * optionally one animation, LINEAR, times t_i = i * frame_time: a rotation channel per joint (unit
//     quaternions x, y, z, w, sign-continuous over time), and a translation channel for the root and for
//     every other joint whose local translation moves away from its bind translation (the BVH-style
//     motion of joint_motion_from_keypoints needs only the root's; the retargeting LBS needs all of them,
//     because spec 5's FK turns bone parent->k with k's own rotation, which a node hierarchy expresses
//     as a changing child translation).
//   * one buffer: byteLength exact, every bufferView's byteOffset a multiple of 4; vertex attribute
//     views target ARRAY_BUFFER, the index view ELEMENT_ARRAY_BUFFER.
// Atomic: both files go to temp files first; the .bin is renamed into place, then the .gltf; if the
// second rename fails the new .bin is removed again, so a failed write leaves neither file (an older
// .bin of the same name is then gone too; an older .gltf is kept). Bad input is refused before anything
// is written, with a marionette::Error that names the path and the field.
// tools/validate_gltf.sh runs the Khronos validator on the result.
#pragma once
#include <unistd.h>

#include <atomic>
#include <cctype>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "../geometry/skinning.hpp"
#include "sequence.hpp"

namespace marionette {

struct GltfScene {
  // The mesh in its bind pose.
  Points positions;   // (V, 3)
  Points normals;     // (V, 3) or empty (viewers then shade flat); normalized when written
  Faces faces;        // (F, 3) triangles, or empty: the vertices are written as POINTS
  SkinWeights skin;   // (V, M <= 4) influences over the joints (normalized when written)
  // The joints.
  std::vector<int> parents;        // J entries, -1 for the one root
  std::vector<std::string> names;  // J names, or empty ("joint0", ...)
  Tensor<float> rest_translation;  // (J, 3) local translation in the bind pose (the root's: its position)
  Tensor<float> rest_rotation;     // (J, 4) local rotation (x, y, z, w) in the bind pose, or undefined = identity
  // The animation (none when rotations is undefined).
  double frame_time = 1.0 / 30;    // seconds between frames
  Tensor<float> rotations;         // (T, J, 4) local rotations (x, y, z, w), need not be unit
  Tensor<float> translations;      // (T, J, 3) local translations, or undefined = the bind translations
  std::string mesh_name = "mesh";
  std::string animation_name = "motion";
};

namespace gltf_detail {
using json = nlohmann::json;
constexpr int kFloat = 5126, kUnsignedShort = 5123, kUnsignedInt = 5125;
constexpr int kArrayBuffer = 34962, kElementArrayBuffer = 34963;

// Percent-encodes a file name for a URI (RFC 3986 unreserved characters pass).
inline std::string uri_encode(const std::string& s) {
  std::string out;
  for (unsigned char c : s) {
    if (std::isalnum(c) || c == '-' || c == '.' || c == '_' || c == '~') {
      out += char(c);
    } else {
      char buf[4];
      std::snprintf(buf, sizeof buf, "%%%02X", c);
      out += buf;
    }
  }
  return out;
}

struct Bin {
  std::string bytes;
  json views = json::array();
  json accessors = json::array();
  // Appends a bufferView at a 4-byte aligned offset; target 0 = none.
  int view(const void* data, std::size_t n, int target) {
    while (bytes.size() % 4) bytes += '\0';
    json v = {{"buffer", 0}, {"byteOffset", bytes.size()}, {"byteLength", n}};
    if (target) v["target"] = target;
    bytes.append(static_cast<const char*>(data), n);
    views.push_back(v);
    return int(views.size()) - 1;
  }
  int accessor(int view, int component, std::size_t count, const char* type, const json& extra = json::object()) {
    json a = {{"bufferView", view}, {"componentType", component}, {"count", count}, {"type", type}};
    a.update(extra);
    accessors.push_back(a);
    return int(accessors.size()) - 1;
  }
  template <class T>
  int add(const std::vector<T>& v, int target, int component, std::size_t count, const char* type,
          const json& extra = json::object()) {
    return accessor(view(v.data(), v.size() * sizeof(T), target), component, count, type, extra);
  }
};

// min/max per component of float rows (n rows of c values), as the exact float values.
inline json min_max(const std::vector<float>& v, int c) {
  std::vector<float> lo(std::size_t(c), 0), hi(std::size_t(c), 0);
  for (std::size_t i = 0; i < v.size(); ++i) {
    const std::size_t k = i % std::size_t(c);
    if (i < std::size_t(c) || v[i] < lo[k]) lo[k] = v[i];
    if (i < std::size_t(c) || v[i] > hi[k]) hi[k] = v[i];
  }
  return {{"min", lo}, {"max", hi}};
}

// Writes bytes to a fresh temp file next to `path`; returns its name.
inline std::string write_temp(const std::string& path, const std::string& bytes, const char* who) {
  static std::atomic<unsigned> counter{0};
  const std::string tmp = path + ".tmp." + std::to_string(::getpid()) + "." + std::to_string(counter++);
  std::FILE* f = std::fopen(tmp.c_str(), "wb");
  MARIONETTE_CHECK(f != nullptr, who, ": ", path, ": cannot create temp file ", tmp, " (", std::strerror(errno), ")");
  bool ok = bytes.empty() || std::fwrite(bytes.data(), 1, bytes.size(), f) == bytes.size();
  ok = (std::fflush(f) == 0) && ok;
  const int saved = errno;
  ok = (std::fclose(f) == 0) && ok;
  if (!ok) {
    std::remove(tmp.c_str());
    fail(who, ": ", path, ": write failed (", std::strerror(saved), ")");
  }
  return tmp;
}

inline Eigen::Quaterniond quat(const Tensor<float>& t, index_t i) {
  const float* p = t.data() + 4 * i;
  return Eigen::Quaterniond(p[3], p[0], p[1], p[2]);  // Eigen's constructor takes (w, x, y, z)
}
inline bool finite_all(const Tensor<float>& t) {
  for (float v : t)
    if (!std::isfinite(v)) return false;
  return true;
}
inline std::string shape_str(const Tensor<float>& t) { return t.defined() ? t.shape().to_string() : "undefined"; }
}  // namespace gltf_detail

// The .bin file that write_gltf(path) writes next to path.
inline std::string gltf_bin_path(const std::string& path) {
  const std::string ext = ".gltf";
  MARIONETTE_CHECK(path.size() > ext.size() && path.compare(path.size() - ext.size(), ext.size(), ext) == 0, "write_gltf: ",
                   path, ": the file name must end in .gltf");
  return path.substr(0, path.size() - ext.size()) + ".bin";
}

inline void write_gltf(const std::string& path, const GltfScene& s) {
  using namespace gltf_detail;
  const std::string bin_path = gltf_bin_path(path);
  const std::string who = "write_gltf: " + path;
  // ---- validate ----
  const index_t V = s.positions.rows(), J = index_t(s.parents.size());
  MARIONETTE_CHECK(V >= 1, who, ": the mesh has no vertices");
  io_detail::check_finite(s.positions, "write_gltf", path + " (positions)");
  MARIONETTE_CHECK(s.normals.rows() == 0 || s.normals.rows() == V, who, ": ", s.normals.rows(), " normals for ", V, " vertices");
  if (s.normals.rows()) io_detail::check_finite(s.normals, "write_gltf", path + " (normals)");
  for (Eigen::Index f = 0; f < s.faces.rows(); ++f)
    for (int c = 0; c < 3; ++c)
      MARIONETTE_CHECK(s.faces(f, c) >= 0 && s.faces(f, c) < V, who, ": face ", f, " refers to vertex ", s.faces(f, c), " of ", V);
  MARIONETTE_CHECK(J <= 65535, who, ": ", J, " joints; JOINTS_0 as unsigned short holds at most 65535");
  const std::vector<int> order = tree_order(s.parents, who + " (parents)");
  const int root = order[0];
  MARIONETTE_CHECK(s.names.empty() || index_t(s.names.size()) == J, who, ": ", s.names.size(), " names for ", J, " joints");
  MARIONETTE_CHECK(s.rest_translation.defined() && s.rest_translation.shape() == Shape({J, 3}) && finite_all(s.rest_translation),
                   who, ": rest_translation must be (", J, ", 3) and finite, got ", shape_str(s.rest_translation));
  MARIONETTE_CHECK(!s.rest_rotation.defined() || (s.rest_rotation.shape() == Shape({J, 4}) && finite_all(s.rest_rotation)), who,
                   ": rest_rotation must be (", J, ", 4) and finite, got ", shape_str(s.rest_rotation));
  MARIONETTE_CHECK(s.skin.influences() >= 1 && s.skin.influences() <= 4, who, ": skin weights have ", s.skin.influences(),
                   " influences per vertex; glTF's JOINTS_0/WEIGHTS_0 hold 1 to 4");
  MARIONETTE_CHECK(s.skin.joints.defined() && s.skin.joints.shape() == s.skin.weights.shape() && s.skin.vertices() == V, who,
                   ": skin joints ", s.skin.joints.defined() ? s.skin.joints.shape().to_string() : "undefined", " and weights ",
                   shape_str(s.skin.weights), " must both be (", V, ", M)");
  for (index_t i = 0; i < s.skin.weights.numel(); ++i) {
    const int j = s.skin.joints[i];
    const float x = s.skin.weights[i];
    MARIONETTE_CHECK(j >= 0 && j < J, who, ": skin: vertex ", i / s.skin.influences(), " is bound to joint ", j, " of ", J);
    MARIONETTE_CHECK(std::isfinite(x) && x >= 0, who, ": skin: vertex ", i / s.skin.influences(), " has weight ", x,
                     " (must be finite and >= 0)");
  }
  const bool animated = s.rotations.defined();
  const index_t T = animated ? s.rotations.dim(0) : 0;
  if (animated) {
    MARIONETTE_CHECK(s.rotations.rank() == 3 && s.rotations.dim(1) == J && s.rotations.dim(2) == 4 && T >= 1 &&
                         finite_all(s.rotations),
                     who, ": rotations must be (T >= 1, ", J, ", 4) and finite, got ", shape_str(s.rotations));
    MARIONETTE_CHECK(!s.translations.defined() || (s.translations.shape() == Shape({T, J, 3}) && finite_all(s.translations)), who,
                     ": translations must be (", T, ", ", J, ", 3) and finite, got ", shape_str(s.translations));
    MARIONETTE_CHECK(s.frame_time > 0 && std::isfinite(s.frame_time), who, ": frame_time ", s.frame_time, " must be positive");
    for (index_t i = 1; i < T; ++i)
      MARIONETTE_CHECK(float(double(i) * s.frame_time) > float(double(i - 1) * s.frame_time), who, ": frame_time ", s.frame_time,
                       " is too small for ", T, " frames as float seconds");
  }
  auto rest_q = [&](index_t j) {
    return s.rest_rotation.defined() ? quat(s.rest_rotation, j) : Eigen::Quaterniond::Identity();
  };
  for (index_t j = 0; j < J; ++j) MARIONETTE_CHECK(rest_q(j).norm() > 1e-12, who, ": rest_rotation of joint ", j, " is zero");
  if (animated)
    for (index_t i = 0; i < T * J; ++i)
      MARIONETTE_CHECK(quat(s.rotations, i).norm() > 1e-12, who, ": the rotation of joint ", i % J, " at frame ", i / J, " is zero");

  // ---- buffers ----
  Bin bin;
  json attributes;
  {
    std::vector<float> p(std::size_t(V) * 3);
    for (index_t v = 0; v < V; ++v)
      for (int c = 0; c < 3; ++c) p[std::size_t(3 * v + c)] = s.positions(v, c);
    attributes["POSITION"] = bin.add(p, kArrayBuffer, kFloat, std::size_t(V), "VEC3", min_max(p, 3));
  }
  if (s.normals.rows()) {
    std::vector<float> n(std::size_t(V) * 3);
    for (index_t v = 0; v < V; ++v) {
      const Eigen::Vector3d d = s.normals.row(v).cast<double>().transpose();
      MARIONETTE_CHECK(d.norm() > 1e-12, who, ": the normal of vertex ", v, " is zero");
      for (int c = 0; c < 3; ++c) n[std::size_t(3 * v + c)] = float(d[c] / d.norm());
    }
    attributes["NORMAL"] = bin.add(n, kArrayBuffer, kFloat, std::size_t(V), "VEC3");
  }
  {
    const index_t M = s.skin.influences();
    std::vector<std::uint16_t> jo(std::size_t(V) * 4, 0);
    std::vector<float> we(std::size_t(V) * 4, 0.0f);
    for (index_t v = 0; v < V; ++v) {
      int js[4] = {0, 0, 0, 0};
      double ws[4] = {0, 0, 0, 0};
      int n = 0;
      double sum = 0;
      for (index_t m = 0; m < M; ++m) {
        const int j = s.skin.joints[v * M + m];
        const double x = s.skin.weights[v * M + m];
        if (x <= 0) continue;
        int i = 0;
        while (i < n && js[i] != j) ++i;  // merge a joint listed twice
        if (i == n) js[n++] = j;
        ws[i] += x;
        sum += x;
      }
      MARIONETTE_CHECK(sum > 0, who, ": skin: vertex ", v, " has no positive weight");
      int big = 0;
      float rest = 0;
      for (int i = 0; i < n; ++i) {
        we[std::size_t(4 * v + i)] = float(ws[i] / sum);
        jo[std::size_t(4 * v + i)] = std::uint16_t(js[i]);
        if (ws[i] > ws[big]) big = i;
      }
      for (int i = 0; i < n; ++i)
        if (i != big) rest += we[std::size_t(4 * v + i)];
      we[std::size_t(4 * v + big)] = 1.0f - rest;  // the float sum is 1 up to one rounding
    }
    attributes["JOINTS_0"] = bin.add(jo, kArrayBuffer, kUnsignedShort, std::size_t(V), "VEC4");
    attributes["WEIGHTS_0"] = bin.add(we, kArrayBuffer, kFloat, std::size_t(V), "VEC4");
  }
  json primitive = {{"attributes", attributes}};
  if (s.faces.rows()) {
    std::vector<std::uint32_t> idx(std::size_t(s.faces.rows()) * 3);
    for (Eigen::Index f = 0; f < s.faces.rows(); ++f)
      for (int c = 0; c < 3; ++c) idx[std::size_t(3 * f + c)] = std::uint32_t(s.faces(f, c));
    primitive["indices"] = bin.add(idx, kElementArrayBuffer, kUnsignedInt, idx.size(), "SCALAR");
    primitive["mode"] = 4;  // TRIANGLES
  } else {
    primitive["mode"] = 0;  // POINTS
  }

  // Bind pose: global_j = global_parent * [R(q_j) | t_j]; inverseBindMatrix_j = global_j^-1, column-major.
  std::vector<Eigen::Isometry3d> G(static_cast<std::size_t>(J));
  for (int j : order) {
    Eigen::Isometry3d L = Eigen::Isometry3d::Identity();
    L.linear() = rest_q(j).normalized().toRotationMatrix();
    L.translation() = Eigen::Vector3d(s.rest_translation[3 * j], s.rest_translation[3 * j + 1], s.rest_translation[3 * j + 2]);
    const int p = s.parents[std::size_t(j)];
    G[std::size_t(j)] = p < 0 ? L : G[std::size_t(p)] * L;
  }
  std::vector<float> ibm(std::size_t(J) * 16);
  for (index_t j = 0; j < J; ++j) {
    const Eigen::Matrix4d m = G[std::size_t(j)].inverse().matrix();
    for (int c = 0; c < 4; ++c)
      for (int r = 0; r < 4; ++r) ibm[std::size_t(16 * j + 4 * c + r)] = float(m(r, c));
    for (int r = 0; r < 3; ++r) ibm[std::size_t(16 * j + r * 4 + 3)] = 0.0f;  // exact affine last row
    ibm[std::size_t(16 * j + 15)] = 1.0f;
  }
  const int ibm_acc = bin.add(ibm, 0, kFloat, std::size_t(J), "MAT4");

  // ---- nodes, skin, mesh ----
  json nodes = json::array();
  std::vector<std::vector<int>> children(static_cast<std::size_t>(J));
  for (index_t j = 0; j < J; ++j)
    if (s.parents[std::size_t(j)] >= 0) children[std::size_t(s.parents[std::size_t(j)])].push_back(int(j));
  for (index_t j = 0; j < J; ++j) {
    json n = {{"name", s.names.empty() ? "joint" + std::to_string(j) : s.names[std::size_t(j)]},
              {"translation", {s.rest_translation[3 * j], s.rest_translation[3 * j + 1], s.rest_translation[3 * j + 2]}}};
    const Eigen::Quaterniond q = rest_q(j).normalized();
    if (!q.isApprox(Eigen::Quaterniond::Identity(), 1e-12)) n["rotation"] = {float(q.x()), float(q.y()), float(q.z()), float(q.w())};
    if (!children[std::size_t(j)].empty()) n["children"] = children[std::size_t(j)];
    nodes.push_back(n);
  }
  const int mesh_node = int(J);
  nodes.push_back({{"name", s.mesh_name}, {"mesh", 0}, {"skin", 0}});

  json joint_nodes = json::array();
  for (index_t j = 0; j < J; ++j) joint_nodes.push_back(j);
  json doc = json::object();
  doc["asset"] = {{"version", "2.0"}, {"generator", "marionette"}};
  doc["scene"] = 0;
  doc["scenes"] = json::array({json::object({{"nodes", json::array({mesh_node, root})}})});
  doc["nodes"] = nodes;
  doc["meshes"] = json::array({json::object({{"name", s.mesh_name}, {"primitives", json::array({primitive})}})});
  doc["skins"] = json::array({json::object({{"joints", joint_nodes}, {"inverseBindMatrices", ibm_acc}, {"skeleton", root}})});

  // ---- animation ----
  if (animated) {
    std::vector<float> times(static_cast<std::size_t>(T));
    for (index_t i = 0; i < T; ++i) times[std::size_t(i)] = float(double(i) * s.frame_time);
    const int input = bin.add(times, 0, kFloat, std::size_t(T), "SCALAR", min_max(times, 1));
    json samplers = json::array(), channels = json::array();
    auto channel = [&](int acc, index_t node, const char* path_name) {
      samplers.push_back({{"input", input}, {"output", acc}, {"interpolation", "LINEAR"}});
      channels.push_back({{"sampler", int(samplers.size()) - 1}, {"target", {{"node", node}, {"path", path_name}}}});
    };
    double extent = 0;  // for the "does this joint translate" test
    for (float v : s.rest_translation) extent = std::max(extent, double(std::abs(v)));
    if (s.translations.defined())
      for (float v : s.translations) extent = std::max(extent, double(std::abs(v)));
    const double moves = 1e-6 * std::max(extent, 1e-30);
    for (int j : order) {
      std::vector<float> q(std::size_t(T) * 4);
      Eigen::Quaterniond prev;
      for (index_t i = 0; i < T; ++i) {
        Eigen::Quaterniond r = quat(s.rotations, i * J + j).normalized();
        if (i > 0 && prev.dot(r) < 0) r.coeffs() = -r.coeffs();
        prev = r;
        const double c[4] = {r.x(), r.y(), r.z(), r.w()};
        for (int k = 0; k < 4; ++k) q[std::size_t(4 * i + k)] = float(c[k]);
      }
      channel(bin.add(q, 0, kFloat, std::size_t(T), "VEC4"), j, "rotation");
      if (!s.translations.defined() && j != root) continue;
      std::vector<float> t(std::size_t(T) * 3);
      bool varies = j == root;
      for (index_t i = 0; i < T; ++i)
        for (int c = 0; c < 3; ++c) {
          const float x = s.translations.defined() ? s.translations[(i * J + j) * 3 + c] : s.rest_translation[3 * j + c];
          t[std::size_t(3 * i + c)] = x;
          if (std::abs(double(x) - double(s.rest_translation[3 * j + c])) > moves) varies = true;
        }
      if (varies) channel(bin.add(t, 0, kFloat, std::size_t(T), "VEC3"), j, "translation");
    }
    doc["animations"] =
        json::array({json::object({{"name", s.animation_name}, {"samplers", samplers}, {"channels", channels}})});
  }
  doc["accessors"] = bin.accessors;
  doc["bufferViews"] = bin.views;
  doc["buffers"] = json::array({json::object(
      {{"byteLength", bin.bytes.size()}, {"uri", uri_encode(std::filesystem::path(bin_path).filename().string())}})});

  // ---- both files, atomically ----
  const std::string text = doc.dump(1) + "\n";
  const std::string tmp_bin = write_temp(bin_path, bin.bytes, "write_gltf");
  std::string tmp_gltf;
  try {
    tmp_gltf = write_temp(path, text, "write_gltf");
  } catch (...) {
    std::remove(tmp_bin.c_str());
    throw;
  }
  if (std::rename(tmp_bin.c_str(), bin_path.c_str()) != 0) {
    const int e = errno;
    std::remove(tmp_bin.c_str());
    std::remove(tmp_gltf.c_str());
    fail("write_gltf: ", bin_path, ": cannot rename the temp file into place (", std::strerror(e), ")");
  }
  if (std::rename(tmp_gltf.c_str(), path.c_str()) != 0) {
    const int e = errno;
    std::remove(tmp_gltf.c_str());
    std::remove(bin_path.c_str());
    fail("write_gltf: ", path, ": cannot rename the temp file into place (", std::strerror(e), ")");
  }
}

// ---- scenes --------------------------------------------------------------------------------------

// Area-weighted vertex normals of a triangle mesh; a vertex in no (non-degenerate) triangle gets +y.
inline Points vertex_normals(const Points& positions, const Faces& faces) {
  Eigen::MatrixXd n = Eigen::MatrixXd::Zero(positions.rows(), 3);
  for (Eigen::Index f = 0; f < faces.rows(); ++f) {
    const Eigen::Vector3d a = positions.row(faces(f, 0)).cast<double>().transpose();
    const Eigen::Vector3d b = positions.row(faces(f, 1)).cast<double>().transpose();
    const Eigen::Vector3d c = positions.row(faces(f, 2)).cast<double>().transpose();
    const Eigen::Vector3d x = (b - a).cross(c - a);  // |x| = twice the area
    for (int k = 0; k < 3; ++k) n.row(faces(f, k)) += x.transpose();
  }
  Points out(positions.rows(), 3);
  for (Eigen::Index v = 0; v < positions.rows(); ++v) {
    const double l = n.row(v).norm();
    if (l > 1e-30) out.row(v) = (n.row(v) / l).cast<float>();
    else out.row(v) << 0.0f, 1.0f, 0.0f;
  }
  return out;
}

// The scene of a mesh skinned with marionette's LBS (geometry/skinning.hpp) from identity rest rotations:
// joint j maps a bind-pose vertex x to Q_{t,j} (x - bind_j) + mu_{t,j}. glTF computes exactly that from
// these nodes: bind pose = joints at bind_j, unrotated (inverseBindMatrix_j = translate(-bind_j)); per
// frame, local rotation Q_parent^T Q_j and local translation Q_parent^T (mu_j - mu_parent) (the root's
// are global). bind (J, >=3), rot (T, J, 3, 3) global rotations, joints (T, J, >=3) global positions.
inline GltfScene gltf_lbs_scene(const Points& positions, const Faces& faces, const SkinWeights& w, const std::vector<int>& parents,
                                const std::vector<std::string>& names, const Tensor<float>& bind, const Tensor<float>& rot,
                                const Tensor<float>& joints, double frame_time) {
  const std::string who = "gltf_lbs_scene";
  tree_order(parents, who);
  const index_t J = index_t(parents.size());
  skin_detail::check_points(bind, 2, J, "bind joints", who);
  skin_detail::check_points(joints, 3, J, "joints", who);
  const index_t T = joints.dim(0);
  skin_detail::check_rotations(rot, 4, J, "rotations", who);
  MARIONETTE_CHECK(rot.dim(0) == T, who, ": rotations ", rot.shape(), " for joints ", joints.shape());
  GltfScene s;
  s.positions = positions;
  s.faces = faces;
  s.skin = w;
  s.parents = parents;
  s.names = names;
  s.frame_time = frame_time;
  s.rest_translation = Tensor<float>({J, 3});
  for (index_t j = 0; j < J; ++j) {
    const int p = parents[std::size_t(j)];
    const Eigen::Vector3d t = p < 0 ? skin_detail::xyz(bind, j) : Eigen::Vector3d(skin_detail::xyz(bind, j) - skin_detail::xyz(bind, p));
    for (int c = 0; c < 3; ++c) s.rest_translation[3 * j + c] = float(t[c]);
  }
  s.rotations = Tensor<float>({T, J, 4});
  s.translations = Tensor<float>({T, J, 3});
  for (index_t t = 0; t < T; ++t)
    for (index_t j = 0; j < J; ++j) {
      const int p = parents[std::size_t(j)];
      const Eigen::Matrix3d Q = skin_detail::mat(rot, t * J + j);
      const Eigen::Vector3d mu = skin_detail::xyz(joints, t * J + j);
      Eigen::Matrix3d Ql = Q;
      Eigen::Vector3d tl = mu;
      if (p >= 0) {
        const Eigen::Matrix3d Qp = skin_detail::mat(rot, t * J + p);
        Ql = Qp.transpose() * Q;
        tl = Qp.transpose() * (mu - skin_detail::xyz(joints, t * J + p));
      }
      // The nearest rotation to Ql (float input need not be exactly orthonormal).
      const Eigen::Quaterniond q(kabsch_rotation({Eigen::Vector3d::UnitX(), Eigen::Vector3d::UnitY(), Eigen::Vector3d::UnitZ()},
                                                 {Ql.col(0), Ql.col(1), Ql.col(2)}));
      const double c[4] = {q.x(), q.y(), q.z(), q.w()};
      for (int k = 0; k < 4; ++k) s.rotations[(t * J + j) * 4 + k] = float(c[k]);
      for (int k = 0; k < 3; ++k) s.translations[(t * J + j) * 3 + k] = float(tl[k]);
    }
  return s;
}

struct ProxyOptions {
  double thickness = 0.1;       // half-width of a bone's box as a fraction of the bone's length
  double min_thickness = 0.01;  // ... and at least this fraction of the rest skeleton's largest extent
};

// A "skinned proxy" for a skeleton without a mesh: one box per bone parent->child (rest pose), rigidly
// bound to the parent joint, which is the joint whose rotation turns that bone in BVH's convention. A
// skeleton without bones gets one cube at the root. rest (J, >=3).
struct ProxyMesh {
  Points positions;
  Faces faces;
  SkinWeights skin;  // (V, 1)
};
inline ProxyMesh proxy_bone_mesh(const Tensor<float>& rest, const std::vector<int>& parents, const ProxyOptions& o = {}) {
  const std::string who = "proxy_bone_mesh";
  tree_order(parents, who);
  const index_t J = index_t(parents.size());
  skin_detail::check_points(rest, 2, J, "rest joints", who);
  MARIONETTE_CHECK(o.thickness >= 0 && o.min_thickness >= 0 && o.thickness + o.min_thickness > 0, who,
                   ": thickness ", o.thickness, " and min_thickness ", o.min_thickness, " must be >= 0, not both 0");
  Eigen::Vector3d lo = skin_detail::xyz(rest, 0), hi = lo;
  for (index_t j = 1; j < J; ++j) {
    lo = lo.cwiseMin(skin_detail::xyz(rest, j));
    hi = hi.cwiseMax(skin_detail::xyz(rest, j));
  }
  const double extent = (hi - lo).maxCoeff();
  struct Box {
    Eigen::Vector3d base, axis;  // from base along axis (full length)
    double h;
    int joint;
  };
  std::vector<Box> boxes;
  for (index_t c = 0; c < J; ++c) {
    const int p = parents[std::size_t(c)];
    if (p < 0) continue;
    const Eigen::Vector3d a = skin_detail::xyz(rest, p), d = skin_detail::xyz(rest, c) - a;
    if (d.norm() <= 1e-9 * std::max(extent, 1e-30)) continue;  // a zero-length bone has no box
    boxes.push_back({a, d, std::max(o.thickness * d.norm(), o.min_thickness * extent), p});
  }
  const int root = tree_root(parents);
  if (boxes.empty()) {
    const double h = std::max(o.min_thickness * extent, 1e-3);
    boxes.push_back({skin_detail::xyz(rest, root) - Eigen::Vector3d(0, h, 0), Eigen::Vector3d(0, 2 * h, 0), h, root});
  }
  ProxyMesh m;
  const index_t B = index_t(boxes.size());
  m.positions.resize(8 * B, 3);
  m.faces.resize(12 * B, 3);
  m.skin.joints = Tensor<int>({8 * B, 1});
  m.skin.weights = Tensor<float>::ones({8 * B, 1});
  // Corner i = base + (i & 4 ? axis : 0) +- h u +- h v; the 6 quads as corner lists.
  static const int quads[6][4] = {{0, 1, 3, 2}, {4, 6, 7, 5}, {0, 4, 5, 1}, {2, 3, 7, 6}, {0, 2, 6, 4}, {1, 5, 7, 3}};
  for (index_t b = 0; b < B; ++b) {
    const Box& x = boxes[std::size_t(b)];
    const Eigen::Vector3d n = x.axis.normalized();
    const Eigen::Vector3d e = std::abs(n.x()) < 0.9 ? Eigen::Vector3d::UnitX() : Eigen::Vector3d::UnitY();
    const Eigen::Vector3d u = n.cross(e).normalized(), v = n.cross(u);
    Eigen::Vector3d corner[8];
    for (int i = 0; i < 8; ++i) {
      corner[i] = x.base + ((i & 4) ? x.axis : Eigen::Vector3d::Zero()) + ((i & 1) ? x.h : -x.h) * u + ((i & 2) ? x.h : -x.h) * v;
      m.positions.row(8 * b + i) = corner[i].cast<float>().transpose();
      m.skin.joints[8 * b + i] = x.joint;
    }
    const Eigen::Vector3d centre = x.base + 0.5 * x.axis;
    for (int f = 0; f < 6; ++f)
      for (int t = 0; t < 2; ++t) {
        int tri[3] = {quads[f][0], quads[f][1 + t], quads[f][2 + t]};
        const Eigen::Vector3d nrm = (corner[tri[1]] - corner[tri[0]]).cross(corner[tri[2]] - corner[tri[0]]);
        if (nrm.dot(corner[tri[0]] - centre) < 0) std::swap(tri[1], tri[2]);  // counter-clockwise seen from outside
        for (int k = 0; k < 3; ++k) m.faces(12 * b + 2 * f + t, k) = int(8 * b + tri[k]);
      }
  }
  return m;
}

// Keypoint motion kp (T, K, >=3) (generated, interpolated or detected) as a skinned proxy with BVH-style
// joint rotations (joint_motion_from_keypoints: rest = frame rest_frame, only the root translates).
// Joint j is keypoint kept[j] (kept empty: every keypoint, J = K); parents and names are over the J joints.
inline GltfScene gltf_keypoint_scene(const Tensor<float>& kp, const std::vector<int>& parents, const std::vector<std::string>& names,
                                     int rest_frame, double frame_time, const std::vector<int>& kept = {},
                                     const ProxyOptions& proxy = {}) {
  const std::string who = "gltf_keypoint_scene";
  MARIONETTE_CHECK(kp.defined() && kp.rank() == 3 && kp.dim(2) >= 3, who, ": keypoints must be (T, K, >=3), got ",
                   gltf_detail::shape_str(kp));
  const index_t T = kp.dim(0), K = kp.dim(1), C = kp.dim(2), J = index_t(parents.size());
  std::vector<int> cols = kept;
  if (cols.empty())
    for (index_t k = 0; k < K; ++k) cols.push_back(int(k));
  MARIONETTE_CHECK(index_t(cols.size()) == J, who, ": ", cols.size(), " keypoints selected for a skeleton of ", J, " joints");
  Tensor<float> x({T, J, 3});
  for (index_t j = 0; j < J; ++j) {
    const int k = cols[std::size_t(j)];
    MARIONETTE_CHECK(k >= 0 && k < K, who, ": joint ", j, " is keypoint ", k, " of ", K);
    for (index_t t = 0; t < T; ++t)
      for (int c = 0; c < 3; ++c) x[(t * J + j) * 3 + c] = kp[(t * K + k) * C + c];
  }
  const JointMotion jm = joint_motion_from_keypoints(x, parents, rest_frame);
  Tensor<float> rest({J, 3});
  std::copy_n(x.data() + index_t(rest_frame) * J * 3, J * 3, rest.data());
  const ProxyMesh pm = proxy_bone_mesh(rest, parents, proxy);
  GltfScene s;
  s.positions = pm.positions;
  s.faces = pm.faces;
  s.skin = pm.skin;
  s.parents = parents;
  s.names = names;
  s.rest_translation = jm.rest_offsets;
  s.frame_time = frame_time;
  s.rotations = jm.rotations;
  s.translations = Tensor<float>({T, J, 3});
  for (index_t t = 0; t < T; ++t) {
    std::copy_n(jm.rest_offsets.data(), J * 3, s.translations.data() + t * J * 3);
    const int root = tree_root(parents);
    for (int c = 0; c < 3; ++c) s.translations[(t * J + root) * 3 + c] = jm.root_translation[3 * t + c];
  }
  s.mesh_name = "skeleton_proxy";
  return s;
}

inline void write_keypoint_motion_gltf(const std::string& path, const Tensor<float>& kp, const std::vector<int>& parents,
                                       const std::vector<std::string>& names, int rest_frame, double frame_time,
                                       const std::vector<int>& kept = {}, const ProxyOptions& proxy = {}) {
  write_gltf(path, gltf_keypoint_scene(kp, parents, names, rest_frame, frame_time, kept, proxy));
}

}  // namespace marionette
