// marionette/model/skeleton.hpp: skeleton extraction from the learned affinity (spec §4, supp. A.3;
// the code's `process_affinity_glob`), the affinity read-out from its parameter (spec §3.1) and the
// pruning of dim keypoints for export.
//
//   Tensor<double> A = affinity_from_logits(P);     // P (N, K, K-1) -> A_n (N, K, K)
//   Skeleton s = extract_skeleton(A);               // parents (root: -1), FK order (root first), names
//   PrunedSkeleton p = prune_dim(s, mean_alpha);    // drops keypoints with mean intensity < 0.2
//   Skeleton m = motion_tree({kp});                  // not the paper's: the tree of the keypoints' motion
//
// The algorithm (spec §4, steps 1-7), with I = max_n A_n:
//   1. E: for each k, undirected edges to the N columns with the largest I[k, .].
//   2. Hop distances on E (Floyd-Warshall), unreachable = 1e4.
//   3. More than one component: r0 = argmin of the distance row sums; among the nodes unreachable from r0,
//      the one with the smallest row sum gets the edge (r0, it); recompute. Done ONCE (as the code).
//   4. E_w = E with weight 1; for every pair k < k' with exactly equal hop-distance sums and every common
//      neighbour n, l = whichever of k, k' has the lower I[n, .] (k on a tie); E_w(n, l) += 1e-5.
//      Weighted all-pairs distances on E with weights E_w.
//   5. root = smallest sum of weighted distances; rank[k] = weighted distance from the root.
//   6. parent[k]: the E-neighbour with the largest rank below rank[k] (ties: larger I[k, n]); a same-rank
//      neighbour n wins if, for the lowest-ranked common neighbour c below them, I[c, n] > I[c, k], and
//      then no lower-rank neighbour can override it. Neighbours are visited in ascending index. No
//      candidate: the parent is the root, an edge with weight 0 (it is in E but not in E_w).
//   7. FK order = nodes sorted by the weighted distance from the root over the tree edges.
//
// Deviations from the authors' code, each needed for a valid result or a defined behaviour:
//   D1 (guard, spec §9.8) Orphan edges weigh 0, so an orphan ties with the root at distance 0. The FK
//      order is a stable sort by (distance, index) with the root forced first, so an orphan can never
//      come before the root (torch.topk's tie order is unspecified; it could put an orphan first).
//   D2 (guard) The same-rank special case can, in rare graphs, make same-rank nodes parent each other in
//      a cycle (k -> n -> m -> k, each link chosen through a different common neighbour). Every cycle is
//      detected and broken at its smallest-index node, which falls back to the ordinary rule (largest
//      strictly lower rank, ties larger I), or to the root if it has none. A strictly-lower-rank parent
//      can never close a cycle again, so the result is always a tree. The code would leave the cycle's
//      nodes unreachable from the root. Counted in SkeletonReport::cycles_broken.
//   D3 (three or more components) The code's single merge leaves the other components unreachable:
//      all their ranks are exactly 1e4, no node there has a lower-rank neighbour nor a same-rank
//      co-parent, so every one of them becomes an orphan attached directly to the root. That is what we
//      do by default, and it is a valid tree. SkeletonOptions::merge_all_components repeats step 3 until
//      E is connected, which keeps each component's internal structure (not the code; off by default).
//   D4 Self edges: torch.topk over a row with N >= K-1 (e.g. K = 2) or with ties at 0 can pick the zero
//      diagonal and make a self-loop. We take the top min(N, K-1) columns among j != k, ties to the
//      lower index (torch.topk's tie order is unspecified).
//   D5 Argmin/sort ties (numpy argsort is not stable, torch.topk's order unspecified) are broken by the
//      lower index everywhere, as the spec asks.
//   D6 The parent search starts from -infinity instead of the code's -1e3. Identical for K <= 28 (rank
//      gaps are below 28.01); it only matters for K in the thousands.
//   D7 parents[root] is -1 (the code uses parent[root] = root).
//   D8 Weighted distances come from one Dijkstra per source that accumulates d(u) + w outward from the
//      source, as networkx does, so that the exact float comparisons of steps 5-6 (rank equality) see
//      the same values as the code; a Floyd-Warshall would round sums in a different association.
#pragma once
#include <algorithm>
#include <cmath>
#include <limits>
#include <numeric>
#include <queue>
#include <string>
#include <vector>

#include "../core/error.hpp"
#include "../core/tensor.hpp"

