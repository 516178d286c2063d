//! `omnisplat fuse`: the SfM points and the LiDAR (the coloured map, or its
//! PRISM subsets) in the frame of the exported COLMAP model, written as
//! datasets a 3DGS trainer reads unchanged.
//!
//! The LiDAR clouds are in the run's world (metric); the align stage's
//! `alignment.json` holds `S_world_sfm`, so each point goes into the model's
//! frame as `p_sfm = S_world_sfm⁻¹ p_world`. One dataset folder per variant
//! under the stage folder:
//!
//! - `vanilla/`: SfM points only;
//! - `no-prism/`: SfM points and the whole coloured map (`colorize`);
//! - `ours_n<N>/`: SfM points and PRISM's cloud at n = N, for every n asked
//!   (by default every n the prism stage wrote: its n and its sweep).
//!
//! When the gate turned LiDAR reinforcement off (decision `vanilla`), only
//! `vanilla/` is written and `stage.json` says why. Each folder holds
//! `images/` (the model's images as hard links to the sfm stage's files, or
//! copies where a link cannot be made: plain files either way, which no
//! trainer can tell apart), `sparse/0/{cameras,images,points3D}.bin` (the
//! SfM cameras and images unchanged; points3D the fused cloud, LiDAR points
//! with empty tracks and COLMAP's "no error" marker -1), and `init.ply`, the
//! fused cloud as 3DGS Gaussians in the original layout
//! ([`crate::io::gaussian_ply`]). Beside the cube faces, each folder is
//! also a panorama dataset ([`crate::splat::erp_dataset`]):
//! `panoramas/<frame>.<ext>` (the registered keyframes' ERP images from the
//! log, linked the same way) and `panoramas.json` (their SfM rig poses,
//! `T_rig_sfm` of `sfm/poses.json`, in the model's frame), which
//! `omnisplat train --camera erp` trains from. For depth
//! ([`crate::splat::depth`]), each folder has `depth.json` (the model unit
//! in metres: the alignment's scale), and with the LiDAR kept
//! `lidar_depth.ply`: the whole coloured map in the model's frame (float x
//! y z; written once and linked into every folder, vanilla's too, so a
//! vanilla init can be trained with LiDAR depth), with the map's voxel as
//! its point spacing; on a log with ground-truth depth
//! (`gt/depth/<frame>.png`, a synthetic log) `depth_gt/<frame>.png` for
//! each panorama. `fusion.csv` / `fusion.md`
//! tabulate each variant: points from SfM, points from LiDAR, init.ply
//! bytes, folder.
//!
//! The model is written in the binary format only: points3D.txt would be
//! as large as init.ply again, and every reader (the original 3DGS, gsplat,
//! Brush, pycolmap) takes the binary first.

use std::path::{Component, Path, PathBuf};

use glam::DVec3;
use serde::Serialize;

use crate::align::gate::{read_alignment, Alignment, ALIGNMENT_FILE};
use crate::artifacts::{StageRecord, StageWriter};
use crate::error::{Error, Result};
use crate::geometry::similarity::Sim3;
use crate::gpu::Compute;
use crate::io::colmap::{self, Model, Point3D};
use crate::io::gaussian_ply::{write_gaussian_ply, GaussianCloud, MAX_SH_DEGREE};
use crate::io::pointcloud::read_scan;
use crate::io::pointcloud::{write_scan, PointCloud, ScanFormat};
use crate::splat::depth::{DepthIndex, LidarPoints, DEPTH_FILE, LIDAR_POINTS_FILE, TRUTH_DIR};
use crate::splat::erp_dataset::{Panorama, Panoramas, PANORAMAS_DIR, PANORAMAS_FILE};
use crate::stages::sfm::PoseRow;
use crate::stages::{Context, Stage};

