//! The ORB extractor SfM uses: a scale pyramid (`orb_pyramid`), FAST-9 +
//! Harris + 3x3 NMS on every level (`orb_fast`), a per-level budget spread
//! over a grid of cells, and intensity-centroid orientation + rotated BRIEF
//! (`orb_describe`) on each keypoint's own level.
//!
//! Coordinates are level-0 pixel-index coordinates: an integer is a pixel
//! centre, as for [`crate::geometry::cubemap::FaceIntrinsics::ray`]. A level
//! with sides (w_l, h_l) maps its pixel (x, y) to level 0 by
//! x0 = (x + 0.5) s_x - 0.5, y0 = (y + 0.5) s_y - 0.5 with s_x = w_0 / w_l and
//! s_y = h_0 / h_l: the exact geometry of the area resampler, which shrinks
//! every level from level 0 by scale_factor^l.
//!
//! The CPU path (`Compute::Cpu`) and the GPU path run the same steps; the
//! pyramid is bit-identical on both and FAST is an integer test, so they
//! find the same keypoints (Harris scores agree to f32 rounding, which could
//! only reorder two corners whose scores tie to within it).

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::gpu::{Compute, GpuContext, TrackedBuffer};
use crate::io::image::{unpack, PackedImage};
use crate::kernels::orb_describe::{self, describe, Described, Descriptor};
use crate::kernels::orb_fast::{self, detect, Corner, BORDER};
use crate::kernels::orb_pyramid::{self, GrayImage};
use crate::kernels::orb_select::{self, LevelPlan, Survivors};

/// Extractor settings.
///
/// The defaults suit cube faces of 512 to 1920 px: 8 levels of 1.2 span a
/// 3.6x scale range (a 1920 face's top level is 536 px, a 512 face's 143 px,
/// both still wide enough for the 31 px ORB patch); 2,000 features on an
/// 8 x 8 grid give every cell of a 1920 face about 30 and keep a 512 face's
/// cells filled with what FAST finds; the FAST threshold of 20 grey levels
/// is the one the keyframe stage uses; keypoints keep 16 px from each
/// level's border, so the radius-15 orientation disc lies inside the image.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct OrbParams {
    /// Pyramid levels, level 0 included (1 = no pyramid).
    pub levels: u32,
    /// Scale between consecutive levels (> 1).
    pub scale_factor: f32,
    /// FAST-9 intensity threshold.
    pub fast_threshold: u8,
    /// At most this many keypoints in all, shared out in proportion to level area.
    pub max_features: usize,
    /// Cells per side of the grid each level's budget is spread over (1 to 32).
    pub grid: u32,
    /// Keypoints closer than this many level pixels to a level's border are dropped.
    pub edge: u32,
}

impl Default for OrbParams {
    fn default() -> Self {
        OrbParams {
            levels: 8,
            scale_factor: 1.2,
            fast_threshold: 20,
            max_features: 2000,
            grid: 8,
            edge: 16,
        }
    }
}

impl OrbParams {
    fn validate(&self) -> Result<()> {
        if !(1..=32).contains(&self.levels) {
            return Err(Error::InvalidArgument(format!(
                "ORB levels must be 1 to 32, got {}",
                self.levels
            )));
        }
        if self.levels > 1 && !(self.scale_factor.is_finite() && self.scale_factor > 1.0) {
            return Err(Error::InvalidArgument(format!(
                "the ORB scale factor must be finite and greater than 1, got {}",
                self.scale_factor
            )));
        }
        if !(1..=orb_select::MAX_GRID).contains(&self.grid) {
            return Err(Error::InvalidArgument(format!(
                "the ORB grid needs 1 to {} cells per side, got {}",
                orb_select::MAX_GRID,
                self.grid
            )));
        }
        Ok(())
    }
}

/// One keypoint: level-0 pixel-index position, pyramid level, Harris score
/// (on its level) and orientation (cos, sin) of the intensity centroid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    pub level: u8,
    pub score: f32,
    pub cos: f32,
    pub sin: f32,
}

/// Keypoints and their descriptors, index for index; strongest first
/// (score, then level, y, x).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Features {
    pub keypoints: Vec<Keypoint>,
    pub descriptors: Vec<Descriptor>,
}

