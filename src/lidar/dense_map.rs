//! The dense map that fusion seeds Gaussians from (issue 12): every sweep,
//! deskewed with the *final* trajectory, in the world frame, voxel-filtered.
//!
//! The odometry's own map keeps at most a few points per metre-sized voxel
//! (the right structure to register against, too thin to initialise a
//! splat). Here each point goes to the world through the pose at its own
//! firing time, `T_world_lidar(t_sweep + offset)`, interpolated along the
//! published trajectory (poses at sweep starts, so the last sweep's later
//! points hold its pose), and each `voxel_m` voxel keeps the *centroid* of
//! its points and their mean intensity: a centroid sits on the surface
//! where the range noise averages out, which is what a Gaussian's mean
//! should start from. Output order is by voxel key, so the same sweeps and
//! poses give the same bytes.

use std::collections::HashMap;

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::io::pointcloud::PointCloud;
use crate::io::trajectory::pose_at;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DenseMapParams {
    /// Voxel of the filter (m): 5 cm, the seed paper's aggregation.
    pub voxel_m: f64,
    /// Returns nearer than this are dropped (the vehicle, the mount).
    pub min_range_m: f64,
    /// Returns farther than this are dropped (sparse, and noisy in angle).
    pub max_range_m: f64,
}

impl Default for DenseMapParams {
    fn default() -> Self {
        DenseMapParams {
            voxel_m: 0.05,
            min_range_m: 1.0,
            max_range_m: 60.0,
        }
    }
}

#[derive(Default)]
struct Cell {
    sum: DVec3,
    intensity: f64,
    count: u32,
}

/// Voxel-filtered world points, accumulated sweep by sweep.
pub struct DenseMap {
    params: DenseMapParams,
    cells: HashMap<(i32, i32, i32), Cell>,
    points_in: u64,
}

