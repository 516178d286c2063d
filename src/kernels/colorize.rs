//! Colorize map points from ERP frames with occlusion: host wrapper
//! (`shaders/colorize.wgsl`) and CPU reference, side by side.
//!
//! Per frame: splat every point's range into a reduced-resolution ERP depth
//! buffer (minimum over a footprint disc, kept in five planes: the point's
//! own pixel, and each quadrant of the disc around it), then give each point
//! the frame's bilinear colour unless a nearer depth lies in its own pixel or
//! in two opposite quadrants around it, if this frame sees it from closer
//! than every frame before. Points no frame sees keep `range = +inf` and are
//! flagged unseen.
//!
//! The quadrants are the fix for surfaces seen at grazing incidence: the
//! nearer part of the ground ahead lies on one side of each ground point in
//! the image, and one plane of "nearest depth over the disc" let it hide
//! the ground behind it (on the demo log, half the dense map within 30 m of
//! a frame stayed unseen). A point behind a wall has nearer points on every
//! side, so walls still occlude, through the gaps between their points too.

use super::wgsl::colorize::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::geometry::pose::Se3;
use crate::gpu::{fold_workgroups, Compute, GpuContext, Vec4f};
use crate::io::image::PackedImage;
use crate::kernels::erp_cubemap::{sample, unpack_f, Filter};

pub const SHADER: &str = super::wgsl::colorize::NAME;
const WG: u64 = 64;
const MAX_SPLAT: i32 = 4;
/// Depth planes: the point's own pixel, then the four quadrants.
const PLANES: usize = 5;
pub const UNSEEN_FRAME: u32 = u32::MAX;
/// The occlusion test, in words, for the records of the stages that use it.
pub const OCCLUSION: &str = "nearer depth in the own pixel or in two opposite footprint quadrants";

#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize)]
pub struct ColorizeOptions {
    /// Depth buffer = image size / this (coarser buffers have fewer holes).
    pub depth_downscale: u32,
    /// World size of a map point when splatting its depth, metres.
    pub splat_m: f32,
    /// A point is visible within max(tol_abs, tol_rel * depth) behind the depth.
    pub tol_abs: f32,
    pub tol_rel: f32,
    pub min_range: f32,
    /// Rays more than this many degrees below the horizon are masked
    /// (camera mount / nadir); None masks nothing.
    pub mask_below_deg: Option<f32>,
}

impl Default for ColorizeOptions {
    fn default() -> Self {
        ColorizeOptions {
            depth_downscale: 4,
            splat_m: 0.3,
            tol_abs: 0.3,
            tol_rel: 0.03,
            min_range: 1.0,
            mask_below_deg: None,
        }
    }
}

/// One frame: its image and `T_cam_world` (world -> panorama frame).
pub struct View {
    pub image: PackedImage,
    pub cam_from_world: Se3,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Colours {
    /// Packed RGBA per point (0 when unseen).
    pub colour: Vec<u32>,
    /// Range from the chosen frame's camera; +inf when unseen.
    pub range: Vec<f32>,
    /// Index of the chosen view; UNSEEN_FRAME when unseen.
    pub frame: Vec<u32>,
}

impl Colours {
    pub(crate) fn unseen(n: usize) -> Colours {
        Colours {
            colour: vec![0; n],
            range: vec![f32::INFINITY; n],
            frame: vec![UNSEEN_FRAME; n],
        }
    }

