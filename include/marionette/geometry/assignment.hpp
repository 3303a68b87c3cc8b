// marionette/geometry/assignment.hpp: the linear assignment problem (Hungarian algorithm, O(n^3)).
//
//   std::vector<int> col = min_cost_assignment(cost, n);   // cost: n x n, row-major
//   // row i is matched to column col[i]; sum_i cost[i * n + col[i]] is the least over all permutations
//
// The shortest-augmenting-path form with row and column potentials (Kuhn 1955, Munkres 1957; this loop
// is the compact version of Jonker and Volgenant's): rows are added one at a time, and each addition
// grows an alternating tree by Dijkstra on the reduced costs cost[i][j] - u[i] - v[j] >= 0 until it
// reaches a free column, then flips the path. Exact for any finite costs (negative ones included), in
// double precision. Among equal-cost optima the one found depends on the index order only (deterministic).
// Used by pipeline/track.hpp to keep keypoint identities across frames; n is K <= a few dozen there.
#pragma once
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <limits>
#include <vector>

#include "../core/error.hpp"

namespace marionette {

inline std::vector<int> min_cost_assignment(const std::vector<double>& cost, int n) {
  MARIONETTE_CHECK(n >= 0 && cost.size() == std::size_t(n) * std::size_t(n), "min_cost_assignment: cost has ",
                   cost.size(), " entries, expected n * n = ", std::size_t(n) * std::size_t(n));
  for (double c : cost) MARIONETTE_CHECK(std::isfinite(c), "min_cost_assignment: a cost is not finite (", c, ")");
  const double inf = std::numeric_limits<double>::infinity();
  // 1-based with a virtual column 0: p[j] = row matched to column j (0 = free), way[j] = previous column on the path.
  std::vector<double> u(std::size_t(n) + 1, 0.0), v(std::size_t(n) + 1, 0.0), minv(std::size_t(n) + 1);
  std::vector<int> p(std::size_t(n) + 1, 0), way(std::size_t(n) + 1, 0);
  std::vector<char> used(std::size_t(n) + 1);
  auto C = [&](int i, int j) { return cost[std::size_t(i - 1) * std::size_t(n) + std::size_t(j - 1)]; };
  for (int i = 1; i <= n; ++i) {
    p[0] = i;
    int j0 = 0;
    std::fill(minv.begin(), minv.end(), inf);
    std::fill(used.begin(), used.end(), 0);
    do {  // Dijkstra step: settle column j0, relax the others from its row
      used[std::size_t(j0)] = 1;
      const int i0 = p[std::size_t(j0)];
      double delta = inf;
      int j1 = 0;
      for (int j = 1; j <= n; ++j) {
        if (used[std::size_t(j)]) continue;
        const double cur = C(i0, j) - u[std::size_t(i0)] - v[std::size_t(j)];
        if (cur < minv[std::size_t(j)]) minv[std::size_t(j)] = cur, way[std::size_t(j)] = j0;
        if (minv[std::size_t(j)] < delta) delta = minv[std::size_t(j)], j1 = j;
      }
      for (int j = 0; j <= n; ++j) {
        if (used[std::size_t(j)]) {
          u[std::size_t(p[std::size_t(j)])] += delta;
          v[std::size_t(j)] -= delta;
        } else {
          minv[std::size_t(j)] -= delta;
        }
      }
      j0 = j1;
    } while (p[std::size_t(j0)] != 0);
    do {  // flip the augmenting path back to the root
      const int j1 = way[std::size_t(j0)];
      p[std::size_t(j0)] = p[std::size_t(j1)];
      j0 = j1;
    } while (j0 != 0);
  }
  std::vector<int> col(std::size_t(n), -1);
  for (int j = 1; j <= n; ++j) col[std::size_t(p[std::size_t(j)] - 1)] = j - 1;
  return col;
}

}  // namespace marionette
