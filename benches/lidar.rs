//! LiDAR-side throughput: neighbour queries (GPU voxel grid vs the k-d tree
//! reference) and odometry sweeps per second on synthetic sweeps.
//!
//!     cargo bench --bench lidar
//!     OMNISPLAT_BENCH_POINTS=200000 cargo bench --bench lidar   # smaller cloud

mod common;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use omnisplat::kernels::voxel_grid::cases::case_points;
use omnisplat::kernels::voxel_grid::NeighbourIndex;
use omnisplat::lidar::odometry::{Odometry, OdometryParams};
use omnisplat::synth::{self, lidar, scene::Scene};

fn bench(c: &mut Criterion) {
    let n: u64 = std::env::var("OMNISPLAT_BENCH_POINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1_000_000);
    let points = case_points("clustered", n, 1, 0.5).unwrap();
    let queries = case_points("random", n, 2, 0.5).unwrap();
    let devices = common::devices("cpu k-d tree");

    let mut group = c.benchmark_group(format!("knn8_queries_{n}_points_{n}"));
    group.sample_size(10);
    group.throughput(Throughput::Elements(n));
    for (name, dev) in &devices {
        let index = NeighbourIndex::build(dev, &points, 0.5).unwrap();
        group.bench_function(format!("query {name}"), |b| {
            b.iter(|| index.knn(&queries, 8, 0.5).unwrap())
        });
        group.bench_function(format!("build {name}"), |b| {
            b.iter(|| NeighbourIndex::build(dev, &points, 0.5).unwrap())
        });
    }
    group.finish();

    // Odometry over 10 full-density synthetic sweeps (57,600 beams each).
    let scene = Scene::campus(1);
    let model = lidar::LidarModel::default();
    let sweeps: Vec<_> = (0..10)
        .map(|i| lidar::sweep(&scene, &model, 1, i, synth::scan_time_ns(&model, i as u32)))
        .collect();
    let mut group = c.benchmark_group("odometry_10_sweeps");
    group.sample_size(10);
    group.throughput(Throughput::Elements(sweeps.len() as u64));
    for (name, dev) in &devices {
        group.bench_function(name.as_str(), |b| {
            b.iter(|| {
                let mut odo = Odometry::new(OdometryParams::default());
                for s in &sweeps {
                    odo.register_scan(dev, s, model.sweep_ns).unwrap();
                }
                odo.trajectory()
            })
        });
    }
    group.finish();
    for (name, dev) in &devices {
        common::report_traffic(&format!("knn8 query {name}"), dev, || {
            let index = NeighbourIndex::build(dev, &points, 0.5).unwrap();
            index.knn(&queries, 8, 0.5).unwrap();
        });
        common::report_traffic(&format!("odometry 10 sweeps {name}"), dev, || {
            let mut odo = Odometry::new(OdometryParams::default());
            for s in &sweeps {
                odo.register_scan(dev, s, model.sweep_ns).unwrap();
            }
        });
        if let Some(g) = dev.gpu() {
            eprintln!("{name}: peak device bytes {}", g.memory().peak_bytes);
        }
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
