//! Scan-to-map LiDAR odometry in the manner KISS-ICP made standard:
//! constant-velocity prediction, deskewing with per-point time, two-level
//! voxel downsampling, an adaptive correspondence threshold learned from how
//! far the prediction was off, robust point-to-point ICP, and a voxel map
//! with a capped number of points per voxel.
//!
//! Poses are `T_world_lidar` at each sweep's start time; the world frame is
//! the first sweep's LiDAR frame (CONVENTIONS.md). Internally sweeps are
//! deskewed to, and registered at, their *middle*: a sweep that could not be
//! deskewed (the first ones, before any motion is known) is on average a
//! mid-sweep observation, so the map they seed carries no bias that the
//! deskewed sweeps after them would then inherit.

use glam::DVec3;
use serde::Serialize;

use super::icp::{register, register_cpu_with, IcpOptions, MapView};
use super::localizability::{keep_prior_along, Localizability};
use super::voxel_map::{voxel_downsample, VoxelMap};
use crate::error::Result;
use crate::geometry::pose::Se3;
use crate::gpu::Compute;
use crate::io::pointcloud::PointCloud;
use crate::kernels::voxel_grid::NeighbourIndex;

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct OdometryParams {
    pub max_range_m: f64,
    pub min_range_m: f64,
    /// Map voxel size; KISS-ICP's default is max_range / 100.
    pub voxel_m: f64,
    pub max_points_per_voxel: usize,
    /// Correspondence threshold until the first motion has been observed.
    pub initial_threshold_m: f64,
    /// Model deviations below this do not update the adaptive threshold.
    pub min_motion_m: f64,
    pub deskew: bool,
    /// Point-to-plane residuals where the map voxel is planar.
    pub point_to_plane: bool,
    /// Sweeps with fewer points than this (after downsampling) keep the prior.
    pub min_source_points: usize,
}

