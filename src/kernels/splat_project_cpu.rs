//! The fast CPU path of the projection's backward pass: exactly
//! [`super::splat_project_bwd::project_backward_reference`]'s gradients
//! (checked in `tests/splat_cpu_fast.rs`), without its two costs that are
//! not the derivative itself:
//! - the reference runs the forward of every Gaussian again to learn which
//!   are culled; a view sees a fraction of a scene (a cube face about a
//!   sixth), and the forward's records already say which: a culled record
//!   is all zeros exactly when `project_one` returns None, so those
//!   Gaussians keep their zero gradients without being visited;
//! - the reference collects a 480-byte gradient per Gaussian and then
//!   stores them into the output one after another; here each Gaussian's
//!   gradients are written straight into its slots of the output, in
//!   parallel (every Gaussian owns its slots, so the result is the same on
//!   any number of threads).
//!
//! The visible Gaussians go through the reference's own `backward_one`, so
//! every number is the reference's.

use rayon::prelude::*;

use super::splat_intersect::is_culled;
use super::splat_project_bwd::backward_one;
use super::splat_project_fwd::CameraF64;
use crate::splat::types::{Camera, Gaussians, Splat2d, Splat2dGrad, SH_REST};

/// Gaussians per rayon task: one visible Gaussian's backward is about a
/// microsecond, a culled one a few nanoseconds.
const MIN_TASK: usize = 256;

/// [`super::splat_project_bwd::project_backward_reference`] on every core.
/// `splats` are `project_reference(g, cam, sh_degree)` (or the fast
/// forward's, which is the same), `grads` one per Gaussian; inputs as the
/// reference takes them.
pub fn project_backward_cpu(
    g: &Gaussians,
    cam: &Camera,
    sh_degree: u32,
    splats: &[Splat2d],
    grads: &[Splat2dGrad],
) -> Gaussians {
    let c = CameraF64::new(cam);
    let mut out = g.zeros_like();
    let Gaussians {
        means,
        log_scales,
        quats,
        opacity_logits,
        sh_dc,
        sh_rest,
    } = &mut out;
    (
        means.par_iter_mut(),
        log_scales.par_iter_mut(),
        quats.par_iter_mut(),
        opacity_logits.par_iter_mut(),
        sh_dc.par_iter_mut(),
        sh_rest.par_chunks_mut(SH_REST),
    )
        .into_par_iter()
        .enumerate()
        .with_min_len(MIN_TASK)
        .for_each(|(i, (mean, log_scale, quat, opacity_logit, dc, rest))| {
            if is_culled(&splats[i]) {
                return;
            }
            let Some(gg) = backward_one(g, i, &c, sh_degree, &grads[i]) else {
                return;
            };
            // The reference's `store`: each f64 rounded to f32.
            let f = |v: f64| v as f32;
            *mean = gg.mean.map(f);
            *log_scale = gg.log_scale.map(f);
            *quat = gg.quat.map(f);
            *opacity_logit = f(gg.opacity_logit);
            *dc = gg.sh[0].map(f);
            for k in 1..16 {
                for ch in 0..3 {
                    rest[3 * (k - 1) + ch] = f(gg.sh[k][ch]);
                }
            }
        });
    out
}
