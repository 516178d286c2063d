//! Tile binning, forward and backward rasterization of 2D splats
//! (`kernels::splat_{intersect, raster_fwd, raster_bwd}`, `splat::render`):
//! the references against brute force, closed forms and finite
//! differences; the device against the references where there is one.
//! Conformance (`kernels-spec/splat_*.toml`) covers the device's edge cases.

mod common;

use omnisplat::gpu::Compute;
use omnisplat::kernels::splat_intersect::cases::{camera, splat, splats};
use omnisplat::kernels::splat_intersect::{self, bin, bin_reference, depth_order, TileBins};
use omnisplat::kernels::splat_raster_bwd::{
    rasterize_backward, rasterize_backward_reference, rasterize_backward_reference_f64, SLOT,
};
use omnisplat::kernels::splat_raster_fwd::{
    alpha_at, composite_pixel, rasterize, rasterize_reference, rasterize_reference_f64,
};
use omnisplat::splat::types::{Camera, Splat2d, MIN_ALPHA, MIN_TRANSMITTANCE, TILE};
use omnisplat::Error;

const BG: [f32; 3] = [0.1, 0.2, 0.3];

fn inputs() -> Vec<(Vec<Splat2d>, Camera)> {
    let mut v = Vec::new();
    for (data, n, w, h, seed) in [
        ("random", 300, 37, 23, 1),
        ("extremes", 120, 100, 70, 2),
        ("stack", 40, 37, 23, 3),
    ] {
        v.push((splats(data, n, w, h, seed).unwrap(), camera(w, h)));
    }
    v
}

fn tile_of(cam: &Camera, px: u32, py: u32) -> usize {
    ((py / TILE) * cam.tiles_x() + px / TILE) as usize
}

#[test]
fn binning_keeps_every_pixel_a_gaussian_reaches() {
    for (s, cam) in inputs() {
        let bins = bin_reference(&s, &cam);
        let mut reached = 0;
        for (g, sp) in s.iter().enumerate() {
            if splat_intersect::is_culled(sp) {
                continue;
            }
            for py in 0..cam.height {
                for px in 0..cam.width {
                    if alpha_at(sp, px as f64 + 0.5, py as f64 + 0.5) >= MIN_ALPHA as f64 {
                        reached += 1;
                        assert!(
                            bins.tile(tile_of(&cam, px, py)).contains(&(g as u32)),
                            "splat {g} reaches pixel ({px}, {py}) but is not binned to its tile"
                        );
                    }
                }
            }
        }
        assert!(reached > 100, "only {reached} (splat, pixel) pairs reached");
        // The test is not "every tile": some binned-box tiles are rejected.
        let boxed: usize = s
            .iter()
            .filter_map(|sp| splat_intersect::tile_box(sp, &cam))
            .map(|b| (b[2] * b[3]) as usize)
            .sum();
        assert!(bins.intersections() <= boxed);
    }
    // A thin diagonal ellipse: its bounding box covers tiles it misses.
    let cam = camera(64, 64);
    let mut thin = splat([32.0, 32.0], [40.0, 1.0], 0.0, 1.0, [1.0; 3], 0.9);
    // Rotate by 45 degrees: covariance of a (40, 1) ellipse along x = y.
    let (l1, l2) = (1600.0f64, 1.0f64);
    let (xx, xy) = ((l1 + l2) / 2.0, (l1 - l2) / 2.0);
    let det = xx * xx - xy * xy;
    thin.conic = [(xx / det) as f32, (-xy / det) as f32, (xx / det) as f32];
    let q_max = 2.0 * (0.9f64 / MIN_ALPHA as f64).ln();
    thin.extent = [(q_max * xx).sqrt() as f32; 2];
    let bins = bin_reference(&[thin], &cam);
    assert_eq!(splat_intersect::tile_box(&thin, &cam), Some([0, 0, 4, 4]));
    assert!(bins.tile(0).contains(&0) && bins.tile(15).contains(&0));
    assert!(
        bins.tile(3).is_empty() && bins.tile(12).is_empty(),
        "{bins:?}"
    );
}

#[test]
fn rendering_with_bins_equals_brute_force() {
    for (s, cam) in inputs() {
        let bins = bin_reference(&s, &cam);
        let r = rasterize_reference_f64(&s, &bins, &cam, BG);
        let all = depth_order(&s);
        for py in 0..cam.height {
            for px in 0..cam.width {
                let px_out = composite_pixel(&s, &all, px, py, BG);
                let (c, t) = (px_out.colour, px_out.transmittance);
                let p = (py * cam.width + px) as usize;
                assert_eq!(&r.image[3 * p..3 * p + 3], &c, "pixel ({px}, {py})");
                assert_eq!(r.final_transmittance[p], t, "pixel ({px}, {py})");
            }
        }
    }
}

