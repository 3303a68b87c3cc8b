// The sparse keypoint encoder (model/sparse_encoder.hpp): identical to the dense encoder on a fully
// occupied grid (both tails), gradients through it in double, empty frames, and the detector templated
// on it running forward and backward on a voxelized humanoid.
#include <marionette/data/normalize.hpp>
#include <marionette/data/synth.hpp>
#include <marionette/data/voxelize.hpp>
#include <marionette/model/sparse_encoder.hpp>
#include <marionette/ops/loss.hpp>

#include "model_testing.hpp"
#include "testing.hpp"

using namespace marionette;
using namespace marionette::model;
using namespace mt_test;

namespace {
constexpr double kSameAsDenseDouble = 1e-9;  // sparse vs dense encoder on a full grid, double
constexpr double kSameAsDenseFloat = 2e-3;   // ... in float (fast kernels), values and gradients

// A ball of radius r at a seeded position in each of n frames (values `value`).
template <class T>
Tensor<T> ball_voxels(index_t n, int G, std::uint64_t seed, int r = 5, T value = T(1)) {
  Rng rng(seed);
  Tensor<T> v = Tensor<T>::zeros({n, 1, G, G, G});
  for (index_t b = 0; b < n; ++b) {
    const int cx = 8 + int(rng.below(16)), cy = 8 + int(rng.below(16)), cz = 8 + int(rng.below(16));
    for (int i = 0; i < G; ++i)
      for (int j = 0; j < G; ++j)
        for (int k = 0; k < G; ++k)
          if ((i - cx) * (i - cx) + (j - cy) * (j - cy) + (k - cz) * (k - cz) < r * r)
            v[(((b * G + i) * G + j) * G) + k] = value;
  }
  return v;
}

template <class T, class Enc>
void randomize(Enc& e, std::uint64_t seed) {
  Rng rng(seed);
  for (auto& p : e.parameters()) nn::init::normal_(p, rng, 0.0, 0.3);  // every path carries signal
}
}  // namespace

TEST_CASE("sparse encoder: same parameters as the dense encoder, and the same output on a full grid") {
  const DetectorConfig c = tiny_detector_config("sparse");
  Rng r1(7), r2(7), r3(7);
  DenseEncoder<double> dense(r1, c, c.width);
  SparseEncoder<double> sp(r2, c, c.width);
  SparseEncoder<double, SparseTail::Sparse> spt(r3, c, c.width);
  auto pd = dense.named_parameters(), ps = sp.named_parameters(), pt = spt.named_parameters();
  REQUIRE(pd.size() == ps.size());
  REQUIRE(pd.size() == pt.size());
  for (std::size_t i = 0; i < pd.size(); ++i) {
    CHECK(pd[i].first == ps[i].first);
    CHECK(max_abs_diff(pd[i].second.value(), ps[i].second.value()) == 0);
  }
  randomize<double>(dense, 8);
  sp.copy_parameters_from(dense);
  spt.copy_parameters_from(dense);
  // Every cell active (soft values in [0.25, 1]): submanifold = "same" dense conv, GN over active sites =
  // GN over the grid, the downsample covers every coarse cell.
  Rng rng(9);
  Var<double> vox(Tensor<double>::uniform({1, 1, c.grid, c.grid, c.grid}, rng, 0.25, 1.0));
  Tensor<double> yd = dense(vox).value();
  CHECK(yd.shape() == Shape{1, c.width, c.grid / 4, c.grid / 4, c.grid / 4});
  CHECK(rel_max_diff(sp(vox).value(), yd) <= kSameAsDenseDouble);
  CHECK(rel_max_diff(spt(vox).value(), yd) <= kSameAsDenseDouble);
}

