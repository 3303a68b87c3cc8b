// Built-in synthetic bodies (data/synth.hpp): every body and motion gives a tree skeleton whose joints lie
// inside/near the sampled surface, parts that move relative to each other, smooth motion, seeded
// determinism; the capsule-union sampler puts points on the outer surface only.
#include <marionette/data/normalize.hpp>
#include <marionette/data/synth.hpp>
#include <marionette/data/voxelize.hpp>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <functional>
#include <set>
#include <sstream>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;
namespace fs = std::filesystem;

namespace {

constexpr int kFrames = 30, kPoints = 1500;
constexpr double kJointNearSurface = 0.1;  // per-joint median distance to the nearest point, / body size
constexpr double kMinRelativeMotion = 0.05; // some joint pair's distance changes by this much (/ size)
constexpr double kMaxAcceleration = 0.08;  // |x(t+1) - 2 x(t) + x(t-1)| per joint, / size: no jumps
constexpr double kSurfaceTol = 1e-5;       // sampled point vs the capsule surface, meters
constexpr double kAreaFractionTol = 0.02;

bool mocap_available(const std::string& motion) {
  if (motion.rfind("mocap", 0) != 0) return true;
  const char* file = motion == "mocap_boxing" ? "Boxing_Toes.bvh" : motion == "mocap_01_03" ? "01_03.bvh" : "01_01.bvh";
  if (fs::exists(synth::humanoid_detail::bvh_dir() + "/" + file)) return true;
  MESSAGE("skipped humanoid/", motion, ": ", file, " not installed (Debian's assimp-testmodels)");
  return false;
}

// A BVH rig as a table: joint, parent index, OFFSET, and an End Site offset if `end`.
struct RigSpec {
  const char* name;
  int parent;
  double x, y, z;
  bool end;
  double ex, ey, ez;
};
// The file: the root with 6 channels (positioned at (0, root_y, 0)), every other joint 3 rotations, 3 frames
// of zero rotations.
std::string bvh_text(const std::vector<RigSpec>& rig, double root_y = 95) {
  std::function<std::string(int, const std::string&)> block = [&](int j, const std::string& ind) {
    const RigSpec& q = rig[std::size_t(j)];
    std::ostringstream o;
    o << ind << (q.parent < 0 ? "ROOT " : "JOINT ") << q.name << "\n" << ind << "{\n" << ind << "  OFFSET " << q.x << ' ' << q.y
      << ' ' << q.z << "\n" << ind << "  CHANNELS "
      << (q.parent < 0 ? "6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" : "3 Zrotation Xrotation Yrotation") << "\n";
    for (int c = 0; c < int(rig.size()); ++c)
      if (rig[std::size_t(c)].parent == j) o << block(c, ind + "  ");
    if (q.end) o << ind << "  End Site\n" << ind << "  {\n" << ind << "    OFFSET " << q.ex << ' ' << q.ey << ' ' << q.ez << "\n" << ind << "  }\n";
    o << ind << "}\n";
    return o.str();
  };
  std::ostringstream f;
  f << "HIERARCHY\n" << block(0, "") << "MOTION\nFrames: 3\nFrame Time: 0.0333333\n";
  for (int t = 0; t < 3; ++t) {
    f << "0 " << root_y << " 0";
    for (std::size_t c = 3; c < 6 + 3 * (rig.size() - 1); ++c) f << " 0";
    f << "\n";
  }
  return f.str();
}

Eigen::Vector3d joint(const GroundTruth& g, index_t t, index_t j) {
  return Eigen::Vector3d(g.joints.at({t, j, 0}), g.joints.at({t, j, 1}), g.joints.at({t, j, 2}));
}

// The largest bounding-box extent of the points over the clip (the height, for a standing humanoid).
double body_size(const Sequence& s) {
  double m = 0;
  for (const Points& f : s.frames) m = std::max(m, double((f.colwise().maxCoeff() - f.colwise().minCoeff()).maxCoeff()));
  return m;
}

}  // namespace

