//! Backward rasterization: `dL/d(mean, conic, colour, opacity, depth)` of
//! every 2D splat from `dL/dimage` (and, with a depth loss, from `dL/dD`
//! and `dL/dT_N` of the depth render `D = Σ_i d_i α_i T_i`). Host wrapper of `shaders/splat_raster_bwd.wgsl`
//! and its CPU reference side by side.
//!
//! With `C = Σ_i c_i α_i T_i + T_N bg` over a pixel's composited splats,
//! `∂C/∂c_i = α_i T_i` and `∂C/∂α_i = T_i (c_i - S_i) - T_N bg / (1 - α_i)`,
//! where `S_i = Σ_(j>i) c_j α_j T_j / T_(i+1)` is the colour behind splat i
//! (`S_i = α_(i+1) c_(i+1) + (1 - α_(i+1)) S_(i+1)`). The depth render is
//! a fourth channel over a zero background: `∂D/∂d_i = α_i T_i`, `∂D/∂α_i =
//! T_i (d_i - S^d_i)`, and a loss's `dL/dT_N` (the depth loss divides by
//! the opacity `1 - T_N`) adds to the background's `bg · dL/dC` in the
//! `T_N / (1 - α_i)` term. Without a depth loss both are zero and the
//! gradients are the colour-only ones bit for bit. Each pixel walks back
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
//! one 10-float slot per intersection at its emission index (40 bytes per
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
pub const SLOT: u64 = 10;
const FIELDS: usize = SLOT as usize;

/// One pixel's terms for the splats it composited, back to front: calls
/// `add(position, terms)` for each, terms in `Splat2dGrad` order (mean xy,
/// conic abc, colour rgb, opacity, depth). `v_d` is (dL/dD, dL/dT_N) of
/// the depth loss (zeros without one).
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
    v_d: [f64; 2],
    wrap: f64,
    mut add: impl FnMut(usize, [f64; FIELDS]),
) {
    let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
    let t_final = final_t as f64;
    let bg_v: f64 = (0..3).map(|c| background[c] as f64 * v[c]).sum::<f64>() + v_d[1];
    let mut t = t_final;
    let mut behind = [0.0f64; 3];
    let mut behind_d = 0.0f64;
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
        let d = s.depth as f64;
        let v_alpha = t
            * ((0..3).map(|ch| (rgb[ch] - behind[ch]) * v[ch]).sum::<f64>()
                + (d - behind_d) * v_d[0])
            - t_final * bg_v / one_minus;
        for ch in 0..3 {
            behind[ch] = alpha * rgb[ch] + one_minus * behind[ch];
        }
        behind_d = alpha * d + one_minus * behind_d;
        let mut g = [0.0f64; FIELDS];
        for ch in 0..3 {
            g[5 + ch] = alpha * t * v[ch];
        }
        g[9] = alpha * t * v_d[0];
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

/// A gradient record from its fields in order, rounded to f32.
pub fn to_grad(g: &[f64; FIELDS]) -> Splat2dGrad {
    Splat2dGrad {
        mean: [g[0] as f32, g[1] as f32],
        conic: [g[2] as f32, g[3] as f32, g[4] as f32],
        colour: [g[5] as f32, g[6] as f32, g[7] as f32],
        opacity: g[8] as f32,
        depth: g[9] as f32,
    }
}

/// The depth loss's per-pixel (dL/dD, dL/dT_N) at pixel `p`, zeros when
/// there is none.
#[inline]
pub(crate) fn v_depth_at(v_depth: Option<&[f32]>, p: usize) -> [f64; 2] {
    v_depth.map_or([0.0; 2], |v| [v[2 * p] as f64, v[2 * p + 1] as f64])
}

/// CPU reference in f64: tiles in parallel, each summing its pixels' terms
/// per position in pixel order, then each Gaussian's positions in tile
/// order. `out` is the forward's output for these bins; `v_depth` the depth
/// loss's (dL/dD, dL/dT_N) per pixel, if there is one.
pub fn rasterize_backward_reference_f64(
    splats: &[Splat2d],
    bins: &TileBins,
    cam: &Camera,
    background: [f32; 3],
    out: &RasterOutput,
    v_image: &[f32],
    v_depth: Option<&[f32]>,
) -> Vec<[f64; FIELDS]> {
    use rayon::prelude::*;
    let tiles = (cam.tiles_x() * cam.tiles_y()) as usize;
    let per_tile: Vec<Vec<[f64; FIELDS]>> = (0..tiles)
        .into_par_iter()
        .map(|t| {
            let ids = bins.tile(t);
            let mut acc = vec![[0.0f64; FIELDS]; ids.len()];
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
                        v_depth_at(v_depth, p),
                        cam.wrap() as f64,
                        |k, g| {
                            for f in 0..FIELDS {
                                acc[k][f] += g[f];
                            }
                        },
                    );
                }
            }
            acc
        })
        .collect();
    let mut grads = vec![[0.0f64; FIELDS]; splats.len()];
    for (t, acc) in per_tile.iter().enumerate() {
        for (&g, a) in bins.tile(t).iter().zip(acc) {
            for f in 0..FIELDS {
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
    v_depth: Option<&[f32]>,
) -> Vec<Splat2dGrad> {
    rasterize_backward_reference_f64(splats, bins, cam, background, out, v_image, v_depth)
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

pub(crate) fn validate_v_depth(v_depth: Option<&[f32]>, cam: &Camera) -> Result<()> {
    let Some(v) = v_depth else {
        return Ok(());
    };
    if v.len() != 2 * cam.pixels() {
        return Err(Error::InvalidArgument(format!(
            "dL/d(depth, T) holds {} floats for a {}x{} image ({} expected)",
            v.len(),
            cam.width,
            cam.height,
            2 * cam.pixels()
        )));
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "dL/d(depth, T)[{i}] = {} is not finite",
            v[i]
        )));
    }
    Ok(())
}

