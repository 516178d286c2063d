// Voxel hash grid for neighbour queries on the device.
//
// Build (host: voxel_grid.rs):
//   voxel_slots : slot of each point = hash(voxel ijk) & (table_size - 1)
//   (host)      : radix sort (slot, point index) pairs
//   cell_ranges : [start, end) of each slot's run in the sorted order
//   gather      : points copied into slot order, so a cell's points are contiguous
// Query:
//   knn         : the k nearest points within `radius` of each query, by
//                 (squared distance, point index), plus how many lie within
//                 `radius` in all. radius <= voxel size, so the 27 cells around
//                 the query's voxel hold every candidate and the result is exact.
// Two voxels may hash to one slot; their points then share a run, which costs
// a few extra distance tests but never a wrong answer, since every candidate's
// true distance is checked. A slot reached twice from one query (27 neighbours
// colliding) is visited once.

const WG: u32 = 256u;
const MAX_K: u32 = 16u;
const NONE: u32 = 0xffffffffu;

struct Params {
    n: u32,            // points (build) or queries (knn)
    table_mask: u32,   // table_size - 1, table_size a power of two
    k: u32,            // neighbours wanted (<= MAX_K)
    _pad0: u32,
    inv_voxel: f32,
    radius2: f32,
    _pad1: f32,
    _pad2: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> slots: array<u32>;
@group(0) @binding(3) var<storage, read_write> point_index: array<u32>;
@group(0) @binding(4) var<storage, read> sorted_slots: array<u32>;
@group(0) @binding(5) var<storage, read_write> cells: array<u32>; // [2s] = start, [2s+1] = end
@group(0) @binding(6) var<storage, read> sorted_index: array<u32>;
@group(0) @binding(7) var<storage, read_write> sorted_points: array<vec4<f32>>;

// knn bindings
@group(0) @binding(8) var<storage, read> grid_points: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read> grid_index: array<u32>;
@group(0) @binding(10) var<storage, read> grid_cells: array<u32>;
@group(0) @binding(11) var<storage, read> queries: array<vec4<f32>>;
@group(0) @binding(12) var<storage, read_write> out_index: array<u32>;
@group(0) @binding(13) var<storage, read_write> out_dist2: array<f32>;
@group(0) @binding(14) var<storage, read_write> out_count: array<u32>;

@compute @workgroup_size(256)
fn voxel_slots(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.n {
        return;
    }
    slots[i] = voxel_slot(voxel_of(points[i].xyz, params.inv_voxel), params.table_mask);
    point_index[i] = i;
}

@compute @workgroup_size(256)
fn cell_ranges(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let j = invocation_from_folded(lid, wid, nwg, WG);
    if j >= params.n {
        return;
    }
    let s = sorted_slots[j];
    if j == 0u || sorted_slots[j - 1u] != s {
        cells[2u * s] = j;
    }
    if j == params.n - 1u || sorted_slots[j + 1u] != s {
        cells[2u * s + 1u] = j + 1u;
    }
}

@compute @workgroup_size(256)
fn gather(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let j = invocation_from_folded(lid, wid, nwg, WG);
    if j >= params.n {
        return;
    }
    sorted_points[j] = points[sorted_index[j]];
}

// (d2, index) ordering with the index breaking ties.
// 64 invocations: each holds a 16-entry top-k in registers, and 64-wide
// groups let a 128 MiB query binding (8 M queries) need over 65,535 groups.
@compute @workgroup_size(64)
fn knn(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let qi = invocation_from_folded(lid, wid, nwg, 64u);
    if qi >= params.n {
        return;
    }
    let q = queries[qi].xyz;
    let k = params.k;
    var best_d: array<f32, MAX_K>;
    var best_i: array<u32, MAX_K>;
    for (var t = 0u; t < MAX_K; t = t + 1u) {
        best_d[t] = 3.4e38;
        best_i[t] = NONE;
    }
    var within = 0u;
    var slots: array<u32, 27>;
    let n_slots = neighbour_slots(voxel_of(q, params.inv_voxel), params.table_mask, &slots);
    for (var c = 0u; c < n_slots; c = c + 1u) {
        let s = slots[c];
        let end = grid_cells[2u * s + 1u];
        for (var j = grid_cells[2u * s]; j < end; j = j + 1u) {
            let d = grid_points[j].xyz - q;
            let d2 = d.x * d.x + d.y * d.y + d.z * d.z;
            if d2 > params.radius2 {
                continue;
            }
            within = within + 1u;
            let idx = grid_index[j];
            if k == 0u || !nearer(d2, idx, best_d[k - 1u], best_i[k - 1u]) {
                continue;
            }
            // Insertion into the sorted top-k.
            var t = k - 1u;
            loop {
                if t == 0u || !nearer(d2, idx, best_d[t - 1u], best_i[t - 1u]) {
                    break;
                }
                best_d[t] = best_d[t - 1u];
                best_i[t] = best_i[t - 1u];
                t = t - 1u;
            }
            best_d[t] = d2;
            best_i[t] = idx;
        }
    }
    for (var t = 0u; t < k; t = t + 1u) {
        out_index[qi * k + t] = best_i[t];
        out_dist2[qi * k + t] = best_d[t];
    }
    out_count[qi] = within;
}
