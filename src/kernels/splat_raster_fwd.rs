//! Forward rasterization of 2D splats: front-to-back alpha compositing per
//! pixel over its tile's depth-sorted Gaussians. Host wrapper of
//! `shaders/splat_raster_fwd.wgsl` and its CPU reference side by side.
//!
//! Per pixel centre `p` and splat `i` in tile order: `q = dᵀ conic d` with
//! `d = p - mean`, `alpha = min(MAX_ALPHA, opacity exp(-q / 2))`, skipped
//! when `alpha < MIN_ALPHA` (or `q < 0`, a conic that is not positive
//! definite); `T_next = T (1 - alpha)`; when `T_next < MIN_TRANSMITTANCE`
//! compositing stops *before* splat i; else `C += colour alpha T` and
//! `T = T_next`. The image is `C + T background`; the backward pass also
//! needs the final `T` and the last composited position (one past it,
//! relative to the tile's range start: 0 when nothing was composited).
//! The splats' depths are composited the same way over a zero background,
//! `D = Σ_i d_i α_i T_i` (the expected-depth render: the depth loss of
//! [`super::splat_depth_loss`] divides it by the opacity `1 - T`).
//!
//! For the equirectangular camera `d.x` is the offset from the mean's
//! periodic image nearest to the pixel ([`wrap_offset`] into `[-W/2,
//! W/2)`, W = [`Camera::wrap`]), so a splat straddling the ±180° seam is
//! drawn on both sides; the pinhole's `d` is untouched.
//!
//! The device runs one 16 x 16 workgroup per tile (folded past 65,535
//! tiles), loading the tile's records into workgroup memory 256 at a time;
//! the workgroup stops loading when all its pixels are done. A pixel loops
//! once per intersection of its tile, so on llvmpipe (65,535 loop iterations
//! per invocation) a tile may hold at most about 65 k intersections; real
//! GPUs have no such limit.

use super::splat_intersect::{self, wrap_offset, DeviceBins, TileBins};
use super::wgsl::splat_raster_fwd::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, TrackedBuffer, Vec4f};
use crate::splat::types::{
    Camera, RasterOutput, Splat2d, MAX_ALPHA, MIN_ALPHA, MIN_TRANSMITTANCE, TILE,
};

pub const SHADER: &str = super::wgsl::splat_raster_fwd::NAME;

/// The forward reference in f64 (what [`rasterize_reference`] rounds to f32).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RasterF64 {
    pub image: Vec<f64>,
    pub final_transmittance: Vec<f64>,
    pub depth: Vec<f64>,
    pub last_contributor: Vec<u32>,
}

/// Alpha of splat `s` at pixel centre (x, y) before the `MIN_ALPHA` skip:
/// `min(MAX_ALPHA, opacity exp(-q / 2))`, or 0 where `q < 0` (a pinhole
/// camera's: [`alpha_at_wrapped`] with no wrap).
pub fn alpha_at(s: &Splat2d, x: f64, y: f64) -> f64 {
    alpha_at_wrapped(s, x, y, 0.0)
}

/// The offset of pixel centre (x, y) from the mean of `s`: for `wrap > 0`
/// (an equirectangular camera's W) from the periodic image of the mean
/// nearest to it.
#[inline]
pub fn offset_from(s: &Splat2d, x: f64, y: f64, wrap: f64) -> (f64, f64) {
    let mut dx = x - s.mean[0] as f64;
    if wrap > 0.0 {
        dx = wrap_offset(dx, wrap);
    }
    (dx, y - s.mean[1] as f64)
}

/// [`alpha_at`] for a camera whose image wraps across every `wrap` pixels
/// (0: none).
pub fn alpha_at_wrapped(s: &Splat2d, x: f64, y: f64, wrap: f64) -> f64 {
    let (dx, dy) = offset_from(s, x, y, wrap);
    let (a, b, c) = (s.conic[0] as f64, s.conic[1] as f64, s.conic[2] as f64);
    let q = a * dx * dx + 2.0 * b * dx * dy + c * dy * dy;
    if q < 0.0 {
        return 0.0;
    }
    (s.opacity as f64 * (-0.5 * q).exp()).min(MAX_ALPHA as f64)
}

