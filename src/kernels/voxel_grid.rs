//! Voxel hash grid for neighbour search: host wrapper
//! (`shaders/voxel_grid.wgsl`) and its CPU reference, a k-d tree
//! (`geometry::kdtree`), a different method so that the two check each other.
//!
//! Queries return the k nearest points within a radius (at most the voxel
//! size, so the 27 cells around a query hold every candidate) ordered by
//! (squared distance, point index), and the number of points within the
//! radius. Nearest neighbour is k = 1; a radius query is its count plus the
//! k nearest. Points live in one binding (16 bytes each: 8 M points on
//! lavapipe's 128 MiB); queries are launched in chunks, so their number is
//! unbounded.

use super::wgsl::voxel_grid::{Params, SOURCE};
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::geometry::kdtree::KdTree;
use crate::gpu::{fold_workgroups, Compute, GpuContext, SegmentedBuffer, TrackedBuffer};
use crate::kernels::radix_sort::{self, SortOptions};

pub const SHADER: &str = super::wgsl::voxel_grid::NAME;
const WG: u64 = 256;
const KNN_WG: u64 = 64;
pub const MAX_K: usize = 16;
pub const NONE: u32 = u32::MAX;
/// Voxel indices must stay well inside i32.
const MAX_VOXEL_INDEX: f32 = (1u32 << 30) as f32;

/// Results of a batch of queries, `k` slots per query (unused: index NONE).
#[derive(Debug, Clone, PartialEq)]
pub struct Neighbours {
    pub k: usize,
    pub index: Vec<u32>,
    pub dist2: Vec<f32>,
    /// Points within the radius, all of them (not capped at k).
    pub count: Vec<u32>,
}

impl Neighbours {
    pub fn of(&self, q: usize) -> impl Iterator<Item = (u32, f32)> + '_ {
        let r = q * self.k..(q + 1) * self.k;
        self.index[r.clone()]
            .iter()
            .zip(&self.dist2[r])
            .filter(|(&i, _)| i != NONE)
            .map(|(&i, &d)| (i, d))
    }
}

/// Points a grid of `voxel` can hold: finite, with voxel indices well inside i32.
pub(crate) fn validate(points: &[[f32; 3]], voxel: f32) -> Result<()> {
    if !(voxel.is_finite() && voxel > 0.0) {
        return Err(Error::InvalidArgument(format!(
            "voxel size must be positive, got {voxel}"
        )));
    }
    for (i, p) in points.iter().enumerate() {
        if p.iter()
            .any(|c| !c.is_finite() || (c / voxel).abs() >= MAX_VOXEL_INDEX)
        {
            return Err(Error::InvalidArgument(format!(
                "point {i} {p:?} is not finite or too far from the origin for voxel size {voxel}"
            )));
        }
    }
    Ok(())
}

fn check_query(k: usize, radius: f32, voxel: f32) -> Result<()> {
    if k > MAX_K {
        return Err(Error::InvalidArgument(format!("k = {k} exceeds {MAX_K}")));
    }
    if !(radius >= 0.0 && radius <= voxel) {
        return Err(Error::InvalidArgument(format!(
            "query radius {radius} must be in [0, voxel size {voxel}]"
        )));
    }
    Ok(())
}

/// CPU reference: the same queries answered by a k-d tree.
pub fn knn_reference(
    points: &[[f32; 3]],
    queries: &[[f32; 3]],
    k: usize,
    radius: f32,
) -> Neighbours {
    let tree = KdTree::new(points);
    knn_tree(&tree, queries, k, radius)
}

fn knn_tree(tree: &KdTree, queries: &[[f32; 3]], k: usize, radius: f32) -> Neighbours {
    use rayon::prelude::*;
    let results: Vec<(Vec<(f32, u32)>, u32)> = queries
        .par_iter()
        .map(|&q| tree.knn_within(q, k, radius))
        .collect();
    let mut out = Neighbours {
        k,
        index: vec![NONE; queries.len() * k],
        dist2: vec![f32::MAX; queries.len() * k],
        count: Vec::with_capacity(queries.len()),
    };
    for (q, (best, count)) in results.into_iter().enumerate() {
        for (t, (d2, i)) in best.into_iter().enumerate() {
            out.index[q * k + t] = i;
            out.dist2[q * k + t] = d2;
        }
        out.count.push(count);
    }
    out
}

