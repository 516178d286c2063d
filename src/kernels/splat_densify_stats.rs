//! The densification statistics of one iteration: host wrapper of
//! `shaders/splat_densify_stats.wgsl` and its CPU reference side by side.
//!
//! Per Gaussian three floats, `[accum, count, max_radius]` (the original's
//! `xyz_gradient_accum`, `denom` and `max_radii2D`), updated only where the
//! Gaussian is visible in the view (`extent != 0`, the original's
//! `visibility_filter = radii > 0`):
//! - `accum += |(g.x W/2, g.y H/2)|` with `g` the loss gradient with
//!   respect to the splat's pixel-space mean. The original accumulates the
//!   norm of `viewspace_points.grad`, the gradient with respect to the NDC
//!   mean: its CUDA backward (`cuda_rasterizer/backward.cu`, `renderCUDA`)
//!   multiplies the pixel-space gradient by `ddelx_dx = 0.5 * W` and
//!   `ddely_dy = 0.5 * H` (pixel = ((ndc + 1) W - 1) / 2), and its 0.0002
//!   threshold is in those units, so we scale the same way.
//! - `count += 1`;
//! - `max_radius = max(max_radius, 3 sqrt(λ_max))`, `λ_max` the largest
//!   eigenvalue of the blurred 2D covariance (the inverse of the conic),
//!   as the original's rasterizer computes `radii` (`mid + sqrt(max(0.1,
//!   mid² - det))`), without its `ceil`, which cannot change a
//!   `radius > 20` test.
//!
//! Counts are f32 (as the original's `denom` tensor): exact to 2^24 views.
//! The reference computes in f32 in the device's order; sqrt and the
//! division may differ by a rounding on a device.

use rayon::prelude::*;

use super::wgsl::splat_densify_stats::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, TrackedBuffer};
use crate::splat::types::{Camera, Splat2d, Splat2dGrad};

pub const SHADER: &str = super::wgsl::splat_densify_stats::NAME;
const WG: u64 = 32;

/// The 3-sigma screen radius (px) of a visible splat, from its conic.
pub fn splat_radius(s: &Splat2d) -> f32 {
    let [a, b, c] = s.conic;
    let inv_det = 1.0 / (a * c - b * b);
    let mid = 0.5 * (a + c) * inv_det;
    let lambda = mid + (0.1f32).max(mid * mid - inv_det).sqrt();
    3.0 * lambda.sqrt()
}

/// CPU reference: accumulate one view's splats and splat gradients into
/// `stats` (`[accum, count, max_radius]` per Gaussian).
pub fn accumulate_reference(
    stats: &mut [[f32; 3]],
    splats: &[Splat2d],
    grads: &[Splat2dGrad],
    width: u32,
    height: u32,
) -> Result<()> {
    if splats.len() != stats.len() || grads.len() != stats.len() {
        return Err(Error::InvalidArgument(format!(
            "densify statistics: {} Gaussians, {} splats, {} splat gradients",
            stats.len(),
            splats.len(),
            grads.len()
        )));
    }
    let (hw, hh) = (0.5 * width as f32, 0.5 * height as f32);
    stats
        .par_iter_mut()
        .zip(splats.par_iter().zip(grads.par_iter()))
        .for_each(|(st, (s, g))| {
            if s.extent == [0.0, 0.0] {
                return;
            }
            let (gx, gy) = (g.mean[0] * hw, g.mean[1] * hh);
            st[0] += (gx * gx + gy * gy).sqrt();
            st[1] += 1.0;
            st[2] = st[2].max(splat_radius(s));
        });
    Ok(())
}

/// Record one accumulation into `stats` (`3 * n` floats, in place) from
/// `splats` (48-byte records) and `splat_grads` (36-byte records) of `n`
/// Gaussians rendered by `camera`: one dispatch, nothing read back.
pub fn record(
    batch: &mut Batch<'_>,
    splats: &TrackedBuffer,
    splat_grads: &TrackedBuffer,
    stats: &TrackedBuffer,
    n: u32,
    camera: &Camera,
) -> Result<()> {
    let n64 = n as u64;
    for (what, b, bytes) in [
        ("splats", splats, 48),
        ("splat gradients", splat_grads, 36),
        ("statistics", stats, 12),
    ] {
        if b.size() < bytes * n64 {
            return Err(Error::InvalidArgument(format!(
                "densify statistics: the {what} buffer holds {} bytes, {n} Gaussians need {}",
                b.size(),
                bytes * n64
            )));
        }
    }
    if camera.width == 0 || camera.height == 0 {
        return Err(Error::InvalidArgument(format!(
            "densify statistics: a {}x{} view",
            camera.width, camera.height
        )));
    }
    if n == 0 {
        return Ok(());
    }
    let ctx = batch.ctx();
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "accumulate")?,
        &Params {
            n,
            half_width: 0.5 * camera.width as f32,
            half_height: 0.5 * camera.height as f32,
            _pad: 0,
        },
        &[
            splats.as_entire_binding(),
            splat_grads.as_entire_binding(),
            stats.as_entire_binding(),
        ],
        fold_workgroups(
            n64.div_ceil(WG),
            ctx.limits().max_compute_workgroups_per_dimension,
        )?,
    )
}
