#!/usr/bin/env python3
"""Peer figures for `cargo bench --bench erp_cubemap`: ERP -> six cube faces.

OpenCV `cv2.remap` with maps computed once, outside the timed loop (as
omnisplat's `CubemapMap` is), both as float maps (CV_32FC1) and as the
fixed-point maps `cv2.convertMaps` makes (CV_16SC2 + CV_16UC1), bilinear, on
an RGBA uint8 panorama (the same bytes per pixel as omnisplat's packed RGBA);
and py360convert's `e2c` if it is installed (it rebuilds its maps on every
call, so its figure includes them).

    python3 benches/peers/cubemap_peers.py [--width 7680] [--repeats 5]

Prints one line per peer: `PEER <name>: <MPix/s> MPix/s (<s> s per frame)`,
output megapixels (6 x face²) per second, median of the repeats.
Requires numpy and opencv-python-headless (py360convert optional); installs nothing.
"""

import argparse
import statistics
import time

import cv2
import numpy as np

# Panorama frame: x right, y down, z forward. Each face's rotation maps its
# camera axes (x right, y down, z forward) into the panorama frame.
FACE_ROTATIONS = {
    "F": np.eye(3),
    "R": np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], float),
    "B": np.array([[-1, 0, 0], [0, 1, 0], [0, 0, -1]], float),
    "L": np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], float),
    "U": np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float),
    "D": np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float),
}


def face_maps(erp_width, erp_height, size, rotation):
    """Float ERP coordinates (u, v) sampled by every pixel of one 90° face."""
    f = c = size / 2.0
    j, i = np.mgrid[0:size, 0:size].astype(np.float64)
    rays = np.stack([(i + 0.5 - c) / f, (j + 0.5 - c) / f, np.ones_like(i)], axis=-1)
    d = rays @ rotation.T
    lon = np.arctan2(d[..., 0], d[..., 2])
    lat = np.arctan2(-d[..., 1], np.hypot(d[..., 0], d[..., 2]))
    u = (lon / (2 * np.pi) + 0.5) * erp_width - 0.5
    v = (0.5 - lat / np.pi) * erp_height - 0.5
    return u.astype(np.float32), v.astype(np.float32)


def timed(run, repeats):
    """Median seconds of `repeats` calls of `run`, after one warm-up call."""
    run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def report(name, seconds, megapixels):
    print(f"PEER {name}: {megapixels / seconds:.1f} MPix/s ({seconds:.3f} s per frame)", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=7680)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    width, height, size = args.width, args.width // 2, args.width // 4
    megapixels = 6 * size * size / 1e6

    rng = np.random.default_rng(1)
    erp = rng.integers(0, 256, (height, width, 4), dtype=np.uint8)
    erp = cv2.GaussianBlur(erp, (0, 0), 3)  # smooth content, like the Rust bench

    float_maps = [face_maps(width, height, size, r) for r in FACE_ROTATIONS.values()]
    fixed_maps = [cv2.convertMaps(mx, my, cv2.CV_16SC2) for mx, my in float_maps]

    def remap_all(maps):
        return [cv2.remap(erp, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP) for m1, m2 in maps]

    threads = cv2.getNumThreads()
    report(f"cv2.remap bilinear, float maps [{threads} threads]", timed(lambda: remap_all(float_maps), args.repeats), megapixels)
    report(f"cv2.remap bilinear, convertMaps fixed-point maps [{threads} threads]", timed(lambda: remap_all(fixed_maps), args.repeats), megapixels)

    try:
        import py360convert
    except ImportError:
        print("SKIPPED: peer py360convert (pip install py360convert)", flush=True)
        return
    rgb = np.ascontiguousarray(erp[..., :3])
    report("py360convert.e2c bilinear, maps rebuilt per call", timed(
        lambda: py360convert.e2c(rgb, face_w=size, mode="bilinear", cube_format="list"), 1), megapixels)


if __name__ == "__main__":
    main()
