// marionette/core/tensor.hpp: a dense, contiguous, row-major tensor templated on its scalar type.
//
// Tensor<T> is a shape plus a shared, 64-byte aligned buffer. Copies share the buffer (like a
// shared_ptr); clone() copies the data. Every tensor is contiguous: ops that change the layout
// (permute, slice, concat) write a new tensor, which keeps every kernel a plain loop over memory.
// reshape() shares the buffer. Use float for speed and double for gradient checks.
#pragma once
#include <Eigen/Core>
#include <algorithm>
#include <initializer_list>
#include <memory>
#include <vector>

#include "error.hpp"
#include "rng.hpp"
#include "shape.hpp"
#include "storage.hpp"

namespace marionette {

template <class T>
class Tensor {
 public:
  using Scalar = T;
  using RowMatrix = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

  Tensor() = default;  // undefined (no storage); defined() is false
  explicit Tensor(const Shape& shape) : shape_(shape), storage_(std::make_shared<Storage<T>>(shape.numel())) {}

  static Tensor empty(const Shape& s) { return Tensor(s); }
  static Tensor zeros(const Shape& s) { Tensor t(s); t.fill(T(0)); return t; }
  static Tensor ones(const Shape& s) { return full(s, T(1)); }
  static Tensor full(const Shape& s, T v) { Tensor t(s); t.fill(v); return t; }
  static Tensor scalar(T v) { return full(Shape{}, v); }
  static Tensor from(const Shape& s, const std::vector<T>& values) {
    MARIONETTE_CHECK(index_t(values.size()) == s.numel(), "Tensor::from: ", values.size(),
                     " values for shape ", s);
    Tensor t(s);
    std::copy(values.begin(), values.end(), t.data());
    return t;
  }
  // i.i.d. uniform in [lo, hi) / normal(mean, std), drawn in memory order from `rng`.
  static Tensor uniform(const Shape& s, Rng& rng, double lo = -1, double hi = 1) {
    Tensor t(s);
    for (index_t i = 0; i < t.numel(); ++i) t.data()[i] = T(rng.uniform(lo, hi));
    return t;
  }
  static Tensor normal(const Shape& s, Rng& rng, double mean = 0, double std = 1) {
    Tensor t(s);
    for (index_t i = 0; i < t.numel(); ++i) t.data()[i] = T(rng.normal(mean, std));
    return t;
  }

  bool defined() const { return storage_ != nullptr; }
  const Shape& shape() const { return shape_; }
  int rank() const { return shape_.rank(); }
  index_t dim(int i) const { return shape_[i]; }
  index_t numel() const { return shape_.numel(); }
  T* data() { return storage_ ? storage_->data() : nullptr; }
  const T* data() const { return storage_ ? storage_->data() : nullptr; }
  T* begin() { return data(); }
  T* end() { return data() + numel(); }
  const T* begin() const { return data(); }
  const T* end() const { return data() + numel(); }
  T& operator[](index_t i) { return data()[i]; }
  const T& operator[](index_t i) const { return data()[i]; }
  // Element access by full index, e.g. t.at({n, c, d, h, w}).
  T& at(std::initializer_list<index_t> idx) { return data()[offset(idx)]; }
  const T& at(std::initializer_list<index_t> idx) const { return data()[offset(idx)]; }
  T item() const {
    MARIONETTE_CHECK(numel() == 1, "item: tensor of shape ", shape_, " is not a scalar");
    return data()[0];
  }
  bool shares_storage(const Tensor& o) const { return storage_ == o.storage_; }

  void fill(T v) { std::fill(begin(), end(), v); }
  Tensor clone() const {
    Tensor t(shape_);
    std::copy(begin(), end(), t.data());
    return t;
  }
  // Same buffer, new shape. One dimension may be -1 (inferred).
  Tensor reshape(std::vector<index_t> dims) const {
    index_t known = 1;
    int infer = -1;
    for (int i = 0; i < int(dims.size()); ++i) {
      if (dims[i] == -1) {
        MARIONETTE_CHECK(infer < 0, "reshape: more than one -1 in the new shape");
        infer = i;
      } else {
        known *= dims[i];
      }
    }
    if (infer >= 0) {
      MARIONETTE_CHECK(known > 0 && numel() % known == 0, "reshape: cannot infer a dimension for ", shape_);
      dims[infer] = numel() / known;
    }
    Shape s(dims);
    MARIONETTE_CHECK(s.numel() == numel(), "reshape: shape ", shape_, " cannot become ", s);
    Tensor t = *this;
    t.shape_ = s;
    return t;
  }
  Tensor reshape(const Shape& s) const { return reshape(s.vec()); }
  template <class U>
  Tensor<U> cast() const {
    Tensor<U> t(shape_);
    for (index_t i = 0; i < numel(); ++i) t.data()[i] = U(data()[i]);
    return t;
  }
  // In-place accumulate of a same-shaped tensor: this += o.
  Tensor& add_(const Tensor& o) {
    MARIONETTE_CHECK(o.shape() == shape_, "add_: shapes ", shape_, " and ", o.shape(), " differ");
    T* d = data();
    const T* s = o.data();
    for (index_t i = 0, n = numel(); i < n; ++i) d[i] += s[i];
    return *this;
  }
  // Views of the buffer as an Eigen row-major matrix (rows x cols must equal numel).
  Eigen::Map<RowMatrix> matrix(index_t rows, index_t cols) {
    MARIONETTE_ASSERT(rows * cols == numel());
    return Eigen::Map<RowMatrix>(data(), rows, cols);
  }
  Eigen::Map<const RowMatrix> matrix(index_t rows, index_t cols) const {
    MARIONETTE_ASSERT(rows * cols == numel());
    return Eigen::Map<const RowMatrix>(data(), rows, cols);
  }
  std::vector<T> to_vector() const { return std::vector<T>(begin(), end()); }

 private:
  index_t offset(std::initializer_list<index_t> idx) const {
    MARIONETTE_CHECK(int(idx.size()) == rank(), "at: ", idx.size(), " indices for shape ", shape_);
    index_t off = 0;
    int i = 0;
    for (index_t v : idx) {
      MARIONETTE_CHECK(v >= 0 && v < shape_[i], "at: index ", v, " out of range on axis ", i, " of ", shape_);
      off = off * shape_[i] + v;
      ++i;
    }
    return off;
  }
  Shape shape_;
  std::shared_ptr<Storage<T>> storage_;
};

// max |a - b| over all elements (shapes must match); used by tests and the gradient checker.
template <class T>
double max_abs_diff(const Tensor<T>& a, const Tensor<T>& b) {
  MARIONETTE_CHECK(a.shape() == b.shape(), "max_abs_diff: shapes ", a.shape(), " and ", b.shape(), " differ");
  double m = 0;
  for (index_t i = 0; i < a.numel(); ++i) m = std::max(m, double(std::abs(a[i] - b[i])));
  return m;
}

}  // namespace marionette
