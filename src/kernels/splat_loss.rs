//! The photometric loss the original 3DGS trains with, and its gradient:
//! `L = (1 - λ) L1 + λ (1 - SSIM)` of a rendered image `r` against its
//! target `t` (λ = 0.2 there), with `dL/dr` exact for that definition. Host
//! wrapper of `shaders/splat_loss.wgsl` and its CPU reference side by side.
//!
//! The definition, as graphdeco-inria's `utils/loss_utils.py` computes it
//! (`l1_loss` and `ssim` / `_ssim`):
//! - L1 is the mean of `|r - t|` over every pixel channel (`N = 3 w h`).
//! - SSIM is computed per channel with an 11 x 11 Gaussian window of
//!   σ = 1.5, normalised to sum 1 (`create_window`: the outer product of the
//!   normalised 1D Gaussian), applied as a "same" convolution with zero
//!   padding of 5 (`F.conv2d(..., padding=window_size // 2, groups=channel)`),
//!   so a window reaching past the border sees zeros and is not
//!   renormalised. With `μ = G * x`, `σ² = G * x² - μ²` and
//!   `σ_rt = G * (r t) - μ_r μ_t`, the map is
//!   `S = (2 μ_r μ_t + C1)(2 σ_rt + C2) / ((μ_r² + μ_t² + C1)(σ_r² + σ_t² + C2))`
//!   with C1 = 0.01², C2 = 0.03², and SSIM is its mean over pixels and
//!   channels (`size_average=True`).
//!
//! The gradient. Write `S = a b` with `a = (2 μ_r μ_t + C1) / A`,
//! `A = μ_r² + μ_t² + C1`, `b = (2 σ_rt + C2) / B`, `B = σ_r² + σ_t² + C2`.
//! In terms of the five blurred maps `μ_r, μ_t, E_rr = G * r², E_tt, E_rt`:
//! - `∂S/∂μ_r = b (2 μ_t - 2 a μ_r) / A + a (2 b μ_r - 2 μ_t) / B`
//! - `∂S/∂E_rr = -a b / B`
//! - `∂S/∂E_rt = 2 a / B`
//!
//! and `r(p)` enters `μ_r(q)`, `E_rr(q)` and `E_rt(q)` through `G(q - p)`,
//! `G(q - p) 2 r(p)` and `G(q - p) t(p)`. So with `Gᵀ` the transposed blur
//! (the window is symmetric and the padding zero, so `Gᵀ` is `G` itself,
//! with the same zero padding),
//! `dSSIM/dr = (Gᵀ ∂S/∂μ_r + 2 r Gᵀ ∂S/∂E_rr + t Gᵀ ∂S/∂E_rt) / N` and
//! `dL/dr = ((1 - λ) sign(r - t) - λ N dSSIM/dr) / N`, where `sign(0) = 0`
//! as autograd's `abs` gives. Keeping `a` and `b` as ratios (both near 1)
//! means neither `S` nor its partials overflow where `A B` would.
//!
//! The device computes in f32, as the original does, with E[x²] - μ² for the
//! variances; the reference in f64 (`tests/splat_loss.rs` checks it by
//! finite differences and against an independent numpy implementation).
//!
//! Cost on the device: four separable passes of 11 taps over `N` elements
//! (five maps forward, three backward) and a 256-wide reduction, all
//! memory-bound streams. [`LossBuffers`] holds the 8 `N`-float planes the
//! passes share plus the partial sums: about 200 MB at 1080p (8 maps of
//! 6.2 M floats), allocated once and kept across iterations. The loss value stays on the device in
//! [`LossBuffers::totals`] (three floats), so the trainer reads it only when
//! it logs.

use std::sync::Arc;

use rayon::prelude::*;

use super::wgsl::splat_loss::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, ReadSlot, Readback, TrackedBuffer};

