#!/usr/bin/env python3
"""Why a set of keypoints scores the SC it does (session 29; numpy only, not needed by the library or its tests).

    python3 tools/sc_diagnosis.py --pred OUT --gt DATA        # OUT/keypoints.npy, DATA/gt_joints.npy + gt_parents.json

Prints, against the ground truth of a synth or imported folder:
  * SC (spec 7, as `marionette eval`: the nearest keypoint of each joint in every frame, keypoints with intensity
    < 0.2 left out) and each joint's share;
  * for each keypoint, the bone (parent joint -> joint) it is nearest in most frames, in what share of the frames,
    and the range of its position t along that bone (0 at the parent, 1 at the joint) over those frames: a keypoint
    that stays on one part keeps t, one that slides along the body does not;
  * SC "rigidified": every keypoint put on its bone at its mean t in every frame, which is what the keypoints would
    score if each stayed where it is on average on its own part; the gap to SC is what their sliding costs;
  * per frame, how many joints are not on their most frequent keypoint (0-9, then a-f for 10-15+), to show when.

    python3 tools/sc_diagnosis.py --ideal --gt DATA                     # no keypoints: what placement costs

prints instead the SC of ideal keypoints, one on every bone at the same t in every frame (0.5: the bones'
midpoints), rigid and with their t jittered frame by frame (Gaussian, sigma 0.05 / 0.1 / 0.2 of the bone, clipped to
[0, 1], generator seed 0): how much a given amount of sliding costs keypoints placed there (session 31).
"""
import argparse
import json
import os
import sys

import numpy as np


def sc_per_joint(kp, gt):
    d = ((gt[:, :, None, :] - kp[:, None, :, :]) ** 2).sum(-1)
    nn = d.argmin(-1)  # (T, J)
    share = np.array([np.bincount(nn[:, j]).max() / len(nn) for j in range(gt.shape[1])])
    return share, nn


def on_bone(x, a, b):
    """Distance from x to the segment a-b and the position t in [0, 1] of the nearest point (arrays over frames)."""
    ab = b - a
    t = np.clip(((x - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-20), 0, 1)
    return np.linalg.norm(x - (a + t[..., None] * ab), axis=-1), t


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ideal", action="store_true", help="the SC of ideal keypoints on the bones instead (no --pred)")
    ap.add_argument("--pred", required=False, help="folder with keypoints.npy (T, K, 3 or 4), or the file itself")
    ap.add_argument("--gt", required=True, help="folder with gt_joints.npy (T, J, 3) and gt_parents.json")
    a = ap.parse_args()
    if a.ideal:
        return ideal(a.gt)
    if not a.pred:
        ap.error("--pred is required (or --ideal)")
    kp_path = a.pred if a.pred.endswith(".npy") else os.path.join(a.pred, "keypoints.npy")
    try:
        kp = np.load(kp_path).astype(np.float64)
    except (OSError, ValueError) as e:
        sys.exit("sc_diagnosis: %s" % e)
    gt, parents, names = load_gt(a.gt)
    if kp.ndim != 3 or kp.shape[2] < 3 or kp.shape[0] != gt.shape[0]:
        sys.exit("sc_diagnosis: %s %s and gt_joints.npy %s must be (T, K, 3|4) and (T, J, 3) of the same T"
                 % (kp_path, kp.shape, gt.shape))
    if kp.shape[2] >= 4:  # dim keypoints are left out of SC, as the authors' metric (spec 7)
        kp[kp[..., 3] < 0.2, :3] = 1e4
    kp = kp[..., :3]
    T, K = kp.shape[:2]
    share, nn = sc_per_joint(kp, gt)
    print("SC %.3f over %d frames, %d joints, %d keypoints" % (share.mean(), T, gt.shape[1], K))
    print("per joint: " + " ".join("%s %.2f" % (names[j], s) for j, s in enumerate(share)))
    bones = [(j, p) for j, p in enumerate(parents) if p >= 0]
    rigid = np.zeros_like(kp)
    print("keypoint: bone (its joint), share of frames, t along it over those frames")
    for k in range(K):
        dist, ts = zip(*[on_bone(kp[:, k], gt[:, p], gt[:, j]) for j, p in bones])
        dist, ts = np.array(dist), np.array(ts)
        near = dist.argmin(0)
        b = np.bincount(near, minlength=len(bones)).argmax()
        on = near == b
        j, p = bones[b]
        tm = ts[b][on].mean()
        rigid[:, k] = gt[:, p] + tm * (gt[:, j] - gt[:, p])
        print("  %2d: %-12s %.2f  t %.2f-%.2f (mean %.2f, sd %.2f)"
              % (k, names[j], on.mean(), ts[b][on].min(), ts[b][on].max(), tm, ts[b][on].std()))
    print("SC rigidified (each keypoint at its mean t on its bone in every frame): %.3f" % sc_per_joint(rigid, gt)[0].mean())
    mode = np.array([np.bincount(nn[:, j]).argmax() for j in range(gt.shape[1])])
    wrong = (nn != mode[None]).sum(1)
    print("joints off their keypoint, per frame: " + "".join("%x" % min(w, 15) for w in wrong))


def load_gt(gt_dir):
    """gt_joints.npy (T, J, 3) as float64, the J parents and the joints' names of a synth or imported folder."""
    try:
        gt = np.load(os.path.join(gt_dir, "gt_joints.npy")).astype(np.float64)
        meta = json.load(open(os.path.join(gt_dir, "gt_parents.json")))
    except (OSError, ValueError) as e:
        sys.exit("sc_diagnosis: %s" % e)
    parents = meta["parents"] if isinstance(meta, dict) else meta
    if gt.ndim != 3 or gt.shape[2] != 3 or gt.shape[1] != len(parents):
        sys.exit("sc_diagnosis: gt_joints.npy %s must be (T, J, 3) with J = %d parents" % (gt.shape, len(parents)))
    default = [str(j) for j in range(len(parents))]
    return gt, parents, meta.get("names", default) if isinstance(meta, dict) else default


def ideal(gt_dir):
    gt, parents, _ = load_gt(gt_dir)
    bones = [(j, p) for j, p in enumerate(parents) if p >= 0]
    jp, pp = np.array([j for j, _ in bones]), np.array([p for _, p in bones])
    rng = np.random.default_rng(0)
    sigmas = (0.05, 0.1, 0.2)
    print("ideal keypoints, one per bone (%d) at t (0 parent, 1 joint), %d frames: SC rigid, then with t jittered"
          % (len(bones), gt.shape[0]))
    print("t     rigid  " + "  ".join("sigma %.2f" % s for s in sigmas))
    for t in (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9):
        row = []
        for s in (0.0,) + sigmas:
            tt = np.clip(t + s * rng.standard_normal((gt.shape[0], len(bones))), 0, 1)[..., None]
            row.append(sc_per_joint(gt[:, pp] + tt * (gt[:, jp] - gt[:, pp]), gt)[0].mean())
        print("%.1f   %.3f  " % (t, row[0]) + "  ".join("     %.3f" % r for r in row[1:]))


if __name__ == "__main__":
    main()
