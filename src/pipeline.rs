//! `omnisplat run`: the stages in order over one run folder, re-running only
//! those whose inputs or parameters changed, then `run.json` summing them.
//! Every stage goes through [`crate::stages::run_stage`]; this module only
//! says which stages, with which options, in which order.

use std::path::PathBuf;
use std::time::Instant;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::gpu::Compute;
use crate::io::atomic::{ensure_writable_dir, write_atomic};
use crate::kernels::erp_cubemap::Filter;
use crate::stages::align::AlignStage;
use crate::stages::colorize::ColorizeStage;
use crate::stages::cubemap::CubemapStage;
use crate::stages::fuse::FuseStage;
use crate::stages::ingest::{self, IngestStage};
use crate::stages::keyframes::KeyframesStage;
use crate::stages::lidar_map::LidarMapStage;
use crate::stages::prism::PrismStage;
use crate::stages::sfm::{SfmSource, SfmStage};
use crate::stages::train::TrainStage;
use crate::stages::{run_stage, Context, Outcome, Reuse, Stage};

#[derive(Debug, Clone, Serialize)]
pub struct RunOptions {
    pub log: PathBuf,
    pub out: PathBuf,
    pub ingest: ingest::IngestParams,
    pub face_size: Option<u32>,
    pub filter: Filter,
    pub odometry: crate::lidar::odometry::OdometryParams,
    /// The dense map lidar-map writes and colorize colours (`--dense-voxel`).
    pub dense_map: crate::lidar::dense_map::DenseMapParams,
    /// A TUM trajectory of `T_world_lidar` at the sweep times, for ATE/drift.
    pub ground_truth: Option<PathBuf>,
    pub colorize: crate::kernels::colorize::ColorizeOptions,
    /// A coloured cloud of true surface colours, for the colour error.
    pub gt_colours: Option<PathBuf>,
    pub prism: crate::stages::prism::PrismParams,
    pub keyframes: crate::stages::keyframes::KeyframeParams,
    /// SfM on the keyframes' faces; None skips the stage (e.g. for logs
    /// whose faces are too small to hold features).
    pub sfm: Option<crate::stages::sfm::SfmParams>,
    /// Alignment of SfM to the LiDAR map (runs when SfM does).
    pub align: crate::stages::align::AlignParams,
    /// A TUM trajectory of `T_world_lidar` at the frame times, for the SfM pose accuracy.
    pub ground_truth_frames: Option<PathBuf>,
    /// 3DGS training of the fused vanilla and ours(n) datasets (runs after
    /// fuse, so only with SfM); None leaves it out.
    pub train: Option<crate::stages::train::TrainStageParams>,
}

#[derive(Debug, Clone, Serialize)]
pub struct StageSummary {
    pub stage: String,
    /// "ran" or "up to date".
    pub status: &'static str,
    pub seconds: f64,
    pub peak_device_bytes: u64,
    pub gpu_traffic: crate::gpu::Traffic,
    pub warnings: usize,
    pub counts: serde_json::Map<String, serde_json::Value>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub options: RunOptions,
    pub device: String,
    pub stages: Vec<StageSummary>,
    pub seconds: f64,
    pub stage_seconds: f64,
    pub peak_device_bytes: u64,
    pub warnings: usize,
}

impl StageSummary {
    pub fn new(outcome: &Outcome) -> StageSummary {
        let record = &outcome.record;
        StageSummary {
            stage: record.stage.clone(),
            status: outcome.status.as_str(),
            seconds: outcome.seconds,
            peak_device_bytes: record.peak_device_bytes,
            gpu_traffic: record.gpu_traffic,
            warnings: record.warnings.len(),
            counts: record.counts.clone(),
        }
    }
}

impl RunOptions {
    /// The same options with every path absolute, as `run.json` records
    /// them: a run folder must not depend on where the command was started.
    /// A log folder that does not exist stays as given, for `log::open` to
    /// report; a ground-truth file that does not exist is an error naming it.
    fn absolute(&self) -> Result<RunOptions> {
        let file = |p: &Option<PathBuf>| -> Result<Option<PathBuf>> {
            p.as_ref()
                .map(|p| std::fs::canonicalize(p).map_err(|e| Error::io(p, e)))
                .transpose()
        };
        ensure_writable_dir(&self.out)?;
        Ok(RunOptions {
            log: std::fs::canonicalize(&self.log).unwrap_or_else(|_| self.log.clone()),
            out: std::fs::canonicalize(&self.out).map_err(|e| Error::io(&self.out, e))?,
            ground_truth: file(&self.ground_truth)?,
            gt_colours: file(&self.gt_colours)?,
            ground_truth_frames: file(&self.ground_truth_frames)?,
            ..self.clone()
        })
    }
}

