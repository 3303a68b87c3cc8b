// Shrinking-ball medial points (geometry/medial.hpp): the points of a capsule's surface land on its axis, a
// sphere's near its centre, two touching capsules' on their own axes, an open plane's stay; order and count are
// kept, the result does not depend on the thread count, and bad options are named.
#include <marionette/core/parallel.hpp>
#include <marionette/core/rng.hpp>
#include <marionette/data/synth/body.hpp>
#include <marionette/geometry/medial.hpp>

#include <cmath>
#include <limits>

#include "testing.hpp"

using namespace marionette;
using mt_test::expect_error;
using synth::Capsule;

namespace {

// The fraction of the medial points within tol of the segment a-b.
double fraction_near(const Points& M, const Eigen::Vector3d& a, const Eigen::Vector3d& b, double tol) {
  int n = 0;
  for (index_t i = 0; i < M.rows(); ++i)
    n += synth::point_segment_distance(M.row(i).cast<double>().transpose(), a, b) < tol;
  return double(n) / double(M.rows());
}

}  // namespace

TEST_CASE("medial_points: a capsule's surface points land on its axis") {
  Rng rng(3);
  const Eigen::Vector3d a(0, 0, 0), b(0.8, 0.1, 0.05);
  const double r = 0.1;
  const Points P = synth::sample_capsule_union({Capsule{a, b, r}}, 3000, rng);
  const Points M = medial_points(P);
  REQUIRE(M.rows() == P.rows());
  // the surface itself is r from the axis; nearly every medial point is within half of that, most within a
  // fifth (0.832 here: the estimated normals are a few degrees off, so the balls stop a little short; with p's
  // near neighbours allowed to bound them, 0.45)
  CHECK(fraction_near(P, a, b, 0.5 * r) == 0.0);
  CHECK(fraction_near(M, a, b, 0.5 * r) > 0.99);
  CHECK(fraction_near(M, a, b, 0.2 * r) > 0.75);
  // each point moves about r, inwards (towards the axis)
  double moved = 0;
  for (index_t i = 0; i < P.rows(); ++i) moved += (M.row(i) - P.row(i)).norm();
  CHECK(std::abs(moved / double(P.rows()) - r) < 0.15 * r);
}

TEST_CASE("medial_points: a sphere's points land near its centre") {
  Rng rng(5);
  const Eigen::Vector3d c(1, -2, 0.5);
  const Points P = synth::sample_capsule_union({Capsule{c, c, 0.3}}, 2000, rng);
  // the sphere's own radius is half its extent, more than the first ball's (a quarter): neither way shrinks
  // it, and the balls as large as the frame find the centre
  const Points M = medial_points(P);
  int near = 0, half = 0;
  for (index_t i = 0; i < M.rows(); ++i) {
    const double d = (M.row(i).cast<double>().transpose() - c).norm();
    near += d < 0.06, half += d < 0.15;
  }
  // the medial axis of a sphere is its centre: every point within half the radius of it, most within a fifth
  // (0.70 here)
  CHECK(double(half) / double(M.rows()) > 0.99);
  CHECK(double(near) / double(M.rows()) > 0.6);
}

TEST_CASE("medial_points: two touching capsules keep their points on their own axes") {
  // two parallel fingers of radius 0.1 whose axes are 0.2 apart: their surfaces touch along a line, so on the
  // surface the two are one blob; on the medial axis each finger is a line 0.2 from the other's. Most points
  // (0.82 here) land within half a radius of their own finger's axis. Not those near the contact, where the
  // neighbourhood that gives the normal spans both fingers: of the points within 0.03 of the plane between the
  // axes, a third land nearer their own axis than the other's.
  Rng rng(7);
  const Eigen::Vector3d a0(0, 0, 0), b0(1, 0, 0), a1(0, 0.2, 0), b1(1, 0.2, 0);
  const Points P = synth::sample_capsule_union({Capsule{a0, b0, 0.1}, Capsule{a1, b1, 0.1}}, 4000, rng);
  const Points M = medial_points(P);
  int own = 0;
  for (index_t i = 0; i < P.rows(); ++i) {
    const bool first = synth::point_segment_distance(P.row(i).cast<double>().transpose(), a0, b0) <
                       synth::point_segment_distance(P.row(i).cast<double>().transpose(), a1, b1);
    const Eigen::Vector3d m = M.row(i).cast<double>().transpose();
    const double d_own = synth::point_segment_distance(m, first ? a0 : a1, first ? b0 : b1);
    const double d_other = synth::point_segment_distance(m, first ? a1 : a0, first ? b1 : b0);
    own += d_own < 0.05 && d_own < d_other;
  }
  CHECK(double(own) / double(P.rows()) > 0.75);
}