TEST_CASE("every body and motion: sizes, a tree skeleton, joints inside the body, relative and smooth motion") {
  const std::vector<std::pair<Body, int>> joints{{Body::Robot, 11}, {Body::Humanoid, 21}, {Body::Hand, 21}, {Body::Quadruped, 25}};
  for (const auto& [body, J] : joints) {
    for (const std::string& motion : body_motions(body)) {
      if (!mocap_available(motion)) continue;
      const std::string what = std::string(body_name(body)) + "/" + motion;
      CAPTURE(what);
      const SynthClip c = synthesize(body, motion, kFrames, kPoints, 3);
      validate_sequence(c.seq, 2);
      REQUIRE(c.seq.frames.size() == std::size_t(kFrames));
      for (const Points& f : c.seq.frames) CHECK(f.rows() == kPoints);
      REQUIRE(c.gt.joints.shape() == Shape({kFrames, J, 3}));
      REQUIRE(c.gt.parents.size() == std::size_t(J));
      REQUIRE(c.gt.names.size() == std::size_t(J));
      CHECK(c.seq.frame_time > 0.02);
      CHECK(c.seq.frame_time < 0.04);

      // A tree: one root (joint 0), parents before children, unique non-empty names.
      CHECK(c.gt.parents[0] == -1);
      for (int j = 1; j < J; ++j) {
        CHECK(c.gt.parents[std::size_t(j)] >= 0);
        CHECK(c.gt.parents[std::size_t(j)] < j);
      }
      CHECK(std::set<std::string>(c.gt.names.begin(), c.gt.names.end()).size() == std::size_t(J));
      for (const std::string& n : c.gt.names) CHECK(!n.empty());

      const double H = body_size(c.seq);
      CHECK(H > 0.1);
      CHECK(H < 3.0);
      // Joints inside or near the surface: per joint, the median over frames of the distance to the
      // nearest sampled point.
      for (int j = 0; j < J; ++j) {
        std::vector<double> d;
        for (int t = 0; t < kFrames; ++t) {
          const Eigen::RowVector3f q = joint(c.gt, t, j).cast<float>().transpose();
          d.push_back(double((c.seq.frames[std::size_t(t)].rowwise() - q).rowwise().norm().minCoeff()));
        }
        std::nth_element(d.begin(), d.begin() + kFrames / 2, d.end());
        CAPTURE(c.gt.names[std::size_t(j)]);
        CHECK(d[kFrames / 2] < kJointNearSurface * H);
      }
      // Articulation: some pair of joints changes its distance (a rigid body would not), and the motion
      // is smooth (bounded second differences).
      double rel = 0, acc = 0;
      for (int a = 0; a < J; ++a) {
        for (int b = a + 1; b < J; ++b) {
          double lo = 1e30, hi = 0;
          for (int t = 0; t < kFrames; ++t) {
            const double dist = (joint(c.gt, t, a) - joint(c.gt, t, b)).norm();
            lo = std::min(lo, dist);
            hi = std::max(hi, dist);
          }
          rel = std::max(rel, hi - lo);
        }
        for (int t = 1; t + 1 < kFrames; ++t)
          acc = std::max(acc, (joint(c.gt, t + 1, a) - 2 * joint(c.gt, t, a) + joint(c.gt, t - 1, a)).norm());
      }
      CHECK(rel > kMinRelativeMotion * H);
      CHECK(acc < kMaxAcceleration * H);
      MESSAGE(what, ": J ", J, ", size ", H, " m, relative motion ", rel / H, ", max acceleration ", acc / H);

      // The clip goes through the data pipeline: normalized GT stays inside the normalized volume.
      const ClipNormalization n = ClipNormalization::fit(c.seq);
      const GroundTruth gn = n.to_normalized(c.gt);
      for (index_t i = 0; i < gn.joints.numel(); ++i) {
        CHECK(gn.joints[i] >= -1.0f);
        CHECK(gn.joints[i] <= 1.0f);
      }
      const std::vector<VoxelCoords> occ = occupied_voxels(n.to_normalized(c.seq), 64);
      CHECK(occ[0].rows() > 100);
    }
  }
}

