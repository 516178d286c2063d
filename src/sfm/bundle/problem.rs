//! What bundle adjustment solves: the public problem, options and report
//! types, the validation of the input, and the structure derived from it
//! once per call (observations grouped into (point, pose) pairs, the
//! free-pose blocks, the scale anchor) that the other parts index by.
//!
//! Split here because everything in it runs once per call, before the first
//! linearisation, and it is where malformed input is rejected: past
//! `validate` and `build_layout` every index is in range, every quaternion
//! unit and every face rotation proper, so the hot loops check nothing.

use glam::{DMat3, DVec2, DVec3};

use crate::geometry::pose::Se3;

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

/// Limit on the dense reduced camera system (6·2000 = 12000 unknowns).
const MAX_FREE_POSES: usize = 2000;

fn is_rotation(m: &DMat3) -> bool {
    if !m.is_finite() {
        return false;
    }
    let e = m.transpose() * *m - DMat3::IDENTITY;
    e.to_cols_array().iter().all(|v| v.abs() < 1e-6) && (m.determinant() - 1.0).abs() < 1e-6
}

pub(super) fn validate(problem: &Problem, options: &BundleOptions) -> Result<(), String> {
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
pub(super) struct Layout {
    /// Observation indices sorted by (point, pose, index).
    pub(super) obs_order: Vec<usize>,
    /// Per pair (sorted by point, then pose): pose, point, start in `obs_order`.
    pub(super) pair_pose: Vec<usize>,
    pub(super) pair_point: Vec<usize>,
    pub(super) pair_obs_start: Vec<usize>,
    /// Pairs of point j: `point_pair_start[j]..point_pair_start[j + 1]`.
    pub(super) point_pair_start: Vec<usize>,
    /// Pair indices sorted by (pose, point), with CSR starts per pose.
    pub(super) pose_pairs: Vec<usize>,
    pub(super) pose_pair_start: Vec<usize>,
    /// Block index of each free pose.
    pub(super) block: Vec<Option<usize>>,
    pub(super) free_poses: Vec<usize>,
    /// (block, centre component) held by the scale anchor.
    pub(super) anchor: Option<(usize, usize)>,
}

pub(super) fn build_layout(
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

/// What every evaluation of one `adjust` call shares, read-only.
pub(super) struct Ctx<'a> {
    pub(super) obs: &'a [Observation],
    pub(super) focal: f64,
    pub(super) loss: Loss,
    pub(super) layout: &'a Layout,
    pub(super) fixed_points: bool,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sfm::bundle::adjust;
    use crate::sfm::bundle::linearize::residuals_px;
    use crate::sfm::bundle::test_scene::scene;
    use glam::DQuat;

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
}
