//! Cubemap -> ERP: host wrapper (`shaders/cubemap_erp.wgsl`) and CPU
//! reference. The inverse of [`super::erp_cubemap`], used for round-trip
//! checks and to paint face-space results back onto a panorama.

use super::wgsl::cubemap_erp::{Params, SOURCE};
use rayon::prelude::*;

use super::erp_cubemap::{sample, unpack_f, Filter};
use crate::error::{Error, Result};
use crate::geometry::cubemap::{Face, FaceIntrinsics};
use crate::gpu::{fold_workgroups, Compute, GpuContext, Vec4f};
use crate::io::image::PackedImage;

pub const SHADER: &str = super::wgsl::cubemap_erp::NAME;
const WG: u64 = 256;

fn validate(faces: &[PackedImage], erp_width: u32, erp_height: u32) -> Result<u32> {
    if faces.len() != 6 {
        return Err(Error::InvalidArgument(format!(
            "a cubemap has 6 faces, got {}",
            faces.len()
        )));
    }
    let n = faces[0].width;
    if n == 0 || faces.iter().any(|f| f.width != n || f.height != n) {
        return Err(Error::InvalidArgument(
            "cube faces must be square and all the same size".into(),
        ));
    }
    if erp_width == 0 || erp_width != 2 * erp_height {
        return Err(Error::InvalidArgument(format!(
            "an equirectangular image must be exactly 2:1, got {erp_width}x{erp_height}"
        )));
    }
    Ok(n)
}

/// `R_face_pano` rows of every face, in F R B L U D order.
fn rotation_rows_face_pano() -> [[f32; 3]; 18] {
    let mut rows = [[0.0f32; 3]; 18];
    for (k, face) in Face::ALL.iter().enumerate() {
        // Rows of R_face_pano = columns of R_pano_face.
        let r = face.rotation_pano_face();
        rows[3 * k] = r.x_axis.as_vec3().to_array();
        rows[3 * k + 1] = r.y_axis.as_vec3().to_array();
        rows[3 * k + 2] = r.z_axis.as_vec3().to_array();
    }
    rows
}

fn face_for(d: [f32; 3]) -> usize {
    let a = d.map(f32::abs);
    if a[2] >= a[0] && a[2] >= a[1] {
        if d[2] >= 0.0 {
            0
        } else {
            2
        }
    } else if a[0] >= a[1] {
        if d[0] >= 0.0 {
            1
        } else {
            3
        }
    } else if d[1] < 0.0 {
        4
    } else {
        5
    }
}

fn face_texel(face: &PackedImage, x: i64, y: i64) -> [f32; 4] {
    let n = face.width as i64;
    unpack_f(face.pixels[(y.clamp(0, n - 1) * n + x.clamp(0, n - 1)) as usize])
}

/// Where ERP pixel (x, y) samples: (face index, u, v, face-choice margin).
/// The margin is the gap between the two largest |ray components|; near 0
/// the ray sits on a cube edge and either face is a valid choice.
pub fn erp_pixel_source(
    erp_width: u32,
    erp_height: u32,
    face_size: u32,
    x: u32,
    y: u32,
) -> (usize, f32, f32, f32) {
    let k = FaceIntrinsics::new(face_size);
    let (f, cx, cy) = (k.f as f32, k.cx as f32, k.cy as f32);
    let rows = rotation_rows_face_pano();
    let pi = std::f32::consts::PI;
    let lon = ((x as f32 + 0.5) / erp_width as f32 - 0.5) * 2.0 * pi;
    let lat = (0.5 - (y as f32 + 0.5) / erp_height as f32) * pi;
    let d = [lat.cos() * lon.sin(), -lat.sin(), lat.cos() * lon.cos()];
    let face = face_for(d);
    let dot = |r: [f32; 3]| r[0] * d[0] + r[1] * d[1] + r[2] * d[2];
    let c = [
        dot(rows[3 * face]),
        dot(rows[3 * face + 1]),
        dot(rows[3 * face + 2]),
    ];
    let u = f * c[0] / c[2] + cx - 0.5;
    let v = f * c[1] / c[2] + cy - 0.5;
    let mut a = d.map(f32::abs);
    a.sort_by(|p, q| q.total_cmp(p));
    (face, u, v, a[0] - a[1])
}

/// CPU reference, mirroring the shader's f32 arithmetic.
pub fn cubemap_to_erp_reference(
    faces: &[PackedImage],
    erp_width: u32,
    erp_height: u32,
    filter: Filter,
) -> Result<PackedImage> {
    let n = validate(faces, erp_width, erp_height)?;
    let mut pixels = vec![0u32; erp_width as usize * erp_height as usize];
    pixels
        .par_chunks_mut(erp_width as usize)
        .enumerate()
        .for_each(|(y, row)| {
            for (x, out) in row.iter_mut().enumerate() {
                let (face, u, v, _) =
                    erp_pixel_source(erp_width, erp_height, n, x as u32, y as u32);
                *out = sample(|x, y| face_texel(&faces[face], x, y), u, v, filter);
            }
        });
    Ok(PackedImage::new(erp_width, erp_height, pixels))
}

pub fn cubemap_to_erp(
    compute: &Compute,
    faces: &[PackedImage],
    erp_width: u32,
    erp_height: u32,
    filter: Filter,
) -> Result<PackedImage> {
    match compute {
        Compute::Cpu => cubemap_to_erp_reference(faces, erp_width, erp_height, filter),
        Compute::Gpu(ctx) => cubemap_to_erp_gpu(ctx, faces, erp_width, erp_height, filter),
    }
}

pub fn cubemap_to_erp_gpu(
    ctx: &GpuContext,
    faces: &[PackedImage],
    erp_width: u32,
    erp_height: u32,
    filter: Filter,
) -> Result<PackedImage> {
    let n = validate(faces, erp_width, erp_height)?;
    let pixels = erp_width as u64 * erp_height as u64;
    ctx.check_binding("one cube face", n as u64 * n as u64 * 4)?;
    ctx.check_binding("the output panorama", pixels * 4)?;
    let kernel = ctx.kernel(SHADER, SOURCE, "face_to_erp")?;
    let k = FaceIntrinsics::new(n);
    let rows = rotation_rows_face_pano();
    let params = Params {
        erp_width,
        erp_height,
        face_size: n,
        sampling: match filter {
            Filter::Bilinear => 0,
            Filter::Nearest => 1,
        },
        focal: k.f as f32,
        cx: k.cx as f32,
        cy: k.cy as f32,
        _pad: 0.0,
        rot: rows.map(|r| Vec4f([r[0], r[1], r[2], 0.0])),
    };
    let uploaded: Vec<_> = faces
        .iter()
        .zip(Face::ALL)
        .map(|(img, f)| ctx.upload_words(&format!("face {}", f.letter()), &img.pixels))
        .collect::<Result<_>>()?;
    let out = ctx.storage_buffer("erp out", pixels * 4)?;
    let mut resources: Vec<_> = uploaded.iter().map(|b| b.as_entire_binding()).collect();
    resources.push(out.as_entire_binding());
    let mut batch = ctx.batch("cubemap_erp");
    batch.dispatch(
        &kernel,
        &params,
        &resources,
        fold_workgroups(
            pixels.div_ceil(WG),
            ctx.limits().max_compute_workgroups_per_dimension,
        )?,
    )?;
    let slot = batch.read_words(&out, 0, pixels);
    Ok(PackedImage::new(
        erp_width,
        erp_height,
        batch.finish()?.words(slot),
    ))
}
