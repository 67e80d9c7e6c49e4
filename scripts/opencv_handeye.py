#!/usr/bin/env python3
"""OpenCV's calibrateHandEye on eye-to-hand samples, for cross-checks.

Reads JSON on stdin: {"samples": [{"base_from_gripper": 4x4, "camera_from_tag": 4x4}, ...]}
and prints {"park"|"tsai"|"daniilidis": 4x4 base_from_camera} from OpenCV and
"tsai_numpy": Tsai & Lenz transcribed here from the paper (see below). Eye-to-hand
through OpenCV's eye-in-hand API: the inverse gripper poses (gripper from
base) go in as "gripper2base", the tag poses as "target2cam"; what comes
out as "cam2gripper" is then the camera in the base frame.
"""
import json
import sys

import cv2
import numpy as np

data = json.load(sys.stdin)
rg, tg, rc, tc = [], [], [], []
for s in data["samples"]:
    g = np.linalg.inv(np.array(s["base_from_gripper"], dtype=float))
    c = np.array(s["camera_from_tag"], dtype=float)
    rg.append(g[:3, :3]); tg.append(g[:3, 3].reshape(3, 1))
    rc.append(c[:3, :3]); tc.append(c[:3, 3].reshape(3, 1))


def skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def rodrigues_modified(r):
    """2 sin(θ/2) n of a rotation matrix, θ in [0, π] (the quaternion with w ≥ 0)."""
    rv, _ = cv2.Rodrigues(r)
    theta = np.linalg.norm(rv)
    if theta < 1e-15:
        return np.zeros(3)
    return 2.0 * np.sin(theta / 2.0) * (rv.ravel() / theta)


def tsai_lenz(gs, cs):
    """Tsai & Lenz (1989) transcribed from the paper in numpy, every pair i < j,
    for the same eye-to-hand motions A = G_j G_i^-1, B = C_j C_i^-1."""
    a_rows, b_rows, motions = [], [], []
    for i in range(len(gs)):
        for j in range(i + 1, len(gs)):
            a = gs[j] @ np.linalg.inv(gs[i])
            b = cs[j] @ np.linalg.inv(cs[i])
            pa, pb = rodrigues_modified(a[:3, :3]), rodrigues_modified(b[:3, :3])
            a_rows.append(skew(pa + pb))
            b_rows.append(pb - pa)
            motions.append((a, b))
    pp = np.linalg.lstsq(np.vstack(a_rows), np.concatenate(b_rows), rcond=None)[0]
    px = 2.0 * pp / np.sqrt(1.0 + pp @ pp)
    n2 = px @ px
    r = (1.0 - n2 / 2.0) * np.eye(3) + 0.5 * (np.outer(px, px) + np.sqrt(4.0 - n2) * skew(px))
    lhs = np.vstack([a[:3, :3] - np.eye(3) for a, _ in motions])
    rhs = np.concatenate([r @ b[:3, 3] - a[:3, 3] for a, b in motions])
    t = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = t
    return m


out = {}
for name, method in [("park", cv2.CALIB_HAND_EYE_PARK), ("tsai", cv2.CALIB_HAND_EYE_TSAI),
                     ("daniilidis", cv2.CALIB_HAND_EYE_DANIILIDIS)]:
    r, t = cv2.calibrateHandEye(rg, tg, rc, tc, method=method)
    m = np.eye(4); m[:3, :3] = r; m[:3, 3] = t.ravel()
    out[name] = m.tolist()
out["tsai_numpy"] = tsai_lenz(
    [np.array(s["base_from_gripper"], dtype=float) for s in data["samples"]],
    [np.array(s["camera_from_tag"], dtype=float) for s in data["samples"]],
).tolist()
json.dump(out, sys.stdout)
