// marionette/io/xyz.hpp: XYZ point clouds: one point per line, >= 3 whitespace-separated numbers
// (x y z, then anything numeric, e.g. normals or colors, which is ignored). Blank lines and lines
// starting with '#' or '//' are skipped. Commas count as whitespace, so "x, y, z" also reads.
//
//   Points p = read_xyz("frame_000.xyz");   // throws if the file has no points
//   write_xyz("out.xyz", p);
#pragma once
#include "sequence.hpp"

namespace marionette {

inline Points read_xyz(const std::string& path) {
  std::string data = io_detail::read_file(path, "read_xyz");
  std::replace(data.begin(), data.end(), ',', ' ');
  io_detail::LineCursor lines(data);
  std::string_view line;
  std::vector<std::string_view> tok;
  std::vector<float> v;
  while (lines.next(line)) {
    io_detail::split_ws(line, tok);
    if (tok.empty() || tok[0][0] == '#' || tok[0].substr(0, 2) == "//") continue;
    MARIONETTE_CHECK(tok.size() >= 3, "read_xyz: ", path, ": line ", lines.line(), ": ", tok.size(),
                     " column(s), need at least 3 (x y z)");
    for (std::size_t c = 0; c < tok.size(); ++c) {
      double x = 0;
      MARIONETTE_CHECK(io_detail::parse_double(tok[c], x), "read_xyz: ", path, ": line ", lines.line(), ": '", tok[c],
                       "' is not a number");
      if (c >= 3) continue;
      MARIONETTE_CHECK(std::isfinite(x), "read_xyz: ", path, ": line ", lines.line(), ": non-finite coordinate '", tok[c], "'");
      v.push_back(float(x));
    }
  }
  MARIONETTE_CHECK(!v.empty(), "read_xyz: ", path, ": empty frame (no points)");
  return Eigen::Map<Points>(v.data(), Eigen::Index(v.size() / 3), 3);
}

// Writes "x y z" lines with shortest round-trip floats, atomically.
inline void write_xyz(const std::string& path, const Points& points) {
  io_detail::check_finite(points, "write_xyz", path);
  std::string s;
  char buf[32];
  for (Eigen::Index i = 0; i < points.rows(); ++i) {
    for (int c = 0; c < 3; ++c) {
      if (c) s += ' ';
      s.append(buf, std::to_chars(buf, buf + sizeof(buf), points(i, c)).ptr);
    }
    s += '\n';
  }
  write_file_atomic(path, s, "write_xyz");
}

}  // namespace marionette
