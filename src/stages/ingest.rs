//! `ingest`: open a log (PAIR-360 or manifest), check every scan, pair each
//! frame with its nearest scan in time, and write the normalised log for the
//! stages after it.
//!
//! Outputs: `log.json` (the [`Log`] plus the pairing), `frames.csv`,
//! `scans.csv` (points, dropped non-finite points), `pairs.csv`.
//! Empty scans and scans with NaN/Inf points are counted warnings (the
//! empty ones are left out of the pairing); unreadable scans are errors.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::artifacts::{StageRecord, StageWriter};
use crate::error::{Error, Result};
use crate::gpu::Compute;
use crate::log::pairing::{pair_by_time, Pairing};
use crate::log::{self, Log};
use crate::stages::{run_stage, Context, Reuse, Stage};

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IngestParams {
    /// Largest |scan time - frame time| accepted for a pair, ns.
    pub max_offset_ns: i64,
}

impl Default for IngestParams {
    fn default() -> Self {
        IngestParams {
            max_offset_ns: 50_000_000,
        }
    }
}

/// What later stages read from `ingest/log.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct IngestedLog {
    pub log: Log,
    pub pairing: Pairing,
    pub scan_points: Vec<u64>,
}

/// Every file of the log (the stage's inputs): frames, scans, calibration,
/// then the timestamp tables and manifest that exist.
pub fn log_files(log: &Log) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = log.frames.iter().map(|f| f.path.clone()).collect();
    files.extend(log.scans.iter().map(|s| s.path.clone()));
    files.push(log.calibration_file.clone());
    for csv in ["CAM.csv", "LIDAR.csv", "manifest.json"] {
        let p = log.root.join(csv);
        if p.exists() {
            files.push(p);
        }
    }
    files
}

/// The ingest stage over one log, opened (and so checked) when the stage is made.
pub struct IngestStage {
    pub log: Log,
    pub params: IngestParams,
}

impl IngestStage {
    pub fn open(log_dir: &Path, params: IngestParams) -> Result<IngestStage> {
        Ok(IngestStage {
            log: log::open(log_dir)?,
            params,
        })
    }
}

impl Stage for IngestStage {
    fn name(&self) -> &'static str {
        "ingest"
    }

    fn parameters(&self) -> serde_json::Value {
        crate::stages::json(&self.params)
    }

    fn inputs(&self, _ctx: &Context) -> Result<Vec<PathBuf>> {
        Ok(log_files(&self.log))
    }

    fn run(&self, _ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        ingest(self.log.clone(), &self.params, writer)
    }
}

/// Ingest the log at `log_dir` into the stage folder `out` (always run, not
/// reused), and return what later stages read of it.
pub fn run(
    compute: &Compute,
    log_dir: &Path,
    params: &IngestParams,
    out: &Path,
) -> Result<(IngestedLog, StageRecord)> {
    let stage = IngestStage::open(log_dir, params.clone())?;
    let outcome = run_stage(&Context::beside(compute, out), &stage, out, Reuse::Never)?;
    Ok((load(out)?, outcome.record))
}

