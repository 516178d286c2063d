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
/// `splats` (48-byte records) and `splat_grads` (40-byte records) of `n`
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
        ("splat gradients", splat_grads, 40),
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

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/splat_densify_stats.toml`).
#[cfg(feature = "conformance")]
pub mod cases {
    use std::sync::Arc;

    use super::*;
    use crate::gpu::GpuContext;
    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec};

    /// Splats, their gradients and the statistics before the case.
    pub type State = (Vec<Splat2d>, Vec<Splat2dGrad>, Vec<[f32; 3]>);

    fn unit(w: u32) -> f32 {
        (w >> 8) as f32 / (1u32 << 24) as f32
    }

    /// Splats, their gradients and earlier statistics of `n` Gaussians:
    /// about a fifth culled (all zeros), conics of 1 to 30 px standard
    /// deviation, pixel gradients about 1e-5; `extremes` adds gradients of
    /// 0, ±1e15 and 1e-30, needle-thin and huge splats, and earlier radii
    /// of 1e30.
    pub fn state(data: &str, n: usize, seed: u64) -> Result<State> {
        if !matches!(data, "random" | "extremes") {
            return Err(Error::InvalidArgument(format!(
                "unknown densify stats data '{data}'"
            )));
        }
        let w = random_words(8 * n as u64, seed);
        let mut splats = Vec::with_capacity(n);
        let mut grads = Vec::with_capacity(n);
        let mut stats = Vec::with_capacity(n);
        for i in 0..n {
            let r = |k: usize| unit(w[8 * i + k]);
            let signed = |k: usize| 2.0 * r(k) - 1.0;
            let culled = w[8 * i].is_multiple_of(5);
            let (mut sx, mut sy, rho) = (1.0 + 29.0 * r(1), 1.0 + 29.0 * r(2), 0.9 * signed(3));
            let mut g = [1e-5 * signed(4), 1e-5 * signed(5)];
            let mut prior = [1e-3 * r(6), (w[8 * i + 7] % 50) as f32, 30.0 * r(6)];
            if data == "extremes" && w[8 * i + 7].is_multiple_of(2) {
                match w[8 * i + 6] % 5 {
                    0 => g = [0.0, 0.0],
                    1 => g = [1e15 * signed(4), -1e15],
                    2 => g = [1e-30, -1e-30],
                    3 => (sx, sy) = (0.55, 3000.0),
                    _ => prior = [0.0, 0.0, 1e30],
                }
            }
            // Conic of the covariance [[sx², ρ sx sy], [ρ sx sy, sy²]].
            let (a, b, c) = (sx * sx, rho * sx * sy, sy * sy);
            let det = a * c - b * b;
            let s = if culled {
                Splat2d::default()
            } else {
                Splat2d {
                    mean: [100.0 * r(1), 100.0 * r(2)],
                    conic: [c / det, -b / det, a / det],
                    depth: 1.0 + r(3),
                    colour: [r(4), r(5), r(6)],
                    opacity: r(7),
                    extent: [3.0 * sx, 3.0 * sy],
                }
            };
            splats.push(s);
            grads.push(Splat2dGrad {
                mean: g,
                conic: [signed(1), signed(2), signed(3)],
                colour: [0.1; 3],
                opacity: 0.5,
                depth: 0.25,
            });
            stats.push(prior);
        }
        Ok((splats, grads, stats))
    }

    fn close(a: f32, b: f32) -> bool {
        a == b || (a as f64 - b as f64).abs() <= 1e-5 * (a.abs().max(b.abs()) as f64) + 1e-30
    }

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["views"])?;
        let views = case.u32_or("views", 2)?;
        let n = case.n as usize;
        let (splats, grads, stats) = state(&case.data, n, case.seed)?;
        let camera = Camera {
            width: 64,
            height: 48,
            fx: 50.0,
            fy: 50.0,
            cx: 32.0,
            cy: 24.0,
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
            model: crate::splat::types::CameraModel::Pinhole,
        };
        let upload = |label: &str, bytes: &[u8]| -> Result<TrackedBuffer> {
            let b = ctx.storage_buffer(label, (bytes.len() as u64).max(4))?;
            ctx.write_bytes(&b, 0, bytes);
            Ok(b)
        };
        let ds = upload("stats splats", bytemuck::cast_slice(&splats))?;
        let dg = upload("stats splat grads", bytemuck::cast_slice(&grads))?;
        let dst = upload("stats", bytemuck::cast_slice(&stats))?;
        let mut batch = ctx.batch("densify stats conformance");
        for _ in 0..views {
            record(&mut batch, &ds, &dg, &dst, n as u32, &camera)?;
        }
        let slot = batch.read(&dst, 0, 12 * n as u64);
        let back = batch.finish()?;
        let mut got = back.floats(slot);
        got.truncate(3 * n);
        let mut want = stats;
        for _ in 0..views {
            accumulate_reference(&mut want, &splats, &grads, camera.width, camera.height)?;
        }
        let want: Vec<f32> = want.into_iter().flatten().collect();
        let mut report = CaseReport {
            elements: n as u64,
            compared: 3 * n as u64,
            extreme_share: share_of(&grads, |g| {
                g.mean[0] == 0.0 || g.mean[0].abs() >= 1e14 || g.mean[0].abs() < 1e-20
            }),
            ..Default::default()
        };
        if got.len() != want.len() {
            report.mismatch = Some(format!("{} floats for {}", got.len(), want.len()));
        } else if let Some(j) = (0..want.len()).find(|&j| !close(got[j], want[j])) {
            report.mismatch = Some(format!(
                "Gaussian {} stat {}: gpu {} vs reference {} (splat {:?}, grad {:?})",
                j / 3,
                j % 3,
                got[j],
                want[j],
                splats[j / 3],
                grads[j / 3].mean
            ));
        }
        Ok(report)
    }
}
