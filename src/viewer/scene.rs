//! `/api/scene.json`: what the page shows, derived from the files the
//! viewer serves. Everything is in the splat's frame, which for a run is
//! the exported COLMAP model's (the frame `fuse` writes and `train` keeps):
//! cameras as COLMAP poses inverted to `world_from_cam`, the LiDAR
//! trajectory moved from the LiDAR world by `S_world_sfm⁻¹`.

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::geometry::pose::Se3;
use crate::geometry::similarity::Sim3;
use crate::io::colmap::{self, CameraModel};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// What is shown, in words (the path, the variant, the iteration).
    pub title: String,
    /// The trained splat; None when its file is not a 3DGS splat.
    pub splat: Option<SplatLayer>,
    /// Why the model is not shown: a readable file that is not a 3DGS
    /// splat, named with the problem. The page says so (in words, not a
    /// blank canvas) and loads no model; the other layers still show.
    pub error: Option<String>,
    /// Init clouds (3DGS PLY), drawn as points when switched on.
    pub init_clouds: Vec<CloudLayer>,
    /// Registered images, sorted by name; the page starts at the first.
    pub cameras: Vec<CameraView>,
    /// Depth of a drawn frustum, in model units.
    pub frustum_depth: f64,
    pub trajectory: Option<TrajectoryLayer>,
    pub bounds: Bounds,
    /// The scene's up direction in the model frame (unit).
    pub up: [f64; 3],
    /// Layers that could not be shown, and why.
    pub notes: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplatLayer {
    pub url: String,
    pub count: usize,
    pub sh_degree: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CloudLayer {
    pub label: String,
    pub url: String,
    pub count: usize,
}

/// A pinhole camera: pose `world_from_cam` (OpenCV axes: x right, y
/// down, z forward) and intrinsics in pixels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraView {
    pub name: String,
    pub position: [f64; 3],
    pub rotation_xyzw: [f64; 4],
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u64,
    pub height: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryLayer {
    pub label: String,
    pub points: Vec<[f64; 3]>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Bounds {
    pub center: [f64; 3],
    /// Half the diagonal of the box (never below [`MIN_RADIUS`]).
    pub radius: f64,
}

/// A splat of one point (or none) still gets a camera distance.
pub const MIN_RADIUS: f64 = 1e-3;
/// Fraction of Gaussians cut from each end of each axis for the bounds: a
/// trained splat has far floaters that would otherwise set the framing.
pub const BOUNDS_TRIM: f64 = 0.02;
/// Frustum depth as a fraction of the bounds radius.
pub const FRUSTUM_FRACTION: f64 = 0.04;

/// The box of the means, each axis trimmed by [`BOUNDS_TRIM`] at both ends
/// (nearest rank, so a handful of points keeps its extremes).
pub fn bounds(means: &[[f32; 3]]) -> Bounds {
    if means.is_empty() {
        return Bounds {
            center: [0.0; 3],
            radius: MIN_RADIUS,
        };
    }
    let n = means.len();
    let lo_rank = (BOUNDS_TRIM * (n - 1) as f64).floor() as usize;
    let hi_rank = ((1.0 - BOUNDS_TRIM) * (n - 1) as f64).ceil() as usize;
    let mut lo = [0.0; 3];
    let mut hi = [0.0; 3];
    let mut axis: Vec<f32> = Vec::with_capacity(n);
    for a in 0..3 {
        axis.clear();
        axis.extend(means.iter().map(|m| m[a]).filter(|v| v.is_finite()));
        if axis.is_empty() {
            continue;
        }
        axis.sort_by(f32::total_cmp);
        let last = axis.len() - 1;
        lo[a] = axis[lo_rank.min(last)] as f64;
        hi[a] = axis[hi_rank.min(last)] as f64;
    }
    let (lo, hi) = (DVec3::from_array(lo), DVec3::from_array(hi));
    Bounds {
        center: ((lo + hi) / 2.0).to_array(),
        radius: ((hi - lo).length() / 2.0).max(MIN_RADIUS),
    }
}

/// The registered images of a COLMAP model as cameras, sorted by name.
pub fn camera_views(model: &colmap::Model) -> Vec<CameraView> {
    let mut views: Vec<CameraView> = model
        .images
        .values()
        .filter_map(|im| {
            let cam = model.cameras.get(&im.camera_id)?;
            let p = &cam.params;
            let (fx, fy, cx, cy) = match cam.model {
                CameraModel::SimplePinhole => (p[0], p[0], p[1], p[2]),
                CameraModel::Pinhole => (p[0], p[1], p[2], p[3]),
            };
            let world_from_cam = im.cam_from_world.inverse();
            let q = world_from_cam.rotation;
            Some(CameraView {
                name: im.name.clone(),
                position: world_from_cam.translation.to_array(),
                rotation_xyzw: [q.x, q.y, q.z, q.w],
                fx,
                fy,
                cx,
                cy,
                width: cam.width,
                height: cam.height,
            })
        })
        .collect();
    views.sort_by(|a, b| a.name.cmp(&b.name));
    views
}

/// The mean of the cameras' up directions (their -y), or the model's -y
/// when there are none or they disagree too much to have a mean.
pub fn scene_up(cameras: &[CameraView]) -> [f64; 3] {
    let sum: DVec3 = cameras
        .iter()
        .map(|c| {
            let [x, y, z, w] = c.rotation_xyzw;
            glam::DQuat::from_xyzw(x, y, z, w) * DVec3::NEG_Y
        })
        .sum();
    if sum.length() > 0.1 * cameras.len() as f64 && sum.is_finite() {
        sum.normalize().to_array()
    } else {
        [0.0, -1.0, 0.0]
    }
}

/// The LiDAR positions of `poses` (`T_world_lidar`) in the model frame.
pub fn trajectory_in_model(poses: &[(i64, Se3)], world_from_sfm: &Sim3) -> Vec<[f64; 3]> {
    let sfm_from_world = world_from_sfm.inverse();
    poses
        .iter()
        .map(|(_, p)| sfm_from_world.transform_point(p.translation).to_array())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    #[test]
    fn bounds_keep_a_few_points_and_trim_floaters() {
        let b = bounds(&[[-1.0, 0.0, 2.0], [1.0, 2.0, 2.0]]);
        assert_eq!(b.center, [0.0, 1.0, 2.0]);
        assert!((b.radius - 2f64.sqrt()).abs() < 1e-9);
        // 1000 points in the unit cube and one floater far away: the
        // floater does not move the box.
        let mut m: Vec<[f32; 3]> = (0..1000)
            .map(|i| {
                let t = i as f32 / 999.0;
                [t, t, t]
            })
            .collect();
        m.push([1e4, 1e4, 1e4]);
        let b = bounds(&m);
        assert!(b.radius < 1.0, "{b:?}");
        assert_eq!(bounds(&[]).radius, MIN_RADIUS);
        assert_eq!(bounds(&[[3.0, 3.0, 3.0]]).radius, MIN_RADIUS);
    }

    #[test]
    fn cameras_are_world_from_cam_and_sorted() {
        let mut model = colmap::Model::default();
        model.cameras.insert(
            1,
            colmap::Camera {
                id: 1,
                model: CameraModel::Pinhole,
                width: 64,
                height: 48,
                params: vec![50.0, 51.0, 32.0, 24.0],
            },
        );
        // cam_from_world: a quarter turn about y, then a shift.
        let r = DQuat::from_rotation_y(std::f64::consts::FRAC_PI_2);
        let cam_from_world = Se3::new(r, DVec3::new(1.0, 2.0, 3.0));
        for (id, name) in [(7, "b.png"), (3, "a.png")] {
            model.images.insert(
                id,
                colmap::Image {
                    id,
                    camera_id: 1,
                    name: name.into(),
                    cam_from_world,
                    points2d: vec![],
                },
            );
        }
        let v = camera_views(&model);
        assert_eq!(v.len(), 2);
        assert_eq!(v[0].name, "a.png");
        // The centre maps to the camera origin.
        let c = DVec3::from_array(v[0].position);
        assert!(cam_from_world.transform_point(c).length() < 1e-12);
        assert_eq!(
            (v[0].fx, v[0].fy, v[0].cx, v[0].cy),
            (50.0, 51.0, 32.0, 24.0)
        );
        // Up: the camera's -y in the world is still -y (a turn about y).
        let up = scene_up(&v);
        assert!(
            (DVec3::from_array(up) - DVec3::NEG_Y).length() < 1e-9,
            "{up:?}"
        );
        assert_eq!(scene_up(&[]), [0.0, -1.0, 0.0]);
    }

    #[test]
    fn trajectory_goes_into_the_model_frame() {
        let s = Sim3 {
            scale: 2.0,
            rotation: DQuat::from_rotation_z(0.3),
            translation: DVec3::new(5.0, -1.0, 0.5),
        };
        let p_sfm = DVec3::new(0.25, -0.5, 1.0);
        let pose = Se3::new(DQuat::IDENTITY, s.transform_point(p_sfm));
        let t = trajectory_in_model(&[(0, pose)], &s);
        assert!((DVec3::from_array(t[0]) - p_sfm).length() < 1e-12);
    }
}
