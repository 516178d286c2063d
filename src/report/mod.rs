//! `omnisplat report RUN`: one HTML page that a person opens to judge a run
//! (also written at the end of `run` and `demo`), with its figures beside
//! it, built only from the run's own artifacts: `stage.json`, the stages'
//! CSV, PLY, PNG and JSON files (and, for the overlay check, the ERP frame
//! the run ingested; for the ground-truth track, the trajectory the run was
//! given).
//!
//! A stage that is missing, corrupt or failed costs its own rows and
//! figures: the page says which and why, and shows the rest.
//!
//! Modules: [`collect`] reads the run into a typed summary, [`tables`] its
//! CSV by header name, [`plots`] draws the charts (plotters, SVG),
//! [`overlay`] the LiDAR-over-ERP check, [`renders`] copies the held-out
//! renders, [`html`] writes the page with everything escaped.

pub mod collect;
pub mod html;
pub mod overlay;
pub mod plots;
pub mod renders;
pub mod tables;
pub mod tracks;

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::gpu::Compute;
use crate::io::atomic::{ensure_writable_dir, write_atomic};

use collect::RunInfo;
use html::{Block, Section};
use plots::{AlignStep, FaceCell, MetricPlot, PrismPoint, Track};
use tables::{mean_by_n, metric_name, reference_mean, result_rows, ResultRow, Table};

/// The figure files a report may write beside its page (the render copies
/// go under [`renders::DIR`]). A figure not drawn this time is removed, so
/// the folder never shows one from an earlier report as this run's.
pub const FIGURES: &[&str] = &[
    "trajectory.svg",
    "faces.svg",
    "prism.svg",
    "alignment.svg",
    "psnr.svg",
    "ssim.svg",
    "lpips.svg",
    "train_seconds.svg",
    "peak_memory.svg",
    "model_size.svg",
    "overlay.png",
];

/// Held-out views in the render grid at most.
pub const RENDER_VIEWS: usize = 4;

/// What [`write`] produced.
#[derive(Debug, Clone)]
pub struct Report {
    /// The page.
    pub index: PathBuf,
    /// Figures written beside it (file names, and `renders/...` copies).
    pub figures: Vec<String>,
    /// Sections or figures that could not be drawn, with why.
    pub not_drawn: Vec<String>,
    /// Stages missing, corrupt or failed, in words.
    pub problems: Vec<String>,
    pub overlay: Option<overlay::OverlayCheck>,
}

/// The page of a run when no `--out` is given: `RUN/report/index.html`.
pub fn default_out(run: &Path) -> PathBuf {
    run.join("report").join("index.html")
}

