//! ORB detection on images whose corners are known.

mod common;

use omnisplat::kernels::orb_fast::detect;

/// A bright axis-aligned square on a dark background.
fn square(w: u32, h: u32, x0: u32, y0: u32, side: u32) -> Vec<u8> {
    (0..h)
        .flat_map(|y| {
            (0..w).map(move |x| {
                if (x0..x0 + side).contains(&x) && (y0..y0 + side).contains(&y) {
                    220
                } else {
                    30
                }
            })
        })
        .collect()
}

#[test]
fn the_corners_of_a_square_are_found_and_nothing_else() {
    let (w, h) = (80, 60);
    let img = square(w, h, 20, 15, 30);
    for compute in common::all_devices("orb square") {
        let corners = detect(&compute, &img, w, h, 40).unwrap();
        assert!(
            !corners.is_empty(),
            "{}: no corner found",
            compute.device_name()
        );
        // Every detection sits within 2 px of one of the square's 4 corners...
        let truth = [(20.0, 15.0), (49.0, 15.0), (20.0, 44.0), (49.0, 44.0)];
        for c in &corners {
            let near = truth
                .iter()
                .any(|&(x, y)| (c.x as f64 - x).abs() <= 2.0 && (c.y as f64 - y).abs() <= 2.0);
            assert!(
                near,
                "{}: spurious corner at ({}, {})",
                compute.device_name(),
                c.x,
                c.y
            );
        }
        // ... and each corner of the square is found.
        for &(x, y) in &truth {
            let found = corners
                .iter()
                .any(|c| (c.x as f64 - x).abs() <= 2.0 && (c.y as f64 - y).abs() <= 2.0);
            assert!(found, "{}: corner ({x}, {y}) missed", compute.device_name());
        }
        // A flat image and a straight edge have none.
        assert!(detect(&compute, &vec![128; (w * h) as usize], w, h, 10)
            .unwrap()
            .is_empty());
        let edge: Vec<u8> = (0..h)
            .flat_map(|_| (0..w).map(|x| if x < 40 { 20 } else { 230 }))
            .collect();
        assert!(detect(&compute, &edge, w, h, 40).unwrap().is_empty());
    }
}

#[test]
fn wrong_sizes_are_errors() {
    let c = omnisplat::gpu::Compute::Cpu;
    assert!(detect(&c, &[0u8; 10], 4, 4, 20).is_err());
    assert!(detect(&c, &[], 0, 0, 20).unwrap().is_empty());
}

fn texture(w: u32, h: u32) -> Vec<u8> {
    use omnisplat::synth::rng::fbm;
    (0..h)
        .flat_map(|y| (0..w).map(move |x| (255.0 * fbm(9, x as f64 / 6.0, y as f64 / 6.0)) as u8))
        .collect()
}

/// Rotate a square image by 90° clockwise (exact pixel permutation).
fn rot90(img: &[u8], n: u32) -> Vec<u8> {
    let n = n as usize;
    let mut out = vec![0; n * n];
    for y in 0..n {
        for x in 0..n {
            out[x * n + (n - 1 - y)] = img[y * n + x];
        }
    }
    out
}

#[test]
fn descriptors_survive_rotation_and_matching_finds_the_partners() {
    use omnisplat::kernels::orb_describe::{describe, hamming};
    use omnisplat::kernels::orb_fast::detect;
    use omnisplat::kernels::orb_match::match_descriptors;
    let n = 160u32;
    let img = texture(n, n);
    let rotated = rot90(&img, n);
    for compute in common::all_devices("orb describe") {
        // Keypoints away from the border, and where they go under the rotation.
        let kps: Vec<(u32, u32)> = detect(&compute, &img, n, n, 12)
            .unwrap()
            .into_iter()
            .filter(|c| (30..n - 30).contains(&c.x) && (30..n - 30).contains(&c.y))
            .map(|c| (c.x, c.y))
            .collect();
        assert!(kps.len() > 20, "{} keypoints", kps.len());
        let moved: Vec<(u32, u32)> = kps.iter().map(|&(x, y)| (n - 1 - y, x)).collect();
        let (a, _) = describe(&compute, &img, n, n, &kps).unwrap();
        let (b, _) = describe(&compute, &rotated, n, n, &moved).unwrap();
        let same: Vec<u32> = a.iter().zip(&b).map(|(p, q)| hamming(p, q)).collect();
        let mut sorted = same.clone();
        sorted.sort_unstable();
        let median_same = sorted[sorted.len() / 2];
        let median_other = {
            let mut v: Vec<u32> = (0..a.len())
                .map(|i| hamming(&a[i], &b[(i + 7) % b.len()]))
                .collect();
            v.sort_unstable();
            v[v.len() / 2]
        };
        eprintln!(
            "{}: median Hamming same point {median_same}, other points {median_other}",
            compute.device_name()
        );
        assert!(
            median_same < 40 && median_other > 90,
            "rotation invariance lost: {median_same} vs {median_other}"
        );
        // Matching the rotated image's descriptors back finds the right partners.
        let matches = match_descriptors(&compute, &a, &b, 0.8).unwrap();
        let right = matches.iter().filter(|(i, j, _)| i == j).count();
        assert!(
            matches.len() > kps.len() / 3 && right * 10 >= matches.len() * 9,
            "{right} of {} matches right",
            matches.len()
        );
    }
}

