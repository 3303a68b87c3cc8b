// tests/testing.hpp: shared helpers for the doctest suite.
#pragma once
#include <doctest/doctest.h>

#include <marionette/autograd/gradcheck.hpp>
#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <initializer_list>
#include <iterator>
#include <string>
#include <vector>

#include <unistd.h>

namespace mt_test {
using namespace marionette;

// Named tolerances: every comparison in the suite uses one of these, never a bare literal.
namespace tol {
constexpr double kExactDouble = 1e-12;  // reorderings of the same double sums
constexpr double kGradcheckAtol = 1e-7; // central differences in double, eps 1e-6
constexpr double kGradcheckRtol = 1e-5;
constexpr double kFastVsRefFloat = 1e-4; // fast float kernels vs reference float kernels (relative to max |ref|)
constexpr double kFloatExact = 1e-6;    // float storage of unit-sized values computed in double
constexpr double kWeightSum = 1e-6;     // rows of float weights sum to 1
}  // namespace tol

inline Var<double> rand_var(const Shape& s, std::uint64_t seed, bool requires_grad = true, double lo = -1, double hi = 1) {
  Rng rng(seed);
  return Var<double>(Tensor<double>::uniform(s, rng, lo, hi), requires_grad);
}

template <class F>
void expect_gradcheck(F&& fn, std::vector<Var<double>> inputs, GradcheckOptions opt = {}) {
  auto r = gradcheck<double>(std::forward<F>(fn), std::move(inputs), opt);
  INFO(r.message);
  CHECK(r.ok);
  CHECK(r.checked > 0);
}

// Full Jacobian check (flashlight's jacobianTestImpl): row o of every input's analytic Jacobian comes from
// one backward seeded with the one-hot e_o; column j from central differences on element j. Entries must
// agree within the gradcheck tolerances.
template <class F>
void expect_full_jacobian(F&& fn, std::vector<Var<double>> inputs, double eps = 1e-6) {
  Var<double> y0 = fn(inputs);
  const index_t m = y0.numel();
  std::vector<std::vector<double>> ana(inputs.size());
  for (std::size_t i = 0; i < inputs.size(); ++i) ana[i].assign(std::size_t(m * inputs[i].numel()), 0.0);
  for (index_t o = 0; o < m; ++o) {
    for (auto& v : inputs) v.zero_grad(true);
    Var<double> y = fn(inputs);
    Tensor<double> seed = Tensor<double>::zeros(y.shape());
    seed[o] = 1;
    y.backward(seed);
    for (std::size_t i = 0; i < inputs.size(); ++i)
      if (inputs[i].requires_grad() && inputs[i].has_grad())
        for (index_t j = 0; j < inputs[i].numel(); ++j) ana[i][std::size_t(o * inputs[i].numel() + j)] = inputs[i].grad()[j];
  }
  for (auto& v : inputs) v.zero_grad(true);
  double worst = 0;
  int bad = 0;
  for (std::size_t i = 0; i < inputs.size(); ++i) {
    if (!inputs[i].requires_grad()) continue;
    Tensor<double>& x = inputs[i].value();
    for (index_t j = 0; j < x.numel(); ++j) {
      const double orig = x[j];
      Tensor<double> yp, ym;
      {
        NoGrad ng;
        x[j] = orig + eps;
        yp = fn(inputs).value().clone();
        x[j] = orig - eps;
        ym = fn(inputs).value().clone();
        x[j] = orig;
      }
      for (index_t o = 0; o < m; ++o) {
        const double num = (yp[o] - ym[o]) / (2 * eps), a = ana[i][std::size_t(o * x.numel() + j)];
        const double err = std::abs(num - a);
        worst = std::max(worst, err);
        if (!(err <= tol::kGradcheckAtol + tol::kGradcheckRtol * std::abs(num))) ++bad;
      }
    }
  }
  INFO("full Jacobian: ", bad, " entries off, worst abs err ", worst);
  CHECK(bad == 0);
}

// max |a-b| / max(1, max |b|)
template <class T>
double rel_max_diff(const Tensor<T>& a, const Tensor<T>& b) {
  double m = 1;
  for (index_t i = 0; i < b.numel(); ++i) m = std::max(m, double(std::abs(b[i])));
  return max_abs_diff(a, b) / m;
}

// The message of the marionette::Error thrown by f, or "" if none was thrown.
template <class F>
std::string error_message(F&& f) {
  try {
    f();
  } catch (const marionette::Error& e) {
    return e.what();
  }
  return "";
}

// A fresh (removed if present) folder path under the system temp directory, unique to this process:
// marionette_test_<name>_<pid>. Files built into one executable (test_pipeline) prefix their names.
inline std::string temp_dir(const std::string& name) {
  std::string d = std::filesystem::temp_directory_path().string() + "/marionette_test_" + name + "_" +
                  std::to_string(::getpid());
  std::filesystem::remove_all(d);
  return d;
}

// temp_dir(tag), created, and removed with its contents at the end of the scope.
struct TempDir {
  std::filesystem::path path;
  explicit TempDir(const std::string& tag) : path(temp_dir(tag)) { std::filesystem::create_directories(path); }
  ~TempDir() {
    std::error_code ec;
    std::filesystem::remove_all(path, ec);
  }
  TempDir(const TempDir&) = delete;
  TempDir& operator=(const TempDir&) = delete;
  std::string file(const std::string& name) const { return (path / name).string(); }
};

// The whole file as bytes, and bytes as the whole file (created or truncated).
inline std::string read_bytes(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}
inline void write_bytes(const std::string& path, const std::string& bytes) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), std::streamsize(bytes.size()));
}

// f must throw a marionette::Error whose message contains every part.
template <class F>
void expect_error(F&& f, std::initializer_list<std::string> parts) {
  const std::string msg = error_message(std::forward<F>(f));
  INFO("message: ", msg);
  REQUIRE(!msg.empty());
  for (const std::string& p : parts) CHECK(msg.find(p) != std::string::npos);
}

// A three-joint arm for the skinning and glTF tests: root (0,0,0) -> elbow (0,1,0) -> tip (0,2,0), as
// (3, 4) keypoints (x, y, z, intensity), all bright unless tip_alpha says otherwise.
inline Tensor<float> arm_keypoints(float tip_alpha = 1.0f) {
  return Tensor<float>::from({3, 4}, {0, 0, 0, 1, 0, 1, 0, 1, 0, 2, 0, tip_alpha});
}
inline const std::vector<int> kArmParents = {-1, 0, 1};
}  // namespace mt_test
