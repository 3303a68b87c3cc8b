// marionette/pipeline/export.hpp: a detected skeleton and its keypoint trajectories as files that other
// tools open (docs/FORMATS.md): skeleton.json, keypoints.npy, skeleton.bvh, frames/*.ply, preview.png.
//
// The exported skeleton drops dim keypoints (mean intensity < 0.2, as the authors' metrics do) and
// re-links their children (model/skeleton.hpp prune_dim). keypoints.npy keeps all K keypoints.
// The BVH: the rest pose is an observed frame (rest_frame, not the random offset directions of the
// dynamics model); per frame, each joint's global rotation is the best rotation (Kabsch) taking its
// rest-pose child bones onto the observed ones (a single child: the shortest-arc rotation, which keeps
// the twist of the rest pose; a leaf inherits its parent's rotation); local = parent^T global.
// Bone lengths are those of the rest frame, so BVH joints follow the keypoints up to the length
// changes the detector shows. Channels: root Xposition Yposition Zposition Zrotation Xrotation
// Yrotation; others Zrotation Xrotation Yrotation (the de-facto ZXY order), degrees, input units.
// The whole folder is written as <out>.partial-<pid> and renamed into place at the end, so a killed or
// failed export leaves no half-written output (an older <out> is replaced only on success).
#pragma once
#include <unistd.h>

#include <Eigen/Geometry>
#include <Eigen/SVD>
#include <filesystem>
#include <string>
#include <vector>

#include "../geometry/skinning.hpp"
#include "../io/bvh.hpp"
#include "../io/npy.hpp"
#include "../io/ply.hpp"
#include "../io/skeleton_json.hpp"
#include "../model/skeleton.hpp"
#include "../viz/preview.hpp"

