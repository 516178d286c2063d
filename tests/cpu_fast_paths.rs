//! The CPU fast paths return exactly what their plain references return:
//! the ERP -> cubemap gather through a precomputed `CubemapMap` equals
//! `erp_to_face_reference` bit for bit, and the parallel PRISM equals
//! `sweep_reference` (same bins, same survivors), and the parallel colorize
//! equals `colorize_reference` (same frame, colour and range for every
//! point). Small inputs, so the file runs in a few seconds.

use std::sync::Arc;

use omnisplat::geometry::cubemap::Face;
use omnisplat::gpu::Compute;
use omnisplat::io::image::PackedImage;
use omnisplat::kernels::colorize::colorize;
use omnisplat::kernels::conformance::{case_image, random_words};
use omnisplat::kernels::erp_cubemap::{erp_to_cubemap, erp_to_face_reference, Filter};
use omnisplat::kernels::erp_cubemap_cpu::{erp_to_cubemap_cpu, CubemapMap};
use omnisplat::kernels::prism::{
    sweep, sweep_cpu, sweep_reference, ColourSpace, PrismOptions, PrismSelection,
};

const FILTERS: [Filter; 2] = [Filter::Bilinear, Filter::Nearest];

/// Assert that `faces` are the reference's six faces of `erp`, word for word.
fn assert_reference_faces(faces: &[PackedImage], erp: &PackedImage, size: u32, filter: Filter) {
    assert_eq!(faces.len(), 6);
    for (face, got) in Face::ALL.iter().zip(faces) {
        let want = erp_to_face_reference(erp, *face, size, filter);
        assert_eq!((got.width, got.height), (size, size));
        if let Some(at) = got
            .pixels
            .iter()
            .zip(&want.pixels)
            .position(|(a, b)| a != b)
        {
            panic!(
                "{}x{} -> {size}² {filter:?}, face {face:?}, pixel ({}, {}): {:08x} != reference {:08x}",
                erp.width,
                erp.height,
                at as u32 % size,
                at as u32 / size,
                got.pixels[at],
                want.pixels[at]
            );
        }
    }
}

/// Tiny, odd and uneven shapes (a 2x1 panorama, face sizes 1, 3, 37, a face
/// larger than the panorama's quarter width), random noise (so any different
/// texel or weight shows) and the smooth field, both filters.
#[test]
fn cubemap_map_equals_reference_bit_for_bit() {
    let shapes = [
        (2, 1),
        (2, 3),
        (6, 5),
        (30, 7),
        (64, 37),
        (130, 37),
        (98, 64),
        (256, 64),
    ];
    for (seed, &(width, size)) in shapes.iter().enumerate() {
        for data in ["random", "smooth"] {
            let erp = case_image(width, width / 2, data, seed as u64 + 1).unwrap();
            for filter in FILTERS {
                let map = CubemapMap::new(width, width / 2, size, filter).unwrap();
                assert!(map.fits(width, width / 2, size, filter));
                assert_reference_faces(&map.faces(&erp).unwrap(), &erp, size, filter);
            }
        }
    }
}

/// One map converts every frame of its shape (here two different images).
#[test]
fn one_map_serves_every_frame_of_its_shape() {
    let map = CubemapMap::new(96, 48, 21, Filter::Bilinear).unwrap();
    for seed in [3, 4] {
        let erp = case_image(96, 48, "random", seed).unwrap();
        assert_reference_faces(&map.faces(&erp).unwrap(), &erp, 21, Filter::Bilinear);
    }
    assert_eq!(
        map.bytes(),
        6 * 21 * 21 * 8,
        "8 bytes (u, v) per face pixel"
    );
}

