//! The trainer's device-memory planner: how many bytes training `n`
//! Gaussians takes on a GPU, read off the buffer layout of
//! [`super::train`], and the largest model a budget holds.
//!
//! The bytes of a training step, by what they scale with:
//!
//! - **per Gaussian, resident** (exact sizes, unpooled:
//!   `GpuContext::resident_buffer`): parameters, gradients and both Adam
//!   moments (4 × 236 bytes at SH degree 3, fp32), the projected splats and
//!   their gradients (48 + 40), the densification statistics (12):
//!   1,044 bytes;
//! - **per Gaussian, per step** (pooled scratch, rounded up to the pool's
//!   size classes): the depth sort's keys, values and their alternates,
//!   the tile counts and their scan (24 bytes), and the sort histograms;
//! - **per intersection** (pooled): tile keys, values and Gaussian index,
//!   the tile sort's alternates (20 bytes) and the backward's gradient
//!   slots (40): 60 bytes. Intersections are not known before training:
//!   the planner counts them for the initial model over (a sample of) the
//!   training views and assumes the count per Gaussian stays that of the
//!   worst view as densification grows the model;
//! - **per pixel** of the largest view (pooled): the render, transmittance,
//!   depth render and last contributor (24 bytes), the target and dL/dimage
//!   (24), the loss's eight SSIM maps (96): 144 bytes, and with LiDAR depth
//!   supervision the depth target and dL/d(depth, T) (12) more; excluded
//!   from the per-Gaussian figure;
//! - **the model's readback** (a checkpoint, the end): the staging buffer
//!   it goes through, 236 bytes a Gaussian up to the 64 MiB a round holds;
//!   it stays allocated beside the step's buffers;
//! - **fixed**: uniform chunks.
//!
//! Densification does not raise the peak above a step's: the trainer drops
//! the step's buffers first and the gather replaces one parameter group at
//! a time (`kernels::splat_densify::apply`). So the peak is the step's at
//! the largest model, and a budget caps that size
//! ([`DensifyParams::max_gaussians`](super::densify::DensifyParams)).
//!
//! The estimate is a model of what omnisplat asks the device for (what the
//! stage's `peak_device_bytes` counts), not of the driver's own overhead;
//! `tests/splat_train.rs` checks it against the measured peak.

use serde::Serialize;

use crate::error::{Error, Result};
use crate::gpu::{size_class, STAGING_MAX};
use crate::kernels::{radix_sort, splat_intersect_cpu, splat_project_fwd, splat_raster_bwd};

use super::dataset::View;
use super::device::BYTES_PER_GAUSSIAN;
use super::types::{Camera, Gaussians, TILE};

/// Resident bytes per Gaussian: parameters, gradients, two moments,
/// splats (48), splat gradients (40), densification statistics (12).
pub const RESIDENT_BYTES_PER_GAUSSIAN: u64 = 4 * BYTES_PER_GAUSSIAN + 48 + 40 + 12;
/// Per-step scratch words per Gaussian: depth keys, values, their two
/// alternates, tile counts, their scan.
const STEP_WORDS_PER_GAUSSIAN: u64 = 6;
/// Pooled words per intersection: tile keys, values, Gaussian index, two
/// alternates.
const WORDS_PER_INTERSECTION: u64 = 5;
/// Pixel bytes: render 12, transmittance 4, depth 4, last contributor 4,
/// target 12, dL/dimage 12, and the loss's eight maps of 12.
const BYTES_PER_PIXEL: u64 = 24 + 24 + 8 * 12;
/// With a depth loss: the depth target 4, dL/d(depth, T) 8.
const DEPTH_BYTES_PER_PIXEL: u64 = 12;
/// Two uniform chunks (a step's two batches).
const FIXED_BYTES: u64 = 2 * (64 << 10);

/// What a training run's memory depends on besides the model size.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Footprint {
    /// The largest training view.
    pub width: u32,
    pub height: u32,
    /// Tile intersections per Gaussian of the worst view counted.
    pub intersections_per_gaussian: f64,
    /// Whether the views carry LiDAR depth targets (the depth loss's
    /// per-pixel buffers).
    pub depth_supervised: bool,
}

