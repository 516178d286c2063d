//! ERP -> cubemap: host wrapper (`shaders/erp_cubemap.wgsl`) and the CPU
//! reference, which repeats the shader's f32 arithmetic step by step.
//!
//! Output: six square faces in the order F R B L U D, each a 90° PINHOLE
//! camera described by [`crate::geometry::cubemap::FaceCamera`].
//!
//! CPU: [`erp_to_cubemap`] on `Compute::Cpu` gathers through a precomputed
//! [`CubemapMap`] (bit for bit the reference); [`erp_to_face_reference`]
//! stays the plain reference that the conformance cases compare against.

use super::wgsl::erp_cubemap::{Params, SOURCE};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::geometry::cubemap::{Face, FaceIntrinsics};
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, TrackedBuffer, Vec4f, STAGING_MAX};
use crate::io::image::PackedImage;

pub const SHADER: &str = super::wgsl::erp_cubemap::NAME;
const WG: u64 = 256;

/// How a source pixel is read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Filter {
    #[default]
    Bilinear,
    Nearest,
}

impl Filter {
    fn code(self) -> u32 {
        match self {
            Filter::Bilinear => 0,
            Filter::Nearest => 1,
        }
    }
}

/// The largest face the CPU path accepts (6 faces of 16384² RGBA = 6 GiB).
pub const MAX_CPU_FACE_SIZE: u32 = 16384;

/// Default face size: a quarter of the ERP width, so the face's centre pixel
/// subtends about the ERP's pixel angle (2/N vs 2π/W rad).
pub fn default_face_size(erp_width: u32) -> u32 {
    (erp_width / 4).max(1)
}

/// Checks shared by both paths: a 2:1 panorama and a usable face size.
pub fn validate_shape(erp_width: u32, erp_height: u32, face_size: u32) -> Result<()> {
    if erp_width == 0 || erp_height == 0 || erp_width != 2 * erp_height {
        return Err(Error::InvalidArgument(format!(
            "an equirectangular image must be exactly 2:1 (width = 2 x height), got {erp_width}x{erp_height}"
        )));
    }
    if face_size == 0 {
        return Err(Error::InvalidArgument(
            "face size must be at least 1".into(),
        ));
    }
    if face_size > MAX_CPU_FACE_SIZE {
        return Err(Error::OverLimit {
            what: format!("a cube face of {face_size}x{face_size}"),
            requested: face_size as u64,
            limit: MAX_CPU_FACE_SIZE as u64,
            limit_name: "omnisplat's face size limit",
        });
    }
    Ok(())
}

/// Check a face size against a device's limits before any work starts.
pub fn validate_for_device(
    ctx: &GpuContext,
    erp_width: u32,
    erp_height: u32,
    face_size: u32,
) -> Result<()> {
    validate_shape(erp_width, erp_height, face_size)?;
    let max_tex = ctx.limits().max_texture_dimension_2d;
    if face_size > max_tex {
        return Err(Error::OverLimit {
            what: format!("a cube face of {face_size}x{face_size}"),
            requested: face_size as u64,
            limit: max_tex as u64,
            limit_name: "max_texture_dimension_2d",
        });
    }
    let face_bytes = face_size as u64 * face_size as u64 * 4;
    ctx.check_binding(
        &format!("one {face_size}x{face_size} RGBA face"),
        face_bytes,
    )?;
    let erp_bytes = erp_width as u64 * erp_height as u64 * 4;
    ctx.check_binding(
        &format!("a {erp_width}x{erp_height} RGBA panorama"),
        erp_bytes,
    )?;
    Ok(())
}

// ---- CPU reference: the shader's arithmetic, in the same order, in f32 ----

pub fn unpack_f(p: u32) -> [f32; 4] {
    [
        (p & 0xff) as f32,
        ((p >> 8) & 0xff) as f32,
        ((p >> 16) & 0xff) as f32,
        (p >> 24) as f32,
    ]
}

pub(crate) fn pack_f(c: [f32; 4]) -> u32 {
    let q = c.map(|x| (x + 0.5).floor().clamp(0.0, 255.0) as u32);
    q[0] | (q[1] << 8) | (q[2] << 16) | (q[3] << 24)
}

