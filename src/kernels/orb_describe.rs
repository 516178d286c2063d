//! ORB description: intensity-centroid orientation and rotated-BRIEF
//! 256-bit descriptors. Host wrapper (`shaders/orb_describe.wgsl`) and CPU
//! reference side by side.

use crate::error::{Error, Result};
use crate::gpu::Binding as B;
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, TrackedBuffer};
use crate::synth::rng::{hash3, normal};

pub const SHADER: &str = "orb_describe";
const SOURCE: &str = include_str!("../../shaders/orb_describe.wgsl");
const WG: u64 = 64;
const RADIUS: i32 = 15;

pub type Descriptor = [u32; 8];
/// Descriptors and (cos, sin) orientations, one each per keypoint.
pub type Described = (Vec<Descriptor>, Vec<(f32, f32)>);

/// The 256 test pairs: BRIEF's isotropic Gaussian sampling (σ = 31/5 px),
/// clipped to the 27x27 core of the 31x31 patch, fixed by a seed so that
/// descriptors from different runs are comparable.
pub fn brief_pattern() -> Vec<[i32; 4]> {
    (0..256u64)
        .map(|k| {
            std::array::from_fn(|c| {
                let v = normal(hash3(0x0B21EF, k, c as u64)) * (31.0 / 5.0);
                (v.round() as i32).clamp(-13, 13)
            })
        })
        .collect()
}

#[derive(encase::ShaderType)]
struct Params {
    width: u32,
    height: u32,
    n: u32,
    _pad: u32,
}

fn px(gray: &[u8], w: u32, h: u32, x: i32, y: i32) -> f32 {
    let xc = x.clamp(0, w as i32 - 1) as usize;
    let yc = y.clamp(0, h as i32 - 1) as usize;
    gray[yc * w as usize + xc] as f32
}

fn rotated(p: (i32, i32), c: f32, s: f32) -> (i32, i32) {
    let (x, y) = (p.0 as f32, p.1 as f32);
    (
        (c * x - s * y + 0.5).floor() as i32,
        (s * x + c * y + 0.5).floor() as i32,
    )
}

/// CPU reference: descriptors and (cos, sin) orientations.
pub fn describe_reference(
    gray: &[u8],
    width: u32,
    height: u32,
    keypoints: &[(u32, u32)],
) -> Result<Described> {
    check(gray, width, height, keypoints)?;
    let pattern = brief_pattern();
    Ok(keypoints
        .iter()
        .map(|&k| describe_one(gray, width, height, &pattern, k))
        .unzip())
}

/// The reference with the keypoints in parallel (each is independent, so
/// the result is the same): the CPU path.
pub fn describe_cpu(
    gray: &[u8],
    width: u32,
    height: u32,
    keypoints: &[(u32, u32)],
) -> Result<Described> {
    use rayon::prelude::*;
    check(gray, width, height, keypoints)?;
    let pattern = brief_pattern();
    Ok(keypoints
        .par_iter()
        .map(|&k| describe_one(gray, width, height, &pattern, k))
        .unzip())
}

/// Orientation by the intensity centroid, then the rotated BRIEF tests.
fn describe_one(
    gray: &[u8],
    width: u32,
    height: u32,
    pattern: &[[i32; 4]],
    (kx, ky): (u32, u32),
) -> (Descriptor, (f32, f32)) {
    let (kx, ky) = (kx as i32, ky as i32);
    let (mut m10, mut m01) = (0.0f32, 0.0f32);
    for dy in -RADIUS..=RADIUS {
        for dx in -RADIUS..=RADIUS {
            if dx * dx + dy * dy <= RADIUS * RADIUS {
                let v = px(gray, width, height, kx + dx, ky + dy);
                m10 += dx as f32 * v;
                m01 += dy as f32 * v;
            }
        }
    }
    let norm = (m10 * m10 + m01 * m01).sqrt();
    let (c, s) = if norm > 0.0 {
        (m10 / norm, m01 / norm)
    } else {
        (1.0, 0.0)
    };
    let mut d = [0u32; 8];
    for (i, p) in pattern.iter().enumerate() {
        let a = rotated((p[0], p[1]), c, s);
        let b = rotated((p[2], p[3]), c, s);
        if px(gray, width, height, kx + a.0, ky + a.1) < px(gray, width, height, kx + b.0, ky + b.1)
        {
            d[i / 32] |= 1 << (i % 32);
        }
    }
    (d, (c, s))
}

fn check(gray: &[u8], width: u32, height: u32, keypoints: &[(u32, u32)]) -> Result<()> {
    if gray.len() != width as usize * height as usize || (gray.is_empty() && !keypoints.is_empty())
    {
        return Err(Error::InvalidArgument(format!(
            "{} pixels for a {width}x{height} image",
            gray.len()
        )));
    }
    if let Some(k) = keypoints.iter().find(|k| k.0 >= width || k.1 >= height) {
        return Err(Error::InvalidArgument(format!(
            "keypoint {k:?} outside the {width}x{height} image"
        )));
    }
    Ok(())
}

pub fn describe(
    compute: &Compute,
    gray: &[u8],
    width: u32,
    height: u32,
    keypoints: &[(u32, u32)],
) -> Result<Described> {
    match compute {
        Compute::Cpu => describe_cpu(gray, width, height, keypoints),
        Compute::Gpu(ctx) => describe_gpu(ctx, gray, width, height, keypoints),
    }
}

