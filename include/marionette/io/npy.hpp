// marionette/io/npy.hpp: read and write NumPy .npy files (format versions 1.0, 2.0 and 3.0).
//
// The format (numpy/lib/format.py, NEP 1): the magic "\x93NUMPY", a major and a minor version byte, the
// header length (uint16 LE in 1.0, uint32 LE in 2.0 and 3.0), then the header: a Python dict literal
//   {'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }
// padded with spaces and ended by '\n' so that the data starts on a 64-byte boundary; then the raw data.
// Version 3.0 only allows the header to be UTF-8; we read all three the same way.
//
// Supported here: dtypes <f4 <f8 <i4 <i8 |u1 |b1 in C order, any rank including 0-d (shape ()).
// Rejected with a marionette::Error naming the file and the problem: a missing file, a bad magic, a
// truncated prefix or header, an unparsable header dict, fortran_order True, an unsupported dtype, a
// big-endian dtype, and data shorter than the shape needs.
//
//   NpyArray a = read_npy("x.npy");             // shape, dtype and raw bytes, any supported dtype
//   Tensor<float> t = a.to_tensor<float>();     // numeric conversion from any supported dtype
//   auto d = read_npy_tensor<double>("x.npy");  // the same in one call
//   write_npy("out.npy", t);                    // <f4; written to a temp file, then renamed
//   write_npy("idx.npy", std::vector<std::int64_t>{...}, {n, 2});
#pragma once
#include <cerrno>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iterator>
#include <limits>
#include <string>
#include <type_traits>
#include <vector>

#include "../core/error.hpp"
#include "../core/tensor.hpp"
#include "atomic_file.hpp"

namespace marionette {

namespace detail {

inline bool host_is_little_endian() {
  const std::uint16_t one = 1;
  unsigned char c;
  std::memcpy(&c, &one, 1);
  return c == 1;
}

// Copies n bytes of a little-endian value into a host value of the same size.
template <class V>
V load_le(const unsigned char* p) {
  V v;
  if (host_is_little_endian()) {
    std::memcpy(&v, p, sizeof(V));
  } else {
    unsigned char tmp[sizeof(V)];
    for (std::size_t i = 0; i < sizeof(V); ++i) tmp[i] = p[sizeof(V) - 1 - i];
    std::memcpy(&v, tmp, sizeof(V));
  }
  return v;
}

inline std::size_t npy_item_size(const std::string& dtype) {
  if (dtype == "<f4" || dtype == "<i4") return 4;
  if (dtype == "<f8" || dtype == "<i8") return 8;
  if (dtype == "|u1" || dtype == "|b1") return 1;
  return 0;
}

}  // namespace detail

// One .npy file's contents: the header fields and the raw little-endian element bytes (C order).
struct NpyArray {
  std::string path;                // where it was read from (for messages); may be empty
  std::string dtype;               // normalised descr: "<f4", "<f8", "<i4", "<i8", "|u1" or "|b1"
  std::vector<index_t> shape;      // empty for a 0-d array
  std::vector<unsigned char> bytes;  // numel() * item_size() bytes

  index_t numel() const {
    index_t n = 1;
    for (index_t d : shape) n *= d;
    return n;
  }
  // Bytes per element of `dtype`.
  std::size_t item_size() const;
  // Element i converted to T (any supported dtype; |b1 gives 0 or 1).
  template <class T>
  T element(index_t i) const;
  // All elements converted to T, in C order.
  template <class T>
  std::vector<T> to_vector() const {
    static_assert(std::is_arithmetic<T>::value, "NpyArray::to_vector: T must be arithmetic");
    std::vector<T> v(static_cast<std::size_t>(numel()));
    for (index_t i = 0; i < numel(); ++i) v[std::size_t(i)] = element<T>(i);
    return v;
  }
  // A Tensor<T> of the same shape (rank <= kMaxRank), values converted from the stored dtype.
  template <class T>
  Tensor<T> to_tensor() const {
    MARIONETTE_CHECK(int(shape.size()) <= kMaxRank, "npy: ", path, ": rank ", shape.size(),
                     " exceeds the Tensor maximum rank ", kMaxRank);
    Tensor<T> t{Shape(shape)};
    T* d = t.data();
    if (dtype == detail_native_dtype<T>() && detail::host_is_little_endian()) {
      if (!bytes.empty()) std::memcpy(d, bytes.data(), bytes.size());
    } else {
      for (index_t i = 0, n = numel(); i < n; ++i) d[i] = element<T>(i);
    }
    return t;
  }

