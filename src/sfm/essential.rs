#![allow(clippy::needless_range_loop)] // matrix code reads best indexed
#![allow(clippy::neg_cmp_op_on_partial_ord)] // `!(x > t)` is meant: it also rejects NaN

//! Two-view relative pose on unit bearing vectors (spherical / 360 deg
//! cameras, or a whole rig seen as one central camera).
//!
//! Convention: for a scene point, `X_b = R X_a + t`; `E = [t]x R`, so the
//! bearings `a`, `b` of one point satisfy `b^T E a = 0`. Bearings may point
//! anywhere on the sphere: nothing here assumes `z > 0`, and "in front"
//! (cheirality) means the point lies along `+bearing` in both views.
//!
//! Why the linear 8-point and not the 5-point solver: on a full sphere the
//! bearings of a sample spread over a wide solid angle, which makes the 8x9
//! system well conditioned, and each sample yields a single model, so the
//! RANSAC loop stays simple. The result is polished by a non-linear
//! refinement of the angular epipolar error anyway.

use glam::{DMat3, DQuat, DVec3};

use super::ransac::{levenberg_marquardt, ransac, skew, Normal, RansacParams};
use crate::geometry::pose::Se3;
use crate::linalg::{rotation_from_correlation, svd3, symmetric_eigen};

/// Linear 8-point estimate of `E` from `>= 8` bearing pairs, projected onto
/// the essential manifold (singular values `1, 1, 0`, so `|E|_F = sqrt 2`).
///
/// Each pair gives one row `kron(b, a)` of `A e = 0`; rows are normalised to
/// unit length so that every pair weighs the same whatever the input scale
/// (for unit bearings this is a no-op). `e` is the eigenvector of the
/// smallest eigenvalue of `A^T A`. No Hartley normalisation is needed:
/// bearings are already unit vectors spread over the sphere.
///
/// Returns `None` for fewer than 8 pairs, mismatched lengths, non-finite
/// input, or a null space of dimension > 1 (e.g. exact pure rotation, where
/// every `[t]x R` fits, or a degenerate sample).
pub fn estimate(a: &[DVec3], b: &[DVec3]) -> Option<DMat3> {
    if a.len() != b.len() || a.len() < 8 {
        return None;
    }
    let mut m = [[0.0f64; 9]; 9];
    let mut rows = 0usize;
    for (pa, pb) in a.iter().zip(b) {
        let mut r = [0.0f64; 9];
        for i in 0..3 {
            for j in 0..3 {
                r[3 * i + j] = pb[i] * pa[j];
            }
        }
        let norm2: f64 = r.iter().map(|v| v * v).sum();
        if !norm2.is_finite() {
            return None;
        }
        if norm2 < 1e-300 {
            continue; // a zero vector carries no constraint
        }
        for i in 0..9 {
            for j in i..9 {
                m[i][j] += r[i] * r[j] / norm2;
            }
        }
        rows += 1;
    }
    if rows < 8 {
        return None;
    }
    for i in 0..9 {
        for j in 0..i {
            m[i][j] = m[j][i];
        }
    }
    let (values, vectors) = symmetric_eigen::<9>(&m);
    // Trace = number of rows; a second (near) zero eigenvalue means the
    // constraints do not pin down a single E.
    if values[1] <= 1e-12 * rows as f64 {
        return None;
    }
    let e = DMat3::from_cols(
        DVec3::new(vectors[0][0], vectors[3][0], vectors[6][0]),
        DVec3::new(vectors[1][0], vectors[4][0], vectors[7][0]),
        DVec3::new(vectors[2][0], vectors[5][0], vectors[8][0]),
    );
    let (u, s, v) = svd3(&e);
    if !(s[0] > 0.0) || s[1] <= 1e-12 * s[0] {
        return None;
    }
    Some(u * DMat3::from_diagonal(DVec3::new(1.0, 1.0, 0.0)) * v.transpose())
}

