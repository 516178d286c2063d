//! The fast CPU path of `prism`: the same selection as
//! [`super::prism::sweep_reference`] (checked in `tests/cpu_fast_paths.rs`),
//! grouped by a parallel counting sort instead of a BTreeMap. `--device auto`
//! runs it wherever there is no hardware GPU; `cargo bench --bench prism`
//! measures it beside the published numpy script.

use std::sync::atomic::{AtomicU32, Ordering::Relaxed};

use rayon::prelude::*;

use super::prism::*;

//
// The reference's map of vectors is simple but slow (a tree insert per
// point). The fast path computes every point's bin in parallel, groups the
// points by bin with a parallel counting sort (or, when there are far more
// bins than points, a sort of (bin, key)), orders just the first max(ns)
// of each bin by (key, index), in parallel over bins, and marks the
// survivors. Each bin holds the same points as in the reference and keeps
// the same smallest-key ones, so the selection is identical.

/// The points grouped by bin: `runs` are the occupied bins, ascending, and
/// `order` holds every point's index, run after run.
struct Grouped {
    runs: Vec<BinCount>,
    order: Vec<u32>,
}

/// A point as it is ordered inside its bin: by key (keys never tie), with
/// the index in the low half.
fn entry(key: u32, index: u32) -> u64 {
    (key as u64) << 32 | index as u64
}

/// Whether a counting sort over the bin ids pays: its histogram costs O(bins),
/// so it does while there are no more bins than points (q = 8 rgb: 32,768
/// bins) or few bins at all; q = 1 rgb (16.7 M bins) on fewer points sorts.
fn counting_sort_pays(bin_count: u64, points: usize) -> bool {
    bin_count <= (points as u64).max(1 << 16)
}

/// Fast CPU PRISM for several `n` at once (`options.n` is ignored): exactly
/// [`sweep_reference`]'s bins and survivors, on all cores. Options are not
/// validated here; [`sweep`] does that.
pub fn sweep_cpu(rgb: &[[u8; 3]], options: &PrismOptions, ns: &[u32]) -> PrismSelection {
    let seed32 = mix_seed(options.seed);
    let bins = bins_of(rgb, options);
    let mut grouped = if counting_sort_pays(options.bin_count(), rgb.len()) {
        group_by_counting(&bins, options.bin_count() as usize)
    } else {
        group_by_sorting(&bins, seed32)
    };
    let longest = ns.iter().copied().max().unwrap_or(0) as usize;
    order_bin_heads(&mut grouped, longest, seed32);
    let kept = ns
        .iter()
        .map(|&n| survivors(&grouped, n as usize, rgb.len()))
        .collect();
    PrismSelection {
        bins: grouped.runs,
        kept,
    }
}

/// [`bin_of`] of every colour, in parallel. In rgb space through a table
/// per channel (`v / q` times the channel's stride), which is the same sum
/// without three integer divisions per point.
fn bins_of(rgb: &[[u8; 3]], options: &PrismOptions) -> Vec<u32> {
    let (q, space) = (options.q, options.space);
    let points = rgb.par_iter().with_min_len(1 << 14);
    match space {
        ColourSpace::Rgb => {
            let side = options.side();
            let table =
                |stride: u32| -> [u32; 256] { std::array::from_fn(|v| v as u32 / q * stride) };
            let (r, g, b) = (table(side * side), table(side), table(1));
            points
                .map(|&[cr, cg, cb]| r[cr as usize] + g[cg as usize] + b[cb as usize])
                .collect()
        }
        ColourSpace::Chromaticity => points.map(|&c| bin_of(c, q, space)).collect(),
    }
}