  // The descr string of a C++ type, or "" if T has none here.
  template <class T>
  static const char* detail_native_dtype() {
    if (std::is_same<T, float>::value) return "<f4";
    if (std::is_same<T, double>::value) return "<f8";
    if (std::is_same<T, std::int32_t>::value) return "<i4";
    if (std::is_same<T, std::int64_t>::value) return "<i8";
    if (std::is_same<T, std::uint8_t>::value) return "|u1";
    return "";
  }
};

namespace detail {

// A tiny reader for the header's Python literal: {'key': value, ...} where a value is a string, True,
// False or a tuple of non-negative integers. Keys in any order, single or double quotes, a trailing comma.
class NpyHeaderParser {
 public:
  NpyHeaderParser(const std::string& text, const std::string& path) : s_(text), path_(path) {}

  void parse(std::string& descr, bool& fortran, std::vector<index_t>& shape) {
    bool have_descr = false, have_fortran = false, have_shape = false;
    skip_ws();
    expect('{', "the header dict to start with '{'");
    for (;;) {
      skip_ws();
      if (peek() == '}') {
        ++i_;
        break;
      }
      const std::string key = parse_string("a quoted key");
      skip_ws();
      expect(':', "':' after key '" + key + "'");
      skip_ws();
      if (key == "descr") {
        if (peek() == '[')
          fail("read_npy: ", path_, ": unsupported dtype: structured dtypes (descr is a list) are not supported",
               " (supported: <f4 <f8 <i4 <i8 |u1 |b1)");
        descr = parse_string("a quoted dtype string for 'descr'");
        have_descr = true;
      } else if (key == "fortran_order") {
        fortran = parse_bool();
        have_fortran = true;
      } else if (key == "shape") {
        shape = parse_tuple();
        have_shape = true;
      } else {
        skip_value();  // unknown keys are tolerated (numpy itself never writes any)
      }
      skip_ws();
      if (peek() == ',') {
        ++i_;
        continue;
      }
      skip_ws();
      if (peek() == '}') {
        ++i_;
        break;
      }
      bad("expected ',' or '}' after the value of '" + key + "'");
    }
    if (!have_descr) bad("the header dict has no 'descr' key");
    if (!have_fortran) bad("the header dict has no 'fortran_order' key");
    if (!have_shape) bad("the header dict has no 'shape' key");
  }

