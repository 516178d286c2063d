// Backward rasterization: the loss gradient with respect to every 2D splat's
// mean, conic, colour, opacity and depth, deterministic and without float
// atomics (host: src/kernels/splat_raster_bwd.rs).
//
//   rasterize_backward : one 16 x 16 workgroup per tile, one pixel per
//       invocation, walking the tile's intersections back to front from the
//       tile's largest last contributor. Each pixel starts from its final
//       transmittance and recovers the transmittance in front of each splat
//       by division, T_i = T_(i+1) / (1 - alpha_i), which is safe because
//       alpha <= MAX_ALPHA = 0.99 divides by at least 0.01. It keeps the
//       colour composited behind the splat (normalised by T_(i+1)) to form
//       dC/dalpha, background term included. With a depth loss
//       (params.with_depth = 1) the pixel also has v_depth = (dL/dD,
//       dL/dT_final) for the depth composited over a zero background, D =
//       sum d alpha T: the depth is walked like a fourth colour and dL/dT_final
//       joins the background's term. The 256 pixels' contributions
//       to one splat are summed in workgroup memory in a fixed order (16
//       pixels at a time per field, then the 16 partials: two barriers per
//       splat), and the sum is written to the gradient slot of the
//       intersection's emission index: one 10-float slot per intersection
//       (40 bytes), every slot of the tile written (zeros where no pixel of
//       the tile reached the splat).
//   sum_slots : one 64-wide workgroup per depth-ranked Gaussian sums its
//       slots, which are contiguous in emission order ([offsets[r],
//       offsets[r] + counts[r])), lane l taking slots l, l + 64, ..., then a
//       fixed tree over the lanes; Gaussians without intersections get zeros.
//
// The equirectangular camera (params.wrap = W, its width; 0 for the pinhole,
// which skips it) is periodic across: d.x is taken from the mean's periodic
// image nearest to the pixel (wrapped into [-W/2, W/2), wrap_periodic in
// common.wgsl), so a splat straddling the ±180° seam is drawn, and gets its
// gradient, on both sides (splat_intersect bins it to the tiles of both).
// The mean's gradient keeps its form: d(d.x)/d(mean.x) = -1 either way.
//
// Where alpha was clamped to MAX_ALPHA its derivative with respect to the
// opacity and the Gaussian's falloff is zero, and the mean and conic get no
// gradient from that pixel (the exact derivative of the clamp). The conic's
// off-diagonal gradient is with respect to the stored b, which appears twice
// in q = a dx² + 2 b dx dy + c dy².

const TILE: u32 = 16u;
const BATCH: u32 = 128u;
const LANES: u32 = 64u;
const MIN_ALPHA: f32 = 0.003921568627450980; // 1 / 255
const MAX_ALPHA: f32 = 0.99;
const SLOT: u32 = 10u; // floats per gradient (omnisplat::splat::Splat2dGrad)

