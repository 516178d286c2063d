//! `omnisplat sweep --run RUN`: the seed paper's comparison. Vanilla
//! (SfM-only), no-prism (SfM + the whole coloured map) and ours(n) (SfM +
//! PRISM's n points per colour bin) for a list of n, each trained and
//! evaluated with the same cameras, split, iteration budget and renderer
//! over a list of seeds, then tabulated with deltas against vanilla.
//!
//! Each training is an ordinary `train` stage folder,
//! `RUN/sweep/<variant>/seed_<s>/` (its own `stage.json`, model, renders),
//! reused when up to date, so an interrupted sweep resumes where it stopped
//! and a second one only tabulates. The tables are computed from those
//! `stage.json` files alone ([`tabulate`]):
//!
//! - `sweep_runs.csv`: one row per (variant, seed);
//! - `sweep.csv` / `sweep.md`: one row per variant, means over the seeds,
//!   the PSNR spread (max − min over seeds), and ΔPSNR / ΔSSIM / ΔLPIPS
//!   against vanilla's means; `delta_exceeds_spread` says whether ΔPSNR is
//!   larger than both the variant's and vanilla's spread, the test
//!   of a real advantage.
//!
//! The seed changes the order of the training views and the samples of
//! split Gaussians; the datasets and their initial points are fixed.
//!
//! With `--cameras pinhole,erp` every variant is also trained on its
//! panoramas (`<variant>_erp`, issue 16): same init, iterations and seeds,
//! and every training, whichever camera it trained on, is also scored on
//! the held-out panoramas rendered as ERP (`erp_psnr`, `erp_ssim`,
//! `erp_lpips`), the yardstick both cameras share. Deltas compare a
//! variant with vanilla on the same camera. With `--depth` every variant
//! trained on its panoramas is trained once more with the LiDAR depth loss
//! (`<variant>_erp_depth`), and on a log with ground-truth depth every
//! training reports the held-out panoramas' depth error (`erp_depth_abs_rel`,
//! `erp_depth_rmse_m`).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::artifacts::{csv_table, StageRecord};
use crate::error::{Error, Result};
use crate::gpu::Compute;
use crate::io::atomic::write_atomic;
use crate::splat::dataset::ViewCamera;
use crate::stages::fuse::{ours_name, NO_PRISM, VANILLA};
use crate::stages::train::{erp_depth_name, erp_name, Init, TrainDatasetStage, TrainStageParams};
use crate::stages::{run_stage, Context, Reuse};

/// What to sweep.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SweepParams {
    /// PRISM's n of the `ours_n<N>` variants.
    pub ns: Vec<u32>,
    /// Also train `no-prism` (the whole map: slow at demo scale).
    pub no_prism: bool,
    pub seeds: Vec<u64>,
    /// The cameras every variant is trained through (pinhole: the cube
    /// faces; erp: the panoramas).
    pub cameras: Vec<ViewCamera>,
    /// Also train every panorama variant with LiDAR depth supervision.
    pub depth: bool,
    /// One budget for all (its `train.seed` and `camera` are replaced by
    /// each seed and camera).
    pub train: TrainStageParams,
}

/// One variant of the sweep: its name, its dataset folder, PRISM's n and
/// the camera it trains through.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Variant {
    pub name: String,
    /// The folder under `RUN/fuse`.
    pub dataset: String,
    pub n: Option<u32>,
    pub camera: ViewCamera,
    /// Trained with the LiDAR depth loss.
    pub depth: bool,
}

