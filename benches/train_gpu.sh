#!/usr/bin/env bash
# The training benchmark on whatever GPU this machine has, unchanged from
# machine to machine: set up, make the demo's fused datasets when missing,
# print the adapter, then train ours_n10 and vanilla for a fixed number of
# iterations each (`benches/train.rs`: it/s, peak device bytes, held-out
# PSNR, per-iteration traffic and the RTX 4080 cost model beside it).
#
#   bash benches/train_gpu.sh                  # 1000 iterations at full size
#   ITERS=300 DOWNSCALE=4 CPU=1 bash benches/train_gpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/xdg-runtime-$(id -u)}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
RUN="${RUN:-runs/demo}"
ITERS="${ITERS:-1000}"
DOWNSCALE="${DOWNSCALE:-1}"
CPU="${CPU:-0}"
bash .ci/setup
cargo build --release
if [ ! -d "$RUN/run/fuse/vanilla/sparse/0" ]; then
  ./target/release/omnisplat demo --out "$RUN"
fi
./target/release/omnisplat info
for variant in ours_n10 vanilla; do
  OMNISPLAT_BENCH_TRAIN_DATASET="$RUN/run/fuse/$variant" \
  OMNISPLAT_BENCH_TRAIN_ITERS="$ITERS" \
  OMNISPLAT_BENCH_TRAIN_DOWNSCALE="$DOWNSCALE" \
  OMNISPLAT_BENCH_TRAIN_CPU="$CPU" \
    cargo bench --bench train
done