/// Predicted device bytes of training `gaussians`, by part.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MemoryEstimate {
    pub gaussians: u64,
    /// Parameters, gradients, moments, splats, statistics.
    pub resident_bytes: u64,
    /// The depth sort, tile counts and scans.
    pub sort_bytes: u64,
    pub intersections: u64,
    /// Bins, tile sort and gradient slots of those intersections.
    pub intersection_bytes: u64,
    /// Images and the loss's maps.
    pub image_bytes: u64,
    /// The staging buffer the model is read back through.
    pub readback_bytes: u64,
    pub fixed_bytes: u64,
    pub total_bytes: u64,
}

impl MemoryEstimate {
    /// Bytes per Gaussian of everything but the images and the fixed part.
    pub fn per_gaussian(&self) -> f64 {
        (self.resident_bytes + self.sort_bytes + self.intersection_bytes) as f64
            / self.gaussians.max(1) as f64
    }
}

/// Words of one pooled array, at its size class.
fn pooled_words(words: u64) -> u64 {
    size_class((4 * words).max(4))
}

impl Footprint {
    /// Measure the views and count the initial model's intersections over
    /// up to `sample` of the training views (evenly spaced), on the CPU.
    pub fn measure(views: &[&View], init: &Gaussians, sample: usize) -> Result<Footprint> {
        if views.is_empty() {
            return Err(Error::InvalidArgument(
                "memory plan: no training views".into(),
            ));
        }
        let (width, height) = views
            .iter()
            .map(|v| (v.camera.width, v.camera.height))
            .max_by_key(|&(w, h)| w as u64 * h as u64)
            .expect("not empty");
        let step = views.len().div_ceil(sample.max(1));
        let mut worst = 0usize;
        for v in views.iter().step_by(step.max(1)) {
            worst = worst.max(count_intersections(init, &v.camera));
        }
        Ok(Footprint {
            width,
            height,
            intersections_per_gaussian: worst as f64 / init.len().max(1) as f64,
            depth_supervised: views.iter().any(|v| v.depth.is_some()),
        })
    }

    /// The bytes of a training step with `gaussians`.
    pub fn estimate(&self, gaussians: u64) -> MemoryEstimate {
        let n = gaussians;
        let resident = RESIDENT_BYTES_PER_GAUSSIAN * n;
        let tiles = self.width.div_ceil(TILE) as u64 * self.height.div_ceil(TILE) as u64;
        let sort_hist = |len: u64| 2 * pooled_words(radix_sort::histogram_words(len));
        let sort = STEP_WORDS_PER_GAUSSIAN * pooled_words(n) + sort_hist(n) + scan_bytes(n);
        let m = (self.intersections_per_gaussian * n as f64).ceil() as u64;
        let intersection = WORDS_PER_INTERSECTION * pooled_words(m)
            + size_class((splat_raster_bwd::SLOT * 4 * m).max(4))
            + sort_hist(m)
            + size_class(8 * tiles);
        let pixels = self.width as u64 * self.height as u64;
        let per_pixel = BYTES_PER_PIXEL + self.depth_supervised as u64 * DEPTH_BYTES_PER_PIXEL;
        let image = per_pixel * pixels;
        let readback = size_class((BYTES_PER_GAUSSIAN * n).max(4)).min(STAGING_MAX);
        MemoryEstimate {
            gaussians: n,
            resident_bytes: resident,
            sort_bytes: sort,
            intersections: m,
            intersection_bytes: intersection,
            image_bytes: image,
            readback_bytes: readback,
            fixed_bytes: FIXED_BYTES,
            total_bytes: resident + sort + intersection + image + readback + FIXED_BYTES,
        }
    }