TEST_CASE("sparse encoder: on a full grid the fast float kernels give the dense encoder's output and gradients") {
  const DetectorConfig c = tiny_detector_config("sparse");
  Rng r1(17);
  DenseEncoder<float> dense(r1, c, c.width);
  SparseEncoder<float> sp(r1, c, c.width);
  SparseEncoder<float, SparseTail::Sparse> spt(r1, c, c.width);
  randomize<float>(dense, 18);
  sp.copy_parameters_from(dense);
  spt.copy_parameters_from(dense);
  Rng rng(19);
  Var<float> vox(Tensor<float>::uniform({1, 1, c.grid, c.grid, c.grid}, rng, 0.25, 1.0));
  const Tensor<float> probe = Tensor<float>::uniform({1, c.width, c.grid / 4, c.grid / 4, c.grid / 4}, rng, -1, 1);
  Var<float> yd = dense(vox);
  yd.backward(probe);
  auto check_against_dense = [&](auto& enc) {
    Var<float> y = enc(vox);
    CHECK(rel_max_diff(y.value(), yd.value()) <= kSameAsDenseFloat);
    y.backward(probe);
    auto pd = dense.named_parameters(), ps = enc.named_parameters();
    for (std::size_t i = 0; i < pd.size(); ++i) {
      INFO(ps[i].first);
      REQUIRE(ps[i].second.has_grad());
      CHECK(rel_max_diff(ps[i].second.grad(), pd[i].second.grad()) <= kSameAsDenseFloat);
    }
  };
  check_against_dense(sp);
  check_against_dense(spt);
}

TEST_CASE("sparse encoder: gradient check (double) through both tails, from the voxels to the deepest weights") {
  const DetectorConfig c = tiny_detector_config("sparse");
  Rng rng(11);
  SparseEncoder<double> a(rng, c, c.width);
  SparseEncoder<double, SparseTail::Sparse> b(rng, c, c.width);
  randomize<double>(a, 12);
  randomize<double>(b, 13);
  Var<double> vox(ball_voxels<double>(2, c.grid, 14, 5, 0.7));
  GradcheckOptions opt;
  opt.max_checks = 4;
  opt.eps = 1e-5;  // the error is rounding (it grows as 1/eps below this), not a kink
  opt.check_accumulate = false;  // parameters are module leaves; the contract is tested per op
  auto probes = [](const auto& enc) {
    std::vector<Var<double>> p;
    for (auto& [n, v] : enc.named_parameters())
      if (n == "b1.conv.weight" || n == "r1.conv2.weight" || n == "r1.skip_conv.weight" || n == "p2.gn.weight" ||
          n == "hg.u1.conv.weight" || n == "r2.conv1.bias")
        p.push_back(v);
    return p;
  };
  auto pa = probes(a), pb = probes(b);
  REQUIRE(pa.size() == 6);
  REQUIRE(pb.size() == 6);
  expect_gradcheck([&](const auto&) { return a(vox); }, pa, opt);
  expect_gradcheck([&](const auto&) { return b(vox); }, pb, opt);
}

TEST_CASE("sparse encoder: empty frames, soft occupancy, bad shapes") {
  const DetectorConfig c = tiny_detector_config("sparse");
  Rng rng(21);
  SparseEncoder<float> e(rng, c, c.width);
  SparseEncoder<float, SparseTail::Sparse> f(rng, c, c.width);
  Tensor<float> v = ball_voxels<float>(3, c.grid, 22, 6, 0.3f);
  std::fill(v.data() + v.numel() / 3, v.data() + 2 * v.numel() / 3, 0.f);  // frame 1 empty
  Var<float> y = e(Var<float>(v)), z = f(Var<float>(v));
  CHECK(y.shape() == Shape{3, c.width, 8, 8, 8});
  CHECK(z.shape() == Shape{3, c.width, 8, 8, 8});
  for (float a : y.value()) CHECK(std::isfinite(a));
  // With a sparse tail an empty frame gives all-zero features.
  const index_t per = z.numel() / 3;
  double m = 0;
  for (index_t i = per; i < 2 * per; ++i) m = std::max(m, double(std::abs(z.value()[i])));
  CHECK(m == 0);
  // A batch with no active site at all.
  Var<float> none(Tensor<float>::zeros({2, 1, c.grid, c.grid, c.grid}), true);
  Var<float> zn = f(none);
  for (float a : zn.value()) CHECK(a == 0);
  CHECK(e(none).shape() == Shape{2, c.width, 8, 8, 8});
  CHECK(error_message([&] { e(Var<float>(Tensor<float>::zeros({1, 1, 16, 16, 16}))); }).find("SparseEncoder") !=
        std::string::npos);
}

