//! 3DGS projection, forward: each Gaussian's parameters become the 2D splat
//! record the rasterizer reads ([`Splat2d`]), by EWA splatting as the
//! original 3DGS does it. Host wrapper of `shaders/splat_project_fwd.wgsl`
//! and its f64 CPU reference side by side.
//!
//! Per Gaussian: camera-frame mean `t = R_cw p + t_cw` (culled outside
//! `[NEAR, FAR]`), `Σ = M Mᵀ` with `M = R(q/|q|) diag(exp(log_scales))`,
//! the pinhole Jacobian `J` at `t` with `x/z, y/z` clamped to `±1.3 tan`
//! of the half field of view (the original's guard against splats at the
//! border blowing up), `Σ2d = J W Σ Wᵀ Jᵀ + COV2D_BLUR I`, conic its
//! inverse, opacity the sigmoid of the logit (culled below `MIN_ALPHA`),
//! the exact bounding box of the ellipse where alpha reaches `MIN_ALPHA`
//! (culled when it misses the image), colour from the SH at the direction
//! from the camera centre, depth `t.z`. Culled records are all zeros.
//!
//! An equirectangular camera ([`CameraModel::Equirect`]) changes only the
//! camera functions ([`CameraF64::erp_pixel`] and its siblings, as
//! `equirect_*` in `shaders/common.wgsl`): the mean projects by longitude
//! and latitude, `J` is that map's exact Jacobian (no clamp), the depth is
//! the distance `ρ = |t|` (culled outside `[NEAR, FAR]`), nothing is culled
//! for lying outside a frustum, and Gaussians within the polar cap
//! `sqrt(x² + z²) < ERP_POLE_CAP ρ` are culled (see [`ERP_POLE_CAP`]). The
//! projected mean's x is in `[0, W)`; a splat whose box crosses the ±180°
//! seam is drawn on both sides of it (the binning and the rasterizer wrap
//! the columns, see [`CameraModel::Equirect`]).
//!
//! The determinant of `Σ2d` is formed by Cauchy-Binet (the sum of the
//! squared 2x2 minors of `J W M` plus the blur terms), a sum of
//! non-negative terms, rather than `ac - b²`: for a needle-thin Gaussian
//! `ac - b²` cancels to noise in f32, this does not. A zero quaternion
//! (no rotation defined) culls.
//!
//! One invocation per Gaussian, 32 to a workgroup: 236 bytes in and 48 out
//! each (at SH degree 3) and a few hundred FLOPs, so the pass is
//! memory-bound: a million Gaussians move 284 MB, about 0.4 ms at a 4080's
//! ~700 GB/s. A workgroup is one warp of the users' GPU (32): the
//! invocations share nothing, so a larger group would buy nothing.

use std::f64::consts::PI;

use rayon::prelude::*;

use super::wgsl::splat_project_fwd::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, TrackedBuffer, Vec4f};
use crate::splat::device::{decode_splats, DeviceGaussians, GROUP_FLOATS, GROUP_NAMES};
use crate::splat::math::{
    dot3, mat_vec, normalize_quat, quat_to_rotation, sh_basis, sigmoid, to_f64, transpose, Mat3,
};
use crate::splat::types::{
    sh_coeffs, Camera, CameraModel, Gaussians, Splat2d, COV2D_BLUR, FAR, MAX_SH_DEGREE, MIN_ALPHA,
    NEAR, SH_REST,
};

pub const SHADER: &str = super::wgsl::splat_project_fwd::NAME;
/// Invocations per workgroup (one Gaussian each).
pub const WG: u64 = 32;
/// Floats per [`Splat2d`] record.
pub const RECORD_FLOATS: u64 = 12;
/// `x/z` and `y/z` are clamped to this multiple of the half field of
/// view's tangent before the Jacobian is formed (the original's 1.3).
pub const JACOBIAN_CLAMP: f64 = 1.3;
/// The polar cap an equirectangular camera culls: a Gaussian whose mean is
/// within `sqrt(x² + z²) < ERP_POLE_CAP · ρ` of the zenith or nadir axis
/// (0.057° of the pole) is culled. The longitude's derivative grows as
/// `1 / sqrt(x² + z²)`; the cap keeps every visible splat's Jacobian (and
/// its gradient, which goes as the square of that) finite in f32, and is a
/// third of a pixel row of a 1024-row panorama, so only splats that are
/// mostly within the first or last row are lost. `EQUIRECT_POLE_CAP` in
/// `shaders/common.wgsl` is the same number.
pub const ERP_POLE_CAP: f64 = 1e-3;

/// The camera in f64, with what the projection derives from it.
#[derive(Debug, Clone, Copy)]
pub struct CameraF64 {
    pub width: f64,
    pub height: f64,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// `R_cw` (row-major), `W` of the EWA formulas.
    pub rotation: Mat3,
    pub translation: [f64; 3],
    pub centre: [f64; 3],
    /// Clamp of `x/z`, `y/z`: `1.3 · width / (2 fx)`, likewise y
    /// (pinhole only).
    pub lim: [f64; 2],
    pub model: CameraModel,
}

impl CameraF64 {
    pub fn new(cam: &Camera) -> CameraF64 {
        let rotation = cam.rotation.map(to_f64);
        let translation = to_f64(cam.translation);
        let rt = transpose(&rotation);
        let c = mat_vec(&rt, translation);
        let (width, height) = (cam.width as f64, cam.height as f64);
        let (fx, fy) = (cam.fx as f64, cam.fy as f64);
        CameraF64 {
            width,
            height,
            fx,
            fy,
            cx: cam.cx as f64,
            cy: cam.cy as f64,
            rotation,
            translation,
            centre: [-c[0], -c[1], -c[2]],
            lim: [
                JACOBIAN_CLAMP * width / (2.0 * fx),
                JACOBIAN_CLAMP * height / (2.0 * fy),
            ],
            model: cam.model,
        }
    }

    /// The depth of camera-frame point `t` that culls and sorts: `z` for
    /// the pinhole, the distance `|t|` for the equirectangular camera
    /// (which sees all around, so `z` can be anything).
    pub fn depth(&self, t: [f64; 3]) -> f64 {
        match self.model {
            CameraModel::Pinhole => t[2],
            CameraModel::Equirect => dot3(t, t).sqrt(),
        }
    }

    /// `d depth · d_depth` as a camera-frame vector: `z`'s is the z axis,
    /// the distance's the unit vector `t / |t|` (the depth loss reaches the
    /// mean this way).
    pub fn depth_backward(&self, t: [f64; 3], d_depth: f64) -> [f64; 3] {
        match self.model {
            CameraModel::Pinhole => [0.0, 0.0, d_depth],
            CameraModel::Equirect => {
                let len = dot3(t, t).sqrt();
                t.map(|x| d_depth * x / len)
            }
        }
    }

