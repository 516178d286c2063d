//! ORB description: intensity-centroid orientation and rotated-BRIEF
//! 256-bit descriptors. Host wrapper (`shaders/orb_describe.wgsl`) and CPU
//! reference side by side.

use super::wgsl::orb_describe::{Params, SOURCE};
use crate::error::{Error, Result};
use crate::gpu::{fold_workgroups, Batch, Compute, GpuContext, TrackedBuffer};
use crate::kernels::cpu_simd::{Kernel, Simd};
use crate::synth::rng::{hash3, normal};

pub const SHADER: &str = super::wgsl::orb_describe::NAME;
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

/// [`describe_reference`]'s descriptors and orientations, bit for bit, with
/// the keypoints in parallel (each is independent) and, for keypoints whose
/// patch lies inside the image, [`Inside`] (no clamping, integer
/// moments, vectorisable rotations); the others take the reference's steps.
/// The CPU path.
pub fn describe_cpu(
    gray: &[u8],
    width: u32,
    height: u32,
    keypoints: &[(u32, u32)],
) -> Result<Described> {
    describe_cpu_with(Simd::best(), gray, width, height, keypoints)
}

/// [`describe_cpu`] with its loops compiled for `simd` (the same bits on
/// every choice; tests compare them).
pub fn describe_cpu_with(
    simd: Simd,
    gray: &[u8],
    width: u32,
    height: u32,
    keypoints: &[(u32, u32)],
) -> Result<Described> {
    use rayon::prelude::*;
    check(gray, width, height, keypoints)?;
    let pattern = brief_pattern();
    let tests = PatternLanes::new(&pattern);
    let inside = |x: u32, n: u32| x >= REACH && x + REACH < n;
    Ok(keypoints
        .par_iter()
        .with_min_len(16)
        .map(|&(kx, ky)| {
            if inside(kx, width) && inside(ky, height) {
                simd.run(Inside {
                    gray,
                    w: width as usize,
                    tests: &tests,
                    at: (kx, ky),
                })
            } else {
                describe_one(gray, width, height, &pattern, (kx, ky))
            }
        })
        .unzip())
}

/// How far from its keypoint [`describe_one`] reads: the radius-15 disc,
/// and rotated test points, at most 13 sqrt 2 + 0.5 < 19 pixels away.
const REACH: u32 = 19;

/// Half-widths of the orientation disc, per row dy = -RADIUS ..= RADIUS:
/// the largest dx with dx^2 + dy^2 <= RADIUS^2.
const DISC: [i32; 2 * RADIUS as usize + 1] = {
    let mut half = [0; 2 * RADIUS as usize + 1];
    let mut dy = -RADIUS;
    while dy <= RADIUS {
        let mut dx = RADIUS;
        while dx * dx + dy * dy > RADIUS * RADIUS {
            dx -= 1;
        }
        half[(dy + RADIUS) as usize] = dx;
        dy += 1;
    }
    half
};

/// The test points as f32 coordinates, one array each, so that the 256
/// rotations are lane-wise arithmetic.
struct PatternLanes {
    ax: [f32; 256],
    ay: [f32; 256],
    bx: [f32; 256],
    by: [f32; 256],
}

impl PatternLanes {
    fn new(pattern: &[[i32; 4]]) -> PatternLanes {
        let lane = |c: usize| std::array::from_fn(|i| pattern[i][c] as f32);
        PatternLanes {
            ax: lane(0),
            ay: lane(1),
            bx: lane(2),
            by: lane(3),
        }
    }
}

/// `v.floor() as i32` for |v| < 2^22, in lane-wise operations that
/// vectorise (`floor` is a libm call where SSE4.1 is not assumed, and a
/// saturating `as i32` does not vectorise): adding 1.5 * 2^23 rounds v to
/// an integer n (floor(v) or floor(v) + 1) held in the low mantissa bits;
/// one less where n > v.
#[inline(always)]
fn floor_i32(v: f32) -> i32 {
    const MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23
    let n = ((v + MAGIC).to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    n - ((n as f32) > v) as i32
}

/// [`describe_one`] for a keypoint at least [`REACH`] pixels inside the
/// image, so no read needs clamping, compiled for a [`Simd`]. The moments
/// are summed in integers: every term and partial sum of the reference's
/// f32 sums is an integer below 255 * Σ|dx| = 1,154,640 < 2^24, so those
/// sums are exact and equal these in any order. The rotations are the
/// reference's f32 expressions, lane by lane.
struct Inside<'a> {
    gray: &'a [u8],
    w: usize,
    tests: &'a PatternLanes,
    at: (u32, u32),
}

impl Kernel for Inside<'_> {
    type Output = (Descriptor, (f32, f32));

    #[inline(always)]
    fn run(self) -> (Descriptor, (f32, f32)) {
        let Inside { gray, w, tests, at } = self;
        let centre = at.1 as usize * w + at.0 as usize;
        let (mut m10, mut m01) = (0i32, 0i32);
        for (dy, &half) in (-RADIUS..=RADIUS).zip(&DISC) {
            let mid = centre + (dy + RADIUS) as usize * w - RADIUS as usize * w;
            let row = &gray[mid - half as usize..=mid + half as usize];
            // Σ dx v with dx = i - half, from Σ v and Σ i v (plain sums).
            let (mut sum, mut first) = (0i32, 0i32);
            for (i, &v) in row.iter().enumerate() {
                sum += v as i32;
                first += i as i32 * v as i32;
            }
            m10 += first - half * sum;
            m01 += dy * sum;
        }
        let (m10, m01) = (m10 as f32, m01 as f32);
        let norm = (m10 * m10 + m01 * m01).sqrt();
        let (c, s) = if norm > 0.0 {
            (m10 / norm, m01 / norm)
        } else {
            (1.0, 0.0)
        };
        let wi = w as isize;
        // The reference's `rotated`, as offsets from the keypoint.
        let offset = |x: f32, y: f32| {
            let rx = floor_i32(c * x - s * y + 0.5);
            let ry = floor_i32(s * x + c * y + 0.5);
            ry as isize * wi + rx as isize
        };
        let mut a = [0isize; 256];
        let mut b = [0isize; 256];
        for i in 0..256 {
            a[i] = offset(tests.ax[i], tests.ay[i]);
            b[i] = offset(tests.bx[i], tests.by[i]);
        }
        let px = |o: isize| gray[(centre as isize + o) as usize];
        let mut d = [0u32; 8];
        for (i, (&a, &b)) in a.iter().zip(&b).enumerate() {
            d[i / 32] |= ((px(a) < px(b)) as u32) << (i % 32);
        }
        (d, (c, s))
    }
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
    let kernel = ctx.kernel(SHADER, SOURCE, "describe")?;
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

/// This kernel's conformance cases (`kernels-spec/orb_describe.toml`), built only
/// with the `conformance` feature, which the tests and benches turn on: the
/// release binary carries no test harness.
#[cfg(feature = "conformance")]
pub mod cases {
    use super::*;

    use crate::kernels::conformance::{case_image, random_words, share_of, CaseReport, CaseSpec};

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
            extreme_share: share_of(&gray, |&g| g == 0 || g == 255),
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
}
