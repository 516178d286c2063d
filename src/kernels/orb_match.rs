//! Brute-force Hamming matching of ORB descriptors with Lowe's ratio test
//! and a mutual (cross) check. Host wrapper (`shaders/orb_match.wgsl`) and
//! CPU reference side by side.

use crate::error::Result;
use crate::gpu::Binding as B;
use crate::gpu::{fold_workgroups, Compute, GpuContext};
use crate::kernels::orb_describe::{hamming, Descriptor};

pub const SHADER: &str = "orb_match";
const SOURCE: &str = include_str!("../../shaders/orb_match.wgsl");
const WG: u64 = 64;
pub const NONE: u32 = u32::MAX;

/// Nearest train index, its distance and the second-nearest distance (257 = none).
pub type Nearest = (u32, u32, u32);

#[derive(encase::ShaderType)]
struct Params {
    queries: u32,
    train: u32,
    _pad0: u32,
    _pad1: u32,
}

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
    let (n, m) = (query.len() as u64, train.len() as u64);
    if n == 0 {
        return Ok(Vec::new());
    }
    ctx.check_binding("query descriptors", n * 32)?;
    ctx.check_binding("train descriptors", m * 32)?;
    let kernel = ctx.kernel(
        SHADER,
        SOURCE,
        "match_nearest",
        &[
            (0, B::Uniform),
            (1, B::StorageRead),
            (2, B::StorageRead),
            (3, B::StorageReadWrite),
        ],
    )?;
    let q = ctx.upload_words("match queries", &query.concat())?;
    let t = ctx.upload_words("match train", &train.concat())?;
    let out = ctx.storage_buffer("match best", n * 16)?;
    let mut batch = ctx.batch("orb_match");
    batch.dispatch(
        &kernel,
        &Params {
            queries: n as u32,
            train: m as u32,
            _pad0: 0,
            _pad1: 0,
        },
        &[
            q.as_entire_binding(),
            t.as_entire_binding(),
            out.as_entire_binding(),
        ],
        fold_workgroups(
            n.div_ceil(WG),
            ctx.limits().max_compute_workgroups_per_dimension,
        )?,
    )?;
    let slot = batch.read_words(&out, 0, n * 4);
    Ok(batch
        .finish()?
        .words(slot)
        .chunks(4)
        .map(|c| (c[0], c[1], c[2]))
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
    let ab = nearest(compute, a, b)?;
    let ba = nearest(compute, b, a)?;
    Ok(ab
        .iter()
        .enumerate()
        .filter(|(i, &(j, d, s))| {
            j != NONE && (d as f32) < ratio * s as f32 && ba[j as usize].0 == *i as u32
        })
        .map(|(i, &(j, d, _))| (i as u32, j, d))
        .collect())
}

// ---------- conformance ----------

use crate::kernels::conformance::{random_words, CaseReport, CaseSpec};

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
    Ok(CaseReport {
        elements: case.n,
        compared: want.len() as u64,
        segments: 1,
        mismatch,
        ..Default::default()
    })
}