    /// Whether the camera can project `t` at all: depth within
    /// `[NEAR, FAR]` (false for NaN), and for the equirectangular camera
    /// outside the polar cap ([`ERP_POLE_CAP`]). The frustum test is the
    /// projection's (on the splat's box).
    pub fn in_range(&self, t: [f64; 3]) -> bool {
        let depth = self.depth(t);
        if !(depth >= NEAR as f64 && depth <= FAR as f64) {
            return false;
        }
        match self.model {
            CameraModel::Pinhole => true,
            CameraModel::Equirect => (t[0] * t[0] + t[2] * t[2]).sqrt() >= ERP_POLE_CAP * depth,
        }
    }
}

/// The camera model, behind the functions the projection reaches it by
/// (as `shaders/common.wgsl`'s `pinhole_*` and `equirect_*`): a
/// camera-frame point's pixel, the Jacobian EWA splatting linearises with,
/// the backward of both, and a pixel's ray. The tile binning and the
/// rasterizer work in pixels and never see the camera, so the
/// equirectangular camera is another implementation of these, not another
/// rasterizer. Each dispatches on [`CameraF64::model`].
impl CameraF64 {
    /// The pixel of camera-frame point `t` (continuous coordinates: pixel
    /// `(x, y)` is sampled at `(x + 0.5, y + 0.5)`).
    pub fn pixel(&self, t: [f64; 3]) -> [f64; 2] {
        match self.model {
            CameraModel::Pinhole => self.pinhole_pixel(t),
            CameraModel::Equirect => self.erp_pixel(t),
        }
    }

    /// Rows of `J = d pixel / d t` as EWA uses it, and whether each axis
    /// was clamped (the pinhole's guard; the equirectangular Jacobian is
    /// never clamped: the polar cap culls instead).
    pub fn jacobian(&self, t: [f64; 3]) -> ([[f64; 3]; 2], [bool; 2]) {
        match self.model {
            CameraModel::Pinhole => self.pinhole_jacobian(t),
            CameraModel::Equirect => (self.erp_jacobian(t), [false; 2]),
        }
    }

    /// `dL/dt` from `dL/dpixel` and `dL/dJ` (rows) through [`Self::pixel`]
    /// and [`Self::jacobian`].
    pub fn backward(&self, t: [f64; 3], d_pixel: [f64; 2], d_j: [[f64; 3]; 2]) -> [f64; 3] {
        match self.model {
            CameraModel::Pinhole => self.pinhole_backward(t, d_pixel, d_j),
            CameraModel::Equirect => self.erp_backward(t, d_pixel, d_j),
        }
    }

    /// The direction (camera frame) of the ray through continuous pixel
    /// coordinates `pixel`: [`Self::pixel`]'s inverse up to the ray's
    /// length (`z = 1` for the pinhole, unit for the equirectangular).
    pub fn ray(&self, pixel: [f64; 2]) -> [f64; 3] {
        match self.model {
            CameraModel::Pinhole => self.pinhole_ray(pixel),
            CameraModel::Equirect => self.erp_ray(pixel),
        }
    }

    pub fn pinhole_pixel(&self, t: [f64; 3]) -> [f64; 2] {
        [
            self.fx * t[0] / t[2] + self.cx,
            self.fy * t[1] / t[2] + self.cy,
        ]
    }

    /// Formed at `x/z`, `y/z` clamped to `±lim` (the original 3DGS's guard
    /// against splats far outside the view).
    pub fn pinhole_jacobian(&self, t: [f64; 3]) -> ([[f64; 3]; 2], [bool; 2]) {
        let z = t[2];
        let mut clamped = [false; 2];
        let mut at = [0.0; 2];
        for a in 0..2 {
            let u = t[a] / z;
            let uc = u.clamp(-self.lim[a], self.lim[a]);
            clamped[a] = uc != u;
            at[a] = uc * z;
        }
        let j = [
            [self.fx / z, 0.0, -self.fx * at[0] / (z * z)],
            [0.0, self.fy / z, -self.fy * at[1] / (z * z)],
        ];
        (j, clamped)
    }

    /// In a clamped axis `x` gets nothing from `J` and `z` the term of the
    /// clamped position (the exact derivative).
    pub fn pinhole_backward(&self, t: [f64; 3], d_pixel: [f64; 2], d_j: [[f64; 3]; 2]) -> [f64; 3] {
        let [x, y, z] = t;
        let (fx, fy) = (self.fx, self.fy);
        let mut d_t = [0.0; 3];
        d_t[2] += -fx / (z * z) * d_j[0][0] - fy / (z * z) * d_j[1][1];
        for (a, fa) in [(0, fx), (1, fy)] {
            let u = t[a] / z;
            let uc = u.clamp(-self.lim[a], self.lim[a]);
            let at = uc * z;
            let g02 = d_j[a][2];
            if uc != u {
                // J_a2 = -f (x/z)_clamped / z.
                d_t[2] += fa * at / (z * z * z) * g02;
            } else {
                d_t[a] += -fa / (z * z) * g02;
                d_t[2] += 2.0 * fa * at / (z * z * z) * g02;
            }
        }
        d_t[0] += fx / z * d_pixel[0];
        d_t[1] += fy / z * d_pixel[1];
        d_t[2] += -fx * x / (z * z) * d_pixel[0] - fy * y / (z * z) * d_pixel[1];
        d_t
    }

    /// `z = 1`.
    pub fn pinhole_ray(&self, pixel: [f64; 2]) -> [f64; 3] {
        [
            (pixel[0] - self.cx) / self.fx,
            (pixel[1] - self.cy) / self.fy,
            1.0,
        ]
    }

