//! Normals by PCA and FPFH descriptors (33 bins): host wrapper of
//! `shaders/fpfh.wgsl` and its CPU reference, side by side. Definitions
//! follow Open3D (`EstimateNormals`, `OrientNormalsTowardsCameraLocation`,
//! `ComputeFPFHFeature`) so descriptors compare with its numbers:
//!
//! - **Neighbourhood** (Open3D's `KDTreeSearchParamHybrid(radius, max_nn)`):
//!   the point itself and its `max_nn - 1` nearest other points within
//!   `radius`, ordered by (squared f32 distance, point index): a tie at the
//!   cut keeps the lower index. Coincident points (duplicates) are
//!   neighbours at distance 0. `max_nn <= 128`.
//! - **Normal**: the eigenvector of the smallest eigenvalue of the
//!   neighbourhood's covariance (at least 3 points), flipped to face
//!   `viewpoint` (a LiDAR scan's sensor origin; Open3D's camera-location
//!   orientation, whose default location is the origin). None where the
//!   neighbourhood has under 3 points or is a line or a point (middle
//!   eigenvalue at most 1e-6 of the trace). With the viewpoint exactly in
//!   the tangent plane the largest component is made positive.
//! - **SPFH** of p: Rusu's pair features (α, φ, θ) in the Darboux frame
//!   against every neighbour with a normal, 11 bins each, each vote worth
//!   100 / (votes), so each block sums to 100.
//! - **FPFH** of p: `SPFH(p) + 100 · Σ_q SPFH(q)/ω_q / Σ_q,block SPFH(q)/ω_q`
//!   per 11-bin block, with ω_q the **squared** distance (what Open3D's code
//!   divides by, although its variable is called `dist`), coincident
//!   neighbours skipped. A valid descriptor's blocks sum to 200 each.
//!   Points without a normal, or whose neighbours have none, get an all-zero
//!   descriptor and `valid = false`. Points without a normal are left out as
//!   neighbours too (Open3D would pair them with a default normal).
//!
//! On the GPU one batch runs the whole chain on a voxel grid of voxel
//! max(radii) ([`GpuVoxelGrid`], built with no wait before it): the
//! neighbour lists, normals, SPFH and FPFH stay on the device and only the
//! normals (16 bytes a point) and descriptors (132) come back, with one wait.
//! The CPU path is the reference (a k-d tree; rayon over points, each
//! point's answer independent of the split).

use super::wgsl::fpfh::{Params, SOURCE};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::voxel_grid::GpuVoxelGrid;
use crate::error::{Error, Result};
use crate::geometry::kdtree::KdTree;
use crate::gpu::{fold_workgroups, Compute, GpuContext, ReadSlot, TrackedBuffer, Vec4f};

pub const SHADER: &str = super::wgsl::fpfh::NAME;
const WG: u64 = 64;
/// Largest `max_nn` (the point itself included), the shader's list size + 1.
pub const MAX_NN: u32 = 128;
/// Bins of a descriptor: α, φ, θ, 11 each.
pub const DIM: usize = 33;
const BINS: usize = 11;
/// A normal needs the middle eigenvalue of the trace-scaled covariance above this.
pub const MIN_MIDDLE_EIGENVALUE: f64 = 1e-6;

/// Search radii (metres) and neighbour caps for the normals and the
/// features, as Open3D's `KDTreeSearchParamHybrid`; `max_nn` counts the point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FpfhParams {
    pub normal_radius: f32,
    pub normal_max_nn: u32,
    pub feature_radius: f32,
    pub feature_max_nn: u32,
    /// Normals are flipped to face this point (the sensor origin of a scan).
    pub viewpoint: [f32; 3],
}

impl FpfhParams {
    /// Open3D's customary choice for a cloud voxel-downsampled at `voxel`:
    /// normals over 2 voxels (30 points), features over 5 (100 points),
    /// normals facing the origin.
    pub fn for_voxel(voxel: f32) -> FpfhParams {
        FpfhParams {
            normal_radius: 2.0 * voxel,
            normal_max_nn: 30,
            feature_radius: 5.0 * voxel,
            feature_max_nn: 100,
            viewpoint: [0.0; 3],
        }
    }
}

/// Per point, in input order.
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    /// Unit normals; all zero where none could be estimated.
    pub normals: Vec<[f32; 3]>,
    /// FPFH; all zero for points with too few neighbours (`valid` false).
    pub descriptors: Vec<[f32; 33]>,
    pub valid: Vec<bool>,
}

fn check_search(what: &str, radius: f32, max_nn: u32) -> Result<()> {
    if !(radius.is_finite() && radius > 0.0) {
        return Err(Error::InvalidArgument(format!(
            "{what} radius must be positive and finite, got {radius}"
        )));
    }
    if !(1..=MAX_NN).contains(&max_nn) {
        return Err(Error::InvalidArgument(format!(
            "{what} max_nn must be in 1..={MAX_NN} (it counts the point itself), got {max_nn}"
        )));
    }
    Ok(())
}

fn check_input(points: &[[f32; 3]], voxel: f32, viewpoint: [f32; 3]) -> Result<()> {
    if viewpoint.iter().any(|c| !c.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "viewpoint {viewpoint:?} is not finite"
        )));
    }
    // The same check on both paths, so the CPU fails where the GPU grid would.
    super::voxel_grid::validate(points, voxel)
}

// ---------- the CPU reference ----------

/// Each point's neighbours other than itself: the `max_nn - 1` nearest
/// within `radius` by (squared distance, index), as (squared distance, index).
pub fn neighbour_lists(
    tree: &KdTree,
    points: &[[f32; 3]],
    radius: f32,
    max_nn: u32,
) -> Vec<Vec<(f32, u32)>> {
    use rayon::prelude::*;
    let k = max_nn as usize - 1;
    points
        .par_iter()
        .enumerate()
        .map(|(i, &p)| {
            // The k + 1 nearest hold the k nearest others whatever rank the
            // point itself has among its duplicates.
            let (mut near, _) = tree.knn_within(p, k + 1, radius);
            near.retain(|&(_, j)| j as usize != i);
            near.truncate(k);
            near
        })
        .collect()
}

