//! ORB keypoint selection: the host wrapper of `shaders/orb_select.wgsl`
//! and its CPU reference, [`select_reference`], side by side.
//!
//! Of a level's NMS survivors (row-major, as `orb_fast` compacts them) the
//! selection keeps those at least `edge` pixels inside the border, and of
//! those the strongest `budget`, at most ceil(budget / cells) per cell of a
//! `grid` x `grid` grid first, then the strongest of the rest ("strongest"
//! is IEEE total order on the score, ties to the lower pixel index). The
//! result is in that order. On the device it runs straight after detection
//! in the same batch, so the survivors (about 90 kB a 1920 face) never come
//! back: the host reads only the kept keypoints and their descriptors.

use std::sync::Arc;

use super::orb_fast::Corner;
use super::wgsl::orb_select::{Level, Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, GpuContext, Kernel, ReadSlot, Readback, TrackedBuffer};

pub const SHADER: &str = super::wgsl::orb_select::NAME;
/// Cells per side the device's per-cell counters allow (32 x 32 = 1,024).
pub const MAX_GRID: u32 = 32;
/// Pixel indices keep their top bit for the "chosen" mark.
const MAX_PIXELS: u64 = 1 << 31;

/// One level to select from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LevelPlan {
    pub width: u32,
    pub height: u32,
    /// At most this many corners are kept (and as many output slots).
    pub budget: u32,
}

fn check(plans: &[LevelPlan], grid: u32) -> Result<()> {
    if grid == 0 || grid > MAX_GRID {
        return Err(Error::InvalidArgument(format!(
            "an ORB grid of {grid} cells per side (1 to {MAX_GRID})"
        )));
    }
    for p in plans {
        if p.width as u64 * p.height as u64 >= MAX_PIXELS {
            return Err(Error::InvalidArgument(format!(
                "a {}x{} level is too large to select corners from on the device",
                p.width, p.height
            )));
        }
    }
    Ok(())
}

/// CPU reference: the border filter, then the grid spread.
pub fn select_reference(
    corners: &[Corner],
    width: u32,
    height: u32,
    grid: u32,
    budget: usize,
    edge: u32,
) -> Vec<Corner> {
    let inside: Vec<Corner> = corners
        .iter()
        .filter(|c| c.x >= edge && c.y >= edge && c.x + edge < width && c.y + edge < height)
        .copied()
        .collect();
    spread(inside, width, height, grid, budget)
}

/// Keep the strongest `budget` corners, at most ceil(budget / cells) per grid
/// cell first, then the strongest of the rest until the budget is full.
fn spread(mut corners: Vec<Corner>, w: u32, h: u32, grid: u32, budget: usize) -> Vec<Corner> {
    corners.sort_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then((a.y, a.x).cmp(&(b.y, b.x)))
    });
    if corners.len() <= budget {
        return corners;
    }
    let cells = (grid * grid) as usize;
    let quota = budget.div_ceil(cells);
    let mut taken = vec![0usize; cells];
    let (mut chosen, mut rest) = (Vec::with_capacity(budget), Vec::new());
    for c in corners {
        let cx = (c.x as u64 * grid as u64 / w as u64) as usize;
        let cy = (c.y as u64 * grid as u64 / h as u64) as usize;
        let cell = cy * grid as usize + cx;
        if taken[cell] < quota {
            taken[cell] += 1;
            chosen.push(c);
        } else {
            rest.push(c);
        }
    }
    // `chosen` and `rest` are each still strongest first.
    chosen.truncate(budget);
    let missing = budget - chosen.len();
    chosen.extend(rest.into_iter().take(missing));
    chosen
}

/// The selection's outputs on the device: per level `budget` slots from
/// `offsets[l]` of (x, y) words and score bits, and one count per level.
pub struct Selected {
    pub positions: TrackedBuffer,
    pub scores: TrackedBuffer,
    pub counts: TrackedBuffer,
    pub offsets: Vec<u64>,
    pub budgets: Vec<u32>,
}