    /// Equirectangular: longitude `θ = atan2(x, z)` (growing to the right),
    /// latitude `φ = atan2(-y, sqrt(x² + z²))` (growing upwards; y is
    /// down), as CONVENTIONS.md's "ERP pixel ↔ ray". CONVENTIONS gives
    /// pixel *centres* `u = (θ/2π + 0.5)·W − 0.5`, `v = (0.5 − φ/π)·H −
    /// 0.5`; the splat kernels sample pixel `(x, y)` at `(x + 0.5, y +
    /// 0.5)`, so here `px = (θ/2π + 0.5)·W`, `py = (0.5 − φ/π)·H`.
    ///
    /// The ±180° seam: `px` is put in `[0, W)` (θ = π, and f32 rounding
    /// just below it, give `W`, the same column as 0). A splat whose box
    /// crosses the seam is drawn on both sides: the binning and the
    /// rasterizer measure each pixel from the mean's periodic image nearest
    /// to it. The shift is a constant, so the derivative is
    /// [`Self::erp_jacobian`] everywhere.
    pub fn erp_pixel(&self, t: [f64; 3]) -> [f64; 2] {
        let [x, y, z] = t;
        let theta = x.atan2(z);
        let phi = (-y).atan2((x * x + z * z).sqrt());
        let mut px = (theta / (2.0 * PI) + 0.5) * self.width;
        if px >= self.width {
            px -= self.width;
        }
        if px < 0.0 {
            px += self.width;
        }
        [px, (0.5 - phi / PI) * self.erp_rows()]
    }

    /// The exact Jacobian of [`Self::erp_pixel`]: with `r² = x² + z²`,
    /// `ρ² = r² + y²`, `dθ/dt = (z, 0, −x)/r²` and
    /// `dφ/dt = (x y, −r², z y)/(r ρ²)` (φ = atan2(−y, r): y down, φ up),
    /// scaled by `W/2π` and `−H/π`. Row 0 grows as `1/r` towards the
    /// poles; [`Self::in_range`] culls the cap where it would blow up.
    pub fn erp_jacobian(&self, t: [f64; 3]) -> [[f64; 3]; 2] {
        let [x, y, z] = t;
        let (a, b) = self.erp_scales();
        let r2 = x * x + z * z;
        let r = r2.sqrt();
        let rho2 = r2 + y * y;
        let q = 1.0 / (r * rho2);
        [
            [a * z / r2, 0.0, -a * x / r2],
            [b * x * y * q, -b * r / rho2, b * z * y * q],
        ]
    }

    /// `dL/dt` through [`Self::erp_pixel`] (`Jᵀ dL/dpixel`) and
    /// [`Self::erp_jacobian`] (the derivative of each entry of `J`,
    /// weighted by `dL/dJ`).
    pub fn erp_backward(&self, t: [f64; 3], d_pixel: [f64; 2], d_j: [[f64; 3]; 2]) -> [f64; 3] {
        let [x, y, z] = t;
        let (a, b) = self.erp_scales();
        let j = self.erp_jacobian(t);
        let r2 = x * x + z * z;
        let r = r2.sqrt();
        let rho2 = r2 + y * y;
        let q = 1.0 / (r * rho2);
        let mut d_t = [0.0; 3];
        for (c, dc) in d_t.iter_mut().enumerate() {
            *dc = j[0][c] * d_pixel[0] + j[1][c] * d_pixel[1];
        }
        // Row 0: a (z, 0, -x) / r².
        let r4 = r2 * r2;
        let (g00, g02) = (d_j[0][0], d_j[0][2]);
        d_t[0] += a / r4 * (-2.0 * x * z * g00 + (x * x - z * z) * g02);
        d_t[2] += a / r4 * ((x * x - z * z) * g00 + 2.0 * x * z * g02);
        // Row 1: b (x y q, -r / ρ², z y q), q = 1 / (r ρ²), whose partials
        // are dq/dx = -q x s, dq/dz = -q z s (s = (ρ² + 2 r²) / (r² ρ²)),
        // dq/dy = -2 q y / ρ².
        let s = (rho2 + 2.0 * r2) / (r2 * rho2);
        let wy = 1.0 - 2.0 * y * y / rho2;
        let rho4 = rho2 * rho2;
        let (g10, g11, g12) = (d_j[1][0], d_j[1][1], d_j[1][2]);
        // J10 = b x y q.
        d_t[0] += g10 * b * y * q * (1.0 - x * x * s);
        d_t[1] += g10 * b * x * q * wy;
        d_t[2] += g10 * -b * x * y * z * q * s;
        // J11 = -b r / ρ².
        let m = (rho2 - 2.0 * r2) / (r * rho4);
        d_t[0] += g11 * -b * x * m;
        d_t[1] += g11 * 2.0 * b * r * y / rho4;
        d_t[2] += g11 * -b * z * m;
        // J12 = b z y q.
        d_t[0] += g12 * -b * x * y * z * q * s;
        d_t[1] += g12 * b * z * q * wy;
        d_t[2] += g12 * b * y * q * (1.0 - z * z * s);
        d_t
    }

    /// The unit ray through continuous pixel coordinates `pixel`:
    /// `θ = (px/W − 0.5)·2π`, `φ = (0.5 − py/H)·π`,
    /// `d = [cos φ sin θ, −sin φ, cos φ cos θ]`.
    pub fn erp_ray(&self, pixel: [f64; 2]) -> [f64; 3] {
        let theta = (pixel[0] / self.width - 0.5) * 2.0 * PI;
        let phi = (0.5 - pixel[1] / self.erp_rows()) * PI;
        [phi.cos() * theta.sin(), -phi.sin(), phi.cos() * theta.cos()]
    }

    /// `(W/2π, −H/π)`: d px / dθ and d py / dφ.
    fn erp_scales(&self) -> (f64, f64) {
        (self.width / (2.0 * PI), -self.erp_rows() / PI)
    }

    /// `H = W / 2`, the rows of the whole sphere, which the latitude is
    /// measured in. The image may hold only the first `height` of them (a
    /// panorama cropped above the nadir: [`Camera::equirect_cropped`]).
    pub fn erp_rows(&self) -> f64 {
        0.5 * self.width
    }
}

/// Everything the forward pass of one visible Gaussian computes that the
/// backward pass needs (f64).
#[derive(Debug, Clone, Copy)]
pub struct Projected {
    /// Camera-frame mean.
    pub t: [f64; 3],
    /// Its depth ([`CameraF64::depth`]: `z`, or the distance for the
    /// equirectangular camera).
    pub depth: f64,
    /// Unit quaternion and the norm of the stored one.
    pub qn: [f64; 4],
    pub qnorm: f64,
    pub rot: Mat3,
    pub scale: [f64; 3],
    /// `R diag(scale)`.
    pub m: Mat3,
    /// Whether `x/z` (`[0]`) and `y/z` (`[1]`) were clamped where the
    /// Jacobian was formed ([`CameraF64::jacobian`]).
    pub clamped: [bool; 2],
    /// Rows of `T = J W` and of `K = T M`.
    pub tmat: [[f64; 3]; 2],
    pub k: [[f64; 3]; 2],
    /// `Σ2d` with the blur, `[xx, xy, yy]`.
    pub cov2d: [f64; 3],
    pub conic: [f64; 3],
    pub mean: [f64; 2],
    pub opacity: f64,
    pub extent: [f64; 2],
    /// Unit view direction, and the distance it was normalised from.
    pub dir: [f64; 3],
    pub dir_len: f64,
    pub basis: [f64; 16],
    /// `sh + 0.5` per channel, before the clamp at zero.
    pub sh_shifted: [f64; 3],
    pub colour: [f64; 3],
}