struct Params {
    width: u32,
    height: u32,
    tiles_x: u32,
    tiles: u32,         // rasterize_backward: tiles; sum_slots: Gaussians
    background: vec4<f32>, // rgb, w unused
    wrap: u32,          // the period across in pixels: W for ERP, 0 for pinhole
    with_depth: u32,    // 1: v_depth holds the depth loss's gradients; 0: none (unread)
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
// rasterize_backward
@group(0) @binding(1) var<storage, read> splats: array<Splat2d>;
@group(0) @binding(2) var<storage, read> isect_value: array<u32>;
@group(0) @binding(3) var<storage, read> isect_gaussian: array<u32>;
@group(0) @binding(4) var<storage, read> ranges: array<u32>;
@group(0) @binding(5) var<storage, read> final_t: array<f32>;
@group(0) @binding(6) var<storage, read> last_contributor: array<u32>;
@group(0) @binding(7) var<storage, read> v_image: array<f32>;
@group(0) @binding(8) var<storage, read_write> slot_grads: array<f32>;
// sum_slots
@group(0) @binding(9) var<storage, read> ranked: array<u32>;
@group(0) @binding(10) var<storage, read> offsets: array<u32>;
@group(0) @binding(11) var<storage, read> counts: array<u32>;
@group(0) @binding(12) var<storage, read> slots_in: array<f32>;
@group(0) @binding(13) var<storage, read_write> grads: array<f32>;
// rasterize_backward, read when params.with_depth = 1: per pixel
// (dL/d depth render, dL/d final transmittance).
@group(0) @binding(14) var<storage, read> v_depth: array<f32>;

var<workgroup> rec_mean_ab: array<vec4<f32>, 128>; // mean.xy, conic a, b
var<workgroup> rec_c_rgb: array<vec4<f32>, 128>;   // conic c, colour
var<workgroup> rec_opacity_depth: array<vec2<f32>, 128>;
// rasterize_backward: each invocation's 10 terms for the current splat,
// field-major (terms[f * 256 + pixel]), then 16 partial sums per field.
// (With the records: 16,012 of the 16,384 bytes WebGPU guarantees.)
var<workgroup> terms: array<f32, 2560>;
var<workgroup> partial: array<f32, 160>;
// sum_slots: per-lane sums being folded, (mean.xy, conic a, b), (conic c,
// rgb), (opacity, depth).
var<workgroup> red0: array<vec4<f32>, 64>;
var<workgroup> red1: array<vec4<f32>, 64>;
var<workgroup> red2: array<vec2<f32>, 64>;
var<workgroup> max_last: atomic<u32>;
var<workgroup> broadcast: u32;
var<workgroup> tile_range: vec2<u32>;

// Sixteen consecutive terms, in order (unrolled: no loop iterations).
fn sum16(at: u32) -> f32 {
    let a = (terms[at] + terms[at + 1u]) + (terms[at + 2u] + terms[at + 3u]);
    let b = (terms[at + 4u] + terms[at + 5u]) + (terms[at + 6u] + terms[at + 7u]);
    let c = (terms[at + 8u] + terms[at + 9u]) + (terms[at + 10u] + terms[at + 11u]);
    let d = (terms[at + 12u] + terms[at + 13u]) + (terms[at + 14u] + terms[at + 15u]);
    return (a + b) + (c + d);
}

fn sum16_partial(at: u32) -> f32 {
    let a = (partial[at] + partial[at + 1u]) + (partial[at + 2u] + partial[at + 3u]);
    let b = (partial[at + 4u] + partial[at + 5u]) + (partial[at + 6u] + partial[at + 7u]);
    let c = (partial[at + 8u] + partial[at + 9u]) + (partial[at + 10u] + partial[at + 11u]);
    let d = (partial[at + 12u] + partial[at + 13u]) + (partial[at + 14u] + partial[at + 15u]);
    return (a + b) + (c + d);
}

fn fold(lid: u32, stride: u32) {
    workgroupBarrier();
    if lid < stride {
        red0[lid] = red0[lid] + red0[lid + stride];
        red1[lid] = red1[lid] + red1[lid + stride];
        red2[lid] = red2[lid] + red2[lid + stride];
    }
}

@compute @workgroup_size(16, 16)
fn rasterize_backward(
    @builtin(local_invocation_id) lxy: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let tile = workgroup_from_folded(wid, nwg);
    if tile >= params.tiles {
        return;
    }
    let px = (tile % params.tiles_x) * TILE + lxy.x;
    let py = (tile / params.tiles_x) * TILE + lxy.y;
    let inside = px < params.width && py < params.height;
    let centre = vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);
    if lid == 0u {
        atomicStore(&max_last, 0u);
        tile_range = vec2<u32>(ranges[2u * tile], ranges[2u * tile + 1u]);
    }
    let range = workgroupUniformLoad(&tile_range);
    var t = 1.0;
    var t_final = 1.0;
    var last = 0u;
    var v = vec3<f32>(0.0);
    // dL/dD and dL/dT_final of the depth loss.
    var v_d = vec2<f32>(0.0);
    if inside {
        let p = py * params.width + px;
        t = final_t[p];
        t_final = t;
        last = last_contributor[p];
        v = vec3<f32>(v_image[3u * p], v_image[3u * p + 1u], v_image[3u * p + 2u]);
        if params.with_depth != 0u {
            v_d = vec2<f32>(v_depth[2u * p], v_depth[2u * p + 1u]);
        }
    }
    atomicMax(&max_last, last);
    workgroupBarrier();
    if lid == 0u {
        broadcast = min(atomicLoad(&max_last), range.y - range.x);
    }
    let end = workgroupUniformLoad(&broadcast);
    // Positions no pixel of the tile reached: zero slots.
    for (var k = range.x + end + lid; k < range.y; k = k + TILE * TILE) {
        let e = isect_value[k];
        for (var f = 0u; f < SLOT; f = f + 1u) {
            slot_grads[SLOT * e + f] = 0.0;
        }
    }
    // dL/dT_final: the background's colour and the depth loss's term.
    let bg_v = dot(params.background.xyz, v) + v_d.y;
    // Colour and depth behind the current splat, over the transmittance in
    // front of it.
    var behind = vec3<f32>(0.0);
    var behind_d = 0.0;
    var hi = end;
    while hi > 0u {
        let lo = hi - min(hi, BATCH);
        workgroupBarrier();
        if lid < hi - lo {
            let s = splats[isect_gaussian[isect_value[range.x + lo + lid]]];
            rec_mean_ab[lid] = vec4<f32>(s.mean_x, s.mean_y, s.conic_a, s.conic_b);
            rec_c_rgb[lid] = vec4<f32>(s.conic_c, s.colour_r, s.colour_g, s.colour_b);
            rec_opacity_depth[lid] = vec2<f32>(s.opacity, s.depth);
        }
        workgroupBarrier();
        for (var j = hi - lo; j > 0u; j = j - 1u) {
            let pos = lo + j - 1u;
            var g0 = vec4<f32>(0.0);
            var g1 = vec4<f32>(0.0);
            var g2 = vec2<f32>(0.0);
            if pos < last {
                let mab = rec_mean_ab[j - 1u];
                let crgb = rec_c_rgb[j - 1u];
                let od = rec_opacity_depth[j - 1u];
                let o = od.x;
                var d = centre - mab.xy;
                if params.wrap != 0u {
                    d.x = wrap_periodic(d.x, f32(params.wrap));
                }
                let q = mab.z * d.x * d.x + 2.0 * mab.w * d.x * d.y + crgb.x * d.y * d.y;
                let falloff = exp(-0.5 * q);
                let raw = o * falloff;
                let alpha = min(MAX_ALPHA, raw);
                if q >= 0.0 && alpha >= MIN_ALPHA {
                    let one_minus = 1.0 - alpha;
                    t = t / one_minus;
                    let rgb = crgb.yzw;
                    let v_alpha = t * (dot(rgb - behind, v) + (od.y - behind_d) * v_d.x)
                        - t_final * bg_v / one_minus;
                    behind = alpha * rgb + one_minus * behind;
                    behind_d = alpha * od.y + one_minus * behind_d;
                    g1 = vec4<f32>(0.0, alpha * t * v);
                    g2.y = alpha * t * v_d.x;
                    if raw <= MAX_ALPHA {
                        g2.x = falloff * v_alpha;
                        let v_q = -0.5 * raw * v_alpha;
                        g0 = vec4<f32>(
                            -2.0 * v_q * (mab.z * d.x + mab.w * d.y),
                            -2.0 * v_q * (mab.w * d.x + crgb.x * d.y),
                            v_q * d.x * d.x,
                            2.0 * v_q * d.x * d.y,
                        );
                        g1.x = v_q * d.y * d.y;
                    }
                }
            }
            terms[lid] = g0.x;
            terms[256u + lid] = g0.y;
            terms[512u + lid] = g0.z;
            terms[768u + lid] = g0.w;
            terms[1024u + lid] = g1.x;
            terms[1280u + lid] = g1.y;
            terms[1536u + lid] = g1.z;
            terms[1792u + lid] = g1.w;
            terms[2048u + lid] = g2.x;
            terms[2304u + lid] = g2.y;
            // A fixed two-level sum: 160 invocations add 16 pixels of one
            // field each, then 10 add the 16 partials of their field. Two
            // barriers per splat, and no loop (llvmpipe's budget of 65,535
            // loop iterations per invocation is one per splat here).
            workgroupBarrier();
            if lid < 160u {
                partial[lid] = sum16((lid / 16u) * 256u + (lid % 16u) * 16u);
            }
            workgroupBarrier();
            if lid < SLOT {
                slot_grads[SLOT * isect_value[range.x + pos] + lid] = sum16_partial(lid * 16u);
            }
        }
        hi = lo;
    }
}