/// The slot keeps its map while the shape stays and rebuilds it when the
/// filter, face size or panorama size changes; every result is the reference.
#[test]
fn cpu_conversion_reuses_the_map_until_the_shape_changes() {
    let small = case_image(64, 32, "random", 5).unwrap();
    let large = case_image(72, 36, "random", 6).unwrap();
    let mut slot: Option<Arc<CubemapMap>> = None;
    let mut convert = |erp: &PackedImage, size, filter| {
        let faces = erp_to_cubemap_cpu(&mut slot, erp, size, filter).unwrap();
        assert_reference_faces(&faces, erp, size, filter);
        slot.clone().expect("a map was kept")
    };
    let first = convert(&small, 17, Filter::Bilinear);
    assert!(Arc::ptr_eq(&first, &convert(&small, 17, Filter::Bilinear)));
    let nearest = convert(&small, 17, Filter::Nearest);
    assert!(!Arc::ptr_eq(&first, &nearest));
    assert_eq!(nearest.filter(), Filter::Nearest);
    assert_eq!(convert(&small, 9, Filter::Nearest).face_size(), 9);
    assert!(convert(&large, 9, Filter::Nearest).fits(72, 36, 9, Filter::Nearest));
}

/// `erp_to_cubemap` on the CPU is the reference, also when shapes alternate.
#[test]
fn erp_to_cubemap_on_cpu_equals_reference() {
    for (width, size) in [(40, 11), (48, 37), (40, 11)] {
        let erp = case_image(width, width / 2, "random", width as u64).unwrap();
        for filter in FILTERS {
            let faces = erp_to_cubemap(&Compute::Cpu, &erp, size, filter).unwrap();
            assert_reference_faces(&faces, &erp, size, filter);
        }
    }
}

#[test]
fn map_rejects_bad_shapes_and_other_panoramas() {
    assert!(CubemapMap::new(30, 16, 8, Filter::Bilinear).is_err()); // not 2:1
    assert!(CubemapMap::new(32, 16, 0, Filter::Bilinear).is_err());
    let map = CubemapMap::new(32, 16, 8, Filter::Bilinear).unwrap();
    let other = case_image(64, 32, "smooth", 1).unwrap();
    assert!(map.faces(&other).is_err());
}

// ---------- PRISM ----------

fn rgb_of(w: u32) -> [u8; 3] {
    [w as u8, (w >> 8) as u8, (w >> 16) as u8]
}

/// Named colour sets: empty, one point, uniform random, a crowded palette of
/// 7 colours (bins far above n), each channel 0 or 255 (black included), and
/// all black.
fn colour_sets() -> Vec<(&'static str, Vec<[u8; 3]>)> {
    let palette: Vec<u32> = random_words(7, 99);
    vec![
        ("empty", Vec::new()),
        ("one point", vec![[12, 200, 7]]),
        (
            "random",
            random_words(6000, 1).into_iter().map(rgb_of).collect(),
        ),
        (
            "palette of 7",
            random_words(4000, 2)
                .into_iter()
                .map(|w| rgb_of(palette[(w % 7) as usize]))
                .collect(),
        ),
        (
            "extremes",
            random_words(3000, 3)
                .into_iter()
                .map(|w| [0, 1, 2].map(|c| if w >> c & 1 == 1 { 255 } else { 0 }))
                .collect(),
        ),
        ("black", vec![[0; 3]; 500]),
    ]
}

fn assert_same_selection(got: &PrismSelection, want: &PrismSelection, what: &str) {
    assert_eq!(got.bins, want.bins, "{what}: bins");
    assert_eq!(got.kept.len(), want.kept.len(), "{what}: number of n");
    for (k, (g, w)) in got.kept.iter().zip(&want.kept).enumerate() {
        assert_eq!(g, w, "{what}: survivors of n #{k}");
    }
}

/// rgb and chromaticity, bin widths from exact colours (q = 1: the sorting
/// path for rgb and chromaticity, 16.7 M and 65,537 bins) to two bins per
/// channel (the counting path), sweeps of several n (and none), seeds with
/// high bits.
#[test]
fn fast_prism_equals_reference() {
    let sweeps: [&[u32]; 4] = [&[10], &[1], &[1, 5, 10, 1000, 3], &[]];
    for (name, colours) in colour_sets() {
        for space in [ColourSpace::Rgb, ColourSpace::Chromaticity] {
            for q in [1, 2, 3, 8, 128] {
                for (s, ns) in sweeps.iter().enumerate() {
                    let options = PrismOptions {
                        n: 10,
                        q,
                        space,
                        seed: (s as u64) << 40 | q as u64,
                    };
                    let what = format!("{name}, {} q = {q}, ns = {ns:?}", space.name());
                    let want = sweep_reference(&colours, &options, ns);
                    assert_same_selection(&sweep_cpu(&colours, &options, ns), &want, &what);
                }
            }
        }
    }
}

