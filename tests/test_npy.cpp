// tests/test_npy.cpp: io/npy.hpp round trips, hand-made headers of every version, each malformed case
// (the bad bytes are written here), and files written by numpy itself (tests/golden/npy_*.npy, made by
// tools/golden/make_golden.py).
#include <unistd.h>

#include <cstring>
#include <filesystem>
#include <limits>
#include <marionette/io/npy.hpp>

#include "testing.hpp"

namespace {
using namespace marionette;
using mt_test::read_bytes;
using mt_test::write_bytes;
namespace fs = std::filesystem;

// A scratch directory per test process, removed at exit.
struct ScratchDir {
  fs::path dir;
  ScratchDir() {
    dir = fs::temp_directory_path() / ("marionette_test_npy_" + std::to_string(::getpid()));
    fs::create_directories(dir);
  }
  ~ScratchDir() {
    std::error_code ec;
    fs::remove_all(dir, ec);
  }
  std::string file(const std::string& name) const { return (dir / name).string(); }
};
ScratchDir& scratch() {
  static ScratchDir d;
  return d;
}


// A .npy image with the given version and header dict text (padded with spaces and '\n' to 64 bytes).
std::string npy_image(int major, const std::string& dict, const std::string& data) {
  const std::size_t fixed = major == 1 ? 10 : 12;
  std::size_t total = fixed + dict.size() + 1;
  std::string header = dict + std::string((64 - total % 64) % 64, ' ') + "\n";
  std::string out = "\x93NUMPY";
  out += char(major);
  out += char(0);
  for (std::size_t i = 0; i < fixed - 8; ++i) out += char((header.size() >> (8 * i)) & 0xff);
  return out + header + data;
}
template <class V>
std::string raw(const std::vector<V>& v) {
  return std::string(reinterpret_cast<const char*>(v.data()), v.size() * sizeof(V));
}

// The message thrown when reading `bytes` written to a scratch file, checked to name the file and `what`.
void expect_read_error(const std::string& name, const std::string& bytes, const std::string& what) {
  const std::string path = scratch().file(name);
  write_bytes(path, bytes);
  const std::string msg = mt_test::error_message([&] { read_npy(path); });
  INFO("case ", name, ": message: ", msg);
  CHECK(msg.find(path) != std::string::npos);
  CHECK(msg.find(what) != std::string::npos);
}

std::string golden(const std::string& name) { return std::string(MARIONETTE_TEST_DATA) + "/golden/" + name; }

}  // namespace

TEST_CASE_TEMPLATE("npy: float tensors round-trip bit for bit, any rank", T, float, double) {
  Rng rng(7);
  const std::vector<Shape> shapes = {Shape{}, Shape{5}, Shape{2, 3}, Shape{0, 3}, Shape{2, 1, 3, 4, 5},
                                     Shape{1, 2, 1, 3, 2, 2}};
  for (const Shape& s : shapes) {
    CAPTURE(s);
    Tensor<T> t = Tensor<T>::normal(s, rng);
    if (t.numel() > 0) t[0] = std::numeric_limits<T>::denorm_min();
    const std::string path = scratch().file("rt.npy");
    write_npy(path, t);
    NpyArray a = read_npy(path);
    CHECK(a.dtype == (sizeof(T) == 4 ? "<f4" : "<f8"));
    CHECK(a.shape == s.vec());
    Tensor<T> back = a.to_tensor<T>();
    REQUIRE(back.shape() == s);
    CHECK(std::memcmp(back.data(), t.data(), sizeof(T) * std::size_t(t.numel())) == 0);
    // The other float type converts numerically.
    using U = std::conditional_t<std::is_same<T, float>::value, double, float>;
    Tensor<U> conv = read_npy_tensor<U>(path);
    for (index_t i = 0; i < t.numel(); ++i) CHECK(conv[i] == U(t[i]));
  }
}

