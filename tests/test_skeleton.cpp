// Skeleton extraction (spec §4) on hand-built affinities, the guards, random invariants, prune_dim,
// affinity_from_logits, and the motion tree (not the paper's).
#include <marionette/io/skeleton_json.hpp>
#include <marionette/model/skeleton.hpp>

#include <array>
#include <cmath>
#include <filesystem>
#include <set>
#include <unistd.h>

#include "testing.hpp"

using namespace marionette;
using mt_test::error_message;

namespace {

constexpr double kSoftmaxSumTol = 1e-12;  // rows of a softmax sum to 1 up to rounding

// A (N, K, K) whose every A_n equals the given K x K matrix (I = that matrix).
Tensor<double> same_for_all(int N, const std::vector<std::vector<double>>& M) {
  const int K = int(M.size());
  Tensor<double> A = Tensor<double>::zeros(Shape{N, K, K});
  for (int n = 0; n < N; ++n)
    for (int i = 0; i < K; ++i)
      for (int j = 0; j < K; ++j) A.at({n, i, j}) = M[i][j];
  return A;
}

// Row k puts 0.4 and 0.3 on its two listed picks (in that order) and spreads the rest evenly.
std::vector<std::vector<double>> picks(const std::vector<std::vector<int>>& rows) {
  const int K = int(rows.size());
  std::vector<std::vector<double>> M(K, std::vector<double>(K, 0.0));
  for (int k = 0; k < K; ++k) {
    const double rest = K > 3 ? (1.0 - 0.7) / (K - 3) : 0.0;
    for (int j = 0; j < K; ++j)
      if (j != k) M[k][j] = rest;
    const double w[2] = {0.4, 0.3};
    for (std::size_t t = 0; t < rows[k].size(); ++t) M[k][rows[k][t]] = w[t];
  }
  return M;
}

bool has_edge(const SkeletonReport& r, int a, int b) {
  for (auto e : r.edges)
    if ((e.first == a && e.second == b) || (e.first == b && e.second == a)) return true;
  return false;
}

}  // namespace

TEST_CASE("skeleton: chain with triangle ends (hand-derived, spec §4 steps 1-7)") {
  // Rows (I = A_0 = A_1). Edges: 0-1 0-2 1-2 2-3 3-4 2-4. Node 2 touches all: root.
  // Equal hop sums among {0, 1, 3, 4}; the common neighbour 2 adds 1e-5 to w(2,0) three times, w(2,3)
  // once, w(2,4) twice, so rank = {1+3e-5, 1, 0, 1+1e-5, 1+2e-5}: 0 hangs from 1 (the closest level above),
  // 4 from 3. The result is the chain 0-1-2-3-4 rooted at 2.
  const std::vector<std::vector<double>> M = {{0.0, 0.5, 0.3, 0.1, 0.1},
                                              {0.45, 0.0, 0.35, 0.1, 0.1},
                                              {0.1, 0.4, 0.0, 0.35, 0.15},
                                              {0.1, 0.1, 0.45, 0.0, 0.35},
                                              {0.1, 0.1, 0.3, 0.5, 0.0}};
  SkeletonReport rep;
  const Skeleton s = extract_skeleton(same_for_all(2, M), {}, &rep);
  CHECK(rep.components == 1);
  CHECK(rep.edges.size() == 6);
  CHECK(has_edge(rep, 2, 4));
  CHECK(s.root == 2);
  CHECK(s.parents == std::vector<int>{1, 2, -1, 2, 3});
  CHECK(s.order == std::vector<int>{2, 1, 3, 0, 4});
  CHECK(rep.orphans.empty());
  CHECK(rep.cycles_broken == 0);
  CHECK(rep.rank[1] == 1.0);
  CHECK(rep.rank[0] > rep.rank[4]);
  CHECK(rep.rank[4] > rep.rank[3]);
  CHECK(s.names[3] == "joint_03");
}

TEST_CASE("skeleton: star (N = 1, top-1 graph) and the tie-breaking weights") {
  // Every leaf picks the centre 0; all leaves tie on hop sums. For each leaf pair the one the centre is
  // less attached to gets +1e-5 on its edge, which orders the leaves.
  SUBCASE("centre prefers low indices: order 1, 2, 3, 4") {
    std::vector<std::vector<double>> M = {{0, 0.4, 0.3, 0.2, 0.1},
                                          {1, 0, 0, 0, 0},
                                          {1, 0, 0, 0, 0},
                                          {1, 0, 0, 0, 0},
                                          {1, 0, 0, 0, 0}};
    SkeletonReport rep;
    const Skeleton s = extract_skeleton(same_for_all(1, M), {}, &rep);
    CHECK(s.root == 0);
    CHECK(s.parents == std::vector<int>{-1, 0, 0, 0, 0});
    CHECK(s.order == std::vector<int>{0, 1, 2, 3, 4});
    CHECK(rep.depth[4] > rep.depth[3]);
  }
  SUBCASE("centre prefers high indices: order 4, 3, 2, 1") {
    std::vector<std::vector<double>> M = {{0, 0.1, 0.2, 0.3, 0.4},
                                          {1, 0, 0, 0, 0},
                                          {1, 0, 0, 0, 0},
                                          {1, 0, 0, 0, 0},
                                          {1, 0, 0, 0, 0}};
    const Skeleton s = extract_skeleton(same_for_all(1, M));
    CHECK(s.root == 0);
    CHECK(s.parents == std::vector<int>{-1, 0, 0, 0, 0});
    CHECK(s.order == std::vector<int>{0, 4, 3, 2, 1});
  }
}

