// Helpers shared by every kernel, prepended to each shaders/NAME.wgsl when
// it is compiled (build.rs generates the prepended source and the Rust side
// of each interface). Only pure functions live here: no bindings, no
// `params`, no workgroup memory, so prepending cannot change a shader's
// interface, and a shader that does not call one pays nothing.

// Workgroup index of a folded dispatch: grids over 65,535 workgroups are
// folded over x and y by the host (`gpu::fold_workgroups`), so this is the
// group's position in the unfolded, one-dimensional grid.
fn workgroup_from_folded(wid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return wid.x + wid.y * nwg.x;
}

// Global invocation index of a folded dispatch of `wg`-wide workgroups.
fn invocation_from_folded(lid: u32, wid: vec3<u32>, nwg: vec3<u32>, wg: u32) -> u32 {
    return workgroup_from_folded(wid, nwg) * wg + lid;
}

// RGBA8 packed little-endian in a u32 (r in the low byte), the layout of
// `image::RgbaImage` bytes cast to u32, as floats in 0..255.
fn unpack_rgba(p: u32) -> vec4<f32> {
    return vec4<f32>(f32(p & 0xffu), f32((p >> 8u) & 0xffu), f32((p >> 16u) & 0xffu), f32(p >> 24u));
}

// The inverse of unpack_rgba, rounding half up and saturating to 0..255.
fn pack_rgba(c: vec4<f32>) -> u32 {
    let q = vec4<u32>(clamp(floor(c + vec4<f32>(0.5)), vec4<f32>(0.0), vec4<f32>(255.0)));
    return q.x | (q.y << 8u) | (q.z << 16u) | (q.w << 24u);
}

// Byte `i` of a u8 image stored four pixels per u32 (pixel i in byte i % 4
// of word i / 4): callers index the word, this picks the byte.
fn byte_of_word(word: u32, i: u32) -> u32 {
    return (word >> ((i & 3u) * 8u)) & 0xffu;
}

// Integer voxel of a point for a grid of voxel 1 / inv_voxel.
fn voxel_of(p: vec3<f32>, inv_voxel: f32) -> vec3<i32> {
    return vec3<i32>(floor(p * inv_voxel));
}

// Teschner et al.'s spatial hash of a voxel in wrapping u32 arithmetic,
// masked to a power-of-two table. voxel_grid builds its table with this and
// icp queries that table with it, so the two cannot disagree.
fn voxel_slot(v: vec3<i32>, table_mask: u32) -> u32 {
    let h = (u32(v.x) * 73856093u) ^ (u32(v.y) * 19349663u) ^ (u32(v.z) * 83492791u);
    return h & table_mask;
}

// The distinct hash slots of the 27 voxels around `centre`, in (dz, dy, dx)
// order, into `slots`; returns how many. Colliding voxels share a slot, and
// a slot scanned twice would list its points twice. voxel_grid's queries
// and fpfh's neighbour lists walk the grid through this.
fn neighbour_slots(centre: vec3<i32>, table_mask: u32, slots: ptr<function, array<u32, 27>>) -> u32 {
    var n = 0u;
    for (var dz = -1; dz <= 1; dz = dz + 1) {
        for (var dy = -1; dy <= 1; dy = dy + 1) {
            for (var dx = -1; dx <= 1; dx = dx + 1) {
                let s = voxel_slot(centre + vec3<i32>(dx, dy, dz), table_mask);
                var seen = false;
                for (var v = 0u; v < n; v = v + 1u) {
                    if (*slots)[v] == s {
                        seen = true;
                    }
                }
                if !seen {
                    (*slots)[n] = s;
                    n = n + 1u;
                }
            }
        }
    }
    return n;
}

// The neighbour order of the grid searches: by squared distance, ties to
// the lower point index, so a list does not depend on the scan order.
fn nearer(d2a: f32, ia: u32, d2b: f32, ib: u32) -> bool {
    return d2a < d2b || (d2a == d2b && ia < ib);
}

const PI: f32 = 3.14159265358979;

