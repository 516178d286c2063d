//! Byte accounting of device allocations, and the pool that lets buffers
//! live across kernel calls.
//!
//! Every buffer omnisplat creates goes through [`GpuContext::create_buffer`],
//! which wraps it in a [`TrackedBuffer`]; the tracker keeps the live total and
//! its high-water mark. That peak is the "peak device bytes" each stage
//! reports in its `stage.json`: it counts what we asked for (buffers, staging,
//! uniforms, and idle buffers the pool holds), not driver-internal overhead,
//! so it is comparable across devices.
//!
//! Storage buffers come from a [`BufferPool`]: dropping one hands it back
//! instead of destroying it, and the next request of the same usage and size
//! class takes it again, so a stage that calls the same chain of kernels per
//! frame or per ICP iteration stops allocating after the first call. Sizes are
//! rounded up to eighths of a power of two (at most 12.5 % over), and at most
//! [`IDLE_CAP_BYTES`] stay idle: an allocation that misses the pool first
//! destroys idle buffers beyond that, so pooling never raises the peak by
//! more than the cap. Stages call [`GpuContext::trim_pool`] when they end.
//!
//! Reuse is ordered by the queue: a buffer released while a [`Batch`] is
//! still recording (so commands that use it are not yet submitted) is held
//! back until that batch is submitted; after that, anything written to it
//! (queue writes, later command buffers) happens after the commands that
//! used it.
//!
//! [`GpuContext::create_buffer`]: super::GpuContext::create_buffer
//! [`GpuContext::trim_pool`]: super::GpuContext::trim_pool
//! [`Batch`]: super::Batch

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

/// Idle bytes the pool may hold before it destroys buffers (64 MiB).
pub const IDLE_CAP_BYTES: u64 = 64 << 20;

#[derive(Debug, Default)]
pub struct MemoryTracker {
    live: AtomicU64,
    peak: AtomicU64,
    allocations: AtomicU64,
}

/// A snapshot of the tracker.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct MemoryStats {
    pub live_bytes: u64,
    pub peak_bytes: u64,
    pub allocations: u64,
}

impl MemoryTracker {
    pub fn stats(&self) -> MemoryStats {
        MemoryStats {
            live_bytes: self.live.load(Ordering::SeqCst),
            peak_bytes: self.peak.load(Ordering::SeqCst),
            allocations: self.allocations.load(Ordering::SeqCst),
        }
    }

    /// Restart the high-water mark from what is live now (call at a stage's start).
    pub fn reset_peak(&self) {
        self.peak
            .store(self.live.load(Ordering::SeqCst), Ordering::SeqCst);
    }

    fn add(&self, bytes: u64) {
        let live = self.live.fetch_add(bytes, Ordering::SeqCst) + bytes;
        self.peak.fetch_max(live, Ordering::SeqCst);
        self.allocations.fetch_add(1, Ordering::SeqCst);
    }

    fn sub(&self, bytes: u64) {
        self.live.fetch_sub(bytes, Ordering::SeqCst);
    }
}

/// The size a pooled buffer of `size` bytes is allocated with: a multiple of
/// 256 up to 4 KiB, then the next eighth of a power of two.
pub fn size_class(size: u64) -> u64 {
    let size = size.max(4);
    if size <= 4096 {
        return size.next_multiple_of(256);
    }
    let top = 1u64 << (63 - size.leading_zeros());
    let step = top / 8;
    size.next_multiple_of(step)
}

struct Idle {
    buffer: wgpu::Buffer,
    usage: wgpu::BufferUsages,
}

#[derive(Default)]
struct PoolLists {
    /// Free to hand out, oldest first.
    free: Vec<Idle>,
    /// Released while a batch was recording; free once it is submitted.
    pending: Vec<Idle>,
    idle_bytes: u64,
}

/// Idle storage buffers, by usage and size class. See the module docs.
#[derive(Default)]
pub struct BufferPool {
    lists: Mutex<PoolLists>,
    /// Batches recording now (commands recorded but not yet submitted).
    recording: AtomicUsize,
    reused: AtomicU64,
}

