// Stage-1 model pieces (spec 2, 3, 6): affinity parameterization, every loss against hand-computed
// values or gradchecks, and the detector's shapes and initial "copy frame 1" behaviour.
#include <marionette/model/affinity.hpp>
#include <marionette/model/keypoint_detector.hpp>
#include <marionette/model/losses.hpp>

#include "model_testing.hpp"
#include "testing.hpp"

using namespace marionette;
using namespace marionette::model;
using namespace mt_test;

namespace {
constexpr double kLossExact = 1e-9;  // hand-computed loss values in double
}

TEST_CASE("affinity: ones init gives uniform rows over the other keypoints, zero diagonal") {
  Affinity<double> aff(5);
  Tensor<double> An = aff.decomposed().value();
  CHECK(An.shape() == Shape({2, 5, 5}));
  for (int n = 0; n < 2; ++n)
    for (int i = 0; i < 5; ++i) {
      double row = 0;
      for (int j = 0; j < 5; ++j) {
        double a = An.at({n, i, j});
        if (i == j) CHECK(a == 0.0);
        else CHECK(a == doctest::Approx(0.25).epsilon(kLossExact));
        row += a;
      }
      CHECK(row == doctest::Approx(1.0).epsilon(kLossExact));
    }
  // The zero-diagonal insertion maps W[i, j] to A[i, j] for j < i and A[i, j + 1] for j >= i.
  aff.logits.value().at({1, 2, 3}) = 5.0;  // row 2, 4th "other" = keypoint 4
  Tensor<double> B = aff.decomposed().value();
  CHECK(B.at({1, 2, 4}) > B.at({1, 2, 3}));
  CHECK(aff.combined().shape() == Shape({5, 5}));
  expect_gradcheck([&](const auto& in) {
    aff.logits = in[0];
    return aff.combined();
  }, {rand_var({2, 5, 4}, 3)});
}

TEST_CASE("volume loss: hand-computed value and gradient check") {
  // One frame, two keypoints at (0,0,0) and (1,0,0); points (0.1,0,0) -> k0 (0.01), (0.7,0,0) -> k1 (0.09).
  Var<double> mu(Tensor<double>::from({1, 2, 3}, {0, 0, 0, 1, 0, 0}), true);
  std::vector<Tensor<double>> pts = {Tensor<double>::from({2, 3}, {0.1, 0, 0, 0.7, 0, 0})};
  CHECK(volume_loss(mu, pts).item() == doctest::Approx(0.05).epsilon(kLossExact));
  // An empty frame is skipped, not counted.
  Var<double> mu2(Tensor<double>::from({2, 2, 3}, {0, 0, 0, 1, 0, 0, 0, 0, 0, 1, 0, 0}), true);
  std::vector<Tensor<double>> pts2 = {pts[0], Tensor<double>()};
  CHECK(volume_loss(mu2, pts2).item() == doctest::Approx(0.05).epsilon(kLossExact));
  Rng rng(4);
  std::vector<Tensor<double>> rp = {Tensor<double>::uniform({7, 3}, rng), Tensor<double>::uniform({5, 3}, rng)};
  expect_gradcheck([&](const auto& in) { return volume_loss(in[0], rp); }, {rand_var({2, 3, 3}, 9)});
}

