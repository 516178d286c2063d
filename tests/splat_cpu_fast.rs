//! The fast CPU paths of 3DGS training return exactly what the plain
//! references return: tile binning (`bin_cpu` vs `bin_reference`: the same
//! tile lists in the same depth order, ties included), forward
//! rasterization (`rasterize_cpu`: image, final transmittance and last
//! contributor) and backward rasterization (`rasterize_backward_cpu`: every
//! gradient). "Exactly" is bit for bit: the fast paths form every number
//! with the reference's operations in the reference's order, so this is
//! stricter than the 1e-5 / 1e-4 the task asks for and catches any dropped
//! or reordered term. They are also the same bits on 1, 2 and 4 threads.
//!
//! Scenes: the random, extreme and deep-stack splats of the kernels'
//! conformance cases at image sizes that are and are not multiples of the
//! tile, hand-made near-degenerate conics and splats on tile borders, the
//! empty scene and one Gaussian, and whole projections of random Gaussians
//! around a camera (some behind it, some at the frustum's edge).
//!
//! `timing` (ignored) prints the per-call and per-step speed-up.

use omnisplat::kernels::conformance::random_words;
use omnisplat::kernels::splat_intersect::{bin_reference, cases};
use omnisplat::kernels::splat_intersect_cpu::bin_cpu;
use omnisplat::kernels::splat_raster_bwd::rasterize_backward_reference;
use omnisplat::kernels::splat_raster_cpu::{rasterize_backward_cpu, rasterize_cpu};
use omnisplat::kernels::splat_raster_fwd::rasterize_reference;
use omnisplat::splat::types::{Camera, Gaussians, RasterOutput, Splat2d, Splat2dGrad, SH_REST};

const BG: [f32; 3] = [0.2, 0.5, 0.8];

/// The first pixel where two forward outputs differ in any bit.
fn first_raster_difference(got: &RasterOutput, want: &RasterOutput) -> Option<String> {
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    if got.image.len() != want.image.len()
        || got.final_transmittance.len() != want.final_transmittance.len()
        || got.last_contributor.len() != want.last_contributor.len()
    {
        return Some("output sizes differ".into());
    }
    let (gi, wi) = (bits(&got.image), bits(&want.image));
    let (gt, wt) = (
        bits(&got.final_transmittance),
        bits(&want.final_transmittance),
    );
    (0..want.final_transmittance.len())
        .find(|&p| {
            gi[3 * p..3 * p + 3] != wi[3 * p..3 * p + 3]
                || gt[p] != wt[p]
                || got.last_contributor[p] != want.last_contributor[p]
        })
        .map(|p| {
            format!(
                "pixel {p}: rgb {:?} vs {:?}, T {} vs {}, last {} vs {}",
                &got.image[3 * p..3 * p + 3],
                &want.image[3 * p..3 * p + 3],
                got.final_transmittance[p],
                want.final_transmittance[p],
                got.last_contributor[p],
                want.last_contributor[p]
            )
        })
}

fn grad_bits(g: &[Splat2dGrad]) -> Vec<u32> {
    bytemuck::cast_slice::<Splat2dGrad, f32>(g)
        .iter()
        .map(|x| x.to_bits())
        .collect()
}

/// Bins, forward and backward of the fast paths against the references,
/// bit for bit; returns the number of pixels with a contributor (so a
/// case can check it is not vacuous).
fn assert_scene(what: &str, splats: &[Splat2d], cam: &Camera) -> usize {
    let bins = bin_reference(splats, cam);
    assert_eq!(bin_cpu(splats, cam), bins, "{what}: bins");
    let want = rasterize_reference(splats, &bins, cam, BG);
    let got = rasterize_cpu(splats, &bins, cam, BG);
    if let Some(d) = first_raster_difference(&got, &want) {
        panic!("{what}: forward differs from the reference at {d}");
    }
    let v = cases_v_image(cam, splats.len() as u64);
    let want_g = rasterize_backward_reference(splats, &bins, cam, BG, &want, &v);
    let got_g = rasterize_backward_cpu(splats, &bins, cam, BG, &want, &v);
    assert_eq!(got_g.len(), splats.len(), "{what}: gradient count");
    let (gb, wb) = (grad_bits(&got_g), grad_bits(&want_g));
    if let Some(i) = (0..gb.len()).find(|&i| gb[i] != wb[i]) {
        panic!(
            "{what}: backward differs at splat {} field {}: {:?} vs reference {:?}",
            i / 9,
            i % 9,
            got_g[i / 9],
            want_g[i / 9]
        );
    }
    want.last_contributor.iter().filter(|&&l| l > 0).count()
}

