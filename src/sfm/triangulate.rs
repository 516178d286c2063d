#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > t)` is meant: it also rejects NaN

//! Multi-view triangulation of bearing rays.
//!
//! A view is `(cam_from_world, bearing)`: the pose maps world points into
//! the camera (`X_cam = R X + t`) and the bearing is the observed direction
//! in the camera frame, anywhere on the sphere. The linear step works on
//! rays as lines (no sign), then the angular error is minimised; cheirality
//! (`bearing . X_cam > 0` in every view) is checked by
//! [`triangulate_checked`], which is what map building should call.

use glam::DVec3;

use super::ransac::{angle_between, levenberg_marquardt, Normal};
use crate::geometry::pose::Se3;
use crate::linalg::solve_well_conditioned;

/// Rays closer than this to parallel (smallest over largest eigenvalue of
/// the midpoint normal matrix, about `theta^2 / 4` for two rays `theta`
/// apart, i.e. `theta < ~2e-5` rad) leave the depth undetermined.
const MIN_CONDITION: f64 = 1e-10;

/// World point closest to all rays, refined on the angular error.
///
/// 1. Linear midpoint: minimise `sum |(I - d d^T)(X - C)|^2` over the rays
///    (centre `C = -R^T t`, direction `d = R^T b`); the solution is
///    independent of the ray's sign, so it also exists for inconsistent
///    (behind) observations.
/// 2. Up to 10 Levenberg-Marquardt steps on the tangent-plane residuals of
///    every view (the midpoint weighs far views too little: it minimises
///    metric, not angular, distances).
///
/// `None` for fewer than two views, non-finite input, or (nearly) parallel
/// rays (see `MIN_CONDITION`).
pub fn triangulate(views: &[(Se3, DVec3)]) -> Option<DVec3> {
    if views.len() < 2 {
        return None;
    }
    let mut a = [[0.0f64; 3]; 3];
    let mut rhs = DVec3::ZERO;
    for (pose, b) in views {
        let inv = pose.inverse();
        let d = inv.transform_vector(*b).normalize_or_zero();
        let c = inv.translation;
        if d == DVec3::ZERO || !d.is_finite() || !c.is_finite() {
            return None;
        }
        let dd = d.to_array();
        for i in 0..3 {
            for j in 0..3 {
                a[i][j] += if i == j { 1.0 } else { 0.0 } - dd[i] * dd[j];
            }
        }
        rhs += c - d * d.dot(c);
    }
    // A dropped direction is the depth along (nearly) parallel rays. The
    // largest eigenvalue is at least 4/3 (the trace is twice the number of
    // rays), so the solver's 1e-300 floor never applies.
    let solved = solve_well_conditioned(&a, &rhs.to_array(), MIN_CONDITION);
    if solved.dropped > 0 {
        return None;
    }
    let x = DVec3::from_array(solved.x);
    let bases: Vec<(DVec3, DVec3, DVec3)> = views
        .iter()
        .map(|(_, b)| {
            let u = b.normalize();
            let (e1, e2) = u.any_orthonormal_pair();
            (u, e1, e2)
        })
        .collect();
    let eval = |x: &DVec3| -> Option<Normal<3>> {
        let mut n = Normal {
            cost: 0.0,
            jtj: [[0.0; 3]; 3],
            jtr: [0.0; 3],
        };
        for ((pose, _), &(b, e1, e2)) in views.iter().zip(&bases) {
            let xc = pose.transform_point(*x);
            let len = xc.length();
            if !(len > 1e-300) {
                n.cost += 2.0;
                continue;
            }
            let xh = xc / len;
            let c = b.dot(xh);
            // sin^2 of the angle in front, 1 + cos^2 behind: continuous and
            // increasing in the angle, so steps never trade a point behind.
            n.cost += 1.0 - c * c.abs();
            if c <= 0.0 {
                continue;
            }
            let rt = pose.rotation.inverse();
            for e in [e1, e2] {
                let r = e.dot(xh);
                let g = rt * ((e - xh * xh.dot(e)) / len); // d r / d X_world
                let j = g.to_array();
                for u in 0..3 {
                    n.jtr[u] += j[u] * r;
                    for v in 0..3 {
                        n.jtj[u][v] += j[u] * j[v];
                    }
                }
            }
        }
        n.cost.is_finite().then_some(n)
    };
    let x = levenberg_marquardt(x, 10, eval, |x, d| *x + DVec3::from_array(*d));
    x.is_finite().then_some(x)
}

/// Largest angle (rad) subtended at `point` by any pair of `centres`; 0 for
/// fewer than two. The depth uncertainty of a triangulated point scales
/// with the angular noise divided by this angle.
pub fn max_triangulation_angle(centres: &[DVec3], point: DVec3) -> f64 {
    let rays: Vec<DVec3> = centres.iter().map(|&c| point - c).collect();
    let mut best = 0.0f64;
    for i in 0..rays.len() {
        for j in i + 1..rays.len() {
            best = best.max(angle_between(rays[i], rays[j]));
        }
    }
    best
}

/// Acceptance test of a triangulated point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriangulationCheck {
    /// Minimum of [`max_triangulation_angle`] (rad).
    pub min_angle_rad: f64,
    /// Maximum angular error in any view (rad).
    pub max_error_rad: f64,
}

impl Default for TriangulationCheck {
    /// `min_angle_rad` = 1.5 deg: at the 4 mrad feature noise of
    /// [`RansacParams`](super::ransac::RansacParams) the relative depth
    /// error is then at most ~15 %, good enough for bundle adjustment to
    /// take over; `max_error_rad` = 4e-3, the RANSAC inlier threshold.
    fn default() -> Self {
        TriangulationCheck {
            min_angle_rad: 1.5f64.to_radians(),
            max_error_rad: 4e-3,
        }
    }
}

