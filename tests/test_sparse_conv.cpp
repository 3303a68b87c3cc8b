// Sparse tensors, kernel maps and sparse convolutions: every conv against the dense op on the densified
// input read at the output sites (double, reference kernels), the fast float kernels against the
// reference float kernels, gradient checks in double for every sparse op, determinism across thread
// counts, the map caches, and the errors on bad input.
#include <marionette/marionette.hpp>
#include <marionette/ops/conv3d.hpp>
#include <marionette/ops/norm.hpp>
#include <marionette/ops/sparse.hpp>
#include <marionette/ops/sparse_conv3d.hpp>
#include <marionette/ops/sparse_norm.hpp>

#include <algorithm>
#include <set>
#include <tuple>

#include "testing.hpp"

using namespace marionette;
using namespace mt_test;
using sparse::CoordSet;
using sparse::CoordSetPtr;
using sparse::Grid;
using sparse::SparseTensor;

namespace {

namespace stol {
constexpr double kDenseEquivDouble = 1e-10;  // sparse vs dense in double: the same sums, reordered
constexpr double kDenseEquivFloat = 1e-4;    // float sparse (fast) vs float dense, relative to max |dense|
}  // namespace stol

// Occupancy patterns: "empty", "one", "faces" (every voxel on every boundary face), or a random density.
struct Pattern {
  std::string name;
  double density = 0;
};

std::vector<std::int32_t> make_sites(const Grid& g, const Pattern& p, std::uint64_t seed) {
  std::vector<std::int32_t> c;
  Rng rng(seed);
  for (index_t b = 0; b < g.B; ++b)
    for (index_t x = 0; x < g.D; ++x)
      for (index_t y = 0; y < g.H; ++y)
        for (index_t z = 0; z < g.W; ++z) {
          bool on = false;
          if (p.name == "one") on = b == g.B - 1 && x == g.D / 2 && y == g.H - 1 && z == 0;
          else if (p.name == "faces") on = x == 0 || y == 0 || z == 0 || x == g.D - 1 || y == g.H - 1 || z == g.W - 1;
          else if (p.name != "empty") on = rng.uniform() < p.density;
          if (on) c.insert(c.end(), {std::int32_t(b), std::int32_t(x), std::int32_t(y), std::int32_t(z)});
        }
  // A fixed shuffle of the rows: the ops must not assume dense order.
  const index_t n = index_t(c.size() / 4);
  for (index_t i = n - 1; i > 0; --i) {
    const index_t j = index_t(rng.below(std::uint64_t(i + 1)));
    for (int a = 0; a < 4; ++a) std::swap(c[std::size_t(4 * i + a)], c[std::size_t(4 * j + a)]);
  }
  return c;
}

// The same sites in key order (the order of from_dense), which takes the column path of the map builder.
CoordSetPtr sorted_set(const Grid& g, const Pattern& p, std::uint64_t seed) {
  auto cs = CoordSet::make(make_sites(g, p, seed), g);
  SparseTensor<float> ones(cs, Var<float>(Tensor<float>::ones({cs->size(), 1})));
  return CoordSet::from_dense(sparse::to_dense(ones).value());
}

std::vector<Pattern> patterns() {
  return {{"empty", 0}, {"one", 0}, {"faces", 0}, {"sparse", 0.05}, {"medium", 0.3}, {"full", 1.0}};
}

template <class T>
SparseTensor<T> rand_sparse(CoordSetPtr cs, index_t C, std::uint64_t seed, bool requires_grad = true) {
  Rng rng(seed);
  return SparseTensor<T>(cs, Var<T>(Tensor<T>::uniform({cs->size(), C}, rng, -1, 1), requires_grad));
}

template <class T>
Var<T> rand_param(const Shape& s, std::uint64_t seed) {
  Rng rng(seed);
  return Var<T>(Tensor<T>::uniform(s, rng, -1, 1), true);
}

// dense (B, C, D, H, W) read at the sites of cs -> (N, C)
template <class T>
Tensor<T> read_at(const Tensor<T>& dense, const CoordSet& cs) {
  NoGrad ng;
  return sparse::to_sparse(Var<T>(dense), std::shared_ptr<const CoordSet>(&cs, [](const CoordSet*) {})).feats.value();
}

template <class T>
double max_abs(const Tensor<T>& t) {
  double m = 0;
  for (index_t i = 0; i < t.numel(); ++i) m = std::max(m, double(std::abs(t[i])));
  return m;
}

// |a - b| relative to max(1, max |b|); a and b may be empty.
template <class T>
double rel_diff(const Tensor<T>& a, const Tensor<T>& b) {
  return a.numel() == 0 && b.numel() == 0 ? 0.0 : rel_max_diff(a, b);
}

}  // namespace

