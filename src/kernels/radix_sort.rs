//! Stable key-value radix sort (u32 keys, u32 values): host wrapper
//! (`shaders/radix_sort.wgsl`) and CPU reference.
//!
//! Four bits per pass; `key_bits` limits the passes when keys are known to
//! be small (depth keys, tile ids). Arrays larger than one storage binding
//! are segmented; the per-block histogram must fit one binding, which at 16
//! bins per 4096-element block allows n up to 16x the binding size in bytes.

use super::prefix_sum::{record_into as record_scan_into, ScanMode};
use super::wgsl::radix_sort::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, SegmentedBuffer};

pub const SHADER: &str = super::wgsl::radix_sort::NAME;
const WG: u64 = 256;
const RADIX: u64 = 16;
pub const BITS_PER_PASS: u32 = 4;
/// Tiles of 256 per workgroup by default: 4096 elements per block keeps the
/// histogram small (n/64 bytes) and amortises each block's offsets.
pub const DEFAULT_TILES: u32 = 16;

/// Words of one of the two histograms (counts and their offsets) a sort of
/// `n` keys with the default options allocates (the memory planner's figure).
pub fn histogram_words(n: u64) -> u64 {
    RADIX * n.div_ceil(WG * DEFAULT_TILES as u64)
}

#[derive(Debug, Clone, Copy)]
pub struct SortOptions {
    /// Only the low `key_bits` bits of each key are sorted on (1..=32).
    pub key_bits: u32,
    /// Tiles per workgroup: 1, 2, 4, 8 or 16.
    pub tiles: u32,
}

impl Default for SortOptions {
    fn default() -> Self {
        SortOptions {
            key_bits: 32,
            tiles: DEFAULT_TILES,
        }
    }
}

fn key_mask(bits: u32) -> u32 {
    if bits >= 32 {
        u32::MAX
    } else {
        (1u32 << bits) - 1
    }
}

/// CPU reference: a stable sort of (key, value) pairs by `key & mask`.
pub fn sort_pairs_reference(
    keys: &[u32],
    values: &[u32],
    options: SortOptions,
) -> (Vec<u32>, Vec<u32>) {
    let passes = options.key_bits.div_ceil(BITS_PER_PASS).max(1);
    let mask = key_mask(passes * BITS_PER_PASS);
    let mut pairs: Vec<(u32, u32)> = keys.iter().copied().zip(values.iter().copied()).collect();
    pairs.sort_by_key(|&(k, _)| k & mask); // std's sort_by_key is stable
    pairs.into_iter().unzip()
}

fn validate(keys: usize, values: usize, options: SortOptions) -> Result<()> {
    if keys != values {
        return Err(Error::InvalidArgument(format!(
            "radix sort of {keys} keys with {values} values"
        )));
    }
    if !(1..=32).contains(&options.key_bits) {
        return Err(Error::InvalidArgument(format!(
            "key_bits must be in 1..=32, got {}",
            options.key_bits
        )));
    }
    if ![1, 2, 4, 8, 16].contains(&options.tiles) {
        return Err(Error::InvalidArgument(format!(
            "tiles per workgroup must be 1, 2, 4, 8 or 16, got {}",
            options.tiles
        )));
    }
    if keys as u64 > u32::MAX as u64 {
        return Err(Error::InvalidArgument(format!(
            "radix sort indexes with u32: {keys} elements is too many"
        )));
    }
    Ok(())
}

pub fn sort_pairs(
    compute: &Compute,
    keys: &[u32],
    values: &[u32],
    options: SortOptions,
) -> Result<(Vec<u32>, Vec<u32>)> {
    validate(keys.len(), values.len(), options)?;
    match compute {
        Compute::Cpu => Ok(sort_pairs_reference(keys, values, options)),
        Compute::Gpu(ctx) => {
            let k = SegmentedBuffer::from_words(ctx, "sort keys", keys)?;
            let v = SegmentedBuffer::from_words(ctx, "sort values", values)?;
            let mut batch = ctx.batch("radix_sort");
            let (k, v) = record(&mut batch, k, v, options)?;
            let ks = k.read_prefix(&mut batch, k.len());
            let vs = v.read_prefix(&mut batch, v.len());
            let back = batch.finish()?;
            Ok((ks.words(&back), vs.words(&back)))
        }
    }
}

/// Device-resident sort in its own batch (submitted, not waited on);
/// consumes the inputs (they become ping-pong buffers).
pub fn sort_pairs_gpu(
    ctx: &GpuContext,
    keys: SegmentedBuffer,
    values: SegmentedBuffer,
    options: SortOptions,
) -> Result<(SegmentedBuffer, SegmentedBuffer)> {
    let mut batch = ctx.batch("radix_sort");
    let out = record(&mut batch, keys, values, options)?;
    batch.submit()?;
    Ok(out)
}

