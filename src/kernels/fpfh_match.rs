//! Correspondences from FPFH descriptors: each source descriptor's nearest
//! target descriptor by L2 distance in 33-D, optionally kept only when the
//! match is mutual (the source is also its target's nearest source), as
//! Open3D's feature-matching RANSAC builds its correspondences. Host
//! wrapper of `shaders/fpfh_match.wgsl` and its CPU reference side by side.
//!
//! Ties go to the lower index. All-zero descriptors (the points
//! [`super::fpfh::compute_features`] could not describe) neither match nor
//! are matched, so the caller can pass a whole cloud's descriptors and
//! index the result by point. Subnormal values count as zero on both paths
//! (GPUs may flush them).
//!
//! Brute force: `source × target × 33` multiply-adds, which suits the tens
//! of thousands of descriptors of voxel-downsampled scans: 20 k × 20 k is
//! 13 G multiply-adds, 26 GFLOP, a few milliseconds at a discrete GPU's
//! tens of TFLOP/s (`benches/fpfh.rs` measures both paths). On the GPU 8
//! invocations share a source and split the targets, 8,192 targets a
//! dispatch; with `mutual` both directions and the filter run in one batch
//! and only the kept matches come back, one word per source, one wait.

use super::wgsl::fpfh_match::{Params, SOURCE};
use std::sync::Arc;

use super::fpfh::DIM;
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Compute, GpuContext, TrackedBuffer};

pub const SHADER: &str = super::wgsl::fpfh_match::NAME;
/// Sources per workgroup of `nearest`.
const SOURCES_PER_GROUP: u64 = 8;
/// Targets per `nearest` dispatch: 1,024 per invocation, 34 loop iterations
/// each, inside llvmpipe's limit of 65,535 loop iterations per invocation
/// (past it the loops end silently), and a short dispatch on any device.
const TARGET_CHUNK: u64 = 8192;
const WG: u64 = 64;
pub const NONE: u32 = u32::MAX;
/// Largest descriptor magnitude accepted: 33 squared differences of twice
/// this stay far inside f32.
pub const MAX_ABS: f32 = 1e15;

/// Each source's nearest target: (index, squared distance), or (NONE, ∞)
/// for an all-zero source or when no target is non-zero.
pub type Nearest = (u32, f32);

fn clean(set: &[[f32; DIM]], what: &str) -> Result<Vec<[f32; DIM]>> {
    set.iter()
        .enumerate()
        .map(|(i, d)| {
            if let Some(x) = d.iter().find(|x| !x.is_finite() || x.abs() > MAX_ABS) {
                return Err(Error::InvalidArgument(format!(
                    "{what} descriptor {i} holds {x}: descriptors must be finite and within ±{MAX_ABS}"
                )));
            }
            Ok(d.map(|x| if x.abs() < f32::MIN_POSITIVE { 0.0 } else { x }))
        })
        .collect()
}

fn is_zero(d: &[f32; DIM]) -> bool {
    d.iter().all(|&x| x == 0.0)
}

/// CPU reference: f64 sums, ties to the lower index. Inputs as [`clean`] leaves them.
pub fn nearest_reference(source: &[[f32; DIM]], target: &[[f32; DIM]]) -> Vec<Nearest> {
    use rayon::prelude::*;
    source
        .par_iter()
        .map(|s| {
            if is_zero(s) {
                return (NONE, f32::INFINITY);
            }
            let mut best = (NONE, f64::INFINITY);
            for (j, t) in target.iter().enumerate() {
                if is_zero(t) {
                    continue;
                }
                let d2 = distance2(s, t);
                if d2 < best.1 {
                    best = (j as u32, d2);
                }
            }
            (best.0, best.1 as f32)
        })
        .collect()
}

/// Squared L2 distance in f64.
pub fn distance2(a: &[f32; DIM], b: &[f32; DIM]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| {
            let d = x as f64 - y as f64;
            d * d
        })
        .sum()
}

/// Source i's match j, kept when `mutual` is off or i is j's nearest source.
pub fn mutual_filter(forward: &[Nearest], backward: &[Nearest], mutual: bool) -> Vec<u32> {
    forward
        .iter()
        .enumerate()
        .map(|(i, &(j, _))| {
            if j == NONE || (mutual && backward[j as usize].0 != i as u32) {
                NONE
            } else {
                j
            }
        })
        .collect()
}

