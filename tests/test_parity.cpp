// tests/test_parity.cpp: marionette's ops against PyTorch, llm.c style.
//
// tools/golden/make_golden.py wrote, for each case, the inputs and weights, PyTorch's output `out`, a
// random probe R and the gradients of sum(out * R) for every input and weight, all in float64
// (tests/golden/README.md). Here each op runs in double and in float on the same inputs, backward is
// seeded with R (Var::backward(R), which is d/d(out) of sum(out * R)), and every tensor is compared:
//   diff = max |ours - torch| / max(1, max |torch|)  <=  the op's named tolerance for that scalar type.
// Every comparison prints one line "OK|NOT OK <case> <tensor> <type>: max abs diff ..." (doctest
// MESSAGE), so a run shows how close each tensor is, not only whether it passed.
#include <cmath>
#include <functional>
#include <sstream>
#include <marionette/io/npy.hpp>
#include <marionette/ops/conv3d.hpp>
#include <marionette/ops/gru.hpp>
#include <marionette/ops/linalg.hpp>
#include <marionette/ops/loss.hpp>
#include <marionette/ops/norm.hpp>
#include <marionette/ops/upsample.hpp>
#include <string>
#include <vector>

#include "testing.hpp"

namespace {
using namespace marionette;

// Tolerances per op, relative to max(1, max |torch|). Double: the same math summed in another order
// (conv sums over up to Ci k^3 = 375 terms; GN's variance over 180 cells). Float: the fast float kernels
// against float64 references, so float rounding (6e-8 per operation) times the length of the sums.
struct Tol {
  double dbl, flt;
};
namespace ptol {
constexpr Tol kConv3d{1e-12, 1e-5};
constexpr Tol kConvTranspose3d{1e-12, 1e-5};
constexpr Tol kGroupNorm{1e-12, 5e-6};
constexpr Tol kUpsample{1e-13, 1e-6};
constexpr Tol kGru{1e-13, 2e-6};
constexpr Tol kLinear{1e-13, 1e-6};
constexpr Tol kBce{1e-13, 1e-6};
// BCE's gradient at a confident miss (p = 0, t = 1 or p = 1, t = 0) is (p - t) / 1e-12 / numel, relative
// to its own size. PyTorch's 1e-12 floor is a float constant (9.9999998e-13), so a double 1e-12 differs
// from it by 4e-9 relative.
constexpr Tol kBceConfidentMiss{1e-7, 1e-5};
}  // namespace ptol

template <class T>
std::string type_name() {
  return std::is_same<T, float>::value ? "float" : "double";
}

// One golden case: tests/golden/<case>.<tensor>.npy.
struct Golden {
  std::string name;
  std::string path(const std::string& tensor) const {
    return std::string(MARIONETTE_TEST_DATA) + "/golden/" + name + "." + tensor + ".npy";
  }
  Tensor<double> ref(const std::string& tensor) const { return read_npy_tensor<double>(path(tensor)); }
  std::vector<std::int64_t> params() const { return read_npy(path("params")).to_vector<std::int64_t>(); }
  template <class T>
  Var<T> input(const std::string& tensor, bool requires_grad = true) const {
    return Var<T>(read_npy_tensor<T>(path(tensor)), requires_grad);
  }
};

// Compares `got` with the golden tensor, prints the line, and checks the tolerance. `mask`, if given,
// selects the elements compared (1 = compare).
template <class T>
void compare(const Golden& g, const std::string& tensor, const Tensor<T>& got, Tol t,
             const std::vector<bool>* mask = nullptr) {
  const Tensor<double> ref = g.ref(tensor);
  INFO(g.name, ".", tensor, " ", type_name<T>());
  REQUIRE(got.defined());
  REQUIRE(got.shape() == ref.shape());
  double abs_diff = 0, scale = 1;
  index_t worst = 0, compared = 0;
  for (index_t i = 0; i < ref.numel(); ++i) {
    if (mask && !(*mask)[std::size_t(i)]) continue;
    ++compared;
    scale = std::max(scale, std::abs(ref[i]));
    const double d = std::abs(double(got[i]) - ref[i]);
    if (!(d <= abs_diff)) {  // also catches NaN
      abs_diff = std::isnan(d) ? INFINITY : d;
      worst = i;
    }
  }
  const double rel = abs_diff / scale, limit = std::is_same<T, float>::value ? t.flt : t.dbl;
  const bool ok = rel <= limit;
  std::ostringstream line;
  line << (ok ? "OK     " : "NOT OK ") << g.name << " " << tensor << " " << type_name<T>() << ": max abs diff "
       << abs_diff << " (rel " << rel << ", tol " << limit << ", " << compared << " elements";
  if (!ok) line << "; worst at flat index " << worst << ": ours " << double(got[worst]) << ", torch " << ref[worst];
  line << ")";
  MESSAGE(line.str());
  CHECK(rel <= limit);
}

// Runs fn on the case's inputs (all requiring grad), compares the output, backpropagates the probe and
// compares every input's gradient d<name>.
template <class T>
void run_case(const Golden& g, const std::vector<std::string>& names,
              const std::function<Var<T>(const std::vector<Var<T>>&)>& fn, Tol t) {
  std::vector<Var<T>> in;
  for (const auto& n : names) in.push_back(g.input<T>(n));
  Var<T> out = fn(in);
  compare(g, "out", out.value(), t);
  out.backward(read_npy_tensor<T>(g.path("probe")));
  for (std::size_t i = 0; i < names.size(); ++i) {
    INFO("gradient of ", names[i]);
    REQUIRE(in[i].has_grad());
    compare(g, "d" + names[i], in[i].grad(), t);
  }
}

}  // namespace