    pub fn seen(&self) -> usize {
        self.frame.iter().filter(|&&f| f != UNSEEN_FRAME).count()
    }
}

fn check(view: &View, opts: &ColorizeOptions) -> Result<(u32, u32)> {
    let (w, h) = (view.image.width, view.image.height);
    if w == 0 || w != 2 * h {
        return Err(Error::InvalidArgument(format!(
            "frames must be 2:1 panoramas, got {w}x{h}"
        )));
    }
    if opts.depth_downscale == 0 || w / opts.depth_downscale < 4 {
        return Err(Error::InvalidArgument(format!(
            "depth downscale {} is too coarse for {w} px",
            opts.depth_downscale
        )));
    }
    Ok((w / opts.depth_downscale, (h / opts.depth_downscale).max(1)))
}

fn mask_below(opts: &ColorizeOptions) -> f32 {
    match opts.mask_below_deg {
        Some(d) => -(90.0 - d).to_radians(),
        None => -10.0, // below any latitude
    }
}

// ---- CPU reference: the shader's steps in f32 ----

fn rows(t: &Se3) -> [[f32; 4]; 3] {
    let r = glam::DMat3::from_quat(t.rotation).transpose(); // columns = rows of R
    let tr = t.translation;
    [
        [
            r.x_axis.x as f32,
            r.x_axis.y as f32,
            r.x_axis.z as f32,
            tr.x as f32,
        ],
        [
            r.y_axis.x as f32,
            r.y_axis.y as f32,
            r.y_axis.z as f32,
            tr.y as f32,
        ],
        [
            r.z_axis.x as f32,
            r.z_axis.y as f32,
            r.z_axis.z as f32,
            tr.z as f32,
        ],
    ]
}

fn to_cam(m: &[[f32; 4]; 3], p: [f32; 3]) -> [f32; 3] {
    std::array::from_fn(|k| m[k][0] * p[0] + m[k][1] * p[1] + m[k][2] * p[2] + m[k][3])
}

fn lon_lat(c: [f32; 3]) -> (f32, f32) {
    let lon = if c[0] != 0.0 || c[2] != 0.0 {
        c[0].atan2(c[2])
    } else {
        0.0
    };
    (lon, (-c[1]).atan2((c[0] * c[0] + c[2] * c[2]).sqrt()))
}

fn pixel(ll: (f32, f32), w: u32, h: u32) -> (f32, f32) {
    let pi = std::f32::consts::PI;
    (
        (ll.0 / (2.0 * pi) + 0.5) * w as f32 - 0.5,
        (0.5 - ll.1 / pi) * h as f32 - 0.5,
    )
}

fn depth_index(x: i64, y: i64, w: u32, h: u32) -> usize {
    (y.clamp(0, h as i64 - 1) * w as i64 + x.rem_euclid(w as i64)) as usize
}

/// The plane a footprint pixel at offset (dx, dy) from its point writes
/// (the shader's `plane_of`): 0 for the point's own pixel, else its quadrant,
/// half-open so that every other offset has exactly one; 1 and 3, 2 and 4
/// are opposite.
fn plane_of(dx: i32, dy: i32) -> usize {
    if dx == 0 && dy == 0 {
        0
    } else if dx > 0 && dy >= 0 {
        1
    } else if dx <= 0 && dy > 0 {
        2
    } else if dx < 0 && dy <= 0 {
        3
    } else {
        4
    }
}

fn length(c: [f32; 3]) -> f32 {
    (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt()
}

/// One frame's constants, and the shader's two per-point steps on them,
/// shared by the reference and the parallel CPU path (`colorize_cpu`), so
/// the two compute the same f32 values in the same order.
pub(crate) struct Frame<'a> {
    m: [[f32; 4]; 3],
    image: &'a PackedImage,
    dw: u32,
    dh: u32,
    px_angle: f32,
    mask: f32,
}

impl<'a> Frame<'a> {
    pub(crate) fn new(view: &'a View, opts: &ColorizeOptions) -> Result<Frame<'a>> {
        let (dw, dh) = check(view, opts)?;
        Ok(Frame {
            m: rows(&view.cam_from_world),
            image: &view.image,
            dw,
            dh,
            px_angle: 2.0 * std::f32::consts::PI / dw as f32,
            mask: mask_below(opts),
        })
    }

    /// Words in the depth buffer: PLANES planes of the depth pixels.
    pub(crate) fn depth_words(&self) -> usize {
        PLANES * (self.dw * self.dh) as usize
    }

    /// The shader's splat_depth for one point: `write(k, bits)` lowers word
    /// k of the depth buffer to the range's bits.
    pub(crate) fn splat(
        &self,
        p: [f32; 3],
        opts: &ColorizeOptions,
        mut write: impl FnMut(usize, u32),
    ) {
        let (dw, dh) = (self.dw, self.dh);
        let plane = (dw * dh) as usize;
        let c = to_cam(&self.m, p);
        let r = length(c);
        if r < opts.min_range {
            return;
        }
        let (x, y) = pixel(lon_lat(c), dw, dh);
        let (cx, cy) = ((x + 0.5).floor() as i64, (y + 0.5).floor() as i64);
        let radius =
            (((opts.splat_m / r).atan() / self.px_angle + 0.5).floor() as i32).min(MAX_SPLAT);
        for dy in -radius..=radius {
            for dx in -radius..=radius {
                if dx * dx + dy * dy <= radius * radius {
                    let k = plane_of(dx, dy) * plane
                        + depth_index(cx + dx as i64, cy + dy as i64, dw, dh);
                    write(k, r.to_bits());
                }
            }
        }
    }

    /// The shader's sample_colour for one point: its colour and range in
    /// this frame when the frame sees it from closer than `best_range`.
    pub(crate) fn shade(
        &self,
        p: [f32; 3],
        depth: &[u32],
        best_range: f32,
        opts: &ColorizeOptions,
    ) -> Option<(u32, f32)> {
        let (dw, dh) = (self.dw, self.dh);
        let plane = (dw * dh) as usize;
        let c = to_cam(&self.m, p);
        let r = length(c);
        if r < opts.min_range {
            return None;
        }
        let ll = lon_lat(c);
        if ll.1 < self.mask {
            return None;
        }
        let (x, y) = pixel(ll, dw, dh);
        let k = depth_index((x + 0.5).floor() as i64, (y + 0.5).floor() as i64, dw, dh);
        let z = |q: usize| f32::from_bits(depth[q * plane + k]);
        // Beyond tolerance behind z (never behind an empty pixel: f32::MAX
        // plus the tolerance is infinite, as in the shader).
        let behind = |z: f32| r > z + opts.tol_abs.max(opts.tol_rel * z);
        if behind(z(0)) || behind(z(1).max(z(3))) || behind(z(2).max(z(4))) {
            return None; // occluded
        }
        if r >= best_range {
            return None; // an earlier frame saw it from closer
        }
        let (w, h) = (self.image.width, self.image.height);
        let texel = |x: i64, y: i64| {
            unpack_f(
                self.image.pixels
                    [(y.clamp(0, h as i64 - 1) * w as i64 + x.rem_euclid(w as i64)) as usize],
            )
        };
        let (u, v) = pixel(ll, w, h);
        Some((sample(texel, u, v, Filter::Bilinear), r))
    }
}

/// CPU reference. Views are consumed one at a time, so a long log never
/// holds more than one frame in memory.
pub fn colorize_reference(
    points: &[[f32; 3]],
    views: impl IntoIterator<Item = Result<View>>,
    opts: &ColorizeOptions,
) -> Result<Colours> {
    let mut out = Colours::unseen(points.len());
    for (f, view) in views.into_iter().enumerate() {
        let view = view?;
        let frame = Frame::new(&view, opts)?;
        let mut depth = vec![f32::MAX.to_bits(); frame.depth_words()];
        for &p in points {
            frame.splat(p, opts, |k, bits| depth[k] = depth[k].min(bits));
        }
        for (i, &p) in points.iter().enumerate() {
            if let Some((colour, r)) = frame.shade(p, &depth, out.range[i], opts) {
                out.colour[i] = colour;
                out.range[i] = r;
                out.frame[i] = f as u32;
            }
        }
    }
    Ok(out)
}

pub fn colorize(
    compute: &Compute,
    points: &[[f32; 3]],
    views: impl IntoIterator<Item = Result<View>>,
    opts: &ColorizeOptions,
) -> Result<Colours> {
    match compute {
        Compute::Cpu => super::colorize_cpu::colorize_cpu(points, views, opts),
        Compute::Gpu(ctx) => colorize_gpu(ctx, points, views, opts),
    }
}

pub fn colorize_gpu(
    ctx: &GpuContext,
    points: &[[f32; 3]],
    views: impl IntoIterator<Item = Result<View>>,
    opts: &ColorizeOptions,
) -> Result<Colours> {
    let n = points.len() as u64;
    if n == 0 {
        for v in views {
            v?;
        }
        return Ok(Colours::unseen(0));
    }
    ctx.check_binding(&format!("{n} map points"), n * 16)?;
    ctx.check_binding(&format!("colours of {n} points"), n * 12)?;
    let splat = ctx.kernel(SHADER, SOURCE, "splat_depth")?;
    let shade = ctx.kernel(SHADER, SOURCE, "sample_colour")?;
    let packed: Vec<f32> = points
        .iter()
        .flat_map(|p| [p[0], p[1], p[2], 0.0])
        .collect();
    let pts = ctx.storage_buffer("colorize points", n * 16)?;
    ctx.write_bytes(&pts, 0, bytemuck::cast_slice(&packed));
    let init: Vec<u32> = (0..n)
        .flat_map(|_| [0, f32::INFINITY.to_bits(), UNSEEN_FRAME])
        .collect();
    let best = ctx.upload_words("colorize best", &init)?;
    let grid = fold_workgroups(
        n.div_ceil(WG),
        ctx.limits().max_compute_workgroups_per_dimension,
    )?;
    for (f, view) in views.into_iter().enumerate() {
        let view = view?;
        let (dw, dh) = check(&view, opts)?;
        let (w, h) = (view.image.width, view.image.height);
        ctx.check_binding("one frame", w as u64 * h as u64 * 4)?;
        // Cleared on the device: zero is an empty pixel (see the shader).
        let depth_bytes = PLANES as u64 * dw as u64 * dh as u64 * 4;
        ctx.check_binding("one frame's depth planes", depth_bytes)?;
        let depth = ctx.storage_buffer("colorize depth", depth_bytes)?;
        let image = ctx.upload_words("colorize frame", &view.image.pixels)?;
        let m = rows(&view.cam_from_world);
        let params = Params {
            n: n as u32,
            image_width: w,
            image_height: h,
            depth_width: dw,
            depth_height: dh,
            frame: f as u32,
            _pad0: 0,
            _pad1: 0,
            row0: Vec4f(m[0]),
            row1: Vec4f(m[1]),
            row2: Vec4f(m[2]),
            splat_m: opts.splat_m,
            tol_abs: opts.tol_abs,
            tol_rel: opts.tol_rel,
            min_range: opts.min_range,
            mask_below: mask_below(opts),
            _pad2: 0.0,
            _pad3: 0.0,
            _pad4: 0.0,
        };
        // One submission per frame and no wait: the frame's buffers go back
        // to the pool and the next frame's writes queue behind this work.
        let mut batch = ctx.batch("colorize frame");
        batch.clear(&depth, depth_bytes);
        batch.dispatch(
            &splat,
            &params,
            &[pts.as_entire_binding(), depth.as_entire_binding()],
            grid,
        )?;
        batch.dispatch(
            &shade,
            &params,
            &[
                pts.as_entire_binding(),
                depth.as_entire_binding(),
                image.as_entire_binding(),
                best.as_entire_binding(),
            ],
            grid,
        )?;
        batch.submit()?;
    }
    let words = ctx.read_all_words(&best)?;
    let mut out = Colours::unseen(n as usize);
    for i in 0..n as usize {
        out.colour[i] = words[3 * i];
        out.range[i] = f32::from_bits(words[3 * i + 1]);
        out.frame[i] = words[3 * i + 2];
    }
    Ok(out)
}

// ---------- conformance ----------

/// This kernel's conformance cases (`kernels-spec/colorize.toml`), built only
/// with the `conformance` feature, which the tests and benches turn on: the
/// release binary carries no test harness.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::kernels::conformance::{case_image, random_words, share_of, CaseReport, CaseSpec};
    use glam::{DQuat, DVec3};

