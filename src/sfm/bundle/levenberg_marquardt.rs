//! The Levenberg–Marquardt loop: validate and evaluate the start, then
//! repeatedly solve a damped step, try it and keep it if the cost falls
//! without pushing more observations behind their faces, with Nielsen's
//! rule for the damping; the stop tests, and the report.
//!
//! Split here because this is the only part with state across steps (the
//! estimate, the rig centres, `λ`, `ν`): the others are functions of one
//! estimate, so the whole adjustment's control flow reads in one place.

use glam::DVec3;

use super::linearize::{centre_of, evaluate, linearize, retract, NormalEquations};
use super::problem::{build_layout, validate, BundleOptions, BundleReport, Ctx, Problem};
use super::schur::{solve_step, SchurScratch};

/// The damping never falls below `MIN_LAMBDA`, so every point block keeps a
/// positive diagonal; above `MAX_LAMBDA` the step is a vanishing multiple of
/// the gradient and the loop stops: no decrease can be found.
const MIN_LAMBDA: f64 = 1e-12;
const MAX_LAMBDA: f64 = 1e16;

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

    let mut normal = NormalEquations::new(&layout, points.len());
    let mut scratch = SchurScratch::new(points.len());
    let mut current = initial;
    let mut lambda = options.initial_lambda;
    let mut nu = 2.0;
    let tol = options.function_tolerance;
    linearize(&ctx, &poses, &points, &mut normal);
    let mut termination = None;
    while report.iterations < options.max_iterations {
        if current.cost == 0.0 {
            report.converged = true;
            termination = Some("zero cost".to_string());
            break;
        }
        report.iterations += 1;
        let accepted = match solve_step(&ctx, &normal, &mut scratch, lambda) {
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
                linearize(&ctx, &poses, &points, &mut normal);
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
    use crate::sfm::bundle::test_scene::{
        face_rotations, gauge_options, perturb, pose_error, scene,
    };
    use crate::sfm::bundle::{residuals_px, Loss, Observation};
    use glam::{DMat3, DVec2};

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
