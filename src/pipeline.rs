//! `omnisplat run`: the stages in order over one run folder, re-running only
//! those whose inputs or parameters changed, then `run.json` summing them.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::artifacts::{
    digest_file, fingerprint, up_to_date, FileDigest, StageRecord, StageWriter,
};
use crate::error::{Error, Result};
use crate::gpu::Compute;
use crate::io::atomic::{ensure_writable_dir, write_atomic};
use crate::kernels::erp_cubemap::Filter;
use crate::stages::{cubemap, ingest};

#[derive(Debug, Clone, Serialize)]
pub struct RunOptions {
    pub log: PathBuf,
    pub out: PathBuf,
    pub ingest: ingest::IngestParams,
    pub face_size: Option<u32>,
    pub filter: Filter,
    pub odometry: crate::lidar::odometry::OdometryParams,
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
    /// A TUM trajectory of `T_world_lidar` at the frame times, for the SfM pose accuracy.
    pub ground_truth_frames: Option<PathBuf>,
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

fn summary(record: &StageRecord, status: &'static str, seconds: f64) -> StageSummary {
    StageSummary {
        stage: record.stage.clone(),
        status,
        seconds,
        peak_device_bytes: record.peak_device_bytes,
        gpu_traffic: record.gpu_traffic,
        warnings: record.warnings.len(),
        counts: record.counts.clone(),
    }
}

/// The stages of one run so far, and the rule every stage follows: reuse
/// `<out>/<name>` when its record has this fingerprint and intact outputs,
/// otherwise run the stage body into a fresh writer.
struct Stages<'a> {
    compute: &'a Compute,
    out: &'a Path,
    done: Vec<StageSummary>,
}

impl Stages<'_> {
    fn run(
        &mut self,
        name: &str,
        params: serde_json::Value,
        inputs: Vec<FileDigest>,
        upstream: Vec<(String, String)>,
        body: impl FnOnce(StageWriter) -> Result<StageRecord>,
    ) -> Result<StageRecord> {
        if let Some(g) = self.compute.gpu() {
            g.reset_peak_memory();
        }
        let t = Instant::now();
        let dir = self.out.join(name);
        let fp = fingerprint(name, &params, &inputs, &upstream);
        let (record, status) = match up_to_date(&dir, &fp) {
            Some(r) => (r, "up to date"),
            None => (
                body(StageWriter::begin(&dir, name, params, inputs, upstream)?)
                    .map_err(|e| device_failure(&dir, e.in_stage(name)))?,
                "ran",
            ),
        };
        self.done
            .push(summary(&record, status, t.elapsed().as_secs_f64()));
        Ok(record)
    }
}

/// A stage that failed on the device (out of memory, lost, over a limit)
/// is left as `<stage>.partial/` holding only `error.txt`: nothing of it is
/// published, the folder says what happened, and the next run replaces it.
/// Bad input, by contrast, leaves nothing behind (the error names the file).
fn device_failure(dir: &Path, e: Error) -> Error {
    if matches!(
        e,
        Error::OutOfMemory(_) | Error::DeviceLost(_) | Error::OverLimit { .. } | Error::Gpu { .. }
    ) {
        let partial = dir.with_file_name(format!(
            "{}.partial",
            dir.file_name().unwrap_or_default().to_string_lossy()
        ));
        if std::fs::create_dir_all(&partial).is_ok() {
            let _ = std::fs::write(partial.join("error.txt"), format!("{e}\n"));
        }
    }
    e
}

fn json<T: Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).expect("parameters serialise")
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

