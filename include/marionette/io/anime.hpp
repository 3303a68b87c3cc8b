// marionette/io/anime.hpp: DeformingThings4D `.anime` animated meshes (the "Animals" data, spec 1.1).
//
// Layout (little-endian, as the dataset's read_anime.py reads it):
//   int32 nf, nv, nt                 frames, vertices, triangles
//   float32 verts[nv][3]             frame 0
//   int32 faces[nt][3]               0-based
//   float32 offsets[nf-1][nv][3]     frame k >= 1 is verts + offsets[k-1] (offsets from frame 0, not
//                                    from the previous frame)
// The file must be exactly that long: shorter is "truncated", longer is "trailing bytes".
//
// load_anime_sequence (what load_sequence uses) turns the mesh into points the way the authors made the
// Animals arrays (their issue #1: trimesh surface samples of each frame's mesh): mesh_samples uniform
// surface samples per frame, frame k seeded with seed + k. mesh_samples = 0, or a file without faces,
// gives the vertices themselves.
#pragma once
#include "sequence.hpp"

namespace marionette {

struct AnimeMesh {
  std::vector<Points> frames;  // nf frames of (nv, 3) vertices
  Faces faces;                 // (nt, 3), shared by all frames
};

inline AnimeMesh read_anime(const std::string& path) {
  const std::string d = io_detail::read_file(path, "read_anime");
  MARIONETTE_CHECK(d.size() >= 12, "read_anime: ", path, ": truncated: ", d.size(), " bytes, the header alone needs 12");
  const auto* b = reinterpret_cast<const unsigned char*>(d.data());
  const std::int32_t nf = detail::load_le<std::int32_t>(b), nv = detail::load_le<std::int32_t>(b + 4),
                     nt = detail::load_le<std::int32_t>(b + 8);
  MARIONETTE_CHECK(nf >= 1 && nv >= 1 && nt >= 0, "read_anime: ", path, ": wrong header: nf = ", nf, ", nv = ", nv,
                   ", nt = ", nt, " (need nf >= 1, nv >= 1, nt >= 0)");
  const std::uint64_t floats = 3ull * std::uint64_t(nv) * std::uint64_t(nf), ints = 3ull * std::uint64_t(nt);
  const std::uint64_t expect = 12 + 4 * (floats + ints);
  MARIONETTE_CHECK(d.size() >= expect, "read_anime: ", path, ": truncated: ", d.size(), " bytes, but nf = ", nf,
                   ", nv = ", nv, ", nt = ", nt, " need ", expect);
  MARIONETTE_CHECK(d.size() == expect, "read_anime: ", path, ": ", d.size() - expect,
                   " trailing bytes after the data (nf = ", nf, ", nv = ", nv, ", nt = ", nt, " need ", expect,
                   "): not an .anime file, or a corrupt one");
  AnimeMesh m;
  const unsigned char* p = b + 12;
  Points base(nv, 3);
  for (std::int32_t i = 0; i < nv; ++i)
    for (int c = 0; c < 3; ++c, p += 4) base(i, c) = detail::load_le<float>(p);
  m.faces.resize(nt, 3);
  for (std::int32_t i = 0; i < nt; ++i)
    for (int c = 0; c < 3; ++c, p += 4) {
      const std::int32_t v = detail::load_le<std::int32_t>(p);
      MARIONETTE_CHECK(v >= 0 && v < nv, "read_anime: ", path, ": face ", i, " refers to vertex ", v, " of ", nv);
      m.faces(i, c) = v;
    }
  m.frames.resize(std::size_t(nf));
  m.frames[0] = base;
  for (std::int32_t k = 1; k < nf; ++k) {
    Points& f = m.frames[std::size_t(k)];
    f.resize(nv, 3);
    for (std::int32_t i = 0; i < nv; ++i)
      for (int c = 0; c < 3; ++c, p += 4) f(i, c) = base(i, c) + detail::load_le<float>(p);
  }
  for (std::int32_t k = 0; k < nf; ++k)
    io_detail::check_finite(m.frames[std::size_t(k)], "read_anime", path + ", frame " + std::to_string(k));
  return m;
}

// Writes an .anime file (atomically). All frames must have the same vertex count.
inline void write_anime(const std::string& path, const AnimeMesh& m) {
  MARIONETTE_CHECK(!m.frames.empty(), "write_anime: ", path, ": no frames");
  const Eigen::Index nv = m.frames[0].rows();
  MARIONETTE_CHECK(nv > 0, "write_anime: ", path, ": frame 0 has no vertices");
  for (std::size_t k = 0; k < m.frames.size(); ++k) {
    MARIONETTE_CHECK(m.frames[k].rows() == nv, "write_anime: ", path, ": frame ", k, " has ", m.frames[k].rows(),
                     " vertices, frame 0 has ", nv);
    io_detail::check_finite(m.frames[k], "write_anime", path + ", frame " + std::to_string(k));
  }
  for (Eigen::Index i = 0; i < m.faces.rows(); ++i)
    for (int c = 0; c < 3; ++c)
      MARIONETTE_CHECK(m.faces(i, c) >= 0 && m.faces(i, c) < nv, "write_anime: ", path, ": face ", i,
                       " refers to vertex ", m.faces(i, c), " of ", nv);
  std::string s;
  auto put_i = [&s](std::int32_t v) { io_detail::put_le(s, v); };
  auto put_f = [&s](float v) { io_detail::put_le(s, v); };
  put_i(std::int32_t(m.frames.size()));
  put_i(std::int32_t(nv));
  put_i(std::int32_t(m.faces.rows()));
  for (Eigen::Index i = 0; i < nv; ++i)
    for (int c = 0; c < 3; ++c) put_f(m.frames[0](i, c));
  for (Eigen::Index i = 0; i < m.faces.rows(); ++i)
    for (int c = 0; c < 3; ++c) put_i(m.faces(i, c));
  for (std::size_t k = 1; k < m.frames.size(); ++k)
    for (Eigen::Index i = 0; i < nv; ++i)
      for (int c = 0; c < 3; ++c) put_f(m.frames[k](i, c) - m.frames[0](i, c));
  write_file_atomic(path, s, "write_anime");
}

inline Sequence load_anime_sequence(const std::string& path, const LoadOptions& opt) {
  AnimeMesh m = read_anime(path);
  Sequence seq;
  seq.frame_time = opt.frame_time;
  seq.source = path;
  if (m.faces.rows() == 0 || opt.mesh_samples == 0) {
    seq.frames = std::move(m.frames);
    return seq;
  }
  seq.frames.reserve(m.frames.size());
  for (std::size_t k = 0; k < m.frames.size(); ++k) {
    Rng rng(opt.seed + k);
    try {
      seq.frames.push_back(sample_surface(m.frames[k], m.faces, opt.mesh_samples, rng));
    } catch (const Error& e) {
      fail("read_anime: ", path, ", frame ", k, ": ", e.what());
    }
  }
  return seq;
}

}  // namespace marionette
