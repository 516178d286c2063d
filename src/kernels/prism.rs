//! PRISM, colour-stratified downsampling: host wrapper (`shaders/prism.wgsl`)
//! and CPU reference, side by side.
//!
//! Every point falls in one colour bin: in `rgb` space the bin of an 8-bit
//! colour is `(r / q, g / q, b / q)`; in `chromaticity` space it is
//! `(cr / q, cg / q)` with `cr = floor(255 r / (r + g + b))` (likewise `cg`),
//! and black (`r + g + b = 0`) has a bin of its own. At most `n` points are
//! kept per bin: point `i` gets the seeded key [`point_key`]`(mix_seed(seed), i)`
//! and each bin keeps its `n` points with the smallest `(key, i)` (the key is
//! a bijection of `i`, so keys never tie). Survivors keep their original order.
//!
//! GPU path: `bin_keys` writes each point's bin and key and counts the bins
//! (atomic histogram); `radix_sort` sorts by key carrying the bin, then stably
//! by bin carrying the key, so each bin is a run in key order; `prefix_sum`
//! of the histogram gives each run's start; `mark_survivors` flags the sorted
//! positions whose rank inside their run is below `n`, at the original index
//! recovered from the key by the inverse hash; `compact` (indices mode)
//! returns the flagged indices in order. A sweep over several `n` repeats
//! only the last two steps.
//!
//! CPU: [`sweep`] on `Compute::Cpu` runs [`sweep_cpu`] (a parallel counting
//! sort by bin); [`sweep_reference`] stays the plain reference that the
//! conformance cases and the fast path are checked against.

use super::wgsl::prism::{Params, SOURCE};
use std::collections::BTreeMap;

use serde::Serialize;

use super::prefix_sum::ScanMode;
pub use super::prism_cpu::sweep_cpu;
use super::radix_sort::SortOptions;
use super::{compact, prefix_sum, radix_sort};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Compute, GpuContext, SegmentedBuffer};

pub const SHADER: &str = super::wgsl::prism::NAME;
const WG: u64 = 64;
/// Largest bin width in 8-bit levels (two bins per channel).
pub const MAX_QUANT: u32 = 128;

/// The colour coordinates that are binned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ColourSpace {
    /// 3-D bins of (r, g, b) / q.
    #[default]
    Rgb,
    /// 2-D bins of the 8-bit chromaticity (r, g) / (r + g + b), divided by
    /// q; black in a bin of its own.
    Chromaticity,
}

impl ColourSpace {
    pub fn name(self) -> &'static str {
        match self {
            ColourSpace::Rgb => "rgb",
            ColourSpace::Chromaticity => "chromaticity",
        }
    }
}

impl std::str::FromStr for ColourSpace {
    type Err = Error;
    fn from_str(s: &str) -> Result<ColourSpace> {
        match s {
            "rgb" => Ok(ColourSpace::Rgb),
            "chromaticity" => Ok(ColourSpace::Chromaticity),
            other => Err(Error::InvalidArgument(format!(
                "colour space must be rgb or chromaticity, got '{other}'"
            ))),
        }
    }
}

/// How colours are binned and which points a bin keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct PrismOptions {
    /// Points kept per bin, at least 1.
    pub n: u32,
    /// Bin width in 8-bit levels, 1..=128 (1: exact 8-bit colour).
    pub q: u32,
    pub space: ColourSpace,
    pub seed: u64,
}

impl Default for PrismOptions {
    fn default() -> Self {
        PrismOptions {
            n: 10,
            q: 1,
            space: ColourSpace::Rgb,
            seed: 0,
        }
    }
}

impl PrismOptions {
    /// `n >= 1` and `q` in 1..=128.
    pub fn validate(&self) -> Result<()> {
        validate_n(self.n)?;
        validate_binning(self.q)
    }

    /// Bins per channel (or per chromaticity coordinate).
    pub fn side(&self) -> u32 {
        255 / self.q.max(1) + 1
    }