impl Features {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }
}

/// Full-resolution grey levels: Rec. 601 luma (0.299 R + 0.587 G + 0.114 B),
/// rounded, in integers.
pub fn gray(img: &PackedImage) -> Vec<u8> {
    img.pixels
        .iter()
        .map(|&p| {
            let c = unpack(p);
            ((299 * c[0] as u32 + 587 * c[1] as u32 + 114 * c[2] as u32 + 500) / 1000) as u8
        })
        .collect()
}

/// Level sizes (level 0 first) and the scales they were shrunk by, stopping
/// before the first level too small to hold a keypoint.
fn level_plan(width: u32, height: u32, params: &OrbParams) -> Result<Vec<((u32, u32), f32)>> {
    let margin = params.edge.max(BORDER as u32);
    let usable = |(w, h): (u32, u32)| w > 2 * margin && h > 2 * margin;
    let mut plan = vec![((width, height), 1.0f32)];
    for l in 1..params.levels {
        let s = params.scale_factor.powi(l as i32);
        let size = orb_pyramid::level_size(width, height, s)?;
        if !usable(size) {
            break;
        }
        plan.push((size, s));
    }
    Ok(plan)
}

/// ORB features of a `width` x `height` grey image, on whichever device
/// `compute` holds (pyramid, detection and description all follow it).
pub fn extract(
    compute: &Compute,
    gray: &[u8],
    width: u32,
    height: u32,
    params: &OrbParams,
) -> Result<Features> {
    params.validate()?;
    if gray.len() as u64 != width as u64 * height as u64 {
        return Err(Error::InvalidArgument(format!(
            "{} pixels for a {width}x{height} grey image",
            gray.len()
        )));
    }
    if width > orb_pyramid::MAX_SIDE || height > orb_pyramid::MAX_SIDE {
        return Err(Error::InvalidArgument(format!(
            "a {width}x{height} image is too large for ORB (at most {} per side)",
            orb_pyramid::MAX_SIDE
        )));
    }
    let margin = params.edge.max(BORDER as u32);
    if params.max_features == 0 || width <= 2 * margin || height <= 2 * margin {
        return Ok(Features::default());
    }
    let plan = level_plan(width, height, params)?;
    let sizes: Vec<(u32, u32)> = plan.iter().map(|&(size, _)| size).collect();

    // Budgets in proportion to level area; the rounding remainder goes to level 0.
    let areas: Vec<f64> = plan
        .iter()
        .map(|&((w, h), _)| w as f64 * h as f64)
        .collect();
    let total: f64 = areas.iter().sum();
    let mut budgets: Vec<usize> = areas
        .iter()
        .map(|a| (params.max_features as f64 * a / total).floor() as usize)
        .collect();
    budgets[0] += params.max_features - budgets.iter().sum::<usize>();

    let mut levels: Box<dyn LevelSource> = match compute {
        Compute::Cpu => Box::new(CpuLevels::new(gray, width, height, &plan)?),
        Compute::Gpu(ctx) => Box::new(GpuImages::pyramid(ctx, gray, width, height, &sizes)?),
    };
    let selected = levels.select_and_describe(
        params.fast_threshold,
        &sizes,
        &budgets,
        params.grid,
        params.edge,
    )?;

    let mut all: Vec<(Keypoint, u32, u32, Descriptor)> = Vec::new();
    for (level, (kept, (descriptors, angles))) in selected.iter().enumerate() {
        let (w, h) = sizes[level];
        let sx = width as f64 / w as f64;
        let sy = height as f64 / h as f64;
        for ((c, &d), &(cos, sin)) in kept.iter().zip(descriptors).zip(angles) {
            let kp = Keypoint {
                x: ((c.x as f64 + 0.5) * sx - 0.5) as f32,
                y: ((c.y as f64 + 0.5) * sy - 0.5) as f32,
                level: level as u8,
                score: c.score,
                cos,
                sin,
            };
            all.push((kp, c.x, c.y, d));
        }
    }
    all.sort_by(|a, b| {
        b.0.score
            .total_cmp(&a.0.score)
            .then((a.0.level, a.2, a.1).cmp(&(b.0.level, b.2, b.1)))
    });
    all.truncate(params.max_features);
    Ok(Features {
        keypoints: all.iter().map(|a| a.0).collect(),
        descriptors: all.into_iter().map(|a| a.3).collect(),
    })
}