namespace marionette {

struct Skeleton {
  int root = 0;
  std::vector<int> parents;        // parents[root] = -1
  std::vector<int> order;          // root first, every parent before its children (FK order)
  std::vector<std::string> names;  // one per joint
  int size() const { return int(parents.size()); }
};

struct SkeletonOptions {
  bool merge_all_components = false;  // D3: false = the code's single merge
};

// What extraction did, for tests, logs and the report of a run.
struct SkeletonReport {
  int components = 0;                        // connected components of E before any merge
  std::vector<std::pair<int, int>> merges;   // step-3 edges added (r0, node)
  std::vector<int> orphans;                  // nodes that got the root as a fallback parent (step 6)
  int cycles_broken = 0;                     // D2
  std::vector<std::pair<int, int>> edges;    // E after step 3, i < j, sorted
  std::vector<double> rank;                  // step 5: weighted distance from the root over E
  std::vector<double> depth;                 // step 7: weighted distance from the root over the tree
};

namespace skeleton_detail {

constexpr double kUnreachable = 1e4;  // the code's BIG_NUM
constexpr double kTieWeight = 1e-5;
constexpr int kMaxKeypoints = 1000;   // the 1e4 sentinel must stay above every reachable distance

inline std::string default_name(int k) {
  std::string s = std::to_string(k);
  return "joint_" + std::string(s.size() < 2 ? 2 - s.size() : 0, '0') + s;
}

// Unweighted all-pairs hop distances (Floyd-Warshall); adj is K*K row-major 0/1.
inline std::vector<double> hop_distances(const std::vector<char>& adj, int K) {
  std::vector<double> D(std::size_t(K) * K, kUnreachable);
  for (int i = 0; i < K; ++i) {
    D[std::size_t(i) * K + i] = 0;
    for (int j = 0; j < K; ++j)
      if (i != j && adj[std::size_t(i) * K + j]) D[std::size_t(i) * K + j] = 1;
  }
  for (int m = 0; m < K; ++m)
    for (int i = 0; i < K; ++i) {
      const double dim = D[std::size_t(i) * K + m];
      if (dim >= kUnreachable) continue;
      for (int j = 0; j < K; ++j) {
        const double dmj = D[std::size_t(m) * K + j];
        if (dmj < kUnreachable && dim + dmj < D[std::size_t(i) * K + j]) D[std::size_t(i) * K + j] = dim + dmj;
      }
    }
  return D;
}

// Single-source Dijkstra over the edges where w >= 0 is marked present by `edge`; accumulates d(u) + w
// from the source outward (D8). Unreachable = 1e4.
inline std::vector<double> dijkstra(const std::vector<char>& edge, const std::vector<double>& w, int K, int src) {
  std::vector<double> d(K, std::numeric_limits<double>::infinity());
  std::vector<char> done(K, 0);
  d[src] = 0;
  for (int it = 0; it < K; ++it) {
    int u = -1;
    for (int v = 0; v < K; ++v)
      if (!done[v] && d[v] < std::numeric_limits<double>::infinity() && (u < 0 || d[v] < d[u])) u = v;
    if (u < 0) break;
    done[u] = 1;
    for (int v = 0; v < K; ++v) {
      if (done[v] || !edge[std::size_t(u) * K + v]) continue;
      const double nd = d[u] + w[std::size_t(u) * K + v];
      if (nd < d[v]) d[v] = nd;
    }
  }
  for (double& x : d)
    if (x == std::numeric_limits<double>::infinity()) x = kUnreachable;
  return d;
}

inline std::vector<double> row_sums(const std::vector<double>& D, int K) {
  std::vector<double> s(K, 0.0);
  for (int i = 0; i < K; ++i)
    for (int j = 0; j < K; ++j) s[i] += D[std::size_t(i) * K + j];
  return s;
}

inline int count_components(const std::vector<double>& hop, int K) {
  std::vector<int> comp(K, -1);
  int n = 0;
  for (int i = 0; i < K; ++i) {
    if (comp[i] >= 0) continue;
    for (int j = 0; j < K; ++j)
      if (hop[std::size_t(i) * K + j] < kUnreachable) comp[j] = n;
    ++n;
  }
  return n;
}

inline int argmin_first(const std::vector<double>& v) {
  return int(std::min_element(v.begin(), v.end()) - v.begin());  // first minimum (D5)
}

}  // namespace skeleton_detail

// Combined per-matrix affinity from the parameter (spec §3.1): for each n and row i, a softmax over the
// K-1 "other" entries P[n, i, :], then a zero diagonal inserted: A[n, i, j] = W[n, i, j] for j < i,
// W[n, i, j-1] for j > i, A[n, i, i] = 0. Rows of every A_n sum to 1. Not differentiable (extraction only).
//   P: (N, K, K-1) -> A: (N, K, K)
inline Tensor<double> affinity_from_logits(const Tensor<double>& P) {
  MARIONETTE_CHECK(P.defined() && P.rank() == 3 && P.dim(1) >= 1 && P.dim(2) == P.dim(1) - 1,
                   "affinity_from_logits: P must be (N, K, K-1), got ",
                   P.defined() ? P.shape().to_string() : std::string("an undefined tensor"));
  const index_t N = P.dim(0), K = P.dim(1);
  Tensor<double> A = Tensor<double>::zeros(Shape{N, K, K});
  for (index_t n = 0; n < N; ++n)
    for (index_t i = 0; i < K; ++i) {
      const double* p = P.data() + (n * K + i) * (K - 1);
      double* a = A.data() + (n * K + i) * K;
      if (K == 1) continue;
      double mx = p[0];
      for (index_t j = 1; j < K - 1; ++j) mx = std::max(mx, p[j]);
      double sum = 0;
      for (index_t j = 0; j < K - 1; ++j) sum += std::exp(p[j] - mx);
      for (index_t j = 0; j < K - 1; ++j) a[j < i ? j : j + 1] = std::exp(p[j] - mx) / sum;
    }
  return A;
}

// Throws a marionette::Error (prefixed with `who`) unless `s` is a valid rooted tree over all its joints:
// sizes agree, parents[root] = -1, every other parent is in range and every joint reaches the root,
// `order` is a permutation with the root first and every parent before its children.
inline void check_skeleton(const Skeleton& s, const std::string& who = "check_skeleton") {
  const int K = s.size();
  MARIONETTE_CHECK(K >= 1, who, ": the skeleton has no joints");
  MARIONETTE_CHECK(s.root >= 0 && s.root < K, who, ": root ", s.root, " out of range for ", K, " joints");
  MARIONETTE_CHECK(int(s.order.size()) == K, who, ": order has ", s.order.size(), " entries for ", K, " joints");
  MARIONETTE_CHECK(int(s.names.size()) == K, who, ": names has ", s.names.size(), " entries for ", K, " joints");
  MARIONETTE_CHECK(s.parents[s.root] == -1, who, ": parents[root=", s.root, "] is ", s.parents[s.root],
                   ", expected -1");
  for (int k = 0; k < K; ++k) {
    if (k == s.root) continue;
    MARIONETTE_CHECK(s.parents[k] >= 0 && s.parents[k] < K && s.parents[k] != k, who, ": parents[", k, "] = ",
                     s.parents[k], " is not another joint (only the root has -1)");
  }
  std::vector<int> pos(K, -1);
  for (int i = 0; i < K; ++i) {
    const int k = s.order[i];
    MARIONETTE_CHECK(k >= 0 && k < K && pos[k] < 0, who, ": order is not a permutation of 0..", K - 1,
                     " (entry ", i, " = ", k, ")");
    pos[k] = i;
  }
  MARIONETTE_CHECK(s.order[0] == s.root, who, ": order starts with ", s.order[0], ", not the root ", s.root);
  // Parent before child in `order` for every joint implies that following parents strictly decreases the
  // position, so every chain ends at the root: no cycles.
  for (int k = 0; k < K; ++k)
    if (k != s.root)
      MARIONETTE_CHECK(pos[s.parents[k]] < pos[k], who, ": joint ", k, " comes before its parent ", s.parents[k],
                       " in order (or the parents form a cycle)");
}

// Spec §4, steps 1-7, plus the guards D1-D8 above. A: (N, K, K), the decomposed affinities A_n (rows sum
// to 1, zero diagonal; only I = max_n A_n and N are used). Always returns a valid tree over all K joints.
inline Skeleton extract_skeleton(const Tensor<double>& A, const SkeletonOptions& opt = {},
                                 SkeletonReport* report = nullptr) {
  using namespace skeleton_detail;
  MARIONETTE_CHECK(A.defined() && A.rank() == 3 && A.dim(0) >= 1 && A.dim(1) >= 1 && A.dim(2) == A.dim(1),
                   "extract_skeleton: A must be (N, K, K) with N, K >= 1, got ",
                   A.defined() ? A.shape().to_string() : std::string("an undefined tensor"));
  MARIONETTE_CHECK(A.dim(1) <= kMaxKeypoints, "extract_skeleton: K = ", A.dim(1), " exceeds ", kMaxKeypoints,
                   " (the 1e4 unreachable sentinel of the algorithm)");
  const int N = int(A.dim(0)), K = int(A.dim(1));
  for (index_t i = 0; i < A.numel(); ++i)
    MARIONETTE_CHECK(std::isfinite(A[i]), "extract_skeleton: A has a non-finite entry at flat index ", i);
  auto at = [K](int i, int j) { return std::size_t(i) * K + j; };

  // I = max_n A_n
  std::vector<double> I(std::size_t(K) * K, -std::numeric_limits<double>::infinity());
  for (int n = 0; n < N; ++n)
    for (std::size_t e = 0; e < I.size(); ++e) I[e] = std::max(I[e], A.data()[std::size_t(n) * K * K + e]);

  Skeleton s;
  s.parents.assign(K, -1);
  for (int k = 0; k < K; ++k) s.names.push_back(default_name(k));
  SkeletonReport rep;
  if (K == 1) {
    s.root = 0;
    s.order = {0};
    rep.components = 1;
    rep.rank = rep.depth = {0.0};
    if (report) *report = rep;
    return s;
  }

  // Step 1: top-min(N, K-1) columns per row among j != k (D4), ties to the lower index (D5).
  std::vector<char> adj(std::size_t(K) * K, 0);
  const int deg = std::min(N, K - 1);
  for (int k = 0; k < K; ++k) {
    std::vector<int> cols;
    for (int j = 0; j < K; ++j)
      if (j != k) cols.push_back(j);
    std::stable_sort(cols.begin(), cols.end(), [&](int a, int b) { return I[at(k, a)] > I[at(k, b)]; });
    for (int t = 0; t < deg; ++t) adj[at(k, cols[t])] = adj[at(cols[t], k)] = 1;
  }

  // Step 2: hop distances.
  std::vector<double> hop = hop_distances(adj, K);
  rep.components = count_components(hop, K);

  // Step 3: one merge (D3: repeated if asked).
  int comps = rep.components;
  while (comps > 1) {
    const std::vector<double> sums = row_sums(hop, K);
    const int r0 = argmin_first(sums);
    std::vector<int> by_sum(K);
    std::iota(by_sum.begin(), by_sum.end(), 0);
    std::stable_sort(by_sum.begin(), by_sum.end(), [&](int a, int b) { return sums[a] < sums[b]; });
    int pick = -1;
    for (int v : by_sum)
      if (hop[at(r0, v)] >= kUnreachable) {
        pick = v;
        break;
      }
    MARIONETTE_ASSERT(pick >= 0);
    adj[at(r0, pick)] = adj[at(pick, r0)] = 1;
    rep.merges.push_back({r0, pick});
    hop = hop_distances(adj, K);
    comps = count_components(hop, K);
    if (!opt.merge_all_components) break;
  }
  for (int i = 0; i < K; ++i)
    for (int j = i + 1; j < K; ++j)
      if (adj[at(i, j)]) rep.edges.push_back({i, j});

  // Step 4: tie-breaking weights, then weighted all-pairs distances.
  const std::vector<double> hop_sum = row_sums(hop, K);
  std::vector<double> w(std::size_t(K) * K, 0.0);
  for (std::size_t e = 0; e < w.size(); ++e) w[e] = adj[e] ? 1.0 : 0.0;
  for (int k = 0; k < K - 1; ++k)
    for (int kd = k + 1; kd < K; ++kd) {
      if (hop_sum[k] != hop_sum[kd]) continue;
      for (int n = 0; n < K; ++n) {
        if (!adj[at(k, n)] || !adj[at(kd, n)]) continue;
        const int l = I[at(n, k)] > I[at(n, kd)] ? kd : k;  // the one n is less attached to
        w[at(n, l)] += kTieWeight;
        w[at(l, n)] += kTieWeight;
      }
    }
  std::vector<double> wsum(K, 0.0);
  std::vector<std::vector<double>> dw(K);
  for (int src = 0; src < K; ++src) {
    dw[src] = dijkstra(adj, w, K, src);
    for (int j = 0; j < K; ++j) wsum[src] += dw[src][j];
  }

  // Step 5: root = closeness centre, rank = weighted distance from it.
  s.root = argmin_first(wsum);
  const std::vector<double>& rank = dw[s.root];
  rep.rank = rank;

  // Step 6: the parent rule.
  auto neighbours = [&](int k) {
    std::vector<int> nb;
    for (int j = 0; j < K; ++j)
      if (adj[at(k, j)]) nb.push_back(j);
    return nb;
  };
  // The ordinary rule without the same-rank case: largest rank strictly below rank[k], ties larger I[k, n].
  auto lower_parent = [&](int k) {
    int best = -1;
    double best_gap = -std::numeric_limits<double>::infinity();
    for (int n : neighbours(k)) {
      const double gap = rank[n] - rank[k];
      if (gap < 0 && gap > best_gap) {
        best_gap = gap;
        best = n;
      } else if (gap < 0 && gap == best_gap && I[at(k, n)] > I[at(k, best)]) {
        best = n;
      }
    }
    return best;
  };
  std::vector<char> same_rank_link(K, 0);
  for (int k = 0; k < K; ++k) {
    if (k == s.root) continue;
    const std::vector<int> nbk = neighbours(k);
    int parent = -1;
    double parent_gap = -std::numeric_limits<double>::infinity();  // D6
    bool same = false;
    for (int n : nbk) {
      const double gap = rank[n] - rank[k];
      if (gap < 0 && gap > parent_gap) {
        parent_gap = gap;
        parent = n;
        same = false;
      } else if (gap < 0 && gap == parent_gap) {
        if (I[at(k, n)] > I[at(k, parent)]) {
          parent = n;
          same = false;
        }
      } else if (gap == 0) {
        // Co-parent: among n's neighbours that are also k's, below rank[n], the first with the smallest rank.
        int co = -1;
        double co_rank = std::numeric_limits<double>::infinity();
        for (int nn : neighbours(n))
          if (adj[at(k, nn)] && rank[nn] < rank[n] && rank[nn] < co_rank) {
            co = nn;
            co_rank = rank[nn];
          }
        if (co >= 0 && I[at(co, n)] > I[at(co, k)]) {
          parent_gap = gap;
          parent = n;
          same = true;
        }
      }
    }
    if (parent < 0) {
      parent = s.root;  // fallback: an edge with weight 0 (in E, not in E_w)
      rep.orphans.push_back(k);
    }
    s.parents[k] = parent;
    same_rank_link[k] = same ? 1 : 0;
  }

  // D2: break cycles of same-rank links.
  for (;;) {
    std::vector<int> state(K, 0);  // 0 unvisited, 1 on the current walk, 2 reaches the root
    state[s.root] = 2;
    int cycle_min = -1;
    for (int start = 0; start < K && cycle_min < 0; ++start) {
      std::vector<int> walk;
      int v = start;
      while (state[v] == 0) {
        state[v] = 1;
        walk.push_back(v);
        v = s.parents[v];
      }
      if (state[v] == 1) {  // closed a cycle: v is on it
        cycle_min = v;
        for (int u = s.parents[v]; u != v; u = s.parents[u]) cycle_min = std::min(cycle_min, u);
      }
      for (int u : walk) state[u] = 2;
    }
    if (cycle_min < 0) break;
    MARIONETTE_ASSERT(same_rank_link[cycle_min]);
    int p = lower_parent(cycle_min);
    if (p < 0) {
      p = s.root;
      rep.orphans.push_back(cycle_min);
    }
    s.parents[cycle_min] = p;
    same_rank_link[cycle_min] = 0;
    ++rep.cycles_broken;
  }
  std::sort(rep.orphans.begin(), rep.orphans.end());

  // Step 7: weighted depth over the tree edges (E_w weight, 0 for fallback edges), FK order by
  // (depth, index) with the root forced first (D1). Depths accumulate outward from the root (D8).
  std::vector<double> depth(K, -1.0);
  depth[s.root] = 0;
  std::vector<int> stack;
  for (int k = 0; k < K; ++k) {
    for (int v = k; depth[v] < 0; v = s.parents[v]) stack.push_back(v);
    while (!stack.empty()) {
      const int v = stack.back();
      stack.pop_back();
      depth[v] = depth[s.parents[v]] + w[at(v, s.parents[v])];
    }
  }
  s.order.resize(K);
  std::iota(s.order.begin(), s.order.end(), 0);
  std::stable_sort(s.order.begin(), s.order.end(), [&](int a, int b) {
    if ((a == s.root) != (b == s.root)) return a == s.root;
    return depth[a] < depth[b];
  });
  rep.depth = depth;
  check_skeleton(s, "extract_skeleton (internal)");
  if (report) *report = std::move(rep);
  return s;
}

// The result of prune_dim: the exported skeleton over the kept joints (indices 0..M-1) and, for each,
// its index in the input skeleton.
struct PrunedSkeleton {
  Skeleton skeleton;
  std::vector<int> kept;  // kept[i] = input joint index of output joint i, ascending
};

// Drops joints whose mean intensity is below `thr` (vis_retarget.py's α < 0.2 cut-off) from an exported
// skeleton. Each kept joint's parent becomes its nearest kept ancestor.
// * If the root is dim it is dropped too, and the new root is the kept joint with the best closeness:
//   the smallest sum of tree hop distances to the other kept joints (ties: earlier in the input FK order).
//   The tree is re-rooted there first (parent links reversed along the path to the old root), then the
//   nearest-kept-ancestor rule applies, so every kept joint still hangs from a kept one.
// * If no joint reaches `thr`, only the root is kept (an exported skeleton always has a root).
// * Order: the input FK order filtered to the kept joints when the root is unchanged; after re-rooting,
//   (hop depth in the pruned tree, input order position).
inline PrunedSkeleton prune_dim(const Skeleton& s, const std::vector<double>& mean_intensity, double thr = 0.2) {
  check_skeleton(s, "prune_dim");
  const int K = s.size();
  MARIONETTE_CHECK(int(mean_intensity.size()) == K, "prune_dim: ", mean_intensity.size(),
                   " intensities for a skeleton of ", K, " joints");
  std::vector<char> keep(K, 0);
  int nkeep = 0;
  for (int k = 0; k < K; ++k)
    if (mean_intensity[k] >= thr) {
      keep[k] = 1;
      ++nkeep;
    }
  if (nkeep == 0) keep[s.root] = 1;

  std::vector<int> pos(K);
  for (int i = 0; i < K; ++i) pos[s.order[i]] = i;

  std::vector<int> parents = s.parents;
  int root = s.root;
  if (!keep[root]) {
    // Tree hop distances by BFS over the undirected tree.
    std::vector<std::vector<int>> nb(K);
    for (int k = 0; k < K; ++k)
      if (k != s.root) {
        nb[k].push_back(s.parents[k]);
        nb[s.parents[k]].push_back(k);
      }
    int best = -1;
    long best_sum = 0;
    for (int i = 0; i < K; ++i) {
      const int c = s.order[i];
      if (!keep[c]) continue;
      std::vector<int> d(K, -1);
      std::queue<int> q;
      d[c] = 0;
      q.push(c);
      while (!q.empty()) {
        const int u = q.front();
        q.pop();
        for (int v : nb[u])
          if (d[v] < 0) {
            d[v] = d[u] + 1;
            q.push(v);
          }
      }
      long sum = 0;
      for (int k = 0; k < K; ++k)
        if (keep[k]) sum += d[k];
      if (best < 0 || sum < best_sum) {
        best = c;
        best_sum = sum;
      }
    }
    // Re-root at `best`: reverse the links on the path best -> old root.
    int prev = -1, v = best;
    while (v != -1) {
      const int up = parents[v];
      parents[v] = prev;
      prev = v;
      v = up;
    }
    root = best;
  }

  PrunedSkeleton out;
  std::vector<int> new_index(K, -1);
  for (int k = 0; k < K; ++k)
    if (keep[k]) {
      new_index[k] = int(out.kept.size());
      out.kept.push_back(k);
    }
  const int M = int(out.kept.size());
  Skeleton& p = out.skeleton;
  p.root = new_index[root];
  p.parents.assign(M, -1);
  for (int i = 0; i < M; ++i) {
    const int k = out.kept[i];
    p.names.push_back(s.names[k]);
    if (k == root) continue;
    int a = parents[k];
    while (!keep[a]) a = parents[a];  // terminates: the (new) root is kept
    p.parents[i] = new_index[a];
  }
  if (root == s.root) {
    for (int k : s.order)
      if (keep[k]) p.order.push_back(new_index[k]);
  } else {
    std::vector<int> hop(M, -1);
    hop[p.root] = 0;
    for (int i = 0; i < M; ++i) {
      std::vector<int> chain;
      int v = i;
      while (hop[v] < 0) {
        chain.push_back(v);
        v = p.parents[v];
      }
      for (auto it = chain.rbegin(); it != chain.rend(); ++it) hop[*it] = hop[p.parents[*it]] + 1;
    }
    p.order.resize(M);
    std::iota(p.order.begin(), p.order.end(), 0);
    std::stable_sort(p.order.begin(), p.order.end(), [&](int a, int b) {
      if (hop[a] != hop[b]) return hop[a] < hop[b];
      return pos[out.kept[a]] < pos[out.kept[b]];
    });
  }
  check_skeleton(p, "prune_dim (internal)");
  return out;
}


// ------------------------------------------------------------------------------------------------------
// The tree of the keypoints' motion (not the paper's; docs/QUALITY.md, session 36). Spec 4's tree is read
// from the learned affinity, a softmax over the other keypoints that starts uniform; Adam moves each logit by
// at most about the learning rate a step, so after the fast configuration's 2000 steps at 4e-4 no logit has
// moved by more than 0.8 and the rows are still nearly flat (0.04-0.08 for K = 24 on a real character, 1/23
// uniform), and their top two pick neighbours by noise: a hand hung from the spine, a foot from a hip of the
// other leg. The paper trains 10-20 thousand steps. Here the tree is taken from what the affinity's losses
// (L_local, L_time: Eq. 15-16) measure, directly on the detected keypoints: for every pair, over the frames of
// each clip, the standard deviation of their distance (how far they are from moving as one rigid part) plus
// `mean_weight` times its mean (how far apart they are), and the minimum spanning tree of that cost over the
// bright keypoints. Dim ones (mean intensity under `min_intensity`, which export drops anyway) hang as leaves
// from their cheapest bright keypoint, so that the tree has all K joints for FK and pruning leaves the bright
// tree as it is.
//   Root: the joint with the smallest sum of hop distances to the other bright joints over the tree (spec
//   4's closeness centre, on the tree); ties to the smaller sum of costs along the tree, then the lower index.
//   Order: by hop depth from the root, ties by index. Names: joint_00, ...
//   Prim's algorithm from the lowest-index bright joint; equal costs go to the edge found first (the lower
//   index), so the tree is a function of the keypoints alone.
struct MotionTreeOptions {
  double mean_weight = 1.0;    // cost = std_t |mu_i - mu_j| + mean_weight * mean_t |mu_i - mu_j|; >= 0, finite
  double min_intensity = 0.2;  // the export's threshold (vis_retarget.py's alpha < 0.2)
};

// What motion_tree measured, for logs and tests.
struct MotionTreeReport {
  std::vector<double> cost;            // K x K row-major, the pair cost above (0 on the diagonal)
  std::vector<double> mean_intensity;  // per keypoint, over every frame of every clip
  std::vector<char> bright;            // mean intensity >= min_intensity (all of them if none is)
};

// clips: one (T_c, K, 4) tensor per clip (x, y, z, intensity), the same K in each, T_c >= 1. The standard
// deviation is taken within each clip (clips are in different places and poses), and both statistics are
// averaged over the clips weighted by their frames. One frame in all: the tree of the distances alone.
inline Skeleton motion_tree(const std::vector<Tensor<float>>& clips, const MotionTreeOptions& opt = {},
                            MotionTreeReport* report = nullptr) {
  MARIONETTE_CHECK(!clips.empty(), "motion_tree: no clips");
  MARIONETTE_CHECK(std::isfinite(opt.mean_weight) && opt.mean_weight >= 0, "motion_tree: mean_weight ",
                   opt.mean_weight, " must be finite and >= 0");
  const index_t K = clips[0].rank() == 3 ? clips[0].dim(1) : 0;
  MARIONETTE_CHECK(K >= 1 && K <= skeleton_detail::kMaxKeypoints, "motion_tree: keypoints must be (T, K, 4) with ",
                   "1 <= K <= ", skeleton_detail::kMaxKeypoints, ", got ", clips[0].shape());
  std::vector<double> mean(std::size_t(K * K), 0.0), sd(std::size_t(K * K), 0.0), alpha(std::size_t(K), 0.0);
  double frames = 0;
  for (std::size_t c = 0; c < clips.size(); ++c) {
    const Tensor<float>& kp = clips[c];
    MARIONETTE_CHECK(kp.rank() == 3 && kp.dim(0) >= 1 && kp.dim(1) == K && kp.dim(2) == 4, "motion_tree: clip ", c,
                     " must be (T, ", K, ", 4) with T >= 1, got ", kp.shape());
    const index_t T = kp.dim(0);
    std::vector<double> s1(std::size_t(K * K), 0.0), s2(std::size_t(K * K), 0.0);
    for (index_t t = 0; t < T; ++t) {
      const float* x = kp.data() + t * K * 4;
      for (index_t i = 0; i < K; ++i) {
        MARIONETTE_CHECK(std::isfinite(x[i * 4]) && std::isfinite(x[i * 4 + 1]) && std::isfinite(x[i * 4 + 2]) &&
                             std::isfinite(x[i * 4 + 3]),
                         "motion_tree: clip ", c, " frame ", t, " keypoint ", i, " is not finite");
        alpha[std::size_t(i)] += x[i * 4 + 3];
        for (index_t j = i + 1; j < K; ++j) {
          double q = 0;
          for (int e = 0; e < 3; ++e) q += (double(x[i * 4 + e]) - x[j * 4 + e]) * (double(x[i * 4 + e]) - x[j * 4 + e]);
          const double r = std::sqrt(q);
          s1[std::size_t(i * K + j)] += r;
          s2[std::size_t(i * K + j)] += r * r;
        }
      }
    }
    for (index_t i = 0; i < K; ++i)
      for (index_t j = i + 1; j < K; ++j) {
        const std::size_t ij = std::size_t(i * K + j);
        const double m = s1[ij] / double(T);
        mean[ij] += m * double(T);
        sd[ij] += std::sqrt(std::max(0.0, s2[ij] / double(T) - m * m)) * double(T);
      }
    frames += double(T);
  }
  MotionTreeReport rep;
  rep.cost.assign(std::size_t(K * K), 0.0);
  for (index_t i = 0; i < K; ++i)
    for (index_t j = i + 1; j < K; ++j) {
      const std::size_t ij = std::size_t(i * K + j);
      const double c = (sd[ij] + opt.mean_weight * mean[ij]) / frames;
      rep.cost[ij] = rep.cost[std::size_t(j * K + i)] = c;
    }
  rep.mean_intensity.resize(std::size_t(K));
  rep.bright.assign(std::size_t(K), 0);
  bool any = false;
  for (index_t k = 0; k < K; ++k) {
    rep.mean_intensity[std::size_t(k)] = alpha[std::size_t(k)] / frames;
    rep.bright[std::size_t(k)] = rep.mean_intensity[std::size_t(k)] >= opt.min_intensity;
    any = any || rep.bright[std::size_t(k)];
  }
  if (!any) std::fill(rep.bright.begin(), rep.bright.end(), char(1));
  auto cost = [&](index_t i, index_t j) { return rep.cost[std::size_t(i * K + j)]; };

  // Prim over the bright joints.
  std::vector<std::vector<int>> nb(static_cast<std::size_t>(K));
  std::vector<char> in(std::size_t(K), 0);
  std::vector<double> best(std::size_t(K), std::numeric_limits<double>::infinity());
  std::vector<int> via(std::size_t(K), -1);
  index_t first = 0;
  while (!rep.bright[std::size_t(first)]) ++first;
  best[std::size_t(first)] = 0;
  for (;;) {
    index_t u = -1;
    for (index_t k = 0; k < K; ++k)
      if (rep.bright[std::size_t(k)] && !in[std::size_t(k)] && (u < 0 || best[std::size_t(k)] < best[std::size_t(u)]))
        u = k;
    if (u < 0) break;
    in[std::size_t(u)] = 1;
    if (via[std::size_t(u)] >= 0) {
      nb[std::size_t(u)].push_back(via[std::size_t(u)]);
      nb[std::size_t(via[std::size_t(u)])].push_back(int(u));
    }
    for (index_t v = 0; v < K; ++v)
      if (rep.bright[std::size_t(v)] && !in[std::size_t(v)] && cost(u, v) < best[std::size_t(v)]) {
        best[std::size_t(v)] = cost(u, v);
        via[std::size_t(v)] = int(u);
      }
  }
  // Root: the closeness centre of the bright tree (hops, then costs along the tree, then index).
  auto distances = [&](int src, std::vector<int>& hop, std::vector<double>& along) {
    hop.assign(std::size_t(K), -1);
    along.assign(std::size_t(K), 0.0);
    std::queue<int> q;
    hop[std::size_t(src)] = 0;
    q.push(src);
    while (!q.empty()) {
      const int u = q.front();
      q.pop();
      for (int v : nb[std::size_t(u)])
        if (hop[std::size_t(v)] < 0) {
          hop[std::size_t(v)] = hop[std::size_t(u)] + 1;
          along[std::size_t(v)] = along[std::size_t(u)] + cost(u, v);
          q.push(v);
        }
    }
  };
  int root = -1;
  long best_hops = 0;
  double best_along = 0;
  std::vector<int> hop;
  std::vector<double> along;
  for (index_t k = 0; k < K; ++k) {
    if (!rep.bright[std::size_t(k)]) continue;
    distances(int(k), hop, along);
    long h = 0;
    double a = 0;
    for (index_t j = 0; j < K; ++j)
      if (rep.bright[std::size_t(j)]) {
        h += hop[std::size_t(j)];
        a += along[std::size_t(j)];
      }
    if (root < 0 || h < best_hops || (h == best_hops && a < best_along)) {
      root = int(k);
      best_hops = h;
      best_along = a;
    }
  }
  Skeleton s;
  s.root = root;
  s.parents.assign(std::size_t(K), -1);
  distances(root, hop, along);
  for (index_t k = 0; k < K; ++k) {
    s.names.push_back(skeleton_detail::default_name(int(k)));
    if (k == root) continue;
    if (rep.bright[std::size_t(k)]) {
      for (int v : nb[std::size_t(k)])
        if (hop[std::size_t(v)] == hop[std::size_t(k)] - 1) s.parents[std::size_t(k)] = v;
    } else {  // a dim joint: a leaf of its cheapest bright joint (the lower index among equals)
      int p = -1;
      for (index_t j = 0; j < K; ++j)
        if (rep.bright[std::size_t(j)] && (p < 0 || cost(k, j) < cost(k, p))) p = int(j);
      s.parents[std::size_t(k)] = p;
      hop[std::size_t(k)] = hop[std::size_t(p)] + 1;
    }
  }
  s.order.resize(std::size_t(K));
  std::iota(s.order.begin(), s.order.end(), 0);
  std::stable_sort(s.order.begin(), s.order.end(), [&](int a, int b) { return hop[std::size_t(a)] < hop[std::size_t(b)]; });
  check_skeleton(s, "motion_tree (internal)");
  if (report) *report = std::move(rep);
  return s;
}

}  // namespace marionette
