// Clip preparation (data/normalize.hpp, data/voxelize.hpp): spec 1.4 normalization and its exact inverse,
// spec 1.5 binning into known cells, the linspace convention, occupied-voxel lists, spec 1.3 crops with
// the padding fixed.
#include <marionette/data/normalize.hpp>
#include <marionette/data/voxelize.hpp>

#include <set>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;

namespace {

constexpr double kRoundTripRel = 1e-5;  // from_normalized(to_normalized(p)) vs p, relative to the clip size L
constexpr double kFormulaTol = 1e-9;    // double formula checks

Sequence random_clip(int T, int N, std::uint64_t seed, double scale, const Eigen::Vector3d& shift) {
  Rng rng(seed);
  Sequence s;
  s.source = "random_clip";
  for (int t = 0; t < T; ++t) {
    Points p(N + t, 3);  // frames of different sizes
    for (Eigen::Index i = 0; i < p.rows(); ++i)
      for (int c = 0; c < 3; ++c) p(i, c) = float(shift[c] + scale * rng.uniform(0, c == 1 ? 1.0 : 0.4));
    s.frames.push_back(p);
  }
  return s;
}

}  // namespace

TEST_CASE("ClipNormalization: spec 1.4 values, the longest axis spans [-1, 1), exact round trip") {
  // Millimetres, far from the origin: the round trip must still hold to 1e-5 of the clip size.
  const Sequence clip = random_clip(6, 300, 1, 1700.0, Eigen::Vector3d(1e4, -300, 42));
  const ClipNormalization n = ClipNormalization::fit(clip);
  Eigen::Vector3d lo = Eigen::Vector3d::Constant(1e30), hi = -lo;
  for (const Points& f : clip.frames)
    for (Eigen::Index i = 0; i < f.rows(); ++i) {
      lo = lo.cwiseMin(f.row(i).cast<double>().transpose());
      hi = hi.cwiseMax(f.row(i).cast<double>().transpose());
    }
  CHECK((n.bmin - lo).norm() == 0);
  CHECK(n.L == doctest::Approx((hi - lo).maxCoeff()));
  CHECK(n.L == doctest::Approx(hi[1] - lo[1]));  // y is the long axis of random_clip

  const Sequence x = n.to_normalized(clip);
  Eigen::Vector3d xlo = Eigen::Vector3d::Constant(1e30), xhi = -xlo;
  for (const Points& f : x.frames) {
    xlo = xlo.cwiseMin(f.colwise().minCoeff().cast<double>().transpose());
    xhi = xhi.cwiseMax(f.colwise().maxCoeff().cast<double>().transpose());
  }
  for (int c = 0; c < 3; ++c) CHECK(xlo[c] == doctest::Approx(-1.0));  // every axis starts at -1
  CHECK(n.to_normalized(hi)[1] < 1.0);  // [-1, 1) in double; the float points may round up to 1
  CHECK(xhi[1] <= 1.0);
  CHECK(xhi[1] > 1.0 - 1e-3);
  CHECK(xhi[0] < 0);  // the short axes are not centred

  const Sequence back = n.from_normalized(x);
  double worst = 0;
  for (std::size_t t = 0; t < clip.frames.size(); ++t)
    worst = std::max(worst, double((back.frames[t] - clip.frames[t]).cwiseAbs().maxCoeff()));
  CHECK(worst / n.L < kRoundTripRel);

  // The formula with scale and offset, on one point, and its inverse.
  const ClipNormalization s = ClipNormalization::fit(clip, 0.8, Eigen::Vector3d(0.1, 0, -0.2));
  const Eigen::Vector3d p(1e4 + 3, -100, 50);
  const Eigen::Vector3d want = (2 * 0.8 * (p - s.bmin) / (s.L + 1e-5)).array() - 1 + Eigen::Array3d(0.1, 0, -0.2);
  CHECK((s.to_normalized(p) - want).norm() < kFormulaTol);
  CHECK((s.from_normalized(s.to_normalized(p)) - p).norm() / s.L < kFormulaTol);
  CHECK(s.length_from_normalized(s.length_to_normalized(12.5)) == doctest::Approx(12.5));

  // Ground-truth joints (T, J, 3) get the same transform as points.
  GroundTruth g{Tensor<float>({2, 1, 3}), {-1}, {"j"}};
  for (int t = 0; t < 2; ++t)
    for (int c = 0; c < 3; ++c) g.joints.at({t, 0, c}) = clip.frames[std::size_t(t)](5, c);
  const GroundTruth gn = n.to_normalized(g);
  for (int c = 0; c < 3; ++c) CHECK(gn.joints.at({1, 0, c}) == x.frames[1](5, c));
  const GroundTruth gb = n.from_normalized(gn);
  CHECK(max_abs_diff(gb.joints, g.joints) / n.L < kRoundTripRel);

  Sequence none;
  CHECK_THROWS_AS(ClipNormalization::fit(none), Error);
  CHECK_THROWS_AS(n.to_normalized(Tensor<float>::zeros({2, 4})), Error);
}

