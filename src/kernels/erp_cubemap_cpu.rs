//! The fast CPU path of `erp_cubemap`: a sampling map computed once per
//! (panorama size, face size, filter), then a pure gather per frame, bit for
//! bit the reference in [`super::erp_cubemap`] (the conformance suite checks
//! the GPU against that reference; `tests/cpu_fast_paths.rs` checks this
//! path against it).
//!
//! `--device auto` runs this wherever there is no hardware GPU, so it is
//! measured against the tool such users would reach for instead
//! (`cv2.remap` with precomputed maps, `cargo bench --bench erp_cubemap`).

use std::sync::Arc;

use rayon::prelude::*;

use super::erp_cubemap::*;
use crate::error::{Error, Result};
use crate::geometry::cubemap::Face;
use crate::io::image::PackedImage;

// // Which texels a face pixel reads, and with which weights, depends only on
// the panorama size, the face size and the filter, never on the colours, and
// computing it (a rotation, two atan2 and a sqrt per pixel) is most of the
// reference's time. A `CubemapMap` does that once per shape; each frame is
// then a gather that blends the stored texels with the reference's own f32
// arithmetic, so its output is the reference's, bit for bit.

/// The right neighbour of a [`BilinearTap`] is column 0 (the longitude wraps).
const WRAPS_RIGHT: u8 = 1;
/// The row below a [`BilinearTap`] is clamped onto its own row (at a pole).
const SAME_ROW_BELOW: u8 = 2;

/// One bilinear face pixel: its top-left source texel, the edge flags that
/// give the other three, and the fractions, each exactly as [`sample`]
/// derives them from [`face_pixel_source`].
#[derive(Debug, Clone, Copy)]
struct BilinearTap {
    top_left: u32,
    edges: u8,
    fx: f32,
    fy: f32,
}

/// The ERP coordinates (u, v) of many face pixels, one array each (8 bytes
/// a pixel, as OpenCV's float maps), so that eight pixels' coordinates are
/// one vector load. The tap (texels and fractions) is derived from them per
/// frame: a floor, a subtract and an index multiply are far cheaper than
/// streaming a 13-byte precomputed tap per pixel, since the gather is bound
/// by memory traffic, not arithmetic.
#[derive(Debug, Default)]
struct Coordinates {
    u: Vec<f32>,
    v: Vec<f32>,
}

impl Coordinates {
    /// The coordinates of pixels `start .. start + len`.
    fn run(&self, start: usize, len: usize) -> CoordinateRun<'_> {
        CoordinateRun {
            u: &self.u[start..start + len],
            v: &self.v[start..start + len],
        }
    }
}

/// A run of consecutive pixels' coordinates (one face row).
#[derive(Clone, Copy)]
struct CoordinateRun<'a> {
    u: &'a [f32],
    v: &'a [f32],
}

/// Per face pixel, what it reads: one texel index (nearest) or the ERP
/// coordinates the bilinear tap is derived from.
#[derive(Debug)]
enum Taps {
    Nearest(Vec<u32>),
    Bilinear(Coordinates),
}

/// The sampling map of one (ERP size, face size, filter): for every pixel of
/// the six faces (F R B L U D, row-major) the texels it reads and how they
/// are blended. Build it once per shape ([`CubemapMap::new`]) and convert
/// every frame of that shape with [`CubemapMap::faces`].
///
/// Size: 8 bytes per face pixel bilinear, 4 nearest (7680x3840 -> 6 x 1920²
/// bilinear: 177 MB).
#[derive(Debug)]
pub struct CubemapMap {
    erp_width: u32,
    erp_height: u32,
    face_size: u32,
    filter: Filter,
    taps: Taps,
}

impl CubemapMap {
    /// Whether texel indices of a `erp_width` x `erp_height` panorama fit
    /// the map's u32 (fewer than 2^32 texels, a 16 GiB panorama).
    pub fn can_index(erp_width: u32, erp_height: u32) -> bool {
        erp_width as u64 * erp_height as u64 <= u32::MAX as u64
    }

