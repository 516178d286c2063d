#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > t)` is meant: it also rejects NaN

//! Absolute pose from bearing / world-point correspondences: a P3P minimal
//! solver, seeded RANSAC over it, and a non-linear refinement.
//!
//! Poses are `cam_from_world` (`X_cam = R X_world + t`). Bearings are unit
//! vectors in the camera (or rig) frame and may point anywhere on the
//! sphere; a point is "in front" when `bearing . X_cam > 0`.
//!
//! The P3P solver follows Grunert's formulation: unknown depths `s_i` along
//! the bearings must reproduce the three world distances,
//! `s_i^2 + s_j^2 - 2 s_i s_j cos(theta_ij) = d_ij^2`. Only the cosines of the
//! angles between bearings enter, never a projection onto an image plane, so
//! it is indifferent to where on the sphere the bearings lie. With
//! `s2 = u s1`, `s3 = v s1` two conics in `(u, v)` remain; both have the
//! same `u^2` coefficient, so their difference is linear in `u`, and
//! substituting back leaves a quartic in `v`. Its real roots are found by
//! bracketing between the critical points (no closed-form quartic, which
//! loses accuracy near double roots), the depths are polished by Newton on
//! the three distance equations, and the pose follows from aligning the
//! three camera-frame points with the world points (Kabsch).

use glam::{DMat3, DQuat, DVec3};

use super::ransac::{angle_between, levenberg_marquardt, ransac, Normal, RansacParams};
use crate::geometry::pose::Se3;
use crate::linalg::rotation_from_correlation;

/// Up to four `cam_from_world` poses mapping each `points[i]` onto the ray
/// of `bearings[i]` with positive depth. Empty for degenerate input
/// (collinear or coincident points, parallel bearings).
pub fn solve(bearings: &[DVec3; 3], points: &[DVec3; 3]) -> Vec<Se3> {
    let f = bearings.map(|b| b.normalize_or_zero());
    if f.iter().chain(points).any(|v| !v.is_finite()) || f.contains(&DVec3::ZERO) {
        return vec![];
    }
    let (c12, c13, c23) = (f[0].dot(f[1]), f[0].dot(f[2]), f[1].dot(f[2]));
    let d12 = points[0].distance_squared(points[1]);
    let d13 = points[0].distance_squared(points[2]);
    let d23 = points[1].distance_squared(points[2]);
    let scale = d12.max(d13).max(d23);
    if !(scale > 0.0) || d12.min(d13).min(d23) <= 1e-20 * scale {
        return vec![];
    }
    // Work with distances scaled to O(1); depths scale back by sqrt(scale).
    let (d12, d13, d23) = (d12 / scale, d13 / scale, d23 / scale);
    let k = d13;
    // Conic A: k u^2 + p1 u + p0(v) = 0; conic B: k u^2 + q1(v) u + q0(v) = 0.
    let p1 = -2.0 * k * c12;
    let p0 = [k - d12, 2.0 * d12 * c13, -d12];
    let q1 = [0.0, -2.0 * k * c23];
    let q0 = [-d23, 2.0 * d23 * c13, k - d23];
    // A - B: (p1 - q1) u = q0 - p0, i.e. u = num(v) / den(v).
    let den = [p1 - q1[0], -q1[1]];
    let num = [q0[0] - p0[0], q0[1] - p0[1], q0[2] - p0[2]];
    // k num^2 + p1 num den + p0 den^2 = 0 (A multiplied by den^2).
    let quartic = poly_add(
        &poly_add(
            &poly_scale(&poly_mul(&num, &num), k),
            &poly_scale(&poly_mul(&num, &den), p1),
        ),
        &poly_mul(&p0, &poly_mul(&den, &den)),
    );
    let conic_b =
        |u: f64, v: f64| k * u * u + (q1[0] + q1[1] * v) * u + q0[0] + q0[1] * v + q0[2] * v * v;

    let mut out: Vec<Se3> = Vec::new();
    for v in real_roots(&quartic) {
        if v <= 0.0 {
            continue; // third point behind the camera
        }
        let d = den[0] + den[1] * v;
        let n = num[0] + num[1] * v + num[2] * v * v;
        let us: Vec<f64> = if d.abs() > 1e-10 * (n.abs() + 1.0) {
            vec![n / d]
        } else {
            // The conics' difference vanishes: take the roots of A that lie on B.
            let c = p0[0] + p0[1] * v + p0[2] * v * v;
            real_roots(&[c, p1, k])
                .into_iter()
                .filter(|&u| conic_b(u, v).abs() < 1e-8)
                .collect()
        };
        for u in us {
            if u <= 0.0 {
                continue;
            }
            let denom = 1.0 + v * v - 2.0 * v * c13; // |f1 - v f3|^2
            if denom <= 1e-300 {
                continue;
            }
            let s1 = (d13 / denom).sqrt();
            let depths = polish([s1, u * s1, v * s1], [c12, c13, c23], [d12, d13, d23]);
            if depths.iter().any(|&s| !(s > 0.0)) {
                continue;
            }
            let y = [0, 1, 2].map(|i| f[i] * depths[i] * scale.sqrt());
            let pose = align(&y, points);
            let dup = out.iter().any(|p| {
                p.rotation.dot(pose.rotation).abs() > 1.0 - 1e-15
                    && p.translation.distance(pose.translation)
                        <= 1e-9 * (1.0 + pose.translation.length())
            });
            if !dup && pose.rotation.is_finite() && pose.translation.is_finite() {
                out.push(pose);
            }
        }
    }
    out
}

