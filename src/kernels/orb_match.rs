//! Brute-force Hamming matching of ORB descriptors with Lowe's ratio test
//! and a mutual (cross) check. Host wrapper (`shaders/orb_match.wgsl`) and
//! CPU reference side by side.

use super::wgsl::orb_match::{Params, SOURCE};
use crate::error::Result;
use crate::gpu::{fold_workgroups, Compute, GpuContext};
use crate::kernels::orb_describe::{hamming, Descriptor};

pub const SHADER: &str = super::wgsl::orb_match::NAME;
const WG: u64 = 64;
pub const NONE: u32 = u32::MAX;

/// Nearest train index, its distance and the second-nearest distance (257 = none).
pub type Nearest = (u32, u32, u32);

/// Parallel over queries (each query's answer is independent, so the
/// result does not depend on the split).
pub fn nearest_reference(query: &[Descriptor], train: &[Descriptor]) -> Vec<Nearest> {
    use rayon::prelude::*;
    query
        .par_iter()
        .map(|q| {
            let (mut bi, mut bd, mut sd) = (NONE, 257u32, 257u32);
            for (t, d) in train.iter().enumerate() {
                let d = hamming(q, d);
                if d < bd {
                    sd = bd;
                    bd = d;
                    bi = t as u32;
                } else if d < sd {
                    sd = d;
                }
            }
            (bi, bd, sd)
        })
        .collect()
}

pub fn nearest(
    compute: &Compute,
    query: &[Descriptor],
    train: &[Descriptor],
) -> Result<Vec<Nearest>> {
    match compute {
        Compute::Cpu => Ok(nearest_reference(query, train)),
        Compute::Gpu(ctx) => nearest_gpu(ctx, query, train),
    }
}

pub fn nearest_gpu(
    ctx: &GpuContext,
    query: &[Descriptor],
    train: &[Descriptor],
) -> Result<Vec<Nearest>> {
    Ok(nearest_pairs_gpu(ctx, &[query, train], &[(0, 1)])?.remove(0))
}

/// Nearest neighbours for many (query set, train set) pairs of `sets`: on
/// the GPU every set goes up once and every pair runs in one batch with one
/// wait, so scoring a keyframe against all others costs one round trip.
pub fn nearest_pairs(
    compute: &Compute,
    sets: &[&[Descriptor]],
    pairs: &[(usize, usize)],
) -> Result<Vec<Vec<Nearest>>> {
    check_pairs(sets.len(), pairs)?;
    match compute {
        Compute::Cpu => Ok(pairs
            .iter()
            .map(|&(q, t)| nearest_reference(sets[q], sets[t]))
            .collect()),
        Compute::Gpu(ctx) => nearest_pairs_gpu(ctx, sets, pairs),
    }
}

fn check_pairs(sets: usize, pairs: &[(usize, usize)]) -> Result<()> {
    if let Some(&(q, t)) = pairs.iter().find(|&&(q, t)| q >= sets || t >= sets) {
        return Err(crate::Error::InvalidArgument(format!(
            "descriptor pair ({q}, {t}) names a set past the {sets} given"
        )));
    }
    Ok(())
}

pub fn nearest_pairs_gpu(
    ctx: &GpuContext,
    sets: &[&[Descriptor]],
    pairs: &[(usize, usize)],
) -> Result<Vec<Vec<Nearest>>> {
    check_pairs(sets.len(), pairs)?;
    let kernel = ctx.kernel(SHADER, SOURCE, "match_nearest")?;
    // Upload each set that a pair uses, once.
    let mut uploaded: Vec<Option<crate::gpu::TrackedBuffer>> =
        (0..sets.len()).map(|_| None).collect();
    for &(q, t) in pairs {
        for s in [q, t] {
            if uploaded[s].is_none() && !sets[s].is_empty() {
                ctx.check_binding("a descriptor set", sets[s].len() as u64 * 32)?;
                uploaded[s] = Some(ctx.upload_words("match descriptors", &sets[s].concat())?);
            }
        }
    }
    let mut batch = ctx.batch("orb_match");
    let mut reads = Vec::with_capacity(pairs.len());
    let mut keep = Vec::new();
    for &(q, t) in pairs {
        let (n, m) = (sets[q].len() as u64, sets[t].len() as u64);
        if n == 0 {
            reads.push(None);
            continue;
        }
        let out = batch.scratch("match best", n * 16)?;
        // An empty train set still binds something; the kernel reads none of it.
        let train = uploaded[t]
            .as_ref()
            .unwrap_or(uploaded[q].as_ref().expect("query uploaded"));
        batch.dispatch(
            &kernel,
            &Params {
                queries: n as u32,
                train: m as u32,
                _pad0: 0,
                _pad1: 0,
            },
            &[
                uploaded[q]
                    .as_ref()
                    .expect("query uploaded")
                    .as_entire_binding(),
                train.as_entire_binding(),
                out.as_entire_binding(),
            ],
            fold_workgroups(
                n.div_ceil(WG),
                ctx.limits().max_compute_workgroups_per_dimension,
            )?,
        )?;
        reads.push(Some(batch.read_words(&out, 0, n * 4)));
        keep.push(out);
    }
    let back = batch.finish()?;
    Ok(reads
        .into_iter()
        .map(|r| match r {
            None => Vec::new(),
            Some(slot) => back
                .words(slot)
                .chunks(4)
                .map(|c| (c[0], c[1], c[2]))
                .collect(),
        })
        .collect())
}