// Longitude and latitude of a direction in the panorama frame (x right,
// y down, z forward), as CONVENTIONS.md defines the ERP. Straight up or down
// the longitude is undefined; it is pinned to 0 so that every implementation
// samples the same pole texel (atan2(0, 0) varies between them).
fn lon_lat(d: vec3<f32>) -> vec2<f32> {
    var lon = 0.0;
    if d.x != 0.0 || d.z != 0.0 {
        lon = atan2(d.x, d.z);
    }
    let lat = atan2(-d.y, sqrt(d.x * d.x + d.z * d.z));
    return vec2<f32>(lon, lat);
}

// Continuous pixel coordinates (pixel centres at integers) of a longitude
// and latitude in a w x h ERP image.
fn erp_pixel(ll: vec2<f32>, w: u32, h: u32) -> vec2<f32> {
    return vec2<f32>((ll.x / (2.0 * PI) + 0.5) * f32(w) - 0.5, (0.5 - ll.y / PI) * f32(h) - 0.5);
}

// Index of texel (x, y) of a w x h ERP image stored row by row: the
// longitude wraps around, the latitude clamps at the poles.
fn erp_index(x: i32, y: i32, w: u32, h: u32) -> u32 {
    let wi = i32(w);
    let xw = ((x % wi) + wi) % wi;
    let yc = clamp(y, 0, i32(h) - 1);
    return u32(yc) * w + u32(xw);
}

// ---------- 3D Gaussian Splatting (the splat_* kernels) ----------

// Layout of omnisplat::splat::Splat2d (48 bytes).
struct Splat2d {
    mean_x: f32,
    mean_y: f32,
    conic_a: f32,
    conic_b: f32,
    conic_c: f32,
    depth: f32,
    colour_r: f32,
    colour_g: f32,
    colour_b: f32,
    opacity: f32,
    extent_x: f32,
    extent_y: f32,
}

// The camera model. The projection kernels (splat_project_fwd / _bwd) reach
// the camera only through these functions: a camera-frame point's pixel, the
// rows of the Jacobian d pixel / d t that EWA splatting linearises with, the
// backward of both, and a pixel's ray (as CameraF64's methods in
// src/kernels/splat_project_fwd.rs). Tile binning and the rasterizer work in
// pixels and never see the camera, so another model (the equirectangular
// camera) is another set of these functions, not another rasterizer.
struct PinholeCamera {
    focal: vec2<f32>,
    principal: vec2<f32>,
    // x/z and y/z are clamped to ±lim where the Jacobian is formed: 1.3 ×
    // the tangent of the half field of view, the original 3DGS's guard
    // against splats far outside the view.
    lim: vec2<f32>,
}

// Rows of a 2×3 Jacobian.
struct Jacobian2x3 {
    r0: vec3<f32>,
    r1: vec3<f32>,
}

// Pixel of camera-frame point t (continuous: pixel (x, y) is sampled at
// (x + 0.5, y + 0.5)).
fn pinhole_pixel(cam: PinholeCamera, t: vec3<f32>) -> vec2<f32> {
    let iz = 1.0 / t.z;
    return vec2<f32>(cam.focal.x * t.x * iz + cam.principal.x, cam.focal.y * t.y * iz + cam.principal.y);
}

fn pinhole_jacobian(cam: PinholeCamera, t: vec3<f32>) -> Jacobian2x3 {
    let tx = clamp(t.x / t.z, -cam.lim.x, cam.lim.x) * t.z;
    let ty = clamp(t.y / t.z, -cam.lim.y, cam.lim.y) * t.z;
    let iz = 1.0 / t.z;
    return Jacobian2x3(
        vec3<f32>(cam.focal.x * iz, 0.0, -cam.focal.x * tx * iz * iz),
        vec3<f32>(0.0, cam.focal.y * iz, -cam.focal.y * ty * iz * iz),
    );
}

