// marionette/io/obj.hpp: Wavefront OBJ geometry: `v` and `f` lines (a minimal reader, ECOSYSTEM.md §1).
//
// `v x y z [w | r g b]` adds a vertex (extra columns ignored); `f a b c ...` adds a polygon, fan-
// triangulated, whose corners may be written `i`, `i/t`, `i//n` or `i/t/n`, with 1-based or negative
// (relative) indices. Every other statement (vn, vt, l, o, g, s, usemtl, mtllib, ...) and '#' comments
// are skipped. A file without `f` lines reads as a point cloud (Mesh::faces empty).
//
//   Mesh m = read_obj("target.obj");            // m.vertices (N,3), m.faces (F,3), 0-based
//   Points p = sample_surface(m, 20000, rng);   // io/sequence.hpp
//   write_obj("out.obj", m);
#pragma once
#include "sequence.hpp"

namespace marionette {

inline Mesh read_obj(const std::string& path) {
  const std::string data = io_detail::read_file(path, "read_obj");
  io_detail::LineCursor lines(data);
  std::string_view line;
  std::vector<std::string_view> tok;
  std::vector<float> v;
  std::vector<long long> f;         // triangles, 0-based, checked against the final vertex count
  std::vector<std::size_t> f_line;  // the line of each triangle, for messages
  std::vector<long long> poly;
  while (lines.next(line)) {
    const std::size_t hash = line.find('#');
    if (hash != std::string_view::npos) line = line.substr(0, hash);
    io_detail::split_ws(line, tok);
    if (tok.empty()) continue;
    if (tok[0] == "v") {
      MARIONETTE_CHECK(tok.size() >= 4, "read_obj: ", path, ": line ", lines.line(), ": a 'v' line needs 3 coordinates");
      for (int c = 1; c <= 3; ++c) {
        double x = 0;
        MARIONETTE_CHECK(io_detail::parse_double(tok[c], x), "read_obj: ", path, ": line ", lines.line(), ": '", tok[c],
                         "' is not a number");
        MARIONETTE_CHECK(std::isfinite(x), "read_obj: ", path, ": line ", lines.line(), ": vertex ", v.size() / 3,
                         " has a non-finite coordinate '", tok[c], "'");
        v.push_back(float(x));
      }
    } else if (tok[0] == "f") {
      MARIONETTE_CHECK(tok.size() >= 4, "read_obj: ", path, ": line ", lines.line(), ": a face needs at least 3 corners");
      poly.clear();
      const long long nv = (long long)(v.size() / 3);
      for (std::size_t k = 1; k < tok.size(); ++k) {
        std::string_view ref = tok[k].substr(0, tok[k].find('/'));
        long long i = 0;
        MARIONETTE_CHECK(io_detail::parse_long(ref, i) && i != 0, "read_obj: ", path, ": line ", lines.line(), ": bad face corner '",
                         tok[k], "'");
        if (i < 0) {
          MARIONETTE_CHECK(-i <= nv, "read_obj: ", path, ": line ", lines.line(), ": relative index ", i, " with only ", nv,
                           " vertices defined so far");
          i = nv + i;
        } else {
          i -= 1;
        }
        poly.push_back(i);
      }
      for (std::size_t k = 1; k + 1 < poly.size(); ++k) {
        f.insert(f.end(), {poly[0], poly[k], poly[k + 1]});
        f_line.push_back(lines.line());
      }
    }
  }
  Mesh m;
  const Eigen::Index nv = Eigen::Index(v.size() / 3);
  m.vertices = Eigen::Map<Points>(v.data(), nv, 3);
  m.faces.resize(Eigen::Index(f.size() / 3), 3);
  for (std::size_t i = 0; i < f.size(); ++i) {
    MARIONETTE_CHECK(f[i] >= 0 && f[i] < nv, "read_obj: ", path, ": line ", f_line[i / 3], ": face refers to vertex ",
                     f[i] + 1, " but the file has ", nv, " vertices");
    m.faces(Eigen::Index(i / 3), Eigen::Index(i % 3)) = int(f[i]);
  }
  return m;
}

// Writes `v` lines (shortest round-trip floats) and 1-based `f` lines, atomically.
inline void write_obj(const std::string& path, const Mesh& m) {
  io_detail::check_finite(m.vertices, "write_obj", path);
  std::string s = "# written by marionette\n";
  char buf[32];
  for (Eigen::Index i = 0; i < m.vertices.rows(); ++i) {
    s += 'v';
    for (int c = 0; c < 3; ++c) {
      s += ' ';
      s.append(buf, std::to_chars(buf, buf + sizeof(buf), m.vertices(i, c)).ptr);
    }
    s += '\n';
  }
  for (Eigen::Index i = 0; i < m.faces.rows(); ++i) {
    for (int k = 0; k < 3; ++k)
      MARIONETTE_CHECK(m.faces(i, k) >= 0 && m.faces(i, k) < m.vertices.rows(), "write_obj: ", path, ": face ", i,
                       " refers to vertex ", m.faces(i, k), " of ", m.vertices.rows());
    s += "f " + std::to_string(m.faces(i, 0) + 1) + ' ' + std::to_string(m.faces(i, 1) + 1) + ' ' +
         std::to_string(m.faces(i, 2) + 1) + '\n';
  }
  write_file_atomic(path, s, "write_obj");
}
inline void write_obj(const std::string& path, const Points& points) { write_obj(path, Mesh{points, Faces()}); }

}  // namespace marionette