TEST_CASE("synthesize is deterministic: same seed identical, other seed different, frames independent of length") {
  for (Body body : all_bodies()) {
    const std::string motion = body_motions(body)[0];
    const std::string what = body_name(body);
    CAPTURE(what);
    const SynthClip a = synthesize(body, motion, 6, 500, 42), b = synthesize(body, motion, 6, 500, 42);
    for (std::size_t t = 0; t < 6; ++t) CHECK(a.seq.frames[t] == b.seq.frames[t]);
    CHECK(max_abs_diff(a.gt.joints, b.gt.joints) == 0);
    CHECK(a.seq.source == b.seq.source);
    const SynthClip c = synthesize(body, motion, 6, 500, 43);
    CHECK(a.seq.frames[0] != c.seq.frames[0]);
    CHECK(max_abs_diff(a.gt.joints, c.gt.joints) > 0);
    const SynthClip d = synthesize(body, motion, 3, 500, 42);  // a prefix of the 6-frame clip
    for (std::size_t t = 0; t < 3; ++t) CHECK(d.seq.frames[t] == a.seq.frames[t]);
  }
  if (mocap_available("mocap_01_01")) {
    const SynthClip a = synthesize(Body::Humanoid, "mocap_01_01", 4, 300, 9), b = synthesize(Body::Humanoid, "mocap_01_01", 4, 300, 9);
    CHECK(a.seq.frames[3] == b.seq.frames[3]);
    CHECK(max_abs_diff(a.gt.joints, b.gt.joints) == 0);
  }
}

TEST_CASE("synthesize: bad arguments and missing mocap files give clear errors") {
  CHECK(error_message([] { synthesize(Body::Robot, "moonwalk", 4, 100, 0); }).find("robot motions: wave, reach, grip") != std::string::npos);
  CHECK(error_message([] { synthesize(Body::Hand, "walk", 4, 100, 0); }).find("hand motions") != std::string::npos);
  CHECK(error_message([] { synthesize(Body::Humanoid, "fly", 4, 100, 0); }).find("mocap_01_01") != std::string::npos);
  CHECK(error_message([] { synthesize(Body::Quadruped, "walk", 0, 100, 0); }).find("frames") != std::string::npos);
  CHECK(error_message([] { synthesize(Body::Quadruped, "walk", 3, 0, 0); }).find("points_per_frame") != std::string::npos);
  CHECK(parse_body("hand") == Body::Hand);
  CHECK(error_message([] { parse_body("octopus"); }).find("robot, humanoid, hand, quadruped") != std::string::npos);

  if (mocap_available("mocap_01_01")) {
    const std::string msg = error_message([] { synthesize(Body::Humanoid, "mocap_01_01", 100000, 100, 0); });
    CHECK(msg.find("were asked for") != std::string::npos);
  }
  // A missing BVH folder: the message names the file and the package.
  const fs::path empty = fs::temp_directory_path() / ("marionette_test_synth_nobvh_" + std::to_string(::getpid()));
  fs::create_directories(empty);
  const char* old = std::getenv("MARIONETTE_BVH_DIR");
  const std::string saved = old ? old : "";
  ::setenv("MARIONETTE_BVH_DIR", empty.c_str(), 1);
  const std::string msg = error_message([] { synthesize(Body::Humanoid, "mocap_01_01", 4, 100, 0); });
  if (old) ::setenv("MARIONETTE_BVH_DIR", saved.c_str(), 1);
  else ::unsetenv("MARIONETTE_BVH_DIR");
  fs::remove_all(empty);
  CHECK(msg.find("01_01.bvh") != std::string::npos);
  CHECK(msg.find("assimp-testmodels") != std::string::npos);
}