// ---------- pyramid ----------

#[test]
fn the_pyramid_averages_footprints_and_rejects_bad_sizes() {
    use omnisplat::kernels::orb_pyramid::{downsample, level_size};
    let img: Vec<u8> = (0..8 * 6).map(|i| (i * 5) as u8).collect();
    for compute in common::all_devices("orb pyramid") {
        // s = 2: exact 2x2 means (ties up).
        let half = downsample(&compute, &img, 8, 6, 2.0).unwrap();
        assert_eq!((half.width, half.height), (4, 3));
        for y in 0..3usize {
            for x in 0..4usize {
                let s: u32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                    .iter()
                    .map(|&(dx, dy)| img[(2 * y + dy) * 8 + 2 * x + dx] as u32)
                    .sum();
                assert_eq!(half.pixels[y * 4 + x] as u32, (s + 2) / 4, "({x}, {y})");
            }
        }
        // A 1x1 image stays one pixel; an empty one stays empty.
        assert_eq!(downsample(&compute, &[77], 1, 1, 1.2).unwrap().pixels, [77]);
        assert!(downsample(&compute, &[], 0, 0, 1.2)
            .unwrap()
            .pixels
            .is_empty());
        // Bad sizes and scales are errors, not panics.
        assert!(downsample(&compute, &img, 8, 5, 2.0).is_err());
        for s in [1.0, 0.5, -2.0, f32::NAN, f32::INFINITY] {
            assert!(downsample(&compute, &img, 8, 6, s).is_err(), "scale {s}");
        }
        assert!(downsample(&compute, &[0; 70_000], 70_000, 1, 2.0).is_err());
    }
    assert_eq!(level_size(1920, 1920, 1.2).unwrap(), (1600, 1600));
    assert_eq!(level_size(1000, 501, 2.0).unwrap(), (500, 251));
}

#[test]
fn a_pyramid_level_keeps_the_documented_geometry() {
    // A bright 3x3 block: its centroid on a level maps back to level 0 by
    // x0 = (x + 0.5) s - 0.5, within the quantisation of the resampler.
    use omnisplat::kernels::orb_pyramid::downsample;
    let (w, h) = (120u32, 90u32);
    let (bx, by) = (61.0f64, 40.0f64);
    let img: Vec<u8> = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as f64, (i / w) as f64);
            if (x - bx).abs() <= 1.0 && (y - by).abs() <= 1.0 {
                250
            } else {
                10
            }
        })
        .collect();
    for s in [1.2f32, 1.728, 2.5, 3.583] {
        let l = downsample(&omnisplat::gpu::Compute::Cpu, &img, w, h, s).unwrap();
        let (mut sum, mut mx, mut my) = (0.0, 0.0, 0.0);
        for (i, &p) in l.pixels.iter().enumerate() {
            let v = (p as f64 - 10.0).max(0.0);
            sum += v;
            mx += v * (i as u32 % l.width) as f64;
            my += v * (i as u32 / l.width) as f64;
        }
        let (sx, sy) = (w as f64 / l.width as f64, h as f64 / l.height as f64);
        let x0 = (mx / sum + 0.5) * sx - 0.5;
        let y0 = (my / sum + 0.5) * sy - 0.5;
        assert!(
            (x0 - bx).abs() < 0.1 * s as f64 && (y0 - by).abs() < 0.1 * s as f64,
            "s = {s}: centroid maps to ({x0:.2}, {y0:.2}), block at ({bx}, {by})"
        );
    }
}

