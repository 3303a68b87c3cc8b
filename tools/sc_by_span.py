#!/usr/bin/env python3
"""tools/sc_by_span.py: is the SC-score lost within a few frames, or across the sequence's poses?

usage: tools/sc_by_span.py PRED GT [--spans 10,20]

PRED is an output folder of `marionette skeleton` (keypoints.npy, (T, K, 4)); GT a folder with gt_joints.npy
(T, J, 3), as written by `marionette synth` or `marionette import`. Prints the SC-score of the whole sequence
(spec 7, as `marionette eval`: keypoints with intensity < 0.2 excluded) and, for each span length S, the mean
of the SC-scores computed on the disjoint S-frame spans 0..S-1, S..2S-1, ... (a last partial span left out).
A span's score counts only the changes of a joint's nearest keypoint inside it, so whole < per-span means
that the keypoints keep their parts for a few frames and drift to others as the pose changes; a per-span
score under 1 is a change inside a span (jitter, or two keypoints' distances to a joint crossing; smoothing the
keypoints over time tells the two apart, docs/QUALITY.md). The per-joint whole-sequence shares follow.
numpy only (run it with a python3 that has numpy, e.g. /usr/bin/python3 on Debian).
"""
import argparse
import sys

import numpy as np

from pred_gt import load_pred_gt, nearest_keypoints


def joint_shares(nearest, k):
    """Per joint, the share of frames of (frames, J) nearest-keypoint indices in which its most frequent one is nearest."""
    return [np.bincount(nearest[:, j], minlength=k).max() / len(nearest) for j in range(nearest.shape[1])]


def sc_score(nearest, k):
    """Spec 7's SC: the mean of joint_shares."""
    return float(np.mean(joint_shares(nearest, k)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("pred")
    ap.add_argument("gt")
    ap.add_argument("--spans", default="10,20", help="comma-separated span lengths in frames (default 10,20)")
    a = ap.parse_args()
    try:
        spans = [int(s) for s in a.spans.split(",")]
    except ValueError:
        sys.exit(f"sc_by_span: --spans {a.spans}: not a comma-separated list of integers")
    if any(s < 1 for s in spans):
        sys.exit(f"sc_by_span: --spans {a.spans}: every span must be >= 1 frame")
    kp, gt = load_pred_gt(a.pred, a.gt, "sc_by_span")
    frames, k = kp.shape[0], kp.shape[1]
    nearest = nearest_keypoints(kp, gt)  # (T, J)
    print(f"frames {frames}, joints {gt.shape[1]}, keypoints {k}")
    print(f"SC, whole sequence      {sc_score(nearest, k):.3f}")
    for s in spans:
        starts = range(0, frames - s + 1, s)
        if not starts:
            print(f"SC, mean over {s:3d}-frame spans: (the sequence is shorter than a span)")
            continue
        per = [sc_score(nearest[b:b + s], k) for b in starts]
        print(f"SC, mean over {s:3d}-frame spans ({len(per)})  {np.mean(per):.3f}")
    print("per joint, whole sequence", " ".join(f"{x:.2f}" for x in joint_shares(nearest, k)))


if __name__ == "__main__":
    main()
