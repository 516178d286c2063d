// PRISM: colour-stratified downsampling. Keeps at most `keep` points per
// colour bin; inside a bin the survivors are the points with the smallest
// seeded key (key(i) = lowbias32(lowbias32(i) ^ seed), a bijection of u32,
// so keys never tie). Four entry points; the host strings them together
// with the shared primitives, all in one batch:
//   bin_keys       : per point: its bin id and its key
//   (host)         : radix_sort by key (value: bin), then a stable radix sort
//                    by bin (value: key), so each bin is a run sorted by key
//   run_heads      : per sorted position: 1 where a run (an occupied bin)
//                    starts, i.e. its bin differs from the previous position's
//   (host)         : prefix_sum of the heads (run id of each position) and
//                    compact of the heads: each run's first position and bin
//   run_rank       : per sorted position: rank = position - its run's start
//   mark_survivors : rank < keep flags the point, recovered from its key by
//                    the inverse hash, at its original index
//   (host)         : compact (indices mode) of the flags: survivors in order.
// No dense histogram: the occupied bins come from the sorted runs, so q = 1
// (2^24 bins) costs nothing per empty bin. Everything is a pure function of
// the inputs, independent of scheduling.
//
// Colours are packed r | g << 8 | b << 16. Per-point arrays are segments of
// SegmentedBuffers: bin_keys, run_heads and run_rank run once per segment,
// mark_survivors once per (source segment, flag segment) pair and writes
// only inside the bound window. run_heads compares a segment's first element
// with `boundary[segment]`, the previous segment's last bin (copied there by
// the host's command stream).

const WG: u32 = 64u;

const SPACE_RGB: u32 = 0u;
const SPACE_CHROMATICITY: u32 = 1u;

struct Params {
    n: u32,         // elements in this (source) segment
    start: u32,     // global index of the segment's first element
    dst_start: u32, // mark_survivors: global index of the bound flag window
    dst_len: u32,
    quant: u32,     // bin width in 8-bit levels, 1..=128
    space: u32,     // SPACE_RGB or SPACE_CHROMATICITY
    seed: u32,      // the 32-bit mixed seed
    keep: u32,      // points kept per bin
    segment: u32,   // run_heads: index of this segment (its boundary word)
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> colours: array<u32>;
@group(0) @binding(2) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(3) var<storage, read_write> bins_out: array<u32>;
@group(0) @binding(5) var<storage, read> sorted_bins: array<u32>;
@group(0) @binding(6) var<storage, read> sorted_keys: array<u32>;
@group(0) @binding(8) var<storage, read_write> flags: array<u32>;
@group(0) @binding(10) var<storage, read> boundary: array<u32>;
@group(0) @binding(11) var<storage, read_write> heads: array<u32>;
@group(0) @binding(12) var<storage, read> heads_in: array<u32>;
@group(0) @binding(13) var<storage, read> head_offsets: array<u32>;
@group(0) @binding(14) var<storage, read> run_starts: array<u32>;
@group(0) @binding(15) var<storage, read_write> ranks: array<u32>;
@group(0) @binding(16) var<storage, read> ranks_in: array<u32>;

// Chris Wellons' lowbias32 and its exact inverse (both bijections of u32).
fn lowbias32(v: u32) -> u32 {
    var x = v;
    x ^= x >> 16u;
    x *= 0x7feb352du;
    x ^= x >> 15u;
    x *= 0x846ca68bu;
    x ^= x >> 16u;
    return x;
}

fn lowbias32_inverse(v: u32) -> u32 {
    var x = v;
    x ^= x >> 16u;
    x *= 0x43021123u;
    x ^= (x >> 15u) ^ (x >> 30u);
    x *= 0x1d69e2a5u;
    x ^= x >> 16u;
    return x;
}

fn point_key(i: u32) -> u32 {
    return lowbias32(lowbias32(i) ^ params.seed);
}

fn point_of_key(k: u32) -> u32 {
    return lowbias32_inverse(lowbias32_inverse(k) ^ params.seed);
}

fn bin_of(c: u32) -> u32 {
    let r = c & 0xffu;
    let g = (c >> 8u) & 0xffu;
    let b = (c >> 16u) & 0xffu;
    let q = params.quant;
    let side = 255u / q + 1u;
    if params.space == SPACE_RGB {
        return ((r / q) * side + g / q) * side + b / q;
    }
    let sum = r + g + b;
    if sum == 0u {
        return side * side; // black has its own bin
    }
    let cr = (255u * r) / sum;
    let cg = (255u * g) / sum;
    return (cr / q) * side + cg / q;
}

@compute @workgroup_size(64)
fn bin_keys(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.n {
        return;
    }
    bins_out[i] = bin_of(colours[i]);
    keys_out[i] = point_key(params.start + i);
}

@compute @workgroup_size(64)
fn run_heads(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let p = invocation_from_folded(lid, wid, nwg, WG);
    if p >= params.n {
        return;
    }
    var head = 1u;
    if params.start + p > 0u {
        var previous: u32;
        if p == 0u {
            previous = boundary[params.segment];
        } else {
            previous = sorted_bins[p - 1u];
        }
        head = select(0u, 1u, sorted_bins[p] != previous);
    }
    heads[p] = head;
}

@compute @workgroup_size(64)
fn run_rank(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let p = invocation_from_folded(lid, wid, nwg, WG);
    if p >= params.n {
        return;
    }
    // Heads before p plus p's own head, less one: p's run, counted from 0.
    let run = head_offsets[p] + heads_in[p] - 1u;
    ranks[p] = params.start + p - run_starts[run];
}

@compute @workgroup_size(64)
fn mark_survivors(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let p = invocation_from_folded(lid, wid, nwg, WG);
    if p >= params.n {
        return;
    }
    if ranks_in[p] >= params.keep {
        return;
    }
    let i = point_of_key(sorted_keys[p]);
    if i < params.dst_start || i - params.dst_start >= params.dst_len {
        return;
    }
    flags[i - params.dst_start] = 1u;
}
