// marionette/autograd/tape.hpp: the reverse sweep.
//
// backward() orders the recorded graph topologically from the output (iterative DFS, so deep graphs
// such as a GRU unrolled over many steps do not overflow the stack), seeds the output's gradient, and
// calls each node's closure once, after every consumer of that node has added its contribution.
// Unless retain_graph is set, each closure and its saved tensors are released as soon as it has run,
// gradients of non-leaf nodes are dropped, and the node itself (with its value) is let go unless the
// caller still holds it; so a training step's activations are freed by backward itself, progressively,
// and memory does not grow over steps.
#pragma once
#include <unordered_set>
#include <utility>
#include <vector>

#include "var.hpp"

namespace marionette {

namespace detail {
// Holds shared_ptrs: releasing a node's closure during the sweep must not free nodes still to visit.
template <class T>
std::vector<std::shared_ptr<Node<T>>> topo_order(const std::shared_ptr<Node<T>>& root) {
  std::vector<std::shared_ptr<Node<T>>> order;
  std::unordered_set<Node<T>*> seen;
  std::vector<std::pair<std::shared_ptr<Node<T>>, std::size_t>> stack{{root, 0}};
  seen.insert(root.get());
  while (!stack.empty()) {
    auto& [n, i] = stack.back();
    if (i < n->inputs.size()) {
      std::shared_ptr<Node<T>> c = n->inputs[i++];
      if (c->requires_grad && seen.insert(c.get()).second) stack.push_back({std::move(c), 0});
    } else {
      order.push_back(n);
      stack.pop_back();
    }
  }
  return order;  // inputs before consumers; walk it backwards
}
}  // namespace detail

template <class T>
void Var<T>::backward(const Tensor<T>& dout, bool retain_graph) {
  MARIONETTE_CHECK(defined(), "backward: undefined Var");
  MARIONETTE_CHECK(requires_grad(), "backward: the Var does not require grad (no parameter reached it)");
  MARIONETTE_CHECK(dout.shape() == shape(), "backward: seed gradient of shape ", dout.shape(),
                   " for output of shape ", shape());
  std::vector<std::shared_ptr<Node<T>>> order = detail::topo_order(n_);
  n_->grad_buffer().add_(dout);
  for (auto it = order.rbegin(); it != order.rend(); ++it) {
    Node<T>* n = it->get();
    if (n->is_leaf()) continue;
    if (n->grad.defined()) n->backward_fn(n->grad);
    if (!retain_graph) {
      n->backward_fn = nullptr;  // frees what the op saved for backward
      n->inputs.clear();
      n->requires_grad = false;  // the node is now a constant
      if (!n->retain_grad) n->grad = Tensor<T>();
      // Nothing still to visit needs this node (its consumers ran before it, and it no longer holds its
      // inputs), so drop the sweep's reference: its value (an activation) is freed now unless the caller
      // holds the Var, instead of at the end of backward. This is what keeps the peak of a training step
      // near the forward's saved activations.
      it->reset();
    }
  }
}

template <class T>
void Var<T>::backward(bool retain_graph) {
  MARIONETTE_CHECK(defined() && numel() == 1, "backward: output of shape ", shape(),
                   " is not a scalar; pass a seed gradient");
  backward(Tensor<T>::ones(shape()), retain_graph);
}

}  // namespace marionette
