#!/usr/bin/env python3
"""OpenCV's calibrateHandEye on eye-to-hand samples, for cross-checks.

Reads JSON on stdin: {"samples": [{"base_from_gripper": 4x4, "camera_from_tag": 4x4}, ...]}
and prints {"park"|"tsai"|"daniilidis": 4x4 base_from_camera}. Eye-to-hand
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
out = {}
for name, method in [("park", cv2.CALIB_HAND_EYE_PARK), ("tsai", cv2.CALIB_HAND_EYE_TSAI),
                     ("daniilidis", cv2.CALIB_HAND_EYE_DANIILIDIS)]:
    r, t = cv2.calibrateHandEye(rg, tg, rc, tc, method=method)
    m = np.eye(4); m[:3, :3] = r; m[:3, 3] = t.ravel()
    out[name] = m.tolist()
json.dump(out, sys.stdout)
