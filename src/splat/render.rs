//! The device-resident rasterizer the trainer calls every iteration: tile
//! binning, forward rasterization and the backward pass of
//! `kernels::splat_{intersect, raster_fwd, raster_bwd}`, chained in the
//! caller's batches with the data left on the device.
//!
//! Per iteration:
//!
//! ```ignore
//! let mut batch = ctx.batch("train step");
//! // ... project the Gaussians into `splats` (n records) ...
//! let (mut batch, back) = renderer.forward(batch, &splats, n, &cam, background)?;
//! // ... loss kernel reads renderer.image()?, writes dL/dimage into `v_image` ...
//! renderer.backward(&mut batch, &splats, &v_image, None, &splat_grads)?;
//! // ... projection backward, Adam ...
//! batch.submit()?;
//! ```
//!
//! Submissions and host waits: [`Renderer::forward`] finishes the batch it
//! is given (one submission, **one host wait**, for the intersection count
//! that sizes the tile sort, the only value the host needs) and returns a
//! fresh batch with the rest of the forward pass recorded in it (no
//! submission). [`Renderer::backward`] only records. So a training step
//! costs two submissions and one wait, plus whatever the caller reads.
//!
//! Memory: the image (12 bytes per pixel), final transmittance, depth and
//! last contributor (4 + 4 + 4) are the renderer's own buffers, kept across calls
//! and reallocated only when the image size changes. The bins (about 20
//! bytes per intersection and 24 per Gaussian, see
//! `kernels::splat_intersect`) and the backward's gradient slots (40 bytes
//! per intersection) come from the context's buffer pool each call: their
//! lengths follow the intersection count, and the pool hands the same
//! buffers back while the count stays within a size class (12.5 %) and
//! under its idle cap. [`Renderer::device_bytes`] counts what the renderer
//! holds.
//!
//! Limits: every per-intersection array must fit one storage binding (the
//! gradient slots, 40 bytes each, are the largest: 3.3 M intersections at
//! lavapipe's 128 MiB); on llvmpipe a tile may hold at most about 65 k
//! intersections (its loop limit per invocation; hardware has none).

use crate::error::{Error, Result};
use crate::gpu::{Batch, ReadSlot, Readback, TrackedBuffer};
use crate::kernels::splat_intersect::{self, DeviceBins};
use crate::kernels::{splat_raster_bwd, splat_raster_fwd};

use super::types::{Camera, RasterOutput};

/// What the last forward pass left on the device.
struct Frame {
    cam: Camera,
    background: [f32; 3],
    bins: DeviceBins,
}

/// Rasterizer state reused across iterations (see the module docs).
#[derive(Default)]
pub struct Renderer {
    frame: Option<Frame>,
    /// The most intersections of any forward pass so far: the bins, the
    /// tile sort and the gradient slots are allocated for this many, so
    /// their buffers keep one size class while the count changes view to
    /// view (one set in the pool, not one per class; see
    /// `crate::splat::memory_plan`).
    reserve: u32,
    image: Option<TrackedBuffer>,
    final_t: Option<TrackedBuffer>,
    depth: Option<TrackedBuffer>,
    last: Option<TrackedBuffer>,
}

/// Pending reads of a forward pass's outputs (see [`Renderer::read_output`]).
pub struct OutputRead {
    image: ReadSlot,
    final_t: ReadSlot,
    depth: ReadSlot,
    last: ReadSlot,
}

impl OutputRead {
    pub fn decode(&self, back: &Readback) -> RasterOutput {
        RasterOutput {
            image: back.floats(self.image),
            final_transmittance: back.floats(self.final_t),
            depth: back.floats(self.depth),
            last_contributor: back.words(self.last),
        }
    }
}

fn ensure(
    ctx: &crate::gpu::GpuContext,
    slot: &mut Option<TrackedBuffer>,
    label: &str,
    bytes: u64,
) -> Result<()> {
    if slot.as_ref().is_none_or(|b| b.size() != bytes) {
        *slot = None;
        ctx.check_binding(label, bytes)?;
        *slot = Some(ctx.storage_buffer(label, bytes)?);
    }
    Ok(())
}

impl Renderer {
    pub fn new() -> Renderer {
        Renderer::default()
    }

