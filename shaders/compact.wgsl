// Stream compaction by flags: keeps values[i] where flags[i] != 0, in order.
// The host first scans the flags (prefix_sum, predicate mode) into
// `offsets`, so offsets[i] is the compact index of a kept element; this
// kernel only scatters. Because the output may itself span several bindings,
// the host launches it once per (source segment, destination segment) pair
// and each thread writes only when its compact index falls in the bound
// destination window [dst_start, dst_start + dst_len), at dst_base of the
// bound array (0, or a slice of a larger array several compactions share).

const WG: u32 = 256u;

const EMIT_VALUES: u32 = 0u;
const EMIT_INDICES: u32 = 1u; // write the global source index (global_from_compact)

struct Params {
    n: u32,         // elements in this source segment
    src_start: u32, // global index of the segment's first element
    dst_start: u32, // global compact index of the bound destination window
    dst_len: u32,
    emit: u32,
    dst_base: u32,  // word of `compacted` the window starts at
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> values: array<u32>;
@group(0) @binding(2) var<storage, read> flags: array<u32>;
@group(0) @binding(3) var<storage, read> offsets: array<u32>;
@group(0) @binding(4) var<storage, read_write> compacted: array<u32>;

@compute @workgroup_size(256)
fn scatter_kept(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.n || flags[i] == 0u {
        return;
    }
    let compact = offsets[i];
    if compact < params.dst_start || compact - params.dst_start >= params.dst_len {
        return;
    }
    var v = params.src_start + i;
    if params.emit == EMIT_VALUES {
        v = values[i];
    }
    compacted[params.dst_base + compact - params.dst_start] = v;
}
