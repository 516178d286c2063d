//! Cloud registration, step by step (FPFH + RANSAC global registration, then
//! ICP), on the real scan pair in `../shared/data/real-lidar-pair` (when
//! present; a visible SKIPPED line otherwise) and on a synthetic street
//! corner with a known motion, on the CPU path and, where an adapter opens,
//! the GPU path.
//!
//!     cargo bench --bench align
//!     cargo bench --bench align -- cpu          # CPU path only
//!
//! First, one pass per device and cloud prints each step's wall time, the
//! error against the truth, and Open3D's fitness and inlier RMSE of the
//! result (at `eval_distance_m`); on the GPU also what one registration asks
//! of the device and the RTX 4080 cost model's price for it. Then criterion
//! times the whole registration (10 samples).

mod common;

use std::path::PathBuf;

use criterion::{Criterion, SamplingMode};
use glam::{DQuat, DVec3};
use omnisplat::align::register::{register_clouds, RegisterParams};
use omnisplat::geometry::pose::Se3;
use omnisplat::synth::rng::{hash3, normal};
use omnisplat::synth::street_corner::street_corner;

struct Case {
    name: String,
    source: Vec<DVec3>,
    target: Vec<DVec3>,
    truth: Se3,
    params: RegisterParams,
}

fn real_pair() -> Option<Case> {
    let dir = std::env::var_os("OMNISPLAT_SHARED_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared"))
        .join("data/real-lidar-pair");
    if !dir.is_dir() {
        eprintln!("SKIPPED: real pair ({} not present)", dir.display());
        return None;
    }
    let pair = omnisplat::io::scan_pair::read_scan_pair(&dir).expect("read the real pair");
    Some(Case {
        name: "real pair".into(),
        source: pair.source,
        target: pair.target,
        truth: pair.target_from_source,
        params: RegisterParams::scan_to_scan(),
    })
}

/// Ground, two facades, boxes and a slanted roof; the source a 70 % view of
/// a second sampling, moved, with 1 cm noise.
fn street() -> Case {
    let sample = |seed: u64| street_corner(seed, 40.0, 20.0, 100.0);
    let truth = Se3::new(
        DQuat::from_euler(glam::EulerRot::ZYX, 0.35, 0.02, -0.03),
        DVec3::new(1.2, -0.8, 0.1),
    );
    let inv = truth.inverse();
    let source = sample(2)
        .into_iter()
        .filter(|p| p.x < 28.0)
        .enumerate()
        .map(|(i, p)| {
            let e = DVec3::new(
                normal(hash3(5, i as u64, 0)),
                normal(hash3(5, i as u64, 1)),
                normal(hash3(5, i as u64, 2)),
            ) * 0.01;
            inv.transform_point(p + e)
        })
        .collect();
    let mut params = RegisterParams {
        eval_distance_m: 0.15,
        ..Default::default()
    };
    params.refine.distances_m = vec![0.5, 0.2, 0.05];
    Case {
        name: "street".into(),
        source,
        target: sample(1),
        truth,
        params,
    }
}

fn errors(estimate: &Se3, truth: &Se3) -> String {
    let e = estimate.inverse() * *truth;
    format!(
        "{:.4} m {:.3} deg",
        e.translation.length(),
        e.rotation.angle_between(DQuat::IDENTITY).to_degrees()
    )
}

fn main() {
    let mut c = Criterion::default().configure_from_args();
    let cases: Vec<Case> = real_pair().into_iter().chain(Some(street())).collect();
    for (dev_name, dev) in common::devices("cpu") {
        for case in &cases {
            let run = || register_clouds(&dev, &case.source, &case.target, &case.params);
            let r = run().expect("registration");
            let global = match &r.global {
                Some(Ok((s, rep))) => format!(
                    "{} ({} matches, {} inliers, {} hypotheses), fitness {:.4} RMSE {:.4} m",
                    errors(&s.transform, &case.truth),
                    rep.matches,
                    rep.ransac.inliers,
                    rep.ransac.hypotheses,
                    s.evaluation.fitness,
                    s.evaluation.inlier_rmse_m
                ),
                Some(Err(e)) => format!("failed: {e}"),
                None => "skipped".into(),
            };
            let icp = match &r.icp {
                Ok((s, refined)) => format!(
                    "{} ({} iterations), fitness {:.4} RMSE {:.4} m",
                    errors(&s.transform, &case.truth),
                    refined.iterations,
                    s.evaluation.fitness,
                    s.evaluation.inlier_rmse_m
                ),
                Err(e) => format!("failed: {e}"),
            };
            println!(
                "{} / {dev_name}: {} source, {} target points; global {:.2} s: {global}; \
                 ICP target {:.2} s; ICP {:.2} s: {icp} (evaluated at {} m)",
                case.name,
                r.source_points,
                r.target_points,
                r.global_seconds,
                r.icp_target_seconds,
                r.icp_seconds,
                case.params.eval_distance_m
            );
            common::report_traffic(&format!("{} / {dev_name}", case.name), &dev, || {
                run().expect("registration");
            });
            let mut group = c.benchmark_group(format!("align/{}", case.name));
            group.sample_size(10).sampling_mode(SamplingMode::Flat);
            group.bench_function(&dev_name, |b| b.iter(|| run().expect("registration")));
            group.finish();
        }
    }
    c.final_summary();
}
