//! The training loop of the original 3DGS: one random training view per
//! iteration from a shuffled stack (refilled when empty), render, L1 +
//! λ·D-SSIM against the image, backward through the rasterizer and the
//! projection, Adam with the original's per-group learning rates and
//! position decay, one more SH degree every 1,000 iterations, and adaptive
//! density control ([`super::densify`]): view-space gradient statistics
//! every iteration up to 15,000, clone / split / prune every 100 from 500,
//! opacities reset every 3,000. As in the original, where densification
//! or the reset replaces the parameters, that iteration's Adam step does
//! not touch them (the original's new tensors carry no gradient).
//!
//! On the CPU every step runs the kernels' fast CPU paths
//! (`kernels::*_cpu`: binning, rasterization forward and backward, loss,
//! projection backward), which return the references' bits on any number
//! of threads, and the references for the rest. On a GPU the parameters, gradients and Adam moments
//! live on the device for the whole run ([`DeviceGaussians`], four of
//! them) and an iteration is one chain of kernels: projection, depth sort
//! and tile counts; then (after the one host wait, for the intersection
//! count that sizes the tile sort, see [`super::render`]) emission, tile
//! sort, forward rasterization, loss, rasterization backward, projection
//! backward and six Adam updates, submitted without a wait. The host
//! uploads the view's image (12 bytes a pixel) and reads back the loss
//! scalars and Adam's six non-finite-gradient counters every `log_every`
//! iterations, nothing else; the model comes back once, at the end.
//!
//! LiDAR depth supervision ([`DepthParams`]; views with a
//! [`super::depth::DepthTarget`]): the rasterizer also composites the
//! splats' depths, and the robust depth loss of
//! [`splat_depth_loss`] adds its gradient to the rasterizer's backward
//! pass (through the depths into the means, and through the opacity), with
//! a weight that decays log-linearly from `weight` to `final_weight`; on
//! the GPU the view's target goes up with its image (4 more bytes a pixel)
//! and the loss is two more dispatches in the same submission.
//!
//! A NaN or ±inf gradient is not stepped: Adam skips that float and counts
//! it (per group), on both paths, and the count goes to `stage.json`.

use std::time::Instant;

use serde::Serialize;

use std::sync::Arc;

use crate::error::{Error, Result};
use crate::gpu::{Compute, GpuContext, TrackedBuffer};
use crate::kernels::splat_adam::{self, AdamConfig};
use crate::kernels::splat_depth_loss::{self, DepthLossParams, DepthTotals};
use crate::kernels::{splat_intersect_cpu, splat_loss_cpu, splat_project_cpu, splat_raster_cpu};
use crate::kernels::{splat_loss, splat_project_bwd, splat_project_fwd};
use crate::synth::rng::Stream;

use super::dataset::View;
use super::densify::{self, DensifyParams, DensifyReport, DensifyStats, DeviceDensifyStats};
use super::device::DeviceGaussians;
use super::model::Model;
use super::optim::LearningRates;
use super::render::Renderer;
use super::types::{Gaussians, MAX_SH_DEGREE};

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainParams {
    pub iterations: u32,
    /// The model's SH degree (the active degree climbs to it).
    pub sh_degree: u32,
    /// One more active SH degree every this many iterations.
    pub sh_every: u32,
    /// Weight of D-SSIM in the loss.
    pub lambda_dssim: f32,
    pub background: [f32; 3],
    /// Seeds the order of the training views.
    pub seed: u64,
    /// Read the loss back every this many iterations (and at the last).
    pub log_every: u32,
    /// Adaptive density control; None keeps the initial Gaussians.
    pub densify: Option<DensifyParams>,
    /// LiDAR depth supervision; None trains on the images alone.
    pub depth: Option<DepthParams>,
}

/// The depth loss's weight schedule and robust kernel (see
/// [`splat_depth_loss`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DepthParams {
    /// The weight at the first iteration with the loss, ...
    pub weight: f32,
    /// ... and at the last, log-linear between: the LiDAR settles the
    /// geometry early, the images have the last word on detail.
    pub final_weight: f32,
    /// The first iteration with the loss (counted from 1).
    pub from: u32,
    /// Huber's knee on the relative depth residual.
    pub huber: f32,
    /// Pixels covered less than this have no depth loss.
    pub min_opacity: f32,
}

