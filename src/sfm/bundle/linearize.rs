//! Linearisation at one estimate: the projection model and its residual,
//! the analytic Jacobians in the `(ω, δc)` parametrisation (and the
//! retraction that applies a step in it), the robust cost, and the
//! IRLS-weighted normal equations in blocks (per pose, per point, per
//! (point, pose) coupling).
//!
//! Split here because this is the only part that knows the camera model
//! and the loss: the Schur solve and the LM loop see blocks of numbers and
//! costs, so a change of projection or parametrisation stays in this file
//! and its finite-difference test.

use glam::{DMat3, DQuat, DVec2, DVec3};
use rayon::prelude::*;

use super::problem::{Ctx, Layout, Observation, Problem};
use crate::geometry::pose::Se3;

/// Observations per partial sum of the cost (fixed, so sums are reproducible).
const EVAL_CHUNK: usize = 2048;

/// `face_from_world` for each face of a rig: `T_face_rig * T_rig_world`.
pub fn face_poses(rig_from_world: &Se3, face_from_rig: &[DMat3]) -> Vec<Se3> {
    face_from_rig
        .iter()
        .map(|f| Se3::from_mat3(*f, DVec3::ZERO) * *rig_from_world)
        .collect()
}

/// Pixel residual of every observation; `None` when the point is behind its
/// face, the residual is not finite, or an index is out of range.
pub fn residuals_px(problem: &Problem) -> Vec<Option<DVec2>> {
    problem
        .observations
        .iter()
        .map(|o| {
            let pose = problem.poses.get(o.pose)?;
            let x = problem.points.get(o.point)?;
            residual(pose, *x, o, problem.focal_px)
        })
        .collect()
}

fn residual(pose: &Se3, x: DVec3, obs: &Observation, focal: f64) -> Option<DVec2> {
    let xf = obs.face_from_rig * pose.transform_point(x);
    if xf.z.is_nan() || xf.z <= 0.0 {
        return None;
    }
    let r = focal * (DVec2::new(xf.x / xf.z, xf.y / xf.z) - obs.xy);
    r.is_finite().then_some(r)
}

/// Residual and its Jacobians for one observation.
pub(super) struct ObsJacobian {
    pub(super) r: DVec2,
    /// d r_k / d(ω, δc), rows k = 0, 1.
    pub(super) pose: [[f64; 6]; 2],
    /// d r_k / d X.
    pub(super) point: [DVec3; 2],
}

/// `rot` is the rotation matrix of `pose`; `masked` zeroes one centre column.
pub(super) fn observation_jacobian(
    pose: &Se3,
    rot: &DMat3,
    x: DVec3,
    obs: &Observation,
    focal: f64,
    masked: Option<usize>,
) -> Option<ObsJacobian> {
    let xr = pose.transform_point(x);
    let xf = obs.face_from_rig * xr;
    if xf.z.is_nan() || xf.z <= 0.0 {
        return None;
    }
    let iz = 1.0 / xf.z;
    let pred = DVec2::new(xf.x * iz, xf.y * iz);
    let r = focal * (pred - obs.xy);
    let s = focal * iz;
    // Rows of d r / d X_rig.
    let ft = obs.face_from_rig.transpose();
    let a = [
        ft * DVec3::new(s, 0.0, -s * pred.x),
        ft * DVec3::new(0.0, s, -s * pred.y),
    ];
    let rt = rot.transpose();
    let mut jp = [DVec3::ZERO; 2];
    let mut jc = [[0.0; 6]; 2];
    for k in 0..2 {
        // X_rig(ω) = exp(ω) X_rig: d/dω (a·X_rig) = X_rig × a.
        let jw = xr.cross(a[k]);
        // X_rig = R (X - C): d/dX = R, d/dC = -R.
        jp[k] = rt * a[k];
        jc[k] = [jw.x, jw.y, jw.z, -jp[k].x, -jp[k].y, -jp[k].z];
        if let Some(m) = masked {
            jc[k][3 + m] = 0.0;
        }
    }
    let finite = r.is_finite() && jp[0].is_finite() && jp[1].is_finite();
    let finite = finite && jc.iter().flatten().all(|v| v.is_finite());
    finite.then_some(ObsJacobian {
        r,
        pose: jc,
        point: jp,
    })
}

