//! Rig-aware bundle adjustment: Levenberg–Marquardt over rigid six-face cube
//! rigs and 3D points, with a robust loss and the Schur complement.
//!
//! # Model
//!
//! Every keyframe is one rig of six cube-face pinhole cameras sharing one
//! optical centre. The only per-keyframe unknown is the rig pose
//! `rig_from_world` (`T_rig_world`); each observation carries the constant
//! rotation `face_from_rig` of the face it was measured on, so the rig is
//! rigid by construction. For a point `X`:
//!
//! ```text
//! X_rig  = R X + t                      (rig_from_world)
//! X_face = face_from_rig X_rig
//! r      = focal_px * (X_face.xy / X_face.z - xy)      [pixels]
//! ```
//!
//! An observation is used only while `X_face.z > 0` (and its residual is
//! finite); otherwise it is left out of that evaluation and counted in
//! [`BundleReport::behind_camera`]. A step that would push *more*
//! observations behind their faces than the current estimate has is
//! rejected, so the solver cannot lower the cost by hiding residuals.
//!
//! # Parametrisation
//!
//! A pose is updated by a left-multiplied rotation increment and an additive
//! camera-centre increment, `δ = (ω, δc) ∈ so(3) × R³`:
//!
//! ```text
//! R' = exp(ω) R,   C' = C + δc,   t' = -R' C'      (C = -Rᵀ t, the rig centre in the world)
//! ```
//!
//! Rotating by `exp(ω)` on the left turns the rig about its own centre, so
//! `ω` and `δc` are decoupled, and holding one component of a centre fixed
//! (the scale anchor) is an exact linear constraint. Points are updated
//! additively in the world frame. Jacobians are analytic.
//!
//! # Gauge
//!
//! * `fixed_poses` are held constant, bit for bit (typically keyframe 0).
//!   This fixes rotation and translation of the world.
//! * `scale_anchor = Some(k)`: the component of pose `k`'s *camera centre*
//!   with the largest magnitude relative to the centre of the reference pose
//!   (the fixed pose with the lowest index, or the world origin when no pose
//!   is fixed), chosen once from the initial estimate, is held constant (to
//!   the rounding of converting `C` back to `t = -R C`). With
//!   the reference pose fixed this removes the free similarity scale of
//!   monocular SfM. Without an anchor the scale direction is held only by the
//!   LM damping.
//!
//! # Solver
//!
//! Robust loss by IRLS: with `s = |r|²` the cost is `½ Σ ρ(s)` and every
//! residual is weighted by `ρ'(s)` in the Gauss–Newton normal equations.
//! Marquardt damping adds `λ·clamp(diag H, 1e-6, 1e32)`. The 3×3 point
//! blocks are eliminated (Schur complement) and the dense reduced camera
//! system `(6F)×(6F)` (`F` free poses, at most 2000) is solved by a blocked
//! Cholesky factorisation; a factorisation failure counts as a rejected step
//! (the damping grows). Steps are accepted when the cost falls; `λ` follows
//! Nielsen's rule. The solver stops when an accepted step lowers the cost by
//! less than `function_tolerance` relative, when the predicted decrease of a
//! rejected step is below that, when `λ` exceeds 1e16, or after
//! `max_iterations` attempted steps (each linear solve counts as one).
//!
//! Points seen from a single rig (or from none) are accepted: their depth is
//! then held only by the damping, so they stay finite but can wander along
//! their ray; callers should drop them for best conditioning.
//!
//! # Determinism
//!
//! Parallel work (rayon) writes disjoint outputs; every sum runs in a fixed
//! order (per-pose sums in point order, per-point sums in pose order, costs in
//! fixed observation chunks), so results are bit-identical for any thread
//! count.
//!
//! # Files
//!
//! One file per concern, in the order a call uses them, each with the
//! tests of what it does:
//!
//! * `problem.rs`: the public types, input validation and the layout
//!   (pairs, free-pose blocks, the anchor) computed once per call.
//! * `linearize.rs`: residuals, analytic Jacobians, the robust cost and
//!   the blocked normal equations at one estimate.
//! * `schur.rs`: the damped step by the Schur complement and a dense
//!   Cholesky of the reduced camera system ([`crate::linalg::cholesky()`]).
//! * `levenberg_marquardt.rs`: [`adjust`], the loop that accepts or
//!   rejects steps and fills the [`BundleReport`].

mod levenberg_marquardt;
mod linearize;
mod problem;
mod schur;
#[cfg(test)]
mod test_scene;

pub use levenberg_marquardt::adjust;
pub use linearize::{face_poses, residuals_px};
pub use problem::{BundleOptions, BundleReport, Loss, Observation, Problem};
