#!/usr/bin/env python3
"""Open3D's cloud for a pleura-capture/1 folder, as the reference builds it
(paper mode): ScalableTSDFVolume (1/512 m voxels, sdf_trunc 0.04 m) of every
depth view, posed by its base_from_color with the depth intrinsics, depth
truncated at DEPTH_TRUNC (default 4 m); extract_point_cloud;
voxel_down_sample(0.01). Prints the raw and down-sampled counts as JSON and,
with OUT, saves the raw points (numpy .npy, float64, N x 3).

With --downsampled FILE, also writes the down-sampled points as raw
little-endian float64 (x, y, z per point): what tests/reference_fidelity.rs
compares paper mode's cloud with, point by point.

Set up with scripts/setup_open3d.sh (0.19 is the reference's; PyPI's
open3d-cpu 0.20 wheel fuses nothing here).
Usage: open3d_cloud.py CAPTURE_DIR [OUT.npy] [DEPTH_TRUNC] [--downsampled FILE]
Compare with `pleura localize CAPTURE_DIR --mode paper --json` (surface:
raw_points, points); docs/benchmarks.md has the comparison.
"""
import json
import sys

import numpy as np
import open3d as o3d

args = sys.argv[1:]
down_out = None
if "--downsampled" in args:
    i = args.index("--downsampled")
    down_out = args[i + 1]
    del args[i:i + 2]
d = args[0]
out = args[1] if len(args) > 1 and args[1] != "-" else None
trunc = float(args[2]) if len(args) > 2 else 4.0
meta = json.load(open(f"{d}/capture.json"))
vol = o3d.pipelines.integration.ScalableTSDFVolume(
    voxel_length=1.0 / 512, sdf_trunc=0.04,
    color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
for c in meta["cameras"]:
    k = c["depth_intrinsics"]
    depth = np.asarray(o3d.io.read_image(f"{d}/{c['depth']}")).astype(np.uint16)
    color = np.asarray(o3d.io.read_image(f"{d}/{c['color']}"))
    if color.ndim == 2:
        color = np.stack([color] * 3, -1)
    if color.shape[:2] != depth.shape:
        color = np.zeros(depth.shape + (3,), np.uint8)
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(color)), o3d.geometry.Image(depth),
        depth_scale=1.0 / c["depth_scale_m"], depth_trunc=trunc,
        convert_rgb_to_intensity=False)
    intr = o3d.camera.PinholeCameraIntrinsic(
        k["width"], k["height"], k["fx"], k["fy"], k["cx"], k["cy"])
    vol.integrate(rgbd, intr, np.linalg.inv(np.array(c["base_from_color"], dtype=float)))
pc = vol.extract_point_cloud()
raw = np.asarray(pc.points)
if out:
    np.save(out, raw)
down = np.asarray(pc.voxel_down_sample(0.01).points)
if down_out:
    down.astype("<f8").tofile(down_out)
print(json.dumps({"raw_points": len(raw), "points": len(down)}))
