#![allow(clippy::needless_range_loop)] // 6x6 normal equations read best indexed

//! Point-to-point / point-to-plane ICP with a robust (Geman-McClure) kernel,
//! solved by Gauss-Newton on SE(3). Correspondences are each source point's
//! nearest map point within `max_distance`, from a [`NeighbourIndex`].
//!
//! On the GPU the whole registration runs on the device
//! ([`crate::kernels::icp`]: nearest neighbour, normal equations, reduction,
//! solve and pose update per iteration, one wait per call); this module is
//! its CPU path and the reference it is checked against.
//!
//! The increment rotates about the sensor's current position, not the world
//! origin: `R <- exp(w) R`, `t <- t + v`. Rotations about the origin would
//! couple rotation and translation ever more strongly as the vehicle drives
//! away from it (a lever arm of hundreds of metres), which both hurts the
//! conditioning the degeneracy test reads and costs f32 precision on the
//! device.
//!
//! Directions the correspondences do not constrain (a flat plane, a corridor)
//! are detected from the normal equations' eigenvalues and left unchanged,
//! so the initial guess (the motion prior) holds there instead of drifting.

use glam::{DQuat, DVec3};

use crate::error::Result;
use crate::geometry::pose::Se3;
use crate::kernels::voxel_grid::{NeighbourIndex, NONE};
use crate::linalg::{solve_well_conditioned, Mat6, Vec6};

#[derive(Debug, Clone, Copy)]
pub struct IcpOptions {
    pub max_iterations: usize,
    /// Stop when the update is below this (radians + metres).
    pub convergence: f64,
    /// Eigenvalues below this fraction of the largest count as unconstrained.
    pub degeneracy_ratio: f64,
}

impl Default for IcpOptions {
    fn default() -> Self {
        IcpOptions {
            max_iterations: 50,
            convergence: 1e-4,
            degeneracy_ratio: 1e-4,
        }
    }
}

#[derive(Debug, Clone, Copy)]
pub struct IcpResult {
    pub pose: Se3,
    pub iterations: usize,
    pub correspondences: usize,
    /// RMS of the correspondence distances at the solution, metres.
    pub rmse: f64,
    /// The most directions left to the prior in any iteration.
    pub degenerate_directions: usize,
    /// Which unknowns those directions were dominated by, over all
    /// iterations: bit k for unknown k of [rx, ry, rz, tx, ty, tz] (world
    /// axes, rotations about the sensor). See [`axis_names`].
    pub degenerate_axes: u8,
    pub converged: bool,
}

/// The unknowns a [`IcpResult::degenerate_axes`] mask names, e.g. "tx+ty".
pub fn axis_names(mask: u8) -> String {
    const NAMES: [&str; 6] = ["rx", "ry", "rz", "tx", "ty", "tz"];
    let names: Vec<&str> = (0..6)
        .filter(|k| mask & (1 << k) != 0)
        .map(|k| NAMES[k])
        .collect();
    names.join("+")
}

/// Fewer correspondences than this end the registration (the prior holds).
pub const MIN_CORRESPONDENCES: usize = 10;

/// Apply an increment [rotation vector, translation] about the sensor
/// position: `R <- exp(w) R`, `t <- t + v` (see the module notes).
pub fn apply_increment(pose: &Se3, xi: &Vec6) -> Se3 {
    let w = DVec3::new(xi[0], xi[1], xi[2]);
    Se3::new(
        (DQuat::from_scaled_axis(w) * pose.rotation).normalize(),
        pose.translation + DVec3::new(xi[3], xi[4], xi[5]),
    )
}

/// The map side of a registration: its points, their neighbour index, and
/// (for point-to-plane) each point's plane normal where it has one.
pub struct MapView<'a> {
    pub index: &'a NeighbourIndex,
    pub points: &'a [DVec3],
    pub normals: Option<&'a [Option<DVec3>]>,
}

/// One linearisation: the robust-weighted normal equations `JᵀWJ`, `JᵀWr`
/// over the matched points, with their squared residuals and count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalEquations {
    pub jtj: Mat6,
    pub jtr: Vec6,
    pub sse: f64,
    pub count: usize,
}