/// Where the survivors of every level lie: slices of two shared arrays.
pub struct Survivors<'b> {
    /// Row-major pixel index of each survivor (sorted in place).
    pub indices: &'b TrackedBuffer,
    /// Its score's f32 bits (sorted in place with it).
    pub scores: &'b TrackedBuffer,
    /// One word per level: how many survivors the level has.
    pub counts: &'b TrackedBuffer,
    /// Per level: first survivor word and the slice's capacity.
    pub slices: &'b [(u64, u64)],
}

fn kernel(ctx: &GpuContext) -> Result<Arc<Kernel>> {
    ctx.kernel(SHADER, SOURCE, "select_corners")
}

/// Record the selection of every level in one dispatch (one workgroup a
/// level). Nothing is read back; [`read_selected`] reads the outputs.
pub fn record(
    batch: &mut Batch<'_>,
    plans: &[LevelPlan],
    survivors: &Survivors<'_>,
    grid: u32,
    edge: u32,
) -> Result<Selected> {
    check(plans, grid)?;
    if survivors.slices.len() != plans.len() {
        return Err(Error::InvalidArgument(format!(
            "{} survivor slices for {} levels",
            survivors.slices.len(),
            plans.len()
        )));
    }
    let ctx = batch.ctx();
    let mut offsets = Vec::with_capacity(plans.len());
    let mut table = Vec::with_capacity(plans.len());
    let mut slots = 0u64;
    for (p, &(first, capacity)) in plans.iter().zip(survivors.slices) {
        if (first + capacity) * 4 > survivors.indices.size().min(survivors.scores.size()) {
            return Err(Error::InvalidArgument(format!(
                "survivor slice {first}..{} beyond the survivor arrays",
                first + capacity
            )));
        }
        offsets.push(slots);
        table.push(Level {
            survivors: first as u32,
            capacity: capacity as u32,
            width: p.width,
            height: p.height,
            budget: p.budget,
            out_offset: slots as u32,
            _pad0: 0,
            _pad1: 0,
        });
        slots += p.budget as u64;
    }
    ctx.check_binding("ORB selected positions", slots * 8)?;
    let positions = batch.scratch("orb selected positions", (slots * 8).max(8))?;
    let scores = batch.scratch("orb selected scores", (slots * 4).max(4))?;
    let counts = batch.scratch("orb selected counts", (plans.len() as u64 * 4).max(4))?;
    if !plans.is_empty() {
        let levels = ctx.upload_bytes("orb select levels", bytemuck::cast_slice(&table))?;
        let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
        let kernel = kernel(ctx)?;
        batch.dispatch(
            &kernel,
            &Params {
                levels: plans.len() as u32,
                grid,
                edge,
                _pad0: 0,
            },
            &[
                levels.as_entire_binding(),
                survivors.counts.as_entire_binding(),
                survivors.indices.as_entire_binding(),
                survivors.scores.as_entire_binding(),
                positions.as_entire_binding(),
                scores.as_entire_binding(),
                counts.as_entire_binding(),
            ],
            fold_workgroups(plans.len() as u64, max_dim)?,
        )?;
    }
    Ok(Selected {
        positions,
        scores,
        counts,
        offsets,
        budgets: plans.iter().map(|p| p.budget).collect(),
    })
}

/// The read slots of a [`Selected`]: every level's slots (the budget, not
/// the count, which is on the device until this same wait).
pub struct SelectedSlots {
    positions: ReadSlot,
    scores: ReadSlot,
    counts: ReadSlot,
}

pub fn read_selected(batch: &mut Batch<'_>, selected: &Selected) -> SelectedSlots {
    let slots: u64 = selected.budgets.iter().map(|&b| b as u64).sum();
    SelectedSlots {
        positions: batch.read_words(&selected.positions, 0, slots * 2),
        scores: batch.read_words(&selected.scores, 0, slots),
        counts: batch.read_words(&selected.counts, 0, selected.budgets.len() as u64),
    }
}

