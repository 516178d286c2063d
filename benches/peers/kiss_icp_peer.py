#!/usr/bin/env python3
"""Peer figures for `cargo bench --bench odometry_long`: KISS-ICP on the same sweeps.

Runs KISS-ICP (`pip install kiss-icp`; its defaults: max range 100 m, 1 m
voxels, deskewing with per-point time) over the binary PCD sweeps of a
synthetic log (`pcd/*.pcd` with fields x y z intensity t, `LIDAR.csv`) and
scores its trajectory against `gt/rig_scans.tum` as the Rust bench scores
ours:

* ATE: RMSE and max of the position errors after the SE(3) alignment
  (Umeyama without scale) of the estimated positions onto the true ones;
* end drift: the final position error, both trajectories relative to their
  first pose (no alignment), over the true path length, in percent;
* sweeps/s: sweeps over the seconds spent in `register_frame` (reading the
  files is not timed, nor is it in ours).

KISS-ICP deskews each sweep to its last firing (the per-point times are
normalised to [0, 1] and the sweep is moved to 1), so its pose i is the
sensor at the time of sweep i's last point; the truth is interpolated there
(linearly between the sweep starts, extrapolated by the last interval after
the final one) rather than compared with the sweep's start, which at 6 m/s
would add a 0.6 m offset that no rigid alignment removes once the drive
turns.

    python3 benches/peers/kiss_icp_peer.py --log target/bench-odometry-long-240/log

Prints `PEER KISS-ICP <version> ...` lines. Installs nothing.
"""

import argparse
import glob
import os
import time

import numpy as np

PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 4): "<u4", ("I", 4): "<i4",
             ("U", 2): "<u2", ("I", 2): "<i2", ("U", 1): "u1", ("I", 1): "i1"}


def read_pcd(path):
    """(N x 3 float64 points, N float64 per-point times) of a binary or ascii PCD."""
    with open(path, "rb") as f:
        header = {}
        while True:
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: no DATA line")
            words = line.decode("ascii").split()
            if not words or words[0].startswith("#"):
                continue
            header[words[0]] = words[1:]
            if words[0] == "DATA":
                break
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        n = int(header["POINTS"][0])
        dtype = np.dtype([(name, PCD_TYPES[(t, s)], (c,)) if c > 1 else (name, PCD_TYPES[(t, s)])
                          for name, s, t, c in zip(fields, sizes, types, counts)])
        kind = header["DATA"][0]
        if kind == "binary":
            data = np.frombuffer(f.read(n * dtype.itemsize), dtype=dtype, count=n)
        elif kind == "ascii":
            data = np.loadtxt(f, dtype=dtype, ndmin=1)
        else:
            raise ValueError(f"{path}: DATA {kind} is not read by this script")
    points = np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float64)
    if "t" in fields:
        times = data["t"].astype(np.float64) * 1e-9
    elif "time" in fields:
        times = data["time"].astype(np.float64)
    else:
        times = np.zeros(n)
    keep = np.isfinite(points).all(axis=1)
    return points[keep], times[keep]


def read_times(path):
    """Integer ns per line of an `index,timestamp_ns` CSV (header optional)."""
    out = []
    for line in open(path):
        value = line.strip().split(",")[-1]
        if value.isdigit():
            out.append(int(value))
    return np.array(out, dtype=np.int64)


def read_tum_positions(path):
    """(times in integer ns, N x 3 positions, N x 4 quaternions x y z w) of a TUM file."""
    times, positions, quats = [], [], []
    for line in open(path):
        if line.startswith("#") or not line.strip():
            continue
        f = line.split()
        sec, _, frac = f[0].partition(".")
        times.append(int(sec) * 1_000_000_000 + int((frac + "000000000")[:9]))
        positions.append([float(v) for v in f[1:4]])
        quats.append([float(v) for v in f[4:8]])
    return np.array(times, dtype=np.int64), np.array(positions), np.array(quats)


