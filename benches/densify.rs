//! Adaptive density control on its own: one densify-and-prune of `N`
//! synthetic Gaussians (about a third clone, a third split, a tenth
//! pruned) on each device, uncapped and under a cap that makes the
//! threshold search probe. Prints Gaussians per second, what one call asks
//! of the GPU (submissions, host waits, bytes each way) priced by the RTX
//! 4080 cost model, and the device bytes the call adds above the state it
//! is given (the planner's claim: one new parameter group, the plan's
//! flags and the route; `crate::splat::memory_plan`). Criterion then times
//! the calls.
//!
//!     cargo bench --bench densify
//!     OMNISPLAT_BENCH_DENSIFY_N=2000000 cargo bench --bench densify

mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use omnisplat::gpu::{Compute, CostModel};
use omnisplat::splat::densify::{
    densify_device, densify_reference, DensifyParams, DensifyStats, DeviceDensifyStats,
};
use omnisplat::splat::device::{DeviceGaussians, BYTES_PER_GAUSSIAN};
use omnisplat::splat::types::{Gaussians, SH_REST};

/// Scene extent: clones up to scale 0.1, the world prune above 1.0.
const EXTENT: f32 = 10.0;
/// Past the first opacity reset: every prune applies.
const ITERATION: u32 = 3100;

fn scene(n: usize) -> (Gaussians, DensifyStats) {
    let mut g = Gaussians::default();
    let mut stats = DensifyStats::zeros(n);
    let mut s = 0x9E37_79B9_7F4A_7C15u64;
    let mut unit = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    for st in stats.stats.iter_mut() {
        g.means.push([unit() * 4.0, unit() * 4.0, unit() * 4.0]);
        // Log scales either side of the clone limit ln(0.1) = -2.3.
        let ls = -3.5 + 2.4 * unit();
        g.log_scales.push([ls, ls - 0.2, ls - 0.4]);
        g.quats.push([1.0, unit() - 0.5, 0.0, 0.2]);
        // One in ten below the prune opacity (logit -5.3).
        g.opacity_logits.push(if unit() < 0.1 { -7.0 } else { 1.0 });
        g.sh_dc.push([unit(), unit(), unit()]);
        g.sh_rest.extend((0..SH_REST).map(|_| 0.01 * unit()));
        // Two thirds above the 0.0002 threshold.
        let mean = 3e-4 * unit() * 1.5;
        *st = [4.0 * mean, 4.0, 5.0 * unit()];
    }
    (g, stats)
}

fn bench(c: &mut Criterion) {
    let n = common::env_or("OMNISPLAT_BENCH_DENSIFY_N", 200_000) as usize;
    let (g, stats) = scene(n);
    let free = DensifyParams::default();
    let capped = DensifyParams {
        max_gaussians: Some((n + n / 10) as u32),
        ..free
    };
    let mut group = c.benchmark_group(format!("densify_{n}"));
    group.sample_size(10);
    for (name, dev) in common::devices("cpu reference") {
        for (label, params) in [("uncapped", free), ("capped at 1.1 N", capped)] {
            let mut once = || -> (f64, usize, f32) {
                let t = std::time::Instant::now();
                let report = match &dev {
                    Compute::Cpu => {
                        let (mut g, mut s) = (g.clone(), stats.clone());
                        let (mut m, mut v) = (g.zeros_like(), g.zeros_like());
                        densify_reference(
                            &params, &mut g, &mut m, &mut v, &mut s, ITERATION, EXTENT,
                        )
                        .expect("densify")
                    }
                    Compute::Gpu(ctx) => {
                        let mut dg = DeviceGaussians::upload(ctx, "g", &g).expect("upload");
                        let mut dm = DeviceGaussians::zeros(ctx, "m", n as u32).expect("m");
                        let mut dv = DeviceGaussians::zeros(ctx, "v", n as u32).expect("v");
                        let mut ds = DeviceDensifyStats::upload(ctx, &stats).expect("stats");
                        ctx.trim_pool();
                        ctx.reset_peak_memory();
                        let before = ctx.memory().live_bytes;
                        let t = std::time::Instant::now();
                        let r = densify_device(
                            ctx, &params, &mut dg, &mut dm, &mut dv, &mut ds, ITERATION, EXTENT,
                        )
                        .expect("densify");
                        // Wait for the gathers (densify_device does not).
                        let mut batch = ctx.batch("densify bench wait");
                        let slot = batch.read(&dg.means, 0, 4);
                        let _ = batch.finish().expect("wait").bytes(slot);
                        let seconds = t.elapsed().as_secs_f64();
                        let traffic = ctx.traffic_since_mark();
                        let peak = ctx.memory().peak_bytes;
                        let model = CostModel::RTX_4080.estimate(&traffic);
                        println!(
                            "densify {name} {label}: {n} -> {} Gaussians in {:.1} ms \
                             (threshold {:.3e}); {}; {}; peak {:.1} B a Gaussian above the \
                             {} B of parameters and moments it was given",
                            r.after,
                            seconds * 1e3,
                            r.grad_threshold,
                            traffic.summary(),
                            model.summary(),
                            (peak - before) as f64 / n as f64,
                            3 * BYTES_PER_GAUSSIAN + 12
                        );
                        return (seconds, r.after, r.grad_threshold);
                    }
                };
                (
                    t.elapsed().as_secs_f64(),
                    report.after,
                    report.grad_threshold,
                )
            };
            let (seconds, after, threshold) = once();
            println!(
                "densify {name} {label}: {n} -> {after} Gaussians, threshold {threshold:.3e}, \
                 {:.1} M Gaussians/s (upload included on the GPU)",
                n as f64 / seconds / 1e6
            );
            group.bench_function(format!("{label} {name}"), |b| b.iter(&mut once));
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
