//! Tile binning of 2D splats: which 16 x 16 tiles each Gaussian touches, and
//! each tile's Gaussians front to back. Host wrapper of
//! `shaders/splat_intersect.wgsl` and its CPU reference side by side.
//!
//! A Gaussian touches a tile when some pixel centre of the tile could get
//! alpha >= `MIN_ALPHA`: the minimum over the tile's rectangle of pixel
//! centres of `q(d) = dᵀ conic d` is at most `q_max = 2 ln(opacity /
//! MIN_ALPHA)` (the conservative ellipse-tile test: exact over the continuous
//! rectangle, plus a margin of 1e-4 of the magnitude of q's terms and 1e-4
//! absolute so that f32 rounding never drops a pair that contributes). Only
//! the tiles within `mean ± extent` are tested; culled records (extent 0)
//! touch nothing. Within a tile the order is by depth, ties by Gaussian
//! index.
//!
//! The equirectangular camera is periodic across ([`Camera::wrap`] = W;
//! see [`crate::splat::types::CameraModel::Equirect`]): a splat's tile
//! columns are those of its pixel columns `floor(mean - extent) ..=
//! floor(mean + extent)` modulo W, one run or two joined across the seam
//! (the box's `x0 + k` may pass `tiles_x`: its tile column is `(x0 + k) mod
//! tiles_x`, so a Gaussian's tiles come row by row from `x0` on, around
//! the seam), or every column when the runs meet or `2 extent >= W`; and
//! the tile test measures the tile's pixel centres from the periodic image
//! of the mean nearest to each ([`wrap_offset`]), as the rasterizer does,
//! so it tests one box of offsets or two (a tile across the mean's
//! antipode). The pinhole's arithmetic is not touched by any of it.
//!
//! Device plan, all in the caller's batches: depth keys and a stable radix
//! sort of the N Gaussians by depth (32-bit keys, culled last); the tile
//! count of each depth-ranked Gaussian; an exclusive scan of the counts; then
//! one host read of the total (the tile sort must be sized), which is the
//! only host wait of a render; then every (tile id, intersection index) pair
//! emitted at its Gaussian's offset, a stable radix sort by tile id on
//! `ceil(log2(tiles))` bits, and the `[start, end)` of each tile.
//!
//! Device memory per intersection: the tile key and the emission index (4 +
//! 4 bytes), their sort ping-pong copies (8), and the Gaussian of each
//! emission index (4): 20 bytes, plus 16 per Gaussian for the depth sort
//! and 8 for the counts and offsets. Every per-intersection array must fit
//! one storage binding (an error otherwise): 32 M intersections at
//! lavapipe's 128 MiB.

use super::prefix_sum::{self, ScanMode};
use super::radix_sort::{self, SortOptions};
use super::wgsl::splat_intersect::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, SegmentedBuffer, TrackedBuffer};
use crate::splat::types::{Camera, Splat2d, MIN_ALPHA, TILE};

pub const SHADER: &str = super::wgsl::splat_intersect::NAME;
const WG: u64 = 256;
/// Relative slack of the tile test (times the magnitude of q's terms).
pub const MARGIN_REL: f64 = 1e-4;
/// Absolute slack of the tile test.
pub const MARGIN_ABS: f64 = 1e-4;

/// Each tile's Gaussians, front to back: tile `t = ty * tiles_x + tx` holds
/// `gaussian_ids[tile_ranges[t][0]..tile_ranges[t][1]]`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TileBins {
    pub gaussian_ids: Vec<u32>,
    pub tile_ranges: Vec<[u32; 2]>,
}

impl TileBins {
    pub fn intersections(&self) -> usize {
        self.gaussian_ids.len()
    }

    /// The Gaussians of tile `t`, front to back.
    pub fn tile(&self, t: usize) -> &[u32] {
        let [s, e] = self.tile_ranges[t];
        &self.gaussian_ids[s as usize..e as usize]
    }
}

/// Whether a record is culled (the projection marks it with extent 0).
pub fn is_culled(s: &Splat2d) -> bool {
    !(s.extent[0] > 0.0 || s.extent[1] > 0.0)
}

/// Bad input is an error, never a panic: a zero-size camera, non-finite
/// fields, or a live record with a non-positive depth (the depth sort orders
/// positive f32 bits), an opacity outside [0, 1] or a negative extent.
pub fn validate(splats: &[Splat2d], cam: &Camera) -> Result<()> {
    if cam.width == 0 || cam.height == 0 {
        return Err(Error::InvalidArgument(format!(
            "rasterizing a {}x{} image: both sides must be positive",
            cam.width, cam.height
        )));
    }
    if splats.len() as u64 >= u32::MAX as u64 {
        return Err(Error::InvalidArgument(format!(
            "{} splats: indices are u32",
            splats.len()
        )));
    }
    for (i, s) in splats.iter().enumerate() {
        let floats: &[f32; 12] = bytemuck::cast_ref(s);
        if let Some(x) = floats.iter().find(|x| !x.is_finite()) {
            return Err(Error::InvalidArgument(format!(
                "splat {i} holds {x}: every field must be finite"
            )));
        }
        if is_culled(s) {
            continue;
        }
        if s.depth <= 0.0 || !(0.0..=1.0).contains(&s.opacity) || s.extent.iter().any(|&e| e < 0.0)
        {
            return Err(Error::InvalidArgument(format!(
                "splat {i}: depth {} must be positive, opacity {} in [0, 1], extent {:?} non-negative",
                s.depth, s.opacity, s.extent
            )));
        }
    }
    Ok(())
}