TEST_CASE("npy: int32 and int64 vectors with a shape round-trip") {
  const std::vector<std::int32_t> i4 = {0, -1, 7, std::numeric_limits<std::int32_t>::min(),
                                        std::numeric_limits<std::int32_t>::max(), 42};
  const std::vector<std::int64_t> i8 = {std::numeric_limits<std::int64_t>::min(), -3, 0, 3,
                                        std::numeric_limits<std::int64_t>::max(), 1ll << 40};
  const std::string p4 = scratch().file("i4.npy"), p8 = scratch().file("i8.npy");
  write_npy(p4, i4, {2, 3});
  write_npy(p8, i8, {3, 1, 2});
  NpyArray a4 = read_npy(p4), a8 = read_npy(p8);
  CHECK(a4.dtype == "<i4");
  CHECK(a8.dtype == "<i8");
  CHECK(a4.shape == std::vector<index_t>{2, 3});
  CHECK(a8.shape == std::vector<index_t>{3, 1, 2});
  CHECK(a4.to_vector<std::int32_t>() == i4);
  CHECK(a8.to_vector<std::int64_t>() == i8);
  Tensor<double> d = a4.to_tensor<double>();
  CHECK(d.shape() == Shape{2, 3});
  CHECK(d[3] == double(std::numeric_limits<std::int32_t>::min()));
  // 0-d and empty
  write_npy(p8, std::vector<std::int64_t>{-9}, {});
  CHECK(read_npy(p8).shape.empty());
  CHECK(read_npy(p8).to_vector<std::int64_t>() == std::vector<std::int64_t>{-9});
  write_npy(p4, std::vector<std::int32_t>{}, {4, 0});
  CHECK(read_npy(p4).numel() == 0);
  // A size mismatch is an error naming the file.
  std::string msg = mt_test::error_message([&] { write_npy(p4, i4, {4, 2}); });
  CHECK(msg.find(p4) != std::string::npos);
  CHECK(msg.find("6 values for shape (4, 2)") != std::string::npos);
}

TEST_CASE("npy: |u1 and |b1 arrays round-trip through NpyArray and convert to numbers") {
  NpyArray u;
  u.dtype = "|u1";
  u.shape = {2, 2};
  u.bytes = {0, 1, 200, 255};
  NpyArray b;
  b.dtype = "|b1";
  b.shape = {3};
  b.bytes = {1, 0, 1};
  const std::string pu = scratch().file("u1.npy"), pb = scratch().file("b1.npy");
  write_npy(pu, u);
  write_npy(pb, b);
  NpyArray u2 = read_npy(pu), b2 = read_npy(pb);
  CHECK(u2.dtype == "|u1");
  CHECK(u2.bytes == u.bytes);
  CHECK(b2.dtype == "|b1");
  CHECK(b2.to_vector<int>() == std::vector<int>{1, 0, 1});
  Tensor<float> uf = u2.to_tensor<float>();
  CHECK(uf[2] == 200.f);
  CHECK(uf[3] == 255.f);
}

TEST_CASE("npy: the writer pads the header to 64 bytes, uses v1.0, and v2.0 when the header needs it") {
  const std::string path = scratch().file("hdr.npy");
  write_npy(path, Tensor<float>::zeros(Shape{3, 4}));
  std::string img = read_bytes(path);
  REQUIRE(img.size() >= 10);
  CHECK(img[6] == 1);
  const std::size_t hlen = std::size_t(std::uint8_t(img[8])) | std::size_t(std::uint8_t(img[9])) << 8;
  CHECK((10 + hlen) % 64 == 0);
  CHECK(img[10 + hlen - 1] == '\n');
  CHECK(img.size() == 10 + hlen + 12 * sizeof(float));
  CHECK(img.find("{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), }") == 10);

  // A header longer than 65535 bytes does not fit v1.0's 16-bit length: numpy then writes 2.0.
  NpyArray big;
  big.dtype = "<f8";
  big.shape.assign(30000, 1);
  big.bytes.assign(8, 0);
  std::memcpy(big.bytes.data(), &mt_test::tol::kGradcheckAtol, 8);
  write_npy(path, big);
  img = read_bytes(path);
  CHECK(img[6] == 2);
  NpyArray back = read_npy(path);
  CHECK(back.shape.size() == 30000);
  CHECK(back.element<double>(0) == mt_test::tol::kGradcheckAtol);
  // More axes than a Tensor holds: reading works, conversion names the limit.
  std::string msg = mt_test::error_message([&] { back.to_tensor<double>(); });
  CHECK(msg.find("exceeds the Tensor maximum rank") != std::string::npos);
}

TEST_CASE("npy: writing is atomic: no temp file is left behind, an existing file is replaced") {
  const std::string path = scratch().file("atomic.npy");
  write_npy(path, Tensor<double>::full(Shape{2}, 1.0));
  write_npy(path, Tensor<double>::full(Shape{3}, 2.0));
  CHECK(read_npy_tensor<double>(path).shape() == Shape{3});
  int entries = 0;
  for (const auto& e : fs::directory_iterator(scratch().dir))
    if (e.path().filename().string().find("atomic.npy") != std::string::npos) ++entries;
  CHECK(entries == 1);
  // A directory that does not exist: the error names the target.
  const std::string bad = scratch().file("no_such_dir/x.npy");
  std::string msg = mt_test::error_message([&] { write_npy(bad, Tensor<float>::zeros(Shape{1})); });
  CHECK(msg.find(bad) != std::string::npos);
  CHECK(msg.find("cannot create temp file") != std::string::npos);
}

