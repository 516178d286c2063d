#![allow(clippy::needless_range_loop)] // 3x3 sums read best indexed

//! Which directions a registered sweep's geometry actually pins, measured
//! from the surfaces it lies on rather than from the ICP's normal equations.
//!
//! The ICP's own test reads the eigenvalues of `JᵀWJ`, and a point-to-point
//! row constrains all three translations by construction (its Jacobian is
//! the identity), whatever the surface around the matched point looks like.
//! In a featureless tube the map voxels at the foot of the walls and the
//! sparse far ones are not planar, so their point-to-point rows make
//! translation along the axis look well conditioned while the residuals are
//! flat in it: the ICP then sticks to the map and the drive silently stops
//! (measured on `synth --scene tunnel`: 97 % drift, not one sweep flagged).
//!
//! Here every source point that lies, at the registered pose, in a planar
//! map voxel takes that voxel's normal `n` (only planar voxels: the least
//! spread of an edge, a pole or a single scan line across a far plane says
//! more about how the voxel happened to be sampled than about the surface)
//! and with `q̂` the unit direction from the sensor:
//!
//! * translation: along each principal direction `u` of the mean `n nᵀ`,
//!   the share of the sweep that looks along `u` — the mean of `(n·u)²`
//!   over the points whose normal is within 60° of `u` (`|n·u| >= 0.5`).
//!   Only those count: the normals of a plane seen along it tilt by a few
//!   degrees of noise (the road ahead, whose scan rings are metres apart),
//!   and a thousand such tilts add up to a share that is not there;
//! * rotation about the sensor: the eigenvalues of the mean `c cᵀ`,
//!   `c = q̂ × n` (a rotation `w` moves a point across its surface by
//!   `|q| c·w`; lever arms many times the noise, so no cut is needed).
//!
//! Both are unit-free (at most 1), so neither lever arms nor the metre/radian
//! scale set the test. A direction below [`MIN_TRANSLATION_SHARE`] /
//! [`MIN_ROTATION_SHARE`] is not constrained by the geometry. Measured on the
//! synthetic logs (`--lidar-only`, 1800 azimuth steps): the tunnel's
//! along-axis share is at most 0.0044 over 60 sweeps; the campus drive's
//! weakest translation share is 0.10 and weakest rotation share 0.05 over
//! 240 sweeps (from the second registration on), the tunnel's weakest
//! rotation share 0.013.

use glam::DVec3;

use super::voxel_map::VoxelMap;
use crate::linalg::symmetric_eigen;

/// A translation direction seen by less than this share of the sweep's
/// planar points is unconstrained (see the module notes for the measured
/// shares it separates).
pub const MIN_TRANSLATION_SHARE: f64 = 0.02;
/// The same for rotations about the sensor.
pub const MIN_ROTATION_SHARE: f64 = 2e-3;
/// A normal counts towards a translation direction within this cosine.
pub const STRONG_COSINE: f64 = 0.5;
/// Fewer source points in planar map voxels than this measure nothing (the
/// second sweep, registered on a map of one downsampled sweep, has about 50).
pub const MIN_SAMPLES: usize = 100;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Localizability {
    /// The share along each principal direction (unit eigenvectors of the
    /// mean `n nᵀ`, columns, world axes).
    pub translation: ([f64; 3], [[f64; 3]; 3]),
    /// The same for rotations about the sensor (the mean `c cᵀ`).
    pub rotation: ([f64; 3], [[f64; 3]; 3]),
    /// Source points that fell in planar map voxels.
    pub samples: usize,
}

/// The principal directions of `rows` (eigenvectors of the mean `r rᵀ`,
/// columns) and each one's share: the mean of `(r·u)²` over the rows with
/// `|r·u| >= strong` (with `strong` = 0, the eigenvalues).
fn shares(rows: &[DVec3], strong: f64) -> ([f64; 3], [[f64; 3]; 3]) {
    let mut m = [[0.0f64; 3]; 3];
    for r in rows {
        let r = r.to_array();
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] += r[i] * r[j];
            }
        }
    }
    let (_, vectors) = symmetric_eigen(&m);
    let values = std::array::from_fn(|k| {
        let u = column(&vectors, k);
        let sum: f64 = rows
            .iter()
            .map(|r| r.dot(u))
            .filter(|d| d.abs() >= strong)
            .map(|d| d * d)
            .sum();
        sum / rows.len() as f64
    });
    (values, vectors)
}

