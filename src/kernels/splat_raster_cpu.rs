//! The fast CPU path of forward and backward rasterization: the same
//! numbers as [`super::splat_raster_fwd::rasterize_reference`] and
//! [`super::splat_raster_bwd::rasterize_backward_reference`], bit for bit,
//! in a fraction of the time (`tests/splat_cpu_fast.rs` checks both).
//!
//! Why it can be exact: every per-pixel quantity is computed in f64 with
//! the reference's operations in the reference's order (Rust never fuses or
//! reorders float arithmetic), and every sum the reference forms is formed
//! here in the same order: the forward composites each pixel front to back;
//! the backward sums each tile position over the tile's pixels in row-major
//! order, then each Gaussian over its tiles in tile order, one thread. So the
//! result is also the same on any number of threads.
//!
//! Where the time goes instead. The reference walks every (pixel, splat)
//! pair of a tile and evaluates an `exp` for each, although most pairs are
//! far outside the splat's `MIN_ALPHA` ellipse (the binning keeps a splat
//! for a whole tile when it reaches any pixel of it); the backward pass
//! also evaluates every `exp` twice. Here, per tile:
//! - the tile's records are gathered once into a contiguous f64 scratch
//!   (no per-pair indirection, no per-pixel allocation);
//! - the loops run splat-outer, pixel-inner (each pixel keeps its own
//!   compositing state, so the per-pixel order is unchanged), which lets a
//!   splat solve, per pixel row, the interval of columns where `q` can reach
//!   its cut (below); pixels outside it are not visited at all;
//! - `q` above `cut = 2 ln(opacity / MIN_ALPHA) + CUT_SLACK` means alpha is
//!   certainly below `MIN_ALPHA`, so such pairs skip the `exp`; the pairs
//!   left are decided by the reference's own test;
//! - finished pixels, rows and tiles are skipped (the forward's early stop,
//!   the backward's last contributor).
//!
//! Both filters only ever skip pairs the reference skips too: `CUT_SLACK`
//! is many orders of magnitude above f64 rounding of `ln`/`exp`, and the
//! row intervals are solved for a cut larger still (`BAND_SLACK_*`) and
//! widened by a fraction of a pixel. A conic too close to singular for the
//! interval to be trusted (`b² > BAND_RHO2 a c`, or not positive definite)
//! tests every pixel of the row, as the reference does.
//!
//! An equirectangular camera's offsets wrap (`d.x` from the mean's nearest
//! periodic image, [`wrap_offset`], as the references): each pixel's `dx`
//! is the reference's own expression, and a tile's columns are split into
//! the runs measured from one image each, whose row intervals are solved
//! around that image.

use rayon::prelude::*;

use super::splat_intersect::{wrap_offset, TileBins};
use super::splat_raster_bwd::{to_grad, v_depth_at, SLOT};
use crate::splat::types::{
    Camera, RasterOutput, Splat2d, Splat2dGrad, MAX_ALPHA, MIN_ALPHA, MIN_TRANSMITTANCE, TILE,
};

const SIDE: usize = TILE as usize;
const FIELDS: usize = SLOT as usize;
const PIXELS: usize = SIDE * SIDE;
/// Added to `q_max` for the exp-free skip: alpha at `q > q_max + CUT_SLACK`
/// is at most `MIN_ALPHA exp(-CUT_SLACK / 2)`, a relative 5e-7 below the
/// threshold, where f64's `ln`/`exp` err by about 1e-16.
const CUT_SLACK: f64 = 1e-6;
/// The row intervals are solved for `cut (1 + REL) + ABS`, so a pixel left
/// out has an exact `q` above that and a computed one (which errs by about
/// 1e-16 times `2 / (1 - |b| / sqrt(ac))` of `q`, below 1e-9 under
/// `BAND_RHO2`) still above `cut`.
const BAND_SLACK_REL: f64 = 1e-6;
const BAND_SLACK_ABS: f64 = 1e-6;
/// Interval ends are widened by this many pixels plus a relative part of
/// their magnitude (rounding of the roots, and of `x - mean`).
const BAND_PIXEL_ABS: f64 = 1e-6;
const BAND_PIXEL_REL: f64 = 1e-9;
/// Conics with `b² > BAND_RHO2 a c` (correlation above 1 - 1e-6) get no
/// intervals: every pixel of a row is tested.
const BAND_RHO2: f64 = (1.0 - 1e-6) * (1.0 - 1e-6);

