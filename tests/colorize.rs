//! colorize's occlusion test on both paths (the CPU reference and the GPU
//! kernel): a facade hides the points behind it, also where they fall in the
//! gaps between its own points, and those points take the colour of a frame
//! that does see them, never the facade's; the ground seen at grazing
//! incidence from cameras above it is coloured, not hidden by its own nearer
//! part. Small clouds and images, so the file runs in seconds.

mod common;

use glam::{DQuat, DVec3};
use omnisplat::geometry::pose::Se3;
use omnisplat::gpu::Compute;
use omnisplat::io::image::{unpack, PackedImage};
use omnisplat::kernels::colorize::{colorize, ColorizeOptions, Colours, View, UNSEEN_FRAME};

const WIDTH: u32 = 1024;

/// A one-colour frame from a camera at `centre` whose panorama axes are the
/// world's (x right, y down, z forward).
fn view(centre: DVec3, rgb: [u8; 3]) -> omnisplat::Result<View> {
    Ok(View {
        image: PackedImage::from_fn(WIDTH, WIDTH / 2, |_, _| [rgb[0], rgb[1], rgb[2], 255]),
        cam_from_world: Se3::new(DQuat::IDENTITY, -centre),
    })
}

/// Points on a regular grid: `x` by `y` at depth `z` (world axes as above).
fn grid(xs: (f32, f32), ys: (f32, f32), z: f32, step: f32) -> Vec<[f32; 3]> {
    let steps = |(a, b): (f32, f32)| ((b - a) / step).round() as i32;
    let mut out = Vec::new();
    for i in 0..=steps(xs) {
        for j in 0..=steps(ys) {
            out.push([xs.0 + i as f32 * step, ys.0 + j as f32 * step, z]);
        }
    }
    out
}

/// The depth-buffer pixel a point at `p` lands in from the origin
/// (CONVENTIONS' ERP pixel centres; the default buffer is a quarter of the frame).
fn depth_pixel(p: [f32; 3]) -> (i64, i64) {
    let (w, h) = (
        (WIDTH / ColorizeOptions::default().depth_downscale) as f64,
        (WIDTH / 2 / ColorizeOptions::default().depth_downscale) as f64,
    );
    let (x, y, z) = (p[0] as f64, p[1] as f64, p[2] as f64);
    let lon = x.atan2(z);
    let lat = (-y).atan2((x * x + z * z).sqrt());
    let u = (lon / std::f64::consts::TAU + 0.5) * w - 0.5;
    let v = (0.5 - lat / std::f64::consts::PI) * h - 0.5;
    ((u + 0.5).floor() as i64, (v + 0.5).floor() as i64)
}

fn run(compute: &Compute, points: &[[f32; 3]], views: Vec<omnisplat::Result<View>>) -> Colours {
    colorize(compute, points, views, &ColorizeOptions::default()).unwrap()
}

const RED: [u8; 3] = [200, 30, 30];
const BLUE: [u8; 3] = [30, 30, 200];

#[test]
fn a_facade_hides_the_points_behind_it_even_through_its_gaps() {
    // A facade 5 m ahead with a point every 20 cm (a depth pixel there is
    // 12 cm: most pixels hold no facade point), and a smaller grid 3 m
    // behind it, well inside its outline as seen from the origin.
    let facade = grid((-2.5, 2.5), (-1.5, 1.5), 5.0, 0.2);
    let hidden = grid((-1.0, 1.0), (-0.6, 0.6), 8.0, 0.1);
    // The test means something only if hidden points fall where no facade
    // point does: then only the footprints around them can hide them.
    let walled: std::collections::HashSet<_> = facade.iter().map(|&p| depth_pixel(p)).collect();
    let in_gaps = hidden
        .iter()
        .filter(|&&p| !walled.contains(&depth_pixel(p)))
        .count();
    assert!(
        in_gaps * 2 > hidden.len(),
        "only {in_gaps} of {} hidden points fall in the facade's gaps",
        hidden.len()
    );
    let points: Vec<[f32; 3]> = facade.iter().chain(&hidden).copied().collect();
    let is_hidden = |i: usize| i >= facade.len();

    for compute in common::all_devices("facade occlusion") {
        let name = compute.device_name();
        // One red frame in front of the facade: the hidden points stay unseen.
        let front = run(&compute, &points, vec![view(DVec3::ZERO, RED)]);
        let seen_hidden = (0..points.len())
            .filter(|&i| is_hidden(i) && front.frame[i] != UNSEEN_FRAME)
            .count();
        assert_eq!(
            seen_hidden, 0,
            "{name}: {seen_hidden} points behind the facade seen"
        );
        let seen_facade = (0..facade.len())
            .filter(|&i| front.frame[i] == 0 && unpack(front.colour[i])[..3] == RED)
            .count();
        assert_eq!(seen_facade, facade.len(), "{name}: facade points seen");

        // Add a blue frame behind the hidden points: they take its colour,
        // the facade keeps the nearer red frame's.
        let both = run(
            &compute,
            &points,
            vec![
                view(DVec3::ZERO, RED),
                view(DVec3::new(0.0, 0.0, 11.0), BLUE),
            ],
        );
        for (i, p) in points.iter().enumerate() {
            let (want_frame, want) = if is_hidden(i) { (1, BLUE) } else { (0, RED) };
            assert_eq!(both.frame[i], want_frame, "{name}: point {i} {p:?}");
            assert_eq!(unpack(both.colour[i])[..3], want, "{name}: point {i}");
        }
    }
}