TEST_CASE("skeleton: two components are merged into one tree (step 3)") {
  // {0,1,2} a triangle; {3,4,5,6} a diamond whose node 4 has the smallest distance sum (r0). Every
  // triangle node is unreachable from 4 with the same sum: the lowest index, 0, gets the edge (4, 0).
  // Then 1 and 2 tie on hop sums with the common neighbour 0, which is less attached to 2 (0.3 < 0.4):
  // w(0,2) = 1 + 1e-5, so rank[2] is just above rank[1] and 2 hangs from 1 (the closest level above).
  const auto M = picks({{1, 2}, {0, 2}, {0, 1}, {4, 5}, {3, 5}, {3, 4}, {5, 4}});
  SkeletonReport rep;
  const Skeleton s = extract_skeleton(same_for_all(2, M), {}, &rep);
  CHECK(rep.components == 2);
  REQUIRE(rep.merges.size() == 1);
  CHECK(rep.merges[0] == std::make_pair(4, 0));
  CHECK(has_edge(rep, 0, 4));
  CHECK(s.root == 4);
  CHECK(s.parents[0] == 4);
  CHECK(s.parents[1] == 0);
  CHECK(s.parents[2] == 1);
  CHECK(rep.orphans.empty());
  check_skeleton(s);
}

TEST_CASE("skeleton: three components: one merge, the rest are orphans of the root, still a tree") {
  // T = {0,1,2} triangle (sum 2 + 8e4), B = {3..6} diamond holding r0 = 4, X = {7..10} a 4-cycle
  // (sum 4 + 7e4 < T's): the merge joins X; T stays unreachable, all its ranks are 1e4, so each of its
  // nodes is an orphan attached to the root with a zero-weight edge, i.e. at depth 0, like the root.
  const auto M = picks({{1, 2}, {0, 2}, {0, 1}, {4, 5}, {3, 5}, {3, 4}, {5, 4}, {8, 10}, {7, 9}, {8, 10}, {9, 7}});
  const Tensor<double> A = same_for_all(2, M);
  SUBCASE("the code's single merge (default)") {
    SkeletonReport rep;
    const Skeleton s = extract_skeleton(A, {}, &rep);
    CHECK(rep.components == 3);
    REQUIRE(rep.merges.size() == 1);
    CHECK(rep.merges[0] == std::make_pair(4, 7));
    CHECK(rep.orphans == std::vector<int>{0, 1, 2});
    CHECK(s.root == 4);
    for (int k : {0, 1, 2}) {
      CHECK(s.parents[k] == s.root);
      CHECK(rep.depth[k] == 0.0);  // the tie with the root (spec §9.8) ...
    }
    // ... guard D1: the root still comes first, then the orphans by index.
    CHECK(s.order[0] == 4);
    CHECK(std::vector<int>(s.order.begin() + 1, s.order.begin() + 4) == std::vector<int>{0, 1, 2});
    check_skeleton(s);
  }
  SUBCASE("merge_all_components keeps each component's structure") {
    SkeletonOptions opt;
    opt.merge_all_components = true;
    SkeletonReport rep;
    const Skeleton s = extract_skeleton(A, opt, &rep);
    CHECK(rep.merges.size() == 2);
    CHECK(rep.orphans.empty());
    check_skeleton(s);
    int into_root = 0;
    for (int k : {0, 1, 2}) into_root += s.parents[k] == s.root;
    CHECK(into_root <= 1);  // the triangle hangs from one bridge, not flat from the root
  }
}

TEST_CASE("skeleton: exact ties everywhere (uniform affinity, the ones-initialised parameter)") {
  // All I equal: every row picks the two lowest other indices (D4/D5), so 0 and 1 touch every node.
  // Hand derivation (K >= 4): node 1 gets the smaller weighted sum (the pair (0,1) puts +1e-5 on every
  // edge to 0): root 1; 0 hangs from 1; 2..K-2 hang from 0 (rank just below theirs); K-1 has the same rank
  // as 0 (no co-parent wins on equal I) and hangs from 1.
  for (int K : {4, 7, 24}) {
    CAPTURE(K);
    const Tensor<double> P = Tensor<double>::ones(Shape{2, K, K - 1});
    const Tensor<double> A = affinity_from_logits(P);
    SkeletonReport rep;
    const Skeleton s = extract_skeleton(A, {}, &rep);
    CHECK(s.root == 1);
    std::vector<int> expect(K, 0);
    expect[1] = -1;
    expect[0] = 1;
    expect[K - 1] = 1;
    CHECK(s.parents == expect);
    check_skeleton(s);
    // Deterministic: the same input gives the same tree.
    const Skeleton again = extract_skeleton(A);
    CHECK(again.parents == s.parents);
    CHECK(again.order == s.order);
  }
}