impl BufferPool {
    /// An idle buffer of exactly this usage and class, if there is one.
    pub(crate) fn take(&self, capacity: u64, usage: wgpu::BufferUsages) -> Option<wgpu::Buffer> {
        let mut l = self.lists.lock().unwrap_or_else(|p| p.into_inner());
        let i = l
            .free
            .iter()
            .position(|b| b.usage == usage && b.buffer.size() == capacity)?;
        let idle = l.free.remove(i);
        l.idle_bytes -= capacity;
        self.reused.fetch_add(1, Ordering::SeqCst);
        Some(idle.buffer)
    }

    /// For a batch's scratch: a free buffer, or one that the only recording
    /// batch released itself (its later commands run after the earlier ones,
    /// so the buffer is free from there on, as long as nothing writes it
    /// through the queue, which would land before the batch's first command).
    pub(crate) fn take_scratch(
        &self,
        capacity: u64,
        usage: wgpu::BufferUsages,
        exclude: &dyn Fn(&wgpu::Buffer) -> bool,
    ) -> Option<wgpu::Buffer> {
        if let Some(b) = self.take(capacity, usage) {
            return Some(b);
        }
        let mut l = self.lists.lock().unwrap_or_else(|p| p.into_inner());
        if self.recording.load(Ordering::SeqCst) != 1 {
            return None;
        }
        let i = l
            .pending
            .iter()
            .position(|b| b.usage == usage && b.buffer.size() == capacity && !exclude(&b.buffer))?;
        let idle = l.pending.remove(i);
        l.idle_bytes -= capacity;
        self.reused.fetch_add(1, Ordering::SeqCst);
        Some(idle.buffer)
    }

    /// Destroy the oldest free buffers until `incoming` more bytes fit under the cap.
    pub(crate) fn make_room(&self, incoming: u64, tracker: &MemoryTracker) {
        let mut l = self.lists.lock().unwrap_or_else(|p| p.into_inner());
        while !l.free.is_empty() && l.idle_bytes + incoming > IDLE_CAP_BYTES {
            let idle = l.free.remove(0);
            l.idle_bytes -= idle.buffer.size();
            tracker.sub(idle.buffer.size());
            idle.buffer.destroy();
        }
    }

    fn release(&self, buffer: wgpu::Buffer, usage: wgpu::BufferUsages, tracker: &MemoryTracker) {
        let mut l = self.lists.lock().unwrap_or_else(|p| p.into_inner());
        let size = buffer.size();
        l.idle_bytes += size;
        let idle = Idle { buffer, usage };
        if self.recording.load(Ordering::SeqCst) > 0 {
            l.pending.push(idle);
        } else {
            l.free.push(idle);
        }
        // Over the cap: destroy the oldest free buffers (pending ones wait).
        while l.idle_bytes > IDLE_CAP_BYTES && !l.free.is_empty() {
            let old = l.free.remove(0);
            l.idle_bytes -= old.buffer.size();
            tracker.sub(old.buffer.size());
            old.buffer.destroy();
        }
    }

    pub(crate) fn begin_recording(&self) {
        self.recording.fetch_add(1, Ordering::SeqCst);
    }

    /// A batch was submitted or abandoned: what it held back may be reused.
    pub(crate) fn end_recording(&self) {
        let left = self.recording.fetch_sub(1, Ordering::SeqCst) - 1;
        if left == 0 {
            let mut l = self.lists.lock().unwrap_or_else(|p| p.into_inner());
            let pending = std::mem::take(&mut l.pending);
            l.free.extend(pending);
        }
    }

    /// Destroy every free buffer; returns the bytes given back.
    pub(crate) fn trim(&self, tracker: &MemoryTracker) -> u64 {
        let mut l = self.lists.lock().unwrap_or_else(|p| p.into_inner());
        let mut freed = 0;
        for idle in l.free.drain(..) {
            freed += idle.buffer.size();
            tracker.sub(idle.buffer.size());
            idle.buffer.destroy();
        }
        l.idle_bytes -= freed;
        freed
    }

