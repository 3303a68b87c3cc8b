// marionette/autograd/gradcheck.hpp: check an op's backward against central differences.
//
// The output y = fn(inputs) is reduced to a scalar with a fixed random probe R, f = <y, R> (dlib's
// trick), so one backward pass seeded with R gives df/dx for every input at once. For each input that
// requires grad, elements (all of them, or a seeded subset above max_checks) are perturbed by +-eps and
//   numeric = (f(x + eps) - f(x - eps)) / (2 eps)
// is compared with the analytic gradient: |numeric - analytic| <= atol + rtol |numeric|.
// It also checks the accumulation contract: backward must *add* into a gradient that already holds
// values (prefilled with a constant), never overwrite it. Run it in double: in float the differences
// are dominated by rounding.
//
//   auto r = marionette::gradcheck<double>([](const auto& in) { return my_op(in[0], in[1]); }, {a, b});
//   if (!r.ok) std::cerr << r.message;
#pragma once
#include <cmath>
#include <functional>
#include <sstream>
#include <string>
#include <vector>

#include "tape.hpp"

namespace marionette {

struct GradcheckOptions {
  double eps = 1e-6;
  double atol = 1e-7;
  double rtol = 1e-5;
  index_t max_checks = 600;  // per input; larger inputs get a seeded random subset
  std::uint64_t seed = 20221;
  bool check_accumulate = true;
};

struct GradcheckResult {
  bool ok = true;
  double max_abs_err = 0;
  index_t checked = 0;
  std::string message;
};

template <class T, class F>
GradcheckResult gradcheck(F&& fn, std::vector<Var<T>> inputs, GradcheckOptions opt = {}) {
  GradcheckResult res;
  std::ostringstream msg;
  int failures = 0;
  auto note_failure = [&](const std::string& s) {
    res.ok = false;
    if (++failures <= 8) msg << s << "\n";
  };
  auto release = [&] {
    for (auto& v : inputs)
      if (v.requires_grad()) v.zero_grad(true);
  };

  Rng rng(opt.seed);
  release();
  Var<T> out = fn(inputs);
  const Tensor<T> probe = Tensor<T>::normal(out.shape(), rng);
  auto f_value = [&]() {
    NoGrad ng;
    Tensor<T> y = fn(inputs).value();
    MARIONETTE_CHECK(y.shape() == probe.shape(), "gradcheck: output shape changed from ", probe.shape(),
                     " to ", y.shape());
    double s = 0;
    for (index_t i = 0; i < y.numel(); ++i) s += double(y[i]) * double(probe[i]);
    return s;
  };
  if (!out.requires_grad()) {
    res.ok = false;
    res.message = "gradcheck: output does not require grad (no input with requires_grad reached it)\n";
    return res;
  }
  out.backward(probe);
  std::vector<Tensor<T>> analytic;
  for (auto& v : inputs) {
    if (!v.requires_grad()) {
      analytic.emplace_back();
      continue;
    }
    analytic.push_back(v.has_grad() ? v.grad().clone() : Tensor<T>::zeros(v.shape()));
  }

  // The accumulation contract: backward adds into existing gradients.
  if (opt.check_accumulate) {
    const T prefill = T(0.25);
    for (auto& v : inputs)
      if (v.requires_grad()) v.grad_buffer().fill(prefill);
    fn(inputs).backward(probe);
    for (std::size_t i = 0; i < inputs.size(); ++i) {
      if (!inputs[i].requires_grad()) continue;
      const Tensor<T>& g = inputs[i].grad();
      double worst = 0;
      for (index_t j = 0; j < g.numel(); ++j)
        worst = std::max(worst, std::abs(double(g[j]) - double(prefill) - double(analytic[i][j])));
      double scale = 1e-9 * (1 + std::abs(double(prefill)));
      for (index_t j = 0; j < g.numel(); ++j) scale = std::max(scale, 1e-9 * std::abs(double(analytic[i][j])));
      if (worst > scale * 100)
        note_failure(detail::concat("input ", i, ": backward does not accumulate into a prefilled gradient (off by ",
                                    worst, ")"));
    }
    release();
  }

  for (std::size_t i = 0; i < inputs.size(); ++i) {
    if (!inputs[i].requires_grad()) continue;
    Tensor<T>& x = inputs[i].value();
    const index_t n = x.numel();
    std::vector<index_t> idx;
    if (n <= opt.max_checks) {
      for (index_t j = 0; j < n; ++j) idx.push_back(j);
    } else {
      for (index_t c = 0; c < opt.max_checks; ++c) idx.push_back(index_t(rng.below(std::uint64_t(n))));
    }
    for (index_t j : idx) {
      const T orig = x[j];
      x[j] = T(double(orig) + opt.eps);
      double fp = f_value();
      x[j] = T(double(orig) - opt.eps);
      double fm = f_value();
      x[j] = orig;
      double num = (fp - fm) / (2 * opt.eps), ana = double(analytic[i][j]);
      double err = std::abs(num - ana);
      res.max_abs_err = std::max(res.max_abs_err, err);
      ++res.checked;
      if (!(err <= opt.atol + opt.rtol * std::abs(num)))
        note_failure(detail::concat("input ", i, " shape ", x.shape(), " element ", j, ": analytic ", ana,
                                    " numeric ", num, " (abs err ", err, ")"));
    }
  }
  if (failures > 8) msg << "... and " << failures - 8 << " more\n";
  res.message = msg.str();
  return res;
}

}  // namespace marionette
