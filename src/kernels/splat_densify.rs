//! Adaptive density control (the original 3DGS's `densify_and_prune` and
//! `reset_opacity`): host wrapper of `shaders/splat_densify.wgsl` and the
//! CPU reference side by side. The schedule, the defaults and the
//! statistics live in `crate::splat::densify`; this module takes the
//! decision [`Rules`] of one densification step, already in the stored
//! parameters' spaces.
//!
//! For every Gaussian `i` with mean view-space gradient `g = accum / count`
//! (0 when it was never visible) and largest log scale `s`:
//! - *dense* when `g >= grad_threshold` (tested as `accum >= threshold *
//!   count`, exact on both paths);
//! - dense and `s <= ln(percent_dense * extent)`: *cloned* (an exact copy:
//!   the original copies the mean unchanged);
//! - dense and larger: *split* into `N` children, each with the log scale
//!   `s - ln(0.8 N)` and a mean `R(q) (exp(log_scale) ⊙ z) + μ`, `z` three
//!   standard normals hashed from (seed, i, child, axis), and the parent
//!   is removed;
//! - then every Gaussian (originals, clones, children) is *pruned* when its
//!   opacity logit is below `logit(min_opacity)`, or (size prunes on) its
//!   largest log scale is above `ln(0.1 extent)` or its max screen radius
//!   above the limit. Clones and children have a zero radius (the
//!   original's `densification_postfix` resets `max_radii2D`).
//!
//! Output order (both paths): the kept originals in their order, then the
//! kept clones in their parents' order, then the kept children child-major
//! (child 0 of every kept split parent in order, then child 1, ...), which
//! is the original's `torch.cat` of clones and `repeat(N, 1)` children
//! after `prune_points`. Adam moments: kept originals keep theirs, every
//! new Gaussian starts at zero (`cat_tensors_to_optimizer`).
//!
//! The device path is two batches: classify, three predicate scans and the
//! count, with one wait to read the four counts back (the new length sizes
//! the new buffers); then route and gather into the new buffers, submitted
//! without a wait.

use rayon::prelude::*;

use super::prefix_sum::{self, ScanMode};
use super::wgsl::splat_densify::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, GpuContext, SegmentedBuffer, TrackedBuffer};
use crate::splat::device::{DeviceGaussians, GROUP_FLOATS, GROUP_NAMES};
use crate::splat::math::{normalize_quat, quat_to_rotation};
use crate::splat::types::{Gaussians, SH_REST};

pub const SHADER: &str = super::wgsl::splat_densify::NAME;
const WG: u64 = 256;

const MODE_COPY: u32 = 0;
const MODE_MOMENT: u32 = 1;
const MODE_SCALES: u32 = 2;

/// One densification step's decisions, in the stored parameters' spaces
/// (see the module docs). Build with `crate::splat::densify::DensifyParams::rules`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rules {
    /// Mean view-space gradient (NDC units) from which a Gaussian densifies.
    pub grad_threshold: f32,
    /// `ln(percent_dense * extent)`.
    pub clone_max_log_scale: f32,
    /// `logit(min_opacity)`.
    pub prune_logit: f32,
    /// `ln(0.1 extent)`, or +inf with the size prunes off.
    pub world_max_log_scale: f32,
    /// Largest max screen radius kept (px), or +inf.
    pub screen_max: f32,
    /// Children per split Gaussian (at least 1).
    pub split_n: u32,
    /// `ln(0.8 N)`.
    pub split_log_shrink: f32,
    /// Seeds the children's samples.
    pub seed: u32,
}

/// How one densification step changed the model. Clones and children the
/// prune removes are never counted as made: `after = before - pruned -
/// split + cloned + N * split`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DensifyReport {
    /// Gaussians before the step.
    pub before: usize,
    /// Clones in the result.
    pub cloned: usize,
    /// Gaussians replaced by their `N` children (children in the result).
    pub split: usize,
    /// Originals removed otherwise (pruned, or split into children that
    /// were all pruned).
    pub pruned: usize,
    pub after: usize,
    /// The gradient threshold the step used: the rules' own, or the higher
    /// one a cap on the Gaussian count chose (`crate::splat::densify`).
    pub grad_threshold: f32,
}

impl DensifyReport {
    /// From the plan's four counts (kept originals, clones, split parents,
    /// new length) under `grad_threshold`.
    pub fn from_counts(before: usize, counts: [u32; 4], grad_threshold: f32) -> Self {
        let [kept, cloned, split, after] = counts.map(|c| c as usize);
        DensifyReport {
            before,
            cloned,
            split,
            pruned: before - kept - split,
            after,
            grad_threshold,
        }
    }
}

/// What happens to one original Gaussian.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Decision {
    pub clone: bool,
    pub split: bool,
    pub keep: bool,
    pub keep_clone: bool,
    pub keep_children: bool,
}

