#!/usr/bin/env python3
"""Turn a pleura-capture/1 folder into librealsense recordings, one per camera.

Each camera becomes a pyrealsense2 `software_device` that looks like a D415
(name, a 12-digit serial, firmware, USB 3.2, product line D400) with a depth
sensor (Z16, the capture's depth intrinsics and depth units) and a colour
sensor (RGB8, the colour intrinsics and distortion), the capture's
depth-to-colour extrinsic registered between the two streams; librealsense's
own `recorder` writes what the sensors stream to a ROS1 .bag (the format
librealsense 2.56 records and every later release still plays).

Frames are streamed at --fps in real time (the recorder stamps arrival
times), --frames of them, each carrying frame numbers and hardware-clock
timestamps. With --noise-every K, frame i adds 50 mm to the depth pixels
where (7x + 13y) mod K == i mod K: each pixel is wrong in exactly one frame
of every K consecutive ones, so a temporal median over 3 or more distinct
frames restores the capture exactly and a single frame does not.

Usage: make_recordings.py CAPTURE_DIR OUT_DIR [--frames N] [--fps F]
       [--noise-every K] [--serials S1,S2,...]
Writes OUT_DIR/<camera>.bag, OUT_DIR/recordings.json and, when the capture
has one, a copy of its keypoints.json (the keypoints belong to the images).
Needs the venv of scripts/setup_realsense.sh (pyrealsense2, numpy, pillow).
"""
import argparse
import json
import os
import shutil
import sys
import time

import numpy as np
import pyrealsense2 as rs
from PIL import Image

MODELS = {
    "none": rs.distortion.none,
    "brown_conrady": rs.distortion.brown_conrady,
    "inverse_brown_conrady": rs.distortion.inverse_brown_conrady,
}


def intrinsics(m):
    i = rs.intrinsics()
    i.width, i.height = m["width"], m["height"]
    i.fx, i.fy, i.ppx, i.ppy = m["fx"], m["fy"], m["cx"], m["cy"]
    i.model = MODELS[m["model"]]
    i.coeffs = [float(c) for c in m["coeffs"]]
    return i


def stream(kind, fmt, bpp, uid, m, fps):
    s = rs.video_stream()
    s.type, s.fmt, s.bpp, s.index, s.uid = kind, fmt, bpp, 0, uid
    s.width, s.height, s.fps = m["width"], m["height"], fps
    s.intrinsics = intrinsics(m)
    return s