/// The SfM-only dataset.
pub const VANILLA: &str = "vanilla";
/// SfM points and the whole coloured map.
pub const NO_PRISM: &str = "no-prism";
/// What `points3D.bin` records as the error of a LiDAR point: COLMAP's
/// value for "no reprojection error" (`Point3D::HasError` is `error != -1`),
/// since a point no image observed has none.
pub const LIDAR_POINT_ERROR: f64 = -1.0;

/// The dataset folder of PRISM's n.
pub fn ours_name(n: u32) -> String {
    format!("ours_n{n}")
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FuseParams {
    /// PRISM's n of the `ours_n<N>` datasets; None: every n the prism stage
    /// wrote (its n, then its sweep). Each must be one the prism stage wrote.
    pub prism_ns: Option<Vec<u32>>,
    /// SH degree of `init.ply` (0..=3; the original trains degree 3).
    pub sh_degree: u32,
}

impl Default for FuseParams {
    fn default() -> Self {
        FuseParams {
            prism_ns: None,
            sh_degree: MAX_SH_DEGREE,
        }
    }
}

/// The fuse stage of a run: reads `sfm`, `colorize`, `prism` and `align`.
#[derive(Debug, Clone, Default)]
pub struct FuseStage {
    pub params: FuseParams,
}

impl FuseStage {
    /// The datasets of PRISM's `n` and every n of `sweep` (what `run` asks
    /// the prism stage for), SH degree 3.
    pub fn new(prism_n: u32, prism_sweep: &[u32]) -> FuseStage {
        let mut ns = vec![prism_n];
        ns.extend(prism_sweep);
        FuseStage {
            params: FuseParams {
                prism_ns: Some(ns),
                ..Default::default()
            },
        }
    }
}

impl Stage for FuseStage {
    fn name(&self) -> &'static str {
        "fuse"
    }

    fn parameters(&self) -> serde_json::Value {
        crate::stages::json(&self.params)
    }

    fn upstream(&self) -> Vec<&'static str> {
        vec!["ingest", "sfm", "colorize", "prism", "align"]
    }

    fn run(&self, ctx: &Context, writer: &mut StageWriter) -> Result<()> {
        run_into(ctx.compute, ctx.run, &self.params, writer)?;
        Ok(())
    }
}

/// One row of `fusion.csv`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VariantRow {
    pub variant: String,
    /// PRISM's n for `ours_n<N>`, None for the others.
    pub prism_n: Option<u32>,
    pub points_sfm: u64,
    pub points_lidar: u64,
    /// Size of the variant's `init.ply`.
    pub ply_bytes: u64,
    /// The dataset folder, relative to the stage folder.
    pub dataset: String,
}

/// A LiDAR variant to write: its name, PRISM's n, and the cloud's file.
struct LidarVariant {
    name: String,
    prism_n: Option<u32>,
    cloud: PathBuf,
}

/// Which n the prism stage wrote, and the file of each: `prism.ply` for
/// its n, `prism_n<N>.ply` for the sweep's.
fn prism_clouds(prism_dir: &Path) -> Result<Vec<(u32, PathBuf)>> {
    let path = prism_dir.join("stage.json");
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let record: StageRecord = serde_json::from_slice(&bytes)
        .map_err(|e| Error::bad_file(&path, format!("not a stage record: {e}")))?;
    let bad = || Error::bad_file(&path, "no parameters n and sweep: not a prism stage record");
    let p = &record.parameters;
    let n = p["n"].as_u64().ok_or_else(bad)? as u32;
    let mut clouds = vec![(n, prism_dir.join("prism.ply"))];
    for m in p["sweep"].as_array().ok_or_else(bad)? {
        let m = m.as_u64().ok_or_else(bad)? as u32;
        if clouds.iter().all(|c| c.0 != m) {
            clouds.push((m, prism_dir.join(format!("prism_n{m}.ply"))));
        }
    }
    Ok(clouds)
}

