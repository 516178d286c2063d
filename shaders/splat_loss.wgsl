// The 3DGS photometric loss L = (1 - lambda) L1 + lambda (1 - SSIM) of a
// rendered image against its target, and dL/d(render) (host:
// src/kernels/splat_loss.rs, which states the definition and derives the
// gradient). Images are interleaved RGB f32, element e = 3 (y w + x) + c;
// every pass runs one invocation per element, 256 to a workgroup.
//
//   blur_rows_fwd : the 11-tap Gaussian along x (zero outside the image) of
//                   r, t, r², t² and r t, into the planes rows0..rows4.
//   blur_cols_fwd : the same along y, giving mu_r, mu_t, E[r²], E[t²],
//                   E[rt]; from them the SSIM map S and its partials with
//                   respect to mu_r, E[r²] and E[rt], into grad_mu,
//                   grad_rr and grad_rt; each workgroup's sums of S and |r - t|, by a
//                   fixed tree, into `partials` (two words per group).
//   blur_rows_bwd : the transposed blur, along x, of the three partial maps
//                   (the blur is symmetric with zero padding, so its
//                   transpose is itself), into rows0..rows2.
//   blur_cols_bwd : the same along y, then dL/dr per element.
//   reduce        : one workgroup sums the partials in a fixed order (each
//                   invocation a strided run, then a tree) and writes
//                   (loss, l1, ssim, 0) to `totals`.
//
// No atomics anywhere: the result is the same bits on every run. Each
// invocation loops 11 times in the blurs and groups / 256 times in reduce,
// far inside llvmpipe's 65,535 iterations (the host caps the image size).

const WG: u32 = 256u;
const RADIUS: i32 = 5;
// SSIM's stabilisers for a dynamic range of 1: (0.01)² and (0.03)².
const C1: f32 = 0.0001;
const C2: f32 = 0.0009;

