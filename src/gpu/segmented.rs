//! Arrays larger than one storage binding.
//!
//! A device binds at most `max_storage_buffer_binding_size` bytes per binding
//! (128 MiB on lavapipe, so 2^26 u32 keys already need two). A
//! [`SegmentedBuffer`] is one logical array of u32 stored as equal segments,
//! each its own buffer, each bindable whole. Kernels run once per segment with
//! the segment's first global index in their uniform block.
//!
//! Segments hold a multiple of [`SEGMENT_GRANULE`] elements so that every
//! kernel's block (1024 for the scan, 256 x tiles for the sort) tiles a
//! segment exactly: no block ever straddles two bindings.

use super::batch::{Batch, ReadSlot, Readback};
use super::context::GpuContext;
use super::memory::TrackedBuffer;
use crate::error::{Error, Result};

/// Segment lengths are multiples of this many elements (16 KiB of u32).
pub const SEGMENT_GRANULE: u64 = 4096;

pub struct SegmentedBuffer {
    segments: Vec<TrackedBuffer>,
    seg_elems: u64,
    len: u64,
}

impl GpuContext {
    /// Elements of u32 per segment on this device (or under the test cap).
    pub fn segment_elems(&self) -> u64 {
        let words = self.binding_cap_bytes() / 4;
        (words / SEGMENT_GRANULE).max(1) * SEGMENT_GRANULE
    }
}

impl SegmentedBuffer {
    /// `len` elements, uninitialised (sentinel-filled under test options).
    pub fn new(ctx: &GpuContext, label: &str, len: u64) -> Result<SegmentedBuffer> {
        let seg_elems = ctx.segment_elems();
        if seg_elems * 4 > ctx.limits().max_storage_buffer_binding_size {
            return Err(Error::OverLimit {
                what: "one array segment".into(),
                requested: SEGMENT_GRANULE * 4,
                limit: ctx.limits().max_storage_buffer_binding_size,
                limit_name: "max_storage_buffer_binding_size",
            });
        }
        let count = len.div_ceil(seg_elems);
        let mut segments = Vec::with_capacity(count as usize);
        for s in 0..count {
            let n = (len - s * seg_elems).min(seg_elems);
            segments.push(ctx.storage_buffer(&format!("{label}[{s}]"), n * 4)?);
        }
        ctx.traffic_counters().segmented(count);
        Ok(SegmentedBuffer {
            segments,
            seg_elems,
            len,
        })
    }

    /// `len` elements as scratch of `batch` (see [`Batch::scratch`]).
    pub fn scratch(batch: &mut Batch<'_>, label: &str, len: u64) -> Result<SegmentedBuffer> {
        Self::scratch_reserving(batch, label, len, 0)
    }

    /// As [`SegmentedBuffer::scratch`], each segment allocated for its share
    /// of `reserve` elements when that is more (see [`Batch::scratch_reserving`]).
    pub fn scratch_reserving(
        batch: &mut Batch<'_>,
        label: &str,
        len: u64,
        reserve: u64,
    ) -> Result<SegmentedBuffer> {
        let ctx = batch.ctx();
        let seg_elems = ctx.segment_elems();
        let count = len.div_ceil(seg_elems);
        let mut segments = Vec::with_capacity(count as usize);
        for s in 0..count {
            let n = (len - s * seg_elems).min(seg_elems);
            let r = reserve.saturating_sub(s * seg_elems).min(seg_elems);
            segments.push(batch.scratch_reserving(&format!("{label}[{s}]"), n * 4, r * 4)?);
        }
        ctx.traffic_counters().segmented(count);
        Ok(SegmentedBuffer {
            segments,
            seg_elems,
            len,
        })
    }

    pub fn from_words(ctx: &GpuContext, label: &str, words: &[u32]) -> Result<SegmentedBuffer> {
        let buf = Self::new(ctx, label, words.len() as u64)?;
        for (s, seg) in buf.segments.iter().enumerate() {
            let (start, n) = buf.segment_range(s);
            let slice = &words[start as usize..(start + n) as usize];
            ctx.write_words(seg, 0, slice);
        }
        Ok(buf)
    }

    /// The whole array, read back in one submission and one wait.
    pub fn to_words(&self, ctx: &GpuContext) -> Result<Vec<u32>> {
        let mut batch = ctx.batch("segmented readback");
        let slots = self.read_prefix(&mut batch, self.len);
        Ok(slots.words(&batch.finish()?))
    }

    /// The first `count` elements (a compaction's kept prefix), one wait.
    pub fn to_prefix_words(&self, ctx: &GpuContext, count: u64) -> Result<Vec<u32>> {
        if count == 0 {
            return Ok(Vec::new());
        }
        let mut batch = ctx.batch("segmented readback");
        let slots = self.read_prefix(&mut batch, count);
        Ok(slots.words(&batch.finish()?))
    }

    /// Ask `batch` for the first `count` elements (count <= len).
    pub fn read_prefix(&self, batch: &mut Batch<'_>, count: u64) -> SegmentedRead {
        let count = count.min(self.len);
        let mut slots = Vec::new();
        for (s, seg) in self.segments.iter().enumerate() {
            let (start, n) = self.segment_range(s);
            if start >= count {
                break;
            }
            slots.push(batch.read_words(seg, 0, n.min(count - start)));
        }
        SegmentedRead { slots }
    }

    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn seg_elems(&self) -> u64 {
        self.seg_elems
    }

    pub fn segment_count(&self) -> usize {
        self.segments.len()
    }

    pub fn segment(&self, s: usize) -> &TrackedBuffer {
        &self.segments[s]
    }

    /// (first global index, element count) of segment `s`.
    pub fn segment_range(&self, s: usize) -> (u64, u64) {
        let start = s as u64 * self.seg_elems;
        (start, (self.len - start).min(self.seg_elems))
    }

    /// Which segment holds global element `i`, and at what local index.
    pub fn locate(&self, i: u64) -> (usize, u64) {
        ((i / self.seg_elems) as usize, i % self.seg_elems)
    }

    /// Word `i` alone (for totals and counters).
    pub fn read_word(&self, ctx: &GpuContext, i: u64) -> Result<u32> {
        let (s, local) = self.locate(i);
        Ok(ctx.read_words(&self.segments[s], local, 1)?[0])
    }
}

/// The slots of a [`SegmentedBuffer::read_prefix`], in element order.
#[derive(Debug, Clone)]
pub struct SegmentedRead {
    slots: Vec<ReadSlot>,
}

impl SegmentedRead {
    pub fn words(&self, back: &Readback) -> Vec<u32> {
        let mut out = Vec::new();
        for &slot in &self.slots {
            out.extend(bytemuck::pod_collect_to_vec::<u8, u32>(back.bytes(slot)));
        }
        out
    }
}
