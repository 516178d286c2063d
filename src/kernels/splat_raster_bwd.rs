//! Backward rasterization: `dL/d(mean, conic, colour, opacity)` of every 2D
//! splat from `dL/dimage`. Host wrapper of `shaders/splat_raster_bwd.wgsl`
//! and its CPU reference side by side.
//!
//! With `C = Σ_i c_i α_i T_i + T_N bg` over a pixel's composited splats,
//! `∂C/∂c_i = α_i T_i` and `∂C/∂α_i = T_i (c_i - S_i) - T_N bg / (1 - α_i)`,
//! where `S_i = Σ_(j>i) c_j α_j T_j / T_(i+1)` is the colour behind splat i
//! (`S_i = α_(i+1) c_(i+1) + (1 - α_(i+1)) S_(i+1)`). Each pixel walks back
//! from its last contributor, recovering `T_i = T_(i+1) / (1 - α_i)` from
//! the final transmittance by division as the original 3DGS does: safe
//! because `α <= MAX_ALPHA = 0.99` divides by at least 0.01 (and at most
//! a pixel's few hundred composited splats before T reaches
//! `MIN_TRANSMITTANCE`, each division loses about one ulp). Then
//! `∂α/∂opacity = G`, `∂α/∂q = -opacity G / 2` (both 0 where α was clamped
//! to `MAX_ALPHA`), `∂q/∂conic = (dx², 2 dx dy, dy²)` (the stored `b`
//! appears twice in q) and `∂q/∂mean = -2 conic d`. For the
//! equirectangular camera `d.x` is the offset from the mean's periodic
//! image nearest to the pixel (as the forward's), which leaves `∂d/∂mean =
//! -1` and so this form unchanged: a splat straddling the ±180° seam gets
//! its gradient from both sides.
//!
//! Deterministic without float atomics: the device sums each splat's 256
//! per-pixel terms inside the tile's workgroup in a fixed order (16 pixels
//! per field, then the 16 partials: two barriers per splat) and writes
//! one 9-float slot per intersection at its emission index (36 bytes per
//! intersection), so one Gaussian's slots are contiguous; a second kernel
//! sums each Gaussian's slots in order (a fixed tree over 64 lanes). The
//! reference sums per tile in pixel order, then per Gaussian in tile order,
//! in f64.

use super::splat_intersect::{self, DeviceBins, TileBins};
use super::splat_raster_fwd::{alpha_at_wrapped, offset_from, validate_background};
use super::wgsl::splat_raster_bwd::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, TrackedBuffer, Vec4f};
use crate::splat::types::{Camera, RasterOutput, Splat2d, Splat2dGrad, MAX_ALPHA, MIN_ALPHA, TILE};

pub const SHADER: &str = super::wgsl::splat_raster_bwd::NAME;
/// Floats per gradient record and per intersection slot.
pub const SLOT: u64 = 9;

