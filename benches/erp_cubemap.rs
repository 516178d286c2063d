//! ERP -> cubemap throughput: 7680x3840 -> 6 x 1920², GPU kernel vs the CPU
//! fast path vs the CPU reference, in output megapixels per second; then
//! OpenCV's `cv2.remap` (and py360convert) beside the fast path.
//!
//!     cargo bench --bench erp_cubemap
//!     cargo bench --bench erp_cubemap -- cpu      # the CPU entries only
//!
//! The GPU figure includes the upload of the panorama and the readback of
//! the six faces, as a stage pays them. The CPU fast path gathers through a
//! `CubemapMap` built once outside the timed loop (its build time is printed),
//! as `cv2.remap` is timed with precomputed maps. `OMNISPLAT_BENCH_ERP_WIDTH`
//! shrinks the input for quick runs (default 7680). The peers run after the
//! criterion groups (`benches/peers/cubemap_peers.py`) when `python3` can
//! import `cv2` and `numpy`; otherwise a `SKIPPED: peer ...` line says so.

mod common;

use std::time::Instant;

use criterion::{criterion_group, Criterion, Throughput};
use omnisplat::geometry::cubemap::Face;
use omnisplat::gpu::{Compute, DeviceChoice};
use omnisplat::io::image::PackedImage;
use omnisplat::kernels::conformance::case_image;
use omnisplat::kernels::erp_cubemap::{erp_to_cubemap, erp_to_face_reference, Filter};
use omnisplat::kernels::erp_cubemap_cpu::CubemapMap;

fn erp_width() -> u32 {
    std::env::var("OMNISPLAT_BENCH_ERP_WIDTH")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(7680)
}

fn panorama(width: u32) -> PackedImage {
    case_image(width, width / 2, "smooth", 1).unwrap()
}

/// A map built once, with its build time printed (a stage pays it once per run).
fn build_map(width: u32, filter: Filter) -> CubemapMap {
    let start = Instant::now();
    let map = CubemapMap::new(width, width / 2, width / 4, filter).unwrap();
    eprintln!(
        "cpu fast path: {filter:?} map built in {:.2} s ({} MB)",
        start.elapsed().as_secs_f64(),
        map.bytes() / 1_000_000
    );
    map
}

fn bench(c: &mut Criterion) {
    let width = erp_width();
    let erp = panorama(width);
    let face = width / 4;
    let mut group = c.benchmark_group(format!("erp_cubemap_{width}x{}_to_6x{face}", width / 2));
    group.sample_size(10);
    group.throughput(Throughput::Elements(6 * face as u64 * face as u64));
    match Compute::open(DeviceChoice::Gpu) {
        Ok(gpu) => {
            let name = gpu.device_name();
            group.bench_function(format!("gpu bilinear [{name}]"), |b| {
                b.iter(|| erp_to_cubemap(&gpu, &erp, face, Filter::Bilinear).unwrap())
            });
            eprintln!(
                "peak device bytes: {}",
                gpu.gpu().map(|g| g.memory().peak_bytes).unwrap_or(0)
            );
        }
        Err(e) => eprintln!("SKIPPED: GPU benchmark ({e})"),
    }
    for filter in [Filter::Bilinear, Filter::Nearest] {
        let name = format!("cpu fast path {filter:?} (precomputed map, rayon)").to_lowercase();
        let mut map = None;
        group.bench_function(name, |b| {
            let map = map.get_or_insert_with(|| build_map(width, filter));
            b.iter(|| map.faces(&erp).unwrap())
        });
    }
    group.bench_function("cpu reference bilinear (rayon)", |b| {
        b.iter(|| Face::ALL.map(|f| erp_to_face_reference(&erp, f, face, Filter::Bilinear)))
    });
    group.finish();
}

/// Our bilinear fast path (median of 5 frames) beside the peers' figures.
fn compare_with_peers() {
    let width = erp_width();
    let erp = panorama(width);
    let map = build_map(width, Filter::Bilinear);
    let megapixels = 6.0 * (width / 4) as f64 * (width / 4) as f64 / 1e6;
    let seconds = common::median_seconds(5, || drop(map.faces(&erp).unwrap()));
    println!(
        "\nERP {width}x{} -> 6 x {}², bilinear, median of 5 frames:",
        width / 2,
        width / 4
    );
    println!(
        "OURS omnisplat CubemapMap::faces bilinear [{} threads]: {:.1} MPix/s ({seconds:.3} s per frame)",
        rayon::current_num_threads(),
        megapixels / seconds
    );
    drop(map);
    common::run_peer(
        "benches/peers/cubemap_peers.py",
        "cv2, numpy",
        "opencv-python-headless numpy",
        &["--width".into(), width.to_string()],
    );
}

criterion_group!(benches, bench);

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
    // `cargo test --benches` runs each benchmark once, without `--bench`:
    // no peers there.
    if std::env::args().any(|a| a == "--bench") {
        compare_with_peers();
    }
}
