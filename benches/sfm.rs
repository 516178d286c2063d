//! SfM wall time on the default synthetic log (60 frames, 2048x1024, its
//! keyframes' 512 px faces): the whole `sfm` stage — ORB on every face,
//! pair selection and verification, incremental reconstruction, bundle
//! adjustment, COLMAP export — on each device.
//!
//!     cargo bench --bench sfm
//!     OMNISPLAT_BENCH_SFM_FRAMES=30 OMNISPLAT_BENCH_SFM_ERP_WIDTH=1024 cargo bench --bench sfm
//!
//! The log and the run up to the cubemap stage are made once into
//! `target/bench-sfm-<frames>-<width>/` and reused by later runs.

mod common;

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use omnisplat::artifacts::StageWriter;
use omnisplat::gpu::Compute;
use omnisplat::pipeline::{self, RunOptions};
use omnisplat::stages::sfm::{self, SfmParams};
use omnisplat::synth::{self, SynthParams};

use common::env_or;

fn bench(c: &mut Criterion) {
    let params = SynthParams {
        frames: env_or("OMNISPLAT_BENCH_SFM_FRAMES", 60),
        erp_width: env_or("OMNISPLAT_BENCH_SFM_ERP_WIDTH", 2048),
        ..Default::default()
    };
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("target")
        .join(format!("bench-sfm-{}-{}", params.frames, params.erp_width));
    let log = root.join("log");
    if !synth::is_complete(&log, &params) {
        synth::run(&params, &log).expect("synthesize the bench log");
    }
    let run = root.join("run");
    let options = RunOptions {
        log: log.clone(),
        out: run.clone(),
        ingest: Default::default(),
        face_size: None,
        filter: omnisplat::kernels::erp_cubemap::Filter::Bilinear,
        odometry: Default::default(),
        dense_map: Default::default(),
        ground_truth: None,
        colorize: Default::default(),
        gt_colours: None,
        prism: Default::default(),
        keyframes: Default::default(),
        sfm: None,
        align: Default::default(),
        ground_truth_frames: None,
        train: None,
    };
    pipeline::run(&Compute::Cpu, &options).expect("run up to the cubemap stage");
    let ingested = omnisplat::stages::ingest::load(&run.join("ingest")).unwrap();
    let times = sfm::frame_times(&ingested);
    let keyframes = omnisplat::stages::keyframes::load(&run.join("keyframes"))
        .unwrap()
        .len();

    let mut group = c.benchmark_group(format!(
        "sfm_{}_keyframes_{}_frames_{}px",
        keyframes, params.frames, params.erp_width
    ));
    group.sample_size(10);
    for (name, dev) in common::devices("cpu") {
        let out = root.join(format!(
            "sfm-{}",
            if dev.gpu().is_some() { "gpu" } else { "cpu" }
        ));
        // One sfm stage over the run's cube faces, into `out`.
        let stage = || {
            let writer =
                StageWriter::begin(&out, "sfm", serde_json::json!({}), vec![], vec![]).unwrap();
            sfm::run(
                &dev,
                &run.join("cubemap"),
                &times,
                None,
                &SfmParams::default(),
                writer,
            )
            .unwrap()
            .1
        };
        group.bench_function(name.as_str(), |b| b.iter(stage));
        common::report_traffic(&format!("sfm stage {name}"), &dev, || drop(stage()));
        if let Some(g) = dev.gpu() {
            eprintln!("{name}: peak device bytes {}", g.memory().peak_bytes);
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