/// One pixel's terms for the splats it composited, back to front: calls
/// `add(position, terms)` for each, terms in `Splat2dGrad` order (mean xy,
/// conic abc, colour rgb, opacity).
#[allow(clippy::too_many_arguments)]
fn pixel_terms(
    splats: &[Splat2d],
    ids: &[u32],
    px: u32,
    py: u32,
    background: [f32; 3],
    final_t: f32,
    last: u32,
    v: [f64; 3],
    wrap: f64,
    mut add: impl FnMut(usize, [f64; 9]),
) {
    let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
    let t_final = final_t as f64;
    let bg_v: f64 = (0..3).map(|c| background[c] as f64 * v[c]).sum();
    let mut t = t_final;
    let mut behind = [0.0f64; 3];
    for k in (0..(last as usize).min(ids.len())).rev() {
        let s = &splats[ids[k] as usize];
        let alpha = alpha_at_wrapped(s, x, y, wrap);
        if alpha < MIN_ALPHA as f64 {
            continue;
        }
        let (dx, dy) = offset_from(s, x, y, wrap);
        let (a, b, c) = (s.conic[0] as f64, s.conic[1] as f64, s.conic[2] as f64);
        let one_minus = 1.0 - alpha;
        t /= one_minus;
        let rgb = s.colour.map(|x| x as f64);
        let v_alpha = t * (0..3).map(|ch| (rgb[ch] - behind[ch]) * v[ch]).sum::<f64>()
            - t_final * bg_v / one_minus;
        for ch in 0..3 {
            behind[ch] = alpha * rgb[ch] + one_minus * behind[ch];
        }
        let mut g = [0.0f64; 9];
        for ch in 0..3 {
            g[5 + ch] = alpha * t * v[ch];
        }
        let q = a * dx * dx + 2.0 * b * dx * dy + c * dy * dy;
        let falloff = (-0.5 * q).exp();
        let raw = s.opacity as f64 * falloff;
        if raw <= MAX_ALPHA as f64 {
            g[8] = falloff * v_alpha;
            let v_q = -0.5 * raw * v_alpha;
            g[0] = -2.0 * v_q * (a * dx + b * dy);
            g[1] = -2.0 * v_q * (b * dx + c * dy);
            g[2] = v_q * dx * dx;
            g[3] = 2.0 * v_q * dx * dy;
            g[4] = v_q * dy * dy;
        }
        add(k, g);
    }
}

fn to_grad(g: &[f64; 9]) -> Splat2dGrad {
    Splat2dGrad {
        mean: [g[0] as f32, g[1] as f32],
        conic: [g[2] as f32, g[3] as f32, g[4] as f32],
        colour: [g[5] as f32, g[6] as f32, g[7] as f32],
        opacity: g[8] as f32,
    }
}

/// CPU reference in f64: tiles in parallel, each summing its pixels' terms
/// per position in pixel order, then each Gaussian's positions in tile
/// order. `out` is the forward's output for these bins.
pub fn rasterize_backward_reference_f64(
    splats: &[Splat2d],
    bins: &TileBins,
    cam: &Camera,
    background: [f32; 3],
    out: &RasterOutput,
    v_image: &[f32],
) -> Vec<[f64; 9]> {
    use rayon::prelude::*;
    let tiles = (cam.tiles_x() * cam.tiles_y()) as usize;
    let per_tile: Vec<Vec<[f64; 9]>> = (0..tiles)
        .into_par_iter()
        .map(|t| {
            let ids = bins.tile(t);
            let mut acc = vec![[0.0f64; 9]; ids.len()];
            if ids.is_empty() {
                return acc;
            }
            let (tx, ty) = (t as u32 % cam.tiles_x(), t as u32 / cam.tiles_x());
            for py in ty * TILE..((ty + 1) * TILE).min(cam.height) {
                for px in tx * TILE..((tx + 1) * TILE).min(cam.width) {
                    let p = (py * cam.width + px) as usize;
                    let v = [0, 1, 2].map(|c| v_image[3 * p + c] as f64);
                    pixel_terms(
                        splats,
                        ids,
                        px,
                        py,
                        background,
                        out.final_transmittance[p],
                        out.last_contributor[p],
                        v,
                        cam.wrap() as f64,
                        |k, g| {
                            for f in 0..9 {
                                acc[k][f] += g[f];
                            }
                        },
                    );
                }
            }
            acc
        })
        .collect();
    let mut grads = vec![[0.0f64; 9]; splats.len()];
    for (t, acc) in per_tile.iter().enumerate() {
        for (&g, a) in bins.tile(t).iter().zip(acc) {
            for f in 0..9 {
                grads[g as usize][f] += a[f];
            }
        }
    }
    grads
}

/// CPU reference: [`rasterize_backward_reference_f64`] rounded to f32.
pub fn rasterize_backward_reference(
    splats: &[Splat2d],
    bins: &TileBins,
    cam: &Camera,
    background: [f32; 3],
    out: &RasterOutput,
    v_image: &[f32],
) -> Vec<Splat2dGrad> {
    rasterize_backward_reference_f64(splats, bins, cam, background, out, v_image)
        .iter()
        .map(to_grad)
        .collect()
}