/// The pyramid levels of one image, wherever they live: detection on every
/// level, then description of the chosen corners on their own level.
pub(crate) trait LevelSource {
    /// Corners after NMS, per level, in row-major order.
    fn detect(&mut self, threshold: u8) -> Result<Vec<Vec<Corner>>>;
    /// Descriptors and angles of `positions[l]` on level l.
    fn describe(&mut self, positions: &[Vec<(u32, u32)>]) -> Result<Vec<Described>>;
    /// Detection, selection ([`orb_select`]: the border, the budget spread
    /// over the grid) and description of the kept corners, per level: the
    /// kept corners in selection order and their descriptions.
    fn select_and_describe(
        &mut self,
        threshold: u8,
        sizes: &[(u32, u32)],
        budgets: &[usize],
        grid: u32,
        edge: u32,
    ) -> Result<Vec<(Vec<Corner>, Described)>> {
        select_on_host(self, threshold, sizes, budgets, grid, edge)
    }
}

/// Detection, then the selection on the host over the survivors read back,
/// then description: the CPU path, and the GPU path where the survivors do
/// not fit one binding.
fn select_on_host<S: LevelSource + ?Sized>(
    source: &mut S,
    threshold: u8,
    sizes: &[(u32, u32)],
    budgets: &[usize],
    grid: u32,
    edge: u32,
) -> Result<Vec<(Vec<Corner>, Described)>> {
    let kept: Vec<Vec<Corner>> = source
        .detect(threshold)?
        .iter()
        .zip(sizes)
        .zip(budgets)
        .map(|((corners, &(w, h)), &budget)| {
            orb_select::select_reference(corners, w, h, grid, budget, edge)
        })
        .collect();
    let positions: Vec<Vec<(u32, u32)>> = kept
        .iter()
        .map(|k| k.iter().map(|c| (c.x, c.y)).collect())
        .collect();
    let described = source.describe(&positions)?;
    Ok(kept.into_iter().zip(described).collect())
}

/// The CPU path: levels as host images, and the kernels' CPU fast paths
/// (each bit-identical to its reference).
struct CpuLevels {
    images: Vec<GrayImage>,
}

impl CpuLevels {
    fn new(gray: &[u8], width: u32, height: u32, plan: &[((u32, u32), f32)]) -> Result<Self> {
        let scales: Vec<f32> = plan[1..].iter().map(|&(_, s)| s).collect();
        let mut images = vec![GrayImage {
            width,
            height,
            pixels: gray.to_vec(),
        }];
        images.extend(orb_pyramid::pyramid(
            &Compute::Cpu,
            gray,
            width,
            height,
            &scales,
        )?);
        Ok(CpuLevels { images })
    }
}

impl LevelSource for CpuLevels {
    // Levels in parallel as well as within each: the small levels have too
    // few rows (or keypoints) to keep every thread busy on their own.
    fn detect(&mut self, threshold: u8) -> Result<Vec<Vec<Corner>>> {
        self.images
            .par_iter()
            .map(|img| detect(&Compute::Cpu, &img.pixels, img.width, img.height, threshold))
            .collect()
    }

    fn describe(&mut self, positions: &[Vec<(u32, u32)>]) -> Result<Vec<Described>> {
        self.images
            .par_iter()
            .zip(positions)
            .map(|(img, p)| describe(&Compute::Cpu, &img.pixels, img.width, img.height, p))
            .collect()
    }
}

/// The GPU path: grey images on the device (packed four pixels a word).
/// A pyramid is detected, selected (`orb_select`) and described in one
/// batch with one wait, and only the kept corners and their descriptors
/// come back. Separate images (the keyframe stage's, which keeps its own
/// strongest-N rule) are detected and described with a selection on the
/// host between: three waits (survivor counts, survivors, descriptors).
pub(crate) struct GpuImages<'a> {
    ctx: &'a GpuContext,
    sizes: Vec<(u32, u32)>,
    images: Vec<TrackedBuffer>,
}

