// marionette/model/vox_blocks.hpp: the 3D convolution blocks of the keypoint detector (spec 2.1).
//
//   Basic(cin, cout, k) : conv k^3, "same" padding -> GN -> LeakyReLU
//   Pool(c)             : conv 2^3 stride 2 (a learned downsample, no max-pool) -> GN -> LeakyReLU
//   Res(cin, cout)      : conv3 -> GN -> LReLU -> conv3 -> GN, plus skip (identity or conv1 -> GN);
//                         NO activation after the sum (the authors' leaky-ReLU has slope 1.0, spec 9.5)
//   Up(cin, cout)       : transposed conv 2^3 stride 2 -> GN -> LeakyReLU
//   Hourglass(cin, cout): depth 3 with inner widths (32, 48, 72) in the paper
// GroupNorm uses C/16 groups (16 channels per group); narrower layers of the CPU-fast configuration
// fall back to max(1, C/16) groups. Every conv inside these blocks is initialised N(0, 0.001^2) with
// zero bias (spec 2.6): at init, each block outputs almost nothing and the network starts near the
// "copy frame 1" solution of the decoder.
#pragma once
#include <array>
#include <memory>

#include "../nn/conv3d.hpp"
#include "../nn/conv_transpose3d.hpp"
#include "../nn/group_norm.hpp"
#include "../ops/unary.hpp"

