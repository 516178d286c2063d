//! The LiDAR depth loss of a rendered view: host wrapper of
//! `shaders/splat_depth_loss.wgsl` and its CPU reference side by side.
//!
//! The rasterizer composites each splat's depth `d_i` (the camera's: `z`
//! for the pinhole, the distance for the panorama) like a colour over a
//! zero background, `D = Σ_i d_i α_i T_i`, and leaves the final
//! transmittance `T`. Where the view's sparse LiDAR target has a depth
//! `z > 0` and the pixel is covered (`A = 1 - T > min_opacity`: an empty
//! pixel has no depth to correct; the photometric loss fills it), the
//! expected depth is `E = D / A` and the relative residual `r = (E - z) /
//! z` (relative, so near and far returns pull alike and the loss needs no
//! unit). The loss is
//!
//! ```text
//! L = weight / count · Σ_p ρ(r_p),   ρ(r) = r² / 2 (|r| ≤ δ),  δ (|r| - δ / 2) otherwise
//! ```
//!
//! (Huber with knee `δ`: a LiDAR return that does not belong to the
//! surface rendered there, a thin pole or the edge of a facade seen from
//! the scanner a few centimetres away, pulls with a bounded force), with
//! `count` the target's pixels. Its gradient: `dL/dE = weight / count ·
//! clamp(r, -δ, δ) / z`, and through `E = D / A`: `dL/dD = dL/dE / A`,
//! `dL/dT = dL/dE · E / A` (`∂E/∂T = D / A²`). The rasterizer's backward
//! pass takes both ([`super::splat_raster_bwd`]).

use std::sync::Arc;

use super::wgsl::splat_depth_loss::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, ReadSlot, Readback, TrackedBuffer};

pub const SHADER: &str = super::wgsl::splat_depth_loss::NAME;
/// Pixels per workgroup of the per-pixel pass.
const WG: u64 = 64;

/// The loss's constants for one view (the trainer schedules `weight`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthLossParams {
    pub weight: f32,
    /// Huber's knee on the relative residual.
    pub huber: f32,
    /// Pixels whose opacity `1 - T` is at most this have no loss.
    pub min_opacity: f32,
}

/// Defaults: the knee at a 10 % relative error, pixels at least 5 % covered.
pub const HUBER: f32 = 0.1;
pub const MIN_OPACITY: f32 = 0.05;

/// What the loss pass reports.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DepthTotals {
    pub loss: f64,
    /// Pixels with a target that were covered (the loss's terms).
    pub used: u64,
    /// Mean `|r|` over them: the depth error relative to the LiDAR.
    pub mean_abs_rel: f64,
}

/// The reference's output: totals and (dL/dD, dL/dT) per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthLossOutput {
    pub totals: DepthTotals,
    pub v_depth: Vec<f32>,
}

/// Pixels of `target` with a depth (> 0).
pub fn target_pixels(target: &[f32]) -> u64 {
    target.iter().filter(|&&z| z > 0.0).count() as u64
}

/// One pixel: (ρ, dL/dD, dL/dT, |r|) in f64, or None without a loss there.
pub fn pixel_reference(
    d: f64,
    t: f64,
    z: f64,
    p: &DepthLossParams,
    inv_count: f64,
) -> Option<(f64, f64, f64, f64)> {
    let a = 1.0 - t;
    if !(z > 0.0 && a > p.min_opacity as f64) {
        return None;
    }
    let e = d / a;
    let r = (e - z) / z;
    let knee = p.huber as f64;
    let rho = if r.abs() <= knee {
        0.5 * r * r
    } else {
        knee * (r.abs() - 0.5 * knee)
    };
    let g = p.weight as f64 * inv_count * r.clamp(-knee, knee) / z;
    Some((rho, g / a, g * e / a, r.abs()))
}

