// Colorize map points from one ERP frame, with occlusion.
//
//   splat_depth   : every point writes its range into a reduced-resolution
//                   ERP depth buffer over a small disc (its footprint at that
//                   range), keeping the minimum: atomicMax of the inverted f32
//                   bits (positive floats order like their bits, so inverted
//                   they order in reverse). A cleared (zero) word is an empty
//                   pixel, so the host clears the buffer on the device instead
//                   of uploading a "far" value per pixel every frame.
//                   The buffer has five planes: the point's own pixel goes to
//                   plane 0, every other pixel of its disc to the plane of the
//                   quadrant that pixel lies in as seen from the point (1..4).
//   sample_colour : a point is hidden when a nearer depth (beyond tolerance)
//                   is in its own pixel, or in two opposite quadrants around
//                   it (1 and 3, or 2 and 4): it lies between nearer points,
//                   so behind the surface they make. A visible point takes the
//                   frame's colour (bilinear, longitude wraps) if this frame
//                   sees it from closer than any frame before (best-of-several).
// Why quadrants: at grazing incidence (the ground ahead, a street wall) a
// surface's nearer points lie on one side of each of its points in the image,
// and a plain disc of the nearest depth made those nearer points hide the
// surface they belong to (on the demo log it left half the dense map within
// 30 m of a frame unseen). Behind a wall, nearer points lie all around. So the
// footprint can stay wide enough to close the gaps between a sparse
// occluder's points without eating the surfaces seen obliquely.
// The host launches both once per frame; one invocation owns one point's
// `best` entry, so there are no races, and atomicMax makes the depth buffer
// independent of scheduling.

const WG: u32 = 64u; // 64-wide: a 128 MiB point binding (8 M points) needs over 65,535 groups
const MAX_SPLAT: i32 = 4;

struct Params {
    n: u32,
    image_width: u32,
    image_height: u32,
    depth_width: u32,
    depth_height: u32,
    frame: u32,
    _pad0: u32,
    _pad1: u32,
    // T_cam_world: rows of R and t (w of each row = t component).
    row0: vec4<f32>,
    row1: vec4<f32>,
    row2: vec4<f32>,
    splat_m: f32,
    tol_abs: f32,
    tol_rel: f32,
    min_range: f32,
    // Rays with latitude below this (radians) are masked (camera mount, nadir).
    mask_below: f32,
    _pad2: f32,
    _pad3: f32,
    _pad4: f32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> points: array<vec4<f32>>;
// 5 planes of depth_width * depth_height words: own pixel, then quadrants 1..4.
@group(0) @binding(2) var<storage, read_write> depth: array<atomic<u32>>;
@group(0) @binding(3) var<storage, read> depth_in: array<u32>;
@group(0) @binding(4) var<storage, read> image: array<u32>;
@group(0) @binding(5) var<storage, read_write> best: array<u32>; // 3 per point: colour, range bits, frame

fn to_cam(p: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(
        dot(params.row0.xyz, p) + params.row0.w,
        dot(params.row1.xyz, p) + params.row1.w,
        dot(params.row2.xyz, p) + params.row2.w,
    );
}

fn depth_index(x: i32, y: i32) -> u32 {
    return erp_index(x, y, params.depth_width, params.depth_height);
}

// The plane a footprint pixel at offset (dx, dy) from its point writes: 0 for
// the point's own pixel, else its quadrant, half-open so that every other
// offset has exactly one and a quarter turn maps each quadrant to the next.
fn plane_of(dx: i32, dy: i32) -> u32 {
    if dx == 0 && dy == 0 {
        return 0u;
    }
    if dx > 0 && dy >= 0 {
        return 1u;
    }
    if dx <= 0 && dy > 0 {
        return 2u;
    }
    if dx < 0 && dy <= 0 {
        return 3u;
    }
    return 4u;
}

@compute @workgroup_size(64)
fn splat_depth(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.n {
        return;
    }
    let c = to_cam(points[i].xyz);
    let r = length(c);
    if r < params.min_range {
        return;
    }
    let px = erp_pixel(lon_lat(c), params.depth_width, params.depth_height);
    let centre = vec2<i32>(floor(px + vec2<f32>(0.5)));
    let px_angle = 2.0 * PI / f32(params.depth_width);
    let radius = min(i32(floor(atan(params.splat_m / r) / px_angle + 0.5)), MAX_SPLAT);
    let inverted = ~bitcast<u32>(r);
    let plane = params.depth_width * params.depth_height;
    for (var dy = -radius; dy <= radius; dy = dy + 1) {
        for (var dx = -radius; dx <= radius; dx = dx + 1) {
            if dx * dx + dy * dy <= radius * radius {
                let k = plane_of(dx, dy) * plane + depth_index(centre.x + dx, centre.y + dy);
                atomicMax(&depth[k], inverted);
            }
        }
    }
}

// Plane `q` of the depth buffer at pixel index k, as a range: an empty
// (zero) word is as far as a float goes, like the reference.
fn stored_depth(q: u32, k: u32) -> f32 {
    let w = depth_in[q * params.depth_width * params.depth_height + k];
    return select(bitcast<f32>(~w), 3.4028235e38, w == 0u);
}

// Whether range r lies beyond tolerance behind depth z (never behind an
// empty pixel: z + tolerance overflows to infinity).
fn behind(r: f32, z: f32) -> bool {
    return r > z + max(params.tol_abs, params.tol_rel * z);
}

fn texel(x: i32, y: i32) -> vec4<f32> {
    return unpack_rgba(image[erp_index(x, y, params.image_width, params.image_height)]);
}

@compute @workgroup_size(64)
fn sample_colour(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.n {
        return;
    }
    let c = to_cam(points[i].xyz);
    let r = length(c);
    if r < params.min_range {
        return;
    }
    let ll = lon_lat(c);
    if ll.y < params.mask_below {
        return;
    }
    let pd = erp_pixel(ll, params.depth_width, params.depth_height);
    let k = depth_index(i32(floor(pd.x + 0.5)), i32(floor(pd.y + 0.5)));
    let own = stored_depth(0u, k);
    let across_13 = max(stored_depth(1u, k), stored_depth(3u, k));
    let across_24 = max(stored_depth(2u, k), stored_depth(4u, k));
    if behind(r, own) || behind(r, across_13) || behind(r, across_24) {
        return; // occluded
    }
    if r >= bitcast<f32>(best[3u * i + 1u]) {
        return; // an earlier frame saw it from closer
    }
    let u = erp_pixel(ll, params.image_width, params.image_height);
    let x0 = floor(u.x);
    let y0 = floor(u.y);
    let fx = u.x - x0;
    let fy = u.y - y0;
    let xi = i32(x0);
    let yi = i32(y0);
    let top = texel(xi, yi) * (1.0 - fx) + texel(xi + 1, yi) * fx;
    let bottom = texel(xi, yi + 1) * (1.0 - fx) + texel(xi + 1, yi + 1) * fx;
    let col = top * (1.0 - fy) + bottom * fy;
    let q = vec4<u32>(clamp(floor(col + vec4<f32>(0.5)), vec4<f32>(0.0), vec4<f32>(255.0)));
    best[3u * i] = q.x | (q.y << 8u) | (q.z << 16u) | (q.w << 24u);
    best[3u * i + 1u] = bitcast<u32>(r);
    best[3u * i + 2u] = params.frame;
}