impl Projected {
    pub fn record(&self) -> Splat2d {
        Splat2d {
            mean: self.mean.map(|x| x as f32),
            conic: self.conic.map(|x| x as f32),
            depth: self.depth as f32,
            colour: self.colour.map(|x| x as f32),
            opacity: self.opacity as f32,
            extent: self.extent.map(|x| x as f32),
        }
    }
}

/// SH coefficient `k` (0 = DC) of Gaussian `i`, all three channels.
pub fn sh_coefficient(g: &Gaussians, i: usize, k: usize) -> [f64; 3] {
    if k == 0 {
        to_f64(g.sh_dc[i])
    } else {
        let o = i * SH_REST + 3 * (k - 1);
        [
            g.sh_rest[o] as f64,
            g.sh_rest[o + 1] as f64,
            g.sh_rest[o + 2] as f64,
        ]
    }
}

/// The forward pass of Gaussian `i` in f64, or `None` when it is culled.
pub fn project_one(g: &Gaussians, i: usize, cam: &CameraF64, sh_degree: u32) -> Option<Projected> {
    let p = to_f64(g.means[i]);
    let w = &cam.rotation;
    let tr = mat_vec(w, p);
    let t = [
        tr[0] + cam.translation[0],
        tr[1] + cam.translation[1],
        tr[2] + cam.translation[2],
    ];
    if !cam.in_range(t) {
        return None;
    }
    let depth = cam.depth(t);
    let (qn, qnorm) = normalize_quat(to_f64(g.quats[i]))?;
    let rot = quat_to_rotation(qn);
    let scale = to_f64(g.log_scales[i]).map(f64::exp);
    let mut m = rot;
    for row in m.iter_mut() {
        for (j, x) in row.iter_mut().enumerate() {
            *x *= scale[j];
        }
    }
    let (j, clamped) = cam.jacobian(t);
    // Rows of T = J W and K = T M.
    let wt = transpose(w);
    let tmat = [mat_vec(&wt, j[0]), mat_vec(&wt, j[1])];
    let mt = transpose(&m);
    let k = [mat_vec(&mt, tmat[0]), mat_vec(&mt, tmat[1])];
    let (a0, b0, c0) = (dot3(k[0], k[0]), dot3(k[0], k[1]), dot3(k[1], k[1]));
    let minors = [
        k[0][1] * k[1][2] - k[0][2] * k[1][1],
        k[0][2] * k[1][0] - k[0][0] * k[1][2],
        k[0][0] * k[1][1] - k[0][1] * k[1][0],
    ];
    let blur = COV2D_BLUR as f64;
    let det = dot3(minors, minors) + blur * (a0 + c0) + blur * blur;
    // NaN culls too.
    if det.is_nan() || det <= 0.0 {
        return None;
    }
    let cov2d = [a0 + blur, b0, c0 + blur];
    let conic = [cov2d[2] / det, -cov2d[1] / det, cov2d[0] / det];
    let opacity = sigmoid(g.opacity_logits[i] as f64);
    if opacity.is_nan() || opacity <= MIN_ALPHA as f64 {
        return None;
    }
    let q_max = 2.0 * (opacity / MIN_ALPHA as f64).ln();
    let extent = [(q_max * cov2d[0]).sqrt(), (q_max * cov2d[2]).sqrt()];
    let mean = cam.pixel(t);
    let overlaps = mean[0] + extent[0] > 0.0
        && mean[0] - extent[0] < cam.width
        && mean[1] + extent[1] > 0.0
        && mean[1] - extent[1] < cam.height;
    if !overlaps {
        return None;
    }
    let v = [
        p[0] - cam.centre[0],
        p[1] - cam.centre[1],
        p[2] - cam.centre[2],
    ];
    let dir_len = dot3(v, v).sqrt();
    let dir = v.map(|x| x / dir_len);
    let basis = sh_basis(sh_degree, dir);
    let mut sh_shifted = [0.5; 3];
    for (kk, &b) in basis.iter().enumerate().take(sh_coeffs(sh_degree)) {
        let coeff = sh_coefficient(g, i, kk);
        for c in 0..3 {
            sh_shifted[c] += b * coeff[c];
        }
    }
    Some(Projected {
        t,
        depth,
        qn,
        qnorm,
        rot,
        scale,
        m,
        clamped,
        tmat,
        k,
        cov2d,
        conic,
        mean,
        opacity,
        extent,
        dir,
        dir_len,
        basis,
        sh_shifted,
        colour: sh_shifted.map(|x| x.max(0.0)),
    })
}

/// A clear error unless the camera can project: positive sizes, positive
/// finite focal lengths, finite principal point and pose.
pub fn validate_camera(cam: &Camera) -> Result<()> {
    if cam.width == 0 || cam.height == 0 {
        return Err(Error::InvalidArgument(format!(
            "camera is {}x{} pixels: both sizes must be positive",
            cam.width, cam.height
        )));
    }
    if cam.model == CameraModel::Equirect {
        // 360° across and 180° down at the same angle per pixel; the
        // intrinsics are unused (and not checked).
        if !cam.width.is_multiple_of(2) || cam.height as u64 * 2 > cam.width as u64 {
            return Err(Error::InvalidArgument(format!(
                "equirectangular camera is {}x{} pixels: the width must be even and the height \
                 at most half of it (2:1, or cropped above the nadir)",
                cam.width, cam.height
            )));
        }
        if let Some(x) = cam
            .rotation
            .iter()
            .flatten()
            .chain(&cam.translation)
            .find(|x| !x.is_finite())
        {
            return Err(Error::InvalidArgument(format!(
                "camera pose holds {x}: it must be finite"
            )));
        }
        return Ok(());
    }
    for (name, f) in [("fx", cam.fx), ("fy", cam.fy)] {
        if !(f.is_finite() && f > 0.0) {
            return Err(Error::InvalidArgument(format!(
                "camera {name} = {f}: focal lengths must be positive and finite"
            )));
        }
    }
    let centre = [cam.cx, cam.cy];
    let mut pose = cam
        .rotation
        .iter()
        .flatten()
        .chain(&cam.translation)
        .chain(&centre);
    if let Some(x) = pose.find(|x| !x.is_finite()) {
        return Err(Error::InvalidArgument(format!(
            "camera principal point or pose holds {x}: it must be finite"
        )));
    }
    Ok(())
}

