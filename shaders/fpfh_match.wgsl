// Nearest-neighbour matching of 33-bin FPFH descriptors by L2 distance, brute
// force (host: src/kernels/fpfh_match.rs).
//
//   nearest : for each source descriptor the nearest target descriptor and
//             its squared distance, ties to the lower target index, over the
//             targets [first, end) of one chunk, kept against what the
//             earlier chunks left in `best` (first > 0). A workgroup of 64
//             holds 8 sources, 8 lanes each; lane l scans targets first + l,
//             first + l + 8, ..., and the 8 lanes of a source reduce at the
//             end. The 8 sources of a group read the same target rows at the
//             same time, so a row comes through the cache once per group.
//             The host keeps chunks to 8,192 targets: llvmpipe silently ends
//             a shader's loops after 65,535 iterations in all, which a scan
//             of 2,048 targets per lane (33 bins each) would pass.
//   mutual  : keep source i's match j only when i is also j's nearest source
//             (the other direction's `nearest` output); NONE otherwise.
//
// All-zero descriptors (points FPFH could not describe) neither match nor
// are matched: such a source gets NONE and such a target is skipped.

const WG: u32 = 64u;
const LANES: u32 = 8u;   // invocations per source
const SOURCES: u32 = 8u; // sources per workgroup (WG / LANES)
const DIM: u32 = 33u;
const NONE: u32 = 0xffffffffu;
const FAR: f32 = 3.4e38;

struct Params {
    sources: u32,
    targets: u32, // all targets (mutual: the other direction's sources)
    first: u32,   // this chunk's targets: [first, end)
    end: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> source_desc: array<f32>; // 33 per descriptor
@group(0) @binding(2) var<storage, read> target_desc: array<f32>;
@group(0) @binding(3) var<storage, read_write> best: array<vec2<u32>>; // (index, bits of d2)
// mutual
@group(0) @binding(4) var<storage, read> forward: array<vec2<u32>>;  // source -> target
@group(0) @binding(5) var<storage, read> backward: array<vec2<u32>>; // target -> source
@group(0) @binding(6) var<storage, read_write> kept: array<u32>;

var<workgroup> lane_d: array<f32, 64>;
var<workgroup> lane_i: array<u32, 64>;

@compute @workgroup_size(64)
fn nearest(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let group = workgroup_from_folded(wid, nwg);
    if group * SOURCES >= params.sources {
        return;
    }
    let src = group * SOURCES + lid / LANES;
    let lane = lid % LANES;
    var q: array<f32, 33>;
    var live = false;
    if src < params.sources {
        for (var c = 0u; c < DIM; c = c + 1u) {
            q[c] = source_desc[src * DIM + c];
            live = live || q[c] != 0.0;
        }
    }
    var best_d = FAR;
    var best_i = NONE;
    if live {
        // Each lane's targets ascend, so a strict < keeps the lower index.
        for (var t = params.first + lane; t < params.end; t = t + LANES) {
            var d2 = 0.0;
            var nonzero = false;
            for (var c = 0u; c < DIM; c = c + 1u) {
                let x = target_desc[t * DIM + c];
                nonzero = nonzero || x != 0.0;
                let d = q[c] - x;
                d2 = d2 + d * d;
            }
            if nonzero && d2 < best_d {
                best_d = d2;
                best_i = t;
            }
        }
    }
    lane_d[lid] = best_d;
    lane_i[lid] = best_i;
    workgroupBarrier();
    if lane == 0u && src < params.sources {
        for (var l = 1u; l < LANES; l = l + 1u) {
            let d = lane_d[lid + l];
            let i = lane_i[lid + l];
            if d < best_d || (d == best_d && i < best_i) {
                best_d = d;
                best_i = i;
            }
        }
        // Earlier chunks hold lower indices: they win ties.
        if params.first > 0u {
            let prev = best[src];
            if prev.x != NONE && bitcast<f32>(prev.y) <= best_d {
                best_d = bitcast<f32>(prev.y);
                best_i = prev.x;
            }
        }
        best[src] = vec2<u32>(best_i, bitcast<u32>(best_d));
    }
}

@compute @workgroup_size(64)
fn mutual(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.sources {
        return;
    }
    let j = forward[i].x;
    var out = NONE;
    if j != NONE && backward[j].x == i {
        out = j;
    }
    kept[i] = out;
}
