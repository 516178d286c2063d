//! The training step's loss and optimiser kernels, device-resident as the
//! trainer runs them, against the CPU references:
//!
//!     cargo bench --bench splat_loss
//!     OMNISPLAT_BENCH_LOSS_WIDTH=480 OMNISPLAT_BENCH_LOSS_HEIGHT=270 \
//!         OMNISPLAT_BENCH_ADAM_GAUSSIANS=100000 cargo bench --bench splat_loss   # lavapipe
//!
//! GPU figures are one recorded batch and its wait (the loss: five
//! dispatches and a 12-byte read of the totals; Adam: six dispatches over
//! every group), with the images and parameters already on the device, as
//! in a training loop. CPU figures are the references on the same inputs.

mod common;

use omnisplat::gpu::Compute;
use omnisplat::kernels::conformance::random_words;
use omnisplat::kernels::splat_adam::{self, AdamConfig};
use omnisplat::kernels::splat_loss::{self, LossBuffers, LAMBDA_DSSIM};
use omnisplat::splat::device::{DeviceGaussians, GROUP_FLOATS};
use omnisplat::splat::optim::LearningRates;
use omnisplat::splat::Gaussians;

fn main() {
    let (w, h) = (
        common::env_or("OMNISPLAT_BENCH_LOSS_WIDTH", 1920),
        common::env_or("OMNISPLAT_BENCH_LOSS_HEIGHT", 1080),
    );
    let gaussians = common::env_or("OMNISPLAT_BENCH_ADAM_GAUSSIANS", 1_000_000) as usize;
    let repeats = common::env_or("OMNISPLAT_BENCH_REPEATS", 9) as usize;
    let n = 3 * w as u64 * h as u64;
    let words = random_words(2 * n, 3);
    let unit = |x: u32| (x >> 8) as f32 / (1u32 << 24) as f32;
    let target: Vec<f32> = words[..n as usize].iter().map(|&x| unit(x)).collect();
    let render: Vec<f32> = target
        .iter()
        .zip(&words[n as usize..])
        .map(|(&t, &x)| (t + 0.2 * (unit(x) - 0.5)).clamp(0.0, 1.0))
        .collect();

    let cpu_loss = common::median_seconds(repeats.min(3), || {
        splat_loss::loss_reference(&render, &target, w, h, LAMBDA_DSSIM);
    });
    eprintln!("loss {w}x{h} cpu reference: {:.1} ms", cpu_loss * 1e3);

    let mut params = Gaussians {
        means: vec![[0.5; 3]; gaussians],
        log_scales: vec![[-3.0; 3]; gaussians],
        quats: vec![[1.0, 0.0, 0.0, 0.0]; gaussians],
        opacity_logits: vec![0.1; gaussians],
        sh_dc: vec![[0.2; 3]; gaussians],
        sh_rest: vec![0.0; gaussians * 45],
    };
    let mut grads = params.zeros_like();
    grads
        .sh_rest
        .iter_mut()
        .enumerate()
        .for_each(|(i, g)| *g = (i % 7) as f32 * 1e-4);
    grads
        .means
        .iter_mut()
        .for_each(|g| *g = [1e-3, -2e-3, 5e-4]);
    let lrs = LearningRates::original(1.0).at(1);
    let cfg = AdamConfig::default();
    let (mut m, mut v) = (params.zeros_like(), params.zeros_like());
    let mut step = 0;
    let cpu_adam = common::median_seconds(repeats.min(3), || {
        step += 1;
        splat_adam::step_gaussians(
            &Compute::Cpu,
            &mut params,
            &grads,
            &mut m,
            &mut v,
            lrs,
            step,
            &cfg,
        )
        .unwrap();
    });
    let floats: usize = GROUP_FLOATS.iter().sum::<usize>() * gaussians;
    eprintln!(
        "adam {gaussians} Gaussians ({floats} floats) cpu reference: {:.1} ms",
        cpu_adam * 1e3
    );

    let devices = common::devices("cpu reference");
    let Some((name, Compute::Gpu(ctx))) = devices.into_iter().nth(1) else {
        return;
    };
    let r = ctx
        .upload_bytes("bench render", bytemuck::cast_slice(&render))
        .unwrap();
    let t = ctx
        .upload_bytes("bench target", bytemuck::cast_slice(&target))
        .unwrap();
    let out = ctx.storage_buffer("bench v_render", n * 4).unwrap();
    let bufs = LossBuffers::new(&ctx, w, h).unwrap();
    let mut last = None;
    let gpu_loss = common::median_seconds(repeats, || {
        let mut batch = ctx.batch("bench loss");
        splat_loss::record(&mut batch, &bufs, &r, &t, w, h, LAMBDA_DSSIM, &out).unwrap();
        let slot = bufs.read_totals(&mut batch);
        let back = batch.finish().unwrap();
        last = Some(LossBuffers::decode_totals(&back, slot));
    });
    eprintln!(
        "loss {w}x{h} {name}: {:.3} ms per call ({:.1} Gelem/s), {:.0} MB of loss buffers, {:?}",
        gpu_loss * 1e3,
        n as f64 / gpu_loss / 1e9,
        bufs.bytes() as f64 / 1e6,
        last.unwrap()
    );
    let dev = Compute::Gpu(ctx.clone());
    common::report_traffic("loss", &dev, || {
        let mut batch = ctx.batch("bench loss");
        splat_loss::record(&mut batch, &bufs, &r, &t, w, h, LAMBDA_DSSIM, &out).unwrap();
        let slot = bufs.read_totals(&mut batch);
        batch.finish().unwrap().floats(slot);
    });

    let dp = DeviceGaussians::upload(&ctx, "bench params", &params).unwrap();
    let dg = DeviceGaussians::upload(&ctx, "bench grads", &grads).unwrap();
    let dm = DeviceGaussians::upload(&ctx, "bench m", &m).unwrap();
    let dv = DeviceGaussians::upload(&ctx, "bench v", &v).unwrap();
    let counters = ctx
        .upload_bytes("bench nonfinite", &[0u8; splat_adam::COUNTERS * 4])
        .unwrap();
    let gpu_adam = common::median_seconds(repeats, || {
        step += 1;
        let mut batch = ctx.batch("bench adam");
        splat_adam::record_gaussians(&mut batch, &dp, &dg, &dm, &dv, &counters, lrs, step, &cfg)
            .unwrap();
        batch.finish().unwrap();
    });
    // Each float: param, m, v read and written, grad read: 28 bytes.
    eprintln!(
        "adam {gaussians} Gaussians {name}: {:.3} ms per step ({:.0} GB/s of parameter traffic)",
        gpu_adam * 1e3,
        floats as f64 * 28.0 / gpu_adam / 1e9
    );
}