TEST_CASE("joint supervision loss (GT-supervised variant): hand-computed value, gradient check, K < J refused") {
  // B = 1, T = 2, K = 3, J = 2: keypoint 2 is not supervised.
  Var<double> mu(Tensor<double>::from({1, 2, 3, 3}, {0, 0, 0, 1, 0, 0, 5, 5, 5,     // t = 0
                                                     0, 1, 0, 0, 0, 2, -4, 3, 7}),  // t = 1
                 true);
  Tensor<double> gt = Tensor<double>::from({1, 2, 2, 3}, {0, 0, 1, 1, 2, 0,    // |.|^2 = 1, 4
                                                          0, 1, 0, 0, 0, -1}); // 0, 9
  Var<double> L = joint_supervision_loss(mu, gt);
  CHECK(L.item() == doctest::Approx(14.0 / 4).epsilon(kLossExact));
  L.backward();
  // d/dmu = 2 (mu - g) / (B T J); zero for the unsupervised keypoint 2.
  CHECK(mu.grad().at({0, 0, 0, 2}) == doctest::Approx(2 * (0 - 1) / 4.0).epsilon(kLossExact));
  CHECK(mu.grad().at({0, 1, 1, 2}) == doctest::Approx(2 * (2 + 1) / 4.0).epsilon(kLossExact));
  for (int t = 0; t < 2; ++t)
    for (int d = 0; d < 3; ++d) CHECK(mu.grad().at({0, t, 2, d}) == 0.0);
  Rng rng(21);
  Tensor<double> g2 = Tensor<double>::uniform({2, 3, 4, 3}, rng);
  expect_gradcheck([&](const auto& in) { return joint_supervision_loss(in[0], g2); }, {rand_var({2, 3, 4, 3}, 22)});
  expect_gradcheck([&](const auto& in) { return joint_supervision_loss(in[0], g2); }, {rand_var({2, 3, 6, 3}, 23)});
  // K < J: some joint has no keypoint.
  const std::string msg = error_message([&] { joint_supervision_loss(Var<double>(Tensor<double>::zeros({2, 3, 3, 3})), g2); });
  CHECK(msg.find("3 keypoints but 4 ground-truth joints") != std::string::npos);
  CHECK(error_message([&] { joint_supervision_loss(Var<double>(Tensor<double>::zeros({2, 2, 4, 3})), g2); })
            .find("need shape (B, T, J, 3)") != std::string::npos);
}

TEST_CASE("window consistency loss (not the paper's): hand-computed value, gradient check, shapes refused") {
  // N = 2 clips, T = 2, K = 2. Pair 0: clip 0 frame 1 <-> clip 1 frame 0, where clip 1's frame is clip 0's
  // scaled by 2 and shifted by (1, 0, -1); pair 1: clip 0 frame 0 <-> clip 1 frame 1 with the identity map.
  Var<double> mu(Tensor<double>::from({2, 2, 2, 3}, {0, 0, 0, 1, 1, 1,      // clip 0, t = 0
                                                     1, 2, 3, 0, 0, 0,      // clip 0, t = 1
                                                     0, 1, 1, 0, 0, 0,      // clip 1, t = 0
                                                     0, 0, 1, 1, 1, 1}),    // clip 1, t = 1
                 true);
  Tensor<double> scale = Tensor<double>::from({2, 1, 3}, {2, 2, 2, 1, 1, 1});
  Tensor<double> shift = Tensor<double>::from({2, 1, 3}, {1, 0, -1, 0, 0, 0});
  Var<double> L = window_consistency_loss(mu, {1, 0}, {2, 3}, scale, shift);
  // Pair 0: k0 (1,2,3) - (2*(0,1,1) + (1,0,-1)) = (0,0,2) -> 4; k1 (0,0,0) - (1,0,-1) -> 2.
  // Pair 1: k0 (0,0,0) - (0,0,1) -> 1; k1 (1,1,1) - (1,1,1) -> 0. Mean over 4 (pair, keypoint) rows.
  CHECK(L.item() == doctest::Approx(7.0 / 4).epsilon(kLossExact));
  L.backward();
  CHECK(mu.grad().at({0, 1, 0, 2}) == doctest::Approx(2 * 2 / 4.0).epsilon(kLossExact));     // d/d a = 2 d / 4
  CHECK(mu.grad().at({1, 0, 0, 2}) == doctest::Approx(-2 * 2 * 2 / 4.0).epsilon(kLossExact)); // d/d b = -2 s d / 4
  CHECK(mu.grad().at({1, 1, 1, 0}) == 0.0);
  Rng rng(31);
  Tensor<double> s3 = Tensor<double>::uniform({3, 1, 3}, rng), t3 = Tensor<double>::uniform({3, 1, 3}, rng);
  expect_gradcheck([&](const auto& in) { return window_consistency_loss(in[0], {0, 2, 4}, {3, 5, 1}, s3, t3); },
                   {rand_var({2, 3, 4, 3}, 32)});
  CHECK(window_consistency_loss(mu, {}, {}, Tensor<double>::zeros({0, 1, 3}), Tensor<double>::zeros({0, 1, 3})).item() == 0.0);
  CHECK(error_message([&] { window_consistency_loss(mu, {0}, {1}, s3, t3); }).find("1 pairs need (1, 1, 3)") !=
        std::string::npos);
}

