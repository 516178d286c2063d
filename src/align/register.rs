//! Cloud-to-cloud registration, the three steps of the seed paper in
//! order: global registration (FPFH matches + RANSAC, [`super::global`]),
//! then ICP refinement ([`super::refine`]), each measured by Open3D's
//! fitness and inlier RMSE ([`super::metrics`]) on the full source against
//! the full target at one evaluation distance, so the steps compare with one
//! another and with the paper's tables.
//!
//! The source comes in already moved by the best guess the caller has (the
//! trajectory similarity for SfM, the identity for two scans), so every
//! step's transform is a correction `T_target_source` near the identity
//! when the guess is good. Global registration does not have to win: ICP
//! starts from whichever of the guess and the RANSAC result fits better,
//! because a confident wrong RANSAC on repetitive geometry (a row of
//! windows) would otherwise drag ICP into the wrong basin.

use glam::DVec3;
use serde::{Deserialize, Serialize};

use super::metrics::{Evaluation, Evaluator};
use super::refine::{refine, RefineParams, Refined, Target};
use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::gpu::Compute;
use crate::lidar::voxel_map::{voxel_downsample, VoxelMap};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegisterParams {
    /// Global registration; None skips it (ICP from the guess).
    pub global: Option<super::global::GlobalParams>,
    /// The ICP target is the target cloud thinned to one point per voxel of
    /// this size (m): denser costs time and adds nothing the source's
    /// spacing can use.
    pub icp_voxel_m: f64,
    /// The ICP source thinned to one point per voxel of this size (m), 0
    /// for all points: a spinning LiDAR's rings crowd the near ground, and
    /// unthinned they outvote the sparse far structure that fixes rotation.
    pub icp_source_voxel_m: f64,
    /// The ICP target's normals are the odometry's: the thinned target goes
    /// into a voxel map of this voxel (m) holding at most
    /// `plane_max_points` per voxel, and a point takes its voxel's plane
    /// normal where the voxel is planar (point-to-point elsewhere). Per-point
    /// PCA normals tilt on foliage, kerbs and edges and bias the solution;
    /// a voxel that is not planar gives none instead.
    pub plane_voxel_m: f64,
    pub plane_max_points: usize,
    pub refine: RefineParams,
    /// Fitness and RMSE are measured at this distance (m).
    pub eval_distance_m: f64,
}

impl Default for RegisterParams {
    fn default() -> Self {
        RegisterParams {
            global: Some(Default::default()),
            icp_voxel_m: 0.1,
            icp_source_voxel_m: 0.0,
            plane_voxel_m: 0.5,
            plane_max_points: 20,
            refine: RefineParams::default(),
            // SfM points carry centimetres of depth noise even when well
            // triangulated, and the map's 5 cm voxel centroids sit up to
            // ~3 cm from the surface: 0.2 m separates points on the right
            // surface from points on the wrong one.
            eval_distance_m: 0.2,
        }
    }
}

impl RegisterParams {
    /// Two LiDAR scans of one place from the identity (the real scan pair):
    /// no trajectory guess, so ICP has to pull in from the global result's
    /// error (up to its 1.5-voxel inlier distance) rather than the
    /// similarity's few centimetres; both clouds are LiDAR, so the
    /// evaluation can be as tight as the scans' noise.
    pub fn scan_to_scan() -> Self {
        RegisterParams {
            global: Some(super::global::GlobalParams {
                voxel_m: 0.25,
                ..Default::default()
            }),
            icp_voxel_m: 0.25,
            icp_source_voxel_m: 0.75,
            refine: RefineParams {
                distances_m: vec![1.5],
                kernel_share: 0.2,
                ..Default::default()
            },
            eval_distance_m: 0.2,
            ..Default::default()
        }
    }
}

/// One step's transform and its evaluation.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Step {
    /// `T_target_source` after the step (the correction of the guess).
    pub transform: Se3,
    pub evaluation: Evaluation,
}

