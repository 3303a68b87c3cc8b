// marionette/io/skeleton_json.hpp: skeleton.json, the exported skeleton (nlohmann-json).
//
//   SkeletonFile f;  f.skeleton = pruned.skeleton;  f.kept = pruned.kept;
//   f.mean_intensity = ...;  f.rest_offsets = rest_offsets_from_positions(f.skeleton, rest_positions);
//   write_skeleton_json("out/skeleton.json", f);            // temp file + rename
//   SkeletonFile g = read_skeleton_json("out/skeleton.json");  // validated; errors name file and field
//
// Format (version 1), one object; every field is required, per-joint arrays have one entry per joint J:
//   "format": "marionette-skeleton", "version": 1,
//   "root": int, "parents": [J ints, -1 for the root], "order": [J ints, FK order, root first],
//   "names": [J strings], "mean_intensity": [J numbers],
//   "rest_offsets": [J x [x, y, z]] in input units: joint minus parent in the rest frame; the root's
//                   entry is its own rest position (as a BVH ROOT OFFSET),
//   "kept": [J ints]: the detector keypoint index of each joint (distinct, >= 0; identity if not pruned).
// Numbers are written with nlohmann's shortest round-trip form, so doubles read back bit-exact.
#pragma once
#include <nlohmann/json.hpp>

#include <array>
#include <cmath>
#include <fstream>
#include <set>
#include <sstream>
#include <string>
#include <vector>

#include "../core/error.hpp"
#include "../core/tensor.hpp"
#include "../model/skeleton.hpp"
#include "atomic_file.hpp"

namespace marionette {

constexpr const char* kSkeletonFormat = "marionette-skeleton";
constexpr int kSkeletonFormatVersion = 1;

struct SkeletonFile {
  Skeleton skeleton;
  std::vector<double> mean_intensity;               // per joint
  std::vector<std::array<double, 3>> rest_offsets;  // per joint (see the format above)
  std::vector<int> kept;                            // per joint: detector keypoint index
};

// rest_offsets for positions (J, >=3) of the joints in the rest frame.
template <class T>
std::vector<std::array<double, 3>> rest_offsets_from_positions(const Skeleton& s, const Tensor<T>& pos) {
  MARIONETTE_CHECK(pos.defined() && pos.rank() == 2 && pos.dim(0) == s.size() && pos.dim(1) >= 3,
                   "rest_offsets_from_positions: positions must be (J = ", s.size(), ", >=3), got ",
                   pos.defined() ? pos.shape().to_string() : std::string("undefined"));
  const index_t c = pos.dim(1);
  std::vector<std::array<double, 3>> out(s.size());
  for (int k = 0; k < s.size(); ++k)
    for (int d = 0; d < 3; ++d) {
      const double v = double(pos[k * c + d]);
      out[k][d] = s.parents[k] < 0 ? v : v - double(pos[s.parents[k] * c + d]);
    }
  return out;
}

namespace skeleton_json_detail {

inline void check_file(const SkeletonFile& f, const std::string& who) {
  check_skeleton(f.skeleton, who);
  const int J = f.skeleton.size();
  MARIONETTE_CHECK(int(f.mean_intensity.size()) == J, who, ": mean_intensity has ", f.mean_intensity.size(),
                   " entries for ", J, " joints");
  MARIONETTE_CHECK(int(f.rest_offsets.size()) == J, who, ": rest_offsets has ", f.rest_offsets.size(),
                   " entries for ", J, " joints");
  MARIONETTE_CHECK(int(f.kept.size()) == J, who, ": kept has ", f.kept.size(), " entries for ", J, " joints");
  std::set<int> seen;
  for (int k = 0; k < J; ++k) {
    MARIONETTE_CHECK(std::isfinite(f.mean_intensity[k]), who, ": mean_intensity[", k, "] is not finite");
    for (int d = 0; d < 3; ++d)
      MARIONETTE_CHECK(std::isfinite(f.rest_offsets[k][d]), who, ": rest_offsets[", k, "] is not finite");
    MARIONETTE_CHECK(f.kept[k] >= 0 && seen.insert(f.kept[k]).second, who, ": kept[", k, "] = ", f.kept[k],
                     " is negative or repeated");
  }
}

// Field access with errors that name the file and the field.
class Reader {
 public:
  Reader(const nlohmann::json& j, std::string where) : j_(j), where_(std::move(where)) {}

  const nlohmann::json& field(const char* name) const {
    MARIONETTE_CHECK(j_.contains(name), where_, ": missing field '", name, "'");
    return j_.at(name);
  }
  [[noreturn]] void bad(const char* name, const std::string& what) const {
    fail(where_, ": field '", name, "': ", what);
  }
  int integer(const char* name, const nlohmann::json& v, const std::string& ctx = "") const {
    if (!v.is_number_integer()) bad(name, ctx + "expected an integer, got " + std::string(v.type_name()));
    const auto x = v.get<long long>();
    if (x < -1000000000LL || x > 1000000000LL) bad(name, ctx + "integer out of range");
    return int(x);
  }
  double number(const char* name, const nlohmann::json& v, const std::string& ctx = "") const {
    if (!v.is_number()) bad(name, ctx + "expected a number, got " + std::string(v.type_name()));
    const double x = v.get<double>();
    if (!std::isfinite(x)) bad(name, ctx + "not a finite number");
    return x;
  }
  const nlohmann::json& array(const char* name, int expect) const {
    const nlohmann::json& a = field(name);
    if (!a.is_array()) bad(name, "expected an array, got " + std::string(a.type_name()));
    if (expect >= 0 && int(a.size()) != expect)
      bad(name, "expected " + std::to_string(expect) + " entries (one per joint), got " + std::to_string(a.size()));
    return a;
  }
  std::vector<int> ints(const char* name, int expect) const {
    std::vector<int> out;
    const nlohmann::json& a = array(name, expect);
    for (std::size_t i = 0; i < a.size(); ++i) out.push_back(integer(name, a[i], "entry " + std::to_string(i) + ": "));
    return out;
  }
  const std::string& where() const { return where_; }