pub(crate) fn lerp4(a: [f32; 4], b: [f32; 4], t: f32) -> [f32; 4] {
    std::array::from_fn(|c| a[c] * (1.0 - t) + b[c] * t)
}

fn rotation_rows(face: Face) -> [[f32; 3]; 3] {
    let r = face.rotation_pano_face().transpose(); // columns of R^T = rows of R
    [
        r.x_axis.as_vec3().to_array(),
        r.y_axis.as_vec3().to_array(),
        r.z_axis.as_vec3().to_array(),
    ]
}

/// The continuous ERP pixel coordinate (u, v) that face pixel (i, j) samples.
pub fn face_pixel_source(
    erp_width: u32,
    erp_height: u32,
    face: Face,
    size: u32,
    i: u32,
    j: u32,
) -> (f32, f32) {
    let k = FaceIntrinsics::new(size);
    let (f, cx, cy) = (k.f as f32, k.cx as f32, k.cy as f32);
    let c = [(i as f32 + 0.5 - cx) / f, (j as f32 + 0.5 - cy) / f, 1.0f32];
    let r = rotation_rows(face);
    let dot = |row: [f32; 3]| row[0] * c[0] + row[1] * c[1] + row[2] * c[2];
    let d = [dot(r[0]), dot(r[1]), dot(r[2])];
    let lon = if d[0] != 0.0 || d[2] != 0.0 {
        d[0].atan2(d[2])
    } else {
        0.0 // the pole: see the shader
    };
    let lat = (-d[1]).atan2((d[0] * d[0] + d[2] * d[2]).sqrt());
    let pi = std::f32::consts::PI;
    let u = (lon / (2.0 * pi) + 0.5) * erp_width as f32 - 0.5;
    let v = (0.5 - lat / pi) * erp_height as f32 - 0.5;
    (u, v)
}

fn erp_texel(erp: &PackedImage, x: i64, y: i64) -> [f32; 4] {
    let w = erp.width as i64;
    let xw = x.rem_euclid(w);
    let yc = y.clamp(0, erp.height as i64 - 1);
    unpack_f(erp.pixels[(yc * w + xw) as usize])
}

/// Sample the ERP at a continuous pixel coordinate (longitude wraps, latitude clamps).
pub fn sample_erp(erp: &PackedImage, u: f32, v: f32, filter: Filter) -> u32 {
    sample(|x, y| erp_texel(erp, x, y), u, v, filter)
}

/// Nearest or bilinear sampling through `texel` (which applies the wrap or
/// clamp rule), in the shaders' order of operations.
pub fn sample(texel: impl Fn(i64, i64) -> [f32; 4], u: f32, v: f32, filter: Filter) -> u32 {
    match filter {
        Filter::Nearest => pack_f(texel((u + 0.5).floor() as i64, (v + 0.5).floor() as i64)),
        Filter::Bilinear => {
            let (x0, y0) = (u.floor(), v.floor());
            let (fx, fy) = (u - x0, v - y0);
            let (xi, yi) = (x0 as i64, y0 as i64);
            let top = lerp4(texel(xi, yi), texel(xi + 1, yi), fx);
            let bottom = lerp4(texel(xi, yi + 1), texel(xi + 1, yi + 1), fx);
            pack_f(lerp4(top, bottom, fy))
        }
    }
}

/// CPU reference for one face.
pub fn erp_to_face_reference(
    erp: &PackedImage,
    face: Face,
    size: u32,
    filter: Filter,
) -> PackedImage {
    let mut pixels = vec![0u32; size as usize * size as usize];
    pixels
        .par_chunks_mut(size as usize)
        .enumerate()
        .for_each(|(j, row)| {
            for (i, out) in row.iter_mut().enumerate() {
                let (u, v) =
                    face_pixel_source(erp.width, erp.height, face, size, i as u32, j as u32);
                *out = sample_erp(erp, u, v, filter);
            }
        });
    PackedImage::new(size, size, pixels)
}

