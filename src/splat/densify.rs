//! Adaptive density control of the original 3DGS (issue 14): when to
//! densify, what to accumulate every iteration, and the densify-and-prune
//! and opacity-reset operations on host [`Gaussians`] (the CPU reference)
//! and on [`DeviceGaussians`] (the device path, authoritative there). The
//! rules and the output order are documented in
//! `crate::kernels::splat_densify`; the statistics in
//! `crate::kernels::splat_densify_stats`.
//!
//! Defaults from graphdeco-inria/gaussian-splatting:
//! `arguments/__init__.py` (`OptimizationParams`): `percent_dense = 0.01`,
//! `densification_interval = 100`, `opacity_reset_interval = 3000`,
//! `densify_from_iter = 500`, `densify_until_iter = 15_000`,
//! `densify_grad_threshold = 0.0002`; `train.py`: statistics accumulate
//! while `iteration < densify_until_iter`; densify-and-prune runs when also
//! `iteration > densify_from_iter` and `iteration % densification_interval
//! == 0`, with `min_opacity = 0.005`, the scene's `cameras_extent` and a
//! screen-size limit of 20 px only once `iteration >
//! opacity_reset_interval`; the opacity resets (still inside the `<
//! densify_until_iter` block) when `iteration % opacity_reset_interval == 0`
//! or, with a white background, at `iteration == densify_from_iter`. The
//! original has no rule that skips densification right after a reset (at
//! 3,000, 6,000, ... it densifies and then resets in the same iteration),
//! so neither do we. `scene/gaussian_model.py`: `densify_and_clone`,
//! `densify_and_split` (N = 2, scales / (0.8 N), positions sampled from the
//! parent Gaussian), `reset_opacity` (`min(opacity, 0.01)`), and the world
//! size prune `max scale > 0.1 * extent`, applied only with the screen-size
//! prune (both sit under `if max_screen_size:`).
//!
//! Wiring into a training iteration (as `train.py` orders it), after the
//! backward pass and before the Adam step: while [`DensifyParams::accumulates_at`],
//! accumulate the view's statistics ([`DensifyStats::accumulate`] on the
//! CPU with the splats and `rasterize_backward_reference`'s splat
//! gradients; [`DeviceDensifyStats::record_accumulate`] into the step's
//! batch on a GPU, after the rasterizer backward); then, when
//! [`DensifyParams::densifies_at`], densify ([`densify_reference`] /
//! [`densify_device`], which needs the step's batch submitted first), and
//! when [`DensifyParams::resets_opacity_at`], reset the opacities. In the
//! original both replace the parameter tensors, which then have no
//! gradient, so `optimizer.step()` skips them: an iteration that densifies
//! takes no Adam step at all, and one that only resets takes none for the
//! opacities. After a densification the trainer resizes everything else
//! that has one entry per Gaussian (gradients, splats, splat gradients) to
//! `report.after`.
//!
//! One deliberate difference: the original's `densification_postfix`
//! (called by clone and split before the prune) zeroes `max_radii2D` for
//! every Gaussian, so its screen-size prune never fires. We prune the
//! originals by the radii they accumulated (what the code intends, and
//! what gsplat does); set `max_screen_size: None` to match the original's
//! behaviour exactly (that also turns the world-size prune off, as there).

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, ReadSlot, Readback, TrackedBuffer};
use crate::kernels::splat_densify::{self, Rules};
use crate::kernels::splat_densify_stats;
use crate::synth::rng::hash3;

use super::device::DeviceGaussians;
use super::types::{Camera, Gaussians, Splat2d, Splat2dGrad};

pub use crate::kernels::splat_densify::DensifyReport;