/// The representative of `d` modulo `period` in `[-period / 2, period /
/// 2)`: a pixel's offset from the nearest periodic image of a splat's mean
/// across an equirectangular image (`period` = W). Exact (the f64 offsets
/// of f32 positions are far below 2^52): the division only guesses the
/// period count, as `wrap_periodic` in `shaders/common.wgsl`.
#[inline]
pub fn wrap_offset(d: f64, period: f64) -> f64 {
    let mut r = d - period * (d / period + 0.5).floor();
    if r >= 0.5 * period {
        r -= period;
    }
    if r < -0.5 * period {
        r += period;
    }
    r
}

/// The tile column of column `k` of a tile box starting at `x0`: the box
/// wraps around the seam of an equirectangular camera (for the pinhole
/// `x0 + k < tiles_x`, so this is `x0 + k`).
#[inline]
pub fn box_column(x0: u32, k: u32, cam: &Camera) -> u32 {
    (x0 + k) % cam.tiles_x()
}

/// The tiles within `mean ± extent` as (x0, y0, columns, rows), or None when
/// the record touches nothing (culled, too faint to reach `MIN_ALPHA`
/// anywhere, or off the image). In f32 exactly as the shader computes it
/// (scaling by 1/16 is exact), so both paths test the same tiles. For an
/// equirectangular camera `x0 + columns` may pass `tiles_x`: column `k` of
/// the box is tile column [`box_column`]`(x0, k)`.
pub fn tile_box(s: &Splat2d, cam: &Camera) -> Option<[u32; 4]> {
    if is_culled(s) || s.opacity.is_nan() || s.opacity < MIN_ALPHA {
        return None;
    }
    if cam.wrap() != 0 {
        return tile_box_wrapped(s, cam);
    }
    let inv = 1.0f32 / TILE as f32;
    let last = [(cam.tiles_x() - 1) as f32, (cam.tiles_y() - 1) as f32];
    let mut a = [0u32; 2];
    let mut b = [0u32; 2];
    for k in 0..2 {
        let lo = (s.mean[k] - s.extent[k]) * inv;
        let hi = (s.mean[k] + s.extent[k]) * inv;
        if hi < 0.0 || lo >= last[k] + 1.0 {
            return None;
        }
        a[k] = lo.floor().max(0.0) as u32;
        b[k] = hi.floor().min(last[k]) as u32;
    }
    Some([a[0], a[1], b[0] - a[0] + 1, b[1] - a[1] + 1])
}

/// [`tile_box`] of an equirectangular camera, in f32 and i32 exactly as
/// the shader's `tile_box_wrapped` (the module doc says what it is).
fn tile_box_wrapped(s: &Splat2d, cam: &Camera) -> Option<[u32; 4]> {
    let inv = 1.0f32 / TILE as f32;
    let lo_y = (s.mean[1] - s.extent[1]) * inv;
    let hi_y = (s.mean[1] + s.extent[1]) * inv;
    let last_y = (cam.tiles_y() - 1) as f32;
    if hi_y < 0.0 || lo_y >= last_y + 1.0 {
        return None;
    }
    let y0 = lo_y.floor().max(0.0) as u32;
    let rows = hi_y.floor().min(last_y) as u32 - y0 + 1;
    let tiles_x = cam.tiles_x();
    let all = Some([0, y0, tiles_x, rows]);
    let w = cam.wrap() as i32;
    if 2.0 * s.extent[0] >= cam.wrap() as f32 {
        return all;
    }
    // Past 2^24 f32 has no fractions; the clamp keeps the conversion
    // defined on the device (Rust's `as` saturates anyway).
    let big = 16_777_216.0f32;
    let pl = (s.mean[0] - s.extent[0]).floor().clamp(-big, big) as i32;
    let ph = (s.mean[0] + s.extent[0]).floor().clamp(-big, big) as i32;
    let n = ph - pl;
    if n + 1 >= w {
        return all;
    }
    let a = ((pl % w) + w) % w;
    let b = a + n;
    let ta = a as u32 / TILE;
    if b < w {
        return Some([ta, y0, b as u32 / TILE - ta + 1, rows]);
    }
    let tb = (b - w) as u32 / TILE;
    if tb >= ta {
        return all;
    }
    Some([ta, y0, tiles_x - ta + tb + 1, rows])
}

