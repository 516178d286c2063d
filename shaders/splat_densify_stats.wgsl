// Densification statistics, accumulated once per training iteration from
// the projection's splats and the rasterizer's splat gradients (host:
// src/kernels/splat_densify_stats.rs). One invocation per Gaussian, no
// atomics: each invocation owns its Gaussian's three floats.
//
// For a Gaussian visible in the view (extent != 0, the original's
// `radii > 0`):
//   stats[3i]     += |(dL/dmean_px.x * W/2, dL/dmean_px.y * H/2)|
//   stats[3i + 1] += 1
//   stats[3i + 2]  = max(stats[3i + 2], 3 sqrt(lambda_max(cov2d)))
// The W/2, H/2 factors turn the pixel-space gradient into the gradient
// with respect to the NDC mean, the units of the original's
// `viewspace_points.grad` and of its 0.0002 threshold. The radius is the
// original's 3-sigma screen radius (before its ceil, which does not change
// a `> threshold` test), from the inverse of the conic.

// 32 wide: 65,536 workgroups are then 2,097,152 Gaussians, whose 48-byte
// splats fit one 128 MiB binding.
const WG: u32 = 32u;

struct Params {
    n: u32,
    // W / 2 and H / 2 of the view.
    half_width: f32,
    half_height: f32,
    _pad: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
// Splat2d records, 12 floats each: mean (2), conic (3), depth, colour (3),
// opacity, extent (2).
@group(0) @binding(1) var<storage, read> splats: array<f32>;
// Splat2dGrad records, 9 floats each: mean (2) first.
@group(0) @binding(2) var<storage, read> splat_grads: array<f32>;
// Per Gaussian: gradient-norm sum, visible-view count, max radius (px).
@group(0) @binding(3) var<storage, read_write> stats: array<f32>;

@compute @workgroup_size(32)
fn accumulate(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.n {
        return;
    }
    let s = 12u * i;
    if splats[s + 10u] == 0.0 && splats[s + 11u] == 0.0 {
        return;
    }
    // A Splat2dGrad is 10 floats, the mean's gradient first.
    let gx = splat_grads[10u * i] * params.half_width;
    let gy = splat_grads[10u * i + 1u] * params.half_height;
    let a = splats[s + 2u];
    let b = splats[s + 3u];
    let c = splats[s + 4u];
    let inv_det = 1.0 / (a * c - b * b);
    let mid = 0.5 * (a + c) * inv_det;
    let lambda = mid + sqrt(max(0.1, mid * mid - inv_det));
    let radius = 3.0 * sqrt(lambda);
    stats[3u * i] = stats[3u * i] + sqrt(gx * gx + gy * gy);
    stats[3u * i + 1u] = stats[3u * i + 1u] + 1.0;
    stats[3u * i + 2u] = max(stats[3u * i + 2u], radius);
}