#[test]
fn tiles_are_ordered_by_depth_then_index() {
    let cam = camera(32, 32);
    let mut s: Vec<Splat2d> = (0..6)
        .map(|i| {
            splat(
                [16.0, 16.0],
                [8.0, 8.0],
                0.0,
                [3.0, 1.0, 2.0, 1.0, 3.0, 0.5][i],
                [0.5; 3],
                0.5,
            )
        })
        .collect();
    s.push(Splat2d::default()); // culled: in no tile
    let want = vec![5, 1, 3, 2, 0, 4];
    for compute in common::all_devices("tile order") {
        let bins = bin(&compute, &s, &cam).unwrap();
        for t in 0..4 {
            assert_eq!(bins.tile(t), want.as_slice(), "tile {t}");
        }
    }
}

#[test]
fn one_gaussian_and_background_closed_forms() {
    let cam = camera(40, 24);
    let colour = [1.0, 0.5, 0.25];
    // Mean on the centre of pixel (10, 10): q = 0 there, alpha = opacity.
    let s = [splat([10.5, 10.5], [2.0, 1.5], 0.3, 2.0, colour, 0.8)];
    for compute in common::all_devices("closed forms") {
        let out = rasterize(&compute, &s, &cam, BG).unwrap();
        let p = 10 * cam.width as usize + 10;
        for c in 0..3 {
            let want = colour[c] * 0.8 + 0.2 * BG[c];
            assert!(
                (out.image[3 * p + c] - want).abs() < 1e-6,
                "{}",
                compute.device_name()
            );
        }
        assert!((out.final_transmittance[p] - 0.2).abs() < 1e-6);
        assert_eq!(out.last_contributor[p], 1);
        // Far from it (another tile, alpha far below MIN_ALPHA): background.
        let far = 20 * cam.width as usize + 35;
        assert_eq!(&out.image[3 * far..3 * far + 3], &BG);
        assert_eq!(out.final_transmittance[far], 1.0);
        assert_eq!(out.last_contributor[far], 0);
    }
}

#[test]
fn deep_stacks_stop_compositing_before_transmittance_runs_out() {
    let cam = camera(20, 20);
    // 20 wide layers, each with alpha 0.8 at pixel (9, 9): T = 0.2^k, and
    // 0.2^6 = 6.4e-5 < MIN_TRANSMITTANCE, so exactly 5 are composited.
    let s: Vec<Splat2d> = (0..20)
        .map(|k| {
            let c = (k as f32 + 1.0) / 20.0;
            splat(
                [9.5, 9.5],
                [30.0, 30.0],
                0.0,
                1.0 + k as f32,
                [c, 1.0 - c, 0.5],
                0.8,
            )
        })
        .collect();
    let mut want = [0.0f64; 3];
    for (k, layer) in s.iter().take(5).enumerate() {
        for (w, &c) in want.iter_mut().zip(&layer.colour) {
            *w += c as f64 * 0.8 * 0.2f64.powi(k as i32);
        }
    }
    let t5 = 0.2f64.powi(5);
    assert!(0.2f64.powi(6) < MIN_TRANSMITTANCE as f64 && t5 > MIN_TRANSMITTANCE as f64);
    for compute in common::all_devices("early termination") {
        let out = rasterize(&compute, &s, &cam, BG).unwrap();
        let p = 9 * 20 + 9;
        assert_eq!(out.last_contributor[p], 5, "{}", compute.device_name());
        assert!((out.final_transmittance[p] as f64 - t5).abs() < 1e-8);
        for c in 0..3 {
            let v = want[c] + t5 * BG[c] as f64;
            assert!((out.image[3 * p + c] as f64 - v).abs() < 1e-5);
        }
    }
}

/// Overlapping wide splats on a small image: every splat's alpha is at
/// least 3x MIN_ALPHA at every pixel and the final transmittance stays
/// above 10x MIN_TRANSMITTANCE, so no threshold is near (the rasterizer is
/// discontinuous there), and no alpha reaches the MAX_ALPHA clamp.
fn smooth_scene() -> (Vec<Splat2d>, Camera) {
    let cam = camera(24, 20);
    let s = vec![
        splat([11.0, 9.0], [14.0, 12.0], 0.3, 1.0, [0.9, 0.2, 0.1], 0.55),
        splat([14.0, 11.5], [13.0, 15.0], -0.4, 2.0, [0.1, 0.8, 0.3], 0.6),
        splat([9.5, 12.0], [16.0, 12.0], 0.1, 2.0, [0.2, 0.3, 0.9], 0.5),
        splat([13.0, 8.0], [15.0, 14.0], 0.6, 3.5, [0.7, 0.7, 0.2], 0.45),
    ];
    (s, cam)
}

