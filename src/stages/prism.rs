//! `omnisplat prism`: colour-stratified downsampling of a coloured cloud
//! (see [`crate::kernels::prism`]).
//!
//! Outputs in the stage folder: `prism.ply` (x y z float, red green blue
//! uchar) with at most `n` points per colour bin, `bins.csv` (every occupied
//! bin: id, lower edges in 8-bit levels, points, kept), and `stage.json`
//! with the counts (raw points, kept, bins occupied, reduction ratio). With
//! `sweep` it also writes `prism_n<N>.ply` per listed n and `sweep.csv` /
//! `sweep.md` (n, points kept, reduction ratio 1 - kept/raw, PLY bytes).

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::artifacts::{StageRecord, StageWriter};
use crate::error::{Error, Result};
use crate::gpu::Compute;
use crate::io::pointcloud::{read_scan, write_scan, PointCloud, ScanFormat};
use crate::kernels::prism::{self, bin_lower_edges, ColourSpace, PrismOptions};
use crate::stages::{run_stage, Context, Reuse, Stage};

#[derive(Debug, Clone, Serialize)]
pub struct PrismParams {
    /// Points kept per colour bin (at least 1).
    pub n: u32,
    /// Bin width in 8-bit levels, 1..=128.
    pub q: u32,
    pub colour_space: ColourSpace,
    pub seed: u64,
    /// Further values of n to write (`prism_n<N>.ply`, `sweep.csv`, `sweep.md`).
    pub sweep: Vec<u32>,
    /// Statistical outlier removal before sampling (None: off).
    pub outlier_removal: Option<crate::lidar::outliers::OutlierParams>,
}

impl Default for PrismParams {
    fn default() -> Self {
        PrismParams {
            n: 10,
            q: 1,
            colour_space: ColourSpace::Rgb,
            seed: 0,
            sweep: Vec::new(),
            outlier_removal: None,
        }
    }
}

impl PrismParams {
    fn options(&self) -> PrismOptions {
        PrismOptions {
            n: self.n,
            q: self.q,
            space: self.colour_space,
            seed: self.seed,
        }
    }
}

/// One row of `sweep.csv`.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SweepRow {
    pub n: u32,
    pub kept: u64,
    /// 1 - kept / raw (0 for an empty cloud).
    pub reduction_ratio: f64,
    pub file: String,
    pub ply_bytes: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct PrismReport {
    pub raw_points: u64,
    pub kept_points: u64,
    pub bins_occupied: u64,
    pub reduction_ratio: f64,
    /// Points dropped on reading for a non-finite coordinate.
    pub dropped_non_finite: u64,
    /// Empty unless `sweep` was given.
    pub sweep: Vec<SweepRow>,
}

fn reduction(raw: u64, kept: u64) -> f64 {
    if raw == 0 {
        0.0
    } else {
        1.0 - kept as f64 / raw as f64
    }
}

/// The kept points (coordinates and colour only).
fn subset(cloud: &PointCloud, rgb: &[[u8; 3]], kept: &[u32]) -> PointCloud {
    PointCloud {
        points: kept.iter().map(|&i| cloud.points[i as usize]).collect(),
        rgb: Some(kept.iter().map(|&i| rgb[i as usize]).collect()),
        ..Default::default()
    }
}

/// The parameters as `stage.json` records them (and the fingerprint hashes them).
pub fn parameters_json(params: &PrismParams) -> serde_json::Value {
    serde_json::json!({
        "n": params.n,
        "q": params.q,
        "colour_space": params.colour_space,
        "seed": params.seed,
        "sweep": params.sweep,
        "outlier_removal": params.outlier_removal,
    })
}

/// PRISM over a coloured cloud given by path. In a run that is the
/// colorize stage's `coloured_map.ply`, read by content (its digest) rather
/// than as an upstream stage: PRISM reruns only when a colour or point changed.
pub struct PrismStage {
    pub params: PrismParams,
    pub input: PathBuf,
}