struct Params {
    width: u32,
    height: u32,
    // Pixel channels, 3 * width * height: also the length of one plane.
    elements: u32,
    // Workgroups of the per-element passes, ceil(elements / 256): one
    // partial sum each.
    groups: u32,
    // Weight of the D-SSIM term.
    lambda: f32,
    // 1 / elements (the means of L1 and of the SSIM map).
    inv_elements: f32,
    pad0: u32,
    pad1: u32,
    // The normalised 1D Gaussian (sigma 1.5) at offsets 0..5: weights[0].xyzw
    // are offsets 0..3, weights[1].xy offsets 4 and 5, the rest zero.
    weights: array<vec4<f32>, 2>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> render: array<f32>;
@group(0) @binding(2) var<storage, read> truth: array<f32>;
// The row-blurred maps, one plane (buffer) each, so that no buffer is
// larger than an image: r, t, r², t², r t (forward); the row-blurred
// partials reuse the first three (backward).
@group(0) @binding(3) var<storage, read_write> rows0: array<f32>;
@group(0) @binding(4) var<storage, read_write> rows1: array<f32>;
@group(0) @binding(5) var<storage, read_write> rows2: array<f32>;
@group(0) @binding(6) var<storage, read_write> rows3: array<f32>;
@group(0) @binding(7) var<storage, read_write> rows4: array<f32>;
// dS/dmu_r, dS/dE[r²], dS/dE[rt] per element.
@group(0) @binding(8) var<storage, read_write> grad_mu: array<f32>;
@group(0) @binding(9) var<storage, read_write> grad_rr: array<f32>;
@group(0) @binding(10) var<storage, read_write> grad_rt: array<f32>;
// (sum of S, sum of |r - t|) per workgroup of blur_cols_fwd.
@group(0) @binding(11) var<storage, read_write> partials: array<f32>;
@group(0) @binding(12) var<storage, read_write> v_render: array<f32>;
// loss, l1, ssim, 0.
@group(0) @binding(13) var<storage, read_write> totals: array<f32>;

var<workgroup> sum_s: array<f32, 256>;
var<workgroup> sum_l1: array<f32, 256>;
var<workgroup> sum_sq: array<f32, 256>;

fn weight(k: i32) -> f32 {
    let a = u32(abs(k));
    return params.weights[a >> 2u][a & 3u];
}

// Sums sum_s and sum_l1 over the workgroup into their element 0 (fixed
// pairing, so the same bits every run). Called in uniform control flow.
fn tree_sum(lid: u32) {
    workgroupBarrier();
    for (var half = WG / 2u; half > 0u; half = half >> 1u) {
        if lid < half {
            sum_s[lid] = sum_s[lid] + sum_s[lid + half];
            sum_l1[lid] = sum_l1[lid] + sum_l1[lid + half];
            sum_sq[lid] = sum_sq[lid] + sum_sq[lid + half];
        }
        workgroupBarrier();
    }
}

@compute @workgroup_size(256)
fn blur_rows_fwd(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let e = invocation_from_folded(lid, wid, nwg, WG);
    let n = params.elements;
    if e >= n {
        return;
    }
    let x = i32((e / 3u) % params.width);
    let w = i32(params.width);
    var acc = vec4<f32>(0.0);
    var acc_rt = 0.0;
    for (var k = -RADIUS; k <= RADIUS; k = k + 1) {
        let xx = x + k;
        if xx >= 0 && xx < w {
            let i = u32(i32(e) + 3 * k);
            let r = render[i];
            let t = truth[i];
            let g = weight(k);
            acc = acc + g * vec4<f32>(r, t, r * r, t * t);
            acc_rt = acc_rt + g * (r * t);
        }
    }
    rows0[e] = acc.x;
    rows1[e] = acc.y;
    rows2[e] = acc.z;
    rows3[e] = acc.w;
    rows4[e] = acc_rt;
}

@compute @workgroup_size(256)
fn blur_cols_fwd(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let group = workgroup_from_folded(wid, nwg);
    let e = group * WG + lid;
    let n = params.elements;
    var s = 0.0;
    var l1 = 0.0;
    var sq = 0.0;
    if e < n {
        let stride = 3u * params.width;
        let y = i32(e / stride);
        let h = i32(params.height);
        var acc = vec4<f32>(0.0);
        var acc_rt = 0.0;
        for (var k = -RADIUS; k <= RADIUS; k = k + 1) {
            let yy = y + k;
            if yy >= 0 && yy < h {
                let i = u32(i32(e) + k * i32(stride));
                let g = weight(k);
                acc = acc + g * vec4<f32>(rows0[i], rows1[i], rows2[i], rows3[i]);
                acc_rt = acc_rt + g * rows4[i];
            }
        }
        let mu_r = acc.x;
        let mu_t = acc.y;
        // S = a b with a the luminance term, b the contrast-structure term,
        // each a ratio near 1, so neither the product nor its partials
        // overflow where the numerators would.
        let a_den = mu_r * mu_r + mu_t * mu_t + C1;
        let b_den = (acc.z - mu_r * mu_r) + (acc.w - mu_t * mu_t) + C2;
        let a = (2.0 * mu_r * mu_t + C1) / a_den;
        let b = (2.0 * (acc_rt - mu_r * mu_t) + C2) / b_den;
        s = a * b;
        grad_mu[e] = b * (2.0 * mu_t - 2.0 * a * mu_r) / a_den + a * (2.0 * b * mu_r - 2.0 * mu_t) / b_den;
        grad_rr[e] = -a * b / b_den;
        grad_rt[e] = 2.0 * a / b_den;
        let d = render[e] - truth[e];
        l1 = abs(d);
        // The squared error, for the training view's PSNR in the log.
        sq = d * d;
    }
    sum_s[lid] = s;
    sum_l1[lid] = l1;
    sum_sq[lid] = sq;
    tree_sum(lid);
    // A folded grid launches a few groups past the last: they write nothing.
    if lid == 0u && group < params.groups {
        partials[3u * group] = sum_s[0];
        partials[3u * group + 1u] = sum_l1[0];
        partials[3u * group + 2u] = sum_sq[0];
    }
}

@compute @workgroup_size(256)
fn blur_rows_bwd(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let e = invocation_from_folded(lid, wid, nwg, WG);
    let n = params.elements;
    if e >= n {
        return;
    }
    let x = i32((e / 3u) % params.width);
    let w = i32(params.width);
    var acc = vec3<f32>(0.0);
    for (var k = -RADIUS; k <= RADIUS; k = k + 1) {
        let xx = x + k;
        if xx >= 0 && xx < w {
            let i = u32(i32(e) + 3 * k);
            acc = acc + weight(k) * vec3<f32>(grad_mu[i], grad_rr[i], grad_rt[i]);
        }
    }
    rows0[e] = acc.x;
    rows1[e] = acc.y;
    rows2[e] = acc.z;
}

@compute @workgroup_size(256)
fn blur_cols_bwd(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let e = invocation_from_folded(lid, wid, nwg, WG);
    let n = params.elements;
    if e >= n {
        return;
    }
    let stride = 3u * params.width;
    let y = i32(e / stride);
    let h = i32(params.height);
    var acc = vec3<f32>(0.0);
    for (var k = -RADIUS; k <= RADIUS; k = k + 1) {
        let yy = y + k;
        if yy >= 0 && yy < h {
            let i = u32(i32(e) + k * i32(stride));
            acc = acc + weight(k) * vec3<f32>(rows0[i], rows1[i], rows2[i]);
        }
    }
    let r = render[e];
    let t = truth[e];
    // d|r - t|/dr, 0 where they are equal (as autograd's abs).
    let sign_rt = select(0.0, 1.0, r > t) - select(0.0, 1.0, r < t);
    let d_ssim = acc.x + 2.0 * r * acc.y + t * acc.z;
    v_render[e] = ((1.0 - params.lambda) * sign_rt - params.lambda * d_ssim) * params.inv_elements;
}

@compute @workgroup_size(256)
fn reduce(@builtin(local_invocation_index) lid: u32) {
    var s = 0.0;
    var l1 = 0.0;
    var sq = 0.0;
    for (var g = lid; g < params.groups; g = g + WG) {
        s = s + partials[3u * g];
        l1 = l1 + partials[3u * g + 1u];
        sq = sq + partials[3u * g + 2u];
    }
    sum_s[lid] = s;
    sum_l1[lid] = l1;
    sum_sq[lid] = sq;
    tree_sum(lid);
    if lid == 0u {
        let ssim = sum_s[0] * params.inv_elements;
        let l1_mean = sum_l1[0] * params.inv_elements;
        totals[0] = (1.0 - params.lambda) * l1_mean + params.lambda * (1.0 - ssim);
        totals[1] = l1_mean;
        totals[2] = ssim;
        totals[3] = sum_sq[0] * params.inv_elements;
    }
}
