//! Bundle adjustment wall time on a synthetic rig drive: 30 six-face rigs,
//! 20,000 points, 150,000 observations (each point seen from up to 8
//! consecutive rigs, with 0.5 px noise), 5 Levenberg–Marquardt iterations
//! from the true rigs and points moved by 2 cm. The time goes to the
//! linearisation, the Schur complement into the dense 174 x 174 reduced
//! camera system (29 free rigs) and its Cholesky factorisation; the
//! throughput line is LM iterations per second.
//!
//!     cargo bench --bench bundle
//!     OMNISPLAT_BENCH_BA_POINTS=5000 cargo bench --bench bundle   # smaller problem
//!
//! CPU only: bundle adjustment has no GPU path.

mod common;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use glam::{DQuat, DVec2, DVec3};
use omnisplat::geometry::cubemap::Face;
use omnisplat::geometry::pose::Se3;
use omnisplat::sfm::bundle::{adjust, BundleOptions, Observation, Problem};
use omnisplat::synth::rng::{normal, Stream};

use common::env_or;

const FOCAL: f64 = 256.0;
const POSES: usize = 30;
/// Rigs a point is seen from (consecutive ones; 6 % of views are dropped).
const VIEWS: usize = 8;

/// The drive and its observations, seeded: the same problem on every run.
fn problem(n_points: usize) -> Problem {
    // face_from_rig of each face.
    let faces = Face::ALL.map(|f| f.rotation_pano_face().transpose());
    let mut rng = Stream::new(21, 5);
    let poses: Vec<Se3> = (0..POSES)
        .map(|k| {
            let kf = k as f64;
            Se3::new(
                DQuat::from_rotation_y(0.2 * kf),
                DVec3::new(0.5 * kf, 0.0, 0.3 * (0.5 * kf).sin()),
            )
            .inverse()
        })
        .collect();
    let max_observations = n_points * 15 / 2;
    let mut points = Vec::new();
    let mut observations = Vec::new();
    while points.len() < n_points {
        let x = DVec3::new(
            rng.uniform(-5.0, 20.0),
            rng.uniform(-3.0, 3.0),
            rng.uniform(-6.0, 6.0),
        );
        // Not inside a rig (the rig centre is the inverse's translation).
        if poses
            .iter()
            .any(|p| (x - p.inverse().translation).length() < 1.0)
        {
            continue;
        }
        let j = points.len();
        let g = DVec3::new(
            normal(rng.next_u64()),
            normal(rng.next_u64()),
            normal(rng.next_u64()),
        );
        points.push(x + g * 0.02);
        let first = (rng.next_u64() % (POSES - VIEWS) as u64) as usize;
        for (i, pose) in poses.iter().enumerate().skip(first).take(VIEWS) {
            if observations.len() >= max_observations {
                break;
            }
            if rng.chance(0.06) {
                continue;
            }
            let d = pose.transform_point(x);
            let f = faces[Face::for_direction(d).index()];
            let xf = f * d;
            let noise = DVec2::new(normal(rng.next_u64()), normal(rng.next_u64()));
            observations.push(Observation {
                pose: i,
                point: j,
                face_from_rig: f,
                xy: DVec2::new(xf.x / xf.z, xf.y / xf.z) + noise * (0.5 / FOCAL),
            });
        }
    }
    Problem {
        poses,
        points,
        observations,
        focal_px: FOCAL,
    }
}

fn bench(c: &mut Criterion) {
    let n_points = env_or("OMNISPLAT_BENCH_BA_POINTS", 20_000) as usize;
    let start = problem(n_points);
    // Exactly 5 steps (no early stop), the scale held by the last rig.
    let options = BundleOptions {
        max_iterations: 5,
        function_tolerance: 0.0,
        scale_anchor: Some(POSES - 1),
        ..BundleOptions::default()
    };
    let report = adjust(&mut start.clone(), &options).expect("bundle adjustment");
    eprintln!(
        "{} observations, {} points: {report:?}",
        start.observations.len(),
        start.points.len()
    );

    let mut group = c.benchmark_group(format!(
        "bundle_{POSES}_poses_{}_points_{}_observations",
        start.points.len(),
        start.observations.len()
    ));
    group.sample_size(10);
    // About half a second a call on two cores: 10 samples need more than
    // criterion's default 5 s.
    group.measurement_time(std::time::Duration::from_secs(10));
    group.throughput(Throughput::Elements(report.iterations as u64));
    group.bench_function(format!("cpu {} iterations", report.iterations), |b| {
        b.iter_batched(
            || start.clone(),
            |mut p| adjust(&mut p, &options).unwrap(),
            BatchSize::LargeInput,
        )
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