    /// The map for panoramas of `erp_width` x `erp_height` into faces of
    /// `face_size`² (same shape checks as [`erp_to_cubemap`]). Costs about
    /// one reference conversion, on all cores.
    pub fn new(erp_width: u32, erp_height: u32, face_size: u32, filter: Filter) -> Result<Self> {
        validate_shape(erp_width, erp_height, face_size)?;
        if !Self::can_index(erp_width, erp_height) {
            return Err(Error::OverLimit {
                what: format!("a CPU sampling map of a {erp_width}x{erp_height} panorama"),
                requested: erp_width as u64 * erp_height as u64,
                limit: u32::MAX as u64,
                limit_name: "texels indexable by u32",
            });
        }
        let (w, h) = (erp_width as i64, erp_height as i64);
        let source = |face, i, j| face_pixel_source(erp_width, erp_height, face, face_size, i, j);
        let taps = match filter {
            Filter::Nearest => {
                let mut indices = Vec::new();
                for face in Face::ALL {
                    indices.extend(map_face(face_size, |i, j| {
                        let (u, v) = source(face, i, j);
                        texel_index(w, h, (u + 0.5).floor() as i64, (v + 0.5).floor() as i64)
                    }));
                }
                Taps::Nearest(indices)
            }
            Filter::Bilinear => {
                let mut uv = Coordinates::default();
                for face in Face::ALL {
                    let pixels = map_face(face_size, |i, j| source(face, i, j));
                    uv.u.extend(pixels.iter().map(|p| p.0));
                    uv.v.extend(pixels.iter().map(|p| p.1));
                }
                Taps::Bilinear(uv)
            }
        };
        Ok(CubemapMap {
            erp_width,
            erp_height,
            face_size,
            filter,
            taps,
        })
    }

    /// Whether this map converts panoramas of this shape with this filter.
    pub fn fits(&self, erp_width: u32, erp_height: u32, face_size: u32, filter: Filter) -> bool {
        (self.erp_width, self.erp_height, self.face_size, self.filter)
            == (erp_width, erp_height, face_size, filter)
    }

    pub fn face_size(&self) -> u32 {
        self.face_size
    }

    pub fn filter(&self) -> Filter {
        self.filter
    }

    /// Heap bytes the map holds.
    pub fn bytes(&self) -> usize {
        match &self.taps {
            Taps::Nearest(t) => t.len() * 4,
            Taps::Bilinear(t) => t.u.len() * 8,
        }
    }

    /// The six faces of `erp`, F R B L U D; equal, bit for bit, to
    /// [`erp_to_face_reference`] of each face.
    pub fn faces(&self, erp: &PackedImage) -> Result<Vec<PackedImage>> {
        if (erp.width, erp.height) != (self.erp_width, self.erp_height) {
            return Err(Error::InvalidArgument(format!(
                "this cubemap sampling map is for {}x{} panoramas, got {}x{}",
                self.erp_width, self.erp_height, erp.width, erp.height
            )));
        }
        let row = self.face_size as usize;
        let per_face = row * row;
        let face = |k: usize| {
            let mut pixels = vec![0u32; per_face];
            let rows = pixels.par_chunks_mut(row).enumerate();
            match &self.taps {
                // pack_f(unpack_f(p)) is p: nearest is a plain copy.
                Taps::Nearest(indices) => rows.for_each(|(j, out)| {
                    let start = k * per_face + j * row;
                    for (o, &i) in out.iter_mut().zip(&indices[start..start + row]) {
                        *o = erp.pixels[i as usize];
                    }
                }),
                Taps::Bilinear(uv) => rows.for_each(|(j, out)| {
                    let run = uv.run(k * per_face + j * row, row);
                    blend_run(erp, run, out);
                }),
            }
            PackedImage::new(self.face_size, self.face_size, pixels)
        };
        Ok((0..Face::ALL.len()).map(face).collect())
    }
}

/// `per_pixel(i, j)` for every pixel of one face, row-major, rows in parallel.
fn map_face<T: Send>(size: u32, per_pixel: impl Fn(u32, u32) -> T + Sync) -> Vec<T> {
    let per_pixel = &per_pixel;
    (0..size)
        .into_par_iter()
        .flat_map_iter(|j| (0..size).map(move |i| per_pixel(i, j)))
        .collect()
}

/// The index of texel (x, y) under [`erp_texel`]'s rule: the longitude wraps,
/// the latitude clamps.
fn texel_index(w: i64, h: i64, x: i64, y: i64) -> u32 {
    (y.clamp(0, h - 1) * w + x.rem_euclid(w)) as u32
}

/// The tap of ERP coordinate (u, v): [`sample`]'s bilinear floor, fractions
/// and four texels, with the three neighbours of the top-left one encoded
/// as edge flags (they are its right and lower neighbours but at the seam
/// and the poles).
fn bilinear_tap(w: i64, h: i64, u: f32, v: f32) -> BilinearTap {
    let (x0, y0) = (u.floor(), v.floor());
    let (fx, fy) = (u - x0, v - y0);
    let (xi, yi) = (x0 as i64, y0 as i64);
    let top_left = texel_index(w, h, xi, yi);
    let mut edges = 0;
    if texel_index(w, h, xi + 1, yi) != top_left + 1 {
        edges |= WRAPS_RIGHT;
    }
    if texel_index(w, h, xi, yi + 1) == top_left {
        edges |= SAME_ROW_BELOW;
    }
    BilinearTap {
        top_left,
        edges,
        fx,
        fy,
    }
}

