#!/usr/bin/env python3
"""tools/recon_by_position.py: where a stage-1 reconstruction fails, by the frame's position in its window.

Reads the recon.npy (L, 1, G, G, G) and voxels.npy (L, G, G, G) that `marionette skeleton` exports and, for each
position p = 1..T of a frame in its decoding window, prints the mean over the frames at that position of the columns
below. The windows are those of pipeline::detect_keypoints: consecutive T-frame windows, the last one aligned to the
sequence's end (overlapping the one before), each normalized on its own and decoded with its own first frame v_1
(spec 2.5); a frame in two windows holds the later window's volumes.
  voxels   reconstructed / GT occupied voxels (both thresholded at 0.5, as the Chamfer of `marionette eval`)
  chamfer  Chamfer x1e4 in the linspace frame (index i -> i / ((G-1)/2) - 1), the metric of `marionette eval`
  recall   share of GT voxels with a reconstructed voxel within one cell
  precis.  share of reconstructed voxels with a GT voxel within one cell
  gt_in_v1 share of GT voxels occupied in the window's first frame
  rec_in_v1 share of reconstructed voxels occupied in the window's first frame (1.0: the decoder only erases)
A diagnostic for docs/QUALITY.md (numpy only; brute-force nearest neighbours, a minute per folder at 64^3).
"""
import argparse
import sys

import numpy as np


def cells_to_points(mask, n):
    return np.argwhere(mask) / ((n - 1) / 2.0) - 1.0


def nearest_sq(a, b):
    """For every row of a, the squared distance to its nearest row of b."""
    d = np.full(len(a), np.inf)
    for i in range(0, len(b), 1024):
        d = np.minimum(d, ((a[:, None, :] - b[None, i:i + 1024, :]) ** 2).sum(-1).min(1))
    return d


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folders", nargs="+", help="`marionette skeleton` output folders (with recon.npy and voxels.npy)")
    ap.add_argument("--window", type=int, default=10, help="frames per decoding window T (default: 10)")
    args = ap.parse_args()
    if args.window < 1:
        sys.exit("recon_by_position.py: --window must be >= 1")
    names = ["voxels", "chamfer", "recall", "precis.", "gt_in_v1", "rec_in_v1"]
    for folder in args.folders:
        try:
            recon = np.load(folder + "/recon.npy")
            vox = np.load(folder + "/voxels.npy")
        except (OSError, ValueError) as e:
            sys.exit(f"recon_by_position.py: {folder}: {e}")
        if recon.size != vox.size or vox.ndim != 4:
            sys.exit(f"recon_by_position.py: {folder}: recon.npy {recon.shape} and voxels.npy {vox.shape} do not match "
                     "(expected (L, 1, G, G, G) and (L, G, G, G))")
        recon = recon.reshape(vox.shape) >= 0.5
        gt = vox >= 0.5
        n, T, L = vox.shape[-1], args.window, vox.shape[0]
        # the window (start) each frame was last written by, as detect_keypoints cuts them
        starts = list(range(0, L - T + 1, T))
        if not starts or starts[-1] + T < L:
            starts.append(max(0, L - T))
        start_of = {}
        for s0 in starts:
            for f in range(s0, min(s0 + T, L)):
                start_of[f] = s0
        one_cell = (1.0 / ((n - 1) / 2.0)) ** 2 + 1e-9
        sums = np.zeros((T, len(names)))
        counts = np.zeros(T)
        for f in range(L):
            p = f - start_of[f]
            a, b = cells_to_points(gt[f], n), cells_to_points(recon[f], n)
            if len(a) == 0 or len(b) == 0:
                continue  # Chamfer undefined (marionette eval skips such frames too)
            ab, ba = nearest_sq(a, b), nearest_sq(b, a)
            first = gt[f - p]
            sums[p] += [len(b) / len(a), (ab.mean() + ba.mean()) * 1e4, (ab <= one_cell).mean(), (ba <= one_cell).mean(),
                        (gt[f] & first).sum() / len(a), (recon[f] & first).sum() / len(b)]
            counts[p] += 1
        print(f"== {folder} (G = {n}, window {T})")
        print("position " + " ".join(f"{s:>9}" for s in names))
        for p in range(T):
            if counts[p]:
                row = sums[p] / counts[p]
                print(f"{p + 1:>8} " + " ".join(f"{x:9.2f}" if j != 1 else f"{x:9.1f}" for j, x in enumerate(row)))


if __name__ == "__main__":
    main()
