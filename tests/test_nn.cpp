// nn/: Module naming and traversal, PyTorch-default initializers, and the layer modules.
#include <marionette/marionette.hpp>
#include <marionette/nn/conv3d.hpp>
#include <marionette/nn/conv_transpose3d.hpp>
#include <marionette/nn/group_norm.hpp>
#include <marionette/nn/gru_cell.hpp>
#include <marionette/nn/init.hpp>
#include <marionette/nn/linear.hpp>
#include <marionette/nn/module.hpp>

#include <cmath>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {

namespace ntol {
// Sample statistics of n i.i.d. draws: the mean has std sigma/sqrt(n) and the sample std has relative
// std about 1/sqrt(2n) (normal) or 0.9/sqrt(n) (uniform); with n >= 40k, 5 sigma is below these.
constexpr double kMeanOverStd = 0.03;   // |sample mean| / std
constexpr double kStdRel = 0.03;        // |sample std / std - 1|
constexpr double kBoundFill = 0.97;     // a uniform sample of >= 4k draws reaches 97% of its bound
}  // namespace ntol

// Test modules built from raw parameters (no ops needed).
template <class T>
struct Leaf : nn::Module<T> {
  Var<T> weight, bias;
  Leaf(index_t out, index_t in) : nn::Module<T>("Leaf") {
    weight = this->register_parameter("weight", Var<T>::parameter(Tensor<T>::full({out, in}, T(1))));
    bias = this->register_parameter("bias", Var<T>::parameter(Tensor<T>::zeros({out})));
  }
};

template <class T>
struct Block : nn::Module<T> {
  Leaf<T> conv1, conv2;
  Var<T> scale;
  Block() : nn::Module<T>("Block"), conv1(4, 3), conv2(2, 4) {
    this->register_module("conv1", conv1);
    scale = this->register_parameter("scale", Var<T>::parameter(Tensor<T>::ones({1})));
    this->register_module("conv2", conv2);
    this->register_buffer("count", Tensor<T>::zeros({3}));
  }
};

template <class T>
struct Net : nn::Module<T> {
  Block<T> enc;
  Leaf<T> head;
  Net() : nn::Module<T>("Net"), head(1, 2) {
    this->register_module("enc", enc);
    this->register_module("head", head);
  }
};

struct Stats {
  double mean = 0, std = 0, max_abs = 0;
};
template <class T>
Stats stats(const Tensor<T>& t) {
  Stats s;
  for (T v : t) s.mean += double(v), s.max_abs = std::max(s.max_abs, std::abs(double(v)));
  s.mean /= double(t.numel());
  for (T v : t) s.std += (double(v) - s.mean) * (double(v) - s.mean);
  s.std = std::sqrt(s.std / double(t.numel() - 1));
  return s;
}
// A U(-b, b) sample: inside the bound, reaching near it, mean 0, std b/sqrt(3).
template <class T>
void check_uniform(const Tensor<T>& t, double bound) {
  INFO("shape " << t.shape() << " bound " << bound);
  Stats s = stats(t);
  CHECK(s.max_abs <= bound);
  if (t.numel() >= 4000) {
    CHECK(s.max_abs >= ntol::kBoundFill * bound);
    CHECK(std::abs(s.mean) <= ntol::kMeanOverStd * bound / std::sqrt(3.0));
    CHECK(std::abs(s.std / (bound / std::sqrt(3.0)) - 1) <= ntol::kStdRel);
  }
}

template <class T>
std::vector<std::string> names_of(const nn::Module<T>& m) {
  std::vector<std::string> out;
  for (const auto& [n, v] : m.named_parameters()) out.push_back(n);
  return out;
}

}  // namespace

TEST_CASE("Module: dotted names in PyTorch's state_dict order, counts, buffers, module tree") {
  Net<double> net;
  const std::vector<std::string> expect = {"enc.scale",        "enc.conv1.weight", "enc.conv1.bias",
                                           "enc.conv2.weight", "enc.conv2.bias",   "head.weight",
                                           "head.bias"};
  CHECK(names_of(net) == expect);
  CHECK(net.parameters().size() == expect.size());
  CHECK(net.num_parameters() == 1 + 12 + 4 + 8 + 2 + 2 + 1);
  CHECK(net.enc.num_parameters() == 27);
  // Handles: the registered parameter is the member.
  CHECK(net.named_parameters()[1].second.node() == net.enc.conv1.weight.node());
  CHECK(net.enc.conv1.weight.requires_grad());
  auto bufs = net.named_buffers();
  REQUIRE(bufs.size() == 1);
  CHECK(bufs[0].first == "enc.count");
  auto mods = net.named_modules();
  REQUIRE(mods.size() == 5);
  CHECK(mods[0].first == "");
  CHECK(mods[0].second->type_name() == "Net");
  CHECK(mods[1].first == "enc");
  CHECK(mods[2].first == "enc.conv1");
  CHECK(mods[2].second->type_name() == "Leaf");
  CHECK(mods[4].first == "head");
}