/// Group by a counting sort on the bin id, in parallel: each chunk of points
/// counts its bins; a chunk's points of bin b go after those of the earlier
/// chunks, so every chunk writes its own slots and the chunks can scatter at
/// once (through relaxed atomics, which are plain stores, to stay safe).
/// Chunks are capped so that their histograms take no more than the points.
fn group_by_counting(bins: &[u32], bin_count: usize) -> Grouped {
    let chunks = rayon::current_num_threads()
        .min(bins.len() / bin_count.max(1))
        .max(1);
    let chunk_len = bins.len().div_ceil(chunks).max(1);
    let mut cursors: Vec<Vec<u32>> = bins
        .par_chunks(chunk_len)
        .map(|chunk| {
            let mut counts = vec![0u32; bin_count];
            for &b in chunk {
                counts[b as usize] += 1;
            }
            counts
        })
        .collect();
    let mut runs = Vec::new();
    let mut start = 0u32;
    for bin in 0..bin_count {
        let first = start;
        for counts in cursors.iter_mut() {
            (counts[bin], start) = (start, start + counts[bin]);
        }
        if start > first {
            runs.push(BinCount {
                bin: bin as u32,
                points: start - first,
            });
        }
    }
    let order: Vec<AtomicU32> = (0..bins.len()).map(|_| AtomicU32::new(0)).collect();
    bins.par_chunks(chunk_len)
        .zip(cursors.par_iter_mut())
        .enumerate()
        .for_each(|(c, (chunk, next))| {
            for (i, &b) in (c * chunk_len..).zip(chunk) {
                let slot = &mut next[b as usize];
                order[*slot as usize].store(i as u32, Relaxed);
                *slot += 1;
            }
        });
    Grouped {
        runs,
        order: order.into_iter().map(AtomicU32::into_inner).collect(),
    }
}

/// Group by sorting `bin << 32 | key`, for bin ids too many to count: each
/// bin comes out as a run in key order, and the inverse hash gives back
/// every point's index.
fn group_by_sorting(bins: &[u32], seed32: u32) -> Grouped {
    let mut sorted: Vec<u64> = bins
        .par_iter()
        .enumerate()
        .map(|(i, &b)| (b as u64) << 32 | point_key(seed32, i as u32) as u64)
        .collect();
    sorted.par_sort_unstable();
    let mut runs: Vec<BinCount> = Vec::new();
    for &s in &sorted {
        let bin = (s >> 32) as u32;
        match runs.last_mut() {
            Some(run) if run.bin == bin => run.points += 1,
            _ => runs.push(BinCount { bin, points: 1 }),
        }
    }
    let order = sorted
        .par_iter()
        .with_min_len(1 << 14)
        .map(|&s| point_of_key(seed32, s as u32))
        .collect();
    Grouped { runs, order }
}

/// Put the `longest` smallest-key points of every bin first, in key order
/// (a selection, then a sort of just those), in parallel over bins: the
/// first min(n, |bin|) of a bin are then its survivors for every n <=
/// `longest`.
fn order_bin_heads(grouped: &mut Grouped, longest: usize, seed32: u32) {
    if longest == 0 {
        return;
    }
    let mut rest = grouped.order.as_mut_slice();
    let mut runs = Vec::with_capacity(grouped.runs.len());
    for run in &grouped.runs {
        let (this, tail) = rest.split_at_mut(run.points as usize);
        runs.push(this);
        rest = tail;
    }
    runs.into_par_iter()
        .with_min_len(64)
        .for_each_init(Vec::new, |keyed: &mut Vec<u64>, run| {
            keyed.clear();
            keyed.extend(run.iter().map(|&i| entry(point_key(seed32, i), i)));
            let head = longest.min(run.len());
            if run.len() > head {
                keyed.select_nth_unstable(head);
            }
            keyed[..head].sort_unstable();
            for (slot, &e) in run.iter_mut().zip(&keyed[..head]) {
                *slot = e as u32;
            }
        });
}

/// The indices of the first min(n, |bin|) points of every bin, ascending:
/// marked in a flag per point, then collected in index order.
fn survivors(grouped: &Grouped, n: usize, points: usize) -> Vec<u32> {
    let mut keep = vec![false; points];
    let mut start = 0;
    for run in &grouped.runs {
        let len = run.points as usize;
        for &i in &grouped.order[start..start + len.min(n)] {
            keep[i as usize] = true;
        }
        start += len;
    }
    keep.par_iter()
        .enumerate()
        .with_min_len(1 << 16)
        .filter(|&(_, &k)| k)
        .map(|(i, _)| i as u32)
        .collect()
}
