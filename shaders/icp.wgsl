// Robust ICP on the device: the whole Gauss-Newton loop of one
// registration, recorded as `max_iterations` pairs of dispatches with no
// host wait in between (host: src/kernels/icp.rs).
//
//   accumulate : each source point moved by the current pose, its nearest map
//                point in the voxel grid (shaders/voxel_grid.wgsl's layout),
//                its robust-weighted rows of the normal equations; one
//                workgroup's sums into `partials` (29 values per group)
//   solve      : one workgroup sums the partials, then one invocation solves
//                the 6x6 system in the eigen basis (cyclic Jacobi), drops the
//                directions the geometry does not constrain, updates the pose
//                and decides whether to go on; when it stops it zeroes the
//                next accumulate's indirect workgroup count, so the remaining
//                recorded iterations cost an empty dispatch each.
//
// The increment rotates about the sensor position (R <- exp(w) R, t <- t + v),
// so the Jacobian uses q = p - t: lever arms stay within the sensor's range
// however far the vehicle has driven, which keeps f32 sums well conditioned.
// The CPU reference is omnisplat::lidar::icp::register_cpu (f64).

const WG: u32 = 64u;
const VALUES: u32 = 29u;   // 21 (JtJ upper triangle) + 6 (Jtr) + sse + count
const STRIDE: u32 = 32u;   // words per group in `partials`
const NONE: u32 = 0xffffffffu;

struct Params {
    n: u32,                // source points
    table_mask: u32,       // grid hash table size - 1
    groups_x: u32,         // accumulate's grid (folded over two dimensions)
    groups_y: u32,
    inv_voxel: f32,        // 1 / grid voxel (the grid's voxel is >= max distance)
    max_dist2: f32,        // correspondence distance, squared
    kernel: f32,           // Geman-McClure scale
    degeneracy_ratio: f32, // eigenvalues below ratio * largest are dropped
    convergence: f32,      // stop when |increment| is below this
    max_iterations: u32,
    point_to_plane: u32,   // 1: use the map normals where they exist
    min_correspondences: u32,
}