// ---- coordinate hash and sets ---------------------------------------------------------------------------
TEST_CASE("sparse: coordinate hash finds every key and misses the rest") {
  sparse::CoordHash h(1000);
  for (int i = 0; i < 1000; ++i) CHECK(h.insert(std::int64_t(i) * 7919, i));
  CHECK_FALSE(h.insert(7919, 5));
  CHECK(h.size() == 1000);
  for (int i = 0; i < 1000; ++i) CHECK(h.find(std::int64_t(i) * 7919) == i);
  for (int i = 0; i < 1000; ++i) CHECK(h.find(std::int64_t(i) * 7919 + 1) == -1);
  CHECK(h.capacity() >= 2000);
}

TEST_CASE("sparse: CoordSet::from_dense keeps the nonzero cells in dense order, to_dense inverts to_sparse") {
  Rng rng(3);
  Tensor<double> d = Tensor<double>::zeros({2, 3, 4, 5, 6});
  for (index_t i = 0; i < d.numel(); ++i)
    if (rng.uniform() < 0.2) d[i] = rng.uniform(-1, 1);
  auto s = sparse::to_sparse(Var<double>(d));
  // A cell is active when any of its channels is nonzero.
  index_t active = 0;
  for (index_t b = 0; b < 2; ++b)
    for (index_t c = 0; c < 120; ++c) {
      bool any = false;
      for (index_t ch = 0; ch < 3; ++ch) any = any || d[(b * 3 + ch) * 120 + c] != 0;
      active += any;
    }
  CHECK(s.size() == active);
  for (index_t r = 1; r < s.size(); ++r) CHECK(s.coords->key(r - 1) < s.coords->key(r));
  CHECK(max_abs_diff(sparse::to_dense(s).value(), d) == 0);
  auto e = sparse::to_sparse(Var<double>(Tensor<double>::zeros({1, 1, 2, 2, 2})));
  CHECK(e.size() == 0);
  CHECK(sparse::to_dense(e).value().shape() == Shape{1, 1, 2, 2, 2});
}

