//! ORB image pyramid: a grey image shrunk by a scale factor s > 1 to
//! (round(w / s), round(h / s)) with area (box) resampling. Host wrapper
//! (`shaders/orb_pyramid.wgsl`) and CPU reference side by side.
//!
//! Why area resampling: each output pixel is the exact mean of the source
//! over its footprint, which is what a camera with s-times larger pixels
//! would record. That is the anti-aliasing a pyramid needs (a box of the
//! output pixel's width), it needs no tuning (unlike a Gaussian prefilter's
//! sigma), it preserves mean brightness, and it can be computed entirely in
//! integers: overlaps are counted in units of 1/out_width source pixel, so
//! the shader and the reference produce identical bytes. That makes the SfM
//! extractor (`crate::sfm::features`) find the same keypoints on both paths.
//!
//! Geometry: the horizontal ratio is sx = w / round(w / s) and the vertical
//! one sy = h / round(h / s) (so the output covers the input exactly); the
//! output pixel-index coordinate x maps to the input's (x + 0.5) sx - 0.5.
//! Images are one u32 per pixel on the device, as for the other ORB kernels.

use super::wgsl::orb_pyramid::{Params, SOURCE};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, TrackedBuffer};
use crate::kernels::cpu_simd::{Kernel, Simd};

pub const SHADER: &str = super::wgsl::orb_pyramid::NAME;
/// Invocations per workgroup; each makes four pixels (one packed word).
const WG: u64 = 64;
/// The largest side either path accepts: it keeps every integer the
/// resampler forms below 2^32.
pub const MAX_SIDE: u32 = 65_535;

/// A grey image, one byte per pixel, row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrayImage {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

fn check_input(gray: &[u8], width: u32, height: u32) -> Result<()> {
    if gray.len() as u64 != width as u64 * height as u64 {
        return Err(Error::InvalidArgument(format!(
            "{} pixels for a {width}x{height} grey image",
            gray.len()
        )));
    }
    if width > MAX_SIDE || height > MAX_SIDE {
        return Err(Error::InvalidArgument(format!(
            "a {width}x{height} image is too large for the pyramid (at most {MAX_SIDE} per side)"
        )));
    }
    Ok(())
}

/// The size of an image `width` x `height` shrunk by `scale`:
/// (round(width / scale), round(height / scale)). `scale` must be finite and > 1.
pub fn level_size(width: u32, height: u32, scale: f32) -> Result<(u32, u32)> {
    if !scale.is_finite() || scale <= 1.0 {
        return Err(Error::InvalidArgument(format!(
            "a pyramid scale factor must be finite and greater than 1, got {scale}"
        )));
    }
    let side = |n: u32| (n as f64 / scale as f64).round() as u32;
    Ok((side(width), side(height)))
}

fn sizes(width: u32, height: u32, scales: &[f32]) -> Result<Vec<(u32, u32)>> {
    scales
        .iter()
        .map(|&s| level_size(width, height, s))
        .collect()
}

fn check_resample(
    gray: &[u8],
    width: u32,
    height: u32,
    out_width: u32,
    out_height: u32,
) -> Result<()> {
    check_input(gray, width, height)?;
    if out_width > width || out_height > height {
        return Err(Error::InvalidArgument(format!(
            "the pyramid only shrinks: {width}x{height} -> {out_width}x{out_height}"
        )));
    }
    Ok(())
}