impl Stage for PrismStage {
    fn name(&self) -> &'static str {
        "prism"
    }

    fn parameters(&self) -> serde_json::Value {
        parameters_json(&self.params)
    }

    fn inputs(&self, _ctx: &Context) -> Result<Vec<PathBuf>> {
        Ok(vec![self.input.clone()])
    }

    fn run(&self, ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        run_into(ctx.compute, &self.params, &self.input, writer)?;
        Ok(())
    }
}

/// Read `input`, downsample, and write the stage folder `out` (always run,
/// not reused).
pub fn run(
    compute: &Compute,
    params: &PrismParams,
    input: &Path,
    out: &Path,
) -> Result<PrismReport> {
    // Bad parameters fail before the input is read or digested.
    params.options().validate()?;
    let stage = PrismStage {
        params: params.clone(),
        input: input.to_path_buf(),
    };
    run_stage(&Context::beside(compute, out), &stage, out, Reuse::Never)?;
    report(out)
}

/// The report of a prism stage folder, from its `stage.json` counts and
/// `sweep.csv` (what `omnisplat prism` prints, whether the stage ran or was
/// up to date).
pub fn report(stage_dir: &Path) -> Result<PrismReport> {
    let path = stage_dir.join("stage.json");
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let record: StageRecord = serde_json::from_slice(&bytes)
        .map_err(|e| Error::bad_file(&path, format!("not a stage record: {e}")))?;
    let count = |key: &str| {
        record
            .counts
            .get(key)
            .and_then(|v| v.as_u64())
            .ok_or_else(|| Error::bad_file(&path, format!("no count {key}: not a prism stage")))
    };
    let raw = count("raw_points")?;
    let kept = count("kept_points")?;
    let mut sweep = Vec::new();
    let csv_path = stage_dir.join("sweep.csv");
    if csv_path.is_file() {
        let bad = |e: &dyn std::fmt::Display| {
            Error::bad_file(&csv_path, format!("not a PRISM sweep table: {e}"))
        };
        let mut reader = csv::Reader::from_path(&csv_path).map_err(|e| bad(&e))?;
        for row in reader.records() {
            let row = row.map_err(|e| bad(&e))?;
            let field = |i: usize| row.get(i).ok_or_else(|| bad(&"a row is short"));
            let number = |i: usize| -> Result<u64> { field(i)?.parse().map_err(|e| bad(&e)) };
            let (n, kept) = (number(0)?, number(1)?);
            sweep.push(SweepRow {
                n: u32::try_from(n).map_err(|e| bad(&e))?,
                kept,
                // Recomputed exactly; the table rounds it to six digits.
                reduction_ratio: reduction(raw, kept),
                ply_bytes: number(3)?,
                file: field(4)?.to_string(),
            });
        }
    }
    Ok(PrismReport {
        raw_points: raw,
        kept_points: kept,
        bins_occupied: count("bins_occupied")?,
        reduction_ratio: reduction(raw, kept),
        dropped_non_finite: count("dropped_non_finite")?,
        sweep,
    })
}

