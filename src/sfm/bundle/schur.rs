//! The damped Gauss–Newton step: Marquardt damping of the normal
//! equations, elimination of the 3×3 point blocks (the Schur complement),
//! the dense reduced camera system solved by Cholesky, back substitution
//! for the points, and the decrease the quadratic model predicts.
//!
//! Split here because this is linear algebra on the blocks alone: it does
//! not know the camera model, and it is checked against a dense solve of
//! the whole damped system.

use glam::DVec3;
use rayon::prelude::*;

use super::linearize::NormalEquations;
use super::problem::Ctx;
use crate::linalg::{cholesky, cholesky_solve, spd_inverse3};

/// Marquardt's damping scales with the diagonal, clamped to this range: a
/// zero diagonal (the anchored centre component, a point that no valid
/// observation sees) is still damped, so every block stays invertible, and
/// a huge one cannot overflow.
const MIN_DIAGONAL: f64 = 1e-6;
const MAX_DIAGONAL: f64 = 1e32;

/// The Schur solve's own storage, kept across steps so that the reduced
/// camera system (up to 12000² f64) is allocated once per `adjust`.
pub(super) struct SchurScratch {
    /// Inverse of each damped point block (3×3 row-major).
    vinv: Vec<[f64; 9]>,
    /// The reduced camera system (row-major, lower triangle used) and its
    /// right-hand side.
    s: Vec<f64>,
    b: Vec<f64>,
}

impl SchurScratch {
    pub(super) fn new(n_points: usize) -> Self {
        SchurScratch {
            vinv: vec![[0.0; 9]; n_points],
            s: Vec::new(),
            b: Vec::new(),
        }
    }
}

fn damping(diag: f64) -> f64 {
    diag.clamp(MIN_DIAGONAL, MAX_DIAGONAL)
}

/// A solved damped step.
pub(super) struct Step {
    pub(super) cams: Vec<[f64; 6]>,
    pub(super) points: Vec<DVec3>,
    /// Decrease of the quadratic model, `½ δᵀ(λDδ − g)`.
    pub(super) predicted: f64,
}

