// marionette/io/checkpoint.hpp: save and load a module's parameters, optionally Adam's state and
// caller-defined blobs (training step, RNG state, ...), versioned, checksummed and written atomically.
//
//   io::CheckpointExtras extras;
//   extras.set_pod("step", std::int64_t(step));
//   extras.set_pod("rng", rng);                                   // any trivially copyable value
//   io::save_checkpoint("runs/a.ckpt", model, config.dump(), &adam, &extras);
//   ...
//   io::LoadOptions opt;
//   opt.expected_config = config.dump();                          // or opt.check_config = callback
//   io::load_checkpoint("runs/a.ckpt", model, &adam, &extras, opt);
//
// File layout (all integers little-endian):
//   offset  0  8 bytes  magic "MRNTCKPT"
//           8  u32      format version (kCheckpointFormatVersion; a newer file is refused)
//          12  u32      reserved, 0
//          16  u64      payload size in bytes
//          24  u32      CRC-32 (zlib's) of the payload
//          28  payload  a cereal PortableBinary archive of detail::Payload: the writer's library
//                       version, the config text, the module tree (path, type), the parameters and
//                       buffers (name, shape, dtype, raw values as binary_data), Adam's options and
//                       per-parameter state keyed by parameter name, and the extras map.
// The fixed header comes first so that a truncated, foreign or corrupted file is diagnosed from its
// size, magic and checksum before cereal parses anything (a damaged length field cannot then make
// cereal allocate gigabytes). Every persisted struct carries a CEREAL_CLASS_VERSION (STYLE.md 3.7).
//
// Atomic write: the bytes go to "<path>.tmp.<pid>", which is flushed, fsync'ed and renamed over
// <path> (then the directory is fsync'ed). A failure at any point removes the temporary file and
// leaves an existing checkpoint at <path> untouched.
//
// Load is all-or-nothing: the file is read and checked completely (config, names, shapes, optimizer
// state) before any value in the model, the optimizer or the extras is written. Every failure throws
// marionette::Error whose message starts "checkpoint <path>: " and says what is wrong.
//
// cereal is included by this header only (it is heavy to compile): include it from the few files that
// save or load.
#pragma once
#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cereal/archives/portable_binary.hpp>
#include <cereal/cereal.hpp>
#include <cereal/types/map.hpp>
#include <cereal/types/string.hpp>
#include <cereal/types/vector.hpp>
#include <algorithm>
#include <array>
#include <cerrno>
#include <cstdint>
#include <cstring>
#include <fstream>
#include <functional>
#include <iterator>
#include <map>
#include <optional>
#include <sstream>
#include <string>
#include <type_traits>
#include <unordered_map>
#include <utility>
#include <vector>

#include "../config.hpp"
#include "../core/error.hpp"
#include "../nn/module.hpp"
#include "../optim/adam.hpp"

namespace marionette::io {

constexpr char kCheckpointMagic[8] = {'M', 'R', 'N', 'T', 'C', 'K', 'P', 'T'};
constexpr std::uint32_t kCheckpointFormatVersion = 1;
constexpr std::size_t kCheckpointHeaderBytes = 28;

// Named byte blobs stored alongside the weights. set_pod/get_pod copy a trivially copyable value's
// bytes (host byte order and layout: fine for the step counter or a marionette::Rng on the same kind of
// machine, not an interchange format).
class CheckpointExtras {
 public:
  void set(const std::string& key, std::string bytes) { blobs_[key] = std::move(bytes); }
  bool has(const std::string& key) const { return blobs_.count(key) != 0; }
  const std::string& get(const std::string& key) const {
    auto it = blobs_.find(key);
    MARIONETTE_CHECK(it != blobs_.end(), "checkpoint extras: no entry '", key, "'");
    return it->second;
  }
  template <class P>
  void set_pod(const std::string& key, const P& value) {
    static_assert(std::is_trivially_copyable_v<P>, "set_pod needs a trivially copyable type");
    blobs_[key] = std::string(reinterpret_cast<const char*>(&value), sizeof(P));
  }
  template <class P>
  P get_pod(const std::string& key) const {
    static_assert(std::is_trivially_copyable_v<P>, "get_pod needs a trivially copyable type");
    const std::string& b = get(key);
    MARIONETTE_CHECK(b.size() == sizeof(P), "checkpoint extras: entry '", key, "' has ", b.size(),
                     " bytes, the requested type has ", sizeof(P));
    P value;
    std::memcpy(&value, b.data(), sizeof(P));
    return value;
  }
  void clear() { blobs_.clear(); }
  const std::map<std::string, std::string>& all() const { return blobs_; }
  std::map<std::string, std::string>& all() { return blobs_; }