    /// Number of bin ids: side³ for rgb, side² + 1 (black) for chromaticity.
    pub fn bin_count(&self) -> u64 {
        let s = self.side() as u64;
        match self.space {
            ColourSpace::Rgb => s * s * s,
            ColourSpace::Chromaticity => s * s + 1,
        }
    }

    /// Bits of the largest bin id (what the sort by bin sorts on).
    pub fn bin_bits(&self) -> u32 {
        (32 - (self.bin_count() as u32 - 1).leading_zeros()).max(1)
    }
}

fn validate_n(n: u32) -> Result<()> {
    if n == 0 {
        return Err(Error::InvalidArgument(
            "PRISM n (points kept per colour bin) must be at least 1, got 0".into(),
        ));
    }
    Ok(())
}

fn validate_binning(q: u32) -> Result<()> {
    if !(1..=MAX_QUANT).contains(&q) {
        return Err(Error::InvalidArgument(format!(
            "PRISM q (bin width in 8-bit levels) must be in 1..={MAX_QUANT}, got {q}"
        )));
    }
    Ok(())
}

fn validate_points(points: usize) -> Result<()> {
    if points as u64 > u32::MAX as u64 {
        return Err(Error::InvalidArgument(format!(
            "PRISM indexes points with u32: {points} points is too many"
        )));
    }
    Ok(())
}

// ---------- the hash, shared with the shader ----------

/// Chris Wellons' `lowbias32`, a bijection of u32 (same as the shader's).
pub fn lowbias32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// The exact inverse of [`lowbias32`].
pub fn lowbias32_inverse(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x4302_1123);
    x ^= (x >> 15) ^ (x >> 30);
    x = x.wrapping_mul(0x1d69_e2a5);
    x ^= x >> 16;
    x
}

/// The 32-bit seed the keys use, from the 64-bit user seed.
pub fn mix_seed(seed: u64) -> u32 {
    lowbias32(seed as u32 ^ lowbias32((seed >> 32) as u32 ^ 0x9e37_79b9))
}

/// The key of point `i`: `lowbias32(lowbias32(i) ^ seed32)`.
pub fn point_key(seed32: u32, i: u32) -> u32 {
    lowbias32(lowbias32(i) ^ seed32)
}

/// The point whose key is `key` (the inverse of [`point_key`]).
pub fn point_of_key(seed32: u32, key: u32) -> u32 {
    lowbias32_inverse(lowbias32_inverse(key) ^ seed32)
}

/// The bin id of a colour (same arithmetic as the shader's `bin_of`).
pub fn bin_of(rgb: [u8; 3], q: u32, space: ColourSpace) -> u32 {
    let [r, g, b] = rgb.map(u32::from);
    let side = 255 / q + 1;
    match space {
        ColourSpace::Rgb => ((r / q) * side + g / q) * side + b / q,
        ColourSpace::Chromaticity => {
            let sum = r + g + b;
            if sum == 0 {
                return side * side;
            }
            let cr = 255 * r / sum;
            let cg = 255 * g / sum;
            (cr / q) * side + cg / q
        }
    }
}

/// What a bin id stands for, for tables: the lower edges of the bin in
/// 8-bit levels (r, g, b; or cr, cg and `None` for the black bin).
pub fn bin_lower_edges(bin: u32, q: u32, space: ColourSpace) -> Option<Vec<u32>> {
    let side = 255 / q + 1;
    match space {
        ColourSpace::Rgb => Some(vec![
            bin / (side * side) * q,
            bin / side % side * q,
            bin % side * q,
        ]),
        ColourSpace::Chromaticity if bin == side * side => None,
        ColourSpace::Chromaticity => Some(vec![bin / side * q, bin % side * q]),
    }
}

/// Colours packed for the device: `r | g << 8 | b << 16`.
pub fn pack_rgb(rgb: &[[u8; 3]]) -> Vec<u32> {
    rgb.iter()
        .map(|&[r, g, b]| r as u32 | (g as u32) << 8 | (b as u32) << 16)
        .collect()
}

// ---------- results ----------

/// One occupied bin.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct BinCount {
    pub bin: u32,
    pub points: u32,
}