/// A deterministic dL/dimage in [-1, 1].
fn cases_v_image(cam: &Camera, seed: u64) -> Vec<f32> {
    random_words(3 * cam.pixels() as u64, seed ^ 0x5EED)
        .iter()
        .map(|&w| (w >> 8) as f32 / (1u32 << 23) as f32 - 1.0)
        .collect()
}

#[test]
fn conformance_scenes_equal_the_reference_bit_for_bit() {
    let sizes = [(37, 23), (64, 48), (97, 61), (16, 16), (1, 1), (130, 5)];
    for (k, &(w, h)) in sizes.iter().enumerate() {
        let cam = cases::camera(w, h);
        for (data, n) in [("random", 400), ("extremes", 240), ("stack", 120)] {
            let splats = cases::splats(data, n, w, h, 11 + k as u64).unwrap();
            assert_scene(&format!("{data} {n} on {w}x{h}"), &splats, &cam);
        }
    }
    // Enough that compositing stops early in many pixels (the deep stack).
    let cam = cases::camera(80, 72);
    let splats = cases::splats("stack", 600, 80, 72, 3).unwrap();
    let bins = bin_reference(&splats, &cam);
    let out = rasterize_reference(&splats, &bins, &cam, BG);
    let stopped = (0..cam.pixels())
        .filter(|&p| (out.last_contributor[p] as usize) < bins.intersections() / 20)
        .count();
    assert!(stopped > cam.pixels() / 2, "only {stopped} pixels stop early");
    assert_scene("deep stack", &splats, &cam);
}

/// Conics from round to needle-thin (correlations up to 1 - 1e-9, where
/// the fast path's row intervals give way to testing every pixel), one
/// that is not positive definite, sub-pixel and huge ones, and means on
/// tile borders and pixel centres.
#[test]
fn degenerate_conics_and_tile_borders_equal_the_reference() {
    let (w, h) = (50, 40);
    let cam = cases::camera(w, h);
    let words = random_words(4000, 21);
    let u = |k: usize| (words[k % words.len()] >> 8) as f32 / (1u32 << 24) as f32;
    let mut splats = Vec::new();
    let rhos = [0.0, 0.5, 0.99, 0.9999, 0.999_999, 0.999_999_9, -0.999_999_9];
    let mut k = 0;
    for (ri, &rho) in rhos.iter().enumerate() {
        for j in 0..12 {
            let mean = if j % 3 == 0 {
                // On a tile corner, an edge, or a pixel centre.
                [16.0 * (1 + j % 3) as f32, 16.0 + 0.5 * (j % 2) as f32]
            } else {
                [u(k) * w as f32, u(k + 1) * h as f32]
            };
            let sigma = [0.2 + 8.0 * u(k + 2), 0.2 + 8.0 * u(k + 3)];
            let depth = 1.0 + (ri * 12 + j) as f32 * 0.25;
            let colour = [u(k + 4), u(k + 5), u(k + 6)];
            let opacity = 0.1 + 0.89 * u(k + 7);
            splats.push(cases::splat(mean, sigma, rho as f32, depth, colour, opacity));
            k += 8;
        }
    }
    // Conics written directly: b² = ac exactly (singular), b² > ac (not
    // positive definite: q < 0 in places), a huge a (sub-pixel in x),
    // opacity at MIN_ALPHA and at 1, a splat centred exactly on a pixel
    // centre at opacity 1 (alpha clamped to MAX_ALPHA there).
    let raw = |mean: [f32; 2], conic: [f32; 3], opacity: f32, depth: f32| Splat2d {
        mean,
        conic,
        depth,
        colour: [0.9, 0.3, 0.1],
        opacity,
        extent: [12.0, 12.0],
    };
    splats.push(raw([20.0, 20.0], [0.25, 0.5, 1.0], 0.8, 0.5));
    splats.push(raw([30.5, 10.5], [0.2, 0.3, 0.2], 0.6, 0.6));
    splats.push(raw([8.5, 30.5], [1e4, 0.0, 0.05], 0.9, 0.7));
    splats.push(raw([40.0, 30.0], [0.3, -0.1, 0.3], 1.0 / 255.0, 0.8));
    splats.push(raw([24.5, 24.5], [0.5, 0.0, 0.5], 1.0, 0.9));
    splats.push(raw([16.0, 32.0], [1e-6, 0.0, 1e-6], 0.3, 1.1));
    let covered = assert_scene("degenerate", &splats, &cam);
    assert!(covered > cam.pixels() / 2, "only {covered} pixels covered");
}

