//! A chain of kernels recorded into one command encoder and submitted once.
//!
//! ```ignore
//! let mut batch = ctx.batch("prism");
//! batch.dispatch(&keys_kernel, &params, &[points.as_entire_binding(), keys.as_entire_binding()], grid)?;
//! let (sorted, _) = radix_sort::record(&mut batch, keys, values, options)?;   // more dispatches, no wait
//! let count = batch.read(&total, 0, 4);                                       // only what the host needs
//! let back = batch.finish()?;                                                 // one submit, one wait
//! let kept = back.words(count)[0];
//! ```
//!
//! Uniform blocks go into 64 KiB chunks at aligned offsets (one queue write
//! per chunk at submit), so a batch of a thousand dispatches makes no uniform
//! buffer; the chunks are reused by the next batch, which the queue orders
//! after this one. Readbacks are copied into one reused staging buffer in the
//! same submission and mapped with a single wait. Buffers dropped while a
//! batch records are held back from the pool until it is submitted (see
//! [`super::memory`]). A batch dropped without `submit`/`finish` (an error
//! path) submits nothing.

use std::num::NonZeroU64;

use super::context::GpuContext;
use super::dispatch::WorkgroupGrid;
use super::memory::TrackedBuffer;
use super::pipeline::{Binding, Kernel};
use crate::error::{Error, Result};

/// Bytes of one uniform chunk.
pub(crate) const UNIFORM_CHUNK: u64 = 64 << 10;
/// Bytes copied back per wait at most: more than this is read in rounds, so
/// reading a 256 MiB result never doubles the device footprint.
pub const STAGING_MAX: u64 = 64 << 20;

/// A readback requested from a batch; redeem it on the [`Readback`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadSlot(usize);

struct UniformChunk {
    buffer: TrackedBuffer,
    bytes: Vec<u8>,
}

struct Read {
    src: wgpu::Buffer,
    offset: u64,
    bytes: u64,
}

pub struct Batch<'a> {
    ctx: &'a GpuContext,
    label: String,
    encoder: Option<wgpu::CommandEncoder>,
    chunks: Vec<UniformChunk>,
    reads: Vec<Read>,
    /// Buffers the recorded commands use that nobody else keeps alive.
    keep: Vec<std::sync::Arc<TrackedBuffer>>,
    /// Timestamp query sets and the kernel of each timed dispatch (profiling).
    timed: Option<Timed>,
    open: bool,
}

#[derive(Clone, Copy)]
enum Launch<'b> {
    Direct(WorkgroupGrid),
    Indirect(&'b wgpu::Buffer, u64),
}

/// Dispatches timed per query set: a begin and an end timestamp each.
const TIMED_PER_SET: u32 = 128;

struct Timed {
    sets: Vec<wgpu::QuerySet>,
    kernels: Vec<String>,
}

/// What a finished batch read back, one byte vector per [`ReadSlot`].
#[derive(Debug, Default)]
pub struct Readback {
    data: Vec<Vec<u8>>,
}

impl Readback {
    pub fn bytes(&self, slot: ReadSlot) -> &[u8] {
        &self.data[slot.0]
    }

    pub fn words(&self, slot: ReadSlot) -> Vec<u32> {
        bytemuck::pod_collect_to_vec(&self.data[slot.0])
    }

    pub fn floats(&self, slot: ReadSlot) -> Vec<f32> {
        bytemuck::pod_collect_to_vec(&self.data[slot.0])
    }

    pub fn take(&mut self, slot: ReadSlot) -> Vec<u8> {
        std::mem::take(&mut self.data[slot.0])
    }
}

impl<'a> Batch<'a> {
    pub(crate) fn new(ctx: &'a GpuContext, label: &str) -> Batch<'a> {
        ctx.pool().begin_recording();
        Batch {
            ctx,
            label: label.to_string(),
            encoder: Some(ctx.encoder(label)),
            chunks: Vec::new(),
            reads: Vec::new(),
            keep: Vec::new(),
            timed: ctx.profiling().then(|| Timed {
                sets: Vec::new(),
                kernels: Vec::new(),
            }),
            open: true,
        }
    }

    pub fn ctx(&self) -> &'a GpuContext {
        self.ctx
    }