/// Keypoints as the kernel reads them: (x, y) word pairs.
pub fn upload_keypoints(ctx: &GpuContext, keypoints: &[(u32, u32)]) -> Result<TrackedBuffer> {
    ctx.upload_words(
        "orb keypoints",
        &keypoints
            .iter()
            .flat_map(|&(x, y)| [x, y])
            .collect::<Vec<_>>(),
    )
}

/// Record the description of `n` keypoints (`keypoints`: (x, y) word pairs)
/// of a packed grey image on the device; returns (descriptors: 8 words per
/// keypoint, angles: (cos, sin) per keypoint).
pub fn record(
    batch: &mut Batch<'_>,
    image: &TrackedBuffer,
    width: u32,
    height: u32,
    keypoints: &TrackedBuffer,
    n: u64,
) -> Result<(TrackedBuffer, TrackedBuffer)> {
    let ctx = batch.ctx();
    ctx.check_binding("ORB descriptors", n * 32)?;
    let kernel = ctx.kernel(
        SHADER,
        SOURCE,
        "describe",
        &[
            (0, B::Uniform),
            (1, B::StorageRead),
            (2, B::StorageRead),
            (3, B::StorageRead),
            (4, B::StorageReadWrite),
            (5, B::StorageReadWrite),
        ],
    )?;
    // The sampling pattern is a constant: uploaded once per device.
    let pattern = ctx.constant_words("orb pattern", || {
        brief_pattern()
            .iter()
            .flat_map(|p| p.map(|v| v as u32))
            .collect()
    })?;
    let descs = batch.scratch("orb descriptors", n * 32)?;
    let angles = batch.scratch("orb angles", n * 8)?;
    batch.dispatch(
        &kernel,
        &Params {
            width,
            height,
            n: n as u32,
            _pad: 0,
        },
        &[
            image.as_entire_binding(),
            keypoints.as_entire_binding(),
            pattern.as_entire_binding(),
            descs.as_entire_binding(),
            angles.as_entire_binding(),
        ],
        fold_workgroups(
            n.div_ceil(WG),
            ctx.limits().max_compute_workgroups_per_dimension,
        )?,
    )?;
    Ok((descs, angles))
}

pub fn describe_gpu(
    ctx: &GpuContext,
    gray: &[u8],
    width: u32,
    height: u32,
    keypoints: &[(u32, u32)],
) -> Result<Described> {
    check(gray, width, height, keypoints)?;
    let n = keypoints.len() as u64;
    if n == 0 {
        return Ok((Vec::new(), Vec::new()));
    }
    ctx.check_binding("a grey image", gray.len() as u64)?;
    // Grey goes up packed, four pixels per word.
    let image = ctx.upload_bytes("orb gray", gray)?;
    let kps = upload_keypoints(ctx, keypoints)?;
    let mut batch = ctx.batch("orb_describe");
    let (descs, angles) = record(&mut batch, &image, width, height, &kps, n)?;
    let ds = batch.read_words(&descs, 0, n * 8);
    let an = batch.read_words(&angles, 0, n * 2);
    let back = batch.finish()?;
    let words = back.words(ds);
    let a = back.words(an);
    Ok((
        words
            .chunks(8)
            .map(|c| std::array::from_fn(|i| c[i]))
            .collect(),
        a.chunks(2)
            .map(|c| (f32::from_bits(c[0]), f32::from_bits(c[1])))
            .collect(),
    ))
}

pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    a.iter().zip(b).map(|(x, y)| (x ^ y).count_ones()).sum()
}

// ---------- conformance ----------

use crate::kernels::conformance::{case_image, random_words, CaseReport, CaseSpec};

pub(crate) fn conformance_case(ctx: &GpuContext, case: &CaseSpec) -> Result<CaseReport> {
    case.allow(&["width", "height", "check_every"])?;
    let every = case.u32_or("check_every", 1)?.max(1) as usize;
    let (w, h) = (case.u32_or("width", 96)?, case.u32_or("height", 64)?);
    let gray: Vec<u8> = if w * h == 0 {
        Vec::new()
    } else {
        let data = if matches!(case.data.as_str(), "extremes" | "max") {
            "extremes"
        } else {
            "smooth"
        };
        case_image(w, h, data, case.seed)?
            .pixels
            .iter()
            .map(|p| (p & 0xff) as u8)
            .collect()
    };
    let r = random_words(case.n * 2, case.seed);
    let kps: Vec<(u32, u32)> = if w * h == 0 {
        Vec::new()
    } else {
        (0..case.n as usize)
            .map(|i| (r[2 * i] % w, r[2 * i + 1] % h))
            .collect()
    };
    let (gd, ga) = describe_gpu(ctx, &gray, w, h, &kps)?;
    let checked: Vec<usize> = (0..kps.len()).step_by(every).collect();
    let subset: Vec<(u32, u32)> = checked.iter().map(|&i| kps[i]).collect();
    let (rd, ra) = describe_reference(&gray, w, h, &subset)?;
    let mut report = CaseReport {
        elements: case.n,
        compared: subset.len() as u64,
        segments: 1,
        ..Default::default()
    };
    // A rotated test point within f32 rounding of .5 may land on either pixel:
    // allow 4 of 256 bits; orientations must agree to 1e-4.
    for (j, &i) in checked.iter().enumerate() {
        let bits = hamming(&gd[i], &rd[j]);
        let da = (ga[i].0 - ra[j].0).abs().max((ga[i].1 - ra[j].1).abs());
        if bits > 4 || da > 1e-4 {
            report.mismatch = Some(format!(
                "keypoint {i} {:?}: {bits} bits differ, orientation off by {da}",
                kps[i]
            ));
            break;
        }
    }
    Ok(report)
}
