// marionette/io/assimp_scene.hpp: reads a rigged, animated character with the Open Asset Import Library
// (Debian's libassimp-dev: FBX, glTF 2, Collada, DirectX .x, Blender, MD5, ...) into a SceneRig
// (io/scene.hpp), which sample_scene turns into a point-cloud sequence and its ground-truth joints.
//
//   SceneRig rig = assimp_rig("dancer.fbx");              // the file's first animation
//   SceneClip c = sample_scene(rig, SceneSampling{});     // 30 fps, 20,000 surface points per frame
//
// Optional: the library does not need assimp; CMake links it into the marionette command when it finds
// it (`marionette import`), and only code that includes this header needs it. Polygons are triangulated
// (aiProcess_Triangulate), points and lines dropped; nodes are numbered in depth-first order; a bone or a
// channel names its node, and the first node of that name is taken (assimp's own rule). A file assimp
// cannot read, one without an animation, or an animation index out of range is a marionette::Error that
// names the file. A skinned mesh that several nodes instance is read once (its bones pose it, not its node).
// A file that assimp's own validation rejects is read again without it (assimp_read says why): real files
// fail it over things marionette checks itself or does not use, and every array, index, time and coordinate
// used here is checked (below and in validate_rig, sample_scene).
#pragma once
#include <assimp/postprocess.h>
#include <assimp/scene.h>

#include <assimp/Importer.hpp>
#include <limits>
#include <memory>
#include <string>
#include <tuple>
#include <unordered_map>
#include <utility>
#include <vector>

#include "scene.hpp"