#[test]
fn the_ground_seen_at_grazing_incidence_is_coloured() {
    // Cameras 2.2 m above the ground every 2 m along a 20 m drive, the
    // ground out to 12 m either side on a 20 cm grid: most of it is seen at
    // a few degrees from the horizontal. A plain disc of the nearest depth
    // hid most of the points more than a few metres to the side.
    let ground = grid((-12.0, 12.0), (0.0, 20.0), 0.0, 0.2);
    // Grid axes (x, y) -> world (x, z); the ground is the plane y = +2.2 (down).
    let ground: Vec<[f32; 3]> = ground.iter().map(|p| [p[0], 2.2, p[1]]).collect();
    let cameras: Vec<DVec3> = (0..=10)
        .map(|k| DVec3::new(0.0, 0.0, 2.0 * k as f64))
        .collect();
    for compute in common::all_devices("grazing ground") {
        let colours = run(
            &compute,
            &ground,
            cameras.iter().map(|&c| view(c, RED)).collect(),
        );
        let seen = colours.seen() as f64 / ground.len() as f64;
        eprintln!(
            "{}: {:.1} % of the ground seen",
            compute.device_name(),
            100.0 * seen
        );
        assert!(seen > 0.95, "{}: {seen}", compute.device_name());
    }
}

/// Frames rendered from the synthetic campus and its true surface points
/// (10 cm apart), checked against the scene itself by casting rays from the
/// cameras, not against another implementation: most of what some frame
/// sees is coloured, almost nothing is coloured from a frame that a surface
/// hides it from by more than the depth tolerance, and the colours are the
/// true ones.
#[test]
fn colours_agree_with_the_true_scene() {
    use omnisplat::synth::scene::{Scene, SceneKind};
    use omnisplat::synth::{frame_time_ns, render::render_erp, true_extrinsic};
    let scene = Scene::new(SceneKind::Campus, 1);
    let lidar_from_cam = true_extrinsic().inverse();
    // Five frames 0.5 s (about 1.8 m) apart along the first street.
    let world_from_cams: Vec<Se3> = [0, 5, 10, 15, 20]
        .iter()
        .map(|&i| scene.rig_pose(frame_time_ns(1, i)) * lidar_from_cam)
        .collect();
    let images: Vec<PackedImage> = world_from_cams
        .iter()
        .map(|t| render_erp(&scene, t, WIDTH).0)
        .collect();
    let centres: Vec<DVec3> = world_from_cams.iter().map(|t| t.translation).collect();
    let samples = scene.surface_samples(centres[2], 15.0, 100.0);
    let points: Vec<[f32; 3]> = samples
        .iter()
        .map(|(p, _)| p.as_vec3().to_array())
        .collect();
    // Depth pixels of 0.7°, as the default gives the demo's 2048 px frames.
    let options = ColorizeOptions {
        depth_downscale: 2,
        ..Default::default()
    };
    // Whether a surface crosses the ray from camera f to sample i more than
    // `margin(d)` before the sample, at distance d.
    let hidden = |i: usize, f: usize, margin: &dyn Fn(f64) -> f64| {
        let (p, c) = (samples[i].0, centres[f]);
        let d = (p - c).length();
        d > margin(d) && scene.intersect(c, (p - c) / d, d - margin(d)).is_some()
    };
    // Visible: nothing in front (the samples lie on the surfaces, so a few
    // centimetres). Wrongly coloured: hidden by more than the tolerance
    // (the back of a 30 cm trunk is within it, and takes the front's colour).
    let exact = |d: f64| 0.05 + 0.005 * d;
    let beyond_tolerance = |d: f64| (options.tol_abs as f64).max(options.tol_rel as f64 * d) + 0.01;
    let visible: Vec<bool> = (0..points.len())
        .map(|i| (0..centres.len()).any(|f| !hidden(i, f, &exact)))
        .collect();
    let n_visible = visible.iter().filter(|&&v| v).count();
    for compute in common::all_devices("true scene") {
        let name = compute.device_name();
        let views = world_from_cams.iter().zip(&images).map(|(t, image)| {
            Ok(View {
                image: image.clone(),
                cam_from_world: t.inverse(),
            })
        });
        let colours = colorize(&compute, &points, views, &options).unwrap();
        let coloured: Vec<usize> = (0..points.len())
            .filter(|&i| colours.frame[i] != UNSEEN_FRAME)
            .collect();
        let wrongly = coloured
            .iter()
            .filter(|&&i| hidden(i, colours.frame[i] as usize, &beyond_tolerance))
            .count();
        let seen_visible = coloured.iter().filter(|&&i| visible[i]).count();
        let mut errors: Vec<f64> = coloured
            .iter()
            .map(|&i| {
                let (a, b) = (unpack(colours.colour[i]), samples[i].1);
                (0..3)
                    .map(|c| (a[c] as f64 - b[c] as f64).abs())
                    .sum::<f64>()
                    / 3.0
            })
            .collect();
        errors.sort_by(f64::total_cmp);
        let median = errors[errors.len() / 2];
        eprintln!(
            "{name}: {} samples, {n_visible} visible from a frame, {seen_visible} of them coloured, \
             {wrongly} of {} coloured from a frame they are hidden from, median error {median}",
            points.len(),
            coloured.len()
        );
        // Measured: 91.8 % of the visible samples coloured (one plane of the
        // disc's minimum depth, as before the quadrants: 38 %), 78 coloured
        // wrongly (0.07 %), median error 0.67.
        assert!(seen_visible as f64 > 0.8 * n_visible as f64, "{name}");
        assert!((wrongly as f64) < 0.005 * coloured.len() as f64, "{name}");
        assert!(median <= 3.0, "{name}: median colour error {median}");
    }
}
