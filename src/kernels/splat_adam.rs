//! Adam, as the original 3DGS optimises its Gaussians (`torch.optim.Adam`
//! with `eps=1e-15`, one parameter group per attribute, each with its own
//! learning rate). Host wrapper of `shaders/splat_adam.wgsl` and its CPU
//! reference side by side.
//!
//! For step `s` (counting from 1) and each float of a group:
//! `m = β1 m + (1 - β1) g`, `v = β2 v + (1 - β2) g²`,
//! `p -= (lr / (1 - β1^s)) m / (sqrt(v) / sqrt(1 - β2^s) + ε)`, which is
//! PyTorch's order of operations. The bias corrections are computed on the
//! host in f64 from the step and passed in the uniform with the learning
//! rate (an f32 `pow(β2, 30000)` on the device would be off in the sixth
//! digit), so one step of a training loop is six dispatches that change
//! nothing but their uniforms.
//!
//! Gradients beyond ±[`GRAD_LIMIT`] are clamped to it first. Without that a
//! finite but huge gradient (a broken step) overflows `(1 - β2) g²` to +inf
//! in f32, and `v = inf` then zeroes that parameter's updates forever, as an
//! f32 PyTorch Adam would; clamped, the step stays about `lr` in size, which
//! is what Adam's normalisation promises. The reference computes in f32 in
//! the device's order, so the two agree to rounding everywhere, overflow
//! and clamping included.
//!
//! A float whose gradient is NaN or ±inf is skipped (its parameter and
//! moments keep their values) and counted, on the device into one u32
//! counter per parameter group (atomic integer adds, which are portable),
//! in the reference by its return value. One broken gradient then costs one
//! step of that float, instead of a NaN parameter that the next renders
//! spread into every pixel and Gaussian it touches; the trainer reads the
//! counters back with the loss and records them in `stage.json`.

use std::sync::Arc;

use rayon::prelude::*;

use super::wgsl::splat_adam::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, TrackedBuffer};
use crate::splat::device::{DeviceGaussians, GROUP_FLOATS, GROUP_NAMES};
use crate::splat::types::Gaussians;

pub const SHADER: &str = super::wgsl::splat_adam::NAME;
const WG: u64 = 256;
/// |gradient| is clamped here (as `shaders/splat_adam.wgsl`'s GRAD_LIMIT).
pub const GRAD_LIMIT: f32 = 1e18;

/// Adam's hyperparameters. The default is the original 3DGS's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamConfig {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl Default for AdamConfig {
    /// β1 = 0.9, β2 = 0.999 (PyTorch's defaults) and ε = 1e-15, which
    /// `GaussianModel.training_setup` passes to `torch.optim.Adam`.
    fn default() -> Self {
        AdamConfig {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
        }
    }
}

impl AdamConfig {
    fn check(&self) -> Result<()> {
        let unit = |b: f32| (0.0..1.0).contains(&b);
        if !(unit(self.beta1) && unit(self.beta2) && self.eps.is_finite() && self.eps > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "Adam {self:?}: betas must be within [0, 1) and eps finite and positive"
            )));
        }
        Ok(())
    }

    /// (1 - β1^step, sqrt(1 - β2^step)) in f64, rounded to f32.
    fn bias_corrections(&self, step: u32) -> (f32, f32) {
        let b1 = 1.0 - (self.beta1 as f64).powi(step as i32);
        let b2 = 1.0 - (self.beta2 as f64).powi(step as i32);
        (b1 as f32, b2.sqrt() as f32)
    }
}

fn check_step(lr: f32, step: u32, cfg: &AdamConfig) -> Result<()> {
    cfg.check()?;
    if step == 0 || step > i32::MAX as u32 {
        return Err(Error::InvalidArgument(format!(
            "Adam step {step}: steps count from 1"
        )));
    }
    if !(lr.is_finite() && lr >= 0.0) {
        return Err(Error::InvalidArgument(format!(
            "Adam learning rate {lr}: must be finite and not negative"
        )));
    }
    Ok(())
}

/// Counters of skipped floats, one per parameter group (24 bytes).
pub const COUNTERS: usize = 6;

