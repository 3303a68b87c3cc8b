// marionette/optim/schedule.hpp: spec 6.2's step learning-rate schedule and gradient-norm clipping.
#pragma once
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "../autograd/var.hpp"
#include "../core/error.hpp"

namespace marionette::optim {

// lr for epochs [0, first_decay), lr * first_factor (1/4) from first_decay, lr * second_factor (1/10)
// from second_decay. Epochs count from 0, as the reference's loop. Stage 2 keeps a constant rate:
// StepSchedule::constant(lr).
struct StepSchedule {
  static constexpr std::int64_t kNever = std::numeric_limits<std::int64_t>::max();

  double base_lr = 4e-4;
  std::int64_t first_decay = kNever;
  std::int64_t second_decay = kNever;
  double first_factor = 0.25;
  double second_factor = 0.1;

  static StepSchedule constant(double lr) { return StepSchedule{lr, kNever, kNever}; }

  // The multiplier of base_lr at `epoch` (1, 1/4 or 1/10); the reference divides its clip norm by it too.
  double factor_at(std::int64_t epoch) const {
    MARIONETTE_CHECK(first_decay <= second_decay, "StepSchedule: first decay at epoch ", first_decay,
                     " comes after the second at ", second_decay);
    if (epoch >= second_decay) return second_factor;
    if (epoch >= first_decay) return first_factor;
    return 1.0;
  }
  double lr_at(std::int64_t epoch) const { return base_lr * factor_at(epoch); }
};

// torch.nn.utils.clip_grad_norm_: the norm of all gradients taken together (parameters without a
// gradient are skipped), and if it exceeds max_norm every gradient is scaled by
// max_norm / (total_norm + 1e-6). Returns the total norm before clipping. norm_type may be
// infinity (max |g|). The sum of powers is accumulated in double. As PyTorch with
// error_if_nonfinite = false, a non-finite total norm still scales the gradients (by 0 or NaN); check
// the returned norm if that matters.
template <class T>
double clip_grad_norm(const std::vector<Var<T>>& params, double max_norm, double norm_type = 2.0) {
  MARIONETTE_CHECK(max_norm >= 0, "clip_grad_norm: max_norm ", max_norm, " is negative");
  MARIONETTE_CHECK(norm_type > 0, "clip_grad_norm: norm_type ", norm_type, " must be positive");
  const bool inf_norm = std::isinf(norm_type);
  double acc = 0;
  bool any = false;
  for (const auto& p : params) {
    if (!p.defined() || !p.has_grad()) continue;
    any = true;
    for (T g : p.grad()) {
      const double a = std::abs(double(g));
      if (inf_norm) acc = (a > acc || std::isnan(a)) ? a : acc;
      else acc += norm_type == 2.0 ? a * a : std::pow(a, norm_type);
    }
  }
  if (!any) return 0.0;
  const double total = inf_norm ? acc : (norm_type == 2.0 ? std::sqrt(acc) : std::pow(acc, 1.0 / norm_type));
  const double coef = max_norm / (total + 1e-6);
  if (coef < 1.0 || std::isnan(coef)) {
    const T c = T(coef);
    for (const auto& p : params)
      if (p.defined() && p.has_grad())
        for (T& g : p.grad_buffer()) g *= c;
  }
  return total;
}

}  // namespace marionette::optim
