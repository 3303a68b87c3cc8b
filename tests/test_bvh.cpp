// BVH (io/bvh.hpp): the CMU files from Debian's assimp-testmodels, exact write -> read round trips,
// forward kinematics against hand-computed poses, Euler decomposition, malformed files.
#include <marionette/io/bvh.hpp>

#include <filesystem>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;
namespace fs = std::filesystem;

namespace {

constexpr double kFkTol = 1e-9;           // FK of hand-made poses, double
constexpr double kRotationTol = 1e-9;     // Euler round trips, double
constexpr double kCmuUnitToMeters = 2.54 / 100 / 0.45;  // CMU ASF "length 0.45": 1 unit = 1/0.45 inch
const char* kBvhDir = "/usr/share/assimp/models/BVH/";

bool have_cmu() {
  if (fs::exists(std::string(kBvhDir) + "01_01.bvh")) return true;
  MESSAGE("skipped: ", kBvhDir, "01_01.bvh not found (install Debian's assimp-testmodels)");
  return false;
}

void check_same_motion(const BvhMotion& a, const BvhMotion& b) {
  REQUIRE(a.joints.size() == b.joints.size());
  for (std::size_t j = 0; j < a.joints.size(); ++j) {
    CAPTURE(j);
    CHECK(a.joints[j].name == b.joints[j].name);
    CHECK(a.joints[j].parent == b.joints[j].parent);
    CHECK(a.joints[j].offset == b.joints[j].offset);
    CHECK(a.joints[j].channels == b.joints[j].channels);
    CHECK(a.joints[j].has_end_site == b.joints[j].has_end_site);
    CHECK(a.joints[j].end_site == b.joints[j].end_site);
  }
  CHECK(a.frame_time == b.frame_time);
  REQUIRE(a.frames.rows() == b.frames.rows());
  REQUIRE(a.frames.cols() == b.frames.cols());
  CHECK(a.frames == b.frames);  // shortest round-trip numbers: exact
}

// A two-joint file: root with position + rotation channels, a child with the given rotation order.
std::string two_joint_bvh(const std::string& child_channels, const std::string& row) {
  return "HIERARCHY\nROOT R\n{\n  OFFSET 0 0 0\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\n"
         "  JOINT C\n  {\n    OFFSET 0 1 0\n    CHANNELS 3 " + child_channels +
         "\n    End Site\n    {\n      OFFSET 0 1 0\n    }\n  }\n}\nMOTION\nFrames: 1\nFrame Time: 0.04\n" + row + "\n";
}

}  // namespace

TEST_CASE("CMU 01_01.bvh: structure, exact write/read round trip, a plausible skeleton height") {
  if (!have_cmu()) return;
  const std::string path = std::string(kBvhDir) + "01_01.bvh";
  const BvhMotion m = read_bvh(path);
  REQUIRE(m.joints.size() == 31);
  CHECK(m.joints[0].name == "Hips");
  CHECK(m.joints[0].parent == -1);
  CHECK(m.joints[0].channels.size() == 6);
  CHECK(m.joints[0].channels[3] == "Zrotation");
  CHECK(m.joints[5].name == "LeftToeBase");
  CHECK(m.joints[5].has_end_site);
  CHECK(m.frames.rows() == 2752);
  CHECK(m.frames.cols() == 96);
  CHECK(m.frame_time == doctest::Approx(1.0 / 120).epsilon(1e-3));
  CHECK(m.frames(0, 0) == 9.3722);

  TempDir dir("bvh_cmu");
  write_bvh(dir.file("out.bvh"), m);
  check_same_motion(m, read_bvh(dir.file("out.bvh")));

  // Rest pose (all channels zero): head joint to toe, in CMU units and in meters. Subject 1 is ~1.7 m
  // tall; the head joint sits ~0.15 m below the top of the head.
  BvhMotion rest = m;
  rest.frames.setZero();
  const auto P = bvh_joint_positions(rest, 0);
  const double height_units = P.col(1).maxCoeff() - P.col(1).minCoeff();
  CHECK(height_units > 20);
  CHECK(height_units < 30);
  CHECK(height_units * kCmuUnitToMeters > 1.2);
  CHECK(height_units * kCmuUnitToMeters < 1.7);
  // Frame 0: the subject stands with the feet near the floor (y ~ 0) and the hips ~1 m up.
  const auto P0 = bvh_joint_positions(m, 0);
  CHECK(P0(0, 1) * kCmuUnitToMeters == doctest::Approx(1.0).epsilon(0.1));
  CHECK(P0.col(1).minCoeff() * kCmuUnitToMeters < 0.15);
  // Left is +x: the left hip is on the +x side of the right hip in the rest pose.
  CHECK(P(2, 0) > P(7, 0));

  bvh_scale(rest, kCmuUnitToMeters);
  const auto Pm = bvh_joint_positions(rest, 0);
  CHECK((Pm - P * kCmuUnitToMeters).cwiseAbs().maxCoeff() < kFkTol);
}