/// The LiDAR variants asked for, each with its cloud, in table order.
fn lidar_variants(run: &Path, params: &FuseParams) -> Result<Vec<LidarVariant>> {
    let mut out = vec![LidarVariant {
        name: NO_PRISM.into(),
        prism_n: None,
        cloud: run.join("colorize").join("coloured_map.ply"),
    }];
    let prism_dir = run.join("prism");
    let available = prism_clouds(&prism_dir)?;
    let wanted: Vec<u32> = match &params.prism_ns {
        Some(ns) => ns.clone(),
        None => available.iter().map(|c| c.0).collect(),
    };
    for n in wanted {
        if out.iter().any(|v| v.prism_n == Some(n)) {
            continue;
        }
        let (_, cloud) = available.iter().find(|c| c.0 == n).ok_or_else(|| {
            let have: Vec<String> = available.iter().map(|c| c.0.to_string()).collect();
            Error::bad_file(
                prism_dir.join("stage.json"),
                format!(
                    "the prism stage wrote clouds for n = {} only, not n = {n} \
                     (rerun prism with n = {n} in its sweep)",
                    have.join(", ")
                ),
            )
        })?;
        out.push(LidarVariant {
            name: ours_name(n),
            prism_n: Some(n),
            cloud: cloud.clone(),
        });
    }
    Ok(out)
}

/// A LiDAR cloud (world frame) in the SfM frame, with its colours.
/// Empty or colourless clouds are errors naming the file.
fn lidar_in_sfm_frame(
    path: &Path,
    sfm_from_world: &Sim3,
    writer: &mut StageWriter,
) -> Result<(Vec<DVec3>, Vec<[u8; 3]>)> {
    let scan = read_scan(path)?;
    if scan.dropped_non_finite > 0 {
        writer.warn(format!(
            "{}: {} points with a non-finite coordinate were dropped on reading",
            path.display(),
            scan.dropped_non_finite
        ));
    }
    let cloud = scan.cloud;
    if cloud.is_empty() {
        return Err(Error::bad_file(
            path,
            "the LiDAR cloud has no points: nothing to fuse (check the colorize and prism \
             stages; a run without LiDAR has only the vanilla dataset)",
        ));
    }
    let rgb = cloud.rgb.ok_or_else(|| {
        Error::bad_file(
            path,
            "the LiDAR cloud has no colour (red green blue): a 3DGS seed needs one",
        )
    })?;
    let points = cloud
        .points
        .iter()
        .map(|p| sfm_from_world.transform_point(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64)))
        .collect();
    Ok((points, rgb))
}

/// The SfM model with the LiDAR points appended (ids after the model's).
fn fused_model(sfm: &Model, lidar: &[DVec3], rgb: &[[u8; 3]]) -> Model {
    let mut model = sfm.clone();
    let first = sfm.points.keys().next_back().map_or(1, |&id| id + 1);
    for (i, (&xyz, &rgb)) in lidar.iter().zip(rgb).enumerate() {
        let id = first + i as u64;
        model.points.insert(
            id,
            Point3D {
                id,
                xyz,
                rgb,
                error: LIDAR_POINT_ERROR,
                track: Vec::new(),
            },
        );
    }
    model
}

/// An image name of the model as a relative path that stays inside
/// `images/` (COLMAP names may hold sub-folders, never `..` or a root).
fn image_path(model_dir: &Path, name: &str) -> Result<PathBuf> {
    let p = Path::new(name);
    if name.is_empty() || !p.components().all(|c| matches!(c, Component::Normal(_))) {
        return Err(Error::bad_file(
            model_dir.join("images.bin"),
            format!("image name '{name}' is not a relative path inside images/"),
        ));
    }
    Ok(p.to_path_buf())
}

/// How the images of the datasets were placed.
#[derive(Default)]
struct Placed {
    linked: u64,
    copied: u64,
}