 private:
  std::map<std::string, std::string> blobs_;
};

struct LoadOptions {
  // If set, the file's config text must equal it exactly.
  std::optional<std::string> expected_config;
  // If set, called with the file's config text; returns "" to accept it or a description of what is
  // wrong (e.g. after comparing the fields that matter with a JSON library).
  std::function<std::string(const std::string& file_config)> check_config;
  // false: parameters or buffers present on only one side are skipped (shapes of common names must
  // still match), as PyTorch's load_state_dict(strict=False); optimizer state of a missing parameter is
  // reset.
  bool strict = true;
};

struct CheckpointInfo {
  std::uint32_t format_version = 0;
  std::string library_version;  // of the writer
  std::string config;
  std::vector<std::pair<std::string, Shape>> parameters;
  std::vector<std::pair<std::string, Shape>> buffers;
  std::vector<std::pair<std::string, std::string>> modules;  // (dotted path, type name), root first
  std::string dtype;                                         // "float32" or "float64"
  bool has_optimizer = false;
  std::vector<std::string> extra_keys;
};

// ------------------------------------------------------------------------------------------------
namespace detail {
using ::marionette::detail::concat;
template <class T>
struct Identity {  // keeps T deducible from the model alone, so that nullptr may be passed for adam
  using type = T;
};
template <class T>
using NoDeduce = typename Identity<T>::type;

enum DType : std::uint8_t { kEmpty = 0, kFloat32 = 1, kFloat64 = 2 };  // kEmpty: no tensor (e.g. unstepped Adam state)
template <class T>
constexpr std::uint8_t dtype_of() {
  static_assert(std::is_same_v<T, float> || std::is_same_v<T, double>, "checkpoints hold float or double");
  return std::is_same_v<T, float> ? kFloat32 : kFloat64;
}
inline const char* dtype_name(std::uint8_t d) { return d == kFloat32 ? "float32" : d == kFloat64 ? "float64" : "?"; }

// Records throw this while parsing; the loader turns it into "checkpoint <path>: corrupt: ...".
struct Corrupt : std::runtime_error {
  using std::runtime_error::runtime_error;
};
inline void check_record_version(const char* what, std::uint32_t version, std::uint32_t supported) {
  if (version > supported)
    throw Corrupt(concat(what, " record version ", version, " is newer than this build reads (", supported, ")"));
}

struct TensorRecord {
  std::string name;
  std::vector<std::int64_t> shape;
  std::uint8_t dtype = 0;
  std::vector<float> f32;  // exactly one of these holds the values
  std::vector<double> f64;

  template <class T>
  static TensorRecord from(const std::string& name, const Tensor<T>& t) {
    TensorRecord r;
    r.name = name;
    for (int i = 0; i < t.rank(); ++i) r.shape.push_back(t.dim(i));
    r.dtype = dtype_of<T>();
    if constexpr (std::is_same_v<T, float>) r.f32.assign(t.begin(), t.end());
    else r.f64.assign(t.begin(), t.end());
    return r;
  }
  Shape shape_obj() const { return Shape(std::vector<index_t>(shape.begin(), shape.end())); }
  std::size_t count() const { return dtype == kFloat32 ? f32.size() : f64.size(); }
  // Writes the values into t (same numel), converting between float and double if needed.
  template <class T>
  void copy_to(Tensor<T>& t) const {
    if (dtype == kFloat32) std::transform(f32.begin(), f32.end(), t.begin(), [](float v) { return T(v); });
    else std::transform(f64.begin(), f64.end(), t.begin(), [](double v) { return T(v); });
  }

