// marionette/pipeline/retarget.hpp: motion retargeting (spec 7 "Retargeting", the authors' vis_retarget.py):
// a source sequence's motion drives a single-frame target mesh through the learned skeleton, by linear
// blend skinning (geometry/skinning.hpp).
//
//   auto dm  = pipeline::load_dynamics_model("runs/arm-dyn");
//   auto det = pipeline::load_detector_of(*dm);
//   pipeline::RetargetResult r = pipeline::retarget(*dm, *det, source_seq, read_target_mesh("ninja.obj"), {});
//   r.vertices (T, V, 3): the animated target, in the TARGET mesh's own coordinates and units; r.faces;
//   r.joints (T, K, 4); r.skeleton; r.rotations (T, K, 3, 3); write_retarget_gltf("out.gltf", r);
//   // or, from files (a stage-2 run, or a stage-1 run with rotations = "keypoints"):
//   auto r2 = pipeline::retarget_files("runs/arm-dyn", "source.npy", "ninja.obj", {});
//
// Steps (spec 7), with T source frames and K keypoints:
//   1. Source: frames start, start + s, ... of the source sequence are ONE clip: normalized together
//      (scale 1) and detected in one forward (detect_clip), giving (T, K, 4) in the clip's linspace frame.
//      Its intensities are replaced by frame 0's in every frame (as the code, "to consistently visualize rigs").
//      A source longer than source_window (40, the code's T) keeps the one normalization but is detected
//      in windows of 40 frames (detect_source), so that any length fits in memory.
//   2. Target: the mesh is normalized with scale 0.8 (spec 1.4) and run through the detector as a 1-frame
//      clip; its intensities are replaced by the source's frame-0 intensities.
//   3. Rotations (RetargetOptions::rotations):
//      "vrnn" (default; what the code does): both keypoint sets are encoded by the dynamics model with the
//        same skeleton (Vrnn::encode, best-of-S posterior, under NoGrad, noise Rng(seed): source first);
//        R^s_{t,k} and R^tgt_k are the decoded GLOBAL rotations; the target offsets are the model's frozen
//        directions o_k / |o_k| times the target's bone lengths (the median over its one frame).
//      "keypoints" (no dynamics model needed; our addition): R^tgt_k = I and R^s_{t,k} = the shortest-arc
//        rotation taking the target's bone parent(k)->k onto the source's bone at t (the root: Kabsch over
//        its child bones; geometry/skinning.hpp bone_rotations), the offsets the target's own bones. This
//        is export.hpp's Kabsch/shortest-arc approach in spec 5's FK convention (R_k turns the bone ending
//        at k), so FK reproduces every source bone direction with the target's bone lengths exactly; the
//        twist about a bone is the minimal one, where the VRNN decodes one.
//   4. New joints: mu'_root,t from the source, the others by FK: mu'_k = mu'_parent + R^s_{t,k} d_k, d_k the
//      target offsets; clipped to [-1, 1] (RetargetOptions::clip, as the code). RetargetOptions::root =
//      "relative" (our addition) starts the root at the target's own root and moves it by the source
//      root's displacement from frame 0, scaled by the ratio of the skeletons' bone lengths (the code
//      puts the target at the source's absolute root position in the normalized frame, which is where
//      a target of another size or pose may float or sink).
//   5. Skin weights: spec 7, H = 8, threshold 0.2 (geometry/skinning.hpp skin_weights).
//   6. LBS: p'_t = sum_k w_k [R^s_{t,k} (R^tgt_k)^T (p - mu^tgt_k) + mu'_{t,k}].
// Departures from vis_retarget.py, besides the two options above:
//   * Frames. The code computes the weights and the LBS with the mesh vertices in the normalized frame and
//     the keypoints in the linspace frame, which differ by up to ~1.6 voxels near the borders (spec 1.5).
//     Here the vertices are mapped into the keypoints' linspace frame for the weights (so H = 8 means the
//     network's units), and the LBS runs in the target's input coordinates on joints mapped back through
//     the target's normalization (linspace -> normalized -> input, a uniform scale plus a shift, so
//     rotations and the LBS commute with it). The output is in the target mesh's coordinates and units.
//   * Target voxels. The code voxelizes only the mesh vertices; a mesh with faces is voxelized here from
//     its vertices plus `target_samples` area-weighted surface samples (the training data are surface
//     samples, spec 1.1), so large faces of a coarse mesh still fill their cells.
//   * Skin-weight guards (a dim root, no valid joint) as geometry/skinning.hpp describes.
#pragma once
#include <cstdint>
#include <filesystem>
#include <string>
#include <vector>

