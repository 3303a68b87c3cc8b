// marionette/io/sequence.hpp: the point-cloud sequence every stage consumes, its optional ground truth,
// and load_sequence, which reads any of the input layouts (spec 1.1; ECOSYSTEM.md "Input conventions"):
//
//   x.npy            one array (T, N, >=3) of <f4 or <f8; columns 3.. (normals) are dropped, as the
//                    original loader does
//   folder/          one .ply / .obj / .xyz file per frame, taken in natural name order (digit runs
//                    compare as numbers, so frame_2 < frame_10; zero-padded names sort as usual); other
//                    files in the folder are ignored; frames may have different point counts
//   x.anime          a DeformingThings4D animated mesh
//   x.ply/.obj/.xyz  a single frame (e.g. a retargeting target)
//
// Meshes become points by area-weighted uniform surface sampling (the paper's data was made this way,
// with trimesh, P = 20,000 per frame): OBJ files with faces and .anime files are sampled with
// LoadOptions::mesh_samples points per frame (0 = use the mesh vertices as they are), seeded by
// LoadOptions::seed and the frame index, so a load is deterministic. PLY input is read as points: its
// faces and edges are skipped (a PLY file is usually a scan, and its vertices are the samples).
//
// Every malformed input throws marionette::Error naming the file and the problem. validate_sequence
// checks what a consumer needs (at least min_frames frames, none empty, every coordinate finite).
//
// This header also holds the small file and text helpers the format readers share (io_detail); the
// writers use io/atomic_file.hpp.
// The readers include it for the shared types; it includes them at its end for load_sequence, and
// declares the four entry points it needs first, so that any include order works.
#pragma once
#include <Eigen/Core>
#include <Eigen/Geometry>
#include <algorithm>
#include <cctype>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <string>
#include <string_view>
#include <system_error>
#include <vector>

#include "../core/error.hpp"
#include "../core/rng.hpp"
#include "../core/tensor.hpp"
#include "atomic_file.hpp"
#include "npy.hpp"

