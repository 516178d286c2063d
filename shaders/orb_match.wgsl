// Brute-force Hamming matching of 256-bit descriptors: for each query, the
// nearest and second-nearest train descriptor (ties to the lower index).
// The host applies the ratio test and the mutual check.

const WG: u32 = 64u;
const NONE: u32 = 0xffffffffu;

struct Params {
    queries: u32,
    train: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> query_desc: array<u32>;
@group(0) @binding(2) var<storage, read> train_desc: array<u32>;
@group(0) @binding(3) var<storage, read_write> best: array<vec4<u32>>; // (index, distance, second distance, 0)

@compute @workgroup_size(64)
fn match_nearest(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let q = invocation_from_folded(lid, wid, nwg, WG);
    if q >= params.queries {
        return;
    }
    var qd: array<u32, 8>;
    for (var w = 0u; w < 8u; w = w + 1u) {
        qd[w] = query_desc[8u * q + w];
    }
    var best_i = NONE;
    var best_d = 257u;
    var second_d = 257u;
    for (var t = 0u; t < params.train; t = t + 1u) {
        var d = 0u;
        for (var w = 0u; w < 8u; w = w + 1u) {
            d = d + countOneBits(qd[w] ^ train_desc[8u * t + w]);
        }
        if d < best_d {
            second_d = best_d;
            best_d = d;
            best_i = t;
        } else if d < second_d {
            second_d = d;
        }
    }
    best[q] = vec4<u32>(best_i, best_d, second_d, 0u);
}