/// The normal equations at `pose`, given each moved source point's nearest
/// map point (`NONE`: unmatched). Rows are d(residual)/d(increment) for the
/// increment of [`apply_increment`]: with `q = p - t`, `[-[q]x | I]` for
/// point-to-point, `[q x n, n]` for point-to-plane.
pub fn normal_equations(
    pose: &Se3,
    moved: &[DVec3],
    nearest: &[u32],
    map: &[DVec3],
    normals: Option<&[Option<DVec3>]>,
    kernel: f64,
) -> NormalEquations {
    let mut eq = NormalEquations {
        jtj: [[0.0; 6]; 6],
        jtr: [0.0; 6],
        sse: 0.0,
        count: 0,
    };
    let k2 = kernel * kernel;
    let mut add = |row: &[f64; 6], res: f64, w: f64| {
        for a in 0..6 {
            for b in a..6 {
                eq.jtj[a][b] += w * row[a] * row[b];
            }
            eq.jtr[a] += w * row[a] * res;
        }
    };
    let mut sse = 0.0;
    let mut count = 0;
    for (p, &j) in moved.iter().zip(nearest) {
        if j == NONE {
            continue;
        }
        let r = *p - map[j as usize];
        let q = *p - pose.translation;
        let normal = normals.and_then(|ns| ns[j as usize]);
        // Point-to-plane where the map is locally planar (one residual
        // along the normal), point-to-point elsewhere (three residuals).
        match normal {
            Some(n) => {
                let c = q.cross(n);
                let res = n.dot(r);
                let r2 = res * res;
                let w = k2 / ((kernel + r2) * (kernel + r2));
                add(&[c.x, c.y, c.z, n.x, n.y, n.z], res, w);
                sse += r2;
            }
            None => {
                let r2 = r.length_squared();
                let w = k2 / ((kernel + r2) * (kernel + r2));
                add(&[0.0, q.z, -q.y, 1.0, 0.0, 0.0], r.x, w);
                add(&[-q.z, 0.0, q.x, 0.0, 1.0, 0.0], r.y, w);
                add(&[q.y, -q.x, 0.0, 0.0, 0.0, 1.0], r.z, w);
                sse += r2;
            }
        }
        count += 1;
    }
    for a in 0..6 {
        for b in 0..a {
            eq.jtj[a][b] = eq.jtj[b][a];
        }
    }
    eq.sse = sse;
    eq.count = count;
    eq
}

/// Register `source` (sensor frame) onto the map, starting from `initial`.
/// On a GPU index the whole loop runs on the device with one wait.
pub fn register(
    view: &MapView<'_>,
    source: &[DVec3],
    initial: Se3,
    max_distance: f64,
    kernel: f64,
    options: &IcpOptions,
) -> Result<IcpResult> {
    match view.index {
        NeighbourIndex::Gpu(grid) => crate::kernels::icp::register_gpu(
            grid,
            view.normals,
            source,
            initial,
            max_distance,
            kernel,
            options,
        ),
        NeighbourIndex::Cpu { .. } => {
            register_cpu(view, source, initial, max_distance, kernel, options)
        }
    }
}

/// The CPU path, and the reference of the `icp` kernel.
pub fn register_cpu(
    view: &MapView<'_>,
    source: &[DVec3],
    initial: Se3,
    max_distance: f64,
    kernel: f64,
    options: &IcpOptions,
) -> Result<IcpResult> {
    let nearest = |queries: &[[f32; 3]]| -> Result<Vec<u32>> {
        Ok(view.index.knn(queries, 1, max_distance as f32)?.index)
    };
    register_cpu_with(
        &nearest,
        view.points,
        view.normals,
        source,
        initial,
        max_distance,
        kernel,
        options,
    )
}

/// A nearest-neighbour search over a map: each query's nearest point.
pub type NearestFn<'a> = dyn Fn(&[[f32; 3]]) -> Result<Vec<u32>> + 'a;

/// [`register_cpu`] with another nearest-neighbour search: `nearest` gives
/// each query's nearest map point within `max_distance` (`NONE` if none),
/// as the [`NeighbourIndex`] would, so the result is the same wherever it
/// agrees with the index (odometry on the CPU searches its voxel map,
/// [`super::voxel_map::NearestInMap`], and builds no tree).
#[allow(clippy::too_many_arguments)]
pub fn register_cpu_with(
    nearest: &NearestFn<'_>,
    points: &[DVec3],
    normals: Option<&[Option<DVec3>]>,
    source: &[DVec3],
    initial: Se3,
    max_distance: f64,
    kernel: f64,
    options: &IcpOptions,
) -> Result<IcpResult> {
    let _ = max_distance; // the search's radius; `nearest` applies it
    let mut pose = initial;
    let mut result = IcpResult {
        pose,
        iterations: 0,
        correspondences: 0,
        rmse: f64::INFINITY,
        degenerate_directions: 0,
        degenerate_axes: 0,
        converged: false,
    };
    for it in 0..options.max_iterations {
        let moved: Vec<DVec3> = source.iter().map(|&p| pose.transform_point(p)).collect();
        let queries: Vec<[f32; 3]> = moved.iter().map(|p| p.as_vec3().to_array()).collect();
        let nn = nearest(&queries)?;
        let eq = normal_equations(&pose, &moved, &nn, points, normals, kernel);
        result.iterations = it + 1;
        result.correspondences = eq.count;
        result.rmse = if eq.count > 0 {
            (eq.sse / eq.count as f64).sqrt()
        } else {
            f64::INFINITY
        };
        if eq.count < MIN_CORRESPONDENCES {
            break; // too few matches: keep the prior
        }
        let neg: Vec6 = eq.jtr.map(|v| -v);
        let solved = solve_well_conditioned(&eq.jtj, &neg, options.degeneracy_ratio);
        let dx = solved.x;
        result.degenerate_directions = result.degenerate_directions.max(solved.dropped);
        // Six unknowns: the mask has bits 0..6 only, so it fits the u8.
        result.degenerate_axes |= solved.dropped_axes as u8;
        pose = apply_increment(&pose, &dx);
        result.pose = pose;
        let step: f64 = dx.iter().map(|v| v * v).sum::<f64>().sqrt();
        if step < options.convergence {
            result.converged = true;
            break;
        }
    }
    Ok(result)
}
