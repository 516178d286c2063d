//! The data every 3DGS kernel and its CPU reference agree on: the camera,
//! the trainable Gaussians, the per-Gaussian 2D splats the projection
//! writes, and the gradients that flow back through them.
//!
//! Layouts are chosen for the device: every per-Gaussian array is a flat
//! `f32` buffer of its own (one buffer per parameter group, so each group
//! has its own Adam learning rate and its own binding, and no group's
//! binding grows past the others: the 45-float SH rest is the largest).
//! The 2D splat is one 12-float record (48 bytes) because the rasterizer
//! loads whole records into workgroup memory a batch at a time.
//!
//! Conventions (as COLMAP, the original 3DGS and gsplat): the camera looks
//! down +z of its frame, x right, y down; `cam_from_world` maps world points
//! into it; pixel `(i, j)` covers `[i, i+1) x [j, j+1)` and its centre is
//! `(i + 0.5, j + 0.5)`, so a point projects to `(fx x/z + cx, fy y/z + cy)`
//! in the same coordinates. Quaternions are `w x y z`, not necessarily
//! normalised (the projection normalises). An equirectangular camera
//! ([`CameraModel::Equirect`]) uses the same pixel coordinates with the
//! panorama mapping of CONVENTIONS.md ("ERP pixel ↔ ray") in place of the
//! pinhole's. Images are interleaved RGB `f32`
//! in `[0, 1]`, row-major, `3 * (y * width + x) + c`.

use bytemuck::{Pod, Zeroable};

/// Side of a rasterization tile in pixels (16 x 16 = 256 invocations).
pub const TILE: u32 = 16;
/// Highest SH degree a model carries (16 coefficients per channel).
pub const MAX_SH_DEGREE: u32 = 3;
/// Near plane (camera z, world units): closer Gaussians are culled.
pub const NEAR: f32 = 0.01;
/// Far plane: farther Gaussians are culled.
pub const FAR: f32 = 1e10;
/// Added to the 2D covariance's diagonal (px²): the original's low-pass
/// filter, which keeps every splat at least about a pixel wide.
pub const COV2D_BLUR: f32 = 0.3;
/// A Gaussian whose alpha at a pixel is below this does not touch it.
pub const MIN_ALPHA: f32 = 1.0 / 255.0;
/// Alpha is clamped here so transmittance never reaches zero in one step
/// (and the backward pass can divide by `1 - alpha`).
pub const MAX_ALPHA: f32 = 0.99;
/// Compositing stops once transmittance would fall below this.
pub const MIN_TRANSMITTANCE: f32 = 1e-4;

/// SH coefficients per channel at `degree` ((d + 1)²).
pub const fn sh_coeffs(degree: u32) -> usize {
    ((degree + 1) * (degree + 1)) as usize
}

/// How a camera maps its frame to pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CameraModel {
    /// COLMAP `PINHOLE`: `(fx x/z + cx, fy y/z + cy)`.
    #[default]
    Pinhole,
    /// A full 360° x 180° equirectangular panorama (CONVENTIONS.md): the
    /// longitude `atan2(x, z)` across, the latitude down from the top row.
    /// The sphere has `width / 2` rows; `height` is at most that, fewer when
    /// the image is cropped above the nadir (the vehicle or mount a
    /// roof-mounted rig sees below it: [`Camera::equirect_cropped`]).
    /// `fx`, `fy`, `cx`, `cy` are unused.
    ///
    /// The image is periodic across: column `W` is column 0 (the ±180°
    /// seam). The projection keeps a splat's mean in `[0, W)`; binning and
    /// rasterization measure every pixel from the periodic image of the mean
    /// nearest to it (`dx` wrapped into `[-W/2, W/2)`, [`Camera::wrap`]), so
    /// a splat straddling the seam is drawn on both sides and its gradient
    /// flows from both. A splat's tile columns are `mean ± extent` taken
    /// modulo `W` (up to two runs, or every column once `2 extent >= W`).
    /// Near the poles nothing special is needed: the projection's extent
    /// comes from the exact Jacobian, whose longitude row grows as
    /// `1 / cos(latitude)`, so polar splats are wide and cover the columns
    /// (all of them, close enough to a pole) they reach.
    Equirect,
}