fn weights(cam: &Camera) -> Vec<f32> {
    (0..3 * cam.pixels())
        .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
        .collect()
}

fn loss(s: &[Splat2d], cam: &Camera, w: &[f32]) -> f64 {
    let bins = bin_reference(s, cam);
    let r = rasterize_reference_f64(s, &bins, cam, BG);
    r.image.iter().zip(w).map(|(x, &w)| x * w as f64).sum()
}

#[test]
fn backward_matches_central_finite_differences() {
    let (s, cam) = smooth_scene();
    let bins = bin_reference(&s, &cam);
    let f = rasterize_reference_f64(&s, &bins, &cam, BG);
    for (g, sp) in s.iter().enumerate() {
        for py in 0..cam.height {
            for px in 0..cam.width {
                assert!(alpha_at(sp, px as f64 + 0.5, py as f64 + 0.5) > 3.0 * MIN_ALPHA as f64);
            }
        }
        assert!(sp.opacity < 0.99, "splat {g} would be clamped");
    }
    assert!(f
        .final_transmittance
        .iter()
        .all(|&t| t > 10.0 * MIN_TRANSMITTANCE as f64));
    assert!(f.last_contributor.iter().all(|&l| l == 4));
    let w = weights(&cam);
    let out = rasterize_reference(&s, &bins, &cam, BG);
    let analytic = rasterize_backward_reference_f64(&s, &bins, &cam, BG, &out, &w, None);
    // Field f of splat g as the f32 it is stored in.
    fn field(sp: &mut Splat2d, f: usize) -> &mut f32 {
        match f {
            0 | 1 => &mut sp.mean[f],
            2..=4 => &mut sp.conic[f - 2],
            5..=7 => &mut sp.colour[f - 5],
            _ => &mut sp.opacity,
        }
    }
    let steps = [1e-3, 1e-3, 1e-5, 1e-5, 1e-5, 1e-3, 1e-3, 1e-3, 1e-3];
    let mut checked = 0;
    for g in 0..s.len() {
        for f in 0..9 {
            let x = *field(&mut s.clone()[g], f);
            let mut plus = s.clone();
            let mut minus = s.clone();
            *field(&mut plus[g], f) = x + steps[f];
            *field(&mut minus[g], f) = x - steps[f];
            let dx = *field(&mut plus[g], f) as f64 - *field(&mut minus[g], f) as f64;
            let fd = (loss(&plus, &cam, &w) - loss(&minus, &cam, &w)) / dx;
            let an = analytic[g][f];
            assert!(
                (fd - an).abs() <= 1e-4 * an.abs().max(1.0),
                "splat {g} field {f}: finite difference {fd} vs backward {an}"
            );
            if an.abs() > 1e-3 {
                checked += 1;
            }
        }
    }
    assert!(checked >= 30, "only {checked} gradients are non-trivial");
    // The f32 rounding of the reference agrees with its f64 sums.
    let r32 = rasterize_backward_reference(&s, &bins, &cam, BG, &out, &w, None);
    assert_eq!(r32[1].mean[0], analytic[1][0] as f32);
}

