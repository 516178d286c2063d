//! Exclusive prefix sum over u32: host wrapper (`shaders/prefix_sum.wgsl`)
//! and its CPU reference, side by side.
//!
//! Sums wrap modulo 2^32 on both paths. Inputs larger than one storage
//! binding are [`SegmentedBuffer`]s; the block sums are a segmented array too
//! and are scanned by recursion, so the only bound on `n` is u32 indexing.

use super::wgsl::prefix_sum::{Params, SOURCE};
use crate::error::Result;
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, SegmentedBuffer, TrackedBuffer};

pub const SHADER: &str = super::wgsl::prefix_sum::NAME;
const WG: u64 = 256;
/// Elements per thread by default: 4 gives 1024-element blocks, which keeps
/// the block-sum level 1024x smaller than the input.
pub const DEFAULT_ITEMS: u32 = 4;

const FLAG_ADD_BLOCK_OFFSETS: u32 = 1;
const FLAG_WRITE_TOTAL: u32 = 2;

/// What is summed: the values, or a 0/1 predicate of them (`x != 0`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScanMode {
    Raw = 0,
    Predicate = 1,
}

/// CPU reference: `out[i] = sum(in[..i])`, plus the grand total.
pub fn exclusive_scan_reference(values: &[u32], mode: ScanMode) -> (Vec<u32>, u32) {
    let mut out = Vec::with_capacity(values.len());
    let mut acc = 0u32;
    for &x in values {
        out.push(acc);
        let term = match mode {
            ScanMode::Raw => x,
            ScanMode::Predicate => (x != 0) as u32,
        };
        acc = acc.wrapping_add(term);
    }
    (out, acc)
}

/// Scan on whichever device `compute` holds.
pub fn exclusive_scan(
    compute: &Compute,
    values: &[u32],
    mode: ScanMode,
) -> Result<(Vec<u32>, u32)> {
    exclusive_scan_with(compute, values, mode, DEFAULT_ITEMS)
}

/// As [`exclusive_scan`] with `items` (1, 2 or 4) elements per thread.
pub fn exclusive_scan_with(
    compute: &Compute,
    values: &[u32],
    mode: ScanMode,
    items: u32,
) -> Result<(Vec<u32>, u32)> {
    match compute {
        Compute::Cpu => Ok(exclusive_scan_reference(values, mode)),
        Compute::Gpu(ctx) => {
            let input = SegmentedBuffer::from_words(ctx, "scan input", values)?;
            let mut batch = ctx.batch("prefix_sum");
            let (out, total) = record_with(&mut batch, &input, mode, items)?;
            let out_slots = out.read_prefix(&mut batch, out.len());
            let total_slot = batch.read_words(&total, 0, 1);
            let back = batch.finish()?;
            Ok((out_slots.words(&back), back.words(total_slot)[0]))
        }
    }
}

/// Device-resident scan in its own batch (submitted, not waited on):
/// returns the scanned array and a one-word buffer with the total.
pub fn exclusive_scan_gpu(
    ctx: &GpuContext,
    input: &SegmentedBuffer,
    mode: ScanMode,
) -> Result<(SegmentedBuffer, TrackedBuffer)> {
    let mut batch = ctx.batch("prefix_sum");
    let out = record(&mut batch, input, mode)?;
    batch.submit()?;
    Ok(out)
}

/// Record a scan of `input` into `batch`: returns the scanned array and a
/// one-word buffer with the total, both valid once the batch has run.
pub fn record(
    batch: &mut Batch<'_>,
    input: &SegmentedBuffer,
    mode: ScanMode,
) -> Result<(SegmentedBuffer, TrackedBuffer)> {
    record_with(batch, input, mode, DEFAULT_ITEMS)
}

/// As [`record`] with `items` (1, 2 or 4) elements per thread.
pub fn record_with(
    batch: &mut Batch<'_>,
    input: &SegmentedBuffer,
    mode: ScanMode,
    items: u32,
) -> Result<(SegmentedBuffer, TrackedBuffer)> {
    let output = SegmentedBuffer::scratch(batch, "scan output", input.len())?;
    let total = batch.scratch("scan total", 4)?;
    record_into(batch, input, &output, &total, mode, items)?;
    Ok((output, total))
}