pub(crate) fn validate_v_image(v_image: &[f32], cam: &Camera) -> Result<()> {
    if v_image.len() != 3 * cam.pixels() {
        return Err(Error::InvalidArgument(format!(
            "dL/dimage holds {} floats for a {}x{} RGB image ({} expected)",
            v_image.len(),
            cam.width,
            cam.height,
            3 * cam.pixels()
        )));
    }
    if let Some(i) = v_image.iter().position(|x| !x.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "dL/dimage[{i}] = {} is not finite",
            v_image[i]
        )));
    }
    Ok(())
}

/// Forward (bins inside) and backward on whichever device `compute` holds.
pub fn rasterize_backward(
    compute: &Compute,
    splats: &[Splat2d],
    cam: &Camera,
    background: [f32; 3],
    v_image: &[f32],
) -> Result<Vec<Splat2dGrad>> {
    splat_intersect::validate(splats, cam)?;
    validate_background(background)?;
    validate_v_image(v_image, cam)?;
    match compute {
        // The fast paths: the references' numbers, bit for bit.
        Compute::Cpu => {
            use super::splat_raster_cpu::{rasterize_backward_cpu, rasterize_cpu};
            let bins = super::splat_intersect_cpu::bin_cpu(splats, cam);
            let out = rasterize_cpu(splats, &bins, cam, background);
            Ok(rasterize_backward_cpu(
                splats, &bins, cam, background, &out, v_image,
            ))
        }
        Compute::Gpu(ctx) => {
            let n = splats.len() as u64;
            let buf = splat_intersect::upload_splats(ctx, splats)?;
            let v = ctx.upload_bytes("dL/dimage", bytemuck::cast_slice(v_image))?;
            let grads = ctx.storage_buffer("splat grads", (SLOT * 4 * n).max(4))?;
            let mut renderer = crate::splat::render::Renderer::new();
            let (mut batch, _) =
                renderer.forward(ctx.batch("splat render"), &buf, n as u32, cam, background)?;
            renderer.backward(&mut batch, &buf, &v, &grads)?;
            let slot = batch.read(&grads, 0, SLOT * 4 * n);
            let back = batch.finish()?;
            Ok(crate::splat::device::decode_splat_grads(
                back.bytes(slot),
                n as usize,
            ))
        }
    }
}

