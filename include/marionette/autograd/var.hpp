// marionette/autograd/var.hpp: Var<T>, a tensor that remembers how it was made.
//
// A Var is a handle to a Node: the value, the gradient (allocated on first use, zero-filled), and, for
// results of ops recorded while grad mode is on, the input nodes plus a backward closure. The closure is
// registered by the op in the same function body that computes the forward (ops/*.hpp), receives the
// gradient of the node's output, and *adds* into its inputs' gradients, so fan-out accumulates.
// The recorded graph is the tape: backward() (tape.hpp) walks it in reverse topological order.
#pragma once
#include <functional>
#include <memory>
#include <string>
#include <type_traits>
#include <vector>

#include "../core/tensor.hpp"

namespace marionette {

template <class T>
struct Node {
  Tensor<T> value;
  Tensor<T> grad;  // undefined until something flows into it
  bool requires_grad = false;
  bool retain_grad = false;  // keep this non-leaf node's grad after backward
  const char* op = "leaf";
  std::string name;  // parameter name, if any
  std::vector<std::shared_ptr<Node<T>>> inputs;
  std::function<void(const Tensor<T>& dout)> backward_fn;

  bool is_leaf() const { return !backward_fn; }
  // The gradient buffer, allocated zero-filled on first use.
  Tensor<T>& grad_buffer() {
    if (!grad.defined()) grad = Tensor<T>::zeros(value.shape());
    return grad;
  }
};

namespace detail {
inline bool& grad_mode_flag() {
  thread_local bool enabled = true;
  return enabled;
}
}  // namespace detail

inline bool grad_enabled() { return detail::grad_mode_flag(); }

// While a NoGrad object lives, ops record nothing (no inputs kept, no closures): inference and
// finite-difference evaluations cost no graph memory.
class NoGrad {
 public:
  NoGrad() : prev_(detail::grad_mode_flag()) { detail::grad_mode_flag() = false; }
  ~NoGrad() { detail::grad_mode_flag() = prev_; }
  NoGrad(const NoGrad&) = delete;
  NoGrad& operator=(const NoGrad&) = delete;

 private:
  bool prev_;
};

template <class T>
class Var {
 public:
  using Scalar = T;
  Var() = default;
  explicit Var(Tensor<T> value, bool requires_grad = false) : n_(std::make_shared<Node<T>>()) {
    n_->value = std::move(value);
    n_->requires_grad = requires_grad;
  }
  static Var parameter(Tensor<T> value, std::string name = {}) {
    Var v(std::move(value), true);
    v.n_->name = std::move(name);
    return v;
  }

  bool defined() const { return n_ != nullptr; }
  const Tensor<T>& value() const { return n_->value; }
  Tensor<T>& value() { return n_->value; }
  const Shape& shape() const { return n_->value.shape(); }
  index_t dim(int i) const { return n_->value.dim(i); }
  index_t numel() const { return n_->value.numel(); }
  int rank() const { return n_->value.rank(); }
  T item() const { return n_->value.item(); }
  bool requires_grad() const { return n_ && n_->requires_grad; }
  void set_requires_grad(bool r) { n_->requires_grad = r; }
  void retain_grad() { n_->retain_grad = true; }
  // The accumulated gradient; undefined if nothing has flowed into this Var.
  const Tensor<T>& grad() const { return n_->grad; }
  // Handle semantics: a const Var still names a mutable node (as a const shared_ptr does).
  Tensor<T>& grad_buffer() const { return n_->grad_buffer(); }
  bool has_grad() const { return n_->grad.defined(); }
  // Sets the gradient to zero (keeping its buffer) or drops it (release = true).
  void zero_grad(bool release = false) {
    if (release) n_->grad = Tensor<T>();
    else if (n_->grad.defined()) n_->grad.fill(T(0));
  }
  // A new leaf that shares the value but not the history.
  Var detach() const { return Var(n_->value, false); }
  const std::string& name() const { return n_->name; }
  const char* op() const { return n_->op; }
  Node<T>* node() const { return n_.get(); }
  const std::shared_ptr<Node<T>>& node_ptr() const { return n_; }

  // Reverse-mode sweep from this Var (see tape.hpp).
  void backward(bool retain_graph = false);
  void backward(const Tensor<T>& dout, bool retain_graph = false);

 private:
  std::shared_ptr<Node<T>> n_;
};

// Records an op's result. If grad mode is on and any input requires grad, the result keeps the inputs
// and the closure; otherwise it is a plain constant. Ops call this once, after computing `out`:
//   return make_result<T>(std::move(out), "relu", {x}, [x, ...](const Tensor<T>& dout) { ... });
// make_result_list is the same for a runtime list of inputs (concat, stack); both record through
// record_result, whose inputs are any range of Var<T>.
template <class T, class F, class Inputs>
Var<T> record_result(Tensor<T> out, const char* op, const Inputs& inputs, F&& backward) {
  Var<T> r(std::move(out), false);
  if (!grad_enabled()) return r;
  bool any = false;
  for (const auto& in : inputs) any = any || in.requires_grad();
  if (!any) return r;
  Node<T>* n = r.node();
  n->requires_grad = true;
  n->op = op;
  for (const auto& in : inputs)
    if (in.requires_grad()) n->inputs.push_back(in.node_ptr());
  n->backward_fn = std::forward<F>(backward);
  return r;
}
template <class T, class F>
Var<T> make_result(Tensor<T> out, const char* op, std::initializer_list<Var<T>> inputs, F&& backward) {
  return record_result<T>(std::move(out), op, inputs, std::forward<F>(backward));
}
template <class T, class F>
Var<T> make_result_list(Tensor<T> out, const char* op, const std::vector<Var<T>>& inputs, F&& backward) {
  return record_result<T>(std::move(out), op, inputs, std::forward<F>(backward));
}

namespace detail {
// For fused kernels that can either accumulate into a gradient or, when nothing has flowed into v yet,
// write it without reading: `fresh` is set and the buffer is left uninitialised, which saves the zero
// fill and a read of the whole buffer (the memory-bound ops use it).
template <class T>
T* grad_for_overwrite(const Var<T>& v, bool& fresh) {
  Node<T>* n = v.node();
  fresh = !n->grad.defined();
  if (fresh) n->grad = Tensor<T>(n->value.shape());
  return n->grad.data();
}

// Fast kernels are float-only; double (and any type under MARIONETTE_FORCE_REFERENCE) uses the
// reference kernels.
template <class T>
constexpr bool use_fast_kernels() {
#ifdef MARIONETTE_FORCE_REFERENCE
  return false;
#else
  return std::is_same_v<T, float>;
#endif
}
}  // namespace detail

// Inside a backward closure: true if gradient must flow to v.
template <class T>
bool needs_grad(const Var<T>& v) {
  return v.defined() && v.requires_grad();
}

}  // namespace marionette