TEST_CASE("skeleton: tiny K") {
  SUBCASE("K = 1") {
    const Skeleton s = extract_skeleton(Tensor<double>::zeros(Shape{2, 1, 1}));
    CHECK(s.root == 0);
    CHECK(s.parents == std::vector<int>{-1});
    CHECK(s.order == std::vector<int>{0});
  }
  SUBCASE("K = 2 (top-2 would include the diagonal: D4)") {
    const Tensor<double> A = affinity_from_logits(Tensor<double>::ones(Shape{2, 2, 1}));
    SkeletonReport rep;
    const Skeleton s = extract_skeleton(A, {}, &rep);
    CHECK(rep.edges.size() == 1);
    CHECK(s.root == 0);
    CHECK(s.parents == std::vector<int>{-1, 0});
    CHECK(s.order == std::vector<int>{0, 1});
  }
}

TEST_CASE("skeleton: bad inputs name the function and the shape") {
  CHECK(error_message([] { extract_skeleton(Tensor<double>::zeros(Shape{2, 3, 4})); })
            .find("extract_skeleton: A must be (N, K, K)") != std::string::npos);
  Tensor<double> A = Tensor<double>::zeros(Shape{1, 3, 3});
  A[1] = std::nan("");
  CHECK(error_message([&] { extract_skeleton(A); }).find("non-finite") != std::string::npos);
  CHECK(error_message([] { affinity_from_logits(Tensor<double>::zeros(Shape{2, 3, 3})); })
            .find("(2, 3, 3)") != std::string::npos);
}

TEST_CASE("skeleton: random affinities always give a valid tree (invariants, 200 seeds x 2 options)") {
  int with_orphans = 0, multi = 0, cycles = 0;
  for (std::uint64_t seed = 0; seed < 200; ++seed) {
    Rng rng(seed);
    const int K = 2 + int(rng.below(27));  // 2..28
    const int N = 1 + int(rng.below(seed % 3 == 0 ? 1 : 3));  // 1..3; 1 for the peaked rows
    Tensor<double> A;
    if (seed % 3 == 0) {
      // One peak per row on a random column with N = 1 (a random functional graph): many components.
      A = Tensor<double>::zeros(Shape{N, K, K});
      for (int n = 0; n < N; ++n)
        for (int i = 0; i < K; ++i) {
          int j = int(rng.below(K - 1));
          j += j >= i;
          for (int c = 0; c < K; ++c)
            if (c != i) A.at({n, i, c}) = c == j ? 0.9 : 0.01 * rng.uniform();
        }
    } else if (seed % 3 == 1) {
      // Quantised logits: many exact ties in I and in the distance sums.
      Tensor<double> P(Shape{N, K, K - 1});
      for (auto& v : P) v = double(rng.below(3));
      A = affinity_from_logits(P);
    } else {
      A = affinity_from_logits(Tensor<double>::normal(Shape{N, K, K - 1}, rng, 0.0, rng.uniform(0.1, 5.0)));
    }
    for (bool merge_all : {false, true}) {
      CAPTURE(seed);
      CAPTURE(merge_all);
      SkeletonOptions opt;
      opt.merge_all_components = merge_all;
      SkeletonReport rep;
      const Skeleton s = extract_skeleton(A, opt, &rep);
      REQUIRE(s.size() == K);
      check_skeleton(s);  // tree, root first, parents before children
      CHECK(s.order[0] == s.root);
      CHECK(rep.depth[s.root] == 0.0);
      for (int k : rep.orphans) CHECK(s.parents[k] == s.root);
      if (merge_all) CHECK(rep.orphans.empty());
      if (!merge_all) {
        CHECK(rep.merges.size() == (rep.components > 1 ? 1u : 0u));
        with_orphans += !rep.orphans.empty();
        multi += rep.components > 2;
      }
      cycles += rep.cycles_broken;
      // FK order is sorted by depth after the root.
      for (int i = 2; i < K; ++i) CHECK(rep.depth[s.order[i - 1]] <= rep.depth[s.order[i]]);
    }
  }
  MESSAGE("random skeletons: ", multi, " with >= 3 components, ", with_orphans, " with orphans, ", cycles,
          " same-rank cycles broken");
  CHECK(multi > 0);  // the generator does reach the three-component guard
}