TEST_CASE("intensity floor: hand-computed, zero over the floor, gradient check, and its place in the total") {
  // One frame of three keypoints, raw intensities 2, 0.5, 0.2: alpha = raw / (2 + 1e-6), so 1, ~0.25, ~0.1.
  // Only the two under kIntensityFloor = 0.3 count: ((0.3 - a1)^2 + (0.3 - a2)^2) / 3.
  Var<double> raw(Tensor<double>::from({1, 1, 3}, {2.0, 0.5, 0.2}), true);
  const double m = 2 + 1e-6, a1 = 0.5 / m, a2 = 0.2 / m;
  Var<double> L = intensity_floor_loss(raw);
  CHECK(L.item() == doctest::Approx(((0.3 - a1) * (0.3 - a1) + (0.3 - a2) * (0.3 - a2)) / 3).epsilon(kLossExact));
  L.backward();
  // d/d raw_1 = 2 (0.3 - a1) (-1/m) / 3; the brightest keypoint gains from the others: sum 2 (0.3 - a_k) raw_k / m^2 / 3.
  CHECK(raw.grad()[1] == doctest::Approx(-2 * (0.3 - a1) / m / 3).epsilon(kLossExact));
  CHECK(raw.grad()[0] == doctest::Approx(2 * ((0.3 - a1) * 0.5 + (0.3 - a2) * 0.2) / (m * m) / 3).epsilon(kLossExact));
  // Every keypoint at or over 0.3 of the brightest: exactly 0, with no gradient.
  Var<double> bright(Tensor<double>::from({2, 1, 2}, {1.0, 0.31, 0.5, 0.4}), true);
  Var<double> Lb = intensity_floor_loss(bright);
  CHECK(Lb.item() == 0.0);
  Lb.backward();
  for (double g : bright.grad()) CHECK(g == 0.0);
  // Gradient check (B = 2, T = 3, K = 4), values away from the kinks (alpha = 0.3 and ties for the maximum).
  Tensor<double> r = Tensor<double>::from({2, 3, 4}, {1.0, 0.1, 0.5, 0.05, 0.2, 0.9, 0.12, 0.6, 0.7, 0.3, 0.02, 0.15,
                                                      0.4, 0.03, 0.8, 0.25, 0.11, 0.07, 0.5, 0.9, 0.6, 0.05, 0.09, 1.1});
  expect_gradcheck([&](const auto& in) { return intensity_floor_loss(in[0]); }, {Var<double>(r, true)});
  CHECK(error_message([&] { intensity_floor_loss(Var<double>(Tensor<double>::ones({2, 3}))); }).find("(B, T, K)") !=
        std::string::npos);
  // In stage1_losses: 0 (and absent from the total) at weight 0; w_floor times the term otherwise.
  const int K = 4;
  Affinity<double> aff(K);
  Rng rng(41);
  std::vector<Tensor<double>> pts(6, Tensor<double>::uniform({5, 3}, rng));
  Var<double> mu = rand_var({2, 3, K, 3}, 42, false, -0.3, 0.3);
  LossWeights w0, w1;
  w1.floor = 7;
  auto L0 = stage1_losses(mu, Var<double>(r), Var<double>(), Var<double>(), aff.combined(), aff.decomposed(), pts, w0);
  auto L1 = stage1_losses(mu, Var<double>(r), Var<double>(), Var<double>(), aff.combined(), aff.decomposed(), pts, w1);
  CHECK(L0.floor.item() == 0.0);
  CHECK(L1.floor.item() == doctest::Approx(intensity_floor_loss(Var<double>(r)).item()).epsilon(kLossExact));
  CHECK(L1.floor.item() > 0);
  CHECK(L1.total.item() - L0.total.item() == doctest::Approx(7 * L1.floor.item()).epsilon(1e-9));
}