impl Default for DepthParams {
    fn default() -> Self {
        // The weight sets the loss's share against the photometric gradient
        // (Adam steps by the sign of their sum). On the demo log's ours_n10
        // panoramas at 300 iterations, weights 0.2 / 1 / 10 (each to a
        // fifth) cut the held-out depth error by 68 / 94 / 97 % and cost
        // 0.6 / 1.3 / 3.1 dB; the toy scene of tests/splat_depth_train.rs
        // wants 10 (0.5 leaves its error nearly as it was). 1 is the middle.
        DepthParams {
            weight: 1.0,
            final_weight: 0.2,
            from: 1,
            huber: splat_depth_loss::HUBER,
            min_opacity: splat_depth_loss::MIN_OPACITY,
        }
    }
}

impl DepthParams {
    /// The loss of iteration `step` of `iterations`, None before `from`.
    pub fn at(&self, step: u32, iterations: u32) -> Option<DepthLossParams> {
        if step < self.from {
            return None;
        }
        let span = iterations.saturating_sub(self.from).max(1) as f64;
        let s = ((step - self.from) as f64 / span).min(1.0);
        let (a, b) = (self.weight as f64, self.final_weight as f64);
        let weight = if a > 0.0 && b > 0.0 {
            (a.ln() * (1.0 - s) + b.ln() * s).exp()
        } else {
            a * (1.0 - s) + b * s
        };
        Some(DepthLossParams {
            weight: weight as f32,
            huber: self.huber,
            min_opacity: self.min_opacity,
        })
    }

    pub fn validate(&self) -> Result<()> {
        let p = DepthLossParams {
            weight: self.weight.min(self.final_weight),
            huber: self.huber,
            min_opacity: self.min_opacity,
        };
        splat_depth_loss::check(&p, 0, [0; 3])?;
        if !(self.weight.is_finite() && self.final_weight.is_finite()) {
            return Err(Error::InvalidArgument(format!(
                "depth weights {} -> {} must be finite",
                self.weight, self.final_weight
            )));
        }
        Ok(())
    }
}

impl Default for TrainParams {
    fn default() -> Self {
        TrainParams {
            iterations: 30_000,
            sh_degree: MAX_SH_DEGREE,
            sh_every: 1000,
            lambda_dssim: 0.2,
            background: [0.0; 3],
            seed: 0,
            log_every: 10,
            densify: Some(DensifyParams::default()),
            depth: None,
        }
    }
}

/// One logged iteration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LogRow {
    pub iteration: u32,
    pub loss: f64,
    pub l1: f64,
    pub ssim: f64,
    /// PSNR of this iteration's training view (from the loss pass's MSE).
    pub psnr: f64,
    /// The depth loss (included in `loss`; 0 without one) and the mean
    /// relative depth residual against the view's LiDAR (NaN without one).
    pub depth_loss: f64,
    pub depth_rel: f64,
    pub seconds: f64,
}

/// Parameters, gradients (GPU only: the CPU path makes them per step) and
/// Adam moments, where the backend keeps them. (One per trainer: the
/// size of the CPU variant's vector headers is of no account.)
#[allow(clippy::large_enum_variant)]
enum State {
    Cpu {
        gaussians: Gaussians,
        m: Gaussians,
        v: Gaussians,
        stats: DensifyStats,
    },
    Gpu(Box<GpuState>),
}

struct GpuState {
    ctx: Arc<GpuContext>,
    params: DeviceGaussians,
    m: DeviceGaussians,
    v: DeviceGaussians,
    /// What a step overwrites, per Gaussian: gradients, projected splats
    /// and their gradients. Dropped before a densification (which reads
    /// none of them, and whose peak is lower without them) and made again
    /// at the new length by the next step.
    step: Option<StepBuffers>,
    stats: DeviceDensifyStats,
    renderer: Renderer,
    /// The view's image, dL/dimage, and the loss's scratch, for one size.
    images: Option<ImageBuffers>,
    /// Adam's skipped-float counters, one u32 per group, cumulative over
    /// the run; read back with the loss.
    nonfinite: TrackedBuffer,
}

