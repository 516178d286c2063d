#![allow(clippy::needless_range_loop)] // matrix code reads best indexed

//! Seeded, deterministic RANSAC shared by the spherical SfM solvers
//! (essential matrix, P3P), plus the small refinement they share
//! (Levenberg-Marquardt on a few unknowns; its linear algebra, and the SVD
//! the solvers use, are in [`crate::linalg`]).
//!
//! Determinism: sample `j` of iteration `i` is drawn from
//! `hash3(seed, i, j)`, hypotheses of a batch may be fitted and scored in
//! parallel, but they are folded into the running best strictly in
//! iteration order, and the adaptive stop is checked at every iteration of
//! that fold. The result is therefore bit-identical to a plain sequential
//! loop, whatever the thread count or scheduling.

use glam::{DMat3, DVec3};
use rayon::prelude::*;

use crate::linalg::solve_well_conditioned;
use crate::synth::rng::{hash3, unit};

/// Parameters of a robust fit. All errors are angles in radians, measured on
/// the unit sphere, so one threshold serves every camera model of the rig.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RansacParams {
    /// Inlier threshold on the model's angular error (rad).
    pub max_error_rad: f64,
    /// Hypotheses always drawn, even when an early model looks perfect: a
    /// guard against a lucky but wrong first sample stopping the search.
    pub min_iterations: usize,
    /// Hard cap on hypotheses (bounds the run time on hopeless inputs).
    pub max_iterations: usize,
    /// Probability that at least one all-inlier sample was drawn, used for
    /// the adaptive stop (see [`required_iterations`]).
    pub confidence: f64,
    /// Seed of the counter-based sampler.
    pub seed: u64,
}

impl Default for RansacParams {
    /// * `max_error_rad = 4e-3` (0.23 deg): about 1 px on a 90 deg cube face
    ///   of 512 px (f = 256 px), or 1.3 px on a 2048 px wide equirectangular
    ///   image. That is ~8 sigma of a 0.5 mrad feature noise, and a random
    ///   (outlier) bearing falls within it of a given epipolar great circle
    ///   with probability ~0.4 %.
    /// * `min_iterations = 100`, `max_iterations = 5000`: with 8-point
    ///   samples, 5000 draws still find a clean sample at 0.999 confidence
    ///   for inlier ratios down to ~0.45.
    /// * `confidence = 0.999`, `seed = 0`.
    fn default() -> Self {
        RansacParams {
            max_error_rad: 4e-3,
            min_iterations: 100,
            max_iterations: 5000,
            confidence: 0.999,
            seed: 0,
        }
    }
}

/// `k` distinct indices in `0..n`, a uniformly random k-subset drawn from
/// `hash3(seed, iteration, j)` (Floyd's algorithm: exactly `k` draws, no
/// rejection loop, so the cost is fixed and the stream never runs dry).
///
/// Panics if `k > n`.
pub fn sample_indices(n: usize, k: usize, seed: u64, iteration: u64) -> Vec<usize> {
    assert!(k <= n, "cannot draw {k} distinct indices out of {n}");
    let mut out: Vec<usize> = Vec::with_capacity(k);
    for (draw, j) in (n - k..n).enumerate() {
        let r = unit(hash3(seed, iteration, draw as u64));
        let t = ((r * (j + 1) as f64) as usize).min(j);
        out.push(if out.contains(&t) { j } else { t });
    }
    out
}

/// Iterations needed so that, with probability `confidence`, at least one
/// sample of `sample_size` points is outlier-free when a share
/// `inlier_ratio` of the data are inliers: `log(1-p) / log(1-w^s)`.
///
/// Returns 0 for `confidence <= 0`, 1 when every point is an inlier and
/// `usize::MAX` when no inlier-free draw is possible (`w <= 0` or `p >= 1`);
/// callers clamp the result to their iteration bounds.
pub fn required_iterations(inlier_ratio: f64, sample_size: usize, confidence: f64) -> usize {
    if confidence.is_nan() || confidence <= 0.0 {
        return 0;
    }
    if inlier_ratio.is_nan() || inlier_ratio <= 0.0 || confidence >= 1.0 {
        return usize::MAX;
    }
    if inlier_ratio >= 1.0 || sample_size == 0 {
        return 1;
    }
    let clean = inlier_ratio.powi(sample_size as i32);
    // ln_1p keeps precision when w^s is tiny (many outliers, large samples).
    let denom = (-clean).ln_1p();
    if denom >= 0.0 {
        return usize::MAX;
    }
    let k = ((1.0 - confidence).ln() / denom).ceil();
    if k >= usize::MAX as f64 {
        usize::MAX
    } else {
        (k as usize).max(1)
    }
}

/// The best hypothesis of a [`ransac`] run.
#[derive(Debug, Clone)]
pub struct RansacOutcome<M> {
    pub model: M,
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// MSAC cost `sum min(e^2, tau^2)` over all data; breaks ties in the
    /// inlier count (the model that fits its inliers more tightly wins).
    pub cost: f64,
    /// Hypothesis draws made before the adaptive stop.
    pub iterations: usize,
}