TEST_CASE("skeleton: prune_dim") {
  // 0 root; 1, 2 children of 0; 3 child of 1; 4 child of 3.
  Skeleton s;
  s.root = 0;
  s.parents = {-1, 0, 0, 1, 3};
  s.order = {0, 1, 2, 3, 4};
  for (int k = 0; k < 5; ++k) s.names.push_back("j" + std::to_string(k));
  SUBCASE("a dim middle joint: its child goes to the nearest kept ancestor") {
    const PrunedSkeleton p = prune_dim(s, {1.0, 0.1, 0.9, 0.5, 0.3});
    CHECK(p.kept == std::vector<int>{0, 2, 3, 4});
    CHECK(p.skeleton.root == 0);
    CHECK(p.skeleton.parents == std::vector<int>{-1, 0, 0, 2});  // 3 -> 0 (1 dropped), 4 -> 3
    CHECK(p.skeleton.names == std::vector<std::string>{"j0", "j2", "j3", "j4"});
    CHECK(p.skeleton.order == std::vector<int>{0, 1, 2, 3});
  }
  SUBCASE("a dim chain") {
    const PrunedSkeleton p = prune_dim(s, {1.0, 0.1, 0.9, 0.1, 0.3});
    CHECK(p.kept == std::vector<int>{0, 2, 4});
    CHECK(p.skeleton.parents == std::vector<int>{-1, 0, 0});
  }
  SUBCASE("the threshold is inclusive (alpha >= 0.2 is kept)") {
    CHECK(prune_dim(s, {1.0, 0.2, 0.2, 0.2, 0.2}).kept.size() == 5);
  }
  SUBCASE("a dim root: the kept joint with the best closeness becomes the root") {
    // Kept {1, 2, 3, 4}; tree hop sums: 1 -> 2+1+2 = 5, 2 -> 2+3+4 = 9, 3 -> 1+3+1 = 5, 4 -> 2+4+1 = 7.
    // 1 and 3 tie; 1 comes first in the FK order. Re-rooted at 1: 0 -> 1, so 2 -> (0 dropped) -> 1.
    const PrunedSkeleton p = prune_dim(s, {0.0, 0.5, 0.5, 0.5, 0.5});
    CHECK(p.kept == std::vector<int>{1, 2, 3, 4});
    CHECK(p.skeleton.root == 0);                                 // joint 1
    CHECK(p.skeleton.parents == std::vector<int>{-1, 0, 0, 2});  // 2 -> 1, 3 -> 1, 4 -> 3
    CHECK(p.skeleton.order == std::vector<int>{0, 1, 2, 3});
    check_skeleton(p.skeleton);
  }
  SUBCASE("nothing bright: the root alone") {
    const PrunedSkeleton p = prune_dim(s, {0.0, 0.0, 0.0, 0.0, 0.0});
    CHECK(p.kept == std::vector<int>{0});
    CHECK(p.skeleton.parents == std::vector<int>{-1});
  }
  SUBCASE("random trees and intensities stay valid") {
    for (std::uint64_t seed = 0; seed < 100; ++seed) {
      Rng rng(seed);
      const int K = 2 + int(rng.below(27));
      const Skeleton t = extract_skeleton(affinity_from_logits(Tensor<double>::normal(Shape{2, K, K - 1}, rng)));
      std::vector<double> alpha(K);
      for (double& a : alpha) a = rng.uniform();
      const PrunedSkeleton p = prune_dim(t, alpha);
      check_skeleton(p.skeleton);
      for (std::size_t i = 0; i < p.kept.size(); ++i) {
        if (int(i) == p.skeleton.root) continue;
        // The parent is a true ancestor of the joint in the input tree (when the root is unchanged).
        if (alpha[t.root] < 0.2) continue;
        int a = t.parents[p.kept[i]];
        while (a != -1 && a != p.kept[p.skeleton.parents[i]]) a = t.parents[a];
        CHECK(a == p.kept[p.skeleton.parents[i]]);
      }
    }
  }
  CHECK(error_message([&] { prune_dim(s, {1.0}); }).find("prune_dim: 1 intensities") != std::string::npos);
}

namespace {

// (T, K, 4) keypoints from T frames of K points (intensity `alpha[k]`, 1 if not given).
Tensor<float> keypoints_of(const std::vector<std::vector<std::array<double, 3>>>& frames,
                           const std::vector<float>& alpha = {}) {
  const index_t T = index_t(frames.size()), K = index_t(frames[0].size());
  Tensor<float> kp({T, K, 4});
  for (index_t t = 0; t < T; ++t)
    for (index_t k = 0; k < K; ++k) {
      for (int d = 0; d < 3; ++d) kp[(t * K + k) * 4 + d] = float(frames[t][k][d]);
      kp[(t * K + k) * 4 + 3] = alpha.empty() ? 1.0f : alpha[k];
    }
  return kp;
}

std::set<std::pair<int, int>> undirected_bones(const Skeleton& s) {
  std::set<std::pair<int, int>> e;
  for (int k = 0; k < s.size(); ++k)
    if (s.parents[k] >= 0) e.insert({std::min(k, s.parents[k]), std::max(k, s.parents[k])});
  return e;
}

// A planar star: keypoint 0 at the origin and `arms` two-link arms (keypoints 1 + 2a at the elbow, 2 + 2a at
// the tip, links of length 1), each bending on its own over the frames. Keypoints are listed in `perm` order.
std::vector<std::vector<std::array<double, 3>>> star_frames(int arms, int T, const std::vector<int>& perm) {
  std::vector<std::vector<std::array<double, 3>>> out;
  for (int t = 0; t < T; ++t) {
    std::vector<std::array<double, 3>> p(std::size_t(1 + 2 * arms));
    p[0] = {0, 0, 0};
    for (int a = 0; a < arms; ++a) {
      const double base = 2 * M_PI * a / arms + 0.3 * std::sin(0.7 * t + a);
      const double bend = 1.2 * std::sin(0.5 * t + 2.0 * a);
      const std::array<double, 3> e = {std::cos(base), std::sin(base), 0.0};
      p[std::size_t(1 + 2 * a)] = e;
      p[std::size_t(2 + 2 * a)] = {e[0] + std::cos(base + bend), e[1] + std::sin(base + bend), 0.1 * a};
    }
    std::vector<std::array<double, 3>> q(p.size());
    for (std::size_t i = 0; i < p.size(); ++i) q[std::size_t(perm[i])] = p[i];
    out.push_back(q);
  }
  return out;
}

}  // namespace