struct StepBuffers {
    grads: DeviceGaussians,
    /// Projected splats and their gradients (48 and 40 bytes a Gaussian).
    splats: TrackedBuffer,
    splat_grads: TrackedBuffer,
}

impl StepBuffers {
    fn new(ctx: &GpuContext, n: u32) -> Result<StepBuffers> {
        Ok(StepBuffers {
            // Adam reads every gradient the projection backward writes; no
            // clear needed, but a fresh one is cheap and keeps a test
            // context's sentinel out of any float a kernel skips.
            grads: DeviceGaussians::zeros(ctx, "grads", n)?,
            splats: records(ctx, "splats", n, 48)?,
            splat_grads: records(ctx, "splat grads", n, 40)?,
        })
    }
}

struct ImageBuffers {
    width: u32,
    height: u32,
    target: TrackedBuffer,
    v_image: TrackedBuffer,
    loss: splat_loss::LossBuffers,
    /// With depth supervision: the view's depth target, dL/d(depth, T)
    /// and the depth loss's sums.
    depth: Option<DepthBuffers>,
}

struct DepthBuffers {
    target: TrackedBuffer,
    v_depth: TrackedBuffer,
    loss: splat_depth_loss::DepthLossBuffers,
}

impl GpuState {
    fn new(ctx: &Arc<GpuContext>, g: &Gaussians) -> Result<GpuState> {
        let n = g.len() as u32;
        Ok(GpuState {
            params: DeviceGaussians::upload(ctx, "params", g)?,
            m: DeviceGaussians::zeros(ctx, "adam m", n)?,
            v: DeviceGaussians::zeros(ctx, "adam v", n)?,
            step: Some(StepBuffers::new(ctx, n)?),
            stats: DeviceDensifyStats::zeros(ctx, n)?,
            renderer: Renderer::new(),
            images: None,
            nonfinite: ctx.upload_bytes("adam nonfinite", &[0u8; splat_adam::COUNTERS * 4])?,
            ctx: ctx.clone(),
        })
    }

    /// The step's buffers at the current length (made again after a
    /// densification dropped them).
    fn step_buffers(&mut self) -> Result<&StepBuffers> {
        if self.step.is_none() {
            self.step = Some(StepBuffers::new(&self.ctx, self.params.len)?);
        }
        Ok(self.step.as_ref().expect("made above"))
    }

    /// Densify (see [`densify::densify_device`]): the step's buffers and
    /// the renderer's last frame are dropped first, and the pool's idle
    /// buffers after (they were sized for the old length), so the peak
    /// of a densification stays below a step's.
    fn densify(&mut self, p: &DensifyParams, step: u32, extent: f32) -> Result<DensifyReport> {
        self.step = None;
        self.renderer.release_frame();
        self.ctx.trim_pool();
        let ctx = self.ctx.clone();
        let report = densify::densify_device(
            &ctx,
            p,
            &mut self.params,
            &mut self.m,
            &mut self.v,
            &mut self.stats,
            step,
            extent,
        )?;
        self.ctx.trim_pool();
        Ok(report)
    }

    /// The image buffers for `w × h` (and the depth loss's, `with_depth`),
    /// made again only when the size changes or depth is first needed.
    fn images(&mut self, w: u32, h: u32, with_depth: bool) -> Result<&ImageBuffers> {
        if self
            .images
            .as_ref()
            .is_none_or(|b| (b.width, b.height) != (w, h) || (with_depth && b.depth.is_none()))
        {
            let pixels = w as u64 * h as u64;
            self.images = None;
            let depth = if with_depth {
                Some(DepthBuffers {
                    target: self.ctx.storage_buffer("train depth target", 4 * pixels)?,
                    v_depth: self
                        .ctx
                        .storage_buffer("train dL/d(depth, T)", 8 * pixels)?,
                    loss: splat_depth_loss::DepthLossBuffers::new(&self.ctx, pixels)?,
                })
            } else {
                None
            };
            self.images = Some(ImageBuffers {
                width: w,
                height: h,
                target: self.ctx.storage_buffer("train target image", 12 * pixels)?,
                v_image: self.ctx.storage_buffer("train dL/dimage", 12 * pixels)?,
                loss: splat_loss::LossBuffers::new(&self.ctx, w, h)?,
                depth,
            });
        }
        Ok(self.images.as_ref().expect("made above"))
    }
}