/// The bins and, per requested `n`, the survivors.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PrismSelection {
    /// Occupied bins, ascending by id.
    pub bins: Vec<BinCount>,
    /// `kept[k]`: indices of the points kept with `ns[k]` per bin, ascending.
    pub kept: Vec<Vec<u32>>,
}

/// Σ over bins of min(|bin|, n): how many points PRISM keeps.
pub fn expected_kept(bins: &[BinCount], n: u32) -> u64 {
    bins.iter().map(|b| b.points.min(n) as u64).sum()
}

// ---------- CPU reference ----------

/// CPU reference for several `n` at once (`options.n` is ignored): group
/// the points by bin, order each bin by (key, index), keep its first `n`.
pub fn sweep_reference(rgb: &[[u8; 3]], options: &PrismOptions, ns: &[u32]) -> PrismSelection {
    let seed32 = mix_seed(options.seed);
    let mut by_bin: BTreeMap<u32, Vec<(u32, u32)>> = BTreeMap::new();
    for (i, &colour) in rgb.iter().enumerate() {
        let i = i as u32;
        by_bin
            .entry(bin_of(colour, options.q, options.space))
            .or_default()
            .push((point_key(seed32, i), i));
    }
    for members in by_bin.values_mut() {
        members.sort_unstable();
    }
    let bins = by_bin
        .iter()
        .map(|(&bin, members)| BinCount {
            bin,
            points: members.len() as u32,
        })
        .collect();
    let kept = ns
        .iter()
        .map(|&n| {
            let mut kept: Vec<u32> = by_bin
                .values()
                .flat_map(|members| members.iter().take(n as usize).map(|&(_, i)| i))
                .collect();
            kept.sort_unstable();
            kept
        })
        .collect();
    PrismSelection { bins, kept }
}

/// CPU reference: the indices kept with `options.n` per bin, ascending.
pub fn select_reference(rgb: &[[u8; 3]], options: &PrismOptions) -> Vec<u32> {
    sweep_reference(rgb, options, &[options.n])
        .kept
        .pop()
        .unwrap_or_default()
}

// ---------- entry points ----------

/// The indices PRISM keeps with `options`, ascending, on either device.
pub fn select(compute: &Compute, rgb: &[[u8; 3]], options: &PrismOptions) -> Result<Vec<u32>> {
    let mut s = sweep(compute, rgb, options, &[options.n])?;
    Ok(s.kept.pop().unwrap_or_default())
}

/// Bins and survivors for every `n` in `ns` (`options.n` is ignored), on
/// either device. Binning and sorting are done once for all of them.
pub fn sweep(
    compute: &Compute,
    rgb: &[[u8; 3]],
    options: &PrismOptions,
    ns: &[u32],
) -> Result<PrismSelection> {
    validate_binning(options.q)?;
    ns.iter().try_for_each(|&n| validate_n(n))?;
    validate_points(rgb.len())?;
    match compute {
        Compute::Cpu => Ok(sweep_cpu(rgb, options, ns)),
        Compute::Gpu(ctx) => {
            let colours = SegmentedBuffer::from_words(ctx, "prism colours", &pack_rgb(rgb))?;
            sweep_gpu(ctx, &colours, options, ns)
        }
    }
}

