// marionette/core/shape.hpp: a small fixed-capacity shape, (N, C, D, H, W) style.
#pragma once
#include <array>
#include <initializer_list>
#include <ostream>
#include <string>
#include <vector>

#include "../config.hpp"
#include "error.hpp"

namespace marionette {

constexpr int kMaxRank = 6;  // the issue asks for 5-D; one spare axis for (B, T, K, ...) layouts

class Shape {
 public:
  Shape() = default;
  Shape(std::initializer_list<index_t> dims) { assign(dims.begin(), dims.end()); }
  explicit Shape(const std::vector<index_t>& dims) { assign(dims.begin(), dims.end()); }

  int rank() const { return rank_; }
  index_t operator[](int i) const { return d_[norm_axis(i)]; }
  index_t& operator[](int i) { return d_[norm_axis(i)]; }
  index_t numel() const {
    index_t n = 1;
    for (int i = 0; i < rank_; ++i) n *= d_[i];
    return n;
  }
  // Axis i may be negative (counted from the end), as in PyTorch.
  int norm_axis(int i) const {
    int a = i < 0 ? i + rank_ : i;
    MARIONETTE_CHECK(a >= 0 && a < rank_, "axis ", i, " out of range for shape ", to_string());
    return a;
  }
  std::vector<index_t> vec() const { return std::vector<index_t>(d_.begin(), d_.begin() + rank_); }
  // Row-major strides in elements.
  std::array<index_t, kMaxRank> strides() const {
    std::array<index_t, kMaxRank> s{};
    index_t acc = 1;
    for (int i = rank_ - 1; i >= 0; --i) {
      s[i] = acc;
      acc *= d_[i];
    }
    return s;
  }
  bool operator==(const Shape& o) const {
    if (rank_ != o.rank_) return false;
    for (int i = 0; i < rank_; ++i)
      if (d_[i] != o.d_[i]) return false;
    return true;
  }
  bool operator!=(const Shape& o) const { return !(*this == o); }
  std::string to_string() const {
    std::string s = "(";
    for (int i = 0; i < rank_; ++i) s += (i ? ", " : "") + std::to_string(d_[i]);
    return s + ")";
  }

 private:
  template <class It>
  void assign(It b, It e) {
    rank_ = 0;
    for (It it = b; it != e; ++it) {
      MARIONETTE_CHECK(rank_ < kMaxRank, "shape rank exceeds ", kMaxRank);
      MARIONETTE_CHECK(*it >= 0, "negative dimension ", *it, " in shape");
      d_[rank_++] = *it;
    }
  }
  std::array<index_t, kMaxRank> d_{};
  int rank_ = 0;
};

inline std::ostream& operator<<(std::ostream& os, const Shape& s) { return os << s.to_string(); }

}  // namespace marionette