TEST_CASE("npy: hand-written v1.0, v2.0 and v3.0 headers in other spellings are read") {
  const std::vector<float> vals = {1.5f, -2.f, 3.25f};
  struct Case {
    int major;
    std::string dict;
  };
  const std::vector<Case> cases = {
      {1, "{'descr': '<f4', 'fortran_order': False, 'shape': (3,), }"},
      {2, "{'shape': (3,), 'fortran_order': False, 'descr': '<f4'}"},                 // order, no trailing comma
      {3, "{\"descr\": \"<f4\", \"fortran_order\": False, \"shape\": (3L,)}"},         // double quotes, py2 long
      {1, "  {  'descr' : '<f4' ,'fortran_order':False,'shape':( 3 , ) , 'extra': (1, [2]) }"},  // spacing, unknown key
  };
  for (const Case& c : cases) {
    CAPTURE(c.dict);
    const std::string path = scratch().file("v" + std::to_string(c.major) + ".npy");
    write_bytes(path, npy_image(c.major, c.dict, raw(vals)));
    NpyArray a = read_npy(path);
    CHECK(a.shape == std::vector<index_t>{3});
    CHECK(a.to_vector<float>() == vals);
  }
  // 0-d: shape ()
  const std::string p0 = scratch().file("scalar.npy");
  write_bytes(p0, npy_image(1, "{'descr': '<f8', 'fortran_order': False, 'shape': (), }", raw(std::vector<double>{4.5})));
  Tensor<double> s = read_npy_tensor<double>(p0);
  CHECK(s.rank() == 0);
  CHECK(s.item() == 4.5);
}

TEST_CASE("npy: every malformed file throws an Error naming the file and the problem") {
  const std::string f4 = raw(std::vector<float>{1, 2, 3, 4, 5, 6});
  const std::string ok_dict = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }";

  SUBCASE("missing file") {
    const std::string path = scratch().file("does_not_exist.npy");
    const std::string msg = mt_test::error_message([&] { read_npy(path); });
    CHECK(msg.find(path) != std::string::npos);
    CHECK(msg.find("cannot open") != std::string::npos);
  }
  SUBCASE("bad magic") {
    expect_read_error("magic.npy", "PK\x03\x04 this is a zip" + f4, "bad magic");
    expect_read_error("empty.npy", "", "bad magic");
    expect_read_error("short.npy", "\x93NUM", "bad magic");
  }
  SUBCASE("truncated prefix and header") {
    const std::string img = npy_image(1, ok_dict, f4);
    expect_read_error("trunc_version.npy", img.substr(0, 7), "truncated header");
    expect_read_error("trunc_len.npy", img.substr(0, 9), "truncated header");
    expect_read_error("trunc_header.npy", img.substr(0, 40), "truncated header");
    const std::string img2 = npy_image(2, ok_dict, f4);
    expect_read_error("trunc_len_v2.npy", img2.substr(0, 11), "truncated header");
  }
  SUBCASE("unsupported version") {
    std::string img = npy_image(1, ok_dict, f4);
    img[6] = 4;
    expect_read_error("v4.npy", img, "unsupported format version 4.0");
  }
  SUBCASE("header dict unparsable") {
    const std::vector<std::pair<std::string, std::string>> bad = {
        {"not a dict", "expected the header dict to start with '{'"},
        {"{'descr': '<f4', 'fortran_order': False, }", "no 'shape' key"},
        {"{'fortran_order': False, 'shape': (2, 3), }", "no 'descr' key"},
        {"{'descr': '<f4', 'shape': (2, 3), }", "no 'fortran_order' key"},
        {"{'descr': '<f4', 'fortran_order': Maybe, 'shape': (2, 3), }", "expected True or False"},
        {"{'descr': '<f4', 'fortran_order': False, 'shape': (2, -3), }", "non-negative integer"},
        {"{'descr': '<f4', 'fortran_order': False, 'shape': [2, 3], }", "a tuple"},
        {"{'descr': '<f4' 'fortran_order': False, 'shape': (2, 3), }", "expected ',' or '}'"},
        {"{'descr': '<f4, 'fortran_order': False, 'shape': (2, 3), }", "header dict unparsable"},
        {"{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3)", "header dict unparsable"},
    };
    int i = 0;
    for (const auto& [dict, what] : bad) expect_read_error("dict" + std::to_string(i++) + ".npy", npy_image(1, dict, f4), what);
  }
  SUBCASE("unsupported dtypes") {
    for (const std::string d : {"<f2", "<c8", "|O", "<U3", "<u4", "|i1", "x"}) {
      const std::string dict = "{'descr': '" + d + "', 'fortran_order': False, 'shape': (2, 3), }";
      expect_read_error("dtype.npy", npy_image(1, dict, f4 + f4 + f4), "unsupported dtype '" + d + "'");
    }
    expect_read_error("structured.npy",
                      npy_image(1, "{'descr': [('a', '<f4')], 'fortran_order': False, 'shape': (2,), }", f4),
                      "structured dtypes");
  }
  SUBCASE("big-endian") {
    for (const std::string d : {">f4", ">f8", ">i4", ">i8"}) {
      const std::string dict = "{'descr': '" + d + "', 'fortran_order': False, 'shape': (2, 3), }";
      expect_read_error("be.npy", npy_image(1, dict, f4 + f4), "big-endian dtype '" + d + "'");
    }
  }
  SUBCASE("fortran order") {
    expect_read_error("fortran.npy",
                      npy_image(1, "{'descr': '<f4', 'fortran_order': True, 'shape': (2, 3), }", f4),
                      "fortran_order True is not supported");
  }
  SUBCASE("data shorter than the shape needs") {
    expect_read_error("short_data.npy", npy_image(1, ok_dict, f4.substr(0, 23)),
                      "data too short: shape (2, 3) of <f4 needs 24 bytes but the file has 23");
    expect_read_error("no_data.npy",
                      npy_image(3, "{'descr': '<i8', 'fortran_order': False, 'shape': (), }", ""),
                      "data too short: shape () of <i8 needs 8 bytes but the file has 0");
  }
}