/// The CPU reference (f64 sums) of the loss over a view: `depth` and
/// `final_t` as the rasterizer leaves them, `target` 0 where there is no
/// LiDAR depth.
pub fn depth_loss_reference(
    depth: &[f32],
    final_t: &[f32],
    target: &[f32],
    p: &DepthLossParams,
) -> DepthLossOutput {
    let count = target_pixels(target);
    let inv_count = if count > 0 { 1.0 / count as f64 } else { 0.0 };
    let mut v_depth = vec![0.0f32; 2 * depth.len()];
    let (mut rho, mut used, mut abs_r) = (0.0f64, 0u64, 0.0f64);
    for i in 0..depth.len() {
        if let Some((r, vd, vt, a)) = pixel_reference(
            depth[i] as f64,
            final_t[i] as f64,
            target[i] as f64,
            p,
            inv_count,
        ) {
            rho += r;
            used += 1;
            abs_r += a;
            v_depth[2 * i] = vd as f32;
            v_depth[2 * i + 1] = vt as f32;
        }
    }
    DepthLossOutput {
        totals: DepthTotals {
            loss: p.weight as f64 * inv_count * rho,
            used,
            mean_abs_rel: if used > 0 { abs_r / used as f64 } else { 0.0 },
        },
        v_depth,
    }
}

pub(crate) fn check(p: &DepthLossParams, pixels: usize, sizes: [usize; 3]) -> Result<()> {
    if sizes.iter().any(|&s| s != pixels) {
        return Err(Error::InvalidArgument(format!(
            "depth loss: depth, transmittance and target hold {sizes:?} values for {pixels} pixels"
        )));
    }
    if !(p.weight.is_finite() && p.weight >= 0.0) {
        return Err(Error::InvalidArgument(format!(
            "depth loss weight {} must be finite and >= 0",
            p.weight
        )));
    }
    if !(p.huber.is_finite() && p.huber > 0.0) {
        return Err(Error::InvalidArgument(format!(
            "depth loss Huber knee {} must be finite and > 0",
            p.huber
        )));
    }
    if !(p.min_opacity.is_finite() && (0.0..1.0).contains(&p.min_opacity)) {
        return Err(Error::InvalidArgument(format!(
            "depth loss minimum opacity {} must be in [0, 1)",
            p.min_opacity
        )));
    }
    Ok(())
}

/// The loss on whichever device `compute` holds (host slices: tests and
/// small calls; the trainer records [`record`]).
pub fn depth_loss(
    compute: &Compute,
    depth: &[f32],
    final_t: &[f32],
    target: &[f32],
    p: &DepthLossParams,
) -> Result<DepthLossOutput> {
    check(p, depth.len(), [depth.len(), final_t.len(), target.len()])?;
    if let Some(i) = target.iter().position(|z| !z.is_finite() || *z < 0.0) {
        return Err(Error::InvalidArgument(format!(
            "depth target[{i}] = {}: targets are finite and >= 0 (0: no depth)",
            target[i]
        )));
    }
    match compute {
        Compute::Cpu => Ok(depth_loss_reference(depth, final_t, target, p)),
        Compute::Gpu(ctx) => run_gpu(ctx, depth, final_t, target, p),
    }
}

// ---------- device ----------

/// The per-view scratch of the loss: the partial sums and the totals,
/// made once per image size and reused.
#[derive(Debug)]
pub struct DepthLossBuffers {
    pixels: u64,
    partials: TrackedBuffer,
    totals: TrackedBuffer,
}

impl DepthLossBuffers {
    pub fn new(ctx: &GpuContext, pixels: u64) -> Result<DepthLossBuffers> {
        let groups = pixels.div_ceil(WG);
        let bytes = (groups * 12).max(4);
        ctx.check_binding("depth loss partial sums", bytes)?;
        Ok(DepthLossBuffers {
            pixels,
            partials: ctx.storage_buffer("depth loss partial sums", bytes)?,
            totals: ctx.storage_buffer("depth loss totals", 16)?,
        })
    }

    pub fn pixels(&self) -> u64 {
        self.pixels
    }

    /// Ask `batch` for the totals; decode with [`DepthLossBuffers::decode_totals`].
    pub fn read_totals(&self, batch: &mut Batch<'_>) -> ReadSlot {
        batch.read(&self.totals, 0, 16)
    }

    pub fn decode_totals(back: &Readback, slot: ReadSlot) -> DepthTotals {
        let f = back.floats(slot);
        DepthTotals {
            loss: f[0] as f64,
            used: f[1] as u64,
            mean_abs_rel: f[2] as f64,
        }
    }

    /// Device bytes held.
    pub fn bytes(&self) -> u64 {
        self.partials.size() + self.totals.size()
    }
}