// dL/dt from dL/dpixel and dL/dJ (rows), through both functions above: in a
// clamped axis x gets nothing from J and z the term of the clamped position.
fn pinhole_backward(cam: PinholeCamera, t: vec3<f32>, d_pixel: vec2<f32>, d_j: Jacobian2x3) -> vec3<f32> {
    let ux = t.x / t.z;
    let uy = t.y / t.z;
    let clamped_x = ux < -cam.lim.x || ux > cam.lim.x;
    let clamped_y = uy < -cam.lim.y || uy > cam.lim.y;
    let tx = clamp(ux, -cam.lim.x, cam.lim.x) * t.z;
    let ty = clamp(uy, -cam.lim.y, cam.lim.y) * t.z;
    let fx = cam.focal.x;
    let fy = cam.focal.y;
    let iz = 1.0 / t.z;
    let iz2 = iz * iz;
    let iz3 = iz2 * iz;
    var d_t = vec3<f32>(0.0, 0.0, -fx * iz2 * d_j.r0.x - fy * iz2 * d_j.r1.y);
    if clamped_x {
        d_t.z = d_t.z + fx * tx * iz3 * d_j.r0.z;
    } else {
        d_t.x = d_t.x - fx * iz2 * d_j.r0.z;
        d_t.z = d_t.z + 2.0 * fx * tx * iz3 * d_j.r0.z;
    }
    if clamped_y {
        d_t.z = d_t.z + fy * ty * iz3 * d_j.r1.z;
    } else {
        d_t.y = d_t.y - fy * iz2 * d_j.r1.z;
        d_t.z = d_t.z + 2.0 * fy * ty * iz3 * d_j.r1.z;
    }
    d_t.x = d_t.x + fx * iz * d_pixel.x;
    d_t.y = d_t.y + fy * iz * d_pixel.y;
    d_t.z = d_t.z - fx * t.x * iz2 * d_pixel.x - fy * t.y * iz2 * d_pixel.y;
    return d_t;
}

// The direction (camera frame, z = 1) of the ray through continuous pixel
// coordinates: pinhole_pixel's inverse.
fn pinhole_ray(cam: PinholeCamera, pixel: vec2<f32>) -> vec3<f32> {
    return vec3<f32>((pixel - cam.principal) / cam.focal, 1.0);
}

// The equirectangular camera (CONVENTIONS.md, "ERP pixel ↔ ray"), as
// CameraF64::erp_{pixel, jacobian, backward, ray} in
// src/kernels/splat_project_fwd.rs. Named equirect_* because erp_pixel
// above is taken (the ERP images' texel-centre mapping the sampling kernels
// use) and WGSL has no overloading. `size` is (W, H), W = 2 H.
struct EquirectCamera {
    size: vec2<f32>,
}

// Gaussians with sqrt(x² + z²) < EQUIRECT_POLE_CAP |t| (within 0.057° of
// the zenith or nadir) are culled: the longitude's derivative grows as
// 1 / sqrt(x² + z²) there (ERP_POLE_CAP on the host says more).
const EQUIRECT_POLE_CAP: f32 = 1e-3;

// The depth a camera model sorts and culls by (z for the pinhole; the
// distance for the equirectangular camera, which sees all around), or -1
// when the point is culled: outside [near, far] (NaN too: every comparison
// is false) or, equirectangular, inside a polar cap. The projection forward
// and backward both cull through this, so they agree on which Gaussians
// exist.
fn camera_depth(erp: bool, t: vec3<f32>, near: f32, far: f32) -> f32 {
    let depth = select(t.z, length(t), erp);
    if !(depth >= near && depth <= far) {
        return -1.0;
    }
    if erp && !(sqrt(t.x * t.x + t.z * t.z) >= EQUIRECT_POLE_CAP * depth) {
        return -1.0;
    }
    return depth;
}

// Rows of J = d pixel / d t for the camera in use (the projection forward
// and backward both form it here, so they linearise alike).
fn camera_jacobian(erp: bool, pinhole: PinholeCamera, equirect: EquirectCamera, t: vec3<f32>) -> Jacobian2x3 {
    if erp {
        return equirect_jacobian(equirect, t);
    }
    return pinhole_jacobian(pinhole, t);
}

