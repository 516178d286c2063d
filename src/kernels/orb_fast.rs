//! ORB detection, first half: FAST-9 corners scored by Harris and 3x3
//! non-maximum suppression. Host wrapper (`shaders/orb_fast.wgsl`) and CPU
//! reference side by side. Keypoints come out in row-major order; sort them
//! by score to keep the strongest.

use super::wgsl::orb_fast::{Params, SOURCE};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, SegmentedBuffer, TrackedBuffer};
use crate::kernels::compact;
use crate::kernels::cpu_simd::{Kernel, Simd};
use crate::kernels::prefix_sum::{self, ScanMode};

pub const SHADER: &str = super::wgsl::orb_fast::NAME;
const WG: u64 = 256;
pub const BORDER: usize = 6;

const CX: [i32; 16] = [0, 1, 2, 3, 3, 3, 2, 1, 0, -1, -2, -3, -3, -3, -2, -1];
const CY: [i32; 16] = [-3, -3, -2, -1, 0, 1, 2, 3, 3, 3, 2, 1, 0, -1, -2, -3];

/// A detected corner: pixel position and Harris score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corner {
    pub x: u32,
    pub y: u32,
    pub score: f32,
}

fn check(gray: &[u8], width: u32, height: u32) -> Result<()> {
    if gray.len() != width as usize * height as usize {
        return Err(Error::InvalidArgument(format!(
            "{} pixels for a {width}x{height} image",
            gray.len()
        )));
    }
    Ok(())
}

fn is_fast9(gray: &[u8], w: usize, x: usize, y: usize, t: i32) -> bool {
    let c = gray[y * w + x] as i32;
    let (mut bright, mut dark) = (0u32, 0u32);
    for k in 0..16 {
        let v = gray[(y as i32 + CY[k]) as usize * w + (x as i32 + CX[k]) as usize] as i32;
        if v > c + t {
            bright |= 1 << k;
        }
        if v < c - t {
            dark |= 1 << k;
        }
    }
    let (b2, d2) = (bright | (bright << 16), dark | (dark << 16));
    (0..16).any(|s| {
        let arc = 0x1ffu32 << s;
        b2 & arc == arc || d2 & arc == arc
    })
}

fn harris(gray: &[u8], w: usize, x: usize, y: usize) -> f32 {
    let p = |x: i64, y: i64| gray[y as usize * w + x as usize] as i32;
    let (mut sxx, mut syy, mut sxy) = (0.0f32, 0.0f32, 0.0f32);
    let (x, y) = (x as i64, y as i64);
    for dy in -3..=3i64 {
        for dx in -3..=3i64 {
            let gx = (p(x + dx + 1, y + dy) - p(x + dx - 1, y + dy)) as f32 * 0.5;
            let gy = (p(x + dx, y + dy + 1) - p(x + dx, y + dy - 1)) as f32 * 0.5;
            sxx += gx * gx;
            syy += gy * gy;
            sxy += gx * gy;
        }
    }
    let tr = sxx + syy;
    sxx * syy - sxy * sxy - 0.04 * tr * tr
}

/// CPU reference: the score image (0 = no corner).
pub fn fast_harris_reference(
    gray: &[u8],
    width: u32,
    height: u32,
    threshold: u8,
) -> Result<Vec<f32>> {
    check(gray, width, height)?;
    let (w, h) = (width as usize, height as usize);
    let mut out = vec![0.0f32; w * h];
    out.par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(y, row)| {
            if y < BORDER || y + BORDER >= h {
                return;
            }
            for (x, s) in row.iter_mut().enumerate() {
                if x >= BORDER && x + BORDER < w && is_fast9(gray, w, x, y, threshold as i32) {
                    *s = harris(gray, w, x, y).max(1e-6);
                }
            }
        });
    Ok(out)
}

/// CPU reference: 3x3 non-maximum suppression, ties to the earlier pixel.
pub fn nms_reference(score: &[f32], width: u32, height: u32) -> Vec<f32> {
    let (w, h) = (width as i64, height as i64);
    (0..score.len())
        .map(|i| {
            let s = score[i];
            let (x, y) = (i as i64 % w, i as i64 / w);
            let mut keep = s > 0.0;
            for dy in -1..=1i64 {
                for dx in -1..=1i64 {
                    let (nx, ny) = (x + dx, y + dy);
                    if (dx == 0 && dy == 0) || nx < 0 || ny < 0 || nx >= w || ny >= h {
                        continue;
                    }
                    let o = score[(ny * w + nx) as usize];
                    let earlier = dy < 0 || (dy == 0 && dx < 0);
                    if o > s || (o == s && earlier) {
                        keep = false;
                    }
                }
            }
            if keep {
                s
            } else {
                0.0
            }
        })
        .collect()
}