/// Record every pass of the sort into `batch`: per 4-bit pass a histogram,
/// a scan of it (recursive, same batch) and a scatter, with the histogram,
/// its scan and the ping-pong arrays allocated once for all passes.
pub fn record(
    batch: &mut Batch<'_>,
    keys: SegmentedBuffer,
    values: SegmentedBuffer,
    options: SortOptions,
) -> Result<(SegmentedBuffer, SegmentedBuffer)> {
    record_reserving(batch, keys, values, options, 0)
}

/// As [`record`], its scratch (histograms, ping-pong arrays) allocated for
/// `reserve` keys when that is more than the keys given (see
/// `Batch::scratch_reserving`: the rasterizer's tile sort, whose length
/// changes every view).
pub fn record_reserving(
    batch: &mut Batch<'_>,
    keys: SegmentedBuffer,
    values: SegmentedBuffer,
    options: SortOptions,
    reserve: u64,
) -> Result<(SegmentedBuffer, SegmentedBuffer)> {
    validate(keys.len() as usize, values.len() as usize, options)?;
    let ctx = batch.ctx();
    let n = keys.len();
    if n <= 1 {
        return Ok((keys, values));
    }
    let block_len = WG * options.tiles as u64;
    let num_blocks = n.div_ceil(block_len);
    let hist_len = RADIX * num_blocks;
    if hist_len > ctx.segment_elems() {
        return Err(Error::OverLimit {
            what: format!("the radix-sort histogram of {n} keys"),
            requested: hist_len * 4,
            limit: ctx.segment_elems() * 4,
            limit_name: "max_storage_buffer_binding_size",
        });
    }
    let histogram = ctx.kernel(SHADER, SOURCE, "histogram")?;
    let scatter = ctx.kernel(SHADER, SOURCE, "scatter")?;
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    let blocks_per_segment = keys.seg_elems() / block_len;
    let hist_reserve = RADIX * reserve.div_ceil(block_len);
    let hist = SegmentedBuffer::scratch_reserving(batch, "sort histogram", hist_len, hist_reserve)?;
    let offsets =
        SegmentedBuffer::scratch_reserving(batch, "sort digit offsets", hist_len, hist_reserve)?;
    let offsets_total = batch.scratch("sort histogram total", 4)?;
    let mut src = (keys, values);
    let mut dst = (
        SegmentedBuffer::scratch_reserving(batch, "sort keys alt", n, reserve)?,
        SegmentedBuffer::scratch_reserving(batch, "sort values alt", n, reserve)?,
    );
    let passes = options.key_bits.div_ceil(BITS_PER_PASS);
    for pass in 0..passes {
        let shift = pass * BITS_PER_PASS;
        let params_for = |s: usize, len: u64, dst_start: u64, dst_len: u64| Params {
            n: len as u32,
            block_base: (s as u64 * blocks_per_segment) as u32,
            num_blocks: num_blocks as u32,
            shift,
            tiles: options.tiles,
            dst_start: dst_start as u32,
            dst_len: dst_len as u32,
            _pad: 0,
        };
        for s in 0..src.0.segment_count() {
            let (_, len) = src.0.segment_range(s);
            batch.dispatch(
                &histogram,
                &params_for(s, len, 0, 0),
                &[
                    src.0.segment(s).as_entire_binding(),
                    hist.segment(0).as_entire_binding(),
                ],
                fold_workgroups(len.div_ceil(block_len), max_dim)?,
            )?;
        }
        record_scan_into(
            batch,
            &hist,
            &offsets,
            &offsets_total,
            ScanMode::Raw,
            crate::kernels::prefix_sum::DEFAULT_ITEMS,
        )?;
        for s in 0..src.0.segment_count() {
            let (_, len) = src.0.segment_range(s);
            for d in 0..dst.0.segment_count() {
                let (dst_start, dst_len) = dst.0.segment_range(d);
                batch.dispatch(
                    &scatter,
                    &params_for(s, len, dst_start, dst_len),
                    &[
                        src.0.segment(s).as_entire_binding(),
                        offsets.segment(0).as_entire_binding(),
                        src.1.segment(s).as_entire_binding(),
                        dst.0.segment(d).as_entire_binding(),
                        dst.1.segment(d).as_entire_binding(),
                    ],
                    fold_workgroups(len.div_ceil(block_len), max_dim)?,
                )?;
            }
        }
        std::mem::swap(&mut src, &mut dst);
    }
    Ok(src)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_is_stable_and_respects_key_bits() {
        let keys = [0x15, 0x05, 0x13, 0x05];
        let vals = [0, 1, 2, 3];
        let (k, v) = sort_pairs_reference(&keys, &vals, SortOptions::default());
        assert_eq!(k, vec![0x05, 0x05, 0x13, 0x15]);
        assert_eq!(v, vec![1, 3, 2, 0]);
        let (_, v) = sort_pairs_reference(
            &keys,
            &vals,
            SortOptions {
                key_bits: 4,
                tiles: 16,
            },
        );
        // Only the low nibble counts: 5, 5, 3, 5 -> 3 first, then stable 5s.
        assert_eq!(v, vec![2, 0, 1, 3]);
    }
}