    /// The most Gaussians whose estimate fits `budget` bytes (0 when not
    /// even one does). The estimate grows with `n`, so a bisection finds it.
    pub fn max_gaussians(&self, budget: u64) -> u64 {
        if self.estimate(1).total_bytes > budget {
            return 0;
        }
        let (mut lo, mut hi) = (1u64, 2u64);
        while self.estimate(hi).total_bytes <= budget && hi < u32::MAX as u64 {
            lo = hi;
            hi = (hi * 2).min(u32::MAX as u64);
            if lo == hi {
                return lo;
            }
        }
        while hi - lo > 1 {
            let mid = lo + (hi - lo) / 2;
            if self.estimate(mid).total_bytes <= budget {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        lo
    }
}

/// Bytes of the scratch a scan of `n` words allocates besides its output:
/// block sums per level of the recursion, a total and a placeholder word
/// per level.
fn scan_bytes(n: u64) -> u64 {
    let block = 256 * crate::kernels::prefix_sum::DEFAULT_ITEMS as u64;
    let mut bytes = 2 * size_class(4);
    let mut len = n;
    while len > block {
        len = len.div_ceil(block);
        bytes += pooled_words(len) + 2 * size_class(4);
    }
    bytes
}

/// Tile intersections of `g` seen from `cam` (the binning's count; the
/// colours do not matter, so SH degree 0).
fn count_intersections(g: &Gaussians, cam: &Camera) -> usize {
    let splats = splat_project_fwd::project_reference(g, cam, 0);
    splat_intersect_cpu::bin_cpu(&splats, cam).intersections()
}

/// What a budget allows a training run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MemoryPlan {
    pub budget_bytes: u64,
    pub footprint: Footprint,
    pub init: MemoryEstimate,
    /// The densification cap the budget (and any cap asked for) sets.
    pub max_gaussians: u64,
    /// The estimate at that cap: the most the run should use.
    pub at_cap: MemoryEstimate,
}

/// Plan a run of `init_gaussians` under `budget` bytes, with an optional
/// cap of the caller's own: the cap is the smaller of the two. An init
/// that does not fit is refused with the predicted and available bytes.
pub fn plan(
    footprint: Footprint,
    budget: u64,
    init_gaussians: u64,
    cap: Option<u64>,
) -> Result<MemoryPlan> {
    let init = footprint.estimate(init_gaussians);
    if init.total_bytes > budget {
        return Err(Error::InvalidArgument(format!(
            "device-memory budget {} is too small: training the initial {} Gaussians needs a \
             predicted {} ({} resident, {} sort, {} for {} intersections, {} images at {}x{}); \
             raise --vram-budget or start from fewer points",
            format_bytes(budget),
            init_gaussians,
            format_bytes(init.total_bytes),
            format_bytes(init.resident_bytes),
            format_bytes(init.sort_bytes),
            format_bytes(init.intersection_bytes),
            init.intersections,
            format_bytes(init.image_bytes),
            footprint.width,
            footprint.height,
        )));
    }
    let fits = footprint.max_gaussians(budget);
    let max_gaussians = cap.map_or(fits, |c| c.min(fits)).max(init_gaussians);
    Ok(MemoryPlan {
        budget_bytes: budget,
        footprint,
        init,
        max_gaussians,
        at_cap: footprint.estimate(max_gaussians),
    })
}

/// `12 GiB`, `800 MiB`, `1.5GB`, `4096` (bytes): binary units for `KiB`,
/// `MiB`, `GiB`, `TiB` (and `K`, `M`, `G`, `T`), decimal for `kB`, `MB`,
/// `GB`, `TB`.
pub fn parse_bytes(text: &str) -> Result<u64> {
    let t = text.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let bad = || {
        Error::InvalidArgument(format!(
            "'{text}' is not a size: expected a number and a unit, such as 12GiB, 800MiB or 1.5GB"
        ))
    };
    let value: f64 = num.parse().map_err(|_| bad())?;
    let scale: f64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "k" | "kib" => 1024.0,
        "m" | "mib" => 1024f64.powi(2),
        "g" | "gib" => 1024f64.powi(3),
        "t" | "tib" => 1024f64.powi(4),
        "kb" => 1e3,
        "mb" => 1e6,
        "gb" => 1e9,
        "tb" => 1e12,
        _ => return Err(bad()),
    };
    let bytes = value * scale;
    if !bytes.is_finite() || bytes < 1.0 || bytes > u64::MAX as f64 {
        return Err(bad());
    }
    Ok(bytes.round() as u64)
}

