//! Rig-aware bundle adjustment: Levenberg–Marquardt over rigid six-face cube
//! rigs and 3D points, with a robust loss and the Schur complement.
//!
//! # Model
//!
//! Every keyframe is one rig of six cube-face pinhole cameras sharing one
//! optical centre. The only per-keyframe unknown is the rig pose
//! `rig_from_world` (`T_rig_world`); each observation carries the constant
//! rotation `face_from_rig` of the face it was measured on, so the rig is
//! rigid by construction. For a point `X`:
//!
//! ```text
//! X_rig  = R X + t                      (rig_from_world)
//! X_face = face_from_rig X_rig
//! r      = focal_px * (X_face.xy / X_face.z - xy)      [pixels]
//! ```
//!
//! An observation is used only while `X_face.z > 0` (and its residual is
//! finite); otherwise it is left out of that evaluation and counted in
//! [`BundleReport::behind_camera`]. A step that would push *more*
//! observations behind their faces than the current estimate has is
//! rejected, so the solver cannot lower the cost by hiding residuals.
//!
//! # Parametrisation
//!
//! A pose is updated by a left-multiplied rotation increment and an additive
//! camera-centre increment, `δ = (ω, δc) ∈ so(3) × R³`:
//!
//! ```text
//! R' = exp(ω) R,   C' = C + δc,   t' = -R' C'      (C = -Rᵀ t, the rig centre in the world)
//! ```
//!
//! Rotating by `exp(ω)` on the left turns the rig about its own centre, so
//! `ω` and `δc` are decoupled, and holding one component of a centre fixed
//! (the scale anchor) is an exact linear constraint. Points are updated
//! additively in the world frame. Jacobians are analytic.
//!
//! # Gauge
//!
//! * `fixed_poses` are held constant, bit for bit (typically keyframe 0).
//!   This fixes rotation and translation of the world.
//! * `scale_anchor = Some(k)`: the component of pose `k`'s *camera centre*
//!   with the largest magnitude relative to the centre of the reference pose
//!   (the fixed pose with the lowest index, or the world origin when no pose
//!   is fixed), chosen once from the initial estimate, is held constant (to
//!   the rounding of converting `C` back to `t = -R C`). With
//!   the reference pose fixed this removes the free similarity scale of
//!   monocular SfM. Without an anchor the scale direction is held only by the
//!   LM damping.
//!
//! # Solver
//!
//! Robust loss by IRLS: with `s = |r|²` the cost is `½ Σ ρ(s)` and every
//! residual is weighted by `ρ'(s)` in the Gauss–Newton normal equations.
//! Marquardt damping adds `λ·clamp(diag H, 1e-6, 1e32)`. The 3×3 point
//! blocks are eliminated (Schur complement) and the dense reduced camera
//! system `(6F)×(6F)` (`F` free poses, at most 2000) is solved by a blocked
//! Cholesky factorisation; a factorisation failure counts as a rejected step
//! (the damping grows). Steps are accepted when the cost falls; `λ` follows
//! Nielsen's rule. The solver stops when an accepted step lowers the cost by
//! less than `function_tolerance` relative, when the predicted decrease of a
//! rejected step is below that, when `λ` exceeds 1e16, or after
//! `max_iterations` attempted steps (each linear solve counts as one).
//!
//! Points seen from a single rig (or from none) are accepted: their depth is
//! then held only by the damping, so they stay finite but can wander along
//! their ray; callers should drop them for best conditioning.
//!
//! # Determinism
//!
//! Parallel work (rayon) writes disjoint outputs; every sum runs in a fixed
//! order (per-pose sums in point order, per-point sums in pose order, costs in
//! fixed observation chunks), so results are bit-identical for any thread
//! count.

use crate::geometry::pose::Se3;
use crate::linalg::{cholesky, cholesky_solve, spd_inverse3};
use glam::{DMat3, DQuat, DVec2, DVec3};
use rayon::prelude::*;

/// One measured point on one face of one rig.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Index into [`Problem::poses`].
    pub pose: usize,
    /// Index into [`Problem::points`].
    pub point: usize,
    /// Constant rotation of the face camera relative to the rig
    /// (`R_face_rig`, the transpose of `Face::rotation_pano_face()`).
    pub face_from_rig: DMat3,
    /// Observed normalised coordinates on that face (`x/z`, `y/z`).
    pub xy: DVec2,
}

/// Robust loss on the pixel residual; the parameter is the scale in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Loss {
    /// `ρ(s) = s`.
    Trivial,
    /// `ρ(s) = s` for `s ≤ δ²`, else `2δ√s − δ²`.
    Huber(f64),
    /// `ρ(s) = c² ln(1 + s / c²)`.
    Cauchy(f64),
}

impl Loss {
    /// `(ρ(s), ρ'(s))` for a squared residual `s` (px²).
    pub fn evaluate(&self, s: f64) -> (f64, f64) {
        match *self {
            Loss::Trivial => (s, 1.0),
            Loss::Huber(d) => {
                if s <= d * d {
                    (s, 1.0)
                } else {
                    let r = s.sqrt();
                    (2.0 * d * r - d * d, d / r)
                }
            }
            Loss::Cauchy(c) => {
                let c2 = c * c;
                let u = s / c2;
                (c2 * u.ln_1p(), 1.0 / (1.0 + u))
            }
        }
    }

    fn is_valid(&self) -> bool {
        match *self {
            Loss::Trivial => true,
            Loss::Huber(v) | Loss::Cauchy(v) => v.is_finite() && v > 0.0,
        }
    }
}