/// A neighbour index on whichever device `compute` holds.
pub enum NeighbourIndex {
    Gpu(GpuVoxelGrid),
    Cpu { tree: KdTree, voxel: f32 },
}

impl NeighbourIndex {
    pub fn build(compute: &Compute, points: &[[f32; 3]], voxel: f32) -> Result<NeighbourIndex> {
        validate(points, voxel)?;
        Ok(match compute {
            Compute::Gpu(ctx) => NeighbourIndex::Gpu(GpuVoxelGrid::build(ctx, points, voxel)?),
            Compute::Cpu => NeighbourIndex::Cpu {
                tree: KdTree::new(points),
                voxel,
            },
        })
    }

    pub fn knn(&self, queries: &[[f32; 3]], k: usize, radius: f32) -> Result<Neighbours> {
        match self {
            NeighbourIndex::Gpu(g) => g.knn(queries, k, radius),
            NeighbourIndex::Cpu { tree, voxel } => {
                check_query(k, radius, *voxel)?;
                Ok(knn_tree(tree, queries, k, radius))
            }
        }
    }
}

/// The grid on the device: points in slot order, their original indices,
/// and [start, end) per hash slot.
pub struct GpuVoxelGrid {
    ctx: Arc<GpuContext>,
    n: u32,
    voxel: f32,
    table_mask: u32,
    sorted_points: TrackedBuffer,
    sorted_index: SegmentedBuffer,
    cells: TrackedBuffer,
}

fn kernel(ctx: &GpuContext, entry: &'static str) -> Result<Arc<crate::gpu::Kernel>> {
    ctx.kernel(SHADER, SOURCE, entry)
}

fn pack(points: &[[f32; 3]]) -> Vec<f32> {
    points
        .iter()
        .flat_map(|p| [p[0], p[1], p[2], 0.0])
        .collect()
}

impl GpuVoxelGrid {
    pub fn build(ctx: &Arc<GpuContext>, points: &[[f32; 3]], voxel: f32) -> Result<GpuVoxelGrid> {
        validate(points, voxel)?;
        let n = points.len() as u64;
        ctx.check_binding(&format!("{n} grid points"), n * 16)?;
        // Twice as many slots as points keeps collisions rare; cells hold 2 words each.
        let table = (2 * n).max(1024).next_power_of_two();
        ctx.check_binding(&format!("a hash table of {table} slots"), table * 8)?;
        let table_mask = (table - 1) as u32;
        let inv_voxel = 1.0 / voxel;
        let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
        let params = Params {
            n: n as u32,
            table_mask,
            k: 0,
            _pad0: 0,
            inv_voxel,
            radius2: 0.0,
            _pad1: 0.0,
            _pad2: 0.0,
        };
        let source = ctx.storage_buffer("grid points", n * 16)?;
        if n > 0 {
            ctx.write_bytes(&source, 0, bytemuck::cast_slice(&pack(points)));
        }
        let slots = SegmentedBuffer::new(ctx, "grid slots", n)?;
        let order = SegmentedBuffer::new(ctx, "grid order", n)?;
        let cells = ctx.storage_buffer("grid cells", table * 8)?;
        let sorted_points = ctx.storage_buffer("grid sorted points", n * 16)?;
        // The whole build is one submission with no wait: the first query
        // batch queues behind it.
        let mut batch = ctx.batch("voxel_grid build");
        batch.clear(&cells, table * 8);
        if n == 0 {
            batch.submit()?;
            return Ok(GpuVoxelGrid {
                ctx: ctx.clone(),
                n: 0,
                voxel,
                table_mask,
                sorted_points,
                sorted_index: order,
                cells,
            });
        }
        let grid = fold_workgroups(n.div_ceil(WG), max_dim)?;
        batch.dispatch(
            &*kernel(ctx, "voxel_slots")?,
            &params,
            &[
                source.as_entire_binding(),
                slots.segment(0).as_entire_binding(),
                order.segment(0).as_entire_binding(),
            ],
            grid,
        )?;
        let key_bits = (table.trailing_zeros()).max(1);
        let (sorted_slots, sorted_index) = radix_sort::record(
            &mut batch,
            slots,
            order,
            SortOptions {
                key_bits,
                ..Default::default()
            },
        )?;
        batch.dispatch(
            &*kernel(ctx, "cell_ranges")?,
            &params,
            &[
                sorted_slots.segment(0).as_entire_binding(),
                cells.as_entire_binding(),
            ],
            grid,
        )?;
        batch.dispatch(
            &*kernel(ctx, "gather")?,
            &params,
            &[
                source.as_entire_binding(),
                sorted_index.segment(0).as_entire_binding(),
                sorted_points.as_entire_binding(),
            ],
            grid,
        )?;
        batch.submit()?;
        Ok(GpuVoxelGrid {
            ctx: ctx.clone(),
            n: n as u32,
            voxel,
            table_mask,
            sorted_points,
            sorted_index,
            cells,
        })
    }

