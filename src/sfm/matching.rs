//! Which keyframe pairs to match, and geometric verification of their
//! matches by an essential matrix on bearings.
//!
//! Pairs are a sequential window (each keyframe with the next `window`
//! ones: the overlap a moving rig is sure to have) plus loop candidates: for
//! each keyframe, the `loop_candidates` keyframes outside the window whose
//! descriptors best match a fixed sample of its own. Appearance alone
//! proposes them; the essential-matrix RANSAC decides, so a false candidate
//! costs time but no wrong tracks.

use glam::DVec3;
use serde::Serialize;

use crate::error::Result;
use crate::geometry::pose::Se3;
use crate::gpu::Compute;
use crate::kernels::orb_describe::Descriptor;
use crate::kernels::orb_match::{match_pairs, nearest_pairs, NONE};
use crate::sfm::essential::relative_pose_ransac;
use crate::sfm::ransac::RansacParams;
use crate::sfm::rig::RigFeatures;
use crate::synth::rng::hash3;

#[derive(Debug, Clone, Serialize)]
pub struct MatchParams {
    /// Each keyframe is matched with the next `window` keyframes.
    pub window: usize,
    /// Lowe's ratio (best < ratio × second best), applied both ways.
    pub ratio: f32,
    /// A pair needs this many essential-matrix inliers to count.
    pub min_inliers: usize,
    /// Loop candidates per keyframe (0 turns loop detection off).
    pub loop_candidates: usize,
    /// Descriptors sampled per keyframe to score loop candidates.
    pub loop_sample: usize,
    /// Sampled matches a loop candidate needs before it is verified.
    pub loop_min_matches: usize,
    /// Essential-matrix RANSAC; its seed is mixed with the pair's indices.
    pub ransac: RansacParams,
}

impl Default for MatchParams {
    fn default() -> Self {
        MatchParams {
            window: 3,
            ratio: 0.8,
            min_inliers: 30,
            loop_candidates: 2,
            loop_sample: 400,
            loop_min_matches: 40,
            ransac: RansacParams::default(),
        }
    }
}

/// A keyframe pair that passed verification.
#[derive(Debug, Clone)]
pub struct VerifiedPair {
    pub a: usize,
    pub b: usize,
    /// (feature in a, feature in b), essential-matrix inliers only.
    pub matches: Vec<(u32, u32)>,
    /// Descriptor matches before verification.
    pub candidates: usize,
    /// `T_b_a` with a unit baseline.
    pub b_from_a: Se3,
    pub loop_pair: bool,
}

/// The pairs to match: (a, b, proposed as a loop candidate), a < b, sorted.
pub fn select_pairs(
    compute: &Compute,
    features: &[RigFeatures],
    params: &MatchParams,
) -> Result<Vec<(usize, usize, bool)>> {
    let n = features.len();
    let mut pairs: Vec<(usize, usize, bool)> = Vec::new();
    for a in 0..n {
        for b in a + 1..(a + 1 + params.window).min(n) {
            pairs.push((a, b, false));
        }
    }
    if params.loop_candidates > 0 {
        // Every keyframe's sample against every keyframe outside its window,
        // all in one call (one batch on the GPU).
        let samples: Vec<Vec<Descriptor>> = features
            .iter()
            .map(|f| sample_descriptors(&f.descriptors, params.loop_sample))
            .collect();
        let mut sets: Vec<&[Descriptor]> = features.iter().map(|f| &f.descriptors[..]).collect();
        sets.extend(samples.iter().map(|s| &s[..]));
        let mut scoring = Vec::new();
        for (a, sample) in samples.iter().enumerate() {
            if sample.is_empty() {
                continue;
            }
            for (b, fb) in features.iter().enumerate() {
                // Under two descriptors there is no second-nearest, so every
                // sample would pass the ratio test against 257.
                if b.abs_diff(a) <= params.window || fb.descriptors.len() < 2 {
                    continue;
                }
                scoring.push((a, b));
            }
        }
        let queries: Vec<(usize, usize)> = scoring.iter().map(|&(a, b)| (n + a, b)).collect();
        let hits = nearest_pairs(compute, &sets, &queries)?;
        let mut scored: Vec<Vec<(usize, usize)>> = vec![Vec::new(); n];
        for (&(a, b), nearest) in scoring.iter().zip(&hits) {
            let hits = nearest
                .iter()
                .filter(|&&(j, d, s)| j != NONE && s <= 256 && (d as f32) < params.ratio * s as f32)
                .count();
            if hits >= params.loop_min_matches {
                scored[a].push((hits, b));
            }
        }
        for (a, mut scored) in scored.into_iter().enumerate() {
            // Most hits first, then the nearer index: a deterministic order.
            scored.sort_by(|x, y| y.0.cmp(&x.0).then(x.1.cmp(&y.1)));
            for &(_, b) in scored.iter().take(params.loop_candidates) {
                pairs.push((a.min(b), a.max(b), true));
            }
        }
    }
    pairs.sort();
    pairs.dedup_by(|x, y| (x.0, x.1) == (y.0, y.1));
    Ok(pairs)
}

/// Every `len / k`-th descriptor: the extractor orders each face strongest
/// first, so an even stride samples all faces.
fn sample_descriptors(d: &[Descriptor], k: usize) -> Vec<Descriptor> {
    if d.len() <= k {
        return d.to_vec();
    }
    (0..k).map(|i| d[i * d.len() / k]).collect()
}

/// Descriptor matches (ratio + mutual) of every pair, in one call (both
/// directions of all pairs in one batch on the GPU).
pub fn match_candidates(
    compute: &Compute,
    features: &[RigFeatures],
    pairs: &[(usize, usize, bool)],
    params: &MatchParams,
) -> Result<Vec<Vec<(u32, u32, u32)>>> {
    let sets: Vec<&[Descriptor]> = features.iter().map(|f| &f.descriptors[..]).collect();
    let ab: Vec<(usize, usize)> = pairs.iter().map(|&(a, b, _)| (a, b)).collect();
    match_pairs(compute, &sets, &ab, params.ratio)
}

/// Keep the essential-matrix inliers of a pair's descriptor matches
/// (`candidates`, from [`match_candidates`]).
pub fn verify_pair(
    features: &[RigFeatures],
    (a, b, loop_pair): (usize, usize, bool),
    candidates: &[(u32, u32, u32)],
    params: &MatchParams,
) -> Result<Option<VerifiedPair>> {
    let (fa, fb) = (&features[a], &features[b]);
    if candidates.len() < params.min_inliers.max(8) {
        return Ok(None);
    }
    let ba: Vec<DVec3> = candidates
        .iter()
        .map(|m| fa.bearings[m.0 as usize])
        .collect();
    let bb: Vec<DVec3> = candidates
        .iter()
        .map(|m| fb.bearings[m.1 as usize])
        .collect();
    let ransac = RansacParams {
        seed: hash3(params.ransac.seed, a as u64, b as u64),
        ..params.ransac
    };
    let Some(rel) = relative_pose_ransac(&ba, &bb, &ransac) else {
        return Ok(None);
    };
    if rel.num_inliers < params.min_inliers {
        return Ok(None);
    }
    let matches = candidates
        .iter()
        .zip(&rel.inliers)
        .filter(|(_, &ok)| ok)
        .map(|(m, _)| (m.0, m.1))
        .collect();
    Ok(Some(VerifiedPair {
        a,
        b,
        matches,
        candidates: candidates.len(),
        b_from_a: rel.b_from_a,
        loop_pair,
    }))
}