pub fn run(compute: &Compute, options: &RunOptions) -> Result<RunSummary> {
    let start = Instant::now();
    let options = &options.absolute()?;
    let mut stages = Stages {
        compute,
        out: &options.out,
        done: Vec::new(),
    };
    let dir = |name: &str| options.out.join(name);

    let log = crate::log::open(&options.log)?;
    let inputs = ingest::log_inputs(&log)?;
    let ingest_record = stages.run("ingest", json(&options.ingest), inputs, Vec::new(), |w| {
        Ok(ingest::run(compute, log, &options.ingest, w)?.1)
    })?;
    let ingested = ingest::load(&dir("ingest"))?;
    let after_ingest = ("ingest".to_string(), ingest_record.fingerprint.clone());

    let gt_trajectory: Vec<FileDigest> = options
        .ground_truth
        .iter()
        .map(|p| digest_file(p))
        .collect::<Result<_>>()?;
    let map_record = stages.run(
        "lidar-map",
        json(&options.odometry),
        gt_trajectory,
        vec![after_ingest.clone()],
        |w| {
            Ok(crate::stages::lidar_map::run(
                compute,
                &ingested,
                &options.odometry,
                options.ground_truth.as_deref(),
                w,
            )?
            .record)
        },
    )?;
    let after_map = ("lidar-map".to_string(), map_record.fingerprint.clone());

    // The motion method reads the lidar-map trajectory.
    let key_record = stages.run(
        "keyframes",
        json(&options.keyframes),
        Vec::new(),
        vec![after_ingest.clone(), after_map.clone()],
        |w| {
            let trajectory = crate::stages::lidar_map::read_trajectory(
                &dir("lidar-map").join("trajectory.json"),
            )?;
            Ok(crate::stages::keyframes::run(
                compute,
                &ingested,
                Some(&trajectory),
                &options.keyframes,
                w,
            )?
            .1)
        },
    )?;

    // Six faces per keyframe.
    let keyframes = crate::stages::keyframes::load(&dir("keyframes"))?;
    let files: Vec<PathBuf> = ingested
        .log
        .frames
        .iter()
        .filter(|f| keyframes.contains(&f.index))
        .map(|f| f.path.clone())
        .collect();
    let params = serde_json::json!({ "face_size": options.face_size, "filter": options.filter });
    let after_keys = ("keyframes".to_string(), key_record.fingerprint.clone());
    let cube_record = stages.run(
        "cubemap",
        params,
        Vec::new(),
        vec![after_ingest.clone(), after_keys],
        |mut w| {
            cubemap::convert(compute, &files, options.face_size, options.filter, &mut w)?;
            w.commit(compute)
        },
    )?;

    if let Some(sfm) = &options.sfm {
        let truth = match &options.ground_truth_frames {
            Some(p) => Some(crate::io::trajectory::read_tum(p)?),
            None => None,
        };
        let inputs = options
            .ground_truth_frames
            .iter()
            .map(|p| digest_file(p))
            .collect::<Result<Vec<_>>>()?;
        let after_cube = ("cubemap".to_string(), cube_record.fingerprint.clone());
        let record = stages.run(
            "sfm",
            json(sfm),
            inputs,
            vec![after_ingest.clone(), after_cube],
            |w| {
                let truth = truth.as_deref().map(|t| crate::stages::sfm::Truth {
                    world_from_lidar: t,
                    lidar_from_cam: ingested.log.t_cam_lidar.inverse(),
                });
                Ok(crate::stages::sfm::run(
                    compute,
                    &dir("cubemap"),
                    &crate::stages::sfm::frame_times(&ingested),
                    truth,
                    sfm,
                    w,
                )?
                .1)
            },
        )?;
        // A reused record of a failed initialisation fails the run again.
        if record.counts.get("initialisation_failed") == Some(&1.into()) {
            return Err(crate::Error::Stage(format!(
                "sfm (up to date, unchanged input): {}",
                record.warnings.join("; ")
            )));
        }
    }

    let mut gt_inputs = Vec::new();
    for path in [&options.gt_colours, &options.ground_truth]
        .into_iter()
        .flatten()
    {
        gt_inputs.push(digest_file(path)?);
    }
    stages.run(
        "colorize",
        json(&options.colorize),
        gt_inputs,
        vec![after_ingest, after_map],
        |w| {
            // Ground-truth colours are in the ground truth's world; the run's world
            // is the first sweep's frame, i.e. the first ground-truth pose.
            let gt = match (&options.gt_colours, &options.ground_truth) {
                (Some(colours), Some(trajectory)) => {
                    let truth = crate::io::trajectory::read_tum(trajectory)?;
                    let first_scan = ingested.log.scans.first().map(|s| s.timestamp_ns);
                    let first = truth
                        .iter()
                        .find(|(t, _)| Some(*t) == first_scan)
                        .ok_or_else(|| {
                            crate::Error::bad_file(
                                trajectory,
                                "no pose at the first sweep's timestamp",
                            )
                        })?;
                    Some((colours.as_path(), first.1.inverse()))
                }
                (Some(colours), None) => {
                    Some((colours.as_path(), crate::geometry::pose::Se3::IDENTITY))
                }
                _ => None,
            };
            crate::stages::colorize::run(
                compute,
                &ingested,
                &dir("lidar-map"),
                &options.colorize,
                gt,
                w,
            )
        },
    )?;

    // PRISM reads the coloured map by content (its digest), not by upstream.
    let coloured = dir("colorize").join("coloured_map.ply");
    let params = crate::stages::prism::parameters_json(&options.prism);
    stages.run(
        "prism",
        params,
        vec![digest_file(&coloured)?],
        Vec::new(),
        |w| Ok(crate::stages::prism::run_into(compute, &options.prism, &coloured, w)?.1),
    )?;
    let stages = stages.done;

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
