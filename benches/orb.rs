//! ORB throughput: the pyramid alone (output pixels per second), the SfM extractor (pyramid, FAST + Harris + NMS, grid
//! spread, orientation + rotated BRIEF) on a 1920² cube face in features
//! per second, and brute-force matching (ratio test + mutual check) of
//! 5,000 x 5,000 descriptors in query descriptors per second, GPU vs CPU.
//!
//!     cargo bench --bench orb
//!     OMNISPLAT_BENCH_ORB_FACE=960 OMNISPLAT_BENCH_ORB_DESCRIPTORS=2000 cargo bench --bench orb
//!
//! The face is the R face of the synthetic campus (rendered at start-up,
//! a few seconds). GPU figures include every upload and readback.

mod common;

use criterion::{criterion_group, Criterion, Throughput};
use omnisplat::geometry::cubemap::Face;
use omnisplat::kernels::conformance::random_words;
use omnisplat::kernels::erp_cubemap::{erp_to_face_reference, Filter};
use omnisplat::kernels::orb_describe::Descriptor;
use omnisplat::kernels::orb_match::match_descriptors;
use omnisplat::kernels::orb_pyramid::{level_size, pyramid};
use omnisplat::sfm::features::{extract, gray, OrbParams};
use omnisplat::synth::{render, scene::Scene, trajectory};

use common::env_or;

/// The benchmark's face: the right face of the synthetic campus at the
/// drive's start, rendered at four times the face's side.
fn face_image(face: u32) -> Vec<u8> {
    let scene = Scene::campus(1);
    let pose = trajectory::rig_pose(0) * omnisplat::synth::true_extrinsic().inverse();
    let (erp, _) = render::render_erp(&scene, &pose, 4 * face);
    gray(&erp_to_face_reference(
        &erp,
        Face::R,
        face,
        Filter::Bilinear,
    ))
}

fn bench(c: &mut Criterion) {
    let face = env_or("OMNISPLAT_BENCH_ORB_FACE", 1920);
    let n_desc = env_or("OMNISPLAT_BENCH_ORB_DESCRIPTORS", 5000) as u64;
    let devices = common::devices("cpu reference");

    let img = face_image(face);
    let params = OrbParams::default();
    let features = extract(&devices[0].1, &img, face, face, &params)
        .unwrap()
        .len();
    eprintln!("{face}² face: {features} features ({params:?})");

    // The pyramid alone: the 7 levels the extractor shrinks, in output pixels.
    let scales: Vec<f32> = (1..params.levels as i32)
        .map(|l| params.scale_factor.powi(l))
        .collect();
    let level_pixels: u64 = scales
        .iter()
        .map(|&s| {
            let (w, h) = level_size(face, face, s).unwrap();
            w as u64 * h as u64
        })
        .sum();
    let mut group = c.benchmark_group(format!("orb_pyramid_{face}x{face}_{}_levels", scales.len()));
    group.sample_size(10);
    group.throughput(Throughput::Elements(level_pixels));
    for (name, dev) in &devices {
        group.bench_function(format!("pixels {name}"), |b| {
            b.iter(|| pyramid(dev, &img, face, face, &scales).unwrap())
        });
    }
    group.finish();

    let mut group = c.benchmark_group(format!("orb_extract_{face}x{face}"));
    group.sample_size(10);
    group.throughput(Throughput::Elements(features as u64));
    for (name, dev) in &devices {
        group.bench_function(format!("features {name}"), |b| {
            b.iter(|| extract(dev, &img, face, face, &params).unwrap())
        });
    }
    group.finish();

    // Train: random descriptors; queries: every other one a train descriptor
    // with 10 bits flipped (so matches exist), the rest random.
    let descs = |n: u64, seed: u64| -> Vec<Descriptor> {
        random_words(n * 8, seed)
            .chunks(8)
            .map(|c| std::array::from_fn(|k| c[k]))
            .collect()
    };
    let train = descs(n_desc, 7);
    let mut query = descs(n_desc, 8);
    for (i, q) in query.iter_mut().enumerate().step_by(2) {
        *q = train[(i * 7919) % train.len()];
        for b in 0..10 {
            q[b % 8] ^= 1 << ((i + 13 * b) % 32);
        }
    }
    let mut group = c.benchmark_group(format!("orb_match_{n_desc}x{n_desc}"));
    group.sample_size(10);
    group.throughput(Throughput::Elements(n_desc));
    for (name, dev) in &devices {
        let found = match_descriptors(dev, &query, &train, 0.8).unwrap().len();
        eprintln!("{name}: {found} matches of {n_desc} queries");
        group.bench_function(format!("queries {name}"), |b| {
            b.iter(|| match_descriptors(dev, &query, &train, 0.8).unwrap())
        });
    }
    group.finish();
    for (name, dev) in &devices {
        common::report_traffic(&format!("orb pyramid {name}"), dev, || {
            pyramid(dev, &img, face, face, &scales).unwrap();
        });
        common::report_traffic(&format!("orb extract {name}"), dev, || {
            extract(dev, &img, face, face, &params).unwrap();
        });
        common::report_traffic(&format!("orb match {name}"), dev, || {
            match_descriptors(dev, &query, &train, 0.8).unwrap();
        });
        if let Some(g) = dev.gpu() {
            eprintln!("{name}: peak device bytes {}", g.memory().peak_bytes);
        }
    }
}

criterion_group!(benches, bench);
/// Our CPU extractor on the benchmark's face beside OpenCV's ORB on the same
/// pixels (`benches/peers/orb_peer.py`), both the median of 10 calls.
fn compare_with_peer() {
    let face = env_or("OMNISPLAT_BENCH_ORB_FACE", 1920);
    let img = face_image(face);
    let params = OrbParams::default();
    let mut found = 0;
    let seconds = common::median_seconds(10, || {
        found = extract(&omnisplat::gpu::Compute::Cpu, &img, face, face, &params)
            .unwrap()
            .len()
    });
    println!(
        "\nOURS omnisplat ORB (cpu, {} threads): {found} features on {face}x{face} in {:.1} ms ({:.1} k features/s)",
        rayon::current_num_threads(),
        seconds * 1e3,
        found as f64 / seconds / 1e3
    );
    let path = std::env::temp_dir().join(format!("omnisplat-orb-face-{face}.png"));
    image::GrayImage::from_raw(face, face, img)
        .expect("face size")
        .save(&path)
        .expect("write the face for the peer");
    common::run_peer(
        "benches/peers/orb_peer.py",
        "cv2",
        "opencv-python-headless",
        &[path.to_string_lossy().into_owned(), "10".into()],
    );
}

fn main() {
    benches();
    criterion::Criterion::default()
        .configure_from_args()
        .final_summary();
    // `cargo test --benches` runs each benchmark once, without `--bench`: no peer there.
    if std::env::args().any(|a| a == "--bench") {
        compare_with_peer();
    }
}