/// `1.50 GiB`-style text.
pub fn format_bytes(b: u64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = b as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < units.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{b} B")
    } else {
        format!("{v:.2} {}", units[u])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fp() -> Footprint {
        Footprint {
            width: 1920,
            height: 1080,
            intersections_per_gaussian: 4.0,
            depth_supervised: false,
        }
    }

    #[test]
    fn sizes_parse_with_units_and_refuse_junk() {
        assert_eq!(parse_bytes("12GiB").unwrap(), 12 << 30);
        assert_eq!(parse_bytes(" 800 MiB ").unwrap(), 800 << 20);
        assert_eq!(parse_bytes("1.5GB").unwrap(), 1_500_000_000);
        assert_eq!(parse_bytes("4096").unwrap(), 4096);
        assert_eq!(parse_bytes("2g").unwrap(), 2 << 30);
        for bad in ["", "GiB", "12 parsecs", "-1GiB", "0", "1e400GB", "1.2.3MB"] {
            let e = parse_bytes(bad).unwrap_err().to_string();
            assert!(e.contains("not a size"), "{bad}: {e}");
        }
    }

    #[test]
    fn estimate_grows_with_the_model_and_counts_each_part() {
        let f = fp();
        let a = f.estimate(100_000);
        let b = f.estimate(1_000_000);
        assert!(b.total_bytes > a.total_bytes);
        assert_eq!(a.resident_bytes, 100_000 * 1044);
        assert_eq!(a.image_bytes, 144 * 1920 * 1080);
        assert_eq!(a.intersections, 400_000);
        // 60 bytes an intersection and 24 a Gaussian, up to the size classes.
        let per_isect = a.intersection_bytes as f64 / 400_000.0;
        assert!((60.0..60.0 * 1.13).contains(&per_isect), "{per_isect}");
        let per_g = a.sort_bytes as f64 / 100_000.0;
        assert!((24.0..24.0 * 1.13 + 1.0).contains(&per_g), "{per_g}");
        assert_eq!(
            a.total_bytes,
            a.resident_bytes
                + a.sort_bytes
                + a.intersection_bytes
                + a.image_bytes
                + a.readback_bytes
                + a.fixed_bytes
        );
        assert_eq!(a.readback_bytes, size_class(236 * 100_000));
        assert_eq!(f.estimate(1_000_000).readback_bytes, STAGING_MAX);
    }

    #[test]
    fn the_cap_is_the_largest_model_that_fits() {
        let f = fp();
        let budget = 12u64 << 30;
        let n = f.max_gaussians(budget);
        assert!(f.estimate(n).total_bytes <= budget);
        assert!(f.estimate(n + 1).total_bytes > budget);
        // About 1.27 KB a Gaussian here (4 intersections each), images aside.
        assert!((8_000_000..11_000_000).contains(&n), "{n}");
        assert_eq!(f.max_gaussians(1000), 0);
    }

    #[test]
    fn a_budget_below_the_init_is_refused_with_both_numbers() {
        let f = fp();
        let need = f.estimate(2_000_000).total_bytes;
        let e = plan(f, need - 1, 2_000_000, None).unwrap_err().to_string();
        assert!(e.contains("too small"), "{e}");
        assert!(e.contains(&format_bytes(need)), "{e}");
        assert!(e.contains(&format_bytes(need - 1)), "{e}");
        let p = plan(f, need, 2_000_000, None).unwrap();
        assert_eq!(p.max_gaussians, 2_000_000);
        let p = plan(f, 8 << 30, 1_000_000, Some(1_500_000)).unwrap();
        assert_eq!(
            p.max_gaussians, 1_500_000,
            "the caller's cap is the smaller"
        );
        assert!(p.at_cap.total_bytes <= 8 << 30);
    }
}