impl DenseMap {
    pub fn new(params: DenseMapParams) -> Result<Self> {
        if !(params.voxel_m.is_finite() && params.voxel_m > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "the dense map voxel must be a positive length, got {}",
                params.voxel_m
            )));
        }
        Ok(DenseMap {
            params,
            cells: HashMap::new(),
            points_in: 0,
        })
    }

    /// Add one sweep taken at `timestamp_ns`; `trajectory` is `T_world_lidar`
    /// at the sweep starts (sorted). Points without a time offset take the
    /// sweep's start pose; non-finite points are skipped.
    pub fn add_sweep(&mut self, cloud: &PointCloud, timestamp_ns: i64, trajectory: &[(i64, Se3)]) {
        let Some(start) = pose_at(trajectory, timestamp_ns) else {
            return;
        };
        let inv = 1.0 / self.params.voxel_m;
        let (near2, far2) = (
            self.params.min_range_m * self.params.min_range_m,
            self.params.max_range_m * self.params.max_range_m,
        );
        for (i, p) in cloud.points.iter().enumerate() {
            let local = DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let r2 = local.length_squared();
            if !local.is_finite() || r2 < near2 || r2 > far2 {
                continue;
            }
            let pose = match &cloud.time_offset_ns {
                Some(t) if t[i] != 0 => pose_at(trajectory, timestamp_ns + t[i]).unwrap_or(start),
                _ => start,
            };
            let w = pose.transform_point(local);
            let key = (
                (w.x * inv).floor() as i32,
                (w.y * inv).floor() as i32,
                (w.z * inv).floor() as i32,
            );
            let cell = self.cells.entry(key).or_default();
            cell.sum += w;
            cell.intensity += cloud.intensity.as_ref().map_or(0.0, |v| v[i] as f64);
            cell.count += 1;
            self.points_in += 1;
        }
    }

    /// Points accepted so far (before the filter).
    pub fn points_in(&self) -> u64 {
        self.points_in
    }

    /// The centroids and mean intensities, in voxel-key order.
    pub fn cloud(&self, with_intensity: bool) -> PointCloud {
        let mut keys: Vec<&(i32, i32, i32)> = self.cells.keys().collect();
        keys.sort_unstable();
        let mut points = Vec::with_capacity(keys.len());
        let mut intensity = Vec::with_capacity(if with_intensity { keys.len() } else { 0 });
        for k in keys {
            let c = &self.cells[k];
            let n = c.count as f64;
            points.push((c.sum / n).as_vec3().to_array());
            if with_intensity {
                intensity.push((c.intensity / n) as f32);
            }
        }
        PointCloud {
            points,
            intensity: with_intensity.then_some(intensity),
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    /// A wall at x = 10 seen by a sensor moving at 10 m/s along y over a
    /// 0.1 s sweep: each point fired at its own time and position.
    fn moving_sweep() -> (PointCloud, Vec<(i64, Se3)>) {
        let trajectory = vec![
            (0, Se3::IDENTITY),
            (
                100_000_000,
                Se3::new(DQuat::IDENTITY, DVec3::new(0.0, 1.0, 0.0)),
            ),
        ];
        let mut cloud = PointCloud {
            time_offset_ns: Some(Vec::new()),
            intensity: Some(Vec::new()),
            ..Default::default()
        };
        for k in 0..400 {
            let t = k as i64 * 250_000; // 0 .. 0.1 s
            let sensor_y = t as f64 * 1e-8;
            let world = DVec3::new(10.0, -2.0 + (k % 40) as f64 * 0.1, (k / 40) as f64 * 0.1);
            let local = world - DVec3::new(0.0, sensor_y, 0.0);
            cloud.points.push(local.as_vec3().to_array());
            cloud.time_offset_ns.as_mut().unwrap().push(t);
            cloud.intensity.as_mut().unwrap().push(k as f32);
        }
        (cloud, trajectory)
    }

    #[test]
    fn points_go_to_the_world_through_the_pose_at_their_own_time() {
        let (cloud, trajectory) = moving_sweep();
        let mut map = DenseMap::new(DenseMapParams {
            voxel_m: 0.01,
            ..Default::default()
        })
        .unwrap();
        map.add_sweep(&cloud, 0, &trajectory);
        let out = map.cloud(true);
        assert_eq!(out.len(), 400, "distinct 1 cm voxels, one point each");
        for p in &out.points {
            assert!((p[0] - 10.0).abs() < 1e-5, "on the wall: {p:?}");
            // Deskewed: back on the 10 cm lattice in y (a skewed point would be up to 1 m off).
            let y = p[1] as f64 + 2.0;
            assert!((y * 10.0 - (y * 10.0).round()).abs() < 1e-3, "{p:?}");
        }
        // Without time offsets every point takes the start pose: smeared.
        let mut skewed = cloud.clone();
        skewed.time_offset_ns = None;
        let mut map = DenseMap::new(DenseMapParams {
            voxel_m: 0.01,
            ..Default::default()
        })
        .unwrap();
        map.add_sweep(&skewed, 0, &trajectory);
        let off = map
            .cloud(false)
            .points
            .iter()
            .filter(|p| {
                let y = p[1] as f64 + 2.0;
                (y * 10.0 - (y * 10.0).round()).abs() > 1e-2
            })
            .count();
        assert!(off > 300, "{off} of 400 off the lattice when not deskewed");
    }

    #[test]
    fn voxels_keep_the_centroid_and_mean_intensity_in_key_order() {
        let cloud = PointCloud {
            points: vec![
                [5.01, 0.01, 0.0],
                [5.03, 0.03, 0.0],
                [-5.0, 0.0, 0.0],
                [f32::NAN, 0.0, 0.0],
                [0.2, 0.0, 0.0],
            ],
            intensity: Some(vec![10.0, 20.0, 7.0, 1.0, 1.0]),
            ..Default::default()
        };
        let mut map = DenseMap::new(Default::default()).unwrap();
        map.add_sweep(&cloud, 0, &[(0, Se3::IDENTITY)]);
        assert_eq!(map.points_in(), 3, "NaN and the 0.2 m return are dropped");
        let out = map.cloud(true);
        assert_eq!(out.len(), 2);
        assert_eq!(out.points[0], [-5.0, 0.0, 0.0], "key order: x = -5 first");
        assert!((out.points[1][0] - 5.02).abs() < 1e-6 && (out.points[1][1] - 0.02).abs() < 1e-6);
        assert_eq!(out.intensity.unwrap(), vec![7.0, 15.0]);
        assert!(DenseMap::new(DenseMapParams {
            voxel_m: 0.0,
            ..Default::default()
        })
        .is_err());
    }
}