TEST_CASE("Module: a shared parameter is listed once; bad and duplicate names are refused") {
  struct Tied : nn::Module<double> {
    Leaf<double> a{2, 2}, b{2, 2};
    Tied() : nn::Module<double>("Tied") {
      register_module("a", a);
      register_module("b", b);
      b.register_parameter("tied", a.weight);  // the same node under a second name
      register_module("a_again", a);           // the same module under a second name
    }
  } t;
  auto names = names_of(t);
  CHECK(names == std::vector<std::string>{"a.weight", "a.bias", "b.weight", "b.bias"});
  CHECK(t.num_parameters() == 12);
  CHECK(t.named_modules().size() == 3);
  t.eval();
  CHECK_FALSE(t.a.is_training());

  Leaf<double> l(2, 2);
  CHECK(error_message([&] { l.register_parameter("weight", Var<double>::parameter(Tensor<double>::ones({1}))); })
            .find("'weight' is already registered") != std::string::npos);
  CHECK(error_message([&] { l.register_parameter("a.b", Var<double>::parameter(Tensor<double>::ones({1}))); })
            .find("bad name 'a.b'") != std::string::npos);
  CHECK(error_message([&] { l.register_parameter("", Var<double>::parameter(Tensor<double>::ones({1}))); })
            .find("bad name") != std::string::npos);
  CHECK(error_message([&] { l.register_parameter("u", Var<double>()); }).find("undefined") != std::string::npos);
  Var<double> x = Var<double>::parameter(Tensor<double>::ones({2}));
  CHECK(error_message([&] { l.register_parameter("r", x * x); }).find("must be a leaf") != std::string::npos);
  CHECK(error_message([&] { l.register_module("self", l); }).find("itself") != std::string::npos);
}

TEST_CASE("Module: zero_grad, freezing, train/eval propagate to every submodule") {
  Net<double> net;
  for (auto& p : net.parameters()) p.grad_buffer().fill(2.0);
  net.zero_grad(false);
  for (auto& p : net.parameters()) {
    REQUIRE(p.has_grad());
    CHECK(p.grad()[0] == 0.0);
  }
  net.zero_grad();  // default: release (set_to_none)
  for (auto& p : net.parameters()) CHECK_FALSE(p.has_grad());

  net.set_requires_grad(false);
  for (auto& p : net.parameters()) CHECK_FALSE(p.requires_grad());
  net.set_requires_grad(true);

  CHECK(net.is_training());
  net.eval();
  CHECK_FALSE(net.is_training());
  CHECK_FALSE(net.enc.conv2.is_training());
  net.enc.train();
  CHECK(net.enc.conv1.is_training());
  CHECK_FALSE(net.head.is_training());
}

TEST_CASE("Module: copy_parameters_from copies values in place and checks structure") {
  Net<double> a, b;
  Rng rng(3);
  for (auto& p : a.parameters()) nn::init::normal_(p, rng, 0, 1);
  a.named_buffers()[0].second.fill(7);
  auto before = b.enc.conv1.weight.node();
  b.copy_parameters_from(a);
  CHECK(b.enc.conv1.weight.node() == before);  // same handle, new values
  auto pa = a.parameters(), pb = b.parameters();
  for (std::size_t i = 0; i < pa.size(); ++i) CHECK(max_abs_diff(pa[i].value(), pb[i].value()) == 0);
  CHECK(b.named_buffers()[0].second[2] == 7);
  CHECK_FALSE(pa[0].value().shares_storage(pb[0].value()));

  Block<double> other;
  std::string m = error_message([&] { b.copy_parameters_from(other); });
  CHECK(m.find("copy_parameters_from") != std::string::npos);
  Leaf<double> l1(2, 3), l2(3, 2);
  m = error_message([&] { l1.copy_parameters_from(l2); });
  CHECK(m.find("'weight' has shape (2, 3) here and (3, 2) in the source") != std::string::npos);
}

TEST_CASE("init: fan in/out as PyTorch computes them") {
  CHECK(nn::init::fan_in_fan_out({7, 5}) == std::pair<index_t, index_t>{5, 7});
  CHECK(nn::init::fan_in_fan_out({16, 4, 3, 3, 3}) == std::pair<index_t, index_t>{108, 432});
  // ConvTranspose weight (Ci, Co, k, k, k): PyTorch's fan_in is Co * k^3.
  CHECK(nn::init::fan_in_fan_out({72, 48, 2, 2, 2}).first == 48 * 8);
  CHECK(error_message([] { nn::init::fan_in_fan_out({5}); }).find("rank >= 2") != std::string::npos);
}