TEST_CASE("voxel_cell: spec 1.5 binning of known coordinates, clamped") {
  constexpr int G = 64;
  CHECK(voxel_cell(-1.0, G) == 0);
  CHECK(voxel_cell(-1.2, G) == 0);   // clamped
  CHECK(voxel_cell(0.0, G) == 31);   // 1 / (2/64 + 1e-5) = 31.99: the 1e-5 shifts the middle down
  CHECK(voxel_cell(-1.0 + 0.0313, G) == 1);
  CHECK(voxel_cell(-1.0 + 0.0312, G) == 0);
  CHECK(voxel_cell(0.999, G) == 63);
  CHECK(voxel_cell(1.0, G) == 63);   // 2 / 0.03126 = 63.98
  CHECK(voxel_cell(3.0, G) == 63);   // clamped
  CHECK(voxel_cell(std::numeric_limits<double>::quiet_NaN(), G) == 0);
  CHECK(voxel_cell(0.5, 4) == 2);    // (1.5) / (0.5 + 1e-5) = 2.9999
  CHECK(voxel_cell(-0.5, 4) == 0);   // 0.5 / 0.50001 = 0.99998
}

TEST_CASE("voxel_center: the linspace convention") {
  CHECK(voxel_center(0, 64) == -1.0);
  CHECK(voxel_center(63, 64) == 1.0);
  for (int i = 0; i < 64; ++i) CHECK(voxel_center(i, 64) == doctest::Approx(i / 31.5 - 1));  // spec 7
  CHECK(voxel_center(5, 16) == doctest::Approx(-1 + 10.0 / 15));
}

TEST_CASE("voxelize: known points land in known cells, (T,1,G,G,G) in (x,y,z) order; occupied lists agree") {
  constexpr int G = 8;
  Sequence s;
  Points a(4, 3);
  a << -1, -1, -1,        // cell (0,0,0)
      0.99f, -1, -1,      // (7,0,0)
      -1, 0.3f, 0.99f,    // (0,5,7): (1.3)/(0.25001) = 5.1998
      -1, 0.3f, 0.99f;    // duplicate
  Points b(1, 3);
  b << 0.1f, -0.6f, 0.2f;  // (4,1,4)
  s.frames = {a, b};
  const Tensor<float> v = voxelize(s, G);
  REQUIRE(v.shape() == Shape({2, 1, G, G, G}));
  double total = 0;
  for (index_t i = 0; i < v.numel(); ++i) total += v[i];
  CHECK(total == 4);
  CHECK(v.at({0, 0, 0, 0, 0}) == 1);
  CHECK(v.at({0, 0, 7, 0, 0}) == 1);
  CHECK(v.at({0, 0, 0, 5, 7}) == 1);
  CHECK(v.at({1, 0, 4, 1, 4}) == 1);
  CHECK(v.at({1, 0, 4, 4, 1}) == 0);

  const std::vector<VoxelCoords> o1 = occupied_voxels(s, G), o2 = occupied_voxels(v);
  REQUIRE(o1.size() == 2);
  REQUIRE(o1[0].rows() == 3);
  CHECK(o1[0] == o2[0]);
  CHECK(o1[1] == o2[1]);
  CHECK(o1[0].row(0) == Eigen::Matrix<std::int32_t, 1, 3>(0, 0, 0));  // dense memory order
  CHECK(o1[0].row(1) == Eigen::Matrix<std::int32_t, 1, 3>(0, 5, 7));
  CHECK(o1[0].row(2) == Eigen::Matrix<std::int32_t, 1, 3>(7, 0, 0));
  const Points c = voxel_centers(o1[1], G);
  CHECK(c(0, 0) == doctest::Approx(voxel_center(4, G)));

  // A realistic clip: the normalized points of a random clip all fall inside, both lists agree.
  const Sequence clip = random_clip(3, 500, 4, 1.7, Eigen::Vector3d(0.3, 0, -2));
  const Sequence x = ClipNormalization::fit(clip).to_normalized(clip);
  const std::vector<VoxelCoords> p1 = occupied_voxels(x, 64), p2 = occupied_voxels(voxelize(x, 64));
  for (std::size_t t = 0; t < 3; ++t) CHECK(p1[t] == p2[t]);
  CHECK_THROWS_AS(occupied_voxels(Tensor<float>::zeros({2, 2, 4, 4, 4})), Error);
}

