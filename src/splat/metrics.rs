//! Image metrics for evaluating a trained model against held-out views, on
//! the CPU in f64: PSNR, and SSIM with exactly the definition the training
//! loss uses (one implementation, [`crate::kernels::splat_loss::ssim_reference`],
//! so a reported SSIM and the loss's SSIM cannot drift apart).
//!
//! Images are interleaved RGB `f32` in [0, 1], as everywhere in `splat`.
//! Inputs that cannot be compared (different lengths, an empty image, a
//! size that does not match the pixel count, a non-finite pixel) give NaN
//! rather than a panic: a metric is reported, not acted on, and NaN shows
//! in a report where a made-up number would not.

use crate::kernels::splat_loss;

/// Peak signal-to-noise ratio for a peak of 1: `10 log10(1 / MSE)`, the
/// MSE over every pixel channel (as the original's `utils/image_utils.psnr`,
/// there averaged per image). Identical images have MSE 0 and give
/// `f64::INFINITY`; callers averaging over views should expect it.
pub fn psnr(render: &[f32], target: &[f32]) -> f64 {
    if render.len() != target.len()
        || render.is_empty()
        || render.iter().chain(target).any(|x| !x.is_finite())
    {
        return f64::NAN;
    }
    let sum: f64 = render
        .iter()
        .zip(target)
        .map(|(&r, &t)| {
            let d = r as f64 - t as f64;
            d * d
        })
        .sum();
    let mse = sum / render.len() as f64;
    if mse == 0.0 {
        return f64::INFINITY;
    }
    10.0 * (1.0 / mse).log10()
}

/// Mean SSIM of two `w x h` interleaved RGB images: per channel an 11 x 11
/// Gaussian window of σ 1.5 with zero padding, C1 = 0.01², C2 = 0.03², the
/// mean over pixels and channels (the loss's definition, see
/// [`crate::kernels::splat_loss`]). 1 for identical images.
pub fn ssim(render: &[f32], target: &[f32], w: u32, h: u32) -> f64 {
    let n = 3 * w as u64 * h as u64;
    if n == 0
        || render.len() as u64 != n
        || target.len() as u64 != n
        || render.iter().chain(target).any(|x| !x.is_finite())
    {
        return f64::NAN;
    }
    splat_loss::ssim_reference(render, target, w, h)
}