/// The original's densification settings (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DensifyParams {
    /// Mean view-space (NDC) gradient norm from which a Gaussian densifies.
    pub grad_threshold: f32,
    /// Densify only at iterations above this.
    pub densify_from: u32,
    /// Accumulate, densify and reset only at iterations below this.
    pub densify_until: u32,
    pub densify_every: u32,
    /// Reset the opacities every this many iterations (0: never).
    pub opacity_reset_every: u32,
    /// Prune Gaussians of lower opacity.
    pub min_opacity: f32,
    /// Gaussians up to `percent_dense * extent` (largest scale) clone,
    /// larger ones split.
    pub percent_dense: f32,
    /// Prune Gaussians whose max screen radius exceeds this (px), once
    /// past the first opacity reset; `None` turns both size prunes off.
    pub max_screen_size: Option<f32>,
    /// With the screen-size prune: prune Gaussians whose largest scale
    /// exceeds this times the cameras extent.
    pub world_size_factor: f32,
    /// Children per split Gaussian.
    pub split_n: u32,
    /// Children's scales are the parent's / (this * split_n).
    pub split_scale_factor: f32,
    /// The opacity a reset clamps to.
    pub reset_opacity: f32,
    /// Also reset at `densify_from` (the original does with a white background).
    pub white_background: bool,
    /// Seeds the children's positions (with the iteration).
    pub seed: u64,
    /// At most this many Gaussians after a densification (None: no cap;
    /// the device-memory planner sets one from a budget). A step that
    /// would exceed it raises its gradient threshold until it does not
    /// (see [`densify_reference`]), so the Gaussians with the largest
    /// gradients are still the ones that densify.
    pub max_gaussians: Option<u32>,
}

impl Default for DensifyParams {
    fn default() -> Self {
        DensifyParams {
            grad_threshold: 0.0002,
            densify_from: 500,
            densify_until: 15_000,
            densify_every: 100,
            opacity_reset_every: 3000,
            min_opacity: 0.005,
            percent_dense: 0.01,
            max_screen_size: Some(20.0),
            world_size_factor: 0.1,
            split_n: 2,
            split_scale_factor: 0.8,
            reset_opacity: 0.01,
            white_background: false,
            seed: 0,
            max_gaussians: None,
        }
    }
}

fn logit(p: f64) -> f64 {
    (p / (1.0 - p)).ln()
}

impl DensifyParams {
    /// Whether iteration `iteration` (from 1, after its backward pass)
    /// accumulates statistics.
    pub fn accumulates_at(&self, iteration: u32) -> bool {
        iteration < self.densify_until
    }

    /// Whether iteration `iteration` densifies and prunes (after the
    /// statistics of that iteration are in).
    pub fn densifies_at(&self, iteration: u32) -> bool {
        iteration < self.densify_until
            && iteration > self.densify_from
            && self.densify_every > 0
            && iteration.is_multiple_of(self.densify_every)
    }

    /// Whether iteration `iteration` resets the opacities (after any
    /// densification of the same iteration).
    pub fn resets_opacity_at(&self, iteration: u32) -> bool {
        iteration < self.densify_until
            && ((self.opacity_reset_every > 0
                && iteration.is_multiple_of(self.opacity_reset_every))
                || (self.white_background && iteration == self.densify_from))
    }

    /// The screen-size limit in force at `iteration`.
    pub fn screen_size_at(&self, iteration: u32) -> Option<f32> {
        self.max_screen_size
            .filter(|_| iteration > self.opacity_reset_every)
    }

    fn check(&self) -> Result<()> {
        let ok = self.grad_threshold.is_finite()
            && self.grad_threshold >= 0.0
            && (0.0..1.0).contains(&self.min_opacity)
            && self.percent_dense.is_finite()
            && self.percent_dense > 0.0
            && self.max_screen_size.is_none_or(|s| !s.is_nan())
            && self.world_size_factor.is_finite()
            && self.world_size_factor > 0.0
            && self.split_n >= 1
            && self.split_scale_factor.is_finite()
            && self.split_scale_factor > 0.0
            && self.reset_opacity > 0.0
            && self.reset_opacity < 1.0;
        if !ok {
            return Err(Error::InvalidArgument(format!(
                "densify parameters {self:?}: thresholds must be finite and positive, \
                 opacities within (0, 1), split_n at least 1"
            )));
        }
        Ok(())
    }

