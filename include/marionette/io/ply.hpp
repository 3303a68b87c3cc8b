// marionette/io/ply.hpp: PLY (Stanford polygon format) reader and writer.
//
// Reads ascii, binary_little_endian and binary_big_endian files with any elements and properties:
// vertex x/y/z (any scalar type; read as float), optional vertex red/green/blue (uchar), face
// vertex_indices / vertex_index lists (fan-triangulated), edge vertex1/vertex2. Every other element and
// property is skipped. Writes ascii or binary_little_endian with float x/y/z, optional uchar colors,
// faces, and `edge` elements (vertex1, vertex2), which MeshLab, CloudCompare and Blender show as
// line segments: the way a skeleton's bones are drawn next to the points.
//
//   PlyData d = read_ply("scan.ply");        // d.vertices (N,3), d.colors, d.faces, d.edges
//   Points p = read_ply_points("f0.ply");    // vertices only; throws if there are none
//   PlyWriteOptions o; o.edges = bones; write_ply("skel.ply", joints, o);
#pragma once
#include "sequence.hpp"

namespace marionette {

using Colors = Eigen::Matrix<std::uint8_t, Eigen::Dynamic, 3, Eigen::RowMajor>;
using Edges = Eigen::Matrix<int, Eigen::Dynamic, 2, Eigen::RowMajor>;

struct PlyData {
  Points vertices;  // (N, 3)
  Colors colors;    // (N, 3) when the vertices have red/green/blue, else empty
  Faces faces;      // triangles (polygons fan-triangulated)
  Edges edges;      // (E, 2) vertex index pairs
};

namespace ply_detail {

enum class Type { Int8, UInt8, Int16, UInt16, Int32, UInt32, Float32, Float64 };

inline bool parse_type(const std::string_view s, Type& t) {
  if (s == "char" || s == "int8") t = Type::Int8;
  else if (s == "uchar" || s == "uint8") t = Type::UInt8;
  else if (s == "short" || s == "int16") t = Type::Int16;
  else if (s == "ushort" || s == "uint16") t = Type::UInt16;
  else if (s == "int" || s == "int32") t = Type::Int32;
  else if (s == "uint" || s == "uint32") t = Type::UInt32;
  else if (s == "float" || s == "float32") t = Type::Float32;
  else if (s == "double" || s == "float64") t = Type::Float64;
  else return false;
  return true;
}
inline std::size_t type_size(Type t) {
  switch (t) {
    case Type::Int8: case Type::UInt8: return 1;
    case Type::Int16: case Type::UInt16: return 2;
    case Type::Int32: case Type::UInt32: case Type::Float32: return 4;
    case Type::Float64: return 8;
  }
  return 0;
}

struct Property {
  std::string name;
  Type type = Type::Float32;
  bool is_list = false;
  Type count_type = Type::UInt8;
};
struct Element {
  std::string name;
  long long count = 0;
  std::vector<Property> props;
};

enum class Format { Ascii, BinaryLE, BinaryBE };

// Reads scalar values one after the other from the body, whichever the encoding.
class BodyReader {
 public:
  BodyReader(const std::string& data, std::size_t pos, Format fmt, const std::string& path)
      : d_(data), pos_(pos), fmt_(fmt), path_(path) {}

  double read(Type t, const char* elem, long long item) {
    if (fmt_ == Format::Ascii) return read_ascii(elem, item);
    const std::size_t n = type_size(t);
    MARIONETTE_CHECK(pos_ + n <= d_.size(), "read_ply: ", path_, ": truncated binary data in element '", elem,
                     "' item ", item, " (file ends at byte ", d_.size(), ")");
    unsigned char b[8];
    std::memcpy(b, d_.data() + pos_, n);
    pos_ += n;
    if ((fmt_ == Format::BinaryBE) == detail::host_is_little_endian()) std::reverse(b, b + n);
    switch (t) {
      case Type::Int8: { std::int8_t v; std::memcpy(&v, b, 1); return v; }
      case Type::UInt8: return b[0];
      case Type::Int16: { std::int16_t v; std::memcpy(&v, b, 2); return v; }
      case Type::UInt16: { std::uint16_t v; std::memcpy(&v, b, 2); return v; }
      case Type::Int32: { std::int32_t v; std::memcpy(&v, b, 4); return v; }
      case Type::UInt32: { std::uint32_t v; std::memcpy(&v, b, 4); return v; }
      case Type::Float32: { float v; std::memcpy(&v, b, 4); return v; }
      case Type::Float64: { double v; std::memcpy(&v, b, 8); return v; }
    }
    return 0;
  }
  std::size_t remaining() const { return d_.size() - pos_; }