/// The four texels of a tap: top-left, top-right, bottom-left, bottom-right.
#[inline(always)]
fn neighbours(tap: BilinearTap, erp_width: u32) -> [usize; 4] {
    let top_left = tap.top_left as usize;
    let right = if tap.edges & WRAPS_RIGHT != 0 {
        top_left + 1 - erp_width as usize
    } else {
        top_left + 1
    };
    let down = if tap.edges & SAME_ROW_BELOW != 0 {
        0
    } else {
        erp_width as usize
    };
    [top_left, right, top_left + down, right + down]
}

/// [`sample`]'s bilinear blend of a tap's four texels: the reference's own
/// `unpack_f`, `lerp4` and `pack_f`.
#[inline(always)]
fn blend(erp: &[u32], erp_width: u32, tap: BilinearTap) -> u32 {
    let [a, b, c, d] = neighbours(tap, erp_width).map(|i| unpack_f(erp[i]));
    pack_f(lerp4(lerp4(a, b, tap.fx), lerp4(c, d, tap.fx), tap.fy))
}

/// Blend a run of taps into `out`: eight pixels per instruction with AVX2
/// where the CPU has it ([`avx2`]), else [`blend`] per pixel (which LLVM
/// vectorizes poorly: at best one pixel per instruction, with a saturating
/// conversion and a lane shuffle per channel).
fn blend_run(erp: &PackedImage, uv: CoordinateRun<'_>, out: &mut [u32]) {
    #[cfg(target_arch = "x86_64")]
    if avx2::usable(&erp.pixels) {
        // SAFETY: `usable` checked that the CPU has AVX2 and that `erp`'s
        // texel indices fit the gather's i32.
        unsafe { avx2::blend_run(erp, uv, out) };
        return;
    }
    blend_scalar(erp, uv, out);
}

/// [`blend_run`] one pixel at a time.
fn blend_scalar(erp: &PackedImage, uv: CoordinateRun<'_>, out: &mut [u32]) {
    let (w, h) = (erp.width as i64, erp.height as i64);
    for ((o, &u), &v) in out.iter_mut().zip(uv.u).zip(uv.v) {
        *o = blend(&erp.pixels, erp.width, bilinear_tap(w, h, u, v));
    }
}

