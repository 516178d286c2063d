//! Robust ICP on the device: host wrapper of `shaders/icp.wgsl`. Its CPU
//! reference is [`crate::lidar::icp::register_cpu`] (f64, k-d tree).
//!
//! One registration is one batch: the source and the map normals go up, then
//! `max_iterations` pairs of (accumulate, solve) dispatches are recorded
//! back to back, and only the final state (96 bytes: pose, iterations,
//! correspondences, RMSE, dropped directions) comes back, with one wait.
//! The solve kernel ends the loop by writing a zero workgroup count for the
//! next accumulate, an indirect dispatch, so the iterations after
//! convergence cost an empty dispatch each rather than a pass over the
//! points. Before this kernel each iteration uploaded its queries and read
//! its matches back (one wait per iteration, about ten per sweep).

use super::wgsl::icp::{Params, State, SOURCE};
use std::sync::Arc;

use glam::{DQuat, DVec3};

use super::voxel_grid::GpuVoxelGrid;
use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::gpu::{fold_workgroups, GpuContext, Vec4f, WorkgroupGrid};
use crate::lidar::icp::{IcpOptions, IcpResult, MIN_CORRESPONDENCES};

pub const SHADER: &str = super::wgsl::icp::NAME;
const WG: u64 = 64;
/// Words per workgroup in the partial sums (29 used).
const STRIDE: u64 = 32;
/// Bytes of `State`, the one readback of a registration.
const STATE_BYTES: u64 = std::mem::size_of::<State>() as u64;

const CONVERGED: u32 = 1;

fn kernel(ctx: &GpuContext, entry: &'static str) -> Result<Arc<crate::gpu::Kernel>> {
    ctx.kernel(SHADER, SOURCE, entry)
}

fn to_f32x4(v: DVec3, w: f32) -> [f32; 4] {
    [v.x as f32, v.y as f32, v.z as f32, w]
}