/// Record the loss of the depth render `depth` and `final_t` (the
/// rasterizer's, `pixels` floats each) against `target` (as many, 0 = no
/// depth; `count` of them > 0) into `batch`: (dL/dD, dL/dT) into
/// `v_depth_out` (2 floats a pixel), the totals into `bufs`. Two
/// dispatches, no wait, nothing read back.
#[allow(clippy::too_many_arguments)]
pub fn record(
    batch: &mut Batch<'_>,
    bufs: &DepthLossBuffers,
    depth: &TrackedBuffer,
    final_t: &TrackedBuffer,
    target: &TrackedBuffer,
    count: u64,
    p: &DepthLossParams,
    v_depth_out: &TrackedBuffer,
) -> Result<()> {
    let n = bufs.pixels;
    check(p, n as usize, [n as usize; 3])?;
    for (what, b, bytes) in [
        ("depth", depth, 4 * n),
        ("transmittance", final_t, 4 * n),
        ("target", target, 4 * n),
        ("v_depth_out", v_depth_out, 8 * n),
    ] {
        if b.size() < bytes {
            return Err(Error::InvalidArgument(format!(
                "depth loss {what} buffer holds {} bytes, {n} pixels need {bytes}",
                b.size()
            )));
        }
    }
    let ctx = batch.ctx();
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    let groups = n.div_ceil(WG);
    let params = Params {
        pixels: n as u32,
        groups: groups as u32,
        weight: p.weight,
        inv_count: if count > 0 {
            (1.0 / count as f64) as f32
        } else {
            0.0
        },
        huber: p.huber,
        min_opacity: p.min_opacity,
        pad0: 0,
        pad1: 0,
    };
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "depth_loss")?,
        &params,
        &[
            depth.as_entire_binding(),
            final_t.as_entire_binding(),
            target.as_entire_binding(),
            v_depth_out.as_entire_binding(),
            bufs.partials.as_entire_binding(),
        ],
        fold_workgroups(groups, max_dim)?,
    )?;
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "reduce")?,
        &params,
        &[
            bufs.partials.as_entire_binding(),
            bufs.totals.as_entire_binding(),
        ],
        fold_workgroups(1, max_dim)?,
    )
}