#include "../geometry/skinning.hpp"
#include "../io/gltf.hpp"
#include "../io/obj.hpp"
#include "../io/ply.hpp"
#include "stage1.hpp"
#include "stage2.hpp"

namespace marionette::pipeline {

struct RetargetOptions {
  std::string rotations = "vrnn";  // "vrnn" (the dynamics model's posterior, the code) or "keypoints"
  std::string root = "source";     // "source" (the code) or "relative"
  int source_start = 0;
  int source_frames = 0;           // 0: every frame from source_start on, at source_sample_rate
  int source_sample_rate = 1;
  int source_window = 40;          // detector forward passes of at most this many frames (the code's T = 40)
  double target_scale = 0.8;       // spec 1.4's scale for the target's normalization
  int target_samples = 20000;      // surface samples added to the target's vertices for its voxels (0: vertices only)
  std::uint64_t seed = 0;          // the posterior noise ("vrnn") and the surface samples
  SkinOptions skin;                // hardness 8, threshold 0.2
  bool clip = true;                // clip the new joints to [-1, 1] in the network frame (the code)
  void validate() const {
    MARIONETTE_CHECK(rotations == "vrnn" || rotations == "keypoints", "retarget: rotations must be vrnn or keypoints, got '",
                     rotations, "'");
    MARIONETTE_CHECK(root == "source" || root == "relative", "retarget: root must be source or relative, got '", root, "'");
    MARIONETTE_CHECK(source_start >= 0 && source_frames >= 0 && source_sample_rate >= 1, "retarget: source_start ", source_start,
                     " and source_frames ", source_frames, " must be >= 0 and source_sample_rate ", source_sample_rate, " >= 1");
    MARIONETTE_CHECK(target_scale > 0 && target_scale <= 1 && std::isfinite(target_scale), "retarget: target_scale ",
                     target_scale, " must be in (0, 1]");
    MARIONETTE_CHECK(target_samples >= 0, "retarget: target_samples ", target_samples, " must be >= 0");
    MARIONETTE_CHECK(source_window >= 1, "retarget: source_window ", source_window, " must be >= 1");
    MARIONETTE_CHECK(skin.hardness >= 0 && std::isfinite(skin.hardness) && std::isfinite(skin.threshold),
                     "retarget: skin hardness ", skin.hardness, " must be finite and >= 0, threshold ", skin.threshold, " finite");
  }
};

struct RetargetResult {
  Tensor<float> vertices;          // (T, V, 3) the animated target mesh, target coordinates
  Points rest_vertices;            // (V, 3) the target mesh as given
  Faces faces;                     // the target's triangles (empty for a point cloud)
  Skeleton skeleton;               // the model's skeleton over the K keypoints
  Tensor<float> target_keypoints;  // (K, 4) mu^tgt, target coordinates; intensities = the source's frame 0
  Tensor<float> joints;            // (T, K, 4) mu'_t, target coordinates; the same intensities
  Tensor<float> rotations;         // (T, K, 3, 3) R^s_{t,k} (R^tgt_k)^T: the rotation joint k applies (global)
  Tensor<float> source_rotations;  // (T, K, 3, 3) R^s
  Tensor<float> target_rotations;  // (K, 3, 3) R^tgt
  Tensor<float> source_keypoints;  // (T, K, 4) the source's detections, source coordinates; frame-0 intensities
  SkinWeights weights;             // (V, 2)
  std::vector<int> source_frames;  // which source frames were used
  double frame_time = 1.0 / 30;    // seconds between output frames
  ClipNormalization target_norm;   // target coordinates <-> the target's normalized frame
  int grid = 0;

