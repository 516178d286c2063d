//! Global registration: RANSAC over putative correspondences (FPFH
//! matches), as Open3D's `RegistrationRANSACBasedOnFeatureMatching` does it.
//!
//! A hypothesis is the rigid motion of three correspondences (Kabsch, via
//! `align_points_rigid`). Before it is scored it must pass two cheap
//! checkers that reject most wrong draws: **edge length** (the three
//! source points and the three target points form near-congruent triangles:
//! every edge ratio at least `edge_length_similarity`) and **distance**
//! (each sampled source point, moved, lands within the inlier distance of
//! its target point). A survivor is scored by the correspondences it
//! explains (moved source within `max_correspondence_m` of its target);
//! the best is refitted to all its inliers. The full-cloud fitness and
//! RMSE (Open3D's definitions, [`super::metrics`]) are the caller's final
//! measure; scoring by correspondences keeps each hypothesis O(matches).
//!
//! Determinism: hypothesis `k` draws from `hash(seed, k)`, hypotheses are
//! scored in fixed batches, the best is the most inliers with ties to the
//! lower RMSE then the lower `k`, and the confidence test runs only between
//! batches, so the answer is the same on any number of threads.

use glam::DVec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::geometry::similarity::align_points_rigid;
use crate::sfm::ransac::required_iterations;
use crate::synth::rng::{hash3, unit};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RansacParams {
    /// A correspondence is an inlier when the moved source point is within
    /// this distance of its target point (metres). Open3D's examples use
    /// 1.5 × the voxel size of the downsampled clouds.
    pub max_correspondence_m: f64,
    /// Least ratio of corresponding edge lengths of the sampled triangles
    /// (Open3D's `CorrespondenceCheckerBasedOnEdgeLength`, 0.9).
    pub edge_length_similarity: f64,
    /// Most hypotheses drawn.
    pub max_iterations: usize,
    /// Stop once a hypothesis this likely to be all-inlier has been drawn
    /// (Open3D's `RANSACConvergenceCriteria` confidence, 0.999).
    pub confidence: f64,
    pub seed: u64,
}

impl Default for RansacParams {
    fn default() -> Self {
        RansacParams {
            max_correspondence_m: 0.375,
            edge_length_similarity: 0.9,
            max_iterations: 100_000,
            confidence: 0.999,
            seed: 1,
        }
    }
}

/// The best hypothesis, refitted to its inliers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RansacResult {
    /// `T_target_source`.
    pub transform: Se3,
    /// Correspondences within the distance under `transform`.
    pub inliers: usize,
    pub correspondences: usize,
    /// RMS distance over the inlier correspondences (m).
    pub inlier_rmse_m: f64,
    /// Hypotheses drawn, and how many passed the checkers.
    pub hypotheses: usize,
    pub checked: usize,
}

/// Hypotheses scored between two confidence tests: a fixed number, so the
/// stopping point does not depend on the thread count.
const BATCH: usize = 512;

/// The three correspondence indices of hypothesis `k` (distinct), or None
/// when there are fewer than three correspondences.
fn draw(seed: u64, k: u64, n: usize) -> [usize; 3] {
    let mut out = [0usize; 3];
    let mut got = 0;
    let mut j = 0u64;
    while got < 3 {
        let c = ((unit(hash3(seed, k, j)) * n as f64) as usize).min(n - 1);
        j += 1;
        if !out[..got].contains(&c) {
            out[got] = c;
            got += 1;
        }
    }
    out
}

/// Whether the sampled triangles are near-congruent (every edge ratio at
/// least `similarity`).
fn edge_lengths_agree(s: &[DVec3; 3], t: &[DVec3; 3], similarity: f64) -> bool {
    for (a, b) in [(0, 1), (1, 2), (0, 2)] {
        let (ls, lt) = ((s[a] - s[b]).length(), (t[a] - t[b]).length());
        if ls < similarity * lt || lt < similarity * ls {
            return false;
        }
    }
    true
}

/// Inlier count and squared-distance sum of `transform` over the correspondences.
fn score(
    transform: &Se3,
    source: &[DVec3],
    target: &[DVec3],
    matches: &[(u32, u32)],
    max2: f64,
) -> (usize, f64) {
    let mut count = 0;
    let mut sse = 0.0;
    for &(i, j) in matches {
        let d2 =
            (transform.transform_point(source[i as usize]) - target[j as usize]).length_squared();
        if d2 <= max2 {
            count += 1;
            sse += d2;
        }
    }
    (count, sse)
}

