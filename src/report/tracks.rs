//! The tracks of the top-down plot, all in the run's world frame (the
//! first sweep's LiDAR frame): the odometry as lidar-map wrote it, the SfM
//! keyframe centres under the align stage's `S_world_sfm`, and the ground
//! truth the run was given, moved to agree with the odometry at the first
//! sweep (as lidar-map's ATE and colorize place it).

use std::path::{Path, PathBuf};

use glam::DVec3;

use crate::artifacts::StageRecord;
use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::io::trajectory::{pose_at, read_tum};

/// The registered keyframes' centres (`T_rig_sfm⁻¹` of `sfm/poses.json`)
/// placed in the world by `align/alignment.json`.
pub fn sfm_centres_in_world(run: &Path) -> Result<Vec<DVec3>> {
    let path = run.join("sfm").join("poses.json");
    let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
    let rows: Vec<crate::stages::sfm::PoseRow> = serde_json::from_slice(&bytes)
        .map_err(|e| Error::bad_file(&path, format!("not an SfM poses file: {e}")))?;
    let alignment = crate::align::gate::read_alignment(&run.join("align"))?;
    Ok(rows
        .iter()
        .map(|r| {
            alignment
                .world_from_sfm
                .transform_point(r.pose.inverse().translation)
        })
        .collect())
}

/// The ground-truth trajectory lidar-map was given (its `ground_truth`
/// parameter, or its one input by the absolute path its record holds), in the run's world: the truth's pose at
/// the first sweep is mapped onto the odometry's. None when the run had
/// no ground truth.
pub fn truth_in_world(
    lidar_map: &StageRecord,
    lidar: &[(i64, Se3)],
) -> Result<Option<(PathBuf, Vec<DVec3>)>> {
    // A `ground_truth` parameter where a version records one, else the
    // stage's one input (what it digested).
    let named = lidar_map
        .parameters
        .get("ground_truth")
        .and_then(|v| v.as_str())
        .map(PathBuf::from);
    let Some(path) = named.or_else(|| lidar_map.inputs.first().map(|d| PathBuf::from(&d.path)))
    else {
        return Ok(None);
    };
    let Some(&(t0, first)) = lidar.first() else {
        return Ok(None);
    };
    let truth = read_tum(&path)?;
    let at = pose_at(&truth, t0).ok_or_else(|| Error::bad_file(&path, "an empty trajectory"))?;
    let run_from_truth = first * at.inverse();
    let points = truth
        .iter()
        .map(|(_, p)| run_from_truth.transform_point(p.translation))
        .collect();
    Ok(Some((path, points)))
}
