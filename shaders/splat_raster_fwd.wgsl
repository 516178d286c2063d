// Forward rasterization of depth-sorted 2D Gaussian splats, one 16 x 16
// workgroup per tile (host: src/kernels/splat_raster_fwd.rs).
//
//   rasterize : each invocation owns one pixel and composites the tile's
//               intersections front to back: alpha = min(MAX_ALPHA,
//               opacity exp(-q / 2)), skipped below MIN_ALPHA; compositing
//               stops before a splat that would take the transmittance under
//               MIN_TRANSMITTANCE. The tile's records are loaded into
//               workgroup memory 256 at a time, each invocation loading one,
//               and the workgroup stops loading once all its pixels are done.
//               Writes the image with the background composited, the final
//               transmittance, the depth composited like a colour over a
//               zero background (sum of d alpha T: the expected depth is
//               that over 1 - T, which the depth loss forms) and one past
//               the last composited position (relative to the tile's range
//               start) per pixel.
//
// The equirectangular camera (params.wrap = W, its width; 0 for the pinhole,
// which skips it) is periodic across: d.x is taken from the mean's periodic
// image nearest to the pixel (wrapped into [-W/2, W/2), wrap_periodic in
// common.wgsl), so a splat straddling the ±180° seam is drawn, and gets its
// gradient, on both sides (splat_intersect bins it to the tiles of both).
// The mean's gradient keeps its form: d(d.x)/d(mean.x) = -1 either way.
//
// Intersections reach a record through two indices: `isect_value[k]` is the
// pre-sort emission index of sorted intersection k, `isect_gaussian[e]` the
// Gaussian of emission e (the backward pass writes one gradient slot per
// emission index, so it needs both).

const TILE: u32 = 16u;
const BATCH: u32 = 256u;
const MIN_ALPHA: f32 = 0.003921568627450980; // 1 / 255
const MAX_ALPHA: f32 = 0.99;
const MIN_TRANSMITTANCE: f32 = 1e-4;

struct Params {
    width: u32,
    height: u32,
    tiles_x: u32,
    tiles: u32,
    background: vec4<f32>, // rgb, w unused
    wrap: u32,          // the period across in pixels: W for ERP, 0 for pinhole
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> splats: array<Splat2d>;
@group(0) @binding(2) var<storage, read> isect_value: array<u32>;
@group(0) @binding(3) var<storage, read> isect_gaussian: array<u32>;
@group(0) @binding(4) var<storage, read> ranges: array<u32>;
@group(0) @binding(5) var<storage, read_write> image: array<f32>;
@group(0) @binding(6) var<storage, read_write> final_t: array<f32>;
@group(0) @binding(7) var<storage, read_write> last_contributor: array<u32>;
@group(0) @binding(8) var<storage, read_write> depth_out: array<f32>;

var<workgroup> rec_mean_ab: array<vec4<f32>, 256>; // mean.xy, conic a, b
var<workgroup> rec_c_rgb: array<vec4<f32>, 256>;   // conic c, colour
var<workgroup> rec_opacity_depth: array<vec2<f32>, 256>;
var<workgroup> done_count: atomic<u32>;
var<workgroup> broadcast: u32;
var<workgroup> tile_range: vec2<u32>;

@compute @workgroup_size(16, 16)
fn rasterize(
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
        atomicStore(&done_count, 0u);
        tile_range = vec2<u32>(ranges[2u * tile], ranges[2u * tile + 1u]);
    }
    let range = workgroupUniformLoad(&tile_range);
    var done = !inside;
    if done {
        atomicAdd(&done_count, 1u);
    }
    var t = 1.0;
    var colour = vec3<f32>(0.0);
    var depth = 0.0;
    var last = 0u;
    for (var base = range.x; base < range.y; base = base + BATCH) {
        // Everyone is past the previous batch (and has counted itself done).
        workgroupBarrier();
        if lid == 0u {
            broadcast = atomicLoad(&done_count);
        }
        if workgroupUniformLoad(&broadcast) == TILE * TILE {
            break;
        }
        let k = base + lid;
        if k < range.y {
            let s = splats[isect_gaussian[isect_value[k]]];
            rec_mean_ab[lid] = vec4<f32>(s.mean_x, s.mean_y, s.conic_a, s.conic_b);
            rec_c_rgb[lid] = vec4<f32>(s.conic_c, s.colour_r, s.colour_g, s.colour_b);
            rec_opacity_depth[lid] = vec2<f32>(s.opacity, s.depth);
        }
        workgroupBarrier();
        if !done {
            let count = min(BATCH, range.y - base);
            for (var j = 0u; j < count; j = j + 1u) {
                let mab = rec_mean_ab[j];
                let crgb = rec_c_rgb[j];
                var d = centre - mab.xy;
                if params.wrap != 0u {
                    d.x = wrap_periodic(d.x, f32(params.wrap));
                }
                let q = mab.z * d.x * d.x + 2.0 * mab.w * d.x * d.y + crgb.x * d.y * d.y;
                if q < 0.0 {
                    continue; // not positive definite here
                }
                let od = rec_opacity_depth[j];
                let alpha = min(MAX_ALPHA, od.x * exp(-0.5 * q));
                if alpha < MIN_ALPHA {
                    continue;
                }
                let t_next = t * (1.0 - alpha);
                if t_next < MIN_TRANSMITTANCE {
                    done = true;
                    break;
                }
                colour = colour + crgb.yzw * (alpha * t);
                depth = depth + od.y * (alpha * t);
                t = t_next;
                last = base - range.x + j + 1u;
            }
            if done {
                atomicAdd(&done_count, 1u);
            }
        }
    }
    if inside {
        let p = py * params.width + px;
        let c = colour + t * params.background.xyz;
        image[3u * p] = c.x;
        image[3u * p + 1u] = c.y;
        image[3u * p + 2u] = c.z;
        final_t[p] = t;
        depth_out[p] = depth;
        last_contributor[p] = last;
    }
}