/// One pixel composited: colour with the background, final transmittance,
/// depth over a zero background, one past the last composited position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelComposite {
    pub colour: [f64; 3],
    pub transmittance: f64,
    pub depth: f64,
    pub last: u32,
}

/// Composite `ids` (front to back) at pixel (px, py). A pinhole camera's:
/// [`composite_pixel_wrapped`] with no wrap.
pub fn composite_pixel(
    splats: &[Splat2d],
    ids: &[u32],
    px: u32,
    py: u32,
    background: [f32; 3],
) -> PixelComposite {
    composite_pixel_wrapped(splats, ids, px, py, background, 0.0)
}

/// [`composite_pixel`] for a camera whose image wraps across every `wrap`
/// pixels ([`Camera::wrap`]; 0: none).
pub fn composite_pixel_wrapped(
    splats: &[Splat2d],
    ids: &[u32],
    px: u32,
    py: u32,
    background: [f32; 3],
    wrap: f64,
) -> PixelComposite {
    let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
    let mut t = 1.0f64;
    let mut c = [0.0f64; 3];
    let mut depth = 0.0f64;
    let mut last = 0u32;
    for (k, &g) in ids.iter().enumerate() {
        let s = &splats[g as usize];
        let alpha = alpha_at_wrapped(s, x, y, wrap);
        if alpha < MIN_ALPHA as f64 {
            continue;
        }
        let t_next = t * (1.0 - alpha);
        if t_next < MIN_TRANSMITTANCE as f64 {
            break;
        }
        for (ch, cc) in c.iter_mut().enumerate() {
            *cc += s.colour[ch] as f64 * alpha * t;
        }
        depth += s.depth as f64 * alpha * t;
        t = t_next;
        last = k as u32 + 1;
    }
    for (ch, cc) in c.iter_mut().enumerate() {
        *cc += t * background[ch] as f64;
    }
    PixelComposite {
        colour: c,
        transmittance: t,
        depth,
        last,
    }
}

/// CPU reference in f64, rows in parallel.
pub fn rasterize_reference_f64(
    splats: &[Splat2d],
    bins: &TileBins,
    cam: &Camera,
    background: [f32; 3],
) -> RasterF64 {
    use rayon::prelude::*;
    let (w, h) = (cam.width, cam.height);
    let wrap = cam.wrap() as f64;
    let rows: Vec<RasterF64> = (0..h)
        .into_par_iter()
        .map(|py| {
            let mut row = RasterF64::default();
            for px in 0..w {
                let tile = (py / TILE) * cam.tiles_x() + px / TILE;
                let p = composite_pixel_wrapped(
                    splats,
                    bins.tile(tile as usize),
                    px,
                    py,
                    background,
                    wrap,
                );
                row.image.extend_from_slice(&p.colour);
                row.final_transmittance.push(p.transmittance);
                row.depth.push(p.depth);
                row.last_contributor.push(p.last);
            }
            row
        })
        .collect();
    let mut out = RasterF64::default();
    for r in rows {
        out.image.extend(r.image);
        out.final_transmittance.extend(r.final_transmittance);
        out.depth.extend(r.depth);
        out.last_contributor.extend(r.last_contributor);
    }
    out
}

/// CPU reference: [`rasterize_reference_f64`] rounded to f32.
pub fn rasterize_reference(
    splats: &[Splat2d],
    bins: &TileBins,
    cam: &Camera,
    background: [f32; 3],
) -> RasterOutput {
    let r = rasterize_reference_f64(splats, bins, cam, background);
    RasterOutput {
        image: r.image.iter().map(|&x| x as f32).collect(),
        final_transmittance: r.final_transmittance.iter().map(|&x| x as f32).collect(),
        depth: r.depth.iter().map(|&x| x as f32).collect(),
        last_contributor: r.last_contributor,
    }
}

pub(crate) fn validate_background(background: [f32; 3]) -> Result<()> {
    if background.iter().any(|x| !x.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "background {background:?} must be finite"
        )));
    }
    Ok(())
}

