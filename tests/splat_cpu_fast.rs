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
use omnisplat::kernels::splat_raster_bwd::{rasterize_backward_reference, SLOT};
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
        || got.depth.len() != want.depth.len()
    {
        return Some("output sizes differ".into());
    }
    if let Some(p) =
        (0..want.depth.len()).find(|&p| got.depth[p].to_bits() != want.depth[p].to_bits())
    {
        return Some(format!(
            "pixel {p}: depth {} vs {}",
            got.depth[p], want.depth[p]
        ));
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
    // Colour only, then with a depth loss's dL/dD and dL/dT.
    let vd = omnisplat::kernels::splat_raster_bwd::cases::v_depth(cam, splats.len() as u64 ^ 0xD);
    for v_depth in [None, Some(vd.as_slice())] {
        let want_g = rasterize_backward_reference(splats, &bins, cam, BG, &want, &v, v_depth);
        let got_g = rasterize_backward_cpu(splats, &bins, cam, BG, &want, &v, v_depth);
        assert_eq!(got_g.len(), splats.len(), "{what}: gradient count");
        let (gb, wb) = (grad_bits(&got_g), grad_bits(&want_g));
        let n = SLOT as usize;
        if let Some(i) = (0..gb.len()).find(|&i| gb[i] != wb[i]) {
            panic!(
                "{what} (depth loss: {}): backward differs at splat {} field {}: {:?} vs reference {:?}",
                v_depth.is_some(),
                i / n,
                i % n,
                got_g[i / n],
                want_g[i / n]
            );
        }
    }
    want.last_contributor.iter().filter(|&&l| l > 0).count()
}

/// The six parameter groups as flat floats.
fn gaussian_groups(g: &Gaussians) -> [&[f32]; 6] {
    [
        g.means.as_flattened(),
        g.log_scales.as_flattened(),
        g.quats.as_flattened(),
        &g.opacity_logits,
        g.sh_dc.as_flattened(),
        &g.sh_rest,
    ]
}

fn gaussian_groups_mut(g: &mut Gaussians) -> [&mut [f32]; 6] {
    [
        g.means.as_flattened_mut(),
        g.log_scales.as_flattened_mut(),
        g.quats.as_flattened_mut(),
        &mut g.opacity_logits,
        g.sh_dc.as_flattened_mut(),
        &mut g.sh_rest,
    ]
}

/// Every float of every group, as bits.
fn gaussian_bits(g: &Gaussians) -> Vec<u32> {
    gaussian_groups(g)
        .iter()
        .flat_map(|s| s.iter().map(|x| x.to_bits()))
        .collect()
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
    assert!(
        stopped > cam.pixels() / 2,
        "only {stopped} pixels stop early"
    );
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
            splats.push(cases::splat(
                mean, sigma, rho as f32, depth, colour, opacity,
            ));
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
    assert!(empty.image.chunks_exact(3).all(|p| p == BG.as_slice()));
    assert_scene("empty", &[], &cam);
    assert_scene("all culled", &[Splat2d::default(); 5], &cam);
    let one = cases::splat([10.5, 8.5], [2.0, 1.5], 0.3, 2.0, [1.0, 0.0, 0.5], 0.7);
    assert!(assert_scene("one", &[one], &cam) > 20);
    // At its mean the one splat composites alpha = 0.7 over the background.
    let out = rasterize_cpu(&[one], &bin_cpu(&[one], &cam), &cam, BG);
    let p = 8 * 33 + 10;
    for (c, &bg) in BG.iter().enumerate() {
        let want = 0.7 * one.colour[c] + 0.3 * bg;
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
        g.log_scales.push([s, s + u(i, 4) - 0.5, s - 2.0 * u(i, 5)]);
        g.quats
            .push([u(i, 6) - 0.5, u(i, 7) - 0.5, u(i, 8) - 0.5, u(i, 9) - 0.5]);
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
        model: omnisplat::splat::types::CameraModel::Pinhole,
    }
}