pub const SHADER: &str = super::wgsl::splat_loss::NAME;
const WG: u64 = 256;
/// The original's weight of the D-SSIM term (`lambda_dssim`).
pub const LAMBDA_DSSIM: f32 = 0.2;
/// Side of the SSIM window and its radius (`window_size = 11`, padding 5).
pub const SSIM_WINDOW: usize = 11;
pub const SSIM_RADIUS: usize = SSIM_WINDOW / 2;
/// σ of the SSIM window, pixels.
pub const SSIM_SIGMA: f64 = 1.5;
/// SSIM's stabilisers for a dynamic range of 1 (`(0.01)²`, `(0.03)²`).
pub const SSIM_C1: f64 = 0.01 * 0.01;
pub const SSIM_C2: f64 = 0.03 * 0.03;
/// Largest |pixel| accepted. Renders and targets live in [0, 1] (a little
/// above early in training); past this, squares and E[x²] - μ² lose all
/// precision in f32, so such input is refused rather than turned into NaN.
pub const MAX_ABS: f32 = 1e6;

/// The loss of one image pair and its gradient with respect to the render.
#[derive(Debug, Clone, PartialEq)]
pub struct LossOutput {
    /// `(1 - λ) l1 + λ (1 - ssim)`.
    pub loss: f64,
    /// Mean |render - target| over pixel channels.
    pub l1: f64,
    /// Mean of the SSIM map over pixels and channels.
    pub ssim: f64,
    /// Mean squared error over pixel channels (for PSNR; not in the loss).
    pub mse: f64,
    /// dL/d(render), interleaved RGB like the images.
    pub v_render: Vec<f32>,
}

/// (loss, l1, ssim, mse) as the device leaves them in [`LossBuffers::totals`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossTotals {
    pub loss: f64,
    pub l1: f64,
    pub ssim: f64,
    /// Mean squared error over pixel channels: not part of the loss, but
    /// what the training view's PSNR is (the log and the progress bar).
    pub mse: f64,
}

/// The normalised 1D Gaussian of the SSIM window at offsets 0..=5 (the
/// window is symmetric): `exp(-k² / 2σ²)` over its sum for k in -5..=5.
pub fn ssim_weights() -> [f64; SSIM_RADIUS + 1] {
    let raw = |k: i64| (-((k * k) as f64) / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp();
    let total: f64 = (-(SSIM_RADIUS as i64)..=SSIM_RADIUS as i64).map(raw).sum();
    std::array::from_fn(|k| raw(k as i64) / total)
}

// ---------- validation ----------

fn check_size(width: u32, height: u32) -> Result<u64> {
    if width == 0 || height == 0 {
        return Err(Error::InvalidArgument(format!(
            "loss of a {width}x{height} image: both sides must be at least 1"
        )));
    }
    let n = 3 * width as u64 * height as u64;
    // The device offsets element indices as i32.
    if n > i32::MAX as u64 {
        return Err(Error::InvalidArgument(format!(
            "loss of a {width}x{height} image: {n} channels, more than the {} a loss pass indexes",
            i32::MAX
        )));
    }
    Ok(n)
}

fn check_lambda(lambda: f32) -> Result<()> {
    if !(0.0..=1.0).contains(&lambda) {
        return Err(Error::InvalidArgument(format!(
            "D-SSIM weight {lambda}: must be within [0, 1]"
        )));
    }
    Ok(())
}

fn check_image(what: &str, image: &[f32], n: u64, width: u32, height: u32) -> Result<()> {
    if image.len() as u64 != n {
        return Err(Error::InvalidArgument(format!(
            "{what} holds {} floats, a {width}x{height} RGB image {n}",
            image.len()
        )));
    }
    if let Some((i, x)) = image
        .iter()
        .enumerate()
        .find(|(_, x)| !x.is_finite() || x.abs() > MAX_ABS)
    {
        return Err(Error::InvalidArgument(format!(
            "{what} channel {i} is {x}: pixels must be finite and within ±{MAX_ABS}"
        )));
    }
    Ok(())
}

fn check_inputs(
    render: &[f32],
    target: &[f32],
    width: u32,
    height: u32,
    lambda: f32,
) -> Result<u64> {
    let n = check_size(width, height)?;
    check_lambda(lambda)?;
    check_image("render", render, n, width, height)?;
    check_image("target", target, n, width, height)?;
    Ok(n)
}

// ---------- CPU reference ----------

/// One channel of an image as an f64 plane, row-major.
fn plane(image: &[f32], c: usize, f: impl Fn(f64) -> f64 + Sync) -> Vec<f64> {
    image
        .iter()
        .skip(c)
        .step_by(3)
        .map(|&x| f(x as f64))
        .collect()
}

/// `G * src` for a `w x h` plane: the separable window along x then y,
/// zero outside the plane. Parallel over rows.
fn blur(src: &[f64], w: usize, h: usize, g: &[f64; SSIM_RADIUS + 1]) -> Vec<f64> {
    let r = SSIM_RADIUS as isize;
    let mut rows = vec![0.0; w * h];
    rows.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        let line = &src[y * w..(y + 1) * w];
        for (x, o) in out.iter_mut().enumerate() {
            let mut acc = 0.0;
            for k in -r..=r {
                let xx = x as isize + k;
                if xx >= 0 && (xx as usize) < w {
                    acc += g[k.unsigned_abs()] * line[xx as usize];
                }
            }
            *o = acc;
        }
    });
    let mut out = vec![0.0; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        for k in -r..=r {
            let yy = y as isize + k;
            if yy < 0 || yy as usize >= h {
                continue;
            }
            let gk = g[k.unsigned_abs()];
            let line = &rows[yy as usize * w..(yy as usize + 1) * w];
            for (o, &v) in out.iter_mut().zip(line) {
                *o += gk * v;
            }
        }
    });
    out
}

