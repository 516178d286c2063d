//! PRISM colour-stratified downsampling: the CPU fast path, the CPU
//! reference and the GPU; then the straightforward numpy PRISM beside the
//! fast path.
//!
//!     cargo bench --bench prism                                  # 3 M points
//!     OMNISPLAT_BENCH_PRISM_POINTS=500000 cargo bench --bench prism   # quick, e.g. on lavapipe
//!     cargo bench --bench prism -- cpu                           # the CPU entries only
//!
//! Colours are uniform random 24-bit; bins are q = 8 rgb (32^3 = 32,768
//! bins, about 92 points each at 3 M) with n = 10 kept per bin. GPU figures include
//! upload and readback, as a host-side caller pays them. The numpy peer
//! (`benches/peers/prism_peer.py`) runs after the criterion groups when
//! `python3` can import `numpy`; otherwise a `SKIPPED: peer ...` line says so.

mod common;

use criterion::{criterion_group, Criterion, Throughput};
use omnisplat::kernels::conformance::random_words;
use omnisplat::kernels::prism::{select, select_reference, ColourSpace, PrismOptions};

fn points() -> u64 {
    std::env::var("OMNISPLAT_BENCH_PRISM_POINTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3_000_000)
}

fn colours(n: u64) -> Vec<[u8; 3]> {
    random_words(n, 7)
        .iter()
        .map(|&w| [w as u8, (w >> 8) as u8, (w >> 16) as u8])
        .collect()
}

const OPTIONS: PrismOptions = PrismOptions {
    n: 10,
    q: 8,
    space: ColourSpace::Rgb,
    seed: 1,
};

fn bench(c: &mut Criterion) {
    let n = points();
    let rgb = colours(n);
    // `select` on the CPU device is the fast path.
    let devices = common::devices("cpu fast path (rayon)");

    let mut group = c.benchmark_group(format!("prism_rgb_q8_n10_{n}_points"));
    group.sample_size(10);
    group.throughput(Throughput::Elements(n));
    for (name, dev) in &devices {
        let kept = select(dev, &rgb, &OPTIONS).unwrap().len();
        eprintln!("{name}: {n} points -> {kept} kept");
        group.bench_function(name.as_str(), |b| {
            b.iter(|| select(dev, &rgb, &OPTIONS).unwrap())
        });
    }
    group.bench_function("cpu reference (BTreeMap)", |b| {
        b.iter(|| select_reference(&rgb, &OPTIONS))
    });
    group.finish();

    for (name, dev) in &devices {
        if let Some(g) = dev.gpu() {
            eprintln!("{name}: peak device bytes {}", g.memory().peak_bytes);
        }
    }
}

/// Our fast path (median of 5 runs) beside the numpy peer's figure.
fn compare_with_peers() {
    let n = points();
    let rgb = colours(n);
    let seconds = common::median_seconds(5, || {
        drop(select(&omnisplat::gpu::Compute::Cpu, &rgb, &OPTIONS).unwrap())
    });
    println!("\nPRISM rgb q = 8, n = 10 on {n} random points, median of 5 runs:");
    println!(
        "OURS omnisplat prism::select on the CPU [{} threads]: {:.2} M points/s ({seconds:.3} s)",
        rayon::current_num_threads(),
        n as f64 / seconds / 1e6
    );
    common::run_peer(
        "benches/peers/prism_peer.py",
        "numpy",
        "numpy",
        &["--points".into(), n.to_string()],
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
