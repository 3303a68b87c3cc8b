#!/usr/bin/env python3
"""tools/keypoint_jumps.py: do the keypoints of `marionette skeleton` jump where the detector's windows meet?

usage: tools/keypoint_jumps.py PRED GT [--window 10]

PRED is an output folder of `marionette skeleton` (keypoints.npy, (T, K, 4)); GT a folder with gt_joints.npy
(T, J, 3), as written by `marionette synth`. For each step t -> t+1 it splits the frames into those where a
new window of the tiling starts at t+1 (t+1 a multiple of --window) and the others, and prints for both:
the mean keypoint displacement (input units), the mean ground-truth joint displacement, and how often a
joint's nearest keypoint changes (keypoints with intensity < 0.2 excluded, as in the SC-score). A body moves
the same at both kinds of step, so a larger keypoint step at the boundaries is the windows, not the motion.
numpy only (run it with a python3 that has numpy, e.g. /usr/bin/python3 on Debian).
"""
import argparse
import sys

import numpy as np

from pred_gt import load_pred_gt, nearest_keypoints


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("pred")
    ap.add_argument("gt")
    ap.add_argument("--window", type=int, default=10, help="frames per detector window (default 10)")
    a = ap.parse_args()
    kp, gt = load_pred_gt(a.pred, a.gt, "keypoint_jumps")
    if kp.shape[0] <= a.window:
        sys.exit(f"keypoint_jumps: {kp.shape[0]} frames: no window boundary with --window {a.window}")
    nearest = nearest_keypoints(kp, gt)  # (T, J)
    changed = nearest[1:] != nearest[:-1]
    kstep = np.linalg.norm(kp[1:, :, :3] - kp[:-1, :, :3], axis=-1).mean(-1)
    gstep = np.linalg.norm(gt[1:] - gt[:-1], axis=-1).mean(-1)
    t = np.arange(kp.shape[0] - 1)
    boundary = (t + 1) % a.window == 0
    print("step kind        steps  keypoint step  GT joint step  nearest keypoint changes")
    for name, m in (("window boundary", boundary), ("inside a window", ~boundary)):
        print(f"{name:<16} {m.sum():5d}  {kstep[m].mean():13.4f}  {gstep[m].mean():13.4f}  {changed[m].mean():24.3f}")


if __name__ == "__main__":
    main()
