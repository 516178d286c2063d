"""Open3D's normals and FPFH on the same points as omnisplat's, for comparison.

Usage: fpfh_peer.py FILE normal_radius normal_max_nn feature_radius feature_max_nn vx vy vz

FILE holds n (u32), then n x 3 points, n x 3 normals and n x 33 descriptors
(f32, little-endian) as omnisplat computed them (zero normal / descriptor:
none). Prints one `peer open3d fpfh:` line: normals' agreement, the L1
distance between the descriptors (Open3D end to end, and Open3D's FPFH on
omnisplat's normals where it has them: the definitions differ only in that
omnisplat leaves points without a normal out, where Open3D pairs them with an
arbitrary one), and how often a point's omnisplat descriptor has its own
Open3D descriptor as nearest neighbour.
"""
import sys

import numpy as np
import open3d as o3d


def main():
    path = sys.argv[1]
    nr, nn, fr, fn = float(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), int(sys.argv[5])
    view = np.array([float(v) for v in sys.argv[6:9]])
    raw = open(path, "rb").read()
    n = int(np.frombuffer(raw[:4], dtype="<u4")[0])
    data = np.frombuffer(raw[4:], dtype="<f4")
    pts = data[: 3 * n].reshape(n, 3).astype(np.float64)
    ours_n = data[3 * n : 6 * n].reshape(n, 3).astype(np.float64)
    ours_f = data[6 * n : 39 * n].reshape(n, 33).astype(np.float64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=nr, max_nn=nn))
    pcd.orient_normals_towards_camera_location(view)
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=fr, max_nn=fn)
    )
    theirs_n = np.asarray(pcd.normals)
    theirs_f = np.asarray(fpfh.data).T
    valid = np.abs(ours_f).sum(axis=1) > 0
    has_n = np.abs(ours_n).sum(axis=1) > 0
    mixed = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    mixed.normals = o3d.utility.Vector3dVector(np.where(has_n[:, None], ours_n, theirs_n))
    on_ours = np.asarray(
        o3d.pipelines.registration.compute_fpfh_feature(
            mixed, o3d.geometry.KDTreeSearchParamHybrid(radius=fr, max_nn=fn)
        ).data
    ).T
    l1_ours = np.abs(ours_f[valid] - on_ours[valid]).sum(axis=1)
    cos = np.abs((ours_n[has_n] * theirs_n[has_n]).sum(axis=1))
    same_sign = ((ours_n[has_n] * theirs_n[has_n]).sum(axis=1) > 0).mean()
    l1 = np.abs(ours_f[valid] - theirs_f[valid]).sum(axis=1)
    # Nearest Open3D descriptor of each omnisplat descriptor (valid points).
    a, b = ours_f[valid], theirs_f[valid]
    hits = 0
    for s in range(0, len(a), 512):
        d = ((a[s : s + 512, None, :] - b[None, :, :]) ** 2).sum(axis=2)
        hits += int((d.argmin(axis=1) == np.arange(s, s + len(d))).sum())
    print(
        f"peer open3d {o3d.__version__} fpfh: {n} points; normals {has_n.sum()} (Open3D gives all), "
        f"median angle {np.degrees(np.arccos(np.clip(np.median(cos), 0, 1))):.4f} deg, "
        f"{100 * (cos > np.cos(np.radians(1))).mean():.2f} % within 1 deg, {100 * same_sign:.2f} % same sign; "
        f"descriptors {valid.sum()}: mean L1 {l1.mean():.3f}, median {np.median(l1):.4f} of 600, "
        f"{100 * (l1 < 1).mean():.1f} % within 1; on omnisplat's normals median {np.median(l1_ours):.2e}, "
        f"{100 * (l1_ours < 1).mean():.1f} % within 1; own Open3D descriptor nearest for {100 * hits / max(len(a), 1):.1f} %"
    )


if __name__ == "__main__":
    main()