/// One splat as a tile's loops read it: the reference's f64 conversions of
/// the record, and the filters' bounds.
#[derive(Debug, Clone, Copy, Default)]
struct Rec {
    mx: f64,
    my: f64,
    a: f64,
    b: f64,
    /// `2 b`, as the reference's `2.0 * b * dx * dy` forms it first.
    two_b: f64,
    c: f64,
    opacity: f64,
    colour: [f64; 3],
    depth: f64,
    /// `q` above this cannot reach `MIN_ALPHA` (NaN for a nonsensical
    /// opacity: then nothing is skipped by it).
    cut: f64,
    /// Whether the row intervals apply, and their terms.
    banded: bool,
    inv_a: f64,
    det: f64,
    cut2: f64,
}

impl Rec {
    fn new(s: &Splat2d) -> Rec {
        let (a, b, c) = (s.conic[0] as f64, s.conic[1] as f64, s.conic[2] as f64);
        let opacity = s.opacity as f64;
        let cut = 2.0 * (opacity / MIN_ALPHA as f64).ln() + CUT_SLACK;
        let cut2 = cut * (1.0 + BAND_SLACK_REL) + BAND_SLACK_ABS;
        let banded = a > 0.0 && c > 0.0 && b * b <= BAND_RHO2 * a * c && !cut2.is_nan();
        Rec {
            mx: s.mean[0] as f64,
            my: s.mean[1] as f64,
            a,
            b,
            two_b: 2.0 * b,
            c,
            opacity,
            colour: s.colour.map(|x| x as f64),
            depth: s.depth as f64,
            cut,
            banded,
            inv_a: 1.0 / a,
            det: a * c - b * b,
            cut2,
        }
    }

    /// The columns `[lo, hi)` within `[x0, x1)` of the row at offset `dy`
    /// from the mean where `q` may be at most `cut` (the whole range when
    /// the splat is not banded), measuring from the mean's image at `mx`
    /// (the mean itself, or for a wrapping camera a periodic image of it).
    #[inline]
    fn columns(&self, mx: f64, dy: f64, x0: u32, x1: u32) -> (u32, u32) {
        if !self.banded {
            return (x0, x1);
        }
        // q(dx) = a dx² + 2 b dy dx + c dy² <= cut2 between the roots
        // -b dy / a ± sqrt(a cut2 - det dy²) / a.
        let disc = self.a * self.cut2 - self.det * (dy * dy);
        if disc.is_nan() || disc < 0.0 {
            return (x0, x0);
        }
        let half = disc.sqrt() * self.inv_a;
        // Pixel px's centre is px + 0.5.
        let centre = mx - self.b * dy * self.inv_a - 0.5;
        let slack = BAND_PIXEL_ABS + BAND_PIXEL_REL * (centre.abs() + half);
        let lo = (centre - half - slack).ceil().max(x0 as f64);
        let hi = (centre + half + slack).floor() + 1.0;
        // (Neither end is NaN: max / min with a number return the number.)
        let hi = hi.min(x1 as f64);
        if lo >= hi {
            return (x0, x0);
        }
        (lo as u32, hi as u32)
    }

    /// The offset of column `px`'s centre from the mean, as the reference
    /// forms it: for a wrapping camera (`wrap` > 0) from the mean's nearest
    /// periodic image.
    #[inline(always)]
    fn dx(&self, px: u32, wrap: f64) -> f64 {
        let dx = (px as f64 + 0.5) - self.mx;
        if wrap > 0.0 {
            wrap_offset(dx, wrap)
        } else {
            dx
        }
    }