/// A clear error unless `g`'s groups agree in length and hold finite
/// values, `sh_degree` is at most 3 and the camera is sound.
pub fn validate(g: &Gaussians, cam: &Camera, sh_degree: u32) -> Result<()> {
    if sh_degree > MAX_SH_DEGREE {
        return Err(Error::InvalidArgument(format!(
            "sh_degree {sh_degree}: at most {MAX_SH_DEGREE}"
        )));
    }
    validate_camera(cam)?;
    let n = g.len();
    if n > u32::MAX as usize {
        return Err(Error::InvalidArgument(format!(
            "{n} Gaussians: at most {} per call",
            u32::MAX
        )));
    }
    let groups: [(&str, usize, &[f32]); 6] = [
        (GROUP_NAMES[0], g.means.len(), g.means.as_flattened()),
        (
            GROUP_NAMES[1],
            g.log_scales.len(),
            g.log_scales.as_flattened(),
        ),
        (GROUP_NAMES[2], g.quats.len(), g.quats.as_flattened()),
        (GROUP_NAMES[3], g.opacity_logits.len(), &g.opacity_logits),
        (GROUP_NAMES[4], g.sh_dc.len(), g.sh_dc.as_flattened()),
        (GROUP_NAMES[5], g.sh_rest.len() / SH_REST, &g.sh_rest),
    ];
    for (k, (name, len, values)) in groups.iter().enumerate() {
        if *len != n || values.len() != n * GROUP_FLOATS[k] {
            return Err(Error::InvalidArgument(format!(
                "Gaussians: {name} holds {} floats, {n} Gaussians need {}",
                values.len(),
                n * GROUP_FLOATS[k]
            )));
        }
        if let Some(at) = values.iter().position(|x| !x.is_finite()) {
            return Err(Error::InvalidArgument(format!(
                "Gaussian {}: {name} holds {}: parameters must be finite",
                at / GROUP_FLOATS[k],
                values[at]
            )));
        }
    }
    Ok(())
}

/// CPU reference: every Gaussian's record, f64 inside, in parallel over
/// Gaussians. Inputs as [`validate`] accepts them.
pub fn project_reference(g: &Gaussians, cam: &Camera, sh_degree: u32) -> Vec<Splat2d> {
    let c = CameraF64::new(cam);
    (0..g.len())
        .into_par_iter()
        .map(|i| {
            project_one(g, i, &c, sh_degree)
                .map(|p| p.record())
                .unwrap_or_default()
        })
        .collect()
}

/// Every Gaussian's [`Splat2d`], on the device or (CPU) by the reference.
pub fn project(
    compute: &Compute,
    g: &Gaussians,
    cam: &Camera,
    sh_degree: u32,
) -> Result<Vec<Splat2d>> {
    validate(g, cam, sh_degree)?;
    match compute {
        Compute::Cpu => Ok(project_reference(g, cam, sh_degree)),
        Compute::Gpu(ctx) => {
            if g.is_empty() {
                return Ok(Vec::new());
            }
            let d = DeviceGaussians::upload(ctx, "project gaussians", g)?;
            let bytes = g.len() as u64 * RECORD_FLOATS * 4;
            ctx.check_binding("splat records", bytes)?;
            let mut batch = ctx.batch("splat_project_fwd");
            let out = batch.scratch("splat records", bytes)?;
            record(&mut batch, &d, cam, sh_degree, &out)?;
            let slot = batch.read(&out, 0, bytes);
            let back = batch.finish()?;
            Ok(decode_splats(back.bytes(slot), g.len()))
        }
    }
}

/// The uniform block of both projection kernels for `cam` and `n` Gaussians.
pub fn params(cam: &Camera, sh_degree: u32, n: u32) -> Params {
    let c = CameraF64::new(cam);
    let r = cam.rotation;
    let t = cam.translation;
    let row = |i: usize| Vec4f([r[i][0], r[i][1], r[i][2], t[i]]);
    Params {
        row0: row(0),
        row1: row(1),
        row2: row(2),
        centre: Vec4f([
            c.centre[0] as f32,
            c.centre[1] as f32,
            c.centre[2] as f32,
            0.0,
        ]),
        fx: cam.fx,
        fy: cam.fy,
        cx: cam.cx,
        cy: cam.cy,
        width: cam.width as f32,
        height: cam.height as f32,
        lim_x: c.lim[0] as f32,
        lim_y: c.lim[1] as f32,
        count: n,
        sh_degree,
        model: cam.model.code(),
        pad1: 0,
    }
}

/// An error unless every group of `g` holds `g.len` Gaussians.
pub fn check_device_gaussians(g: &DeviceGaussians, what: &str) -> Result<()> {
    for (k, b) in g.groups().iter().enumerate() {
        let need = g.len as u64 * GROUP_FLOATS[k] as u64 * 4;
        if b.size() < need {
            return Err(Error::InvalidArgument(format!(
                "{what}: {} buffer of {} bytes, {} Gaussians need {need}",
                GROUP_NAMES[k],
                b.size(),
                g.len
            )));
        }
    }
    Ok(())
}