/// One parameter's update, f32 in the device's order; false (and nothing
/// changed) when the gradient is not finite.
#[inline]
fn update(
    p: &mut f32,
    g: f32,
    m: &mut f32,
    v: &mut f32,
    step_size: f32,
    bias2_sqrt: f32,
    cfg: &AdamConfig,
) -> bool {
    if !g.is_finite() {
        return false;
    }
    let g = g.clamp(-GRAD_LIMIT, GRAD_LIMIT);
    *m = cfg.beta1 * *m + (1.0 - cfg.beta1) * g;
    *v = cfg.beta2 * *v + (1.0 - cfg.beta2) * g * g;
    let denom = v.sqrt() / bias2_sqrt + cfg.eps;
    *p -= step_size * *m / denom;
    true
}

/// CPU reference: one Adam step of `param` in place (with its moments `m`
/// and `v`), step counting from 1; returns how many floats were skipped for
/// a non-finite gradient. All four slices have the same length; arguments
/// as [`record`] / [`step_gaussians`] validate them.
pub fn adam_reference(
    param: &mut [f32],
    grad: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    lr: f32,
    step: u32,
    cfg: &AdamConfig,
) -> u64 {
    let (bias1, bias2_sqrt) = cfg.bias_corrections(step);
    let step_size = lr / bias1;
    param
        .par_iter_mut()
        .zip(grad.par_iter())
        .zip(m.par_iter_mut().zip(v.par_iter_mut()))
        .map(|((p, &g), (m, v))| !update(p, g, m, v, step_size, bias2_sqrt, cfg) as u64)
        .sum()
}

/// Record one Adam step over the first `len` floats of `param`, `grad`,
/// `m` and `v` (device buffers, updated in place) into `batch`: one
/// dispatch, nothing read back. Floats with a non-finite gradient are
/// skipped and counted into u32 `counter` of `nonfinite`.
#[allow(clippy::too_many_arguments)]
pub fn record(
    batch: &mut Batch<'_>,
    param: &TrackedBuffer,
    grad: &TrackedBuffer,
    m: &TrackedBuffer,
    v: &TrackedBuffer,
    nonfinite: &TrackedBuffer,
    counter: u32,
    len: u64,
    lr: f32,
    step: u32,
    cfg: &AdamConfig,
) -> Result<()> {
    check_step(lr, step, cfg)?;
    if nonfinite.size() < (counter as u64 + 1) * 4 {
        return Err(Error::InvalidArgument(format!(
            "Adam counter {counter}: the counter buffer holds {} bytes",
            nonfinite.size()
        )));
    }
    if len > u32::MAX as u64 {
        return Err(Error::InvalidArgument(format!(
            "Adam over {len} floats: more than a u32 index reaches"
        )));
    }
    for (what, b) in [("param", param), ("grad", grad), ("m", m), ("v", v)] {
        if b.size() < len * 4 {
            return Err(Error::InvalidArgument(format!(
                "Adam {what} buffer holds {} bytes, {len} floats need {}",
                b.size(),
                len * 4
            )));
        }
    }
    if len == 0 {
        return Ok(());
    }
    let (bias1, bias2_sqrt) = cfg.bias_corrections(step);
    let ctx = batch.ctx();
    let grid = fold_workgroups(
        len.div_ceil(WG),
        ctx.limits().max_compute_workgroups_per_dimension,
    )?;
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "step")?,
        &Params {
            len: len as u32,
            step,
            lr,
            beta1: cfg.beta1,
            beta2: cfg.beta2,
            eps: cfg.eps,
            bias1,
            bias2_sqrt,
            counter,
            pad0: 0,
            pad1: 0,
            pad2: 0,
        },
        &[
            param.as_entire_binding(),
            grad.as_entire_binding(),
            m.as_entire_binding(),
            v.as_entire_binding(),
            nonfinite.as_entire_binding(),
        ],
        grid,
    )
}

fn same_shape(what: &str, a: &DeviceGaussians, b: &DeviceGaussians) -> Result<()> {
    if a.len != b.len {
        return Err(Error::InvalidArgument(format!(
            "Adam: {what} holds {} Gaussians, the parameters {}",
            b.len, a.len
        )));
    }
    Ok(())
}