TEST_CASE("temporal crops: always T frames, stride s, uniform starts, short clips padded with the last frame") {
  Rng rng(5);
  // Long clip: start uniform in [0, L-1-s(T-1)].
  std::set<int> starts;
  for (int k = 0; k < 2000; ++k) {
    const std::vector<int> idx = crop_indices(100, 10, 5, rng);
    REQUIRE(idx.size() == 10);
    for (int i = 1; i < 10; ++i) CHECK(idx[std::size_t(i)] - idx[std::size_t(i - 1)] == 5);
    CHECK(idx.back() <= 99);
    starts.insert(idx[0]);
  }
  CHECK(*starts.begin() == 0);
  CHECK(*starts.rbegin() == 100 - 1 - 45);
  CHECK(starts.size() == 55);

  // Short clips (the case the original got wrong): still T frames, padded with the last frame.
  for (int L : {1, 3, 9, 10, 15, 19}) {
    for (int s : {1, 2}) {
      for (int k = 0; k < 50; ++k) {
        const std::vector<int> idx = crop_indices(L, 10, s, rng);
        CAPTURE(L);
        CAPTURE(s);
        REQUIRE(idx.size() == 10);
        CHECK(idx.front() >= 0);
        CHECK(idx.back() <= L - 1);
        for (int i = 1; i < 10; ++i) CHECK(idx[std::size_t(i)] >= idx[std::size_t(i - 1)]);
        if (L < 10 * s) CHECK(idx.front() < s);  // start in [0, T*s - 1 - s(T-1)] = [0, s-1]
      }
    }
  }
  const std::vector<int> one = crop_indices(1, 10, 3, rng);
  CHECK(one == std::vector<int>(10, 0));

  // temporal_crop on a sequence, and the matching ground-truth frames.
  Sequence seq;
  seq.frame_time = 0.01;
  for (int t = 0; t < 4; ++t) seq.frames.push_back(Points::Constant(2, 3, float(t)));
  std::vector<int> idx;
  const Sequence c = temporal_crop(seq, 10, 2, rng, &idx);
  REQUIRE(c.frames.size() == 10);
  CHECK(c.frame_time == doctest::Approx(0.02));
  CHECK(c.frames.back()(0, 0) == 3.0f);
  for (std::size_t i = 0; i < 10; ++i) CHECK(c.frames[i](1, 2) == float(idx[i]));
  GroundTruth g{Tensor<float>({4, 2, 3}), {-1, 0}, {"a", "b"}};
  for (index_t i = 0; i < g.joints.numel(); ++i) g.joints[i] = float(i / 6);
  const GroundTruth gc = select_frames(g, idx);
  REQUIRE(gc.joints.shape() == Shape({10, 2, 3}));
  for (std::size_t i = 0; i < 10; ++i) CHECK(gc.joints.at({index_t(i), 1, 2}) == float(idx[i]));
  CHECK_THROWS_AS(crop_indices(0, 10, 1, rng), Error);
  CHECK_THROWS_AS(select_frames(seq, {0, 4}), Error);
}