/// CPU reference: `gray` (`width` x `height`) area-resampled to
/// `out_width` x `out_height` (each at most the input's side), with the
/// shader's integer steps.
pub fn resample_reference(
    gray: &[u8],
    width: u32,
    height: u32,
    out_width: u32,
    out_height: u32,
) -> Result<Vec<u8>> {
    check_resample(gray, width, height, out_width, out_height)?;
    let (iw, ih, ow, oh) = (width, height, out_width, out_height);
    let mut out = vec![0u8; ow as usize * oh as usize];
    if out.is_empty() {
        return Ok(out);
    }
    out.par_chunks_mut(ow as usize)
        .enumerate()
        .for_each(|(oy, row_out)| {
            let oy = oy as u32;
            let (ya, yb) = (oy * ih, oy * ih + ih);
            for (ox, px) in row_out.iter_mut().enumerate() {
                let ox = ox as u32;
                let (xa, xb) = (ox * iw, ox * iw + iw);
                let mut acc = 0u32;
                for j in ya / oh..=(yb - 1) / oh {
                    let wy = yb.min((j + 1) * oh) - ya.max(j * oh);
                    let mut row = 0u32;
                    for i in xa / ow..=(xb - 1) / ow {
                        let wx = xb.min((i + 1) * ow) - xa.max(i * ow);
                        row += wx * gray[(j * iw + i) as usize] as u32;
                    }
                    acc += wy * ((row * 256 + iw / 2) / iw);
                }
                *px = ((acc + ih * 128) / (ih * 256)) as u8;
            }
        });
    Ok(out)
}

/// The footprint of each output column (or row) over the input: first
/// input index and the overlap weight of each input it touches.
struct Taps {
    first: Vec<u32>,
    /// Offsets into `weights` per output, plus one past the end.
    start: Vec<usize>,
    weights: Vec<u32>,
}

impl Taps {
    fn new(input: u32, output: u32) -> Taps {
        let mut t = Taps {
            first: Vec::with_capacity(output as usize),
            start: vec![0],
            weights: Vec::new(),
        };
        for o in 0..output {
            let (a, b) = (o * input, o * input + input);
            t.first.push(a / output);
            for i in a / output..=(b - 1) / output {
                t.weights.push(b.min((i + 1) * output) - a.max(i * output));
            }
            t.start.push(t.weights.len());
        }
        t
    }

    fn of(&self, o: usize) -> (usize, &[u32]) {
        (
            self.first[o] as usize,
            &self.weights[self.start[o]..self.start[o + 1]],
        )
    }

    /// The most inputs any one output touches.
    fn widest(&self) -> usize {
        self.start
            .windows(2)
            .map(|s| s[1] - s[0])
            .max()
            .unwrap_or(0)
    }
}

/// [`Taps`] with the same number of weights (`taps`) for every output,
/// zeros padding the narrower footprints, and each window moved left where
/// it would run past the input's end. A fixed count lets the column loop be
/// compiled for it (unrolled, no inner loop bound); the zeros add nothing.
struct FixedTaps {
    taps: usize,
    first: Vec<u32>,
    /// `taps` weights per output.
    weights: Vec<u32>,
}

impl FixedTaps {
    fn new(input: u32, output: u32) -> FixedTaps {
        let exact = Taps::new(input, output);
        let taps = exact.widest();
        let mut fixed = FixedTaps {
            taps,
            first: Vec::with_capacity(output as usize),
            weights: vec![0; taps * output as usize],
        };
        for o in 0..output as usize {
            let (i0, w) = exact.of(o);
            // No footprint is wider than the input, so `input - taps` >= 0.
            let start = i0.min(input as usize - taps);
            fixed.first.push(start as u32);
            let pad = i0 - start;
            fixed.weights[o * taps + pad..o * taps + pad + w.len()].copy_from_slice(w);
        }
        fixed
    }
}

/// floor(n / d) for every n up to a bound, as a multiply and a shift: a
/// division costs some 25 cycles and does not vectorise; this is two
/// instructions and does. With m = ceil(2^k / d) = (2^k + e) / d,
/// n m / 2^k = n / d + n e / (d 2^k); where n_max e < 2^k the second term
/// stays below 1 / d, too little to carry n / d past the next integer.
/// m < 2^32 keeps n m a single u32 x u32 -> u64 product.
#[derive(Debug, Clone, Copy)]
struct Reciprocal {
    m: u64,
    shift: u32,
}

impl Reciprocal {
    /// The smallest such (m, k) for dividing by `d` (> 0) any n <= `n_max`
    /// (< 2^32), or None where m would not fit 32 bits (for the pyramid's
    /// numerators that is a divisor above about 46,000).
    fn new(d: u32, n_max: u64) -> Option<Reciprocal> {
        (0..64u32)
            .find_map(|shift| {
                let p = 1u128 << shift;
                let m = p.div_ceil(d as u128);
                let e = m * d as u128 - p;
                (n_max as u128 * e < p).then_some((m, shift))
            })
            .and_then(|(m, shift)| (m < 1 << 32).then_some(Reciprocal { m: m as u64, shift }))
    }