TEST_CASE("sparse: kernel maps are cached per (kernel, stride) and shared by stacked layers") {
  const Grid g{1, 6, 6, 6};
  auto cs = sorted_set(g, {"r", 0.3}, 5);
  auto m3 = cs->kernel_map(3, 1);
  CHECK(cs->kernel_map(3, 1) == m3);
  CHECK(cs->kernel_map(5, 1) != m3);
  CHECK(cs->kernel_map(5, 1)->offsets() == 125);
  CHECK(cs->downsampled() == cs->downsampled());
  CHECK(cs->kernel_map(2, 2) == cs->stride2_map(cs->downsampled()));
  // Submanifold: the centre offset pairs every site with itself.
  CHECK(m3->forward_view().count(13) == cs->size());
  // Both views of a map hold the same pairs (the backward one from dst = input rows), sorted by dst.
  for (const auto& m : {m3, cs->kernel_map(5, 1), cs->kernel_map(2, 2)}) {
    const sparse::PairView f = m->forward_view(), b = m->backward_view();
    CHECK(b.pairs() == f.pairs());
    std::set<std::tuple<index_t, int, int>> a, c;
    for (index_t k = 0; k < f.K(); ++k) {
      for (index_t p = f.begin(k); p < f.end(k); ++p) {
        a.insert({k, f.dst()[p], f.src()[p]});
        if (p > f.begin(k)) CHECK(f.dst()[p - 1] < f.dst()[p]);
      }
      for (index_t p = b.begin(k); p < b.end(k); ++p) {
        c.insert({k, b.src()[p], b.dst()[p]});
        if (p > b.begin(k)) CHECK(b.dst()[p - 1] < b.dst()[p]);
      }
    }
    CHECK(a == c);
    CHECK(index_t(a.size()) == f.pairs());
  }
  // A set whose rows are not in key order builds the same pairs by hashing every neighbour.
  std::vector<std::int32_t> rev = cs->coords();
  for (std::size_t i = 0, n = rev.size() / 4; i < n / 2; ++i)
    for (int j = 0; j < 4; ++j) std::swap(rev[4 * i + j], rev[4 * (n - 1 - i) + j]);
  auto cr = CoordSet::make(rev, g);
  REQUIRE(cs->sorted());
  REQUIRE_FALSE(cr->sorted());
  auto mr = cr->kernel_map(3, 1);
  CHECK(mr->pairs() == m3->pairs());
  for (index_t k = 0; k < 27; ++k) CHECK(mr->forward_view().count(k) == m3->forward_view().count(k));
  // Layers reuse the map: two convs on one set leave one map in the cache.
  auto x = rand_sparse<float>(cs, 4, 1);
  auto w = rand_param<float>({4, 4, 3, 3, 3}, 2);
  auto y = sparse::submanifold_conv3d(sparse::submanifold_conv3d(x, w), w);
  CHECK(y.coords == cs);
  CHECK(cs->kernel_map(3, 1) == m3);
  CHECK(m3.use_count() >= 2);
  // An unrelated bad request is an error.
  CHECK(error_message([&] { cs->kernel_map(4, 1); }).find("odd") != std::string::npos);
  CHECK(error_message([&] { cs->kernel_map(3, 2); }).find("kernel 3 stride 2") != std::string::npos);
}

// ---- dense equivalence ----------------------------------------------------------------------------------
TEST_CASE("sparse: submanifold conv equals the dense conv of the densified input at the active sites") {
  for (int k : {3, 5})
    for (const Grid& g : {Grid{1, 5, 6, 7}, Grid{2, 4, 4, 4}})
      for (const Pattern& p : patterns())
        for (bool sorted : {false, true}) {
        INFO("k " << k << " grid " << g << " pattern " << p.name << " sorted " << sorted);
        auto cs = sorted ? sorted_set(g, p, 11) : CoordSet::make(make_sites(g, p, 11), g);
        auto x = rand_sparse<double>(cs, 3, 12);
        auto w = rand_param<double>({5, 3, k, k, k}, 13);
        auto b = rand_param<double>({5}, 14);
        auto y = sparse::submanifold_conv3d(x, w, b);
        CHECK(y.coords == cs);
        Var<double> dense = conv3d(sparse::to_dense(x), w, b, {1, (k - 1) / 2});
        CHECK(rel_diff(y.feats.value(), read_at(dense.value(), *cs)) <= stol::kDenseEquivDouble);
      }
}

TEST_CASE("sparse: downsample conv (k2 s2) equals the dense strided conv at the coarse sites") {
  for (const Grid& g : {Grid{1, 6, 4, 8}, Grid{3, 4, 4, 4}})
    for (const Pattern& p : patterns()) {
      INFO("grid " << g << " pattern " << p.name);
      auto cs = CoordSet::make(make_sites(g, p, 21), g);
      auto x = rand_sparse<double>(cs, 4, 22);
      auto w = rand_param<double>({3, 4, 2, 2, 2}, 23);
      auto b = rand_param<double>({3}, 24);
      auto y = sparse::downsample_conv3d(x, w, b);
      CHECK(y.coords == cs->downsampled());
      CHECK(y.grid() == Grid{g.B, g.D / 2, g.H / 2, g.W / 2});
      // Output sites = the coarse cells that hold any input.
      std::set<std::int64_t> parents;
      for (index_t r = 0; r < cs->size(); ++r) {
        const auto* c = cs->coord(r);
        parents.insert(y.grid().key(c[0], c[1] / 2, c[2] / 2, c[3] / 2));
      }
      CHECK(index_t(parents.size()) == y.size());
      Var<double> dense = conv3d(sparse::to_dense(x), w, b, {2, 0});
      CHECK(rel_diff(y.feats.value(), read_at(dense.value(), *y.coords)) <= stol::kDenseEquivDouble);
    }
}