/// The panoramas of the SfM model's keyframes: each registered keyframe of
/// `sfm/poses.json` with its ERP image (`ingest/log.json`), as (source
/// file, index entry).
fn keyframe_panoramas(run: &Path) -> Result<Vec<(PathBuf, Panorama)>> {
    let poses_path = run.join("sfm").join("poses.json");
    let bytes = std::fs::read(&poses_path).map_err(|e| Error::io(&poses_path, e))?;
    let rows: Vec<PoseRow> = serde_json::from_slice(&bytes)
        .map_err(|e| Error::bad_file(&poses_path, format!("not an SfM pose list: {e}")))?;
    let log = crate::stages::ingest::load(&run.join("ingest"))?.log;
    let mut out = Vec::with_capacity(rows.len());
    for row in rows {
        let frame = row
            .frame
            .parse::<u32>()
            .ok()
            .and_then(|i| log.frames.iter().find(|f| f.index == i))
            .ok_or_else(|| {
                Error::bad_file(
                    &poses_path,
                    format!(
                        "keyframe {} names frame '{}', which the ingested log does not have",
                        row.keyframe, row.frame
                    ),
                )
            })?;
        let (width, height) = image::image_dimensions(&frame.path).map_err(|e| {
            Error::bad_file(&frame.path, format!("cannot read the panorama's size: {e}"))
        })?;
        if height == 0 || width as u64 != 2 * height as u64 {
            return Err(Error::bad_file(
                &frame.path,
                format!("the panorama is {width}x{height}: not a 2:1 equirectangular image"),
            ));
        }
        let ext = frame
            .path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("png")
            .to_ascii_lowercase();
        out.push((
            frame.path.clone(),
            Panorama {
                name: format!("{}.{ext}", row.frame),
                frame: frame.index as u64,
                timestamp_ns: Some(frame.timestamp_ns),
                width,
                height,
                cam_from_world: row.pose,
            },
        ));
    }
    Ok(out)
}

