// FAST-9 corners with a Harris score, then 3x3 non-maximum suppression: the
// detection half of ORB on one grey image (one u32 per pixel, 0..255).
//
//   fast_harris : a pixel is a FAST-9 corner when 9 contiguous pixels of the
//                 16 on its radius-3 Bresenham circle are all brighter than
//                 centre + t or all darker than centre - t. Corners get the
//                 Harris response det(M) - 0.04 trace(M)^2 of the 7x7 window
//                 of central-difference gradients (M summed row by row, as
//                 the reference does); everything else, and pixels within 6
//                 of the border (circle + window), scores 0.
//   nms         : a score survives when it beats its 8 neighbours; ties go to
//                 the pixel that comes first in row-major order.

const WG: u32 = 256u;
const BORDER: i32 = 6;

struct Params {
    width: u32,
    height: u32,
    threshold: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> gray: array<u32>; // 4 pixels per word, little-endian bytes
@group(0) @binding(2) var<storage, read_write> score: array<f32>;
@group(0) @binding(3) var<storage, read> score_in: array<f32>;
@group(0) @binding(4) var<storage, read_write> kept: array<f32>;

// The 16 circle offsets, clockwise from the top.
const CX = array<i32, 16>(0, 1, 2, 3, 3, 3, 2, 1, 0, -1, -2, -3, -3, -3, -2, -1);
const CY = array<i32, 16>(-3, -3, -2, -1, 0, 1, 2, 3, 3, 3, 2, 1, 0, -1, -2, -3);

fn px(x: i32, y: i32) -> i32 {
    let i = u32(y) * params.width + u32(x);
    return i32(byte_of_word(gray[i >> 2u], i));
}

fn is_fast9(x: i32, y: i32) -> bool {
    let c = px(x, y);
    let t = i32(params.threshold);
    var bright = 0u; // bit k: circle pixel k is brighter than c + t
    var dark = 0u;
    for (var k = 0; k < 16; k = k + 1) {
        let v = px(x + CX[k], y + CY[k]);
        if v > c + t {
            bright = bright | (1u << u32(k));
        }
        if v < c - t {
            dark = dark | (1u << u32(k));
        }
    }
    // An arc of 9 on a ring of 16: test every start on the doubled mask.
    let b2 = bright | (bright << 16u);
    let d2 = dark | (dark << 16u);
    for (var s = 0u; s < 16u; s = s + 1u) {
        let arc = 0x1ffu << s;
        if (b2 & arc) == arc || (d2 & arc) == arc {
            return true;
        }
    }
    return false;
}

fn harris(x: i32, y: i32) -> f32 {
    var sxx = 0.0;
    var syy = 0.0;
    var sxy = 0.0;
    for (var dy = -3; dy <= 3; dy = dy + 1) {
        for (var dx = -3; dx <= 3; dx = dx + 1) {
            let gx = f32(px(x + dx + 1, y + dy) - px(x + dx - 1, y + dy)) * 0.5;
            let gy = f32(px(x + dx, y + dy + 1) - px(x + dx, y + dy - 1)) * 0.5;
            sxx = sxx + gx * gx;
            syy = syy + gy * gy;
            sxy = sxy + gx * gy;
        }
    }
    let tr = sxx + syy;
    return sxx * syy - sxy * sxy - 0.04 * tr * tr;
}

@compute @workgroup_size(256)
fn fast_harris(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.width * params.height {
        return;
    }
    let x = i32(i % params.width);
    let y = i32(i / params.width);
    var s = 0.0;
    let inside = x >= BORDER && y >= BORDER && x < i32(params.width) - BORDER && y < i32(params.height) - BORDER;
    if inside && is_fast9(x, y) {
        // Corners always score above 0, so 0 can mean "none".
        s = max(harris(x, y), 1e-6);
    }
    score[i] = s;
}

@compute @workgroup_size(256)
fn nms(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.width * params.height {
        return;
    }
    let s = score_in[i];
    let x = i32(i % params.width);
    let y = i32(i / params.width);
    var keep = s > 0.0;
    for (var dy = -1; dy <= 1; dy = dy + 1) {
        for (var dx = -1; dx <= 1; dx = dx + 1) {
            let nx = x + dx;
            let ny = y + dy;
            if (dx == 0 && dy == 0) || nx < 0 || ny < 0 || nx >= i32(params.width) || ny >= i32(params.height) {
                continue;
            }
            let o = score_in[u32(ny) * params.width + u32(nx)];
            let earlier = dy < 0 || (dy == 0 && dx < 0);
            if o > s || (o == s && earlier) {
                keep = false;
            }
        }
    }
    kept[i] = select(0.0, s, keep);
}
