// 3DGS projection, backward (host: src/kernels/splat_project_bwd.rs): one
// invocation per Gaussian recomputes its forward projection (as
// splat_project_fwd.wgsl) and writes the loss gradient of every parameter
// from the gradient of its Splat2d record, the exact derivative of the
// forward pass:
//
//   conic  -> Σ2d : H = -C G C (G the conic gradient, off-diagonal halved)
//   Σ2d = K Kᵀ + blur, K = J W M : dK = 2 H K, dM = (J W)ᵀ dK, dJ = dK Mᵀ Wᵀ
//   M = R diag(s) : log scales through exp, R through the quaternion
//                   formula and its normalisation (dq orthogonal to q)
//   J at z clamp(x/z) : a clamped axis gives x nothing, z the clamped term
//                       (equirect: J unclamped, equirect_backward)
//   mean, SH view direction, colour clamp (no gradient where clamped),
//   opacity through the sigmoid
//
// Every output element is written: culled Gaussians and SH coefficients
// above the active degree get zeros. No atomics: each invocation owns its
// Gaussian's outputs, so the result is the same bits on every run.

const WG: u32 = 32u;
const NEAR: f32 = 0.01;
const FAR: f32 = 1e10;
const BLUR: f32 = 0.3;
const MIN_ALPHA: f32 = 0.003921569; // 1 / 255 as f32
const SH_REST: u32 = 45u;

