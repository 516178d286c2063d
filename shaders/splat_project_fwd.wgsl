// 3DGS projection, forward (host: src/kernels/splat_project_fwd.rs): one
// invocation per Gaussian turns its parameters into the 12-float Splat2d
// record the rasterizer reads (EWA splatting as the original 3DGS):
//
//   t      = R_cw p + t_cw, culled outside [NEAR, FAR] in z (equirect:
//            in |t|, and within the polar caps; see common.wgsl)
//   Σ      = M Mᵀ with M = R(q / |q|) diag(exp(log_scales))
//   Σ2d    = K Kᵀ + BLUR I with K = J W M, J the camera's Jacobian at t
//            (pinhole_jacobian in common.wgsl: x/z, y/z clamped to ±lim,
//            1.3 tan of the half field of view), W = R_cw
//   conic  = Σ2d⁻¹; det from Cauchy-Binet (sum of the squared 2x2 minors
//            of K, plus the blur terms): a sum of non-negative terms, so
//            f32 never loses a thin splat's determinant to cancellation
//   extent = sqrt(q_max diag Σ2d), q_max = 2 ln(opacity / MIN_ALPHA)
//   colour = max(SH(normalize(p - centre)) + 0.5, 0)
//   depth  = t.z (equirect: |t|)
//
// params.model picks the camera: pinhole_* or equirect_* (common.wgsl),
// the only place the two differ.
//
// A culled Gaussian's record is all zeros. The per-Gaussian parameters are
// the flat f32 arrays of DeviceGaussians (one buffer per group).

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
@group(0) @binding(7) var<storage, read_write> splats: array<f32>;   // 12 per Gaussian

fn write_zero(i: u32) {
    for (var k = 0u; k < 12u; k = k + 1u) {
        splats[i * 12u + k] = 0.0;
    }
}

@compute @workgroup_size(32)
fn project(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let i = invocation_from_folded(lid, wid, nwg, WG);
    if i >= params.count {
        return;
    }
    let p = vec3<f32>(means[3u * i], means[3u * i + 1u], means[3u * i + 2u]);
    let rot_cw = transpose(mat3x3<f32>(params.row0.xyz, params.row1.xyz, params.row2.xyz));
    let t = rot_cw * p + vec3<f32>(params.row0.w, params.row1.w, params.row2.w);
    // Written so that NaN culls too.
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
    let rot = quat_rotation(q / qlen);
    let s = exp(vec3<f32>(log_scales[3u * i], log_scales[3u * i + 1u], log_scales[3u * i + 2u]));
    // M = R diag(s): scale the columns.
    let m = mat3x3<f32>(rot[0] * s.x, rot[1] * s.y, rot[2] * s.z);

    let cam = PinholeCamera(
        vec2<f32>(params.fx, params.fy),
        vec2<f32>(params.cx, params.cy),
        vec2<f32>(params.lim_x, params.lim_y),
    );
    // Rows of J.
    // The sphere's rows are W / 2; the image may keep only the first
    // `height` of them (cropped above the nadir).
    let ecam = EquirectCamera(vec2<f32>(params.width, 0.5 * params.width));
    let jac = camera_jacobian(erp, cam, ecam, t);
    let j0 = jac.r0;
    let j1 = jac.r1;
    // Rows of T = J W (W = rot_cw): row r of T is Wᵀ jr.
    let w_t = transpose(rot_cw);
    let t0 = w_t * j0;
    let t1 = w_t * j1;
    // Rows of K = T M: row r is Mᵀ tr.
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

    let d = normalize(p - params.centre.xyz);
    let basis = sh_basis(params.sh_degree, d);
    var sh = vec3<f32>(sh_dc[3u * i], sh_dc[3u * i + 1u], sh_dc[3u * i + 2u]) * basis[0];
    let coeffs = (params.sh_degree + 1u) * (params.sh_degree + 1u);
    // A constant trip count, so the compiler can unroll the loop and keep
    // `basis` in registers; the degree only masks.
    for (var k = 1u; k < 16u; k = k + 1u) {
        if k < coeffs {
            let o = i * SH_REST + 3u * (k - 1u);
            sh = sh + vec3<f32>(sh_rest[o], sh_rest[o + 1u], sh_rest[o + 2u]) * basis[k];
        }
    }
    let colour = max(sh + vec3<f32>(0.5), vec3<f32>(0.0));

    let o = i * 12u;
    splats[o] = mean.x;
    splats[o + 1u] = mean.y;
    splats[o + 2u] = c / det;
    splats[o + 3u] = -b0 / det;
    splats[o + 4u] = a / det;
    splats[o + 5u] = depth;
    splats[o + 6u] = colour.x;
    splats[o + 7u] = colour.y;
    splats[o + 8u] = colour.z;
    splats[o + 9u] = opacity;
    splats[o + 10u] = extent.x;
    splats[o + 11u] = extent.y;
}