 private:
  double read_ascii(const char* elem, long long item) {
    while (pos_ < d_.size() && io_detail::is_space(d_[pos_])) ++pos_;
    MARIONETTE_CHECK(pos_ < d_.size(), "read_ply: ", path_, ": truncated ascii data in element '", elem, "' item ",
                     item, " (the file ends early)");
    const std::size_t b = pos_;
    while (pos_ < d_.size() && !io_detail::is_space(d_[pos_])) ++pos_;
    double v = 0;
    const std::string_view tok(d_.data() + b, pos_ - b);
    MARIONETTE_CHECK(io_detail::parse_double(tok, v), "read_ply: ", path_, ": '", tok,
                     "' is not a number (element '", elem, "' item ", item, ")");
    return v;
  }
  const std::string& d_;
  std::size_t pos_;
  Format fmt_;
  const std::string& path_;
};

// Parses the header; returns the body's start offset.
inline std::size_t parse_header(const std::string& data, const std::string& path, Format& fmt,
                                std::vector<Element>& elements) {
  io_detail::LineCursor lines(data);
  std::string_view line;
  std::vector<std::string_view> tok;
  MARIONETTE_CHECK(lines.next(line) && line == "ply", "read_ply: ", path, ": wrong header: not a PLY file (the first line must be 'ply')");
  bool have_format = false;
  for (;;) {
    MARIONETTE_CHECK(lines.next(line), "read_ply: ", path, ": wrong header: no 'end_header' line");
    io_detail::split_ws(line, tok);
    if (tok.empty()) continue;
    const std::string_view kw = tok[0];
    if (kw == "end_header") break;
    if (kw == "comment" || kw == "obj_info") continue;
    if (kw == "format") {
      MARIONETTE_CHECK(tok.size() >= 2, "read_ply: ", path, ": wrong header: 'format' line without a format (line ", lines.line(), ")");
      if (tok[1] == "ascii") fmt = Format::Ascii;
      else if (tok[1] == "binary_little_endian") fmt = Format::BinaryLE;
      else if (tok[1] == "binary_big_endian") fmt = Format::BinaryBE;
      else fail("read_ply: ", path, ": wrong header: unknown format '", tok[1], "'");
      have_format = true;
    } else if (kw == "element") {
      long long n = -1;
      MARIONETTE_CHECK(tok.size() == 3 && io_detail::parse_long(tok[2], n) && n >= 0, "read_ply: ", path,
                       ": wrong header: bad element line '", line, "' (line ", lines.line(), ")");
      elements.push_back(Element{std::string(tok[1]), n, {}});
    } else if (kw == "property") {
      MARIONETTE_CHECK(!elements.empty(), "read_ply: ", path, ": wrong header: property before any element (line ", lines.line(), ")");
      Property p;
      bool ok;
      if (tok.size() == 5 && tok[1] == "list") {
        p.is_list = true;
        ok = parse_type(tok[2], p.count_type) && parse_type(tok[3], p.type);
        ok = ok && p.count_type != Type::Float32 && p.count_type != Type::Float64;
        p.name = std::string(tok[4]);
      } else {
        ok = tok.size() == 3 && parse_type(tok[1], p.type);
        if (ok) p.name = std::string(tok[2]);
      }
      MARIONETTE_CHECK(ok, "read_ply: ", path, ": wrong header: bad property line '", line, "' (line ", lines.line(), ")");
      elements.back().props.push_back(p);
    } else {
      fail("read_ply: ", path, ": wrong header: unknown keyword '", kw, "' (line ", lines.line(), ")");
    }
  }
  MARIONETTE_CHECK(have_format, "read_ply: ", path, ": wrong header: no 'format' line");
  return lines.pos();
}

inline int find_prop(const Element& e, const char* name) {
  for (std::size_t i = 0; i < e.props.size(); ++i)
    if (e.props[i].name == name) return int(i);
  return -1;
}

inline PlyData parse_ply(const std::string& data, const std::string& path, bool want_topology) {
  Format fmt = Format::Ascii;
  std::vector<Element> elements;
  const std::size_t body = parse_header(data, path, fmt, elements);
  BodyReader in(data, body, fmt, path);
  PlyData out;
  bool have_vertex = false;
  for (const Element& e : elements) {
    // A cheap lower bound on the bytes the element needs, checked before anything is allocated, so a
    // corrupt count fails with a message instead of a huge allocation or a long loop.
    std::size_t min_bytes = 0;
    for (const Property& p : e.props) min_bytes += fmt == Format::Ascii ? 2 : type_size(p.is_list ? p.count_type : p.type);
    if (min_bytes > 0)
      MARIONETTE_CHECK(static_cast<unsigned long long>(e.count) <= (in.remaining() + 1) / min_bytes, "read_ply: ", path,
                       ": truncated: element '", e.name, "' declares ", e.count, " items but only ", in.remaining(),
                       " bytes of data remain");
    else
      continue;  // an element without properties has no data
    const bool is_vertex = e.name == "vertex", is_face = e.name == "face" && want_topology,
               is_edge = e.name == "edge" && want_topology;
    int ix = -1, iy = -1, iz = -1, ir = -1, ig = -1, ib = -1, iface = -1, iv1 = -1, iv2 = -1;
    std::vector<int> face_tris;
    if (is_vertex) {
      MARIONETTE_CHECK(!have_vertex, "read_ply: ", path, ": two 'vertex' elements");
      have_vertex = true;
      ix = find_prop(e, "x"), iy = find_prop(e, "y"), iz = find_prop(e, "z");
      MARIONETTE_CHECK(ix >= 0 && iy >= 0 && iz >= 0, "read_ply: ", path, ": the vertex element has no x, y and z properties");
      MARIONETTE_CHECK(!e.props[ix].is_list && !e.props[iy].is_list && !e.props[iz].is_list, "read_ply: ", path,
                       ": vertex x/y/z must be scalar properties");
      ir = find_prop(e, "red"), ig = find_prop(e, "green"), ib = find_prop(e, "blue");
      out.vertices.resize(e.count, 3);
      if (ir >= 0 && ig >= 0 && ib >= 0) out.colors.resize(e.count, 3);
    }
    if (is_face) {
      iface = find_prop(e, "vertex_indices");
      if (iface < 0) iface = find_prop(e, "vertex_index");
    }
    if (is_edge) {
      iv1 = find_prop(e, "vertex1"), iv2 = find_prop(e, "vertex2");
      if (iv1 >= 0 && iv2 >= 0) out.edges.resize(e.count, 2);
    }
    std::vector<double> list;
    for (long long item = 0; item < e.count; ++item) {
      for (std::size_t pi = 0; pi < e.props.size(); ++pi) {
        const Property& p = e.props[pi];
        if (!p.is_list) {
          const double v = in.read(p.type, e.name.c_str(), item);
          if (is_vertex) {
            if (int(pi) == ix) out.vertices(item, 0) = float(v);
            else if (int(pi) == iy) out.vertices(item, 1) = float(v);
            else if (int(pi) == iz) out.vertices(item, 2) = float(v);
            else if (out.colors.rows() && (int(pi) == ir || int(pi) == ig || int(pi) == ib))
              out.colors(item, int(pi) == ir ? 0 : int(pi) == ig ? 1 : 2) = std::uint8_t(std::clamp(v, 0.0, 255.0));
          } else if (out.edges.rows() && (int(pi) == iv1 || int(pi) == iv2)) {
            MARIONETTE_CHECK(v >= 0 && v < double(out.vertices.rows()), "read_ply: ", path, ": edge ", item,
                             " refers to vertex ", v, " of ", out.vertices.rows());
            out.edges(item, int(pi) == iv1 ? 0 : 1) = int(v);
          }
          continue;
        }
        const double n = in.read(p.count_type, e.name.c_str(), item);
        MARIONETTE_CHECK(n >= 0 && std::floor(n) == n, "read_ply: ", path, ": bad list length ", n,
                         " in element '", e.name, "' item ", item);
        MARIONETTE_CHECK((fmt == Format::Ascii ? 2.0 : double(type_size(p.type))) * n <= double(in.remaining()) + 1,
                         "read_ply: ", path, ": truncated: list of ", n, " in element '", e.name, "' item ", item,
                         " runs past the end of the file");
        list.resize(std::size_t(n));
        for (double& v : list) v = in.read(p.type, e.name.c_str(), item);
        if (int(pi) != iface) continue;
        for (std::size_t k = 0; k < list.size(); ++k)
          MARIONETTE_CHECK(list[k] >= 0 && list[k] < double(out.vertices.rows()), "read_ply: ", path, ": face ", item,
                           " refers to vertex ", list[k], " of ", out.vertices.rows());
        for (std::size_t k = 1; k + 1 < list.size(); ++k) {  // fan; faces with < 3 corners add nothing
          face_tris.push_back(int(list[0]));
          face_tris.push_back(int(list[k]));
          face_tris.push_back(int(list[k + 1]));
        }
      }
    }
    if (is_face && !face_tris.empty()) out.faces = Eigen::Map<Faces>(face_tris.data(), Eigen::Index(face_tris.size() / 3), 3);
  }
  MARIONETTE_CHECK(have_vertex, "read_ply: ", path, ": no 'vertex' element");
  io_detail::check_finite(out.vertices, "read_ply", path);
  return out;
}

// Shortest text that reads back as the same float.
inline void put_float(std::string& s, float v) {
  char buf[32];
  const auto r = std::to_chars(buf, buf + sizeof(buf), v);
  s.append(buf, r.ptr);
}

}  // namespace ply_detail

inline PlyData read_ply(const std::string& path) {
  return ply_detail::parse_ply(io_detail::read_file(path, "read_ply"), path, true);
}

inline Points read_ply_points(const std::string& path) {
  PlyData d = ply_detail::parse_ply(io_detail::read_file(path, "read_ply"), path, false);
  MARIONETTE_CHECK(d.vertices.rows() > 0, "read_ply: ", path, ": empty frame (the vertex element has no points)");
  return std::move(d.vertices);
}

struct PlyWriteOptions {
  bool binary = true;  // binary_little_endian; false = ascii
  Colors colors;       // empty, or one row per vertex
  Faces faces;         // optional triangles
  Edges edges;         // optional line segments (vertex1, vertex2), e.g. skeleton bones
};

// Writes atomically (temp file + rename). Throws on non-finite vertices or out-of-range indices.
inline void write_ply(const std::string& path, const Points& vertices, const PlyWriteOptions& opt = {}) {
  const Eigen::Index n = vertices.rows();
  io_detail::check_finite(vertices, "write_ply", path);
  MARIONETTE_CHECK(opt.colors.rows() == 0 || opt.colors.rows() == n, "write_ply: ", path, ": ", opt.colors.rows(),
                   " colors for ", n, " vertices");
  for (Eigen::Index i = 0; i < opt.faces.rows(); ++i)
    for (int k = 0; k < 3; ++k)
      MARIONETTE_CHECK(opt.faces(i, k) >= 0 && opt.faces(i, k) < n, "write_ply: ", path, ": face ", i,
                       " refers to vertex ", opt.faces(i, k), " of ", n);
  for (Eigen::Index i = 0; i < opt.edges.rows(); ++i)
    for (int k = 0; k < 2; ++k)
      MARIONETTE_CHECK(opt.edges(i, k) >= 0 && opt.edges(i, k) < n, "write_ply: ", path, ": edge ", i,
                       " refers to vertex ", opt.edges(i, k), " of ", n);
  const bool rgb = opt.colors.rows() > 0;
  std::string s = "ply\nformat ";
  s += opt.binary ? "binary_little_endian 1.0\n" : "ascii 1.0\n";
  s += "comment written by marionette\n";
  s += "element vertex " + std::to_string(n) + "\nproperty float x\nproperty float y\nproperty float z\n";
  if (rgb) s += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
  if (opt.faces.rows()) s += "element face " + std::to_string(opt.faces.rows()) + "\nproperty list uchar int vertex_indices\n";
  if (opt.edges.rows()) s += "element edge " + std::to_string(opt.edges.rows()) + "\nproperty int vertex1\nproperty int vertex2\n";
  s += "end_header\n";
  using ply_detail::put_float;
  using io_detail::put_le;
  for (Eigen::Index i = 0; i < n; ++i) {
    if (opt.binary) {
      for (int c = 0; c < 3; ++c) put_le<float>(s, vertices(i, c));
      if (rgb)
        for (int c = 0; c < 3; ++c) put_le<std::uint8_t>(s, opt.colors(i, c));
    } else {
      for (int c = 0; c < 3; ++c) {
        if (c) s += ' ';
        put_float(s, vertices(i, c));
      }
      if (rgb)
        for (int c = 0; c < 3; ++c) s += ' ' + std::to_string(int(opt.colors(i, c)));
      s += '\n';
    }
  }
  for (Eigen::Index i = 0; i < opt.faces.rows(); ++i) {
    if (opt.binary) {
      put_le<std::uint8_t>(s, 3);
      for (int k = 0; k < 3; ++k) put_le<std::int32_t>(s, opt.faces(i, k));
    } else {
      s += "3 " + std::to_string(opt.faces(i, 0)) + ' ' + std::to_string(opt.faces(i, 1)) + ' ' +
           std::to_string(opt.faces(i, 2)) + '\n';
    }
  }
  for (Eigen::Index i = 0; i < opt.edges.rows(); ++i) {
    if (opt.binary) {
      put_le<std::int32_t>(s, opt.edges(i, 0));
      put_le<std::int32_t>(s, opt.edges(i, 1));
    } else {
      s += std::to_string(opt.edges(i, 0)) + ' ' + std::to_string(opt.edges(i, 1)) + '\n';
    }
  }
  write_file_atomic(path, s, "write_ply");
}

}  // namespace marionette