TEST_CASE_TEMPLATE("parity: conv3d against torch.nn.functional.conv3d", T, double, float) {
  for (const char* name : {"conv3d_k3_p1_s1", "conv3d_k2_p0_s2", "conv3d_k5_p2_s1", "conv3d_k3_p1_s2",
                           "conv3d_k3_p0_s1_nobias"}) {
    SUBCASE(name) {
      const Golden g{name};
      const auto p = g.params();  // stride, padding, has_bias
      Conv3dParams cp;
      cp.stride = int(p[0]);
      cp.padding = int(p[1]);
      if (p[2]) {
        run_case<T>(g, {"x", "w", "b"}, [&](const std::vector<Var<T>>& v) { return conv3d(v[0], v[1], v[2], cp); },
                    ptol::kConv3d);
      } else {
        run_case<T>(g, {"x", "w"}, [&](const std::vector<Var<T>>& v) { return conv3d(v[0], v[1], Var<T>(), cp); },
                    ptol::kConv3d);
      }
    }
  }
}

TEST_CASE_TEMPLATE("parity: conv_transpose3d against torch.nn.functional.conv_transpose3d", T, double, float) {
  for (const char* name : {"conv_transpose3d_k2_s2", "conv_transpose3d_k3_s2_p1_op1"}) {
    SUBCASE(name) {
      const Golden g{name};
      const auto p = g.params();  // stride, padding, output_padding
      ConvTranspose3dParams cp;
      cp.stride = int(p[0]);
      cp.padding = int(p[1]);
      cp.output_padding = int(p[2]);
      run_case<T>(g, {"x", "w", "b"},
                  [&](const std::vector<Var<T>>& v) { return conv_transpose3d(v[0], v[1], v[2], cp); },
                  ptol::kConvTranspose3d);
    }
  }
}

TEST_CASE_TEMPLATE("parity: group_norm against torch.nn.functional.group_norm", T, double, float) {
  for (const char* name : {"group_norm_g2", "group_norm_gC"}) {
    SUBCASE(name) {
      const Golden g{name};
      const int groups = int(g.params()[0]);
      run_case<T>(g, {"x", "gamma", "beta"},
                  [&](const std::vector<Var<T>>& v) { return group_norm(v[0], groups, v[1], v[2], T(1e-5)); },
                  ptol::kGroupNorm);
    }
  }
}