#[test]
fn projected_scenes_equal_the_reference() {
    use omnisplat::kernels::splat_project_bwd::project_backward_reference;
    use omnisplat::kernels::splat_project_cpu::project_backward_cpu;
    use omnisplat::kernels::splat_project_fwd::project_reference;
    for (n, w, h, degree) in [(3000, 96, 80, 3), (1500, 45, 31, 1)] {
        let g = random_gaussians(n, n as u64);
        let cam = view_camera(w, h);
        let splats = project_reference(&g, &cam, degree);
        let live = splats.iter().filter(|s| s.extent != [0.0, 0.0]).count();
        assert!(live > n / 10 && live < n * 9 / 10, "{live} of {n} live");
        let covered = assert_scene(&format!("{n} projected on {w}x{h}"), &splats, &cam);
        assert!(covered > cam.pixels() / 2);
        // The projection's backward from the rasterizer's gradients.
        let bins = bin_reference(&splats, &cam);
        let out = rasterize_reference(&splats, &bins, &cam, BG);
        let v = cases_v_image(&cam, 4);
        let v_splats = rasterize_backward_reference(&splats, &bins, &cam, BG, &out, &v, None);
        let want = project_backward_reference(&g, &cam, degree, &v_splats);
        let nonzero = want.means.iter().filter(|m| **m != [0.0; 3]).count();
        assert!(
            nonzero > live / 4,
            "{nonzero} of {live} live Gaussians have a gradient"
        );
        for threads in [1, 3] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let got = pool.install(|| project_backward_cpu(&g, &cam, degree, &splats, &v_splats));
            assert_eq!(
                gaussian_bits(&got),
                gaussian_bits(&want),
                "projection backward, {n} Gaussians, {threads} threads"
            );
        }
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
            let grads = rasterize_backward_cpu(&splats, &bins, &cam, BG, &out, &v, None);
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

/// The loss: loss, L1, SSIM and dL/drender bit for bit, the MSE (a
/// parallel sum in the reference) to rounding; images smaller than the
/// SSIM window, odd sizes, and the same bits on 1 and 3 threads.
#[test]
fn fast_loss_equals_the_reference() {
    use omnisplat::kernels::splat_loss::loss_reference;
    use omnisplat::kernels::splat_loss_cpu::loss_cpu;
    for (k, &(w, h)) in [(1u32, 1u32), (7, 5), (20, 13), (64, 48), (11, 90)]
        .iter()
        .enumerate()
    {
        let px = 3 * (w * h) as u64;
        let words = random_words(2 * px, k as u64 + 40);
        let unit = |x: u32| (x >> 8) as f32 / (1u32 << 24) as f32;
        let render: Vec<f32> = words[..px as usize].iter().map(|&x| unit(x)).collect();
        // The target: the render plus noise, with some exact ties (sign 0).
        let target: Vec<f32> = render
            .iter()
            .zip(&words[px as usize..])
            .map(|(&r, &x)| {
                if x % 7 == 0 {
                    r
                } else {
                    r + 0.3 * unit(x) - 0.15
                }
            })
            .collect();
        for lambda in [0.2, 0.0, 1.0] {
            let want = loss_reference(&render, &target, w, h, lambda);
            for threads in [1, 3] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let got = pool.install(|| loss_cpu(&render, &target, w, h, lambda));
                let what = format!("{w}x{h}, lambda {lambda}, {threads} threads");
                assert_eq!(got.loss.to_bits(), want.loss.to_bits(), "{what}: loss");
                assert_eq!(got.l1.to_bits(), want.l1.to_bits(), "{what}: l1");
                assert_eq!(got.ssim.to_bits(), want.ssim.to_bits(), "{what}: ssim");
                assert!(
                    (got.mse - want.mse).abs() <= 1e-12 * want.mse,
                    "{what}: mse {} vs {}",
                    got.mse,
                    want.mse
                );
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert!(
                    bits(&got.v_render) == bits(&want.v_render),
                    "{what}: dL/drender"
                );
            }
        }
    }
}