/// One Adam step of every parameter group, each with its learning rate
/// (`lrs` in [`GROUP_NAMES`] order, as `crate::splat::optim::LearningRates::at`
/// gives them): six dispatches into `batch`. Group k's skipped floats are
/// counted into u32 k of `nonfinite` ([`COUNTERS`] of them).
#[allow(clippy::too_many_arguments)]
pub fn record_gaussians(
    batch: &mut Batch<'_>,
    params: &DeviceGaussians,
    grads: &DeviceGaussians,
    m: &DeviceGaussians,
    v: &DeviceGaussians,
    nonfinite: &TrackedBuffer,
    lrs: [f32; 6],
    step: u32,
    cfg: &AdamConfig,
) -> Result<()> {
    same_shape("the gradient", params, grads)?;
    same_shape("m", params, m)?;
    same_shape("v", params, v)?;
    let (p, g, m, v) = (params.groups(), grads.groups(), m.groups(), v.groups());
    for k in 0..6 {
        let len = params.len as u64 * GROUP_FLOATS[k] as u64;
        record(
            batch, p[k], g[k], m[k], v[k], nonfinite, k as u32, len, lrs[k], step, cfg,
        )?;
    }
    Ok(())
}

/// The six groups of `g` as flat float slices, in [`GROUP_NAMES`] order.
fn flat(g: &Gaussians) -> [&[f32]; 6] {
    [
        bytemuck::cast_slice(&g.means),
        bytemuck::cast_slice(&g.log_scales),
        bytemuck::cast_slice(&g.quats),
        &g.opacity_logits,
        bytemuck::cast_slice(&g.sh_dc),
        &g.sh_rest,
    ]
}

fn flat_mut(g: &mut Gaussians) -> [&mut [f32]; 6] {
    [
        bytemuck::cast_slice_mut(&mut g.means),
        bytemuck::cast_slice_mut(&mut g.log_scales),
        bytemuck::cast_slice_mut(&mut g.quats),
        &mut g.opacity_logits,
        bytemuck::cast_slice_mut(&mut g.sh_dc),
        &mut g.sh_rest,
    ]
}

/// Whether every float is finite: chunks in parallel, each a branch-free
/// fold that vectorises. The CPU trainer checks 3 x 59 floats a Gaussian
/// every step; one thread's early-exit scan took twice as long as the
/// update itself (and rayon's `position_first` over ten times longer still).
fn all_finite(values: &[f32]) -> bool {
    values
        .par_chunks(1 << 14)
        .all(|c| c.iter().fold(true, |ok, x| ok & x.is_finite()))
}

/// Shapes of all four; finiteness of the parameters and moments (a
/// gradient may be anything: non-finite ones are skipped and counted).
fn check_gaussians(params: &Gaussians, others: [(&str, &Gaussians); 3]) -> Result<()> {
    let n = params.len();
    for (what, g) in std::iter::once(("the parameters", params)).chain(others) {
        let finite_needed = what != "the gradients";
        for (k, group) in flat(g).iter().enumerate() {
            if group.len() != n * GROUP_FLOATS[k] {
                return Err(Error::InvalidArgument(format!(
                    "Adam: {what}' {} hold {} floats, {n} Gaussians need {}",
                    GROUP_NAMES[k],
                    group.len(),
                    n * GROUP_FLOATS[k]
                )));
            }
            if !finite_needed {
                continue;
            }
            if !all_finite(group) {
                let i = group
                    .iter()
                    .position(|x| !x.is_finite())
                    .expect("a float that is not finite");
                return Err(Error::InvalidArgument(format!(
                    "Adam: {what}' {} float {i} is {}: everything must be finite",
                    GROUP_NAMES[k], group[i]
                )));
            }
        }
    }
    Ok(())
}

