//! The PAIR-360 layout: `stitching/<i>.png|jpg` (ERP frames), `pcd/<i>.pcd`
//! (sweeps), `CAM.csv` (frame timestamps), a calibration JSON, and
//! optionally `LIDAR.csv` (sweep timestamps; without it sweep i is taken to
//! share frame i's timestamp, so the counts must match).
//!
//! A LiDAR-only log (`omnisplat synth --lidar-only`) has no `stitching/`
//! folder: it has no frames, needs no `CAM.csv`, and must time its sweeps
//! with `LIDAR.csv`.

use std::path::Path;

use super::calibration::read_calibration;
use super::timestamps::read_timestamps;
use super::{list_files, Log};
use crate::error::{Error, Result};

pub const CALIBRATION_NAMES: [&str; 2] = ["calibration.json", "calib.json"];

pub fn open(root: &Path) -> Result<Log> {
    let stitching = root.join("stitching");
    let scans = list_files(&root.join("pcd"), &["pcd"])?;
    let cam_csv = root.join("CAM.csv");
    let lidar_csv = root.join("LIDAR.csv");
    let lidar_only = !stitching.exists() && !cam_csv.exists();
    if lidar_only && !lidar_csv.exists() {
        return Err(Error::bad_file(
            root,
            "a log without stitching/ and CAM.csv (LiDAR only) needs LIDAR.csv to time its scans",
        ));
    }
    let (images, cam_times) = if lidar_only {
        (Vec::new(), Vec::new())
    } else {
        (
            list_files(&stitching, &["png", "jpg", "jpeg"])?,
            read_timestamps(&cam_csv)?,
        )
    };
    if cam_times.len() != images.len() {
        return Err(Error::bad_file(
            &cam_csv,
            format!(
                "{} timestamps for {} images in stitching/",
                cam_times.len(),
                images.len()
            ),
        ));
    }
    let scan_times = if lidar_csv.exists() {
        let t = read_timestamps(&lidar_csv)?;
        if t.len() != scans.len() {
            return Err(Error::bad_file(
                &lidar_csv,
                format!("{} timestamps for {} scans in pcd/", t.len(), scans.len()),
            ));
        }
        t
    } else {
        if scans.len() != images.len() {
            return Err(Error::bad_file(
                root.join("pcd"),
                format!(
                    "{} scans for {} images, and no LIDAR.csv to time them separately",
                    scans.len(),
                    images.len()
                ),
            ));
        }
        cam_times.clone()
    };
    let calibration_file = CALIBRATION_NAMES
        .iter()
        .map(|n| root.join(n))
        .find(|p| p.exists())
        .ok_or_else(|| {
            Error::bad_file(
                root.join(CALIBRATION_NAMES[0]),
                "calibration file is missing",
            )
        })?;
    let t_cam_lidar = read_calibration(&calibration_file)?;
    Ok(Log::assemble(
        root,
        "pair360",
        (images, cam_times),
        (scans, scan_times),
        t_cam_lidar,
        calibration_file,
    ))
}