namespace marionette::pipeline {

// Mean intensity per keypoint over the frames of kp (L, K, 4).
inline std::vector<double> mean_intensity(const Tensor<float>& kp) {
  const index_t L = kp.dim(0), K = kp.dim(1);
  std::vector<double> m(std::size_t(K), 0.0);
  for (index_t f = 0; f < L; ++f)
    for (index_t k = 0; k < K; ++k) m[std::size_t(k)] += kp[(f * K + k) * 4 + 3] / double(L);
  return m;
}

inline Eigen::Vector3d keypoint(const Tensor<float>& kp, index_t f, index_t k) {
  const float* p = kp.data() + (f * kp.dim(1) + k) * 4;
  return Eigen::Vector3d(p[0], p[1], p[2]);
}

// BVH of the pruned skeleton over keypoint trajectories kp (L, K, 4); joint i of `ps` is keypoint
// ps.kept[i].
inline BvhMotion keypoints_to_bvh(const Tensor<float>& kp, const PrunedSkeleton& ps, int rest_frame,
                                  double frame_time) {
  const Skeleton& s = ps.skeleton;
  const int J = s.size();
  const index_t L = kp.dim(0);
  MARIONETTE_CHECK(rest_frame >= 0 && rest_frame < L, "keypoints_to_bvh: rest frame ", rest_frame, " out of range (",
                   L, " frames)");
  // File order = FK order, so parents come before children.
  std::vector<int> file_index(static_cast<std::size_t>(J), -1);
  for (std::size_t i = 0; i < s.order.size(); ++i) file_index[std::size_t(s.order[i])] = int(i);
  std::vector<std::vector<int>> children(static_cast<std::size_t>(J));
  for (int j = 0; j < J; ++j)
    if (s.parents[std::size_t(j)] >= 0) children[std::size_t(s.parents[std::size_t(j)])].push_back(j);
  auto pos = [&](index_t f, int j) { return keypoint(kp, f, ps.kept[std::size_t(j)]); };

  BvhMotion m;
  m.frame_time = frame_time;
  for (int j : s.order) {
    BvhJoint bj;
    bj.name = s.names.empty() ? "joint" + std::to_string(ps.kept[std::size_t(j)]) : s.names[std::size_t(j)];
    const int p = s.parents[std::size_t(j)];
    bj.parent = p < 0 ? -1 : file_index[std::size_t(p)];
    bj.offset = p < 0 ? Eigen::Vector3d::Zero() : Eigen::Vector3d(pos(rest_frame, j) - pos(rest_frame, p));
    if (p < 0) bj.channels = {"Xposition", "Yposition", "Zposition"};
    bj.channels.insert(bj.channels.end(), {"Zrotation", "Xrotation", "Yrotation"});
    if (children[std::size_t(j)].empty()) {
      bj.has_end_site = true;  // a short stub along the incoming bone, so importers see a bone
      bj.end_site = p < 0 ? Eigen::Vector3d(0, 0.01, 0) : Eigen::Vector3d(0.25 * bj.offset);
    }
    m.joints.push_back(bj);
  }
  int channels = 0;
  for (const auto& bj : m.joints) channels += int(bj.channels.size());
  m.frames = Eigen::MatrixXd::Zero(L, channels);
  std::vector<Eigen::Matrix3d> R(static_cast<std::size_t>(J));
  for (index_t f = 0; f < L; ++f) {
    for (int j : s.order) {
      const int p = s.parents[std::size_t(j)];
      const Eigen::Matrix3d g = joint_global_rotation(pos, rest_frame, f, j, children[std::size_t(j)],
                                                      p < 0 ? Eigen::Matrix3d::Identity() : R[std::size_t(p)]);
      R[std::size_t(j)] = g;
      const Eigen::Matrix3d local = p < 0 ? g : Eigen::Matrix3d(R[std::size_t(p)].transpose() * g);
      bvh_set_local_rotation(m, int(f), file_index[std::size_t(j)], local);
    }
    const Eigen::Vector3d r = pos(f, s.root);
    for (int d = 0; d < 3; ++d) m.frames(f, d) = r[d];
  }
  return m;
}

// dir/frame_XXXX.ply: the kept joints of `ps` over kp (L, K, 4), bones as edges.
inline void write_motion_ply_frames(const std::string& dir, const Tensor<float>& kp, const PrunedSkeleton& ps) {
  std::filesystem::create_directories(dir);
  const int J = ps.skeleton.size();
  Edges edges(J - 1, 2);
  int e = 0;
  for (int j = 0; j < J; ++j)
    if (ps.skeleton.parents[std::size_t(j)] >= 0) {
      edges(e, 0) = ps.skeleton.parents[std::size_t(j)];
      edges(e, 1) = j;
      ++e;
    }
  for (index_t f = 0; f < kp.dim(0); ++f) {
    Points v(J, 3);
    for (int j = 0; j < J; ++j) v.row(j) = keypoint(kp, f, ps.kept[std::size_t(j)]).cast<float>().transpose();
    PlyWriteOptions po;
    po.binary = false;
    po.edges = edges;
    char name[64];
    std::snprintf(name, sizeof name, "/frame_%04lld.ply", (long long)f);
    write_ply(dir + name, v, po);
  }
}

struct ExportOptions {
  double intensity_threshold = 0.2;
  int rest_frame = 0;
  double frame_time = 1.0 / 30;
  int preview_frames = 10;
  bool write_ply_frames = true;
};

namespace detail {
// Writes into a fresh staging folder, then swaps it into place.
template <class F>
void write_folder_atomically(const std::string& out_dir, F&& write_into) {
  namespace fs = std::filesystem;
  const fs::path out = fs::path(out_dir).lexically_normal();
  const fs::path parent = out.has_parent_path() ? out.parent_path() : fs::path(".");
  fs::create_directories(parent);
  const fs::path stage = parent / (out.filename().string() + ".partial-" + std::to_string(::getpid()));
  fs::remove_all(stage);
  fs::create_directories(stage);
  try {
    write_into(stage.string());
  } catch (...) {
    std::error_code ec;
    fs::remove_all(stage, ec);
    throw;
  }
  const fs::path old = parent / (out.filename().string() + ".old-" + std::to_string(::getpid()));
  if (fs::exists(out)) fs::rename(out, old);
  fs::rename(stage, out);
  std::error_code ec;
  fs::remove_all(old, ec);
}
}  // namespace detail

struct ExportSummary {
  PrunedSkeleton pruned;
  std::vector<double> mean_intensity;
};

// Writes the outputs of `marionette skeleton` for sequence `seq` with keypoints kp (L, K, 4) in input
// coordinates and the full skeleton `s` over the K keypoints. `extra` may add files to the folder.
inline ExportSummary export_skeleton(const std::string& out_dir, const Sequence& seq, const Tensor<float>& kp,
                                     const Skeleton& s, const ExportOptions& opt = {},
                                     const std::function<void(const std::string&)>& extra = nullptr) {
  MARIONETTE_CHECK(kp.rank() == 3 && kp.dim(2) == 4 && kp.dim(0) == index_t(seq.frames.size()) && kp.dim(1) == s.size(),
                   "export_skeleton: keypoints ", kp.shape(), " do not match ", seq.frames.size(), " frames and ",
                   s.size(), " skeleton joints");
  ExportSummary sum;
  sum.mean_intensity = mean_intensity(kp);
  sum.pruned = prune_dim(s, sum.mean_intensity, opt.intensity_threshold);
  const PrunedSkeleton& ps = sum.pruned;
  const int J = ps.skeleton.size();
  const index_t L = kp.dim(0);
  detail::write_folder_atomically(out_dir, [&](const std::string& dir) {
    // skeleton.json
    SkeletonFile sf;
    sf.skeleton = ps.skeleton;
    sf.kept = ps.kept;
    Tensor<double> rest({J, 3});
    for (int j = 0; j < J; ++j) {
      Eigen::Vector3d p = keypoint(kp, opt.rest_frame, ps.kept[std::size_t(j)]);
      for (int d = 0; d < 3; ++d) rest[j * 3 + d] = p[d];
      sf.mean_intensity.push_back(sum.mean_intensity[std::size_t(ps.kept[std::size_t(j)])]);
    }
    sf.rest_offsets = rest_offsets_from_positions(ps.skeleton, rest);
    if (sf.skeleton.names.size() != std::size_t(J)) {
      sf.skeleton.names.clear();
      for (int j = 0; j < J; ++j) sf.skeleton.names.push_back("joint" + std::to_string(ps.kept[std::size_t(j)]));
    }
    write_skeleton_json(dir + "/skeleton.json", sf);
    write_npy(dir + "/keypoints.npy", kp);
    // skeleton.bvh
    PrunedSkeleton named = ps;
    named.skeleton.names = sf.skeleton.names;
    write_bvh(dir + "/skeleton.bvh", keypoints_to_bvh(kp, named, opt.rest_frame, opt.frame_time));
    // frames/frame_0000.ply: the kept joints as vertices, the bones as edges
    if (opt.write_ply_frames) {
      write_motion_ply_frames(dir + "/frames", kp, ps);
    }
    // preview.png: evenly spaced frames, points grey, the exported skeleton on top
    {
      const int n = int(std::min<index_t>(L, opt.preview_frames));
      std::vector<Tensor<float>> frames;
      viz::PreviewSkeleton<float> sk;
      sk.parents = ps.skeleton.parents;
      for (int i = 0; i < n; ++i) {
        const index_t f = n > 1 ? index_t(i) * (L - 1) / (n - 1) : 0;
        frames.push_back(points_tensor(seq.frames[std::size_t(f)]));
        Tensor<float> k({J, 3});
        std::vector<double> inten;
        for (int j = 0; j < J; ++j) {
          Eigen::Vector3d q = keypoint(kp, f, ps.kept[std::size_t(j)]);
          for (int d = 0; d < 3; ++d) k[j * 3 + d] = float(q[d]);
          inten.push_back(kp[(f * kp.dim(1) + ps.kept[std::size_t(j)]) * 4 + 3]);
        }
        sk.keypoints.push_back(k);
        sk.intensity.push_back(inten);
      }
      viz::PreviewOptions po;
      po.columns = std::min(5, n);
      viz::write_preview_png(dir + "/preview.png", frames, &sk, po);
    }
    if (extra) extra(dir);
  });
  return sum;
}

}  // namespace marionette::pipeline