/// The SSIM map at one pixel from the five blurred maps, and its partials
/// with respect to μ_r, E[r²] and E[rt] (see the module docs).
pub fn ssim_terms(mu_r: f64, mu_t: f64, e_rr: f64, e_tt: f64, e_rt: f64) -> (f64, [f64; 3]) {
    let a_den = mu_r * mu_r + mu_t * mu_t + SSIM_C1;
    let b_den = (e_rr - mu_r * mu_r) + (e_tt - mu_t * mu_t) + SSIM_C2;
    let a = (2.0 * mu_r * mu_t + SSIM_C1) / a_den;
    let b = (2.0 * (e_rt - mu_r * mu_t) + SSIM_C2) / b_den;
    let d_mu =
        b * (2.0 * mu_t - 2.0 * a * mu_r) / a_den + a * (2.0 * b * mu_r - 2.0 * mu_t) / b_den;
    (a * b, [d_mu, -a * b / b_den, 2.0 * a / b_den])
}

/// The sum of the SSIM map over one channel and, with `grad`, the
/// derivative of that sum with respect to each render pixel of the channel.
fn ssim_channel(
    render: &[f32],
    target: &[f32],
    c: usize,
    w: usize,
    h: usize,
    grad: bool,
) -> (f64, Option<Vec<f64>>) {
    let g = ssim_weights();
    let r = plane(render, c, |x| x);
    let t = plane(target, c, |x| x);
    let rt: Vec<f64> = r.iter().zip(&t).map(|(a, b)| a * b).collect();
    let mu_r = blur(&r, w, h, &g);
    let mu_t = blur(&t, w, h, &g);
    let e_rr = blur(&plane(render, c, |x| x * x), w, h, &g);
    let e_tt = blur(&plane(target, c, |x| x * x), w, h, &g);
    let e_rt = blur(&rt, w, h, &g);
    drop(rt);
    let terms: Vec<(f64, [f64; 3])> = (0..w * h)
        .into_par_iter()
        .map(|i| ssim_terms(mu_r[i], mu_t[i], e_rr[i], e_tt[i], e_rt[i]))
        .collect();
    // Row sums in parallel, then the rows in order: the same bits every run.
    let row_sums: Vec<f64> = terms
        .par_chunks(w)
        .map(|row| row.iter().map(|(s, _)| s).sum())
        .collect();
    let sum = row_sums.iter().sum();
    if !grad {
        return (sum, None);
    }
    drop((mu_r, mu_t, e_rr, e_tt, e_rt));
    let partial = |k: usize| -> Vec<f64> {
        let map: Vec<f64> = terms.iter().map(|(_, d)| d[k]).collect();
        blur(&map, w, h, &g)
    };
    let (b_mu, b_rr, b_rt) = (partial(0), partial(1), partial(2));
    let d: Vec<f64> = (0..w * h)
        .into_par_iter()
        .map(|i| b_mu[i] + 2.0 * r[i] * b_rr[i] + t[i] * b_rt[i])
        .collect();
    (sum, Some(d))
}