TEST_CASE("skeleton: motion_tree (session 36; not the paper's)") {
  SUBCASE("the cost, hand-computed: std plus mean_weight times the mean of the distance") {
    // Two keypoints 1 apart in frame 0 and 3 apart in frame 1: mean 2, std 1.
    const Tensor<float> kp = keypoints_of({{{0, 0, 0}, {1, 0, 0}}, {{0, 0, 0}, {0, 3, 0}}});
    MotionTreeReport rep;
    MotionTreeOptions o;
    const Skeleton s = motion_tree({kp}, o, &rep);
    CHECK(rep.cost[1] == doctest::Approx(1 + 2).epsilon(1e-12));
    CHECK(rep.cost[2] == doctest::Approx(3).epsilon(1e-12));
    CHECK(rep.cost[0] == 0);
    o.mean_weight = 0.5;
    motion_tree({kp}, o, &rep);
    CHECK(rep.cost[1] == doctest::Approx(1 + 0.5 * 2).epsilon(1e-12));
    CHECK(s.parents == std::vector<int>{-1, 0});  // a tie of closeness: the smaller index is the root
    CHECK(s.order == std::vector<int>{0, 1});
    CHECK(s.names == std::vector<std::string>{"joint_00", "joint_01"});
  }
  SUBCASE("a star of bending arms: every link found, the centre the root, in any numbering") {
    const std::vector<std::vector<int>> perms = {{0, 1, 2, 3, 4, 5, 6}, {6, 3, 0, 5, 1, 2, 4}, {2, 4, 6, 0, 1, 3, 5}};
    for (const auto& perm : perms) {
      const Skeleton s = motion_tree({keypoints_of(star_frames(3, 30, perm))});
      std::set<std::pair<int, int>> want;
      for (int a = 0; a < 3; ++a) {
        const int c = perm[0], e = perm[std::size_t(1 + 2 * a)], t = perm[std::size_t(2 + 2 * a)];
        want.insert({std::min(c, e), std::max(c, e)});
        want.insert({std::min(e, t), std::max(e, t)});
      }
      CHECK(undirected_bones(s) == want);
      CHECK(s.root == perm[0]);
      check_skeleton(s);
    }
  }
  SUBCASE("how the pair moves decides over how near it is, with a small mean_weight") {
    // Keypoint 1 is nearer 2 on average (0.5 against 0.8) but slides towards and away from it; 0 turns
    // about 2 at a fixed distance.
    std::vector<std::vector<std::array<double, 3>>> f;
    for (int t = 0; t < 20; ++t) {
      const double a = 0.4 * std::sin(0.6 * t), b = 0.35 * std::sin(1.3 * t + 1);
      f.push_back({{std::cos(a) * 0.8, std::sin(a) * 0.8, 0}, {0, 0.5 + b, 0}, {0, 0, 0}});
    }
    MotionTreeOptions o;
    o.mean_weight = 0.1;
    MotionTreeReport rep;
    const Skeleton rigid = motion_tree({keypoints_of(f)}, o, &rep);
    CHECK(rep.cost[2 * 3 + 0] < rep.cost[2 * 3 + 1]);
    CHECK(undirected_bones(rigid).count({0, 2}) == 1);
    o.mean_weight = 100;  // nearly the Euclidean minimum spanning tree of the mean distances
    const Skeleton near = motion_tree({keypoints_of(f)}, o, &rep);
    CHECK(rep.cost[2 * 3 + 1] < rep.cost[2 * 3 + 0]);
    CHECK(undirected_bones(near).count({1, 2}) == 1);
  }
  SUBCASE("dim keypoints hang from their cheapest bright one, and pruning leaves the bright tree") {
    const std::vector<int> perm = {0, 1, 2, 3, 4, 5, 6};
    auto frames = star_frames(3, 30, perm);
    const Skeleton bright = motion_tree({keypoints_of(frames)});
    for (auto& p : frames) p.push_back({p[2][0] + 0.05, p[2][1], p[2][2]});  // 7: beside the first tip, dim
    std::vector<float> alpha(8, 0.9f);
    alpha[7] = 0.1f;
    MotionTreeReport rep;
    const Skeleton s = motion_tree({keypoints_of(frames, alpha)}, {}, &rep);
    CHECK(s.parents[7] == 2);
    CHECK(rep.bright == std::vector<char>{1, 1, 1, 1, 1, 1, 1, 0});
    CHECK(rep.mean_intensity[7] == doctest::Approx(0.1));
    const PrunedSkeleton p = prune_dim(s, rep.mean_intensity);
    CHECK(p.kept == std::vector<int>{0, 1, 2, 3, 4, 5, 6});
    CHECK(p.skeleton.parents == bright.parents);
    CHECK(p.skeleton.root == bright.root);
    // None bright: all of them count as bright.
    const Skeleton none = motion_tree({keypoints_of(frames, std::vector<float>(8, 0.1f))});
    CHECK(undirected_bones(none).count({2, 7}) == 1);
  }
  SUBCASE("several clips: the spread of a distance is taken within each clip") {
    // 0-1 rigid in each clip (1 apart, then 2 apart); 0-2 moves within each clip. Pooled over both clips
    // 0-1's distance would spread by 0.5 and lose to 0-2.
    auto clip = [](double d01, int T) {
      std::vector<std::vector<std::array<double, 3>>> f;
      for (int t = 0; t < T; ++t) f.push_back({{0, 0, 0}, {d01, 0, 0}, {0, 1.2 + 0.3 * std::sin(double(t)), 0}});
      return keypoints_of(f);
    };
    MotionTreeReport rep;
    const Skeleton s = motion_tree({clip(1, 10), clip(2, 30)}, {}, &rep);
    CHECK(rep.cost[1] == doctest::Approx(1.0 * 10 / 40 + 2.0 * 30 / 40).epsilon(1e-6));  // std 0: the mean only
    CHECK(undirected_bones(s).count({0, 1}) == 1);
  }
  SUBCASE("one frame: the tree of the distances") {
    const Skeleton s = motion_tree({keypoints_of({{{0, 0, 0}, {1, 0, 0}, {3, 0, 0}, {0, 1.5, 0}}})});
    CHECK(undirected_bones(s) == std::set<std::pair<int, int>>{{0, 1}, {1, 2}, {0, 3}});
    CHECK(s.root == 0);
  }
  SUBCASE("bad input") {
    const Tensor<float> kp = keypoints_of({{{0, 0, 0}, {1, 0, 0}}});
    CHECK(error_message([&] { motion_tree({}); }).find("motion_tree: no clips") != std::string::npos);
    CHECK(error_message([&] { motion_tree({Tensor<float>({2, 3})}); }).find("must be (T, K, 4)") != std::string::npos);
    CHECK(error_message([&] { motion_tree({kp, Tensor<float>({1, 3, 4})}); }).find("clip 1 must be (T, 2, 4)") !=
          std::string::npos);
    Tensor<float> bad = kp;
    bad[5] = std::numeric_limits<float>::quiet_NaN();
    CHECK(error_message([&] { motion_tree({bad}); }).find("frame 0 keypoint 1 is not finite") != std::string::npos);
    MotionTreeOptions o;
    o.mean_weight = -1;
    CHECK(error_message([&] { motion_tree({kp}, o); }).find("mean_weight -1") != std::string::npos);
  }
}