    /// The decision rules of a densification at `iteration` for a scene of
    /// cameras extent `extent`, thresholds mapped (in f64) into the stored
    /// parameters' spaces.
    pub fn rules(&self, iteration: u32, extent: f32) -> Result<Rules> {
        self.check()?;
        if !(extent.is_finite() && extent > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "densify: cameras extent {extent} must be finite and positive"
            )));
        }
        let extent = extent as f64;
        let screen = self.screen_size_at(iteration);
        let min_opacity = if self.min_opacity > 0.0 {
            logit(self.min_opacity as f64) as f32
        } else {
            f32::NEG_INFINITY
        };
        Ok(Rules {
            grad_threshold: self.grad_threshold,
            clone_max_log_scale: (self.percent_dense as f64 * extent).ln() as f32,
            prune_logit: if self.min_opacity > 0.0 {
                min_opacity
            } else {
                -f32::MAX
            },
            world_max_log_scale: match screen {
                Some(_) => (self.world_size_factor as f64 * extent).ln() as f32,
                None => f32::INFINITY,
            },
            screen_max: screen.unwrap_or(f32::INFINITY),
            split_n: self.split_n,
            split_log_shrink: (self.split_scale_factor as f64 * self.split_n as f64).ln() as f32,
            seed: hash3(self.seed, iteration as u64, 0xDE45) as u32,
        })
    }

    /// `logit(reset_opacity)`.
    pub fn reset_logit(&self) -> f32 {
        logit(self.reset_opacity as f64) as f32
    }
}

/// The accumulated statistics, host side: per Gaussian the gradient-norm
/// sum, the visible-view count and the max screen radius.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DensifyStats {
    /// `[accum, count, max_radius]` per Gaussian (the device layout).
    pub stats: Vec<[f32; 3]>,
}

impl DensifyStats {
    pub fn zeros(n: usize) -> Self {
        DensifyStats {
            stats: vec![[0.0; 3]; n],
        }
    }

    pub fn len(&self) -> usize {
        self.stats.len()
    }

    pub fn is_empty(&self) -> bool {
        self.stats.is_empty()
    }

    /// Add one iteration's view (the CPU path's per-iteration call).
    pub fn accumulate(
        &mut self,
        splats: &[Splat2d],
        grads: &[Splat2dGrad],
        camera: &Camera,
    ) -> Result<()> {
        splat_densify_stats::accumulate_reference(
            &mut self.stats,
            splats,
            grads,
            camera.width,
            camera.height,
        )
    }
}

/// The statistics on the device: one buffer of `3 * len` floats.
#[derive(Debug)]
pub struct DeviceDensifyStats {
    pub len: u32,
    pub stats: TrackedBuffer,
}

impl DeviceDensifyStats {
    /// Zeroed statistics for `n` Gaussians.
    pub fn zeros(ctx: &GpuContext, n: u32) -> Result<Self> {
        let bytes = (12 * n as u64).max(4);
        ctx.check_binding("densify statistics", bytes)?;
        // Resident, as the trainer's other per-Gaussian state.
        let stats = ctx.resident_buffer("densify statistics", bytes)?;
        let mut batch = ctx.batch("densify statistics zeros");
        batch.clear(&stats, bytes);
        batch.submit()?;
        Ok(DeviceDensifyStats { len: n, stats })
    }

    pub fn upload(ctx: &GpuContext, s: &DensifyStats) -> Result<Self> {
        let d = Self::zeros(ctx, s.len() as u32)?;
        ctx.write_bytes(&d.stats, 0, bytemuck::cast_slice(&s.stats));
        Ok(d)
    }

    /// Record one iteration's accumulation from the trainer's `splats` and
    /// `splat_grads` buffers (one dispatch, no readback).
    pub fn record_accumulate(
        &self,
        batch: &mut crate::gpu::Batch<'_>,
        splats: &TrackedBuffer,
        splat_grads: &TrackedBuffer,
        camera: &Camera,
    ) -> Result<()> {
        splat_densify_stats::record(batch, splats, splat_grads, &self.stats, self.len, camera)
    }

    /// Ask `batch` for the statistics; decode with [`DeviceDensifyStats::decode`].
    pub fn read(&self, batch: &mut crate::gpu::Batch<'_>) -> ReadSlot {
        batch.read(&self.stats, 0, 12 * self.len as u64)
    }

    pub fn decode(&self, back: &Readback, slot: ReadSlot) -> DensifyStats {
        let f: Vec<f32> = bytemuck::pod_collect_to_vec(&back.bytes(slot)[..12 * self.len as usize]);
        DensifyStats {
            stats: f.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        }
    }
}