/// The stage body, into `writer`.
pub fn run_into(
    compute: &Compute,
    params: &PrismParams,
    input: &Path,
    writer: &mut StageWriter,
) -> Result<PrismReport> {
    let options = params.options();
    options.validate()?;
    for &n in &params.sweep {
        PrismOptions { n, ..options }.validate()?;
    }
    let scan = read_scan(input)?;
    let mut cloud = scan.cloud;
    let mut outliers = 0usize;
    if let (Some(sor), Some(_)) = (&params.outlier_removal, &cloud.rgb) {
        let keep = crate::lidar::outliers::statistical_inliers(compute, &cloud.points, sor)?;
        let idx: Vec<u32> = (0..cloud.len() as u32)
            .filter(|&i| keep[i as usize])
            .collect();
        outliers = cloud.len() - idx.len();
        let rgb = cloud.rgb.clone().unwrap_or_default();
        cloud = subset(&cloud, &rgb, &idx);
    }
    let Some(rgb) = cloud.rgb.as_deref() else {
        return Err(Error::bad_file(
            input,
            "the cloud has no colour: PRISM needs per-point red, green and blue attributes \
             (PLY `red green blue`, PCD `rgb`, LAS point format 2 or 3)",
        ));
    };
    if let Some(g) = compute.gpu() {
        g.reset_peak_memory();
    }
    if scan.dropped_non_finite > 0 {
        writer.warn(format!(
            "{}: {} points with a non-finite coordinate were dropped on reading",
            input.display(),
            scan.dropped_non_finite
        ));
    }

    let mut ns = vec![params.n];
    ns.extend(&params.sweep);
    let selection = prism::sweep(compute, rgb, &options, &ns)?;
    let raw = cloud.len() as u64;

    let main = &selection.kept[0];
    write_scan(
        &writer.dir().join("prism.ply"),
        &subset(&cloud, rgb, main),
        ScanFormat::Ply,
    )?;
    writer.record_output("prism.ply");

    let (header, edges): (&[&str], usize) = match params.colour_space {
        ColourSpace::Rgb => (&["bin", "red", "green", "blue", "points", "kept"], 3),
        ColourSpace::Chromaticity => (&["bin", "chroma_r", "chroma_g", "points", "kept"], 2),
    };
    let rows: Vec<Vec<String>> = selection
        .bins
        .iter()
        .map(|b| {
            let mut row = vec![b.bin.to_string()];
            match bin_lower_edges(b.bin, params.q, params.colour_space) {
                Some(e) => row.extend(e.iter().map(u32::to_string)),
                None => row.extend((0..edges).map(|_| "black".to_string())),
            }
            row.push(b.points.to_string());
            row.push(b.points.min(params.n).to_string());
            row
        })
        .collect();
    writer.write_csv("bins.csv", header, rows)?;

    let mut sweep_rows = Vec::new();
    if !params.sweep.is_empty() {
        for (&n, kept) in params.sweep.iter().zip(&selection.kept[1..]) {
            let file = format!("prism_n{n}.ply");
            if sweep_rows.iter().any(|r: &SweepRow| r.file == file) {
                continue;
            }
            let path = writer.dir().join(&file);
            write_scan(&path, &subset(&cloud, rgb, kept), ScanFormat::Ply)?;
            writer.record_output(&file);
            let ply_bytes = std::fs::metadata(&path)
                .map_err(|e| Error::io(&path, e))?
                .len();
            sweep_rows.push(SweepRow {
                n,
                kept: kept.len() as u64,
                reduction_ratio: reduction(raw, kept.len() as u64),
                file,
                ply_bytes,
            });
        }
        writer.write_csv(
            "sweep.csv",
            &["n", "points_kept", "reduction_ratio", "ply_bytes", "file"],
            sweep_rows.iter().map(|r| {
                vec![
                    r.n.to_string(),
                    r.kept.to_string(),
                    format!("{:.6}", r.reduction_ratio),
                    r.ply_bytes.to_string(),
                    r.file.clone(),
                ]
            }),
        )?;
        let mut md = format!(
            "# PRISM sweep\n\n{raw} raw points, {} occupied {} bins (q = {}), seed {}.\n\n\
             | n | points kept | reduction ratio | PLY bytes |\n|---:|---:|---:|---:|\n",
            selection.bins.len(),
            params.colour_space.name(),
            params.q,
            params.seed
        );
        for r in &sweep_rows {
            md.push_str(&format!(
                "| {} | {} | {:.4} | {} |\n",
                r.n, r.kept, r.reduction_ratio, r.ply_bytes
            ));
        }
        writer.write("sweep.md", md.as_bytes())?;
    }

    let report = PrismReport {
        raw_points: raw,
        kept_points: main.len() as u64,
        bins_occupied: selection.bins.len() as u64,
        reduction_ratio: reduction(raw, main.len() as u64),
        dropped_non_finite: scan.dropped_non_finite as u64,
        sweep: sweep_rows,
    };
    writer.count("outliers_removed", outliers);
    writer.count("raw_points", report.raw_points);
    writer.count("kept_points", report.kept_points);
    writer.count("bins_occupied", report.bins_occupied);
    writer.count("bins_total", options.bin_count());
    writer.count("reduction_ratio", report.reduction_ratio);
    writer.count("dropped_non_finite", report.dropped_non_finite);
    tracing::info!(
        raw = report.raw_points,
        kept = report.kept_points,
        bins = report.bins_occupied,
        "prism done"
    );
    Ok(report)
}