/// The four `(R, t)` (as `b_from_a`, `|t| = 1`) with `[t]x R ~ E`:
/// `R in {U W V^T, U W^T V^T}`, `t = +-u3` (the left null vector of `E`),
/// from the SVD with proper `U`, `V`. Only one of them puts the scene in
/// front of both views; see [`relative_pose_ransac`].
pub fn decompose(e: &DMat3) -> [Se3; 4] {
    let (u, _, v) = svd3(e);
    let w = DMat3::from_cols(DVec3::Y, -DVec3::X, DVec3::Z);
    let r1 = u * w * v.transpose();
    let r2 = u * w.transpose() * v.transpose();
    let t = u.z_axis.normalize_or_zero();
    [
        Se3::from_mat3(r1, t),
        Se3::from_mat3(r1, -t),
        Se3::from_mat3(r2, t),
        Se3::from_mat3(r2, -t),
    ]
}

/// Symmetric angular epipolar error (rad): the angle of `b` from the
/// epipolar plane of `a` in view b (normal `E a`) and of `a` from the plane
/// of `b` in view a (normal `E^T b`), combined as their RMS.
///
/// It is a true angle on the sphere, so it behaves the same for bearings in
/// any direction (no division by `z`), is invariant to the scale and sign of
/// `E` and to the bearings' lengths. When a bearing points at an epipole
/// (`E a = 0`: the point lies on the baseline) its plane is undefined and
/// any partner is consistent; that side then contributes 0.
pub fn epipolar_error(e: &DMat3, a: DVec3, b: DVec3) -> f64 {
    let na = *e * a; // normal of a's epipolar plane, in view b
    let nb = e.transpose() * b; // normal of b's epipolar plane, in view a
    let s = b.dot(na).abs();
    // |E a| below this (relative to |E| |a| |b|) is an epipole up to rounding.
    let tiny = 1e-12
        * (e.x_axis.length_squared() + e.y_axis.length_squared() + e.z_axis.length_squared())
            .sqrt()
        * a.length()
        * b.length();
    let side = |n: DVec3, x: DVec3| {
        let d = n.length() * x.length();
        if d > tiny && d > 1e-300 {
            (s / d).min(1.0).asin()
        } else {
            0.0
        }
    };
    let (tb, ta) = (side(na, b), side(nb, a));
    (0.5 * (ta * ta + tb * tb)).sqrt()
}

/// A robustly estimated two-view geometry.
#[derive(Debug, Clone, PartialEq)]
pub struct RelativePose {
    /// `X_b = R X_a + t`, with `|t| = 1` (the scale is unobservable).
    pub b_from_a: Se3,
    /// Per pair: within the threshold and not triangulated behind a view.
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// `[t]x R` of `b_from_a` (unit-norm translation, `|E|_F = sqrt 2`).
    pub essential: DMat3,
}

/// Inliers explainable by a rotation alone that make the pair "pure
/// rotation" (translation unobservable): see [`relative_pose_ransac`].
const PURE_ROTATION_SHARE: f64 = 0.8;