  template <class A>
  void save(A& ar, std::uint32_t) const {
    const std::uint64_t n = count();
    ar(name, shape, dtype, n);
    if (dtype == kFloat32) ar(cereal::binary_data(f32.data(), n * sizeof(float)));
    else if (dtype == kFloat64) ar(cereal::binary_data(f64.data(), n * sizeof(double)));
  }
  template <class A>
  void load(A& ar, std::uint32_t version) {
    check_record_version("tensor", version, 1);
    std::uint64_t n = 0;
    ar(name, shape, dtype, n);
    if (dtype == kEmpty) {
      if (!shape.empty() || n != 0) throw Corrupt(concat("tensor '", name, "' is marked empty but holds ", n, " values"));
      return;
    }
    if (dtype != kFloat32 && dtype != kFloat64) throw Corrupt(concat("tensor '", name, "' has unknown dtype ", int(dtype)));
    if (shape.size() > std::size_t(kMaxRank)) throw Corrupt(concat("tensor '", name, "' has rank ", shape.size()));
    std::uint64_t expect = 1;
    for (auto d : shape) {
      if (d < 0 || d > (std::int64_t(1) << 40)) throw Corrupt(concat("tensor '", name, "' has dimension ", d));
      expect *= std::uint64_t(d);
    }
    if (n != expect) throw Corrupt(concat("tensor '", name, "' holds ", n, " values for a shape of ", expect, " elements"));
    if (dtype == kFloat32) {
      f32.resize(n);
      ar(cereal::binary_data(f32.data(), n * sizeof(float)));
    } else {
      f64.resize(n);
      ar(cereal::binary_data(f64.data(), n * sizeof(double)));
    }
  }
};

struct ModuleRecord {
  std::string path, type;
  template <class A>
  void serialize(A& ar, std::uint32_t version) {
    check_record_version("module", version, 1);
    ar(path, type);
  }
};

struct AdamParamRecord {
  std::string name;  // the parameter's dotted name
  std::int64_t step = 0;
  TensorRecord exp_avg, exp_avg_sq;  // empty when step == 0
  template <class A>
  void serialize(A& ar, std::uint32_t version) {
    check_record_version("optimizer parameter", version, 1);
    ar(name, step, exp_avg, exp_avg_sq);
  }
};

struct AdamRecord {
  double lr = 0, beta1 = 0, beta2 = 0, eps = 0, weight_decay = 0;
  std::vector<AdamParamRecord> params;
  template <class A>
  void serialize(A& ar, std::uint32_t version) {
    check_record_version("optimizer", version, 1);
    ar(lr, beta1, beta2, eps, weight_decay, params);
  }
};

struct Payload {
  std::string library_version, config;
  std::vector<ModuleRecord> modules;
  std::vector<TensorRecord> params, buffers;
  bool has_adam = false;
  AdamRecord adam;
  std::map<std::string, std::string> extras;
  template <class A>
  void serialize(A& ar, std::uint32_t version) {
    check_record_version("payload", version, 1);
    ar(library_version, config, modules, params, buffers, has_adam, adam, extras);
  }
};

// zlib's CRC-32 (reflected, polynomial 0xEDB88320), so `python3 -c 'zlib.crc32(...)'` agrees.
inline std::uint32_t crc32(const char* data, std::size_t n) {
  static const auto table = [] {
    std::array<std::uint32_t, 256> t{};
    for (std::uint32_t i = 0; i < 256; ++i) {
      std::uint32_t c = i;
      for (int k = 0; k < 8; ++k) c = (c & 1) ? 0xEDB88320u ^ (c >> 1) : c >> 1;
      t[i] = c;
    }
    return t;
  }();
  std::uint32_t c = 0xFFFFFFFFu;
  for (std::size_t i = 0; i < n; ++i) c = table[(c ^ std::uint8_t(data[i])) & 0xFFu] ^ (c >> 8);
  return c ^ 0xFFFFFFFFu;
}

inline void put_le(std::string& s, std::uint64_t v, int bytes) {
  for (int i = 0; i < bytes; ++i) s.push_back(char((v >> (8 * i)) & 0xFF));
}
inline std::uint64_t get_le(const std::string& s, std::size_t off, int bytes) {
  std::uint64_t v = 0;
  for (int i = 0; i < bytes; ++i) v |= std::uint64_t(std::uint8_t(s[off + i])) << (8 * i);
  return v;
}

inline std::string errno_text() { return std::strerror(errno); }

// Writes `bytes` to <path>.tmp.<pid>, fsyncs, renames over <path>. Removes the temporary on failure.
inline void write_file_atomically(const std::string& path, const std::string& bytes) {
  const std::string tmp = path + ".tmp." + std::to_string(::getpid());
  int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) fail("checkpoint ", path, ": cannot create temporary file ", tmp, ": ", errno_text());
  auto abandon = [&](const std::string& what) {
    const std::string err = errno_text();
    if (fd >= 0) ::close(fd);
    ::unlink(tmp.c_str());
    fail("checkpoint ", path, ": ", what, " ", tmp, " failed: ", err, " (the previous file, if any, is unchanged)");
  };
  std::size_t done = 0;
  while (done < bytes.size()) {
    ssize_t w = ::write(fd, bytes.data() + done, bytes.size() - done);
    if (w < 0 && errno == EINTR) continue;
    if (w <= 0) {
      if (w == 0) errno = EIO;
      abandon("writing");
    }
    done += std::size_t(w);
  }
  if (::fsync(fd) != 0) abandon("fsync of");
  const int rc = ::close(fd);
  fd = -1;
  if (rc != 0) abandon("closing");
  if (::rename(tmp.c_str(), path.c_str()) != 0) abandon("renaming");
  // Make the rename itself durable (best effort: some file systems refuse fsync on directories).
  const std::size_t slash = path.find_last_of('/');
  const std::string dir = slash == std::string::npos ? "." : (slash == 0 ? "/" : path.substr(0, slash));
  int dfd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dfd >= 0) {
    (void)::fsync(dfd);
    ::close(dfd);
  }
}