    /// The columns `[x0, x1)` of a tile by the periodic image of the mean
    /// their offsets are measured from, as `(image x, first, end)`: one run
    /// for a camera that does not wrap (`wrap` 0: the mean itself) or a
    /// tile on one side of the mean's antipode, two for a tile across it
    /// (the offsets grow by one a column and drop by `wrap` there). The
    /// split is found on the reference's own offsets, so each pixel is in
    /// the run of the image it is measured from; the images only place the
    /// row intervals, whose slack covers their rounding.
    #[inline]
    fn runs(&self, wrap: f64, x0: u32, x1: u32) -> ([(f64, u32, u32); 2], usize) {
        if wrap <= 0.0 || x1 <= x0 {
            return ([(self.mx, x0, x1); 2], 1);
        }
        let first = self.dx(x0, wrap);
        let image = (x0 as f64 + 0.5) - first;
        let jumped = |px: u32| self.dx(px, wrap) < first;
        // The antipode is at image + wrap / 2; then settle on the offsets.
        let guess = (image + 0.5 * wrap - 0.5).ceil();
        let mut split = guess.clamp(x0 as f64 + 1.0, x1 as f64) as u32;
        while split > x0 + 1 && jumped(split - 1) {
            split -= 1;
        }
        while split < x1 && !jumped(split) {
            split += 1;
        }
        if split >= x1 {
            return ([(image, x0, x1); 2], 1);
        }
        ([(image, x0, split), (image + wrap, split, x1)], 2)
    }

    /// `q` at (dx, dy), `cdd` being `c dy dy`, as the reference forms it.
    #[inline(always)]
    fn q(&self, dx: f64, dy: f64, cdd: f64) -> f64 {
        self.a * dx * dx + self.two_b * dx * dy + cdd
    }

    /// Whether a pair at `q` is certainly skipped by the reference (q < 0:
    /// alpha 0; q > cut: alpha < MIN_ALPHA).
    #[inline(always)]
    fn skips(&self, q: f64) -> bool {
        q < 0.0 || q > self.cut
    }
}

/// A tile's rectangle of pixels: columns `[x0, x1)`, rows `[y0, y1)`.
#[derive(Debug, Clone, Copy)]
struct TileRect {
    x0: u32,
    x1: u32,
    y0: u32,
    y1: u32,
    /// The camera's period across ([`Camera::wrap`]; 0: none).
    wrap: f64,
}

impl TileRect {
    fn new(cam: &Camera, t: u32) -> TileRect {
        let (tx, ty) = (t % cam.tiles_x(), t / cam.tiles_x());
        TileRect {
            x0: tx * TILE,
            x1: ((tx + 1) * TILE).min(cam.width),
            y0: ty * TILE,
            y1: ((ty + 1) * TILE).min(cam.height),
            wrap: cam.wrap() as f64,
        }
    }

    fn rows(&self) -> usize {
        (self.y1 - self.y0) as usize
    }

    fn cols(&self) -> usize {
        (self.x1 - self.x0) as usize
    }
}

/// Per-task scratch, kept across the tiles a rayon task runs: the tile's
/// records and every pixel's state (index `row * SIDE + column`).
struct Scratch {
    recs: Vec<Rec>,
    t: [f64; PIXELS],
    rgb: [[f64; 3]; PIXELS],
    /// The depth composited (forward), the depth behind (backward).
    dep: [f64; PIXELS],
    last: [u32; PIXELS],
    done: [bool; PIXELS],
    /// Backward: dL/dpixel, dL/dD of the depth loss, the dot of dL/dpixel
    /// with the background plus the depth loss's dL/dT_N, final T.
    v: [[f64; 3]; PIXELS],
    v_d: [f64; PIXELS],
    bg_v: [f64; PIXELS],
    t_final: [f64; PIXELS],
}

impl Scratch {
    fn new() -> Box<Scratch> {
        Box::new(Scratch {
            recs: Vec::new(),
            t: [0.0; PIXELS],
            rgb: [[0.0; 3]; PIXELS],
            dep: [0.0; PIXELS],
            last: [0; PIXELS],
            done: [false; PIXELS],
            v: [[0.0; 3]; PIXELS],
            v_d: [0.0; PIXELS],
            bg_v: [0.0; PIXELS],
            t_final: [0.0; PIXELS],
        })
    }