    #[inline(always)]
    fn divide(self, n: u32) -> u32 {
        ((n as u64 * self.m) >> self.shift) as u32
    }
}

/// One input row's footprint means, `(Σ w p * 256 + iw / 2) / iw` per output
/// column as in the reference, with a fixed tap count `T`.
#[inline(always)]
fn row_means_fixed<const T: usize>(
    src: &[u8],
    cols: &FixedTaps,
    half: u32,
    q: Reciprocal,
    out: &mut [u32],
) {
    for ((m, &i0), w) in out
        .iter_mut()
        .zip(&cols.first)
        .zip(cols.weights.chunks_exact(T))
    {
        let p: &[u8; T] = src[i0 as usize..i0 as usize + T].try_into().unwrap();
        let mut row = 0u32;
        for t in 0..T {
            row += w[t] * p[t] as u32;
        }
        *m = q.divide(row * 256 + half);
    }
}

/// [`row_means_fixed`] for any tap count (very large shrink factors).
#[inline(always)]
fn row_means_any(src: &[u8], cols: &FixedTaps, half: u32, q: Reciprocal, out: &mut [u32]) {
    let taps = cols.taps;
    for ((m, &i0), w) in out
        .iter_mut()
        .zip(&cols.first)
        .zip(cols.weights.chunks_exact(taps))
    {
        let p = &src[i0 as usize..i0 as usize + taps];
        let row: u32 = w.iter().zip(p).map(|(&w, &p)| w * p as u32).sum();
        *m = q.divide(row * 256 + half);
    }
}

#[inline(always)]
fn row_means(src: &[u8], cols: &FixedTaps, half: u32, q: Reciprocal, out: &mut [u32]) {
    match cols.taps {
        1 => row_means_fixed::<1>(src, cols, half, q, out),
        2 => row_means_fixed::<2>(src, cols, half, q, out),
        3 => row_means_fixed::<3>(src, cols, half, q, out),
        4 => row_means_fixed::<4>(src, cols, half, q, out),
        5 => row_means_fixed::<5>(src, cols, half, q, out),
        6 => row_means_fixed::<6>(src, cols, half, q, out),
        _ => row_means_any(src, cols, half, q, out),
    }
}

/// Output rows per parallel task: each task recomputes at most one input
/// row's means that the previous band also needed.
const BAND: usize = 32;

/// What every band of one level shares.
struct Level<'a> {
    gray: &'a [u8],
    iw: usize,
    ih: u32,
    ow: usize,
    cols: FixedTaps,
    rows: Taps,
    by_iw: Reciprocal,
    by_ih: Reciprocal,
}

/// Output rows `first ..` (as many as `out_rows` holds) of a level.
struct Band<'a, 'b> {
    level: &'a Level<'b>,
    first: usize,
    out_rows: &'a mut [u8],
}

impl Kernel for Band<'_, '_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        band(self.level, self.first, self.out_rows)
    }
}

/// [`Band`]'s work. The means of input row j live in ring slot
/// j % ring_rows: the rows one output row needs are consecutive and at most
/// `rows.widest()`, and the next output row starts at or after the last of
/// them.
#[inline(always)]
fn band(level: &Level<'_>, first: usize, out_rows: &mut [u8]) {
    let Level {
        gray, iw, ih, ow, ..
    } = *level;
    let ring_rows = level.rows.widest();
    let mut ring = vec![0u32; ring_rows * ow];
    let mut acc = vec![0u32; ow];
    let mut next = level.rows.of(first).0;
    for (r, row_out) in out_rows.chunks_exact_mut(ow).enumerate() {
        let (j0, wy) = level.rows.of(first + r);
        for j in next.max(j0)..j0 + wy.len() {
            let slot = j % ring_rows;
            row_means(
                &gray[j * iw..(j + 1) * iw],
                &level.cols,
                iw as u32 / 2,
                level.by_iw,
                &mut ring[slot * ow..(slot + 1) * ow],
            );
        }
        next = j0 + wy.len();
        acc.fill(ih * 128);
        for (k, &w) in wy.iter().enumerate() {
            let slot = (j0 + k) % ring_rows;
            for (a, &m) in acc.iter_mut().zip(&ring[slot * ow..(slot + 1) * ow]) {
                *a += w * m;
            }
        }
        for (px, &a) in row_out.iter_mut().zip(&acc) {
            *px = (level.by_ih.divide(a) >> 8) as u8;
        }
    }
}

