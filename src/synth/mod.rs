//! `omnisplat synth`: a synthetic log with ground truth, of the campus or
//! of a featureless tunnel ([`scene::SceneKind`]).
//!
//! Output layout (the PAIR-360 dataset's):
//! ```text
//! stitching/<i>.png     ERP frames (index zero-padded to 6 digits)
//! pcd/<i>.pcd           LiDAR sweeps, binary PCD: x y z intensity t (ns offset, u32)
//! CAM.csv               index,timestamp_ns of each frame
//! LIDAR.csv             index,timestamp_ns of each sweep's start
//! calibration.json      T_cam_lidar (LiDAR -> panorama frame) and the camera model
//! gt/                   ground truth the pipeline never reads
//! gt/depth/<i>.png      each frame's ray distances: 16-bit grey, millimetres,
//!                       0 for sky and past 65 m (what `fuse` hands to the
//!                       trainer's depth evaluation, `splat::depth`)
//! ```
//!
//! With [`SynthParams::lidar_only`] the ERP frames are not rendered: the log
//! has no `stitching/` and no `CAM.csv` (nor the frames' ground truth), and
//! its sweeps, `LIDAR.csv`, calibration and the sweeps' ground truth are the
//! same bytes as a full synthesis with the same parameters would write. That
//! makes paper-length logs for odometry cheap.

pub mod lidar;
pub mod render;
pub mod rng;
pub mod scene;
pub mod street_corner;
pub mod trajectory;

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use glam::{DMat3, DQuat, DVec3};
use serde::Serialize;

use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::io::atomic::{ensure_writable_dir, write_atomic};
use crate::io::image::save_png;
use crate::io::pointcloud::{write_scan, PcdEncoding, PointCloud, ScanFormat};

/// Absolute time of the log's start (integer ns since the Unix epoch).
pub const EPOCH_NS: i64 = 1_700_000_000_000_000_000;

#[derive(Debug, Clone, Serialize)]
pub struct SynthParams {
    /// Frames, and as many sweeps (one per 100 ms).
    pub frames: u32,
    pub erp_width: u32,
    pub seed: u64,
    pub lidar: lidar::LidarModel,
    /// Ground-truth surface samples per square metre.
    pub gt_samples_per_m2: f64,
    /// Sweeps, timestamps, calibration and ground truth only: no ERP frames.
    /// Left out of `synth.json` when false, so full logs record what they did.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub lidar_only: bool,
    /// The world and its drive; left out of `synth.json` for the campus.
    #[serde(skip_serializing_if = "is_campus")]
    pub scene: scene::SceneKind,
}

fn is_campus(kind: &scene::SceneKind) -> bool {
    *kind == scene::SceneKind::Campus
}

impl Default for SynthParams {
    fn default() -> Self {
        SynthParams {
            frames: 60,
            erp_width: 2048,
            seed: 1,
            lidar: lidar::LidarModel::default(),
            gt_samples_per_m2: 4.0,
            lidar_only: false,
            scene: scene::SceneKind::Campus,
        }
    }
}

pub const CAMERA_PERIOD_NS: i64 = 100_000_000;
/// The camera fires 20 ms after each sweep starts, with up to ±2 ms jitter.
const CAMERA_DELAY_NS: i64 = 20_000_000;

/// Ns from the log start of frame `i`.
pub fn frame_time_ns(seed: u64, i: u32) -> i64 {
    let jitter = (rng::unit(rng::hash3(seed, 0xCA11, i as u64)) * 4e6) as i64 - 2_000_000;
    i as i64 * CAMERA_PERIOD_NS + CAMERA_DELAY_NS + jitter
}

/// Ns from the log start of sweep `i`'s first firing.
pub fn scan_time_ns(model: &lidar::LidarModel, i: u32) -> i64 {
    i as i64 * model.sweep_ns
}

/// The true extrinsic `T_cam_lidar`: the axis change from the LiDAR frame
/// (x forward, y left, z up) to the panorama frame (x right, y down, z
/// forward), a mounting error of a degree or two, and the camera 28 cm above,
/// 5 cm ahead of and 2 cm left of the LiDAR.
pub fn true_extrinsic() -> Se3 {
    let axes = DMat3::from_cols(
        DVec3::new(0.0, 0.0, 1.0),
        DVec3::new(-1.0, 0.0, 0.0),
        DVec3::new(0.0, -1.0, 0.0),
    );
    let mount = DQuat::from_euler(
        glam::EulerRot::XYZ,
        0.8f64.to_radians(),
        (-1.2f64).to_radians(),
        2.0f64.to_radians(),
    );
    let r_cam_lidar = mount * DQuat::from_mat3(&axes);
    let t_lidar_cam = DVec3::new(0.05, 0.02, 0.28);
    let cam_in_lidar = Se3::new(r_cam_lidar.inverse(), t_lidar_cam); // T_lidar_cam
    cam_in_lidar.inverse()
}