impl Default for OdometryParams {
    fn default() -> Self {
        OdometryParams {
            max_range_m: 100.0,
            min_range_m: 1.0,
            voxel_m: 1.0,
            max_points_per_voxel: 20,
            initial_threshold_m: 2.0,
            min_motion_m: 0.1,
            deskew: true,
            point_to_plane: true,
            min_source_points: 100,
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ScanResult {
    pub points_in: usize,
    pub points_source: usize,
    pub iterations: usize,
    pub correspondences: usize,
    pub rmse_m: f64,
    pub threshold_m: f64,
    /// Directions kept from the motion prior: the most the ICP dropped in
    /// any iteration, or the ones the sweep's surfaces leave unconstrained
    /// at the solution ([`Localizability`]), whichever are more.
    pub degenerate_directions: usize,
    /// Which unknowns they were, as [`super::icp::axis_names`] spells them
    /// (both tests' directions together).
    pub degenerate_axes: String,
    /// The same as a mask over [rx, ry, rz, tx, ty, tz].
    #[serde(skip)]
    pub degenerate_mask: u8,
    /// The weakest rotation and translation shares of the sweep's
    /// [`Localizability`] at the solution (NaN when not measured).
    pub weakest_share: (f64, f64),
    /// Why the motion prior was used instead of ICP, if it was.
    pub used_prior: Option<String>,
    /// Mid-sweep pose in the internal frame (see [`Odometry::trajectory`]).
    #[serde(skip)]
    pub pose: Se3,
}

pub struct Odometry {
    pub params: OdometryParams,
    map: VoxelMap,
    /// `T_world_lidar` at the middle of each sweep, internal world frame.
    mid_poses: Vec<Se3>,
    model_sse: f64,
    model_samples: usize,
    /// The first sweep, kept until the second reveals how to deskew it.
    first_sweep: Option<PointCloud>,
}

impl Odometry {
    pub fn new(params: OdometryParams) -> Odometry {
        Odometry {
            map: VoxelMap::new(params.voxel_m, params.max_points_per_voxel),
            params,
            mid_poses: Vec::new(),
            model_sse: 0.0,
            model_samples: 0,
            first_sweep: None,
        }
    }

    /// `T_world_lidar` at each sweep's start, with the world re-anchored at
    /// the first sweep's start frame. Sweeps are registered at their middle,
    /// so the internal frame is the first sweep's middle; once later sweeps
    /// reveal the velocity, each start pose is its middle pose moved back by
    /// half a sweep of that velocity.
    pub fn trajectory(&self) -> Vec<Se3> {
        let n = self.mid_poses.len();
        let velocity = |k: usize| -> Se3 {
            match (k, n) {
                (_, 0 | 1) => Se3::IDENTITY,
                (0, _) => self.mid_poses[0].inverse() * self.mid_poses[1],
                _ => self.mid_poses[k - 1].inverse() * self.mid_poses[k],
            }
        };
        let starts: Vec<Se3> = (0..n)
            .map(|k| self.mid_poses[k] * Se3::IDENTITY.interpolate(&velocity(k).inverse(), 0.5))
            .collect();
        let anchor = starts.first().map_or(Se3::IDENTITY, |s| s.inverse());
        starts.iter().map(|s| anchor * *s).collect()
    }

    /// The map in the world frame of [`Odometry::trajectory`].
    pub fn map_points(&self) -> Vec<DVec3> {
        let anchor = match self.trajectory().first() {
            None => Se3::IDENTITY,
            Some(_) => {
                let n = self.mid_poses.len();
                let v = if n > 1 {
                    self.mid_poses[0].inverse() * self.mid_poses[1]
                } else {
                    Se3::IDENTITY
                };
                (self.mid_poses[0] * Se3::IDENTITY.interpolate(&v.inverse(), 0.5)).inverse()
            }
        };
        self.map
            .points()
            .into_iter()
            .map(|p| anchor.transform_point(p))
            .collect()
    }

    fn threshold(&self) -> f64 {
        if self.model_samples == 0 {
            self.params.initial_threshold_m
        } else {
            (self.model_sse / self.model_samples as f64).sqrt()
        }
    }

    /// The sweep's points within range, deskewed to its middle by `delta`
    /// (the motion over one sweep, spread over the firing times), then the
    /// map-resolution frame and the coarser registration source.
    fn preprocess(
        &self,
        cloud: &PointCloud,
        delta: &Se3,
        sweep_ns: i64,
    ) -> (Vec<DVec3>, Vec<DVec3>) {
        let p = &self.params;
        // Motion from mid-sweep to the point's firing time, s in [-0.5, 0.5] sweeps.
        let motion = |s: f64| {
            if s >= 0.0 {
                Se3::IDENTITY.interpolate(delta, s)
            } else {
                Se3::IDENTITY.interpolate(&delta.inverse(), -s)
            }
        };
        let times = cloud.time_offset_ns.as_ref();
        let mut points = Vec::with_capacity(cloud.len());
        for (i, q) in cloud.points.iter().enumerate() {
            let v = DVec3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            let r = v.length();
            if r < p.min_range_m || r > p.max_range_m {
                continue;
            }
            let v = match (p.deskew, times) {
                (true, Some(t)) if sweep_ns > 0 => {
                    let s = (t[i] as f64 / sweep_ns as f64).clamp(0.0, 1.0) - 0.5;
                    motion(s).transform_point(v)
                }
                _ => v,
            };
            points.push(v);
        }
        let frame = voxel_downsample(&points, 0.5 * p.voxel_m);
        let source = voxel_downsample(&frame, 1.5 * p.voxel_m);
        (frame, source)
    }

    /// Register `source` on the map from `prediction` into `result`.
    fn solve(
        &self,
        compute: &Compute,
        source: &[DVec3],
        prediction: Se3,
        sigma: f64,
        result: &mut ScanResult,
    ) -> Result<()> {
        let p = &self.params;
        let max_distance = 3.0 * sigma;
        result.pose = prediction;
        result.points_source = source.len();
        result.threshold_m = max_distance;
        if source.len() < p.min_source_points {
            result.used_prior = Some(format!("only {} points after downsampling", source.len()));
        } else if self.map.is_empty() {
            result.used_prior = Some("the map is empty".into());
        } else {
            let (map, normals, near) = self.map.points_with_normals_indexed();
            let normals = p.point_to_plane.then_some(normals.as_slice());
            let icp = match compute {
                // The map's voxels are the CPU path's index: the same
                // neighbours as a k-d tree over the map, without building one.
                Compute::Cpu => register_cpu_with(
                    &|queries| Ok(near.nearest(queries, max_distance as f32)),
                    &map,
                    normals,
                    source,
                    prediction,
                    max_distance,
                    sigma / 3.0,
                    &IcpOptions::default(),
                )?,
                Compute::Gpu(_) => {
                    let index = NeighbourIndex::build(compute, &near.points, max_distance as f32)?;
                    let view = MapView {
                        index: &index,
                        points: &map,
                        normals,
                    };
                    register(
                        &view,
                        source,
                        prediction,
                        max_distance,
                        sigma / 3.0,
                        &IcpOptions::default(),
                    )?
                }
            };
            result.iterations = icp.iterations;
            result.correspondences = icp.correspondences;
            result.rmse_m = icp.rmse;
            result.degenerate_directions = icp.degenerate_directions;
            result.degenerate_mask = icp.degenerate_axes;
            if icp.correspondences < p.min_source_points / 2 {
                result.used_prior = Some(format!("only {} correspondences", icp.correspondences));
            } else {
                result.pose = icp.pose;
                // Directions the surfaces under the registered sweep do not
                // pin keep the prior, whatever the ICP's rows made of them.
                let moved: Vec<DVec3> = source
                    .iter()
                    .map(|&q| icp.pose.transform_point(q))
                    .collect();
                if let Some(l) = Localizability::measure(&moved, icp.pose.translation, &self.map) {
                    let (rotations, translations) = l.unconstrained();
                    if !rotations.is_empty() || !translations.is_empty() {
                        result.pose =
                            keep_prior_along(&prediction, &icp.pose, &rotations, &translations);
                    }
                    result.degenerate_directions = result
                        .degenerate_directions
                        .max(rotations.len() + translations.len());
                    result.degenerate_mask |= l.unconstrained_axes();
                    result.weakest_share = l.weakest();
                }
            }
            result.degenerate_axes = super::icp::axis_names(result.degenerate_mask);
        }

        Ok(())
    }

    /// Register one sweep. `sweep_ns` is the sweep period (for deskewing).
    ///
    /// The first two sweeps come before any motion is known, so they cannot
    /// be deskewed; once the second is registered, both are deskewed with
    /// the motion it revealed, the map is made again from the first, and
    /// the second is registered once more. (Left as they were, the first
    /// sweep's distortion — the rig sways by milliradians within a sweep —
    /// tilts the map every later sweep is registered on.)
    pub fn register_scan(
        &mut self,
        compute: &Compute,
        cloud: &PointCloud,
        sweep_ns: i64,
    ) -> Result<ScanResult> {
        let delta = match self.mid_poses.len() {
            0 | 1 => Se3::IDENTITY,
            n => self.mid_poses[n - 2].inverse() * self.mid_poses[n - 1],
        };
        let prediction = self
            .mid_poses
            .last()
            .map_or(Se3::IDENTITY, |last| *last * delta);
        let (mut frame, source) = self.preprocess(cloud, &delta, sweep_ns);
        let sigma = self.threshold();
        let mut result = ScanResult {
            points_in: cloud.len(),
            points_source: source.len(),
            iterations: 0,
            correspondences: 0,
            rmse_m: 0.0,
            threshold_m: 3.0 * sigma,
            degenerate_directions: 0,
            degenerate_axes: String::new(),
            degenerate_mask: 0,
            weakest_share: (f64::NAN, f64::NAN),
            used_prior: None,
            pose: prediction,
        };
        if self.mid_poses.is_empty() {
            result.pose = Se3::IDENTITY;
            if self.params.deskew && cloud.time_offset_ns.is_some() && sweep_ns > 0 {
                self.first_sweep = Some(cloud.clone());
            }
        } else {
            self.solve(compute, &source, prediction, sigma, &mut result)?;
        }
        if self.mid_poses.len() == 1 && result.used_prior.is_none() {
            if let Some(first) = self.first_sweep.take() {
                let first_pose = self.mid_poses[0];
                let motion = first_pose.inverse() * result.pose;
                let (first_frame, _) = self.preprocess(&first, &motion, sweep_ns);
                self.map = VoxelMap::new(self.params.voxel_m, self.params.max_points_per_voxel);
                let world: Vec<DVec3> = first_frame
                    .iter()
                    .map(|&q| first_pose.transform_point(q))
                    .collect();
                self.map.add(&world);
                let (again_frame, again_source) = self.preprocess(cloud, &motion, sweep_ns);
                let first_pass = result.clone();
                self.solve(compute, &again_source, first_pass.pose, sigma, &mut result)?;
                if result.used_prior.is_some() {
                    result = first_pass; // the deskewed sweep did not register: keep the first
                } else {
                    frame = again_frame;
                }
            }
        }
        let p = &self.params;

        // Adaptive threshold: how far the prediction was from the estimate,
        // as the displacement of a point at max range.
        if !self.mid_poses.is_empty() {
            let dev = prediction.inverse() * result.pose;
            let angle = dev.rotation.angle_between(glam::DQuat::IDENTITY);
            let displacement = 2.0 * p.max_range_m * (angle / 2.0).sin() + dev.translation.length();
            if displacement > p.min_motion_m {
                self.model_sse += displacement * displacement;
                self.model_samples += 1;
            }
        }
        let world: Vec<DVec3> = frame
            .iter()
            .map(|&q| result.pose.transform_point(q))
            .collect();
        self.map.add(&world);
        self.map.remove_far(result.pose.translation, p.max_range_m);
        self.mid_poses.push(result.pose);
        Ok(result)
    }
}