impl Rules {
    fn check(&self) -> Result<()> {
        let finite = [
            self.grad_threshold,
            self.clone_max_log_scale,
            self.prune_logit,
            self.split_log_shrink,
        ];
        if finite.iter().any(|x| !x.is_finite())
            || self.world_max_log_scale.is_nan()
            || self.screen_max.is_nan()
            || self.split_n == 0
        {
            return Err(Error::InvalidArgument(format!(
                "densify rules {self:?}: thresholds must be numbers and split_n at least 1"
            )));
        }
        Ok(())
    }

    fn pruned(&self, logit: f32, max_log_scale: f32, radius: f32) -> bool {
        logit < self.prune_logit
            || max_log_scale > self.world_max_log_scale
            || radius > self.screen_max
    }

    /// The decision for one Gaussian (the shader's `classify`).
    pub fn decide(&self, log_scale: [f32; 3], logit: f32, stat: [f32; 3]) -> Decision {
        let [accum, count, radius] = stat;
        let s = log_scale[0].max(log_scale[1]).max(log_scale[2]);
        let dense = count > 0.0 && accum >= self.grad_threshold * count;
        let big = s > self.clone_max_log_scale;
        let (split, clone) = (dense && big, dense && !big);
        Decision {
            clone,
            split,
            keep: !split && !self.pruned(logit, s, radius),
            keep_clone: clone && !self.pruned(logit, s, 0.0),
            keep_children: split && !self.pruned(logit, s - self.split_log_shrink, 0.0),
        }
    }

    fn params(&self, n: u64, floats: u32, mode: u32, reset_logit: f32) -> Params {
        Params {
            n: n as u32,
            floats,
            mode,
            split_n: self.split_n,
            grad_threshold: self.grad_threshold,
            clone_max_log_scale: self.clone_max_log_scale,
            prune_logit: self.prune_logit,
            world_max_log_scale: self.world_max_log_scale,
            screen_max: self.screen_max,
            split_log_shrink: self.split_log_shrink,
            seed: self.seed,
            reset_logit,
        }
    }
}

/// 32-bit PCG hash (as the shader's `pcg`).
pub fn pcg(v: u32) -> u32 {
    let state = v.wrapping_mul(747_796_405).wrapping_add(2_891_336_453);
    let word = ((state >> ((state >> 28) + 4)) ^ state).wrapping_mul(277_803_737);
    (word >> 22) ^ word
}

fn draw(seed: u32, i: u32, k: u32, axis: u32, j: u32) -> u32 {
    seed ^ pcg(i ^ pcg(k.wrapping_mul(8).wrapping_add(axis * 2 + j)))
}