/// Rig centre in the world, `C = -Rᵀ t`.
pub(super) fn centre_of(pose: &Se3) -> DVec3 {
    -(pose.rotation.inverse() * pose.translation)
}

/// Apply `δ = (ω, δc)` to a pose given with its centre.
pub(super) fn retract(pose: &Se3, centre: DVec3, d: &[f64; 6]) -> (Se3, DVec3) {
    let dq = DQuat::from_scaled_axis(DVec3::new(d[0], d[1], d[2]));
    let q = (dq * pose.rotation).normalize();
    let c = centre + DVec3::new(d[3], d[4], d[5]);
    (
        Se3 {
            rotation: q,
            translation: -(q * c),
        },
        c,
    )
}

/// Cost evaluation at one estimate.
#[derive(Debug, Clone, Copy)]
pub(super) struct Eval {
    pub(super) cost: f64,
    pub(super) sq: f64,
    pub(super) valid: usize,
    pub(super) behind: usize,
}

impl Eval {
    pub(super) fn rmse(&self) -> f64 {
        if self.valid == 0 {
            0.0
        } else {
            (self.sq / self.valid as f64).sqrt()
        }
    }
}

pub(super) fn evaluate(ctx: &Ctx, poses: &[Se3], points: &[DVec3]) -> Eval {
    let parts: Vec<Eval> = ctx
        .obs
        .par_chunks(EVAL_CHUNK)
        .map(|chunk| {
            let mut e = Eval {
                cost: 0.0,
                sq: 0.0,
                valid: 0,
                behind: 0,
            };
            for o in chunk {
                match residual(&poses[o.pose], points[o.point], o, ctx.focal) {
                    Some(r) => {
                        let s = r.length_squared();
                        e.cost += 0.5 * ctx.loss.evaluate(s).0;
                        e.sq += s;
                        e.valid += 1;
                    }
                    None => e.behind += 1,
                }
            }
            e
        })
        .collect();
    parts.iter().fold(
        Eval {
            cost: 0.0,
            sq: 0.0,
            valid: 0,
            behind: 0,
        },
        |a, b| Eval {
            cost: a.cost + b.cost,
            sq: a.sq + b.sq,
            valid: a.valid + b.valid,
            behind: a.behind + b.behind,
        },
    )
}

/// The undamped normal equations at the current estimate, in blocks; the
/// damping is added by the solve, so a rejected step reuses them.
pub(super) struct NormalEquations {
    /// Coupling `JcᵀWJp` (6×3 row-major) per (point, pose) pair; zero for
    /// fixed poses.
    pub(super) pair_w: Vec<[f64; 18]>,
    /// Whether the pair had an observation in front of its face.
    pub(super) pair_valid: Vec<bool>,
    /// Free-pose blocks `JcᵀWJc` (6×6 row-major) and gradients `JcᵀWr`.
    pub(super) pose_u: Vec<[f64; 36]>,
    pub(super) pose_g: Vec<[f64; 6]>,
    /// Point blocks `JpᵀWJp` (3×3 row-major) and gradients `JpᵀWr`.
    pub(super) point_v: Vec<[f64; 9]>,
    pub(super) point_g: Vec<[f64; 3]>,
}

impl NormalEquations {
    /// Zeroed blocks for `layout`'s pairs and free poses and `n_points`.
    pub(super) fn new(layout: &Layout, n_points: usize) -> Self {
        let nb = layout.free_poses.len();
        NormalEquations {
            pair_w: vec![[0.0; 18]; layout.pair_pose.len()],
            pair_valid: vec![false; layout.pair_pose.len()],
            pose_u: vec![[0.0; 36]; nb],
            pose_g: vec![[0.0; 6]; nb],
            point_v: vec![[0.0; 9]; n_points],
            point_g: vec![[0.0; 3]; n_points],
        }
    }
}

/// Split `s` into consecutive pieces at CSR `starts`.
fn split_csr<'a, T>(mut s: &'a mut [T], starts: &[usize]) -> Vec<&'a mut [T]> {
    let mut out = Vec::with_capacity(starts.len().saturating_sub(1));
    for w in starts.windows(2) {
        let (a, b) = std::mem::take(&mut s).split_at_mut(w[1] - w[0]);
        out.push(a);
        s = b;
    }
    out
}

