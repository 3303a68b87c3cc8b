// A test mesh shared by the glTF and scene tests (both in the io group's unity build).
#pragma once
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
}  // namespace mt_test