/// Forward (bins inside) and backward on whichever device `compute` holds;
/// `v_depth` as [`rasterize_backward_reference_f64`] takes it.
pub fn rasterize_backward(
    compute: &Compute,
    splats: &[Splat2d],
    cam: &Camera,
    background: [f32; 3],
    v_image: &[f32],
    v_depth: Option<&[f32]>,
) -> Result<Vec<Splat2dGrad>> {
    splat_intersect::validate(splats, cam)?;
    validate_background(background)?;
    validate_v_image(v_image, cam)?;
    validate_v_depth(v_depth, cam)?;
    match compute {
        // The fast paths: the references' numbers, bit for bit.
        Compute::Cpu => {
            use super::splat_raster_cpu::{rasterize_backward_cpu, rasterize_cpu};
            let bins = super::splat_intersect_cpu::bin_cpu(splats, cam);
            let out = rasterize_cpu(splats, &bins, cam, background);
            Ok(rasterize_backward_cpu(
                splats, &bins, cam, background, &out, v_image, v_depth,
            ))
        }
        Compute::Gpu(ctx) => {
            let n = splats.len() as u64;
            let buf = splat_intersect::upload_splats(ctx, splats)?;
            let v = ctx.upload_bytes("dL/dimage", bytemuck::cast_slice(v_image))?;
            let vd = v_depth
                .map(|vd| ctx.upload_bytes("dL/d(depth, T)", bytemuck::cast_slice(vd)))
                .transpose()?;
            let grads = ctx.storage_buffer("splat grads", (SLOT * 4 * n).max(4))?;
            let mut renderer = crate::splat::render::Renderer::new();
            let (mut batch, _) =
                renderer.forward(ctx.batch("splat render"), &buf, n as u32, cam, background)?;
            renderer.backward(&mut batch, &buf, &v, vd.as_ref(), &grads)?;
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
/// and `last`) into `grads` (10 f32 per Gaussian, every one written);
/// `v_depth` (2 f32 per pixel) when a depth loss was formed. Allocates the
/// per-intersection slots as scratch of `batch`. No host wait.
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
    v_depth: Option<&TrackedBuffer>,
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
    if let Some(vd) = v_depth {
        if vd.size() < 8 * cam.pixels() as u64 {
            return Err(Error::InvalidArgument(format!(
                "dL/d(depth, T) buffer of {} bytes for a {}x{} image",
                vd.size(),
                cam.width,
                cam.height
            )));
        }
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
        with_depth: v_depth.is_some() as u32,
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
            // Unread without a depth loss (with_depth = 0): any buffer binds.
            v_depth.unwrap_or(v_image).as_entire_binding(),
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

    /// A deterministic (dL/dD, dL/dT_N) per pixel: dL/dD in [-1, 1] / 8,
    /// dL/dT_N in [-1, 1].
    pub fn v_depth(cam: &Camera, seed: u64) -> Vec<f32> {
        random_words(2 * cam.pixels() as u64, seed)
            .iter()
            .enumerate()
            .map(|(i, &w)| {
                let x = (w >> 8) as f32 / (1u32 << 23) as f32 - 1.0;
                if i % 2 == 0 {
                    x / 8.0
                } else {
                    x
                }
            })
            .collect()
    }

    fn fields(g: &Splat2dGrad) -> [f32; FIELDS] {
        bytemuck::cast(*g)
    }

    /// Each field within 1e-3 relative of the reference plus 1e-4 of that
    /// field's largest magnitude over all splats (the device sums in f32 by
    /// a tree, the reference in f64 in order).
    pub fn compare_grads(got: &[Splat2dGrad], want: &[Splat2dGrad]) -> Option<String> {
        if got.len() != want.len() {
            return Some(format!("{} gradients for {} splats", got.len(), want.len()));
        }
        let mut scale = [0.0f64; FIELDS];
        for w in want {
            for (s, x) in scale.iter_mut().zip(fields(w)) {
                *s = s.max((x as f64).abs());
            }
        }
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            let (g, w) = (fields(g), fields(w));
            for f in 0..FIELDS {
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
        let vd = v_depth(&cam, case.seed ^ 0xDE97);
        let gpu = Compute::Gpu(ctx.clone());
        // The reference walks the device's bins and forward output (both
        // checked by their own kernels' cases).
        let bins = splat_intersect::bin(&gpu, &splats, &cam)?;
        let out = super::super::splat_raster_fwd::rasterize(&gpu, &splats, &cam, bg)?;
        // Colour only (the depth field must come back zero), then with a
        // depth loss.
        let mut mismatch = None;
        let mut first = None;
        for v_depth in [None, Some(vd.as_slice())] {
            let got = rasterize_backward(&gpu, &splats, &cam, bg, &v, v_depth)?;
            let want = rasterize_backward_reference(&splats, &bins, &cam, bg, &out, &v, v_depth);
            mismatch = compare_grads(&got, &want).map(|m| {
                format!(
                    "{}: {m}",
                    ["colour only", "with depth"][v_depth.is_some() as usize]
                )
            });
            if v_depth.is_none() && mismatch.is_none() {
                if let Some(i) = got.iter().position(|g| g.depth != 0.0) {
                    mismatch = Some(format!("colour only: splat {i} has a depth gradient"));
                }
            }
            if mismatch.is_some() {
                break;
            }
            first.get_or_insert(got);
        }
        if mismatch.is_none()
            && cam.pixels() <= 1 << 20
            && Some(rasterize_backward(&gpu, &splats, &cam, bg, &v, None)?) != first
        {
            mismatch = Some("two runs differ".into());
        }
        Ok(CaseReport {
            elements: case.n,
            compared: 2 * SLOT * splats.len() as u64,
            extreme_share: extreme_share(&splats, &cam),
            mismatch,
            verified: seams_verified(&splats, &cam),
            ..Default::default()
        })
    }
}
