//! The 3DGS projection, forward and backward: the f64 CPU references (the
//! trainer's `--device cpu` path) and the GPU kernels as the trainer runs
//! them, on device-resident buffers (one batch, one wait per call; no
//! upload, no readback beyond a word).
//!
//!     cargo bench --bench splat_project                                      # 200,000 Gaussians
//!     OMNISPLAT_BENCH_SPLAT_GAUSSIANS=20000 cargo bench --bench splat_project  # quick
//!
//! The scene is the conformance one (`splat_project_fwd::cases`): a
//! 160 x 120 camera and ordinary visible Gaussians at SH degree 3.

mod common;

use criterion::{criterion_group, Criterion, Throughput};
use omnisplat::kernels::splat_project_bwd::{self as bwd, project_backward_reference};
use omnisplat::kernels::splat_project_fwd::cases::{case_camera, case_gaussians};
use omnisplat::kernels::splat_project_fwd::{self as fwd, project_reference};
use omnisplat::splat::types::Splat2dGrad;
use omnisplat::splat::DeviceGaussians;

fn bench(c: &mut Criterion) {
    let n = common::env_or("OMNISPLAT_BENCH_SPLAT_GAUSSIANS", 200_000) as u64;
    let cam = case_camera();
    let g = case_gaussians("random", n, 1, &cam).unwrap();
    let grads = vec![
        Splat2dGrad {
            mean: [0.1, -0.2],
            conic: [1.0, 0.5, -1.0],
            colour: [0.3, 0.1, -0.2],
            opacity: 0.4,
            depth: 0.05,
        };
        n as usize
    ];
    let mut group = c.benchmark_group(format!("splat_project_{n}_gaussians_sh3"));
    group.sample_size(10);
    group.throughput(Throughput::Elements(n));
    group.bench_function("forward cpu reference (f64, rayon)", |b| {
        b.iter(|| project_reference(&g, &cam, 3))
    });
    group.bench_function("backward cpu reference (f64, rayon)", |b| {
        b.iter(|| project_backward_reference(&g, &cam, 3, &grads))
    });
    for (name, dev) in common::devices("cpu").into_iter().skip(1) {
        let ctx = dev.gpu().unwrap().clone();
        let d = DeviceGaussians::upload(&ctx, "bench gaussians", &g).unwrap();
        let out = DeviceGaussians::zeros(&ctx, "bench grads", n as u32).unwrap();
        let grad_buf = bwd::upload_grads(&ctx, "bench splat grads", &grads).unwrap();
        let splats = ctx.storage_buffer("bench splats", n * 48).unwrap();
        group.bench_function(format!("forward {name}"), |b| {
            b.iter(|| {
                let mut batch = ctx.batch("bench fwd");
                fwd::record(&mut batch, &d, &cam, 3, &splats).unwrap();
                let s = batch.read(&splats, 0, 4);
                batch.finish().unwrap().bytes(s).len()
            })
        });
        group.bench_function(format!("backward {name}"), |b| {
            b.iter(|| {
                let mut batch = ctx.batch("bench bwd");
                bwd::record(&mut batch, &d, &cam, 3, &grad_buf, &out).unwrap();
                let s = batch.read(&out.opacity_logits, 0, 4);
                batch.finish().unwrap().bytes(s).len()
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
}
