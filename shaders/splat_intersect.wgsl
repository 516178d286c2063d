// Tile binning of 2D Gaussian splats (host: src/kernels/splat_intersect.rs).
//
//   depth_keys  : per Gaussian, the sort key of its depth (positive f32 bits
//                 order as u32; culled records get 0xffffffff) and its index,
//                 for a stable radix sort that leaves them by depth, ties by
//                 index.
//   count_tiles : per depth-ranked Gaussian, how many tiles it touches. One
//                 64-wide workgroup per Gaussian: lane l tests the tiles l,
//                 l + 64, ... of the Gaussian's tile box, so a splat covering
//                 every tile of a 4K image stays far inside llvmpipe's limit
//                 of 65,535 loop iterations per invocation.
//   emit        : per depth-ranked Gaussian, one (tile id, intersection index)
//                 pair per touched tile at its scanned offset, in row-major
//                 order of its tile box (columns from x0 on, modulo tiles_x
//                 where the box wraps; a workgroup scan per round of 64
//                 tiles keeps that order, so intersection indices are
//                 deterministic), and the Gaussian of each intersection.
//   tile_ranges : over the intersections sorted by tile (stable, so by depth
//                 within a tile), the [start, end) of each tile; the host
//                 clears the ranges first, so tiles without any stay [0, 0).
//
// The ellipse-tile test is conservative: a Gaussian touches a tile when the
// minimum over the tile's rectangle of pixel centres of q(d) = dᵀ conic d
// (d = centre - mean) is at most q_max = 2 ln(opacity / MIN_ALPHA), that is
// when some point of the rectangle could get alpha >= MIN_ALPHA. The minimum
// of that convex quadratic over a box is 0 when the mean is inside, else the
// least of its minima along the four edges; a small margin (relative to the
// magnitude of q's terms) keeps f32 rounding from ever dropping a pair that
// contributes. Only the tiles within mean ± extent are tested.
//
// The equirectangular camera (params.wrap = W, its width; 0 for the
// pinhole, whose arithmetic is untouched by it) is periodic across: the
// rasterizer measures each pixel from the mean's periodic image nearest to
// it (dx wrapped into [-W/2, W/2)). So here the pixel columns
// floor(mean - extent) ..= floor(mean + extent) are taken modulo W: one run
// of tile columns, or two joined across the seam (the box's x0 + k may pass
// tiles_x; its tile column is (x0 + k) mod tiles_x, so the row-major order
// is x0 .. tiles_x - 1, then 0 .. on, the same on the host), or every
// column when the runs meet or 2 extent >= W. touches() tests the tile's
// pixel centres as the rasterizer will see them: their offsets from the
// nearest image of the mean, one box, or two where the tile straddles the
// mean's antipode (offsets near +W/2 and near -W/2). The poles need nothing
// more: the projection's extent comes from the exact Jacobian, so a splat
// near a pole is as wide as the columns it reaches (all of them close
// enough to it).

const TILE: u32 = 16u;
const LANES: u32 = 64u;
const WG: u32 = 256u;
const MIN_ALPHA: f32 = 0.003921568627450980; // 1 / 255
const CULLED_KEY: u32 = 0xffffffffu;
// Relative and absolute slack of the tile test (see the header).
const MARGIN_REL: f32 = 1e-4;
const MARGIN_ABS: f32 = 1e-4;

