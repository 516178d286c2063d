//! The ±180° seam of the equirectangular camera in tile binning and
//! rasterization: the image is periodic across, so a splat straddling the
//! seam is drawn on both sides of it, and gets its gradient from both.
//!
//! - Turning the scene about the camera's vertical axis by k pixels'
//!   worth of longitude, so that a Gaussian just left of +180° lands just
//!   right of -180°, shifts the rendered panorama by k columns, circularly
//!   (the full projection and rasterization, on the CPU and the GPU).
//! - A Gaussian exactly on the seam lights columns 0 and W - 1 alike.
//! - On 2D splats at quarter-pixel means, moving every mean by whole
//!   columns (modulo W) rolls the image by as many, bit for bit on the CPU,
//!   and rolls dL/dimage's gradient with it.
//! - The backward's mean gradient through the seam against central
//!   differences of the CPU reference's f64 loss.
//! - The fast CPU binning and rasterization are the references' bits on
//!   equirectangular scenes (seam, bands, poles, partial tile columns, an
//!   image narrower than a tile).
//!
//! The GPU against the references case by case is `tests/conformance.rs`
//! (the `ERP` cases of splat_intersect, splat_raster_fwd and
//! splat_raster_bwd).

#![allow(clippy::needless_range_loop)] // per-axis checks read best indexed

mod common;

use omnisplat::gpu::Compute;
use omnisplat::kernels::conformance::random_words;
use omnisplat::kernels::splat_intersect::{bin_reference, cases, tile_box};
use omnisplat::kernels::splat_intersect_cpu::bin_cpu;
use omnisplat::kernels::splat_project_fwd::project;
use omnisplat::kernels::splat_raster_bwd::{rasterize_backward, rasterize_backward_reference_f64};
use omnisplat::kernels::splat_raster_cpu::{rasterize_backward_cpu, rasterize_cpu};
use omnisplat::kernels::splat_raster_fwd::{
    alpha_at_wrapped, rasterize, rasterize_reference, rasterize_reference_f64,
};
use omnisplat::splat::math::SH_C0;
use omnisplat::splat::types::{Camera, Gaussians, Splat2d, Splat2dGrad, MIN_ALPHA, SH_REST};