/// Register `source` (sensor frame) onto the map held by `grid`, from
/// `initial`; `normals` are the map's plane normals by map index (for
/// point-to-plane residuals), `None` for point-to-point everywhere. The
/// result follows [`crate::lidar::icp::register_cpu`]'s conventions.
pub fn register_gpu(
    grid: &GpuVoxelGrid,
    normals: Option<&[Option<DVec3>]>,
    source: &[DVec3],
    initial: Se3,
    max_distance: f64,
    kernel_scale: f64,
    options: &IcpOptions,
) -> Result<IcpResult> {
    grid.check_radius(max_distance as f32)?;
    if let Some(ns) = normals {
        if ns.len() != grid.len() {
            return Err(Error::InvalidArgument(format!(
                "{} normals for a map of {} points",
                ns.len(),
                grid.len()
            )));
        }
    }
    if let Some(i) = source.iter().position(|p| !p.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "source point {i} {:?} is not finite",
            source[i]
        )));
    }
    let ctx = grid.ctx();
    let n = source.len() as u64;
    let grid_dims = match fold_workgroups(
        n.div_ceil(WG),
        ctx.limits().max_compute_workgroups_per_dimension,
    )? {
        g if g.launched() == 0 => WorkgroupGrid { x: 0, y: 1 },
        g => g,
    };
    let groups = grid_dims.launched();
    let points: Vec<[f32; 4]> = source.iter().map(|&p| to_f32x4(p, 0.0)).collect();
    let source_buf = ctx.storage_buffer("icp source", (n * 16).max(16))?;
    ctx.write_bytes(&source_buf, 0, bytemuck::cast_slice(&points));
    let normal_rows: Vec<[f32; 4]> = match normals {
        Some(ns) => ns
            .iter()
            .map(|m| m.map_or([0.0; 4], |v| to_f32x4(v, 1.0)))
            .collect(),
        None => Vec::new(),
    };
    let normals_buf =
        ctx.storage_buffer("icp map normals", (normal_rows.len() as u64 * 16).max(16))?;
    ctx.write_bytes(&normals_buf, 0, bytemuck::cast_slice(&normal_rows));
    let partials = ctx.storage_buffer("icp partial sums", groups.max(1) * STRIDE * 4)?;
    let state = ctx.storage_buffer("icp state", STATE_BYTES)?;
    let start = State {
        rotation: Vec4f([
            initial.rotation.x as f32,
            initial.rotation.y as f32,
            initial.rotation.z as f32,
            initial.rotation.w as f32,
        ]),
        translation: Vec4f(to_f32x4(initial.translation, 0.0)),
        delta_rotation: Vec4f([0.0, 0.0, 0.0, 1.0]),
        ..State::default()
    };
    ctx.write_bytes(&state, 0, bytemuck::bytes_of(&start));
    let next_groups = ctx.storage_buffer("icp next groups", 12)?;
    ctx.write_words(&next_groups, 0, &[grid_dims.x, grid_dims.y, 1]);

    let params = Params {
        n: n as u32,
        table_mask: grid.table_mask(),
        groups_x: grid_dims.x,
        groups_y: grid_dims.y,
        inv_voxel: 1.0 / grid.voxel(),
        max_dist2: (max_distance * max_distance) as f32,
        kernel: kernel_scale as f32,
        degeneracy_ratio: options.degeneracy_ratio as f32,
        convergence: options.convergence as f32,
        max_iterations: options.max_iterations as u32,
        point_to_plane: normals.is_some() as u32,
        min_correspondences: MIN_CORRESPONDENCES as u32,
    };
    let accumulate = kernel(ctx, "accumulate")?;
    let solve = kernel(ctx, "solve")?;
    let [grid_points, grid_index, grid_cells] = grid.search_bindings();
    let accumulate_bindings = [
        source_buf.as_entire_binding(),
        grid_points,
        grid_index,
        grid_cells,
        normals_buf.as_entire_binding(),
        state.as_entire_binding(),
        partials.as_entire_binding(),
    ];
    let accumulate_bytes: u64 = accumulate_bindings.iter().map(binding_bytes).sum();
    let solve_bindings = [
        partials.as_entire_binding(),
        state.as_entire_binding(),
        next_groups.as_entire_binding(),
    ];
    let mut batch = ctx.batch("icp");
    for _ in 0..options.max_iterations {
        batch.dispatch_indirect(&accumulate, &params, &accumulate_bindings, &next_groups, 0)?;
        batch.dispatch(
            &solve,
            &params,
            &solve_bindings,
            WorkgroupGrid { x: 1, y: 1 },
        )?;
    }
    let slot = batch.read(&state, 0, STATE_BYTES);
    let back = batch.finish()?;
    let end: State = bytemuck::pod_read_unaligned(back.bytes(slot));
    // Every iteration ran one accumulate pass; account its work now.
    let ran = end.iterations as u64;
    ctx.traffic_counters()
        .indirect_work(ran, groups, accumulate_bytes);
    let [x, y, z, w] = end.delta_rotation.0.map(f64::from);
    let delta = DQuat::from_xyzw(x, y, z, w);
    let [tx, ty, tz, _] = end.delta_translation.0.map(f64::from);
    let pose = if options.max_iterations == 0
        || delta == DQuat::IDENTITY && tx == 0.0 && ty == 0.0 && tz == 0.0
    {
        initial
    } else {
        Se3::new(
            (delta.normalize() * initial.rotation).normalize(),
            initial.translation + DVec3::new(tx, ty, tz),
        )
    };
    Ok(IcpResult {
        pose,
        iterations: end.iterations as usize,
        correspondences: end.correspondences as usize,
        rmse: if end.correspondences == 0 || end.rmse >= 3.0e38 {
            f64::INFINITY
        } else {
            end.rmse as f64
        },
        degenerate_directions: end.degenerate as usize,
        degenerate_axes: end.degenerate_axes as u8,
        converged: end.done == CONVERGED,
    })
}

