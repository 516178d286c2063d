//! The fuse stage's heavy part: 3DGS initialisation of a fused cloud (the
//! three nearest neighbours of every point, on the GPU voxel grid or the
//! CPU k-d tree) and writing it as a 3DGS PLY.
//!
//!     cargo bench --bench gaussian_init                                      # 1 M points
//!     OMNISPLAT_BENCH_INIT_POINTS=200000 cargo bench --bench gaussian_init   # quick, e.g. on lavapipe
//!
//! The cloud is LiDAR-like: a street (ground and two facades, 40 m long)
//! sampled on a jittered 3-D grid of the surfaces, plus 0.1 % far outliers
//! (sky points of an SfM cloud), which cost the radius search extra rounds.

mod common;

use criterion::{criterion_group, Criterion, Throughput};
use omnisplat::io::gaussian_ply::{write_gaussian_ply, GaussianCloud};
use omnisplat::kernels::conformance::random_words;

fn cloud(n: usize) -> (Vec<[f32; 3]>, Vec<[u8; 3]>) {
    let w = random_words(4 * n as u64, 11);
    let u = |i: usize| (w[i] >> 8) as f32 / (1u32 << 24) as f32;
    let points = (0..n)
        .map(|i| {
            let (a, b, c, d) = (u(4 * i), u(4 * i + 1), u(4 * i + 2), u(4 * i + 3));
            if i % 1000 == 999 {
                return [400.0 * a - 200.0, 400.0 * b - 200.0, 50.0 + 100.0 * c];
            }
            let along = 40.0 * a;
            let jitter = 0.01 * (c - 0.5);
            match (d * 3.0) as u32 {
                0 => [along, 12.0 * b - 6.0, jitter],
                1 => [along, -6.0 + jitter, 8.0 * b],
                _ => [along, 6.0 + jitter, 8.0 * b],
            }
        })
        .collect();
    let rgb = w
        .iter()
        .take(n)
        .map(|&v| [v as u8, (v >> 8) as u8, (v >> 16) as u8])
        .collect();
    (points, rgb)
}

fn bench(c: &mut Criterion) {
    let n = common::env_or("OMNISPLAT_BENCH_INIT_POINTS", 1_000_000) as usize;
    let (points, rgb) = cloud(n);
    let devices = common::devices("cpu (k-d tree, rayon)");
    let mut group = c.benchmark_group(format!("gaussian_init_{n}_points"));
    group.sample_size(10);
    group.throughput(Throughput::Elements(n as u64));
    for (name, dev) in &devices {
        common::report_traffic(name, dev, || {
            GaussianCloud::from_coloured_points(dev, &points, &rgb, 3).unwrap();
        });
        group.bench_function(format!("init {name}"), |b| {
            b.iter(|| GaussianCloud::from_coloured_points(dev, &points, &rgb, 3).unwrap())
        });
    }
    let gaussians = GaussianCloud::from_coloured_points(&devices[0].1, &points, &rgb, 3).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("init.ply");
    let bytes = write_gaussian_ply(&path, &gaussians).unwrap();
    eprintln!("init.ply: {bytes} bytes for {n} Gaussians");
    group.bench_function("write init.ply (degree 3)", |b| {
        b.iter(|| write_gaussian_ply(&path, &gaussians).unwrap())
    });
    group.finish();
    for (name, dev) in &devices {
        if let Some(g) = dev.gpu() {
            eprintln!("{name}: peak device bytes {}", g.memory().peak_bytes);
        }
    }
}

criterion_group!(benches, bench);

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
}