// ---------- the SfM extractor ----------

use glam::{DMat3, DVec2, DVec3};
use omnisplat::gpu::Compute;
use omnisplat::sfm::features::{extract, gray, Features, OrbParams};

const FACE: u32 = 384;

/// A cube face of the synthetic campus (rendered, never stored): the R face
/// of the first frame, buildings, trees, road markings.
fn campus_face() -> Vec<u8> {
    use omnisplat::geometry::cubemap::Face;
    use omnisplat::kernels::erp_cubemap::{erp_to_face_reference, Filter};
    use omnisplat::synth::{render, scene::Scene, trajectory};
    let scene = Scene::campus(1);
    let pose = trajectory::rig_pose(0) * omnisplat::synth::true_extrinsic().inverse();
    let (erp, _) = render::render_erp(&scene, &pose, 4 * FACE);
    gray(&erp_to_face_reference(
        &erp,
        Face::R,
        FACE,
        Filter::Bilinear,
    ))
}

/// Faces F and L of one real panorama in ../shared, when it is there:
/// grey, shrunk to 1536x768 with the pyramid kernel, then cut.
fn real_faces() -> Option<Vec<(String, Vec<u8>)>> {
    use omnisplat::geometry::cubemap::Face;
    use omnisplat::io::image::{load_image, PackedImage};
    use omnisplat::kernels::erp_cubemap::{erp_to_face_reference, Filter};
    use omnisplat::kernels::orb_pyramid::downsample;
    let path = common::shared_data_or_skip(
        "orb_features_repeat_on_real_panorama_faces",
        "real-erp/R0010939.jpg",
    )?;
    let erp = load_image(&path).unwrap();
    let small = downsample(&Compute::Cpu, &gray(&erp), erp.width, erp.height, 3.5).unwrap();
    let packed = PackedImage::new(
        small.width,
        small.height,
        small
            .pixels
            .iter()
            .map(|&g| u32::from_le_bytes([g, g, g, 255]))
            .collect(),
    );
    Some(
        [Face::F, Face::L]
            .iter()
            .map(|&f| {
                let face = erp_to_face_reference(&packed, f, FACE, Filter::Bilinear);
                (format!("R0010939 face {}", f.letter()), gray(&face))
            })
            .collect(),
    )
}

fn apply(h: &DMat3, p: DVec2) -> DVec2 {
    let q = *h * DVec3::new(p.x, p.y, 1.0);
    DVec2::new(q.x / q.z, q.y / q.z)
}

/// `m` (row-major) about the image centre.
fn about_centre(m: [[f64; 3]; 3]) -> DMat3 {
    let c = (FACE as f64 - 1.0) / 2.0;
    let t = |d: f64| DMat3::from_cols(DVec3::X, DVec3::Y, DVec3::new(d, d, 1.0));
    let m = DMat3::from_cols_array_2d(&m).transpose();
    t(c) * m * t(-c)
}