TEST_CASE("graph losses: hand-computed on two keypoints") {
  // B=1, T=3, K=2: keypoint 0 fixed at the origin, keypoint 1 at x = 1, 2, 3.
  Tensor<double> m = Tensor<double>::zeros({1, 3, 2, 3});
  for (int t = 0; t < 3; ++t) m.at({0, t, 1, 0}) = t + 1;
  Var<double> mu(m, true);
  Var<double> raw(Tensor<double>::full({1, 3, 2}, 0.5));
  Tensor<double> a({2, 2}), an({2, 2, 2});
  a.fill(0); a.at({0, 1}) = 1; a.at({1, 0}) = 1;
  an.fill(0); an.at({0, 0, 1}) = 1; an.at({0, 1, 0}) = 1; an.at({1, 0, 1}) = 1; an.at({1, 1, 0}) = 1;
  std::vector<Tensor<double>> pts(3);
  auto L = stage1_losses(mu, Var<double>(raw), Var<double>(), Var<double>(), Var<double>(a), Var<double>(an), pts,
                         LossWeights{});
  // l_t = (t+1)^2 for the off-diagonal pairs: 1, 4, 9; L_local = mean over (t, k, k') of a l = 2*(14)/12.
  CHECK(L.local.item() == doctest::Approx(28.0 / 12).epsilon(kLossExact));
  // |l - mean_t l| = |1-14/3|, |4-14/3|, |9-14/3| = 11/3, 2/3, 13/3 -> sum 26/3, times 2 pairs over 12.
  CHECK(L.time.item() == doctest::Approx(2 * 26.0 / 3 / 12).epsilon(kLossExact));
  // Complex: A_1 = A_2 = a, (a*a)^2 = a -> mean 0.5, over both ordered pairs (n, n') -> 1.
  CHECK(L.complex.item() == doctest::Approx(1.0).epsilon(kLossExact));
  // Velocities: k0 = 0 (cos = 0 by the eps rule), so (1 - 0)/2 = 0.5 for v and for u (u = 0 too).
  CHECK(L.traj.item() == doctest::Approx(0.5 * 2 * 2 / 4).epsilon(kLossExact));
  CHECK(L.sparse.item() == doctest::Approx(0.5).epsilon(kLossExact));
  // Separation: s_0 = 0, s_1 = (-1, 0, 1) on x; D = mean_t s_1^2 = 2/3; two off-diagonal terms.
  CHECK(L.sep.item() == doctest::Approx(std::exp(-(2.0 / 3) * 1250) * 2 / 2).epsilon(kLossExact));
}