/// Newton on Grunert's three distance equations, from a root of the
/// quartic; each step is kept only if it lowers the residual.
fn polish(mut s: [f64; 3], c: [f64; 3], d: [f64; 3]) -> [f64; 3] {
    let [c12, c13, c23] = c;
    let res = |s: &[f64; 3]| {
        DVec3::new(
            s[0] * s[0] + s[1] * s[1] - 2.0 * s[0] * s[1] * c12 - d[0],
            s[0] * s[0] + s[2] * s[2] - 2.0 * s[0] * s[2] * c13 - d[1],
            s[1] * s[1] + s[2] * s[2] - 2.0 * s[1] * s[2] * c23 - d[2],
        )
    };
    let mut r = res(&s);
    for _ in 0..8 {
        if r.length() < 1e-15 {
            break;
        }
        // Rows of the Jacobian, as the columns of its transpose.
        let jt = DMat3::from_cols(
            DVec3::new(2.0 * (s[0] - s[1] * c12), 2.0 * (s[1] - s[0] * c12), 0.0),
            DVec3::new(2.0 * (s[0] - s[2] * c13), 0.0, 2.0 * (s[2] - s[0] * c13)),
            DVec3::new(0.0, 2.0 * (s[1] - s[2] * c23), 2.0 * (s[2] - s[1] * c23)),
        );
        let j = jt.transpose();
        if j.determinant().abs() < 1e-14 {
            break;
        }
        let step = j.inverse() * (-r);
        let next = [s[0] + step.x, s[1] + step.y, s[2] + step.z];
        let rn = res(&next);
        if !(rn.length() < r.length()) {
            break;
        }
        s = next;
        r = rn;
    }
    s
}

/// `cam_from_world` mapping the world points onto the camera points
/// (Kabsch on the centred triangles: exact for consistent distances).
fn align(cam: &[DVec3; 3], world: &[DVec3; 3]) -> Se3 {
    let cc = (cam[0] + cam[1] + cam[2]) / 3.0;
    let cw = (world[0] + world[1] + world[2]) / 3.0;
    let mut m = DMat3::ZERO;
    for i in 0..3 {
        let (y, p) = (cam[i] - cc, world[i] - cw);
        m += DMat3::from_cols(y * p.x, y * p.y, y * p.z);
    }
    let r = rotation_from_correlation(&m);
    Se3::from_mat3(r, cc - r * cw)
}

// Polynomials as coefficient slices, lowest degree first.

fn poly_mul(a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; a.len() + b.len() - 1];
    for (i, x) in a.iter().enumerate() {
        for (j, y) in b.iter().enumerate() {
            out[i + j] += x * y;
        }
    }
    out
}

fn poly_add(a: &[f64], b: &[f64]) -> Vec<f64> {
    (0..a.len().max(b.len()))
        .map(|i| a.get(i).unwrap_or(&0.0) + b.get(i).unwrap_or(&0.0))
        .collect()
}