/// The tile test's terms in f64: (min of q over the tile's pixel centres
/// minus the margin, q_max). The pair is binned when the first is at most
/// the second. A conic that is not positive definite gives (-inf, q_max):
/// such a pair is always kept (harmless; the rasterizer skips q < 0). For
/// an equirectangular camera the centres are measured from the mean's
/// nearest periodic image: one box of offsets, or two for a tile across
/// the mean's antipode.
pub fn tile_test(s: &Splat2d, cam: &Camera, tx: u32, ty: u32) -> (f64, f64) {
    let (mx, my) = (s.mean[0] as f64, s.mean[1] as f64);
    let x0 = (tx * TILE) as f64 + 0.5 - mx;
    let x1 = ((tx * TILE + TILE).min(cam.width)) as f64 - 0.5 - mx;
    let y0 = (ty * TILE) as f64 + 0.5 - my;
    let y1 = ((ty * TILE + TILE).min(cam.height)) as f64 - 0.5 - my;
    if cam.wrap() == 0 {
        return box_test(s, x0, x1, y0, y1);
    }
    let w = cam.wrap() as f64;
    let u0 = wrap_offset(x0, w);
    let u1 = u0 + ((tx * TILE + TILE).min(cam.width) - tx * TILE - 1) as f64;
    if u1 < 0.5 * w {
        return box_test(s, u0, u1, y0, y1);
    }
    let (near, q_max) = box_test(s, u0, 0.5 * w, y0, y1);
    let (far, _) = box_test(s, -0.5 * w, u1 - w, y0, y1);
    (near.min(far), q_max)
}

/// [`tile_test`] over the box `[x0, x1] x [y0, y1]` of offsets from the
/// mean.
fn box_test(s: &Splat2d, x0: f64, x1: f64, y0: f64, y1: f64) -> (f64, f64) {
    let (a, b, c) = (s.conic[0] as f64, s.conic[1] as f64, s.conic[2] as f64);
    let q_max = 2.0 * (s.opacity as f64 / MIN_ALPHA as f64).ln();
    if !(a > 0.0 && c > 0.0 && a * c - b * b > 0.0) {
        return (f64::NEG_INFINITY, q_max);
    }
    if x0 <= 0.0 && 0.0 <= x1 && y0 <= 0.0 && 0.0 <= y1 {
        return (0.0, q_max);
    }
    // Along the edge `fixed` (p: its diagonal entry, r: the free one's).
    let edge = |p: f64, r: f64, fixed: f64, lo: f64, hi: f64| -> f64 {
        let t = (-b * fixed / r).clamp(lo, hi);
        let q = p * fixed * fixed + 2.0 * b * fixed * t + r * t * t;
        let mag = p * fixed * fixed + 2.0 * (b * fixed * t).abs() + r * t * t;
        q - MARGIN_REL * mag - MARGIN_ABS
    };
    let q_min = edge(a, c, x0, y0, y1)
        .min(edge(a, c, x1, y0, y1))
        .min(edge(c, a, y0, x0, x1))
        .min(edge(c, a, y1, x0, x1));
    (q_min, q_max)
}

/// Whether Gaussian `s` is binned to tile (tx, ty) (inside its tile box).
pub fn touches(s: &Splat2d, cam: &Camera, tx: u32, ty: u32) -> bool {
    let (q_min, q_max) = tile_test(s, cam, tx, ty);
    q_min <= q_max
}

/// The tiles one Gaussian touches, row-major within its tile box (from its
/// `x0` on, around the seam where the box wraps).
pub fn tiles_of(s: &Splat2d, cam: &Camera) -> Vec<u32> {
    let Some([x0, y0, w, h]) = tile_box(s, cam) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for ty in y0..y0 + h {
        for tx in (0..w).map(|k| box_column(x0, k, cam)) {
            if touches(s, cam, tx, ty) {
                out.push(ty * cam.tiles_x() + tx);
            }
        }
    }
    out
}

/// The depth order: live records by (depth bits, index), which is the
/// device's stable sort of positive f32 depth bits.
pub fn depth_order(splats: &[Splat2d]) -> Vec<u32> {
    let mut order: Vec<u32> = (0..splats.len() as u32)
        .filter(|&i| !is_culled(&splats[i as usize]))
        .collect();
    order.sort_by_key(|&i| (splats[i as usize].depth.to_bits(), i));
    order
}