inline std::string hex_bytes(const std::string& s, std::size_t n) {
  static const char* digits = "0123456789abcdef";
  std::string out;
  for (std::size_t i = 0; i < n && i < s.size(); ++i) {
    if (i) out += ' ';
    out += digits[std::uint8_t(s[i]) >> 4];
    out += digits[std::uint8_t(s[i]) & 15];
  }
  return out;
}

inline std::string shorten(const std::string& s, std::size_t n = 160) {
  return s.size() <= n ? s : s.substr(0, n) + "...(" + std::to_string(s.size()) + " chars)";
}

// Reads the file, checks header, size and checksum, parses the payload. Errors name the file.
inline Payload read_payload(const std::string& path, std::uint32_t* format_version = nullptr) {
  std::ifstream in(path, std::ios::binary);
  if (!in) fail("checkpoint ", path, ": cannot open for reading: ", errno_text());
  std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (in.bad()) fail("checkpoint ", path, ": read error: ", errno_text());
  const std::size_t size = bytes.size();
  const std::size_t nmagic = std::min(size, sizeof(kCheckpointMagic));
  const bool magic_ok = std::memcmp(bytes.data(), kCheckpointMagic, nmagic) == 0;
  if (!magic_ok || size == 0)
    fail("checkpoint ", path, ": not a marionette checkpoint (",
         size == 0 ? std::string("the file is empty") : "bad magic bytes " + hex_bytes(bytes, 8),
         ", expected \"MRNTCKPT\")");
  if (size < kCheckpointHeaderBytes)
    fail("checkpoint ", path, ": truncated: the file has ", size, " bytes, less than the ", kCheckpointHeaderBytes,
         "-byte header");
  const auto version = std::uint32_t(get_le(bytes, 8, 4));
  if (format_version) *format_version = version;
  if (version > kCheckpointFormatVersion)
    fail("checkpoint ", path, ": format version ", version, " is newer than this build of marionette reads (",
         kCheckpointFormatVersion, "); load it with a newer marionette");
  if (version == 0) fail("checkpoint ", path, ": corrupt: format version 0");
  const std::uint64_t payload_bytes = get_le(bytes, 16, 8);
  const std::uint64_t have = size - kCheckpointHeaderBytes;
  if (have < payload_bytes)
    fail("checkpoint ", path, ": truncated: the header announces ", payload_bytes, " payload bytes, the file has ",
         have, " (", size, " bytes in all)");
  if (have > payload_bytes)
    fail("checkpoint ", path, ": corrupt: ", have - payload_bytes, " unexpected bytes after the ", payload_bytes,
         "-byte payload");
  const auto stored_crc = std::uint32_t(get_le(bytes, 24, 4));
  const std::uint32_t crc = crc32(bytes.data() + kCheckpointHeaderBytes, std::size_t(payload_bytes));
  if (crc != stored_crc) {
    std::ostringstream os;
    os << std::hex << "stored 0x" << stored_crc << ", computed 0x" << crc;
    fail("checkpoint ", path, ": corrupt: payload checksum mismatch (", os.str(), ")");
  }
  Payload p;
  try {
    std::istringstream is(bytes.substr(kCheckpointHeaderBytes));
    cereal::PortableBinaryInputArchive ar(is);
    ar(p);
  } catch (const std::exception& e) {
    fail("checkpoint ", path, ": corrupt: cannot parse the payload: ", e.what());
  }
  return p;
}