TEST_CASE("skeleton: affinity_from_logits (spec §3.1)") {
  Rng rng(3);
  const Tensor<double> P = Tensor<double>::normal(Shape{2, 5, 4}, rng);
  const Tensor<double> A = affinity_from_logits(P);
  REQUIRE(A.shape() == Shape({2, 5, 5}));
  for (int n = 0; n < 2; ++n)
    for (int i = 0; i < 5; ++i) {
      double sum = 0;
      for (int j = 0; j < 5; ++j) sum += A.at({n, i, j});
      CHECK(A.at({n, i, i}) == 0.0);
      CHECK(std::abs(sum - 1.0) < kSoftmaxSumTol);
      // Zero diagonal inserted: column j of A is entry j (j < i) or j-1 (j > i) of the softmax; ratios of
      // entries follow the logits.
      const int j0 = i == 0 ? 1 : 0, j1 = i == 4 ? 3 : 4;
      const double want = std::exp(P.at({n, i, j0 < i ? j0 : j0 - 1}) - P.at({n, i, j1 < i ? j1 : j1 - 1}));
      CHECK(std::abs(A.at({n, i, j0}) / A.at({n, i, j1}) - want) < 1e-9 * want);
    }
}

namespace {

struct GoldenCase {
  const char* kind;
  std::uint64_t seed;
  std::vector<int> parents;  // -1 for the root
  std::vector<int> order;
  int cycles_broken;
};

// The generators of the cross-check (see the test below).
Tensor<double> golden_affinity(const GoldenCase& g) {
  const std::string kind = g.kind;
  if (kind == "normal") {
    Rng rng(g.seed);
    const int K = 2 + int(rng.below(27));
    const double sd = rng.uniform(0.1, 5.0);
    return affinity_from_logits(Tensor<double>::normal(Shape{2, K, K - 1}, rng, 0.0, sd));
  }
  Rng rng(kind == "quant" ? g.seed + 1000 : g.seed);
  const int K = kind == "quant" ? 3 + int(rng.below(26)) : 3 + int(rng.below(10));
  const int levels = kind == "quant" ? 2 : 1 + int(rng.below(3));
  Tensor<double> P(Shape{2, K, K - 1});
  for (auto& v : P) v = double(rng.below(levels + 1));
  return affinity_from_logits(P);
}

}  // namespace