TEST_CASE("synthesize: any BVH file (bvh:FILE) maps its rig by joint names and guesses its units") {
  using namespace synth::humanoid_detail;
  const fs::path dir = fs::temp_directory_path() / ("marionette_test_synth_bvh_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  // The built-in mocap motions, read as plain files: the same rig mapping and units as their hand-written
  // tables, so the same clip to the bit.
  for (const char* motion : {"mocap_01_01", "mocap_boxing"}) {
    if (!mocap_available(motion)) continue;
    INFO(motion);
    const MocapSpec* spec = nullptr;
    for (const MocapSpec& s : mocap_specs())
      if (s.motion == motion) spec = &s;
    REQUIRE(spec != nullptr);
    const std::string path = bvh_dir() + "/" + spec->file;
    const BvhMotion m = read_bvh(path);
    const std::vector<RigJoint> r = auto_rig(m, path);
    for (int j = 0; j < kJoints; ++j) {
      INFO(names()[std::size_t(j)]);
      CHECK(r[std::size_t(j)].joint == spec->map[j].joint);
      CHECK(r[std::size_t(j)].toward == spec->map[j].toward);
      CHECK(r[std::size_t(j)].fraction == spec->map[j].fraction);
    }
    CHECK(auto_units(m, r, path) == spec->meters_per_unit);
    const SynthClip a = synthesize(Body::Humanoid, motion, 4, 300, 9), b = synthesize(Body::Humanoid, "bvh:" + path, 4, 300, 9);
    CHECK(max_abs_diff(a.gt.joints, b.gt.joints) == 0);
    CHECK(a.seq.frames[3] == b.seq.frames[3]);
    CHECK(b.gt.names == a.gt.names);
  }
  if (mocap_available("mocap_boxing")) {
    // Other units: the Boxing rig (centimetres) rescaled to millimetres and to metres.
    BvhMotion m = read_bvh(bvh_dir() + "/Boxing_Toes.bvh");
    const std::vector<RigJoint> r = auto_rig(m, "Boxing_Toes.bvh");
    bvh_scale(m, 10);
    CHECK(auto_units(m, r, "Boxing_Toes.bvh") == 0.001);
    bvh_scale(m, 0.001);
    CHECK(auto_units(m, r, "Boxing_Toes.bvh") == 1.0);
  }
  if (mocap_available("mocap_01_01")) {
    // A namespace on every joint name, as Mixamo writes them ("mixamorig:LeftUpLeg"): the same clip.
    std::ifstream in(bvh_dir() + "/01_01.bvh");
    std::stringstream ss;
    ss << in.rdbuf();
    std::string text = ss.str(), out;
    std::istringstream lines(text);
    for (std::string line; std::getline(lines, line);) {
      const std::size_t k = line.find_first_not_of(" \t");
      if (k != std::string::npos && (line.compare(k, 5, "JOINT") == 0 || line.compare(k, 4, "ROOT") == 0)) {
        const std::size_t sp = line.find(' ', k);
        line = line.substr(0, sp + 1) + "mixamorig:" + line.substr(sp + 1);
      }
      out += line + "\n";
    }
    const std::string path = (dir / "mixamo_named.bvh").string();
    std::ofstream(path) << out;
    const SynthClip a = synthesize(Body::Humanoid, "mocap_01_01", 3, 200, 5), b = synthesize(Body::Humanoid, "bvh:" + path, 3, 200, 5);
    CHECK(max_abs_diff(a.gt.joints, b.gt.joints) == 0);
  }
  {
    // A rig without toe joints and with one spine joint (as many BVH exporters write them), in centimetres:
    // the feet's End Sites stand for the toes and the midpoint of spine and neck for the chest.
    const std::vector<RigSpec> rig = {
        {"Hips", -1, 0, 0, 0, false, 0, 0, 0},
        {"LeftUpLeg", 0, 9, -7, 0, false, 0, 0, 0}, {"LeftLeg", 1, 0, -42, 0, false, 0, 0, 0}, {"LeftFoot", 2, 0, -40, 0, true, 0, -5, 13},
        {"RightUpLeg", 0, -9, -7, 0, false, 0, 0, 0}, {"RightLeg", 4, 0, -42, 0, false, 0, 0, 0}, {"RightFoot", 5, 0, -40, 0, true, 0, -5, 13},
        {"Spine", 0, 0, 12, 0, false, 0, 0, 0}, {"Neck", 7, 0, 40, 0, false, 0, 0, 0}, {"Head", 8, 0, 10, 0, true, 0, 15, 0},
        {"LeftShoulder", 7, 5, 35, 0, false, 0, 0, 0}, {"LeftArm", 10, 14, 0, 0, false, 0, 0, 0},
        {"LeftForeArm", 11, 0, -28, 0, false, 0, 0, 0}, {"LeftHand", 12, 0, -25, 0, true, 0, -10, 0},
        {"RightShoulder", 7, -5, 35, 0, false, 0, 0, 0}, {"RightArm", 14, -14, 0, 0, false, 0, 0, 0},
        {"RightForeArm", 15, 0, -28, 0, false, 0, 0, 0}, {"RightHand", 16, 0, -25, 0, true, 0, -10, 0}};
    const std::string text = bvh_text(rig);
    const std::string path = (dir / "no_toes_one_spine.bvh").string();
    std::ofstream(path) << text;
    const BvhMotion m = read_bvh(path);
    const std::vector<RigJoint> r = auto_rig(m, path);
    CHECK(r[LeftToeBase].joint == "LeftFoot");
    CHECK(r[LeftToeBase].toward == kEndSite);
    CHECK(r[Spine1].joint == "Spine");
    CHECK(r[Spine1].toward == "Neck");
    CHECK(r[LeftShoulder].joint == "LeftShoulder");  // the arm's parent, halfway to the arm
    CHECK(r[LeftShoulder].toward == "LeftArm");
    CHECK(auto_units(m, r, path) == 0.01);
    const SynthClip c = synthesize(Body::Humanoid, "bvh:" + path, 2, 400, 0);
    // Zero rotations: every joint is the sum of the offsets above it, in metres.
    CHECK(joint(c.gt, 1, Hips).isApprox(Eigen::Vector3d(0, 0.95, 0), 1e-6));
    CHECK(joint(c.gt, 1, LeftFoot).isApprox(Eigen::Vector3d(0.09, 0.06, 0), 1e-6));
    CHECK(joint(c.gt, 1, LeftToeBase).isApprox(Eigen::Vector3d(0.09, 0.01, 0.13), 1e-6));
    CHECK(joint(c.gt, 1, Spine1).isApprox(Eigen::Vector3d(0, 1.27, 0), 1e-6));
    CHECK(joint(c.gt, 1, RightHand).isApprox(Eigen::Vector3d(-0.19, 0.89, 0), 1e-6));
  }
  {
    // Units: a leg of 3 file units is no adult's in any of them; bvh@UNITS:FILE gives them.
    const std::string path = (dir / "no_toes_one_spine.bvh").string();
    BvhMotion m = read_bvh(path);
    const std::vector<RigJoint> r = auto_rig(m, path);
    bvh_scale(m, 3.0 / 82.0);
    CHECK(error_message([&] { auto_units(m, r, path); }).find("cannot tell the file's units") != std::string::npos);
    const SynthClip c = synthesize(Body::Humanoid, "bvh@mm:" + path, 2, 300, 0);
    CHECK(joint(c.gt, 1, Hips).isApprox(Eigen::Vector3d(0, 0.095, 0), 1e-6));
    CHECK(error_message([&] { synthesize(Body::Humanoid, "bvh@feet:" + path, 2, 300, 0); }).find("unknown BVH units 'feet'") != std::string::npos);
  }
  {
    // SMPL's names in metres: the ankle (not L_Foot, SMPL's toe) is the foot, the wrist (not L_Hand) the hand,
    // L_Shoulder the arm with L_Collar its clavicle, and the chest the joint both collars hang from (Spine3).
    const std::vector<RigSpec> smpl = {
        {"Pelvis", -1, 0, 0, 0, false, 0, 0, 0},
        {"L_Hip", 0, 0.09, -0.07, 0, false, 0, 0, 0}, {"L_Knee", 1, 0, -0.42, 0, false, 0, 0, 0},
        {"L_Ankle", 2, 0, -0.40, 0, false, 0, 0, 0}, {"L_Foot", 3, 0, -0.05, 0.13, true, 0, 0, 0.05},
        {"R_Hip", 0, -0.09, -0.07, 0, false, 0, 0, 0}, {"R_Knee", 5, 0, -0.42, 0, false, 0, 0, 0},
        {"R_Ankle", 6, 0, -0.40, 0, false, 0, 0, 0}, {"R_Foot", 7, 0, -0.05, 0.13, true, 0, 0, 0.05},
        {"Spine1", 0, 0, 0.12, 0, false, 0, 0, 0}, {"Spine2", 9, 0, 0.13, 0, false, 0, 0, 0}, {"Spine3", 10, 0, 0.13, 0, false, 0, 0, 0},
        {"Neck", 11, 0, 0.14, 0, false, 0, 0, 0}, {"Head", 12, 0, 0.1, 0, true, 0, 0.15, 0},
        {"L_Collar", 11, 0.05, 0.09, 0, false, 0, 0, 0}, {"L_Shoulder", 14, 0.14, 0, 0, false, 0, 0, 0},
        {"L_Elbow", 15, 0, -0.28, 0, false, 0, 0, 0}, {"L_Wrist", 16, 0, -0.25, 0, false, 0, 0, 0},
        {"L_Hand", 17, 0, -0.08, 0, true, 0, -0.05, 0},
        {"R_Collar", 11, -0.05, 0.09, 0, false, 0, 0, 0}, {"R_Shoulder", 19, -0.14, 0, 0, false, 0, 0, 0},
        {"R_Elbow", 20, 0, -0.28, 0, false, 0, 0, 0}, {"R_Wrist", 21, 0, -0.25, 0, false, 0, 0, 0},
        {"R_Hand", 22, 0, -0.08, 0, true, 0, -0.05, 0}};
    // Writes the rig, maps it, and checks the joints picked for ours (in our order) and the units guessed.
    const auto check_rig = [&](const std::vector<RigSpec>& rig, double root_y, const char* file,
                               const std::vector<std::string>& want, double units) {
      INFO(file);
      const std::string path = (dir / file).string();
      std::ofstream(path) << bvh_text(rig, root_y);
      const BvhMotion m = read_bvh(path);
      const std::vector<RigJoint> r = auto_rig(m, path);
      for (int j = 0; j < kJoints; ++j) CHECK(r[std::size_t(j)].joint == want[std::size_t(j)]);
      CHECK(auto_units(m, r, path) == units);
      return path;
    };
    const std::string path = check_rig(smpl, 0.95, "smpl_names.bvh",
                                       {"Pelvis", "L_Hip", "L_Knee", "L_Ankle", "L_Foot", "R_Hip", "R_Knee", "R_Ankle",
                                        "R_Foot", "Spine1", "Spine3", "Neck", "Head", "L_Collar", "L_Shoulder", "L_Elbow",
                                        "L_Wrist", "R_Collar", "R_Shoulder", "R_Elbow", "R_Wrist"}, 1.0);
    // Blender's names in inches: thigh.L, shin.L, upper_arm.L with shoulder.L its clavicle, the chest under both.
    const double in = 1 / 0.0254;
    const std::vector<RigSpec> blender = {
        {"hips", -1, 0, 0, 0, false, 0, 0, 0},
        {"thigh.L", 0, 0.09 * in, -0.07 * in, 0, false, 0, 0, 0}, {"shin.L", 1, 0, -0.42 * in, 0, false, 0, 0, 0},
        {"foot.L", 2, 0, -0.40 * in, 0, false, 0, 0, 0}, {"toe.L", 3, 0, -0.05 * in, 0.13 * in, true, 0, 0, 2},
        {"thigh.R", 0, -0.09 * in, -0.07 * in, 0, false, 0, 0, 0}, {"shin.R", 5, 0, -0.42 * in, 0, false, 0, 0, 0},
        {"foot.R", 6, 0, -0.40 * in, 0, false, 0, 0, 0}, {"toe.R", 7, 0, -0.05 * in, 0.13 * in, true, 0, 0, 2},
        {"spine", 0, 0, 0.12 * in, 0, false, 0, 0, 0}, {"chest", 9, 0, 0.26 * in, 0, false, 0, 0, 0},
        {"neck", 10, 0, 0.14 * in, 0, false, 0, 0, 0}, {"head", 11, 0, 0.1 * in, 0, true, 0, 6, 0},
        {"shoulder.L", 10, 0.05 * in, 0.09 * in, 0, false, 0, 0, 0}, {"upper_arm.L", 13, 0.14 * in, 0, 0, false, 0, 0, 0},
        {"forearm.L", 14, 0, -0.28 * in, 0, false, 0, 0, 0}, {"hand.L", 15, 0, -0.25 * in, 0, true, 0, -3, 0},
        {"shoulder.R", 10, -0.05 * in, 0.09 * in, 0, false, 0, 0, 0}, {"upper_arm.R", 17, -0.14 * in, 0, 0, false, 0, 0, 0},
        {"forearm.R", 18, 0, -0.28 * in, 0, false, 0, 0, 0}, {"hand.R", 19, 0, -0.25 * in, 0, true, 0, -3, 0}};
    const std::string bpath = check_rig(blender, 0.95 * in, "blender_names.bvh",
                                        {"hips", "thigh.L", "shin.L", "foot.L", "toe.L", "thigh.R", "shin.R", "foot.R",
                                         "toe.R", "spine", "chest", "neck", "head", "shoulder.L", "upper_arm.L", "forearm.L",
                                         "hand.L", "shoulder.R", "upper_arm.R", "forearm.R", "hand.R"}, 0.0254);
    // Both give the same body in metres.
    const SynthClip a = synthesize(Body::Humanoid, "bvh:" + path, 2, 300, 0), b = synthesize(Body::Humanoid, "bvh:" + bpath, 2, 300, 0);
    CHECK(max_abs_diff(a.gt.joints, b.gt.joints) < 1e-5);
    CHECK(joint(a.gt, 1, LeftToeBase).isApprox(Eigen::Vector3d(0.09, 0.01, 0.13), 1e-6));
  }
  // A rig without arms or legs: the message names what is missing and lists the file's joints.
  const std::string lone = (dir / "lone_hips.bvh").string();
  std::ofstream(lone) << "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation "
                         "Xrotation Yrotation\n  End Site\n  {\n    OFFSET 0 10 0\n  }\n}\nMOTION\nFrames: 2\n"
                         "Frame Time: 0.033333\n0 0 0 0 0 0\n0 0 0 0 0 0\n";
  const std::string msg = error_message([&] { synthesize(Body::Humanoid, "bvh:" + lone, 2, 100, 0); });
  CHECK(msg.find(lone) != std::string::npos);
  CHECK(msg.find("no joint for LeftUpLeg, LeftLeg") != std::string::npos);
  CHECK(msg.find("The file's joints: Hips") != std::string::npos);
  const std::string nofile = (dir / "absent.bvh").string();
  CHECK(error_message([&] { synthesize(Body::Humanoid, "bvh:" + nofile, 2, 100, 0); }).find("no such BVH file " + nofile) != std::string::npos);
  CHECK(error_message([] { synthesize(Body::Humanoid, "bvh:", 2, 100, 0); }).find("needs a file path") != std::string::npos);
  fs::remove_all(dir);
}

TEST_CASE("sample_capsule_union: points on the outer surface only, uniform over the area") {
  using synth::Capsule;
  const std::vector<Capsule> caps = {{Eigen::Vector3d(0, 0, 0), Eigen::Vector3d(1, 0, 0), 0.2},
                                     {Eigen::Vector3d(0.5, -0.5, 0), Eigen::Vector3d(0.5, 0.5, 0), 0.1},
                                     {Eigen::Vector3d(2, 0, 0), Eigen::Vector3d(2, 0, 0), 0.3}};  // a sphere
  Rng rng(1);
  const int n = 20000;
  const Points p = synth::sample_capsule_union(caps, n, rng);
  int on_sphere = 0;
  for (int i = 0; i < n; ++i) {
    const Eigen::Vector3d q = p.row(i).cast<double>().transpose();
    double nearest = 1e30;
    for (const Capsule& c : caps) {
      const double d = synth::point_segment_distance(q, c.a, c.b) - c.r;
      CHECK(d > -kSurfaceTol);  // never inside a capsule
      nearest = std::min(nearest, std::abs(d));
    }
    CHECK(nearest < kSurfaceTol);  // on some capsule's surface
    if ((q - caps[2].a).norm() < 0.31) ++on_sphere;
  }
  // The sphere does not overlap the others: its share is its area over the union's area. The first two
  // capsules overlap, so their visible area is estimated from their own samples' acceptance instead:
  // here only check that the sphere's share lies between its share of the total and of the visible area.
  const double sphere = 4 * synth::kPi * 0.09, cap0 = 2 * synth::kPi * 0.2 * 1 + 4 * synth::kPi * 0.04,
               cap1 = 2 * synth::kPi * 0.1 * 1 + 4 * synth::kPi * 0.01;
  const double share = double(on_sphere) / n;
  CHECK(share > sphere / (sphere + cap0 + cap1) - kAreaFractionTol);
  CHECK(share < sphere / (sphere + cap0) + kAreaFractionTol);

  // One capsule alone: the cylinder's share of the samples is its share of the area.
  const std::vector<Capsule> one = {{Eigen::Vector3d(0, 0, 0), Eigen::Vector3d(0, 2, 0), 0.25}};
  const Points s = synth::sample_capsule_union(one, n, rng);
  int cyl = 0;
  for (int i = 0; i < n; ++i) cyl += (s(i, 1) > 0 && s(i, 1) < 2) ? 1 : 0;
  const double want = (2 * synth::kPi * 0.25 * 2) / (2 * synth::kPi * 0.25 * 2 + 4 * synth::kPi * 0.0625);
  CHECK(double(cyl) / n == doctest::Approx(want).epsilon(kAreaFractionTol));

  // A capsule hidden inside another contributes nothing, and sampling still ends.
  const std::vector<Capsule> hidden = {{Eigen::Vector3d(0, 0, 0), Eigen::Vector3d(1, 0, 0), 0.5},
                                       {Eigen::Vector3d(0.4, 0, 0), Eigen::Vector3d(0.6, 0, 0), 0.1}};
  const Points h = synth::sample_capsule_union(hidden, 1000, rng);
  for (int i = 0; i < 1000; ++i)
    CHECK(synth::point_segment_distance(h.row(i).cast<double>().transpose(), hidden[0].a, hidden[0].b) ==
          doctest::Approx(0.5).epsilon(1e-5));
}