TEST_CASE("sparse: transposed conv (k2 s2) equals the dense transposed conv at the given fine sites") {
  for (const Grid& fg : {Grid{1, 6, 4, 8}, Grid{2, 4, 4, 4}})
    for (const Pattern& p : patterns()) {
      INFO("fine grid " << fg << " pattern " << p.name);
      auto fine = CoordSet::make(make_sites(fg, p, 31), fg);
      const Grid cg{fg.B, fg.D / 2, fg.H / 2, fg.W / 2};
      // Two coarse inputs: the downsample of the fine set (the hourglass case, map reused) and an
      // unrelated random coarse set (fine sites whose parent is inactive get the bias only).
      std::vector<CoordSetPtr> coarse_sets{fine->downsampled(), CoordSet::make(make_sites(cg, {"r", 0.5}, 32), cg)};
      for (const auto& coarse : coarse_sets) {
        auto x = rand_sparse<double>(coarse, 4, 33);
        auto w = rand_param<double>({4, 3, 2, 2, 2}, 34);
        auto b = rand_param<double>({3}, 35);
        auto y = sparse::conv_transpose3d(x, w, b, fine);
        CHECK(y.coords == fine);
        Var<double> dense = conv_transpose3d(sparse::to_dense(x), w, b, {2, 0, 0});
        CHECK(rel_diff(y.feats.value(), read_at(dense.value(), *fine)) <= stol::kDenseEquivDouble);
      }
      CHECK(fine->stride2_map(fine->downsampled()) == fine->kernel_map(2, 2));
    }
}

TEST_CASE("sparse: group norm over active sites equals dense group norm on a fully active grid") {
  const Grid g{2, 3, 4, 5};
  auto cs = CoordSet::make(make_sites(g, {"full", 1.0}, 41), g);
  auto x = rand_sparse<double>(cs, 8, 42);
  auto gamma = rand_param<double>({8}, 43), beta = rand_param<double>({8}, 44);
  auto y = sparse::group_norm(x, 2, gamma, beta);
  Var<double> dense = group_norm(sparse::to_dense(x), 2, gamma, beta);
  CHECK(rel_diff(y.feats.value(), read_at(dense.value(), *cs)) <= stol::kDenseEquivDouble);
}

// ---- fast float kernels vs the reference float kernels ------------------------------------------------
namespace {
enum class Kind { Submanifold, Down, Transposed };

// The op (fast kernels) against the reference kernels called directly, forward and all three gradients,
// with prefilled gradients (the fast backward must accumulate).
void fast_vs_reference(Kind kind, int k, index_t Ci, index_t Co, const Grid& g, const Pattern& p) {
  INFO("kind " << int(kind) << " k " << k << " Ci " << Ci << " Co " << Co << " grid " << g << " pattern " << p.name);
  auto cs = sorted_set(g, p, 51 + Ci);
  CoordSetPtr in = kind == Kind::Transposed ? cs->downsampled() : cs;
  auto x = rand_sparse<float>(in, Ci, 52);
  const Shape ws = kind == Kind::Transposed ? Shape{Ci, Co, k, k, k} : Shape{Co, Ci, k, k, k};
  auto w = rand_param<float>(ws, 53);
  auto b = rand_param<float>({Co}, 54);
  SparseTensor<float> y = kind == Kind::Submanifold ? sparse::submanifold_conv3d(x, w, b)
                          : kind == Kind::Down      ? sparse::downsample_conv3d(x, w, b)
                                                    : sparse::conv_transpose3d(x, w, b, cs);
  std::shared_ptr<const sparse::KernelMap> map =
      kind == Kind::Submanifold ? cs->kernel_map(k, 1) : cs->kernel_map(2, 2);
  const bool rev = kind == Kind::Transposed;
  kernels::ref::SparseConvShape s;
  s.n_in = x.size(), s.n_out = y.size(), s.Ci = Ci, s.Co = Co, s.K = index_t(k) * k * k, s.weight_in_out = rev;
  const sparse::PairView fwd = rev ? map->backward_view() : map->forward_view();
  Tensor<float> ref({s.n_out, Co});
  kernels::ref::sparse_conv3d_forward<float>(ref.data(), x.feats.value().data(), w.value().data(), b.value().data(),
                                             fwd, s);
  CHECK(rel_diff(y.feats.value(), ref) <= tol::kFastVsRefFloat);

  Rng rng(55);
  const Tensor<float> probe = Tensor<float>::uniform(y.feats.shape(), rng, -1, 1);
  const float prefill = 0.5f;
  x.feats.grad_buffer().fill(prefill);
  w.grad_buffer().fill(prefill);
  b.grad_buffer().fill(prefill);
  y.feats.backward(probe);
  Tensor<float> dx = Tensor<float>::full(x.feats.shape(), prefill), dw = Tensor<float>::full(ws, prefill);
  Tensor<float> db = Tensor<float>::full({Co}, prefill);
  kernels::ref::sparse_conv3d_backward<float>(dx.data(), dw.data(), db.data(), probe.data(), x.feats.value().data(),
                                              w.value().data(), fwd, s);
  CHECK(rel_diff(x.feats.grad(), dx) <= tol::kFastVsRefFloat);
  CHECK(rel_diff(w.grad(), dw) <= tol::kFastVsRefFloat);
  CHECK(rel_diff(b.grad(), db) <= tol::kFastVsRefFloat);
}
}  // namespace