/// `sub/` of a dataset (`images/` or `panoramas/`): each image hard-linked
/// to its source (no bytes copied; the sfm stage replaces files by rename,
/// never in place, so a link keeps the content this stage read, and a log
/// is not rewritten), or copied where the file system refuses a link.
fn place_images(
    writer: &mut StageWriter,
    variant: &str,
    sub: &str,
    images: &[(PathBuf, PathBuf)],
    placed: &mut Placed,
) -> Result<()> {
    for (src, rel) in images {
        let name = Path::new(variant).join(sub).join(rel);
        let dst = writer.dir().join(&name);
        if let Some(parent) = dst.parent() {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        if std::fs::hard_link(src, &dst).is_ok() {
            placed.linked += 1;
        } else {
            std::fs::copy(src, &dst).map_err(|e| Error::io(&dst, e))?;
            placed.copied += 1;
        }
        writer.record_output(&name.to_string_lossy());
    }
    Ok(())
}

/// The files every dataset folder gets: the model's images (source, name
/// under `images/`), the keyframes' panoramas, their ground-truth depth
/// (when the log has it for every one) and the depth index with the
/// LiDAR points it names (source).
struct DatasetImages {
    faces: Vec<(PathBuf, PathBuf)>,
    panoramas: Vec<(PathBuf, Panorama)>,
    truth: Vec<(PathBuf, PathBuf)>,
    depth: DepthIndex,
    lidar_points: Option<PathBuf>,
}

/// A log's ground-truth depth of each panorama, `gt/depth/<frame>.png`
/// beside the frames' folder (a synthetic log's layout): all or nothing.
fn truth_depths(panoramas: &[(PathBuf, Panorama)]) -> Vec<(PathBuf, PathBuf)> {
    let found: Option<Vec<(PathBuf, PathBuf)>> = panoramas
        .iter()
        .map(|(src, p)| {
            let stem = src.file_stem()?;
            let log = src.parent()?.parent()?;
            let truth = log
                .join("gt")
                .join("depth")
                .join(stem)
                .with_extension("png");
            truth
                .is_file()
                .then(|| (truth, Path::new(&p.name).with_extension("png")))
        })
        .collect();
    found.unwrap_or_default()
}

/// The dense map's voxel (the lidar-map stage's `dense_map.voxel_m`), metres.
fn dense_map_voxel_m(run: &Path) -> Result<f64> {
    let path = run.join("lidar-map").join("stage.json");
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let record: StageRecord = serde_json::from_slice(&bytes)
        .map_err(|e| Error::bad_file(&path, format!("not a stage record: {e}")))?;
    record.parameters["dense_map"]["voxel_m"]
        .as_f64()
        .filter(|v| v.is_finite() && *v > 0.0)
        .ok_or_else(|| Error::bad_file(&path, "no dense_map.voxel_m: not a lidar-map record"))
}

/// Everything one dataset folder gets; returns init.ply's size.
fn write_dataset(
    compute: &Compute,
    writer: &mut StageWriter,
    variant: &str,
    model: &Model,
    images: &DatasetImages,
    sh_degree: u32,
    placed: &mut Placed,
) -> Result<u64> {
    let panoramas = &images.panoramas;
    place_images(writer, variant, "images", &images.faces, placed)?;
    let files: Vec<(PathBuf, PathBuf)> = panoramas
        .iter()
        .map(|(src, p)| (src.clone(), PathBuf::from(&p.name)))
        .collect();
    place_images(writer, variant, PANORAMAS_DIR, &files, placed)?;
    place_images(writer, variant, TRUTH_DIR, &images.truth, placed)?;
    if let Some(src) = &images.lidar_points {
        place_images(
            writer,
            variant,
            "",
            &[(src.clone(), PathBuf::from(LIDAR_POINTS_FILE))],
            placed,
        )?;
    }
    writer.write(&format!("{variant}/{DEPTH_FILE}"), &images.depth.to_json())?;
    let index = Panoramas::new(panoramas.iter().map(|(_, p)| p.clone()).collect());
    writer.write(&format!("{variant}/{PANORAMAS_FILE}"), &index.to_json())?;
    let sparse = writer.dir().join(variant).join("sparse").join("0");
    colmap::write_binary(&sparse, model)?;
    for name in ["cameras", "images", "points3D"] {
        writer.record_output(&format!("{variant}/sparse/0/{name}.bin"));
    }
    let points: Vec<[f32; 3]> = model
        .points
        .values()
        .map(|p| p.xyz.as_vec3().to_array())
        .collect();
    let rgb: Vec<[u8; 3]> = model.points.values().map(|p| p.rgb).collect();
    let gaussians = GaussianCloud::from_coloured_points(compute, &points, &rgb, sh_degree)?;
    let ply = writer.dir().join(variant).join("init.ply");
    let bytes = write_gaussian_ply(&ply, &gaussians)?;
    writer.record_output(&format!("{variant}/init.ply"));
    Ok(bytes)
}

/// The stage body for the run folder `run`, into `writer`.
pub fn run_into(
    compute: &Compute,
    run: &Path,
    params: &FuseParams,
    writer: &mut StageWriter,
) -> Result<Vec<VariantRow>> {
    if params.sh_degree > MAX_SH_DEGREE {
        return Err(Error::InvalidArgument(format!(
            "fuse: SH degree {} is above {MAX_SH_DEGREE}",
            params.sh_degree
        )));
    }
    // Everything is read and checked before the first dataset is written.
    let align_dir = run.join("align");
    let alignment: Alignment = read_alignment(&align_dir).map_err(|e| match e {
        Error::Io { path, source } if source.kind() == std::io::ErrorKind::NotFound => {
            Error::bad_file(path, "missing: the align stage has not written it")
        }
        other => other,
    })?;
    let sfm_dir = run.join("sfm");
    let model_dir = sfm_dir.join("sparse").join("0");
    let sfm = colmap::read(&model_dir)?;
    if sfm.images.is_empty() {
        return Err(Error::bad_file(&model_dir, "the SfM model has no images"));
    }
    let mut images = Vec::with_capacity(sfm.images.len());
    for image in sfm.images.values() {
        let rel = image_path(&model_dir, &image.name)?;
        let src = sfm_dir.join("images").join(&rel);
        if !src.is_file() {
            return Err(Error::bad_file(
                &src,
                format!("image {} of the SfM model is missing", image.name),
            ));
        }
        images.push((src, rel));
    }
    let panoramas = keyframe_panoramas(run)?;
    let truth = truth_depths(&panoramas);
    let metres_per_unit = alignment.world_from_sfm.scale;
    let mut images = DatasetImages {
        faces: images,
        panoramas,
        truth,
        depth: DepthIndex::new(metres_per_unit, None, false),
        lidar_points: None,
    };
    let variants = if alignment.lidar_reinforcement {
        lidar_variants(run, params)?
    } else {
        writer.warn(format!(
            "{}: LiDAR reinforcement is off (gate decision {:?}: {}); only {VANILLA}/ is written",
            align_dir.join(ALIGNMENT_FILE).display(),
            alignment.decision,
            alignment.reason
        ));
        Vec::new()
    };
    let sfm_from_world = alignment.world_from_sfm.inverse();
    let mut lidar = Vec::with_capacity(variants.len());
    for v in &variants {
        lidar.push(lidar_in_sfm_frame(&v.cloud, &sfm_from_world, writer)?);
    }

    // The LiDAR for depth: the whole coloured map (the no-prism variant's
    // cloud, first of the list), once, linked into every folder.
    if let Some((points, _)) = lidar.first() {
        let voxel_m = dense_map_voxel_m(run)?;
        let cloud = PointCloud {
            points: points.iter().map(|p| p.as_vec3().to_array()).collect(),
            intensity: None,
            time_offset_ns: None,
            rgb: None,
        };
        let path = writer.dir().join(LIDAR_POINTS_FILE);
        write_scan(&path, &cloud, ScanFormat::Ply)?;
        writer.record_output(LIDAR_POINTS_FILE);
        images.lidar_points = Some(path);
        images.depth.lidar = Some(LidarPoints {
            points: LIDAR_POINTS_FILE.into(),
            point_spacing: voxel_m / metres_per_unit,
            points_count: cloud.points.len() as u64,
        });
    }
    images.depth = DepthIndex {
        truth: DepthIndex::new(metres_per_unit, None, !images.truth.is_empty()).truth,
        ..images.depth
    };
    let mut placed = Placed::default();
    let sfm_points = sfm.points.len() as u64;
    let mut rows = Vec::new();
    let ply_bytes = write_dataset(
        compute,
        writer,
        VANILLA,
        &sfm,
        &images,
        params.sh_degree,
        &mut placed,
    )?;
    rows.push(VariantRow {
        variant: VANILLA.into(),
        prism_n: None,
        points_sfm: sfm_points,
        points_lidar: 0,
        ply_bytes,
        dataset: VANILLA.into(),
    });
    for (v, (points, rgb)) in variants.iter().zip(lidar) {
        let model = fused_model(&sfm, &points, &rgb);
        drop((points, rgb));
        let ply_bytes = write_dataset(
            compute,
            writer,
            &v.name,
            &model,
            &images,
            params.sh_degree,
            &mut placed,
        )?;
        rows.push(VariantRow {
            variant: v.name.clone(),
            prism_n: v.prism_n,
            points_sfm: sfm_points,
            points_lidar: model.points.len() as u64 - sfm_points,
            ply_bytes,
            dataset: v.name.clone(),
        });
        tracing::info!(variant = %v.name, points = model.points.len(), "fuse dataset written");
    }

    write_tables(writer, &rows, &alignment)?;
    writer.count("variants", rows.len());
    writer.count("sfm_points", sfm_points);
    writer.count("images", images.faces.len());
    writer.count("panoramas", images.panoramas.len());
    writer.count("truth_depth_panoramas", images.truth.len());
    writer.count(
        "lidar_depth_points",
        images.depth.lidar.as_ref().map_or(0, |l| l.points_count),
    );
    writer.count("images_linked", placed.linked);
    writer.count("images_copied", placed.copied);
    writer.count("sh_degree", params.sh_degree);
    writer.count("lidar_reinforcement", alignment.lidar_reinforcement);
    writer.count(
        "gate_decision",
        serde_json::to_value(alignment.decision).expect("decision serialises"),
    );
    writer.count("gate_reason", alignment.reason.clone());
    writer.count("world_from_sfm_scale", alignment.world_from_sfm.scale);
    for r in &rows {
        writer.count(&format!("{}_points_sfm", r.variant), r.points_sfm);
        writer.count(&format!("{}_points_lidar", r.variant), r.points_lidar);
        writer.count(&format!("{}_ply_bytes", r.variant), r.ply_bytes);
    }
    Ok(rows)
}

const CSV_HEADER: [&str; 6] = [
    "variant",
    "prism_n",
    "points_sfm",
    "points_lidar",
    "ply_bytes",
    "dataset",
];

fn write_tables(
    writer: &mut StageWriter,
    rows: &[VariantRow],
    alignment: &Alignment,
) -> Result<()> {
    let n_field = |r: &VariantRow| r.prism_n.map_or(String::new(), |n| n.to_string());
    writer.write_csv(
        "fusion.csv",
        &CSV_HEADER,
        rows.iter().map(|r| {
            vec![
                r.variant.clone(),
                n_field(r),
                r.points_sfm.to_string(),
                r.points_lidar.to_string(),
                r.ply_bytes.to_string(),
                r.dataset.clone(),
            ]
        }),
    )?;
    let mut md = format!(
        "# Fusion\n\nGate decision: {:?} (LiDAR reinforcement {}). {}\n\n\
         | variant | n | points from SfM | points from LiDAR | init.ply bytes | dataset |\n\
         |---|---:|---:|---:|---:|---|\n",
        alignment.decision,
        if alignment.lidar_reinforcement {
            "on"
        } else {
            "off: only the vanilla dataset"
        },
        alignment.reason
    );
    for r in rows {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | `{}/` |\n",
            r.variant,
            r.prism_n.map_or("-".to_string(), |n| n.to_string()),
            r.points_sfm,
            r.points_lidar,
            r.ply_bytes,
            r.dataset
        ));
    }
    writer.write("fusion.md", md.as_bytes())
}