/// One Adam step of every group of `params` in place (host-slice
/// convenience for tests and small calls; the CPU path is the reference).
/// All four sets hold the same number of Gaussians, parameters and moments
/// finite. Returns the floats skipped for a non-finite gradient, per group.
#[allow(clippy::too_many_arguments)]
pub fn step_gaussians(
    compute: &Compute,
    params: &mut Gaussians,
    grads: &Gaussians,
    m: &mut Gaussians,
    v: &mut Gaussians,
    lrs: [f32; 6],
    step: u32,
    cfg: &AdamConfig,
) -> Result<[u64; COUNTERS]> {
    for lr in lrs {
        check_step(lr, step, cfg)?;
    }
    check_gaussians(params, [("the gradients", grads), ("m", m), ("v", v)])?;
    match compute {
        Compute::Cpu => {
            let (p, g, mm, vv) = (flat_mut(params), flat(grads), flat_mut(m), flat_mut(v));
            let mut skipped = [0u64; COUNTERS];
            for (k, ((p, g), (mm, vv))) in
                p.into_iter().zip(g).zip(mm.into_iter().zip(vv)).enumerate()
            {
                skipped[k] = adam_reference(p, g, mm, vv, lrs[k], step, cfg);
            }
            Ok(skipped)
        }
        Compute::Gpu(ctx) => step_gaussians_gpu(ctx, params, grads, m, v, lrs, step, cfg),
    }
}

#[allow(clippy::too_many_arguments)]
fn step_gaussians_gpu(
    ctx: &Arc<GpuContext>,
    params: &mut Gaussians,
    grads: &Gaussians,
    m: &mut Gaussians,
    v: &mut Gaussians,
    lrs: [f32; 6],
    step: u32,
    cfg: &AdamConfig,
) -> Result<[u64; COUNTERS]> {
    let dp = DeviceGaussians::upload(ctx, "adam params", params)?;
    let dg = DeviceGaussians::upload(ctx, "adam grads", grads)?;
    let dm = DeviceGaussians::upload(ctx, "adam m", m)?;
    let dv = DeviceGaussians::upload(ctx, "adam v", v)?;
    let counters = ctx.upload_bytes("adam nonfinite", &[0u8; COUNTERS * 4])?;
    let mut batch = ctx.batch("splat_adam");
    record_gaussians(&mut batch, &dp, &dg, &dm, &dv, &counters, lrs, step, cfg)?;
    let (rp, rm, rv) = (
        dp.read(&mut batch),
        dm.read(&mut batch),
        dv.read(&mut batch),
    );
    let rc = batch.read(&counters, 0, COUNTERS as u64 * 4);
    let back = batch.finish()?;
    *params = rp.decode(&back);
    *m = rm.decode(&back);
    *v = rv.decode(&back);
    Ok(decode_counters(&back.words(rc)))
}