/// The unit vector in column `k` of `vectors`.
fn column(vectors: &[[f64; 3]; 3], k: usize) -> DVec3 {
    DVec3::new(vectors[0][k], vectors[1][k], vectors[2][k])
}

/// The axis (0, 1, 2) a unit vector is dominated by (lowest on ties).
fn dominant(v: DVec3) -> usize {
    let a = v.abs();
    if a.x >= a.y && a.x >= a.z {
        0
    } else if a.y >= a.z {
        1
    } else {
        2
    }
}

impl Localizability {
    /// Measure it for `moved` (source points at the registered pose, world
    /// frame) on `map`, the sensor at `sensor`. None when fewer than
    /// [`MIN_SAMPLES`] points fall in planar map voxels.
    pub fn measure(moved: &[DVec3], sensor: DVec3, map: &VoxelMap) -> Option<Localizability> {
        let mut normals = Vec::with_capacity(moved.len());
        let mut arms = Vec::with_capacity(moved.len());
        for &p in moved {
            let Some(n) = map.plane_normal_at(p) else {
                continue;
            };
            let q = p - sensor;
            let len = q.length();
            if len <= 1e-9 {
                continue;
            }
            normals.push(n);
            arms.push((q / len).cross(n));
        }
        if normals.len() < MIN_SAMPLES {
            return None;
        }
        Some(Localizability {
            translation: shares(&normals, STRONG_COSINE),
            rotation: shares(&arms, 0.0),
            samples: normals.len(),
        })
    }

    /// Unconstrained directions (unit, world axes): rotations, translations.
    pub fn unconstrained(&self) -> (Vec<DVec3>, Vec<DVec3>) {
        let pick = |(values, vectors): &([f64; 3], [[f64; 3]; 3]), min: f64| -> Vec<DVec3> {
            (0..3)
                .filter(|&k| values[k] < min)
                .map(|k| column(vectors, k))
                .collect()
        };
        (
            pick(&self.rotation, MIN_ROTATION_SHARE),
            pick(&self.translation, MIN_TRANSLATION_SHARE),
        )
    }

    /// The unconstrained directions as a mask over [rx, ry, rz, tx, ty, tz]
    /// (each direction's dominant axis), as [`super::icp::axis_names`] reads.
    pub fn unconstrained_axes(&self) -> u8 {
        let (rotations, translations) = self.unconstrained();
        let mut mask = 0u8;
        for r in rotations {
            mask |= 1 << dominant(r);
        }
        for t in translations {
            mask |= 1 << (3 + dominant(t));
        }
        mask
    }

    /// The smallest shares: (rotation, translation).
    pub fn weakest(&self) -> (f64, f64) {
        (self.rotation.0[0], self.translation.0[0])
    }
}