/// Solver settings; see the module documentation for the gauge.
#[derive(Debug, Clone, PartialEq)]
pub struct BundleOptions {
    /// Attempted LM steps (accepted or rejected), i.e. linear solves.
    pub max_iterations: usize,
    pub loss: Loss,
    /// Poses held constant (bit-identical on return).
    pub fixed_poses: Vec<usize>,
    /// Pose whose largest centre component (relative to the reference pose)
    /// is held constant; fixes the scale gauge.
    pub scale_anchor: Option<usize>,
    /// Hold every point constant (motion-only adjustment).
    pub fixed_points: bool,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub function_tolerance: f64,
    /// Initial Marquardt damping, relative to the diagonal of `JᵀJ`.
    pub initial_lambda: f64,
}

impl Default for BundleOptions {
    /// * `max_iterations = 50`: from an SfM initialisation LM usually
    ///   converges in 5–20 steps; 50 bounds the run time.
    /// * `loss = Cauchy(2 px)`: keypoint noise on cube faces is about a
    ///   pixel, so inliers keep a near-quadratic weight (≥ 0.5 within 2 px)
    ///   while gross mismatches (≥ 20 px) get weights below 1 %; Cauchy's
    ///   influence falls off, unlike Huber's, so mismatches barely pull.
    /// * `fixed_poses = [0]`: the first keyframe fixes the rigid gauge.
    /// * `scale_anchor = None`: the caller knows which keyframe has a useful
    ///   baseline; set it for monocular problems.
    /// * `function_tolerance = 1e-6`, `initial_lambda = 1e-4`.
    fn default() -> Self {
        BundleOptions {
            max_iterations: 50,
            loss: Loss::Cauchy(2.0),
            fixed_poses: vec![0],
            scale_anchor: None,
            fixed_points: false,
            function_tolerance: 1e-6,
            initial_lambda: 1e-4,
        }
    }
}

/// Rig poses, points and observations; `adjust` refines poses and points in
/// place.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    /// `rig_from_world` per keyframe.
    pub poses: Vec<Se3>,
    pub points: Vec<DVec3>,
    pub observations: Vec<Observation>,
    /// Focal length in pixels; residuals are `focal_px` × normalised error.
    pub focal_px: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct BundleReport {
    /// Attempted steps (linear solves), accepted or not.
    pub iterations: usize,
    /// Accepted steps.
    pub accepted_steps: usize,
    /// Robust cost `½ Σ ρ(|r|²)` (px²) before and after.
    pub initial_cost: f64,
    pub final_cost: f64,
    /// RMS of the plain residual norms `|r|` (px) over observations in front
    /// of their faces.
    pub initial_rmse_px: f64,
    pub final_rmse_px: f64,
    /// Observations behind their face (or with a non-finite residual) at the
    /// start and at the end; they are excluded from the costs.
    pub initial_behind_camera: usize,
    pub behind_camera: usize,
    pub converged: bool,
    pub termination: String,
}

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

const MIN_DIAGONAL: f64 = 1e-6;
const MAX_DIAGONAL: f64 = 1e32;
const MIN_LAMBDA: f64 = 1e-12;
const MAX_LAMBDA: f64 = 1e16;
/// Limit on the dense reduced camera system (6·2000 = 12000 unknowns).
const MAX_FREE_POSES: usize = 2000;
/// Observations per partial sum of the cost (fixed, so sums are reproducible).
const EVAL_CHUNK: usize = 2048;

fn residual(pose: &Se3, x: DVec3, obs: &Observation, focal: f64) -> Option<DVec2> {
    let xf = obs.face_from_rig * pose.transform_point(x);
    if xf.z.is_nan() || xf.z <= 0.0 {
        return None;
    }
    let r = focal * (DVec2::new(xf.x / xf.z, xf.y / xf.z) - obs.xy);
    r.is_finite().then_some(r)
}

/// Residual and its Jacobians for one observation.
struct ObsJacobian {
    r: DVec2,
    /// d r_k / d(ω, δc), rows k = 0, 1.
    pose: [[f64; 6]; 2],
    /// d r_k / d X.
    point: [DVec3; 2],
}