/// A normal from PCA, with what decided it (for the conformance checks).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalFit {
    pub normal: Option<[f64; 3]>,
    /// Eigenvalues of the trace-scaled covariance, ascending (zero when
    /// there are under 3 points).
    pub eigenvalues: [f64; 3],
    /// normal · (viewpoint - p) / |viewpoint - p| before the flip.
    pub facing: f64,
}

/// The normal of point `i` from its neighbour list (other points' indices).
pub fn normal_of(points: &[[f32; 3]], i: usize, list: &[u32], viewpoint: [f32; 3]) -> NormalFit {
    let none = NormalFit {
        normal: None,
        eigenvalues: [0.0; 3],
        facing: 0.0,
    };
    if list.len() < 2 {
        return none;
    }
    let p = to64(points[i]);
    let offset = |j: u32| sub(to64(points[j as usize]), p);
    let count = (list.len() + 1) as f64;
    let mut mean = [0.0; 3];
    for &j in list {
        mean = add(mean, offset(j));
    }
    let mean = mean.map(|m| m / count);
    let mut c = [[0.0f64; 3]; 3];
    for d in list
        .iter()
        .map(|&j| sub(offset(j), mean))
        .chain(std::iter::once(mean.map(|m| -m)))
    {
        for r in 0..3 {
            for s in 0..3 {
                c[r][s] += d[r] * d[s];
            }
        }
    }
    let trace = c[0][0] + c[1][1] + c[2][2];
    if trace <= 0.0 {
        return none;
    }
    let m = c.map(|row| row.map(|x| x / trace));
    let (values, vectors) = crate::linalg::symmetric_eigen(&m);
    if values[1] <= MIN_MIDDLE_EIGENVALUE {
        return NormalFit {
            eigenvalues: values,
            ..none
        };
    }
    let mut n = normalize([vectors[0][0], vectors[1][0], vectors[2][0]]);
    let toward = sub(to64(viewpoint), p);
    let along = dot(n, toward);
    let facing = along / dot(toward, toward).sqrt().max(f64::MIN_POSITIVE);
    if along < 0.0 || (along == 0.0 && canonical_flip(n)) {
        n = n.map(|x| -x);
    }
    NormalFit {
        normal: Some(n),
        eigenvalues: values,
        facing,
    }
}

/// The shader's tie rule for a viewpoint in the tangent plane: the largest
/// component (the first of equals) is made positive.
fn canonical_flip(n: [f64; 3]) -> bool {
    let a = n.map(f64::abs);
    if a[0] >= a[1] && a[0] >= a[2] {
        n[0] < 0.0
    } else if a[1] >= a[2] {
        n[1] < 0.0
    } else {
        n[2] < 0.0
    }
}

/// Rusu's pair features (α, φ, θ) of (p1, n1) and (p2, n2) as Open3D's
/// `ComputePairFeatures` defines them: the Darboux frame sits on the point
/// whose normal makes the smaller angle with the joining line (Open3D's
/// `acos|c1| > acos|c2|` is `|c1| < |c2|`); all zero when the points
/// coincide or the line is parallel to that normal.
pub fn pair_features(p1: [f64; 3], n1: [f64; 3], p2: [f64; 3], n2: [f64; 3]) -> [f64; 3] {
    let mut dp = sub(p2, p1);
    let len = dot(dp, dp).sqrt();
    if len == 0.0 {
        return [0.0; 3];
    }
    let (c1, c2) = (dot(n1, dp) / len, dot(n2, dp) / len);
    let (a, b, theta) = if c1.abs() < c2.abs() {
        dp = dp.map(|x| -x);
        (n2, n1, -c2)
    } else {
        (n1, n2, c1)
    };
    let v = cross(dp, a);
    let v_len = dot(v, v).sqrt();
    if v_len == 0.0 {
        return [0.0; 3];
    }
    let v = v.map(|x| x / v_len);
    let w = cross(a, v);
    [dot(w, b).atan2(dot(a, b)), dot(v, b), theta]
}

/// Open3D's bins of a pair's features: `floor(11 (x - lo) / span)`,
/// clamped to 0..=10, α over [-π, π), φ and θ over [-1, 1).
pub fn bins_of(f: [f64; 3]) -> [usize; 3] {
    let bin =
        |x: f64, lo: f64, span: f64| (11.0 * (x - lo) / span).floor().clamp(0.0, 10.0) as usize;
    let pi = std::f64::consts::PI;
    [
        bin(f[0], -pi, 2.0 * pi),
        BINS + bin(f[1], -1.0, 2.0),
        2 * BINS + bin(f[2], -1.0, 2.0),
    ]
}

/// Point `i`'s SPFH votes per bin and its number of pairs (neighbours with
/// a normal), given every point's normal.
pub fn spfh_votes(
    points: &[[f32; 3]],
    normals: &[Option<[f32; 3]>],
    i: usize,
    list: &[u32],
) -> ([u32; DIM], u32) {
    let mut votes = [0u32; DIM];
    let mut pairs = 0;
    let Some(n1) = normals[i] else {
        return (votes, 0);
    };
    for &j in list {
        let Some(n2) = normals[j as usize] else {
            continue;
        };
        let f = pair_features(
            to64(points[i]),
            to64(n1),
            to64(points[j as usize]),
            to64(n2),
        );
        for b in bins_of(f) {
            votes[b] += 1;
        }
        pairs += 1;
    }
    (votes, pairs)
}