fn binding_bytes(r: &wgpu::BindingResource<'_>) -> u64 {
    match r {
        wgpu::BindingResource::Buffer(b) => b.size.map_or(b.buffer.size() - b.offset, |s| s.get()),
        _ => 0,
    }
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/icp.toml`), built only
/// with the `conformance` feature, which the tests and benches turn on: the
/// release binary carries no test harness.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::geometry::kdtree::KdTree;
    use crate::kernels::conformance::{random_words, share_of, CaseReport, CaseSpec};
    use crate::kernels::voxel_grid::NeighbourIndex;
    use crate::lidar::icp::{register_cpu, MapView};

    /// An axis-aligned rectangle: `axis` is its normal's axis, at `at` along it,
    /// spanning `lo..hi` on the other two axes (in x, y, z order).
    struct Face {
        axis: usize,
        at: f64,
        lo: [f64; 2],
        hi: [f64; 2],
    }

    impl Face {
        fn area(&self) -> f64 {
            (self.hi[0] - self.lo[0]) * (self.hi[1] - self.lo[1])
        }

        fn point(&self, u: f64, v: f64) -> DVec3 {
            let (a, b) = ([1, 2, 0][self.axis], [2, 0, 1][self.axis]);
            let (a, b) = (a.min(b), a.max(b));
            let mut p = [0.0; 3];
            p[self.axis] = self.at;
            p[a] = self.lo[0] + u * (self.hi[0] - self.lo[0]);
            p[b] = self.lo[1] + v * (self.hi[1] - self.lo[1]);
            DVec3::from_array(p)
        }

        fn normal(&self) -> DVec3 {
            let mut n = [0.0; 3];
            n[self.axis] = 1.0;
            DVec3::from_array(n)
        }
    }

    /// Test scenes: `room` (walls, floor, ceiling and three pillars: every
    /// direction constrained) or `corridor` (two long walls and a floor: the
    /// direction along it is not).
    fn scene(kind: &str) -> Result<Vec<Face>> {
        let f = |axis, at, lo, hi| Face { axis, at, lo, hi };
        Ok(match kind {
            "room" => {
                let mut faces = vec![
                    f(2, 0.0, [-10.0, -6.0], [10.0, 6.0]),
                    f(2, 4.0, [-10.0, -6.0], [10.0, 6.0]),
                    f(0, -10.0, [-6.0, 0.0], [6.0, 4.0]),
                    f(0, 10.0, [-6.0, 0.0], [6.0, 4.0]),
                    f(1, -6.0, [-10.0, 0.0], [10.0, 4.0]),
                    f(1, 6.0, [-10.0, 0.0], [10.0, 4.0]),
                ];
                for (x, y) in [(3.0, 2.0), (-4.0, -1.0), (6.0, -3.0)] {
                    faces.push(f(0, x - 0.3, [y - 0.3, 0.0], [y + 0.3, 4.0]));
                    faces.push(f(0, x + 0.3, [y - 0.3, 0.0], [y + 0.3, 4.0]));
                    faces.push(f(1, y - 0.3, [x - 0.3, 0.0], [x + 0.3, 4.0]));
                    faces.push(f(1, y + 0.3, [x - 0.3, 0.0], [x + 0.3, 4.0]));
                }
                faces
            }
            "corridor" => vec![
                f(2, 0.0, [-40.0, -2.0], [40.0, 2.0]),
                f(1, -2.0, [-40.0, 0.0], [40.0, 3.0]),
                f(1, 2.0, [-40.0, 0.0], [40.0, 3.0]),
            ],
            other => {
                return Err(Error::InvalidArgument(format!(
                    "unknown ICP scene '{other}'"
                )))
            }
        })
    }

    /// `n` points drawn on the faces by area, with their normals, jittered by
    /// up to `noise` metres along each axis.
    fn sample(faces: &[Face], n: u64, seed: u64, noise: f64) -> (Vec<DVec3>, Vec<DVec3>) {
        let total: f64 = faces.iter().map(Face::area).sum();
        let w = random_words(4 * n, seed);
        let unit = |x: u32| x as f64 / 4_294_967_296.0;
        let mut points = Vec::with_capacity(n as usize);
        let mut normals = Vec::with_capacity(n as usize);
        for i in 0..n as usize {
            let mut pick = unit(w[4 * i]) * total;
            let face = faces
                .iter()
                .find(|f| {
                    pick -= f.area();
                    pick < 0.0
                })
                .unwrap_or(&faces[faces.len() - 1]);
            let jitter = noise * (unit(w[4 * i + 3]) - 0.5) * 2.0;
            let p = face.point(unit(w[4 * i + 1]), unit(w[4 * i + 2])) + face.normal() * jitter;
            points.push(p);
            normals.push(face.normal());
        }
        (points, normals)
    }

    /// Cases: a map of `map` points and `n` source points drawn separately from
    /// the same scene (so no source point is a map point), seen from a sensor
    /// at `truth`; `data = "extremes"` moves the world 2 km from the origin and
    /// lays the source exactly on map points (zero residuals). GPU and CPU
    /// reference must agree on the pose (within `pose_tolerance_m` and
    /// `rotation_tolerance_rad`), the dropped directions, whether it converged,
    /// and (within f32 rounding at the distance threshold) the iterations and
    /// correspondences.
    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&[
            "map",
            "scene",
            "point_to_plane",
            "iterations",
            "pose_tolerance_m",
            "rotation_tolerance_rad",
        ])?;
        let faces = scene(case.str_or("scene", "room")?)?;
        let n_map = case.u32_or("map", 20_000)? as u64;
        let iterations = case.u32_or("iterations", 50)? as usize;
        let point_to_plane = case.u32_or("point_to_plane", 1)? != 0;
        let tol_m = case.f64_or("pose_tolerance_m", 1e-5)?;
        let tol_rad = case.f64_or("rotation_tolerance_rad", 1e-5)?;
        let offset = match case.data.as_str() {
            "extremes" => DVec3::new(2000.0, -2000.0, 50.0),
            "random" => DVec3::ZERO,
            other => {
                return Err(Error::InvalidArgument(format!(
                    "unknown ICP case data '{other}'"
                )))
            }
        };
        let (mut map, map_normals) = sample(&faces, n_map, case.seed, 0.005);
        let (mut world_source, _) = sample(&faces, case.n, case.seed ^ 0x1c9, 0.005);
        if case.data == "extremes" {
            for (i, p) in world_source.iter_mut().enumerate() {
                *p = map[i % map.len().max(1)];
            }
        }
        for p in map.iter_mut().chain(world_source.iter_mut()) {
            *p += offset;
        }
        let truth = Se3::new(
            DQuat::from_rotation_z(2f64.to_radians()) * DQuat::from_rotation_x(0.01),
            offset + DVec3::new(0.3, -0.2, 1.5),
        );
        let source: Vec<DVec3> = world_source
            .iter()
            .map(|&p| truth.inverse().transform_point(p))
            .collect();
        let initial = Se3::new(DQuat::IDENTITY, offset + DVec3::new(0.0, 0.0, 1.5));
        let map_f32: Vec<[f32; 3]> = map.iter().map(|p| p.as_vec3().to_array()).collect();
        let normals: Vec<Option<DVec3>> = map_normals.into_iter().map(Some).collect();
        let normals = point_to_plane.then_some(normals.as_slice());
        let (max_distance, kernel_scale) = (1.0, 0.1);
        let options = IcpOptions {
            max_iterations: iterations,
            ..Default::default()
        };
        let grid = GpuVoxelGrid::build(ctx, &map_f32, max_distance as f32)?;
        let got = register_gpu(
            &grid,
            normals,
            &source,
            initial,
            max_distance,
            kernel_scale,
            &options,
        )?;
        let tree = NeighbourIndex::Cpu {
            tree: KdTree::new(&map_f32),
            voxel: max_distance as f32,
        };
        let view = MapView {
            index: &tree,
            points: &map,
            normals,
        };
        let want = register_cpu(
            &view,
            &source,
            initial,
            max_distance,
            kernel_scale,
            &options,
        )?;
        let mut report = CaseReport {
            elements: case.n,
            compared: 1,
            // Extremes: source points 1 km or more from the origin (f32
            // spacing of 1e-4 m there), here on map points (zero residuals).
            extreme_share: share_of(&world_source, |p| p.length() >= 1e3),
            ..Default::default()
        };
        let d = got.pose.inverse() * want.pose;
        // The angle from the quaternion's vector part: acos near 1 rounds to 0.
        let (dt, dr) = (d.translation.length(), 2.0 * d.rotation.xyz().length());
        let matches_slack = want.correspondences / 500 + 1;
        report.mismatch = if dt > tol_m || dr > tol_rad {
            Some(format!(
                "pose differs by {dt:.2e} m, {dr:.2e} rad (gpu {got:?}, reference {want:?})"
            ))
        } else if (got.degenerate_directions, got.degenerate_axes)
            != (want.degenerate_directions, want.degenerate_axes)
        {
            Some(format!(
                "gpu dropped {} directions ({}), reference {} ({})",
                got.degenerate_directions,
                crate::lidar::icp::axis_names(got.degenerate_axes),
                want.degenerate_directions,
                crate::lidar::icp::axis_names(want.degenerate_axes)
            ))
        } else if got.converged != want.converged || got.iterations.abs_diff(want.iterations) > 1 {
            Some(format!(
                "gpu {} iterations (converged {}), reference {} ({})",
                got.iterations, got.converged, want.iterations, want.converged
            ))
        } else if got.correspondences.abs_diff(want.correspondences) > matches_slack {
            Some(format!(
                "gpu {} correspondences, reference {}",
                got.correspondences, want.correspondences
            ))
        } else {
            None
        };
        Ok(report)
    }
}