/// The depth render and the depth loss: L = Σ w · image + the LiDAR depth
/// loss of the composited depth against a target on two thirds of the
/// pixels (inside and past Huber's knee). Central differences of L over
/// every field, depth included, against the backward pass given the depth
/// loss's dL/dD and dL/dT.
#[test]
fn depth_loss_backward_matches_central_finite_differences() {
    use omnisplat::kernels::splat_depth_loss::{
        depth_loss_reference, pixel_reference, target_pixels, DepthLossParams,
    };
    let (mut s, cam) = smooth_scene();
    // Distinct depths, so that no step of the differences reorders them.
    s[2].depth = 2.6;
    let bins = bin_reference(&s, &cam);
    let f = rasterize_reference_f64(&s, &bins, &cam, BG);
    // Targets around the expected depth: within 5 % (inside the knee) or
    // 30 % off (past it), none on every third pixel.
    let target: Vec<f32> = (0..cam.pixels())
        .map(|i| {
            let e = f.depth[i] / (1.0 - f.final_transmittance[i]);
            match i % 3 {
                0 => 0.0,
                1 => (e * (1.0 + 0.05 * (i as f64).sin())) as f32,
                _ => (e * 1.3) as f32,
            }
        })
        .collect();
    let count = target_pixels(&target);
    let p = DepthLossParams {
        weight: count as f32,
        huber: 0.1,
        min_opacity: 0.05,
    };
    let w = weights(&cam);
    let total = |s: &[Splat2d]| -> f64 {
        let bins = bin_reference(s, &cam);
        let r = rasterize_reference_f64(s, &bins, &cam, BG);
        let colour: f64 = r.image.iter().zip(&w).map(|(x, &w)| x * w as f64).sum();
        let depth: f64 = (0..cam.pixels())
            .filter_map(|i| {
                pixel_reference(
                    r.depth[i],
                    r.final_transmittance[i],
                    target[i] as f64,
                    &p,
                    1.0 / count as f64,
                )
            })
            .map(|(rho, ..)| rho)
            .sum();
        colour + p.weight as f64 / count as f64 * depth
    };
    let out = rasterize_reference(&s, &bins, &cam, BG);
    let loss = depth_loss_reference(&out.depth, &out.final_transmittance, &target, &p);
    assert!(loss.totals.used == count && loss.totals.mean_abs_rel > 0.05);
    let analytic =
        rasterize_backward_reference_f64(&s, &bins, &cam, BG, &out, &w, Some(&loss.v_depth));
    let colour_only = rasterize_backward_reference_f64(&s, &bins, &cam, BG, &out, &w, None);
    fn field(sp: &mut Splat2d, f: usize) -> &mut f32 {
        match f {
            0 | 1 => &mut sp.mean[f],
            2..=4 => &mut sp.conic[f - 2],
            5..=7 => &mut sp.colour[f - 5],
            8 => &mut sp.opacity,
            _ => &mut sp.depth,
        }
    }
    let steps = [1e-3, 1e-3, 1e-5, 1e-5, 1e-5, 1e-3, 1e-3, 1e-3, 1e-3, 1e-3];
    for g in 0..s.len() {
        // The depth loss moves the depth and the opacity.
        assert!(analytic[g][9].abs() > 1e-2 && colour_only[g][9] == 0.0);
        assert!((analytic[g][8] - colour_only[g][8]).abs() > 1e-3);
        for f in 0..10 {
            let x = *field(&mut s.clone()[g], f);
            let mut plus = s.clone();
            let mut minus = s.clone();
            *field(&mut plus[g], f) = x + steps[f];
            *field(&mut minus[g], f) = x - steps[f];
            let dx = *field(&mut plus[g], f) as f64 - *field(&mut minus[g], f) as f64;
            let fd = (total(&plus) - total(&minus)) / dx;
            let an = analytic[g][f];
            assert!(
                (fd - an).abs() <= 2e-4 * an.abs().max(1.0),
                "splat {g} field {f}: finite difference {fd} vs backward {an}"
            );
        }
    }
}

/// The depth render is the depths composited over a zero background on
/// every device: a uniform depth over an opaque pixel reads back itself.
#[test]
fn the_depth_render_composites_depths_like_a_colour() {
    let (mut s, cam) = smooth_scene();
    for sp in &mut s {
        sp.depth = 2.5;
    }
    for compute in common::all_devices("depth render") {
        let out = rasterize(&compute, &s, &cam, BG).unwrap();
        for i in 0..cam.pixels() {
            let e = out.depth[i] as f64 / (1.0 - out.final_transmittance[i] as f64);
            assert!(
                (e - 2.5).abs() < 1e-5,
                "{} pixel {i}: {e}",
                compute.device_name()
            );
        }
    }
}

#[test]
fn gradients_of_splats_that_touch_nothing_are_zero() {
    let cam = camera(37, 23);
    let mut s = splats("random", 200, 37, 23, 9).unwrap();
    s[3] = Splat2d::default();
    s[4].mean = [-500.0, -500.0];
    let w = weights(&cam);
    for compute in common::all_devices("untouched gradients") {
        let g = rasterize_backward(&compute, &s, &cam, BG, &w, None).unwrap();
        assert_eq!(g.len(), s.len());
        assert_eq!(g[3], Default::default(), "{}", compute.device_name());
        assert_eq!(g[4], Default::default(), "{}", compute.device_name());
        assert!(g.iter().filter(|x| x.opacity != 0.0).count() > 100);
    }
}