/// `sweep` on the CPU device runs the fast path: the reference's answer,
/// and the options are still validated.
#[test]
fn sweep_on_cpu_equals_reference_and_validates() {
    let colours: Vec<[u8; 3]> = random_words(20_000, 8).into_iter().map(rgb_of).collect();
    let options = PrismOptions {
        n: 10,
        q: 8,
        space: ColourSpace::Rgb,
        seed: 1,
    };
    let ns = [10, 1, 2];
    let got = sweep(&Compute::Cpu, &colours, &options, &ns).unwrap();
    assert_same_selection(&got, &sweep_reference(&colours, &options, &ns), "sweep");
    assert!(sweep(&Compute::Cpu, &colours, &options, &[0]).is_err());
    let bad_q = PrismOptions { q: 0, ..options };
    assert!(sweep(&Compute::Cpu, &colours, &bad_q, &[1]).is_err());
}

/// The parallel counting sort splits the points into one chunk per thread
/// (here 5, of uneven bins, chunk lengths not a multiple of anything):
/// still the reference, for one n and a sweep.
#[test]
fn counting_sort_over_several_chunks_equals_reference() {
    let colours: Vec<[u8; 3]> = random_words(50_001, 9).into_iter().map(rgb_of).collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(5)
        .build()
        .unwrap();
    for (q, space) in [(16, ColourSpace::Rgb), (4, ColourSpace::Chromaticity)] {
        let options = PrismOptions {
            n: 10,
            q,
            space,
            seed: 77,
        };
        let ns = [3, 40];
        let got = pool.install(|| sweep_cpu(&colours, &options, &ns));
        let what = format!("{} q = {q}", space.name());
        assert_same_selection(&got, &sweep_reference(&colours, &options, &ns), &what);
    }
}

/// colorize on three threads (the depth buffer's minimum taken in any
/// order): the reference's frame, colour and range for every point, with
/// occluders, points behind them and points outside the near range.
#[test]
fn parallel_colorize_equals_reference() {
    use glam::{DQuat, DVec3};
    use omnisplat::geometry::pose::Se3;
    use omnisplat::kernels::colorize::{colorize_reference, ColorizeOptions, View};
    use omnisplat::kernels::colorize_cpu::colorize_cpu;
    let words = random_words(3 * 40_003, 5);
    let u = |k: usize| (words[k] >> 8) as f32 / (1u32 << 24) as f32;
    // Panorama axes as the world's: a slab of points 2 to 30 m ahead, half of
    // them on a wall at z = 6, some within the minimum range.
    let points: Vec<[f32; 3]> = (0..40_003)
        .map(|i| {
            let (a, b, c) = (u(3 * i), u(3 * i + 1), u(3 * i + 2));
            let z = if i % 2 == 0 { 6.0 } else { 0.5 + 29.5 * c };
            [16.0 * a - 8.0, 6.0 * b - 4.0, z]
        })
        .collect();
    let views = || -> Vec<omnisplat::Result<View>> {
        (0..3)
            .map(|k| {
                Ok(View {
                    image: case_image(1024, 512, "smooth", k).unwrap(),
                    cam_from_world: Se3::new(
                        DQuat::from_rotation_y(0.3 * k as f64),
                        DVec3::new(0.4 * k as f64, 0.1, -(k as f64)),
                    ),
                })
            })
            .collect()
    };
    let options = ColorizeOptions::default();
    let want = colorize_reference(&points, views(), &options).unwrap();
    let seen = want.seen();
    assert!(
        seen > points.len() / 10 && seen < points.len() * 9 / 10,
        "{seen} of {} seen: the case should hide some and show some",
        points.len()
    );
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap();
    let got = pool.install(|| colorize_cpu(&points, views(), &options).unwrap());
    assert!(
        got == want,
        "the parallel colorize differs from the reference"
    );
    assert!(colorize(&Compute::Cpu, &points, views(), &options).unwrap() == want);
}