/// CPU reference (inputs as [`validate`] accepts them).
pub fn bin_reference(splats: &[Splat2d], cam: &Camera) -> TileBins {
    use rayon::prelude::*;
    let order = depth_order(splats);
    let lists: Vec<Vec<u32>> = order
        .par_iter()
        .map(|&g| tiles_of(&splats[g as usize], cam))
        .collect();
    let tiles = (cam.tiles_x() * cam.tiles_y()) as usize;
    let mut per_tile = vec![0u32; tiles];
    for l in &lists {
        for &t in l {
            per_tile[t as usize] += 1;
        }
    }
    let mut tile_ranges = Vec::with_capacity(tiles);
    let mut at = 0u32;
    for &c in &per_tile {
        tile_ranges.push([at, at + c]);
        at += c;
    }
    let mut next: Vec<u32> = tile_ranges.iter().map(|r| r[0]).collect();
    let mut gaussian_ids = vec![0u32; at as usize];
    for (&g, l) in order.iter().zip(&lists) {
        for &t in l {
            gaussian_ids[next[t as usize] as usize] = g;
            next[t as usize] += 1;
        }
    }
    TileBins {
        gaussian_ids,
        tile_ranges,
    }
}

/// Bin on whichever device `compute` holds.
pub fn bin(compute: &Compute, splats: &[Splat2d], cam: &Camera) -> Result<TileBins> {
    validate(splats, cam)?;
    match compute {
        // The fast path: the reference's bins exactly.
        Compute::Cpu => Ok(super::splat_intersect_cpu::bin_cpu(splats, cam)),
        Compute::Gpu(ctx) => bin_gpu(ctx, splats, cam),
    }
}

fn bin_gpu(ctx: &GpuContext, splats: &[Splat2d], cam: &Camera) -> Result<TileBins> {
    let buf = upload_splats(ctx, splats)?;
    let mut batch = ctx.batch("splat_intersect count");
    let ranked = record_rank_and_count(&mut batch, &buf, splats.len() as u32, cam)?;
    let total = batch.read_words(&ranked.total, 0, 1);
    let intersections = batch.finish()?.words(total)[0];
    let mut batch = ctx.batch("splat_intersect emit");
    let bins = record_bins(&mut batch, &buf, cam, ranked, intersections, 0)?;
    let n = intersections as u64;
    let values = batch.read_words(bins.isect_value(), 0, n);
    let gaussians = batch.read_words(bins.gaussian_of(), 0, n);
    let ranges = batch.read_words(&bins.ranges, 0, 2 * bins.tiles as u64);
    let back = batch.finish()?;
    let gaussian_of = back.words(gaussians);
    Ok(TileBins {
        gaussian_ids: back
            .words(values)
            .iter()
            .map(|&e| gaussian_of[e as usize])
            .collect(),
        tile_ranges: back
            .words(ranges)
            .chunks_exact(2)
            .map(|r| [r[0], r[1]])
            .collect(),
    })
}

/// Splat records on the device, at least one record long (a binding of an
/// array of 48-byte structs may not be shorter).
pub fn upload_splats(ctx: &GpuContext, splats: &[Splat2d]) -> Result<TrackedBuffer> {
    if splats.is_empty() {
        crate::splat::device::upload_splats(ctx, "splats", &[Splat2d::default()])
    } else {
        crate::splat::device::upload_splats(ctx, "splats", splats)
    }
}

/// The depth ranking and tile counts, valid once their batch has run.
pub struct RankedCounts {
    pub n: u32,
    /// Gaussian indices by depth (culled ones last).
    pub ranked: SegmentedBuffer,
    /// Tiles touched per depth rank.
    pub counts: SegmentedBuffer,
    /// Exclusive scan of `counts`: each rank's first intersection index.
    pub offsets: SegmentedBuffer,
    /// One word: the intersection count.
    pub total: TrackedBuffer,
}

/// Bins on the device (see [`record_bins`]).
pub struct DeviceBins {
    pub n: u32,
    pub tiles: u32,
    pub intersections: u32,
    /// Intersections the per-intersection arrays were allocated for (at
    /// least `intersections`; the backward's gradient slots follow it).
    pub reserve: u32,
    pub ranked: SegmentedBuffer,
    pub counts: SegmentedBuffer,
    pub offsets: SegmentedBuffer,
    /// Intersection emission indices sorted by tile (then depth).
    pub sorted_values: SegmentedBuffer,
    /// The Gaussian of each emission index.
    pub isect_gaussian: SegmentedBuffer,
    /// `[start, end)` per tile into `sorted_values`.
    pub ranges: TrackedBuffer,
}

impl DeviceBins {
    /// The sorted emission indices as one binding.
    pub fn isect_value(&self) -> &TrackedBuffer {
        self.sorted_values.segment(0)
    }

    /// The Gaussian of each emission index as one binding.
    pub fn gaussian_of(&self) -> &TrackedBuffer {
        self.isect_gaussian.segment(0)
    }

    /// Device bytes held.
    pub fn bytes(&self) -> u64 {
        let seg = |s: &SegmentedBuffer| -> u64 {
            (0..s.segment_count()).map(|i| s.segment(i).size()).sum()
        };
        seg(&self.ranked)
            + seg(&self.counts)
            + seg(&self.offsets)
            + seg(&self.sorted_values)
            + seg(&self.isect_gaussian)
            + self.ranges.size()
    }
}