template <class T>
std::unordered_map<const Node<T>*, std::string> names_by_node(const nn::Module<T>& model) {
  std::unordered_map<const Node<T>*, std::string> m;
  for (const auto& [name, v] : model.named_parameters()) m.emplace(v.node(), name);
  return m;
}

// Matches file records to model entries by name; collects every problem.
template <class E, class ShapeOf>
std::vector<std::pair<const TensorRecord*, E>> match_records(const char* what, const std::vector<TensorRecord>& recs,
                                                              const std::vector<std::pair<std::string, E>>& entries,
                                                              ShapeOf shape_of, bool strict,
                                                              std::vector<std::string>& problems) {
  std::unordered_map<std::string, const TensorRecord*> by_name;
  for (const auto& r : recs) {
    if (!by_name.emplace(r.name, &r).second) problems.push_back(concat(what, " '", r.name, "' appears twice in the file"));
  }
  std::vector<std::pair<const TensorRecord*, E>> matched;
  std::unordered_map<std::string, bool> in_model;
  for (const auto& [name, e] : entries) {
    in_model[name] = true;
    auto it = by_name.find(name);
    if (it == by_name.end()) {
      if (strict) problems.push_back(concat(what, " '", name, "' of the model (shape ", shape_of(e), ") is missing from the file"));
      continue;
    }
    const Shape fs = it->second->shape_obj();
    if (fs != shape_of(e)) {
      problems.push_back(concat(what, " '", name, "' has shape ", fs, ", model expects ", shape_of(e)));
      continue;
    }
    matched.emplace_back(it->second, e);
  }
  if (strict)
    for (const auto& r : recs)
      if (!in_model.count(r.name))
        problems.push_back(concat("the file has ", what, " '", r.name, "' (shape ", r.shape_obj(), ") that the model does not have"));
  return matched;
}

inline void throw_problems(const std::string& path, const std::vector<std::string>& problems) {
  if (problems.empty()) return;
  std::string msg = "checkpoint " + path + ": " + problems[0];
  const std::size_t shown = std::min<std::size_t>(problems.size(), 6);
  for (std::size_t i = 1; i < shown; ++i) msg += "; " + problems[i];
  if (problems.size() > shown) msg += concat("; and ", problems.size() - shown, " more problems");
  throw Error(msg);
}

}  // namespace detail