/// Matches (query index, train index, distance) that pass the ratio test
/// (best < ratio * second) and are each other's nearest neighbour.
pub fn match_descriptors(
    compute: &Compute,
    a: &[Descriptor],
    b: &[Descriptor],
    ratio: f32,
) -> Result<Vec<(u32, u32, u32)>> {
    Ok(match_pairs(compute, &[a, b], &[(0, 1)], ratio)?.remove(0))
}

/// [`match_descriptors`] for many pairs of `sets` at once (both directions
/// of every pair in one batch on the GPU).
pub fn match_pairs(
    compute: &Compute,
    sets: &[&[Descriptor]],
    pairs: &[(usize, usize)],
    ratio: f32,
) -> Result<Vec<Vec<(u32, u32, u32)>>> {
    let both: Vec<(usize, usize)> = pairs.iter().flat_map(|&(a, b)| [(a, b), (b, a)]).collect();
    let nearest = nearest_pairs(compute, sets, &both)?;
    Ok(nearest
        .chunks(2)
        .map(|c| mutual_ratio(&c[0], &c[1], ratio))
        .collect())
}

fn mutual_ratio(ab: &[Nearest], ba: &[Nearest], ratio: f32) -> Vec<(u32, u32, u32)> {
    ab.iter()
        .enumerate()
        .filter(|(i, &(j, d, s))| {
            j != NONE && (d as f32) < ratio * s as f32 && ba[j as usize].0 == *i as u32
        })
        .map(|(i, &(j, d, _))| (i as u32, j, d))
        .collect()
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/orb_match.toml`), built only
/// with the `conformance` feature, which the tests and benches turn on: the
/// release binary carries no test harness.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::kernels::conformance::{extreme_words, random_words, CaseReport, CaseSpec};

    pub(crate) fn conformance_case(ctx: &GpuContext, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["train"])?;
        let m = case.u32_or("train", 100)? as u64;
        let descs = |n: u64, seed: u64| -> Vec<Descriptor> {
            let w = random_words(n * 8, seed);
            let extreme = matches!(case.data.as_str(), "extremes" | "max");
            w.chunks(8)
                .enumerate()
                .map(|(i, c)| {
                    std::array::from_fn(|k| {
                        if extreme {
                            if i % 2 == 0 {
                                0
                            } else {
                                u32::MAX
                            }
                        } else {
                            c[k]
                        }
                    })
                })
                .collect()
        };
        let train = descs(m, case.seed ^ 0x7A);
        // Queries: noisy copies of train descriptors (so matches exist) and random ones.
        let mut query = descs(case.n, case.seed);
        for (i, q) in query.iter_mut().enumerate().filter(|(i, _)| i % 2 == 0) {
            if !train.is_empty() {
                *q = train[i % train.len()];
                q[0] ^= 1 << (i % 32);
            }
        }
        let got = nearest_gpu(ctx, &query, &train)?;
        let want = nearest_reference(&query, &train);
        let mismatch = got
            .iter()
            .zip(&want)
            .position(|(a, b)| a != b)
            .map(|i| format!("query {i}: gpu {:?} vs reference {:?}", got[i], want[i]));
        // Extremes: all-zero and all-one descriptor words (distances 0 and 256).
        let words: Vec<u32> = query.iter().chain(&train).flatten().copied().collect();
        Ok(CaseReport {
            elements: case.n,
            compared: want.len() as u64,
            mismatch,
            extreme_share: extreme_words(&words),
            ..Default::default()
        })
    }
}