#[derive(Serialize)]
struct Calibration {
    description: &'static str,
    #[serde(rename = "T_cam_lidar")]
    t_cam_lidar: TransformJson,
    camera: CameraJson,
}

#[derive(Serialize, serde::Deserialize, Debug, Clone)]
pub struct TransformJson {
    pub rotation_wxyz: [f64; 4],
    pub translation: [f64; 3],
    pub matrix_row_major: [[f64; 4]; 4],
}

impl TransformJson {
    pub fn of(t: &Se3) -> Self {
        TransformJson {
            rotation_wxyz: t.quat_wxyz(),
            translation: t.translation.to_array(),
            matrix_row_major: t.to_rows(),
        }
    }
}

#[derive(Serialize)]
struct CameraJson {
    model: &'static str,
    width: u32,
    height: u32,
}

fn tum_line(t_ns: i64, pose: &Se3) -> String {
    let q = pose.rotation;
    let p = pose.translation;
    format!(
        "{}.{:09} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}\n",
        t_ns.div_euclid(1_000_000_000),
        t_ns.rem_euclid(1_000_000_000),
        p.x,
        p.y,
        p.z,
        q.x,
        q.y,
        q.z,
        q.w
    )
}

fn pose_csv_line(index: u32, t_ns: i64, pose: &Se3) -> String {
    let [w, x, y, z] = pose.quat_wxyz();
    let p = pose.translation;
    format!("{index},{t_ns},{},{},{},{w},{x},{y},{z}\n", p.x, p.y, p.z)
}

/// Summary of a synthesis, also written to `gt/synth.json`.
#[derive(Debug, Clone, Serialize)]
pub struct SynthReport {
    pub params: SynthParams,
    /// ERP frames written (none for a LiDAR-only log).
    pub frames: u32,
    pub scans: u32,
    pub lidar_points: u64,
    pub gt_surface_samples: u64,
    pub path_length_m: f64,
    /// Wall time; not written, so that the files depend on the seed alone.
    #[serde(skip)]
    pub seconds: f64,
}

