// The dynamics module (spec 5): FK through the decoder on hand-computed chains, 6D round trips, KL
// against the closed form, torch.median's lower middle, best-of-S selection, gradchecks of the whole
// loss in double (both decoders), bone lengths kept by construction in generated motion.
#include <marionette/model/vrnn.hpp>
#include <marionette/pipeline/generate.hpp>

#include <Eigen/Geometry>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {
constexpr double kFkExact = 1e-9;          // FK in double (the 1e-10 norm eps of 6D and offsets)
constexpr double kFloatFk = 2e-5;          // the same in float (a few roundings per chain link)
constexpr double kRoundTrip = 1e-8;        // 6D -> R -> 6D -> R in double (norm eps 1e-10 over norms ~0.1)
constexpr double kKlExact = 1e-12;         // two orders of the same closed form in double
constexpr double kBoneLengthFloat = 1e-5;  // |mu_k - mu_parent| vs the median, float, lengths ~0.3
constexpr double kBoneLengthDouble = 1e-8;  // o / (|o| + 1e-10): relative 1e-10 / |o|

Skeleton make_skeleton(std::vector<int> parents, std::vector<int> order) {
  Skeleton s;
  s.parents = std::move(parents);
  s.order = std::move(order);
  for (int k = 0; k < int(s.parents.size()); ++k)
    if (s.parents[std::size_t(k)] < 0) s.root = k;
  for (int k = 0; k < int(s.parents.size()); ++k) s.names.push_back("j" + std::to_string(k));
  return s;
}
Skeleton chain3() { return make_skeleton({-1, 0, 1}, {0, 1, 2}); }

model::VrnnConfig tiny_config(int K) {
  model::VrnnConfig c;
  c.keypoints = K;
  c.hidden = 8;
  c.latent = 4;
  c.mlp = 6;
  return c;
}

// Keypoints (B, T, K, 4) of a smooth random motion in [-0.8, 0.8], intensities in [0.2, 1].
template <class T>
Tensor<T> smooth_keypoints(index_t B, index_t T_, index_t K, std::uint64_t seed) {
  Rng rng(seed);
  Tensor<T> kp({B, T_, K, 4});
  for (index_t b = 0; b < B; ++b)
    for (index_t k = 0; k < K; ++k) {
      double base[3], amp[3], ph[3];
      for (int c = 0; c < 3; ++c) {
        base[c] = rng.uniform(-0.5, 0.5);
        amp[c] = rng.uniform(0.05, 0.3);
        ph[c] = rng.uniform(0, 6.28);
      }
      const double a = rng.uniform(0.2, 1.0);
      for (index_t t = 0; t < T_; ++t) {
        T* p = kp.data() + ((b * T_ + t) * K + k) * 4;
        for (int c = 0; c < 3; ++c) p[c] = T(base[c] + amp[c] * std::sin(0.4 * double(t) + ph[c]));
        p[3] = T(a);
      }
    }
  return kp;
}

Eigen::Matrix3d rot(const Eigen::Vector3d& axis, double angle) { return Eigen::AngleAxisd(angle, axis.normalized()).toRotationMatrix(); }

// Makes decode() output a fixed state: the last Linear of phi_g and of the joint head get zero weights and
// a bias that produces root, alpha and the 6D rotations (so the hidden state and z do not matter).
template <class D>
void pin_decoder(model::Vrnn<double, D>& m, const Eigen::Vector3d& root, const std::vector<double>& alpha,
                 const std::vector<std::array<double, 6>>& six) {
  const int K = m.keypoints();
  m.global.fc2.weight.value().fill(0);
  for (int c = 0; c < 3; ++c) m.global.fc2.bias.value()[c] = std::atanh(root[c]);
  for (int k = 0; k < K; ++k) m.global.fc2.bias.value()[3 + k] = std::atanh(2 * alpha[std::size_t(k)] - 1);
  m.head.fc2.weight.value().fill(0);
  for (int k = 0; k < K; ++k)
    for (int j = 0; j < 6; ++j) m.head.fc2.bias.value()[6 * k + j] = six[std::size_t(k)][std::size_t(j)];
}
std::array<double, 6> six_of(const Eigen::Matrix3d& R, double sa = 1, double mix = 0) {
  // a = sa * column 0, b = column 1 + mix * column 0: Gram-Schmidt must give R back.
  Eigen::Vector3d a = sa * R.col(0), b = R.col(1) + mix * R.col(0);
  return {a[0], a[1], a[2], b[0], b[1], b[2]};
}
}  // namespace