/// `rot` is the rotation matrix of `pose`; `masked` zeroes one centre column.
fn observation_jacobian(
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
fn centre_of(pose: &Se3) -> DVec3 {
    -(pose.rotation.inverse() * pose.translation)
}

/// Apply `δ = (ω, δc)` to a pose given with its centre.
fn retract(pose: &Se3, centre: DVec3, d: &[f64; 6]) -> (Se3, DVec3) {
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

fn is_rotation(m: &DMat3) -> bool {
    if !m.is_finite() {
        return false;
    }
    let e = m.transpose() * *m - DMat3::IDENTITY;
    e.to_cols_array().iter().all(|v| v.abs() < 1e-6) && (m.determinant() - 1.0).abs() < 1e-6
}

fn validate(problem: &Problem, options: &BundleOptions) -> Result<(), String> {
    if problem.poses.is_empty() {
        return Err("bundle adjustment: no poses".into());
    }
    if problem.points.is_empty() {
        return Err("bundle adjustment: no points".into());
    }
    if problem.observations.is_empty() {
        return Err("bundle adjustment: no observations".into());
    }
    if !(problem.focal_px.is_finite() && problem.focal_px > 0.0) {
        return Err(format!(
            "bundle adjustment: focal_px {} must be finite and positive",
            problem.focal_px
        ));
    }
    for (i, p) in problem.poses.iter().enumerate() {
        let unit = (p.rotation.length() - 1.0).abs() <= 1e-6;
        if !(p.rotation.is_finite() && p.translation.is_finite() && unit) {
            return Err(format!(
                "bundle adjustment: pose {i} is not finite or not a unit quaternion"
            ));
        }
    }
    if let Some(j) = problem.points.iter().position(|x| !x.is_finite()) {
        return Err(format!("bundle adjustment: point {j} is not finite"));
    }
    let (np, nx) = (problem.poses.len(), problem.points.len());
    for (k, o) in problem.observations.iter().enumerate() {
        if o.pose >= np || o.point >= nx {
            return Err(format!(
                "bundle adjustment: observation {k} refers to pose {} / point {} (have {np} / {nx})",
                o.pose, o.point
            ));
        }
        if !o.xy.is_finite() {
            return Err(format!("bundle adjustment: observation {k} is not finite"));
        }
        if !is_rotation(&o.face_from_rig) {
            return Err(format!(
                "bundle adjustment: observation {k}: face_from_rig is not a rotation"
            ));
        }
    }
    if let Some(&f) = options.fixed_poses.iter().find(|&&f| f >= np) {
        return Err(format!(
            "bundle adjustment: fixed pose {f} out of range ({np} poses)"
        ));
    }
    if let Some(a) = options.scale_anchor {
        if a >= np {
            return Err(format!(
                "bundle adjustment: scale anchor {a} out of range ({np} poses)"
            ));
        }
    }
    if !options.loss.is_valid() {
        return Err(format!(
            "bundle adjustment: loss {:?} needs a finite positive scale",
            options.loss
        ));
    }
    if !(options.function_tolerance.is_finite() && options.function_tolerance >= 0.0) {
        return Err("bundle adjustment: function_tolerance must be finite and >= 0".into());
    }
    if !(options.initial_lambda.is_finite() && options.initial_lambda > 0.0) {
        return Err("bundle adjustment: initial_lambda must be finite and > 0".into());
    }
    Ok(())
}

/// Observations grouped into (point, pose) pairs, and the free-pose blocks.
struct Layout {
    /// Observation indices sorted by (point, pose, index).
    obs_order: Vec<usize>,
    /// Per pair (sorted by point, then pose): pose, point, start in `obs_order`.
    pair_pose: Vec<usize>,
    pair_point: Vec<usize>,
    pair_obs_start: Vec<usize>,
    /// Pairs of point j: `point_pair_start[j]..point_pair_start[j + 1]`.
    point_pair_start: Vec<usize>,
    /// Pair indices sorted by (pose, point), with CSR starts per pose.
    pose_pairs: Vec<usize>,
    pose_pair_start: Vec<usize>,
    /// Block index of each free pose.
    block: Vec<Option<usize>>,
    free_poses: Vec<usize>,
    /// (block, centre component) held by the scale anchor.
    anchor: Option<(usize, usize)>,
}

fn build_layout(
    problem: &Problem,
    options: &BundleOptions,
    centres: &[DVec3],
) -> Result<Layout, String> {
    let obs = &problem.observations;
    let (np, nx) = (problem.poses.len(), problem.points.len());
    let mut obs_order: Vec<usize> = (0..obs.len()).collect();
    obs_order.sort_unstable_by_key(|&o| (obs[o].point, obs[o].pose, o));
    let mut pair_pose = Vec::new();
    let mut pair_point = Vec::new();
    let mut pair_obs_start = Vec::new();
    for (idx, &o) in obs_order.iter().enumerate() {
        let (pt, ps) = (obs[o].point, obs[o].pose);
        if pair_point.last() != Some(&pt) || pair_pose.last() != Some(&ps) {
            pair_pose.push(ps);
            pair_point.push(pt);
            pair_obs_start.push(idx);
        }
    }
    pair_obs_start.push(obs_order.len());

    let mut point_pair_start = vec![0usize; nx + 1];
    for &pt in &pair_point {
        point_pair_start[pt + 1] += 1;
    }
    let mut pose_pair_start = vec![0usize; np + 1];
    for &ps in &pair_pose {
        pose_pair_start[ps + 1] += 1;
    }
    for j in 0..nx {
        point_pair_start[j + 1] += point_pair_start[j];
    }
    for i in 0..np {
        pose_pair_start[i + 1] += pose_pair_start[i];
    }
    let mut fill = pose_pair_start.clone();
    let mut pose_pairs = vec![0usize; pair_pose.len()];
    for (p, &ps) in pair_pose.iter().enumerate() {
        pose_pairs[fill[ps]] = p;
        fill[ps] += 1;
    }

    let mut fixed = vec![false; np];
    for &f in &options.fixed_poses {
        fixed[f] = true;
    }
    let mut block = vec![None; np];
    let mut free_poses = Vec::new();
    for i in 0..np {
        if !fixed[i] {
            block[i] = Some(free_poses.len());
            free_poses.push(i);
        }
    }
    if free_poses.len() > MAX_FREE_POSES {
        return Err(format!(
            "bundle adjustment: {} free poses exceed the dense solver's limit of {MAX_FREE_POSES}",
            free_poses.len()
        ));
    }

    let mut anchor = None;
    if let Some(k) = options.scale_anchor {
        if let Some(bk) = block[k] {
            let reference = options
                .fixed_poses
                .iter()
                .min()
                .map_or(DVec3::ZERO, |&r| centres[r]);
            let d = (centres[k] - reference).abs();
            let comp = if d.x >= d.y && d.x >= d.z {
                0
            } else if d.y >= d.z {
                1
            } else {
                2
            };
            if d[comp].is_nan() || d[comp] <= 1e-12 * (1.0 + reference.length()) {
                return Err(format!(
                    "bundle adjustment: scale anchor {k} has the same centre as the reference pose"
                ));
            }
            anchor = Some((bk, comp));
        }
    }

    Ok(Layout {
        obs_order,
        pair_pose,
        pair_point,
        pair_obs_start,
        point_pair_start,
        pose_pairs,
        pose_pair_start,
        block,
        free_poses,
        anchor,
    })
}

struct Ctx<'a> {
    obs: &'a [Observation],
    focal: f64,
    loss: Loss,
    layout: &'a Layout,
    fixed_points: bool,
}

/// Cost evaluation at one estimate.
#[derive(Debug, Clone, Copy)]
struct Eval {
    cost: f64,
    sq: f64,
    valid: usize,
    behind: usize,
}

impl Eval {
    fn rmse(&self) -> f64 {
        if self.valid == 0 {
            0.0
        } else {
            (self.sq / self.valid as f64).sqrt()
        }
    }
}

fn evaluate(ctx: &Ctx, poses: &[Se3], points: &[DVec3]) -> Eval {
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

/// The undamped normal equations at the current estimate, plus scratch.
struct Workspace {
    /// Coupling `JcᵀWJp` (6×3 row-major) per (point, pose) pair; zero for
    /// fixed poses.
    pair_w: Vec<[f64; 18]>,
    /// Whether the pair had an observation in front of its face.
    pair_valid: Vec<bool>,
    /// Free-pose blocks `JcᵀWJc` (6×6 row-major) and gradients `JcᵀWr`.
    pose_u: Vec<[f64; 36]>,
    pose_g: Vec<[f64; 6]>,
    /// Point blocks `JpᵀWJp` (3×3 row-major) and gradients `JpᵀWr`.
    point_v: Vec<[f64; 9]>,
    point_g: Vec<[f64; 3]>,
    vinv: Vec<[f64; 9]>,
    s: Vec<f64>,
    b: Vec<f64>,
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
fn mask_of(lay: &Layout, i: usize) -> Option<usize> {
    match (lay.block[i], lay.anchor) {
        (Some(b), Some((ab, comp))) if b == ab => Some(comp),
        _ => None,
    }
}

/// Fill the normal equations. Points are processed in parallel (each owns
/// its block and its pairs' couplings); pose blocks are then accumulated per
/// pose, in point order, recomputing the pose Jacobians (cheaper than
/// storing a 6×6 block per pair).
fn linearize(ctx: &Ctx, poses: &[Se3], points: &[DVec3], ws: &mut Workspace) {
    let lay = ctx.layout;
    let rots: Vec<DMat3> = poses.iter().map(|p| DMat3::from_quat(p.rotation)).collect();
    let w_chunks = split_csr(&mut ws.pair_w, &lay.point_pair_start);
    let valid_chunks = split_csr(&mut ws.pair_valid, &lay.point_pair_start);
    ws.point_v
        .par_iter_mut()
        .zip(ws.point_g.par_iter_mut())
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
    ws.pose_u
        .par_iter_mut()
        .zip(ws.pose_g.par_iter_mut())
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

fn damping(diag: f64) -> f64 {
    diag.clamp(MIN_DIAGONAL, MAX_DIAGONAL)
}

/// A solved damped step.
struct Step {
    cams: Vec<[f64; 6]>,
    points: Vec<DVec3>,
    /// Decrease of the quadratic model, `½ δᵀ(λDδ − g)`.
    predicted: f64,
}

/// Solve the damped normal equations by the Schur complement; `None` when a
/// factorisation fails.
fn solve_step(ctx: &Ctx, ws: &mut Workspace, lambda: f64) -> Option<Step> {
    let lay = ctx.layout;
    let nb = lay.free_poses.len();
    let n = 6 * nb;
    let fixed_points = ctx.fixed_points;

    if !fixed_points {
        let ok = ws
            .vinv
            .par_iter_mut()
            .zip(ws.point_v.par_iter())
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
        ws.s.clear();
        ws.s.resize(n * n, 0.0);
        ws.b.clear();
        ws.b.resize(n, 0.0);
        let (pair_w, pair_valid) = (&ws.pair_w, &ws.pair_valid);
        let (vinv, point_g) = (&ws.vinv, &ws.point_g);
        let (pose_u, pose_g) = (&ws.pose_u, &ws.pose_g);
        ws.s.par_chunks_mut(6 * n)
            .zip(ws.b.par_chunks_mut(6))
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
                ws.s[r * n + m] = 0.0;
                ws.s[m * n + r] = 0.0;
            }
            ws.s[m * n + m] = 1.0;
            ws.b[m] = 0.0;
        }
        cholesky(&mut ws.s, n).ok()?;
        let mut x = ws.b.clone();
        cholesky_solve(&ws.s, n, &mut x);
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
        for (bi, d) in dc.iter_mut().enumerate() {
            d.copy_from_slice(&x[6 * bi..6 * bi + 6]);
        }
    }

    let mut dp = vec![DVec3::ZERO; if fixed_points { 0 } else { ws.point_v.len() }];
    let mut pred_points = Vec::new();
    if !fixed_points {
        let (pair_w, vinv, point_g, point_v) = (&ws.pair_w, &ws.vinv, &ws.point_g, &ws.point_v);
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
        let u = &ws.pose_u[bi];
        for a in 0..6 {
            predicted += d[a] * (lambda * damping(u[a * 7]) * d[a] - ws.pose_g[bi][a]);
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

/// Refine `problem.poses` and `problem.points` in place.
pub fn adjust(problem: &mut Problem, options: &BundleOptions) -> Result<BundleReport, String> {
    validate(problem, options)?;
    let mut centres: Vec<DVec3> = problem.poses.iter().map(centre_of).collect();
    let layout = build_layout(problem, options, &centres)?;
    let ctx = Ctx {
        obs: &problem.observations,
        focal: problem.focal_px,
        loss: options.loss,
        layout: &layout,
        fixed_points: options.fixed_points,
    };
    let mut poses = problem.poses.clone();
    let mut points = problem.points.clone();
    let initial = evaluate(&ctx, &poses, &points);
    if initial.valid == 0 {
        return Err("bundle adjustment: no observation lies in front of its face".into());
    }
    let mut report = BundleReport {
        iterations: 0,
        accepted_steps: 0,
        initial_cost: initial.cost,
        final_cost: initial.cost,
        initial_rmse_px: initial.rmse(),
        final_rmse_px: initial.rmse(),
        initial_behind_camera: initial.behind,
        behind_camera: initial.behind,
        converged: false,
        termination: String::new(),
    };
    let nb = layout.free_poses.len();
    if nb == 0 && options.fixed_points {
        report.converged = true;
        report.termination = "nothing to optimise: all poses and points are fixed".into();
        return Ok(report);
    }

    let mut ws = Workspace {
        pair_w: vec![[0.0; 18]; layout.pair_pose.len()],
        pair_valid: vec![false; layout.pair_pose.len()],
        pose_u: vec![[0.0; 36]; nb],
        pose_g: vec![[0.0; 6]; nb],
        point_v: vec![[0.0; 9]; points.len()],
        point_g: vec![[0.0; 3]; points.len()],
        vinv: vec![[0.0; 9]; points.len()],
        s: Vec::new(),
        b: Vec::new(),
    };
    let mut current = initial;
    let mut lambda = options.initial_lambda;
    let mut nu = 2.0;
    let tol = options.function_tolerance;
    linearize(&ctx, &poses, &points, &mut ws);
    let mut termination = None;
    while report.iterations < options.max_iterations {
        if current.cost == 0.0 {
            report.converged = true;
            termination = Some("zero cost".to_string());
            break;
        }
        report.iterations += 1;
        let accepted = match solve_step(&ctx, &mut ws, lambda) {
            None => None,
            Some(step) => {
                let mut cand_poses = poses.clone();
                let mut cand_centres = centres.clone();
                for (bi, d) in step.cams.iter().enumerate() {
                    let i = layout.free_poses[bi];
                    let (p, c) = retract(&poses[i], centres[i], d);
                    cand_poses[i] = p;
                    cand_centres[i] = c;
                }
                let cand_points: Vec<DVec3> = if options.fixed_points {
                    points.clone()
                } else {
                    points
                        .iter()
                        .zip(&step.points)
                        .map(|(x, d)| *x + *d)
                        .collect()
                };
                let e = evaluate(&ctx, &cand_poses, &cand_points);
                let actual = current.cost - e.cost;
                let ok = e.cost.is_finite()
                    && e.behind <= current.behind
                    && actual > 0.0
                    && step.predicted > 0.0;
                if ok {
                    Some((
                        cand_poses,
                        cand_centres,
                        cand_points,
                        e,
                        actual / step.predicted,
                    ))
                } else {
                    if step.predicted <= tol * current.cost {
                        report.converged = true;
                        termination =
                            Some("predicted cost decrease below function_tolerance".to_string());
                        break;
                    }
                    None
                }
            }
        };
        match accepted {
            Some((p, c, x, e, rho)) => {
                let old = current.cost;
                poses = p;
                centres = c;
                points = x;
                current = e;
                report.accepted_steps += 1;
                lambda =
                    (lambda * (1.0 / 3.0f64).max(1.0 - (2.0 * rho - 1.0).powi(3))).max(MIN_LAMBDA);
                nu = 2.0;
                if old - current.cost <= tol * old {
                    report.converged = true;
                    termination =
                        Some("relative cost decrease below function_tolerance".to_string());
                    break;
                }
                linearize(&ctx, &poses, &points, &mut ws);
            }
            None => {
                lambda *= nu;
                nu *= 2.0;
                if lambda > MAX_LAMBDA {
                    termination = Some("damping exceeded its limit (no decrease found)".into());
                    break;
                }
            }
        }
    }
    report.termination = termination.unwrap_or_else(|| "maximum iterations reached".into());
    report.final_cost = current.cost;
    report.final_rmse_px = current.rmse();
    report.behind_camera = current.behind;
    problem.poses = poses;
    problem.points = points;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::cubemap::Face;
    use crate::synth::rng::{normal, Stream};

    const FOCAL: f64 = 256.0;

    fn face_rotations() -> [DMat3; 6] {
        Face::ALL.map(|f| f.rotation_pano_face().transpose())
    }

    struct Scene {
        truth_poses: Vec<Se3>,
        truth_points: Vec<DVec3>,
        problem: Problem,
        outlier: Vec<bool>,
    }

    fn gauss(s: &mut Stream) -> f64 {
        normal(s.next_u64())
    }

    fn gauss3(s: &mut Stream) -> DVec3 {
        DVec3::new(gauss(s), gauss(s), gauss(s))
    }

    /// Rig path with turns; points around it; each point observed from every
    /// rig within `range` m, on the face its direction selects.
    fn scene(
        seed: u64,
        n_poses: usize,
        n_points: usize,
        noise_px: f64,
        outlier_frac: f64,
    ) -> Scene {
        let faces = face_rotations();
        let mut rng = Stream::new(seed, 1);
        let truth_poses: Vec<Se3> = (0..n_poses)
            .map(|k| {
                let kf = k as f64;
                let centre = DVec3::new(0.6 * kf, 0.05 * kf.sin(), 0.4 * (0.7 * kf).sin());
                let rot =
                    DQuat::from_rotation_y(0.3 * kf) * DQuat::from_rotation_x(0.05 * kf.sin());
                Se3::new(rot, centre).inverse()
            })
            .collect();
        let centres: Vec<DVec3> = truth_poses.iter().map(centre_of).collect();
        let mut truth_points = Vec::new();
        while truth_points.len() < n_points {
            let x = DVec3::new(
                rng.uniform(-4.0, 0.6 * n_poses as f64 + 4.0),
                rng.uniform(-2.5, 2.5),
                rng.uniform(-5.0, 5.0),
            );
            if centres.iter().all(|c| (x - *c).length() > 1.5) {
                truth_points.push(x);
            }
        }
        let mut observations = Vec::new();
        let mut outlier = Vec::new();
        for (j, x) in truth_points.iter().enumerate() {
            for (i, pose) in truth_poses.iter().enumerate() {
                if (*x - centres[i]).length() > 9.0 {
                    continue;
                }
                let d = pose.transform_point(*x);
                let f = faces[Face::for_direction(d).index()];
                let xf = f * d;
                let mut xy = DVec2::new(xf.x / xf.z, xf.y / xf.z);
                xy += DVec2::new(gauss(&mut rng), gauss(&mut rng)) * (noise_px / FOCAL);
                let bad = rng.chance(outlier_frac);
                if bad {
                    let ang = rng.uniform(0.0, std::f64::consts::TAU);
                    let mag = rng.uniform(20.0, 60.0) / FOCAL;
                    xy += DVec2::new(ang.cos(), ang.sin()) * mag;
                }
                outlier.push(bad);
                observations.push(Observation {
                    pose: i,
                    point: j,
                    face_from_rig: f,
                    xy,
                });
            }
        }
        Scene {
            problem: Problem {
                poses: truth_poses.clone(),
                points: truth_points.clone(),
                observations,
                focal_px: FOCAL,
            },
            truth_poses,
            truth_points,
            outlier,
        }
    }

    /// Perturb all poses but the first by ~`deg`° / ~`metres`, points by ~`metres`;
    /// the anchored centre component of `anchor` is reset to the truth.
    fn perturb(s: &mut Scene, seed: u64, deg: f64, metres: f64, anchor: Option<(usize, usize)>) {
        let mut rng = Stream::new(seed, 2);
        let sd = 1.0 / 3f64.sqrt();
        for (i, p) in s.problem.poses.iter_mut().enumerate() {
            if i == 0 {
                continue;
            }
            let w = gauss3(&mut rng) * (deg.to_radians() * sd);
            let mut c = centre_of(p) + gauss3(&mut rng) * (metres * sd);
            if let Some((a, comp)) = anchor {
                if a == i {
                    c[comp] = centre_of(&s.truth_poses[i])[comp];
                }
            }
            let q = (DQuat::from_scaled_axis(w) * p.rotation).normalize();
            *p = Se3 {
                rotation: q,
                translation: -(q * c),
            };
        }
        for x in s.problem.points.iter_mut() {
            *x += gauss3(&mut rng) * (metres * sd);
        }
    }

    /// (max rotation error in degrees, max centre error in metres).
    fn pose_error(est: &[Se3], truth: &[Se3]) -> (f64, f64) {
        est.iter()
            .zip(truth)
            .fold((0.0f64, 0.0f64), |(r, t), (e, g)| {
                let dr = e.rotation.angle_between(g.rotation).to_degrees();
                let dt = (centre_of(e) - centre_of(g)).length();
                (r.max(dr), t.max(dt))
            })
    }

    fn largest_component(d: DVec3) -> usize {
        let a = d.abs();
        if a.x >= a.y && a.x >= a.z {
            0
        } else if a.y >= a.z {
            1
        } else {
            2
        }
    }

    fn gauge_options(s: &Scene, loss: Loss) -> (BundleOptions, (usize, usize)) {
        let k = s.truth_poses.len() - 1;
        let comp = largest_component(centre_of(&s.truth_poses[k]) - centre_of(&s.truth_poses[0]));
        (
            BundleOptions {
                loss,
                fixed_poses: vec![0],
                scale_anchor: Some(k),
                ..BundleOptions::default()
            },
            (k, comp),
        )
    }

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
    fn loss_weights_are_derivatives() {
        for loss in [Loss::Trivial, Loss::Huber(1.5), Loss::Cauchy(2.0)] {
            for s in [0.01, 0.5, 2.0, 2.3, 9.0, 400.0] {
                let h = 1e-6 * s;
                let num = (loss.evaluate(s + h).0 - loss.evaluate(s - h).0) / (2.0 * h);
                let (_, w) = loss.evaluate(s);
                assert!((num - w).abs() < 1e-6, "{loss:?} at {s}: {w} vs {num}");
            }
        }
        // Continuous at the Huber knee.
        let (a, _) = Loss::Huber(1.5).evaluate(2.25 - 1e-12);
        let (b, _) = Loss::Huber(1.5).evaluate(2.25 + 1e-12);
        assert!((a - b).abs() < 1e-9);
    }

    #[test]
    fn recovers_poses_from_perturbed_start() {
        let mut s = scene(11, 8, 1000, 0.5, 0.0);
        let (mut opts, anchor) = gauge_options(&s, Loss::Trivial);
        perturb(&mut s, 5, 1.0, 0.05, Some(anchor));
        let (r0, t0) = pose_error(&s.problem.poses, &s.truth_poses);
        assert!(r0 > 0.5 && t0 > 0.03, "perturbation too small: {r0} {t0}");
        opts.function_tolerance = 1e-10;
        let report = adjust(&mut s.problem, &opts).unwrap();
        let n_obs = s.problem.observations.len() as f64;
        let params = 3.0 * s.truth_points.len() as f64 + 6.0 * 7.0 - 1.0;
        let expected = (0.5 * (1.0 - params / (2.0 * n_obs))).sqrt();
        let (r1, t1) = pose_error(&s.problem.poses, &s.truth_poses);
        eprintln!("{report:?}\nexpected rmse {expected:.4}; pose error {r1:.5} deg {t1:.5} m");
        assert!(report.initial_rmse_px > 5.0);
        assert!(
            (report.final_rmse_px - expected).abs() < 0.05,
            "rmse {} vs expected {expected}",
            report.final_rmse_px
        );
        assert!(report.converged, "{}", report.termination);
        assert_eq!(report.behind_camera, 0);
        assert!(r1 < 0.05, "rotation error {r1} deg");
        assert!(t1 < 0.01, "centre error {t1} m");
        // Points: median error, over all points (far ones, seen from two or
        // three close rigs, are poorly triangulated by nature).
        let mut pt_err: Vec<f64> = s
            .problem
            .points
            .iter()
            .zip(&s.truth_points)
            .map(|(a, b)| (*a - *b).length())
            .collect();
        pt_err.sort_by(f64::total_cmp);
        let (median, p90) = (pt_err[pt_err.len() / 2], pt_err[pt_err.len() * 9 / 10]);
        eprintln!(
            "point error median {median:.4} p90 {p90:.4} max {:.4}",
            pt_err.last().unwrap()
        );
        assert!(median < 0.02 && p90 < 0.06, "point error {median} {p90}");
        // The same minimum as when starting from the truth.
        let mut from_truth = s.problem.clone();
        from_truth.poses = s.truth_poses.clone();
        from_truth.points = s.truth_points.clone();
        adjust(&mut from_truth, &opts).unwrap();
        let (dr, dt) = pose_error(&s.problem.poses, &from_truth.poses);
        let dx = s
            .problem
            .points
            .iter()
            .zip(&from_truth.points)
            .map(|(a, b)| (*a - *b).length())
            .fold(0.0, f64::max);
        eprintln!("vs start from truth: {dr:e} deg {dt:e} m, points {dx:e} m");
        assert!(dr < 1e-4 && dt < 1e-5 && dx < 1e-3, "{dr} {dt} {dx}");
        // The anchored component is held (to the rounding of t = -R C).
        let (k, comp) = anchor;
        let held = centre_of(&s.problem.poses[k])[comp] - centre_of(&s.truth_poses[k])[comp];
        assert!(held.abs() < 1e-12, "anchor moved by {held}");
    }

    #[test]
    fn fixed_poses_are_bit_identical() {
        let mut s = scene(12, 6, 500, 0.5, 0.0);
        perturb(&mut s, 6, 1.0, 0.05, None);
        let before = s.problem.poses.clone();
        let opts = BundleOptions {
            fixed_poses: vec![0, 3],
            scale_anchor: Some(5),
            ..BundleOptions::default()
        };
        let report = adjust(&mut s.problem, &opts).unwrap();
        assert!(report.final_cost < report.initial_cost);
        for (i, (after, before)) in s.problem.poses.iter().zip(&before).enumerate() {
            let same = after.rotation.to_array().map(f64::to_bits)
                == before.rotation.to_array().map(f64::to_bits)
                && after.translation.to_array().map(f64::to_bits)
                    == before.translation.to_array().map(f64::to_bits);
            assert_eq!(same, i == 0 || i == 3, "pose {i}");
        }
        // Motion-only: points stay put.
        let points = s.problem.points.clone();
        let opts = BundleOptions {
            fixed_points: true,
            ..opts
        };
        adjust(&mut s.problem, &opts).unwrap();
        assert_eq!(points, s.problem.points);
    }

    #[test]
    fn robust_loss_resists_outliers() {
        let run = |loss: Loss| {
            let mut s = scene(13, 8, 800, 0.5, 0.1);
            let (opts, anchor) = gauge_options(&s, loss);
            perturb(&mut s, 7, 1.0, 0.05, Some(anchor));
            let report = adjust(&mut s.problem, &opts).unwrap();
            let err = pose_error(&s.problem.poses, &s.truth_poses);
            // RMSE of the inliers only.
            let res = residuals_px(&s.problem);
            let (sum, cnt) = res
                .iter()
                .zip(&s.outlier)
                .filter(|(_, &o)| !o)
                .fold((0.0, 0), |(a, c), (r, _)| {
                    (a + r.unwrap().length_squared(), c + 1)
                });
            let frac = s.outlier.iter().filter(|&&o| o).count() as f64 / s.outlier.len() as f64;
            assert!((0.07..0.13).contains(&frac));
            eprintln!("{loss:?}: {report:?} err {err:?}");
            (err, (sum / cnt as f64).sqrt())
        };
        let (trivial, trivial_rmse) = run(Loss::Trivial);
        for loss in [Loss::Cauchy(2.0), Loss::Huber(1.0)] {
            let (robust, robust_rmse) = run(loss);
            assert!(
                robust.0 < 0.3 * trivial.0 && robust.1 < 0.3 * trivial.1,
                "{loss:?}: {robust:?} vs trivial {trivial:?}"
            );
            assert!(robust.0 < 0.05 && robust.1 < 0.01, "{loss:?}: {robust:?}");
            assert!(
                robust_rmse < 0.8 && robust_rmse < trivial_rmse,
                "{robust_rmse}"
            );
        }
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

    fn bits(p: &Problem) -> Vec<u64> {
        let mut v = Vec::new();
        for q in &p.poses {
            v.extend(q.rotation.to_array().map(f64::to_bits));
            v.extend(q.translation.to_array().map(f64::to_bits));
        }
        for x in &p.points {
            v.extend(x.to_array().map(f64::to_bits));
        }
        v
    }

    #[test]
    fn deterministic_across_runs_and_thread_counts() {
        let mut s = scene(15, 7, 600, 0.5, 0.05);
        let (opts, anchor) = gauge_options(&s, Loss::Cauchy(2.0));
        perturb(&mut s, 9, 1.0, 0.05, Some(anchor));
        let run = |threads: usize| {
            let mut p = s.problem.clone();
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let rep = pool.install(|| adjust(&mut p, &opts)).unwrap();
            (bits(&p), rep)
        };
        let (a, ra) = run(1);
        let (b, rb) = run(3);
        let (c, rc) = run(3);
        assert!(ra.accepted_steps > 0);
        assert_eq!(a, b);
        assert_eq!(b, c);
        assert_eq!(ra, rb);
        assert_eq!(rb, rc);
    }

    #[test]
    fn bad_input_is_an_error() {
        let s = scene(16, 4, 60, 0.5, 0.0);
        let opts = BundleOptions::default();
        let check = |p: Problem, o: &BundleOptions, what: &str| {
            let mut p = p;
            let r = adjust(&mut p, o);
            assert!(r.is_err(), "{what} accepted: {r:?}");
        };
        let good = s.problem.clone();
        assert!(adjust(&mut good.clone(), &opts).is_ok());

        let mut p = good.clone();
        p.poses.clear();
        check(p, &opts, "no poses");
        let mut p = good.clone();
        p.points.clear();
        check(p, &opts, "no points");
        let mut p = good.clone();
        p.observations.clear();
        check(p, &opts, "no observations");
        let mut p = good.clone();
        p.focal_px = 0.0;
        check(p, &opts, "zero focal");
        let mut p = good.clone();
        p.focal_px = f64::NAN;
        check(p, &opts, "nan focal");
        let mut p = good.clone();
        p.observations[3].pose = 99;
        check(p, &opts, "pose index");
        let mut p = good.clone();
        p.observations[3].point = 9999;
        check(p, &opts, "point index");
        let mut p = good.clone();
        p.points[2].y = f64::INFINITY;
        check(p, &opts, "inf point");
        let mut p = good.clone();
        p.poses[1].translation.x = f64::NAN;
        check(p, &opts, "nan pose");
        let mut p = good.clone();
        p.poses[1].rotation = DQuat::from_xyzw(0.0, 0.0, 0.0, 2.0);
        check(p, &opts, "non-unit quaternion");
        let mut p = good.clone();
        p.observations[0].xy.x = f64::NAN;
        check(p, &opts, "nan observation");
        let mut p = good.clone();
        p.observations[0].face_from_rig = DMat3::from_diagonal(DVec3::new(1.0, 1.0, -1.0));
        check(p, &opts, "reflection face");
        let mut p = good.clone();
        for o in p.observations.iter_mut() {
            o.face_from_rig = DMat3::from_diagonal(DVec3::new(-1.0, 1.0, -1.0)) * o.face_from_rig;
        }
        check(p, &opts, "every observation behind its face");
        let o = |f: fn(&mut BundleOptions)| {
            let mut o = BundleOptions::default();
            f(&mut o);
            o
        };
        check(good.clone(), &o(|o| o.fixed_poses = vec![7]), "fixed index");
        check(
            good.clone(),
            &o(|o| o.scale_anchor = Some(4)),
            "anchor index",
        );
        check(
            good.clone(),
            &o(|o| o.loss = Loss::Cauchy(0.0)),
            "cauchy scale",
        );
        check(
            good.clone(),
            &o(|o| o.loss = Loss::Huber(f64::NAN)),
            "huber scale",
        );
        check(good.clone(), &o(|o| o.initial_lambda = 0.0), "lambda");
        check(
            good.clone(),
            &o(|o| o.function_tolerance = -1.0),
            "tolerance",
        );
        // An anchor on the reference centre cannot fix the scale.
        let mut p = good.clone();
        p.poses[2] = Se3::new(DQuat::from_rotation_z(0.3), DVec3::ZERO) * p.poses[0];
        check(p, &o(|o| o.scale_anchor = Some(2)), "anchor at reference");

        // residuals_px never panics on bad indices.
        let mut p = good.clone();
        p.observations[0].pose = 99;
        p.observations[1].point = 9999;
        let r = residuals_px(&p);
        assert!(r[0].is_none() && r[1].is_none() && r[2].is_some());
    }

    #[test]
    fn behind_face_and_single_view_points_stay_finite() {
        let mut s = scene(17, 5, 300, 0.5, 0.0);
        perturb(&mut s, 10, 0.5, 0.03, None);
        // Put a few observations on the opposite face: behind it.
        let flip = DMat3::from_diagonal(DVec3::new(-1.0, 1.0, -1.0));
        for o in s.problem.observations.iter_mut().step_by(50) {
            o.face_from_rig = flip * o.face_from_rig;
        }
        let flipped = s.problem.observations.iter().step_by(50).count();
        // Points seen by one rig only, and one point nobody sees.
        let faces = face_rotations();
        let base = s.problem.points.len();
        for k in 0..20 {
            let pose = s.problem.poses[k % 5];
            let d = DVec3::new((k as f64).cos(), 0.3, (k as f64).sin()) * 3.0;
            let x = pose.inverse().transform_point(d);
            let f = faces[Face::for_direction(d).index()];
            let xf = f * d;
            s.problem.points.push(x + DVec3::splat(0.02));
            s.problem.observations.push(Observation {
                pose: k % 5,
                point: base + k,
                face_from_rig: f,
                xy: DVec2::new(xf.x / xf.z, xf.y / xf.z),
            });
        }
        s.problem.points.push(DVec3::new(1.0, 2.0, 3.0));
        let opts = BundleOptions {
            scale_anchor: Some(4),
            ..BundleOptions::default()
        };
        let report = adjust(&mut s.problem, &opts).unwrap();
        assert_eq!(report.initial_behind_camera, flipped);
        assert!(report.behind_camera <= flipped);
        assert!(report.final_rmse_px.is_finite() && report.final_rmse_px < 1.0);
        assert!(s.problem.points.iter().all(|x| x.is_finite()));
        assert!(s
            .problem
            .poses
            .iter()
            .all(|p| p.rotation.is_finite() && p.translation.is_finite()));
        assert_eq!(*s.problem.points.last().unwrap(), DVec3::new(1.0, 2.0, 3.0));
        let res = residuals_px(&s.problem);
        assert_eq!(
            res.iter().filter(|r| r.is_none()).count(),
            report.behind_camera
        );
        assert!(res.iter().flatten().all(|r| r.is_finite()));
    }
}
