// tests/testing.hpp: shared helpers for the doctest suite.
#pragma once
#include <doctest/doctest.h>

#include <marionette/autograd/gradcheck.hpp>
#include <string>

namespace mt_test {
using namespace marionette;

// Named tolerances: every comparison in the suite uses one of these, never a bare literal.
namespace tol {
constexpr double kExactDouble = 1e-12;  // reorderings of the same double sums
constexpr double kGradcheckAtol = 1e-7; // central differences in double, eps 1e-6
constexpr double kGradcheckRtol = 1e-5;
constexpr double kFastVsRefFloat = 1e-4; // fast float kernels vs reference float kernels (relative to max |ref|)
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
}  // namespace mt_test