namespace marionette::model {

inline int gn_groups(index_t channels) { return int(std::max<index_t>(1, channels / 16)); }

// Spec 2.6: N(0, std^2) weights, zero bias.
template <class T, class ConvModule>
void init_conv_normal(ConvModule& c, Rng& rng, double std) {
  nn::init::normal_(c.weight, rng, 0.0, std);
  if (c.bias.defined()) nn::init::zeros_(c.bias);
}
constexpr double kBlockInitStd = 1e-3;  // convs inside Basic/Pool/Res/Up
constexpr double kHeadInitStd = 0.02;   // heads, fusion, decoder convs

template <class T>
class Basic : public nn::Module<T> {
 public:
  nn::Conv3d<T> conv;
  nn::GroupNorm<T> gn;
  Basic(Rng& rng, index_t cin, index_t cout, int k)
      : nn::Module<T>("Basic"), conv(rng, cin, cout, k, 1, (k - 1) / 2), gn(gn_groups(cout), cout) {
    init_conv_normal<T>(conv, rng, kBlockInitStd);
    this->register_module("conv", conv);
    this->register_module("gn", gn);
  }
  Var<T> operator()(const Var<T>& x) const { return leaky_relu(gn(conv(x)), T(0.01)); }
};

template <class T>
class Pool : public nn::Module<T> {
 public:
  nn::Conv3d<T> conv;
  nn::GroupNorm<T> gn;
  Pool(Rng& rng, index_t c) : nn::Module<T>("Pool"), conv(rng, c, c, 2, 2, 0), gn(gn_groups(c), c) {
    init_conv_normal<T>(conv, rng, kBlockInitStd);
    this->register_module("conv", conv);
    this->register_module("gn", gn);
  }
  Var<T> operator()(const Var<T>& x) const { return leaky_relu(gn(conv(x)), T(0.01)); }
};

template <class T>
class Res : public nn::Module<T> {
 public:
  nn::Conv3d<T> conv1, conv2;
  nn::GroupNorm<T> gn1, gn2;
  std::unique_ptr<nn::Conv3d<T>> skip_conv;  // only when cin != cout
  std::unique_ptr<nn::GroupNorm<T>> skip_gn;
  Res(Rng& rng, index_t cin, index_t cout)
      : nn::Module<T>("Res"), conv1(rng, cin, cout, 3, 1, 1), conv2(rng, cout, cout, 3, 1, 1),
        gn1(gn_groups(cout), cout), gn2(gn_groups(cout), cout) {
    init_conv_normal<T>(conv1, rng, kBlockInitStd);
    init_conv_normal<T>(conv2, rng, kBlockInitStd);
    this->register_module("conv1", conv1);
    this->register_module("gn1", gn1);
    this->register_module("conv2", conv2);
    this->register_module("gn2", gn2);
    if (cin != cout) {
      skip_conv = std::make_unique<nn::Conv3d<T>>(rng, cin, cout, 1, 1, 0);
      skip_gn = std::make_unique<nn::GroupNorm<T>>(gn_groups(cout), cout);
      init_conv_normal<T>(*skip_conv, rng, kBlockInitStd);
      this->register_module("skip_conv", *skip_conv);
      this->register_module("skip_gn", *skip_gn);
    }
  }
  Var<T> operator()(const Var<T>& x) const {
    Var<T> branch = gn2(conv2(leaky_relu(gn1(conv1(x)), T(0.01))));
    Var<T> skip = skip_conv ? (*skip_gn)((*skip_conv)(x)) : x;
    return branch + skip;  // no activation after the sum (spec 9.5)
  }
};

template <class T>
class Up : public nn::Module<T> {
 public:
  nn::ConvTranspose3d<T> conv;
  nn::GroupNorm<T> gn;
  Up(Rng& rng, index_t cin, index_t cout)
      : nn::Module<T>("Up"), conv(rng, cin, cout, 2, 2, 0), gn(gn_groups(cout), cout) {
    init_conv_normal<T>(conv, rng, kBlockInitStd);
    this->register_module("conv", conv);
    this->register_module("gn", gn);
  }
  Var<T> operator()(const Var<T>& x) const { return leaky_relu(gn(conv(x)), T(0.01)); }
};

// Hourglass HG(cin, cout) at resolution r, depth 3 (spec 2.1), inner widths w = (32, 48, 72) in the paper:
//   s1 = Res(cin, cout)(x)                                   at r
//   x = Pool(cin) -> r/2; x = Res(cin, w0); s2 = Res(w0, w0)(x)
//   x = Pool(w0) -> r/4; x = Res(w0, w1); s3 = Res(w1, w1)(x)
//   x = Pool(w1) -> r/8; x = Res(w1, w2)
//   x = Res(w2, w2); x = Up(w2, w1) -> r/4; x += s3
//   x = Res(w1, w1); x = Up(w1, w0) -> r/2; x += s2
//   x = Res(w0, w0); x = Up(w0, cout) -> r;  x += s1
template <class T>
class Hourglass : public nn::Module<T> {
 public:
  Res<T> s1;
  Pool<T> p1;
  Res<T> r1a, s2;
  Pool<T> p2;
  Res<T> r2a, s3;
  Pool<T> p3;
  Res<T> r3a, r3b;
  Up<T> u3;
  Res<T> r2b;
  Up<T> u2;
  Res<T> r1b;
  Up<T> u1;
  Hourglass(Rng& rng, index_t cin, index_t cout, std::array<index_t, 3> w = {32, 48, 72})
      : nn::Module<T>("Hourglass"), s1(rng, cin, cout), p1(rng, cin), r1a(rng, cin, w[0]), s2(rng, w[0], w[0]),
        p2(rng, w[0]), r2a(rng, w[0], w[1]), s3(rng, w[1], w[1]), p3(rng, w[1]), r3a(rng, w[1], w[2]),
        r3b(rng, w[2], w[2]), u3(rng, w[2], w[1]), r2b(rng, w[1], w[1]), u2(rng, w[1], w[0]), r1b(rng, w[0], w[0]),
        u1(rng, w[0], cout) {
    const char* names[] = {"s1", "p1", "r1a", "s2", "p2", "r2a", "s3", "p3", "r3a", "r3b", "u3", "r2b", "u2", "r1b", "u1"};
    nn::Module<T>* mods[] = {&s1, &p1, &r1a, &s2, &p2, &r2a, &s3, &p3, &r3a, &r3b, &u3, &r2b, &u2, &r1b, &u1};
    for (int i = 0; i < 15; ++i) this->register_module(names[i], *mods[i]);
  }
  Var<T> operator()(const Var<T>& x) const {
    Var<T> a1 = s1(x);
    Var<T> y = r1a(p1(x));
    Var<T> a2 = s2(y);
    y = r2a(p2(y));
    Var<T> a3 = s3(y);
    y = r3a(p3(y));
    y = u3(r3b(y)) + a3;
    y = u2(r2b(y)) + a2;
    y = u1(r1b(y)) + a1;
    return y;
  }
};

}  // namespace marionette::model