/// The SPFH histogram of some votes: each vote worth 100 / pairs.
pub fn spfh_of(votes: &[u32; DIM], pairs: u32) -> [f64; DIM] {
    if pairs == 0 {
        return [0.0; DIM];
    }
    votes.map(|v| v as f64 * 100.0 / pairs as f64)
}

/// Point `i`'s FPFH from every point's SPFH and its own pair count, over its
/// feature neighbours `list` with their squared distances; zero when `i`
/// has no pairs.
pub fn fpfh_of(spfh: &[[f64; DIM]], i: usize, pairs: u32, list: &[(f32, u32)]) -> [f64; DIM] {
    if pairs == 0 {
        return [0.0; DIM];
    }
    let mut out = [0.0; DIM];
    let mut sum = [0.0; 3];
    for &(d2, j) in list {
        if d2 == 0.0 {
            continue;
        }
        for b in 0..DIM {
            let val = spfh[j as usize][b] / d2 as f64;
            sum[b / BINS] += val;
            out[b] += val;
        }
    }
    for b in 0..DIM {
        let s = sum[b / BINS];
        out[b] = out[b] * if s != 0.0 { 100.0 / s } else { 0.0 } + spfh[i][b];
    }
    out
}

fn index_lists(lists: &[Vec<(f32, u32)>]) -> Vec<Vec<u32>> {
    lists
        .iter()
        .map(|l| l.iter().map(|&(_, j)| j).collect())
        .collect()
}

fn normals_from_lists(
    points: &[[f32; 3]],
    lists: &[Vec<u32>],
    viewpoint: [f32; 3],
) -> Vec<Option<[f32; 3]>> {
    use rayon::prelude::*;
    (0..points.len())
        .into_par_iter()
        .map(|i| {
            normal_of(points, i, &lists[i], viewpoint)
                .normal
                .map(|n| n.map(|x| x as f32))
        })
        .collect()
}

/// CPU reference of [`estimate_normals`].
pub fn estimate_normals_reference(
    points: &[[f32; 3]],
    radius: f32,
    max_nn: u32,
    viewpoint: [f32; 3],
) -> Result<Vec<Option<[f32; 3]>>> {
    check_search("normal", radius, max_nn)?;
    check_input(points, radius, viewpoint)?;
    let tree = KdTree::new(points);
    let lists = index_lists(&neighbour_lists(&tree, points, radius, max_nn));
    Ok(normals_from_lists(points, &lists, viewpoint))
}

/// CPU reference of [`compute_features`].
pub fn compute_features_reference(points: &[[f32; 3]], params: &FpfhParams) -> Result<Features> {
    use rayon::prelude::*;
    check_params(points, params)?;
    let tree = KdTree::new(points);
    let normal_lists = index_lists(&neighbour_lists(
        &tree,
        points,
        params.normal_radius,
        params.normal_max_nn,
    ));
    let normals = normals_from_lists(points, &normal_lists, params.viewpoint);
    let feature_lists =
        neighbour_lists(&tree, points, params.feature_radius, params.feature_max_nn);
    let spfh: Vec<([f64; DIM], u32)> = (0..points.len())
        .into_par_iter()
        .map(|i| {
            let list: Vec<u32> = feature_lists[i].iter().map(|&(_, j)| j).collect();
            let (votes, pairs) = spfh_votes(points, &normals, i, &list);
            (spfh_of(&votes, pairs), pairs)
        })
        .collect();
    let histograms: Vec<[f64; DIM]> = spfh.iter().map(|s| s.0).collect();
    let descriptors: Vec<[f32; DIM]> = (0..points.len())
        .into_par_iter()
        .map(|i| fpfh_of(&histograms, i, spfh[i].1, &feature_lists[i]).map(|x| x as f32))
        .collect();
    Ok(Features {
        normals: normals.iter().map(|n| n.unwrap_or([0.0; 3])).collect(),
        valid: spfh.iter().map(|s| s.1 > 0).collect(),
        descriptors,
    })
}

fn check_params(points: &[[f32; 3]], params: &FpfhParams) -> Result<()> {
    check_search("normal", params.normal_radius, params.normal_max_nn)?;
    check_search("feature", params.feature_radius, params.feature_max_nn)?;
    check_input(
        points,
        params.normal_radius.max(params.feature_radius),
        params.viewpoint,
    )
}

// ---------- the public calls ----------

/// Unit normals of `points` (PCA over the point and its `max_nn - 1`
/// nearest others within `radius`, facing `viewpoint`); None where there
/// are under 3 points or they do not span a plane. ICP's point-to-plane
/// target needs them on a denser cloud than the features use.
pub fn estimate_normals(
    compute: &Compute,
    points: &[[f32; 3]],
    radius: f32,
    max_nn: u32,
    viewpoint: [f32; 3],
) -> Result<Vec<Option<[f32; 3]>>> {
    match compute {
        Compute::Cpu => estimate_normals_reference(points, radius, max_nn, viewpoint),
        Compute::Gpu(ctx) => {
            check_search("normal", radius, max_nn)?;
            check_input(points, radius, viewpoint)?;
            let out = run_gpu(ctx, points, (radius, max_nn), None, viewpoint, false)?;
            Ok(out
                .normals
                .iter()
                .map(|n| (n[3] > 0.0).then_some([n[0], n[1], n[2]]))
                .collect())
        }
    }
}

/// Normals and FPFH descriptors of `points` (see the module notes for the
/// definitions).
pub fn compute_features(
    compute: &Compute,
    points: &[[f32; 3]],
    params: &FpfhParams,
) -> Result<Features> {
    match compute {
        Compute::Cpu => compute_features_reference(points, params),
        Compute::Gpu(ctx) => {
            check_params(points, params)?;
            let out = run_gpu(
                ctx,
                points,
                (params.normal_radius, params.normal_max_nn),
                Some((params.feature_radius, params.feature_max_nn)),
                params.viewpoint,
                false,
            )?;
            Ok(features_of(&out))
        }
    }
}