TEST_CASE_TEMPLATE("parity: upsample_trilinear2x against F.interpolate(trilinear, align_corners=False)", T, double,
                   float) {
  for (const char* name : {"upsample_trilinear2x", "upsample_trilinear2x_thin"}) {
    SUBCASE(name) {
      run_case<T>(Golden{name}, {"x"}, [](const std::vector<Var<T>>& v) { return upsample_trilinear2x(v[0]); },
                  ptol::kUpsample);
    }
  }
}

TEST_CASE_TEMPLATE("parity: gru_cell against torch.nn.GRUCell", T, double, float) {
  run_case<T>(Golden{"gru_cell"}, {"x", "h", "w_ih", "w_hh", "b_ih", "b_hh"},
              [](const std::vector<Var<T>>& v) { return gru_cell(v[0], v[1], v[2], v[3], v[4], v[5]); }, ptol::kGru);
}

TEST_CASE_TEMPLATE("parity: linear against torch.nn.functional.linear", T, double, float) {
  run_case<T>(Golden{"linear"}, {"x", "w", "b"},
              [](const std::vector<Var<T>>& v) { return linear(v[0], v[1], v[2]); }, ptol::kLinear);
}

TEST_CASE_TEMPLATE("parity: bce against torch.nn.functional.binary_cross_entropy", T, double, float) {
  SUBCASE("bce: soft and 0/1 targets; gradients of pred (and of target, if marionette computes it)") {
    const Golden g{"bce"};
    Var<T> pred = g.input<T>("pred"), target = g.input<T>("target");
    Var<T> out = bce(pred, target);
    compare(g, "out", out.value(), ptol::kBce);
    out.backward(read_npy_tensor<T>(g.path("probe")));
    REQUIRE(pred.has_grad());
    compare(g, "dpred", pred.grad(), ptol::kBce);
    if (target.has_grad()) compare(g, "dtarget", target.grad(), ptol::kBce);
    else MESSAGE((std::string("       bce dtarget ") + type_name<T>() + ": not computed by marionette (target is data)"));
  }
  SUBCASE("bce_edges: pred exactly 0 and 1, each log clamped at -100") {
    const Golden g{"bce_edges"};
    Var<T> pred = g.input<T>("pred"), target = g.input<T>("target", false);
    Var<T> out = bce(pred, target);
    compare(g, "out", out.value(), ptol::kBce);
    out.backward(read_npy_tensor<T>(g.path("probe")));
    REQUIRE(pred.has_grad());
    // At a confident miss PyTorch's gradient is +-1e12/numel (times the probe): it divides by
    // max(p (1 - p), 1e-12). Those elements are compared relative to their own size, the rest as usual.
    const Tensor<double> ref = g.ref("dpred");
    const double limit = std::is_same<T, float>::value ? ptol::kBceConfidentMiss.flt : ptol::kBceConfidentMiss.dbl;
    std::vector<bool> ordinary(std::size_t(ref.numel()));
    for (index_t i = 0; i < ref.numel(); ++i) {
      ordinary[std::size_t(i)] = std::abs(ref[i]) < 1e6;
      if (ordinary[std::size_t(i)]) continue;
      const double ours = double(pred.grad()[i]), rel = std::abs(ours - ref[i]) / std::abs(ref[i]);
      std::ostringstream line;
      line << (rel <= limit ? "OK     " : "NOT OK ") << "bce_edges dpred[" << i << "] " << type_name<T>() << ": ours "
           << ours << ", torch " << ref[i] << " (confident miss; rel " << rel << ", tol " << limit << ")";
      MESSAGE(line.str());
      CHECK(rel <= limit);
    }
    compare(g, "dpred", pred.grad(), ptol::kBce, &ordinary);
  }
}