/// The stages of a run, in order: each reads only what the ones before it
/// wrote into the run folder (or, like ingest, files outside it).
pub fn stages(options: &RunOptions) -> Result<Vec<Box<dyn Stage>>> {
    let mut stages: Vec<Box<dyn Stage>> = vec![
        Box::new(IngestStage::open(&options.log, options.ingest.clone())?),
        Box::new(LidarMapStage {
            params: options.odometry.clone(),
            dense_map: options.dense_map.clone(),
            ground_truth: options.ground_truth.clone(),
        }),
        Box::new(KeyframesStage {
            params: options.keyframes.clone(),
        }),
        Box::new(CubemapStage::keyframes(options.face_size, options.filter)),
    ];
    if let Some(params) = &options.sfm {
        stages.push(Box::new(SfmStage {
            params: params.clone(),
            source: SfmSource::Run {
                ground_truth_frames: options.ground_truth_frames.clone(),
            },
        }));
        stages.push(Box::new(AlignStage {
            params: options.align.clone(),
            ground_truth: options
                .ground_truth_frames
                .as_ref()
                .and(options.ground_truth.clone()),
            ground_truth_frames: options
                .ground_truth
                .as_ref()
                .and(options.ground_truth_frames.clone()),
        }));
    }
    stages.push(Box::new(ColorizeStage {
        options: options.colorize,
        gt_colours: options.gt_colours.clone(),
        ground_truth: options.ground_truth.clone(),
    }));
    stages.push(Box::new(PrismStage {
        params: options.prism.clone(),
        input: options.out.join("colorize").join("coloured_map.ply"),
    }));
    // Fusion needs the SfM model and its alignment.
    if options.sfm.is_some() {
        stages.push(Box::new(FuseStage::new(
            options.prism.n,
            &options.prism.sweep,
        )));
        if let Some(params) = &options.train {
            stages.push(Box::new(TrainStage {
                variants: vec![
                    crate::stages::fuse::VANILLA.to_string(),
                    crate::stages::fuse::ours_name(options.prism.n),
                ],
                // The same PRISM cloud trained on its panoramas: the cube
                // faces against the ERP camera, scored on the same held-out
                // panoramas.
                erp_variants: vec![crate::stages::fuse::ours_name(options.prism.n)],
                // ... and with the LiDAR as depth supervision.
                erp_depth_variants: vec![crate::stages::fuse::ours_name(options.prism.n)],
                params: params.clone(),
            }));
        }
    }
    Ok(stages)
}

pub fn run(compute: &Compute, options: &RunOptions) -> Result<RunSummary> {
    let start = Instant::now();
    let options = &options.absolute()?;
    let ctx = Context::new(compute, &options.out);
    let mut done = Vec::new();
    for stage in stages(options)? {
        let dir = ctx.stage_dir(stage.name());
        let outcome = run_stage(&ctx, stage.as_ref(), &dir, Reuse::IfUpToDate)?;
        done.push(StageSummary::new(&outcome));
    }
    let stages = done;

    let run = RunSummary {
        options: options.clone(),
        device: compute.device_name(),
        stage_seconds: stages.iter().map(|s| s.seconds).sum(),
        peak_device_bytes: stages
            .iter()
            .map(|s| s.peak_device_bytes)
            .max()
            .unwrap_or(0),
        warnings: stages.iter().map(|s| s.warnings).sum(),
        stages,
        seconds: start.elapsed().as_secs_f64(),
    };
    write_atomic(
        &options.out.join("run.json"),
        &serde_json::to_vec_pretty(&run).expect("run serialises"),
    )?;
    Ok(run)
}

/// The summary table `demo` and `run` print.
pub fn table(run: &RunSummary) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<10} {:<11} {:>8} {:>12} {:>6} {:>6} {:>8}  counts",
        "stage", "status", "seconds", "peak dev MiB", "waits", "MB back", "warnings"
    );
    for st in &run.stages {
        let counts: Vec<String> = st.counts.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let _ = writeln!(
            s,
            "{:<10} {:<11} {:>8.2} {:>12.1} {:>6} {:>6.1} {:>8}  {}",
            st.stage,
            st.status,
            st.seconds,
            st.peak_device_bytes as f64 / (1 << 20) as f64,
            st.gpu_traffic.host_waits,
            st.gpu_traffic.bytes_read_back as f64 / 1e6,
            st.warnings,
            counts.join(" ")
        );
    }
    let _ = writeln!(
        s,
        "total {:.2} s on {}; run.json in {}",
        run.seconds,
        run.device,
        run.options.out.display()
    );
    s
}