TEST_CASE("medial_points: a normal turned outwards is tried the other way") {
  // inward_k = 1: the "mean" of p's one nearest sample is p itself, so nothing turns the normal inwards and its
  // sign is the eigen-solver's; the balls of the points whose normal points out never shrink, and the other way
  // finds the axis as the default does
  Rng rng(17);
  const Eigen::Vector3d a(0, 0, 0), b(0, 0, 0.8);
  const Points P = synth::sample_capsule_union({Capsule{a, b, 0.1}}, 3000, rng);
  MedialOptions o;
  o.inward_k = 1;
  const Points M = medial_points(P, o);
  CHECK(fraction_near(M, a, b, 0.05) > 0.99);
  CHECK(fraction_near(M, a, b, 0.02) > 0.75);
}

TEST_CASE("medial_points: an open surface (one side of a scan) stays where it is") {
  // a flat square, as a depth camera sees a wall: no sample on an opposite side bounds any ball
  Rng rng(13);
  Points P(900, 3);
  for (index_t i = 0; i < P.rows(); ++i) P.row(i) << float(rng.uniform(0, 1)), float(rng.uniform(0, 1)), 0.0f;
  CHECK((medial_points(P) - P).cwiseAbs().maxCoeff() == 0.0f);
}

TEST_CASE("medial_points: order, small frames, threads, sequences and bad options") {
  Rng rng(11);
  const Points P = synth::sample_capsule_union({Capsule{Eigen::Vector3d(0, 0, 0), Eigen::Vector3d(0, 0.5, 0), 0.05}}, 701, rng);
  const Points M = medial_points(P);
  // the same with one thread and with two: the points are independent, parallel_for only splits them
  const int threads = num_threads();
  set_num_threads(1);
  const Points M1 = medial_points(P);
  set_num_threads(2);
  const Points M2 = medial_points(P);
  set_num_threads(threads);
  CHECK((M1 - M).cwiseAbs().maxCoeff() == 0.0f);
  CHECK((M2 - M).cwiseAbs().maxCoeff() == 0.0f);
  // point i of the output is point i's medial point: a reversed input gives the reversed output
  const Points R = P.colwise().reverse();
  const Points MR = medial_points(R);
  CHECK((MR.colwise().reverse() - M).cwiseAbs().maxCoeff() < 1e-6f);
  // normal_k (16) points or fewer: returned as they are; 17, fewer than inward_k (40): one point each, finite
  // (scattered so sparsely that p's 16 neighbours are nearly all the others, so few balls shrink)
  const Points sixteen = P.topRows(16), seventeen = P.topRows(17);
  CHECK((medial_points(sixteen) - sixteen).cwiseAbs().maxCoeff() == 0.0f);
  CHECK(medial_points(seventeen).rows() == 17);
  CHECK(medial_points(seventeen).allFinite());
  CHECK(medial_points(Points(0, 3)).rows() == 0);
  // a sequence: frame by frame, timing and source kept
  Sequence s;
  s.frames = {P, sixteen};
  s.frame_time = 0.1;
  s.source = "clip.npy";
  const Sequence ms = medial_sequence(s);
  REQUIRE(ms.frames.size() == 2);
  CHECK((ms.frames[0] - M).cwiseAbs().maxCoeff() == 0.0f);
  CHECK((ms.frames[1] - sixteen).cwiseAbs().maxCoeff() == 0.0f);
  CHECK(ms.frame_time == 0.1);
  CHECK(ms.source == "clip.npy");
  // with a Progress: the frames are added to its total and ticked, the points the same
  Progress progress("medial", 3, 0, /*quiet=*/true);
  const Sequence mp = medial_sequence(s, {}, &progress);
  CHECK(progress.total() == 5);
  CHECK(progress.done() == 2);
  CHECK((mp.frames[0] - M).cwiseAbs().maxCoeff() == 0.0f);
  MedialOptions bad;
  bad.normal_k = 2;
  expect_error([&] { medial_points(P, bad); }, {"medial_points", "normal_k >= 3"});
  bad = MedialOptions{};
  bad.max_radius = 0;
  expect_error([&] { medial_points(P, bad); }, {"max_radius > 0"});
  bad.max_radius = std::numeric_limits<double>::infinity();
  expect_error([&] { medial_points(P, bad); }, {"finite max_radius"});
}