/// [`triangulate`], accepted only if the rays subtend at least
/// `min_angle_rad` at the point, the point lies in front of every view
/// (`bearing . X_cam > 0`: a 360 deg camera sees in all directions, so this
/// is the only meaningful cheirality) and its angular error is at most
/// `max_error_rad` in every view.
pub fn triangulate_checked(views: &[(Se3, DVec3)], check: &TriangulationCheck) -> Option<DVec3> {
    let x = triangulate(views)?;
    let centres: Vec<DVec3> = views.iter().map(|(p, _)| p.inverse().translation).collect();
    if !(max_triangulation_angle(&centres, x) >= check.min_angle_rad) {
        return None;
    }
    for (pose, b) in views {
        let xc = pose.transform_point(x);
        if !(b.dot(xc) > 0.0) || !(angle_between(*b, xc) <= check.max_error_rad) {
            return None;
        }
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sfm::test_support::{noisy, unit_vec};
    use crate::synth::rng::{hash3, unit};
    use glam::DQuat;

    /// Three cam_from_world poses, any orientation, centres within ~1 m of
    /// the origin.
    fn poses(seed: u64) -> Vec<Se3> {
        (0..3u64)
            .map(|k| {
                let q = DQuat::from_axis_angle(
                    unit_vec(seed, 500 + k),
                    std::f64::consts::PI * unit(hash3(seed, 600 + k, 0)),
                );
                let centre = unit_vec(seed, 700 + k) * 0.6;
                Se3::new(q, -(q * centre))
            })
            .collect()
    }

    fn observe(poses: &[Se3], x: DVec3, sigma: f64, seed: u64, i: u64) -> Vec<(Se3, DVec3)> {
        poses
            .iter()
            .enumerate()
            .map(|(k, p)| (*p, noisy(p.transform_point(x), sigma, seed + k as u64, i)))
            .collect()
    }

    #[test]
    fn exact_rays_give_the_point() {
        let ps = poses(1);
        for i in 0..200u64 {
            let x = unit_vec(2, i) * (2.0 + 8.0 * unit(hash3(2, i, 9)));
            let got = triangulate(&observe(&ps, x, 0.0, 3, i)).unwrap();
            assert!((got - x).length() < 1e-9 * x.length(), "{i}: {got} vs {x}");
        }
    }

    #[test]
    fn noisy_rays_give_a_small_relative_error() {
        let ps = poses(4);
        let check = TriangulationCheck::default();
        let (mut accepted, mut sum) = (0usize, 0.0);
        for i in 0..300u64 {
            let x = unit_vec(5, i) * (2.0 + 8.0 * unit(hash3(5, i, 9)));
            let Some(got) = triangulate_checked(&observe(&ps, x, 5e-4, 6, i), &check) else {
                continue;
            };
            let rel = (got - x).length() / x.length();
            assert!(rel < 0.05, "{i}: relative error {rel}");
            accepted += 1;
            sum += rel;
        }
        assert!(accepted > 250, "only {accepted} accepted");
        assert!(
            sum / (accepted as f64) < 0.01,
            "mean relative error {}",
            sum / accepted as f64
        );
    }

    #[test]
    fn tiny_angles_behind_and_parallel_rays_are_rejected() {
        let ps = poses(7);
        let check = TriangulationCheck::default();
        // 10 km away: the rays are ~1e-4 rad apart.
        let far = unit_vec(8, 0) * 1e4;
        let views = observe(&ps, far, 0.0, 1, 0);
        assert!(triangulate(&views).is_some());
        assert!(triangulate_checked(&views, &check).is_none());
        // One bearing reversed: the lines still meet at the point, but it is
        // behind that camera.
        let x = unit_vec(8, 1) * 5.0;
        let mut views = observe(&ps, x, 0.0, 1, 1);
        assert!(triangulate_checked(&views, &check).is_some());
        views[1].1 = -views[1].1;
        let lines = triangulate(&views).unwrap();
        assert!((lines - x).length() < 1e-6);
        assert!(triangulate_checked(&views, &check).is_none());
        // Too few views, identical rays, a bad observation.
        assert!(triangulate(&views[..1]).is_none());
        let same = (ps[0], DVec3::new(0.0, 0.0, -1.0));
        assert!(triangulate(&[same, same]).is_none());
        let mut views = observe(&ps, x, 0.0, 1, 1);
        let (e1, _) = views[2].1.any_orthonormal_pair();
        views[2].1 = (views[2].1 + e1 * 0.05).normalize();
        assert!(triangulate(&views).is_some());
        assert!(triangulate_checked(&views, &check).is_none());
    }

    #[test]
    fn triangulation_angle_over_pairs() {
        let c = [DVec3::new(-1.0, 0.0, 0.0), DVec3::new(1.0, 0.0, 0.0)];
        let p = DVec3::new(0.0, 1.0, 0.0);
        assert!((max_triangulation_angle(&c, p) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let c3 = [c[0], c[1], DVec3::new(0.0, 0.0, 0.0)];
        let p2 = DVec3::new(0.0, 1.0, 0.0) * 3f64.sqrt();
        // Pair (c0, c1): 60 deg; pairs with c2: 30 deg.
        assert!((max_triangulation_angle(&c3, p2) - std::f64::consts::FRAC_PI_3).abs() < 1e-12);
        assert_eq!(max_triangulation_angle(&c[..1], p), 0.0);
    }
}
