// marionette/io/bvh.hpp: Biovision Hierarchy (BVH) motion files: reader, writer, forward kinematics.
//
// A BVH file is a joint tree (HIERARCHY: ROOT/JOINT blocks with an OFFSET from the parent, a CHANNELS
// list, optional End Site) and a table of channel values (MOTION: Frames, Frame Time, one row per frame,
// joints in file order, angles in degrees). ECOSYSTEM.md's notes: write the rotation order explicitly,
// since readers disagree about it; round-trip the writer against the reader.
//
// Conventions used here, the ones of the CMU/cgspeed files, Blender and three.js:
// * A joint's local transform is  T(offset + p) * R,  where p = (Xposition, Yposition, Zposition) from
//   its position channels (zero if it has none), and R = R_a1(v1) * R_a2(v2) * R_a3(v3) for its rotation
//   channels in the order they are listed (so "Zrotation Xrotation Yrotation" means R = Rz * Rx * Ry,
//   applied to column vectors: the last-listed rotation acts first).
// * World transform = parent world * local; bvh_joint_positions returns the world translations.
// * Rest frames are aligned with the world (all channels zero means every joint frame is the identity
//   rotation), the standard BVH assumption.
//
//   BvhMotion m = read_bvh("01_01.bvh");
//   auto pos = bvh_joint_positions(m, 0);                 // (J, 3) world positions of frame 0
//   bvh_set_local_rotation(m, t, j, R);                   // the Euler angles of R in j's channel order
//   write_bvh("out.bvh", m);                              // atomic (temp file + rename)
#pragma once
#include <array>

#include "sequence.hpp"

namespace marionette {

struct BvhJoint {
  std::string name;
  int parent;  // -1 for root
  Eigen::Vector3d offset;
  std::vector<std::string> channels;  // "Xposition".."Zrotation"
  bool has_end_site = false;
  Eigen::Vector3d end_site = Eigen::Vector3d::Zero();
};

struct BvhMotion {
  std::vector<BvhJoint> joints;  // parents before children
  double frame_time = 1.0 / 30;
  Eigen::MatrixXd frames;  // (T, total channels), joints in `joints` order (file order), degrees
};

namespace bvh_detail {

// Channel name -> (is_rotation, axis 0..2), or false if unknown.
inline bool parse_channel(const std::string& c, bool& rotation, int& axis) {
  if (c.size() != 9 || (c[0] != 'X' && c[0] != 'Y' && c[0] != 'Z')) return false;
  axis = c[0] - 'X';
  if (c.compare(1, 8, "position") == 0) rotation = false;
  else if (c.compare(1, 8, "rotation") == 0) rotation = true;
  else return false;
  return true;
}

inline Eigen::Matrix3d axis_rotation(int axis, double radians) {
  return Eigen::AngleAxisd(radians, Eigen::Vector3d::Unit(axis)).toRotationMatrix();
}

constexpr double kDegToRad = 3.14159265358979323846 / 180.0;

// Whitespace tokenizer that knows the line of the current token.
class Tokens {
 public:
  Tokens(const std::string& s, const std::string& path) : s_(s), path_(path) {}
  bool next(std::string_view& tok) {
    while (i_ < s_.size() && io_detail::is_space(s_[i_])) {
      if (s_[i_] == '\n') ++line_;
      ++i_;
    }
    if (i_ >= s_.size()) return false;
    const std::size_t b = i_;
    while (i_ < s_.size() && !io_detail::is_space(s_[i_])) ++i_;
    tok = std::string_view(s_.data() + b, i_ - b);
    return true;
  }
  std::string_view need(const char* what) {
    std::string_view t;
    MARIONETTE_CHECK(next(t), "read_bvh: ", path_, ": truncated: the file ends where ", what, " was expected (line ", line_, ")");
    return t;
  }
  void expect(std::string_view want, const char* what) {
    const std::string_view t = need(what);
    MARIONETTE_CHECK(t == want, "read_bvh: ", path_, ": line ", line_, ": expected '", want, "' (", what, "), found '", t, "'");
  }
  double number(const char* what) {
    const std::string_view t = need(what);
    double v = 0;
    MARIONETTE_CHECK(io_detail::parse_double(t, v), "read_bvh: ", path_, ": line ", line_, ": '", t, "' is not a number (", what, ")");
    MARIONETTE_CHECK(std::isfinite(v), "read_bvh: ", path_, ": line ", line_, ": non-finite value '", t, "' (", what, ")");
    return v;
  }
  std::size_t line() const { return line_; }

