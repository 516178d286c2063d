// Normals and FPFH descriptors on the device (host: src/kernels/fpfh.rs,
// whose CPU reference follows Open3D's EstimateNormals and
// ComputeFPFHFeature).
//
// Every kernel works in the slot order of a voxel grid built by
// shaders/voxel_grid.wgsl: slot j holds the point grid_points[j], whose index
// in the caller's cloud is grid_index[j]. Slot order keeps the points of a
// cell together, so neighbouring invocations search the same cells; outputs
// the host reads are scattered back to the caller's order.
//
//   neighbours : per slot, the k nearest other points within `radius`, by
//                (squared distance, point index), as slots; and how many
//   normals    : PCA over the point and its list (Jacobi on the trace-scaled
//                covariance), oriented towards the viewpoint; w = 1 when valid
//   spfh       : one workgroup per slot: Rusu's pair features (alpha, phi,
//                theta) against every listed point with a normal, 11 bins each,
//                votes counted with workgroup atomics (integers: exact and
//                independent of the order the lanes run in), scaled to 100
//   fpfh       : one workgroup per slot, a lane per bin: FPFH = SPFH(p) +
//                the neighbours' SPFH weighted by 1 / squared distance and
//                normalised to 100 per block, summed in list order

const WG: u32 = 64u;
// Neighbours besides the point itself: Open3D's max_nn counts the point, so
// max_nn <= 128.
const MAX_LIST: u32 = 127u;
const NONE: u32 = 0xffffffffu;
const DIM: u32 = 33u;
// A normal is valid when the middle eigenvalue of the trace-scaled
// covariance exceeds this: below it the neighbourhood is a line or a point
// and the normal is not defined.
const MIN_MIDDLE_EIGENVALUE: f32 = 1e-6;