/// Probes of the threshold search under a cap: doublings of the threshold
/// until the count fits (or [`f32::MAX`], which densifies nothing), then
/// this many geometric bisections between the last that did not fit and
/// the first that did.
const CAP_BISECTIONS: u32 = 12;
const CAP_DOUBLINGS: u32 = 64;
/// Where the doublings start from a zero threshold (gradients are in NDC
/// units, about 1e-4: this is far below any that matters).
const CAP_SMALLEST: f32 = 1e-10;

/// The gradient threshold a densification under `cap` uses: `base` when
/// its plan fits (`after <= cap`), else the smallest threshold the search
/// above finds that fits. `probe(t)` plans at threshold `t` and returns the
/// plan and its four counts; the plan of the chosen threshold comes back
/// with it, so the caller applies exactly what was counted. The search
/// sees only the counts, which both paths compute identically, so the CPU
/// and the device choose the same threshold. A cap below the Gaussians
/// already kept cannot be met by densifying less: `f32::MAX` (prune only)
/// is then the answer.
fn threshold_under_cap<P>(
    base: f32,
    cap: Option<u32>,
    mut probe: impl FnMut(f32) -> Result<(P, [u32; 4])>,
) -> Result<(f32, P, [u32; 4])> {
    let first = probe(base)?;
    let Some(cap) = cap else {
        return Ok((base, first.0, first.1));
    };
    if first.1[3] <= cap {
        return Ok((base, first.0, first.1));
    }
    let mut lo = base;
    let mut hi = (base * 2.0).max(CAP_SMALLEST);
    let mut best = None;
    for _ in 0..CAP_DOUBLINGS {
        let (plan, counts) = probe(hi)?;
        if counts[3] <= cap {
            best = Some((hi, plan, counts));
            break;
        }
        lo = hi;
        hi *= 2.0;
        if !hi.is_finite() {
            break;
        }
    }
    let mut best = match best {
        Some(b) => b,
        None => {
            let (plan, counts) = probe(f32::MAX)?;
            return Ok((f32::MAX, plan, counts));
        }
    };
    for _ in 0..CAP_BISECTIONS {
        let mid = ((lo as f64) * (best.0 as f64)).sqrt() as f32;
        if !(mid > lo && mid < best.0) {
            break;
        }
        let (plan, counts) = probe(mid)?;
        if counts[3] <= cap {
            best = (mid, plan, counts);
        } else {
            lo = mid;
        }
    }
    Ok(best)
}

/// CPU reference of one densify-and-prune at `iteration`: `g`, its Adam
/// moments `m` and `v` are replaced by the new arrays (kept Gaussians'
/// moments kept, new ones zero) and `stats` is reset to zeros of the new
/// length. Under [`DensifyParams::max_gaussians`] the gradient threshold
/// rises until the result fits (see `threshold_under_cap`); the report
/// says which threshold was used.
pub fn densify_reference(
    params: &DensifyParams,
    g: &mut Gaussians,
    m: &mut Gaussians,
    v: &mut Gaussians,
    stats: &mut DensifyStats,
    iteration: u32,
    extent: f32,
) -> Result<DensifyReport> {
    let rules = params.rules(iteration, extent)?;
    let (threshold, (), _) =
        threshold_under_cap(rules.grad_threshold, params.max_gaussians, |t| {
            let r = Rules {
                grad_threshold: t,
                ..rules
            };
            Ok(((), splat_densify::counts_reference(&r, g, &stats.stats)?))
        })?;
    let rules = Rules {
        grad_threshold: threshold,
        ..rules
    };
    let report = splat_densify::densify_reference(&rules, g, m, v, &stats.stats)?;
    *stats = DensifyStats::zeros(report.after);
    Ok(report)
}

/// Host waits and submissions of one [`densify_device`] (for the stage's
/// counts): one wait per threshold probe (one without a cap), then the
/// gather's submissions and the statistics' clear.
pub fn device_submissions(probes: u64) -> u64 {
    probes + splat_densify::APPLY_SUBMISSIONS + 1
}