/// Robust relative pose of view b with respect to view a from matched
/// bearings (`a[i]` in view a matches `b[i]` in view b).
///
/// 1. Seeded RANSAC over minimal 8-point samples ([`estimate`]), scored by
///    the inlier count of [`epipolar_error`] (ties: lower MSAC cost, then
///    earlier sample), with the adaptive iteration count of `params`.
/// 2. Local optimisation: re-estimate `E` on all inliers while that helps.
/// 3. Degeneracy test. With no translation (pure rotation, or a baseline
///    too small against the noise for these depths) every `[t]x R` fits,
///    so `t` is arbitrary. We fit the best rotation-only model `b = R a`
///    (Kabsch) to the inliers; if it explains at least 80 % of them within
///    twice the threshold (their rotation-compensated parallax is at noise
///    level), the translation is unobservable and we return `None`.
/// 4. Among the four decompositions keep the one with most inliers
///    triangulated in front of both views (only pairs whose rays are apart
///    by more than twice the threshold vote: for near-parallel rays the
///    sign of the depth is noise).
/// 5. Levenberg-Marquardt on the inliers, minimising the squared sines of
///    both sides of the angular epipolar error; the rotation moves by an
///    so(3) increment, the translation on the unit sphere (2 tangent dofs).
///    Inliers are then recomputed (error within threshold and not
///    confidently behind either view), refining again while they change
///    (at most 3 rounds).
///
/// Returns `None` for fewer than 8 pairs, different lengths, non-finite
/// bearings, no model with 8 inliers, or the pure rotation case above.
pub fn relative_pose_ransac(
    a: &[DVec3],
    b: &[DVec3],
    params: &RansacParams,
) -> Option<RelativePose> {
    if a.len() != b.len() || a.len() < 8 {
        return None;
    }
    let norm = |v: &[DVec3]| -> Option<Vec<DVec3>> {
        v.iter()
            .map(|x| {
                let n = x.normalize_or_zero();
                (x.is_finite() && n != DVec3::ZERO).then_some(n)
            })
            .collect()
    };
    let (a, b) = (norm(a)?, norm(b)?);
    let n = a.len();
    let thr = params.max_error_rad;

    // 1. RANSAC.
    let fit = |idx: &[usize]| -> Vec<DMat3> {
        let sa: Vec<DVec3> = idx.iter().map(|&i| a[i]).collect();
        let sb: Vec<DVec3> = idx.iter().map(|&i| b[i]).collect();
        estimate(&sa, &sb).into_iter().collect()
    };
    let err = |e: &DMat3, i: usize| epipolar_error(e, a[i], b[i]);
    let core = ransac(n, 8, params, fit, err)?;

    // 2. Local optimisation on all inliers.
    let score = |e: &DMat3| -> (Vec<bool>, usize, f64) {
        let mut cost = 0.0;
        let inl: Vec<bool> = (0..n)
            .map(|i| {
                let x = epipolar_error(e, a[i], b[i]);
                cost += x.min(thr).powi(2);
                x <= thr
            })
            .collect();
        let count = inl.iter().filter(|&&v| v).count();
        (inl, count, cost)
    };
    let (mut e_best, mut inliers, mut count, mut cost) =
        (core.model, core.inliers, core.num_inliers, core.cost);
    for _ in 0..4 {
        let (sa, sb) = select(&a, &b, &inliers);
        let Some(e) = estimate(&sa, &sb) else { break };
        let (inl, c, k) = score(&e);
        if c > count || (c == count && k < cost) {
            (e_best, inliers, count, cost) = (e, inl, c, k);
        } else {
            break;
        }
    }
    if count < 8 {
        return None;
    }

    // 3. Pure rotation?
    if explained_by_rotation(&a, &b, &inliers, 2.0 * thr) {
        return None;
    }

    // 4. Cheirality.
    let mut best_pose = None;
    let mut best_votes = 0usize;
    for cand in decompose(&e_best) {
        let r = DMat3::from_quat(cand.rotation);
        let votes = (0..n)
            .filter(|&i| inliers[i])
            .filter(|&i| {
                depths(&r, cand.translation, a[i], b[i], 2.0 * thr)
                    .is_some_and(|(da, db)| da > 0.0 && db > 0.0)
            })
            .count();
        if votes > best_votes {
            best_votes = votes;
            best_pose = Some(cand);
        }
    }
    let mut pose = best_pose?;

    // 5. Refine and re-classify.
    let classify = |pose: &Se3| -> Vec<bool> {
        let e = essential_of(pose);
        let r = DMat3::from_quat(pose.rotation);
        (0..n)
            .map(|i| {
                epipolar_error(&e, a[i], b[i]) <= thr
                    && depths(&r, pose.translation, a[i], b[i], 2.0 * thr)
                        .is_none_or(|(da, db)| da > 0.0 && db > 0.0)
            })
            .collect()
    };
    for _ in 0..3 {
        pose = refine(&pose, &a, &b, &inliers);
        let next = classify(&pose);
        let changed = next != inliers;
        inliers = next;
        if !changed {
            break;
        }
    }
    let num_inliers = inliers.iter().filter(|&&v| v).count();
    if num_inliers < 8 {
        return None;
    }
    Some(RelativePose {
        b_from_a: pose,
        essential: essential_of(&pose),
        inliers,
        num_inliers,
    })
}