/// The masked centre component of pose `i`, if it is the scale anchor.
pub(super) fn mask_of(lay: &Layout, i: usize) -> Option<usize> {
    match (lay.block[i], lay.anchor) {
        (Some(b), Some((ab, comp))) if b == ab => Some(comp),
        _ => None,
    }
}

/// Fill the normal equations. Points are processed in parallel (each owns
/// its block and its pairs' couplings); pose blocks are then accumulated per
/// pose, in point order, recomputing the pose Jacobians (cheaper than
/// storing a 6×6 block per pair).
pub(super) fn linearize(ctx: &Ctx, poses: &[Se3], points: &[DVec3], ne: &mut NormalEquations) {
    let lay = ctx.layout;
    let rots: Vec<DMat3> = poses.iter().map(|p| DMat3::from_quat(p.rotation)).collect();
    let w_chunks = split_csr(&mut ne.pair_w, &lay.point_pair_start);
    let valid_chunks = split_csr(&mut ne.pair_valid, &lay.point_pair_start);
    ne.point_v
        .par_iter_mut()
        .zip(ne.point_g.par_iter_mut())
        .zip(w_chunks.into_par_iter().zip(valid_chunks.into_par_iter()))
        .enumerate()
        .for_each(|(j, ((v, g), (pw, pv)))| {
            *v = [0.0; 9];
            *g = [0.0; 3];
            let x = points[j];
            let p0 = lay.point_pair_start[j];
            for (off, (w, valid)) in pw.iter_mut().zip(pv.iter_mut()).enumerate() {
                let p = p0 + off;
                *w = [0.0; 18];
                *valid = false;
                let i = lay.pair_pose[p];
                let free = lay.block[i].is_some();
                let masked = mask_of(lay, i);
                for &o in &lay.obs_order[lay.pair_obs_start[p]..lay.pair_obs_start[p + 1]] {
                    let Some(jac) = observation_jacobian(
                        &poses[i],
                        &rots[i],
                        x,
                        &ctx.obs[o],
                        ctx.focal,
                        masked,
                    ) else {
                        continue;
                    };
                    *valid = true;
                    let (_, wt) = ctx.loss.evaluate(jac.r.length_squared());
                    let r = [jac.r.x, jac.r.y];
                    for (k, &rk) in r.iter().enumerate() {
                        let jp = jac.point[k].to_array();
                        let wr = wt * rk;
                        for a in 0..3 {
                            let wa = wt * jp[a];
                            for b in 0..3 {
                                v[a * 3 + b] += wa * jp[b];
                            }
                            g[a] += wr * jp[a];
                        }
                        if free {
                            let jc = &jac.pose[k];
                            for a in 0..6 {
                                let wa = wt * jc[a];
                                for b in 0..3 {
                                    w[a * 3 + b] += wa * jp[b];
                                }
                            }
                        }
                    }
                }
            }
        });
    ne.pose_u
        .par_iter_mut()
        .zip(ne.pose_g.par_iter_mut())
        .enumerate()
        .for_each(|(bi, (u, g))| {
            let i = lay.free_poses[bi];
            let masked = mask_of(lay, i);
            *u = [0.0; 36];
            *g = [0.0; 6];
            for &p in &lay.pose_pairs[lay.pose_pair_start[i]..lay.pose_pair_start[i + 1]] {
                let x = points[lay.pair_point[p]];
                for &o in &lay.obs_order[lay.pair_obs_start[p]..lay.pair_obs_start[p + 1]] {
                    let Some(jac) = observation_jacobian(
                        &poses[i],
                        &rots[i],
                        x,
                        &ctx.obs[o],
                        ctx.focal,
                        masked,
                    ) else {
                        continue;
                    };
                    let (_, wt) = ctx.loss.evaluate(jac.r.length_squared());
                    let r = [jac.r.x, jac.r.y];
                    for (jc, &rk) in jac.pose.iter().zip(&r) {
                        let wr = wt * rk;
                        for a in 0..6 {
                            let wa = wt * jc[a];
                            for b in a..6 {
                                u[a * 6 + b] += wa * jc[b];
                            }
                            g[a] += wr * jc[a];
                        }
                    }
                }
            }
            for a in 0..6 {
                for b in 0..a {
                    u[a * 6 + b] = u[b * 6 + a];
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::cubemap::Face;
    use crate::sfm::bundle::test_scene::{face_rotations, gauss3, perturb, scene, FOCAL};
    use crate::sfm::bundle::{adjust, BundleOptions};
    use crate::synth::rng::Stream;

    #[test]
    fn jacobians_match_finite_differences() {
        let faces = face_rotations();
        let mut rng = Stream::new(7, 3);
        let mut checked = 0;
        for trial in 0..60 {
            let pose = Se3::new(
                DQuat::from_scaled_axis(gauss3(&mut rng) * 0.8),
                gauss3(&mut rng),
            );
            let centre = centre_of(&pose);
            let x = centre + gauss3(&mut rng).normalize() * rng.uniform(1.0, 6.0);
            let d = pose.transform_point(x);
            let f = faces[Face::for_direction(d).index()];
            let obs = Observation {
                pose: 0,
                point: 0,
                face_from_rig: f,
                xy: DVec2::new(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)),
            };
            let masked = if trial % 2 == 0 {
                Some((trial / 2) % 3)
            } else {
                None
            };
            let rot = DMat3::from_quat(pose.rotation);
            let j = observation_jacobian(&pose, &rot, x, &obs, FOCAL, masked).unwrap();
            let r0 = residual(&pose, x, &obs, FOCAL).unwrap();
            assert!((j.r - r0).length() < 1e-9);
            let h = 1e-6;
            for a in 0..6 {
                let mut dp = [0.0; 6];
                dp[a] = h;
                let (pp, _) = retract(&pose, centre, &dp);
                dp[a] = -h;
                let (pm, _) = retract(&pose, centre, &dp);
                let num = (residual(&pp, x, &obs, FOCAL).unwrap()
                    - residual(&pm, x, &obs, FOCAL).unwrap())
                    / (2.0 * h);
                let expect = if masked == Some(a.wrapping_sub(3)) {
                    DVec2::ZERO
                } else {
                    num
                };
                let ana = DVec2::new(j.pose[0][a], j.pose[1][a]);
                let tol = 1e-5 * (1.0 + num.length());
                assert!(
                    (ana - expect).length() < tol,
                    "pose column {a}: analytic {ana} vs numeric {num}"
                );
                checked += 1;
            }
            for a in 0..3 {
                let mut e = DVec3::ZERO;
                e[a] = h;
                let num = (residual(&pose, x + e, &obs, FOCAL).unwrap()
                    - residual(&pose, x - e, &obs, FOCAL).unwrap())
                    / (2.0 * h);
                let ana = DVec2::new(j.point[0][a], j.point[1][a]);
                assert!(
                    (ana - num).length() < 1e-5 * (1.0 + num.length()),
                    "point column {a}: analytic {ana} vs numeric {num}"
                );
                checked += 1;
            }
        }
        assert_eq!(checked, 60 * 9);
    }

    #[test]
    fn rig_stays_rigid() {
        let faces = face_rotations();
        let mut s = scene(14, 6, 500, 0.5, 0.0);
        perturb(&mut s, 8, 1.0, 0.05, None);
        adjust(&mut s.problem, &BundleOptions::default()).unwrap();
        for pose in &s.problem.poses {
            let fp = face_poses(pose, &faces);
            assert_eq!(fp.len(), 6);
            let c = centre_of(pose);
            let r_rig = DMat3::from_quat(pose.rotation);
            for (f, face) in fp.iter().zip(&faces) {
                assert!((centre_of(f) - c).length() < 1e-12);
                let rel = DMat3::from_quat(f.rotation) * r_rig.transpose();
                let e = (rel - *face).to_cols_array();
                assert!(e.iter().all(|v| v.abs() < 1e-12), "{rel} vs {face}");
            }
        }
        // Projecting with face_from_world gives the same residuals.
        let res = residuals_px(&s.problem);
        for (o, r) in s.problem.observations.iter().zip(&res).step_by(7) {
            let k = faces.iter().position(|f| *f == o.face_from_rig).unwrap();
            let fw = face_poses(&s.problem.poses[o.pose], &faces)[k];
            let xf = fw.transform_point(s.problem.points[o.point]);
            let r2 = FOCAL * (DVec2::new(xf.x / xf.z, xf.y / xf.z) - o.xy);
            assert!((r.unwrap() - r2).length() < 1e-9);
        }
    }
}