/// Record the projection of every Gaussian of `g` into `batch`: `out`
/// (at least `g.len * 48` bytes) receives one [`Splat2d`] per Gaussian,
/// every record written. Nothing is read back.
pub fn record(
    batch: &mut Batch<'_>,
    g: &DeviceGaussians,
    cam: &Camera,
    sh_degree: u32,
    out: &TrackedBuffer,
) -> Result<()> {
    if sh_degree > MAX_SH_DEGREE {
        return Err(Error::InvalidArgument(format!(
            "sh_degree {sh_degree}: at most {MAX_SH_DEGREE}"
        )));
    }
    validate_camera(cam)?;
    check_device_gaussians(g, "splat_project_fwd")?;
    let bytes = g.len as u64 * RECORD_FLOATS * 4;
    if out.size() < bytes {
        return Err(Error::InvalidArgument(format!(
            "splat_project_fwd: output of {} bytes, {} records need {bytes}",
            out.size(),
            g.len
        )));
    }
    if g.len == 0 {
        return Ok(());
    }
    let ctx = batch.ctx();
    let kernel = ctx.kernel(SHADER, SOURCE, "project")?;
    let grid = fold_workgroups(
        (g.len as u64).div_ceil(WG),
        ctx.limits().max_compute_workgroups_per_dimension,
    )?;
    let mut bindings: Vec<wgpu::BindingResource<'_>> =
        g.groups().iter().map(|b| b.as_entire_binding()).collect();
    bindings.push(out.as_entire_binding());
    batch.dispatch(&kernel, &params(cam, sh_degree, g.len), &bindings, grid)
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/splat_project_fwd.toml`)
/// and the test scene both projection kernels' cases share; built only
/// with the `conformance` feature.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;
    use std::sync::Arc;

    use crate::gpu::GpuContext;
    use crate::kernels::conformance::{CaseReport, CaseSpec, SENTINEL};
    use crate::splat::math::quat_to_rotation;

    /// A splitmix64 stream per Gaussian, so a case of two million
    /// Gaussians is generated in parallel without a shared word list.
    pub struct Rng(u64);

    impl Rng {
        pub fn new(seed: u64, i: u64) -> Rng {
            Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ i.wrapping_mul(0xD1B5_4A32_D192_ED03))
        }

        pub fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }

        /// Uniform in `[lo, hi)`.
        pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
        }

        /// `±U(lo, hi)`.
        pub fn signed(&mut self, lo: f64, hi: f64) -> f64 {
            let v = self.uniform(lo, hi);
            if self.next_u64() & 1 == 0 {
                v
            } else {
                -v
            }
        }
    }

    /// The test camera: 160 x 120, f = 150, the principal point off the
    /// centre, posed away from the world axes.
    pub fn case_camera() -> Camera {
        let q = normalize_quat([0.9, 0.2, -0.3, 0.1]).unwrap().0;
        let r = quat_to_rotation(q).map(|row| row.map(|x| x as f32));
        Camera {
            width: 160,
            height: 120,
            fx: 150.0,
            fy: 140.0,
            cx: 82.0,
            cy: 57.5,
            rotation: r,
            translation: [0.3, -0.2, 1.5],
            model: CameraModel::Pinhole,
        }
    }

    /// The equirectangular test camera: 256 x 128, posed as [`case_camera`].
    pub fn case_erp_camera() -> Camera {
        let c = case_camera();
        Camera::equirect(128, c.rotation, c.translation)
    }

    /// A case's `camera` key: `pinhole` ([`case_camera`], the default) or
    /// `erp` ([`case_erp_camera`]).
    pub fn case_camera_named(name: &str) -> Result<Camera> {
        match name {
            "pinhole" => Ok(case_camera()),
            "erp" => Ok(case_erp_camera()),
            other => Err(Error::InvalidArgument(format!(
                "unknown case camera '{other}' (pinhole | erp)"
            ))),
        }
    }

    /// Kinds of Gaussian in the `extremes` data for an equirectangular
    /// camera, one in eight each.
    pub const ERP_KINDS: [&str; 8] = [
        "exactly at the zenith or nadir (in the polar cap)",
        "nearer than the near distance",
        "beyond the far distance",
        "too faint",
        "huge scales",
        "tiny scales, opacity 1",
        "quaternion norm 1e-12 or 1e12, SH coefficients up to 1e3",
        "within 2e-3..1e-2 rad of the ±180° seam (odd ones also 3-11° from a pole)",
    ];

    /// Kinds of Gaussian in the `extremes` data, one in eight each.
    pub const KINDS: [&str; 8] = [
        "behind the camera",
        "beyond the far plane",
        "outside the frustum",
        "too faint",
        "huge scales",
        "tiny scales, opacity 1",
        "quaternion norm 1e-12 or 1e12, SH coefficients up to 1e3",
        "x/z (and on odd ones y/z) past the Jacobian clamp",
    ];

    /// One Gaussian's mean, log scales, quaternion, opacity logit, SH DC
    /// and SH rest.
    type OneGaussian = ([f32; 3], [f32; 3], [f32; 4], f32, [f32; 3], [f32; SH_REST]);

    /// One Gaussian of `kind` (`None`: an ordinary visible one) for `cam`,
    /// built in the camera frame and moved to the world. Every value is
    /// far from the cull thresholds, so f32 and f64 cull the same ones.
    fn one(rng: &mut Rng, kind: Option<usize>, cam: &Camera) -> OneGaussian {
        let mut z = rng.uniform(0.5, 10.0);
        let mut u = rng.uniform(-0.45, 0.45);
        let mut v = rng.uniform(-0.35, 0.35);
        let mut log_rel = rng.uniform(-5.0, -2.0);
        let mut logit = rng.uniform(-4.0, 4.0);
        let mut qscale = rng.uniform(0.5, 2.0);
        let mut sh_dc_range = (0.0, 1.5);
        let mut sh_rest = 0.02;
        match kind {
            Some(0) => z = -rng.uniform(0.1, 5.0),
            Some(1) => z = rng.uniform(2e10, 5e10),
            Some(2) => {
                u = rng.signed(3.0, 6.0);
                v = rng.signed(0.0, 6.0);
            }
            Some(3) => logit = rng.uniform(-30.0, -7.0),
            Some(4) => {
                z = rng.uniform(2.0, 10.0);
                log_rel = rng.uniform(4.0, 7.0) - z.ln();
            }
            Some(5) => {
                log_rel = rng.uniform(-16.0, -12.0);
                logit = 30.0;
            }
            Some(6) => {
                qscale = if rng.next_u64() & 1 == 0 { 1e-12 } else { 1e12 };
                sh_dc_range = (-1e3, 1e3);
                sh_rest = 1e3;
            }
            Some(_) => {
                z = rng.uniform(1.0, 5.0);
                u = rng.signed(0.8, 0.9);
                if rng.next_u64() & 1 == 1 {
                    v = rng.signed(0.6, 0.7);
                }
                log_rel = rng.uniform(-0.5, 0.0);
                logit = rng.uniform(-2.0, 4.0);
            }
            None => {}
        }
        let tc = [u * z.abs(), v * z.abs(), z];
        let shape = Shape {
            log_rel,
            logit,
            qscale,
            sh_dc_range,
            sh_rest,
        };
        finish(rng, cam, tc, z.abs(), &shape)
    }

    /// What [`one`] and [`one_erp`] choose besides the camera-frame mean.
    struct Shape {
        log_rel: f64,
        logit: f64,
        qscale: f64,
        sh_dc_range: (f64, f64),
        sh_rest: f64,
    }

    /// One Gaussian of `kind` (`None`: an ordinary visible one) for the
    /// equirectangular `cam`: directions all around (latitudes within 78°
    /// of the equator), distances 0.5 to 10. Every value is far from the
    /// cull thresholds and the seam (f32 and f64 agree on both).
    fn one_erp(rng: &mut Rng, kind: Option<usize>, cam: &Camera) -> OneGaussian {
        use std::f64::consts::PI;
        let mut rho = rng.uniform(0.5, 10.0);
        let mut theta = rng.uniform(-PI, PI);
        let mut sin_phi = rng.uniform(-0.98, 0.98);
        let mut shape = Shape {
            log_rel: rng.uniform(-5.0, -2.0),
            logit: rng.uniform(-4.0, 4.0),
            qscale: rng.uniform(0.5, 2.0),
            sh_dc_range: (0.0, 1.5),
            sh_rest: 0.02,
        };
        let sign = |rng: &mut Rng| if rng.next_u64() & 1 == 0 { 1.0 } else { -1.0 };
        match kind {
            // f32 rounding leaves sqrt(x² + z²) about 1e-7 |p|, deep in the cap.
            Some(0) => sin_phi = sign(rng),
            Some(1) => rho = rng.uniform(1e-3, 5e-3),
            Some(2) => rho = rng.uniform(2e10, 5e10),
            Some(3) => shape.logit = rng.uniform(-30.0, -7.0),
            Some(4) => {
                rho = rng.uniform(2.0, 10.0);
                shape.log_rel = rng.uniform(4.0, 7.0) - rho.ln();
            }
            Some(5) => {
                shape.log_rel = rng.uniform(-16.0, -12.0);
                shape.logit = 30.0;
            }
            Some(6) => {
                shape.qscale = if rng.next_u64() & 1 == 0 { 1e-12 } else { 1e12 };
                shape.sh_dc_range = (-1e3, 1e3);
                shape.sh_rest = 1e3;
            }
            Some(_) => {
                // At 2..10 a finite difference step of the mean (1e-4 of
                // a coordinate) turns it by under 6e-4 rad: not across.
                rho = rng.uniform(2.0, 10.0);
                theta = sign(rng) * (PI - rng.uniform(2e-3, 1e-2));
                if rng.next_u64() & 1 == 1 {
                    // cos φ 0.05..0.2 (at 2..10): f32 keeps sqrt(x² + z²)
                    // (the Jacobian's 1/r) to a few 1e-6.
                    let c: f64 = rng.uniform(0.05, 0.2);
                    sin_phi = sign(rng) * (1.0 - c * c).sqrt();
                }
            }
            None => {}
        }
        let cos_phi = (1.0 - sin_phi * sin_phi).max(0.0).sqrt();
        let tc = [
            rho * cos_phi * theta.sin(),
            -rho * sin_phi,
            rho * cos_phi * theta.cos(),
        ];
        finish(rng, cam, tc, rho, &shape)
    }

    /// The rest of a Gaussian at camera-frame `tc` (`dist` from the camera
    /// along its depth): moved to the world, scales relative to `dist`.
    fn finish(rng: &mut Rng, cam: &Camera, tc: [f64; 3], dist: f64, s: &Shape) -> OneGaussian {
        let Shape {
            log_rel,
            logit,
            qscale,
            sh_dc_range,
            sh_rest,
        } = *s;
        // World point: Rᵀ (tc - t).
        let r = cam.rotation.map(to_f64);
        let t = to_f64(cam.translation);
        let d = [tc[0] - t[0], tc[1] - t[1], tc[2] - t[2]];
        let p = mat_vec(&transpose(&r), d).map(|x| x as f32);
        let base = log_rel + dist.ln();
        let log_scales = [0; 3].map(|_| (base + rng.uniform(-1.0, 1.0)) as f32);
        let mut q = [0.0; 4];
        for c in q.iter_mut() {
            *c = rng.uniform(-1.0, 1.0);
        }
        let qn = normalize_quat(q)
            .map(|(n, _)| n)
            .unwrap_or([1.0, 0.0, 0.0, 0.0]);
        let quat = qn.map(|c| (c * qscale) as f32);
        let dc = [0; 3].map(|_| rng.uniform(sh_dc_range.0, sh_dc_range.1) as f32);
        let rest = [0; 45].map(|_| rng.uniform(-sh_rest, sh_rest) as f32);
        (p, log_scales, quat, logit as f32, dc, rest)
    }

    /// `n` Gaussians for `cam`: `random` (all visible, inside the image,
    /// colours away from the clamp) or `extremes` (the [`KINDS`], or for an
    /// equirectangular camera the [`ERP_KINDS`], in turn).
    pub fn case_gaussians(data: &str, n: u64, seed: u64, cam: &Camera) -> Result<Gaussians> {
        let extremes = match data {
            "random" => false,
            "extremes" => true,
            other => {
                return Err(Error::InvalidArgument(format!(
                    "unknown Gaussian data '{other}' (random | extremes)"
                )))
            }
        };
        let all: Vec<_> = (0..n)
            .into_par_iter()
            .map(|i| {
                let mut rng = Rng::new(seed, i);
                let kind = extremes.then_some(i as usize % KINDS.len());
                match cam.model {
                    CameraModel::Pinhole => one(&mut rng, kind, cam),
                    CameraModel::Equirect => one_erp(&mut rng, kind, cam),
                }
            })
            .collect();
        let mut g = Gaussians {
            means: Vec::with_capacity(n as usize),
            log_scales: Vec::with_capacity(n as usize),
            quats: Vec::with_capacity(n as usize),
            opacity_logits: Vec::with_capacity(n as usize),
            sh_dc: Vec::with_capacity(n as usize),
            sh_rest: Vec::with_capacity(n as usize * SH_REST),
        };
        for (p, s, q, o, dc, rest) in all {
            g.means.push(p);
            g.log_scales.push(s);
            g.quats.push(q);
            g.opacity_logits.push(o);
            g.sh_dc.push(dc);
            g.sh_rest.extend_from_slice(&rest);
        }
        Ok(g)
    }

    /// The indices compared with the reference: all of a small case, a
    /// deterministic stride of a large one (with the first and the last).
    pub fn sample(n: u64) -> Vec<usize> {
        const ALL_UP_TO: u64 = 50_000;
        if n <= ALL_UP_TO {
            return (0..n as usize).collect();
        }
        let stride = (n / ALL_UP_TO) as usize | 1;
        let mut v: Vec<usize> = (0..n as usize).step_by(stride).collect();
        if *v.last().unwrap() != n as usize - 1 {
            v.push(n as usize - 1);
        }
        v
    }

    /// Largest relative errors of the device's records, per field.
    #[derive(Debug, Default, Clone, Copy)]
    pub struct FwdErrors {
        pub mean: f64,
        pub conic: f64,
        pub depth: f64,
        pub colour: f64,
        pub opacity: f64,
        pub extent: f64,
    }

    /// Tolerances (see the spec): each field's error relative to its scale.
    pub const FWD_TOLERANCE: FwdErrors = FwdErrors {
        mean: 1e-5,
        conic: 1e-5,
        depth: 1e-6,
        colour: 1e-5,
        opacity: 1e-6,
        extent: 1e-5,
    };

    fn norm(v: &[f64]) -> f64 {
        v.iter().map(|x| x * x).sum::<f64>().sqrt()
    }

    fn diff(a: &[f32], b: &[f32]) -> Vec<f64> {
        a.iter()
            .zip(b)
            .map(|(&x, &y)| x as f64 - y as f64)
            .collect()
    }

    fn f64s(a: &[f32]) -> Vec<f64> {
        a.iter().map(|&x| x as f64).collect()
    }

    /// Compare one device record with the reference's; `scale_colour` is
    /// the sum of the SH terms' magnitudes (the colour's f32 error scale),
    /// `scale_mean` is added to the mean's (`|mean| + 1` px): 0 for the
    /// pinhole, `W/2π` (a radian) for the equirectangular camera, whose
    /// mean is an angle with an absolute f32 error (about 1e-7 rad
    /// wherever the mean is, at the image's top left too).
    pub fn compare_record(
        got: &Splat2d,
        want: &Splat2d,
        scale_colour: f64,
        scale_mean: f64,
        errors: &mut FwdErrors,
    ) -> Option<String> {
        let culled = |s: &Splat2d| *s == Splat2d::default();
        if culled(want) || culled(got) {
            return (culled(want) != culled(got))
                .then(|| format!("gpu {got:?} vs reference {want:?} (one culled, the other not)"));
        }
        let rel = |d: Vec<f64>, scale: f64| norm(&d) / scale;
        let e = FwdErrors {
            mean: rel(
                diff(&got.mean, &want.mean),
                norm(&f64s(&want.mean)) + 1.0 + scale_mean,
            ),
            conic: rel(diff(&got.conic, &want.conic), norm(&f64s(&want.conic))),
            depth: rel(diff(&[got.depth], &[want.depth]), want.depth.abs() as f64),
            colour: rel(diff(&got.colour, &want.colour), scale_colour),
            opacity: rel(diff(&[got.opacity], &[want.opacity]), 1.0),
            extent: rel(
                diff(&got.extent, &want.extent),
                norm(&f64s(&want.extent)) + 1.0,
            ),
        };
        let pairs = [
            ("mean", e.mean, &mut errors.mean, FWD_TOLERANCE.mean),
            ("conic", e.conic, &mut errors.conic, FWD_TOLERANCE.conic),
            ("depth", e.depth, &mut errors.depth, FWD_TOLERANCE.depth),
            ("colour", e.colour, &mut errors.colour, FWD_TOLERANCE.colour),
            (
                "opacity",
                e.opacity,
                &mut errors.opacity,
                FWD_TOLERANCE.opacity,
            ),
            ("extent", e.extent, &mut errors.extent, FWD_TOLERANCE.extent),
        ];
        let mut bad = None;
        for (name, err, worst, tol) in pairs {
            *worst = worst.max(err);
            if (err.is_nan() || err > tol) && bad.is_none() {
                bad = Some(format!(
                    "{name} error {err:.3e} over {tol:.0e}: gpu {got:?} vs reference {want:?}"
                ));
            }
        }
        bad
    }

    /// Sum of |SH term| bounds of Gaussian i's colour (at least 1).
    pub fn colour_scale(g: &Gaussians, i: usize, sh_degree: u32) -> f64 {
        1.0 + (0..sh_coeffs(sh_degree))
            .map(|k| {
                sh_coefficient(g, i, k)
                    .iter()
                    .map(|c| c.abs())
                    .fold(0.0, f64::max)
            })
            .sum::<f64>()
    }

    pub(crate) fn conformance_case(ctx: &Arc<GpuContext>, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["sh_degree", "camera"])?;
        let sh_degree = case.u32_or("sh_degree", 3)?;
        let cam = case_camera_named(case.str_or("camera", "pinhole")?)?;
        let g = case_gaussians(&case.data, case.n, case.seed, &cam)?;
        let n = case.n;
        // The device path as the trainer uses it: upload, record, read.
        let d = DeviceGaussians::upload(ctx, "conformance gaussians", &g)?;
        let bytes = (n * RECORD_FLOATS * 4).max(4);
        let mut batch = ctx.batch("splat_project_fwd conformance");
        let out = batch.scratch("splat records", bytes)?;
        record(&mut batch, &d, &cam, sh_degree, &out)?;
        let slot = batch.read(&out, 0, n * RECORD_FLOATS * 4);
        let back = batch.finish()?;
        drop(d);
        let words: Vec<u32> = bytemuck::pod_collect_to_vec(back.bytes(slot));
        let mut report = CaseReport {
            elements: n,
            extreme_share: if case.data == "extremes" { 1.0 } else { 0.0 },
            ..Default::default()
        };
        if let Some(at) = words.iter().position(|&w| w == SENTINEL) {
            report.mismatch = Some(format!(
                "record {} field {} was never written (sentinel)",
                at / RECORD_FLOATS as usize,
                at % RECORD_FLOATS as usize
            ));
            return Ok(report);
        }
        let got = decode_splats(back.bytes(slot), n as usize);
        let c = CameraF64::new(&cam);
        let idx = sample(n);
        report.compared = idx.len() as u64;
        let scale_mean = match cam.model {
            CameraModel::Pinhole => 0.0,
            CameraModel::Equirect => cam.width as f64 / (2.0 * std::f64::consts::PI),
        };
        let mut errors = FwdErrors::default();
        let mut culled = 0;
        for &i in &idx {
            let want = project_one(&g, i, &c, sh_degree)
                .map(|p| p.record())
                .unwrap_or_default();
            culled += (want == Splat2d::default()) as u64;
            if let Some(m) = compare_record(
                &got[i],
                &want,
                colour_scale(&g, i, sh_degree),
                scale_mean,
                &mut errors,
            ) {
                report.mismatch = Some(format!("Gaussian {i}: {m}"));
                break;
            }
        }
        eprintln!(
            "    splat_project_fwd {}: {} compared, {culled} culled, largest relative errors {errors:?}",
            case.name, report.compared
        );
        if report.mismatch.is_none() && n > 0 && n <= 4096 {
            // The host wrapper (its own batch) agrees with this batch.
            let again = project(&Compute::Gpu(ctx.clone()), &g, &cam, sh_degree)?;
            if again != got {
                report.mismatch = Some("project() differs from record() in a batch".into());
            }
        }
        Ok(report)
    }
}
