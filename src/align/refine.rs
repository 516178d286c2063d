//! ICP refinement of a registration: the odometry's robust ICP
//! ([`crate::lidar::icp::register`], Geman-McClure weights, point-to-plane
//! where the target has a normal, point-to-point otherwise or on request)
//! run coarse to fine over a schedule of correspondence distances, on the
//! compute device's neighbour index (the GPU voxel grid: one batch and one
//! wait per level).
//!
//! The source is moved to its own centroid before it is registered: the
//! ICP increments rotate about the pose's translation, and with the
//! centroid there a rotation barely moves the cloud's centre, which keeps
//! the normal equations well conditioned (as the odometry does by rotating
//! about the sensor).

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::gpu::Compute;
use crate::kernels::voxel_grid::NeighbourIndex;
use crate::lidar::icp::{register, IcpOptions, MapView};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefineParams {
    /// Correspondence distances, coarse to fine (m); each level starts from
    /// the one before. The first must be at least the initial error.
    pub distances_m: Vec<f64>,
    /// Geman-McClure scale as a share of each level's distance.
    pub kernel_share: f64,
    /// Point-to-plane where the target has a normal (false: point-to-point).
    pub point_to_plane: bool,
    pub max_iterations: usize,
    /// A level ends when the update is below this (radians + metres). A
    /// registration is run once, not per sweep, so it can afford to
    /// converge far tighter than odometry's 1e-4.
    pub convergence: f64,
}

impl Default for RefineParams {
    fn default() -> Self {
        RefineParams {
            // The trajectory similarity already lands within a few
            // decimetres; three levels pull in from there to the noise of
            // SfM's points.
            distances_m: vec![0.5, 0.25, 0.1],
            kernel_share: 0.3,
            point_to_plane: true,
            max_iterations: 30,
            convergence: 1e-6,
        }
    }
}

/// The refined transform and how the last level ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Refined {
    /// `T_target_source`.
    pub transform: Se3,
    /// Iterations over all levels.
    pub iterations: usize,
    /// Correspondences and their RMS distance at the last level (m).
    pub correspondences: usize,
    pub rmse_m: f64,
    pub converged: bool,
    /// Directions the correspondences left unconstrained (kept from the initial guess).
    pub degenerate_directions: usize,
}

/// The target of a refinement: its points, their index and normals.
pub struct Target {
    points: Vec<DVec3>,
    normals: Option<Vec<Option<DVec3>>>,
    index: NeighbourIndex,
    voxel: f64,
}

