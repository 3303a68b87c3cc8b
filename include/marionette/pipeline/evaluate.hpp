// marionette/pipeline/evaluate.hpp: the paper's skeleton metrics between an output folder of
// `marionette skeleton` and a ground-truth folder of `marionette synth` (docs/FORMATS.md).
//
//   SC-score (Eq. 21)   over all frames; keypoints with mean alpha < 0.2 in a frame excluded (spec 7);
//                       with it, how many distinct keypoints the joints are assigned to (a clump scores 1.0)
//   joint distance      mean |GT joint - its assigned keypoint| (the keypoint SC assigns the joint to),
//                       raw (input units) and as a fraction of the body size = the mean over frames of
//                       the largest extent of the GT joints' bounding box
//   Chamfer x1e4        of the reconstruction thresholded at 0.5 against the input voxels (spec 7,
//                       Table 2), when the prediction folder has recon.npy and voxels.npy
//   tree agreement      not the paper's: how many of skeleton.json's bones follow gt_parents.json's tree
//                       (eval/metrics.hpp, tree_agreement), when both folders have them
#pragma once
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>

#include "../eval/metrics.hpp"
#include "../io/npy.hpp"
#include "../io/skeleton_json.hpp"

namespace marionette::pipeline {

struct EvalReport {
  ScScore sc;
  double body_size = 0;
  double chamfer_x1e4 = -1;  // -1: not available
  index_t frames = 0;
  bool has_tree = false;  // tree below is set
  TreeAgreement tree;
  nlohmann::json to_json() const {
    nlohmann::json j = {{"sc_score", sc.score},
                        {"frames", frames},
                        {"mean_joint_distance", sc.mean_distance},
                        {"mean_joint_distance_fraction", sc.mean_distance_fraction},
                        {"body_size", body_size},
                        {"per_joint_sc", sc.per_joint},
                        {"assignment", sc.assignment},
                        {"distinct_keypoints", sc.distinct_keypoints},
                        {"joints", sc.per_joint.size()}};
    if (chamfer_x1e4 >= 0) j["chamfer_x1e4"] = chamfer_x1e4;
    if (has_tree) {
      j["tree_bones"] = tree.bones;
      j["tree_agreeing"] = tree.agreeing;
      j["tree_agreement"] = tree.fraction();
      j["tree_modal_joint"] = tree.modal_joint;
    }
    return j;
  }
};

// Mean over frames of the largest bounding-box extent of the joints (T, J, 3).
inline double body_size(const Tensor<float>& joints) {
  const index_t T = joints.dim(0), J = joints.dim(1);
  double s = 0;
  for (index_t t = 0; t < T; ++t) {
    double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
    for (index_t j = 0; j < J; ++j)
      for (int d = 0; d < 3; ++d) {
        double v = joints[(t * J + j) * 3 + d];
        lo[d] = std::min(lo[d], v);
        hi[d] = std::max(hi[d], v);
      }
    s += std::max({hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]}) / double(T);
  }
  return s;
}

inline EvalReport evaluate_keypoints(const Tensor<float>& gt_joints, const Tensor<float>& keypoints) {
  MARIONETTE_CHECK(gt_joints.rank() == 3 && gt_joints.dim(2) == 3, "evaluate: ground-truth joints must be (T, J, 3), got ",
                   gt_joints.shape());
  MARIONETTE_CHECK(keypoints.rank() == 3 && keypoints.dim(2) == 4, "evaluate: keypoints must be (T, K, 4), got ",
                   keypoints.shape());
  MARIONETTE_CHECK(gt_joints.dim(0) == keypoints.dim(0), "evaluate: ", gt_joints.dim(0), " ground-truth frames but ",
                   keypoints.dim(0), " predicted frames");
  EvalReport r;
  r.frames = gt_joints.dim(0);
  r.body_size = body_size(gt_joints);
  ScScoreAccumulator acc(int(gt_joints.dim(1)), int(keypoints.dim(1)));
  acc.add(gt_joints, keypoints);
  r.sc = acc.result(r.body_size);
  return r;
}

inline EvalReport evaluate_dirs(const std::string& pred_dir, const std::string& gt_dir) {
  auto need = [](const std::string& p) {
    MARIONETTE_CHECK(std::filesystem::exists(p), "evaluate: ", p, ": no such file");
    return p;
  };
  Tensor<float> gt = read_npy_tensor<float>(need(gt_dir + "/gt_joints.npy"));
  Tensor<float> kp = read_npy_tensor<float>(need(pred_dir + "/keypoints.npy"));
  EvalReport r = evaluate_keypoints(gt, kp);
  const std::string rp = pred_dir + "/recon.npy", vp = pred_dir + "/voxels.npy";
  if (std::filesystem::exists(rp) && std::filesystem::exists(vp)) {
    Tensor<float> recon = read_npy_tensor<float>(rp), vox = read_npy_tensor<float>(vp);
    r.chamfer_x1e4 = voxel_chamfer(vox, recon).mean * 1e4;
  }
  const std::string sp = pred_dir + "/skeleton.json", gp = gt_dir + "/gt_parents.json";
  if (std::filesystem::exists(sp) && std::filesystem::exists(gp)) {
    const SkeletonFile f = read_skeleton_json(sp);
    std::ifstream in(gp);
    const nlohmann::json meta = nlohmann::json::parse(in, nullptr, false);
    MARIONETTE_CHECK(!meta.is_discarded() && meta.contains("parents") && meta["parents"].is_array(), "evaluate: ", gp,
                     ": not JSON with a \"parents\" array");
    std::vector<int> gpar;
    for (const auto& v : meta["parents"]) {
      MARIONETTE_CHECK(v.is_number_integer(), "evaluate: ", gp, ": \"parents\" holds a non-integer");
      gpar.push_back(v.get<int>());
    }
    MARIONETTE_CHECK(index_t(gpar.size()) == gt.dim(1), "evaluate: ", gp, ": ", gpar.size(), " parents for the ",
                     gt.dim(1), " joints of gt_joints.npy");
    for (int k : f.kept)  // read_skeleton_json checked one distinct entry >= 0 per joint
      MARIONETTE_CHECK(k < kp.dim(1), "evaluate: ", sp, ": kept keypoint ", k, " is not one of the ", kp.dim(1),
                       " in keypoints.npy");
    r.tree = tree_agreement(gt, gpar, kp, f.kept, f.skeleton.parents);
    r.has_tree = true;
  }
  return r;
}

}  // namespace marionette::pipeline
