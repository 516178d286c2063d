//! The device-resident copies of [`Gaussians`] (parameters, gradients and
//! Adam moments all use this shape) and of the per-Gaussian splats: one
//! storage buffer per parameter group, uploaded once and kept on the
//! device for the whole of training. Kernel wrappers take these by
//! reference and record into a [`Batch`]; only the host-facing helpers
//! here move bytes across the bus.

use crate::error::Result;
use crate::gpu::{Batch, GpuContext, ReadSlot, Readback, TrackedBuffer};

use super::types::{Gaussians, Splat2d, Splat2dGrad, SH_REST};

/// Floats per Gaussian of each group, in [`DeviceGaussians::groups`] order.
pub const GROUP_FLOATS: [usize; 6] = [3, 3, 4, 1, 3, SH_REST];
/// Group names (labels, learning-rate tables, `stage.json`).
pub const GROUP_NAMES: [&str; 6] = [
    "means",
    "log_scales",
    "quats",
    "opacity_logits",
    "sh_dc",
    "sh_rest",
];

/// Bytes per Gaussian of one [`DeviceGaussians`] (236 at SH degree 3).
pub const BYTES_PER_GAUSSIAN: u64 = 4 * (3 + 3 + 4 + 1 + 3 + SH_REST as u64);

/// [`Gaussians`] on the device: one flat `f32` buffer per group, in the
/// same element order as the host arrays.
#[derive(Debug)]
pub struct DeviceGaussians {
    pub len: u32,
    pub means: TrackedBuffer,
    pub log_scales: TrackedBuffer,
    pub quats: TrackedBuffer,
    pub opacity_logits: TrackedBuffer,
    pub sh_dc: TrackedBuffer,
    pub sh_rest: TrackedBuffer,
}

/// Pending reads of every group (see [`DeviceGaussians::read`]).
pub struct GaussiansRead {
    slots: [ReadSlot; 6],
    len: usize,
}

impl DeviceGaussians {
    /// `n` Gaussians' worth of buffers, not cleared. Resident (exact size,
    /// unpooled: see [`GpuContext::resident_buffer`]): these are most of a
    /// trainer's device bytes and live for the whole run.
    pub fn uninit(ctx: &GpuContext, label: &str, n: u32) -> Result<DeviceGaussians> {
        let make = |g: usize| -> Result<TrackedBuffer> {
            let what = format!("{label} {}", GROUP_NAMES[g]);
            let bytes = (n as u64 * GROUP_FLOATS[g] as u64 * 4).max(4);
            ctx.check_binding(&what, bytes)?;
            ctx.resident_buffer(&what, bytes)
        };
        let groups: Vec<TrackedBuffer> = (0..GROUP_NAMES.len()).map(make).collect::<Result<_>>()?;
        Ok(DeviceGaussians::from_groups(n, groups))
    }

    /// `n` Gaussians' worth of zeroed buffers (gradients, Adam moments),
    /// cleared on the device (one submission, nothing uploaded).
    pub fn zeros(ctx: &GpuContext, label: &str, n: u32) -> Result<DeviceGaussians> {
        let d = DeviceGaussians::uninit(ctx, label, n)?;
        let mut batch = ctx.batch(&format!("{label} zeros"));
        for b in d.groups() {
            batch.clear(b, b.size());
        }
        batch.submit()?;
        Ok(d)
    }

    /// Upload `g` into new buffers.
    pub fn upload(ctx: &GpuContext, label: &str, g: &Gaussians) -> Result<DeviceGaussians> {
        let d = DeviceGaussians::uninit(ctx, label, g.len() as u32)?;
        d.write(ctx, g);
        Ok(d)
    }

    /// From six buffers in [`GROUP_NAMES`] order.
    pub fn from_groups(len: u32, groups: Vec<TrackedBuffer>) -> DeviceGaussians {
        let [means, log_scales, quats, opacity_logits, sh_dc, sh_rest]: [TrackedBuffer; 6] =
            groups.try_into().expect("six parameter groups");
        DeviceGaussians {
            len,
            means,
            log_scales,
            quats,
            opacity_logits,
            sh_dc,
            sh_rest,
        }
    }