TEST_CASE("Boxing_Toes.bvh (ZXY order, cm, one undeclared trailing row) reads and round-trips") {
  const std::string path = std::string(kBvhDir) + "Boxing_Toes.bvh";
  if (!fs::exists(path)) {
    MESSAGE("skipped: ", path, " not found (install Debian's assimp-testmodels)");
    return;
  }
  const BvhMotion m = read_bvh(path);
  CHECK(m.joints.size() == 21);
  CHECK(m.frames.rows() == 3069);
  CHECK(m.joints[1].channels == std::vector<std::string>{"Zrotation", "Xrotation", "Yrotation"});
  const auto P = bvh_joint_positions(m, 0);
  CHECK(P.col(1).maxCoeff() > 140);  // head joint, cm
  CHECK(P.col(1).maxCoeff() < 175);
  TempDir dir("bvh_box");
  write_bvh(dir.file("b.bvh"), m);
  check_same_motion(m, read_bvh(dir.file("b.bvh")));
}

TEST_CASE("FK: T(offset + position) * R with rotations composed in the listed order") {
  TempDir dir("bvh_fk");
  // Root at (1, 2, 3), no rotation; child rotated Z 90 then X 90 in the order listed.
  write_bytes(dir.file("zx.bvh"), two_joint_bvh("Zrotation Xrotation Yrotation", "1 2 3 0 0 0 90 90 0"));
  write_bytes(dir.file("xz.bvh"), two_joint_bvh("Xrotation Zrotation Yrotation", "1 2 3 0 0 0 90 90 0"));
  const BvhMotion zx = read_bvh(dir.file("zx.bvh")), xz = read_bvh(dir.file("xz.bvh"));
  const auto pzx = bvh_joint_positions(zx, 0), pxz = bvh_joint_positions(xz, 0);
  CHECK((pzx.row(0) - Eigen::RowVector3d(1, 2, 3)).norm() < kFkTol);
  CHECK((pzx.row(1) - Eigen::RowVector3d(1, 3, 3)).norm() < kFkTol);  // offset (0,1,0) unrotated by its own joint
  // The end site (0, 1, 0) in the child frame: Rz(90) Rx(90) (0,1,0) = Rz(90) (0,0,1) = (0,0,1);
  //                                            Rx(90) Rz(90) (0,1,0) = Rx(90) (-1,0,0) = (-1,0,0).
  const auto G1 = bvh_global_transforms(zx, 0)[1], G2 = bvh_global_transforms(xz, 0)[1];
  CHECK((G1 * zx.joints[1].end_site - Eigen::Vector3d(1, 3, 4)).norm() < kFkTol);
  CHECK((G2 * xz.joints[1].end_site - Eigen::Vector3d(0, 3, 3)).norm() < kFkTol);
  // A root rotation moves the child: Zrotation 90 turns offset (0,1,0) into (-1,0,0).
  write_bytes(dir.file("rz.bvh"), two_joint_bvh("Zrotation Xrotation Yrotation", "0 0 0 90 0 0 0 0 0"));
  const auto prz = bvh_joint_positions(read_bvh(dir.file("rz.bvh")), 0);
  CHECK((prz.row(1) - Eigen::RowVector3d(-1, 0, 0)).norm() < kFkTol);
}