impl CameraModel {
    /// The model's number in the projection kernels' uniform (`Params.model`).
    pub fn code(self) -> u32 {
        match self {
            CameraModel::Pinhole => 0,
            CameraModel::Equirect => 1,
        }
    }
}

/// A camera (PINHOLE, COLMAP model 1, or equirectangular) with its pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// Row-major rotation of `cam_from_world`.
    pub rotation: [[f32; 3]; 3],
    /// Translation of `cam_from_world`.
    pub translation: [f32; 3],
    pub model: CameraModel,
}

impl Camera {
    /// An equirectangular camera of `height` rows (and `2 * height`
    /// columns) at pose `cam_from_world` = (rotation, translation).
    pub fn equirect(height: u32, rotation: [[f32; 3]; 3], translation: [f32; 3]) -> Camera {
        Camera {
            width: height.saturating_mul(2),
            height,
            fx: 0.0,
            fy: 0.0,
            cx: 0.0,
            cy: 0.0,
            rotation,
            translation,
            model: CameraModel::Equirect,
        }
    }

    /// An equirectangular camera of `width` columns (even) that keeps the
    /// first `rows` of the sphere's `width / 2`: a panorama cropped above
    /// the nadir. The cropped rows are neither rendered nor trained on, so
    /// a vehicle or mount there costs nothing and teaches nothing.
    pub fn equirect_cropped(
        width: u32,
        rows: u32,
        rotation: [[f32; 3]; 3],
        translation: [f32; 3],
    ) -> Camera {
        Camera {
            width,
            height: rows,
            ..Camera::equirect(width / 2, rotation, translation)
        }
    }

    /// The camera centre in the world (`-Rᵀ t`), where SH view directions start.
    pub fn centre(&self) -> [f32; 3] {
        let (r, t) = (&self.rotation, &self.translation);
        let mut c = [0.0f32; 3];
        for (j, cj) in c.iter_mut().enumerate() {
            *cj = -(r[0][j] * t[0] + r[1][j] * t[1] + r[2][j] * t[2]);
        }
        c
    }

    /// A world point in the camera frame.
    pub fn to_camera(&self, p: [f32; 3]) -> [f32; 3] {
        let (r, t) = (&self.rotation, &self.translation);
        let mut q = [0.0f32; 3];
        for (i, qi) in q.iter_mut().enumerate() {
            *qi = r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + t[i];
        }
        q
    }

    /// The period of the image across, in pixels: `width` for the
    /// equirectangular camera (the ±180° seam joins its columns `W - 1` and
    /// 0), 0 for the pinhole (no wrap). The binning and rasterization
    /// kernels take it in their uniforms as `wrap`.
    pub fn wrap(&self) -> u32 {
        match self.model {
            CameraModel::Pinhole => 0,
            CameraModel::Equirect => self.width,
        }
    }

    pub fn tiles_x(&self) -> u32 {
        self.width.div_ceil(TILE)
    }

