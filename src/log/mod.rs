//! Sensor logs on disk: the PAIR-360 layout and a generic manifest, both
//! read into one [`Log`]: frames, scans, timestamps (integer ns) and the
//! LiDAR→camera calibration. Temporal pairing lives in [`pairing`].

pub mod calibration;
pub mod manifest;
pub mod pair360;
pub mod pairing;
pub mod timestamps;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::pose::Se3;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Frame {
    pub index: u32,
    pub path: PathBuf,
    pub timestamp_ns: i64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Scan {
    pub index: u32,
    pub path: PathBuf,
    pub timestamp_ns: i64,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Log {
    pub root: PathBuf,
    pub layout: String,
    pub frames: Vec<Frame>,
    pub scans: Vec<Scan>,
    /// LiDAR -> panorama frame.
    #[serde(rename = "T_cam_lidar")]
    pub t_cam_lidar: Se3,
    pub calibration_file: PathBuf,
}

impl Log {
    /// A log from files and their timestamps, indexed in order.
    pub fn assemble(
        root: &Path,
        layout: &str,
        frames: (Vec<PathBuf>, Vec<i64>),
        scans: (Vec<PathBuf>, Vec<i64>),
        t_cam_lidar: Se3,
        calibration_file: PathBuf,
    ) -> Log {
        Log {
            root: root.to_path_buf(),
            layout: layout.to_string(),
            frames: frames
                .0
                .into_iter()
                .zip(frames.1)
                .enumerate()
                .map(|(i, (path, timestamp_ns))| Frame {
                    index: i as u32,
                    path,
                    timestamp_ns,
                })
                .collect(),
            scans: scans
                .0
                .into_iter()
                .zip(scans.1)
                .enumerate()
                .map(|(i, (path, timestamp_ns))| Scan {
                    index: i as u32,
                    path,
                    timestamp_ns,
                })
                .collect(),
            t_cam_lidar,
            calibration_file,
        }
    }
}

/// Open a log folder: a `manifest.json` wins; otherwise the PAIR-360 layout.
/// Every path in the [`Log`] is absolute (under the canonical `root`): the
/// ingest stage stores them in `log.json`, which later stages read from
/// whatever directory they are started in.
pub fn open(root: &Path) -> Result<Log> {
    if !root.is_dir() {
        return Err(Error::bad_file(
            root,
            "log folder does not exist or is not a folder",
        ));
    }
    let root = &std::fs::canonicalize(root).map_err(|e| Error::io(root, e))?;
    let manifest = root.join("manifest.json");
    if manifest.exists() {
        return manifest::open(&manifest);
    }
    if root.join("stitching").is_dir() || root.join("pcd").is_dir() {
        return pair360::open(root);
    }
    Err(Error::bad_file(
        root,
        "not a recognised log: expected manifest.json, or the PAIR-360 folders stitching/ and pcd/",
    ))
}

/// Files of a folder with one of `exts` (lower-case, no dot), sorted by the
/// number in their stem when every stem has one (so 2.png < 10.png), else by name.
pub fn list_files(dir: &Path, exts: &[&str]) -> Result<Vec<PathBuf>> {
    if !dir.is_dir() {
        return Err(Error::bad_file(dir, "folder is missing"));
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_lowercase())
            .unwrap_or_default();
        if path.is_file() && exts.contains(&ext.as_str()) {
            files.push(path);
        }
    }
    let number = |p: &PathBuf| -> Option<u64> {
        let stem = p.file_stem()?.to_string_lossy().into_owned();
        let digits: String = stem.chars().filter(|c| c.is_ascii_digit()).collect();
        digits.parse().ok()
    };
    if files.iter().all(|p| number(p).is_some()) {
        files.sort_by_key(|p| (number(p), p.clone()));
    } else {
        files.sort();
    }
    if files.is_empty() {
        return Err(Error::bad_file(
            dir,
            format!("no files with extension {}", exts.join("/")),
        ));
    }
    Ok(files)
}