fn select(a: &[DVec3], b: &[DVec3], mask: &[bool]) -> (Vec<DVec3>, Vec<DVec3>) {
    (0..a.len())
        .filter(|&i| mask[i])
        .map(|i| (a[i], b[i]))
        .unzip()
}

fn essential_of(pose: &Se3) -> DMat3 {
    skew(pose.translation.normalize_or_zero()) * DMat3::from_quat(pose.rotation)
}

/// Depths `(da, db)` along `a` and `b` of the midpoint triangulation
/// (`db b ~ da R a + t`), or `None` when the rays are closer than
/// `min_parallax` rad to parallel or anti-parallel: there the depth (and its
/// sign) is dominated by noise, or the point lies on the baseline.
fn depths(r: &DMat3, t: DVec3, a: DVec3, b: DVec3, min_parallax: f64) -> Option<(f64, f64)> {
    let m = *r * a;
    let c = m.dot(b);
    let det = 1.0 - c * c; // sin^2 of the parallax
    if det <= min_parallax.sin().powi(2) {
        return None;
    }
    let (mt, bt) = (m.dot(t), b.dot(t));
    Some(((c * bt - mt) / det, (bt - c * mt) / det))
}

/// Whether a rotation alone explains at least [`PURE_ROTATION_SHARE`] of
/// the inlier pairs within `tol` rad (Kabsch fit, refitted once on the
/// pairs it explains so that the few outliers hidden among the epipolar
/// inliers do not bias it).
fn explained_by_rotation(a: &[DVec3], b: &[DVec3], inliers: &[bool], tol: f64) -> bool {
    let idx: Vec<usize> = (0..a.len()).filter(|&i| inliers[i]).collect();
    let fit = |set: &[usize]| {
        let mut m = DMat3::ZERO;
        for &i in set {
            m += DMat3::from_cols(b[i] * a[i].x, b[i] * a[i].y, b[i] * a[i].z);
        }
        rotation_from_correlation(&m)
    };
    let close = |r: &DMat3| -> Vec<usize> {
        idx.iter()
            .copied()
            .filter(|&i| super::ransac::angle_between(*r * a[i], b[i]) <= tol)
            .collect()
    };
    let mut r = fit(&idx);
    let first = close(&r);
    if !first.is_empty() {
        r = fit(&first);
    }
    close(&r).len() as f64 >= PURE_ROTATION_SHARE * idx.len() as f64
}

/// Residuals (sines of the b-side and a-side epipolar angles) of one pair
/// under `(r, t)` and their derivatives with respect to the tangent step
/// `(omega, alpha, beta)`: `R <- exp(omega) R`,
/// `t <- normalize(t + alpha e1 + beta e2)`.
fn residuals(
    r: &DMat3,
    t: DVec3,
    (e1, e2): (DVec3, DVec3),
    a: DVec3,
    b: DVec3,
) -> [(f64, [f64; 5]); 2] {
    let m = *r * a;
    let mut out = [(0.0, [0.0; 5]); 2];
    // b side: angle of b from the plane (t, m).
    let n = t.cross(m);
    let nl = n.length();
    if nl > 1e-12 {
        let rb = b.dot(n) / nl;
        let g = (b - n * (rb / nl)) / nl;
        let dw = m.cross(g.cross(t));
        let dt = m.cross(g);
        out[0] = (rb, [dw.x, dw.y, dw.z, e1.dot(dt), e2.dot(dt)]);
    }
    // a side: angle of m = R a from the plane (t, b).
    let n2 = t.cross(b);
    let nl2 = n2.length();
    if nl2 > 1e-12 {
        let ra = m.dot(n2) / nl2;
        let h = (m - n2 * (ra / nl2)) / nl2;
        let dw = m.cross(n2) / nl2;
        let dt = b.cross(h);
        out[1] = (ra, [dw.x, dw.y, dw.z, e1.dot(dt), e2.dot(dt)]);
    }
    out
}