/// The standard normal of child `k` of Gaussian `i` along `axis` (f64 of
/// the shader's f32 Box-Muller on the same two hashed uniforms).
pub fn child_normal(seed: u32, i: u32, k: u32, axis: u32) -> f64 {
    let u1 = ((pcg(draw(seed, i, k, axis, 0)) >> 8) + 1) as f64 / 16_777_216.0;
    let u2 = (pcg(draw(seed, i, k, axis, 1)) >> 8) as f64 / 16_777_216.0;
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// The mean of child `k` of Gaussian `i` (f64 inside).
pub fn child_mean(
    seed: u32,
    i: u32,
    k: u32,
    mean: [f32; 3],
    log_scale: [f32; 3],
    quat: [f32; 4],
) -> [f32; 3] {
    let q = normalize_quat(quat.map(|c| c as f64)).map_or([1.0, 0.0, 0.0, 0.0], |(q, _)| q);
    let r = quat_to_rotation(q);
    let z: [f64; 3] =
        std::array::from_fn(|a| (log_scale[a] as f64).exp() * child_normal(seed, i, k, a as u32));
    std::array::from_fn(|a| {
        (mean[a] as f64 + r[a][0] * z[0] + r[a][1] * z[1] + r[a][2] * z[2]) as f32
    })
}

/// Where every output Gaussian comes from: (source index, kind), kind 0
/// kept, 1 clone, 2 + k child k, in the output order of the module docs.
pub fn route_reference(decisions: &[Decision], split_n: u32) -> Vec<(u32, u32)> {
    let mut route: Vec<(u32, u32)> = Vec::new();
    let idx = |f: fn(&Decision) -> bool| -> Vec<u32> {
        (0..decisions.len() as u32)
            .filter(|&i| f(&decisions[i as usize]))
            .collect()
    };
    route.extend(idx(|d| d.keep).into_iter().map(|i| (i, 0)));
    route.extend(idx(|d| d.keep_clone).into_iter().map(|i| (i, 1)));
    let parents = idx(|d| d.keep_children);
    for k in 0..split_n {
        route.extend(parents.iter().map(|&i| (i, 2 + k)));
    }
    route
}

fn check_lengths(g: &Gaussians, what: &str, n: usize) -> Result<()> {
    let lens = [
        g.means.len(),
        g.log_scales.len(),
        g.quats.len(),
        g.opacity_logits.len(),
        g.sh_dc.len(),
        g.sh_rest.len() / SH_REST,
    ];
    if lens.iter().any(|&l| l != n) || g.sh_rest.len() != n * SH_REST {
        return Err(Error::InvalidArgument(format!(
            "densify: {what} has group lengths {lens:?}, expected {n} Gaussians"
        )));
    }
    Ok(())
}

/// CPU reference: one densify-and-prune of `params` with Adam moments `m`
/// and `v` from `stats` (`[accum, count, max_radius]` per Gaussian),
/// replacing all three with the new arrays.
pub fn densify_reference(
    rules: &Rules,
    params: &mut Gaussians,
    m: &mut Gaussians,
    v: &mut Gaussians,
    stats: &[[f32; 3]],
) -> Result<DensifyReport> {
    rules.check()?;
    let n = params.len();
    check_lengths(params, "the parameters", n)?;
    check_lengths(m, "m", n)?;
    check_lengths(v, "v", n)?;
    if stats.len() != n {
        return Err(Error::InvalidArgument(format!(
            "densify: {} statistics for {n} Gaussians",
            stats.len()
        )));
    }
    // NaN compares false everywhere, so it would silently keep (or clone) a
    // broken Gaussian: refuse it instead.
    let floats: [(&str, &[f32]); 5] = [
        ("means", bytemuck::cast_slice(&params.means)),
        ("log scales", bytemuck::cast_slice(&params.log_scales)),
        ("quaternions", bytemuck::cast_slice(&params.quats)),
        ("opacity logits", &params.opacity_logits),
        ("statistics", bytemuck::cast_slice(stats)),
    ];
    for (what, xs) in floats {
        if let Some(j) = xs.iter().position(|x| x.is_nan()) {
            return Err(Error::InvalidArgument(format!(
                "densify: {what} float {j} is NaN"
            )));
        }
    }
    let decisions = decide_all(rules, params, stats);
    let route = route_reference(&decisions, rules.split_n);
    let new_params = gather_reference(params, &route, |g, &(i, kind)| {
        let i = i as usize;
        let mut log_scale = g.log_scales[i];
        let mut mean = g.means[i];
        if kind >= 2 {
            mean = child_mean(rules.seed, i as u32, kind - 2, mean, log_scale, g.quats[i]);
            log_scale = log_scale.map(|s| s - rules.split_log_shrink);
        }
        (mean, log_scale)
    });
    let moments = |g: &Gaussians| -> Gaussians {
        let kept = route.iter().take_while(|r| r.1 == 0).count();
        let mut out = gather_reference(g, &route[..kept], |g, &(i, _)| {
            (g.means[i as usize], g.log_scales[i as usize])
        });
        let fresh = route.len() - kept;
        let zeros = Gaussians {
            means: vec![[0.0; 3]; fresh],
            log_scales: vec![[0.0; 3]; fresh],
            quats: vec![[0.0; 4]; fresh],
            opacity_logits: vec![0.0; fresh],
            sh_dc: vec![[0.0; 3]; fresh],
            sh_rest: vec![0.0; fresh * SH_REST],
        };
        append(&mut out, zeros);
        out
    };
    *m = moments(m);
    *v = moments(v);
    *params = new_params;
    Ok(DensifyReport::from_counts(
        n,
        counts_of(&decisions, rules.split_n),
        rules.grad_threshold,
    ))
}

fn decide_all(rules: &Rules, params: &Gaussians, stats: &[[f32; 3]]) -> Vec<Decision> {
    (0..params.len())
        .into_par_iter()
        .map(|i| rules.decide(params.log_scales[i], params.opacity_logits[i], stats[i]))
        .collect()
}

/// The plan's four counts of `decisions`: kept originals, kept clones,
/// kept split parents, new length.
fn counts_of(decisions: &[Decision], split_n: u32) -> [u32; 4] {
    let count = |f: fn(&Decision) -> bool| decisions.iter().filter(|d| f(d)).count() as u32;
    let (kept, clones, parents) = (
        count(|d| d.keep),
        count(|d| d.keep_clone),
        count(|d| d.keep_children),
    );
    [kept, clones, parents, kept + clones + split_n * parents]
}

/// CPU reference of the plan alone: the four counts [`densify_reference`]
/// would report under `rules`, without building the new arrays (what a
/// cap on the Gaussian count probes). Inputs as [`densify_reference`]'s,
/// unchecked but for the lengths.
pub fn counts_reference(rules: &Rules, params: &Gaussians, stats: &[[f32; 3]]) -> Result<[u32; 4]> {
    rules.check()?;
    check_lengths(params, "the parameters", stats.len())?;
    Ok(counts_of(&decide_all(rules, params, stats), rules.split_n))
}

fn append(a: &mut Gaussians, b: Gaussians) {
    a.means.extend(b.means);
    a.log_scales.extend(b.log_scales);
    a.quats.extend(b.quats);
    a.opacity_logits.extend(b.opacity_logits);
    a.sh_dc.extend(b.sh_dc);
    a.sh_rest.extend(b.sh_rest);
}

/// The Gaussians of `route` from `g`, means and log scales from `geometry`.
fn gather_reference(
    g: &Gaussians,
    route: &[(u32, u32)],
    geometry: impl Fn(&Gaussians, &(u32, u32)) -> ([f32; 3], [f32; 3]) + Sync,
) -> Gaussians {
    let geo: Vec<([f32; 3], [f32; 3])> = route.par_iter().map(|r| geometry(g, r)).collect();
    Gaussians {
        means: geo.iter().map(|x| x.0).collect(),
        log_scales: geo.iter().map(|x| x.1).collect(),
        quats: route.iter().map(|&(i, _)| g.quats[i as usize]).collect(),
        opacity_logits: route
            .iter()
            .map(|&(i, _)| g.opacity_logits[i as usize])
            .collect(),
        sh_dc: route.iter().map(|&(i, _)| g.sh_dc[i as usize]).collect(),
        sh_rest: route
            .iter()
            .flat_map(|&(i, _)| {
                let i = i as usize;
                g.sh_rest[i * SH_REST..(i + 1) * SH_REST].iter().copied()
            })
            .collect(),
    }
}

/// CPU reference of the opacity reset: `logit = min(logit, reset_logit)`
/// (`min(sigmoid(x), p)` through the logit, without the original's
/// sigmoid/logit round trip), and the opacity group's moments zeroed
/// (`replace_tensor_to_optimizer`).
pub fn reset_opacity_reference(logits: &mut [f32], m: &mut [f32], v: &mut [f32], reset_logit: f32) {
    for x in logits.iter_mut() {
        *x = x.min(reset_logit);
    }
    m.fill(0.0);
    v.fill(0.0);
}

fn grid(ctx: &GpuContext, groups: u64) -> Result<crate::gpu::WorkgroupGrid> {
    fold_workgroups(groups, ctx.limits().max_compute_workgroups_per_dimension)
}

/// The first half of a device densification: the flags, their scans and
/// `counts` (kept originals, clones kept, split parents kept, new length).
pub struct Plan {
    len: u32,
    split_n: u32,
    flags: [SegmentedBuffer; 3],
    offsets: [SegmentedBuffer; 3],
    /// The scans' totals, which `counts` sums (kept for the plan's life).
    #[allow(dead_code)]
    totals: [TrackedBuffer; 3],
    /// Four words: kept, clones, split parents (all kept), new length.
    pub counts: TrackedBuffer,
}

fn single(b: &SegmentedBuffer) -> Result<&TrackedBuffer> {
    if b.segment_count() > 1 {
        return Err(Error::InvalidArgument(format!(
            "densify: {} flags need {} bindings; a DeviceGaussians this large cannot exist",
            b.len(),
            b.segment_count()
        )));
    }
    Ok(b.segment(0))
}

/// Record classify, the three scans and the count into `batch`. The plan's
/// buffers are its own (not batch scratch), so [`record_apply`] may use
/// them in a later batch. `stats` holds `3 * params.len` floats.
pub fn record_plan(
    batch: &mut Batch<'_>,
    rules: &Rules,
    params: &DeviceGaussians,
    stats: &TrackedBuffer,
) -> Result<Plan> {
    rules.check()?;
    let ctx = batch.ctx();
    let n = params.len as u64;
    if stats.size() < 12 * n {
        return Err(Error::InvalidArgument(format!(
            "densify: statistics buffer of {} bytes for {n} Gaussians",
            stats.size()
        )));
    }
    let seg = |label: &str| SegmentedBuffer::new(ctx, label, n.max(1));
    let flags = [
        seg("densify keep flags")?,
        seg("densify clone flags")?,
        seg("densify split flags")?,
    ];
    let offsets = [
        seg("densify keep offsets")?,
        seg("densify clone offsets")?,
        seg("densify split offsets")?,
    ];
    let word = |label: &str| ctx.storage_buffer(label, 4);
    let totals = [
        word("densify kept")?,
        word("densify clones")?,
        word("densify parents")?,
    ];
    let counts = ctx.storage_buffer("densify counts", 16)?;
    let p = rules.params(n, 0, 0, 0.0);
    if n > 0 {
        batch.dispatch(
            &*ctx.kernel(SHADER, SOURCE, "classify")?,
            &p,
            &[
                params.log_scales.as_entire_binding(),
                params.opacity_logits.as_entire_binding(),
                stats.as_entire_binding(),
                single(&flags[0])?.as_entire_binding(),
                single(&flags[1])?.as_entire_binding(),
                single(&flags[2])?.as_entire_binding(),
            ],
            grid(ctx, n.div_ceil(WG))?,
        )?;
        for k in 0..3 {
            prefix_sum::record_into(
                batch,
                &flags[k],
                &offsets[k],
                &totals[k],
                ScanMode::Predicate,
                prefix_sum::DEFAULT_ITEMS,
            )?;
        }
    } else {
        for t in &totals {
            batch.clear(t, 4);
        }
    }
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "count_outputs")?,
        &p,
        &[
            totals[0].as_entire_binding(),
            totals[1].as_entire_binding(),
            totals[2].as_entire_binding(),
            counts.as_entire_binding(),
        ],
        grid(ctx, 1)?,
    )?;
    Ok(Plan {
        len: params.len,
        split_n: rules.split_n,
        flags,
        offsets,
        totals,
        counts,
    })
}