/// `n` records of `bytes` each (at least one word).
fn records(ctx: &GpuContext, label: &str, n: u32, bytes: u64) -> Result<TrackedBuffer> {
    let size = (n as u64 * bytes).max(4);
    ctx.check_binding(label, size)?;
    ctx.storage_buffer(label, size)
}

/// The loop's state: parameters, Adam moments, the view stack.
pub struct Trainer<'a> {
    compute: &'a Compute,
    views: &'a [View],
    train: Vec<usize>,
    params: TrainParams,
    /// The cameras' extent: scales the position learning rate and the
    /// densification's size rules.
    extent: f32,
    /// What each densification did: (iteration, report).
    densified: Vec<(u32, DensifyReport)>,
    /// Floats Adam skipped for a NaN / ±inf gradient, per group, as of the
    /// last logged iteration (the last one always is).
    nonfinite: [u64; splat_adam::COUNTERS],
    lr: LearningRates,
    adam: AdamConfig,
    state: State,
    len: usize,
    /// The most Gaussians held at once (what the memory peak follows).
    max_len: usize,
    step: u32,
    stack: Vec<usize>,
    rng: Stream,
    started: Instant,
}

impl<'a> Trainer<'a> {
    /// `train` indexes `views`; `spatial_scale` scales the position
    /// learning rate (the dataset's cameras extent).
    pub fn new(
        compute: &'a Compute,
        views: &'a [View],
        train: Vec<usize>,
        init: Model,
        params: TrainParams,
        spatial_scale: f32,
    ) -> Result<Trainer<'a>> {
        if train.is_empty() {
            return Err(Error::InvalidArgument("no training views".into()));
        }
        if params.sh_degree > MAX_SH_DEGREE {
            return Err(Error::InvalidArgument(format!(
                "SH degree {} is above {MAX_SH_DEGREE}",
                params.sh_degree
            )));
        }
        if init.gaussians.is_empty() {
            return Err(Error::InvalidArgument(
                "the initial model has no Gaussians (no points to start from)".into(),
            ));
        }
        if let Some(d) = &params.depth {
            d.validate()?;
            if !train
                .iter()
                .any(|&i| views[i].depth.as_ref().is_some_and(|t| t.count > 0))
            {
                return Err(Error::InvalidArgument(
                    "depth supervision asked for, but no training view has a LiDAR depth target"
                        .into(),
                ));
            }
        }
        let lr = LearningRates::original(spatial_scale);
        let gaussians = init.gaussians;
        let len = gaussians.len();
        let state = match compute {
            Compute::Gpu(ctx) => State::Gpu(Box::new(GpuState::new(ctx, &gaussians)?)),
            Compute::Cpu => State::Cpu {
                m: gaussians.zeros_like(),
                v: gaussians.zeros_like(),
                stats: DensifyStats::zeros(len),
                gaussians,
            },
        };
        Ok(Trainer {
            compute,
            views,
            train,
            lr,
            extent: spatial_scale,
            densified: Vec::new(),
            nonfinite: [0; splat_adam::COUNTERS],
            adam: AdamConfig::default(),
            state,
            len,
            max_len: len,
            step: 0,
            stack: Vec::new(),
            rng: Stream::new(params.seed, 0x3D65),
            params,
            started: Instant::now(),
        })
    }

    /// The active SH degree of iteration `step` (counted from 1): as the
    /// original, one more at every multiple of `sh_every`, from that
    /// iteration on.
    pub fn degree_at(&self, step: u32) -> u32 {
        (step / self.params.sh_every.max(1)).min(self.params.sh_degree)
    }

    /// The next training view: popped at random from a stack of all of
    /// them, refilled when empty (the original's order).
    fn next_view(&mut self) -> usize {
        if self.stack.is_empty() {
            self.stack = self.train.clone();
        }
        let i = (self.rng.next_u64() % self.stack.len() as u64) as usize;
        self.stack.swap_remove(i)
    }

    /// One iteration; the loss when this one is logged.
    pub fn step(&mut self) -> Result<Option<LogRow>> {
        let view = &self.views[self.next_view()];
        self.step += 1;
        let degree = self.degree_at(self.step);
        let logged = self.step.is_multiple_of(self.params.log_every.max(1))
            || self.step == self.params.iterations;
        let mut lrs = self.lr.at(self.step);
        let (step, lambda, bg) = (self.step, self.params.lambda_dssim, self.params.background);
        let mut plan = Plan::at(self.params.densify.as_ref(), step);
        if step == self.params.iterations {
            // Nothing would train what the last iteration densified or
            // reset: the model would end on freshly split Gaussians (a
            // 600-iteration run lost 15 dB that way) or on 0.01 opacities.
            plan.densify = false;
            plan.reset = false;
        }
        if plan.reset {
            // The reset replaces the opacities: no Adam step for them.
            lrs[3] = 0.0;
        }
        let extent = self.extent;
        let densify = self.params.densify.as_ref();
        // The depth loss of this view, if it has a target and the schedule
        // has started.
        let depth = self
            .params
            .depth
            .and_then(|d| d.at(step, self.params.iterations))
            .zip(view.depth.as_ref().filter(|t| t.count > 0));
        let (totals, report) = match &mut self.state {
            State::Cpu {
                gaussians,
                m,
                v,
                stats,
            } => {
                let cam = &view.camera;
                let splats = splat_project_fwd::project_reference(gaussians, cam, degree);
                let bins = splat_intersect_cpu::bin_cpu(&splats, cam);
                let out = splat_raster_cpu::rasterize_cpu(&splats, &bins, cam, bg);
                let loss = splat_loss_cpu::loss_cpu(
                    &out.image,
                    &view.image,
                    cam.width,
                    cam.height,
                    lambda,
                );
                let depth_loss = depth.map(|(p, target)| {
                    splat_depth_loss::depth_loss_reference(
                        &out.depth,
                        &out.final_transmittance,
                        &target.values,
                        &p,
                    )
                });
                let v_splats = splat_raster_cpu::rasterize_backward_cpu(
                    &splats,
                    &bins,
                    cam,
                    bg,
                    &out,
                    &loss.v_render,
                    depth_loss.as_ref().map(|d| d.v_depth.as_slice()),
                );
                let mut report = None;
                if plan.accumulate {
                    stats.accumulate(&splats, &v_splats, cam)?;
                }
                if let (true, Some(p)) = (plan.densify, densify) {
                    report = Some(densify::densify_reference(
                        p, gaussians, m, v, stats, step, extent,
                    )?);
                } else {
                    let grads = splat_project_cpu::project_backward_cpu(
                        gaussians, cam, degree, &splats, &v_splats,
                    );
                    let skipped = splat_adam::step_gaussians(
                        &Compute::Cpu,
                        gaussians,
                        &grads,
                        m,
                        v,
                        lrs,
                        step,
                        &self.adam,
                    )?;
                    for (total, k) in self.nonfinite.iter_mut().zip(skipped) {
                        *total += k;
                    }
                }
                if let (true, Some(p)) = (plan.reset, densify) {
                    densify::reset_opacity_reference(p, gaussians, m, v)?;
                }
                let totals = logged.then_some((
                    splat_loss::LossTotals {
                        loss: loss.loss,
                        l1: loss.l1,
                        ssim: loss.ssim,
                        mse: loss.mse,
                    },
                    depth_loss.map(|d| d.totals),
                ));
                (totals, report)
            }
            State::Gpu(gpu) => {
                let read = gpu_step(
                    gpu, view, degree, lrs, step, lambda, bg, &self.adam, logged, plan, densify,
                    depth,
                )?;
                let totals = read.map(|(totals, depth_totals, counters)| {
                    self.nonfinite = counters;
                    (totals, depth_totals)
                });
                let mut report = None;
                if let (true, Some(p)) = (plan.densify, densify) {
                    report = Some(gpu.densify(p, step, extent)?);
                    if plan.reset {
                        let mut batch = gpu.ctx.batch("opacity reset");
                        densify::record_reset_opacity(&mut batch, p, &gpu.params, &gpu.m, &gpu.v)?;
                        batch.submit()?;
                    }
                }
                (totals, report)
            }
        };
        if let Some(r) = report {
            self.len = r.after;
            self.max_len = self.max_len.max(r.after);
            self.densified.push((step, r));
        }
        Ok(totals.map(|(t, d)| LogRow {
            iteration: self.step,
            loss: t.loss + d.map_or(0.0, |d| d.loss),
            l1: t.l1,
            ssim: t.ssim,
            psnr: -10.0 * t.mse.log10(),
            depth_loss: d.map_or(0.0, |d| d.loss),
            depth_rel: d
                .filter(|d| d.used > 0)
                .map_or(f64::NAN, |d| d.mean_abs_rel),
            seconds: self.started.elapsed().as_secs_f64(),
        }))
    }

    /// Gaussians being trained.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The most Gaussians trained at once so far.
    pub fn max_len(&self) -> usize {
        self.max_len
    }

    /// Bytes of per-Gaussian state: parameters, gradients, two moments.
    pub fn state_bytes_per_gaussian(&self) -> u64 {
        4 * super::device::BYTES_PER_GAUSSIAN
    }

    pub fn iteration(&self) -> u32 {
        self.step
    }

    /// The model as trained so far (on a GPU: one readback).
    pub fn model(&self) -> Result<Model> {
        let gaussians = match &self.state {
            State::Cpu { gaussians, .. } => gaussians.clone(),
            State::Gpu(gpu) => {
                let mut batch = gpu.ctx.batch("train model readback");
                let read = gpu.params.read(&mut batch);
                read.decode(&batch.finish()?)
            }
        };
        Ok(Model {
            sh_degree: self.params.sh_degree,
            gaussians,
        })
    }

    pub fn compute(&self) -> &Compute {
        self.compute
    }
}

