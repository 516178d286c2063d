//! Which SfM points registration may use.
//!
//! A sparse SfM point's depth is only as good as the angle between the rays
//! that triangulated it: on the demo's 512-pixel faces a 0.4 px
//! reprojection error at 10 m is a few centimetres across the ray but, at
//! a 2° triangulation angle, decimetres along it. Registering such points
//! onto a LiDAR map measures their noise, not the alignment (the fitness
//! of all points at 0.1 m is about 0.3 whatever the transform). So only
//! points seen from at least `min_views` distinct keyframe centres with a
//! triangulation angle of at least `min_triangulation_deg` are used, and,
//! once the similarity has placed them, only those with a LiDAR point
//! within `overlap_m` (the camera sees facades above the LiDAR's vertical
//! field and beyond its range, where no map exists to register against).

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::io::colmap::Model;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SourceParams {
    pub min_views: usize,
    pub min_triangulation_deg: f64,
    /// After the similarity, points farther than this from the LiDAR map
    /// are outside its coverage (m).
    pub overlap_m: f64,
}

impl Default for SourceParams {
    fn default() -> Self {
        SourceParams {
            min_views: 2,
            // Measured on the demo log: at 5° the median distance to the
            // map halves against all points (0.07 m vs 0.12 m) and half
            // the points remain.
            min_triangulation_deg: 5.0,
            overlap_m: 1.0,
        }
    }
}

/// One SfM point with how well it is triangulated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriangulatedPoint {
    pub xyz: DVec3,
    pub rgb: [u8; 3],
    /// Distinct camera centres in its track (the six faces of a keyframe share one).
    pub views: usize,
    /// The largest angle between two of its viewing rays, degrees.
    pub triangulation_deg: f64,
}

/// Every point of `model` with its view count and triangulation angle, in
/// the model's point order.
pub fn triangulated_points(model: &Model) -> Vec<TriangulatedPoint> {
    let centres: std::collections::BTreeMap<u32, DVec3> = model
        .images
        .iter()
        .map(|(&id, im)| (id, im.cam_from_world.inverse().translation))
        .collect();
    model
        .points
        .values()
        .map(|p| {
            let mut seen: Vec<DVec3> = Vec::new();
            for (image, _) in &p.track {
                let Some(&c) = centres.get(image) else {
                    continue;
                };
                // Faces of one keyframe share a centre up to rounding.
                if !seen
                    .iter()
                    .any(|s| (*s - c).length() < 1e-9 * (1.0 + c.length()))
                {
                    seen.push(c);
                }
            }
            let rays: Vec<DVec3> = seen
                .iter()
                .filter_map(|c| (*c - p.xyz).try_normalize())
                .collect();
            let mut best_cos: f64 = 1.0;
            for (i, a) in rays.iter().enumerate() {
                for b in &rays[i + 1..] {
                    best_cos = best_cos.min(a.dot(*b));
                }
            }
            TriangulatedPoint {
                xyz: p.xyz,
                rgb: p.rgb,
                views: seen.len(),
                triangulation_deg: best_cos.clamp(-1.0, 1.0).acos().to_degrees(),
            }
        })
        .collect()
}

/// Whether a point is well enough triangulated to register.
pub fn well_triangulated(p: &TriangulatedPoint, params: &SourceParams) -> bool {
    p.views >= params.min_views && p.triangulation_deg >= params.min_triangulation_deg
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose::Se3;
    use crate::io::colmap::{Image, Point3D};

    fn image(id: u32, centre: DVec3) -> Image {
        Image {
            id,
            camera_id: 1,
            name: format!("{id}.png"),
            cam_from_world: Se3::new(glam::DQuat::IDENTITY, centre).inverse(),
            points2d: vec![],
        }
    }

    #[test]
    fn angle_and_views_count_distinct_centres() {
        let mut model = Model::default();
        // Two faces of one keyframe at the origin, one keyframe 2 m to the side.
        model.images.insert(1, image(1, DVec3::ZERO));
        model.images.insert(2, image(2, DVec3::ZERO));
        model.images.insert(3, image(3, DVec3::new(2.0, 0.0, 0.0)));
        model.points.insert(
            7,
            Point3D {
                id: 7,
                xyz: DVec3::new(0.0, 0.0, 10.0),
                rgb: [1, 2, 3],
                error: 0.1,
                track: vec![(1, 0), (2, 0), (3, 0)],
            },
        );
        model.points.insert(
            8,
            Point3D {
                id: 8,
                xyz: DVec3::new(0.0, 0.0, 10.0),
                rgb: [1, 2, 3],
                error: 0.1,
                track: vec![(1, 0), (2, 0)],
            },
        );
        let t = triangulated_points(&model);
        assert_eq!(t[0].views, 2);
        let want = (2.0f64 / 10.0).atan().to_degrees();
        assert!((t[0].triangulation_deg - want).abs() < 1e-9, "{t:?}");
        assert!(well_triangulated(&t[0], &SourceParams::default()));
        // Seen from one centre only: no angle, not used.
        assert_eq!((t[1].views, t[1].triangulation_deg), (1, 0.0));
        assert!(!well_triangulated(&t[1], &SourceParams::default()));
    }
}
