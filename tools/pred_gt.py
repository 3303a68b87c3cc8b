"""tools/pred_gt.py: what the quality scripts share: a skeleton output and its ground truth, read and checked,
and each joint's nearest keypoint per frame as spec 7's SC-score takes it. numpy only."""
import os
import sys

import numpy as np


def load_pred_gt(pred, gt, who):
    """keypoints.npy (T, K, 4) of a `marionette skeleton` folder and gt_joints.npy (T, J, 3) of a synth or import
    folder; exits with a message naming `who` and the file when either is missing or their shapes disagree."""
    kp_path, gt_path = os.path.join(pred, "keypoints.npy"), os.path.join(gt, "gt_joints.npy")
    for p in (kp_path, gt_path):
        if not os.path.isfile(p):
            sys.exit(f"{who}: {p}: no such file")
    kp, joints = np.load(kp_path), np.load(gt_path)
    if kp.ndim != 3 or kp.shape[2] != 4 or joints.ndim != 3 or joints.shape[2] != 3 or kp.shape[0] != joints.shape[0]:
        sys.exit(f"{who}: {kp_path} {kp.shape} and {gt_path} {joints.shape} must be (T, K, 4) and (T, J, 3)")
    return kp, joints


def nearest_keypoints(kp, joints):
    """(T, J): the index of each joint's nearest keypoint per frame, keypoints with intensity < 0.2 excluded (moved
    to 1e4, as the authors' metric)."""
    xyz = kp[..., :3].astype(np.float64).copy()
    xyz[kp[..., 3] < 0.2] = 1e4
    return ((joints[:, :, None, :] - xyz[:, None, :, :]) ** 2).sum(-1).argmin(-1)
