//! `keyframes`: pick the frames SfM will use.
//!
//! Overlap (the seed paper's method): ORB features on each ERP frame (at
//! half resolution), matched to the last keyframe (ratio test + mutual
//! check), a RANSAC homography, and overlap = inliers / the keyframe's
//! features; a frame whose overlap falls below the threshold becomes the
//! next keyframe. Motion: a new keyframe once the LiDAR trajectory has moved
//! or turned far enough since the last one. `stage.json` reports the
//! keyframe reuse ratio (keyframes / frames); `frames.csv` the per-frame rows.

use std::path::Path;

use glam::DVec2;
use serde::{Deserialize, Serialize};

use crate::artifacts::StageWriter;
use crate::error::{Error, Result};
use crate::gpu::Compute;
use crate::io::image::{load_image, unpack, PackedImage};
use crate::kernels::orb_describe::{describe, Descriptor};
use crate::kernels::orb_fast::detect;
use crate::kernels::orb_match::match_descriptors;
use crate::kernels::orb_select::select_reference;
use crate::sfm::features::{GpuImages, LevelSource};
use crate::sfm::homography::ransac;
use crate::stages::ingest::IngestedLog;
use crate::stages::{Context, Stage};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum KeyframeMethod {
    Overlap,
    Motion,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct KeyframeParams {
    pub method: KeyframeMethod,
    pub overlap_threshold: f64,
    pub fast_threshold: u8,
    pub max_features: usize,
    pub ratio: f32,
    pub ransac_tol_px: f64,
    pub ransac_iterations: usize,
    pub seed: u64,
    pub min_distance_m: f64,
    pub min_rotation_deg: f64,
}

impl Default for KeyframeParams {
    fn default() -> Self {
        KeyframeParams {
            method: KeyframeMethod::Overlap,
            overlap_threshold: 0.3,
            fast_threshold: 20,
            max_features: 1500,
            ratio: 0.8,
            ransac_tol_px: 3.0,
            ransac_iterations: 400,
            seed: 1,
            min_distance_m: 1.0,
            min_rotation_deg: 10.0,
        }
    }
}

/// Grey levels (Rec. 601 luma) at half resolution (2x2 box average).
pub fn half_gray(img: &PackedImage) -> (Vec<u8>, u32, u32) {
    let (w, h) = (img.width / 2, img.height / 2);
    let luma = |x: u32, y: u32| {
        let p = unpack(img.pixels[(y * img.width + x) as usize]);
        0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32
    };
    let mut out = Vec::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            let s = luma(2 * x, 2 * y)
                + luma(2 * x + 1, 2 * y)
                + luma(2 * x, 2 * y + 1)
                + luma(2 * x + 1, 2 * y + 1);
            out.push((s / 4.0 + 0.5) as u8);
        }
    }
    (out, w, h)
}

struct Features {
    points: Vec<DVec2>,
    descriptors: Vec<Descriptor>,
}

/// Frames whose features are computed together: on the GPU their images,
/// detection, selection and description share one batch and one wait;
/// eight half-resolution 2048 px frames hold about 4 MiB of grey and
/// 33 MiB of survivor buffers.
const FEATURE_CHUNK: usize = 8;