/// The plan's counts as read back: (kept, clones, split parents, new length).
pub fn decode_counts(words: &[u32]) -> [u32; 4] {
    [words[0], words[1], words[2], words[3]]
}

/// A new buffer for group `g` of `n` Gaussians, not cleared: the gather
/// writes every float (and a test context's sentinel shows any it misses).
/// Resident (exact size, unpooled), as the trainer's state is.
fn uninit_group(ctx: &GpuContext, label: &str, g: usize, n: u32) -> Result<TrackedBuffer> {
    let what = format!("{label} {}", GROUP_NAMES[g]);
    let bytes = (n as u64 * GROUP_FLOATS[g] as u64 * 4).max(4);
    ctx.check_binding(&what, bytes)?;
    ctx.resident_buffer(&what, bytes)
}

/// Submissions [`apply`] makes (the route with the means, then one per
/// other group of the parameters and of both moments).
pub const APPLY_SUBMISSIONS: u64 = 1 + 5 + 6 + 6;

/// The second half: route every output slot, then gather the new
/// parameters and moments (`new_len` from the plan's counts) into new
/// buffers, returned as (params, m, v). The old `params`, `m` and `v` are
/// consumed one group at a time: each group's gather is submitted on its
/// own and the group it read is dropped right after, so besides the old
/// state only one new group (at most the SH rest, 180 bytes a Gaussian)
/// is ever allocated, instead of a whole second set of parameters and
/// moments (708 bytes a Gaussian) — the difference between densification
/// raising the trainer's peak and not (`crate::splat::memory_plan`).
/// [`APPLY_SUBMISSIONS`] submissions, no host wait, nothing read back.
pub fn apply(
    ctx: &GpuContext,
    rules: &Rules,
    plan: &Plan,
    new_len: u32,
    params: DeviceGaussians,
    m: DeviceGaussians,
    v: DeviceGaussians,
) -> Result<[DeviceGaussians; 3]> {
    for (what, g) in [("the parameters", &params), ("m", &m), ("v", &v)] {
        if g.len != plan.len {
            return Err(Error::InvalidArgument(format!(
                "densify: {what} hold {} Gaussians, the plan {}",
                g.len, plan.len
            )));
        }
    }
    if plan.split_n != rules.split_n {
        return Err(Error::InvalidArgument(
            "densify: rules differ from the plan's".into(),
        ));
    }
    const LABELS: [&str; 3] = ["densified params", "densified adam m", "densified adam v"];
    if new_len == 0 {
        let none = |set: usize| -> Result<DeviceGaussians> {
            let groups: Vec<TrackedBuffer> = (0..GROUP_NAMES.len())
                .map(|g| uninit_group(ctx, LABELS[set], g, 0))
                .collect::<Result<_>>()?;
            Ok(DeviceGaussians::from_groups(0, groups))
        };
        return Ok([none(0)?, none(1)?, none(2)?]);
    }
    let n = plan.len as u64;
    let route_bytes = 8 * new_len as u64;
    ctx.check_binding("densify route", route_bytes)?;
    let route = ctx.storage_buffer("densify route", route_bytes)?;
    let mut old: Vec<Vec<Option<TrackedBuffer>>> = [params, m, v]
        .into_iter()
        .map(|g| g.into_groups().into_iter().map(Some).collect())
        .collect();
    let mut new: Vec<Vec<Option<TrackedBuffer>>> = (0..3)
        .map(|_| (0..GROUP_NAMES.len()).map(|_| None).collect())
        .collect();
    // First: the route, and the means, which read the old log scales and
    // quaternions too (so those are dropped only later, with their groups).
    let mut batch = ctx.batch("densify route and means");
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "route")?,
        &rules.params(n, 0, 0, 0.0),
        &[
            single(&plan.flags[0])?.as_entire_binding(),
            single(&plan.flags[1])?.as_entire_binding(),
            single(&plan.flags[2])?.as_entire_binding(),
            single(&plan.offsets[0])?.as_entire_binding(),
            single(&plan.offsets[1])?.as_entire_binding(),
            single(&plan.offsets[2])?.as_entire_binding(),
            plan.counts.as_entire_binding(),
            route.as_entire_binding(),
        ],
        grid(ctx, n.div_ceil(WG))?,
    )?;
    let means = uninit_group(ctx, LABELS[0], 0, new_len)?;
    {
        let src = |g: usize| old[0][g].as_ref().expect("not yet dropped");
        batch.dispatch(
            &*ctx.kernel(SHADER, SOURCE, "split_means")?,
            &rules.params(new_len as u64, 3, 0, 0.0),
            &[
                route.as_entire_binding(),
                src(0).as_entire_binding(),
                src(1).as_entire_binding(),
                src(2).as_entire_binding(),
                means.as_entire_binding(),
            ],
            grid(ctx, (new_len as u64).div_ceil(WG))?,
        )?;
    }
    batch.submit()?;
    old[0][0] = None;
    new[0][0] = Some(means);
    let gather = ctx.kernel(SHADER, SOURCE, "gather")?;
    for set in 0..3 {
        for k in 0..GROUP_NAMES.len() {
            if set == 0 && k == 0 {
                continue; // the means, above
            }
            let mode = match (set, k) {
                (0, 1) => MODE_SCALES,
                (0, _) => MODE_COPY,
                _ => MODE_MOMENT,
            };
            let dst = uninit_group(ctx, LABELS[set], k, new_len)?;
            let floats = new_len as u64 * GROUP_FLOATS[k] as u64;
            let mut batch = ctx.batch("densify gather");
            batch.dispatch(
                &gather,
                &rules.params(floats, GROUP_FLOATS[k] as u32, mode, 0.0),
                &[
                    route.as_entire_binding(),
                    old[set][k]
                        .as_ref()
                        .expect("each group read once")
                        .as_entire_binding(),
                    dst.as_entire_binding(),
                ],
                grid(ctx, floats.div_ceil(WG))?,
            )?;
            batch.submit()?;
            // Submitted: dropping the source now is safe (the device frees it
            // once the gather has run) and makes room for the next group.
            old[set][k] = None;
            new[set][k] = Some(dst);
        }
    }
    let mut sets = new.into_iter().map(|groups| {
        DeviceGaussians::from_groups(
            new_len,
            groups
                .into_iter()
                .map(|b| b.expect("every group gathered"))
                .collect(),
        )
    });
    Ok([
        sets.next().expect("three sets"),
        sets.next().expect("three sets"),
        sets.next().expect("three sets"),
    ])
}