/// What registration found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Registration {
    /// The guess itself, evaluated.
    pub initial: Evaluation,
    /// Global registration; None when skipped, Err text when it failed.
    pub global: Option<std::result::Result<(Step, super::global::GlobalReport), String>>,
    /// ICP refinement; Err text when it failed.
    pub icp: std::result::Result<(Step, Refined), String>,
    /// Points of the source and the target, and of the ICP target.
    pub source_points: usize,
    pub target_points: usize,
    pub icp_target_points: usize,
    /// Wall seconds of global registration, of the ICP target's normals and
    /// index, and of ICP with its evaluation.
    pub global_seconds: f64,
    pub icp_target_seconds: f64,
    pub icp_seconds: f64,
}

impl Registration {
    pub fn global_step(&self) -> Option<&Step> {
        match &self.global {
            Some(Ok((s, _))) => Some(s),
            _ => None,
        }
    }

    pub fn icp_step(&self) -> Option<&Step> {
        self.icp.as_ref().ok().map(|(s, _)| s)
    }
}

/// Register `source` onto `target` (both in the target's frame after the
/// caller's guess). Errors only on unusable input (too few points,
/// non-finite coordinates); a step that fails on valid input is recorded
/// in the result for the gate to read.
pub fn register_clouds(
    compute: &Compute,
    source: &[DVec3],
    target: &[DVec3],
    params: &RegisterParams,
) -> Result<Registration> {
    const MIN_POINTS: usize = 10;
    for (what, cloud) in [("source", source), ("target", target)] {
        if cloud.len() < MIN_POINTS {
            return Err(Error::InvalidArgument(format!(
                "registration needs at least {MIN_POINTS} {what} points, got {}",
                cloud.len()
            )));
        }
        if let Some(i) = cloud.iter().position(|p| !p.is_finite()) {
            return Err(Error::InvalidArgument(format!(
                "{what} point {i} {:?} is not finite",
                cloud[i]
            )));
        }
    }
    let target_f32: Vec<[f32; 3]> = target.iter().map(|p| p.as_vec3().to_array()).collect();
    let evaluator = Evaluator::new(compute, &target_f32, params.eval_distance_m)?;
    let initial = evaluator.evaluate(source, &Se3::IDENTITY)?;

    let clock = std::time::Instant::now();
    let global = params.global.as_ref().map(|g| {
        super::global::register_global(compute, source, target, g)
            .and_then(|(transform, report)| {
                let evaluation = evaluator.evaluate(source, &transform)?;
                Ok((
                    Step {
                        transform,
                        evaluation,
                    },
                    report,
                ))
            })
            .map_err(|e| e.to_string())
    });
    // ICP from whichever start fits better (ties: the guess).
    let start = match &global {
        Some(Ok((s, _))) if s.evaluation.fitness > initial.fitness => s.transform,
        _ => Se3::IDENTITY,
    };

    let global_seconds = clock.elapsed().as_secs_f64();
    let clock = std::time::Instant::now();
    let mut planes = VoxelMap::new(params.plane_voxel_m, params.plane_max_points);
    planes.add(&voxel_downsample(target, params.icp_voxel_m));
    let (icp_target, normals) = planes.points_with_normals();
    let icp_target_f32: Vec<[f32; 3]> = icp_target.iter().map(|p| p.as_vec3().to_array()).collect();
    let normals = params.refine.point_to_plane.then_some(normals);
    let max_distance = params
        .refine
        .distances_m
        .iter()
        .copied()
        .fold(0.0, f64::max);
    let icp_index = Target::new(compute, &icp_target_f32, normals, max_distance)?;
    let icp_target_seconds = clock.elapsed().as_secs_f64();
    let clock = std::time::Instant::now();
    let thinned;
    let icp_source = if params.icp_source_voxel_m > 0.0 {
        thinned = voxel_downsample(source, params.icp_source_voxel_m);
        &thinned[..]
    } else {
        source
    };
    let icp = refine(&icp_index, icp_source, &start, &params.refine)
        .and_then(|r| {
            let evaluation = evaluator.evaluate(source, &r.transform)?;
            Ok((
                Step {
                    transform: r.transform,
                    evaluation,
                },
                r,
            ))
        })
        .map_err(|e| e.to_string());
    Ok(Registration {
        initial,
        global,
        icp,
        source_points: source.len(),
        target_points: target.len(),
        icp_target_points: icp_target.len(),
        global_seconds,
        icp_target_seconds,
        icp_seconds: clock.elapsed().as_secs_f64(),
    })
}