/// Device-resident PRISM over packed colours ([`pack_rgb`]); see the module docs.
pub fn sweep_gpu(
    ctx: &GpuContext,
    colours: &SegmentedBuffer,
    options: &PrismOptions,
    ns: &[u32],
) -> Result<PrismSelection> {
    validate_binning(options.q)?;
    ns.iter().try_for_each(|&n| validate_n(n))?;
    validate_points(colours.len() as usize)?;
    let points = colours.len();
    if points == 0 {
        return Ok(PrismSelection {
            bins: Vec::new(),
            kept: vec![Vec::new(); ns.len()],
        });
    }
    let num_bins = options.bin_count();
    let what = format!(
        "the PRISM histogram of {num_bins} {} bins (q = {})",
        options.space.name(),
        options.q
    );
    ctx.check_binding(&what, num_bins * 4)?;
    if num_bins > ctx.segment_elems() {
        return Err(Error::OverLimit {
            what,
            requested: num_bins * 4,
            limit: ctx.segment_elems() * 4,
            limit_name: "max_storage_buffer_binding_size",
        });
    }

    let kernel = |entry: &'static str| ctx.kernel(SHADER, SOURCE, entry);
    let bin_keys = kernel("bin_keys")?;
    let run_heads = kernel("run_heads")?;
    let run_rank = kernel("run_rank")?;
    let mark = kernel("mark_survivors")?;
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    let seed32 = mix_seed(options.seed);
    let params =
        |n: u64, start: u64, dst_start: u64, dst_len: u64, keep: u32, segment: usize| Params {
            n: n as u32,
            start: start as u32,
            dst_start: dst_start as u32,
            dst_len: dst_len as u32,
            quant: options.q,
            space: options.space as u32,
            seed: seed32,
            keep,
            segment: segment as u32,
            _pad0: 0,
            _pad1: 0,
            _pad2: 0,
        };
    let groups = |len: u64| fold_workgroups(len.div_ceil(WG), max_dim);

    // Batch 1: bins and keys, the two sorts, the runs and every position's
    // rank in its run; only the number of runs comes back.
    let mut batch = ctx.batch("prism runs");
    let keys = SegmentedBuffer::scratch(&mut batch, "prism keys", points)?;
    let bins = SegmentedBuffer::scratch(&mut batch, "prism bins", points)?;
    for s in 0..colours.segment_count() {
        let (start, len) = colours.segment_range(s);
        batch.dispatch(
            &bin_keys,
            &params(len, start, 0, 0, 0, s),
            &[
                colours.segment(s).as_entire_binding(),
                keys.segment(s).as_entire_binding(),
                bins.segment(s).as_entire_binding(),
            ],
            groups(len)?,
        )?;
    }
    let (keys, bins) = radix_sort::record(&mut batch, keys, bins, SortOptions::default())?;
    let (bins, keys) = radix_sort::record(
        &mut batch,
        bins,
        keys,
        SortOptions {
            key_bits: options.bin_bits(),
            ..SortOptions::default()
        },
    )?;
    // The previous segment's last bin, for each segment's first comparison.
    let boundary = batch.scratch("prism segment boundaries", bins.segment_count() as u64 * 4)?;
    for s in 1..bins.segment_count() {
        let (_, len) = bins.segment_range(s - 1);
        batch.copy(
            bins.segment(s - 1),
            (len - 1) * 4,
            &boundary,
            s as u64 * 4,
            4,
        );
    }
    let heads = SegmentedBuffer::scratch(&mut batch, "prism run heads", points)?;
    for s in 0..bins.segment_count() {
        let (start, len) = bins.segment_range(s);
        batch.dispatch(
            &run_heads,
            &params(len, start, 0, 0, 0, s),
            &[
                bins.segment(s).as_entire_binding(),
                boundary.as_entire_binding(),
                heads.segment(s).as_entire_binding(),
            ],
            groups(len)?,
        )?;
    }
    let (head_offsets, runs) = prefix_sum::record(&mut batch, &heads, ScanMode::Predicate)?;
    // There are at most as many runs as bins, which fit one segment (checked above).
    let capacity = num_bins.min(points);
    let run_starts = compact::record_scatter(&mut batch, None, &heads, &head_offsets, capacity)?;
    let run_bins =
        compact::record_scatter(&mut batch, Some(&bins), &heads, &head_offsets, capacity)?;
    let ranks = SegmentedBuffer::scratch(&mut batch, "prism ranks", points)?;
    for s in 0..bins.segment_count() {
        let (start, len) = bins.segment_range(s);
        batch.dispatch(
            &run_rank,
            &params(len, start, 0, 0, 0, s),
            &[
                heads.segment(s).as_entire_binding(),
                head_offsets.segment(s).as_entire_binding(),
                run_starts.segment(0).as_entire_binding(),
                ranks.segment(s).as_entire_binding(),
            ],
            groups(len)?,
        )?;
    }
    let runs_slot = batch.read_words(&runs, 0, 1);
    let occupied = batch.finish()?.words(runs_slot)[0] as u64;
    drop((heads, head_offsets, boundary));

    // Batch 2: the occupied bins (each run's start and bin).
    let mut batch = ctx.batch("prism bins");
    let starts_read = run_starts.read_prefix(&mut batch, occupied);
    let bins_read = run_bins.read_prefix(&mut batch, occupied);
    let back = batch.finish()?;
    let starts = starts_read.words(&back);
    let run_bin_ids = bins_read.words(&back);
    let occupied: Vec<BinCount> = run_bin_ids
        .iter()
        .enumerate()
        .map(|(r, &bin)| {
            let end = starts.get(r + 1).map_or(points as u32, |&e| e);
            BinCount {
                bin,
                points: end - starts[r],
            }
        })
        .collect();
    drop((run_starts, run_bins));

    // Batch 3: per n, flag ranks < n at the original index and compact the
    // flags into exactly Σ min(|bin|, n) slots; all lists come back at once.
    let mut batch = ctx.batch("prism survivors");
    let flags = SegmentedBuffer::scratch(&mut batch, "prism survivor flags", points)?;
    let mut lists = Vec::with_capacity(ns.len());
    let mut keep_alive = Vec::with_capacity(ns.len());
    for &n in ns {
        for s in 0..flags.segment_count() {
            let (_, len) = flags.segment_range(s);
            batch.clear(flags.segment(s), len * 4);
        }
        for s in 0..keys.segment_count() {
            let (start, len) = keys.segment_range(s);
            for d in 0..flags.segment_count() {
                let (dst_start, dst_len) = flags.segment_range(d);
                batch.dispatch(
                    &mark,
                    &params(len, start, dst_start, dst_len, n, s),
                    &[
                        keys.segment(s).as_entire_binding(),
                        flags.segment(d).as_entire_binding(),
                        ranks.segment(s).as_entire_binding(),
                    ],
                    groups(len)?,
                )?;
            }
        }
        let kept = expected_kept(&occupied, n);
        let (offsets, _) = prefix_sum::record(&mut batch, &flags, ScanMode::Predicate)?;
        let list = compact::record_scatter(&mut batch, None, &flags, &offsets, kept)?;
        lists.push(list.read_prefix(&mut batch, kept));
        keep_alive.push(list);
    }
    let back = batch.finish()?;
    drop(keep_alive);
    Ok(PrismSelection {
        bins: occupied,
        kept: lists.iter().map(|l| l.words(&back)).collect(),
    })
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/prism.toml`), built only
/// with the `conformance` feature, which the tests and benches turn on: the
/// release binary carries no test harness.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use std::sync::Arc;

    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec};

    /// The colours of a conformance case: `random` (24-bit, or drawn from a
    /// `palette` of K random colours so that bins overflow), `extremes` (each
    /// channel 0 or 255: eight giant bins, black included), `max` (all white:
    /// one giant bin) or `zeros` (all black).
    fn case_colours(case: &CaseSpec) -> Result<Vec<[u8; 3]>> {
        let words = random_words(case.n, case.seed);
        let rgb = |w: u32| [w as u8, (w >> 8) as u8, (w >> 16) as u8];
        Ok(match case.data.as_str() {
            "random" => match case.u32_or("palette", 0)? {
                0 => words.iter().map(|&w| rgb(w)).collect(),
                k => {
                    let pool = random_words(k as u64, case.seed ^ 0x9A1E_77E5);
                    words.iter().map(|&w| rgb(pool[(w % k) as usize])).collect()
                }
            },
            "extremes" => words
                .iter()
                .map(|&w| [0, 1, 2].map(|c| if w >> c & 1 == 1 { 255 } else { 0 }))
                .collect(),
            "max" => vec![[255; 3]; case.n as usize],
            "zeros" => vec![[0; 3]; case.n as usize],
            other => {
                return Err(Error::InvalidArgument(format!(
                    "prism: unknown data '{other}'"
                )))
            }
        })
    }

    /// One `kernels-spec/prism.toml` case: GPU bins and survivors vs the reference.
    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["keep", "q", "space", "palette"])?;
        let colours = case_colours(case)?;
        let options = PrismOptions {
            n: case.u32_or("keep", 10)?,
            q: case.u32_or("q", 1)?,
            space: case.str_or("space", "rgb")?.parse()?,
            seed: case.seed,
        };
        let got = sweep(&Compute::Gpu(ctx.clone()), &colours, &options, &[options.n])?;
        let want = sweep_reference(&colours, &options, &[options.n]);
        let mut mismatch = None;
        if got.bins != want.bins {
            let at = got
                .bins
                .iter()
                .zip(&want.bins)
                .position(|(a, b)| a != b)
                .unwrap_or(got.bins.len().min(want.bins.len()));
            mismatch = Some(format!(
                "bins: gpu has {} occupied, reference {}; first difference at {at}: gpu {:?} != reference {:?}",
                got.bins.len(),
                want.bins.len(),
                got.bins.get(at),
                want.bins.get(at)
            ));
        }
        let (g, w) = (&got.kept[0], &want.kept[0]);
        let expected = expected_kept(&want.bins, options.n);
        if mismatch.is_none() && w.len() as u64 != expected {
            mismatch = Some(format!(
                "reference kept {} points, not Σ min(|bin|, n) = {expected}",
                w.len()
            ));
        }
        if mismatch.is_none() && g != w {
            mismatch = Some(if g.len() != w.len() {
                format!("gpu kept {} points, reference {}", g.len(), w.len())
            } else {
                let i = g.iter().zip(w).position(|(a, b)| a != b).unwrap_or(0);
                format!(
                    "survivor {i}: gpu point {} != reference point {}",
                    g[i], w[i]
                )
            });
        }
        // Extremes: channels at 0 or 255 (bins at the corners of the colour cube).
        let channels: Vec<u8> = colours.iter().flatten().copied().collect();
        Ok(CaseReport {
            elements: case.n,
            compared: (w.len() + want.bins.len()) as u64,
            mismatch,
            extreme_share: share_of(&channels, |&c| c == 0 || c == 255),
            ..Default::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::conformance::random_words;

    #[test]
    fn the_hash_inverts_exactly() {
        for x in random_words(100_000, 3).into_iter().chain([0, 1, u32::MAX]) {
            assert_eq!(lowbias32_inverse(lowbias32(x)), x);
            let s = mix_seed(x as u64 * 7);
            assert_eq!(point_of_key(s, point_key(s, x)), x);
        }
    }

    #[test]
    fn bins_follow_the_definition() {
        let rgb = ColourSpace::Rgb;
        let chroma = ColourSpace::Chromaticity;
        assert_eq!(bin_of([1, 2, 3], 1, rgb), (256 + 2) * 256 + 3);
        assert_eq!(bin_of([255, 255, 255], 128, rgb), 7);
        assert_eq!(bin_of([0, 0, 0], 4, chroma), 64 * 64);
        // Grey of any level is chromaticity (85, 85).
        assert_eq!(bin_of([9, 9, 9], 1, chroma), 85 * 256 + 85);
        assert_eq!(bin_of([200, 200, 200], 1, chroma), 85 * 256 + 85);
        let opts = PrismOptions {
            q: 1,
            ..Default::default()
        };
        assert_eq!((opts.bin_count(), opts.bin_bits()), (1 << 24, 24));
        assert_eq!(bin_lower_edges(bin_of([17, 40, 255], 16, rgb), 16, rgb), {
            Some(vec![16, 32, 240])
        });
        assert_eq!(bin_lower_edges(64 * 64, 4, chroma), None);
    }

    #[test]
    fn reference_keeps_at_most_n_per_bin() {
        let colours = vec![[1, 1, 1], [2, 2, 2], [1, 1, 1], [1, 1, 1], [2, 2, 2]];
        let opts = PrismOptions {
            n: 2,
            ..Default::default()
        };
        let s = sweep_reference(&colours, &opts, &[1, 2, 3]);
        assert_eq!(s.bins.len(), 2);
        assert_eq!(s.kept[0].len(), 2);
        assert_eq!(s.kept[1].len(), 4);
        assert_eq!(s.kept[2], vec![0, 1, 2, 3, 4]);
    }
}
