//! SfM poses against ground truth, after the similarity that best maps the
//! estimated rigs onto the true ones (monocular SfM fixes neither scale nor
//! world frame): rotation from the orientations, scale and offset from the
//! centres (`geometry::similarity::align_poses`; centres alone leave the
//! roll about a straight drive undetermined). Rotation errors are those of the aligned
//! orientations; centre errors are in metres and as a share of the
//! trajectory length.

use glam::DVec3;
use serde::Serialize;

use crate::geometry::pose::Se3;
use crate::geometry::similarity::{align_poses, Sim3};

#[derive(Debug, Clone, Serialize)]
pub struct PoseAccuracy {
    pub keyframes: usize,
    pub median_rotation_error_deg: f64,
    pub max_rotation_error_deg: f64,
    pub median_centre_error_m: f64,
    pub rmse_centre_error_m: f64,
    pub max_centre_error_m: f64,
    pub trajectory_length_m: f64,
    /// RMS centre error over the trajectory length, percent.
    pub centre_error_percent: f64,
    /// `S_truth_sfm`.
    pub alignment: Sim3,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// `pairs`: (estimated `rig_from_sfm`, true `T_world_rig`) per registered
/// keyframe; `trajectory_length_m`: the true path length they span.
/// None with fewer than two keyframes or centres that do not move.
pub fn evaluate(pairs: &[(Se3, Se3)], trajectory_length_m: f64) -> Option<PoseAccuracy> {
    let est: Vec<Se3> = pairs.iter().map(|p| p.0.inverse()).collect();
    let src: Vec<DVec3> = est.iter().map(|p| p.translation).collect();
    let truths: Vec<Se3> = pairs.iter().map(|p| p.1).collect();
    let s = align_poses(&est, &truths)?;
    let mut rot = Vec::with_capacity(pairs.len());
    let mut centre = Vec::with_capacity(pairs.len());
    for ((e, (_, truth)), c) in est.iter().zip(pairs).zip(&src) {
        let aligned = s.rotation * e.rotation;
        rot.push(aligned.angle_between(truth.rotation).to_degrees());
        centre.push((s.transform_point(*c) - truth.translation).length());
    }
    let rmse = (centre.iter().map(|c| c * c).sum::<f64>() / centre.len() as f64).sqrt();
    let max_rot = rot.iter().copied().fold(0.0, f64::max);
    let max_centre = centre.iter().copied().fold(0.0, f64::max);
    Some(PoseAccuracy {
        keyframes: pairs.len(),
        median_rotation_error_deg: median(&mut rot),
        max_rotation_error_deg: max_rot,
        median_centre_error_m: median(&mut centre),
        rmse_centre_error_m: rmse,
        max_centre_error_m: max_centre,
        trajectory_length_m,
        centre_error_percent: if trajectory_length_m > 0.0 {
            100.0 * rmse / trajectory_length_m
        } else {
            f64::NAN
        },
        alignment: s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    #[test]
    fn a_similar_copy_has_no_error_and_a_bent_one_does() {
        let truth: Vec<Se3> = (0..6)
            .map(|i| {
                let f = i as f64;
                Se3::new(
                    DQuat::from_rotation_y(0.2 * f),
                    DVec3::new(f, 0.1 * f * f, 0.0),
                )
            })
            .collect();
        let s = Sim3 {
            scale: 0.3,
            rotation: DQuat::from_rotation_z(1.0),
            translation: DVec3::new(2.0, 0.0, -1.0),
        };
        let inv = s.inverse();
        // An SfM world that is `inv` of the truth: rig_from_sfm = (S_sfm_world T_world_rig)^-1.
        let pairs: Vec<(Se3, Se3)> = truth
            .iter()
            .map(|t| {
                let world_rig = Se3::new(
                    inv.rotation * t.rotation,
                    inv.transform_point(t.translation),
                );
                (world_rig.inverse(), *t)
            })
            .collect();
        let a = evaluate(&pairs, 5.0).unwrap();
        assert!(a.median_rotation_error_deg < 1e-5, "{a:?}");
        assert!(a.max_centre_error_m < 1e-9, "{a:?}");
        assert!((a.alignment.scale - s.scale).abs() < 1e-9);

        let mut bent = pairs.clone();
        bent[3].0 = Se3::new(DQuat::from_rotation_x(0.01), DVec3::ZERO) * bent[3].0;
        let b = evaluate(&bent, 5.0).unwrap();
        // The mean rotation absorbs a sixth of the bend.
        let want = 0.01f64.to_degrees() * 5.0 / 6.0;
        assert!((b.max_rotation_error_deg - want).abs() < 0.01, "{b:?}");
        assert!(b.max_centre_error_m > 1e-4, "{b:?}");
    }
}
