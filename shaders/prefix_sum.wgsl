// Exclusive prefix sum over u32 (wrapping), one segment of a SegmentedBuffer
// per dispatch. Classic reduce-then-scan:
//   reduce_blocks : one workgroup sums one block of BLOCK elements into
//                   block_sums[block_base + block]
//   (host)        : scans block_sums recursively with these same kernels
//   scan_blocks   : one workgroup scans its block in shared memory and adds
//                   the scanned block_sums[block_base + block]
// A block is 256 threads x `items` (1, 2 or 4; the host uses 4): each thread
// scans `items` consecutive elements serially, then one 256-wide
// Hillis-Steele scan joins the threads. Loads and stores go through `tile`
// so that global memory is touched coalesced.

const WG: u32 = 256u;
const MAX_ITEMS: u32 = 4u;

const MODE_RAW: u32 = 0u;
const MODE_PREDICATE: u32 = 1u; // scan (x != 0 ? 1 : 0), for stream compaction

const FLAG_ADD_BLOCK_OFFSETS: u32 = 1u;
const FLAG_WRITE_TOTAL: u32 = 2u;

struct Params {
    n: u32,          // elements in this segment
    block_base: u32, // index in the bound block_sums segment of this segment's first block
    mode: u32,
    flags: u32,
    items: u32,      // elements per thread
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> input: array<u32>;
@group(0) @binding(2) var<storage, read_write> output: array<u32>;
@group(0) @binding(3) var<storage, read_write> block_sums: array<u32>;
@group(0) @binding(4) var<storage, read_write> total: array<u32>;

var<workgroup> partial: array<u32, WG>;
var<workgroup> tile: array<u32, 1024>; // WG * MAX_ITEMS

fn load(i: u32) -> u32 {
    if i >= params.n {
        return 0u;
    }
    let x = input[i];
    if params.mode == MODE_PREDICATE {
        return select(0u, 1u, x != 0u);
    }
    return x;
}

// Inclusive scan of one value per thread across the workgroup.
fn workgroup_inclusive_scan(lid: u32, value: u32) -> u32 {
    partial[lid] = value;
    workgroupBarrier();
    for (var offset = 1u; offset < WG; offset = offset * 2u) {
        var v = partial[lid];
        if lid >= offset {
            v = v + partial[lid - offset];
        }
        workgroupBarrier();
        partial[lid] = v;
        workgroupBarrier();
    }
    return partial[lid];
}

@compute @workgroup_size(256)
fn reduce_blocks(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let items = params.items;
    let block_len = WG * items;
    let block = workgroup_from_folded(wid, nwg);
    let num_blocks = (params.n + block_len - 1u) / block_len;
    if block >= num_blocks {
        return;
    }
    // Strided loads: the order of a sum does not matter, coalescing does.
    let start = block * block_len;
    var s = 0u;
    for (var k = 0u; k < items; k = k + 1u) {
        s = s + load(start + k * WG + lid);
    }
    let inclusive = workgroup_inclusive_scan(lid, s);
    if lid == WG - 1u {
        block_sums[params.block_base + block] = inclusive;
    }
}

@compute @workgroup_size(256)
fn scan_blocks(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let items = params.items;
    let block_len = WG * items;
    let block = workgroup_from_folded(wid, nwg);
    let num_blocks = (params.n + block_len - 1u) / block_len;
    if block >= num_blocks {
        return;
    }
    let start = block * block_len;
    for (var k = 0u; k < items; k = k + 1u) {
        tile[k * WG + lid] = load(start + k * WG + lid);
    }
    workgroupBarrier();

    var vals: array<u32, MAX_ITEMS>;
    var s = 0u;
    for (var k = 0u; k < items; k = k + 1u) {
        vals[k] = tile[lid * items + k];
        s = s + vals[k];
    }
    let inclusive = workgroup_inclusive_scan(lid, s);
    var running = inclusive - s;
    if (params.flags & FLAG_ADD_BLOCK_OFFSETS) != 0u {
        running = running + block_sums[params.block_base + block];
    }
    for (var k = 0u; k < items; k = k + 1u) {
        tile[lid * items + k] = running;
        running = running + vals[k];
    }
    // The last thread of the last block now holds the grand total.
    if (params.flags & FLAG_WRITE_TOTAL) != 0u && block == num_blocks - 1u && lid == WG - 1u {
        total[0] = running;
    }
    workgroupBarrier();
    for (var k = 0u; k < items; k = k + 1u) {
        let i = start + k * WG + lid;
        if i < params.n {
            output[i] = tile[k * WG + lid];
        }
    }
}
