//! A point cloud of a street corner for registration tests and benchmarks:
//! ground, two facades at right angles, a row of boxes of different sizes
//! and a slanted roof, sampled uniformly by area. It is non-degenerate in
//! every direction and has the repetitive structure (boxes alike, long flat
//! walls) that makes real streets hard for feature matching, and two
//! samplings of it (two seeds) are as independent as two scans.

use glam::DVec3;

use super::rng::{hash3, unit};

/// `width` × `depth` metres of ground (x, y), a facade along y = depth and
/// one along x = 0, both `width / 3` high; about `per_m2` points per m².
pub fn street_corner(seed: u64, width: f64, depth: f64, per_m2: f64) -> Vec<DVec3> {
    let height = width / 3.0;
    let r = |part: u64, j: u64, k: u64| unit(hash3(seed, part * 1_000_000 + j, k));
    let count = |area: f64| (area * per_m2).round() as u64;
    let mut p = Vec::new();
    for j in 0..count(width * depth) {
        p.push(DVec3::new(r(0, j, 0) * width, r(0, j, 1) * depth, 0.0));
    }
    for j in 0..count(width * height) {
        p.push(DVec3::new(r(1, j, 0) * width, depth, r(1, j, 1) * height));
    }
    for j in 0..count(depth * height) {
        p.push(DVec3::new(0.0, r(2, j, 0) * depth, r(2, j, 1) * height));
    }
    // Boxes every 3.2 m along x, in three rows, each a little larger.
    let boxes = ((width - 4.0) / 3.2).max(0.0) as u64;
    for b in 0..boxes {
        let (x0, y0) = (3.0 + 3.2 * b as f64, 2.0 + (b % 3) as f64 * depth / 5.0);
        let (w, h) = (0.6 + 0.3 * (b % 5) as f64, 0.8 + 0.4 * (b % 2) as f64);
        for j in 0..count(w * w + 2.0 * w * h).max(30) {
            let (u, v) = (r(3 + b, j, 0), r(3 + b, j, 1));
            p.push(match j % 3 {
                0 => DVec3::new(x0 + u * w, y0 + v * w, h),
                1 => DVec3::new(x0 + u * w, y0, v * h),
                _ => DVec3::new(x0, y0 + u * w, v * h),
            });
        }
    }
    // A roof slanting up along x over the far corner.
    let (rw, rd) = (0.3 * width, depth / 3.0);
    for j in 0..count(rw * rd) {
        let (u, v) = (r(999, j, 0), r(999, j, 1));
        p.push(DVec3::new(
            width - rw + u * rw,
            depth / 2.0 + v * rd,
            height / 2.0 + 0.5 * u,
        ));
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn density_and_extent_follow_the_parameters() {
        let a = street_corner(1, 20.0, 12.0, 40.0);
        let b = street_corner(2, 20.0, 12.0, 40.0);
        assert_eq!(a.len(), b.len());
        assert_ne!(a[0], b[0]);
        // Ground 240 m², facades 133 + 80 m², plus boxes and roof.
        assert!(a.len() > 18_000 && a.len() < 21_000, "{}", a.len());
        assert!(a
            .iter()
            .all(|p| p.x >= 0.0 && p.x <= 20.0 && p.y >= 0.0 && p.y <= 12.0));
        assert!(a.iter().any(|p| p.z > 6.0));
    }
}
