//! Held-out evaluation: render each test view with the trained model and
//! score it against its image (PSNR, SSIM as the loss defines it: the
//! original 3DGS's `metrics.py` uses the same function, and LPIPS-AlexNet
//! when its weights are installed, [`super::lpips`]), per image and as
//! means, with the renders saved beside the ground truth; where a view has
//! ground-truth depth, its expected-depth render against it too
//! ([`super::depth::score_depth`]).

use std::path::Path;

use serde::Serialize;

use crate::error::Result;
use crate::gpu::Compute;
use crate::io::image::{save_png, PackedImage};
use crate::kernels::{splat_project_fwd, splat_raster_fwd};

use super::dataset::View;
use super::depth::{score_depth, DepthScore};
use super::lpips::Lpips;
use super::metrics;
use super::model::Model;

/// One scored view.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ViewScore {
    pub name: String,
    pub psnr: f64,
    pub ssim: f64,
    /// LPIPS (AlexNet) against the image; None without the weights.
    pub lpips: Option<f64>,
    /// The depth render against the view's ground truth, where it has one.
    pub depth: Option<DepthScore>,
}

/// Render `view` with `model` at its full degree.
pub fn render(
    compute: &Compute,
    model: &Model,
    view: &View,
    background: [f32; 3],
) -> Result<Vec<f32>> {
    Ok(render_output(compute, model, view, background)?.image)
}

/// [`render`]'s whole rasterizer output: image, transmittance, depth.
pub fn render_output(
    compute: &Compute,
    model: &Model,
    view: &View,
    background: [f32; 3],
) -> Result<crate::splat::types::RasterOutput> {
    let splats =
        splat_project_fwd::project(compute, &model.gaussians, &view.camera, model.sh_degree)?;
    splat_raster_fwd::rasterize(compute, &splats, &view.camera, background)
}

/// An interleaved RGB [0, 1] image as 8-bit (rounded, clamped).
pub fn to_packed(rgb: &[f32], width: u32, height: u32) -> PackedImage {
    PackedImage::from_fn(width, height, |x, y| {
        let o = 3 * (y * width + x) as usize;
        let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        [q(rgb[o]), q(rgb[o + 1]), q(rgb[o + 2]), 255]
    })
}

/// Score every view of `views`; with `save`, `save/NAME` (render) and
/// `save/gt/NAME` (its image) as PNG, names with their extension replaced;
/// with `lpips`, each view's LPIPS too.
pub fn evaluate(
    compute: &Compute,
    model: &Model,
    views: &[&View],
    background: [f32; 3],
    save: Option<&Path>,
    lpips: Option<&Lpips>,
) -> Result<Vec<ViewScore>> {
    let mut scores = Vec::with_capacity(views.len());
    let bar = crate::progress::bar(views.len() as u64, "eval");
    for view in views {
        let out = render_output(compute, model, view, background)?;
        let depth = view
            .truth_depth
            .as_ref()
            .map(|truth| score_depth(&out.depth, &out.final_transmittance, truth));
        let img = out.image;
        let (w, h) = (view.camera.width, view.camera.height);
        if let Some(dir) = save {
            let file = Path::new(&view.name).with_extension("png");
            for sub in [dir.join(&file), dir.join("gt").join(&file)] {
                if let Some(parent) = sub.parent() {
                    std::fs::create_dir_all(parent).map_err(|e| crate::Error::io(parent, e))?;
                }
            }
            save_png(&dir.join(&file), &to_packed(&img, w, h))?;
            save_png(&dir.join("gt").join(&file), &to_packed(&view.image, w, h))?;
        }
        scores.push(ViewScore {
            name: view.name.clone(),
            psnr: metrics::psnr(&img, &view.image),
            ssim: metrics::ssim(&img, &view.image, w, h),
            // LPIPS-AlexNet has no pixel left in its last layers below
            // MIN_SIDE: such a view goes unscored, the stage says so.
            lpips: lpips
                .filter(|_| w.min(h) >= super::lpips::MIN_SIDE)
                .map(|l| l.distance(&img, &view.image, w, h))
                .transpose()?,
            depth,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(scores)
}

/// (mean PSNR, mean SSIM), averaged per image as the original's
/// `metrics.py`. A view rendered exactly (infinite PSNR) counts as 100 dB,
/// so one such view leaves the mean finite and still ranks it highest.
pub fn means(scores: &[ViewScore]) -> (f64, f64) {
    let n = scores.len().max(1) as f64;
    (
        scores.iter().map(|s| s.psnr.min(100.0)).sum::<f64>() / n,
        scores.iter().map(|s| s.ssim).sum::<f64>() / n,
    )
}

/// Mean LPIPS per image, when every view has one.
pub fn mean_lpips(scores: &[ViewScore]) -> Option<f64> {
    let all: Option<Vec<f64>> = scores.iter().map(|s| s.lpips).collect();
    all.filter(|v| !v.is_empty())
        .map(|v| v.iter().sum::<f64>() / v.len() as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn score(lpips: Option<f64>) -> ViewScore {
        ViewScore {
            name: "v".into(),
            psnr: 20.0,
            ssim: 0.5,
            lpips,
            depth: None,
        }
    }

    #[test]
    fn mean_lpips_needs_every_view() {
        assert_eq!(
            mean_lpips(&[score(Some(0.25)), score(Some(0.5))]),
            Some(0.375)
        );
        assert_eq!(mean_lpips(&[score(Some(0.25)), score(None)]), None);
        assert_eq!(mean_lpips(&[]), None);
    }
}
