//! Incremental SfM over rigs: two-view initialisation from the essential
//! matrix, then one keyframe at a time by P3P/PnP RANSAC on bearings,
//! triangulation of the tracks each new keyframe completes, and a rig bundle
//! adjustment after every registration and at the end.
//!
//! Poses are `rig_from_world` (the panorama frame of a keyframe from the SfM
//! world, which is the first initial keyframe's frame, scaled so the initial
//! baseline is 1). Everything is sequential or reduced in a fixed order, so
//! the result depends only on the features, the pairs and the seeds.

use glam::{DVec2, DVec3};
use serde::Serialize;

use crate::geometry::cubemap::FaceIntrinsics;
use crate::geometry::pose::Se3;
use crate::sfm::bundle::{self, BundleOptions, BundleReport, Loss, Observation, Problem};
use crate::sfm::matching::VerifiedPair;
use crate::sfm::p3p::{angular_error, pnp_ransac};
use crate::sfm::ransac::RansacParams;
use crate::sfm::rig::{face_from_rig, normalised, RigFeatures};
use crate::sfm::tracks::{FeatureRef, Tracks};
use crate::sfm::triangulate::{max_triangulation_angle, triangulate_checked, TriangulationCheck};
use crate::synth::rng::hash3;

#[derive(Debug, Clone, Serialize)]
pub struct MapperParams {
    /// Parallax an initial pair's points need to count towards its score.
    pub init_min_angle_deg: f64,
    /// Well-triangulated points the initial pair must give.
    pub min_init_points: usize,
    /// 2-D-3-D inliers a keyframe needs to be registered.
    pub min_pnp_inliers: usize,
    pub pnp: RansacParams,
    /// Points below this parallax stay untriangulated (depth too uncertain).
    pub min_triangulation_angle_deg: f64,
    /// Observations further than this from their point's projection are dropped.
    pub max_reprojection_px: f64,
    /// Cauchy loss scale of the bundle adjustment.
    pub loss_px: f64,
    /// LM iterations of the adjustment after each registration, and at the end.
    pub ba_iterations: usize,
    pub final_ba_iterations: usize,
    /// A face counts as registered with at least this many inlier observations.
    pub min_face_observations: usize,
}