/// Bin and rasterize on whichever device `compute` holds.
pub fn rasterize(
    compute: &Compute,
    splats: &[Splat2d],
    cam: &Camera,
    background: [f32; 3],
) -> Result<RasterOutput> {
    splat_intersect::validate(splats, cam)?;
    validate_background(background)?;
    match compute {
        // The fast paths: the references' numbers, bit for bit.
        Compute::Cpu => {
            let bins = super::splat_intersect_cpu::bin_cpu(splats, cam);
            Ok(super::splat_raster_cpu::rasterize_cpu(
                splats, &bins, cam, background,
            ))
        }
        Compute::Gpu(ctx) => {
            let buf = splat_intersect::upload_splats(ctx, splats)?;
            let mut renderer = crate::splat::render::Renderer::new();
            let (mut batch, _) = renderer.forward(
                ctx.batch("splat render"),
                &buf,
                splats.len() as u32,
                cam,
                background,
            )?;
            let read = renderer.read_output(&mut batch)?;
            let back = batch.finish()?;
            Ok(read.decode(&back))
        }
    }
}

/// Record the forward rasterization of `bins` into `image` (3 w h f32),
/// `final_t` (w h f32), `depth` (w h f32) and `last` (w h u32). No host
/// wait.
#[allow(clippy::too_many_arguments)]
pub fn record(
    batch: &mut Batch<'_>,
    splats: &TrackedBuffer,
    bins: &DeviceBins,
    cam: &Camera,
    background: [f32; 3],
    image: &TrackedBuffer,
    final_t: &TrackedBuffer,
    depth: &TrackedBuffer,
    last: &TrackedBuffer,
) -> Result<()> {
    let ctx = batch.ctx();
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "rasterize")?,
        &Params {
            width: cam.width,
            height: cam.height,
            tiles_x: cam.tiles_x(),
            tiles: bins.tiles,
            background: Vec4f([background[0], background[1], background[2], 0.0]),
            wrap: cam.wrap(),
            _pad0: 0,
            _pad1: 0,
            _pad2: 0,
        },
        &[
            splats.as_entire_binding(),
            bins.isect_value().as_entire_binding(),
            bins.gaussian_of().as_entire_binding(),
            bins.ranges.as_entire_binding(),
            image.as_entire_binding(),
            final_t.as_entire_binding(),
            last.as_entire_binding(),
            depth.as_entire_binding(),
        ],
        fold_workgroups(bins.tiles as u64, max_dim)?,
    )
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/splat_raster_fwd.toml`).
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;
    use std::sync::Arc;

    use crate::gpu::GpuContext;
    use crate::kernels::conformance::{CaseReport, CaseSpec};
    use crate::kernels::splat_intersect::cases::{extreme_share, inputs, seams_verified};

    /// Image channels within this of the reference (f32 against f64 over a
    /// few hundred composited splats).
    pub const IMAGE_TOL: f64 = 1e-4;
    /// Final transmittance within this.
    pub const T_TOL: f64 = 1e-5;
    /// The composited depth within this relative error (plus `T_TOL`): a
    /// sum of positive terms, so f32 errs relative to the sum.
    pub const DEPTH_TOL: f64 = 1e-4;

    /// Whether pixel (px, py) meets a compositing threshold so closely that
    /// f32 and f64 may decide differently: some splat's alpha within 1e-5
    /// (relative) of MIN_ALPHA, or a transmittance within 1e-4 of
    /// MIN_TRANSMITTANCE.
    pub fn borderline_pixel(splats: &[Splat2d], ids: &[u32], px: u32, py: u32) -> bool {
        borderline_pixel_wrapped(splats, ids, px, py, 0.0)
    }

    /// [`borderline_pixel`] for a camera whose image wraps every `wrap`
    /// pixels (0: none).
    pub fn borderline_pixel_wrapped(
        splats: &[Splat2d],
        ids: &[u32],
        px: u32,
        py: u32,
        wrap: f64,
    ) -> bool {
        let (x, y) = (px as f64 + 0.5, py as f64 + 0.5);
        let mut t = 1.0f64;
        for &g in ids {
            let alpha = alpha_at_wrapped(&splats[g as usize], x, y, wrap);
            if (alpha - MIN_ALPHA as f64).abs() <= 1e-5 * MIN_ALPHA as f64 {
                return true;
            }
            if alpha < MIN_ALPHA as f64 {
                continue;
            }
            let t_next = t * (1.0 - alpha);
            if (t_next - MIN_TRANSMITTANCE as f64).abs() <= 1e-4 * MIN_TRANSMITTANCE as f64 {
                return true;
            }
            if t_next < MIN_TRANSMITTANCE as f64 {
                break;
            }
            t = t_next;
        }
        false
    }

    /// The first pixel where `got` differs from `want` beyond the
    /// tolerances and is not borderline; and how many were borderline.
    pub fn compare_output(
        got: &RasterOutput,
        want: &RasterOutput,
        splats: &[Splat2d],
        bins: &TileBins,
        cam: &Camera,
    ) -> (Option<String>, u64) {
        let p = cam.pixels();
        if got.image.len() != 3 * p
            || got.final_transmittance.len() != p
            || got.depth.len() != p
            || got.last_contributor.len() != p
        {
            return (
                Some(format!(
                    "output sizes {} / {} / {} / {} for {p} pixels",
                    got.image.len(),
                    got.final_transmittance.len(),
                    got.depth.len(),
                    got.last_contributor.len()
                )),
                0,
            );
        }
        let mut skipped = 0;
        for i in 0..p {
            let di = (0..3)
                .map(|c| (got.image[3 * i + c] as f64 - want.image[3 * i + c] as f64).abs())
                .fold(0.0, f64::max);
            let dt = (got.final_transmittance[i] as f64 - want.final_transmittance[i] as f64).abs();
            let dd = (got.depth[i] as f64 - want.depth[i] as f64).abs();
            let ok = di <= IMAGE_TOL
                && dt <= T_TOL
                && dd <= DEPTH_TOL * (want.depth[i] as f64).abs() + T_TOL
                && got.last_contributor[i] == want.last_contributor[i];
            if ok {
                continue;
            }
            let (px, py) = (i as u32 % cam.width, i as u32 / cam.width);
            let tile = (py / TILE) * cam.tiles_x() + px / TILE;
            if borderline_pixel_wrapped(splats, bins.tile(tile as usize), px, py, cam.wrap() as f64)
            {
                skipped += 1;
                continue;
            }
            return (
                Some(format!(
                    "pixel ({px}, {py}): rgb {:?} vs {:?}, T {} vs {}, depth {} vs {}, last {} vs {} (or the sentinel: an unwritten output)",
                    &got.image[3 * i..3 * i + 3],
                    &want.image[3 * i..3 * i + 3],
                    got.final_transmittance[i],
                    want.final_transmittance[i],
                    got.depth[i],
                    want.depth[i],
                    got.last_contributor[i],
                    want.last_contributor[i]
                )),
                skipped,
            );
        }
        (None, skipped)
    }

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["width", "height", "camera"])?;
        let (splats, cam, bg) = inputs(case)?;
        let gpu = Compute::Gpu(ctx.clone());
        // The reference composites the device's own bins (splat_intersect
        // checks those), so positions and last contributors line up.
        let bins = splat_intersect::bin(&gpu, &splats, &cam)?;
        let got = rasterize(&gpu, &splats, &cam, bg)?;
        let want = rasterize_reference(&splats, &bins, &cam, bg);
        let (mut mismatch, skipped) = compare_output(&got, &want, &splats, &bins, &cam);
        if mismatch.is_none() && skipped * 1000 > cam.pixels() as u64 {
            mismatch = Some(format!("{skipped} borderline pixels of {}", cam.pixels()));
        }
        if mismatch.is_none()
            && cam.pixels() <= 1 << 20
            && rasterize(&gpu, &splats, &cam, bg)? != got
        {
            mismatch = Some("two runs differ".into());
        }
        Ok(CaseReport {
            elements: case.n,
            compared: 6 * cam.pixels() as u64,
            extreme_share: extreme_share(&splats, &cam),
            mismatch,
            verified: seams_verified(&splats, &cam),
            ..Default::default()
        })
    }
}