TEST_CASE("stage-1 losses: gradient check through every term") {
  const int K = 3;
  Affinity<double> aff(K);
  Rng rng(12);
  aff.logits.value() = Tensor<double>::normal({2, K, K - 1}, rng);
  std::vector<Tensor<double>> pts = {Tensor<double>::uniform({6, 3}, rng), Tensor<double>::uniform({4, 3}, rng),
                                     Tensor<double>::uniform({5, 3}, rng), Tensor<double>::uniform({3, 3}, rng)};
  Var<double> target(Tensor<double>::uniform({1, 4, 1, 2, 2, 2}, rng, 0, 1).cast<double>());
  for (auto& v : target.value()) v = v > 0.5 ? 1.0 : 0.0;
  LossWeights w;
  w.sep = 1e3;  // make the separation term visible at this scale
  auto f = [&](const auto& in) {
    aff.logits = in[2];
    auto L = stage1_losses(in[0], in[1], in[3], target, aff.combined(), aff.decomposed(), pts, w);
    return L.total;
  };
  GradcheckOptions opt;
  opt.rtol = 1e-4;  // the sum of nine terms accumulates more rounding than one op
  expect_gradcheck(f, {rand_var({1, 4, K, 3}, 5, true, -0.3, 0.3), rand_var({1, 4, K}, 6, true, 0.2, 0.9),
                       Var<double>(aff.logits.value().clone(), true), rand_var({1, 4, 1, 2, 2, 2}, 7, true, 0.1, 0.9)},
                   opt);
  // The GT-supervised variant: w_vol on the joint MSE instead of L_vol (K = 3 keypoints, J = 2 joints).
  LossWeights ws = w;
  ws.joint = ws.vol;
  ws.vol = 0;
  Tensor<double> gt = Tensor<double>::uniform({1, 4, 2, 3}, rng, -0.5, 0.5);
  auto fs = [&](const auto& in) {
    aff.logits = in[2];
    return stage1_losses(in[0], in[1], in[3], target, aff.combined(), aff.decomposed(), pts, ws, gt).total;
  };
  expect_gradcheck(fs, {rand_var({1, 4, K, 3}, 15, true, -0.3, 0.3), rand_var({1, 4, K}, 16, true, 0.2, 0.9),
                        Var<double>(aff.logits.value().clone(), true), rand_var({1, 4, 1, 2, 2, 2}, 17, true, 0.1, 0.9)},
                   opt);
  // The total holds w_joint L_joint: moving the GT changes it by exactly that, and a missing GT is refused.
  Var<double> mu0 = rand_var({1, 4, K, 3}, 15, false, -0.3, 0.3), a0 = rand_var({1, 4, K}, 16, false, 0.2, 0.9);
  auto L0 = stage1_losses(mu0, a0, Var<double>(), target, aff.combined(), aff.decomposed(), pts, ws, gt);
  CHECK(L0.joint.item() == doctest::Approx(joint_supervision_loss(mu0, gt).item()).epsilon(kLossExact));
  Tensor<double> gt_far = gt.clone();
  for (auto& v : gt_far) v += 1.0;
  auto L1 = stage1_losses(mu0, a0, Var<double>(), target, aff.combined(), aff.decomposed(), pts, ws, gt_far);
  CHECK(L1.total.item() - L0.total.item() ==
        doctest::Approx(ws.joint * (L1.joint.item() - L0.joint.item())).epsilon(1e-9));
  CHECK(L1.joint.item() > L0.joint.item());
  CHECK(error_message([&] { stage1_losses(mu0, a0, Var<double>(), target, aff.combined(), aff.decomposed(), pts, ws); })
            .find("no ground-truth joints") != std::string::npos);
}

TEST_CASE("DetectorConfig::validate: names the bad field") {
  DetectorConfig c = DetectorConfig::fast();
  c.validate();
  c.grid = 48;
  CHECK(error_message([&] { c.validate(); }).find("'fast': grid 48 must be a multiple of 32") != std::string::npos);
  c = DetectorConfig::fast();
  c.dec_mid = 24;
  CHECK(error_message([&] { c.validate(); }).find("decoder widths 32,24,8") != std::string::npos);
  for (double bad : {0.0, -1.0, std::nan("")}) {
    c = DetectorConfig::fast();
    c.sigma_g = bad;
    CHECK(error_message([&] { c.validate(); }).find("sigma_g") != std::string::npos);
  }
}

TEST_CASE("presets: spec 6.1 table") {
  CHECK(preset("panda").keypoints == 12);
  CHECK(preset("hanco").w.vol == 0.1);
  CHECK(preset("animals").sigma_g == 2.0);
  CHECK(error_message([] { preset("nope"); }).find("unknown preset 'nope'") != std::string::npos);
}

