//! The first guess of `S_world_sfm`, the similarity that takes the SfM
//! frame (scale-free, its own origin) into the LiDAR world: fitted between
//! the two trajectories, before any cloud is registered.
//!
//! Each registered keyframe has a camera centre in the SfM frame; LiDAR
//! odometry has `T_world_lidar` at its sweep times. At the keyframe's
//! timestamp the camera centre in the world is
//! `T_world_lidar(t) * T_lidar_cam` (the extrinsic, inverted) applied to the
//! origin, with `T_world_lidar(t)` interpolated between the two sweeps
//! around `t`. The pairs are then fitted with Umeyama's method (scale
//! included, `geometry::similarity::align_points`) inside a RANSAC over
//! triplets, because a few keyframes that SfM placed badly (a loop closed
//! wrongly, a face matched to the wrong facade) would otherwise pull the
//! whole fit. The consensus set is refitted, twice, to its own inliers.
//!
//! A trajectory that is (nearly) a straight line leaves the rotation about
//! it undetermined; that is refused with the measured spread rather than
//! returned as an arbitrary roll.

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::geometry::similarity::{align_points, Sim3};
use crate::synth::rng::{hash3, unit};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryAlignParams {
    /// A keyframe is matched when LiDAR sweeps lie on both sides of it in
    /// time, at most this far apart (ns): interpolation across a longer gap
    /// (a dropped stretch of the log) is not trusted. 0.5 s: five sweeps at
    /// 10 Hz.
    pub max_gap_ns: i64,
    /// A pair is an inlier when the fitted similarity puts its SfM centre
    /// within this distance of its LiDAR centre (metres, in the world). The
    /// odometry's own error over a campus drive is a few centimetres, SfM's
    /// centre error a few tenths of a percent of the path: 0.25 m keeps
    /// both and rejects a misplaced keyframe.
    pub inlier_threshold_m: f64,
    /// RANSAC triplets drawn (fewer when all triplets are fewer).
    pub iterations: usize,
    /// The fit is refused when the inlier centres' second principal spread
    /// is below this share of the first: a straight drive.
    pub min_lateral_ratio: f64,
    pub seed: u64,
}

impl Default for TrajectoryAlignParams {
    fn default() -> Self {
        TrajectoryAlignParams {
            max_gap_ns: 500_000_000,
            inlier_threshold_m: 0.25,
            iterations: 500,
            min_lateral_ratio: 0.02,
            seed: 1,
        }
    }
}

/// The fitted similarity and how well the two trajectories agree under it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrajectoryAlignment {
    /// `S_world_sfm`: SfM-frame points into the LiDAR world.
    pub world_from_sfm: Sim3,
    /// Keyframes matched in time to the LiDAR trajectory.
    pub matched: usize,
    /// Indices (into the keyframe list) of the inliers.
    pub inliers: Vec<usize>,
    /// RMS and largest distance between fitted and LiDAR centres over the inliers (m).
    pub rmse_m: f64,
    pub max_error_m: f64,
}

/// The camera centre in the world at `t`, or None when `t` is not between
/// two sweeps at most `max_gap_ns` apart.
fn camera_centre_at(
    lidar: &[(i64, Se3)],
    lidar_from_cam: &Se3,
    t: i64,
    max_gap_ns: i64,
) -> Option<DVec3> {
    let k = lidar.partition_point(|p| p.0 <= t);
    if k == 0 {
        return None;
    }
    let a = lidar[k - 1];
    let world_lidar = if a.0 == t {
        a.1
    } else {
        let b = *lidar.get(k)?;
        if b.0 - a.0 > max_gap_ns {
            return None;
        }
        a.1.interpolate(&b.1, (t - a.0) as f64 / (b.0 - a.0) as f64)
    };
    Some((world_lidar * *lidar_from_cam).translation)
}