  index_t frames() const { return vertices.defined() ? vertices.dim(0) : 0; }
  // Frame t as a mesh (for write_obj / write_ply).
  Mesh frame(index_t t) const {
    MARIONETTE_CHECK(t >= 0 && t < frames(), "RetargetResult::frame: frame ", t, " out of range (", frames(), " frames)");
    const index_t V = vertices.dim(1);
    Mesh m;
    m.vertices.resize(V, 3);
    std::copy_n(vertices.data() + t * V * 3, V * 3, m.vertices.data());
    m.faces = faces;
    return m;
  }
};

// A target mesh file: .obj (v/f) or .ply (vertices, faces if any).
inline Mesh read_target_mesh(const std::string& path) {
  MARIONETTE_CHECK(std::filesystem::exists(path), "retarget: ", path, ": no such target mesh file");
  const std::string e = io_detail::extension(path);
  Mesh m;
  if (e == ".obj") {
    m = read_obj(path);
  } else if (e == ".ply") {
    PlyData d = read_ply(path);
    m.vertices = d.vertices;
    m.faces = d.faces;
  } else {
    fail("retarget: ", path, ": the target must be an .obj or .ply mesh, got '", e, "'");
  }
  MARIONETTE_CHECK(m.vertices.rows() > 0, "retarget: ", path, ": the target mesh has no vertices");
  return m;
}

// The source's keypoints (T, K, 4) in the linspace frame of ONE normalization over all `frames` (spec 7: the
// source is one clip, so the root trajectory lives in one frame). The detector runs on windows of at most
// `window` frames, each seeing its own temporal mean in the context branch: with T <= window this is
// detect_clip exactly; longer sources stay within memory (a forward pass holds its frames' activations).
inline DetectedClip detect_source(const SkeletonModel<float>& m, const Sequence& seq, const std::vector<int>& frames, int window) {
  MARIONETTE_CHECK(!frames.empty() && window >= 1, "retarget: no source frames, or a window of ", window);
  if (int(frames.size()) <= window) return detect_clip(m, seq, frames);
  const int G = m.cfg.grid, K = m.cfg.keypoints, T = int(frames.size());
  DetectedClip d;
  d.norm = ClipNormalization::fit(select_frames(seq, frames));
  d.grid = G;
  d.frames = frames;
  d.keypoints = Tensor<float>({T, K, 4});
  NoGrad ng;
  for (int s = 0; s < T; s += window) {
    const int n = std::min(window, T - s);
    const std::vector<int> part(frames.begin() + s, frames.begin() + s + n);
    const Tensor<float> vox = voxelize(d.norm.to_normalized(select_frames(seq, part)), G);
    model::DetectorOutput<float> out = m.detector.forward(Var<float>(vox.reshape(std::vector<index_t>{1, n, 1, G, G, G})), false);
    std::copy_n(out.keypoints.value().data(), index_t(n) * K * 4, d.keypoints.data() + index_t(s) * K * 4);
  }
  return d;
}

// The target's keypoints: (K, 4) in the linspace frame of its own normalization (scale `scale`).
struct TargetDetection {
  Tensor<float> keypoints;
  ClipNormalization norm;
  int grid = 0;
};
inline TargetDetection detect_target(const SkeletonModel<float>& m, const Mesh& target, double scale = 0.8, int samples = 20000,
                                     std::uint64_t seed = 0, const std::string& name = "the target mesh") {
  MARIONETTE_CHECK(target.vertices.rows() > 0, "retarget: ", name, " has no vertices");
  io_detail::check_finite(target.vertices, "retarget", name);
  const int G = m.cfg.grid, K = m.cfg.keypoints;
  Sequence verts;
  verts.frames = {target.vertices};
  verts.source = name;
  TargetDetection d;
  d.norm = ClipNormalization::fit(verts, scale);
  d.grid = G;
  Sequence pts = verts;
  if (target.faces.rows() > 0 && samples > 0) {
    Rng rng(seed);
    const Points s = sample_surface(target, samples, rng);
    Points both(target.vertices.rows() + s.rows(), 3);
    both << target.vertices, s;
    pts.frames = {both};
  }
  const Tensor<float> vox = voxelize(d.norm.to_normalized(pts), G);
  NoGrad ng;
  model::DetectorOutput<float> out = m.detector.forward(Var<float>(vox.reshape(std::vector<index_t>{1, 1, 1, G, G, G})), false);
  d.keypoints = out.keypoints.value().reshape(std::vector<index_t>{K, 4}).clone();
  return d;
}

// Step 4 on plain tensors, in one frame (the network's): source (T, K, 4), target (K, 4), R (T, K, 3, 3)
// global rotations, offsets (K, 3) the target's. root_mode "source" or "relative"; `threshold` picks the
// bones that count for the relative mode's length ratio. Returns (T, K, 3).
inline Tensor<float> retarget_joints(const Tensor<float>& source, const Tensor<float>& target, const Tensor<float>& R,
                                     const Tensor<float>& offsets, const Skeleton& s, const std::string& root_mode, bool clip,
                                     double threshold = 0.2) {
  const std::string who = "retarget_joints";
  check_skeleton(s, who);
  const index_t K = s.size();
  MARIONETTE_CHECK(source.defined() && source.rank() == 3 && source.dim(1) == K && source.dim(2) == 4 && source.dim(0) >= 1, who,
                   ": source keypoints must be (T, ", K, ", 4), got ", source.defined() ? source.shape().to_string() : "undefined");
  MARIONETTE_CHECK(target.defined() && target.shape() == Shape({K, 4}), who, ": target keypoints must be (", K, ", 4), got ",
                   target.defined() ? target.shape().to_string() : "undefined");
  MARIONETTE_CHECK(root_mode == "source" || root_mode == "relative", who, ": root must be source or relative, got '", root_mode, "'");
  const index_t T = source.dim(0);
  auto xyz = [](const Tensor<float>& t, index_t row) { return Eigen::Vector3d(t[4 * row], t[4 * row + 1], t[4 * row + 2]); };
  Tensor<float> root({T, 3});
  const int r = s.root;
  double rho = 1;
  if (root_mode == "relative") {
    const Tensor<float> med = model::median_bone_lengths(source.reshape(std::vector<index_t>{1, T, K, 4}), s);
    double num = 0, den = 0;
    for (index_t k = 0; k < K; ++k)
      if (k != r && target[4 * k + 3] >= threshold) {
        num += Eigen::Vector3d(offsets[3 * k], offsets[3 * k + 1], offsets[3 * k + 2]).norm();
        den += med[k];
      }
    if (num > 0 && den > 0) rho = num / den;
  }
  for (index_t t = 0; t < T; ++t) {
    const Eigen::Vector3d p = root_mode == "source" ? xyz(source, t * K + r)
                                                    : Eigen::Vector3d(xyz(target, r) + rho * (xyz(source, t * K + r) - xyz(source, r)));
    for (int c = 0; c < 3; ++c) root[3 * t + c] = float(p[c]);
  }
  Tensor<float> mu = fk_joint_positions(root, R, offsets, s.parents);
  if (clip)
    for (float& v : mu) v = std::min(1.0f, std::max(-1.0f, v));
  return mu;
}

namespace detail {
inline RetargetResult run_retarget(const DynamicsModel* dm, const SkeletonModel<float>& det, const Skeleton& skel,
                                   const Sequence& source, const Mesh& target, const RetargetOptions& o,
                                   const std::string& target_name) {
  o.validate();
  const int K = det.cfg.keypoints, G = det.cfg.grid;
  if (dm) check_pair(*dm, det, "retarget");
  check_skeleton(skel, "retarget");
  MARIONETTE_CHECK(skel.size() == K, "retarget: the skeleton has ", skel.size(), " joints but the stage-1 model has K = ", K,
                   " keypoints");
  if (o.rotations == "vrnn") {
    MARIONETTE_CHECK(dm != nullptr, "retarget: rotations = vrnn needs a dynamics (stage-2) model; use rotations = keypoints",
                     " to retarget with the stage-1 model alone");
    MARIONETTE_CHECK(dm->fk != nullptr, "retarget: the dynamics model uses the '", dm->options.decoder,
                     "' decoder (the VRNN baseline), which has no joint rotations; use a rotation_fk model or rotations = keypoints");
  }
  MARIONETTE_CHECK(target.vertices.rows() > 0, "retarget: ", target_name, " has no vertices");
  io_detail::check_finite(target.vertices, "retarget", target_name);
  for (Eigen::Index f = 0; f < target.faces.rows(); ++f)
    for (int c = 0; c < 3; ++c)
      MARIONETTE_CHECK(target.faces(f, c) >= 0 && target.faces(f, c) < target.vertices.rows(), "retarget: ", target_name, ": face ",
                       f, " refers to vertex ", target.faces(f, c), " of ", target.vertices.rows());
  validate_sequence(source, 1);

  // 1. The source clip, its intensities fixed to frame 0's.
  const int L = int(source.frames.size());
  MARIONETTE_CHECK(o.source_start < L, "retarget: source_start ", o.source_start, " is out of range for a source of ", L, " frames");
  const int n = o.source_frames > 0 ? o.source_frames : (L - o.source_start + o.source_sample_rate - 1) / o.source_sample_rate;
  const DetectedClip src =
      detect_source(det, source, clip_frames(L, o.source_start, n, o.source_sample_rate, "retarget"), o.source_window);
  const index_t T = src.keypoints.dim(0);
  Tensor<float> skp = src.keypoints.clone();  // (T, K, 4) linspace
  for (index_t t = 1; t < T; ++t)
    for (index_t k = 0; k < K; ++k) skp[(t * K + k) * 4 + 3] = skp[k * 4 + 3];
  // 2. The target, with the source's intensities.
  TargetDetection tgt = detect_target(det, target, o.target_scale, o.target_samples, o.seed, target_name);
  Tensor<float> tkp = tgt.keypoints;  // (K, 4) linspace
  for (index_t k = 0; k < K; ++k) tkp[4 * k + 3] = skp[4 * k + 3];

  // 3. Rotations and the target offsets.
  Tensor<float> Rs, Rt, offsets;
  if (o.rotations == "vrnn") {
    NoGrad ng;
    Rng noise(o.seed);
    const auto& vrnn = *dm->fk;
    const model::VrnnEncoding<float> es = vrnn.encode(skp.reshape(std::vector<index_t>{1, T, K, 4}), noise);
    const model::VrnnEncoding<float> et = vrnn.encode(tkp.reshape(std::vector<index_t>{1, 1, K, 4}), noise);
    Rs = es.global_rot.reshape(std::vector<index_t>{T, K, 3, 3});
    Rt = et.global_rot.reshape(std::vector<index_t>{K, 3, 3});
    offsets = vrnn.offsets_from_lengths(et.lengths).reshape(std::vector<index_t>{K, 3});
  } else {
    Tensor<float> txyz({K, 3});
    offsets = Tensor<float>::zeros({K, 3});
    for (index_t k = 0; k < K; ++k) {
      const int p = skel.parents[std::size_t(k)];
      for (int c = 0; c < 3; ++c) {
        txyz[3 * k + c] = tkp[4 * k + c];
        if (p >= 0) offsets[3 * k + c] = tkp[4 * k + c] - tkp[4 * p + c];
      }
    }
    Rs = bone_rotations(txyz, skp, skel.parents);
    Rt = identity_rotations(K);
  }

  // 4. New joints, network frame, then everything into the target's coordinates.
  const Tensor<float> mu = retarget_joints(skp, tkp, Rs, offsets, skel, o.root, o.clip, o.skin.threshold);
  Tensor<float> mu4({T, K, 4});
  for (index_t i = 0; i < T * K; ++i) {
    for (int c = 0; c < 3; ++c) mu4[4 * i + c] = mu[3 * i + c];
    mu4[4 * i + 3] = skp[4 * (i % K) + 3];
  }
  RetargetResult r;
  r.skeleton = skel;
  r.target_keypoints = keypoints_to_input(tkp, tgt.norm, G);
  r.joints = keypoints_to_input(mu4, tgt.norm, G);
  r.source_keypoints = keypoints_to_input(skp, src.norm, G);
  r.source_rotations = Rs.clone();
  r.target_rotations = Rt.clone();
  r.source_frames = src.frames;
  r.frame_time = source.frame_time * o.source_sample_rate;
  r.target_norm = tgt.norm;
  r.grid = G;
  r.rest_vertices = target.vertices;
  r.faces = target.faces;

  // 5. Skin weights, with the vertices in the keypoints' (linspace) frame.
  const index_t V = target.vertices.rows();
  Tensor<float> vin({V, 3}), vlin({V, 3});
  for (index_t v = 0; v < V; ++v) {
    const Eigen::Vector3d q = tgt.norm.to_normalized(Eigen::Vector3d(target.vertices.row(v).cast<double>().transpose()));
    for (int c = 0; c < 3; ++c) {
      vin[3 * v + c] = target.vertices(v, c);
      vlin[3 * v + c] = float(normalized_to_linspace(q[c], G));
    }
  }
  r.weights = skin_weights(vlin, tkp, skel.parents, o.skin);

  // 6. LBS in the target's coordinates.
  r.vertices = linear_blend_skinning(vin, r.weights, r.target_keypoints, Rt, r.joints, Rs);
  r.rotations = Tensor<float>({T, K, 3, 3});
  for (index_t t = 0; t < T; ++t)
    for (index_t k = 0; k < K; ++k)
      skin_detail::put_mat(r.rotations, t * K + k, skin_detail::mat(Rs, t * K + k) * skin_detail::mat(Rt, k).transpose());
  return r;
}
}  // namespace detail

// Retargeting with a dynamics model (rotations "vrnn" or "keypoints"); the skeleton is the model's.
inline RetargetResult retarget(const DynamicsModel& dm, const SkeletonModel<float>& det, const Sequence& source, const Mesh& target,
                               const RetargetOptions& o = {}, const std::string& target_name = "the target mesh") {
  return detail::run_retarget(&dm, det, dm.skeleton, source, target, o, target_name);
}
// Retargeting with a stage-1 model alone (rotations must be "keypoints") and a skeleton over its K keypoints
// (e.g. skeleton_of(det)).
inline RetargetResult retarget(const SkeletonModel<float>& det, const Skeleton& skeleton, const Sequence& source, const Mesh& target,
                               const RetargetOptions& o, const std::string& target_name = "the target mesh") {
  return detail::run_retarget(nullptr, det, skeleton, source, target, o, target_name);
}

// From files: `run` is a stage-2 (dynamics) run folder or checkpoint, whose detector is loaded from the
// path it stores; with rotations = "keypoints" it may also be a stage-1 run (skeleton from its affinity).
// source: anything load_sequence reads; target: .obj or .ply.
inline RetargetResult retarget_files(const std::string& run, const std::string& source_path, const std::string& target_path,
                                     const RetargetOptions& o = {}, const LoadOptions& source_load = {}) {
  o.validate();
  std::string ckpt = run;
  if (std::filesystem::is_directory(run)) ckpt = detail::checkpoint_path(run);
  MARIONETTE_CHECK(std::filesystem::exists(ckpt), "retarget: ", ckpt, ": no such checkpoint");
  const int stage = detail::stage_of_config(io::read_checkpoint_info(ckpt).config);
  MARIONETTE_CHECK(stage == 1 || stage == 2, "retarget: ", ckpt, ": not a marionette run checkpoint (stage 1 or 2)");
  MARIONETTE_CHECK(stage == 2 || o.rotations == "keypoints", "retarget: ", ckpt,
                   " is a stage-1 (skeleton) checkpoint; rotations = vrnn needs a stage-2 (dynamics) run trained on it",
                   " (or use rotations = keypoints)");
  const Mesh target = read_target_mesh(target_path);
  const Sequence source = load_sequence(source_path, source_load);
  if (stage == 2) {
    const auto dm = load_dynamics_model(ckpt);
    const auto det = load_detector_of(*dm);
    return retarget(*dm, *det, source, target, o, target_path);
  }
  const auto det = load_skeleton_model(ckpt);
  return retarget(*det, skeleton_of(*det), source, target, o, target_path);
}

// The retargeted mesh as a skinned, animated glTF scene: glTF's skinning reproduces r.vertices (the
// bind pose is the target with its detected joints; io/gltf.hpp gltf_lbs_scene).
inline GltfScene retarget_gltf_scene(const RetargetResult& r) {
  GltfScene s = gltf_lbs_scene(r.rest_vertices, r.faces, r.weights, r.skeleton.parents, r.skeleton.names, r.target_keypoints,
                               r.rotations, r.joints, r.frame_time);
  if (r.faces.rows() > 0) s.normals = vertex_normals(r.rest_vertices, r.faces);
  s.mesh_name = "retarget";
  return s;
}
inline void write_retarget_gltf(const std::string& path, const RetargetResult& r) { write_gltf(path, retarget_gltf_scene(r)); }

}  // namespace marionette::pipeline