    /// The encoder, for copies and clears the batch has no method for.
    pub fn encoder(&mut self) -> &mut wgpu::CommandEncoder {
        self.encoder.as_mut().expect("encoder present until submit")
    }

    /// Lay out `value` in a uniform chunk; returns (chunk index, offset, size).
    fn push_uniform<T>(&mut self, value: &T) -> Result<(usize, u64, u64)>
    where
        T: encase::ShaderType + encase::internal::WriteInto,
    {
        let mut block = encase::UniformBuffer::new(Vec::<u8>::new());
        block.write(value).map_err(|e| Error::Gpu {
            context: format!("{}: encoding a uniform block", self.label),
            message: e.to_string(),
        })?;
        let bytes = block.into_inner();
        let align = self
            .ctx
            .limits()
            .min_uniform_buffer_offset_alignment
            .max(16) as u64;
        let size = (bytes.len() as u64).next_multiple_of(16);
        if size > UNIFORM_CHUNK {
            return Err(Error::OverLimit {
                what: format!("{}: a uniform block", self.label),
                requested: size,
                limit: UNIFORM_CHUNK,
                limit_name: "omnisplat's uniform chunk",
            });
        }
        let fits = self.chunks.last().is_some_and(|c| {
            (c.bytes.len() as u64).next_multiple_of(align) + size <= UNIFORM_CHUNK
        });
        if !fits {
            let buffer = self.ctx.take_uniform_chunk()?;
            self.chunks.push(UniformChunk {
                buffer,
                bytes: Vec::with_capacity(UNIFORM_CHUNK as usize),
            });
        }
        let index = self.chunks.len() - 1;
        let chunk = &mut self.chunks[index];
        let offset = (chunk.bytes.len() as u64).next_multiple_of(align);
        chunk.bytes.resize(offset as usize, 0);
        chunk.bytes.extend_from_slice(&bytes);
        chunk.bytes.resize((offset + size) as usize, 0);
        Ok((index, offset, size))
    }