    pub fn len(&self) -> usize {
        self.n as usize
    }

    pub fn voxel(&self) -> f32 {
        self.voxel
    }

    pub(crate) fn ctx(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    pub(crate) fn table_mask(&self) -> u32 {
        self.table_mask
    }

    /// What another kernel searching the grid binds, in this order: points
    /// in slot order, their indices in the map, each slot's [start, end).
    pub(crate) fn search_bindings(&self) -> [wgpu::BindingResource<'_>; 3] {
        [
            self.sorted_points.as_entire_binding(),
            self.sorted_index.segment(0).as_entire_binding(),
            self.cells.as_entire_binding(),
        ]
    }

    /// Each slot's point index in the input (slot order is the grid's
    /// sorted order, the order of `search_bindings`' points).
    pub(crate) fn slot_index(&self) -> &TrackedBuffer {
        self.sorted_index.segment(0)
    }

    /// Validate a query radius against the grid's voxel.
    pub(crate) fn check_radius(&self, radius: f32) -> Result<()> {
        check_query(1, radius, self.voxel)
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    pub fn knn(&self, queries: &[[f32; 3]], k: usize, radius: f32) -> Result<Neighbours> {
        check_query(k, radius, self.voxel)?;
        for (i, q) in queries.iter().enumerate() {
            if q.iter()
                .any(|c| !c.is_finite() || (c / self.voxel).abs() >= MAX_VOXEL_INDEX)
            {
                return Err(Error::InvalidArgument(format!(
                    "query {i} {q:?} is not finite or out of range"
                )));
            }
        }
        let ctx = &self.ctx;
        let mut out = Neighbours {
            k,
            index: Vec::new(),
            dist2: Vec::new(),
            count: Vec::new(),
        };
        if queries.is_empty() {
            return Ok(out);
        }
        if self.n == 0 {
            out.index = vec![NONE; queries.len() * k];
            out.dist2 = vec![f32::MAX; queries.len() * k];
            out.count = vec![0; queries.len()];
            return Ok(out);
        }
        let per_query = 16 + 8 * k as u64 + 4;
        let cap = ctx.binding_cap_bytes();
        let chunk =
            ((cap / 16).min(cap / (8 * k.max(1) as u64)).max(1) as usize).min(queries.len());
        let entry = kernel(ctx, "knn")?;
        let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
        tracing::trace!(chunk, per_query, "voxel grid queries");
        // Every chunk of this call in one batch, all results back with one wait.
        let mut batch = ctx.batch("voxel_grid knn");
        let mut reads = Vec::new();
        let mut keep = Vec::new();
        for part in queries.chunks(chunk) {
            let m = part.len() as u64;
            let q = ctx.storage_buffer("grid queries", m * 16)?;
            ctx.write_bytes(&q, 0, bytemuck::cast_slice(&pack(part)));
            let oi = ctx.storage_buffer("knn index", (m * k as u64).max(1) * 4)?;
            let od = ctx.storage_buffer("knn dist2", (m * k as u64).max(1) * 4)?;
            let oc = ctx.storage_buffer("knn count", m * 4)?;
            batch.dispatch(
                &entry,
                &Params {
                    n: m as u32,
                    table_mask: self.table_mask,
                    k: k as u32,
                    _pad0: 0,
                    inv_voxel: 1.0 / self.voxel,
                    radius2: radius * radius,
                    _pad1: 0.0,
                    _pad2: 0.0,
                },
                &[
                    self.sorted_points.as_entire_binding(),
                    self.sorted_index.segment(0).as_entire_binding(),
                    self.cells.as_entire_binding(),
                    q.as_entire_binding(),
                    oi.as_entire_binding(),
                    od.as_entire_binding(),
                    oc.as_entire_binding(),
                ],
                fold_workgroups(m.div_ceil(KNN_WG), max_dim)?,
            )?;
            let slots = if k > 0 {
                Some((
                    batch.read_words(&oi, 0, m * k as u64),
                    batch.read_words(&od, 0, m * k as u64),
                ))
            } else {
                None
            };
            reads.push((slots, batch.read_words(&oc, 0, m)));
            keep.push((q, oi, od, oc));
        }
        let back = batch.finish()?;
        drop(keep);
        for (slots, count) in reads {
            if let Some((i, d)) = slots {
                out.index.extend(back.words(i));
                out.dist2.extend(back.floats(d));
            }
            out.count.extend(back.words(count));
        }
        for d in &mut out.dist2 {
            if *d >= 3.0e38 {
                *d = f32::MAX;
            }
        }
        Ok(out)
    }
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/voxel_grid.toml`), built only
/// with the `conformance` feature, which the tests and benches turn on: the
/// release binary carries no test harness.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::geometry::kdtree::dist2;
    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec};

    fn unit(w: u32) -> f32 {
        (w >> 8) as f32 / (1u32 << 24) as f32
    }

    /// Test clouds: random | clustered | few_distinct (many exact duplicates) |
    /// extremes (far from the origin, and on voxel boundaries).
    pub fn case_points(data: &str, n: u64, seed: u64, voxel: f32) -> Result<Vec<[f32; 3]>> {
        let w = random_words(n * 3, seed);
        let r = |i: u64, a: u64| unit(w[(3 * i + a) as usize]);
        Ok(match data {
            "random" => (0..n)
                .map(|i| [20.0 * r(i, 0), 20.0 * r(i, 1), 5.0 * r(i, 2)])
                .collect(),
            "clustered" => (0..n)
                .map(|i| {
                    let c = (w[(3 * i) as usize] % 17) as f32;
                    [
                        c * 1.7 + 0.3 * r(i, 1),
                        (c * 7.3) % 11.0 + 0.3 * r(i, 2),
                        0.2 * r(i, 0),
                    ]
                })
                .collect(),
            "few_distinct" => (0..n)
                .map(|i| {
                    let c = (w[(3 * i) as usize] % 9) as f32;
                    [c * 0.31, c * 0.17, 0.05 * c]
                })
                .collect(),
            "extremes" | "max" => (0..n)
                .map(|i| {
                    let far = 1.0e5f32;
                    match i % 3 {
                        0 => [far + 10.0 * r(i, 0), -far + 10.0 * r(i, 1), r(i, 2)],
                        // Exactly on voxel faces and corners.
                        1 => [
                            voxel * (w[(3 * i) as usize] % 8) as f32,
                            voxel * (w[(3 * i + 1) as usize] % 8) as f32,
                            0.0,
                        ],
                        _ => [-voxel * 3.0 * r(i, 0), voxel * r(i, 1), -voxel * r(i, 2)],
                    }
                })
                .collect(),
            other => {
                return Err(Error::InvalidArgument(format!(
                    "unknown point data '{other}'"
                )))
            }
        })
    }

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["queries", "k", "radius", "voxel", "check_every"])?;
        let voxel = case.f64_or("voxel", 0.5)? as f32;
        let radius = case.f64_or("radius", voxel as f64)? as f32;
        let k = case.u32_or("k", 8)? as usize;
        let n_queries = case.u32_or("queries", 1000)? as u64;
        let every = case.u32_or("check_every", 1)?.max(1) as usize;
        let points = case_points(&case.data, case.n, case.seed, voxel)?;
        // Half the queries sit on points (distance-0 ties with duplicates), half anywhere nearby.
        let jitter = random_words(n_queries * 3, case.seed ^ 0x51);
        let queries: Vec<[f32; 3]> = (0..n_queries as usize)
            .map(|i| {
                let j = |a: usize| unit(jitter[3 * i + a]) - 0.5;
                match (i % 2, points.is_empty()) {
                    (0, false) => points[i / 2 % points.len()],
                    (_, false) => {
                        let p = points[(jitter[3 * i] as usize) % points.len()];
                        [
                            p[0] + 2.0 * voxel * j(0),
                            p[1] + 2.0 * voxel * j(1),
                            p[2] + 2.0 * voxel * j(2),
                        ]
                    }
                    (_, true) => [j(0), j(1), j(2)],
                }
            })
            .collect();
        let grid = GpuVoxelGrid::build(ctx, &points, voxel)?;
        let got = grid.knn(&queries, k, radius)?;
        let tree = KdTree::new(&points);
        let mut report = CaseReport {
            elements: case.n,
            // Extremes: points 1e3 or more from the origin (f32 spacing of
            // 1e-4 m and worse), or exactly on a voxel corner (floor ties).
            extreme_share: share_of(&points, |p| {
                p.iter().any(|c| c.abs() >= 1e3) || p.iter().all(|c| (c / voxel).fract() == 0.0)
            }),
            ..Default::default()
        };
        let tol = |d: f32| 1e-5 * (1.0 + d);
        for qi in (0..queries.len()).step_by(every) {
            let q = queries[qi];
            let (want, count) = tree.knn_within(q, k, radius);
            report.compared += 1;
            let g: Vec<(u32, f32)> = got.of(qi).collect();
            // Counts may differ only by points within rounding of the radius.
            let (_, lo) = tree.knn_within(q, 0, radius * (1.0 - 1e-5));
            let (_, hi) = tree.knn_within(q, 0, radius * (1.0 + 1e-5));
            let gc = got.count[qi];
            if gc != count && !(lo..=hi).contains(&gc) {
                report.mismatch = Some(format!(
                    "query {qi} {q:?}: gpu counts {gc} within r, reference {count}"
                ));
                break;
            }
            if g.len().abs_diff(want.len()) > (hi - lo) as usize {
                report.mismatch = Some(format!(
                    "query {qi}: gpu returned {} neighbours, reference {}",
                    g.len(),
                    want.len()
                ));
                break;
            }
            for (t, ((gi, gd), (wd, wi))) in g.iter().zip(&want).enumerate() {
                let same = gi == wi && (gd - wd).abs() <= tol(*wd);
                // A different index is fine only for an exact or rounding tie.
                let tie = (gd - wd).abs() <= tol(*wd)
                    && (dist2(points[*gi as usize], q) - wd).abs() <= tol(*wd);
                if !same && !tie {
                    report.mismatch = Some(format!(
                        "query {qi} {q:?} rank {t}: gpu ({gi}, {gd}) vs reference ({wi}, {wd})"
                    ));
                    break;
                }
            }
            if report.mismatch.is_some() {
                break;
            }
        }
        Ok(report)
    }
}
