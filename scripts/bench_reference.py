#!/usr/bin/env python3
"""Whole-process `pleura localize` against the Open3D reference, measured in
the same run (issue 15's goals: default mode ≥ 100×, paper mode ≥ 10×).

Each round runs the reference once (`scripts/open3d_cloud.py`: Python,
Open3D 0.19's ScalableTSDFVolume of both views, extraction and the 1 cm
down-sampling; the part of the reference pipeline pleura's fusion
replaces), then `--default` whole processes of `pleura localize` in default
mode and `--paper` in paper mode, every one timed from its start to its
exit (reading and decoding the capture included) and its peak RSS taken
from `wait4`. Prints medians, the ratios against the live reference and
against the issue's stored 3.5 s, and each command's peak RSS.

Without the Open3D environment (a developer's ~400 MB venv, see
`scripts/open3d_cloud.py`) only pleura is timed and the ratio is against
the stored figure.

  scripts/bench_reference.py [CAPTURE] [--rounds 4] [--default 8] [--paper 2]
      [--pleura target/release/pleura] [--python PYTHON]
"""
import argparse
import os
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
STORED_REFERENCE_S = 3.5


def run(cmd):
    """Wall time (ms) and peak RSS (MiB) of one whole process."""
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = (time.perf_counter() - start) * 1e3
    proc.returncode = os.waitstatus_to_exitcode(status)
    # localize exits 3 when a target is refused: still a full run.
    if proc.returncode not in (0, 3):
        sys.exit(f"{' '.join(cmd)} exited {proc.returncode}")
    return wall, usage.ru_maxrss / 1024


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("capture", nargs="?",
                    default=os.path.join(HERE, "..", "..", "shared", "fixtures", "atp-vitpose-01"))
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--default", type=int, default=8)
    ap.add_argument("--paper", type=int, default=2)
    ap.add_argument("--pleura", default=os.path.join(HERE, "..", "target", "release", "pleura"))
    ap.add_argument("--python",
                    default=os.path.expanduser("~/.cache/pleura/o3d19-venv/bin/python"))
    a = ap.parse_args()
    have_ref = os.path.exists(a.python)
    ref, dflt, paper = [], [], []
    for _ in range(a.rounds):
        if have_ref:
            ref.append(run([a.python, os.path.join(HERE, "open3d_cloud.py"), a.capture]))
        dflt += [run([a.pleura, "localize", a.capture]) for _ in range(a.default)]
        paper += [run([a.pleura, "localize", "--mode", "paper", a.capture])
                  for _ in range(a.paper)]
    med = lambda xs: statistics.median(x[0] for x in xs)
    rss = lambda xs: max(x[1] for x in xs)
    print(f"capture {a.capture}")
    if have_ref:
        r = med(ref)
        print(f"open3d reference  median {r:8.0f} ms  ({len(ref)} runs, "
              f"{min(x[0] for x in ref):.0f}-{max(x[0] for x in ref):.0f}), peak RSS {rss(ref):.0f} MiB")
    else:
        print(f"open3d reference  not installed ({a.python}): ratios against the stored "
              f"{STORED_REFERENCE_S} s only")
    for name, xs, goal in (("default", dflt, 100), ("paper", paper, 10)):
        m = med(xs)
        line = (f"pleura {name:<8}  median {m:8.1f} ms  ({len(xs)} runs, min {min(x[0] for x in xs):.1f}), "
                f"peak RSS {rss(xs):.0f} MiB; x{STORED_REFERENCE_S * 1e3 / m:.0f} the stored "
                f"{STORED_REFERENCE_S} s")
        if have_ref:
            line += f", x{med(ref) / m:.0f} the live reference"
        print(line + f" (goal x{goal})")


if __name__ == "__main__":
    main()
