// A test mesh and motion shared by the glTF and scene tests (both in the io group's unity build).
#pragma once
#include <marionette/core/tensor.hpp>
#include <marionette/io/sequence.hpp>

#include <cmath>

namespace mt_test {
// A cylinder of radius 0.1 around the arm's bones, y from 0 to 2 (21 rings of 8 vertices).
inline void arm_cylinder(marionette::Points& p, marionette::Faces& f) {
  const int rings = 21, seg = 8;
  p.resize(rings * seg, 3);
  f.resize((rings - 1) * seg * 2, 3);
  for (int r = 0; r < rings; ++r)
    for (int s = 0; s < seg; ++s) {
      const double a = 2 * M_PI * s / seg;
      p.row(r * seg + s) << float(0.1 * std::cos(a)), float(0.1 * r), float(0.1 * std::sin(a));
      if (r + 1 < rings) {
        const int i = r * seg + s, j = r * seg + (s + 1) % seg;
        f.row(2 * i) << i, i + seg, j;
        f.row(2 * i + 1) << j, i + seg, j + seg;
      }
    }
}

// The arm's motion over T frames as bone rotations R (T, 3, 3, 3) and a root path (T, 3): the whole arm
// turns by turn_deg per frame about a tilted axis and moves; the tip's bone bends bend_deg per frame further.
inline void arm_motion(marionette::index_t T, double turn_deg, double bend_deg, marionette::Tensor<float>& R,
                       marionette::Tensor<float>& root) {
  using marionette::index_t;
  R = marionette::Tensor<float>({T, 3, 3, 3});
  root = marionette::Tensor<float>({T, 3});
  auto turn = [](double deg, const Eigen::Vector3d& axis) {
    return Eigen::AngleAxisd(deg * M_PI / 180, axis.normalized()).toRotationMatrix();
  };
  for (index_t t = 0; t < T; ++t) {
    const Eigen::Matrix3d Q0 = turn(turn_deg * double(t), Eigen::Vector3d(1, 0.3, -0.2));
    const Eigen::Matrix3d Q[3] = {Q0, Q0, Q0 * turn(bend_deg * double(t), Eigen::Vector3d::UnitZ())};
    for (int k = 0; k < 3; ++k)
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) R[((t * 3 + k) * 3 + r) * 3 + c] = float(Q[k](r, c));
    root[3 * t] = 0.5f * float(t);
    root[3 * t + 1] = 0.1f;
    root[3 * t + 2] = -0.2f * float(t);
  }
}
}  // namespace mt_test
