#!/usr/bin/env python3
"""Variants of the k-means targets' tracking, in numpy, scored by SC against the ground truth (session 30).

Not used by the library, its tests or CI: a laboratory for docs/QUALITY.md's "The hand's keypoints change fingers"
section, so that its numbers can be reproduced. It re-implements the tool's recipe in numpy (k-means++ in one frame,
Lloyd's iterations there, then each frame from the last one's centres moved with the body's rigid motion (ICP) and
at most 8 Lloyd iterations; 16 restarts, the least deforming kept), without the average over the frames, so its
numbers are its own baseline's (`plain`), not the tool's. Input: the medial points of `marionette medial` (and, for
`visibility`, the surface points they came from).

  marionette medial --data DATA --out MED
  python3 tools/tracking_lab.py --medial MED --gt DATA --k 28 --seeds 0,1,2,3,4 --variant plain
  variants: plain | weights (--rho R --power P) | start (--start first|spread|mid) | anchors (--thr F --ref ...)
            | loop | visibility (--surface DATA --alpha A) | arclength (--radius R --gain G)
            | radius (anchors, and the medial radius in the assignment: --surface DATA --beta B; session 35)
  --velocity G: each frame's start also moved by G times each centre's last step (session 35)
  --choose: how the restart kept by the least deformation compares with other rules and with the best restart
"""
import argparse
import json
import os
import sys

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from sc_diagnosis import sc_per_joint  # tools/, beside this script


def sc_score(kp, gt):
    """Spec 7's SC: the mean over joints of sc_diagnosis's per-joint share."""
    return float(sc_per_joint(kp, gt)[0].mean())


def kabsch(a, b):
    ma, mb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ma).T @ (b - mb))
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ d @ u.T
    return r, mb - r @ ma


def icp(src, dst, r, t, rounds):
    tree = cKDTree(dst)
    for _ in range(rounds):
        p = src @ r.T + t
        r2, t2 = kabsch(p, dst[tree.query(p)[1]])
        r, t = r2 @ r, r2 @ t + t2
    return r, t