impl Default for MapperParams {
    fn default() -> Self {
        MapperParams {
            init_min_angle_deg: 2.0,
            min_init_points: 50,
            min_pnp_inliers: 30,
            pnp: RansacParams::default(),
            min_triangulation_angle_deg: 1.5,
            max_reprojection_px: 3.0,
            loss_px: 1.0,
            ba_iterations: 8,
            final_ba_iterations: 50,
            min_face_observations: 15,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Point {
    pub xyz: DVec3,
    pub track: u32,
    /// Observations that agree with the point (sorted by keyframe).
    pub observations: Vec<FeatureRef>,
    /// Mean reprojection error of those observations after the last adjustment, px.
    pub error_px: f64,
}

#[derive(Debug, Clone, Default)]
pub struct Reconstruction {
    /// `rig_from_world` per keyframe; None when not registered.
    pub poses: Vec<Option<Se3>>,
    pub points: Vec<Point>,
    /// Keyframes in the order they were registered (the initial pair first).
    pub order: Vec<usize>,
    /// Keyframes that could not be registered, with the reason.
    pub failures: Vec<(usize, String)>,
    pub init_pair: (usize, usize),
    /// The last (final) bundle adjustment.
    pub final_ba: Option<BundleReport>,
    pub ba_runs: usize,
}

/// Why reconstruction could not even start.
#[derive(Debug, Clone)]
pub struct InitFailure(pub String);

struct Mapper<'a> {
    features: &'a [RigFeatures],
    tracks: &'a Tracks,
    params: &'a MapperParams,
    intrinsics: FaceIntrinsics,
    poses: Vec<Option<Se3>>,
    points: Vec<Option<Point>>,
    point_of_track: Vec<Option<u32>>,
    /// Failed registration tries per keyframe, and the candidate count at the last one.
    tries: Vec<(usize, usize)>,
    /// Registered views each track had when it was last triangulated (or tried).
    tried_views: Vec<usize>,
}

/// Registration tries per keyframe (COLMAP allows a few, too): a keyframe
/// that failed is tried again once it sees 1.5 times the points it saw then.
const MAX_TRIES: usize = 3;
/// Up to this many registered keyframes, a global adjustment follows every
/// registration; beyond it, every 10 % of growth (the dense reduced camera
/// system makes each one cost O(keyframes³)).
const ADJUST_EVERY_REGISTRATION: usize = 100;

/// Reconstruct from features (with `face_size` faces), tracks and verified pairs.
pub fn reconstruct(
    features: &[RigFeatures],
    tracks: &Tracks,
    pairs: &[VerifiedPair],
    face_size: u32,
    params: &MapperParams,
) -> Result<Reconstruction, InitFailure> {
    let n = features.len();
    let mut m = Mapper {
        features,
        tracks,
        params,
        intrinsics: FaceIntrinsics::new(face_size),
        poses: vec![None; n],
        points: Vec::new(),
        point_of_track: vec![None; tracks.tracks.len()],
        tries: vec![(0, 0); n],
        tried_views: vec![0; tracks.tracks.len()],
    };
    let (a, b) = m.initialise(pairs)?;
    let mut last_why = vec![String::new(); n];
    let mut order = vec![a, b];
    let mut ba_runs = 1;
    let mut adjusted_at = 2usize;
    while let Some((k, candidates)) = m.next_keyframe() {
        if candidates < params.min_pnp_inliers {
            break;
        }
        match m.register(k) {
            Ok(()) => {
                order.push(k);
                m.triangulate_new();
                if order.len() <= ADJUST_EVERY_REGISTRATION
                    || order.len() as f64 >= 1.1 * adjusted_at as f64
                {
                    m.adjust(params.ba_iterations, a, b);
                    adjusted_at = order.len();
                    ba_runs += 1;
                }
                tracing::debug!(keyframe = k, points = m.live_points(), "registered");
            }
            Err(why) => {
                tracing::debug!(keyframe = k, %why, "registration failed");
                m.tries[k] = (m.tries[k].0 + 1, candidates);
                last_why[k] = why;
            }
        }
    }
    // Final refinement: adjust, drop what no longer fits, adjust again.
    m.triangulate_new();
    let mut final_ba = m.adjust(params.final_ba_iterations, a, b);
    if final_ba.is_some() {
        final_ba = m.adjust(params.final_ba_iterations, a, b);
    }
    ba_runs += 2;
    // A keyframe the filtering left with too little support has a pose
    // nothing constrains any more: unregister it rather than export it.
    for (k, why) in last_why.iter_mut().enumerate() {
        let support = m.support(k);
        if m.poses[k].is_some() && k != a && k != b && support < params.min_pnp_inliers {
            m.unregister(k);
            *why = format!(
                "registered, but only {support} observations survived the final adjustment ({} needed)",
                params.min_pnp_inliers
            );
        }
    }
    let mut failures = Vec::new();
    for (k, why) in last_why.into_iter().enumerate() {
        if m.poses[k].is_some() {
            continue;
        }
        let why = if why.is_empty() {
            format!(
                "only {} features see triangulated points (registration needs {})",
                m.candidates(k),
                params.min_pnp_inliers
            )
        } else {
            why
        };
        failures.push((k, why));
    }
    Ok(Reconstruction {
        poses: m.poses,
        points: m.points.into_iter().flatten().collect(),
        order: order
            .into_iter()
            .filter(|&k| failures.iter().all(|f| f.0 != k))
            .collect(),
        failures,
        init_pair: (a, b),
        final_ba,
        ba_runs,
    })
}

impl Mapper<'_> {
    fn bearing(&self, (k, f): FeatureRef) -> DVec3 {
        self.features[k as usize].bearings[f as usize]
    }

    fn max_error_rad(&self) -> f64 {
        // Face pixels subtend at most 1/f rad (at the face centre).
        self.params.max_reprojection_px / self.intrinsics.f
    }

    fn check(&self) -> TriangulationCheck {
        TriangulationCheck {
            min_angle_rad: self.params.min_triangulation_angle_deg.to_radians(),
            max_error_rad: self.max_error_rad(),
        }
    }

    fn live_points(&self) -> usize {
        self.points.iter().flatten().count()
    }

    /// The pair with the most points triangulated at a useful parallax.
    fn initialise(&mut self, pairs: &[VerifiedPair]) -> Result<(usize, usize), InitFailure> {
        if pairs.is_empty() {
            return Err(InitFailure(
                "no keyframe pair has enough verified matches to initialise".into(),
            ));
        }
        let check = TriangulationCheck {
            min_angle_rad: self.params.init_min_angle_deg.to_radians(),
            max_error_rad: self.max_error_rad(),
        };
        let mut best: Option<(usize, usize)> = None;
        for (i, p) in pairs.iter().enumerate() {
            let views = |fa: u32, fb: u32| {
                [
                    (Se3::IDENTITY, self.bearing((p.a as u32, fa))),
                    (p.b_from_a, self.bearing((p.b as u32, fb))),
                ]
            };
            let good = p
                .matches
                .iter()
                .filter(|&&(fa, fb)| triangulate_checked(&views(fa, fb), &check).is_some())
                .count();
            if best.is_none_or(|(_, g)| good > g) {
                best = Some((i, good));
            }
        }
        let (i, good) = best.expect("pairs is not empty");
        if good < self.params.min_init_points {
            return Err(InitFailure(format!(
                "no keyframe pair has enough parallax to initialise: the best ({} - {}) gives {good} points \
                 above {:.1} degrees, {} needed (is the camera moving?)",
                pairs[i].a, pairs[i].b, self.params.init_min_angle_deg, self.params.min_init_points
            )));
        }
        let p = &pairs[i];
        self.poses[p.a] = Some(Se3::IDENTITY);
        self.poses[p.b] = Some(p.b_from_a);
        self.triangulate_new();
        self.adjust(self.params.ba_iterations, p.a, p.b);
        if self.live_points() < self.params.min_init_points {
            return Err(InitFailure(format!(
                "initial pair {} - {} keeps only {} points after adjustment",
                p.a,
                p.b,
                self.live_points()
            )));
        }
        Ok((p.a, p.b))
    }

    /// Features of keyframe `k` whose track already has a 3-D point.
    fn candidates(&self, k: usize) -> usize {
        self.tracks.track_of[k]
            .iter()
            .filter(|t| t.is_some_and(|t| self.point_of_track[t as usize].is_some()))
            .count()
    }

    /// The unregistered keyframe that sees the most points (lowest index on
    /// ties), among those not out of tries and, after a failed try, seeing
    /// half as many points again as they did then.
    fn next_keyframe(&self) -> Option<(usize, usize)> {
        (0..self.poses.len())
            .filter(|&k| self.poses[k].is_none() && self.tries[k].0 < MAX_TRIES)
            .map(|k| (k, self.candidates(k)))
            .filter(|&(k, c)| {
                let (tries, then) = self.tries[k];
                tries == 0 || c as f64 >= 1.5 * then as f64
            })
            .max_by(|x, y| x.1.cmp(&y.1).then(y.0.cmp(&x.0)))
    }

    /// Observations of live points in keyframe `k`.
    fn support(&self, k: usize) -> usize {
        self.points
            .iter()
            .flatten()
            .map(|p| p.observations.iter().filter(|o| o.0 as usize == k).count())
            .sum()
    }

    /// Drop keyframe `k`'s pose and observations; points left with fewer
    /// than two views go too.
    fn unregister(&mut self, k: usize) {
        self.poses[k] = None;
        for slot in self.points.iter_mut() {
            if let Some(p) = slot {
                p.observations.retain(|o| o.0 as usize != k);
                if p.observations.len() < 2 {
                    self.point_of_track[p.track as usize] = None;
                    *slot = None;
                }
            }
        }
    }

    fn register(&mut self, k: usize) -> Result<(), String> {
        let mut feats = Vec::new();
        let mut bearings = Vec::new();
        let mut xyz = Vec::new();
        for (f, t) in self.tracks.track_of[k].iter().enumerate() {
            if let Some(p) = t.and_then(|t| self.point_of_track[t as usize]) {
                feats.push((f as u32, p));
                bearings.push(self.features[k].bearings[f]);
                xyz.push(self.points[p as usize].as_ref().expect("live point").xyz);
            }
        }
        let ransac = RansacParams {
            seed: hash3(self.params.pnp.seed, k as u64, 0x9_3D),
            max_error_rad: self.max_error_rad(),
            ..self.params.pnp
        };
        let result = pnp_ransac(&bearings, &xyz, &ransac).ok_or_else(|| {
            format!(
                "PnP RANSAC found no pose from {} correspondences",
                xyz.len()
            )
        })?;
        if result.num_inliers < self.params.min_pnp_inliers {
            return Err(format!(
                "PnP RANSAC kept {} of {} correspondences ({} needed)",
                result.num_inliers,
                xyz.len(),
                self.params.min_pnp_inliers
            ));
        }
        self.poses[k] = Some(result.cam_from_world);
        for (&(f, p), &ok) in feats.iter().zip(&result.inliers) {
            if ok {
                let point = self.points[p as usize].as_mut().expect("live point");
                point.observations.push((k as u32, f));
                point.observations.sort();
            }
        }
        Ok(())
    }

    /// The registered views of a track: (rig_from_world, bearing, feature).
    fn registered_views(&self, t: usize) -> Vec<(Se3, DVec3, FeatureRef)> {
        self.tracks.tracks[t]
            .iter()
            .filter_map(|&r| self.poses[r.0 as usize].map(|p| (p, self.bearing(r), r)))
            .collect()
    }

    /// Triangulate every track that has two or more registered views and
    /// no point yet, unless it already failed with as many views. All views
    /// first; when one of them is an outlier, the pair of views whose rays
    /// meet at the widest angle, then the rest that agree with it.
    fn triangulate_new(&mut self) {
        let check = self.check();
        for t in 0..self.tracks.tracks.len() {
            if self.point_of_track[t].is_some() {
                continue;
            }
            let views = self.registered_views(t);
            if views.len() < 2 || views.len() == self.tried_views[t] {
                continue;
            }
            self.tried_views[t] = views.len();
            let plain: Vec<(Se3, DVec3)> = views.iter().map(|v| (v.0, v.1)).collect();
            let mut found = triangulate_checked(&plain, &check);
            if found.is_none() && views.len() > 2 {
                let world_ray = |v: &(Se3, DVec3)| v.0.rotation.inverse() * v.1;
                let mut best = (0, 1, f64::NEG_INFINITY);
                for i in 0..plain.len() {
                    for j in i + 1..plain.len() {
                        let angle = world_ray(&plain[i]).angle_between(world_ray(&plain[j]));
                        if angle > best.2 {
                            best = (i, j, angle);
                        }
                    }
                }
                found = triangulate_checked(&[plain[best.0], plain[best.1]], &check);
            }
            let Some(xyz) = found else { continue };
            let observations: Vec<FeatureRef> = views
                .iter()
                .filter(|v| angular_error(&v.0, v.1, xyz) <= check.max_error_rad)
                .map(|v| v.2)
                .collect();
            if observations.len() < 2 {
                continue;
            }
            self.point_of_track[t] = Some(self.points.len() as u32);
            self.points.push(Some(Point {
                xyz,
                track: t as u32,
                observations,
                error_px: 0.0,
            }));
        }
    }

    /// Rig bundle adjustment over all registered keyframes and live points,
    /// then drop observations beyond the reprojection limit and points left
    /// with fewer than two views or too little parallax.
    fn adjust(&mut self, iterations: usize, fixed: usize, anchor: usize) -> Option<BundleReport> {
        let registered: Vec<usize> = (0..self.poses.len())
            .filter(|&k| self.poses[k].is_some())
            .collect();
        let mut slot = vec![usize::MAX; self.poses.len()];
        for (i, &k) in registered.iter().enumerate() {
            slot[k] = i;
        }
        let live: Vec<usize> = (0..self.points.len())
            .filter(|&i| self.points[i].is_some())
            .collect();
        let faces = face_from_rig();
        let mut observations = Vec::new();
        let mut obs_ref = Vec::new();
        for (pi, &i) in live.iter().enumerate() {
            for &r in &self.points[i].as_ref().expect("live").observations {
                let (k, f) = (r.0 as usize, r.1 as usize);
                let feat = &self.features[k];
                observations.push(Observation {
                    pose: slot[k],
                    point: pi,
                    face_from_rig: faces[feat.face[f] as usize],
                    xy: normalised(&self.intrinsics, feat.pixel[f]),
                });
                obs_ref.push((i, r));
            }
        }
        let mut problem = Problem {
            poses: registered
                .iter()
                .map(|&k| self.poses[k].expect("registered"))
                .collect(),
            points: live
                .iter()
                .map(|&i| self.points[i].as_ref().expect("live").xyz)
                .collect(),
            observations,
            focal_px: self.intrinsics.f,
        };
        let options = BundleOptions {
            max_iterations: iterations,
            loss: Loss::Cauchy(self.params.loss_px),
            fixed_poses: vec![slot[fixed]],
            scale_anchor: Some(slot[anchor]),
            ..BundleOptions::default()
        };
        let report = match bundle::adjust(&mut problem, &options) {
            Ok(r) => Some(r),
            Err(e) => {
                tracing::warn!("bundle adjustment skipped: {e}");
                None
            }
        };
        if report.is_some() {
            for (i, &k) in registered.iter().enumerate() {
                self.poses[k] = Some(problem.poses[i]);
            }
            for (pi, &i) in live.iter().enumerate() {
                self.points[i].as_mut().expect("live").xyz = problem.points[pi];
            }
        }
        // Filter by the adjusted residuals.
        let residuals = bundle::residuals_px(&problem);
        let mut keep = vec![Vec::new(); self.points.len()];
        let mut error_sum = vec![0.0; self.points.len()];
        for ((i, r), res) in obs_ref.iter().zip(&residuals) {
            if let Some(e) = res.map(|e: DVec2| e.length()) {
                if e <= self.params.max_reprojection_px {
                    keep[*i].push(*r);
                    error_sum[*i] += e;
                }
            }
        }
        let min_angle = self.params.min_triangulation_angle_deg.to_radians();
        for &i in &live {
            let point = self.points[i].as_mut().expect("live");
            point.observations = std::mem::take(&mut keep[i]);
            point.error_px = error_sum[i] / point.observations.len().max(1) as f64;
            let centres: Vec<DVec3> = point
                .observations
                .iter()
                .map(|r| {
                    self.poses[r.0 as usize]
                        .expect("registered")
                        .inverse()
                        .translation
                })
                .collect();
            if point.observations.len() < 2
                || max_triangulation_angle(&centres, point.xyz) < min_angle
            {
                self.point_of_track[point.track as usize] = None;
                self.points[i] = None;
            }
        }
        report
    }
}