/// The kept corners of every level, in selection order.
pub fn corners_of(back: &Readback, slots: &SelectedSlots, selected: &Selected) -> Vec<Vec<Corner>> {
    let positions = back.words(slots.positions);
    let scores = back.words(slots.scores);
    let counts = back.words(slots.counts);
    selected
        .offsets
        .iter()
        .zip(&selected.budgets)
        .enumerate()
        .map(|(l, (&first, &budget))| {
            let kept = (counts[l].min(budget)) as usize;
            (first as usize..first as usize + kept)
                .map(|s| Corner {
                    x: positions[2 * s],
                    y: positions[2 * s + 1],
                    score: f32::from_bits(scores[s]),
                })
                .collect()
        })
        .collect()
}

/// Host-slice convenience (tests, conformance): upload each level's
/// survivors, select on the device, read back with one wait.
pub fn select_gpu(
    ctx: &GpuContext,
    levels: &[(&[Corner], LevelPlan)],
    grid: u32,
    edge: u32,
) -> Result<Vec<Vec<Corner>>> {
    let plans: Vec<LevelPlan> = levels.iter().map(|(_, p)| *p).collect();
    check(&plans, grid)?;
    let mut indices = Vec::new();
    let mut scores = Vec::new();
    let mut slices = Vec::with_capacity(levels.len());
    let mut counts = Vec::with_capacity(levels.len());
    for (corners, p) in levels {
        slices.push((indices.len() as u64, corners.len() as u64));
        counts.push(corners.len() as u32);
        for c in corners.iter() {
            indices.push(c.y * p.width + c.x);
            scores.push(c.score.to_bits());
        }
    }
    for (what, words) in [("survivor indices", &indices), ("survivor scores", &scores)] {
        ctx.check_binding(&format!("ORB {what}"), words.len() as u64 * 4)?;
    }
    let indices = ctx.upload_words("orb survivor indices", &indices)?;
    let scores = ctx.upload_words("orb survivor scores", &scores)?;
    let counts = ctx.upload_words("orb survivor counts", &counts)?;
    let mut batch = ctx.batch("orb select");
    let survivors = Survivors {
        indices: &indices,
        scores: &scores,
        counts: &counts,
        slices: &slices,
    };
    let selected = record(&mut batch, &plans, &survivors, grid, edge)?;
    let slots = read_selected(&mut batch, &selected);
    let back = batch.finish()?;
    Ok(corners_of(&back, &slots, &selected))
}