fn features_of(out: &GpuOutput) -> Features {
    let descriptors: Vec<[f32; DIM]> = out
        .descriptors
        .chunks_exact(DIM)
        .map(|c| c.try_into().expect("33 floats"))
        .collect();
    Features {
        normals: out.normals.iter().map(|n| [n[0], n[1], n[2]]).collect(),
        // A valid descriptor's blocks sum to 200 (its own SPFH gives 100):
        // all zero is exactly the invalid ones, so no flag comes back.
        valid: descriptors
            .iter()
            .map(|d| d.iter().any(|&x| x != 0.0))
            .collect(),
        descriptors,
    }
}

// ---------- the device path ----------

/// What one device run read back, in input order; with `stages`, also the
/// intermediate results in slot order (for the conformance checks).
pub(crate) struct GpuOutput {
    /// xyz and w = 1 where valid.
    pub normals: Vec<[f32; 4]>,
    pub descriptors: Vec<f32>,
    /// Read only by the conformance checks.
    #[cfg_attr(not(feature = "conformance"), allow(dead_code))]
    pub stages: Option<Stages>,
}

/// Device intermediates, in slot order (slot j is input point `slot_point[j]`).
#[cfg_attr(not(feature = "conformance"), allow(dead_code))]
pub(crate) struct Stages {
    pub slot_point: Vec<u32>,
    pub normal_k: usize,
    pub normal_lists: Vec<u32>,
    pub normal_counts: Vec<u32>,
    pub feature_k: usize,
    pub feature_lists: Vec<u32>,
    pub feature_counts: Vec<u32>,
    pub normals: Vec<[f32; 4]>,
    pub spfh: Vec<f32>,
    pub spfh_pairs: Vec<u32>,
}

fn kernel(ctx: &GpuContext, entry: &'static str) -> Result<Arc<crate::gpu::Kernel>> {
    ctx.kernel(SHADER, SOURCE, entry)
}

/// Neighbour lists of one radius on the device: `k` slots per slot and the count.
struct Lists {
    k: u64,
    slots: TrackedBuffer,
    counts: TrackedBuffer,
}

