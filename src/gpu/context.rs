//! Choosing and opening a device.
//!
//! `--device auto|gpu|cpu` maps to [`DeviceChoice`]. `auto` opens the best
//! adapter it finds (a real GPU before a software one such as lavapipe) and
//! falls back to the CPU paths, saying so once; `gpu` fails with
//! [`Error::NoAdapter`] instead; `cpu` never touches wgpu. When the best
//! adapter is a software one (lavapipe, WARP), `auto` also runs the CPU paths,
//! saying so once: a software rasterizer is slower than the CPU reference in
//! nearly every benchmark (`--device gpu` still selects it). Stages receive a
//! [`Compute`] and call kernel wrappers that offer the same function on both
//! paths, so no stage branches on GPU vs CPU itself.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use serde::Serialize;

use super::batch::{Batch, STAGING_MAX, UNIFORM_CHUNK};
use super::counters::{Traffic, TrafficCounters};
use super::memory::{size_class, BufferPool, MemoryStats, MemoryTracker, TrackedBuffer};
use super::pipeline::Kernel;
use crate::error::{Error, Result};

/// Usages of every storage buffer kernels bind. INDIRECT: a kernel may
/// write the workgroup counts of a later dispatch (see
/// `Batch::dispatch_indirect`).
const POOLED_USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST)
    .union(wgpu::BufferUsages::INDIRECT);

/// What the user asked for on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// A hardware GPU adapter when there is one, else the CPU paths.
    #[default]
    Auto,
    /// A GPU adapter (hardware or software Vulkan); an error when none opens.
    Gpu,
    /// The CPU paths only (fast paths where a stage has one, else the references).
    Cpu,
}

/// Knobs used by tests and benchmarks; the defaults are what users get.
#[derive(Debug, Clone, Default)]
pub struct GpuOptions {
    /// Pretend the device binds at most this many bytes per storage binding
    /// (rounded down to the segment granule). Lets small tests walk the same
    /// multi-segment code paths that a 2^26-key sort walks on lavapipe.
    pub binding_cap_bytes: Option<u64>,
    /// Fill every new storage buffer with this word, so that a kernel which
    /// forgets to write an element shows up as a mismatch instead of a lucky 0.
    pub sentinel: Option<u32>,
    /// Only accept an adapter whose name contains this (case-insensitive);
    /// `OMNISPLAT_ADAPTER` sets it from the environment.
    pub adapter_name: Option<String>,
    /// Fail every device allocation after this many with
    /// [`Error::OutOfMemory`], as a full device would: the fault test of the
    /// stages' bad-input handling. `OMNISPLAT_GPU_OOM_AFTER` sets it.
    pub fail_allocations_after: Option<u64>,
    /// Time every dispatch with timestamp queries when the adapter has
    /// `TIMESTAMP_QUERY` (each batch then waits once to read them, so host
    /// waits grow: a profiling mode, off by default). `OMNISPLAT_PROFILE=1`.
    pub profile: bool,
}

/// What `omnisplat info` prints and every `stage.json` records.
#[derive(Debug, Clone, Serialize)]
pub struct AdapterReport {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
    pub software: bool,
    pub max_buffer_size: u64,
    pub max_storage_buffer_binding_size: u64,
    pub max_storage_buffers_per_shader_stage: u32,
    pub max_compute_workgroups_per_dimension: u32,
    pub max_compute_invocations_per_workgroup: u32,
    pub max_compute_workgroup_storage_size: u32,
    pub max_texture_dimension_2d: u32,
    pub min_storage_buffer_offset_alignment: u32,
}

/// Where the heavy work of a stage runs.
#[derive(Clone)]
pub enum Compute {
    Gpu(Arc<GpuContext>),
    Cpu,
}

impl Compute {
    /// Open compute as the user asked. `auto` logs once when it falls back.
    pub fn open(choice: DeviceChoice) -> Result<Compute> {
        Self::open_with(choice, GpuOptions::default())
    }