/// The strongest `max_features` corners (ties by position, so the choice is
/// deterministic) and their descriptors, for each frame of `paths`: the ORB
/// selection with one grid cell and no border, so the same rule (and, on
/// the GPU, the same kernel) as the SfM extractor's levels.
fn features(compute: &Compute, paths: &[&Path], p: &KeyframeParams) -> Result<Vec<Features>> {
    let grays: Vec<(Vec<u8>, u32, u32)> = paths
        .iter()
        .map(|path| load_image(path).map(|img| half_gray(&img)))
        .collect::<Result<_>>()?;
    let sizes: Vec<(u32, u32)> = grays.iter().map(|(_, w, h)| (*w, *h)).collect();
    let budgets = vec![p.max_features; grays.len()];
    let selected = match compute {
        Compute::Cpu => grays
            .iter()
            .map(|(gray, w, h)| {
                let corners = detect(compute, gray, *w, *h, p.fast_threshold)?;
                let kept = select_reference(&corners, *w, *h, 1, p.max_features, 0);
                let at: Vec<(u32, u32)> = kept.iter().map(|c| (c.x, c.y)).collect();
                Ok((kept, describe(compute, gray, *w, *h, &at)?))
            })
            .collect::<Result<Vec<_>>>()?,
        Compute::Gpu(ctx) => {
            let images: Vec<(&[u8], u32, u32)> =
                grays.iter().map(|(g, w, h)| (&g[..], *w, *h)).collect();
            GpuImages::upload(ctx, &images)?.select_and_describe(
                p.fast_threshold,
                &sizes,
                &budgets,
                1,
                0,
            )?
        }
    };
    let (positions, described): (Vec<Vec<(u32, u32)>>, Vec<_>) = selected
        .into_iter()
        .map(|(kept, d)| (kept.iter().map(|c| (c.x, c.y)).collect(), d))
        .unzip();
    Ok(positions
        .into_iter()
        .zip(described)
        .map(|(kps, (descriptors, _))| Features {
            points: kps
                .iter()
                .map(|&(x, y)| DVec2::new(x as f64, y as f64))
                .collect(),
            descriptors,
        })
        .collect())
}

/// The keyframes stage of a run: reads `ingest`, and for the motion method
/// the `lidar-map` trajectory (so only that method reruns when the map does).
pub struct KeyframesStage {
    pub params: KeyframeParams,
}

impl Stage for KeyframesStage {
    fn name(&self) -> &'static str {
        "keyframes"
    }

    fn parameters(&self) -> serde_json::Value {
        crate::stages::json(&self.params)
    }

    fn upstream(&self) -> Vec<&'static str> {
        match self.params.method {
            KeyframeMethod::Overlap => vec!["ingest"],
            KeyframeMethod::Motion => vec!["ingest", "lidar-map"],
        }
    }

    fn run(&self, ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        let ingested = ctx.ingested()?;
        let trajectory = match self.params.method {
            KeyframeMethod::Motion => Some(crate::stages::lidar_map::read_trajectory(
                &ctx.stage_dir("lidar-map").join("trajectory.json"),
            )?),
            KeyframeMethod::Overlap => None,
        };
        run(
            ctx.compute,
            &ingested,
            trajectory.as_deref(),
            &self.params,
            writer,
        )?;
        Ok(())
    }
}

