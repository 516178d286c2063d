"""Peer for `cargo bench --bench orb`: OpenCV's ORB on the same grey face.

    python3 benches/peers/orb_peer.py FACE.png [REPEATS]

Settings match omnisplat's extractor (OrbParams::default()): 2,000 features,
8 levels of 1.2, FAST threshold 20, 31 px patch, 16 px edge. OpenCV runs on
as many threads as it likes (cv2.getNumThreads() is printed). Prints one line
that the Rust benchmark forwards beside its own figure.
"""

import sys
import time

import cv2


def main() -> None:
    path = sys.argv[1]
    repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 10
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    if img is None:
        sys.exit(f"{path}: not an image")
    orb = cv2.ORB_create(
        nfeatures=2000,
        scaleFactor=1.2,
        nlevels=8,
        edgeThreshold=16,
        fastThreshold=20,
        patchSize=31,
    )
    keypoints, _ = orb.detectAndCompute(img, None)  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        keypoints, _ = orb.detectAndCompute(img, None)
        times.append(time.perf_counter() - start)
    times.sort()
    median = times[len(times) // 2]
    print(
        f"peer opencv {cv2.__version__} ORB ({cv2.getNumThreads()} threads): "
        f"{len(keypoints)} features on {img.shape[1]}x{img.shape[0]} in {median * 1e3:.1f} ms "
        f"({len(keypoints) / median / 1e3:.1f} k features/s)"
    )


if __name__ == "__main__":
    main()