/// [`resample_reference`]'s result by the same integer steps, arranged for
/// speed: a footprint row's mean does not depend on the output row, so each
/// (input row, output column) mean is computed once per band of output rows
/// (the reference computes it for every output row that overlaps the input
/// row) and kept in a ring of the last few input rows; the overlap weights
/// are precomputed per column (padded to one count) and per row; the
/// divisions by the constant iw and ih are multiplications by their exact
/// reciprocals, and the vertical sums run along whole rows, so both loops
/// vectorise. Division by ih * 256 is division by ih, then by 256 (floor
/// of a floor). The quotients are the reference's, so the levels are
/// bit-identical.
pub fn resample_cpu(
    gray: &[u8],
    width: u32,
    height: u32,
    out_width: u32,
    out_height: u32,
) -> Result<Vec<u8>> {
    resample_cpu_with(Simd::best(), gray, width, height, out_width, out_height)
}

/// [`resample_cpu`] with its loops compiled for `simd` (the same bytes on
/// every choice; tests compare them).
pub fn resample_cpu_with(
    simd: Simd,
    gray: &[u8],
    width: u32,
    height: u32,
    out_width: u32,
    out_height: u32,
) -> Result<Vec<u8>> {
    check_resample(gray, width, height, out_width, out_height)?;
    let (iw, ih, ow, oh) = (width, height, out_width, out_height);
    let mut out = vec![0u8; ow as usize * oh as usize];
    if out.is_empty() {
        return Ok(out);
    }
    // Largest numerators: a row sum of 255 * iw, times 256, plus iw / 2; a
    // column sum of means (<= 65,280 each) weighted to ih, plus 128 ih.
    let by_iw = Reciprocal::new(iw, 65_280 * iw as u64 + iw as u64 / 2);
    let by_ih = Reciprocal::new(ih, 65_408 * ih as u64);
    let (Some(by_iw), Some(by_ih)) = (by_iw, by_ih) else {
        return resample_reference(gray, width, height, out_width, out_height);
    };
    let level = Level {
        gray,
        iw: iw as usize,
        ih,
        ow: ow as usize,
        cols: FixedTaps::new(iw, ow),
        rows: Taps::new(ih, oh),
        by_iw,
        by_ih,
    };
    out.par_chunks_mut(BAND * level.ow)
        .enumerate()
        .for_each(|(b, out_rows)| {
            simd.run(Band {
                level: &level,
                first: b * BAND,
                out_rows,
            })
        });
    Ok(out)
}

/// CPU reference: `gray` shrunk by `scale` (see [`level_size`]).
pub fn downsample_reference(gray: &[u8], width: u32, height: u32, scale: f32) -> Result<GrayImage> {
    let (w, h) = level_size(width, height, scale)?;
    Ok(GrayImage {
        width: w,
        height: h,
        pixels: resample_reference(gray, width, height, w, h)?,
    })
}

/// `gray` shrunk by `scale`, on whichever device `compute` holds.
pub fn downsample(
    compute: &Compute,
    gray: &[u8],
    width: u32,
    height: u32,
    scale: f32,
) -> Result<GrayImage> {
    let mut levels = pyramid(compute, gray, width, height, &[scale])?;
    Ok(levels.remove(0))
}