/// Fit `S_world_sfm` from keyframe centres in the SfM frame (with their
/// timestamps, ns) and the LiDAR trajectory `T_world_lidar` (sorted by time),
/// through the extrinsic `T_cam_lidar`.
pub fn align_trajectories(
    sfm_centres: &[(i64, DVec3)],
    lidar: &[(i64, Se3)],
    cam_from_lidar: &Se3,
    params: &TrajectoryAlignParams,
) -> Result<TrajectoryAlignment> {
    if sfm_centres.len() < 3 {
        return Err(Error::InvalidArgument(format!(
            "a similarity needs at least three registered keyframes, SfM has {}",
            sfm_centres.len()
        )));
    }
    if lidar.windows(2).any(|w| w[1].0 <= w[0].0) {
        return Err(Error::InvalidArgument(
            "the LiDAR trajectory's timestamps are not strictly increasing".into(),
        ));
    }
    let lidar_from_cam = cam_from_lidar.inverse();
    let mut keyframe = Vec::new();
    let (mut src, mut dst) = (Vec::new(), Vec::new());
    for (i, &(t, c)) in sfm_centres.iter().enumerate() {
        if !c.is_finite() {
            return Err(Error::InvalidArgument(format!(
                "keyframe {i} has a non-finite SfM centre"
            )));
        }
        if let Some(w) = camera_centre_at(lidar, &lidar_from_cam, t, params.max_gap_ns) {
            keyframe.push(i);
            src.push(c);
            dst.push(w);
        }
    }
    if src.len() < 3 {
        return Err(Error::InvalidArgument(format!(
            "only {} of {} keyframe timestamps fall inside the LiDAR trajectory \
             (sweeps no more than {} ms apart around them): the clocks or logs do not match",
            src.len(),
            sfm_centres.len(),
            params.max_gap_ns / 1_000_000
        )));
    }

    let n = src.len();
    let inliers_of = |s: &Sim3| -> Vec<usize> {
        (0..n)
            .filter(|&k| (s.transform_point(src[k]) - dst[k]).length() <= params.inlier_threshold_m)
            .collect()
    };
    // RANSAC over triplets, deterministic in the seed. Every triplet when
    // there are few, so small logs do not depend on the draw.
    let all_triplets = n * (n - 1) * (n - 2) / 6;
    let mut triplets = Vec::new();
    if all_triplets <= params.iterations {
        for a in 0..n {
            for b in a + 1..n {
                for c in b + 1..n {
                    triplets.push([a, b, c]);
                }
            }
        }
    } else {
        let draw = |k: u64| (unit(hash3(params.seed, k, 0x7A1)) * n as f64) as usize % n;
        let mut k = 0u64;
        while triplets.len() < params.iterations {
            let t = [draw(k), draw(k + 1), draw(k + 2)];
            k += 3;
            if t[0] != t[1] && t[1] != t[2] && t[0] != t[2] {
                triplets.push(t);
            }
        }
    }
    let mut best: Option<(Vec<usize>, Sim3)> = None;
    for t in triplets {
        let s3: Vec<DVec3> = t.iter().map(|&k| src[k]).collect();
        let d3: Vec<DVec3> = t.iter().map(|&k| dst[k]).collect();
        // Collinear or coincident triplets have no rotation: align_points says None.
        let Some(s) = align_points(&s3, &d3) else {
            continue;
        };
        let inliers = inliers_of(&s);
        if best.as_ref().is_none_or(|(b, _)| inliers.len() > b.len()) {
            best = Some((inliers, s));
        }
    }
    let Some((mut inliers, mut sim)) = best else {
        return Err(Error::InvalidArgument(
            "every triplet of keyframe centres is collinear: the similarity is undetermined".into(),
        ));
    };
    if inliers.len() < 3 {
        return Err(Error::InvalidArgument(format!(
            "no three keyframes agree within {} m under one similarity",
            params.inlier_threshold_m
        )));
    }
    for _ in 0..2 {
        let s_in: Vec<DVec3> = inliers.iter().map(|&k| src[k]).collect();
        let d_in: Vec<DVec3> = inliers.iter().map(|&k| dst[k]).collect();
        let Some(refit) = align_points(&s_in, &d_in) else {
            break;
        };
        let again = inliers_of(&refit);
        if again.len() < 3 {
            break;
        }
        sim = refit;
        inliers = again;
    }

    let lateral = lateral_ratio(&inliers.iter().map(|&k| dst[k]).collect::<Vec<_>>());
    if lateral < params.min_lateral_ratio {
        return Err(Error::InvalidArgument(format!(
            "the keyframe centres lie on a line (second spread {:.4} of the first, below {}): \
             the rotation about the drive is undetermined",
            lateral, params.min_lateral_ratio
        )));
    }
    let errors: Vec<f64> = inliers
        .iter()
        .map(|&k| (sim.transform_point(src[k]) - dst[k]).length())
        .collect();
    let rmse_m = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    let max_error_m = errors.iter().fold(0.0f64, |m, &e| m.max(e));
    Ok(TrajectoryAlignment {
        world_from_sfm: sim,
        matched: n,
        inliers: inliers.iter().map(|&k| keyframe[k]).collect(),
        rmse_m,
        max_error_m,
    })
}