/// RANSAC over `matches` (source index, target index). Errors when there
/// are fewer than three matches or no hypothesis passes the checkers (the
/// correspondences are all wrong, or the geometry is degenerate: collinear
/// or coincident samples everywhere).
pub fn ransac(
    source: &[DVec3],
    target: &[DVec3],
    matches: &[(u32, u32)],
    params: &RansacParams,
) -> Result<RansacResult> {
    if !(params.max_correspondence_m > 0.0
        && (0.0..1.0).contains(&params.edge_length_similarity)
        && (0.0..1.0).contains(&params.confidence))
    {
        return Err(Error::InvalidArgument(format!(
            "RANSAC parameters out of range: {params:?}"
        )));
    }
    if let Some(&(i, j)) = matches
        .iter()
        .find(|&&(i, j)| i as usize >= source.len() || j as usize >= target.len())
    {
        return Err(Error::InvalidArgument(format!(
            "correspondence ({i}, {j}) is outside clouds of {} and {} points",
            source.len(),
            target.len()
        )));
    }
    let n = matches.len();
    if n < 3 {
        return Err(Error::InvalidArgument(format!(
            "global registration needs at least three correspondences, got {n}"
        )));
    }
    let max2 = params.max_correspondence_m * params.max_correspondence_m;
    // (inliers, sse, k, transform) of the best so far.
    let mut best: Option<(usize, f64, usize, Se3)> = None;
    let mut limit = params.max_iterations;
    let mut drawn = 0;
    let mut checked = 0;
    while drawn < limit {
        let end = (drawn + BATCH).min(limit);
        let batch: Vec<Option<(usize, f64, usize, Se3)>> = (drawn..end)
            .into_par_iter()
            .map(|k| {
                let pick = draw(params.seed, k as u64, n);
                let s = pick.map(|c| source[matches[c].0 as usize]);
                let t = pick.map(|c| target[matches[c].1 as usize]);
                if !edge_lengths_agree(&s, &t, params.edge_length_similarity) {
                    return None;
                }
                let transform = align_points_rigid(&s, &t)?;
                // Distance checker: each sample must be explained by its own motion.
                if s.iter()
                    .zip(&t)
                    .any(|(a, b)| (transform.transform_point(*a) - *b).length_squared() > max2)
                {
                    return None;
                }
                let (count, sse) = score(&transform, source, target, matches, max2);
                Some((count, sse, k, transform))
            })
            .collect();
        drawn = end;
        for h in batch.into_iter().flatten() {
            checked += 1;
            let better = match &best {
                None => true,
                Some(b) => h.0 > b.0 || (h.0 == b.0 && (h.1 < b.1 || (h.1 == b.1 && h.2 < b.2))),
            };
            if better {
                best = Some(h);
            }
        }
        if let Some((count, ..)) = best {
            // Draws needed to pick three inliers at once with the given confidence.
            let needed = required_iterations(count as f64 / n as f64, 3, params.confidence);
            if needed < limit {
                limit = needed.max(drawn.min(limit));
            }
        }
    }
    let Some((_, _, _, mut transform)) = best else {
        return Err(Error::InvalidArgument(format!(
            "no RANSAC hypothesis out of {drawn} passed the edge-length and distance checks: \
             the {n} correspondences do not agree on any rigid motion (no overlap, or degenerate geometry)"
        )));
    };
    // Refit to the inliers, twice (the inlier set moves a little with the fit).
    for _ in 0..2 {
        let (s, t): (Vec<DVec3>, Vec<DVec3>) = matches
            .iter()
            .filter(|&&(i, j)| {
                (transform.transform_point(source[i as usize]) - target[j as usize])
                    .length_squared()
                    <= max2
            })
            .map(|&(i, j)| (source[i as usize], target[j as usize]))
            .unzip();
        match align_points_rigid(&s, &t) {
            Some(refit) => transform = refit,
            None => break,
        }
    }
    let (inliers, sse) = score(&transform, source, target, matches, max2);
    Ok(RansacResult {
        transform,
        inliers,
        correspondences: n,
        inlier_rmse_m: if inliers > 0 {
            (sse / inliers as f64).sqrt()
        } else {
            0.0
        },
        hypotheses: drawn,
        checked,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    /// A scattered cloud (not planar) of `n` points in a 10 m box.
    fn cloud(n: usize, seed: u64) -> Vec<DVec3> {
        (0..n as u64)
            .map(|i| {
                DVec3::new(
                    unit(hash3(seed, i, 0)) * 10.0,
                    unit(hash3(seed, i, 1)) * 10.0,
                    unit(hash3(seed, i, 2)) * 4.0,
                )
            })
            .collect()
    }

    fn truth() -> Se3 {
        Se3::new(
            DQuat::from_euler(glam::EulerRot::ZYX, 1.1, 0.2, -0.3),
            DVec3::new(3.0, -2.0, 0.5),
        )
    }

    /// Source, target (the moved source with noise) and `n` matches of
    /// which `outlier_share` point to random targets.
    fn problem(
        n: usize,
        outlier_share: f64,
        noise: f64,
    ) -> (Vec<DVec3>, Vec<DVec3>, Vec<(u32, u32)>) {
        let source = cloud(n, 7);
        let t = truth();
        let target: Vec<DVec3> = source
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let e = DVec3::new(
                    unit(hash3(9, i as u64, 0)) - 0.5,
                    unit(hash3(9, i as u64, 1)) - 0.5,
                    unit(hash3(9, i as u64, 2)) - 0.5,
                ) * 2.0
                    * noise;
                t.transform_point(*p) + e
            })
            .collect();
        let matches = (0..n as u32)
            .map(|i| {
                if unit(hash3(11, i as u64, 0)) < outlier_share {
                    (
                        i,
                        (unit(hash3(11, i as u64, 1)) * n as f64) as u32 % n as u32,
                    )
                } else {
                    (i, i)
                }
            })
            .collect();
        (source, target, matches)
    }

    #[test]
    fn recovers_a_rigid_motion_through_80_percent_wrong_matches() {
        let (s, t, m) = problem(2000, 0.8, 0.02);
        let r = ransac(
            &s,
            &t,
            &m,
            &RansacParams {
                max_correspondence_m: 0.1,
                ..Default::default()
            },
        )
        .unwrap();
        let err_t = (r.transform.translation - truth().translation).length();
        let err_r = r.transform.rotation.angle_between(truth().rotation);
        assert!(
            err_t < 0.01 && err_r < 0.002,
            "{err_t} m, {err_r} rad: {r:?}"
        );
        // About 20 % true matches (plus the odd wrong one that lands near).
        assert!((350..=460).contains(&r.inliers), "{r:?}");
        // Early exit: 20 % inliers need ~860 draws at 0.999, far below the cap.
        assert!(r.hypotheses < 5_000, "{r:?}");
        assert!(r.inlier_rmse_m < 0.03, "{r:?}");
    }

    #[test]
    fn the_same_seed_gives_the_same_answer_on_any_thread_count() {
        let (s, t, m) = problem(500, 0.6, 0.02);
        let params = RansacParams {
            max_correspondence_m: 0.1,
            ..Default::default()
        };
        let a = ransac(&s, &t, &m, &params).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let b = pool.install(|| ransac(&s, &t, &m, &params).unwrap());
        assert_eq!(a, b);
        let c = ransac(&s, &t, &m, &RansacParams { seed: 2, ..params }).unwrap();
        assert!((c.transform.translation - a.transform.translation).length() < 0.01);
    }

    #[test]
    fn refuses_too_few_matches_and_all_wrong_ones() {
        let (s, t, _) = problem(50, 0.0, 0.0);
        let e = ransac(&s, &t, &[(0, 0), (1, 1)], &RansacParams::default()).unwrap_err();
        assert!(e.to_string().contains("at least three"), "{e}");
        // Coincident source points: no triangle has edges, every draw fails the checks.
        let same = vec![DVec3::ZERO; 10];
        let m: Vec<(u32, u32)> = (0..10).map(|i| (i, i)).collect();
        let e = ransac(
            &same,
            &t[..10],
            &m,
            &RansacParams {
                max_iterations: 200,
                ..Default::default()
            },
        )
        .unwrap_err();
        assert!(e.to_string().contains("checks"), "{e}");
        let e = ransac(&s, &t, &[(0, 0), (1, 1), (2, 99)], &RansacParams::default()).unwrap_err();
        assert!(e.to_string().contains("outside"), "{e}");
    }

    #[test]
    fn edge_checker_rejects_non_congruent_triangles() {
        let s = [DVec3::ZERO, DVec3::X, DVec3::Y];
        let t = [DVec3::ZERO, DVec3::X * 1.05, DVec3::Y];
        assert!(edge_lengths_agree(&s, &t, 0.9));
        let t = [DVec3::ZERO, DVec3::X * 1.5, DVec3::Y];
        assert!(!edge_lengths_agree(&s, &t, 0.9));
    }
}