def frame_motions(X, rounds=20, sub=1024):
    """motion[f] takes frame f - 1 onto frame f (x_f = R x_{f-1} + t)."""
    out = [(np.eye(3), np.zeros(3))]
    for f in range(1, len(X)):
        step = max(1, (len(X[f - 1]) + sub - 1) // sub)
        out.append(icp(X[f - 1][::step], X[f], np.eye(3), np.zeros(3), rounds))
    return out


def lloyd(Q, w, c, iters, assign=None):
    for _ in range(iters):
        lab = cKDTree(c).query(Q)[1] if assign is None else assign(Q, c)
        sw = np.bincount(lab, weights=w, minlength=len(c))
        s = np.stack([np.bincount(lab, weights=w * Q[:, d], minlength=len(c)) for d in range(3)], 1)
        new = c.copy()
        new[sw > 0] = s[sw > 0] / sw[sw > 0, None]
        if np.allclose(new, c):
            break
        c = new
    return c


def kmeans_pp(Q, w, K, rng):
    c = [Q[rng.integers(len(Q))]]
    d2 = ((Q - c[0]) ** 2).sum(1)
    for _ in range(1, K):
        p = w * d2
        i = rng.choice(len(Q), p=p / p.sum())
        c.append(Q[i])
        d2 = np.minimum(d2, ((Q - Q[i]) ** 2).sum(1))
    return np.array(c)


def pair_distances(C):
    """Mean and standard deviation over the frames of every pair of centres' distance, (K, K) each."""
    d = np.linalg.norm(C[:, :, None] - C[:, None], axis=-1)
    return d.mean(0), d.std(0)


def deformation(C):
    mean, std = pair_distances(C)
    iu = np.triu_indices(C.shape[1], 1)
    return float(np.mean(std[iu] / mean[iu]))


def local_deformation(C, m=3):
    """deformation() over each centre's m nearest neighbours (by mean distance) only."""
    mean, std = pair_distances(C)
    np.fill_diagonal(mean, np.inf)
    nb = np.argsort(mean, 1)[:, :m]
    return float(np.mean(np.take_along_axis(std / mean, nb, 1)))


def energy(X, C):
    """k-means energy: the mean squared distance from each point to its nearest centre, over the frames."""
    return float(np.mean([(cKDTree(c).query(x)[0] ** 2).mean() for x, c in zip(X, C)]))


def compose(motions, s, T):
    """A[f] takes frame s onto frame f."""
    A = [None] * T
    A[s] = (np.eye(3), np.zeros(3))
    for f in range(s + 1, T):
        r, t = motions[f]
        A[f] = (r @ A[f - 1][0], r @ A[f - 1][1] + t)
    for f in range(s - 1, -1, -1):
        r, t = motions[f + 1]
        A[f] = (r.T @ A[f + 1][0], r.T @ (A[f + 1][1] - t))
    return A


def residual(S, Q, rt):
    """Symmetric median nearest-neighbour distance between S moved by the refined rigid motion and Q."""
    r, t = icp(S, Q, rt[0], rt[1], 30)
    P = S @ r.T + t
    return (np.median(cKDTree(Q).query(P)[0]) + np.median(cKDTree(P).query(Q[::3])[0])) / 2, (r, t)


class Lab:
    def __init__(self, X, a):
        self.X, self.a, self.T = X, a, len(X)
        self.mo = frame_motions(X)
        self.W = [np.ones(len(x)) for x in X]
        self.size = np.linalg.norm(X[0].max(0) - X[0].min(0))  # the diagonal of frame 0's box
        if a.variant == "weights":  # each point weighed by its neighbours within rho x body size, to the -power
            self.W = [np.array([len(n) for n in cKDTree(x).query_ball_point(x, a.rho * self.size)], float) ** -a.power
                      for x in X]
        spread = [np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean()) for x in X]
        self.anchored = a.variant in ("anchors", "radius")  # radius: the anchors' tracking, another assignment
        self.start = {"first": 0, "spread": int(np.argmax(spread)), "mid": self.T // 2}[a.start if self.anchored or a.variant == "start" else "first"]
        if self.anchored:  # frames the start frame fits rigidly nearly as well as its best other frame
            A = compose(self.mo, self.start, self.T)
            S = X[self.start][::3]
            fits = [residual(S, X[f], A[f]) for f in range(self.T)]
            res = np.array([r for r, _ in fits])
            floor = np.min(np.delete(res, self.start))
            self.anchor_motion = {f: fits[f][1] for f in range(self.T) if f == self.start or res[f] <= a.thr * floor}
        if a.variant == "loop":  # each frame starts from the earlier frame that fits it best (the last one included)
            self.source = [None]
            for f in range(1, self.T):
                r, t = self.mo[f]
                best = (np.inf, None, None)
                for g in range(f - 1, -1, -1):
                    res, rt = residual(X[g][::3], X[f], (r, t))
                    if res < best[0]:
                        best = (res, g, rt)
                    if g > 0:
                        r2, t2 = self.mo[g]
                        r, t = r @ r2, r @ t2 + t
                self.source.append(best[1:])
        if a.variant == "arclength":  # neighbouring centres keep their distance along the medial graph
            self.graphs = {}
        if a.variant in ("visibility", "radius"):  # each medial point's ball: the distance to its surface point
            self.radius = [np.linalg.norm(P - M, axis=1) for P, M in zip(a.surface_points, X)]

    def medial_graph(self, f):
        """Frame f's medial points joined within --radius x the body's size, and its kd-tree (arclength)."""
        if f not in self.graphs:
            X = self.X[f]
            tree = cKDTree(X)
            e = tree.query_pairs(self.a.radius * self.size, output_type="ndarray")
            w = np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
            self.graphs[f] = tree, coo_matrix((w, (e[:, 0], e[:, 1])), shape=(len(X), len(X))).tocsr(), e
        return self.graphs[f]

    def geodesic(self, f, c):
        """Centre-to-centre distances along frame f's medial graph (through each centre's nearest point)."""
        tree, G, _ = self.medial_graph(f)
        src = tree.query(c)[1]
        return dijkstra(G, directed=False, indices=src, limit=0.5 * self.size)[:, src]

    def arclength_at(self, f, c, iters):
        """Lloyd's iterations, each followed by a step that gives every pair of neighbouring centres back the
        distance along the medial graph they had in the start frame (a bone's length does not bend)."""
        if f == self.start:  # its neighbouring centres (>= 3 graph edges between their clusters)
            c = lloyd(self.X[f], self.W[f], c, iters)
            _, _, e = self.medial_graph(f)
            lab = cKDTree(c).query(self.X[f])[1]
            a, b = lab[e[:, 0]], lab[e[:, 1]]
            pairs, n = np.unique(np.stack([np.minimum(a, b), np.maximum(a, b)], 1)[a != b], axis=0, return_counts=True)
            E = pairs[n >= 3]
            g = self.geodesic(f, c)[E[:, 0], E[:, 1]]
            ok = np.isfinite(g) & (g < 1.3 * np.linalg.norm(c[E[:, 0]] - c[E[:, 1]], axis=1))  # not round a bend
            self.edges, self.spacing = E[ok], g[ok]
            return c
        E = self.edges
        n = np.bincount(E.ravel(), minlength=len(c))[:, None]
        for _ in range(iters):
            c = lloyd(self.X[f], self.W[f], c, 1)
            g = self.geodesic(f, c)[E[:, 0], E[:, 1]]
            err = np.where(np.isfinite(g), g - self.spacing, 0.0)
            u = c[E[:, 1]] - c[E[:, 0]]
            u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
            dc = np.zeros_like(c)
            np.add.at(dc, E[:, 0], 0.5 * err[:, None] * u)
            np.add.at(dc, E[:, 1], -0.5 * err[:, None] * u)
            c = c + self.a.gain * dc / np.maximum(n, 1)
        return c

    def lloyd_at(self, f, c, iters):
        if self.a.variant == "arclength":
            return self.arclength_at(f, c, iters)
        assign = None
        if self.a.variant == "radius":
            R, last = self.radius[f], []

            def assign(Q, c):
                """The centre, of a point's 6 nearest, minimizing |x - c|^2 + beta^2 (r_x - r_c)^2: r its medial ball's
                radius, r_c the mean over the centre's points of the last assignment (the nearest, at first), so that
                the palm's thick centres do not take a touching finger's thin points."""
                d, ic = cKDTree(c).query(Q, 6)
                lab = last[-1] if last else ic[:, 0]
                n = np.bincount(lab, minlength=len(c)).astype(float)
                rc = np.where(n > 0, np.bincount(lab, weights=R, minlength=len(c)) / np.maximum(n, 1), R.mean())
                last.append(ic[np.arange(len(Q)), (d ** 2 + self.a.beta ** 2 * (R[:, None] - rc[ic]) ** 2).argmin(1)])
                return last[-1]
        if self.a.variant == "visibility":
            R, tree, s = self.radius[f], cKDTree(self.X[f]), np.linspace(0.15, 0.85, 6)

            def assign(Q, c):
                dc, ic = cKDTree(c).query(Q, 4)
                Y = Q[:, None, None, :] * (1 - s)[None, None, :, None] + c[ic][:, :, None, :] * s[None, None, :, None]
                d, i = tree.query(Y.reshape(-1, 3), 8)
                ok = (d < self.a.alpha * R[i]).any(1).reshape(len(Q), 4, len(s)).all(2)
                dd = np.where(ok, dc, np.inf)
                return np.where(np.isinf(dd).all(1), ic[:, 0], ic[np.arange(len(Q)), dd.argmin(1)])
        return lloyd(self.X[f], self.W[f], c, iters, assign)

    def track(self, c0):
        T, X, s = self.T, self.X, self.start
        C = np.zeros((T,) + c0.shape)
        C[s] = self.lloyd_at(s, c0, 100)
        if self.a.variant == "loop":
            for f in range(1, T):
                g, (r, t) = self.source[f]
                C[f] = self.lloyd_at(f, C[g] @ r.T + t, 8)
            return C
        anchors = self.anchor_motion if self.anchored else {s: None}
        from_anchor = {}
        for a_ in sorted(anchors):
            if a_ == s:
                c = C[s]
            else:
                r, t = anchors[a_]
                c = self.lloyd_at(a_, C[s] @ r.T + t, 8)
            from_anchor[(a_, a_)] = c
            for direction in (1, -1):  # away from the anchor until the next one
                c_, prev = c, None
                f = a_ + direction
                while 0 <= f < T and f not in anchors:
                    r, t = self.mo[f] if direction > 0 else self.mo[f + 1]
                    move = (lambda x: x @ r.T + t) if direction > 0 else (lambda x: (x - t) @ r)
                    start = move(c_)
                    if self.a.velocity and prev is not None:  # and each centre's own last step, moved alike
                        start = start + self.a.velocity * (start - move(prev))
                    prev = c_
                    c_ = self.lloyd_at(f, start, 8)
                    from_anchor[(a_, f)] = c_
                    f += direction
        keys = sorted(anchors)
        for f in range(T):  # each frame from its nearest anchor (the earlier among equals)
            a_ = min(keys, key=lambda k: (abs(k - f), k))
            C[f] = from_anchor[(a_, f)]
        return C

    def best_of(self, K, seed, restarts=16):
        sols = []
        for r in range(restarts):
            rng = np.random.default_rng(seed * 1000 + r)
            C = self.track(kmeans_pp(self.X[self.start], self.W[self.start], K, rng))
            sols.append((deformation(C), C))
        sols.sort(key=lambda x: x[0])
        return sols[0][1], [C for _, C in sols]


def load_points(folder):
    path = os.path.join(folder, "points.npy")
    if not os.path.exists(path):
        sys.exit(f"tracking_lab: {path}: no such file (write it with `marionette medial --data DATA --out {folder}`)")
    return np.load(path)[..., :3].astype(np.float64)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--medial", required=True, help="folder with points.npy of `marionette medial`")
    ap.add_argument("--gt", required=True, help="folder with gt_joints.npy (T, J, 3)")
    ap.add_argument("--k", type=int, required=True)
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--restarts", type=int, default=16)
    ap.add_argument("--variant", default="plain", choices=["plain", "weights", "start", "anchors", "loop", "visibility",
                                                                    "arclength", "radius"])
    ap.add_argument("--rho", type=float, default=0.07, help="weights: neighbourhood, a fraction of the body's size")
    ap.add_argument("--power", type=float, default=0.5, help="weights: exponent of the neighbour count")
    ap.add_argument("--start", default="spread", choices=["first", "spread", "mid"], help="start / anchors: the frame")
    ap.add_argument("--thr", type=float, default=1.3, help="anchors: residual at most this times the best other frame's")
    ap.add_argument("--surface", help="visibility: the folder of the points the medial points came from")
    ap.add_argument("--alpha", type=float, default=0.8, help="visibility: the medial balls shrunk by this")
    ap.add_argument("--radius", type=float, default=0.04, help="arclength: the medial graph's edges, x the body's size")
    ap.add_argument("--gain", type=float, default=1.0, help="arclength: the share of the spacing error corrected")
    ap.add_argument("--beta", type=float, default=4.0, help="radius: the weight of the medial radius's difference")
    ap.add_argument("--velocity", type=float, default=0.0,
                    help="any variant tracked frame to frame: each centre's start also moved by this times its last step")
    ap.add_argument("--choose", action="store_true",
                    help="also score the restarts that other rules would keep (the least deforming over each centre's "
                         "3 nearest, the least k-means energy), their mean, and the best of them (session 34)")
    a = ap.parse_args()
    X = load_points(a.medial)
    gt = np.load(os.path.join(a.gt, "gt_joints.npy"))
    if len(gt) != len(X):
        sys.exit(f"tracking_lab: {a.gt}/gt_joints.npy has {len(gt)} frames, {a.medial}/points.npy {len(X)}")
    if a.variant in ("visibility", "radius"):
        if not a.surface:
            sys.exit(f"tracking_lab: --variant {a.variant} needs --surface DATA")
        a.surface_points = load_points(a.surface)
    lab = Lab(X, a)
    kept, every, other = [], [], {"local_deformation": [], "energy": [], "best": []}
    for seed in [int(s) for s in a.seeds.split(",")]:
        C, sols = lab.best_of(a.k, seed, a.restarts)
        kept.append(sc_score(C, gt))
        scores = [sc_score(c, gt) for c in sols]  # in best_of's order, the least deforming first
        every.append(np.mean(scores))
        if a.choose:
            other["local_deformation"].append(scores[int(np.argmin([local_deformation(c) for c in sols]))])
            other["energy"].append(scores[int(np.argmin([energy(X, c) for c in sols]))])
            other["best"].append(max(scores))
    out = {"variant": a.variant, "start_frame": lab.start, "kept_sc": round(float(np.mean(kept)), 3),
           "kept_per_seed": [round(k, 3) for k in kept], "every_restart_sc": round(float(np.mean(every)), 3),
           "anchors": sorted(lab.anchor_motion) if lab.anchored else None}
    if a.choose:
        for rule, v in other.items():
            out[rule + "_sc"] = round(float(np.mean(v)), 3)
            out[rule + "_per_seed"] = [round(x, 3) for x in v]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