    pub fn open_with(choice: DeviceChoice, options: GpuOptions) -> Result<Compute> {
        match choice {
            DeviceChoice::Cpu => Ok(Compute::Cpu),
            DeviceChoice::Gpu => Ok(Compute::Gpu(Arc::new(GpuContext::new(options)?))),
            DeviceChoice::Auto => match GpuContext::new(options) {
                Ok(ctx) if ctx.report().software => {
                    // Expected on machines without a GPU: a note, not a warning.
                    tracing::info!(
                        "the only GPU adapter is a software one ({}); running the CPU paths, which are faster (pass --device gpu to use it)",
                        ctx.report().name
                    );
                    Ok(Compute::Cpu)
                }
                Ok(ctx) => Ok(Compute::Gpu(Arc::new(ctx))),
                Err(Error::NoAdapter(why)) => {
                    tracing::warn!(
                        "no GPU adapter ({why}); running the CPU paths (pass --device gpu to make this an error)"
                    );
                    Ok(Compute::Cpu)
                }
                Err(e) => Err(e),
            },
        }
    }

    pub fn gpu(&self) -> Option<&Arc<GpuContext>> {
        match self {
            Compute::Gpu(g) => Some(g),
            Compute::Cpu => None,
        }
    }

    /// A short name for logs and `stage.json`.
    pub fn device_name(&self) -> String {
        match self {
            Compute::Gpu(g) => format!("{} ({})", g.report().name, g.report().backend),
            Compute::Cpu => "cpu".to_string(),
        }
    }

    /// Peak tracked device bytes so far (0 on the CPU path).
    pub fn peak_device_bytes(&self) -> u64 {
        self.gpu().map_or(0, |g| g.memory().peak_bytes)
    }

    /// Host <-> device traffic so far (all zero on the CPU path).
    pub fn traffic(&self) -> Traffic {
        self.gpu().map_or(Traffic::default(), |g| g.traffic())
    }

    /// Traffic of the current stage (since its accounting started).
    pub fn stage_traffic(&self) -> Traffic {
        self.gpu()
            .map_or(Traffic::default(), |g| g.traffic_since_mark())
    }
}

/// An open device and queue plus the bookkeeping every kernel wrapper uses.
pub struct GpuContext {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    report: AdapterReport,
    limits: wgpu::Limits,
    options: GpuOptions,
    tracker: Arc<MemoryTracker>,
    /// First uncaptured error since the last [`GpuContext::check`].
    error_sink: Arc<Mutex<Option<String>>>,
    lost: Arc<AtomicBool>,
    lost_reason: Arc<Mutex<String>>,
    kernels: Mutex<HashMap<(&'static str, &'static str), Arc<Kernel>>>,
    counters: Arc<TrafficCounters>,
    pool: Arc<BufferPool>,
    /// Uniform chunks not in a recording batch.
    uniform_chunks: Mutex<Vec<TrackedBuffer>>,
    /// The readback staging buffer, grown on demand and kept.
    staging: Mutex<Option<TrackedBuffer>>,
    /// Sentinel words for scratch buffers (test option only).
    sentinel_src: Mutex<Option<Arc<TrackedBuffer>>>,
    traffic_mark: Mutex<Traffic>,
    /// Constant tables kernels read (uploaded once per device).
    constants: Mutex<HashMap<&'static str, Arc<TrackedBuffer>>>,
    /// Dispatches are timed (profile option and TIMESTAMP_QUERY).
    profiling: bool,
    /// Device seconds per `shader::entry` since the stage mark.
    kernel_times: Mutex<std::collections::BTreeMap<String, KernelTime>>,
}

/// Device time of one kernel over the dispatches timed since the stage mark.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct KernelTime {
    pub dispatches: u64,
    pub seconds: f64,
}

impl std::fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GpuContext")
            .field("adapter", &self.report.name)
            .finish()
    }
}

fn adapter_rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

