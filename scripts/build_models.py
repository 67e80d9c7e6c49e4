#!/usr/bin/env python3
"""Build pleura's ONNX models from registry packages, offline afterwards.

Run by scripts/setup_models.sh inside the converter venv (pinned tf2onnx,
tensorflow-cpu, onnx) as
  build_models.py OUT MEDIAPIPE_WHEEL NPM_TGZ ONNXRUNTIME_LIB ONNXRUNTIME_VERSION
Writes into the model directory OUT:

  blazepose_full.onnx           MediaPipe pose_landmark_full (PyPI mediapipe)
  blazepose_heavy.onnx          pose_landmark_heavy (npm @mediapipe/pose)
  test/dots_heatmap.onnx        test graph: heatmaps that peak on coloured dots
  test/nan_heatmap.onnx         test graph: a heatmap model that outputs NaN
  manifest.json                 what was built, from what, with SHA-256s

Nothing here is downloaded by Python: the shell script fetches the mediapipe
wheel and the npm tarball with pip/npm, this script only reads them.
"""

import hashlib
import json
import os
import subprocess
import sys
import zipfile

import numpy as np


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def tf2onnx(src, dst):
    subprocess.run(
        [sys.executable, "-m", "tf2onnx.convert", "--tflite", src, "--output", dst, "--opset", "13"],
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


# --- test graphs (exact answers) -------------------------------------------

# Dot colours of the 17 joints in the test images, RGB in [0, 1]: on a
# sphere of radius 0.45 around mid-grey (so that a dot's blurred edge, a
# blend with the grey background, never looks like another colour), away
# from the grey axis (so that the black-to-grey edge of a crop that leaves
# the image does not either).
def dot_colours():
    golden = np.pi * (3.0 - np.sqrt(5.0))
    axis = np.ones(3) / np.sqrt(3.0)
    cols = []
    n = 40
    for k in range(n):
        z = 1.0 - 2.0 * (k + 0.5) / n
        r = np.sqrt(1.0 - z * z)
        d = np.array([r * np.cos(golden * k), r * np.sin(golden * k), z])
        if abs(d @ axis) < 0.55:
            cols.append(0.5 + 0.45 * d)
    return np.array(cols[:17], dtype=np.float32)


COCO_FLIP_PAIRS = [(1, 2), (3, 4), (5, 6), (7, 8), (9, 10), (11, 12), (13, 14), (15, 16)]


def dots_heatmap_graph(path, nan=False):
    """N×3×256×192 (ImageNet-normalised RGB) → N×17×64×48, a stand-in for a
    top-down heatmap model with an exact answer. The test image is grey
    with one Gaussian dot of colour c_k per joint k and a white "compass"
    dot right of the person's centre.

    Channel k is relu(τ − |rgb − c_k|²) (the dot's core), blurred by a
    26×26 Gaussian (σ = 4 input px) sampled every 4 px with the kernel
    centred on input pixel 4j + 1.5 (the heatmap convention pleura
    decodes with), + ε so that its log is finite: a symmetric peak at the
    dot's centre. Like a real model, it knows left from right: when the
    compass lies left of the input's centre line (the input is mirrored)
    the left/right channels swap, so the flip test can be checked exactly.
    With nan=True, ε is NaN (a broken model)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    mean = np.array([0.485, 0.456, 0.406], np.float32)
    std = np.array([0.229, 0.224, 0.225], np.float32)
    cols = dot_colours()
    tau = 0.02
    offs = np.arange(26, dtype=np.float32) - 12.5
    g1 = np.exp(-(offs**2) / (2 * 4.0**2))
    g2 = np.outer(g1, g1)
    g2 /= g2.sum()
    kernel = np.zeros((17, 1, 26, 26), np.float32)
    kernel[:, 0] = g2
    perm = list(range(17))
    for a, b in COCO_FLIP_PAIRS:
        perm[a], perm[b] = b, a
    ramp = (np.arange(192, dtype=np.float32) - 95.5).reshape(1, 1, 1, 192)
    inits = [
        numpy_helper.from_array(std.reshape(1, 3, 1, 1), "std"),
        numpy_helper.from_array(mean.reshape(1, 3, 1, 1), "mean"),
        numpy_helper.from_array(cols.reshape(1, 17, 3, 1, 1), "colours"),
        numpy_helper.from_array(np.ones((1, 1, 3, 1, 1), np.float32), "white"),
        numpy_helper.from_array(np.array([1], np.int64), "axis_1"),
        numpy_helper.from_array(np.array([2], np.int64), "axis_2"),
        numpy_helper.from_array(np.array([1, 2, 3], np.int64), "axes_123"),
        numpy_helper.from_array(np.array(tau, np.float32), "tau"),
        numpy_helper.from_array(kernel, "kernel"),
        numpy_helper.from_array(ramp, "ramp"),
        numpy_helper.from_array(np.array(0.0, np.float32), "zero"),
        numpy_helper.from_array(np.array(perm, np.int64), "perm"),
        numpy_helper.from_array(np.array(1e-6 if not nan else np.nan, np.float32), "eps"),
    ]
    nodes = [
        helper.make_node("Mul", ["input", "std"], ["a"]),
        helper.make_node("Add", ["a", "mean"], ["rgb"]),  # back to [0, 1]
        helper.make_node("Unsqueeze", ["rgb", "axis_1"], ["rgb5"]),  # N×1×3×H×W
        helper.make_node("Sub", ["rgb5", "colours"], ["d"]),  # N×17×3×H×W
        helper.make_node("Mul", ["d", "d"], ["d2"]),
        helper.make_node("ReduceSum", ["d2", "axis_2"], ["dist"], keepdims=0),  # N×17×H×W
        helper.make_node("Sub", ["tau", "dist"], ["t"]),
        helper.make_node("Relu", ["t"], ["resp"]),
        # 26 taps from 4j − 11 to 4j + 14 (pad 11): centred on 4j + 1.5.
        helper.make_node("Conv", ["resp", "kernel"], ["blur"], group=17, strides=[4, 4], pads=[11, 11, 11, 11]),
        helper.make_node("Add", ["blur", "eps"], ["hm"]),
        # The compass: white's response, its mass-weighted x about the centre.
        helper.make_node("Sub", ["rgb5", "white"], ["dw"]),
        helper.make_node("Mul", ["dw", "dw"], ["dw2"]),
        helper.make_node("ReduceSum", ["dw2", "axis_2"], ["distw"], keepdims=0),  # N×1×H×W
        helper.make_node("Sub", ["tau", "distw"], ["tw"]),
        helper.make_node("Relu", ["tw"], ["respw"]),
        helper.make_node("Mul", ["respw", "ramp"], ["moment"]),
        helper.make_node("ReduceSum", ["moment", "axes_123"], ["side"], keepdims=1),  # N×1×1×1
        helper.make_node("Less", ["side", "zero"], ["mirrored"]),
        helper.make_node("Gather", ["hm", "perm"], ["swapped"], axis=1),
        helper.make_node("Where", ["mirrored", "swapped", "hm"], ["heatmaps"]),
    ]
    graph = helper.make_graph(
        nodes,
        "dots_heatmap",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, ["N", 3, 256, 192])],
        [helper.make_tensor_value_info("heatmaps", TensorProto.FLOAT, ["N", 17, 64, 48])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)


def main():
    out = os.path.abspath(sys.argv[1])
    wheel = sys.argv[2]
    npm_tgz = sys.argv[3]
    runtime_lib = os.path.abspath(sys.argv[4])
    runtime_version = sys.argv[5]
    os.makedirs(os.path.join(out, "test"), exist_ok=True)
    work = os.path.join(out, "work")
    os.makedirs(work, exist_ok=True)
    built = {}

    with zipfile.ZipFile(wheel) as z:
        for name in ["pose_landmark/pose_landmark_full.tflite"]:
            with open(os.path.join(work, os.path.basename(name)), "wb") as f:
                f.write(z.read("mediapipe/modules/" + name))
    jobs = [
        (os.path.join(work, "pose_landmark_full.tflite"), "blazepose_full.onnx", "PyPI mediapipe==0.10.14 pose_landmark_full.tflite"),
    ]
    import tarfile

    with tarfile.open(npm_tgz) as t:
        src = t.extractfile("package/pose_landmark_heavy.tflite").read()
    with open(os.path.join(work, "pose_landmark_heavy.tflite"), "wb") as f:
        f.write(src)
    jobs.append((os.path.join(work, "pose_landmark_heavy.tflite"), "blazepose_heavy.onnx", "npm @mediapipe/pose@0.5.1675469404 pose_landmark_heavy.tflite"))
    for src, name, what in jobs:
        dst = os.path.join(out, name)
        tf2onnx(src, dst)
        built[name] = {"from": what, "sha256": sha256(dst)}
        print(f"build_models: {name} ({os.path.getsize(dst) // 1024} KiB) from {what}")

    for name, nan in [("test/dots_heatmap.onnx", False), ("test/nan_heatmap.onnx", True)]:
        dst = os.path.join(out, name)
        dots_heatmap_graph(dst, nan=nan)
        built[name] = {"from": "scripts/build_models.py", "sha256": sha256(dst)}
    with open(os.path.join(out, "test", "dot_colours.json"), "w") as f:
        json.dump(dot_colours().tolist(), f)

    manifest = {
        "format": "pleura-models/1",
        "onnxruntime_version": runtime_version,
        "onnxruntime_library": runtime_lib,
        "models": built,
    }
    with open(os.path.join(out, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2)
    print(f"build_models: onnxruntime {runtime_version} at {runtime_lib}")


if __name__ == "__main__":
    main()