/// Hypotheses fitted (in parallel) before they are folded, in order, into
/// the running best. Only affects how much work past the stop is wasted.
const BATCH: usize = 32;

/// Generic seeded RANSAC over `n` data with minimal samples of
/// `sample_size`. `fit` maps sample indices to zero or more candidate models
/// (P3P yields up to four; an empty vector marks a degenerate sample, which
/// still counts as an iteration so the loop always ends); `error(model, i)`
/// is datum `i`'s error, an inlier when `<= params.max_error_rad`.
///
/// Scoring is by inlier count, ties broken by the lower MSAC cost, and then
/// by the earlier hypothesis (first iteration, then first candidate), so the
/// winner is a pure function of the inputs and the seed. The number of
/// iterations adapts to the best inlier ratio seen
/// ([`required_iterations`]), clamped to `[min_iterations, max_iterations]`.
/// Returns `None` when `n < sample_size`, `sample_size == 0`, or no sample
/// produced a model with at least one inlier.
pub fn ransac<M, F, E>(
    n: usize,
    sample_size: usize,
    params: &RansacParams,
    fit: F,
    error: E,
) -> Option<RansacOutcome<M>>
where
    M: Send,
    F: Fn(&[usize]) -> Vec<M> + Sync,
    E: Fn(&M, usize) -> f64 + Sync,
{
    if sample_size == 0 || n < sample_size {
        return None;
    }
    let tau = params.max_error_rad;
    let score = |m: &M| -> (usize, f64) {
        let mut count = 0;
        let mut cost = 0.0;
        for i in 0..n {
            let e = error(m, i);
            if e <= tau {
                count += 1;
                cost += e * e;
            } else {
                cost += tau * tau; // also where e is NaN
            }
        }
        (count, cost)
    };
    let better = |a: (usize, f64), b: (usize, f64)| a.0 > b.0 || (a.0 == b.0 && a.1 < b.1);

    let max_it = params.max_iterations.max(1);
    let min_it = params.min_iterations.min(max_it);
    let mut target = max_it;
    let mut best: Option<(M, usize, f64)> = None;
    let mut it = 0usize;
    while it < target {
        let end = (it + BATCH).min(target);
        let batch: Vec<Option<(M, usize, f64)>> = (it..end)
            .into_par_iter()
            .map(|iteration| {
                let idx = sample_indices(n, sample_size, params.seed, iteration as u64);
                let mut local: Option<(M, usize, f64)> = None;
                for m in fit(&idx) {
                    let s = score(&m);
                    if local.as_ref().is_none_or(|l| better(s, (l.1, l.2))) {
                        local = Some((m, s.0, s.1));
                    }
                }
                local
            })
            .collect();
        for cand in batch {
            if it >= target {
                break; // the sequential loop would have stopped here
            }
            it += 1;
            let Some(c) = cand else { continue };
            if c.1 == 0
                || best
                    .as_ref()
                    .is_some_and(|b| !better((c.1, c.2), (b.1, b.2)))
            {
                continue;
            }
            let need = required_iterations(c.1 as f64 / n as f64, sample_size, params.confidence);
            target = need.clamp(min_it, max_it);
            best = Some(c);
        }
    }
    let (model, num_inliers, cost) = best?;
    let inliers: Vec<bool> = (0..n).map(|i| error(&model, i) <= tau).collect();
    Some(RansacOutcome {
        model,
        inliers,
        num_inliers,
        cost,
        iterations: it,
    })
}

// ---------------------------------------------------------------------------
// Small numerics shared by the solvers.

/// Angle between two vectors (rad, in [0, pi]); atan2 form, accurate for
/// both tiny and near-antipodal angles, where `acos(dot)` is not.
pub(crate) fn angle_between(u: DVec3, v: DVec3) -> f64 {
    u.cross(v).length().atan2(u.dot(v))
}

/// `[v]x`, the matrix of `x -> v x x`.
pub(crate) fn skew(v: DVec3) -> DMat3 {
    DMat3::from_cols(
        DVec3::new(0.0, v.z, -v.y),
        DVec3::new(-v.z, 0.0, v.x),
        DVec3::new(v.y, -v.x, 0.0),
    )
}

/// Normal equations of a least-squares problem at one state.
pub(crate) struct Normal<const N: usize> {
    /// Cost whose decrease decides whether a step is accepted.
    pub cost: f64,
    pub jtj: [[f64; N]; N],
    pub jtr: [f64; N],
}

