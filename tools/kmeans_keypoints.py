#!/usr/bin/env python3
"""tools/kmeans_keypoints.py: a baseline without learning for the skeleton module's keypoints: k-means of each
frame's points, every frame's centres started from the previous frame's (so a centre follows the points it had),
written as a `marionette skeleton` keypoints.npy (T, K, 4; intensity 1) that `marionette eval --pred OUT --gt DATA`
scores like the detector's. numpy only.

  /usr/bin/python3 tools/kmeans_keypoints.py DATA OUT --k 12 [--seed 0] [--cold]
  marionette eval --pred OUT --gt DATA

DATA is a folder with points.npy (T, N, >=3), as `marionette synth` and `marionette import` write, or the .npy
itself. Frame 0 starts from k-means++ (seeded); every frame runs Lloyd iterations until no point changes its
centre (at most --max-iters). --cold starts every frame from k-means++ instead, to see what the warm start buys.
The centres are in the input's coordinates. Not the paper's method: a floor that the detector should beat.

--targets also writes OUT/gt_joints.npy (the centres, T x K x 3) and a copy of points.npy, so that OUT is a
training folder in which the centres stand in for ground-truth joints: `marionette train-skeleton --data OUT
--supervise-gt --keypoints K ...` then trains the detector to put keypoint k on centre k (L_vol replaced by the
MSE to the centres, the GT-supervised variant's loss, but with no ground truth used; docs/QUALITY.md).
`train-skeleton --kmeans-targets` does the same in one step with geometry/kmeans.hpp's C++ k-means.
`marionette kmeans --data DATA --k K --out OUT` writes the C++ centres as this script does (another k-means
solution: its own seeded generator), and takes several clips of one body, numbered alike; since session 23 it
and train-skeleton keep the least deforming of 16 solutions (`--restarts 1`: one, as this script computes), and
since session 24 they move each frame's starting centres with the body's rigid motion first (`--motion none`:
where they were, as this script starts them).
"""
import shutil
import argparse
import os
import sys

import numpy as np


def kmeans_pp(P, K, rng):
    """K centres drawn by k-means++ (Arthur and Vassilvitskii 2007) from the rows of P."""
    c = [P[rng.integers(len(P))]]
    d2 = ((P - c[0]) ** 2).sum(1)
    for _ in range(1, K):
        c.append(P[rng.choice(len(P), p=d2 / d2.sum())] if d2.sum() > 0 else P[rng.integers(len(P))])
        d2 = np.minimum(d2, ((P - c[-1]) ** 2).sum(1))
    return np.array(c)


def lloyd(P, c, max_iters):
    """Lloyd iterations from centres c until the assignment repeats; a centre that loses all its points stays."""
    assign = None
    for _ in range(max_iters):
        d2 = (P * P).sum(1)[:, None] - 2 * P @ c.T + (c * c).sum(1)[None, :]
        a = d2.argmin(1)
        if assign is not None and np.array_equal(a, assign):
            break
        assign = a
        counts = np.bincount(a, minlength=len(c))
        sums = np.zeros_like(c)
        np.add.at(sums, a, P)
        moved = counts > 0
        c = c.copy()
        c[moved] = sums[moved] / counts[moved, None]
    return c


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", help="a folder with points.npy, or a points .npy file (T, N, >=3)")
    ap.add_argument("out", help="output folder (keypoints.npy is written there)")
    ap.add_argument("--k", type=int, required=True, help="number of centres (the detector's K to compare with)")
    ap.add_argument("--seed", type=int, default=0, help="seed of frame 0's k-means++ (default 0)")
    ap.add_argument("--max-iters", type=int, default=100, help="Lloyd iterations per frame at most (default 100)")
    ap.add_argument("--cold", action="store_true", help="start every frame from k-means++, not from the last frame")
    ap.add_argument("--targets", action="store_true",
                    help="also write OUT/gt_joints.npy (the centres) and OUT/points.npy, a folder for train-skeleton --supervise-gt")
    a = ap.parse_args()
    who = "kmeans_keypoints"
    path = os.path.join(a.data, "points.npy") if os.path.isdir(a.data) else a.data
    if not os.path.isfile(path):
        sys.exit(f"{who}: {path}: no such file")
    try:
        pts = np.load(path)
    except Exception as e:  # a truncated or foreign file
        sys.exit(f"{who}: {path}: cannot read it as .npy: {e}")
    if pts.ndim != 3 or pts.shape[2] < 3 or pts.shape[0] < 1 or pts.dtype.kind != "f":
        sys.exit(f"{who}: {path}: shape {pts.shape} dtype {pts.dtype}, expected float (T, N, >=3)")
    pts = pts[..., :3].astype(np.float64)
    if not np.isfinite(pts).all():
        sys.exit(f"{who}: {path}: NaN or Inf coordinates")
    T, N = pts.shape[:2]
    if a.k < 1 or a.k > N:
        sys.exit(f"{who}: --k {a.k} must be in 1..{N} (the points per frame)")
    if a.max_iters < 1:
        sys.exit(f"{who}: --max-iters must be positive")
    rng = np.random.default_rng(a.seed)
    kp = np.ones((T, a.k, 4), np.float32)
    c = None
    for t in range(T):
        if c is None or a.cold:
            c = kmeans_pp(pts[t], a.k, rng)
        c = lloyd(pts[t], c, a.max_iters)
        kp[t, :, :3] = c
        if sys.stderr.isatty():
            print(f"\r{who}: frame {t + 1}/{T}", end="", file=sys.stderr)
    if sys.stderr.isatty():
        print(file=sys.stderr)
    if a.targets and os.path.realpath(a.out) == os.path.realpath(os.path.dirname(os.path.abspath(path))):
        sys.exit(f"{who}: --targets would write the centres over {a.out}/gt_joints.npy, the data's own ground truth; "
                 "give another OUT")
    os.makedirs(a.out, exist_ok=True)

    def save_atomic(name, write):  # a killed run leaves the old file or none
        dst = os.path.join(a.out, name)
        tmp = dst + ".tmp.npy"
        write(tmp)
        os.replace(tmp, dst)
        return dst

    dst = save_atomic("keypoints.npy", lambda f: np.save(f, kp))
    if a.targets:
        save_atomic("gt_joints.npy", lambda f: np.save(f, np.ascontiguousarray(kp[..., :3])))
        if os.path.abspath(path) != os.path.abspath(os.path.join(a.out, "points.npy")):
            save_atomic("points.npy", lambda f: shutil.copyfile(path, f))
    print(f"{who}: {T} frames x {a.k} centres ({'cold' if a.cold else 'warm'} start, seed {a.seed}) -> {dst}"
          + (" (and gt_joints.npy, points.npy: a folder for train-skeleton --supervise-gt)" if a.targets else ""))


if __name__ == "__main__":
    main()
