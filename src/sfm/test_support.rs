//! Seeded synthetic geometry shared by the solver tests.

use glam::{DQuat, DVec3};

use crate::synth::rng::{hash3, normal};

/// Angle (rad) of `a b^-1`, accurate near zero (glam's `angle_between`
/// goes through `acos` and bottoms out at ~3e-8).
pub fn rot_angle(a: DQuat, b: DQuat) -> f64 {
    let d = a * b.inverse();
    2.0 * d.xyz().length().atan2(d.w.abs())
}

/// A uniformly random unit vector, draw `i` of `seed`.
pub fn unit_vec(seed: u64, i: u64) -> DVec3 {
    DVec3::new(
        normal(hash3(seed, i, 1)),
        normal(hash3(seed, i, 2)),
        normal(hash3(seed, i, 3)),
    )
    .normalize()
}

/// A bearing perturbed by an isotropic angular noise of `sigma` rad per
/// tangent axis.
pub fn noisy(v: DVec3, sigma: f64, seed: u64, i: u64) -> DVec3 {
    let u = v.normalize();
    let (e1, e2) = u.any_orthonormal_pair();
    (u + e1 * sigma * normal(hash3(seed, i, 11)) + e2 * sigma * normal(hash3(seed, i, 12)))
        .normalize()
}