/// Mean SSIM of two interleaved RGB `width x height` images, the
/// definition of the module docs, in f64. The one SSIM of the crate:
/// [`crate::splat::metrics::ssim`] and [`loss_reference`] both call it.
/// Inputs as [`loss`] validates them.
pub fn ssim_reference(render: &[f32], target: &[f32], width: u32, height: u32) -> f64 {
    let (w, h) = (width as usize, height as usize);
    let sum: f64 = (0..3)
        .map(|c| ssim_channel(render, target, c, w, h, false).0)
        .sum();
    sum / (3 * w * h) as f64
}

/// CPU reference of [`loss`]: f64 inside, the gradient exact for the
/// definition of the module docs. Inputs as [`loss`] validates them
/// (lengths `3 w h`, finite pixels, `w, h >= 1`).
pub fn loss_reference(
    render: &[f32],
    target: &[f32],
    width: u32,
    height: u32,
    lambda: f32,
) -> LossOutput {
    let (w, h) = (width as usize, height as usize);
    let n = 3 * w * h;
    let lambda = lambda as f64;
    let channels: Vec<(f64, Vec<f64>)> = (0..3)
        .map(|c| {
            let (s, d) = ssim_channel(render, target, c, w, h, true);
            (s, d.expect("gradient asked for"))
        })
        .collect();
    let ssim = channels.iter().map(|(s, _)| s).sum::<f64>() / n as f64;
    let l1_rows: Vec<f64> = render
        .par_chunks(3 * w)
        .zip(target.par_chunks(3 * w))
        .map(|(a, b)| {
            a.iter()
                .zip(b)
                .map(|(&x, &y)| (x as f64 - y as f64).abs())
                .sum()
        })
        .collect();
    let l1 = l1_rows.iter().sum::<f64>() / n as f64;
    let mse = render
        .par_iter()
        .zip(target.par_iter())
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum::<f64>()
        / n as f64;
    let inv_n = 1.0 / n as f64;
    let v_render = (0..n)
        .into_par_iter()
        .map(|e| {
            let (r, t) = (render[e] as f64, target[e] as f64);
            let sign = if r > t {
                1.0
            } else if r < t {
                -1.0
            } else {
                0.0
            };
            let d_ssim = channels[e % 3].1[e / 3];
            (((1.0 - lambda) * sign - lambda * d_ssim) * inv_n) as f32
        })
        .collect();
    LossOutput {
        loss: (1.0 - lambda) * l1 + lambda * (1.0 - ssim),
        l1,
        ssim,
        mse,
        v_render,
    }
}

/// The loss of `render` against `target` (interleaved RGB, `width x height`,
/// finite pixels within ±[`MAX_ABS`]) with D-SSIM weight `lambda` in [0, 1],
/// and its gradient. Host-slice convenience (tests, small calls); a
/// training loop keeps images on the device and calls [`record`].
pub fn loss(
    compute: &Compute,
    render: &[f32],
    target: &[f32],
    width: u32,
    height: u32,
    lambda: f32,
) -> Result<LossOutput> {
    check_inputs(render, target, width, height, lambda)?;
    match compute {
        Compute::Cpu => Ok(loss_reference(render, target, width, height, lambda)),
        Compute::Gpu(ctx) => run_gpu(ctx, render, target, width, height, lambda),
    }
}

// ---------- device ----------

/// The device buffers one image size's loss passes use, made once and
/// reused every iteration: the five row-blurred maps (then the three
/// row-blurred partials), the three partial-derivative maps, the
/// per-workgroup partial sums and the three totals. Each map is a buffer
/// of its own, as large as one image, so the largest image is the one
/// whose render fits a binding (lavapipe binds 128 MiB: 11 M pixels).
#[derive(Debug)]
pub struct LossBuffers {
    width: u32,
    height: u32,
    rows: [TrackedBuffer; 5],
    grads: [TrackedBuffer; 3],
    partials: TrackedBuffer,
    totals: TrackedBuffer,
}

