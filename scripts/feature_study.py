#!/usr/bin/env python3
"""What could a model past two ratios gain? A study on synthetic truth.

For each capture of a `pleura synth` set, each target is written in the
frame of its side's shoulder -> hip segment from the *exact* joint centres
in truth.json (planar: a along the segment, b across it towards the
midline, both over the segment's length L). The two-ratio model is a
constant (a, b) per protocol point (mirrors pooled); a model past it makes
(a, b) a ridge-regularised linear function of features. Every model is
scored by leave-one-subject-out planar error (mm) and success within 25 mm.

Features: what the cell's keypoints measure (L, shoulder and hip widths
over L), and -- as an upper bound for what the fused surface could add --
body measurements read from the generator's record (chest breadth and
depth over L, sex, BMI), which no camera measures this exactly.

Usage: scripts/feature_study.py SET [SET ...]   (numpy: the set-up's cv-venv)
Prints one row per protocol point and feature set.
"""
import json
import math
import os
import sys

import numpy as np


def rows_of(root):
    out = []
    for case in sorted(os.listdir(root)):
        p = os.path.join(root, case, "truth.json")
        if not os.path.exists(p):
            continue
        t = json.load(open(p))
        kp = {k: np.array(v) for k, v in t["keypoints_in_base"].items()}
        s = t["subject"]["subject"]
        for name, tg in t["targets"].items():
            side, other = ("left", "right") if name.endswith("L") else ("right", "left")
            p1, p2 = kp[f"{side}_shoulder"][:2], kp[f"{side}_hip"][:2]
            d = p2 - p1
            length = np.linalg.norm(d)
            u = d / length
            v = np.array([-u[1], u[0]])
            if np.dot(kp[f"{other}_shoulder"][:2] - p1, v) < 0:
                v = -v
            tp = np.array(tg["position_in_base"][:2])
            f = {
                "1": 1.0,
                "L": length,
                "shoulder_w": np.linalg.norm(kp["left_shoulder"][:2] - kp["right_shoulder"][:2]) / length,
                "hip_w": np.linalg.norm(kp["left_hip"][:2] - kp["right_hip"][:2]) / length,
                "chest_breadth*": s["chest_breadth_m"] / length,
                "chest_depth*": s["chest_depth_m"] / length,
                "female*": 1.0 if s["sex"] == "female" else 0.0,
                "bmi*": s["bmi"] / 25.0,
            }
            out.append((f'{root}:{s["id"]}', name.rstrip("L"), np.dot(tp - p1, u) / length,
                        np.dot(tp - p1, v) / length, length, f))
    return out


def loo(rows, group, feats, lam):
    r = [x for x in rows if x[1] == group]
    errs = []
    for held in sorted({x[0] for x in r}):
        tr = [x for x in r if x[0] != held]
        te = [x for x in r if x[0] == held]
        X = np.array([[x[5][k] for k in feats] for x in tr])
        mu, sd = X.mean(0), X.std(0)
        one = np.array([k == "1" for k in feats])
        mu[one], sd[one] = 0.0, 1.0
        sd[sd == 0] = 1.0
        Xs = (X - mu) / sd
        reg = np.eye(len(feats)) * lam * len(tr)
        reg[one, one] = 0.0
        A = Xs.T @ Xs + reg
        wa = np.linalg.solve(A, Xs.T @ np.array([x[2] for x in tr]))
        wb = np.linalg.solve(A, Xs.T @ np.array([x[3] for x in tr]))
        for x in te:
            z = (np.array([x[5][k] for k in feats]) - mu) / sd
            errs.append(x[4] * math.hypot(z @ wa - x[2], z @ wb - x[3]) * 1e3)
    e = np.array(errs)
    return e.mean(), (e <= 25.0).mean(), len(e)


def main():
    rows = [r for root in sys.argv[1:] for r in rows_of(root)]
    sets = [
        ["1"],
        ["1", "L"],
        ["1", "L", "shoulder_w", "hip_w"],
        ["1", "L", "shoulder_w", "hip_w", "chest_breadth*", "chest_depth*"],
        ["1", "L", "shoulder_w", "hip_w", "chest_breadth*", "chest_depth*", "female*", "bmi*"],
    ]
    print("planar leave-one-subject-out error, exact joints (* = read from the generator, an upper bound)")
    for g in ["T1", "T2", "T4"]:
        for fs in sets:
            for lam in [1e-3, 1e-1]:
                m, s25, n = loo(rows, g, fs, lam)
                print(f"{g:3} λ={lam:<5} {'+'.join(fs):62} {m:6.2f} mm  ≤25 mm {s25 * 100:5.1f} %  (n={n})")


if __name__ == "__main__":
    main()
