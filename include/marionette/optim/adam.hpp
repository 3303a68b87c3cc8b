// marionette/optim/adam.hpp: Adam with torch.optim.Adam's semantics (amsgrad = False, maximize = False).
//
// Per parameter p with gradient g, at its own step count t (incremented before use):
//   g     = g + weight_decay * p                  (L2, only if weight_decay != 0; not AdamW)
//   m     = beta1 * m + (1 - beta1) * g
//   v     = beta2 * v + (1 - beta2) * g * g
//   m_hat = m / (1 - beta1^t),  v_hat = v / (1 - beta2^t)
//   p     = p - lr * m_hat / (sqrt(v_hat) + eps)  (eps added after the square root)
// PyTorch evaluates the last line as p -= (lr / bc1) * m / (sqrt(v) / sqrt(bc2) + eps) with the bias
// corrections in double; so does this. Parameters with no gradient (never reached, or released by
// zero_grad()) are skipped entirely: their moments and step count do not advance, as in PyTorch.
//
// Spec 6.2: the reference re-creates Adam at every epoch, i.e. it calls reset() and set_lr() per epoch.
// The state (options, per-parameter step and moments) is public through state()/options() so that
// io/checkpoint.hpp can persist it; this header does not depend on cereal.
#pragma once
#include <cmath>
#include <cstdint>
#include <vector>

#include "../autograd/var.hpp"
#include "../core/error.hpp"

namespace marionette::optim {

struct AdamOptions {
  double lr = 1e-3;
  double beta1 = 0.9;
  double beta2 = 0.999;
  double eps = 1e-8;
  double weight_decay = 0;
};

template <class T>
struct AdamParamState {
  std::int64_t step = 0;  // 0: never stepped, moments undefined
  Tensor<T> exp_avg;      // m, same shape as the parameter
  Tensor<T> exp_avg_sq;   // v
};

template <class T>
class Adam {
 public:
  explicit Adam(std::vector<Var<T>> params, AdamOptions opt = {}) : params_(std::move(params)), opt_(opt) {
    check_options(opt_);
    for (std::size_t i = 0; i < params_.size(); ++i)
      MARIONETTE_CHECK(params_[i].defined(), "Adam: parameter #", i, " is undefined");
    state_.resize(params_.size());
  }

  void step() {
    const T b1 = T(opt_.beta1), b2 = T(opt_.beta2), wd = T(opt_.weight_decay), eps = T(opt_.eps);
    const T one_minus_b1 = T(1 - opt_.beta1), one_minus_b2 = T(1 - opt_.beta2);
    for (std::size_t i = 0; i < params_.size(); ++i) {
      Var<T>& p = params_[i];
      if (!p.has_grad()) continue;
      AdamParamState<T>& s = state_[i];
      if (s.step == 0) {
        s.exp_avg = Tensor<T>::zeros(p.shape());
        s.exp_avg_sq = Tensor<T>::zeros(p.shape());
      }
      ++s.step;
      const double bc1 = 1 - std::pow(opt_.beta1, double(s.step));
      const double bc2 = 1 - std::pow(opt_.beta2, double(s.step));
      const T step_size = T(opt_.lr / bc1), bc2_sqrt = T(std::sqrt(bc2));
      T* w = p.value().data();
      const T* g = p.grad().data();
      T* m = s.exp_avg.data();
      T* v = s.exp_avg_sq.data();
      for (index_t j = 0, n = p.numel(); j < n; ++j) {
        T gj = g[j];
        if (opt_.weight_decay != 0) gj += wd * w[j];
        m[j] = b1 * m[j] + one_minus_b1 * gj;
        v[j] = b2 * v[j] + one_minus_b2 * gj * gj;
        w[j] -= step_size * (m[j] / (std::sqrt(v[j]) / bc2_sqrt + eps));  // addcdiv_ order
      }
    }
  }

  // Clears the gradients of every parameter (release = true drops them, as set_to_none).
  void zero_grad(bool release = true) {
    for (auto& p : params_) p.zero_grad(release);
  }
  // Forgets the moments and step counts, as a freshly constructed Adam (spec 6.2's per-epoch restart).
  void reset() {
    for (auto& s : state_) s = AdamParamState<T>();
  }
  void set_lr(double lr) {
    MARIONETTE_CHECK(lr >= 0, "Adam: learning rate ", lr, " is negative");
    opt_.lr = lr;
  }
  double lr() const { return opt_.lr; }
  const AdamOptions& options() const { return opt_; }
  void set_options(const AdamOptions& opt) {
    check_options(opt);
    opt_ = opt;
  }

  const std::vector<Var<T>>& params() const { return params_; }
  // State per parameter, index-aligned with params(). Loading code may replace entries, keeping shapes.
  const std::vector<AdamParamState<T>>& state() const { return state_; }
  std::vector<AdamParamState<T>>& state() { return state_; }

 private:
  static void check_options(const AdamOptions& o) {
    MARIONETTE_CHECK(o.lr >= 0, "Adam: learning rate ", o.lr, " is negative");
    MARIONETTE_CHECK(o.beta1 >= 0 && o.beta1 < 1 && o.beta2 >= 0 && o.beta2 < 1, "Adam: betas (", o.beta1, ", ",
                     o.beta2, ") must be in [0, 1)");
    MARIONETTE_CHECK(o.eps >= 0, "Adam: eps ", o.eps, " is negative");
    MARIONETTE_CHECK(o.weight_decay >= 0, "Adam: weight_decay ", o.weight_decay, " is negative");
  }

  std::vector<Var<T>> params_;
  AdamOptions opt_;
  std::vector<AdamParamState<T>> state_;
};

}  // namespace marionette::optim