def record(cap_dir, cam, serial, path, frames, fps, noise_every):
    color = np.asarray(Image.open(os.path.join(cap_dir, cam["color"])).convert("RGB"), dtype=np.uint8)
    depth_img = Image.open(os.path.join(cap_dir, cam["depth"]))
    depth = np.asarray(depth_img, dtype=np.uint16)
    if depth.ndim != 2:
        sys.exit(f"{cam['depth']}: not a single-channel 16-bit depth image")
    ci, di = cam["color_intrinsics"], cam["depth_intrinsics"]
    assert color.shape == (ci["height"], ci["width"], 3), (cam["color"], color.shape)
    assert depth.shape == (di["height"], di["width"]), (cam["depth"], depth.shape)

    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, "Intel RealSense D415")
    dev.register_info(rs.camera_info.serial_number, serial)
    dev.register_info(rs.camera_info.firmware_version, "5.16.0.1")
    dev.register_info(rs.camera_info.usb_type_descriptor, "3.2")
    dev.register_info(rs.camera_info.product_line, "D400")
    dev.register_info(rs.camera_info.product_id, "0AD3")
    ds = dev.add_sensor("Stereo Module")
    cs = dev.add_sensor("RGB Camera")
    dp = ds.add_video_stream(stream(rs.stream.depth, rs.format.z16, 2, 0, di, fps), True)
    cp = cs.add_video_stream(stream(rs.stream.color, rs.format.rgb8, 3, 1, ci, fps), True)
    ds.add_read_only_option(rs.option.depth_units, float(cam["depth_scale_m"]))
    m = cam.get("color_from_depth")
    if m is not None:
        e = rs.extrinsics()
        # librealsense stores the rotation column-major.
        e.rotation = [float(m[r][c]) for c in range(3) for r in range(3)]
        e.translation = [float(m[r][3]) for r in range(3)]
        dp.register_extrinsics_to(cp, e)
    dev.create_matcher(rs.matchers.dlr_c)

    rec = rs.recorder(path, dev)
    ds.open(dp)
    cs.open(cp)
    q = rs.frame_queue(4)
    ds.start(q)
    cs.start(q)
    h, w = depth.shape
    yy, xx = np.mgrid[0:h, 0:w]
    phase = (7 * xx + 13 * yy) % noise_every if noise_every else None
    t0 = time.monotonic()
    for n in range(frames):
        d = depth
        if phase is not None:
            d = depth.copy()
            hit = (phase == n % noise_every) & (depth > 0)
            d[hit] = np.minimum(depth[hit].astype(np.uint32) + 50, 65535).astype(np.uint16)
        stamp = 1000.0 * n / fps
        df = rs.software_video_frame()
        df.pixels = np.ascontiguousarray(d).tobytes()
        df.stride, df.bpp = w * 2, 2
        df.timestamp, df.domain, df.frame_number = stamp, rs.timestamp_domain.hardware_clock, n
        df.depth_units = float(cam["depth_scale_m"])
        df.profile = dp.as_video_stream_profile()
        ds.on_video_frame(df)
        cf = rs.software_video_frame()
        cf.pixels = np.ascontiguousarray(color).tobytes()
        cf.stride, cf.bpp = ci["width"] * 3, 3
        cf.timestamp, cf.domain, cf.frame_number = stamp, rs.timestamp_domain.hardware_clock, n
        cf.profile = cp.as_video_stream_profile()
        cs.on_video_frame(cf)
        # Real time: the recorder stamps each frame when it arrives.
        left = t0 + (n + 1) / fps - time.monotonic()
        if left > 0:
            time.sleep(left)
    ds.stop()
    cs.stop()
    ds.close()
    cs.close()
    del rec  # closes the file


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("capture")
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--noise-every", type=int, default=0)
    ap.add_argument("--serials", default="")
    a = ap.parse_args()
    meta = json.load(open(os.path.join(a.capture, "capture.json")))
    if meta.get("format") != "pleura-capture/1":
        sys.exit(f"{a.capture}: not a pleura-capture/1 folder")
    cams = meta["cameras"]
    serials = [s for s in a.serials.split(",") if s] or [
        c.get("serial") or f"8216220{i:05d}" for i, c in enumerate(cams)
    ]
    if len(serials) != len(cams):
        sys.exit(f"--serials names {len(serials)} cameras, the capture has {len(cams)}")
    os.makedirs(a.out, exist_ok=True)
    out = []
    for cam, serial in zip(cams, serials):
        path = os.path.join(a.out, f"{cam['name']}.bag")
        if os.path.exists(path):
            os.remove(path)
        record(a.capture, cam, serial, path, a.frames, a.fps, a.noise_every)
        out.append({"name": cam["name"], "serial": serial, "file": os.path.basename(path)})
    # The keypoints belong to the images: keep them beside the recordings
    # (the daemon's `keypoints = "file"` reads them for playback cameras).
    kp = os.path.join(a.capture, "keypoints.json")
    if os.path.exists(kp):
        shutil.copyfile(kp, os.path.join(a.out, "keypoints.json"))
    with open(os.path.join(a.out, "recordings.json"), "w") as f:
        json.dump({"capture": os.path.abspath(a.capture), "frames": a.frames, "fps": a.fps,
                   "noise_every": a.noise_every, "cameras": out}, f, indent=2)
        f.write("\n")
    print(f"make_recordings: {len(out)} recordings of {a.frames} frames in {a.out}")


if __name__ == "__main__":
    main()