/// The bilinear blend of eight pixels at once, in AVX2, bit for bit the
/// reference's.
///
/// Why it is bit-identical: the channels are shifted and masked out of each
/// texel and converted to the same exact small integers `unpack_f` makes;
/// each lerp is `a * (1 - t) + b * t` with the same IEEE single-precision
/// subtract, multiply and add per lane (no fused multiply-add); `pack`
/// truncates `x + 0.5`, which is its floor for the x >= 0 that blends are,
/// and clamps to 0..=255 as `pack_f` does (a NaN converts to i32::MIN and
/// clamps to 0, as in `pack_f`; channel values of 2^31 or more, which would
/// differ, cannot come out of a blend of 8-bit values). Pixels whose taps
/// cross the seam or a pole, and the last `len % 8` of a run, go through
/// the scalar [`blend`].
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::{
        __m256, __m256i, _mm256_add_epi32, _mm256_add_ps, _mm256_and_si256, _mm256_cmpgt_epi32,
        _mm256_cvtepi32_ps, _mm256_cvttps_epi32, _mm256_floor_ps, _mm256_i32gather_epi32,
        _mm256_loadu_ps, _mm256_max_epi32, _mm256_min_epi32, _mm256_movemask_epi8, _mm256_mul_ps,
        _mm256_mullo_epi32, _mm256_or_si256, _mm256_set1_epi32, _mm256_set1_ps,
        _mm256_setzero_si256, _mm256_slli_epi32, _mm256_srli_epi32, _mm256_storeu_si256,
        _mm256_sub_ps,
    };

    use super::{blend_scalar, CoordinateRun, PackedImage};

    /// Whether the CPU has AVX2 and `erp`'s texel indices fit an i32 (the
    /// gather's index type): at most 2^31 - 1 texels.
    pub(super) fn usable(erp: &[u32]) -> bool {
        std::arch::is_x86_feature_detected!("avx2") && erp.len() <= i32::MAX as usize
    }

    /// [`super::blend_run`] with AVX2.
    ///
    /// # Safety
    /// The CPU has AVX2 and `erp` holds at most `i32::MAX` texels ([`usable`]).
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn blend_run(erp: &PackedImage, uv: CoordinateRun<'_>, out: &mut [u32]) {
        let (w, h) = (erp.width as i32, erp.height as i32);
        let blocks = out.len().min(uv.u.len()).min(uv.v.len()) / 8;
        for b in 0..blocks {
            let at = b * 8;
            let run = CoordinateRun {
                u: &uv.u[at..at + 8],
                v: &uv.v[at..at + 8],
            };
            let block: &mut [u32; 8] = (&mut out[at..at + 8]).try_into().expect("eight pixels");
            // SAFETY: AVX2 is present (the caller's contract); `run` holds
            // eight coordinates; blend8 gathers only after checking that
            // every texel it reads is inside the `w` x `h` panorama `erp`.
            if !unsafe { blend8(&erp.pixels, w, h, run, block) } {
                blend_scalar(erp, run, block);
            }
        }
        let tail = blocks * 8;
        let run = CoordinateRun {
            u: &uv.u[tail..],
            v: &uv.v[tail..],
        };
        blend_scalar(erp, run, &mut out[tail..]);
    }

    /// Eight pixels into `out`, or `false` (nothing written) when any of
    /// them reads across the seam or a pole, or lies off the panorama.
    #[target_feature(enable = "avx2")]
    unsafe fn blend8(
        erp: &[u32],
        w: i32,
        h: i32,
        uv: CoordinateRun<'_>,
        out: &mut [u32; 8],
    ) -> bool {
        assert!(uv.u.len() == 8 && uv.v.len() == 8 && erp.len() >= (w as usize) * (h as usize));
        // SAFETY: eight-element loads from eight-element slices (unaligned
        // loads); the gathers run only once every lane's four texels are
        // known to be inside the panorama (the edge test below).
        unsafe {
            let u = _mm256_loadu_ps(uv.u.as_ptr());
            let v = _mm256_loadu_ps(uv.v.as_ptr());
            // `sample`'s bilinear floor and fractions, the same IEEE ops.
            let x0 = _mm256_floor_ps(u);
            let y0 = _mm256_floor_ps(v);
            let fx = _mm256_sub_ps(u, x0);
            let fy = _mm256_sub_ps(v, y0);
            // Integral values convert exactly; NaN and anything past i32
            // become i32::MIN, which the edge test rejects.
            let xi = _mm256_cvttps_epi32(x0);
            let yi = _mm256_cvttps_epi32(y0);
            // Edge-free: 0 <= x <= w - 2 and 0 <= y <= h - 2, so the four
            // texels are (x, y), (x + 1, y), (x, y + 1), (x + 1, y + 1)
            // with no wrap or clamp, exactly as the reference reads them.
            let zero = _mm256_setzero_si256();
            let bad = _mm256_or_si256(outside(xi, w - 2), outside(yi, h - 2));
            if _mm256_movemask_epi8(bad) != 0 {
                return false;
            }
            let i00 = _mm256_add_epi32(_mm256_mullo_epi32(yi, _mm256_set1_epi32(w)), xi);
            let one = _mm256_set1_epi32(1);
            let i01 = _mm256_add_epi32(i00, _mm256_set1_epi32(w));
            let base = erp.as_ptr().cast::<i32>();
            let t00 = _mm256_i32gather_epi32::<4>(base, i00);
            let t10 = _mm256_i32gather_epi32::<4>(base, _mm256_add_epi32(i00, one));
            let t01 = _mm256_i32gather_epi32::<4>(base, i01);
            let t11 = _mm256_i32gather_epi32::<4>(base, _mm256_add_epi32(i01, one));
            let mut packed = zero;
            macro_rules! channel {
                ($shift:literal) => {{
                    let top = lerp(
                        unpack_channel::<$shift>(t00),
                        unpack_channel::<$shift>(t10),
                        fx,
                    );
                    let bottom = lerp(
                        unpack_channel::<$shift>(t01),
                        unpack_channel::<$shift>(t11),
                        fx,
                    );
                    let value = pack(lerp(top, bottom, fy));
                    packed = _mm256_or_si256(packed, _mm256_slli_epi32::<$shift>(value));
                }};
            }
            channel!(0);
            channel!(8);
            channel!(16);
            channel!(24);
            _mm256_storeu_si256(out.as_mut_ptr().cast::<__m256i>(), packed);
        }
        true
    }

    // The helpers below touch no memory; they are `unsafe fn` so that they
    // build whether or not the compiler treats register-only intrinsics as
    // safe to call (that changed around this crate's rust-version, 1.87).

    /// Lanes of `i` outside 0..=max (all bits set there).
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn outside(i: __m256i, max: i32) -> __m256i {
        _mm256_or_si256(
            _mm256_cmpgt_epi32(_mm256_setzero_si256(), i),
            _mm256_cmpgt_epi32(i, _mm256_set1_epi32(max)),
        )
    }

    /// The channel at bit `SHIFT` of eight texels, as exact f32.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn unpack_channel<const SHIFT: i32>(texels: __m256i) -> __m256 {
        let byte = _mm256_and_si256(_mm256_srli_epi32::<SHIFT>(texels), _mm256_set1_epi32(0xff));
        _mm256_cvtepi32_ps(byte)
    }

    /// `lerp4` per lane: `a * (1 - t) + b * t`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn lerp(a: __m256, b: __m256, t: __m256) -> __m256 {
        let rest = _mm256_sub_ps(_mm256_set1_ps(1.0), t);
        _mm256_add_ps(_mm256_mul_ps(a, rest), _mm256_mul_ps(b, t))
    }

    /// `pack_f` of one channel per lane: floor(x + 0.5) clamped to 0..=255.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn pack(x: __m256) -> __m256i {
        let q = _mm256_cvttps_epi32(_mm256_add_ps(x, _mm256_set1_ps(0.5)));
        _mm256_min_epi32(
            _mm256_max_epi32(q, _mm256_setzero_si256()),
            _mm256_set1_epi32(255),
        )
    }
}