/// The rows of a fuse stage folder's `fusion.csv` (what `omnisplat fuse`
/// prints, whether the stage ran or was up to date).
pub fn read_table(stage_dir: &Path) -> Result<Vec<VariantRow>> {
    let path = stage_dir.join("fusion.csv");
    let bad =
        |e: &dyn std::fmt::Display| Error::bad_file(&path, format!("not a fusion table: {e}"));
    let mut reader = csv::Reader::from_path(&path).map_err(|e| match e.into_kind() {
        csv::ErrorKind::Io(io) => Error::io(&path, io),
        other => bad(&format!("{other:?}")),
    })?;
    let header = reader.headers().map_err(|e| bad(&e))?.clone();
    if header.iter().ne(CSV_HEADER) {
        return Err(bad(&format!("header {header:?}")));
    }
    let mut rows = Vec::new();
    for row in reader.records() {
        let row = row.map_err(|e| bad(&e))?;
        let field = |i: usize| row.get(i).ok_or_else(|| bad(&"a row is short"));
        let number = |i: usize| -> Result<u64> { field(i)?.parse().map_err(|e| bad(&e)) };
        rows.push(VariantRow {
            variant: field(0)?.to_string(),
            prism_n: if field(1)?.is_empty() {
                None
            } else {
                Some(u32::try_from(number(1)?).map_err(|e| bad(&e))?)
            },
            points_sfm: number(2)?,
            points_lidar: number(3)?,
            ply_bytes: number(4)?,
            dataset: field(5)?.to_string(),
        });
    }
    Ok(rows)
}