    pub fn tiles_y(&self) -> u32 {
        self.height.div_ceil(TILE)
    }

    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// `cam_from_world` as a [`Camera`] stores it: the row-major f32 rotation
/// and the translation.
pub fn pose_f32(cam_from_world: &crate::geometry::pose::Se3) -> ([[f32; 3]; 3], [f32; 3]) {
    let r = glam::DMat3::from_quat(cam_from_world.rotation);
    let row = |i: usize| [r.col(0)[i] as f32, r.col(1)[i] as f32, r.col(2)[i] as f32];
    let t = cam_from_world.translation;
    (
        [row(0), row(1), row(2)],
        [t.x as f32, t.y as f32, t.z as f32],
    )
}

/// The trainable parameters of `len()` Gaussians, one array per group, in
/// the activations' input space (as the original trains them): log scales,
/// opacity logits, unnormalised quaternions.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Gaussians {
    pub means: Vec<[f32; 3]>,
    pub log_scales: Vec<[f32; 3]>,
    /// `w x y z`.
    pub quats: Vec<[f32; 4]>,
    pub opacity_logits: Vec<f32>,
    /// DC SH coefficient per channel.
    pub sh_dc: Vec<[f32; 3]>,
    /// Coefficients 1..16 of every channel, coefficient-major:
    /// `sh_rest[g * 45 + 3 * (k - 1) + c]` is coefficient `k` of channel
    /// `c`. Always sized for degree 3; the active degree decides how many
    /// are read (the rest are neither read nor given gradients).
    pub sh_rest: Vec<f32>,
}

/// Floats of `sh_rest` per Gaussian.
pub const SH_REST: usize = 3 * (sh_coeffs(MAX_SH_DEGREE) - 1);

impl Gaussians {
    pub fn len(&self) -> usize {
        self.means.len()
    }

    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// Zeros, shaped like `self` (the gradient and Adam-moment layout).
    pub fn zeros_like(&self) -> Gaussians {
        let n = self.len();
        Gaussians {
            means: vec![[0.0; 3]; n],
            log_scales: vec![[0.0; 3]; n],
            quats: vec![[0.0; 4]; n],
            opacity_logits: vec![0.0; n],
            sh_dc: vec![[0.0; 3]; n],
            sh_rest: vec![0.0; n * SH_REST],
        }
    }
}

/// One Gaussian as the rasterizer sees it, written by the projection.
/// `extent == [0, 0]` marks a culled Gaussian (behind the near plane, past
/// the far plane, outside the frustum, degenerate, or too faint to reach
/// `MIN_ALPHA` anywhere); every other field of a culled record is zero.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Pod, Zeroable)]
pub struct Splat2d {
    /// Projected mean, pixels.
    pub mean: [f32; 2],
    /// Inverse 2D covariance `[[a, b], [b, c]]` as `[a, b, c]` (px⁻²).
    pub conic: [f32; 3],
    /// Camera-frame z (sort key within a tile).
    pub depth: f32,
    /// View-dependent colour from the SH, `max(sh + 0.5, 0)` per channel.
    pub colour: [f32; 3],
    /// `sigmoid(opacity_logit)`.
    pub opacity: f32,
    /// Half-width and half-height (px) of the box around `mean` outside
    /// which alpha is below `MIN_ALPHA`: the tiles to test lie in it.
    pub extent: [f32; 2],
}

/// The loss gradient with respect to one [`Splat2d`]'s rasterizer inputs
/// (10 f32, 40 bytes: the layout of `shaders/splat_raster_bwd.wgsl`'s slots).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Pod, Zeroable)]
pub struct Splat2dGrad {
    pub mean: [f32; 2],
    pub conic: [f32; 3],
    pub colour: [f32; 3],
    pub opacity: f32,
    /// With respect to the splat's depth, through the expected-depth
    /// render (zero when no depth loss is given).
    pub depth: f32,
}

/// What the forward rasterizer leaves per pixel for the backward pass.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RasterOutput {
    /// Interleaved RGB, background composited.
    pub image: Vec<f32>,
    /// Transmittance left after the last contributor.
    pub final_transmittance: Vec<f32>,
    /// The depth composited like a colour over a zero background,
    /// `Σ_i d_i α_i T_i` (the expected depth is this over `1 - T`).
    pub depth: Vec<f32>,
    /// One past the position (within the pixel's tile range) of the last
    /// Gaussian composited; the backward pass starts there.
    pub last_contributor: Vec<u32>,
}