    /// The `facade` case's wall: the plane x = FACADE_X, |y| <= 4, 0 <= z <= 4.
    const FACADE_X: f32 = 6.0;

    /// Points for a case: random in a box around the cameras, `extremes`
    /// (at a camera centre, straight up and down, on the ±180° seam, far
    /// away), or `facade`: a sparse wall in front of the cameras (random
    /// points about 11 cm apart, a depth pixel there being 15 cm at 1024 px,
    /// so a hidden point often lands in a pixel the wall leaves empty),
    /// points behind it, and the ground under the cameras out to the wall,
    /// seen at grazing incidence.
    fn case_points(data: &str, n: u64, seed: u64) -> Vec<[f32; 3]> {
        let w = random_words(3 * n, seed);
        let u = |i: u64, a: u64| (w[(3 * i + a) as usize] >> 8) as f32 / (1u32 << 24) as f32;
        (0..n)
            .map(|i| match (data, i % 6) {
                ("extremes" | "max", 0) => [0.0, 0.0, 1.5],
                ("extremes" | "max", 1) => [0.0, 0.0, 1.5 + 3.0 + u(i, 0)],
                ("extremes" | "max", 2) => [0.0, 0.0, 1.5 - 1.2 - u(i, 0)],
                ("extremes" | "max", 3) => [-5.0 - 10.0 * u(i, 0), 0.0, 1.5 + u(i, 1)],
                ("extremes" | "max", 4) => [
                    1.0e4 * (u(i, 0) - 0.5),
                    1.0e4 * (u(i, 1) - 0.5),
                    10.0 * u(i, 2),
                ],
                ("facade", 0 | 1) => [FACADE_X, 8.0 * u(i, 0) - 4.0, 4.0 * u(i, 1)],
                ("facade", 2) => [
                    FACADE_X + 1.0 + 5.0 * u(i, 0),
                    4.0 * u(i, 1) - 2.0,
                    0.5 + 2.5 * u(i, 2),
                ],
                ("facade", _) => [
                    (FACADE_X - 0.5) * u(i, 0) - 10.0 * (1.0 - u(i, 0)),
                    20.0 * u(i, 1) - 10.0,
                    0.0,
                ],
                _ => [
                    40.0 * u(i, 0) - 20.0,
                    40.0 * u(i, 1) - 20.0,
                    13.0 * u(i, 2) - 3.0,
                ],
            })
            .collect()
    }

