// Point-cloud and mesh formats (io/ply, obj, xyz, anime, sequence): round trips, hand-written files,
// load_sequence dispatch, and malformed input that must throw an Error naming the file and the problem.
#include <marionette/io/sequence.hpp>

#include <filesystem>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;
namespace fs = std::filesystem;

namespace {

constexpr double kSurfaceAreaFractionTol = 0.03;  // sampling a 1:3 area split with 20k samples (about 10 sigma)

Points random_points(int n, std::uint64_t seed) {
  Rng rng(seed);
  Points p(n, 3);
  for (int i = 0; i < n; ++i)
    for (int c = 0; c < 3; ++c) p(i, c) = float(rng.uniform(-2, 2));
  return p;
}

}  // namespace

TEST_CASE("PLY: ascii and binary round trips with colors, faces and edges are exact") {
  TempDir dir("io_ply");
  const Points p = random_points(257, 1);
  PlyWriteOptions o;
  o.colors.resize(p.rows(), 3);
  for (Eigen::Index i = 0; i < p.rows(); ++i) o.colors.row(i) << std::uint8_t(i % 256), std::uint8_t(7), std::uint8_t(255 - i % 256);
  o.faces.resize(2, 3);
  o.faces << 0, 1, 2, 3, 4, 5;
  o.edges.resize(3, 2);
  o.edges << 0, 1, 1, 2, 2, 256;
  for (bool binary : {false, true}) {
    CAPTURE(binary);
    o.binary = binary;
    const std::string f = dir.file(binary ? "b.ply" : "a.ply");
    write_ply(f, p, o);
    const PlyData d = read_ply(f);
    CHECK(d.vertices == p);
    CHECK(d.colors == o.colors);
    CHECK(d.faces == o.faces);
    CHECK(d.edges == o.edges);
    CHECK(read_ply_points(f) == p);
  }
  write_ply(dir.file("plain.ply"), p);  // no extras
  const PlyData d = read_ply(dir.file("plain.ply"));
  CHECK(d.vertices == p);
  CHECK(d.colors.rows() == 0);
  CHECK(d.faces.rows() == 0);
  CHECK(d.edges.rows() == 0);
}

TEST_CASE("PLY: hand-written files: double coordinates, extra properties, quads, big-endian") {
  TempDir dir("io_ply2");
  write_bytes(dir.file("x.ply"),
              "ply\r\nformat ascii 1.0\r\ncomment made by hand\r\nelement vertex 4\r\nproperty double x\r\n"
              "property float nx\r\nproperty double y\r\nproperty double z\r\nproperty uchar alpha\r\n"
              "element face 1\r\nproperty list uchar uint vertex_indices\r\nelement material 2\r\nproperty int id\r\n"
              "end_header\r\n0 9 0 0 255\r\n1 9 0 0 255\r\n1 9 1 0 255\r\n0 9 1 +0.5e0 255\r\n4 0 1 2 3\r\n7\r\n8\r\n");
  const PlyData d = read_ply(dir.file("x.ply"));
  REQUIRE(d.vertices.rows() == 4);
  CHECK(d.vertices(3, 2) == 0.5f);
  CHECK(d.vertices(2, 0) == 1.0f);
  REQUIRE(d.faces.rows() == 2);  // the quad, fan-triangulated
  CHECK(d.faces(1, 0) == 0);
  CHECK(d.faces(1, 2) == 3);

  // binary_big_endian: 2 vertices of float x y z and a short property.
  std::string be = "ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                   "property float z\nproperty short q\nend_header\n";
  auto put_be = [&be](const void* v, int n) {
    const char* c = static_cast<const char*>(v);
    for (int i = n - 1; i >= 0; --i) be += c[i];  // the test host is little-endian (x86)
  };
  const float vals[6] = {1.5f, -2.25f, 3.0f, 4.0f, 5.0f, -6.5f};
  const std::int16_t q = 12;
  for (int i = 0; i < 2; ++i) {
    for (int c = 0; c < 3; ++c) put_be(&vals[i * 3 + c], 4);
    put_be(&q, 2);
  }
  write_bytes(dir.file("be.ply"), be);
  const Points b = read_ply_points(dir.file("be.ply"));
  REQUIRE(b.rows() == 2);
  CHECK(b(0, 1) == -2.25f);
  CHECK(b(1, 2) == -6.5f);
}