    fn gather(&mut self, splats: &[Splat2d], ids: &[u32]) {
        self.recs.clear();
        self.recs
            .extend(ids.iter().map(|&g| Rec::new(&splats[g as usize])));
    }
}

/// The forward pass: [`super::splat_raster_fwd::rasterize_reference`]'s
/// output exactly, in parallel over rows of tiles. `bins` as the reference
/// takes them (any binning of `splats` for `cam`).
pub fn rasterize_cpu(
    splats: &[Splat2d],
    bins: &TileBins,
    cam: &Camera,
    background: [f32; 3],
) -> RasterOutput {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut out = RasterOutput {
        image: vec![0.0; 3 * w * h],
        final_transmittance: vec![0.0; w * h],
        depth: vec![0.0; w * h],
        last_contributor: vec![0; w * h],
    };
    if w == 0 || h == 0 {
        return out;
    }
    let band = SIDE * w;
    out.image
        .par_chunks_mut(3 * band)
        .zip(out.final_transmittance.par_chunks_mut(band))
        .zip(out.depth.par_chunks_mut(band))
        .zip(out.last_contributor.par_chunks_mut(band))
        .enumerate()
        .with_max_len(1)
        .for_each_init(
            Scratch::new,
            |sc, (ty, (((image, final_t), depth), last))| {
                for tx in 0..cam.tiles_x() {
                    let t = ty as u32 * cam.tiles_x() + tx;
                    let rect = TileRect::new(cam, t);
                    forward_tile(sc, splats, bins.tile(t as usize), rect);
                    // Rows of this band are image rows y0.., columns absolute.
                    for r in 0..rect.rows() {
                        for col in 0..rect.cols() {
                            let i = r * SIDE + col;
                            let p = r * w + rect.x0 as usize + col;
                            for ch in 0..3 {
                                image[3 * p + ch] =
                                    (sc.rgb[i][ch] + sc.t[i] * background[ch] as f64) as f32;
                            }
                            final_t[p] = sc.t[i] as f32;
                            depth[p] = sc.dep[i] as f32;
                            last[p] = sc.last[i];
                        }
                    }
                }
            },
        );
    out
}

/// Composite one tile into `sc.t`, `sc.rgb` (background not yet added),
/// `sc.dep` and `sc.last`.
fn forward_tile(sc: &mut Scratch, splats: &[Splat2d], ids: &[u32], rect: TileRect) {
    let (rows, cols) = (rect.rows(), rect.cols());
    for r in 0..rows {
        for col in 0..cols {
            let i = r * SIDE + col;
            sc.t[i] = 1.0;
            sc.rgb[i] = [0.0; 3];
            sc.dep[i] = 0.0;
            sc.last[i] = 0;
            sc.done[i] = false;
        }
    }
    if ids.is_empty() {
        return;
    }
    sc.gather(splats, ids);
    let mut alive = [0usize; SIDE];
    alive[..rows].fill(cols);
    let mut remaining = rows * cols;
    let Scratch {
        recs,
        t,
        rgb,
        dep,
        last,
        done,
        ..
    } = sc;
    for (k, s) in recs.iter().enumerate() {
        if remaining == 0 {
            break;
        }
        let (runs, n_runs) = s.runs(rect.wrap, rect.x0, rect.x1);
        for (r, alive_r) in alive.iter_mut().enumerate().take(rows) {
            if *alive_r == 0 {
                continue;
            }
            let y = (rect.y0 + r as u32) as f64 + 0.5;
            let dy = y - s.my;
            let cdd = s.c * dy * dy;
            for &(mx, x0, x1) in &runs[..n_runs] {
                let (lo, hi) = s.columns(mx, dy, x0, x1);
                for px in lo..hi {
                    let i = r * SIDE + (px - rect.x0) as usize;
                    if done[i] {
                        continue;
                    }
                    let dx = s.dx(px, rect.wrap);
                    let q = s.q(dx, dy, cdd);
                    if s.skips(q) {
                        continue;
                    }
                    let alpha = (s.opacity * (-0.5 * q).exp()).min(MAX_ALPHA as f64);
                    if alpha < MIN_ALPHA as f64 {
                        continue;
                    }
                    let t_next = t[i] * (1.0 - alpha);
                    if t_next < MIN_TRANSMITTANCE as f64 {
                        done[i] = true;
                        *alive_r -= 1;
                        remaining -= 1;
                        continue;
                    }
                    for (acc, &colour) in rgb[i].iter_mut().zip(&s.colour) {
                        *acc += colour * alpha * t[i];
                    }
                    dep[i] += s.depth * alpha * t[i];
                    t[i] = t_next;
                    last[i] = k as u32 + 1;
                }
            }
        }
    }
}