/// One binding of `len.max(1)` words (kernels bind segment 0).
fn one_segment(batch: &mut Batch<'_>, label: &str, len: u64) -> Result<SegmentedBuffer> {
    one_segment_reserving(batch, label, len, 0)
}

/// As [`one_segment`], allocated for `reserve` words when that is more.
fn one_segment_reserving(
    batch: &mut Batch<'_>,
    label: &str,
    len: u64,
    reserve: u64,
) -> Result<SegmentedBuffer> {
    let b = SegmentedBuffer::scratch_reserving(batch, label, len.max(1), reserve)?;
    if b.segment_count() > 1 {
        return Err(Error::OverLimit {
            what: format!("{label} ({len} words)"),
            requested: len * 4,
            limit: batch.ctx().segment_elems() * 4,
            limit_name: "max_storage_buffer_binding_size",
        });
    }
    Ok(b)
}

fn params(n: u32, cam: &Camera, intersections: u32) -> Params {
    Params {
        n,
        width: cam.width,
        height: cam.height,
        tiles_x: cam.tiles_x(),
        tiles_y: cam.tiles_y(),
        intersections,
        wrap: cam.wrap(),
        _pad1: 0,
    }
}

/// Record the depth sort, the tile counts and their scan of `n` records of
/// `splats` (at least one record long). Read `total` to size
/// [`record_bins`]. No host wait.
pub fn record_rank_and_count(
    batch: &mut Batch<'_>,
    splats: &TrackedBuffer,
    n: u32,
    cam: &Camera,
) -> Result<RankedCounts> {
    if cam.width == 0 || cam.height == 0 {
        return Err(Error::InvalidArgument("binning a zero-size image".into()));
    }
    if splats.size() < (n.max(1) as u64) * 48 {
        return Err(Error::InvalidArgument(format!(
            "a splat buffer of {} bytes holds fewer than {} records",
            splats.size(),
            n.max(1)
        )));
    }
    let ctx = batch.ctx();
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    let p = params(n, cam, 0);
    let keys = one_segment(batch, "splat depth keys", n as u64)?;
    let values = one_segment(batch, "splat depth order", n as u64)?;
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "depth_keys")?,
        &p,
        &[
            splats.as_entire_binding(),
            keys.segment(0).as_entire_binding(),
            values.segment(0).as_entire_binding(),
        ],
        fold_workgroups((n as u64).div_ceil(WG), max_dim)?,
    )?;
    let (_, ranked) = if n > 1 {
        radix_sort::record(batch, keys, values, SortOptions::default())?
    } else {
        (keys, values)
    };
    let counts = one_segment(batch, "splat tile counts", n as u64)?;
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "count_tiles")?,
        &p,
        &[
            splats.as_entire_binding(),
            ranked.segment(0).as_entire_binding(),
            counts.segment(0).as_entire_binding(),
        ],
        fold_workgroups(n as u64, max_dim)?,
    )?;
    let (offsets, total) = if n > 0 {
        prefix_sum::record(batch, &counts, ScanMode::Raw)?
    } else {
        let total = batch.scratch("splat intersections", 4)?;
        batch.clear(&total, 4);
        (one_segment(batch, "splat offsets", 0)?, total)
    };
    Ok(RankedCounts {
        n,
        ranked,
        counts,
        offsets,
        total,
    })
}

/// Record the emission, the tile sort and the tile ranges, given the
/// intersection count the host read from `ranked.total`. No host wait.
/// `reserve` (0 for none): allocate the per-intersection arrays for that
/// many when it is more (a caller's high-water mark, so its buffers keep
/// one size; see `Batch::scratch_reserving`).
pub fn record_bins(
    batch: &mut Batch<'_>,
    splats: &TrackedBuffer,
    cam: &Camera,
    ranked: RankedCounts,
    intersections: u32,
    reserve: u32,
) -> Result<DeviceBins> {
    let ctx = batch.ctx();
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    let tiles = cam.tiles_x() * cam.tiles_y();
    let n = ranked.n;
    let m = intersections as u64;
    let p = params(n, cam, intersections);
    let reserve = reserve as u64;
    let keys = one_segment_reserving(batch, "splat tile keys", m, reserve)?;
    let values = one_segment_reserving(batch, "splat intersections", m, reserve)?;
    let isect_gaussian = one_segment_reserving(batch, "splat intersection gaussians", m, reserve)?;
    if m > 0 {
        batch.dispatch(
            &*ctx.kernel(SHADER, SOURCE, "emit")?,
            &p,
            &[
                splats.as_entire_binding(),
                ranked.ranked.segment(0).as_entire_binding(),
                ranked.offsets.segment(0).as_entire_binding(),
                keys.segment(0).as_entire_binding(),
                values.segment(0).as_entire_binding(),
                isect_gaussian.segment(0).as_entire_binding(),
            ],
            fold_workgroups(n as u64, max_dim)?,
        )?;
    }
    let key_bits = (32 - (tiles.max(2) - 1).leading_zeros()).max(1);
    let (sorted_keys, sorted_values) = if m > 1 {
        radix_sort::record_reserving(
            batch,
            keys,
            values,
            SortOptions {
                key_bits,
                ..SortOptions::default()
            },
            reserve,
        )?
    } else {
        (keys, values)
    };
    ctx.check_binding("splat tile ranges", 8 * tiles as u64)?;
    let ranges = batch.scratch("splat tile ranges", 8 * tiles as u64)?;
    batch.clear(&ranges, 8 * tiles as u64);
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "tile_ranges")?,
        &p,
        &[
            sorted_keys.segment(0).as_entire_binding(),
            ranges.as_entire_binding(),
        ],
        fold_workgroups(m.div_ceil(WG), max_dim)?,
    )?;
    Ok(DeviceBins {
        n,
        tiles,
        intersections,
        reserve: reserve.max(m) as u32,
        ranked: ranked.ranked,
        counts: ranked.counts,
        offsets: ranked.offsets,
        sorted_values,
        isect_gaussian,
        ranges,
    })
}

