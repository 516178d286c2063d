#!/usr/bin/env python3
"""Peer figure for `cargo bench --bench prism`: the straightforward numpy PRISM.

Bin every colour by (r // q, g // q, b // q), shuffle the points with a
seeded random permutation, group them by bin (a stable sort of the shuffled
bins), and keep the first n of every bin, returned as ascending indices.
Uniform random 24-bit colours, q = 8 (32,768 bins), n = 10, as the Rust bench.

    python3 benches/peers/prism_peer.py [--points 3000000] [--repeats 5]

Prints `PEER <name>: <M points/s> M points/s (<s> s)`, the median of the
repeats (the permutation is part of the timed work; making the colours is
not). Requires numpy; installs nothing.
"""

import argparse
import statistics
import time

import numpy as np


def prism(rgb, q, n, seed):
    """Indices of the points kept: at most n per colour bin, ascending."""
    side = 255 // q + 1
    c = (rgb // q).astype(np.int64)
    bins = (c[:, 0] * side + c[:, 1]) * side + c[:, 2]
    perm = np.random.default_rng(seed).permutation(len(rgb))
    shuffled_bins = bins[perm]
    order = np.argsort(shuffled_bins, kind="stable")
    sorted_bins = shuffled_bins[order]
    _, starts, counts = np.unique(sorted_bins, return_index=True, return_counts=True)
    rank = np.arange(len(rgb)) - np.repeat(starts, counts)
    return np.sort(perm[order[rank < n]])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=3_000_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--q", type=int, default=8)
    parser.add_argument("--n", type=int, default=10)
    args = parser.parse_args()

    rgb = np.random.default_rng(7).integers(0, 256, (args.points, 3), dtype=np.uint8)
    kept = prism(rgb, args.q, args.n, 1)  # warm-up, and a sanity figure
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        prism(rgb, args.q, args.n, 1)
        times.append(time.perf_counter() - start)
    seconds = statistics.median(times)
    print(f"numpy PRISM: {args.points} points -> {len(kept)} kept", flush=True)
    print(f"PEER numpy PRISM rgb q = {args.q}, n = {args.n}: "
          f"{args.points / seconds / 1e6:.2f} M points/s ({seconds:.3f} s)", flush=True)


if __name__ == "__main__":
    main()