pub fn run(params: &SynthParams, out: &Path) -> Result<SynthReport> {
    let start = Instant::now();
    let max_frames = params.scene.max_frames();
    if params.frames == 0 || params.frames > max_frames {
        return Err(Error::InvalidArgument(format!(
            "--frames must be in 1..={max_frames} (the {:?} drive ends after {} s), got {}",
            params.scene,
            max_frames / 10,
            params.frames
        )));
    }
    if params.erp_width < 16 || !params.erp_width.is_multiple_of(2) {
        return Err(Error::InvalidArgument(format!(
            "--erp-width must be even and at least 16, got {}",
            params.erp_width
        )));
    }
    let dirs: &[&str] = if params.lidar_only {
        &["", "pcd", "gt"]
    } else {
        &["", "stitching", "pcd", "gt", "gt/depth"]
    };
    for dir in dirs {
        ensure_writable_dir(&out.join(dir))?;
    }
    let scene = scene::Scene::new(params.scene, params.seed);
    let extrinsic = true_extrinsic();
    let lidar_from_cam = extrinsic.inverse();

    let mut cam_csv = String::from("index,timestamp_ns\n");
    let mut lidar_csv = String::from("index,timestamp_ns\n");
    let mut gt_frames = String::from("index,timestamp_ns,tx,ty,tz,qw,qx,qy,qz\n");
    let mut gt_scans = gt_frames.clone();
    let mut tum_frames = String::from("# T_world_lidar at each frame: t tx ty tz qx qy qz qw\n");
    let mut tum_scans =
        String::from("# T_world_lidar at each sweep start: t tx ty tz qx qy qz qw\n");
    let mut lidar_points = 0u64;

    let bar = crate::progress::bar(params.frames as u64, "synth");
    for i in 0..params.frames {
        let t_frame = frame_time_ns(params.seed, i);
        let rig = scene.rig_pose(t_frame);
        if !params.lidar_only {
            let (image, distance) =
                render::render_erp(&scene, &(rig * lidar_from_cam), params.erp_width);
            save_png(&out.join("stitching").join(format!("{i:06}.png")), &image)?;
            save_truth_depth(
                &out.join("gt").join("depth").join(format!("{i:06}.png")),
                &distance,
                params.erp_width,
            )?;
        }

        let t_scan = scan_time_ns(&params.lidar, i);
        let cloud = lidar::sweep(&scene, &params.lidar, params.seed, i as u64, t_scan);
        lidar_points += cloud.len() as u64;
        write_scan(
            &out.join("pcd").join(format!("{i:06}.pcd")),
            &cloud,
            ScanFormat::Pcd(PcdEncoding::Binary),
        )?;

        let _ = writeln!(cam_csv, "{i},{}", EPOCH_NS + t_frame);
        let _ = writeln!(lidar_csv, "{i},{}", EPOCH_NS + t_scan);
        gt_frames.push_str(&pose_csv_line(i, EPOCH_NS + t_frame, &rig));
        tum_frames.push_str(&tum_line(EPOCH_NS + t_frame, &rig));
        let scan_pose = scene.rig_pose(t_scan);
        gt_scans.push_str(&pose_csv_line(i, EPOCH_NS + t_scan, &scan_pose));
        tum_scans.push_str(&tum_line(EPOCH_NS + t_scan, &scan_pose));
        bar.inc(1);
    }
    bar.finish_and_clear();

    if !params.lidar_only {
        write_atomic(&out.join("CAM.csv"), cam_csv.as_bytes())?;
    }
    write_atomic(&out.join("LIDAR.csv"), lidar_csv.as_bytes())?;
    let calibration = Calibration {
        description: "T_cam_lidar maps points from the LiDAR frame into the panorama frame (x right, y down, z forward)",
        t_cam_lidar: TransformJson::of(&extrinsic),
        camera: CameraJson {
            model: "equirectangular",
            width: params.erp_width,
            height: params.erp_width / 2,
        },
    };
    write_atomic(
        &out.join("calibration.json"),
        &serde_json::to_vec_pretty(&calibration).expect("json"),
    )?;

    let gt = out.join("gt");
    if !params.lidar_only {
        write_atomic(&gt.join("rig_frames.csv"), gt_frames.as_bytes())?;
        write_atomic(&gt.join("rig_frames.tum"), tum_frames.as_bytes())?;
    }
    write_atomic(&gt.join("rig_scans.csv"), gt_scans.as_bytes())?;
    write_atomic(&gt.join("rig_scans.tum"), tum_scans.as_bytes())?;
    write_atomic(
        &gt.join("T_cam_lidar.json"),
        &serde_json::to_vec_pretty(&TransformJson::of(&extrinsic)).expect("json"),
    )?;

    // Surface samples around the driven part of the campus.
    let end = scene
        .rig_pose(frame_time_ns(params.seed, params.frames - 1))
        .translation;
    let first = scene.rig_pose(0).translation;
    let centre = (first + end) * 0.5;
    let radius = (end - first).truncate().length() * 0.5 + 40.0;
    let samples = scene.surface_samples(centre, radius, params.gt_samples_per_m2);
    let cloud = PointCloud {
        points: samples
            .iter()
            .map(|(p, _)| p.as_vec3().to_array())
            .collect(),
        rgb: Some(samples.iter().map(|(_, c)| *c).collect()),
        ..Default::default()
    };
    write_scan(&gt.join("surface_samples.ply"), &cloud, ScanFormat::Ply)?;

    let path_length =
        trajectory::distance(frame_time_ns(params.seed, params.frames - 1) as f64 * 1e-9);
    let report = SynthReport {
        params: params.clone(),
        frames: if params.lidar_only { 0 } else { params.frames },
        scans: params.frames,
        lidar_points,
        gt_surface_samples: samples.len() as u64,
        path_length_m: path_length,
        seconds: start.elapsed().as_secs_f64(),
    };
    write_atomic(
        &gt.join("synth.json"),
        &serde_json::to_vec_pretty(&report).expect("json"),
    )?;
    Ok(report)
}

/// A frame's ray distances as [`crate::splat::depth::truth_png`] writes
/// them, atomically.
fn save_truth_depth(path: &Path, distance: &[f32], width: u32) -> Result<()> {
    let png = crate::splat::depth::truth_png(distance, width, width / 2);
    crate::io::image::save_dynamic_png(path, &image::DynamicImage::ImageLuma16(png))
}

/// Whether `out` already holds a finished synthesis with exactly `params`
/// (`gt/synth.json` is written last, so a killed synthesis is not complete;
/// a log from before the frames' depth was kept is not either).
pub fn is_complete(out: &Path, params: &SynthParams) -> bool {
    if !params.lidar_only && !out.join("gt").join("depth").is_dir() {
        return false;
    }
    let Ok(bytes) = std::fs::read(out.join("gt").join("synth.json")) else {
        return false;
    };
    let Ok(v) = serde_json::from_slice::<serde_json::Value>(&bytes) else {
        return false;
    };
    v.get("params") == Some(&serde_json::to_value(params).expect("params serialise"))
}