/// One image per scale, each shrunk from the full-resolution input (not
/// from the previous level, so no rounding accumulates). On the GPU the
/// input is uploaded once and all levels run in one submission.
pub fn pyramid(
    compute: &Compute,
    gray: &[u8],
    width: u32,
    height: u32,
    scales: &[f32],
) -> Result<Vec<GrayImage>> {
    match compute {
        // Levels in parallel too: the small ones have few bands each.
        Compute::Cpu => scales
            .par_iter()
            .map(|&s| {
                let (w, h) = level_size(width, height, s)?;
                Ok(GrayImage {
                    width: w,
                    height: h,
                    pixels: resample_cpu(gray, width, height, w, h)?,
                })
            })
            .collect(),
        Compute::Gpu(ctx) => pyramid_gpu(ctx, gray, width, height, scales),
    }
}

pub fn downsample_gpu(
    ctx: &GpuContext,
    gray: &[u8],
    width: u32,
    height: u32,
    scale: f32,
) -> Result<GrayImage> {
    let mut levels = pyramid_gpu(ctx, gray, width, height, &[scale])?;
    Ok(levels.remove(0))
}

pub fn pyramid_gpu(
    ctx: &GpuContext,
    gray: &[u8],
    width: u32,
    height: u32,
    scales: &[f32],
) -> Result<Vec<GrayImage>> {
    check_input(gray, width, height)?;
    let sizes = sizes(width, height, scales)?;
    let mut levels: Vec<GrayImage> = sizes
        .iter()
        .map(|&(w, h)| GrayImage {
            width: w,
            height: h,
            pixels: Vec::new(),
        })
        .collect();
    let work: Vec<usize> = (0..sizes.len())
        .filter(|&l| sizes[l].0 as u64 * sizes[l].1 as u64 > 0)
        .collect();
    if work.is_empty() {
        return Ok(levels);
    }
    ctx.check_binding(&format!("a {width}x{height} grey image"), gray.len() as u64)?;

    // Grey goes up packed, four pixels per word, and levels come back packed.
    let src = ctx.upload_bytes("pyramid source", gray)?;
    let mut batch = ctx.batch("orb_pyramid");
    let outputs = record(
        &mut batch,
        &src,
        width,
        height,
        &work.iter().map(|&l| sizes[l]).collect::<Vec<_>>(),
    )?;
    let slots: Vec<_> = outputs.iter().map(|b| batch.read(b, 0, b.size())).collect();
    let back = batch.finish()?;
    for (&l, slot) in work.iter().zip(slots) {
        let n = sizes[l].0 as usize * sizes[l].1 as usize;
        let mut bytes = back.bytes(slot).to_vec();
        bytes.truncate(n);
        levels[l].pixels = bytes;
    }
    Ok(levels)
}