 private:
  const nlohmann::json& j_;
  std::string where_;
};

}  // namespace skeleton_json_detail

inline std::string skeleton_to_json_string(const SkeletonFile& f) {
  skeleton_json_detail::check_file(f, "write_skeleton_json");
  nlohmann::json j;
  j["format"] = kSkeletonFormat;
  j["version"] = kSkeletonFormatVersion;
  j["root"] = f.skeleton.root;
  j["parents"] = f.skeleton.parents;
  j["order"] = f.skeleton.order;
  j["names"] = f.skeleton.names;
  j["mean_intensity"] = f.mean_intensity;
  nlohmann::json offs = nlohmann::json::array();
  for (const auto& o : f.rest_offsets) offs.push_back({o[0], o[1], o[2]});
  j["rest_offsets"] = offs;
  j["kept"] = f.kept;
  return j.dump(2) + "\n";
}

// Parses and validates; `source` names the file (or stream) in error messages.
inline SkeletonFile skeleton_from_json_string(const std::string& text, const std::string& source) {
  const std::string where = "read_skeleton_json: " + source;
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const nlohmann::json::parse_error& e) {
    fail(where, ": not valid JSON (", e.what(), ")");
  }
  MARIONETTE_CHECK(j.is_object(), where, ": the top level must be an object, got ", j.type_name());
  skeleton_json_detail::Reader r(j, where);

  const nlohmann::json& fmt = r.field("format");
  if (!fmt.is_string() || fmt.get<std::string>() != kSkeletonFormat)
    r.bad("format", std::string("expected \"") + kSkeletonFormat + "\", got " + fmt.dump());
  const int version = r.integer("version", r.field("version"));
  if (version != kSkeletonFormatVersion)
    r.bad("version", "unsupported version " + std::to_string(version) + " (this reader knows version " +
                         std::to_string(kSkeletonFormatVersion) + ")");

  SkeletonFile f;
  const nlohmann::json& parents = r.array("parents", -1);
  const int J = int(parents.size());
  if (J < 1) r.bad("parents", "the skeleton has no joints");
  f.skeleton.parents = r.ints("parents", J);
  f.skeleton.root = r.integer("root", r.field("root"));
  if (f.skeleton.root < 0 || f.skeleton.root >= J)
    r.bad("root", std::to_string(f.skeleton.root) + " out of range for " + std::to_string(J) + " joints");
  for (int k = 0; k < J; ++k) {
    const int p = f.skeleton.parents[k];
    if (k == f.skeleton.root && p != -1) r.bad("parents", "the root's entry must be -1, got " + std::to_string(p));
    if (k != f.skeleton.root && (p < 0 || p >= J || p == k))
      r.bad("parents", "entry " + std::to_string(k) + " = " + std::to_string(p) + " is not another joint");
  }
  f.skeleton.order = r.ints("order", J);
  const nlohmann::json& names = r.array("names", J);
  for (std::size_t i = 0; i < names.size(); ++i) {
    if (!names[i].is_string()) r.bad("names", "entry " + std::to_string(i) + ": expected a string");
    f.skeleton.names.push_back(names[i].get<std::string>());
  }
  const nlohmann::json& mi = r.array("mean_intensity", J);
  for (std::size_t i = 0; i < mi.size(); ++i)
    f.mean_intensity.push_back(r.number("mean_intensity", mi[i], "entry " + std::to_string(i) + ": "));
  const nlohmann::json& ro = r.array("rest_offsets", J);
  for (std::size_t i = 0; i < ro.size(); ++i) {
    const std::string ctx = "entry " + std::to_string(i) + ": ";
    if (!ro[i].is_array() || ro[i].size() != 3) r.bad("rest_offsets", ctx + "expected [x, y, z]");
    f.rest_offsets.push_back({r.number("rest_offsets", ro[i][0], ctx), r.number("rest_offsets", ro[i][1], ctx),
                              r.number("rest_offsets", ro[i][2], ctx)});
  }
  f.kept = r.ints("kept", J);
  // The tree structure (order is a permutation, root first, parents before children) and `kept`.
  skeleton_json_detail::check_file(f, where);
  return f;
}

inline void write_skeleton_json(const std::string& path, const SkeletonFile& f) {
  write_file_atomic(path, skeleton_to_json_string(f), "write_skeleton_json");
}

inline SkeletonFile read_skeleton_json(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  MARIONETTE_CHECK(in.good(), "read_skeleton_json: ", path, ": cannot open the file");
  std::ostringstream ss;
  ss << in.rdbuf();
  return skeleton_from_json_string(ss.str(), path);
}

}  // namespace marionette