// Longitude θ = atan2(x, z) grows to the right, latitude
// φ = atan2(-y, sqrt(x² + z²)) upwards (y is down). CONVENTIONS gives pixel
// centres u = (θ/2π + 0.5) W - 0.5, v = (0.5 - φ/π) H - 0.5; the splat
// kernels sample pixel (x, y) at (x + 0.5, y + 0.5), so here
// px = (θ/2π + 0.5) W, py = (0.5 - φ/π) H. px is put in [0, W) (θ = π, and
// rounding just below it, give W: the column of 0); the shift is a
// constant, so equirect_jacobian is the derivative everywhere. A splat
// whose box crosses the ±180° seam is drawn on both sides of it: the
// binning and the rasterizer wrap (wrap_periodic below).
fn equirect_pixel(cam: EquirectCamera, t: vec3<f32>) -> vec2<f32> {
    let theta = atan2(t.x, t.z);
    let phi = atan2(-t.y, sqrt(t.x * t.x + t.z * t.z));
    var px = (theta / (2.0 * PI) + 0.5) * cam.size.x;
    if px >= cam.size.x {
        px = px - cam.size.x;
    }
    if px < 0.0 {
        px = px + cam.size.x;
    }
    return vec2<f32>(px, (0.5 - phi / PI) * cam.size.y);
}

// The exact Jacobian of equirect_pixel (no clamp: the polar cap culls).
// With r² = x² + z², ρ² = r² + y²: dθ/dt = (z, 0, -x) / r²,
// dφ/dt = (x y, -r², z y) / (r ρ²), scaled by W/2π and -H/π.
fn equirect_jacobian(cam: EquirectCamera, t: vec3<f32>) -> Jacobian2x3 {
    let a = cam.size.x / (2.0 * PI);
    let b = -cam.size.y / PI;
    let r2 = t.x * t.x + t.z * t.z;
    let r = sqrt(r2);
    let rho2 = r2 + t.y * t.y;
    let q = 1.0 / (r * rho2);
    return Jacobian2x3(
        vec3<f32>(a * t.z / r2, 0.0, -a * t.x / r2),
        vec3<f32>(b * t.x * t.y * q, -b * r / rho2, b * t.z * t.y * q),
    );
}

// dL/dt from dL/dpixel and dL/dJ (rows) through both functions above:
// Jᵀ dL/dpixel plus each entry of J differentiated. q = 1 / (r ρ²) has
// dq/dx = -q x s, dq/dz = -q z s (s = (ρ² + 2 r²) / (r² ρ²)),
// dq/dy = -2 q y / ρ².
fn equirect_backward(cam: EquirectCamera, t: vec3<f32>, d_pixel: vec2<f32>, d_j: Jacobian2x3) -> vec3<f32> {
    let x = t.x;
    let y = t.y;
    let z = t.z;
    let a = cam.size.x / (2.0 * PI);
    let b = -cam.size.y / PI;
    let j = equirect_jacobian(cam, t);
    var d_t = j.r0 * d_pixel.x + j.r1 * d_pixel.y;
    let r2 = x * x + z * z;
    let r = sqrt(r2);
    let rho2 = r2 + y * y;
    let q = 1.0 / (r * rho2);
    // Row 0: a (z, 0, -x) / r².
    let ar4 = a / (r2 * r2);
    let g00 = d_j.r0.x;
    let g02 = d_j.r0.z;
    d_t.x = d_t.x + ar4 * (-2.0 * x * z * g00 + (x * x - z * z) * g02);
    d_t.z = d_t.z + ar4 * ((x * x - z * z) * g00 + 2.0 * x * z * g02);
    // Row 1: b (x y q, -r / ρ², z y q).
    let s = (rho2 + 2.0 * r2) / (r2 * rho2);
    let wy = 1.0 - 2.0 * y * y / rho2;
    let rho4 = rho2 * rho2;
    let g10 = d_j.r1.x;
    let g11 = d_j.r1.y;
    let g12 = d_j.r1.z;
    let m = (rho2 - 2.0 * r2) / (r * rho4);
    let xyzqs = x * y * z * q * s;
    d_t.x = d_t.x + b * (g10 * y * q * (1.0 - x * x * s) - g11 * x * m - g12 * xyzqs);
    d_t.y = d_t.y + b * (g10 * x * q * wy + g11 * 2.0 * r * y / rho4 + g12 * z * q * wy);
    d_t.z = d_t.z + b * (-g10 * xyzqs - g11 * z * m + g12 * y * q * (1.0 - z * z * s));
    return d_t;
}