// ------------------------------------------------------------------------------------------------
// Writes model parameters and buffers, the config text, and (if given) Adam's state and the extras.
// Every parameter of `adam` must be a parameter of `model` (its state is keyed by the dotted name).
template <class T>
void save_checkpoint(const std::string& path, const nn::Module<T>& model, const std::string& config = "{}",
                     const optim::Adam<detail::NoDeduce<T>>* adam = nullptr,
                     const CheckpointExtras* extras = nullptr) {
  detail::Payload p;
  p.library_version = MARIONETTE_VERSION_STRING;
  p.config = config;
  for (const auto& [mpath, m] : model.named_modules()) p.modules.push_back({mpath, m->type_name()});
  for (const auto& [name, v] : model.named_parameters()) p.params.push_back(detail::TensorRecord::from(name, v.value()));
  for (const auto& [name, t] : model.named_buffers()) p.buffers.push_back(detail::TensorRecord::from(name, t));
  if (adam) {
    p.has_adam = true;
    const optim::AdamOptions& o = adam->options();
    p.adam.lr = o.lr, p.adam.beta1 = o.beta1, p.adam.beta2 = o.beta2, p.adam.eps = o.eps;
    p.adam.weight_decay = o.weight_decay;
    const auto names = detail::names_by_node(model);
    for (std::size_t i = 0; i < adam->params().size(); ++i) {
      const Var<T>& v = adam->params()[i];
      auto it = names.find(v.node());
      MARIONETTE_CHECK(it != names.end(), "checkpoint ", path, ": optimizer parameter #", i, " (shape ", v.shape(),
                       ") is not a parameter of the model; nothing was written");
      detail::AdamParamRecord r;
      r.name = it->second;
      const auto& s = adam->state()[i];
      r.step = s.step;
      if (s.step > 0) {
        r.exp_avg = detail::TensorRecord::from(r.name, s.exp_avg);
        r.exp_avg_sq = detail::TensorRecord::from(r.name, s.exp_avg_sq);
      }
      p.adam.params.push_back(std::move(r));
    }
  }
  if (extras) p.extras = extras->all();

  std::ostringstream os(std::ios::binary);
  {
    cereal::PortableBinaryOutputArchive ar(os);
    ar(p);
  }
  const std::string payload = os.str();
  std::string file;
  file.reserve(kCheckpointHeaderBytes + payload.size());
  file.append(kCheckpointMagic, sizeof(kCheckpointMagic));
  detail::put_le(file, kCheckpointFormatVersion, 4);
  detail::put_le(file, 0, 4);
  detail::put_le(file, payload.size(), 8);
  detail::put_le(file, detail::crc32(payload.data(), payload.size()), 4);
  file += payload;
  detail::write_file_atomically(path, file);
}

// What a checkpoint holds, without a model (e.g. to rebuild the model from its config first).
inline CheckpointInfo read_checkpoint_info(const std::string& path) {
  CheckpointInfo info;
  detail::Payload p = detail::read_payload(path, &info.format_version);
  info.library_version = p.library_version;
  info.config = p.config;
  try {
    for (const auto& r : p.params) info.parameters.emplace_back(r.name, r.shape_obj());
    for (const auto& r : p.buffers) info.buffers.emplace_back(r.name, r.shape_obj());
  } catch (const Error& e) {
    fail("checkpoint ", path, ": corrupt: ", e.what());
  }
  for (const auto& m : p.modules) info.modules.emplace_back(m.path, m.type);
  info.dtype = p.params.empty() ? "" : detail::dtype_name(p.params[0].dtype);
  info.has_optimizer = p.has_adam;
  for (const auto& kv : p.extras) info.extra_keys.push_back(kv.first);
  return info;
}