fn poly_scale(a: &[f64], s: f64) -> Vec<f64> {
    a.iter().map(|x| x * s).collect()
}

fn poly_eval(c: &[f64], x: f64) -> f64 {
    c.iter().rev().fold(0.0, |acc, &k| acc * x + k)
}

/// Real roots, ascending, of `sum c[i] x^i`. Coefficients of the top
/// degrees that are negligible (<= 1e-14 of the largest) are dropped. For
/// degree >= 3 the real line is cut at the roots of the derivative into
/// monotone pieces; each piece with a sign change holds exactly one root,
/// found by safeguarded Newton. A critical point where the polynomial is
/// zero up to rounding is reported as a (double) root.
pub(crate) fn real_roots(c: &[f64]) -> Vec<f64> {
    let scale = c.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    if !(scale > 0.0) || c.iter().any(|x| !x.is_finite()) {
        return vec![];
    }
    let mut deg = c.len() - 1;
    while deg > 0 && c[deg].abs() <= 1e-14 * scale {
        deg -= 1;
    }
    let c = &c[..=deg];
    match deg {
        0 => vec![],
        1 => vec![-c[0] / c[1]],
        2 => {
            let (a, b, k) = (c[2], c[1], c[0]);
            let disc = b * b - 4.0 * a * k;
            if disc < 0.0 {
                if disc > -1e-14 * (b * b + (4.0 * a * k).abs()) {
                    return vec![-b / (2.0 * a)];
                }
                return vec![];
            }
            let q = -0.5 * (b + b.signum() * disc.sqrt());
            let q = if b == 0.0 { -0.5 * disc.sqrt() } else { q };
            let mut r = vec![q / a];
            if q != 0.0 {
                r.push(k / q);
            }
            r.sort_by(f64::total_cmp);
            r
        }
        _ => {
            let deriv: Vec<f64> = (1..=deg).map(|i| i as f64 * c[i]).collect();
            let bound = 1.0
                + c[..deg]
                    .iter()
                    .map(|x| (x / c[deg]).abs())
                    .fold(0.0, f64::max);
            let crit: Vec<f64> = real_roots(&deriv)
                .into_iter()
                .filter(|x| x.abs() < bound)
                .collect();
            let mut pts = vec![-bound];
            pts.extend(&crit);
            pts.push(bound);
            let mut roots = Vec::new();
            for w in pts.windows(2) {
                let (lo, hi) = (w[0], w[1]);
                let (flo, fhi) = (poly_eval(c, lo), poly_eval(c, hi));
                if flo == 0.0 {
                    roots.push(lo);
                } else if flo * fhi < 0.0 {
                    roots.push(bracketed_root(c, &deriv, lo, hi, flo));
                }
            }
            for &x in &crit {
                let mag: f64 = c
                    .iter()
                    .enumerate()
                    .map(|(i, k)| (k * x.powi(i as i32)).abs())
                    .sum();
                if poly_eval(c, x).abs() <= 1e-13 * mag {
                    roots.push(x);
                }
            }
            roots.sort_by(f64::total_cmp);
            roots.dedup_by(|a, b| (*a - *b).abs() <= 1e-12 * (1.0 + b.abs()));
            roots
        }
    }
}

/// The root in `[lo, hi]` where the polynomial changes sign once.
fn bracketed_root(c: &[f64], deriv: &[f64], mut lo: f64, mut hi: f64, mut flo: f64) -> f64 {
    let mut x = 0.5 * (lo + hi);
    for _ in 0..200 {
        let fx = poly_eval(c, x);
        if fx == 0.0 {
            return x;
        }
        if (fx < 0.0) == (flo < 0.0) {
            lo = x;
            flo = fx;
        } else {
            hi = x;
        }
        let dfx = poly_eval(deriv, x);
        let newton = x - fx / dfx;
        let next = if newton > lo && newton < hi {
            newton
        } else {
            0.5 * (lo + hi)
        };
        if (next - x).abs() <= 4.0 * f64::EPSILON * (1.0 + x.abs())
            || hi - lo <= f64::EPSILON * (1.0 + x.abs())
        {
            return next;
        }
        x = next;
    }
    x
}