// Pose and progress; 24 words. done: 0 running, 1 converged, 2 stopped
// (too few correspondences or out of iterations). The host reads the
// increments composed since the initial pose and applies them in f64, so a
// registration that never steps returns its initial pose exactly.
struct State {
    rotation: vec4<f32>,          // current pose: unit quaternion, xyzw
    translation: vec4<f32>,       // current pose: xyz
    delta_rotation: vec4<f32>,    // rotation = delta_rotation * initial rotation
    delta_translation: vec4<f32>, // translation = initial translation + delta_translation
    iterations: u32,
    correspondences: u32,
    degenerate: u32,
    done: u32,
    rmse: f32,
    step: f32,
    degenerate_axes: u32, // bit k: a dropped eigenvector dominated by unknown k (OR over iterations)
    _pad0: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> source: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> grid_points: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> grid_index: array<u32>;
@group(0) @binding(4) var<storage, read> grid_cells: array<u32>;
@group(0) @binding(5) var<storage, read> normals: array<vec4<f32>>; // by map index; w = 1: planar
@group(0) @binding(6) var<storage, read> state_in: State;
@group(0) @binding(7) var<storage, read_write> partials: array<f32>;
// solve
@group(0) @binding(8) var<storage, read> partials_in: array<f32>;
@group(0) @binding(9) var<storage, read_write> state: State;
@group(0) @binding(10) var<storage, read_write> next_groups: array<u32>; // indirect x, y, z

var<workgroup> sums: array<f32, 1856>; // VALUES * WG

// Slot in grid order of the nearest point within the correspondence
// distance, ties broken by map index (the k-d tree's order); NONE if none.
// A slot two neighbour voxels share is scanned twice, which cannot change a
// minimum, so no visited list is kept.
fn nearest(q: vec3<f32>) -> u32 {
    var best = NONE;
    var best_d2 = params.max_dist2;
    var best_index = NONE;
    let centre = voxel_of(q, params.inv_voxel);
    for (var dz = -1; dz <= 1; dz = dz + 1) {
        for (var dy = -1; dy <= 1; dy = dy + 1) {
            for (var dx = -1; dx <= 1; dx = dx + 1) {
                let s = voxel_slot(centre + vec3<i32>(dx, dy, dz), params.table_mask);
                let end = grid_cells[2u * s + 1u];
                for (var j = grid_cells[2u * s]; j < end; j = j + 1u) {
                    let d = grid_points[j].xyz - q;
                    let d2 = dot(d, d);
                    let idx = grid_index[j];
                    if d2 < best_d2 || (d2 == best_d2 && idx < best_index) {
                        best = j;
                        best_d2 = d2;
                        best_index = idx;
                    }
                }
            }
        }
    }
    return best;
}

fn rotate(q: vec4<f32>, v: vec3<f32>) -> vec3<f32> {
    let t = 2.0 * cross(q.xyz, v);
    return v + q.w * t + cross(q.xyz, t);
}

// Add w * row rowᵀ and w * row * res to the 27 normal-equation values.
fn add_row(v: ptr<function, array<f32, 29>>, row: array<f32, 6>, res: f32, w: f32) {
    var k = 0u;
    for (var a = 0u; a < 6u; a = a + 1u) {
        for (var b = a; b < 6u; b = b + 1u) {
            (*v)[k] = (*v)[k] + w * row[a] * row[b];
            k = k + 1u;
        }
        (*v)[21u + a] = (*v)[21u + a] + w * row[a] * res;
    }
}

@compute @workgroup_size(64)
fn accumulate(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let group = workgroup_from_folded(wid, nwg);
    let i = group * WG + lid;
    var v: array<f32, 29>;
    for (var c = 0u; c < VALUES; c = c + 1u) {
        v[c] = 0.0;
    }
    // No early return: every invocation takes part in the reduction below.
    if i < params.n {
        let t = state_in.translation.xyz;
        let p = rotate(state_in.rotation, source[i].xyz) + t;
        let hit = nearest(p);
        if hit != NONE {
            let r = p - grid_points[hit].xyz;
            let q = p - t;
            let nm = normals[grid_index[hit]];
            let k = params.kernel;
            if params.point_to_plane != 0u && nm.w > 0.5 {
                let n = nm.xyz;
                let c = cross(q, n);
                let res = dot(n, r);
                let r2 = res * res;
                let w = k * k / ((k + r2) * (k + r2));
                add_row(&v, array<f32, 6>(c.x, c.y, c.z, n.x, n.y, n.z), res, w);
                v[27] = r2;
            } else {
                let r2 = dot(r, r);
                let w = k * k / ((k + r2) * (k + r2));
                add_row(&v, array<f32, 6>(0.0, q.z, -q.y, 1.0, 0.0, 0.0), r.x, w);
                add_row(&v, array<f32, 6>(-q.z, 0.0, q.x, 0.0, 1.0, 0.0), r.y, w);
                add_row(&v, array<f32, 6>(q.y, -q.x, 0.0, 0.0, 0.0, 1.0), r.z, w);
                v[27] = r2;
            }
            v[28] = 1.0;
        }
    }
    sum_workgroup(lid, v);
    if lid == 0u {
        for (var c = 0u; c < VALUES; c = c + 1u) {
            partials[group * STRIDE + c] = sums[c * WG];
        }
    }
}

// Tree-sum each invocation's `v` over the workgroup: value c's total ends
// in sums[c * WG]. Call from uniform control flow (it has barriers).
fn sum_workgroup(lid: u32, v: array<f32, 29>) {
    for (var c = 0u; c < VALUES; c = c + 1u) {
        sums[c * WG + lid] = v[c];
    }
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if lid < s {
            for (var c = 0u; c < VALUES; c = c + 1u) {
                sums[c * WG + lid] = sums[c * WG + lid] + sums[c * WG + lid + s];
            }
        }
        workgroupBarrier();
    }
}

// Index of (a, b), a <= b, in the packed upper triangle.
fn upper(a: u32, b: u32) -> u32 {
    return a * 6u - a * (a + 1u) / 2u + b;
}

fn quat_mul(a: vec4<f32>, b: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(
        a.w * b.xyz + b.w * a.xyz + cross(a.xyz, b.xyz),
        a.w * b.w - dot(a.xyz, b.xyz),
    );
}

fn quat_exp(w: vec3<f32>) -> vec4<f32> {
    let angle = length(w);
    if angle < 1e-8 {
        return normalize(vec4<f32>(0.5 * w, 1.0));
    }
    return vec4<f32>(w * (sin(0.5 * angle) / angle), cos(0.5 * angle));
}

fn stop(how: u32) {
    state.done = how;
    next_groups[0] = 0u;
    next_groups[1] = 1u;
    next_groups[2] = 1u;
}

