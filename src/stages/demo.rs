//! `omnisplat demo`: synthesize the default campus log, run every stage
//! that exists on it (lidar-map's dense map with `dense_map`), then the
//! vanilla-versus-ours(n) sweep with a small budget ([`demo_sweep`]), and
//! print the summary table and the sweep's comparison.

use std::path::Path;
use std::time::Instant;

use crate::error::Result;
use crate::gpu::Compute;
use crate::kernels::erp_cubemap::Filter;
use crate::lidar::dense_map::DenseMapParams;
use crate::pipeline::{self, RunOptions};
use crate::stages::ingest::IngestParams;
use crate::synth::{self, SynthParams};

pub fn run(compute: &Compute, out: &Path, dense_map: DenseMapParams) -> Result<String> {
    let summary = run_all(compute, out, dense_map);
    // The report at the very end, of a failed run too (it says which stage failed).
    let page = crate::report::after_run(compute, &out.join("run"));
    let mut s = summary?;
    if let Some(index) = page {
        s.push_str(&format!("report     {}\n", index.display()));
    }
    Ok(s)
}

fn run_all(compute: &Compute, out: &Path, dense_map: DenseMapParams) -> Result<String> {
    let t = Instant::now();
    let log_dir = out.join("log");
    let params = SynthParams::default();
    let report = if synth::is_complete(&log_dir, &params) {
        None
    } else {
        Some(synth::run(&params, &log_dir)?)
    };
    let synth_seconds = t.elapsed().as_secs_f64();
    let run = pipeline::run(
        compute,
        &RunOptions {
            log: log_dir.clone(),
            out: out.join("run"),
            ingest: IngestParams::default(),
            face_size: None,
            filter: Filter::Bilinear,
            odometry: Default::default(),
            dense_map,
            ground_truth: Some(log_dir.join("gt").join("rig_scans.tum")),
            colorize: Default::default(),
            gt_colours: Some(log_dir.join("gt").join("surface_samples.ply")),
            keyframes: Default::default(),
            sfm: Some(Default::default()),
            align: Default::default(),
            ground_truth_frames: Some(log_dir.join("gt").join("rig_frames.tum")),
            // The run's own train stage (vanilla and ours_n10, seed 0: what
            // `view` and the report's render grid open); the sweep below
            // adds the seeds and the other n.
            train: Some(crate::stages::train::TrainStageParams::quick()),
            prism: crate::stages::prism::PrismParams {
                sweep: vec![1, 5, 10, 20, 30, 50, 100],
                ..Default::default()
            },
        },
    )?;
    let mut s = String::new();
    match report {
        Some(r) => s.push_str(&format!(
            "synth      {} frames {}x{}, {} scans, {} LiDAR points, {:.1} m driven, {:.2} s -> {}\n",
            r.frames,
            params.erp_width,
            params.erp_width / 2,
            r.scans,
            r.lidar_points,
            r.path_length_m,
            synth_seconds,
            log_dir.display()
        )),
        None => s.push_str(&format!("synth      up to date in {}\n", log_dir.display())),
    }
    s.push_str(&pipeline::table(&run));
    let t = Instant::now();
    let sweep = crate::stages::sweep::run(compute, &run.options.out, &demo_sweep())?;
    s.push_str(&format!(
        "\nsweep ({:.1} s; RUN/sweep/sweep.md, per training RUN/sweep/<variant>/seed_<s>/):\n{}",
        t.elapsed().as_secs_f64(),
        sweep.markdown()
    ));
    Ok(s)
}

/// The demo's sweep: vanilla and ours(n) for a few n, three seeds each (the
/// spread the issue asks ΔPSNR to beat), at the quick training budget that
/// keeps it within minutes on two CPU cores. no-prism (1.2 M points) is
/// left to `omnisplat sweep --no-prism`.
pub fn demo_sweep() -> crate::stages::sweep::SweepParams {
    crate::stages::sweep::SweepParams {
        ns: vec![5, 10],
        no_prism: false,
        seeds: vec![0, 1, 2],
        cameras: vec![crate::splat::dataset::ViewCamera::Pinhole],
        depth: false,
        train: crate::stages::train::TrainStageParams::quick(),
    }
}