const IDENTITY: [[f32; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
const BG: [f32; 3] = [0.1, 0.2, 0.3];

/// The camera-from-world rotation that turns longitudes by `a` (radians):
/// a point at θ = atan2(x, z) is seen at θ + a.
fn turn(a: f64) -> [[f32; 3]; 3] {
    let (s, c) = (a.sin() as f32, a.cos() as f32);
    [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
}

/// One anisotropic, rotated Gaussian at longitude `lon`, latitude `lat`,
/// distance `r`, of colour (0.9, 0.5, 0.1) and opacity sigmoid(1.5).
fn gaussian(lon: f64, lat: f64, r: f64, scales: [f32; 3]) -> Gaussians {
    let mean = [
        (r * lat.cos() * lon.sin()) as f32,
        (-r * lat.sin()) as f32,
        (r * lat.cos() * lon.cos()) as f32,
    ];
    let colour = [0.9f32, 0.5, 0.1];
    Gaussians {
        means: vec![mean],
        log_scales: vec![scales.map(f32::ln)],
        quats: vec![[0.9, 0.2, -0.3, 0.25]],
        opacity_logits: vec![1.5],
        sh_dc: vec![colour.map(|c| (c - 0.5) / SH_C0 as f32)],
        sh_rest: vec![0.0; SH_REST],
    }
}

fn pixel(image: &[f32], w: usize, x: usize, y: usize) -> [f32; 3] {
    let o = 3 * (y * w + x);
    [image[o], image[o + 1], image[o + 2]]
}

/// The largest difference between `b` and `a` rolled right by `k` columns.
fn roll_difference(a: &[f32], b: &[f32], w: usize, h: usize, k: usize) -> f32 {
    let mut worst = 0.0f32;
    for y in 0..h {
        for x in 0..w {
            let pa = pixel(a, w, (x + w - k) % w, y);
            let pb = pixel(b, w, x, y);
            for c in 0..3 {
                worst = worst.max((pa[c] - pb[c]).abs());
            }
        }
    }
    worst
}

/// How far from the background a pixel is (its largest channel's change).
fn lit(image: &[f32], w: usize, x: usize, y: usize) -> f32 {
    let p = pixel(image, w, x, y);
    (0..3).map(|c| (p[c] - BG[c]).abs()).fold(0.0, f32::max)
}

/// A Gaussian just left of +180° (its mean 1.5 columns left of the seam)
/// and the scene turned by 3 columns' worth of longitude, which puts it
/// 1.5 columns right of -180°: the second panorama is the first rolled
/// right by 3 columns. Both straddle the seam (lit on both sides of it),
/// so without the wrap each would miss the part beyond the seam and the
/// roll would not hold. W = 96 (6 tiles across), on every device.
#[test]
fn turning_the_scene_across_the_seam_rolls_the_panorama() {
    let h = 48u32;
    let (w, hu) = (2 * h as usize, h as usize);
    let col = 2.0 * std::f64::consts::PI / w as f64;
    let g = gaussian(std::f64::consts::PI - 1.5 * col, 0.15, 4.0, [0.9, 0.5, 0.7]);
    let before = Camera::equirect(h, IDENTITY, [0.0; 3]);
    let after = Camera::equirect(h, turn(3.0 * col), [0.0; 3]);
    for compute in common::all_devices("seam roll") {
        let name = compute.device_name();
        let s0 = project(&compute, &g, &before, 0).unwrap();
        let s1 = project(&compute, &g, &after, 0).unwrap();
        assert!(
            (s0[0].mean[0] - (w as f32 - 1.5)).abs() < 1e-3 && (s1[0].mean[0] - 1.5).abs() < 1e-3,
            "{name}: means {:?} {:?}",
            s0[0].mean,
            s1[0].mean
        );
        // Wide enough to reach well across the seam either way.
        assert!(s0[0].extent[0] > 6.0, "{name}: {:?}", s0[0]);
        let a = rasterize(&compute, &s0, &before, BG).unwrap();
        let b = rasterize(&compute, &s1, &after, BG).unwrap();
        let row = s0[0].mean[1] as usize;
        for (image, what) in [(&a.image, "before"), (&b.image, "after")] {
            for x in [0, 1, w - 1, w - 2] {
                assert!(
                    lit(image, w, x, row) > 0.05,
                    "{name} {what}: column {x} of row {row} is {:?}",
                    pixel(image, w, x, row)
                );
            }
            // Far from the Gaussian (the antipode): background.
            assert!(lit(image, w, w / 2, row) < 1e-6, "{name} {what}");
        }
        let d = roll_difference(&a.image, &b.image, w, hu, 3);
        assert!(
            d < 2e-4,
            "{name}: the turned panorama is off the roll by {d}"
        );
        let t = roll_difference(
            &a.final_transmittance
                .iter()
                .flat_map(|&t| [t; 3])
                .collect::<Vec<_>>(),
            &b.final_transmittance
                .iter()
                .flat_map(|&t| [t; 3])
                .collect::<Vec<_>>(),
            w,
            hu,
            3,
        );
        assert!(t < 2e-4, "{name}: transmittance off the roll by {t}");
    }
}

/// A Gaussian exactly behind the camera, on the equator: its mean is on
/// the seam (x = 0, or the f32 just below W), so columns 0 and W - 1
/// (centres 0.5 either side of it) are lit alike, and so are columns 1 and
/// W - 2. Without the wrap one side would be background. On every device.
#[test]
fn a_gaussian_on_the_seam_lights_both_edge_columns_alike() {
    let h = 40u32;
    let w = 2 * h as usize;
    let cam = Camera::equirect(h, IDENTITY, [0.0; 3]);
    let g = gaussian(std::f64::consts::PI, 0.0, 3.0, [0.2, 0.2, 0.2]);
    for compute in common::all_devices("seam symmetry") {
        let name = compute.device_name();
        let s = project(&compute, &g, &cam, 0).unwrap();
        let mx = s[0].mean[0];
        assert!(mx < 1e-4 || mx > w as f32 - 1e-4, "{name}: {:?}", s[0]);
        let out = rasterize(&compute, &s, &cam, BG).unwrap();
        let mut brightest = 0.0f32;
        for y in 0..h as usize {
            for (l, r) in [(0, w - 1), (1, w - 2)] {
                let (pl, pr) = (pixel(&out.image, w, l, y), pixel(&out.image, w, r, y));
                for c in 0..3 {
                    assert!(
                        (pl[c] - pr[c]).abs() < 3e-5,
                        "{name}: row {y}: column {l} {pl:?}, column {r} {pr:?}"
                    );
                }
            }
            brightest = brightest.max(lit(&out.image, w, 0, y));
        }
        assert!(brightest > 0.3, "{name}: the seam is dark ({brightest})");
    }
}

/// Hand-made splats on a W-periodic image at quarter-pixel means (so
/// moving them by whole columns is exact): one straddling the seam from
/// the left, one from the right, one exactly on it, a tilted band half the
/// panorama wide, a polar one reaching all around, and a small one away
/// from the seam.
fn seam_splats(w: f32, h: f32) -> Vec<Splat2d> {
    let s = cases::splat;
    vec![
        s(
            [w - 1.25, 0.5 * h],
            [3.0, 2.0],
            0.4,
            2.0,
            [0.9, 0.2, 0.1],
            0.8,
        ),
        s(
            [2.75, 0.5 * h + 3.25],
            [2.5, 4.0],
            -0.6,
            1.5,
            [0.1, 0.8, 0.3],
            0.7,
        ),
        s([0.0, 0.25 * h], [1.5, 1.5], 0.0, 3.0, [0.2, 0.3, 0.9], 0.9),
        s(
            [0.75 * w, 0.75 * h],
            [0.5 * w, 2.0],
            0.3,
            4.0,
            [0.6, 0.6, 0.2],
            0.5,
        ),
        s(
            [0.25 * w + 0.5, 1.25],
            [w, 1.5],
            0.1,
            2.5,
            [0.5, 0.1, 0.7],
            0.6,
        ),
        s(
            [0.5 * w + 0.25, 0.5 * h],
            [1.0, 1.0],
            0.0,
            1.0,
            [0.3, 0.3, 0.3],
            0.95,
        ),
    ]
}

/// `splats` with every mean moved right by `k` columns, modulo `w`.
fn moved(splats: &[Splat2d], k: f32, w: f32) -> Vec<Splat2d> {
    splats
        .iter()
        .map(|s| {
            let mut s = *s;
            s.mean[0] += k;
            if s.mean[0] >= w {
                s.mean[0] -= w;
            }
            s
        })
        .collect()
}

/// A deterministic dL/dimage in [-1, 1].
fn v_image(cam: &Camera, seed: u64) -> Vec<f32> {
    random_words(3 * cam.pixels() as u64, seed)
        .iter()
        .map(|&x| (x >> 8) as f32 / (1u32 << 23) as f32 - 1.0)
        .collect()
}

/// `v` (interleaved RGB of a w-wide image) rolled right by `k` columns.
fn roll(v: &[f32], w: usize, k: usize) -> Vec<f32> {
    let h = v.len() / (3 * w);
    let mut out = vec![0.0; v.len()];
    for y in 0..h {
        for x in 0..w {
            let (from, to) = (3 * (y * w + x), 3 * (y * w + (x + k) % w));
            out[to..to + 3].copy_from_slice(&v[from..from + 3]);
        }
    }
    out
}

fn fields(g: &Splat2dGrad) -> [f32; 10] {
    bytemuck::cast(*g)
}

/// Moving every 2D splat by k whole columns around the seam rolls the
/// image by k, exactly on the CPU (every pixel's offsets are the same
/// numbers, composited in the same order); and rolling dL/dimage with it
/// leaves every gradient as it was (up to the order of the per-tile sums).
/// For several k, on a width that is not a multiple of the tile (the seam
/// beside a partial tile column) and one that is. The GPU within f32.
#[test]
fn moving_splats_around_the_seam_rolls_image_and_gradients() {
    for h in [36u32, 48] {
        let cam = Camera::equirect(h, IDENTITY, [0.0; 3]);
        let (w, hf) = (cam.width as usize, h as f32);
        let base = seam_splats(w as f32, hf);
        let v = v_image(&cam, 11);
        for compute in common::all_devices("seam move") {
            let name = compute.device_name();
            let out0 = rasterize(&compute, &base, &cam, BG).unwrap();
            let g0 = rasterize_backward(&compute, &base, &cam, BG, &v, None).unwrap();
            let mut scale = [0.0f32; 10];
            for g in &g0 {
                for (s, x) in scale.iter_mut().zip(fields(g)) {
                    *s = s.max(x.abs());
                }
            }
            assert!(scale[0] > 0.0 && scale[1] > 0.0, "{name}: no mean gradient");
            for k in [1usize, 3, 17, w - 2] {
                let s = moved(&base, k as f32, w as f32);
                let out = rasterize(&compute, &s, &cam, BG).unwrap();
                let gpu = matches!(compute, Compute::Gpu(_));
                let d = roll_difference(&out0.image, &out.image, w, h as usize, k);
                if gpu {
                    assert!(d < 1e-5, "{name} h {h} k {k}: image off the roll by {d}");
                } else {
                    assert_eq!(
                        roll(&out0.image, w, k),
                        out.image,
                        "{name} h {h} k {k}: image"
                    );
                }
                let g = rasterize_backward(&compute, &s, &cam, BG, &roll(&v, w, k), None).unwrap();
                // The CPU sums in f64 in another order, then rounds: an
                // ulp or two of f32; the GPU's f32 sums by another tree.
                let (rel, abs) = if gpu { (1e-3, 1e-4) } else { (3e-7, 1e-9) };
                for (i, (a, b)) in g0.iter().zip(&g).enumerate() {
                    let (a, b) = (fields(a), fields(b));
                    for f in 0..10 {
                        assert!(
                            (a[f] - b[f]).abs() <= rel * a[f].abs() + abs * scale[f],
                            "{name} h {h} k {k}: splat {i} field {f}: {} vs {}",
                            a[f],
                            b[f]
                        );
                    }
                }
            }
        }
    }
}

/// dL/dmean through the seam against central differences of the CPU
/// reference's f64 loss `Σ v · image` (rebinned at every step): splats
/// straddling the seam from both sides, one a hair left of it whose steps
/// cross it (mean x past W: the kernels take any mean), all overlapping.
/// dL/dimage is zero where some splat's alpha is near MIN_ALPHA, whose
/// skip is a step a small move can cross (the gradient ignores it). Both
/// the fast CPU path and the GPU give the gradient.
#[test]
fn mean_gradient_through_the_seam_matches_central_differences() {
    let h = 24u32;
    let cam = Camera::equirect(h, IDENTITY, [0.0; 3]);
    let (w, hf) = (cam.width as f32, h as f32);
    let sp = cases::splat;
    let splats = vec![
        sp(
            [w - 1.5, 0.5 * hf],
            [2.5, 2.0],
            0.5,
            2.0,
            [0.9, 0.2, 0.1],
            0.7,
        ),
        sp(
            [1.2, 0.5 * hf + 1.0],
            [2.0, 3.0],
            -0.4,
            1.0,
            [0.1, 0.8, 0.3],
            0.6,
        ),
        sp(
            [w - 0.0005, 0.5 * hf - 2.0],
            [1.8, 1.6],
            0.2,
            3.0,
            [0.2, 0.3, 0.9],
            0.8,
        ),
    ];
    let wrap = cam.wrap() as f64;
    let near_cut = |x: f64, y: f64, s: &[Splat2d]| {
        s.iter().any(|s| {
            let a = alpha_at_wrapped(s, x, y, wrap);
            a > 0.5 * MIN_ALPHA as f64 && a < 2.0 * MIN_ALPHA as f64
        })
    };
    let mut v = v_image(&cam, 5);
    let mut zeroed = 0;
    for p in 0..cam.pixels() {
        let (x, y) = (
            (p % cam.width as usize) as f64 + 0.5,
            (p / cam.width as usize) as f64 + 0.5,
        );
        if near_cut(x, y, &splats) {
            v[3 * p..3 * p + 3].fill(0.0);
            zeroed += 1;
        }
    }
    assert!(zeroed < cam.pixels() / 4, "{zeroed} pixels zeroed");
    let loss = |s: &[Splat2d]| -> f64 {
        let bins = bin_reference(s, &cam);
        let img = rasterize_reference_f64(s, &bins, &cam, BG).image;
        img.iter().zip(&v).map(|(a, &b)| a * b as f64).sum()
    };
    let bins = bin_reference(&splats, &cam);
    let out = rasterize_reference(&splats, &bins, &cam, BG);
    let want = rasterize_backward_reference_f64(&splats, &bins, &cam, BG, &out, &v, None);
    let devices = common::all_devices("seam gradient");
    let got: Vec<(String, Vec<Splat2dGrad>)> = devices
        .iter()
        .map(|c| {
            (
                c.device_name(),
                rasterize_backward(c, &splats, &cam, BG, &v, None).unwrap(),
            )
        })
        .collect();
    let scale = want
        .iter()
        .flat_map(|g| [g[0].abs(), g[1].abs()])
        .fold(0.0, f64::max);
    for i in 0..splats.len() {
        for axis in 0..2 {
            let step = 1e-3f32;
            let (mut lo, mut hi) = (splats.clone(), splats.clone());
            hi[i].mean[axis] += step;
            lo[i].mean[axis] -= step;
            let dm = hi[i].mean[axis] as f64 - lo[i].mean[axis] as f64;
            let fd = (loss(&hi) - loss(&lo)) / dm;
            let an = want[i][axis];
            assert!(fd.abs() > 1e-2, "splat {i} axis {axis}: vacuous ({fd})");
            assert!(
                (fd - an).abs() <= 1e-4 * fd.abs() + 1e-6,
                "splat {i} axis {axis}: reference {an} vs differences {fd}"
            );
            for (name, g) in &got {
                let x = g[i].mean[axis] as f64;
                assert!(
                    (x - an).abs() <= 1e-3 * an.abs() + 1e-4 * scale,
                    "{name}: splat {i} axis {axis}: {x} vs reference {an}"
                );
            }
        }
    }
    // The third splat's steps cross the seam: x + step is past W.
    assert!(splats[2].mean[0] + 1e-3 > w);
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The fast CPU paths are the references' bits on equirectangular scenes:
/// the conformance `seam`, `random` and `extremes` splats on images whose
/// width is and is not a multiple of the tile, and narrower than a tile;
/// every scene has splats binned across the seam (but the narrowest,
/// whose one tile column is every column) and wrapped tile boxes.
#[test]
fn fast_cpu_paths_are_the_references_on_erp_scenes() {
    for (data, h, n, seed) in [
        ("seam", 64u32, 600u64, 1u64),
        ("seam", 37, 500, 2),
        ("random", 40, 700, 3),
        ("extremes", 50, 400, 4),
        ("seam", 7, 200, 5),
    ] {
        let cam = Camera::equirect(h, IDENTITY, [0.0; 3]);
        let what = format!("{data} on {}x{h}", cam.width);
        let splats = cases::splats(data, n, cam.width, h, seed).unwrap();
        if cam.tiles_x() > 1 {
            assert!(
                cases::seam_crossings(&splats, &cam) > 0,
                "{what}: no crossing"
            );
            let wrapped = splats
                .iter()
                .filter_map(|s| tile_box(s, &cam))
                .filter(|b| b[0] + b[2] > cam.tiles_x())
                .count();
            assert!(wrapped > 0, "{what}: no wrapped tile box");
        }
        let bins = bin_reference(&splats, &cam);
        assert_eq!(bin_cpu(&splats, &cam), bins, "{what}: bins");
        let want = rasterize_reference(&splats, &bins, &cam, BG);
        let got = rasterize_cpu(&splats, &bins, &cam, BG);
        assert!(bits(&got.image) == bits(&want.image), "{what}: image");
        assert!(
            bits(&got.final_transmittance) == bits(&want.final_transmittance),
            "{what}: transmittance"
        );
        assert_eq!(got.last_contributor, want.last_contributor, "{what}");
        let v = v_image(&cam, seed);
        let want_g = omnisplat::kernels::splat_raster_bwd::rasterize_backward_reference(
            &splats, &bins, &cam, BG, &want, &v, None,
        );
        let got_g = rasterize_backward_cpu(&splats, &bins, &cam, BG, &want, &v, None);
        let gb = |g: &[Splat2dGrad]| bits(bytemuck::cast_slice::<Splat2dGrad, f32>(g));
        assert!(gb(&got_g) == gb(&want_g), "{what}: gradients");
        let lit_px = want.last_contributor.iter().filter(|&&l| l > 0).count();
        assert!(lit_px > cam.pixels() / 4, "{what}: {lit_px} pixels lit");
    }
}

/// The binning's wrapped boxes and tile lists on a small example: a splat
/// reaching 5 pixels either side of column 1 on a 74-wide image (tiles of
/// columns 0-15, ..., 64-73) has the box from tile column 4 around to
/// column 0 and is binned to both; one reaching all around (2 extent >= W)
/// covers every column; a pinhole camera of the same size keeps the plain
/// box.
#[test]
fn wrapped_tile_boxes() {
    let cam = Camera::equirect(37, IDENTITY, [0.0; 3]);
    assert_eq!((cam.width, cam.tiles_x(), cam.tiles_y()), (74, 5, 3));
    let mut s = cases::splat([1.0, 20.0], [1.5, 1.5], 0.0, 1.0, [0.5; 3], 0.9);
    s.extent = [5.0, 5.0];
    // Pixels -4..=6: 70..=73 (tile 4) and 0..=6 (tile 0); rows 15..=25: tiles 0, 1.
    assert_eq!(tile_box(&s, &cam), Some([4, 0, 2, 2]));
    let tiles = omnisplat::kernels::splat_intersect::tiles_of(&s, &cam);
    assert_eq!(tiles, vec![4, 0, 9, 5]);
    let mut band = s;
    band.extent[0] = 37.0;
    assert_eq!(tile_box(&band, &cam), Some([0, 0, 5, 2]));
    let mut right = s;
    right.mean[0] = 72.5; // pixels 67..=77: 67..=73 (tile 4), 0..=3 (tile 0)
    assert_eq!(tile_box(&right, &cam), Some([4, 0, 2, 2]));
    let mut inside = s;
    inside.mean[0] = 40.0; // pixels 35..=45: tiles 2
    assert_eq!(tile_box(&inside, &cam), Some([2, 0, 1, 2]));
    let pinhole = cases::camera(74, 37);
    assert_eq!(tile_box(&s, &pinhole), Some([0, 0, 1, 2]));
    assert_eq!(
        omnisplat::kernels::splat_intersect::tiles_of(&s, &pinhole),
        vec![0, 5]
    );
}