/// Write the report of the run folder `run` to `out` (default
/// [`default_out`]; a folder means its `index.html`), figures beside it.
pub fn write(compute: &Compute, run: &Path, out: Option<&Path>) -> Result<Report> {
    let info = collect::read_run(run)?;
    let index = match out {
        None => default_out(run),
        Some(p) if p.is_dir() => p.join("index.html"),
        Some(p) => p.to_path_buf(),
    };
    let dir = index
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
        .to_path_buf();
    ensure_writable_dir(&dir)?;

    let mut b = Builder {
        compute,
        info: &info,
        dir: &dir,
        figures: Vec::new(),
        not_drawn: Vec::new(),
        overlay: None,
    };
    let steps = [
        ("trajectories", "Trajectories"),
        ("faces", "SfM registration"),
        ("alignment", "Alignment"),
        ("prism", "PRISM"),
        ("training", "Training and held-out quality"),
        ("renders", "Held-out renders"),
        ("overlay", "Overlay check"),
    ];
    let bar = crate::progress::bar(steps.len() as u64, "report");
    let mut sections = Vec::new();
    for (id, title) in steps {
        let blocks = match id {
            "trajectories" => b.trajectories(),
            "faces" => b.faces(),
            "alignment" => b.alignment(),
            "prism" => b.prism(),
            "training" => b.training(),
            "renders" => b.renders(),
            _ => b.overlay(),
        };
        sections.push(Section {
            id,
            title: title.to_string(),
            blocks,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    for f in FIGURES {
        let p = dir.join(f);
        if !b.figures.iter().any(|g| g == f) && p.is_file() {
            std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
        }
    }
    // The page last: it never links a figure that is not written yet.
    write_atomic(&index, html::page(&info, &sections).as_bytes())?;
    let (figures, not_drawn, overlay) = (b.figures, b.not_drawn, b.overlay);
    tracing::info!(
        figures = figures.len(),
        not_drawn = not_drawn.len(),
        "report written to {}",
        index.display()
    );
    Ok(Report {
        index,
        figures,
        not_drawn,
        problems: info.problems(),
        overlay,
    })
}

/// The report at the end of `run` and `demo`, into `RUN/report/`: a
/// failure to write it is a warning, not a failed run. The page, when written.
pub fn after_run(compute: &Compute, run: &Path) -> Option<PathBuf> {
    match write(compute, run, None) {
        Ok(r) => Some(r.index),
        Err(e) => {
            tracing::warn!("the run report was not written: {e}");
            None
        }
    }
}

/// Writes the figures and collects what could not be drawn.
struct Builder<'a> {
    compute: &'a Compute,
    info: &'a RunInfo,
    dir: &'a Path,
    figures: Vec<String>,
    not_drawn: Vec<String>,
    overlay: Option<overlay::OverlayCheck>,
}

/// A count of a stage record as a number, for captions.
fn count(r: &crate::artifacts::StageRecord, key: &str) -> Option<f64> {
    r.counts.get(key)?.as_f64()
}

fn count_text(r: &crate::artifacts::StageRecord, key: &str) -> Option<String> {
    r.counts.get(key).map(|v| match v {
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    })
}

impl Builder<'_> {
    fn stage_dir(&self, name: &str) -> PathBuf {
        self.info.dir.join(name)
    }

    /// A note for what could not be drawn (also listed in the result).
    fn missing(&mut self, what: &str, why: impl std::fmt::Display) -> Block {
        let text = format!("{what} not drawn: {why}");
        self.not_drawn.push(text.clone());
        Block::Note {
            text,
            problem: true,
        }
    }

    /// Run a figure: its caption on success, a note naming the problem otherwise.
    fn figure(
        &mut self,
        file: &str,
        what: &str,
        draw: impl FnOnce(&Path) -> Result<String>,
    ) -> Block {
        match draw(&self.dir.join(file)) {
            Ok(caption) => {
                self.figures.push(file.to_string());
                Block::Figure {
                    file: file.to_string(),
                    caption,
                }
            }
            Err(e) => self.missing(what, e),
        }
    }

    fn trajectories(&mut self) -> Vec<Block> {
        if let Err(why) = self.info.need(&["lidar-map"]) {
            return vec![self.missing("The trajectory plot", why)];
        }
        let mut notes = Vec::new();
        let lidar_dir = self.stage_dir("lidar-map");
        let lidar =
            match crate::stages::lidar_map::read_trajectory(&lidar_dir.join("trajectory.json")) {
                Ok(t) => t,
                Err(e) => return vec![self.missing("The trajectory plot", e)],
            };
        let lidar_xy: Vec<(f64, f64)> = lidar
            .iter()
            .map(|(_, p)| (p.translation.x, p.translation.y))
            .collect();
        let sfm_xy = match self.sfm_in_world() {
            Ok(v) => Some(v),
            Err(why) => {
                notes.push(Block::Note {
                    text: format!("SfM keyframes not shown: {why}"),
                    problem: false,
                });
                None
            }
        };
        let truth_xy = match self.truth_in_world(&lidar) {
            Ok(Some(v)) => Some(v),
            Ok(None) => None,
            Err(why) => {
                notes.push(Block::Note {
                    text: format!("Ground truth not shown: {why}"),
                    problem: true,
                });
                None
            }
        };
        let record = self.info.done("lidar-map").cloned();
        let fig = self.figure("trajectory.svg", "The trajectory plot", |path| {
            plots::trajectories(
                path,
                Track {
                    label: "LiDAR odometry",
                    points: &lidar_xy,
                },
                sfm_xy.as_deref().map(|p| Track {
                    label: "SfM keyframes (world, via align)",
                    points: p,
                }),
                truth_xy.as_deref().map(|p| Track {
                    label: "ground truth",
                    points: p,
                }),
            )?;
            let mut caption = format!(
                "Top-down view (x, y) of the LiDAR trajectory ({} sweeps; the dot marks the first)",
                lidar_xy.len()
            );
            if let Some(p) = &sfm_xy {
                caption.push_str(&format!(
                    ", the {} registered SfM keyframe centres placed in the world by the align stage's similarity",
                    p.len()
                ));
            }
            if truth_xy.is_some() {
                caption.push_str(", and the ground truth moved into the run's world (the first sweep's frame)");
            }
            caption.push('.');
            if let Some(r) = &record {
                if let Some(ate) = count(r, "ate_rmse_m") {
                    caption.push_str(&format!(" LiDAR ATE RMSE {ate:.3} m"));
                    if let Some(d) = count(r, "drift_percent") {
                        caption.push_str(&format!(", drift {d:.2} %"));
                    }
                    caption.push('.');
                }
            }
            Ok(caption)
        });
        let mut blocks = vec![fig];
        blocks.extend(notes);
        blocks
    }

    /// The SfM keyframe centres in the world, (x, y).
    fn sfm_in_world(&self) -> std::result::Result<Vec<(f64, f64)>, String> {
        self.info.need(&["sfm", "align"])?;
        let c = tracks::sfm_centres_in_world(&self.info.dir).map_err(|e| e.to_string())?;
        Ok(c.iter().map(|p| (p.x, p.y)).collect())
    }

    /// The ground truth in the run's world, (x, y); None without one.
    fn truth_in_world(
        &self,
        lidar: &[(i64, crate::geometry::pose::Se3)],
    ) -> std::result::Result<Option<Vec<(f64, f64)>>, String> {
        let Some(record) = self.info.done("lidar-map") else {
            return Ok(None);
        };
        let truth = tracks::truth_in_world(record, lidar).map_err(|e| e.to_string())?;
        Ok(truth.map(|(_, c)| c.iter().map(|p| (p.x, p.y)).collect()))
    }

    fn faces(&mut self) -> Vec<Block> {
        if let Err(why) = self.info.need(&["sfm"]) {
            return vec![self.missing("The registered-faces grid", why)];
        }
        let path = self.stage_dir("sfm").join("faces.csv");
        let record = self.info.done("sfm").cloned();
        let fig = self.figure("faces.svg", "The registered-faces grid", |out| {
            let t = Table::read(&path)?;
            let mut cells: Vec<[FaceCell; 6]> = Vec::new();
            for row in &t.rows {
                let bad = |what: &str| Error::bad_file(&path, format!("a row has no {what}"));
                let k = t
                    .number(row, "keyframe")
                    .filter(|k| *k >= 0.0 && k.fract() == 0.0)
                    .ok_or_else(|| bad("keyframe index"))? as usize;
                let f = t
                    .field(row, "face")
                    .and_then(|f| "FRBLUD".find(f).filter(|_| f.len() == 1))
                    .ok_or_else(|| bad("face letter"))?;
                if k >= 100_000 {
                    return Err(Error::bad_file(&path, format!("keyframe {k} is out of range")));
                }
                if cells.len() <= k {
                    cells.resize(k + 1, [FaceCell::Untextured; 6]);
                }
                let yes = |c: &str| t.field(row, c) == Some("true");
                cells[k][f] = if yes("registered") {
                    FaceCell::Registered
                } else if yes("textured") {
                    FaceCell::Textured
                } else {
                    FaceCell::Untextured
                };
            }
            plots::faces(out, &cells)?;
            let registered = cells.iter().flatten().filter(|c| **c == FaceCell::Registered).count();
            let mut caption = format!(
                "Per keyframe, which of its six cube faces SfM registered: {registered} of {} faces",
                6 * cells.len()
            );
            if let Some(r) = record.as_ref().and_then(|r| count(r, "sfm_rec_ratio")) {
                caption.push_str(&format!(" (SfM rec. ratio {r:.3})"));
            }
            caption.push('.');
            Ok(caption)
        });
        vec![fig]
    }

    fn alignment(&mut self) -> Vec<Block> {
        if let Err(why) = self.info.need(&["align"]) {
            return vec![self.missing("The alignment chart", why)];
        }
        let record = self.info.done("align").cloned().expect("align is done");
        let path = self.stage_dir("align").join("registration.csv");
        let gate = record.parameters.get("gate").and_then(|g| {
            Some((
                g.get("min_fitness")?.as_f64()?,
                g.get("max_rmse_m")?.as_f64()?,
            ))
        });
        let mut blocks = vec![self.figure("alignment.svg", "The alignment chart", |out| {
            let t = Table::read(&path)?;
            let steps: Vec<AlignStep> = t
                .rows
                .iter()
                .map(|r| AlignStep {
                    name: t.field(r, "step").unwrap_or_default().to_string(),
                    fitness: t.number(r, "fitness"),
                    inlier_rmse_m: t.number(r, "inlier_rmse_m"),
                })
                .collect();
            if steps.is_empty() {
                return Err(Error::bad_file(&path, "no registration step (the SfM points were not registered)"));
            }
            plots::alignment(out, &steps, gate)?;
            let mut caption = "Fitness (share of SfM points with a map point within the evaluation distance) and inlier RMSE of each alignment step".to_string();
            if let Some((f, r)) = gate {
                caption.push_str(&format!(", with the gate's thresholds (fitness ≥ {f}, RMSE ≤ {r} m)"));
            }
            caption.push('.');
            Ok(caption)
        })];
        if let Some(d) = count_text(&record, "decision") {
            blocks.push(Block::Note {
                text: format!(
                    "Gate decision: {d}{}",
                    count_text(&record, "gate_reason").map_or(String::new(), |r| format!(" — {r}"))
                ),
                problem: false,
            });
        }
        blocks
    }

    fn prism(&mut self) -> Vec<Block> {
        if let Err(why) = self.info.need(&["prism"]) {
            return vec![self.missing("The PRISM chart", why)];
        }
        let dir = self.stage_dir("prism");
        let record = self.info.done("prism").cloned().expect("prism is done");
        vec![self.figure("prism.svg", "The PRISM chart", |out| {
            let r = crate::stages::prism::report(&dir)?;
            let mut points: Vec<PrismPoint> = r
                .sweep
                .iter()
                .map(|s| PrismPoint {
                    n: s.n,
                    kept: s.kept,
                    reduction_ratio: s.reduction_ratio,
                })
                .collect();
            if let Some(n) = record.parameters.get("n").and_then(|v| v.as_u64()) {
                if !points.iter().any(|p| p.n as u64 == n) {
                    points.push(PrismPoint {
                        n: n as u32,
                        kept: r.kept_points,
                        reduction_ratio: r.reduction_ratio,
                    });
                }
            }
            points.sort_by_key(|p| p.n);
            plots::prism(out, r.raw_points, &points)?;
            Ok(format!(
                "Points PRISM keeps of the {} coloured map points ({} colour bins occupied) and the reduction ratio, against n{}.",
                r.raw_points,
                r.bins_occupied,
                if r.sweep.is_empty() { " (no sweep: the run's n only)" } else { "" }
            ))
        })]
    }

    fn training(&mut self) -> Vec<Block> {
        let mut blocks = Vec::new();
        let read = |path: &Path| -> std::result::Result<(Table, Vec<ResultRow>), String> {
            let t = Table::read(path).map_err(|e| e.to_string())?;
            let rows = result_rows(&t).map_err(|e| e.to_string())?;
            Ok((t, rows))
        };
        // (name, table, rows, shown as a table)
        let mut sources: Vec<(String, Table, Vec<ResultRow>, bool)> = Vec::new();
        if self.info.stage("train").is_some() {
            match self
                .info
                .need(&["train"])
                .and_then(|()| read(&self.stage_dir("train").join("results.csv")))
            {
                Ok((t, rows)) => sources.push(("train/results.csv".into(), t, rows, true)),
                Err(why) => blocks.push(self.missing("train/results.csv", why)),
            }
        }
        // The sweep (`omnisplat sweep`): a summary per variant, and one row
        // per training (seeds), which the charts use when it is there.
        let sweep = self.stage_dir("sweep");
        if sweep.is_dir() {
            let mut any = false;
            for (file, shown) in [("sweep.csv", true), ("sweep_runs.csv", false)] {
                let path = sweep.join(file);
                if !path.exists() {
                    continue;
                }
                any = true;
                match read(&path) {
                    Ok((t, rows)) => sources.push((format!("sweep/{file}"), t, rows, shown)),
                    Err(why) => blocks.push(self.missing(&format!("sweep/{file}"), why)),
                }
            }
            if !any {
                blocks.push(self.missing(
                    "The sweep's charts",
                    "sweep/ has no sweep.csv (the sweep did not finish)",
                ));
            }
        }
        if sources.is_empty() {
            if !sweep.is_dir() {
                blocks.push(self.missing(
                    "The training charts",
                    "the run has no train stage (run with --train-iterations > 0) and no sweep",
                ));
            }
            return blocks;
        }
        // Sources are in the order train, sweep.csv, sweep_runs.csv: the
        // last is the most detailed (every n, every seed), and the charts
        // use it. References come from the same table, else from another.
        let main = sources.len() - 1;
        let metrics: [(&[&str], &str, &str, &str); 6] = [
            (
                &["test_psnr", "psnr"],
                "psnr.svg",
                "Held-out PSNR vs n",
                "PSNR (dB)",
            ),
            (
                &["test_ssim", "ssim"],
                "ssim.svg",
                "Held-out SSIM vs n",
                "SSIM",
            ),
            (
                &["lpips", "test_lpips"],
                "lpips.svg",
                "Held-out LPIPS vs n (lower is better)",
                "LPIPS",
            ),
            (
                &["train_seconds"],
                "train_seconds.svg",
                "Training time vs n",
                "seconds",
            ),
            (
                &["peak_device_mb"],
                "peak_memory.svg",
                "Peak device memory vs n",
                "MB",
            ),
            (&["model_mb"], "model_size.svg", "Model size vs n", "MB"),
        ];
        for (names, file, title, y_desc) in metrics {
            let rows = &sources[main].2;
            let Some(metric) = metric_name(rows, names) else {
                blocks.push(self.missing(
                    title,
                    format!(
                        "{} has no {} column with numbers",
                        sources[main].0,
                        names.join(" / ")
                    ),
                ));
                continue;
            };
            let ours = mean_by_n(rows, metric);
            let runs: Vec<(u32, f64)> = rows
                .iter()
                .filter_map(|r| Some((r.n?, *r.values.get(metric)?)))
                .collect();
            let reference = |variant: &str| {
                reference_mean(rows, variant, metric).or_else(|| {
                    sources
                        .iter()
                        .find_map(|s| reference_mean(&s.2, variant, metric))
                })
            };
            let (vanilla, no_prism) = (
                reference(crate::stages::fuse::VANILLA),
                reference(crate::stages::fuse::NO_PRISM),
            );
            let source = sources[main].0.clone();
            let seeds = runs.len() > ours.len();
            blocks.push(self.figure(file, title, |out| {
                plots::metric_vs_n(
                    out,
                    &MetricPlot {
                        title,
                        y_desc,
                        ours: &ours,
                        runs: &runs,
                        vanilla,
                        no_prism,
                    },
                )?;
                Ok(format!(
                    "{metric} of ours(n) against n{}, vanilla{} as reference line{}, from {source}.",
                    if seeds { " (mean over seeds; the dots are single runs)" } else { "" },
                    if no_prism.is_some() { " and no-prism" } else { "" },
                    if no_prism.is_some() { "s" } else { "" },
                ))
            }));
        }
        for (name, t, _, _) in sources.iter().filter(|s| s.3) {
            blocks.push(Block::Table {
                caption: name.clone(),
                header: t.header.clone(),
                rows: t.rows.clone(),
            });
        }
        blocks
    }

    fn renders(&mut self) -> Vec<Block> {
        // The run's own training when it has one, else the sweep's (seed 0).
        let mut columns = Vec::new();
        let mut source = "train";
        if self.info.done("train").is_some() {
            columns = renders::train_columns(&self.stage_dir("train"));
        }
        if columns.is_empty() {
            columns = renders::sweep_columns(&self.stage_dir("sweep"));
            source = "sweep";
        }
        if columns.is_empty() {
            let why = match self.info.need(&["train"]) {
                Err(why) if self.info.stage("train").is_some() => why,
                _ => "the run has no train stage and no sweep with held-out renders".into(),
            };
            return vec![self.missing("The render grid", why)];
        }
        let mut blocks = match renders::copy_renders(columns, self.dir, RENDER_VIEWS, renders::DIR)
        {
            Ok(grid) => {
                for row in &grid.rows {
                    self.figures.extend(row.cells.iter().flatten().cloned());
                }
                vec![
                    Block::Note {
                        text: format!(
                            "{} held-out views, rendered by each trained variant ({source}), beside the ground truth.",
                            grid.rows.len()
                        ),
                        problem: false,
                    },
                    Block::Renders(grid),
                ]
            }
            Err(e) => vec![self.missing("The render grid", e)],
        };
        blocks.extend(self.panorama_renders());
        blocks
    }

    /// The held-out panoramas as each training renders them (on the cube
    /// faces or on the panoramas), and crops at the F | R face boundary,
    /// where a training on faces shows its seam.
    fn panorama_renders(&mut self) -> Vec<Block> {
        let old = self.dir.join(renders::PANORAMA_DIR);
        let columns = if self.info.done("train").is_some() {
            renders::panorama_columns(&self.stage_dir("train"))
        } else {
            Vec::new()
        };
        if columns.is_empty() {
            // No copies from an earlier report shown as this run's.
            if old.is_dir() {
                if let Err(e) = std::fs::remove_dir_all(&old) {
                    return vec![self.missing("The panorama grid", Error::io(&old, e))];
                }
            }
            return Vec::new();
        }
        let grid = renders::copy_renders(columns, self.dir, RENDER_VIEWS, renders::PANORAMA_DIR)
            .and_then(|g| {
                let crops = renders::boundary_crops(&g, self.dir, renders::PANORAMA_DIR)?;
                Ok((g, crops))
            });
        match grid {
            Ok((grid, crops)) => {
                for g in [&grid, &crops] {
                    for row in &g.rows {
                        self.figures.extend(row.cells.iter().flatten().cloned());
                    }
                }
                vec![
                    Block::Note {
                        text: format!(
                            "{} held-out panoramas rendered as ERP by each training, on the cube faces \
                             or on the panoramas themselves, beside the ground truth.",
                            grid.rows.len()
                        ),
                        problem: false,
                    },
                    Block::Renders(grid),
                    Block::Note {
                        text: "The same panoramas around longitude 45°, where the F and R cube faces \
                               meet (an eighth of the width, the middle half of the rows, ×3): a \
                               training on faces shows its face boundary here, one on panoramas has none."
                            .into(),
                        problem: false,
                    },
                    Block::Renders(crops),
                ]
            }
            Err(e) => vec![self.missing("The panorama grid", e)],
        }
    }

    fn overlay(&mut self) -> Vec<Block> {
        if let Err(why) = self
            .info
            .need(&["ingest", "lidar-map", "keyframes", "colorize"])
        {
            return vec![self.missing("The overlay check", why)];
        }
        let (compute, info) = (self.compute, self.info);
        let mut check = None;
        let fig = self.figure("overlay.png", "The overlay check", |out| {
            let c = overlay::overlay(compute, info, out)?;
            let caption = format!(
                "Keyframe {} ({}): {} of the {} coloured map points are visible in it (colorize's occlusion test), {} drawn. \
                 Top: the frame; middle: the points in their map colour over the frame in grey; \
                 bottom: the points by range (red near, blue far). \
                 Mean colour difference between a point and the pixel under it: {:.1} levels, against {:.1} with the frame turned 90° \
                 (what a misregistered frame gives).",
                c.frame,
                c.frame_file,
                c.visible_points,
                c.map_points,
                c.drawn_points,
                c.colour_difference,
                c.colour_difference_turned
            );
            check = Some(c);
            Ok(caption)
        });
        self.overlay = check;
        vec![fig]
    }
}