TEST_CASE("PLY: malformed files throw errors naming the file and the problem") {
  TempDir dir("io_plybad");
  const std::string missing = dir.file("missing.ply");
  expect_error([&] { read_ply(missing); }, {missing, "no such file"});

  write_bytes(dir.file("nothdr.ply"), "plx\nformat ascii 1.0\nend_header\n");
  expect_error([&] { read_ply(dir.file("nothdr.ply")); }, {dir.file("nothdr.ply"), "wrong header"});

  write_bytes(dir.file("noend.ply"), "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n");
  expect_error([&] { read_ply(dir.file("noend.ply")); }, {dir.file("noend.ply"), "end_header"});

  write_bytes(dir.file("fmt.ply"), "ply\nformat binary_middle_endian 1.0\nend_header\n");
  expect_error([&] { read_ply(dir.file("fmt.ply")); }, {dir.file("fmt.ply"), "unknown format"});

  write_bytes(dir.file("noxyz.ply"), "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n");
  expect_error([&] { read_ply(dir.file("noxyz.ply")); }, {dir.file("noxyz.ply"), "x, y and z"});

  write_bytes(dir.file("empty.ply"), "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n");
  expect_error([&] { read_ply_points(dir.file("empty.ply")); }, {dir.file("empty.ply"), "empty frame"});

  write_bytes(dir.file("nan.ply"), "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 nan 2\n");
  expect_error([&] { read_ply_points(dir.file("nan.ply")); }, {dir.file("nan.ply"), "point 1", "non-finite"});

  write_bytes(dir.file("short.ply"), "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 2\n");
  expect_error([&] { read_ply_points(dir.file("short.ply")); }, {dir.file("short.ply"), "truncated"});

  write_bytes(dir.file("word.ply"), "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 zero 0\n");
  expect_error([&] { read_ply_points(dir.file("word.ply")); }, {dir.file("word.ply"), "'zero' is not a number"});

  // Truncated binary: a valid file cut short, and a huge declared count (must fail before allocating).
  write_ply(dir.file("ok.ply"), random_points(100, 2));
  const std::string full = read_bytes(dir.file("ok.ply"));
  write_bytes(dir.file("cut.ply"), full.substr(0, full.size() - 5));
  expect_error([&] { read_ply(dir.file("cut.ply")); }, {dir.file("cut.ply"), "truncated"});
  write_bytes(dir.file("huge.ply"), "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000000\nproperty float x\n"
                                    "property float y\nproperty float z\nend_header\n0123456789ab");
  expect_error([&] { read_ply(dir.file("huge.ply")); }, {dir.file("huge.ply"), "truncated"});

  // A binary NaN.
  Points bad = random_points(3, 3);
  std::string nanfile = "ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
  const float nanv[3] = {0.0f, std::numeric_limits<float>::quiet_NaN(), 1.0f};
  nanfile.append(reinterpret_cast<const char*>(nanv), sizeof(nanv));
  write_bytes(dir.file("bnan.ply"), nanfile);
  expect_error([&] { read_ply(dir.file("bnan.ply")); }, {dir.file("bnan.ply"), "non-finite"});

  // The writer refuses what the reader would refuse.
  bad(1, 1) = std::numeric_limits<float>::infinity();
  expect_error([&] { write_ply(dir.file("w.ply"), bad); }, {dir.file("w.ply"), "non-finite"});
  PlyWriteOptions o;
  o.edges.resize(1, 2);
  o.edges << 0, 3;
  expect_error([&] { write_ply(dir.file("w.ply"), random_points(3, 4), o); }, {dir.file("w.ply"), "edge 0"});
  CHECK_FALSE(fs::exists(dir.file("w.ply")));
}