fn pairs_of(kept: &[u32]) -> Vec<(u32, u32)> {
    kept.iter()
        .enumerate()
        .filter(|(_, &j)| j != NONE)
        .map(|(i, &j)| (i as u32, j))
        .collect()
}

/// CPU reference of [`match_features`].
pub fn match_reference(
    source: &[[f32; DIM]],
    target: &[[f32; DIM]],
    mutual: bool,
) -> Result<Vec<(u32, u32)>> {
    let (source, target) = (clean(source, "source")?, clean(target, "target")?);
    let forward = nearest_reference(&source, &target);
    let backward = if mutual {
        nearest_reference(&target, &source)
    } else {
        Vec::new()
    };
    Ok(pairs_of(&mutual_filter(&forward, &backward, mutual)))
}

/// Each source descriptor's nearest target descriptor (see [`Nearest`]).
pub fn nearest(
    compute: &Compute,
    source: &[[f32; DIM]],
    target: &[[f32; DIM]],
) -> Result<Vec<Nearest>> {
    let (source, target) = (clean(source, "source")?, clean(target, "target")?);
    match compute {
        Compute::Cpu => Ok(nearest_reference(&source, &target)),
        Compute::Gpu(ctx) => Ok(run_gpu(ctx, &source, &target, Mode::Nearest)?.0),
    }
}