    /// Record one dispatch of `kernel`: `params` fills its uniform binding,
    /// `storage` its storage bindings in declaration order.
    pub fn dispatch<T>(
        &mut self,
        kernel: &Kernel,
        params: &T,
        storage: &[wgpu::BindingResource<'_>],
        grid: WorkgroupGrid,
    ) -> Result<()>
    where
        T: encase::ShaderType + encase::internal::WriteInto,
    {
        if grid.launched() == 0 {
            return Ok(());
        }
        self.record(kernel, params, storage, Launch::Direct(grid))
    }

    /// Record a dispatch whose workgroup counts an earlier kernel of the
    /// device writes: three u32 (x, y, z) at `offset` of `args`, a buffer
    /// from [`GpuContext::storage_buffer`] (pooled buffers allow indirect
    /// use). A kernel that decides a loop is over writes x = 0, so the rest
    /// of a recorded loop costs an empty dispatch each instead of a host
    /// round trip per step. The dispatch is counted now; its workgroups and
    /// bound bytes are unknown until the device has run, so the caller adds
    /// them with [`super::TrafficCounters::indirect_work`] once it knows.
    pub fn dispatch_indirect<T>(
        &mut self,
        kernel: &Kernel,
        params: &T,
        storage: &[wgpu::BindingResource<'_>],
        args: &wgpu::Buffer,
        offset: u64,
    ) -> Result<()>
    where
        T: encase::ShaderType + encase::internal::WriteInto,
    {
        self.record(kernel, params, storage, Launch::Indirect(args, offset))
    }

    fn record<T>(
        &mut self,
        kernel: &Kernel,
        params: &T,
        storage: &[wgpu::BindingResource<'_>],
        launch: Launch<'_>,
    ) -> Result<()>
    where
        T: encase::ShaderType + encase::internal::WriteInto,
    {
        let (chunk, offset, size) = self.push_uniform(params)?;
        let mut storage_iter = storage.iter();
        let mut entries = Vec::with_capacity(kernel.bindings().len());
        let mut bytes_bound = 0u64;
        for &(binding, kind) in kernel.bindings() {
            let resource = match kind {
                Binding::Uniform => wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: self.chunks[chunk].buffer.buffer(),
                    offset,
                    size: NonZeroU64::new(size),
                }),
                Binding::StorageRead | Binding::StorageReadWrite => {
                    let r = storage_iter.next().ok_or_else(|| Error::Gpu {
                        context: format!("binding {}::{}", kernel.shader, kernel.entry),
                        message: format!(
                            "{} storage resources for {} storage bindings",
                            storage.len(),
                            kernel.storage_bindings()
                        ),
                    })?;
                    bytes_bound += resource_bytes(r);
                    r.clone()
                }
            };
            entries.push(wgpu::BindGroupEntry { binding, resource });
        }
        if storage_iter.next().is_some() {
            return Err(Error::Gpu {
                context: format!("binding {}::{}", kernel.shader, kernel.entry),
                message: format!(
                    "{} storage resources for {} storage bindings",
                    storage.len(),
                    kernel.storage_bindings()
                ),
            });
        }
        let group = self
            .ctx
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(kernel.entry),
                layout: kernel.layout(),
                entries: &entries,
            });
        let counted = match launch {
            Launch::Direct(grid) => (grid.launched(), bytes_bound),
            Launch::Indirect(..) => (0, 0),
        };
        self.ctx.traffic_counters().dispatched(counted.0, counted.1);
        let slot = self.timed.as_mut().map(|t| {
            let q = t.kernels.len() as u32;
            if q.is_multiple_of(TIMED_PER_SET) {
                t.sets
                    .push(self.ctx.device.create_query_set(&wgpu::QuerySetDescriptor {
                        label: Some("kernel timestamps"),
                        ty: wgpu::QueryType::Timestamp,
                        count: 2 * TIMED_PER_SET,
                    }));
            }
            t.kernels
                .push(format!("{}::{}", kernel.shader, kernel.entry));
            ((q / TIMED_PER_SET) as usize, 2 * (q % TIMED_PER_SET))
        });
        let timed = &self.timed;
        let encoder = self.encoder.as_mut().expect("encoder present until submit");
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(kernel.entry),
            timestamp_writes: slot.map(|(set, first)| wgpu::ComputePassTimestampWrites {
                query_set: &timed.as_ref().expect("timed").sets[set],
                beginning_of_pass_write_index: Some(first),
                end_of_pass_write_index: Some(first + 1),
            }),
        });
        pass.set_pipeline(kernel.pipeline());
        pass.set_bind_group(0, &group, &[]);
        match launch {
            Launch::Direct(grid) => pass.dispatch_workgroups(grid.x, grid.y, 1),
            Launch::Indirect(args, at) => pass.dispatch_workgroups_indirect(args, at),
        }
        Ok(())
    }

    /// A storage buffer whose contents this batch's own commands produce
    /// (dispatch outputs, temporaries, copies): never write it through the
    /// queue (`write_bytes`, `upload_*`), which would land before the batch's
    /// first command. In exchange it may reuse a buffer this batch released
    /// earlier, so a chain of scans and compactions does not grow the
    /// footprint with every step. Under the test sentinel it is filled by a
    /// copy in command order.
    pub fn scratch(&mut self, label: &str, size: u64) -> Result<TrackedBuffer> {
        self.scratch_reserving(label, size, 0)
    }

    /// As [`Batch::scratch`], allocated at the pool's size class of
    /// `reserve` bytes when that is larger: a caller whose array length
    /// varies call to call (a view's intersection count) asks for its
    /// high-water mark, so one set of buffers serves every call instead of
    /// one set per size class lingering idle in the pool.
    pub fn scratch_reserving(
        &mut self,
        label: &str,
        size: u64,
        reserve: u64,
    ) -> Result<TrackedBuffer> {
        // A buffer this batch still has to read back is not free yet.
        let reads = &self.reads;
        let buffer = self
            .ctx
            .scratch_buffer(label, size, reserve, &|b| reads.iter().any(|r| &r.src == b))?;
        if let Some(src) = self.ctx.sentinel_source(buffer.size())? {
            let n = buffer.size();
            self.encoder().copy_buffer_to_buffer(&src, 0, &buffer, 0, n);
            // Alive until submitted, even if a larger one replaces it.
            self.keep.push(src);
        }
        Ok(buffer)
    }

    /// Copy `bytes` between device buffers, in order with the dispatches.
    pub fn copy(
        &mut self,
        src: &wgpu::Buffer,
        src_offset: u64,
        dst: &wgpu::Buffer,
        dst_offset: u64,
        bytes: u64,
    ) {
        if bytes > 0 {
            self.encoder()
                .copy_buffer_to_buffer(src, src_offset, dst, dst_offset, bytes);
        }
    }

    /// Zero the first `bytes` of a buffer, in order with the dispatches.
    pub fn clear(&mut self, buffer: &wgpu::Buffer, bytes: u64) {
        if bytes > 0 {
            self.encoder()
                .clear_buffer(buffer, 0, Some(bytes.next_multiple_of(4)));
        }
    }

    /// Ask for `bytes` of `src` from `offset` once the batch has run. The
    /// copy is recorded at [`Batch::finish`], after every dispatch, and the
    /// buffer is not handed out as scratch before then.
    pub fn read(&mut self, src: &wgpu::Buffer, offset: u64, bytes: u64) -> ReadSlot {
        self.reads.push(Read {
            src: src.clone(),
            offset,
            bytes,
        });
        ReadSlot(self.reads.len() - 1)
    }

    /// Ask for `count` words of `src` from word `first`.
    pub fn read_words(&mut self, src: &wgpu::Buffer, first: u64, count: u64) -> ReadSlot {
        self.read(src, first * 4, count * 4)
    }

    fn write_uniforms(&self) {
        for c in &self.chunks {
            if !c.bytes.is_empty() {
                self.ctx.write_bytes(c.buffer.buffer(), 0, &c.bytes);
            }
        }
    }

    fn close(&mut self) {
        if self.open {
            self.open = false;
            for c in self.chunks.drain(..) {
                self.ctx.return_uniform_chunk(c.buffer);
            }
            self.keep.clear();
            self.ctx.pool().end_recording();
        }
    }

    /// Submit without waiting (no readbacks may be pending). When profiling,
    /// it waits to read the timestamps.
    pub fn submit(mut self) -> Result<()> {
        if self.timed.as_ref().is_some_and(|t| !t.kernels.is_empty()) {
            return self.finish().map(|_| ());
        }
        if !self.reads.is_empty() {
            return Err(Error::Gpu {
                context: self.label.clone(),
                message: "a batch with readbacks must be finished, not submitted".into(),
            });
        }
        self.write_uniforms();
        let encoder = self.encoder.take().expect("encoder present until submit");
        self.ctx.submit(encoder);
        self.close();
        self.ctx.check(&self.label)
    }

    /// Resolve the timestamp queries into buffers read with the batch.
    fn read_timestamps(&mut self) -> Result<Vec<(ReadSlot, TrackedBuffer)>> {
        let Some(timed) = self.timed.take() else {
            return Ok(Vec::new());
        };
        let mut out = Vec::new();
        for (s, set) in timed.sets.iter().enumerate() {
            let used = (timed.kernels.len() as u32 - s as u32 * TIMED_PER_SET).min(TIMED_PER_SET);
            let resolved = self.ctx.create_buffer(
                "kernel timestamps",
                2 * used as u64 * 8,
                wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            )?;
            self.encoder()
                .resolve_query_set(set, 0..2 * used, &resolved, 0);
            let slot = self.read(&resolved, 0, 2 * used as u64 * 8);
            out.push((slot, resolved));
        }
        self.timed = Some(timed);
        Ok(out)
    }

    /// Submit, wait once, and return what was asked for with [`Batch::read`].
    pub fn finish(mut self) -> Result<Readback> {
        let stamps = self.read_timestamps()?;
        self.write_uniforms();
        let mut encoder = self.encoder.take().expect("encoder present until submit");
        let reads = std::mem::take(&mut self.reads);
        let mut data: Vec<Vec<u8>> = reads
            .iter()
            .map(|r| Vec::with_capacity(r.bytes as usize))
            .collect();
        // Pieces of at most STAGING_MAX bytes, grouped into rounds that fit
        // the staging buffer; the first round rides in this submission.
        let mut rounds: Vec<Vec<(usize, u64, u64)>> = vec![Vec::new()];
        let mut round_bytes = 0u64;
        for (i, r) in reads.iter().enumerate() {
            let mut done = 0;
            while done < r.bytes {
                let n = (r.bytes - done).min(STAGING_MAX - round_bytes);
                rounds
                    .last_mut()
                    .expect("a round")
                    .push((i, r.offset + done, n));
                round_bytes += n;
                done += n;
                if round_bytes == STAGING_MAX {
                    rounds.push(Vec::new());
                    round_bytes = 0;
                }
            }
        }
        let result = (|| -> Result<()> {
            for (k, round) in rounds.iter().enumerate() {
                let total: u64 = round.iter().map(|p| p.2).sum();
                if k > 0 && total == 0 {
                    break;
                }
                let mut staging = self.ctx.staging(total)?;
                let mut at = 0u64;
                for &(i, src_offset, n) in round {
                    encoder.copy_buffer_to_buffer(
                        &reads[i].src,
                        src_offset,
                        staging.as_ref().expect("staging allocated").buffer(),
                        at,
                        n,
                    );
                    at += n;
                }
                self.ctx.submit(encoder);
                if total == 0 {
                    // Nothing to map: wait for the work itself.
                    self.ctx.wait(None, &self.label)?;
                } else {
                    let bytes = self.ctx.map_staging(&mut staging, total, &self.label)?;
                    let mut at = 0usize;
                    for &(i, _, n) in round {
                        data[i].extend_from_slice(&bytes[at..at + n as usize]);
                        at += n as usize;
                    }
                    self.ctx.traffic_counters().read_back(total);
                }
                encoder = self.ctx.encoder(&self.label);
            }
            Ok(())
        })();
        self.close();
        result?;
        let back = Readback { data };
        if let Some(timed) = &self.timed {
            let period_s = self.ctx.queue.get_timestamp_period() as f64 * 1e-9;
            let mut kernels = timed.kernels.iter();
            for (slot, _buffer) in &stamps {
                let ticks: Vec<u64> = bytemuck::pod_collect_to_vec(back.bytes(*slot));
                for pair in ticks.chunks(2) {
                    if let Some(k) = kernels.next() {
                        let dt = pair[1].saturating_sub(pair[0]) as f64 * period_s;
                        self.ctx.add_kernel_time(k.clone(), dt);
                    }
                }
            }
        }
        Ok(back)
    }
}

impl Drop for Batch<'_> {
    fn drop(&mut self) {
        self.close();
    }
}

fn resource_bytes(r: &wgpu::BindingResource<'_>) -> u64 {
    match r {
        wgpu::BindingResource::Buffer(b) => b.size.map_or(b.buffer.size() - b.offset, |s| s.get()),
        _ => 0,
    }
}