TEST_CASE("decode: FK through the decoder on a hand-computed 3-joint chain") {
  Rng rng(1);
  model::Vrnn<double, model::RotationFkDecoder> m(rng, tiny_config(3), chain3());
  const Eigen::Vector3d root(0.1, -0.2, 0.3), z(0, 0, 1), x(1, 0, 0);
  const Eigen::Matrix3d Rz90 = rot(z, M_PI / 2), Rx90 = rot(x, M_PI / 2);
  pin_decoder(m, root, {0.9, 0.5, 0.25}, {six_of(Rz90, 2.0, 0.3), six_of(Rx90, 0.5, -0.7), six_of(Eigen::Matrix3d::Identity())});
  // Rest directions x (joint 1) and y (joint 2), bone lengths 1 and 0.5.
  m.offset_param.fill(0);
  m.offset_param[3 + 0] = 2;  // joint 1: (2, 0, 0)
  m.offset_param[6 + 1] = 3;  // joint 2: (0, 3, 0)
  const Tensor<double> len = Tensor<double>::from({1, 3}, {0, 1, 0.5});
  Var<double> off(m.offsets_from_lengths(len));
  Var<double> h(Tensor<double>::uniform({1, 8}, rng)), zz(Tensor<double>::uniform({1, 4}, rng));
  model::Decoded<double> d = m.decode(h, zz, off);
  // R_0 = Rz90, R_1 = Rz90 Rx90, R_2 = R_1. mu_1 = root + R_1 (1,0,0) = root + (0,1,0);
  // mu_2 = mu_1 + R_2 (0,0.5,0) = mu_1 + Rz90 (0,0,0.5) = mu_1 + (0,0,0.5).
  const std::vector<double> expect = {0.1, -0.2, 0.3, 0.9,  0.1, 0.8, 0.3, 0.5,  0.1, 0.8, 0.8, 0.25};
  REQUIRE(d.x.shape() == Shape({1, 12}));
  for (int i = 0; i < 12; ++i) CHECK(d.x.value()[i] == doctest::Approx(expect[std::size_t(i)]).epsilon(kFkExact));
  const Eigen::Matrix3d R1 = Rz90 * Rx90;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) {
      CHECK(std::abs(d.global_rot.value()[0 * 9 + 3 * r + c] - Rz90(r, c)) < kFkExact);
      CHECK(std::abs(d.global_rot.value()[1 * 9 + 3 * r + c] - R1(r, c)) < kFkExact);
      CHECK(std::abs(d.global_rot.value()[2 * 9 + 3 * r + c] - R1(r, c)) < kFkExact);
      CHECK(std::abs(d.local_rot.value()[1 * 9 + 3 * r + c] - Rx90(r, c)) < kFkExact);
    }
}

TEST_CASE("decode: FK on a branching tree whose root is not joint 0, against an Eigen loop") {
  // root 2; 0 and 3 hang off 2; 1 hangs off 0; order [2, 3, 0, 1].
  const Skeleton s = make_skeleton({2, 0, -1, 2}, {2, 3, 0, 1});
  Rng rng(2);
  model::Vrnn<double, model::RotationFkDecoder> m(rng, tiny_config(4), s);
  std::vector<Eigen::Matrix3d> local;
  std::vector<std::array<double, 6>> six;
  for (int k = 0; k < 4; ++k) {
    local.push_back(rot(Eigen::Vector3d(rng.normal(), rng.normal(), rng.normal()), rng.uniform(-3, 3)));
    six.push_back(six_of(local.back(), rng.uniform(0.5, 2), rng.uniform(-0.5, 0.5)));
  }
  const Eigen::Vector3d root(-0.4, 0.25, 0.6);
  pin_decoder(m, root, {0.3, 0.6, 0.7, 0.95}, six);
  const Tensor<double> len = Tensor<double>::from({1, 4}, {0.3, 0.2, 0.0, 0.45});
  Var<double> off(m.offsets_from_lengths(len));
  model::Decoded<double> d = m.decode(Var<double>(Tensor<double>::zeros({1, 8})), Var<double>(Tensor<double>::zeros({1, 4})), off);
  std::vector<Eigen::Matrix3d> G(4);
  std::vector<Eigen::Vector3d> mu(4);
  G[2] = local[2];
  mu[2] = root;
  for (int k : {3, 0, 1}) {
    const int p = s.parents[std::size_t(k)];
    G[std::size_t(k)] = G[std::size_t(p)] * local[std::size_t(k)];
    Eigen::Vector3d o(m.offset_param[3 * k], m.offset_param[3 * k + 1], m.offset_param[3 * k + 2]);
    mu[std::size_t(k)] = mu[std::size_t(p)] + G[std::size_t(k)] * (o / (o.norm() + 1e-10) * len[k]);
  }
  for (int k = 0; k < 4; ++k)
    for (int c = 0; c < 3; ++c) CHECK(std::abs(d.x.value()[4 * k + c] - mu[std::size_t(k)][c]) < kFkExact);
}