struct Params {
    n: u32,             // Gaussians
    width: u32,
    height: u32,
    tiles_x: u32,
    tiles_y: u32,
    intersections: u32, // tile_ranges: the intersection count
    wrap: u32,          // the period across in pixels: W for ERP, 0 for pinhole
    _pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> splats: array<Splat2d>;
// depth_keys
@group(0) @binding(2) var<storage, read_write> depth_key: array<u32>;
@group(0) @binding(3) var<storage, read_write> depth_value: array<u32>;
// count_tiles, emit: Gaussian indices by depth rank
@group(0) @binding(4) var<storage, read> ranked: array<u32>;
@group(0) @binding(5) var<storage, read_write> counts: array<u32>;
// emit
@group(0) @binding(6) var<storage, read> offsets: array<u32>;
@group(0) @binding(7) var<storage, read_write> tile_key: array<u32>;
@group(0) @binding(8) var<storage, read_write> isect_value: array<u32>;
@group(0) @binding(9) var<storage, read_write> isect_gaussian: array<u32>;
// tile_ranges
@group(0) @binding(10) var<storage, read> sorted_tile: array<u32>;
@group(0) @binding(11) var<storage, read_write> ranges: array<u32>; // [start, end) per tile

var<workgroup> lane_sum: array<u32, 64>;
var<workgroup> box_tiles: u32;

fn is_culled(s: Splat2d) -> bool {
    return !(s.extent_x > 0.0 || s.extent_y > 0.0);
}

// The Gaussian's tile box (x0, y0, columns, rows), or zero columns when it
// touches nothing: culled, too faint to reach MIN_ALPHA, or off the image.
// Scaling by 1/16 is exact, so the host's f32 reference finds the same box.
fn tile_box(s: Splat2d) -> vec4<u32> {
    if is_culled(s) || !(s.opacity >= MIN_ALPHA) {
        return vec4<u32>(0u);
    }
    if params.wrap != 0u {
        return tile_box_wrapped(s);
    }
    let lo = (vec2<f32>(s.mean_x, s.mean_y) - vec2<f32>(s.extent_x, s.extent_y)) * (1.0 / f32(TILE));
    let hi = (vec2<f32>(s.mean_x, s.mean_y) + vec2<f32>(s.extent_x, s.extent_y)) * (1.0 / f32(TILE));
    let last = vec2<f32>(f32(params.tiles_x - 1u), f32(params.tiles_y - 1u));
    if hi.x < 0.0 || hi.y < 0.0 || lo.x >= last.x + 1.0 || lo.y >= last.y + 1.0 {
        return vec4<u32>(0u);
    }
    let a = vec2<u32>(max(floor(lo), vec2<f32>(0.0)));
    let b = vec2<u32>(min(floor(hi), last));
    return vec4<u32>(a.x, a.y, b.x - a.x + 1u, b.y - a.y + 1u);
}

// tile_box for the equirectangular camera (see the header). Rows as the
// pinhole's; columns from the integer pixel columns of mean ± extent modulo
// W (clamped to ±2^24 first, where f32 has no fractions left, so the
// conversion is defined; the host clamps alike).
fn tile_box_wrapped(s: Splat2d) -> vec4<u32> {
    let lo_y = (s.mean_y - s.extent_y) * (1.0 / f32(TILE));
    let hi_y = (s.mean_y + s.extent_y) * (1.0 / f32(TILE));
    let last_y = f32(params.tiles_y - 1u);
    if hi_y < 0.0 || lo_y >= last_y + 1.0 {
        return vec4<u32>(0u);
    }
    let y0 = u32(max(floor(lo_y), 0.0));
    let rows = u32(min(floor(hi_y), last_y)) - y0 + 1u;
    let all = vec4<u32>(0u, y0, params.tiles_x, rows);
    let w = i32(params.wrap);
    if 2.0 * s.extent_x >= f32(params.wrap) {
        return all;
    }
    let big = 16777216.0;
    let pl = i32(clamp(floor(s.mean_x - s.extent_x), -big, big));
    let ph = i32(clamp(floor(s.mean_x + s.extent_x), -big, big));
    let n = ph - pl; // columns after the first
    if n + 1 >= w {
        return all;
    }
    let a = ((pl % w) + w) % w;
    let b = a + n;
    let ta = u32(a) / TILE;
    if b < w {
        return vec4<u32>(ta, y0, u32(b) / TILE - ta + 1u, rows);
    }
    let tb = u32(b - w) / TILE;
    if tb >= ta {
        return all;
    }
    return vec4<u32>(ta, y0, params.tiles_x - ta + tb + 1u, rows);
}

// q and the magnitude of its terms at the point of the segment
// {fixed} x [lo, hi] (in the free coordinate) nearest the conic's minimum.
// `p` and `r` are the conic's diagonal entries for the fixed and the free
// coordinate.
fn edge_min(p: f32, b: f32, r: f32, fixed: f32, lo: f32, hi: f32) -> vec2<f32> {
    let t = clamp(-b * fixed / r, lo, hi);
    let q = p * fixed * fixed + 2.0 * b * fixed * t + r * t * t;
    let mag = p * fixed * fixed + 2.0 * abs(b * fixed * t) + r * t * t;
    return vec2<f32>(q, mag);
}

fn edge_passes(e: vec2<f32>, q_max: f32) -> bool {
    return e.x - MARGIN_REL * e.y - MARGIN_ABS <= q_max;
}

fn touches(s: Splat2d, tx: u32, ty: u32) -> bool {
    // Pixel centres of the tile, relative to the mean.
    let x0 = f32(tx * TILE) + 0.5 - s.mean_x;
    let x1 = f32(min(tx * TILE + TILE, params.width)) - 0.5 - s.mean_x;
    let y0 = f32(ty * TILE) + 0.5 - s.mean_y;
    let y1 = f32(min(ty * TILE + TILE, params.height)) - 0.5 - s.mean_y;
    if params.wrap == 0u {
        return box_touches(s, x0, x1, y0, y1);
    }
    // The offsets from the nearest image: u0 .. u0 + (columns - 1), less W
    // past the antipode +W/2.
    let w = f32(params.wrap);
    let u0 = wrap_periodic(x0, w);
    let u1 = u0 + f32(min(tx * TILE + TILE, params.width) - tx * TILE - 1u);
    if u1 < 0.5 * w {
        return box_touches(s, u0, u1, y0, y1);
    }
    return box_touches(s, u0, 0.5 * w, y0, y1) || box_touches(s, -0.5 * w, u1 - w, y0, y1);
}

// Whether some point of the box [x0, x1] x [y0, y1] of offsets from the
// mean could get alpha >= MIN_ALPHA (see the header).
fn box_touches(s: Splat2d, x0: f32, x1: f32, y0: f32, y1: f32) -> bool {
    let a = s.conic_a;
    let b = s.conic_b;
    let c = s.conic_c;
    if !(a > 0.0 && c > 0.0 && a * c - b * b > 0.0) {
        return true; // not positive definite: keep the pair (harmless)
    }
    if x0 <= 0.0 && 0.0 <= x1 && y0 <= 0.0 && 0.0 <= y1 {
        return true; // q_min = 0 and opacity >= MIN_ALPHA
    }
    let q_max = 2.0 * log(s.opacity / MIN_ALPHA);
    return edge_passes(edge_min(a, b, c, x0, y0, y1), q_max)
        || edge_passes(edge_min(a, b, c, x1, y0, y1), q_max)
        || edge_passes(edge_min(c, b, a, y0, x0, x1), q_max)
        || edge_passes(edge_min(c, b, a, y1, x0, x1), q_max);
}

@compute @workgroup_size(256)
fn depth_keys(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.n {
        return;
    }
    let s = splats[i];
    var key = bitcast<u32>(s.depth);
    if is_culled(s) {
        key = CULLED_KEY;
    }
    depth_key[i] = key;
    depth_value[i] = i;
}

@compute @workgroup_size(64)
fn count_tiles(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let r = workgroup_from_folded(wid, nwg);
    if r >= params.n {
        return;
    }
    let s = splats[ranked[r]];
    let box = tile_box(s);
    let total = box.z * box.w;
    var hits = 0u;
    for (var k = lid; k < total; k = k + LANES) {
        if touches(s, (box.x + k % box.z) % params.tiles_x, box.y + k / box.z) {
            hits = hits + 1u;
        }
    }
    lane_sum[lid] = hits;
    workgroupBarrier();
    if lid == 0u {
        var sum = 0u;
        for (var l = 0u; l < LANES; l = l + 1u) {
            sum = sum + lane_sum[l];
        }
        counts[r] = sum;
    }
}

@compute @workgroup_size(64)
fn emit(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let r = workgroup_from_folded(wid, nwg);
    if r >= params.n {
        return;
    }
    let g = ranked[r];
    let s = splats[g];
    let box = tile_box(s);
    if lid == 0u {
        box_tiles = box.z * box.w;
    }
    let total = workgroupUniformLoad(&box_tiles);
    var next = offsets[r];
    for (var base = 0u; base < total; base = base + LANES) {
        let k = base + lid;
        var hit = 0u;
        var tile = 0u;
        if k < total {
            let tx = (box.x + k % box.z) % params.tiles_x;
            let ty = box.y + k / box.z;
            tile = ty * params.tiles_x + tx;
            hit = select(0u, 1u, touches(s, tx, ty));
        }
        // Inclusive scan of the hits over the 64 lanes (Hillis-Steele).
        lane_sum[lid] = hit;
        workgroupBarrier();
        for (var off = 1u; off < LANES; off = off * 2u) {
            var v = 0u;
            if lid >= off {
                v = lane_sum[lid - off];
            }
            workgroupBarrier();
            lane_sum[lid] = lane_sum[lid] + v;
            workgroupBarrier();
        }
        if hit == 1u {
            let at = next + lane_sum[lid] - 1u;
            tile_key[at] = tile;
            isect_value[at] = at;
            isect_gaussian[at] = g;
        }
        next = next + lane_sum[LANES - 1u];
        workgroupBarrier();
    }
}

@compute @workgroup_size(256)
fn tile_ranges(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let k = invocation_from_folded(lid, wid, nwg, WG);
    let n = params.intersections;
    if k >= n {
        return;
    }
    let t = sorted_tile[k];
    if k == 0u || sorted_tile[k - 1u] != t {
        ranges[2u * t] = k;
    }
    if k + 1u == n || sorted_tile[k + 1u] != t {
        ranges[2u * t + 1u] = k + 1u;
    }
}