TEST_CASE("sparse: fast float convs match the reference kernels (channel tails, several vectors, all views)") {
  const Grid g{2, 8, 6, 10};
  for (const Pattern& p : {Pattern{"empty", 0}, Pattern{"one", 0}, Pattern{"r", 0.15}, Pattern{"full", 1}})
    for (auto [Ci, Co] : {std::pair<index_t, index_t>{1, 1}, {4, 8}, {5, 19}, {16, 37}, {32, 64}, {7, 70}, {66, 3}}) {
      fast_vs_reference(Kind::Submanifold, 3, Ci, Co, g, p);
      fast_vs_reference(Kind::Down, 2, Ci, Co, g, p);
      fast_vs_reference(Kind::Transposed, 2, Ci, Co, g, p);
    }
  fast_vs_reference(Kind::Submanifold, 5, 4, 32, g, {"r", 0.2});
  fast_vs_reference(Kind::Submanifold, 1, 9, 17, g, {"r", 0.2});
}

TEST_CASE("sparse: float convs against the dense float conv at realistic sizes") {
  const Grid g{1, 16, 16, 16};
  auto cs = CoordSet::make(make_sites(g, {"r", 0.1}, 61), g);
  auto x = rand_sparse<float>(cs, 16, 62);
  auto w = rand_param<float>({32, 16, 3, 3, 3}, 63);
  auto b = rand_param<float>({32}, 64);
  Var<float> dense = conv3d(sparse::to_dense(x), w, b, {1, 1});
  auto y = sparse::submanifold_conv3d(x, w, b);
  CHECK(rel_diff(y.feats.value(), read_at(dense.value(), *cs)) <= stol::kDenseEquivFloat);
  auto wd = rand_param<float>({32, 16, 2, 2, 2}, 65);
  auto yd = sparse::downsample_conv3d(x, wd, b);
  CHECK(rel_diff(yd.feats.value(), read_at(conv3d(sparse::to_dense(x), wd, b, {2, 0}).value(), *yd.coords)) <=
        stol::kDenseEquivFloat);
}