// The unit ray through continuous pixel coordinates: θ = (px/W - 0.5) 2π,
// φ = (0.5 - py/H) π, d = (cos φ sin θ, -sin φ, cos φ cos θ).
fn equirect_ray(cam: EquirectCamera, pixel: vec2<f32>) -> vec3<f32> {
    let theta = (pixel.x / cam.size.x - 0.5) * 2.0 * PI;
    let phi = (0.5 - pixel.y / cam.size.y) * PI;
    return vec3<f32>(cos(phi) * sin(theta), -sin(phi), cos(phi) * cos(theta));
}

// The rotation of quaternion q = (w, x, y, z), which the caller has
// normalised (splat_project_fwd and _bwd, as splat::math::quat_to_rotation).
fn quat_rotation(q: vec4<f32>) -> mat3x3<f32> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    // Columns of the row-major matrix of the reference.
    return mat3x3<f32>(
        vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        vec3<f32>(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        vec3<f32>(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    );
}

// The SH basis at unit direction d, coefficients 0..16 (those above the
// degree zero).
fn sh_basis(degree: u32, d: vec3<f32>) -> array<f32, 16> {
    var b: array<f32, 16>;
    let x = d.x;
    let y = d.y;
    let z = d.z;
    b[0] = 0.28209479177387814;
    if degree >= 1u {
        b[1] = -0.4886025119029199 * y;
        b[2] = 0.4886025119029199 * z;
        b[3] = -0.4886025119029199 * x;
    }
    if degree >= 2u {
        let xx = x * x;
        let yy = y * y;
        let zz = z * z;
        b[4] = 1.0925484305920792 * x * y;
        b[5] = -1.0925484305920792 * y * z;
        b[6] = 0.31539156525252005 * (2.0 * zz - xx - yy);
        b[7] = -1.0925484305920792 * x * z;
        b[8] = 0.5462742152960396 * (xx - yy);
    }
    if degree >= 3u {
        let xx = x * x;
        let yy = y * y;
        let zz = z * z;
        b[9] = -0.5900435899266435 * y * (3.0 * xx - yy);
        b[10] = 2.890611442640554 * x * y * z;
        b[11] = -0.4570457994644658 * y * (4.0 * zz - xx - yy);
        b[12] = 0.3731763325901154 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
        b[13] = -0.4570457994644658 * x * (4.0 * zz - xx - yy);
        b[14] = 1.445305721320277 * z * (xx - yy);
        b[15] = -0.5900435899266435 * x * (xx - 3.0 * yy);
    }
    return b;
}

// The representative of d modulo `period` in [-period / 2, period / 2): the
// offset of a pixel from the nearest periodic image of a splat's mean across
// an equirectangular image (period W; splat_intersect and splat_raster_*).
// The division (WGSL allows it 2.5 ulp) only guesses the period count k;
// for |d| < 2^24, d - k period is exact (k period is an integer, d's ulp at
// most 1) and the two steps bring a guess one period off into the half-open
// range, so the result is d's exact representative, as the host's f64
// `wrap_offset` finds it. The one exception is within an ulp of the
// antipode (|result| next to period / 2, just below a power of two), where
// a wrong guess rounds and may land on the other image: there the nearest
// image changes anyway (a splat that reaches that far is discontinuous at
// its antipode whichever image a pixel takes).
fn wrap_periodic(d: f32, period: f32) -> f32 {
    var r = d - period * floor(d / period + 0.5);
    if r >= 0.5 * period {
        r = r - period;
    }
    if r < -0.5 * period {
        r = r + period;
    }
    return r;
}