// ---------- conformance ----------

/// Test splats and this kernel's conformance cases
/// (`kernels-spec/splat_intersect.toml`), with the `conformance` feature.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;
    use std::sync::Arc;

    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec};

    /// A camera of `width x height` (only the size matters to the rasterizer).
    pub fn camera(width: u32, height: u32) -> Camera {
        Camera {
            width,
            height,
            fx: width as f32,
            fy: width as f32,
            cx: width as f32 / 2.0,
            cy: height as f32 / 2.0,
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation: [0.0; 3],
            model: crate::splat::types::CameraModel::Pinhole,
        }
    }

    /// A splat from its 2D covariance (standard deviations and correlation),
    /// with the exact extent of its `alpha >= MIN_ALPHA` ellipse (a hair
    /// wider, so the extent never cuts a contributing pixel off).
    pub fn splat(
        mean: [f32; 2],
        sigma: [f32; 2],
        rho: f32,
        depth: f32,
        colour: [f32; 3],
        opacity: f32,
    ) -> Splat2d {
        let (sx, sy, r) = (sigma[0] as f64, sigma[1] as f64, rho as f64);
        let (xx, xy, yy) = (sx * sx, r * sx * sy, sy * sy);
        let det = xx * yy - xy * xy;
        let q_max = (2.0 * (opacity as f64 / MIN_ALPHA as f64).ln()).max(0.0);
        let half = |v: f64| ((q_max * v).sqrt() * 1.0001 + 1e-3) as f32;
        Splat2d {
            mean,
            conic: [(yy / det) as f32, (-xy / det) as f32, (xx / det) as f32],
            depth,
            colour,
            opacity,
            extent: [half(xx), half(yy)],
        }
    }

    /// `n` splats for a `w x h` image:
    /// - `random`: means over the image and a margin around it, sizes from
    ///   sub-pixel to a quarter of the image (log-uniform), correlations in
    ///   ±0.9, depths on a 1/8 grid (ties), opacities 0.05..0.95, 1 in 20
    ///   culled;
    /// - `extremes`: in turn a huge splat covering every tile, a sub-pixel
    ///   one, opacity 0.999 (clamped to MAX_ALPHA), opacity 1.02 MIN_ALPHA,
    ///   a culled record, and a random one;
    /// - `stack`: large opaque (0.5..0.95) splats around the centre, deep
    ///   enough that compositing stops early;
    /// - `seam` (for an equirectangular camera, the ±180° seam at columns 0
    ///   and `w`), in turn: a random splat straddling the seam (its mean
    ///   within two standard deviations of it, either side), one exactly on
    ///   it (mean 0, or the f32 just below `w`), a band an eighth to a half
    ///   of the panorama wide (standard deviation; the widest reach all
    ///   around: `2 extent >= w`), a wide one within two rows of a pole,
    ///   and a random one (means in the margin too: outside `[0, w)`).
    pub fn splats(data: &str, n: u64, w: u32, h: u32, seed: u64) -> Result<Vec<Splat2d>> {
        let words = random_words(n * 10, seed);
        let unit = |i: usize, k: usize| (words[i * 10 + k] >> 8) as f32 / (1u32 << 24) as f32;
        let (wf, hf) = (w as f32, h as f32);
        let top = (wf.min(hf) / 4.0).max(1.0);
        let size = |u: f32| 0.3 * (top / 0.3).powf(u);
        let random = |i: usize| -> Splat2d {
            let mean = [(unit(i, 0) * 1.2 - 0.1) * wf, (unit(i, 1) * 1.2 - 0.1) * hf];
            let depth = 0.5 + (unit(i, 5) * 400.0).floor() / 8.0;
            let colour = [unit(i, 6), unit(i, 7), unit(i, 8)];
            let opacity = 0.05 + 0.9 * unit(i, 9);
            let rho = (unit(i, 4) - 0.5) * 1.8;
            splat(
                mean,
                [size(unit(i, 2)), size(unit(i, 3))],
                rho,
                depth,
                colour,
                opacity,
            )
        };
        let culled = Splat2d::default();
        let mut out = Vec::with_capacity(n as usize);
        for i in 0..n as usize {
            let s = match data {
                "random" => {
                    if words[i * 10].is_multiple_of(20) {
                        culled
                    } else {
                        random(i)
                    }
                }
                "extremes" => {
                    let mut s = random(i);
                    match i % 6 {
                        0 => {
                            let big = 2.0 * wf.max(hf);
                            s = splat(s.mean, [big, big * 0.8], 0.3, s.depth, s.colour, 0.3);
                        }
                        1 => {
                            let sub = 0.05 + 0.25 * unit(i, 2);
                            s = splat(s.mean, [sub, sub], 0.0, s.depth, s.colour, s.opacity);
                        }
                        2 => s = splat(s.mean, [4.0, 3.0], 0.5, s.depth, s.colour, 0.999),
                        3 => {
                            s = splat(
                                s.mean,
                                [6.0, 6.0],
                                -0.2,
                                s.depth,
                                s.colour,
                                1.02 * MIN_ALPHA,
                            )
                        }
                        4 => s = culled,
                        _ => {}
                    }
                    s
                }
                "seam" => {
                    let r = random(i);
                    let rho = (unit(i, 4) - 0.5) * 1.8;
                    let at = |s: &Splat2d, mean: [f32; 2], sigma: [f32; 2], rho: f32| {
                        splat(mean, sigma, rho, s.depth, s.colour, s.opacity)
                    };
                    // Column x measured from the seam, put in [0, w).
                    let on_image = |x: f32| if x < 0.0 { wf + x } else { x };
                    match i % 5 {
                        0 => {
                            let sigma = [size(unit(i, 2)), size(unit(i, 3))];
                            let x = on_image((unit(i, 0) - 0.5) * 4.0 * sigma[0]);
                            at(&r, [x, unit(i, 1) * hf], sigma, rho)
                        }
                        1 => {
                            let x = if words[i * 10].is_multiple_of(2) {
                                0.0
                            } else {
                                f32::from_bits(wf.to_bits() - 1)
                            };
                            let sigma = [size(unit(i, 2)), size(unit(i, 3))];
                            at(&r, [x, unit(i, 1) * hf], sigma, rho)
                        }
                        2 => {
                            let sigma = [wf * (0.125 + 0.375 * unit(i, 2)), size(unit(i, 3))];
                            at(&r, [unit(i, 0) * wf, unit(i, 1) * hf], sigma, rho)
                        }
                        3 => {
                            let y = if words[i * 10].is_multiple_of(2) {
                                2.0 * unit(i, 1)
                            } else {
                                hf - 2.0 * unit(i, 1)
                            };
                            let sigma = [wf * (0.0625 + 0.4375 * unit(i, 2)), size(unit(i, 3))];
                            at(&r, [unit(i, 0) * wf, y], sigma, 0.2 * rho)
                        }
                        _ => r,
                    }
                }
                "stack" => {
                    let mean = [
                        wf / 2.0 + (unit(i, 0) - 0.5) * 4.0,
                        hf / 2.0 + (unit(i, 1) - 0.5) * 4.0,
                    ];
                    let sigma = [
                        wf.max(hf) * (0.5 + unit(i, 2)),
                        hf.max(wf) * (0.5 + unit(i, 3)),
                    ];
                    let opacity = 0.5 + 0.45 * unit(i, 9);
                    splat(mean, sigma, 0.1, 1.0 + i as f32, random(i).colour, opacity)
                }
                other => {
                    return Err(Error::InvalidArgument(format!(
                        "unknown splat data '{other}'"
                    )))
                }
            };
            out.push(s);
        }
        Ok(out)
    }

    /// The share of extreme splats: culled, huge (wider than the image),
    /// sub-pixel, or opacity at MAX_ALPHA or within 2x of MIN_ALPHA.
    pub fn extreme_share(splats: &[Splat2d], cam: &Camera) -> f64 {
        let side = cam.width.max(cam.height) as f32;
        share_of(splats, |s| {
            is_culled(s)
                || s.extent[0] > side
                || s.extent[1] > side
                || s.extent[0].max(s.extent[1]) < 1.0
                || s.opacity >= 0.99
                || s.opacity <= 2.0 * MIN_ALPHA
        })
    }

    /// Case inputs: (splats, camera, background) from `n`, `data`, `seed`
    /// and the `camera` / `width` / `height` keys ([`case_camera`]).
    pub fn inputs(case: &CaseSpec) -> Result<(Vec<Splat2d>, Camera, [f32; 3])> {
        let cam = case_camera(case)?;
        let s = splats(&case.data, case.n, cam.width, cam.height, case.seed)?;
        Ok((s, cam, [0.2, 0.5, 0.8]))
    }

    /// The case's camera: `camera = "pinhole"` (the default) of `width x
    /// height` (37 x 23 unless given), or `camera = "erp"`, an
    /// equirectangular one of `height` rows (32 unless given) and `2 height`
    /// columns (a `width` must be that), whose image wraps across.
    pub fn case_camera(case: &CaseSpec) -> Result<Camera> {
        match case.str_or("camera", "pinhole")? {
            "pinhole" => Ok(camera(
                case.u32_or("width", 37)?,
                case.u32_or("height", 23)?,
            )),
            "erp" => {
                let h = case.u32_or("height", 32)?;
                let w = case.u32_or("width", 2 * h)?;
                if w != 2 * h {
                    return Err(Error::InvalidArgument(format!(
                        "case '{}': an equirectangular camera is 2:1, not {w}x{h}",
                        case.name
                    )));
                }
                let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
                Ok(Camera::equirect(h, identity, [0.0; 3]))
            }
            other => Err(Error::InvalidArgument(format!(
                "case '{}': unknown camera '{other}' (pinhole or erp)",
                case.name
            ))),
        }
    }

    /// How many live splats are binned to some tile only through the
    /// wrap of an equirectangular camera: a tile column their unwrapped
    /// pixel columns `floor(mean ± extent)` do not reach (0 for a pinhole).
    pub fn seam_crossings(splats: &[Splat2d], cam: &Camera) -> usize {
        if cam.wrap() == 0 {
            return 0;
        }
        splats
            .iter()
            .filter(|s| {
                let lo = (s.mean[0] - s.extent[0]).floor() as f64;
                let hi = (s.mean[0] + s.extent[0]).floor() as f64;
                tiles_of(s, cam).iter().any(|&t| {
                    let tx = t % cam.tiles_x();
                    let first = (tx * TILE) as f64;
                    let last = ((tx * TILE + TILE).min(cam.width) - 1) as f64;
                    last < lo || first > hi
                })
            })
            .count()
    }

    /// `["seams"]` when some splat is binned across the seam (a case's
    /// `seams` claim), else none.
    pub fn seams_verified(splats: &[Splat2d], cam: &Camera) -> Vec<&'static str> {
        if seam_crossings(splats, cam) > 0 {
            vec!["seams"]
        } else {
            Vec::new()
        }
    }

    /// Whether pair (g, t) is on the tile test's boundary, where f32 and
    /// f64 may decide differently (such a pair contributes nothing).
    pub fn borderline(s: &Splat2d, cam: &Camera, t: u32) -> bool {
        let (q_min, q_max) = tile_test(s, cam, t % cam.tiles_x(), t / cam.tiles_x());
        (q_min - q_max).abs() <= 1e-3 * (1.0 + q_max.abs())
    }

    /// The first difference of two binnings that is not a borderline pair.
    pub fn compare_bins(
        got: &TileBins,
        want: &TileBins,
        splats: &[Splat2d],
        cam: &Camera,
    ) -> Option<String> {
        if got.tile_ranges.len() != want.tile_ranges.len() {
            return Some(format!(
                "{} tile ranges for {} tiles",
                got.tile_ranges.len(),
                want.tile_ranges.len()
            ));
        }
        let mut at = 0;
        for (t, r) in got.tile_ranges.iter().enumerate() {
            if r[0] != at || r[1] < r[0] {
                return Some(format!("tile {t}: range {r:?} after {at}"));
            }
            at = r[1];
        }
        if at as usize != got.gaussian_ids.len() {
            return Some(format!(
                "ranges end at {at} of {} intersections",
                got.gaussian_ids.len()
            ));
        }
        for t in 0..want.tile_ranges.len() {
            let keep = |ids: &[u32]| -> Vec<u32> {
                ids.iter()
                    .copied()
                    .filter(|&g| !borderline(&splats[g as usize], cam, t as u32))
                    .collect()
            };
            let (g, w) = (keep(got.tile(t)), keep(want.tile(t)));
            if g != w {
                return Some(format!(
                    "tile {t}: gpu {:?}.. ({}), reference {:?}.. ({})",
                    &g[..g.len().min(8)],
                    g.len(),
                    &w[..w.len().min(8)],
                    w.len()
                ));
            }
        }
        None
    }

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["width", "height", "camera"])?;
        let (splats, cam, _) = inputs(case)?;
        let gpu = Compute::Gpu(ctx.clone());
        let got = bin(&gpu, &splats, &cam)?;
        let want = bin_reference(&splats, &cam);
        let mut mismatch = compare_bins(&got, &want, &splats, &cam);
        if mismatch.is_none() && splats.len() <= 100_000 && bin(&gpu, &splats, &cam)? != got {
            mismatch = Some("two runs differ".into());
        }
        Ok(CaseReport {
            elements: case.n,
            compared: want.intersections() as u64 + want.tile_ranges.len() as u64,
            extreme_share: extreme_share(&splats, &cam),
            mismatch,
            verified: seams_verified(&splats, &cam),
            ..Default::default()
        })
    }
}