fn rotation(deg: f64) -> DMat3 {
    let (s, c) = deg.to_radians().sin_cos();
    about_centre([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
}

fn scaling(k: f64) -> DMat3 {
    about_centre([[k, 0.0, 0.0], [0.0, k, 0.0], [0.0, 0.0, 1.0]])
}

fn perspective() -> DMat3 {
    about_centre([[1.0, 0.06, 0.0], [-0.04, 0.97, 0.0], [4e-4, -3e-4, 1.0]])
}

/// B(q) = A(H^-1 q): bilinear, 3x3 supersampled (so the 0.7 shrink is not
/// aliased), 128 outside A.
fn warp(a: &[u8], h: &DMat3) -> Vec<u8> {
    let n = FACE as usize;
    let inv = h.inverse();
    let sample = |p: DVec2| -> f64 {
        if p.x < 0.0 || p.y < 0.0 || p.x > n as f64 - 1.0 || p.y > n as f64 - 1.0 {
            return 128.0;
        }
        let (x0, y0) = (p.x.floor() as usize, p.y.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(n - 1), (y0 + 1).min(n - 1));
        let (fx, fy) = (p.x - x0 as f64, p.y - y0 as f64);
        let v = |x: usize, y: usize| a[y * n + x] as f64;
        (v(x0, y0) * (1.0 - fx) + v(x1, y0) * fx) * (1.0 - fy)
            + (v(x0, y1) * (1.0 - fx) + v(x1, y1) * fx) * fy
    };
    (0..n * n)
        .map(|i| {
            let (x, y) = ((i % n) as f64, (i / n) as f64);
            let mut s = 0.0;
            for dy in [-1.0 / 3.0, 0.0, 1.0 / 3.0] {
                for dx in [-1.0 / 3.0, 0.0, 1.0 / 3.0] {
                    s += sample(apply(&inv, DVec2::new(x + dx, y + dy)));
                }
            }
            (s / 9.0 + 0.5) as u8
        })
        .collect()
}

#[derive(Debug, Clone, Copy)]
struct Quality {
    repeatability: f64,
    precision: f64,
    matches: usize,
    features: (usize, usize),
}

/// Repeatability: the share of keypoints in the common region (20 px inside
/// both images) with a keypoint of the other image within 2.5 px once
/// warped (distances in B's level-0 pixels). Precision: the share of the
/// mutual and ratio-test (0.8) matches whose A point lies in the common
/// region that the homography confirms within 3 px.
fn quality(a: &Features, b: &Features, h: &DMat3) -> Quality {
    let inv = h.inverse();
    let n = FACE as f64;
    let inside = |p: DVec2| p.x >= 20.0 && p.y >= 20.0 && p.x <= n - 21.0 && p.y <= n - 21.0;
    let pa: Vec<DVec2> = a
        .keypoints
        .iter()
        .map(|k| DVec2::new(k.x as f64, k.y as f64))
        .collect();
    let pb: Vec<DVec2> = b
        .keypoints
        .iter()
        .map(|k| DVec2::new(k.x as f64, k.y as f64))
        .collect();
    let wa: Vec<DVec2> = pa.iter().map(|&p| apply(h, p)).collect();
    let common_a: Vec<bool> = pa
        .iter()
        .zip(&wa)
        .map(|(&p, &q)| inside(p) && inside(q))
        .collect();
    let common_b: Vec<bool> = pb
        .iter()
        .map(|&q| inside(q) && inside(apply(&inv, q)))
        .collect();
    let near = |q: DVec2, set: &[DVec2]| set.iter().any(|&r| r.distance(q) <= 2.5);
    let mut hits = 0;
    for (i, &q) in wa.iter().enumerate() {
        if common_a[i] && near(q, &pb) {
            hits += 1;
        }
    }
    for (j, &q) in pb.iter().enumerate() {
        if common_b[j] && near(q, &wa) {
            hits += 1;
        }
    }
    let eligible =
        common_a.iter().filter(|&&c| c).count() + common_b.iter().filter(|&&c| c).count();
    let matches: Vec<(u32, u32, u32)> = omnisplat::kernels::orb_match::match_descriptors(
        &Compute::Cpu,
        &a.descriptors,
        &b.descriptors,
        0.8,
    )
    .unwrap()
    .into_iter()
    .filter(|&(i, _, _)| common_a[i as usize])
    .collect();
    let good = matches
        .iter()
        .filter(|&&(i, j, _)| wa[i as usize].distance(pb[j as usize]) <= 3.0)
        .count();
    Quality {
        repeatability: hits as f64 / eligible.max(1) as f64,
        precision: good as f64 / matches.len().max(1) as f64,
        matches: matches.len(),
        features: (a.len(), b.len()),
    }
}

fn measure(name: &str, img: &[u8], warp_name: &str, h: &DMat3, params: &OrbParams) -> Quality {
    let b = warp(img, h);
    let fa = extract(&Compute::Cpu, img, FACE, FACE, params).unwrap();
    let fb = extract(&Compute::Cpu, &b, FACE, FACE, params).unwrap();
    let q = quality(&fa, &fb, h);
    eprintln!(
        "{name}, {warp_name}, {} levels: repeatability {:.3}, precision {:.3} of {} matches, {:?} features",
        params.levels, q.repeatability, q.precision, q.matches, q.features
    );
    q
}

// Floors, calibrated on the campus face and the two real faces (measured
// values in the comments of the tests below). With level coordinates left
// unscaled, or levels shrunk by one scale step more than they are mapped
// back by, repeatability falls to 0.26-0.61 or precision to 0.00-0.62;
// with the orientation fixed at (1, 0), the 30° rotation keeps 3-4 matches.
const REPEATABILITY: f64 = 0.65;
const PRECISION: f64 = 0.9;
const MIN_MATCHES: usize = 100;
/// Measured +0.11 to +0.18 at scale 0.7 over one level.
const REPEATABILITY_GAIN: f64 = 0.07;
/// Correct matches at scale 0.7: measured 9x to 140x those of one level.
const MATCH_GAIN: f64 = 4.0;

/// Checks the three warps against the floors, then that one level instead
/// of the pyramid loses clearly at scale 0.7.
fn check_warps(name: &str, img: &[u8]) {
    let params = OrbParams::default();
    let warps = [
        ("rotation 30°", rotation(30.0)),
        ("scale 0.7", scaling(0.7)),
        ("perspective", perspective()),
    ];
    let mut at_07 = None;
    for (warp_name, h) in &warps {
        let q = measure(name, img, warp_name, h, &params);
        assert!(
            q.repeatability >= REPEATABILITY
                && q.precision >= PRECISION
                && q.matches >= MIN_MATCHES,
            "{name}, {warp_name}: {q:?} below the floors \
             ({REPEATABILITY}, {PRECISION}, {MIN_MATCHES} matches)"
        );
        if *warp_name == "scale 0.7" {
            at_07 = Some(q);
        }
    }
    let with = at_07.unwrap();
    let single = OrbParams {
        levels: 1,
        ..params
    };
    let without = measure(name, img, "scale 0.7", &scaling(0.7), &single);
    assert!(
        with.repeatability >= without.repeatability + REPEATABILITY_GAIN,
        "{name}: the pyramid does not help at scale 0.7: {with:?} vs one level {without:?}"
    );
    let correct = |q: Quality| q.precision * q.matches as f64;
    assert!(
        correct(with) >= MATCH_GAIN * correct(without),
        "{name}: the pyramid does not help matching at scale 0.7: {with:?} vs one level {without:?}"
    );
}

/// Measured (CPU): rotation 30° 0.777 / 0.988 of 241 matches, scale 0.7
/// 0.823 / 0.991 of 212, perspective 0.870 / 0.976 of 248; one level at 0.7:
/// 0.642 / 0.957 of 23.
#[test]
fn orb_features_repeat_under_rotation_scale_and_perspective_on_the_synthetic_campus() {
    check_warps("campus face", &campus_face());
}

/// Measured (CPU), face F: 0.862 / 0.997 of 632, 0.822 / 0.998 of 429,
/// 0.882 / 0.997 of 668, one level 0.708 / 0.500 of 6; face L: 0.902 / 0.980
/// of 553, 0.906 / 0.996 of 484, 0.914 / 0.991 of 634, one level 0.739 /
/// 0.867 of 15.
#[test]
fn orb_features_repeat_on_real_panorama_faces() {
    let Some(faces) = real_faces() else {
        return;
    };
    for (name, img) in faces {
        check_warps(&name, &img);
    }
}

#[test]
fn level_keypoints_map_back_to_level_0_exactly() {
    // Doubling every pixel of A makes A the exact level 1 (s = 2) of the
    // doubled image, so its level-1 keypoints are A's level-0 keypoints at
    // x0 = (x + 0.5) 2 - 0.5, with the same descriptors.
    let a = campus_face();
    let n = FACE as usize;
    let big: Vec<u8> = (0..4 * n * n)
        .map(|i| a[(i / (2 * n) / 2) * n + (i % (2 * n)) / 2])
        .collect();
    let all = |levels| OrbParams {
        levels,
        scale_factor: 2.0,
        max_features: 1_000_000,
        grid: 1,
        ..Default::default()
    };
    let fa = extract(&Compute::Cpu, &a, FACE, FACE, &all(1)).unwrap();
    let fb = extract(&Compute::Cpu, &big, 2 * FACE, 2 * FACE, &all(2)).unwrap();
    let key = |k: &omnisplat::sfm::features::Keypoint| (k.x.to_bits(), k.y.to_bits());
    let mut want: Vec<_> = fa
        .keypoints
        .iter()
        .zip(&fa.descriptors)
        .map(|(k, d)| ((2.0 * k.x + 0.5).to_bits(), (2.0 * k.y + 0.5).to_bits(), *d))
        .collect();
    let mut got: Vec<_> = fb
        .keypoints
        .iter()
        .zip(&fb.descriptors)
        .filter(|(k, _)| k.level == 1)
        .map(|(k, d)| (key(k).0, key(k).1, *d))
        .collect();
    want.sort_unstable();
    got.sort_unstable();
    assert!(want.len() > 100, "{} keypoints", want.len());
    assert_eq!(got.len(), want.len());
    assert!(got == want, "level-1 keypoints do not map onto level 0");
}

#[test]
fn the_cpu_and_gpu_extractors_find_the_same_keypoints() {
    let Some(gpu) = common::gpu_or_skip("orb extractor") else {
        return;
    };
    let a = campus_face();
    let b = warp(&a, &rotation(30.0));
    for (name, img) in [("campus face", &a), ("rotated campus face", &b)] {
        let params = OrbParams::default();
        let c = extract(&Compute::Cpu, img, FACE, FACE, &params).unwrap();
        let g = extract(&gpu, img, FACE, FACE, &params).unwrap();
        assert!(c.len() > 300, "{name}: {} keypoints", c.len());
        let pos = |f: &Features| -> Vec<(u8, u32, u32)> {
            f.keypoints
                .iter()
                .map(|k| (k.level, k.x.to_bits(), k.y.to_bits()))
                .collect()
        };
        assert_eq!(pos(&c), pos(&g), "{name}: keypoints differ");
        for (i, (kc, kg)) in c.keypoints.iter().zip(&g.keypoints).enumerate() {
            let bits =
                omnisplat::kernels::orb_describe::hamming(&c.descriptors[i], &g.descriptors[i]);
            assert!(
                bits <= 4
                    && (kc.cos - kg.cos).abs() <= 1e-4
                    && (kc.sin - kg.sin).abs() <= 1e-4
                    && (kc.score - kg.score).abs() <= 1e-4 * kc.score.abs().max(1.0),
                "{name}, keypoint {i}: cpu {kc:?} vs gpu {kg:?}, descriptors {bits} bits apart"
            );
        }
        eprintln!("{name}: {} keypoints, identical on cpu and gpu", c.len());
    }
}

/// A face is one batch with one wait when its pyramid's survivors fit one
/// binding (the selection runs on the device); otherwise the extractor
/// selects on the host between three waits. Both give the CPU's keypoints.
#[test]
fn the_device_selection_and_its_host_fallback_agree_with_the_cpu() {
    let Some(gpu) = common::gpu_or_skip("orb selection fallback") else {
        return;
    };
    let img = campus_face();
    let params = OrbParams::default();
    let cpu = extract(&Compute::Cpu, &img, FACE, FACE, &params).unwrap();
    // One level's f32 arrays fit a binding here, all levels' survivors do not.
    let capped = Compute::open_with(
        omnisplat::gpu::DeviceChoice::Gpu,
        omnisplat::gpu::GpuOptions {
            binding_cap_bytes: Some(FACE as u64 * FACE as u64 * 4),
            sentinel: Some(0xDEAD_BEEF),
            ..Default::default()
        },
    )
    .unwrap();
    let mut waits = Vec::new();
    for compute in [&gpu, &capped] {
        let before = compute.traffic().host_waits;
        let got = extract(compute, &img, FACE, FACE, &params).unwrap();
        waits.push(compute.traffic().host_waits - before);
        let key = |f: &Features| -> Vec<(u8, u32, u32)> {
            f.keypoints
                .iter()
                .map(|k| (k.level, k.x.to_bits(), k.y.to_bits()))
                .collect()
        };
        assert_eq!(
            key(&cpu),
            key(&got),
            "keypoints differ ({} waits)",
            waits.last().unwrap()
        );
    }
    // The pyramid itself is submitted without a wait.
    assert_eq!(
        waits,
        vec![1, 3],
        "device selection, then the host fallback"
    );
}

#[test]
fn the_extractor_rejects_bad_input_and_handles_tiny_images() {
    let c = Compute::Cpu;
    let p = OrbParams::default();
    assert!(extract(&c, &[0; 10], 4, 4, &p).is_err());
    for bad in [
        OrbParams {
            levels: 0,
            ..p.clone()
        },
        OrbParams {
            scale_factor: 1.0,
            ..p.clone()
        },
        OrbParams {
            scale_factor: f32::NAN,
            ..p.clone()
        },
        OrbParams {
            grid: 0,
            ..p.clone()
        },
    ] {
        assert!(extract(&c, &[0; 64 * 64], 64, 64, &bad).is_err(), "{bad:?}");
    }
    assert!(extract(&c, &[], 0, 0, &p).unwrap().is_empty());
    assert!(extract(&c, &[9; 20 * 20], 20, 20, &p).unwrap().is_empty());
    // Budget and order: at most max_features, strongest first.
    let img = campus_face();
    let few = OrbParams {
        max_features: 150,
        ..p
    };
    let f = extract(&c, &img, FACE, FACE, &few).unwrap();
    assert_eq!(f.len(), 150);
    assert_eq!(f.descriptors.len(), 150);
    assert!(f.keypoints.windows(2).all(|w| w[0].score >= w[1].score));
    assert!(f.keypoints.iter().any(|k| k.level > 0));
    // Spread: no 8x8 cell of the face holds more than a fifth of them.
    let mut cells = [0usize; 64];
    for k in &f.keypoints {
        cells[(k.y as usize * 8 / FACE as usize) * 8 + k.x as usize * 8 / FACE as usize] += 1;
    }
    assert!(cells.iter().all(|&n| n <= 30), "{cells:?}");
}

/// The CPU fast path (compass pre-test, Harris and suppression on candidates
/// only) finds exactly the reference's corners with the reference's scores.
#[test]
fn the_fast_cpu_detector_equals_the_reference() {
    use omnisplat::kernels::conformance::random_words;
    use omnisplat::kernels::cpu_simd::Simd;
    use omnisplat::kernels::orb_fast::{
        detect_cpu, detect_cpu_with, fast_harris_reference, nms_reference,
    };
    let blocky = |w: u32, h: u32, seed: u64| -> Vec<u8> {
        // Random 5x5 blocks: many corners, many equal-score ties.
        let r = random_words((w * h) as u64, seed);
        (0..h)
            .flat_map(|y| (0..w).map(move |x| (x / 5 + 97 * (y / 5)) as usize))
            .map(|b| (r[b % r.len()] & 0xff) as u8)
            .collect()
    };
    let noise = |w: u32, h: u32, seed: u64| -> Vec<u8> {
        random_words((w * h) as u64, seed)
            .iter()
            .map(|v| (v & 0xff) as u8)
            .collect()
    };
    let cases: Vec<(Vec<u8>, u32, u32, u8)> = vec![
        (blocky(200, 150, 1), 200, 150, 20),
        (noise(97, 61, 2), 97, 61, 40),
        (square(80, 60, 20, 15, 30), 80, 60, 40),
        (vec![128; 50 * 40], 50, 40, 10),
        (
            [0, 255].repeat(13 * 13 / 2 + 1)[..13 * 13].to_vec(),
            13,
            13,
            5,
        ),
        (vec![7; 12 * 12], 12, 12, 0),
        // Rows of exactly one, and of one more than, a 16-pixel group of
        // the vector pre-test, and a row too short for any group.
        (blocky(28, 30, 7), 28, 30, 10),
        (blocky(29, 31, 8), 29, 31, 10),
        (noise(27, 20, 9), 27, 20, 30),
        // Thresholds where c + t and c - t saturate a byte; t = 0.
        (noise(61, 40, 10), 61, 40, 200),
        (noise(61, 40, 11), 61, 40, 255),
        (noise(45, 33, 12), 45, 33, 0),
        (blocky(120, 90, 13), 120, 90, 0),
    ];
    for (img, w, h, t) in cases {
        let kept = nms_reference(&fast_harris_reference(&img, w, h, t).unwrap(), w, h);
        let want: Vec<(u32, u32, f32)> = kept
            .iter()
            .enumerate()
            .filter(|(_, &s)| s > 0.0)
            .map(|(i, &s)| (i as u32 % w, i as u32 / w, s))
            .collect();
        let corners = |c: Vec<omnisplat::kernels::orb_fast::Corner>| -> Vec<(u32, u32, f32)> {
            c.iter().map(|c| (c.x, c.y, c.score)).collect()
        };
        // Every instruction set this CPU has (the baseline included).
        for simd in Simd::available_here() {
            let fast = detect_cpu_with(simd, &img, w, h, t).unwrap();
            assert_eq!(corners(fast), want, "{w}x{h} threshold {t}, {simd:?}");
        }
        let got = corners(detect_cpu(&img, w, h, t).unwrap());
        assert_eq!(got, want, "{w}x{h} threshold {t}");
        if w == 200 {
            assert!(
                got.len() > 50,
                "the blocky image has corners: {}",
                got.len()
            );
        }
    }
    assert!(detect_cpu(&[0u8; 10], 4, 4, 20).is_err());
}

/// The separable CPU pyramid equals the reference's integer steps bit for bit.
#[test]
fn the_fast_cpu_pyramid_equals_the_reference() {
    use omnisplat::kernels::conformance::random_words;
    use omnisplat::kernels::cpu_simd::Simd;
    use omnisplat::kernels::orb_pyramid::{resample_cpu, resample_cpu_with, resample_reference};
    for &(w, h, ow, oh, seed) in &[
        (67u32, 45u32, 56u32, 38u32, 1u64),
        (200, 150, 167, 125, 2),
        (200, 150, 56, 42, 3),
        (31, 17, 31, 17, 4),
        (9, 7, 1, 1, 5),
        (1, 1, 1, 1, 6),
        (640, 3, 179, 1, 7),
        (1920, 16, 1600, 13, 8),
        (1000, 997, 279, 278, 9),
        // Footprints wider than the unrolled tap counts.
        (200, 150, 20, 15, 10),
        (121, 50, 20, 9, 11),
        // A width whose divisor has no 32-bit reciprocal (the reference runs).
        (50_000, 2, 7, 1, 12),
    ] {
        let random: Vec<u8> = random_words((w * h) as u64, seed)
            .iter()
            .map(|v| (v & 0xff) as u8)
            .collect();
        // Random levels, and the extremes where a rounding would show first.
        for img in [
            random,
            vec![255; (w * h) as usize],
            vec![0; (w * h) as usize],
        ] {
            let want = resample_reference(&img, w, h, ow, oh).unwrap();
            for simd in Simd::available_here() {
                let fast = resample_cpu_with(simd, &img, w, h, ow, oh).unwrap();
                assert_eq!(fast, want, "{w}x{h} -> {ow}x{oh}, {simd:?}");
            }
            assert_eq!(resample_cpu(&img, w, h, ow, oh).unwrap(), want);
        }
    }
    assert!(resample_cpu(&[0u8; 6], 3, 2, 4, 2).is_err());
}

/// The CPU describer (integer moments and no clamping inside the image, the
/// reference's steps near the border) equals the reference bit for bit.
#[test]
fn the_fast_cpu_describer_equals_the_reference() {
    use omnisplat::kernels::conformance::random_words;
    use omnisplat::kernels::cpu_simd::Simd;
    use omnisplat::kernels::orb_describe::{describe_cpu, describe_cpu_with, describe_reference};
    let (w, h) = (97u32, 70u32);
    let noise: Vec<u8> = random_words((w * h) as u64, 3)
        .iter()
        .map(|v| (v & 0xff) as u8)
        .collect();
    let images = [
        ("noise", noise),
        ("texture", texture(w, h)),
        ("square", square(w, h, 30, 20, 25)),
        ("flat", vec![200; (w * h) as usize]),
        ("zeros", vec![0; (w * h) as usize]),
    ];
    // Every pixel of a few rows and columns: the border, either side of the
    // 19-pixel reach of the unclamped path, and the interior.
    let mut keypoints = Vec::new();
    for y in [0, 1, 15, 18, 19, 20, 35, h - 21, h - 20, h - 19, h - 1] {
        keypoints.extend((0..w).map(|x| (x, y)));
    }
    for x in [0, 18, 19, 20, 48, w - 20, w - 19, w - 1] {
        keypoints.extend((0..h).map(|y| (x, y)));
    }
    // Orientations compared as bits (so that 0.0 and -0.0 would differ).
    let bits = |(d, a): omnisplat::kernels::orb_describe::Described| {
        let a: Vec<(u32, u32)> = a.iter().map(|c| (c.0.to_bits(), c.1.to_bits())).collect();
        (d, a)
    };
    for (name, img) in &images {
        let want = bits(describe_reference(img, w, h, &keypoints).unwrap());
        for simd in Simd::available_here() {
            let got = bits(describe_cpu_with(simd, img, w, h, &keypoints).unwrap());
            assert!(got == want, "{name}, {simd:?}: descriptors differ");
        }
        let got = bits(describe_cpu(img, w, h, &keypoints).unwrap());
        assert!(got == want, "{name}");
    }
}