impl LossBuffers {
    /// Buffers for `width x height` images (about 32 bytes per pixel channel).
    pub fn new(ctx: &GpuContext, width: u32, height: u32) -> Result<LossBuffers> {
        let n = check_size(width, height)?;
        let groups = n.div_ceil(WG);
        let make = |label: &str, bytes: u64| -> Result<TrackedBuffer> {
            ctx.check_binding(&format!("loss {label} for {width}x{height}"), bytes)?;
            ctx.storage_buffer(&format!("loss {label}"), bytes)
        };
        let plane = |label: &str| make(label, n * 4);
        Ok(LossBuffers {
            width,
            height,
            rows: [
                plane("rows r")?,
                plane("rows t")?,
                plane("rows rr")?,
                plane("rows tt")?,
                plane("rows rt")?,
            ],
            grads: [plane("dS/dmu_r")?, plane("dS/dE_rr")?, plane("dS/dE_rt")?],
            partials: make("partial sums", groups * 3 * 4)?,
            totals: make("totals", 16)?,
        })
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// Four floats: loss, l1, ssim, mse, as the last [`record`] left them.
    pub fn totals(&self) -> &TrackedBuffer {
        &self.totals
    }

    /// Ask `batch` for the totals; decode with [`LossBuffers::decode_totals`].
    pub fn read_totals(&self, batch: &mut Batch<'_>) -> ReadSlot {
        batch.read(&self.totals, 0, 16)
    }

    pub fn decode_totals(back: &Readback, slot: ReadSlot) -> LossTotals {
        let f = back.floats(slot);
        LossTotals {
            loss: f[0] as f64,
            l1: f[1] as f64,
            ssim: f[2] as f64,
            mse: f[3] as f64,
        }
    }

    /// Device bytes held.
    pub fn bytes(&self) -> u64 {
        let maps: u64 = self.rows.iter().chain(&self.grads).map(|b| b.size()).sum();
        maps + self.partials.size() + self.totals.size()
    }
}

fn params(width: u32, height: u32, n: u64, lambda: f32) -> Params {
    let g = ssim_weights().map(|x| x as f32);
    Params {
        width,
        height,
        elements: n as u32,
        groups: n.div_ceil(WG) as u32,
        lambda,
        inv_elements: (1.0 / n as f64) as f32,
        pad0: 0,
        pad1: 0,
        weights: [
            [g[0], g[1], g[2], g[3]].into(),
            [g[4], g[5], 0.0, 0.0].into(),
        ],
    }
}

/// Record the loss of `render` against `target` (device buffers of at
/// least `3 w h` floats, interleaved RGB) into `batch`: dL/d(render) into
/// `v_render_out` (a third buffer, at least as large), and (loss, l1, ssim)
/// into `bufs.totals()`, which the caller reads when it wants them. Five
/// dispatches, no wait, nothing read back. Pixel values are not checked
/// here (they never leave the device); the host wrapper [`loss`] checks them.
#[allow(clippy::too_many_arguments)]
pub fn record(
    batch: &mut Batch<'_>,
    bufs: &LossBuffers,
    render: &TrackedBuffer,
    target: &TrackedBuffer,
    w: u32,
    h: u32,
    lambda: f32,
    v_render_out: &TrackedBuffer,
) -> Result<()> {
    let n = check_size(w, h)?;
    check_lambda(lambda)?;
    if (bufs.width, bufs.height) != (w, h) {
        return Err(Error::InvalidArgument(format!(
            "loss buffers are for {}x{} images, not {w}x{h}",
            bufs.width, bufs.height
        )));
    }
    for (what, b) in [
        ("render", render),
        ("target", target),
        ("v_render_out", v_render_out),
    ] {
        if b.size() < n * 4 {
            return Err(Error::InvalidArgument(format!(
                "loss {what} buffer holds {} bytes, a {w}x{h} RGB image needs {}",
                b.size(),
                n * 4
            )));
        }
    }
    let ctx = batch.ctx();
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    let grid = fold_workgroups(n.div_ceil(WG), max_dim)?;
    let p = params(w, h, n, lambda);
    let kernel = |entry: &'static str| ctx.kernel(SHADER, SOURCE, entry);
    let rows = bufs.rows.each_ref().map(|b| b.as_entire_binding());
    let grads = bufs.grads.each_ref().map(|b| b.as_entire_binding());
    let (image, truth) = (render.as_entire_binding(), target.as_entire_binding());
    let fwd_rows: Vec<_> = [image.clone(), truth.clone()]
        .into_iter()
        .chain(rows.iter().cloned())
        .collect();
    batch.dispatch(&*kernel("blur_rows_fwd")?, &p, &fwd_rows, grid)?;
    let fwd_cols: Vec<_> = fwd_rows
        .iter()
        .cloned()
        .chain(grads.iter().cloned())
        .chain([bufs.partials.as_entire_binding()])
        .collect();
    batch.dispatch(&*kernel("blur_cols_fwd")?, &p, &fwd_cols, grid)?;
    let bwd_rows: Vec<_> = rows[..3].iter().chain(&grads).cloned().collect();
    batch.dispatch(&*kernel("blur_rows_bwd")?, &p, &bwd_rows, grid)?;
    let bwd_cols: Vec<_> = [image, truth]
        .into_iter()
        .chain(rows[..3].iter().cloned())
        .chain([v_render_out.as_entire_binding()])
        .collect();
    batch.dispatch(&*kernel("blur_cols_bwd")?, &p, &bwd_cols, grid)?;
    batch.dispatch(
        &*kernel("reduce")?,
        &p,
        &[
            bufs.partials.as_entire_binding(),
            bufs.totals.as_entire_binding(),
        ],
        fold_workgroups(1, max_dim)?,
    )?;
    Ok(())
}

fn upload(ctx: &GpuContext, label: &str, image: &[f32]) -> Result<TrackedBuffer> {
    let bytes = std::mem::size_of_val(image) as u64;
    ctx.check_binding(label, bytes)?;
    ctx.upload_bytes(label, bytemuck::cast_slice(image))
}

fn run_gpu(
    ctx: &Arc<GpuContext>,
    render: &[f32],
    target: &[f32],
    width: u32,
    height: u32,
    lambda: f32,
) -> Result<LossOutput> {
    let n = render.len() as u64;
    let r = upload(ctx, "loss render", render)?;
    let t = upload(ctx, "loss target", target)?;
    let bufs = LossBuffers::new(ctx, width, height)?;
    let mut batch = ctx.batch("splat_loss");
    let v = batch.scratch("loss v_render", n * 4)?;
    record(&mut batch, &bufs, &r, &t, width, height, lambda, &v)?;
    let totals = bufs.read_totals(&mut batch);
    let grad = batch.read(&v, 0, n * 4);
    let back = batch.finish()?;
    let sums = LossBuffers::decode_totals(&back, totals);
    Ok(LossOutput {
        loss: sums.loss,
        l1: sums.l1,
        ssim: sums.ssim,
        mse: sums.mse,
        v_render: back.floats(grad),
    })
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/splat_loss.toml`).
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec};

    fn unit(w: u32) -> f32 {
        (w >> 8) as f32 / (1u32 << 24) as f32
    }

    /// A test image pair: `random`: a smooth field plus noise as the target
    /// and a perturbed copy of it as the render (what training sees);
    /// `extremes`: channels at exactly 0 or 1, with a third of the pixels
    /// identical in both images (SSIM 1 windows, L1 kinks) and the rest
    /// independent.
    pub fn images(data: &str, width: u32, height: u32, seed: u64) -> Result<(Vec<f32>, Vec<f32>)> {
        let n = 3 * width as u64 * height as u64;
        let a = random_words(n, seed);
        let b = random_words(n, seed ^ 0x51A7);
        match data {
            "random" => {
                let target: Vec<f32> = (0..n as usize)
                    .map(|e| {
                        let (p, c) = (e / 3, e % 3);
                        let (x, y) = ((p % width as usize) as f32, (p / width as usize) as f32);
                        let smooth =
                            0.5 + 0.3 * (0.11 * x + 0.7 * c as f32).sin() * (0.07 * y).cos();
                        (smooth + 0.2 * (unit(a[e]) - 0.5)).clamp(0.0, 1.0)
                    })
                    .collect();
                let render = target
                    .iter()
                    .zip(&b)
                    .map(|(&t, &w)| (t + 0.3 * (unit(w) - 0.5)).clamp(0.0, 1.0))
                    .collect();
                Ok((render, target))
            }
            "extremes" => {
                let bit = |w: u32| if w & 0x100 != 0 { 1.0 } else { 0.0 };
                let target: Vec<f32> = a.iter().map(|&w| bit(w)).collect();
                let render = (0..n as usize)
                    .map(|e| {
                        if (e / 3) % 3 == 0 {
                            target[e]
                        } else {
                            bit(b[e])
                        }
                    })
                    .collect();
                Ok((render, target))
            }
            other => Err(Error::InvalidArgument(format!(
                "unknown loss image data '{other}'"
            ))),
        }
    }

    /// Largest |gpu - reference| of the gradient, relative to the largest
    /// |reference| (at least `floor`, for gradients that vanish), and where.
    pub fn gradient_error(got: &[f32], want: &[f32], floor: f64) -> (f64, usize) {
        let scale = want.iter().fold(floor, |m, &x| m.max(x.abs() as f64));
        let mut worst = (0.0, 0);
        for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
            let d = (g as f64 - w as f64).abs();
            // NaN (a sentinel or an overflow) is worse than any number.
            let d = if d.is_nan() { f64::INFINITY } else { d };
            if d > worst.0 {
                worst = (d, i);
            }
        }
        if got.len() != want.len() {
            return (f64::INFINITY, got.len().min(want.len()));
        }
        (worst.0 / scale, worst.1)
    }

    /// The device's tolerances against the f64 reference (see the spec).
    /// The gradient's, relative to its largest element.
    pub const GRADIENT_TOLERANCE: f64 = 2e-4;
    /// Relative, for the mean of |r - t| (f32 sums of exact differences).
    pub const L1_TOLERANCE: f64 = 1e-5;
    /// Absolute, for SSIM: the f32 variances E[x²] - μ² of a flat window
    /// are about 1e-8 off, against C2 = 9e-4, as in the original's f32.
    pub const SSIM_TOLERANCE: f64 = 1e-4;

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["width", "height", "lambda"])?;
        let width = case.u32_or("width", 16)?;
        let height = case.u32_or("height", 16)?;
        let lambda = case.f64_or("lambda", LAMBDA_DSSIM as f64)? as f32;
        let n = 3 * width as u64 * height as u64;
        let gpu = Compute::Gpu(ctx.clone());
        if n == 0 {
            // An empty image has no mean: both paths refuse it.
            let (r, t) = (Vec::new(), Vec::new());
            let refused = |c: &Compute| {
                matches!(
                    loss(c, &r, &t, width, height, lambda),
                    Err(Error::InvalidArgument(_))
                )
            };
            return Ok(CaseReport {
                // Elements are pixels (three channels each).
                elements: 0,
                mismatch: (!refused(&gpu) || !refused(&Compute::Cpu))
                    .then(|| "an empty image was not refused".to_string()),
                ..Default::default()
            });
        }
        let (render, target) = images(&case.data, width, height, case.seed)?;
        let got = loss(&gpu, &render, &target, width, height, lambda)?;
        let want = loss_reference(&render, &target, width, height, lambda);
        let mut report = CaseReport {
            elements: n / 3,
            compared: n + 3,
            // Channels at 0 or 1, and pixels equal in both images.
            extreme_share: share_of(&render.iter().zip(&target).collect::<Vec<_>>(), |(r, t)| {
                **r == 0.0 || **r == 1.0 || r == t
            }),
            ..Default::default()
        };
        // 1 / N: the size of the L1 term's gradient, the natural unit.
        let (err, at) = gradient_error(&got.v_render, &want.v_render, 1.0 / n as f64);
        let weight = lambda as f64;
        for (what, g, w, tol) in [
            (
                "loss",
                got.loss,
                want.loss,
                weight * SSIM_TOLERANCE + L1_TOLERANCE * want.loss,
            ),
            ("l1", got.l1, want.l1, L1_TOLERANCE * want.l1),
            ("mse", got.mse, want.mse, L1_TOLERANCE * want.mse),
            ("ssim", got.ssim, want.ssim, SSIM_TOLERANCE),
        ] {
            // Written so that NaN fails.
            let within = (g - w).abs() <= tol;
            if !within {
                report.mismatch = Some(format!("{what} {g} vs reference {w}"));
            }
        }
        let gradient_within = err <= GRADIENT_TOLERANCE;
        if report.mismatch.is_none() && !gradient_within {
            report.mismatch = Some(format!(
                "dL/dr element {at}: {:?} vs reference {:?} ({err:.2e} of the largest |dL/dr|)",
                got.v_render.get(at),
                want.v_render.get(at)
            ));
        }
        // Deterministic: a second run gives the same bits (checked on the
        // smaller cases; the largest would double lavapipe's minute).
        if report.mismatch.is_none() && n <= 1 << 20 {
            let again = loss(&gpu, &render, &target, width, height, lambda)?;
            if again != got {
                report.mismatch = Some("a second run differs".into());
            }
        }
        Ok(report)
    }
}