TEST_CASE("decode: float FK agrees with double") {
  Rng r1(3), r2(3);
  model::Vrnn<double, model::RotationFkDecoder> md(r1, tiny_config(3), chain3());
  model::Vrnn<float, model::RotationFkDecoder> mf(r2, tiny_config(3), chain3());
  Rng rng(4);
  Tensor<double> h = Tensor<double>::uniform({5, 8}, rng), z = Tensor<double>::uniform({5, 4}, rng);
  Tensor<double> len = Tensor<double>::uniform({5, 3}, rng, 0.1, 0.5);
  auto dd = md.decode(Var<double>(h), Var<double>(z), Var<double>(md.offsets_from_lengths(len)));
  auto df = mf.decode(Var<float>(h.cast<float>()), Var<float>(z.cast<float>()),
                      Var<float>(mf.offsets_from_lengths(len.cast<float>())));
  CHECK(max_abs_diff(df.x.value().cast<double>(), dd.x.value()) < kFloatFk);
}

TEST_CASE("6D round trips: R -> 6D -> R and 6D -> R -> 6D -> R") {
  Rng rng(5);
  const int n = 50;
  Tensor<double> six({n, 6});
  std::vector<Eigen::Matrix3d> Rs;
  for (int i = 0; i < n; ++i) {
    Eigen::Quaterniond q(rng.normal(), rng.normal(), rng.normal(), rng.normal());
    Rs.push_back(q.normalized().toRotationMatrix());
    auto s = six_of(Rs.back());
    for (int j = 0; j < 6; ++j) six[6 * i + j] = s[std::size_t(j)];
  }
  Tensor<double> R = rotation_6d_to_matrix(Var<double>(six)).value();
  for (int i = 0; i < n; ++i)
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) CHECK(std::abs(R[9 * i + 3 * r + c] - Rs[std::size_t(i)](r, c)) < kRoundTrip);
  // An arbitrary 6D vector lands on SO(3), and its matrix's own 6D maps to the same matrix.
  Tensor<double> any = Tensor<double>::uniform({n, 6}, rng);
  Tensor<double> R1 = rotation_6d_to_matrix(Var<double>(any)).value();
  Tensor<double> back({n, 6});
  for (int i = 0; i < n; ++i) {
    Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>> M(R1.data() + 9 * i);
    CHECK(std::abs(M.determinant() - 1) < kRoundTrip);
    CHECK((M.transpose() * M - Eigen::Matrix3d::Identity()).norm() < kRoundTrip);
    for (int r = 0; r < 3; ++r) {
      back[6 * i + r] = M(r, 0);
      back[6 * i + 3 + r] = M(r, 1);
    }
  }
  CHECK(max_abs_diff(rotation_6d_to_matrix(Var<double>(back)).value(), R1) < kRoundTrip);
}

TEST_CASE("KL: kl_diag_gaussian and the model's mean KL match the closed form") {
  Rng rng(6);
  const Tensor<double> mq = Tensor<double>::uniform({4, 5}, rng), mp = Tensor<double>::uniform({4, 5}, rng);
  const Tensor<double> sq = Tensor<double>::uniform({4, 5}, rng, 0.1, 2), sp = Tensor<double>::uniform({4, 5}, rng, 0.1, 2);
  Tensor<double> kl = kl_diag_gaussian(Var<double>(mq), Var<double>(sq), Var<double>(mp), Var<double>(sp)).value();
  for (index_t i = 0; i < 20; ++i) {
    const double ref = std::log(sp[i] / sq[i]) + (sq[i] * sq[i] + (mq[i] - mp[i]) * (mq[i] - mp[i])) / (2 * sp[i] * sp[i]) - 0.5;
    CHECK(std::abs(kl[i] - ref) < kKlExact);
  }
  // One frame through the model: e.kl = mean over (b, z) of the closed form at h_0.
  Rng init(7);
  model::Vrnn<double, model::RotationFkDecoder> m(init, tiny_config(3), chain3());
  const Tensor<double> kp = smooth_keypoints<double>(2, 1, 3, 8);
  Rng noise(9);
  auto e = m.encode(kp, noise);
  Var<double> h = m.initial_state(2);
  auto p = m.prior_of(h);
  auto q = m.posterior_of(h, Var<double>(kp.reshape(std::vector<index_t>{2, 12})));
  double acc = 0;
  for (index_t i = 0; i < 8; ++i) {
    const double a = q.mean.value()[i], s1 = q.std.value()[i], b = p.mean.value()[i], s2 = p.std.value()[i];
    acc += std::log(s2 / s1) + (s1 * s1 + (a - b) * (a - b)) / (2 * s2 * s2) - 0.5;
  }
  CHECK(std::abs(e.kl.item() - acc / 8) < kKlExact);
  CHECK(std::abs(e.loss.item() - (e.recon.item() + 0.003 * e.kl.item())) < kKlExact);
  // The std is softplus(.) + 1e-4, never below 1e-4.
  for (index_t i = 0; i < 8; ++i) CHECK(q.std.value()[i] > 1e-4);
}