impl SweepParams {
    /// Vanilla, then no-prism (when asked), then ours(n) by increasing n,
    /// each through every camera in turn (`<name>_erp` on the panoramas).
    pub fn variants(&self) -> Vec<Variant> {
        let mut datasets = vec![(VANILLA.to_string(), None)];
        if self.no_prism {
            datasets.push((NO_PRISM.to_string(), None));
        }
        let mut ns = self.ns.clone();
        ns.sort_unstable();
        datasets.extend(ns.into_iter().map(|n| (ours_name(n), Some(n))));
        datasets
            .into_iter()
            .flat_map(|(dataset, n)| {
                let with_depth = self.depth && self.cameras.contains(&ViewCamera::Erp);
                self.cameras
                    .iter()
                    .map(|&camera| (camera, false))
                    .chain(with_depth.then_some((ViewCamera::Erp, true)))
                    .map(move |(camera, depth)| Variant {
                        name: match (camera, depth) {
                            (ViewCamera::Pinhole, _) => dataset.clone(),
                            (ViewCamera::Erp, false) => erp_name(&dataset),
                            (ViewCamera::Erp, true) => erp_depth_name(&dataset),
                        },
                        dataset: dataset.clone(),
                        n,
                        camera,
                        depth,
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    }

    fn check(&self) -> Result<()> {
        let ns: Vec<u64> = self.ns.iter().map(|&n| n as u64).collect();
        check_list("sweep n", &ns, true)?;
        check_list("sweep seeds", &self.seeds, false)?;
        let mut cameras = self.cameras.clone();
        cameras.dedup();
        if self.cameras.is_empty() || cameras.len() != self.cameras.len() {
            return Err(Error::InvalidArgument(format!(
                "sweep cameras {:?}: give each of pinhole, erp at most once, and at least one",
                self.cameras
            )));
        }
        if self.seeds.is_empty() {
            return Err(Error::InvalidArgument(
                "sweep seeds: the list is empty".into(),
            ));
        }
        if self.depth && !self.cameras.contains(&ViewCamera::Erp) {
            return Err(Error::InvalidArgument(
                "sweep --depth trains the panorama variants with depth: add erp to --cameras"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// A list without duplicates (and without zeros where `positive`).
fn check_list(what: &str, xs: &[u64], positive: bool) -> Result<()> {
    let mut seen = BTreeSet::new();
    for &x in xs {
        if positive && x == 0 {
            return Err(Error::InvalidArgument(format!(
                "{what}: 0 is not a PRISM n (at least one point per colour bin)"
            )));
        }
        if !seen.insert(x) {
            return Err(Error::InvalidArgument(format!(
                "{what}: {x} appears twice in the list"
            )));
        }
    }
    Ok(())
}

/// A comma-separated list of numbers (`--n 1,5,10`): every item a
/// non-negative integer, none twice, none zero where `positive`. For the
/// command line's `value_parser`.
pub fn parse_list(s: &str, positive: bool) -> std::result::Result<Vec<u64>, String> {
    let xs = s
        .split(',')
        .map(|t| {
            let t = t.trim();
            t.parse::<u64>()
                .map_err(|_| format!("'{t}' is not a non-negative integer (in '{s}')"))
        })
        .collect::<std::result::Result<Vec<u64>, String>>()?;
    check_list(&format!("'{s}'"), &xs, positive).map_err(|e| e.to_string())?;
    Ok(xs)
}

/// The folder of one training of the sweep.
pub fn run_dir(sweep: &Path, variant: &str, seed: u64) -> PathBuf {
    sweep.join(variant).join(format!("seed_{seed}"))
}

/// Train every (variant, seed) of `params` from `RUN/fuse` into
/// `RUN/sweep`, reusing what is up to date, then write the tables. Every
/// variant's dataset is checked before the first training starts.
pub fn run(compute: &Compute, run: &Path, params: &SweepParams) -> Result<SweepTables> {
    params.check()?;
    let fuse = run.join("fuse");
    let variants = params.variants();
    for v in &variants {
        let dir = fuse.join(&v.dataset);
        if !dir.join("sparse").join("0").is_dir() {
            return Err(Error::bad_file(
                &dir,
                format!(
                    "the sweep's variant {} is missing from the fusion folder (fuse writes \
                     ours_n<N> for the prism stage's n and sweep; run with --prism-sweep \
                     including it, or leave it out of --n)",
                    v.dataset
                ),
            ));
        }
        if v.camera == ViewCamera::Erp {
            crate::splat::erp_dataset::Panoramas::read(&dir)?;
        }
        if v.depth && crate::splat::depth::DepthIndex::read(&dir)?.is_none_or(|i| i.lidar.is_none())
        {
            return Err(Error::bad_file(
                dir.join(crate::splat::depth::DEPTH_FILE),
                "no LiDAR depth in this dataset (fuse writes it when the gate kept the LiDAR): \
                 sweep --depth cannot train it",
            ));
        }
    }
    let sweep = run.join("sweep");
    std::fs::create_dir_all(&sweep).map_err(|e| Error::io(&sweep, e))?;
    let ctx = Context::new(compute, run);
    let total = variants.len() * params.seeds.len();
    for (k, (v, &seed)) in variants
        .iter()
        .flat_map(|v| params.seeds.iter().map(move |s| (v, s)))
        .enumerate()
    {
        let mut train = params.train.clone();
        train.train.seed = seed;
        train.camera = v.camera;
        train.train.depth = v.depth.then(|| train.train.depth.unwrap_or_default());
        let stage = TrainDatasetStage {
            dataset: std::fs::canonicalize(fuse.join(&v.dataset))
                .map_err(|e| Error::io(fuse.join(&v.dataset), e))?,
            init: Init::Dataset,
            params: train,
        };
        tracing::info!("sweep {}/{total}: {} seed {seed}", k + 1, v.name);
        run_stage(
            &ctx,
            &stage,
            &run_dir(&sweep, &v.name, seed),
            Reuse::IfUpToDate,
        )?;
    }
    let tables = tabulate(&sweep, &variants, &params.seeds)?;
    tables.write(&sweep)?;
    Ok(tables)
}

/// One training's numbers, from its `stage.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunRow {
    pub variant: String,
    pub n: Option<u32>,
    pub camera: ViewCamera,
    pub seed: u64,
    pub init_points: u64,
    pub iterations: u64,
    pub psnr: f64,
    pub ssim: f64,
    pub lpips: Option<f64>,
    pub train_seconds: f64,
    pub gaussians: u64,
    pub model_mb: f64,
    pub peak_device_mb: f64,
    /// The memory planner's estimate for a GPU at the most Gaussians the
    /// run held (present on every device; the CPU path's peak is 0).
    pub predicted_device_mb: Option<f64>,
    /// On the held-out panoramas (when the dataset has them).
    pub erp_psnr: Option<f64>,
    pub erp_ssim: Option<f64>,
    pub erp_lpips: Option<f64>,
    /// The held-out panoramas' depth against ground truth (a synthetic log).
    pub erp_depth_abs_rel: Option<f64>,
    pub erp_depth_rmse_m: Option<f64>,
}

/// One variant over its seeds, with deltas against vanilla.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VariantRow {
    pub variant: String,
    pub n: Option<u32>,
    pub camera: ViewCamera,
    /// Trained with the LiDAR depth loss.
    pub depth: bool,
    pub seeds: usize,
    pub init_points: u64,
    pub psnr: f64,
    /// max − min of PSNR over the seeds.
    pub psnr_spread: f64,
    pub ssim: f64,
    pub lpips: Option<f64>,
    pub train_seconds: f64,
    pub gaussians: f64,
    pub model_mb: f64,
    pub peak_device_mb: f64,
    pub predicted_device_mb: Option<f64>,
    /// Means over the seeds on the held-out panoramas (when every seed has them).
    pub erp_psnr: Option<f64>,
    pub erp_ssim: Option<f64>,
    pub erp_lpips: Option<f64>,
    pub erp_depth_abs_rel: Option<f64>,
    pub erp_depth_rmse_m: Option<f64>,
    pub delta_psnr: Option<f64>,
    pub delta_ssim: Option<f64>,
    pub delta_lpips: Option<f64>,
    /// ΔPSNR above both this variant's and vanilla's spread.
    pub delta_exceeds_spread: Option<bool>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SweepTables {
    pub runs: Vec<RunRow>,
    pub variants: Vec<VariantRow>,
}

fn count_f64(record: &StageRecord, file: &Path, key: &str) -> Result<f64> {
    record
        .counts
        .get(key)
        .and_then(|v| v.as_f64())
        .ok_or_else(|| Error::bad_file(file, format!("no number '{key}' in its counts")))
}

/// The model a train folder's record lists last (its highest iteration).
fn model_bytes(record: &StageRecord) -> u64 {
    record
        .outputs
        .iter()
        .filter(|o| o.path.ends_with("point_cloud.ply"))
        .max_by_key(|o| {
            o.path
                .split('/')
                .find_map(|p| p.strip_prefix("iteration_")?.parse::<u64>().ok())
                .unwrap_or(0)
        })
        .map_or(0, |o| o.bytes)
}

/// Read one training's `stage.json` into a row.
pub fn read_run(dir: &Path, variant: &Variant, seed: u64) -> Result<RunRow> {
    let file = dir.join("stage.json");
    let bytes = std::fs::read(&file).map_err(|e| Error::io(&file, e))?;
    let record: StageRecord = serde_json::from_slice(&bytes)
        .map_err(|e| Error::bad_file(&file, format!("not a stage record: {e}")))?;
    if record.stage != "train" {
        return Err(Error::bad_file(
            &file,
            format!("a '{}' stage record, not a training", record.stage),
        ));
    }
    let c = |k: &str| count_f64(&record, &file, k);
    let maybe = |k: &str| record.counts.get(k).and_then(|v| v.as_f64());
    Ok(RunRow {
        variant: variant.name.clone(),
        n: variant.n,
        camera: variant.camera,
        seed,
        init_points: c("init_gaussians")? as u64,
        iterations: c("iterations")? as u64,
        psnr: c("test_psnr")?,
        ssim: c("test_ssim")?,
        lpips: record.counts.get("test_lpips").and_then(|v| v.as_f64()),
        train_seconds: c("train_seconds")?,
        gaussians: c("gaussians")? as u64,
        model_mb: model_bytes(&record) as f64 / 1e6,
        peak_device_mb: record.peak_device_bytes as f64 / 1e6,
        predicted_device_mb: record
            .counts
            .get("predicted_peak_bytes")
            .and_then(|v| v.as_f64())
            .map(|b| b / 1e6),
        erp_psnr: maybe("test_erp_psnr"),
        erp_ssim: maybe("test_erp_ssim"),
        erp_lpips: maybe("test_erp_lpips"),
        erp_depth_abs_rel: maybe("test_erp_depth_abs_rel"),
        erp_depth_rmse_m: maybe("test_erp_depth_rmse_m"),
    })
}

fn mean(xs: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = xs.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    s / n.max(1) as f64
}

/// The tables of `sweep/<variant>/seed_<s>/stage.json` for every variant
/// and seed (an error naming the file when one is missing or unreadable).
pub fn tabulate(sweep: &Path, variants: &[Variant], seeds: &[u64]) -> Result<SweepTables> {
    let mut runs = Vec::new();
    for v in variants {
        for &s in seeds {
            runs.push(read_run(&run_dir(sweep, &v.name, s), v, s)?);
        }
    }
    let aggregate = |v: &Variant| -> VariantRow {
        let rs: Vec<&RunRow> = runs.iter().filter(|r| r.variant == v.name).collect();
        let psnrs = rs.iter().map(|r| r.psnr);
        let lpips: Option<Vec<f64>> = rs.iter().map(|r| r.lpips).collect();
        let mean_of = |f: fn(&RunRow) -> Option<f64>| -> Option<f64> {
            let xs: Option<Vec<f64>> = rs.iter().map(|r| f(r)).collect();
            xs.map(|x| mean(x.into_iter()))
        };
        VariantRow {
            variant: v.name.clone(),
            n: v.n,
            camera: v.camera,
            depth: v.depth,
            seeds: rs.len(),
            init_points: rs.first().map_or(0, |r| r.init_points),
            psnr: mean(psnrs.clone()),
            psnr_spread: psnrs.clone().fold(f64::NEG_INFINITY, f64::max)
                - psnrs.fold(f64::INFINITY, f64::min),
            ssim: mean(rs.iter().map(|r| r.ssim)),
            lpips: lpips.map(|l| mean(l.into_iter())),
            train_seconds: mean(rs.iter().map(|r| r.train_seconds)),
            gaussians: mean(rs.iter().map(|r| r.gaussians as f64)),
            model_mb: mean(rs.iter().map(|r| r.model_mb)),
            peak_device_mb: rs.iter().map(|r| r.peak_device_mb).fold(0.0, f64::max),
            predicted_device_mb: rs
                .iter()
                .map(|r| r.predicted_device_mb)
                .collect::<Option<Vec<f64>>>()
                .map(|v| v.into_iter().fold(0.0, f64::max)),
            erp_psnr: mean_of(|r| r.erp_psnr),
            erp_ssim: mean_of(|r| r.erp_ssim),
            erp_lpips: mean_of(|r| r.erp_lpips),
            erp_depth_abs_rel: mean_of(|r| r.erp_depth_abs_rel),
            erp_depth_rmse_m: mean_of(|r| r.erp_depth_rmse_m),
            delta_psnr: None,
            delta_ssim: None,
            delta_lpips: None,
            delta_exceeds_spread: None,
        }
    };
    let mut rows: Vec<VariantRow> = variants.iter().map(aggregate).collect();
    // Each camera's rows against vanilla through the same camera (its
    // held-out views are that camera's), with or without depth alike.
    let bases: Vec<VariantRow> = variants
        .iter()
        .zip(&rows)
        .filter(|(v, _)| v.dataset == VANILLA)
        .map(|(_, r)| r.clone())
        .collect();
    for base in bases {
        for r in rows.iter_mut().filter(|r| {
            r.camera == base.camera && r.depth == base.depth && r.variant != base.variant
        }) {
            let d = r.psnr - base.psnr;
            r.delta_psnr = Some(d);
            r.delta_ssim = Some(r.ssim - base.ssim);
            r.delta_lpips = r.lpips.zip(base.lpips).map(|(a, b)| a - b);
            r.delta_exceeds_spread = Some(d > r.psnr_spread.max(base.psnr_spread));
        }
    }
    Ok(SweepTables {
        runs,
        variants: rows,
    })
}

fn camera_name(camera: ViewCamera) -> String {
    serde_json::to_value(camera)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

fn opt(x: Option<f64>, digits: usize) -> String {
    x.map_or(String::new(), |x| format!("{x:.digits$}"))
}

fn signed(x: Option<f64>, digits: usize) -> String {
    x.map_or(String::new(), |x| format!("{x:+.digits$}"))
}

impl SweepTables {
    pub const VARIANT_HEADER: [&'static str; 24] = [
        "variant",
        "n",
        "camera",
        "seeds",
        "init_points",
        "psnr",
        "psnr_spread",
        "ssim",
        "lpips",
        "train_seconds",
        "gaussians",
        "model_mb",
        "peak_device_mb",
        "predicted_device_mb",
        "erp_psnr",
        "erp_ssim",
        "erp_lpips",
        "erp_depth_abs_rel",
        "erp_depth_rmse_m",
        "delta_psnr",
        "delta_ssim",
        "delta_lpips",
        "delta_exceeds_spread",
        "iterations",
    ];

    fn variant_fields(&self, r: &VariantRow) -> Vec<String> {
        let iterations = self
            .runs
            .iter()
            .find(|x| x.variant == r.variant)
            .map_or(0, |x| x.iterations);
        vec![
            r.variant.clone(),
            r.n.map_or(String::new(), |n| n.to_string()),
            camera_name(r.camera),
            r.seeds.to_string(),
            r.init_points.to_string(),
            format!("{:.3}", r.psnr),
            format!("{:.3}", r.psnr_spread),
            format!("{:.4}", r.ssim),
            opt(r.lpips, 4),
            format!("{:.1}", r.train_seconds),
            format!("{:.0}", r.gaussians),
            format!("{:.2}", r.model_mb),
            format!("{:.1}", r.peak_device_mb),
            opt(r.predicted_device_mb, 1),
            opt(r.erp_psnr, 3),
            opt(r.erp_ssim, 4),
            opt(r.erp_lpips, 4),
            opt(r.erp_depth_abs_rel, 4),
            opt(r.erp_depth_rmse_m, 3),
            signed(r.delta_psnr, 3),
            signed(r.delta_ssim, 4),
            signed(r.delta_lpips, 4),
            r.delta_exceeds_spread
                .map_or(String::new(), |b| if b { "yes" } else { "no" }.into()),
            iterations.to_string(),
        ]
    }

    /// `sweep_runs.csv`, `sweep.csv` and `sweep.md` into `dir`, each atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let runs_header = [
            "variant",
            "n",
            "camera",
            "seed",
            "init_points",
            "iterations",
            "psnr",
            "ssim",
            "lpips",
            "train_seconds",
            "gaussians",
            "model_mb",
            "peak_device_mb",
            "predicted_device_mb",
            "erp_psnr",
            "erp_ssim",
            "erp_lpips",
            "erp_depth_abs_rel",
            "erp_depth_rmse_m",
        ];
        let run_rows = self.runs.iter().map(|r| {
            vec![
                r.variant.clone(),
                r.n.map_or(String::new(), |n| n.to_string()),
                camera_name(r.camera),
                r.seed.to_string(),
                r.init_points.to_string(),
                r.iterations.to_string(),
                format!("{:.4}", r.psnr),
                format!("{:.5}", r.ssim),
                opt(r.lpips, 5),
                format!("{:.2}", r.train_seconds),
                r.gaussians.to_string(),
                format!("{:.3}", r.model_mb),
                format!("{:.2}", r.peak_device_mb),
                opt(r.predicted_device_mb, 2),
                opt(r.erp_psnr, 4),
                opt(r.erp_ssim, 5),
                opt(r.erp_lpips, 5),
                opt(r.erp_depth_abs_rel, 5),
                opt(r.erp_depth_rmse_m, 4),
            ]
        });
        let table_err = |name: &str| {
            let path = dir.join(name);
            move |e: String| Error::Stage(format!("{}: {e}", path.display()))
        };
        let bytes = csv_table(&runs_header, run_rows).map_err(table_err("sweep_runs.csv"))?;
        write_atomic(&dir.join("sweep_runs.csv"), &bytes)?;
        let rows = self.variants.iter().map(|r| self.variant_fields(r));
        let bytes = csv_table(&Self::VARIANT_HEADER, rows).map_err(table_err("sweep.csv"))?;
        write_atomic(&dir.join("sweep.csv"), &bytes)?;
        write_atomic(&dir.join("sweep.md"), self.markdown().as_bytes())
    }

    /// The comparison table as markdown (what `demo` prints).
    pub fn markdown(&self) -> String {
        let h = &Self::VARIANT_HEADER;
        let mut md = format!("| {} |\n|{}\n", h.join(" | "), "---|".repeat(h.len()));
        for r in &self.variants {
            md.push_str(&format!("| {} |\n", self.variant_fields(r).join(" | ")));
        }
        md
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A train stage record with these counts (and a model output).
    fn record(dir: &Path, psnr: f64, ssim: f64, lpips: Option<f64>, model_bytes: u64) {
        let mut counts = serde_json::json!({
            "init_gaussians": 1000, "iterations": 300, "test_psnr": psnr,
            "test_ssim": ssim, "train_seconds": 12.5, "gaussians": 1100,
        });
        if let Some(l) = lpips {
            counts["test_lpips"] = l.into();
        }
        // The planner's estimate, distinct per training (max over seeds below).
        counts["predicted_peak_bytes"] = ((model_bytes * 3) as f64 + psnr * 1000.0).round().into();
        let rec = serde_json::json!({
            "stage": "train", "format_version": "1", "fingerprint": "x",
            "parameters": {}, "inputs": [], "upstream": [],
            "outputs": [
                {"path": "point_cloud/iteration_7/point_cloud.ply", "bytes": 5, "sha256": ""},
                {"path": "point_cloud/iteration_300/point_cloud.ply", "bytes": model_bytes, "sha256": ""},
                {"path": "eval.csv", "bytes": 99999999, "sha256": ""}
            ],
            "counts": counts, "seconds": 13.0, "peak_device_bytes": 2_000_000,
            "device": "cpu", "warnings": []
        });
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("stage.json"), serde_json::to_vec(&rec).unwrap()).unwrap();
    }

    fn params(ns: Vec<u32>, seeds: Vec<u64>) -> SweepParams {
        SweepParams {
            ns,
            no_prism: false,
            seeds,
            cameras: vec![ViewCamera::Pinhole],
            depth: false,
            train: TrainStageParams::quick(),
        }
    }

    #[test]
    fn depth_variants_train_the_panoramas_again_and_report_the_depth_error() {
        let tmp = tempfile::tempdir().unwrap();
        let sweep = tmp.path();
        let p = SweepParams {
            cameras: vec![ViewCamera::Pinhole, ViewCamera::Erp],
            depth: true,
            ..params(vec![10], vec![0])
        };
        let names: Vec<String> = p.variants().into_iter().map(|v| v.name).collect();
        assert_eq!(
            names,
            [
                "vanilla",
                "vanilla_erp",
                "vanilla_erp_depth",
                "ours_n10",
                "ours_n10_erp",
                "ours_n10_erp_depth"
            ]
        );
        for (name, psnr, rel) in [
            ("vanilla", 20.0, 0.5),
            ("vanilla_erp", 18.0, 0.4),
            ("vanilla_erp_depth", 18.5, 0.1),
            ("ours_n10", 21.0, 0.45),
            ("ours_n10_erp", 20.0, 0.3),
            ("ours_n10_erp_depth", 20.25, 0.05),
        ] {
            let dir = run_dir(sweep, name, 0);
            record_with_erp(&dir, psnr, psnr);
            let path = dir.join("stage.json");
            let mut rec: serde_json::Value =
                serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
            rec["counts"]["test_erp_depth_abs_rel"] = rel.into();
            rec["counts"]["test_erp_depth_rmse_m"] = (10.0 * rel).into();
            std::fs::write(&path, serde_json::to_vec(&rec).unwrap()).unwrap();
        }
        let t = tabulate(sweep, &p.variants(), &p.seeds).unwrap();
        let row = |name: &str| t.variants.iter().find(|r| r.variant == name).unwrap();
        assert_eq!(row("ours_n10_erp_depth").erp_depth_abs_rel, Some(0.05));
        assert_eq!(row("ours_n10_erp_depth").erp_depth_rmse_m, Some(0.5));
        // Against vanilla on the panoramas with depth; without, as before.
        assert_eq!(row("ours_n10_erp_depth").delta_psnr, Some(1.75));
        assert_eq!(row("ours_n10_erp").delta_psnr, Some(2.0));
        assert_eq!(row("vanilla_erp_depth").delta_psnr, None);
        let bad = SweepParams {
            cameras: vec![ViewCamera::Pinhole],
            depth: true,
            ..params(vec![10], vec![0])
        };
        assert!(bad.check().unwrap_err().to_string().contains("add erp"));
    }

    /// A record with its held-out panoramas' PSNR added.
    fn record_with_erp(dir: &Path, psnr: f64, erp_psnr: f64) {
        record(dir, psnr, 0.7, None, 1_000_000);
        let path = dir.join("stage.json");
        let mut rec: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        rec["counts"]["test_erp_psnr"] = erp_psnr.into();
        rec["counts"]["test_erp_ssim"] = 0.5.into();
        std::fs::write(&path, serde_json::to_vec(&rec).unwrap()).unwrap();
    }

    #[test]
    fn each_camera_is_compared_with_vanilla_on_the_same_camera() {
        let tmp = tempfile::tempdir().unwrap();
        let sweep = tmp.path();
        let p = SweepParams {
            cameras: vec![ViewCamera::Pinhole, ViewCamera::Erp],
            ..params(vec![10], vec![0])
        };
        let variants = p.variants();
        let names: Vec<(&str, &str)> = variants
            .iter()
            .map(|v| (v.name.as_str(), v.dataset.as_str()))
            .collect();
        assert_eq!(
            names,
            [
                ("vanilla", "vanilla"),
                ("vanilla_erp", "vanilla"),
                ("ours_n10", "ours_n10"),
                ("ours_n10_erp", "ours_n10")
            ]
        );
        // Faces' PSNR 20 / 21; on the panoramas 15 / 16 for the faces'
        // models and 18 / 20 for the panoramas' own.
        record_with_erp(&run_dir(sweep, "vanilla", 0), 20.0, 15.0);
        record_with_erp(&run_dir(sweep, "vanilla_erp", 0), 18.0, 18.0);
        record_with_erp(&run_dir(sweep, "ours_n10", 0), 21.0, 16.0);
        record_with_erp(&run_dir(sweep, "ours_n10_erp", 0), 20.0, 20.0);
        let t = tabulate(sweep, &variants, &p.seeds).unwrap();
        let row = |name: &str| t.variants.iter().find(|r| r.variant == name).unwrap();
        assert_eq!(row("vanilla_erp").delta_psnr, None, "a reference itself");
        assert_eq!(row("ours_n10").delta_psnr, Some(1.0));
        assert_eq!(
            row("ours_n10_erp").delta_psnr,
            Some(2.0),
            "against vanilla_erp"
        );
        assert_eq!(row("ours_n10_erp").camera, ViewCamera::Erp);
        assert_eq!(row("ours_n10").erp_psnr, Some(16.0));
        assert_eq!(row("ours_n10_erp").erp_psnr, Some(20.0));
        assert_eq!(row("ours_n10_erp").n, Some(10));
        let md = t.markdown();
        assert!(md.contains("| ours_n10_erp | 10 | erp |"), "{md}");
        let bad = SweepParams {
            cameras: vec![ViewCamera::Erp, ViewCamera::Erp],
            ..params(vec![10], vec![0])
        };
        assert!(bad
            .check()
            .unwrap_err()
            .to_string()
            .contains("at most once"));
    }

    #[test]
    fn tables_come_from_the_per_training_records() {
        let tmp = tempfile::tempdir().unwrap();
        let sweep = tmp.path();
        let p = params(vec![10, 5], vec![0, 1, 2]);
        let variants = p.variants();
        let names: Vec<&str> = variants.iter().map(|v| v.name.as_str()).collect();
        assert_eq!(names, ["vanilla", "ours_n5", "ours_n10"]);
        // vanilla 20.0 ± 0.1, ours_n5 within vanilla's spread, ours_n10 +1 dB.
        for (s, dv) in [(0, -0.1), (1, 0.0), (2, 0.1)] {
            record(
                &run_dir(sweep, "vanilla", s),
                20.0 + dv,
                0.70,
                Some(0.30),
                2_000_000,
            );
            record(
                &run_dir(sweep, "ours_n5", s),
                20.05 + dv,
                0.71,
                Some(0.28),
                3_000_000,
            );
            record(
                &run_dir(sweep, "ours_n10", s),
                21.0 + dv / 2.0,
                0.75,
                Some(0.25),
                4_000_000,
            );
        }
        let t = tabulate(sweep, &variants, &p.seeds).unwrap();
        assert_eq!(t.runs.len(), 9);
        let row = |name: &str| t.variants.iter().find(|r| r.variant == name).unwrap();
        let (van, n5, n10) = (row("vanilla"), row("ours_n5"), row("ours_n10"));
        assert!((van.psnr - 20.0).abs() < 1e-12 && (van.psnr_spread - 0.2).abs() < 1e-12);
        assert_eq!(van.delta_psnr, None);
        assert!((n10.delta_psnr.unwrap() - 1.0).abs() < 1e-12);
        assert!((n10.psnr_spread - 0.1).abs() < 1e-12);
        assert_eq!(n10.delta_exceeds_spread, Some(true));
        assert!((n5.delta_psnr.unwrap() - 0.05).abs() < 1e-12);
        assert_eq!(
            n5.delta_exceeds_spread,
            Some(false),
            "0.05 dB is inside 0.2 dB of spread"
        );
        assert!((n10.delta_lpips.unwrap() + 0.05).abs() < 1e-12);
        assert!((n10.delta_ssim.unwrap() - 0.05).abs() < 1e-12);
        // The model is the highest iteration's PLY, not the largest file.
        assert!((n10.model_mb - 4.0).abs() < 1e-12);
        let most = t
            .runs
            .iter()
            .filter(|r| r.variant == "ours_n10")
            .filter_map(|r| r.predicted_device_mb)
            .fold(0.0, f64::max);
        assert_eq!(n10.predicted_device_mb, Some(most));
        assert!((most - (12e6 + 21_050.0) / 1e6).abs() < 1e-9, "{most}");
        assert_eq!(n10.n, Some(10));
        t.write(sweep).unwrap();
        let csv = std::fs::read_to_string(sweep.join("sweep.csv")).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines[0], SweepTables::VARIANT_HEADER.join(","));
        assert!(
            lines[3].starts_with("ours_n10,10,pinhole,3,1000,21.000,0.100,"),
            "{}",
            lines[3]
        );
        assert!(lines[3].contains(",+1.000,") && lines[3].contains(",yes,"));
        let md = std::fs::read_to_string(sweep.join("sweep.md")).unwrap();
        assert_eq!(md.lines().count(), 5);
        let runs = std::fs::read_to_string(sweep.join("sweep_runs.csv")).unwrap();
        assert_eq!(runs.lines().count(), 10);

        // Without LPIPS in one record the variant's LPIPS is absent, not 0.
        record(&run_dir(sweep, "ours_n5", 1), 20.05, 0.71, None, 3_000_000);
        let t = tabulate(sweep, &variants, &p.seeds).unwrap();
        assert_eq!(t.variants[1].lpips, None);
        assert_eq!(t.variants[1].delta_lpips, None);

        // A missing or corrupt record is an error naming it.
        std::fs::write(run_dir(sweep, "ours_n5", 2).join("stage.json"), b"{").unwrap();
        let e = tabulate(sweep, &variants, &p.seeds)
            .unwrap_err()
            .to_string();
        assert!(e.contains("ours_n5/seed_2/stage.json"), "{e}");
        std::fs::remove_dir_all(run_dir(sweep, "ours_n10", 1)).unwrap();
        let e = tabulate(sweep, &variants[..1], &p.seeds).map(|_| ());
        assert!(e.is_ok(), "vanilla alone still tabulates");
        let e = tabulate(sweep, &variants, &[1]).unwrap_err().to_string();
        assert!(e.contains("ours_n10/seed_1/stage.json"), "{e}");
    }

    #[test]
    fn bad_lists_are_refused() {
        assert_eq!(parse_list("1, 5,10", true).unwrap(), [1, 5, 10]);
        for (bad, why) in [
            ("1,5,5", "twice"),
            ("0,5", "0 is not"),
            ("5,x", "'x' is not"),
            ("5,,6", "'' is not"),
            ("-1", "'-1' is not"),
        ] {
            let e = parse_list(bad, true).unwrap_err();
            assert!(e.contains(why), "{bad}: {e}");
        }
        assert_eq!(parse_list("0,1", false).unwrap(), [0, 1]);
        assert!(params(vec![5, 5], vec![0]).check().is_err());
        assert!(params(vec![5], vec![]).check().is_err());
        assert!(params(vec![], vec![0]).check().is_ok(), "vanilla alone");
    }

    #[test]
    fn a_missing_variant_is_named_before_any_training() {
        let tmp = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(tmp.path().join("fuse/vanilla/sparse/0")).unwrap();
        let e = run(&Compute::Cpu, tmp.path(), &params(vec![10], vec![0]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("ours_n10") && e.contains("missing"), "{e}");
        assert!(
            !tmp.path().join("sweep").exists(),
            "nothing trained or written"
        );
    }
}