/// All six faces, F R B L U D, on whichever device `compute` holds. On the
/// CPU this one-off call runs the reference (building a sampling map costs
/// about as much as one reference conversion); a caller with many panoramas
/// of one shape, like the cubemap stage, builds a
/// [`super::erp_cubemap_cpu::CubemapMap`] once and gathers through it.
pub fn erp_to_cubemap(
    compute: &Compute,
    erp: &PackedImage,
    face_size: u32,
    filter: Filter,
) -> Result<Vec<PackedImage>> {
    match compute {
        Compute::Cpu => {
            validate_shape(erp.width, erp.height, face_size)?;
            Ok(Face::ALL
                .iter()
                .map(|&f| erp_to_face_reference(erp, f, face_size, filter))
                .collect())
        }
        Compute::Gpu(ctx) => erp_to_cubemap_gpu(ctx, erp, face_size, filter),
    }
}

pub fn erp_to_cubemap_gpu(
    ctx: &GpuContext,
    erp: &PackedImage,
    face_size: u32,
    filter: Filter,
) -> Result<Vec<PackedImage>> {
    erp_to_faces_gpu(ctx, erp, &Face::ALL, face_size, filter)
}

/// Some of the faces (in the order given): the panorama goes up once, and
/// the faces are made and read back in batches of what one staging round
/// holds (one wait per batch; one batch for faces up to 1,672 px).
pub fn erp_to_faces_gpu(
    ctx: &GpuContext,
    erp: &PackedImage,
    which: &[Face],
    face_size: u32,
    filter: Filter,
) -> Result<Vec<PackedImage>> {
    validate_for_device(ctx, erp.width, erp.height, face_size)?;
    let source = ctx.upload_words("erp", &erp.pixels)?;
    // As many faces per batch as one staging round holds: a 512 px face set
    // is one batch and one wait; six 1920 px faces (88 MB) are two, so at
    // most one group of faces and the staging buffer are resident beside the
    // panorama, not all six and a second staging round.
    let face_bytes = face_size as u64 * face_size as u64 * 4;
    let per_batch = (STAGING_MAX / face_bytes.max(1)).max(1) as usize;
    let mut out = Vec::with_capacity(which.len());
    for group in which.chunks(per_batch) {
        let mut batch = ctx.batch("erp_cubemap");
        let faces = record(
            &mut batch, &source, erp.width, erp.height, group, face_size, filter,
        )?;
        let slots: Vec<_> = faces
            .iter()
            .map(|f| batch.read_words(f, 0, f.size() / 4))
            .collect();
        let back = batch.finish()?;
        out.extend(
            slots
                .into_iter()
                .map(|s| PackedImage::new(face_size, face_size, back.words(s))),
        );
    }
    Ok(out)
}

/// Record the faces of a panorama already on the device (`source`: RGBA8
/// words) into `batch`; returns one device buffer per face.
pub fn record(
    batch: &mut Batch<'_>,
    source: &TrackedBuffer,
    erp_width: u32,
    erp_height: u32,
    which: &[Face],
    face_size: u32,
    filter: Filter,
) -> Result<Vec<TrackedBuffer>> {
    let ctx = batch.ctx();
    validate_for_device(ctx, erp_width, erp_height, face_size)?;
    let kernel = ctx.kernel(SHADER, SOURCE, "erp_to_face")?;
    let k = FaceIntrinsics::new(face_size);
    let pixels = face_size as u64 * face_size as u64;
    let grid = fold_workgroups(
        pixels.div_ceil(WG),
        ctx.limits().max_compute_workgroups_per_dimension,
    )?;
    let mut faces = Vec::with_capacity(which.len());
    for &face in which {
        let r = rotation_rows(face);
        let row = |x: [f32; 3]| Vec4f([x[0], x[1], x[2], 0.0]);
        let out = ctx.storage_buffer(&format!("face {}", face.letter()), pixels * 4)?;
        batch.dispatch(
            &kernel,
            &Params {
                erp_width,
                erp_height,
                face_size,
                sampling: filter.code(),
                focal: k.f as f32,
                cx: k.cx as f32,
                cy: k.cy as f32,
                _pad: 0.0,
                rot_row0: row(r[0]),
                rot_row1: row(r[1]),
                rot_row2: row(r[2]),
            },
            &[source.as_entire_binding(), out.as_entire_binding()],
            grid,
        )?;
        faces.push(out);
    }
    Ok(faces)
}