TEST_CASE("OBJ: round trip, corner syntaxes, negative indices, quads; errors") {
  TempDir dir("io_obj");
  Mesh m{random_points(6, 5), Faces(2, 3)};
  m.faces << 0, 1, 2, 3, 4, 5;
  write_obj(dir.file("m.obj"), m);
  const Mesh r = read_obj(dir.file("m.obj"));
  CHECK(r.vertices == m.vertices);
  CHECK(r.faces == m.faces);

  write_bytes(dir.file("h.obj"), "# hand made\no thing\nv 0 0 0\nv 1 0 0 1.0\nv 1 1 0 0.5 0.5 0.5\nv 0 1 0\nvn 0 0 1\n"
                                 "vt 0 0\ng g1\nusemtl x\nf 1/1/1 2/1/1 3/1/1 4/1/1\nf -4//1 -2//1 -1//1 # tail comment\nl 1 2\n");
  const Mesh h = read_obj(dir.file("h.obj"));
  REQUIRE(h.vertices.rows() == 4);
  REQUIRE(h.faces.rows() == 3);
  CHECK(h.faces.row(1) == Eigen::RowVector3i(0, 2, 3));
  CHECK(h.faces.row(2) == Eigen::RowVector3i(0, 2, 3));

  write_bytes(dir.file("pts.obj"), "v 1 2 3\nv 4 5 6\n");
  CHECK(read_obj(dir.file("pts.obj")).faces.rows() == 0);

  write_bytes(dir.file("bad1.obj"), "v 1 2\n");
  expect_error([&] { read_obj(dir.file("bad1.obj")); }, {dir.file("bad1.obj"), "line 1", "3 coordinates"});
  write_bytes(dir.file("bad2.obj"), "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n");
  expect_error([&] { read_obj(dir.file("bad2.obj")); }, {dir.file("bad2.obj"), "line 4", "vertex 7"});
  write_bytes(dir.file("bad3.obj"), "v 0 inf 0\n");
  expect_error([&] { read_obj(dir.file("bad3.obj")); }, {dir.file("bad3.obj"), "non-finite"});
  write_bytes(dir.file("bad4.obj"), "v 0 0 0\nf 1 x 1\n");
  expect_error([&] { read_obj(dir.file("bad4.obj")); }, {dir.file("bad4.obj"), "bad face corner"});
}

TEST_CASE("XYZ: round trip, extra columns, comments, commas; errors") {
  TempDir dir("io_xyz");
  const Points p = random_points(50, 6);
  write_xyz(dir.file("p.xyz"), p);
  CHECK(read_xyz(dir.file("p.xyz")) == p);

  write_bytes(dir.file("h.xyz"), "# x y z nx ny nz\n\n1 2 3 0 0 1\n4,5,6\n  7\t8 9 10\n// done\n");
  const Points h = read_xyz(dir.file("h.xyz"));
  REQUIRE(h.rows() == 3);
  CHECK(h(1, 2) == 6.0f);
  CHECK(h(2, 0) == 7.0f);

  write_bytes(dir.file("two.xyz"), "1 2 3\n4 5\n");
  expect_error([&] { read_xyz(dir.file("two.xyz")); }, {dir.file("two.xyz"), "line 2", "at least 3"});
  write_bytes(dir.file("empty.xyz"), "# nothing\n\n");
  expect_error([&] { read_xyz(dir.file("empty.xyz")); }, {dir.file("empty.xyz"), "empty frame"});
  write_bytes(dir.file("nan.xyz"), "1 2 3\nnan 0 0\n");
  expect_error([&] { read_xyz(dir.file("nan.xyz")); }, {dir.file("nan.xyz"), "line 2", "non-finite"});
}