/// The backward pass:
/// [`super::splat_raster_bwd::rasterize_backward_reference`]'s gradients
/// exactly. `out` is the forward's output for these bins, `v_depth` the
/// depth loss's (dL/dD, dL/dT_N) per pixel if there is one. Tiles in
/// parallel, each into its own slots; then one ordered sum per Gaussian.
pub fn rasterize_backward_cpu(
    splats: &[Splat2d],
    bins: &TileBins,
    cam: &Camera,
    background: [f32; 3],
    out: &RasterOutput,
    v_image: &[f32],
    v_depth: Option<&[f32]>,
) -> Vec<Splat2dGrad> {
    let tiles = (cam.tiles_x() * cam.tiles_y()) as usize;
    // One 10-f64 slot per tile position, tiles one after another (whatever
    // the bins' own layout).
    let mut slots = vec![[0.0f64; FIELDS]; bins.intersections()];
    let mut pieces: Vec<(usize, &mut [[f64; FIELDS]])> = Vec::with_capacity(tiles);
    let mut rest = slots.as_mut_slice();
    for t in 0..tiles {
        let (head, tail) = std::mem::take(&mut rest).split_at_mut(bins.tile(t).len());
        pieces.push((t, head));
        rest = tail;
    }
    pieces
        .into_par_iter()
        .with_max_len(1)
        .for_each_init(Scratch::new, |sc, (t, acc)| {
            backward_tile(
                sc,
                splats,
                bins.tile(t),
                TileRect::new(cam, t as u32),
                cam.width as usize,
                background,
                out,
                v_image,
                v_depth,
                acc,
            )
        });
    // The reference's order: tiles ascending, positions ascending.
    let mut grads = vec![[0.0f64; FIELDS]; splats.len()];
    let mut at = 0;
    for t in 0..tiles {
        for &g in bins.tile(t) {
            let a = &slots[at];
            let gg = &mut grads[g as usize];
            for f in 0..FIELDS {
                gg[f] += a[f];
            }
            at += 1;
        }
    }
    grads.iter().map(to_grad).collect::<Vec<Splat2dGrad>>()
}