/// Record a scan of `input` into caller-owned `output` (at least as long)
/// and `total` (one word), so a caller that scans every pass (the radix
/// sort) reuses its buffers. The block sums are scanned by recursion into
/// the same batch: no host wait at any level.
pub fn record_into(
    batch: &mut Batch<'_>,
    input: &SegmentedBuffer,
    output: &SegmentedBuffer,
    total: &TrackedBuffer,
    mode: ScanMode,
    items: u32,
) -> Result<()> {
    if ![1, 2, 4].contains(&items) {
        return Err(crate::Error::InvalidArgument(format!(
            "prefix sum items per thread must be 1, 2 or 4, got {items}"
        )));
    }
    let ctx = batch.ctx();
    let block_len = WG * items as u64;
    let n = input.len();
    if n == 0 {
        batch.clear(total, 4);
        return Ok(());
    }
    let reduce = ctx.kernel(SHADER, SOURCE, "reduce_blocks")?;
    let scan = ctx.kernel(SHADER, SOURCE, "scan_blocks")?;
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    let num_blocks = n.div_ceil(block_len);
    let blocks_per_segment = input.seg_elems() / block_len;
    let params = |len: u64, block_base: u64, flags: u32| Params {
        n: len as u32,
        block_base: block_base as u32,
        mode: mode as u32,
        flags,
        items,
        _pad0: 0,
        _pad1: 0,
        _pad2: 0,
    };

    // Block offsets: one sum per block, scanned recursively. A single block
    // needs none (its offset is 0), which is where the recursion stops.
    let block_offsets = if num_blocks > 1 {
        let sums = SegmentedBuffer::scratch(batch, "scan block sums", num_blocks)?;
        for s in 0..input.segment_count() {
            let (_, len) = input.segment_range(s);
            let (sum_seg, sum_local) = sums.locate(s as u64 * blocks_per_segment);
            batch.dispatch(
                &reduce,
                &params(len, sum_local, 0),
                &[
                    input.segment(s).as_entire_binding(),
                    sums.segment(sum_seg).as_entire_binding(),
                ],
                fold_workgroups(len.div_ceil(block_len), max_dim)?,
            )?;
        }
        let (scanned, _) = record(batch, &sums, ScanMode::Raw)?;
        Some(scanned)
    } else {
        None
    };

    let dummy = batch.scratch("scan no block offsets", 4)?;
    let last = input.segment_count() - 1;
    for s in 0..input.segment_count() {
        let (_, len) = input.segment_range(s);
        let mut flags = if s == last { FLAG_WRITE_TOTAL } else { 0 };
        let (offsets, local) = match &block_offsets {
            Some(b) => {
                flags |= FLAG_ADD_BLOCK_OFFSETS;
                let (seg, local) = b.locate(s as u64 * blocks_per_segment);
                (b.segment(seg), local)
            }
            None => (&dummy, 0),
        };
        batch.dispatch(
            &scan,
            &params(len, local, flags),
            &[
                input.segment(s).as_entire_binding(),
                output.segment(s).as_entire_binding(),
                offsets.as_entire_binding(),
                total.as_entire_binding(),
            ],
            fold_workgroups(len.div_ceil(block_len), max_dim)?,
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_is_exclusive_and_wraps() {
        let (out, total) = exclusive_scan_reference(&[3, 1, u32::MAX, 2], ScanMode::Raw);
        assert_eq!(out, vec![0, 3, 4, 3]);
        assert_eq!(total, 5);
        let (out, total) = exclusive_scan_reference(&[0, 7, 0, 9], ScanMode::Predicate);
        assert_eq!(out, vec![0, 0, 1, 1]);
        assert_eq!(total, 2);
        assert_eq!(exclusive_scan_reference(&[], ScanMode::Raw), (vec![], 0));
    }
}