// Loads into `model` (and `adam`, `extras` if given) after checking everything; see LoadOptions.
// float and double files load into either kind of model (values are converted).
template <class T>
CheckpointInfo load_checkpoint(const std::string& path, nn::Module<T>& model,
                               optim::Adam<detail::NoDeduce<T>>* adam = nullptr, CheckpointExtras* extras = nullptr,
                               const LoadOptions& opt = {}) {
  std::uint32_t format_version = 0;
  detail::Payload p = detail::read_payload(path, &format_version);

  // 1. Config.
  if (opt.expected_config && *opt.expected_config != p.config)
    fail("checkpoint ", path, ": config mismatch: the file was written with ", detail::shorten(p.config),
         " but ", detail::shorten(*opt.expected_config), " is expected");
  if (opt.check_config) {
    const std::string why = opt.check_config(p.config);
    if (!why.empty()) fail("checkpoint ", path, ": config mismatch: ", why);
  }

  // 2. Parameters and buffers: names and shapes.
  std::vector<std::string> problems;
  auto params = model.named_parameters();
  auto buffers = model.named_buffers();
  auto pm = detail::match_records("parameter", p.params, params, [](const Var<T>& v) { return v.shape(); },
                                  opt.strict, problems);
  auto bm = detail::match_records("buffer", p.buffers, buffers, [](const Tensor<T>& t) { return t.shape(); },
                                  opt.strict, problems);
  detail::throw_problems(path, problems);

  // 3. Optimizer state, keyed by parameter name.
  std::vector<optim::AdamParamState<T>> adam_state;
  if (adam) {
    if (!p.has_adam) fail("checkpoint ", path, ": the file has no optimizer state, but an optimizer was passed to load");
    std::unordered_map<std::string, const detail::AdamParamRecord*> recs;
    for (const auto& r : p.adam.params) recs.emplace(r.name, &r);
    const auto names = detail::names_by_node(model);
    adam_state.resize(adam->params().size());
    for (std::size_t i = 0; i < adam->params().size(); ++i) {
      const Var<T>& v = adam->params()[i];
      auto nit = names.find(v.node());
      if (nit == names.end()) {
        problems.push_back(detail::concat("optimizer parameter #", i, " (shape ", v.shape(),
                                          ") is not a parameter of the model"));
        continue;
      }
      auto rit = recs.find(nit->second);
      if (rit == recs.end()) {
        if (opt.strict) problems.push_back(detail::concat("the file has no optimizer state for parameter '", nit->second, "'"));
        continue;  // non-strict: fresh state
      }
      const detail::AdamParamRecord& r = *rit->second;
      if (r.step < 0) {
        problems.push_back(detail::concat("optimizer state for '", r.name, "' has step ", r.step));
        continue;
      }
      if (r.step == 0) continue;
      Shape ms, vs;
      try {
        ms = r.exp_avg.shape_obj();
        vs = r.exp_avg_sq.shape_obj();
      } catch (const Error& e) {
        problems.push_back(detail::concat("optimizer state for '", r.name, "': ", e.what()));
        continue;
      }
      if (ms != v.shape() || vs != v.shape()) {
        problems.push_back(detail::concat("optimizer state for '", r.name, "' has moments of shape ", ms, " and ", vs,
                                          ", the parameter is ", v.shape()));
        continue;
      }
      auto& s = adam_state[i];
      s.step = r.step;
      s.exp_avg = Tensor<T>(v.shape());
      s.exp_avg_sq = Tensor<T>(v.shape());
      r.exp_avg.copy_to(s.exp_avg);
      r.exp_avg_sq.copy_to(s.exp_avg_sq);
    }
    detail::throw_problems(path, problems);
  }
  optim::AdamOptions adam_opt;
  if (adam) {
    adam_opt.lr = p.adam.lr, adam_opt.beta1 = p.adam.beta1, adam_opt.beta2 = p.adam.beta2;
    adam_opt.eps = p.adam.eps, adam_opt.weight_decay = p.adam.weight_decay;
    try {
      adam->set_options(adam_opt);  // validates; nothing else written yet
    } catch (const Error& e) {
      fail("checkpoint ", path, ": corrupt optimizer options: ", e.what());
    }
  }

  // 4. Everything checked: write.
  for (auto& [rec, v] : pm) rec->copy_to(v.value());
  for (auto& [rec, t] : bm) rec->copy_to(t);
  if (adam) adam->state() = std::move(adam_state);
  if (extras) extras->all() = std::move(p.extras);

  CheckpointInfo info;
  info.format_version = format_version;
  info.library_version = p.library_version;
  info.config = p.config;
  for (const auto& r : p.params) info.parameters.emplace_back(r.name, r.shape_obj());
  for (const auto& r : p.buffers) info.buffers.emplace_back(r.name, r.shape_obj());
  for (const auto& m : p.modules) info.modules.emplace_back(m.path, m.type);
  info.dtype = p.params.empty() ? "" : detail::dtype_name(p.params[0].dtype);
  info.has_optimizer = p.has_adam;
  if (extras)
    for (const auto& kv : extras->all()) info.extra_keys.push_back(kv.first);
  return info;
}

// Weights only, with options (config check, strictness).
template <class T>
CheckpointInfo load_checkpoint(const std::string& path, nn::Module<T>& model, const LoadOptions& opt) {
  return load_checkpoint<T>(path, model, nullptr, nullptr, opt);
}

}  // namespace marionette::io

CEREAL_CLASS_VERSION(marionette::io::detail::TensorRecord, 1)
CEREAL_CLASS_VERSION(marionette::io::detail::ModuleRecord, 1)
CEREAL_CLASS_VERSION(marionette::io::detail::AdamParamRecord, 1)
CEREAL_CLASS_VERSION(marionette::io::detail::AdamRecord, 1)
CEREAL_CLASS_VERSION(marionette::io::detail::Payload, 1)