 private:
  [[noreturn]] void bad(const std::string& what) const {
    fail("read_npy: ", path_, ": header dict unparsable: ", what, " (at offset ", i_, " of header \"", printable(),
         "\")");
  }
  std::string printable() const {
    std::string o;
    for (char c : s_.substr(0, 200)) o += (c >= 32 && c < 127) ? c : '?';
    while (!o.empty() && (o.back() == ' ' || o.back() == '?')) o.pop_back();  // the padding
    return o;
  }
  char peek() const { return i_ < s_.size() ? s_[i_] : '\0'; }
  void skip_ws() {
    while (i_ < s_.size() && (s_[i_] == ' ' || s_[i_] == '\t' || s_[i_] == '\n' || s_[i_] == '\r')) ++i_;
  }
  void expect(char c, const std::string& what) {
    if (peek() != c) bad("expected " + what);
    ++i_;
  }
  std::string parse_string(const std::string& what) {
    char q = peek();
    if (q != '\'' && q != '"') bad("expected " + what);
    ++i_;
    std::string out;
    while (i_ < s_.size() && s_[i_] != q) out += s_[i_++];
    if (i_ >= s_.size()) bad("unterminated string");
    ++i_;
    return out;
  }
  bool parse_bool() {
    if (s_.compare(i_, 4, "True") == 0) {
      i_ += 4;
      return true;
    }
    if (s_.compare(i_, 5, "False") == 0) {
      i_ += 5;
      return false;
    }
    bad("expected True or False for 'fortran_order'");
  }
  std::vector<index_t> parse_tuple() {
    std::vector<index_t> dims;
    expect('(', "a tuple '(...)' for 'shape'");
    for (;;) {
      skip_ws();
      if (peek() == ')') {
        ++i_;
        break;
      }
      if (!(peek() >= '0' && peek() <= '9')) bad("expected a non-negative integer in 'shape'");
      index_t v = 0;
      while (peek() >= '0' && peek() <= '9') {
        if (v > (std::numeric_limits<index_t>::max() - 9) / 10) bad("dimension too large in 'shape'");
        v = v * 10 + (s_[i_++] - '0');
      }
      if (peek() == 'L') ++i_;  // Python 2 long literals, e.g. (3L,)
      dims.push_back(v);
      skip_ws();
      if (peek() == ',') {
        ++i_;
        continue;
      }
      skip_ws();
      if (peek() == ')') {
        ++i_;
        break;
      }
      bad("expected ',' or ')' in 'shape'");
    }
    return dims;
  }
  // Skips one value of an unknown key: a string, or anything up to the next top-level ',' or '}'.
  void skip_value() {
    if (peek() == '\'' || peek() == '"') {
      parse_string("a value");
      return;
    }
    int depth = 0;
    while (i_ < s_.size()) {
      char c = s_[i_];
      if (c == '(' || c == '[' || c == '{') ++depth;
      else if (c == ')' || c == ']' || c == '}') {
        if (depth == 0) return;
        --depth;
      } else if (c == ',' && depth == 0) return;
      ++i_;
    }
    bad("unterminated value");
  }