/// Record the levels of `sizes` (each with both sides > 0) from a packed
/// grey image on the device; returns one packed level buffer each.
pub fn record(
    batch: &mut Batch<'_>,
    src: &TrackedBuffer,
    width: u32,
    height: u32,
    sizes: &[(u32, u32)],
) -> Result<Vec<TrackedBuffer>> {
    let ctx = batch.ctx();
    let kernel = ctx.kernel(SHADER, SOURCE, "downsample")?;
    let mut outputs = Vec::with_capacity(sizes.len());
    for &(w, h) in sizes {
        let n = w as u64 * h as u64;
        ctx.check_binding(&format!("a {w}x{h} pyramid level"), n)?;
        let dst = batch.scratch("pyramid level", n)?;
        // One invocation per output word of four pixels.
        let grid = fold_workgroups(
            n.div_ceil(4 * WG),
            ctx.limits().max_compute_workgroups_per_dimension,
        )?;
        batch.dispatch(
            &kernel,
            &Params {
                in_width: width,
                in_height: height,
                out_width: w,
                out_height: h,
            },
            &[src.as_entire_binding(), dst.as_entire_binding()],
            grid,
        )?;
        outputs.push(dst);
    }
    Ok(outputs)
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/orb_pyramid.toml`), built only
/// with the `conformance` feature, which the tests and benches turn on: the
/// release binary carries no test harness.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec, KernelSpec};

    /// Conformance inputs: random bytes, a smooth ramp with texture, all 0,
    /// all 255, or a 0/255 checkerboard ("extremes").
    fn case_gray(w: u32, h: u32, data: &str, seed: u64) -> Result<Vec<u8>> {
        let n = w as u64 * h as u64;
        Ok(match data {
            "random" => random_words(n, seed).iter().map(|r| *r as u8).collect(),
            "smooth" => (0..n)
                .map(|i| {
                    let (x, y) = ((i % w as u64) as f64, (i / w as u64) as f64);
                    (127.5 + 100.0 * (x * 0.05).sin() * (y * 0.031).cos() + 20.0 * (x * 0.7).sin())
                        as u8
                })
                .collect(),
            "zeros" => vec![0; n as usize],
            "max" => vec![255; n as usize],
            "extremes" => (0..n)
                .map(|i| {
                    if (i % w as u64 + i / w as u64) & 1 == 0 {
                        0
                    } else {
                        255
                    }
                })
                .collect(),
            other => {
                return Err(Error::InvalidArgument(format!(
                    "unknown grey data '{other}'"
                )))
            }
        })
    }

    pub(crate) fn conformance_case(
        ctx: &GpuContext,
        spec: &KernelSpec,
        case: &CaseSpec,
    ) -> Result<CaseReport> {
        case.allow(&["width", "height", "scale"])?;
        let (w, h) = (case.u32_or("width", 67)?, case.u32_or("height", 45)?);
        let scale = case.f64_or("scale", 1.2)? as f32;
        let gray = case_gray(w, h, &case.data, case.seed)?;
        let got = downsample_gpu(ctx, &gray, w, h, scale)?;
        let want = downsample_reference(&gray, w, h, scale)?;
        let mut report = CaseReport {
            elements: want.pixels.len() as u64,
            compared: want.pixels.len() as u64,
            extreme_share: share_of(&gray, |&g| g == 0 || g == 255),
            ..Default::default()
        };
        if (got.width, got.height) != (want.width, want.height)
            || got.pixels.len() != want.pixels.len()
        {
            report.mismatch = Some(format!(
                "gpu level {}x{} ({} pixels) vs reference {}x{}",
                got.width,
                got.height,
                got.pixels.len(),
                want.width,
                want.height
            ));
            return Ok(report);
        }
        let worst = got
            .pixels
            .iter()
            .zip(&want.pixels)
            .enumerate()
            .map(|(i, (&a, &b))| ((a as i32 - b as i32).unsigned_abs(), i))
            .max();
        if let Some((d, i)) = worst {
            if d > spec.tolerance.max_abs {
                report.mismatch = Some(format!(
                    "pixel ({}, {}): gpu {} vs reference {} (tolerance {})",
                    i as u32 % want.width,
                    i as u32 / want.width,
                    got.pixels[i],
                    want.pixels[i],
                    spec.tolerance.max_abs
                ));
                return Ok(report);
            }
        }
        // The constant images must stay constant: area resampling preserves means.
        let constant = match case.data.as_str() {
            "zeros" => Some(0u8),
            "max" => Some(255u8),
            _ => None,
        };
        if let Some(v) = constant {
            if let Some(i) = want.pixels.iter().position(|&p| p != v) {
                report.mismatch = Some(format!(
                    "a constant {v} image resampled to {} at pixel {i}",
                    want.pixels[i]
                ));
            }
        }
        Ok(report)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every divisor the pyramid meets up to 46,000 has a 32-bit reciprocal,
    /// and the quotients are exact around every multiple of it.
    #[test]
    fn reciprocals_divide_exactly() {
        let n_max = |d: u32| 65_408 * d as u64 + d as u64 / 2;
        for d in 1..=46_000u32 {
            assert!(Reciprocal::new(d, n_max(d)).is_some(), "{d}");
        }
        for d in [
            1u32, 2, 3, 7, 255, 256, 1000, 1600, 1920, 4095, 33_333, 46_000,
        ] {
            let q = Reciprocal::new(d, n_max(d)).unwrap();
            for k in 0..=n_max(d) / d as u64 {
                for n in [k * d as u64, k * d as u64 + d as u64 - 1] {
                    let n = n.min(n_max(d)) as u32;
                    assert_eq!(q.divide(n), n / d, "{n} / {d}");
                }
            }
        }
    }
}