/// Correspondences (source index, target index), ascending by source: each
/// source's nearest target, and with `mutual` only those where the source
/// is also the target's nearest source.
pub fn match_features(
    compute: &Compute,
    source: &[[f32; DIM]],
    target: &[[f32; DIM]],
    mutual: bool,
) -> Result<Vec<(u32, u32)>> {
    match compute {
        Compute::Cpu => match_reference(source, target, mutual),
        Compute::Gpu(ctx) => {
            let (source, target) = (clean(source, "source")?, clean(target, "target")?);
            let mode = if mutual { Mode::Mutual } else { Mode::Forward };
            Ok(pairs_of(&run_gpu(ctx, &source, &target, mode)?.1))
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Mode {
    /// Read back the nearest targets with their distances.
    Nearest,
    /// Read back the match indices only.
    Forward,
    /// Both directions and the filter; read back the kept indices.
    Mutual,
    /// Both directions and the filter; read back everything (conformance).
    All,
}

/// (forward nearest, kept indices, backward nearest), each filled as `mode` asks.
pub(crate) type GpuMatches = (Vec<Nearest>, Vec<u32>, Vec<Nearest>);

fn upload(ctx: &GpuContext, label: &str, set: &[[f32; DIM]]) -> Result<TrackedBuffer> {
    let bytes = set.len() as u64 * DIM as u64 * 4;
    ctx.check_binding(&format!("{} {label} descriptors", set.len()), bytes)?;
    let buf = ctx.storage_buffer(label, bytes.max(4))?;
    ctx.write_bytes(&buf, 0, bytemuck::cast_slice(set));
    Ok(buf)
}

fn decode(words: &[u32]) -> Vec<Nearest> {
    words
        .chunks_exact(2)
        .map(|c| {
            let d = f32::from_bits(c[1]);
            (c[0], if c[0] == NONE { f32::INFINITY } else { d })
        })
        .collect()
}

pub(crate) fn run_gpu(
    ctx: &Arc<GpuContext>,
    source: &[[f32; DIM]],
    target: &[[f32; DIM]],
    mode: Mode,
) -> Result<GpuMatches> {
    let (n, m) = (source.len() as u64, target.len() as u64);
    let both = matches!(mode, Mode::Mutual | Mode::All);
    if n == 0 {
        return Ok(Default::default());
    }
    if m == 0 {
        // Nothing to match against: no device work.
        let none = vec![(NONE, f32::INFINITY); n as usize];
        return Ok((none, vec![NONE; n as usize], Vec::new()));
    }
    let src = upload(ctx, "match source", source)?;
    let tgt = upload(ctx, "match target", target)?;
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    let nearest = ctx.kernel(SHADER, SOURCE, "nearest")?;
    let mut batch = ctx.batch("fpfh_match");
    let search = |batch: &mut crate::gpu::Batch<'_>,
                  a: &TrackedBuffer,
                  na: u64,
                  b: &TrackedBuffer,
                  nb: u64|
     -> Result<TrackedBuffer> {
        let out = batch.scratch("match nearest", na * 8)?;
        let groups = fold_workgroups(na.div_ceil(SOURCES_PER_GROUP), max_dim)?;
        // Chunks of the targets, each kept against the ones before.
        for first in (0..nb).step_by(TARGET_CHUNK as usize) {
            batch.dispatch(
                &nearest,
                &Params {
                    sources: na as u32,
                    targets: nb as u32,
                    first: first as u32,
                    end: (first + TARGET_CHUNK).min(nb) as u32,
                },
                &[
                    a.as_entire_binding(),
                    b.as_entire_binding(),
                    out.as_entire_binding(),
                ],
                groups,
            )?;
        }
        Ok(out)
    };
    let forward = search(&mut batch, &src, n, &tgt, m)?;
    let mut reads = (None, None, None);
    let mut keep = Vec::new();
    if both {
        let backward = search(&mut batch, &tgt, m, &src, n)?;
        let kept = batch.scratch("match kept", n * 4)?;
        batch.dispatch(
            &*ctx.kernel(SHADER, SOURCE, "mutual")?,
            &Params {
                sources: n as u32,
                targets: m as u32,
                first: 0,
                end: m as u32,
            },
            &[
                forward.as_entire_binding(),
                backward.as_entire_binding(),
                kept.as_entire_binding(),
            ],
            fold_workgroups(n.div_ceil(WG), max_dim)?,
        )?;
        reads.1 = Some(batch.read_words(&kept, 0, n));
        if mode == Mode::All {
            reads.0 = Some(batch.read_words(&forward, 0, 2 * n));
            reads.2 = Some(batch.read_words(&backward, 0, 2 * m));
        }
        keep.push(backward);
        keep.push(kept);
    } else {
        reads.0 = Some(batch.read_words(&forward, 0, 2 * n));
    }
    let back = batch.finish()?;
    drop(keep);
    let forward_near = reads.0.map(|s| decode(&back.words(s))).unwrap_or_default();
    let kept = match reads.1 {
        Some(s) => back.words(s),
        None => forward_near.iter().map(|&(j, _)| j).collect(),
    };
    let backward_near = reads.2.map(|s| decode(&back.words(s))).unwrap_or_default();
    Ok((forward_near, kept, backward_near))
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/fpfh_match.toml`), built
/// only with the `conformance` feature, which the tests and benches turn on:
/// the release binary carries no test harness.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec};

    fn unit(w: u32) -> f32 {
        (w >> 8) as f32 / (1u32 << 24) as f32
    }

    /// FPFH-like descriptors: three blocks of 11 non-negative bins, each
    /// summing to 200 (`random`); or `extremes`: a mix of all-zero rows,
    /// exact duplicates (ties), rows at ±1e15 and rows of 1e-20-sized values
    /// (squared differences below f32's normal range), besides FPFH-like ones.
    pub fn descriptors(data: &str, n: u64, seed: u64) -> Result<Vec<[f32; DIM]>> {
        let w = random_words(n * DIM as u64, seed);
        let fpfh_like = |i: usize| -> [f32; DIM] {
            let mut d = [0.0f32; DIM];
            for block in 0..3 {
                let raw: Vec<f32> = (0..11)
                    .map(|b| unit(w[i * DIM + block * 11 + b]).powi(3))
                    .collect();
                let s: f32 = raw.iter().sum::<f32>().max(1e-6);
                for b in 0..11 {
                    d[block * 11 + b] = raw[b] * 200.0 / s;
                }
            }
            d
        };
        Ok(match data {
            "random" => (0..n as usize).map(fpfh_like).collect(),
            "extremes" => {
                let mut out: Vec<[f32; DIM]> = Vec::with_capacity(n as usize);
                for i in 0..n as usize {
                    let d = match i % 5 {
                        0 => [0.0; DIM],
                        1 if i > 1 => out[i - 1 - (w[i * DIM] as usize % (i - 1))],
                        2 => fpfh_like(i).map(|x| if x > 10.0 { MAX_ABS } else { -MAX_ABS }),
                        3 => fpfh_like(i).map(|x| x * 1e-22),
                        _ => fpfh_like(i),
                    };
                    out.push(d);
                }
                out
            }
            other => {
                return Err(Error::InvalidArgument(format!(
                    "unknown descriptor data '{other}'"
                )))
            }
        })
    }

    /// The device's nearest target must be the reference's, or one at the
    /// same distance within f32 rounding (a tie).
    fn check_nearest(
        got: &[Nearest],
        want: &[Nearest],
        source: &[[f32; DIM]],
        target: &[[f32; DIM]],
        what: &str,
    ) -> Option<String> {
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            if g.0 == w.0 {
                let d = w.1 as f64;
                if w.0 != NONE && (g.1 as f64 - d).abs() > 1e-5 * d + 1e-30 {
                    return Some(format!("{what} {i}: distance {} vs reference {}", g.1, w.1));
                }
                continue;
            }
            if g.0 == NONE || w.0 == NONE {
                return Some(format!("{what} {i}: gpu {g:?}, reference {w:?}"));
            }
            let dg = distance2(&source[i], &target[g.0 as usize]);
            let dw = distance2(&source[i], &target[w.0 as usize]);
            if (dg - dw).abs() > 1e-5 * dw + 1e-30 {
                return Some(format!(
                    "{what} {i}: gpu picks {} at {dg}, reference {} at {dw}",
                    g.0, w.0
                ));
            }
        }
        if got.len() != want.len() {
            return Some(format!(
                "{what}: {} results for {} descriptors",
                got.len(),
                want.len()
            ));
        }
        None
    }

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["targets"])?;
        let m = case.u32_or("targets", 500)? as u64;
        let target = descriptors(&case.data, m, case.seed ^ 0x7A)?;
        // Sources: half are noisy copies of targets (so matches and mutual
        // pairs exist), half are drawn like the targets.
        let mut source = descriptors(&case.data, case.n, case.seed)?;
        let jitter = random_words(case.n, case.seed ^ 0x3C);
        for (i, s) in source.iter_mut().enumerate().filter(|(i, _)| i % 2 == 0) {
            if !target.is_empty() {
                *s = target[(jitter[i] as u64 % m) as usize];
                s[i % DIM] *= 0.99;
            }
        }
        let (source, target) = (clean(&source, "source")?, clean(&target, "target")?);
        let (forward, kept, backward) = run_gpu(ctx, &source, &target, Mode::All)?;
        let mut report = CaseReport {
            elements: case.n,
            compared: case.n + m,
            // Extremes: all-zero rows, rows at the magnitude limit, and rows
            // whose squared differences fall below f32's normal range.
            extreme_share: share_of(&[source.as_slice(), target.as_slice()].concat(), |d| {
                d.iter().all(|&x| x == 0.0)
                    || d.iter()
                        .any(|&x| x.abs() >= MAX_ABS || (x != 0.0 && x.abs() < 1e-18))
            }),
            ..Default::default()
        };
        let want_forward = nearest_reference(&source, &target);
        let want_backward = nearest_reference(&target, &source);
        report.mismatch = check_nearest(&forward, &want_forward, &source, &target, "source")
            .or_else(|| {
                if m == 0 || case.n == 0 {
                    None
                } else {
                    check_nearest(&backward, &want_backward, &target, &source, "target")
                }
            })
            .or_else(|| {
                // The filter is exact given the nearest arrays.
                let want = if m == 0 {
                    vec![NONE; case.n as usize]
                } else {
                    mutual_filter(&forward, &backward, true)
                };
                (kept != want).then(|| "the mutual filter differs from its reference".to_string())
            });
        if report.mismatch.is_none() {
            // The public calls (their own batches) give the same pairs.
            let gpu = Compute::Gpu(ctx.clone());
            let mutual = match_features(&gpu, &source, &target, true)?;
            let one_way = match_features(&gpu, &source, &target, false)?;
            let want_one_way = pairs_of(&forward.iter().map(|f| f.0).collect::<Vec<_>>());
            if mutual != pairs_of(&kept) || one_way != want_one_way {
                report.mismatch = Some(format!(
                    "match_features: {} mutual / {} one-way pairs, the batch above {} / {}",
                    mutual.len(),
                    one_way.len(),
                    pairs_of(&kept).len(),
                    want_one_way.len()
                ));
            }
        }
        Ok(report)
    }
}