/// Levenberg-Marquardt with Marquardt's diagonal scaling. `eval` gives the
/// cost and normal equations at a state (`None`: state unusable), `apply`
/// moves a state along a tangent step. A step is kept only if the cost
/// decreases, so the result is never worse than `start`. Stops after
/// `max_iterations` accepted steps or when the relative decrease is below
/// 1e-12.
pub(crate) fn levenberg_marquardt<const N: usize, S>(
    start: S,
    max_iterations: usize,
    eval: impl Fn(&S) -> Option<Normal<N>>,
    apply: impl Fn(&S, &[f64; N]) -> S,
) -> S {
    let Some(mut current) = eval(&start) else {
        return start;
    };
    let mut state = start;
    let mut mu = 1e-4;
    for _ in 0..max_iterations {
        if current.cost <= 0.0 {
            break;
        }
        let mut accepted = false;
        for _ in 0..10 {
            let mut a = current.jtj;
            for k in 0..N {
                a[k][k] += mu * current.jtj[k][k].max(1e-12);
            }
            let rhs = current.jtr.map(|v| -v);
            // Solved in the eigen basis, so gauge freedoms and unobservable
            // directions (eigenvalue below 1e-12 of the largest) stay put.
            // Every direction dropped means `a` has no positive eigenvalue
            // (not a damped JᵀJ, whose diagonal is at least 1e-24): no step.
            if a.iter().flatten().chain(&rhs).any(|v| !v.is_finite()) {
                return state;
            }
            let solved = solve_well_conditioned(&a, &rhs, 1e-12);
            if solved.dropped == N {
                return state;
            }
            let step = solved.x;
            let next_state = apply(&state, &step);
            match eval(&next_state) {
                Some(next) if next.cost < current.cost => {
                    let decrease = (current.cost - next.cost) / current.cost;
                    state = next_state;
                    current = next;
                    mu = (mu / 3.0).max(1e-12);
                    accepted = true;
                    if decrease < 1e-12 {
                        return state;
                    }
                    break;
                }
                _ => mu *= 8.0,
            }
        }
        if !accepted {
            break;
        }
    }
    state
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_distinct_in_range_seeded_and_uniform() {
        let mut hits = [0usize; 20];
        for it in 0..4000u64 {
            let s = sample_indices(20, 8, 7, it);
            assert_eq!(s.len(), 8);
            assert!(s.iter().all(|&i| i < 20));
            let mut sorted = s.clone();
            sorted.sort_unstable();
            sorted.dedup();
            assert_eq!(sorted.len(), 8, "{s:?}");
            assert_eq!(s, sample_indices(20, 8, 7, it));
            for i in s {
                hits[i] += 1;
            }
        }
        // Each index is expected 4000 * 8 / 20 = 1600 times.
        for h in hits {
            assert!((1450..1750).contains(&h), "{hits:?}");
        }
        assert_ne!(sample_indices(100, 8, 7, 0), sample_indices(100, 8, 8, 0));
        assert_eq!(sample_indices(5, 5, 1, 3).len(), 5);
    }

    #[test]
    fn required_iterations_matches_the_formula_and_edges() {
        // 0.5^8 = 1/256: log(0.01) / log(255/256) = 1176.6
        assert_eq!(required_iterations(0.5, 8, 0.99), 1177);
        assert_eq!(required_iterations(0.7, 3, 0.999), 17);
        assert_eq!(required_iterations(1.0, 8, 0.999), 1);
        assert_eq!(required_iterations(0.0, 8, 0.999), usize::MAX);
        assert_eq!(required_iterations(0.5, 8, 0.0), 0);
        assert!(required_iterations(0.6, 8, 0.999) > required_iterations(0.8, 8, 0.999));
    }

    /// A 1-D location model: a toy to pin down the generic loop.
    #[test]
    fn generic_ransac_finds_the_mode_and_is_deterministic() {
        let data: Vec<f64> = (0..300)
            .map(|i| {
                if i % 3 == 0 {
                    100.0 * unit(hash3(1, 2, i)) - 50.0
                } else {
                    4.0 + 1e-3 * (unit(hash3(3, 4, i)) - 0.5)
                }
            })
            .collect();
        let params = RansacParams {
            max_error_rad: 1e-3,
            seed: 11,
            ..RansacParams::default()
        };
        let run = || {
            ransac(
                data.len(),
                1,
                &params,
                |idx| vec![data[idx[0]]],
                |m, i| (data[i] - m).abs(),
            )
            .unwrap()
        };
        let r = run();
        assert!((r.model - 4.0).abs() < 1e-3);
        assert!(r.num_inliers >= 150, "{}", r.num_inliers);
        assert_eq!(r.inliers.iter().filter(|&&b| b).count(), r.num_inliers);
        assert!(r.iterations >= params.min_iterations && r.iterations < 200);
        let again = run();
        assert_eq!(again.model.to_bits(), r.model.to_bits());
        assert_eq!(again.inliers, r.inliers);
        assert!(ransac(0, 1, &params, |_| vec![0.0], |_: &f64, _| 0.0).is_none());
    }

    #[test]
    fn lm_minimises_a_quadratic() {
        let target = [1.0, -2.0];
        let eval = |x: &[f64; 2]| {
            Some(Normal {
                cost: (x[0] - target[0]).powi(2) + 4.0 * (x[1] - target[1]).powi(2),
                jtj: [[1.0, 0.0], [0.0, 4.0]],
                jtr: [x[0] - target[0], 4.0 * (x[1] - target[1])],
            })
        };
        let x = levenberg_marquardt([0.0, 0.0], 20, eval, |x, d| [x[0] + d[0], x[1] + d[1]]);
        assert!(
            (x[0] - 1.0).abs() < 1e-6 && (x[1] + 2.0).abs() < 1e-6,
            "{x:?}"
        );
    }
}