/// Angle (rad) between `bearing` and the camera-frame point `R p + t`; `pi`
/// when the point is not in front (`bearing . X_cam <= 0`), so a point
/// behind can never pass an inlier test, however close its line is.
pub fn angular_error(cam_from_world: &Se3, bearing: DVec3, point: DVec3) -> f64 {
    let x = cam_from_world.transform_point(point);
    if !(bearing.dot(x) > 0.0) {
        return std::f64::consts::PI;
    }
    angle_between(bearing, x)
}

/// A robustly estimated camera pose.
#[derive(Debug, Clone, PartialEq)]
pub struct PnpResult {
    pub cam_from_world: Se3,
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
}

/// Robust `cam_from_world` from bearings (camera frame) and matched world
/// points: seeded RANSAC over P3P samples (every candidate of a sample is
/// scored on all data by [`angular_error`]; ties: lower MSAC cost, then
/// earlier), adaptive iteration count, then [`refine_pose`] on the inliers
/// and re-classification, repeated while the inlier set changes (at most 3
/// rounds).
///
/// Returns `None` for fewer than 4 correspondences, different lengths,
/// non-finite input, or when the best pose has fewer than 4 inliers (three
/// correspondences are always explained by some pose, so a fourth is the
/// least evidence worth reporting).
pub fn pnp_ransac(
    bearings: &[DVec3],
    points: &[DVec3],
    params: &RansacParams,
) -> Option<PnpResult> {
    if bearings.len() != points.len() || bearings.len() < 4 {
        return None;
    }
    if points.iter().any(|p| !p.is_finite()) {
        return None;
    }
    let f: Vec<DVec3> = bearings
        .iter()
        .map(|b| {
            let n = b.normalize_or_zero();
            (b.is_finite() && n != DVec3::ZERO).then_some(n)
        })
        .collect::<Option<_>>()?;
    let n = f.len();
    let thr = params.max_error_rad;
    let fit = |idx: &[usize]| {
        solve(
            &[f[idx[0]], f[idx[1]], f[idx[2]]],
            &[points[idx[0]], points[idx[1]], points[idx[2]]],
        )
    };
    let err = |pose: &Se3, i: usize| angular_error(pose, f[i], points[i]);
    let core = ransac(n, 3, params, fit, err)?;
    let mut pose = core.model;
    let mut inliers = core.inliers;
    if core.num_inliers < 4 {
        return None;
    }
    for _ in 0..3 {
        let (fb, pw): (Vec<DVec3>, Vec<DVec3>) = (0..n)
            .filter(|&i| inliers[i])
            .map(|i| (f[i], points[i]))
            .unzip();
        pose = refine_pose(&pose, &fb, &pw);
        let next: Vec<bool> = (0..n).map(|i| err(&pose, i) <= thr).collect();
        let changed = next != inliers;
        inliers = next;
        if !changed {
            break;
        }
    }
    let num_inliers = inliers.iter().filter(|&&v| v).count();
    (num_inliers >= 4).then_some(PnpResult {
        cam_from_world: pose,
        inliers,
        num_inliers,
    })
}