TEST_CASE("sparse: the parallel paths give the same bits on 1 and 2 threads, and the reference's values") {
  // Big enough that the map builders (sorted: merge join; shuffled: hashing), the stride-2 map, the
  // pair kernels and the weight gradient all split across threads.
  const Grid g{2, 32, 32, 32};
  for (bool sorted : {true, false}) {
    INFO("sorted " << sorted);
    auto cs = sorted ? sorted_set(g, {"r", 0.3}, 71) : CoordSet::make(make_sites(g, {"r", 0.3}, 71), g);
    REQUIRE(cs->size() > 16384);
    auto run = [&](int threads) {
      const int prev = num_threads();
      set_num_threads(threads);
      cs->clear_cache();
      auto x = rand_sparse<float>(cs, 32, 72);
      auto w = rand_param<float>({32, 32, 3, 3, 3}, 73);
      auto wd = rand_param<float>({32, 32, 2, 2, 2}, 74);
      auto wt = rand_param<float>({32, 16, 2, 2, 2}, 75);
      auto h = sparse::submanifold_conv3d(x, w);
      auto y = sparse::conv_transpose3d(sparse::downsample_conv3d(h, wd), wt, Var<float>(), cs);
      Rng rng(76);
      y.feats.backward(Tensor<float>::uniform(y.feats.shape(), rng, -1, 1));
      set_num_threads(prev);
      return std::vector<Tensor<float>>{h.feats.value(), y.feats.value(), x.feats.grad(), w.grad(), wd.grad(), wt.grad()};
    };
    auto a = run(1), b = run(2);
    for (std::size_t i = 0; i < a.size(); ++i) CHECK(max_abs_diff(a[i], b[i]) == 0);
    // ... and the submanifold forward agrees with the reference kernel.
    auto x = rand_sparse<float>(cs, 32, 72);
    auto w = rand_param<float>({32, 32, 3, 3, 3}, 73);
    kernels::ref::SparseConvShape s;
    s.n_in = s.n_out = cs->size(), s.Ci = s.Co = 32, s.K = 27;
    Tensor<float> ref({cs->size(), 32});
    kernels::ref::sparse_conv3d_forward<float>(ref.data(), x.feats.value().data(), w.value().data(), nullptr,
                                               cs->kernel_map(3, 1)->forward_view(), s);
    CHECK(rel_diff(a[0], ref) <= tol::kFastVsRefFloat);
  }
}

TEST_CASE("sparse: fast group norm matches the reference, with batches of different sizes and an empty one") {
  const Grid g{3, 8, 8, 8};
  std::vector<std::int32_t> c = make_sites(g, {"r", 0.3}, 81);
  std::vector<std::int32_t> keep;  // drop batch element 1 entirely
  for (std::size_t r = 0; r < c.size(); r += 4)
    if (c[r] != 1) keep.insert(keep.end(), c.begin() + long(r), c.begin() + long(r) + 4);
  auto cs = CoordSet::make(keep, g);
  for (index_t C : {16, 24, 35}) {
    INFO("C " << C);
    const int G = C == 35 ? 5 : 4;
    auto x = rand_sparse<float>(cs, C, 82);
    auto gamma = rand_param<float>({C}, 83), beta = rand_param<float>({C}, 84);
    auto y = sparse::group_norm(x, G, gamma, beta);
    kernels::ref::SparseGroupNormShape s;
    s.N = cs->size(), s.C = C, s.G = G, s.B = 3, s.coords = cs->coords().data();
    Tensor<float> ref({s.N, C}), mean({3, G}), rstd({3, G});
    kernels::ref::sparse_group_norm_forward<float>(ref.data(), mean.data(), rstd.data(), x.feats.value().data(),
                                                   gamma.value().data(), beta.value().data(), s, 1e-5f);
    CHECK(rel_diff(y.feats.value(), ref) <= tol::kFastVsRefFloat);
    Rng rng(85);
    const Tensor<float> probe = Tensor<float>::uniform(y.feats.shape(), rng, -1, 1);
    x.feats.grad_buffer().fill(0.5f);
    y.feats.backward(probe);
    Tensor<float> dx = Tensor<float>::full(x.feats.shape(), 0.5f), dg = Tensor<float>::zeros({C}),
                  db = Tensor<float>::zeros({C});
    kernels::ref::sparse_group_norm_backward<float>(dx.data(), dg.data(), db.data(), probe.data(),
                                                    x.feats.value().data(), mean.data(), rstd.data(),
                                                    gamma.value().data(), s);
    CHECK(rel_diff(x.feats.grad(), dx) <= tol::kFastVsRefFloat);
    CHECK(rel_diff(gamma.grad(), dg) <= tol::kFastVsRefFloat);
    CHECK(rel_diff(beta.grad(), db) <= tol::kFastVsRefFloat);
  }
}