namespace {
template <class T>
Tensor<T> blob_voxels(index_t B, index_t Tn, int G, std::uint64_t seed) {
  Rng rng(seed);
  Tensor<T> v = Tensor<T>::zeros({B, Tn, 1, G, G, G});
  for (index_t b = 0; b < B; ++b)
    for (index_t t = 0; t < Tn; ++t) {
      int cx = 8 + int(rng.below(16)), cy = 8 + int(rng.below(16)), cz = 8 + int(rng.below(16));
      for (int i = 0; i < G; ++i)
        for (int j = 0; j < G; ++j)
          for (int k = 0; k < G; ++k)
            if ((i - cx) * (i - cx) + (j - cy) * (j - cy) + (k - cz) * (k - cz) < 25)
              v[((((b * Tn + t) * G + i) * G + j) * G) + k] = 1;
    }
  return v;
}
}  // namespace

TEST_CASE("keypoint detector: shapes, keypoints in range, decoder starts by copying frame 1") {
  Rng rng(1);
  DetectorConfig c = tiny_detector_config();
  KeypointDetector<float> det(rng, c);
  Var<float> vox(blob_voxels<float>(2, 3, c.grid, 5));
  auto o = det.forward(vox);
  CHECK(o.keypoints.shape() == Shape({2, 3, 3, 4}));
  CHECK(o.recon.shape() == Shape({2, 3, 1, 32, 32, 32}));
  double amax = 0;
  for (float v : o.keypoints.value()) CHECK(std::isfinite(v));
  for (float a : o.alpha.value()) amax = std::max(amax, double(a));
  CHECK(amax == doctest::Approx(1.0).epsilon(1e-4));  // normalized per frame
  for (float m : o.mu.value()) CHECK(std::abs(m) <= 1.0f);
  // Frame 0 of clip 0 is copied: ~0.9933 where v_1 = 1 and ~0.0067 elsewhere (spec 2.5), up to the
  // small initial o.
  const Tensor<float>& r = o.recon.value();
  const Tensor<float>& v = vox.value();
  const index_t G3 = 32 * 32 * 32;
  double worst = 0;
  for (index_t i = 0; i < G3; ++i) worst = std::max(worst, std::abs(double(r[i]) - (v[i] > 0 ? 0.9933 : 0.0067)));
  CHECK(worst < 0.05);
  CHECK(det.num_parameters() > 0);
  CHECK(error_message([&] { det.forward(Var<float>(Tensor<float>::zeros({1, 2, 1, 16, 16, 16}))); })
            .find("KeypointDetector") != std::string::npos);
}

TEST_CASE("keypoint detector: gradient check (double) through decoder, heads and encoder") {
  Rng rng(2);
  DetectorConfig c = tiny_detector_config();
  c.context_width = 4;
  KeypointDetector<double> det(rng, c);
  // Larger weights than the spec's 1e-3 init so that every path carries signal.
  for (auto& p : det.parameters())
    if (p.rank() > 1) nn::init::normal_(p, rng, 0.0, 0.3);
  Var<double> vox(blob_voxels<double>(1, 2, c.grid, 8));
  Var<double> target(blob_voxels<double>(1, 2, c.grid, 9));
  auto named = det.named_parameters();
  std::vector<Var<double>> probe;
  for (auto& [n, p] : named)
    if (n == "heat.weight" || n == "enc.b1.conv.weight" || n == "adjust.weight" || n == "fuse.weight" ||
        n == "ctx_enc.r2.conv1.weight" || n == "enc.hg.u1.conv.weight")
      probe.push_back(p);
  REQUIRE(probe.size() == 6);
  GradcheckOptions opt;
  opt.max_checks = 4;
  opt.eps = 1e-7;  // thousands of leaky-ReLU kinks: a smaller step is less likely to straddle one
  opt.check_accumulate = false;  // parameters are leaves of the module; the contract is tested per op
  expect_gradcheck([&](const auto&) {
    auto o = det.forward(vox);
    return add(bce(o.recon, target), mean(o.keypoints));
  }, probe, opt);
}