 private:
  const std::string& s_;
  const std::string& path_;
  std::size_t i_ = 0, line_ = 1;
};

}  // namespace bvh_detail

// Total number of channels, and the first frame column of each joint.
inline std::vector<int> bvh_channel_offsets(const BvhMotion& m) {
  std::vector<int> off(m.joints.size());
  int c = 0;
  for (std::size_t j = 0; j < m.joints.size(); ++j) {
    off[j] = c;
    c += int(m.joints[j].channels.size());
  }
  return off;
}
inline int bvh_channel_count(const BvhMotion& m) {
  int c = 0;
  for (const BvhJoint& j : m.joints) c += int(j.channels.size());
  return c;
}

// Throws unless the motion is well formed: joints present, parents before children, known channel
// names, a frame table of the right width with finite values, a positive frame time.
inline void validate_bvh(const BvhMotion& m, const std::string& who, const std::string& path) {
  MARIONETTE_CHECK(!m.joints.empty(), who, ": ", path, ": no joints");
  for (std::size_t j = 0; j < m.joints.size(); ++j) {
    const BvhJoint& J = m.joints[j];
    MARIONETTE_CHECK(J.parent >= -1 && J.parent < int(j), who, ": ", path, ": joint ", j, " '", J.name, "' has parent ",
                     J.parent, " (parents must come before their children)");
    MARIONETTE_CHECK(!J.name.empty() && std::none_of(J.name.begin(), J.name.end(), io_detail::is_space), who, ": ", path,
                     ": joint ", j, " has an empty name or one with whitespace ('", J.name, "')");
    MARIONETTE_CHECK(J.offset.allFinite() && J.end_site.allFinite(), who, ": ", path, ": joint '", J.name,
                     "' has a non-finite offset");
    for (const std::string& c : J.channels) {
      bool rot;
      int axis;
      MARIONETTE_CHECK(bvh_detail::parse_channel(c, rot, axis), who, ": ", path, ": joint '", J.name,
                       "' has an unknown channel '", c, "'");
    }
  }
  MARIONETTE_CHECK(m.frames.cols() == bvh_channel_count(m), who, ": ", path, ": the frame table has ", m.frames.cols(),
                   " columns but the joints have ", bvh_channel_count(m), " channels");
  MARIONETTE_CHECK(m.frames.allFinite(), who, ": ", path, ": the frame table has non-finite values");
  MARIONETTE_CHECK(std::isfinite(m.frame_time) && m.frame_time > 0, who, ": ", path, ": frame time ", m.frame_time,
                   " must be positive");
}

inline BvhMotion read_bvh(const std::string& path) {
  const std::string text = io_detail::read_file(path, "read_bvh");
  bvh_detail::Tokens in(text, path);
  BvhMotion m;
  in.expect("HIERARCHY", "the file to start with HIERARCHY");
  std::string_view tok = in.need("ROOT");
  MARIONETTE_CHECK(tok == "ROOT", "read_bvh: ", path, ": line ", in.line(), ": expected 'ROOT', found '", tok, "'");
  // The joint blocks are parsed with an explicit stack (no recursion), so deep nesting cannot overflow.
  std::vector<int> open;        // joints whose '}' has not been seen
  std::vector<char> got_offset;  // per joint
  for (;;) {
    // `tok` is ROOT or JOINT here.
    const bool root = tok == "ROOT";
    BvhJoint J;
    J.name = std::string(in.need("a joint name"));
    J.parent = root ? -1 : open.back();
    J.offset.setZero();
    in.expect("{", "after the joint name");
    const int self = int(m.joints.size());
    m.joints.push_back(J);
    got_offset.push_back(0);
    open.push_back(self);
    // Read this joint's statements until a child JOINT starts or blocks close.
    for (;;) {
      tok = in.need("OFFSET, CHANNELS, JOINT, End Site or '}'");
      if (tok == "OFFSET") {
        BvhJoint& cur = m.joints[std::size_t(open.back())];
        for (int c = 0; c < 3; ++c) cur.offset[c] = in.number("an OFFSET value");
        got_offset[std::size_t(open.back())] = 1;
      } else if (tok == "CHANNELS") {
        BvhJoint& cur = m.joints[std::size_t(open.back())];
        MARIONETTE_CHECK(cur.channels.empty(), "read_bvh: ", path, ": line ", in.line(), ": joint '", cur.name,
                         "' has two CHANNELS lines");
        const double n = in.number("the channel count");
        MARIONETTE_CHECK(n >= 0 && n <= 6 && std::floor(n) == n, "read_bvh: ", path, ": line ", in.line(),
                         ": bad channel count ", n, " (0..6)");
        for (int c = 0; c < int(n); ++c) {
          std::string ch(in.need("a channel name"));
          bool rot;
          int axis;
          MARIONETTE_CHECK(bvh_detail::parse_channel(ch, rot, axis), "read_bvh: ", path, ": line ", in.line(),
                           ": unknown channel '", ch, "' for joint '", cur.name, "'");
          cur.channels.push_back(ch);
        }
      } else if (tok == "JOINT") {
        break;  // parse the child with the outer loop
      } else if (tok == "End") {
        in.expect("Site", "'End Site'");
        BvhJoint& cur = m.joints[std::size_t(open.back())];
        MARIONETTE_CHECK(!cur.has_end_site, "read_bvh: ", path, ": line ", in.line(), ": joint '", cur.name,
                         "' has two End Sites");
        in.expect("{", "after End Site");
        in.expect("OFFSET", "the End Site's OFFSET");
        for (int c = 0; c < 3; ++c) cur.end_site[c] = in.number("an End Site OFFSET value");
        in.expect("}", "to close the End Site");
        cur.has_end_site = true;
      } else if (tok == "}") {
        MARIONETTE_CHECK(got_offset[std::size_t(open.back())], "read_bvh: ", path, ": line ", in.line(), ": joint '",
                         m.joints[std::size_t(open.back())].name, "' has no OFFSET");
        open.pop_back();
        if (open.empty()) break;
      } else {
        fail("read_bvh: ", path, ": line ", in.line(), ": unexpected '", tok, "' in joint '",
             m.joints[std::size_t(open.back())].name, "'");
      }
    }
    if (!open.empty()) continue;  // tok == "JOINT"
    tok = in.need("MOTION or another ROOT");
    if (tok == "ROOT") continue;
    MARIONETTE_CHECK(tok == "MOTION", "read_bvh: ", path, ": line ", in.line(), ": expected 'MOTION', found '", tok, "'");
    break;
  }
  tok = in.need("'Frames:'");
  if (tok == "Frames") in.expect(":", "after 'Frames'");
  else MARIONETTE_CHECK(tok == "Frames:", "read_bvh: ", path, ": line ", in.line(), ": expected 'Frames:', found '", tok, "'");
  const double nframes = in.number("the frame count");
  MARIONETTE_CHECK(nframes >= 0 && std::floor(nframes) == nframes && nframes < 1e9, "read_bvh: ", path, ": line ",
                   in.line(), ": bad frame count ", nframes);
  in.expect("Frame", "'Frame Time:'");
  tok = in.need("'Time:'");
  if (tok == "Time") in.expect(":", "after 'Frame Time'");
  else MARIONETTE_CHECK(tok == "Time:", "read_bvh: ", path, ": line ", in.line(), ": expected 'Time:', found '", tok, "'");
  m.frame_time = in.number("the frame time");
  MARIONETTE_CHECK(m.frame_time > 0, "read_bvh: ", path, ": line ", in.line(), ": frame time ", m.frame_time, " must be positive");
  const int C = bvh_channel_count(m);
  const Eigen::Index T = Eigen::Index(nframes);
  // A value takes at least 2 bytes ("0 "), so a frame count the file cannot hold is an error before allocation.
  MARIONETTE_CHECK(double(T) * C <= double(text.size()) / 2 + 1, "read_bvh: ", path, ": truncated: ", T, " frames of ", C,
                   " channels cannot fit in the ", text.size(), "-byte file");
  m.frames.resize(T, C);
  for (Eigen::Index t = 0; t < T; ++t)
    for (int c = 0; c < C; ++c) {
      std::string_view v;
      MARIONETTE_CHECK(in.next(v), "read_bvh: ", path, ": truncated: the file ends in frame ", t, " of ", T, " (channel ",
                       c, " of ", C, ")");
      double x = 0;
      MARIONETTE_CHECK(io_detail::parse_double(v, x), "read_bvh: ", path, ": line ", in.line(), ": '", v,
                       "' is not a number (frame ", t, ", channel ", c, ")");
      MARIONETTE_CHECK(std::isfinite(x), "read_bvh: ", path, ": line ", in.line(), ": non-finite value '", v, "' (frame ", t,
                       ", channel ", c, ")");
      m.frames(t, c) = x;
    }
  // Anything after the declared frames is ignored (the header is authoritative; real files, e.g.
  // assimp's Boxing_Toes.bvh, carry one row more than they declare).
  return m;
}

// The local rotation of a joint whose channel values (degrees) start at `values`.
inline Eigen::Matrix3d bvh_local_rotation(const BvhJoint& j, const double* values) {
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  for (std::size_t c = 0; c < j.channels.size(); ++c) {
    bool rot = false;
    int axis = 0;
    bvh_detail::parse_channel(j.channels[c], rot, axis);
    if (rot) R = R * bvh_detail::axis_rotation(axis, values[c] * bvh_detail::kDegToRad);
  }
  return R;
}

// World transforms of every joint in one frame.
inline std::vector<Eigen::Isometry3d> bvh_global_transforms(const BvhMotion& m, int frame) {
  MARIONETTE_CHECK(frame >= 0 && frame < m.frames.rows(), "bvh_global_transforms: frame ", frame, " out of range (",
                   m.frames.rows(), " frames)");
  MARIONETTE_CHECK(m.frames.cols() == bvh_channel_count(m), "bvh_global_transforms: the frame table has ",
                   m.frames.cols(), " columns but the joints have ", bvh_channel_count(m), " channels");
  std::vector<Eigen::Isometry3d> G(m.joints.size());
  std::vector<double> vals;
  int col = 0;
  for (std::size_t j = 0; j < m.joints.size(); ++j) {
    const BvhJoint& J = m.joints[j];
    MARIONETTE_CHECK(J.parent < int(j), "bvh_global_transforms: joint '", J.name, "' comes before its parent");
    vals.resize(J.channels.size());
    Eigen::Vector3d p = J.offset;
    for (std::size_t c = 0; c < J.channels.size(); ++c) {
      vals[c] = m.frames(frame, col + int(c));
      bool rot = false;
      int axis = 0;
      bvh_detail::parse_channel(J.channels[c], rot, axis);
      if (!rot) p[axis] += vals[c];
    }
    col += int(J.channels.size());
    Eigen::Isometry3d L = Eigen::Isometry3d::Identity();
    L.linear() = bvh_local_rotation(J, vals.data());
    L.translation() = p;
    G[j] = J.parent < 0 ? L : G[std::size_t(J.parent)] * L;
  }
  return G;
}

inline Eigen::Matrix<double, Eigen::Dynamic, 3, Eigen::RowMajor> bvh_joint_positions(const BvhMotion& m, int frame) {
  const std::vector<Eigen::Isometry3d> G = bvh_global_transforms(m, frame);
  Eigen::Matrix<double, Eigen::Dynamic, 3, Eigen::RowMajor> P(Eigen::Index(G.size()), 3);
  for (std::size_t j = 0; j < G.size(); ++j) P.row(Eigen::Index(j)) = G[j].translation().transpose();
  return P;
}

// Euler angles (radians) (a, b, c) with R = R_axes[0](a) * R_axes[1](b) * R_axes[2](c), for three distinct
// axes (Tait-Bryan). The middle angle is in [-pi/2, pi/2]. a and b come from the matrix entries; c is then
// read off the remainder R_j(b)^T R_i(a)^T R, which stays exact near gimbal lock (|b| -> pi/2), where a
// and c are individually ill-conditioned (at exact lock a = 0 and c takes the whole rotation).
inline Eigen::Vector3d euler_from_matrix(const Eigen::Matrix3d& R, const std::array<int, 3>& axes) {
  const int i = axes[0], j = axes[1], k = axes[2];
  MARIONETTE_CHECK(i >= 0 && i < 3 && j >= 0 && j < 3 && k >= 0 && k < 3 && i != j && j != k && i != k,
                   "euler_from_matrix: axes must be a permutation of 0, 1, 2");
  const double s = (j - i + 3) % 3 == 1 ? 1.0 : -1.0;  // +1 for the cyclic orders XYZ, YZX, ZXY
  const double a = std::atan2(-s * R(j, k), R(k, k));
  const double b = std::atan2(s * R(i, k), std::hypot(R(j, k), R(k, k)));
  const Eigen::Matrix3d M =
      bvh_detail::axis_rotation(j, b).transpose() * bvh_detail::axis_rotation(i, a).transpose() * R;
  const int u = (k + 1) % 3, w = (k + 2) % 3;
  const double c = std::atan2(M(w, u), M(u, u));
  return Eigen::Vector3d(a, b, c);
}

// Sets joint j's rotation channels in `frame` so that its local rotation is R (any orthonormal R). The
// joint must have exactly three rotation channels, about three different axes.
inline void bvh_set_local_rotation(BvhMotion& m, int frame, int joint, const Eigen::Matrix3d& R) {
  MARIONETTE_CHECK(joint >= 0 && joint < int(m.joints.size()), "bvh_set_local_rotation: joint ", joint, " out of range");
  MARIONETTE_CHECK(frame >= 0 && frame < m.frames.rows(), "bvh_set_local_rotation: frame ", frame, " out of range");
  const BvhJoint& J = m.joints[std::size_t(joint)];
  std::array<int, 3> axes{};
  std::array<int, 3> cols{};
  int n = 0;
  const int first = bvh_channel_offsets(m)[std::size_t(joint)];
  for (std::size_t c = 0; c < J.channels.size(); ++c) {
    bool rot = false;
    int axis = 0;
    MARIONETTE_CHECK(bvh_detail::parse_channel(J.channels[c], rot, axis), "bvh_set_local_rotation: joint '", J.name,
                     "' has an unknown channel '", J.channels[c], "'");
    if (!rot) continue;
    MARIONETTE_CHECK(n < 3, "bvh_set_local_rotation: joint '", J.name, "' has more than three rotation channels");
    axes[std::size_t(n)] = axis;
    cols[std::size_t(n)] = first + int(c);
    ++n;
  }
  MARIONETTE_CHECK(n == 3, "bvh_set_local_rotation: joint '", J.name, "' has ", n, " rotation channels, need 3");
  const Eigen::Vector3d e = euler_from_matrix(R, axes);
  for (int q = 0; q < 3; ++q) m.frames(frame, cols[std::size_t(q)]) = e[q] / bvh_detail::kDegToRad;
}

// Scales every length (offsets, end sites, position channels) by s, e.g. to convert units to meters.
inline void bvh_scale(BvhMotion& m, double s) {
  int col = 0;
  for (BvhJoint& J : m.joints) {
    J.offset *= s;
    J.end_site *= s;
    for (std::size_t c = 0; c < J.channels.size(); ++c, ++col) {
      bool rot = true;
      int axis = 0;
      if (bvh_detail::parse_channel(J.channels[c], rot, axis) && !rot) m.frames.col(col) *= s;
    }
  }
}

// Writes the motion (atomically: temp file + rename) with each joint's channels in the order given, so
// the rotation order is explicit. Joints are written depth-first (the only order a BVH file can have);
// when `m.joints` is not already in depth-first order, the frame columns are permuted to match, and
// read_bvh returns the joints in the written order. Numbers are written in the shortest form that reads
// back as the same double, so write -> read is exact.
inline void write_bvh(const std::string& path, const BvhMotion& m) {
  validate_bvh(m, "write_bvh", path);
  const std::size_t J = m.joints.size();
  std::vector<std::vector<int>> children(J);
  std::vector<int> roots;
  for (std::size_t j = 0; j < J; ++j)
    (m.joints[j].parent < 0 ? roots : children[std::size_t(m.joints[j].parent)]).push_back(int(j));
  const std::vector<int> first_col = bvh_channel_offsets(m);
  std::vector<int> col_order;  // frame columns in written order
  std::string s = "HIERARCHY\n";
  char buf[64];
  auto num = [&](double v) {
    if (v == 0) v = 0;  // no "-0"
    s.append(buf, std::to_chars(buf, buf + sizeof(buf), v).ptr);
  };
  auto vec = [&](const Eigen::Vector3d& v) {
    for (int c = 0; c < 3; ++c) {
      s += ' ';
      num(v[c]);
    }
  };
  // Iterative depth-first walk: (joint, next child index); a joint is opened on push, closed on pop.
  for (int r : roots) {
    std::vector<std::pair<int, std::size_t>> stack{{r, 0}};
    auto open = [&](int j, std::size_t depth) {
      const BvhJoint& b = m.joints[std::size_t(j)];
      const std::string ind(depth, '\t');
      s += ind + (b.parent < 0 ? "ROOT " : "JOINT ") + b.name + "\n" + ind + "{\n" + ind + "\tOFFSET";
      vec(b.offset);
      s += "\n";
      if (!b.channels.empty()) {
        s += ind + "\tCHANNELS " + std::to_string(b.channels.size());
        for (const std::string& c : b.channels) s += " " + c;
        s += "\n";
      }
      for (std::size_t c = 0; c < b.channels.size(); ++c) col_order.push_back(first_col[std::size_t(j)] + int(c));
    };
    auto close = [&](int j, std::size_t depth) {
      const BvhJoint& b = m.joints[std::size_t(j)];
      const std::string ind(depth, '\t');
      if (b.has_end_site) {
        s += ind + "\tEnd Site\n" + ind + "\t{\n" + ind + "\t\tOFFSET";
        vec(b.end_site);
        s += "\n" + ind + "\t}\n";
      }
      s += ind + "}\n";
    };
    open(r, 0);
    while (!stack.empty()) {
      auto& [j, next] = stack.back();
      if (next < children[std::size_t(j)].size()) {
        const int c = children[std::size_t(j)][next++];
        stack.emplace_back(c, 0);
        open(c, stack.size() - 1);
      } else {
        close(j, stack.size() - 1);
        stack.pop_back();
      }
    }
  }
  s += "MOTION\nFrames: " + std::to_string(m.frames.rows()) + "\nFrame Time: ";
  num(m.frame_time);
  s += "\n";
  for (Eigen::Index t = 0; t < m.frames.rows(); ++t) {
    for (std::size_t c = 0; c < col_order.size(); ++c) {
      if (c) s += ' ';
      num(m.frames(t, col_order[c]));
    }
    s += "\n";
  }
  write_file_atomic(path, s, "write_bvh");
}

}  // namespace marionette