struct Params {
    n: u32,          // points (slots)
    table_mask: u32, // grid hash table size - 1
    k: u32,          // list length: max_nn - 1
    _pad0: u32,
    inv_voxel: f32,  // 1 / grid voxel (the voxel is >= radius)
    radius2: f32,    // search radius, squared
    _pad1: f32,
    _pad2: f32,
    viewpoint: vec4<f32>, // normals point towards it (xyz)
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> grid_points: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> grid_index: array<u32>;
@group(0) @binding(3) var<storage, read> grid_cells: array<u32>;
// neighbours
@group(0) @binding(4) var<storage, read_write> list_out: array<u32>;  // k slots per slot
@group(0) @binding(5) var<storage, read_write> count_out: array<u32>;
// normals, spfh, fpfh
@group(0) @binding(6) var<storage, read> list: array<u32>;
@group(0) @binding(7) var<storage, read> list_count: array<u32>;
@group(0) @binding(8) var<storage, read_write> normal_slot_out: array<vec4<f32>>; // slot order
@group(0) @binding(9) var<storage, read_write> normal_out: array<vec4<f32>>;      // caller's order
@group(0) @binding(10) var<storage, read> normal_in: array<vec4<f32>>;            // slot order
@group(0) @binding(11) var<storage, read_write> spfh_out: array<f32>;             // 33 per slot
@group(0) @binding(12) var<storage, read_write> spfh_pairs_out: array<u32>;       // votes per block
@group(0) @binding(13) var<storage, read> spfh_in: array<f32>;
@group(0) @binding(14) var<storage, read> spfh_pairs_in: array<u32>;
@group(0) @binding(15) var<storage, read_write> fpfh_out: array<f32>;             // caller's order

fn dist2(a: vec3<f32>, b: vec3<f32>) -> f32 {
    let d = a - b;
    return d.x * d.x + d.y * d.y + d.z * d.z;
}

// 64 invocations, each keeping its sorted top-k (up to 127 entries) in
// private arrays; a point's list is unique under the (d2, index) order, so
// the scan order cannot change it.
@compute @workgroup_size(64)
fn neighbours(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let j = invocation_from_folded(lid, wid, nwg, WG);
    if j >= params.n {
        return;
    }
    let q = grid_points[j].xyz;
    let k = params.k;
    var best_d: array<f32, MAX_LIST>;
    var best_i: array<u32, MAX_LIST>;
    var best_s: array<u32, MAX_LIST>;
    var found = 0u;
    var slots: array<u32, 27>;
    let n_slots = neighbour_slots(voxel_of(q, params.inv_voxel), params.table_mask, &slots);
    for (var c = 0u; c < n_slots; c = c + 1u) {
        let cell = slots[c];
        let end = grid_cells[2u * cell + 1u];
        for (var s = grid_cells[2u * cell]; s < end; s = s + 1u) {
            if s == j || k == 0u {
                continue;
            }
            let d2 = dist2(grid_points[s].xyz, q);
            if d2 > params.radius2 {
                continue;
            }
            let idx = grid_index[s];
            var t = found;
            if found == k {
                if !nearer(d2, idx, best_d[k - 1u], best_i[k - 1u]) {
                    continue;
                }
                t = k - 1u;
            } else {
                found = found + 1u;
            }
            // Insertion into the sorted list.
            loop {
                if t == 0u || !nearer(d2, idx, best_d[t - 1u], best_i[t - 1u]) {
                    break;
                }
                best_d[t] = best_d[t - 1u];
                best_i[t] = best_i[t - 1u];
                best_s[t] = best_s[t - 1u];
                t = t - 1u;
            }
            best_d[t] = d2;
            best_i[t] = idx;
            best_s[t] = s;
        }
    }
    for (var t = 0u; t < found; t = t + 1u) {
        list_out[j * k + t] = best_s[t];
    }
    count_out[j] = found;
}

// One cyclic-Jacobi rotation zeroing m[p][q] of the symmetric 3x3 `m`
// (row-major), accumulated into the eigenvector columns of `v`; the same
// rotation as omnisplat::linalg::symmetric_eigen, in f32.
fn jacobi_rotate(m: ptr<function, array<f32, 9>>, v: ptr<function, array<f32, 9>>, p: u32, q: u32) {
    let mpq = (*m)[3u * p + q];
    if abs(mpq) < 1e-30 {
        return;
    }
    let theta = ((*m)[3u * q + q] - (*m)[3u * p + p]) / (2.0 * mpq);
    var t = sign(theta) / (abs(theta) + sqrt(theta * theta + 1.0));
    if theta == 0.0 {
        t = 1.0;
    }
    let c = 1.0 / sqrt(t * t + 1.0);
    let s = t * c;
    for (var r = 0u; r < 3u; r = r + 1u) {
        let mrp = (*m)[3u * r + p];
        let mrq = (*m)[3u * r + q];
        (*m)[3u * r + p] = c * mrp - s * mrq;
        (*m)[3u * r + q] = s * mrp + c * mrq;
    }
    for (var r = 0u; r < 3u; r = r + 1u) {
        let mpr = (*m)[3u * p + r];
        let mqr = (*m)[3u * q + r];
        (*m)[3u * p + r] = c * mpr - s * mqr;
        (*m)[3u * q + r] = s * mpr + c * mqr;
    }
    for (var r = 0u; r < 3u; r = r + 1u) {
        let vp = (*v)[3u * r + p];
        let vq = (*v)[3u * r + q];
        (*v)[3u * r + p] = c * vp - s * vq;
        (*v)[3u * r + q] = s * vp + c * vq;
    }
}

@compute @workgroup_size(64)
fn normals(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let j = invocation_from_folded(lid, wid, nwg, WG);
    if j >= params.n {
        return;
    }
    let p = grid_points[j].xyz;
    let cnt = list_count[j];
    var normal = vec4<f32>(0.0);
    // Open3D's neighbourhood holds the point itself: at least 3 points.
    if cnt >= 2u {
        // Two passes over offsets from p: the mean, then the scatter about
        // it. Offsets keep f32 exact-ish far from the origin.
        var mean = vec3<f32>(0.0);
        for (var t = 0u; t < cnt; t = t + 1u) {
            mean = mean + (grid_points[list[j * params.k + t]].xyz - p);
        }
        mean = mean / f32(cnt + 1u);
        var c = array<f32, 9>(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for (var t = 0u; t <= cnt; t = t + 1u) {
            var d = -mean; // the point itself
            if t < cnt {
                d = grid_points[list[j * params.k + t]].xyz - p - mean;
            }
            c[0] = c[0] + d.x * d.x;
            c[1] = c[1] + d.x * d.y;
            c[2] = c[2] + d.x * d.z;
            c[4] = c[4] + d.y * d.y;
            c[5] = c[5] + d.y * d.z;
            c[8] = c[8] + d.z * d.z;
        }
        let trace = c[0] + c[4] + c[8];
        if trace > 0.0 {
            // Scale to unit trace: the eigenvectors do not change and the
            // rotation thresholds need not know the neighbourhood's size.
            var m = array<f32, 9>(
                c[0] / trace, c[1] / trace, c[2] / trace,
                c[1] / trace, c[4] / trace, c[5] / trace,
                c[2] / trace, c[5] / trace, c[8] / trace,
            );
            var v = array<f32, 9>(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
            for (var sweep = 0u; sweep < 8u; sweep = sweep + 1u) {
                let off = m[1] * m[1] + m[2] * m[2] + m[5] * m[5];
                if off < 1e-18 {
                    break;
                }
                jacobi_rotate(&m, &v, 0u, 1u);
                jacobi_rotate(&m, &v, 0u, 2u);
                jacobi_rotate(&m, &v, 1u, 2u);
            }
            // Ascending eigenvalues, ties in diagonal order.
            var lo = 0u;
            var hi = 0u;
            for (var i = 1u; i < 3u; i = i + 1u) {
                if m[4u * i] < m[4u * lo] {
                    lo = i;
                }
                if m[4u * i] >= m[4u * hi] {
                    hi = i;
                }
            }
            if lo == hi {
                hi = (lo + 1u) % 3u;
            }
            let mid = 3u - lo - hi;
            if m[4u * mid] > MIN_MIDDLE_EIGENVALUE {
                var n = normalize(vec3<f32>(v[lo], v[3u + lo], v[6u + lo]));
                let toward = dot(n, params.viewpoint.xyz - p);
                if toward < 0.0 || (toward == 0.0 && canonical_flip(n)) {
                    n = -n;
                }
                normal = vec4<f32>(n, 1.0);
            }
        }
    }
    normal_slot_out[j] = normal;
    normal_out[grid_index[j]] = normal;
}

// With the viewpoint exactly in the tangent plane the sign is fixed by the
// largest component (first on ties), which is made positive.
fn canonical_flip(n: vec3<f32>) -> bool {
    let a = abs(n);
    if a.x >= a.y && a.x >= a.z {
        return n.x < 0.0;
    }
    if a.y >= a.z {
        return n.y < 0.0;
    }
    return n.z < 0.0;
}

// Rusu's pair features (alpha, phi, theta) of (p1, n1) and (p2, n2) as
// Open3D's ComputePairFeatures defines them: the Darboux frame sits on the
// point whose normal makes the smaller angle with the joining line
// (acos(|c1|) > acos(|c2|) is |c1| < |c2|: acos decreases); all zero when the
// points coincide or the line is parallel to that normal.
fn pair_features(p1: vec3<f32>, n1: vec3<f32>, p2: vec3<f32>, n2: vec3<f32>) -> vec3<f32> {
    var dp = p2 - p1;
    let len = sqrt(dp.x * dp.x + dp.y * dp.y + dp.z * dp.z);
    if len == 0.0 {
        return vec3<f32>(0.0);
    }
    var a = n1;
    var b = n2;
    let c1 = dot(n1, dp) / len;
    let c2 = dot(n2, dp) / len;
    var theta = c1;
    if abs(c1) < abs(c2) {
        a = n2;
        b = n1;
        dp = -dp;
        theta = -c2;
    }
    let v0 = cross(dp, a);
    let v_len = length(v0);
    if v_len == 0.0 {
        return vec3<f32>(0.0);
    }
    let v = v0 / v_len;
    let w = cross(a, v);
    return vec3<f32>(atan2(dot(w, b), dot(a, b)), dot(v, b), theta);
}

// Open3D's bin of a value in [lo, lo + span): floor(11 (x - lo) / span), clamped.
fn bin_of(x: f32, lo: f32, span: f32) -> u32 {
    return u32(clamp(floor(11.0 * (x - lo) / span), 0.0, 10.0));
}

var<workgroup> votes: array<atomic<u32>, 33>;
var<workgroup> pairs: atomic<u32>;

@compute @workgroup_size(64)
fn spfh(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let j = workgroup_from_folded(wid, nwg);
    if j >= params.n {
        return;
    }
    if lid < DIM {
        atomicStore(&votes[lid], 0u);
    }
    if lid == 0u {
        atomicStore(&pairs, 0u);
    }
    workgroupBarrier();
    let own = normal_in[j];
    if own.w > 0.0 {
        let p = grid_points[j].xyz;
        let cnt = list_count[j];
        for (var t = lid; t < cnt; t = t + WG) {
            let s = list[j * params.k + t];
            let other = normal_in[s];
            // Open3D would pair with a default normal; a point without one
            // is left out instead.
            if other.w > 0.0 {
                let f = pair_features(p, own.xyz, grid_points[s].xyz, other.xyz);
                atomicAdd(&votes[bin_of(f.x, -PI, 2.0 * PI)], 1u);
                atomicAdd(&votes[11u + bin_of(f.y, -1.0, 2.0)], 1u);
                atomicAdd(&votes[22u + bin_of(f.z, -1.0, 2.0)], 1u);
                atomicAdd(&pairs, 1u);
            }
        }
    }
    workgroupBarrier();
    let m = atomicLoad(&pairs);
    if lid < DIM {
        var h = 0.0;
        if m > 0u {
            h = f32(atomicLoad(&votes[lid])) * (100.0 / f32(m));
        }
        spfh_out[j * DIM + lid] = h;
    }
    if lid == 0u {
        spfh_pairs_out[j] = m;
    }
}

var<workgroup> weighted: array<f32, 33>;

@compute @workgroup_size(64)
fn fpfh(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let j = workgroup_from_folded(wid, nwg);
    if j >= params.n {
        return;
    }
    let own_pairs = spfh_pairs_in[j];
    var acc = 0.0;
    if lid < DIM && own_pairs > 0u {
        let p = grid_points[j].xyz;
        let cnt = list_count[j];
        for (var t = 0u; t < cnt; t = t + 1u) {
            let s = list[j * params.k + t];
            // Open3D's weight is the squared distance its search returns;
            // coincident points are skipped.
            let d2 = dist2(grid_points[s].xyz, p);
            if d2 > 0.0 {
                acc = acc + spfh_in[s * DIM + lid] / d2;
            }
        }
    }
    if lid < DIM {
        weighted[lid] = acc;
    }
    workgroupBarrier();
    if lid < DIM {
        let first = (lid / 11u) * 11u;
        var sum = 0.0;
        for (var b = 0u; b < 11u; b = b + 1u) {
            sum = sum + weighted[first + b];
        }
        var out = 0.0;
        if own_pairs > 0u {
            var scale = 0.0;
            if sum != 0.0 {
                scale = 100.0 / sum;
            }
            out = acc * scale + spfh_in[j * DIM + lid];
        }
        fpfh_out[grid_index[j] * DIM + lid] = out;
    }
}
