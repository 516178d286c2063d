//! Stream compaction by flags: host wrapper (`shaders/compact.wgsl`) and CPU
//! reference. `compact` keeps `values[i]` where `flags[i] != 0`, in order;
//! `compact_indices` returns `global_from_compact`, the source index of each
//! kept element. Both scan the flags with the prefix-sum kernel first.

use super::prefix_sum::{record as exclusive_scan_record, ScanMode};
use super::wgsl::compact::{Params, SOURCE};
use crate::error::Result;
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, SegmentedBuffer, TrackedBuffer};

pub const SHADER: &str = super::wgsl::compact::NAME;
const WG: u64 = 256;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Emit {
    Values = 0,
    Indices = 1,
}

/// CPU reference: the kept values, in order.
pub fn compact_reference(values: &[u32], flags: &[u32]) -> Vec<u32> {
    values
        .iter()
        .zip(flags)
        .filter(|(_, &f)| f != 0)
        .map(|(&v, _)| v)
        .collect()
}

/// CPU reference: `global_from_compact`, the indices of the flagged elements.
pub fn compact_indices_reference(flags: &[u32]) -> Vec<u32> {
    flags
        .iter()
        .enumerate()
        .filter(|(_, &f)| f != 0)
        .map(|(i, _)| i as u32)
        .collect()
}

pub fn compact(compute: &Compute, values: &[u32], flags: &[u32]) -> Result<Vec<u32>> {
    check_lengths(values.len(), flags.len())?;
    match compute {
        Compute::Cpu => Ok(compact_reference(values, flags)),
        Compute::Gpu(ctx) => {
            let v = SegmentedBuffer::from_words(ctx, "compact values", values)?;
            let f = SegmentedBuffer::from_words(ctx, "compact flags", flags)?;
            compact_gpu(ctx, Some(&v), &f)
        }
    }
}

pub fn compact_indices(compute: &Compute, flags: &[u32]) -> Result<Vec<u32>> {
    match compute {
        Compute::Cpu => Ok(compact_indices_reference(flags)),
        Compute::Gpu(ctx) => {
            let f = SegmentedBuffer::from_words(ctx, "compact flags", flags)?;
            compact_gpu(ctx, None, &f)
        }
    }
}

fn check_lengths(values: usize, flags: usize) -> Result<()> {
    if values != flags {
        return Err(crate::Error::InvalidArgument(format!(
            "compaction of {values} values with {flags} flags"
        )));
    }
    Ok(())
}

/// The result of a recorded compaction: `values` has the input's length and
/// holds the kept elements first; `count` (one word) says how many.
pub struct Compacted {
    pub values: SegmentedBuffer,
    pub count: TrackedBuffer,
}

/// Compaction on the device, read back: two waits (the count, then exactly
/// the kept elements), never the whole capacity.
pub fn compact_gpu(
    ctx: &GpuContext,
    values: Option<&SegmentedBuffer>,
    flags: &SegmentedBuffer,
) -> Result<Vec<u32>> {
    let mut batch = ctx.batch("compact");
    let out = record(&mut batch, values, flags)?;
    let count = batch.read_words(&out.count, 0, 1);
    let kept = batch.finish()?.words(count)[0] as u64;
    out.values.to_prefix_words(ctx, kept)
}

/// Record a compaction into `batch`; `values: None` emits source indices
/// (`global_from_compact`). Nothing is read back: the output is sized for
/// every element kept, and the count stays on the device until the caller
/// reads it with whatever else it needs.
pub fn record(
    batch: &mut Batch<'_>,
    values: Option<&SegmentedBuffer>,
    flags: &SegmentedBuffer,
) -> Result<Compacted> {
    let (offsets, count) = exclusive_scan_record(batch, flags, ScanMode::Predicate)?;
    let values = record_scatter(batch, values, flags, &offsets, flags.len())?;
    Ok(Compacted { values, count })
}

/// The scatter half of a compaction, for a caller that already holds the
/// predicate scan of `flags` (`offsets`, [`ScanMode::Predicate`]) and knows
/// that at most `capacity` elements are kept: the output has that length.
pub fn record_scatter(
    batch: &mut Batch<'_>,
    values: Option<&SegmentedBuffer>,
    flags: &SegmentedBuffer,
    offsets: &SegmentedBuffer,
    capacity: u64,
) -> Result<SegmentedBuffer> {
    if let Some(v) = values {
        check_lengths(v.len() as usize, flags.len() as usize)?;
    }
    let out = SegmentedBuffer::scratch(batch, "compacted", capacity.min(flags.len()))?;
    if flags.is_empty() || out.is_empty() {
        return Ok(out);
    }
    for d in 0..out.segment_count() {
        let (dst_start, dst_len) = out.segment_range(d);
        scatter_window(
            batch,
            values,
            flags,
            offsets,
            out.segment(d),
            0,
            dst_start,
            dst_len,
        )?;
    }
    Ok(out)
}

/// [`record_scatter`] into words `base .. base + capacity` of one existing
/// device buffer, so several compactions (a pyramid's levels) can fill the
/// slices of one array that a later kernel reads in one binding.
#[allow(clippy::too_many_arguments)]
pub fn record_scatter_into(
    batch: &mut Batch<'_>,
    values: Option<&SegmentedBuffer>,
    flags: &SegmentedBuffer,
    offsets: &SegmentedBuffer,
    out: &TrackedBuffer,
    base: u64,
    capacity: u64,
) -> Result<()> {
    if let Some(v) = values {
        check_lengths(v.len() as usize, flags.len() as usize)?;
    }
    if (base + capacity) * 4 > out.size() {
        return Err(crate::Error::InvalidArgument(format!(
            "a compaction into words {base}..{} of a {}-byte buffer",
            base + capacity,
            out.size()
        )));
    }
    if flags.is_empty() || capacity == 0 {
        return Ok(());
    }
    scatter_window(batch, values, flags, offsets, out, base, 0, capacity)
}

/// Scatter every source segment's kept elements whose compact index falls
/// in `[dst_start, dst_start + dst_len)` to `out[base + compact - dst_start]`.
#[allow(clippy::too_many_arguments)]
fn scatter_window(
    batch: &mut Batch<'_>,
    values: Option<&SegmentedBuffer>,
    flags: &SegmentedBuffer,
    offsets: &SegmentedBuffer,
    out: &TrackedBuffer,
    base: u64,
    dst_start: u64,
    dst_len: u64,
) -> Result<()> {
    let ctx = batch.ctx();
    let kernel = ctx.kernel(SHADER, SOURCE, "scatter_kept")?;
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    for s in 0..flags.segment_count() {
        let (src_start, len) = flags.segment_range(s);
        // Compact index <= source index, so later windows cannot hold
        // anything from this segment.
        if dst_start >= src_start + len {
            continue;
        }
        let value_seg = values.map_or(flags.segment(s), |v| v.segment(s));
        batch.dispatch(
            &kernel,
            &Params {
                n: len as u32,
                src_start: src_start as u32,
                dst_start: dst_start as u32,
                dst_len: dst_len as u32,
                emit: if values.is_some() {
                    Emit::Values
                } else {
                    Emit::Indices
                } as u32,
                dst_base: base as u32,
                _pad1: 0,
                _pad2: 0,
            },
            &[
                value_seg.as_entire_binding(),
                flags.segment(s).as_entire_binding(),
                offsets.segment(s).as_entire_binding(),
                out.as_entire_binding(),
            ],
            fold_workgroups(len.div_ceil(WG), max_dim)?,
        )?;
    }
    Ok(())
}