#[cfg(feature = "conformance")]
fn corners_of(kept: &[f32], width: u32) -> Vec<Corner> {
    kept.iter()
        .enumerate()
        .filter(|(_, &s)| s > 0.0)
        .map(|(i, &s)| Corner {
            x: i as u32 % width,
            y: i as u32 / width,
            score: s,
        })
        .collect()
}

/// Corners after NMS, in row-major order, on whichever device `compute` holds.
pub fn detect(
    compute: &Compute,
    gray: &[u8],
    width: u32,
    height: u32,
    threshold: u8,
) -> Result<Vec<Corner>> {
    match compute {
        Compute::Cpu => detect_cpu(gray, width, height, threshold),
        Compute::Gpu(ctx) => detect_gpu(ctx, gray, width, height, threshold),
    }
}

// ---------- CPU fast path ----------

/// Any run of 9 contiguous circle pixels holds at least two of the four
/// compass pixels (0, 4, 8, 12), so a pixel with fewer than two compass
/// pixels brighter (or darker) than the threshold cannot be a FAST-9
/// corner: most pixels are rejected after four loads instead of sixteen.
fn may_be_fast9(gray: &[u8], w: usize, x: usize, y: usize, t: i32) -> bool {
    let c = gray[y * w + x] as i32;
    let compass = [
        gray[(y - 3) * w + x] as i32,
        gray[y * w + x + 3] as i32,
        gray[(y + 3) * w + x] as i32,
        gray[y * w + x - 3] as i32,
    ];
    let bright = compass.iter().filter(|&&v| v > c + t).count();
    let dark = compass.iter().filter(|&&v| v < c - t).count();
    bright >= 2 || dark >= 2
}

/// Pixels the compass test ([`may_be_fast9`]) examines together: two SSE2
/// vectors, or one AVX2 vector.
const LANES: usize = 32;

/// [`may_be_fast9`] for the `LANES` pixels from (x0, y), as one byte per
/// pixel (nonzero: may be a corner) packed eight to a word. Written as byte
/// arithmetic over whole arrays so that it compiles to a few vector
/// instructions: v > c + t is v - min(c + t, 255) > 0 and v < c - t is
/// max(c - t, 0) - v > 0, both in saturating u8 arithmetic, exactly the
/// i32 tests of [`may_be_fast9`].
#[inline(always)]
fn may_be_fast9_lanes(gray: &[u8], w: usize, x0: usize, y: usize, t: u8) -> [u64; LANES / 8] {
    let at = |o: usize| -> &[u8; LANES] { gray[o..o + LANES].try_into().unwrap() };
    let i = y * w + x0;
    let c = at(i);
    let compass = [at(i - 3 * w), at(i + 3), at(i + 3 * w), at(i - 3)];
    let mut lanes = [0u8; LANES];
    for (k, lane) in lanes.iter_mut().enumerate() {
        let (hi, lo) = (c[k].saturating_add(t), c[k].saturating_sub(t));
        let (mut bright, mut dark) = (0u8, 0u8);
        for v in compass {
            bright += (v[k].saturating_sub(hi) != 0) as u8;
            dark += (lo.saturating_sub(v[k]) != 0) as u8;
        }
        *lane = (bright >= 2) as u8 | (dark >= 2) as u8;
    }
    std::array::from_fn(|k| u64::from_le_bytes(lanes[8 * k..8 * k + 8].try_into().unwrap()))
}

/// The circle's pixels as offsets from the corner (x - 3, y - 3) of its
/// 7x7 box, for an image `w` wide.
fn circle_offsets(w: usize) -> [usize; 16] {
    std::array::from_fn(|k| (CY[k] + 3) as usize * w + (CX[k] + 3) as usize)
}

/// [`is_fast9`] for pixel `i` = y w + x (inside the border), whose circle's
/// box starts at `i - 3 w - 3` = `corner`: the sixteen tests as bit masks
/// (the saturating thresholds of [`may_be_fast9_lanes`]) and the arc search
/// as shifts ([`nine_in_a_row`]).
#[inline(always)]
fn is_fast9_at(gray: &[u8], circle: &[usize; 16], i: usize, corner: usize, t: u8) -> bool {
    let c = gray[i];
    let (hi, lo) = (c.saturating_add(t), c.saturating_sub(t));
    let (mut bright, mut dark) = (0u32, 0u32);
    for (k, &o) in circle.iter().enumerate() {
        let v = gray[corner + o];
        bright |= ((v > hi) as u32) << k;
        dark |= ((v < lo) as u32) << k;
    }
    nine_in_a_row(bright) || nine_in_a_row(dark)
}