TEST_CASE("npy: files written by numpy (tests/golden/npy_*.npy) are read correctly") {
  // Made by tools/golden/make_golden.py: np.save of the arrays below.
  SUBCASE("float32 (2, 3, 4): arange(24) * 0.5 - 3") {
    NpyArray a = read_npy(golden("npy_f4_2x3x4.npy"));
    CHECK(a.dtype == "<f4");
    CHECK(a.shape == std::vector<index_t>{2, 3, 4});
    Tensor<float> t = a.to_tensor<float>();
    for (index_t i = 0; i < 24; ++i) CHECK(t[i] == float(i) * 0.5f - 3.f);
    CHECK(t.at({1, 2, 3}) == 23 * 0.5f - 3.f);
  }
  SUBCASE("float64 (5,): linspace(-1, 1, 5)") {
    Tensor<double> t = read_npy_tensor<double>(golden("npy_f8_5.npy"));
    CHECK(t.shape() == Shape{5});
    for (index_t i = 0; i < 5; ++i) CHECK(t[i] == -1.0 + 0.5 * double(i));
  }
  SUBCASE("int64 0-d: -7; int32 (2, 2): [[1, -2], [2147483647, -2147483648]]") {
    NpyArray s = read_npy(golden("npy_i8_scalar.npy"));
    CHECK(s.shape.empty());
    CHECK(s.to_vector<std::int64_t>() == std::vector<std::int64_t>{-7});
    NpyArray m = read_npy(golden("npy_i4_2x2.npy"));
    CHECK(m.to_vector<std::int32_t>() == std::vector<std::int32_t>{1, -2, 2147483647, -2147483647 - 1});
  }
  SUBCASE("bool (2, 3) and uint8 (4,)") {
    NpyArray b = read_npy(golden("npy_b1_2x3.npy"));
    CHECK(b.dtype == "|b1");
    CHECK(b.to_vector<int>() == std::vector<int>{1, 0, 0, 1, 1, 0});
    NpyArray u = read_npy(golden("npy_u1_4.npy"));
    CHECK(u.dtype == "|u1");
    CHECK(u.to_vector<int>() == std::vector<int>{0, 1, 128, 255});
  }
  SUBCASE("numpy's own Fortran-order and big-endian files are rejected by name") {
    const std::string pf = golden("npy_f8_fortran_2x3.npy"), pb = golden("npy_f4_bigendian_3.npy");
    std::string msg = mt_test::error_message([&] { read_npy(pf); });
    CHECK(msg.find(pf) != std::string::npos);
    CHECK(msg.find("fortran_order True") != std::string::npos);
    msg = mt_test::error_message([&] { read_npy(pb); });
    CHECK(msg.find(pb) != std::string::npos);
    CHECK(msg.find("big-endian dtype '>f4'") != std::string::npos);
  }
}