/// sqrt(λ2 / λ1) of the points' covariance: 0 on a line, 1 for a round spread.
fn lateral_ratio(points: &[DVec3]) -> f64 {
    let mean = points.iter().copied().sum::<DVec3>() / points.len() as f64;
    let mut c = [[0.0f64; 3]; 3];
    for p in points {
        let d = (*p - mean).to_array();
        for (i, row) in c.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v += d[i] * d[j];
            }
        }
    }
    let (values, _) = crate::linalg::symmetric_eigen(&c);
    let mut v = values;
    v.sort_by(|a, b| b.total_cmp(a));
    if v[0] <= 0.0 {
        return 0.0;
    }
    (v[1].max(0.0) / v[0]).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    /// A drive with a turn: 10 Hz sweeps over 20 s, T_world_lidar.
    fn drive() -> Vec<(i64, Se3)> {
        (0..200)
            .map(|i| {
                let s = i as f64 * 0.1;
                let heading = (s / 20.0 * 1.2).min(1.2) * (s / 10.0).min(1.0);
                let p = DVec3::new(3.0 * s, 8.0 * (1.0 - (s / 8.0).cos()), 0.05 * s);
                (
                    i as i64 * 100_000_000,
                    Se3::new(DQuat::from_rotation_z(heading), p),
                )
            })
            .collect()
    }

    fn extrinsic() -> Se3 {
        // T_cam_lidar: the camera 0.3 m above the LiDAR, turned.
        Se3::new(
            DQuat::from_rotation_x(-1.2) * DQuat::from_rotation_z(0.1),
            DVec3::new(0.02, 0.3, -0.05),
        )
    }

    /// Keyframes between sweeps; their centres in an SfM frame that is the
    /// world under `truth.inverse()`, plus noise.
    fn keyframes(truth: &Sim3, noise_m: f64) -> Vec<(i64, DVec3)> {
        let lidar = drive();
        let lidar_from_cam = extrinsic().inverse();
        (0..25)
            .map(|k| {
                let t = 35_000_000 + k as i64 * 750_000_000;
                let w = camera_centre_at(&lidar, &lidar_from_cam, t, i64::MAX).unwrap();
                let h = hash3(9, k, 0);
                let jitter = DVec3::new(unit(h), unit(h ^ 1), unit(h ^ 2)) - DVec3::splat(0.5);
                (
                    t,
                    truth.inverse().transform_point(w + jitter * 2.0 * noise_m),
                )
            })
            .collect()
    }

    fn truth() -> Sim3 {
        Sim3 {
            scale: 4.7,
            rotation: DQuat::from_euler(glam::EulerRot::ZYX, 0.7, -0.2, 2.5),
            translation: DVec3::new(-12.0, 40.0, 3.5),
        }
    }

    #[test]
    fn recovers_a_known_similarity_through_the_extrinsic_and_interpolation() {
        let got = align_trajectories(
            &keyframes(&truth(), 0.01),
            &drive(),
            &extrinsic(),
            &Default::default(),
        )
        .unwrap();
        let s = got.world_from_sfm;
        assert!((s.scale / truth().scale - 1.0).abs() < 2e-3, "{s:?}");
        assert!(s.rotation.angle_between(truth().rotation) < 2e-3, "{s:?}");
        assert!(
            (s.translation - truth().translation).length() < 0.05,
            "{s:?}"
        );
        assert_eq!(got.inliers.len(), 25);
        assert!(got.rmse_m < 0.02, "{got:?}");
    }

    #[test]
    fn misplaced_keyframes_are_outliers_not_part_of_the_fit() {
        let mut kf = keyframes(&truth(), 0.01);
        for k in [3, 11, 12, 20] {
            kf[k].1 += DVec3::new(0.5, -0.4, 0.3); // metres in the world / 4.7
        }
        let got = align_trajectories(&kf, &drive(), &extrinsic(), &Default::default()).unwrap();
        let s = got.world_from_sfm;
        assert!((s.scale / truth().scale - 1.0).abs() < 2e-3, "{s:?}");
        assert!(s.rotation.angle_between(truth().rotation) < 2e-3, "{s:?}");
        for k in [3, 11, 12, 20] {
            assert!(
                !got.inliers.contains(&k),
                "keyframe {k} kept: {:?}",
                got.inliers
            );
        }
        assert_eq!(got.inliers.len(), 21);
        // Plain Umeyama over all pairs is pulled off by them.
        let lidar_from_cam = extrinsic().inverse();
        let dst: Vec<DVec3> = kf
            .iter()
            .map(|(t, _)| camera_centre_at(&drive(), &lidar_from_cam, *t, i64::MAX).unwrap())
            .collect();
        let src: Vec<DVec3> = kf.iter().map(|k| k.1).collect();
        let plain = align_points(&src, &dst).unwrap();
        assert!((plain.translation - truth().translation).length() > 0.05);
    }

    #[test]
    fn too_few_keyframes_unmatched_clocks_and_a_straight_line_are_refused() {
        let p = TrajectoryAlignParams::default();
        let kf = keyframes(&truth(), 0.0);
        let err = |r: Result<TrajectoryAlignment>| r.unwrap_err().to_string();
        assert!(err(align_trajectories(&kf[..2], &drive(), &extrinsic(), &p)).contains("three"));
        let late: Vec<(i64, DVec3)> = kf.iter().map(|(t, c)| (t + 100_000_000_000, *c)).collect();
        assert!(err(align_trajectories(&late, &drive(), &extrinsic(), &p)).contains("clocks"));
        // A straight drive: all centres on one line.
        let line: Vec<(i64, Se3)> = (0..100)
            .map(|i| {
                (
                    i * 100_000_000,
                    Se3::new(DQuat::IDENTITY, DVec3::new(i as f64, 0.0, 0.0)),
                )
            })
            .collect();
        let kf_line: Vec<(i64, DVec3)> = (0..10)
            .map(|k| (k * 900_000_000 + 5, DVec3::new(k as f64 * 0.1, 0.0, 0.0)))
            .collect();
        let e = err(align_trajectories(&kf_line, &line, &Se3::IDENTITY, &p));
        assert!(e.contains("collinear"), "{e}");
        // Nearly straight (1 mm of weave over 9 m): fits, but is refused.
        let weave = |x: f64| DVec3::new(x, 0.001 * (3.0 * x).sin(), 0.0);
        let line: Vec<(i64, Se3)> = (0..100)
            .map(|i| (i * 100_000_000, Se3::new(DQuat::IDENTITY, weave(i as f64))))
            .collect();
        let kf_line: Vec<(i64, DVec3)> = (0..10)
            .map(|k| (k * 900_000_000, weave(k as f64 * 9.0)))
            .collect();
        let e = err(align_trajectories(&kf_line, &line, &Se3::IDENTITY, &p));
        assert!(e.contains("lie on a line"), "{e}");
        let mut unsorted = drive();
        unsorted.swap(3, 4);
        assert!(err(align_trajectories(&kf, &unsorted, &extrinsic(), &p)).contains("increasing"));
    }
}