/// Whether the 16-bit circular mask has 9 contiguous set bits: a run
/// starts at bit s of the doubled mask b2 where b2 & b2 >> 1 & ... & b2 >> 8
/// has bit s, built up as runs of 2, 4, 8, then 9 bits. A run that starts
/// at bits 16..23 of b2 repeats one that starts at bits 0..7, so this is
/// [`is_fast9`]'s test of the 16 starts.
#[inline(always)]
fn nine_in_a_row(mask: u32) -> bool {
    let b2 = mask | mask << 16;
    let mut runs = b2 & b2 >> 1;
    runs &= runs >> 2;
    runs &= runs >> 4;
    runs & b2 >> 8 != 0
}

/// The FAST-9 corners of one row inside the border, with their Harris
/// scores, in x order: the compass test `LANES` pixels at a time, the full
/// test and Harris for the few pixels that pass it.
struct RowCorners<'a> {
    gray: &'a [u8],
    w: usize,
    y: usize,
    t: u8,
}

impl Kernel for RowCorners<'_> {
    type Output = Vec<(u32, f32)>;

    #[inline(always)]
    fn run(self) -> Vec<(u32, f32)> {
        let RowCorners { gray, w, y, t } = self;
        let mut found = Vec::new();
        let circle = circle_offsets(w);
        let mut keep = |x: usize| {
            let i = y * w + x;
            if is_fast9_at(gray, &circle, i, i - 3 * w - 3, t) {
                found.push((x as u32, harris(gray, w, x, y).max(1e-6)));
            }
        };
        let (start, end) = (BORDER, w - BORDER);
        if end - start < LANES {
            for x in start..end {
                if may_be_fast9(gray, w, x, y, t as i32) {
                    keep(x);
                }
            }
            return found;
        }
        // Groups of LANES from the start, then one that ends at the end and
        // skips the pixels the previous group covered.
        let mut x0 = start;
        loop {
            let from = x0.min(end - LANES);
            let words = may_be_fast9_lanes(gray, w, from, y, t);
            for (k, mut word) in words.into_iter().enumerate() {
                while word != 0 {
                    let lane = word.trailing_zeros() as usize / 8;
                    word &= !(0xff << (8 * lane));
                    let x = from + 8 * k + lane;
                    if x >= x0 {
                        keep(x);
                    }
                }
            }
            x0 += LANES;
            if x0 >= end {
                return found;
            }
        }
    }
}

/// Whether corner (x, s) of row `y` survives [`nms_reference`]'s 3x3
/// suppression, given the corners of rows y - 1, y and y + 1 (each in x
/// order; a row outside the image is empty): no neighbour scores higher,
/// and no earlier neighbour (above, or left) ties.
fn survives(
    above: &[(u32, f32)],
    row: &[(u32, f32)],
    below: &[(u32, f32)],
    x: u32,
    s: f32,
) -> bool {
    fn near(r: &[(u32, f32)], x: u32) -> impl Iterator<Item = (u32, f32)> + '_ {
        let from = r.partition_point(|&(nx, _)| nx + 1 < x);
        r[from..]
            .iter()
            .take_while(move |&&(nx, _)| nx <= x + 1)
            .copied()
    }
    near(above, x).all(|(_, o)| o < s)
        && near(row, x).all(|(nx, o)| nx == x || o < s || (o == s && nx > x))
        && near(below, x).all(|(_, o)| o <= s)
}

/// The corners [`fast_harris_reference`] + [`nms_reference`] find, with the
/// same scores, at a fraction of the cost: the compass test rejects most
/// pixels, many at a time; the full test and Harris run for the rest only;
/// and suppression compares each corner with the corners of its own and
/// the adjacent rows only. `--device auto` runs this wherever there is no
/// hardware GPU, so it is the path most users without one meet.
pub fn detect_cpu(gray: &[u8], width: u32, height: u32, threshold: u8) -> Result<Vec<Corner>> {
    detect_cpu_with(Simd::best(), gray, width, height, threshold)
}