@compute @workgroup_size(64)
fn sum_slots(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let r = workgroup_from_folded(wid, nwg);
    if r >= params.tiles {
        return;
    }
    let first = offsets[r];
    let count = counts[r];
    var a = vec4<f32>(0.0);
    var b = vec4<f32>(0.0);
    var c = vec2<f32>(0.0);
    for (var k = lid; k < count; k = k + LANES) {
        let at = SLOT * (first + k);
        a = a + vec4<f32>(slots_in[at], slots_in[at + 1u], slots_in[at + 2u], slots_in[at + 3u]);
        b = b + vec4<f32>(slots_in[at + 4u], slots_in[at + 5u], slots_in[at + 6u], slots_in[at + 7u]);
        c = c + vec2<f32>(slots_in[at + 8u], slots_in[at + 9u]);
    }
    red0[lid] = a;
    red1[lid] = b;
    red2[lid] = c;
    fold(lid, 32u);
    fold(lid, 16u);
    fold(lid, 8u);
    fold(lid, 4u);
    fold(lid, 2u);
    fold(lid, 1u);
    workgroupBarrier();
    if lid == 0u {
        let base = SLOT * ranked[r];
        let a = red0[0];
        let b = red1[0];
        grads[base] = a.x;
        grads[base + 1u] = a.y;
        grads[base + 2u] = a.z;
        grads[base + 3u] = a.w;
        grads[base + 4u] = b.x;
        grads[base + 5u] = b.y;
        grads[base + 6u] = b.z;
        grads[base + 7u] = b.w;
        grads[base + 8u] = red2[0].x;
        grads[base + 9u] = red2[0].y;
    }
}