namespace marionette {

using Points = Eigen::Matrix<float, Eigen::Dynamic, 3, Eigen::RowMajor>;  // one frame, N x 3

// A frame's points as an (N, 3) tensor, in the same row order (for KdTree3 and the tensor code).
inline Tensor<float> points_tensor(const Points& p) {
  Tensor<float> t({index_t(p.rows()), 3});
  std::copy(p.data(), p.data() + p.size(), t.data());
  return t;
}

struct Sequence {
  std::vector<Points> frames;
  double frame_time = 1.0 / 30.0;  // seconds between frames
  std::string source;              // where it came from (for messages)
};

// The sequence with every frame replaced by f(frame), its timing and source kept (a normalization, the medial
// points of geometry/medial.hpp).
template <class F>
Sequence map_frames(const Sequence& s, F&& f) {
  Sequence out;
  out.frame_time = s.frame_time;
  out.source = s.source;
  out.frames.reserve(s.frames.size());
  for (const Points& P : s.frames) out.frames.push_back(f(P));
  return out;
}

struct GroundTruth {
  Tensor<float> joints;             // (T, J, 3), same coordinates as the Sequence
  std::vector<int> parents;         // -1 root
  std::vector<std::string> names;
};

// A triangle mesh: vertices and 0-based vertex indices (polygons are fan-triangulated on reading).
using Faces = Eigen::Matrix<int, Eigen::Dynamic, 3, Eigen::RowMajor>;
struct Mesh {
  Points vertices;
  Faces faces;
};

struct LoadOptions {
  int mesh_samples = 20000;  // surface samples per frame for meshes (spec 1.1's P); 0 = use the vertices
  std::uint64_t seed = 0;    // surface sampling seed (frame k uses seed + k)
  double frame_time = 1.0 / 30.0;  // none of the formats stores a frame rate
};

// ---- shared helpers for the format readers ------------------------------------------------------
namespace io_detail {

// The whole file as bytes; `who` names the calling reader in the message ("read_ply", ...).
inline std::string read_file(const std::string& path, const char* who) {
  std::error_code ec;
  MARIONETTE_CHECK(std::filesystem::exists(path, ec), who, ": ", path, ": no such file");
  MARIONETTE_CHECK(!std::filesystem::is_directory(path, ec), who, ": ", path, ": is a directory, not a file");
  std::ifstream f(path, std::ios::binary);
  MARIONETTE_CHECK(f.good(), who, ": ", path, ": cannot open file (", std::strerror(errno), ")");
  std::string s((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  MARIONETTE_CHECK(!f.bad(), who, ": ", path, ": read error");
  return s;
}

// Appends a value as little-endian bytes.
template <class V>
void put_le(std::string& s, V v) {
  unsigned char b[sizeof(V)];
  std::memcpy(b, &v, sizeof(V));
  if (!detail::host_is_little_endian()) std::reverse(b, b + sizeof(V));
  s.append(reinterpret_cast<const char*>(b), sizeof(V));
}

// Parses a whole token as a number (locale-independent; a leading '+' is accepted; "nan"/"inf" parse,
// and callers reject them with a message of their own). False if the token is not entirely a number.
inline bool parse_double(std::string_view tok, double& out) {
  if (!tok.empty() && tok.front() == '+') tok.remove_prefix(1);
  if (tok.empty()) return false;
  const auto r = std::from_chars(tok.data(), tok.data() + tok.size(), out);
  return r.ec == std::errc() && r.ptr == tok.data() + tok.size();
}
inline bool parse_long(std::string_view tok, long long& out) {
  if (!tok.empty() && tok.front() == '+') tok.remove_prefix(1);
  if (tok.empty()) return false;
  const auto r = std::from_chars(tok.data(), tok.data() + tok.size(), out);
  return r.ec == std::errc() && r.ptr == tok.data() + tok.size();
}

inline bool is_space(char c) { return c == ' ' || c == '\t' || c == '\r' || c == '\n' || c == '\v' || c == '\f'; }

// Splits one line into whitespace-separated tokens (views into `line`).
inline void split_ws(std::string_view line, std::vector<std::string_view>& toks) {
  toks.clear();
  std::size_t i = 0;
  while (i < line.size()) {
    while (i < line.size() && is_space(line[i])) ++i;
    std::size_t b = i;
    while (i < line.size() && !is_space(line[i])) ++i;
    if (i > b) toks.push_back(line.substr(b, i - b));
  }
}

// Iterates over the lines of a text buffer; line() is 1-based for messages.
class LineCursor {
 public:
  explicit LineCursor(std::string_view text, std::size_t pos = 0) : s_(text), pos_(pos) {}
  bool next(std::string_view& line) {
    if (pos_ >= s_.size()) return false;
    std::size_t e = s_.find('\n', pos_);
    if (e == std::string_view::npos) e = s_.size();
    line = s_.substr(pos_, e - pos_);
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    pos_ = e + 1;
    ++line_;
    return true;
  }
  std::size_t line() const { return line_; }
  std::size_t pos() const { return pos_ > s_.size() ? s_.size() : pos_; }

 private:
  std::string_view s_;
  std::size_t pos_;
  std::size_t line_ = 0;
};

inline std::string lower(std::string s) {
  for (char& c : s) c = char(std::tolower(static_cast<unsigned char>(c)));
  return s;
}
// The lower-case extension with its dot (".ply"), or "".
inline std::string extension(const std::string& path) {
  return lower(std::filesystem::path(path).extension().string());
}

// Natural order: runs of digits compare by value, everything else bytewise.
inline bool natural_less(const std::string& a, const std::string& b) {
  std::size_t i = 0, j = 0;
  while (i < a.size() && j < b.size()) {
    const bool da = std::isdigit(static_cast<unsigned char>(a[i])), db = std::isdigit(static_cast<unsigned char>(b[j]));
    if (da && db) {
      std::size_t ie = i, je = j;
      while (ie < a.size() && std::isdigit(static_cast<unsigned char>(a[ie]))) ++ie;
      while (je < b.size() && std::isdigit(static_cast<unsigned char>(b[je]))) ++je;
      std::size_t iz = i, jz = j;  // skip leading zeros, then longer = larger
      while (iz + 1 < ie && a[iz] == '0') ++iz;
      while (jz + 1 < je && b[jz] == '0') ++jz;
      if (ie - iz != je - jz) return ie - iz < je - jz;
      const int c = a.compare(iz, ie - iz, b, jz, je - jz);
      if (c != 0) return c < 0;
      if (ie - i != je - j) return ie - i < je - j;  // same value ("1", "01"): the shorter spelling first
      i = ie;
      j = je;
    } else {
      if (a[i] != b[j]) return static_cast<unsigned char>(a[i]) < static_cast<unsigned char>(b[j]);
      ++i;
      ++j;
    }
  }
  return a.size() - i < b.size() - j;
}

// Throws unless every coordinate is finite; `what` describes the array ("path" or "path, frame 3").
inline void check_finite(const Points& p, const std::string& who, const std::string& what) {
  for (Eigen::Index i = 0; i < p.rows(); ++i)
    for (int c = 0; c < 3; ++c)
      MARIONETTE_CHECK(std::isfinite(p(i, c)), who, ": ", what, ": point ", i, " has a non-finite coordinate (",
                       p(i, 0), ", ", p(i, 1), ", ", p(i, 2), ")");
}

}  // namespace io_detail

// Throws unless the sequence has at least min_frames frames, no empty frame, only finite coordinates and
// a positive frame time. The message names seq.source and the frame.
inline void validate_sequence(const Sequence& seq, int min_frames = 1) {
  const std::string src = seq.source.empty() ? std::string("<unnamed sequence>") : seq.source;
  MARIONETTE_CHECK(int(seq.frames.size()) >= min_frames, "validate_sequence: ", src, ": ", seq.frames.size(),
                   " frame(s), but at least ", min_frames, " are needed",
                   min_frames >= 2 ? " (the method learns from motion: give it a sequence, not a single frame)" : "");
  MARIONETTE_CHECK(std::isfinite(seq.frame_time) && seq.frame_time > 0, "validate_sequence: ", src,
                   ": frame_time ", seq.frame_time, " must be positive");
  for (std::size_t t = 0; t < seq.frames.size(); ++t) {
    MARIONETTE_CHECK(seq.frames[t].rows() > 0, "validate_sequence: ", src, ": frame ", t, " is empty (no points)");
    io_detail::check_finite(seq.frames[t], "validate_sequence", src + ", frame " + std::to_string(t));
  }
}

// Uniform samples on a triangle mesh's surface: a triangle with probability proportional to its area, then
// a uniform point in it (square-root barycentric trick). Throws if the surface has no area.
inline Points sample_surface(const Points& vertices, const Faces& faces, int n, Rng& rng) {
  MARIONETTE_CHECK(n >= 0, "sample_surface: negative sample count ", n);
  MARIONETTE_CHECK(faces.rows() > 0, "sample_surface: the mesh has no faces");
  std::vector<double> cdf(static_cast<std::size_t>(faces.rows()));
  double total = 0;
  for (Eigen::Index f = 0; f < faces.rows(); ++f) {
    for (int k = 0; k < 3; ++k)
      MARIONETTE_CHECK(faces(f, k) >= 0 && faces(f, k) < vertices.rows(), "sample_surface: face ", f,
                       " refers to vertex ", faces(f, k), " of ", vertices.rows());
    const Eigen::Vector3d a = vertices.row(faces(f, 0)).cast<double>().transpose();
    const Eigen::Vector3d b = vertices.row(faces(f, 1)).cast<double>().transpose();
    const Eigen::Vector3d c = vertices.row(faces(f, 2)).cast<double>().transpose();
    const double area = 0.5 * (b - a).cross(c - a).norm();
    total += std::isfinite(area) ? area : 0.0;
    cdf[std::size_t(f)] = total;
  }
  MARIONETTE_CHECK(total > 0, "sample_surface: the mesh surface has zero area (", faces.rows(), " degenerate faces)");
  Points out(n, 3);
  for (int i = 0; i < n; ++i) {
    const double u = rng.uniform() * total;
    std::size_t f = std::size_t(std::upper_bound(cdf.begin(), cdf.end(), u) - cdf.begin());
    if (f >= cdf.size()) f = cdf.size() - 1;
    const double r1 = std::sqrt(rng.uniform()), r2 = rng.uniform();
    const Eigen::Vector3d a = vertices.row(faces(Eigen::Index(f), 0)).cast<double>().transpose();
    const Eigen::Vector3d b = vertices.row(faces(Eigen::Index(f), 1)).cast<double>().transpose();
    const Eigen::Vector3d c = vertices.row(faces(Eigen::Index(f), 2)).cast<double>().transpose();
    const Eigen::Vector3d p = (1 - r1) * a + r1 * (1 - r2) * b + r1 * r2 * c;
    out.row(i) = p.cast<float>().transpose();
  }
  return out;
}
inline Points sample_surface(const Mesh& m, int n, Rng& rng) { return sample_surface(m.vertices, m.faces, n, rng); }

// Entry points of the readers (ply.hpp, obj.hpp, xyz.hpp, anime.hpp), declared here for load_sequence.
inline Points read_ply_points(const std::string& path);
inline Mesh read_obj(const std::string& path);
inline Points read_xyz(const std::string& path);
inline Sequence load_anime_sequence(const std::string& path, const LoadOptions& opt);

}  // namespace marionette

#include "anime.hpp"
#include "obj.hpp"
#include "ply.hpp"
#include "xyz.hpp"

namespace marionette {

namespace io_detail {
inline bool is_frame_file(const std::string& path) {
  const std::string e = extension(path);
  return e == ".ply" || e == ".obj" || e == ".xyz";
}

// One frame file as points: PLY vertices, XYZ rows, OBJ surface samples (or vertices without faces).
inline Points load_frame_file(const std::string& path, const LoadOptions& opt, std::uint64_t frame) {
  const std::string e = extension(path);
  if (e == ".ply") return read_ply_points(path);
  if (e == ".xyz") return read_xyz(path);
  Mesh m = read_obj(path);
  MARIONETTE_CHECK(m.vertices.rows() > 0, "load_sequence: ", path, ": the OBJ file has no vertices");
  if (m.faces.rows() == 0 || opt.mesh_samples == 0) return m.vertices;
  Rng rng(opt.seed + frame);
  try {
    return sample_surface(m, opt.mesh_samples, rng);
  } catch (const Error& err) {
    fail("load_sequence: ", path, ": ", err.what());
  }
}

inline Sequence load_npy_sequence(const std::string& path) {
  const NpyArray a = read_npy(path);
  MARIONETTE_CHECK(a.dtype == "<f4" || a.dtype == "<f8", "load_sequence: ", path, ": dtype ", a.dtype,
                   " is not a float array (need <f4 or <f8 of shape (T, N, >=3))");
  MARIONETTE_CHECK(a.shape.size() == 3 && a.shape[2] >= 3, "load_sequence: ", path, ": shape ",
                   detail::shape_string(a.shape), " is not (T, N, >=3)");
  const index_t T = a.shape[0], N = a.shape[1], C = a.shape[2];
  MARIONETTE_CHECK(T > 0, "load_sequence: ", path, ": the array has no frames (shape ", detail::shape_string(a.shape), ")");
  MARIONETTE_CHECK(N > 0, "load_sequence: ", path, ": the frames are empty (shape ", detail::shape_string(a.shape), ")");
  const Tensor<float> v = a.to_tensor<float>();  // a copy for <f4, converted for <f8
  Sequence seq;
  seq.frames.resize(std::size_t(T));
  for (index_t t = 0; t < T; ++t) {
    Points& p = seq.frames[std::size_t(t)];
    p.resize(N, 3);
    const float* src = v.data() + t * N * C;
    for (index_t i = 0; i < N; ++i)
      for (index_t c = 0; c < 3; ++c) p(i, c) = src[i * C + c];
  }
  return seq;
}
}  // namespace io_detail

inline Sequence load_sequence(const std::string& path, const LoadOptions& opt) {
  namespace fs = std::filesystem;
  std::error_code ec;
  MARIONETTE_CHECK(!path.empty(), "load_sequence: empty path");
  MARIONETTE_CHECK(fs::exists(path, ec), "load_sequence: ", path, ": no such file or folder");
  Sequence seq;
  if (fs::is_directory(path, ec)) {
    std::vector<std::string> files;
    for (const auto& entry : fs::directory_iterator(path, ec))
      if (entry.is_regular_file(ec) && io_detail::is_frame_file(entry.path().string()))
        files.push_back(entry.path().filename().string());
    MARIONETTE_CHECK(!ec, "load_sequence: ", path, ": cannot list the folder (", ec.message(), ")");
    MARIONETTE_CHECK(!files.empty(), "load_sequence: ", path, ": the folder holds no .ply, .obj or .xyz frame files");
    std::sort(files.begin(), files.end(), io_detail::natural_less);
    for (std::size_t k = 0; k < files.size(); ++k) {
      const std::string f = (fs::path(path) / files[k]).string();
      seq.frames.push_back(io_detail::load_frame_file(f, opt, k));
      MARIONETTE_CHECK(seq.frames.back().rows() > 0, "load_sequence: ", f, ": empty frame (no points)");
    }
  } else {
    const std::string e = io_detail::extension(path);
    if (e == ".npy") {
      seq = io_detail::load_npy_sequence(path);
    } else if (e == ".anime") {
      seq = load_anime_sequence(path, opt);
    } else if (io_detail::is_frame_file(path)) {
      seq.frames.push_back(io_detail::load_frame_file(path, opt, 0));
      MARIONETTE_CHECK(seq.frames.back().rows() > 0, "load_sequence: ", path, ": empty frame (no points)");
    } else {
      fail("load_sequence: ", path, ": unknown input type '", e,
           "' (expected .npy, .anime, .ply, .obj, .xyz or a folder of per-frame .ply/.obj/.xyz files)");
    }
  }
  seq.frame_time = opt.frame_time;
  seq.source = path;
  validate_sequence(seq, 1);
  return seq;
}
inline Sequence load_sequence(const std::string& path) { return load_sequence(path, LoadOptions{}); }

}  // namespace marionette