TEST_CASE(".anime: round trip, load_sequence samples the surface, malformed files") {
  TempDir dir("io_anime");
  // A unit square (two triangles) that translates along z and stretches along x.
  AnimeMesh a;
  a.faces.resize(2, 3);
  a.faces << 0, 1, 2, 0, 2, 3;
  for (int k = 0; k < 4; ++k) {
    Points v(4, 3);
    const float sx = 1.0f + 0.5f * float(k), z = 0.25f * float(k);
    v << 0, 0, z, sx, 0, z, sx, 1, z, 0, 1, z;
    a.frames.push_back(v);
  }
  const std::string f = dir.file("sq.anime");
  write_anime(f, a);
  const AnimeMesh r = read_anime(f);
  REQUIRE(r.frames.size() == 4);
  CHECK(r.faces == a.faces);
  for (int k = 0; k < 4; ++k) CHECK(r.frames[std::size_t(k)].isApprox(a.frames[std::size_t(k)]));

  LoadOptions opt;
  opt.mesh_samples = 500;
  const Sequence s = load_sequence(f, opt);
  REQUIRE(s.frames.size() == 4);
  for (int k = 0; k < 4; ++k) {
    const Points& p = s.frames[std::size_t(k)];
    REQUIRE(p.rows() == 500);
    CHECK(p.col(2).minCoeff() == doctest::Approx(0.25 * k));  // on the plane of frame k
    CHECK(p.col(2).maxCoeff() == doctest::Approx(0.25 * k));
    CHECK(p.col(0).maxCoeff() <= 1.0f + 0.5f * float(k));
    CHECK(p.col(1).minCoeff() >= 0.0f);
  }
  CHECK(load_sequence(f, opt).frames[2] == s.frames[2]);  // seeded: the same load twice is identical
  opt.mesh_samples = 0;
  CHECK(load_sequence(f, opt).frames[3].isApprox(a.frames[3]));  // the vertices themselves

  const std::string bytes = read_bytes(f);
  write_bytes(dir.file("cut.anime"), bytes.substr(0, bytes.size() - 4));
  expect_error([&] { read_anime(dir.file("cut.anime")); }, {dir.file("cut.anime"), "truncated"});
  write_bytes(dir.file("long.anime"), bytes + "xxxx");
  expect_error([&] { read_anime(dir.file("long.anime")); }, {dir.file("long.anime"), "trailing bytes"});
  write_bytes(dir.file("tiny.anime"), "abc");
  expect_error([&] { read_anime(dir.file("tiny.anime")); }, {dir.file("tiny.anime"), "truncated"});
  std::string neg = bytes;
  const std::int32_t minus = -3;
  std::memcpy(&neg[4], &minus, 4);
  write_bytes(dir.file("neg.anime"), neg);
  expect_error([&] { read_anime(dir.file("neg.anime")); }, {dir.file("neg.anime"), "wrong header"});
  std::string badface = bytes;
  const std::int32_t nine = 9;
  std::memcpy(&badface[12 + 4 * 12], &nine, 4);  // first face index
  write_bytes(dir.file("face.anime"), badface);
  expect_error([&] { read_anime(dir.file("face.anime")); }, {dir.file("face.anime"), "face 0", "vertex 9"});
}