impl GpuContext {
    /// Open the best adapter: hardware before software, then by enumeration order.
    pub fn new(mut options: GpuOptions) -> Result<GpuContext> {
        if options.adapter_name.is_none() {
            options.adapter_name = std::env::var("OMNISPLAT_ADAPTER").ok();
        }
        if std::env::var("OMNISPLAT_PROFILE").as_deref() == Ok("1") {
            options.profile = true;
        }
        if options.fail_allocations_after.is_none() {
            options.fail_allocations_after = std::env::var("OMNISPLAT_GPU_OOM_AFTER")
                .ok()
                .and_then(|v| v.parse().ok());
        }
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        desc.backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
        let instance = wgpu::Instance::new(desc);
        let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        if let Some(want) = &options.adapter_name {
            let want = want.to_lowercase();
            adapters.retain(|a| a.get_info().name.to_lowercase().contains(&want));
        }
        adapters.sort_by_key(|a| adapter_rank(a.get_info().device_type));
        let adapter = adapters.into_iter().next().ok_or_else(|| {
            Error::NoAdapter(match &options.adapter_name {
                Some(n) => format!("no adapter named like '{n}'"),
                None => "wgpu enumerated no adapter".to_string(),
            })
        })?;

        let info = adapter.get_info();
        // Ask for everything the adapter offers: the defaults cap storage
        // bindings at 128 MiB and buffers at 256 MiB even on a 16 GB card.
        let limits = adapter.limits();
        let profiling =
            options.profile && adapter.features().contains(wgpu::Features::TIMESTAMP_QUERY);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("omnisplat"),
            required_features: if profiling {
                wgpu::Features::TIMESTAMP_QUERY
            } else {
                wgpu::Features::empty()
            },
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::default(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::NoAdapter(format!("{}: request_device failed: {e}", info.name)))?;

        let error_sink = Arc::new(Mutex::new(None::<String>));
        let sink = error_sink.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            let mut slot = sink.lock().unwrap_or_else(|p| p.into_inner());
            if slot.is_none() {
                *slot = Some(e.to_string());
            }
        }));
        let lost = Arc::new(AtomicBool::new(false));
        let lost_reason = Arc::new(Mutex::new(String::new()));
        {
            let lost = lost.clone();
            let lost_reason = lost_reason.clone();
            device.set_device_lost_callback(move |reason, msg| {
                lost.store(true, Ordering::SeqCst);
                *lost_reason.lock().unwrap_or_else(|p| p.into_inner()) =
                    format!("{reason:?}: {msg}");
            });
        }

        let report = AdapterReport {
            name: info.name.clone(),
            backend: format!("{:?}", info.backend),
            device_type: format!("{:?}", info.device_type),
            driver: info.driver.clone(),
            driver_info: info.driver_info.clone(),
            software: info.device_type == wgpu::DeviceType::Cpu,
            max_buffer_size: limits.max_buffer_size,
            max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
            max_storage_buffers_per_shader_stage: limits.max_storage_buffers_per_shader_stage,
            max_compute_workgroups_per_dimension: limits.max_compute_workgroups_per_dimension,
            max_compute_invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
            max_compute_workgroup_storage_size: limits.max_compute_workgroup_storage_size,
            max_texture_dimension_2d: limits.max_texture_dimension_2d,
            min_storage_buffer_offset_alignment: limits.min_storage_buffer_offset_alignment,
        };
        tracing::info!(
            adapter = %report.name,
            backend = %report.backend,
            software = report.software,
            "opened GPU adapter"
        );
        Ok(GpuContext {
            device,
            queue,
            report,
            limits,
            options,
            tracker: Arc::new(MemoryTracker::default()),
            error_sink,
            lost,
            lost_reason,
            kernels: Mutex::new(HashMap::new()),
            counters: Arc::new(TrafficCounters::default()),
            pool: Arc::new(BufferPool::default()),
            uniform_chunks: Mutex::new(Vec::new()),
            staging: Mutex::new(None),
            sentinel_src: Mutex::new(None),
            traffic_mark: Mutex::new(Traffic::default()),
            constants: Mutex::new(HashMap::new()),
            profiling,
            kernel_times: Mutex::new(std::collections::BTreeMap::new()),
        })
    }

    pub fn report(&self) -> &AdapterReport {
        &self.report
    }

    pub fn limits(&self) -> &wgpu::Limits {
        &self.limits
    }

    pub fn options(&self) -> &GpuOptions {
        &self.options
    }

    pub fn memory(&self) -> MemoryStats {
        self.tracker.stats()
    }

    /// The traffic counters (for the conformance runner's largest-dispatch check).
    pub fn traffic_counters(&self) -> &Arc<TrafficCounters> {
        &self.counters
    }

    /// Host <-> device traffic since the context opened.
    pub fn traffic(&self) -> Traffic {
        self.counters.snapshot()
    }

    pub(crate) fn pool(&self) -> &BufferPool {
        &self.pool
    }

    /// Storage buffers the pool handed out again instead of allocating.
    pub fn pool_reuses(&self) -> u64 {
        self.pool.reused()
    }

    /// Bytes of idle buffers the pool holds (counted as live).
    pub fn pool_idle_bytes(&self) -> u64 {
        self.pool.idle_bytes()
    }

    /// Give the pool's idle buffers (and the readback staging buffer) back to
    /// the device; stages call this when they end.
    pub fn trim_pool(&self) -> u64 {
        let staging = self
            .staging
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
            .map_or(0, |b| b.capacity());
        self.pool.trim(&self.tracker) + staging
    }

    /// Start recording a chain of kernels (see [`Batch`]).
    pub fn batch(&self, label: &str) -> Batch<'_> {
        Batch::new(self, label)
    }

    /// Start a stage's accounting: the peak restarts from what is live now,
    /// and [`GpuContext::traffic_since_mark`] counts from here.
    pub fn reset_peak_memory(&self) {
        self.tracker.reset_peak();
        *self.traffic_mark.lock().unwrap_or_else(|p| p.into_inner()) = self.counters.snapshot();
        self.kernel_times
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clear();
    }

    /// Destroy the device, as a driver reset would: every later call fails
    /// with [`Error::DeviceLost`]. For the fault tests of lost-device handling.
    pub fn destroy_device(&self) {
        self.device.destroy();
    }

    /// Whether dispatches are being timed (see [`GpuOptions::profile`]).
    pub fn profiling(&self) -> bool {
        self.profiling
    }

    pub(crate) fn add_kernel_time(&self, kernel: String, seconds: f64) {
        let mut t = self.kernel_times.lock().unwrap_or_else(|p| p.into_inner());
        let e = t.entry(kernel).or_default();
        e.dispatches += 1;
        e.seconds += seconds;
    }

    /// Device time per kernel since the stage mark (empty unless profiling).
    pub fn kernel_times(&self) -> std::collections::BTreeMap<String, KernelTime> {
        self.kernel_times
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .clone()
    }

    /// Traffic since the last [`GpuContext::reset_peak_memory`].
    pub fn traffic_since_mark(&self) -> Traffic {
        let mark = *self.traffic_mark.lock().unwrap_or_else(|p| p.into_inner());
        self.counters.snapshot().since(&mark)
    }

    /// Bytes one storage binding may span here: the device limit, or the
    /// test cap, whichever is smaller, also bounded by `max_buffer_size`.
    pub fn binding_cap_bytes(&self) -> u64 {
        let dev = self
            .limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size);
        match self.options.binding_cap_bytes {
            Some(c) => c.min(dev),
            None => dev,
        }
    }

    /// An error unless `bytes` fit one storage binding here.
    pub fn check_binding(&self, what: &str, bytes: u64) -> Result<()> {
        let cap = self.binding_cap_bytes();
        if bytes > cap {
            return Err(Error::OverLimit {
                what: what.to_string(),
                requested: bytes,
                limit: cap,
                limit_name: "max_storage_buffer_binding_size",
            });
        }
        Ok(())
    }

    /// Create a buffer, counted by the tracker. Sizes over the device limits
    /// and allocation failures come back as errors, not panics.
    pub fn create_buffer(
        &self,
        label: &str,
        size: u64,
        usage: wgpu::BufferUsages,
    ) -> Result<TrackedBuffer> {
        self.check_buffer_size(label, size)?;
        // wgpu rejects zero-sized bindings; keep at least one word.
        let size = size.max(4).next_multiple_of(4);
        let buffer = self.raw_buffer(label, size, usage)?;
        let tracked = TrackedBuffer::new(buffer, self.tracker.clone());
        if let Some(word) = self.options.sentinel {
            if usage.contains(wgpu::BufferUsages::STORAGE)
                && usage.contains(wgpu::BufferUsages::COPY_DST)
            {
                self.fill_words(&tracked, word);
            }
        }
        Ok(tracked)
    }

    /// An untracked wgpu buffer; allocation failures become typed errors.
    fn raw_buffer(
        &self,
        label: &str,
        size: u64,
        usage: wgpu::BufferUsages,
    ) -> Result<wgpu::Buffer> {
        if let Some(limit) = self.options.fail_allocations_after {
            if self.tracker.stats().allocations >= limit {
                return Err(Error::OutOfMemory(format!(
                    "buffer '{label}' of {size} bytes: the device is full (fail_allocations_after = {limit})"
                )));
            }
        }
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage,
            mapped_at_creation: false,
        });
        if let Some(e) = pollster::block_on(validation.pop()) {
            return Err(Error::Gpu {
                context: format!("creating buffer '{label}' of {size} bytes"),
                message: e.to_string(),
            });
        }
        if let Some(e) = pollster::block_on(oom.pop()) {
            return Err(Error::OutOfMemory(format!(
                "buffer '{label}' of {size} bytes: {e}"
            )));
        }
        Ok(buffer)
    }

    /// A storage buffer kernels read and write, that transfers can reach;
    /// from the pool when one of its size class is idle (see [`super::memory`]).
    pub fn storage_buffer(&self, label: &str, size: u64) -> Result<TrackedBuffer> {
        let tracked = self.pooled_buffer(label, size, |capacity, usage| {
            self.pool.take(capacity, usage)
        })?;
        if let Some(word) = self.options.sentinel {
            self.fill_words(&tracked, word);
        }
        Ok(tracked)
    }

    /// A storage buffer of exactly `size` bytes (rounded to a word) that is
    /// not pooled: destroyed when dropped. For long-lived arrays whose size
    /// is known and that dominate a stage's memory, such as the trainer's
    /// per-Gaussian state: a pooled buffer may be up to an eighth larger
    /// than asked (its size class) and lingers idle after it is dropped,
    /// which is right for per-call scratch and wrong for the bulk of a
    /// memory budget. Same usages as [`GpuContext::storage_buffer`].
    pub fn resident_buffer(&self, label: &str, size: u64) -> Result<TrackedBuffer> {
        // create_buffer fills a test context's sentinel (STORAGE | COPY_DST).
        self.create_buffer(label, size, POOLED_USAGE)
    }

    /// A storage buffer for a recording batch whose contents only that
    /// batch's commands produce (see [`super::Batch::scratch`]); it may be one
    /// the batch released, unless `exclude` says it is still to be read back.
    pub(crate) fn scratch_buffer(
        &self,
        label: &str,
        size: u64,
        reserve: u64,
        exclude: &dyn Fn(&wgpu::Buffer) -> bool,
    ) -> Result<TrackedBuffer> {
        self.pooled_buffer_reserving(label, size, reserve, |capacity, usage| {
            self.pool.take_scratch(capacity, usage, exclude)
        })
    }

    /// An error unless one buffer of `size` bytes is within `max_buffer_size`.
    fn check_buffer_size(&self, label: &str, size: u64) -> Result<()> {
        if size > self.limits.max_buffer_size {
            return Err(Error::OverLimit {
                what: format!("buffer '{label}'"),
                requested: size,
                limit: self.limits.max_buffer_size,
                limit_name: "max_buffer_size",
            });
        }
        Ok(())
    }

    /// A pooled storage buffer: what `take` finds idle in the pool, else a
    /// new allocation of the size class (after making room under the cap).
    fn pooled_buffer(
        &self,
        label: &str,
        size: u64,
        take: impl FnOnce(u64, wgpu::BufferUsages) -> Option<wgpu::Buffer>,
    ) -> Result<TrackedBuffer> {
        self.pooled_buffer_reserving(label, size, 0, take)
    }

    /// As [`Self::pooled_buffer`], allocated (and matched in the pool) at
    /// the size class of `reserve` bytes when that is larger than `size`.
    fn pooled_buffer_reserving(
        &self,
        label: &str,
        size: u64,
        reserve: u64,
        take: impl FnOnce(u64, wgpu::BufferUsages) -> Option<wgpu::Buffer>,
    ) -> Result<TrackedBuffer> {
        let usage = POOLED_USAGE;
        self.check_buffer_size(label, size)?;
        let size = size.max(4).next_multiple_of(4);
        let wanted = size.max(reserve.min(self.limits.max_buffer_size));
        let capacity = size_class(wanted).min(self.limits.max_buffer_size.max(wanted));
        let (buffer, fresh) = match take(capacity, usage) {
            Some(b) => (b, false),
            None => {
                self.pool.make_room(capacity, &self.tracker);
                (self.raw_buffer(label, capacity, usage)?, true)
            }
        };
        Ok(TrackedBuffer::pooled(
            buffer,
            size,
            self.tracker.clone(),
            self.pool.clone(),
            fresh,
        ))
    }

    /// A buffer of at least `bytes` holding the test sentinel, to copy from
    /// in command order (see [`super::Batch::scratch`]).
    pub(crate) fn sentinel_source(&self, bytes: u64) -> Result<Option<Arc<TrackedBuffer>>> {
        let Some(word) = self.options.sentinel else {
            return Ok(None);
        };
        let mut slot = self.sentinel_src.lock().unwrap_or_else(|p| p.into_inner());
        if slot.as_ref().is_none_or(|b| b.size() < bytes) {
            let b = self.create_buffer(
                "sentinel source",
                size_class(bytes),
                wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            )?;
            self.fill_words(&b, word);
            // A batch that copied from the smaller one holds its own Arc.
            *slot = Some(Arc::new(b));
        }
        Ok(slot.clone())
    }

    /// A constant table (a kernel's lookup data), uploaded on first use and
    /// kept for the life of the device.
    pub fn constant_words(
        &self,
        name: &'static str,
        make: impl FnOnce() -> Vec<u32>,
    ) -> Result<Arc<TrackedBuffer>> {
        let mut map = self.constants.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(b) = map.get(name) {
            return Ok(b.clone());
        }
        let words = make();
        let b = self.create_buffer(
            name,
            words.len() as u64 * 4,
            wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC,
        )?;
        self.write_words(&b, 0, &words);
        let b = Arc::new(b);
        map.insert(name, b.clone());
        Ok(b)
    }

    /// A uniform chunk for a recording batch.
    pub(crate) fn take_uniform_chunk(&self) -> Result<TrackedBuffer> {
        if let Some(b) = self
            .uniform_chunks
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .pop()
        {
            return Ok(b);
        }
        self.create_buffer(
            "uniform chunk",
            UNIFORM_CHUNK,
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        )
    }

    pub(crate) fn return_uniform_chunk(&self, chunk: TrackedBuffer) {
        let mut chunks = self
            .uniform_chunks
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        // A few stay for the next batch; more than that were a burst.
        if chunks.len() < 16 {
            chunks.push(chunk);
        }
    }

    /// The staging buffer, at least `bytes` large (locked while in use).
    pub(crate) fn staging(
        &self,
        bytes: u64,
    ) -> Result<std::sync::MutexGuard<'_, Option<TrackedBuffer>>> {
        let mut slot = self.staging.lock().unwrap_or_else(|p| p.into_inner());
        let need = bytes.max(4);
        if slot.as_ref().is_none_or(|b| b.capacity() < need) {
            *slot = None;
            let capacity = size_class(need).min(STAGING_MAX.max(need));
            *slot = Some(self.create_buffer(
                "readback staging",
                capacity,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            )?);
        }
        Ok(slot)
    }

    /// Map the first `bytes` of the staging buffer once the queue is idle
    /// (one host wait), copy them out, unmap.
    pub(crate) fn map_staging(
        &self,
        slot: &mut std::sync::MutexGuard<'_, Option<TrackedBuffer>>,
        bytes: u64,
        context: &str,
    ) -> Result<Vec<u8>> {
        let result = self.map_staging_once(slot, bytes, context);
        if result.is_err() {
            // A failed wait leaves the map pending: drop the buffer, so the
            // next readback makes a fresh one instead of failing on it.
            if let Some(b) = slot.take() {
                b.unmap();
            }
        }
        result
    }

    fn map_staging_once(
        &self,
        slot: &mut std::sync::MutexGuard<'_, Option<TrackedBuffer>>,
        bytes: u64,
        context: &str,
    ) -> Result<Vec<u8>> {
        let staging = slot.as_ref().expect("staging allocated");
        let (tx, rx) = std::sync::mpsc::channel();
        staging.map_async(wgpu::MapMode::Read, 0..bytes, move |r| {
            let _ = tx.send(r);
        });
        self.wait(None, context)?;
        match rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                return Err(Error::Gpu {
                    context: format!("{context}: mapping the readback buffer"),
                    message: e.to_string(),
                })
            }
            Err(_) => {
                return Err(Error::DeviceLost(format!(
                    "{context}: readback map callback dropped"
                )))
            }
        }
        let out = {
            let view = staging.get_mapped_range(0..bytes).map_err(|e| Error::Gpu {
                context: format!("{context}: reading the mapped range"),
                message: e.to_string(),
            })?;
            view.to_vec()
        };
        staging.unmap();
        Ok(out)
    }

    /// Queue a host -> device write (it lands before the commands of the
    /// next submission, so before anything a recording batch holds).
    pub fn write_bytes(&self, buffer: &wgpu::Buffer, offset: u64, bytes: &[u8]) {
        if bytes.is_empty() {
            return;
        }
        self.counters.uploaded(bytes.len() as u64);
        self.queue.write_buffer(buffer, offset, bytes);
    }

    /// [`GpuContext::write_bytes`] of u32 words at word `first`.
    pub fn write_words(&self, buffer: &wgpu::Buffer, first: u64, words: &[u32]) {
        self.write_bytes(buffer, first * 4, bytemuck::cast_slice(words));
    }

    pub(crate) fn submit(&self, encoder: wgpu::CommandEncoder) -> wgpu::SubmissionIndex {
        self.counters.submitted();
        self.queue.submit(Some(encoder.finish()))
    }

    /// Fill a whole buffer with one 32-bit word, in bounded chunks. A test
    /// aid (the sentinel), so it is not counted as upload traffic.
    pub(crate) fn fill_words(&self, buffer: &wgpu::Buffer, word: u32) {
        const CHUNK: u64 = 16 << 20;
        let chunk: Vec<u32> = vec![word; (CHUNK / 4) as usize];
        let size = buffer.size();
        let mut offset = 0;
        while offset < size {
            let n = (size - offset).min(CHUNK);
            self.queue.write_buffer(
                buffer,
                offset,
                bytemuck::cast_slice(&chunk[..(n / 4) as usize]),
            );
            offset += n;
        }
    }

    /// Compile (once) and return the kernel `entry` of `shader`.
    pub fn kernel(
        &self,
        shader: &'static str,
        source: &'static str,
        entry: &'static str,
    ) -> Result<Arc<Kernel>> {
        let mut cache = self.kernels.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(k) = cache.get(&(shader, entry)) {
            return Ok(k.clone());
        }
        let k = Arc::new(Kernel::new(self, shader, source, entry)?);
        cache.insert((shader, entry), k.clone());
        Ok(k)
    }

    /// Submit, wait, and turn any error the device reported into an [`Error`].
    pub fn submit_and_wait(&self, encoder: wgpu::CommandEncoder, context: &str) -> Result<()> {
        let index = self.submit(encoder);
        self.wait(Some(index), context)
    }

    /// Block until the queue (or one submission) is done: one host wait.
    pub(crate) fn wait(&self, index: Option<wgpu::SubmissionIndex>, context: &str) -> Result<()> {
        self.counters.waited();
        let poll = self.device.poll(wgpu::PollType::Wait {
            submission_index: index,
            timeout: None,
        });
        if let Err(e) = poll {
            return Err(self.classify(context, e.to_string()));
        }
        self.check(context)
    }

    /// Report the first error recorded since the last check.
    pub fn check(&self, context: &str) -> Result<()> {
        if self.lost.load(Ordering::SeqCst) {
            let why = self
                .lost_reason
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .clone();
            return Err(Error::DeviceLost(format!("{context}: {why}")));
        }
        let taken = self
            .error_sink
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take();
        match taken {
            Some(msg) => Err(self.classify(context, msg)),
            None => Ok(()),
        }
    }

    fn classify(&self, context: &str, message: String) -> Error {
        let lower = message.to_lowercase();
        if self.lost.load(Ordering::SeqCst)
            || lower.contains("device lost")
            || lower.contains("lost") && lower.contains("device")
        {
            Error::DeviceLost(format!("{context}: {message}"))
        } else if lower.contains("out of memory") || lower.contains("outofmemory") {
            Error::OutOfMemory(format!("{context}: {message}"))
        } else {
            Error::Gpu {
                context: context.to_string(),
                message,
            }
        }
    }
}
