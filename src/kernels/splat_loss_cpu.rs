//! The fast CPU path of the training loss: [`super::splat_loss::loss_reference`]'s
//! loss, L1, SSIM and gradient bit for bit (the MSE, which only the log
//! reads, to within rounding: see below), checked in `tests/splat_cpu_fast.rs`.
//!
//! The reference blurs one plane at a time, each pass parallel over rows,
//! with a bounds test per tap: about thirty small parallel passes per
//! channel, each scalar. Here the 15 forward blurs (five maps of three
//! channels) run as 15 parallel jobs, then the 9 blurs of the partials, and
//! each pass is written tap-outer, pixel-inner over the range where the tap
//! is inside the plane, a loop LLVM vectorises. Every output is still the
//! sum of its taps from -5 to 5 (those inside the plane), starting at zero,
//! exactly as the reference adds them; every other sum is formed by the
//! reference's own iterator sums in the reference's order.
//!
//! The MSE: the reference sums it with a rayon parallel sum, whose
//! association depends on how the work was split (so its last bits may
//! differ between runs); here it is row sums in order, the same on any
//! number of threads.

use rayon::prelude::*;

use super::splat_loss::{ssim_terms, ssim_weights, LossOutput, SSIM_RADIUS};

type Weights = [f64; SSIM_RADIUS + 1];

/// `G * src` for a `w x h` plane, the reference's `blur`, into a new plane.
fn blur(src: &[f64], w: usize, h: usize, g: &Weights) -> Vec<f64> {
    let r = SSIM_RADIUS as isize;
    let (wi, hi) = (w as isize, h as isize);
    let mut rows = vec![0.0f64; w * h];
    for (line, out) in src.chunks_exact(w).zip(rows.chunks_exact_mut(w)) {
        for k in -r..=r {
            let gk = g[k.unsigned_abs()];
            // x + k inside [0, w).
            let (lo, hi) = ((-k).max(0), (wi - k).min(wi));
            if lo >= hi {
                continue;
            }
            let (lo, hi) = (lo as usize, hi as usize);
            let shifted = &line[(lo as isize + k) as usize..(hi as isize + k) as usize];
            for (o, &v) in out[lo..hi].iter_mut().zip(shifted) {
                *o += gk * v;
            }
        }
    }
    let mut out = vec![0.0f64; w * h];
    for (y, o) in out.chunks_exact_mut(w).enumerate() {
        for k in -r..=r {
            let yy = y as isize + k;
            if yy < 0 || yy >= hi {
                continue;
            }
            let gk = g[k.unsigned_abs()];
            let line = &rows[yy as usize * w..(yy as usize + 1) * w];
            for (o, &v) in o.iter_mut().zip(line) {
                *o += gk * v;
            }
        }
    }
    out
}

/// Channel `c` of an interleaved image as f64, through `f`.
fn plane(image: &[f32], c: usize, f: impl Fn(f64) -> f64) -> Vec<f64> {
    image
        .iter()
        .skip(c)
        .step_by(3)
        .map(|&x| f(x as f64))
        .collect()
}

/// [`super::splat_loss::loss_reference`] on every core (inputs as it takes
/// them: lengths `3 w h`, finite pixels, `w, h >= 1`).
pub fn loss_cpu(
    render: &[f32],
    target: &[f32],
    width: u32,
    height: u32,
    lambda: f32,
) -> LossOutput {
    let (w, h) = (width as usize, height as usize);
    let n = 3 * w * h;
    let lambda = lambda as f64;
    let g = ssim_weights();
    // The five blurred maps of each channel: job 5 c + m.
    let maps: Vec<Vec<f64>> = (0..15)
        .into_par_iter()
        .map(|job| {
            let c = job / 5;
            let src = match job % 5 {
                0 => plane(render, c, |x| x),
                1 => plane(target, c, |x| x),
                2 => plane(render, c, |x| x * x),
                3 => plane(target, c, |x| x * x),
                _ => {
                    let t = plane(target, c, |x| x);
                    let mut rt = plane(render, c, |x| x);
                    for (a, b) in rt.iter_mut().zip(&t) {
                        *a *= b;
                    }
                    rt
                }
            };
            blur(&src, w, h, &g)
        })
        .collect();
    // Per channel: the SSIM map's sum (rows in order, as the reference)
    // and the three partial maps.
    let per_channel: Vec<(f64, [Vec<f64>; 3])> = (0..3)
        .into_par_iter()
        .map(|c| {
            let m = &maps[5 * c..5 * c + 5];
            let mut s = vec![0.0f64; w * h];
            let mut d = [vec![0.0f64; w * h], vec![0.0; w * h], vec![0.0; w * h]];
            for i in 0..w * h {
                let (si, di) = ssim_terms(m[0][i], m[1][i], m[2][i], m[3][i], m[4][i]);
                s[i] = si;
                for k in 0..3 {
                    d[k][i] = di[k];
                }
            }
            let row_sums: Vec<f64> = s.chunks_exact(w).map(|row| row.iter().sum()).collect();
            (row_sums.iter().sum(), d)
        })
        .collect();
    drop(maps);
    // The partials blurred: job 3 c + k.
    let blurred: Vec<Vec<f64>> = (0..9)
        .into_par_iter()
        .map(|job| blur(&per_channel[job / 3].1[job % 3], w, h, &g))
        .collect();
    // dSSIM/dr per channel.
    let d_ssim: Vec<Vec<f64>> = (0..3)
        .into_par_iter()
        .map(|c| {
            let (r, t) = (plane(render, c, |x| x), plane(target, c, |x| x));
            let (b_mu, b_rr, b_rt) = (&blurred[3 * c], &blurred[3 * c + 1], &blurred[3 * c + 2]);
            (0..w * h)
                .map(|i| b_mu[i] + 2.0 * r[i] * b_rr[i] + t[i] * b_rt[i])
                .collect()
        })
        .collect();
    let ssim = per_channel.iter().map(|(s, _)| s).sum::<f64>() / n as f64;
    // L1 and the MSE per row, then the rows in order.
    let rows: Vec<(f64, f64)> = render
        .par_chunks(3 * w)
        .zip(target.par_chunks(3 * w))
        .map(|(a, b)| {
            let l1: f64 = a
                .iter()
                .zip(b)
                .map(|(&x, &y)| (x as f64 - y as f64).abs())
                .sum();
            let se: f64 = a
                .iter()
                .zip(b)
                .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
                .sum();
            (l1, se)
        })
        .collect();
    let l1 = rows.iter().map(|(l, _)| l).sum::<f64>() / n as f64;
    let mse = rows.iter().map(|(_, s)| s).sum::<f64>() / n as f64;
    let inv_n = 1.0 / n as f64;
    let v_render = (0..n)
        .into_par_iter()
        .with_min_len(1 << 12)
        .map(|e| {
            let (r, t) = (render[e] as f64, target[e] as f64);
            let sign = if r > t {
                1.0
            } else if r < t {
                -1.0
            } else {
                0.0
            };
            let d = d_ssim[e % 3][e / 3];
            (((1.0 - lambda) * sign - lambda * d) * inv_n) as f32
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