// ---- gradient checks in double --------------------------------------------------------------------------
TEST_CASE("sparse: gradient checks (double) for every sparse op") {
  const Grid g{2, 4, 4, 4};
  auto cs = CoordSet::make(make_sites(g, {"r", 0.35}, 91), g);
  auto fine_faces = CoordSet::make(make_sites(g, {"faces", 0}, 92), g);
  const Grid cg{2, 2, 2, 2};
  auto coarse_other = CoordSet::make(make_sites(cg, {"r", 0.6}, 93), cg);
  GradcheckOptions opt;
  opt.atol = tol::kGradcheckAtol;
  opt.rtol = tol::kGradcheckRtol;
  SUBCASE("submanifold k3 and k5") {
    for (int k : {3, 5}) {
      auto x = rand_sparse<double>(cs, 3, 94);
      expect_gradcheck(
          [&](const auto& v) { return sparse::submanifold_conv3d(SparseTensor<double>(cs, v[0]), v[1], v[2]).feats; },
          {x.feats, rand_var({2, 3, k, k, k}, 95), rand_var({2}, 96)}, opt);
    }
  }
  SUBCASE("downsample k2 s2") {
    auto x = rand_sparse<double>(fine_faces, 3, 97);
    expect_gradcheck(
        [&](const auto& v) { return sparse::downsample_conv3d(SparseTensor<double>(fine_faces, v[0]), v[1], v[2]).feats; },
        {x.feats, rand_var({4, 3, 2, 2, 2}, 98), rand_var({4}, 99)}, opt);
  }
  SUBCASE("transposed k2 s2 onto a finer set (its own downsample and an unrelated coarse set)") {
    for (const auto& coarse : {cs->downsampled(), coarse_other}) {
      auto x = rand_sparse<double>(coarse, 3, 100);
      expect_gradcheck(
          [&](const auto& v) {
            return sparse::conv_transpose3d(SparseTensor<double>(coarse, v[0]), v[1], v[2], cs).feats;
          },
          {x.feats, rand_var({3, 2, 2, 2, 2}, 101), rand_var({2}, 102)}, opt);
    }
  }
  SUBCASE("group norm over active sites, with and without affine") {
    auto x = rand_sparse<double>(cs, 6, 103);
    expect_gradcheck(
        [&](const auto& v) { return sparse::group_norm(SparseTensor<double>(cs, v[0]), 3, v[1], v[2]).feats; },
        {x.feats, rand_var({6}, 104), rand_var({6}, 105)}, opt);
    expect_gradcheck([&](const auto& v) { return sparse::group_norm(SparseTensor<double>(cs, v[0]), 2).feats; },
                     {x.feats}, opt);
  }
  SUBCASE("activation, sum, concat, to_dense, to_sparse") {
    auto a = rand_sparse<double>(cs, 3, 106), b = rand_sparse<double>(cs, 2, 107);
    expect_gradcheck(
        [&](const auto& v) {
          SparseTensor<double> x(cs, v[0]), y(cs, v[1]);
          auto s = sparse::concat<double>({sparse::leaky_relu(x), y, sparse::add(y, y)});
          return sparse::to_dense(s);
        },
        {a.feats, b.feats}, opt);
    expect_gradcheck([&](const auto& v) { return sparse::to_sparse(v[0], cs).feats; },
                     {rand_var({2, 2, 4, 4, 4}, 108)}, opt);
  }
  SUBCASE("a stack at one resolution and across two (the encoder's pattern)") {
    auto x = rand_sparse<double>(cs, 2, 109);
    expect_gradcheck(
        [&](const auto& v) {
          SparseTensor<double> h = sparse::submanifold_conv3d(SparseTensor<double>(cs, v[0]), v[1], v[2]);
          h = sparse::leaky_relu(sparse::group_norm(h, 1));
          SparseTensor<double> c = sparse::downsample_conv3d(h, v[3]);
          return sparse::add(sparse::conv_transpose3d(c, v[4], Var<double>(), cs), h).feats;
        },
        {x.feats, rand_var({3, 2, 3, 3, 3}, 110), rand_var({3}, 111), rand_var({4, 3, 2, 2, 2}, 112),
         rand_var({4, 3, 2, 2, 2}, 113)},
        opt);
  }
}