TEST_CASE("bone lengths: the temporal median is torch.median's (lower middle for even T)") {
  const Skeleton s = chain3();
  auto clip = [](const std::vector<double>& d1) {
    const index_t T_ = index_t(d1.size());
    Tensor<double> kp = Tensor<double>::zeros({1, T_, 3, 4});
    for (index_t t = 0; t < T_; ++t) {
      kp[(t * 3 + 1) * 4 + 0] = d1[std::size_t(t)];        // joint 1 at (d, 0, 0) from the root at 0
      kp[(t * 3 + 2) * 4 + 0] = d1[std::size_t(t)];        // joint 2 above joint 1 by 0.25
      kp[(t * 3 + 2) * 4 + 1] = 0.25;
    }
    return kp;
  };
  Tensor<double> even = model::median_bone_lengths(clip({0.3, 0.1, 0.4, 0.2}), s);
  CHECK(even[0] == 0.0);                       // the root
  CHECK(even[1] == doctest::Approx(0.2));      // sorted 0.1 0.2 0.3 0.4: element 1, not the mean 0.25
  CHECK(even[2] == doctest::Approx(0.25));
  Tensor<double> odd = model::median_bone_lengths(clip({0.5, 0.1, 0.4, 0.2, 0.3}), s);
  CHECK(odd[1] == doctest::Approx(0.3));
  CHECK(model::median_bone_lengths(clip({0.7, 0.6}), s)[1] == doctest::Approx(0.6));
  CHECK(error_message([&] { model::median_bone_lengths(Tensor<double>::zeros({1, 2, 4, 4}), s); }).find("K = 4") !=
        std::string::npos);
}

TEST_CASE("pick_posterior: the kept sample is the candidate nearest the target") {
  Rng init(10);
  model::Vrnn<double, model::RotationFkDecoder> m(init, tiny_config(3), chain3());
  const index_t N = 6, S = 10;
  Rng r0(11);
  Var<double> h(Tensor<double>::uniform({N, 8}, r0));
  Tensor<double> target = smooth_keypoints<double>(N, 1, 3, 12).reshape(std::vector<index_t>{N, 12});
  Var<double> off(m.offsets_from_lengths(Tensor<double>::uniform({N, 3}, r0, 0.1, 0.4)));
  auto q = m.posterior_of(h, Var<double>(target));
  Rng noise(13), replay(13);
  auto pick = m.pick_posterior(h, q, target, off, int(S), noise);
  // Replay: the same (S, N, Z) normals, every candidate decoded on its own.
  const Tensor<double> eps = Tensor<double>::normal({S * N, 4}, replay);
  int distinct_choices = 0;
  std::vector<index_t> seen;
  for (index_t b = 0; b < N; ++b) {
    std::vector<double> dist;
    Tensor<double> best_x;
    for (index_t s = 0; s < S; ++s) {
      Tensor<double> e({1, 4});
      std::copy_n(eps.data() + (s * N + b) * 4, 4, e.data());
      const std::vector<index_t> row{b};
      Var<double> z = index_select(q.mean, 0, row) + index_select(q.std, 0, row) * Var<double>(e);
      Tensor<double> x = m.decode(index_select(h, 0, row), z, index_select(off, 0, row)).x.value();
      double d = 0;
      for (int j = 0; j < 12; ++j) d += (x[j] - target[b * 12 + j]) * (x[j] - target[b * 12 + j]);
      dist.push_back(d);
      if (s == pick.choice[std::size_t(b)]) best_x = x;
    }
    const index_t argmin = index_t(std::min_element(dist.begin(), dist.end()) - dist.begin());
    CHECK(pick.choice[std::size_t(b)] == argmin);
    for (int j = 0; j < 12; ++j) CHECK(pick.dec.x.value()[b * 12 + j] == best_x[j]);  // re-decode == candidate
    if (std::find(seen.begin(), seen.end(), argmin) == seen.end()) {
      seen.push_back(argmin);
      ++distinct_choices;
    }
  }
  CHECK(distinct_choices > 1);  // the test would be vacuous if sample 0 always won
}

