// Cubemap -> ERP, the inverse of erp_cubemap.wgsl, for round trips and for
// painting face-space results back onto the panorama. One invocation per ERP
// pixel: its ray picks the face of its major axis (ties F/B, then R/L, then
// U/D, as geometry/cubemap.rs), is projected with the face intrinsics and
// sampled bilinearly (or nearest) inside that face, clamped at its border.
// Each face has its own binding (six read bindings + one output stays within
// WebGPU's default of 8 storage buffers per stage).

const WG: u32 = 256u;
const FILTER_NEAREST: u32 = 1u;

struct Params {
    erp_width: u32,
    erp_height: u32,
    face_size: u32,
    sampling: u32,
    focal: f32,
    cx: f32,
    cy: f32,
    _pad: f32,
    // R_face_pano of face k in rows 3k .. 3k+2 (w unused): pano -> face camera.
    rot: array<vec4<f32>, 18>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> face_f: array<u32>;
@group(0) @binding(2) var<storage, read> face_r: array<u32>;
@group(0) @binding(3) var<storage, read> face_b: array<u32>;
@group(0) @binding(4) var<storage, read> face_l: array<u32>;
@group(0) @binding(5) var<storage, read> face_u: array<u32>;
@group(0) @binding(6) var<storage, read> face_d: array<u32>;
@group(0) @binding(7) var<storage, read_write> erp: array<u32>;

fn face_texel(k: u32, x: i32, y: i32) -> vec4<f32> {
    let n = i32(params.face_size);
    let idx = u32(clamp(y, 0, n - 1) * n + clamp(x, 0, n - 1));
    var p: u32;
    switch k {
        case 0u: { p = face_f[idx]; }
        case 1u: { p = face_r[idx]; }
        case 2u: { p = face_b[idx]; }
        case 3u: { p = face_l[idx]; }
        case 4u: { p = face_u[idx]; }
        default: { p = face_d[idx]; }
    }
    return unpack_rgba(p);
}

fn face_for(d: vec3<f32>) -> u32 {
    let a = abs(d);
    if a.z >= a.x && a.z >= a.y {
        return select(2u, 0u, d.z >= 0.0);
    }
    if a.x >= a.y {
        return select(3u, 1u, d.x >= 0.0);
    }
    return select(5u, 4u, d.y < 0.0);
}

@compute @workgroup_size(256)
fn face_to_erp(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let pixel = invocation_from_folded(lid, wid, nwg, WG);
    if pixel >= params.erp_width * params.erp_height {
        return;
    }
    let x = pixel % params.erp_width;
    let y = pixel / params.erp_width;
    let lon = ((f32(x) + 0.5) / f32(params.erp_width) - 0.5) * 2.0 * PI;
    let lat = (0.5 - (f32(y) + 0.5) / f32(params.erp_height)) * PI;
    let d = vec3<f32>(cos(lat) * sin(lon), -sin(lat), cos(lat) * cos(lon));
    let k = face_for(d);
    let c = vec3<f32>(
        dot(params.rot[3u * k].xyz, d),
        dot(params.rot[3u * k + 1u].xyz, d),
        dot(params.rot[3u * k + 2u].xyz, d),
    );
    let u = params.focal * c.x / c.z + params.cx - 0.5;
    let v = params.focal * c.y / c.z + params.cy - 0.5;
    var color: vec4<f32>;
    if params.sampling == FILTER_NEAREST {
        color = face_texel(k, i32(floor(u + 0.5)), i32(floor(v + 0.5)));
    } else {
        let x0 = floor(u);
        let y0 = floor(v);
        let fx = u - x0;
        let fy = v - y0;
        let xi = i32(x0);
        let yi = i32(y0);
        let top = face_texel(k, xi, yi) * (1.0 - fx) + face_texel(k, xi + 1, yi) * fx;
        let bottom = face_texel(k, xi, yi + 1) * (1.0 - fx) + face_texel(k, xi + 1, yi + 1) * fx;
        color = top * (1.0 - fy) + bottom * fy;
    }
    erp[pixel] = pack_rgba(color);
}
