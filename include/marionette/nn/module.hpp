// marionette/nn/module.hpp: the Module base class, named parameters and submodules.
//
// A Module owns parameters (Var<T>::parameter leaves) and buffers (plain tensors saved with the
// weights but never trained, e.g. running statistics), each under a local name, and refers to child
// modules by name. Names compose with dots: a parameter "weight" of child "conv1" of child "enc" is
// "enc.conv1.weight". The order is PyTorch's state_dict order: a module's own entries in registration
// order, then each child's, depth-first in registration order. So it is deterministic, and a PyTorch
// state_dict of the same architecture lists the same names in the same order.
//
//   template <class T> struct Mlp : nn::Module<T> {
//     nn::Linear<T> fc1, fc2;
//     Mlp(Rng& rng) : nn::Module<T>("Mlp"), fc1(rng, 3, 16), fc2(rng, 16, 1) {
//       this->register_module("fc1", fc1);
//       this->register_module("fc2", fc2);
//     }
//     Var<T> forward(const Var<T>& x) { return fc2(tanh(fc1(x))); }
//   };
//
// Children are held by pointer, so a Module can be neither copied nor moved (a moved parent would point
// into the moved-from object). Build modules in place (member initialisers, std::make_unique); copy
// *values* between two modules of the same structure with copy_parameters_from().
//
// Parameters are handles: registering keeps a handle to the same node as the member Var, and loading
// or copying writes into the existing value buffers, so the members stay valid. Do not reassign a
// registered member Var (the registry would keep the old one).
//
// Why not one contiguous parameter block (STYLE.md 3.6): Tensor has no offset into a shared buffer, so
// parameters cannot be views of one allocation without changing core/tensor.hpp. The optimizer and the
// checkpoint iterate over the parameter list instead, which costs one loop level and nothing else.
#pragma once
#include <algorithm>
#include <string>
#include <unordered_set>
#include <utility>
#include <vector>

#include "../autograd/var.hpp"
#include "../core/error.hpp"

namespace marionette::nn {

template <class T>
class Module {
 public:
  explicit Module(std::string type_name = "Module") : type_name_(std::move(type_name)) {}
  virtual ~Module() = default;
  Module(const Module&) = delete;
  Module& operator=(const Module&) = delete;
  Module(Module&&) = delete;
  Module& operator=(Module&&) = delete;

  // The class name written into checkpoints ("Linear", "Conv3d", ...).
  const std::string& type_name() const { return type_name_; }

  // ---- registration ------------------------------------------------------------------------------
  // Registers `v` under `name` and returns the registered handle. `v` must be a defined leaf; it is made
  // to require grad (a parameter is trainable until frozen with set_requires_grad(false)).
  Var<T>& register_parameter(const std::string& name, Var<T> v) {
    check_new_name(name);
    MARIONETTE_CHECK(v.defined(), type_name_, ": register_parameter('", name, "'): undefined Var");
    MARIONETTE_CHECK(v.node()->is_leaf(), type_name_, ": register_parameter('", name,
                     "'): a parameter must be a leaf, not the result of op '", v.op(), "'");
    v.set_requires_grad(true);
    if (v.node()->name.empty()) v.node()->name = name;
    params_.emplace_back(name, std::move(v));
    return params_.back().second;
  }
  // A buffer is state that is saved and copied with the parameters but not trained.
  Tensor<T>& register_buffer(const std::string& name, Tensor<T> t) {
    check_new_name(name);
    MARIONETTE_CHECK(t.defined(), type_name_, ": register_buffer('", name, "'): undefined tensor");
    buffers_.emplace_back(name, std::move(t));
    return buffers_.back().second;
  }
  // `m` must outlive this module (normally it is a member of it).
  Module& register_module(const std::string& name, Module& m) {
    check_new_name(name);
    MARIONETTE_CHECK(&m != this, type_name_, ": register_module('", name, "'): a module cannot contain itself");
    children_.emplace_back(name, &m);
    return m;
  }

  // ---- traversal ---------------------------------------------------------------------------------
  // Every parameter with its dotted name. A parameter shared by two submodules appears once, under the
  // first name (as in PyTorch), so the optimizer steps it once.
  std::vector<std::pair<std::string, Var<T>>> named_parameters() const {
    std::vector<std::pair<std::string, Var<T>>> out;
    std::unordered_set<const Node<T>*> seen;
    visit("", [&](const std::string& prefix, const Module& m) {
      for (const auto& [n, v] : m.params_)
        if (seen.insert(v.node()).second) out.emplace_back(prefix + n, v);
    });
    return out;
  }
  std::vector<Var<T>> parameters() const {
    std::vector<Var<T>> out;
    for (auto& nv : named_parameters()) out.push_back(std::move(nv.second));
    return out;
  }
  // Buffers by dotted name; the tensors share storage with the module's.
  std::vector<std::pair<std::string, Tensor<T>>> named_buffers() const {
    std::vector<std::pair<std::string, Tensor<T>>> out;
    visit("", [&](const std::string& prefix, const Module& m) {
      for (const auto& [n, t] : m.buffers_) out.emplace_back(prefix + n, t);
    });
    return out;
  }
  // This module ("" name) and every descendant, depth-first, with dotted paths.
  std::vector<std::pair<std::string, const Module*>> named_modules() const {
    std::vector<std::pair<std::string, const Module*>> out;
    visit("", [&](const std::string& prefix, const Module& m) {
      out.emplace_back(prefix.empty() ? prefix : prefix.substr(0, prefix.size() - 1), &m);
    });
    return out;
  }
  const std::vector<std::pair<std::string, Module*>>& children() const { return children_; }

