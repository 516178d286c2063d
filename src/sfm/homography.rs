//! Planar homographies: the 4-point direct linear solution and a seeded
//! RANSAC over matched pixel pairs. Keyframe selection measures frame
//! overlap with it (the share of matches a single homography explains).

use glam::{DMat3, DVec2, DVec3};

use crate::linalg::solve_gauss_jordan;
use crate::synth::rng::{hash3, unit};

/// H with h33 = 1 mapping the four `src` points onto `dst`, if they are in
/// general position.
pub fn from_four(src: &[DVec2; 4], dst: &[DVec2; 4]) -> Option<DMat3> {
    // Unknowns h11 h12 h13 h21 h22 h23 h31 h32; two equations per pair.
    let mut a = [[0.0f64; 8]; 8];
    let mut b = [0.0f64; 8];
    for k in 0..4 {
        let (x, y, u, v) = (src[k].x, src[k].y, dst[k].x, dst[k].y);
        a[2 * k] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y];
        a[2 * k + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y];
        (b[2 * k], b[2 * k + 1]) = (u, v);
    }
    // An absolute pivot floor suits pixel coordinates (entries of 1 to about
    // 1e6): a pivot below 1e-12 is a degenerate sample, such as three
    // collinear points, not a small scale.
    let h = solve_gauss_jordan(a, b, 1e-12)?;
    Some(DMat3::from_cols(
        DVec3::new(h[0], h[3], h[6]),
        DVec3::new(h[1], h[4], h[7]),
        DVec3::new(h[2], h[5], 1.0),
    ))
}

pub fn apply(h: &DMat3, p: DVec2) -> Option<DVec2> {
    let q = *h * p.extend(1.0);
    (q.z.abs() > 1e-12).then(|| q.truncate() / q.z)
}

#[derive(Debug, Clone)]
pub struct RansacResult {
    pub h: DMat3,
    pub inliers: Vec<bool>,
    pub count: usize,
}

/// RANSAC over `pairs` (src, dst) with reprojection threshold `tol` pixels.
/// Deterministic: sample k of iteration i is drawn from hash(seed, i, k).
pub fn ransac(
    pairs: &[(DVec2, DVec2)],
    tol: f64,
    iterations: usize,
    seed: u64,
) -> Option<RansacResult> {
    if pairs.len() < 4 {
        return None;
    }
    let n = pairs.len();
    let score = |h: &DMat3| -> (usize, Vec<bool>) {
        let inl: Vec<bool> = pairs
            .iter()
            .map(|&(s, d)| apply(h, s).is_some_and(|p| (p - d).length() <= tol))
            .collect();
        (inl.iter().filter(|&&b| b).count(), inl)
    };
    let mut best: Option<RansacResult> = None;
    for it in 0..iterations {
        let idx: [usize; 4] = std::array::from_fn(|k| {
            (unit(hash3(seed, it as u64, k as u64)) * n as f64) as usize % n
        });
        if (0..4).any(|a| (a + 1..4).any(|b| idx[a] == idx[b])) {
            continue;
        }
        let src = idx.map(|i| pairs[i].0);
        let dst = idx.map(|i| pairs[i].1);
        let Some(h) = from_four(&src, &dst) else {
            continue;
        };
        let (count, inliers) = score(&h);
        if best.as_ref().is_none_or(|b| count > b.count) {
            best = Some(RansacResult { h, inliers, count });
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_known_homography_among_outliers() {
        let truth = DMat3::from_cols(
            DVec3::new(1.02, 0.01, 1e-4),
            DVec3::new(-0.03, 0.98, -5e-5),
            DVec3::new(12.0, -7.0, 1.0),
        );
        let mut pairs = Vec::new();
        for i in 0..200 {
            let p = DVec2::new((i * 37 % 640) as f64, (i * 91 % 480) as f64);
            let mut q = apply(&truth, p).unwrap();
            if i % 4 == 0 {
                q += DVec2::new(40.0 + i as f64, -30.0); // outlier
            }
            pairs.push((p, q));
        }
        let r = ransac(&pairs, 1.0, 300, 5).unwrap();
        assert_eq!(r.count, 150);
        for (k, &(p, _)) in pairs
            .iter()
            .enumerate()
            .filter(|(k, _)| k % 4 != 0)
            .take(10)
        {
            assert!(
                (apply(&r.h, p).unwrap() - apply(&truth, p).unwrap()).length() < 1e-6,
                "pair {k}"
            );
        }
        assert!(ransac(&pairs[..3], 1.0, 10, 1).is_none());
    }
}
