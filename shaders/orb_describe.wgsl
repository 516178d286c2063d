// ORB description: orientation by intensity centroid and a rotated-BRIEF
// 256-bit descriptor (8 u32 words) for each keypoint of a grey image.
//
// Orientation: m10 = sum x I, m01 = sum y I over the disc of radius 15; the
// rotation is (c, s) = (m10, m01) / |(m10, m01)| (no trigonometry, so both
// implementations agree closely); a flat patch keeps (1, 0).
// Bit k compares the pattern pair k rotated by (c, s), each point rounded as
// floor(v + 0.5) and clamped into the image: bit = I(a) < I(b).

const WG: u32 = 64u;
const RADIUS: i32 = 15;

struct Params {
    width: u32,
    height: u32,
    n: u32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> gray: array<u32>; // 4 pixels per word, little-endian bytes
@group(0) @binding(2) var<storage, read> keypoints: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read> pattern: array<vec4<i32>>; // 256 pairs (ax, ay, bx, by)
@group(0) @binding(4) var<storage, read_write> descriptors: array<u32>; // 8 per keypoint
@group(0) @binding(5) var<storage, read_write> angles: array<vec2<f32>>; // (cos, sin)

fn px(x: i32, y: i32) -> f32 {
    let xc = clamp(x, 0, i32(params.width) - 1);
    let yc = clamp(y, 0, i32(params.height) - 1);
    let i = u32(yc) * params.width + u32(xc);
    return f32(byte_of_word(gray[i >> 2u], i));
}

fn rotated(p: vec2<i32>, c: f32, s: f32) -> vec2<i32> {
    let x = f32(p.x);
    let y = f32(p.y);
    return vec2<i32>(i32(floor(c * x - s * y + 0.5)), i32(floor(s * x + c * y + 0.5)));
}

@compute @workgroup_size(64)
fn describe(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let k = invocation_from_folded(lid, wid, nwg, WG);
    if k >= params.n {
        return;
    }
    let kp = vec2<i32>(keypoints[k]);
    var m10 = 0.0;
    var m01 = 0.0;
    for (var dy = -RADIUS; dy <= RADIUS; dy = dy + 1) {
        for (var dx = -RADIUS; dx <= RADIUS; dx = dx + 1) {
            if dx * dx + dy * dy <= RADIUS * RADIUS {
                let v = px(kp.x + dx, kp.y + dy);
                m10 = m10 + f32(dx) * v;
                m01 = m01 + f32(dy) * v;
            }
        }
    }
    let norm = sqrt(m10 * m10 + m01 * m01);
    var c = 1.0;
    var s = 0.0;
    if norm > 0.0 {
        c = m10 / norm;
        s = m01 / norm;
    }
    angles[k] = vec2<f32>(c, s);
    for (var w = 0u; w < 8u; w = w + 1u) {
        var word = 0u;
        for (var b = 0u; b < 32u; b = b + 1u) {
            let pair = pattern[w * 32u + b];
            let pa = kp + rotated(pair.xy, c, s);
            let pb = kp + rotated(pair.zw, c, s);
            if px(pa.x, pa.y) < px(pb.x, pb.y) {
                word = word | (1u << b);
            }
        }
        descriptors[8u * k + w] = word;
    }
}