#[test]
fn device_matches_reference_and_repeats_bit_for_bit() {
    let Some(gpu) = common::gpu_or_skip("splat raster determinism") else {
        return;
    };
    for (s, cam) in inputs() {
        let w = weights(&cam);
        let bins: TileBins = bin(&gpu, &s, &cam).unwrap();
        assert_eq!(bins, bin(&gpu, &s, &cam).unwrap());
        let a = rasterize(&gpu, &s, &cam, BG).unwrap();
        let b = rasterize(&gpu, &s, &cam, BG).unwrap();
        assert_eq!(a, b);
        let want = rasterize_reference(&s, &bins, &cam, BG);
        let worst = a
            .image
            .iter()
            .zip(&want.image)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "image differs by {worst}");
        let ga = rasterize_backward(&gpu, &s, &cam, BG, &w, None).unwrap();
        let gb = rasterize_backward(&gpu, &s, &cam, BG, &w, None).unwrap();
        assert_eq!(ga, gb);
        let gr = rasterize_backward_reference(&s, &bins, &cam, BG, &a, &w, None);
        for (x, y) in ga.iter().zip(&gr) {
            assert!((x.opacity - y.opacity).abs() <= 1e-3 * y.opacity.abs() + 1e-3);
        }
    }
}

#[test]
fn renderer_reuses_its_buffers_across_frames() {
    let Some(Compute::Gpu(ctx)) = common::gpu_or_skip("renderer") else {
        return;
    };
    use omnisplat::splat::render::Renderer;
    let cam = camera(50, 30);
    let mut renderer = Renderer::new();
    let mut image_ptr = None;
    for seed in [1, 2, 3] {
        let s = splats("random", 150, 50, 30, seed).unwrap();
        let buf = splat_intersect::upload_splats(&ctx, &s).unwrap();
        let w = weights(&cam);
        let v = ctx.upload_bytes("v", bytemuck::cast_slice(&w)).unwrap();
        let grads = ctx
            .storage_buffer("grads", 4 * SLOT * s.len() as u64)
            .unwrap();
        let (mut batch, _) = renderer
            .forward(ctx.batch("frame"), &buf, s.len() as u32, &cam, BG)
            .unwrap();
        renderer
            .backward(&mut batch, &buf, &v, None, &grads)
            .unwrap();
        let out = renderer.read_output(&mut batch).unwrap();
        let g = batch.read(&grads, 0, 4 * SLOT * s.len() as u64);
        let back = batch.finish().unwrap();
        let out = out.decode(&back);
        let bins = bin_reference(&s, &cam);
        assert_eq!(renderer.intersections() as usize, bins.intersections());
        assert!(renderer.device_bytes() >= 20 * cam.pixels() as u64);
        let want = rasterize_reference(&s, &bins, &cam, BG);
        assert!(out
            .image
            .iter()
            .zip(&want.image)
            .all(|(a, b)| (a - b).abs() < 1e-4));
        let grads = omnisplat::splat::device::decode_splat_grads(back.bytes(g), s.len());
        assert_eq!(
            grads,
            rasterize_backward(&Compute::Gpu(ctx.clone()), &s, &cam, BG, &w, None).unwrap()
        );
        // The image buffer is the same one every frame.
        let image = renderer.image().unwrap().buffer().clone();
        assert!(image_ptr.as_ref().is_none_or(|p| *p == image));
        image_ptr = Some(image);
    }
}

#[test]
fn bad_input_is_an_error() {
    let cam = camera(16, 16);
    let good = splats("random", 10, 16, 16, 4).unwrap();
    let mut nan = good.clone();
    nan[2].conic[1] = f32::NAN;
    let mut negative_depth = good.clone();
    negative_depth[1] = splat([4.0, 4.0], [2.0, 2.0], 0.0, -1.0, [0.5; 3], 0.5);
    let w = vec![0.0f32; 3 * cam.pixels()];
    for compute in common::all_devices("bad splat input") {
        for s in [&nan, &negative_depth] {
            assert!(matches!(
                bin(&compute, s, &cam),
                Err(Error::InvalidArgument(_))
            ));
            assert!(matches!(
                rasterize(&compute, s, &cam, BG),
                Err(Error::InvalidArgument(_))
            ));
        }
        assert!(matches!(
            rasterize(&compute, &good, &camera(0, 5), BG),
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(
            rasterize(&compute, &good, &cam, [f32::INFINITY, 0.0, 0.0]),
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(
            rasterize_backward(&compute, &good, &cam, BG, &w[1..], None),
            Err(Error::InvalidArgument(_))
        ));
    }
}