fn step_pose(pose: &Se3, d: &[f64; 5]) -> Se3 {
    let (e1, e2) = pose.translation.any_orthonormal_pair();
    let q = DQuat::from_scaled_axis(DVec3::new(d[0], d[1], d[2])) * pose.rotation;
    let t = (pose.translation + e1 * d[3] + e2 * d[4]).normalize();
    Se3::new(q, t)
}

/// Levenberg-Marquardt on the inlier pairs (see [`relative_pose_ransac`]).
fn refine(pose: &Se3, a: &[DVec3], b: &[DVec3], inliers: &[bool]) -> Se3 {
    let eval = |p: &Se3| -> Option<Normal<5>> {
        let r = DMat3::from_quat(p.rotation);
        let basis = p.translation.any_orthonormal_pair();
        let mut nrm = Normal {
            cost: 0.0,
            jtj: [[0.0; 5]; 5],
            jtr: [0.0; 5],
        };
        for i in (0..a.len()).filter(|&i| inliers[i]) {
            for (res, j) in residuals(&r, p.translation, basis, a[i], b[i]) {
                nrm.cost += res * res;
                for u in 0..5 {
                    nrm.jtr[u] += j[u] * res;
                    for v in 0..5 {
                        nrm.jtj[u][v] += j[u] * j[v];
                    }
                }
            }
        }
        nrm.cost.is_finite().then_some(nrm)
    };
    levenberg_marquardt(*pose, 15, eval, step_pose)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sfm::test_support::{noisy, rot_angle, unit_vec};
    use crate::synth::rng::{hash3, unit};

    fn random_pose(seed: u64, max_angle: f64, baseline: f64) -> Se3 {
        let axis = unit_vec(seed, 1000);
        let angle = max_angle * unit(hash3(seed, 1001, 0));
        let t = unit_vec(seed, 1002) * baseline;
        Se3::new(DQuat::from_axis_angle(axis, angle), t)
    }

    struct Scene {
        a: Vec<DVec3>,
        b: Vec<DVec3>,
        outlier: Vec<bool>,
        truth: Se3,
    }

    /// Points in a 2..8 m shell around view a (all directions), `b_from_a`
    /// with rotation up to 90 deg and the given baseline; a share of the
    /// b bearings replaced by random directions.
    fn scene(seed: u64, n: usize, sigma: f64, outliers: f64, baseline: f64) -> Scene {
        let truth = random_pose(seed, std::f64::consts::FRAC_PI_2, baseline);
        let mut s = Scene {
            a: vec![],
            b: vec![],
            outlier: vec![],
            truth,
        };
        for i in 0..n as u64 {
            let x = unit_vec(seed, i) * (2.0 + 6.0 * unit(hash3(seed, i, 4)));
            let xb = truth.transform_point(x);
            let out = unit(hash3(seed, i, 5)) < outliers;
            s.a.push(noisy(x, sigma, seed, i));
            s.b.push(if out {
                unit_vec(seed ^ 0xBAD, i)
            } else {
                noisy(xb, sigma, seed ^ 0x77, i)
            });
            s.outlier.push(out);
        }
        s
    }

    fn rot_err_deg(p: &Se3, q: &Se3) -> f64 {
        rot_angle(p.rotation, q.rotation).to_degrees()
    }

    #[test]
    fn eight_points_give_the_exact_essential_matrix() {
        let s = scene(3, 40, 0.0, 0.0, 1.0);
        let e = estimate(&s.a[..8], &s.b[..8]).unwrap();
        for i in 0..40 {
            assert!(epipolar_error(&e, s.a[i], s.b[i]) < 1e-9, "{i}");
        }
        let truth = essential_of(&s.truth);
        let dot: f64 = e
            .to_cols_array()
            .iter()
            .zip(truth.to_cols_array())
            .map(|(x, y)| x * y)
            .sum();
        let sign = if dot > 0.0 { 1.0 } else { -1.0 };
        assert!((e * sign).abs_diff_eq(truth, 1e-8), "{e} vs {truth}");
        assert!(estimate(&s.a[..7], &s.b[..7]).is_none());
        assert!(estimate(&s.a[..8], &s.b[..9]).is_none());
    }

    #[test]
    fn one_decomposition_is_the_truth() {
        for seed in 0..20 {
            let truth = random_pose(seed, 3.0, 2.5);
            let e = skew(truth.translation) * DMat3::from_quat(truth.rotation) * 0.3;
            let t = truth.translation.normalize();
            let hits = decompose(&e)
                .iter()
                .filter(|c| {
                    rot_angle(c.rotation, truth.rotation) < 1e-9
                        && (c.translation - t).length() < 1e-9
                })
                .count();
            assert_eq!(hits, 1, "seed {seed}");
            for c in decompose(&e) {
                assert!((c.translation.length() - 1.0).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn epipolar_error_is_an_angle_in_any_direction() {
        let truth = random_pose(9, 2.0, 1.0);
        let e = essential_of(&truth);
        for k in 0..50u64 {
            // Points behind, beside and in front of both cameras.
            let x = unit_vec(5, k) * 4.0;
            let (a, b) = (x.normalize(), truth.transform_point(x).normalize());
            assert!(epipolar_error(&e, a, b) < 1e-12);
            assert!(epipolar_error(&(e * -7.0), a * 3.0, b) < 1e-12);
            // Tilt b out of its epipolar plane by delta: b-side angle delta,
            // a-side about the same, so the RMS is close to delta.
            let nb = (e * a).normalize();
            let delta: f64 = 2e-3;
            let bt = (b * delta.cos() + nb * delta.sin()).normalize();
            let got = epipolar_error(&e, a, bt);
            assert!(got > 0.3 * delta && got < 3.0 * delta, "{got}");
        }
        // Bearing on the baseline: no plane, no error.
        let a = truth
            .inverse()
            .transform_vector(truth.translation)
            .normalize();
        assert!(epipolar_error(&e, -a, unit_vec(1, 1)) < 1e-12);
    }

    #[test]
    fn analytic_jacobian_matches_finite_differences() {
        let truth = random_pose(4, 1.5, 1.0);
        let pose = Se3::new(truth.rotation, truth.translation.normalize());
        let r = DMat3::from_quat(pose.rotation);
        let basis = pose.translation.any_orthonormal_pair();
        for k in 0..10u64 {
            let (a, b) = (unit_vec(8, k), unit_vec(9, k));
            let res = residuals(&r, pose.translation, basis, a, b);
            for p in 0..5 {
                let mut d = [0.0; 5];
                d[p] = 1e-6;
                let plus = step_pose(&pose, &d);
                d[p] = -1e-6;
                let minus = step_pose(&pose, &d);
                let rp = residuals(
                    &DMat3::from_quat(plus.rotation),
                    plus.translation,
                    basis,
                    a,
                    b,
                );
                let rm = residuals(
                    &DMat3::from_quat(minus.rotation),
                    minus.translation,
                    basis,
                    a,
                    b,
                );
                for s in 0..2 {
                    let fd = (rp[s].0 - rm[s].0) / 2e-6;
                    assert!(
                        (fd - res[s].1[p]).abs() < 1e-6,
                        "k {k} p {p} s {s}: {fd} vs {}",
                        res[s].1[p]
                    );
                }
            }
        }
    }

    #[test]
    fn ransac_recovers_pose_and_flags_outliers() {
        for seed in [1u64, 2, 3, 4] {
            let s = scene(seed, 300, 5e-4, 0.25, 1.0);
            let params = RansacParams {
                seed,
                ..RansacParams::default()
            };
            let r = relative_pose_ransac(&s.a, &s.b, &params).expect("a pose");
            let rot = rot_err_deg(&r.b_from_a, &s.truth);
            let dir =
                super::super::ransac::angle_between(r.b_from_a.translation, s.truth.translation)
                    .to_degrees();
            assert!(rot < 0.1, "seed {seed}: rotation off by {rot} deg");
            assert!(dir < 1.0, "seed {seed}: translation off by {dir} deg");
            assert!((r.b_from_a.translation.length() - 1.0).abs() < 1e-12);
            let tp = (0..300).filter(|&i| r.inliers[i] && !s.outlier[i]).count();
            let fp = (0..300).filter(|&i| r.inliers[i] && s.outlier[i]).count();
            let fn_ = (0..300).filter(|&i| !r.inliers[i] && !s.outlier[i]).count();
            let precision = tp as f64 / (tp + fp) as f64;
            let recall = tp as f64 / (tp + fn_) as f64;
            assert!(
                precision > 0.98 && recall > 0.95,
                "seed {seed}: p {precision} r {recall}"
            );
            assert_eq!(r.num_inliers, tp + fp);
            assert!(r.essential.abs_diff_eq(essential_of(&r.b_from_a), 1e-12));
        }
    }

    #[test]
    fn ransac_is_deterministic_for_a_seed() {
        let s = scene(7, 200, 5e-4, 0.3, 1.0);
        let params = RansacParams {
            seed: 42,
            ..RansacParams::default()
        };
        let r1 = relative_pose_ransac(&s.a, &s.b, &params).unwrap();
        let r2 = relative_pose_ransac(&s.a, &s.b, &params).unwrap();
        assert_eq!(r1, r2);
        assert_eq!(
            r1.b_from_a.rotation.to_array().map(f64::to_bits),
            r2.b_from_a.rotation.to_array().map(f64::to_bits)
        );
        // Another seed samples differently but lands on the same geometry.
        let r3 = relative_pose_ransac(&s.a, &s.b, &RansacParams { seed: 43, ..params }).unwrap();
        assert!(rot_err_deg(&r1.b_from_a, &r3.b_from_a) < 0.05);
    }

    #[test]
    fn rejects_too_few_mismatched_and_pure_rotation() {
        let s = scene(5, 100, 5e-4, 0.0, 1.0);
        let p = RansacParams::default();
        assert!(relative_pose_ransac(&s.a[..7], &s.b[..7], &p).is_none());
        assert!(relative_pose_ransac(&s.a[..50], &s.b[..49], &p).is_none());
        let mut bad = s.a.clone();
        bad[3] = DVec3::new(f64::NAN, 0.0, 1.0);
        assert!(relative_pose_ransac(&bad, &s.b, &p).is_none());
        assert!(relative_pose_ransac(&s.a, &s.b, &p).is_some());
        assert!(!explained_by_rotation(&s.a, &s.b, &[true; 100], 8e-3));
        // No translation: with noise and outliers, and noise-free.
        for (sigma, out) in [(5e-4, 0.25), (0.0, 0.0)] {
            let r = scene(6, 200, sigma, out, 0.0);
            let clean: Vec<bool> = r.outlier.iter().map(|o| !o).collect();
            assert!(explained_by_rotation(&r.a, &r.b, &clean, 8e-3));
            assert!(
                relative_pose_ransac(&r.a, &r.b, &p).is_none(),
                "sigma {sigma}"
            );
        }
    }
}