TEST_CASE("skeleton: parity with a transliteration of the authors' process_affinity_glob") {
  // Expected parents and orders come from a line-by-line Python transliteration of the authors' function
  // (utils/dyna_utils.py at 87e515c) run with networkx 3.6 for the Dijkstra steps, with the tie rules of
  // D4/D5 and the root forced first (D1). Over 604 random cases (300 continuous, 300 quantised logits, 4
  // found by a search for cycles), every case without a same-rank cycle matched exactly. In the cycle
  // cases the reference leaves the cycle unreachable from the root (depth 1e4); the port differs only at
  // the node where it breaks the cycle (D2), noted per case.
  const std::vector<GoldenCase> cases = {
      {"normal", 25,
       {6, 21, 17, 10, 11, -1, 2, 2, 23, 10, 21, 5, 5, 9, 17, 0, 21, 5, 5, 18, 21, 5, 15, 11},
       {5, 11, 12, 17, 21, 18, 1, 2, 4, 10, 14, 16, 20, 23, 19, 3, 6, 7, 8, 9, 0, 13, 15, 22},
       0},
      {"normal", 26,
       {18, 17, 23, 8, 8, 11, 1, -1, 7, 10, 14, 17, 0, 12, 7, 6, 4, 7, 14, 14, 11, 0, 5, 6},
       {7, 8, 14, 17, 1, 3, 10, 11, 18, 19, 4, 0, 5, 6, 9, 16, 20, 12, 15, 21, 22, 23, 2, 13},
       0},
      {"normal", 2,
       {13, 24, 12, 21, 6, 0, 22, 27, 7, 11, 12, 24, 13, -1, 19, 19, 11, 9, 12, 13, 13, 13, 7, 26, 13, 7, 20, 3},
       {13, 0, 12, 20, 21, 24, 19, 1, 2, 3, 5, 10, 11, 18, 26, 14, 15, 9, 16, 23, 27, 7, 17, 8, 22, 25, 6, 4},
       0},
      {"quant", 22,
       {6, 0, -1, 4, 2, 12, 2, 2, 0, 4, 6, 2, 2, 3, 0, 4, 2, 2, 0, 3, 2, 0, 3, 0},
       {2, 4, 7, 11, 16, 20, 6, 17, 12, 3, 9, 15, 0, 5, 10, 13, 19, 22, 18, 23, 14, 1, 8, 21},
       0},
      // Reference: 4 -> 10 -> 5 -> 4, a cycle from continuous logits. Port: 4 -> 7.
      {"normal", 225, {10, 6, 9, 6, 7, 4, -1, 6, 5, 11, 5, 6, 3}, {6, 1, 3, 7, 11, 4, 9, 12, 2, 5, 8, 10, 0}, 1},
      // Reference: 1 -> 2 -> 6 -> 1. Port: 1 -> 3.
      {"cycle", 69933, {-1, 3, 6, 0, 3, 0, 1, 0, 7, 8}, {0, 3, 5, 7, 1, 4, 8, 6, 9, 2}, 1},
  };
  for (const GoldenCase& g : cases) {
    CAPTURE(g.kind);
    CAPTURE(g.seed);
    SkeletonReport rep;
    const Skeleton s = extract_skeleton(golden_affinity(g), {}, &rep);
    CHECK(s.parents == g.parents);
    CHECK(s.order == g.order);
    CHECK(rep.cycles_broken == g.cycles_broken);
    check_skeleton(s);
  }
}

// ------------------------------------------------------------------------------------------------------
// io/skeleton_json.hpp

namespace {

SkeletonFile sample_file() {
  Rng rng(42);
  const int K = 9;
  const Skeleton s = extract_skeleton(affinity_from_logits(Tensor<double>::normal(Shape{2, K, K - 1}, rng)));
  std::vector<double> alpha(K);
  for (double& a : alpha) a = rng.uniform();
  alpha[s.root] = 0.9;
  const PrunedSkeleton p = prune_dim(s, alpha);
  SkeletonFile f;
  f.skeleton = p.skeleton;
  f.kept = p.kept;
  for (int k : p.kept) f.mean_intensity.push_back(alpha[k]);
  const Tensor<double> rest = Tensor<double>::normal(Shape{index_t(p.kept.size()), 3}, rng);
  f.rest_offsets = rest_offsets_from_positions(f.skeleton, rest);
  return f;
}

// The error message of parsing `text` after replacing the field `key` of a valid file by `value`
// (a JSON literal, or "" to delete the field).
std::string edited_error(const std::string& key, const std::string& value) {
  nlohmann::json j = nlohmann::json::parse(skeleton_to_json_string(sample_file()));
  if (value.empty())
    j.erase(key);
  else
    j[key] = nlohmann::json::parse(value);
  return error_message([&] { skeleton_from_json_string(j.dump(), "edited.json"); });
}

}  // namespace