struct Params {
    // Rows of cam_from_world's rotation, translation in w.
    row0: vec4<f32>,
    row1: vec4<f32>,
    row2: vec4<f32>,
    // Camera centre in the world (xyz).
    centre: vec4<f32>,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    width: f32,
    height: f32,
    lim_x: f32, // clamp of x/z: 1.3 * width / (2 fx)
    lim_y: f32,
    count: u32, // Gaussians
    sh_degree: u32,
    model: u32, // 0 pinhole, 1 equirectangular (CameraModel::code)
    pad1: u32,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> means: array<f32>;          // 3 per Gaussian
@group(0) @binding(2) var<storage, read> log_scales: array<f32>;     // 3
@group(0) @binding(3) var<storage, read> quats: array<f32>;          // 4, w x y z
@group(0) @binding(4) var<storage, read> opacity_logits: array<f32>; // 1
@group(0) @binding(5) var<storage, read> sh_dc: array<f32>;          // 3
@group(0) @binding(6) var<storage, read> sh_rest: array<f32>;        // 45
// dL/d of each record: mean 2, conic 3, colour 3, opacity 1.
@group(0) @binding(7) var<storage, read> splat_grads: array<f32>;
// dL/d of each parameter, the layout of the inputs.
@group(0) @binding(8) var<storage, read_write> d_means: array<f32>;
@group(0) @binding(9) var<storage, read_write> d_log_scales: array<f32>;
@group(0) @binding(10) var<storage, read_write> d_quats: array<f32>;
@group(0) @binding(11) var<storage, read_write> d_opacity_logits: array<f32>;
@group(0) @binding(12) var<storage, read_write> d_sh_dc: array<f32>;
@group(0) @binding(13) var<storage, read_write> d_sh_rest: array<f32>;

fn write_zero(i: u32) {
    for (var k = 0u; k < 3u; k = k + 1u) {
        d_means[3u * i + k] = 0.0;
        d_log_scales[3u * i + k] = 0.0;
        d_sh_dc[3u * i + k] = 0.0;
    }
    for (var k = 0u; k < 4u; k = k + 1u) {
        d_quats[4u * i + k] = 0.0;
    }
    d_opacity_logits[i] = 0.0;
    for (var k = 0u; k < SH_REST; k = k + 1u) {
        d_sh_rest[i * SH_REST + k] = 0.0;
    }
}

// The partial derivatives of each SH polynomial in x, y, z (as independent
// variables), dotted with the per-coefficient weights `w` (the coefficient
// dotted with the colour gradient): the gradient of the colour with
// respect to the unnormalised-direction components.
fn sh_direction_gradient(degree: u32, d: vec3<f32>, w: array<f32, 16>) -> vec3<f32> {
    let x = d.x;
    let y = d.y;
    let z = d.z;
    var g = vec3<f32>(0.0);
    if degree >= 1u {
        let c1 = 0.4886025119029199;
        g = g + vec3<f32>(0.0, -c1, 0.0) * w[1] + vec3<f32>(0.0, 0.0, c1) * w[2] + vec3<f32>(-c1, 0.0, 0.0) * w[3];
    }
    if degree >= 2u {
        let c0 = 1.0925484305920792;
        let c2 = 0.31539156525252005;
        let c4 = 0.5462742152960396;
        g = g + vec3<f32>(c0 * y, c0 * x, 0.0) * w[4];
        g = g + vec3<f32>(0.0, -c0 * z, -c0 * y) * w[5];
        g = g + vec3<f32>(-2.0 * c2 * x, -2.0 * c2 * y, 4.0 * c2 * z) * w[6];
        g = g + vec3<f32>(-c0 * z, 0.0, -c0 * x) * w[7];
        g = g + vec3<f32>(2.0 * c4 * x, -2.0 * c4 * y, 0.0) * w[8];
    }
    if degree >= 3u {
        let xx = x * x;
        let yy = y * y;
        let zz = z * z;
        let k0 = -0.5900435899266435;
        let k1 = 2.890611442640554;
        let k2 = -0.4570457994644658;
        let k3 = 0.3731763325901154;
        let k5 = 1.445305721320277;
        g = g + k0 * vec3<f32>(6.0 * x * y, 3.0 * xx - 3.0 * yy, 0.0) * w[9];
        g = g + k1 * vec3<f32>(y * z, x * z, x * y) * w[10];
        g = g + k2 * vec3<f32>(-2.0 * x * y, 4.0 * zz - xx - 3.0 * yy, 8.0 * y * z) * w[11];
        g = g + k3 * vec3<f32>(-6.0 * x * z, -6.0 * y * z, 6.0 * zz - 3.0 * xx - 3.0 * yy) * w[12];
        g = g + k2 * vec3<f32>(4.0 * zz - 3.0 * xx - yy, -2.0 * x * y, 8.0 * x * z) * w[13];
        g = g + k5 * vec3<f32>(2.0 * x * z, -2.0 * y * z, xx - yy) * w[14];
        g = g + k0 * vec3<f32>(3.0 * xx - 3.0 * yy, -6.0 * x * y, 0.0) * w[15];
    }
    return g;
}

@compute @workgroup_size(32)
fn project_backward(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.count {
        return;
    }
    // ---- the forward pass, as splat_project_fwd.wgsl ----
    let p = vec3<f32>(means[3u * i], means[3u * i + 1u], means[3u * i + 2u]);
    let rot_cw = transpose(mat3x3<f32>(params.row0.xyz, params.row1.xyz, params.row2.xyz));
    let t = rot_cw * p + vec3<f32>(params.row0.w, params.row1.w, params.row2.w);
    // The equirectangular camera sees all around: its depth is the
    // distance, and it culls the polar caps instead of a frustum.
    let erp = params.model == 1u;
    let depth = camera_depth(erp, t, NEAR, FAR);
    if depth < 0.0 {
        write_zero(i);
        return;
    }
    let q = vec4<f32>(quats[4u * i], quats[4u * i + 1u], quats[4u * i + 2u], quats[4u * i + 3u]);
    let qlen = length(q);
    if !(qlen > 0.0) {
        write_zero(i);
        return;
    }
    let qn = q / qlen;
    let rot = quat_rotation(qn);
    let s = exp(vec3<f32>(log_scales[3u * i], log_scales[3u * i + 1u], log_scales[3u * i + 2u]));
    let m = mat3x3<f32>(rot[0] * s.x, rot[1] * s.y, rot[2] * s.z);
    let cam = PinholeCamera(
        vec2<f32>(params.fx, params.fy),
        vec2<f32>(params.cx, params.cy),
        vec2<f32>(params.lim_x, params.lim_y),
    );
    // The sphere's rows are W / 2; the image may keep only the first
    // `height` of them (cropped above the nadir).
    let ecam = EquirectCamera(vec2<f32>(params.width, 0.5 * params.width));
    let jac = camera_jacobian(erp, cam, ecam, t);
    let j0 = jac.r0;
    let j1 = jac.r1;
    let w_t = transpose(rot_cw);
    let t0 = w_t * j0;
    let t1 = w_t * j1;
    let mt = transpose(m);
    let k0 = mt * t0;
    let k1 = mt * t1;
    let a0 = dot(k0, k0);
    let b0 = dot(k0, k1);
    let c0 = dot(k1, k1);
    let minors = cross(k0, k1);
    let det = dot(minors, minors) + BLUR * (a0 + c0) + BLUR * BLUR;
    let a = a0 + BLUR;
    let c = c0 + BLUR;
    if !(det > 0.0) {
        write_zero(i);
        return;
    }
    let opacity = 1.0 / (1.0 + exp(-opacity_logits[i]));
    if !(opacity > MIN_ALPHA) {
        write_zero(i);
        return;
    }
    let q_max = 2.0 * log(opacity / MIN_ALPHA);
    let extent = vec2<f32>(sqrt(q_max * a), sqrt(q_max * c));
    var mean: vec2<f32>;
    if erp {
        mean = equirect_pixel(ecam, t);
    } else {
        mean = pinhole_pixel(cam, t);
    }
    let overlaps = mean.x + extent.x > 0.0 && mean.x - extent.x < params.width
        && mean.y + extent.y > 0.0 && mean.y - extent.y < params.height;
    if !overlaps {
        write_zero(i);
        return;
    }
    let v = p - params.centre.xyz;
    let dir_len = length(v);
    let d = v / dir_len;
    let basis = sh_basis(params.sh_degree, d);
    let coeffs = (params.sh_degree + 1u) * (params.sh_degree + 1u);
    let dc = vec3<f32>(sh_dc[3u * i], sh_dc[3u * i + 1u], sh_dc[3u * i + 2u]);
    var sh = dc * basis[0];
    // A constant trip count, so the compiler can unroll the loop and keep
    // `basis` in registers; the degree only masks.
    for (var k = 1u; k < 16u; k = k + 1u) {
        if k < coeffs {
            let o = i * SH_REST + 3u * (k - 1u);
            sh = sh + vec3<f32>(sh_rest[o], sh_rest[o + 1u], sh_rest[o + 2u]) * basis[k];
        }
    }
    let shifted = sh + vec3<f32>(0.5);

    // ---- the backward pass ----
    let go = i * 10u; // a Splat2dGrad's 10 floats
    let d_mean2d = vec2<f32>(splat_grads[go], splat_grads[go + 1u]);
    let d_conic = vec3<f32>(splat_grads[go + 2u], splat_grads[go + 3u], splat_grads[go + 4u]);
    let d_colour = vec3<f32>(splat_grads[go + 5u], splat_grads[go + 6u], splat_grads[go + 7u]);
    let d_opacity = splat_grads[go + 8u];
    let d_depth = splat_grads[go + 9u];

    // Colour: no gradient in a channel clamped at zero.
    let d_sh = select(vec3<f32>(0.0), d_colour, shifted >= vec3<f32>(0.0));
    var weights: array<f32, 16>;
    weights[0] = dot(dc, d_sh);
    d_sh_dc[3u * i] = basis[0] * d_sh.x;
    d_sh_dc[3u * i + 1u] = basis[0] * d_sh.y;
    d_sh_dc[3u * i + 2u] = basis[0] * d_sh.z;
    for (var k = 1u; k < 16u; k = k + 1u) {
        let o = i * SH_REST + 3u * (k - 1u);
        if k < coeffs {
            let coeff = vec3<f32>(sh_rest[o], sh_rest[o + 1u], sh_rest[o + 2u]);
            weights[k] = dot(coeff, d_sh);
            let gk = basis[k] * d_sh;
            d_sh_rest[o] = gk.x;
            d_sh_rest[o + 1u] = gk.y;
            d_sh_rest[o + 2u] = gk.z;
        } else {
            d_sh_rest[o] = 0.0;
            d_sh_rest[o + 1u] = 0.0;
            d_sh_rest[o + 2u] = 0.0;
        }
    }
    let d_dir = sh_direction_gradient(params.sh_degree, d, weights);
    var d_p = (d_dir - d * dot(d, d_dir)) / dir_len;

    // σ'(x) = σ(x) σ(-x): 1 - σ(x) would round to 0 for an opaque splat.
    let logit = opacity_logits[i];
    d_opacity_logits[i] = d_opacity * opacity * (1.0 / (1.0 + exp(logit)));

    // Conic -> Σ2d: H = -C G C.
    let cm = mat2x2<f32>(vec2<f32>(c / det, -b0 / det), vec2<f32>(-b0 / det, a / det));
    let gm = mat2x2<f32>(vec2<f32>(d_conic.x, 0.5 * d_conic.y), vec2<f32>(0.5 * d_conic.y, d_conic.z));
    let h = (cm * gm * cm) * -1.0;
    // dK = 2 H K (rows); H is symmetric, h[r][s] = H_rs.
    let dk0 = 2.0 * (h[0][0] * k0 + h[0][1] * k1);
    let dk1 = 2.0 * (h[1][0] * k0 + h[1][1] * k1);
    // dM = Tᵀ dK: dM_ab = t0_a dk0_b + t1_a dk1_b. As columns (b):
    let dm = mat3x3<f32>(
        t0 * dk0.x + t1 * dk1.x,
        t0 * dk0.y + t1 * dk1.y,
        t0 * dk0.z + t1 * dk1.z,
    );
    // dT rows = M dK rows; dJ rows = W dT rows.
    let dj0 = rot_cw * (m * dk0);
    let dj1 = rot_cw * (m * dk1);
    // M = R diag(s): column b of dR is column b of dM times s_b.
    let d_rot = mat3x3<f32>(dm[0] * s.x, dm[1] * s.y, dm[2] * s.z);
    let d_s = vec3<f32>(dot(dm[0], rot[0]), dot(dm[1], rot[1]), dot(dm[2], rot[2]));
    let d_ls = d_s * s;
    d_log_scales[3u * i] = d_ls.x;
    d_log_scales[3u * i + 1u] = d_ls.y;
    d_log_scales[3u * i + 2u] = d_ls.z;

    // Through the quaternion formula (g[col][row] is the row-major g_row,col).
    let w = qn.x;
    let x = qn.y;
    let y = qn.z;
    let z = qn.w;
    let g00 = d_rot[0][0];
    let g10 = d_rot[0][1];
    let g20 = d_rot[0][2];
    let g01 = d_rot[1][0];
    let g11 = d_rot[1][1];
    let g21 = d_rot[1][2];
    let g02 = d_rot[2][0];
    let g12 = d_rot[2][1];
    let g22 = d_rot[2][2];
    let d_qn = 2.0 * vec4<f32>(
        -z * g01 + y * g02 + z * g10 - x * g12 - y * g20 + x * g21,
        y * g01 + z * g02 + y * g10 - 2.0 * x * g11 - w * g12 + z * g20 + w * g21 - 2.0 * x * g22,
        -2.0 * y * g00 + x * g01 + w * g02 + x * g10 + z * g12 - w * g20 + z * g21 - 2.0 * y * g22,
        -2.0 * z * g00 - w * g01 + x * g02 + w * g10 - 2.0 * z * g11 + y * g12 + x * g20 + y * g21,
    );
    let d_q = (d_qn - qn * dot(qn, d_qn)) / qlen;
    d_quats[4u * i] = d_q.x;
    d_quats[4u * i + 1u] = d_q.y;
    d_quats[4u * i + 2u] = d_q.z;
    d_quats[4u * i + 3u] = d_q.w;

    // The camera-frame mean, through J and the projected mean.
    var d_t: vec3<f32>;
    if erp {
        d_t = equirect_backward(ecam, t, d_mean2d, Jacobian2x3(dj0, dj1));
    } else {
        d_t = pinhole_backward(cam, t, d_mean2d, Jacobian2x3(dj0, dj1));
    }
    // The depth (the depth render's): along z, or along t / |t| for the
    // distance.
    d_t = d_t + d_depth * select(vec3<f32>(0.0, 0.0, 1.0), t / depth, erp);
    d_p = d_p + w_t * d_t;
    d_means[3u * i] = d_p.x;
    d_means[3u * i + 1u] = d_p.y;
    d_means[3u * i + 2u] = d_p.z;
}