impl<'a> GpuImages<'a> {
    /// Separate images (the keyframe stage's frames), each uploaded once.
    pub(crate) fn upload(ctx: &'a GpuContext, images: &[(&[u8], u32, u32)]) -> Result<Self> {
        let mut sizes = Vec::with_capacity(images.len());
        let mut buffers = Vec::with_capacity(images.len());
        for &(gray, w, h) in images {
            if gray.len() as u64 != w as u64 * h as u64 {
                return Err(Error::InvalidArgument(format!(
                    "{} pixels for a {w}x{h} grey image",
                    gray.len()
                )));
            }
            ctx.check_binding(&format!("a {w}x{h} grey image"), gray.len() as u64)?;
            buffers.push(ctx.upload_bytes("orb gray", gray)?);
            sizes.push((w, h));
        }
        Ok(GpuImages {
            ctx,
            sizes,
            images: buffers,
        })
    }

    /// One image and its pyramid levels (`sizes[0]` is the image itself).
    fn pyramid(
        ctx: &'a GpuContext,
        gray: &[u8],
        width: u32,
        height: u32,
        sizes: &[(u32, u32)],
    ) -> Result<Self> {
        ctx.check_binding(&format!("a {width}x{height} grey image"), gray.len() as u64)?;
        let level0 = ctx.upload_bytes("orb gray", gray)?;
        let mut batch = ctx.batch("orb pyramid");
        let levels = orb_pyramid::record(&mut batch, &level0, width, height, &sizes[1..])?;
        batch.submit()?;
        let mut images = vec![level0];
        images.extend(levels);
        Ok(GpuImages {
            ctx,
            sizes: sizes.to_vec(),
            images,
        })
    }
}