// ---- errors ---------------------------------------------------------------------------------------------
TEST_CASE("sparse: bad input gives a clear marionette::Error") {
  const Grid g{2, 4, 4, 4};
  CHECK(error_message([&] { CoordSet::make({0, 1, 2, 3, 1, 0, 0, 0, 0, 1, 2, 3}, g); }).find("duplicate coordinate (0, 1, 2, 3) at rows 0 and 2") !=
        std::string::npos);
  CHECK(error_message([&] { CoordSet::make({0, 1, 2, 3, 0, 4, 0, 0}, g); }).find("row 1 (0, 4, 0, 0) is outside the grid") !=
        std::string::npos);
  CHECK(error_message([&] { CoordSet::make({2, 0, 0, 0}, g); }).find("outside the grid") != std::string::npos);
  CHECK(error_message([&] { CoordSet::make({0, -1, 0, 0}, g); }).find("outside the grid") != std::string::npos);
  CHECK(error_message([&] { CoordSet::make({0, 1, 2}, g); }).find("rows of 4") != std::string::npos);
  CHECK(error_message([&] {
          SparseTensor<float>::from_rows({0, 1, 2, 3}, g, Var<float>(Tensor<float>::zeros({2, 3})));
        }).find("1 coordinate rows for features of shape (2, 3)") != std::string::npos);
  auto cs = CoordSet::make(make_sites(g, {"r", 0.3}, 121), g);
  CHECK(error_message([&] { SparseTensor<float>(cs, Var<float>(Tensor<float>::zeros({cs->size() + 1, 3}))); })
            .find("feature rows") != std::string::npos);
  auto x = rand_sparse<float>(cs, 3, 122);
  CHECK(error_message([&] { sparse::submanifold_conv3d(x, rand_param<float>({4, 2, 3, 3, 3}, 1)); })
            .find("have 3 channels but weight shape (4, 2, 3, 3, 3) expects 2") != std::string::npos);
  CHECK(error_message([&] { sparse::submanifold_conv3d(x, rand_param<float>({4, 3, 2, 2, 2}, 1)); })
            .find("must be odd") != std::string::npos);
  CHECK(error_message([&] { sparse::submanifold_conv3d(x, rand_param<float>({4, 3, 3, 3, 3}, 1), rand_param<float>({3}, 2)); })
            .find("bias shape (3)") != std::string::npos);
  CHECK(error_message([&] { sparse::downsample_conv3d(x, rand_param<float>({4, 3, 3, 3, 3}, 1)); })
            .find("only kernel 2") != std::string::npos);
  const Grid odd{1, 5, 4, 4};
  auto co = CoordSet::make({0, 4, 0, 0}, odd);
  CHECK(error_message([&] { sparse::downsample_conv3d(rand_sparse<float>(co, 3, 1), rand_param<float>({4, 3, 2, 2, 2}, 1)); })
            .find("must have even extents") != std::string::npos);
  CHECK(error_message([&] { sparse::conv_transpose3d(x, rand_param<float>({3, 4, 2, 2, 2}, 1), Var<float>(), cs); })
            .find("is not twice the input grid") != std::string::npos);
  auto other = CoordSet::make(make_sites(g, {"r", 0.3}, 123), g);
  CHECK(error_message([&] { sparse::add(x, rand_sparse<float>(other, 3, 2)); }).find("coordinate sets differ") !=
        std::string::npos);
  CHECK(error_message([&] { sparse::concat<float>({x, rand_sparse<float>(other, 3, 2)}); })
            .find("coordinate sets differ") != std::string::npos);
  CHECK(error_message([&] { sparse::group_norm(x, 2); }).find("not divisible into 2 groups") != std::string::npos);
  CHECK(error_message([&] { sparse::to_sparse(Var<float>(Tensor<float>::zeros({2, 1, 4, 4, 5})), cs); })
            .find("does not match the coordinate grid") != std::string::npos);
}
