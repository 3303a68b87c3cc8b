// marionette/model/affinity.hpp: the learned affinity of Neural Marionette (spec 3.1, paper Eq. 12).
//
// Not a network: one free parameter P of shape (N, K, K-1), N = 2, initialised to ones, shared by the
// whole dataset. Each row of each A_n is a softmax over the K-1 *other* keypoints, with a zero
// diagonal inserted: A_n[i, j] = W_n[i, j] for j < i, W_n[i, j-1] for j > i, A_n[i, i] = 0. The
// combined affinity is the elementwise max over n (Eq. 12). A_n is not symmetric.
#pragma once
#include <vector>

#include "../nn/module.hpp"
#include "../ops/reduce.hpp"
#include "../ops/shape.hpp"
#include "../ops/softmax.hpp"

namespace marionette::model {

template <class T>
class Affinity : public nn::Module<T> {
 public:
  Var<T> logits;  // (N, K, K-1)

  explicit Affinity(int K, int N = 2) : nn::Module<T>("Affinity"), K_(K), N_(N) {
    MARIONETTE_CHECK(K >= 2 && N >= 1, "Affinity: needs K >= 2 and N >= 1, got K = ", K, ", N = ", N);
    logits = this->register_parameter("logits", Var<T>::parameter(Tensor<T>::ones({N, K, K - 1})));
    // Gather map from the (K, K) layout into [W_n rows flattened, one zero slot at the end].
    const index_t zero_slot = index_t(K) * (K - 1);
    for (int i = 0; i < K; ++i)
      for (int j = 0; j < K; ++j)
        gather_.push_back(j == i ? zero_slot : index_t(i) * (K - 1) + (j < i ? j : j - 1));
  }
  int keypoints() const { return K_; }
  int decompositions() const { return N_; }

  // (N, K, K): the decomposed affinities A_n.
  Var<T> decomposed() const {
    Var<T> w = reshape(softmax(logits, 2), {N_, index_t(K_) * (K_ - 1)});
    Var<T> zero(Tensor<T>::zeros({N_, 1}));
    return reshape(index_select(concat<T>({w, zero}, 1), 1, gather_), {N_, K_, K_});
  }
  // (K, K): A = max_n A_n (Eq. 12).
  Var<T> combined() const { return max(decomposed(), 0); }

 private:
  int K_, N_;
  std::vector<index_t> gather_;
};

}  // namespace marionette::model