/// The counters as [`record_gaussians`] leaves them, widened.
pub fn decode_counters(words: &[u32]) -> [u64; COUNTERS] {
    std::array::from_fn(|k| words.get(k).copied().unwrap_or(0) as u64)
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/splat_adam.toml`).
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec};

    fn signed(w: u32) -> f32 {
        (w >> 8) as f32 / (1u32 << 23) as f32 - 1.0
    }

    /// Parameters, gradients and moments of `n` floats: `random`: gradients
    /// of about 1e-3, moments as after some steps; `extremes`: gradients
    /// that are zero, ±1e30 (clamped), ±1e21 (whose (1 - β2) g² would
    /// overflow f32 but for the clamp), ±9e17 (just inside the clamp),
    /// 1e-30 (the update is then ε-dominated) or ordinary, and moments that
    /// are zero or large. Parameters are about 1e-2, so an f32 parameter
    /// resolves its update (about lr) to a few parts in 1e5.
    pub fn state(data: &str, n: u64, seed: u64) -> Result<[Vec<f32>; 4]> {
        let w = random_words(4 * n, seed);
        let n = n as usize;
        let param: Vec<f32> = (0..n).map(|i| signed(w[i]) * 1e-2).collect();
        let mut grad: Vec<f32> = (0..n).map(|i| signed(w[n + i]) * 1e-3).collect();
        let mut m: Vec<f32> = (0..n).map(|i| signed(w[2 * n + i]) * 1e-4).collect();
        let mut v: Vec<f32> = (0..n)
            .map(|i| (signed(w[3 * n + i]) * 1e-4).powi(2))
            .collect();
        match data {
            "random" => {}
            "nonfinite" => {
                // Every third gradient NaN, +inf or -inf: skipped, counted.
                for i in 0..n {
                    match w[n + i] % 9 {
                        0 => grad[i] = f32::NAN,
                        1 => grad[i] = f32::INFINITY,
                        2 => grad[i] = f32::NEG_INFINITY,
                        _ => {}
                    }
                }
            }
            "extremes" => {
                for i in 0..n {
                    let sign = if w[i] & 1 == 0 { 1.0 } else { -1.0 };
                    match w[n + i] % 6 {
                        0 => grad[i] = 0.0,
                        1 => grad[i] = sign * 1e30,
                        2 => grad[i] = sign * 1e21,
                        3 => grad[i] = sign * 9e17,
                        4 => grad[i] = sign * 1e-30,
                        _ => {}
                    }
                    match w[2 * n + i] % 4 {
                        0 => (m[i], v[i]) = (0.0, 0.0),
                        1 => (m[i], v[i]) = (sign * 1e17, 1e35),
                        _ => {}
                    }
                }
            }
            other => {
                return Err(Error::InvalidArgument(format!(
                    "unknown Adam data '{other}'"
                )))
            }
        }
        Ok([param, grad, m, v])
    }

    /// Whether two f32 agree to a few roundings (relative 1e-5, or within
    /// 1e-30 of each other, for values that flush to zero on a device).
    pub fn close(a: f32, b: f32) -> bool {
        a == b || (a as f64 - b as f64).abs() <= 1e-5 * (b as f64).abs().max(a.abs() as f64) + 1e-30
    }

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["steps", "lr"])?;
        let steps = case.u32_or("steps", 2)?;
        let lr = case.f64_or("lr", 1.6e-4)? as f32;
        let cfg = AdamConfig::default();
        let [param, grad, m, v] = state(&case.data, case.n, case.seed)?;
        let n = case.n;
        let mut report = CaseReport {
            elements: n,
            compared: 3 * n,
            // Zero, clamped, near-limit and negligible gradients.
            extreme_share: share_of(&grad, |&g| {
                !g.is_finite() || g == 0.0 || g.abs() >= 0.5 * GRAD_LIMIT || g.abs() < 1e-20
            }),
            ..Default::default()
        };
        // The device runs `steps` steps in one batch on buffers it keeps.
        let up = |label: &str, x: &[f32]| -> Result<TrackedBuffer> {
            ctx.upload_bytes(label, bytemuck::cast_slice(x))
        };
        let (dp, dg, dm, dv) = (
            up("p", &param)?,
            up("g", &grad)?,
            up("m", &m)?,
            up("v", &v)?,
        );
        // Sentinel-filled, to show the kernel adds to the counter it names
        // and nothing else: counter 1 of three.
        let sentinel = 0x5eed_0000u32;
        let counters = ctx.upload_bytes("nonfinite", bytemuck::cast_slice(&[sentinel; 3]))?;
        let mut batch = ctx.batch("adam conformance");
        for s in 1..=steps {
            record(&mut batch, &dp, &dg, &dm, &dv, &counters, 1, n, lr, s, &cfg)?;
        }
        let slots = [&dp, &dm, &dv].map(|b| batch.read(b, 0, n * 4));
        let counted = batch.read(&counters, 0, 12);
        let back = batch.finish()?;
        let got = slots.map(|s| {
            let mut f = back.floats(s);
            f.truncate(n as usize);
            f
        });
        let (mut wp, mut wm, mut wv) = (param, m, v);
        let mut skipped = 0u64;
        for s in 1..=steps {
            skipped += adam_reference(&mut wp, &grad, &mut wm, &mut wv, lr, s, &cfg);
        }
        let c = back.words(counted);
        let want = [sentinel, sentinel.wrapping_add(skipped as u32), sentinel];
        if c != want {
            report.mismatch = Some(format!(
                "non-finite counters {c:x?}, the reference's {want:x?} ({skipped} skipped)"
            ));
            return Ok(report);
        }
        for (what, g, w) in [
            ("param", &got[0], &wp),
            ("m", &got[1], &wm),
            ("v", &got[2], &wv),
        ] {
            if g.len() != w.len() {
                report.mismatch = Some(format!("{what}: {} floats for {}", g.len(), w.len()));
                break;
            }
            if let Some(i) = (0..w.len()).find(|&i| !close(g[i], w[i])) {
                report.mismatch = Some(format!(
                    "{what} {i}: gpu {} vs reference {} (grad {})",
                    g[i], w[i], grad[i]
                ));
                break;
            }
        }
        Ok(report)
    }
}