TEST_CASE("sample_surface: on the surface, area-weighted, seeded") {
  // Two triangles in the z = 0 plane with areas 1 and 3.
  Points v(6, 3);
  v << 0, 0, 0, 1, 0, 0, 0, 2, 0,  // area 1
      10, 0, 0, 13, 0, 0, 10, 2, 0;  // area 3
  Faces f(2, 3);
  f << 0, 1, 2, 3, 4, 5;
  Rng rng(7);
  const int n = 20000;
  const Points p = sample_surface(v, f, n, rng);
  int first = 0;
  for (int i = 0; i < n; ++i) {
    CHECK(p(i, 2) == 0.0f);
    if (p(i, 0) < 5) {
      ++first;
      CHECK(p(i, 0) / 1.0f + p(i, 1) / 2.0f <= 1.0f + 1e-5f);  // inside triangle 0
    }
  }
  CHECK(double(first) / n == doctest::Approx(0.25).epsilon(kSurfaceAreaFractionTol / 0.25));
  Rng a(3), b(3);
  CHECK(sample_surface(v, f, 10, a) == sample_surface(v, f, 10, b));
  Faces degenerate(1, 3);
  degenerate << 0, 0, 1;
  expect_error([&] { sample_surface(v, degenerate, 5, rng); }, {"zero area"});
}

TEST_CASE("corrupted files (random byte edits and truncations) read or throw marionette::Error, never crash") {
  TempDir dir("io_fuzz");
  const Points p = random_points(40, 21);
  PlyWriteOptions o;
  o.faces.resize(2, 3);
  o.faces << 0, 1, 2, 2, 3, 4;
  o.edges.resize(1, 2);
  o.edges << 5, 6;
  write_ply(dir.file("b.ply"), p, o);
  o.binary = false;
  write_ply(dir.file("a.ply"), p, o);
  write_obj(dir.file("m.obj"), Mesh{p, o.faces});
  write_xyz(dir.file("p.xyz"), p);
  AnimeMesh a{{p, p}, o.faces};
  write_anime(dir.file("m.anime"), a);
  Rng rng(99);
  const char* names[] = {"b.ply", "a.ply", "m.obj", "p.xyz", "m.anime"};
  const char junk[] = {'\0', '\n', ' ', '-', '9', 'e', 'x', '\xff', '/'};
  int thrown = 0, read = 0;
  for (const char* name : names) {
    const std::string bytes = read_bytes(dir.file(name));
    for (int trial = 0; trial < 150; ++trial) {
      std::string b = bytes;
      const int edits = 1 + int(rng.below(4));
      for (int e = 0; e < edits; ++e) {
        const std::size_t at = std::size_t(rng.below(b.size()));
        if (rng.below(4) == 0) b.resize(at);  // truncate
        else if (!b.empty()) b[at] = rng.below(2) ? junk[rng.below(sizeof(junk))] : char(rng.below(256));
        if (b.empty()) break;
      }
      const std::string f = dir.file(std::string("fuzz_") + name);
      write_bytes(f, b);
      try {
        const std::string ext = fs::path(name).extension().string();
        if (ext == ".ply") read_ply(f);
        else if (ext == ".obj") read_obj(f);
        else if (ext == ".xyz") read_xyz(f);
        else read_anime(f);
        ++read;
      } catch (const Error& err) {
        ++thrown;
        CHECK(std::string(err.what()).find(f) != std::string::npos);  // names the file
      }
    }
  }
  MESSAGE("corrupted files: ", read, " still read, ", thrown, " rejected with an Error");
  CHECK(thrown > 0);
}