// ---------- timing ----------

/// The six faces of a cube camera at the origin, `size²` pixels.
fn cube_cameras(size: u32) -> Vec<Camera> {
    let faces: [[[f32; 3]; 3]; 6] = [
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]],
        [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]],
        [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]],
        [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
        [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]],
    ];
    faces
        .iter()
        .map(|&rotation| Camera {
            width: size,
            height: size,
            fx: size as f32 / 2.0,
            fy: size as f32 / 2.0,
            cx: size as f32 / 2.0,
            cy: size as f32 / 2.0,
            rotation,
            translation: [0.0; 3],
            model: omnisplat::splat::types::CameraModel::Pinhole,
        })
        .collect()
}

/// The views and the initial model of the timing: the dataset named by
/// OMNISPLAT_TIMING_DATASET (at OMNISPLAT_TIMING_DOWNSCALE, default 4) or
/// else a synthetic room: 60,000 coloured points on the walls of an 8 x 6 x
/// 10 m box seen by a 128² cube camera at its centre.
fn timing_scene() -> (
    Vec<omnisplat::splat::View>,
    omnisplat::splat::Model,
    f32,
    String,
) {
    use omnisplat::gpu::Compute;
    use omnisplat::splat::{Dataset, Model, View};
    if let Ok(dir) = std::env::var("OMNISPLAT_TIMING_DATASET") {
        let r = std::env::var("OMNISPLAT_TIMING_DOWNSCALE")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(4);
        let data = Dataset::load(std::path::Path::new(&dir), r).unwrap();
        // As the train stage: the dataset's init.ply where it has one.
        let ply = data.root.join("init.ply");
        let mut model = if ply.is_file() {
            Model::read(&ply).unwrap()
        } else {
            Model::from_points(&Compute::Cpu, &data.points, &data.colours, 3).unwrap()
        };
        model.sh_degree = 3;
        let what = format!("{dir} at downscale {r}");
        return (data.views.clone(), model, data.spatial_scale(), what);
    }
    let n = 60_000;
    let words = random_words(3 * n as u64, 77);
    let u = |k: usize| (words[k] >> 8) as f32 / (1u32 << 24) as f32;
    let half = [4.0f32, 3.0, 5.0];
    let mut points = Vec::with_capacity(n);
    let mut colours = Vec::with_capacity(n);
    for i in 0..n {
        let wall = i % 6;
        let axis = wall / 2;
        let mut p = [0.0f32; 3];
        let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
        p[axis] = if wall % 2 == 0 {
            half[axis]
        } else {
            -half[axis]
        };
        p[a] = (2.0 * u(3 * i) - 1.0) * half[a];
        p[b] = (2.0 * u(3 * i + 1) - 1.0) * half[b];
        points.push(p);
        let shade = |x: f32| (127.0 + 120.0 * (x * 1.7).sin()) as u8;
        colours.push([shade(p[a]), shade(p[b] + 1.0), shade(p[a] - p[b])]);
    }
    let model = Model::from_points(&Compute::Cpu, &points, &colours, 3).unwrap();
    let views = cube_cameras(128)
        .into_iter()
        .enumerate()
        .map(|(k, camera)| View {
            name: format!("face_{k}"),
            image: (0..3 * camera.pixels())
                .map(|i| ((i * 7 + k) % 255) as f32 / 255.0)
                .collect(),
            camera,
            group: 0,
            depth: None,
            truth_depth: None,
        })
        .collect();
    (
        views,
        model,
        5.0,
        "synthetic room, 60,000 points, 128² faces".into(),
    )
}

/// CPU time of every thread of this process so far, seconds (the first
/// field of each thread's `schedstat`: nanoseconds on a CPU). On a shared
/// machine this is the work a call did, where wall time is mostly waiting.
fn process_cpu_seconds() -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return f64::NAN;
    };
    let mut ns = 0u64;
    for t in tasks.flatten() {
        if let Ok(s) = std::fs::read_to_string(t.path().join("schedstat")) {
            ns += s
                .split_whitespace()
                .next()
                .and_then(|x| x.parse::<u64>().ok())
                .unwrap_or(0);
        }
    }
    ns as f64 * 1e-9
}

