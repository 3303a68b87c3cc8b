// marionette/ops/loss.hpp: the reconstruction losses, mean-reduced to a scalar.
//
//   bce(pred, target)  binary cross-entropy as PyTorch 1.13's BCELoss (reduction='mean'), one fused op
//   mse(pred, target)  mean squared error, composed from sub, square and mean
//
// BCE, element i with p = pred[i], t = target[i], N elements (aten/src/ATen/native/Loss.cpp, 1.13):
//   loss_i = (t - 1) · max(log1p(-p), -100) - t · max(log(p), -100)        (the -100 clamp keeps p = 0, 1 finite)
//   loss   = Σ loss_i / N            (accumulated in double, per-thread partials summed in order)
//   dL/dp_i = dout · (p - t) / max((1 - p) · p, 1e-12) / N     PyTorch's binary_cross_entropy_backward: not the
//             derivative of the clamped forward at p = 0 or 1, but finite there (±1e12 · dout / N when
//             p and t disagree, 0 when they agree), and the exact derivative everywhere else.
//   dL/dt_i = dout · (max(log1p(-p), -100) - max(log(p), -100)) / N         the derivative of the forward above.
//             PyTorch uses -logit(p), equal wherever the clamp does not bind; at p = 0 or 1 it gives ±inf and
//             this gives ±100.
// As in PyTorch, every pred must lie in [0, 1] (a NaN fails this too); the target is not range-checked.
#pragma once
#include <algorithm>
#include <cmath>
#include <vector>

#include "../autograd/tape.hpp"
#include "../core/parallel.hpp"
#include "elementwise.hpp"
#include "reduce.hpp"
#include "unary.hpp"

namespace marionette {

namespace detail {
constexpr index_t kLossGrain = index_t(1) << 14;  // elements per thread chunk below which one thread runs
constexpr double kBceLogMin = -100;                // PyTorch's clamp of both logs
constexpr double kBceGradEps = 1e-12;              // PyTorch's EPSILON in binary_cross_entropy_backward

template <class T>
T bce_log(T p) {
  return std::max(std::log(p), T(kBceLogMin));
}
template <class T>
T bce_log1m(T p) {
  return std::max(std::log1p(-p), T(kBceLogMin));
}
}  // namespace detail

// Mean binary cross-entropy of probabilities `pred` against `target` (same shape).
template <class T>
Var<T> bce(const Var<T>& pred, const Var<T>& target) {
  MARIONETTE_CHECK(pred.shape() == target.shape(), "bce: pred shape ", pred.shape(), " and target shape ",
                   target.shape(), " differ");
  const index_t n = pred.numel();
  MARIONETTE_CHECK(n > 0, "bce: empty input of shape ", pred.shape());
  const T *pd = pred.value().data(), *td = target.value().data();
  const int chunks = parallel_chunks(n, detail::kLossGrain);
  std::vector<double> partial(std::size_t(chunks), 0.0);
  std::vector<index_t> first_bad(std::size_t(chunks), -1);
  parallel_for_chunks(0, n, detail::kLossGrain, [&](index_t b, index_t e, int c) {
    double s = 0;
    index_t bad = -1;
    for (index_t i = b; i < e; ++i) {
      const T p = pd[i], t = td[i];
      if (!(p >= T(0) && p <= T(1)) && bad < 0) bad = i;
      // (t - 1) · log1m(p) - t · log(p), skipping the term whose weight is exactly 0: both logs are
      // clamped finite, so the value is the same, and 0/1 occupancy targets need one log, not two.
      T l = T(0);
      if (t != T(1)) l += (t - T(1)) * detail::bce_log1m(p);
      if (t != T(0)) l -= t * detail::bce_log(p);
      s += double(l);
    }
    partial[std::size_t(c)] = s;
    first_bad[std::size_t(c)] = bad;
  });
  double total = 0;
  for (int c = 0; c < chunks; ++c) {
    MARIONETTE_CHECK(first_bad[std::size_t(c)] < 0, "bce: all elements of pred should be between 0 and 1, element ",
                     first_bad[std::size_t(c)], " of shape ", pred.shape(), " is ", pd[first_bad[std::size_t(c)]]);
    total += partial[std::size_t(c)];
  }
  Tensor<T> out = Tensor<T>::scalar(T(total / double(n)));
  return make_result<T>(std::move(out), "bce", {pred, target}, [pred, target, n](const Tensor<T>& dout) {
    const T go = dout[0], nt = T(n), eps = T(detail::kBceGradEps);
    const T *pd = pred.value().data(), *td = target.value().data();
    T* dp = needs_grad(pred) ? pred.grad_buffer().data() : nullptr;
    T* dt = needs_grad(target) ? target.grad_buffer().data() : nullptr;
    parallel_for(0, n, detail::kLossGrain, [&](index_t b, index_t e) {
      if (dp)
        for (index_t i = b; i < e; ++i) {
          const T p = pd[i];
          dp[i] += go * (p - td[i]) / std::max((T(1) - p) * p, eps) / nt;
        }
      if (dt)
        for (index_t i = b; i < e; ++i) dt[i] += go * (detail::bce_log1m(pd[i]) - detail::bce_log(pd[i])) / nt;
    });
  });
}

// Mean of (pred - target)² over all elements; both inputs get gradients.
template <class T>
Var<T> mse(const Var<T>& pred, const Var<T>& target) {
  MARIONETTE_CHECK(pred.shape() == target.shape(), "mse: pred shape ", pred.shape(), " and target shape ",
                   target.shape(), " differ");
  MARIONETTE_CHECK(pred.numel() > 0, "mse: empty input of shape ", pred.shape());
  return mean(square(pred - target));
}

}  // namespace marionette