  // Total number of scalar parameters (shared parameters counted once).
  index_t num_parameters() const {
    index_t n = 0;
    for (const auto& [name, v] : named_parameters()) n += v.numel();
    return n;
  }

  // ---- training state ----------------------------------------------------------------------------
  // Clears every parameter's gradient. release = true (the default, as PyTorch's set_to_none) drops
  // the buffers, so the optimizer skips parameters that received no gradient in the next step;
  // release = false keeps them, zero-filled.
  void zero_grad(bool release = true) {
    for (auto& v : parameters()) v.zero_grad(release);
  }
  // Freezes (false) or unfreezes (true) every parameter.
  void set_requires_grad(bool r) {
    for (auto& v : parameters()) v.set_requires_grad(r);
  }
  void train(bool on = true) {
    visit_mut([&](Module& m) { m.training_ = on; });
  }
  void eval() { train(false); }
  bool is_training() const { return training_; }

  // Copies parameter and buffer values from `src`, which must have the same names and shapes (e.g. a
  // second instance of the same class). The destination buffers are written in place.
  void copy_parameters_from(const Module& src) {
    auto dp = named_parameters(), sp = src.named_parameters();
    auto db = named_buffers(), sb = src.named_buffers();
    check_same_structure("parameter", dp, sp, [](const Var<T>& v) { return v.shape(); });
    check_same_structure("buffer", db, sb, [](const Tensor<T>& t) { return t.shape(); });
    for (std::size_t i = 0; i < dp.size(); ++i) {
      const Tensor<T>& s = sp[i].second.value();
      std::copy(s.begin(), s.end(), dp[i].second.value().begin());
    }
    for (std::size_t i = 0; i < db.size(); ++i) std::copy(sb[i].second.begin(), sb[i].second.end(), db[i].second.begin());
  }

 protected:
  bool training_ = true;

 private:
  void check_new_name(const std::string& name) const {
    MARIONETTE_CHECK(!name.empty() && name.find('.') == std::string::npos, type_name_, ": bad name '", name,
                     "' (names must be non-empty and contain no '.')");
    auto taken = [&](const auto& list) {
      for (const auto& e : list)
        if (e.first == name) return true;
      return false;
    };
    MARIONETTE_CHECK(!taken(params_) && !taken(buffers_) && !taken(children_), type_name_, ": name '", name,
                     "' is already registered");
  }
  // Depth-first, each module once (a module registered twice is visited under its first path).
  template <class F>
  void visit(const std::string& prefix, F&& f) const {
    std::unordered_set<const Module*> seen;
    visit_rec(prefix, f, seen);
  }
  template <class F>
  void visit_rec(const std::string& prefix, F& f, std::unordered_set<const Module*>& seen) const {
    if (!seen.insert(this).second) return;
    f(prefix, *this);
    for (const auto& [n, c] : children_) c->visit_rec(prefix + n + ".", f, seen);
  }
  template <class F>
  void visit_mut(F&& f) {
    visit("", [&](const std::string&, const Module& m) { f(const_cast<Module&>(m)); });
  }
  template <class E, class ShapeOf>
  void check_same_structure(const char* what, const std::vector<std::pair<std::string, E>>& dst,
                            const std::vector<std::pair<std::string, E>>& src, ShapeOf shape_of) const {
    MARIONETTE_CHECK(dst.size() == src.size(), "copy_parameters_from: ", type_name_, " has ", dst.size(), " ", what,
                     "s, the source has ", src.size());
    for (std::size_t i = 0; i < dst.size(); ++i) {
      MARIONETTE_CHECK(dst[i].first == src[i].first, "copy_parameters_from: ", what, " #", i, " is '", dst[i].first,
                       "' here and '", src[i].first, "' in the source");
      MARIONETTE_CHECK(shape_of(dst[i].second) == shape_of(src[i].second), "copy_parameters_from: ", what, " '",
                       dst[i].first, "' has shape ", shape_of(dst[i].second), " here and ",
                       shape_of(src[i].second), " in the source");
    }
  }

  std::string type_name_;
  std::vector<std::pair<std::string, Var<T>>> params_;
  std::vector<std::pair<std::string, Tensor<T>>> buffers_;
  std::vector<std::pair<std::string, Module*>> children_;
};

}  // namespace marionette::nn