pub(crate) fn run_gpu(
    ctx: &Arc<GpuContext>,
    points: &[[f32; 3]],
    normal: (f32, u32),
    feature: Option<(f32, u32)>,
    viewpoint: [f32; 3],
    keep_stages: bool,
) -> Result<GpuOutput> {
    let n = points.len() as u64;
    if n == 0 {
        return Ok(GpuOutput {
            normals: Vec::new(),
            descriptors: Vec::new(),
            stages: keep_stages.then(|| Stages {
                slot_point: Vec::new(),
                normal_k: normal.1 as usize - 1,
                normal_lists: Vec::new(),
                normal_counts: Vec::new(),
                feature_k: feature.map_or(0, |f| f.1 as usize - 1),
                feature_lists: Vec::new(),
                feature_counts: Vec::new(),
                normals: Vec::new(),
                spfh: Vec::new(),
                spfh_pairs: Vec::new(),
            }),
        });
    }
    let voxel = feature.map_or(normal.0, |f| f.0.max(normal.0));
    for (what, (_, max_nn)) in [("normal", normal)]
        .into_iter()
        .chain(feature.map(|f| ("feature", f)))
    {
        ctx.check_binding(
            &format!("{what} neighbour lists of {n} points"),
            n * (max_nn as u64 - 1).max(1) * 4,
        )?;
    }
    if feature.is_some() {
        ctx.check_binding(&format!("descriptors of {n} points"), n * DIM as u64 * 4)?;
    }
    let grid = GpuVoxelGrid::build(ctx, points, voxel)?;
    let max_dim = ctx.limits().max_compute_workgroups_per_dimension;
    let per_thread = fold_workgroups(n.div_ceil(WG), max_dim)?;
    let per_point = fold_workgroups(n, max_dim)?;
    let params = |radius: f32, max_nn: u32| Params {
        n: n as u32,
        table_mask: grid.table_mask(),
        k: max_nn - 1,
        _pad0: 0,
        inv_voxel: 1.0 / voxel,
        radius2: radius * radius,
        _pad1: 0.0,
        _pad2: 0.0,
        viewpoint: Vec4f([viewpoint[0], viewpoint[1], viewpoint[2], 0.0]),
    };
    let mut batch = ctx.batch("fpfh");
    let search = kernel(ctx, "neighbours")?;
    let lists =
        |batch: &mut crate::gpu::Batch<'_>, (radius, max_nn): (f32, u32)| -> Result<Lists> {
            let k = max_nn as u64 - 1;
            let out = Lists {
                k,
                slots: batch.scratch("fpfh neighbour lists", n * k.max(1) * 4)?,
                counts: batch.scratch("fpfh neighbour counts", n * 4)?,
            };
            let [grid_points, grid_index, grid_cells] = grid.search_bindings();
            batch.dispatch(
                &search,
                &params(radius, max_nn),
                &[
                    grid_points,
                    grid_index,
                    grid_cells,
                    out.slots.as_entire_binding(),
                    out.counts.as_entire_binding(),
                ],
                per_thread,
            )?;
            Ok(out)
        };
    let normal_lists = lists(&mut batch, normal)?;
    let normal_slot = batch.scratch("fpfh normals (slot order)", n * 16)?;
    let normal_out = batch.scratch("fpfh normals", n * 16)?;
    {
        let [grid_points, grid_index, _] = grid.search_bindings();
        batch.dispatch(
            &*kernel(ctx, "normals")?,
            &params(normal.0, normal.1),
            &[
                grid_points,
                grid_index,
                normal_lists.slots.as_entire_binding(),
                normal_lists.counts.as_entire_binding(),
                normal_slot.as_entire_binding(),
                normal_out.as_entire_binding(),
            ],
            per_thread,
        )?;
    }
    let mut feature_bufs = None;
    if let Some(f) = feature {
        let fl = lists(&mut batch, f)?;
        let spfh = batch.scratch("spfh", n * DIM as u64 * 4)?;
        let spfh_pairs = batch.scratch("spfh pairs", n * 4)?;
        let fpfh = batch.scratch("fpfh", n * DIM as u64 * 4)?;
        let p = params(f.0, f.1);
        let [grid_points, _, _] = grid.search_bindings();
        batch.dispatch(
            &*kernel(ctx, "spfh")?,
            &p,
            &[
                grid_points,
                fl.slots.as_entire_binding(),
                fl.counts.as_entire_binding(),
                normal_slot.as_entire_binding(),
                spfh.as_entire_binding(),
                spfh_pairs.as_entire_binding(),
            ],
            per_point,
        )?;
        let [grid_points, grid_index, _] = grid.search_bindings();
        batch.dispatch(
            &*kernel(ctx, "fpfh")?,
            &p,
            &[
                grid_points,
                grid_index,
                fl.slots.as_entire_binding(),
                fl.counts.as_entire_binding(),
                spfh.as_entire_binding(),
                spfh_pairs.as_entire_binding(),
                fpfh.as_entire_binding(),
            ],
            per_point,
        )?;
        feature_bufs = Some((fl, spfh, spfh_pairs, fpfh));
    }
    let normals_slot = batch.read(&normal_out, 0, n * 16);
    let fpfh_slot = feature_bufs
        .as_ref()
        .map(|(_, _, _, fpfh)| batch.read(fpfh, 0, n * DIM as u64 * 4));
    struct StageReads {
        slot_point: ReadSlot,
        normal: (ReadSlot, ReadSlot),
        feature: Option<(ReadSlot, ReadSlot, ReadSlot, ReadSlot)>,
        normals: ReadSlot,
    }
    let stage_reads = keep_stages.then(|| StageReads {
        slot_point: batch.read(grid.slot_index(), 0, n * 4),
        normal: (
            batch.read(&normal_lists.slots, 0, n * normal_lists.k * 4),
            batch.read(&normal_lists.counts, 0, n * 4),
        ),
        feature: feature_bufs.as_ref().map(|(fl, spfh, pairs, _)| {
            (
                batch.read(&fl.slots, 0, n * fl.k * 4),
                batch.read(&fl.counts, 0, n * 4),
                batch.read(spfh, 0, n * DIM as u64 * 4),
                batch.read(pairs, 0, n * 4),
            )
        }),
        normals: batch.read(&normal_slot, 0, n * 16),
    });
    let back = batch.finish()?;
    let vec4s = |slot: ReadSlot| -> Vec<[f32; 4]> {
        back.floats(slot)
            .chunks_exact(4)
            .map(|c| [c[0], c[1], c[2], c[3]])
            .collect()
    };
    let stages = stage_reads.map(|r| {
        let (fl, fc, spfh, pairs) = match r.feature {
            Some((a, b, c, d)) => (back.words(a), back.words(b), back.floats(c), back.words(d)),
            None => Default::default(),
        };
        Stages {
            slot_point: back.words(r.slot_point),
            normal_k: normal_lists.k as usize,
            normal_lists: back.words(r.normal.0),
            normal_counts: back.words(r.normal.1),
            feature_k: feature.map_or(0, |f| f.1 as usize - 1),
            feature_lists: fl,
            feature_counts: fc,
            normals: vec4s(r.normals),
            spfh,
            spfh_pairs: pairs,
        }
    });
    Ok(GpuOutput {
        normals: vec4s(normals_slot),
        descriptors: fpfh_slot.map(|s| back.floats(s)).unwrap_or_default(),
        stages,
    })
}

// ---------- small vector helpers (f64, for the reference) ----------