def quat_to_matrix(q):
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def positions_at(times, gt_times, gt_positions):
    """Truth positions at `times`: linear between samples, extrapolated past the last."""
    out = np.empty((len(times), 3))
    for i, t in enumerate(times):
        k = np.searchsorted(gt_times, t, side="right") - 1
        k = min(max(k, 0), len(gt_times) - 2)
        s = (t - gt_times[k]) / (gt_times[k + 1] - gt_times[k])
        out[i] = gt_positions[k] + s * (gt_positions[k + 1] - gt_positions[k])
    return out


def ate_se3(est, gt):
    """RMSE and max position error after the rigid (no scale) alignment of est onto gt."""
    me, mg = est.mean(0), gt.mean(0)
    u, _, vt = np.linalg.svd((gt - mg).T @ (est - me))
    d = np.eye(3)
    d[2, 2] = np.sign(np.linalg.det(u @ vt))
    r = u @ d @ vt
    err = np.linalg.norm((r @ (est - me).T).T + mg - gt, axis=1)
    return np.sqrt((err ** 2).mean()), err.max()


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", required=True, help="a synthetic log folder (pcd/, LIDAR.csv, gt/)")
    args = parser.parse_args()

    import kiss_icp
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    paths = sorted(glob.glob(os.path.join(args.log, "pcd", "*.pcd")))
    starts = read_times(os.path.join(args.log, "LIDAR.csv"))
    if len(paths) != len(starts) or len(paths) < 3:
        raise SystemExit(f"{len(paths)} sweeps and {len(starts)} LIDAR.csv rows in {args.log}")
    sweeps = [read_pcd(p) for p in paths]

    config = load_config(None)
    odometry = KissICP(config=config)
    poses = []
    seconds = 0.0
    for points, times in sweeps:
        start = time.perf_counter()
        odometry.register_frame(points, times)
        seconds += time.perf_counter() - start
        poses.append(odometry.last_pose.copy())
    est = np.array([p[:3, 3] for p in poses])

    # Pose i is the sensor at sweep i's last firing.
    reference = starts + np.array([int(round(t.max() * 1e9)) for _, t in sweeps], dtype=np.int64)
    gt_times, gt_positions, gt_quats = read_tum_positions(os.path.join(args.log, "gt", "rig_scans.tum"))
    gt = positions_at(reference, gt_times, gt_positions)
    # Relative to the first pose: the truth's orientation at the first
    # reference time too (the rig sways by milliradians within a sweep,
    # which over the drive would be decimetres), normalised-linear between
    # the two sweep starts around it.
    k = min(max(np.searchsorted(gt_times, reference[0], side="right") - 1, 0), len(gt_times) - 2)
    s = (reference[0] - gt_times[k]) / (gt_times[k + 1] - gt_times[k])
    q0, q1 = gt_quats[k], gt_quats[k + 1]
    if np.dot(q0, q1) < 0:
        q1 = -q1
    r0 = quat_to_matrix((1 - s) * q0 + s * q1)
    gt_rel = (r0.T @ (gt - gt[0]).T).T
    est_rel = est - est[0]
    rmse, worst = ate_se3(est, gt)
    path = np.linalg.norm(np.diff(gt, axis=0), axis=1).sum()
    drift = 100.0 * np.linalg.norm(est_rel[-1] - gt_rel[-1]) / path
    threads = os.cpu_count()
    print(f"PEER KISS-ICP {kiss_icp.__version__} (defaults: max range {config.data.max_range:g} m, "
          f"voxel {config.mapping.voxel_size:g} m, deskew {config.data.deskew}; {threads} CPUs): "
          f"{len(sweeps)} sweeps, ATE {rmse:.3f} m (max {worst:.3f} m) after SE3 alignment, "
          f"end drift {drift:.2f} % of {path:.1f} m, degenerate sweeps -, "
          f"{len(sweeps) / seconds:.2f} sweeps/s ({seconds:.1f} s)", flush=True)


if __name__ == "__main__":
    main()