TEST_CASE("sparse encoder: the detector on a voxelized humanoid, forward and backward") {
  DetectorConfig c = tiny_detector_config("sparse");
  SynthClip clip = synthesize(Body::Humanoid, "walk", 2, 3000, 5);
  ClipNormalization norm = ClipNormalization::fit(clip.seq);
  Tensor<float> v = voxelize(norm.to_normalized(clip.seq), c.grid);  // (T, 1, G, G, G)
  Var<float> vox(v.reshape(std::vector<index_t>{1, 2, 1, c.grid, c.grid, c.grid}));
  Rng rng(31);
  KeypointDetector<float, SparseEncoder<float>> det(rng, c);
  auto o = det.forward(vox);
  CHECK(o.keypoints.shape() == Shape{1, 2, 3, 4});
  CHECK(o.recon.shape() == Shape{1, 2, 1, c.grid, c.grid, c.grid});
  Var<float> loss = add(bce(o.recon, vox.detach()), mean(o.keypoints));
  CHECK(std::isfinite(loss.item()));
  loss.backward();
  for (auto& [n, p] : det.named_parameters())
    if (n == "enc.b1.conv.weight" || n == "ctx_enc.b1.conv.weight" || n == "enc.r1.conv1.weight") {
      INFO(n);
      REQUIRE(p.has_grad());
      double g = 0;
      for (float x : p.grad()) g += std::abs(double(x));
      CHECK(std::isfinite(g));
      CHECK(g > 0);
    }
}

TEST_CASE("sparse encoder: ConfiguredEncoder picks the encoder from the config, with DenseEncoder's names") {
  DetectorConfig c = tiny_detector_config("sparse");
  Var<float> vox(ball_voxels<float>(1, c.grid, 41, 6, 1.f));
  for (const std::string kind : {"dense", "sparse"}) {
    INFO(kind);
    c.encoder = kind;
    Rng r1(42), r2(42);
    ConfiguredEncoder<float> any(r1, c, c.width);
    CHECK(any.is_sparse() == (kind == "sparse"));
    Tensor<float> ref;
    std::vector<std::string> names;
    if (kind == "dense") {
      DenseEncoder<float> e(r2, c, c.width);
      ref = e(vox).value();
      for (auto& [n, p] : e.named_parameters()) names.push_back(n);
    } else {
      SparseEncoder<float> e(r2, c, c.width);
      ref = e(vox).value();
      for (auto& [n, p] : e.named_parameters()) names.push_back(n);
    }
    CHECK(max_abs_diff(any(vox).value(), ref) == 0);
    auto np = any.named_parameters();
    REQUIRE(np.size() == names.size());
    for (std::size_t i = 0; i < np.size(); ++i) CHECK(np[i].first == names[i]);
  }
  c.encoder = "sparse";
  Rng rng(43);
  KeypointDetector<float, ConfiguredEncoder<float>> det(rng, c);
  Var<float> clip(ball_voxels<float>(2, c.grid, 44, 6, 1.f).reshape(std::vector<index_t>{1, 2, 1, c.grid, c.grid, c.grid}));
  CHECK(det.forward(clip, false).keypoints.shape() == Shape{1, 2, 3, 4});
  c.encoder = "nope";
  CHECK(error_message([&] { ConfiguredEncoder<float> e(rng, c, c.width); }).find("dense or sparse") != std::string::npos);
}