    pub(crate) fn idle_bytes(&self) -> u64 {
        self.lists
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .idle_bytes
    }

    pub(crate) fn reused(&self) -> u64 {
        self.reused.load(Ordering::SeqCst)
    }
}

/// A device buffer whose bytes are counted while it lives. A pooled one goes
/// back to its pool when dropped; `size` is what was asked for, which may be
/// less than what was allocated.
pub struct TrackedBuffer {
    buffer: Option<wgpu::Buffer>,
    size: u64,
    usage: wgpu::BufferUsages,
    tracker: Arc<MemoryTracker>,
    pool: Option<Arc<BufferPool>>,
}

impl std::fmt::Debug for TrackedBuffer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrackedBuffer")
            .field("size", &self.size)
            .field("capacity", &self.capacity())
            .finish()
    }
}

impl TrackedBuffer {
    /// Count a freshly created buffer.
    pub(crate) fn new(buffer: wgpu::Buffer, tracker: Arc<MemoryTracker>) -> Self {
        tracker.add(buffer.size());
        let size = buffer.size();
        let usage = buffer.usage();
        TrackedBuffer {
            buffer: Some(buffer),
            size,
            usage,
            tracker,
            pool: None,
        }
    }

    /// A buffer (new and counted by the caller, or taken from the pool) that
    /// returns to `pool` when dropped.
    pub(crate) fn pooled(
        buffer: wgpu::Buffer,
        size: u64,
        tracker: Arc<MemoryTracker>,
        pool: Arc<BufferPool>,
        fresh: bool,
    ) -> Self {
        if fresh {
            tracker.add(buffer.size());
        }
        let usage = buffer.usage();
        TrackedBuffer {
            buffer: Some(buffer),
            size,
            usage,
            tracker,
            pool: Some(pool),
        }
    }

    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buffer.as_ref().expect("buffer present until drop")
    }

    /// The bytes asked for (the binding and readback size).
    pub fn size(&self) -> u64 {
        self.size
    }

    /// The bytes allocated (at least `size`).
    pub fn capacity(&self) -> u64 {
        self.buffer().size()
    }

    /// Bind the first `size` bytes (not the whole, possibly larger, allocation).
    pub fn as_entire_binding(&self) -> wgpu::BindingResource<'_> {
        wgpu::BindingResource::Buffer(wgpu::BufferBinding {
            buffer: self.buffer(),
            offset: 0,
            size: std::num::NonZeroU64::new(self.size.max(4).next_multiple_of(4)),
        })
    }
}

impl std::ops::Deref for TrackedBuffer {
    type Target = wgpu::Buffer;
    fn deref(&self) -> &wgpu::Buffer {
        self.buffer()
    }
}

impl Drop for TrackedBuffer {
    fn drop(&mut self) {
        let Some(buffer) = self.buffer.take() else {
            return;
        };
        match &self.pool {
            Some(pool) => pool.release(buffer, self.usage, &self.tracker),
            None => {
                self.tracker.sub(buffer.size());
                buffer.destroy();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peak_is_high_water_mark() {
        let t = MemoryTracker::default();
        t.add(100);
        t.add(50);
        t.sub(100);
        t.add(20);
        let s = t.stats();
        assert_eq!(s.live_bytes, 70);
        assert_eq!(s.peak_bytes, 150);
        assert_eq!(s.allocations, 3);
        t.reset_peak();
        assert_eq!(t.stats().peak_bytes, 70);
    }

    #[test]
    fn size_classes_are_at_most_an_eighth_over() {
        assert_eq!(size_class(1), 256);
        assert_eq!(size_class(4096), 4096);
        assert_eq!(size_class(4097), 4608);
        assert_eq!(size_class(1 << 20), 1 << 20);
        assert_eq!(size_class((1 << 20) + 1), (1 << 20) + (1 << 17));
        for s in [5000u64, 77_777, 1 << 27, (1 << 27) + 12_345, 3 << 30] {
            let c = size_class(s);
            assert!(c >= s && (c - s) * 8 <= s, "{s} -> {c}");
            assert_eq!(c % 4, 0);
        }
    }
}