#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec};

    /// Survivors as detection leaves them: distinct pixels in row-major
    /// order, positive scores (ties and the f32 extremes with "extremes").
    fn survivors(n: u64, plan: LevelPlan, data: &str, seed: u64) -> Vec<Corner> {
        let pixels = plan.width as u64 * plan.height as u64;
        if pixels == 0 {
            return Vec::new();
        }
        let mut at: Vec<u32> = random_words(n, seed)
            .iter()
            .map(|w| (*w as u64 % pixels) as u32)
            .collect();
        at.sort_unstable();
        at.dedup();
        let noise = random_words(at.len() as u64, seed ^ 0x5C0E);
        at.iter()
            .zip(noise)
            .map(|(&i, r)| Corner {
                x: i % plan.width,
                y: i / plan.width,
                score: match data {
                    // A third at the largest finite score, a third at the
                    // smallest positive one, the rest from a few ties.
                    "extremes" => match r % 3 {
                        0 => f32::MAX,
                        1 => f32::from_bits(1),
                        _ => 1.0 + (r % 4) as f32,
                    },
                    _ => 1e-6 + (r >> 8) as f32 / 65536.0,
                },
            })
            .collect()
    }

    pub(crate) fn conformance_case(ctx: &GpuContext, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["levels", "width", "height", "budget", "grid", "edge"])?;
        let levels = case.u32_or("levels", 1)? as u64;
        let plan = LevelPlan {
            width: case.u32_or("width", 640)?,
            height: case.u32_or("height", 480)?,
            budget: case.u32_or("budget", 500)?,
        };
        let grid = case.u32_or("grid", 8)?;
        let edge = case.u32_or("edge", 16)?;
        // Every level the same size; the elements shared out, the rest to level 0.
        let per_level = case.n / levels.max(1);
        let inputs: Vec<Vec<Corner>> = (0..levels)
            .map(|l| {
                let n = per_level + if l == 0 { case.n % levels.max(1) } else { 0 };
                survivors(n, plan, &case.data, case.seed.wrapping_add(l))
            })
            .collect();
        let borrowed: Vec<(&[Corner], LevelPlan)> = inputs.iter().map(|c| (&c[..], plan)).collect();
        let got = select_gpu(ctx, &borrowed, grid, edge)?;
        let mut mismatch = None;
        let mut compared = 0;
        for (l, (input, got)) in inputs.iter().zip(&got).enumerate() {
            let want = select_reference(
                input,
                plan.width,
                plan.height,
                grid,
                plan.budget as usize,
                edge,
            );
            compared += want.len() as u64;
            let same = want.len() == got.len()
                && want
                    .iter()
                    .zip(got)
                    .all(|(a, b)| (a.x, a.y, a.score.to_bits()) == (b.x, b.y, b.score.to_bits()));
            if !same && mismatch.is_none() {
                let at = want.iter().zip(got).position(|(a, b)| a != b);
                mismatch = Some(format!(
                    "level {l}: {} kept on the GPU, {} by the reference; first difference at {at:?}",
                    got.len(),
                    want.len()
                ));
            }
        }
        let all: Vec<Corner> = inputs.into_iter().flatten().collect();
        Ok(CaseReport {
            elements: all.len() as u64,
            compared,
            mismatch,
            extreme_share: share_of(&all, |c| c.score == f32::MAX || c.score.to_bits() == 1),
            ..Default::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn corner(x: u32, y: u32, score: f32) -> Corner {
        Corner { x, y, score }
    }

    #[test]
    fn within_budget_keeps_every_inside_corner_strongest_first() {
        let c = [
            corner(20, 20, 1.0),
            corner(2, 2, 9.0),
            corner(30, 20, 3.0),
            corner(25, 25, 3.0),
        ];
        let kept = select_reference(&c, 64, 64, 4, 10, 16);
        // (2, 2) is within 16 of the border; the tie at 3.0 goes to the lower row.
        assert_eq!(kept, vec![c[2], c[3], c[0]]);
    }

    #[test]
    fn over_budget_spreads_over_the_cells_before_taking_the_strongest() {
        // Grid 2 on 64 x 64, budget 2: quota 1 per cell. Three strong corners
        // in the top-left cell, one weak in the bottom-right.
        let c = [
            corner(17, 17, 10.0),
            corner(18, 17, 9.0),
            corner(19, 17, 8.0),
            corner(40, 40, 1.0),
        ];
        let kept = select_reference(&c, 64, 64, 2, 2, 16);
        assert_eq!(kept, vec![c[0], c[3]]);
        // Budget 3: one per occupied cell, then the strongest of the rest.
        let kept = select_reference(&c, 64, 64, 2, 3, 16);
        assert_eq!(kept, vec![c[0], c[3], c[1]]);
    }

    #[test]
    fn grids_beyond_the_device_counters_are_refused() {
        let plan = LevelPlan {
            width: 8,
            height: 8,
            budget: 1,
        };
        assert!(check(&[plan], 0).is_err());
        assert!(check(&[plan], MAX_GRID + 1).is_err());
        assert!(check(&[plan], MAX_GRID).is_ok());
    }
}