TEST_CASE_TEMPLATE("init: uniform, kaiming_uniform(a = sqrt 5), normal and constants", T, float, double) {
  Rng rng(11);
  Tensor<T> w({200, 250});
  nn::init::kaiming_uniform_(w, rng, std::sqrt(5.0));
  check_uniform(w, 1 / std::sqrt(250.0));
  nn::init::kaiming_uniform_(w, rng);  // a = 0: He uniform, bound sqrt(6 / fan_in)
  check_uniform(w, std::sqrt(6.0 / 250));

  Tensor<T> n({400, 250});
  nn::init::normal_(n, rng, 0.0, 0.02);
  Stats s = stats(n);
  CHECK(std::abs(s.mean) <= ntol::kMeanOverStd * 0.02);
  CHECK(std::abs(s.std / 0.02 - 1) <= ntol::kStdRel);
  nn::init::normal_(n, rng, 3.0, 0.001);  // spec 2.6's block init scale, shifted
  s = stats(n);
  CHECK(std::abs(s.mean - 3.0) <= ntol::kMeanOverStd * 0.001);

  nn::init::constant_(n, 0.5);
  CHECK(stats(n).max_abs == 0.5);
  nn::init::zeros_(n);
  CHECK(stats(n).max_abs == 0);

  // Same seed, same values.
  Rng r1(5), r2(5);
  Tensor<T> a({3, 4}), b({3, 4});
  nn::init::uniform_(a, r1, -1, 1);
  nn::init::uniform_(b, r2, -1, 1);
  CHECK(max_abs_diff(a, b) == 0);
}

TEST_CASE_TEMPLATE("layers: parameter names, shapes and PyTorch-default init bounds", T, float, double) {
  Rng rng(2022);
  nn::Linear<T> fc(rng, 300, 200);
  CHECK(fc.named_parameters()[0].first == "weight");
  CHECK(fc.weight.shape() == Shape{200, 300});
  CHECK(fc.bias.shape() == Shape{200});
  check_uniform(fc.weight.value(), 1 / std::sqrt(300.0));
  check_uniform(fc.bias.value(), 1 / std::sqrt(300.0));
  nn::Linear<T> nob(rng, 3, 2, false);
  CHECK(nob.parameters().size() == 1);
  CHECK_FALSE(nob.bias.defined());

  nn::Conv3d<T> conv(rng, 8, 64, 3, 1, 1);
  CHECK(conv.weight.shape() == Shape{64, 8, 3, 3, 3});
  check_uniform(conv.weight.value(), 1 / std::sqrt(8 * 27.0));
  check_uniform(conv.bias.value(), 1 / std::sqrt(8 * 27.0));
  CHECK(conv.params().padding == 1);

  nn::ConvTranspose3d<T> up(rng, 72, 48, 2, 2);
  CHECK(up.weight.shape() == Shape{72, 48, 2, 2, 2});
  check_uniform(up.weight.value(), 1 / std::sqrt(48 * 8.0));
  check_uniform(up.bias.value(), 1 / std::sqrt(48 * 8.0));
  CHECK(up.params().stride == 2);

  nn::GroupNorm<T> gn(4, 64);
  CHECK(stats(gn.weight.value()).mean == 1);
  CHECK(stats(gn.bias.value()).max_abs == 0);
  CHECK(nn::GroupNorm<T>(2, 4, 1e-5, false).num_parameters() == 0);
  CHECK(error_message([] { nn::GroupNorm<T>(5, 64); }).find("64 channels cannot be split into 5 groups") !=
        std::string::npos);

  nn::GRUCell<T> gru(rng, 40, 32);
  CHECK(names_of(gru) == std::vector<std::string>{"weight_ih", "weight_hh", "bias_ih", "bias_hh"});
  CHECK(gru.weight_ih.shape() == Shape{96, 40});
  CHECK(gru.weight_hh.shape() == Shape{96, 32});
  for (auto& p : gru.parameters()) check_uniform(p.value(), 1 / std::sqrt(32.0));
  CHECK(gru.num_parameters() == 96 * 40 + 96 * 32 + 2 * 96);

  // Same seed, same weights.
  Rng a(9), b(9);
  nn::Conv3d<T> c1(a, 2, 3, 3), c2(b, 2, 3, 3);
  CHECK(max_abs_diff(c1.weight.value(), c2.weight.value()) == 0);
  CHECK(max_abs_diff(c1.bias.value(), c2.bias.value()) == 0);
}

TEST_CASE("layers: forward shapes and gradients reach the parameters") {
  Rng rng(1);
  nn::Linear<double> fc(rng, 5, 3);
  Var<double> x(Tensor<double>::uniform({4, 5}, rng));
  CHECK(fc(x).shape() == Shape{4, 3});

  nn::Conv3d<double> conv(rng, 2, 3, 3, 1, 1);
  Var<double> v(Tensor<double>::uniform({1, 2, 4, 4, 4}, rng));
  Var<double> y = conv(v);
  CHECK(y.shape() == Shape{1, 3, 4, 4, 4});
  nn::ConvTranspose3d<double> up(rng, 3, 2, 2, 2);
  CHECK(up(y).shape() == Shape{1, 2, 8, 8, 8});
  nn::GroupNorm<double> gn(1, 3);
  CHECK(gn(y).shape() == y.shape());

  nn::GRUCell<double> gru(rng, 5, 6);
  Var<double> h = gru(x);
  CHECK(h.shape() == Shape{4, 6});
  h = gru(x, h);
  sum(h).backward();
  for (auto& p : gru.parameters()) CHECK(p.has_grad());
  sum(up(gn(conv(v)))).backward();
  for (auto& p : conv.parameters()) CHECK(p.has_grad());
}