    pub(crate) fn conformance_case(ctx: &GpuContext, case: &CaseSpec) -> Result<CaseReport> {
        case.allow(&["erp_width", "views", "mask_below_deg"])?;
        let width = case.u32_or("erp_width", 64)?;
        let n_views = case.u32_or("views", 2)?;
        let mut opts = ColorizeOptions::default();
        if case.extra.contains_key("mask_below_deg") {
            opts.mask_below_deg = Some(case.f64_or("mask_below_deg", 30.0)? as f32);
        }
        let points = case_points(&case.data, case.n, case.seed);
        let images: Vec<PackedImage> = (0..n_views)
            .map(|k| {
                case_image(
                    width,
                    width / 2,
                    match case.data.as_str() {
                        "random" | "facade" => "smooth",
                        other => other,
                    },
                    case.seed + k as u64,
                )
            })
            .collect::<Result<_>>()?;
        // Panorama axes from world (x east, y north, z up) at yaw k * 0.4 rad.
        let axes = glam::DMat3::from_cols(
            DVec3::new(0.0, 0.0, 1.0),
            DVec3::new(-1.0, 0.0, 0.0),
            DVec3::new(0.0, -1.0, 0.0),
        );
        let views = |images: &[PackedImage]| -> Vec<Result<View>> {
            images
                .iter()
                .enumerate()
                .map(|(k, image)| {
                    let world_from_lidar = Se3::new(
                        DQuat::from_rotation_z(0.4 * k as f64),
                        DVec3::new(0.7 * k as f64, 0.0, 1.5),
                    );
                    let lidar_from_cam = Se3::from_mat3(axes, DVec3::ZERO).inverse();
                    Ok(View {
                        image: image.clone(),
                        cam_from_world: (world_from_lidar * lidar_from_cam).inverse(),
                    })
                })
                .collect()
        };
        let got = colorize_gpu(ctx, &points, views(&images), &opts)?;
        let want = colorize_reference(&points, views(&images), &opts)?;
        if case.n >= 1000 && want.seen() == 0 {
            return Err(Error::InvalidArgument(format!(
                "case '{}' sees no point: it would compare nothing",
                case.name
            )));
        }
        // `occlusion`: the reference hid every point behind the wall and
        // saw most of the ground in front of it (each class identified by
        // where case_points put it).
        let behind_wall = |p: &[f32; 3]| p[0] > FACADE_X + 0.5;
        let ground = |p: &[f32; 3]| p[2] == 0.0 && p[0] < FACADE_X;
        let share_seen = |class: &dyn Fn(&[f32; 3]) -> bool| {
            let idx: Vec<usize> = (0..points.len()).filter(|&i| class(&points[i])).collect();
            let seen = idx
                .iter()
                .filter(|&&i| want.frame[i] != UNSEEN_FRAME)
                .count();
            (idx.len(), seen as f64 / idx.len().max(1) as f64)
        };
        let (hidden, hidden_seen) = share_seen(&behind_wall);
        let (grounds, ground_seen) = share_seen(&ground);
        let mut verified = Vec::new();
        if case.data == "facade"
            && hidden > 0
            && hidden_seen == 0.0
            && grounds > 0
            && ground_seen > 0.8
        {
            verified.push("occlusion");
        }
        let mut report = CaseReport {
            elements: case.n,
            compared: 0,
            // Extremes: on the vertical through the first camera (its centre,
            // zenith and nadir), on its ±180° seam (y = 0 behind it), or 1 km
            // or more away.
            extreme_share: share_of(&points, |p| {
                // (x = y = 0) or (y = 0, x < 0): y = 0 and x <= 0.
                (p[1] == 0.0 && p[0] <= 0.0) || p.iter().any(|c| c.abs() >= 1e3)
            }),
            verified,
            ..Default::default()
        };
        // f32 trig may move a point across a depth-pixel edge: allow 0.5% of
        // points to differ in visibility or chosen frame; the rest must agree.
        let mut differ = 0usize;
        for i in 0..points.len() {
            if got.frame[i] != want.frame[i] {
                differ += 1;
                continue;
            }
            report.compared += 1;
            if got.frame[i] == UNSEEN_FRAME {
                continue;
            }
            let (a, b) = (got.colour[i].to_le_bytes(), want.colour[i].to_le_bytes());
            let d = (0..4)
                .map(|c| (a[c] as i32 - b[c] as i32).unsigned_abs())
                .max()
                .unwrap_or(0);
            if d > 1 || (got.range[i] - want.range[i]).abs() > 1e-4 * (1.0 + want.range[i]) {
                report.mismatch = Some(format!(
                    "point {i}: gpu colour {a:?} range {} vs reference {b:?} range {}",
                    got.range[i], want.range[i]
                ));
                break;
            }
        }
        if report.mismatch.is_none() && differ as f64 > 0.005 * points.len() as f64 + 1.0 {
            report.mismatch = Some(format!(
                "{differ} of {} points differ in visibility or frame",
                points.len()
            ));
        }
        Ok(report)
    }
}