/// Record the opacity reset of the first `len` Gaussians (logits and the
/// opacity group's Adam moments, in place): one dispatch.
pub fn record_reset_opacity(
    batch: &mut Batch<'_>,
    logits: &TrackedBuffer,
    m: &TrackedBuffer,
    v: &TrackedBuffer,
    len: u32,
    reset_logit: f32,
) -> Result<()> {
    if !reset_logit.is_finite() {
        return Err(Error::InvalidArgument(format!(
            "opacity reset to logit {reset_logit}: must be finite"
        )));
    }
    for (what, b) in [("logits", logits), ("m", m), ("v", v)] {
        if b.size() < 4 * len as u64 {
            return Err(Error::InvalidArgument(format!(
                "opacity reset: {what} buffer of {} bytes for {len} Gaussians",
                b.size()
            )));
        }
    }
    if len == 0 {
        return Ok(());
    }
    let ctx = batch.ctx();
    let rules = Rules {
        grad_threshold: 0.0,
        clone_max_log_scale: 0.0,
        prune_logit: 0.0,
        world_max_log_scale: 0.0,
        screen_max: 0.0,
        split_n: 1,
        split_log_shrink: 0.0,
        seed: 0,
    };
    batch.dispatch(
        &*ctx.kernel(SHADER, SOURCE, "reset_opacity")?,
        &rules.params(len as u64, 1, 0, reset_logit),
        &[
            logits.as_entire_binding(),
            m.as_entire_binding(),
            v.as_entire_binding(),
        ],
        grid(ctx, (len as u64).div_ceil(WG))?,
    )
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/splat_densify.toml`).
#[cfg(feature = "conformance")]
pub mod cases {
    use std::sync::Arc;

    use super::*;
    use crate::kernels::conformance::{random_words, CaseReport, CaseSpec};
    use crate::splat::densify::{self, DensifyParams, DensifyStats, DeviceDensifyStats};

    /// The scene extent of every case: clones up to scale 0.1, the world
    /// prune above 1.0 (log scales -2.30 and 0).
    pub const EXTENT: f32 = 10.0;
    /// Past the first opacity reset: every prune is on.
    pub const ITERATION: u32 = 3100;

    fn unit(w: u32) -> f32 {
        (w >> 8) as f32 / (1u32 << 24) as f32
    }

    /// Parameters, moments and statistics of `n` Gaussians. `random`: log
    /// scales in [-4, 0.5], logits in [-7, 5], about half dense, radii up
    /// to 40 px; `split_heavy`: every Gaussian dense, large and opaque (so
    /// every one splits and the output doubles); `extremes`: logits and log
    /// scales at ±30 or ±1e30, zero quaternions, never-visible Gaussians,
    /// gradient sums of 0 and 1e30, radii of 1e30.
    pub fn state(
        data: &str,
        n: usize,
        seed: u64,
    ) -> Result<(Gaussians, Gaussians, Gaussians, DensifyStats, f64)> {
        let w = random_words(16 * n as u64, seed);
        let r = |i: usize, k: usize| unit(w[16 * i + k]);
        let mut g = Gaussians::default();
        let mut stats = DensifyStats::zeros(n);
        let mut extreme = 0usize;
        for i in 0..n {
            let (mut ls, mut logit, mut dense) = match data {
                "split_heavy" => (-2.0 + 1.5 * r(i, 0), 3.0 + r(i, 1), true),
                "random" | "extremes" => {
                    (-4.0 + 4.5 * r(i, 0), -7.0 + 12.0 * r(i, 1), r(i, 2) < 0.5)
                }
                other => {
                    return Err(Error::InvalidArgument(format!(
                        "unknown densify data '{other}'"
                    )))
                }
            };
            let mut q = [1.0 + r(i, 3), r(i, 4) - 0.5, r(i, 5) - 0.5, r(i, 6) - 0.5];
            let count = (1 + w[16 * i + 7] % 20) as f32;
            let mut stat = [
                count
                    * if dense {
                        2e-4 + 1e-3 * r(i, 8)
                    } else {
                        1.9e-4 * r(i, 8)
                    },
                count,
                40.0 * r(i, 9),
            ];
            if data == "extremes" && w[16 * i + 10].is_multiple_of(2) {
                extreme += 1;
                match w[16 * i + 11] % 7 {
                    0 => ls = if r(i, 12) < 0.5 { -1e30 } else { -30.0 },
                    1 => ls = 30.0,
                    2 => logit = if r(i, 12) < 0.5 { -1e30 } else { 1e30 },
                    3 => q = [0.0; 4],
                    4 => stat = [0.0, 0.0, 0.0],
                    5 => {
                        stat = [1e30, 1.0, 1e30];
                        dense = true;
                    }
                    _ => logit = if r(i, 12) < 0.5 { -30.0 } else { 30.0 },
                }
            }
            let _ = dense;
            stats.stats[i] = stat;
            g.means.push([
                r(i, 13) * 4.0 - 2.0,
                r(i, 14) * 4.0 - 2.0,
                r(i, 15) * 4.0 - 2.0,
            ]);
            g.log_scales.push([ls, ls - 0.5 * r(i, 2), ls - r(i, 3)]);
            g.quats.push(q);
            g.opacity_logits.push(logit);
            g.sh_dc.push([r(i, 4), r(i, 5), r(i, 6)]);
            g.sh_rest
                .extend((0..SH_REST).map(|k| (k as f32 + r(i, 7)) * 1e-2));
        }
        let moment = |scale: f32| -> Gaussians {
            let mut m = g.zeros_like();
            for (k, x) in bytemuck::cast_slice_mut::<[f32; 3], f32>(&mut m.means)
                .iter_mut()
                .enumerate()
            {
                *x = scale * (1.0 + k as f32);
            }
            m.log_scales = g
                .log_scales
                .iter()
                .map(|s| s.map(|x| scale * x.abs().min(1e6)))
                .collect();
            m.quats = g
                .quats
                .iter()
                .map(|q| q.map(|x| scale * (x + 2.0)))
                .collect();
            m.opacity_logits = (0..n).map(|i| scale * (i as f32 + 0.5)).collect();
            m.sh_dc = g
                .sh_dc
                .iter()
                .map(|c| c.map(|x| scale * (x + 1.0)))
                .collect();
            m.sh_rest = g.sh_rest.iter().map(|x| scale * (x + 3.0)).collect();
            m
        };
        let (m, v) = (moment(1e-3), moment(1e-6));
        Ok((g, m, v, stats, extreme as f64 / n.max(1) as f64))
    }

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

    /// The first difference between two sets (bit for bit; the means of
    /// children within `1e-5 (|μ| + 6 max scale)`, f32 exp, log and cos
    /// on the device), or None.
    pub fn first_difference(
        what: &str,
        got: &Gaussians,
        want: &Gaussians,
        means_tolerance: Option<&[f32]>,
    ) -> Option<String> {
        if got.len() != want.len() {
            return Some(format!(
                "{what}: {} Gaussians for {}",
                got.len(),
                want.len()
            ));
        }
        for (k, (a, b)) in flat(got).iter().zip(flat(want)).enumerate() {
            for j in 0..b.len() {
                let same = a[j].to_bits() == b[j].to_bits();
                let close = match (k, means_tolerance) {
                    (0, Some(tol)) => (a[j] as f64 - b[j] as f64).abs() <= tol[j / 3] as f64,
                    _ => false,
                };
                if !same && !close {
                    return Some(format!(
                        "{what} {} float {j} (Gaussian {}): gpu {} vs reference {}",
                        GROUP_NAMES[k],
                        j / GROUP_FLOATS[k],
                        a[j],
                        b[j]
                    ));
                }
            }
        }
        None
    }

    /// Tolerance of each output mean: 0 where nothing is sampled.
    pub fn means_tolerance(out: &Gaussians, kept_and_clones: usize) -> Vec<f32> {
        (0..out.len())
            .map(|d| {
                if d < kept_and_clones {
                    return 0.0;
                }
                let s = out.log_scales[d].iter().fold(f32::MIN, |a, &b| a.max(b)) as f64;
                let mu = out.means[d]
                    .iter()
                    .fold(0.0f64, |a, &b| a.max(b.abs() as f64));
                (1e-5 * (mu + 6.0 * (s + 0.5).exp()) + 1e-30) as f32
            })
            .collect()
    }

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&[])?;
        let n = case.n as usize;
        let (g, m, v, stats, extreme_share) = state(&case.data, n, case.seed)?;
        let params = DensifyParams {
            seed: case.seed,
            ..Default::default()
        };
        let (mut dg, mut dm, mut dv) = (
            DeviceGaussians::upload(ctx, "densify params", &g)?,
            DeviceGaussians::upload(ctx, "densify m", &m)?,
            DeviceGaussians::upload(ctx, "densify v", &v)?,
        );
        let mut ds = DeviceDensifyStats::upload(ctx, &stats)?;
        let got_report = densify::densify_device(
            ctx, &params, &mut dg, &mut dm, &mut dv, &mut ds, ITERATION, EXTENT,
        )?;
        let mut batch = ctx.batch("densify conformance readback");
        let (rg, rm, rv) = (
            dg.read(&mut batch),
            dm.read(&mut batch),
            dv.read(&mut batch),
        );
        let rs = ds.read(&mut batch);
        let back = batch.finish()?;
        let (got_g, got_m, got_v) = (rg.decode(&back), rm.decode(&back), rv.decode(&back));
        let got_stats = ds.decode(&back, rs);
        let (mut wg, mut wm, mut wv, mut ws) = (g, m, v, stats);
        let want_report = densify::densify_reference(
            &params, &mut wg, &mut wm, &mut wv, &mut ws, ITERATION, EXTENT,
        )?;
        let mut report = CaseReport {
            elements: n as u64,
            // Every float of the parameters and both moments.
            compared: 3 * wg.len() as u64 * (crate::splat::device::BYTES_PER_GAUSSIAN / 4),
            extreme_share,
            ..Default::default()
        };
        let kept_and_clones = wg.len() - params.split_n as usize * want_report.split;
        let tol = means_tolerance(&wg, kept_and_clones);
        let quiet = want_report.cloned == 0 || want_report.split == 0 || want_report.pruned == 0;
        report.mismatch = if case.data == "random" && n > 1000 && quiet {
            Some(format!(
                "the case must clone, split and prune: {want_report:?}"
            ))
        } else if got_report != want_report {
            Some(format!(
                "report: gpu {got_report:?} vs reference {want_report:?}"
            ))
        } else if got_stats != ws {
            Some("the statistics were not reset to zeros".into())
        } else {
            first_difference("params", &got_g, &wg, Some(&tol))
                .or_else(|| first_difference("m", &got_m, &wm, None))
                .or_else(|| first_difference("v", &got_v, &wv, None))
        };
        if report.mismatch.is_some() {
            return Ok(report);
        }
        // The opacity reset of the result, in place.
        let mut batch = ctx.batch("densify conformance reset");
        densify::record_reset_opacity(&mut batch, &params, &dg, &dm, &dv)?;
        let (rg, rm, rv) = (
            dg.read(&mut batch),
            dm.read(&mut batch),
            dv.read(&mut batch),
        );
        let back = batch.finish()?;
        densify::reset_opacity_reference(&params, &mut wg, &mut wm, &mut wv)?;
        report.mismatch = first_difference("reset params", &rg.decode(&back), &wg, Some(&tol))
            .or_else(|| first_difference("reset m", &rm.decode(&back), &wm, None))
            .or_else(|| first_difference("reset v", &rv.decode(&back), &wv, None));
        Ok(report)
    }
}