TEST_CASE("skeleton_json: write then read gives back every field exactly") {
  const mt_test::TempDir tmp("skeleton_json");
  const std::filesystem::path& dir = tmp.path;
  const std::string path = (dir / "skeleton.json").string();
  const SkeletonFile f = sample_file();
  write_skeleton_json(path, f);
  const SkeletonFile g = read_skeleton_json(path);
  CHECK(g.skeleton.root == f.skeleton.root);
  CHECK(g.skeleton.parents == f.skeleton.parents);
  CHECK(g.skeleton.order == f.skeleton.order);
  CHECK(g.skeleton.names == f.skeleton.names);
  CHECK(g.mean_intensity == f.mean_intensity);  // bit-exact doubles
  CHECK(g.rest_offsets == f.rest_offsets);
  CHECK(g.kept == f.kept);
  // The root's rest offset is its own position; the others are relative to the parent.
  CHECK(f.skeleton.parents[f.skeleton.root] == -1);
  const nlohmann::json j = nlohmann::json::parse(skeleton_to_json_string(f));
  CHECK(j["format"] == "marionette-skeleton");
  CHECK(j["version"] == 1);
  CHECK(j["parents"][f.skeleton.root] == -1);
  const auto files = std::distance(std::filesystem::directory_iterator(dir), std::filesystem::directory_iterator());
  CHECK(files == 1);  // no temp file left behind
  std::filesystem::remove_all(dir);
}

TEST_CASE("skeleton_json: errors name the file and the field") {
  CHECK(edited_error("parents", "").find("read_skeleton_json: edited.json: missing field 'parents'") !=
        std::string::npos);
  CHECK(edited_error("format", "\"bvh\"").find("field 'format': expected \"marionette-skeleton\"") !=
        std::string::npos);
  CHECK(edited_error("version", "2").find("field 'version': unsupported version 2") != std::string::npos);
  CHECK(edited_error("version", "\"1\"").find("field 'version': expected an integer, got string") !=
        std::string::npos);
  CHECK(edited_error("names", "[\"a\"]").find("field 'names': expected") != std::string::npos);
  CHECK(edited_error("names", "[\"a\"]").find("entries (one per joint), got 1") != std::string::npos);
  CHECK(edited_error("mean_intensity", "3").find("field 'mean_intensity': expected an array, got number") !=
        std::string::npos);
  CHECK(edited_error("root", "99").find("field 'root': 99 out of range") != std::string::npos);
  CHECK(edited_error("rest_offsets", "[[1, 2]]").find("field 'rest_offsets'") != std::string::npos);
  {
    nlohmann::json j = nlohmann::json::parse(skeleton_to_json_string(sample_file()));
    j["kept"] = std::vector<int>(j["kept"].size(), 0);
    CHECK(error_message([&] { skeleton_from_json_string(j.dump(), "kept.json"); })
              .find("read_skeleton_json: kept.json: kept[1] = 0 is negative or repeated") != std::string::npos);
  }
  {
    // A two-cycle in the parents (and an order that cannot put parents first).
    nlohmann::json j = nlohmann::json::parse(skeleton_to_json_string(sample_file()));
    const int root = j["root"];
    std::vector<int> others;
    for (int k = 0; k < int(j["parents"].size()); ++k)
      if (k != root) others.push_back(k);
    REQUIRE(others.size() >= 2);
    const int a = others[0], b = others[1];
    j["parents"][a] = b;
    j["parents"][b] = a;
    const std::string msg = error_message([&] { skeleton_from_json_string(j.dump(), "cycle.json"); });
    CHECK(msg.find("read_skeleton_json: cycle.json") != std::string::npos);
    CHECK(msg.find("cycle") != std::string::npos);
  }
  CHECK(error_message([] { skeleton_from_json_string("{\"format\": ", "broken.json"); })
            .find("read_skeleton_json: broken.json: not valid JSON") != std::string::npos);
  CHECK(error_message([] { skeleton_from_json_string("[1, 2]", "list.json"); })
            .find("list.json: the top level must be an object") != std::string::npos);
  CHECK(error_message([] { read_skeleton_json("/nonexistent/skeleton.json"); })
            .find("read_skeleton_json: /nonexistent/skeleton.json: cannot open") != std::string::npos);
  SkeletonFile bad = sample_file();
  bad.kept.pop_back();
  CHECK(error_message([&] { write_skeleton_json("/tmp/never_written.json", bad); })
            .find("write_skeleton_json: kept has") != std::string::npos);
}