impl LevelSource for GpuImages<'_> {
    fn select_and_describe(
        &mut self,
        threshold: u8,
        sizes: &[(u32, u32)],
        budgets: &[usize],
        grid: u32,
        edge: u32,
    ) -> Result<Vec<(Vec<Corner>, Described)>> {
        let ctx = self.ctx;
        // Every level's survivors in a slice of two shared arrays, each
        // slice as long as its level (the most NMS can keep), so the
        // compactions write them where the selection reads them.
        let mut slices = Vec::with_capacity(self.sizes.len());
        let mut total = 0u64;
        for &(w, h) in &self.sizes {
            slices.push((total, w as u64 * h as u64));
            total += w as u64 * h as u64;
        }
        let fits = total * 4 <= ctx.binding_cap_bytes() && total < u32::MAX as u64;
        if !fits || sizes != self.sizes.as_slice() || budgets.len() != sizes.len() {
            return select_on_host(self, threshold, sizes, budgets, grid, edge);
        }
        let levels = self.sizes.len() as u64;
        let mut batch = ctx.batch("orb detect, select, describe");
        let indices = batch.scratch("orb survivor indices", (total * 4).max(4))?;
        let scores = batch.scratch("orb survivor scores", (total * 4).max(4))?;
        let counts = batch.scratch("orb survivor counts", levels * 4)?;
        batch.clear(&counts, levels * 4);
        for (l, (img, &(w, h))) in self.images.iter().zip(&self.sizes).enumerate() {
            if (w as u64) * (h as u64) == 0 {
                continue;
            }
            let count = orb_fast::record_detect_into(
                &mut batch,
                img,
                w,
                h,
                threshold,
                &indices,
                &scores,
                slices[l].0,
            )?;
            batch.copy(&count, 0, &counts, 4 * l as u64, 4);
        }
        let plans: Vec<LevelPlan> = self
            .sizes
            .iter()
            .zip(budgets)
            // No level keeps more corners than it has pixels, so a huge
            // budget costs no output slots beyond that.
            .map(|(&(width, height), &b)| LevelPlan {
                width,
                height,
                budget: (b as u64).min(width as u64 * height as u64) as u32,
            })
            .collect();
        let survivors = Survivors {
            indices: &indices,
            scores: &scores,
            counts: &counts,
            slices: &slices,
        };
        let selected = orb_select::record(&mut batch, &plans, &survivors, grid, edge)?;
        // Every slot of a level is described (the unused ones hold (0, 0),
        // which the clamped sampling reads safely), so no count comes back
        // before description; the host keeps the first `count`.
        let mut described = Vec::with_capacity(plans.len());
        for (l, (img, p)) in self.images.iter().zip(&plans).enumerate() {
            let n = p.budget as u64;
            if n == 0 {
                described.push(None);
                continue;
            }
            let kps = batch.scratch("orb keypoints", n * 8)?;
            batch.copy(&selected.positions, selected.offsets[l] * 8, &kps, 0, n * 8);
            let (descs, angles) =
                orb_describe::record(&mut batch, img, p.width, p.height, &kps, n)?;
            described.push(Some((
                batch.read_words(&descs, 0, n * 8),
                batch.read_words(&angles, 0, n * 2),
            )));
        }
        let slots = orb_select::read_selected(&mut batch, &selected);
        let back = batch.finish()?;
        let kept = orb_select::corners_of(&back, &slots, &selected);
        Ok(kept
            .into_iter()
            .zip(described)
            .map(|(corners, d)| {
                let Some((d, a)) = d else {
                    return (corners, (Vec::new(), Vec::new()));
                };
                let n = corners.len();
                let descriptors = back
                    .words(d)
                    .chunks(8)
                    .take(n)
                    .map(|c| std::array::from_fn(|i| c[i]))
                    .collect();
                let angles = back
                    .floats(a)
                    .chunks(2)
                    .take(n)
                    .map(|c| (c[0], c[1]))
                    .collect();
                (corners, (descriptors, angles))
            })
            .collect())
    }

    fn detect(&mut self, threshold: u8) -> Result<Vec<Vec<Corner>>> {
        let mut batch = self.ctx.batch("orb detect");
        let mut found = Vec::with_capacity(self.images.len());
        for (img, &(w, h)) in self.images.iter().zip(&self.sizes) {
            if (w as u64) * (h as u64) == 0 {
                found.push(None);
                continue;
            }
            let (indices, scores, count) =
                orb_fast::record_detect(&mut batch, img, w, h, threshold)?;
            let slot = batch.read_words(&count, 0, 1);
            found.push(Some((indices, scores, count, slot)));
        }
        let back = batch.finish()?;
        let mut batch = self.ctx.batch("orb survivors");
        let mut reads = Vec::with_capacity(found.len());
        for f in &found {
            reads.push(f.as_ref().map(|(indices, scores, _count, slot)| {
                let n = back.words(*slot)[0] as u64;
                (
                    indices.read_prefix(&mut batch, n),
                    scores.read_prefix(&mut batch, n),
                )
            }));
        }
        let back = batch.finish()?;
        Ok(reads
            .iter()
            .zip(&self.sizes)
            .map(|(r, &(w, _))| {
                let Some((i, s)) = r else { return Vec::new() };
                i.words(&back)
                    .into_iter()
                    .zip(s.words(&back))
                    .map(|(i, s)| Corner {
                        x: i % w,
                        y: i / w,
                        score: f32::from_bits(s),
                    })
                    .collect()
            })
            .collect())
    }

    fn describe(&mut self, positions: &[Vec<(u32, u32)>]) -> Result<Vec<Described>> {
        let mut batch = self.ctx.batch("orb describe");
        let mut reads = Vec::with_capacity(positions.len());
        let mut keep = Vec::new();
        for ((img, &(w, h)), p) in self.images.iter().zip(&self.sizes).zip(positions) {
            if p.is_empty() {
                reads.push(None);
                continue;
            }
            let n = p.len() as u64;
            let kps = orb_describe::upload_keypoints(self.ctx, p)?;
            let (descs, angles) = orb_describe::record(&mut batch, img, w, h, &kps, n)?;
            reads.push(Some((
                batch.read_words(&descs, 0, n * 8),
                batch.read_words(&angles, 0, n * 2),
            )));
            keep.push((kps, descs, angles));
        }
        let back = batch.finish()?;
        Ok(reads
            .into_iter()
            .map(|r| match r {
                None => (Vec::new(), Vec::new()),
                Some((d, a)) => (
                    back.words(d)
                        .chunks(8)
                        .map(|c| std::array::from_fn(|i| c[i]))
                        .collect(),
                    back.floats(a).chunks(2).map(|c| (c[0], c[1])).collect(),
                ),
            })
            .collect())
    }
}
