//! The GPU runtime every kernel stands on: adapter choice, byte-accounted
//! and pooled buffers, batches (many dispatches, one submission, one wait,
//! readbacks of only what the host needs), traffic counters and a cost
//! model, segmented (chunked) arrays, dispatch folding and pipeline
//! creation. Kernels live in `crate::kernels`, one module each.

mod batch;
mod context;
mod cost_model;
mod counters;
mod dispatch;
mod memory;
mod pipeline;
mod segmented;
mod transfer;

pub use batch::{Batch, ReadSlot, Readback, STAGING_MAX};
pub use context::{AdapterReport, Compute, DeviceChoice, GpuContext, GpuOptions, KernelTime};
pub use cost_model::{CostEstimate, CostModel};
pub use counters::{Traffic, TrafficCounters};
pub use dispatch::{fold_workgroups, WorkgroupGrid};
pub use memory::{size_class, MemoryStats, MemoryTracker, TrackedBuffer, IDLE_CAP_BYTES};
pub use pipeline::{reflect, reflect_bindings, Binding, Kernel, Reflected};
pub use segmented::{SegmentedBuffer, SegmentedRead, SEGMENT_GRANULE};

/// A `vec4<f32>` for uniform blocks laid out by encase; also plain bytes, so
/// a dense generated struct holding it can be cast from a readback.
#[repr(transparent)]
#[derive(Debug, Clone, Copy, PartialEq, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Vec4f(pub [f32; 4]);

impl AsRef<[f32; 4]> for Vec4f {
    fn as_ref(&self) -> &[f32; 4] {
        &self.0
    }
}

impl AsMut<[f32; 4]> for Vec4f {
    fn as_mut(&mut self) -> &mut [f32; 4] {
        &mut self.0
    }
}

impl From<[f32; 4]> for Vec4f {
    fn from(v: [f32; 4]) -> Self {
        Vec4f(v)
    }
}

encase::impl_vector!(4, Vec4f, f32; using AsRef AsMut From);