/// Record the backward pass for `bins` (the forward's, with its `final_t`
/// and `last`) into `grads` (9 f32 per Gaussian, every one written).
/// Allocates the per-intersection slots as scratch of `batch`. No host wait.
#[allow(clippy::too_many_arguments)]
pub fn record(
    batch: &mut Batch<'_>,
    splats: &TrackedBuffer,
    bins: &DeviceBins,
    cam: &Camera,
    background: [f32; 3],
    final_t: &TrackedBuffer,
    last: &TrackedBuffer,
    v_image: &TrackedBuffer,
    grads: &TrackedBuffer,
) -> Result<()> {
    let ctx = batch.ctx();
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    if v_image.size() < 12 * cam.pixels() as u64 {
        return Err(Error::InvalidArgument(format!(
            "dL/dimage buffer of {} bytes for a {}x{} RGB image",
            v_image.size(),
            cam.width,
            cam.height
        )));
    }
    if grads.size() < SLOT * 4 * bins.n as u64 {
        return Err(Error::InvalidArgument(format!(
            "gradient buffer of {} bytes for {} splats",
            grads.size(),
            bins.n
        )));
    }
    let slot_bytes = (SLOT * 4 * bins.intersections as u64).max(4);
    ctx.check_binding("splat gradient slots", slot_bytes)?;
    let slots = batch.scratch_reserving(
        "splat gradient slots",
        slot_bytes,
        SLOT * 4 * bins.reserve as u64,
    )?;
    let params = |tiles: u32| Params {
        width: cam.width,
        height: cam.height,
        tiles_x: cam.tiles_x(),
        tiles,
        background: Vec4f([background[0], background[1], background[2], 0.0]),
        wrap: cam.wrap(),
        _pad0: 0,
        _pad1: 0,
        _pad2: 0,
    };
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "rasterize_backward")?,
        &params(bins.tiles),
        &[
            splats.as_entire_binding(),
            bins.isect_value().as_entire_binding(),
            bins.gaussian_of().as_entire_binding(),
            bins.ranges.as_entire_binding(),
            final_t.as_entire_binding(),
            last.as_entire_binding(),
            v_image.as_entire_binding(),
            slots.as_entire_binding(),
        ],
        fold_workgroups(bins.tiles as u64, max_dim)?,
    )?;
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "sum_slots")?,
        &params(bins.n),
        &[
            bins.ranked.segment(0).as_entire_binding(),
            bins.offsets.segment(0).as_entire_binding(),
            bins.counts.segment(0).as_entire_binding(),
            slots.as_entire_binding(),
            grads.as_entire_binding(),
        ],
        fold_workgroups(bins.n as u64, max_dim)?,
    )
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/splat_raster_bwd.toml`).
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;
    use std::sync::Arc;

    use crate::gpu::GpuContext;
    use crate::kernels::conformance::{random_words, CaseReport, CaseSpec};
    use crate::kernels::splat_intersect::cases::{extreme_share, inputs, seams_verified};

    /// A deterministic dL/dimage in [-1, 1].
    pub fn v_image(cam: &Camera, seed: u64) -> Vec<f32> {
        random_words(3 * cam.pixels() as u64, seed)
            .iter()
            .map(|&w| (w >> 8) as f32 / (1u32 << 23) as f32 - 1.0)
            .collect()
    }

    fn fields(g: &Splat2dGrad) -> [f32; 9] {
        bytemuck::cast(*g)
    }

    /// Each field within 1e-3 relative of the reference plus 1e-4 of that
    /// field's largest magnitude over all splats (the device sums in f32 by
    /// a tree, the reference in f64 in order).
    pub fn compare_grads(got: &[Splat2dGrad], want: &[Splat2dGrad]) -> Option<String> {
        if got.len() != want.len() {
            return Some(format!("{} gradients for {} splats", got.len(), want.len()));
        }
        let mut scale = [0.0f64; 9];
        for w in want {
            for (s, x) in scale.iter_mut().zip(fields(w)) {
                *s = s.max((x as f64).abs());
            }
        }
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            let (g, w) = (fields(g), fields(w));
            for f in 0..9 {
                let (a, b) = (g[f] as f64, w[f] as f64);
                let err = (a - b).abs();
                if err.is_nan() || err > 1e-3 * b.abs() + 1e-4 * scale[f] {
                    return Some(format!(
                        "splat {i} field {f}: gpu {a} vs reference {b} (scale {}; the sentinel is an unwritten output)",
                        scale[f]
                    ));
                }
            }
        }
        None
    }

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["width", "height", "camera"])?;
        let (splats, cam, bg) = inputs(case)?;
        let v = v_image(&cam, case.seed ^ 0x5EED);
        let gpu = Compute::Gpu(ctx.clone());
        // The reference walks the device's bins and forward output (both
        // checked by their own kernels' cases).
        let bins = splat_intersect::bin(&gpu, &splats, &cam)?;
        let out = super::super::splat_raster_fwd::rasterize(&gpu, &splats, &cam, bg)?;
        let got = rasterize_backward(&gpu, &splats, &cam, bg, &v)?;
        let want = rasterize_backward_reference(&splats, &bins, &cam, bg, &out, &v);
        let mut mismatch = compare_grads(&got, &want);
        if mismatch.is_none()
            && cam.pixels() <= 1 << 20
            && rasterize_backward(&gpu, &splats, &cam, bg, &v)? != got
        {
            mismatch = Some("two runs differ".into());
        }
        Ok(CaseReport {
            elements: case.n,
            compared: 9 * splats.len() as u64,
            extreme_share: extreme_share(&splats, &cam),
            mismatch,
            verified: seams_verified(&splats, &cam),
            ..Default::default()
        })
    }
}