/// `pose` with the parts of its increment from `prior` that lie along the
/// unconstrained directions taken back, so the prior holds there. The
/// increment is the ICP's: `R = exp(w) R_prior`, `t = t_prior + v` (world
/// axes, rotation about the sensor).
pub fn keep_prior_along(
    prior: &crate::geometry::pose::Se3,
    pose: &crate::geometry::pose::Se3,
    rotations: &[DVec3],
    translations: &[DVec3],
) -> crate::geometry::pose::Se3 {
    let mut w = (pose.rotation * prior.rotation.inverse()).to_scaled_axis();
    if w.length() > std::f64::consts::PI {
        // The shorter way round (a quaternion and its negation).
        w = (-(pose.rotation * prior.rotation.inverse())).to_scaled_axis();
    }
    let mut v = pose.translation - prior.translation;
    for u in rotations {
        w -= u * u.dot(w);
    }
    for u in translations {
        v -= u * u.dot(v);
    }
    crate::geometry::pose::Se3::new(
        (glam::DQuat::from_scaled_axis(w) * prior.rotation).normalize(),
        prior.translation + v,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose::Se3;

    /// Points on the walls and floor of a square corridor along x, with a
    /// little deterministic noise, in a map of 1 m voxels.
    fn corridor(noise: f64) -> Vec<DVec3> {
        let mut out = Vec::new();
        let jitter = |i: usize| noise * (((i * 7919) % 101) as f64 / 50.0 - 1.0);
        let mut i = 0;
        for xi in 0..400 {
            let x = -20.0 + xi as f64 * 0.1;
            for k in 0..40 {
                let s = -2.0 + k as f64 * 0.1;
                for p in [
                    DVec3::new(x, s, jitter(i)),
                    DVec3::new(x, 2.0 + jitter(i + 1), s + 2.0),
                    DVec3::new(x, -2.0 + jitter(i + 2), s + 2.0),
                ] {
                    out.push(p);
                    i += 3;
                }
            }
        }
        shuffled(out)
    }

    /// In no particular order, as sweeps fill a map's voxels (the map keeps
    /// a voxel's first points).
    fn shuffled(points: Vec<DVec3>) -> Vec<DVec3> {
        let mut keyed: Vec<(u64, DVec3)> = points
            .into_iter()
            .enumerate()
            .map(|(i, p)| (crate::synth::rng::mix(i as u64), p))
            .collect();
        keyed.sort_by_key(|k| k.0);
        keyed.into_iter().map(|k| k.1).collect()
    }

    #[test]
    fn a_corridor_leaves_translation_along_it_free_and_nothing_else() {
        let points = corridor(0.01);
        let mut map = VoxelMap::new(1.0, 20);
        map.add(&points);
        let sensor = DVec3::new(0.0, 0.0, 1.5);
        let source: Vec<DVec3> = points.iter().step_by(5).copied().collect();
        let l = Localizability::measure(&source, sensor, &map).unwrap();
        let (rot, trans) = l.weakest();
        assert!(
            trans < 0.1 * MIN_TRANSLATION_SHARE,
            "along the corridor: share {trans}"
        );
        assert!(
            rot > 10.0 * MIN_ROTATION_SHARE,
            "rotations should be constrained: {rot}"
        );
        assert_eq!(super::super::icp::axis_names(l.unconstrained_axes()), "tx");
        // A wall closing the corridor (beyond its last points, 20 m ahead)
        // constrains x too.
        let mut wall = Vec::new();
        for k in 0..80 {
            for j in 0..80 {
                wall.push(DVec3::new(20.5, -2.0 + k as f64 * 0.05, j as f64 * 0.05));
            }
        }
        let closed: Vec<DVec3> = points.iter().copied().chain(shuffled(wall)).collect();
        let mut map = VoxelMap::new(1.0, 20);
        map.add(&closed);
        let source: Vec<DVec3> = closed.iter().step_by(5).copied().collect();
        let l = Localizability::measure(&source, sensor, &map).unwrap();
        assert_eq!(l.unconstrained_axes(), 0, "{l:?}");
        // Too few points in planar voxels: nothing measured.
        let far = vec![DVec3::new(500.0, 0.0, 0.0); 1000];
        assert!(Localizability::measure(&far, sensor, &map).is_none());
    }

    #[test]
    fn the_prior_is_kept_along_the_free_directions_only() {
        let prior = Se3::new(
            glam::DQuat::from_rotation_z(0.3),
            DVec3::new(10.0, 2.0, 1.0),
        );
        let pose = Se3::new(
            glam::DQuat::from_rotation_x(0.01) * glam::DQuat::from_rotation_z(0.32),
            DVec3::new(10.5, 2.2, 0.9),
        );
        let kept = keep_prior_along(&prior, &pose, &[], &[DVec3::X]);
        assert!((kept.translation - DVec3::new(10.0, 2.2, 0.9)).length() < 1e-12);
        assert!(kept.rotation.angle_between(pose.rotation) < 1e-9);
        let kept = keep_prior_along(&prior, &pose, &[DVec3::Z], &[]);
        assert!((kept.translation - pose.translation).length() < 1e-12);
        let yaw = |q: glam::DQuat| q.to_euler(glam::EulerRot::ZYX).0;
        assert!(
            (yaw(kept.rotation) - 0.3).abs() < 1e-3,
            "{:?}",
            kept.rotation
        );
        let same = keep_prior_along(&prior, &pose, &[], &[]);
        assert!((same.translation - pose.translation).length() < 1e-12);
        assert!(same.rotation.angle_between(pose.rotation) < 1e-9);
    }
}
