// The LiDAR depth loss of a rendered view and its gradient with respect to
// the depth render and the final transmittance (host:
// src/kernels/splat_depth_loss.rs, which states the definition and derives
// the gradient).
//
// Per pixel p with a target z > 0 and opacity A = 1 - T above min_opacity:
// the expected depth E = D / A (D the depth composited over a zero
// background by splat_raster_fwd), the relative residual r = (E - z) / z,
// and Huber's rho(r) with knee `huber` (r² / 2 inside, linear outside, so a
// wrong LiDAR return past the knee pulls with a bounded force). The loss is
// weight / count · Σ rho(r) over those pixels, count being the target's
// pixels (fixed per view, so the loss does not jump as coverage changes).
//
//   depth_loss : one invocation per pixel, 64 to a workgroup: dL/dD and
//                dL/dT into v_depth (zeros where the pixel has no loss), and
//                the workgroup's sums of rho, of pixels used and of |r| by a
//                fixed tree into `partials` (three words per group).
//   reduce     : one workgroup sums the partials in a fixed order (each
//                invocation a strided run, then a tree) and writes (loss,
//                pixels used, mean |r| over them, 0) to `totals`.
//
// No atomics: the same bits every run. 64-wide groups keep a 4 M-pixel view
// (8 floats a pixel of buffers at most 32 MiB) past 65,535 workgroups.

const WG: u32 = 64u;
const RED: u32 = 256u;

struct Params {
    pixels: u32,
    // Workgroups of depth_loss, ceil(pixels / 64): one partial sum each.
    groups: u32,
    weight: f32,
    // 1 / (pixels with a target), 0 when there are none.
    inv_count: f32,
    huber: f32,
    min_opacity: f32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> depth: array<f32>;
@group(0) @binding(2) var<storage, read> final_t: array<f32>;
@group(0) @binding(3) var<storage, read> target_depth: array<f32>;
// (dL/dD, dL/dT) per pixel.
@group(0) @binding(4) var<storage, read_write> v_depth: array<f32>;
@group(0) @binding(5) var<storage, read_write> partials: array<f32>;
@group(0) @binding(6) var<storage, read_write> totals: array<f32>;

var<workgroup> sum_rho: array<f32, 256>;
var<workgroup> sum_used: array<f32, 256>;
var<workgroup> sum_abs: array<f32, 256>;

fn tree(lid: u32, width: u32) {
    for (var stride = width / 2u; stride > 0u; stride = stride / 2u) {
        workgroupBarrier();
        if lid < stride {
            sum_rho[lid] = sum_rho[lid] + sum_rho[lid + stride];
            sum_used[lid] = sum_used[lid] + sum_used[lid + stride];
            sum_abs[lid] = sum_abs[lid] + sum_abs[lid + stride];
        }
    }
    workgroupBarrier();
}

@compute @workgroup_size(64)
fn depth_loss(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let group = workgroup_from_folded(wid, nwg);
    if group >= params.groups {
        return; // the whole workgroup: the fold's spare groups
    }
    let p = group * WG + lid;
    var rho = 0.0;
    var used = 0.0;
    var abs_r = 0.0;
    if p < params.pixels {
        let z = target_depth[p];
        let a = 1.0 - final_t[p];
        var v = vec2<f32>(0.0);
        if z > 0.0 && a > params.min_opacity {
            let e = depth[p] / a;
            let r = (e - z) / z;
            let knee = params.huber;
            if abs(r) <= knee {
                rho = 0.5 * r * r;
            } else {
                rho = knee * (abs(r) - 0.5 * knee);
            }
            used = 1.0;
            abs_r = abs(r);
            // dL/dE, then E = D / A with A = 1 - T.
            let g = params.weight * params.inv_count * clamp(r, -knee, knee) / z;
            v = vec2<f32>(g / a, g * e / a);
        }
        v_depth[2u * p] = v.x;
        v_depth[2u * p + 1u] = v.y;
    }
    sum_rho[lid] = rho;
    sum_used[lid] = used;
    sum_abs[lid] = abs_r;
    tree(lid, WG);
    if lid == 0u {
        partials[3u * group] = sum_rho[0];
        partials[3u * group + 1u] = sum_used[0];
        partials[3u * group + 2u] = sum_abs[0];
    }
}

@compute @workgroup_size(256)
fn reduce(@builtin(local_invocation_index) lid: u32) {
    var rho = 0.0;
    var used = 0.0;
    var abs_r = 0.0;
    for (var g = lid; g < params.groups; g = g + RED) {
        rho = rho + partials[3u * g];
        used = used + partials[3u * g + 1u];
        abs_r = abs_r + partials[3u * g + 2u];
    }
    sum_rho[lid] = rho;
    sum_used[lid] = used;
    sum_abs[lid] = abs_r;
    tree(lid, RED);
    if lid == 0u {
        let n = sum_used[0];
        totals[0] = params.weight * params.inv_count * sum_rho[0];
        totals[1] = n;
        totals[2] = select(0.0, sum_abs[0] / n, n > 0.0);
        totals[3] = 0.0;
    }
}