fn run_gpu(
    ctx: &Arc<GpuContext>,
    depth: &[f32],
    final_t: &[f32],
    target: &[f32],
    p: &DepthLossParams,
) -> Result<DepthLossOutput> {
    let n = depth.len() as u64;
    let up = |label: &str, v: &[f32]| -> Result<TrackedBuffer> {
        let bytes = (4 * v.len() as u64).max(4);
        ctx.check_binding(label, bytes)?;
        let b = ctx.storage_buffer(label, bytes)?;
        ctx.write_bytes(&b, 0, bytemuck::cast_slice(v));
        Ok(b)
    };
    let d = up("depth loss depth", depth)?;
    let t = up("depth loss transmittance", final_t)?;
    let z = up("depth loss target", target)?;
    let bufs = DepthLossBuffers::new(ctx, n)?;
    let mut batch = ctx.batch("splat_depth_loss");
    let v = batch.scratch("depth loss v_depth", (8 * n).max(4))?;
    record(&mut batch, &bufs, &d, &t, &z, target_pixels(target), p, &v)?;
    let totals = bufs.read_totals(&mut batch);
    let grad = batch.read(&v, 0, 8 * n);
    let back = batch.finish()?;
    Ok(DepthLossOutput {
        totals: DepthLossBuffers::decode_totals(&back, totals),
        v_depth: back.floats(grad),
    })
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/splat_depth_loss.toml`).
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec};

    fn unit(w: u32) -> f32 {
        (w >> 8) as f32 / (1u32 << 24) as f32
    }

    /// A view's worth of inputs: `random`: targets on a third of the pixels
    /// (1 to 50 m), renders within ±30 % of them (both sides of the knee)
    /// and opacities from 0 to 1; `extremes`: opacities exactly 0, at the
    /// cut, 1 - 1e-4 and 1, targets from 1e-3 to 1e4, residuals of ±1e3.
    pub fn inputs(data: &str, pixels: u64, seed: u64) -> Result<[Vec<f32>; 3]> {
        let a = random_words(pixels, seed);
        let b = random_words(pixels, seed ^ 0xD3E7);
        let c = random_words(pixels, seed ^ 0x0AC1);
        let n = pixels as usize;
        let mut depth = vec![0.0f32; n];
        let mut final_t = vec![0.0f32; n];
        let mut target = vec![0.0f32; n];
        for i in 0..n {
            match data {
                "random" => {
                    let z = if a[i].is_multiple_of(3) {
                        1.0 + 49.0 * unit(a[i])
                    } else {
                        0.0
                    };
                    let opacity = unit(c[i]);
                    let e = z.max(1.0) * (1.0 + 0.6 * (unit(b[i]) - 0.5));
                    target[i] = z;
                    final_t[i] = 1.0 - opacity;
                    depth[i] = e * opacity;
                }
                "extremes" => {
                    let opacity = [0.0, MIN_OPACITY, 1.0 - 1e-4, 1.0][(c[i] % 4) as usize];
                    let z = [0.0, 1e-3, 1.0, 1e4][(a[i] % 4) as usize];
                    let r = [-0.999, -0.1, 0.0, 0.1, 1e3][(b[i] % 5) as usize];
                    target[i] = z;
                    final_t[i] = 1.0 - opacity;
                    depth[i] = (z.max(1e-3) * (1.0 + r)) * opacity;
                }
                other => {
                    return Err(Error::InvalidArgument(format!(
                        "unknown depth loss data '{other}'"
                    )))
                }
            }
        }
        Ok([depth, final_t, target])
    }

    /// Gradients within this of the largest |reference| of their kind;
    /// totals within this relative.
    pub const TOLERANCE: f64 = 1e-4;

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["weight", "huber"])?;
        let p = DepthLossParams {
            weight: case.f64_or("weight", 0.5)? as f32,
            huber: case.f64_or("huber", HUBER as f64)? as f32,
            min_opacity: MIN_OPACITY,
        };
        let [depth, final_t, target] = inputs(&case.data, case.n, case.seed)?;
        let gpu = Compute::Gpu(ctx.clone());
        let got = depth_loss(&gpu, &depth, &final_t, &target, &p)?;
        let want = depth_loss_reference(&depth, &final_t, &target, &p);
        let mut report = CaseReport {
            elements: case.n,
            compared: 2 * case.n + 3,
            // Pixels at a cut: opacity 0 or exactly min_opacity, or no target.
            extreme_share: share_of(
                &final_t.iter().zip(&target).collect::<Vec<_>>(),
                |(t, z)| **z == 0.0 || **t == 1.0 || **t == 1.0 - MIN_OPACITY || **t == 0.0,
            ),
            ..Default::default()
        };
        let (g, w) = (got.totals, want.totals);
        if g.used != w.used {
            report.mismatch = Some(format!("{} pixels used vs reference {}", g.used, w.used));
        }
        for (what, a, b) in [
            ("loss", g.loss, w.loss),
            ("mean |r|", g.mean_abs_rel, w.mean_abs_rel),
        ] {
            let within = (a - b).abs() <= TOLERANCE * b.abs() + 1e-30;
            if report.mismatch.is_none() && !within {
                report.mismatch = Some(format!("{what} {a} vs reference {b}"));
            }
        }
        for k in 0..2 {
            let scale = want
                .v_depth
                .iter()
                .skip(k)
                .step_by(2)
                .fold(0.0f64, |m, &x| m.max(x.abs() as f64));
            let worst = (0..case.n as usize)
                .map(|i| {
                    let d = (got.v_depth[2 * i + k] as f64 - want.v_depth[2 * i + k] as f64).abs();
                    (if d.is_nan() { f64::INFINITY } else { d }, i)
                })
                .fold((0.0, 0), |m, x| if x.0 > m.0 { x } else { m });
            if report.mismatch.is_none() && worst.0 > TOLERANCE * scale {
                let i = worst.1;
                report.mismatch = Some(format!(
                    "pixel {i} {}: {} vs reference {} (scale {scale}; the sentinel is an unwritten output)",
                    ["dL/dD", "dL/dT"][k],
                    got.v_depth[2 * i + k],
                    want.v_depth[2 * i + k]
                ));
            }
        }
        if report.mismatch.is_none() && case.n <= 1 << 20 {
            let again = depth_loss(&gpu, &depth, &final_t, &target, &p)?;
            if again != got {
                report.mismatch = Some("a second run differs".into());
            }
        }
        Ok(report)
    }
}