    /// Bin and rasterize `n` splat records of `splats` (48 bytes each, at
    /// least one record long) for `cam` over `background`. Records the depth
    /// sort and tile counts into `batch` (after whatever the caller recorded
    /// there, such as the projection), finishes it (the one host wait: the
    /// intersection count) and returns a new batch holding the emission,
    /// tile sort and forward rasterization, with the caller's readbacks from
    /// `batch`. The image, final transmittance and last contributor are
    /// valid once the returned batch has run.
    pub fn forward<'a>(
        &mut self,
        mut batch: Batch<'a>,
        splats: &TrackedBuffer,
        n: u32,
        cam: &Camera,
        background: [f32; 3],
    ) -> Result<(Batch<'a>, Readback)> {
        splat_raster_fwd::validate_background(background)?;
        let ctx = batch.ctx();
        self.frame = None;
        let ranked = splat_intersect::record_rank_and_count(&mut batch, splats, n, cam)?;
        let total = batch.read_words(&ranked.total, 0, 1);
        let back = batch.finish()?;
        let intersections = back.words(total)[0];
        let mut batch = ctx.batch("splat render");
        if intersections > self.reserve {
            // A new high-water mark: from here on every view's arrays are
            // allocated at its size class. The smaller ones idle in the pool
            // would only ever be counted, never used again: give them back.
            if self.reserve > 0 {
                ctx.trim_pool();
            }
            self.reserve = intersections;
        }
        let bins = splat_intersect::record_bins(
            &mut batch,
            splats,
            cam,
            ranked,
            intersections,
            self.reserve,
        )?;
        let pixels = cam.pixels() as u64;
        ensure(ctx, &mut self.image, "splat image", 12 * pixels)?;
        ensure(
            ctx,
            &mut self.final_t,
            "splat final transmittance",
            4 * pixels,
        )?;
        ensure(ctx, &mut self.depth, "splat depth", 4 * pixels)?;
        ensure(ctx, &mut self.last, "splat last contributor", 4 * pixels)?;
        splat_raster_fwd::record(
            &mut batch,
            splats,
            &bins,
            cam,
            background,
            self.image.as_ref().expect("allocated above"),
            self.final_t.as_ref().expect("allocated above"),
            self.depth.as_ref().expect("allocated above"),
            self.last.as_ref().expect("allocated above"),
        )?;
        self.frame = Some(Frame {
            cam: *cam,
            background,
            bins,
        });
        Ok((batch, back))
    }

    /// Record the backward pass of the last [`Renderer::forward`] into
    /// `batch`: `v_image` holds dL/dimage (interleaved RGB f32, 3 w h),
    /// `v_depth` (when a depth loss was formed) dL/d(depth render) and
    /// dL/d(final transmittance) per pixel (2 w h f32), and `out_grads`
    /// receives one `Splat2dGrad` (10 f32) per splat record, every one
    /// written (zeros for splats that touch no tile). `splats` must be the
    /// buffer the forward pass read, unchanged. No submission, no wait.
    pub fn backward(
        &mut self,
        batch: &mut Batch<'_>,
        splats: &TrackedBuffer,
        v_image: &TrackedBuffer,
        v_depth: Option<&TrackedBuffer>,
        out_grads: &TrackedBuffer,
    ) -> Result<()> {
        let frame = self.frame.as_ref().ok_or_else(|| {
            Error::InvalidArgument("Renderer::backward before any forward pass".into())
        })?;
        splat_raster_bwd::record(
            batch,
            splats,
            &frame.bins,
            &frame.cam,
            frame.background,
            self.final_t.as_ref().expect("set with the frame"),
            self.last.as_ref().expect("set with the frame"),
            v_image,
            v_depth,
            out_grads,
        )
    }

    fn frame_buffer<'b>(&self, b: &'b Option<TrackedBuffer>) -> Result<&'b TrackedBuffer> {
        match (&self.frame, b) {
            (Some(_), Some(b)) => Ok(b),
            _ => Err(Error::InvalidArgument(
                "the renderer has no forward pass yet".into(),
            )),
        }
    }

    /// The rendered image, `3 w h` f32, interleaved RGB (what the loss reads).
    pub fn image(&self) -> Result<&TrackedBuffer> {
        self.frame_buffer(&self.image)
    }

    /// Transmittance left per pixel, `w h` f32.
    pub fn final_transmittance(&self) -> Result<&TrackedBuffer> {
        self.frame_buffer(&self.final_t)
    }

    /// The depth composited over a zero background per pixel, `w h` f32.
    pub fn depth(&self) -> Result<&TrackedBuffer> {
        self.frame_buffer(&self.depth)
    }

    /// One past the last composited position per pixel, `w h` u32.
    pub fn last_contributor(&self) -> Result<&TrackedBuffer> {
        self.frame_buffer(&self.last)
    }

    /// Drop the last forward pass's bins (the backward pass then needs a
    /// new forward pass); the output images stay.
    pub fn release_frame(&mut self) {
        self.frame = None;
    }

    /// The bins of the last forward pass.
    pub fn bins(&self) -> Option<&DeviceBins> {
        self.frame.as_ref().map(|f| &f.bins)
    }

    /// Intersections of the last forward pass (known to the host).
    pub fn intersections(&self) -> u32 {
        self.bins().map_or(0, |b| b.intersections)
    }

    /// Ask `batch` (the one [`Renderer::forward`] returned, or a later one)
    /// for the image, final transmittance, depth and last contributor.
    pub fn read_output(&self, batch: &mut Batch<'_>) -> Result<OutputRead> {
        let (image, final_t, depth, last) = (
            self.image()?,
            self.final_transmittance()?,
            self.depth()?,
            self.last_contributor()?,
        );
        Ok(OutputRead {
            image: batch.read(image, 0, image.size()),
            final_t: batch.read(final_t, 0, final_t.size()),
            depth: batch.read(depth, 0, depth.size()),
            last: batch.read(last, 0, last.size()),
        })
    }

    /// Device bytes the renderer holds now (outputs and bins).
    pub fn device_bytes(&self) -> u64 {
        let own: u64 = [&self.image, &self.final_t, &self.depth, &self.last]
            .iter()
            .filter_map(|b| b.as_ref().map(|b| b.size()))
            .sum();
        own + self.bins().map_or(0, |b| b.bytes())
    }
}