#[test]
fn empty_scenes_and_one_gaussian() {
    let cam = cases::camera(33, 17);
    let empty = rasterize_cpu(&[], &bin_cpu(&[], &cam), &cam, BG);
    assert!(empty.final_transmittance.iter().all(|&t| t == 1.0));
    assert!(empty.last_contributor.iter().all(|&l| l == 0));
    assert!(empty
        .image
        .chunks_exact(3)
        .all(|p| p == BG.as_slice()));
    assert_scene("empty", &[], &cam);
    assert_scene("all culled", &[Splat2d::default(); 5], &cam);
    let one = cases::splat([10.5, 8.5], [2.0, 1.5], 0.3, 2.0, [1.0, 0.0, 0.5], 0.7);
    assert!(assert_scene("one", &[one], &cam) > 20);
    // At its mean the one splat composites alpha = 0.7 over the background.
    let out = rasterize_cpu(&[one], &bin_cpu(&[one], &cam), &cam, BG);
    let p = 8 * 33 + 10;
    for c in 0..3 {
        let want = 0.7 * one.colour[c] + 0.3 * BG[c];
        assert!((out.image[3 * p + c] - want).abs() < 1e-6);
    }
    assert_eq!(out.last_contributor[p], 1);
}

/// Random Gaussians all around a camera (a third behind it, some far
/// outside the frustum, some at its edge), projected by the reference.
fn random_gaussians(n: usize, seed: u64) -> Gaussians {
    let words = random_words(16 * n as u64, seed);
    let u = |i: usize, k: usize| (words[16 * i + k] >> 8) as f32 / (1u32 << 24) as f32;
    let mut g = Gaussians::default();
    for i in 0..n {
        g.means.push([
            6.0 * u(i, 0) - 3.0,
            6.0 * u(i, 1) - 3.0,
            6.0 * u(i, 2) - 2.0,
        ]);
        let s = -4.0 + 3.0 * u(i, 3);
        g.log_scales
            .push([s, s + u(i, 4) - 0.5, s - 2.0 * u(i, 5)]);
        g.quats.push([
            u(i, 6) - 0.5,
            u(i, 7) - 0.5,
            u(i, 8) - 0.5,
            u(i, 9) - 0.5,
        ]);
        g.opacity_logits.push(8.0 * u(i, 10) - 4.0);
        g.sh_dc
            .push([u(i, 11) * 3.0 - 1.5, u(i, 12) * 3.0 - 1.5, u(i, 13) - 0.5]);
        g.sh_rest
            .extend((0..SH_REST).map(|k| 0.2 * (u(i, (14 + k) % 16) - 0.5)));
    }
    g
}

fn view_camera(width: u32, height: u32) -> Camera {
    Camera {
        width,
        height,
        fx: 0.5 * width as f32,
        fy: 0.5 * width as f32,
        cx: width as f32 / 2.0,
        cy: height as f32 / 2.0,
        rotation: [[0.8, 0.0, 0.6], [0.0, 1.0, 0.0], [-0.6, 0.0, 0.8]],
        translation: [0.1, -0.2, 0.3],
    }
}

#[test]
fn projected_scenes_equal_the_reference() {
    use omnisplat::kernels::splat_project_fwd::project_reference;
    for (n, w, h, degree) in [(3000, 96, 80, 3), (1500, 45, 31, 1)] {
        let g = random_gaussians(n, n as u64);
        let cam = view_camera(w, h);
        let splats = project_reference(&g, &cam, degree);
        let live = splats.iter().filter(|s| s.extent != [0.0, 0.0]).count();
        assert!(live > n / 10 && live < n * 9 / 10, "{live} of {n} live");
        let covered = assert_scene(&format!("{n} projected on {w}x{h}"), &splats, &cam);
        assert!(covered > cam.pixels() / 2);
    }
}

/// 1, 2 and 4 threads: the same bits (and the reference's).
#[test]
fn the_same_bits_on_any_thread_count() {
    let cam = cases::camera(75, 53);
    let mut splats = cases::splats("random", 900, 75, 53, 5).unwrap();
    splats.extend(cases::splats("stack", 100, 75, 53, 6).unwrap());
    let v = cases_v_image(&cam, 9);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let bins = bin_cpu(&splats, &cam);
            let out = rasterize_cpu(&splats, &bins, &cam, BG);
            let grads = rasterize_backward_cpu(&splats, &bins, &cam, BG, &out, &v);
            (bins, out, grad_bits(&grads))
        })
    };
    let one = run(1);
    for threads in [2, 4] {
        let other = run(threads);
        assert_eq!(other.0, one.0, "bins on {threads} threads");
        assert!(
            first_raster_difference(&other.1, &one.1).is_none(),
            "forward on {threads} threads"
        );
        assert!(other.2 == one.2, "backward on {threads} threads");
    }
    assert_scene("threads", &splats, &cam);
}