/// The stage body, into `writer`: the chosen keyframes (indices into the
/// paired frames).
pub fn run(
    compute: &Compute,
    ingested: &IngestedLog,
    trajectory: Option<&[(i64, crate::geometry::pose::Se3)]>,
    params: &KeyframeParams,
    writer: &mut StageWriter,
) -> Result<Vec<usize>> {
    let frames: Vec<_> = ingested
        .pairing
        .pairs
        .iter()
        .map(|p| &ingested.log.frames[p.frame])
        .collect();
    if frames.is_empty() {
        return Err(Error::bad_file(
            &ingested.log.root,
            "no paired frames to choose keyframes from",
        ));
    }
    let mut keyframes = vec![0usize];
    let mut rows = Vec::new();
    let bar = crate::progress::bar(frames.len() as u64, "keyframes");
    match params.method {
        KeyframeMethod::Overlap => {
            let mut pending: std::collections::VecDeque<Features> = Default::default();
            let mut next_feature = 0usize;
            let mut next = |k: usize| -> Result<Features> {
                if pending.is_empty() {
                    let end = (next_feature + FEATURE_CHUNK).min(frames.len());
                    let paths: Vec<&Path> = frames[next_feature..end]
                        .iter()
                        .map(|f| f.path.as_path())
                        .collect();
                    pending.extend(features(compute, &paths, params)?);
                    next_feature = end;
                }
                debug_assert_eq!(next_feature - pending.len(), k);
                Ok(pending.pop_front().expect("a chunk holds the next frame"))
            };
            let mut last = next(0)?;
            if last.points.len() < 8 {
                writer.warn(format!(
                    "{}: only {} features (blank or overexposed frame?)",
                    frames[0].path.display(),
                    last.points.len()
                ));
            }
            rows.push(vec![
                frames[0].index.to_string(),
                "true".into(),
                last.points.len().to_string(),
                "".into(),
                "".into(),
                "1".into(),
            ]);
            for (k, f) in frames.iter().enumerate().skip(1) {
                let cur = next(k)?;
                let matches =
                    match_descriptors(compute, &last.descriptors, &cur.descriptors, params.ratio)?;
                let pairs: Vec<(DVec2, DVec2)> = matches
                    .iter()
                    .map(|&(i, j, _)| (last.points[i as usize], cur.points[j as usize]))
                    .collect();
                let inliers = ransac(
                    &pairs,
                    params.ransac_tol_px,
                    params.ransac_iterations,
                    params.seed ^ k as u64,
                )
                .map_or(0, |r| r.count);
                let overlap = inliers as f64 / last.points.len().max(1) as f64;
                let is_key = overlap < params.overlap_threshold;
                rows.push(vec![
                    f.index.to_string(),
                    is_key.to_string(),
                    cur.points.len().to_string(),
                    matches.len().to_string(),
                    inliers.to_string(),
                    format!("{overlap:.4}"),
                ]);
                if is_key {
                    keyframes.push(k);
                    last = cur;
                }
                bar.inc(1);
            }
        }
        KeyframeMethod::Motion => {
            let traj = trajectory.ok_or_else(|| {
                Error::InvalidArgument("motion keyframes need the lidar-map trajectory".into())
            })?;
            let pose = |t: i64| {
                crate::io::trajectory::pose_at(traj, t)
                    .unwrap_or(crate::geometry::pose::Se3::IDENTITY)
            };
            let mut last = pose(frames[0].timestamp_ns);
            rows.push(vec![
                frames[0].index.to_string(),
                "true".into(),
                "".into(),
                "".into(),
                "".into(),
                "".into(),
            ]);
            for (k, f) in frames.iter().enumerate().skip(1) {
                let p = pose(f.timestamp_ns);
                let d = (p.translation - last.translation).length();
                let r = p.rotation.angle_between(last.rotation).to_degrees();
                let is_key = d >= params.min_distance_m || r >= params.min_rotation_deg;
                rows.push(vec![
                    f.index.to_string(),
                    is_key.to_string(),
                    "".into(),
                    "".into(),
                    format!("{d:.3}"),
                    format!("{r:.3}"),
                ]);
                if is_key {
                    keyframes.push(k);
                    last = p;
                }
            }
        }
    }
    bar.finish_and_clear();
    let header: &[&str] = match params.method {
        KeyframeMethod::Overlap => &[
            "frame", "keyframe", "features", "matches", "inliers", "overlap",
        ],
        KeyframeMethod::Motion => &["frame", "keyframe", "", "", "distance_m", "rotation_deg"],
    };
    writer.write_csv("frames.csv", header, rows)?;
    let list: Vec<u32> = keyframes.iter().map(|&k| frames[k].index).collect();
    writer.write(
        "keyframes.json",
        &serde_json::to_vec_pretty(&list).expect("json"),
    )?;
    writer.count("frames", frames.len());
    writer.count("keyframes", keyframes.len());
    writer.count(
        "keyframe_reuse_ratio",
        keyframes.len() as f64 / frames.len() as f64,
    );
    Ok(keyframes)
}

/// The keyframe frame indices a `keyframes` stage folder holds.
pub fn load(stage_dir: &Path) -> Result<Vec<u32>> {
    let path = stage_dir.join("keyframes.json");
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| Error::bad_file(&path, format!("not a keyframe list: {e}")))
}
