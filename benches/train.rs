//! 3DGS training end to end on a COLMAP dataset (by default the demo's
//! `ours_n10`): a fixed number of iterations on each device, then the
//! held-out views scored. Prints iterations/s, training's peak device
//! bytes beside the memory planner's prediction, the trainer's
//! device-memory breakdown, held-out PSNR / SSIM, and what one
//! iteration asks of the GPU (submissions, host waits, bytes each way)
//! priced by the RTX 4080 cost model beside the measured lavapipe time.
//! Criterion then times single iterations of a warm trainer.
//!
//!     cargo run --release -- demo --out runs/demo     # makes the dataset
//!     cargo bench --bench train
//!     OMNISPLAT_BENCH_TRAIN_DATASET=runs/demo/run/fuse/vanilla \
//!       OMNISPLAT_BENCH_TRAIN_ITERS=1000 OMNISPLAT_BENCH_TRAIN_DOWNSCALE=1 cargo bench --bench train
//!
//! `benches/train_gpu.sh` runs the whole thing (demo first when missing)
//! on a machine with a hardware GPU; the CPU path is skipped there with
//! `OMNISPLAT_BENCH_TRAIN_CPU=0` (its iterations are seconds each).

mod common;

use std::path::PathBuf;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use omnisplat::gpu::CostModel;
use omnisplat::splat::dataset::{Dataset, Split};
use omnisplat::splat::eval;
use omnisplat::splat::lpips::Lpips;
use omnisplat::splat::memory_plan::Footprint;
use omnisplat::splat::train::{TrainParams, Trainer};
use omnisplat::stages::train::{initial_model, Init};

fn dataset_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("OMNISPLAT_BENCH_TRAIN_DATASET")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("runs/demo/run/fuse/ours_n10"));
    if dir.join("sparse/0").is_dir() {
        Some(dir)
    } else {
        eprintln!(
            "SKIPPED: train bench: no COLMAP dataset at {} (run `cargo run --release -- demo \
             --out runs/demo` first, or set OMNISPLAT_BENCH_TRAIN_DATASET)",
            dir.display()
        );
        None
    }
}

