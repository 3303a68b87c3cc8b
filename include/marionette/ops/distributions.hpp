// marionette/ops/distributions.hpp: diagonal Gaussians for the VRNN (spec section 5): the
// reparameterized sample and the analytic KL divergence. Both are compositions of primitives, so
// their gradients come from ops already checked.
#pragma once
#include "../core/rng.hpp"
#include "elementwise.hpp"
#include "unary.hpp"

namespace marionette {

// Elementwise KL(q ‖ p) for q = N(mu_q, std_q²), p = N(mu_p, std_p²), all four the same shape:
//   KL = ½ (r + ((mu_q - mu_p) / std_p)² - 1 - log r),   r = (std_q / std_p)²
// the formula, and the order of operations, of torch.distributions.kl_divergence(Normal, Normal).
// Not reduced: the model averages it over the latent dimensions (spec 5).
template <class T>
Var<T> kl_diag_gaussian(const Var<T>& mu_q, const Var<T>& std_q, const Var<T>& mu_p, const Var<T>& std_p) {
  MARIONETTE_CHECK(std_q.shape() == mu_q.shape() && mu_p.shape() == mu_q.shape() && std_p.shape() == mu_q.shape(),
                   "kl_diag_gaussian: shapes differ: mu_q ", mu_q.shape(), ", std_q ", std_q.shape(), ", mu_p ",
                   mu_p.shape(), ", std_p ", std_p.shape());
  const Var<T> var_ratio = square(std_q / std_p);
  const Var<T> t1 = square((mu_q - mu_p) / std_p);
  return scale(var_ratio + t1 - T(1) - log(var_ratio), T(0.5));
}

// A sample mu + sd · eps with eps ~ N(0, 1) of mu's shape, drawn from `rng` in memory order
// (Tensor::normal), so a seeded Rng gives the same sample on every platform. Gradients flow to mu and sd.
template <class T>
Var<T> reparameterize(const Var<T>& mu, const Var<T>& sd, Rng& rng) {
  MARIONETTE_CHECK(sd.shape() == mu.shape(), "reparameterize: mu shape ", mu.shape(), " and std shape ", sd.shape(),
                   " differ");
  const Var<T> eps(Tensor<T>::normal(mu.shape(), rng));
  return mu + sd * eps;
}

}  // namespace marionette