/// What a logged GPU step reads back: the photometric and depth losses and
/// Adam's counters.
type StepTotals = (
    splat_loss::LossTotals,
    Option<DepthTotals>,
    [u64; splat_adam::COUNTERS],
);

/// One device-resident iteration (see the module docs).
#[allow(clippy::too_many_arguments)]
fn gpu_step(
    gpu: &mut GpuState,
    view: &View,
    degree: u32,
    lrs: [f32; 6],
    step: u32,
    lambda: f32,
    background: [f32; 3],
    adam: &AdamConfig,
    logged: bool,
    plan: Plan,
    densify: Option<&DensifyParams>,
    depth: Option<(DepthLossParams, &super::depth::DepthTarget)>,
) -> Result<Option<StepTotals>> {
    let cam = &view.camera;
    let (w, h) = (cam.width, cam.height);
    gpu.images(w, h, depth.is_some())?;
    gpu.step_buffers()?;
    let ctx = gpu.ctx.clone();
    let images = gpu.images.as_ref().expect("made above");
    let sb = gpu.step.as_ref().expect("made above");
    // Through the queue: lands before the batch below is submitted, after
    // the previous iteration's work, which is what the loss must read.
    ctx.write_bytes(&images.target, 0, bytemuck::cast_slice(&view.image));
    let depth = match (depth, &images.depth) {
        (Some((p, target)), Some(bufs)) => {
            ctx.write_bytes(&bufs.target, 0, bytemuck::cast_slice(&target.values));
            Some((p, target.count, bufs))
        }
        _ => None,
    };
    let mut batch = ctx.batch("train step");
    splat_project_fwd::record(&mut batch, &gpu.params, cam, degree, &sb.splats)?;
    let (mut batch, _) =
        gpu.renderer
            .forward(batch, &sb.splats, gpu.params.len, cam, background)?;
    splat_loss::record(
        &mut batch,
        &images.loss,
        gpu.renderer.image()?,
        &images.target,
        w,
        h,
        lambda,
        &images.v_image,
    )?;
    if let Some((p, count, bufs)) = &depth {
        splat_depth_loss::record(
            &mut batch,
            &bufs.loss,
            gpu.renderer.depth()?,
            gpu.renderer.final_transmittance()?,
            &bufs.target,
            *count,
            p,
            &bufs.v_depth,
        )?;
    }
    gpu.renderer.backward(
        &mut batch,
        &sb.splats,
        &images.v_image,
        depth.as_ref().map(|(_, _, b)| &b.v_depth),
        &sb.splat_grads,
    )?;
    if plan.accumulate {
        gpu.stats
            .record_accumulate(&mut batch, &sb.splats, &sb.splat_grads, cam)?;
    }
    // A densifying iteration replaces the parameters instead of stepping
    // them (densify_device runs after this batch, then the reset).
    if !plan.densify {
        splat_project_bwd::record(
            &mut batch,
            &gpu.params,
            cam,
            degree,
            &sb.splat_grads,
            &sb.grads,
        )?;
        splat_adam::record_gaussians(
            &mut batch,
            &gpu.params,
            &sb.grads,
            &gpu.m,
            &gpu.v,
            &gpu.nonfinite,
            lrs,
            step,
            adam,
        )?;
        if let (true, Some(p)) = (plan.reset, densify) {
            densify::record_reset_opacity(&mut batch, p, &gpu.params, &gpu.m, &gpu.v)?;
        }
    }
    if logged {
        let slot = images.loss.read_totals(&mut batch);
        let depth_slot = depth
            .as_ref()
            .map(|(_, _, b)| b.loss.read_totals(&mut batch));
        let counters = batch.read(&gpu.nonfinite, 0, splat_adam::COUNTERS as u64 * 4);
        let back = batch.finish()?;
        Ok(Some((
            splat_loss::LossBuffers::decode_totals(&back, slot),
            depth_slot.map(|s| splat_depth_loss::DepthLossBuffers::decode_totals(&back, s)),
            splat_adam::decode_counters(&back.words(counters)),
        )))
    } else {
        batch.submit()?;
        Ok(None)
    }
}

