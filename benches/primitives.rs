//! GPU primitives vs their CPU references: radix sort (key-value, 32-bit
//! keys), exclusive prefix sum, stream compaction.
//!
//!     cargo bench --bench primitives                       # 2^26 elements
//!     OMNISPLAT_BENCH_LOG2=22 cargo bench --bench primitives   # quick, e.g. on lavapipe
//!
//! GPU figures include upload and readback, as a host-side caller pays them.

mod common;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use omnisplat::kernels::compact::compact;
use omnisplat::kernels::conformance::random_words;
use omnisplat::kernels::prefix_sum::{exclusive_scan, ScanMode};
use omnisplat::kernels::radix_sort::{sort_pairs, SortOptions};

fn bench(c: &mut Criterion) {
    let log2: u32 = std::env::var("OMNISPLAT_BENCH_LOG2")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(26);
    let n = 1u64 << log2;
    let keys = random_words(n, 7);
    let values: Vec<u32> = (0..n as u32).collect();
    let flags: Vec<u32> = keys.iter().map(|k| k & 1).collect();
    let devices = common::devices("cpu reference");

    let mut group = c.benchmark_group(format!("radix_sort_pairs_2^{log2}"));
    group.sample_size(10);
    group.throughput(Throughput::Elements(n));
    for (name, dev) in &devices {
        group.bench_function(name.as_str(), |b| {
            b.iter(|| sort_pairs(dev, &keys, &values, SortOptions::default()).unwrap())
        });
    }
    group.finish();

    let mut group = c.benchmark_group(format!("exclusive_scan_2^{log2}"));
    group.sample_size(10);
    group.throughput(Throughput::Elements(n));
    for (name, dev) in &devices {
        group.bench_function(name.as_str(), |b| {
            b.iter(|| exclusive_scan(dev, &keys, ScanMode::Raw).unwrap())
        });
    }
    group.finish();

    let mut group = c.benchmark_group(format!("compact_half_2^{log2}"));
    group.sample_size(10);
    group.throughput(Throughput::Elements(n));
    for (name, dev) in &devices {
        group.bench_function(name.as_str(), |b| {
            b.iter(|| compact(dev, &values, &flags).unwrap())
        });
    }
    group.finish();

    for (name, dev) in &devices {
        common::report_traffic(&format!("radix sort {name}"), dev, || {
            sort_pairs(dev, &keys, &values, SortOptions::default()).unwrap();
        });
        common::report_traffic(&format!("scan {name}"), dev, || {
            exclusive_scan(dev, &keys, ScanMode::Raw).unwrap();
        });
        common::report_traffic(&format!("compact {name}"), dev, || {
            compact(dev, &values, &flags).unwrap();
        });
        if let Some(g) = dev.gpu() {
            eprintln!("{name}: peak device bytes {}", g.memory().peak_bytes);
        }
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