namespace marionette {

// How marionette asks assimp to read a file: polygons as triangles, points and lines split off, the scene
// validated (assimp_read retries without kAssimpValidate when that alone fails).
constexpr unsigned kAssimpValidate = aiProcess_ValidateDataStructure;
constexpr unsigned kAssimpFlags = aiProcess_Triangulate | aiProcess_SortByPType | kAssimpValidate;

namespace assimp_detail {

inline Eigen::Matrix4d matrix(const aiMatrix4x4& m) {
  Eigen::Matrix4d M;
  M << m.a1, m.a2, m.a3, m.a4, m.b1, m.b2, m.b3, m.b4, m.c1, m.c2, m.c3, m.c4, m.d1, m.d2, m.d3, m.d4;
  return M;
}

// An array of `count` items that an unvalidated scene may leave null; `what` names it (pieces of the message,
// joined only when the check fails: it runs once per face).
template <class... What>
inline void check_array(const void* p, unsigned count, const std::string& path, const What&... what) {
  MARIONETTE_CHECK(p != nullptr || count == 0, path, ": ", what..., " says ", count, " but has none");
}

inline void add_nodes(const aiNode* node, int parent, SceneRig& rig, std::vector<const aiNode*>& order,
                      const std::string& path) {
  MARIONETTE_CHECK(node != nullptr, path, ": a node of the scene graph is missing");
  check_array(node->mChildren, node->mNumChildren, path, "node '", node->mName.C_Str(), "'s children");
  check_array(node->mMeshes, node->mNumMeshes, path, "node '", node->mName.C_Str(), "'s meshes");
  const int index = int(order.size());
  order.push_back(node);
  rig.node_names.emplace_back(node->mName.C_Str());
  rig.node_parents.push_back(parent);
  rig.node_rest.push_back(matrix(node->mTransformation));
  for (unsigned c = 0; c < node->mNumChildren; ++c) add_nodes(node->mChildren[c], index, rig, order, path);
}

}  // namespace assimp_detail

// The animation's time range in ticks: from its first key to its last over all channels (the declared
// mDuration only when there are no keys: files disagree on whether it counts from 0 or from the first key).
// Missing arrays of an unvalidated scene count as no keys.
inline std::pair<double, double> assimp_key_range(const aiAnimation* an) {
  double lo = std::numeric_limits<double>::infinity(), hi = -lo;
  auto take = [&](unsigned n, const auto* keys) {
    if (n > 0 && keys) lo = std::min(lo, keys[0].mTime), hi = std::max(hi, keys[n - 1].mTime);
  };
  for (unsigned c = 0; c < an->mNumChannels && an->mChannels; ++c) {
    const aiNodeAnim* ch = an->mChannels[c];
    if (ch == nullptr) continue;
    take(ch->mNumPositionKeys, ch->mPositionKeys);
    take(ch->mNumRotationKeys, ch->mRotationKeys);
    take(ch->mNumScalingKeys, ch->mScalingKeys);
  }
  if (lo > hi) lo = 0, hi = std::max(0.0, an->mDuration);  // no keys at all: the declared duration
  return {lo, hi};
}

// The ticks per second assimp gives, or its default of 25 when the file leaves it unset.
inline double assimp_ticks_per_second(const aiAnimation* an) {
  return an->mTicksPerSecond > 0 ? an->mTicksPerSecond : 25.0;
}

inline SceneRig assimp_rig(const aiScene* scene, int animation, const std::string& path) {
  using namespace assimp_detail;
  MARIONETTE_CHECK(scene && scene->mRootNode, path, ": the file has no scene graph");
  SceneRig rig;
  rig.source = path;
  std::vector<const aiNode*> order;
  add_nodes(scene->mRootNode, -1, rig, order, path);
  check_array(scene->mMeshes, scene->mNumMeshes, path, "the scene's mesh count");
  check_array(scene->mAnimations, scene->mNumAnimations, path, "the scene's animation count");
  std::unordered_map<std::string, int> by_name;
  for (std::size_t i = 0; i < order.size(); ++i) by_name.emplace(rig.node_names[i], int(i));  // first one wins
  rig.channels.resize(order.size());

  // Meshes, once per node that instances them; a skinned mesh only once, since its pose comes from its bones
  // and not from the node (two instances would be the same surface twice, twice as densely sampled).
  std::vector<char> skinned_taken(scene->mNumMeshes, 0);
  for (std::size_t i = 0; i < order.size(); ++i) {
    for (unsigned k = 0; k < order[i]->mNumMeshes; ++k) {
      MARIONETTE_CHECK(order[i]->mMeshes[k] < scene->mNumMeshes, path, ": node '", rig.node_names[i],
                       "' names mesh ", order[i]->mMeshes[k], " of ", scene->mNumMeshes);
      const aiMesh* am = scene->mMeshes[order[i]->mMeshes[k]];
      MARIONETTE_CHECK(am != nullptr, path, ": mesh ", order[i]->mMeshes[k], " is missing");
      const std::string mesh = "mesh '" + std::string(am->mName.C_Str()) + "'";
      check_array(am->mVertices, am->mNumVertices, path, mesh, "'s vertex count");
      check_array(am->mFaces, am->mNumFaces, path, mesh, "'s face count");
      check_array(am->mBones, am->mNumBones, path, mesh, "'s bone count");
      if (am->mNumBones > 0 && std::exchange(skinned_taken[order[i]->mMeshes[k]], 1)) continue;
      SceneMesh m;
      m.name = am->mName.C_Str();
      m.node = int(i);
      m.vertices.resize(am->mNumVertices, 3);
      for (unsigned v = 0; v < am->mNumVertices; ++v)
        m.vertices.row(v) << am->mVertices[v].x, am->mVertices[v].y, am->mVertices[v].z;
      index_t tri = 0;
      for (unsigned f = 0; f < am->mNumFaces; ++f) tri += am->mFaces[f].mNumIndices == 3;
      m.faces.resize(tri, 3);
      tri = 0;
      for (unsigned f = 0; f < am->mNumFaces; ++f) {
        const aiFace& face = am->mFaces[f];
        if (face.mNumIndices != 3) continue;
        check_array(face.mIndices, face.mNumIndices, path, mesh, "'s face ", f);
        m.faces.row(tri++) << int(face.mIndices[0]), int(face.mIndices[1]), int(face.mIndices[2]);
      }
      for (unsigned b = 0; b < am->mNumBones; ++b) {
        const aiBone* ab = am->mBones[b];
        MARIONETTE_CHECK(ab != nullptr, path, ": bone ", b, " of ", mesh, " is missing");
        check_array(ab->mWeights, ab->mNumWeights, path, "bone '", ab->mName.C_Str(), "'s weight count");
        auto it = by_name.find(ab->mName.C_Str());
        MARIONETTE_CHECK(it != by_name.end(), path, ": bone '", ab->mName.C_Str(), "' of mesh '", m.name,
                         "' names no node of the scene");
        SceneBone bone;
        bone.node = it->second;
        bone.offset = matrix(ab->mOffsetMatrix);
        bone.weights.reserve(ab->mNumWeights);
        for (unsigned w = 0; w < ab->mNumWeights; ++w)
          bone.weights.emplace_back(int(ab->mWeights[w].mVertexId), ab->mWeights[w].mWeight);
        m.bones.push_back(std::move(bone));
      }
      rig.meshes.push_back(std::move(m));
    }
  }

  // The animation.
  MARIONETTE_CHECK(scene->mNumAnimations > 0, path, ": the file has no animation (marionette needs an animated "
                                                    "character; a still mesh can be read as one .obj frame)");
  MARIONETTE_CHECK(animation >= 0 && unsigned(animation) < scene->mNumAnimations, path, ": animation ", animation,
                   " asked for, the file has ", scene->mNumAnimations, " (0 to ", scene->mNumAnimations - 1, ")");
  const aiAnimation* an = scene->mAnimations[animation];
  MARIONETTE_CHECK(an != nullptr, path, ": animation ", animation, " is missing");
  check_array(an->mChannels, an->mNumChannels, path, "the animation's channel count");
  rig.animation_name = an->mName.C_Str();
  rig.ticks_per_second = assimp_ticks_per_second(an);
  for (unsigned c = 0; c < an->mNumChannels; ++c) {
    const aiNodeAnim* ch = an->mChannels[c];
    MARIONETTE_CHECK(ch != nullptr, path, ": animation channel ", c, " is missing");
    check_array(ch->mPositionKeys, ch->mNumPositionKeys, path, "animation channel ", c, "'s position key count");
    check_array(ch->mRotationKeys, ch->mNumRotationKeys, path, "animation channel ", c, "'s rotation key count");
    check_array(ch->mScalingKeys, ch->mNumScalingKeys, path, "animation channel ", c, "'s scaling key count");
    auto it = by_name.find(ch->mNodeName.C_Str());
    MARIONETTE_CHECK(it != by_name.end(), path, ": animation channel ", c, " names node '", ch->mNodeName.C_Str(),
                     "', which the scene does not have");
    SceneChannel& sc = rig.channels[std::size_t(it->second)];
    for (unsigned k = 0; k < ch->mNumPositionKeys; ++k) {
      const aiVectorKey& key = ch->mPositionKeys[k];
      sc.position.push_back({key.mTime, Eigen::Vector3d(key.mValue.x, key.mValue.y, key.mValue.z)});
    }
    for (unsigned k = 0; k < ch->mNumRotationKeys; ++k) {
      const aiQuatKey& key = ch->mRotationKeys[k];
      sc.rotation.push_back({key.mTime, Eigen::Quaterniond(key.mValue.w, key.mValue.x, key.mValue.y, key.mValue.z)});
    }
    for (unsigned k = 0; k < ch->mNumScalingKeys; ++k) {
      const aiVectorKey& key = ch->mScalingKeys[k];
      sc.scaling.push_back({key.mTime, Eigen::Vector3d(key.mValue.x, key.mValue.y, key.mValue.z)});
    }
  }
  std::tie(rig.start, rig.end) = assimp_key_range(an);
  validate_rig(rig);
  return rig;
}

// A file as assimp read it: the importer owns the scene (keep it alive while the scene is used).
struct AssimpFile {
  std::unique_ptr<Assimp::Importer> importer;
  const aiScene* scene = nullptr;
  std::string warning;  // set when the scene was read without assimp's validation, to assimp's complaint
};

// Reads `path`; a missing file, one assimp cannot read, or an incomplete scene is an Error naming the file.
// When assimp reads the file but its validation rejects the scene, the file is read again, by a fresh
// importer (some of assimp's readers, OpenGEX's, keep state and crash on a second read) and without the
// validation, and `warning` quotes the complaint. Example: Minetest's player model (character.b3d, Debian's
// minetest-data), whose keys run one tick past the duration that assimp's B3D reader declares; Blender and
// Minetest read it.
inline AssimpFile assimp_read(const std::string& path) {
  MARIONETTE_CHECK(std::filesystem::is_regular_file(path), path, ": no such file");
  AssimpFile f;
  f.importer = std::make_unique<Assimp::Importer>();
  f.scene = f.importer->ReadFile(path, kAssimpFlags);
  if (f.scene == nullptr && std::string(f.importer->GetErrorString()).rfind("Validation failed", 0) == 0) {
    const std::string complaint = f.importer->GetErrorString();
    f.importer = std::make_unique<Assimp::Importer>();
    f.scene = f.importer->ReadFile(path, kAssimpFlags & ~kAssimpValidate);
    if (f.scene != nullptr) f.warning = "assimp's validation failed (" + complaint + "); read without it";
  }
  MARIONETTE_CHECK(f.scene != nullptr, path, ": assimp cannot read it: ", f.importer->GetErrorString());
  MARIONETTE_CHECK(!(f.scene->mFlags & AI_SCENE_FLAGS_INCOMPLETE), path, ": assimp read an incomplete scene");
  return f;
}

inline SceneRig assimp_rig(const std::string& path, int animation = 0) {
  const AssimpFile f = assimp_read(path);
  return assimp_rig(f.scene, animation, path);
}

}  // namespace marionette