/// The stage body: scans checked, frames paired, tables and `log.json` written.
fn ingest(log: Log, params: &IngestParams, writer: &mut StageWriter) -> Result<()> {
    if params.max_offset_ns < 0 {
        return Err(Error::InvalidArgument("max offset must be >= 0".into()));
    }
    let bar = crate::progress::bar(log.scans.len() as u64, "ingest");
    let loaded: Vec<(u64, usize)> = log
        .scans
        .par_iter()
        .map(|s| {
            let scan = crate::io::pointcloud::read_scan(&s.path)?;
            bar.inc(1);
            Ok((scan.cloud.len() as u64, scan.dropped_non_finite))
        })
        .collect::<Result<_>>()?;
    bar.finish_and_clear();

    let mut dropped_total = 0usize;
    let mut empty = Vec::new();
    for (scan, &(points, dropped)) in log.scans.iter().zip(&loaded) {
        dropped_total += dropped;
        if dropped > 0 {
            writer.warn(format!(
                "{}: {dropped} points with NaN/Inf coordinates dropped",
                scan.path.display()
            ));
        }
        if points == 0 {
            empty.push(scan.index as usize);
            writer.warn(format!(
                "{}: empty scan, left out of the pairing",
                scan.path.display()
            ));
        }
    }
    let scan_ns: Vec<i64> = log.scans.iter().map(|s| s.timestamp_ns).collect();
    let frame_ns: Vec<i64> = log.frames.iter().map(|f| f.timestamp_ns).collect();
    // Empty scans cannot be paired: pair against the others, then map back.
    let usable: Vec<usize> = (0..log.scans.len())
        .filter(|i| !empty.contains(i))
        .collect();
    let usable_ns: Vec<i64> = usable.iter().map(|&i| scan_ns[i]).collect();
    let mut pairing = pair_by_time(&frame_ns, &usable_ns, params.max_offset_ns);
    for p in &mut pairing.pairs {
        p.scan = usable[p.scan];
    }
    pairing.unused_scans = (0..log.scans.len())
        .filter(|s| !pairing.pairs.iter().any(|p| p.scan == *s))
        .collect();
    if log.frames.is_empty() {
        writer.warn("a LiDAR-only log: no frames to pair with the scans");
    } else if pairing.pairs.is_empty() {
        return Err(Error::bad_file(
            &log.root,
            format!(
                "no frame has a scan within {} ms: check CAM.csv / LIDAR.csv time bases",
                params.max_offset_ns as f64 / 1e6
            ),
        ));
    }
    if !pairing.unmatched_frames.is_empty() {
        writer.warn(format!(
            "{} frames have no scan within the window",
            pairing.unmatched_frames.len()
        ));
    }

    writer.write_csv(
        "frames.csv",
        &["index", "timestamp_ns", "path"],
        log.frames.iter().map(|f| {
            vec![
                f.index.to_string(),
                f.timestamp_ns.to_string(),
                f.path.display().to_string(),
            ]
        }),
    )?;
    writer.write_csv(
        "scans.csv",
        &[
            "index",
            "timestamp_ns",
            "points",
            "dropped_non_finite",
            "path",
        ],
        log.scans.iter().zip(&loaded).map(|(s, &(n, d))| {
            vec![
                s.index.to_string(),
                s.timestamp_ns.to_string(),
                n.to_string(),
                d.to_string(),
                s.path.display().to_string(),
            ]
        }),
    )?;
    writer.write_csv(
        "pairs.csv",
        &["frame", "scan", "offset_ns"],
        pairing.pairs.iter().map(|p| {
            vec![
                p.frame.to_string(),
                p.scan.to_string(),
                p.offset_ns.to_string(),
            ]
        }),
    )?;
    let ingested = IngestedLog {
        log,
        pairing,
        scan_points: loaded.iter().map(|l| l.0).collect(),
    };
    writer.write(
        "log.json",
        &serde_json::to_vec_pretty(&ingested).expect("log serialises"),
    )?;
    writer.count("frames", ingested.log.frames.len());
    writer.count("scans", ingested.log.scans.len());
    writer.count("pairs", ingested.pairing.pairs.len());
    writer.count("unmatched_frames", ingested.pairing.unmatched_frames.len());
    writer.count("unused_scans", ingested.pairing.unused_scans.len());
    writer.count("empty_scans", empty.len());
    writer.count("dropped_non_finite_points", dropped_total);
    writer.count("scan_points", ingested.scan_points.iter().sum::<u64>());
    Ok(())
}

/// Read `ingest/log.json` of a run.
pub fn load(stage_dir: &Path) -> Result<IngestedLog> {
    let path = stage_dir.join("log.json");
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| Error::bad_file(&path, format!("not an ingest log: {e}")))
}