/// Levenberg-Marquardt on all given correspondences (pass inliers only).
///
/// Residual of a pair: the two tangent-plane components `e_k . x_hat` of the
/// unit direction `x_hat = X_cam / |X_cam|` in an orthonormal basis
/// `(e1, e2)` orthogonal to the bearing; their squares sum to
/// `sin^2(angle)`, valid in every direction (no division by a depth
/// coordinate). A point behind the camera costs `1 + cos^2` instead (so the
/// cost is continuous and increasing in the angle up to `pi`), and a step
/// that pushes one behind is rejected. The pose moves by a left increment
/// `exp([omega, dt])`: `R <- exp(omega) R`, `t <- exp(omega) t + dt`.
/// Returns the input pose if nothing improves it.
pub fn refine_pose(cam_from_world: &Se3, bearings: &[DVec3], points: &[DVec3]) -> Se3 {
    let n = bearings.len().min(points.len());
    if n == 0 {
        return *cam_from_world;
    }
    let bases: Vec<(DVec3, DVec3, DVec3)> = bearings[..n]
        .iter()
        .map(|b| {
            let u = b.normalize_or_zero();
            let (e1, e2) = u.any_orthonormal_pair();
            (u, e1, e2)
        })
        .collect();
    let eval = |pose: &Se3| -> Option<Normal<6>> {
        let mut nrm = Normal {
            cost: 0.0,
            jtj: [[0.0; 6]; 6],
            jtr: [0.0; 6],
        };
        for (i, &(b, e1, e2)) in bases.iter().enumerate() {
            let x = pose.transform_point(points[i]);
            let len = x.length();
            if !(len > 1e-300) {
                nrm.cost += 2.0;
                continue;
            }
            let xh = x / len;
            let c = b.dot(xh);
            nrm.cost += 1.0 - c * c.abs();
            if c <= 0.0 {
                continue;
            }
            for e in [e1, e2] {
                let r = e.dot(xh);
                let g = (e - xh * xh.dot(e)) / len;
                let dw = x.cross(g);
                let j = [dw.x, dw.y, dw.z, g.x, g.y, g.z];
                for u in 0..6 {
                    nrm.jtr[u] += j[u] * r;
                    for v in 0..6 {
                        nrm.jtj[u][v] += j[u] * j[v];
                    }
                }
            }
        }
        nrm.cost.is_finite().then_some(nrm)
    };
    let apply = |pose: &Se3, d: &[f64; 6]| {
        let q = DQuat::from_scaled_axis(DVec3::new(d[0], d[1], d[2]));
        Se3::new(
            q * pose.rotation,
            q * pose.translation + DVec3::new(d[3], d[4], d[5]),
        )
    };
    levenberg_marquardt(*cam_from_world, 20, eval, apply)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sfm::test_support::{noisy, rot_angle, unit_vec};
    use crate::synth::rng::{hash3, unit};

    /// cam_from_world with any rotation and the camera centre within 3 m of
    /// the origin; world points in a 1..10 m shell around the camera centre,
    /// in all directions (so about half are behind the camera's z).
    fn setup(seed: u64, n: usize) -> (Se3, Vec<DVec3>) {
        let rot = DQuat::from_axis_angle(
            unit_vec(seed, 900),
            std::f64::consts::PI * unit(hash3(seed, 901, 0)),
        );
        let centre = unit_vec(seed, 902) * 3.0 * unit(hash3(seed, 903, 0));
        let pose = Se3::new(rot, -(rot * centre));
        let pts = (0..n as u64)
            .map(|i| centre + unit_vec(seed, i) * (1.0 + 9.0 * unit(hash3(seed, i, 4))))
            .collect();
        (pose, pts)
    }

    fn pose_distance(a: &Se3, b: &Se3) -> (f64, f64) {
        (
            rot_angle(a.rotation, b.rotation),
            a.translation.distance(b.translation),
        )
    }

    #[test]
    fn quartic_roots_are_found_including_double_ones() {
        // (x - 1)(x + 2)(x - 3)(x - 0.5)
        let c = poly_mul(
            &poly_mul(&[-1.0, 1.0], &[2.0, 1.0]),
            &poly_mul(&[-3.0, 1.0], &[-0.5, 1.0]),
        );
        let r = real_roots(&c);
        let want = [-2.0, 0.5, 1.0, 3.0];
        assert_eq!(r.len(), 4, "{r:?}");
        for (x, y) in r.iter().zip(want) {
            assert!((x - y).abs() < 1e-12, "{r:?}");
        }
        // (x - 1)^2 (x^2 + 1): one double root, two complex.
        let c = poly_mul(&poly_mul(&[-1.0, 1.0], &[-1.0, 1.0]), &[1.0, 0.0, 1.0]);
        let r = real_roots(&c);
        assert_eq!(r.len(), 1, "{r:?}");
        assert!((r[0] - 1.0).abs() < 1e-7);
        assert!(real_roots(&[1.0, 0.0, 1.0]).is_empty());
    }

    #[test]
    fn p3p_is_exact_on_noise_free_data_all_around_the_sphere() {
        let mut behind = 0;
        let mut worst: f64 = 0.0;
        for seed in 0..2000u64 {
            let (truth, pts) = setup(seed, 3);
            let pts = [pts[0], pts[1], pts[2]];
            let bearings = pts.map(|p| truth.transform_point(p).normalize());
            behind += bearings.iter().filter(|b| b.z < 0.0).count();
            let cands = solve(&bearings, &pts);
            assert!(
                !cands.is_empty() && cands.len() <= 4,
                "seed {seed}: {}",
                cands.len()
            );
            let best = cands
                .iter()
                .map(|c| {
                    let (r, t) = pose_distance(c, &truth);
                    r.max(t)
                })
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(best);
            assert!(best < 1e-9, "seed {seed}: best candidate off by {best}");
            // Every candidate is a genuine solution: the points are in front.
            for c in &cands {
                for i in 0..3 {
                    assert!(angular_error(c, bearings[i], pts[i]) < 1e-6, "seed {seed}");
                }
            }
        }
        assert!(behind > 2000, "only {behind} bearings with z < 0");
        assert!(worst < 1e-9);
    }

    #[test]
    fn angular_error_is_pi_behind() {
        let pose = Se3::new(DQuat::from_rotation_y(0.4), DVec3::new(0.1, 0.0, -0.3));
        let p = DVec3::new(0.5, -2.0, -4.0);
        let b = pose.transform_point(p).normalize();
        assert!(angular_error(&pose, b, p) < 1e-12);
        assert_eq!(angular_error(&pose, -b, p), std::f64::consts::PI);
        let (e1, _) = b.any_orthonormal_pair();
        let tilted = (b + e1 * 0.01).normalize();
        assert!((angular_error(&pose, tilted, p) - 0.01f64.atan()).abs() < 1e-12);
    }

    #[test]
    fn refine_pose_converges_from_a_perturbed_start() {
        let (truth, pts) = setup(17, 60);
        let b: Vec<DVec3> = pts
            .iter()
            .map(|&p| truth.transform_point(p).normalize())
            .collect();
        let start = Se3::new(
            DQuat::from_scaled_axis(DVec3::new(0.02, -0.03, 0.01)) * truth.rotation,
            truth.translation + DVec3::new(0.1, -0.05, 0.08),
        );
        let got = refine_pose(&start, &b, &pts);
        let (r, t) = pose_distance(&got, &truth);
        assert!(r < 1e-9 && t < 1e-8, "{r} {t}");
    }

    #[test]
    fn pnp_ransac_with_noise_and_outliers() {
        for seed in [1u64, 2, 3] {
            let (truth, pts) = setup(seed, 300);
            let mut outlier = vec![false; 300];
            let b: Vec<DVec3> = (0..300)
                .map(|i| {
                    if unit(hash3(seed, i as u64, 77)) < 0.3 {
                        outlier[i] = true;
                        unit_vec(seed ^ 0xBAD, i as u64)
                    } else {
                        noisy(truth.transform_point(pts[i]), 5e-4, seed, i as u64)
                    }
                })
                .collect();
            let params = RansacParams {
                seed,
                ..RansacParams::default()
            };
            let r = pnp_ransac(&b, &pts, &params).expect("a pose");
            let rot = rot_angle(r.cam_from_world.rotation, truth.rotation).to_degrees();
            let centre_err = r
                .cam_from_world
                .inverse()
                .translation
                .distance(truth.inverse().translation);
            assert!(rot < 0.1, "seed {seed}: {rot} deg");
            assert!(
                centre_err < 0.02,
                "seed {seed}: centre off by {centre_err} m"
            );
            let fp = (0..300).filter(|&i| r.inliers[i] && outlier[i]).count();
            let fn_ = (0..300).filter(|&i| !r.inliers[i] && !outlier[i]).count();
            assert!(fp <= 3 && fn_ <= 6, "seed {seed}: fp {fp} fn {fn_}");
            assert_eq!(r.num_inliers, r.inliers.iter().filter(|&&v| v).count());
            assert_eq!(r, pnp_ransac(&b, &pts, &params).unwrap(), "deterministic");
        }
    }

    #[test]
    fn pnp_rejects_too_few_or_mismatched() {
        let (truth, pts) = setup(3, 10);
        let b: Vec<DVec3> = pts
            .iter()
            .map(|&p| truth.transform_point(p).normalize())
            .collect();
        let p = RansacParams::default();
        assert!(pnp_ransac(&b[..3], &pts[..3], &p).is_none());
        assert!(pnp_ransac(&b[..6], &pts[..5], &p).is_none());
        let r = pnp_ransac(&b[..4], &pts[..4], &p).unwrap();
        assert_eq!(r.num_inliers, 4);
        assert!(pose_distance(&r.cam_from_world, &truth).0 < 1e-8);
    }
}