/// All six faces on the CPU, through the map in `slot`, which is built (or
/// rebuilt, when the shape or filter differs) first. Bit for bit the
/// reference; panoramas too large for a map go through the reference itself.
pub fn erp_to_cubemap_cpu(
    slot: &mut Option<Arc<CubemapMap>>,
    erp: &PackedImage,
    face_size: u32,
    filter: Filter,
) -> Result<Vec<PackedImage>> {
    validate_shape(erp.width, erp.height, face_size)?;
    if !CubemapMap::can_index(erp.width, erp.height) {
        return Ok(Face::ALL
            .iter()
            .map(|&f| erp_to_face_reference(erp, f, face_size, filter))
            .collect());
    }
    let fits = |m: &Arc<CubemapMap>| m.fits(erp.width, erp.height, face_size, filter);
    let map = match slot.as_ref().filter(|m| fits(m)) {
        Some(map) => map.clone(),
        None => {
            *slot = None; // free the old map before the new one is built
            let map = Arc::new(CubemapMap::new(erp.width, erp.height, face_size, filter)?);
            *slot = Some(map.clone());
            map
        }
    };
    map.faces(erp)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The AVX2 blend (eight pixels at a time, scalar at the edges and in
    /// the tail) equals the scalar blend on random texels and coordinates:
    /// fractions of 0 and just below 1, the seam, both poles, off-panorama
    /// and non-finite coordinates.
    #[test]
    fn vector_blend_equals_scalar_blend() {
        let (w, h) = (64u32, 32u32);
        let erp = PackedImage::new(
            w,
            h,
            crate::kernels::conformance::random_words(w as u64 * h as u64, 11),
        );
        let words = crate::kernels::conformance::random_words(3 * 100_003, 12);
        let below_one = 1.0f32 - f32::EPSILON / 2.0;
        let fraction = |x: u32| match x % 64 {
            0 => 0.0,
            1 => below_one,
            _ => (x >> 8) as f32 / (1u32 << 24) as f32,
        };
        let mut uv = Coordinates::default();
        for (k, t) in words.chunks_exact(3).enumerate() {
            let (x, y) = (t[0] % w, t[0] / w % h);
            let (u, v) = match k % 997 {
                0 => (f32::NAN, 3.0),
                1 => (-3.25, 1e9),
                2 => (w as f32 + 0.5, -0.5),
                _ => (x as f32 + fraction(t[1]), y as f32 - 0.5 + fraction(t[2])),
            };
            uv.u.push(u);
            uv.v.push(v);
        }
        let n = uv.u.len();
        let mut got = vec![0u32; n];
        blend_run(&erp, uv.run(0, n), &mut got);
        let mut want = vec![0u32; n];
        blend_scalar(&erp, uv.run(0, n), &mut want);
        for k in 0..n {
            assert_eq!(got[k], want[k], "pixel {k}: ({}, {})", uv.u[k], uv.v[k]);
        }
    }
}