TEST_CASE("load_sequence: folders in natural order, mixed formats, .npy, single files") {
  TempDir dir("io_seq");
  const Points a = random_points(10, 11), b = random_points(20, 12), c = random_points(30, 13);
  write_ply(dir.file("frame_2.ply"), b);
  write_xyz(dir.file("frame_10.xyz"), c);
  write_obj(dir.file("frame_1.obj"), a);  // no faces: read as points
  write_bytes(dir.file("README.txt"), "not a frame\n");
  const Sequence s = load_sequence(dir.path.string());
  REQUIRE(s.frames.size() == 3);
  CHECK(s.frames[0] == a);
  CHECK(s.frames[1] == b);
  CHECK(s.frames[2] == c);
  CHECK(s.source == dir.path.string());
  CHECK(s.frame_time == doctest::Approx(1.0 / 30));
  CHECK(load_sequence(dir.file("frame_2.ply")).frames.size() == 1);

  // An OBJ mesh in a folder is surface-sampled.
  TempDir mdir("io_seqmesh");
  Mesh m{Points(3, 3), Faces(1, 3)};
  m.vertices << 0, 0, 0, 1, 0, 0, 0, 1, 0;
  m.faces << 0, 1, 2;
  write_obj(mdir.file("0.obj"), m);
  write_obj(mdir.file("1.obj"), m);
  LoadOptions opt;
  opt.mesh_samples = 64;
  const Sequence ms = load_sequence(mdir.path.string(), opt);
  REQUIRE(ms.frames.size() == 2);
  CHECK(ms.frames[0].rows() == 64);
  CHECK(ms.frames[0] != ms.frames[1]);  // per-frame seeds

  // .npy (T, N, 6) of doubles: the first three columns are the points.
  Tensor<double> arr({2, 5, 6});
  for (index_t i = 0; i < arr.numel(); ++i) arr[i] = double(i) * 0.5;
  write_npy(dir.file("seq.npy"), arr);
  const Sequence ns = load_sequence(dir.file("seq.npy"));
  REQUIRE(ns.frames.size() == 2);
  REQUIRE(ns.frames[1].rows() == 5);
  CHECK(ns.frames[1](2, 1) == float(arr.at({1, 2, 1})));
  CHECK(ns.frames[0](4, 2) == float(arr.at({0, 4, 2})));
}

TEST_CASE("load_sequence / validate_sequence: malformed input names the file or frame") {
  TempDir dir("io_seqbad");
  const std::string nowhere = dir.file("nowhere");
  expect_error([&] { load_sequence(nowhere); }, {nowhere, "no such file"});
  TempDir empty("io_seqempty");
  write_bytes(empty.file("notes.txt"), "x");
  expect_error([&] { load_sequence(empty.path.string()); }, {empty.path.string(), "no .ply, .obj or .xyz"});
  write_bytes(dir.file("a.csv"), "1 2 3\n");
  expect_error([&] { load_sequence(dir.file("a.csv")); }, {dir.file("a.csv"), "unknown input type"});

  TempDir withbad("io_seqframe");
  write_xyz(withbad.file("f0.xyz"), random_points(5, 1));
  write_bytes(withbad.file("f1.xyz"), "\n");
  expect_error([&] { load_sequence(withbad.path.string()); }, {withbad.file("f1.xyz"), "empty frame"});

  write_npy(dir.file("rank2.npy"), Tensor<float>::zeros({4, 3}));
  expect_error([&] { load_sequence(dir.file("rank2.npy")); }, {dir.file("rank2.npy"), "(T, N, >=3)"});
  write_npy(dir.file("narrow.npy"), Tensor<float>::zeros({4, 3, 2}));
  expect_error([&] { load_sequence(dir.file("narrow.npy")); }, {dir.file("narrow.npy"), "(T, N, >=3)"});
  Tensor<float> nan = Tensor<float>::zeros({2, 3, 3});
  nan.at({1, 2, 0}) = std::numeric_limits<float>::quiet_NaN();
  write_npy(dir.file("nan.npy"), nan);
  expect_error([&] { load_sequence(dir.file("nan.npy")); }, {dir.file("nan.npy"), "frame 1", "point 2", "non-finite"});

  write_xyz(dir.file("one.xyz"), random_points(4, 2));
  const Sequence one = load_sequence(dir.file("one.xyz"));
  validate_sequence(one, 1);
  expect_error([&] { validate_sequence(one, 2); }, {dir.file("one.xyz"), "1 frame(s)", "at least 2"});
  Sequence holes = one;
  holes.frames.push_back(Points(0, 3));
  expect_error([&] { validate_sequence(holes, 2); }, {dir.file("one.xyz"), "frame 1 is empty"});
}