TEST_CASE("writer: non-depth-first joint order, multiple roots, no channels; read back by name") {
  BvhMotion m;
  m.frame_time = 0.05;
  auto joint = [](const char* n, int parent, Eigen::Vector3d off, std::vector<std::string> ch) {
    BvhJoint j;
    j.name = n;
    j.parent = parent;
    j.offset = off;
    j.channels = std::move(ch);
    return j;
  };
  const std::vector<std::string> rot{"Yrotation", "Xrotation", "Zrotation"};
  m.joints.push_back(joint("root", -1, {0, 0, 0}, {"Xposition", "Yposition", "Zposition", "Yrotation", "Xrotation", "Zrotation"}));
  m.joints.push_back(joint("a", 0, {1, 0, 0}, rot));
  m.joints.push_back(joint("b", 0, {-1, 0, 0}, rot));
  m.joints.push_back(joint("a1", 1, {0, 2, 0}, rot));  // breadth-first: a1 after b
  m.joints.push_back(joint("fixed", 3, {0, 0.5, 0}, {}));
  m.joints.back().has_end_site = true;
  m.joints.back().end_site = Eigen::Vector3d(0, 0.25, 0);
  m.joints.push_back(joint("root2", -1, {5, 0, 0}, {"Zrotation", "Xrotation", "Yrotation"}));
  const int C = bvh_channel_count(m);
  REQUIRE(C == 18);
  Rng rng(3);
  m.frames.resize(4, C);
  for (Eigen::Index i = 0; i < m.frames.size(); ++i) m.frames.data()[i] = rng.uniform(-90, 90);

  TempDir dir("bvh_order");
  write_bvh(dir.file("o.bvh"), m);
  const BvhMotion r = read_bvh(dir.file("o.bvh"));
  REQUIRE(r.joints.size() == m.joints.size());
  const std::vector<std::string> dfs{"root", "a", "a1", "fixed", "b", "root2"};
  for (std::size_t j = 0; j < dfs.size(); ++j) CHECK(r.joints[j].name == dfs[j]);
  CHECK(r.joints[3].channels.empty());
  CHECK(r.joints[5].parent == -1);
  for (int t = 0; t < 4; ++t) {
    const auto pm = bvh_joint_positions(m, t), pr = bvh_joint_positions(r, t);
    for (std::size_t j = 0; j < m.joints.size(); ++j) {
      std::size_t k = 0;
      while (r.joints[k].name != m.joints[j].name) ++k;
      CHECK((pm.row(Eigen::Index(j)) - pr.row(Eigen::Index(k))).norm() < kFkTol);
    }
  }
}

TEST_CASE("euler_from_matrix / bvh_set_local_rotation: all six orders, including gimbal lock") {
  const std::array<std::array<int, 3>, 6> orders{{{0, 1, 2}, {0, 2, 1}, {1, 0, 2}, {1, 2, 0}, {2, 0, 1}, {2, 1, 0}}};
  Rng rng(11);
  for (const auto& o : orders) {
    for (int trial = 0; trial < 50; ++trial) {
      double b = rng.uniform(-1.5, 1.5);
      if (trial == 0) b = M_PI / 2;  // gimbal lock
      if (trial == 1) b = -M_PI / 2;
      const double a = rng.uniform(-3, 3), c = rng.uniform(-3, 3);
      const Eigen::Matrix3d R = (Eigen::AngleAxisd(a, Eigen::Vector3d::Unit(o[0])) *
                                 Eigen::AngleAxisd(b, Eigen::Vector3d::Unit(o[1])) *
                                 Eigen::AngleAxisd(c, Eigen::Vector3d::Unit(o[2])))
                                    .toRotationMatrix();
      const Eigen::Vector3d e = euler_from_matrix(R, o);
      const Eigen::Matrix3d R2 = (Eigen::AngleAxisd(e[0], Eigen::Vector3d::Unit(o[0])) *
                                  Eigen::AngleAxisd(e[1], Eigen::Vector3d::Unit(o[1])) *
                                  Eigen::AngleAxisd(e[2], Eigen::Vector3d::Unit(o[2])))
                                     .toRotationMatrix();
      CAPTURE(o[0]);
      CAPTURE(o[1]);
      CAPTURE(trial);
      CHECK((R - R2).cwiseAbs().maxCoeff() < kRotationTol);
      CHECK(std::abs(e[1]) <= M_PI / 2 + kRotationTol);
    }
  }
  // Through a joint's channels (ZXY as in Boxing_Toes): set, then FK's local rotation recovers R.
  BvhMotion m;
  BvhJoint j;
  j.name = "j";
  j.parent = -1;
  j.offset.setZero();
  j.channels = {"Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"};
  m.joints.push_back(j);
  m.frames = Eigen::MatrixXd::Zero(1, 6);
  const Eigen::Matrix3d R = Eigen::AngleAxisd(0.7, Eigen::Vector3d(1, 2, 3).normalized()).toRotationMatrix();
  bvh_set_local_rotation(m, 0, 0, R);
  CHECK((bvh_global_transforms(m, 0)[0].linear() - R).cwiseAbs().maxCoeff() < kRotationTol);
  m.joints[0].channels = {"Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Zrotation"};
  CHECK_THROWS_AS(bvh_set_local_rotation(m, 0, 0, R), Error);  // not three distinct axes
}