/// Where the trainer's device bytes are, at the last iteration.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct DeviceMemory {
    /// Parameters, gradients and both Adam moments (4 × 236 bytes a Gaussian).
    pub state_bytes: u64,
    /// Projected splats and their gradients (48 + 40 bytes a Gaussian).
    pub splat_bytes: u64,
    /// The rasterizer's bins, sort buffers and per-pixel outputs.
    pub raster_bytes: u64,
    /// The view's image, dL/dimage and the loss's scratch maps.
    pub image_bytes: u64,
    /// Intersections of the last iteration's view.
    pub intersections: u64,
}

impl DeviceMemory {
    /// Bytes per Gaussian of everything but the images.
    pub fn per_gaussian(&self, gaussians: usize) -> f64 {
        (self.state_bytes + self.splat_bytes + self.raster_bytes) as f64 / gaussians.max(1) as f64
    }
}

impl Trainer<'_> {
    /// The device-memory breakdown (None on the CPU).
    pub fn device_memory(&self) -> Option<DeviceMemory> {
        let State::Gpu(gpu) = &self.state else {
            return None;
        };
        Some(DeviceMemory {
            state_bytes: gpu.params.bytes()
                + gpu.step.as_ref().map_or(0, |s| s.grads.bytes())
                + gpu.m.bytes()
                + gpu.v.bytes(),
            splat_bytes: gpu
                .step
                .as_ref()
                .map_or(0, |s| s.splats.size() + s.splat_grads.size()),
            raster_bytes: gpu.renderer.device_bytes(),
            image_bytes: gpu
                .images
                .as_ref()
                .map_or(0, |b| b.target.size() + b.v_image.size() + b.loss.bytes()),
            intersections: gpu.renderer.intersections() as u64,
        })
    }
}

/// What density control does at one iteration.
#[derive(Debug, Clone, Copy, Default)]
struct Plan {
    accumulate: bool,
    densify: bool,
    reset: bool,
}

impl Plan {
    fn at(params: Option<&DensifyParams>, step: u32) -> Plan {
        params.map_or(Plan::default(), |p| Plan {
            accumulate: p.accumulates_at(step),
            densify: p.densifies_at(step),
            reset: p.resets_opacity_at(step),
        })
    }
}

impl Trainer<'_> {
    /// Floats Adam skipped for a NaN / ±inf gradient, per parameter group
    /// ([`super::device::GROUP_NAMES`] order), as of the last logged
    /// iteration.
    pub fn nonfinite_gradients(&self) -> [u64; splat_adam::COUNTERS] {
        self.nonfinite
    }

    /// What each densification did, in order.
    pub fn densifications(&self) -> &[(u32, DensifyReport)] {
        &self.densified
    }
}