    /// The six buffers in [`GROUP_NAMES`] order, by value.
    pub fn into_groups(self) -> [TrackedBuffer; 6] {
        [
            self.means,
            self.log_scales,
            self.quats,
            self.opacity_logits,
            self.sh_dc,
            self.sh_rest,
        ]
    }

    /// Overwrite every group with `g` (same length) through the queue.
    pub fn write(&self, ctx: &GpuContext, g: &Gaussians) {
        assert_eq!(g.len(), self.len as usize, "DeviceGaussians::write length");
        ctx.write_bytes(&self.means, 0, bytemuck::cast_slice(&g.means));
        ctx.write_bytes(&self.log_scales, 0, bytemuck::cast_slice(&g.log_scales));
        ctx.write_bytes(&self.quats, 0, bytemuck::cast_slice(&g.quats));
        ctx.write_bytes(
            &self.opacity_logits,
            0,
            bytemuck::cast_slice(&g.opacity_logits),
        );
        ctx.write_bytes(&self.sh_dc, 0, bytemuck::cast_slice(&g.sh_dc));
        ctx.write_bytes(&self.sh_rest, 0, bytemuck::cast_slice(&g.sh_rest));
    }

    /// The six buffers in [`GROUP_NAMES`] order.
    pub fn groups(&self) -> [&TrackedBuffer; 6] {
        [
            &self.means,
            &self.log_scales,
            &self.quats,
            &self.opacity_logits,
            &self.sh_dc,
            &self.sh_rest,
        ]
    }

    /// Ask `batch` for every group; decode with [`GaussiansRead::decode`].
    pub fn read(&self, batch: &mut Batch<'_>) -> GaussiansRead {
        let n = self.len as u64;
        let groups = self.groups();
        let slots =
            std::array::from_fn(|g| batch.read(groups[g], 0, n * GROUP_FLOATS[g] as u64 * 4));
        GaussiansRead {
            slots,
            len: self.len as usize,
        }
    }

    /// Device bytes of the six buffers.
    pub fn bytes(&self) -> u64 {
        self.groups().iter().map(|b| b.size()).sum()
    }
}

impl GaussiansRead {
    pub fn decode(self, back: &Readback) -> Gaussians {
        let f = |g: usize| -> Vec<f32> {
            let mut v: Vec<f32> = bytemuck::pod_collect_to_vec(back.bytes(self.slots[g]));
            v.truncate(self.len * GROUP_FLOATS[g]);
            v
        };
        let three = |v: Vec<f32>| -> Vec<[f32; 3]> {
            v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
        };
        Gaussians {
            means: three(f(0)),
            log_scales: three(f(1)),
            quats: f(2)
                .chunks_exact(4)
                .map(|c| [c[0], c[1], c[2], c[3]])
                .collect(),
            opacity_logits: f(3),
            sh_dc: three(f(4)),
            sh_rest: f(5),
        }
    }
}

/// Upload splat records (tests, and the rasterizer run on its own).
pub fn upload_splats(ctx: &GpuContext, label: &str, s: &[Splat2d]) -> Result<TrackedBuffer> {
    let bytes = (std::mem::size_of_val(s) as u64).max(4);
    ctx.check_binding(label, bytes)?;
    let b = ctx.storage_buffer(label, bytes)?;
    ctx.write_bytes(&b, 0, bytemuck::cast_slice(s));
    Ok(b)
}

/// Decode splat records read back from the device.
pub fn decode_splats(bytes: &[u8], n: usize) -> Vec<Splat2d> {
    let mut v: Vec<Splat2d> = bytemuck::pod_collect_to_vec(&bytes[..n * 48]);
    v.truncate(n);
    v
}

/// Decode splat gradients read back from the device.
pub fn decode_splat_grads(bytes: &[u8], n: usize) -> Vec<Splat2dGrad> {
    bytemuck::pod_collect_to_vec(&bytes[..n * std::mem::size_of::<Splat2dGrad>()])
}