// One Gauss-Newton step from the summed normal equations (invocation 0).
fn step(total: array<f32, 29>) {
    state.iterations = state.iterations + 1u;
    let count = u32(total[28]);
    state.correspondences = count;
    state.rmse = select(3.4e38, sqrt(total[27] / max(total[28], 1.0)), count > 0u);
    if count < params.min_correspondences {
        stop(2u);
        return;
    }
    // Symmetric A = JtJ, b = -Jtr; eigenvectors accumulate in the columns of e.
    var m: array<array<f32, 6>, 6>;
    var e: array<array<f32, 6>, 6>;
    var b: array<f32, 6>;
    for (var r = 0u; r < 6u; r = r + 1u) {
        for (var c = 0u; c < 6u; c = c + 1u) {
            m[r][c] = total[upper(min(r, c), max(r, c))];
            e[r][c] = select(0.0, 1.0, r == c);
        }
        b[r] = -total[21u + r];
    }
    // Cyclic Jacobi; six-by-six converges in well under 12 sweeps.
    for (var sweep = 0u; sweep < 12u; sweep = sweep + 1u) {
        var off = 0.0;
        var diag = 0.0;
        for (var r = 0u; r < 6u; r = r + 1u) {
            diag = diag + m[r][r] * m[r][r];
            for (var c = r + 1u; c < 6u; c = c + 1u) {
                off = off + m[r][c] * m[r][c];
            }
        }
        if off <= 1e-14 * diag {
            break;
        }
        for (var p = 0u; p < 6u; p = p + 1u) {
            for (var q = p + 1u; q < 6u; q = q + 1u) {
                let apq = m[p][q];
                if abs(apq) <= 1e-30 {
                    continue;
                }
                let theta = (m[q][q] - m[p][p]) / (2.0 * apq);
                var t = 1.0;
                if abs(theta) > 1e18 {
                    t = 0.5 / theta;
                } else if theta != 0.0 {
                    t = sign(theta) / (abs(theta) + sqrt(theta * theta + 1.0));
                }
                let cs = 1.0 / sqrt(t * t + 1.0);
                let sn = t * cs;
                for (var k = 0u; k < 6u; k = k + 1u) {
                    let mkp = m[k][p];
                    let mkq = m[k][q];
                    m[k][p] = cs * mkp - sn * mkq;
                    m[k][q] = sn * mkp + cs * mkq;
                }
                for (var k = 0u; k < 6u; k = k + 1u) {
                    let mpk = m[p][k];
                    let mqk = m[q][k];
                    m[p][k] = cs * mpk - sn * mqk;
                    m[q][k] = sn * mpk + cs * mqk;
                }
                for (var k = 0u; k < 6u; k = k + 1u) {
                    let ekp = e[k][p];
                    let ekq = e[k][q];
                    e[k][p] = cs * ekp - sn * ekq;
                    e[k][q] = sn * ekp + cs * ekq;
                }
            }
        }
    }
    var largest = 1e-30;
    for (var k = 0u; k < 6u; k = k + 1u) {
        largest = max(largest, m[k][k]);
    }
    var x = array<f32, 6>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    var dropped = 0u;
    for (var k = 0u; k < 6u; k = k + 1u) {
        let value = m[k][k];
        if value <= params.degeneracy_ratio * largest {
            dropped = dropped + 1u;
            // The dominant unknown of this eigenvector (lowest on ties).
            var axis = 0u;
            for (var r = 1u; r < 6u; r = r + 1u) {
                if abs(e[r][k]) > abs(e[axis][k]) {
                    axis = r;
                }
            }
            state.degenerate_axes = state.degenerate_axes | (1u << axis);
            continue;
        }
        var proj = 0.0;
        for (var r = 0u; r < 6u; r = r + 1u) {
            proj = proj + e[r][k] * b[r];
        }
        for (var r = 0u; r < 6u; r = r + 1u) {
            x[r] = x[r] + e[r][k] * proj / value;
        }
    }
    state.degenerate = max(state.degenerate, dropped);
    let w = vec3<f32>(x[0], x[1], x[2]);
    let v = vec3<f32>(x[3], x[4], x[5]);
    let dq = quat_exp(w);
    state.rotation = normalize(quat_mul(dq, state.rotation));
    state.delta_rotation = normalize(quat_mul(dq, state.delta_rotation));
    state.translation = vec4<f32>(state.translation.xyz + v, 0.0);
    state.delta_translation = vec4<f32>(state.delta_translation.xyz + v, 0.0);
    let size = sqrt(dot(w, w) + dot(v, v));
    state.step = size;
    if size < params.convergence {
        stop(1u);
    } else if state.iterations >= params.max_iterations {
        stop(2u);
    }
}

@compute @workgroup_size(64)
fn solve(@builtin(local_invocation_index) lid: u32) {
    // Every invocation sums a strided share of the groups; the reduction
    // runs even once the loop has stopped (its result is then unused), so
    // the barriers stay in uniform control flow.
    let groups = params.groups_x * params.groups_y;
    var v: array<f32, 29>;
    for (var c = 0u; c < VALUES; c = c + 1u) {
        v[c] = 0.0;
    }
    for (var g = lid; g < groups; g = g + WG) {
        for (var c = 0u; c < VALUES; c = c + 1u) {
            v[c] = v[c] + partials_in[g * STRIDE + c];
        }
    }
    sum_workgroup(lid, v);
    if lid != 0u || state.done != 0u {
        return;
    }
    var total: array<f32, 29>;
    for (var c = 0u; c < VALUES; c = c + 1u) {
        total[c] = sums[c * WG];
    }
    step(total);
}