/// [`detect_cpu`] with its loops compiled for `simd` (the same corners on
/// every choice; tests compare them).
pub fn detect_cpu_with(
    simd: Simd,
    gray: &[u8],
    width: u32,
    height: u32,
    threshold: u8,
) -> Result<Vec<Corner>> {
    check(gray, width, height)?;
    let (w, h) = (width as usize, height as usize);
    if w <= 2 * BORDER || h <= 2 * BORDER {
        return Ok(Vec::new());
    }
    // Corners per row, (x, Harris score) in x order; none in the border rows.
    let rows: Vec<Vec<(u32, f32)>> = (0..h)
        .into_par_iter()
        .with_min_len(8)
        .map(|y| {
            if y < BORDER || y + BORDER >= h {
                return Vec::new();
            }
            simd.run(RowCorners {
                gray,
                w,
                y,
                t: threshold,
            })
        })
        .collect();
    let kept: Vec<Vec<Corner>> = (BORDER..h - BORDER)
        .into_par_iter()
        .with_min_len(8)
        .map(|y| {
            let (above, row, below) = (&rows[y - 1], &rows[y], &rows[y + 1]);
            row.iter()
                .filter(|&&(x, s)| survives(above, row, below, x, s))
                .map(|&(x, s)| Corner {
                    x,
                    y: y as u32,
                    score: s,
                })
                .collect()
        })
        .collect();
    Ok(kept.into_iter().flatten().collect())
}

/// Record FAST + Harris and NMS of an image already on the device (`image`:
/// packed grey, four pixels per word); returns (scores, kept scores).
pub fn record_scores(
    batch: &mut Batch<'_>,
    image: &TrackedBuffer,
    width: u32,
    height: u32,
    threshold: u8,
) -> Result<(TrackedBuffer, SegmentedBuffer)> {
    let ctx = batch.ctx();
    let n = width as u64 * height as u64;
    ctx.check_binding(&format!("a {width}x{height} score image"), n * 4)?;
    let fast = ctx.kernel(SHADER, SOURCE, "fast_harris")?;
    let nms = ctx.kernel(SHADER, SOURCE, "nms")?;
    let score = batch.scratch("orb score", n * 4)?;
    let kept = SegmentedBuffer::scratch(batch, "orb kept", n)?;
    if kept.segment_count() != 1 {
        return Err(Error::OverLimit {
            what: "an ORB score image".into(),
            requested: n * 4,
            limit: ctx.segment_elems() * 4,
            limit_name: "max_storage_buffer_binding_size",
        });
    }
    let params = Params {
        width,
        height,
        threshold: threshold as u32,
        _pad: 0,
    };
    let grid = fold_workgroups(
        n.div_ceil(WG),
        ctx.limits().max_compute_workgroups_per_dimension,
    )?;
    batch.dispatch(
        &fast,
        &params,
        &[image.as_entire_binding(), score.as_entire_binding()],
        grid,
    )?;
    batch.dispatch(
        &nms,
        &params,
        &[
            score.as_entire_binding(),
            kept.segment(0).as_entire_binding(),
        ],
        grid,
    )?;
    Ok((score, kept))
}

/// Record detection, suppression and compaction of a packed grey image on
/// the device: the survivors' pixel indices and their scores (f32 bits),
/// and the survivor count (one word).
pub fn record_detect(
    batch: &mut Batch<'_>,
    image: &TrackedBuffer,
    width: u32,
    height: u32,
    threshold: u8,
) -> Result<(SegmentedBuffer, SegmentedBuffer, TrackedBuffer)> {
    let (_score, kept) = record_scores(batch, image, width, height, threshold)?;
    let (offsets, count) = prefix_sum::record(batch, &kept, ScanMode::Predicate)?;
    let indices = compact::record_scatter(batch, None, &kept, &offsets, kept.len())?;
    let scores = compact::record_scatter(batch, Some(&kept), &kept, &offsets, kept.len())?;
    Ok((indices, scores, count))
}

/// [`record_detect`] with the survivors written into words
/// `base .. base + width * height` of two existing arrays (pixel index and
/// score bits), the slices a pyramid's levels share so that `orb_select`
/// takes them all in one dispatch. Returns the one-word survivor count.
#[allow(clippy::too_many_arguments)]
pub fn record_detect_into(
    batch: &mut Batch<'_>,
    image: &TrackedBuffer,
    width: u32,
    height: u32,
    threshold: u8,
    indices: &TrackedBuffer,
    scores: &TrackedBuffer,
    base: u64,
) -> Result<TrackedBuffer> {
    let (_score, kept) = record_scores(batch, image, width, height, threshold)?;
    let (offsets, count) = prefix_sum::record(batch, &kept, ScanMode::Predicate)?;
    let n = kept.len();
    compact::record_scatter_into(batch, None, &kept, &offsets, indices, base, n)?;
    compact::record_scatter_into(batch, Some(&kept), &kept, &offsets, scores, base, n)?;
    Ok(count)
}