/// The device densify-and-prune at `iteration`: the same result as
/// [`densify_reference`] (bit for bit but the children's means, within f32
/// rounding), with `g`, `m`, `v` and `stats` replaced by new device
/// buffers of the new length. The plan's counts come back in one wait per
/// threshold probe (one without a cap: the new length sizes the buffers);
/// the gather is submitted group by group without one
/// ([`splat_densify::apply`]), the old statistics are dropped before the
/// new ones are made, and nothing is uploaded. The trainer must drop its
/// gradient and splat buffers before (they are not read here, and the
/// peak is lower without them) and make them again at `report.after`.
#[allow(clippy::too_many_arguments)]
pub fn densify_device(
    ctx: &GpuContext,
    params: &DensifyParams,
    g: &mut DeviceGaussians,
    m: &mut DeviceGaussians,
    v: &mut DeviceGaussians,
    stats: &mut DeviceDensifyStats,
    iteration: u32,
    extent: f32,
) -> Result<DensifyReport> {
    let rules = params.rules(iteration, extent)?;
    if stats.len != g.len {
        return Err(Error::InvalidArgument(format!(
            "densify: statistics for {} Gaussians, parameters for {}",
            stats.len, g.len
        )));
    }
    let (threshold, plan, counts) =
        threshold_under_cap(rules.grad_threshold, params.max_gaussians, |t| {
            let r = Rules {
                grad_threshold: t,
                ..rules
            };
            let mut batch = ctx.batch("densify plan");
            let plan = splat_densify::record_plan(&mut batch, &r, g, &stats.stats)?;
            let slot = batch.read_words(&plan.counts, 0, 4);
            let counts = splat_densify::decode_counts(&batch.finish()?.words(slot));
            Ok((plan, counts))
        })?;
    let rules = Rules {
        grad_threshold: threshold,
        ..rules
    };
    let after = counts[3];
    let before = g.len as usize;
    // The statistics are read only by the plan: gone before the gather.
    *stats = DeviceDensifyStats {
        len: 0,
        stats: ctx.resident_buffer("densify statistics", 4)?,
    };
    let placeholder = || DeviceGaussians::uninit(ctx, "densify placeholder", 0);
    let (old_g, old_m, old_v) = (
        std::mem::replace(g, placeholder()?),
        std::mem::replace(m, placeholder()?),
        std::mem::replace(v, placeholder()?),
    );
    let [ng, nm, nv] = splat_densify::apply(ctx, &rules, &plan, after, old_g, old_m, old_v)?;
    drop(plan);
    *g = ng;
    *m = nm;
    *v = nv;
    *stats = DeviceDensifyStats::zeros(ctx, after)?;
    Ok(DensifyReport::from_counts(before, counts, threshold))
}

/// CPU reference of the opacity reset (see
/// `crate::kernels::splat_densify::reset_opacity_reference`).
pub fn reset_opacity_reference(
    params: &DensifyParams,
    g: &mut Gaussians,
    m: &mut Gaussians,
    v: &mut Gaussians,
) -> Result<()> {
    params.check()?;
    let n = g.len();
    if g.opacity_logits.len() != n || m.opacity_logits.len() != n || v.opacity_logits.len() != n {
        return Err(Error::InvalidArgument(
            "opacity reset: parameter and moment lengths differ".into(),
        ));
    }
    splat_densify::reset_opacity_reference(
        &mut g.opacity_logits,
        &mut m.opacity_logits,
        &mut v.opacity_logits,
        params.reset_logit(),
    );
    Ok(())
}

/// Record the device opacity reset into `batch` (one dispatch).
pub fn record_reset_opacity(
    batch: &mut crate::gpu::Batch<'_>,
    params: &DensifyParams,
    g: &DeviceGaussians,
    m: &DeviceGaussians,
    v: &DeviceGaussians,
) -> Result<()> {
    params.check()?;
    if m.len != g.len || v.len != g.len {
        return Err(Error::InvalidArgument(
            "opacity reset: parameter and moment lengths differ".into(),
        ));
    }
    splat_densify::record_reset_opacity(
        batch,
        &g.opacity_logits,
        &m.opacity_logits,
        &v.opacity_logits,
        g.len,
        params.reset_logit(),
    )
}
