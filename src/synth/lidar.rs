//! A spinning 32-beam LiDAR modelled on the Velodyne VLP-32C: its vertical
//! angles, 10 Hz, 0.2° azimuth steps, per-point time and intensity, range
//! noise, a maximum range and dropouts. Each point is expressed in the LiDAR
//! frame at its own firing time (as drivers report raw sweeps), so a moving
//! rig produces the motion distortion that deskewing removes.

use glam::DVec3;

use super::rng::{hash3, normal, unit};
use super::scene::Scene;
use crate::io::pointcloud::PointCloud;

/// Elevation angles of the 32 beams, degrees (VLP-32C datasheet order sorted).
pub const VLP32C_ELEVATIONS_DEG: [f64; 32] = [
    -25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667, -3.333, -3.0,
    -2.667, -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0, 1.333,
    1.667, 2.333, 3.333, 4.667, 7.0, 10.333, 15.0,
];

#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct LidarModel {
    pub sweep_ns: i64,
    pub azimuth_steps: u32,
    pub range_sigma_m: f64,
    pub max_range_m: f64,
    pub min_range_m: f64,
    /// Probability that a return is lost, before the range-dependent part.
    pub dropout: f64,
}

impl Default for LidarModel {
    fn default() -> Self {
        LidarModel {
            sweep_ns: 100_000_000,
            azimuth_steps: 1800,
            range_sigma_m: 0.02,
            max_range_m: 100.0,
            min_range_m: 0.8,
            dropout: 0.01,
        }
    }
}

/// Simulate the sweep that starts at `start_ns` (ns from the log start),
/// along the scene's drive ([`Scene::rig_pose`]).
pub fn sweep(
    scene: &Scene,
    model: &LidarModel,
    seed: u64,
    scan_index: u64,
    start_ns: i64,
) -> PointCloud {
    use rayon::prelude::*;
    let steps = model.azimuth_steps as i64;
    // Firings are independent (each has its own hash), so the azimuth steps
    // run in parallel and are concatenated in order: the same cloud as a
    // sequential sweep, bit for bit.
    let firings: Vec<Vec<([f32; 3], f32, i64)>> = (0..steps)
        .into_par_iter()
        .map(|step| {
            let offset_ns = step * model.sweep_ns / steps;
            let pose = scene.rig_pose(start_ns + offset_ns);
            // Clockwise seen from above, starting behind the sensor.
            let azimuth = std::f64::consts::PI - std::f64::consts::TAU * step as f64 / steps as f64;
            let mut returns = Vec::with_capacity(VLP32C_ELEVATIONS_DEG.len());
            for (beam, el_deg) in VLP32C_ELEVATIONS_DEG.iter().enumerate() {
                let el = el_deg.to_radians();
                let dir_lidar =
                    DVec3::new(el.cos() * azimuth.cos(), el.cos() * azimuth.sin(), el.sin());
                let dir_world = pose.transform_vector(dir_lidar);
                let Some(hit) = scene.intersect(pose.translation, dir_world, model.max_range_m)
                else {
                    continue;
                };
                let h = hash3(seed, scan_index, (step as u64) << 8 | beam as u64);
                let range = hit.t;
                let lost = unit(h) < model.dropout + 0.04 * (range / model.max_range_m).powi(2);
                if lost || range < model.min_range_m {
                    continue;
                }
                let noisy = range + model.range_sigma_m * normal(h ^ 0x1234);
                let p = dir_lidar * noisy;
                let incidence = hit.normal.dot(-dir_world).abs();
                let intensity = (255.0 * scene.reflectivity(&hit) * (0.3 + 0.7 * incidence)
                    + 3.0 * normal(h ^ 0x99))
                .clamp(0.0, 255.0);
                returns.push((
                    [p.x as f32, p.y as f32, p.z as f32],
                    intensity as f32,
                    offset_ns,
                ));
            }
            returns
        })
        .collect();
    let all = firings.into_iter().flatten();
    let (mut points, mut intensity, mut time) = (Vec::new(), Vec::new(), Vec::new());
    for (p, i, t) in all {
        points.push(p);
        intensity.push(i);
        time.push(t);
    }
    PointCloud {
        points,
        intensity: Some(intensity),
        time_offset_ns: Some(time),
        ..Default::default()
    }
}