TEST_CASE("read_bvh / write_bvh: malformed input throws naming the file and the problem") {
  TempDir dir("bvh_bad");
  const std::string missing = dir.file("missing.bvh");
  expect_error([&] { read_bvh(missing); }, {missing, "no such file"});
  const std::string good = two_joint_bvh("Zrotation Xrotation Yrotation", "1 2 3 0 0 0 90 90 0");

  auto bad = [&](const char* name, const std::string& text, std::initializer_list<std::string> parts) {
    write_bytes(dir.file(name), text);
    std::vector<std::string> all{dir.file(name)};
    all.insert(all.end(), parts.begin(), parts.end());
    const std::string msg = error_message([&] { read_bvh(dir.file(name)); });
    INFO(name, ": ", msg);
    REQUIRE(!msg.empty());
    for (const std::string& p : all) CHECK(msg.find(p) != std::string::npos);
  };
  bad("nohier.bvh", "ROOT x\n{\n}\n", {"HIERARCHY"});
  bad("empty.bvh", "", {"truncated"});
  std::string s = good;
  bad("chan.bvh", s.replace(s.find("Yrotation\n    End"), 9, "Wrotation"), {"unknown channel 'Wrotation'"});
  bad("eof.bvh", good.substr(0, good.find("MOTION") - 3), {"truncated"});
  bad("short.bvh", good.substr(0, good.size() - 6), {"truncated", "frame 0"});
  s = good;
  bad("word.bvh", s.replace(s.find("90 90"), 2, "ab"), {"'ab' is not a number", "frame 0"});
  s = good;
  bad("nan.bvh", s.replace(s.find("90 90"), 2, "nan"), {"non-finite"});
  s = good;
  bad("frames.bvh", s.replace(s.find("Frames: 1"), 9, "Frames: x"), {"'x' is not a number"});
  s = good;
  bad("time.bvh", s.replace(s.find("0.04"), 4, "0"), {"frame time"});
  s = good;
  bad("nooffset.bvh", s.replace(s.find("OFFSET 0 1 0"), 12, ""), {"no OFFSET"});
  s = good;
  bad("count.bvh", s.replace(s.find("CHANNELS 3"), 10, "CHANNELS 9"), {"bad channel count"});
  s = good;
  bad("huge.bvh", s.replace(s.find("Frames: 1"), 9, "Frames: 900000000"), {"truncated"});
  // Deep nesting must not overflow the stack: 200k nested joints, then the file ends.
  std::string deep = "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\n";
  for (int i = 0; i < 200000; ++i) deep += "JOINT j\n{\nOFFSET 0 0 0\n";
  bad("deep.bvh", deep, {"truncated"});

  // Random byte edits and truncations: read or throw an Error naming the file, never crash or hang.
  Rng rng(5);
  const char junk[] = {'\0', '\n', ' ', '{', '}', '-', '9', 'x', '\xff'};
  int thrown = 0;
  for (int trial = 0; trial < 300; ++trial) {
    std::string b = good;
    for (int e = 0; e < 1 + int(rng.below(3)); ++e) {
      const std::size_t at = std::size_t(rng.below(b.size()));
      if (rng.below(4) == 0) b.resize(at);
      else b[at] = rng.below(2) ? junk[rng.below(sizeof(junk))] : char(rng.below(256));
      if (b.empty()) break;
    }
    write_bytes(dir.file("fuzz.bvh"), b);
    try {
      read_bvh(dir.file("fuzz.bvh"));
    } catch (const Error& err) {
      ++thrown;
      CHECK(std::string(err.what()).find(dir.file("fuzz.bvh")) != std::string::npos);
    }
  }
  CHECK(thrown > 0);

  write_bytes(dir.file("g.bvh"), good);
  BvhMotion m = read_bvh(dir.file("g.bvh"));
  m.frames.resize(1, 5);
  expect_error([&] { write_bvh(dir.file("w.bvh"), m); }, {dir.file("w.bvh"), "columns"});
  m = read_bvh(dir.file("g.bvh"));
  m.joints[1].parent = 1;
  expect_error([&] { write_bvh(dir.file("w.bvh"), m); }, {dir.file("w.bvh"), "parents must come before"});
  m = read_bvh(dir.file("g.bvh"));
  m.joints[1].name = "two words";
  expect_error([&] { write_bvh(dir.file("w.bvh"), m); }, {dir.file("w.bvh"), "whitespace"});
  CHECK_FALSE(fs::exists(dir.file("w.bvh")));
}