/// One tile's per-position sums of the pixels' terms, in pixel order, into
/// `acc` (one slot per position of `ids`).
#[allow(clippy::too_many_arguments)]
fn backward_tile(
    sc: &mut Scratch,
    splats: &[Splat2d],
    ids: &[u32],
    rect: TileRect,
    width: usize,
    background: [f32; 3],
    out: &RasterOutput,
    v_image: &[f32],
    v_depth: Option<&[f32]>,
    acc: &mut [[f64; FIELDS]],
) {
    if ids.is_empty() {
        return;
    }
    let (rows, cols) = (rect.rows(), rect.cols());
    // The last position any pixel of a row (of the tile) composited.
    let mut row_last = [0usize; SIDE];
    let mut tile_last = 0usize;
    for (r, row_last_r) in row_last.iter_mut().enumerate().take(rows) {
        for col in 0..cols {
            let i = r * SIDE + col;
            let p = (rect.y0 as usize + r) * width + rect.x0 as usize + col;
            let v = [0, 1, 2].map(|c| v_image[3 * p + c] as f64);
            let v_d = v_depth_at(v_depth, p);
            sc.v[i] = v;
            sc.v_d[i] = v_d[0];
            sc.bg_v[i] = (0..3).map(|c| background[c] as f64 * v[c]).sum::<f64>() + v_d[1];
            sc.t_final[i] = out.final_transmittance[p] as f64;
            sc.t[i] = sc.t_final[i];
            sc.rgb[i] = [0.0; 3];
            sc.dep[i] = 0.0;
            let l = (out.last_contributor[p] as usize).min(ids.len());
            sc.last[i] = l as u32;
            *row_last_r = (*row_last_r).max(l);
        }
        tile_last = tile_last.max(*row_last_r);
    }
    if tile_last == 0 {
        return;
    }
    sc.recs.clear();
    sc.recs.extend(
        ids[..tile_last]
            .iter()
            .map(|&g| Rec::new(&splats[g as usize])),
    );
    let Scratch {
        recs,
        t,
        rgb: behind,
        dep: behind_d,
        last,
        v,
        v_d,
        bg_v,
        t_final,
        ..
    } = sc;
    for k in (0..tile_last).rev() {
        let s = &recs[k];
        let mut sum = [0.0f64; FIELDS];
        let (runs, n_runs) = s.runs(rect.wrap, rect.x0, rect.x1);
        for (r, &row_last_r) in row_last.iter().enumerate().take(rows) {
            if k >= row_last_r {
                continue;
            }
            let y = (rect.y0 + r as u32) as f64 + 0.5;
            let dy = y - s.my;
            let cdd = s.c * dy * dy;
            // The row's pixels in ascending order (the reference's summing
            // order), run by run.
            let pixels = runs[..n_runs].iter().flat_map(|&(mx, x0, x1)| {
                let (lo, hi) = s.columns(mx, dy, x0, x1);
                lo..hi
            });
            for px in pixels {
                let i = r * SIDE + (px - rect.x0) as usize;
                if k >= last[i] as usize {
                    continue;
                }
                let dx = s.dx(px, rect.wrap);
                let q = s.q(dx, dy, cdd);
                if s.skips(q) {
                    continue;
                }
                let falloff = (-0.5 * q).exp();
                let raw = s.opacity * falloff;
                let alpha = raw.min(MAX_ALPHA as f64);
                if alpha < MIN_ALPHA as f64 {
                    continue;
                }
                // From here the reference's pixel_terms, term for term.
                let (a, b, c) = (s.a, s.b, s.c);
                let one_minus = 1.0 - alpha;
                t[i] /= one_minus;
                let ti = t[i];
                let rgb = s.colour;
                let vi = v[i];
                let bh = &mut behind[i];
                let v_alpha = ti
                    * ((0..3).map(|ch| (rgb[ch] - bh[ch]) * vi[ch]).sum::<f64>()
                        + (s.depth - behind_d[i]) * v_d[i])
                    - t_final[i] * bg_v[i] / one_minus;
                for ch in 0..3 {
                    bh[ch] = alpha * rgb[ch] + one_minus * bh[ch];
                }
                behind_d[i] = alpha * s.depth + one_minus * behind_d[i];
                let mut g = [0.0f64; FIELDS];
                for ch in 0..3 {
                    g[5 + ch] = alpha * ti * vi[ch];
                }
                g[9] = alpha * ti * v_d[i];
                if raw <= MAX_ALPHA as f64 {
                    g[8] = falloff * v_alpha;
                    let v_q = -0.5 * raw * v_alpha;
                    g[0] = -2.0 * v_q * (a * dx + b * dy);
                    g[1] = -2.0 * v_q * (b * dx + c * dy);
                    g[2] = v_q * dx * dx;
                    g[3] = 2.0 * v_q * dx * dy;
                    g[4] = v_q * dy * dy;
                }
                for f in 0..FIELDS {
                    sum[f] += g[f];
                }
            }
        }
        acc[k] = sum;
    }
}