fn to64(p: [f32; 3]) -> [f64; 3] {
    p.map(f64::from)
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalize(a: [f64; 3]) -> [f64; 3] {
    let l = dot(a, a).sqrt();
    a.map(|x| x / l)
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/fpfh.toml`), built only
/// with the `conformance` feature, which the tests and benches turn on: the
/// release binary carries no test harness.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::geometry::kdtree::dist2;
    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec};

    /// The viewpoint of the test scenes: above them, off every face's plane.
    pub const VIEWPOINT: [f32; 3] = [2.1, 1.7, 8.3];

    fn unit(w: u32) -> f64 {
        w as f64 / 4_294_967_296.0
    }

    /// A scene in a 4 m square with varied geometry (so descriptors differ
    /// from place to place): a ground plane, a box, a sphere, a cylinder and
    /// a ramp, `n` points drawn by area and jittered by up to `noise` metres
    /// per axis.
    pub fn scene(n: u64, seed: u64, noise: f64) -> Vec<[f32; 3]> {
        let w = random_words(4 * n, seed);
        // (area, surface point from two uniforms).
        type Surface = (f64, fn(f64, f64) -> [f64; 3]);
        let surfaces: [Surface; 9] = [
            (16.0, |u, v| [4.0 * u, 4.0 * v, 0.0]),
            // The box [0.6, 1.4] x [0.6, 1.4] x [0, 0.8]: four sides and a top.
            (0.64, |u, v| [0.6 + 0.8 * u, 0.6, 0.8 * v]),
            (0.64, |u, v| [0.6 + 0.8 * u, 1.4, 0.8 * v]),
            (0.64, |u, v| [0.6, 0.6 + 0.8 * u, 0.8 * v]),
            (0.64, |u, v| [1.4, 0.6 + 0.8 * u, 0.8 * v]),
            (0.64, |u, v| [0.6 + 0.8 * u, 0.6 + 0.8 * v, 0.8]),
            // A sphere of radius 0.5 resting on the ground at (3, 1).
            (std::f64::consts::PI, |u, v| {
                let (z, a) = (2.0 * u - 1.0, std::f64::consts::TAU * v);
                let r = (1.0 - z * z).sqrt();
                [
                    3.0 + 0.5 * r * a.cos(),
                    1.0 + 0.5 * r * a.sin(),
                    0.5 + 0.5 * z,
                ]
            }),
            // A cylinder of radius 0.3, 1.5 m tall, at (2, 3).
            (0.9 * std::f64::consts::PI, |u, v| {
                let a = std::f64::consts::TAU * u;
                [2.0 + 0.3 * a.cos(), 3.0 + 0.3 * a.sin(), 1.5 * v]
            }),
            // A ramp 0.5 m wide rising 1 m over 1.5 m.
            (0.5 * 1.802_775_637_731_995, |u, v| {
                [3.0 + 0.5 * u, 2.0 + 1.5 * v, 1.0 * v]
            }),
        ];
        let total: f64 = surfaces.iter().map(|s| s.0).sum();
        (0..n as usize)
            .map(|i| {
                let mut pick = unit(w[4 * i]) * total;
                let surface = surfaces
                    .iter()
                    .find(|s| {
                        pick -= s.0;
                        pick < 0.0
                    })
                    .unwrap_or(&surfaces[0]);
                let p = (surface.1)(unit(w[4 * i + 1]), unit(w[4 * i + 2]));
                let j = |a: usize| {
                    let h = w[4 * i + 3].rotate_left(11 * a as u32);
                    noise * (2.0 * unit(h) - 1.0)
                };
                [
                    (p[0] + j(0)) as f32,
                    (p[1] + j(1)) as f32,
                    (p[2] + j(2)) as f32,
                ]
            })
            .collect()
    }

    /// Test clouds: `scene` (noise 3 mm) or `extremes`: a third of the
    /// points in a copy of the scene 14 km from the origin (f32 spacing of
    /// 1-2 mm there), a third on an exact lattice of spacing 1/8 m on the
    /// ground (exact distance ties, exactly planar, pair features exactly
    /// zero), and a third exact duplicates of the others.
    pub fn case_cloud(data: &str, n: u64, seed: u64) -> Result<Vec<[f32; 3]>> {
        Ok(match data {
            "scene" | "random" => scene(n, seed, 0.003),
            "extremes" => {
                let far = scene(n.div_ceil(3), seed, 0.003);
                let side = 32u64;
                let mut out = Vec::with_capacity(n as usize);
                for i in 0..n {
                    let p = match i % 3 {
                        0 => {
                            let q = far[(i / 3) as usize];
                            [q[0] + 1.0e4, q[1] - 1.0e4, q[2] + 50.0]
                        }
                        1 => {
                            let c = (i / 3) % (side * side);
                            [(c % side) as f32 * 0.125, (c / side) as f32 * 0.125, 0.0]
                        }
                        _ => out[(i - 1 - (i / 3) % 2) as usize],
                    };
                    out.push(p);
                }
                out
            }
            other => {
                return Err(Error::InvalidArgument(format!(
                    "unknown FPFH case data '{other}'"
                )))
            }
        })
    }

    /// Squared distances within this relative amount are a tie (f32 may
    /// fuse a multiply-add on the device and not on the host).
    const TIE: f32 = 1e-5;

    fn near(a: f32, b: f32) -> bool {
        (a - b).abs() <= TIE * a.max(b).max(f32::MIN_POSITIVE)
    }

    /// The device's list of each point must be the reference's, except
    /// for points within rounding of the radius or of the k-th distance.
    fn check_lists(
        points: &[[f32; 3]],
        tree: &KdTree,
        got: &[Vec<u32>],
        radius: f32,
        max_nn: u32,
        what: &str,
    ) -> Option<String> {
        let want = neighbour_lists(tree, points, radius, max_nn);
        let k = max_nn as usize - 1;
        let r2 = radius * radius;
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            let wi: Vec<u32> = w.iter().map(|&(_, j)| j).collect();
            if *g == wi {
                continue;
            }
            let d2 = |j: u32| dist2(points[j as usize], points[i]);
            if g.len() > k || g.contains(&(i as u32)) {
                return Some(format!("{what} list of point {i}: {g:?} (k = {k})"));
            }
            for t in 1..g.len() {
                if d2(g[t]) < d2(g[t - 1]) && !near(d2(g[t]), d2(g[t - 1])) {
                    return Some(format!("{what} list of point {i} is not sorted: {g:?}"));
                }
            }
            let cut = if w.len() == k {
                w.last().map_or(r2, |l| l.0)
            } else {
                r2
            };
            let ok = |j: &u32| {
                let d = d2(*j);
                near(d, cut) || near(d, r2)
            };
            let extra = g.iter().filter(|j| !wi.contains(j));
            let missing = wi.iter().filter(|j| !g.contains(j));
            if let Some(j) = extra.chain(missing).find(|j| !ok(j)) {
                return Some(format!(
                    "{what} list of point {i}: gpu {g:?}, reference {wi:?}; point {j} at d2 {} is not a tie at the cut {cut}",
                    d2(*j)
                ));
            }
        }
        None
    }

    /// Whether a pair's votes may land differently in f32 and f64: a value
    /// within rounding of a bin edge (the α edges at ±π included: atan2's
    /// branch cut), a near-tie in which point carries the frame, or a
    /// nearly undefined frame. Margins are scaled by how ill-conditioned
    /// each feature is.
    fn ambiguous(p1: [f64; 3], n1: [f64; 3], p2: [f64; 3], n2: [f64; 3]) -> bool {
        const EPS: f64 = 1e-5;
        let dp = sub(p2, p1);
        let len = dot(dp, dp).sqrt();
        if len == 0.0 {
            return false; // exactly zero on both sides
        }
        let (c1, c2) = (dot(n1, dp) / len, dot(n2, dp) / len);
        if (c1.abs() - c2.abs()).abs() <= EPS {
            return true;
        }
        let (a, b, dp) = if c1.abs() < c2.abs() {
            (n2, n1, dp.map(|x| -x))
        } else {
            (n1, n2, dp)
        };
        let v = cross(dp, a);
        let sine = dot(v, v).sqrt() / len;
        if sine <= 1e-3 {
            return true;
        }
        let v = v.map(|x| x / (sine * len));
        let w = cross(a, v);
        let f = pair_features(p1, n1, p2, n2);
        let frame = EPS / sine;
        let edge = |x: f64, lo: f64, span: f64, margin: f64, wraps: bool| {
            let u = 11.0 * (x - lo) / span;
            let nearest = u.round();
            let interior = (1.0..=10.0).contains(&nearest) || wraps;
            interior && (u - nearest).abs() * span / 11.0 <= margin
        };
        let pi = std::f64::consts::PI;
        let hyp = dot(w, b).hypot(dot(a, b)).max(1e-12);
        edge(f[0], -pi, 2.0 * pi, 1e-4 + frame / hyp, true)
            || edge(f[1], -1.0, 2.0, frame, false)
            || edge(f[2], -1.0, 2.0, EPS, false)
    }

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&[
            "normal_radius",
            "normal_max_nn",
            "feature_radius",
            "feature_max_nn",
        ])?;
        let params = FpfhParams {
            normal_radius: case.f64_or("normal_radius", 0.25)? as f32,
            normal_max_nn: case.u32_or("normal_max_nn", 30)?,
            feature_radius: case.f64_or("feature_radius", 0.5)? as f32,
            feature_max_nn: case.u32_or("feature_max_nn", 100)?,
            viewpoint: VIEWPOINT,
        };
        check_params(&[], &params)?;
        let points = case_cloud(&case.data, case.n, case.seed)?;
        let n = points.len();
        let vp = params.viewpoint;
        let out = run_gpu(
            ctx,
            &points,
            (params.normal_radius, params.normal_max_nn),
            Some((params.feature_radius, params.feature_max_nn)),
            vp,
            true,
        )?;
        let st = out.stages.as_ref().expect("stages were asked for");
        let mut report = CaseReport {
            elements: case.n,
            compared: n as u64,
            // Extremes: points 1 km or more from the origin (f32 spacing of
            // 1e-4 m and worse) or exactly coinciding with another point.
            extreme_share: {
                let mut sorted = points.clone();
                sorted.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
                let dup: std::collections::HashSet<[u32; 3]> = sorted
                    .windows(2)
                    .filter(|w| w[0] == w[1])
                    .map(|w| w[0].map(f32::to_bits))
                    .collect();
                share_of(&points, |p| {
                    p.iter().any(|c| c.abs() >= 1e3) || dup.contains(&p.map(f32::to_bits))
                })
            },
            ..Default::default()
        };
        let fail = |m: String| -> Result<CaseReport> {
            Ok(CaseReport {
                mismatch: Some(m),
                ..report.clone()
            })
        };
        // Slot order is a permutation of the points.
        let mut point_slot = vec![u32::MAX; n];
        for (j, &i) in st.slot_point.iter().enumerate() {
            if i as usize >= n || point_slot[i as usize] != u32::MAX {
                return fail(format!("slot {j} names point {i} twice or out of range"));
            }
            point_slot[i as usize] = j as u32;
        }
        let in_points = |lists: &[u32], counts: &[u32], k: usize| -> Vec<Vec<u32>> {
            let mut out = vec![Vec::new(); n];
            for j in 0..n {
                out[st.slot_point[j] as usize] = (0..counts[j] as usize)
                    .map(|t| st.slot_point[lists[j * k + t] as usize])
                    .collect();
            }
            out
        };
        let normal_lists = in_points(&st.normal_lists, &st.normal_counts, st.normal_k);
        let feature_lists = in_points(&st.feature_lists, &st.feature_counts, st.feature_k);
        let tree = KdTree::new(&points);

        // 1. Neighbour lists.
        for (lists, radius, max_nn, what) in [
            (
                &normal_lists,
                params.normal_radius,
                params.normal_max_nn,
                "normal",
            ),
            (
                &feature_lists,
                params.feature_radius,
                params.feature_max_nn,
                "feature",
            ),
        ] {
            if let Some(m) = check_lists(&points, &tree, lists, radius, max_nn, what) {
                return fail(m);
            }
        }

        // 2. Normals, from the device's own lists.
        let mut gpu_normals: Vec<Option<[f32; 3]>> = vec![None; n];
        for i in 0..n {
            let g = st.normals[point_slot[i] as usize];
            if out.normals[i] != g {
                return fail(format!(
                    "point {i}: normal {:?} scattered as {:?}",
                    g, out.normals[i]
                ));
            }
            gpu_normals[i] = (g[3] > 0.0).then_some([g[0], g[1], g[2]]);
            let fit = normal_of(&points, i, &normal_lists[i], vp);
            let borderline = (0.5..=2.0).contains(&(fit.eigenvalues[1] / MIN_MIDDLE_EIGENVALUE));
            match (fit.normal, gpu_normals[i]) {
                (None, None) => {}
                (Some(w), Some(g)) => {
                    let g = to64(g);
                    let gap = (fit.eigenvalues[1] - fit.eigenvalues[0]).max(1e-12);
                    let tol = 1e-4 + 1e-6 / gap;
                    let c = dot(w, g);
                    let angle = dot(cross(w, g), cross(w, g)).sqrt();
                    let flipped = c < 0.0 && fit.facing.abs() <= 1e-4;
                    if angle > tol || (c < 0.0 && !flipped) {
                        return fail(format!(
                            "point {i}: normal {g:?} vs reference {w:?} ({angle:.2e} rad, tolerance {tol:.2e})"
                        ));
                    }
                }
                _ if borderline => {}
                (w, g) => {
                    return fail(format!(
                        "point {i}: normal {g:?} vs reference {w:?} (eigenvalues {:?})",
                        fit.eigenvalues
                    ))
                }
            }
        }

        // 3. SPFH votes, from the device's normals and lists.
        let mut spfh64 = vec![[0.0; DIM]; n];
        let mut pairs = vec![0u32; n];
        for i in 0..n {
            let j = point_slot[i] as usize;
            let (votes, want_pairs) = spfh_votes(&points, &gpu_normals, i, &feature_lists[i]);
            let got_pairs = st.spfh_pairs[j];
            if got_pairs != want_pairs {
                return fail(format!(
                    "point {i}: {got_pairs} SPFH pairs, reference {want_pairs}"
                ));
            }
            pairs[i] = got_pairs;
            let got = &st.spfh[j * DIM..(j + 1) * DIM];
            for b in 0..DIM {
                spfh64[i][b] = got[b] as f64;
            }
            if got_pairs == 0 {
                if got.iter().any(|&x| x != 0.0) {
                    return fail(format!("point {i}: SPFH {got:?} without pairs"));
                }
                continue;
            }
            let unit = 100.0 / got_pairs as f64;
            let got_votes: Vec<i64> = got
                .iter()
                .map(|&x| (x as f64 / unit).round() as i64)
                .collect();
            if let Some(b) = (0..DIM)
                .find(|&b| (got[b] as f64 - got_votes[b] as f64 * unit).abs() > 1e-4 * 100.0)
            {
                return fail(format!(
                    "point {i}: SPFH bin {b} = {} is not a whole number of votes of {unit}",
                    got[b]
                ));
            }
            let n1 = gpu_normals[i].map(to64).expect("pairs need a normal");
            let amb = feature_lists[i]
                .iter()
                .filter_map(|&q| gpu_normals[q as usize].map(|n2| (q, n2)))
                .filter(|&(q, n2)| {
                    ambiguous(to64(points[i]), n1, to64(points[q as usize]), to64(n2))
                })
                .count() as i64;
            for block in 0..3 {
                let moved: i64 = (block * BINS..(block + 1) * BINS)
                    .map(|b| (got_votes[b] - votes[b] as i64).abs())
                    .sum();
                if moved > 2 * amb {
                    return fail(format!(
                        "point {i}: SPFH block {block} differs by {moved} votes, {amb} ambiguous pairs (gpu {:?}, reference {:?})",
                        &got_votes[block * BINS..(block + 1) * BINS],
                        &votes[block * BINS..(block + 1) * BINS]
                    ));
                }
            }
        }

        // 4. FPFH, from the device's SPFH.
        let mut worst = 0.0f64;
        for i in 0..n {
            let list: Vec<(f32, u32)> = feature_lists[i]
                .iter()
                .map(|&q| (dist2(points[q as usize], points[i]), q))
                .collect();
            let want = fpfh_of(&spfh64, i, pairs[i], &list);
            let got = &out.descriptors[i * DIM..(i + 1) * DIM];
            for b in 0..DIM {
                let e = (got[b] as f64 - want[b]).abs();
                worst = worst.max(e);
                if e > FPFH_TOLERANCE {
                    return fail(format!(
                        "point {i} bin {b}: FPFH {} vs {} from the device's SPFH",
                        got[b], want[b]
                    ));
                }
            }
        }

        // 5. End to end against the reference from scratch. The stages
        // above bound each step; here f32 normals (1e-6 rad off the f64
        // ones) move the odd vote across a bin edge, which costs 2 * 100 /
        // pairs in L1 and spreads to the neighbours' FPFH. Measured mean L1
        // per point on llvmpipe: 0.05 at Open3D's radii, 1.1 with 11 pairs,
        // 2.7 with 7 pairs (of a mass of 600); a wrong weight or bin is
        // tens to hundreds.
        let reference = compute_features_reference(&points, &params)?;
        let got = features_of(&out);
        let mut valid_differs = 0;
        let mut sum_l1 = 0.0;
        for i in 0..n {
            if got.valid[i] != reference.valid[i] {
                valid_differs += 1;
                continue;
            }
            sum_l1 += got.descriptors[i]
                .iter()
                .zip(&reference.descriptors[i])
                .map(|(a, b)| (a - b).abs() as f64)
                .sum::<f64>();
        }
        let mean_l1 = sum_l1 / n.max(1) as f64;
        tracing::debug!(worst, valid_differs, mean_l1, "fpfh conformance");
        if valid_differs as f64 > END_TO_END_VALIDITY * n as f64 || mean_l1 > END_TO_END_MEAN_L1 {
            report.mismatch = Some(format!(
                "end to end: {valid_differs} of {n} points differ in validity from the reference (at most {END_TO_END_VALIDITY} of them may), mean L1 distance {mean_l1:.3} (at most {END_TO_END_MEAN_L1})"
            ));
        }
        Ok(report)
    }

    /// Largest |device − reference| of an FPFH bin computed from the same SPFH.
    const FPFH_TOLERANCE: f64 = 2e-3;
    /// End to end, the mean L1 distance of a descriptor to the reference's
    /// (1 % of a descriptor's mass of 600)...
    const END_TO_END_MEAN_L1: f64 = 6.0;
    /// ...and the share of points whose validity may differ.
    const END_TO_END_VALIDITY: f64 = 0.01;
}