fn bench(c: &mut Criterion) {
    let Some(dir) = dataset_dir() else { return };
    let iterations = common::env_or("OMNISPLAT_BENCH_TRAIN_ITERS", 100);
    let downscale = common::env_or("OMNISPLAT_BENCH_TRAIN_DOWNSCALE", 4);
    let with_cpu = common::env_or("OMNISPLAT_BENCH_TRAIN_CPU", 1) != 0;
    let dataset = Dataset::load(&dir, downscale).expect("dataset");
    let (train, test) = dataset.split(Split::Keyframe8).expect("split");
    let (w, h) = (
        dataset.views[0].camera.width,
        dataset.views[0].camera.height,
    );
    let params = TrainParams {
        iterations,
        log_every: iterations.max(1),
        ..Default::default()
    };
    println!(
        "train: {} ({} train / {} test views at {w}x{h}), {iterations} iterations",
        dir.display(),
        train.len(),
        test.len()
    );
    let mut group = c.benchmark_group(format!("train_{w}x{h}"));
    group.sample_size(10);
    for (name, dev) in common::devices("cpu") {
        if !with_cpu && dev.gpu().is_none() {
            eprintln!("SKIPPED: train bench on the CPU (OMNISPLAT_BENCH_TRAIN_CPU=0)");
            continue;
        }
        let model = initial_model(&dev, &dataset, &Init::Dataset, params.sh_degree).expect("init");
        let init = model.gaussians.len();
        let train_views: Vec<_> = train.iter().map(|&i| &dataset.views[i]).collect();
        let footprint =
            Footprint::measure(&train_views, &model.gaussians, 48).expect("memory footprint");
        if let Some(g) = dev.gpu() {
            g.trim_pool();
            g.reset_peak_memory();
        }
        let mut trainer = Trainer::new(
            &dev,
            &dataset.views,
            train.clone(),
            model,
            params.clone(),
            dataset.spatial_scale(),
        )
        .expect("trainer");
        let traffic0 = dev.traffic();
        let t = Instant::now();
        for _ in 0..iterations {
            trainer.step().expect("step");
        }
        let seconds = t.elapsed().as_secs_f64();
        let traffic = dev.traffic().since(&traffic0);
        let trained = trainer.model().expect("model");
        // Training's peak, before the evaluation below allocates its own.
        let training_peak = dev.peak_device_bytes();
        let views: Vec<_> = test.iter().map(|&i| &dataset.views[i]).collect();
        let lpips = Lpips::load_default().ok().flatten();
        let scores = eval::evaluate(
            &dev,
            &trained,
            &views,
            params.background,
            None,
            lpips.as_ref(),
        )
        .expect("eval");
        let (psnr, ssim) = eval::means(&scores);
        let lpips =
            eval::mean_lpips(&scores).map_or("n/a (no weights)".into(), |l| format!("{l:.4}"));
        println!(
            "train {name}: {:.2} it/s ({:.1} ms/it) over {iterations} iterations, {init} -> {} \
             Gaussians, held-out PSNR {psnr:.3} dB SSIM {ssim:.4} LPIPS {lpips}, training peak device {:.1} MB",
            iterations as f64 / seconds,
            seconds / iterations.max(1) as f64 * 1e3,
            trained.gaussians.len(),
            training_peak as f64 / 1e6
        );
        // The memory planner's estimate at the most Gaussians the run held,
        // beside training's measured peak (the model's readback included).
        let predicted = footprint.estimate(trainer.max_len() as u64);
        let measured = dev.gpu().map(|_| training_peak).map_or(
            "no device memory on the CPU".to_string(),
            |b| {
                format!(
                    "measured {:.1} MB ({:+.1} %)",
                    b as f64 / 1e6,
                    100.0 * (b as f64 / predicted.total_bytes as f64 - 1.0)
                )
            },
        );
        println!(
            "train {name}: planner: {:.1} MB predicted on a GPU at {} Gaussians ({:.0} B a \
             Gaussian at {:.2} intersections each), {measured}",
            predicted.total_bytes as f64 / 1e6,
            predicted.gaussians,
            predicted.per_gaussian(),
            footprint.intersections_per_gaussian
        );
        if let Some(m) = trainer.device_memory() {
            println!(
                "train {name}: device bytes: state {:.1} MB, splats {:.1} MB, raster {:.1} MB, \
                 images {:.1} MB; {:.0} B per Gaussian (images excluded), {} intersections",
                m.state_bytes as f64 / 1e6,
                m.splat_bytes as f64 / 1e6,
                m.raster_bytes as f64 / 1e6,
                m.image_bytes as f64 / 1e6,
                m.per_gaussian(trained.gaussians.len()),
                m.intersections
            );
        }
        if dev.gpu().is_some() {
            // Per iteration, averaged over the run (densification included).
            let n = iterations.max(1) as f64;
            let model = CostModel::RTX_4080.estimate(&traffic);
            println!(
                "train {name}: per iteration {:.2} submissions, {:.2} host waits, {:.1} \
                 dispatches, {:.3} MB up, {:.4} MB back; measured {:.1} ms here; {} model: \
                 {:.2} ms ({:.2} sync, {:.2} transfer, {:.2} device)",
                traffic.submissions as f64 / n,
                traffic.host_waits as f64 / n,
                traffic.dispatches as f64 / n,
                traffic.bytes_uploaded as f64 / n / 1e6,
                traffic.bytes_read_back as f64 / n / 1e6,
                seconds / n * 1e3,
                model.model,
                model.total_seconds / n * 1e3,
                model.sync_seconds / n * 1e3,
                model.transfer_seconds / n * 1e3,
                model.device_seconds / n * 1e3
            );
        }
        group.bench_function(format!("one iteration {name}"), |b| {
            b.iter(|| trainer.step().expect("step"))
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
