#!/bin/bash
# What single-view placement costs and gains (issue 17): in every capture of
# a synthetic set, write keypoint sets with one view's joints forced out
# (confidence 0, so that they are usable in the other view only), then run
# `pleura eval` (default mode, leave-one-out) on each beside the untouched
# set. The forced-out sets are written as `keypoints-<name>.json` beside
# each capture's `keypoints.json`; nothing else in the set changes.
#   scripts/single_view_eval.sh SET [PLEURA]
# e.g. target/release/pleura synth --subjects 30 --seed 1 --out /tmp/dev
#      scripts/single_view_eval.sh /tmp/dev
set -euo pipefail
SET=${1:?synthetic set}; P=${2:-target/release/pleura}
python3 - "$SET" <<'PY'
import json, os, sys
root = sys.argv[1]
variants = {
    "cam1-hips-out": ("cam1", [11, 12]),
    "cam0-hips-out": ("cam0", [11, 12]),
    "cam1-shoulders-out": ("cam1", [5, 6]),
    "cam1-out": ("cam1", [5, 6, 11, 12]),
}
n = 0
for d in sorted(os.listdir(root)):
    src = os.path.join(root, d, "keypoints.json")
    if not os.path.isfile(src):
        continue
    base = json.load(open(src))
    for name, (view, joints) in variants.items():
        k = json.loads(json.dumps(base))
        for j in joints:
            k["views"][view][j][2] = 0.0
        k["model"] = f'{base.get("model", "")}; {view} joints {joints} forced out'
        json.dump(k, open(os.path.join(root, d, f"keypoints-{name}.json"), "w"), indent=1)
    n += 1
print(f"{n} captures: forced-out keypoint sets written")
PY
"$P" eval "$SET" --mode default --out "$SET/eval-sv-both" 2>&1 | sed -n "/^target/,/^all/p" | head -9
for v in cam1-hips-out cam0-hips-out cam1-shoulders-out cam1-out; do
  echo "== $v"
  "$P" eval "$SET" --mode default --keypoints "$v" --out "$SET/eval-sv-$v" 2>&1 | sed -n "/^target/,/^all/p" | head -9
done