TEST_CASE_TEMPLATE("gradcheck (double): the whole stage-2 loss w.r.t. parameters, H = 8, Z = 4, K = 3", D,
                   model::RotationFkDecoder, model::PositionDecoder) {
  Rng init(14);
  model::Vrnn<double, D> m(init, tiny_config(3), chain3());
  const Tensor<double> kp = smooth_keypoints<double>(2, 4, 3, 15);
  std::vector<Var<double>> params = {m.h0,          m.posterior.fc0.weight, m.prior.fc2.weight, m.global.fc2.bias,
                                     m.head.fc0.weight, m.head.fc2.weight,  m.gru.weight_hh,    m.gru.bias_ih};
  GradcheckOptions o;
  o.max_checks = 24;  // per parameter, a seeded subset
  expect_gradcheck(
      [&](const std::vector<Var<double>>&) {
        Rng noise(16);  // the same posterior noise on every evaluation
        return m.encode(kp, noise).loss;
      },
      params, o);
}

TEST_CASE("generate: bone lengths of generated motion are the conditioning medians (RotationFkDecoder)") {
  const Skeleton s = make_skeleton({-1, 0, 1, 0, 3}, {0, 1, 3, 2, 4});
  auto check = [&](auto& m, double tol) {
    using T = typename std::decay_t<decltype(m.offset_param)>::Scalar;
    Tensor<T> cond = smooth_keypoints<T>(1, 5, 5, 17).reshape(std::vector<index_t>{5, 5, 4});
    pipeline::GenerateOptions o;
    o.gen_frames = 12;
    o.trajectories = 4;
    auto g = pipeline::generate(m, cond, o);
    REQUIRE(g.gen.shape() == Shape({4, 12, 5, 4}));
    Tensor<T> med = model::median_bone_lengths(cond.reshape(std::vector<index_t>{1, 5, 5, 4}), s);
    double worst = 0, spread = 0;
    for (index_t r = 0; r < 4; ++r)
      for (index_t t = 0; t < 12; ++t)
        for (int k = 1; k < 5; ++k) {
          const T* a = g.gen.data() + ((r * 12 + t) * 5 + k) * 4;
          const T* p = g.gen.data() + ((r * 12 + t) * 5 + s.parents[std::size_t(k)]) * 4;
          const double len = std::sqrt(double((a[0] - p[0]) * (a[0] - p[0]) + (a[1] - p[1]) * (a[1] - p[1]) +
                                               (a[2] - p[2]) * (a[2] - p[2])));
          worst = std::max(worst, std::abs(len - double(med[k])));
          spread = std::max(spread, std::abs(double(a[0]) - double(g.gen[((0 * 12 + 0) * 5 + k) * 4])));
        }
    CHECK(worst < tol);
    CHECK(spread > 1e-3);  // the joints do move
    // Same seed, same motion; another seed, another motion.
    CHECK(max_abs_diff(pipeline::generate(m, cond, o).gen, g.gen) == 0.0);
    o.seed = 99;
    CHECK(max_abs_diff(pipeline::generate(m, cond, o).gen, g.gen) > 0.0);
  };
  Rng r1(18), r2(18);
  model::Vrnn<float, model::RotationFkDecoder> mf(r1, tiny_config(5), s);
  model::Vrnn<double, model::RotationFkDecoder> md(r2, tiny_config(5), s);
  check(mf, kBoneLengthFloat);
  check(md, kBoneLengthDouble);
}

TEST_CASE("Vrnn: bad inputs give clear errors") {
  Rng rng(19);
  CHECK(error_message([&] { model::Vrnn<double, model::RotationFkDecoder> m(rng, tiny_config(4), chain3()); })
            .find("the skeleton has 3 joints but the model has K = 4") != std::string::npos);
  model::Vrnn<double, model::PositionDecoder> m(rng, tiny_config(3), chain3());
  CHECK(error_message([&] {
          Rng n(0);
          m.encode(Tensor<double>::zeros({1, 4, 5, 4}), n);
        }).find("(B, T, 3, 4)") != std::string::npos);
  CHECK(error_message([&] { pipeline::generate(m, Tensor<double>::zeros({3, 3, 4})); }).find("5 conditioning frames") !=
        std::string::npos);
  Skeleton bad = chain3();
  bad.order = {1, 0, 2};
  CHECK(error_message([&] { m.set_skeleton(bad); }).find("Vrnn") != std::string::npos);
}