/// Corners after NMS: detection, suppression and compaction run on the
/// device and only the survivors come back (index and score of each), with
/// two waits (their count, then exactly them).
pub fn detect_gpu(
    ctx: &GpuContext,
    gray: &[u8],
    width: u32,
    height: u32,
    threshold: u8,
) -> Result<Vec<Corner>> {
    check(gray, width, height)?;
    let n = width as u64 * height as u64;
    if n == 0 {
        return Ok(Vec::new());
    }
    let image = ctx.upload_bytes("orb gray", gray)?;
    let mut batch = ctx.batch("orb_fast detect");
    let (where_kept, score_kept, count) =
        record_detect(&mut batch, &image, width, height, threshold)?;
    let count = batch.read_words(&count, 0, 1);
    let found = batch.finish()?.words(count)[0] as u64;
    if found == 0 {
        return Ok(Vec::new());
    }
    let mut batch = ctx.batch("orb_fast survivors");
    let indices = where_kept.read_prefix(&mut batch, found);
    let scores = score_kept.read_prefix(&mut batch, found);
    let back = batch.finish()?;
    Ok(indices
        .words(&back)
        .into_iter()
        .zip(scores.words(&back))
        .map(|(i, s)| Corner {
            x: i % width,
            y: i / width,
            score: f32::from_bits(s),
        })
        .collect())
}

/// The whole score image before NMS (for the conformance check only).
pub fn scores_gpu(
    ctx: &GpuContext,
    gray: &[u8],
    width: u32,
    height: u32,
    threshold: u8,
) -> Result<Vec<f32>> {
    check(gray, width, height)?;
    let n = width as u64 * height as u64;
    if n == 0 {
        return Ok(Vec::new());
    }
    let image = ctx.upload_bytes("orb gray", gray)?;
    let mut batch = ctx.batch("orb_fast scores");
    let (score, _kept) = record_scores(&mut batch, &image, width, height, threshold)?;
    let slot = batch.read_words(&score, 0, n);
    Ok(batch.finish()?.floats(slot))
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/orb_fast.toml`), built only
/// with the `conformance` feature, which the tests and benches turn on: the
/// release binary carries no test harness.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::kernels::conformance::{case_image, share_of, CaseReport, CaseSpec};

    pub(crate) fn conformance_case(ctx: &GpuContext, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["width", "height", "threshold"])?;
        let w = case.u32_or("width", 64)?;
        let h = case.u32_or("height", 48)?;
        let t = case.u32_or("threshold", 20)?.min(255) as u8;
        let gray: Vec<u8> = if w == 0 || h == 0 {
            Vec::new()
        } else {
            let data = if case.data == "extremes" || case.data == "max" {
                "extremes"
            } else {
                "random"
            };
            let img = case_image(w, h, data, case.seed)?;
            img.pixels.iter().map(|p| (p & 0xff) as u8).collect()
        };
        let got_scores = scores_gpu(ctx, &gray, w, h, t)?;
        let got = detect_gpu(ctx, &gray, w, h, t)?;
        let want_scores = fast_harris_reference(&gray, w, h, t)?;
        let want = corners_of(&nms_reference(&want_scores, w, h), w);
        if case.data == "random" && w as u64 * h as u64 > 1000 && want.is_empty() {
            return Err(Error::InvalidArgument(format!(
                "case '{}' has no corner: it would compare nothing",
                case.name
            )));
        }
        let mut report = CaseReport {
            elements: w as u64 * h as u64,
            compared: want_scores.len() as u64,
            extreme_share: share_of(&gray, |&g| g == 0 || g == 255),
            ..Default::default()
        };
        // Corner decisions are integer tests: exact. Harris sums may differ by
        // f32 rounding (fused multiply-add): 1e-4 relative.
        for (i, (&g, &r)) in got_scores.iter().zip(&want_scores).enumerate() {
            if (g > 0.0) != (r > 0.0) || (g - r).abs() > 1e-4 * r.abs().max(1.0) {
                report.mismatch = Some(format!("pixel {i}: gpu score {g} vs reference {r}"));
                return Ok(report);
            }
        }
        let same =
            got.len() == want.len() && got.iter().zip(&want).all(|(a, b)| a.x == b.x && a.y == b.y);
        if !same {
            report.mismatch = Some(format!(
                "after NMS the gpu keeps {} corners, the reference {}",
                got.len(),
                want.len()
            ));
        }
        Ok(report)
    }
}