  const std::string& s_;
  const std::string& path_;
  std::size_t i_ = 0;
};

// Normalises a descr to one of the supported names or throws (big-endian and unknown dtypes).
inline std::string normalise_npy_dtype(const std::string& d, const std::string& path) {
  MARIONETTE_CHECK(d.size() >= 2, "read_npy: ", path, ": unsupported dtype '", d,
                   "' (supported: <f4 <f8 <i4 <i8 |u1 |b1)");
  const char order = d[0];
  const std::string kind = d.substr(1);
  // One-byte types have no byte order: numpy writes '|', but any order character means the same.
  if (kind == "u1" || kind == "b1") {
    MARIONETTE_CHECK(order == '|' || order == '<' || order == '>' || order == '=', "read_npy: ", path,
                     ": unsupported dtype '", d, "'");
    return "|" + kind;
  }
  const bool known_kind = kind == "f4" || kind == "f8" || kind == "i4" || kind == "i8";
  MARIONETTE_CHECK(!(order == '>' && known_kind) && !(order == '!' && known_kind), "read_npy: ", path,
                   ": big-endian dtype '", d, "' is not supported (re-save it with arr.astype(arr.dtype.newbyteorder('<')))");
  const bool little = order == '<' || (order == '=' && host_is_little_endian());
  MARIONETTE_CHECK(known_kind && little, "read_npy: ", path, ": unsupported dtype '", d,
                   "' (supported: <f4 <f8 <i4 <i8 |u1 |b1)");
  return "<" + kind;
}

inline std::string shape_string(const std::vector<index_t>& s) {
  std::string o = "(";
  for (std::size_t i = 0; i < s.size(); ++i) o += (i ? ", " : "") + std::to_string(s[i]);
  if (s.size() == 1) o += ",";
  return o + ")";
}

}  // namespace detail

inline std::size_t NpyArray::item_size() const {
  std::size_t s = detail::npy_item_size(dtype);
  MARIONETTE_CHECK(s > 0, "npy: ", path, ": unsupported dtype '", dtype, "'");
  return s;
}

template <class T>
T NpyArray::element(index_t i) const {
  const unsigned char* p = bytes.data() + std::size_t(i) * item_size();
  if (dtype == "<f4") return T(detail::load_le<float>(p));
  if (dtype == "<f8") return T(detail::load_le<double>(p));
  if (dtype == "<i4") return T(detail::load_le<std::int32_t>(p));
  if (dtype == "<i8") return T(detail::load_le<std::int64_t>(p));
  if (dtype == "|u1") return T(*p);
  if (dtype == "|b1") return T(*p != 0 ? 1 : 0);
  fail("npy: ", path, ": unsupported dtype '", dtype, "'");
}

// Parses the bytes of a whole .npy file; `path` only names it in error messages.
inline NpyArray parse_npy(const unsigned char* buf, std::size_t size, const std::string& path) {
  static const unsigned char kMagic[6] = {0x93, 'N', 'U', 'M', 'P', 'Y'};
  MARIONETTE_CHECK(size >= 6 && std::memcmp(buf, kMagic, 6) == 0, "read_npy: ", path,
                   ": bad magic (not a .npy file: it must start with \\x93NUMPY; ", size, " bytes)");
  MARIONETTE_CHECK(size >= 8, "read_npy: ", path, ": truncated header: the file ends inside the version bytes");
  const int major = buf[6], minor = buf[7];
  MARIONETTE_CHECK(major >= 1 && major <= 3, "read_npy: ", path, ": unsupported format version ", major, ".",
                   minor, " (supported: 1.0, 2.0, 3.0)");
  const std::size_t len_bytes = major == 1 ? 2 : 4;
  MARIONETTE_CHECK(size >= 8 + len_bytes, "read_npy: ", path,
                   ": truncated header: the file ends inside the header length field");
  std::size_t header_len = 0;
  for (std::size_t i = 0; i < len_bytes; ++i) header_len |= std::size_t(buf[8 + i]) << (8 * i);
  const std::size_t data_off = 8 + len_bytes + header_len;
  MARIONETTE_CHECK(size >= data_off, "read_npy: ", path, ": truncated header: the header length field says ",
                   header_len, " bytes but only ", size - 8 - len_bytes, " follow");
  const std::string header(reinterpret_cast<const char*>(buf) + 8 + len_bytes, header_len);

  NpyArray a;
  a.path = path;
  std::string descr;
  bool fortran = false;
  detail::NpyHeaderParser(header, path).parse(descr, fortran, a.shape);
  a.dtype = detail::normalise_npy_dtype(descr, path);
  MARIONETTE_CHECK(!fortran, "read_npy: ", path,
                   ": fortran_order True is not supported (only C order); re-save it with np.ascontiguousarray");
  const std::size_t item = a.item_size();
  std::size_t need = item;
  for (index_t d : a.shape) {
    MARIONETTE_CHECK(d == 0 || need <= std::numeric_limits<std::size_t>::max() / std::size_t(d), "read_npy: ",
                     path, ": shape ", detail::shape_string(a.shape), " is too large");
    need *= std::size_t(d);
  }
  const std::size_t have = size - data_off;
  MARIONETTE_CHECK(have >= need, "read_npy: ", path, ": data too short: shape ", detail::shape_string(a.shape),
                   " of ", a.dtype, " needs ", need, " bytes but the file has ", have, " after the header");
  // Trailing bytes beyond the array are ignored, as numpy.load does.
  a.bytes.assign(buf + data_off, buf + data_off + need);
  return a;
}

inline NpyArray read_npy(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  MARIONETTE_CHECK(f.good(), "read_npy: ", path, ": cannot open file (", std::strerror(errno), ")");
  std::vector<unsigned char> buf((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  MARIONETTE_CHECK(!f.bad(), "read_npy: ", path, ": read error");
  return parse_npy(buf.data(), buf.size(), path);
}

template <class T>
Tensor<T> read_npy_tensor(const std::string& path) {
  return read_npy(path).template to_tensor<T>();
}

namespace detail {

// The full .npy byte image of an array: prefix, header padded to a 64-byte boundary, then the data.
// Version 1.0 unless the header does not fit its 16-bit length, then 2.0 (as numpy does).
inline std::string npy_prefix(const std::string& dtype, const std::vector<index_t>& shape) {
  std::string dict = "{'descr': '" + dtype + "', 'fortran_order': False, 'shape': " + shape_string(shape) + ", }";
  for (int version = 1; version <= 2; ++version) {
    const std::size_t fixed = 8 + (version == 1 ? 2 : 4);
    std::size_t total = fixed + dict.size() + 1;  // + '\n'
    std::size_t pad = (64 - total % 64) % 64;
    std::size_t hlen = dict.size() + pad + 1;
    if (version == 1 && hlen > 65535) continue;
    std::string out = "\x93NUMPY";
    out += char(version);
    out += char(0);
    for (std::size_t i = 0; i < fixed - 8; ++i) out += char((hlen >> (8 * i)) & 0xff);
    out += dict;
    out.append(pad, ' ');
    out += '\n';
    return out;
  }
  fail("write_npy: header too long");
}

template <class V>
void write_npy_values(const std::string& path, const char* dtype, const std::vector<index_t>& shape,
                      const V* values, index_t n) {
  index_t need = 1;
  for (index_t d : shape) {
    MARIONETTE_CHECK(d >= 0, "write_npy: ", path, ": negative dimension in shape ", shape_string(shape));
    need *= d;
  }
  MARIONETTE_CHECK(need == n, "write_npy: ", path, ": ", n, " values for shape ", shape_string(shape));
  // One buffer, the prefix then the little-endian data, written by io/atomic_file.hpp: a temp file
  // next to the target, then rename(), so a reader never sees a half-written file.
  std::string image = npy_prefix(dtype, shape);
  const std::size_t off = image.size();
  image.resize(off + sizeof(V) * std::size_t(n));
  char* d = &image[off];
  if (host_is_little_endian()) {
    if (n > 0) std::memcpy(d, values, sizeof(V) * std::size_t(n));
  } else {
    for (index_t i = 0; i < n; ++i)
      for (std::size_t b = 0; b < sizeof(V); ++b)
        d[std::size_t(i) * sizeof(V) + b] = reinterpret_cast<const char*>(values + i)[sizeof(V) - 1 - b];
  }
  write_file_atomic(path, image, "write_npy");
}

}  // namespace detail

inline void write_npy(const std::string& path, const Tensor<float>& t) {
  MARIONETTE_CHECK(t.defined(), "write_npy: ", path, ": undefined tensor");
  detail::write_npy_values(path, "<f4", t.shape().vec(), t.data(), t.numel());
}
inline void write_npy(const std::string& path, const Tensor<double>& t) {
  MARIONETTE_CHECK(t.defined(), "write_npy: ", path, ": undefined tensor");
  detail::write_npy_values(path, "<f8", t.shape().vec(), t.data(), t.numel());
}
inline void write_npy(const std::string& path, const std::vector<std::int32_t>& v, const std::vector<index_t>& shape) {
  detail::write_npy_values(path, "<i4", shape, v.data(), index_t(v.size()));
}
inline void write_npy(const std::string& path, const std::vector<std::int64_t>& v, const std::vector<index_t>& shape) {
  detail::write_npy_values(path, "<i8", shape, v.data(), index_t(v.size()));
}
// Writes an NpyArray as it is (any supported dtype, e.g. |u1 or |b1 masks).
inline void write_npy(const std::string& path, const NpyArray& a) {
  const std::size_t item = detail::npy_item_size(a.dtype);
  MARIONETTE_CHECK(item > 0, "write_npy: ", path, ": unsupported dtype '", a.dtype, "'");
  MARIONETTE_CHECK(a.bytes.size() == item * std::size_t(a.numel()), "write_npy: ", path, ": ", a.bytes.size(),
                   " bytes for shape ", detail::shape_string(a.shape), " of ", a.dtype);
  std::string image = detail::npy_prefix(a.dtype, a.shape);
  image.append(a.bytes.begin(), a.bytes.end());
  write_file_atomic(path, image, "write_npy");
}

}  // namespace marionette
