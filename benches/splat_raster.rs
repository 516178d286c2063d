//! Tile binning, forward and backward rasterization of 2D splats, CPU
//! reference and GPU, on random splats (`splat_intersect::cases::splats`:
//! sizes from sub-pixel to a quarter of the image, 1 in 20 culled); on the
//! GPU also the trainer's device-resident step (`splat::render::Renderer`:
//! forward and backward with only the intersection count read back), with
//! its submissions, waits and bytes per call.
//!
//!     cargo bench --bench splat_raster
//!     OMNISPLAT_BENCH_SPLATS=5000 OMNISPLAT_BENCH_SPLAT_WIDTH=320 cargo bench --bench splat_raster

mod common;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use omnisplat::gpu::Compute;
use omnisplat::kernels::splat_intersect::{self, bin, cases};
use omnisplat::kernels::splat_raster_bwd::rasterize_backward;
use omnisplat::kernels::splat_raster_fwd::rasterize;
use omnisplat::splat::render::Renderer;

const BG: [f32; 3] = [0.0, 0.0, 0.0];

fn bench(c: &mut Criterion) {
    let n = common::env_or("OMNISPLAT_BENCH_SPLATS", 20_000) as u64;
    let w = common::env_or("OMNISPLAT_BENCH_SPLAT_WIDTH", 640);
    let h = w * 9 / 16;
    let cam = cases::camera(w, h);
    let splats = cases::splats("random", n, w, h, 7).expect("splats");
    let v: Vec<f32> = (0..3 * cam.pixels())
        .map(|i| (i % 7) as f32 * 0.1 - 0.3)
        .collect();
    let bins = splat_intersect::bin_reference(&splats, &cam);
    println!(
        "splat_raster: {n} splats on {w}x{h}, {} intersections ({:.1} per splat)",
        bins.intersections(),
        bins.intersections() as f64 / n as f64
    );
    let mut group = c.benchmark_group(format!("splat_raster_{n}_{w}x{h}"));
    group.sample_size(10);
    group.throughput(Throughput::Elements(cam.pixels() as u64));
    for (name, dev) in common::devices("cpu reference") {
        group.bench_function(format!("bin {name}"), |b| {
            b.iter(|| bin(&dev, &splats, &cam).expect("bin"))
        });
        group.bench_function(format!("bin + forward {name}"), |b| {
            b.iter(|| rasterize(&dev, &splats, &cam, BG).expect("forward"))
        });
        group.bench_function(format!("bin + forward + backward {name}"), |b| {
            b.iter(|| rasterize_backward(&dev, &splats, &cam, BG, &v, None).expect("backward"))
        });
        let Compute::Gpu(ctx) = &dev else { continue };
        let buf = splat_intersect::upload_splats(ctx, &splats).expect("upload");
        let vb = ctx
            .upload_bytes("dL/dimage", bytemuck::cast_slice(&v))
            .expect("upload");
        let grads = ctx
            .storage_buffer(
                "grads",
                4 * omnisplat::kernels::splat_raster_bwd::SLOT * n.max(1),
            )
            .expect("grads");
        let mut renderer = Renderer::new();
        let mut step = || {
            let (mut batch, _) = renderer
                .forward(ctx.batch("bench step"), &buf, n as u32, &cam, BG)
                .expect("forward");
            renderer
                .backward(&mut batch, &buf, &vb, None, &grads)
                .expect("backward");
            // A finish, so each iteration's time includes the device work.
            batch.finish().expect("finish");
        };
        step();
        group.bench_function(format!("renderer step (device-resident) {name}"), |b| {
            b.iter(&mut step)
        });
        common::report_traffic(&format!("renderer step {name}"), &dev, &mut step);
        println!("renderer holds {} device bytes", renderer.device_bytes());
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
