// Stable LSD radix sort of u32 keys carrying u32 values, 4 bits per pass.
//
// A block is `tiles` x 256 consecutive elements handled by one workgroup.
//   histogram : digit counts of one block -> hist[digit * num_blocks + block]
//   (host)    : exclusive prefix sum of hist (digit-major, block-minor), so
//               hist[d * num_blocks + b] becomes the first output slot of
//               digit d in block b: all of digit 0 first, blocks in order.
//   scatter   : re-reads the block tile by tile; an element's slot is its
//               block's digit offset + the count of equal digits before it
//               in earlier tiles + its rank among equal digits in its tile.
// The in-tile rank comes from one exclusive scan of 16 one-hot counters
// packed 4 per u32 (8 bits each, enough since an exclusive count within a
// 256-wide tile is at most 255). Ranks follow element order, so the sort is
// stable, and nothing depends on atomics' ordering: the result is the same
// however the device schedules workgroups.
//
// Keys, values and outputs are segments of SegmentedBuffers; scatter is
// launched per (source segment, destination segment) pair and writes only
// the slots inside the bound destination window.

const WG: u32 = 256u;
const RADIX: u32 = 16u;
const NO_DIGIT: u32 = 16u;

struct Params {
    n: u32,          // elements in this source segment
    block_base: u32, // global block index of this segment's first block
    num_blocks: u32, // blocks in the whole array (the stride of hist)
    shift: u32,      // bit offset of this pass's digit
    tiles: u32,      // 256-element tiles per block
    dst_start: u32,  // scatter: global index of the bound destination window
    dst_len: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> keys: array<u32>;
@group(0) @binding(2) var<storage, read_write> hist: array<u32>;
@group(0) @binding(3) var<storage, read> values: array<u32>;
@group(0) @binding(4) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(5) var<storage, read_write> values_out: array<u32>;

var<workgroup> counts: array<atomic<u32>, RADIX>;
var<workgroup> packed: array<vec4<u32>, WG>;
var<workgroup> tile_total: array<u32, RADIX>;
var<workgroup> running: array<u32, RADIX>;

fn digit_of(key: u32) -> u32 {
    return (key >> params.shift) & (RADIX - 1u);
}

// One-hot counter for digit d in 16 8-bit lanes (lane d = byte d%4 of word d/4).
fn one_hot(d: u32) -> vec4<u32> {
    let bit = 1u << ((d & 3u) * 8u);
    let w = d >> 2u;
    return vec4<u32>(
        select(0u, bit, w == 0u && d < RADIX),
        select(0u, bit, w == 1u),
        select(0u, bit, w == 2u),
        select(0u, bit, w == 3u && d < RADIX),
    );
}

fn lane(v: vec4<u32>, d: u32) -> u32 {
    return (v[d >> 2u] >> ((d & 3u) * 8u)) & 0xffu;
}

@compute @workgroup_size(256)
fn histogram(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let block_len = params.tiles * WG;
    let blocks_here = (params.n + block_len - 1u) / block_len;
    let block = workgroup_from_folded(wid, nwg);
    if block >= blocks_here {
        return;
    }
    if lid < RADIX {
        atomicStore(&counts[lid], 0u);
    }
    workgroupBarrier();
    let end = min((block + 1u) * block_len, params.n);
    for (var i = block * block_len + lid; i < end; i = i + WG) {
        atomicAdd(&counts[digit_of(keys[i])], 1u);
    }
    workgroupBarrier();
    if lid < RADIX {
        hist[lid * params.num_blocks + params.block_base + block] = atomicLoad(&counts[lid]);
    }
}

@compute @workgroup_size(256)
fn scatter(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let block_len = params.tiles * WG;
    let blocks_here = (params.n + block_len - 1u) / block_len;
    let block = workgroup_from_folded(wid, nwg);
    if block >= blocks_here {
        return;
    }
    if lid < RADIX {
        running[lid] = hist[lid * params.num_blocks + params.block_base + block];
    }
    workgroupBarrier();

    for (var t = 0u; t < params.tiles; t = t + 1u) {
        let i = block * block_len + t * WG + lid;
        var d = NO_DIGIT;
        var key = 0u;
        var value = 0u;
        if i < params.n {
            key = keys[i];
            value = values[i];
            d = digit_of(key);
        }
        let mine = one_hot(d);

        // Exclusive scan = inclusive scan of the neighbour's one-hot.
        packed[lid] = mine;
        workgroupBarrier();
        var shifted = vec4<u32>(0u);
        if lid > 0u {
            shifted = packed[lid - 1u];
        }
        workgroupBarrier();
        packed[lid] = shifted;
        workgroupBarrier();
        for (var offset = 1u; offset < WG; offset = offset * 2u) {
            var v = packed[lid];
            if lid >= offset {
                v = v + packed[lid - offset];
            }
            workgroupBarrier();
            packed[lid] = v;
            workgroupBarrier();
        }
        let before = packed[lid];

        if lid == WG - 1u {
            // Per-lane totals of the tile (a lane may reach 256, so not packed).
            for (var r = 0u; r < RADIX; r = r + 1u) {
                tile_total[r] = lane(before, r) + select(0u, 1u, d == r);
            }
        }
        workgroupBarrier();

        if d < RADIX {
            let slot = running[d] + lane(before, d);
            if slot >= params.dst_start && slot - params.dst_start < params.dst_len {
                keys_out[slot - params.dst_start] = key;
                values_out[slot - params.dst_start] = value;
            }
        }
        workgroupBarrier();
        if lid < RADIX {
            running[lid] = running[lid] + tile_total[lid];
        }
        workgroupBarrier();
    }
}