/// Best of `reps` runs of `f`: (wall seconds, CPU seconds of all threads,
/// the last result). Each is the least over the runs.
fn best<T>(reps: usize, mut f: impl FnMut() -> T) -> ([f64; 2], T) {
    let mut out = None;
    let mut best = [f64::INFINITY; 2];
    for _ in 0..reps {
        let (t, c) = (std::time::Instant::now(), process_cpu_seconds());
        let r = f();
        best[0] = best[0].min(t.elapsed().as_secs_f64());
        best[1] = best[1].min(process_cpu_seconds() - c);
        out = Some(r);
    }
    (best, out.expect("reps > 0"))
}

/// Per-call and per-step times of the references and the fast paths on
/// the training views (each call the best of 3 per view, summed over the
/// views), then the trainer's own steps:
///
///     cargo test --release --test splat_cpu_fast -- --ignored --nocapture timing
///     OMNISPLAT_TIMING_DATASET=/tmp/demo/run/fuse/ours_n10 cargo test ...
#[test]
#[ignore]
fn timing() {
    use omnisplat::gpu::Compute;
    use omnisplat::kernels::splat_adam::{adam_reference, step_gaussians, AdamConfig};
    use omnisplat::kernels::splat_loss::loss_reference;
    use omnisplat::kernels::splat_loss_cpu::loss_cpu;
    use omnisplat::kernels::splat_project_bwd::project_backward_reference;
    use omnisplat::kernels::splat_project_cpu::project_backward_cpu;
    use omnisplat::kernels::splat_project_fwd::project_reference;
    use omnisplat::splat::train::{TrainParams, Trainer};
    let (views, model, extent, what) = timing_scene();
    let views: Vec<_> = views.into_iter().take(12).collect();
    let g = &model.gaussians;
    let degree = 3;
    println!(
        "timing: {what}: {} Gaussians, {} views of {}x{}",
        g.len(),
        views.len(),
        views[0].camera.width,
        views[0].camera.height
    );
    const CALLS: [&str; 7] = [
        "project",
        "bin",
        "raster fwd",
        "loss",
        "raster bwd",
        "project bwd",
        "adam",
    ];
    // [call][wall, cpu] summed over views.
    let mut reference = [[0.0f64; 2]; 7];
    let mut fast = [[0.0f64; 2]; 7];
    let add = |sum: &mut [f64; 2], t: [f64; 2]| {
        sum[0] += t[0];
        sum[1] += t[1];
    };
    let mut intersections = 0;
    let (mut p, mut m, mut v) = (g.clone(), g.zeros_like(), g.zeros_like());
    for view in &views {
        let cam = &view.camera;
        let (t, splats) = best(3, || project_reference(g, cam, degree));
        add(&mut reference[0], t);
        add(&mut fast[0], t);
        let (t, bins) = best(3, || bin_reference(&splats, cam));
        add(&mut reference[1], t);
        let (t, fast_bins) = best(3, || bin_cpu(&splats, cam));
        add(&mut fast[1], t);
        assert_eq!(fast_bins, bins);
        intersections += bins.intersections();
        let (t, out) = best(3, || rasterize_reference(&splats, &bins, cam, BG));
        add(&mut reference[2], t);
        let (t, fast_out) = best(3, || rasterize_cpu(&splats, &bins, cam, BG));
        add(&mut fast[2], t);
        assert!(fast_out == out);
        let (w, h) = (cam.width, cam.height);
        let (t, loss) = best(3, || loss_reference(&out.image, &view.image, w, h, 0.2));
        add(&mut reference[3], t);
        let (t, fast_loss) = best(3, || loss_cpu(&out.image, &view.image, w, h, 0.2));
        add(&mut fast[3], t);
        assert!(fast_loss.v_render == loss.v_render);
        let vr = &loss.v_render;
        let (t, grads) = best(3, || {
            rasterize_backward_reference(&splats, &bins, cam, BG, &out, vr, None)
        });
        add(&mut reference[4], t);
        let (t, fast_grads) = best(3, || {
            rasterize_backward_cpu(&splats, &bins, cam, BG, &out, vr, None)
        });
        add(&mut fast[4], t);
        assert!(grad_bits(&fast_grads) == grad_bits(&grads));
        let (t, pg) = best(3, || project_backward_reference(g, cam, degree, &grads));
        add(&mut reference[5], t);
        let (t, fast_pg) = best(3, || project_backward_cpu(g, cam, degree, &splats, &grads));
        add(&mut fast[5], t);
        assert!(fast_pg == pg);
        // Adam as it was (a serial finiteness scan of the four sets, then
        // the update) against `step_gaussians` now (the scan in parallel).
        let cfg = AdamConfig::default();
        let (t, _) = best(3, || {
            let finite = [&p, &pg, &m, &v].iter().all(|s| {
                gaussian_groups(s)
                    .iter()
                    .all(|group| !group.iter().any(|x| !x.is_finite()))
            });
            assert!(finite);
            let (gp, gg, gm, gv) = (
                gaussian_groups_mut(&mut p),
                gaussian_groups(&pg),
                gaussian_groups_mut(&mut m),
                gaussian_groups_mut(&mut v),
            );
            for (((p, g), m), v) in gp.into_iter().zip(gg).zip(gm).zip(gv) {
                adam_reference(p, g, m, v, 1e-4, 1, &cfg);
            }
        });
        add(&mut reference[6], t);
        let (t, _) = best(3, || {
            step_gaussians(
                &Compute::Cpu,
                &mut p,
                &pg,
                &mut m,
                &mut v,
                [1e-4; 6],
                1,
                &cfg,
            )
            .unwrap()
        });
        add(&mut fast[6], t);
    }
    let k = views.len() as f64;
    println!(
        "timing: {:.0} intersections per view; per view, best of 3, ms",
        intersections as f64 / k
    );
    println!(
        "timing: {:<12} {:>9} {:>9} {:>8} | {:>9} {:>9} {:>8}",
        "call", "ref wall", "fast wall", "speed-up", "ref cpu", "fast cpu", "speed-up"
    );
    let row = |name: &str, r: [f64; 2], f: [f64; 2]| {
        println!(
            "timing: {name:<12} {:>9.2} {:>9.2} {:>7.1}x | {:>9.2} {:>9.2} {:>7.1}x",
            1e3 * r[0] / k,
            1e3 * f[0] / k,
            r[0] / f[0],
            1e3 * r[1] / k,
            1e3 * f[1] / k,
            r[1] / f[1]
        )
    };
    for (i, name) in CALLS.iter().enumerate() {
        row(name, reference[i], fast[i]);
    }
    let total = |c: &[[f64; 2]; 7]| c.iter().fold([0.0; 2], |s, x| [s[0] + x[0], s[1] + x[1]]);
    row("step", total(&reference), total(&fast));
    // The trainer's own step (whatever its CPU arm calls), no densification.
    let params = TrainParams {
        iterations: 30,
        densify: None,
        ..Default::default()
    };
    let train: Vec<usize> = (0..views.len()).collect();
    let mut trainer =
        Trainer::new(&Compute::Cpu, &views, train, model.clone(), params, extent).unwrap();
    trainer.step().unwrap();
    let t = std::time::Instant::now();
    let c = process_cpu_seconds();
    for _ in 0..20 {
        trainer.step().unwrap();
    }
    println!(
        "timing: trainer step {:.2} ms wall, {:.2} ms cpu (mean of 20, {} threads)",
        1e3 * t.elapsed().as_secs_f64() / 20.0,
        1e3 * (process_cpu_seconds() - c) / 20.0,
        rayon::current_num_threads()
    );
}
