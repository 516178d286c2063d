// One level of the ORB image pyramid: a grey image (packed, four 8-bit
// pixels per u32, little-endian) shrunk to out_width x out_height by area
// (box) resampling, written packed the same way: each invocation makes the
// four pixels of one output word, so 64 invocations cover 256 pixels.
//
// Output pixel (X, Y) is the mean of the source over its footprint
// [X sx, (X + 1) sx) x [Y sy, (Y + 1) sy), sx = in_width / out_width,
// sy = in_height / out_height, each source pixel weighted by the area it
// shares with the footprint. Everything is integer: coordinates are counted
// in units of 1/out_width (1/out_height) source pixel, so a footprint starts
// at X * in_width, a source column i spans [i out_width, (i + 1) out_width),
// and the overlaps are exact. Each footprint row is averaged first, rounded
// to 1/256 grey level, then the rows are averaged and rounded to a grey
// level (ties up). With both sides at most 65,535 every intermediate fits a
// u32, so the shader and the CPU reference agree bit for bit.

const WG: u32 = 64u;

struct Params {
    in_width: u32,
    in_height: u32,
    out_width: u32,
    out_height: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> src: array<u32>; // 4 pixels per word, little-endian bytes
@group(0) @binding(2) var<storage, read_write> dst: array<u32>;

@compute @workgroup_size(64)
fn downsample(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let word = invocation_from_folded(lid, wid, nwg, WG);
    let total = params.out_width * params.out_height;
    if word * 4u >= total {
        return;
    }
    var packed = 0u;
    for (var k = 0u; k < 4u; k = k + 1u) {
        let o = word * 4u + k;
        if o < total {
            packed = packed | (level_pixel(o) << (8u * k));
        }
    }
    dst[word] = packed;
}

fn level_pixel(o: u32) -> u32 {
    let iw = params.in_width;
    let ih = params.in_height;
    let ow = params.out_width;
    let oh = params.out_height;
    let ox = o % ow;
    let oy = o / ow;
    // Footprint, in 1/ow (1/oh) source-pixel units, and the pixels it touches.
    let xa = ox * iw;
    let xb = xa + iw;
    let ya = oy * ih;
    let yb = ya + ih;
    let i0 = xa / ow;
    let i1 = (xb - 1u) / ow;
    let j0 = ya / oh;
    let j1 = (yb - 1u) / oh;
    var acc = 0u;
    for (var j = j0; j <= j1; j = j + 1u) {
        let wy = min(yb, (j + 1u) * oh) - max(ya, j * oh);
        var row = 0u;
        for (var i = i0; i <= i1; i = i + 1u) {
            let wx = min(xb, (i + 1u) * ow) - max(xa, i * ow);
            let k = j * iw + i;
            row = row + wx * byte_of_word(src[k >> 2u], k);
        }
        // Row mean in 1/256 grey levels (weights sum to iw), rounded.
        acc = acc + wy * ((row * 256u + iw / 2u) / iw);
    }
    // Rows' weights sum to ih.
    return (acc + ih * 128u) / (ih * 256u);
}