/// Solve the damped normal equations by the Schur complement; `None` when a
/// factorisation fails.
pub(super) fn solve_step(
    ctx: &Ctx,
    ne: &NormalEquations,
    sc: &mut SchurScratch,
    lambda: f64,
) -> Option<Step> {
    let lay = ctx.layout;
    let nb = lay.free_poses.len();
    let n = 6 * nb;
    let fixed_points = ctx.fixed_points;

    if !fixed_points {
        let ok = sc
            .vinv
            .par_iter_mut()
            .zip(ne.point_v.par_iter())
            .map(|(vi, v)| {
                let mut m = *v;
                for a in 0..3 {
                    m[a * 4] += lambda * damping(v[a * 4]);
                }
                match spd_inverse3(&m) {
                    Some(inv) => {
                        *vi = inv;
                        true
                    }
                    None => false,
                }
            })
            .collect::<Vec<bool>>();
        if ok.iter().any(|&k| !k) {
            return None;
        }
    }

    let mut dc = vec![[0.0; 6]; nb];
    if n > 0 {
        sc.s.clear();
        sc.s.resize(n * n, 0.0);
        sc.b.clear();
        sc.b.resize(n, 0.0);
        let (pair_w, pair_valid) = (&ne.pair_w, &ne.pair_valid);
        let (vinv, point_g) = (&sc.vinv, &ne.point_g);
        let (pose_u, pose_g) = (&ne.pose_u, &ne.pose_g);
        sc.s.par_chunks_mut(6 * n)
            .zip(sc.b.par_chunks_mut(6))
            .enumerate()
            .for_each(|(bi, (srows, brow))| {
                let i = lay.free_poses[bi];
                let u = &pose_u[bi];
                for r in 0..6 {
                    for c in 0..6 {
                        srows[r * n + 6 * bi + c] = u[r * 6 + c];
                    }
                    srows[r * n + 6 * bi + r] += lambda * damping(u[r * 6 + r]);
                    brow[r] = -pose_g[bi][r];
                }
                if fixed_points {
                    return;
                }
                for &p in &lay.pose_pairs[lay.pose_pair_start[i]..lay.pose_pair_start[i + 1]] {
                    if !pair_valid[p] {
                        continue;
                    }
                    let j = lay.pair_point[p];
                    let w = &pair_w[p];
                    let vi = &vinv[j];
                    // Y = W V⁻¹ (6×3).
                    let mut y = [0.0; 18];
                    for r in 0..6 {
                        for c in 0..3 {
                            y[r * 3 + c] = w[r * 3] * vi[c]
                                + w[r * 3 + 1] * vi[3 + c]
                                + w[r * 3 + 2] * vi[6 + c];
                        }
                    }
                    let gp = &point_g[j];
                    for r in 0..6 {
                        brow[r] += y[r * 3] * gp[0] + y[r * 3 + 1] * gp[1] + y[r * 3 + 2] * gp[2];
                    }
                    // S_ik -= Y W_kᵀ for the poses k <= i that see point j.
                    for q in lay.point_pair_start[j]..lay.point_pair_start[j + 1] {
                        let k = lay.pair_pose[q];
                        if k > i {
                            break;
                        }
                        let Some(bk) = lay.block[k] else { continue };
                        if !pair_valid[q] {
                            continue;
                        }
                        let wk = &pair_w[q];
                        for r in 0..6 {
                            let yr = &y[r * 3..r * 3 + 3];
                            let row = &mut srows[r * n + 6 * bk..r * n + 6 * bk + 6];
                            for c in 0..6 {
                                row[c] -= yr[0] * wk[c * 3]
                                    + yr[1] * wk[c * 3 + 1]
                                    + yr[2] * wk[c * 3 + 2];
                            }
                        }
                    }
                }
            });
        if let Some((ab, comp)) = lay.anchor {
            let m = 6 * ab + 3 + comp;
            for r in 0..n {
                sc.s[r * n + m] = 0.0;
                sc.s[m * n + r] = 0.0;
            }
            sc.s[m * n + m] = 1.0;
            sc.b[m] = 0.0;
        }
        cholesky(&mut sc.s, n).ok()?;
        let mut x = sc.b.clone();
        cholesky_solve(&sc.s, n, &mut x);
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
        for (bi, d) in dc.iter_mut().enumerate() {
            d.copy_from_slice(&x[6 * bi..6 * bi + 6]);
        }
    }

    let mut dp = vec![DVec3::ZERO; if fixed_points { 0 } else { ne.point_v.len() }];
    let mut pred_points = Vec::new();
    if !fixed_points {
        let (pair_w, vinv, point_g, point_v) = (&ne.pair_w, &sc.vinv, &ne.point_g, &ne.point_v);
        pred_points = dp
            .par_iter_mut()
            .enumerate()
            .map(|(j, d)| {
                let mut rhs = [-point_g[j][0], -point_g[j][1], -point_g[j][2]];
                let range = lay.point_pair_start[j]..lay.point_pair_start[j + 1];
                for (&i, w) in lay.pair_pose[range.clone()].iter().zip(&pair_w[range]) {
                    let Some(bk) = lay.block[i] else {
                        continue;
                    };
                    let c = &dc[bk];
                    for (m, v) in rhs.iter_mut().enumerate() {
                        for a in 0..6 {
                            *v -= w[a * 3 + m] * c[a];
                        }
                    }
                }
                let vi = &vinv[j];
                let mut out = [0.0; 3];
                for (a, o) in out.iter_mut().enumerate() {
                    *o = vi[a * 3] * rhs[0] + vi[a * 3 + 1] * rhs[1] + vi[a * 3 + 2] * rhs[2];
                }
                *d = DVec3::from_array(out);
                let mut pr = 0.0;
                for a in 0..3 {
                    pr += out[a] * (lambda * damping(point_v[j][a * 4]) * out[a] - point_g[j][a]);
                }
                pr
            })
            .collect();
    }
    let mut predicted = 0.0;
    for (bi, d) in dc.iter().enumerate() {
        let u = &ne.pose_u[bi];
        for a in 0..6 {
            predicted += d[a] * (lambda * damping(u[a * 7]) * d[a] - ne.pose_g[bi][a]);
        }
    }
    for pr in pred_points {
        predicted += pr;
    }
    if dp.iter().any(|d| !d.is_finite()) || !predicted.is_finite() {
        return None;
    }
    Some(Step {
        cams: dc,
        points: dp,
        predicted: 0.5 * predicted,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::{cholesky, cholesky_solve};
    use crate::sfm::bundle::linearize::{centre_of, linearize, mask_of, observation_jacobian};
    use crate::sfm::bundle::problem::build_layout;
    use crate::sfm::bundle::test_scene::{gauge_options, perturb, scene};
    use crate::sfm::bundle::Loss;
    use glam::{DMat3, DVec3};

    /// The damped step of all unknowns at once (free poses, then points),
    /// from the dense normal equations assembled observation by observation,
    /// and its predicted decrease: what the Schur complement must reproduce.
    fn dense_step(
        ctx: &Ctx,
        poses: &[crate::geometry::pose::Se3],
        points: &[DVec3],
        lambda: f64,
    ) -> (Vec<f64>, f64) {
        let lay = ctx.layout;
        let nb = lay.free_poses.len();
        let np = if ctx.fixed_points { 0 } else { points.len() };
        let n = 6 * nb + 3 * np;
        let mut h = vec![0.0; n * n];
        let mut g = vec![0.0; n];
        for o in ctx.obs {
            let rot = DMat3::from_quat(poses[o.pose].rotation);
            let masked = mask_of(lay, o.pose);
            let Some(j) =
                observation_jacobian(&poses[o.pose], &rot, points[o.point], o, ctx.focal, masked)
            else {
                continue;
            };
            let (_, wt) = ctx.loss.evaluate(j.r.length_squared());
            for (k, rk) in [j.r.x, j.r.y].into_iter().enumerate() {
                // The non-zero entries of this Jacobian row: (column, value).
                let mut row = Vec::new();
                if let Some(b) = lay.block[o.pose] {
                    row.extend((0..6).map(|a| (6 * b + a, j.pose[k][a])));
                }
                if !ctx.fixed_points {
                    row.extend((0..3).map(|a| (6 * nb + 3 * o.point + a, j.point[k][a])));
                }
                for &(c1, v1) in &row {
                    g[c1] += wt * v1 * rk;
                    for &(c2, v2) in &row {
                        h[c1 * n + c2] += wt * v1 * v2;
                    }
                }
            }
        }
        let d: Vec<f64> = (0..n).map(|i| lambda * damping(h[i * n + i])).collect();
        for i in 0..n {
            h[i * n + i] += d[i];
        }
        // The anchored component has a zero Jacobian column and gradient,
        // so it solves to zero here as the Schur path's pinned row does.
        cholesky(&mut h, n).unwrap();
        let mut x: Vec<f64> = g.iter().map(|v| -v).collect();
        cholesky_solve(&h, n, &mut x);
        let predicted = 0.5 * (0..n).map(|i| x[i] * (d[i] * x[i] - g[i])).sum::<f64>();
        (x, predicted)
    }

    #[test]
    fn schur_step_equals_the_dense_solve_of_the_whole_system() {
        let mut s = scene(18, 5, 150, 0.5, 0.1);
        let (opts, anchor) = gauge_options(&s, Loss::Cauchy(2.0));
        perturb(&mut s, 11, 1.0, 0.05, Some(anchor));
        let centres: Vec<DVec3> = s.problem.poses.iter().map(centre_of).collect();
        let layout = build_layout(&s.problem, &opts, &centres).unwrap();
        let (poses, points) = (&s.problem.poses, &s.problem.points);
        let mut checked = 0;
        for fixed_points in [false, true] {
            let ctx = Ctx {
                obs: &s.problem.observations,
                focal: s.problem.focal_px,
                loss: opts.loss,
                layout: &layout,
                fixed_points,
            };
            let mut ne = NormalEquations::new(&layout, points.len());
            linearize(&ctx, poses, points, &mut ne);
            let mut sc = SchurScratch::new(points.len());
            for lambda in [1e-4, 1.0, 1e3] {
                let step = solve_step(&ctx, &ne, &mut sc, lambda).unwrap();
                let (x, predicted) = dense_step(&ctx, poses, points, lambda);
                let scale = x.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                let mut schur: Vec<f64> = step.cams.iter().flatten().copied().collect();
                schur.extend(step.points.iter().flat_map(|p| p.to_array()));
                assert_eq!(schur.len(), x.len());
                for (k, (a, b)) in schur.iter().zip(&x).enumerate() {
                    assert!(
                        (a - b).abs() <= 1e-9 * scale,
                        "fixed_points {fixed_points}, lambda {lambda}, unknown {k}: {a} vs {b}"
                    );
                }
                assert!(
                    (step.predicted - predicted).abs() <= 1e-9 * predicted.abs(),
                    "{} vs {predicted}",
                    step.predicted
                );
                assert!(step.predicted > 0.0);
                // The anchored centre component does not move.
                let (ab, comp) = layout.anchor.unwrap();
                assert_eq!(step.cams[ab][3 + comp], 0.0);
                checked += 1;
            }
        }
        assert_eq!(checked, 6);
    }
}
