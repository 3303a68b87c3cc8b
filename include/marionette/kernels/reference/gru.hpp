// marionette/kernels/reference/gru.hpp: one GRU cell step, plain loops (the spec for the fast kernel in
// kernels/cpu/gru.hpp). Spec 5: the dynamics module's recurrence is GRUCell(4K + Z, 512).
//
// torch.nn.GRUCell, gates stacked as rows [r; z; n] of the weights (each block H rows):
//   r  = sigmoid(W_ir x + b_ir + W_hr h + b_hr)
//   z  = sigmoid(W_iz x + b_iz + W_hz h + b_hz)
//   hn = W_hn h + b_hn
//   n  = tanh(W_in x + b_in + r * hn)
//   h' = (1 - z) * n + z * h
// Forward caches r, z, n, hn for backward. With g = dL/dh':
//   dn = g (1 - z)            dz = g (h - n)             dh += g z
//   dan = dn (1 - n^2)        dar = dan hn r (1 - r)     daz = dz z (1 - z)
//   dgi = [dar; daz; dan]     dgh = [dar; daz; dan r]    (the gradients of W_i* x + b_i*, W_h* h + b_h*)
//   dx += dgi W_ih   dW_ih += dgi^T x   db_ih += sum_b dgi   dh += dgh W_hh   dW_hh += dgh^T h   db_hh += sum_b dgh
// Buffers (row-major): x, dx (B, I); h, dh, h_new, dh_new (B, H); w_ih, dw_ih (3H, I); w_hh, dw_hh (3H, H);
// b_ih, b_hh, db_ih, db_hh (3H); saved (4, B, H) = r, z, n, hn. Biases may be null (absent); a null
// gradient pointer is not computed. Backward ACCUMULATES (+=) into every gradient.
#pragma once
#include <cmath>
#include <vector>

#include "../../config.hpp"

namespace marionette::kernels::ref {

struct GruShape {
  index_t B = 0, I = 0, H = 0;  // batch, input size, hidden size
};

template <class T>
T gru_sigmoid(T v) {
  return T(1) / (T(1) + std::exp(-v));
}

template <class T>
void gru_cell_forward(T* h_new, T* saved, const T* x, const T* h, const T* w_ih, const T* w_hh, const T* b_ih,
                      const T* b_hh, const GruShape& s) {
  const index_t B = s.B, I = s.I, H = s.H;
  T* r = saved;
  T* z = saved + B * H;
  T* n = saved + 2 * B * H;
  T* hn = saved + 3 * B * H;
  for (index_t b = 0; b < B; ++b) {
    for (index_t j = 0; j < H; ++j) {
      T gi[3], gh[3];  // W_i* x + b_i* and W_h* h + b_h* for the gates r, z, n of hidden unit j
      for (int g = 0; g < 3; ++g) {
        const index_t row = g * H + j;
        T si = b_ih ? b_ih[row] : T(0), sh = b_hh ? b_hh[row] : T(0);
        for (index_t k = 0; k < I; ++k) si += w_ih[row * I + k] * x[b * I + k];
        for (index_t k = 0; k < H; ++k) sh += w_hh[row * H + k] * h[b * H + k];
        gi[g] = si;
        gh[g] = sh;
      }
      const index_t o = b * H + j;
      r[o] = gru_sigmoid(gi[0] + gh[0]);
      z[o] = gru_sigmoid(gi[1] + gh[1]);
      hn[o] = gh[2];
      n[o] = std::tanh(gi[2] + r[o] * gh[2]);
      h_new[o] = (T(1) - z[o]) * n[o] + z[o] * h[o];
    }
  }
}

template <class T>
void gru_cell_backward(T* dx, T* dh, T* dw_ih, T* dw_hh, T* db_ih, T* db_hh, const T* dh_new, const T* saved,
                       const T* x, const T* h, const T* w_ih, const T* w_hh, const GruShape& s) {
  const index_t B = s.B, I = s.I, H = s.H;
  const T* r = saved;
  const T* z = saved + B * H;
  const T* n = saved + 2 * B * H;
  const T* hn = saved + 3 * B * H;
  // The gate pre-activation gradients, (B, 3H) each.
  std::vector<T> dgi(std::size_t(B * 3 * H)), dgh(std::size_t(B * 3 * H));
  for (index_t b = 0; b < B; ++b) {
    for (index_t j = 0; j < H; ++j) {
      const index_t o = b * H + j;
      const T g = dh_new[o];
      const T dn = g * (T(1) - z[o]), dz = g * (h[o] - n[o]);
      const T dan = dn * (T(1) - n[o] * n[o]);
      const T dar = dan * hn[o] * r[o] * (T(1) - r[o]);
      const T daz = dz * z[o] * (T(1) - z[o]);
      T* gi = dgi.data() + b * 3 * H;
      T* gh = dgh.data() + b * 3 * H;
      gi[j] = dar;
      gi[H + j] = daz;
      gi[2 * H + j] = dan;
      gh[j] = dar;
      gh[H + j] = daz;
      gh[2 * H + j] = dan * r[o];
      if (dh) dh[o] += g * z[o];
    }
  }
  for (index_t b = 0; b < B; ++b) {
    const T* gi = dgi.data() + b * 3 * H;
    const T* gh = dgh.data() + b * 3 * H;
    for (index_t row = 0; row < 3 * H; ++row) {
      if (db_ih) db_ih[row] += gi[row];
      if (db_hh) db_hh[row] += gh[row];
      for (index_t k = 0; k < I; ++k) {
        if (dx) dx[b * I + k] += gi[row] * w_ih[row * I + k];
        if (dw_ih) dw_ih[row * I + k] += gi[row] * x[b * I + k];
      }
      for (index_t k = 0; k < H; ++k) {
        if (dh) dh[b * H + k] += gh[row] * w_hh[row * H + k];
        if (dw_hh) dw_hh[row * H + k] += gh[row] * h[b * H + k];
      }
    }
  }
}

}  // namespace marionette::kernels::ref
