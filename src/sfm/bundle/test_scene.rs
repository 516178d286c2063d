//! Synthetic rig drives shared by the bundle adjustment tests: a seeded
//! path of six-face rigs, points around it observed on the faces their
//! directions select (with pixel noise and optional gross outliers), a
//! seeded perturbation, and the error measures the tests assert on.

use glam::{DMat3, DQuat, DVec2, DVec3};

use super::linearize::centre_of;
use super::{BundleOptions, Loss, Observation, Problem};
use crate::geometry::cubemap::Face;
use crate::geometry::pose::Se3;
use crate::synth::rng::{normal, Stream};

pub(super) const FOCAL: f64 = 256.0;

pub(super) fn face_rotations() -> [DMat3; 6] {
    Face::ALL.map(|f| f.rotation_pano_face().transpose())
}

pub(super) struct Scene {
    pub(super) truth_poses: Vec<Se3>,
    pub(super) truth_points: Vec<DVec3>,
    pub(super) problem: Problem,
    pub(super) outlier: Vec<bool>,
}

pub(super) fn gauss(s: &mut Stream) -> f64 {
    normal(s.next_u64())
}

pub(super) fn gauss3(s: &mut Stream) -> DVec3 {
    DVec3::new(gauss(s), gauss(s), gauss(s))
}

/// Rig path with turns; points around it; each point observed from every
/// rig within `range` m, on the face its direction selects.
pub(super) fn scene(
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
            let rot = DQuat::from_rotation_y(0.3 * kf) * DQuat::from_rotation_x(0.05 * kf.sin());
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
pub(super) fn perturb(
    s: &mut Scene,
    seed: u64,
    deg: f64,
    metres: f64,
    anchor: Option<(usize, usize)>,
) {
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
pub(super) fn pose_error(est: &[Se3], truth: &[Se3]) -> (f64, f64) {
    est.iter()
        .zip(truth)
        .fold((0.0f64, 0.0f64), |(r, t), (e, g)| {
            let dr = e.rotation.angle_between(g.rotation).to_degrees();
            let dt = (centre_of(e) - centre_of(g)).length();
            (r.max(dr), t.max(dt))
        })
}

pub(super) fn largest_component(d: DVec3) -> usize {
    let a = d.abs();
    if a.x >= a.y && a.x >= a.z {
        0
    } else if a.y >= a.z {
        1
    } else {
        2
    }
}

pub(super) fn gauge_options(s: &Scene, loss: Loss) -> (BundleOptions, (usize, usize)) {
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