impl Target {
    /// Index `points` for correspondence distances up to `max_distance`;
    /// `normals` (None where a point has none) enable point-to-plane.
    pub fn new(
        compute: &Compute,
        points: &[[f32; 3]],
        normals: Option<Vec<Option<DVec3>>>,
        max_distance: f64,
    ) -> Result<Target> {
        if let Some(n) = &normals {
            if n.len() != points.len() {
                return Err(Error::InvalidArgument(format!(
                    "{} normals for {} target points",
                    n.len(),
                    points.len()
                )));
            }
        }
        Ok(Target {
            points: points
                .iter()
                .map(|p| DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64))
                .collect(),
            normals,
            index: NeighbourIndex::build(compute, points, max_distance as f32)?,
            voxel: max_distance,
        })
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Refine `initial` (`T_target_source`) by ICP of `source` onto `target`.
pub fn refine(
    target: &Target,
    source: &[DVec3],
    initial: &Se3,
    params: &RefineParams,
) -> Result<Refined> {
    if params.distances_m.is_empty()
        || params
            .distances_m
            .iter()
            .any(|&d| !(d > 0.0 && d <= target.voxel))
    {
        return Err(Error::InvalidArgument(format!(
            "ICP distances {:?} must be positive and at most the target index's {} m",
            params.distances_m, target.voxel
        )));
    }
    if source.is_empty() {
        return Err(Error::InvalidArgument("ICP has no source points".into()));
    }
    let centroid = source.iter().sum::<DVec3>() / source.len() as f64;
    let centred: Vec<DVec3> = source.iter().map(|p| *p - centroid).collect();
    let to_centroid = Se3::new(glam::DQuat::IDENTITY, centroid);
    let view = MapView {
        index: &target.index,
        points: &target.points,
        normals: if params.point_to_plane {
            target.normals.as_deref()
        } else {
            None
        },
    };
    let options = IcpOptions {
        max_iterations: params.max_iterations,
        convergence: params.convergence,
        ..Default::default()
    };
    let mut pose = *initial * to_centroid;
    let mut out = Refined {
        transform: *initial,
        iterations: 0,
        correspondences: 0,
        rmse_m: f64::INFINITY,
        converged: false,
        degenerate_directions: 0,
    };
    for &d in &params.distances_m {
        let r = register(&view, &centred, pose, d, params.kernel_share * d, &options)?;
        pose = r.pose;
        out.iterations += r.iterations;
        out.correspondences = r.correspondences;
        out.rmse_m = r.rmse;
        out.converged = r.converged;
        out.degenerate_directions = out.degenerate_directions.max(r.degenerate_directions);
    }
    out.transform = pose * to_centroid.inverse();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::rng::{hash3, unit};
    use glam::DQuat;

    /// Three walls and a floor of a 6 m room, 3 cm apart, with normals.
    fn room() -> (Vec<[f32; 3]>, Vec<Option<DVec3>>) {
        let mut p = Vec::new();
        let mut n = Vec::new();
        for i in 0..200 {
            for j in 0..100 {
                let (a, b) = (i as f32 * 0.03, j as f32 * 0.03);
                p.push([a, b, 0.0]);
                n.push(Some(DVec3::Z));
                p.push([a, 0.0, b]);
                n.push(Some(DVec3::Y));
                p.push([0.0, a, b]);
                n.push(Some(DVec3::X));
            }
        }
        (p, n)
    }

    #[test]
    fn recovers_a_small_motion_from_a_partial_noisy_copy() {
        let (points, normals) = room();
        let truth = Se3::new(
            DQuat::from_euler(glam::EulerRot::ZYX, 0.03, -0.02, 0.01),
            DVec3::new(0.12, -0.08, 0.05),
        );
        let inv = truth.inverse();
        // Every seventh point (all three planes), jittered by 1 cm, in the source frame.
        let source: Vec<DVec3> = points
            .iter()
            .enumerate()
            .filter(|(i, _)| i % 7 == 0)
            .map(|(i, p)| {
                let e = DVec3::new(
                    unit(hash3(3, i as u64, 0)) - 0.5,
                    unit(hash3(3, i as u64, 1)) - 0.5,
                    unit(hash3(3, i as u64, 2)) - 0.5,
                ) * 0.02;
                inv.transform_point(DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64) + e)
            })
            .collect();
        for point_to_plane in [true, false] {
            let target = Target::new(&Compute::Cpu, &points, Some(normals.clone()), 0.5).unwrap();
            let r = refine(
                &target,
                &source,
                &Se3::IDENTITY,
                &RefineParams {
                    point_to_plane,
                    ..Default::default()
                },
            )
            .unwrap();
            let et = (r.transform.translation - truth.translation).length();
            let er = r.transform.rotation.angle_between(truth.rotation);
            assert!(
                et < 0.005 && er < 0.002,
                "plane {point_to_plane}: {et} m {er} rad {r:?}"
            );
            assert!(r.rmse_m < 0.02, "{r:?}");
        }
    }

    #[test]
    fn refuses_bad_schedules_and_empty_sources() {
        let (points, normals) = room();
        let target = Target::new(&Compute::Cpu, &points, Some(normals), 0.3).unwrap();
        let src = [DVec3::ZERO];
        let too_far = RefineParams {
            distances_m: vec![0.5],
            ..Default::default()
        };
        assert!(refine(&target, &src, &Se3::IDENTITY, &too_far).is_err());
        let none = RefineParams {
            distances_m: vec![],
            ..Default::default()
        };
        assert!(refine(&target, &src, &Se3::IDENTITY, &none).is_err());
        let ok = RefineParams {
            distances_m: vec![0.3],
            ..Default::default()
        };
        assert!(refine(&target, &[], &Se3::IDENTITY, &ok).is_err());
    }
}
