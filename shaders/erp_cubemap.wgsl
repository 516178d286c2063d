// ERP -> one cube face. One invocation per face pixel; the host launches the
// six faces (F R B L U D) one after another, each into its own buffer, so a
// face never has to share a binding with the others.
//
// Face pixel (i, j) has the camera ray ((i + 0.5 - cx) / f, (j + 0.5 - cy) / f, 1)
// with f = cx = cy = size / 2 (90° between the outer pixel edges, COLMAP's
// pixel convention); `rot` = R_pano_face turns it into the panorama frame
// (x right, y down, z forward), and the ERP formula of CONVENTIONS.md gives
// the source pixel. The rotation comes from the host (geometry/cubemap.rs),
// the one place that defines the faces.
//
// Pixels are RGBA8 packed little-endian in a u32 (r in the low byte), the
// byte order of an RGBA image buffer. Longitude wraps, latitude clamps.

const WG: u32 = 256u;
const FILTER_BILINEAR: u32 = 0u;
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
    // R_pano_face, one row per vec4 (w unused).
    rot_row0: vec4<f32>,
    rot_row1: vec4<f32>,
    rot_row2: vec4<f32>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> erp: array<u32>;
@group(0) @binding(2) var<storage, read_write> face: array<u32>;

fn erp_texel(x: i32, y: i32) -> vec4<f32> {
    return unpack_rgba(erp[erp_index(x, y, params.erp_width, params.erp_height)]);
}

@compute @workgroup_size(256)
fn erp_to_face(
    @builtin(local_invocation_index) lid: u32,
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let pixel = invocation_from_folded(lid, wid, nwg, WG);
    let n = params.face_size;
    if pixel >= n * n {
        return;
    }
    let i = pixel % n;
    let j = pixel / n;
    let c = vec3<f32>(
        (f32(i) + 0.5 - params.cx) / params.focal,
        (f32(j) + 0.5 - params.cy) / params.focal,
        1.0,
    );
    let d = vec3<f32>(dot(params.rot_row0.xyz, c), dot(params.rot_row1.xyz, c), dot(params.rot_row2.xyz, c));
    let uv = erp_pixel(lon_lat(d), params.erp_width, params.erp_height);
    let u = uv.x;
    let v = uv.y;

    var color: vec4<f32>;
    if params.sampling == FILTER_NEAREST {
        color = erp_texel(i32(floor(u + 0.5)), i32(floor(v + 0.5)));
    } else {
        let x0 = floor(u);
        let y0 = floor(v);
        let fx = u - x0;
        let fy = v - y0;
        let xi = i32(x0);
        let yi = i32(y0);
        let top = erp_texel(xi, yi) * (1.0 - fx) + erp_texel(xi + 1, yi) * fx;
        let bottom = erp_texel(xi, yi + 1) * (1.0 - fx) + erp_texel(xi + 1, yi + 1) * fx;
        color = top * (1.0 - fy) + bottom * fy;
    }
    face[pixel] = pack_rgba(color);
}
